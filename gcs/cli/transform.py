"""``gcs transform --from M --to A``: live formation transform on the SITL fleet."""

from __future__ import annotations

import asyncio
import math
from typing import Optional

import numpy as np
import typer
from rich.live import Live
from rich.table import Table

from core.config import LIVE
from gcs.cli.common import console, err_console, handle_errors, print_json
from gcs.cli.options import autopilot_model_option, live_option, live_port, live_port_option, rows_option


def _table(orch) -> Table:
    t = Table(title=f"transform {orch.plan.start_name} → {orch.plan.goal_name}: phase {orch.phase}, "
                    f"t = {orch.clock():.1f} s", title_justify="left", expand=False)
    for col in ("veh", "phase", "mode", "alt m", "to goal m", "closest", "steps", "late", "drop"):
        t.add_column(col, justify="right" if col not in ("phase", "mode") else "left")
    pos = {v.vid: v.pos_enu_m for v in orch.vehicles if v.pos_enu_m is not None and not v.lost}
    for v in orch.vehicles:
        target = v.goal_enu_m if v.goal_enu_m is not None else v.slot_enu_m
        dist = "" if v.pos_enu_m is None or target is None else f"{np.linalg.norm(v.pos_enu_m - target):.2f}"
        closest = ""
        if v.vid in pos and len(pos) > 1:
            d = {j: float(np.linalg.norm(p - pos[v.vid])) for j, p in pos.items() if j != v.vid}
            j = min(d, key=d.get)
            closest = f"{j} @ {d[j]:.1f}"
        drops = v.udp.get("dropped_total", "") if v.udp else ""
        phase = f"[red]{v.phase}[/]" if v.lost else v.phase
        t.add_row(str(v.vid), phase, v.mode, "" if v.pos_enu_m is None else f"{v.pos_enu_m[2]:.1f}", dist,
                  closest, str(v.steps), str(v.late), str(drops))
    return t


def _print_summary(s: dict) -> None:
    def f(x, fmt="{:.2f}"):
        return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)

    ok = "[green]PASS[/]" if s["ok"] else "[red]FAIL[/]"
    c = console
    what = (f"mission {s['mission']}" if len(s.get("legs_planned") or []) > 1 and "→" not in str(s.get("mission"))
            else f"transform {s['start']} → {s['goal']}")
    c.print(f"{what}, {s['n']} vehicles, backend {s['backend']}, "
            f"speedup {s['speedup']:g}: {ok}")
    pair = s.get("min_separation_pair")
    spair = s.get("min_scaled_separation_pair")
    sep = s.get("separation") or {}
    verdict = ("collision-free in both metrics" if s["collision_free"] else
               "[red]NOT JUDGED: no overlapping poses[/]" if not sep.get("judged", True) else
               "[red]TOO CLOSE (" + ", ".join(sep.get("failed_metrics") or []) + ")[/]")
    c.print(f"  min separation      {f(s['min_separation_m'])} m Euclidean"
            + (f" (vehicles {pair[0]}–{pair[1]})" if pair else "")
            + f", {f(s.get('min_scaled_separation_m'))} m ellipsoid c={s.get('scale_z_c', 0):g}"
            + (f" (vehicles {spair[0]}–{spair[1]})" if spair else "")
            + f"; r_min {s['r_min_m']:.2f} m: " + verdict)
    c.print(f"  final formation err max {f(s['max_final_error_m'])} m (target ≤ {s['final_tol_m']:.2f} m)")
    c.print(f"  DMPC steps          {s['dmpc_steps']}, late {s['late_steps']} ({s['late_pct']:.2f} %"
            + (f", {s['missed_steps']} of them missed in stalls" if s.get("missed_steps") else "")
            + f"), fallbacks {s['fallback_steps']}, safety brakes {s.get('safety_brakes', 0)}"
            + (f", re-planned after a stall {s['stalled_steps']}" if s.get("stalled_steps") else ""))
    if s.get("speed_changes"):
        c.print(f"  [yellow]fleet slowed[/]        down to {s['min_speed_scale']:.0%} of its speed bounds, "
                f"{s['slowed_s']:.1f} s wall below full speed, {len(s['speed_changes'])} changes (its steps ran late)")
    c.print(f"  solve+build ms      p50 {f(s['solve_ms_p50'])}, p99 {f(s['solve_ms_p99'])}, "
            f"max {f(s['solve_ms_max'])}; iterations mean {f(s['iterations_mean'], '{:.1f}')}")
    c.print(f"  loop lateness ms    p50 {f(s['lateness_ms_p50'])}, p99 {f(s['lateness_ms_p99'])}")
    u = s["udp"]
    drops = ", ".join(f"{k} {v}" for k, v in u["dropped"].items() if v) or "none"
    c.print(f"  predictions         sent {u['sent']} ({u.get('datagrams_sent', u['sent'])} datagrams, "
            f"{u.get('far_skipped', 0)} not sent to far vehicles), received {u['received']}, dropped: {drops}"
            + (f"; injected loss {u['loss_injected_p']:.0%} ({u.get('injected_lost', 0)} datagrams dropped)"
               if u["loss_injected_p"] else ""))
    c.print(f"  transform time      {f(s['transform_s'], '{:.1f}')} s (mission clock); "
            f"whole run {s['duration_wall_s']:.1f} s wall")
    legs = s.get("legs") or []
    if len(s.get("legs_planned") or []) > 1:
        c.print(f"  legs                {len(legs)} of {len(s['legs_planned'])} flown, then {s.get('end')}")
        for leg in legs:
            c.print(f"    {leg['index'] + 1}. {leg['name']:<12} arrived in {f(leg['duration_s'], '{:.1f}')} s, "
                    f"held {leg['hold_s']:g} s, final error max {f(leg['max_final_error_m'])} m")
    cpu = s.get("cpu_s") or {}
    if cpu:
        c.print(f"  CPU                 agents {cpu.get('agents_s', 0):.1f} s "
                f"({cpu.get('agent_mean_pct_of_core', 0):.1f} % of a core each), simulators "
                f"{cpu.get('simulators_s', 0):.1f} s ({cpu.get('simulator_mean_pct_of_core', 0):.1f} % each), "
                f"orchestrator {cpu.get('orchestrator_s', 0):.1f} s ({cpu.get('orchestrator_pct_of_core', 0):.1f} %)")
    if s.get("report_lag_ms_p99") is not None:
        c.print(f"  reports             telemetry read {f(s['report_lag_ms_p99'])} ms after its sample (p99, wall), max "
                f"{f(s['report_lag_ms_max'])} ms" + (f"; {s['telemetry_conflated']} superseded telemetry reports "
                                                    "skipped while behind" if s.get("telemetry_conflated") else ""))
    tail = s.get("record_tail_missing_s") or {}
    if tail:
        c.print(f"  [red]record incomplete[/]: the last {max(tail.values()):.1f} s of vehicles "
                f"{', '.join(sorted(tail, key=int))} were never read (the orchestrator fell behind its agents): "
                "not judged, so not a PASS")
    for vid, dur in (s.get("unobserved_s") or {}).items():
        c.print(f"  [yellow]vehicle {vid} unobserved[/] for {dur:.1f} s (no telemetry from its agent): "
                "separation not judged then")
    for lv in s["lost_vehicles"]:
        c.print(f"  [red]lost vehicle {lv['vehicle']}[/]: {lv['reason']}")
    for vid, b in (s.get("blocked_goals") or {}).items():
        c.print(f"  [yellow]vehicle {vid} could not reach its goal[/]: lost vehicle {b['by_vehicle']} is pinned "
                f"{b['clearance_m']:.1f} m from it")
    if s.get("error"):
        c.print(f"  [red]error[/]: {s['error']}")
    c.print(f"  log                 {s['log']}")


def _jerk(value: float) -> float | None:
    """--jerk-limit: 0 means no jerk bound (None); a negative or non-finite value is the
    orchestrator's one-line error."""
    return None if value == 0 else value


def _pair(text: str | None, option: str, shape: str, first: type, first_default, second_default: float):
    """``A@B`` of a fault-injection option → (first(A), float(B)); B defaults; one-line error."""
    from core.errors import ConfigError

    if not text:
        return first_default, second_default
    try:
        a, _, b = text.partition("@")
        return first(a), float(b or second_default)
    except ValueError:
        raise ConfigError(f"{option} wants {shape}, got {text!r}") from None


def transform_cmd(
    from_: str = typer.Option("M", "--from", help="start formation (name or JSON/TOML file)"),
    to: str = typer.Option("A", "--to", help="target formation (name or JSON/TOML file)"),
    n: Optional[int] = typer.Option(None, "-n", "--count", help="vehicle count (default: the formation's)"),
    backend: str = typer.Option("auto", "--backend", help="auto | builtin | ardupilot"),
    ardupilot: Optional[str] = typer.Option(None, "--ardupilot", help="path of the arducopter SITL binary"),
    speedup: float = typer.Option(1.0, "--speedup", help="simulation speed-up (SITL --speedup)"),
    log: Optional[str] = typer.Option(None, "--log", help="MCAP log file (default logs/transform-<time>.mcap)"),
    land: bool = typer.Option(True, "--land/--no-land", help="land at the end, or hold position"),
    seed: int = typer.Option(0, "--seed", help="seed of the GA and of injected faults"),
    assign_method: str = typer.Option("improved-ga", "--assign", help="improved-ga (paper §2), ga, hungarian, capt, "
                                      "bottleneck, or fixed (vehicle i → slot i of --to)"),
    loss: float = typer.Option(0.0, "--loss", help="inject this prediction-packet loss probability (0..1)"),
    first_instance: int = typer.Option(0, "--instance", help="SITL instance of vehicle 0 (ports 5760+10·i)"),
    kill_vehicle: Optional[str] = typer.Option(None, "--fault-kill", help="fault injection: I@T kills vehicle I's "
                                               "simulator T s (mission time) after the goals were sent"),
    fault_delay: Optional[str] = typer.Option(None, "--fault-delay", help="fault injection: P@MS blocks each agent "
                                              "for MS ms of wall time before a DMPC step, with probability P"),
    lost_after: float = typer.Option(LIVE.link_lost_wall_s, "--lost-after", help="a vehicle silent this long "
                                     "(s, wall) is lost; shorter silences are stalls it recovers from"),
    force: bool = typer.Option(False, "--force", help="fly a fleet that the preflight capacity estimate says "
                               "does not fit this machine"),
    cores: Optional[float] = typer.Option(None, "--cores", help="cores to plan the capacity for (default: "
                                          "those this process may use)"),
    fleet: Optional[str] = typer.Option(None, "--fleet", help="fly the vehicles of this fleet file (TOML, one "
                                        "[[vehicle]] url each; `gcs sitl up` writes one) instead of starting any; "
                                        "they are left running"),
    end: Optional[str] = typer.Option(None, "--end", help="land (default), rtl (back over the homes, then land) "
                                      "or hold; --no-land is --end hold"),
    takeoff_alt: Optional[float] = typer.Option(None, "--takeoff-alt", help="altitude vehicles that climb before "
                                                "the first formation climb to (m; default its lowest slot)"),
    altitude: Optional[float] = typer.Option(None, "--altitude", help="altitude of generated formations, letters "
                                             "and shapes (m above the fleet origin; default 10; 2 to 500); the "
                                             "paper's sets and files keep theirs"),
    agents_per_process: Optional[int] = typer.Option(None, "--agents-per-process", help="logical DMPC agents per OS process "
                                           "on this machine (1: each its own process, as on companion computers; "
                                           "default: 1 up to 16 vehicles, else one process per core)"),
    fault_clock: Optional[str] = typer.Option(None, "--fault-clock-offset", help="fault injection I@MS: vehicle "
                                              "I's agent host clock runs MS milliseconds ahead"),
    clock_sync: bool = typer.Option(True, "--clock-sync/--no-clock-sync", help="give every agent this host's "
                                    "mission clock, measuring each agent host's clock offset (default), or "
                                    "trust the hosts' clocks"),
    governor: bool = typer.Option(True, "--governor/--no-governor", help="slow the whole fleet while its DMPC "
                                  "steps run late (default), or never"),
    jerk_limit: float = typer.Option(5.0, "--jerk-limit", help="plan within this jerk [m/s³] (default 5, "
                                     "ArduCopter's PSC_JERK_XY/Z), setpoints at the plan's own time; 0: the "
                                     "paper's planner, no jerk bound, setpoints 0.2 s ahead (tracks 2-3x "
                                     "worse: docs/architecture.md, 'Tracking the plan')"),
    accel_ff: bool = typer.Option(False, "--accel-ff/--no-accel-ff", help="also send the plan's acceleration "
                                  "as feed-forward with each setpoint (tracking RMS 0.11-0.15 m instead of "
                                  "0.19-0.30 m); default off: a vehicle whose computer freezes keeps "
                                  "accelerating for GUID_TIMEOUT (one 10 s freeze came to 1.23 m)"),
    exchange: str = typer.Option("near", "--exchange", help="who gets each prediction every step: near (the "
                                 "vehicles that could come within reach soon; the others every second) or all"),
    k_tight: float = typer.Option(10.0, "--k-tight", help="compactness of paper-N / paper-A (the paper's k_tight: "
                                  "10 sparse, 2 compact)"),
    autopilot_model: Optional[str] = autopilot_model_option(),
    rows: str = rows_option(),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON on stdout"),
    quiet: bool = typer.Option(False, "--quiet", help="no live table"),
    live: bool = live_option(),
    live_port_: Optional[int] = live_port_option(),
) -> None:
    """Fly the fleet from formation FROM to formation TO: GA assignment on live positions, one DMPC
    agent process per vehicle exchanging predictions over UDP, everything logged to one MCAP.
    Each agent sets GUID_TIMEOUT = 1 s on its vehicle for the run and puts the vehicle's own
    value back at the end."""
    from gcs.live.orchestrator import TransformConfig

    kv, ka = _pair(kill_vehicle, "--fault-kill", "I@T (vehicle index @ seconds)", int, None, 5.0)
    fcv, fcms = _pair(fault_clock, "--fault-clock-offset", "I@MS (vehicle index @ milliseconds)", int, None, 0.0)
    dp, dms = _pair(fault_delay, "--fault-delay", "P@MS (probability @ milliseconds)", float, 0.0, 150.0)
    cfg = TransformConfig(start=from_, goal=to, n=n, backend=backend, ardupilot_path=ardupilot, speedup=speedup,
                          log_path=log, land=land, seed=seed, assign_method=assign_method, loss_p=loss, first_instance=first_instance,
                          kill_vehicle=kv, kill_after_s=ka, lost_after_wall_s=lost_after, delay_step_p=dp,
                          delay_step_ms=dms, force=force, cores=cores, fleet_file=fleet, live_port=live_port(live, live_port_),
                          end=end if land else "hold", takeoff_alt_m=takeoff_alt, altitude_m=altitude, k_tight=k_tight, agents_per_process=agents_per_process,
                          exchange=exchange, clock_sync=clock_sync, governor=governor,
                          setpoint_accel_ff=accel_ff, jerk_max_mps3=_jerk(jerk_limit), autopilot_model=autopilot_model,
                          collision_rows=rows, fault_clock_offset=None if fcv is None else (fcv, fcms))
    run_live(cfg, quiet=quiet, as_json=as_json)


def run_live(cfg, *, quiet: bool, as_json: bool) -> None:
    """Run ``cfg`` (a TransformConfig: a transform or a mission) with the live table, print the
    summary, exit with its code."""
    from gcs.live.orchestrator import run_transform

    show = not quiet and err_console.is_terminal
    live = Live(console=err_console, refresh_per_second=4, transient=False) if show else None

    def progress(orch) -> None:
        if live is not None:
            live.update(_table(orch))

    def echo(text: str) -> None:
        err_console.print(text, markup=False, highlight=False)

    if live is not None:
        live.start()
    try:
        summary = asyncio.run(run_transform(cfg, progress=progress, echo=echo))
    finally:
        if live is not None:
            live.stop()
    if as_json:
        print_json(summary)
    else:
        _print_summary(summary)
    if summary["exit_code"]:
        raise typer.Exit(summary["exit_code"])


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("transform")(handle_errors(transform_cmd))

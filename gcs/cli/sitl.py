"""``gcs sitl up|status|down|smoke|identify`` and ``gcs bench sitl``: simulated fleets."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape
from rich.table import Table

from core.autopilot import PRIOR_WEIGHT_M
from core.errors import ConfigError
from gcs.cli.common import console, err_console, fail, handle_errors, print_json
from core.frames import GeoPoint

sitl_app = typer.Typer(help="Simulated fleets: ArduPilot SITL or the embedded simulator.", no_args_is_help=True)

_BACKEND_HELP = "auto (ArduPilot if found, else builtin), builtin, or ardupilot."
_ARDUPILOT_HELP = "arducopter binary (or its source tree); default $ARDUPILOT_SITL, then arducopter on PATH."


def _origin(text: Optional[str]) -> Optional[GeoPoint]:
    return None if text is None else GeoPoint.parse(text)


def _state_dir(path: Optional[Path]) -> Path:
    from gcs.sitlctl.supervisor import state_dir_default

    return path if path is not None else state_dir_default()


def _progress(msg: str) -> None:
    err_console.print(f"[dim]·[/] {msg}", highlight=False)


@sitl_app.command("up")
@handle_errors
def sitl_up(
    n: int = typer.Option(..., "-n", "--count", help="Number of vehicles."),
    formation: Optional[str] = typer.Option(None, "--formation", help="Start formation (default: M for 13, else a 5 m line/grid)."),
    backend: str = typer.Option("auto", "--backend", help=_BACKEND_HELP),
    speedup: float = typer.Option(1.0, "--speedup", help="Simulated time / wall time."),
    origin: Optional[str] = typer.Option(None, "--origin", help="Fleet origin LAT,LON[,ALT] (deg, deg, m AMSL); default CMAC."),
    ardupilot: Optional[str] = typer.Option(None, "--ardupilot", help=_ARDUPILOT_HELP),
    first_instance: int = typer.Option(0, "--first-instance", help="SITL instance of vehicle 0 (ports 5760+10*I)."),
    state_dir: Optional[Path] = typer.Option(None, "--state-dir", help="Where the fleet state lives (default logs/sitl or $GCS_SITL_DIR)."),
    json_out: bool = typer.Option(False, "--json", help="Print the fleet state as JSON."),
) -> None:
    """Start a fleet in the background and return (stop it with `gcs sitl down`)."""
    from gcs.sitlctl import supervisor

    plan, be, message = supervisor.plan_fleet(n, formation=formation, backend=backend, speedup=speedup,
                                              origin=_origin(origin), ardupilot_path=ardupilot,
                                              first_instance=first_instance)
    _progress(message)
    from gcs.live.capacity import estimate

    cap = estimate(n, speedup, be.kind)
    _progress(f"{n} simulators need ~{cap.simulators_cores:.1f} cores; flying them with gcs transform, "
              + cap.line().removeprefix("capacity: "))
    if plan.homes_note and plan.homes_note != "under the formation":
        _progress(f"homes: {plan.homes_note}")
    with err_console.status(f"starting {n} vehicles ..."):
        st = supervisor.up(plan, be, _state_dir(state_dir), on_progress=_progress)
    if json_out:
        print_json(st)
        return
    v = st["vehicles"]
    console.print(f"fleet up: {len(v)} {st['backend']} vehicles, formation {escape(st['formation'])}, "
                  f"ports {v[0]['port']}..{v[-1]['port']}, sysids {v[0]['sysid']}..{v[-1]['sysid']}, "
                  f"supervisor pid {st['supervisor_pid']}", highlight=False)
    console.print(f"run folder: {st['run_dir']}", highlight=False)
    if st.get("fleet_file"):
        console.print(f"fleet file: {st['fleet_file']} (fly it: gcs transform --fleet {st['fleet_file']})",
                      highlight=False, soft_wrap=True)


@sitl_app.command("status")
@handle_errors
def sitl_status(
    json_out: bool = typer.Option(False, "--json", help="Print the fleet state as JSON."),
    timeout_s: float = typer.Option(3.0, "--timeout", help="Seconds to wait for each vehicle's answer."),
    state_dir: Optional[Path] = typer.Option(None, "--state-dir", help="Fleet state folder (default logs/sitl)."),
) -> None:
    """Show the fleet that `up` started: index, sysid, port, mode, armed, ENU position, health."""
    from gcs.sitlctl import supervisor

    st = supervisor.status(_state_dir(state_dir), timeout_s)
    if st is None:
        if json_out:
            print_json({"status": "down", "vehicles": []})
        else:
            console.print("no fleet is up (start one with `gcs sitl up -n N`)")
        return
    if json_out:
        print_json(st)
        return
    o = st["origin"]
    table = Table(title=f"{st['backend']} fleet, formation {escape(st['formation'])}, speedup "
                        f"{st.get('speedup', 1.0):g}, origin {o['lat_deg']:.6f},{o['lon_deg']:.6f},{o['alt_m']:.1f}")
    for col in ("#", "sysid", "port", "mode", "armed", "E,N,U [m]", "health"):
        table.add_column(col, no_wrap=True)
    table.add_column("last STATUSTEXT / output")
    for v in st["vehicles"]:
        pos = v.get("pos_enu_m")
        table.add_row(str(v["index"]), str(v["sysid"]), str(v["port"]), v.get("mode") or "-",
                      {True: "yes", False: "no"}.get(v.get("armed"), "-"),
                      "-" if not pos else f"{pos[0]:.1f},{pos[1]:.1f},{pos[2]:.1f}",
                      v.get("health", "-"), escape(v.get("statustext") or v.get("tail", "")[-80:]))
    console.print(table)
    console.print(f"run folder: {st['run_dir']} (supervisor pid {st['supervisor_pid']})", highlight=False)
    if st.get("fleet_file"):
        console.print(f"fleet file: {st['fleet_file']}", highlight=False, soft_wrap=True)


@sitl_app.command("down")
@handle_errors
def sitl_down(
    state_dir: Optional[Path] = typer.Option(None, "--state-dir", help="Fleet state folder (default logs/sitl)."),
) -> None:
    """Stop everything `gcs sitl up` started (within 5 s)."""
    from gcs.sitlctl import supervisor

    st = supervisor.down(_state_dir(state_dir))
    if st is None:
        console.print("no fleet is up: nothing to stop")
        return
    console.print(f"fleet down: {len(st.get('vehicles', []))} vehicles stopped (run folder {st['run_dir']})",
                  highlight=False)


@sitl_app.command("smoke")
@handle_errors
def sitl_smoke(
    n: int = typer.Option(3, "-n", "--count", help="Number of vehicles."),
    backend: str = typer.Option("auto", "--backend", help=_BACKEND_HELP),
    speedup: float = typer.Option(1.0, "--speedup", help="Simulated time / wall time."),
    origin: Optional[str] = typer.Option(None, "--origin", help="Fleet origin LAT,LON[,ALT]."),
    ardupilot: Optional[str] = typer.Option(None, "--ardupilot", help=_ARDUPILOT_HELP),
    formation: Optional[str] = typer.Option(None, "--formation", help="Start formation (default: M for 13, else a 5 m line/grid)."),
    first_instance: int = typer.Option(0, "--first-instance", help="SITL instance of vehicle 0 (ports 5760+10*I)."),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Up, connect, arm, take off to 10 m, fly each vehicle 10 m east, check, land, down."""
    from gcs.sitlctl.smoke import run_smoke

    try:
        res = run_smoke(n, backend=backend, speedup=speedup, origin=_origin(origin), ardupilot_path=ardupilot,
                        first_instance=first_instance, formation=formation, progress=_progress)
    except KeyboardInterrupt:
        raise fail("interrupted: every vehicle process stopped", 130) from None
    if json_out:
        print_json(res.to_dict())
    else:
        table = Table(title=f"smoke: {res.n} {res.backend} vehicles at speedup {res.speedup:g}")
        for col in ("index", "sysid", "port", "result", "arrival error [m]", "reason"):
            table.add_column(col)
        for v in res.vehicles:
            table.add_row(str(v.index), str(v.sysid), str(v.port),
                          "[green]pass[/]" if v.passed else "[red]FAIL[/]",
                          "-" if v.arrival_error_m is None else f"{v.arrival_error_m:.2f}", escape(v.reason))
        console.print(table)
        phases = ", ".join(f"{k} {t:.1f} s" for k, t in res.phases_s.items())
        console.print(f"times: {phases}; total {res.total_s:.1f} s", highlight=False)
        console.print(f"run folder: {res.run_dir}", highlight=False)
    if not res.passed:
        failed = sum(1 for v in res.vehicles if not v.passed)
        raise fail(f"smoke failed on {failed} of {res.n} vehicles", 1)


@sitl_app.command("identify")
@handle_errors
def sitl_identify(
    backend: str = typer.Option("auto", "--backend", help=_BACKEND_HELP),
    ardupilot: Optional[str] = typer.Option(None, "--ardupilot", help=_ARDUPILOT_HELP),
    out: Optional[Path] = typer.Option(None, "--out", help="Run folder for the model and the data (default: a new one under logs/sitl)."),
    accel_ff: bool = typer.Option(False, "--accel-ff", help="Send each setpoint's acceleration too (as `gcs transform --accel-ff`)."),
    in_process: bool = typer.Option(False, "--in-process", help="Fly the embedded copter in this process (no MAVLink; builtin only)."),
    maneuvers: str = typer.Option("all", "--maneuvers", help="all (7 fitted + 4 held out, about 2 min of flight) or quick (2 + 1)."),
    alt: float = typer.Option(10.0, "--alt", help="Height of the maneuvers above home [m]."),
    settle: float = typer.Option(2.0, "--settle", help="Hover before each maneuver [s]."),
    first_instance: int = typer.Option(0, "--first-instance", help="SITL instance of the vehicle (ports 5760+10*I)."),
    speedup: float = typer.Option(1.0, "--speedup", help="Simulated time / wall time, 1 to 10 (a quicker flight; the "
                                  "link's latency counts that much more in the fitted delay: fit at 1 to plan with)."),
    prior_weight: float = typer.Option(PRIOR_WEIGHT_M, "--prior-weight", help="How strongly the fit is held to the "
                                       "model the vehicle's parameters imply, in metres: a gain e times its parameter's value "
                                       "costs this much position error at every sample (0: plain least squares)."),
    data: Optional[Path] = typer.Option(None, "--data", help="Fit a recorded responses.csv again instead of flying: "
                                        "the model goes beside it (autopilot-model.refit.json where a model is "
                                        "already, replacing an earlier refit) or into --out."),
    json_out: bool = typer.Option(False, "--json", help="Print the fit as JSON."),
) -> None:
    """Fly one vehicle through step, ramp, plan-like and sweep references and fit ArduCopter's
    closed loop (shaping, tracking, lag, setpoint delay); writes autopilot-model.json and the data."""
    from gcs.sitlctl.identify import run_identify

    try:
        res = run_identify(backend=backend, ardupilot_path=ardupilot, out=out, accel_ff=accel_ff, in_process=in_process,
                           alt_m=alt, settle_s=settle, which=maneuvers, first_instance=first_instance,
                           speedup=speedup, prior_weight_m=prior_weight, data=data, progress=_progress)
    except KeyboardInterrupt:
        raise fail("interrupted: every vehicle process stopped", 130) from None
    fit = res.fit
    advice = ("look at the recorded data before planning with it" if data is not None else
              "fly the whole set (--maneuvers all) at --speedup 1, or look at the data before planning with it")
    for problem in fit.held_out_problems():
        err_console.print(f"[yellow]warning:[/] the model is poor: {problem}; {advice}", highlight=False)
    if json_out:
        print_json({"backend": res.backend, "model_path": res.model_path, "data_path": res.data_path, **fit.to_dict()})
        return
    table = Table(title=f"autopilot model of {res.backend}: position error against the flown pose [m]")
    for col in ("maneuver", "set", "samples", "model RMS", "model max", "plan RMS", "plan max"):
        table.add_column(col)
    for m in fit.maneuvers:
        table.add_row(escape(m.name), "held out" if m.held_out else "fit", str(m.samples), f"{m.model_rms_m:.3f}",
                      f"{m.model_max_m:.3f}", f"{m.plan_rms_m:.3f}", f"{m.plan_max_m:.3f}")
    console.print(table)
    console.print("'plan' is the planner's own assumption: the vehicle is where its setpoint is.", highlight=False)
    for name, g in (("horizontal", fit.model.horizontal), ("vertical", fit.model.vertical)):
        console.print(f"{name}: shaping {g.shape_vel_gain_per_s:.2f}/{g.shape_pos_gain_per_s:.2f} 1/s, "
                      f"accel {g.accel_max_mps2:.2f} m/s² (jerk {g.jerk_max_mps3:.1f} m/s³), "
                      f"P {g.pos_gain_per_s:.2f}/{g.vel_gain_per_s:.2f} 1/s, lag {g.lag_s * 1e3:.0f} ms, "
                      f"delay {g.delay_s * 1e3:.0f} ms", highlight=False)
    for ho in (False, True):
        rms, mx, prms, pmx = fit.summary(ho)
        console.print(f"{'held out' if ho else 'fitted'}: model {rms:.3f} m RMS, {mx:.3f} m max; "
                      f"plan {prms:.3f} m RMS, {pmx:.3f} m max", highlight=False)
    console.print(f"model: {res.model_path}\ndata: {res.data_path}", highlight=False)


def bench_sitl(
    n: int = typer.Option(13, "-n", "--count", help="Number of vehicles."),
    backend: str = typer.Option("builtin", "--backend", help=_BACKEND_HELP),
    speedup: float = typer.Option(1.0, "--speedup", help="Simulated time / wall time."),
    window_s: float = typer.Option(20.0, "--window", help="CPU measurement window (s)."),
    ardupilot: Optional[str] = typer.Option(None, "--ardupilot", help=_ARDUPILOT_HELP),
    first_instance: int = typer.Option(0, "--first-instance", help="SITL instance of vehicle 0."),
    json_out: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
) -> None:
    """Launch-to-ready time and CPU of N vehicles streaming telemetry (targets: ≤ 10 s, ≤ 50 %).

    A vehicle that exits during the CPU window is named and the bench fails (exit code 1).
    """
    from gcs.bench.sitl import run_bench

    if not 1.0 <= window_s <= 600.0:
        raise ConfigError(f"--window must be in 1..600 s, got {window_s}")
    try:
        res = run_bench(n, backend=backend, speedup=speedup, window_s=window_s, ardupilot_path=ardupilot,
                        first_instance=first_instance, progress=_progress)
    except KeyboardInterrupt:
        raise fail("interrupted: every vehicle process stopped", 130) from None
    if json_out:
        print_json(res.to_dict())
    else:
        _print_bench(res)
    if not res.passed:
        raise fail(f"bench FAILED: {len(res.dead)} of {res.n} vehicles died during the CPU window: "
                   + "; ".join(v.describe_exit() for v in res.dead), 1)


def _print_bench(res) -> None:
    ok_ready = res.ready_max_s <= 10.0
    ok_cpu = res.passed and res.cpu_total_pct <= 50.0
    n_alive = len(res.alive)
    table = Table(title=f"bench sitl: {res.n} {res.backend} vehicles, speedup {res.speedup:g}")
    for col in ("figure", "value", "target"):
        table.add_column(col)
    table.add_row("result", "[green]ok[/]" if res.passed else f"[red]FAIL: {len(res.dead)} of {res.n} died[/]", "")
    table.add_row("processes listening", f"{res.listen_s:.2f} s", "")
    table.add_row("all connected (MAVSDK)", f"{res.connect_s:.2f} s", "")
    table.add_row("launch to ready to arm (slowest)", f"{res.ready_max_s:.2f} s",
                  ("[green]" if ok_ready else "[red]") + "≤ 10 s[/]")
    table.add_row(f"vehicle CPU over {res.window_s:.1f} s (total)", f"{res.cpu_total_pct:.1f} % of one core",
                  ("[green]" if ok_cpu else "[red]") + "≤ 50 %[/]")
    table.add_row(f"vehicle CPU (per vehicle, mean of {n_alive} alive)", f"{res.cpu_mean_pct:.2f} %", "")
    table.add_row(f"vehicle CPU (per vehicle, max of {n_alive} alive)", f"{res.cpu_max_pct:.2f} %", "")
    table.add_row("vehicles died during the window", str(len(res.dead)), "0")
    for v in res.dead:
        table.add_row("  died", escape(v.describe_exit()), "")
    table.add_row("gcs process CPU (MAVSDK side)", f"{res.gcs_cpu_pct:.1f} %", "")
    table.add_row("LOCAL_POSITION_NED per vehicle", f"{res.telemetry_hz:.1f} Hz", "")
    console.print(table)


def bench_sitl_packing(
    counts: str = typer.Option("13,50,100", "-n", "--counts", help="Fleet sizes, comma separated."),
    speedup: float = typer.Option(1.0, "--speedup", help="Simulated time / wall time."),
    window_s: float = typer.Option(20.0, "--window", help="CPU measurement window per phase (s)."),
    first_instance: int = typer.Option(300, "--first-instance", help="SITL instance of vehicle 0."),
    json_out: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
) -> None:
    """Simulator CPU per vehicle: one process per vehicle against packed processes, idle and
    hovering, under a MAVSDK-like client load (the client's own CPU apart)."""
    from gcs.bench.simcpu import run_packing_bench

    try:
        ns = [int(x) for x in counts.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--counts {counts!r}: expected numbers like 13,50,100") from None
    if not ns or min(ns) < 1:
        raise ConfigError("--counts: at least one fleet size >= 1")
    if not 1.0 <= window_s <= 600.0:
        raise ConfigError(f"--window must be in 1..600 s, got {window_s}")
    try:
        rows = run_packing_bench(ns, window_s=window_s, speedup=speedup, first_instance=first_instance,
                                 progress=_progress)
    except KeyboardInterrupt:
        raise fail("interrupted: every vehicle process stopped", 130) from None
    if json_out:
        print_json({"speedup": speedup, "rows": [r.to_dict() for r in rows]})
        return
    table = Table(title=f"bench sitl-packing: simulator CPU [% of one core], speedup {speedup:g}")
    for col in ("n", "layout", "procs", "phase", "per vehicle", "all sims", "client", "sim rate", "load"):
        table.add_column(col, no_wrap=True)
    for r in rows:
        table.add_row(str(r.n), "1/process" if r.processes == r.n else "packed", str(r.processes), r.phase,
                      f"{r.sim_cpu_pct_per_vehicle:.3f}", f"{r.sim_cpu_pct_total:.1f}", f"{r.client_cpu_pct:.1f}",
                      f"{r.sim_rate_min:.3f}", f"{r.load_avg_1min:.1f}")
    console.print(table)
    console.print("client: this process, the MAVSDK-like load on every vehicle (not the simulators' CPU); "
                  "sim rate: slowest vehicle's simulated s per wall s; load: 1-min load average", highlight=False)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.add_typer(sitl_app, name="sitl")
    bench_app.command("sitl")(handle_errors(bench_sitl))
    bench_app.command("sitl-packing")(handle_errors(bench_sitl_packing))

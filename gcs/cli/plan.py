"""``gcs plan`` (offline DMPC transition) and ``gcs bench dmpc``."""

from __future__ import annotations

import dataclasses
import math
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from core.dmpc import COLLISION_ROWS, CONFLICT_STEP_MODES, DmpcConfig, with_collision_rows
from core.errors import InputError
from core.offline import OfflineConfig, StallFault
from gcs.cli.common import console, err_console, handle_errors, print_json


@contextmanager
def _progress(enabled: bool = True) -> Iterator[Progress | None]:
    """A transient rich progress bar on stderr (nothing when disabled)."""
    if not enabled:
        yield None
        return
    prog = Progress(
        TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn(),
        console=err_console, transient=True,
    )
    with prog:
        yield prog


def _dmpc_config(r_min: float, scale_c: float, conflict_steps: str, right_hand: float, solver: str, qp_mode: str) -> DmpcConfig:
    if conflict_steps not in CONFLICT_STEP_MODES:
        raise InputError(f"--conflict-steps must be one of {', '.join(CONFLICT_STEP_MODES)}, got {conflict_steps!r}")
    if not (math.isfinite(r_min) and r_min > 0):
        raise InputError(f"--r-min must be a positive number of metres, got {r_min}")
    if not (math.isfinite(scale_c) and scale_c > 0):
        raise InputError(f"--c must be a positive number, got {scale_c}")
    return DmpcConfig(
        r_min_m=r_min, scale_z_c=scale_c, conflict_steps=conflict_steps, right_hand_rad=right_hand, solver=solver, qp_mode=qp_mode
    )


def _check_log_path(log: Path) -> None:
    if log.suffix != ".mcap":
        raise InputError(f"--log must name a .mcap file, got {str(log)!r}")
    if log.is_dir():
        raise InputError(f"--log {str(log)!r} is a directory")
    parent = log.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"--log: {str(parent)!r} is not a directory")


def parse_stall(text: str, n: int) -> StallFault:
    """``IDS@T+S`` (IDS: ``A-B`` ranges and ids, comma-separated) as a stall of an ``n``-vehicle
    fleet; InputError naming what is wrong."""
    what = f"--stall {text!r}: expected IDS@T+S, e.g. 0-19@3+3"
    ids_s, sep, when = text.partition("@")
    t_s, sep2, dur_s = when.partition("+")
    if not (sep and sep2 and ids_s.strip()):
        raise InputError(what)
    ids: set[int] = set()
    try:
        for part in ids_s.split(","):
            a, dash, b = part.strip().partition("-")
            lo, hi = int(a), int(b) if dash else int(a)
            if hi < lo:
                raise ValueError
            if lo < 0 or hi >= n:
                raise InputError(f"--stall {text!r}: vehicle ids must be in 0..{n - 1}")
            ids.update(range(lo, hi + 1))
        t, d = float(t_s), float(dur_s)
    except ValueError:
        raise InputError(what) from None
    if not (math.isfinite(t) and t > 0 and math.isfinite(d) and d > 0):
        raise InputError(f"--stall {text!r}: the start and the duration must be > 0 s")
    return StallFault(tuple(ids), t, d)


@handle_errors
def plan_cmd(
    scenario: Optional[str] = typer.Option(None, "--scenario", "-s", help="Named scenario: swap4, n-to-a, m-to-a."),
    from_spec: Optional[str] = typer.Option(None, "--from", help="Start formation (name or JSON/TOML file)."),
    to_spec: Optional[str] = typer.Option(None, "--to", help="Target formation (name or JSON/TOML file)."),
    n: Optional[int] = typer.Option(None, "-n", "--count", help="Vehicle count for --from/--to."),
    k_tight: float = typer.Option(10.0, "--k-tight", help="Compactness factor of paper-N / paper-A (n-to-a)."),
    altitude: Optional[float] = typer.Option(None, "--altitude", help="Altitude of generated formations, letters "
                                             "and shapes (m; default 10; 2 to 500), as gcs transform's."),
    seed: int = typer.Option(0, "--seed", help="Seed of the improved-GA assignment."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
    log: Optional[Path] = typer.Option(None, "--log", help="Write the run to this MCAP file (e.g. logs/plan.mcap)."),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Write the paper-style figures (PNG) into this folder."),
    r_min: float = typer.Option(DmpcConfig.r_min_m, "--r-min", help="Minimum separation r_min in metres (horizontal; vertical c·r_min)."),
    scale_c: float = typer.Option(DmpcConfig.scale_z_c, "--c", help="Vertical scaling c of M = diag(1, 1, c), eq. (35)."),
    conflict_steps: str = typer.Option(
        DmpcConfig.conflict_steps, "--conflict-steps", help=f"Where collision constraints go: {'|'.join(CONFLICT_STEP_MODES)}."
    ),
    right_hand: float = typer.Option(DmpcConfig.right_hand_rad, "--right-hand", help="Symmetry-breaker rotation in radians (0: off)."),
    solver: str = typer.Option(DmpcConfig.solver, "--solver", help="PIQP backend: dense|sparse."),
    qp_mode: str = typer.Option(DmpcConfig.qp_mode, "--qp-mode", help="update (fixed dimensions) | rebuild."),
    max_time: Optional[float] = typer.Option(None, "--max-time", help="Time limit of the simulation in seconds (default: estimated)."),
    vehicle_model: str = typer.Option(
        "double-integrator", "--vehicle-model", help="How the vehicles fly the plans: double-integrator (the "
        "planner's own model, the paper's study) | arducopter (the embedded simulator's copters, in process, "
        "planned and streamed as a live fleet is: the offline prediction of `gcs transform`)."),
    autopilot_model: Optional[str] = typer.Option(
        None, "--autopilot-model", show_default=False, help="Plan with this model of the autopilot's closed loop: "
        "'prior' (ArduCopter's default parameters) or a `gcs sitl identify` autopilot-model.json; 'none' "
        "(default): the paper's planner, as `gcs transform` by default."),
    rows: str = typer.Option(
        "paper", "--rows", help="Collision rows: paper (one or two per neighbour, each keeping r_plan from the "
        "other's last plan) | planes (each keeps half the gap from the plane between the two last plans, at "
        "every conflicting step; experimental: docs/architecture.md, 'The live default')."),
    stall: Optional[str] = typer.Option(
        None, "--stall", help="IDS@T+S: stop the computers of vehicles IDS (e.g. 0-19 or 0,3,5: one agent "
        "process) at T s for S s; they publish nothing and send no setpoint, their vehicles run their "
        "last target on (as `gcs transform` when that process is stopped)."),
) -> None:
    """Plan a formation transition offline with the DMPC (paper §3–4) and print the figures of merit."""
    from gcs.plan.run import VEHICLE_MODELS, build_scenario, run_plan

    if vehicle_model not in VEHICLE_MODELS:
        raise InputError(f"--vehicle-model must be one of {', '.join(VEHICLE_MODELS)}, got {vehicle_model!r}")

    cfg = _dmpc_config(r_min, scale_c, conflict_steps, right_hand, solver, qp_mode)
    if rows not in COLLISION_ROWS:
        raise InputError(f"--rows must be one of {', '.join(COLLISION_ROWS)}, got {rows!r}")
    cfg = with_collision_rows(cfg, rows)
    if autopilot_model is not None:
        from gcs.catalog import load_autopilot_model

        cfg = dataclasses.replace(cfg, autopilot=load_autopilot_model(autopilot_model))
    if max_time is not None and not (math.isfinite(max_time) and max_time > 0):
        raise InputError(f"--max-time must be a positive number of seconds, got {max_time}")
    if log is not None:
        _check_log_path(log)
    if plots is not None and plots.exists() and not plots.is_dir():
        raise InputError(f"--plots {str(plots)!r} exists and is not a directory")
    sc = build_scenario(scenario, from_spec, to_spec, n, k_tight=k_tight, seed=seed, dmpc=cfg, altitude_m=altitude)
    sim = OfflineConfig(max_time_s=max_time, stall=None if stall is None else parse_stall(stall, sc.n))
    with _progress() as prog:
        cb = None
        if prog is not None:
            task = prog.add_task(f"plan {sc.name} ({sc.n} vehicles)", total=None, info="")

            def cb(t_s: float, t_lim: float, arrived: int) -> None:
                prog.update(task, total=t_lim, completed=t_s, info=f"t={t_s:6.1f} s  arrived {arrived}/{sc.n}")

        out = run_plan(sc, cfg, sim, log_path=log, plots_dir=plots, progress=cb, vehicle_model=vehicle_model)
    summary = dict(out.summary)
    summary["separation_metric"] = f"||diag(1,1,{cfg.scale_z_c:g})^-1 d||_2 >= r_min"
    summary["conflict_steps"] = cfg.conflict_steps
    if sim.stall is not None:
        summary["stall"] = {"vehicles": sorted(sim.stall.vehicle_ids), "t_s": sim.stall.t_s,
                            "duration_s": sim.stall.duration_s}
    if out.log_path is not None:
        summary["log"] = str(out.log_path)
    if out.plot_paths:
        summary["plots"] = [str(p) for p in out.plot_paths]
    if json_out:
        print_json(summary)
        return
    ok = summary["collision_free"] and summary["all_arrived"]
    table = Table(title=f"gcs plan {sc.name}: {sc.n} vehicles", show_header=False)
    for key in (
        "collision_free", "min_separation_m", "min_scaled_separation_m", "start_min_scaled_separation_m",
        "all_arrived", "arrival_time_s", "max_final_error_m", "steps", "vehicle_steps", "infeasible_steps",
        "slack_steps", "solve_ms_p50", "solve_ms_p99", "vehicle_model", "max_tracking_error_m", "wall_s",
    ):
        table.add_row(key, str(summary[key]))
    console.print(table)
    if out.log_path is not None:
        console.print(f"log: {out.log_path}")
    if out.plot_paths:
        console.print(f"plots: {len(out.plot_paths)} figures in {plots}")
    console.print("[green]OK[/]: collision-free, all arrived" if ok else "[yellow]NOT OK[/]: see collision_free / all_arrived")


def _parse_sizes(text: str) -> list[int]:
    try:
        sizes = [int(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise InputError(f"--sizes must be comma-separated integers, got {text!r}") from None
    if not sizes or any(s < 2 for s in sizes):
        raise InputError(f"--sizes must be integers >= 2, got {text!r}")
    return sizes


@handle_errors
def bench_dmpc_cmd(
    trials: int = typer.Option(20, "--trials", help="Random trials per size (scale bench)."),
    sizes: str = typer.Option("13,25,50,100", "--sizes", help="Vehicle counts of the scale bench."),
    seed: int = typer.Option(0, "--seed", help="First seed of the random transitions."),
    speed: bool = typer.Option(True, "--speed/--no-speed", help="Run the per-vehicle QP speed bench."),
    scale: bool = typer.Option(True, "--scale/--no-scale", help="Run the scale bench."),
    all_variants: bool = typer.Option(
        True, "--variants/--no-variants", help="Compare dense/sparse × update/rebuild (else only the default)."
    ),
    speed_scenarios: str = typer.Option(
        "swap4,m-to-a,n-to-a@2", "--speed-scenarios", help="Scenarios timed by the speed bench (NAME or NAME@K_TIGHT)."
    ),
    time_limit: float = typer.Option(60.0, "--time-limit", help="Transition time limit of a random trial, seconds."),
    conflict_steps: str = typer.Option(DmpcConfig.conflict_steps, "--conflict-steps", help="|".join(CONFLICT_STEP_MODES)),
    jobs: str = typer.Option(
        "1,2", "--jobs", help="Trials flown at once in the scale bench, one process each; a row per value "
        "(1,2: the single-core path and both cores, side by side)."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
) -> None:
    """Per-vehicle QP speed (p50/p99 build+solve) and Luis & Schoellig-style scale figures."""
    from gcs.bench.dmpc import bench_scale, bench_speed

    if trials < 1:
        raise InputError(f"--trials must be >= 1, got {trials}")
    if not (math.isfinite(time_limit) and time_limit > 0):
        raise InputError(f"--time-limit must be a positive number of seconds, got {time_limit}")
    size_list = _parse_sizes(sizes)
    try:
        job_list = [int(p) for p in jobs.split(",") if p.strip()]
    except ValueError:
        raise InputError(f"--jobs must be comma-separated integers, got {jobs!r}") from None
    if not job_list or any(j < 1 or j > 64 for j in job_list):
        raise InputError(f"--jobs must be integers from 1 to 64, got {jobs!r}")
    from core.scenarios import SCENARIO_NAMES

    speed_list = [p.strip() for p in speed_scenarios.split(",") if p.strip()]
    for spec in speed_list:
        name, _, kt = spec.partition("@")
        if name not in SCENARIO_NAMES:
            raise InputError(f"--speed-scenarios: unknown scenario {name!r}; known: {', '.join(SCENARIO_NAMES)}")
        if kt:
            try:
                ok = float(kt) > 0
            except ValueError:
                ok = False
            if not ok:
                raise InputError(f"--speed-scenarios: bad k_tight in {spec!r}")
    cfg = _dmpc_config(DmpcConfig.r_min_m, DmpcConfig.scale_z_c, conflict_steps, DmpcConfig.right_hand_rad, "dense", "update")
    out: dict = {"config": dataclasses.asdict(cfg)}
    with _progress() as prog:
        task = prog.add_task("bench dmpc", total=None, info="") if prog is not None else None

        def cb(what: str, done: int, total: int) -> None:
            if prog is not None and task is not None:
                prog.update(task, total=total, completed=done, info=what)

        if speed:
            variants = (
                (("dense", "update", True), ("dense", "update", False), ("dense", "rebuild"),
                 ("sparse", "update", True), ("sparse", "update", False), ("sparse", "rebuild"))
                if all_variants
                # the default, and the same with PIQP every step (the path before the hot start)
                else ((cfg.solver, cfg.qp_mode, True), (cfg.solver, cfg.qp_mode, False))
            )
            out["speed"] = [dataclasses.asdict(r) for r in bench_speed(cfg, speed_list, variants=variants, progress=cb)]
        if scale:
            out["scale"] = [
                dataclasses.asdict(r) for r in bench_scale(size_list, trials, cfg, seed0=seed, time_limit_s=time_limit, progress=cb,
                                                         jobs=job_list)
            ]
    if json_out:
        print_json(out)
        return
    if speed:
        t = Table(title="DMPC step per vehicle, K=15, build+solve [ms] (target p50 ≤ 0.3); hot: the last step's "
                  "active set tried first, and the share of steps it solved without PIQP")
        for col in ("solver", "mode", "hot", "steps", "p50", "p99", "max", "solve50", "build50", "iter", "fb"):
            t.add_column(col)
        for r in out["speed"]:
            t.add_row(
                r["solver"], r["qp_mode"], f"{100 * r['hot_share']:.0f} %" if r["hot_start"] else "off",
                str(r["vehicle_steps"]), f"{r['total_ms_p50']:.3f}", f"{r['total_ms_p99']:.3f}",
                f"{r['total_ms_max']:.2f}", f"{r['solve_ms_p50']:.3f}", f"{r['build_ms_p50']:.3f}",
                f"{r['iterations_p50']:.0f}", str(r["fallbacks"]),
            )
        console.print(t)
    if scale:
        t = Table(title="random transitions, constant density (target 100 % at 13/25, ≥ 95 % at 100; 100 in < 2.4 s of compute); "
                  "jobs: trials at once (a transition's cpu is one core's either way; batch s: all its trials)")
        for col in ("n", "jobs", "cube m", "success", "apart/arrived", "transit s", "cpu s mean/max",
                    "batch s", "s/trial", "min sep m", "fb", "step ms p50/p99"):
            t.add_column(col)
        for r in out["scale"]:
            mt = "-" if r["mean_transition_s"] is None else f"{r['mean_transition_s']:.1f}"
            t.add_row(
                str(r["n"]), str(r["jobs"]), f"{r['cube_side_m']:.1f}",
                f"{r['success']}/{r['trials']} ({100 * r['success_rate']:.0f} %)",
                f"{r['collision_free']}/{r['arrived']}", mt, f"{r['mean_cpu_s']:.2f}/{r['max_cpu_s']:.2f}",
                f"{r['batch_wall_s']:.1f}", f"{r['batch_wall_s'] / r['trials']:.2f}",
                f"{r['min_scaled_separation_m']:.3f}", str(r["fallback_steps"]),
                f"{r['solve_ms_p50']:.2f}/{r['solve_ms_p99']:.2f}",
            )
        console.print(t)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``gcs plan`` and ``gcs bench dmpc``."""
    app.command("plan")(plan_cmd)
    bench_app.command("dmpc")(bench_dmpc_cmd)

"""``gcs analyze LOG.mcap [LOG2.mcap ...]`` and ``gcs bench analyze``."""

from __future__ import annotations

import io
import json
import tempfile
import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from core.errors import InputError
from gcs.analysis.analyze import Analysis, AnalysisConfig, analyze, load_run
from gcs.cli.common import console, err_console, handle_errors, print_json


def _summary_table(analyses: list[Analysis]) -> Table:
    from gcs.analysis.report import summary_rows

    sums = [a.summary for a in analyses]
    t = Table(title="Run analysis" if len(sums) == 1 else "Runs side by side")
    t.add_column("metric")
    for s in sums:
        t.add_column(escape(Path(s["log"]["path"]).name), justify="right")
    for label, cells in summary_rows(sums):
        t.add_row(escape(label), *(escape(c) for c in cells))
    return t


def _vehicle_table(a: Analysis) -> Table:
    from gcs.analysis.report import _fmt

    s = a.summary
    t = Table(title="Per vehicle [m, s, m/s, ms]", pad_edge=False)
    solver, ex = s["solver"]["per_vehicle"], s["exchange"]["per_vehicle"]
    cols = [("id", lambda v, sv, e: f"{v['id']} lost" if v.get("lost") else v["id"], 0), ("err", lambda v, sv, e: v.get("final_error_m"), 2),
            ("arrive", lambda v, sv, e: v.get("arrival_time_s"), 1),
            ("path", lambda v, sv, e: v.get("path_length_m"), 1),
            ("ratio", lambda v, sv, e: v.get("path_ratio"), 2),
            ("track", lambda v, sv, e: v.get("rms_tracking_error_m"), 2),
            ("vmax", lambda v, sv, e: v.get("max_speed_mps"), 1),
            ("amax", lambda v, sv, e: v.get("max_accel_mps2"), 1),
            ("p99", lambda v, sv, e: sv.get("solve_ms_p99"), 1),
            ("fb", lambda v, sv, e: sv.get("fallback_steps"), 0),
            ("late", lambda v, sv, e: sv.get("late_steps"), 0),
            ("drop", lambda v, sv, e: e.get("dropped"), 0)]
    for h, _, _ in cols:
        t.add_column(h, justify="right", no_wrap=True)
    for v in s["vehicles"]:
        sv, e = solver.get(str(v["id"]), {}), ex.get(str(v["id"]), {})
        t.add_row(*(_fmt(f(v, sv, e), nd) for _, f, nd in cols))
    return t


def _leg_table(a: Analysis) -> Table:
    from gcs.analysis.report import _fmt

    t = Table(title="Per leg [s, m]", pad_edge=False)
    for h in ("leg", "name", "start", "arrived in", "min sep", "min sep ellipsoid", "final err max", "verdict"):
        t.add_column(h, justify="left" if h in ("name", "verdict") else "right", no_wrap=True)
    for leg in a.summary.get("legs") or []:
        ok = leg.get("collision_free")
        verdict = ("n/a" if ok is None else "collision-free" if ok else "TOO CLOSE") + (
            "" if leg.get("completed") else ", unfinished")
        t.add_row(str(leg["index"] + 1), escape(str(leg["name"])) + (" (return)" if leg.get("fixed") else ""),
                  _fmt(leg.get("t_start_s"), 1), _fmt(leg.get("arrival_time_s"), 1),
                  _fmt(leg.get("min_separation_m"), 2), _fmt(leg.get("min_separation_ellipsoid_m"), 2),
                  _fmt(leg.get("max_final_error_m"), 2), verdict)
    return t


def _print_human(analyses: list[Analysis], out: Console) -> None:
    out.print(_summary_table(analyses))
    if len(analyses) == 1:
        if len(analyses[0].summary.get("legs") or []) > 1:
            out.print(_leg_table(analyses[0]))
        out.print(_vehicle_table(analyses[0]))
        ex = analyses[0].summary["exchange"]
        if ex.get("dropped_by_reason"):
            out.print("datagrams dropped by reason: " + ", ".join(
                f"{escape(k)} {v}" for k, v in sorted(ex["dropped_by_reason"].items())))


def analyze_cmd(
    logs: list[Path] = typer.Argument(..., help="One or more MCAP run logs (several: side by side)."),
    json_out: bool = typer.Option(False, "--json", help="Print the metrics as JSON (stable keys)."),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Write PNG figures into this directory."),
    html_out: Optional[Path] = typer.Option(None, "--html", help="Write a self-contained HTML report."),
    dt_s: float = typer.Option(0.05, "--dt", help="Resampling grid step for pairwise metrics (s)."),
    arrive_tol_m: Optional[float] = typer.Option(None, "--arrive-tol", help="Arrived = within this of the slot from then on, m (default: the run's own, else 0.5)."),
    near_miss_factor: float = typer.Option(1.5, "--near-miss", help="Near miss = closer than this × r_min."),
    r_min_m: Optional[float] = typer.Option(None, "--r-min", help="Override the logged r_min (m)."),
    late_ms: Optional[float] = typer.Option(None, "--late-ms", help="A DMPC step is late beyond this many ms (default: h/2)."),
    baselines: bool = typer.Option(True, "--baselines/--no-baselines", help="Recompute the assignment baselines."),
    check: bool = typer.Option(False, "--check", help="Exit 1 unless every run meets its targets (separation >= r_min, final error, arrival, none lost, late steps)."),
    max_final_error_m: float = typer.Option(0.5, "--max-final-error", help="Target of --check: final error per vehicle (m)."),
    max_late_pct: float = typer.Option(1.0, "--max-late-pct", help="Target of --check: late DMPC steps (%)."),
    truth: Optional[Path] = typer.Option(None, "--truth", help="Also judge separation by the vehicles' own "
                                         "trajectories: the embedded simulator's truth log (GCS_SIM_TRUTH_DIR) or "
                                         "a real ArduPilot run's directory (vehicle-<I>/logs/*.BIN); one log only."),
) -> None:
    """Analyse run logs: separation, arrival, errors, solver and exchange stats, assignment."""
    if r_min_m is not None and not r_min_m > 0:
        raise InputError(f"--r-min must be > 0 m, got {r_min_m}")
    if truth is not None and len(logs) != 1:
        raise InputError(f"--truth judges one run: give one log, not {len(logs)}")
    cfg = AnalysisConfig(dt_s=dt_s, arrive_tol_m=arrive_tol_m, near_miss_factor=near_miss_factor,
                         late_ms=late_ms, r_min_m=r_min_m, baselines=baselines,
                         max_final_error_m=max_final_error_m, max_late_fraction=max_late_pct / 100,
                         truth_dir=truth)
    analyses = []
    for p in logs:
        with err_console.status(f"analysing {escape(str(p))}"):
            run = load_run(p)
            a = analyze(run, cfg)
        note = run.log.recovery_note()
        if note:
            err_console.print(f"[yellow]warning:[/] {escape(note)}", highlight=False)
        analyses.append(a)
    if plots is not None or html_out is not None:
        from gcs.analysis.report import render_pngs, write_html, write_plots

        with err_console.status("rendering figures"):
            pngs = [render_pngs(a) for a in analyses]
        if plots is not None:
            for a, imgs in zip(analyses, pngs):
                d = plots if len(analyses) == 1 else plots / Path(a.summary["log"]["path"]).stem
                written = write_plots(a, d, imgs)
                err_console.print(f"wrote {len(written)} figures to {escape(str(d))}",
                                  highlight=False)
        if html_out is not None:
            write_html(analyses, html_out, pngs)
            err_console.print(f"wrote {escape(str(html_out))}", highlight=False)
    if json_out:
        if len(analyses) == 1:
            print_json(analyses[0].summary)
        else:
            print_json({"runs": [a.summary for a in analyses]})
    else:
        _print_human(analyses, console)
    failed = [(Path(a.summary["log"]["path"]).name, name, c) for a in analyses
              for name, c in a.summary["checks"].items() if c["ok"] is False]
    if not json_out:
        for run_name, name, c in failed:
            err_console.print(f"[red]FAIL[/] {escape(run_name)}: {name} = {escape(str(c['value']))} "
                              f"(target {escape(str(c['limit']))})", highlight=False)
    if check and failed:
        raise typer.Exit(1)


def bench_analyze_cmd(
    vehicles: int = typer.Option(13, "-n", "--vehicles", help="Vehicles in the synthetic log."),
    duration_s: float = typer.Option(300.0, "--duration", help="Length of the synthetic log (s)."),
    keep: Optional[Path] = typer.Option(None, "--keep", help="Write the synthetic log here and keep it."),
    repeat: int = typer.Option(1, "--repeat", help="Time the analysis this many times (best is reported)."),
) -> None:
    """Time `gcs analyze` (summary + JSON, no plots) on a synthetic 13-vehicle, 5-minute log."""
    from gcs.runlog.synth import write_synthetic_log

    if vehicles < 2 or duration_s <= 0 or repeat < 1:
        raise InputError("need --vehicles >= 2, --duration > 0 and --repeat >= 1")
    with tempfile.TemporaryDirectory(prefix="gcs-bench-") as tmp:
        path = keep or Path(tmp) / "synthetic.mcap"
        t0 = time.perf_counter()
        with err_console.status(f"writing a synthetic {vehicles}-vehicle, {duration_s:g} s log"):
            syn = write_synthetic_log(path, n=vehicles, duration_s=duration_s)
        t_gen = time.perf_counter() - t0
        size_mb = path.stat().st_size / 1e6
        times, cpus = [], []
        sink = Console(file=io.StringIO(), width=120)
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            a = analyze(load_run(path))
            text = json.dumps(a.summary, default=str)
            sink.print(_summary_table([a]))
            times.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
    best = min(times)
    cpu = cpus[times.index(best)]
    ok = best <= 3.0
    console.print(f"log: {vehicles} vehicles × {duration_s:g} s, {syn.messages} messages, "
                  f"{size_mb:.1f} MB (written in {t_gen:.1f} s, {syn.messages / t_gen:,.0f} msg/s)",
                  highlight=False)
    console.print(f"analysis (read + metrics + JSON + table, no plots): "
                  f"[bold]{best:.2f} s[/] wall, {cpu:.2f} s CPU "
                  f"(target ≤ 3 s: {'[green]OK' if ok else '[red]MISSED'}[/]); "
                  f"{syn.messages / best:,.0f} msg/s; JSON {len(text)} bytes", highlight=False)
    if a.summary["dropped_datagrams"] != syn.dropped_total:
        console.print("[red]check failed: dropped datagrams differ from what was written[/]")
        raise typer.Exit(1)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("analyze")(handle_errors(analyze_cmd))
    bench_app.command("analyze")(handle_errors(bench_analyze_cmd))

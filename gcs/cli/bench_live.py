"""``gcs bench live -n 13,25,50,100``: the live transform's figures per fleet size."""

from __future__ import annotations

import dataclasses
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

from gcs.cli.common import console, err_console, handle_errors, print_json
from gcs.cli.options import autopilot_model_option, rows_option


def bench_live_cmd(
    sizes: str = typer.Option("13,25,50,100", "-n", "--count", help="fleet sizes, flown one after another"),
    from_: str = typer.Option("grid", "--from", help="start formation (name or JSON/TOML file), resampled to each size"),
    to: str = typer.Option("O", "--to", help="target formation (name or JSON/TOML file), resampled to each size"),
    backend: str = typer.Option("auto", "--backend", help="auto | builtin | ardupilot"),
    ardupilot: Optional[str] = typer.Option(None, "--ardupilot", help="path of the arducopter SITL binary"),
    speedup: float = typer.Option(1.0, "--speedup", help="simulation speed-up (SITL --speedup)"),
    first_instance: int = typer.Option(0, "--instance", help="SITL instance of vehicle 0 of every size "
                                       "(ports 5760+10·i, UDP 15600+i)"),
    timeout_s: Optional[float] = typer.Option(None, "--timeout", help="time limit of each size's transform "
                                              "(s, mission time; default 150); a size that does not arrive "
                                              "in time is a FAIL row with what was measured"),
    log_dir: Optional[str] = typer.Option(None, "--log-dir", help="keep each size's MCAP here "
                                          "(default logs/bench-live-<time>/)"),
    as_json: bool = typer.Option(False, "--json", help="print every row as JSON on stdout"),
    agents_per_process: Optional[int] = typer.Option(None, "--agents-per-process", help="logical agents per OS "
                                                     "process (default: one each up to 16 vehicles, else one "
                                                     "process per core)"),
    exchange: str = typer.Option("near", "--exchange", help="prediction exchange: near (core.reach) or all"),
    autopilot_model: Optional[str] = autopilot_model_option(),
    rows: str = rows_option(),
) -> None:
    """The live transform at each fleet size: CPU per vehicle, datagrams, timing, separation, PASS/FAIL.

    Each size is one `gcs transform` run (flown over capacity too, as with --force), one after
    another, each logged to its own MCAP. One row per size: CPU per vehicle (agents, simulators,
    orchestrator), prediction datagrams/s, DMPC step and loop lateness, separation in both
    metrics, arrival and final error, lost vehicles, record completeness, report lag, the
    capacity estimate. Exit 0 when every size passed, 1 when one did not, 130 after Ctrl-C (the
    current run lands and stops every process first).
    """
    from gcs.bench.live import LiveBenchConfig, parse_sizes, run_live_bench

    cfg = LiveBenchConfig(sizes=parse_sizes(sizes), start=from_, goal=to, backend=backend, ardupilot_path=ardupilot,
                          speedup=speedup, first_instance=first_instance, transform_timeout_s=timeout_s,
                          log_dir=log_dir, agents_per_process=agents_per_process, exchange=exchange,
                          autopilot_model=autopilot_model, collision_rows=rows)
    cfg.transform_config(cfg.sizes[0])  # its checks (speedup, instance, planner) before the slower preflight
    result = _run(cfg)
    if as_json:
        print_json({"config": dataclasses.asdict(cfg), "log_dir": result.log_dir, "interrupted": result.interrupted,
                    "exit_code": result.exit_code, "rows": [dataclasses.asdict(r) for r in result.rows]})
    else:
        _print(result)
    if result.exit_code:
        raise typer.Exit(result.exit_code)


def _run(cfg):
    """``run_live_bench`` with a status line on a terminal and the runs' lines on stderr."""
    from gcs.bench.live import LiveBenchProgress, cpu_cell, run_live_bench

    status = err_console.status("bench live: checking every size ...", refresh_per_second=4) if err_console.is_terminal else None

    def progress(p: LiveBenchProgress) -> None:
        if status is None:
            return
        what = f"bench live: size {p.index + 1}/{p.total}, {p.n} vehicles: {p.phase}"
        if p.t_s is not None:
            what += f", t = {p.t_s:.0f} s, wall {p.wall_s:.0f} s"
        if p.phase in ("transform", "holding"):
            what += f", {p.arrived}/{p.alive} at their goal"
        if p.lost:
            what += f", {p.lost} lost"
        status.update(escape(what))

    def echo(n: int, text: str) -> None:
        err_console.print(f"[dim]n={n} ·[/] {escape(text)}", highlight=False, soft_wrap=True)

    def on_row(r) -> None:
        sep = "-" if r.min_separation_m is None else f"{r.min_separation_m:.2f}/{r.min_scaled_separation_m:.2f} m"
        err_console.print(f"n={r.n}: {'[green]PASS[/]' if r.ok else f'[red]FAIL[/] (exit {r.exit_code})'}"
                          f" in {r.duration_wall_s or 0:.0f} s wall; CPU per vehicle {cpu_cell(r)} % of a core; "
                          f"min separation {sep}; {escape(r.verdict)}", highlight=False, soft_wrap=True)

    if status is not None:
        status.start()
    try:
        return run_live_bench(cfg, progress=progress, echo=echo, on_row=on_row)
    finally:
        if status is not None:
            status.stop()


def _print(result) -> None:
    from gcs.bench.live import notes, render_table

    # a pipe gets 80 columns by default, which would cut the figures: print the table wider there
    out = console if console.is_terminal or console.width >= 200 else Console(width=200, highlight=False)
    out.print(render_table(result))
    for line in notes(result):
        out.print(escape(line), highlight=False, soft_wrap=True)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    bench_app.command("live")(handle_errors(bench_live_cmd))

"""``gcs assign`` (target assignment between two formations) and ``gcs bench assign``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from core.assign import METHODS, GaConfig, assign
from core.errors import InputError
from gcs.catalog import resolve_formation
from gcs.cli.common import console, err_console, handle_errors, print_json

_METHODS_HELP = "|".join(METHODS)


def _ga_config(
    eps_m: float, speed_mps: float, a1: float, a2: float, a3: float,
    population: int, generations: int, seed_baselines: bool, local_search: bool,
) -> GaConfig:
    return GaConfig(
        eps_m=eps_m, speed_mps=speed_mps, a1=a1, a2=a2, a3=a3, population=population,
        generations=generations, seed_with_baselines=seed_baselines, local_search=local_search,
    )


@handle_errors
def assign_cmd(
    from_spec: str = typer.Option(..., "--from", help="Start formation: name or JSON/TOML file."),
    to_spec: str = typer.Option(..., "--to", help="Target formation: name or JSON/TOML file."),
    method: str = typer.Option(
        "improved-ga", "--method", "-m",
        help=f"One of {_METHODS_HELP}. paper-ga: the paper's GA as published (no seeds, no descent).",
    ),
    seed: int = typer.Option(0, "--seed", help="Random seed of the GA (same seed, same answer)."),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    n: Optional[int] = typer.Option(None, "-n", "--count", help="Vehicle count (default: the formations' own)."),
    k_tight: float = typer.Option(10.0, "--k-tight", help="Compactness factor of paper-N / paper-A."),
    eps_m: float = typer.Option(GaConfig.eps_m, "--eps", help="Crossing tolerance of eq. (9), metres (DMPC safety radius)."),
    speed_mps: float = typer.Option(GaConfig.speed_mps, "--speed", help="Flight speed for t_max, eq. (3), m/s."),
    a1: float = typer.Option(1.0, "--a1", help="Weight of d_sum/D in the composite cost."),
    a2: float = typer.Option(1.0, "--a2", help="Weight of t_max/T."),
    a3: float = typer.Option(1.0, "--a3", help="Weight of m_cross/n."),
    population: int = typer.Option(GaConfig.population, "--population", help="GA population size."),
    generations: int = typer.Option(GaConfig.generations, "--generations", help="GA generation limit."),
    seed_baselines: bool = typer.Option(
        True, "--seed-baselines/--no-seed-baselines",
        help="Seed improved-ga with the baselines' answers (never worse than them, by construction; "
        "paper-ga never seeds).",
    ),
    local_search: bool = typer.Option(
        True, "--local-search/--no-local-search",
        help="Polish improved-ga with pairwise-swap descent (beyond the paper; paper-ga never does).",
    ),
) -> None:
    """Assign each vehicle of --from a slot of --to and print the metrics (paper §2)."""
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    config = _ga_config(eps_m, speed_mps, a1, a2, a3, population, generations, seed_baselines, local_search)
    start = resolve_formation(from_spec, n, k_tight=k_tight)
    goal = resolve_formation(to_spec, n, k_tight=k_tight)
    if start.n != goal.n:
        raise InputError(
            f"vehicle count mismatch: --from {from_spec} has {start.n} points but --to {to_spec} "
            f"has {goal.n}; pass -n N or use formations of equal size"
        )
    result = assign(start.points_enu_m, goal.points_enu_m, method, config, seed)
    if json_out:
        print_json(result.to_dict())
        return
    table = Table(title=f"{method}: {from_spec} -> {to_spec} ({start.n} vehicles, ENU metres)")
    for col in ("vehicle", "start [m]", "target", "target [m]", "distance [m]"):
        table.add_column(escape(col), justify="right")
    for i, j in enumerate(result.assignment):
        s = start.points_enu_m[i]
        g = goal.points_enu_m[j]
        table.add_row(
            str(i), _xyz(s), str(j), _xyz(g), f"{float(np.linalg.norm(g - s)):.2f}"
        )
    console.print(table)
    w = result.weights
    lines = [
        f"d_sum {result.d_sum_m:.2f} m   t_max {result.t_max_s:.2f} s (at {result.speed_mps:g} m/s)   "
        f"crossings {result.crossings} (eps {result.eps_m:g} m)",
        f"min sync separation {result.min_sync_sep_m:.2f} m (straight lines, common arrival)",
        f"cost {result.cost:.4f} = {w['a1']:g}·d_sum/{result.norm_d_sum_m:.1f} + "
        f"{w['a2']:g}·t_max/{result.norm_t_max_s:.2f} + {w['a3']:g}·m_cross/{start.n}",
        f"solved in {result.solve_ms:.1f} ms"
        + (f" ({result.generations} generations)" if result.generations else "")
        + (f"; solver import before that {result.startup_ms:.0f} ms" if result.startup_ms else ""),
    ]
    for line in lines:
        console.print(line, highlight=False, soft_wrap=True)


def _xyz(p: np.ndarray) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f})"


@handle_errors
def bench_assign_cmd(
    sizes: str = typer.Option("5,10,13,20,50,100", "--sizes", help="Comma-separated vehicle counts."),
    seeds: int = typer.Option(3, "--seeds", help="GA seeds per instance."),
    random_instances: int = typer.Option(3, "--random", help="Random instances per size (fixed seeds)."),
    optimality_sizes: str = typer.Option(
        "5,6,7,8,9", "--optimality-sizes", help="Sizes (<= 9) checked against brute force ('' to skip)."
    ),
    optimality_instances: int = typer.Option(4, "--optimality-instances", help="Random instances per optimality size."),
    optimality_seeds: int = typer.Option(5, "--optimality-seeds", help="GA seeds per optimality instance."),
    paper_variant: bool = typer.Option(
        True, "--paper-variant/--no-paper-variant",
        help="Also run paper-ga (the GA as published: no baseline seeding, no local search).",
    ),
    paper_variant_max_n: int = typer.Option(50, "--paper-variant-max-n", help="Largest n for paper-ga."),
    out: Path = typer.Option(Path("logs/bench-assign"), "--out", help="Directory for the CSV and PNG."),
) -> None:
    """Reproduce paper Fig. 7 for every method; compare the paper's GA and ours with every baseline."""
    from gcs.bench.assign import BenchSettings, render_report, run_bench, write_outputs

    settings = BenchSettings(
        sizes=_int_list(sizes, "--sizes", 2),
        seeds=seeds,
        random_instances=random_instances,
        optimality_sizes=_int_list(optimality_sizes, "--optimality-sizes", 2, 9),
        optimality_instances=optimality_instances,
        optimality_seeds=optimality_seeds,
        paper_variant=paper_variant,
        paper_variant_max_n=paper_variant_max_n,
    )
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=err_console, transient=True,
    ) as progress:
        task = progress.add_task("bench assign", total=None)

        def on_progress(done: int, total: int, what: str) -> None:
            progress.update(task, completed=done, total=total, description=what)

        report = run_bench(settings, on_progress)
    paths = write_outputs(report, out)
    render_report(report, console)
    console.print(f"wrote {', '.join(str(p) for p in paths)}", highlight=False)


def _int_list(text: str, what: str, lo: int, hi: int | None = None) -> tuple[int, ...]:
    text = text.strip()
    if not text:
        return ()
    try:
        values = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise InputError(f"{what} must be comma-separated integers, got {text!r}") from None
    for v in values:
        if v < lo or (hi is not None and v > hi):
            bound = f"between {lo} and {hi}" if hi is not None else f">= {lo}"
            raise InputError(f"{what}: every value must be {bound}, got {v}")
    return values


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``gcs assign`` and ``gcs bench assign``."""
    app.command("assign")(assign_cmd)
    bench_app.command("assign")(bench_assign_cmd)

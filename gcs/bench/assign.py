"""``gcs bench assign``: paper Fig. 7 side by side for every assignment method, plus targets.

Instances (all positions ENU metres):

- letter-to-letter: ``M -> A`` (the paper's §4.4 sets at n = 13, generated letters otherwise:
  M horizontal at z = 10 m, A horizontal at z = 50 m shifted by (60, 60) m, as in §4.4) and
  ``H -> X`` (both horizontal at z = 20 m over the same origin: a planar transition where
  trajectories can cross);
- random: starts at z = 10 m and targets in a slab z in [30, 40] m, both uniform over a square
  whose side grows with sqrt(n) (about 6 m between neighbours), at least 2 m apart; instance k
  of size n uses seed ``1000 n + k``.

Exact methods run once per instance; GA methods once per seed. The optimality check solves
small random instances by brute force over all n! assignments.
"""

from __future__ import annotations

import csv
import math
import statistics
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from core.assign import METHODS, AssignmentResult, GaConfig, assign, brute_force_optimum
from core.errors import ConfigError, LogError
from core.formation import resolve_formation

#: Label of the paper-only variant of the improved GA (no baseline seeding, no local search).
PAPER_VARIANT = "improved-ga-paper"
GA_METHODS = ("improved-ga", "ga", PAPER_VARIANT)

#: Targets of issue 2.
MEDIAN_MS_TARGETS = {13: 50.0, 100: 2000.0}
OPTIMUM_SHARE_TARGET = 0.95


@dataclass(frozen=True)
class BenchSettings:
    """What to run. Sizes are vehicle counts; seeds are GA seeds per instance."""

    sizes: tuple[int, ...] = (5, 10, 13, 20, 50, 100)
    seeds: int = 3
    random_instances: int = 3
    optimality_sizes: tuple[int, ...] = (5, 6, 7, 8, 9)
    optimality_instances: int = 4
    optimality_seeds: int = 5
    paper_variant: bool = True
    #: The paper-only GA is run up to this n (it is slow and far off at n = 100).
    paper_variant_max_n: int = 50
    config: GaConfig = field(default_factory=GaConfig)

    def __post_init__(self) -> None:
        if not self.sizes and not self.optimality_sizes:
            raise ConfigError("bench: nothing to run (no sizes and no optimality sizes)")
        if any(n < 2 for n in self.sizes):
            raise ConfigError("bench: every size must be >= 2")
        if any(not 2 <= n <= 9 for n in self.optimality_sizes):
            raise ConfigError("bench: optimality sizes must be between 2 and 9 (brute force)")
        for name in ("seeds", "optimality_instances", "optimality_seeds"):
            if getattr(self, name) < 1:
                raise ConfigError(f"bench: {name} must be >= 1")
        if self.random_instances < 0:
            raise ConfigError("bench: random_instances must be >= 0")


@dataclass(frozen=True)
class Instance:
    name: str  #: e.g. "M->A" or "random-2"
    kind: str  #: "letters" | "random"
    start_enu_m: np.ndarray
    goal_enu_m: np.ndarray

    @property
    def n(self) -> int:
        return int(self.start_enu_m.shape[0])


@dataclass(frozen=True)
class Row:
    """One method run on one instance."""

    instance: str
    kind: str
    n: int
    method: str
    seed: int  #: -1 for exact methods
    result: AssignmentResult
    cpu_ms: float = math.nan  #: process CPU time of the call [ms] (shows load from others)


@dataclass(frozen=True)
class OptimalityRow:
    n: int
    instance: int
    seed: int
    ga_cost: float
    optimum_cost: float
    brute_force_s: float

    @property
    def hit(self) -> bool:
        return self.ga_cost <= self.optimum_cost + 1e-9


@dataclass(frozen=True)
class BenchReport:
    settings: BenchSettings
    rows: tuple[Row, ...]
    optimality: tuple[OptimalityRow, ...]
    wall_s: float

    def methods(self) -> list[str]:
        present = {r.method for r in self.rows}
        return [m for m in (*METHODS, PAPER_VARIANT) if m in present]


# --------------------------------------------------------------------------------------------
# Instances
# --------------------------------------------------------------------------------------------


def random_points(rng: np.random.Generator, n: int, side_m: float, z_lo: float, z_hi: float,
                  min_sep_m: float = 2.0) -> np.ndarray:
    """``n`` uniform points in a box, at least ``min_sep_m`` apart (rejection sampling)."""
    pts = np.empty((0, 3))
    while pts.shape[0] < n:
        cand = np.column_stack([
            rng.uniform(0, side_m, 4 * n), rng.uniform(0, side_m, 4 * n), rng.uniform(z_lo, z_hi, 4 * n)
        ])
        for p in cand:
            if pts.shape[0] == n:
                break
            if pts.shape[0] == 0 or np.min(np.linalg.norm(pts - p, axis=1)) >= min_sep_m:
                pts = np.vstack([pts, p])
    return pts


def random_instance(n: int, k: int) -> Instance:
    rng = np.random.default_rng(1000 * n + k)
    side = 6.0 * math.sqrt(n)
    return Instance(
        f"random-{k}", "random",
        random_points(rng, n, side, 10.0, 10.0), random_points(rng, n, side, 30.0, 40.0),
    )


def letter_instances(n: int) -> list[Instance]:
    out = []
    if n == 13:
        m, a = resolve_formation("M", 13), resolve_formation("A", 13)  # the paper's §4.4 sets
    else:
        m = resolve_formation("M", n, altitude_m=10.0)
        a = resolve_formation("A", n, altitude_m=50.0, origin_enu_m=(60.0, 60.0, 0.0))
    out.append(Instance("M->A", "letters", m.points_enu_m, a.points_enu_m))
    h = resolve_formation("H", n, altitude_m=20.0)
    x = resolve_formation("X", n, altitude_m=20.0)
    out.append(Instance("H->X", "letters", h.points_enu_m, x.points_enu_m))
    return out


def instances_for(n: int, settings: BenchSettings) -> list[Instance]:
    return letter_instances(n) + [random_instance(n, k) for k in range(settings.random_instances)]


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


def _run_method(inst: Instance, method: str, cfg: GaConfig, seed: int) -> AssignmentResult:
    if method == PAPER_VARIANT:
        res = assign(inst.start_enu_m, inst.goal_enu_m, "improved-ga",
                     replace(cfg, seed_with_baselines=False, local_search=False), seed)
        return replace(res, method=PAPER_VARIANT)
    return assign(inst.start_enu_m, inst.goal_enu_m, method, cfg, seed)


def run_bench(
    settings: BenchSettings, progress: Callable[[int, int, str], None] | None = None
) -> BenchReport:
    """Run every method on every instance and the brute-force optimality check."""
    t0 = time.perf_counter()
    cfg = settings.config
    plan: list[tuple[Instance, str, int]] = []
    for n in settings.sizes:
        methods = list(METHODS)
        if settings.paper_variant and n <= settings.paper_variant_max_n:
            methods.append(PAPER_VARIANT)
        for inst in instances_for(n, settings):
            for m in methods:
                for s in (range(settings.seeds) if m in GA_METHODS else (-1,)):
                    plan.append((inst, m, s))
    opt_plan = [
        (n, k) for n in settings.optimality_sizes for k in range(settings.optimality_instances)
    ]
    total = len(plan) + len(opt_plan)
    done = 0
    # Warm-up (imports, first-call allocations) so the first timed run is not penalised.
    warm = random_instance(8, 99)
    assign(warm.start_enu_m, warm.goal_enu_m, "improved-ga", cfg, 0)
    rows = []
    for inst, m, s in plan:
        if progress:
            progress(done, total, f"n={inst.n} {inst.name} {m}" + (f" seed {s}" if s >= 0 else ""))
        c0 = time.process_time()
        res = _run_method(inst, m, cfg, max(s, 0))
        cpu_ms = (time.process_time() - c0) * 1e3
        rows.append(Row(inst.name, inst.kind, inst.n, m, s, res, cpu_ms))
        done += 1
    opt_rows = []
    for n, k in opt_plan:
        if progress:
            progress(done, total, f"optimality n={n} instance {k} (brute force)")
        inst = random_instance(n, 500 + k)
        tb = time.perf_counter()
        _, best = brute_force_optimum(inst.start_enu_m, inst.goal_enu_m, cfg)
        tb = time.perf_counter() - tb
        for s in range(settings.optimality_seeds):
            res = assign(inst.start_enu_m, inst.goal_enu_m, "improved-ga", cfg, s)
            opt_rows.append(OptimalityRow(n, k, s, res.cost, best, tb))
        done += 1
    if progress:
        progress(total, total, "done")
    return BenchReport(settings, tuple(rows), tuple(opt_rows), time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# Summaries and target checks
# --------------------------------------------------------------------------------------------


def _median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else math.nan


def summary(report: BenchReport) -> list[dict]:
    """Per (n, method): medians over instances and seeds."""
    out = []
    for n in report.settings.sizes:
        for m in report.methods():
            rs = [r.result for r in report.rows if r.n == n and r.method == m]
            if not rs:
                continue
            out.append({
                "n": n, "method": m, "runs": len(rs),
                "d_sum_m": _median([r.d_sum_m for r in rs]),
                "solve_ms": _median([r.solve_ms for r in rs]),
                "crossings": _median([float(r.crossings) for r in rs]),
                "cost": _median([r.cost for r in rs]),
                "min_sync_sep_m": _median([r.min_sync_sep_m for r in rs]),
                "t_max_s": _median([r.t_max_s for r in rs]),
            })
    return out


@dataclass(frozen=True)
class Check:
    name: str
    passed: bool | None  #: None: not measured with these settings
    detail: str


def checks(report: BenchReport) -> list[Check]:
    """The issue's targets as PASS/FAIL lines with figures."""
    out: list[Check] = []
    by_inst: dict[tuple[int, str], list[Row]] = {}
    for r in report.rows:
        by_inst.setdefault((r.n, r.instance), []).append(r)
    # 1. improved GA <= every baseline, per instance and seed.
    violations = []
    compared = 0
    for (n, name), rs in by_inst.items():
        exact = [r.result.cost for r in rs if r.method in ("hungarian", "capt", "bottleneck")]
        ga = {r.seed: r.result.cost for r in rs if r.method == "ga"}
        for r in rs:
            if r.method != "improved-ga":
                continue
            compared += 1
            base = min(exact + ([ga[r.seed]] if r.seed in ga else []))
            if r.result.cost > base + 1e-9:
                violations.append(f"n={n} {name} seed {r.seed}: {r.result.cost:.4f} > {base:.4f}")
    out.append(Check(
        "improved-GA cost <= every baseline's (hungarian, capt, bottleneck, ga) on every instance",
        (not violations) if compared else None,
        f"{compared - len(violations)}/{compared} runs" + (f"; worst: {violations[0]}" if violations else ""),
    ))
    # 2. optimum for n <= 9.
    opt = list(report.optimality)
    opt_parts = []
    for n in sorted({o.n for o in opt}):
        os_ = [o for o in opt if o.n == n]
        opt_parts.append(f"n={n}: {sum(o.hit for o in os_)}/{len(os_)}")
    hits = sum(o.hit for o in opt)
    share = hits / len(opt) if opt else math.nan
    out.append(Check(
        f"improved-GA reaches the brute-force optimum for n <= 9 in >= {OPTIMUM_SHARE_TARGET:.0%} of seeds",
        (share >= OPTIMUM_SHARE_TARGET) if opt else None,
        f"{hits}/{len(opt)} = {share:.1%} ({', '.join(opt_parts)})" if opt else "not run",
    ))
    # 3. median solve time.
    for n, limit in MEDIAN_MS_TARGETS.items():
        sel = [r for r in report.rows if r.n == n and r.method == "improved-ga"]
        ts = [r.result.solve_ms for r in sel]
        med = _median(ts)
        cpu = _median([r.cpu_ms for r in sel])
        out.append(Check(
            f"improved-GA median solve time at n = {n} <= {limit:g} ms",
            (med <= limit) if ts else None,
            f"median {med:.1f} ms wall over {len(ts)} runs (max {max(ts):.1f} ms; median CPU "
            f"{cpu:.1f} ms)" if ts else "size not run",
        ))
    return out


def improvement(report: BenchReport) -> dict[str, dict]:
    """Mean % by which the improved GA's composite cost is below Hungarian's and the GA's,
    per n and overall (paired by instance, and by seed for the GA)."""
    res: dict[str, dict] = {}
    for other in ("hungarian", "ga"):
        per_n: dict[int, list[float]] = {}
        for r in report.rows:
            if r.method != "improved-ga":
                continue
            match = [
                o for o in report.rows
                if o.method == other and o.n == r.n and o.instance == r.instance
                and (other != "ga" or o.seed == r.seed)
            ]
            if not match:
                continue
            c_other = match[0].result.cost
            per_n.setdefault(r.n, []).append(100.0 * (c_other - r.result.cost) / c_other)
        allv = [v for vs in per_n.values() for v in vs]
        res[other] = {
            "overall": statistics.fmean(allv) if allv else math.nan,
            "per_n": {n: statistics.fmean(vs) for n, vs in sorted(per_n.items())},
        }
    return res


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def write_outputs(report: BenchReport, out_dir: Path) -> list[Path]:
    """Write ``runs.csv`` (every run), ``summary.csv`` (medians) and ``fig7.png``."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        runs = out_dir / "runs.csv"
        with runs.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["n", "instance", "kind", "method", "seed", "d_sum_m", "t_max_s", "crossings",
                        "cost", "min_sync_sep_m", "solve_ms", "cpu_ms", "generations", "assignment"])
            for r in report.rows:
                x = r.result
                w.writerow([r.n, r.instance, r.kind, r.method, r.seed, f"{x.d_sum_m:.4f}",
                            f"{x.t_max_s:.4f}", x.crossings, f"{x.cost:.6f}", f"{x.min_sync_sep_m:.4f}",
                            f"{x.solve_ms:.3f}", f"{r.cpu_ms:.3f}", x.generations,
                            " ".join(map(str, x.assignment))])
        summ = out_dir / "summary.csv"
        rows = summary(report)
        with summ.open("w", newline="") as f:
            if rows:
                w2 = csv.DictWriter(f, fieldnames=list(rows[0]))
                w2.writeheader()
                w2.writerows(rows)
        opt = out_dir / "optimality.csv"
        with opt.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["n", "instance", "seed", "ga_cost", "optimum_cost", "hit", "brute_force_s"])
            for o in report.optimality:
                w.writerow([o.n, o.instance, o.seed, f"{o.ga_cost:.6f}", f"{o.optimum_cost:.6f}",
                            int(o.hit), f"{o.brute_force_s:.3f}"])
        png = out_dir / "fig7.png"
        _plot(report, rows, png)
    except OSError as exc:
        raise LogError(f"cannot write benchmark output to {out_dir}: {exc}") from None
    return [runs, summ, opt, png]


def _plot(report: BenchReport, rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("d_sum_m", "(a) total distance [m]", False),
        ("solve_ms", "(b) solve time [ms]", True),
        ("crossings", "(c) trajectory crossings", False),
        ("cost", "composite cost", False),
        ("min_sync_sep_m", "min synchronous separation [m]", False),
        ("t_max_s", "makespan t_max [s]", False),
    ]
    fig, axes2 = plt.subplots(2, 3, figsize=(14, 8))
    axes = axes2.ravel()
    for ax, (key, title, logy) in zip(axes, panels):
        for m in report.methods():
            pts = [(r["n"], r[key]) for r in rows if r["method"] == m]
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, ys, marker="o", label=m)
        ax.set_title(title)
        ax.set_xlabel("vehicles n")
        if logy:
            ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Target assignment, medians over instances and seeds (cf. paper Fig. 7)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render_report(report: BenchReport, console) -> None:  # noqa: ANN001 (rich Console)
    """Print the Fig. 7 table, the target checks and the closing note."""
    from rich.table import Table

    from rich import box

    table = Table(
        title="gcs bench assign: medians over instances x seeds (cf. paper Fig. 7)",
        box=box.SIMPLE_HEAD, padding=(0, 1),
    )
    for col in ("n", "method", "runs", "d_sum m", "t_max s", "solve ms", "cross", "cost", "sep m"):
        table.add_column(col, justify="left" if col == "method" else "right", no_wrap=True)
    last_n = None
    for r in summary(report):
        if last_n is not None and r["n"] != last_n:
            table.add_section()
        last_n = r["n"]
        table.add_row(
            str(r["n"]), r["method"], str(r["runs"]), f"{r['d_sum_m']:.1f}", f"{r['t_max_s']:.2f}",
            f"{r['solve_ms']:.1f}", f"{r['crossings']:g}", f"{r['cost']:.4f}", f"{r['min_sync_sep_m']:.2f}",
        )
    # A pipe gets 80 columns by default, which would cut figures: print the table wider there.
    out = console
    if not console.is_terminal and console.width < 100:
        from rich.console import Console

        out = Console(width=100, highlight=False)
    out.print(table)
    for c in checks(report):
        tag = {True: "[bold green]PASS[/]", False: "[bold red]FAIL[/]", None: "[yellow]N/A [/]"}[c.passed]
        console.print(f"{tag} {c.name}: {c.detail}", highlight=False, soft_wrap=True)
    imp = improvement(report)
    parts = []
    for other, label in (("hungarian", "Hungarian"), ("ga", "the ordinary GA")):
        d = imp[other]
        per = ", ".join(f"n={n}: {v:.1f}%" for n, v in d["per_n"].items())
        parts.append(f"{d['overall']:.1f}% lower than {label} ({per})")
    console.print(
        "Improved-GA composite cost, mean paired reduction: " + "; ".join(parts)
        + ". The paper claims 23 %.",
        highlight=False, soft_wrap=True,
    )
    load = _load_avg()
    console.print(
        f"bench wall time {report.wall_s:.1f} s" + (f"; 1-min load average at the end {load:.2f}" if load is not None else ""),
        highlight=False,
    )


def _load_avg() -> float | None:
    import os

    try:
        return os.getloadavg()[0]
    except OSError:
        return None

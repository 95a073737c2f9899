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

Two variants of the improved GA are reported side by side on the same instances and seeds:
``paper-ga`` (§2 exactly as published: random initial population, no local search) and
``improved-ga`` (ours: seeded with the Hungarian, CAPT and bottleneck answers and polished by
swap descent). Ours is never costlier than those three baselines *by construction*; that line is
labelled so and is not a result. What is measured: brute-force optimality, paired cost against
every baseline (median %, wins/ties/losses) and solve time, for each variant.
"""

from __future__ import annotations

import csv
import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from core.assign import (
    EXACT_METHODS,
    GA_METHODS,
    METHODS,
    AssignmentResult,
    GaConfig,
    assign,
    brute_force_optimum,
)
from core.errors import ConfigError, LogError
from gcs.catalog import resolve_formation

#: The two improved-GA variants compared, with their labels: as published, and with our additions.
VARIANTS = {
    "paper-ga": "paper GA (as published)",
    "improved-ga": "ours (+ baseline seeds, + swap descent)",
}
#: What each variant is compared with, paired by instance (and by seed for the ordinary GA).
BASELINES = (*EXACT_METHODS, "ga")
#: Two costs closer than this are a tie.
TIE_TOL = 1e-9
#: The paper's claim (abstract): the improved GA's cost is 23 % below the other algorithms'.
PAPER_CLAIM_PCT = 23.0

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
    paper_variant: bool = True  #: also run ``paper-ga`` (the GA as published)
    #: ``paper-ga`` is run up to this n (at n = 100 it takes seconds per run).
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
    method: str  #: "paper-ga" or "improved-ga"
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
        return [m for m in METHODS if m in present]

    def variants(self) -> list[str]:
        """The improved-GA variants present (in rows or in the optimality check)."""
        present = {r.method for r in self.rows} | {o.method for o in self.optimality}
        return [v for v in VARIANTS if v in present]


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


def _paper_runs(settings: BenchSettings, n: int) -> bool:
    return settings.paper_variant and n <= settings.paper_variant_max_n


def run_bench(
    settings: BenchSettings, progress: Callable[[int, int, str], None] | None = None
) -> BenchReport:
    """Run every method on every instance and the brute-force optimality check."""
    t0 = time.perf_counter()
    cfg = settings.config
    plan: list[tuple[Instance, str, int]] = []
    for n in settings.sizes:
        methods = [m for m in METHODS if m != "paper-ga" or _paper_runs(settings, n)]
        for inst in instances_for(n, settings):
            for m in methods:
                for s in (range(settings.seeds) if m in GA_METHODS else (-1,)):
                    plan.append((inst, m, s))
    opt_plan = [
        (n, k) for n in settings.optimality_sizes for k in range(settings.optimality_instances)
    ]
    total = len(plan) + len(opt_plan)
    done = 0
    # Warm-up (first-call allocations; assign() itself imports scipy before its clock).
    warm = random_instance(8, 99)
    assign(warm.start_enu_m, warm.goal_enu_m, "improved-ga", cfg, 0)
    rows = []
    for inst, m, s in plan:
        if progress:
            progress(done, total, f"n={inst.n} {inst.name} {m}" + (f" seed {s}" if s >= 0 else ""))
        c0 = time.process_time()
        res = assign(inst.start_enu_m, inst.goal_enu_m, m, cfg, max(s, 0))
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
        # Both variants on the same instances and seeds.
        for m in (v for v in VARIANTS if v != "paper-ga" or settings.paper_variant):
            for s in range(settings.optimality_seeds):
                res = assign(inst.start_enu_m, inst.goal_enu_m, m, cfg, s)
                opt_rows.append(OptimalityRow(m, n, k, s, res.cost, best, tb))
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
class Paired:
    """A variant's cost against one baseline's, paired run by run.

    ``diff_pct`` is ``100 (variant - baseline) / baseline`` per pair: negative means the variant
    is cheaper. A win is a variant cost more than ``TIE_TOL`` below the baseline's.
    """

    variant: str
    baseline: str
    diff_pct: tuple[float, ...]
    wins: int
    ties: int
    losses: int

    @property
    def runs(self) -> int:
        return len(self.diff_pct)

    @property
    def median_pct(self) -> float:
        return _median(list(self.diff_pct))

    @property
    def mean_pct(self) -> float:
        return statistics.fmean(self.diff_pct) if self.diff_pct else math.nan


def paired(report: BenchReport, variant: str, baseline: str, sizes: tuple[int, ...]) -> Paired:
    """Pair every run of ``variant`` at the given sizes with ``baseline`` on the same instance
    (and the same seed when the baseline is a GA)."""
    base: dict[tuple, float] = {
        (r.n, r.instance, r.seed if baseline in GA_METHODS else -1): r.result.cost
        for r in report.rows if r.method == baseline
    }
    diffs: list[float] = []
    wins = ties = losses = 0
    for r in report.rows:
        if r.method != variant or r.n not in sizes:
            continue
        key = (r.n, r.instance, r.seed if baseline in GA_METHODS else -1)
        if key not in base:
            continue
        c_v, c_b = r.result.cost, base[key]
        diffs.append(100.0 * (c_v - c_b) / c_b)
        if c_v < c_b - TIE_TOL:
            wins += 1
        elif c_v > c_b + TIE_TOL:
            losses += 1
        else:
            ties += 1
    return Paired(variant, baseline, tuple(diffs), wins, ties, losses)


def common_sizes(report: BenchReport) -> tuple[int, ...]:
    """Sizes at which every variant present ran (the fair ground for an "all n" figure)."""
    sizes = [
        n for n in report.settings.sizes
        if all(any(r.n == n and r.method == v for r in report.rows) for v in report.variants())
    ]
    return tuple(sizes)


def comparison(report: BenchReport) -> list[dict]:
    """Per variant and n (then ``"all"``: over :func:`common_sizes`): runs, paired cost against
    each baseline, and solve time median/max [ms]."""
    out = []
    groups = [(n, (n,)) for n in report.settings.sizes]
    common = common_sizes(report)
    if len(common) > 1:
        groups.append(("all", common))
    for label, sizes in groups:
        for v in report.variants():
            rs = [r for r in report.rows if r.method == v and r.n in sizes]
            if not rs:
                continue
            ts = [r.result.solve_ms for r in rs]
            out.append({
                "n": label, "method": v, "runs": len(rs),
                "vs": {b: paired(report, v, b, sizes) for b in BASELINES},
                "solve_ms_median": _median(ts), "solve_ms_max": max(ts),
            })
    return out


def optimality_rates(report: BenchReport) -> dict[str, dict[int, tuple[int, int]]]:
    """Per variant and n: (hits, runs) of the brute-force optimality check."""
    out: dict[str, dict[int, tuple[int, int]]] = {}
    for v in report.variants():
        per_n: dict[int, tuple[int, int]] = {}
        for n in sorted({o.n for o in report.optimality if o.method == v}):
            os_ = [o for o in report.optimality if o.method == v and o.n == n]
            per_n[n] = (sum(o.hit for o in os_), len(os_))
        out[v] = per_n
    return out


@dataclass(frozen=True)
class Check:
    name: str
    passed: bool | None  #: None: not measured with these settings
    detail: str
    #: True: the property holds by construction (shown as such when it holds, never as PASS)
    by_construction: bool = False


def checks(report: BenchReport) -> list[Check]:
    """The issue's targets as PASS/FAIL lines with figures, for each variant."""
    out: list[Check] = []
    # Ours <= the exact baselines: by construction (they are in its initial population and the
    # elites keep them). A failure here is a bug, not a finding.
    exact = {
        (r.n, r.instance): min(o.result.cost for o in report.rows
                               if o.method in EXACT_METHODS and (o.n, o.instance) == (r.n, r.instance))
        for r in report.rows if r.method == "improved-ga"
    }
    ours = [r for r in report.rows if r.method == "improved-ga"]
    bad = [r for r in ours if r.result.cost > exact[(r.n, r.instance)] + TIE_TOL]
    out.append(Check(
        "ours <= hungarian, capt, bottleneck (seeded with their answers)",
        (not bad) if ours else None,
        f"{len(ours) - len(bad)}/{len(ours)} runs",
        by_construction=True,
    ))
    rates = optimality_rates(report)
    for v in report.variants():
        per_n = rates.get(v, {})
        hits = sum(h for h, _ in per_n.values())
        runs = sum(t for _, t in per_n.values())
        share = hits / runs if runs else math.nan
        parts = ", ".join(f"n={n}: {h}/{t}" for n, (h, t) in per_n.items())
        out.append(Check(
            f"{v} reaches the brute-force optimum for n <= 9 in >= {OPTIMUM_SHARE_TARGET:.0%} of seeds",
            (share >= OPTIMUM_SHARE_TARGET) if runs else None,
            f"{hits}/{runs} = {share:.1%} ({parts})" if runs else "not run",
        ))
    for v in report.variants():
        for n, limit in MEDIAN_MS_TARGETS.items():
            sel = [r for r in report.rows if r.n == n and r.method == v]
            ts = [r.result.solve_ms for r in sel]
            cpu = _median([r.cpu_ms for r in sel])
            out.append(Check(
                f"{v} median solve time at n = {n} <= {limit:g} ms",
                (_median(ts) <= limit) if ts else None,
                f"median {_median(ts):.1f} ms wall over {len(ts)} runs (max {max(ts):.1f} ms; median "
                f"CPU {cpu:.1f} ms)" if ts else "size not run for this variant",
            ))
    return out


def improvement(report: BenchReport) -> dict[str, dict[str, dict]]:
    """Per variant and baseline: mean and median % by which the variant's composite cost is
    *below* the baseline's (paired), per n and over :func:`common_sizes`."""
    res: dict[str, dict[str, dict]] = {}
    common = common_sizes(report)
    for v in report.variants():
        res[v] = {}
        for b in BASELINES:
            per_n = {}
            for n in report.settings.sizes:
                p = paired(report, v, b, (n,))
                if p.runs:
                    per_n[n] = -p.mean_pct
            allp = paired(report, v, b, common)
            res[v][b] = {
                "overall": -allp.mean_pct, "overall_median": -allp.median_pct,
                "sizes": common, "per_n": per_n,
            }
    return res


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def write_outputs(report: BenchReport, out_dir: Path) -> list[Path]:
    """Write ``runs.csv`` (every run), ``summary.csv`` (medians), ``optimality.csv``,
    ``compare.csv`` (paired costs of each variant against each baseline) and ``fig7.png``."""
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
            w.writerow(["method", "n", "instance", "seed", "ga_cost", "optimum_cost", "hit",
                        "brute_force_s"])
            for o in report.optimality:
                w.writerow([o.method, o.n, o.instance, o.seed, f"{o.ga_cost:.6f}",
                            f"{o.optimum_cost:.6f}", int(o.hit), f"{o.brute_force_s:.3f}"])
        comp = out_dir / "compare.csv"
        with comp.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["n", "method", "baseline", "runs", "wins", "ties", "losses",
                        "median_diff_pct", "mean_diff_pct", "solve_ms_median", "solve_ms_max"])
            for c in comparison(report):
                for b, pr in c["vs"].items():
                    w.writerow([c["n"], c["method"], b, pr.runs, pr.wins, pr.ties, pr.losses,
                                f"{pr.median_pct:.4f}", f"{pr.mean_pct:.4f}",
                                f"{c['solve_ms_median']:.3f}", f"{c['solve_ms_max']:.3f}"])
        png = out_dir / "fig7.png"
        _plot(report, rows, png)
    except OSError as exc:
        raise LogError(f"cannot write benchmark output to {out_dir}: {exc}") from None
    return [runs, summ, opt, comp, png]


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


def _table(title: str, columns: Sequence[str]):  # noqa: ANN202 (rich Table, imported late)
    """A bench table: ``method`` left-aligned, figures right-aligned."""
    from rich import box
    from rich.table import Table

    t = Table(title=title, box=box.SIMPLE_HEAD, padding=(0, 1))
    for col in columns:
        t.add_column(col, justify="left" if col == "method" else "right", no_wrap=True)
    return t


def render_report(report: BenchReport, console) -> None:  # noqa: ANN001 (rich Console)
    """Print the Fig. 7 table, the paper-GA vs ours comparison, the checks and the 23 % claim."""
    from rich.console import Console

    # A pipe gets 80 columns by default, which would cut figures: print tables wider there.
    out = console
    if not console.is_terminal and console.width < 132:
        out = Console(width=132, highlight=False)

    table = _table("gcs bench assign: medians over instances x seeds (cf. paper Fig. 7)",
                   ("n", "method", "runs", "d_sum m", "t_max s", "solve ms", "cross", "cost", "sep m"))
    last_n = None
    for r in summary(report):
        if last_n is not None and r["n"] != last_n:
            table.add_section()
        last_n = r["n"]
        table.add_row(
            str(r["n"]), r["method"], str(r["runs"]), f"{r['d_sum_m']:.1f}", f"{r['t_max_s']:.2f}",
            f"{r['solve_ms']:.1f}", f"{r['crossings']:g}", f"{r['cost']:.4f}", f"{r['min_sync_sep_m']:.2f}",
        )
    out.print(table)

    legend = "; ".join(f"{v} = {label}" for v, label in VARIANTS.items() if v in report.variants())
    common = common_sizes(report)
    if len(common) > 1:
        legend += f"; all = n in {{{', '.join(map(str, common))}}} (sizes every variant ran)"
    comp = _table("paper GA vs ours: cost vs each baseline, median % (- = cheaper) and wins/ties/losses",
                  ("n", "method", "runs", *(f"vs {b}" for b in BASELINES), "ms med", "ms max"))
    last = None
    for c in comparison(report):
        if last is not None and c["n"] != last:
            comp.add_section()
        last = c["n"]
        cells = [f"{p.median_pct:+.1f}% {p.wins}/{p.ties}/{p.losses}" if p.runs else "-"
                 for p in c["vs"].values()]
        comp.add_row(str(c["n"]), c["method"], str(c["runs"]), *cells,
                     f"{c['solve_ms_median']:.1f}", f"{c['solve_ms_max']:.1f}")
    out.print(comp)
    console.print(legend, highlight=False, soft_wrap=True)

    for c in checks(report):
        if c.by_construction and c.passed:
            tag = "[cyan]BY CONSTRUCTION[/]"
        else:
            tag = {True: "[bold green]PASS[/]", False: "[bold red]FAIL[/]", None: "[yellow]N/A [/]"}[c.passed]
        console.print(f"{tag} {c.name}: {c.detail}", highlight=False, soft_wrap=True)
    imp = improvement(report)
    for v in report.variants():
        d = imp[v]["ga"]
        if not d["per_n"]:
            continue
        per = ", ".join(f"n={n}: {x:.1f}%" for n, x in d["per_n"].items())
        sizes = d["sizes"]
        span = f"n in {{{', '.join(map(str, sizes))}}}" if sizes else "no common sizes"
        console.print(
            f"{v} composite cost vs the ordinary GA, paired: mean {d['overall']:.1f}% lower, "
            f"median {d['overall_median']:.1f}% lower over {span}; mean per n: {per}. "
            f"The paper claims {PAPER_CLAIM_PCT:g} %.",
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

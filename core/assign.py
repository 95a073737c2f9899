"""Target assignment (paper §2): the improved GA and its baselines on one composite cost.

``assign(start, goal, method)`` maps each vehicle (row of ``start_enu_m``) to a target (row of
``goal_enu_m``) and reports, for every method alike:

- ``d_sum_m``: total straight-line distance, eq. (2) [m];
- ``t_max_s``: makespan at the constant speed ``config.speed_mps``, eq. (3) [s];
- ``crossings``: trajectory pairs crossing by the least-squares test, eqs. (4)–(9);
- ``cost``: the composite cost ``a1 d_sum/D + a2 t_max/T + a3 m_cross/n`` where D and T are
  d_sum and t_max of the Hungarian (minimum total distance) answer of the same instance
  (defaults a1 = a2 = a3 = 1, eps = 1.5 m = the DMPC safety radius, v = 5 m/s); the GA's
  fitness is ``k - cost`` (eq. (10));
- ``min_sync_sep_m``: the smallest distance between two vehicles when all fly straight lines at
  constant speeds, leaving together and arriving together (not in the paper).

Methods: ``improved-ga`` (§2 plus our additions), ``paper-ga`` (§2 exactly as published),
``ga`` (ordinary GA of §4.1), ``hungarian`` (scipy ``linear_sum_assignment`` on distances),
``capt`` (on squared distances, Turpin et al.), ``bottleneck`` (minimum makespan, then minimum
total distance among those).

``improved-ga`` by default goes beyond the paper in two documented ways (``GaConfig``):
``seed_with_baselines`` puts the three exact baselines' answers into the initial population, so
the result is never worse than any of them *by construction*; ``local_search`` polishes those
seeds, every new best and the final answer by pairwise-swap descent. ``paper-ga`` is the same
GA with both forced off, whatever the config says: a random initial population, no descent.

``solve_ms`` is the wall time of the method: the solver call alone for the exact methods; for
the GAs everything they do (cost model and tables, seeds, generations, local search). It never
includes importing scipy: :func:`load_solvers` does that before the clock starts (scipy is not
imported at module level because every ``gcs`` command imports this module, and scipy.optimize
costs ~0.5 s); the one-off import time is reported apart as ``startup_ms``.
"""

from __future__ import annotations

import importlib
import itertools
import math
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np

from core.assign_cost import CostModel, Weights, build_cost_model, min_sync_separation_m
from core.assign_ga import GaConfig, run_ga, swap_descent
from core.config import LIMITS, SAFETY
from core.errors import ConfigError, InputError

__all__ = [
    "METHODS",
    "GA_METHODS",
    "EXACT_METHODS",
    "AssignmentResult",
    "GaConfig",
    "assign",
    "assign_all",
    "brute_force_optimum",
    "cost_model",
    "hungarian",
    "capt",
    "bottleneck",
    "load_solvers",
    "score_assignment",
]

#: Method names accepted by :func:`assign`, in the order the benchmark reports them.
METHODS = ("improved-ga", "paper-ga", "ga", "hungarian", "capt", "bottleneck")

#: The stochastic methods (run once per seed) and the exact ones (one answer per instance).
GA_METHODS = ("improved-ga", "paper-ga", "ga")
EXACT_METHODS = ("hungarian", "capt", "bottleneck")

#: Modules the exact solvers need; :func:`load_solvers` imports them before any clock starts.
SOLVER_MODULES = ("scipy.optimize", "scipy.sparse", "scipy.sparse.csgraph")

#: Largest n :func:`brute_force_optimum` accepts (10! = 3.6 M permutations).
BRUTE_FORCE_MAX_N = 10


@dataclass(frozen=True)
class AssignmentResult:
    """One assignment and its metrics (see the module docstring for units and meaning)."""

    method: str
    assignment: tuple[int, ...]  #: target index for each vehicle index
    d_sum_m: float
    t_max_s: float
    crossings: int
    cost: float
    min_sync_sep_m: float
    weights: dict = field(default_factory=dict)  #: {"a1", "a2", "a3"}
    solve_ms: float = 0.0  #: wall time of the method itself (incl. the Hungarian normaliser)
    generations: int = 0  #: GA generations run (0 for exact methods)
    eps_m: float = SAFETY.r_min_m
    speed_mps: float = LIMITS.vel_max_xy_mps
    norm_d_sum_m: float = 0.0  #: D of the composite cost [m]
    norm_t_max_s: float = 0.0  #: T of the composite cost [s]
    #: one-off import of the solver libraries done by this call before its clock [ms]
    startup_ms: float = 0.0

    def to_dict(self) -> dict:
        """JSON-ready dict (the ``gcs assign --json`` shape plus the extra fields)."""
        return {
            "method": self.method,
            "assignment": list(self.assignment),
            "d_sum_m": self.d_sum_m,
            "t_max_s": self.t_max_s,
            "crossings": self.crossings,
            "cost": self.cost,
            "min_sync_sep_m": self.min_sync_sep_m,
            "weights": dict(self.weights),
            "solve_ms": self.solve_ms,
            "generations": self.generations,
            "eps_m": self.eps_m,
            "speed_mps": self.speed_mps,
            "norm_d_sum_m": self.norm_d_sum_m,
            "norm_t_max_s": self.norm_t_max_s,
            "startup_ms": self.startup_ms,
        }


# --------------------------------------------------------------------------------------------
# Exact baselines
# --------------------------------------------------------------------------------------------


def _dist(start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    return np.linalg.norm(start[:, None, :] - goal[None, :, :], axis=-1)


def load_solvers() -> float:
    """Import the solver libraries (:data:`SOLVER_MODULES`) if not yet imported.

    Returns the time it took [ms]: 0.0 once they are loaded. :func:`assign` calls this before
    starting its clock, so ``solve_ms`` never contains an import.
    """
    missing = [m for m in SOLVER_MODULES if m not in sys.modules]
    if not missing:
        return 0.0
    t0 = time.perf_counter()
    for name in missing:
        importlib.import_module(name)
    return (time.perf_counter() - t0) * 1e3


def hungarian(dist_m: np.ndarray) -> np.ndarray:
    """Minimum total distance assignment (scipy ``linear_sum_assignment``)."""
    from scipy.optimize import linear_sum_assignment  # cheap after load_solvers()

    rows, cols = linear_sum_assignment(dist_m)
    out = np.empty(dist_m.shape[0], dtype=np.int64)
    out[rows] = cols
    return out


def capt(dist_m: np.ndarray) -> np.ndarray:
    """CAPT: minimum sum of *squared* distances."""
    return hungarian(dist_m * dist_m)


def bottleneck(dist_m: np.ndarray) -> np.ndarray:
    """Minimum makespan assignment: the smallest threshold admitting a perfect matching on edges
    ``d <= threshold`` (binary search over the sorted distinct distances), then the minimum
    total distance among the assignments using only those edges."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_bipartite_matching

    n = dist_m.shape[0]
    if n == 0:
        return np.empty(0, dtype=np.int64)
    values = np.unique(dist_m)
    # The makespan is at least the largest row/column minimum: start the search there.
    lo = int(np.searchsorted(values, max(dist_m.min(axis=1).max(), dist_m.min(axis=0).max())))
    hi = values.size - 1
    while lo < hi:
        mid = (lo + hi) // 2
        graph = csr_matrix(dist_m <= values[mid])
        match = maximum_bipartite_matching(graph, perm_type="column")
        if np.all(match >= 0):
            hi = mid
        else:
            lo = mid + 1
    thr = values[lo]
    big = dist_m.sum() + 1.0
    masked = np.where(dist_m <= thr, dist_m, big)
    return hungarian(masked)


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def _check_inputs(start_enu_m: np.ndarray, goal_enu_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    start = np.asarray(start_enu_m, dtype=float)
    goal = np.asarray(goal_enu_m, dtype=float)
    for name, arr in (("start", start), ("goal", goal)):
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise InputError(f"{name} positions must have shape (n, 3), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{name} positions contain NaN or inf")
    if start.shape[0] != goal.shape[0]:
        raise InputError(
            f"vehicle count mismatch: {start.shape[0]} start positions but {goal.shape[0]} targets"
        )
    if start.shape[0] == 0:
        raise InputError("no vehicles to assign")
    return start, goal


def cost_model(
    start_enu_m: np.ndarray, goal_enu_m: np.ndarray, config: GaConfig | None = None
) -> CostModel:
    """The composite-cost model of an instance (normalised by its Hungarian answer)."""
    config = config or GaConfig()
    start, goal = _check_inputs(start_enu_m, goal_enu_m)
    ref = hungarian(_dist(start, goal))
    return build_cost_model(
        start, goal, ref, Weights(config.a1, config.a2, config.a3), config.eps_m, config.speed_mps
    )


def _result(
    method: str, model: CostModel, perm: np.ndarray, solve_ms: float, generations: int = 0
) -> AssignmentResult:
    perm = np.asarray(perm, dtype=np.int64)
    d_sum, t_max, cross, cost = model.evaluate(perm[None, :])
    return AssignmentResult(
        method=method,
        assignment=tuple(int(x) for x in perm),
        d_sum_m=float(d_sum[0]),
        t_max_s=float(t_max[0]),
        crossings=int(cross[0]),
        cost=float(cost[0]),
        min_sync_sep_m=min_sync_separation_m(model.start_enu_m, model.goal_enu_m[perm]),
        weights=model.weights.as_dict(),
        solve_ms=solve_ms,
        generations=generations,
        eps_m=model.eps_m,
        speed_mps=model.speed_mps,
        norm_d_sum_m=model.norm_d_m,
        norm_t_max_s=model.norm_t_s,
    )


def assign(
    start_enu_m: np.ndarray,
    goal_enu_m: np.ndarray,
    method: str = "improved-ga",
    config: GaConfig | None = None,
    seed: int = 0,
) -> AssignmentResult:
    """Assign every vehicle a target with ``method`` (one of :data:`METHODS`).

    Parameters
    ----------
    start_enu_m, goal_enu_m : array (n, 3)
        Vehicle positions and target points [m, fleet ENU frame].
    method : str
        ``improved-ga`` (default), ``paper-ga``, ``ga``, ``hungarian``, ``capt`` or
        ``bottleneck``.
    config : GaConfig, optional
        GA settings and the cost's weights, eps and speed (defaults documented on GaConfig).
        For ``paper-ga`` its ``seed_with_baselines`` and ``local_search`` are ignored (off).
    seed : int
        Seed of the GA's random generator; the same seed gives the same answer.

    Raises
    ------
    ConfigError
        Unknown method.
    InputError
        Bad shapes, NaN/inf, or different numbers of vehicles and targets.
    """
    if method not in METHODS:
        raise ConfigError(f"unknown assignment method {method!r}; known: {', '.join(METHODS)}")
    config = config or GaConfig()
    if method == "paper-ga":
        config = replace(config, seed_with_baselines=False, local_search=False)
    start, goal = _check_inputs(start_enu_m, goal_enu_m)
    startup_ms = load_solvers()  # before the clock: solve_ms must not time an import
    t0 = time.perf_counter()
    dist = _dist(start, goal)
    exact = {"hungarian": hungarian, "capt": capt, "bottleneck": bottleneck}
    if method in exact:
        # solve_ms of an exact method is the solver alone; the metrics are computed after.
        perm = exact[method](dist)
        solve_ms = (time.perf_counter() - t0) * 1e3
        model = build_cost_model(
            start, goal, perm if method == "hungarian" else hungarian(dist),
            Weights(config.a1, config.a2, config.a3), config.eps_m, config.speed_mps,
        )
        return replace(_result(method, model, perm, solve_ms), startup_ms=startup_ms)
    # A GA's solve time includes building its cost model (Hungarian normaliser, tables).
    ref = hungarian(dist)
    model = build_cost_model(
        start, goal, ref, Weights(config.a1, config.a2, config.a3), config.eps_m, config.speed_mps
    )
    rng = np.random.default_rng(seed)
    improved = method in ("improved-ga", "paper-ga")
    seeds: list[np.ndarray] = []
    if improved and config.seed_with_baselines:
        seeds = [ref, capt(dist), bottleneck(dist)]
        if config.local_search:
            # Beyond the paper: start the GA from the swap-local optima of the baselines too.
            seeds = seeds + [swap_descent(model, s) for s in seeds]
    polish = (lambda p: swap_descent(model, p)) if improved and config.local_search else None
    run = run_ga(model, config, rng, improved=improved, seeds=seeds or None, polish=polish)
    perm, generations = run.best, run.generations
    if improved:
        if config.local_search:
            perm = swap_descent(model, perm)
        if seeds:
            # Never worse than a seed (the elites keep them; this is only a guard).
            cand = np.stack([perm, *seeds])
            perm = cand[int(np.argmin(model.cost(cand)))]
    solve_ms = (time.perf_counter() - t0) * 1e3
    return replace(_result(method, model, perm, solve_ms, generations), startup_ms=startup_ms)


def score_assignment(
    start_enu_m: np.ndarray,
    goal_enu_m: np.ndarray,
    assignment: np.ndarray,
    config: GaConfig | None = None,
    method: str = "fixed",
) -> AssignmentResult:
    """Metrics of a given assignment (e.g. vehicle i -> slot i) on the same cost as ``assign``."""
    model = cost_model(start_enu_m, goal_enu_m, config)
    perm = np.asarray(assignment, dtype=np.int64)
    if perm.shape != (model.n,) or sorted(perm.tolist()) != list(range(model.n)):
        raise InputError(f"assignment must be a permutation of 0..{model.n - 1}")
    return _result(method, model, perm, 0.0)


def assign_all(
    start_enu_m: np.ndarray,
    goal_enu_m: np.ndarray,
    methods: tuple[str, ...] = METHODS,
    config: GaConfig | None = None,
    seed: int = 0,
) -> dict[str, AssignmentResult]:
    """Run several methods on one instance (same cost model for all)."""
    return {m: assign(start_enu_m, goal_enu_m, m, config, seed) for m in methods}


def brute_force_optimum(
    start_enu_m: np.ndarray,
    goal_enu_m: np.ndarray,
    config: GaConfig | None = None,
    chunk: int = 40_320,
) -> tuple[np.ndarray, float]:
    """Exact minimum of the composite cost over all n! assignments (n <= 10), vectorised in
    chunks of permutations. Returns ``(assignment, cost)``; ties go to the first in
    lexicographic order."""
    model = cost_model(start_enu_m, goal_enu_m, config)
    n = model.n
    if n > BRUTE_FORCE_MAX_N:
        raise InputError(f"brute force is limited to n <= {BRUTE_FORCE_MAX_N}, got n = {n}")
    best_cost = math.inf
    best = np.arange(n)
    it = itertools.permutations(range(n))
    while True:
        block = list(itertools.islice(it, chunk))
        if not block:
            break
        pop = np.array(block, dtype=np.int64)
        c = model.cost(pop)
        i = int(np.argmin(c))
        if c[i] < best_cost:
            best_cost, best = float(c[i]), pop[i].copy()
    return best, best_cost

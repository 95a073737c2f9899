"""The paper's improved genetic algorithm (§2) and the ordinary GA it is compared with (§4.1).

Encoding (§2.1): a chromosome is a permutation ``chrom`` of ``0..n-1``; vehicle ``i`` flies to
target ``chrom[i]``. A population is an ``(P, n)`` int array. All operators are vectorised over
the population; every random draw comes from one ``numpy.random.Generator`` so a run is
reproducible from its seed.

Improved GA, one generation (Fig. 6):

1. fitness ``f = k - cost`` (eq. (10)), cost the composite cost of :mod:`core.assign_cost`;
2. the top ``elite_fraction`` (5 %) are kept as they are; the rest are drawn by roulette with
   ``P_i = f_i / sum f`` (eq. (11));
3. non-elite individuals are paired and crossed with two-point PMX (§2.4) with the adaptive
   probability of eq. (14), then mutated by reversal with the adaptive probability of eq. (15);
4. duplicates are removed by Rabin–Karp hashing (eqs. (12)–(13)) and replaced by random
   permutations (§2.3), so the population never holds two equal chromosomes. By default this
   runs on the new generation (``dedup_stage="offspring"``); ``"selection"`` runs it between
   steps 2 and 3 instead (see :class:`GaConfig`).

The ordinary GA uses the same selection, PMX and reversal, but fixed ``P_c``/``P_m``, no
de-duplication, and a fitness without the crossing term.

Beyond the paper (both on by default for ``improved-ga`` in :func:`core.assign.assign`, both
off for ``paper-ga``): the initial population holds the Hungarian, CAPT and bottleneck answers,
and a pairwise-swap local search (:func:`swap_descent`) polishes those seeds, every new best and
the final answer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from core.assign_cost import CostModel
from core.config import LIMITS, SAFETY
from core.errors import ConfigError

#: Default modulus of eq. (13): the Mersenne prime 2^31 - 1 ("mapped to the int range"). Powers
#: are kept below it, so ``value * power`` sums fit in int64 for n up to ~10^6.
DEFAULT_HASH_PRIME = 2_147_483_647

#: Stages at which the hash de-duplication can run (see GaConfig.dedup_stage).
DEDUP_STAGES = ("offspring", "selection")

#: Default k of eq. (10): this multiple of the lowest cost in the initial population.
K_FACTOR = 1.5


@dataclass(frozen=True)
class GaConfig:
    """Settings of the improved GA, its ordinary-GA baseline and the composite cost.

    Attributes
    ----------
    population : int
        Individuals per generation (>= 4).
    generations : int
        Maximum number of generations (>= 1).
    pc1, pc2 : float
        Crossover probability for below-average individuals (pc1) and for the best one (pc2),
        eq. (14); ``0 <= pc2 <= pc1 <= 1``.
    pm1, pm2 : float
        Mutation probability likewise, eq. (15); ``0 <= pm2 <= pm1 <= 1``.
    elite_fraction : float
        Share of the population kept unchanged each generation (paper: 5 %); at least one.
    a1, a2, a3 : float
        Weights of ``d_sum/D``, ``t_max/T`` and ``m_cross/n`` in the composite cost (>= 0).
    eps_m : float
        Per-axis tolerance of the crossing test, eq. (9) [m]; default: the DMPC safety radius
        ``SAFETY.r_min_m``.
    speed_mps : float
        Constant flight speed used for t_max, eq. (3) [m/s]; default ``LIMITS.vel_max_xy_mps``.
    fitness_k : float or None
        The bounding constant k of eq. (10). None: ``K_FACTOR`` (1.5) times the lowest cost in
        the initial population, fixed for the run; individuals costlier than k get a tiny
        fitness (roulette needs f > 0).
    seed_with_baselines : bool
        Put the Hungarian, CAPT and bottleneck answers into the initial population (beyond the
        paper), so the result is never worse than any of them. Default on.
    stall_generations : int or None
        Stop early when the best cost has not improved for this many generations (0: never).
        None (default): 100 for 15 < n <= 50, else 50. Measured on ``gcs bench assign``: below
        n = 16 the search converges well within 50; at n = 20 a longer window still finds
        improvements; from n = 50 on no run improved after its seeds, so a long window only
        costs time.
    local_search : bool
        Beyond the paper: pairwise-swap (2-opt) descent on the composite cost, applied to the
        baseline seeds (added to the initial population) and to the final best. Default on;
        off gives the paper's GA alone.
    hash_prime : int
        The modulus P of eq. (13) (a prime; small values force collisions in tests).
    ga_pc, ga_pm : float
        Fixed crossover/mutation probability of the ordinary GA baseline.
    dedup_stage : {"offspring", "selection"}
        Where the hash de-duplication of §2.3 runs. "offspring" (default): on each new
        generation after selection, crossover and mutation, so the population is "propagated
        without duplicates" (abstract) and the copies that roulette made and variation left
        unchanged are replaced by random permutations. "selection": right after the roulette
        draw, before variation (the most literal reading of §2.3); this removes every repeated
        draw, so near-copies of good individuals never form and the GA degrades to little more
        than random search (measured: worse than the ordinary GA from n = 13 on).
    """

    population: int = 60
    generations: int = 400
    pc1: float = 0.9
    pc2: float = 0.6
    pm1: float = 0.2
    pm2: float = 0.05
    elite_fraction: float = 0.05
    a1: float = 1.0
    a2: float = 1.0
    a3: float = 1.0
    eps_m: float = SAFETY.r_min_m
    speed_mps: float = LIMITS.vel_max_xy_mps
    fitness_k: float | None = None
    seed_with_baselines: bool = True
    stall_generations: int | None = None
    local_search: bool = True
    hash_prime: int = DEFAULT_HASH_PRIME
    ga_pc: float = 0.8
    ga_pm: float = 0.1
    dedup_stage: str = "offspring"

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise ConfigError(f"invalid GA config: {msg}")

        if not isinstance(self.population, int) or self.population < 4:
            bad(f"population must be an integer >= 4, got {self.population!r}")
        if not isinstance(self.generations, int) or self.generations < 1:
            bad(f"generations must be an integer >= 1, got {self.generations!r}")
        for name in ("pc1", "pc2", "pm1", "pm2", "ga_pc", "ga_pm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                bad(f"{name} must be a probability in [0, 1], got {v!r}")
        if self.pc2 > self.pc1:
            bad(f"pc2 ({self.pc2}) must not exceed pc1 ({self.pc1}) (eq. (14))")
        if self.pm2 > self.pm1:
            bad(f"pm2 ({self.pm2}) must not exceed pm1 ({self.pm1}) (eq. (15))")
        if not (0.0 < self.elite_fraction < 1.0):
            bad(f"elite_fraction must be in (0, 1), got {self.elite_fraction!r}")
        for name in ("a1", "a2", "a3"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                bad(f"weight {name} must be finite and >= 0, got {v!r}")
        if self.a1 + self.a2 + self.a3 <= 0.0:
            bad("at least one of the weights a1, a2, a3 must be > 0")
        if not (math.isfinite(self.eps_m) and self.eps_m > 0.0):
            bad(f"eps_m must be > 0 m, got {self.eps_m!r}")
        if not (math.isfinite(self.speed_mps) and self.speed_mps > 0.0):
            bad(f"speed_mps must be > 0 m/s, got {self.speed_mps!r}")
        if self.fitness_k is not None and not (math.isfinite(self.fitness_k) and self.fitness_k > 0):
            bad(f"fitness_k must be > 0 or None, got {self.fitness_k!r}")
        if self.stall_generations is not None and (
            not isinstance(self.stall_generations, int) or self.stall_generations < 0
        ):
            bad(f"stall_generations must be None or an integer >= 0, got {self.stall_generations!r}")
        if self.dedup_stage not in DEDUP_STAGES:
            bad(f"dedup_stage must be one of {', '.join(DEDUP_STAGES)}, got {self.dedup_stage!r}")
        if not isinstance(self.hash_prime, int) or self.hash_prime < 2:
            bad(f"hash_prime must be an integer >= 2, got {self.hash_prime!r}")

    def stall_limit(self, n: int) -> int:
        """The early-stop window for an instance of ``n`` vehicles."""
        if self.stall_generations is not None:
            return self.stall_generations
        return 100 if 15 < n <= 50 else 50

    @property
    def n_elite(self) -> int:
        """Number of elites kept per generation (>= 1)."""
        return max(1, math.ceil(self.elite_fraction * self.population))


# --------------------------------------------------------------------------------------------
# Operators (each usable on its own; tests exercise them one by one)
# --------------------------------------------------------------------------------------------


def random_population(rng: np.random.Generator, size: int, n: int) -> np.ndarray:
    """``size`` independent uniformly random permutations of ``0..n-1``, shape (size, n)."""
    if size <= 0:
        return np.empty((0, n), dtype=np.int64)
    return np.argsort(rng.random((size, n)), axis=1).astype(np.int64)


def rabin_karp_hash(pop: np.ndarray, prime: int = DEFAULT_HASH_PRIME) -> np.ndarray:
    """Hash of each chromosome, eq. (13): ``sum_i base^i * a_i mod P`` with ``base = max a + 1``.

    For a permutation ``max a + 1 = n``. Powers are reduced mod P first (Horner-free, exact in
    int64 while ``n * n * P < 2^63``).
    """
    pop = np.atleast_2d(np.asarray(pop, dtype=np.int64))
    n = pop.shape[1]
    base = int(pop.max()) + 1 if pop.size else 1
    powers = np.empty(n, dtype=np.int64)
    acc = 1
    for i in range(n):
        powers[i] = acc
        acc = (acc * base) % prime
    if n * max(base, 1) * prime < 2**62:
        return (pop @ powers) % prime
    # Very large n: reduce term by term to stay exact.
    return np.array([sum(int(a) * int(p) for a, p in zip(row, powers)) % prime for row in pop])


def duplicate_mask(pop: np.ndarray, hashes: np.ndarray) -> np.ndarray:
    """True for every row that repeats an earlier row (the first occurrence is kept).

    Rows are sorted by hash, then by content, then by index, so equal rows sit next to each
    other; a row is a duplicate only if its hash *and its actual array* equal its predecessor's.
    A hash collision between two different chromosomes therefore never removes either.
    """
    pop = np.atleast_2d(pop)
    m = pop.shape[0]
    if m < 2:
        return np.zeros(m, dtype=bool)
    hashes = np.asarray(hashes)
    # lexsort: last key is primary -> hash, then the genes, then the row index.
    keys = (np.arange(m),) + tuple(pop[:, c] for c in range(pop.shape[1] - 1, -1, -1)) + (hashes,)
    order = np.lexsort(keys)
    sp = pop[order]
    sh = hashes[order]
    same = (sh[1:] == sh[:-1]) & np.all(sp[1:] == sp[:-1], axis=1)
    dup = np.zeros(m, dtype=bool)
    dup[order[1:][same]] = True
    return dup


def pmx_crossover(
    p1: np.ndarray, p2: np.ndarray, cut_lo: np.ndarray, cut_hi: np.ndarray
) -> np.ndarray:
    """Two-point partially-matched crossover (§2.4), vectorised over rows.

    Child ``k`` takes ``p2[k, lo:hi]`` inside the cut and ``p1[k]`` elsewhere; values outside
    the cut that now repeat a value of the inserted segment are repaired through the matching
    table ``p2[pos] -> p1[pos]`` (the paper's hash table), followed until the value is free.

    Parameters
    ----------
    p1, p2 : int arrays (m, n)
        Parent permutations.
    cut_lo, cut_hi : int arrays (m,)
        Segment ``[lo, hi)`` per row, ``0 <= lo <= hi <= n``.
    """
    p1 = np.atleast_2d(p1)
    p2 = np.atleast_2d(p2)
    m, n = p1.shape
    pos = np.arange(n)
    seg = (pos[None, :] >= cut_lo[:, None]) & (pos[None, :] < cut_hi[:, None])
    child = np.where(seg, p2, p1)
    # Flat "hash table" per row, key k*n + v: in_seg marks values v inserted from p2's segment,
    # match[k*n + v] is the p1 value that v displaced (the PMX mapping).
    base = (np.arange(m) * n)[:, None]
    seg_keys = (base + p2)[seg]
    in_seg = np.zeros(m * n, dtype=bool)
    in_seg[seg_keys] = True
    match = np.zeros(m * n, dtype=p1.dtype)
    match[seg_keys] = p1[seg]
    outside = ~seg
    for _ in range(n):
        keys = base + child
        bad = outside & in_seg[keys]
        if not bad.any():
            break
        child[bad] = match[keys[bad]]
    return child


def reversal_mutation(pop: np.ndarray, cut_lo: np.ndarray, cut_hi: np.ndarray) -> np.ndarray:
    """Reverse the segment ``[lo, hi)`` of each row (§2.4, Fig. 5); rows with hi - lo < 2 are
    unchanged."""
    pop = np.atleast_2d(pop)
    n = pop.shape[1]
    pos = np.arange(n)[None, :]
    lo = cut_lo[:, None]
    hi = cut_hi[:, None]
    inside = (pos >= lo) & (pos < hi)
    src = np.where(inside, lo + hi - 1 - pos, pos)
    return np.take_along_axis(pop, src, axis=1)


def adaptive_probability(
    f: np.ndarray, f_max: float, f_avg: float, p1: float, p2: float
) -> np.ndarray:
    """Adaptive crossover/mutation probability, eqs. (14)–(15).

    ``p1`` for individuals below the average fitness, falling linearly to ``p2`` at the best:
    ``P = p1 - (p1 - p2) (f - f_avg) / (f_max - f_avg)`` for ``f >= f_avg``.

    The paper prints the numerator as ``(f_max - f)``, which would give the *best* individual
    the *largest* probability and jump at ``f_avg``; its text says above-average individuals
    get smaller probabilities, so the continuous form used here (``p1`` at ``f_avg``, ``p2`` at
    ``f_max``, the usual adaptive GA) is taken to be what is meant.
    """
    f = np.asarray(f, dtype=float)
    spread = f_max - f_avg
    if spread <= 0.0:
        # Converged population: every individual is "the best".
        return np.where(f >= f_avg, p2, p1).astype(float)
    frac = np.clip((f - f_avg) / spread, 0.0, 1.0)
    return np.where(f >= f_avg, p1 - (p1 - p2) * frac, p1)


def roulette_select(rng: np.random.Generator, fitness: np.ndarray, count: int) -> np.ndarray:
    """Indices of ``count`` individuals drawn with probability ``f_i / sum f``, eq. (11)."""
    fit = np.asarray(fitness, dtype=float)
    total = fit.sum()
    if count <= 0:
        return np.empty(0, dtype=np.int64)
    if not np.isfinite(total) or total <= 0.0:
        return rng.integers(0, fit.size, size=count)
    # Inverse-CDF sampling of the wheel (same law as rng.choice with p, less overhead).
    cdf = np.cumsum(fit)
    idx = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    return np.minimum(idx, fit.size - 1)


def two_cuts(rng: np.random.Generator, m: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``m`` random segments ``[lo, hi)`` with ``0 <= lo < hi <= n`` (two distinct cut points)."""
    a = rng.integers(0, n + 1, size=m)
    b = rng.integers(0, n, size=m)
    b = np.where(b >= a, b + 1, b)  # b uniform over 0..n minus a
    return np.minimum(a, b), np.maximum(a, b)


# --------------------------------------------------------------------------------------------
# The algorithm
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GaRun:
    """Outcome of one GA run."""

    best: np.ndarray  #: best permutation found, shape (n,)
    best_cost: float  #: its composite cost (the fitness cost of the run)
    generations: int  #: generations run (early stop included)
    history: tuple[float, ...]  #: best fitness-cost after each generation


def run_ga(
    model: CostModel,
    config: GaConfig,
    rng: np.random.Generator,
    *,
    improved: bool = True,
    seeds: list[np.ndarray] | None = None,
    polish: Callable[[np.ndarray], np.ndarray] | None = None,
) -> GaRun:
    """Run the improved (``improved=True``) or the ordinary GA on ``model``.

    ``seeds`` are permutations put into the initial population (the rest are random).
    ``polish``, if given, maps every new best individual to an improved one (local search).
    The ordinary GA's fitness leaves out the crossing term; its reported cost is then the full
    composite cost, computed by the caller.
    """
    n = model.n
    size = config.population
    with_cross = improved

    cap: list[float | None] = [None]

    def cost_of(pop: np.ndarray) -> np.ndarray:
        # Fitness k - cost is at its floor once cost >= k, so counting crossings stops there:
        # rows whose distance+time terms reach k skip the O(n^2) count, others stop early.
        # Selection, elites and the best are unchanged by this (their costs are below k).
        return model.evaluate(pop, with_crossings=with_cross, cap=cap[0])[3]

    if n <= 1:
        ident = np.arange(n, dtype=np.int64)
        return GaRun(ident, float(cost_of(ident[None, :])[0]) if n else 0.0, 0, ())

    pop = random_population(rng, size, n)
    if seeds:
        uniq = [np.asarray(s, dtype=np.int64) for s in seeds][:size]
        pop[: len(uniq)] = np.stack(uniq)
    cost = cost_of(pop)
    k = config.fitness_k if config.fitness_k is not None else K_FACTOR * float(cost.min())
    tiny = 1e-9 * k
    if k > float(cost.min()):
        cap[0] = k
    n_elite = config.n_elite
    n_rest = size - n_elite
    stall_limit = config.stall_limit(n)

    best_i = int(np.argmin(cost))
    best, best_cost = pop[best_i].copy(), float(cost[best_i])
    history: list[float] = []
    stall = 0
    gen = 0
    for gen in range(1, config.generations + 1):
        fit = np.maximum(k - cost, tiny)  # eq. (10)
        # Selection: elites, then roulette (eq. (11)) for the rest.
        elite_idx = np.argsort(cost, kind="stable")[:n_elite]
        sel_idx = roulette_select(rng, fit, n_rest)
        idx = np.concatenate([elite_idx, sel_idx])
        sel = pop[idx]
        sel_cost = cost[idx]
        if improved and config.dedup_stage == "selection":
            # Hash de-duplication (eqs. (12)-(13)); replacements are fresh random permutations.
            dup = duplicate_mask(sel, rabin_karp_hash(sel, config.hash_prime))
            nd = int(dup.sum())
            if nd:
                fresh = random_population(rng, nd, n)
                sel[dup] = fresh
                sel_cost[dup] = cost_of(fresh)
        sel_fit = np.maximum(k - sel_cost, tiny)
        f_max = float(sel_fit.max())
        f_avg = float(sel_fit.mean())

        elites = sel[:n_elite]
        rest = sel[n_elite:].copy()
        rest_fit = sel_fit[n_elite:]
        # Crossover of consecutive pairs (the roulette order is already random).
        n_pairs = rest.shape[0] // 2
        if n_pairs:
            a = np.arange(n_pairs) * 2
            b = a + 1
            if improved:
                f_pair = np.maximum(rest_fit[a], rest_fit[b])  # f' of eq. (14)
                pc = adaptive_probability(f_pair, f_max, f_avg, config.pc1, config.pc2)
            else:
                pc = np.full(n_pairs, config.ga_pc)
            do = rng.random(n_pairs) < pc
            if do.any():
                ia, ib = a[do], b[do]
                pa, pb = rest[ia], rest[ib]
                lo, hi = two_cuts(rng, ia.size, n)
                # Both children of every pair in one vectorised call (same cut points).
                kids = pmx_crossover(
                    np.concatenate([pa, pb]), np.concatenate([pb, pa]),
                    np.concatenate([lo, lo]), np.concatenate([hi, hi]),
                )
                rest[ia] = kids[: ia.size]
                rest[ib] = kids[ia.size :]
        # Reversal mutation, eq. (15) with f the individual's fitness before crossover.
        if improved:
            pm = adaptive_probability(rest_fit, f_max, f_avg, config.pm1, config.pm2)
        else:
            pm = np.full(rest.shape[0], config.ga_pm)
        mut = rng.random(rest.shape[0]) < pm
        if mut.any():
            lo, hi = two_cuts(rng, int(mut.sum()), n)
            rest[mut] = reversal_mutation(rest[mut], lo, hi)

        pop = np.concatenate([elites, rest])
        if improved and config.dedup_stage == "offspring":
            dup = duplicate_mask(pop, rabin_karp_hash(pop, config.hash_prime))
            nd = int(dup.sum())
            if nd:
                pop[dup] = random_population(rng, nd, n)
        cost = np.concatenate([sel_cost[:n_elite], cost_of(pop[n_elite:])])
        i = int(np.argmin(cost))
        if cost[i] < best_cost - 1e-12:
            best, best_cost = pop[i].copy(), float(cost[i])
            if polish is not None:
                # Memetic step (beyond the paper): the polished best replaces it in place, so it
                # becomes next generation's elite.
                best = polish(best)
                best_cost = float(cost_of(best[None, :])[0])
                pop[i], cost[i] = best, best_cost
            stall = 0
        else:
            stall += 1
        history.append(best_cost)
        if stall_limit and stall >= stall_limit:
            break
    return GaRun(best, best_cost, gen, tuple(history))


def swap_descent(model: CostModel, perm: np.ndarray, max_rounds: int | None = None) -> np.ndarray:
    """Beyond the paper: best-improvement pairwise-swap (2-opt) descent on the composite cost.

    Every round scores *all* n(n-1)/2 swaps of two vehicles' targets at once from incremental
    terms, applies the best improving one, and stops at a swap-local optimum (or after
    ``max_rounds``, default 4n). With ``S[i, b]`` = crossings of segment (i -> b) with the other
    vehicles' current segments, swapping i and j changes the crossing count by
    ``-S[i,pi_i] - S[j,pi_j] + X(i,pi_i; j,pi_j) + S[i,pi_j] - X(i,pi_j; j,pi_j)
    + S[j,pi_i] - X(j,pi_i; i,pi_i) + X(i,pi_j; j,pi_i)``; S is updated in O(n^2) per swap.
    """
    n = model.n
    perm = np.asarray(perm, dtype=np.int64).copy()
    if n < 2:
        return perm
    max_rounds = 4 * n if max_rounds is None else max_rounds
    w = model.weights
    dist = model.dist_m
    si, sj = np.triu_indices(n, k=1)
    veh = np.arange(n)
    use_cross = w.a3 != 0.0

    def s_matrix(p: np.ndarray) -> np.ndarray:
        # S[i, b] = sum_k X(i, b; k, p_k), k != i (X is False for k == i).
        out = np.zeros((n, n), dtype=np.int64)
        for k in range(n):
            out += model.cross_with(k, int(p[k]))
        return out

    S = s_matrix(perm) if use_cross else np.zeros((n, n), dtype=np.int64)

    x = model.pair_cross
    for _ in range(max_rounds):
        d = dist[veh, perm]
        pi_i, pi_j = perm[si], perm[sj]
        d_i_new = dist[si, pi_j]
        d_j_new = dist[sj, pi_i]
        delta_d = d_i_new + d_j_new - d[si] - d[sj]
        # t_max after the swap: the new pair, or the largest of the others (top-3 suffice).
        top = np.argsort(d)[::-1][:3]
        rest = np.full(si.shape, 0.0)
        found = np.zeros(si.shape, dtype=bool)
        for t in top:
            take = ~found & (si != t) & (sj != t)
            rest = np.where(take, d[t], rest)
            found |= take
        t_new = np.maximum(np.maximum(d_i_new, d_j_new), rest) / model.speed_mps
        t_cur = d.max() / model.speed_mps
        delta = w.a1 * delta_d / model.norm_d_m + w.a2 * (t_new - t_cur) / model.norm_t_s
        if use_cross:
            dm = (
                -S[si, pi_i] - S[sj, pi_j] + x(si, pi_i, sj, pi_j)
                + S[si, pi_j] - x(si, pi_j, sj, pi_j)
                + S[sj, pi_i] - x(sj, pi_i, si, pi_i)
                + x(si, pi_j, sj, pi_i)
            )
            delta = delta + w.a3 * dm / n
        b = int(np.argmin(delta))
        if not delta[b] < -1e-12:
            break
        i, j = int(si[b]), int(sj[b])
        old_i, old_j = perm[i], perm[j]
        perm[i], perm[j] = old_j, old_i
        if use_cross:
            cw = model.cross_with
            S += (
                cw(i, int(perm[i])).astype(np.int64) - cw(i, int(old_i))
                + cw(j, int(perm[j])) - cw(j, int(old_j))
            )
    return perm

"""Assignment metrics of paper §2.2: total distance, makespan, trajectory crossings, composite cost.

Everything here is vectorised over a *population* of assignments: an ``(P, n)`` integer array
whose row ``p`` maps vehicle ``i`` to target ``pop[p, i]``. Positions are ENU metres in the fleet
frame; times are seconds at the constant speed ``speed_mps`` of eq. (3).

Crossing test (eqs. (4)–(9)): segments AB (vehicle i: start → target) and CD (vehicle j) are
solved in the least-squares sense for the parameters ``t1, t2`` of their closest points; they
*cross* when ``a^T a`` is invertible (not parallel, both segments of non-zero length), both
parameters lie in the **closed** interval [0, 1], and the two closest points differ by less than
``eps`` on every axis (eq. (9)). Consequences, all as in the paper:

- two segments that merely *touch at an endpoint* (t = 0 or 1) count as a crossing, since the
  interval is closed;
- parallel (and collinear) segments never count: the paper declares them non-intersecting;
- a zero-length segment (a vehicle already on its target) never counts (``a^T a`` singular);
- skew segments in 3-D count only when their closest approach is within ``eps`` per axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

#: ``a^T a`` is treated as singular (segments parallel) when its determinant, which equals
#: ``|AB|^2 |CD|^2 sin^2(angle)``, is below this fraction of ``|AB|^2 |CD|^2``.
PARALLEL_SIN2_TOL = 1e-12

#: Largest n for which the crossing test is tabulated up front for every (pair, target, target)
#: triple: n(n-1)/2 * n^2 entries (n = 16: 31k), so population crossing counts are gathers.
CROSS_TABLE_MAX_N = 16

#: Largest n for which a *lazy* table (a memo of the same shape, filled as (pair, target,
#: target) triples are first met) is used: n(n-1)/2 * n^2 bytes of zero-initialised memory that
#: the OS maps only as pages are touched (n = 160: 327 MB virtual). Above it the test is
#: evaluated directly every time.
CROSS_MEMO_MAX_N = 160

_UNKNOWN, _NO, _YES = 0, 1, 2


def segments_cross(
    a_m: np.ndarray, b_m: np.ndarray, c_m: np.ndarray, d_m: np.ndarray, eps_m: float
) -> np.ndarray:
    """Least-squares segment test, eqs. (4)–(9), broadcast over leading axes.

    Parameters
    ----------
    a_m, b_m : array (..., 3)
        Start and end of the first segment (AB) [m].
    c_m, d_m : array (..., 3)
        Start and end of the second segment (CD) [m].
    eps_m : float
        Per-axis tolerance of eq. (9) [m].

    Returns
    -------
    bool array (...)
        True where AB and CD cross in the sense of the module docstring.
    """
    a_m, b_m, c_m, d_m = (np.asarray(x, dtype=float) for x in (a_m, b_m, c_m, d_m))
    # eq. (7): a = [B - A, C - D] (3x2), b = C - A.
    col1 = b_m - a_m
    col2 = c_m - d_m
    rhs = c_m - a_m
    # eq. (8): normal equations (a^T a) [t1 t2]^T = a^T b.
    a11 = np.einsum("...k,...k->...", col1, col1)
    a12 = np.einsum("...k,...k->...", col1, col2)
    a22 = np.einsum("...k,...k->...", col2, col2)
    b1 = np.einsum("...k,...k->...", col1, rhs)
    b2 = np.einsum("...k,...k->...", col2, rhs)
    det = a11 * a22 - a12 * a12
    invertible = det > PARALLEL_SIN2_TOL * a11 * a22
    safe = np.where(invertible, det, 1.0)
    t1 = -(a12 * b2 - a22 * b1) / safe
    t2 = (a11 * b2 - a12 * b1) / safe
    in_range = (t1 >= 0.0) & (t1 <= 1.0) & (t2 >= 0.0) & (t2 <= 1.0)
    # eq. (9): closest points agree within eps on every axis. P1 - P2 = A + t1 (B-A) - C - t2 (D-C)
    #        = t1 col1 + t2 col2 - rhs.
    gap = t1[..., None] * col1 + t2[..., None] * col2 - rhs
    close = np.all(np.abs(gap) < eps_m, axis=-1)
    return invertible & in_range & close


def min_sync_separation_m(start_enu_m: np.ndarray, goal_enu_m: np.ndarray) -> float:
    """Minimum pairwise distance when all vehicles fly straight, start together, arrive together.

    Vehicle i is at ``p_i(s) = start_i + s (goal_i - start_i)``, ``s in [0, 1]``. For each pair
    ``|w0 + s dv|^2`` is a quadratic in s, minimised in closed form and clipped to [0, 1].

    Parameters
    ----------
    start_enu_m, goal_enu_m : array (n, 3)
        Start and *assigned* goal of every vehicle [m, ENU].

    Returns
    -------
    float
        The minimum over pairs and s [m]; ``inf`` for fewer than two vehicles.
    """
    start = np.asarray(start_enu_m, dtype=float)
    goal = np.asarray(goal_enu_m, dtype=float)
    n = start.shape[0]
    if n < 2:
        return float("inf")
    i, j = np.triu_indices(n, k=1)
    w0 = start[i] - start[j]
    dv = (goal[i] - start[i]) - (goal[j] - start[j])
    dv2 = np.einsum("pk,pk->p", dv, dv)
    s = np.where(dv2 > 0.0, -np.einsum("pk,pk->p", w0, dv) / np.where(dv2 > 0.0, dv2, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    gap = w0 + s[:, None] * dv
    return float(np.sqrt(np.min(np.einsum("pk,pk->p", gap, gap))))


@dataclass(frozen=True)
class Weights:
    """Weights of the composite cost ``a1 d_sum/D + a2 t_max/T + a3 m_cross/n`` (eq. (10))."""

    a1: float = 1.0
    a2: float = 1.0
    a3: float = 1.0

    def as_dict(self) -> dict[str, float]:
        return {"a1": self.a1, "a2": self.a2, "a3": self.a3}


@dataclass(frozen=True, eq=False)
class CostModel:
    """The composite cost of one instance, vectorised over populations of assignments.

    ``norm_d_m`` (D) and ``norm_t_s`` (T) are d_sum and t_max of the minimum-total-distance
    (Hungarian) assignment of the same instance, so the Hungarian answer costs
    ``a1 + a2 + a3 m_cross/n``. Build with :func:`build_cost_model`.
    """

    start_enu_m: np.ndarray
    goal_enu_m: np.ndarray
    dist_m: np.ndarray  #: (n, n) distance from start i to goal a [m]
    norm_d_m: float
    norm_t_s: float
    weights: Weights
    eps_m: float
    speed_mps: float
    pair_i: np.ndarray = field(repr=False)
    pair_j: np.ndarray = field(repr=False)
    #: flat uint8 table [(p*n + a)*n + b] for pair p = (i<j), target a of i and b of j:
    #: 0 not yet tested, 1 no crossing, 2 crossing; or None (test evaluated every time)
    cross_table: np.ndarray | None = field(repr=False, default=None)

    @property
    def n(self) -> int:
        return int(self.start_enu_m.shape[0])

    def d_sum_m(self, pop: np.ndarray) -> np.ndarray:
        """Total distance, eq. (2), per row of ``pop`` [m]."""
        pop = np.atleast_2d(pop)
        return self.dist_m[np.arange(self.n), pop].sum(axis=1)

    def t_max_s(self, pop: np.ndarray) -> np.ndarray:
        """Makespan at constant speed, eq. (3), per row [s]."""
        pop = np.atleast_2d(pop)
        return self.dist_m[np.arange(self.n), pop].max(axis=1) / self.speed_mps

    def crossings(self, pop: np.ndarray, limit: np.ndarray | None = None) -> np.ndarray:
        """Number of crossing trajectory pairs (eqs. (4)–(9)) per row of ``pop``.

        With ``limit`` (one int per row), counting a row stops once it reaches its limit: the
        result is then some value ``>= limit`` (pairs are visited in a fixed shuffled order, in
        chunks, so a row far over its limit is dropped early). Without it the count is exact.
        """
        pop = np.atleast_2d(pop)
        rows = pop.shape[0]
        m = self.pair_i.size
        if self.n < 2 or rows == 0:
            return np.zeros(rows, dtype=np.int64)
        if limit is None:
            return self._pair_hits(pop, None).sum(axis=1)
        limit = np.broadcast_to(np.asarray(limit, dtype=np.int64), (rows,))
        counts = np.zeros(rows, dtype=np.int64)
        live = np.flatnonzero(limit > 0)
        chunk = max(256, m // 8)
        for c0 in range(0, m, chunk):
            if live.size == 0:
                break
            pidx = self._pair_order[c0 : c0 + chunk]
            counts[live] += self._pair_hits(pop[live], pidx).sum(axis=1)
            live = live[counts[live] < limit[live]]
        return counts

    def _pair_hits(self, pop: np.ndarray, pidx: np.ndarray | None) -> np.ndarray:
        """Bool (rows, pairs): crossing of each listed vehicle pair (all when ``pidx`` is None)."""
        n = self.n
        pi = self.pair_i if pidx is None else self.pair_i[pidx]
        pj = self.pair_j if pidx is None else self.pair_j[pidx]
        ti = pop[:, pi]
        tj = pop[:, pj]
        if self.cross_table is None:
            return segments_cross(
                self.start_enu_m[pi][None], self.goal_enu_m[ti],
                self.start_enu_m[pj][None], self.goal_enu_m[tj], self.eps_m,
            )
        base = self._pair_base if pidx is None else self._pair_base[pidx]
        flat = base[None, :] + ti * n + tj
        vals = self.cross_table[flat]
        unknown = vals == _UNKNOWN
        if unknown.any():
            cols = np.nonzero(unknown)[1]
            hit = segments_cross(
                self.start_enu_m[pi[cols]], self.goal_enu_m[ti[unknown]],
                self.start_enu_m[pj[cols]], self.goal_enu_m[tj[unknown]], self.eps_m,
            )
            code = np.where(hit, _YES, _NO).astype(np.uint8)
            self.cross_table[flat[unknown]] = code
            vals[unknown] = code
        return vals == _YES

    def cross_with(self, k: int, target: int) -> np.ndarray:
        """Bool (n, n): does segment (vehicle i -> target b) cross (vehicle k -> ``target``)?

        Row ``k`` is False. The local search's workhorse: uses and fills the table, and only
        tests entries whose bounding boxes, grown by eps, overlap (a necessary condition of
        eq. (9) with t1, t2 in [0, 1]).
        """
        n = self.n
        veh = np.arange(n)
        out = np.zeros((n, n), dtype=bool)
        if self.cross_table is not None:
            # Table key of pair (lo, hi) with targets (ta, tb): p n^2 + ta n + tb. Rows i < k
            # have i as "lo" (target b first); rows i > k have k as "lo" (target first).
            lo = np.minimum(veh, k)
            hi = np.maximum(veh, k)
            rowoff = (lo * n - lo * (lo + 1) // 2 + (hi - lo - 1)) * (n * n)
            flat = np.empty((n, n), dtype=np.int64)
            flat[:k] = rowoff[:k, None] + (veh * n + target)[None, :]
            flat[k] = 0
            flat[k + 1 :] = rowoff[k + 1 :, None] + (target * n + veh)[None, :]
            vals = self.cross_table[flat]
            vals[k] = _NO
            unknown = vals == _UNKNOWN
        else:
            vals = None
            unknown = np.ones((n, n), dtype=bool)
            unknown[k] = False
        if unknown.any():
            ii, bb = np.nonzero(unknown)
            seg_lo, seg_hi = self._seg_boxes
            kb_lo = seg_lo[k, target] - self.eps_m
            kb_hi = seg_hi[k, target] + self.eps_m
            cand = np.all((seg_lo[ii, bb] < kb_hi) & (seg_hi[ii, bb] > kb_lo), axis=1)
            hit = np.zeros(ii.size, dtype=bool)
            if cand.any():
                ic, bc = ii[cand], bb[cand]
                hit[cand] = segments_cross(
                    self.start_enu_m[ic], self.goal_enu_m[bc],
                    self.start_enu_m[k][None], self.goal_enu_m[target][None], self.eps_m,
                )
            if vals is not None:
                code = np.where(hit, _YES, _NO).astype(np.uint8)
                self.cross_table[flat[unknown]] = code
                vals[unknown] = code
            else:
                out[ii, bb] = hit
                return out
        return vals == _YES

    @cached_property
    def _seg_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned boxes (lo, hi) of every segment (vehicle i -> target a), (n, n, 3)."""
        s = self.start_enu_m[:, None, :]
        g = self.goal_enu_m[None, :, :]
        return np.minimum(s, g), np.maximum(s, g)

    def pair_cross(self, i: np.ndarray, a: np.ndarray, j: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Crossing test of segments (vehicle i -> target a) and (vehicle j -> target b),
        broadcast over the index arrays; False where ``i == j``. Uses and fills the table."""
        i, a, j, b = np.broadcast_arrays(*(np.asarray(x, dtype=np.int64) for x in (i, a, j, b)))
        n = self.n
        same = i == j
        swap = i > j
        lo = np.where(swap, j, i)
        hi = np.where(swap, i, j)
        ta = np.where(swap, b, a)
        tb = np.where(swap, a, b)
        out = np.zeros(i.shape, dtype=bool)
        live = ~same
        lo, hi, ta, tb = lo[live], hi[live], ta[live], tb[live]
        if self.cross_table is None:
            out[live] = segments_cross(
                self.start_enu_m[lo], self.goal_enu_m[ta], self.start_enu_m[hi],
                self.goal_enu_m[tb], self.eps_m,
            )
            return out
        p = lo * n - lo * (lo + 1) // 2 + (hi - lo - 1)  # index of (lo, hi) in triu order
        flat = (p * n + ta) * n + tb
        vals = self.cross_table[flat]
        unknown = vals == _UNKNOWN
        if unknown.any():
            hit = segments_cross(
                self.start_enu_m[lo[unknown]], self.goal_enu_m[ta[unknown]],
                self.start_enu_m[hi[unknown]], self.goal_enu_m[tb[unknown]], self.eps_m,
            )
            code = np.where(hit, _YES, _NO).astype(np.uint8)
            self.cross_table[flat[unknown]] = code
            vals[unknown] = code
        out[live] = vals == _YES
        return out

    @cached_property
    def _pair_base(self) -> np.ndarray:
        return np.arange(self.pair_i.size, dtype=np.int64) * (self.n * self.n)

    @cached_property
    def _pair_order(self) -> np.ndarray:
        # Fixed shuffle: consecutive triu pairs share a vehicle, so a shuffled order reaches a
        # limit sooner on average. Deterministic, so runs stay reproducible.
        return np.random.default_rng(0).permutation(self.pair_i.size)

    def evaluate(
        self, pop: np.ndarray, with_crossings: bool = True, cap: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(d_sum_m, t_max_s, crossings, cost)`` per row of ``pop``.

        With ``with_crossings=False`` the crossing term is left out of ``cost`` and ``crossings``
        is zeros (the ordinary GA's fitness). With ``cap``, rows whose distance and time terms
        alone reach ``cap`` skip the crossing count, and the others stop counting once the cost
        reaches ``cap``: their cost (and count) is then only a lower bound that is ``>= cap``.
        The GA passes ``cap = k``, where fitness ``k - cost`` is at its floor anyway.
        """
        pop = np.atleast_2d(pop)
        d = self.dist_m[np.arange(self.n), pop]
        d_sum = d.sum(axis=1)
        t_max = d.max(axis=1) / self.speed_mps
        w = self.weights
        cost = w.a1 * d_sum / self.norm_d_m + w.a2 * t_max / self.norm_t_s
        if not with_crossings:
            return d_sum, t_max, np.zeros(pop.shape[0], dtype=np.int64), cost
        if cap is None:
            cross = self.crossings(pop)
        elif w.a3 == 0.0:
            cross = np.zeros(pop.shape[0], dtype=np.int64)  # not part of the cost: not counted
        else:
            # Stop counting once the crossing term alone lifts the cost to the cap.
            cross = np.zeros(pop.shape[0], dtype=np.int64)
            live = cost < cap
            if live.any():
                need = np.ceil((cap - cost[live]) * self.n / w.a3 - 1e-9).astype(np.int64)
                cross[live] = self.crossings(pop[live], limit=np.maximum(need, 1))
        cost = cost + w.a3 * cross / self.n
        return d_sum, t_max, cross, cost

    def cost(self, pop: np.ndarray) -> np.ndarray:
        """Composite cost per row (full, with the crossing term)."""
        return self.evaluate(pop)[3]


def build_cost_model(
    start_enu_m: np.ndarray,
    goal_enu_m: np.ndarray,
    norm_assignment: np.ndarray,
    weights: Weights,
    eps_m: float,
    speed_mps: float,
) -> CostModel:
    """Precompute distances, the normalisers D and T from ``norm_assignment``, and (for small n)
    the crossing table."""
    start = np.ascontiguousarray(start_enu_m, dtype=float)
    goal = np.ascontiguousarray(goal_enu_m, dtype=float)
    n = start.shape[0]
    dist = np.linalg.norm(start[:, None, :] - goal[None, :, :], axis=-1)
    d_norm = dist[np.arange(n), np.asarray(norm_assignment)]
    # Guard against a degenerate instance (every vehicle already on its target).
    norm_d = max(float(d_norm.sum()), 1e-9)
    norm_t = max(float(d_norm.max()) / speed_mps, 1e-9) if n else 1e-9
    pi, pj = np.triu_indices(n, k=1)
    table = None
    if 2 <= n <= CROSS_TABLE_MAX_N:
        a = start[pi][:, None, None, :]
        c = start[pj][:, None, None, :]
        b = goal[None, :, None, :]
        d = goal[None, None, :, :]
        hit = segments_cross(a, b, c, d, eps_m).reshape(-1)
        table = np.where(hit, _YES, _NO).astype(np.uint8)
    elif CROSS_TABLE_MAX_N < n <= CROSS_MEMO_MAX_N:
        table = np.zeros(pi.size * n * n, dtype=np.uint8)  # lazily filled memo
    return CostModel(
        start_enu_m=start,
        goal_enu_m=goal,
        dist_m=dist,
        norm_d_m=norm_d,
        norm_t_s=norm_t,
        weights=weights,
        eps_m=float(eps_m),
        speed_mps=float(speed_mps),
        pair_i=pi,
        pair_j=pj,
        cross_table=table,
    )

"""One separation verdict for every run, offline or live: both metrics, always reported together.

* Euclidean: ``||p_i − p_j||₂`` [m];
* the planner's ellipsoid (paper eqs. (34)–(35)): ``||M⁻¹(p_i − p_j)||_n`` with M = diag(1, 1, c)
  [m, scaled]: r_min horizontally, c·r_min vertically.

A run is collision-free only when **both** minima are ≥ r_min, and only when there was something
to judge: a run of two or more vehicles whose samples never overlap in time has no verdict
(``collision_free`` and ``judged`` are False). A lone vehicle cannot collide. Pure: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.config import SafetyConfig

#: Tolerance of the comparison with r_min [m] (float round-off of exact trajectories).
_TOL_M = 1e-9


def pairwise_distances(pos_enu_m: np.ndarray, scale: np.ndarray | None = None, norm_n: int = 2) -> np.ndarray:
    """Pair distances over the last two axes, (..., N, 3) → (..., N, N) [m], diagonal inf.

    ``scale`` = diag of M (None: Euclidean)."""
    d = pos_enu_m[..., :, None, :] - pos_enu_m[..., None, :, :]
    if scale is not None:
        d = d / scale
    if norm_n == 2:
        out = np.sqrt(np.sum(d * d, axis=-1))
    else:
        out = np.sum(np.abs(d) ** norm_n, axis=-1) ** (1.0 / norm_n)
    n = pos_enu_m.shape[-2]
    idx = np.arange(n)
    out[..., idx, idx] = np.inf
    return out


@dataclass(frozen=True)
class SeparationVerdict:
    """The smallest separation of a run in both metrics, where and when, and the verdict."""

    r_min_m: float
    scale_z_c: float
    min_euclidean_m: float  #: inf when not judged
    min_scaled_m: float  #: ellipsoid metric [m, scaled]; inf when not judged
    pair_euclidean: tuple[int, int] | None
    pair_scaled: tuple[int, int] | None
    t_euclidean_s: float | None
    t_scaled_s: float | None
    samples: int  #: instants compared (0: nothing to judge)
    vehicles: int = 2  #: vehicles in the run (fewer than 2: nothing can collide)

    @property
    def judged(self) -> bool:
        """True when at least one instant had two vehicles to compare."""
        return self.samples > 0 and math.isfinite(self.min_euclidean_m)

    @property
    def euclidean_ok(self) -> bool:
        return self.judged and self.min_euclidean_m >= self.r_min_m - _TOL_M

    @property
    def scaled_ok(self) -> bool:
        return self.judged and self.min_scaled_m >= self.r_min_m - _TOL_M

    @property
    def collision_free(self) -> bool:
        """Both metrics ≥ r_min, and something was judged (a lone vehicle cannot collide)."""
        return self.vehicles < 2 or (self.euclidean_ok and self.scaled_ok)

    def failed_metrics(self) -> list[str]:
        """Names of the metrics below r_min ("no data" when nothing was judged)."""
        if self.vehicles < 2:
            return []
        if not self.judged:
            return ["no data"]
        return [name for name, ok in (("euclidean", self.euclidean_ok), ("ellipsoid", self.scaled_ok)) if not ok]

    def describe(self) -> str:
        """One line: both minima and the verdict."""
        if self.vehicles < 2:
            return "separation: a single vehicle (nothing to collide with)"
        if not self.judged:
            return "separation: no overlapping samples of two vehicles (not judged)"
        word = "ok" if self.collision_free else "BELOW r_min (" + ", ".join(self.failed_metrics()) + ")"
        return (f"min separation {self.min_euclidean_m:.2f} m Euclidean (pair {list(self.pair_euclidean or ())}), "
                f"{self.min_scaled_m:.2f} m ellipsoid c={self.scale_z_c:g} (pair {list(self.pair_scaled or ())}); "
                f"r_min {self.r_min_m:g} m: {word}")

    def to_dict(self) -> dict:
        """JSON-ready (inf as None)."""
        def f(x: float | None) -> float | None:
            return None if x is None or not math.isfinite(x) else round(float(x), 4)

        return {
            "collision_free": self.collision_free,
            "judged": self.judged,
            "r_min_m": self.r_min_m,
            "scale_z_c": self.scale_z_c,
            "min_separation_m": f(self.min_euclidean_m),
            "min_scaled_separation_m": f(self.min_scaled_m),
            "min_pair": None if self.pair_euclidean is None else list(self.pair_euclidean),
            "min_scaled_pair": None if self.pair_scaled is None else list(self.pair_scaled),
            "min_time_s": f(self.t_euclidean_s),
            "min_scaled_time_s": f(self.t_scaled_s),
            "failed_metrics": [] if self.collision_free else self.failed_metrics(),
        }


def verdict_from_minima(
    safety: SafetyConfig,
    min_euclidean_m: float,
    min_scaled_m: float,
    *,
    pair_euclidean: tuple[int, int] | None = None,
    pair_scaled: tuple[int, int] | None = None,
    t_euclidean_s: float | None = None,
    t_scaled_s: float | None = None,
    samples: int,
    vehicles: int = 2,
) -> SeparationVerdict:
    """A verdict from minima computed elsewhere (e.g. on exact trajectories)."""
    return SeparationVerdict(safety.r_min_m, safety.scale_z_c, float(min_euclidean_m), float(min_scaled_m),
                             pair_euclidean, pair_scaled, t_euclidean_s, t_scaled_s, int(samples), int(vehicles))


def verdict_from_tracks(
    safety: SafetyConfig,
    track_t_s: list[np.ndarray],
    track_pos_enu_m: list[np.ndarray],
    t_from_s: float | None = None,
    max_gap_s: float | None = None,
) -> SeparationVerdict:
    """The verdict over per-vehicle tracks (times (T_i,) [s], positions (T_i, 3) [m; ENU]):
    every sample of vehicle i against vehicle j's track linearly interpolated at the same time
    (only where j has samples on both sides), in both metrics. With ``max_gap_s``, j is not
    interpolated across a gap longer than that [s]: it was unobserved then (see
    :func:`unobserved_intervals`), and a straight line between two samples is no track."""
    scale = safety.scale_m
    best_e: tuple[float, tuple[int, int] | None, float | None] = (math.inf, None, None)
    best_s: tuple[float, tuple[int, int] | None, float | None] = (math.inf, None, None)
    samples = 0
    n = len(track_t_s)
    for i in range(n):
        ti = np.asarray(track_t_s[i], float)
        pi = np.asarray(track_pos_enu_m[i], float).reshape(-1, 3)
        if len(ti) == 0:
            continue
        for j in range(n):
            tj = np.asarray(track_t_s[j], float)
            if j == i or len(tj) < 2:
                continue
            pj = np.asarray(track_pos_enu_m[j], float).reshape(-1, 3)
            m = (ti >= tj[0]) & (ti <= tj[-1])
            if t_from_s is not None:
                m &= ti >= t_from_s
            if max_gap_s is not None and len(tj) > 1:
                k = np.clip(np.searchsorted(tj, ti, side="right"), 1, len(tj) - 1)
                m &= (tj[k] - tj[k - 1]) <= max_gap_s
            if not m.any():
                continue
            q = np.column_stack([np.interp(ti[m], tj, pj[:, k]) for k in range(3)])
            rel = pi[m] - q
            samples += int(m.sum())
            de = np.linalg.norm(rel, axis=1)
            ds = np.linalg.norm(rel / scale, axis=1) if safety.norm_n == 2 else \
                np.sum(np.abs(rel / scale) ** safety.norm_n, axis=1) ** (1.0 / safety.norm_n)
            ke, ks = int(np.argmin(de)), int(np.argmin(ds))
            pair = (min(i, j), max(i, j))
            if de[ke] < best_e[0]:
                best_e = (float(de[ke]), pair, float(ti[m][ke]))
            if ds[ks] < best_s[0]:
                best_s = (float(ds[ks]), pair, float(ti[m][ks]))
    return SeparationVerdict(safety.r_min_m, safety.scale_z_c, best_e[0], best_s[0], best_e[1], best_s[1],
                             best_e[2], best_s[2], samples, n)


def unobserved_intervals(track_t_s: np.ndarray, max_gap_s: float) -> list[tuple[float, float]]:
    """Gaps longer than ``max_gap_s`` [s] between consecutive samples of one track: (start, end)
    [s]. Where the vehicle was then is unknown (e.g. its agent was frozen and reported nothing)."""
    t = np.asarray(track_t_s, float)
    if len(t) < 2:
        return []
    d = np.diff(t)
    return [(float(t[k]), float(t[k + 1])) for k in np.nonzero(d > max_gap_s)[0]]

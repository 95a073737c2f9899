"""Named formation-transition scenarios shared by tests, benchmarks and ``gcs plan``.

A :class:`Scenario` is a start position and a goal per vehicle (already assigned) in the fleet
ENU frame [m]. Formations come in resolved, or as a ``core.formation.FormationLibrary`` for the
paper scenarios (no file is read here). Names (``get_scenario``):

- ``swap4`` — paper §4.2: four vehicles at (0, 0), (50, 50), (50, 0), (0, 50) exchange diagonal
  corners in the xy plane (perfectly symmetric: all four meet in the middle);
- ``n-to-a`` — paper §4.3, Table 1: ``paper-N`` → ``paper-A`` scaled by ``k_tight`` (10 sparse,
  2 compact), goals assigned by the improved GA;
- ``m-to-a`` — paper §4.4: ``M`` (z = 10 m) → ``A`` (z = 50 m), improved-GA assignment;
- :func:`random_transition` — Luis & Schoellig (RA-L 2019) style random start/goal sets at
  constant density for the scale benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.config import SAFETY
from core.errors import ConfigError, InputError
from core.formation import Formation, FormationLibrary, resolve_formation

#: Names accepted by :func:`get_scenario`.
SCENARIO_NAMES = ("swap4", "n-to-a", "m-to-a")


@dataclass(frozen=True)
class Scenario:
    """A transition: vehicle i flies from ``start_enu_m[i]`` to ``goal_enu_m[i]`` [m; fleet ENU]."""

    name: str
    start_enu_m: np.ndarray
    goal_enu_m: np.ndarray
    description: str = ""
    assignment: tuple[int, ...] = ()  #: target index per vehicle (empty: identity)
    assign_method: str = "identity"

    def __post_init__(self) -> None:
        s = np.asarray(self.start_enu_m, dtype=float)
        g = np.asarray(self.goal_enu_m, dtype=float)
        if s.ndim != 2 or s.shape[1] != 3 or s.shape != g.shape or s.shape[0] < 1:
            raise InputError(f"scenario {self.name}: start and goal must both be (n, 3), got {s.shape} and {g.shape}")
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(g))):
            raise InputError(f"scenario {self.name}: non-finite coordinates")
        object.__setattr__(self, "start_enu_m", s)
        object.__setattr__(self, "goal_enu_m", g)

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return int(self.start_enu_m.shape[0])

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        return {
            "name": self.name,
            "description": self.description,
            "n": self.n,
            "start_enu_m": self.start_enu_m.tolist(),
            "goal_enu_m": self.goal_enu_m.tolist(),
            "assignment": list(self.assignment),
            "assign_method": self.assign_method,
        }


def swap4(altitude_m: float = 10.0) -> Scenario:
    """Paper §4.2: diagonal exchange of four vehicles on a 50 m square at ``altitude_m`` [m]."""
    xy = np.array([[0.0, 0.0], [50.0, 50.0], [50.0, 0.0], [0.0, 50.0]])
    start = np.column_stack([xy, np.full(4, altitude_m)])
    goal = start[[1, 0, 3, 2]]
    return Scenario("swap4", start, goal, "paper §4.2 diagonal exchange, 4 vehicles", (1, 0, 3, 2), "fixed")


def assign_goals(start_enu_m: np.ndarray, slots_enu_m: np.ndarray, seed: int = 0) -> tuple[np.ndarray, tuple[int, ...], str]:
    """Goal per vehicle from ``slots_enu_m`` by the paper's improved GA (``core.assign``).

    Returns (goals (n, 3), assignment, method name)."""
    from core.assign import assign

    res = assign(np.asarray(start_enu_m, dtype=float), np.asarray(slots_enu_m, dtype=float), method="improved-ga", seed=seed)
    perm = tuple(int(i) for i in res.assignment)
    return np.asarray(slots_enu_m, dtype=float)[list(perm)], perm, res.method


def from_formations(
    start: Formation, goal: Formation, *, k_tight: float = 10.0, seed: int = 0, name: str | None = None
) -> Scenario:
    """Transition between two resolved formations, goals assigned by the improved GA with ``seed``
    (``k_tight`` only goes into the description). InputError if the slot counts differ."""
    if start.n != goal.n:
        raise InputError(f"formation {start.name!r} has {start.n} slots but {goal.name!r} has {goal.n}; give -n")
    goals, perm, method = assign_goals(start.points_enu_m, goal.points_enu_m, seed)
    return Scenario(
        name or f"{start.name}-to-{goal.name}",
        start.points_enu_m,
        goals,
        f"{start.name} → {goal.name}, {start.n} vehicles, k_tight {k_tight:g}",
        perm,
        method,
    )


def n_to_a(library: FormationLibrary, k_tight: float = 10.0, seed: int = 0) -> Scenario:
    """Paper §4.3 / Table 1: ``paper-N`` → ``paper-A`` scaled by ``k_tight`` (10 sparse, 2 compact)."""
    start = resolve_formation("paper-N", library=library, k_tight=k_tight)
    goal = resolve_formation("paper-A", start.n, library=library, k_tight=k_tight)
    return from_formations(start, goal, k_tight=k_tight, seed=seed, name="n-to-a")


def m_to_a(library: FormationLibrary, seed: int = 0) -> Scenario:
    """Paper §4.4: ``M`` at z = 10 m → ``A`` at z = 50 m, 13 vehicles."""
    start = resolve_formation("M", library=library)
    goal = resolve_formation("A", start.n, library=library)
    return from_formations(start, goal, seed=seed, name="m-to-a")


def get_scenario(name: str, *, library: FormationLibrary, k_tight: float = 10.0, seed: int = 0) -> Scenario:
    """A named scenario (:data:`SCENARIO_NAMES`); InputError for an unknown name."""
    if name == "swap4":
        return swap4()
    if name == "n-to-a":
        return n_to_a(library, k_tight, seed)
    if name == "m-to-a":
        return m_to_a(library, seed)
    raise InputError(f"unknown scenario {name!r}; known: {', '.join(SCENARIO_NAMES)}")


def cube_side_m(n: int, r_min_m: float = SAFETY.r_min_m) -> float:
    """Side of the cube holding ``n`` random start (or goal) points at constant density [m]:
    ``4·r_min·n^(1/3)``, i.e. one vehicle per (4·r_min)³ (13 → 14.1 m, 100 → 27.8 m at 1.5 m)."""
    return 4.0 * r_min_m * n ** (1.0 / 3.0)


def random_points(
    n: int, rng: np.random.Generator, side_m: float, min_sep_m: float, scale_z_c: float, base_z_m: float
) -> np.ndarray:
    """``n`` uniform points in the cube ``[0, side]² × [base_z, base_z + side]`` at least ``min_sep_m``
    apart in the scaled metric ``||diag(1, 1, c)⁻¹ Δ||₂`` (random sequential rejection)."""
    scale = np.array([1.0, 1.0, scale_z_c])
    pts = np.empty((n, 3))
    count, tries = 0, 0
    while count < n:
        tries += 1
        if tries > 200_000:
            raise ConfigError(f"could not place {n} points {min_sep_m} m apart in a {side_m:.1f} m cube")
        p = rng.uniform(0.0, side_m, 3)
        p[2] += base_z_m
        if count and np.min(np.linalg.norm((pts[:count] - p) / scale, axis=1)) < min_sep_m:
            continue
        pts[count] = p
        count += 1
    return pts


def random_transition(
    n: int, seed: int, *, r_min_m: float = SAFETY.r_min_m, scale_z_c: float = SAFETY.scale_z_c, base_z_m: float = 10.0
) -> Scenario:
    """Random start and goal sets of ``n`` vehicles (Luis & Schoellig RA-L 2019 style): both in
    the same cube of side :func:`cube_side_m`, every start (and every goal) at least 2·r_min apart
    in the scaled metric; vehicle i flies to goal i (no assignment, so paths cross)."""
    if n < 1:
        raise InputError(f"vehicle count must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    side = cube_side_m(n, r_min_m)
    start = random_points(n, rng, side, 2.0 * r_min_m, scale_z_c, base_z_m)
    goal = random_points(n, rng, side, 2.0 * r_min_m, scale_z_c, base_z_m)
    return Scenario(
        f"random-{n}-s{seed}", start, goal, f"random transition, {n} vehicles, cube {side:.1f} m, seed {seed}"
    )


def separation_required(r_min_m: float, scale_z_c: float) -> str:
    """One-line description of how separation is measured (for reports)."""
    return f"||diag(1,1,{scale_z_c:g})⁻¹ Δ||₂ ≥ {r_min_m:g} m (horizontal {r_min_m:g} m, vertical {scale_z_c * r_min_m:g} m)"


__all__ = [
    "SCENARIO_NAMES",
    "Scenario",
    "assign_goals",
    "cube_side_m",
    "from_formations",
    "get_scenario",
    "m_to_a",
    "n_to_a",
    "random_points",
    "random_transition",
    "separation_required",
    "swap4",
]

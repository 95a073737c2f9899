"""Missions: a sequence of formations (legs) flown by one live run.

A mission file (TOML) names the formations; :func:`load_mission` checks it and resolves every
formation before anything starts, with a one-line error naming the leg and the field::

    name = "demo"             # optional
    vehicles = 13             # optional: the count (letters and shapes are resampled to it)
    start = "grid"            # optional: the formation the take-off flies into (default "grid")
    end = "land"              # land (where they are) | rtl (back over their homes, then land) | hold
    assign = "improved-ga"    # optional: the default assignment method of every leg
    [[leg]]
    formation = "G"           # a name, a letter or a JSON/TOML formation file
    hold_s = 5                # hold the formation this long once every vehicle is in it [s]
    speed_mps = 3.0           # optional: horizontal speed bound of this leg [m/s] (at most the planner's)
    assign = "hungarian"      # optional: this leg's assignment method

``gcs transform --from S --to G`` is the mission ``start = S`` with one leg ``G``. Positions are
ENU metres in the fleet frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.config import ARRIVAL, LIMITS
from core.errors import InputError

#: How a mission ends.
ENDS = ("land", "rtl", "hold")
_MISSION_KEYS = {"name", "vehicles", "start", "end", "assign", "leg"}
_LEG_KEYS = {"formation", "hold_s", "speed_mps", "assign", "name"}


@dataclass(frozen=True)
class Leg:
    """One formation of a mission. ``goal_enu_m`` [m, fleet ENU] (N×3); ``hold_s`` [s];
    ``vel_max_xy_mps`` [m/s] or None (the planner's); ``assign_method`` or None (the run's);
    ``fixed``: vehicle i flies to point i (no assignment: the return over the homes)."""

    name: str
    goal_enu_m: np.ndarray
    hold_s: float = ARRIVAL.hold_s
    vel_max_xy_mps: float | None = None
    assign_method: str | None = None
    fixed: bool = False

    def to_dict(self) -> dict:
        return {"name": self.name, "hold_s": self.hold_s, "vel_max_xy_mps": self.vel_max_xy_mps,
                "assign_method": self.assign_method, "fixed": self.fixed, "n": int(len(self.goal_enu_m))}


@dataclass(frozen=True)
class Mission:
    """A checked mission: the take-off formation, the legs, how it ends."""

    name: str
    start: str
    start_enu_m: np.ndarray
    legs: tuple[Leg, ...]
    end: str = "land"
    assign_method: str = "improved-ga"
    source: str = ""
    legs_spec: tuple[str, ...] = field(default=())

    @property
    def n(self) -> int:
        return int(len(self.start_enu_m))


def _leg_error(where: str, text: str) -> InputError:
    return InputError(f"{where}: {text}")


def load_mission(path: str | Path, n: int | None = None, *, known_methods: tuple[str, ...] = (),
                 altitude_m: float | None = None) -> Mission:
    """Read and check mission file ``path``; ``n`` overrides its ``vehicles``, ``altitude_m`` [m]
    the altitude of its generated formations. Every formation is resolved here, so that a bad
    leg is reported before anything starts."""
    p = Path(path)
    if not p.is_file() and p.suffix == "" and "/" not in str(path):
        from gcs.catalog import missions_dir

        shipped = Path(str(missions_dir())) / f"{path}.toml"  # a shipped mission by name ("demo")
        if shipped.is_file():
            p = shipped
    from gcs.link.fleetfile import read_toml

    data = read_toml(p, "mission file", " (a TOML file, or a shipped mission: demo)")
    return mission_from_dict(data, n, source=str(p), known_methods=known_methods, altitude_m=altitude_m)


def mission_from_dict(data: dict, n: int | None = None, *, source: str = "mission",
                      known_methods: tuple[str, ...] = (), altitude_m: float | None = None) -> Mission:
    """Check a parsed mission (see module docstring) and resolve its formations (generated ones
    at ``altitude_m`` [m]; None: the default)."""
    from gcs.catalog import resolve_formation

    unknown = set(data) - _MISSION_KEYS
    if unknown:
        raise InputError(f"{source}: unknown field {sorted(unknown)[0]!r} (known: {', '.join(sorted(_MISSION_KEYS))})")
    count = n if n is not None else data.get("vehicles")
    if count is not None and (not isinstance(count, int) or isinstance(count, bool) or count < 1):
        raise InputError(f"{source}: vehicles must be a whole number >= 1, got {count!r}")
    end = data.get("end", "land")
    if end not in ENDS:
        raise InputError(f"{source}: end must be one of {', '.join(ENDS)}, got {end!r}")
    default_method = data.get("assign", "improved-ga")
    methods = (*known_methods, "fixed") if known_methods else ()
    if not isinstance(default_method, str) or (methods and default_method not in methods):
        raise InputError(f"{source}: assign {default_method!r} is not a known method ({', '.join(methods)})")
    legs_raw = data.get("leg")
    if not isinstance(legs_raw, list) or not legs_raw:
        raise InputError(f"{source}: no [[leg]] entries (a mission needs at least one formation)")
    start_name = data.get("start", "grid")
    if not isinstance(start_name, str):
        raise InputError(f"{source}: start must be a formation name, got {start_name!r}")
    legs: list[Leg] = []
    count_from = None
    for i, raw in enumerate(legs_raw):
        where = f"{source}: leg {i + 1}"
        if not isinstance(raw, dict):
            raise _leg_error(where, "is not a table")
        bad = set(raw) - _LEG_KEYS
        if bad:
            raise _leg_error(where, f"unknown field {sorted(bad)[0]!r} (known: {', '.join(sorted(_LEG_KEYS))})")
        form = raw.get("formation")
        if not isinstance(form, str) or not form:
            raise _leg_error(where, "field 'formation' is missing or not a string")
        hold = raw.get("hold_s", ARRIVAL.hold_s)
        if isinstance(hold, bool) or not isinstance(hold, (int, float)) or not (0 <= hold <= 3600):
            raise _leg_error(where, f"field 'hold_s' must be a number of seconds in [0, 3600], got {hold!r}")
        speed = raw.get("speed_mps")
        if speed is not None and (isinstance(speed, bool) or not isinstance(speed, (int, float))
                                  or not 0.2 <= speed <= LIMITS.vel_max_xy_mps):
            raise _leg_error(where, f"field 'speed_mps' must be in [0.2, {LIMITS.vel_max_xy_mps:g}] m/s (the "
                             f"planner's bound), got {speed!r}")
        method = raw.get("assign")
        if method is not None and (not isinstance(method, str) or (methods and method not in methods)):
            raise _leg_error(where, f"field 'assign' {method!r} is not a known method ({', '.join(methods)})")
        try:
            f = resolve_formation(form, count, altitude_m=altitude_m)
        except InputError as exc:
            raise _leg_error(where, f"field 'formation': {exc}") from None
        if count is None:
            count, count_from = f.n, where
        elif f.n != count:
            raise _leg_error(where, f"field 'formation': {form!r} has {f.n} slots, the mission flies {count}"
                             + (f" (from {count_from})" if count_from else ""))
        if float(np.min(f.points_enu_m[:, 2])) < 2.0:
            raise _leg_error(where, f"field 'formation': every slot of {form!r} must be at least 2 m above the ground")
        legs.append(Leg(str(raw.get("name") or f.name), f.points_enu_m.copy(), float(hold),
                        None if speed is None else float(speed), method))
    try:
        start = resolve_formation(start_name, count, altitude_m=altitude_m)
    except InputError as exc:
        raise InputError(f"{source}: field 'start': {exc}") from None
    if start.n != count:
        raise InputError(f"{source}: field 'start': {start_name!r} has {start.n} slots, the mission flies {count}")
    return Mission(str(data.get("name") or Path(source).stem), start.name, start.points_enu_m.copy(), tuple(legs),
                   end, default_method, source, tuple(str(r.get("formation")) for r in legs_raw))


def closest_ground_pair(points_enu_m: np.ndarray) -> tuple[float, int, int]:
    """The smallest horizontal distance between two points [m] and their indices (inf, 0, 0
    for fewer than two)."""
    p = np.asarray(points_enu_m, float)
    if len(p) < 2:
        return math.inf, 0, 0
    d = np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1)
    d[np.eye(len(p), dtype=bool)] = np.inf
    a, b = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(d[a, b]), int(a), int(b)


def ground_spacing_m(points_enu_m: np.ndarray) -> float:
    """The smallest horizontal distance between two points [m] (inf for fewer than two)."""
    return closest_ground_pair(points_enu_m)[0]

"""Formations: named sets of slots in the fleet frame.

All coordinates are ENU metres in the fleet frame (x east, y north, z up) about the fleet origin.

Names a user can ask for (``resolve_formation``):

- ``M``, ``A``: the paper's §4.4 semi-physical test, 13 vehicles (M at z = 10 m, A at z = 50 m).
  With another vehicle count they are generated from the stroke data like any other letter.
- ``paper-N``, ``paper-A``: Table 1, 13 vehicles, multiplied by ``k_tight``.
- any capital letter ``A``–``Z`` or digit ``0``–``9`` (also as ``letter-X``): generated from
  the glyph strokes with vehicles spaced evenly along the strokes.
- ``line``, ``grid``, ``circle``: simple shapes with ``spacing_m`` between neighbours.
- a JSON or TOML file holding ``{"points_enu_m": [[x, y, z], ...]}`` (see :func:`spec_kind`).

This module is pure: the paper sets and glyph strokes come in as a :class:`FormationLibrary`, a
file's parsed content as ``file_data``. ``gcs.catalog`` reads them from disk.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from core.config import SAFETY
from core.errors import FormationError

#: Default minimum spacing between two slots [m]: the DMPC's default safety radius r_min.
DEFAULT_MIN_SPACING_M = SAFETY.r_min_m
#: Default neighbour spacing of generated letters and shapes [m]. 4 m keeps vertically stacked
#: slots clear of r_min = 1.5 m in the DMPC's ellipsoid metric (z scaled by c = 2), and the
#: tightest corner of a glyph still above r_min.
DEFAULT_SPACING_M = 4.0
#: Default altitude of generated formations [m above the fleet origin].
DEFAULT_ALTITUDE_M = 10.0
#: Paper §4.4 vehicle count.
PAPER_COUNT = 13

SHAPES = ("line", "grid", "circle")
PLANES = ("horizontal", "vertical")


@dataclass(frozen=True)
class Formation:
    """A named set of slots.

    Attributes
    ----------
    name : str
        Name or file path it came from.
    points_enu_m : numpy.ndarray
        Slot positions, shape (n, 3), ENU metres in the fleet frame.
    description : str
        One line for listings.
    """

    name: str
    points_enu_m: np.ndarray
    description: str = ""

    def __post_init__(self) -> None:
        pts = np.array(self.points_enu_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1:
            raise FormationError(f"formation {self.name}: points_enu_m must be a list of [x, y, z]")
        pts.setflags(write=False)
        object.__setattr__(self, "points_enu_m", pts)

    @property
    def n(self) -> int:
        """Number of slots."""
        return int(self.points_enu_m.shape[0])

    def to_dict(self) -> dict:
        """The JSON shape ``formations show --json`` prints and formation files hold."""
        return {"name": self.name, "points_enu_m": self.points_enu_m.tolist()}


@dataclass(frozen=True)
class FormationInfo:
    """One row of ``gcs formations``."""

    name: str
    kind: str
    count: str
    description: str = field(default="")


# --------------------------------------------------------------------------------------------
# Library data
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FormationLibrary:
    """The named data formations are built from, as parsed from the shipped TOML files.

    Attributes
    ----------
    paper_sets : Mapping[str, dict]
        Name → ``{"points_enu_m": [[x, y, z], ...], "description": str, "scaled_by_k_tight": bool}``.
    glyphs : Mapping[str, list[dict]]
        Glyph → strokes, each ``{"v": [[u, v], ...], "closed": bool, "attached": str}``.
    """

    paper_sets: Mapping[str, dict]
    glyphs: Mapping[str, list[dict]]

    @classmethod
    def from_data(
        cls, paper_data: Mapping[str, Any], strokes_data: Mapping[str, Any], *, paper_where: str, strokes_where: str
    ) -> FormationLibrary:
        """Check the parsed paper-set and stroke tables; FormationError naming ``*_where`` if malformed."""
        for name, entry in paper_data.items():
            formation_from_data(f"{paper_where} [{name}]", entry)
        glyphs = strokes_data.get("glyphs")
        if not isinstance(glyphs, dict) or not all(
            isinstance(strokes, list)
            and strokes
            and all(isinstance(st, dict) and isinstance(st.get("v"), list) and len(st["v"]) >= 2 for st in strokes)
            for strokes in glyphs.values()
        ):
            raise FormationError(f'{strokes_where}: expected a [glyphs] table of stroke lists {{v = [[u, v], ...]}}')
        return cls(dict(paper_data), dict(glyphs))


def list_formations(library: FormationLibrary) -> list[FormationInfo]:
    """Every formation name a user can ask for."""
    rows = []
    for name, entry in library.paper_sets.items():
        n = len(entry["points_enu_m"])
        scaled = " (x k_tight)" if entry.get("scaled_by_k_tight") else ""
        rows.append(FormationInfo(name, "paper", str(n), entry.get("description", "") + scaled))
    glyphs = sorted(library.glyphs)
    rows.append(
        FormationInfo(
            "A-Z, 0-9",
            "letter",
            "any n >= 2",
            f"generated from strokes ({len(glyphs)} glyphs); also 'letter-X'",
        )
    )
    for shape in SHAPES:
        rows.append(FormationInfo(shape, "shape", "any n >= 2", f"{shape} with spacing_m between neighbours"))
    rows.append(FormationInfo("PATH.json|PATH.toml", "file", "file's", '{"points_enu_m": [[x, y, z], ...]}'))
    return rows


def known_names(library: FormationLibrary) -> list[str]:
    """Names for error messages."""
    return list(library.paper_sets) + ["A-Z", "0-9", "letter-X"] + list(SHAPES)


# --------------------------------------------------------------------------------------------
# Resolution
# --------------------------------------------------------------------------------------------


def resolve_formation(
    spec: str,
    n: int | None = None,
    *,
    library: FormationLibrary,
    file_data: Mapping[str, Any] | None = None,
    k_tight: float = 10.0,
    spacing_m: float | None = None,
    altitude_m: float | None = None,
    plane: str = "horizontal",
    origin_enu_m: Sequence[float] = (0.0, 0.0, 0.0),
    min_spacing_m: float | None = DEFAULT_MIN_SPACING_M,
) -> Formation:
    """Turn a name or a file path into a validated formation of ``n`` slots.

    Parameters
    ----------
    spec : str
        Formation name or path to a JSON/TOML file (see module docstring).
    n : int, optional
        Vehicle count. Files and paper sets must hold at least ``n`` points (the first ``n`` are
        used); generated formations get exactly ``n``. Default: the set's own count, 13 for
        generated ones.
    library : FormationLibrary
        Paper sets and glyph strokes.
    file_data : mapping, optional
        Parsed content of the file ``spec`` names, when :func:`spec_kind` (plus an existence check
        for a bare unknown name) says ``spec`` is a file; the caller does the reading.
    k_tight : float
        Compactness factor of the Table 1 sets (``paper-N``, ``paper-A``).
    spacing_m : float, optional
        Neighbour spacing of generated letters and shapes [m]; default ``DEFAULT_SPACING_M``.
    altitude_m : float, optional
        Altitude [m] of generated formations (the lowest point of a vertical one); default 10 m.
    plane : {"horizontal", "vertical"}
        Plane of generated letters: horizontal (x east, y north at constant z) or vertical (x
        east, z up at constant y).
    origin_enu_m : sequence of 3 floats
        Offset added to generated formations [m, ENU].
    min_spacing_m : float or None
        Reject formations with two slots closer than this [m]; None skips the check.

    Raises
    ------
    FormationError
        Unknown name, invalid file content, too few points, non-finite values, slots too
        close.
    """
    if n is not None and n < 1:
        raise FormationError(f"vehicle count must be >= 1, got {n}")
    if plane not in PLANES:
        raise FormationError(f"plane must be one of {', '.join(PLANES)}, got {plane!r}")
    if not (math.isfinite(k_tight) and k_tight > 0):
        raise FormationError(f"k_tight must be a positive number, got {k_tight}")
    spacing = DEFAULT_SPACING_M if spacing_m is None else float(spacing_m)
    if not (math.isfinite(spacing) and spacing > 0):
        raise FormationError(f"spacing must be a positive number of metres, got {spacing_m}")
    altitude = DEFAULT_ALTITUDE_M if altitude_m is None else float(altitude_m)
    origin = np.asarray(origin_enu_m, dtype=float)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise FormationError(f"origin must be three finite numbers (x, y, z metres), got {origin_enu_m}")

    if file_data is not None:
        formation = formation_from_data(spec, file_data)
    elif spec_kind(spec, library) == "file":
        raise FormationError(f"{spec}: formation file was not read")
    else:
        formation = _resolve_unchecked(spec, n, library, k_tight, spacing, altitude, plane, origin)
    validate_points(formation.points_enu_m, where=f"formation {formation.name}", n=n, min_spacing_m=min_spacing_m)
    if n is not None and formation.n > n:
        formation = Formation(formation.name, formation.points_enu_m[:n], formation.description)
    return formation


def _resolve_unchecked(
    spec: str,
    n: int | None,
    library: FormationLibrary,
    k_tight: float,
    spacing: float,
    altitude: float,
    plane: str,
    origin: np.ndarray,
) -> Formation:
    paper = library.paper_sets
    if spec in paper and not (spec in ("M", "A") and n not in (None, PAPER_COUNT)):
        entry = paper[spec]
        pts = np.asarray(entry["points_enu_m"], dtype=float)
        if entry.get("scaled_by_k_tight"):
            pts = pts * k_tight
        return Formation(spec, pts, entry.get("description", ""))
    count = PAPER_COUNT if n is None else n
    glyph = spec.removeprefix("letter-")
    if glyph in library.glyphs:
        strokes = library.glyphs[glyph]
        pts2 = glyph_points(strokes, count) * (spacing / _glyph_spacing_units(strokes, count))
        return Formation(spec, _place(pts2, plane, altitude, origin), f"letter {glyph}, {count} slots")
    if spec in SHAPES:
        return Formation(spec, shape_points(spec, count, spacing, altitude) + origin, f"{spec}, {count} slots")
    raise FormationError(
        f"unknown formation {spec!r}; known: {', '.join(known_names(library))}, or a .json/.toml file"
    )


def spec_kind(spec: str, library: FormationLibrary) -> Literal["file", "name", "unknown"]:
    """How to read ``spec``: "file" if it ends in .json/.toml or holds a path separator, else "name"
    if it is a known name, else "unknown" (the I/O side reads it as a file if one exists)."""
    if spec.endswith((".json", ".toml")) or "/" in spec or os.sep in spec:
        return "file"
    glyph = spec.removeprefix("letter-")
    if spec in library.paper_sets or glyph in library.glyphs or spec in SHAPES:
        return "name"
    return "unknown"


def formation_from_data(name: str, data: Any) -> Formation:
    """Formation from a file's parsed ``{"points_enu_m": [[x, y, z], ...]}`` (values unchecked).

    ``name`` (the file) starts every FormationError message."""
    if not isinstance(data, Mapping) or "points_enu_m" not in data:
        raise FormationError(f'{name}: missing "points_enu_m" (expected {{"points_enu_m": [[x, y, z], ...]}})')
    pts = data["points_enu_m"]
    if not isinstance(pts, list) or not pts or not all(
        isinstance(p, list) and len(p) == 3 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
        for p in pts
    ):
        raise FormationError(f"{name}: points_enu_m must be a non-empty list of [x, y, z] numbers")
    return Formation(name, np.asarray(pts, dtype=float), str(data.get("description", data.get("name", ""))))


def validate_points(
    points_enu_m: np.ndarray, *, where: str, n: int | None = None, min_spacing_m: float | None = DEFAULT_MIN_SPACING_M
) -> None:
    """Raise FormationError naming ``where`` and the problem: NaN/inf, too few points, too close."""
    pts = np.asarray(points_enu_m, dtype=float)
    bad = ~np.all(np.isfinite(pts), axis=1)
    if bad.any():
        raise FormationError(f"{where}: point {int(np.argmax(bad))} is not finite (NaN or inf)")
    if n is not None and pts.shape[0] < n:
        raise FormationError(f"{where}: has {pts.shape[0]} points, fewer than the {n} vehicles")
    use = pts if n is None else pts[:n]
    if min_spacing_m is not None and use.shape[0] >= 2:
        d = np.linalg.norm(use[:, None, :] - use[None, :, :], axis=2)
        d[np.diag_indices_from(d)] = np.inf
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        if d[i, j] < min_spacing_m:
            raise FormationError(
                f"{where}: points {min(i, j)} and {max(i, j)} are {d[i, j]:.2f} m apart, "
                f"closer than the minimum spacing {min_spacing_m:g} m"
            )


# --------------------------------------------------------------------------------------------
# Generated letters
# --------------------------------------------------------------------------------------------

_SHARP_TURN_RAD = math.radians(40.0)


def _segments(strokes: Sequence[Mapping[str, Any]]) -> list[tuple[np.ndarray, int]]:
    """Split a glyph into polylines with no sharp corner inside, each with an end bonus.

    The bonus is the number of ends that carry a point (closed loops: 0 extra, an open run with
    both ends free: +1, one end attached: 0, both attached: -1) — so a run of length l with
    spacing d holds l/d + bonus points.
    """
    runs: list[tuple[np.ndarray, bool, bool]] = []  # (vertices, start_has_point, end_has_point)
    for stroke in strokes:
        v = np.asarray(stroke["v"], dtype=float)
        closed = bool(stroke.get("closed", False))
        attached = stroke.get("attached", "")
        if closed:
            v = np.vstack([v, v[:1]])
        # Vertices with a sharp turn become run boundaries that always carry a point.
        cuts = [0]
        for k in range(1, len(v) - 1):
            a, b = v[k] - v[k - 1], v[k + 1] - v[k]
            turn = math.acos(max(-1.0, min(1.0, float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))))))
            if turn > _SHARP_TURN_RAD:
                cuts.append(k)
        cuts.append(len(v) - 1)
        for ci in range(len(cuts) - 1):
            first, last = ci == 0, ci == len(cuts) - 2
            # A run's start point is placed only by the first run (later runs start on the
            # previous run's corner point); a closed loop's start is placed once, by its first run.
            start_pt = first and (closed or attached not in ("start", "both"))
            end_pt = not (last and (closed or attached in ("end", "both")))
            runs.append((v[cuts[ci] : cuts[ci + 1] + 1], start_pt, end_pt))
    return [(verts, (1 if s else 0) | (2 if e else 0)) for verts, s, e in runs]


def _polyline_at(verts: np.ndarray, s: np.ndarray) -> np.ndarray:
    seg = np.diff(verts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = (s - cum[idx]) / np.where(seg_len[idx] > 0, seg_len[idx], 1.0)
    return verts[idx] + seg[idx] * frac[:, None]


def glyph_points(strokes: Sequence[Mapping[str, Any]], n: int) -> np.ndarray:
    """``n`` points spaced evenly along a glyph's ``strokes`` (``FormationLibrary.glyphs[g]``), in
    glyph units (u right, v up), (n, 2)."""
    if n < 1:
        raise FormationError(f"a letter formation needs at least 1 vehicle, got {n}")
    runs = _segments(strokes)
    lengths = np.array([np.linalg.norm(np.diff(v, axis=0), axis=1).sum() for v, _ in runs])
    # Points a run holds for spacing d: l/d - 1 + (#ends carrying a point).
    bonus = np.array([((code & 1) > 0) + ((code & 2) > 0) - 1 for _, code in runs], dtype=float)
    total = lengths.sum()
    # Solve sum(max(0, l/d + bonus)) = n for d by bisection (monotone in d).
    lo, hi = 1e-6, total * 4 + 1.0

    def count(d: float) -> np.ndarray:
        return np.maximum(0.0, lengths / d + bonus)

    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if count(mid).sum() > n:
            lo = mid
        else:
            hi = mid
    raw = count(hi)
    alloc = np.floor(raw).astype(int)
    # Largest remainder to reach exactly n.
    for k in np.argsort(-(raw - alloc))[: max(0, n - int(alloc.sum()))]:
        alloc[k] += 1
    while alloc.sum() > n:
        alloc[int(np.argmax(alloc))] -= 1
    pts = []
    for (verts, code), c, l in zip(runs, alloc, lengths):
        if c <= 0:
            continue
        s_pt, e_pt = bool(code & 1), bool(code & 2)
        slots = c - 1 + (not s_pt) + (not e_pt)  # gaps between c points plus skipped ends
        if slots <= 0:
            s = np.array([l / 2])
        else:
            step = l / slots
            s = np.arange(c) * step + (0.0 if s_pt else step)
        pts.append(_polyline_at(verts, s))
    return np.vstack(pts)[:n]


def _glyph_spacing_units(strokes: Sequence[Mapping[str, Any]], n: int) -> float:
    """Median nearest-neighbour distance of the glyph's points, in glyph units."""
    p = glyph_points(strokes, n)
    if len(p) < 2:
        return 1.0
    d = np.linalg.norm(p[:, None] - p[None, :], axis=2)
    d[np.diag_indices_from(d)] = np.inf
    return float(np.median(d.min(axis=1)))


def _place(uv: np.ndarray, plane: str, altitude_m: float, origin: np.ndarray) -> np.ndarray:
    uv = uv - np.array([uv[:, 0].min(), uv[:, 1].min()])
    if plane == "horizontal":
        pts = np.column_stack([uv[:, 0], uv[:, 1], np.full(len(uv), altitude_m)])
    else:
        pts = np.column_stack([uv[:, 0], np.zeros(len(uv)), uv[:, 1] + altitude_m])
    return pts + origin


# --------------------------------------------------------------------------------------------
# Simple shapes
# --------------------------------------------------------------------------------------------


def shape_points(shape: str, n: int, spacing_m: float, altitude_m: float) -> np.ndarray:
    """Line (along east), square-ish grid, or circle with ``spacing_m`` between neighbours, (n, 3)."""
    if shape == "line":
        xy = np.column_stack([np.arange(n) * spacing_m, np.zeros(n)])
    elif shape == "grid":
        cols = int(math.ceil(math.sqrt(n)))
        k = np.arange(n)
        xy = np.column_stack([(k % cols) * spacing_m, (k // cols) * spacing_m])
    elif shape == "circle":
        radius = spacing_m / (2 * math.sin(math.pi / n)) if n > 1 else 0.0
        a = 2 * math.pi * np.arange(n) / max(n, 1)
        xy = np.column_stack([radius * np.cos(a), radius * np.sin(a)])
    else:  # pragma: no cover - guarded by the caller
        raise FormationError(f"unknown shape {shape!r}")
    return np.column_stack([xy, np.full(n, altitude_m)])


def ground_homes_enu_m(points_enu_m: np.ndarray, min_spacing_m: float = SAFETY.r_min_m) -> tuple[np.ndarray, str]:
    """Ground positions (z = 0) for the vehicles of a formation, and how they were made.

    The formation's z is its flight altitude: each vehicle stands under its slot. If two slots
    stand above each other (a vertical formation), the formation is laid flat instead
    (x, y + z − z_min), and failing that a 5 m grid is used. Homes are ``min_spacing_m`` [m]
    apart at least (horizontally).
    """
    pts = np.asarray(points_enu_m, dtype=float)

    def ok(ground: np.ndarray) -> bool:
        if len(ground) < 2:
            return True
        d = np.linalg.norm(ground[:, None, :2] - ground[None, :, :2], axis=-1)
        return float(d[~np.eye(len(ground), dtype=bool)].min()) >= min_spacing_m

    under = np.column_stack([pts[:, 0], pts[:, 1], np.zeros(len(pts))])
    if ok(under):
        return under, "under the formation"
    flat = np.column_stack([pts[:, 0], pts[:, 1] + pts[:, 2] - pts[:, 2].min(), np.zeros(len(pts))])
    if ok(flat):
        return flat, "formation laid flat (slots stand above each other)"
    cols = int(np.ceil(np.sqrt(len(pts))))
    grid = np.array([[5.0 * (i % cols), 5.0 * (i // cols), 0.0] for i in range(len(pts))])
    return grid, "5 m grid (formation slots too close on the ground)"


@dataclass(frozen=True)
class Tightest:
    """The closest pair of slots of a formation: in the planner's ellipsoid metric
    ``||M⁻¹(p_i − p_j)||_n`` with M = diag(scale_m) [m], and Euclidean [m]."""

    scaled_m: float
    euclidean_m: float
    pair: tuple[int, int]


def tightest_pair(points_enu_m: np.ndarray, scale_m: Sequence[float] = (1.0, 1.0, 2.0), norm_n: int = 2) -> Tightest:
    """The closest pair of ``points_enu_m`` [m, fleet ENU] (inf for fewer than two points)."""
    p = np.asarray(points_enu_m, float)
    if len(p) < 2:
        return Tightest(math.inf, math.inf, (0, 0))
    diff = p[:, None, :] - p[None, :, :]
    s = np.linalg.norm(diff / np.asarray(scale_m, float), ord=norm_n, axis=-1)
    s[np.eye(len(p), dtype=bool)] = np.inf
    i, j = np.unravel_index(int(np.argmin(s)), s.shape)
    return Tightest(float(s[i, j]), float(np.linalg.norm(diff[i, j])), (int(min(i, j)), int(max(i, j))))


def check_flyable(formation: Formation, *, r_min_m: float, need_m: float, scale_m: Sequence[float] = (1.0, 1.0, 2.0),
                  norm_n: int = 2, k_tight: float | None = None, label: str | None = None) -> None:
    """FormationError (one line) when two slots of ``formation`` are closer than ``need_m`` [m]
    in the planner's ellipsoid metric: below r_min no vehicles may stand there at all; below
    ``need_m`` (r_min plus the planner's margin) the planner keeps them apart farther than their
    slots, so they cannot all arrive. ``k_tight``: the formation is scaled by it, and the line
    names the smallest value that flies."""
    t = tightest_pair(formation.points_enu_m, scale_m, norm_n)
    if t.scaled_m >= need_m - 1e-9:
        return
    why = (f"below r_min {r_min_m:g} m: infeasible" if t.scaled_m < r_min_m else
           f"below the {need_m:.2f} m the planner keeps between vehicles (r_min {r_min_m:g} m + its margin): "
           "they cannot all arrive")
    hint = (f"; the smallest --k-tight that flies is {math.ceil(k_tight * need_m / t.scaled_m * 100 - 1e-6) / 100:g}"
            if k_tight is not None and t.scaled_m > 0 else "")
    raise FormationError(f"{label or f'formation {formation.name!r}'}: slots {t.pair[0]} and {t.pair[1]} are "
                         f"{t.scaled_m:.2f} m apart in the ellipsoid metric (c = {scale_m[2]:g}; "
                         f"{t.euclidean_m:.2f} m Euclidean), {why}{hint}")

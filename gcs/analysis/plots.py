"""Figures in the style of the paper (matplotlib, Agg canvas, no pyplot state).

Reusable functions taking plain arrays, shared by ``gcs plan --plots`` and ``gcs analyze --plots``:

* :func:`fig_trajectories_3d` — 3-D trajectories (paper Figs. 9, 15, 19, 27);
* :func:`fig_pair_distances` — distance between vehicles over time with the r_min line (Fig. 10);
* :func:`fig_velocity` — x / y velocity curves per vehicle (Figs. 11–12);
* :func:`fig_displacement` — x / y / z displacement curves per vehicle (Figs. 16–18, 20–22);
* :func:`save_figures` — all of them into a folder as PNG.

Arrays: ``times_s`` (T,) [s]; ``pos_enu_m`` (T, N, 3) [m, fleet ENU]; ``vel_enu_mps`` (T, N, 3)
[m/s]. Each ``fig_*`` returns a :class:`matplotlib.figure.Figure`; save it with
``fig.savefig(path)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

_AXES = {"x": 0, "y": 1, "z": 2}


def _figure(width_in: float = 7.0, height_in: float = 4.5) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=110)
    FigureCanvasAgg(fig)  # attach an Agg canvas: savefig works without pyplot
    return fig


def _labels(n: int, labels: Sequence[str] | None) -> list[str]:
    return list(labels) if labels is not None else [f"UAV {i + 1}" for i in range(n)]


def _legend(ax, n: int) -> None:
    if n <= 16:
        ax.legend(fontsize=7, ncol=2 if n > 6 else 1, loc="best")


def fig_trajectories_3d(
    pos_enu_m: np.ndarray,
    goal_enu_m: np.ndarray | None = None,
    *,
    labels: Sequence[str] | None = None,
    title: str = "Trajectories",
) -> Figure:
    """3-D trajectories, start (o) and end (x) markers, goals (*) when given."""
    pos = np.asarray(pos_enu_m, dtype=float)
    n = pos.shape[1]
    names = _labels(n, labels)
    fig = _figure(7.0, 6.0)
    ax = fig.add_subplot(projection="3d")
    for i in range(n):
        (line,) = ax.plot(pos[:, i, 0], pos[:, i, 1], pos[:, i, 2], lw=1.2, label=names[i])
        ax.scatter(*pos[0, i], marker="o", s=14, color=line.get_color())
        ax.scatter(*pos[-1, i], marker="x", s=18, color=line.get_color())
    if goal_enu_m is not None:
        g = np.asarray(goal_enu_m, dtype=float)
        ax.scatter(g[:, 0], g[:, 1], g[:, 2], marker="*", s=30, color="k", label="goal")
    pts = pos.reshape(-1, 3) if goal_enu_m is None else np.vstack([pos.reshape(-1, 3), np.asarray(goal_enu_m, float)])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    for k, setter in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
        if hi[k] - lo[k] < 2.0:  # a flat axis (planar formation): show ±1 m, not solver noise
            mid = 0.5 * (hi[k] + lo[k])
            setter(mid - 1.0, mid + 1.0)
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.set_zlabel("z (up) [m]")
    ax.set_title(title)
    _legend(ax, n)
    return fig


def pair_distances(pos_enu_m: np.ndarray, scale_z_c: float = 1.0) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Distances of every pair over time: (T, P) [m] (z divided by ``scale_z_c``) and the pairs."""
    pos = np.asarray(pos_enu_m, dtype=float)
    n = pos.shape[1]
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    if not pairs:
        return np.zeros((pos.shape[0], 0)), pairs
    ii = np.array([p[0] for p in pairs])
    jj = np.array([p[1] for p in pairs])
    d = (pos[:, ii] - pos[:, jj]) / np.array([1.0, 1.0, scale_z_c])
    return np.linalg.norm(d, axis=2), pairs


def fig_pair_distances(
    times_s: np.ndarray,
    pos_enu_m: np.ndarray,
    r_min_m: float,
    *,
    scale_z_c: float = 1.0,
    dense_times_s: np.ndarray | None = None,
    dense_min_m: np.ndarray | None = None,
    max_pairs: int = 12,
    labels: Sequence[str] | None = None,
    title: str = "Distance between vehicles",
) -> Figure:
    """Pair distances over time with the r_min line (Fig. 10).

    Shows every pair when there are at most ``max_pairs``, else the ``max_pairs`` pairs that came
    closest, plus the minimum over all pairs (from the dense curve when given, e.g. the offline
    simulator's 0.01 s check). ``scale_z_c`` > 1 plots the scaled (ellipsoid) distance."""
    t = np.asarray(times_s, dtype=float)
    d, pairs = pair_distances(pos_enu_m, scale_z_c)
    names = _labels(np.asarray(pos_enu_m).shape[1], labels)
    fig = _figure()
    ax = fig.add_subplot()
    if pairs:
        order = np.argsort(d.min(axis=0))[:max_pairs] if len(pairs) > max_pairs else np.arange(len(pairs))
        for p in order:
            i, j = pairs[p]
            ax.plot(t, d[:, p], lw=1.0, label=f"{names[i]}–{names[j]}")
        if dense_times_s is not None and dense_min_m is not None and len(dense_min_m):
            ax.plot(dense_times_s, dense_min_m, color="k", lw=0.8, ls=":", label="min over pairs (0.01 s)")
        elif len(pairs) > max_pairs:
            ax.plot(t, d.min(axis=1), color="k", lw=0.8, ls=":", label="min over pairs")
    ax.axhline(r_min_m, color="r", ls="--", lw=1.2, label=f"r_min = {r_min_m:g} m")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("scaled distance [m]" if scale_z_c != 1.0 else "distance [m]")
    ax.set_title(title)
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    return fig


def fig_velocity(
    times_s: np.ndarray, vel_enu_mps: np.ndarray, axis: str, *, labels: Sequence[str] | None = None, title: str | None = None
) -> Figure:
    """Velocity along ``axis`` ("x", "y" or "z") per vehicle over time (Figs. 11–12)."""
    return _fig_axis_series(times_s, vel_enu_mps, axis, labels, f"{axis} velocity [m/s]",
                            title or f"{axis}-direction velocity")


def fig_displacement(
    times_s: np.ndarray, pos_enu_m: np.ndarray, axis: str, *, labels: Sequence[str] | None = None, title: str | None = None
) -> Figure:
    """Position along ``axis`` ("x", "y" or "z") per vehicle over time (Figs. 16–18)."""
    return _fig_axis_series(times_s, pos_enu_m, axis, labels, f"{axis} [m]", title or f"{axis}-direction displacement")


def _fig_axis_series(
    times_s: np.ndarray, series: np.ndarray, axis: str, labels: Sequence[str] | None, ylabel: str, title: str
) -> Figure:
    """One line per vehicle of ``series[:, i, axis]`` (shape (T, n, 3)) over time."""
    k = _AXES[axis]
    a = np.asarray(series, dtype=float)
    names = _labels(a.shape[1], labels)
    fig = _figure()
    ax = fig.add_subplot()
    for i in range(a.shape[1]):
        ax.plot(times_s, a[:, i, k], lw=1.0, label=names[i])
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    _legend(ax, a.shape[1])
    return fig


def save_figures(
    out_dir: str | Path,
    times_s: np.ndarray,
    pos_enu_m: np.ndarray,
    vel_enu_mps: np.ndarray,
    r_min_m: float,
    *,
    goal_enu_m: np.ndarray | None = None,
    scale_z_c: float = 1.0,
    dense_times_s: np.ndarray | None = None,
    dense_min_m: np.ndarray | None = None,
    prefix: str = "",
    title: str = "",
) -> list[Path]:
    """Write all the figures as PNG into ``out_dir`` (created); return the paths.

    Files: ``trajectories_3d.png``, ``distances.png``, ``velocity_x.png``, ``velocity_y.png``,
    ``displacement_x.png``, ``displacement_y.png``, ``displacement_z.png`` (with ``prefix``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tag = f"{title}: " if title else ""
    figs = {
        "trajectories_3d": fig_trajectories_3d(pos_enu_m, goal_enu_m, title=f"{tag}trajectories"),
        "distances": fig_pair_distances(
            times_s, pos_enu_m, r_min_m, scale_z_c=scale_z_c, dense_times_s=dense_times_s,
            dense_min_m=dense_min_m, title=f"{tag}distance between vehicles",
        ),
        "velocity_x": fig_velocity(times_s, vel_enu_mps, "x", title=f"{tag}x-direction velocity"),
        "velocity_y": fig_velocity(times_s, vel_enu_mps, "y", title=f"{tag}y-direction velocity"),
        "displacement_x": fig_displacement(times_s, pos_enu_m, "x", title=f"{tag}x-direction displacement"),
        "displacement_y": fig_displacement(times_s, pos_enu_m, "y", title=f"{tag}y-direction displacement"),
        "displacement_z": fig_displacement(times_s, pos_enu_m, "z", title=f"{tag}z-direction displacement"),
    }
    paths = []
    for name, fig in figs.items():
        path = out / f"{prefix}{name}.png"
        fig.savefig(path, bbox_inches="tight")
        paths.append(path)
    return paths

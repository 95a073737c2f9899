"""Figures (PNG, paper style) and a self-contained HTML report of analysed runs.

    paths = write_plots(analysis, "out/plots")      # {name: Path}
    write_html([analysis_a, analysis_b], "out/report.html")

Figures: ``trajectories_3d`` (3-D paths, start and goal formations, assignment lines),
``separation`` (distance between vehicles over time with the r_min line), ``displacement``
(x/y/z per vehicle), ``velocity`` (vx/vy/vz per vehicle), ``formation_error`` (RMS and max
distance to the assigned slots), ``solver_time`` (solve-time histogram per vehicle).
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import InputError
from gcs.analysis.analyze import Analysis

PLOT_NAMES = ("trajectories_3d", "separation", "displacement", "velocity", "formation_error",
              "solver_time")

_MAX_POINTS = 4000  # per line; longer series are decimated for drawing only


_STYLE = {"font.size": 9, "axes.grid": True, "grid.alpha": 0.3}


def _figure(width_in: float, height_in: float):
    """A Figure on an Agg canvas (no pyplot global state, as in gcs.analysis.plots)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _dec(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    n = len(arrays[0])
    if n <= _MAX_POINTS:
        return arrays
    step = int(np.ceil(n / _MAX_POINTS))
    return tuple(a[::step] for a in arrays)


def _shade_window(a: Analysis, ax) -> None:
    """Shade the transform window on a time axis."""
    t0 = a.series.get("t_start_s")
    t1 = a.series.get("t_end_s")
    if t0 is None:
        return
    if t1 is None or not np.isfinite(t1):
        t1 = a.run.log.duration_s if a.run is not None else t0
    ax.axvspan(t0, t1, color="tab:blue", alpha=0.06, lw=0, label="transform")


def _colours(n: int) -> list:
    import matplotlib

    cmap = matplotlib.colormaps["tab20" if n > 10 else "tab10"]
    return [cmap(k % cmap.N) for k in range(n)]


def _title(a: Analysis) -> str:
    return Path(a.summary["log"]["path"]).name


def fig_trajectories_3d(a: Analysis):
    run = a.run
    fig = _figure(7.5, 6)
    ax = fig.add_subplot(projection="3d")
    cols = _colours(len(run.vehicle_ids))
    for k, i in enumerate(run.vehicle_ids):
        tr = run.pose[i]
        if not len(tr):
            continue
        t, p = _dec(tr.t_s, tr.v)
        t0, t1 = a.series.get("t_start_s", -np.inf), a.series.get("t_end_s", np.inf)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=cols[k], lw=0.6, alpha=0.4)
        w = (t >= t0) & (t <= t1)  # the transform itself in bold
        ax.plot(p[w, 0], p[w, 1], p[w, 2], color=cols[k], lw=1.4, label=f"{i}")
    asg = run.assignment or {}
    start = np.asarray(asg.get("start_enu_m") or [], float).reshape(-1, 3)
    goal_pts = np.asarray(asg.get("goal_enu_m") or [], float).reshape(-1, 3)
    if len(start):
        ax.scatter(start[:, 0], start[:, 1], start[:, 2], marker="o", s=28, c="k",
                   label="start formation")
    if run.goals_enu_m is not None:
        g = run.goals_enu_m
        ax.scatter(g[:, 0], g[:, 1], g[:, 2], marker="*", s=60, c="tab:red",
                   label="goal slots")
    elif len(goal_pts):
        ax.scatter(goal_pts[:, 0], goal_pts[:, 1], goal_pts[:, 2], marker="*", s=60,
                   c="tab:red", label="goal formation")
    if len(start) and len(goal_pts) and asg.get("assignment"):
        for i, j in enumerate(asg["assignment"]):
            if i < len(start) and 0 <= j < len(goal_pts):
                seg = np.stack([start[i], goal_pts[j]])
                ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], "k--", lw=0.6, alpha=0.5)
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.set_title(f"Trajectories — {_title(a)}")
    if len(run.vehicle_ids) <= 16:
        ax.legend(fontsize=6, ncol=2, loc="upper left")
    return fig


def fig_separation(a: Analysis):
    s = a.series["separation"]
    fig = _figure(8, 4)
    ax = fig.add_subplot()
    r_min = a.series["r_min_m"]
    if "dist_m" in s:
        t = s["t_s"]
        d = s["dist_m"]
        step = max(1, int(np.ceil(len(t) / _MAX_POINTS)))
        ax.plot(t[::step], d[::step], color="0.6", lw=0.4, alpha=0.5)
        ax.plot(t[::step], s["fleet_min_dist_m"][::step], color="tab:blue", lw=1.4,
                label="minimum over pairs (Euclidean)")
        dm = s["dist_ellipsoid_m"]
        with np.errstate(all="ignore"):
            mm = np.nanmin(np.where(np.isnan(dm), np.inf, dm), axis=1)
        ax.plot(t[::step], mm[::step], color="tab:green", lw=1.0, ls=":",
                label="minimum over pairs (ellipsoid metric)")
        top = np.nanpercentile(d, 95) if np.isfinite(d).any() else 10.0
        ax.set_ylim(0, max(3 * r_min, float(top)))
    ax.axhline(r_min, color="tab:red", ls="--", lw=1.2, label=f"r_min = {r_min:g} m")
    _shade_window(a, ax)
    sm = a.summary
    if sm["min_time_s"] is not None:
        ax.plot([sm["min_time_s"]], [sm["min_separation_m"]], "rv",
                label=f"min {sm['min_separation_m']:.2f} m, pair {sm['min_pair']}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance between vehicles [m]")
    ax.set_title(f"Pairwise distance — {_title(a)}")
    ax.legend(fontsize=7, loc="upper right")
    return fig


def _per_vehicle_axes(a: Analysis, which: str):
    run = a.run
    fig = _figure(8, 7)
    axes = fig.subplots(3, 1, sharex=True)
    cols = _colours(len(run.vehicle_ids))
    labels = ("x", "y", "z")
    for k, i in enumerate(run.vehicle_ids):
        if which == "pos":
            tr = run.pose[i]
            t, v = tr.t_s, tr.v
        else:
            tr = run.vel[i]
            if len(tr) >= 2:
                t, v = tr.t_s, tr.v
            else:  # no state messages: differentiate the poses
                p = run.pose[i]
                if len(p) < 2:
                    continue
                dt = np.diff(p.t_s)
                ok = dt > 1e-6
                t = ((p.t_s[1:] + p.t_s[:-1]) / 2)[ok]
                v = np.diff(p.v, axis=0)[ok] / dt[ok, None]
        if not len(t):
            continue
        t, v = _dec(t, v)
        for ax_i in range(3):
            axes[ax_i].plot(t, v[:, ax_i], color=cols[k], lw=0.9, label=str(i) if ax_i == 0 else None)
    unit = "[m]" if which == "pos" else "[m/s]"
    for ax in axes:
        _shade_window(a, ax)
    for ax_i, ax in enumerate(axes):
        ax.set_ylabel(f"{'' if which == 'pos' else 'v'}{labels[ax_i]} {unit}")
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(("Displacement" if which == "pos" else "Velocity") +
                      f" per vehicle (fleet ENU) — {_title(a)}")
    if len(run.vehicle_ids) <= 16:
        axes[0].legend(fontsize=6, ncol=7, loc="best")
    return fig


def fig_formation_error(a: Analysis):
    fig = _figure(8, 3.6)
    ax = fig.add_subplot()
    f = a.series.get("formation") or {}
    if f:
        t, rms, mx = _dec(f["t_s"], f["rms_m"], f["max_m"])
        floor = 1e-3  # log axis: show errors down to 1 mm
        ax.plot(t, np.maximum(rms, floor), label="RMS over vehicles", color="tab:blue")
        ax.plot(t, np.maximum(mx, floor), label="max over vehicles", color="tab:orange")
        tol = a.summary["config"]["arrive_tol_m"]
        ax.axhline(tol, color="tab:green", ls="--", lw=1, label=f"arrival tolerance {tol:g} m")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no goal slots in the log", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance to assigned slot [m]")
    ax.set_title(f"Formation error — {_title(a)}")
    return fig


def fig_solver_time(a: Analysis):
    run = a.run
    fig = _figure(8, 3.8)
    ax = fig.add_subplot()
    data = [(i, d["solve_ms"][np.isfinite(d["solve_ms"])]) for i, d in run.dmpc.items()]
    data = [(i, x) for i, x in data if len(x)]
    if data:
        hi = max(float(x.max()) for _, x in data)
        pos = np.concatenate([x[x > 0] for _, x in data])
        lo = float(pos.min()) if len(pos) else 0.0
        if lo > 0 and hi / lo > 20:  # heavy tail: log-spaced bins on a log axis
            bins = np.geomspace(lo, hi * 1.0001, 40)
            ax.set_xscale("log")
        else:
            bins = np.linspace(0, hi * 1.0001 if hi > 0 else 1.0, 40)
        cols = _colours(len(run.vehicle_ids))
        idx = {i: k for k, i in enumerate(run.vehicle_ids)}
        for i, x in data:
            ax.hist(x, bins=bins, histtype="step", color=cols[idx.get(i, 0)], lw=1.0,
                    label=str(i))
        p50, p99 = a.summary["solve_ms_p50"], a.summary["solve_ms_p99"]
        if p50 is not None:
            ax.axvline(p50, color="k", ls=":", lw=1, label=f"p50 {p50:.2f} ms")
            ax.axvline(p99, color="k", ls="--", lw=1, label=f"p99 {p99:.2f} ms")
        ax.legend(fontsize=6, ncol=4)
    else:
        ax.text(0.5, 0.5, "no DMPC steps in the log", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("QP solve time [ms]")
    ax.set_ylabel("steps")
    ax.set_title(f"DMPC solve time per vehicle — {_title(a)}")
    return fig


_FIGS = {
    "trajectories_3d": fig_trajectories_3d,
    "separation": fig_separation,
    "displacement": lambda a: _per_vehicle_axes(a, "pos"),
    "velocity": lambda a: _per_vehicle_axes(a, "vel"),
    "formation_error": fig_formation_error,
    "solver_time": fig_solver_time,
}


def render_pngs(a: Analysis) -> dict[str, bytes]:
    """Every figure as PNG bytes."""
    import matplotlib

    out = {}
    with matplotlib.rc_context(_STYLE):
        for name in PLOT_NAMES:
            fig = _FIGS[name](a)
            buf = io.BytesIO()
            fig.savefig(buf, format="png", bbox_inches="tight")
            out[name] = buf.getvalue()
    return out


def write_plots(a: Analysis, directory: str | Path,
                pngs: dict[str, bytes] | None = None) -> dict[str, Path]:
    """Write every figure to ``directory/<name>.png``; returns the paths."""
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create plot directory {d}: {exc.strerror or exc}") from None
    pngs = pngs or render_pngs(a)
    paths = {}
    for name, data in pngs.items():
        p = d / f"{name}.png"
        try:
            p.write_bytes(data)
        except OSError as exc:
            raise InputError(f"cannot write {p}: {exc.strerror or exc}") from None
        paths[name] = p
    return paths


# --- HTML ----------------------------------------------------------------------------------

def _speed_line(speed: dict[str, Any] | None) -> str | None:
    """'5.36 (1.07×) / 3.29 (1.32×) / 2.12 (1.41×)' from the summary's speed figures."""
    if not speed or all(speed.get(a, {}).get("max_mps") is None for a in ("xy", "up", "down")):
        return None
    cells = []
    for a in ("xy", "up", "down"):
        f = speed.get(a) or {}
        cell = "–" if f.get("max_mps") is None else f"{f['max_mps']:.2f}"
        if f.get("ratio") is not None:
            cell += f" ({f['ratio']:.2f}×)"
        cells.append(cell)
    return " / ".join(cells)


#: rows of the summary table: (label, key in summary or a callable, unit)
SUMMARY_ROWS: list[tuple[str, Any, str]] = [
    ("vehicles", lambda s: s["log"]["n_vehicles"], ""),
    ("log duration", lambda s: s["log"]["duration_s"], "s"),
    ("log complete", lambda s: "yes" if s["log"]["complete"] else "TRUNCATED (recovered)", ""),
    ("r_min", lambda s: s["config"]["r_min_m"], "m"),
    ("min separation (Euclidean)", "min_separation_m", "m"),
    ("  pair / time", lambda s: f"{s['min_pair']} @ {s['min_time_s']} s"
     if s["min_pair"] else None, ""),
    ("min separation (ellipsoid)", "min_separation_ellipsoid_m", "m"),
    ("time below r_min", "time_below_r_min_s", "s"),
    ("truth min separation (Eucl. / ellipsoid)", lambda s: None if not s.get("truth") else
     f"{s['truth']['min_separation_m']} / {s['truth']['min_separation_ellipsoid_m']} ({s['truth']['source']})", "m"),
    ("near misses", "near_misses", ""),
    ("unobserved (not judged)", lambda s: ", ".join(
        f"vehicle {k}: {sum(b - a for a, b in v):.1f} s" for k, v in (s.get("unobserved") or {}).items()) or "none", ""),
    ("lowest in a leg (vehicle, leg) / planner's floor", lambda s: _lowest_line(s.get("legs") or []), "m"),
    ("max speed xy / up / down (× bound)", lambda s: _speed_line(s.get("speed")), "m/s"),
    ("max final error", "max_final_error_m", "m"),
    ("final formation error RMS", "formation_error_final_rms_m", "m"),
    ("arrival time (last vehicle)", "arrival_time_s", "s"),
    ("vehicles arrived", lambda s: f"{s['arrived']}/{s['log']['n_vehicles']}", ""),
    ("vehicles lost", lambda s: ", ".join(map(str, s["lost_vehicles"])) or "none", ""),
    ("DMPC steps", lambda s: s["solver"]["steps"], ""),
    ("solve time p50 / p99", lambda s: f"{_fmt(s['solve_ms_p50'])} / {_fmt(s['solve_ms_p99'])}"
     if s["solve_ms_p50"] is not None else None, "ms"),
    ("step time (build + solve) p50 / p99", lambda s: f"{_fmt(s['solver']['step_ms_p50'])} / "
     f"{_fmt(s['solver']['step_ms_p99'])}" if s["solver"]["step_ms_p50"] is not None else None,
     "ms"),
    ("fallback steps", "fallback_steps", ""),
    ("late steps", lambda s: f"{s['late_steps']} ({_fmt(100 * s['late_fraction'], 2)} %)"
     if s["late_fraction"] is not None else s["late_steps"], ""),
    ("datagrams received / dropped", lambda s: f"{s['received_datagrams']} / "
     f"{s['dropped_datagrams']}", ""),
    ("prediction age p50 / p95", lambda s: f"{_fmt(s['exchange']['age_ms_p50'])} / "
     f"{_fmt(s['exchange']['age_ms_p95'])}" if s["exchange"]["age_ms_p95"] is not None
     else None, "ms"),
    ("assignment (logged)", lambda s: _asg_line(s["assignment"].get("logged"))
     if s["assignment"].get("available") else None, ""),
    ("warnings / errors logged", lambda s: s["events"]["warnings_or_worse"], ""),
    ("targets met", lambda s: "yes" if s["ok"] else "NO: " + ", ".join(
        k for k, c in s["checks"].items() if c["ok"] is False), ""),
]


def _lowest_line(legs: list[dict[str, Any]]) -> str | None:
    """The lowest height any vehicle came to in any leg [m, fleet ENU z], which vehicle and leg,
    and the planner's floor; None without legs."""
    have = [lg for lg in legs if lg.get("min_z_enu_m") is not None]
    if not have:
        return None
    lg = min(have, key=lambda x: x["min_z_enu_m"])
    floor = lg.get("floor_z_enu_m")
    return f"{_fmt(lg['min_z_enu_m'], 2)} (vehicle {lg['min_z_vehicle']}, {lg['name']}) / {_fmt(floor, 2)}"


def _fmt(v: Any, nd: int = 3) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        if abs(v) >= 1e6:
            return f"{v:.3g}"
        return f"{v:.{nd}f}".rstrip("0").rstrip(".") if nd > 0 else f"{v:.0f}"
    return str(v)


def _asg_line(d: dict | None) -> str | None:
    if not d:
        return None
    parts = [str(d.get("method"))]
    if d.get("d_sum_m") is not None:
        parts.append(f"d_sum {d['d_sum_m']:.1f} m")
    if d.get("t_max_s") is not None:
        parts.append(f"t_max {d['t_max_s']:.1f} s")
    if d.get("crossings") is not None:
        parts.append(f"{d['crossings']} crossings")
    return ", ".join(parts)


def summary_rows(summaries: Sequence[dict[str, Any]]) -> list[tuple[str, list[str]]]:
    """Summary table rows (label with unit, one formatted cell per run)."""
    rows = []
    for label, key, unit in SUMMARY_ROWS:
        cells = []
        for s in summaries:
            try:
                v = key(s) if callable(key) else s.get(key)
            except (KeyError, TypeError):
                v = None
            cells.append(_fmt(v))
        rows.append((f"{label} [{unit}]" if unit else label, cells))
    return rows


_CSS = """body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse;margin:0.6em 0}td,th{border:1px solid #ccc;padding:3px 8px;
font-size:13px;text-align:right}th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
.runs{display:flex;gap:1em;flex-wrap:wrap}.run{flex:1;min-width:420px}img{max-width:100%}
.bad{color:#b00;font-weight:bold}h2{border-bottom:1px solid #ddd}pre{font-size:11px}"""


def _table(head: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(x)}</th>" for x in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _vehicle_table(s: dict[str, Any]) -> str:
    keys = [("id", "id"), ("final err [m]", "final_error_m"), ("arrival [s]", "arrival_time_s"),
            ("path [m]", "path_length_m"), ("straight [m]", "straight_line_m"),
            ("ratio", "path_ratio"), ("RMS track [m]", "rms_tracking_error_m"),
            ("v max [m/s]", "max_speed_mps"), ("a max [m/s²]", "max_accel_mps2")]
    solver = s["solver"]["per_vehicle"]
    ex = s["exchange"]["per_vehicle"]
    rows = []
    for v in s["vehicles"]:
        sv = solver.get(str(v["id"]), {})
        e = ex.get(str(v["id"]), {})
        cells = [_fmt(v.get(k)) for _, k in keys]
        if v.get("lost"):
            cells[0] += " (lost)"
        rows.append(cells +
                    [_fmt(sv.get("solve_ms_p50")), _fmt(sv.get("solve_ms_p99")),
                     _fmt(sv.get("fallback_steps")), _fmt(sv.get("late_steps")),
                     _fmt(e.get("dropped"))])
    head = [h for h, _ in keys] + ["solve p50 [ms]", "solve p99 [ms]", "fallbacks", "late",
                                   "dropped"]
    return _table(head, rows)


def write_html(analyses: Sequence[Analysis], path: str | Path,
               pngs: Sequence[dict[str, bytes]] | None = None) -> Path:
    """One self-contained HTML page (figures embedded as base64 PNG) for one or more runs,
    side by side."""
    path = Path(path)
    pngs = list(pngs) if pngs is not None else [render_pngs(a) for a in analyses]
    sums = [a.summary for a in analyses]
    names = [Path(s["log"]["path"]).name for s in sums]
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>formation-gcs report: "
             f"{html.escape(', '.join(names))}</title><style>{_CSS}</style></head><body>",
             "<h1>formation-gcs run report</h1>"]
    for s in sums:
        note = s["log"].get("recovery_note")
        if note:
            parts.append(f"<p class='bad'>{html.escape(note)}</p>")
    parts.append("<h2>Summary</h2>")
    parts.append(_table(["metric", *names], [[lbl, *cells] for lbl, cells in summary_rows(sums)]))
    parts.append("<div class='runs'>")
    for a, s, name, imgs in zip(analyses, sums, names, pngs):
        parts.append(f"<div class='run'><h2>{html.escape(name)}</h2>")
        parts.append("<h3>Vehicles</h3>" + _vehicle_table(s))
        asg = s["assignment"]
        if asg.get("available"):
            rows = [[f"logged ({asg['logged'].get('method')})", *_asg_cells(asg.get("logged"))]]
            if asg.get("logged_rescored"):
                rows.append(["logged, rescored", *_asg_cells(asg["logged_rescored"])])
            rows += [[m, *_asg_cells(b)] for m, b in asg.get("baselines", {}).items()]
            parts.append("<h3>Assignment vs baselines (same live start positions)</h3>" +
                         _table(["method", "d_sum [m]", "t_max [s]", "crossings", "cost"], rows))
        for name_png, data in imgs.items():
            b64 = base64.b64encode(data).decode()
            parts.append(f"<h3>{html.escape(name_png.replace('_', ' '))}</h3>"
                         f"<img alt='{name_png}' src='data:image/png;base64,{b64}'>")
        ev = s["events"]["messages"]
        if ev:
            parts.append("<h3>Events</h3>" + _table(
                ["t [s]", "level", "message"],
                [[_fmt(e["t_s"]), str(e["level"]), e["message"]] for e in ev]))
        parts.append("<details><summary>JSON summary</summary><pre>" +
                     html.escape(json.dumps(s, indent=1, default=str)) + "</pre></details></div>")
    parts.append("</div></body></html>")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(parts), encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


def _asg_cells(d: dict | None) -> list[str]:
    d = d or {}
    if "error" in d:
        return [d["error"], "", "", ""]
    return [_fmt(d.get("d_sum_m")), _fmt(d.get("t_max_s")), _fmt(d.get("crossings")),
            _fmt(d.get("cost"))]

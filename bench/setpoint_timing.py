"""Setpoints off the model's timing: the offline fleet's minimum separation as the lead varies.

The embedded copters fly in process (``gcs plan --vehicle-model arducopter``: no link, so the
setpoints go at the plan's own time); here each setpoint samples the plan ``L`` ms ahead, as a
link shorter than the autopilot model's delay would make it (the live fleet sends them the
model's delay ahead to make up for its link). The planner models the autopilot
(``--autopilot-model``, default prior). One row per collision-row scheme, one column per lead,
the minimum separation in the ellipsoid metric; the Euclidean one and the arrival with
``--json``. Both cores at once (``--jobs``).

    python bench/setpoint_timing.py                                 # swap4, 0-150 ms
    python bench/setpoint_timing.py --from grid --to O -n 25 --leads 0,50,100
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

DEFAULT_LEADS_MS = "0,25,30,40,45,50,55,60,70,80,100,150"


def fly(case: tuple[str | None, str | None, str | None, int | None, str, str, float]) -> dict:
    """One offline run: (scenario, from, to, n, autopilot model, rows, lead [ms]); its figures."""
    import dataclasses

    import sitl.builtin.model as copters
    from core.dmpc import DmpcConfig, with_collision_rows
    from core.offline import OfflineConfig
    from gcs.catalog import load_autopilot_model
    from gcs.plan.run import build_scenario, run_plan

    scenario, start, goal, n, model, rows, lead_ms = case
    base = copters.ArduCopterModel

    class Led(base):  # type: ignore[misc,valid-type]
        def __init__(self, **kw):  # noqa: ANN003
            kw["lead_s"] = lead_ms / 1000.0
            super().__init__(**kw)

    copters.ArduCopterModel = Led  # run_plan builds its copters from this module
    try:
        cfg = with_collision_rows(dataclasses.replace(DmpcConfig(), autopilot=load_autopilot_model(model)), rows)
        sc = build_scenario(scenario, start, goal, n, dmpc=cfg)
        s = run_plan(sc, cfg, OfflineConfig(), vehicle_model="arducopter").summary
    finally:
        copters.ArduCopterModel = base
    return {"rows": rows, "lead_ms": lead_ms, "min_separation_m": s["min_separation_m"],
            "min_scaled_separation_m": s["min_scaled_separation_m"], "arrival_time_s": s["arrival_time_s"],
            "all_arrived": s["all_arrived"], "max_tracking_error_m": s["max_tracking_error_m"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default=None, help="a paper scenario (default swap4 unless --from/--to)")
    ap.add_argument("--from", dest="start", default=None)
    ap.add_argument("--to", dest="goal", default=None)
    ap.add_argument("-n", type=int, default=None)
    ap.add_argument("--leads", default=DEFAULT_LEADS_MS, help=f"leads [ms], comma-separated (default {DEFAULT_LEADS_MS})")
    ap.add_argument("--rows", default="planes,paper", help="collision-row schemes, comma-separated")
    ap.add_argument("--autopilot-model", default="prior", help="prior (default) or a gcs sitl identify file")
    ap.add_argument("--jobs", type=int, default=2, help="runs at once (default 2: both cores)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    from core.dmpc import COLLISION_ROWS
    from core.errors import GcsError

    def fail(text: str) -> int:
        print(f"error: {text}", file=sys.stderr)
        return 2

    try:
        leads = [float(x) for x in a.leads.split(",")]
    except ValueError:
        return fail(f"--leads must be numbers of ms separated by commas, got {a.leads!r}")
    if any(not 0.0 <= x <= 1000.0 for x in leads):
        return fail(f"--leads must be within 0-1000 ms, got {a.leads!r}")
    rows = a.rows.split(",")
    if any(r not in COLLISION_ROWS for r in rows):
        return fail(f"--rows must be of {', '.join(COLLISION_ROWS)}, got {a.rows!r}")
    if a.jobs < 1:
        return fail(f"--jobs must be >= 1, got {a.jobs}")
    scenario = a.scenario or (None if a.start or a.goal else "swap4")
    cases = [(scenario, a.start, a.goal, a.n, a.autopilot_model, r, x) for r in rows for x in leads]
    try:
        with ProcessPoolExecutor(max_workers=a.jobs) as pool:
            out = list(pool.map(fly, cases))
    except GcsError as exc:
        return fail(str(exc))
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    name = scenario or f"{a.start} -> {a.goal}" + (f", {a.n}" if a.n else "")
    print(f"{name}: minimum separation, ellipsoid metric [m], setpoints led by L ms (Euclidean with --json)")
    print("| L [ms] | " + " | ".join(f"{x:g}" for x in leads) + " |")
    print("|---|" + "---|" * len(leads))
    for r in rows:
        cells = [f"{o['min_scaled_separation_m']:.2f}" + ("" if o["all_arrived"] else "*") for o in out if o["rows"] == r]
        print(f"| {r} | " + " | ".join(cells) + " |")
    print("(* not all arrived)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

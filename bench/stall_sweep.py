"""Minimum separation of the offline fleet over a set of agent-process stalls (`gcs plan --stall`).

One stall proves nothing: which pair comes closest, and how close, changes with every detail of
how the stall ends, so a change to the planner is judged over many. This flies each case of a
set (``--set``) offline with the embedded simulator's copters (``--vehicle-model arducopter``),
both cores at once, and prints per case the minimum separation in both metrics, the pair, when,
the arrival time and the lowest height any vehicle came to; then the worst case, how many came
inside r_min and how many came within 1 m of the ground (a vehicle that dodges into the ground
keeps its separation). It is deterministic:
no clock or machine load enters the runs (the solver's floating point aside).

    python bench/stall_sweep.py                    # the 15 stalls of 40 vehicles, grid -> O
    python bench/stall_sweep.py --set 100 -n 100   # 50 of 100 stopped: contiguous and interleaved
    python bench/stall_sweep.py --autopilot-model logs/.../autopilot-model.json --json
    python bench/stall_sweep.py --across grid:O,grid:S,circle:grid   # the set in each (45 cases)
    python bench/stall_sweep.py --set 40b --across grid:O,grid:S,circle:grid   # 45 more, other times
    python bench/stall_sweep.py --no-hot-start     # PIQP every step (no active-set hot start)
    python bench/stall_sweep.py --dmpc contingency_s=none --dmpc co_freeze_s=2.5   # a planner variant

Cases (``IDS@T+S``: the agents of vehicles IDS stop at T s for S s, as one agent process):
contiguous blocks (``lo``, ``mid``, ``hi``: a half of the fleet, a spatial block of the grid;
``q``: a quarter), and every other vehicle (``even``, ``odd``: stalled vehicles among healthy
ones).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import gcs  # noqa: E402,F401  (one BLAS thread in this process and its workers: gcs/__init__.py)


def _ids(spec: str, n: int) -> str:
    """The stalled ids of a case: ``even``/``odd`` (every other vehicle), ``lo``/``hi`` (the
    first/second half), ``mid`` (the middle half), ``q`` (the first quarter), else as given."""
    half, quarter = n // 2, max(n // 4, 1)
    named = {"even": ",".join(str(i) for i in range(0, n, 2)), "odd": ",".join(str(i) for i in range(1, n, 2)),
             "lo": f"0-{half - 1}", "hi": f"{half}-{n - 1}", "mid": f"{quarter}-{quarter + half - 1}",
             "q": f"0-{quarter - 1}"}
    return named.get(spec, spec)


#: A case whose lowest vehicle came below this height [m above the ground, z = 0] is counted as
#: near the ground (half the live planner's 2 m floor): separation alone does not see a vehicle
#: that dodged into the ground.
NEAR_GROUND_M = 1.0

SETS = {
    "40": [("even", t) for t in ("2+3", "3+3", "4+3", "3+2", "5+3")] + [("odd", "3+3"), ("odd", "2+2")]
    + [("lo", t) for t in ("2+3", "3+3", "4+3", "3+2", "5+3")] + [("mid", "3+3"), ("q", "3+3"), ("hi", "4+2")],
    "100": [("lo", "3+3"), ("even", "3+3"), ("mid", "3+3"), ("odd", "4+2")],
    "quick": [("even", "2+3"), ("lo", "3+3"), ("mid", "3+3")],
    # 15 more of the same kinds at other times: the cases are chaotic, so a change is ranked on both
    "40b": [("even", t) for t in ("2.5+3", "3.5+2.5", "4.5+3")] + [("odd", t) for t in ("2.5+3", "4+2", "5+2")]
    + [("lo", t) for t in ("2.5+3", "3.5+3", "4.5+2")] + [("mid", "2.5+3"), ("mid", "4+2"), ("q", "2.5+3"), ("q", "4+3")]
    + [("hi", "3+3"), ("hi", "5+2")],
}


def _value(text: str):  # noqa: ANN202 - a DmpcConfig field's value
    low = text.strip().lower()
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_dmpc(items: list[str]) -> dict:
    """``KEY=VALUE`` pairs (``--dmpc``) as DmpcConfig fields; ValueError in one line naming the
    first that is not one, or that DmpcConfig refuses."""
    import dataclasses

    from core.dmpc import DmpcConfig
    from core.errors import ConfigError

    names = {f.name for f in dataclasses.fields(DmpcConfig)}
    out = {}
    for item in items:
        key, eq, text = item.partition("=")
        if not eq or key.strip() not in names:
            raise ValueError(f"--dmpc wants FIELD=VALUE with a DmpcConfig field, got {item!r}")
        out[key.strip()] = _value(text)
    try:
        dataclasses.replace(DmpcConfig(), **out)
    except (ConfigError, TypeError) as exc:
        raise ValueError(f"--dmpc: {exc}") from None
    return out


def _one(args: tuple[str, str, int, str, str, str | None, bool, dict]) -> dict:
    ids, when, n, start, goal, model_path, hot_start, variant = args
    import dataclasses

    from core.dmpc import DmpcConfig
    from core.offline import OfflineConfig
    from gcs.cli.plan import parse_stall
    from gcs.plan.run import build_scenario, run_plan

    cfg = dataclasses.replace(DmpcConfig(hot_start=hot_start), **variant)
    if model_path is not None:
        from gcs.catalog import load_autopilot_model

        cfg = dataclasses.replace(cfg, autopilot=load_autopilot_model(model_path))
    sc = build_scenario(None, start, goal, n, k_tight=10.0, seed=0, dmpc=cfg)
    stall = parse_stall(f"{_ids(ids, n)}@{when}", n)
    t0 = time.perf_counter()
    out = run_plan(sc, cfg, OfflineConfig(stall=stall), vehicle_model="arducopter")
    s = out.summary
    label = ids if ids in ("even", "odd") else _ids(ids, n)
    return {"case": f"{label}@{when}", "scenario": f"{start}->{goal}", "min_separation_m": s["min_separation_m"],
            "min_scaled_separation_m": s["min_scaled_separation_m"], "min_pair": s.get("min_pair"),
            "min_pair_time_s": s.get("min_pair_time_s"), "arrival_time_s": s["arrival_time_s"],
            "all_arrived": s["all_arrived"], "r_min_m": s.get("r_min_m", cfg.r_min_m), "min_z_enu_m": s.get("min_z_enu_m"),
            "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", default="40", choices=sorted(SETS), help="which stalls (default: 40)")
    ap.add_argument("-n", type=int, default=None, help="vehicles (default: the set's name, 40 for quick)")
    ap.add_argument("--from", dest="start", default="grid")
    ap.add_argument("--to", dest="goal", default="O")
    ap.add_argument("--across", default=None, help="fly the set in each of these START:GOAL pairs, comma-separated "
                    "(instead of --from/--to): 15 cases a set are too few to rank small changes")
    ap.add_argument("--autopilot-model", default=None, help="plan with this model (gcs sitl identify)")
    ap.add_argument("--no-hot-start", action="store_true", help="PIQP every step (DmpcConfig.hot_start off)")
    ap.add_argument("--dmpc", action="append", default=[], metavar="FIELD=VALUE",
                    help="a planner variant: set this DmpcConfig field (none, true/false, numbers), repeatable")
    ap.add_argument("--jobs", type=int, default=2, help="cases flown at once (default 2: both cores)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    n = a.n if a.n is not None else (int(a.set) if a.set.isdigit() else 40)
    if n < 2 or a.jobs < 1:
        print(f"error: need -n >= 2 and --jobs >= 1, got {n}, {a.jobs}", file=sys.stderr)
        return 2
    pairs = [(a.start, a.goal)]
    if a.across is not None:
        pairs = [tuple(p.split(":")) for p in a.across.split(",")]
        if not pairs or any(len(p) != 2 or not all(p) for p in pairs):
            print(f"error: --across wants START:GOAL pairs separated by commas, got {a.across!r}", file=sys.stderr)
            return 2
    try:
        variant = parse_dmpc(a.dmpc)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cases = [(ids, when, n, start, goal, a.autopilot_model, not a.no_hot_start, variant)
             for start, goal in pairs for ids, when in SETS[a.set]]
    many = len(pairs) > 1
    t0 = time.perf_counter()
    try:
        with ProcessPoolExecutor(max_workers=a.jobs) as pool:
            rows = []
            for r in pool.map(_one, cases):
                rows.append(r)
                if not a.json:
                    where = f"{r['scenario'][:16]:<17}" if many else ""
                    print(f"{where}{r['case'][:28]:<28} {r['min_separation_m']:7.3f} {r['min_scaled_separation_m']:7.3f} "
                          f"pair {str(tuple(r['min_pair'] or ())):<9} at {r['min_pair_time_s'] or 0:6.2f} s  "
                          f"arrived {r['arrival_time_s'] if r['all_arrived'] else 'NOT ALL'}  lowest {r['min_z_enu_m']:5.2f} m",
                          flush=True)
    except Exception as exc:  # noqa: BLE001 - one line, never a traceback
        print(f"error: {exc}", file=sys.stderr)
        return int(getattr(exc, "exit_code", 1))
    r_min = rows[0]["r_min_m"] if rows else 1.5
    worst = min(rows, key=lambda r: r["min_scaled_separation_m"])
    per = {f"{st}->{go}": sum(1 for r in rows if r["scenario"] == f"{st}->{go}"
                              and min(r["min_scaled_separation_m"], r["min_separation_m"]) < r_min)
           for st, go in pairs}
    inside = sum(per.values())  # every row is of one of the pairs
    summary = {"n": n, "from": pairs[0][0], "to": pairs[0][1], "scenarios": [f"{st}->{go}" for st, go in pairs],
               "dmpc": variant,
               "inside_r_min_by_scenario": per, "set": a.set, "cases": rows,
               "worst_case": worst["case"], "worst_scaled_separation_m": worst["min_scaled_separation_m"],
               "inside_r_min": inside, "not_arrived": sum(1 for r in rows if not r["all_arrived"]),
               # the offline ground is z = 0, the live planner's floor 2 m above it
               "near_ground": sum(1 for r in rows if r["min_z_enu_m"] < NEAR_GROUND_M),
               "lowest_z_enu_m": min(r["min_z_enu_m"] for r in rows),
               "wall_s": round(time.perf_counter() - t0, 1)}
    if a.json:
        print(json.dumps(summary, indent=1))
    else:
        where = ", ".join(f"{k} {v}" for k, v in per.items()) if many else ""
        print(f"{len(rows)} stalls of {n} vehicles {' + '.join(summary['scenarios'])}: worst "
              f"{worst['min_scaled_separation_m']:.3f} m (ellipsoid, {(worst['scenario'] + ' ') if many else ''}"
              f"{worst['case'][:28]}); {inside} inside r_min {r_min:g} m{f' ({where})' if many else ''}; "
              f"{summary['not_arrived']} not all arrived; {summary['near_ground']} came within {NEAR_GROUND_M:g} m of "
              f"the ground (lowest {summary['lowest_z_enu_m']:.2f} m); {summary['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

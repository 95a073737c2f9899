"""A silent neighbour while this computer starves: minimum separation over many seeded runs.

The four-vehicle diagonal swap of tests/test_transform.py (16 m square, live agents in this
process on point masses, speed-up 3): vehicle 1's agent goes silent for 2 s at 2 s (no
predictions out, no setpoints: its vehicle flies its last one), as in
``test_a_silent_neighbour_that_comes_back_is_avoided_then_rejoins``. On top, this whole
process stalls (agents and vehicles alike: the point masses fly their last setpoints through
it) for a random 20 ms to ``--stall-ms`` of wall time every 20-80 ms, from 1.8 s for 2.5 s,
seeded per run. It depends on this machine's timing, so each run differs a little even for one
seed: judge a change over many runs, side by side in one invocation of each variant.

    python bench/silent_stall.py --runs 80                 # the stress (~5 s of wall time a run)
    python bench/silent_stall.py --runs 20 --stall-ms 0    # the test's own case, no stalls
    python bench/silent_stall.py --runs 40 --dmpc collision_share=0.5  # a planner variant (DmpcConfig fields)

Prints one line per run (to stderr) and a summary: runs inside r_min in either metric, the
worst separations, the runs closer than 2 m, the runs in which not everyone arrived.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from core.config import SAFETY  # noqa: E402
from gcs.live.inprocess import fly_with_a_silent_neighbour  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stall_sweep import parse_dmpc  # noqa: E402  (the same --dmpc FIELD=VALUE as the stall sweep)

def run_once(seed: int, stall_ms: float, dmpc: dict | None = None) -> dict:
    """One run (stalls seeded by ``seed``); its minima [m], the closest pair and when [s]."""
    def configure(cfg):
        return dataclasses.replace(cfg, dmpc=dataclasses.replace(cfg.dmpc, **dmpc)) if dmpc else cfg

    r = fly_with_a_silent_neighbour(2, stall_ms=stall_ms, stall_seed=seed, configure=configure)
    return {"seed": seed, "min_separation_m": round(r.min_separation_m, 3),
            "min_scaled_separation_m": round(r.min_scaled_separation_m, 3),
            "closest": None if r.closest is None else [r.closest[0], list(r.closest[1])],
            "all_arrived": r.all_arrived, "stalled_wall_s": round(r.injected_stall_wall_s, 2)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=40, help="runs, seeds 0..N-1 (default 40)")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--stall-ms", type=float, default=150.0, help="longest process stall [ms of wall time]; 0: none")
    ap.add_argument("--dmpc", action="append", default=[], metavar="FIELD=VALUE", help="a DmpcConfig field for "
                    "every agent (repeatable)")
    ap.add_argument("--json", action="store_true", help="print the runs and the summary as JSON on stdout")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.stall_ms < 0:
        print("error: --runs must be >= 1 and --stall-ms >= 0", file=sys.stderr)
        return 2
    try:
        dmpc = parse_dmpc(args.dmpc)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    runs = []
    t0 = time.monotonic()
    for k in range(args.runs):
        r = run_once(args.first_seed + k, args.stall_ms, dmpc=dmpc)
        runs.append(r)
        print(f"[{k + 1}/{args.runs}] seed {r['seed']}: {r['min_separation_m']:.3f} / "
              f"{r['min_scaled_separation_m']:.3f} m, closest {r['closest']}"
              f"{'' if r['all_arrived'] else ', not all arrived'}", file=sys.stderr, flush=True)
    r_min = SAFETY.r_min_m
    worst = min(runs, key=lambda r: r["min_scaled_separation_m"])
    summary = {"runs": len(runs), "stall_ms": args.stall_ms, "dmpc": dmpc,
               "inside_r_min": sum(r["min_scaled_separation_m"] < r_min or r["min_separation_m"] < r_min for r in runs),
               "closer_than_2m": sum(r["min_scaled_separation_m"] < 2.0 for r in runs),
               "worst_scaled_separation_m": worst["min_scaled_separation_m"], "worst_seed": worst["seed"],
               "worst_separation_m": min(r["min_separation_m"] for r in runs),
               "not_arrived": sum(not r["all_arrived"] for r in runs), "wall_s": round(time.monotonic() - t0, 1)}
    if args.json:
        print(json.dumps({"summary": summary, "runs": runs}))
    else:
        print(f"{summary['runs']} runs, stalls up to {args.stall_ms:.0f} ms: {summary['inside_r_min']} inside r_min "
              f"{r_min} m (worst {summary['worst_separation_m']:.3f} m Euclidean, "
              f"{summary['worst_scaled_separation_m']:.3f} m ellipsoid, seed {summary['worst_seed']}); "
              f"{summary['closer_than_2m']} closer than 2 m; {summary['not_arrived']} not all arrived; "
              f"{summary['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The offline planner's plans as digests: one line a case, so that a change meant to keep the plans
(a speed-up, a refactor) can be checked to keep them to the bit.

Each case flies one offline scenario (``core.offline.simulate``) and hashes, at every step, the
fleet's states and every vehicle's step: inputs, predicted positions and velocities, the
setpoints (with an autopilot model), status, collision rows' neighbours, steps and slacks, the
safety check, the jerk release, iteration counts and the solver's status. It also prints the
case's CPU time (this process, one core) and the step's p50 (build + solve) [ms].

    python bench/plan_digest.py                  # all nine cases (about 40 s)
    python bench/plan_digest.py m-to-a stall-ap  # some of them
    python bench/plan_digest.py --json > before.json   # then again after the change, and diff

The digests depend on numpy's and the BLAS's arithmetic: compare two versions on one machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import gcs  # noqa: E402,F401  (one BLAS thread in this process: gcs/__init__.py)


def _cases() -> dict[str, Callable[[], tuple[Any, Any, Any, Any]]]:
    """Name → a maker of (scenario, DmpcConfig, OfflineConfig, vehicle model or None)."""
    import dataclasses

    from core.autopilot import prior_model
    from core.dmpc import DmpcConfig
    from core.offline import OfflineConfig
    from core.scenarios import get_scenario, random_transition
    from core.tick import live_dmpc_config
    from gcs.catalog import library
    from gcs.cli.plan import parse_stall
    from gcs.plan.run import build_scenario
    from sitl.builtin.model import ArduCopterModel

    def paper(name: str, k_tight: float = 10.0):  # noqa: ANN202
        return get_scenario(name, library=library(), k_tight=k_tight)

    def copter(sc, cfg, stall=None):  # noqa: ANN001,ANN202 - planned as a live fleet, flown by the embedded copters
        return (sc, live_dmpc_config(cfg, [sc.goal_enu_m]), OfflineConfig(stall=stall), ArduCopterModel(lead_s=0.0))

    def grid20():  # noqa: ANN202
        return build_scenario(None, "grid", "O", 20, k_tight=10.0, seed=0, dmpc=DmpcConfig())

    ap = dataclasses.replace(DmpcConfig(), autopilot=prior_model())
    even = ",".join(str(i) for i in range(0, 20, 2))
    return {
        "swap4": lambda: (paper("swap4"), DmpcConfig(), OfflineConfig(), None),
        "m-to-a": lambda: (paper("m-to-a"), DmpcConfig(), OfflineConfig(), None),
        "n-to-a@2": lambda: (paper("n-to-a", 2.0), DmpcConfig(), OfflineConfig(), None),
        "random25": lambda: (random_transition(25, 3), DmpcConfig(), OfflineConfig(), None),
        "random25-first+closest": lambda: (random_transition(25, 4), DmpcConfig(conflict_steps="first+closest"),
                                           OfflineConfig(), None),
        "m-to-a-copter": lambda: copter(paper("m-to-a"), DmpcConfig()),
        "stall": lambda: copter(grid20(), DmpcConfig(), parse_stall("0-9@2+3", 20)),
        "m-to-a-ap": lambda: copter(paper("m-to-a"), ap),
        "stall-ap": lambda: copter(grid20(), ap, parse_stall(f"{even}@2+3", 20)),
    }


def digest(scenario: Any, cfg: Any, sim: Any, model: Any) -> dict:
    """Fly one case; its digest (16 hex digits), CPU [s] and step p50 [ms]."""
    import numpy as np

    from core.offline import simulate

    h = hashlib.sha256()
    total_ms: list[float] = []

    def on_step(t_s: float, pos: np.ndarray, vel: np.ndarray, steps: list) -> None:  # noqa: ARG001
        h.update(np.ascontiguousarray(pos).tobytes())
        h.update(np.ascontiguousarray(vel).tobytes())
        for r in steps:
            for arr in (r.accel_enu_mps2, r.pred_pos_enu_m, r.pred_vel_enu_mps, r.plan_pos_enu_m):
                if arr is not None:
                    h.update(np.ascontiguousarray(arr).tobytes())
            h.update(repr((r.status, r.active_constraints, r.constraint_steps, r.slack, r.conflict_step,
                           r.min_pred_sep_m, r.stale_neighbours, r.safety, r.jerk_released, r.iterations,
                           r.solver_status)).encode())
            total_ms.append(r.total_ms)

    t0 = time.process_time()
    simulate(scenario, cfg, sim, on_step=on_step, model=model)
    return {"digest": h.hexdigest()[:16], "cpu_s": round(time.process_time() - t0, 2),
            "step_ms_p50": round(float(np.median(total_ms)), 3) if total_ms else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cases", nargs="*", help="case names (default: all)")
    ap.add_argument("--json", action="store_true", help="one JSON object: case → digest, cpu_s, step_ms_p50")
    a = ap.parse_args(argv)
    makers = _cases()
    unknown = [c for c in a.cases if c not in makers]
    if unknown:
        print(f"error: unknown case {unknown[0]!r}; the cases are {', '.join(makers)}", file=sys.stderr)
        return 2
    out = {}
    for name in a.cases or list(makers):
        row = digest(*makers[name]())
        out[name] = row
        if not a.json:
            print(f"{name:24s} {row['digest']}  cpu {row['cpu_s']:6.2f} s  step p50 {row['step_ms_p50']} ms", flush=True)
    if a.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""An orchestrator with no fleet behind it, for tests of its bookkeeping (loss, pins, governor)."""

from __future__ import annotations

import types

import numpy as np


class NullLogger:
    """Takes every log call and keeps nothing."""

    def __getattr__(self, name):
        return lambda *a, **k: None


def bare_orchestrator(tmp_path, n: int, *, dmpc_cfg=None, capacity=None, backend_kind: str = "builtin"):
    """An :class:`gcs.live.orchestrator.Orchestrator` over ``n`` vehicles at the origin, with a
    logger that keeps nothing and no agents connected."""
    from gcs.live.orchestrator import Orchestrator, Plan, TransformConfig

    plan = Plan(start_enu_m=np.zeros((n, 3)), goal_enu_m=np.zeros((n, 3)), start_name="s", goal_name="g",
                dmpc_cfg=dmpc_cfg, backend=types.SimpleNamespace(kind=backend_kind), backend_note="",
                specs=[None] * n, frame=None, takeoff_enu_m=np.zeros((n, 3)), capacity=capacity)
    orch = Orchestrator(TransformConfig(agents_per_process=1, log_path=str(tmp_path / "run.mcap")), plan)
    orch.logger = NullLogger()
    return orch

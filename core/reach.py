"""Who needs whose prediction: the exchange's neighbour selection (pure; no I/O).

Every step each agent publishes its prediction. Sent to every other agent, that is N·(N−1)
datagrams per step, most of them to vehicles too far away to matter over the horizon. The
sender therefore sends its prediction every step only to the vehicles that could need it soon
(*near*), and to the others (*far*) at most every ``far_period_s`` with the *far* mark, which
tells the receiver that a quieter sender is not a silent one (:func:`quiet_allowance_s`).

The rule (:func:`near_mask`), at mission time ``t`` [s], for the sender at ``p_own`` (its
measured position, fleet ENU [m]) and a receiver last heard at ``p_j`` at ``t_j``:

    d_lb = ‖p_own − p_j‖_M − v_reach · ((t − t_j) + 2·W)
    near ⇔ d_lb < R + e_own + e_j

``‖·‖_M`` is the planner's scaled (ellipsoid) metric, ``v_reach`` a speed no vehicle exceeds
(scaled by the smallest axis scale: the metric never grows faster), ``R`` the planner's
:meth:`~core.dmpc.DmpcConfig.neighbour_range_m` (beyond it two vehicles cannot conflict within a
horizon), ``e`` the published tubes, and ``W = far_period_s + stale_after_s + latency_s``.

Why no vehicle that could come within reach is left out: ``p_j`` is at most ``v_reach·(t − t_j)``
from where the receiver is now, and over the next ``W`` seconds the two close by at most
``2·v_reach·W``. So while the rule says *far*, the true distance stays above ``R`` for the next
``W`` seconds. Within ``W`` the sender has re-evaluated (every step, or, when it froze, the
receiver has seen it fall silent: the far mark buys ``far_period_s``, the stale rule
``stale_after_s``), and the prediction sent when the pair became *near* has arrived (within
``latency_s``). The receiver's planner therefore has a fresh prediction of every vehicle within
``R`` of it, as if every prediction had been sent to everyone. A receiver never heard from, or
heard from longer ago than the rule can bound, is *near*.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.config import TIMING
from core.errors import ConfigError


@dataclass(frozen=True)
class ReachConfig:
    """Parameters of the neighbour selection. Speeds [m/s], times [s] (mission clock)."""

    #: no vehicle flies faster than this [m/s]: 1.6 × the planner's 5 m/s bound (the vehicles
    #: were measured at up to 6.8 m/s, 35 % over it, issue 10)
    reach_speed_mps: float = 8.0
    #: a far receiver gets the prediction at least this often [s]
    far_period_s: float = 1.0
    #: a datagram arrives within this [s] (loopback and a LAN: milliseconds; a starved receiver
    #: drains its socket once per step)
    latency_s: float = 0.3
    #: the receiver's stale rule: a neighbour not heard from for this long is stale [s]
    stale_after_s: float = TIMING.stale_after_s

    def __post_init__(self) -> None:
        for name in ("reach_speed_mps", "far_period_s", "latency_s", "stale_after_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"ReachConfig.{name} must be finite and >= 0, got {v}")
        if self.reach_speed_mps <= 0:
            raise ConfigError("ReachConfig.reach_speed_mps must be > 0 m/s")

    @property
    def window_s(self) -> float:
        """``W``: how long a *far* verdict must hold [s]."""
        return self.far_period_s + self.stale_after_s + self.latency_s


REACH = ReachConfig()


def near_mask(own_pos_enu_m: np.ndarray, own_tube_m: float, others_pos_enu_m: np.ndarray,
              others_age_s: np.ndarray, others_tube_m: np.ndarray, *, range_m: float,
              scale: np.ndarray, cfg: ReachConfig = REACH) -> np.ndarray:
    """(P,) bool: which of P receivers get this step's prediction now (module docstring).

    ``own_pos_enu_m`` (3,) [m]: the sender's measured position; ``others_pos_enu_m`` (P, 3) [m]:
    each receiver's position as last heard, ``others_age_s`` (P,) [s] ago (inf or NaN: never
    heard, near); tubes [m, scaled metric]; ``range_m`` [m, scaled]: the planner's neighbour
    range; ``scale`` (3,): the metric's axis scales (``M``).
    """
    others = np.asarray(others_pos_enu_m, float).reshape(-1, 3)
    age = np.asarray(others_age_s, float).reshape(-1)
    tubes = np.asarray(others_tube_m, float).reshape(-1)
    sc = np.asarray(scale, float).reshape(3)
    rel = (others - np.asarray(own_pos_enu_m, float).reshape(1, 3)) / sc
    d = np.sqrt(np.sum(rel * rel, axis=1))
    v = cfg.reach_speed_mps / float(sc.min())
    with np.errstate(invalid="ignore"):
        lb = d - v * (np.where(np.isfinite(age), np.maximum(age, 0.0), np.inf) + 2.0 * cfg.window_s)
        near = ~(lb >= range_m + own_tube_m + tubes)  # NaN/inf compare False: near
    return near


def quiet_allowance_s(far: bool, cfg: ReachConfig = REACH) -> float:
    """Extra time [s] a receiver waits before calling a neighbour stale whose newest prediction
    came marked *far*: it may not hear again for ``far_period_s``."""
    return cfg.far_period_s if far else 0.0


def dilation_allowance_s(h_sender_s: float, stale_after_s: float, h_nominal_s: float = TIMING.h_s) -> float:
    """Extra time [s] a receiver waits before calling stale a neighbour that steps with a step
    ``h_sender_s`` [s] longer than the nominal ``h_nominal_s`` (its fleet is slowed and its
    step dilated, :func:`core.tick.dilated_config`): ``stale_after_s`` grows in proportion."""
    return stale_after_s * max(0.0, h_sender_s / h_nominal_s - 1.0)

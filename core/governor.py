"""The fleet's speed governor: slow the whole fleet while its computers fall behind (pure).

A DMPC step that comes late leaves its vehicle on a plan made from older news, and the error
that costs grows with speed: a plan Δ seconds old is about v·Δ from where a fresh one would
put the vehicle, and the autopilot's tracking error grows with speed and acceleration. When
the machine is over capacity (``--force``), lateness is not a blip but the state of the run.
The governor then lowers every agent's speed bounds by one fleet-wide scale, so that what
lateness costs shrinks with the speed; it raises the scale again once the steps are on time.

The rule (:meth:`SpeedGovernor.update`), over the DMPC steps reported in the last
``window_s`` [s, wall]: more than ``late_high`` of them late (or missed) → the scale × ``slow``
(never below ``scale_min``); at most ``late_low`` late and ``calm_s`` since the last change →
the scale ÷ ``recover``, never above 1 nor above the *ceiling*. One decision per ``decide_s``.

The ceiling keeps the fleet from climbing back into the load it just slowed out of. A slow-down
sets it to the new scale; the scale preflight started the fleet at (over capacity, ``--force``)
is one too. It rises ÷ ``recover`` (to 1 at most) after ``ceiling_relax_s`` of judged calm
windows (≥ ``min_steps`` steps, at most ``late_low`` late). Without it the fleet cycled: 40
vehicles beside two CPU hogs, started at 27 %, sped up to 34 % and 42 % on the transform's first
calm windows (18 steps), ran 14–27 % late within 4 s and came to 1.56 m (ellipsoid) as it
slowed again; over the run it went up and down ten times. The same scale for every
vehicle keeps their plans consistent: each agent's next plan, made under the new bound, is
checked against its neighbours' latest predictions as any plan is (the velocity rows of the QP
let a vehicle above the new bound brake at its acceleration limit, so the bound never makes a
plan infeasible).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from core.errors import ConfigError


@dataclass(frozen=True)
class GovernorConfig:
    """Thresholds of the speed governor (fractions of DMPC steps; times [s, wall])."""

    window_s: float = 3.0  #: judge the steps reported over this long
    late_high: float = 0.10  #: more late than this: slow down ...
    #: ... by this factor: no faster than the vehicles can follow. The bound v_max·s falls by
    #: v_max·(1 − slow)·s a second while a vehicle brakes at a_max·s² (slow motion); at 0.6 a
    #: 4-vehicle swap with a third of its steps blocked came to 1.21 and 1.38 m in 2 of 11 runs,
    #: vehicles still at 3–4 m/s with the fleet at 36 %; at 0.85, 8 of 8 kept ≥ 1.93 m
    slow: float = 0.85
    late_low: float = 0.02  #: at most this late ...
    calm_s: float = 3.0  #: ... for this long since the last change: speed up ...
    recover: float = 0.8  #: ... dividing by this
    scale_min: float = 0.2  #: never slower than this share of the speed bounds
    decide_s: float = 1.0  #: one decision per this long
    min_steps: int = 5  #: no decision on fewer steps than this in the window
    ceiling_relax_s: float = 10.0  #: the ceiling rises after this much judged calm [s]

    def __post_init__(self) -> None:
        for name in ("window_s", "late_high", "slow", "late_low", "calm_s", "recover", "scale_min", "decide_s",
                     "ceiling_relax_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"GovernorConfig.{name} must be finite and > 0, got {v}")
        if not (self.slow < 1 and self.recover < 1 and self.scale_min <= 1 and self.late_low < self.late_high):
            raise ConfigError("GovernorConfig: need slow < 1, recover < 1, scale_min <= 1, late_low < late_high")


GOVERNOR = GovernorConfig()


@dataclass(frozen=True)
class GovernorDecision:
    """A change of the fleet's speed scale at wall time ``t_s`` [s], and why."""

    t_s: float
    scale: float
    late_fraction: float
    steps: int

    def reason(self) -> str:
        return f"{self.late_fraction:.0%} of {self.steps} DMPC steps late over the last window"


@dataclass
class SpeedGovernor:
    """The fleet's speed scale in (0, 1], from the DMPC steps' lateness (module docstring)."""

    cfg: GovernorConfig = GOVERNOR
    scale: float = 1.0
    _steps: deque = field(default_factory=deque)  # (t_s, steps, late)
    _last_decision_s: float = -math.inf
    _last_change_s: float = -math.inf
    #: wall time spent below full speed [s]
    slowed_s: float = 0.0
    _last_t_s: float | None = None
    min_scale: float = 1.0
    #: the scale never rises above this (module docstring): the last slow-down's scale, or the
    #: start scale, raised ÷ recover per ``ceiling_relax_s`` of judged calm
    ceiling: float = 1.0
    _calm_judged_s: float = 0.0

    def start_at(self, scale: float, t_s: float) -> None:
        """Start slowed at ``scale`` in (0, 1] at wall time ``t_s`` [s] (a fleet over capacity,
        :func:`gcs.live.capacity.start_scale`); it speeds up only after ``calm_s`` of steps on time."""
        if not (0.0 < scale <= 1.0):
            raise ConfigError(f"governor: start scale must be in (0, 1], got {scale}")
        self.scale = float(scale)
        self.ceiling = self.scale  # preflight's word: no faster until the run has shown it can
        self._calm_judged_s = 0.0
        self.min_scale = min(self.min_scale, self.scale)
        self._last_change_s = float(t_s)
        self._last_t_s = float(t_s)

    def record(self, t_s: float, steps: int, late: int) -> None:
        """``steps`` DMPC steps reported at wall time ``t_s`` [s], ``late`` of them late or missed."""
        self._steps.append((float(t_s), int(steps), int(late)))

    def update(self, t_s: float) -> GovernorDecision | None:
        """Decide at wall time ``t_s`` [s]; the decision when the scale changed, else None."""
        if self._last_t_s is not None and self.scale < 1.0:
            self.slowed_s += max(t_s - self._last_t_s, 0.0)
        self._last_t_s = t_s
        while self._steps and self._steps[0][0] < t_s - self.cfg.window_s:
            self._steps.popleft()
        if t_s - self._last_decision_s < self.cfg.decide_s:
            return None
        since_s = min(t_s - self._last_decision_s, 2.0 * self.cfg.decide_s)
        self._last_decision_s = t_s
        steps = sum(s for _, s, _ in self._steps)
        late = sum(x for _, _, x in self._steps)
        if steps < self.cfg.min_steps:
            return None
        frac = late / steps
        if frac <= self.cfg.late_low:
            self._calm_judged_s += since_s
            if self._calm_judged_s >= self.cfg.ceiling_relax_s and self.ceiling < 1.0:
                self.ceiling = min(1.0, self.ceiling / self.cfg.recover)
                self._calm_judged_s = 0.0
        elif frac > self.cfg.late_high:
            self._calm_judged_s = 0.0
        new = self.scale
        if frac > self.cfg.late_high:
            new = max(self.cfg.scale_min, self.scale * self.cfg.slow)
            self.ceiling = new
        elif frac <= self.cfg.late_low and t_s - self._last_change_s >= self.cfg.calm_s:
            new = max(self.scale, min(1.0, self.ceiling, self.scale / self.cfg.recover))
        if new == self.scale:
            return None
        self.scale = new
        self.min_scale = min(self.min_scale, new)
        self._last_change_s = t_s
        return GovernorDecision(t_s, new, frac, steps)

"""The fleet's speed governor (core.governor) and the speed scale in the control tick."""

from __future__ import annotations

import pytest

from core.errors import ConfigError
from core.governor import GovernorConfig, SpeedGovernor
from core.tick import ControlTick


def _feed(g: SpeedGovernor, t0: float, t1: float, late_fraction: float, rate_hz: float = 50.0) -> list:
    """Steps at ``rate_hz`` over [t0, t1), ``late_fraction`` of them late; the decisions."""
    out, k, t = [], 0, t0
    while t < t1:
        late = int((k * late_fraction) % 1.0 + late_fraction >= 1.0)  # evenly spread
        g.record(t, 1, late)
        d = g.update(t)
        if d is not None:
            out.append(d)
        k += 1
        t = t0 + k / rate_hz
    return out


def test_sustained_lateness_slows_the_fleet_down_to_the_floor_and_calm_brings_it_back():
    g = SpeedGovernor()
    slow = _feed(g, 0.0, 10.0, 0.5)
    assert [round(d.scale, 3) for d in slow] == [0.6, 0.36, 0.216, 0.2]  # ×0.6 a second, floor 0.2
    assert all(d.late_fraction > 0.4 for d in slow) and g.min_scale == pytest.approx(0.2)
    assert g.slowed_s == pytest.approx(10.0 - slow[0].t_s, abs=0.05)
    back = _feed(g, 10.0, 40.0, 0.0)
    assert back[0].t_s >= 10.0 + 3.0  # the late steps leave the window, then calm_s
    assert back[-1].scale == 1.0 and all(b.scale > a.scale for a, b in zip(back, back[1:]))
    gaps = [b.t_s - a.t_s for a, b in zip(back, back[1:])]
    assert min(gaps) >= g.cfg.calm_s - 1e-9


def test_on_time_steps_and_blips_leave_the_speed_alone():
    g = SpeedGovernor()
    assert _feed(g, 0.0, 20.0, 0.0) == [] and g.scale == 1.0
    assert _feed(g, 20.0, 40.0, 0.05) == []  # 5 %: between late_low and late_high
    g2 = SpeedGovernor()
    g2.record(0.0, 3, 3)  # too few steps to judge
    assert g2.update(0.0) is None and g2.scale == 1.0


def test_governor_config_rejects_nonsense():
    with pytest.raises(ConfigError):
        GovernorConfig(slow=1.5)
    with pytest.raises(ConfigError):
        GovernorConfig(late_low=0.2, late_high=0.1)


def test_the_speed_scale_bounds_every_speed_of_the_plans():
    tick = ControlTick(0)
    base = tick.config.dmpc
    tick.set_speed_bound(None, 0.5)
    cfg = tick.planner.config
    assert (cfg.vel_max_xy_mps, cfg.vel_max_up_mps, cfg.vel_max_down_mps) == pytest.approx(
        (0.5 * base.vel_max_xy_mps, 0.5 * base.vel_max_up_mps, 0.5 * base.vel_max_down_mps))
    tick.set_speed_bound(2.0, 0.5)  # a leg's bound, scaled too
    assert tick.planner.config.vel_max_xy_mps == pytest.approx(1.0)
    tick.set_speed_bound(None)
    assert tick.planner.config.vel_max_xy_mps == base.vel_max_xy_mps
    with pytest.raises(ConfigError):
        tick.set_speed_bound(None, 0.0)

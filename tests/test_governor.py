"""The fleet's speed governor (core.governor) and the speed scale in the control tick."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import ConfigError
from core.governor import GovernorConfig, SpeedGovernor
from core.tick import ControlTick, dilated_step_s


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
    slow = _feed(g, 0.0, 15.0, 0.5)
    want = [round(max(0.85 ** (k + 1), 0.2), 3) for k in range(10)]  # ×0.85 a second, floor 0.2
    assert [round(d.scale, 3) for d in slow] == want
    assert all(d.late_fraction > 0.4 for d in slow) and g.min_scale == pytest.approx(0.2)
    assert g.slowed_s == pytest.approx(15.0 - slow[0].t_s, abs=0.05)
    back = _feed(g, 15.0, 120.0, 0.0)
    # the late steps leave the window, then the ceiling (the last slow-down's 20 %) rises
    # ÷ 0.8 per 10 s of calm windows, and the scale with it: not back into the load at once
    assert back[0].t_s >= 15.0 + g.cfg.ceiling_relax_s
    assert back[0].scale == pytest.approx(0.2 / g.cfg.recover)
    assert back[-1].scale == 1.0 and all(b.scale > a.scale for a, b in zip(back, back[1:]))
    gaps = [b.t_s - a.t_s for a, b in zip(back, back[1:])]
    assert min(gaps) >= g.cfg.ceiling_relax_s - g.cfg.decide_s - 1e-9


def test_after_slowing_the_fleet_does_not_climb_straight_back_into_the_load():
    """The cycle measured at 40 vehicles beside two CPU hogs: late at 42 %, slowed to 20 %, calm
    there, back to 42 % within 10 s, late again. The ceiling holds it at the scale it slowed to."""
    g = SpeedGovernor()
    g.start_at(0.42, 0.0)
    slowed = _feed(g, 0.0, 4.0, 0.3)  # late at 42 %
    slowed += _feed(g, 4.0, 4.0 + g.cfg.window_s, 0.0)  # on time again: the late steps leave the window
    low = g.scale
    assert slowed and low < 0.42 and g.ceiling == pytest.approx(low)
    t1 = slowed[-1].t_s + g.cfg.ceiling_relax_s - 1.0
    calm = _feed(g, 4.0 + g.cfg.window_s, t1, 0.0)
    assert calm == [] and g.scale == low  # calm, but not yet for long enough
    later = _feed(g, t1, 60.0, 0.0)
    assert later and later[0].scale == pytest.approx(low / g.cfg.recover)
    assert later[0].t_s >= slowed[-1].t_s + g.cfg.ceiling_relax_s - g.cfg.decide_s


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


def test_a_slowed_tick_steps_less_often_and_travels_as_far_per_step():
    tick = ControlTick(0)
    base = tick.config.dmpc
    tick.set_speed_bound(None, 0.5)
    cfg = tick.planner.config
    assert tick.h_s == pytest.approx(2 * base.h_s) and cfg.stale_after_s == pytest.approx(2 * base.stale_after_s)
    assert cfg.vel_max_xy_mps * cfg.h_s == pytest.approx(base.vel_max_xy_mps * base.h_s)
    assert cfg.accel_max_mps2 == pytest.approx(0.25 * base.accel_max_mps2)  # slow motion: a × scale²
    # a plan made at the dilated step: knots h apart, no step longer than at full speed
    out = tick.step(0.0, [0.0, 0.0, 10.0], [0.0, 0.0, 0.0], [50.0, 0.0, 10.0])
    assert out.h_s == pytest.approx(2 * base.h_s)
    hops = np.linalg.norm(np.diff(out.plan.knots_pos_enu_m[:, :2], axis=0), axis=1)
    assert hops.max() <= base.vel_max_xy_mps * base.h_s + 1e-6 and hops.max() > 0.3 * base.vel_max_xy_mps * base.h_s
    # back to full speed: the nominal step, and a plan from the dilated one resampled, not shifted
    tick.set_speed_bound(None, 1.0)
    assert tick.h_s == base.h_s
    out2 = tick.step(out.h_s, out.plan.knots_pos_enu_m[1], out.plan.knots_vel_enu_mps[1], [50.0, 0.0, 10.0])
    assert out2.h_s == base.h_s and out2.step.solved
    # slowed to 20 % while still at full speed: the step stays short until it has braked (the
    # chord between knots stays what the margin covers), the bound and the braking are slowed
    tick.set_speed_bound(None, 0.2)
    fast = tick.step(2 * out.h_s, out2.plan.knots_pos_enu_m[1], [base.vel_max_xy_mps, 0.0, 0.0], [50.0, 0.0, 10.0])
    assert fast.h_s == base.h_s
    assert fast.step.status == "solved"  # braking into the new bound is always feasible
    assert tick.planner.config.accel_max_mps2 == pytest.approx(0.04 * base.accel_max_mps2)
    assert dilated_step_s(base, 0.2, 0.5 * base.vel_max_xy_mps) == pytest.approx(2 * base.h_s)
    assert dilated_step_s(base, 0.2, 0.0) == pytest.approx(5 * base.h_s)
    tick.set_speed_bound(None, 0.5, dilate=False)  # speed only
    assert tick.h_s == base.h_s and tick.planner.config.vel_max_xy_mps == pytest.approx(0.5 * base.vel_max_xy_mps)
    assert tick.planner.config.accel_max_mps2 == base.accel_max_mps2


def test_the_governor_can_start_slowed_and_waits_calm_before_speeding_up():
    g = SpeedGovernor()
    g.start_at(0.3, 0.0)
    assert g.scale == 0.3 and g.min_scale == 0.3 and g.ceiling == 0.3
    ups = _feed(g, 0.0, g.cfg.ceiling_relax_s - 0.5, 0.0)
    assert ups == []  # preflight's scale is a ceiling until the run has been calm that long
    ups = _feed(g, g.cfg.ceiling_relax_s - 0.5, g.cfg.ceiling_relax_s + 1.5, 0.0)
    assert ups and ups[0].scale == pytest.approx(0.3 / g.cfg.recover)
    with pytest.raises(ConfigError):
        g.start_at(0.0, 0.0)


@pytest.mark.parametrize("vel", [[5.0, 0.0, 0.0], [3.5, 3.5, 0.0], [4.0, -2.0, 1.0], [-1.0, 4.8, -1.0]])
@pytest.mark.parametrize("scale,dilate", [(0.5, False), (0.2, True)])
def test_a_vehicle_above_a_lowered_bound_gets_a_plan_that_brakes_into_it(vel, scale, dilate):
    """Velocity rows relaxed face by face to what braking along −v leaves: never infeasible
    (before, any heading off an axis made the QP infeasible and the fallback kept accelerating)."""
    tick = ControlTick(0)
    tick.set_speed_bound(None, scale, dilate)
    out = tick.step(0.0, [0.0, 0.0, 10.0], vel, [50.0, 0.0, 10.0])
    assert out.step.status == "solved", out.step.solver_status
    speeds = np.linalg.norm(out.plan.knots_vel_enu_mps[:, :2], axis=1)
    bound = scale * tick.config.dmpc.vel_max_xy_mps
    assert speeds[1] < speeds[0] and np.all(speeds <= max(speeds[0], bound) + 1e-6)  # it brakes
    if not dilate:  # at the full acceleration it is within the bound by the horizon's end
        assert speeds[-1] <= bound + 1e-3


@pytest.mark.parametrize("lost", [True, False])
def test_a_lost_vehicles_backlog_does_not_slow_the_fleet(lost, tmp_path):
    """A vehicle frozen past --lost-after comes back reporting every step it missed (49 for a
    10 s freeze): that is its stall, not this machine's load, so the governor leaves it out. The
    same backlog from a vehicle still in the fleet does slow it."""
    import time

    from orchfactory import bare_orchestrator

    orch = bare_orchestrator(tmp_path, 2)
    orch.vehicles[1].lost = lost
    for k in range(20):
        orch.on_message({"type": "step", "vehicle": 1, "t_s": 1.0 + 0.2 * k, "missed_steps": 49 if k == 0 else 0})
        orch.on_message({"type": "step", "vehicle": 0, "t_s": 1.0 + 0.2 * k, "missed_steps": 0})
    decision = orch.governor.update(time.monotonic())
    if lost:
        assert decision is None and orch.governor.scale == 1.0
    else:
        assert decision is not None and orch.governor.scale < 1.0


@pytest.mark.parametrize("fits", [False, True])
def test_an_over_capacity_fleet_starts_each_leg_at_the_floor(fits, tmp_path):
    """New goals are the heaviest steps: a fleet flying over capacity (--force) starts each leg
    at the governor's floor and tells its agents; a fleet that fits keeps its speed."""
    import types

    from orchfactory import bare_orchestrator

    orch = bare_orchestrator(tmp_path, 2, capacity=types.SimpleNamespace(fits=fits))
    sent = []

    class Conn:
        def send(self, msg):
            sent.append(msg)

    orch.conns = {0: Conn(), 1: Conn()}
    orch.governor.start_at(0.45, 0.0)
    orch._slow_start_leg(0)
    if fits:
        assert orch.governor.scale == 0.45 and sent == []
    else:
        floor = orch.governor.cfg.scale_min
        assert orch.governor.scale == floor and orch.governor.ceiling == floor
        assert sent == [{"type": "speed", "scale": floor}] * 2
        assert orch.speed_changes[-1]["scale"] == floor
        assert any("leg 1 starts slowed to 20%" in t for _, _, t in orch.events)

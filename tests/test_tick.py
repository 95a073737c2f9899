"""The control tick (core.tick): one object offline and live, its rules on hand cases, and the
one configuration (core.config) it and the rest read."""

from __future__ import annotations

import asyncio
import dataclasses
import time

import numpy as np
import pytest

import core.tick as tick_mod
from core.config import ARRIVAL, DEGRADE, LIVE, SAFETY, TIMING, RunConfig, SafetyConfig
from core.dmpc import DmpcConfig
from core.errors import ConfigError
from core.offline import OfflineConfig, simulate
from core.scenarios import Scenario
from core.tick import STATIC_ID_BASE, ControlTick, HeardPrediction, Plan, TickConfig, neighbour_views
from gcs.live.agent import Agent
from gcs.live.agent_config import AgentConfig
from gcs.live.clock import MissionClock
from gcs.live.exchange import MemoryNetwork, PredictionExchange
from gcs.live.vehicle_link import FakeAgentLink


def _hover(vid: int, p, t0: float, recv: float, k: int = TIMING.horizon_k + 1) -> HeardPrediction:
    pos = np.tile(np.asarray(p, float), (k, 1))
    return HeardPrediction(vid, t0, TIMING.h_s, pos, np.zeros_like(pos), recv)


def _lone_agent(send) -> Agent:
    """One agent on a fake point-mass link at speedup 10, alone on an in-memory network."""
    clock = MissionClock(time.time(), 10.0)
    cfg = AgentConfig(0, (0,), "fake://0,0", (0.0, 0.0, 0.0), "00" * 32, clock.epoch_wall_s, 10.0)
    return Agent(cfg, FakeAgentLink(np.zeros(3), clock),
                 PredictionExchange(0, b"k" * 32, MemoryNetwork().endpoint(0), clock), send, clock)


async def _take_off_then_fly(agent: Agent, until, polls: int = 3000) -> None:
    """Take off to 5 m, send a goal 3 m east, poll until ``until()`` (or ``polls`` × 10 ms), stop."""
    q: asyncio.Queue = asyncio.Queue()
    task = asyncio.create_task(agent.run(q))
    q.put_nowait({"type": "takeoff", "slot_enu_m": [0.0, 0.0, 5.0]})
    while agent.phase != "forming":
        await asyncio.sleep(0.01)
    q.put_nowait({"type": "goal", "goal_enu_m": [3.0, 0.0, 5.0]})
    for _ in range(polls):
        if until():
            break
        await asyncio.sleep(0.01)
    q.put_nowait({"type": "stop"})
    await task


def test_tick_publishes_the_measured_state_first_then_its_plan():
    tick = ControlTick(0)
    out = tick.step(0.0, [0.0, 0.0, 10.0], [0.0, 0.0, 0.0], [10.0, 0.0, 10.0])
    k = tick.config.dmpc.horizon_k
    assert out.published_pos_enu_m.shape == (k + 1, 3)
    np.testing.assert_allclose(out.published_pos_enu_m[0], [0.0, 0.0, 10.0])
    np.testing.assert_allclose(out.published_pos_enu_m[1:], out.step.pred_pos_enu_m)
    assert out.x0_source == "measured" and out.published_pos_enu_m[-1, 0] > 0.5  # it moves east
    assert not out.arrived


def test_tick_plans_from_its_plan_while_tracked_and_resets_when_off_it():
    tick = ControlTick(0)
    goal = [20.0, 0.0, 10.0]
    out = tick.step(0.0, [0.0, 0.0, 10.0], [0.0, 0.0, 0.0], goal)
    h = out.h_s
    p_ref, v_ref = out.plan.sample(h)
    on_plan = tick.step(h, p_ref + [0.2, 0.0, 0.0], v_ref, goal)  # 0.2 m off: still tracking
    assert on_plan.x0_source == "plan" and on_plan.resets == 0
    assert on_plan.tracking_error_m == pytest.approx(0.2)
    p_ref, v_ref = on_plan.plan.sample(2 * h)
    off = tick.step(2 * h, p_ref + [0.0, 3.0, 0.0], v_ref, goal)  # pushed 3 m aside: reset
    assert off.x0_source == "measured" and off.resets == 1
    np.testing.assert_allclose(off.plan.knots_pos_enu_m[0], p_ref + [0.0, 3.0, 0.0])


def test_tick_arrival_is_the_shared_rule():
    tick = ControlTick(0, TickConfig(arrival=dataclasses.replace(ARRIVAL, tol_m=0.5, speed_mps=0.2)))
    assert tick.step(0.0, [0.4, 0.0, 10.0], [0.1, 0.0, 0.0], [0.0, 0.0, 10.0]).arrived
    assert not tick.step(0.2, [0.4, 0.0, 10.0], [0.3, 0.0, 0.0], [0.0, 0.0, 10.0]).arrived  # too fast
    assert not tick.step(0.4, [0.6, 0.0, 10.0], [0.0, 0.0, 0.0], [0.0, 0.0, 10.0]).arrived  # too far


def test_stale_rule_fresh_neighbour_unchanged():
    (v,) = neighbour_views([_hover(3, [5, 0, 10], t0=1.0, recv=1.0)], 1.25, horizon_k=4, h_s=0.2, stale_after_s=1.0)
    assert v.vehicle_id == 3 and not v.stale and v.t0_s == 1.0 and v.age_s == pytest.approx(0.25)
    assert v.pred.contingency  # heard on time: also kept off where it would run on if it froze now


def test_stale_rule_silent_neighbour_is_its_last_plan_held_plus_its_last_position():
    pos = np.array([[0.0, 0, 10], [1.0, 0, 10], [2.0, 0, 10]])  # moving east at 5 m/s, h = 0.2
    heard = HeardPrediction(2, 0.0, 0.2, pos, np.tile([5.0, 0, 0], (3, 1)), 0.0)
    along, ghost, stopped, frozen = neighbour_views([heard], 2.0, horizon_k=3, h_s=0.2, stale_after_s=1.0)
    assert along.stale and along.t0_s == 2.0
    np.testing.assert_allclose(along.pos_enu_m, np.tile([2.0, 0, 10], (4, 1)))  # last sample held
    np.testing.assert_allclose(along.vel_enu_mps, 0.0)  # never extrapolated further
    assert ghost.vehicle_id == STATIC_ID_BASE + 2 and ghost.stale
    # ... and where its last setpoint takes it, from its measured sample 0 on (silent_prediction)
    assert np.all(np.diff(ghost.pos_enu_m[:, 0]) > 0) and ghost.pos_enu_m[0, 0] > 0.0
    # ... and where it was measured, still (it may have stopped dead: frozen, or killed)
    assert stopped.vehicle_id == 2 * STATIC_ID_BASE + 2 and stopped.stale
    np.testing.assert_allclose(stopped.pos_enu_m, np.tile(pos[0], (4, 1)))
    np.testing.assert_allclose(stopped.vel_enu_mps, 0.0)
    assert stopped.pred.tube_m == pytest.approx(heard.tube_m + DEGRADE.silent_reach_min_m)
    # ... and running on at its velocity (its whole computer froze: no setpoint re-sent)
    assert frozen.vehicle_id == 3 * STATIC_ID_BASE + 2 and frozen.stale
    # the moving ones are constrained at every step they conflict at (they may run fast)
    assert along.pred.every_step and ghost.pred.every_step and frozen.pred.every_step
    assert not stopped.pred.every_step
    # ... on at 5 m/s until GUID_TIMEOUT stops its target, then braking past it (frozen_prediction)
    fpos, fvel, ftube = tick_mod.frozen_prediction(heard, 2.0 + 0.2 * np.arange(4))
    np.testing.assert_allclose(frozen.pos_enu_m, fpos) and np.testing.assert_allclose(frozen.vel_enu_mps, fvel)
    assert frozen.pred.tube_m == pytest.approx(ftube)
    stop_m = 5.0 * (DEGRADE.frozen_lead_s + DEGRADE.frozen_stop_s)
    assert np.all(frozen.pos_enu_m[:, 0] > stop_m + 2.0) and np.all(np.diff(frozen.vel_enu_mps[:, 0]) < 0)


def test_a_frozen_neighbour_runs_on_until_guided_times_out_overshoots_and_flies_back():
    """Agent and MAVSDK frozen together: ArduCopter's position+velocity target moves on with its
    velocity until GUID_TIMEOUT, then stops; the shaper brakes past it, at WPNAV_ACCEL, and flies
    the copter back to it. A lost vehicle's pin: where it was seen, where either case ends, and
    where the frozen one comes back to rest."""
    from core.autopilot import prior_model
    from core.tick import frozen_prediction, silent_ends_enu_m

    lead, stop, r0 = DEGRADE.frozen_lead_s, DEGRADE.frozen_stop_s, DEGRADE.silent_reach_min_m
    # no setpoint carried: its target was its plan (sample 1 one step back), lead_s along it
    heard = HeardPrediction(4, 1.0, 0.2, np.array([[0.0, 0, 10], [0.8, 0, 10]]), np.tile([4.0, 0, 0], (2, 1)),
                            1.0, tube_m=0.2)
    t = 1.0 + np.arange(0.0, 9.0, 0.05)
    pos, vel, tube = frozen_prediction(heard, t)
    x, tau = pos[:, 0], t - 1.0
    stop_x = 4.0 * (lead + stop)
    run = tau <= stop
    np.testing.assert_allclose(x[run], 4.0 * (lead + tau[run]) - 4.0 * lead * np.exp(-tau[run]), atol=1e-9)
    np.testing.assert_allclose(vel[run, 0], 4.0 + 4.0 * lead * np.exp(-tau[run]), atol=1e-9)
    # past the stopped target by the shaper's braking distance, v²/(2·a) and its jerk ramp ...
    a = prior_model().horizontal.accel_max_mps2
    over = x.max() - stop_x
    assert 4.0 ** 2 / (2 * a) < over < 4.0 ** 2 / (2 * a) + 4.0 * 0.6, over
    # ... and back to rest where the target stopped
    assert abs(x[-1] - stop_x) < 0.1 and abs(vel[-1, 0]) < 0.05
    assert tau[np.argmax(x)] > stop + 4.0 / a and np.all(np.abs(pos[:, 1:] - [0.0, 10.0]) < 1e-9)
    assert tube == pytest.approx(0.2 + r0 + DEGRADE.frozen_stop_spread_s * 4.0)
    run_s, tc = DEGRADE.frozen_run_s, DEGRADE.silent_time_constant_s
    ends, etube = silent_ends_enu_m([0, 0, 10], [4.0, 0, 0])
    np.testing.assert_allclose(ends[:, 0], [0.0, 4.0 * DEGRADE.silent_settle_s, 4.0 * (run_s + tc), stop_x])
    assert etube == pytest.approx(r0 + 0.1 * 4.0 * (run_s + tc))


def test_a_frozen_neighbour_lagging_its_plan_runs_on_with_its_plans_target_not_its_velocity():
    """A frozen computer's vehicle flies on towards its last target, which runs on from its plan
    (the setpoints it streamed), not from its measured state. Here it lagged a plan that slowed
    its northward run and climbed (measured 4.3 m/s north, 1.1 m/s up; plan 2.0 and 2.5): 2.4 s
    on it was 4.6 m off the run along its measured velocity, and a neighbour that avoided that
    run came to 0.99 m of it (40 vehicles, an agent process stopped 3 s)."""
    from core.tick import frozen_prediction

    tc = DEGRADE.silent_time_constant_s
    h = 0.2
    p = np.array([[1.0, 28.0, 4.8], [0.9, 28.6, 5.4], [0.8, 29.0, 5.9]])
    v = np.array([[-0.4, 4.3, 1.1], [-0.5, 2.0, 2.5], [-0.5, 2.0, 2.5]])  # sample 0 measured, then the plan
    heard = HeardPrediction(15, 26.9, h, p, v, 26.9)
    lead = DEGRADE.frozen_lead_s
    pos, vel, tube = frozen_prediction(heard, np.array([26.9, 26.9 + 1.0]))  # before GUID_TIMEOUT stops it
    np.testing.assert_allclose(pos[0], p[0], atol=1e-9)
    at_freeze = p[1] - v[1] * h + v[1] * lead  # the setpoints sampled the plan lead_s ahead
    target = at_freeze + v[1] * 1.0
    np.testing.assert_allclose(pos[1], target + (p[0] - at_freeze) * np.exp(-1.0 / tc), atol=1e-9)
    assert np.linalg.norm(pos[1] - target) < 0.4  # closed on the target, ...
    assert np.linalg.norm(pos[1] - (p[0] + v[0] * 1.0)) > 2 * tube  # ... far beyond the old run's tube


def test_stale_rule_pinned_position_replaces_the_last_datagram():
    heard = _hover(1, [0, 0, 10], t0=0.0, recv=0.0)
    views = neighbour_views([heard], 5.0, horizon_k=2, h_s=0.2, stale_after_s=1.0, pinned_enu_m={1: [7, 7, 7]},
                            pinned_tube_m={1: 2.5})
    assert [v.vehicle_id for v in views] == [STATIC_ID_BASE + 1]  # the pin replaces the stale plan
    np.testing.assert_allclose(views[0].pos_enu_m, [[7.0, 7.0, 7.0]] * 3)
    assert views[0].pred.tube_m == 2.5
    fresh = _hover(1, [0, 0, 10], t0=4.9, recv=4.9)  # heard again: its prediction counts too
    views = neighbour_views([fresh], 5.0, horizon_k=2, h_s=0.2, stale_after_s=1.0, pinned_enu_m={1: [7, 7, 7]})
    assert [v.vehicle_id for v in views] == [1, STATIC_ID_BASE + 1]


def test_a_neighbour_heard_later_than_expected_is_given_a_growing_berth_until_it_goes_stale():
    """core.tick.quiet_tube_m: on time (within its step and the grace), nothing; later,
    ½·a·q², q the time since it was heard (it may have stopped flying that prediction any time
    since), which the planner adds to the radius beyond the tube budget; after it went stale, no
    more (the silent obstacles take over); a far sender's announced quiet time is not lateness.
    A late neighbour is also kept clear of along its frozen run (its computer may have frozen)."""
    from core.dmpc import DmpcPlanner
    from core.tick import quiet_tube_m

    a, grace = DEGRADE.quiet_accel_mps2, DEGRADE.quiet_grace_s
    heard = HeardPrediction(5, 1.0, 0.2, np.tile([3.0, 0, 10], (3, 1)), np.zeros((3, 3)), 1.0, tube_m=0.1)

    def quiet(t, nb=heard):
        (v,) = neighbour_views([nb], t, horizon_k=2, h_s=0.2, stale_after_s=1.0)[:1]
        assert v.pred.tube_m == pytest.approx(0.1)  # the published tube is left as it is
        return v.pred.quiet_m

    assert quiet(1.0 + 0.2 + grace - 1e-9) == pytest.approx(0.0)  # on time
    assert len(neighbour_views([heard], 1.0 + 0.2 + grace - 1e-9, horizon_k=2, h_s=0.2, stale_after_s=1.0)) == 1
    assert quiet_tube_m(heard, 1.5, 1.0) == pytest.approx(0.5 * a * 0.5 ** 2)
    assert quiet(1.5) == pytest.approx(0.5 * a * 0.5 ** 2) and quiet(1.9) == pytest.approx(0.5 * a * 0.9 ** 2)
    at_stale = 0.5 * a * 1.0 ** 2
    assert quiet(2.5) == pytest.approx(at_stale) and quiet(9.0) == pytest.approx(at_stale)
    far = dataclasses.replace(heard, quiet_s=1.0)  # marked far: may stay quiet 1 s more
    assert quiet(2.2, far) == pytest.approx(0.0) and quiet(2.5, far) == pytest.approx(0.5 * a * 0.5 ** 2)
    late = neighbour_views([heard], 1.5, horizon_k=2, h_s=0.2, stale_after_s=1.0)
    assert [v.vehicle_id for v in late] == [5, 3 * STATIC_ID_BASE + 5] and not late[1].stale
    assert not late[0].pred.contingency  # its frozen run is an obstacle of its own now
    fpos, _, ftube = tick_mod.frozen_prediction(heard, 1.5 + 0.2 * np.arange(3))
    np.testing.assert_allclose(late[1].pos_enu_m, fpos)
    assert late[1].pred.every_step and late[1].pred.tube_m == pytest.approx(ftube)
    # the planner keeps the neighbour at r_plan + max(0, e_i + e_j - budget) + quiet: a vehicle
    # flying at it stops that much farther off
    cfg = DmpcConfig(tube_budget_m=0.65)

    def closest_pass(quiet_m):  # fly past a hovering neighbour on the way to a goal behind it
        p, pos, vel, closest = DmpcPlanner(0, cfg), np.array([0.0, 0, 10]), np.zeros(3), np.inf
        for k in range(80):
            nb = tick_mod.NeighbourPrediction(5, 0.2 * (k + 1), np.tile([6.0, 0.3, 10], (16, 1)), np.zeros((16, 3)),
                                              0.2, tube_m=0.1, quiet_m=quiet_m)
            r = p.step(0.2 * k, pos, vel, [12, 0, 10], [nb])
            pos, vel = r.pred_pos_enu_m[0], r.pred_vel_enu_mps[0]
            closest = min(closest, float(np.linalg.norm(pos - [6.0, 0.3, 10])))
        return closest

    assert cfg.r_plan_m - 0.1 <= closest_pass(0.0) < cfg.r_plan_m + 0.5
    assert closest_pass(1.0) >= cfg.r_plan_m + 1.0 - 0.1


def test_tick_avoids_a_stale_neighbour_parked_on_its_path():
    """A neighbour that went silent 2 s ago, parked on the straight line: the plan goes around."""
    heard = [_hover(1, [6.0, 0.0, 10.0], t0=-2.0, recv=-2.0)]
    tick = ControlTick(0)
    pos, vel = np.array([0.0, 0.0, 10.0]), np.zeros(3)
    goal = np.array([12.0, 0.0, 10.0])
    closest = np.inf
    for s in range(120):
        t = s * TIMING.h_s
        views = neighbour_views(heard, t, horizon_k=TIMING.horizon_k, h_s=TIMING.h_s, stale_after_s=1.0)
        assert all(v.stale for v in views)
        out = tick.step(t, pos, vel, goal, views)
        pos, vel = out.plan.sample(t + TIMING.h_s)
        closest = min(closest, float(np.linalg.norm(pos - [6.0, 0.0, 10.0])))
    assert closest >= SAFETY.r_min_m and np.linalg.norm(pos - goal) < 0.3


def test_the_offline_simulator_and_the_live_agent_step_the_same_tick(monkeypatch):
    """Both drive core.tick.ControlTick.step: were either to run its own control tick, the
    count for it would stay at zero."""
    calls: dict[str, int] = {"offline": 0, "live": 0}
    real_step = tick_mod.ControlTick.step
    where = {"now": "offline"}

    def counting(self, *a, **kw):
        calls[where["now"]] += 1
        return real_step(self, *a, **kw)

    monkeypatch.setattr(tick_mod.ControlTick, "step", counting)
    sc = Scenario("two", np.array([[0.0, 0, 10], [10.0, 0, 10]]), np.array([[10.0, 0, 10], [0.0, 0, 10]]))
    res = simulate(sc, sim=OfflineConfig(max_time_s=2.0))
    assert calls["offline"] == res.vehicle_steps > 0

    where["now"] = "live"
    agent = _lone_agent(lambda m: None)
    assert isinstance(agent.tick, tick_mod.ControlTick)
    asyncio.run(asyncio.wait_for(_take_off_then_fly(agent, lambda: agent.step_index >= 3), 30))
    assert calls["live"] >= 3


def test_a_crashing_control_loop_fails_the_agent_loudly():
    """An exception in the tick must not leave the vehicle silently holding its last plan."""
    msgs: list[dict] = []
    agent = _lone_agent(msgs.append)

    def broken(*a, **kw):
        raise ZeroDivisionError("a bug of ours")

    agent.tick.step = broken  # type: ignore[method-assign]
    asyncio.run(asyncio.wait_for(_take_off_then_fly(agent, lambda: agent.phase == "failed", polls=300), 30))
    phases = [m for m in msgs if m["type"] == "phase" and m["phase"] == "failed"]
    assert phases and "ZeroDivisionError" in phases[0]["detail"]
    assert any(m["type"] == "event" and m["level"] == "error" and "crashed" in m["text"] for m in msgs)


def test_run_config_round_trips_and_reads_old_logs():
    rc = DmpcConfig(r_min_m=2.0, scale_z_c=3.0).run_config()
    back = RunConfig.from_dict(rc.to_dict())
    assert back == rc and back.safety == SafetyConfig(2.0, 3.0)
    assert RunConfig.from_dict({"safety": {"r_min_m": 1.0, "from_the_future": 1}}).safety.r_min_m == 1.0
    assert RunConfig.from_dict(None) == RunConfig()


def test_defaults_are_defined_once():
    """The planner, the tick and the exchange read core.config's numbers."""
    d = DmpcConfig()
    assert (d.r_min_m, d.scale_z_c, d.h_s, d.horizon_k, d.stale_after_s) == (
        SAFETY.r_min_m, SAFETY.scale_z_c, TIMING.h_s, TIMING.horizon_k, TIMING.stale_after_s)
    assert TickConfig().arrival == ARRIVAL
    with pytest.raises(ConfigError):
        SafetyConfig(r_min_m=0.0)


def test_the_frozen_run_lasts_what_guid_timeout_lets_a_frozen_computers_vehicle_fly():
    """The planners assume a frozen computer's vehicle stops its target GUID_TIMEOUT after its
    last setpoint: the vehicles we start load that value, the agents set it on theirs."""
    from pathlib import Path

    from core.config import LIVE

    assert DEGRADE.frozen_run_s == pytest.approx(TIMING.h_s + LIVE.setpoint_lead_s + LIVE.guid_timeout_s + 0.2)
    # its target stops GUID_TIMEOUT after its last setpoint, sent up to 0.1 s before the tick it
    # published or 0.2 s after; the setpoints sampled the plan lead_s ahead
    assert DEGRADE.frozen_stop_s == pytest.approx(LIVE.guid_timeout_s + 0.05)
    assert DEGRADE.frozen_stop_spread_s == pytest.approx(0.15) and DEGRADE.frozen_lead_s == LIVE.setpoint_lead_s
    parm = Path(__file__).resolve().parent.parent / "sitl" / "params" / "copter-gcs.parm"
    rows = [ln.split() for ln in parm.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert float(dict((r[0], r[1]) for r in rows)["GUID_TIMEOUT"]) == LIVE.guid_timeout_s


@pytest.mark.parametrize("stall", [None, (0, 1, 2, 3, 4, 5)])
def test_the_offline_neighbour_prefilter_changes_no_plan(stall):
    """core.tick.near_pairs is a speed-up only: with and without it the flown paths agree, also
    while a group is stalled (its stale neighbours are several views each, and its last
    predictions lie on an older time grid: a first version handed ticks the wrong views, and two
    vehicles of 40 that never saw each other met at 0.50 m)."""
    from core.offline import StallFault
    from core.scenarios import random_transition

    sc = random_transition(13, 3)
    fault = None if stall is None else StallFault(stall, 1.0, 2.0)
    a = simulate(sc, sim=OfflineConfig(filter_neighbours=True, max_time_s=8.0, stall=fault))
    b = simulate(sc, sim=OfflineConfig(filter_neighbours=False, max_time_s=8.0, stall=fault))
    np.testing.assert_allclose(a.pos_enu_m, b.pos_enu_m, atol=1e-9)
    assert a.min_scaled_separation_m == pytest.approx(b.min_scaled_separation_m, abs=1e-9)


# -- the degradation rule on hand cases ----------------------------------------------------------


def test_a_silent_neighbour_is_avoided_along_its_plan_and_where_its_last_setpoint_takes_it():
    """Stale: its last prediction held (it may fly its plan), and where its last setpoint takes
    it: from its measured sample 0 towards p0 + v0·silent_settle_s, with the copter's time
    constant; a lost vehicle's pin is a chain of small spheres over that segment."""
    from core.config import DEGRADE
    from core.tick import silent_obstacle, silent_prediction

    T, tc, r0 = DEGRADE.silent_settle_s, DEGRADE.silent_time_constant_s, DEGRADE.silent_reach_min_m
    pos = np.array([[0.0, 0, 10], [0.6, 0, 10], [1.2, 0, 10]])
    moving = HeardPrediction(2, 0.0, 0.2, pos, np.tile([3.0, 0, 0], (3, 1)), 0.0, tube_m=0.3)
    times = np.array([0.0, tc, 10 * tc])
    gp, gv, gtube = silent_prediction(moving, times)
    np.testing.assert_allclose(gp[0], [0, 0, 10])  # where it was measured
    np.testing.assert_allclose(gp[1], [3.0 * T * (1 - np.exp(-1)), 0, 10])  # one time constant on
    np.testing.assert_allclose(gp[2], [3.0 * T, 0, 10], atol=1e-3)  # settled past its setpoint
    np.testing.assert_allclose(gv[0], [3.0 * T / tc, 0, 0])
    assert gtube == pytest.approx(0.3 + r0 + 0.1 * 3.0 * T)
    held, ghost, _, _ = neighbour_views([moving], 2.0, horizon_k=3, h_s=0.2, stale_after_s=1.0)
    # its plan, its own tube, and what it may have strayed in the 0.7 s it was quiet before it
    # went stale (quiet_tube_m)
    quiet = 0.5 * DEGRADE.quiet_accel_mps2 * 1.0 ** 2
    assert held.stale and held.pred.tube_m == pytest.approx(0.3) and held.pred.quiet_m == pytest.approx(quiet)
    assert ghost.vehicle_id == STATIC_ID_BASE + 2 and ghost.pred.tube_m == pytest.approx(gtube)
    np.testing.assert_allclose(ghost.pos_enu_m, silent_prediction(moving, 2.0 + 0.2 * np.arange(4))[0])
    fresh = neighbour_views([dataclasses.replace(moving, recv_s=1.5)], 2.0, horizon_k=3, h_s=0.2, stale_after_s=1.0)
    # heard 0.5 s ago, later than its next step and the grace: ½·a·0.5² of quiet, and its
    # frozen run
    assert [(v.vehicle_id, v.pred.tube_m, v.pred.quiet_m) for v in fresh][:1] == [
        (2, pytest.approx(0.3), pytest.approx(0.5 * DEGRADE.quiet_accel_mps2 * 0.5 ** 2))]
    assert [v.vehicle_id for v in fresh][1:] == [3 * STATIC_ID_BASE + 2]
    # the lost vehicle's pin: a chain with no hole in it
    pts, tube = silent_obstacle([0, 0, 10], [3.0, 0, 0])
    assert pts[0] == pytest.approx([0, 0, 10]) and pts[-1] == pytest.approx([3.0 * T, 0, 10])
    gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert gaps.max() <= DEGRADE.silent_spacing_m + 1e-9 and tube == pytest.approx(0.5 * gaps.max() + r0)
    pinned = neighbour_views([moving], 2.0, horizon_k=3, h_s=0.2, stale_after_s=1.0, pinned_enu_m={2: pts},
                             pinned_tube_m={2: tube})
    assert [v.vehicle_id for v in pinned] == [STATIC_ID_BASE * (k + 1) + 2 for k in range(len(pts))]
    assert silent_obstacle([0, 0, 10], [0, 0, 0])[0].shape == (1, 3)  # a hover: one point


def test_the_tube_is_the_largest_tracking_error_of_the_window():
    tick = ControlTick(0)
    window = tick.config.degrade.tube_window_s
    assert tick.tube_m(0.0, 0.1) == pytest.approx(0.1)
    assert tick.tube_m(0.2, 0.8) == pytest.approx(0.8)
    assert tick.tube_m(0.4, 0.3) == pytest.approx(0.8)  # the worst of the window
    assert tick.tube_m(0.2 + window + 0.01, 0.3) == pytest.approx(0.3)  # ... and only of the window
    assert tick.tube_m(10.0, 99.0) == tick.config.degrade.tube_max_m


def test_a_tick_after_a_stall_replans_from_the_measurement_and_keeps_the_stray_out_of_its_tube():
    """A stalled tick (its process starved or stopped): the vehicle flew its last setpoint on,
    away from the plan. That stray is no tracking error of the next plan, which starts from the
    measurement; in the tube it widened every neighbour's radius by metres."""
    goal = [20.0, 0.0, 10.0]
    h = TIMING.h_s
    stray = np.array([0.0, 0.6, 0.0])  # within replan_reset_m: on time, the tick keeps its plan

    def after(gap_steps: float) -> tuple[ControlTick, object]:
        tick = ControlTick(0)
        first = tick.step(0.0, [0.0, 0.0, 10.0], [0.0, 0.0, 0.0], goal)
        t = gap_steps * h
        p_ref, v_ref = first.plan.sample(t)
        return tick, tick.step(t, p_ref + stray, v_ref, goal)

    _, on_time = after(1.0)
    assert not on_time.stalled and on_time.x0_source == "plan"
    assert on_time.tube_m == pytest.approx(0.6)
    _, late = after(7.5)  # 1.5 s: within the frozen run (GUID_TIMEOUT): its stray is its own
    assert not late.stalled and late.tube_m == pytest.approx(0.6)
    tick, stalled = after(9.0)
    assert stalled.stalled and stalled.x0_source == "measured" and tick.stalls == 1
    assert stalled.tracking_error_m == pytest.approx(0.6)  # reported, ...
    assert stalled.tube_m == 0.0  # ... not published as the tube
    np.testing.assert_allclose(stalled.plan.knots_pos_enu_m[0], stalled.published_pos_enu_m[0])
    # the errors before the stall stay in the window; the ticks after it measure again
    p_ref, v_ref = stalled.plan.sample(9.0 * h + h)
    nxt = tick.step(10.0 * h, p_ref + [0.0, 0.0, 0.1], v_ref, goal)
    assert not nxt.stalled and nxt.tube_m == pytest.approx(0.05)  # 0.1 m up: 0.1 / c, c = 2


@pytest.mark.parametrize("scale", [1.0, 0.2])
def test_a_slowed_tick_plans_from_the_measurement_sooner(scale):
    """A vehicle behind its plan chases it at about its lag per second past the setpoint's
    velocity. Slowed to 20 % its neighbours plan with a fifth of the speed and a 25th of the
    acceleration, so the tick re-plans from the measurement at the bounds times the speed
    scale (down to a floor), and the vehicle is never sent after a plan it fell behind."""
    goal = [20.0, 0.0, 10.0]
    cfg = TickConfig()
    tick = ControlTick(0, cfg)
    tick.set_speed_bound(None, scale)
    out = tick.step(0.0, [0.0, 0.0, 10.0], [0.0, 0.0, 0.0], goal)
    reset_m, reset_mps = cfg.replan_reset_at(scale)
    assert reset_m == pytest.approx(max(cfg.replan_reset_floor_m, cfg.replan_reset_m * scale))
    assert reset_mps == pytest.approx(max(cfg.replan_reset_floor_mps, cfg.replan_reset_mps * scale))
    t = out.h_s
    p_ref, v_ref = out.plan.sample(t)
    behind = p_ref - np.array([0.6, 0.0, 0.0])  # 0.6 m behind the plan, at its velocity
    nxt = tick.step(t, behind, v_ref, goal)
    assert nxt.tracking_error_m == pytest.approx(0.6)
    assert nxt.x0_source == ("plan" if scale == 1.0 else "measured")
    if scale < 1.0:  # the new plan starts where the vehicle is
        np.testing.assert_allclose(nxt.plan.knots_pos_enu_m[0], behind, atol=1e-9)
        assert cfg.replan_reset_at(0.01) == (cfg.replan_reset_floor_m, cfg.replan_reset_floor_mps)
    assert cfg.replan_reset_at(1.0) == (cfg.replan_reset_m, cfg.replan_reset_mps)
    with pytest.raises(ConfigError):
        TickConfig(replan_reset_floor_m=0.0)


def test_a_tick_after_a_stall_plans_as_a_new_tick_from_the_measurement():
    """After a stall the old plan, run on seconds past its horizon, and its last input are no
    place to start from: the rows were linearised about that plan, and the jerk rows held the
    first input near one applied seconds ago. A stalled tick plans as a new tick would from
    the same measurement (its vehicle, flying its frozen setpoint, came back the other way)."""
    goal = [20.0, 0.0, 10.0]
    h = TIMING.h_s
    tick = ControlTick(0)
    out = None
    for k in range(8):  # accelerating towards the goal, +x
        p_ref, v_ref = (np.array([0.0, 0.0, 10.0]), np.zeros(3)) if out is None else out.plan.sample(k * h)
        out = tick.step(k * h, p_ref, v_ref, goal)
    assert out is not None and out.step.accel_enu_mps2[0][0] > 1.0
    t, pos, vel = 8 * h + 3.0, np.array([6.0, 1.0, 10.0]), np.array([-2.0, 0.0, 0.0])
    stalled = tick.step(t, pos, vel, goal)
    fresh = ControlTick(0).step(t, pos, vel, goal)
    assert stalled.stalled and not fresh.stalled
    np.testing.assert_allclose(stalled.step.pred_pos_enu_m, fresh.step.pred_pos_enu_m, atol=1e-6)
    np.testing.assert_allclose(stalled.step.accel_enu_mps2, fresh.step.accel_enu_mps2, atol=1e-6)


def _closest_pass_m(tube_nb: float, budget: float = 0.0) -> float:
    """Fly past a hovering neighbour 2.5 m beside the straight line; closest approach [m]."""
    cfg = dataclasses.replace(DmpcConfig(), tube_budget_m=budget)
    tick = ControlTick(0, TickConfig(dmpc=cfg))
    pos, vel, goal = np.array([0.0, 0.0, 10.0]), np.zeros(3), np.array([16.0, 0.0, 10.0])
    nb = np.array([8.0, 2.5, 10.0])
    closest = np.inf
    for s in range(150):
        t = s * TIMING.h_s
        heard = dataclasses.replace(_hover(1, nb, t0=t, recv=t), tube_m=tube_nb)
        views = neighbour_views([heard], t, horizon_k=TIMING.horizon_k, h_s=TIMING.h_s, stale_after_s=1.0)
        out = tick.step(t, pos, vel, goal, views)
        for tau in np.linspace(0.0, TIMING.h_s, 5):
            closest = min(closest, float(np.linalg.norm(out.plan.sample(t + tau)[0] - nb)))
        pos, vel = out.plan.sample(t + TIMING.h_s)
    assert np.linalg.norm(pos - goal) < 0.3
    return closest


def test_a_neighbours_tube_widens_the_berth_beyond_the_budget():
    r_plan = DmpcConfig().r_plan_m
    assert _closest_pass_m(0.0) == pytest.approx(2.5, abs=0.05)  # 2.5 m > r_plan: straight on
    wide = _closest_pass_m(1.5)
    assert wide >= r_plan + 1.5 - 0.15, wide  # r_plan + tube (the chord allowance aside)
    assert _closest_pass_m(1.5, budget=1.5) == pytest.approx(2.5, abs=0.05)  # the budget absorbs it


def test_a_safety_brake_brakes_from_where_the_vehicle_is_not_where_its_plan_is(monkeypatch):
    """A copter that lags its plan: the brake that the safety check chooses is re-made at the
    vehicle's position (at the plan's velocity), so its first setpoints are at the vehicle, not
    ahead of it (ahead, the copter kept accelerating towards them). The safety check's choice is forced here (a squeeze that
    triggers it is a matter of many neighbours); the re-made brake is the code under test."""
    tick = ControlTick(0)
    out = tick.step(0.0, np.array([0.0, 0, 10]), np.array([4.0, 0, 0]), np.array([60.0, 0, 10]))
    p_ref, v_ref = out.plan.sample(0.2)
    lag_pos, lag_vel = p_ref - np.array([0.6, 0, 0]), v_ref - np.array([0.5, 0, 0])  # within replan_reset
    real = tick.planner.step
    monkeypatch.setattr(tick.planner, "step", lambda *a, **k: dataclasses.replace(real(*a, **k), safety="brake"))
    out = tick.step(0.2, lag_pos, lag_vel, np.array([60.0, 0, 10]))
    assert out.step.safety == "brake" and out.x0_source == "measured"
    np.testing.assert_allclose(out.plan.knots_pos_enu_m[0], lag_pos)  # at the vehicle ...
    np.testing.assert_allclose(out.plan.knots_vel_enu_mps[0], v_ref)  # ... at the plan's velocity
    speeds = np.linalg.norm(out.plan.knots_vel_enu_mps, axis=1)
    assert np.all(np.diff(speeds) <= 1e-9) and speeds[-1] < 1e-6  # braking to rest
    np.testing.assert_allclose(out.published_vel_enu_mps[0], lag_vel)  # sample 0: the measurement
    np.testing.assert_allclose(out.published_pos_enu_m[1:], out.plan.knots_pos_enu_m[1:])  # what it publishes
    # without a lag (the plan's own state), nothing is re-made: the planner's brake stands
    tick2 = ControlTick(0)
    tick2.step(0.0, np.array([0.0, 0, 10]), np.array([4.0, 0, 0]), np.array([60.0, 0, 10]))
    out2 = tick2.step(0.2, lag_pos, lag_vel + np.array([5.0, 0, 0]), np.array([60.0, 0, 10]))
    assert out2.x0_source == "measured" and out2.step.safety == ""


def test_a_copter_braked_at_every_tick_slows_down(monkeypatch):
    """The embedded copter lags its brake: re-made from the copter's own velocity at every tick,
    the brake started its deceleration over each time and the copter held 4.4-4.8 m/s through
    14 brakes (two healthy vehicles of 40 came to 1.03 m that way). Re-made at the plan's
    velocity, the setpoints keep slowing and so does the copter."""
    from sitl.builtin.model import ArduCopterModel

    model = ArduCopterModel()  # the jerk-limited plan's setpoints are sent at once (run_plan)
    start = np.array([[0.0, 0.0, 10.0]])
    pos, vel = model.reset(start)
    tick = ControlTick(0)
    goal = np.array([200.0, 0.0, 10.0])
    t = 0.0
    while float(np.linalg.norm(vel[0])) < 4.0:  # up to speed, east
        out = tick.step(t, pos[0], vel[0], goal)
        flight = model.fly(t, 0.2, [out.plan])
        pos, vel, t = flight.end_pos_enu_m, flight.end_vel_enu_mps, t + 0.2
        assert t < 20.0
    real = tick.planner.step
    monkeypatch.setattr(tick.planner, "step", lambda *a, **k: dataclasses.replace(real(*a, **k), safety="brake"))
    speeds = []
    resets = tick.resets
    for _ in range(14):  # 2.8 s of safety brakes from 4.5 m/s (it held 4.6 m/s through them)
        out = tick.step(t, pos[0], vel[0], goal)
        assert out.step.safety == "brake"
        flight = model.fly(t, 0.2, [out.plan])
        pos, vel, t = flight.end_pos_enu_m, flight.end_vel_enu_mps, t + 0.2
        speeds.append(float(np.linalg.norm(vel[0])))
    assert tick.resets == resets  # every tick re-made the brake (none planned from the measurement)
    # its own lag and the jerk bound first (about 0.5 s), then about 2.3 m/s²
    assert speeds[9] < 3.0 and min(speeds) < 1.0, np.round(speeds, 2)


def test_a_plan_gives_the_acceleration_it_applies_and_its_brake_after_the_end():
    """``Plan.sample_pva``: the piecewise-constant acceleration of eq. (24) at every instant, the
    state consistent with it (finite differences), and the braking after the last knot."""
    acc = np.array([[1.0, 0.0, 0.0], [0.0, -2.0, 0.5], [-1.0, 1.0, 0.0]])
    h = 0.2
    p0, v0 = np.array([0.0, 0.0, 10.0]), np.array([1.0, 2.0, 0.0])
    kp, kv = [p0], [v0]
    for a in acc:
        kp.append(kp[-1] + kv[-1] * h + 0.5 * a * h * h)
        kv.append(kv[-1] + a * h)
    plan = Plan(5.0, h, p0, v0, acc, np.array(kp), np.array(kv))
    for t, k in ((5.05, 0), (5.2, 1), (5.39, 1), (5.5, 2)):
        p, v, a = plan.sample_pva(t)
        assert np.allclose(a, acc[k])
        p2, v2, _ = plan.sample_pva(t + 1e-4)
        assert np.allclose((v2 - v) / 1e-4, a, atol=1e-6) and np.allclose((p2 - p) / 1e-4, v, atol=1e-3)
        assert np.allclose(plan.sample(t)[0], p) and np.allclose(plan.sample(t)[1], v)
    p, v, a = plan.sample_pva(plan.end_s + 0.1)
    assert np.allclose(a, -v / np.linalg.norm(v) * plan.brake_mps2)
    _, v_rest, a_rest = plan.sample_pva(plan.end_s + 100.0)
    assert np.allclose(v_rest, 0) and np.allclose(a_rest, 0)


def test_after_its_last_knot_a_live_plan_brakes_vertically_as_arducopter_can():
    """A plan that runs out (its agent stopped re-planning) brakes along its last velocity at
    the planner's a, but no faster vertically than the vertical bound: a copter descending at
    1.5 m/s stops 1.125 m lower at WPNAV_ACCEL_Z (1 m/s²), not 0.54 m lower at 2.5 m/s² along
    its velocity as the plan had it (ArduCopter lags such a brake and sinks past it). The live
    tick makes its plans so; the paper's planner has no vertical bound."""
    from core.tick import live_dmpc_config

    h = 0.2
    p0, v0 = np.array([0.0, 0.0, 6.0]), np.array([1.0, 0.0, -1.5])
    kp, kv = np.array([p0, p0 + v0 * h]), np.array([v0, v0])
    plan = Plan(0.0, h, p0, v0, np.zeros((1, 3)), kp, kv, brake_mps2=2.5, brake_z_mps2=1.0)
    _, _, a = plan.sample_pva(plan.end_s + 0.1)
    assert a[2] == pytest.approx(1.0) and np.allclose(np.cross(a, v0), 0)
    p_rest, v_rest = plan.sample(plan.end_s + 100.0)
    assert np.allclose(v_rest, 0)
    assert kp[-1][2] - p_rest[2] == pytest.approx(1.5**2 / 2.0)
    free = dataclasses.replace(plan, brake_z_mps2=None)
    assert free.brake_rate_mps2() == 2.5 and kp[-1][2] - free.sample(free.end_s + 100.0)[0][2] < 0.6
    level = dataclasses.replace(plan, knots_vel_enu_mps=np.array([[2.0, 0, 0]] * 2))
    assert level.brake_rate_mps2() == 2.5  # horizontally the planner's own a

    goal = np.array([20.0, 0.0, 6.0])
    live = ControlTick(0, TickConfig(dmpc=live_dmpc_config(DmpcConfig(), [goal[None, :]])))
    paper = ControlTick(0, TickConfig())
    for tick, bound in ((live, 1.0), (paper, None)):
        out = tick.step(0.0, p0, np.zeros(3), goal)
        assert out.plan.brake_z_mps2 == bound and out.plan.brake_mps2 == DmpcConfig().accel_max_mps2


@pytest.mark.parametrize("accel_ff", [False, True])
def test_setpoints_carry_the_plans_acceleration_only_when_asked(accel_ff):
    """With ``setpoint_accel_ff`` every setpoint goes out with the plan's acceleration at the
    plan time it samples (the link gets pos, vel, accel), and the telemetry report says which
    plan time that was; without it the link gets no acceleration."""
    import dataclasses

    msgs: list[dict] = []
    agent = _lone_agent(msgs.append)
    agent.cfg = dataclasses.replace(agent.cfg, setpoint_accel_ff=accel_ff, setpoint_lead_s=0.0 if accel_ff else 0.2)
    sent: list[tuple] = []
    real = agent.link.setpoint

    async def recording(p, v, a=None):
        sent.append((agent.last_sp[3], agent.plan, p, v, a))
        await real(p, v, a)

    agent.link.setpoint = recording  # type: ignore[method-assign]
    asyncio.run(asyncio.wait_for(_take_off_then_fly(agent, lambda: len(sent) >= 6), 30))
    assert len(sent) >= 6
    for t_sp, plan, p, v, a in sent[-4:]:
        p_plan, v_plan, a_plan = plan.sample_pva(t_sp)
        assert np.allclose(p, p_plan) and np.allclose(v, v_plan)
        if accel_ff:
            assert a is not None and np.allclose(a, a_plan)
        else:
            assert a is None
    reps = [m for m in msgs if m["type"] == "telemetry" and m.get("sp_t_s") is not None]
    assert reps and all((m["sp_accel_enu_mps2"] is not None) == accel_ff for m in reps)


def test_a_frozen_neighbour_with_an_acceleration_feed_forward_runs_on_with_it():
    """With acceleration feed-forward, its last setpoint carried its plan's acceleration a0: the
    target runs on as p_t + v_t·t + ½·a0·t² until GUID_TIMEOUT (a vehicle braking from 5.9 m/s
    turns back), and a re-sent one settles a0·silent_accel_s2 further. a0 is read from the
    prediction it published (its plan's second input, not the measured sample 0); the target
    (p_t, v_t) is its plan then (sample 1, one step back), which the vehicle closes on."""
    from core.tick import frozen_prediction, heard_accel_enu_mps2, silent_ends_enu_m, silent_prediction

    run, tc = DEGRADE.frozen_run_s, DEGRADE.silent_time_constant_s
    lead, stop = DEGRADE.frozen_lead_s, DEGRADE.frozen_stop_s
    h, a = 0.2, np.array([-2.5, 0.0, 0.0])
    v = np.array([[6.3, 0, 0], [5.9, 0, 0], [5.9 - 2.5 * h, 0, 0], [5.9 - 5.0 * h, 0, 0]])  # sample 0 measured
    p = np.array([[0.0, 0, 10], [1.2, 0, 10], [2.3, 0, 10], [3.3, 0, 10]])
    braking = HeardPrediction(7, 1.0, h, p, v, 1.0)
    np.testing.assert_allclose(heard_accel_enu_mps2(braking), a)
    t = 1.0 + np.array([0.0, 1.0, 30.0])
    pos, vel, tube = frozen_prediction(braking, t, accel_ff=True)
    v0 = v[0, 0]
    pt = p[1, 0] - v[1, 0] * h + v[1, 0] * lead - 1.25 * lead ** 2  # its target then, lead_s along the plan
    vt = v[1, 0] - 2.5 * lead
    np.testing.assert_allclose(pos[0, 0], 0.0, atol=1e-9)  # where it was measured
    np.testing.assert_allclose(pos[1, 0], pt + vt * 1.0 - 1.25 * 1.0 - pt * np.exp(-1.0 / tc))
    np.testing.assert_allclose(vel[1, 0], vt - 2.5 * 1.0 + pt * np.exp(-1.0 / tc) / tc)
    rest = pt + vt * stop - 1.25 * stop ** 2  # braked to 2.8 m/s when GUIDED stopped the target
    assert abs(pos[2, 0] - rest) < 0.1 and abs(vel[2, 0]) < 0.05  # and back there at rest
    # setpoints without the feed-forward: the target runs at the plan's velocity whatever it did next
    plain, _, _ = frozen_prediction(braking, t)
    assert abs(plain[2, 0] - (p[1, 0] + v[1, 0] * (lead + stop - h))) < 0.1
    assert plain[2, 0] - pos[2, 0] == pytest.approx(1.25 * (lead + stop) ** 2, abs=0.1)  # ½·a·t² of it
    still = HeardPrediction(7, 1.0, h, p, np.tile([5.9, 0, 0], (4, 1)), 1.0)
    assert tube > DEGRADE.silent_reach_min_m
    pt_still = p[1, 0] - 5.9 * h + 5.9 * lead
    assert frozen_prediction(still, t, accel_ff=True)[0][1, 0] == pytest.approx(pt_still + 5.9 - pt_still * np.exp(-1.0 / tc))
    gp, _, _ = silent_prediction(braking, np.array([1.0 + 100.0]), accel_ff=True)
    np.testing.assert_allclose(gp[0, 0], v0 * DEGRADE.silent_settle_s - 2.5 * DEGRADE.silent_accel_s2, atol=1e-6)
    # a lost vehicle's pin: the end of the run from its measurement, and of the run from its
    # last setpoint, which is where the frozen run above ends
    ends, _ = silent_ends_enu_m([0, 0, 10], [v0, 0, 0], accel_enu_mps2=a)
    np.testing.assert_allclose(ends[2, 0], v0 * run - 1.25 * run ** 2 + (v0 - 2.5 * run) * tc, atol=1e-6)
    ends, _ = silent_ends_enu_m([0, 0, 10], [v0, 0, 0], accel_enu_mps2=a, target=(p[1] - v[1] * h, v[1]))
    assert ends.shape == (6, 3)
    np.testing.assert_allclose(ends[4, 0], v0 * (lead + stop) - 1.25 * (lead + stop) ** 2)  # back to rest ...
    np.testing.assert_allclose(ends[5, 0], p[1, 0] - v[1, 0] * h + v[1, 0] * stop - 1.25 * stop ** 2)  # ... from its target


def test_a_crashing_setpoint_loop_fails_the_agent_loudly():
    """A setpoint task that dies (here: a link stub that takes the wrong arguments) must not leave
    the vehicle flying its last setpoint while the agent publishes plans it no longer follows:
    the agent says so, holds the vehicle and reports itself failed."""
    msgs: list[dict] = []
    agent = _lone_agent(msgs.append)
    held: list[bool] = []
    real_hold = agent.link.hold

    async def broken(p, v):  # the old two-argument stub: TypeError once a setpoint goes out
        return None

    async def hold():
        held.append(True)
        await real_hold()

    agent.link.setpoint = broken  # type: ignore[method-assign]
    agent.link.hold = hold  # type: ignore[method-assign]

    async def fly() -> None:  # take off; the first setpoint of the forming phase crashes the loop
        q: asyncio.Queue = asyncio.Queue()
        task = asyncio.create_task(agent.run(q))
        q.put_nowait({"type": "takeoff", "slot_enu_m": [0.0, 0.0, 5.0]})
        for _ in range(2000):
            if agent.phase == "failed":
                break
            await asyncio.sleep(0.01)
        q.put_nowait({"type": "stop"})
        await task

    asyncio.run(asyncio.wait_for(fly(), 30))
    assert held and any(m["type"] == "phase" and m["phase"] == "forming" for m in msgs)
    failed = [m for m in msgs if m["type"] == "phase" and m["phase"] == "failed"]
    assert failed and "setpoint loop crashed: TypeError" in failed[0]["detail"]
    assert any(m["type"] == "event" and m["level"] == "error" and "setpoint loop crashed" in m["text"] for m in msgs)


def test_after_a_stall_the_agent_holds_the_stale_plan_and_plans_from_live_telemetry():
    """A stall of the agent's process (here: its event loop blocked 0.5 s wall, 5 s of mission
    time at speedup 10). Meanwhile the vehicle flew its last setpoint on and the plan became
    history: no setpoint of that plan goes out after the stall (it would pull the vehicle back),
    and the next step waits until the telemetry queued meanwhile has drained
    (``AgentLink.caught_up``), then plans from the measurement, with the stray out of the tube."""
    msgs: list[dict] = []
    agent = _lone_agent(msgs.append)
    link = agent.link
    sent: list[object] = []  # the plan each setpoint came from
    real_setpoint = link.setpoint

    async def recording(p, v, a=None):
        sent.append(agent.plan)
        await real_setpoint(p, v, a)

    link.setpoint = recording
    live = {"ok": True, "asked_while_queued": 0}

    def caught_up() -> bool:
        live["asked_while_queued"] += int(not live["ok"])
        return live["ok"]

    link.caught_up = caught_up
    marks: dict[str, object] = {}

    async def stall_mid_flight() -> bool:
        steps = [m for m in msgs if m.get("type") == "step"]
        if len(steps) >= 5 and "stalled_plan" not in marks:
            marks["stalled_plan"] = agent.plan
            marks["steps_before"] = len(steps)
            live["ok"] = False
            time.sleep(0.5)  # the whole loop stops: no step, no setpoint, no telemetry
            marks["sent_before"] = len(sent)
            asyncio.get_running_loop().call_later(0.2, lambda: live.update(ok=True))
        return False

    def until() -> bool:
        asyncio.ensure_future(stall_mid_flight())
        after = [m for m in msgs if m.get("type") == "step"][marks.get("steps_before", 10 ** 9):]
        return len(after) >= 3

    asyncio.run(_take_off_then_fly(agent, until))
    steps = [m for m in msgs if m.get("type") == "step"]
    first = steps[marks["steps_before"]]
    assert first["stalled"] and first["x0_source"] == "measured" and first["missed_steps"] > 0
    assert first["tube_m"] < 0.3, first["tube_m"]  # the stray stayed out of it
    assert live["asked_while_queued"] > 0  # it waited for the telemetry to catch up
    stale = [p for p in sent[marks["sent_before"]:] if p is marks["stalled_plan"]]
    assert not stale, f"{len(stale)} setpoints of the stale plan after the stall"
    assert len(sent) > marks["sent_before"]  # ... and the new plan's setpoints went out


def test_the_live_planner_has_a_floor_below_every_goal():
    """Live, the planner never plans below ``LIVE.floor_m`` (2 m), nor above 0.5 m below the
    lowest goal: at z = 0 a vehicle on a shifted plan came down to the ground and sat there."""
    from core.config import LIVE
    from core.tick import live_dmpc_config

    base = DmpcConfig()
    high = [np.array([[0.0, 0.0, 10.0], [5.0, 0.0, 6.0]])]
    assert live_dmpc_config(base, high).workspace_min_enu_m[2] == LIVE.floor_m == 2.0
    low = high + [np.array([[0.0, 0.0, 1.5], [5.0, 0.0, 3.0]])]
    assert live_dmpc_config(base, low).workspace_min_enu_m[2] == pytest.approx(1.0)
    ground = [np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])]  # homes (RTL)
    assert live_dmpc_config(base, ground).workspace_min_enu_m[2] == base.workspace_min_enu_m[2]
    assert live_dmpc_config(base, high).workspace_min_enu_m[:2] == base.workspace_min_enu_m[:2]


def test_the_live_planner_brakes_vertically_as_arducopter_does():
    """Live, the vehicle-flies-its-plan planner bounds |a_z| by WPNAV_ACCEL_Z and leads its
    floor by ``LIVE.floor_lead_s`` (real SITL at 4 m: a copter to 0.8 m above the ground
    without them); an autopilot model's planner keeps its own; a base that sets them keeps its
    values; a slowed fleet plans min(a_z, a·s²): in slow motion it dodges vertically as
    horizontally, as far as the autopilot can fly."""
    from core.autopilot import prior_model
    from core.config import LIVE
    from core.tick import dilated_config, live_dmpc_config

    goals = [np.array([[0.0, 0.0, 4.0], [5.0, 0.0, 4.0]])]
    live = live_dmpc_config(DmpcConfig(), goals)
    assert live.floor_lead_s == LIVE.floor_lead_s > 0 and live.accel_max_z_mps2 == LIVE.accel_max_z_mps2 == 1.0
    assert live.accel_axes_mps2().tolist() == [DmpcConfig().accel_max_mps2] * 2 + [1.0]
    model = live_dmpc_config(DmpcConfig(autopilot=prior_model()), goals)
    assert model.floor_lead_s == 0.0 and model.accel_max_z_mps2 is None
    own = live_dmpc_config(DmpcConfig(floor_lead_s=0.3, accel_max_z_mps2=2.0), goals)
    assert (own.floor_lead_s, own.accel_max_z_mps2) == (0.3, 2.0)
    slowed = dilated_config(live, None, 0.5)  # a·s² = 0.625: the vertical bound is a·s² too
    assert slowed.accel_max_z_mps2 == pytest.approx(live.accel_max_mps2 / 4) == slowed.accel_max_mps2
    assert slowed.accel_axes_mps2().tolist() == pytest.approx([live.accel_max_mps2 / 4] * 3)
    gently = dilated_config(live, None, 0.8)  # a·s² = 1.6: WPNAV_ACCEL_Z still bounds it
    assert gently.accel_max_z_mps2 == pytest.approx(1.0) and gently.accel_max_mps2 == pytest.approx(1.6)
    assert dilated_config(live, None, 0.5, dilate=False).accel_max_z_mps2 == 1.0


@pytest.mark.parametrize("ticks", [5, 12])
def test_a_frozen_neighbour_planning_with_the_autopilot_model_runs_on_after_its_setpoint(ticks):
    """With an autopilot model a vehicle publishes its own predicted flight, which lags the
    setpoints its agent streams (0.6–1.0 m while it speeds up). When its computer freezes, its
    target runs on from the setpoint (GUIDED, until GUID_TIMEOUT), not from where the vehicle
    is: the prediction carries that setpoint, and the frozen run starts from it. An embedded
    copter frozen 0.11 s after its tick (mid-acceleration and at cruise): over the next 1.2 s it
    stays within 0.4 m of the frozen run, which had been 0.5–0.9 m off without the setpoint (40
    vehicles, an agent process stopped 3 s: 0.22 m)."""
    from core.autopilot import prior_model
    from core.tick import ControlTick, TickConfig, frozen_prediction
    from sitl.builtin.model import ArduCopterModel

    model = prior_model()
    copter = ArduCopterModel(params={"GUID_TIMEOUT": 1.0})
    pos, vel = copter.reset(np.array([[0.0, 0.0, 10.0]]))
    tick = ControlTick(0, TickConfig(dmpc=DmpcConfig(autopilot=model)))
    goal = np.array([25.0, 4.0, 13.0])
    t = 0.0
    for k in range(ticks + 1):
        out = tick.step(t, pos[0], vel[0], goal)
        flight = copter.fly(t, out.h_s if k < ticks else 0.11, [out.plan])  # the last: frozen 0.11 s on
        pos, vel = flight.end_pos_enu_m, flight.end_vel_enu_mps
        t += out.h_s
    np.testing.assert_allclose(out.setpoint_pos_enu_m, out.plan.knots_pos_enu_m[0])
    np.testing.assert_allclose(out.setpoint_vel_enu_mps, out.plan.knots_vel_enu_mps[0])
    assert np.linalg.norm(out.setpoint_pos_enu_m - out.published_pos_enu_m[0]) > 0.4  # the lag
    truth = [copter.truth()[0].copy()]
    for _ in range(120):  # no setpoint any more
        copter.vehicles[0].step()
        truth.append(copter.truth()[0].copy())
    times = out.t_s + 0.11 + 0.01 * np.arange(121)
    heard = HeardPrediction(0, out.t_s, out.h_s, out.published_pos_enu_m, out.published_vel_enu_mps, out.t_s, out.tube_m,
                            setpoint_pos_enu_m=out.setpoint_pos_enu_m, setpoint_vel_enu_mps=out.setpoint_vel_enu_mps)
    err = np.linalg.norm(frozen_prediction(heard, times)[0] - np.array(truth), axis=1).max()
    blind = dataclasses.replace(heard, setpoint_pos_enu_m=None, setpoint_vel_enu_mps=None)
    err_blind = np.linalg.norm(frozen_prediction(blind, times)[0] - np.array(truth), axis=1).max()
    assert err < 0.4 and err < 0.5 * err_blind, (err, err_blind)
    # without a model nothing more is published
    plain = ControlTick(1).step(0.0, np.array([0, 0, 10.0]), np.zeros(3), goal)
    assert plain.setpoint_pos_enu_m is None and plain.setpoint_vel_enu_mps is None


@pytest.mark.parametrize("speed_mps, freeze_after_s, turn_mps, climb_mps", [
    (4.4, 0.1, 0.0, 0.0), (2.5, 0.0, 1.25, 0.0), (5.0, 0.19, 0.0, 1.5)])
def test_a_frozen_neighbours_predicted_flight_is_what_an_embedded_copter_flies(speed_mps, freeze_after_s, turn_mps,
                                                                                climb_mps):
    """An embedded copter flies a plan (setpoints lead_s ahead, 10 Hz), its agent publishing at
    each 0.2 s tick; its computer freezes ``freeze_after_s`` after a tick. Over the next 8 s it
    runs on, brakes past where GUIDED stopped its target and flies back there; the frozen
    prediction from the last published prediction stays within its tube all the way (the
    settling model it replaces parked it 7.5 m beyond where it came to rest)."""
    from core.tick import Plan, frozen_prediction
    from sitl.builtin.model import ArduCopterModel

    copter = ArduCopterModel(lead_s=LIVE.setpoint_lead_s, params={"GUID_TIMEOUT": LIVE.guid_timeout_s})
    copter.reset(np.array([[0.0, 0.0, 5.0]]))
    h, n = 0.2, 60
    t = h * np.arange(n + 1)
    ramp = np.minimum(t / (speed_mps / 2.0), 1.0)  # up to speed at 2 m/s²
    vel = np.stack([speed_mps * ramp, turn_mps * ramp, climb_mps * ramp], axis=1)
    acc = np.diff(vel, axis=0) / h
    knots = np.empty((n + 1, 3))
    knots[0] = [0.0, 0.0, 5.0]
    for k in range(n):
        knots[k + 1] = knots[k] + vel[k] * h + 0.5 * acc[k] * h * h
    plan = Plan(0.0, h, knots[0], vel[0], acc, knots, vel)
    t_s = 0.0
    while t_s < 4.0 - 1e-9:
        flight = copter.fly(t_s, h, [plan])
        t_s += h
    p0, v0 = flight.end_pos_enu_m[0], flight.end_vel_enu_mps[0]
    pub_p = np.array([plan.sample(t_s + k * h)[0] for k in range(16)])
    pub_v = np.array([plan.sample(t_s + k * h)[1] for k in range(16)])
    pub_p[0], pub_v[0] = p0, v0  # sample 0 measured, then the plan
    heard = HeardPrediction(0, t_s, h, pub_p, pub_v, t_s)
    if freeze_after_s > 0:
        copter.fly(t_s, freeze_after_s, [plan])
    times, truth = [], []
    t_f = t_s + freeze_after_s
    for k in range(800):  # frozen: no setpoint any more
        copter.vehicles[0].step()
        times.append(t_f + 0.01 * (k + 1))
        truth.append(copter.truth()[0].copy())
    truth = np.array(truth)
    pos, _, tube = frozen_prediction(heard, np.array(times))
    err = np.linalg.norm(pos - truth, axis=1)
    assert err.max() <= tube, (err.max(), tube)
    along = (truth - truth[0]) @ (vel[-1] / np.linalg.norm(vel[-1]))
    back = along.max() - along[-1]
    assert back > 0.5 * speed_mps ** 2 / 2.5  # it flew back ...
    assert err[-1] < DEGRADE.frozen_stop_spread_s * float(np.linalg.norm(vel[-1])) + 0.1  # ... to where it was predicted to rest


def test_a_silent_neighbour_that_published_its_setpoint_settles_from_it():
    from core.tick import silent_prediction

    p = np.array([[0.0, 0, 10], [0.6, 0, 10], [1.4, 0, 10]])
    v = np.array([[2.0, 0, 0], [3.0, 0, 0], [3.5, 0, 0]])
    heard = HeardPrediction(3, 1.0, 0.2, p, v, 1.0, setpoint_pos_enu_m=np.array([0.8, 0.0, 10.0]),
                            setpoint_vel_enu_mps=np.array([3.0, 0.0, 0.0]))
    far = silent_prediction(heard, np.array([1.0, 100.0]))[0][1]
    np.testing.assert_allclose(far, [0.8 + 3.0 * DEGRADE.silent_settle_s, 0.0, 10.0], atol=1e-6)
    near = silent_prediction(dataclasses.replace(heard, setpoint_pos_enu_m=None, setpoint_vel_enu_mps=None),
                             np.array([1.0, 100.0]))[0][1]
    np.testing.assert_allclose(near, [2.0 * DEGRADE.silent_settle_s, 0.0, 10.0], atol=1e-6)
    # a contingency (heard on time) and a co-frozen run take the setpoint's line too
    from core.tick import neighbour_views

    (view,) = neighbour_views([heard], 1.0, horizon_k=2, h_s=0.2, stale_after_s=0.6)
    line = view.pred.frozen_line(np.array([1.0, 1.5]), 1.0)
    np.testing.assert_allclose(line[0], p[0])
    np.testing.assert_allclose(line[1], [0.8 + 1.5 + (0.0 - 0.8) * np.exp(-0.5), 0, 10])

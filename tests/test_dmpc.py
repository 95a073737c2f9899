"""DMPC planner (core/dmpc*.py), offline simulation and scenarios (issue 3)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from core.dmpc import (
    CONTINGENCY_ID_BASE,
    DmpcConfig,
    DmpcPlanner,
    MpcStep,
    NeighbourPrediction,
    _QpTemplate,
    _cached_prediction,
    brake_is_safer,
    constraint_normal,
    resample_prediction,
    scaled_norm,
)
from core.dmpc_model import build_prediction, rollout
from core.errors import ConfigError
from core.offline import OfflineConfig, simulate
from core.scenarios import Scenario, get_scenario, random_transition, swap4
from gcs.catalog import library

RNG = np.random.default_rng(1234)


# -- model and QP matrices ---------------------------------------------------------------------


@pytest.mark.parametrize("h_s,k", [(0.2, 15), (0.1, 7)])
def test_prediction_matrices_match_direct_rollout(h_s: float, k: int) -> None:
    pm = build_prediction(h_s, k)
    for _ in range(5):
        p0, v0 = RNG.normal(size=3) * 10, RNG.normal(size=3)
        acc = RNG.uniform(-2.5, 2.5, size=(k, 3))
        d_ref, v_ref = rollout(h_s, p0, v0, acc)
        x0 = np.concatenate([p0, v0])
        np.testing.assert_allclose((pm.a0 @ x0 + pm.lam @ acc.ravel()).reshape(k, 3), d_ref, atol=1e-10)
        np.testing.assert_allclose((pm.b0 @ x0 + pm.lam_v @ acc.ravel()).reshape(k, 3), v_ref, atol=1e-10)


def _direct_cost(cfg: DmpcConfig, x0: np.ndarray, goal: np.ndarray, u_last: np.ndarray, acc: np.ndarray) -> float:
    """Eqs. (28)-(33) summed term by term from a rollout (squared norms)."""
    d, _ = rollout(cfg.h_s, x0[:3], x0[3:], acc)
    k = cfg.horizon_k
    j_e = cfg.q_weight * sum(float(np.sum((d[i] - goal) ** 2)) for i in range(k - cfg.kappa, k))
    j_c = cfg.r_weight * float(np.sum(acc**2))
    prev = np.vstack([u_last, acc[:-1]])
    j_d = cfg.s_weight * float(np.sum((acc - prev) ** 2))
    return j_e + j_c + j_d


def test_qp_cost_equals_direct_cost_up_to_a_constant() -> None:
    cfg = DmpcConfig()
    qp = _QpTemplate.get(cfg)
    pm = _cached_prediction(cfg)
    x0 = np.array([1.0, -2.0, 10.0, 0.5, 0.2, -0.1])
    goal = np.array([20.0, 5.0, 12.0])
    u_last = np.array([0.3, -0.2, 0.1])
    c = qp.linear_cost(pm, x0, goal, u_last)

    def qp_cost(u: np.ndarray) -> float:
        return 0.5 * float(u @ qp.p_u @ u) + float(c @ u)

    u0 = np.zeros(3 * cfg.horizon_k)
    offset = _direct_cost(cfg, x0, goal, u_last, u0.reshape(-1, 3)) - qp_cost(u0)
    for _ in range(5):
        acc = RNG.uniform(-2.5, 2.5, size=(cfg.horizon_k, 3))
        assert qp_cost(acc.ravel()) + offset == pytest.approx(_direct_cost(cfg, x0, goal, u_last, acc), rel=1e-9)


# -- single vehicle ---------------------------------------------------------------------------------


def _fly(planner: DmpcPlanner, pos, vel, goal, steps: int, neighbours=()):
    cfg = planner.config
    pos, vel = np.asarray(pos, float), np.asarray(vel, float)
    hist = []
    for s in range(steps):
        r = planner.step(s * cfg.h_s, pos, vel, goal, neighbours)
        a = r.accel_enu_mps2[0]
        pos = pos + cfg.h_s * vel + 0.5 * cfg.h_s**2 * a
        vel = vel + cfg.h_s * a
        hist.append((r, pos.copy(), vel.copy()))
    return hist


def test_single_vehicle_arrives_within_all_limits() -> None:
    cfg = DmpcConfig()
    hist = _fly(DmpcPlanner(0, cfg), [0, 0, 10], [0, 0, 0], [60.0, 40.0, 25.0], 250)
    vel = np.array([v for _, _, v in hist])
    acc = np.array([r.accel_enu_mps2[0] for r, _, _ in hist])
    assert all(r.status == "solved" for r, _, _ in hist)
    assert np.linalg.norm(vel[:, :2], axis=1).max() <= cfg.vel_max_xy_mps + 1e-6
    assert vel[:, 2].max() <= cfg.vel_max_up_mps + 1e-5  # PIQP's accuracy with the jerk rows
    assert np.abs(acc).max() <= cfg.accel_max_mps2 + 1e-9
    assert np.linalg.norm(hist[-1][1] - [60.0, 40.0, 25.0]) < 0.1
    # the horizontal speed limit is actually reached (the polygon is not overly conservative)
    assert np.linalg.norm(vel[:, :2], axis=1).max() > 0.9 * cfg.vel_max_xy_mps
    # descent limit
    hist = _fly(DmpcPlanner(1, cfg), [0, 0, 30], [0, 0, 0], [0, 0, 10.0], 120)
    assert min(v[2] for _, _, v in hist) >= -cfg.vel_max_down_mps - 1e-5


def test_measured_velocity_beyond_limits_stays_feasible() -> None:
    """A live vehicle overshooting its speed limits must not make the QP infeasible."""
    p = DmpcPlanner(0, DmpcConfig())
    r = p.step(0.0, [0, 0, 20], [7.0, 0.0, -3.0], [100, 0, 20], [])
    assert r.status == "solved"
    assert r.pred_vel_enu_mps[-1, 0] <= 5.0 + 1e-6 and r.pred_vel_enu_mps[-1, 2] >= -1.5 - 1e-6


def _failing_solver(monkeypatch, planner: DmpcPlanner) -> None:
    """Every QP of ``planner`` fails as PIQP reports an infeasible one (the box alone no longer
    makes a QP infeasible: on a failure its rows give way to the brake and it is solved again)."""
    def failed(qp, c_u, *args, **kwargs):
        return "failed", np.zeros(qp.n_u), np.zeros(0), 0, "PIQP_PRIMAL_INFEASIBLE", 0.1

    monkeypatch.setattr(planner, "_solve", failed)


def test_a_vehicle_that_cannot_stop_before_the_wall_is_planned_along_the_brake() -> None:
    """0.5 m from the workspace wall at 5 m/s it cannot stop (5 m at 2.5 m/s²): the QP the box
    makes infeasible is solved again with the box's rows given way, knot by knot, to braking at
    once, and the plan goes no farther than the brake. (The fallback shifted the last plan on: on
    real SITL three shifted plans took a copter 1.2 m through the 2 m floor.)"""
    for jerk in (None, 5.0):
        cfg = DmpcConfig(workspace_max_enu_m=(100.0, 100.0, 100.0), jerk_max_mps3=jerk)
        p = DmpcPlanner(0, cfg)
        r = p.step(0.0, [99.5, 0, 10], [5.0, 0, 0], [50, 0, 10], [])
        assert r.solved and r.fallback_count == 0, r.status
        u = p._qp.brake_inputs(np.array([5.0, 0.0, 0.0])).reshape(cfg.horizon_k, 3)[:, 0]
        x, v, x_b = 99.5, 5.0, []
        for a in u:
            x, v = x + v * cfg.h_s + 0.5 * a * cfg.h_s ** 2, v + a * cfg.h_s
            x_b.append(x)
        assert np.all(r.pred_pos_enu_m[:, 0] <= np.array(x_b) + 0.05 + 1e-6), (r.pred_pos_enu_m[:, 0], x_b)
        assert r.pred_vel_enu_mps[:, 0].min() <= 0.05  # it stopped (and turned back to its goal)


def test_infeasible_qp_falls_back_and_is_reported(monkeypatch) -> None:
    # the paper's planner (no jerk bound: its brake is at full deceleration from the first input)
    cfg = DmpcConfig(jerk_max_mps3=None)
    p = DmpcPlanner(0, cfg)
    _failing_solver(monkeypatch, p)
    r1 = p.step(0.0, [50.0, 0, 10], [5.0, 0, 0], [90, 0, 10], [])
    assert r1.status == "fallback-brake" and "INFEASIBLE" in r1.solver_status and r1.fallback_count == 1
    np.testing.assert_allclose(r1.accel_enu_mps2[0], [-2.5, 0, 0])  # braking plan
    r2 = p.step(0.2, [51.0, 0, 10], [4.5, 0, 0], [90, 0, 10], [])
    assert r2.status == "fallback-shift" and r2.fallback_count == 2
    np.testing.assert_allclose(r2.accel_enu_mps2[:-1], r1.accel_enu_mps2[1:])  # previous plan, shifted
    assert not r2.solved
    # once the QP solves again, so does the planner
    monkeypatch.undo()
    r3 = p.step(0.4, [52.0, 0, 10], [4.0, 0, 0], [90, 0, 10], [])
    assert r3.solved


def test_a_jerk_limited_planner_brakes_at_its_jerk_bound(monkeypatch) -> None:
    """With ``jerk_max_mps3`` the fallback's brake ramps its deceleration at the bound (x gets
    1/√2 of it: ArduCopter limits the horizontal jerk as a vector) up to 2.5 m/s², then eases off
    so that the vehicle comes to rest."""
    cfg = DmpcConfig(jerk_max_mps3=5.0)
    failing = DmpcPlanner(0, cfg)
    _failing_solver(monkeypatch, failing)
    r1 = failing.step(0.0, [50.0, 0, 10], [5.0, 0, 0], [90, 0, 10], [])
    assert r1.status == "fallback-brake"
    jx = cfg.jerk_max_mps3 * cfg.h_s * np.sqrt(0.5)
    np.testing.assert_allclose(r1.accel_enu_mps2[:3, 0], [-jx, -2 * jx, -3 * jx])
    assert r1.accel_enu_mps2[:, 0].min() == pytest.approx(-2.5) and abs(r1.pred_vel_enu_mps[-1, 0]) < 0.1
    assert np.all(np.abs(np.diff(r1.accel_enu_mps2[:, 0])) <= jx + 1e-9)
    # and a planned flight keeps every input change within it
    hist = _fly(DmpcPlanner(1, cfg), [0, 0, 10], [0, 0, 0], [40.0, -20.0, 20.0], 120)
    acc = np.array([r.accel_enu_mps2[0] for r, _, _ in hist])
    step = cfg.jerk_max_mps3 * cfg.h_s * np.array([np.sqrt(0.5), np.sqrt(0.5), 1.0])
    assert np.all(np.abs(np.diff(acc, axis=0)) <= step + 1e-4) and np.abs(acc[0]).max() <= step.max() + 1e-4
    assert np.linalg.norm(hist[-1][1] - [40.0, -20.0, 20.0]) < 0.1


def test_a_jerk_limited_planner_that_cannot_swerve_in_time_plans_without_the_jerk_rows() -> None:
    """Jerk release: a neighbour appears head-on 8 m ahead (closing at 7.5 m/s). Within the
    jerk bound the plan cannot keep r_plan (slack −0.56 m); planned as the paper's planner
    plans, it can, and that plan is taken and marked. With room to swerve, no release. (Off by
    default: DmpcConfig.jerk_release_slack_m.)"""
    cfg = DmpcConfig(jerk_max_mps3=5.0, jerk_release_slack_m=0.05)
    k = np.arange(cfg.horizon_k + 1)[:, None]

    def second_step(planner: DmpcPlanner, dist_m: float) -> MpcStep:
        r = planner.step(0.0, [0.0, 0, 10], [4.5, 0, 0], [100, 0, 10], [])
        nb = NeighbourPrediction(1, 0.2, np.array([dist_m, 0.0, 10.0]) + k * 0.2 * np.array([-3.0, 0, 0]),
                                 np.tile([-3.0, 0, 0], (cfg.horizon_k + 1, 1)), cfg.h_s)
        return planner.step(0.2, r.pred_pos_enu_m[0], r.pred_vel_enu_mps[0], [100, 0, 10], [nb])

    held = second_step(DmpcPlanner(0, dataclasses.replace(cfg, jerk_release_slack_m=None)), 8.0)
    released = second_step(DmpcPlanner(0, cfg), 8.0)
    assert not held.jerk_released and min(held.slack) < -cfg.jerk_release_slack_m
    assert released.jerk_released and released.solved and sum(released.slack) > sum(held.slack) + 0.1
    roomy = second_step(DmpcPlanner(0, cfg), 14.0)
    assert not roomy.jerk_released and min(roomy.slack) > -1e-6
    # the paper's planner never releases (it has no jerk rows)
    assert not second_step(DmpcPlanner(0, dataclasses.replace(cfg, jerk_max_mps3=None)), 8.0).jerk_released


def test_a_neighbour_marked_every_step_is_kept_off_at_every_step_it_conflicts() -> None:
    """A stale neighbour's moving obstacle (``every_step``, core.tick.neighbour_views) passing at
    3 m/s, 0.5 m off a hovering vehicle: one row at its first violation (the default for live
    neighbours, who re-plan too) leaves the plan's later steps inside it (0.6 m); a row at every
    violating step keeps the whole plan at r_plan."""
    cfg = DmpcConfig()
    k = np.arange(cfg.horizon_k)[:, None]
    obs = np.array([-6.0, 0.5, 10.0]) + k * 0.2 * np.array([3.0, 0.0, 0.0])
    dmin = {}
    for every in (False, True):
        nb = NeighbourPrediction(10001, 0.2, obs, np.tile([3.0, 0, 0], (cfg.horizon_k, 1)), 0.2, every_step=every)
        r = DmpcPlanner(0, cfg).step(0.0, [0, 0, 10], [0, 0, 0], [0, 0, 10], [nb])
        assert r.solved and (len(r.constraint_steps) > 1) == every
        dmin[every] = float(np.linalg.norm(r.pred_pos_enu_m - obs, axis=1).min())
    assert dmin[False] < 1.0 and dmin[True] >= cfg.r_plan_m - 0.01, dmin


def _without_and_with_a_second_row(nb: NeighbourPrediction, vel0, goal, tube_m: float) -> dict[int, MpcStep]:
    """One step from (0, 0, 10) at ``vel0`` with ``unfixable_steps`` 0 (no second row) and 2."""
    out = {}
    for n in (0, 2):
        r = DmpcPlanner(0, DmpcConfig(unfixable_steps=n, right_hand_rad=0.0)).step(
            0.0, [0, 0, 10], vel0, goal, [nb], own_tube_m=tube_m)
        assert r.solved
        out[n] = r
    return out


def test_a_neighbour_violated_at_the_first_steps_is_also_kept_off_at_its_closest_approach() -> None:
    """A neighbour already inside r_plan at the first step (the tubes grew), parked 1.8 m beside
    the path 4.5 m ahead (1.5 s on): the row at its first violation cannot be kept and says nothing of later
    steps: with it alone the plan passed 2.6 m off; the second row, at the closest approach, kept
    it 3.4 m off (``DmpcConfig.unfixable_steps``)."""
    nb = NeighbourPrediction(4, 0.2, np.tile([4.5, 1.8, 10.0], (15, 1)), np.zeros((15, 3)), 0.2, tube_m=1.5)
    plans = _without_and_with_a_second_row(nb, [3.0, 0, 0], [30, 0, 10], 1.5)
    rows = {n: r.constraint_steps for n, r in plans.items()}
    dmin = {n: float(np.linalg.norm(r.pred_pos_enu_m - nb.pos_enu_m[0], axis=1).min()) for n, r in plans.items()}
    assert rows[0] == (0,) and rows[2][0] == 0 and len(rows[2]) == 2 and rows[2][1] > 0, rows
    assert dmin[2] > dmin[0] + 0.5, dmin


def test_a_neighbour_inside_its_radius_whose_prediction_parts_still_gets_a_row_later_on() -> None:
    """A neighbour 3 m off, inside the radius the tubes widened to, whose prediction already
    parts from this vehicle's (closest at step 0): one row at step 0 cannot be kept and says
    nothing of later steps, so the plan did nothing to open the gap. The second row, at the
    closest approach among the steps the inputs can move, does."""
    t = 0.2 * np.arange(15)[:, None]
    nb = NeighbourPrediction(4, 0.2, np.array([3.0, 0.0, 10.0]) + [0.3, 0.0, 0.0] * t,
                             np.tile([0.3, 0.0, 0.0], (15, 1)), 0.2, tube_m=0.9)
    plans = _without_and_with_a_second_row(nb, [0.0, 0, 0], [0, 0, 10], 0.9)
    rows = {n: r.constraint_steps for n, r in plans.items()}
    gap = {n: float(np.linalg.norm(r.pred_pos_enu_m[5] - nb.pos_enu_m[5])) for n, r in plans.items()}  # 1.2 s on
    assert rows[0] == (0,) and rows[2][0] == 0 and len(rows[2]) == 2 and rows[2][1] >= 2, rows
    assert gap[2] > gap[0] + 0.5, gap  # 4.19 m against 3.47 m


def test_a_neighbour_that_turns_away_is_also_kept_off_where_it_would_run_on_if_it_froze() -> None:
    """A neighbour coming at 3 m/s whose plan brakes to a stop 2.7 m short of a hovering vehicle:
    its plan alone needs nothing, but if its computer froze now ArduCopter would run its target
    on at 3 m/s to 1.5 m off within 1 s. With the contingency rows (``contingency_s``) the
    hovering vehicle backs off to r_min + ``contingency_margin_m`` of that run, as far as 1 s of
    jerk-limited flight allows; without them it stays."""
    t = 0.2 * np.arange(15)[:, None]
    stop = np.minimum(t, 1.2)
    pos = np.array([-4.5, 0.0, 10.0]) + np.array([1.0, 0, 0]) * (3.0 * stop - 1.25 * stop ** 2)
    vel = np.array([1.0, 0, 0]) * np.maximum(3.0 - 2.5 * t, 0.0)
    nb = NeighbourPrediction(7, 0.0, pos, vel, 0.2, contingency=True)
    line = np.array([-4.5, 0.0, 10.0]) + np.array([3.0, 0, 0]) * (0.2 * np.arange(1, 16))[:, None]
    dmin, ids = {}, {}
    for cs in (None, 1.0):
        cfg = DmpcConfig(contingency_s=cs)
        r = DmpcPlanner(0, cfg).step(0.0, [0, 0, 10], [0, 0, 0], [0, 0, 10], [nb])
        assert r.solved and r.safety == ""
        ids[cs] = r.active_constraints
        dmin[cs] = float(np.linalg.norm(r.pred_pos_enu_m[:5] - line[:5], axis=1).min())
    assert CONTINGENCY_ID_BASE + 7 not in ids[None] and CONTINGENCY_ID_BASE + 7 in ids[1.0], ids
    assert dmin[None] < 1.6 and dmin[1.0] > dmin[None] + 0.4, dmin


def test_the_safety_check_puts_r_min_before_the_widened_radii() -> None:
    """Hand cases of the safety check's choice (``brake_is_safer``): r_min first, then the
    radii widened by the tubes."""
    r_safe = np.array([3.5, 7.5])  # neighbour 0 with a small tube, neighbour 1 with a wide one
    inside = np.array([[2.0, 1.2], [4.0, 4.0]])  # the plan: 1.2 m from neighbour 0
    keeps = np.array([[2.0, 1.8], [3.6, 3.4]])  # braking: r_min kept, neighbour 1 closer
    # the widened clearances prefer the plan (−3.5 against −4.1): r_min decides
    assert brake_is_safer(inside, keeps, r_safe, 1.5)
    assert not brake_is_safer(inside, inside - 0.1, r_safe, 1.5)  # a brake deeper inside
    wide = np.array([[3.0, 3.0], [6.0, 6.0]])  # the plan keeps r_min, not r_safe
    assert brake_is_safer(wide, wide + 0.2, r_safe, 1.5)
    assert not brake_is_safer(wide, np.array([[3.4, 1.4], [7.0, 7.0]]), r_safe, 1.5)  # not by breaking r_min
    assert not brake_is_safer(wide + 5.0, wide + 6.0, r_safe, 1.5)  # nothing to brake for


def test_a_squeeze_between_wide_radii_brakes_rather_than_fly_into_a_neighbour() -> None:
    """A neighbour hovers 3 m ahead; one with a 4 m tube closes from 5 m behind at 3 m/s (the
    vehicle's own tube 2 m: as after a stall). No plan keeps the widened radii; the
    least-violation plan flew to 1.22 m of the one ahead, and the widened clearances alone kept
    it (that of the wide one is worse when braking). Braking keeps both beyond r_min."""
    t = 0.2 * np.arange(1, 16)[:, None]
    ahead = NeighbourPrediction(1, 0.2, np.tile([3.0, 0.0, 10.0], (15, 1)), np.zeros((15, 3)), 0.2)
    behind = NeighbourPrediction(2, 0.2, np.array([-5.0, 0.0, 10.0]) + [3.0, 0.0, 0.0] * t,
                                 np.tile([3.0, 0.0, 0.0], (15, 1)), 0.2, tube_m=4.0)
    r = DmpcPlanner(0, DmpcConfig()).step(0.0, [0, 0, 10], [2.0, 0, 0], [30, 0, 10], [ahead, behind], own_tube_m=2.0)
    assert r.safety == "brake"
    first = r.pred_pos_enu_m[:5]
    for nb in (ahead, behind):
        assert float(np.linalg.norm(first - nb.pos_enu_m[:5], axis=1).min()) > 1.5


def test_a_slowed_planner_still_brakes_at_the_vehicles_own_bounds() -> None:
    """A fleet slowed to s plans with a·s² and j·s³ (slow motion): at s = 0.3, 0.23 m/s². Its
    brakes (here the safety check's, for a neighbour hovering 3.5 m ahead of a vehicle still at
    2 m/s) use the vehicle's own bounds: it stops within a few metres, not after 9 m."""
    from core.tick import dilated_config

    base = DmpcConfig()
    slowed = dilated_config(base, None, 0.3)
    assert slowed.accel_max_mps2 < 0.25
    ahead = NeighbourPrediction(1, 0.0, np.tile([3.5, 0.0, 10.0], (15, 1)), np.zeros((15, 3)), slowed.h_s)
    planner = DmpcPlanner(0, base)
    planner.reconfigure(slowed)
    r = planner.step(0.0, [0, 0, 10], [2.0, 0, 0], [30, 0, 10], [ahead])
    assert r.safety == "brake", r
    assert float(np.abs(r.accel_enu_mps2).max()) > 4 * slowed.accel_max_mps2
    stop = int(np.argmax(np.linalg.norm(r.pred_vel_enu_mps, axis=1) < 0.05))
    assert stop > 0 and r.pred_pos_enu_m[stop, 0] < 2.0, r.pred_pos_enu_m[:, 0]
    assert float(np.linalg.norm(r.pred_pos_enu_m - ahead.pos_enu_m, axis=1).min()) > base.r_min_m


def test_solver_failure_never_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    p = DmpcPlanner(0, DmpcConfig())
    p.step(0.0, [0, 0, 10], [0, 0, 0], [10, 0, 10], [])

    class Broken:
        def update(self, **kw):  # noqa: ANN003
            raise RuntimeError("boom")

    p._solvers = {k: Broken() for k in p._solvers}  # noqa: SLF001 - inject a failing solver
    r = p.step(0.2, [0.1, 0, 10], [0.5, 0, 0], [10, 0, 10], [])
    assert r.status == "fallback-shift" and "boom" in r.solver_status


def test_malformed_state_is_an_input_error() -> None:
    with pytest.raises(ConfigError):
        DmpcPlanner(0).step(0.0, [math.nan, 0, 0], [0, 0, 0], [1, 1, 1], [])


# -- collision avoidance -------------------------------------------------------------------------


def test_constraint_normal_sign_and_homogeneity() -> None:
    scale = np.array([1.0, 1.0, 2.0])
    rel = np.array([1.0, 0.5, 1.2])  # own - neighbour
    g = constraint_normal(rel, scale, 2, 0.0)
    # Euler: g·rel = f(rel) (eq. (41) evaluated at the expansion point)
    assert g @ rel == pytest.approx(float(scaled_norm(rel, scale, 2)))
    # moving away from the neighbour increases the linearised distance, towards decreases it
    assert g @ (rel * 1.1) > g @ rel > g @ (rel * 0.9)
    # matches the numerical gradient of ||M^-1 d|| (eq. (38)), z scaled by c^-n
    eps = 1e-6
    num = np.array([(scaled_norm(rel + eps * e, scale, 2) - scaled_norm(rel - eps * e, scale, 2)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(g, num, rtol=1e-6)
    # conservative: any point on the safe side of the tangent plane is outside the scaled ball
    pts = RNG.normal(size=(2000, 3)) * 3
    r_plan = 1.85
    safe = pts @ g >= r_plan
    assert np.all(scaled_norm(pts[safe], scale, 2) >= r_plan - 1e-9)
    # rotated normal (right-hand rule) stays a tangent half-space for n = 2
    g_r = constraint_normal(rel, scale, 2, 0.3)
    safe = pts @ g_r >= r_plan
    assert np.all(scaled_norm(pts[safe], scale, 2) >= r_plan - 1e-9)
    # n = 4: still matches the numerical gradient
    g4 = constraint_normal(rel, scale, 4, 0.0)
    num4 = np.array([(scaled_norm(rel + eps * e, scale, 4) - scaled_norm(rel - eps * e, scale, 4)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(g4, num4, rtol=1e-5)


def test_planned_position_satisfies_the_collision_constraint() -> None:
    """A neighbour hovering on the straight path: the step adds a constraint at the first
    conflict step and the new plan is at least r_plan away there (right sign in the QP; the
    safety check off, which would brake: "first" leaves the other steps unconstrained)."""
    cfg = DmpcConfig(right_hand_rad=0.0, conflict_steps="first", safety_check=False)
    p = DmpcPlanner(0, cfg)
    p.step(0.0, [0, 0.3, 10], [4.0, 0, 0], [40, 0.3, 10], [])  # no neighbour yet: straight plan
    nb = NeighbourPrediction(7, 0.2, np.tile([8.0, 0.0, 10.0], (cfg.horizon_k, 1)), None, cfg.h_s)
    r = p.step(0.2, [0.8, 0.3, 10], [4.0, 0, 0], [40, 0.3, 10], [nb])
    assert r.solved and r.active_constraints == (7,)
    k = r.constraint_steps[0]
    assert k == r.conflict_step >= 0
    d = float(scaled_norm(r.pred_pos_enu_m[k] - np.array([8.0, 0.0, 10.0]), cfg.scale_m, 2))
    assert d >= cfg.r_plan_m - 1e-4
    assert all(s <= 0 for s in r.slack)
    # it dodges sideways (+y: the side it already was on), not through the neighbour
    assert r.pred_pos_enu_m[k, 1] > 0.3


def test_a_vehicle_closing_on_a_neighbour_keeps_room_to_brake_at_the_row() -> None:
    """With a closing lead L, the row of a pair closing at c keeps g·(Δp + L·Δv) at r_plan:
    the plan reaches the row's step farther out, by L times its closing speed there, and
    slower than the paper's row lets it (room to brake if the neighbour is not where it said)."""
    nb_pos = np.array([8.0, 0.0, 10.0])
    out = {}
    for lead in (0.0, 0.6):
        cfg = DmpcConfig(right_hand_rad=0.0, conflict_steps="first", safety_check=False, closing_lead_s=lead)
        p = DmpcPlanner(0, cfg)
        p.step(0.0, [0, 0.3, 10], [4.0, 0, 0], [40, 0.3, 10], [])
        nb = NeighbourPrediction(7, 0.2, np.tile(nb_pos, (cfg.horizon_k, 1)), None, cfg.h_s)
        r = p.step(0.2, [0.8, 0.3, 10], [4.0, 0, 0], [40, 0.3, 10], [nb])
        assert r.solved and r.active_constraints == (7,) and all(s <= 1e-6 for s in r.slack)
        k = r.constraint_steps[0]
        rel = r.pred_pos_enu_m[k] - nb_pos
        g = rel / np.linalg.norm(rel)  # c = 2 leaves a horizontal normal horizontal
        closing = float(-g @ r.pred_vel_enu_mps[k])
        out[lead] = (float(np.linalg.norm(rel)), closing, k)
        assert float(g @ rel) - lead * closing >= cfg.r_plan_m - 0.05
    (d0, c0, k0), (d1, c1, k1) = out[0.0], out[0.6]
    assert k0 == k1 and c0 > 0.5  # the paper's plan still closes at the row, fast
    assert d1 >= d0 + 0.3 and c1 < c0


def _plan_pair_in_lockstep(share: float, steps: int = 12) -> list[tuple[float, float]]:
    """Two vehicles head-on at 4 m/s, 12 m apart (0.3 m off axis), each planning every step
    from the other's previous plan (heard on time); per step from the second exchange on: the
    smallest scaled distance between the two *new* plans [m], and the larger row slack [m]."""
    cfg = DmpcConfig(collision_share=share, safety_check=False, contingency_s=None, co_freeze_s=None)
    planners = (DmpcPlanner(0, cfg), DmpcPlanner(1, cfg))
    state = [(np.array([0.0, 0.0, 10.0]), np.array([4.0, 0.0, 0.0])), (np.array([12.0, 0.3, 10.0]), np.array([-4.0, 0.0, 0.0]))]
    goals = (state[1][0].copy(), state[0][0].copy())
    last: list = [None, None]
    out = []
    for k in range(steps):
        new = []
        for i in (0, 1):
            other = last[1 - i]
            nbs = [] if other is None else [dataclasses.replace(other.prediction(), contingency=True)]
            new.append(planners[i].step(k * cfg.h_s, *state[i], goals[i], nbs))
        if k >= 2:
            gap = float(scaled_norm(new[0].pred_pos_enu_m - new[1].pred_pos_enu_m, cfg.scale_m, 2).min())
            out.append((gap, min(min(r.slack, default=0.0) for r in new)))
        last = new
        state = [(r.pred_pos_enu_m[0], r.pred_vel_enu_mps[0]) for r in new]
    return out


def test_shared_rows_keep_two_planning_vehicles_r_plan_apart() -> None:
    """Paper rows keep r_plan from the other's *previous* plan, so two vehicles that re-plan
    at once can close to 2·r_plan − θ: their new plans swing together and apart. With
    ``collision_share`` 0.5 each keeps its half from the plane between the previous plans,
    and the two new plans stay r_plan apart wherever the rows hold."""
    r_plan = DmpcConfig().r_plan_m
    paper = _plan_pair_in_lockstep(1.0)
    shared = _plan_pair_in_lockstep(0.5)
    assert min(g for g, _ in paper) < r_plan - 0.5  # the paper's plans swing inside each other
    assert all(s >= -1e-6 for _, s in shared)
    assert min(g for g, _ in shared) >= r_plan - 0.01


def test_rows_at_every_conflicting_step_keep_a_crossing_neighbour_off_the_whole_plan() -> None:
    """A neighbour crossing 6 m ahead at 4 m/s: the paper's one row (its first violating step)
    leaves the plan free to meet it two steps later; ``rows_every_step`` constrains each
    conflicting step and the plan keeps near r_plan along all of them."""
    pos = np.array([[6.0, -4.0 + 0.8 * k, 10.0] for k in range(15)])
    out = {}
    for every in (False, True):
        cfg = DmpcConfig(right_hand_rad=0.0, safety_check=False, rows_every_step=every, max_neighbour_slots=30,
                         contingency_s=None, co_freeze_s=None)
        p = DmpcPlanner(0, cfg)
        p.step(0.0, [0, 0, 10], [4.0, 0, 0], [40, 0, 10], [])
        nb = NeighbourPrediction(7, 0.2, pos, np.tile([0.0, 4.0, 0.0], (15, 1)), cfg.h_s)
        r = p.step(0.2, [0.8, 0, 10], [4.0, 0, 0], [40, 0, 10], [nb])
        assert r.solved and set(r.active_constraints) == {7}
        out[every] = (len(r.constraint_steps), float(scaled_norm(r.pred_pos_enu_m - pos, cfg.scale_m, 2).min()))
    assert out[False][0] == 1 and out[False][1] < 1.0
    assert out[True][0] >= 3 and out[True][1] >= DmpcConfig().r_plan_m - 0.4


def test_head_on_pair_passes_no_closer_than_r_min() -> None:
    sc = Scenario("head-on", [[0, 0, 10], [30, 0, 10]], [[30, 0, 10], [0, 0, 10]])
    res = simulate(sc, DmpcConfig(), OfflineConfig(max_time_s=40.0))
    assert res.collision_free and res.min_scaled_separation_m >= 1.5
    assert res.all_arrived and res.max_final_error_m <= 0.1
    assert res.infeasible_steps == 0
    # the check is on the continuous trajectory (0.01 s), not only at the 0.2 s steps
    assert np.diff(res.dense_times_s[:25]).max() <= 0.01 + 1e-9


def test_vertical_separation_uses_c_times_r_min() -> None:
    """Two vehicles stacked 2.5 m apart vertically violate r_min = 1.5 with c = 2 (needs 3 m)."""
    sc = Scenario("stack", [[0, 0, 10], [0, 0, 12.5]], [[0, 0, 10], [0, 0, 12.5]])
    res = simulate(sc, DmpcConfig(), OfflineConfig(max_time_s=2.0))
    assert res.start_min_scaled_separation_m == pytest.approx(1.25)
    assert not res.collision_free


# -- neighbour predictions -------------------------------------------------------------------------


def test_resampling_shifts_interpolates_extends_and_holds_stale() -> None:
    h = 0.2
    pos = np.array([[k * h * 2.0, 0.0, 10.0] for k in range(15)])  # 2 m/s east
    vel = np.tile([2.0, 0.0, 0.0], (15, 1))
    pred = NeighbourPrediction(3, 10.0, pos, vel, h)
    times = 10.1 + h * np.arange(1, 16)  # half a step off the sender's grid
    out, stale = resample_prediction(pred, times, h, 1.0, 10.1)
    assert not stale
    np.testing.assert_allclose(out[:, 0], 2.0 * (times - 10.0), atol=1e-12)  # interpolated + extended
    # before the first sample: extended backwards at constant velocity
    out, _ = resample_prediction(pred, np.array([9.9]), h, 1.0, 9.9)
    assert out[0, 0] == pytest.approx(-0.2)
    # stale: last sample at 12.8 s, now 20 s -> held still at its 19 s extrapolation
    out, stale = resample_prediction(pred, 20.0 + h * np.arange(1, 16), h, 1.0, 20.0)
    assert stale and np.allclose(out[:, 0], 2.0 * 9.0)
    # no velocity given: finite differences
    out, _ = resample_prediction(NeighbourPrediction(3, 10.0, pos), np.array([13.2]), h, 1.0, 13.2)
    assert out[0, 0] == pytest.approx(6.4)


def test_stale_neighbour_is_reported() -> None:
    cfg = DmpcConfig()
    nb = NeighbourPrediction(5, 0.0, np.tile([50.0, 50.0, 10.0], (cfg.horizon_k, 1)))
    r = DmpcPlanner(0, cfg).step(30.0, [0, 0, 10], [0, 0, 0], [1, 0, 10], [nb])
    assert r.stale_neighbours == (5,)


def test_neighbour_prediction_round_trip_and_validation() -> None:
    nb = NeighbourPrediction(2, 1.5, np.zeros((15, 3)), np.ones((15, 3)), 0.2)
    back = NeighbourPrediction.from_dict(json.loads(json.dumps(nb.to_dict())))
    assert back.vehicle_id == 2 and back.t0_s == 1.5 and np.array_equal(back.vel_enu_mps, nb.vel_enu_mps)
    with pytest.raises(ConfigError):
        NeighbourPrediction(1, 0.0, np.zeros((15, 2)))


def test_mpc_step_is_frozen_and_json_loggable() -> None:
    r = DmpcPlanner(0).step(0.0, [0, 0, 10], [0, 0, 0], [5, 5, 10], [])
    d = json.loads(json.dumps(r.to_dict()))
    assert d["status"] == "solved" and len(d["pred_pos_enu_m"]) == 15 and d["min_pred_sep_m"] is None
    assert d["t0_s"] == pytest.approx(0.2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.status = "x"  # type: ignore[misc]
    assert isinstance(r, MpcStep) and r.prediction().t0_s == r.t0_s


@pytest.mark.parametrize(
    "kw",
    [
        {"h_s": 0.0}, {"horizon_k": 1}, {"kappa": 16}, {"r_min_m": -1.0}, {"vel_polygon_sides": 5},
        {"solver": "osqp"}, {"qp_mode": "warm"}, {"conflict_steps": "everywhere"}, {"accel_max_mps2": math.inf},
        {"closing_lead_s": -0.5},
        {"collision_share": 0.0},
        {"collision_share": 1.5},
        {"workspace_min_enu_m": (0.0, 0.0, 10.0), "workspace_max_enu_m": (10.0, 10.0, 5.0)},
    ],
)
def test_config_validation(kw: dict) -> None:
    with pytest.raises(ConfigError):
        DmpcConfig(**kw)


def test_solver_variants_agree() -> None:
    """dense/sparse × update/rebuild give the same plan, with and without a constraint."""
    nb = NeighbourPrediction(1, 0.2, np.tile([6.0, 0.0, 10.0], (15, 1)), None, 0.2)
    plans = []
    for solver in ("dense", "sparse"):
        for mode in ("update", "rebuild"):
            p = DmpcPlanner(0, DmpcConfig(solver=solver, qp_mode=mode))
            r0 = p.step(0.0, [0, 0.2, 10], [3, 0, 0], [30, 0, 10], [])
            r1 = p.step(0.2, [0.6, 0.2, 10], [3, 0, 0], [30, 0, 10], [nb])
            assert r0.solved and r1.solved and r1.active_constraints == (1,)
            plans.append(np.concatenate([r0.accel_enu_mps2.ravel(), r1.accel_enu_mps2.ravel()]))
    for other in plans[1:]:
        np.testing.assert_allclose(other, plans[0], atol=2e-3)


# -- paper scenarios (reduced where long) -----------------------------------------------------------


def _assert_target(res) -> None:
    assert res.collision_free, f"min scaled separation {res.min_scaled_separation_m:.3f} m at {res.min_pair}"
    assert res.all_arrived and res.max_final_error_m <= 0.1
    assert res.arrival_time_s is not None
    assert res.infeasible_steps == 0


def test_swap4_paper_4_2() -> None:
    sc = swap4()
    assert sc.goal_enu_m[0].tolist() == [50.0, 50.0, 10.0]
    res = simulate(sc)
    _assert_target(res)
    # the diagonal vehicles actually deviate from the straight line (avoidance acts), as Fig. 9
    straight = np.linspace(sc.start_enu_m[0], sc.goal_enu_m[0], 50)
    dev = np.min(np.linalg.norm(res.pos_enu_m[:, 0, None, :] - straight[None], axis=2), axis=1).max()
    assert dev > 1.0


def test_m_to_a_paper_4_4() -> None:
    _assert_target(simulate(get_scenario("m-to-a", library=library())))


def test_n_to_a_compact_k_tight_2() -> None:
    # k_tight 2 is the paper's compact case (and the short one: ~40 s flown, ~2 s computed);
    # k_tight 10 (~190 s flown) is run by `gcs plan --scenario n-to-a` and the bench.
    _assert_target(simulate(get_scenario("n-to-a", library=library(), k_tight=2.0)))


def test_random_transition_13_vehicles() -> None:
    sc = random_transition(13, seed=3)
    d = np.linalg.norm((sc.start_enu_m[:, None] - sc.start_enu_m[None]) / [1, 1, 2], axis=2) + np.eye(13) * 99
    assert d.min() >= 3.0  # starts >= 2 r_min apart (scaled metric)
    _assert_target(simulate(sc, sim=OfflineConfig(max_time_s=60.0)))


def test_sparse_update_keeps_a_fixed_pattern(capfd: pytest.CaptureFixture[str]) -> None:
    """PIQP's sparse update() needs a fixed sparsity pattern while collision rows come and go
    (it used to print "G nonzeros mismatch" and could crash)."""
    res = simulate(swap4(), DmpcConfig(solver="sparse", qp_mode="update"))
    out = capfd.readouterr()
    assert "mismatch" not in out.out + out.err
    _assert_target(res)


@pytest.mark.parametrize("mode,expected", [("urgent", 2), ("closest", 10), ("first", 2)])
def test_conflict_step_choice(mode: str, expected: int) -> None:
    """Two conflict episodes with one neighbour: a real violation at step 2 and the closest
    approach at step 10. "urgent" (default) must constrain the early one."""
    cfg = DmpcConfig(conflict_steps=mode, right_hand_rad=0.0)
    p = DmpcPlanner(0, cfg)
    r0 = p.step(0.0, [0, 0, 10], [3.0, 0, 0], [100, 0, 10], [])
    own_prev = np.vstack([r0.pred_pos_enu_m[1:], r0.pred_pos_enu_m[-1] + cfg.h_s * r0.pred_vel_enu_mps[-1]])
    gap = np.full(cfg.horizon_k, 6.0)
    gap[2], gap[10] = 1.6, 0.5  # scaled distances; r_plan = 1.85
    nb = NeighbourPrediction(9, 0.4, own_prev + np.outer(gap, [0.0, 1.0, 0.0]), None, cfg.h_s)
    r1 = p.step(0.2, r0.pred_pos_enu_m[0], r0.pred_vel_enu_mps[0], [100, 0, 10], [nb])
    assert r1.active_constraints == (9,) and r1.constraint_steps == (expected,)


def test_resample_many_is_resample_batch_on_grids_of_their_own():
    """Live, each neighbour's prediction has its own t0: one vectorised pass must give what the
    one-by-one resample gives, inside, before, after and for stale predictions."""
    from core.dmpc import resample_batch, resample_many

    rng = np.random.default_rng(3)
    j_n, k = 30, 16
    t0 = rng.uniform(-2.0, 2.0, j_n)  # some stale at now = 2, some ahead of it
    h = rng.choice([0.2, 0.25], j_n)
    pos = rng.normal(size=(j_n, k, 3)) * 5
    vel = rng.normal(size=(j_n, k, 3))
    for now in (0.0, 2.0, 6.0):
        times = now + 0.2 * np.arange(1, 16)
        for v in (vel, None):
            got, stale = resample_many(t0, h, pos, v, times, 0.5, now)
            for j in range(j_n):
                want, st = resample_batch(t0[j], h[j], pos[j:j + 1], None if v is None else v[j:j + 1], times, 0.5, now)
                np.testing.assert_allclose(got[j], want[0], atol=1e-12)
                assert stale[j] == st
    assert stale.any() and not stale.all()


def test_a_co_frozen_neighbour_is_kept_apart_along_both_straight_runs():
    """Two agents of one process stall together: neither turns away, both targets run on
    straight from their last setpoints. Here the neighbour's plan turns back, so the usual rows
    see nothing, but the two straight runs cross 1.3 m apart 1.6 s ahead. Marked co-frozen, the
    plan's step 1 bends its own run away to r_min and beyond; unmarked it does not."""
    from core.dmpc import CO_FREEZE_ID_BASE

    cfg = DmpcConfig()
    h, kn = cfg.h_s, cfg.horizon_k
    w = np.array([0.0, 4.0, 0.0])
    pj0 = np.array([4.0 * (1.6 + h) + 1.3, -4.0 * 1.6, 10.0])
    pos = [pj0, pj0 + w * h]
    for _ in range(2, kn):
        pos.append(pos[-1] + np.array([0.0, -3.0, 0.0]) * h)  # its plan turns back
    vel = np.vstack([np.tile(w, (2, 1)), np.tile([0.0, -3.0, 0.0], (kn - 2, 1))])

    def straight_runs_min_m(co_frozen: bool) -> tuple[float, tuple[int, ...]]:
        nb = NeighbourPrediction(1, h, np.array(pos), vel, h, contingency=True, co_frozen=co_frozen)
        st = DmpcPlanner(0, cfg).step(0.0, [0.0, 0.0, 10.0], [4.0, 0.0, 0.0], [100.0, 0.0, 10.0], [nb])
        taus = np.linspace(0.0, cfg.co_freeze_s, 33)[:, None]
        mine = st.pred_pos_enu_m[0] + taus * st.pred_vel_enu_mps[0]
        theirs = nb.pos_enu_m[0] + taus * (nb.pos_enu_m[1] - nb.pos_enu_m[0]) / h
        return float(scaled_norm(mine - theirs, cfg.scale_m, cfg.norm_n).min()), st.active_constraints

    apart_m, rows = straight_runs_min_m(False)
    assert apart_m < cfg.r_min_m and not rows
    apart_m, rows = straight_runs_min_m(True)
    assert apart_m >= cfg.r_min_m and rows == (CO_FREEZE_ID_BASE + 1,)


def test_bounds_skip_the_brake_only_where_it_relaxes_nothing():
    """_QpTemplate.bounds skips the jerk-limited brake when its knots provably stay inside the
    velocity bounds (_brake_within_bounds): the rows must be those the brake would give, to the
    bit, on random states and inputs applied last; for the default and a slowed fleet's bounds."""
    import dataclasses

    from core.dmpc import _QpTemplate, _cached_prediction

    for cfg in (DmpcConfig(), dataclasses.replace(DmpcConfig(), vel_max_xy_mps=1.2, accel_max_mps2=0.4,
                                                  jerk_max_mps3=0.3)):
        qp = _QpTemplate(cfg)
        pm = _cached_prediction(cfg)
        rng = np.random.default_rng(5)
        skipped = ran = 0
        for _ in range(3000):
            x0 = np.concatenate([rng.uniform(-50, 50, 3), rng.uniform(-6, 6, 3) * rng.choice([0.05, 0.3, 1.0])])
            u_prev = rng.uniform(-3, 3, 3) * rng.choice([0.0, 0.3, 1.0])
            fast = qp.bounds(pm, x0, u_prev)
            skip = qp._brake_within_bounds(x0[3:], u_prev)
            qp._brake_within_bounds = lambda v, u: False  # type: ignore[method-assign]
            full = qp.bounds(pm, x0, u_prev)
            del qp._brake_within_bounds
            assert fast[2] == full[2] and np.array_equal(fast[0], full[0]) and np.array_equal(fast[1], full[1])
            skipped += skip
            ran += not skip
        assert skipped > 300 and ran > 300  # both branches taken


def test_the_brake_cut_short_gives_the_bounds_of_the_whole_brake():
    """_QpTemplate.bounds runs the jerk-limited brake only as far as it can relax a bound
    (_brake_knot_velocities): its velocity rows must be, to the bit, those of the whole brake
    (brake_inputs, integrated), on random states and inputs applied last; and the brake must
    indeed be cut short on most of them."""
    import dataclasses

    from core.dmpc import _QpTemplate

    for cfg in (DmpcConfig(), dataclasses.replace(DmpcConfig(), vel_max_xy_mps=1.2, accel_max_mps2=0.4,
                                                  jerk_max_mps3=0.3)):
        qp = _QpTemplate(cfg)
        rng = np.random.default_rng(11)
        cut = 0
        for _ in range(3000):
            v0 = rng.uniform(-7, 7, 3) * rng.choice([0.05, 0.3, 1.0, 1.3])
            u_prev = rng.uniform(-3, 3, 3) * rng.choice([0.0, 0.3, 1.0])
            whole = v0 + cfg.h_s * np.cumsum(qp.brake_inputs(v0, u_prev).reshape(cfg.horizon_k, 3), axis=0)
            short = qp._brake_knot_velocities(v0, u_prev)
            for v_b in (whole, short):
                assert np.isfinite(v_b).all()
            lim_w = np.maximum(qp.apothem_mps, np.abs(qp.poly_n @ whole[:, :2].T) + 1e-6)
            lim_s = np.maximum(qp.apothem_mps, np.abs(qp.poly_n @ short[:, :2].T) + 1e-6)
            assert np.array_equal(lim_w, lim_s)
            for v_max, sign in ((cfg.vel_max_up_mps, 1.0), (cfg.vel_max_down_mps, -1.0)):
                assert np.array_equal(np.maximum(v_max, sign * whole[:, 2] + 1e-6),
                                      np.maximum(v_max, sign * short[:, 2] + 1e-6))
            cut += not np.array_equal(whole, short)
        assert cut > 1500


def _fly_to_the_floor(cfg: DmpcConfig, z0: float, vz0: float, steps: int = 40) -> tuple[list, np.ndarray]:
    """A vehicle that flies its plans exactly (the first input of each), from z0 descending at
    vz0 towards a goal below the floor: every step's result, and the flown heights [m]."""
    p = DmpcPlanner(0, cfg)
    pos, vel = np.array([0.0, 0.0, z0]), np.array([0.0, 0.0, vz0])
    out, zs = [], []
    for k in range(steps):
        r = p.step(k * cfg.h_s, pos, vel, [0.0, 0.0, 0.0], [])
        a = r.accel_enu_mps2[0]
        pos, vel = pos + vel * cfg.h_s + 0.5 * a * cfg.h_s ** 2, vel + a * cfg.h_s
        out.append(r)
        zs.append(pos[2])
    return out, np.array(zs)


def test_a_descent_is_braked_where_an_autopilot_that_brakes_gently_still_stops_above_the_floor() -> None:
    """The live planner bounds z + lead·v_z by the floor (``floor_lead_s``) and plans the vertical
    acceleration ArduCopter flies (``accel_max_z_mps2``, WPNAV_ACCEL_Z): a descent at 1.5 m/s
    towards a goal under the 2 m floor is braked from 1.1 m above it, at 1 m/s², and still ends
    on the floor. Pressed down by a neighbour, the paper's box brakes it at 2.5 m/s² just above
    the floor, where a copter braking at 1 m/s² goes through it (offline, 13 embedded copters
    grid -> O at 4 m: one to 0.34 m above the ground)."""
    floor, lead = 2.0, 0.75
    box = DmpcConfig(workspace_min_enu_m=(-5000.0, -5000.0, floor))
    led = dataclasses.replace(box, floor_lead_s=lead, accel_max_z_mps2=1.0)
    for cfg in (led, dataclasses.replace(led, jerk_max_mps3=None)):
        steps, zs = _fly_to_the_floor(cfg, 6.0, -1.5)
        assert all(r.solved for r in steps), [r.status for r in steps]
        for r in steps:
            q = r.pred_pos_enu_m[:, 2] + lead * r.pred_vel_enu_mps[:, 2]
            assert q.min() >= floor - 2e-3, q  # (the solver's tolerance)
            assert float(np.abs(r.accel_enu_mps2[:, 2]).max()) <= 1.0 + 1e-9
            assert float(np.abs(r.accel_enu_mps2[:, :2]).max()) <= 1e-6
        assert zs.min() >= floor - 2e-3 and abs(zs[-1] - floor) < 0.05, zs  # on the floor, not above it
    # pressed down by a neighbour sinking onto it from above: the box alone brakes at 2.5 m/s²
    # at the last moment, the led floor at 1 m/s² in time for a gentler autopilot
    k = np.arange(box.horizon_k + 1)[:, None]
    nb = NeighbourPrediction(1, 0.0, np.array([0.0, 0.0, 7.2]) + k * box.h_s * np.array([0, 0, -1.5]),
                             np.tile([0, 0, -1.5], (box.horizon_k + 1, 1)), box.h_s)
    for cfg, pressed in ((box, True), (led, False)):
        r = DmpcPlanner(0, cfg).step(0.0, [0.0, 0, 4.0], [0.0, 0, -1.5], [30, 0, 2.5], [nb])
        assert r.solved, r.status
        q = r.pred_pos_enu_m[:, 2] + lead * r.pred_vel_enu_mps[:, 2]
        assert r.pred_pos_enu_m[:, 2].min() >= floor - 2e-3
        assert (q.min() < floor - 0.4 and r.accel_enu_mps2[:, 2].max() > 2.0) == pressed, (q, r.accel_enu_mps2[:, 2])


def test_the_led_floor_gives_way_to_the_brake_of_a_vehicle_already_descending_too_fast() -> None:
    """At 2.5 m above the floor descending at 1.5 m/s, z + 0.75 s·v_z is already under the
    floor: the rows are relaxed knot by knot to where braking at once puts that sum, so the QP
    stays feasible, and the plan comes no lower than that brake."""
    cfg = DmpcConfig(workspace_min_enu_m=(-5000.0, -5000.0, 2.0), floor_lead_s=0.75, accel_max_z_mps2=1.0)
    p = DmpcPlanner(0, cfg)
    r = p.step(0.0, [0.0, 0, 2.5], [0.0, 0, -1.5], [0.0, 0, 0.0], [])
    assert r.solved and r.fallback_count == 0, r.status
    u = p._qp.brake_inputs(np.array([0.0, 0.0, -1.5])).reshape(cfg.horizon_k, 3)[:, 2]
    z, v, z_b = 2.5, -1.5, []
    for a in u:
        z, v = z + v * cfg.h_s + 0.5 * a * cfg.h_s ** 2, v + a * cfg.h_s
        z_b.append(z)
    assert np.all(r.pred_pos_enu_m[:, 2] >= np.array(z_b) - 0.05 - 0.75 * 1.5), (r.pred_pos_enu_m[:, 2], z_b)
    assert r.pred_pos_enu_m[:, 2].min() >= min(z_b) - 0.05 - 1e-6 > 1.2


def test_a_vehicle_below_the_floor_is_planned_no_lower_than_braking_puts_it() -> None:
    """A copter that overshot the floor (workspace_min z, 2 m) while descending, pressed on by a
    neighbour sinking onto it from above: the box's rows on z stay, relaxed at each knot to where
    braking at once puts it, so the plan climbs back instead of dodging on down (without them it
    planned down to z = -2.65 m). One already back at rest below the floor keeps its height."""
    cfg = DmpcConfig(workspace_min_enu_m=(-5000.0, -5000.0, 2.0))
    k = np.arange(cfg.horizon_k + 1)[:, None]
    for z0, vz in ((1.8, -1.2), (1.5, 0.0), (1.9, -0.4)):
        nb = NeighbourPrediction(1, 0.0, np.array([0.0, 0.0, z0 + 2.6]) + k * cfg.h_s * np.array([0, 0, -1.5]),
                                 np.tile([0, 0, -1.5], (cfg.horizon_k + 1, 1)), cfg.h_s)
        r = DmpcPlanner(0, cfg).step(0.0, [0.0, 0, z0], [0.0, 0, vz], [30, 0, 2.5], [nb])
        assert r.solved, r.status
        # the brake, integrated from the state (no input applied before it)
        u = DmpcPlanner(0, cfg)._qp.brake_inputs(np.array([0.0, 0.0, vz])).reshape(cfg.horizon_k, 3)[:, 2]
        z_b, z, v = [], z0, vz
        for a in u:
            z, v = z + v * cfg.h_s + 0.5 * a * cfg.h_s ** 2, v + a * cfg.h_s
            z_b.append(z)
        assert np.all(r.pred_pos_enu_m[:, 2] >= np.array(z_b) - 0.05 - 1e-6), (r.pred_pos_enu_m[:, 2], z_b)
        assert r.pred_pos_enu_m[:, 2].min() >= min(z_b) - 0.05 - 1e-6 > 1.0

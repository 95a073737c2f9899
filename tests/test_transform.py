"""`gcs transform`: agents, orchestration, the CLI, and end-to-end runs on the embedded simulator.

Fast tests run agents in-process on fake vehicles; end-to-end tests start real processes (one
simulator + one agent per vehicle) at speedup. Their SITL instances start at
``$GCS_TEST_INSTANCE`` (default 70) so that they do not clash with other suites' fleets.
"""

from __future__ import annotations

import dataclasses

import asyncio
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from core.dmpc_model import rollout
from core.tick import Plan
from gcs.live.agent_config import AgentConfig
from gcs.live.clock import MissionClock
from gcs.cli.main import app
from core.config import SAFETY
from core.errors import ConfigError, InputError
from core.separation import verdict_from_tracks
from gcs.live.exchange import LossConfig
from gcs.live.inprocess import (InProcessFleet, fake_fleet, fly, fly_with_a_silent_neighbour, min_separations,
                               run_and_form)

ROOT = Path(__file__).resolve().parent.parent
BASE_INSTANCE = int(os.environ.get("GCS_TEST_INSTANCE", "70"))
GCS = [sys.executable, "-m", "gcs"]
SCHEMAS = Path(os.environ.get("FOXGLOVE_SCHEMAS", ROOT.parent / "shared" / "foxglove-schemas"))
runner = CliRunner()
#: These runs test other things than the preflight capacity check (tests/test_capacity.py does):
#: fly them whatever this machine's measured speed, which varies with the host's load
FLY = ("--force",)
#: ... and generated formations at 4 m (a take-off to 4 m and a landing from it take ~15 s less
#: of mission time than at the default 10 m)
LOW = (*FLY, "--altitude", "4")


# -- units -------------------------------------------------------------------------------------


def test_plan_sample_is_exact_double_integrator_between_knots():
    rng = np.random.default_rng(1)
    acc = rng.uniform(-2, 2, (5, 3))
    p0, v0 = np.array([1.0, 2.0, 10.0]), np.array([0.5, -1.0, 0.0])
    pos, vel = rollout(0.2, p0, v0, acc)

    class Step:
        t_s, h_s, accel_enu_mps2, pred_pos_enu_m, pred_vel_enu_mps = 3.0, 0.2, acc, pos, vel

    plan = Plan.from_step(Step, p0, v0)
    for k in range(5):  # knots
        p, v = plan.sample(3.0 + 0.2 * (k + 1) - 1e-12)
        np.testing.assert_allclose(p, pos[k], atol=1e-9)
        np.testing.assert_allclose(v, vel[k], atol=1e-9)
    p_mid, v_mid = plan.sample(3.1)  # half a step: p0 + v0 τ + a τ²/2
    np.testing.assert_allclose(p_mid, p0 + v0 * 0.1 + 0.5 * acc[0] * 0.01)
    np.testing.assert_allclose(v_mid, v0 + acc[0] * 0.1)
    # after the last knot: braking to rest along the last velocity at brake_mps2, then still
    speed = float(np.linalg.norm(vel[-1]))
    u = vel[-1] / speed
    t_end = 3.0 + 0.2 * 5
    p_half, v_half = plan.sample(t_end + 0.5 * speed / plan.brake_mps2)
    np.testing.assert_allclose(v_half, 0.5 * vel[-1], atol=1e-9)
    np.testing.assert_allclose(p_half, pos[-1] + u * 0.375 * speed**2 / plan.brake_mps2, atol=1e-9)
    p_end, v_end = plan.sample(100.0)
    np.testing.assert_allclose(p_end, pos[-1] + u * speed**2 / (2 * plan.brake_mps2), atol=1e-9)
    np.testing.assert_allclose(v_end, 0.0, atol=1e-12)
    np.testing.assert_allclose(plan.sample(0.0)[0], p0)


def test_track_separation_interpolates_the_other_track():
    t = np.array([0.0, 1.0, 2.0])
    a = np.array([[0.0, 0, 10], [1.0, 0, 10], [2.0, 0, 10]])
    b = np.array([[4.0, 0, 10], [2.0, 0, 10], [0.0, 0, 10]])  # passes a between samples
    c_t = np.array([0.5, 1.5])
    c = np.array([[100.0, 0, 0], [100.0, 0, 0]])
    v = verdict_from_tracks(SAFETY, [t, t, c_t], [a, b, c])
    assert v.min_euclidean_m == pytest.approx(1.0) and v.pair_euclidean == (0, 1)
    v = verdict_from_tracks(SAFETY, [t, c_t], [a, c])  # c sampled inside a's span only
    assert v.min_euclidean_m == pytest.approx(np.hypot(98.5, 10.0))  # c at t=1.5 against a there
    assert v.min_scaled_m == pytest.approx(np.hypot(98.5, 10.0 / SAFETY.scale_z_c))


def test_a_vertical_stack_fails_the_ellipsoid_metric_though_euclidean_passes():
    """2.5 m straight above each other: Euclidean 2.5 ≥ 1.5, ellipsoid 2.5 / c = 1.25 < 1.5."""
    t = np.array([0.0, 1.0])
    low = np.array([[0.0, 0, 10], [0.0, 0, 10]])
    high = np.array([[0.0, 0, 12.5], [0.0, 0, 12.5]])
    v = verdict_from_tracks(SAFETY, [t, t], [low, high])
    assert v.euclidean_ok and not v.scaled_ok and not v.collision_free
    assert v.failed_metrics() == ["ellipsoid"]


def test_no_overlapping_poses_is_no_verdict():
    v = verdict_from_tracks(SAFETY, [np.array([0.0, 1.0]), np.array([5.0, 6.0])],
                            [np.zeros((2, 3)), np.ones((2, 3))])
    assert not v.judged and not v.collision_free and v.failed_metrics() == ["no data"]


def _fleet(n_start, n_goal, speedup, loss=None, seed=0, select_near=False, far_period_s=1.0):
    f = fake_fleet(n_start, speedup, loss=loss, seed=seed, select_near=select_near, far_period_s=far_period_s)
    return f.clock, f.agents, f.queues, f.msgs


async def _run_and_form(agents, queues, starts) -> list:
    """Start the agents' tasks, take every vehicle off to its start slot; returns the tasks."""
    return await run_and_form(InProcessFleet(agents[0].clock, agents, queues), starts)


async def _fly(clock, agents, queues, starts, goals, timeout_s=60.0, on_tick=None):
    return await fly(InProcessFleet(clock, agents, queues), starts, goals, timeout_s=timeout_s, on_tick=on_tick)


def test_four_agents_swap_diagonals_collision_free_under_loss_delay_duplication():
    """Paper §4.2-style symmetric exchange (scaled to a 16 m square), predictions through a
    lossy channel: 20 % loss, 10 % duplicates, up to 30 ms delay (reordering)."""
    starts = [(0, 0, 10), (16, 16, 10), (16, 0, 10), (0, 16, 10)]
    goals = [starts[1], starts[0], starts[3], starts[2]]
    loss = LossConfig(loss_p=0.2, dup_p=0.1, delay_min_s=0.0, delay_max_s=0.03)
    clock, agents, queues, msgs = _fleet(starts, goals, speedup=6.0, loss=loss)
    min_sep = asyncio.run(_fly(clock, agents, queues, starts, goals))
    assert all(a.phase == "stopped" for a in agents)
    assert min_sep >= agents[0].dmpc_cfg.r_min_m, min_sep
    for a, g in zip(agents, goals):
        assert np.linalg.norm(a.link.pos - np.array(g)) < 0.5
    inj = agents[0].exchange.transport.injected
    assert inj["lost"] > 0 and inj["duplicated"] > 0
    drops = agents[0].exchange.stats.dropped
    assert drops["replayed"] + drops["out-of-order"] > 0  # duplicates/reordering were caught
    steps = [m for m in msgs if m["type"] == "step"]
    assert steps and all(m["status"] == "solved" for m in steps)
    assert {m["x0_source"] for m in steps} <= {"plan", "measured"}


def test_two_far_apart_pairs_swap_safely_hearing_each_other_only_every_far_period():
    """The exchange's neighbour selection (core.reach): two pairs 150 m apart swap places within
    each pair; within a pair every prediction goes every step, across pairs every far period
    (marked far), and no one ever takes a far vehicle for a silent one."""
    starts = [(0, 0, 10), (12, 0, 10), (150, 0, 10), (162, 0, 10)]
    goals = [starts[1], starts[0], starts[3], starts[2]]
    # far every 2.5 s, stale after 1.0 s: without the far allowance most steps would name a
    # far vehicle stale
    clock, agents, queues, msgs = _fleet(starts, goals, speedup=6.0, select_near=True, far_period_s=2.5)
    min_sep = asyncio.run(_fly(clock, agents, queues, starts, goals))
    assert min_sep >= agents[0].dmpc_cfg.r_min_m, min_sep
    for a, g in zip(agents, goals):
        assert np.linalg.norm(a.link.pos - np.array(g)) < 0.5
    stats = [a.exchange.stats for a in agents]
    # per step, each agent sends to its partner; to the far pair about every 12th step
    for st in stats:
        assert st.far_skipped > 0 and st.datagrams_sent < 2 * st.sent
        assert st.datagrams_sent > 1.05 * st.sent  # the far ones still hear it
    steps = [m for m in msgs if m["type"] == "step" and m["step"] > 10]
    # A far sender is heard about every 2.4-2.6 s and called stale after 3.5 s (far allowance +
    # the stale rule). At speedup 6 the slack is about 150 ms of wall time, so a busy machine
    # may make a step late enough to open a real gap (CI did); a stale mark is then right, and
    # must be explained by a delay since the far neighbour was last due: a late step, or a
    # process stall, which the agent counts as missed periods (the step after it re-bases its
    # schedule and reports little lateness: CI once saw only that)
    marked = [m for m in steps if m["stale_neighbours"]]
    assert steps and len(marked) <= 0.05 * len(steps), (len(marked), len(steps))
    for m in marked:
        assert any(((o["lateness_s"] or 0.0) >= 0.2 or o["late"] or o["missed_steps"] > 0)
                   and m["t_s"] - 3.6 <= o["t_s"] <= m["t_s"] for o in msgs if o["type"] == "step"), m


def test_silent_neighbour_goes_stale_and_is_avoided_at_its_last_position():
    """Vehicle 1 dies just after leaving its slot on vehicle 0's straight path: vehicle 0 goes
    around where 1 stopped (never closer than r_min) and still arrives; 1's agent reports lost."""
    starts = [(0, 0, 10), (20, 0, 10)]  # far enough to see it go stale (~1.5 s) and go around
    goals = [(40, 0, 10), (20, 8, 10)]
    clock, agents, queues, msgs = _fleet(starts, goals, speedup=6.0)
    agents[1].cfg = dataclasses.replace(agents[1].cfg, link_lost_wall_s=0.3)
    state = {}

    def on_tick(t, agents, queues):
        a1 = agents[1]
        if not state and t >= 0.3:
            a1.link.kill()
            state["dead_at"] = a1.link.pos.copy()
        if state:
            state["min"] = min(state.get("min", np.inf), float(np.linalg.norm(agents[0].link.pos - state["dead_at"])))
            state["stale"] = state.get("stale") or 1 in agents[0].exchange.stale_ids(clock())

    asyncio.run(_fly(clock, agents, queues, starts, goals, timeout_s=40.0, on_tick=on_tick))
    assert np.linalg.norm(state["dead_at"][:2] - [20, 0]) < 1.0, state  # died on 0's path
    assert state["stale"]
    assert state["min"] >= agents[0].dmpc_cfg.r_min_m, state
    assert np.linalg.norm(agents[0].link.pos - np.array(goals[0])) < 0.5
    assert any(m["type"] == "phase" and m["vehicle"] == 1 and m["phase"] == "lost" for m in msgs)


def test_four_agents_swap_safely_while_their_computer_stalls():
    """The diagonal swap while the whole process (agents and vehicles alike) stalls 20–150 ms
    every 20–80 ms of wall time (mission time runs 6× faster), with 20 % loss:
    vehicles then deviate from the plans their neighbours avoid, and the tubes must cover it."""
    starts = [(0, 0, 10), (16, 16, 10), (16, 0, 10), (0, 16, 10)]
    goals = [starts[1], starts[0], starts[3], starts[2]]
    loss = LossConfig(loss_p=0.2, dup_p=0.1, delay_min_s=0.0, delay_max_s=0.03)
    clock, agents, queues, msgs = _fleet(starts, goals, speedup=6.0, loss=loss, seed=4)
    rng, seps, stalls = random.Random(4), [np.inf, np.inf], []
    next_wall = [time.monotonic()]

    def on_tick(t, agents, queues):
        e, c = min_separations(agents)
        seps[0], seps[1] = min(seps[0], e), min(seps[1], c)
        if time.monotonic() >= next_wall[0]:  # a stall every 20–80 ms of wall time
            d = rng.uniform(0.02, 0.15)
            stalls.append(d)
            time.sleep(d)
            next_wall[0] = time.monotonic() + rng.uniform(0.02, 0.08)

    # (mission time: a machine half as fast as the reference one needed more than 60 s to arrive)
    asyncio.run(_fly(clock, agents, queues, starts, goals, timeout_s=150.0, on_tick=on_tick))
    assert len(stalls) >= 8 and sum(stalls) > 0.6, stalls  # it did stall: > 3.6 s of mission time
    assert seps[0] >= SAFETY.r_min_m and seps[1] >= SAFETY.r_min_m, seps
    for a, g in zip(agents, goals):
        assert np.linalg.norm(a.link.pos - np.array(g)) < 0.5
    steps = [m for m in msgs if m["type"] == "step"]
    # it hurt: periods were missed while the process slept (a step that runs after the stall is
    # not itself late: the stall falls between steps), and the tubes grew
    assert sum(m["missed_steps"] + m["late"] for m in steps) > 0, "no step was missed or late"
    assert max(m["tube_m"] for m in steps) > 0.3


def _verdict(r: subprocess.CompletedProcess) -> str:
    """What a failed ``--json`` run said: the summary's verdict fields, then its stderr's tail."""
    try:
        s = json.loads(r.stdout)
        keys = ("exit_code", "ok", "collision_free", "min_separation_m", "min_scaled_separation_m",
                "min_separation_pair", "max_final_error_m", "record_tail_missing_s", "late_pct", "lost_vehicles")
        head = json.dumps({k: s.get(k) for k in keys})
    except ValueError:
        head = "no JSON summary: " + r.stdout[-500:]
    return head + "\n" + r.stderr[-2500:]


def test_a_fleet_whose_steps_run_late_is_slowed_and_still_arrives_apart(tmp_path):
    """A third of every agent's steps blocked 50 ms (2 periods at speedup 8): the governor
    (core.governor) slows the whole fleet, says so in the summary, and the swap stays
    collision-free in both metrics and arrives. (At speedup 8 with 50 ms, the same fault in
    periods as 100 ms at speedup 4: 33-34 % of steps late, slowed to 52-61 %, 2.94-3.48 m apart
    in the ellipsoid metric, final error 0.03-0.15 m, in three runs; 6.6-7.0 s where speedup 4
    took 11.2-15.7 s.)"""
    start = [[0, 0, 10], [16, 16, 10], [16, 0, 10], [0, 16, 10]]
    goal = [start[1], start[0], start[3], start[2]]
    (tmp_path / "s.json").write_text(json.dumps({"points_enu_m": start}))
    (tmp_path / "g.json").write_text(json.dumps({"points_enu_m": goal}))
    r = _run(["transform", *FLY, "--from", str(tmp_path / "s.json"), "--to", str(tmp_path / "g.json"),
              "--assign", "fixed", "--backend", "fake", "--speedup", "8", "--fault-delay", "0.3@50",
              "--instance", str(BASE_INSTANCE + 24), "--log", str(tmp_path / "late.mcap"), "--json", "--quiet",
              "--no-land"], timeout=180)
    assert r.returncode == 0, _verdict(r)
    s = json.loads(r.stdout)
    assert s["late_pct"] > 5 and s["speed_changes"] and s["min_speed_scale"] < 1 and s["slowed_s"] > 0
    assert s["collision_free"] and not s["lost_vehicles"] and s["max_final_error_m"] <= 0.5
    assert "fleet slowed to" in " ".join(r.stderr.split())


def test_a_silent_neighbour_that_comes_back_is_avoided_then_rejoins():
    """Vehicle 1's agent goes silent for 2 s (mission) mid-swap: no predictions out, no new
    setpoints (its vehicle flies the last one), as a frozen companion computer. The others avoid
    where it could be; it comes back, re-plans from its measurement, and everyone arrives.

    One fault, not two: should this whole process (the other agents, the point masses) stall
    meanwhile for more than 0.1 s of wall time (0.3 s of mission time), the run is flown once
    more. A silent neighbour while the computer starves is a double fault the planner does not
    cover (CI came to 1.24 m once; bench/silent_stall.py, docs/architecture.md, "A silent
    neighbour while this computer starves"). A separation lost without such a stall fails."""
    tries = []
    for seed in (2, 3):
        run = fly_with_a_silent_neighbour(seed)
        tries.append((run.min_separation_m, run.min_scaled_separation_m, run.closest, run.longest_stall_wall_s))
        if min(run.min_separation_m, run.min_scaled_separation_m) >= SAFETY.r_min_m or run.longest_stall_wall_s <= 0.1:
            break
    assert run.back_s is not None and run.stale_seen
    assert min(run.min_separation_m, run.min_scaled_separation_m) >= SAFETY.r_min_m, tries
    a1, msgs = run.fleet.agents[1], run.fleet.msgs
    assert a1.phase != "lost" and not any(m["type"] == "phase" and m["phase"] == "lost" for m in msgs)
    assert run.all_arrived
    tubes = [m["stale_neighbours"] for m in msgs if m["type"] == "step" and m["vehicle"] != 1]
    assert any(1 in s for s in tubes)  # the others planned around it as a silent neighbour


# -- CLI: bad input gets one line before anything starts -------------------------------------------


def _one_line_error(result, *needles):
    err = result.stderr if hasattr(result, "stderr") else result.output
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, err


def test_bad_input_is_one_line_before_anything_starts(tmp_path):
    log = tmp_path / "x.mcap"
    base = ["transform", *FLY, "--backend", "builtin", "--instance", str(BASE_INSTANCE), "--log", str(log), "--quiet"]
    r = runner.invoke(app, [*base, "--from", "nonsense-formation", "--to", "A"])
    assert r.exit_code == 2
    _one_line_error(r, "nonsense-formation")
    four = tmp_path / "four.json"
    four.write_text(json.dumps({"points_enu_m": [[0, 0, 10], [5, 0, 10], [0, 5, 10], [5, 5, 10]]}))
    r = runner.invoke(app, [*base, "--from", str(four), "--to", "A"])
    assert r.exit_code == 2
    _one_line_error(r, "count mismatch", "4", "13")
    r = runner.invoke(app, [*base, "--loss", "1.5"])
    assert r.exit_code == 2
    _one_line_error(r, "--loss")
    r = runner.invoke(app, [*base, "--fault-kill", "99@3"])
    assert r.exit_code == 2
    _one_line_error(r, "fault-kill")
    r = runner.invoke(app, [*base, "--assign", "magic"])
    assert r.exit_code == 2
    _one_line_error(r, "magic")
    r = runner.invoke(app, [*base, "--rows", "bogus"])
    assert r.exit_code == 2
    _one_line_error(r, "--rows", "bogus")
    r = runner.invoke(app, [*base, "--jerk-limit", "-2"])
    assert r.exit_code == 2
    _one_line_error(r, "--jerk-limit", "-2")
    r = runner.invoke(app, [*base, "--jerk-limit", "0", "--accel-ff"])
    assert r.exit_code == 2
    _one_line_error(r, "--accel-ff", "jerk")
    for alt in ("1.5", "nan"):
        r = runner.invoke(app, [*base, "--altitude", alt])
        assert r.exit_code == 2
        _one_line_error(r, "--altitude", alt)
    assert not log.exists(), "nothing may start (no log) on bad input"


def test_the_default_planner_is_the_paper_s_and_the_model_and_planes_are_opt_in_with_warnings(tmp_path):
    """The agents' planner (the preflight's DMPC config, which their config message carries):
    by default the paper's (no autopilot model, its rows; 'none' says the same);
    --autopilot-model prior adds ArduCopter's prior model, --rows planes the planes' rows; the
    live margin is kept in every case. Each run says first where its planner was measured
    unsafe: the paper's beyond 40 vehicles, the model and the planes always."""
    from core.autopilot import prior_model
    from gcs.live.orchestrator import PAPER_PLANNER_TESTED_N, TransformConfig, preflight

    def cfg(**kw):
        return TransformConfig(start="M", goal="A", backend="fake", force=True, log_path=str(tmp_path / "x.mcap"), **kw)

    def plan(**kw):
        return preflight(cfg(**kw)).dmpc_cfg

    default, none, model, planes = (plan(), plan(autopilot_model="none"), plan(autopilot_model="prior"),
                                    plan(autopilot_model="prior", collision_rows="planes"))
    assert (planes.collision_share, planes.rows_every_step, planes.max_neighbour_slots) == (0.5, True, 30)
    for c in (default, none, model):
        assert (c.collision_share, c.rows_every_step, c.max_neighbour_slots) == (1.0, False, 10)
    assert default.autopilot is None and none.autopilot is None
    assert model.autopilot == planes.autopilot == prior_model()
    assert len({c.collision_margin_m for c in (default, none, model, planes)}) == 1
    assert default.collision_margin_m > 0.35
    big = PAPER_PLANNER_TESTED_N + 1
    assert cfg().planner_warnings(PAPER_PLANNER_TESTED_N) == []
    assert ["inside r_min at 60" in w for w in cfg().planner_warnings(big)] == [True]
    assert ["--autopilot-model is experimental" in w for w in cfg(autopilot_model="prior").planner_warnings(big)] == [True]
    assert ["--rows planes is experimental" in w
            for w in cfg(autopilot_model="prior", collision_rows="planes").planner_warnings(13)] == [True]
    assert len(cfg(collision_rows="planes").planner_warnings(13)) == 1  # planes without a model


def test_altitude_places_generated_formations_and_keeps_the_paper_sets_and_files(tmp_path):
    """--altitude [m] is the height of generated letters and shapes (a vertical one's lowest
    slot), in a transform and in a mission's legs; the paper's sets and formation files keep
    theirs."""
    from gcs.live.orchestrator import TransformConfig, preflight

    def plan(**kw):
        return preflight(TransformConfig(backend="fake", force=True, log_path=str(tmp_path / "x.mcap"), **kw))

    p = plan(start="line", goal="V", n=5, altitude_m=4.0)
    assert np.allclose(p.start_enu_m[:, 2], 4.0) and np.allclose(p.legs[0].goal_enu_m[:, 2], 4.0)
    assert np.allclose(plan(start="line", goal="V", n=5).legs[0].goal_enu_m[:, 2], 10.0)  # the default
    f = tmp_path / "f.json"
    f.write_text(json.dumps({"points_enu_m": [[0, 0, 12], [6, 0, 12], [12, 0, 12], [18, 0, 12], [24, 0, 12]]}))
    p = plan(start=str(f), goal="V", n=5, altitude_m=4.0)  # the file keeps its 12 m, the letter goes to 4
    assert np.allclose(p.start_enu_m[:, 2], 12.0) and np.allclose(p.legs[0].goal_enu_m[:, 2], 4.0)
    mission = plan(mission_file="demo", n=6, altitude_m=6.0)
    assert all(np.min(leg.goal_enu_m[:, 2]) == pytest.approx(6.0) for leg in mission.legs)
    # where it applies to no formation (the paper's M and A at 13), it is refused, not ignored
    with pytest.raises(InputError, match="--altitude applies to generated"):
        plan(start="M", goal="A", altitude_m=30.0)


def test_the_landing_is_waited_for_as_long_as_arducopters_land_takes_from_that_height():
    """LAND comes down at WPNAV_SPEED_DN (1.5 m/s) to LAND_ALT_LOW (10 m), then at LAND_SPEED
    (0.5 m/s): the orchestrator and each agent wait 1.5 x that + 10 s, at least 60 s (a fixed
    60 s gave up on paper-A at k_tight 3, 60-90 m up, while it came down)."""
    from core.config import LIVE

    assert LIVE.land_time_s(4.0) == pytest.approx(8.0)
    assert LIVE.land_time_s(10.0) == pytest.approx(20.0)
    assert LIVE.land_time_s(90.0) == pytest.approx(80.0 / 1.5 + 20.0)
    assert LIVE.land_time_s(-1.0) == 0.0
    assert LIVE.land_wait_s(10.0) == pytest.approx(60.0)
    assert LIVE.land_wait_s(90.0) == pytest.approx(1.5 * (80.0 / 1.5 + 20.0) + 10.0)
    from gcs.live.orchestrator import landing_wait_s

    assert landing_wait_s([4.0, 90.0, 30.0]) == pytest.approx(LIVE.land_wait_s(90.0))  # the highest
    assert landing_wait_s([90.0], 45.0) == 45.0  # TransformConfig.land_timeout_s, when given
    assert landing_wait_s([]) == landing_wait_s([float("nan")]) == pytest.approx(60.0)  # none known: from the ground


def test_the_live_planners_floor_stays_above_the_ground_also_on_the_way_back_home(tmp_path):
    """The live planner never plans below 2 m above the ground (the highest home), nor above
    0.5 m below the lowest goal. Flying back over the homes (--end rtl) once took the floor down
    to the homes themselves, on the ground."""
    from core.dmpc import DmpcConfig
    from core.tick import live_dmpc_config
    from gcs.live.orchestrator import TransformConfig, preflight

    goal = np.array([[0.0, 0, 10], [6.0, 0, 10]])
    assert live_dmpc_config(DmpcConfig(), [goal]).workspace_min_enu_m[2] == pytest.approx(2.0)
    assert live_dmpc_config(DmpcConfig(), [goal], ground_z_m=3.0).workspace_min_enu_m[2] == pytest.approx(5.0)
    assert live_dmpc_config(DmpcConfig(), [goal - [0, 0, 6.0]]).workspace_min_enu_m[2] == pytest.approx(2.0)
    assert live_dmpc_config(DmpcConfig(), [goal - [0, 0, 5.0]], ground_z_m=3.0).workspace_min_enu_m[2] == \
        pytest.approx(4.5)  # 0.5 m below the lowest goal
    for end in ("land", "rtl"):
        p = preflight(TransformConfig(start="line", goal="V", n=5, backend="fake", force=True, end=end,
                                      log_path=str(tmp_path / "x.mcap")))
        assert p.dmpc_cfg.workspace_min_enu_m[2] == pytest.approx(2.0), end


def test_second_run_on_the_same_ports_is_refused(tmp_path):
    """A fleet (here: a listener on vehicle 2's MAVLink port, or on a prediction UDP port)
    already uses the ports: one line naming the port, nothing started."""
    inst = BASE_INSTANCE + 20
    log = tmp_path / "x.mcap"
    base = ["transform", *FLY, "--from", "M", "--to", "A", "--backend", "builtin", "--instance", str(inst), "--log", str(log)]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 5760 + 10 * (inst + 2)))
        s.listen()
        r = runner.invoke(app, base)
    assert r.exit_code != 0
    _one_line_error(r, str(5760 + 10 * (inst + 2)), "in use")
    from core.config import PORTS

    UDP_PORT_BASE = PORTS.exchange_udp_base

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", UDP_PORT_BASE + inst + 5))
        r = runner.invoke(app, base)
    assert r.exit_code != 0
    _one_line_error(r, "UDP port", str(UDP_PORT_BASE + inst + 5))
    assert not log.exists()


# -- end to end -----------------------------------------------------------------------------------


def _run(args, timeout=120, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([*GCS, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT, **kw)


def _read(path):
    from gcs.runlog.reader import decode, read_log

    log = read_log(path)
    return log, (lambda topic: decode(log, topic))


def _validate_foxglove(log, decode):
    """Validate samples of every channel against the schema the file declares for it, and the
    Foxglove ones also against Foxglove's official schemas (../shared/foxglove-schemas, which CI
    has beside the clone; without it only the declared schemas are checked)."""
    import jsonschema

    from gcs.runlog.schemas import SCHEMAS as DECLARED

    official = SCHEMAS.is_dir()
    checked = 0
    for ch in log.channels.values():
        schemas = [DECLARED[ch.schema_name]]
        if ch.schema_name.startswith("foxglove.") and official:
            schemas.append(json.loads((SCHEMAS / f"{ch.schema_name.split('.', 1)[1]}.json").read_text()))
        msgs = decode(ch.topic)
        for _, m in msgs[:: max(1, len(msgs) // 5)]:
            for schema in schemas:
                jsonschema.validate(m, schema)
                checked += 1
    return checked


def _poses(decode, n):
    tt, pp = [], []
    for i in range(n):
        ms = decode(f"/vehicle/{i}/pose")
        tt.append(np.array([t / 1e9 for t, _ in ms]))
        pp.append(np.array([[m["pose"]["position"][k] for k in "xyz"] for _, m in ms]).reshape(-1, 3))
    return tt, pp


def test_fake_backend_run_logs_everything_and_validates(tmp_path):
    """Orchestrator + 5 agent processes + UDP + MCAP, vehicles simulated inside the agents."""
    log_path = tmp_path / "fake.mcap"
    r = _run(["transform", *LOW, "--from", "line", "--to", "V", "-n", "5", "--backend", "fake", "--speedup", "6",
              "--log", str(log_path), "--no-land", "--json", "--instance", str(BASE_INSTANCE + 40)])
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["ok"] and s["collision_free"] and s["max_final_error_m"] <= 0.5
    log, decode = _read(log_path)
    assert log.complete
    assert log.meta("mission")["n"] == 5 and log.meta("config")["dmpc"]["r_min_m"] == s["r_min_m"]
    assert log.meta("summary")["ok"] is True
    for i in range(5):
        for topic in ("pose", "gps", "state", "setpoint", "dmpc", "prediction", "udp"):
            assert decode(f"/vehicle/{i}/{topic}"), f"/vehicle/{i}/{topic} empty"
    step = decode("/vehicle/0/dmpc")[-1][1]
    for key in ("status", "solve_ms", "build_ms", "iterations", "active_constraints", "slack", "lateness_ms"):
        assert key in step
    # one agent a process: the orchestrator spreads their steps over the period (vehicle i at
    # i/5 of it, on the mission clock; AgentConfig.step_phase), so they do not all run at once
    h = log.meta("config")["dmpc"]["h_s"]
    for i in range(5):
        frac = np.array([(m["t_s"] / h) % 1.0 for _, m in decode(f"/vehicle/{i}/dmpc")])
        off = np.angle(np.mean(np.exp(2j * np.pi * (frac - i / 5)))) / (2 * np.pi)  # circular mean
        assert abs(off) < 0.1, (i, off)
    udp = decode("/vehicle/0/udp")[-1][1]
    assert udp["received"] > 0 and set(udp["dropped"]) >= {"bad-mac", "replayed", "malformed"}
    assert any(udp_m["age_ms"] for _, udp_m in decode("/vehicle/0/udp"))
    assert decode("/fleet/assignment")[0][1]["method"] == "improved-ga"
    assert decode("/fleet/scene") and decode("/tf")
    texts = [m["message"] for _, m in decode("/fleet/events")]
    assert any("phase transform" in t for t in texts) and any("phase holding" in t for t in texts)
    assert _validate_foxglove(log, decode) > 10


@pytest.mark.timeout(120)
def test_swap4_style_exchange_on_embedded_simulator(tmp_path):
    """Four vehicles exchange diagonal corners of a 16 m square (fixed assignment, all meet in
    the middle), flown by the embedded simulator at speedup 6 (as the killed-simulator swap)."""
    start = [[0, 0, 10], [16, 16, 10], [16, 0, 10], [0, 16, 10]]
    goal = [start[1], start[0], start[3], start[2]]
    (tmp_path / "s.json").write_text(json.dumps({"points_enu_m": start}))
    (tmp_path / "g.json").write_text(json.dumps({"points_enu_m": goal}))
    log_path = tmp_path / "swap.mcap"
    # at speedup 6: 3.37-4.18 m apart in the ellipsoid metric, 0 % of steps late (three runs; at 5
    # 3.08 m), 9.0-9.3 s of wall time where speedup 5 took 10.9 s
    r = _run(["transform", *FLY, "--from", str(tmp_path / "s.json"), "--to", str(tmp_path / "g.json"), "--assign", "fixed",
              "--backend", "builtin", "--speedup", "6", "--instance", str(BASE_INSTANCE), "--log", str(log_path),
              "--json", "--no-land"])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["collision_free"] and s["max_final_error_m"] <= 0.5
    assert s["assignment"]["assignment"] == [0, 1, 2, 3]
    log, decode = _read(log_path)
    assert log.complete
    tt, pp = _poses(decode, 4)
    v = verdict_from_tracks(SAFETY, tt, pp)
    assert v.collision_free and v.min_euclidean_m >= s["r_min_m"]  # recomputed from the log itself
    for i in range(4):
        assert np.linalg.norm(pp[i][-1] - np.array(goal[i])) < 0.6
        assert decode(f"/vehicle/{i}/dmpc") and decode(f"/vehicle/{i}/udp")
    assert any(m.get("active_constraints") for i in range(4) for _, m in decode(f"/vehicle/{i}/dmpc")), \
        "the exchange must have needed collision constraints"


@pytest.mark.timeout(150)
def test_letter_transform_with_20pct_loss_lands(tmp_path):
    """Six vehicles, letter I → letter V with 20 % of prediction datagrams dropped, then land
    (speedup 5: 2.78-2.93 m apart, at most 0.4 % of steps late in three runs, 10.2-10.8 s of wall
    time where speedup 4 took 11.9 s; on two cores the capacity estimate fits up to 9 vehicles
    at 5, 7 at 6)."""
    log_path = tmp_path / "letters.mcap"
    r = _run(["transform", *LOW, "--from", "I", "--to", "V", "-n", "6", "--backend", "builtin", "--speedup", "5",
              "--instance", str(BASE_INSTANCE + 5), "--log", str(log_path), "--loss", "0.2", "--json", "--seed", "3"],
             timeout=140)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["collision_free"] and s["max_final_error_m"] <= 0.5 and s["ok"]
    log, decode = _read(log_path)
    assert log.complete
    tt, pp = _poses(decode, 6)
    assert verdict_from_tracks(SAFETY, tt, pp).collision_free
    inj = [m.get("injected") for i in range(6) for _, m in decode(f"/vehicle/{i}/udp")[-1:]]
    assert all(x and x["lost"] > 0 for x in inj), inj
    lost = sum(x["lost"] for x in inj)
    received = sum(decode(f"/vehicle/{i}/udp")[-1][1]["received"] for i in range(6))
    assert 0.12 < lost / (lost + received) < 0.28
    states = [decode(f"/vehicle/{i}/state")[-1][1] for i in range(6)]
    assert all(not st["armed"] for st in states), "every vehicle landed and disarmed"


#: a compact formation as paper-N's columns at --k-tight 2: slots 4 m apart vertically, 2.0 m in
#: the ellipsoid metric (c = 2), r_min + 0.5 m; the lowest slot at 4 m as LOW's formations (at
#: 10-22 m instead, with the longer climb and descent, the test took 21-25 s here, at 4-16 m
#: 20-22 s; 1.99-2.00 m in the ellipsoid metric either way)
COMPACT_N = [[0, 0, 4], [0, 0, 8], [0, 0, 12], [0, 0, 16], [4, 0, 12], [8, 0, 8]]


@pytest.mark.timeout(150)
def test_compact_formations_fly_live_with_the_autopilot_model(tmp_path):
    """The short live compact case (docs/architecture.md, 'Compact formations live'): six
    vehicles form a column pair 2.0 m apart in the ellipsoid metric and fly it 16-24 m on, flown
    by the embedded simulator at speedup 5 with --autopilot-model prior, the choice that forms
    paper-N at --k-tight 2 (the default planner churns in such columns: it times out forming this
    one). Collision-free in both metrics from the first pose to the last, take-off and landing
    included, every leg arrived. (Speedup 5: 1.97-2.00 m in the ellipsoid metric from the log,
    0-0.08 % of steps late, legs' final errors 0.02-0.28 m, in three runs, as at 4; 17.0-17.5 s
    where speedup 4 took 20.1-20.5 s. At 6 one of three runs came to 1.82 m with 15 % of steps
    late, no faster.)"""
    goal = [[24, 0, 4], [24, 0, 8], [24, 0, 12], [24, 0, 16], [20, 0, 12], [16, 0, 8]]  # mirrored, 16-24 m on
    for pts in (COMPACT_N, goal):
        d = [np.linalg.norm((np.array(a) - np.array(b)) / [1, 1, 2]) for i, a in enumerate(pts) for b in pts[:i]]
        assert min(d) == pytest.approx(2.0)  # compact: r_min + 0.5 m apart
    (tmp_path / "s.json").write_text(json.dumps({"points_enu_m": COMPACT_N}))
    (tmp_path / "g.json").write_text(json.dumps({"points_enu_m": goal}))
    log_path = tmp_path / "compact.mcap"
    r = _run(["transform", *FLY, "--from", str(tmp_path / "s.json"), "--to", str(tmp_path / "g.json"),
              "--backend", "builtin", "--speedup", "5", "--autopilot-model", "prior",
              "--instance", str(BASE_INSTANCE + 50), "--log", str(log_path), "--json"], timeout=140)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["ok"] and s["collision_free"] and s["max_final_error_m"] <= 0.5
    assert [lg["name"] for lg in s["legs"]] == [str(tmp_path / "s.json"), str(tmp_path / "g.json"), "landing spots",
                                                "descent"]
    assert all(lg["t_arrived_s"] is not None and lg["max_final_error_m"] <= 0.5 for lg in s["legs"]), s["legs"]
    log, decode = _read(log_path)
    assert log.complete
    tt, pp = _poses(decode, 6)
    v = verdict_from_tracks(SAFETY, tt, pp)  # recomputed from the log: both metrics, whole flight
    assert v.collision_free and v.min_scaled_m >= s["r_min_m"], v
    for i in range(6):
        assert pp[i][0][2] < 0.5 and pp[i][-1][2] < 0.5  # from the ground and back to it
    states = [decode(f"/vehicle/{i}/state")[-1][1] for i in range(6)]
    assert all(not st["armed"] for st in states), "every vehicle landed and disarmed"


@pytest.mark.timeout(120)
def test_killed_simulator_is_named_and_avoided(tmp_path):
    log_path = tmp_path / "kill.mcap"
    start = [[0, 0, 10], [16, 16, 10], [16, 0, 10], [0, 16, 10]]
    goal = [start[1], start[0], start[3], start[2]]
    (tmp_path / "s.json").write_text(json.dumps({"points_enu_m": start}))
    (tmp_path / "g.json").write_text(json.dumps({"points_enu_m": goal}))
    r = _run(["transform", *FLY, "--from", str(tmp_path / "s.json"), "--to", str(tmp_path / "g.json"), "--assign", "fixed",
              "--backend", "builtin", "--speedup", "6", "--instance", str(BASE_INSTANCE + 10), "--log", str(log_path),
              "--json", "--no-land", "--fault-kill", "2@3"])
    assert r.returncode == 3, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert [lv["vehicle"] for lv in s["lost_vehicles"]] == [2]
    assert s["collision_free"]
    # from its last pose on, the lost vehicle was unobserved: said, not judged
    assert s["unobserved_s"].get("2", 0) > 1.0, s["unobserved_s"]
    assert set(s["final_error_m"]) == {"0", "1", "3"}
    log, decode = _read(log_path)
    assert log.complete
    texts = [m["message"] for _, m in decode("/fleet/events")]
    assert any("vehicle 2 lost" in t for t in texts)
    assert any("avoid its last known position" in t for t in texts)
    # killed before it left, vehicle 2 sits on vehicle 3's goal (its start): that goal is named
    # as blocked and not waited for; every other vehicle arrives
    pin = np.array([float(x) for x in next(t for t in texts if "avoid its last known position" in t)
                    .split("position (")[1].split(")")[0].split(",")])
    blocked = {int(k) for k in s["blocked_goals"]}
    scale = np.array([1.0, 1.0, 0.5])
    for i in (0, 1, 3):
        clear = float(np.linalg.norm((np.asarray(goal[i]) - pin) * scale))
        if clear < s["r_min_m"]:
            assert i in blocked, (i, clear, s["blocked_goals"])
        if i not in blocked:
            assert s["final_error_m"][str(i)] <= 0.5, (i, s["final_error_m"])
    assert all(b["by_vehicle"] == 2 for b in s["blocked_goals"].values())
    _assert_pin_avoided(decode, lost=2, others=(0, 1, 3), r_min_m=s["r_min_m"])


def test_a_goal_under_a_lost_vehicles_pin_is_named_and_not_waited_for(tmp_path):
    """A vehicle lost where another's goal is (killed before it left its start, the other's goal
    in a swap) blocks that goal: its agents keep the planning radius from the pin, so the leg
    would wait out its timeout. The orchestrator names the goal as blocked and waits for the
    others only; a goal just clear of the pin is still waited for."""
    import dataclasses

    from core.dmpc import DmpcConfig
    from orchfactory import bare_orchestrator

    orch = bare_orchestrator(tmp_path, 3, dmpc_cfg=dataclasses.replace(DmpcConfig(), r_min_m=1.5, collision_margin_m=1.0))
    wreck = np.array([16.5, 1.0, 9.2])
    goals = {0: [16.0, 0.0, 10.0], 1: [16.5, 1.0 + 2.3, 9.2]}  # inside 2.5 - 0.5 m, and 2.3 m clear
    for vid, g in goals.items():
        orch.vehicles[vid].goal_enu_m = np.asarray(g)
        orch.vehicles[vid].pos_enu_m = np.asarray(g) + [0.0, -3.0, 0.0]
    orch.vehicles[2].pos_enu_m = wreck
    orch.vehicles[2].goal_enu_m = np.zeros(3)
    orch.mark_lost(2, "killed")
    clear_m = float(np.linalg.norm((np.asarray(goals[0]) - wreck) * [1, 1, 0.5]))  # 1.19 m (ellipsoid)
    assert orch.vehicles[0].goal_blocked == (2, pytest.approx(clear_m))
    assert orch.vehicles[1].goal_blocked is None
    assert any(f"vehicle 0: its goal is {clear_m:.1f} m from lost vehicle 2" in t for _, _, t in orch.events)
    assert not orch._all_held(0.0)  # vehicle 1 is 3 m off its goal
    orch.vehicles[1].pos_enu_m = np.asarray(goals[1])
    assert orch._all_held(0.0)  # vehicle 0, 3 m off its blocked goal, is not waited for
    s = orch.summary(None)
    assert s["blocked_goals"] == {"0": {"by_vehicle": 2, "clearance_m": round(orch.vehicles[0].goal_blocked[1], 3)}}


def _assert_pin_avoided(decode, lost, others, r_min_m):
    """The others avoid lost vehicle ``lost``'s last known position from the pin on, as far as
    physics allows. A vehicle that trails the lost one through the same spot may be inside r_min
    of it when the pin arrives, or too fast to stop short of it (CI saw 0.97 m: 0.5 s behind at
    5.5 m/s); it must plan around the spot within 1 s (as obstacle point STATIC_ID_BASE + id:
    the orchestrator's pin, or already the stale rule's last known position) and be out of r_min
    within the time to brake from full speed and back off. A vehicle that had room to brake when
    the pin came never enters r_min of it."""
    from core.config import LIMITS
    from core.tick import STATIC_ID_BASE

    pin_id = STATIC_ID_BASE + lost
    t_pin = min(t for t, m in decode("/fleet/events") if "avoid its last known position" in m["message"]) / 1e9
    p_lost = decode(f"/vehicle/{lost}/pose")[-1][1]["pose"]["position"]
    pin = np.array([p_lost[k] for k in "xyz"])
    a, v_max = LIMITS.accel_max_mps2, LIMITS.vel_max_xy_mps
    settle_s = 2 * v_max / a + np.sqrt(2 * r_min_m / a)  # brake from v_max, back off r_min
    for i in others:
        steps = [(t / 1e9, m) for t, m in decode(f"/vehicle/{i}/dmpc") if t / 1e9 > t_pin]
        took = [t for t, m in steps if pin_id in m["stale_neighbours"]]
        assert took and took[0] - t_pin < 1.0, f"vehicle {i} did not plan around the pin within 1 s"
        t0, m0 = steps[0]
        rel = np.asarray(m0["pos_enu_m"]) - pin
        d0 = float(np.linalg.norm(rel))
        closing_mps = max(0.0, -float(np.dot(m0["vel_enu_mps"], rel)) / max(d0, 1e-9))
        room_m = d0 - r_min_m - closing_mps * (t0 - t_pin + 0.5) - closing_mps ** 2 / (2 * a)
        poses = [(t / 1e9, np.array([m["pose"]["position"][k] for k in "xyz"])) for t, m in decode(f"/vehicle/{i}/pose")]
        after = [(t, float(np.linalg.norm(p - pin))) for t, p in poses if t > t_pin]
        assert after
        if room_m > 0:
            assert min(d for _, d in after) >= r_min_m, (i, d0, closing_mps, min(after, key=lambda x: x[1]))
        late = [d for t, d in after if t > t_pin + settle_s]
        assert not late or min(late) >= r_min_m, (i, min(late))


def _children_of(pid):
    out = subprocess.run(["ps", "-eo", "pid,ppid,pgid,args"], capture_output=True, text=True).stdout
    return [ln for ln in out.splitlines()[1:] if str(pid) in ln.split()[1:3] and "ps -eo" not in ln]


def _alive(pids):
    alive = []
    for p in pids:
        try:
            os.kill(p, 0)
            with open(f"/proc/{p}/stat") as f:
                if f.read().split()[2] != "Z":
                    alive.append(p)
        except (ProcessLookupError, FileNotFoundError):
            pass
    return alive


def _descendants(pid):
    out = subprocess.run(["ps", "-eo", "pid,ppid"], capture_output=True, text=True).stdout
    kids = {}
    for ln in out.splitlines()[1:]:
        a, b = (int(x) for x in ln.split())
        kids.setdefault(b, []).append(a)
    res, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            res.append(c)
            todo.append(c)
    return res


def _cmdline(pid):
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return ""


@pytest.mark.timeout(90)
@pytest.mark.parametrize("sig, wait_for, code", [(signal.SIGINT, "phase transform", 130),
                                                  (signal.SIGTERM, "phase connecting", 143)])
def test_signal_stops_everything_within_5s_and_log_is_complete(tmp_path, sig, wait_for, code):
    log_path = tmp_path / "sig.mcap"
    inst = BASE_INSTANCE + (15 if sig == signal.SIGINT else 30)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([*GCS, "transform", *LOW, "--from", "I", "--to", "V", "-n", "4", "--backend", "builtin",
                          "--speedup", "8", "--force", "--instance", str(inst), "--log", str(log_path), "--quiet"],
                         cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    from gcs.runlog.reader import decode, read_log

    deadline = time.monotonic() + 60
    kids: set[int] = set()
    while time.monotonic() < deadline:
        kids |= set(_descendants(p.pid))
        if log_path.exists():
            try:
                log = read_log(log_path)
                if any(wait_for in m["message"] for _, m in decode(log, "/fleet/events")):
                    break
            except Exception:  # noqa: BLE001 - file being written
                pass
        time.sleep(0.2)
    else:
        p.kill()
        pytest.fail("the run never reached " + wait_for)
    kids |= set(_descendants(p.pid))
    cmdlines = [_cmdline(k) for k in kids]
    # 4 agents, and the simulators: one process per vehicle, or fewer serving several each
    assert sum("gcs.live.agent" in c for c in cmdlines) == 4, cmdlines
    assert sum("sitl.builtin" in c for c in cmdlines) >= 1, cmdlines
    t0 = time.monotonic()
    p.send_signal(sig)
    out, err = p.communicate(timeout=10)
    while _alive(kids) and time.monotonic() - t0 < 6:
        time.sleep(0.1)
    elapsed = time.monotonic() - t0
    assert not _alive(kids), f"left running: {_alive(kids)}"
    assert elapsed <= 5.0, elapsed
    assert p.returncode == code, err[-2000:]
    log = read_log(log_path)
    assert log.complete
    texts = [m["message"] for _, m in decode(log, "/fleet/events")]
    assert any("interrupted by" in t and "telling vehicles to land" in t for t in texts), texts[-5:]
    assert log.meta("summary")["exit_code"] == code


@pytest.mark.timeout(90)
def test_kill9_of_gcs_leaves_readable_log_and_no_orphans(tmp_path):
    log_path = tmp_path / "k9.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([*GCS, "transform", *LOW, "--from", "I", "--to", "V", "-n", "3", "--backend", "builtin",
                          "--speedup", "8", "--force", "--instance", str(BASE_INSTANCE + 45), "--log", str(log_path), "--quiet"],
                         cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=open(tmp_path / "stderr.txt", "w"))
    from gcs.runlog.reader import decode, read_log

    kids: set[int] = set()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        kids |= set(_descendants(p.pid))
        try:
            if log_path.exists() and any("phase transform" in m["message"]
                                         for _, m in decode(read_log(log_path), "/fleet/events")):
                break
        except Exception:  # noqa: BLE001
            pass
        time.sleep(0.2)
    kids |= set(_descendants(p.pid))
    time.sleep(1.0)
    p.kill()
    p.wait()
    t0 = time.monotonic()
    while _alive(kids) and time.monotonic() - t0 < 5:
        time.sleep(0.1)
    assert not _alive(kids)
    assert log_path.exists(), (tmp_path / "stderr.txt").read_text()[-2000:]
    log = read_log(log_path)
    assert not log.complete and log.message_count > 100
    assert decode(log, "/vehicle/0/pose") and decode(log, "/fleet/assignment")


def test_live_margin_never_puts_two_goal_slots_inside_each_others_planning_radius():
    from core.dmpc import DmpcConfig
    from core.config import LIVE
    from core.tick import live_collision_margin_m

    base = DmpcConfig()
    wide = np.array([[0, 0, 10], [10, 0, 10], [0, 10, 10]], dtype=float)
    assert live_collision_margin_m(wide, base) == LIVE.collision_margin_m
    tight = np.array([[0, 0, 10], [2.0, 0, 10], [0, 10, 10]], dtype=float)  # the M formation's 2 m pair
    m = live_collision_margin_m(tight, base)
    assert base.r_min_m + m == pytest.approx(1.9) and m >= base.collision_margin_m
    stacked = np.array([[0, 0, 10], [0, 0, 14]], dtype=float)  # 4 m vertically = 2 m scaled (c = 2)
    assert base.r_min_m + live_collision_margin_m(stacked, base) == pytest.approx(1.9)


@pytest.mark.timeout(150)
def test_an_agent_frozen_mid_transform_rejoins_and_everyone_arrives(tmp_path):
    """SIGSTOP of vehicle 1's agent process for 1.0 s of wall time (6 s of mission time at
    speedup 6) while the four vehicles cross in the middle, then SIGCONT: its vehicle flies its
    last setpoint meanwhile, the others avoid it, it is not lost, and all four arrive. (Speedup
    6 with the sleeps in wall time scaled to keep their mission time: 29 missed steps, truth
    3.10-4.09 m apart in the ellipsoid metric, the log 3.69-4.34 m, 6.9 % of steps late, in three
    runs; 9.6-9.8 s where speedup 4 took 13.5-14.1 s.)"""
    start = [[0, 0, 10], [16, 16, 10], [16, 0, 10], [0, 16, 10]]
    goal = [start[1], start[0], start[3], start[2]]
    (tmp_path / "s.json").write_text(json.dumps({"points_enu_m": start}))
    (tmp_path / "g.json").write_text(json.dumps({"points_enu_m": goal}))
    log_path = tmp_path / "freeze.mcap"
    truth = tmp_path / "truth"
    truth.mkdir()
    proc = subprocess.Popen(
        [*GCS, "transform", *FLY, "--from", str(tmp_path / "s.json"), "--to", str(tmp_path / "g.json"), "--assign", "fixed",
         "--backend", "builtin", "--speedup", "6", "--instance", str(BASE_INSTANCE + 20), "--log", str(log_path),
         "--json", "--no-land", "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "GCS_SIM_TRUTH_DIR": str(truth)})
    stderr_lines = []
    try:
        for line in proc.stderr:  # progress lines: wait for the transform to start
            stderr_lines.append(line)
            if line.startswith("phase transform"):
                break
        time.sleep(0.5)  # ~3 s of mission time in: the vehicles are closing on the middle
        agent = [p for p in _descendants(proc.pid) if "gcs.live.agent" in _cmdline(p) and " --vehicle 1 " in _cmdline(p) + " "]
        assert agent, "vehicle 1's agent process not found"
        os.kill(agent[0], signal.SIGSTOP)
        time.sleep(1.0)
        os.kill(agent[0], signal.SIGCONT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-3000:] + "".join(stderr_lines)[-2000:] + err[-3000:]
    s = json.loads(out)
    assert not s["lost_vehicles"] and s["max_final_error_m"] <= 0.5
    assert s["missed_steps"] >= 20  # the stall is counted: 6 s of mission time at 5 Hz, less the catch-up
    log, decode = _read(log_path)
    tt, pp = _poses(decode, 4)
    # both metrics, recomputed from the log; the frozen agent's vehicle is a gap there (it flew
    # on, unreported), so the simulators' truth log judges the whole flight
    v = verdict_from_tracks(SAFETY, tt, pp, max_gap_s=0.5)
    assert v.collision_free, v
    from gcs.analysis.truth import truth_verdict
    from core.frames import GeoPoint
    from gcs.live.orchestrator import DEFAULT_ORIGIN
    tv = truth_verdict(truth, GeoPoint(*DEFAULT_ORIGIN))
    assert tv.vehicles == 4 and tv.collision_free, tv
    # ... as `gcs analyze --truth` does, naming vehicles by id (their instances start at 20 + base)
    res = subprocess.run([*GCS, "analyze", str(log_path), "--truth", str(truth), "--json", "--no-baselines"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    at = json.loads(res.stdout)
    assert sorted(at["truth"]["vehicles"]) == [0, 1, 2, 3]
    assert at["truth"]["min_separation_m"] == pytest.approx(tv.min_euclidean_m, abs=1e-3)
    assert at["truth"]["min_separation_ellipsoid_m"] == pytest.approx(tv.min_scaled_m, abs=1e-3)
    assert at["checks"]["truth_separation"]["ok"] is True
    stale_seen = [m.get("stale_neighbours") or [] for i in (0, 2, 3) for _, m in decode(f"/vehicle/{i}/dmpc")]
    assert any(1 in sn for sn in stale_seen), "the others never saw vehicle 1 go silent"


def _fly_past_a_silent_hoverer(seed_fleet: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """Vehicle 1 hovers on vehicle 0's straight path and never publishes (its agent has not run
    a step: starved, or slow to get its goal). Returns (closest approach [m], 0's end, 0's goal)."""
    starts = [(0, 0, 10), (10, 0.3, 10)]
    goal0 = np.array([20.0, 0, 10])
    clock, agents, queues, _ = _fleet(starts, [goal0, starts[1]], speedup=6.0)

    async def fly() -> float:
        tasks = await _run_and_form(agents, queues, starts)
        fleet = [{"vehicle": i, "t_s": clock(), "pos_enu_m": a.link.pos.tolist(), "vel_enu_mps": [0.0, 0.0, 0.0]}
                 for i, a in enumerate(agents)]
        queues[0].put_nowait({"type": "goal", "goal_enu_m": goal0.tolist(), **({"fleet": fleet} if seed_fleet else {})})
        t0, closest = clock(), np.inf
        while clock() - t0 < 40.0 and agents[0].phase != "arrived":
            closest = min(closest, float(np.linalg.norm(agents[0].link.pos - agents[1].link.pos)))
            await asyncio.sleep(0.005)
        for q in queues:
            q.put_nowait({"type": "stop"})
        await asyncio.gather(*tasks)
        return closest

    closest = asyncio.run(fly())
    assert not agents[1].exchange.stats.sent  # 1 never published
    return closest, agents[0].link.pos.copy(), goal0


def test_a_neighbour_never_heard_is_avoided_where_the_orchestrator_last_saw_it():
    closest, end, goal = _fly_past_a_silent_hoverer(seed_fleet=True)
    assert closest >= SAFETY.r_min_m, closest
    assert np.linalg.norm(end - goal) < 0.5
    # and the seed is what kept it clear: without the fleet's positions, 0 flies through 1
    closest_blind, _, _ = _fly_past_a_silent_hoverer(seed_fleet=False)
    assert closest_blind < SAFETY.r_min_m, closest_blind


def test_orchestrator_reads_only_the_newest_of_a_backlog_of_telemetry():
    """A reader that fell behind its agent finds many telemetry lines at once: it parses the
    newest only (and counts the rest), and keeps every other report; the agent's lines start
    with the prefix the reader looks for."""
    from gcs.live.control import TELEMETRY_PREFIX, encode_line, read_json_batches

    line = encode_line  # as the agent sends
    tel = [{"type": "telemetry", "vehicle": 0, "t_s": float(k), "pos_enu_m": np.zeros(3)} for k in range(5)]
    assert line(tel[0]).startswith(TELEMETRY_PREFIX)
    backlog = b"".join([line(tel[0]), line({"type": "step", "vehicle": 0, "step": 1}), *map(line, tel[1:]),
                        line({"type": "phase", "vehicle": 0, "phase": "arrived"})])

    async def read() -> tuple[list, list]:
        r = asyncio.StreamReader()
        r.feed_data(backlog[:-7])  # the last line arrives in two pieces
        r.feed_data(backlog[-7:])
        r.feed_eof()
        skipped = []
        return [m async for m in read_json_batches(r, skipped.append, chunk_bytes=1 << 16)], skipped

    msgs, skipped = asyncio.run(read())
    assert [m["type"] for m in msgs] == ["step", "telemetry", "phase"]
    assert msgs[1]["t_s"] == 4.0 and sum(skipped) == 4

    # stopping: the heavy reports are dropped unparsed (as the agent writes them: "type" is not
    # always the first key), the phase change is kept
    from gcs.live.control import is_heavy

    step = {"status": "solved", "solve_ms": 1.0}
    step.update(type="step", vehicle=0)
    udp = {"sent": 3}
    udp.update(type="udp", vehicle=0)
    lines = [line(tel[0]), line(step), line(udp), line({"type": "phase", "vehicle": 0, "phase": "landed"})]
    assert [is_heavy(x) for x in lines] == [True, True, True, False]

    async def read_stopping() -> list:
        r = asyncio.StreamReader()
        r.feed_data(b"".join(lines))
        r.feed_eof()
        return [m async for m in read_json_batches(r, shed=is_heavy)]

    assert [m["type"] for m in asyncio.run(read_stopping())] == ["phase"]


def test_step_phases_spread_the_fleet_over_the_period():
    from gcs.live.orchestrator import step_phases

    singles = step_phases([[i] for i in range(4)])
    assert singles == {0: 0.0, 1: 0.25, 2: 0.5, 3: 0.75}
    packed = step_phases([[0, 1, 2], [3, 4, 5]])
    assert [round(packed[i], 6) for i in range(6)] == [0.0, round(1 / 3, 6), round(2 / 3, 6), round(1 / 6, 6), 0.5,
                                                       round(5 / 6, 6)]
    assert len(set(packed.values())) == 6 and all(0.0 <= p < 1.0 for p in packed.values())
    # a smaller last process: still no two agents of the host at one phase
    for k in (2, 3, 4, 5):
        groups = [list(range(i, min(i + k, 13))) for i in range(0, 13, k)]
        phases = step_phases(groups)
        assert len(phases) == 13 and len(set(round(p, 9) for p in phases.values())) == 13, (k, phases)
    clock = MissionClock(time.time(), 1.0)
    with pytest.raises(ConfigError, match="step_phase"):
        AgentConfig(0, (0,), "fake://0,0", (0.0, 0.0, 0.0), "00" * 32, clock.epoch_wall_s, 1.0, step_phase=1.0)

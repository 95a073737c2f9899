"""Preflight capacity (gcs.live.capacity): the estimate, the refusal, and --force."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from gcs.cli.main import app
from gcs.live.capacity import COSTS, estimate, machine_speed

runner = CliRunner()


def test_the_reference_machine_fits_what_flew_clean_and_refuses_what_did_not():
    """On the reference machine (2 cores, speed 1), grid -> O at speedup 1 (gcs bench live, and
    a --force run at 40): 13 and 25 vehicles flew with 0 late steps; 40 (two agent processes of
    20) had 3.95 % late; 50 had 29 % late."""
    ref = dict(cores=2, speed_factor=1.0)
    assert estimate(13, 1.0, **ref).fits
    assert estimate(25, 1.0, **ref).fits
    assert not estimate(40, 1.0, **ref).fits
    assert not estimate(50, 1.0, **ref).fits
    e = estimate(13, 1.0, **ref)
    assert 25 <= e.max_n < 40
    assert estimate(e.max_n, 1.0, **ref).fits and not estimate(e.max_n + 1, 1.0, **ref).fits
    assert f"fits up to {e.max_n}" in e.line() and "13 vehicles at speedup 1" in e.line()


def test_demand_grows_with_fleet_speedup_and_a_slower_machine():
    a = estimate(10, 1.0, cores=2, speed_factor=1.0)
    b = estimate(12, 1.0, cores=2, speed_factor=1.0)
    assert b.agents_cores > 1.2 * a.agents_cores  # the exchange grows as N²
    # beyond 16 vehicles the agents share processes: less per vehicle, still more in all
    assert estimate(17, 1.0, cores=2, speed_factor=1.0).agents_cores < estimate(16, 1.0, cores=2, speed_factor=1.0).agents_cores
    assert estimate(30, 1.0, cores=2, speed_factor=1.0).agents_cores > estimate(17, 1.0, cores=2, speed_factor=1.0).agents_cores
    assert estimate(10, 4.0, cores=2, speed_factor=1.0).demand_cores > a.demand_cores
    assert estimate(10, 1.0, cores=2, speed_factor=2.0).demand_cores == pytest.approx(2 * a.demand_cores)
    assert estimate(10, 1.0, cores=4, speed_factor=1.0).max_n > a.max_n
    real = estimate(10, 1.0, "ardupilot", cores=2, speed_factor=1.0)
    assert real.simulators_cores == pytest.approx(10 * (COSTS.ardupilot_fixed + COSTS.ardupilot_per_x))


def test_machine_speed_is_measured_here():
    f = machine_speed(max_age_s=0)
    assert 0.25 <= f <= 20.0


def test_machine_speed_is_reused_for_ten_minutes_on_this_host(tmp_path, monkeypatch):
    import dataclasses

    import gcs.live.capacity as capacity

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    readings = iter([0.9, 0.75, 2.0, 1.6, 1.2, 1.4])
    monkeypatch.setattr(capacity, "_measure_machine_speed", lambda model, repeats: next(readings))
    assert capacity.machine_speed() == 0.9 and (tmp_path / "formation-gcs" / "machine-speed.json").is_file()
    assert capacity.machine_speed() == 0.9  # re-used: not measured again
    assert capacity.machine_speed(max_age_s=0) == 0.75  # measured now, and kept
    assert capacity.machine_speed() == 0.75
    other = dataclasses.replace(COSTS, ref_step_cpu_s=2 * COSTS.ref_step_cpu_s)  # another yardstick
    assert capacity.machine_speed(other) == 2.0
    # slower than the reference: measured again, the faster kept (a disturbed reading is not re-used)
    assert capacity.machine_speed(other) == 1.6
    assert capacity.machine_speed(other) == 1.2
    assert capacity.machine_speed(other) == 1.2
    # an old reading is measured again
    doc = json.loads((tmp_path / "formation-gcs" / "machine-speed.json").read_text())
    doc["t_wall_s"] -= capacity.SPEED_CACHE_S + 1
    (tmp_path / "formation-gcs" / "machine-speed.json").write_text(json.dumps(doc))
    monkeypatch.setattr(capacity, "_measure_machine_speed", lambda model, repeats: 1.5)
    assert capacity.machine_speed(other) == 1.5


def test_a_fleet_that_does_not_fit_is_refused_in_one_line_and_force_flies_it(tmp_path, monkeypatch):
    import gcs.live.capacity as capacity

    monkeypatch.setattr(capacity, "machine_speed", lambda *a, **k: 1.0)  # the reference machine's costs
    monkeypatch.setattr(capacity, "other_load", lambda *a, **k: capacity.NO_OTHER_LOAD)  # an idle machine
    log = tmp_path / "x.mcap"
    # at 4 m (not the default 10 m): the forced run flies slowed, in slow motion, and the shorter
    # take-off took it from 9.4 s of wall time to 8.5 s here
    base = ["transform", "--from", "line", "--to", "V", "-n", "4", "--backend", "fake", "--speedup", "4",
            "--altitude", "4", "--log", str(log), "--quiet", "--no-land", "--instance", "95"]
    r = runner.invoke(app, [*base, "--cores", "0.6"])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert lines[-1].startswith("error:") and "Traceback" not in r.output
    assert "4 vehicles" in lines[-1] and "fits up to" in lines[-1] and "--force" in lines[-1]
    assert not log.exists()  # nothing started
    # so far over that even slowed to the governor's floor it would starve: refused with --force too
    r = runner.invoke(app, [*base, "--cores", "0.2", "--force"])
    assert r.exit_code == 2, r.output
    last = [ln for ln in r.output.strip().splitlines() if ln.strip()][-1]
    assert last.startswith("error:") and "not even with --force" in last and "--force flies up to" in last
    assert not log.exists()
    r = runner.invoke(app, [*base, "--cores", "0.6", "--force", "--json"])
    assert r.exit_code == 0, r.output[-3000:]
    s = json.loads(r.stdout)
    assert s["ok"] and s["collision_free"] and s["capacity"]["forced"] and not s["capacity"]["fits"]
    # over capacity, it starts slowed (in slow motion: speeds, steps and their CPU), and says so
    first = s["speed_changes"][0]
    assert first["steps"] == 0 and first["scale"] < 1 and s["min_speed_scale"] <= first["scale"]
    assert "starts slowed" in " ".join(r.output.split())


def test_the_calibration_cannot_claim_more_than_the_trusted_slowdown(monkeypatch):
    """A transient ×3 reading of the micro-benchmark would refuse the paper's 13 vehicles on a
    machine that flies them with 1.0 core: the estimate trusts it up to ×1.5."""
    from gcs.live import capacity

    monkeypatch.setattr(capacity, "other_load", lambda *a, **k: capacity.NO_OTHER_LOAD)  # an idle machine
    monkeypatch.setattr(capacity, "machine_speed", lambda model=capacity.COSTS: 3.0)
    est = capacity.estimate(13, 1.0, "builtin", cores=2)
    assert est.speed_factor == capacity.SPEED_TRUSTED and est.fits
    monkeypatch.setattr(capacity, "machine_speed", lambda model=capacity.COSTS: 0.8)
    assert capacity.estimate(13, 1.0, "builtin", cores=2).speed_factor == 0.8
    assert not capacity.estimate(60, 1.0, "builtin", cores=2).fits


def test_an_over_capacity_fleet_starts_slowed_as_far_as_its_dilated_agents_need():
    from gcs.live.capacity import start_scale

    def sc(n: int) -> float:
        return start_scale(estimate(n, 1.0, "builtin", cores=2, speed_factor=1.0), 0.2)

    assert sc(13) == 1.0  # fits: full speed
    # 40: its CPU fits, but an agent process of 20 runs more steps than agent_process_steps_max:
    # over capacity, started slowed until they fit (and each leg at the governor's floor)
    forty = estimate(40, 1.0, "builtin", cores=2, speed_factor=1.0)
    assert forty.demand_cores < forty.usable_cores and not forty.fits and not forty.fits_processes
    assert "an agent process's steps would need" in forty.line()
    mid = sc(40)
    assert 0.2 < mid < 0.9
    assert sc(50) < mid  # more vehicles, slower
    assert sc(100) == 0.2  # nothing fits: the floor


def test_the_largest_fleet_that_fits_is_found_past_the_packing_regimes():
    """Packed agents (past 16 vehicles) cost less than solo ones, so demand is not monotone in n:
    max_n is the largest that fits in any regime, never below a fleet that fits."""
    from gcs.live.capacity import OtherLoad

    one_hog = OtherLoad(1, 1.0, saturated=True)
    for kw in (dict(speed_factor=1.5, others=one_hog), dict(speed_factor=1.0), dict(speed_factor=1.3)):
        fitting = [n for n in range(1, 120) if estimate(n, 1.0, cores=2, **kw).fits]
        assert fitting and estimate(5, 1.0, cores=2, **kw).max_n == max(fitting)
    real = [n for n in range(1, 30) if estimate(n, 1.0, "ardupilot", cores=1, speed_factor=1.0).fits]
    assert estimate(3, 1.0, "ardupilot", cores=1, speed_factor=1.0).max_n == max(real)


def test_agents_are_packed_earlier_beside_ardupilot_sitl():
    from gcs.live.capacity import auto_agents_per_process

    assert auto_agents_per_process(13, 2) == 1  # embedded: one process each, as on companion computers
    assert auto_agents_per_process(13, 2, "ardupilot") == 7  # beside 13 arducopter processes: two of 7
    assert auto_agents_per_process(8, 2, "ardupilot") == 1
    assert auto_agents_per_process(40, 2) == 20


def test_fair_shares_water_fill_the_cores():
    from gcs.live.capacity import fair_shares

    assert fair_shares([0.2, 0.3], 1.6) == [0.2, 0.3]  # room for all: what each needs
    got = fair_shares([0.5, 0.5, 1.0, 1.0, 0.2], 1.6)  # two agent processes, two hogs, a simulator
    assert got[4] == pytest.approx(0.2) and got[:4] == pytest.approx([0.35] * 4)
    assert sum(got) == pytest.approx(1.6)
    assert fair_shares([3.0], 2.0) == [1.0]  # one process runs on one core at most


def test_cpu_hogs_count_against_few_big_processes_not_many_small_ones():
    """Two busy loops on the 2 cores (measured: 13 vehicles in 27 small processes flew with 0
    late steps beside them; 40 in two agent processes of 20 ran 6–14 % late and 2 runs in 7
    came below r_min, while the estimate, blind to the load, passed them)."""
    from gcs.live.capacity import OtherLoad, forced_max_n, start_scale

    ref = dict(cores=2, speed_factor=0.85)  # this VM's reading in those runs: x0.84-0.98
    hogs = OtherLoad(2, 2.0, saturated=True)
    assert estimate(32, 1.0, **ref).fits  # idle: fits (it flew safely so)
    busy = estimate(32, 1.0, **ref, others=hogs)
    assert not busy.fits and busy.max_n < 32 and "2 busy tasks" in busy.line()
    assert 0.2 < start_scale(busy, 0.2) < 1.0  # --force starts it slowed, its agents fitting
    # slowed, --force still flies a fleet past what fits at full speed, but fewer than when idle:
    # the hogs count at the floor too (a packed process's steps come in a burst each period)
    assert busy.max_n < forced_max_n(busy, 0.2) < forced_max_n(estimate(32, 1.0, **ref), 0.2)
    assert estimate(13, 1.0, **ref, others=hogs).fits  # 13 small processes get what they need
    # beside one busy loop 20 vehicles in two processes fit (flown: 0 % late before a stall);
    # 40 do not (flown at full speed: 41-48 % of the first windows' steps late)
    one_hog = OtherLoad(1, 1.0, saturated=True)
    assert estimate(20, 1.0, **ref, others=one_hog).fits
    assert not estimate(40, 1.0, cores=2, speed_factor=0.88, others=one_hog).fits
    # light tasks (0.1 core each) take only what they use: 32 (0.86 cores, its two agent
    # processes' steps in bursts) fits beside two of them, not beside six
    assert estimate(32, 1.0, **ref, others=OtherLoad(2, 0.2)).fits
    assert not estimate(32, 1.0, **ref, others=OtherLoad(6, 0.6)).fits


def test_other_load_sees_busy_loops_and_an_idle_machine(monkeypatch):
    import subprocess
    import sys
    import time

    from gcs.live.capacity import cores_available, other_load

    idle = other_load()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(cores_available())]
    try:
        time.sleep(0.3)
        busy = other_load()
    finally:
        for p in hogs:
            p.kill()
            p.wait()
    assert busy.tasks >= max(1, idle.tasks) and busy.cores >= 0.8 * cores_available() and busy.saturated
    assert busy.cores > idle.cores + 0.5


def test_the_planner_s_cost_counts_and_the_estimate_keeps_the_costs_it_was_made_with(tmp_path):
    """The autopilot model and the planes' rows add their CPU a step to every agent's demand,
    not to the per-process step limit (fitted to the paper's planner); an estimate carries its
    costs, so the --force scale and limit are the planner's too; a transform's preflight counts
    the planner it flies."""
    from gcs.live.capacity import MODEL_STEP_EXTRA_CPU_S, PLANES_STEP_EXTRA_CPU_S, forced_max_n, start_scale
    from gcs.live.orchestrator import TransformConfig, preflight

    ref = dict(cores=2, speed_factor=1.0)
    both = COSTS.for_planner(True, "planes")
    assert both.step_extra_cpu_s == pytest.approx(MODEL_STEP_EXTRA_CPU_S + PLANES_STEP_EXTRA_CPU_S)
    assert COSTS.for_planner(False, "paper") == COSTS and 0 < PLANES_STEP_EXTRA_CPU_S < MODEL_STEP_EXTRA_CPU_S
    for n in (13, 25, 40):
        a, b = estimate(n, 1.0, **ref), estimate(n, 1.0, **ref, model=both)
        extra = n * 5.0 * both.step_extra_cpu_s
        assert b.agents_cores == pytest.approx(a.agents_cores + extra)
        assert (b.simulators_cores, b.orchestrator_cores, b.process_steps_cores) == pytest.approx(
            (a.simulators_cores, a.orchestrator_cores, a.process_steps_cores))
        assert b.model is both and a.model is COSTS
    many_a, many_b = estimate(68, 1.0, **ref), estimate(68, 1.0, **ref, model=both)
    assert start_scale(many_b, 0.2) <= start_scale(many_a, 0.2)
    assert forced_max_n(many_b, 0.2) < forced_max_n(many_a, 0.2)
    assert forced_max_n(many_b, 0.2) == forced_max_n(many_a, 0.2, both)

    def extra(**kw):
        cfg = TransformConfig(start="grid", goal="O", n=13, backend="fake", log_path=str(tmp_path / "x.mcap"), **kw)
        return preflight(cfg).capacity.model.step_extra_cpu_s

    assert extra(autopilot_model="prior") == MODEL_STEP_EXTRA_CPU_S and extra(autopilot_model="none") == 0.0
    assert extra(autopilot_model="none", collision_rows="planes") == PLANES_STEP_EXTRA_CPU_S

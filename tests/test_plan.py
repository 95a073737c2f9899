"""``gcs plan`` and ``gcs bench dmpc`` through the CLI (issue 3)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from gcs.cli.main import app

runner = CliRunner()

_KEYS = (
    "collision_free", "min_separation_m", "min_scaled_separation_m", "all_arrived", "arrival_time_s",
    "max_final_error_m", "steps", "infeasible_steps", "solve_ms_p50", "solve_ms_p99",
)


def _run(*args: str):
    return runner.invoke(app, list(args))


def test_plan_rows_planes_is_the_planner_that_flies_and_is_logged(tmp_path: Path) -> None:
    """``--rows planes`` plans with half-gap rows at every conflicting step (as logged in the
    run's config) and still flies swap4 collision-free; the default logs the paper's rows."""
    from gcs.analysis.analyze import load_run

    for rows, share, every in (("planes", 0.5, True), ("paper", 1.0, False)):
        log = tmp_path / f"{rows}.mcap"
        res = _run("plan", "--scenario", "swap4", "--rows", rows, "--json", "--log", str(log))
        assert res.exit_code == 0, res.output
        out = json.loads(res.stdout)
        assert out["collision_free"] is True and out["all_arrived"] is True
        dmpc = load_run(log).metadata["config"]["run"]["dmpc"]
        assert dmpc["collision_share"] == share and dmpc["rows_every_step"] is every


def test_plan_swap4_json_log_and_plots(tmp_path: Path) -> None:
    log = tmp_path / "logs" / "swap4.mcap"
    plots = tmp_path / "plots"
    res = _run("plan", "--scenario", "swap4", "--json", "--log", str(log), "--plots", str(plots))
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    for key in _KEYS:
        assert key in out
    assert out["collision_free"] is True and out["all_arrived"] is True
    assert out["min_scaled_separation_m"] >= 1.5 and out["max_final_error_m"] <= 0.1
    assert out["infeasible_steps"] == 0 and out["steps"] > 50
    assert out["solve_ms_p50"] > 0
    # plots: every figure written, non-trivial PNGs
    names = sorted(p.name for p in plots.iterdir())
    assert names == sorted(
        ["trajectories_3d.png", "distances.png", "velocity_x.png", "velocity_y.png",
         "displacement_x.png", "displacement_y.png", "displacement_z.png"]
    )
    assert all((plots / n).read_bytes()[:4] == b"\x89PNG" and (plots / n).stat().st_size > 5000 for n in names)
    # the MCAP log holds every vehicle step with the planner's own result
    from mcap.reader import make_reader

    with open(log, "rb") as f:
        reader = make_reader(f)
        counts: dict[str, int] = {}
        first_dmpc = None
        for _schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/vehicle/0/dmpc" and first_dmpc is None:
                first_dmpc = json.loads(message.data)
    assert counts["/vehicle/0/dmpc"] == out["steps"]
    assert counts["/vehicle/3/pose"] == out["steps"] + 1
    assert first_dmpc["status"] == "solved" and len(first_dmpc["pred_pos_enu_m"]) == 15


def test_plan_from_to_uses_the_ga_assignment() -> None:
    res = _run("plan", "--from", "M", "--to", "A", "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["n"] == 13 and out["collision_free"] and out["all_arrived"]


def test_plan_flies_generated_formations_at_the_altitude_given() -> None:
    from gcs.plan.run import build_scenario

    sc = build_scenario(None, "line", "V", 5, altitude_m=4.0)
    assert np.allclose(sc.start_enu_m[:, 2], 4.0) and np.allclose(sc.goal_enu_m[:, 2], 4.0)
    assert np.allclose(build_scenario(None, "line", "V", 5).goal_enu_m[:, 2], 10.0)


def test_plan_human_output() -> None:
    res = _run("plan", "--from", "line", "--to", "circle", "-n", "5")
    assert res.exit_code == 0, res.output
    assert "collision_free" in res.stdout and "OK" in res.stdout


def test_plan_refuses_an_impossible_spacing_up_front() -> None:
    """n-to-a at k_tight 1: the start formation itself is closer than r_min in the scaled metric:
    one line before planning, naming the pair, the distance and the smallest k_tight that flies;
    at k_tight 1.5 (exactly r_min) the vehicles could not all arrive either."""
    res = _run("plan", "--scenario", "n-to-a", "--k-tight", "1", "--json", "--max-time", "4")
    assert res.exit_code == 2, res.output
    err = res.output.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    assert "start formation" in err and "1.00 m apart in the ellipsoid metric" in err and "infeasible" in err
    assert "smallest --k-tight that flies is 1.85" in err
    res = _run("plan", "--scenario", "n-to-a", "--k-tight", "1.5", "--json", "--max-time", "4")
    assert res.exit_code == 2 and "cannot all arrive" in res.output, res.output
    # and with a smaller r_min the same spacing flies: the check uses the planner's own r_min
    res = _run("plan", "--scenario", "n-to-a", "--k-tight", "1", "--r-min", "0.5", "--json", "--max-time", "1")
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize(
    "args,needle",
    [
        ((), "--scenario"),
        (("--scenario", "swap4", "--from", "M"), "not both"),
        (("--scenario", "nope"), "unknown scenario"),
        (("--from", "M"), "--to"),
        (("--scenario", "swap4", "-n", "4"), "-n"),
        (("--scenario", "n-to-a", "--k-tight", "-1"), "k-tight"),
        (("--scenario", "swap4", "--log", "run.txt"), ".mcap"),
        (("--from", "nosuchformation", "--to", "A"), "nosuchformation"),
        (("--scenario", "swap4", "--conflict-steps", "bogus"), "conflict-steps"),
        (("--scenario", "swap4", "--rows", "bogus"), "--rows"),
        (("--scenario", "swap4", "--r-min", "0"), "r-min"),
        (("--scenario", "swap4", "--max-time", "-3"), "max-time"),
        (("--scenario", "swap4", "--solver", "osqp"), "solver"),
        (("--scenario", "swap4", "--vehicle-model", "quadrotor"), "vehicle-model"),
        (("--scenario", "swap4", "--stall", "0-1@2"), "IDS@T+S"),
        (("--scenario", "swap4", "--stall", "0-7@2+1"), "0..3"),
        (("--scenario", "swap4", "--stall", "1@0+1"), "> 0 s"),
        (("--from", "line", "--to", "V", "-n", "5", "--altitude", "1"), "--altitude"),
        (("--scenario", "swap4", "--altitude", "5"), "--altitude"),
        (("--from", "M", "--to", "A", "--altitude", "30"), "--altitude applies to generated"),
    ],
)
def test_plan_bad_input_exits_2_with_one_line(args: tuple[str, ...], needle: str) -> None:
    res = _run("plan", *args)
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], res.stderr
    assert "Traceback" not in res.output


def test_plan_log_into_a_directory_is_refused(tmp_path: Path) -> None:
    d = tmp_path / "x.mcap"
    d.mkdir()
    res = _run("plan", "--scenario", "swap4", "--log", str(d))
    assert res.exit_code == 2 and "directory" in res.stderr


def test_bench_dmpc_small_json() -> None:
    # in its own process: the two-job row's spawned workers leave multiprocessing's resource
    # tracker running beside the process that started them (tests elsewhere count our children)
    import subprocess
    import sys

    res = subprocess.run(
        [sys.executable, "-m", "gcs", "bench", "dmpc", "--trials", "2", "--sizes", "6", "--no-variants",
         "--speed-scenarios", "swap4", "--json", "--time-limit", "40"],
        cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout)
    speed, piqp_only = out["speed"]  # --no-variants: the default, then PIQP every step, side by side
    for row in (speed, piqp_only):
        assert row["solver"] == "dense" and row["qp_mode"] == "update" and row["vehicle_steps"] > 300
        assert 0 < row["total_ms_p50"] <= row["total_ms_p99"] <= row["total_ms_max"]
    assert speed["hot_start"] and not piqp_only["hot_start"]
    assert 0.3 < speed["hot_share"] <= 1 and piqp_only["hot_share"] == 0 and piqp_only["iterations_p50"] > 0
    assert speed["vehicle_steps"] == piqp_only["vehicle_steps"]  # the same flight
    one, two = out["scale"]  # --jobs 1,2 (the default): the single-core path, then both cores
    assert (one["jobs"], two["jobs"]) == (1, 2)
    for scale in (one, two):
        assert scale["n"] == 6 and scale["trials"] == 2 and 0 <= scale["success"] <= 2
        assert scale["mean_cpu_s"] > 0 and np.isfinite(scale["min_scaled_separation_m"]) and scale["batch_wall_s"] > 0
    # trials flown at once are the same transitions, to the bit
    same = ("success", "collision_free", "arrived", "mean_transition_s", "min_scaled_separation_m", "fallback_steps")
    assert {k: one[k] for k in same} == {k: two[k] for k in same}


@pytest.mark.parametrize(
    "args",
    [("--trials", "0"), ("--sizes", "a,b"), ("--sizes", "1"), ("--time-limit", "0"), ("--speed-scenarios", "zz"),
     ("--speed-scenarios", "n-to-a@x"), ("--jobs", "0"), ("--jobs", "1,x")],
)
def test_bench_dmpc_bad_input(args: tuple[str, ...]) -> None:
    res = _run("bench", "dmpc", *args)
    assert res.exit_code == 2 and res.stderr.startswith("error:")


def test_plan_with_the_arducopter_model_flies_the_embedded_copters() -> None:
    """``--vehicle-model arducopter``: the same ticks fly the embedded simulator's copters in
    process, planned as a live fleet plans (its margin). Planned without the autopilot model
    (the default), the copters lag and shape their acceleration, so the ticks see tracking
    errors (the double integrator has none) and the fleet arrives later; it stays apart in both
    metrics and arrives. With the model the prediction is what they fly."""
    ideal = json.loads(_run("plan", "--scenario", "swap4", "--json").stdout)
    res = _run("plan", "--scenario", "swap4", "--json", "--vehicle-model", "arducopter")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    modelled = json.loads(_run("plan", "--scenario", "swap4", "--json", "--vehicle-model", "arducopter",
                               "--autopilot-model", "prior").stdout)
    # planning with the copters' loop, the planner predicts what they fly ('none' is the default)
    assert modelled["collision_free"] is True and modelled["all_arrived"] is True
    assert modelled["max_tracking_error_m"] < 0.25 * out["max_tracking_error_m"], (modelled, out)
    none = json.loads(_run("plan", "--scenario", "swap4", "--json", "--vehicle-model", "arducopter",
                           "--autopilot-model", "none").stdout)
    assert none["min_scaled_separation_m"] == out["min_scaled_separation_m"]
    assert out["vehicle_model"] == "arducopter" and ideal["vehicle_model"] == "double-integrator"
    assert out["collision_free"] is True and out["all_arrived"] is True and out["max_final_error_m"] <= 0.3
    assert out["min_scaled_separation_m"] >= 1.5 and out["separation"]["collision_free"] is True
    assert ideal["max_tracking_error_m"] == 0.0 and out["max_tracking_error_m"] > 0.1
    assert out["collision_margin_m"] == pytest.approx(1.0) and ideal["collision_margin_m"] == pytest.approx(0.35)
    assert out["arrival_time_s"] > ideal["arrival_time_s"] + 1.0


def test_a_low_formation_of_embedded_copters_stays_above_the_ground() -> None:
    """13 embedded copters grid -> O at 4 m (the live floor 2 m above the ground), no stall: the
    vehicles dodge downwards, and before the planner braked as ArduCopter does (|a_z| at
    WPNAV_ACCEL_Z, the floor led by the autopilot's braking) a copter lagged its plan and came to
    0.34 m above the ground. The ground counts: ``min_z_enu_m`` is the lowest any copter came."""
    res = _run("plan", "--from", "grid", "--to", "O", "-n", "13", "--altitude", "4", "--json",
               "--vehicle-model", "arducopter")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["collision_free"] is True and out["all_arrived"] is True and out["max_final_error_m"] <= 0.3
    assert out["min_z_enu_m"] >= 1.5, out["min_z_enu_m"]


def test_the_arducopter_model_takes_off_to_the_start_and_flies_a_plan() -> None:
    """sitl.builtin.model: every copter hovers at its start slot after reset; fed a plan that
    flies 10 m east, it gets there, lagging the plan on the way (its controller shapes the
    acceleration at PSC_JERK_XY) and never faster than the plan's speed by much."""
    from core.tick import ControlTick
    from sitl.builtin.model import ArduCopterModel

    model = ArduCopterModel()
    start = np.array([[0.0, 0.0, 10.0], [0.0, 8.0, 14.0]])
    pos, vel = model.reset(start)
    np.testing.assert_allclose(pos, start, atol=0.05)
    assert np.abs(vel).max() < 0.05
    ticks = [ControlTick(i) for i in range(2)]
    goal = start + [10.0, 0.0, 0.0]
    lag, speed = 0.0, 0.0
    for k in range(100):
        t = 0.2 * k
        outs = [tick.step(t, pos[i], vel[i], goal[i]) for i, tick in enumerate(ticks)]
        lag = max(lag, max(o.tracking_error_m for o in outs))
        flight = model.fly(t, 0.2, [o.plan for o in outs])
        assert flight.pos_enu_m.shape == (20, 2, 3)
        pos, vel = flight.end_pos_enu_m, flight.end_vel_enu_mps
        speed = max(speed, float(np.linalg.norm(vel, axis=1).max()))
    np.testing.assert_allclose(pos, goal, atol=0.3)
    assert 0.02 < lag < 1.5 and speed <= 5.0 * 1.1


def test_a_stalled_group_flies_its_last_plans_on_and_is_avoided_offline() -> None:
    """``OfflineConfig.stall`` (``gcs plan --stall``): the stopped computers' ticks do not step
    and publish nothing, so their neighbours see them late, then stale; their vehicles fly their
    last plans on (the double integrator exactly); the others keep clear, and the stopped ones
    re-plan from their measurement when they come back."""
    from core.dmpc import DmpcConfig
    from core.offline import OfflineConfig, StallFault, simulate
    from core.scenarios import get_scenario
    from core.tick import Plan
    from gcs.catalog import library

    sc = get_scenario("swap4", library=library())
    cfg = DmpcConfig()
    seen: dict[int, list] = {}
    res = simulate(sc, cfg, OfflineConfig(stall=StallFault((1, 0), 1.0, 2.0)),
                   on_step=lambda t, pos, vel, steps: seen.setdefault(int(round(t / cfg.h_s)), list(steps)))
    assert res.collision_free and res.all_arrived
    k0, k1 = int(round(1.0 / cfg.h_s)), int(round(3.0 / cfg.h_s))
    # stopped from t = 1.0 to 3.0 s: vehicles 0 and 1 kept the plan of t = 0.8 s, 2 and 3 planned on
    assert [s.t_s for s in seen[k0 + 2]] == pytest.approx([0.8, 0.8, 1.4, 1.4])
    assert [s.t_s for s in seen[k1]] == pytest.approx([3.0] * 4)
    assert res.vehicle_steps == 4 * res.steps - 2 * (k1 - k0)
    # ... and their vehicles flew that plan on, exactly
    for i in (0, 1):
        plan = Plan.from_step(seen[k0 - 1][i], res.pos_enu_m[k0 - 1, i], res.vel_enu_mps[k0 - 1, i])
        for k in range(k0, k1 + 1):
            np.testing.assert_allclose(res.pos_enu_m[k, i], plan.sample(k * cfg.h_s)[0], atol=1e-6)
    # back, each knew it had stalled and planned from its measurement (the exact model has no other reset)
    assert res.resets == 2 and simulate(sc, cfg).resets == 0


def test_the_setpoint_timing_bench_flies_each_lead_and_rows(tmp_path) -> None:
    """bench/setpoint_timing.py: the offline copters with their setpoints led by each lead, one
    run per row scheme and lead, figures in both metrics; a lead changes the flight; a bad lead
    is one line, exit 2."""
    import subprocess
    import sys

    script = Path(__file__).resolve().parent.parent / "bench" / "setpoint_timing.py"
    r = subprocess.run([sys.executable, str(script), "--from", "line", "--to", "grid", "-n", "4", "--leads", "0,100",
                        "--rows", "paper", "--json"], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    runs = json.loads(r.stdout)
    assert [(x["rows"], x["lead_ms"]) for x in runs] == [("paper", 0.0), ("paper", 100.0)]
    assert all(x["min_separation_m"] >= x["min_scaled_separation_m"] > 0.0 and x["all_arrived"] for x in runs)
    assert runs[0]["max_tracking_error_m"] != runs[1]["max_tracking_error_m"]
    bad = subprocess.run([sys.executable, str(script), "--leads", "0,x"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and bad.stderr.startswith("error: --leads")


def test_the_stall_sweep_flies_each_case_and_names_the_worst(tmp_path) -> None:
    """bench/stall_sweep.py: the set's cases flown offline (here 5 vehicles, one case each way),
    one row per case in both metrics, the worst named; a bad size is one line, exit 2."""
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    script = root / "bench" / "stall_sweep.py"
    r = subprocess.run([sys.executable, str(script), "--set", "quick", "-n", "5", "--to", "line", "--jobs", "2",
                        "--json"], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(r.stdout)
    assert [c["case"] for c in doc["cases"]] == ["even@2+3", "0-1@3+3", "1-2@3+3"]
    seps = [c["min_scaled_separation_m"] for c in doc["cases"]]
    assert doc["worst_scaled_separation_m"] == min(seps) and all(0.0 < x < 100.0 for x in seps)
    assert all(c["min_separation_m"] >= c["min_scaled_separation_m"] - 1e-9 for c in doc["cases"])
    assert doc["inside_r_min"] == sum(1 for c in doc["cases"] if c["min_scaled_separation_m"] < 1.5)
    # how low any vehicle came: the formations fly at 10 m, the live floor is 2 m
    assert all(1.0 < c["min_z_enu_m"] <= 10.0 for c in doc["cases"]), [c["min_z_enu_m"] for c in doc["cases"]]
    assert doc["lowest_z_enu_m"] == min(c["min_z_enu_m"] for c in doc["cases"]) and doc["near_ground"] == 0
    bad = subprocess.run([sys.executable, str(script), "-n", "1"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and bad.stderr.startswith("error:")
    # the set across two scenarios: each case in each, counted per scenario
    r = subprocess.run([sys.executable, str(script), "--set", "quick", "-n", "5", "--across", "grid:line,line:grid",
                        "--json"], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    both = json.loads(r.stdout)
    assert [c["scenario"] for c in both["cases"]] == ["grid->line"] * 3 + ["line->grid"] * 3
    assert both["cases"][:3] == [dict(c, wall_s=b["wall_s"]) for c, b in zip(doc["cases"], both["cases"][:3])]
    assert sum(both["inside_r_min_by_scenario"].values()) == both["inside_r_min"]
    bad = subprocess.run([sys.executable, str(script), "--across", "grid"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--across" in bad.stderr
    # a planner variant reaches every case's planner, and is recorded; a bad one is one line
    r = subprocess.run([sys.executable, str(script), "--set", "quick", "-n", "5", "--to", "line", "--dmpc", "r_min_m=2",
                        "--json"], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    var = json.loads(r.stdout)
    assert var["dmpc"] == {"r_min_m": 2} and doc["dmpc"] == {}
    assert [c["r_min_m"] for c in var["cases"]] == [2.0] * 3 and [c["r_min_m"] for c in doc["cases"]] == [1.5] * 3
    for arg, msg in (("nosuch=1", "with a DmpcConfig field, got 'nosuch=1'"),
                     ("contingency_s=-1", "contingency_s must be > 0")):
        bad = subprocess.run([sys.executable, str(script), "--dmpc", arg], capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and msg in bad.stderr, bad.stderr


def test_a_stalled_run_gets_the_time_its_stall_holds_the_fleet_back() -> None:
    """Offline, the estimated time limit grows by twice the time until a stall ends (a stalled
    40-vehicle circle -> grid took 46.8 s against a 42 s estimate); a given limit stands."""
    from core.dmpc import DmpcConfig
    from core.offline import OfflineConfig, StallFault, estimate_time_limit_s, run_time_limit_s
    from core.scenarios import get_scenario
    from gcs.catalog import library

    sc, cfg = get_scenario("swap4", library=library()), DmpcConfig()
    base = estimate_time_limit_s(sc, cfg)
    assert run_time_limit_s(sc, cfg, OfflineConfig()) == base
    stall = StallFault((0, 1), 3.0, 2.0)
    assert run_time_limit_s(sc, cfg, OfflineConfig(stall=stall)) == pytest.approx(base + 10.0)
    assert run_time_limit_s(sc, cfg, OfflineConfig(stall=stall, max_time_s=12.0)) == 12.0


def test_our_processes_run_one_blas_thread_unless_the_user_says_otherwise():
    """gcs sets one BLAS thread before numpy loads (a 24x24 matrix exponential took 7.9 ms on two
    threads and 0.14 ms on one); a user's own setting is kept."""
    import os
    import subprocess
    import sys

    code = "import gcs, numpy, os; print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    root = str(Path(__file__).resolve().parent.parent)
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=root, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "1"]
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "3"}, cwd=root,
                         capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["3", "1"]


def test_the_plan_digest_is_the_same_for_the_same_plans_and_changes_with_them(tmp_path) -> None:
    """bench/plan_digest.py: a case's digest is the same from two processes, changes when one
    planner setting does; an unknown case is one line, exit 2."""
    import dataclasses
    import importlib.util
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    script = root / "bench" / "plan_digest.py"
    runs = [subprocess.run([sys.executable, str(script), "swap4", "--json"], capture_output=True, text=True,
                           timeout=120, cwd=tmp_path) for _ in range(2)]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr[-2000:]
    docs = [json.loads(r.stdout) for r in runs]
    assert list(docs[0]) == ["swap4"] and len(docs[0]["swap4"]["digest"]) == 16
    assert docs[0]["swap4"]["digest"] == docs[1]["swap4"]["digest"]
    spec = importlib.util.spec_from_file_location("plan_digest", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    sc, cfg, sim, model = mod._cases()["swap4"]()
    assert mod.digest(sc, cfg, sim, model)["digest"] == docs[0]["swap4"]["digest"]
    assert mod.digest(sc, dataclasses.replace(cfg, r_min_m=1.6), sim, model)["digest"] != docs[0]["swap4"]["digest"]
    bad = subprocess.run([sys.executable, str(script), "nosuch"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "unknown case 'nosuch'" in bad.stderr

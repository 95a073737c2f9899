"""The autopilot model (core.autopilot) and `gcs sitl identify`.

The embedded simulator's copters are flown in process (sitl.builtin.model.record_maneuvers) for
the model tests, and over MAVLink by the command for the end-to-end test; real ArduPilot SITL
only with ARDUPILOT_SITL set.
"""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from core.autopilot import PRIOR_WEIGHT_M, AutopilotModel, evaluate, fit_model, maneuvers, prior_model, simulate
from core.errors import ConfigError, InputError
from gcs.cli.main import app
from sitl.builtin.model import record_maneuvers
from sitl_instances import lease

runner = CliRunner()
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def embedded_pv():
    """Fitted and held-out responses of an embedded copter under position+velocity setpoints."""
    return record_maneuvers(maneuvers("train")), record_maneuvers(maneuvers("test"), seed=7)


@pytest.fixture(scope="module")
def fitted(embedded_pv):
    """The model fitted to the training responses, scored on all (one fit, ~10 s, for the tests
    that need it: the held-out set plays no part in the fit)."""
    train, test = embedded_pv
    return fit_model(train, test)


def test_the_identified_model_reproduces_held_out_responses_of_the_embedded_simulator(fitted):
    fit = fitted
    held = [m for m in fit.maneuvers if m.held_out]
    assert len(held) == 4
    for m in held:
        # stated bounds: 5 cm RMS and 15 cm at worst on every held-out maneuver (steps of 3 m,
        # a 1 m/s climb ramp, plan-like moves of 5 and 10 m), where the planner's own assumption
        # (the vehicle is at its setpoint) is 0.4-1.4 m RMS off
        assert m.model_rms_m <= 0.05 and m.model_max_m <= 0.15, m
        assert m.plan_rms_m >= 5 * m.model_rms_m, m
    # the shaping it found is ArduCopter's: kpa = PSC_JERK_XY / WPNAV_ACCEL = 5 / 2.5
    assert fit.model.horizontal.shape_vel_gain_per_s == pytest.approx(2.0, rel=0.15)
    assert fit.model.horizontal.accel_max_mps2 == pytest.approx(2.5, rel=0.1)
    assert fit.model.vertical.accel_max_mps2 == pytest.approx(1.0, rel=0.1)


def test_a_fit_from_a_wrong_prior_finds_the_vehicle(embedded_pv):
    train, test = embedded_pv
    good = prior_model()
    wrong = AutopilotModel(dataclasses.replace(good.horizontal, lag_s=0.4, vel_gain_per_s=0.8, accel_max_mps2=1.2),
                           dataclasses.replace(good.vertical, shape_vel_gain_per_s=1.5, lag_s=0.3), "wrong")
    before = evaluate(wrong, test, [True] * len(test), False)
    # three maneuvers (steps on x and z, a ramp on x) are enough to find it
    after = fit_model(train[:3], test, prior=wrong)
    assert [r.ref.name for r in train[:3]] == ["step x 2 m", "step z 1 m", "ramp x 2 m/s"]
    worst_before = max(m.model_rms_m for m in before)
    worst_after = max(m.model_rms_m for m in after.maneuvers if m.held_out)
    assert worst_before > 0.2
    assert worst_after < 0.08  # from about 0.3 m


def test_the_fit_holds_the_gains_the_responses_do_not_tell_to_the_vehicles_parameters(embedded_pv, fitted):
    """A copter that follows its shaped trajectory closely hardly shows its tracking loops'
    gains: on these responses PSC_POSZ_P and PSC_VELZ_P trade off against each other, and a
    plain least-squares fit ends wherever the trade-off leaves it (over MAVLink: 0.51 / 3.34 for
    the simulator's 1 / 5, a sluggish model that a planner leaning on it over-drove to 2.76 m/s
    up against 2.5). Held to the parameters' prior, the fit keeps them, for almost nothing."""
    train, _ = embedded_pv
    assert fitted.prior_weight_m == PRIOR_WEIGHT_M > 0.0
    v = fitted.model.vertical
    assert v.pos_gain_per_s == pytest.approx(1.0, rel=0.25), v
    assert v.vel_gain_per_s == pytest.approx(5.0, rel=0.25), v
    free = fit_model(train, prior_weight_m=0.0)
    assert free.prior_weight_m == 0.0
    fv = free.model.vertical
    # unheld the pair is far from the simulator's own (the reason for the prior) ...
    assert abs(np.log(fv.pos_gain_per_s / 1.0)) + abs(np.log(fv.vel_gain_per_s / 5.0)) > 0.5, fv
    # ... while the held fit's position error on the fitted responses is within 3 mm of it
    assert fitted.summary(False)[0] <= free.summary(False)[0] + 0.003
    with pytest.raises(ConfigError, match="prior's weight"):
        fit_model(train[:1], prior_weight_m=-1.0)


def test_the_model_predicts_the_lag_the_planner_ignores(embedded_pv, fitted):
    """A 10 m plan-like move: the vehicle lags its setpoint by about a metre mid-move, which the
    model predicts to a few centimetres (at the recorded times)."""
    _, test = embedded_pv
    fit = fitted
    rec = next(r for r in test if r.ref.name.startswith("min-jerk y 10 m"))
    pred = simulate(fit.model, rec.ref, start_pos_enu_m=rec.pos_enu_m[0], t_s=rec.t_s)
    mid = (rec.t_s > 2.0) & (rec.t_s < 4.0)
    target_y = np.interp(rec.t_s[mid], rec.ref.t_s, rec.ref.pos_enu_m[:, 1])
    assert np.max(target_y - rec.pos_enu_m[mid, 1]) > 0.5
    assert np.max(np.abs(pred[mid] - rec.pos_enu_m[mid])) < 0.1


def test_with_the_acceleration_sent_the_model_still_fits():
    train = record_maneuvers(maneuvers("train")[:3], accel_ff=True)  # steps on x and z, a ramp
    test = record_maneuvers(maneuvers("test"), accel_ff=True, seed=3)
    fit = fit_model(train, test, accel_ff=True)
    for m in fit.maneuvers:
        assert m.model_rms_m <= 0.06, m


def test_model_file_round_trip_and_bad_files():
    m = prior_model({"PSC_JERK_XY": 8.0, "WPNAV_ACCEL": 400.0})
    assert m.horizontal.shape_vel_gain_per_s == pytest.approx(2.0)
    assert m.horizontal.accel_max_mps2 == pytest.approx(4.0)
    assert AutopilotModel.from_dict(json.loads(json.dumps(m.to_dict()))) == m
    with pytest.raises(InputError, match="'horizontal' has no field 'shape_vel_gain_per_s'"):
        AutopilotModel.from_dict({"horizontal": {"lag_s": 0.1}})
    with pytest.raises(InputError, match="'vertical' must be an object"):
        AutopilotModel.from_dict({"horizontal": m.to_dict()["horizontal"], "vertical": 3})
    with pytest.raises(InputError, match=r"'horizontal\.delay_s' must be a number, got 'x'"):
        AutopilotModel.from_dict({**m.to_dict(), "horizontal": {**m.to_dict()["horizontal"], "delay_s": "x"}})
    with pytest.raises(InputError, match="lag_s"):
        AutopilotModel.from_dict({**m.to_dict(), "vertical": {**m.to_dict()["vertical"], "lag_s": float("nan")}})


def test_identify_in_process_writes_the_model_and_the_data(tmp_path):
    out = tmp_path / "id"
    r = runner.invoke(app, ["sitl", "identify", "--in-process", "--maneuvers", "quick", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    assert "warning" not in r.output
    doc = json.loads((out / "autopilot-model.json").read_text())
    model = AutopilotModel.from_dict(doc["model"])
    assert model.source.startswith("fit: builtin")
    rows = (out / "responses.csv").read_text().splitlines()
    assert rows[0].startswith("maneuver,held_out,t_s")
    assert len(rows) > 120
    assert [m["held_out"] for m in doc["maneuvers"]] == [False, False, True]
    # the prior is the simulated copter's own parameters, recorded with the model
    assert doc["prior_params"]["PSC_VELZ_P"] == 5.0 and doc["prior_weight_m"] == PRIOR_WEIGHT_M
    # the recorded responses fit again without a flight: the same fit (the file keeps 0.1 mm),
    # beside the first model
    r = runner.invoke(app, ["sitl", "identify", "--data", str(out / "responses.csv"), "--json"])
    assert r.exit_code == 0, r.output
    again = json.loads((out / "autopilot-model.refit.json").read_text())
    for group in ("horizontal", "vertical"):
        for k, v in doc["model"][group].items():
            assert again["model"][group][k] == pytest.approx(v, rel=1e-2, abs=1e-3), (group, k)
    assert again["prior_params"] == doc["prior_params"]
    assert json.loads((out / "autopilot-model.json").read_text()) == doc  # the first one is kept
    r = runner.invoke(app, ["sitl", "identify", "--data", str(out / "responses.csv"), "--accel-ff"])
    assert r.exit_code != 0 and "recorded without the acceleration sent; leave out --accel-ff" in r.output, r.output
    assert doc["held_out_problems"] == []
    # a held-out maneuver the model cannot predict (its record moved 0.4 m east): said, not hidden
    lines = (out / "responses.csv").read_text().splitlines()
    head = lines[0].split(",")
    moved = [lines[0]]
    for line in lines[1:]:
        f = line.split(",")
        if f[head.index("held_out")] == "1":
            f[head.index("x_m")] = f"{float(f[head.index('x_m')]) + 0.4:.4f}"
        moved.append(",".join(f))
    (tmp_path / "moved").mkdir()
    (tmp_path / "moved" / "responses.csv").write_text("\n".join(moved) + "\n")
    # (fitted unheld, into a folder of its own: the weight and the data's path are recorded)
    r = runner.invoke(app, ["sitl", "identify", "--data", str(tmp_path / "moved" / "responses.csv"),
                            "--prior-weight", "0", "--out", str(tmp_path / "free"), "--json"])
    assert r.exit_code == 0, r.output
    bad = json.loads((tmp_path / "free" / "autopilot-model.json").read_text())
    assert bad["prior_weight_m"] == 0.0 and bad["model"] != doc["model"]
    assert bad["data"] == str((tmp_path / "moved" / "responses.csv").resolve())
    assert bad["held_out_problems"] and "above 0.15 m" in bad["held_out_problems"][0]
    assert "warning: the model is poor: it predicts the held-out maneuvers to" in r.output


@pytest.mark.parametrize("args, msg", [
    (["--in-process", "--alt", "0"], "--alt must be in"),
    (["--in-process", "--maneuvers", "some"], "--maneuvers must be"),
    (["--in-process", "--backend", "ardupilot"], "--in-process flies the embedded simulator only"),
    (["--speedup", "0.5"], "--speedup must be in [1, 10]"),
    (["--prior-weight", "-0.1"], "--prior-weight must be in [0, 1] m"),
    (["--data", "/nonexistent/responses.csv"], "cannot read /nonexistent/responses.csv"),
])
def test_identify_bad_input_is_one_line(args, msg, tmp_path):
    r = runner.invoke(app, ["sitl", "identify", *args, "--out", str(tmp_path / "x")])
    assert r.exit_code != 0
    assert msg in r.output
    assert "Traceback" not in r.output


def test_identify_from_bad_data_is_one_line(tmp_path):
    bad = tmp_path / "responses.csv"
    for text, msg in (("a,b\n1,2\n", "not a responses file of `gcs sitl identify` (no column maneuver)"),
                      ("maneuver,held_out,t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps\nloop,0,0,0,0,0,0,0,0\n",
                       "line 2: unknown maneuver 'loop'"),
                      ("maneuver,held_out,t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps\nstep x 2 m,0,0,a,0,0,0,0,0\n",
                       "line 2: a value is not a number"),
                      ("maneuver,held_out,t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps\nstep x 2 m,1,0,0,0,0,0,0,0\n",
                       "no fitted (held_out = 0) maneuver"),
                      ("maneuver,held_out,t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps\nstep x 2 m,yes,0,0,0,0,0,0,0\n",
                       "line 2: held_out must be 0 or 1, got 'yes'"),
                      ("maneuver,held_out,t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps\nstep x 2 m,0,0.2,0,0,0,0,0,0\n"
                       "step x 2 m,0,0.1,0,0,0,0,0,0\n", "line 3: maneuver 'step x 2 m': t_s must start at 0 or later"),
                      ("maneuver,held_out,t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps\nstep x 2 m,0,0.1,0,0,0,0,0,0\n",
                       "responses.csv: recording of 'step x 2 m': 1 samples, too few to fit")):
        bad.write_text(text)
        r = runner.invoke(app, ["sitl", "identify", "--data", str(bad)])
        assert r.exit_code != 0 and msg in r.output, r.output
        assert "Traceback" not in r.output
    head = "maneuver,held_out,t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,sp_x_m,sp_y_m,sp_z_m,sp_vx_mps,sp_vy_mps,sp_vz_mps,accel_ff\n"
    rows = "".join(f"step x 2 m,0,{0.1 * k:.1f},0,0,0,0,0,0,{{sp}},0,0,0,0,0,{{ff}}\n" for k in range(5))
    for text, msg in ((head + rows.format(sp=5, ff=0), "maneuver 'step x 2 m': its recorded setpoints are 5.000 off "
                                                        "this version's reference"),
                      (head + rows.format(sp=0, ff=0) + "step x 2 m,1,0,0,0,0,0,0,0,0,0,0,0,0,0,1\n",
                       "accel_ff must be one of 0 or 1 for the whole file")):
        bad.write_text(text)
        r = runner.invoke(app, ["sitl", "identify", "--data", str(bad)])
        assert r.exit_code != 0 and msg in r.output, r.output
    # the rows of a file saved with a byte-order mark are read; flight options are refused
    bad.write_text("\ufeffmaneuver,held_out,t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps\nloop,0,0,0,0,0,0,0,0\n", encoding="utf-8")
    r = runner.invoke(app, ["sitl", "identify", "--data", str(bad)])
    assert r.exit_code != 0 and "unknown maneuver 'loop'" in r.output, r.output
    r = runner.invoke(app, ["sitl", "identify", "--data", str(bad), "--speedup", "3", "--in-process"])
    assert r.exit_code != 0 and "--in-process, --speedup play no part" in r.output, r.output


def _identify_over_mavlink(backend_args, tmp_path, first, speedup=2):
    env = {**os.environ, "GCS_SITL_DIR": str(tmp_path / "sitl")}
    out = tmp_path / "id"
    p = subprocess.run([sys.executable, "-m", "gcs", "sitl", "identify", *backend_args, "--maneuvers", "quick",
                        "--settle", "0.5", "--alt", "2", "--speedup", str(speedup), "--first-instance", str(first), "--out", str(out), "--json"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=280)
    assert p.returncode == 0, p.stderr[-2000:]
    doc = json.loads(p.stdout)
    return doc, out


def test_identify_over_mavlink_on_the_embedded_simulator(tmp_path):
    with lease(1) as first:
        doc, out = _identify_over_mavlink(["--backend", "builtin"], tmp_path, first, speedup=4)
    held = [m for m in doc["maneuvers"] if m["held_out"]]
    # two fitted maneuvers only, at speedup 4 (0.10-0.15 m RMS held out over four runs, the
    # plan's assumption 0.55-0.58 m; ~12 s of wall time where speedup 3 took ~15.5 s, for
    # 0.10-0.14 m; at speedup 2 0.13-0.15 m, at speedup 1 0.05-0.09 m, and with the full set
    # 3 cm, by hand)
    assert held and all(m["model_rms_m"] < 0.2 and m["model_rms_m"] * 2.5 < m["plan_rms_m"] for m in held), held
    # the telemetry the agents get is about a stream period old; the fit says how old
    assert 0.0 <= doc["model"]["horizontal"]["delay_s"] < 0.2
    written = json.loads((out / "autopilot-model.json").read_text())
    assert written["speedup"] == 4.0
    # the prior's parameters were read from the vehicle over MAVLink (ArduCopter's defaults here)
    assert written["prior_params"] == {"PSC_JERK_XY": 5.0, "PSC_JERK_Z": 5.0, "WPNAV_ACCEL": 250.0,
                                       "WPNAV_ACCEL_Z": 100.0, "PSC_POSXY_P": 1.0, "PSC_VELXY_P": 2.0,
                                       "PSC_POSZ_P": 1.0, "PSC_VELZ_P": 5.0}
    assert (out / "responses.csv").exists()


@pytest.mark.skipif(not os.environ.get("ARDUPILOT_SITL"), reason="ARDUPILOT_SITL is not set: no real ArduPilot binary")
def test_identify_over_mavlink_on_real_ardupilot(tmp_path):
    with lease(1) as first:
        doc, _ = _identify_over_mavlink(["--backend", "ardupilot"], tmp_path, first)
    held = [m for m in doc["maneuvers"] if m["held_out"]]
    assert held and all(m["model_rms_m"] < 0.15 and m["model_rms_m"] * 2 < m["plan_rms_m"] for m in held), held


# -- planning with the model ---------------------------------------------------------------------

from core.autopilot import Reference  # noqa: E402
from core.dmpc import DmpcConfig, DmpcPlanner  # noqa: E402
from core.dmpc_model import closed_loop_run  # noqa: E402
from core.offline import simulate as simulate_fleet  # noqa: E402
from core.scenarios import get_scenario  # noqa: E402
from core.tick import Plan, live_dmpc_config  # noqa: E402
from gcs.catalog import library, load_autopilot_model  # noqa: E402
from gcs.live.agent_config import AgentConfig  # noqa: E402
from sitl.builtin.model import ArduCopterModel  # noqa: E402


def _plan_reference(plan: Plan, until_s: float, hz: float = 10.0) -> Reference:
    t = np.arange(0.0, until_s + 1e-9, 1.0 / hz)
    pva = [plan.sample_pva(plan.t_s + ti) for ti in t]
    return Reference("plan", t, np.array([x[0] for x in pva]), np.array([x[1] for x in pva]),
                     np.array([x[2] for x in pva]))


def test_a_planner_with_the_model_publishes_where_the_vehicle_will_fly():
    model = prior_model()
    cfg = DmpcConfig(autopilot=model)
    step = DmpcPlanner(0, cfg).step(0.0, [0, 0, 10], [0, 0, 0], [12.0, 5.0, 12.0])
    assert step.solved and step.plan_pos_enu_m is not None
    plan = Plan.from_step(step, np.array([0, 0, 10.0]), np.zeros(3))
    # the setpoints run ahead of the vehicle while it speeds up: the lag the planner now knows
    lag = np.linalg.norm(step.plan_pos_enu_m - step.pred_pos_enu_m, axis=1)
    assert lag.max() > 0.3
    # the matrices are the model's own closed loop: stepping it gives the same prediction
    z0 = np.concatenate([[0, 0, 10.0], np.zeros(3), [0, 0, 10.0], np.zeros(3), [0, 0, 10.0], np.zeros(6)])
    for k in range(cfg.horizon_k):
        z = closed_loop_run(model, False, z0, step.accel_enu_mps2, cfg.h_s, (k + 1) * cfg.h_s)
        np.testing.assert_allclose(z[12:15], step.pred_pos_enu_m[k], atol=1e-6)
    # ... and it is ArduCopter's while the autopilot stays linear (its lag under ~1.2 m, its
    # acceleration under its bound): the autopilot model (sqrt controllers, bounds, the guided
    # target run on between 10 Hz setpoints) flying a gentler plan's setpoints lands within cm.
    # (From rest to 13 m away the plan asks 2.5 m/s² on x and y at once, 3.5 m/s² in all,
    # beyond WPNAV_ACCEL: the two part by up to 0.9 m at the end of the horizon.)
    step = DmpcPlanner(0, cfg).step(0.0, [0, 0, 10], [0, 0, 0], [4.0, 2.0, 11.0])
    plan = Plan.from_step(step, np.array([0, 0, 10.0]), np.zeros(3))
    ref = _plan_reference(plan, cfg.horizon_s)
    knots = cfg.h_s * np.arange(1, cfg.horizon_k + 1)
    flown = simulate(dataclasses.replace(model, horizontal=dataclasses.replace(model.horizontal, delay_s=0.0),
                                         vertical=dataclasses.replace(model.vertical, delay_s=0.0)),
                     ref, start_pos_enu_m=(0, 0, 10.0), t_s=knots) + np.array([0, 0, 0.0])
    assert np.max(np.linalg.norm(flown - step.pred_pos_enu_m, axis=1)) < 0.1
    # without the model the planner predicts the vehicle on its plan
    plain = DmpcPlanner(0, DmpcConfig()).step(0.0, [0, 0, 10], [0, 0, 0], [12.0, 5.0, 12.0])
    assert plain.plan_pos_enu_m is None


def test_offline_the_embedded_copters_fly_what_a_planner_with_the_model_publishes(fitted):
    model = fitted.model
    sc = get_scenario("m-to-a", library=library())
    base = live_dmpc_config(DmpcConfig(), [sc.goal_enu_m])
    plain = simulate_fleet(sc, base, model=ArduCopterModel())
    with_model = simulate_fleet(sc, dataclasses.replace(base, autopilot=model), model=ArduCopterModel())
    for res in (plain, with_model):
        assert res.collision_free and res.all_arrived
    # the tick's tracking error: the measured state against what was published for it
    assert plain.max_tracking_error_m > 1.0
    assert with_model.max_tracking_error_m < 0.4
    assert with_model.arrival_time_s < plain.arrival_time_s


def test_the_model_travels_to_the_agents_and_loads_from_files(tmp_path):
    model = prior_model()
    cfg = AgentConfig(vehicle_id=0, vehicle_ids=(0, 1), link_url="tcpout://127.0.0.1:5760", origin=(0.0, 0.0, 0.0),
                      key_hex="00", epoch_wall_s=0.0, dmpc=DmpcConfig(autopilot=model, autopilot_accel_ff=True))
    back = AgentConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back.dmpc.autopilot == model and back.dmpc.autopilot_accel_ff
    f = tmp_path / "m.json"
    f.write_text(json.dumps({"backend": "x", "model": model.to_dict()}))
    assert load_autopilot_model(f) == model
    assert load_autopilot_model("prior") == model
    with pytest.raises(InputError, match="not found"):
        load_autopilot_model(tmp_path / "none.json")
    f.write_text("{")
    with pytest.raises(InputError, match="not readable JSON"):
        load_autopilot_model(f)


def test_plan_with_the_autopilot_model_and_a_bad_file(tmp_path):
    r = runner.invoke(app, ["plan", "-s", "swap4", "--vehicle-model", "arducopter", "--autopilot-model", "prior",
                            "--json"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["plan", "-s", "swap4", "--autopilot-model", str(tmp_path / "nope.json")])
    assert r.exit_code != 0 and "autopilot model file not found" in r.output and "Traceback" not in r.output


def test_a_transform_with_the_model_sends_its_setpoints_ahead_by_the_model_delay(tmp_path):
    from gcs.live.orchestrator import TransformConfig

    model = prior_model()
    f = tmp_path / "m.json"
    f.write_text(json.dumps({"model": model.to_dict()}))
    cfg = TransformConfig(start="M", goal="A", autopilot_model=str(f))
    assert cfg.autopilot == model and cfg.lead_s == pytest.approx(model.horizontal.delay_s)
    assert TransformConfig(start="M", goal="A", autopilot_model=str(f), setpoint_lead_s=0.0).lead_s == 0.0
    assert TransformConfig(start="M", goal="A").autopilot is None  # the default: the paper's planner
    none = TransformConfig(start="M", goal="A", autopilot_model="none")
    assert none.autopilot is None and none.lead_s == 0.0  # a jerk-limited plan at its own time
    with pytest.raises(InputError, match="not found"):
        TransformConfig(start="M", goal="A", autopilot_model=str(tmp_path / "none.json"))


def test_a_stopped_target_is_overshot_by_the_braking_distance_and_flown_back_to():
    """:func:`core.autopilot.stop_response`: a copter on a target that stops dead at speed v
    brakes past it by v²/(2a) and the jerk ramp, comes back, and rests there; the overshoot
    grows with the speed; the table's look-up interpolates it; bad ranges are refused."""
    from core.autopilot import prior_model, stop_response
    from core.errors import ConfigError

    g = prior_model().horizontal
    tab = stop_response(g, speed_max_mps=6.0)
    over = tab.pos_m.max(axis=1)
    assert np.all(np.diff(over) > 0) and over[0] == 0.0
    for v in (2.0, 4.0, 6.0):
        i = int(np.argmin(np.abs(tab.speeds_mps - v)))
        assert v * v / (2 * g.accel_max_mps2) < over[i] < v * v / (2 * g.accel_max_mps2) + 0.5 * v, (v, over[i])
        assert abs(tab.pos_m[i, -1]) < 0.05 and abs(tab.vel_mps[i, -1]) < 0.05  # back, at rest
        assert tab.vel_mps[i].min() < -0.3 * v  # on its way back
    p, vv = tab.sample(np.array([3.0, 3.1]), np.array([[0.0, 1.0, 100.0], [0.0, 1.0, 100.0]]))
    assert p[0, 0] == 0.0 and vv[0, 0] == pytest.approx(3.0) and 0 < p[0, 1] < p[1, 1]
    assert abs(p[0, 2]) < 0.05  # beyond the table: settled
    with pytest.raises(ConfigError):
        stop_response(g, tau_step_s=0.05, dt_s=0.02)

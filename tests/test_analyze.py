"""`gcs analyze` metrics against hand-made logs with known answers, bad inputs, plots, HTML."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from gcs.analysis.analyze import AnalysisConfig, analyze, analyze_file, load_run, pair_distances
from gcs.cli.main import app
import logfactory

runner = CliRunner()


def test_two_vehicles_passing_min_distance_pair_time_and_time_below_r_min(tmp_path):
    k = logfactory.two_vehicles_passing(tmp_path / "pass.mcap", d_min_m=0.9, t_cross_s=10.0)
    s = analyze_file(k.path).summary
    assert s["min_separation_m"] == pytest.approx(0.9, abs=1e-3)
    assert s["min_pair"] == [0, 1]
    assert s["min_time_s"] == pytest.approx(10.0, abs=0.05)
    assert s["time_below_r_min_s"] == pytest.approx(k.answers["time_below_r_min_s"], abs=0.1)
    assert s["separation"]["violations"] == 1
    assert s["near_misses"] == 1
    assert s["min_separation_ellipsoid_m"] == pytest.approx(0.9, abs=1e-3)  # offset is horizontal


def test_vertical_pass_uses_the_ellipsoid_metric(tmp_path):
    k = logfactory.two_vehicles_passing(tmp_path / "vpass.mcap", d_min_m=3.0, vertical=True)
    s = analyze_file(k.path).summary
    assert s["min_separation_m"] == pytest.approx(3.0, abs=1e-3)
    assert s["min_separation_ellipsoid_m"] == pytest.approx(1.5, abs=1e-3)  # c = 2 from config
    assert s["time_below_r_min_s"] == 0.0 and s["separation"]["violations"] == 0
    assert s["config"]["scale_z_c"] == 2.0


def test_pair_distances_match_a_direct_computation():
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(7, 5, 3))
    iu, ju, d = pair_distances(pos, scale_z_c=2.0)
    for p, (i, j) in enumerate(zip(iu, ju)):
        delta = (pos[:, i] - pos[:, j]) / np.array([1, 1, 2.0])
        assert np.allclose(d[:, p], np.linalg.norm(delta, axis=1))


def test_dropped_datagram_count_and_prediction_ages(tmp_path):
    k = logfactory.datagram_counts(tmp_path / "udp.mcap")
    s = analyze_file(k.path).summary
    assert s["dropped_datagrams"] == 9
    assert s["received_datagrams"] == 78
    ex = s["exchange"]
    assert ex["dropped_by_reason"] == {"stale": 3, "corrupt": 1, "injected": 5}
    assert ex["links"]["1->0"]["p50_ms"] == 25.0 and ex["links"]["1->0"]["n"] == 4
    assert ex["links"]["0->1"]["p50_ms"] == 5.0


def test_datagrams_in_the_live_agents_shape(tmp_path):
    k = logfactory.datagram_counts_agent_summaries(tmp_path / "udp2.mcap")
    ex = analyze_file(k.path).summary["exchange"]
    assert ex["dropped_datagrams"] == k.answers["dropped_datagrams"]
    assert ex["received_datagrams"] == k.answers["received_datagrams"]
    assert ex["dropped_by_reason"] == k.answers["dropped_by_reason"]
    assert ex["age_ms_p95"] == pytest.approx(k.answers["age_ms_p95"])
    assert ex["age_source"] == "per-agent summaries"
    assert ex["injected"] == {"lost": 10, "duplicated": 1, "delayed": 0}


def test_arrival_final_error_tracking_and_solver_stats(tmp_path):
    k = logfactory.arrival_and_solver(tmp_path / "arrive.mcap")
    a = k.answers
    s = analyze_file(k.path, AnalysisConfig(baselines=False)).summary
    v0, v1 = s["vehicles"]
    assert v0["final_error_m"] == pytest.approx(a["final_error_0"], abs=1e-6)
    assert v1["final_error_m"] == pytest.approx(a["final_error_1"], abs=1e-6)
    assert s["max_final_error_m"] == pytest.approx(a["max_final_error_m"], abs=1e-6)
    assert v0["arrival_time_s"] == pytest.approx(a["arrival_time_s"], abs=0.11)
    assert s["arrival_time_s"] == pytest.approx(a["arrival_time_s"], abs=0.11)
    assert v0["path_length_m"] == pytest.approx(a["path_0"], abs=1e-6)
    assert v1["path_length_m"] == pytest.approx(a["path_1"], abs=1e-6)
    assert v0["straight_line_m"] == pytest.approx(a["straight_0"], abs=1e-6)
    assert v0["rms_tracking_error_m"] == pytest.approx(a["rms_track_0"], abs=0.01)
    assert v0["max_speed_mps"] == pytest.approx(a["max_speed_0"], abs=1e-6)
    assert s["solve_ms_p50"] == pytest.approx(a["solve_ms_p50"])
    assert s["solve_ms_p99"] == pytest.approx(a["solve_ms_p99"], abs=1e-3)
    assert s["fallback_steps"] == a["fallback_steps"]
    assert s["late_steps"] == a["late_steps"] and s["late_fraction"] == pytest.approx(0.02)
    assert s["formation_error_final_rms_m"] == pytest.approx(np.sqrt(0.2 ** 2 / 2), abs=1e-4)
    assert s["log"]["transform_start_s"] == pytest.approx(2.0)


@pytest.mark.parametrize("bounds", [True, False])
def test_speeds_are_reported_per_axis_against_the_planners_bounds(tmp_path, bounds):
    """Issue 10 holds the flown speed to 1.05 × each of the planner's bounds: the analysis gives
    every vehicle's fastest horizontal speed, climb and descent over the transform (a take-off
    before it is not counted), and the fleet's with the logged bound and the ratio (none
    without a logged bound); the summary table shows them."""
    from gcs.analysis.report import summary_rows

    k = logfactory.speeds_per_axis(tmp_path / "speeds.mcap", bounds=bounds)
    s = analyze_file(k.path, AnalysisConfig(baselines=False)).summary
    v0, v1 = s["vehicles"]
    for axis, key in (("xy", "max_speed_xy_mps"), ("up", "max_climb_mps"), ("down", "max_descent_mps")):
        assert (v0[key], v1[key]) == pytest.approx(k.answers[axis], abs=1e-6), axis
        top = s["speed"][axis]
        assert top["max_mps"] == pytest.approx(k.answers[axis][0]) and top["vehicle"] == 0
        want = k.answers["ratio"][axis]
        assert top["ratio"] == (None if want is None else pytest.approx(want, abs=1e-3))
    row = dict(summary_rows([s]))["max speed xy / up / down (× bound) [m/s]"][0]
    assert row == ("5.00 (1.00×) / 2.60 (1.04×) / 1.80 (1.20×)" if bounds else "5.00 / 2.60 / 1.80"), row


def test_tracking_error_compares_plan_and_pose_at_the_plan_time(tmp_path):
    """Setpoints that lead the plan (the agent's setpoint lead) are judged at the plan time they
    sample, not at their stamps; a log without plan times is judged at the stamps."""
    k = logfactory.setpoints_with_lead(tmp_path / "lead.mcap")
    v0 = analyze_file(k.path, AnalysisConfig(baselines=False)).summary["vehicles"][0]
    assert v0["rms_tracking_error_m"] == pytest.approx(k.answers["rms_track_0"], abs=0.02)
    run = load_run(k.path)
    sp = run.setpoint[0]
    assert sp.t_s[0] == pytest.approx(2.2, abs=1e-6)  # the plan time, relative to the log start
    # each setpoint is the plan's state at its plan time; at its stamp the plan was 0.4 m behind
    at_plan = [np.linalg.norm(p - np.array([2.0 * max(t - 2.0, 0.0), 0, 10])) for t, p in zip(sp.t_s, sp.v)]
    at_stamp = [np.linalg.norm(p - np.array([2.0 * max(t - 0.2 - 2.0, 0.0), 0, 10])) for t, p in zip(sp.t_s, sp.v)]
    assert max(at_plan) < 1e-6
    assert np.median(at_stamp) == pytest.approx(k.answers["rms_track_at_stamps_0"], abs=1e-6)


def test_metrics_cover_the_transform_window_not_the_landing(tmp_path):
    k = logfactory.transform_then_land(tmp_path / "land.mcap")
    s = analyze_file(k.path).summary
    (v,) = s["vehicles"]
    assert s["log"]["transform_start_s"] == pytest.approx(2.0)
    assert s["log"]["transform_end_s"] == pytest.approx(k.answers["transform_end_s"])
    assert v["final_error_m"] == pytest.approx(k.answers["final_error_m"], abs=1e-6)
    assert v["path_length_m"] == pytest.approx(k.answers["path_length_m"], abs=1e-6)
    assert v["arrival_time_s"] == pytest.approx(k.answers["arrival_time_s"], abs=0.11)
    assert s["formation_error_final_rms_m"] == pytest.approx(0.1, abs=1e-6)


def test_a_lost_vehicle_is_named_and_left_out_of_the_fleet_figures(tmp_path):
    k = logfactory.lost_vehicle(tmp_path / "lost.mcap")
    s = analyze_file(k.path).summary
    assert s["lost_vehicles"] == k.answers["lost_vehicles"]
    assert s["max_final_error_m"] == pytest.approx(k.answers["max_final_error_m"], abs=1e-6)
    assert s["arrival_time_s"] == pytest.approx(k.answers["arrival_time_s"])
    assert s["vehicles"][2]["final_error_m"] == pytest.approx(4.0)  # still reported per vehicle
    assert s["formation_error_final_rms_m"] == pytest.approx(np.sqrt(0.3 ** 2 / 2), abs=1e-4)
    assert s["events"]["warnings_or_worse"] == 1


def test_assignment_compared_with_recomputed_baselines(tmp_path):
    import core.assign  # noqa: F401  (the recomputed baselines need it)
    k = logfactory.arrival_and_solver(tmp_path / "arrive.mcap")
    asg = analyze_file(k.path).summary["assignment"]
    assert asg["logged"]["assignment"] == [1, 0]
    # start (0,0), (0,5); slots (0,15), (10,0): Hungarian picks 0->(10,0), 1->(0,15): [1, 0]
    assert asg["baselines"]["hungarian"]["assignment"] == [1, 0]
    assert asg["baselines"]["hungarian"]["d_sum_m"] == pytest.approx(20.0)
    assert asg["logged_rescored"]["d_sum_m"] == pytest.approx(20.0)  # |(10,0)-(0,0)| + |(0,15)-(0,5)|
    assert asg["logged_rescored"]["crossings"] == 0


def test_truncated_log_is_analysed_as_far_as_it_goes(tmp_path):
    k = logfactory.two_vehicles_passing(tmp_path / "pass.mcap", d_min_m=0.9, t_cross_s=10.0)
    data = k.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.9)])  # footer, summary and maybe a chunk gone
    run = load_run(cut)
    assert not run.log.complete
    s = analyze(run).summary
    assert s["log"]["complete"] is False and "truncated" in s["log"]["recovery_note"]
    assert s["min_separation_m"] == pytest.approx(0.9, abs=1e-3)  # the pass is before the cut
    res = runner.invoke(app, ["analyze", str(cut), "--json"])
    assert res.exit_code == 0, res.output
    assert "truncated" in res.stderr and "recovered" in res.stderr


def test_cli_json_has_the_stable_keys(tmp_path):
    k = logfactory.two_vehicles_passing(tmp_path / "pass.mcap")
    res = runner.invoke(app, ["analyze", str(k.path), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    for key in ("min_separation_m", "min_pair", "min_time_s", "max_final_error_m",
                "arrival_time_s", "solve_ms_p50", "solve_ms_p99", "dropped_datagrams"):
        assert key in out
    assert out["min_pair"] == [0, 1]


def test_two_logs_side_by_side(tmp_path):
    a = logfactory.two_vehicles_passing(tmp_path / "a.mcap", d_min_m=0.9)
    b = logfactory.two_vehicles_passing(tmp_path / "b.mcap", d_min_m=2.0)
    res = runner.invoke(app, ["analyze", str(a.path), str(b.path), "--json"])
    assert res.exit_code == 0, res.output
    runs = json.loads(res.stdout)["runs"]
    assert [r["min_separation_m"] for r in runs] == pytest.approx([0.9, 2.0], abs=1e-3)
    res = runner.invoke(app, ["analyze", str(a.path), str(b.path)])
    assert res.exit_code == 0 and "a.mcap" in res.stdout and "b.mcap" in res.stdout


@pytest.mark.parametrize("cmd", [["analyze"], ["log", "recover"], ["log", "info"]])
def test_bad_inputs_one_line_exit_2(tmp_path, cmd):
    junk = tmp_path / "junk.mcap"
    junk.write_text("not an mcap")
    extra = [str(tmp_path / "out.mcap")] if cmd[-1] == "recover" else []
    res = runner.invoke(app, [*cmd, str(junk), *extra])
    assert res.exit_code == 2
    assert res.stderr.strip().count("\n") == 0
    assert "junk.mcap is not an MCAP file" in res.stderr
    assert "Traceback" not in res.output


def test_foreign_mcap_names_what_is_missing(tmp_path):
    from mcap.writer import Writer

    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/imu", "json", w.register_schema("imu", "jsonschema", b"{}"))
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    res = runner.invoke(app, ["analyze", str(foreign)])
    assert res.exit_code == 2
    err = res.stderr.strip()
    assert "\n" not in err
    assert "no /vehicle/<i>/pose channels" in err and "formation-gcs" in err
    missing = runner.invoke(app, ["analyze", str(tmp_path / "nope.mcap")])
    assert missing.exit_code == 2 and "no such file" in missing.stderr


def test_recover_cli_writes_a_clean_copy(tmp_path):
    k = logfactory.datagram_counts(tmp_path / "udp.mcap")
    data = k.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:-200])
    out = tmp_path / "clean.mcap"
    res = runner.invoke(app, ["log", "recover", str(cut), str(out)])
    assert res.exit_code == 0, res.output
    assert "truncated" in res.stderr
    res2 = runner.invoke(app, ["log", "recover", str(cut), str(out)])
    assert res2.exit_code == 2 and "exists" in res2.stderr
    s = analyze_file(out).summary
    assert s["log"]["complete"] is True
    assert s["dropped_datagrams"] == 9


def test_every_plot_and_the_html_report_are_produced(tmp_path):
    k = logfactory.arrival_and_solver(tmp_path / "arrive.mcap")
    plots, page = tmp_path / "plots", tmp_path / "report.html"
    res = runner.invoke(app, ["analyze", str(k.path), "--plots", str(plots), "--html", str(page),
                              "--no-baselines"])
    assert res.exit_code == 0, res.output
    from gcs.analysis.report import PLOT_NAMES

    for name in PLOT_NAMES:
        png = plots / f"{name}.png"
        assert png.is_file() and png.stat().st_size > 5000, name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = page.read_text()
    assert text.count("data:image/png;base64,") == len(PLOT_NAMES)
    # self-contained: no external resources
    assert not re.search(r"""(src|href)=['"]?(https?:|//)""", text)
    assert "arrive.mcap" in text and "min separation" in text


def test_bench_analyze_runs_small(tmp_path):
    res = runner.invoke(app, ["bench", "analyze", "--vehicles", "3", "--duration", "5"])
    assert res.exit_code == 0, res.output
    assert re.search(r"analysis .*: [0-9.]+ s", res.stdout)


def test_offline_plan_log_agrees_with_the_planners_own_summary(tmp_path):
    """End to end with the real writer user: `gcs plan -s swap4 --log` then `gcs analyze`."""
    import gcs.plan.run  # noqa: F401
    log = tmp_path / "swap4.mcap"
    res = runner.invoke(app, ["plan", "-s", "swap4", "--log", str(log), "--json"])
    assert res.exit_code == 0, f"gcs plan failed: {res.output[-2000:]}"
    plan = json.loads(res.stdout)
    s = analyze_file(log, AnalysisConfig(baselines=False)).summary
    assert s["log"]["n_vehicles"] == 4
    assert s["min_separation_m"] == pytest.approx(plan["min_separation_m"], abs=0.05)
    assert s["max_final_error_m"] == pytest.approx(plan["max_final_error_m"], abs=0.01)
    assert s["solver"]["steps"] == plan["vehicle_steps"]
    assert s["fallback_steps"] == plan["infeasible_steps"]


def test_fast_paths_agree_with_full_json_parsing(tmp_path):
    """The regex fast paths (poses, DMPC fields) give exactly what json.loads gives."""
    from gcs.analysis import analyze as an
    from gcs.runlog.reader import decode, read_log

    k = logfactory.arrival_and_solver(tmp_path / "arrive.mcap")
    log = read_log(k.path, topics=an._wanted)
    fast = an._dmpc_fast(log, "/vehicle/0/dmpc", 0)
    slow = an._dmpc_arrays(decode(log, "/vehicle/0/dmpc", drop_matrices=True), lambda t: t / 1e9)
    assert fast is not None
    for key, v in slow.items():
        if isinstance(v, np.ndarray):
            assert np.allclose(fast[key], v, equal_nan=True), key
        else:
            assert fast[key] == v, key
    assert fast["n_active"].sum() == 1 and fast["status"].count("fallback-shift") == 3
    track = an._fast_track(log, "/vehicle/1/pose", an._POSE_RE, 0)
    ref = [(t, m["pose"]["position"]) for t, m in decode(log, "/vehicle/1/pose")]
    assert np.allclose(track.v, [[p["x"], p["y"], p["z"]] for _, p in ref])
    assert np.allclose(track.t_s, [t / 1e9 for t, _ in ref])


def test_corrupted_logs_give_a_result_or_one_of_our_errors(tmp_path):
    """Seeded byte corruption and truncation: never a traceback (only GcsError or a result)."""
    import random

    from core.errors import GcsError

    data = logfactory.arrival_and_solver(tmp_path / "a.mcap").path.read_bytes()
    rng = random.Random(7)
    outcomes = {"ok": 0, "error": 0}
    for trial in range(80):
        b = bytearray(data)
        for _ in range(rng.choice([1, 3, 10])):
            b[rng.randrange(8, len(b))] = rng.randrange(256)
        if rng.random() < 0.3:
            b = b[: rng.randrange(8, len(b))]
        p = tmp_path / f"c{trial}.mcap"
        p.write_bytes(bytes(b))
        try:
            analyze_file(p, AnalysisConfig(baselines=False))
            outcomes["ok"] += 1
        except GcsError:
            outcomes["error"] += 1
    assert outcomes["ok"] > 0 and outcomes["error"] > 0


def test_check_flag_fails_a_run_that_broke_r_min(tmp_path):
    bad = logfactory.two_vehicles_passing(tmp_path / "bad.mcap", d_min_m=0.9)   # < r_min 1.5
    good = logfactory.two_vehicles_passing(tmp_path / "good.mcap", d_min_m=2.0)
    res = runner.invoke(app, ["analyze", str(bad.path), "--check", "--no-baselines"])
    assert res.exit_code == 1
    assert "FAIL" in res.stderr and "separation" in res.stderr
    assert runner.invoke(app, ["analyze", str(good.path), "--check"]).exit_code == 0
    s = analyze_file(bad.path).summary
    assert s["ok"] is False and s["checks"]["separation"]["ok"] is False
    assert s["checks"]["final_error"]["ok"] is None  # no goals logged: not judged


def _write_dataflash(path, t_us, lat_lon_alt) -> None:
    """A minimal ArduPilot dataflash log: the POS format (FMT) and POS messages."""
    import struct

    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = struct.pack("<BBB", 0xA3, 0x95, 0x80) + struct.pack(
        "<BB4s16s64s", 0xB0, 23, b"POS", b"QLLf", b"TimeUS,Lat,Lng,Alt")
    body = b"".join(struct.pack("<BBBQiif", 0xA3, 0x95, 0xB0, int(t), int(round(la * 1e7)), int(round(lo * 1e7)), al)
                    for t, (la, lo, al) in zip(t_us, lat_lon_alt))
    path.write_bytes(fmt + body)


def test_dataflash_truth_puts_each_log_on_the_records_clock_and_judges_both_metrics(tmp_path):
    """Real ArduPilot's truth is each vehicle's own dataflash log (POS), on its boot clock. Its
    offset to the record is found from the vehicle's own recorded positions, and the separation
    is judged on the logs: here two vehicles whose record misses their closest pass (a stalled
    agent reports nothing) came 1.2 m apart vertically (ellipsoid 0.6 m)."""
    from core.config import SAFETY
    from core.errors import InputError
    from core.frames import FleetFrame, GeoPoint
    from gcs.analysis.truth import dataflash_tracks, truth_summary

    origin = GeoPoint(-35.363261, 149.16523, 584.0)
    frame = FleetFrame(origin)
    t = np.arange(0.0, 40.0, 0.1)  # record clock [s]
    climb = np.clip(t - 2.0, 0.0, 8.0)  # take off to 10 m over the 2 m ground (z above the lowest)
    paths = {0: np.stack([3.0 * np.sin(0.2 * t), 2.0 * t - 40.0, 2.0 + climb], 1),
             1: np.stack([3.0 * np.sin(0.2 * t), 40.0 - 2.0 * t, 2.0 + climb + 1.2], 1)}
    boot_s = {0: 37.3, 1: 12.85}  # the log's clock: seconds since its vehicle booted
    record = {}
    for vid, p in paths.items():
        geo = [frame.geodetic_from_enu(q) for q in p]
        _write_dataflash(tmp_path / f"vehicle-{vid}" / "logs" / "00000001.BIN", (t + boot_s[vid]) * 1e6,
                         [(g.lat_deg, g.lon_deg, g.alt_m) for g in geo])
        gap = (t > 18.0) & (t < 22.0)  # the record misses the pass
        record[vid] = (t[~gap], p[~gap])
    ids, tt, pp, fits = dataflash_tracks(tmp_path, origin, record)
    assert ids == [0, 1] and max(fits.values()) < 0.02
    for tr in tt:  # on the record's clock (the logs' own ran 37.3 s and 12.85 s ahead)
        assert tr[-1] == pytest.approx(t[-1], abs=0.01)
    s = truth_summary(tmp_path, origin, record, SAFETY)
    assert s["source"] == "ArduPilot dataflash logs" and s["min_pair"] == [0, 1]
    assert s["min_separation_m"] == pytest.approx(1.2, abs=0.02)
    assert s["min_separation_ellipsoid_m"] == pytest.approx(0.6, abs=0.02)
    assert s["collision_free"] is False
    # another run's log does not fit this record at any offset: refused, named
    record_other = {0: (t, paths[0] + [0.0, 0.0, 5.0]), 1: record[1]}
    with pytest.raises(InputError, match="vehicle-0.*no better than"):
        dataflash_tracks(tmp_path, origin, record_other)
    with pytest.raises(InputError, match="no dataflash log"):
        dataflash_tracks(tmp_path / "nothing", origin, record)

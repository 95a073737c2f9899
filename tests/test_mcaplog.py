"""The MCAP run logger and reader: Foxglove schemas, metadata, flushing, truncation, recovery."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from core.errors import LogFormatError
from gcs.runlog import writer
from gcs.runlog.writer import RunLogger
from gcs.runlog.reader import check_ours, decode, read_log, recover

SHARED_SCHEMAS = Path(__file__).resolve().parents[1] / ".." / "shared" / "foxglove-schemas"
REPO = Path(__file__).resolve().parents[1]


def _write_every_kind(path: Path) -> None:
    with RunLogger(path, {"mission": {"start": "M", "goal": "A", "n": 2},
                          "config": {"dmpc": {"r_min_m": 1.5, "scale_z_c": 2.0}},
                          "backend": "builtin"}) as log:
        t = 12_345_678_901
        log.log_pose(0, t, (1.0, 2.0, 3.0))
        log.log_pose(1, t, np.array([4.0, 5.0, 6.0]), quat_xyzw=(0, 0, 0.7071, 0.7071))
        log.log_location(0, t, -35.363, 149.165, 584.1, vel_enu_mps=(0.1, 0.2, 0.0))
        log.log_location(1, t, -35.363, 149.165, 584.1)
        log.log_state(0, t, (0.1, 0.2, 0.3), mode="GUIDED", armed=True, battery_v=12.4)
        log.log_setpoint(0, t, (1, 2, 3), (0, 0, 0))
        log.log_dmpc_step(0, t, {"status": "solved", "solve_ms": 2.5, "build_ms": 0.3,
                                 "iterations": 9, "active_constraints": [1], "slack": [-0.1],
                                 "pred_pos_enu_m": np.zeros((15, 3)), "min_pred_sep_m": np.inf,
                                 "bad": float("nan")}, lateness_ms=1.2)
        log.log_prediction(0, t, 0.2, 0.2, np.zeros((15, 3)), np.zeros((15, 3)))
        log.log_udp_stats(0, t, received=10, dropped={"stale": 1}, age_ms={1: [12.0, 14.0]})
        log.log_event("warning", "vehicle 1 lost", t)
        log.log_event(2, "phase transform", t)
        log.log_assignment(t, {"method": "improved-ga", "assignment": (1, 0), "d_sum_m": 3.0,
                               "t_max_s": 1.0, "crossings": 0, "cost": 2.0},
                           start_enu_m=[[0, 0, 0], [1, 0, 0]], goal_enu_m=[[0, 5, 0], [1, 5, 0]])
        log.log_tf(t, {0: (1, 2, 3), 1: (4, 5, 6)})
        log.log_scene(t, {0: (1, 2, 3), 1: (4, 5, 6)}, 1.5,
                      {0: np.zeros((15, 3)), 1: np.ones((15, 3))}, ellipsoid_c=2.0)


def test_every_message_validates_against_its_schema_and_foxglove(tmp_path):
    if not SHARED_SCHEMAS.is_dir():
        pytest.skip(f"Foxglove reference schemas not found at {SHARED_SCHEMAS}")
    path = tmp_path / "all.mcap"
    _write_every_kind(path)
    seen_foxglove = set()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            msg = json.loads(message.data)
            # our own schema data, as written into the file
            jsonschema.validate(msg, json.loads(schema.data))
            if schema.name.startswith("foxglove."):
                ref = json.loads((SHARED_SCHEMAS / f"{schema.name.split('.', 1)[1]}.json").read_text())
                jsonschema.validate(msg, ref)
                seen_foxglove.add(schema.name)
    assert seen_foxglove == {"foxglove.PoseInFrame", "foxglove.LocationFix", "foxglove.Log",
                             "foxglove.FrameTransforms", "foxglove.SceneUpdate"}


def test_topics_times_metadata_and_nan_round_trip(tmp_path):
    path = tmp_path / "all.mcap"
    _write_every_kind(path)
    log = read_log(path)
    assert log.complete and log.stopped_because == ""
    assert log.vehicle_ids == [0, 1]
    assert {"/vehicle/0/pose", "/vehicle/0/gps", "/vehicle/0/state", "/vehicle/0/setpoint",
            "/vehicle/0/dmpc", "/vehicle/0/prediction", "/vehicle/0/udp", "/fleet/assignment",
            "/fleet/goals", "/fleet/events", "/tf", "/fleet/scene"} <= log.topics
    (t, pose), = decode(log, "/vehicle/1/pose")
    assert t == 12_345_678_901
    assert pose["timestamp"] == {"sec": 12, "nsec": 345_678_901}
    assert pose["frame_id"] == "fleet_enu"
    assert pose["pose"]["position"] == {"x": 4.0, "y": 5.0, "z": 6.0}
    (_, step), = decode(log, "/vehicle/0/dmpc")
    assert step["bad"] is None and step["min_pred_sep_m"] is None  # NaN/inf -> null, valid JSON
    assert step["lateness_ms"] == 1.2 and step["active_constraints"] == [1]
    (_, goals), = decode(log, "/fleet/goals")
    assert goals["goal_enu_m"] == [[1, 5, 0], [0, 5, 0]]  # slot of each vehicle
    assert log.meta("mission") == {"start": "M", "goal": "A", "n": 2}
    assert log.meta("config")["dmpc"]["r_min_m"] == 1.5
    assert log.meta("backend") == "builtin"
    assert "python" in log.meta("versions")
    assert log.metadata["config"]["dmpc.r_min_m"] == "1.5"  # flattened for Foxglove display
    assert writer.FORMAT_METADATA in log.metadata
    # the official reader agrees on the summary
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == log.message_count


def test_close_is_idempotent_and_later_calls_are_ignored(tmp_path):
    log = RunLogger(tmp_path / "x.mcap", {})
    log.log_pose(0, 1, (0, 0, 0))
    log.close()
    log.close()
    log.log_pose(0, 2, (0, 0, 0))  # after close: ignored, no exception
    assert read_log(tmp_path / "x.mcap").message_count == 1


_KILLED_WRITER = textwrap.dedent("""
    import sys, time
    from gcs.runlog.writer import RunLogger
    log = RunLogger(sys.argv[1], {"mission": {"n": 2}}, flush_interval_s=0.05)
    k = 0
    while True:
        for i in range(2):
            log.log_pose(i, 10**9 + k * 10**8, (float(k), float(i), 10.0))
        k += 1
        if k == 50:
            log.flush()  # the first 100 messages are on disk; later ones by the 0.05 s rule
            print("ready", flush=True)
        time.sleep(0.002)
""")


def test_killed_writer_leaves_a_readable_file_and_recover_makes_it_whole(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    log = read_log(path)
    assert not log.complete
    assert log.message_count >= 100  # at least the 50 ticks before "ready" were flushed
    poses = decode(log, "/vehicle/0/pose")
    xs = [m["pose"]["position"]["x"] for _, m in poses]
    assert xs == [float(k) for k in range(len(xs))]  # nothing out of order or missing
    assert "truncated" in log.recovery_note() and str(log.message_count) in log.recovery_note()
    out = tmp_path / "clean.mcap"
    rep = recover(path, out)
    assert rep.messages == log.message_count and not rep.was_complete
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == log.message_count
        assert [m.name for m in reader.iter_metadata()][:2] == ["formation-gcs", "mission"]
    again = read_log(out)
    assert again.complete and again.message_count == log.message_count


def test_flush_rules_put_messages_on_disk_while_the_logger_is_open(tmp_path):
    by_count = RunLogger(tmp_path / "count.mcap", {}, flush_every=10, flush_interval_s=1e9)
    by_time = RunLogger(tmp_path / "time.mcap", {}, flush_interval_s=0.0)
    try:
        for k in range(25):
            by_count.log_pose(0, k, (0, 0, 0))
            by_time.log_pose(0, k, (0, 0, 0))
        seen = read_log(tmp_path / "count.mcap")
        assert not seen.complete and seen.message_count == 20  # two flushes of 10
        assert read_log(tmp_path / "time.mcap").message_count == 25
    finally:
        by_count.close()
        by_time.close()
    assert read_log(tmp_path / "count.mcap").message_count == 25


def test_file_cut_mid_chunk_reads_up_to_the_last_whole_chunk(tmp_path):
    path = tmp_path / "full.mcap"
    with RunLogger(path, {}, chunk_size=4096) as log:
        for k in range(2000):
            log.log_pose(0, 10**9 + k * 10**8, (float(k), 0.0, 0.0))
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    log = read_log(cut)
    assert not log.complete and "cut off" in log.stopped_because
    n = log.message_count
    assert 0 < n < 2000
    xs = [m["pose"]["position"]["x"] for _, m in decode(log, "/vehicle/0/pose")]
    assert xs == [float(k) for k in range(n)]
    assert log.duration_s == pytest.approx((n - 1) * 0.1)


def test_not_an_mcap_and_foreign_mcap_are_named(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, not mcap at all")
    with pytest.raises(LogFormatError, match="junk.mcap is not an MCAP file"):
        read_log(junk)
    from mcap.writer import Writer

    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/camera/image", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    with pytest.raises(LogFormatError, match=r"not a formation-gcs log: no /vehicle/<i>/pose "
                                             r"channels and no 'formation-gcs' metadata"):
        check_ours(read_log(foreign))


def test_unwritable_path_is_a_log_error(tmp_path):
    from core.errors import LogError

    (tmp_path / "file").write_text("x")
    with pytest.raises(LogError, match="cannot create log"):
        RunLogger(tmp_path / "file" / "sub" / "x.mcap", {})

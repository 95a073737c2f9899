"""The simulator's fast MAVLink framing (sitl/builtin/wire.py) against pymavlink, byte for byte."""

from __future__ import annotations

import os
import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.generator.mavcrc import x25crc as reference_crc

from sitl.builtin import mavlink_server as ms
from sitl.builtin.wire import FrameReader, frame, packer, x25crc


class _Sink:
    def __init__(self) -> None:
        self.buf = bytearray()

    def write(self, b: bytes) -> None:
        self.buf += b


def test_crc_is_mavlinks_x25() -> None:
    rng = random.Random(3)
    for n in (0, 1, 2, 7, 40, 255, 280):
        for _ in range(50):
            data = bytes(rng.randrange(256) for _ in range(n))
            assert x25crc(data) == reference_crc(data).crc


# (encode name, arguments as the simulator passes them) — zeros at the end exercise truncation
CASES = [
    ("heartbeat", (2, 3, 217, 4, 4)),
    ("sys_status", (ms.SENSORS_PRESENT, ms.SENSORS_ENABLED, ms.SENSORS_HEALTH_READY, 120, 12581, 30, 99,
                    0, 0, 0, 0, 0, 0)),
    ("gps_raw_int", (1_700_000_000_123_456, 6, 473977420, 85455940, 488123, 121, 200, 153, 27012, 10,
                     488123, 300, 500, 40)),
    ("gps_raw_int", (1_700_000_000_123_456, 0, 0, 0, 0, 9999, 9999, 0, 0, 0)),
    ("global_position_int", (123456, 473977420, 85455940, 498000, 10000, -12, 250, 0, 35999)),
    ("global_position_int", (0, 0, 0, 0, 0, 0, 0, 0, 0)),
    ("local_position_ned", (4294967295, 1.5, -2.25, -10.0, 0.1, 0.0, -0.0)),
    ("attitude", (1000, 0.01, -0.02, 3.0, 0.0, 0.0, 0.5)),
    ("vfr_hud", (2.5, 2.5, 359, 40, 498.25, -0.5)),
    ("system_time", (1_700_000_000_000_000, 123456)),
    ("ekf_status_report", (0x33F, 0.02, 0.01, 0.01, 0.02, 0.0, 0.0)),
    ("extended_sys_state", (0, 2)),
    ("gps_global_origin", (473977420, 85455940, 488000, 1_700_000_000_000_000)),
    ("position_target_local_ned", (5000, 1, 0x1F8, 10.0, 5.0, -10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
    ("position_target_global_int", (5000, 6, 0xDF8, 473977420, 85455940, 10.0, 1.0, 2.0, 0.0, 0.0, 0.0,
                                    0.0, 0.5, 0.0)),
    ("timesync", (0, 123456789012)),
    ("command_ack", (400, 0, 0, 0, 255, 190)),
    ("command_ack", (176, 4, 0, 0, 245, 190)),
]


@pytest.mark.parametrize("name,args", CASES, ids=[f"{n}-{i}" for i, (n, _) in enumerate(CASES)])
def test_packed_frames_are_pymavlinks(name: str, args: tuple) -> None:
    ref_sink, ours_sink = _Sink(), _Sink()
    ref = mavlink.MAVLink(ref_sink, srcSystem=7, srcComponent=1)
    ours = mavlink.MAVLink(ours_sink, srcSystem=7, srcComponent=1)
    cls = getattr(mavlink, f"MAVLink_{name}_message")
    for k in range(3):   # sequence numbers advance the same way
        ref.send(getattr(ref, f"{name}_encode")(*args))
        ours_sink.write(frame(ours, packer(cls)(*args)))
    assert bytes(ours_sink.buf) == bytes(ref_sink.buf)
    assert ours.seq == ref.seq == 3


def _frames(rng: random.Random) -> tuple[bytes, list[tuple[str, dict]]]:
    """A stream from a GCS: setpoints, heartbeats, commands, parameters, some MAVLink 1."""
    sink = _Sink()
    gcs = mavlink.MAVLink(sink, srcSystem=245, srcComponent=190)
    v1 = mavlink.MAVLink(sink, srcSystem=255, srcComponent=190)
    expected = []
    for k in range(60):
        r = rng.random()
        if r < 0.5:
            m = gcs.set_position_target_local_ned_encode(k, 3, 1, 1, 0x9C0, rng.uniform(-50, 50), 2.0, -10.0,
                                                         0.5, 0.0, 0.0, 0.0, 0.0, 0.0, rng.uniform(-3, 3), 0.0)
        elif r < 0.65:
            m = gcs.heartbeat_encode(6, 8, 0, 0, 0)
        elif r < 0.8:
            m = gcs.command_long_encode(3, 1, 511, 0, 32, 1e5, 0, 0, 0, 0, 0)
        elif r < 0.9:
            m = gcs.param_set_encode(3, 1, b"WPNAV_SPEED", 500.0, 9)
        else:
            m = v1.command_long_encode(3, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            v1.send(m, force_mavlink1=True)
            expected.append((m.get_type(), m.to_dict()))
            continue
        gcs.send(m)
        expected.append((m.get_type(), m.to_dict()))
    return bytes(sink.buf), expected


def _dicts(msgs) -> list[tuple[str, dict]]:
    out = []
    for m in msgs:
        out.append((m.get_type(), m.to_dict()))
    return out


def test_reader_decodes_a_split_stream_as_pymavlink_does() -> None:
    rng = random.Random(5)
    data, expected = _frames(rng)
    dec = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
    dec.robust_parsing = True
    reader = FrameReader(dec)
    got = []
    pos = 0
    while pos < len(data):     # arbitrary TCP segments
        step = rng.randint(1, 90)
        got += reader.feed(data[pos:pos + step])
        pos += step
    ours = _dicts(got)
    assert [t for t, _ in ours] == [t for t, _ in expected]
    for (t, a), (_, b) in zip(ours, expected):
        for key, value in b.items():
            if key != "mavpackettype":
                assert a[key] == pytest.approx(value) if isinstance(value, float) else a[key] == value, (t, key)
    sp = next(m for m in got if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    assert (sp.get_srcSystem(), sp.get_srcComponent(), sp.get_msgId()) == (245, 190, 84)


def test_reader_skips_garbage_and_bad_crc_and_unwanted_frames() -> None:
    sink = _Sink()
    gcs = mavlink.MAVLink(sink, srcSystem=245, srcComponent=190)
    gcs.send(gcs.set_position_target_local_ned_encode(1, 3, 1, 1, 0xDF8, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0))
    good = bytes(sink.buf)
    bad = bytearray(good)
    bad[15] ^= 0xFF                      # payload corrupted: CRC fails
    sink.buf.clear()
    gcs.send(gcs.heartbeat_encode(6, 8, 0, 0, 0))
    heartbeat = bytes(sink.buf)
    dec = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
    dec.robust_parsing = True
    reader = FrameReader(dec, wanted=frozenset({84}))
    msgs = reader.feed(os.urandom(0) + b"\x00\x13garbage" + bytes(bad) + heartbeat + good)
    types = [m.get_type() for m in msgs]
    assert types.count("SET_POSITION_TARGET_LOCAL_NED") == 1 and "HEARTBEAT" not in types
    assert not reader.buf

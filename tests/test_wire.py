"""Wire format of predictions: round trip, every rejection reason, and a parser fuzz test."""

from __future__ import annotations

import dataclasses
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.errors import TransportError
from gcs.live import wire

KEY = b"k" * 32


def _pred(vid=3, step=7, k=16, t0=12.5):
    rng = np.random.default_rng(vid * 1000 + step)
    return wire.WirePrediction(vid, step, t0, 0.2, rng.normal(size=(k, 3)) * 50, rng.normal(size=(k, 3)))


def test_round_trip_keeps_fields_and_float32_values():
    p = _pred()
    data = wire.encode(p, KEY)
    assert len(data) == wire.encoded_length(16) == 32 + 24 * 16 + 32
    q = wire.decode(data, KEY)
    assert (q.vehicle_id, q.step, q.t0_s, q.k) == (3, 7, 12.5, 16)
    assert q.h_s == 0.2
    np.testing.assert_array_equal(q.pos_enu_m, p.pos_enu_m.astype(np.float32))
    np.testing.assert_array_equal(q.vel_enu_mps, p.vel_enu_mps.astype(np.float32))


def test_layout_matches_docstring():
    data = wire.encode(dataclasses.replace(_pred(vid=5, step=9, k=2, t0=1.0), tube_m=0.4321), KEY)
    magic, ver, flags, vid, step, t0, h, k, tube_mm = struct.unpack_from("<4sBBHIddHH", data)
    assert (magic, ver, flags, vid, step, t0, k, tube_mm) == (b"GCSP", 3, 0, 5, 9, 1.0, 2, 433)  # mm, rounded up
    assert wire.decode(data, KEY).tube_m == pytest.approx(0.433)


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda d: d[:10], "truncated"),
        (lambda d: d[:-1], "truncated"),
        (lambda d: d + b"x", "malformed"),
        (lambda d: b"XXXX" + d[4:], "malformed"),
        (lambda d: d[:4] + b"\x01" + d[5:], "bad-version"),
        (lambda d: d[:40] + bytes([d[40] ^ 1]) + d[41:], "bad-mac"),
        (lambda d: d[:-1] + bytes([d[-1] ^ 0x80]), "bad-mac"),
        (lambda d: d[:28] + struct.pack("<H", 0) + d[30:], "malformed"),
        (lambda d: d[:5] + b"\x04" + d[6:], "malformed"),  # a reserved flag bit
        (lambda d: d[:5] + b"\x02" + d[6:], "truncated"),  # the setpoint flag without its block
        (lambda d: b"", "truncated"),
    ],
)
def test_rejections_name_their_reason(mutate, reason):
    data = wire.encode(_pred(), KEY)
    with pytest.raises(wire.WireError) as exc:
        wire.decode(mutate(data), KEY)
    assert exc.value.reason == reason


def test_setpoint_round_trips_and_is_authenticated():
    p = dataclasses.replace(_pred(k=3), setpoint_pos_enu_m=np.array([1.5, -2.0, 10.25]),
                            setpoint_vel_enu_mps=np.array([3.0, 0.5, -1.0]))
    data = wire.encode(p, KEY)
    assert len(data) == wire.encoded_length(3, setpoint=True) == len(wire.encode(_pred(k=3), KEY)) + 24
    assert data[5] & wire.FLAG_SETPOINT
    q = wire.decode(data, KEY)
    np.testing.assert_array_equal(q.setpoint_pos_enu_m, [1.5, -2.0, 10.25])
    np.testing.assert_array_equal(q.setpoint_vel_enu_mps, [3.0, 0.5, -1.0])
    np.testing.assert_array_equal(q.vel_enu_mps, p.vel_enu_mps.astype(np.float32))
    assert wire.decode(wire.encode(_pred(k=3), KEY), KEY).setpoint_pos_enu_m is None
    # the block is under the tag: a flipped setpoint byte is refused
    i = wire.HEADER_LEN + 24 * 3 + 2
    with pytest.raises(wire.WireError) as exc:
        wire.decode(data[:i] + bytes([data[i] ^ 1]) + data[i + 1:], KEY)
    assert exc.value.reason == "bad-mac"
    with pytest.raises(TransportError):
        wire.encode(dataclasses.replace(p, setpoint_vel_enu_mps=None), KEY)


def test_wrong_key_is_bad_mac():
    with pytest.raises(wire.WireError) as exc:
        wire.decode(wire.encode(_pred(), KEY), b"other-run-key")
    assert exc.value.reason == "bad-mac"


def test_authenticated_nan_is_malformed():
    p = _pred(k=2)
    body = bytearray(wire.encode(p, KEY)[: -wire.TAG_LEN])
    body[32:36] = struct.pack("<f", float("nan"))
    import hashlib, hmac

    data = bytes(body) + hmac.new(KEY, bytes(body), hashlib.sha256).digest()
    with pytest.raises(wire.WireError) as exc:
        wire.decode(data, KEY)
    assert exc.value.reason == "malformed"


def test_encode_refuses_bad_predictions():
    with pytest.raises(wire.TransportError):
        wire.encode(wire.WirePrediction(1, 0, 0.0, 0.2, np.zeros((3, 2)), np.zeros((3, 2))), KEY)
    with pytest.raises(wire.TransportError):
        wire.encode(wire.WirePrediction(1, 0, float("inf"), 0.2, np.zeros((3, 3)), np.zeros((3, 3))), KEY)


def test_replay_guard_reasons():
    g = wire.ReplayGuard(own_id=0)
    g.check(_pred(vid=1, step=5))
    for pred, reason in [(_pred(vid=0, step=1), "from-self"), (_pred(vid=1, step=5), "replayed"),
                         (_pred(vid=1, step=4), "out-of-order")]:
        with pytest.raises(wire.WireError) as exc:
            g.check(pred)
        assert exc.value.reason == reason
    g.check(_pred(vid=1, step=6))  # newer: accepted
    g.check(_pred(vid=2, step=0))  # other sender has its own sequence
    for s in range(7, 200):
        g.check(_pred(vid=1, step=s, k=1))
    assert len(g._seen[1]) <= g.window + 1  # memory stays bounded
    with pytest.raises(wire.WireError) as exc:
        g.check(_pred(vid=1, step=3))
    assert exc.value.reason == "out-of-order"


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=800))
def test_fuzz_random_bytes_never_crash(data):
    try:
        wire.decode(data, KEY)
    except wire.WireError as exc:
        assert exc.reason in wire.REASONS


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 400), st.integers(0, 255), st.binary(min_size=0, max_size=3), st.booleans())
def test_fuzz_mutated_valid_datagrams(pos, val, insert, cut):
    data = bytearray(wire.encode(_pred(k=4), KEY))
    if pos < len(data):
        data[pos] = val
    data = bytes(data[:pos]) + insert + bytes(data[pos:]) if insert else bytes(data)
    if cut:
        data = data[: pos % (len(data) + 1)]
    try:
        q = wire.decode(data, KEY)
    except wire.WireError as exc:
        assert exc.reason in wire.REASONS
    else:  # only an unchanged datagram can pass authentication
        assert data == wire.encode(_pred(k=4), KEY)
        assert q.step == 7

"""The live view (``gcs transform --live``): the RunLogger's sink, the Foxglove WebSocket server
fed from it, a real (fake-backend) run watched by a WebSocket client, the port checks, and the
shipped Foxglove layout.

The client speaks the Foxglove WebSocket protocol itself (``websockets``): it reads the server's
``advertise``, sends ``subscribe`` and decodes the binary message-data frames (opcode 0x01,
subscription id u32 LE, log time u64 LE [ns], payload). Runs use ``$GCS_TEST_INSTANCE`` (default
70) for their UDP ports, and live port 0 (any free port), so they clash with nobody.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import socket
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from gcs.runlog.layout import foxglove_layout, layout_json, layout_path, panel_topics
from gcs.runlog.live import LiveView
from gcs.runlog.writer import RunLogger

websockets = pytest.importorskip("websockets")

ROOT = Path(__file__).resolve().parent.parent
BASE_INSTANCE = int(os.environ.get("GCS_TEST_INSTANCE", "70"))
#: the SDK's server speaks foxglove.sdk.v1; older servers (and the brief of the protocol) say
#: foxglove.websocket.v1: a client offers both, as Foxglove does
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _mcap(path: Path) -> tuple[dict[str, tuple[str, bytes]], list[tuple[str, int, bytes]]]:
    """({topic: (schema name, schema bytes)}, [(topic, log_time, data), ...]) of a log."""
    channels, messages = {}, []
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            channels[channel.topic] = (schema.name, bytes(schema.data))
            messages.append((channel.topic, msg.log_time, bytes(msg.data)))
    return channels, messages


def _log_a_little(log: RunLogger, t0_ns: int, count: int) -> None:
    for k in range(count):
        t = t0_ns + k * 50_000_000
        log.log_pose(0, t, (k, 2.0, 10.0))
        log.log_pose(1, t, (k, -2.0, 10.0))
        log.log_state(0, t, (1.0, 0.0, 0.0), mode="GUIDED", armed=True)
        if k % 4 == 0:
            log.log_tf(t, {0: (k, 2.0, 10.0), 1: (k, -2.0, 10.0)})
            log.log_scene(t, {0: (k, 2.0, 10.0), 1: (k, -2.0, 10.0)}, 1.5, ellipsoid_c=2.0)
    log.log_event("info", "phase transform", t0_ns)


class RecordingSink:
    def __init__(self, fail: bool = False) -> None:
        self.channels: dict[str, tuple[str, bytes]] = {}
        self.messages: list[tuple[str, int, bytes]] = []
        self.fail = fail

    def on_channel(self, topic: str, schema_name: str, schema_json: bytes) -> None:
        if self.fail:
            raise RuntimeError("sink down")
        assert topic not in self.channels, f"{topic} announced twice"
        self.channels[topic] = (schema_name, schema_json)

    def on_message(self, topic: str, data: bytes, t_ns: int) -> None:
        if self.fail:
            raise OSError("sink down")
        assert topic in self.channels, f"message on {topic} before its channel"
        self.messages.append((topic, t_ns, data))


# -- the sink interface ---------------------------------------------------------------------------


def test_runlogger_hands_its_sink_every_channel_and_message_as_written(tmp_path):
    sink = RecordingSink()
    with RunLogger(tmp_path / "a.mcap", {"mission": {"n": 2}}, sink=sink) as log:
        _log_a_little(log, 3_000_000_000, 20)
        log.log("/custom/thing", {"x": 1}, 3_100_000_000)  # no schema of its own: gcs.Json
    channels, messages = _mcap(tmp_path / "a.mcap")
    assert sink.channels == channels  # same topics, schema names and schema bytes
    assert sorted(sink.messages) == sorted(messages) and len(messages) == log.message_count > 60
    assert sink.channels["/vehicle/0/pose"][0] == "foxglove.PoseInFrame"
    assert log.sink_errors == 0


def test_a_failing_sink_is_counted_and_reported_once_and_the_log_is_whole(tmp_path):
    reported: list[str] = []
    with RunLogger(tmp_path / "b.mcap", sink=RecordingSink(fail=True), on_sink_error=reported.append) as log:
        _log_a_little(log, 0, 10)
    channels, messages = _mcap(tmp_path / "b.mcap")
    assert len(messages) == log.message_count > 30
    assert log.sink_errors == len(messages) + len(channels)  # every call failed, none stopped the log
    assert len(reported) == 1 and "sink down" in reported[0] and "\n" not in reported[0]


# -- the server, fed by a RunLogger ------------------------------------------------------------------


class Client:
    """A minimal Foxglove WebSocket client: advertise → subscribe → message data."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.subs: dict[int, str] = {}  # subscription id -> topic

    @classmethod
    async def connect(cls, port: int) -> Client:
        ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS)
        assert ws.subprotocol in SUBPROTOCOLS
        return cls(ws)

    def _take(self, frame) -> tuple[str, int, bytes] | None:
        if isinstance(frame, bytes):
            op, sub, t_ns = struct.unpack_from("<BIQ", frame)
            assert op == 0x01, f"binary opcode {op}"
            return self.subs[sub], t_ns, frame[13:]
        msg = json.loads(frame)
        if msg["op"] == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch
        return None

    async def until_advertised(self, topic: str, timeout_s: float) -> dict:
        while topic not in self.channels:
            self._take(await asyncio.wait_for(self.ws.recv(), timeout_s))
        return self.channels[topic]

    async def subscribe(self, topic: str) -> None:
        sub = len(self.subs) + 1
        self.subs[sub] = topic
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sub, "channelId": self.channels[topic]["id"]}]}))

    async def next_message(self, timeout_s: float) -> tuple[str, int, bytes]:
        while True:
            got = self._take(await asyncio.wait_for(self.ws.recv(), timeout_s))
            if got is not None:
                return got


def test_live_view_serves_what_the_logger_writes_with_the_same_schema_and_bytes(tmp_path):
    async def main():
        live = LiveView.start(0)
        try:
            assert live.url == f"ws://127.0.0.1:{live.port}" and live.port > 0
            log = RunLogger(tmp_path / "c.mcap", sink=live)
            log.log_pose(0, 1_000_000_000, (0.0, 0.0, 5.0))  # the channel exists before anyone connects
            client = await Client.connect(live.port)
            await client.until_advertised("/vehicle/0/pose", 5)
            await client.subscribe("/vehicle/0/pose")
            await asyncio.sleep(0.2)  # the subscription reaches the server
            _log_a_little(log, 2_000_000_000, 10)
            got = [await client.next_message(5) for _ in range(10)]
            await client.until_advertised("/fleet/events", 5)  # the last new channel
            log.close()
            await client.ws.close()
            return got, client.channels
        finally:
            live.close()
            live.close()  # idempotent

    got, advertised = asyncio.run(main())
    channels, messages = _mcap(tmp_path / "c.mcap")
    pose = [(t, d) for topic, t, d in messages if topic == "/vehicle/0/pose"]
    assert [(t, d) for _, t, d in got] == pose[1:]  # in order, nothing else, the file's own bytes
    ch = advertised["/vehicle/0/pose"]
    assert (ch["schemaName"], ch["schema"].encode()) == channels["/vehicle/0/pose"]
    assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
    assert set(advertised) == set(channels)


# -- a whole run, watched --------------------------------------------------------------------------


@pytest.mark.timeout(120)
def test_a_live_run_streams_one_vehicles_poses_while_it_flies(tmp_path):
    """Orchestrator + 3 agent processes on the fake backend, served on a free port: a client that
    subscribed to vehicle 1's pose receives it during the run, as the MCAP has it."""
    from gcs.live.orchestrator import TransformConfig, run_transform

    topic = "/vehicle/1/pose"
    log_path = tmp_path / "live.mcap"
    cfg = TransformConfig(start="line", goal="V", n=3, backend="fake", speedup=10.0, land=False,
                          force=True, first_instance=BASE_INSTANCE + 46, log_path=str(log_path),
                          live_port=0)

    async def main():
        lines: list[str] = []
        port: asyncio.Future = asyncio.get_running_loop().create_future()

        def echo(text: str) -> None:
            lines.append(text)
            m = re.match(r"live view: ws://127\.0\.0\.1:(\d+) ", text)
            if m and not port.done():
                port.set_result(int(m.group(1)))

        run = asyncio.create_task(run_transform(cfg, echo=echo))
        client = await Client.connect(await asyncio.wait_for(port, 30))
        advertised = await client.until_advertised(topic, 60)
        await client.subscribe(topic)
        during: list[tuple[int, bytes]] = []
        while not run.done() and len(during) < 2000:
            try:
                t_topic, t_ns, data = await client.next_message(2)
            except asyncio.TimeoutError:
                continue
            except websockets.ConnectionClosed:  # the run ended and took its server along
                break
            assert t_topic == topic
            if not run.done():
                during.append((t_ns, data))
        summary = await run
        await client.ws.close()
        return summary, lines, advertised, during

    summary, lines, advertised, during = asyncio.run(main())
    assert summary["completed"], summary.get("error")
    banner = [ln for ln in lines if ln.startswith("live view: ")]
    assert len(banner) == 1 and str(layout_path()) in banner[0]
    channels, messages = _mcap(log_path)
    logged = [(t, d) for tp, t, d in messages if tp == topic]
    assert len(during) >= 10, f"only {len(during)} poses arrived during the run"
    assert set(during) <= set(logged)  # each one as the MCAP has it: same time, same JSON bytes
    for t_ns, data in during[:3]:
        m = json.loads(data)
        assert m["frame_id"] == "fleet_enu" and set(m["pose"]["position"]) == {"x", "y", "z"}
        assert m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] == t_ns
    assert (advertised["schemaName"], advertised["schema"].encode()) == channels[topic]
    # the layout's panels show topics this run wrote, with the fields they plot
    layout = foxglove_layout(3)
    assert panel_topics(layout) <= set(channels)
    first = {tp: json.loads(d) for tp, _, d in reversed(messages)}
    for cfg_ in layout["configById"].values():
        for p in cfg_.get("paths", ()):
            tp, _, path = p["value"].partition(".")
            value = first[tp]
            for key in path.split("."):
                value = value[key]
            assert isinstance(value, (int, float)), p["value"]


# -- the CLI's port checks ---------------------------------------------------------------------------


def _gcs(args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "gcs", *args], capture_output=True, text=True, timeout=60,
                          env=env, cwd=ROOT)


def test_a_taken_or_invalid_live_port_is_one_line_and_starts_nothing(tmp_path):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    base = ["transform", "--force", "--backend", "fake", "-n", "3", "--from", "line", "--to", "V", "--altitude", "4", "--quiet",
            "--instance", str(BASE_INSTANCE + 46)]
    try:
        taken = _gcs([*base, "--log", str(tmp_path / "taken.mcap"), "--live-port", str(port)])
    finally:
        busy.close()
    invalid = _gcs([*base, "--log", str(tmp_path / "invalid.mcap"), "--live-port", "70000"])
    for r, code, words in ((taken, 1, f"port {port} on 127.0.0.1 is already in use"),
                           (invalid, 2, "--live-port must be in 0..65535")):
        lines = r.stderr.strip().splitlines()
        assert r.returncode == code and len(lines) == 1 and words in lines[0], r.stderr
        assert "Traceback" not in r.stderr + r.stdout
    assert not list(tmp_path.glob("*.mcap")) and not list(tmp_path.iterdir())  # no log, no run dir


# -- the shipped layout --------------------------------------------------------------------------------


def test_shipped_layout_is_the_generated_one_with_3d_map_plot_and_log_panels():
    shipped = layout_path().read_text()
    assert shipped == layout_json(), "gcs/runlog/foxglove-layout.json is stale: regenerate it with layout_json()"
    layout = json.loads(shipped)
    kinds = {pid.split("!")[0] for pid in layout["configById"]}
    assert kinds == {"3D", "map", "Plot", "RosOut"}

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])
    topics = panel_topics(layout)
    assert {"/fleet/scene", "/tf", "/fleet/events", "/vehicle/12/pose", "/vehicle/12/dmpc"} <= topics

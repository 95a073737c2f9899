"""Live view: a run's log served over the Foxglove WebSocket protocol while the fleet flies.

:class:`LiveView` is a :class:`gcs.runlog.writer.LogSink`. The :class:`~gcs.runlog.writer.RunLogger`
hands it every channel (the MCAP's topic, schema name and JSON schema) and every message (the
file's own JSON bytes at the file's log time, mission clock [ns]); it forwards them to the
WebSocket server of ``foxglove-sdk``, Foxglove's own implementation of the protocol, which
advertises the channels to each client and sends each one what it subscribed to. Usage::

    live = LiveView.start(8765)          # LiveViewError when the port is taken
    with RunLogger(path, meta, sink=live) as log:
        ...
    live.close()                         # after the log: every message has been handed over

In Foxglove: Open connection → Foxglove WebSocket → ``ws://127.0.0.1:8765``; the panels:
Layouts → Import from file → :func:`gcs.runlog.layout.layout_path`.

Cost: a dict look-up and one call into the SDK per message; nothing is encoded twice. Measured
(RunLogger at 3,000 messages/s, 26 channels, this 2-core VM): with no viewer, within noise
(0.2 µs a call, against ~30 µs for the file's own write); with one viewer subscribed to every
channel, 8–11 % of a core more, most of it in the SDK's own threads (framing and sending each
message). The SDK queues up to ``BACKLOG`` messages per client and drops the oldest for a client
that cannot keep up, so a slow or stalled viewer never slows the run (the RunLogger counts a
failing sink and carries on).
"""

from __future__ import annotations

import socket
from typing import Any

from core.errors import ConfigError, LiveViewError

HOST = "127.0.0.1"  #: loopback only: the live view is for this machine's Foxglove
DEFAULT_PORT = 8765  #: Foxglove's default WebSocket port
BACKLOG = 1024  #: messages queued per client before the oldest are dropped
SERVER_NAME = "formation-gcs"


def check_port(port: int, host: str = HOST) -> None:
    """Raise ConfigError for a port outside 0..65535, LiveViewError when ``host:port`` already
    has a listener. Port 0 (any free port) is not checked."""
    if not 0 <= int(port) <= 65535:
        raise ConfigError(f"--live-port must be in 0..65535, got {port}")
    if port == 0:
        return
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        # as the server binds (tokio sets SO_REUSEADDR): a TIME_WAIT left by a previous run does
        # not count as taken, a listener does
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, int(port)))
    except OSError as exc:
        raise LiveViewError(f"live view: port {port} on {host} is already in use "
                            f"({exc.strerror or exc}); pick another with --live-port") from None
    finally:
        s.close()


class LiveView:
    """The Foxglove WebSocket server of one run (a LogSink). Build it with :meth:`start`."""

    def __init__(self, server: Any, context: Any) -> None:
        self._server = server
        self._context = context  # our own: channels of two runs in one process never meet
        self._channels: dict[str, Any] = {}  # topic -> foxglove.Channel
        self._send: dict[str, Any] = {}  # topic -> its channel's log(data, log_time)
        self.port: int = int(server.port)  #: the port it listens on (the one asked for, or any free one for 0)
        self.closed = False

    @classmethod
    def start(cls, port: int = DEFAULT_PORT, host: str = HOST) -> LiveView:
        """Listen on ``host:port`` (0: any free port). LiveViewError, one line, when it cannot."""
        check_port(port, host)
        try:
            import foxglove
        except ImportError as exc:
            raise LiveViewError(f"live view needs the foxglove-sdk package ({exc})") from None
        context = foxglove.Context()
        try:
            server = foxglove.start_server(name=SERVER_NAME, host=host, port=int(port),
                                           context=context, message_backlog_size=BACKLOG)
        except (RuntimeError, OverflowError, ValueError) as exc:
            raise LiveViewError(f"live view: cannot listen on {host}:{port} ({exc}); pick another "
                                "port with --live-port") from None
        return cls(server, context)

    @property
    def url(self) -> str:
        """Where Foxglove connects, ``ws://127.0.0.1:<port>``."""
        return f"ws://{HOST}:{self.port}"

    def banner(self) -> str:
        """The one line that tells the user how to watch."""
        from gcs.runlog.layout import layout_path

        return (f"live view: {self.url} (Foxglove: Open connection → Foxglove WebSocket); "
                f"layout: {layout_path()}")

    # -- LogSink ------------------------------------------------------------------------------

    def on_channel(self, topic: str, schema_name: str, schema_json: bytes) -> None:
        """Advertise ``topic`` with the MCAP's schema (JSON messages, ``jsonschema``)."""
        if self.closed or topic in self._channels:
            return
        import foxglove

        schema = foxglove.Schema(name=schema_name, encoding="jsonschema", data=bytes(schema_json))
        channel = foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._context)
        self._channels[topic] = channel
        # the bytes are JSON already: straight to the SDK's channel (Channel.log would check the
        # type and encoding of every message again, 1 µs of 1.2)
        self._send[topic] = channel.base.log

    def on_message(self, topic: str, data: bytes, t_ns: int) -> None:
        """Send one message's JSON bytes at log time ``t_ns`` [ns, mission clock]."""
        send = self._send.get(topic)
        if send is not None:
            send(data, t_ns)

    def close(self) -> None:
        """Stop the server (clients see it go). Idempotent."""
        if self.closed:
            return
        self.closed = True
        channels, self._channels, self._send = self._channels, {}, {}
        try:
            for channel in channels.values():
                channel.close()
        finally:
            self._server.stop()

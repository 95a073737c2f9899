"""Read run logs written by :mod:`gcs.runlog.writer`, including files cut short by a killed writer.

The reader walks the file record by record (chunk by chunk) instead of trusting the summary at
the end, so a file without footer/summary is read as far as it goes: every complete chunk is
recovered, and :class:`LogContents` says how much (messages, last time, bytes). Only the topics
asked for are kept (raw JSON bytes); :func:`decode` parses one topic in one ``json.loads`` call.

    log = read_log("logs/run.mcap", topics=lambda t: t.endswith("/pose"))
    check_ours(log)                      # LogFormatError if another tool wrote it
    for t_ns, msg in decode(log, "/vehicle/0/pose"): ...

:func:`recover` writes a clean, complete copy (``gcs log recover IN OUT``).
"""

from __future__ import annotations

import gc
import json
import mmap
import os
import re
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from core.errors import InputError, LogError, LogFormatError
from gcs.runlog import writer

MAGIC = b"\x89MCAP0\r\n"

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_METADATA, _OP_DATA_END = 0x0C, 0x0F

_REC = struct.Struct("<BQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, crc
_CHUNK_REC = struct.Struct("<BQHIQ")  # opcode, length | message: channel, sequence, log time

_POSE_TOPIC_RE = re.compile(r"^/vehicle/(\d+)/pose$")


@dataclass(frozen=True)
class Channel:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass
class TopicData:
    """Raw messages of one topic, in file order: log times [ns] and JSON bytes."""

    times: list[int] = field(default_factory=list)
    datas: list[bytes] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.times)

    def __iter__(self):
        return zip(self.times, self.datas)


@dataclass
class LogContents:
    """What was read from one log file.

    ``messages[topic]`` (:class:`TopicData`) holds log times and raw JSON bytes of the topics
    asked for, in file order. ``complete`` is False for a file without footer (writer killed): then
    ``stopped_because`` says where reading ended.
    """

    path: Path
    header_library: str = ""
    complete: bool = False
    stopped_because: str = ""
    bytes_total: int = 0
    bytes_read: int = 0
    chunks: int = 0
    message_count: int = 0  #: all topics
    first_ns: int | None = None
    last_ns: int | None = None
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: dict[str, TopicData] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)  #: messages per topic (all topics)

    @property
    def topics(self) -> set[str]:
        return {c.topic for c in self.channels.values()}

    def meta(self, name: str) -> Any:
        """Metadata record ``name`` as the value the writer was given (via its JSON copy),
        or None."""
        rec = self.metadata.get(name)
        if rec is None:
            return None
        if writer.JSON_KEY in rec:
            try:
                return json.loads(rec[writer.JSON_KEY])
            except ValueError:
                pass
        return {k: v for k, v in rec.items() if k != writer.JSON_KEY}

    @property
    def vehicle_ids(self) -> list[int]:
        """Vehicle ids that have a pose channel, sorted."""
        ids = set()
        for t in self.topics:
            m = _POSE_TOPIC_RE.match(t)
            if m:
                ids.add(int(m.group(1)))
        return sorted(ids)

    @property
    def duration_s(self) -> float:
        if self.first_ns is None or self.last_ns is None:
            return 0.0
        return (self.last_ns - self.first_ns) / 1e9

    def recovery_note(self) -> str:
        """One line on a truncated file: how much was recovered."""
        if self.complete:
            return ""
        last = "" if self.last_ns is None else f", up to t={self.duration_s:.1f} s"
        return (f"{self.path} is truncated ({self.stopped_because}); recovered "
                f"{self.message_count} messages in {self.chunks} chunks{last} "
                f"({self.bytes_read} of {self.bytes_total} bytes)")


def _str(buf: bytes, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    return buf[off:off + n].decode("utf-8", "replace"), off + n


def _map(buf: bytes, off: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    out: dict[str, str] = {}
    while off < end:
        k, off = _str(buf, off)
        v, off = _str(buf, off)
        out[k] = v
    return out, end


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    raise LogFormatError(f"unsupported chunk compression {compression!r}")


TopicFilter = Callable[[str], bool] | Iterable[str] | None


def read_log(path: str | Path, topics: TopicFilter = None) -> LogContents:
    """Read ``path``; keep raw messages of ``topics`` (a predicate, a collection of names, or
    None for all). Raises :class:`LogFormatError` if the file is not an MCAP, InputError if it
    cannot be opened."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            if os.fstat(f.fileno()).st_size < len(MAGIC):
                raise LogFormatError(f"{path} is not an MCAP file")
            # mapped, not read: a long log costs only the pages the walk touches
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path} is a directory, not an MCAP file") from None
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        return _read(path, buf, topics)
    finally:
        buf.close()


def _read(path: Path, buf: Any, topics: TopicFilter) -> LogContents:
    if buf[:len(MAGIC)] != MAGIC:
        raise LogFormatError(f"{path} is not an MCAP file")
    if callable(topics):
        want: Callable[[str], bool] = topics
    elif topics is None:
        want = lambda _t: True  # noqa: E731
    else:
        names = set(topics)
        want = names.__contains__

    log = LogContents(path=path, bytes_total=len(buf))
    schemas: dict[int, tuple[str, str, bytes]] = {}
    # indexed by channel id (u16): lists are faster than dicts in the hot loop
    keep: list[TopicData | None] = [None] * 65536  # -> the TopicData in log.messages
    counts = [0] * 65536
    state = {"first": None, "last": None, "n": 0}

    def on_channel(body: bytes) -> None:
        cid, sid = struct.unpack_from("<HH", body, 0)
        topic, o = _str(body, 4)
        enc, o = _str(body, o)
        sname, senc, sdata = schemas.get(sid, ("", "", b""))
        ch = Channel(cid, topic, enc, sname, senc, sdata)
        log.channels[cid] = ch
        if want(topic):
            keep[cid] = log.messages.setdefault(topic, TopicData())

    def on_schema(body: bytes) -> None:
        (sid,) = _U16.unpack_from(body, 0)
        name, o = _str(body, 2)
        enc, o = _str(body, o)
        (n,) = _U32.unpack_from(body, o)
        schemas[sid] = (name, enc, body[o + 4:o + 4 + n])

    def scan_chunk(data: bytes) -> None:
        """Walk the records of one decompressed chunk. The hot loop: one unpack per record
        (every record in a chunk is at least 23 bytes: message, channel or schema)."""
        off, end = 0, len(data)
        unpack = _CHUNK_REC.unpack_from
        while off + 9 <= end:
            op, length, cid, _seq, t = unpack(data, off)
            nxt = off + 9 + length
            if op == _OP_MESSAGE:
                counts[cid] += 1
                td = keep[cid]
                if td is not None:
                    td.times.append(t)
                    td.datas.append(data[off + 31:nxt])
            elif op == _OP_CHANNEL:
                on_channel(data[off + 9:nxt])
            elif op == _OP_SCHEMA:
                on_schema(data[off + 9:nxt])
            off = nxt

    def scan(data: bytes, start: int, end: int) -> int:
        """Walk the top-level records in data[start:end]; return the offset reached."""
        off = start
        unpack_rec = _REC.unpack_from
        try:
            while off + 9 <= end:
                op, length = unpack_rec(data, off)
                body_start = off + 9
                body_end = body_start + length
                if body_end > end:
                    log.stopped_because = f"record cut off at byte {off}"
                    break
                if op == _OP_CHUNK:
                    t_lo, t_hi, usize, _crc = _CHUNK_HEAD.unpack_from(data, body_start)
                    comp, o = _str(data, body_start + 28)
                    (rlen,) = _U64.unpack_from(data, o)
                    o += 8
                    try:
                        inner = _decompress(comp, data[o:o + rlen], usize)
                    except LogFormatError:
                        raise
                    except Exception as exc:  # corrupt chunk: stop here, keep what we have
                        log.stopped_because = f"corrupt chunk at byte {off} ({type(exc).__name__})"
                        break
                    try:
                        scan_chunk(inner)
                    except struct.error:
                        log.stopped_because = f"corrupt chunk at byte {off}"
                        break
                    state["first"] = t_lo if state["first"] is None else min(state["first"], t_lo)
                    state["last"] = t_hi if state["last"] is None else max(state["last"], t_hi)
                    log.chunks += 1
                elif op == _OP_MESSAGE:  # unchunked file
                    cid, _seq, t, _pt = _MSG_HEAD.unpack_from(data, body_start)
                    counts[cid] += 1
                    state["first"] = t if state["first"] is None else min(state["first"], t)
                    state["last"] = t if state["last"] is None else max(state["last"], t)
                    td = keep[cid]
                    if td is not None:
                        td.times.append(t)
                        td.datas.append(data[body_start + 22:body_end])
                elif op == _OP_CHANNEL:
                    on_channel(data[body_start:body_end])
                elif op == _OP_SCHEMA:
                    on_schema(data[body_start:body_end])
                elif op == _OP_METADATA:
                    name, o = _str(data, body_start)
                    log.metadata[name], _ = _map(data, o)
                elif op == _OP_HEADER:
                    _profile, o = _str(data, body_start)
                    log.header_library, _ = _str(data, o)
                elif op == _OP_FOOTER:
                    log.complete = True
                    off = body_end
                    break
                off = body_end
        except struct.error:
            log.stopped_because = f"record cut off at byte {off}"
        return off

    end_off = scan(buf, len(MAGIC), len(buf))
    log.bytes_read = end_off
    if not log.complete and not log.stopped_because:
        log.stopped_because = "no footer"
    log.first_ns, log.last_ns = state["first"], state["last"]
    log.counts = {log.channels[c].topic if c in log.channels else f"#{c}": k
                  for c, k in enumerate(counts) if k or c in log.channels}
    log.message_count = sum(log.counts.values())
    return log


def check_ours(log: LogContents) -> None:
    """Raise :class:`LogFormatError` (one line, naming what is missing) unless ``log`` is a
    run log of this tool with at least one vehicle pose channel."""
    has_meta = writer.FORMAT_METADATA in log.metadata
    if not log.vehicle_ids:
        what = "no /vehicle/<i>/pose channels"
        if not has_meta:
            what += f" and no '{writer.FORMAT_METADATA}' metadata"
            raise LogFormatError(f"{log.path} is not a formation-gcs log: {what}")
        raise LogFormatError(f"{log.path} has {what}: nothing to analyse")
    for c in log.channels.values():
        if c.topic.startswith("/vehicle/") and c.message_encoding != "json":
            raise LogFormatError(f"{log.path}: channel {c.topic} has message encoding "
                                 f"{c.message_encoding!r}, expected 'json'")


#: a JSON array of arrays of numbers (e.g. a (K, 3) predicted trajectory)
_MATRIX_RE = re.compile(rb"\[\[[-+0-9.eEnul,\[\] ]*\]\]")


def decode(log: LogContents, topic: str, drop_matrices: bool = False
           ) -> list[tuple[int, dict[str, Any]]]:
    """All kept messages of ``topic`` as ``(log_time_ns, dict)``, in one ``json.loads`` call.

    ``drop_matrices``: replace every array of arrays of numbers by null before parsing (6x
    faster on DMPC steps, whose predicted trajectories the metrics do not need)."""
    raw = log.messages.get(topic)
    if not raw:
        return []
    gc_was = gc.isenabled()
    gc.disable()  # many small dicts: the cyclic GC would run dozens of times for nothing
    try:
        blob = b"[" + b",".join(raw.datas) + b"]"
        if drop_matrices:
            blob = _MATRIX_RE.sub(b"null", blob)
        try:
            objs = json.loads(blob)
        except ValueError:
            objs = []
            for d in raw.datas:  # find the bad one(s); keep the rest
                try:
                    objs.append(json.loads(d))
                except ValueError:
                    objs.append(None)
        return [(t, o) for t, o in zip(raw.times, objs) if type(o) is dict]
    finally:
        if gc_was:
            gc.enable()


@dataclass(frozen=True)
class RecoveryReport:
    out_path: Path
    was_complete: bool
    messages: int
    chunks: int
    duration_s: float
    note: str


def recover(in_path: str | Path, out_path: str | Path) -> RecoveryReport:
    """Write a clean, complete MCAP copy of ``in_path`` (which may be truncated): every schema,
    channel, metadata record and message that could be read, with a proper summary/footer."""
    from mcap.writer import CompressionType, Writer

    in_path, out_path = Path(in_path), Path(out_path)
    if out_path.exists() and out_path.resolve() == in_path.resolve():
        raise InputError("recover: OUT must be a different file from IN")
    log = read_log(in_path, topics=None)
    if not log.channels:
        raise LogFormatError(f"{in_path} has no readable channels (nothing to recover)")
    try:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        f = open(out_path, "wb")
    except OSError as exc:
        raise LogError(f"cannot create {out_path}: {exc.strerror or exc}") from None
    with f:
        w = Writer(f, chunk_size=1024 * 1024, compression=CompressionType.LZ4)
        w.start(profile="", library=log.header_library or "formation-gcs recover")
        for name, rec in log.metadata.items():
            w.add_metadata(name, rec)
        sids: dict[tuple[str, str, bytes], int] = {}
        cids: dict[int, int] = {}
        for c in sorted(log.channels.values(), key=lambda c: c.id):
            key = (c.schema_name, c.schema_encoding, c.schema_data)
            if key not in sids:
                sids[key] = w.register_schema(c.schema_name, c.schema_encoding, c.schema_data) \
                    if c.schema_name or c.schema_data else 0
            cids[c.id] = w.register_channel(c.topic, c.message_encoding, sids[key])
        by_topic = {c.topic: cids[c.id] for c in log.channels.values()}
        # messages back in log-time order across topics (each topic is already in file order)
        merged = [(t, by_topic[topic], d) for topic, td in log.messages.items()
                  for t, d in td]
        merged.sort(key=lambda r: r[0])
        for t, cid, d in merged:
            w.add_message(channel_id=cid, log_time=t, publish_time=t, data=d)
        w.finish()
    return RecoveryReport(out_path, log.complete, log.message_count, log.chunks, log.duration_s,
                          log.recovery_note())

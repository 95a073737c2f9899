"""The control channel between orchestrator and agents: TCP, one JSON object a line, both ways."""

from __future__ import annotations

import asyncio
import math
from typing import Any, Callable

import numpy as np
import orjson

_OPTS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS | orjson.OPT_APPEND_NEWLINE


def json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(type(o).__name__)


def encode_line(msg: dict) -> bytes:
    """One control-channel line: compact JSON (orjson; numpy arrays as lists, NaN/inf as null)
    and a newline."""
    return orjson.dumps(msg, default=json_default, option=_OPTS)


def decode_line(line: bytes) -> Any:
    """The JSON of one line; ValueError (orjson.JSONDecodeError) when it is not JSON."""
    return orjson.loads(line)



async def read_json_lines(reader: asyncio.StreamReader):
    """The control channel's framing, both directions: one JSON object a line; a line that is
    not JSON is skipped. Ends at EOF."""
    while True:
        line = await reader.readline()
        if not line:
            return
        try:
            yield orjson.loads(line)
        except orjson.JSONDecodeError:
            continue


#: How every telemetry report's line begins (:func:`encode_line` of a dict whose first key is
#: ``type``): the orchestrator recognises superseded telemetry without parsing it.
TELEMETRY_PREFIX = b'{"type":"telemetry"'


async def read_json_batches(reader: asyncio.StreamReader, on_conflated: "Callable[[int], None] | None" = None,
                            chunk_bytes: int = 1 << 16, shed: "Callable[[bytes], bool] | None" = None):
    """The orchestrator's side of the framing: like :func:`read_json_lines`, but reading what has
    arrived in one go and, of the telemetry lines in it, parsing only the newest: a batch holds
    more than one telemetry report only when the reader fell behind its agent (a saturated
    machine), and then the newest state matters, not a backlog of old ones. ``on_conflated(k)``
    is told how many were skipped. Every other report is kept, except lines ``shed(line)``
    rejects unparsed (a stopping orchestrator: parsing a backlog held the stop up). Ends at EOF."""
    buf = b""
    while True:
        chunk = await reader.read(chunk_bytes)
        if not chunk:
            return
        buf += chunk
        *lines, buf = buf.split(b"\n")
        tel = [k for k, ln in enumerate(lines) if ln.startswith(TELEMETRY_PREFIX)]
        skip = set(tel[:-1])
        if skip and on_conflated is not None:
            on_conflated(len(skip))
        for k, line in enumerate(lines):
            if k in skip or not line.strip() or (shed is not None and shed(line)):
                continue
            try:
                yield orjson.loads(line)
            except orjson.JSONDecodeError:
                continue


#: What a report of each heavy kind contains (not necessarily first): a stopping orchestrator
#: drops these unparsed.
HEAVY_MARKERS = (b'"type":"telemetry"', b'"type":"step"', b'"type":"udp"')


def is_heavy(line: bytes) -> bool:
    """A telemetry, step or udp report (by substring, without parsing)."""
    return any(m in line for m in HEAVY_MARKERS)

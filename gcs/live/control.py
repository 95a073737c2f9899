"""The control channel between orchestrator and agents: TCP, one JSON object a line, both ways."""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

import numpy as np


def json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(type(o).__name__)



async def read_json_lines(reader: asyncio.StreamReader):
    """The control channel's framing, both directions: one JSON object a line; a line that is
    not JSON is skipped. Ends at EOF."""
    while True:
        line = await reader.readline()
        if not line:
            return
        try:
            yield json.loads(line)
        except json.JSONDecodeError:
            continue



"""Test helper: lease SITL instance numbers 20-39 so concurrent test runs never share ports.

Each instance is leased with an exclusive ``fcntl`` lock on ``/tmp/formation-gcs-sitl-<i>.lock``
(released when the test ends, or when its process dies) and only if all its ports are free.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from typing import Iterator

from sitl.ardupilot import instance_ports
from sitl.backend import port_free

TEST_INSTANCES = range(20, 40)


def _ports_free(instance: int) -> bool:
    p = instance_ports(instance)
    return all(port_free(x) for x in p.tcp) and port_free(p.rc_in_udp, socket.SOCK_DGRAM)


@contextlib.contextmanager
def lease(count: int, timeout_s: float = 120.0) -> Iterator[int]:
    """Lease ``count`` consecutive free instances; yields the first one."""
    deadline = time.monotonic() + timeout_s
    while True:
        for first in range(TEST_INSTANCES.start, TEST_INSTANCES.stop - count + 1):
            fds = []
            try:
                for i in range(first, first + count):
                    fd = os.open(f"/tmp/formation-gcs-sitl-{i}.lock", os.O_CREAT | os.O_RDWR, 0o666)
                    fds.append(fd)
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    if not _ports_free(i):
                        raise BlockingIOError
            except BlockingIOError:
                for fd in fds:
                    os.close(fd)
                continue
            try:
                yield first
            finally:
                for fd in fds:
                    os.close(fd)
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {count} free SITL test instances in 20-39 within {timeout_s:.0f} s")
        time.sleep(0.2)

"""The live run's assignment, in a process of its own: ``python -m gcs.live.assign_worker``.

The GA is pure Python and numpy. Run in a thread of the orchestrator it fights the event loop
for the GIL; on a saturated machine both then crawl (40 vehicles with ``--force``: 240 s for a GA
that takes 0.6 s alone, while agents' reports piled up unread). In its own process it gets its
own share of the CPU, the loop keeps serving the agents, and a stop kills it at once.

The worker is started before the fleet, while the machine is idle, and imports the solvers then
(scipy alone took seconds to import on the saturated machine). Protocol on stdin/stdout: the
worker writes ``READY\\n``; then each request is a pickled ``dict`` of :func:`core.assign.assign`
keywords, and each answer a pickled ``("ok", AssignmentResult)`` or ``("error", class name,
message)``, both framed by an 8-byte big-endian length.
"""

from __future__ import annotations

import asyncio
import pickle
import signal
import sys
from typing import Any

from core.errors import GcsError, InputError

READY = b"READY\n"


def _frame(obj: Any) -> bytes:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return len(data).to_bytes(8, "big") + data


def main() -> int:
    try:  # Linux: die with the orchestrator (belt and braces with stdin's EOF)
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)
    except OSError:
        pass
    from core.assign import assign, load_solvers

    load_solvers()
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    out.write(READY)
    out.flush()
    while True:
        head = inp.read(8)
        if len(head) < 8:
            return 0
        req = pickle.loads(inp.read(int.from_bytes(head, "big")))
        try:
            ans: tuple = ("ok", assign(**req))
        except Exception as exc:  # noqa: BLE001 - handed back to the orchestrator, which raises it
            ans = ("error", type(exc).__name__, str(exc), isinstance(exc, GcsError))
        out.write(_frame(ans))
        out.flush()


class AssignWorker:
    """The orchestrator's handle on one worker process (asyncio)."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc
        self._ready = False

    @classmethod
    async def start(cls, env: dict[str, str]) -> "AssignWorker":
        """Start the worker with environment ``env``."""
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "gcs.live.assign_worker", stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE, stderr=None, env=env, start_new_session=True)
        return cls(proc)

    async def assign(self, **kwargs: Any) -> Any:
        """:func:`core.assign.assign` with these keywords, in the worker. Raises GcsError (one line)
        if the worker died, and the worker's own error (an InputError keeps its message)."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        try:
            if not self._ready:
                line = await self.proc.stdout.readline()
                if line != READY:
                    raise GcsError(f"the assignment worker did not start (exit code {await self._code()})")
                self._ready = True
            self.proc.stdin.write(_frame(kwargs))
            await self.proc.stdin.drain()
            head = await self.proc.stdout.readexactly(8)
            ans = pickle.loads(await self.proc.stdout.readexactly(int.from_bytes(head, "big")))
        except (asyncio.IncompleteReadError, ConnectionError, BrokenPipeError):
            raise GcsError(f"the assignment worker died (exit code {await self._code()})") from None
        if ans[0] == "ok":
            return ans[1]
        _, name, message, ours = ans
        raise (InputError(message) if ours else GcsError(f"assignment failed: {name}: {message}"))

    async def _code(self) -> int | None:
        try:
            return await asyncio.wait_for(self.proc.wait(), 1.0)
        except asyncio.TimeoutError:
            return None

    async def close(self) -> None:
        """Kill the worker and reap it (at most ~1 s)."""
        self.kill()
        await self._code()

    def kill(self) -> None:
        """End the worker now (idempotent)."""
        if self.proc.returncode is None:
            try:
                self.proc.kill()
            except ProcessLookupError:
                pass


if __name__ == "__main__":
    sys.exit(main())

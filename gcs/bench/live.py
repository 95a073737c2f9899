"""``gcs bench live``: the live distributed transform at several fleet sizes (library half).

Each size is one whole ``gcs transform`` run (:func:`gcs.live.orchestrator.run_transform`: start
the fleet, take off, assign, fly, land, stop every process), one after the other on the same
SITL instances, each logged to its own MCAP. A size the preflight capacity estimate refuses is
flown anyway (``force``), with the estimate next to its row, unless it is beyond what even
``--force`` flies (slowed to the governor's floor it still does not fit): that size's row is a
FAIL that says so, and it is not flown. Every figure of a row comes from
the run's summary (:func:`row_from_summary`); a run that did not complete still gives its row,
as a FAIL with what was measured and its error line.

CPU is per vehicle, as % of one core: a part's CPU seconds / N / the wall seconds they were
measured over (``cpu_s.wall_s``, from the orchestrator's start to the stop) × 100. The
orchestrator's own seconds are the process's, which also ran the previous sizes (and the
imports): the bench subtracts what the process had used before the size began.
"""

from __future__ import annotations

import asyncio
import datetime as _dt
import math
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from core.errors import BeyondCapacityError, ConfigError, GcsError
from gcs.catalog import NO_AUTOPILOT_MODEL

#: Fleet sizes flown by default.
DEFAULT_SIZES = (13, 25, 50, 100)
#: Signals' exit codes (``gcs.live.orchestrator.Interrupted``): the bench stops there.
INTERRUPT_CODES = (130, 143)


def parse_sizes(text: str) -> tuple[int, ...]:
    """``"13,25,50"`` → (13, 25, 50); ConfigError (one line) unless every count is an integer ≥ 1."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        sizes = tuple(int(p) for p in parts)
    except ValueError:
        raise ConfigError(f"-n wants vehicle counts separated by commas (e.g. 13,25,50,100), got {text!r}") from None
    if not sizes or any(s < 1 for s in sizes):
        raise ConfigError(f"-n wants vehicle counts >= 1, got {text!r}")
    return sizes


@dataclass(frozen=True)
class LiveBenchConfig:
    """What to fly: one transform ``start`` → ``goal`` per size in ``sizes``, one after another."""

    sizes: tuple[int, ...] = DEFAULT_SIZES
    start: str = "grid"  #: start formation (name or file), resampled to each size
    goal: str = "O"  #: target formation (name or file), resampled to each size
    backend: str = "auto"  #: auto | builtin | ardupilot (fake: in-agent point masses, for tests)
    ardupilot_path: str | None = None
    speedup: float = 1.0  #: simulated time / wall time
    first_instance: int = 0  #: SITL instance of vehicle 0 of every size (ports 5760+10·i)
    #: the transform's time limit per size [s, mission time]; None: TransformConfig's
    transform_timeout_s: float | None = None
    #: where each size's MCAP goes; None: logs/bench-live-<UTC time>/
    log_dir: str | None = None
    #: before a size, wait this long for the previous size's ports to be released [s, wall]
    port_wait_wall_s: float = 20.0
    agents_per_process: int | None = None  #: logical agents per OS process (TransformConfig's)
    exchange: str = "near"  #: the exchange's neighbour selection (TransformConfig's)
    autopilot_model: str | None = None  #: the planner's autopilot model (TransformConfig's)
    collision_rows: str = "paper"  #: the planner's collision rows (TransformConfig's)

    def __post_init__(self) -> None:
        if not self.sizes or any(int(s) < 1 for s in self.sizes):
            raise ConfigError(f"-n wants vehicle counts >= 1, got {self.sizes}")
        t = self.transform_timeout_s
        if t is not None and not (math.isfinite(t) and t > 0):
            raise ConfigError(f"--timeout must be a positive number of seconds, got {t}")
        if not self.port_wait_wall_s >= 0:
            raise ConfigError(f"port wait must be >= 0 s, got {self.port_wait_wall_s}")

    def transform_config(self, n: int, log_path: str | None = None):
        """The ``TransformConfig`` of size ``n`` (validated; capacity refusal overridden)."""
        from gcs.live.orchestrator import TransformConfig

        extra = {} if self.transform_timeout_s is None else {"transform_timeout_s": self.transform_timeout_s}
        return TransformConfig(start=self.start, goal=self.goal, n=n, backend=self.backend,
                               ardupilot_path=self.ardupilot_path, speedup=self.speedup, log_path=log_path,
                               first_instance=self.first_instance, force=True,
                               agents_per_process=self.agents_per_process, exchange=self.exchange,
                               autopilot_model=self.autopilot_model, collision_rows=self.collision_rows, **extra)


@dataclass(frozen=True)
class LiveBenchRow:
    """One fleet size's figures, from its run summary. None: not measured (the run stopped first)."""

    n: int
    backend: str
    speedup: float
    ok: bool  #: the summary's verdict: completed, collision-free, record complete, final error ≤ target
    exit_code: int  #: the run's (``gcs transform``'s) exit code
    error: str | None  #: its error line, when it did not complete
    completed: bool
    duration_wall_s: float | None  #: the whole run [s, wall]
    transform_s: float | None  #: goals sent → all arrived, last formation leg [s, mission]
    arrived: bool  #: every vehicle arrived in the last formation
    # CPU per vehicle [% of one core]
    agent_cpu_pct: float | None
    simulator_cpu_pct: float | None
    orchestrator_cpu_pct: float | None
    total_cpu_pct: float | None
    # prediction datagrams of the whole fleet over the run [1/s, wall]
    datagrams_sent_per_s: float | None
    datagrams_received_per_s: float | None
    solve_ms_p50: float | None  #: DMPC step, build + solve [ms]
    solve_ms_p99: float | None
    lateness_ms_p99: float | None  #: control loop lateness [ms, wall]
    late_pct: float | None  #: late or missed DMPC steps [%]
    min_separation_m: float | None  #: Euclidean
    min_scaled_separation_m: float | None  #: the planner's ellipsoid metric
    collision_free: bool  #: both metrics ≥ r_min, and judged
    verdict: str  #: "collision-free", "too close (<metrics>)", "not judged" or "not flown"
    max_final_error_m: float | None
    final_tol_m: float | None
    lost_vehicles: tuple[int, ...]
    record_tail_missing_s: float | None  #: the largest tail of the record never read [s, mission]
    record_tail_vehicles: tuple[int, ...]  #: ... and whose it was
    report_lag_ms_p99: float | None  #: telemetry read this long after its sample [ms, wall]
    capacity_demand_cores: float | None  #: the preflight estimate of the run's CPU [cores] ...
    capacity_usable_cores: float | None  #: ... against what this machine offers
    capacity_fits: bool | None
    capacity_max_n: int | None  #: the largest fleet that fits at this speedup
    log: str | None  #: the MCAP of the run

    @property
    def status(self) -> str:
        """PASS or FAIL."""
        return "PASS" if self.ok else "FAIL"


def row_from_summary(summary: Mapping[str, Any], *, orchestrator_cpu_before_s: float = 0.0) -> LiveBenchRow:
    """The row of one run from its summary (``run_transform``'s dict, or the MCAP's
    ``summary`` metadata). ``orchestrator_cpu_before_s``: CPU the orchestrator's process had
    used before this run began [s] (its ``cpu_s.orchestrator_s`` counts from the process's start)."""
    n = int(summary["n"])
    cpu = summary.get("cpu_s") or {}
    dur = _num(summary.get("duration_wall_s"))
    # the CPU figures' window: from the orchestrator's start to the stop (older summaries: the run)
    window = _num(cpu.get("wall_s")) or dur

    def per_vehicle(cpu_s: Any) -> float | None:
        x = _num(cpu_s)
        return None if x is None or not window else 100.0 * x / n / window

    agents = per_vehicle(cpu.get("agents_s"))
    sims = per_vehicle(cpu.get("simulators_s"))
    orch_s = _num(cpu.get("orchestrator_s"))
    orch = None if orch_s is None else per_vehicle(max(orch_s - orchestrator_cpu_before_s, 0.0))
    parts = (agents, sims, orch)
    total = None if any(p is None for p in parts) else sum(parts)  # type: ignore[arg-type]
    udp = summary.get("udp") or {}

    def rate(count: Any) -> float | None:
        c = _num(count)
        return None if c is None or not dur else c / dur

    sep = summary.get("separation") or {}
    if summary.get("collision_free"):
        verdict = "collision-free"
    elif not sep.get("judged", summary.get("min_separation_m") is not None):
        verdict = "not judged"
    else:
        verdict = "too close (" + ", ".join(sep.get("failed_metrics") or ["?"]) + ")"
    tail = {int(k): float(v) for k, v in (summary.get("record_tail_missing_s") or {}).items()}
    cap = summary.get("capacity") or {}
    return LiveBenchRow(
        n=n, backend=str(summary.get("backend", "")), speedup=float(summary.get("speedup", math.nan)),
        ok=bool(summary.get("ok")), exit_code=int(summary.get("exit_code", 0 if summary.get("ok") else 1)),
        error=summary.get("error"), completed=bool(summary.get("completed")),
        duration_wall_s=dur, transform_s=_num(summary.get("transform_s")),
        arrived=summary.get("transform_s") is not None,
        agent_cpu_pct=agents, simulator_cpu_pct=sims, orchestrator_cpu_pct=orch, total_cpu_pct=total,
        datagrams_sent_per_s=rate(udp.get("datagrams_sent", udp.get("sent"))), datagrams_received_per_s=rate(udp.get("received")),
        solve_ms_p50=_num(summary.get("solve_ms_p50")), solve_ms_p99=_num(summary.get("solve_ms_p99")),
        lateness_ms_p99=_num(summary.get("lateness_ms_p99")), late_pct=_num(summary.get("late_pct")),
        min_separation_m=_num(summary.get("min_separation_m")),
        min_scaled_separation_m=_num(summary.get("min_scaled_separation_m")),
        collision_free=bool(summary.get("collision_free")), verdict=verdict,
        max_final_error_m=_num(summary.get("max_final_error_m")), final_tol_m=_num(summary.get("final_tol_m")),
        lost_vehicles=tuple(int(lv["vehicle"]) for lv in summary.get("lost_vehicles") or ()),
        record_tail_missing_s=max(tail.values()) if tail else None, record_tail_vehicles=tuple(sorted(tail)),
        report_lag_ms_p99=_num(summary.get("report_lag_ms_p99")),
        capacity_demand_cores=_num(cap.get("demand_cores")), capacity_usable_cores=_num(cap.get("usable_cores")),
        capacity_fits=cap.get("fits"), capacity_max_n=cap.get("max_n"), log=summary.get("log"),
    )


def failed_row(n: int, cfg: LiveBenchConfig, exit_code: int, error: str, capacity: Any = None,
               log: str | None = None) -> LiveBenchRow:
    """The row of a size whose run never returned a summary (refused, or interrupted before it
    began); ``capacity``: its preflight ``CapacityEstimate``, if it got that far."""
    return LiveBenchRow(
        n=n, backend=cfg.backend, speedup=cfg.speedup, ok=False, exit_code=exit_code, error=error, completed=False,
        duration_wall_s=None, transform_s=None, arrived=False, agent_cpu_pct=None, simulator_cpu_pct=None,
        orchestrator_cpu_pct=None, total_cpu_pct=None, datagrams_sent_per_s=None, datagrams_received_per_s=None,
        solve_ms_p50=None, solve_ms_p99=None, lateness_ms_p99=None, late_pct=None, min_separation_m=None,
        min_scaled_separation_m=None, collision_free=False, verdict="not flown", max_final_error_m=None,
        final_tol_m=None, lost_vehicles=(), record_tail_missing_s=None, record_tail_vehicles=(),
        report_lag_ms_p99=None,
        capacity_demand_cores=None if capacity is None else round(capacity.demand_cores, 2),
        capacity_usable_cores=None if capacity is None else round(capacity.usable_cores, 2),
        capacity_fits=None if capacity is None else capacity.fits,
        capacity_max_n=None if capacity is None else capacity.max_n, log=log,
    )


def _num(x: Any) -> float | None:
    """A finite float, or None."""
    if x is None or isinstance(x, bool):
        return None
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


# -- running ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LiveBenchProgress:
    """Where the bench is: size ``index`` of ``total`` (0-based), its phase and clocks."""

    index: int
    total: int
    n: int
    phase: str  #: "checking", "waiting for ports", then the run's phases (gcs.live.orchestrator)
    t_s: float | None  #: the run's mission clock [s]
    wall_s: float  #: since this size began [s, wall]
    alive: int = 0
    arrived: int = 0  #: vehicles inside their goal's tolerance (transform, holding)
    lost: int = 0


@dataclass(frozen=True)
class LiveBenchResult:
    """Every size's row, in the order flown, and how the bench ended."""

    config: LiveBenchConfig
    rows: tuple[LiveBenchRow, ...]
    log_dir: str
    interrupted: int | None = None  #: the signal's exit code (130, 143) when one stopped the bench

    @property
    def passed(self) -> bool:
        return self.interrupted is None and len(self.rows) == len(self.config.sizes) and all(r.ok for r in self.rows)

    @property
    def exit_code(self) -> int:
        """130/143 after a signal, 1 when a size did not pass, else 0."""
        return self.interrupted if self.interrupted is not None else (0 if self.passed else 1)


ProgressFn = Callable[[LiveBenchProgress], None]
EchoFn = Callable[[int, str], None]  #: (the size's n, the run's line)
RowFn = Callable[[LiveBenchRow], None]


def default_log_dir(directory: str | os.PathLike = "logs") -> Path:
    """``logs/bench-live-YYYYmmdd-HHMMSS`` (UTC), with ``-2``, ``-3`` ... if it exists."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    base = Path(directory) / f"bench-live-{stamp}"
    path, k = base, 2
    while path.exists():
        path, k = Path(f"{base}-{k}"), k + 1
    return path


def check(cfg: LiveBenchConfig, progress: ProgressFn | None = None) -> dict[int, Any]:
    """Preflight every size before anything starts (formations, flyability, backend, ports,
    capacity); raise our one-line error on the first that cannot be flown. Returns each size's
    ``gcs.live.orchestrator.Plan``."""
    from gcs.live.orchestrator import preflight

    plans: dict[int, Any] = {}
    t0 = time.monotonic()
    for k, n in enumerate(cfg.sizes):
        if n in plans:
            continue
        if progress:
            progress(LiveBenchProgress(k, len(cfg.sizes), n, "checking", None, time.monotonic() - t0))
        try:
            plans[n] = preflight(cfg.transform_config(n))
        except BeyondCapacityError as exc:  # a row that says so; the other sizes still fly
            plans[n] = exc
        except GcsError as exc:
            if plans:  # a later size fails on its own: say which
                exc.args = (f"{n} vehicles: {exc}",)
            raise
    return plans


def run_live_bench(cfg: LiveBenchConfig, *, progress: ProgressFn | None = None, echo: EchoFn | None = None,
                   on_row: RowFn | None = None) -> LiveBenchResult:
    """Check every size, then fly them one after another; a signal (Ctrl-C) stops the current
    run cleanly (the orchestrator lands or holds and stops every process) and the bench there.
    Raises our errors only from the check, before anything starts."""
    plans = check(cfg, progress)
    log_dir = Path(cfg.log_dir) if cfg.log_dir else default_log_dir()
    log_dir.mkdir(parents=True, exist_ok=True)
    rows: list[LiveBenchRow] = []
    interrupted: int | None = None
    for k, n in enumerate(cfg.sizes):
        row, code = _fly_size(cfg, k, n, plans[n], log_dir, progress, echo)
        rows.append(row)
        if on_row:
            on_row(row)
        if code is not None:
            interrupted = code
            break
    return LiveBenchResult(cfg, tuple(rows), str(log_dir), interrupted)


def _fly_size(cfg: LiveBenchConfig, k: int, n: int, plan: Any, log_dir: Path, progress: ProgressFn | None,
              echo: EchoFn | None) -> tuple[LiveBenchRow, int | None]:
    """Fly size ``n``; its row, and the exit code of a signal that stopped it (else None). A size
    refused as beyond what this machine can fly safely (``plan`` is that error) is not flown."""
    from gcs.live.orchestrator import run_transform

    if isinstance(plan, BeyondCapacityError):
        return failed_row(n, cfg, plan.exit_code, str(plan)), None

    t0 = time.monotonic()
    total = len(cfg.sizes)
    log_path = _unique(log_dir / f"live-n{n}.mcap")
    try:
        if progress:
            progress(LiveBenchProgress(k, total, n, "waiting for ports", None, 0.0))
        busy = wait_ports_free(plan_ports(plan, cfg.transform_config(n)), cfg.port_wait_wall_s)
        if busy and echo:
            echo(n, f"ports still in use after {cfg.port_wait_wall_s:g} s: {busy[:5]}; trying anyway")

        def on_progress(orch: Any) -> None:
            if progress:
                progress(_snapshot(orch, k, total, n, time.monotonic() - t0))

        cpu_before = own_cpu_s()
        tcfg = cfg.transform_config(n, str(log_path))
        summary = asyncio.run(run_transform(tcfg, progress=on_progress,
                                            echo=(lambda text: echo(n, text)) if echo else None))
    except (KeyboardInterrupt, asyncio.CancelledError):
        # a signal outside the run's own handlers (between sizes, during its preflight)
        return failed_row(n, cfg, 130, "interrupted before the run was under way (no summary)", plan.capacity,
                          str(log_path) if log_path.exists() else None), 130
    except GcsError as exc:  # its preflight refused it now (a port taken meanwhile, say)
        return failed_row(n, cfg, exc.exit_code, str(exc), plan.capacity), None
    row = row_from_summary(summary, orchestrator_cpu_before_s=cpu_before)
    code = row.exit_code if row.exit_code in INTERRUPT_CODES else None
    return row, code


def _snapshot(orch: Any, k: int, total: int, n: int, wall_s: float) -> LiveBenchProgress:
    """A progress snapshot of a running ``Orchestrator``."""
    import numpy as np

    alive = [v for v in orch.vehicles if not v.lost]
    arrived = 0
    if orch.phase in ("transform", "holding"):
        tol = orch.cfg.arrive_tol_m
        arrived = sum(1 for v in alive if v.pos_enu_m is not None and v.goal_enu_m is not None
                      and float(np.linalg.norm(v.pos_enu_m - v.goal_enu_m)) <= tol)
    return LiveBenchProgress(k, total, n, orch.phase, float(orch.clock()), wall_s, len(alive), arrived,
                             len(orch.vehicles) - len(alive))


def _unique(path: Path) -> Path:
    """``path``, or ``<stem>-2<suffix>``, ``-3`` ... if it exists (a size asked for twice)."""
    out, k = path, 2
    while out.exists():
        out, k = path.with_name(f"{path.stem}-{k}{path.suffix}"), k + 1
    return out


def own_cpu_s() -> float:
    """CPU this process has used [s] (user + system, its threads; as the orchestrator counts it)."""
    t = os.times()
    return t.user + t.system


def plan_ports(plan: Any, tcfg: Any) -> list[tuple[int, int]]:
    """(port, socket type) pairs a run of ``plan`` binds: its vehicles' and its agents' UDP ports."""
    ports: list[tuple[int, int]] = []
    used = getattr(plan.backend, "ports_used", None)
    if used is not None:
        for spec in plan.specs:
            ports.extend(used(spec))
    ports.extend((tcfg.udp_base + i, socket.SOCK_DGRAM) for i in range(plan.n))
    return ports


def wait_ports_free(ports: Sequence[tuple[int, int]], timeout_wall_s: float, poll_s: float = 0.25) -> list[int]:
    """Wait until none of ``ports`` is taken (a previous run's processes gone), at most
    ``timeout_wall_s`` [s]; the ports still taken then (empty: all free). TCP: no listener (a
    TIME_WAIT does not block, as for the simulators); UDP: no socket bound."""
    from sitl.backend import listening_tcp_ports, port_free

    deadline = time.monotonic() + timeout_wall_s
    while True:
        listening = listening_tcp_ports()  # once per round: it reads /proc/net/tcp
        busy = [p for p, kind in ports if (p in listening if kind == socket.SOCK_STREAM else not port_free(p, kind))]
        if not busy or time.monotonic() >= deadline:
            return busy
        time.sleep(poll_s)


# -- rendering ----------------------------------------------------------------------------------


def _f(x: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def cpu_cell(r: LiveBenchRow) -> str:
    """``agents+simulators+orchestrator=total`` [% of a core per vehicle]."""
    if r.total_cpu_pct is None:
        return "-"
    return (f"{r.agent_cpu_pct:.1f}+{r.simulator_cpu_pct:.1f}+{r.orchestrator_cpu_pct:.1f}"
            f"={r.total_cpu_pct:.1f}")


def capacity_cell(r: LiveBenchRow) -> str:
    """The preflight estimate: demand / usable cores, and whether it fits."""
    if r.capacity_demand_cores is None:
        return "-"
    fits = "fits" if r.capacity_fits else f"over (fits {r.capacity_max_n})"
    return f"{r.capacity_demand_cores:.1f}/{r.capacity_usable_cores:.1f} {fits}"


#: The table's columns; the legend (:func:`notes`) spells them out.
COLUMNS = ("n", "result", "CPU %/veh\na+s+o=tot", "pred/s\ntx/rx", "step ms\np50/p99", "lateness\nms p99",
           "late\n%", "min sep m\neucl/ell", "separ-\nation", "final\nerr m", "arri-\nved", "lost",
           "record\ntail s", "report lag\nms p99", "capacity\ncores", "wall\ns")
LEGEND = ("CPU: per vehicle, % of one core: agents + simulators + orchestrator = total; pred/s: prediction "
          "datagrams of the fleet sent/received per second of the run (wall); step: DMPC build+solve; "
          "min sep: Euclidean / the planner's ellipsoid metric; record tail: the longest end of a vehicle's "
          "record never read (a run with one is not a PASS); capacity: the preflight estimate, cores needed / "
          "usable here (over: flown anyway; it fits that many)")
_SHORT_VERDICT = {"collision-free": "ok", "not judged": "not judged", "not flown": "-"}


def table_cells(r: LiveBenchRow) -> tuple[str, ...]:
    """One row's cells, in :data:`COLUMNS`' order (plain text)."""
    result = "PASS" if r.ok else f"FAIL (exit {r.exit_code})"
    pred = "-" if r.datagrams_sent_per_s is None else f"{r.datagrams_sent_per_s:.0f}/{r.datagrams_received_per_s:.0f}"
    step = "-" if r.solve_ms_p50 is None else f"{r.solve_ms_p50:.2f}/{r.solve_ms_p99:.2f}"
    sep = ("-" if r.min_separation_m is None else
           f"{r.min_separation_m:.2f}/{_f(r.min_scaled_separation_m)}")
    tail = "-" if r.record_tail_missing_s is None else f"{r.record_tail_missing_s:.1f} ({len(r.record_tail_vehicles)} veh)"
    verdict = _SHORT_VERDICT.get(r.verdict, "TOO CLOSE")
    return (str(r.n), result, cpu_cell(r), pred, step, _f(r.lateness_ms_p99, "{:.1f}"), _f(r.late_pct),
            sep, verdict, _f(r.max_final_error_m), "yes" if r.arrived else "no",
            str(len(r.lost_vehicles)) if r.duration_wall_s is not None else "-", tail,
            _f(r.report_lag_ms_p99, "{:.0f}"), capacity_cell(r), _f(r.duration_wall_s, "{:.0f}"))


def render_table(result: LiveBenchResult):
    """The rows as a rich Table (one row per size; errors, legend and logs go below it: :func:`notes`)."""
    from rich import box
    from rich.table import Table

    c = result.config
    table = Table(title=f"bench live: {c.start} → {c.goal}, backend {c.backend}, speedup {c.speedup:g}",
                  title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    for col in COLUMNS:
        table.add_column(col, justify="left" if col.split("\n")[0] in ("result", "separ-", "capacity") else "right",
                         overflow="fold")  # a narrow terminal folds a figure, never cuts it
    for r in result.rows:
        cells = list(table_cells(r))
        cells[1] = f"[green]{cells[1]}[/]" if r.ok else f"[red]{cells[1]}[/]"
        if cells[8] == "TOO CLOSE":
            cells[8] = "[red]TOO CLOSE[/]"
        table.add_row(*cells)
    return table


def notes(result: LiveBenchResult) -> list[str]:
    """Plain lines to print under the table: each failure's error, and where the logs are."""
    out = []
    for r in result.rows:
        why = []
        if r.error:
            why.append(r.error)
        if r.lost_vehicles:
            why.append("lost vehicles " + ", ".join(map(str, r.lost_vehicles)))
        if r.record_tail_vehicles:
            why.append(f"record incomplete for vehicles {', '.join(map(str, r.record_tail_vehicles))} "
                       "(not judged, so not a PASS)")
        if not r.ok and not why and r.completed:
            if not r.collision_free:
                why.append(f"separation: {r.verdict}")
            if r.max_final_error_m is None or (r.final_tol_m is not None and r.max_final_error_m > r.final_tol_m):
                why.append(f"final error {_f(r.max_final_error_m)} m > {_f(r.final_tol_m)} m")
        if why:
            out.append(f"n={r.n}: exit {r.exit_code}: " + "; ".join(why))
    if result.interrupted is not None:
        flown = len(result.rows)
        out.append(f"interrupted: {flown} of {len(result.config.sizes)} sizes begun; the rest not flown")
    out.append(LEGEND)
    c = result.config
    out.append(f"planner: autopilot model {c.autopilot_model or NO_AUTOPILOT_MODEL}, {c.collision_rows} rows")
    out.append(f"logs: {result.log_dir}")
    return out

"""``gcs bench dmpc``: per-vehicle QP speed and multi-vehicle scale (library half).

* :func:`bench_speed` — build + solve time of one vehicle's step (Python overhead included), over
  every vehicle step of the given scenarios, for each PIQP backend × QP mode (dense/sparse ×
  update/rebuild). Target: p50 ≤ 1 ms, p99 ≤ 5 ms at K = 15.
* :func:`bench_scale` — random transitions (Luis & Schoellig, RA-L 2019 style) of 13, 25, 50, 100
  vehicles at constant density, fixed seeds: success rate (collision-free in the scaled metric and
  all arrived within the time limit), mean transition time, computation time of the whole
  transition (all vehicles' steps run one after another in one thread: CPU time of the process,
  plus wall time). Targets: 100 % at 13 and 25, ≥ 95 % at 100, 100 vehicles < 7.7 s.
  ``jobs`` > 1 flies that many trials at once, one process each (both cores): the same
  transitions to the bit, so a row's results equal the single-core row's; what changes is the
  wall time of the size's whole batch (``batch_wall_s``). A transition's own compute is still
  one core's (``mean_cpu_s``).
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from core.dmpc import DmpcConfig
from core.offline import OfflineConfig, simulate
from core.scenarios import cube_side_m, get_scenario, random_transition
from gcs.catalog import library

#: Progress callback: (what is running, done, total).
BenchProgress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class SpeedRow:
    """Step timing of one solver variant [ms]."""

    solver: str
    qp_mode: str
    vehicle_steps: int
    total_ms_p50: float
    total_ms_p99: float
    total_ms_max: float
    solve_ms_p50: float
    build_ms_p50: float
    iterations_p50: float
    fallbacks: int
    hot_start: bool = True  #: the last step's active set tried first (core.active_set)
    hot_share: float = 0.0  #: share of the steps solved that way, without PIQP


@dataclass(frozen=True)
class ScaleRow:
    """Scale result for one vehicle count."""

    n: int
    trials: int
    cube_side_m: float
    success: int
    success_rate: float
    collision_free: int
    arrived: int
    mean_transition_s: float | None
    mean_cpu_s: float
    max_cpu_s: float
    mean_wall_s: float
    min_scaled_separation_m: float
    fallback_steps: int
    solve_ms_p50: float
    solve_ms_p99: float
    jobs: int = 1  #: trials flown at once, one process each
    batch_wall_s: float = 0.0  #: wall time of all ``trials`` of this size [s]


def bench_speed(
    config: DmpcConfig | None = None,
    scenarios: Sequence[str] = ("swap4", "m-to-a", "n-to-a@2"),
    variants: Sequence[tuple[str, str] | tuple[str, str, bool]] = (
        ("dense", "update", True), ("dense", "update", False), ("dense", "rebuild"), ("sparse", "update", True),
        ("sparse", "update", False), ("sparse", "rebuild")),
    progress: BenchProgress | None = None,
) -> list[SpeedRow]:
    """Time every vehicle step of ``scenarios`` ("name" or "name@k_tight") per variant:
    (solver, qp_mode[, hot_start]); hot_start (update mode only) defaults to the config's."""
    base = config or DmpcConfig()
    rows = []
    total = len(variants) * len(scenarios)
    done = 0
    for var in variants:
        solver, mode = var[0], var[1]
        hot = bool(var[2]) if len(var) > 2 else base.hot_start  # type: ignore[misc]
        cfg = dataclasses.replace(base, solver=solver, qp_mode=mode, hot_start=hot and mode == "update")
        tot: list[np.ndarray] = []
        sol: list[float] = []
        bld: list[float] = []
        its: list[np.ndarray] = []
        fb = 0

        for spec in scenarios:
            name, _, kt = spec.partition("@")
            sc = get_scenario(name, library=library(), k_tight=float(kt) if kt else 10.0)
            solve_acc: list[float] = []
            build_acc: list[float] = []

            def on_step(t, pos, vel, results, solve_acc=solve_acc, build_acc=build_acc):  # noqa: ANN001
                for r in results:
                    solve_acc.append(r.solve_ms)
                    build_acc.append(r.build_ms)

            res = simulate(sc, cfg, on_step=on_step)
            tot.append(res.solve_ms)
            its.append(res.iterations)
            sol.extend(solve_acc)
            bld.extend(build_acc)
            fb += res.infeasible_steps
            done += 1
            if progress:
                progress(f"speed {solver}/{mode} {spec}", done, total)
        t_all = np.concatenate(tot)
        rows.append(
            SpeedRow(
                solver, mode, int(t_all.size), float(np.percentile(t_all, 50)), float(np.percentile(t_all, 99)),
                float(t_all.max()), float(np.percentile(sol, 50)), float(np.percentile(bld, 50)),
                float(np.percentile(np.concatenate(its), 50)), fb, cfg.hot_start,
                float(np.mean(np.concatenate(its) == 0)) if cfg.hot_start else 0.0,
            )
        )
    return rows


def _scale_trial(args: tuple[int, int, DmpcConfig, float]) -> dict:
    """One random transition (n, seed) of :func:`bench_scale`; a plain dict (crosses processes)."""
    n, seed, cfg, time_limit_s = args
    sc = random_transition(n, seed, r_min_m=cfg.r_min_m, scale_z_c=cfg.scale_z_c)
    res = simulate(sc, cfg, OfflineConfig(max_time_s=time_limit_s))
    arrived = bool(res.all_arrived and res.arrival_time_s is not None)
    return {"collision_free": bool(res.collision_free), "arrived": arrived,
            "arrival_time_s": res.arrival_time_s, "cpu_s": res.cpu_s, "wall_s": res.wall_s,
            "min_scaled_separation_m": res.min_scaled_separation_m, "infeasible_steps": res.infeasible_steps,
            "solve_ms": res.solve_ms}


def bench_scale(
    sizes: Sequence[int] = (13, 25, 50, 100),
    trials: int = 20,
    config: DmpcConfig | None = None,
    *,
    seed0: int = 0,
    time_limit_s: float = 60.0,
    progress: BenchProgress | None = None,
    jobs: Sequence[int] = (1,),
) -> list[ScaleRow]:
    """Random transitions: ``trials`` seeds (``seed0 + t``) per size, flown with each of ``jobs``
    (trials at once; a row per size and jobs value, in that order); see the module docstring."""
    cfg = config or DmpcConfig()
    rows = []
    total = len(sizes) * trials * len(jobs)
    done = 0
    pools: dict[int, ProcessPoolExecutor] = {}
    try:
        for n in sizes:
            for n_jobs in jobs:
                args = [(n, seed0 + t, cfg, time_limit_s) for t in range(trials)]
                results: list[dict] = []
                t0 = time.perf_counter()
                if n_jobs <= 1:
                    it = map(_scale_trial, args)
                else:
                    if n_jobs not in pools:
                        import multiprocessing

                        # spawn, not fork: a progress display's thread may hold a lock
                        pools[n_jobs] = ProcessPoolExecutor(n_jobs, mp_context=multiprocessing.get_context("spawn"))
                    it = pools[n_jobs].map(_scale_trial, args)
                for t, r in enumerate(it):
                    results.append(r)
                    done += 1
                    if progress:
                        progress(f"scale n={n} jobs={n_jobs} trial {t + 1}/{trials}", done, total)
                batch_wall = time.perf_counter() - t0
                rows.append(_scale_row(n, trials, cfg, results, max(1, n_jobs), batch_wall))
    finally:
        for pool in pools.values():
            pool.shutdown(cancel_futures=True)
    return rows


def _scale_row(n: int, trials: int, cfg: DmpcConfig, results: list[dict], jobs: int, batch_wall_s: float) -> ScaleRow:
    cf = sum(r["collision_free"] for r in results)
    arr = sum(r["arrived"] for r in results)
    won = [r for r in results if r["collision_free"] and r["arrived"]]
    cpu = [r["cpu_s"] for r in results]
    all_ms = np.concatenate([r["solve_ms"] for r in results])
    return ScaleRow(
        n, trials, cube_side_m(n, cfg.r_min_m), len(won), len(won) / trials, cf, arr,
        float(np.mean([r["arrival_time_s"] for r in won])) if won else None, float(np.mean(cpu)), float(np.max(cpu)),
        float(np.mean([r["wall_s"] for r in results])), min(r["min_scaled_separation_m"] for r in results),
        sum(r["infeasible_steps"] for r in results), float(np.percentile(all_ms, 50)), float(np.percentile(all_ms, 99)),
        jobs, batch_wall_s,
    )

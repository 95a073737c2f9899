"""``gcs mission run FILE.toml``: fly a sequence of formations (legs) in one live run."""

from __future__ import annotations

from typing import Optional

import typer

from core.config import LIVE
from gcs.cli.common import handle_errors
from gcs.cli.options import autopilot_model_option, live_option, live_port, live_port_option, rows_option

mission_app = typer.Typer(help="Missions: several formations flown one after another.", no_args_is_help=True)


def run_cmd(
    file: str = typer.Argument(..., help="mission file (TOML: [[leg]] formation, hold_s, speed_mps, assign)"),
    n: Optional[int] = typer.Option(None, "-n", "--count", help="vehicle count (default: the mission's)"),
    fleet: Optional[str] = typer.Option(None, "--fleet", help="fly the vehicles of this fleet file instead of "
                                        "starting any (they are left running)"),
    backend: str = typer.Option("auto", "--backend", help="auto | builtin | ardupilot"),
    ardupilot: Optional[str] = typer.Option(None, "--ardupilot", help="path of the arducopter SITL binary"),
    speedup: float = typer.Option(1.0, "--speedup", help="simulation speed-up (SITL --speedup)"),
    log: Optional[str] = typer.Option(None, "--log", help="MCAP log file (default logs/mission-<time>.mcap)"),
    land: bool = typer.Option(True, "--land/--no-land", help="end as the mission says, or hold position"),
    end: Optional[str] = typer.Option(None, "--end", help="override the mission's end: land, rtl or hold"),
    takeoff_alt: Optional[float] = typer.Option(None, "--takeoff-alt", help="climb altitude of vehicles that "
                                                "climb before the first formation (m)"),
    altitude: Optional[float] = typer.Option(None, "--altitude", help="altitude of the mission's generated "
                                             "formations, letters and shapes (m above the fleet origin; default "
                                             "10; 2 to 500)"),
    agents_per_process: Optional[int] = typer.Option(None, "--agents-per-process", help="logical DMPC agents per OS process "
                                           "on this machine (1: each its own process, as on companion computers; "
                                           "default: 1 up to 16 vehicles, else one process per core)"),
    seed: int = typer.Option(0, "--seed", help="seed of the GA"),
    first_instance: int = typer.Option(0, "--instance", help="SITL instance of vehicle 0 (ports 5760+10·i)"),
    lost_after: float = typer.Option(LIVE.link_lost_wall_s, "--lost-after", help="a vehicle silent this long "
                                     "(s, wall) is lost"),
    force: bool = typer.Option(False, "--force", help="fly a fleet the capacity estimate says does not fit"),
    cores: Optional[float] = typer.Option(None, "--cores", help="cores to plan the capacity for"),
    autopilot_model: Optional[str] = autopilot_model_option(),
    rows: str = rows_option(),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON on stdout"),
    quiet: bool = typer.Option(False, "--quiet", help="no live table"),
    live: bool = live_option(),
    live_port_: Optional[int] = live_port_option(),
) -> None:
    """Take off, fly every leg of FILE (each leg's assignment on the live positions at the end of
    the previous one), then land or return to launch; one MCAP with every leg marked."""
    from gcs.cli.transform import run_live
    from gcs.live.orchestrator import TransformConfig
    from gcs.runlog.writer import default_log_path

    cfg = TransformConfig(mission_file=file, n=n, fleet_file=fleet, backend=backend, ardupilot_path=ardupilot,
                          speedup=speedup, log_path=log or str(default_log_path("mission")), land=land,
                          end=end if land else "hold", takeoff_alt_m=takeoff_alt, altitude_m=altitude, seed=seed,
                          first_instance=first_instance, lost_after_wall_s=lost_after, force=force, cores=cores,
                          live_port=live_port(live, live_port_), agents_per_process=agents_per_process,
                          autopilot_model=autopilot_model, collision_rows=rows)
    run_live(cfg, quiet=quiet, as_json=as_json)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    mission_app.command("run")(handle_errors(run_cmd))
    app.add_typer(mission_app, name="mission")

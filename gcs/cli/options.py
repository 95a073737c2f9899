"""Option parsers and options shared by several commands."""

from __future__ import annotations

from typing import Any, Optional

import typer

from core.errors import InputError
from gcs.runlog.live import DEFAULT_PORT as LIVE_DEFAULT_PORT  # imports no foxglove until a run is served


def parse_triple(text: str, what: str) -> tuple[float, float, float]:
    """Parse ``"X,Y,Z"`` into three floats, or raise InputError naming ``what``."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError(f"{what} must be three numbers separated by commas, got {text!r}") from None
    if len(values) != 3:
        raise InputError(f"{what} must be three numbers separated by commas, got {text!r}")
    return values  # type: ignore[return-value]


def live_option() -> Any:
    """``--live``: serve the run to Foxglove while it flies (a command's parameter default)."""
    return typer.Option(False, "--live", help=f"serve the run live to Foxglove over WebSocket on "
                        f"ws://127.0.0.1:{LIVE_DEFAULT_PORT} (same topics as the log; panels: "
                        "`gcs live layout`)")


def live_port_option() -> Any:
    """``--live-port N``: the live view's port (a command's parameter default)."""
    return typer.Option(None, "--live-port", help=f"port of the live view (default {LIVE_DEFAULT_PORT}; "
                        "implies --live; 0: any free port)")


def live_port(live: bool, port: Optional[int]) -> Optional[int]:
    """The live view's port from ``--live`` / ``--live-port``; None when the run is not served."""
    if port is not None:
        return port
    return LIVE_DEFAULT_PORT if live else None


def autopilot_model_option() -> Any:
    """``--autopilot-model M``: plan with a model of the autopilot's closed loop (live runs)."""
    return typer.Option(None, "--autopilot-model", help="plan with this model of the autopilot's closed loop: a "
                        "`gcs sitl identify` autopilot-model.json, or 'prior' (ArduCopter's default parameters); "
                        "neighbours then avoid where each vehicle will fly, not its setpoints. Experimental: not "
                        "yet safe when agents stall (docs/architecture.md)")


def rows_option() -> Any:
    """``--rows paper|planes``: the planner's collision rows (live runs)."""
    return typer.Option("paper", "--rows", help="collision rows: paper (default) or planes (each vehicle keeps "
                        "half the gap from the plane between its and a neighbour's last plans, at every "
                        "conflicting step; experimental: docs/architecture.md)")


def warn_experimental_planner(autopilot_model: Optional[str], rows: str) -> None:
    """The warnings a live run with ``--autopilot-model`` or ``--rows planes`` prints first."""
    from gcs.cli.common import err_console

    if autopilot_model is not None:
        err_console.print("[yellow]warning:[/] --autopilot-model is experimental: its setpoints lead the vehicles, "
                          "and it is not safe when agents stall (offline, 90 stalls of 40 vehicles: 14 inside r_min, "
                          "worst 0.34 m, the default 18, 0.58 m; with --rows planes 8, 0.79 m); not for real vehicles",
                          highlight=False)
    if rows == "planes" and autopilot_model is None:
        err_console.print("[yellow]warning:[/] --rows planes without --autopilot-model plans rows the copters do not "
                          "fly, and leans on their slack (offline circle -> grid, 40 vehicles, no stall: 0.61 m); "
                          "use both", highlight=False)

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
    """``--autopilot-model M``: the planner's model of the autopilot's closed loop (live runs)."""
    return typer.Option(None, "--autopilot-model", show_default=False, help="plan with this model of the "
                        "autopilot's closed loop: 'prior' (ArduCopter's default parameters) or a `gcs sitl identify` "
                        "autopilot-model.json; 'none' (default): the paper's planner, the plans flown exactly. "
                        "Experimental: safer than the default at scale without a fault, less safe after stalls and "
                        "under overload (docs/architecture.md, 'The live default')")


def rows_option() -> Any:
    """``--rows paper|planes``: the planner's collision rows (live runs)."""
    return typer.Option("paper", "--rows", help="collision rows: paper (default: one or two rows per neighbour, "
                        "keeping r_plan from its last plan) or planes (each vehicle keeps half the gap from the plane "
                        "between its and a neighbour's last plans, at every conflicting step; experimental: "
                        "docs/architecture.md, 'The live default')")

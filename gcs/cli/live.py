"""``gcs live layout``: the Foxglove layout for watching a run (``gcs transform --live``) or its log."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from gcs.cli.common import console, handle_errors

live_app = typer.Typer(help="Watch runs live in Foxglove (`gcs transform --live`).", no_args_is_help=True)


def layout_cmd(
    n: Optional[int] = typer.Option(None, "-n", "--count", help="write a layout for this many vehicles "
                                    "(default: print the shipped one's path, 13 vehicles)"),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="write the layout here (with -n; default stdout)"),
) -> None:
    """Print the path of the shipped Foxglove layout (3D, Map, Plots, Log), or write one for N
    vehicles. In Foxglove: Layouts → Import from file; then Open connection → Foxglove WebSocket
    → ws://127.0.0.1:8765 while `gcs transform --live` runs (or open the run's MCAP)."""
    from core.errors import InputError
    from gcs.runlog.layout import layout_json, layout_path

    if n is None and out is None:
        console.print(str(layout_path()), markup=False, highlight=False, soft_wrap=True)
        return
    if n is not None and n < 1:
        raise InputError(f"-n must be >= 1, got {n}")
    text = layout_json(n) if n is not None else layout_path().read_text()
    if out is None:
        typer.echo(text, nl=False)
        return
    try:
        out.write_text(text)
    except OSError as exc:
        raise InputError(f"cannot write {out}: {exc.strerror or exc}") from None
    console.print(str(out), markup=False, highlight=False, soft_wrap=True)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    live_app.command("layout")(handle_errors(layout_cmd))
    app.add_typer(live_app, name="live")

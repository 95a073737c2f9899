"""``gcs formations``: list formations, print or plot one."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape
from rich.table import Table

from core.formation import DEFAULT_MIN_SPACING_M
from gcs.catalog import list_formations, resolve_formation
from gcs.cli.common import console, handle_errors, print_json
from gcs.cli.options import parse_triple

formations_app = typer.Typer(help="Formations: the paper's sets, letters, digits, shapes, files.")


@formations_app.callback(invoke_without_command=True)
@handle_errors
def formations_list(ctx: typer.Context) -> None:
    """List the formations a --from/--to/show can name."""
    if ctx.invoked_subcommand is not None:
        return
    table = Table(title="Formations (ENU metres in the fleet frame)")
    for col in ("name", "kind", "vehicles", "description"):
        table.add_column(col)
    for row in list_formations():
        table.add_row(escape(row.name), row.kind, row.count, escape(row.description))
    console.print(table)


@formations_app.command("show")
@handle_errors
def formations_show(
    name: str = typer.Argument(..., help="Formation name or path to a JSON/TOML formation file."),
    n: Optional[int] = typer.Option(None, "-n", "--count", help="Vehicle count (default: the set's own, 13 for generated)."),
    json_out: bool = typer.Option(False, "--json", help='Print {"name", "points_enu_m"} as JSON.'),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw the formation to this PNG file."),
    k_tight: float = typer.Option(10.0, "--k-tight", help="Compactness factor of paper-N / paper-A (Table 1)."),
    spacing_m: Optional[float] = typer.Option(None, "--spacing", help="Neighbour spacing of generated formations (m)."),
    altitude_m: Optional[float] = typer.Option(None, "--altitude", help="Altitude of generated formations (m)."),
    plane: str = typer.Option("horizontal", "--plane", help="Plane of generated letters: horizontal or vertical."),
    origin: str = typer.Option("0,0,0", "--origin", help="Offset of generated formations, X,Y,Z (m, ENU)."),
    min_spacing_m: float = typer.Option(DEFAULT_MIN_SPACING_M, "--min-spacing", help="Reject slots closer than this (m)."),
) -> None:
    """Print a formation's coordinates (ENU metres), or plot it."""
    formation = resolve_formation(
        name,
        n,
        k_tight=k_tight,
        spacing_m=spacing_m,
        altitude_m=altitude_m,
        plane=plane,
        origin_enu_m=parse_triple(origin, "--origin"),
        min_spacing_m=min_spacing_m,
    )
    if plot is not None:
        _plot(formation, plot)
    if json_out:
        print_json(formation.to_dict())
        return
    table = Table(title=f"{formation.name}: {formation.n} slots (ENU m)")
    for col in ("slot", "x_east_m", "y_north_m", "z_up_m"):
        table.add_column(col, justify="right")
    for i, (x, y, z) in enumerate(formation.points_enu_m):
        table.add_row(str(i), f"{x:.2f}", f"{y:.2f}", f"{z:.2f}")
    console.print(table)
    if plot is not None:
        console.print(f"plot written to {plot}")


def _plot(formation, path: Path) -> None:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from core.errors import InputError

    p = formation.points_enu_m
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=40)
    for i, (x, y, z) in enumerate(p):
        ax.text(x, y, z, str(i), fontsize=8)
    span = np.maximum(np.ptp(p, axis=0), 1.0)
    ax.set_box_aspect(tuple(span / span.max()))
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.set_title(f"{formation.name} ({formation.n} slots)")
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise InputError(f"cannot write plot {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.add_typer(formations_app, name="formations")

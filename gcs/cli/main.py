"""Entry point of the ``gcs`` command.

Each command group lives in its own module under ``gcs/cli/`` and exposes
``register(app, bench_app)``, which adds its commands to the root app and its benchmark (if any)
to ``gcs bench``.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="gcs",
    help="Fly a fleet of ArduPilot multicopters from one formation to another "
    "(GA target assignment + distributed MPC).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench_app = typer.Typer(help="Benchmarks that print figures (speed, quality, scale).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")

#: Command-group modules, registered in this order (help lists them so).
_GROUPS = ("formations", "assign", "plan", "sitl", "transform", "mission", "live", "analyze", "logcmd", "bench_live")

for _name in _GROUPS:
    try:
        _mod = importlib.import_module(f"gcs.cli.{_name}")
    except ModuleNotFoundError as _exc:  # a group not written yet
        if _exc.name != f"gcs.cli.{_name}":
            raise
        continue
    _mod.register(app, bench_app)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()

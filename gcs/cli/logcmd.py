"""``gcs log info FILE`` and ``gcs log recover IN OUT``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from core.errors import InputError
from gcs.cli.common import console, err_console, handle_errors, print_json
from gcs.runlog.reader import read_log, recover

log_app = typer.Typer(help="Run logs (MCAP): inspect, recover a truncated file.",
                      no_args_is_help=True)


@log_app.command("info")
@handle_errors
def log_info(
    file: Path = typer.Argument(..., help="MCAP log."),
    json_out: bool = typer.Option(False, "--json", help="Print as JSON."),
) -> None:
    """Channels, message counts, time span, metadata and completeness of a log."""
    log = read_log(file, topics=())
    info = {
        "path": str(log.path), "complete": log.complete, "library": log.header_library,
        "messages": log.message_count, "chunks": log.chunks, "duration_s": round(log.duration_s, 3),
        "bytes": log.bytes_total, "vehicle_ids": log.vehicle_ids,
        "recovery_note": log.recovery_note() or None,
        "metadata": {k: log.meta(k) for k in log.metadata},
        "channels": {c.topic: {"schema": c.schema_name, "encoding": c.message_encoding,
                               "messages": log.counts.get(c.topic, 0)}
                     for c in sorted(log.channels.values(), key=lambda c: c.topic)},
    }
    if json_out:
        print_json(info)
        return
    status = "complete" if log.complete else f"[yellow]{escape(log.recovery_note())}[/]"
    console.print(f"{escape(str(log.path))}: {log.message_count} messages, "
                  f"{log.duration_s:.1f} s, {len(log.vehicle_ids)} vehicles, {status}",
                  highlight=False)
    t = Table()
    for col in ("topic", "schema", "messages"):
        t.add_column(col)
    for topic, c in info["channels"].items():
        t.add_row(escape(topic), escape(c["schema"]), str(c["messages"]))
    console.print(t)
    for k in log.metadata:
        console.print(f"metadata [bold]{escape(k)}[/]: {escape(str(log.meta(k)))[:300]}",
                      highlight=False)


@log_app.command("recover")
@handle_errors
def log_recover(
    src: Path = typer.Argument(..., metavar="IN", help="MCAP log, possibly truncated."),
    dst: Path = typer.Argument(..., metavar="OUT", help="Clean copy to write."),
    force: bool = typer.Option(False, "--force", help="Overwrite OUT if it exists."),
) -> None:
    """Write a clean, complete copy of a (truncated) log: everything that could be read."""
    if dst.exists() and not force:
        raise InputError(f"{dst} exists (use --force to overwrite)")
    rep = recover(src, dst)
    if rep.was_complete:
        err_console.print(f"{escape(str(src))} was complete; copied", highlight=False)
    else:
        err_console.print(f"[yellow]{escape(rep.note)}[/]", highlight=False)
    console.print(f"wrote {escape(str(dst))}: {rep.messages} messages, {rep.duration_s:.1f} s",
                  highlight=False)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.add_typer(log_app, name="log")

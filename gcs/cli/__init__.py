"""Typer CLI: one module per command group, each thin over a library function."""

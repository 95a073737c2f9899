"""Option parsers shared by several commands."""

from __future__ import annotations

from core.errors import InputError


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

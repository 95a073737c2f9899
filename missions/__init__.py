"""Shipped mission data: formation sets (``formations/*.toml``), glyph strokes (``strokes.toml``)
and example missions. Data only; found with :mod:`importlib.resources` so that it is read the
same way from a checkout and from an installed wheel."""

"""Formation data on disk: the shipped library and user formation files.

The I/O half of :mod:`core.formation`: :func:`library` reads the shipped paper sets and glyph
strokes once; :func:`resolve_formation`, :func:`list_formations` and :func:`known_names` have the
signatures of the old core functions and read a user's JSON/TOML file when the spec names one.

Which specs are files: one ending in .json/.toml or holding a path separator always is; otherwise
a known name wins, and only an unknown bare name that is an existing file is read as a file
(so a file called ``M`` in the working directory does not replace the formation M; use ``./M``).
"""

from __future__ import annotations

import json
import tomllib
from functools import lru_cache
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import numpy as np

from core import formation as _core
from core.errors import FormationError, InputError
from core.formation import (
    Formation,
    FormationInfo,
    FormationLibrary,
)


def missions_dir() -> Traversable:
    """The shipped formation and stroke data: the ``missions`` package's files, from a checkout
    or an installed wheel alike."""
    return resources.files("missions")


def _read_data(path: str | Path | Traversable, what: str) -> dict[str, Any]:
    """Parsed content of a JSON or TOML file (TOML if it ends in .toml); one-line FormationError
    naming the file as given and ``what`` it is when it cannot be read or parsed."""
    is_toml = str(path).endswith(".toml")
    try:
        raw = (Path(path) if isinstance(path, str) else path).read_bytes()
    except OSError as exc:
        raise FormationError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    try:
        return tomllib.loads(raw.decode("utf-8")) if is_toml else json.loads(raw.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise FormationError(f"{path}: not valid {'TOML' if is_toml else 'JSON'} ({exc})") from None


@lru_cache(maxsize=1)
def library() -> FormationLibrary:
    """The shipped paper sets and glyph strokes, read once. FormationError (one line) if missing."""
    paper_path = missions_dir() / "formations" / "paper.toml"
    strokes_path = missions_dir() / "strokes.toml"
    return FormationLibrary.from_data(
        _read_data(paper_path, "shipped formation data"), _read_data(strokes_path, "shipped formation data"),
        paper_where=str(paper_path), strokes_where=str(strokes_path)
    )


def read_formation_file(spec: str) -> dict[str, Any]:
    """Parsed content of the JSON or TOML formation file ``spec`` (TOML if it ends in .toml)."""
    return _read_data(spec, "formation file")


def _is_file_spec(spec: str, lib: FormationLibrary) -> bool:
    kind = _core.spec_kind(spec, lib)
    return kind == "file" or (kind == "unknown" and Path(spec).is_file())


def resolve_formation(spec: str, n: int | None = None, **options: Any) -> Formation:
    """``core.formation.resolve_formation`` with the shipped library, reading ``spec`` if it is a
    file; ``options`` are that function's keywords (k_tight, spacing_m, altitude_m, ...)."""
    lib = library()
    return _core.resolve_formation(spec, n, library=lib,
                                   file_data=read_formation_file(spec) if _is_file_spec(spec, lib) else None,
                                   **options)


def check_altitude_applies(specs: list[str], n: int, altitude_m: float | None, where: str, **options: Any) -> None:
    """Refuse (InputError) an ``altitude_m`` [m] that moves none of the formations ``specs`` of
    ``n`` slots: the paper's sets and files keep their heights, so it would be ignored. None:
    nothing asked, nothing to check; ``options`` as :func:`resolve_formation`'s."""
    if altitude_m is None:
        return
    lib = library()
    for spec in specs:
        if not _is_file_spec(spec, lib) and not np.array_equal(
                resolve_formation(spec, n, altitude_m=altitude_m, **options).points_enu_m,
                resolve_formation(spec, n, altitude_m=altitude_m + 1.0, **options).points_enu_m):
            return
    raise InputError(f"--altitude applies to generated letters and shapes; {where} keep their own heights "
                     "(the paper's sets, files)")


def list_formations() -> list[FormationInfo]:
    """Every formation name a user can ask for."""
    return _core.list_formations(library())


def known_names() -> list[str]:
    """Names for error messages."""
    return _core.known_names(library())


#: ``--autopilot-model none``: plan as if the vehicles flew their plans exactly (the paper's planner)
NO_AUTOPILOT_MODEL = "none"


def load_autopilot_model(spec: str | Path):  # noqa: ANN201
    """An autopilot model (``core.autopilot.AutopilotModel``) for the planner: ``"prior"`` (the
    one ArduCopter's default parameters imply), or a JSON file: ``gcs sitl identify``'s
    ``autopilot-model.json`` (its ``model``) or a bare model; None for ``"none"``
    (:data:`NO_AUTOPILOT_MODEL`). Raises InputError in one line."""
    from core.autopilot import AutopilotModel, prior_model
    from core.errors import InputError

    if str(spec) == NO_AUTOPILOT_MODEL:
        return None
    if str(spec) == "prior":
        return prior_model()
    path = Path(spec)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"autopilot model file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"autopilot model file {path} is not readable JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise InputError(f"autopilot model file {path}: expected a JSON object")
    try:
        return AutopilotModel.from_dict(doc.get("model", doc))
    except InputError as exc:
        raise InputError(f"autopilot model file {path}: {exc}") from None

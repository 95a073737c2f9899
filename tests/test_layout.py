"""The layout of docs/architecture.md holds: imports only point down, core/ does no I/O, sitl/
does not import gcs, and no module imports itself back through others."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: Top to bottom; a layer may import only layers after it (docs/architecture.md).
LAYERS = ["gcs.cli", "gcs.bench", "gcs.live", "gcs.sitlctl", "gcs.plan", "gcs.analysis", "gcs.runlog",
          "gcs.link", "gcs.catalog", "sitl", "core"]
#: Modules core/ must not import: I/O, concurrency, MAVLink, the network.
CORE_FORBIDDEN = {"asyncio", "socket", "subprocess", "threading", "mavsdk", "pymavlink", "mcap", "selectors",
                  "importlib.resources", "tomllib", "json"}


def _modules() -> dict[str, Path]:
    out = {}
    for top in ("gcs", "core", "sitl"):
        for p in (ROOT / top).rglob("*.py"):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
            names += [f"{node.module}.{a.name}" for a in node.names]
    return names


def _layer(mod: str) -> str | None:
    if mod in ("gcs", "gcs.__main__"):  # the package's face and `python -m gcs`: the CLI's entry
        return "gcs.cli"
    for layer in LAYERS:
        if mod == layer or mod.startswith(layer + "."):
            return layer
    return None


MODULES = _modules()


def test_the_layout_has_the_documented_folders():
    for layer in LAYERS:
        assert any(_layer(m) == layer for m in MODULES), f"no module in {layer}"
    assert "docs/architecture.md" in (ROOT / "README.md").read_text()


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_imports_only_point_down(mod):
    me = _layer(mod)
    assert me is not None, f"{mod} is in no layer of docs/architecture.md"
    for name in _imports(MODULES[mod]):
        if name in ("gcs", "gcs.__version__"):
            continue  # the package's face: only its version, it imports nothing
        target = _layer(name)
        if target is None or target == me:
            continue
        assert LAYERS.index(target) > LAYERS.index(me), f"{mod} imports {name}: {target} is above {me}"
        if me == "core":
            pytest.fail(f"core module {mod} imports {name}")


@pytest.mark.parametrize("mod", sorted(m for m in MODULES if _layer(m) == "core"))
def test_core_does_no_io(mod):
    names = set(_imports(MODULES[mod]))
    bad = {n for n in names if n in CORE_FORBIDDEN or n.split(".")[0] in CORE_FORBIDDEN}
    assert not bad, f"{mod} imports {sorted(bad)}"
    src = MODULES[mod].read_text()
    for call in ("open(", ".read_text(", ".read_bytes(", ".is_file(", "time.sleep("):
        assert call not in src, f"{mod} calls {call}"


def test_no_import_cycles():
    graph: dict[str, set[str]] = {}
    for mod, path in MODULES.items():
        deps = set()
        for name in _imports(path):
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if name and name != mod:
                deps.add(name)
        graph[mod] = deps
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in graph[m]:
            if d.startswith(m + ".") or m.startswith(d + "."):
                continue  # a package and its own modules
            if state.get(d) == 1:
                cycle = stack[stack.index(d):] + [d]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)

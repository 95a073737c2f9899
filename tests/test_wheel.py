"""The package as a user installs it: a wheel built from this checkout, installed in a fresh venv
outside the clone, runs from another folder with the shipped missions/ data (importlib.resources).

This builds and installs the wheel for real; its dependencies come from the venv running the tests.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

from sitl_instances import lease

REPO = Path(__file__).resolve().parent.parent
DATA = ["missions/formations/paper.toml", "missions/strokes.toml", "sitl/params/copter-gcs.parm",
        "gcs/runlog/foxglove-layout.json"]


def _run(argv: list[str], cwd: Path, timeout_s: float) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """(venv, an unrelated working folder) with the wheel of this checkout installed."""
    root = tmp_path_factory.mktemp("wheel")
    dist = root / "dist"
    r = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), str(REPO)], root, 300)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = dist.glob("formation_gcs-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    assert all(d in names for d in DATA), sorted(n for n in names if not n.endswith(".py"))
    venv = root / "venv"
    base_python = getattr(sys, "_base_executable", sys.executable)
    # without pip of its own (ensurepip took 5 s): this pip installs into it (pip --python)
    r = _run([base_python, "-m", "venv", "--without-pip", str(venv)], root, 120)
    assert r.returncode == 0, r.stderr[-2000:]
    # the dependencies come from the venv running the tests (a .pth line: its modules, not its
    # .pth files, so not its editable install of this checkout); this wheel goes into the fresh
    # venv, which pip then checks has every declared dependency (what fetching them all took 60 s
    # of a 9-minute suite to show: the README's commands install them from the registry)
    import sysconfig

    here = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    site = next((venv / "lib").glob("python*/site-packages"))
    (site / "_outer_deps.pth").write_text("".join(f"{p}\n" for p in here))
    pip = [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python")]
    r = _run([*pip, "install", "-q", "--no-deps", str(wheel)], root, 600)
    assert r.returncode == 0, r.stderr[-2000:]
    r = _run([*pip, "check"], root, 120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    elsewhere = root / "elsewhere"
    elsewhere.mkdir()
    return venv, elsewhere


def test_installed_package_comes_from_the_venv_not_the_checkout(installed):
    venv, elsewhere = installed
    r = _run([str(venv / "bin" / "python"), "-c",
              "import gcs, core, sitl, missions; print(gcs.__file__); print(missions.__file__)"], elsewhere, 60)
    assert r.returncode == 0, r.stderr
    for line in r.stdout.split():
        assert Path(line).is_relative_to(venv) and not Path(line).is_relative_to(REPO), line


def test_installed_wheel_shows_the_paper_formation_from_another_folder(installed):
    venv, elsewhere = installed
    r = _run([str(venv / "bin" / "gcs"), "formations", "show", "M", "--json"], elsewhere, 60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    import json

    shown = json.loads(r.stdout)
    assert len(shown["points_enu_m"]) == 13


def test_installed_wheel_flies_a_short_transform_from_another_folder(installed):
    venv, elsewhere = installed
    with lease(4) as first:
        r = _run([str(venv / "bin" / "gcs"), "transform", "--force", "-n", "2", "--from", "line", "--to", "V",
                  "--altitude", "4", "--backend", "builtin", "--speedup", "6", "--instance", str(first), "--quiet"], elsewhere, 240)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert "PASS" in r.stdout, r.stdout[-2000:]
    assert list((elsewhere / "logs").rglob("*.mcap")), "no run log written under the working folder"


def test_installed_wheel_prints_its_own_foxglove_layout(installed):
    venv, elsewhere = installed
    r = _run([str(venv / "bin" / "gcs"), "live", "layout"], elsewhere, 60)
    assert r.returncode == 0, r.stdout + r.stderr
    path = Path(r.stdout.strip())
    assert path.is_relative_to(venv) and path.is_file(), path
    import json

    assert "configById" in json.loads(path.read_text())


def test_installed_wheel_missing_data_file_is_one_line_error(installed, tmp_path):
    venv, _ = installed
    # A copy of the venv's missions package without strokes.toml, found first on sys.path.
    r = _run([str(venv / "bin" / "python"), "-c", "import missions, os; print(os.path.dirname(missions.__file__))"],
             tmp_path, 60)
    src = Path(r.stdout.strip())
    broken = tmp_path / "shadow" / "missions"
    broken.mkdir(parents=True)
    for f in src.rglob("*"):
        if f.is_file() and f.name != "strokes.toml" and "__pycache__" not in f.parts:
            (broken / f.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            (broken / f.relative_to(src)).write_bytes(f.read_bytes())
    env = {**os.environ, "PYTHONPATH": str(broken.parent)}
    r = subprocess.run([str(venv / "bin" / "gcs"), "formations", "show", "M"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=60)
    out = (r.stdout + r.stderr).strip()
    assert r.returncode != 0 and "Traceback" not in out, out
    assert len(out.splitlines()) == 1 and "strokes.toml" in out, out


def test_sdist_carries_the_missions_data(tmp_path):
    r = _run([sys.executable, "-c",
              f"from setuptools import build_meta; print(build_meta.build_sdist({str(tmp_path)!r}))"], REPO, 120)
    assert r.returncode == 0, r.stderr[-2000:]
    name = r.stdout.strip().splitlines()[-1]
    with tarfile.open(tmp_path / name) as t:
        members = {m.name.split("/", 1)[1] for m in t.getmembers() if "/" in m.name}
    assert all(d in members for d in DATA), sorted(members)

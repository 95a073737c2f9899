"""Against a real ArduPilot SITL binary: set ARDUPILOT_SITL=/path/to/arducopter.

Real SITL listens on every address, so these tests run only inside a network namespace whose
only interface is loopback, e.g.
``unshare -n bash -c 'ip link set lo up; ARDUPILOT_SITL=... pytest tests/test_sitl_real.py'``
(set GCS_SITL_ALLOW_NETWORK=1 to run them anyway).
"""

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from gcs.cli.main import app

BINARY = os.environ.get("ARDUPILOT_SITL")


def _only_loopback() -> bool:
    from sitl.backend import network_interfaces

    return network_interfaces() <= {"lo"}


pytestmark = [
    pytest.mark.skipif(not BINARY, reason="ARDUPILOT_SITL is not set (path to an arducopter SITL binary)"),
    pytest.mark.skipif(bool(BINARY) and not _only_loopback() and not os.environ.get("GCS_SITL_ALLOW_NETWORK"),
                       reason="real SITL binds every address: run inside `unshare -n` (loopback only)"),
]


@pytest.fixture(autouse=True)
def state_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_SITL_DIR", str(tmp_path / "sitl"))
    return tmp_path / "sitl"


@pytest.mark.timeout(240)
def test_smoke_two_real_copters():
    r = CliRunner().invoke(app, ["sitl", "smoke", "-n", "2", "--backend", "ardupilot", "--ardupilot", BINARY,
                                 "--speedup", "5", "--first-instance", "34", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout[r.stdout.index("{"):])
    assert res["backend"] == "ardupilot" and res["passed"]
    assert all(v["arrival_error_m"] < 0.5 for v in res["vehicles"])
    # each vehicle ran in its own working directory with its own defaults overlay
    run = Path(res["run_dir"])
    for i, sysid in ((0, 1), (1, 2)):
        assert f"MAV_SYSID {sysid}" in (run / f"vehicle-{i}" / "vehicle.parm").read_text()
        assert (run / f"vehicle-{i}" / "eeprom.bin").exists()


@pytest.mark.timeout(120)
def test_up_status_down_real(state_dir):
    runner = CliRunner()
    r = runner.invoke(app, ["sitl", "up", "-n", "1", "--backend", "ardupilot", "--ardupilot", BINARY,
                            "--first-instance", "36", "--json"])
    assert r.exit_code == 0, r.output
    try:
        r = runner.invoke(app, ["sitl", "status", "--json", "--timeout", "5"])
        v = json.loads(r.stdout)["vehicles"][0]
        assert v["link"] == "ok" and v["sysid"] == 1 and v["port"] == 6120
    finally:
        r = runner.invoke(app, ["sitl", "down"])
    assert r.exit_code == 0 and "fleet down" in r.output

"""Pure SITL builders: ports, system ids, the arducopter argv, parameter overlays."""

import os
import stat

import pytest

from core.errors import ConfigError, SitlError
from sitl import ardupilot as ap


def test_ports_shift_by_ten_per_instance():
    assert ap.serial0_port(0) == 5760
    assert ap.serial0_port(3) == 5790
    p = ap.instance_ports(2)
    assert (p.serial0_tcp, p.serial1_tcp, p.serial2_tcp, p.rc_in_udp) == (5780, 5782, 5783, 5521)


def test_port_range_limit():
    last = ap.max_instances(0) - 1
    assert ap.instance_ports(last).serial2_tcp <= 65535
    with pytest.raises(ConfigError, match="65535"):
        ap.instance_ports(last + 1)
    assert len(ap.instance_sequence(3, 20)) == 3
    with pytest.raises(ConfigError, match="beyond 65535"):
        ap.instance_sequence(ap.max_instances(20) + 1, 20)


def test_sysids_skip_mavsdk_and_stop_at_255():
    ids = ap.sysid_sequence(250)
    assert 245 not in ids and ids[0] == 1 and ids[243] == 244 and ids[244] == 246
    assert len(ap.sysid_sequence(254)) == 254
    with pytest.raises(ConfigError, match="245 is MAVSDK"):
        ap.sysid_sequence(255)
    with pytest.raises(ConfigError):
        ap.sysid_sequence(0)
    with pytest.raises(ConfigError):
        ap.sysid_sequence(3, first_sysid=256)


def test_argv_for_instance():
    argv = ap.create_args_for_simulator(
        "/opt/ap/build/sitl/bin/arducopter", instance=2, sysid=3,
        home=ap.format_home(47.3977, 8.5456, 488.0, 0.0), speedup=5, defaults=["/a/copter.parm", "/b/gcs.parm"])
    assert argv == ["/opt/ap/build/sitl/bin/arducopter", "-w", "-I", "2", "--sysid", "3",
                    "--home", "47.39770000,8.54560000,488.000,0.0", "--speedup", "5", "--model", "+",
                    "--defaults", "/a/copter.parm,/b/gcs.parm"]
    assert "-S" not in argv  # obsolete option


@pytest.mark.parametrize("kwargs, match", [
    (dict(instance=-1, sysid=1), "instance"),
    (dict(instance=0, sysid=245), "245"),
    (dict(instance=0, sysid=0), "system id"),
    (dict(instance=0, sysid=256), "system id"),
    (dict(instance=0, sysid=1, speedup=0.0), "speedup"),
    (dict(instance=0, sysid=1, home="1,2,3"), "home"),
    (dict(instance=0, sysid=1, defaults=["/a,b.parm"]), "comma"),
])
def test_argv_rejects_bad_values(kwargs, match):
    kwargs.setdefault("home", "1,2,3,0")
    with pytest.raises(ConfigError, match=match):
        ap.create_args_for_simulator("arducopter", **kwargs)


def test_home_format():
    assert ap.format_home(-35.363261, 149.16523, 584.0, 370.0) == "-35.36326100,149.16523000,584.000,10.0"
    with pytest.raises(ConfigError):
        ap.format_home(float("nan"), 0, 0, 0)


def test_overlay_sets_both_sysid_names():
    text = ap.param_overlay_text(7, {"SIM_WIND_SPD": 2.5})
    lines = [l for l in text.splitlines() if not l.startswith("#")]
    assert lines == ["MAV_SYSID 7", "SYSID_THISMAV 7", "SIM_WIND_SPD 2.5"]
    with pytest.raises(ConfigError):
        ap.param_overlay_text(245)
    with pytest.raises(ConfigError):
        ap.param_overlay_text(1, {"bad name": 1})


def test_shipped_params_file_is_loadable():
    # ArduPilot's defaults loader reads "NAME VALUE" lines of < 100 characters, # comments.
    text = ap.GCS_PARAMS_FILE.read_text()
    names = {}
    for line in text.splitlines():
        assert len(line) < 100
        if not line.strip() or line.startswith("#"):
            continue
        name, value = line.split()
        names[name] = float(value)
    assert names["FRAME_CLASS"] == 1 and names["FRAME_TYPE"] == 0  # plus quad, like --model +
    assert "MAV_SYSID" not in names and "SYSID_THISMAV" not in names  # per-vehicle overlay only
    assert names["FS_GCS_ENABLE"] == 0


def _fake_tree(tmp_path, with_parm=True):
    binary = tmp_path / "ardupilot" / "build" / "sitl" / "bin" / "arducopter"
    binary.parent.mkdir(parents=True)
    binary.write_text("#!/bin/sh\n")
    binary.chmod(binary.stat().st_mode | stat.S_IXUSR)
    parm = tmp_path / "ardupilot" / "Tools" / "autotest" / "default_params" / "copter.parm"
    if with_parm:
        parm.parent.mkdir(parents=True)
        parm.write_text("FRAME_CLASS 1\n")
    return binary, parm


def test_tree_defaults_found_next_to_binary(tmp_path):
    binary, parm = _fake_tree(tmp_path)
    assert ap.tree_defaults_for(binary) == parm
    link = tmp_path / "bin" / "arducopter"
    link.parent.mkdir()
    link.symlink_to(binary)
    assert ap.tree_defaults_for(link) == parm  # via the resolved symlink
    chain = ap.defaults_chain(binary, tmp_path / "v.parm")
    assert chain == [parm, ap.GCS_PARAMS_FILE, tmp_path / "v.parm"]


def test_no_tree_defaults_means_our_file_only(tmp_path):
    binary, _ = _fake_tree(tmp_path, with_parm=False)
    assert ap.tree_defaults_for(binary) is None
    assert ap.defaults_chain(binary, tmp_path / "v.parm") == [ap.GCS_PARAMS_FILE, tmp_path / "v.parm"]


def test_resolve_binary_order(tmp_path):
    binary, _ = _fake_tree(tmp_path)
    other, _ = _fake_tree(tmp_path / "x")
    assert ap.resolve_binary(binary, env={"ARDUPILOT_SITL": str(other)}) == binary
    assert ap.resolve_binary(None, env={"ARDUPILOT_SITL": str(other)}) == other
    assert ap.resolve_binary(None, env={"PATH": str(binary.parent)}) == binary
    assert ap.resolve_binary(None, env={"PATH": str(tmp_path)}) is None
    # a source tree is accepted for the binary inside it
    assert ap.resolve_binary(tmp_path / "ardupilot", env={}) == binary


def test_missing_or_not_executable_binary(tmp_path):
    with pytest.raises(SitlError, match="not found"):
        ap.resolve_binary(tmp_path / "nope", env={})
    f = tmp_path / "arducopter"
    f.write_text("")
    os.chmod(f, 0o644)
    with pytest.raises(SitlError, match="not an executable"):
        ap.resolve_binary(None, env={"ARDUPILOT_SITL": str(f)})

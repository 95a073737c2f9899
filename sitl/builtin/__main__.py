"""Command line of the embedded simulator, compatible with ``arducopter``'s main options.

One vehicle: ``python -m sitl.builtin --instance I --sysid S --home LAT,LON,ALT,HDG --speedup X
[--wind-mps W --wind-dir-deg D --wind-turb-mps T --gps-noise-m N --seed N --ready-s S]
[--defaults FILE[,FILE...]]``.

Many vehicles in one process: ``python -m sitl.builtin --fleet FLEET.json --speedup X [...]``,
FLEET.json = ``{"vehicles": [{"instance": I, "sysid": S, "home": "LAT,LON,ALT,HDG",
"defaults": "FILE[,FILE...]"}, ...]}`` (sysid and defaults optional, as the options); the other
options apply to every vehicle. ``--control-stdin``: ``kill INSTANCE`` lines on stdin make
that vehicle die (its ports close; ``EXIT instance=I code=-9 ...`` on stdout).

Exit codes: 0 after SIGTERM/SIGINT or parent death, 1 when the last vehicle crashed, 2 for a
bad option or a port already in use.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import selectors
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

from sitl.builtin import READY_PREFIX
from sitl.builtin.host import HostConfig, SimHost, ask_weight_of, make_physics
from sitl.builtin.mavlink_server import ServerConfig, Simulator
from sitl.builtin.params import ParamStore
from sitl.builtin.vehicle import BOOT_S, VehicleConfig

PR_SET_PDEATHSIG = 1
#: ArduPilot SITL's default home (CMAC, Canberra) when --home is not given.
DEFAULT_HOME = "-35.363261,149.165230,584,353"


def _home(text: str) -> tuple[float, float, float, float]:
    parts = text.split(",")
    if len(parts) not in (3, 4):
        raise argparse.ArgumentTypeError(f"--home {text!r}: expected LAT,LON,ALT[,HDG]")
    try:
        values = [float(x) for x in parts] + ([0.0] if len(parts) == 3 else [])
    except ValueError:
        raise argparse.ArgumentTypeError(f"--home {text!r}: not numbers") from None
    if not all(math.isfinite(x) for x in values):
        raise argparse.ArgumentTypeError(f"--home {text!r}: not finite")
    return tuple(values)  # type: ignore[return-value]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sitl.builtin",
                                 description="Embedded ArduCopter-compatible MAVLink simulator")
    ap.add_argument("-I", "--instance", type=int, default=None,
                    help="instance number: SERIAL0 is TCP 5760+10*I (default 0)")
    ap.add_argument("--sysid", type=int, default=None,
                    help="MAVLink system id (sets MAV_SYSID; default: MAV_SYSID from --defaults, "
                         "else 1)")
    ap.add_argument("--home", type=_home, default=None,
                    help="LAT,LON,ALT(m AMSL),HDG(deg) (default CMAC)")
    ap.add_argument("--fleet", default=None,
                    help="JSON file of many vehicles served by this one process (instance, "
                         "sysid, home, defaults each; the other options apply to all)")
    ap.add_argument("--physics", choices=("auto", "scalar", "vector"), default="auto",
                    help="step vehicles one by one (scalar) or all together with numpy "
                         "(vector); auto: vector from 16 vehicles")
    ap.add_argument("--tick-ms", type=float, default=None,
                    help="wall milliseconds between two loop ticks (default 10, at most 20 "
                         "simulated)")
    ap.add_argument("--control-stdin", action="store_true",
                    help="read control lines on stdin: 'kill INSTANCE' kills that vehicle")
    ap.add_argument("--no-renice", action="store_true",
                    help="serving several vehicles, do not ask the scheduler for their weight "
                         "(a lower nice value, where permitted)")
    ap.add_argument("--speedup", type=float, default=1.0, help="simulated/wall time ratio")
    ap.add_argument("--wind-mps", type=float, default=0.0, help="mean wind speed [m/s]")
    ap.add_argument("--wind-dir-deg", type=float, default=180.0,
                    help="direction the wind blows from [deg]")
    ap.add_argument("--wind-turb-mps", type=float, default=0.0, help="gust std dev [m/s]")
    ap.add_argument("--gps-noise-m", type=float, default=0.0,
                    help="std dev of the position-estimate error [m]")
    ap.add_argument("--seed", type=int, default=None, help="random seed (default: sysid)")
    ap.add_argument("--ready-s", type=float, default=BOOT_S,
                    help="simulated seconds after first connection until pre-arm passes")
    ap.add_argument("--rate-hz", type=float, default=100.0, help="physics rate [Hz, sim]")
    ap.add_argument("--defaults", default=None, help="ArduPilot .parm file(s), comma separated")
    ap.add_argument("--bind", default="127.0.0.1", help="address to listen on (loopback unless --allow-remote)")
    ap.add_argument("--allow-remote", action="store_true", help="allow a non-loopback --bind address")
    ap.add_argument("--no-parent-watch", action="store_true",
                    help="keep running when the parent process dies")
    ap.add_argument("--exit-on-stdin-eof", action="store_true",
                    help="exit when stdin reaches end of file (parent pipe closed)")
    # Accepted for argv compatibility with arducopter; no effect here.
    ap.add_argument("--model", default="+", help=argparse.SUPPRESS)
    ap.add_argument("-w", "--wipe", action="store_true", help=argparse.SUPPRESS)
    return ap


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr, flush=True)
    return 2


def _set_parent_death_signal() -> None:
    """Linux: get SIGTERM when the parent dies (prctl PR_SET_PDEATHSIG)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass  # not Linux: the ppid check in the loop still catches it


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--home -35.3,149.1,...`` (arducopter's spelling) → ``--home=-35.3,...`` for argparse."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a == "--home":
            nxt = next(it, None)
            if nxt is None:
                out.append(a)
            else:
                out.append(f"--home={nxt}")
        else:
            out.append(a)
    return out


@dataclass(frozen=True)
class _VehicleArgs:
    instance: int
    sysid: int | None
    home: tuple[float, float, float, float]
    defaults: tuple[str, ...]


def _fleet_vehicles(path: str) -> list[_VehicleArgs]:
    """The vehicles of a ``--fleet`` file (ValueError naming what is wrong)."""
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"--fleet {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"--fleet {path}: not JSON ({exc.msg}, line {exc.lineno})") from None
    items = doc.get("vehicles") if isinstance(doc, dict) else None
    if not isinstance(items, list) or not items:
        raise ValueError(f"--fleet {path}: expected {{\"vehicles\": [...]}} with at least one vehicle")
    out = []
    for k, v in enumerate(items):
        try:
            home = v.get("home", DEFAULT_HOME)
            defaults = v.get("defaults") or ()
            if isinstance(defaults, str):
                defaults = defaults.split(",")
            sysid = v.get("sysid")
            out.append(_VehicleArgs(int(v["instance"]), None if sysid is None else int(sysid),
                                    _home(home if isinstance(home, str) else ",".join(map(str, home))),
                                    tuple(str(d) for d in defaults)))
        except (KeyError, TypeError, ValueError, AttributeError, argparse.ArgumentTypeError) as exc:
            raise ValueError(f"--fleet {path}: vehicle {k}: {exc}") from None
    for attr in ("instance", "sysid"):
        values = [getattr(v, attr) for v in out if getattr(v, attr) is not None]
        if len(set(values)) != len(values):
            raise ValueError(f"--fleet {path}: two vehicles have the same {attr}")
    return out


def _setup(v: _VehicleArgs, args: argparse.Namespace, common_defaults: list[str]
           ) -> tuple[ServerConfig, VehicleConfig, ParamStore]:
    """Parameters and configuration of one vehicle (ValueError/OSError with one line)."""
    params = ParamStore()
    for name in [*common_defaults, *v.defaults]:
        try:
            params.load_defaults_file(Path(name))
        except OSError as exc:
            raise ValueError(f"--defaults {name}: {exc.strerror}") from None
    # Like arducopter: --sysid wins, else MAV_SYSID (or the pre-4.7 SYSID_THISMAV) from the
    # defaults files, else 1.
    sysid = v.sysid
    if sysid is None:
        sysid = int(params.get("MAV_SYSID"))
        if "SYSID_THISMAV" in params and sysid == 1:
            sysid = int(params.get("SYSID_THISMAV"))
    lat, lon, alt, hdg = v.home
    scfg = ServerConfig(instance=v.instance, sysid=sysid, speedup=args.speedup,
                        bind_host=args.bind, allow_remote=args.allow_remote, watch_parent=not args.no_parent_watch,
                        watch_stdin=args.exit_on_stdin_eof)
    vcfg = VehicleConfig(home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt,
                         home_hdg_deg=hdg, ready_s=args.ready_s,
                         gps_fix_s=0.38 * args.ready_s,
                         wind_mps=args.wind_mps, wind_from_deg=args.wind_dir_deg,
                         wind_turb_mps=args.wind_turb_mps, gps_noise_m=args.gps_noise_m,
                         seed=args.seed if args.seed is not None else sysid,
                         dt_s=1.0 / args.rate_hz if args.rate_hz > 0 else 0.0)
    if scfg.ports[2] > 65535:
        raise ValueError(f"instance {v.instance}: port {scfg.ports[2]} beyond 65535")
    params.set("MAV_SYSID", sysid)
    params.set("SIM_SPEEDUP", args.speedup)
    params.set("SIM_WIND_SPD", args.wind_mps)
    params.set("SIM_WIND_DIR", args.wind_dir_deg)
    params.set("SIM_GPS1_NOISE", args.gps_noise_m)
    return scfg, vcfg, params


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(_join_negative_values(argv))
    common_defaults = args.defaults.split(",") if args.defaults else []
    try:
        if args.fleet is not None:
            given = [o for o, x in (("--instance", args.instance), ("--sysid", args.sysid),
                                    ("--home", args.home)) if x is not None]
            if given:
                return _fail(f"{', '.join(given)}: given per vehicle in --fleet")
            wanted = _fleet_vehicles(args.fleet)
        else:
            wanted = [_VehicleArgs(args.instance if args.instance is not None else 0, args.sysid,
                                   args.home if args.home is not None else _home(DEFAULT_HOME), ())]
        setups = [_setup(v, args, common_defaults) for v in wanted]
        sysids = [sc.sysid for sc, _, _ in setups]
        if len(set(sysids)) != len(sysids):
            return _fail("two vehicles have the same sysid")
        hcfg = HostConfig(speedup=args.speedup,
                          tick_s=None if args.tick_ms is None else args.tick_ms / 1000.0,
                          watch_parent=not args.no_parent_watch,
                          watch_stdin=args.exit_on_stdin_eof, control_stdin=args.control_stdin)
        physics, vehicles = make_physics([vc for _, vc, _ in setups], [p for _, _, p in setups],
                                         args.physics)
    except ValueError as exc:
        return _fail(str(exc))
    sel = selectors.DefaultSelector()
    many = len(setups) > 1 or args.fleet is not None

    def logger(instance: int):
        if not many:
            return _print_line
        return lambda line: _print_line(f"[{instance}] {line}")

    sims = [Simulator(sc, veh, p, log=logger(sc.instance), sel=sel)
            for (sc, _, p), veh in zip(setups, vehicles)]
    try:
        for sim in sims:
            sim.open()
    except OSError as exc:
        for sim in sims:
            sim.close()
        return _fail(str(exc.strerror or exc))
    host = SimHost(sims, physics, hcfg, sel=sel)
    if hcfg.watch_parent:
        _set_parent_death_signal()
        if os.getppid() != host._ppid:   # parent died before prctl took effect
            return 0
    signal.signal(signal.SIGTERM, host.stop)
    signal.signal(signal.SIGINT, host.stop)
    for sim in sims:
        port = sim.cfg.ports[0]
        print(f"SERIAL0 on TCP port {port}", flush=True)
        print(f"{READY_PREFIX}instance={sim.cfg.instance} sysid={sim.cfg.sysid} port={port} "
              f"pid={os.getpid()} speedup={args.speedup:g}", flush=True)
    if len(sims) > 1 and not args.no_renice:
        print(ask_weight_of(len(sims)), flush=True)
    print("Waiting for connection ....", flush=True)
    return host.run()


def _print_line(line: str) -> None:
    """Log to stdout; a launcher that closed our stdout must not kill the vehicles."""
    try:
        print(line, flush=True)
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())

"""Command line of the embedded simulator, compatible with ``arducopter``'s main options.

``python -m sitl.builtin --instance I --sysid S --home LAT,LON,ALT,HDG --speedup X
[--wind-mps W --wind-dir-deg D --wind-turb-mps T --gps-noise-m N --seed N --ready-s S]
[--defaults FILE[,FILE...]]``. Exit codes: 0 after SIGTERM/SIGINT or parent death,
2 for a bad option or a port already in use.
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import signal
import sys
from pathlib import Path

from sitl.builtin import READY_PREFIX
from sitl.builtin.mavlink_server import ServerConfig, Simulator
from sitl.builtin.params import ParamStore
from sitl.builtin.vehicle import VehicleConfig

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
    ap.add_argument("-I", "--instance", type=int, default=0,
                    help="instance number: SERIAL0 is TCP 5760+10*I")
    ap.add_argument("--sysid", type=int, default=None,
                    help="MAVLink system id (sets MAV_SYSID; default: MAV_SYSID from --defaults, "
                         "else 1)")
    ap.add_argument("--home", type=_home, default=_home(DEFAULT_HOME),
                    help="LAT,LON,ALT(m AMSL),HDG(deg)")
    ap.add_argument("--speedup", type=float, default=1.0, help="simulated/wall time ratio")
    ap.add_argument("--wind-mps", type=float, default=0.0, help="mean wind speed [m/s]")
    ap.add_argument("--wind-dir-deg", type=float, default=180.0,
                    help="direction the wind blows from [deg]")
    ap.add_argument("--wind-turb-mps", type=float, default=0.0, help="gust std dev [m/s]")
    ap.add_argument("--gps-noise-m", type=float, default=0.0,
                    help="std dev of the position-estimate error [m]")
    ap.add_argument("--seed", type=int, default=None, help="random seed (default: sysid)")
    ap.add_argument("--ready-s", type=float, default=5.0,
                    help="simulated seconds after first connection until pre-arm passes")
    ap.add_argument("--rate-hz", type=float, default=100.0, help="physics rate [Hz, sim]")
    ap.add_argument("--defaults", default=None, help="ArduPilot .parm file(s), comma separated")
    ap.add_argument("--bind", default="127.0.0.1", help="loopback address to listen on")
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


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(_join_negative_values(argv))
    params = ParamStore()
    if args.defaults:
        for name in args.defaults.split(","):
            try:
                params.load_defaults_file(Path(name))
            except OSError as exc:
                return _fail(f"--defaults {name}: {exc.strerror}")
            except ValueError as exc:
                return _fail(str(exc))
    # Like arducopter: --sysid wins, else MAV_SYSID (or the pre-4.7 SYSID_THISMAV) from the
    # defaults files, else 1.
    sysid = args.sysid
    if sysid is None:
        sysid = int(params.get("MAV_SYSID"))
        if "SYSID_THISMAV" in params and sysid == 1:
            sysid = int(params.get("SYSID_THISMAV"))
    lat, lon, alt, hdg = args.home
    try:
        scfg = ServerConfig(instance=args.instance, sysid=sysid, speedup=args.speedup,
                            bind_host=args.bind, watch_parent=not args.no_parent_watch,
                            watch_stdin=args.exit_on_stdin_eof)
        vcfg = VehicleConfig(home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt,
                             home_hdg_deg=hdg, ready_s=args.ready_s,
                             gps_fix_s=0.38 * args.ready_s,
                             wind_mps=args.wind_mps, wind_from_deg=args.wind_dir_deg,
                             wind_turb_mps=args.wind_turb_mps, gps_noise_m=args.gps_noise_m,
                             seed=args.seed if args.seed is not None else sysid,
                             dt_s=1.0 / args.rate_hz if args.rate_hz > 0 else 0.0)
    except ValueError as exc:
        return _fail(str(exc))
    if scfg.ports[2] > 65535:
        return _fail(f"instance {args.instance}: port {scfg.ports[2]} beyond 65535")
    params.set("MAV_SYSID", sysid)
    params.set("SIM_SPEEDUP", args.speedup)
    params.set("SIM_WIND_SPD", args.wind_mps)
    params.set("SIM_WIND_DIR", args.wind_dir_deg)
    params.set("SIM_GPS1_NOISE", args.gps_noise_m)

    from sitl.builtin.vehicle import Vehicle

    sim = Simulator(scfg, Vehicle(vcfg, params), params)
    try:
        sim.open()
    except OSError as exc:
        return _fail(str(exc.strerror or exc))
    if scfg.watch_parent:
        _set_parent_death_signal()
        if os.getppid() != sim._ppid:   # parent died before prctl took effect
            return 0
    signal.signal(signal.SIGTERM, sim.stop)
    signal.signal(signal.SIGINT, sim.stop)
    if scfg.watch_stdin:
        sim.watch_stdin()
    port = scfg.ports[0]
    print(f"SERIAL0 on TCP port {port}", flush=True)
    print(f"{READY_PREFIX}instance={args.instance} sysid={sysid} port={port} "
          f"pid={os.getpid()} speedup={args.speedup:g}", flush=True)
    print("Waiting for connection ....", flush=True)
    sim.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())

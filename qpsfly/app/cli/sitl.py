"""``qpsfly sitl``: run the SITL vehicle (see :mod:`sim.loop` and :mod:`sim.vehicle`)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

__all__ = ["config_from_args", "register"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sitl",
        help="run the MAVLink 2 SITL quadrotor (ArduCopter-compatible) over UDP",
        description="A MAVLink 2 vehicle around the QPS dynamics: landed and disarmed at "
        "home; fly it with qpsfly fly, MAVProxy, MAVSDK or QGroundControl.",
    )
    p.add_argument("--mission", type=Path, help="mission TOML (vehicle, limits, home, terrain)")
    p.add_argument("--home", help="LAT,LON,ALT (default: the mission start)")
    p.add_argument("--out", action="append", metavar="URL",
                   help="udp:HOST:PORT to send telemetry to (repeatable; default "
                   "udp:127.0.0.1:14550)")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--speedup", default="1", help="sim seconds per wall second, or 'max'")
    p.add_argument("--log", type=Path, help="write an MCAP flight log")
    p.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="MAVLink 2 signing key: 32 raw bytes, 64 hex chars or a passphrase")
    p.add_argument("--gcs-timeout", type=float, default=5.0, metavar="S",
                   help="GCS heartbeat-loss failsafe in wall seconds (0 = off; default 5)")
    p.add_argument("--failsafe-loiter", type=float, default=5.0, metavar="S",
                   help="sim seconds the GCS failsafe loiters before landing (default 5)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the vehicle's random generator (gusts); in the log")
    p.add_argument("--wind", metavar="E,N,U",
                   help="steady wind, the air's ENU velocity in m/s (overrides [environment])")
    p.add_argument("--gust", type=float, metavar="STD",
                   help="gust standard deviation per axis, m/s (overrides [environment])")
    p.add_argument("--disturbance-observer", type=float, metavar="RAD_S",
                   help="bandwidth of the controller's drag/wind estimator, rad/s (0 = off, "
                   "the paper's controller; overrides [timing])")
    p.add_argument("--drag", type=float, metavar="C",
                   help="linear body drag N s/m that the wind acts through "
                   "(overrides [environment]; default 0.3 when --wind/--gust and no mission "
                   "drag)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S sim seconds")
    p.add_argument("--foxglove", type=int, nargs="?", const=8765, metavar="PORT",
                   help="serve the flight live to Foxglove on ws://127.0.0.1:PORT (default "
                   "8765; 0 = any free port): the log's topics, each at most 50 Hz of wall "
                   "time")
    p.set_defaults(func=_run)


def config_from_args(args: argparse.Namespace):
    from qpsfly.protocol.signing import read_signing_key
    from sim.config import (
        SitlConfig,
        parse_home,
        parse_output,
        parse_speedup,
        parse_wind,
    )

    outputs = tuple(parse_output(u) for u in (args.out or ["udp:127.0.0.1:14550"]))
    return SitlConfig(
        mission_path=args.mission,
        home=parse_home(args.home) if args.home else None,
        outputs=outputs,
        sysid=args.sysid,
        speedup=parse_speedup(args.speedup),
        log_path=args.log,
        signing_key=read_signing_key(args.signing_key) if args.signing_key else None,
        gcs_timeout_s=args.gcs_timeout,
        failsafe_loiter_s=args.failsafe_loiter,
        seed=args.seed,
        wind_m_s=parse_wind(args.wind) if args.wind else None,
        gust_std_m_s=args.gust,
        drag_n_s_m=args.drag,
        disturbance_observer_rad_s=args.disturbance_observer,
        duration_s=args.duration,
        foxglove_port=args.foxglove,
        command=shlex.join(["qpsfly", *sys.argv[1:]]) if sys.argv else "qpsfly sitl",
    )


def _run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from qpsfly.app.cli.startup import start_up

    with start_up():
        from sim.loop import SitlVehicle, check_log_path

        config = config_from_args(args)
        check_log_path(config.log_path)
        vehicle = SitlVehicle(config)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        vehicle.ready.clear()
        import time

        started = time.monotonic()
        print(
            f"qpsfly sitl: sysid {config.sysid}, home {vehicle.vehicle.home.as_tuple()}, "
            f"sending to {', '.join(f'{h}:{p}' for h, p in config.outputs)}",
            file=sys.stderr, flush=True,
        )
        vehicle.run(stop)
        wall = time.monotonic() - started
        sim_s = vehicle.vehicle.t_s
        print(f"qpsfly sitl: stopped at sim {sim_s:.2f} s after {wall:.2f} s wall "
              f"({sim_s / max(wall, 1e-9):.1f}x)", file=sys.stderr, flush=True)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0

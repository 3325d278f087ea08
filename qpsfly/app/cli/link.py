"""``qpsfly upload | download | fly``: the ground station's command line (thin).

All three take ``--to URL`` (pymavlink connection string; default ``udpin:0.0.0.0:14550``,
where a SITL or ArduPilot sends by default), ``--target-system N`` (default: the first
vehicle heard), ``--sysid N`` / ``--compid N`` (this ground station's own ids, default
255 / 190), ``--signing-key FILE`` and ``--connect-timeout S``. A vehicle busy with another
ground station's mission transfer answers DENIED: upload and download say so on stderr
and retry with a doubling backoff (0.5, 1, 2 s) before failing.
"""

from __future__ import annotations

import argparse
import math
import sys

DEFAULT_URL = "udpin:0.0.0.0:14550"
#: ``qpsfly fly --heartbeat-timeout`` default, wall s (qpsfly.app.fly.HEARTBEAT_TIMEOUT_S).
DEFAULT_HEARTBEAT_TIMEOUT_S = 5.0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--to", default=DEFAULT_URL, metavar="URL",
                   help=f"MAVLink connection (pymavlink syntax, default {DEFAULT_URL})")
    p.add_argument("--target-system", type=int, default=None, metavar="N",
                   help="vehicle system id (default: the first vehicle heard)")
    p.add_argument("--sysid", type=int, default=255, metavar="N",
                   help="this ground station's MAVLink system id (1-255, default 255)")
    p.add_argument("--compid", type=int, default=190, metavar="N",
                   help="this ground station's MAVLink component id (1-255, default 190)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (32 bytes, 64 hex chars or a passphrase)")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for the vehicle's heartbeat (default 10)")


def register(subparsers) -> None:
    up = subparsers.add_parser(
        "upload", help="upload a plan.json / WPL / .plan mission to a vehicle",
        description="Upload a mission (plan.json, QGC WPL 110 .waypoints, or QGC .plan).")
    up.add_argument("mission", help="plan.json, FILE.waypoints or FILE.plan")
    up.add_argument("--acceptance-radius", type=float, default=0.35, metavar="M",
                    help="NAV_WAYPOINT acceptance radius for plan.json (default 0.35 m)")
    _common(up)
    up.set_defaults(func=_cmd_upload)

    down = subparsers.add_parser(
        "download", help="download the vehicle's mission",
        description="Download the vehicle's mission; -o FILE picks the format by extension "
                    "(.waypoints/.txt: QGC WPL 110, .plan: QGroundControl, .json: plan.json "
                    "rebuilt from the timed items). Without -o, WPL text goes to stdout.")
    down.add_argument("-o", "--output", default=None, metavar="FILE")
    _common(down)
    down.set_defaults(func=_cmd_download)

    fl = subparsers.add_parser(
        "fly", help="upload, arm, start and follow a mission to completion",
        description="Connect, upload, arm, start (AUTO, or OFFBOARD setpoint streaming), "
                    "follow progress and exit 0 on completion, 1 on failure/timeout, 2 on "
                    "errors.")
    fl.add_argument("mission", help="plan.json, FILE.waypoints or FILE.plan")
    fl.add_argument("--mode", choices=("auto", "offboard"), default="auto")
    fl.add_argument("--log", default=None, metavar="RUN.mcap",
                    help="record MAVLink traffic, telemetry and events (MCAP)")
    fl.add_argument("--timeout", type=float, default=None, metavar="S",
                    help="wall seconds for the whole flight (default 2x plan + 60 s)")
    fl.add_argument("--rate", type=float, default=50.0, metavar="HZ",
                    help="offboard setpoints per second of vehicle time (>= 20, default 50)")
    fl.add_argument("--no-progress", action="store_true", help="no progress bar")
    fl.add_argument("--heartbeat-timeout", type=float, default=DEFAULT_HEARTBEAT_TIMEOUT_S,
                    metavar="S", help="wall seconds without a vehicle heartbeat or any other "
                    "message from it before the flight is given up (default "
                    f"{DEFAULT_HEARTBEAT_TIMEOUT_S:g})")
    _common(fl)
    fl.set_defaults(func=_cmd_fly)


def _open_link(args, on_open=None):
    from qpsfly.errors import LinkError
    from qpsfly.mavlink.link import MavlinkLink
    from qpsfly.protocol.signing import read_signing_key

    for name in ("sysid", "compid"):
        value = getattr(args, name)
        if not 1 <= value <= 255:
            raise LinkError(f"--{name} {value}: must be 1..255")
    key = read_signing_key(args.signing_key) if args.signing_key else None
    link = MavlinkLink(args.to, target_system=args.target_system, signing_key=key,
                       source_system=args.sysid, source_component=args.compid)
    try:
        if on_open is not None:
            on_open(link)
        link.connect(args.connect_timeout)
    except BaseException:
        link.close()
        raise
    return link


def _say_busy(text: str, wait_s: float) -> None:
    print(f"qpsfly: {text}; retrying in {wait_s:g} s", file=sys.stderr, flush=True)


def _cmd_upload(args) -> int:
    from qpsfly.app.fly import geofence_items, load_mission_source, upload_fence_and_rally
    from qpsfly.mavlink.mission import MissionClient

    source = load_mission_source(args.mission, acceptance_radius_m=args.acceptance_radius)
    extra = geofence_items(source)  # a fence that cannot travel is refused before sending
    link = _open_link(args)
    try:
        client = MissionClient(link)
        report = client.upload_when_free(source.items, on_busy=_say_busy)
        counts = upload_fence_and_rally(client, extra)
    finally:
        link.close()
    also = "".join(f", {n} {name} items" for name, n in counts.items())
    print(f"uploaded {report.n_items} items{also} to system {link.target_system} in "
          f"{report.elapsed_s:.3f} s ({report.retries} retries)", file=sys.stderr)
    return 0


def _cmd_download(args) -> int:
    from pathlib import Path

    from qpsfly.app.fly import _plan_from_items, download_fence_and_rally
    from qpsfly.formats.plan_json import write_plan
    from qpsfly.formats.qgc_plan import write_qgc_plan
    from qpsfly.formats.wpl import write_wpl
    from qpsfly.mavlink.mission import MissionClient
    from qpsfly.protocol.mission_items import ABSOLUTE_ALT_FRAMES, MissionCodecError

    out = Path(args.output) if args.output else None
    if out is not None and out.suffix.lower() not in (".waypoints", ".txt", ".plan", ".json"):
        raise MissionCodecError(f"{out}: unknown output type (use .waypoints, .plan or .json)")
    link = _open_link(args)
    fence, rally = None, ()
    try:
        client = MissionClient(link)
        report = client.download_when_free(on_busy=_say_busy)
        if out is not None and out.suffix.lower() == ".plan":  # the one format that holds them
            home = report.items[0] if report.items else None
            home_alt = home.z if home is not None and home.frame in ABSOLUTE_ALT_FRAMES else None
            fence, rally = download_fence_and_rally(client, home_alt_m=home_alt)
    finally:
        link.close()
    items = list(report.items)
    if out is None:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "mission.waypoints"
            write_wpl(items, path)
            sys.stdout.write(path.read_text())
    elif out.suffix.lower() == ".plan":
        write_qgc_plan(items, out, fence=fence, rally=rally)
    elif out.suffix.lower() == ".json":
        plan = _plan_from_items(items)
        if plan is None:
            raise MissionCodecError(
                f"{out}: the vehicle's mission is not fully timed; save as .waypoints or .plan")
        write_plan(plan, out)
    else:
        write_wpl(items, out)
    also = "" if fence is None else (
        f", {len(fence.polygons)} fence polygons, {len(fence.circles)} fence circles, "
        f"{len(rally)} rally points")
    print(f"downloaded {report.n_items} items{also} from system {link.target_system} in "
          f"{report.elapsed_s:.3f} s", file=sys.stderr)
    return 0


def _cmd_fly(args) -> int:
    from qpsfly.app.cli.startup import start_up

    with start_up():
        from qpsfly.app.fly import FlyMode, LogRecorder, fly, load_mission_source
        from qpsfly.errors import LinkError

        if not (math.isfinite(args.heartbeat_timeout) and args.heartbeat_timeout > 0):
            raise LinkError(f"--heartbeat-timeout {args.heartbeat_timeout:g}: must be > 0 s")
        source = load_mission_source(args.mission)
        mode = FlyMode(args.mode)
        log = _open_log(args, source) if args.log else None
    recorders: list[LogRecorder] = []
    try:
        link = _open_link(args, on_open=(lambda lk: recorders.append(LogRecorder(log, lk)))
                          if log is not None else None)
        try:
            result = fly(link, source, mode=mode, timeout_s=args.timeout,
                         recorder=recorders[0] if recorders else None,
                         progress=not args.no_progress, rate_hz=args.rate,
                         heartbeat_timeout_s=args.heartbeat_timeout)
        finally:
            link.close()
    finally:
        if log is not None:
            log.close()
    def metres(v: float) -> str:
        return f"{v:.3f} m" if math.isfinite(v) else "n/a"

    print(f"{result.status.value}: {result.message}; reached {len(result.reached_seqs)}/"
          f"{result.n_waypoints} waypoints in {result.vehicle_time_s:.1f} s vehicle time "
          f"({result.wall_s:.1f} s wall); goal distance {metres(result.goal_distance_m)}, "
          f"max tracking error {metres(result.max_tracking_error_m)} "
          f"({result.n_tracking_samples} samples), max path deviation "
          f"{metres(result.max_path_deviation_m)} ({result.n_deviation_samples} samples)",
          file=sys.stderr)
    return result.exit_code


def _open_log(args, source):
    from qpsfly import __version__
    from qpsfly.telemetry import FlightLog

    plan = source.plan
    params = dict(plan.parameters) if plan is not None else {}
    limits = {"tracking_error_max_m": "0.35", "sample_period_s": "0.1"}
    metadata = {
        "mission": {"source": str(source.path), "n_items": str(len(source.items))},
        "parameters": {k: str(v) for k, v in params.items()},
        "limits": limits,
        "run": {"qpsfly_version": __version__, "command": " ".join(sys.argv),
                "seed": "none", "role": "ground"},
    }
    return FlightLog(args.log, metadata=metadata, frame=plan.frame if plan is not None else None)

"""``qpsfly fly``: upload a plan, arm, start, follow progress, report the outcome.

AUTO: upload the mission (:func:`~qpsfly.mavlink.mission_codec.plan_to_items`), arm,
DO_SET_MODE AUTO, MISSION_START when the mission is not already active, then follow
MISSION_ITEM_REACHED / MISSION_CURRENT until the last NAV item is reached or mission_state is
COMPLETE. OFFBOARD: align frames, prime the setpoint stream, arm, DO_SET_MODE GUIDED, stream
the plan's sigma_3 trajectory paced by the vehicle clock (:mod:`.offboard`), then LOITER.

The outcome is a :class:`FlyResult`: COMPLETED (exit 0), FAILED or TIMEOUT (exit 1); a lost
or refused link raises a :class:`~qpsfly.errors.LinkError` (exit 2). Tracking error is
measured from telemetry: in AUTO between POSITION_TARGET_LOCAL_NED (the vehicle's active
reference) and LOCAL_POSITION_NED of the same ``time_boot_ms``; in OFFBOARD between
LOCAL_POSITION_NED and the streamed reference at that vehicle time.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from qpsfly.errors import LinkError
from qpsfly.frames import GeoPoint, LocalFrame, ned_to_enu
from qpsfly.mavlink.action import ActionClient, ActionError, CommandResult, mode_name
from qpsfly.mavlink.link import LinkConnectionError, MavlinkLink
from qpsfly.mavlink.mission import MissionClient
from qpsfly.mavlink.mission_codec import (
    MissionCodecError,
    MissionItem,
    decode_route,
    plan_to_items,
    read_qgc_plan,
    read_wpl,
)
from qpsfly.mavlink.telemetry import MissionState, Telemetry
from qpsfly.plan import Plan, load_plan

__all__ = [
    "FlyError",
    "FlyMode",
    "FlyResult",
    "FlyStatus",
    "MissionSource",
    "fly",
    "load_mission_source",
]

MAV_MODE_FLAG_SAFETY_ARMED = 128


class FlyError(LinkError):
    """The flight cannot be started (bad input, vehicle refuses, link gone)."""


class FlyMode(Enum):
    AUTO = "auto"
    OFFBOARD = "offboard"


class FlyStatus(Enum):
    COMPLETED = "completed"
    FAILED = "failed"
    TIMEOUT = "timeout"

    @property
    def exit_code(self) -> int:
        return 0 if self is FlyStatus.COMPLETED else 1


@dataclass(frozen=True)
class FlyResult:
    """The outcome of one ``fly``.

    Attributes
    ----------
    status : FlyStatus
    mode : FlyMode
    reached_seqs : tuple of int
        Mission seqs (AUTO) or waypoint indices (OFFBOARD) reached, in order.
    n_waypoints : int
        Waypoints to reach (excluding home / the start).
    vehicle_time_s : float
        Vehicle seconds from the start command to the end.
    wall_s : float
    max_tracking_error_m : float
        Largest |position - reference| seen in telemetry (NaN if never measurable).
    n_tracking_samples : int
    goal_distance_m : float
        Distance from the last reported position to the goal (NaN if unknown).
    message : str
        One line for the user.
    status_texts : tuple of str
        STATUSTEXTs received during the flight.
    """

    status: FlyStatus
    mode: FlyMode
    reached_seqs: tuple[int, ...]
    n_waypoints: int
    vehicle_time_s: float
    wall_s: float
    max_tracking_error_m: float
    n_tracking_samples: int
    goal_distance_m: float
    message: str
    status_texts: tuple[str, ...] = ()

    @property
    def exit_code(self) -> int:
        return self.status.exit_code


@dataclass(frozen=True)
class MissionSource:
    """What a mission file gave: the items to upload and, when timed, the Plan."""

    path: Path
    items: tuple[MissionItem, ...]
    plan: Plan | None


def load_mission_source(path: str | Path, *, acceptance_radius_m: float = 0.35) -> MissionSource:
    """Read plan.json, a QGC WPL 110 file (.waypoints/.txt) or a QGC .plan.

    For WPL/.plan files a Plan (origin = home) is rebuilt from the recovered leg durations
    when every leg has one; otherwise ``plan`` is None (AUTO still works, OFFBOARD does not).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".json":
        plan = load_plan(path)
        return MissionSource(path, tuple(plan_to_items(plan,
                                                       acceptance_radius_m=acceptance_radius_m)),
                             plan)
    if suffix == ".plan":
        items = read_qgc_plan(path)
    elif suffix in (".waypoints", ".txt", ".wpl", ".mission"):
        items = read_wpl(path)
    else:
        raise MissionCodecError(
            f"{path}: unknown mission file type {suffix!r} (use .json, .waypoints or .plan)")
    return MissionSource(path, tuple(items), _plan_from_items(items))


def _plan_from_items(items: Sequence[MissionItem]) -> Plan | None:
    route = decode_route(items)
    if (route.n_waypoints == 0 or not np.all(np.isfinite(route.home_geo))
            or any(d is None or d <= 0 for d in route.leg_durations_s)):
        return None
    home = GeoPoint(float(route.home_geo[0]), float(route.home_geo[1]), 0.0)
    frame = LocalFrame(home)
    geo = np.vstack([route.home_geo[None, :], route.positions_geo])
    x, y, z = frame.geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2])
    t = np.concatenate([[0.0], np.cumsum(route.leg_durations_s)])
    try:
        return Plan(origin=home, positions_enu=np.stack([x, y, z], axis=1), arrival_times_s=t)
    except LinkError:
        return None
    except Exception:  # noqa: BLE001  a degenerate route (e.g. repeated points) has no Plan
        return None


# -- log bridge ---------------------------------------------------------------------------


class _LogBridge:
    """Feeds a FlightLog with the link's traffic and the flight's events, in vehicle time."""

    def __init__(self, log: Any, link: MavlinkLink) -> None:
        self.log = log
        self.link = link
        link.add_listener(self._on_message)

    def t_ns(self) -> int:
        return self.link.vehicle_time_ns

    def _on_message(self, direction: str, msg: Any) -> None:
        self.log.mavlink(self.t_ns(), direction, msg)
        if direction == "in" and msg.get_type() == "STATUSTEXT":
            self.log.text(self.t_ns(), _severity_level(msg.severity), str(msg.text))

    def event(self, event: str, **kw: Any) -> None:
        self.log.event(self.t_ns(), event, **kw)

    def close(self) -> None:
        self.link.remove_listener(self._on_message)


def _severity_level(severity: int) -> str:
    if severity <= 2:
        return "fatal"
    if severity <= 3:
        return "error"
    if severity <= 4:
        return "warning"
    if severity <= 6:
        return "info"
    return "debug"


# -- tracking from telemetry -------------------------------------------------------------


@dataclass
class _Tracking:
    """Pairs positions with references of the same vehicle time (runs in the reader thread)."""

    targets: dict[int, np.ndarray] = field(default_factory=dict)
    max_error_m: float = 0.0
    n: int = 0
    active: bool = False
    reference: Any = None  # (callable t_ms -> NED reference) in OFFBOARD
    last_position_ned: np.ndarray | None = None

    def on_message(self, direction: str, msg: Any) -> None:
        if direction != "in":
            return
        mtype = msg.get_type()
        if mtype == "POSITION_TARGET_LOCAL_NED" and self.reference is None:
            self.targets[int(msg.time_boot_ms)] = np.array([msg.x, msg.y, msg.z])
            if len(self.targets) > 64:
                self.targets.pop(next(iter(self.targets)))
        elif mtype == "LOCAL_POSITION_NED":
            pos = np.array([msg.x, msg.y, msg.z])
            self.last_position_ned = pos
            if not self.active:
                return
            if self.reference is not None:
                ref = self.reference(int(msg.time_boot_ms))
            else:
                ref = self.targets.get(int(msg.time_boot_ms))
            if ref is None:
                return
            err = float(np.linalg.norm(pos - ref))
            self.n += 1
            self.max_error_m = max(self.max_error_m, err)

    @property
    def result(self) -> float:
        return self.max_error_m if self.n else math.nan


# -- the flight ---------------------------------------------------------------------------


def fly(
    link: MavlinkLink,
    source: MissionSource | Plan,
    *,
    mode: FlyMode = FlyMode.AUTO,
    timeout_s: float | None = None,
    log: Any | None = None,
    progress: bool = True,
    rate_hz: float = 50.0,
) -> FlyResult:
    """Fly a plan on the connected vehicle and wait for the outcome.

    Parameters
    ----------
    link : MavlinkLink
        Connected (the vehicle's heartbeat seen).
    source : MissionSource or Plan
    mode : FlyMode
    timeout_s : float, optional
        Wall seconds for the whole flight; default 2x the plan's duration + 60 s.
    log : qpsfly.telemetry.FlightLog, optional
        Receives all MAVLink traffic, STATUSTEXTs and mission events.
    progress : bool
        Show a progress bar on stderr.
    rate_hz : float
        OFFBOARD setpoint rate in vehicle time.
    """
    if isinstance(source, Plan):
        source = MissionSource(Path("<plan>"), tuple(plan_to_items(source)), source)
    route = decode_route(source.items)
    if route.n_waypoints == 0:
        raise FlyError(f"{source.path}: the mission has no waypoints to fly")
    if mode is FlyMode.OFFBOARD and source.plan is None:
        raise FlyError(f"{source.path}: offboard needs a timed plan (every leg with a speed)")
    total_s = (source.plan.total_time_s if source.plan is not None
               else sum(d or 10.0 for d in route.leg_durations_s))
    if timeout_s is None:
        timeout_s = 2.0 * total_s + 60.0
    wall0 = time.monotonic()
    bridge = _LogBridge(log, link) if log is not None else None
    tracking = _Tracking()
    link.add_listener(tracking.on_message)
    texts: list[str] = []

    def on_text(direction: str, msg: Any) -> None:
        if direction == "in" and msg.get_type() == "STATUSTEXT":
            texts.append(str(msg.text))

    link.add_listener(on_text)
    try:
        if mode is FlyMode.AUTO:
            outcome = _fly_auto(link, source, route, timeout_s, bridge, tracking, progress)
        else:
            outcome = _fly_offboard(link, source, route, timeout_s, bridge, tracking, progress,
                                    rate_hz)
    finally:
        link.remove_listener(tracking.on_message)
        link.remove_listener(on_text)
        if bridge is not None:
            bridge.close()
    status, reached, n_wp, t_start_ms, message, goal_enu, shift = outcome
    goal_distance = math.nan
    if tracking.last_position_ned is not None and goal_enu is not None and shift is not None:
        pos_enu = ned_to_enu(tracking.last_position_ned, 0.0) + shift
        goal_distance = float(np.linalg.norm(pos_enu - goal_enu))
    t_end_ms = link.vehicle_time_ms or 0
    return FlyResult(
        status=status,
        mode=mode,
        reached_seqs=tuple(reached),
        n_waypoints=n_wp,
        vehicle_time_s=max(0, t_end_ms - (t_start_ms or t_end_ms)) / 1000.0,
        wall_s=time.monotonic() - wall0,
        max_tracking_error_m=tracking.result,
        n_tracking_samples=tracking.n,
        goal_distance_m=goal_distance,
        message=message,
        status_texts=tuple(texts),
    )


def _check_link(link: MavlinkLink) -> None:
    if link.seconds_since_heartbeat() > 3.0:
        raise LinkConnectionError(
            f"vehicle heartbeat lost ({link.seconds_since_heartbeat():.1f} s without one)")


def _arm(actions: ActionClient, telemetry: Telemetry, timeout_s: float = 10.0) -> None:
    """Arm, retrying while the vehicle says 'temporarily rejected' (not ready yet)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            actions.arm()
        except ActionError as exc:
            if exc.result is CommandResult.TEMPORARILY_REJECTED and time.monotonic() < deadline:
                time.sleep(0.2)
                continue
            raise FlyError(f"vehicle refused to arm: {exc}") from None
        break
    telemetry.wait_until(lambda: bool((s := telemetry.status()) and s.armed), 5.0,
                         "the vehicle to report armed")


def _set_mode(actions: ActionClient, telemetry: Telemetry, name: str) -> None:
    try:
        actions.set_mode(name)
    except ActionError as exc:
        raise FlyError(f"vehicle refused mode {name}: {exc}") from None
    telemetry.wait_until(lambda: bool((s := telemetry.status()) and s.mode == name), 5.0,
                         f"the vehicle to report mode {name}")


def _progress_bar(total: int, enabled: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, file=sys.stderr, disable=not enabled, unit="wp", desc=desc,
                leave=True, dynamic_ncols=True)


def _plan_log_payload(plan: Plan | None, route, start_ns: int) -> dict:
    if plan is not None:
        wps = [{"seq": int(i), "x": float(p[0]), "y": float(p[1]), "z": float(p[2]),
                "t": float(t)}
               for i, (p, t) in enumerate(zip(plan.positions_enu, plan.arrival_times_s))]
        return {"waypoints": wps, "leg_durations_s": [float(d) for d in plan.durations_s],
                "parameters": dict(plan.parameters), "mission_start_ns": int(start_ns)}
    return {"waypoints": [], "leg_durations_s": [d for d in route.leg_durations_s
                                                 if d is not None],
            "mission_start_ns": int(start_ns)}


def _fly_auto(link, source, route, timeout_s, bridge, tracking, progress):
    actions = ActionClient(link)
    telemetry = Telemetry(link)
    missions = MissionClient(link)
    report = missions.upload(source.items)
    if bridge is not None:
        bridge.event("mission_uploaded", text=f"{report.n_items} items")
    nav_seqs = list(route.seqs)
    last_seq = nav_seqs[-1]
    frame = LocalFrame(source.plan.origin) if source.plan is not None else None
    goal_enu = None
    shift = None
    if frame is not None:
        from qpsfly.mavlink.offboard import ned_alignment

        goal_enu = source.plan.positions_enu[-1]
        shift = ned_alignment(link, frame)
    deadline = time.monotonic() + timeout_s
    with link.subscribe("MISSION_ITEM_REACHED", "MISSION_CURRENT", "HEARTBEAT") as sub:
        _arm(actions, telemetry)
        if bridge is not None:
            bridge.event("armed")
        _set_mode(actions, telemetry, "AUTO")
        if bridge is not None:
            bridge.event("mode", mode="AUTO")
        t_start_ms = link.vehicle_time_ms
        time.sleep(0.1)
        prog = telemetry.mission_progress()
        if prog is None or prog.state is not MissionState.ACTIVE:
            try:
                actions.mission_start()
            except ActionError:
                pass  # vehicles that start on the mode change may refuse a second start
        start_ns = link.vehicle_time_ns
        if bridge is not None:
            bridge.event("mission_start", mode="AUTO")
            bridge.log.plan(start_ns, _plan_log_payload(source.plan, route, start_ns))
        tracking.active = True
        reached: list[int] = []
        seen_active = False
        left_auto_at: float | None = None
        status, message = FlyStatus.TIMEOUT, f"no completion within {timeout_s:g} s"
        bar = _progress_bar(len(nav_seqs), progress, "AUTO")
        try:
            while time.monotonic() < deadline:
                msg = sub.get(0.1)
                _check_link(link)
                if msg is not None:
                    mtype = msg.get_type()
                    if mtype == "MISSION_ITEM_REACHED" and msg.seq in nav_seqs \
                            and msg.seq not in reached:
                        reached.append(int(msg.seq))
                        bar.update(1)
                        if bridge is not None:
                            bridge.event("waypoint_reached", seq=int(msg.seq))
                    elif mtype == "MISSION_CURRENT":
                        state = int(getattr(msg, "mission_state", 0) or 0)
                        seen_active |= state == MissionState.ACTIVE.value
                        if state == MissionState.COMPLETE.value and (seen_active or reached):
                            if last_seq not in reached:
                                reached.append(last_seq)
                                bar.update(1)
                            status, message = FlyStatus.COMPLETED, "mission complete"
                    elif mtype == "HEARTBEAT" and msg.get_srcComponent() == \
                            link.target_component:
                        if not msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
                            status = FlyStatus.FAILED
                            message = "vehicle disarmed before completing the mission"
                            break
                        if mode_name(msg.custom_mode) != "AUTO" and left_auto_at is None:
                            left_auto_at = time.monotonic()
                if last_seq in reached:
                    status, message = FlyStatus.COMPLETED, "mission complete"
                if status is FlyStatus.COMPLETED:
                    break
                if left_auto_at is not None and time.monotonic() - left_auto_at > 1.0:
                    st = telemetry.status()
                    status = FlyStatus.FAILED
                    message = f"vehicle left AUTO (now {st.mode if st else '?'})"
                    break
        finally:
            bar.close()
        tracking.active = False
        if bridge is not None:
            if status is FlyStatus.COMPLETED:
                bridge.event("mission_complete")
            else:
                bridge.event("failsafe", text=message)
    return status, reached, len(nav_seqs), t_start_ms, message, goal_enu, shift


def _fly_offboard(link, source, route, timeout_s, bridge, tracking, progress, rate_hz):
    from qpsfly.dynamics.trajectory import PiecewisePolynomial
    from qpsfly.frames import enu_to_ned
    from qpsfly.mavlink.offboard import OffboardError, OffboardStreamer, ned_alignment

    plan = source.plan
    frame = LocalFrame(plan.origin)
    actions = ActionClient(link)
    telemetry = Telemetry(link)
    shift = ned_alignment(link, frame)
    telemetry.wait_message("LOCAL_POSITION_NED", 5.0)
    pos_enu = ned_to_enu(telemetry.local_position().position_ned_m, 0.0) + shift
    start_error = float(np.linalg.norm(pos_enu - plan.positions_enu[0]))
    if start_error > 2.0:
        raise FlyError(f"vehicle is {start_error:.1f} m from the plan's start; "
                       "offboard starts from the first waypoint")
    trajectory = PiecewisePolynomial.from_waypoints(plan.positions_enu, plan.arrival_times_s)
    streamer = OffboardStreamer(link, trajectory, shift, rate_hz=rate_hz)
    streamer.prime()
    _arm(actions, telemetry)
    if bridge is not None:
        bridge.event("armed")
    _set_mode(actions, telemetry, "GUIDED")
    if bridge is not None:
        bridge.event("mode", mode="GUIDED")
    t_start_ms = link.vehicle_time_ms
    n_wp = plan.n_waypoints - 1
    reached: list[int] = []
    t0_box: list[int] = []

    def reference_ned(t_ms: int):
        if not t0_box:
            return None
        return enu_to_ned(trajectory.evaluate((t_ms - t0_box[0]) / 1000.0)[0] - shift)

    tracking.reference = reference_ned
    failure: list[str] = []
    stop = threading.Event()
    deadline = time.monotonic() + timeout_s
    bar = _progress_bar(n_wp, progress, "OFFBOARD")

    def on_setpoint(t_rel_s: float) -> None:
        if not t0_box:
            t0_box.append(streamer.setpoint_times_ms[0])
            tracking.active = True
            start_ns = t0_box[0] * 1_000_000
            if bridge is not None:
                bridge.event("mission_start", mode="GUIDED")
                bridge.log.plan(start_ns, _plan_log_payload(plan, None, start_ns))
        while len(reached) < n_wp and t_rel_s >= plan.arrival_times_s[len(reached) + 1]:
            reached.append(len(reached) + 1)
            bar.update(1)
            if bridge is not None:
                bridge.event("waypoint_reached", seq=reached[-1])
        st = telemetry.status()
        if st is not None and (not st.armed or st.mode != "GUIDED"):
            failure.append(f"vehicle left GUIDED (now {st.mode}, "
                           f"{'armed' if st.armed else 'disarmed'})")
            stop.set()
        if time.monotonic() > deadline:
            failure.append(f"no completion within {timeout_s:g} s")
            stop.set()
        try:
            _check_link(link)
        except LinkConnectionError as exc:
            failure.append(str(exc))
            stop.set()

    try:
        streamer.run(stop, on_setpoint)
    except OffboardError as exc:
        failure.append(str(exc))
    finally:
        bar.close()
        tracking.active = False
    goal = plan.positions_enu[-1]
    if not failure:
        try:
            _set_mode(actions, telemetry, "LOITER")
        except LinkError:
            pass
        pos = telemetry.local_position()
        dist = float(np.linalg.norm(ned_to_enu(pos.position_ned_m, 0.0) + shift - goal))
        radius = route.acceptance_radius_m[-1] or 0.35
        status = FlyStatus.COMPLETED if dist <= radius else FlyStatus.FAILED
        message = ("goal reached" if status is FlyStatus.COMPLETED
                   else f"stream done but vehicle {dist:.2f} m from the goal")
    else:
        status = FlyStatus.TIMEOUT if "no completion" in failure[0] else FlyStatus.FAILED
        message = failure[0]
    if bridge is not None:
        bridge.event("mission_complete" if status is FlyStatus.COMPLETED else "failsafe",
                     text=message)
    return status, reached, n_wp, t_start_ms, message, goal, shift

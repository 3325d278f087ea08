"""``qpsfly fly``: upload a plan, arm, start, follow progress, report the outcome.

AUTO: upload the mission (:func:`~qpsfly.protocol.mission_items.plan_to_items`), arm,
DO_SET_MODE AUTO, MISSION_START when the mission is not already active, then follow
MISSION_ITEM_REACHED / MISSION_CURRENT until the last NAV item is reached or mission_state is
COMPLETE. OFFBOARD: align frames, arm, DO_SET_MODE GUIDED, stream the plan's certified
reference (:meth:`qpsfly.plan.Plan.reference`: sigma_3 legs, or the non-stop minimum-snap
curve) answer-driven by the vehicle clock from the first clock report after the mode
change (:mod:`.offboard`), then LOITER.

The outcome is a :class:`FlyResult`: COMPLETED (exit 0), FAILED or TIMEOUT (exit 1); a lost
or refused link raises a :class:`~qpsfly.errors.LinkError` (exit 2). Tracking error is
measured from telemetry: in AUTO between POSITION_TARGET_LOCAL_NED (the vehicle's active
reference) and LOCAL_POSITION_NED of the same ``time_boot_ms``; in OFFBOARD between
LOCAL_POSITION_NED and the streamed reference at that vehicle time (the vehicle applies each
setpoint at its stamp, so that is the reference it flew).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from qpsfly.app.progress import Progress, WaypointProgress
from qpsfly.errors import LinkError
from qpsfly.formats.plan_json import read_plan
from qpsfly.formats.qgc_plan import load_qgc_plan
from qpsfly.formats.wpl import read_wpl
from qpsfly.frames import GeoPoint, LocalFrame, enu_to_ned, ned_to_enu
from qpsfly.mavlink.action import ActionClient, ActionError, CommandResult, mode_name
from qpsfly.mavlink.link import LinkConnectionError, MavlinkLink
from qpsfly.mavlink.mission import MissionClient, MissionResult, MissionTransferError
from qpsfly.mavlink.telemetry import MissionState, Telemetry
from qpsfly.plan import Plan
from qpsfly.protocol.fence import (
    MAV_MISSION_TYPE_FENCE,
    MAV_MISSION_TYPE_RALLY,
    Fence,
    RallyPoint,
    fence_to_items,
    items_to_fence,
    items_to_rally,
    rally_to_items,
)
from qpsfly.protocol.mission_items import (
    MissionCodecError,
    MissionItem,
    decode_route,
    plan_to_items,
)
from qpsfly.telemetry.records import MissionPlanRecord, mission_plan_record

__all__ = [
    "FlyError",
    "FlyMode",
    "FlyResult",
    "FlyStatus",
    "LogRecorder",
    "MissionSource",
    "download_fence_and_rally",
    "fly",
    "geofence_items",
    "load_mission_source",
    "upload_fence_and_rally",
]

MAV_MODE_FLAG_SAFETY_ARMED = 128
#: Default wall seconds without a vehicle HEARTBEAT before a flight is given up: five
#: missed 1 Hz beats, the vehicle's own GCS-loss failsafe default.
HEARTBEAT_TIMEOUT_S = 5.0
#: ATTITUDE and LOCAL_POSITION_NED: the vehicle-clock reports the offboard stream paces by.
CLOCK_STREAM_IDS = (30, 32)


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
    max_path_deviation_m : float
        Largest distance of a reported position from the planned polyline (NaN if none).
    n_deviation_samples : int
        Position reports it was measured over (at ``--speedup max`` the vehicle's streams
        are capped at 50 Hz of wall time, so a fast flight yields only a few).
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
    max_path_deviation_m: float
    goal_distance_m: float
    message: str
    status_texts: tuple[str, ...] = ()
    n_deviation_samples: int = 0

    @property
    def exit_code(self) -> int:
        return self.status.exit_code


@dataclass(frozen=True)
class MissionSource:
    """What a mission file gave: the items to upload and, when timed, the Plan.

    ``fence`` and ``rally`` are None for files that cannot hold them (plan.json, WPL): the
    vehicle's own are then left alone. A .plan always defines both (empty = none), and
    uploading it replaces the vehicle's, as QGroundControl does.
    """

    path: Path
    items: tuple[MissionItem, ...]
    plan: Plan | None
    fence: Fence | None = None
    rally: tuple[RallyPoint, ...] | None = None


def load_mission_source(path: str | Path, *, acceptance_radius_m: float = 0.35) -> MissionSource:
    """Read plan.json, a QGC WPL 110 file (.waypoints/.txt) or a QGC .plan.

    For WPL/.plan files a Plan (origin = home) is rebuilt from the recovered leg durations
    when every leg has one; otherwise ``plan`` is None (AUTO still works, OFFBOARD does not).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".json":
        plan = read_plan(path)
        return MissionSource(path, tuple(plan_to_items(plan,
                                                       acceptance_radius_m=acceptance_radius_m)),
                             plan)
    if suffix == ".plan":
        doc = load_qgc_plan(path)
        return MissionSource(path, doc.items, _plan_from_items(doc.items), doc.fence, doc.rally)
    if suffix in (".waypoints", ".txt", ".wpl", ".mission"):
        items = read_wpl(path)
    else:
        raise MissionCodecError(
            f"{path}: unknown mission file type {suffix!r} (use .json, .waypoints or .plan)")
    return MissionSource(path, tuple(items), _plan_from_items(items))


def _plan_from_items(items: Sequence[MissionItem]) -> Plan | None:
    try:
        route = decode_route(items)
    except MissionCodecError:
        # e.g. a terrain-frame waypoint: no timed Plan, but the items still go to the
        # vehicle, which is the one to accept or refuse them
        return None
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


# -- geofence and rally points -----------------------------------------------------------


def geofence_items(source: MissionSource) -> list[tuple[int, list[MissionItem]]]:
    """(mission_type, items) for the source's fence and rally points, fence first.

    Empty for files without them; an empty list for a .plan without a fence (uploading it
    clears the vehicle's, as QGC does). Encoding them here, before anything is sent, lets a
    fence that cannot travel (a ceiling) be refused before the mission is uploaded.
    """
    out: list[tuple[int, list[MissionItem]]] = []
    if source.fence is not None:
        try:
            out.append((MAV_MISSION_TYPE_FENCE, fence_to_items(source.fence)))
        except MissionCodecError as exc:
            raise MissionCodecError(f"{source.path}: {exc}") from None
    if source.rally is not None:
        out.append((MAV_MISSION_TYPE_RALLY, rally_to_items(source.rally)))
    return out


def upload_fence_and_rally(client: MissionClient,
                           typed_items: list[tuple[int, list[MissionItem]]]) -> dict[str, int]:
    """Upload each (mission_type, items) of :func:`geofence_items`; item counts by name."""
    names = {MAV_MISSION_TYPE_FENCE: "fence", MAV_MISSION_TYPE_RALLY: "rally"}
    counts = {}
    for mission_type, items in typed_items:
        try:
            client.upload(items, mission_type=mission_type)
        except MissionTransferError as exc:
            raise MissionTransferError(f"{names[mission_type]} upload: {exc}",
                                       exc.result) from None
        counts[names[mission_type]] = len(items)
    return counts


def download_fence_and_rally(client: MissionClient, *, home_alt_m: float | None = None
                             ) -> tuple[Fence, tuple[RallyPoint, ...]]:
    """Download the vehicle's fence and rally points (a vehicle answering UNSUPPORTED for a
    type keeps none of it). Items that are no fence / rally data are refused, not dropped."""
    fence_items: tuple[MissionItem, ...] = ()
    rally_items: tuple[MissionItem, ...] = ()
    for mission_type in (MAV_MISSION_TYPE_FENCE, MAV_MISSION_TYPE_RALLY):
        try:
            got = client.download(mission_type=mission_type).items
        except MissionTransferError as exc:
            if exc.result is not MissionResult.UNSUPPORTED:
                raise
            got = ()
        if mission_type == MAV_MISSION_TYPE_FENCE:
            fence_items = got
        else:
            rally_items = got
    return (items_to_fence(fence_items, home_alt_m=home_alt_m),
            items_to_rally(rally_items, home_alt_m=home_alt_m))


# -- log bridge ---------------------------------------------------------------------------


class LogRecorder:
    """Feeds a FlightLog with a link's traffic (from construction on) and flight events.

    Every message in and out goes to /mavlink/<in|out>/<NAME>, STATUSTEXTs also to /log; all
    stamped with the vehicle's clock (:attr:`MavlinkLink.vehicle_time_ns`, 0 before the
    first clock message), so ground and vehicle logs share one time base.
    """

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


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from ``p`` (3,) to the polyline through ``a[k] -> b[k]`` (K, 3)."""
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    u = np.clip(np.einsum("ij,ij->i", p - a, ab) / denom, 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + u[:, None] * ab - p, axis=1)))


@dataclass
class _Tracking:
    """Measures the flight from telemetry (runs in the link's reader thread).

    * tracking error: |position - reference| at the same vehicle time, the reference being
      the streamed trajectory (OFFBOARD) or POSITION_TARGET_LOCAL_NED echoes (when sent);
    * path deviation: distance from each position to the planned polyline (time-free, a
      lower bound of the tracking error; available in AUTO too).
    """

    targets: dict[int, np.ndarray] = field(default_factory=dict)
    max_error_m: float = 0.0
    n: int = 0
    max_deviation_m: float = 0.0
    n_deviation: int = 0
    active: bool = False
    reference: Any = None  # (callable t_ms -> NED reference) in OFFBOARD
    path_ned: np.ndarray | None = None  # (N, 3) planned waypoints in the vehicle's NED
    last_position_ned: np.ndarray | None = None
    positions_seen: int = 0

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
            self.positions_seen += 1
            if not self.active:
                return
            if self.path_ned is not None and len(self.path_ned) >= 2:
                dev = _segment_distance(pos, self.path_ned[:-1], self.path_ned[1:])
                self.n_deviation += 1
                self.max_deviation_m = max(self.max_deviation_m, dev)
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

    @property
    def deviation(self) -> float:
        return self.max_deviation_m if self.n_deviation else math.nan

    def fresh_position(self, timeout_s: float = 2.0) -> np.ndarray | None:
        """The next LOCAL_POSITION_NED after now (the last one may predate the arrival)."""
        seen = self.positions_seen
        deadline = time.monotonic() + timeout_s
        while self.positions_seen == seen and time.monotonic() < deadline:
            time.sleep(0.005)
        return self.last_position_ned


# -- the flight ---------------------------------------------------------------------------


def fly(
    link: MavlinkLink,
    source: MissionSource | Plan,
    *,
    mode: FlyMode = FlyMode.AUTO,
    timeout_s: float | None = None,
    log: Any | None = None,
    recorder: LogRecorder | None = None,
    progress: bool = True,
    rate_hz: float = 50.0,
    heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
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
        Receives all MAVLink traffic of the flight, STATUSTEXTs and mission events.
    recorder : LogRecorder, optional
        Instead of ``log``: a recorder already attached to the link (to log the connection
        phase too); it is left attached.
    progress : bool
        Show the waypoints reached on stderr (:mod:`qpsfly.app.progress`).
    rate_hz : float
        OFFBOARD setpoint rate in vehicle time.
    heartbeat_timeout_s : float
        Wall seconds without the vehicle's HEARTBEAT (1 Hz of wall time) or any other
        message of it before the flight is given up with :class:`LinkConnectionError`.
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
    _wait_telemetry(link, 20.0)
    own_bridge = recorder is None and log is not None
    bridge = recorder if recorder is not None else (
        LogRecorder(log, link) if log is not None else None)
    tracking = _Tracking()
    link.add_listener(tracking.on_message)
    texts: list[str] = []

    def on_text(direction: str, msg: Any) -> None:
        if direction == "in" and msg.get_type() == "STATUSTEXT":
            texts.append(str(msg.text))

    link.add_listener(on_text)
    try:
        if mode is FlyMode.AUTO:
            outcome = _fly_auto(link, source, route, timeout_s, bridge, tracking, progress,
                                heartbeat_timeout_s)
        else:
            outcome = _fly_offboard(link, source, route, timeout_s, bridge, tracking, progress,
                                    rate_hz, heartbeat_timeout_s)
        status, reached, n_wp, t_start_ms, message, goal_enu, shift = outcome
        t_end_ms = link.vehicle_time_ms or 0
        goal_distance = math.nan
        if goal_enu is not None and shift is not None:
            last_ned = tracking.fresh_position()
            if last_ned is not None:
                pos_enu = ned_to_enu(last_ned, 0.0) + shift
                goal_distance = float(np.linalg.norm(pos_enu - goal_enu))
    finally:
        link.remove_listener(tracking.on_message)
        link.remove_listener(on_text)
        if own_bridge:
            bridge.close()
    return FlyResult(
        status=status,
        mode=mode,
        reached_seqs=tuple(reached),
        n_waypoints=n_wp,
        vehicle_time_s=max(0, t_end_ms - (t_start_ms or t_end_ms)) / 1000.0,
        wall_s=time.monotonic() - wall0,
        max_tracking_error_m=tracking.result,
        n_tracking_samples=tracking.n,
        max_path_deviation_m=tracking.deviation,
        n_deviation_samples=tracking.n_deviation,
        goal_distance_m=goal_distance,
        message=message,
        status_texts=tuple(texts),
    )


def _wait_telemetry(link: MavlinkLink, timeout_s: float) -> None:
    """Wait until the vehicle streams its position (a vehicle still starting up sends
    heartbeats before its simulation runs)."""
    tel = Telemetry(link)
    try:
        tel.wait_until(lambda: link.latest("LOCAL_POSITION_NED") is not None
                       and link.latest("GLOBAL_POSITION_INT") is not None,
                       timeout_s, "LOCAL_POSITION_NED and GLOBAL_POSITION_INT")
    except LinkError as exc:
        raise FlyError(f"vehicle sends no position telemetry: {exc}") from None


def _check_link(link: MavlinkLink, heartbeat_timeout_s: float) -> None:
    """The link is lost when neither a HEARTBEAT nor any other message of the vehicle came
    for ``heartbeat_timeout_s`` (a lossy link can drop five heartbeats in a row while its
    telemetry still arrives)."""
    quiet = link.seconds_since_vehicle_message()  # a heartbeat is a message too
    if quiet > heartbeat_timeout_s:
        raise LinkConnectionError(
            f"vehicle heartbeat lost ({quiet:.1f} s without one or any other message)")


def _arm(actions: ActionClient, timeout_s: float = 10.0) -> None:
    """Arm, retrying while the vehicle says 'temporarily rejected' (not ready yet).

    The COMMAND_ACK is the confirmation: HEARTBEAT comes at 1 Hz of wall time, and at a
    large speed-up a whole mission can be over before the next one.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            actions.arm()
        except ActionError as exc:
            if exc.result is CommandResult.TEMPORARILY_REJECTED and time.monotonic() < deadline:
                time.sleep(0.2)
                continue
            raise FlyError(f"vehicle refused to arm: {exc}") from None
        return


def _set_mode(actions: ActionClient, name: str) -> None:
    """DO_SET_MODE, confirmed by its COMMAND_ACK (see :func:`_arm`)."""
    try:
        actions.set_mode(name)
    except ActionError as exc:
        raise FlyError(f"vehicle refused mode {name}: {exc}") from None


def _start_mission_if_needed(actions: ActionClient, telemetry: Telemetry) -> None:
    """MISSION_START only when the mode change did not start the mission already.

    A second start of a running (or, at a large speed-up, finished) mission would restart
    it, so look at the vehicle's mission_state first.
    """
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:
        prog = telemetry.mission_progress()
        if prog is not None and prog.state in (MissionState.ACTIVE, MissionState.COMPLETE,
                                               MissionState.PAUSED):
            return
        time.sleep(0.02)
    try:
        actions.mission_start()
    except ActionError:
        pass  # refused: the mode change is what starts missions on this vehicle


def _progress_bar(total: int, enabled: bool, desc: str) -> WaypointProgress:
    """Waypoints reached, on stderr (:mod:`qpsfly.app.progress`; silent when disabled)."""
    return WaypointProgress(total, desc, Progress(quiet=not enabled))


def _plan_log_record(plan: Plan | None, route, start_ns: int) -> MissionPlanRecord | None:
    """/mission/plan of this flight; ``seq`` is the mission seq (home 0, then the NAV
    items) when the route matches the plan, else the waypoint index (OFFBOARD). None
    without a plan (a .waypoints / .plan file has no timed ENU waypoints to log)."""
    if plan is None:
        return None
    seqs = list(range(plan.n_waypoints))
    if route is not None and route.n_waypoints == plan.n_waypoints - 1:
        seqs = [0, *route.seqs]
    return mission_plan_record(seqs, plan.positions_enu, plan.arrival_times_s,
                               plan.durations_s, plan.parameters, start_ns)


def _fly_auto(link, source, route, timeout_s, bridge, tracking, progress, heartbeat_timeout_s):
    actions = ActionClient(link)
    telemetry = Telemetry(link)
    missions = MissionClient(link)
    extra = geofence_items(source)
    report = missions.upload_when_free(source.items)
    upload_fence_and_rally(missions, extra)
    if bridge is not None:
        bridge.event("mission_uploaded", text=f"{report.n_items} items")
    nav_seqs = list(route.mission_seqs)
    last_seq = nav_seqs[-1]
    frame = LocalFrame(source.plan.origin) if source.plan is not None else None
    goal_enu = None
    shift = None
    if frame is not None:
        from qpsfly.mavlink.offboard import ned_alignment

        goal_enu = source.plan.positions_enu[-1]
        shift = ned_alignment(link, frame)
        tracking.path_ned = enu_to_ned(source.plan.positions_enu - shift)
    deadline = time.monotonic() + timeout_s
    with link.subscribe("MISSION_ITEM_REACHED", "MISSION_CURRENT") as sub:
        _arm(actions)
        if bridge is not None:
            bridge.event("armed")
        _set_mode(actions, "AUTO")
        # heartbeats from now on say whether the vehicle stays in AUTO
        heartbeats = link.subscribe("HEARTBEAT")
        if bridge is not None:
            bridge.event("mode", mode="AUTO")
        t_start_ms = link.vehicle_time_ms
        _start_mission_if_needed(actions, telemetry)
        start_ns = link.vehicle_time_ns
        if bridge is not None:
            bridge.event("mission_start", mode="AUTO")
            record = _plan_log_record(source.plan, route, start_ns)
            if record is not None:
                bridge.log.plan(start_ns, record)
        tracking.active = True
        reached: list[int] = []
        seen_active = False
        disarmed = False
        left_auto_at: float | None = None
        grace_until: float | None = None
        status, message = FlyStatus.TIMEOUT, f"no completion within {timeout_s:g} s"
        bar = _progress_bar(len(nav_seqs), progress, "AUTO")
        try:
            while time.monotonic() < deadline:
                msg = sub.get(0.1)
                _check_link(link, heartbeat_timeout_s)
                for hb in heartbeats.drain():
                    if hb.get_srcComponent() != link.target_component:
                        continue
                    if not hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
                        disarmed = True
                    if mode_name(hb.custom_mode) != "AUTO" and left_auto_at is None:
                        left_auto_at = time.monotonic()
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
                if last_seq in reached:
                    status, message = FlyStatus.COMPLETED, "mission complete"
                if status is FlyStatus.COMPLETED:
                    break
                # a mode change or disarm reported by a heartbeat may race the last
                # MISSION_ITEM_REACHED, or a lossy link may have lost it (and the frames
                # that shared its datagram): wait for three of the 1 Hz MISSION_CURRENT
                # reports before calling it a failure
                if (disarmed or left_auto_at is not None) and grace_until is None:
                    grace_until = time.monotonic() + 3.0
                if grace_until is not None and time.monotonic() > grace_until:
                    st = telemetry.status()
                    status = FlyStatus.FAILED
                    message = ("vehicle disarmed before completing the mission" if disarmed
                               else f"vehicle left AUTO (now {st.mode if st else '?'})")
                    break
        finally:
            bar.close()
            heartbeats.close()
        tracking.active = False
        if bridge is not None:
            if status is FlyStatus.COMPLETED:
                bridge.event("mission_complete")
            else:
                bridge.event("failsafe", text=message)
    return status, reached, len(nav_seqs), t_start_ms, message, goal_enu, shift


def _fly_offboard(link, source, route, timeout_s, bridge, tracking, progress, rate_hz,
                  heartbeat_timeout_s):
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
    # the certified reference itself: sigma_3 legs, or the non-stop minimum-snap curve
    trajectory = plan.reference()
    # frequent clock reports keep the predicted vehicle time (the setpoints' stamps) close
    # to the vehicle's own: ask for position and attitude at the setpoint rate
    for msg_id in CLOCK_STREAM_IDS:
        try:
            actions.set_message_interval(msg_id, rate_hz)
        except ActionError:
            pass
    streamer = OffboardStreamer(link, trajectory, shift, rate_hz=rate_hz)
    _arm(actions)
    if bridge is not None:
        bridge.event("armed")
    # t = 0 of the stream: the vehicle's first clock report after it accepts GUIDED (a
    # lockstepped SITL waits there for the stream)
    streamer.expect_mode_change()
    try:
        _set_mode(actions, "GUIDED")
    except FlyError:
        streamer.close()
        raise
    heartbeats = link.subscribe("HEARTBEAT")  # from now on: does it stay armed in GUIDED?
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
    tracking.path_ned = enu_to_ned(plan.positions_enu - shift)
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
                bridge.log.plan(start_ns, _plan_log_record(plan, None, start_ns))
        while len(reached) < n_wp and t_rel_s >= plan.arrival_times_s[len(reached) + 1]:
            reached.append(len(reached) + 1)
            bar.update(1)
            if bridge is not None:
                bridge.event("waypoint_reached", seq=reached[-1])
        for hb in heartbeats.drain():
            armed = bool(hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            if hb.get_srcComponent() == link.target_component and (
                not armed or mode_name(hb.custom_mode) != "GUIDED"
            ):
                failure.append(f"vehicle left GUIDED (now {mode_name(hb.custom_mode)}, "
                               f"{'armed' if armed else 'disarmed'})")
                stop.set()
        if time.monotonic() > deadline:
            failure.append(f"no completion within {timeout_s:g} s")
            stop.set()
        try:
            _check_link(link, heartbeat_timeout_s)
        except LinkConnectionError as exc:
            failure.append(str(exc))
            stop.set()

    try:
        streamer.run(stop, on_setpoint)
    except OffboardError as exc:
        failure.append(str(exc))
    finally:
        bar.close()
        heartbeats.close()
        tracking.active = False
    goal = plan.positions_enu[-1]
    if not failure:
        # at once: a lockstepped vehicle waits at the end of the stream until this
        try:
            _set_mode(actions, "LOITER")
        except LinkError:
            pass
    for msg_id in CLOCK_STREAM_IDS:  # back to the vehicle's default rates
        try:
            actions.set_message_interval(msg_id, 0.0, default=True)
        except ActionError:
            pass
    if not failure:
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

"""The SITL vehicle's brain: modes, arming, commands, mission progress, failsafes.

Pure logic around the :class:`qpsfly.dynamics.Simulator` (no sockets, no wall clock of its
own: every call gets the wall time it should use). Messages to send accumulate in
:attr:`Vehicle.outbox`, things worth logging in :attr:`Vehicle.events`.

ArduCopter flavour: custom modes STABILIZE 0, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9.

Behaviour notes
---------------
* Starts disarmed in STABILIZE, landed at home (ground contact at home altitude).
* Arming is refused (COMMAND_ACK FAILED + STATUSTEXT "PreArm: ...") in RTL/LAND, in AUTO
  without a flyable mission, when not on the ground, or after a simulation fault until
  the vehicle is reset. Disarming in the air needs the force magic 21196.
* AUTO (armed): the sigma_3 route from :func:`qpsfly.protocol.mission_items.decode_route`,
  flown from the vehicle's current reference state, full stop at each waypoint, hold at
  NAV_WAYPOINT param1; leg durations are the recovered T_n when the leg starts where the
  mission says it does, else the default timing of :mod:`sim.references`. After the last
  waypoint: mission_state COMPLETE and mode LOITER (holding the last waypoint).
* GUIDED: SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT. A setpoint using velocity or
  acceleration feed-forward is a *stream* sample: the reference is ``p + v tau + a tau^2/2``
  plus jerk and snap terms estimated from the last three samples
  (:func:`sim.references.stream_feedforward`), with ``tau`` counted from the setpoint's
  own ``time_boot_ms`` when that is within
  ``offboard_stamp_window_s`` (0.5 s) of the vehicle clock, else from its arrival (a
  client that stamps 0 or its own clock). A gap longer than ``offboard_timeout_s`` (0.5 s)
  of sim time between arrivals fails safe to LOITER. A position-only setpoint is a goto: a
  transition with default timing, held without a watchdog.
* Offboard events: the first sample of a stream logs ``offboard_start`` (mode GUIDED) at
  its stamp (clamped to [previous event, now]); the stream ending -- stream-loss LOITER, a
  mode change, a goto, takeoff, disarm, a fault -- logs ``offboard_end`` (mode = the mode
  that follows, text = why). The log checker times an offboard flight by them.
* Offboard lockstep (speed-up > 1 only): while armed in GUIDED with a feed-forward stream
  active, sim time may run at most ``offboard_lead_s`` (0.05 s) past the newest setpoint's
  time (its honoured stamp, else its arrival); the same holds right after entering GUIDED
  armed (or arming in GUIDED), counted from that moment, so a stream that starts a few
  wall ms later finds the vehicle where it left it. When a chunk would cross that limit the
  vehicle sends LOCAL_POSITION_NED at once ("waiting at t"; unless that stream is turned
  off) and waits; it keeps reporting its clock at the normal rates. With no setpoint for
  ``offboard_release_wall_s`` (1 s) of wall time it runs free again (then the stream watchdog decides; after GUIDED entry a
  goto, takeoff or mode change also frees it). A ground station that answers each clock
  report at t with the setpoint for about t (:mod:`qpsfly.mavlink.offboard`) thus gets a
  stream of >= 20 Hz of vehicle time at any speed-up, and every setpoint is applied for
  the vehicle time it was computed for (like PX4's lockstep SITL).
* RTL: climb over the current reference to max(current altitude, home + 5 m), fly
  straight to above home, land. With a terrain grid (the SITL's ``--mission`` has terrain)
  the return altitude is also at least 1 m above the free-band floor of every column the
  return crosses (:func:`qpsfly.planning.rtl.rtl_cruise_altitude`); STATUSTEXT says when
  the terrain set it.
* LAND (also the failsafe's): with a terrain map it touches down on the highest DSM
  return under the vehicle's footprint (radius epsilon) that is below it -- a roof, the
  street -- instead of the home altitude; at home and off the map, the home altitude.
* A mission uploaded or cleared while AUTO is flying one stops it: LOITER (STATUSTEXT).
* GCS failsafe: once a GCS heartbeat has been seen, losing it for ``gcs_timeout_s`` wall
  seconds while armed in AUTO or GUIDED -> LOITER, then LAND after ``failsafe_loiter_s``
  sim seconds.
* Signing: when a key is configured, state-changing messages (commands other than
  requests, SET_MODE, setpoints, mission uploads/clears/set-current, PARAM_SET) must be
  validly signed; unsigned commands get COMMAND_ACK DENIED, other messages are dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from qpsfly import __version__
from qpsfly.dynamics.params import QPSParams
from qpsfly.frames import GeoPoint, LocalFrame, enu_to_ned, ned_to_enu
from qpsfly.protocol.enums import CopterMode as Mode
from qpsfly.protocol.enums import LandedState, MissionState
from qpsfly.protocol.mission_items import MissionCodecError, MissionRoute, decode_route
from sim.mission_server import (
    MissionCleared,
    MissionServer,
    MissionUploaded,
    SetCurrentRequest,
)
from sim.references import (
    RouteReference,
    brake,
    brake_target,
    default_leg_duration_s,
    stream_feedforward,
    stream_piece,
    transition,
)
from sim.streams import StreamScheduler, TelemetrySnapshot, build_message

__all__ = [
    "CAPABILITIES",
    "FORCE_DISARM_MAGIC",
    "LandedState",
    "MissionState",
    "Mode",
    "Vehicle",
    "VehicleEvent",
]

MAV_COMP_ID_AUTOPILOT1 = mavlink.MAV_COMP_ID_AUTOPILOT1
FORCE_DISARM_MAGIC = 21196

#: AUTOPILOT_VERSION capability bits (MAVSDK refuses missions without MISSION_INT).
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)


@dataclass(frozen=True)
class VehicleEvent:
    """Something the flight log records (``name`` as in the logger's event list).

    ``name`` is one of armed, disarmed, mode, mission_uploaded, mission_start,
    waypoint_reached, mission_complete, offboard_start, offboard_end, takeoff, landed,
    failsafe, violation, plan, statustext. ``data`` carries the plan dict for "plan" and
    (value, limit) for "violation".
    """

    t_ns: int
    name: str
    seq: int | None = None
    mode: str = ""
    text: str = ""
    data: Any = None


# Commands and messages that never change state (allowed unsigned when signing is on).
_READ_ONLY_COMMANDS = {
    mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_GET_HOME_POSITION,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
}
_SIGNED_MESSAGES = {
    "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
    "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT", "PARAM_SET",
}

_POS_IGNORE = 0b000000111
_VEL_IGNORE = 0b000111000
_ACC_IGNORE = 0b111000000
_LANDING_SPEED_M_S = 0.75
_RTL_MIN_CLIMB_M = 5.0
#: Above the terrain floor of the return corridor: RTL legs are timed by the default
#: speed profile, not verified by simulation like a planned leg.
_RTL_TERRAIN_MARGIN_M = 1.0
#: Setpoints beyond these are refused as garbage (a fast plan's legs reach ~60 m/s).
_SETPOINT_SPEED_MAX_M_S = 100.0
_SETPOINT_ACCEL_MAX_M_S2 = 100.0
#: Stream samples further apart than this are not differenced for jerk and snap.
_FF_MAX_SPACING_S = 0.1


def _finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


class Vehicle:
    """The vehicle's state machine around one dynamics :class:`Simulator`.

    Parameters
    ----------
    params : QPSParams
        The composite vehicle.
    frame : LocalFrame
        Local ENU frame (its origin is the LOCAL_NED origin).
    home : GeoPoint
        Start position (landed) and RTL target.
    sysid : int
        MAVLink system id.
    delta_m : float
        Tracking bound (the safety monitor's limit and the default acceptance radius).
    law : str
        "snap_feedforward" or "paper".
    rate_hz : float
        Physics rate.
    gcs_timeout_s, failsafe_loiter_s, offboard_timeout_s, default_speed_m_s :
        See :class:`sim.config.SitlConfig`.
    signing_required : bool
        Refuse unsigned state-changing messages.
    stream_wall_cap_hz : float
        Wall-clock cap per telemetry stream.
    terrain_map : qpsfly.terrain.ElevationMap, optional
        The mission's map: RTL returns above the terrain, LAND touches down on the DSM
        under the vehicle (a roof, the street) instead of the home altitude.
    footprint_m : float
        Radius of the vehicle for the landing surface (the mission's epsilon).
    environment : qpsfly.mission.EnvironmentSpec, optional
        Wind, gusts and body drag of the plant (default calm, no drag).
    rng : numpy.random.Generator, optional
        Source of the gusts; required when the environment has wind.
    disturbance_observer_rad_s : float
        The controller's disturbance observer bandwidth (0 = off, the paper's controller).
    """

    def __init__(
        self,
        params: QPSParams,
        frame: LocalFrame,
        home: GeoPoint,
        *,
        sysid: int = 1,
        delta_m: float = 0.35,
        law: str = "snap_feedforward",
        rate_hz: float = 1000.0,
        gcs_timeout_s: float = 5.0,
        failsafe_loiter_s: float = 5.0,
        offboard_timeout_s: float = 0.5,
        default_speed_m_s: float = 2.0,
        signing_required: bool = False,
        stream_wall_cap_hz: float = 50.0,
        terrain_map=None,
        footprint_m: float = 0.65,
        environment=None,
        rng: np.random.Generator | None = None,
        disturbance_observer_rad_s: float = 0.0,
    ):
        self.params = params
        self.frame = frame
        self.home = home
        self.home_m = frame.to_enu(home)
        self.ground_alt_m = float(home.alt_m)
        self.sysid = int(sysid)
        self.delta_m = float(delta_m)
        self.law = law
        self.rate_hz = float(rate_hz)
        self.gcs_timeout_s = float(gcs_timeout_s)
        self.failsafe_loiter_s = float(failsafe_loiter_s)
        self.offboard_timeout_s = float(offboard_timeout_s)
        self.default_speed_m_s = float(default_speed_m_s)
        self.signing_required = bool(signing_required)
        self.terrain_map = terrain_map
        self.footprint_m = float(footprint_m)
        self.terrain_grid = None  # qpsfly.planning.SearchGrid of the map: terrain-aware RTL
        if terrain_map is not None:
            from qpsfly.planning.grid import SearchGrid

            self.terrain_grid = SearchGrid.from_map(terrain_map)
        self.environment = environment
        self.disturbance_observer_rad_s = float(disturbance_observer_rad_s)
        self._gusts = None
        wind = environment.wind_model() if environment is not None else None
        if wind is not None and not wind.is_calm:
            from qpsfly.dynamics.wind import Gusts

            if rng is None:
                raise ValueError("a windy environment needs rng (numpy Generator)")
            self._gusts = Gusts(wind, rng)
        self.streams = StreamScheduler(stream_wall_cap_hz)
        self.missions = MissionServer(self.sysid, MAV_COMP_ID_AUTOPILOT1,
                                      validate=self._validate_mission)
        self.outbox: list = []
        self.events: list[VehicleEvent] = []
        self.mode = Mode.STABILIZE
        self.mission_seq = 0
        self.mission_state = MissionState.NO_MISSION
        self._route: MissionRoute | None = None
        self._active: dict | None = None  # the AUTO route being flown
        self._sp = self._no_setpoint()
        self._stream_active = False
        self._awaiting_stream = False  # GUIDED entered armed, no stream yet (lockstep)
        self._last_sp_sim_s = 0.0  # arrival of the newest stream setpoint (watchdog)
        self._lock_anchor_s = 0.0  # lockstep: sim time may run offboard_lead_s past this
        self._lock_wall_s = 0.0  # wall time the anchor was last renewed
        self._wall_s = 0.0  # the wall time of the message or chunk being handled
        self._mission_events_ns = 0  # newest /mission/events stamp (offboard_start clamp)
        self._ff_samples: list[tuple[float, np.ndarray]] = []  # (stamp s, accel) of the stream
        self._gcs_seen = False
        self._last_gcs_wall_s = 0.0
        self._failsafe_land_at_s: float | None = None
        self._landing = False
        self._landed_since_s: float | None = None
        self._takeoff_target_z: float | None = None
        self._airborne = False
        self._violation_text_wall: dict[str, float] = {}
        self._last_block = None
        self._make_simulator(self.home_m, t_ns=0)

    # ================================================================== dynamics
    def _make_simulator(self, position_m: np.ndarray, t_ns: int) -> None:
        from qpsfly.dynamics import (
            ControlLaw,
            PlantOptions,
            SafetyLimits,
            Simulator,
            VehicleState,
        )

        position = np.array(position_m, dtype=float)
        position[2] = max(position[2], self.ground_alt_m)
        self.sim = Simulator(
            self.params,
            rate_hz=self.rate_hz,
            law=ControlLaw(self.law),
            plant=PlantOptions(
                ground_altitude_m=self.ground_alt_m,
                linear_drag_n_s_m=self.environment.drag_n_s_m if self.environment else 0.0,
            ),
            limits=SafetyLimits(
                rotor_speed_max_rad_s=self.params.rotor_speed_max_rad_s,
                tracking_error_max_m=self.delta_m,
            ),
            initial_state=VehicleState.at_rest(position, self.params, hovering=False),
            t_start_s=t_ns * 1e-9,
            armed=False,
            disturbance_observer_rad_s=self.disturbance_observer_rad_s,
        )
        self.sim.t_ns = int(t_ns)
        self._set_reference(self._hold_here())

    @property
    def t_ns(self) -> int:
        return int(self.sim.t_ns)

    @property
    def t_s(self) -> float:
        return self.sim.t_ns * 1e-9

    @property
    def armed(self) -> bool:
        return bool(self.sim.armed)

    @property
    def position_m(self) -> np.ndarray:
        return np.asarray(self.sim.state.position_m, dtype=float)

    def reference_state(self) -> np.ndarray:
        """The reference now, (5, 3): position, velocity, acceleration, jerk, snap."""
        return np.asarray(self.sim.reference_at(self.t_s), dtype=float)

    def _set_reference(self, trajectory) -> None:
        self.sim.set_reference(trajectory)

    def _hold_here(self):
        from qpsfly.dynamics import PiecewisePolynomial

        return PiecewisePolynomial.hold(self.position_m, self.t_s)

    def _brake(self) -> None:
        self._set_reference(brake(self.t_s, self.reference_state()))

    def _on_ground_now(self) -> bool:
        return bool(self.sim.on_ground) or (
            self.position_m[2] - self.ground_alt_m < 0.05
            and float(np.linalg.norm(self.sim.state.velocity_m_s)) < 0.2
        )

    #: Offboard lockstep: sim seconds the vehicle may run past the newest stream setpoint
    #: (or the GUIDED entry), and the wall seconds without one after which it runs free.
    offboard_lead_s = 0.05
    offboard_lockstep = True
    offboard_release_wall_s = 1.0
    #: A stream setpoint's time_boot_ms is honoured when within this of the vehicle clock.
    offboard_stamp_window_s = 0.5

    def _lockstep_engaged(self) -> bool:
        return (self.offboard_lockstep and self.mode == Mode.GUIDED and self.armed
                and (self._stream_active or self._awaiting_stream))

    def may_advance(self, chunk_s: float, wall_s: float) -> bool:
        """False while the vehicle waits for the next offboard setpoint (lockstep)."""
        if not self._lockstep_engaged():
            return True
        if self.t_s + chunk_s <= self._lock_anchor_s + self.offboard_lead_s + 1e-9:
            return True
        if wall_s - self._lock_wall_s > self.offboard_release_wall_s:
            self._awaiting_stream = False  # nobody is streaming: fly the GUIDED hold freely
            return True
        return False

    def _engage_lockstep(self) -> None:
        """Armed in GUIDED: wait (briefly, in wall time) for a stream to start from here."""
        self._awaiting_stream = True
        self._lock_anchor_s = self.t_s
        self._lock_wall_s = self._wall_s

    def step(self, n_steps: int, wall_s: float, record_stride: int | None = None):
        """Advance the physics ``n_steps`` and run the per-chunk logic.

        Returns the dynamics SimResult block (one sample per ``record_stride`` steps,
        default one per chunk).
        """
        self._wall_s = wall_s
        stride = record_stride or n_steps
        if self._gusts is not None:  # held over the block (the SITL's blocks are 20 ms)
            self.sim.set_wind(self._gusts.at(self.sim.t_ns))
        block = self.sim.advance(int(n_steps), record_stride=int(stride))
        self._last_block = block
        for v in block.violations:
            self._on_violation(v, wall_s)
        status = getattr(block.status, "name", str(block.status))
        if status != "COMPLETED":
            self._on_fault(status)
            return block
        self._track_ground()
        if self.mode == Mode.AUTO and self._active is not None:
            self._progress_route()
        self._watchdogs(wall_s)
        self._check_landing()
        if (self._lockstep_engaged() and not self.may_advance(n_steps / self.rate_hz, wall_s)
                and self.streams.interval_us(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED) != -1):
            # lockstep: say at once where the clock waits, so the stream can answer it
            # (unless the ground turned LOCAL_POSITION_NED off)
            self.outbox.append(build_message("LOCAL_POSITION_NED", self.snapshot()))
        return block

    def _on_fault(self, status: str) -> None:
        text = f"Simulation fault {status}: disarmed"
        self._statustext(mavlink.MAV_SEVERITY_EMERGENCY, text)
        self._event("failsafe", text=text)
        was_armed = self.armed
        pos = self.position_m
        if not np.all(np.isfinite(pos)):
            pos = self.home_m
        self._make_simulator(np.array([pos[0], pos[1], self.ground_alt_m]), self.t_ns)
        self._end_stream("simulation fault")
        if was_armed:
            self._event("disarmed")
        self._active = None
        self._landing = False
        self._airborne = False

    def _on_violation(self, violation, wall_s: float) -> None:
        kind = str(getattr(violation.kind, "value", violation.kind))
        t_ns = round(float(violation.time_s) * 1e9)
        self.events.append(VehicleEvent(t_ns, "violation", text=kind,
                                        data=(float(violation.value), float(violation.limit))))
        last = self._violation_text_wall.get(kind, -math.inf)
        if wall_s - last >= 1.0:
            self._violation_text_wall[kind] = wall_s
            self._statustext(
                mavlink.MAV_SEVERITY_CRITICAL,
                f"Safety: {kind} {float(violation.value):.3g} > {float(violation.limit):.3g}",
            )

    def _track_ground(self) -> None:
        above = self.position_m[2] - self.ground_alt_m
        if not self._airborne and self.armed and above > 0.1 and not self.sim.on_ground:
            self._airborne = True
            self._event("takeoff")
        elif self._airborne and self._on_ground_now():
            self._airborne = False
            self._event("landed")
        if self._takeoff_target_z is not None and self.position_m[2] > (
            self._takeoff_target_z - 0.2
        ):
            self._takeoff_target_z = None

    def _check_landing(self) -> None:
        if not (self._landing and self.armed):
            self._landed_since_s = None
            return
        ref = self.reference_state()
        settled = float(np.linalg.norm(ref[1])) < 1e-3 and self._on_ground_now()
        if not settled:
            self._landed_since_s = None
            return
        if self._landed_since_s is None:
            self._landed_since_s = self.t_s
        elif self.t_s - self._landed_since_s >= 0.25:
            self._landing = False
            self._landed_since_s = None
            if self._airborne:
                self._airborne = False
                self._event("landed")
            self._disarm("landed")

    def _watchdogs(self, wall_s: float) -> None:
        # sim time: with the lockstep, sim time only runs this far past the last setpoint
        # once the stream has also been silent for a while in wall time
        if (self._stream_active and self.mode == Mode.GUIDED
                and self.t_s - self._last_sp_sim_s > self.offboard_timeout_s):
            self._end_stream("setpoint stream lost", Mode.LOITER)
            self._failsafe("Offboard setpoint stream lost: LOITER", Mode.LOITER)
        if (
            self.gcs_timeout_s > 0
            and self._gcs_seen
            and self.armed
            and self.mode in (Mode.AUTO, Mode.GUIDED)
            and wall_s - self._last_gcs_wall_s > self.gcs_timeout_s
        ):
            self._failsafe("GCS heartbeat lost: LOITER then LAND", Mode.LOITER)
            self._failsafe_land_at_s = self.t_s + self.failsafe_loiter_s
        if self._failsafe_land_at_s is not None:
            if self.mode != Mode.LOITER or not self.armed:
                self._failsafe_land_at_s = None
            elif self.t_s >= self._failsafe_land_at_s:
                self._failsafe_land_at_s = None
                self._failsafe("GCS failsafe: LAND", Mode.LAND)

    def _failsafe(self, text: str, mode: Mode) -> None:
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL, text)
        self._event("failsafe", text=text)
        self.set_mode(mode, reason="failsafe")

    # ================================================================== modes
    def set_mode(self, mode: int, reason: str = "") -> tuple[int, str]:
        """Change mode; returns (MAV_RESULT, reason text)."""
        try:
            new = Mode(int(mode))
        except ValueError:
            return mavlink.MAV_RESULT_DENIED, f"unknown mode {mode}"
        if new == Mode.AUTO:
            if self._route is None or self._route.n_waypoints == 0:
                return mavlink.MAV_RESULT_FAILED, "no mission to fly"
            self._end_stream("mode AUTO", new)
            self._enter_mode(new)
            if self.armed:
                self._start_route(self.mission_seq)
            return mavlink.MAV_RESULT_ACCEPTED, ""
        if new != Mode.GUIDED or self._stream_active:
            self._end_stream(f"mode {new.name}", new)
        self._enter_mode(new)
        self._active = None
        self._takeoff_target_z = None
        self._landing = False
        if self.mission_state == MissionState.ACTIVE:
            self.mission_state = MissionState.PAUSED
            self._send_mission_current()
        if new == Mode.LAND:
            self._start_landing()
        elif new == Mode.RTL:
            self._start_rtl()
        elif self.armed:
            self._brake()
            if new == Mode.GUIDED:
                self._sp = self._no_setpoint()
                ref = self.reference_state()
                self._sp["position_ned"] = self.frame.enu_to_local_ned(
                    brake_target(ref))
                self._sp["type_mask"] = _VEL_IGNORE | _ACC_IGNORE | 0xC00
                self._engage_lockstep()
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def _enter_mode(self, new: Mode) -> None:
        if new != self.mode:
            self.mode = new
            self._event("mode", mode=new.name)
            self._statustext(mavlink.MAV_SEVERITY_INFO, f"Mode {new.name}")

    def landing_surface_m(self, x_m: float, y_m: float, below_z_m: float = math.inf) -> float:
        """World z a landing at (x, y) touches down on.

        Home altitude at home (the start sits there by definition) and off the map; else
        the highest DSM return under the vehicle's footprint that is below ``below_z_m``
        (a wall beside a low vehicle is not under it).
        """
        emap = self.terrain_map
        d_home = math.hypot(x_m - self.home_m[0], y_m - self.home_m[1])
        if emap is None or d_home <= self.footprint_m + emap.resolution:
            return float(self.home.alt_m)
        n = math.ceil(self.footprint_m / emap.resolution)
        i, j = emap.index_of(x_m, y_m)
        ii, jj = np.meshgrid(np.arange(i - n, i + n + 1), np.arange(j - n, j + n + 1))
        heights = np.asarray(emap.elevation_at(ii * emap.resolution, jj * emap.resolution),
                             dtype=float)
        if not np.isfinite(heights).all():
            return float(self.home.alt_m)
        under = heights[heights < below_z_m]
        return float(under.max()) if under.size else float(below_z_m)

    def _set_surface(self, z_m: float) -> None:
        self.ground_alt_m = float(z_m)
        self.sim.set_ground_altitude(self.ground_alt_m)

    def _start_landing(self) -> None:
        if not self.armed:
            return
        ref = self.reference_state()
        self._set_surface(self.landing_surface_m(float(ref[0, 0]), float(ref[0, 1]),
                                                 below_z_m=float(self.position_m[2])))
        target = np.array([ref[0, 0], ref[0, 1], self.ground_alt_m - 0.02])
        height = max(float(ref[0, 2] - target[2]), 0.0)
        duration = default_leg_duration_s(height, self.params, _LANDING_SPEED_M_S)
        self._set_reference(transition(self.t_s, ref, target, duration))
        self._landing = True

    def _start_rtl(self) -> None:
        if not self.armed:
            return
        self._set_surface(self.home.alt_m)  # it lands at home
        ref = self.reference_state()
        cruise_z = max(float(ref[0, 2]), float(self.home_m[2]) + _RTL_MIN_CLIMB_M)
        if self.terrain_grid is not None:
            from qpsfly.planning.rtl import rtl_cruise_altitude

            alt = rtl_cruise_altitude(self.terrain_grid, ref[0], self.home_m, min_z_m=cruise_z,
                                      margin_m=_RTL_TERRAIN_MARGIN_M)
            if alt.terrain_limited:
                self._statustext(mavlink.MAV_SEVERITY_INFO,
                                 f"RTL: climbing to {alt.cruise_z_m:.1f} m to clear terrain")
            if alt.leaves_map:
                self._statustext(mavlink.MAV_SEVERITY_WARNING,
                                 "RTL: path home leaves the terrain map")
            cruise_z = alt.cruise_z_m
        above_here = np.array([ref[0, 0], ref[0, 1], cruise_z])
        above_home = np.array([self.home_m[0], self.home_m[1], cruise_z])
        down = np.array([self.home_m[0], self.home_m[1], self.ground_alt_m - 0.02])
        wps = np.stack([above_here, above_home, down])
        prev = np.vstack([ref[0], wps[:-1]])
        lengths = np.linalg.norm(wps - prev, axis=1)
        speeds = (self.default_speed_m_s, self.default_speed_m_s, _LANDING_SPEED_M_S)
        durations = [default_leg_duration_s(L, self.params, v) for L, v in zip(lengths, speeds)]
        route = RouteReference(self.t_s, ref, wps, durations, [0.0, 0.0, 0.0])
        self._set_reference(route.trajectory)
        self._landing = True

    # ================================================================== mission / AUTO
    def _validate_mission(self, items) -> tuple[int, str] | None:
        try:
            decode_route(items, home_alt_m=self.home.alt_m)
        except MissionCodecError as exc:
            return mavlink.MAV_MISSION_ERROR, f"Mission rejected: {exc}"
        return None

    def _on_mission_events(self) -> None:
        for ev in self.missions.drain_events():
            if isinstance(ev, (MissionUploaded, MissionCleared)) and ev.mission_type == 0 and (
                self._active is not None
            ):
                # the route being flown no longer exists: stop and hold, let the GCS decide
                self._statustext(mavlink.MAV_SEVERITY_WARNING, "Mission changed in flight: LOITER")
                self.set_mode(Mode.LOITER)
            if isinstance(ev, MissionUploaded) and ev.mission_type == 0:
                items = self.missions.mission
                self._route = decode_route(items, home_alt_m=self.home.alt_m)
                self.mission_seq = 1 if len(items) > 1 else 0
                self.mission_state = (
                    MissionState.NOT_STARTED if self._route.n_waypoints else
                    MissionState.NO_MISSION
                )
                self._event("mission_uploaded", text=f"{ev.count} items")
                self._send_mission_current()
            elif isinstance(ev, MissionCleared) and ev.mission_type == 0:
                self._route = None
                self.mission_seq = 0
                self.mission_state = MissionState.NO_MISSION
                self._send_mission_current()
            elif isinstance(ev, SetCurrentRequest):
                self._set_current(ev.seq)
        for severity, text in self.missions.status_texts:
            self._statustext(severity, text)
        self.missions.status_texts.clear()

    def _set_current(self, seq: int) -> bool:
        count = len(self.missions.mission)
        if not 0 <= seq < count:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Mission seq {seq} out of range")
            return False
        seq = max(seq, 1) if count > 1 else seq
        self.mission_seq = seq
        if self.mode == Mode.AUTO and self.armed:
            self._start_route(seq)
        elif self.mission_state == MissionState.COMPLETE:
            self.mission_state = MissionState.NOT_STARTED
        self._send_mission_current()
        return True

    def _start_route(self, start_seq: int) -> None:
        route = self._route
        if route is None or route.n_waypoints == 0:
            return
        seqs = list(route.seqs)
        first = next((i for i, s in enumerate(seqs) if s >= start_seq), None)
        if first is None:
            first = 0
        wps_all = route.positions_enu(self.frame)
        home_geo = route.home_geo
        if np.all(np.isfinite(home_geo)):
            prev_point = self.frame.to_enu(GeoPoint(*map(float, home_geo)))
        else:
            prev_point = None
        if first > 0:
            prev_point = wps_all[first - 1]
        wps = wps_all[first:]
        ref = self.reference_state()
        durations = []
        for k, i in enumerate(range(first, route.n_waypoints)):
            start = ref[0] if k == 0 else wps_all[i - 1]
            length = float(np.linalg.norm(wps_all[i] - start))
            recovered = route.leg_durations_s[i]
            matches = k > 0 or (
                prev_point is not None
                and float(np.linalg.norm(ref[0] - prev_point)) <= max(self.delta_m, 0.5)
                and float(np.linalg.norm(ref[1])) < 0.05
            )
            if recovered is not None and recovered > 0 and matches:
                durations.append(float(recovered))
            else:
                durations.append(default_leg_duration_s(length, self.params,
                                                        self.default_speed_m_s))
        holds = route.hold_s[first:]
        plan = RouteReference(self.t_s, ref, wps, durations, holds)
        self._set_reference(plan.trajectory)
        radii = [r if r > 0 else self.delta_m for r in route.acceptance_radius_m[first:]]
        self._active = {
            "seqs": seqs[first:],
            "positions": wps,
            "arrivals": plan.arrival_times_s,
            "departures": plan.departure_times_s,
            "durations": durations,
            "radii": radii,
            "next": 0,
            "t0": self.t_s,
        }
        self.mission_seq = seqs[first]
        self.mission_state = MissionState.ACTIVE
        self._event("mission_start", seq=self.mission_seq)
        self.events.append(VehicleEvent(self.t_ns, "plan", data={
            "waypoints": [
                {"seq": int(s), "x": float(p[0]), "y": float(p[1]), "z": float(p[2]),
                 "t": float(t - self.t_s)}
                for s, p, t in zip(seqs[first:], wps, plan.arrival_times_s)
            ],
            "leg_durations_s": [float(d) for d in durations],
            "parameters": {"params": self.params.to_dict(), "law": self.law,
                           "delta_m": self.delta_m},
            "mission_start_ns": self.t_ns,
        }))
        self._send_mission_current()

    def _progress_route(self) -> None:
        a = self._active
        n = len(a["seqs"])
        pos = self.position_m
        while a["next"] < n:
            k = a["next"]
            if self.t_s < a["arrivals"][k] - 1e-9:
                break
            dist = float(np.linalg.norm(pos - a["positions"][k]))
            next_leg = a["durations"][k + 1] if k + 1 < n else 2.0
            deadline = a["departures"][k] + 0.25 * next_leg
            if dist <= a["radii"][k]:
                seq = a["seqs"][k]
                self.outbox.append(mavlink.MAVLink_mission_item_reached_message(seq))
                self._event("waypoint_reached", seq=seq)
                a["next"] = k + 1
                if k + 1 < n:
                    self.mission_seq = a["seqs"][k + 1]
                    self._send_mission_current()
                continue
            if self.t_s > deadline:
                self._statustext(mavlink.MAV_SEVERITY_WARNING,
                                 f"Missed waypoint {a['seqs'][k]} by {dist:.2f} m")
                a["next"] = k + 1
                if k + 1 < n:
                    self.mission_seq = a["seqs"][k + 1]
                    self._send_mission_current()
                continue
            break
        if a["next"] >= n:
            self._active = None
            self.mission_state = MissionState.COMPLETE
            self._event("mission_complete", seq=self.mission_seq)
            self._statustext(mavlink.MAV_SEVERITY_INFO, "Mission complete: holding (LOITER)")
            self._enter_mode(Mode.LOITER)
            self._send_mission_current()

    # ================================================================== arming
    def prearm_failure(self) -> str | None:
        """Why arming would be refused now (None = ready)."""
        if self.mode in (Mode.RTL, Mode.LAND):
            return f"Mode {self.mode.name} not armable"
        if self.mode == Mode.AUTO and (self._route is None or self._route.n_waypoints == 0):
            return "AUTO needs a mission"
        if not self._on_ground_now():
            return "not landed"
        return None

    def _arm(self) -> tuple[int, str]:
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED, ""
        problem = self.prearm_failure()
        if problem is not None:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"PreArm: {problem}")
            return mavlink.MAV_RESULT_FAILED, problem
        self.sim.armed = True
        self._set_reference(self._hold_here())
        self._event("armed")
        self._statustext(mavlink.MAV_SEVERITY_INFO, "Arming motors")
        if self.mode == Mode.AUTO:
            self._start_route(self.mission_seq)
        elif self.mode == Mode.GUIDED:
            self._engage_lockstep()
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def _disarm(self, why: str = "", force: bool = False) -> tuple[int, str]:
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED, ""
        if not force and not self._on_ground_now():
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Disarm refused: in air")
            return mavlink.MAV_RESULT_FAILED, "in air"
        self.sim.armed = False
        self._set_reference(self._hold_here())
        self._active = None
        self._landing = False
        self._end_stream("disarmed")
        if self.mission_state == MissionState.ACTIVE:
            self.mission_state = MissionState.PAUSED
        self._event("disarmed", text=why)
        self._statustext(mavlink.MAV_SEVERITY_INFO, "Disarming motors")
        return mavlink.MAV_RESULT_ACCEPTED, ""

    # ================================================================== messages in
    def handle(self, msg, wall_s: float) -> None:
        """Process one incoming, already-parsed MAVLink message."""
        self._wall_s = wall_s
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
            return
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1:
            return  # our own echo
        if mtype == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                self._gcs_seen = True
                self._last_gcs_wall_s = wall_s
            return
        signed_ok = (not self.signing_required) or bool(getattr(msg, "_signed", False))
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(msg, signed_ok, wall_s)
            return
        if not signed_ok and mtype in _SIGNED_MESSAGES:
            return
        if mtype in MissionServer.MESSAGE_TYPES:
            self.outbox.extend(self.missions.handle(msg, wall_s))
            self._on_mission_events()
        elif mtype == "SET_MODE":
            if msg.target_system != self.sysid:
                return
            result, _ = self.set_mode(msg.custom_mode)
            self.outbox.append(self._ack(mavlink.MAVLINK_MSG_ID_SET_MODE, result, msg))
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint_local(msg, wall_s)
        elif mtype == "SET_POSITION_TARGET_GLOBAL_INT":
            self._on_setpoint_global(msg, wall_s)
        elif mtype == "REQUEST_DATA_STREAM":
            if msg.target_system in (0, self.sysid):
                self.streams.request_data_stream(msg.req_stream_id, float(msg.req_message_rate),
                                                 bool(msg.start_stop))
        elif mtype == "FILE_TRANSFER_PROTOCOL" and msg.target_system in (0, self.sysid):
            self._on_ftp(msg)
        elif mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET") and (
            msg.target_system in (0, self.sysid)
        ):
            self._on_param_request(msg)

    def poll(self, wall_s: float) -> None:
        """Wall-clock housekeeping: mission-protocol timeouts."""
        replies = self.missions.poll(wall_s)
        if replies or self.missions.status_texts:
            self.outbox.extend(replies)
            self._on_mission_events()

    # -- commands ---------------------------------------------------------------------------
    def _ack(self, command: int, result: int, msg, progress: int = 0, param2: int = 0):
        return mavlink.MAVLink_command_ack_message(
            command, result, progress, param2, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _on_command(self, msg, signed_ok: bool, wall_s: float) -> None:
        if msg.target_system != self.sysid or msg.target_component not in (
            0, MAV_COMP_ID_AUTOPILOT1
        ):
            return
        cmd = int(msg.command)
        if msg.get_type() == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                 msg.param7]
            frame = None
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                 msg.z]
            frame = int(msg.frame)
        if not signed_ok and cmd not in _READ_ONLY_COMMANDS:
            self.outbox.append(self._ack(cmd, mavlink.MAV_RESULT_DENIED, msg))
            return
        handler = self._COMMANDS.get(cmd)
        if handler is None:
            self.outbox.append(self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED, msg))
            return
        result, follow_up = handler(self, p, frame)
        self.outbox.append(self._ack(cmd, result, msg))
        self.outbox.extend(follow_up)

    def _cmd_arm(self, p, frame):
        if not _finite(p[0], p[1]) or p[0] not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED, []
        if p[0] == 1.0:
            return self._arm()[0], []
        return self._disarm("command", force=int(p[1]) == FORCE_DISARM_MAGIC)[0], []

    def _cmd_set_mode(self, p, frame):
        if not _finite(p[0], p[1]):
            return mavlink.MAV_RESULT_DENIED, []
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED, []
        return self.set_mode(int(p[1]))[0], []

    def _cmd_mission_start(self, p, frame):
        if not _finite(p[0]):
            return mavlink.MAV_RESULT_DENIED, []
        if self._route is None or self._route.n_waypoints == 0:
            return mavlink.MAV_RESULT_FAILED, []
        first = int(p[0])
        running = self.mode == Mode.AUTO and self.mission_state == MissionState.ACTIVE
        if running and first in (0, self.mission_seq):
            return mavlink.MAV_RESULT_ACCEPTED, []
        if first > 0:
            if first >= len(self.missions.mission):
                return mavlink.MAV_RESULT_DENIED, []
            self.mission_seq = first
        elif self.mission_state == MissionState.COMPLETE:
            self.mission_seq = 1
        if self.mode == Mode.AUTO and self.armed:
            self._start_route(self.mission_seq)
            return mavlink.MAV_RESULT_ACCEPTED, []
        return self.set_mode(Mode.AUTO)[0], []

    def _cmd_set_mission_current(self, p, frame):
        if not _finite(p[0]):
            return mavlink.MAV_RESULT_DENIED, []
        ok = self._set_current(int(p[0]))
        return (mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED), []

    def _cmd_takeoff(self, p, frame):
        alt = p[6]
        if not _finite(alt):
            return mavlink.MAV_RESULT_DENIED, []
        if not self.armed:
            return mavlink.MAV_RESULT_FAILED, []
        if frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            target_z = float(alt)
        else:
            target_z = self.ground_alt_m + float(alt)
        if not 0.5 <= target_z - self.ground_alt_m <= 500.0:
            return mavlink.MAV_RESULT_DENIED, []
        if self.mode != Mode.GUIDED:
            self.set_mode(Mode.GUIDED)
        ref = self.reference_state()
        target = np.array([ref[0, 0], ref[0, 1], target_z])
        duration = default_leg_duration_s(abs(target_z - ref[0, 2]), self.params,
                                          self.default_speed_m_s)
        self._set_reference(transition(self.t_s, ref, target, duration))
        self._takeoff_target_z = target_z
        self._end_stream("takeoff")
        self._sp = self._no_setpoint()
        self._sp["position_ned"] = self.frame.enu_to_local_ned(target)
        self._sp["type_mask"] = _VEL_IGNORE | _ACC_IGNORE | 0xC00
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_land(self, p, frame):
        return self.set_mode(Mode.LAND)[0], []

    def _cmd_rtl(self, p, frame):
        return self.set_mode(Mode.RTL)[0], []

    def _cmd_change_speed(self, p, frame):
        if not _finite(p[1]) or not 0.1 <= p[1] <= 30.0:
            return mavlink.MAV_RESULT_DENIED, []
        self.default_speed_m_s = float(p[1])
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_set_message_interval(self, p, frame):
        if not _finite(p[0], p[1]):
            return mavlink.MAV_RESULT_DENIED, []
        ok = self.streams.set_interval(int(p[0]), float(p[1]))
        return (mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED), []

    def _cmd_get_message_interval(self, p, frame):
        if not _finite(p[0]):
            return mavlink.MAV_RESULT_DENIED, []
        iv = self.streams.interval_us(int(p[0]))
        if iv is None:
            if int(p[0]) == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                iv = 1_000_000
            else:
                return mavlink.MAV_RESULT_DENIED, []
        return mavlink.MAV_RESULT_ACCEPTED, [
            mavlink.MAVLink_message_interval_message(int(p[0]), iv)
        ]

    def _cmd_request_message(self, p, frame):
        if not _finite(p[0]):
            return mavlink.MAV_RESULT_DENIED, []
        msg = self.message_by_id(int(p[0]))
        if msg is None:
            return mavlink.MAV_RESULT_DENIED, []
        return mavlink.MAV_RESULT_ACCEPTED, [msg]

    def _cmd_autopilot_capabilities(self, p, frame):
        return mavlink.MAV_RESULT_ACCEPTED, [self.autopilot_version()]

    def _cmd_get_home(self, p, frame):
        return mavlink.MAV_RESULT_ACCEPTED, [build_message("HOME_POSITION", self.snapshot())]

    _COMMANDS: ClassVar[dict] = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        mavlink.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        mavlink.MAV_CMD_MISSION_START: _cmd_mission_start,
        mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
        mavlink.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        mavlink.MAV_CMD_NAV_LAND: _cmd_land,
        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        mavlink.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        mavlink.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_autopilot_capabilities,
        mavlink.MAV_CMD_GET_HOME_POSITION: _cmd_get_home,
    }

    # -- offboard ---------------------------------------------------------------------------
    @staticmethod
    def _no_setpoint() -> dict:
        return {"frame": mavlink.MAV_FRAME_LOCAL_NED, "type_mask": 0xFFF,
                "position_ned": np.zeros(3), "velocity_ned": np.zeros(3),
                "accel_ned": np.zeros(3)}

    def _on_setpoint_local(self, msg, wall_s: float) -> None:
        if msg.target_system != self.sysid:
            return
        if msg.coordinate_frame not in (mavlink.MAV_FRAME_LOCAL_NED,
                                        mavlink.MAV_FRAME_LOCAL_OFFSET_NED):
            return
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        if msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
            pos = pos + self.frame.enu_to_local_ned(self.reference_state()[0])
        self._apply_setpoint(msg, pos, wall_s)

    def _on_setpoint_global(self, msg, wall_s: float) -> None:
        if msg.target_system != self.sysid:
            return
        if msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT:
            alt = float(msg.alt)
        elif msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
            alt = float(msg.alt) + self.home.alt_m
        else:
            return
        pos = np.full(3, np.nan)
        if not int(msg.type_mask) & _POS_IGNORE:
            lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
            if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
                return
            x, y, z = self.frame.geodetic_to_enu(lat, lon, alt)
            pos = self.frame.enu_to_local_ned(np.array([float(x), float(y), float(z)]))
        self._apply_setpoint(msg, pos, wall_s)

    def _setpoint_time_s(self, msg) -> tuple[float, bool]:
        """When a stream sample holds, and whether that is its own stamp.

        Its time_boot_ms when within ``offboard_stamp_window_s`` of the vehicle clock, else
        now (its arrival). At a large speed-up a setpoint reaches the vehicle many sim ms
        after the vehicle time it was computed for; extrapolating from its arrival would
        run the reference ahead by that lag.
        """
        stamp_s = int(msg.time_boot_ms) / 1000.0
        if abs(stamp_s - self.t_s) <= self.offboard_stamp_window_s:
            return stamp_s, True
        return self.t_s, False

    def _stream_reference(self, t_sample: float, p: np.ndarray, v: np.ndarray, a: np.ndarray,
                          *, honoured: bool):
        """The reference from one stream sample valid at ``t_sample``, as a piece from now.

        Jerk and snap come from :func:`sim.references.stream_feedforward` over the recent
        samples when their stamps are honoured and close together (else zero).
        """
        history = self._ff_samples
        if (not honoured or not history or not 0.0 < t_sample - history[-1][0]
                <= _FF_MAX_SPACING_S):
            history.clear()
        if honoured and not (history and t_sample == history[-1][0]):
            history.append((t_sample, np.array(a, dtype=float)))
            del history[:-3]
        jerk, snap = stream_feedforward(history) if honoured else (np.zeros(3), np.zeros(3))
        return stream_piece(self.t_s, t_sample, p, v, a, jerk, snap)

    def _end_stream(self, reason: str, next_mode: Mode | None = None) -> None:
        """The offboard stream (or the wait for one) is over: log ``offboard_end``."""
        self._awaiting_stream = False
        self._ff_samples.clear()
        if not self._stream_active:
            return
        self._stream_active = False
        mode = next_mode if next_mode is not None else self.mode
        self._event("offboard_end", mode=mode.name, text=reason)

    def _apply_setpoint(self, msg, pos_ned: np.ndarray, wall_s: float) -> None:
        if self.mode != Mode.GUIDED or not self.armed:
            return
        mask = int(msg.type_mask)
        use_pos = not mask & _POS_IGNORE
        use_vel = not mask & _VEL_IGNORE
        use_acc = not mask & _ACC_IGNORE
        vel_ned = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        acc_ned = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
        for used, v in ((use_pos, pos_ned), (use_vel, vel_ned), (use_acc, acc_ned)):
            if used and not np.all(np.isfinite(v)):
                return  # NaN/inf in a used field: refuse the whole setpoint
        if not (use_pos or use_vel or use_acc):
            return
        ref = self.reference_state()
        pos_enu = self.frame.local_ned_to_enu(pos_ned) if use_pos else ref[0]
        if use_pos and float(np.linalg.norm(pos_enu - ref[0])) > 1000.0:
            return
        vel_enu = ned_to_enu(vel_ned) if use_vel else np.zeros(3)
        acc_enu = ned_to_enu(acc_ned) if use_acc else np.zeros(3)
        if use_vel and float(np.linalg.norm(vel_enu)) > _SETPOINT_SPEED_MAX_M_S:
            return
        if use_acc and float(np.linalg.norm(acc_enu)) > _SETPOINT_ACCEL_MAX_M_S2:
            return
        if use_vel or use_acc:
            t_sample, honoured = self._setpoint_time_s(msg)
            self._set_reference(self._stream_reference(t_sample, pos_enu, vel_enu, acc_enu,
                                                       honoured=honoured))
            if not self._stream_active:
                t_ns = min(max(round(t_sample * 1e9), self._mission_events_ns), self.t_ns)
                self._event("offboard_start", mode=Mode.GUIDED.name, t_ns=t_ns)
            self._stream_active = True
            self._awaiting_stream = False
            self._last_sp_sim_s = self.t_s
            self._lock_anchor_s = max(self._lock_anchor_s, t_sample)
            self._lock_wall_s = wall_s
        else:
            previous = self._sp["position_ned"] if not self._sp["type_mask"] & _POS_IGNORE \
                else None
            if previous is not None and np.allclose(previous, pos_ned, atol=1e-4) and (
                not self._stream_active
            ):
                self._awaiting_stream = False
                return  # the same goto again: keep flying the transition already set
            length = float(np.linalg.norm(pos_enu - ref[0]))
            duration = default_leg_duration_s(length, self.params, self.default_speed_m_s)
            self._set_reference(transition(self.t_s, ref, pos_enu, duration))
            self._end_stream("goto")
        self._sp = {
            "frame": mavlink.MAV_FRAME_LOCAL_NED,
            "type_mask": mask,
            "position_ned": self.frame.enu_to_local_ned(pos_enu),
            "velocity_ned": enu_to_ned(vel_enu),
            "accel_ned": enu_to_ned(acc_enu),
        }

    # -- MAVLink FTP ------------------------------------------------------------------------
    def _on_ftp(self, msg) -> None:
        """No file system: NAK every FTP request at once, so ground stations (MAVProxy's
        parameter download) fall back to the plain protocols instead of timing out."""
        payload = bytes(msg.payload)
        if len(payload) < 12:
            return
        seq, session, opcode = payload[0] | payload[1] << 8, payload[2], payload[3]
        if opcode >= 128:  # an ACK/NAK from the other side: nothing to answer
            return
        terminate = opcode in (1, 2)  # TerminateSession, ResetSessions: ACK
        error = 10 if opcode in (4, 5, 6, 7) else 7  # FileNotFound (open/...), Unknown
        reply = bytearray(251)
        reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        reply[2], reply[3] = session, 128 if terminate else 129
        reply[4], reply[5] = 0 if terminate else 1, opcode
        if not terminate:
            reply[12] = error
        self.outbox.append(mavlink.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(reply)))

    # -- parameters -------------------------------------------------------------------------
    def _param_table(self) -> list[tuple[str, float, int]]:
        r32 = mavlink.MAV_PARAM_TYPE_REAL32
        return [
            ("SYSID_THISMAV", float(self.sysid), mavlink.MAV_PARAM_TYPE_INT32),
            ("FS_GCS_ENABLE", 1.0 if self.gcs_timeout_s > 0 else 0.0,
             mavlink.MAV_PARAM_TYPE_INT32),
            ("FS_GCS_TIMEOUT", self.gcs_timeout_s, r32),
            ("WPNAV_SPEED", self.default_speed_m_s * 100.0, r32),
            ("QPS_MASS", self.params.mass_kg, r32),
            ("QPS_SMAX", self.params.rotor_speed_max_rad_s, r32),
            ("QPS_DELTA", self.delta_m, r32),
        ]

    def _on_param_request(self, msg) -> None:
        """Read-only parameters: PARAM_SET is answered with the unchanged value."""
        table = self._param_table()
        n = len(table)

        def value(i):
            name, v, t = table[i]
            return mavlink.MAVLink_param_value_message(name.encode(), float(v), t, n, i)

        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_LIST":
            self.outbox.extend(value(i) for i in range(n))
            return
        wanted = msg.param_id
        if isinstance(wanted, bytes):
            wanted = wanted.decode("ascii", "replace")
        wanted = str(wanted).rstrip("\x00")
        idx = getattr(msg, "param_index", -1) if mtype == "PARAM_REQUEST_READ" else -1
        for i, (name, _, _) in enumerate(table):
            if name == wanted or i == idx:
                self.outbox.append(value(i))
                return

    # ================================================================== messages out
    def _event(self, name: str, *, seq: int | None = None, mode: str = "", text: str = "",
               t_ns: int | None = None):
        t_ns = self.t_ns if t_ns is None else int(t_ns)
        self._mission_events_ns = max(self._mission_events_ns, t_ns)
        self.events.append(VehicleEvent(t_ns, name, seq=seq, mode=mode, text=text))

    def _statustext(self, severity: int, text: str) -> None:
        self.outbox.append(mavlink.MAVLink_statustext_message(severity, text[:50].encode()))
        self.events.append(VehicleEvent(self.t_ns, "statustext", text=text, data=int(severity)))

    def _send_mission_current(self) -> None:
        self.outbox.append(build_message("MISSION_CURRENT", self.snapshot()))

    def heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in (Mode.AUTO, Mode.GUIDED, Mode.RTL):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode == Mode.AUTO:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self._failsafe_land_at_s is not None:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
            int(self.mode), status, 3,
        )

    def autopilot_version(self):
        major, minor, patch = (int(x) for x in (__version__.split(".") + ["0", "0"])[:3])
        sw = (major << 24) | (minor << 16) | (patch << 8) | 0xFF  # FIRMWARE_VERSION_TYPE_OFFICIAL
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5150,
            0x5150_0000 + self.sysid, [0] * 18,
        )

    def message_by_id(self, msg_id: int):
        """A message answering REQUEST_MESSAGE(msg_id), or None."""
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.autopilot_version()
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        spec = StreamScheduler.spec_for_id(msg_id)
        if spec is None:
            return None
        return build_message(spec.name, self.snapshot())

    def landed_state(self) -> LandedState:
        if not self._airborne and self._on_ground_now():
            return LandedState.ON_GROUND
        if self._landing:
            return LandedState.LANDING
        if self._takeoff_target_z is not None:
            return LandedState.TAKEOFF
        return LandedState.IN_AIR

    def sensors_health(self) -> int:
        from sim.streams import SENSORS_PRESENT

        health = SENSORS_PRESENT
        if self.prearm_failure() is not None and not self.armed:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        return health

    def snapshot(self) -> TelemetrySnapshot:
        st = self.sim.state
        block = self._last_block
        omega = (np.asarray(block.omega_body_rad_s[-1]) if block is not None
                 and len(block.t_s) else np.zeros(3))
        count = len(self.missions.mission)
        return TelemetrySnapshot(
            time_boot_ms=self.t_ns // 1_000_000,
            frame=self.frame,
            position_m=np.asarray(st.position_m, float),
            velocity_m_s=np.asarray(st.velocity_m_s, float),
            euler_rad=np.asarray(st.euler_rad, float),
            omega_body_rad_s=omega,
            rotor_speed_rad_s=np.asarray(self.sim.rotor_speed_rad_s, float),
            rotor_speed_max_rad_s=self.params.rotor_speed_max_rad_s,
            thrust_n=float(st.thrust_n),
            weight_n=self.params.weight_n,
            home_m=self.home_m,
            home_geo=self.home.as_tuple(),
            armed=self.armed,
            on_ground=bool(self.sim.on_ground),
            landed_state=int(self.landed_state()),
            custom_mode=int(self.mode),
            system_status=0,
            sensors_health=self.sensors_health(),
            mission_seq=int(self.mission_seq),
            mission_total=max(count - 1, 0),
            mission_state=int(self.mission_state),
            in_auto=self.mode == Mode.AUTO,
            target_frame=int(self._sp["frame"]),
            target_type_mask=int(self._sp["type_mask"]),
            target_position_ned=np.asarray(self._sp["position_ned"], float),
            target_velocity_ned=np.asarray(self._sp["velocity_ned"], float),
            target_accel_ned=np.asarray(self._sp["accel_ned"], float),
        )

    def telemetry(self, wall_s: float) -> list:
        """The periodic messages due now."""
        names = self.streams.due(self.t_s, wall_s)
        if not names:
            return []
        snap = self.snapshot()
        out = []
        for name in names:
            msg = build_message(name, snap)
            if msg is not None:
                out.append(msg)
        return out

    def drain(self) -> tuple[list, list[VehicleEvent]]:
        """Take the pending outgoing messages and events."""
        out, self.outbox = self.outbox, []
        events, self.events = self.events, []
        return out, events


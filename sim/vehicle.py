"""The SITL vehicle: a facade wiring the parts around one dynamics Simulator.

Pure logic (no sockets, no wall clock of its own: every call gets the wall time it should
use). Messages to send accumulate in :attr:`Vehicle.outbox`, things worth logging in
:attr:`Vehicle.events`. The parts, each unit-tested on its own:

* :mod:`sim.adapter` -- MAVLink in (signing gate, commands, FTP, parameters) and
  HEARTBEAT / AUTOPILOT_VERSION out;
* :mod:`sim.commander` -- modes, arming checks, the GCS failsafe;
* :mod:`sim.auto` -- the AUTO route, its progress, the ``/mission/plan`` payload;
* :mod:`sim.offboard` -- GUIDED setpoints, the stream watchdog and the lockstep;
* :mod:`sim.landing` -- the landing surface, RTL, touchdown;
* :mod:`sim.mission_server`, :mod:`sim.streams`, :mod:`sim.references`.

Their behaviour is described in each module and in ``sim/README.md``. Here: what a mode
change does (AUTO starts the route from the current seq, LAND and RTL start a landing,
the others brake to a hold; GUIDED armed also waits for an offboard stream), a mission
uploaded or cleared while AUTO flies one stops it (LOITER), a simulation fault disarms
on the ground below, and a stream silent for ``offboard_timeout_s`` of sim time fails safe
to LOITER.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from qpsfly.dynamics.params import QPSParams
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.protocol.enums import CopterMode as Mode
from qpsfly.protocol.enums import LandedState, MavResult, MissionState, mavlink
from qpsfly.protocol.fence import (
    MAV_MISSION_TYPE_FENCE,
    MAV_MISSION_TYPE_RALLY,
    Fence,
    FenceError,
    items_to_fence,
    items_to_rally,
)
from qpsfly.protocol.local_fence import LocalFence
from qpsfly.protocol.mission_items import RouteEndAction
from sim import auto, landing
from sim.adapter import CAPABILITIES, MAV_COMP_ID_AUTOPILOT1, MavlinkAdapter
from sim.commander import (
    FORCE_DISARM_MAGIC,
    MISSING_TAKEOFF,
    Commander,
    Failsafe,
    Outcome,
    starts_with_takeoff,
)
from sim.fence import return_point
from sim.mission_server import MissionCleared, MissionServer, MissionUploaded, SetCurrentRequest
from sim.offboard import (
    OffboardStream,
    Setpoint,
    SetpointRequest,
    ShapingLimits,
    refusal,
    resolve_setpoint,
)
from sim.references import (
    brake,
    brake_target,
    default_leg_duration_s,
    stream_piece,
    transition,
)
from sim.streams import SENSORS_PRESENT, StreamScheduler, TelemetrySnapshot, build_message

__all__ = [
    "CAPABILITIES",
    "FORCE_DISARM_MAGIC",
    "MAV_COMP_ID_AUTOPILOT1",
    "LandedState",
    "MissionState",
    "Mode",
    "Vehicle",
    "VehicleEvent",
]


#: At ``--speedup max`` over terrain or in a fence, chunks are stepped in one batch only
#: while the reference keeps this clearance (m) above the highest DSM return within the
#: footprint plus this of it, and from the fence's boundaries (sampled every chunk: 0.5 m
#: of it covers a reference at 25 m/s between samples) ...
BATCH_CLEARANCE_M = 1.0
#: ... and the vehicle stays within this of its reference over every step of the batch
#: (else the batch is stepped again chunk by chunk): no crash or breach can happen in it.
BATCH_TRACKING_M = 0.5


@dataclass(frozen=True)
class VehicleEvent:
    """Something the flight log records (``name`` as in the logger's event list).

    ``name`` is one of armed, disarmed, mode, mission_uploaded, mission_start,
    waypoint_reached, mission_complete, offboard_start, offboard_end, takeoff, landed,
    failsafe, violation, plan, statustext, fence, fence_breach. ``data`` carries the plan
    payload for "plan", (value, limit) for "violation", the severity for "statustext" and
    the ``/mission/fence`` payload (None: no fence) for "fence".
    """

    t_ns: int
    name: str
    seq: int | None = None
    mode: str = ""
    text: str = ""
    data: Any = None


class Vehicle:
    """The vehicle around one dynamics :class:`Simulator`.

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
    terrain_map : qpsfly.terrain.ElevationMap or qpsfly.terrain.tiled.TiledLayers, optional
        The mission's map: RTL returns above the terrain, LAND touches down on the DSM. A
        tiled map is read lazily, tile by tile, wherever the vehicle is.
    rtl_map : qpsfly.terrain.ElevationMap, optional
        The in-memory map whose M_E' RTL's terrain floor reads (default ``terrain_map``;
        required with a tiled ``terrain_map``: the window the mission flies in).
    footprint_m : float
        Radius of the vehicle for the landing surface (the mission's epsilon), m.
    environment : qpsfly.mission.EnvironmentSpec, optional
        Wind, gusts and body drag of the plant (default calm, no drag).
    rng : numpy.random.Generator, optional
        Source of the gusts; required when the environment has wind.
    disturbance_observer_rad_s : float
        The controller's disturbance observer bandwidth (0 = off, the paper's controller).
    kinematic_limits : qpsfly.dynamics.KinematicLimits, optional
        The mission's ``[limits]``: the safety monitor reports a flown state beyond one
        (``/safety/violations``); the reference is not clamped.
    """

    def __init__(self, params: QPSParams, frame: LocalFrame, home: GeoPoint, *, sysid: int = 1,
                 delta_m: float = 0.35, law: str = "snap_feedforward", rate_hz: float = 1000.0,
                 gcs_timeout_s: float = 5.0, failsafe_loiter_s: float = 5.0,
                 offboard_timeout_s: float = 0.5, default_speed_m_s: float = 2.0,
                 signing_required: bool = False, stream_wall_cap_hz: float = 50.0,
                 terrain_map=None, rtl_map=None, footprint_m: float = 0.65,
                 environment=None,
                 rng: np.random.Generator | None = None,
                 disturbance_observer_rad_s: float = 0.0, kinematic_limits=None):
        self.params, self.frame, self.home = params, frame, home
        self.home_m = frame.to_enu(home)
        self.sysid, self.delta_m, self.law = int(sysid), float(delta_m), law
        self.rate_hz = float(rate_hz)
        self.default_speed_m_s = float(default_speed_m_s)
        self.site = landing.LandingSite(self.home_m, float(home.alt_m), float(footprint_m),
                                        terrain_map)
        self.ground_alt_m = float(home.alt_m)
        self.terrain_grid = None  # qpsfly.planning.SearchGrid of the map: terrain-aware RTL
        if terrain_map is not None:
            from qpsfly.planning.grid import SearchGrid

            self.terrain_grid = SearchGrid.from_map(rtl_map if rtl_map is not None
                                                    else terrain_map)
        self.environment = environment
        self.disturbance_observer_rad_s = float(disturbance_observer_rad_s)
        self.kinematic_limits = kinematic_limits  # monitored, never clamped
        self._gusts = None
        wind = environment.wind_model() if environment is not None else None
        if wind is not None and not wind.is_calm:
            from qpsfly.dynamics.wind import Gusts

            if rng is None:
                raise ValueError("a windy environment needs rng (numpy Generator)")
            self._gusts = Gusts(wind, rng)
        self.adapter = MavlinkAdapter(self, signing_required)
        self.commander = Commander(gcs_timeout_s, failsafe_loiter_s)
        self.offboard = OffboardStream(offboard_timeout_s)
        self.shaping_limits = ShapingLimits.from_params(params)
        self._refusal_text_wall = -np.inf
        self.touchdown, self.ground = landing.Touchdown(), landing.GroundTracker()
        self.streams = StreamScheduler(stream_wall_cap_hz)
        self.mission = auto.AutoMission(home.alt_m, terrain_alt_m=(
            self._dsm_under if terrain_map is not None else None))
        self.missions = MissionServer(self.sysid, MAV_COMP_ID_AUTOPILOT1,
                                      validate=self.mission.validate)
        # frame 10 (terrain-relative altitude) flies where the vehicle has terrain
        self.missions.terrain_frames = terrain_map is not None
        self.outbox: list = []
        self.events: list[VehicleEvent] = []
        self.setpoint_echo = Setpoint()
        # the fence enforced (the uploaded zones, the configured ceiling) and the rally points
        self.fence_ceiling_m: float | None = None
        self.fence: LocalFence | None = None
        self.rally: tuple = ()
        self._rtl_target: tuple[np.ndarray, str] | None = None
        self._roi: tuple[float, float, float] | None = None  # DO_SET_ROI in AUTO
        self._wall_s = 0.0  # the wall time of the message or chunk being handled
        self._events_ns = 0  # newest event stamp (offboard_start is clamped to it)
        self._violation_text_wall: dict[str, float] = {}
        self._last_block = None
        self._make_simulator(self.home_m, t_ns=0)

    # ================================================================== state
    def _make_simulator(self, position_m: np.ndarray, t_ns: int) -> None:
        from qpsfly.dynamics import ControlLaw, PlantOptions, SafetyLimits, Simulator, VehicleState

        position = np.array(position_m, dtype=float)
        position[2] = max(position[2], self.ground_alt_m)
        self.sim = Simulator(
            self.params, rate_hz=self.rate_hz, law=ControlLaw(self.law),
            plant=PlantOptions(
                ground_altitude_m=self.ground_alt_m,
                linear_drag_n_s_m=self.environment.drag_n_s_m if self.environment else 0.0,
                quadratic_drag_n_s2_m2=(self.environment.drag_quadratic_n_s2_m2
                                        if self.environment else 0.0)),
            limits=SafetyLimits(rotor_speed_max_rad_s=self.params.rotor_speed_max_rad_s,
                                tracking_error_max_m=self.delta_m,
                                kinematic=self.kinematic_limits),
            initial_state=VehicleState.at_rest(position, self.params, hovering=False),
            t_start_s=t_ns * 1e-9, armed=False,
            disturbance_observer_rad_s=self.disturbance_observer_rad_s)
        self.sim.t_ns = int(t_ns)
        self._hold_here()

    mode = property(lambda self: self.commander.mode)
    t_ns = property(lambda self: int(self.sim.t_ns))
    t_s = property(lambda self: self.sim.t_ns * 1e-9)
    armed = property(lambda self: bool(self.sim.armed))
    position_m = property(lambda self: np.asarray(self.sim.state.position_m, dtype=float))
    has_mission = property(lambda self: self.mission.flyable)
    mission_seq = property(lambda self: self.mission.seq)
    mission_state = property(lambda self: self.mission.state)
    active = property(lambda self: self.mission.active)  # the AUTO route being flown

    @property
    def offboard_lockstep(self) -> bool:
        return self.offboard.lockstep

    @offboard_lockstep.setter
    def offboard_lockstep(self, on: bool) -> None:
        self.offboard.lockstep = bool(on)

    def reference_state(self) -> np.ndarray:
        """The reference now, (5, 3): position, velocity, acceleration, jerk, snap."""
        return np.asarray(self.sim.reference_at(self.t_s), dtype=float)

    def _hold_here(self) -> None:
        from qpsfly.dynamics import PiecewisePolynomial

        self.sim.set_reference(PiecewisePolynomial.hold(self.position_m, self.t_s))

    def _on_ground_now(self) -> bool:
        return bool(self.sim.on_ground) or (
            self.position_m[2] - self.ground_alt_m < 0.05
            and float(np.linalg.norm(self.sim.state.velocity_m_s)) < 0.2)

    def _guided_armed(self) -> bool:
        return self.mode == Mode.GUIDED and self.armed

    def _set_surface(self, z_m: float) -> None:
        self.ground_alt_m = float(z_m)
        self.sim.set_ground_altitude(self.ground_alt_m)

    # ================================================================== the clock
    def may_advance(self, chunk_s: float, wall_s: float) -> bool:
        """False while the vehicle waits for the next offboard setpoint (lockstep)."""
        return self.offboard.may_advance(self.t_s, chunk_s, wall_s, self._guided_armed())

    def step(self, n_steps: int, wall_s: float, record_stride: int | None = None):
        """Advance the physics ``n_steps`` and run the per-chunk logic.

        Returns the dynamics SimResult block (one sample per ``record_stride`` steps,
        default one per chunk).
        """
        self._wall_s = wall_s
        if self._gusts is not None:  # held over the block (the SITL's blocks are 20 ms)
            self.sim.set_wind(self._gusts.at(self.sim.t_ns))
        if self.site.terrain_map is not None:
            # the ground is the terrain under the vehicle, not a plane at home altitude
            ground = self.site.ground_m(*self.position_m,
                                        hovering=self.armed and not self.touchdown.landing)
            if ground != self.ground_alt_m:
                self._set_surface(ground)
        stride = int(record_stride or n_steps)
        # a batch over terrain or in a fence was allowed by clear_until_s for a vehicle that
        # tracks its reference to within BATCH_TRACKING_M: verified over every step after,
        # else stepped again chunk by chunk, so no crash or breach goes unseen for a moment
        verify = ((self.site.terrain_map is not None or self.fence is not None)
                  and self.armed and n_steps > stride)
        # a batch armed on the ground (an AUTO start) ends at the chunk that lifts off, where
        # chunk-by-chunk stepping would see the takeoff
        lift_off = self.armed and not self.ground.airborne and n_steps > stride
        snapshot = self.sim.snapshot() if verify or lift_off else None
        block = self.sim.advance(int(n_steps), record_stride=stride)
        if verify and not block.max_tracking_error_m <= BATCH_TRACKING_M:
            self.sim.restore(snapshot)
            block = self.sim.advance(stride, record_stride=stride)
        elif lift_off:  # (a single chunk stepped again is what chunk by chunk steps)
            chunks = self._chunks_to_lift_off(block, stride)
            if chunks * stride < block.n_steps:
                self.sim.restore(snapshot)
                block = self.sim.advance(chunks * stride, record_stride=stride)
        self._last_block = block
        for violation in block.violations:
            self._on_violation(violation, wall_s)
        status = getattr(block.status, "name", str(block.status))
        if status != "COMPLETED":
            self._on_fault(status)
            return block
        if self.armed and self.site.terrain_map is not None:
            depth = self.site.collision_depth_m(*self.position_m)
            if depth > landing.COLLISION_DEPTH_M:
                self._on_collision(depth)
                return block
        event = self.ground.update(self.position_m[2], self.ground_alt_m, self.armed,
                                   bool(self.sim.on_ground), self._on_ground_now())
        if event is not None:
            self._event(event)
        if self.mode == Mode.AUTO and self.active is not None:
            self._progress_route()
        self._check_fence()
        self._watchdogs(wall_s)
        # the reference's speed matters only to a landing (evaluating it costs a polynomial)
        reference_speed = (float(np.linalg.norm(self.reference_state()[1]))
                           if self.touchdown.landing and self.armed else math.inf)
        if self.touchdown.update(self.t_s, self.armed, reference_speed, self._on_ground_now()):
            if self.ground.airborne:
                self.ground.airborne = False
                self._event("landed")
            self._route_end_landed()
            self.disarm("landed")
        if (self.offboard.engaged(self._guided_armed())
                and not self.may_advance(n_steps / self.rate_hz, wall_s)
                and self.streams.interval_us(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED) != -1):
            # lockstep: say at once where the clock waits, so the stream can answer it
            # (unless the ground turned LOCAL_POSITION_NED off)
            self.outbox.append(build_message("LOCAL_POSITION_NED", self.snapshot()))
        return block

    def _chunks_to_lift_off(self, block, stride: int) -> int:
        """Chunks of ``block`` up to the first whose end :class:`~sim.landing.GroundTracker`
        takes for a takeoff (all of them if none is)."""
        # samples are taken at the start of each stride: the end of chunk j is sample j + 1,
        # the last chunk's end the final state
        z = np.append(block.position_m[1:, 2], block.final_state.position_m[2])
        n = math.ceil(block.n_steps / stride)
        z = z[:n]
        lifted = z - self.ground_alt_m > 0.1
        contact_z = self.sim.ground_altitude_m
        if contact_z is not None:
            lifted &= z > contact_z  # the plant's contact puts the vehicle at exactly its z
        first = np.flatnonzero(lifted)
        return int(first[0]) + 1 if first.size else n

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the physics the loop steps, and leave the
        simulation exactly as it was."""
        snapshot = self.sim.snapshot()
        per_stride = self.sim.extrema_per_stride
        self.sim.extrema_per_stride = True
        self.sim.advance(1)
        self.sim.extrema_per_stride = per_stride
        self.sim.restore(snapshot)

    def clear_until_s(self, end_s: float, chunk_s: float) -> float:
        """Sim time until which the reference keeps BATCH_CLEARANCE_M above the terrain
        around it (:meth:`sim.landing.LandingSite.clear_above`) and from the fence's
        boundaries (:meth:`qpsfly.protocol.local_fence.LocalFence.margin_m`), sampled every
        ``chunk_s`` up to ``end_s``: a batch may end there. -inf: not clear now."""
        t = self.t_s
        n = max(1, math.ceil((end_s - t) / chunk_s))
        times = t + chunk_s * np.arange(n + 1)
        points = self.sim.reference.sample(times)[:, 0]
        clear = np.ones(len(points), dtype=bool)
        if self.site.terrain_map is not None:
            clear &= self.site.clear_above(points, BATCH_CLEARANCE_M)
        if self.fence is not None:
            clear &= self.fence.margin_m(points) >= BATCH_CLEARANCE_M
        ground = self.sim.ground_altitude_m
        if ground is not None:
            # the ground contact is set once per step (from where the vehicle is when it
            # starts): a batch must not take the vehicle down to a plane set over a roof it
            # has flown away from
            clear &= points[:, 2] >= ground + BATCH_CLEARANCE_M
        if clear.all():
            return float(times[-1])
        first = int(np.argmin(clear))
        return float(times[first - 1]) - 1e-9 if first >= 2 else -math.inf

    def _on_fault(self, status: str) -> None:
        text = f"Simulation fault {status}: disarmed"
        self._statustext(mavlink.MAV_SEVERITY_EMERGENCY, text)
        self._event("failsafe", text=text)
        self._wreck("simulation fault")

    def _on_collision(self, depth_m: float) -> None:
        """The vehicle is inside the terrain (a building): a crash, disarmed."""
        x, y, z = (float(c) for c in self.position_m)
        text = f"Crash: {depth_m:.2f} m inside the terrain: disarmed"
        self._statustext(mavlink.MAV_SEVERITY_EMERGENCY, text)
        self.events.append(VehicleEvent(self.t_ns, "violation", text=landing.COLLISION_KIND,
                                        data=(float(depth_m), landing.COLLISION_DEPTH_M)))
        self._event("crash", text=f"{depth_m:.2f} m below the DSM at ({x:.2f}, {y:.2f}, "
                                  f"{z:.2f}) m ENU")
        self._set_surface(self.site.ground_m(x, y, z))  # it falls to what is under it
        self._wreck("crash")

    def _wreck(self, why: str) -> None:
        """Disarmed where it is, resting on the ground under it (a fault or a crash)."""
        was_armed = self.armed
        pos = self.position_m if np.all(np.isfinite(self.position_m)) else self.home_m
        self._make_simulator(np.array([pos[0], pos[1], self.ground_alt_m]), self.t_ns)
        self._end_stream(why)
        if was_armed:
            self._event("disarmed", text=why)
        if self.mission.pause():
            self._send_mission_current()
        self.touchdown.cancel()
        self.ground.airborne = False

    def _on_violation(self, violation, wall_s: float) -> None:
        kind = str(getattr(violation.kind, "value", violation.kind))
        value, limit = float(violation.value), float(violation.limit)
        t_ns = round(float(violation.time_s) * 1e9)
        self.events.append(VehicleEvent(t_ns, "violation", text=kind, data=(value, limit)))
        if wall_s - self._violation_text_wall.get(kind, -np.inf) >= 1.0:  # 1 Hz of wall time
            self._violation_text_wall[kind] = wall_s
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL,
                             f"Safety: {kind} {value:.3g} > {limit:.3g}")

    def _watchdogs(self, wall_s: float) -> None:
        # sim time: with the lockstep, sim time only runs this far past the last setpoint
        # once the stream has also been silent for a while in wall time
        if self.mode == Mode.GUIDED and self.offboard.lost(self.t_s):
            self._end_stream("setpoint stream lost", Mode.LOITER)
            self._failsafe(Failsafe("Offboard setpoint stream lost: LOITER", Mode.LOITER))
        lost = self.commander.gcs_lost(self.t_s, wall_s, self.armed)
        if lost is not None:
            self._failsafe(lost)
        land = self.commander.failsafe_land(self.t_s, self.armed)
        if land is not None:
            self._failsafe(land)

    def _failsafe(self, failsafe: Failsafe) -> None:
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL, failsafe.text)
        self._event("failsafe", text=failsafe.text)
        self.set_mode(failsafe.mode)

    # ================================================================== modes and arming
    def set_mode(self, number: int) -> Outcome:
        """Change mode (a custom mode number); the current mode again changes nothing."""
        outcome, new = self.commander.mode_request(number, self.has_mission)
        if new is None:
            return outcome
        if new == Mode.AUTO:
            if self.armed and self._missing_takeoff(self.mission_seq):
                return self._refuse_missing_takeoff()
            self._end_stream("mode AUTO", new)
            self._enter_mode(new)
            if self.armed:
                self._start_route(self.mission_seq)
            return outcome
        if new != Mode.GUIDED or self.offboard.active:
            self._end_stream(f"mode {new.name}", new)
        self._enter_mode(new)
        self.ground.takeoff_target_z = None
        self.touchdown.cancel()
        if self.mission.pause():
            self._send_mission_current()
        if not self.armed:
            return outcome
        if new == Mode.LAND:
            self._land_here()
        elif new == Mode.RTL:
            self._start_rtl()
        else:
            self.sim.set_reference(brake(self.t_s, self.reference_state()))
            if new == Mode.GUIDED:
                self.setpoint_echo = Setpoint.goto(
                    self.frame.enu_to_local_ned(brake_target(self.reference_state())))
                self.offboard.await_stream(self.t_s, self._wall_s)
        return outcome

    def _land_here(self) -> None:
        """Descend and land below the reference (LAND mode, a LAND item)."""
        ref = self.reference_state()
        self._set_surface(self.site.surface_m(*landing.landing_spot(ref),
                                              below_z_m=float(self.position_m[2])))
        self.sim.set_reference(landing.landing_reference(self.t_s, ref, self.ground_alt_m,
                                                         self.params))
        self.touchdown.start()

    def _dsm_under(self, lat_deg: float, lon_deg: float) -> float:
        """The DSM under (lat, lon), m AMSL (NaN off the map): terrain-frame altitudes."""
        x, y, _ = self.frame.geodetic_to_enu(lat_deg, lon_deg, 0.0)
        return float(self.site.terrain_map.elevation_at(float(x), float(y)))

    def _missing_takeoff(self, seq: int) -> bool:
        """AUTO from the ground at ``seq`` without a takeoff first (ArduCopter refuses it)."""
        return self._on_ground_now() and not starts_with_takeoff(self.missions.mission, seq)

    def _refuse_missing_takeoff(self) -> Outcome:
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL, MISSING_TAKEOFF)
        return Outcome(MavResult.FAILED, MISSING_TAKEOFF)

    # ================================================================== the fence
    def set_fence(self, fence: Fence | None = None, *, ceiling_m: float | None = None) -> None:
        """Enforce ``fence`` (its zones; None: none) under ``ceiling_m`` (m AMSL, the
        configured ceiling, as ArduCopter's FENCE_ALT_MAX parameter: a fence upload carries
        no ceiling). Logged as ``/mission/fence``."""
        if ceiling_m is not None:
            self.fence_ceiling_m = float(ceiling_m)
        zones = fence if fence is not None else Fence()
        ceiling = zones.ceiling_m if zones.ceiling_m is not None else self.fence_ceiling_m
        local = LocalFence.from_fence(zones, self.frame)
        local = LocalFence(local.circles, local.polygons, ceiling)
        self.fence = None if local.is_empty else local
        self.events.append(VehicleEvent(self.t_ns, "fence", data=(
            local.to_payload() if self.fence is not None else None)))

    def _check_fence(self) -> None:
        """A breach while flying (not already returning or landing): RTL to the nearest
        rally point or home, a STATUSTEXT and a ``fence_breach`` event (AC_Fence's RTL
        action)."""
        if (self.fence is None or not self.armed or not self.ground.airborne
                or self.mode in (Mode.RTL, Mode.LAND)):
            return
        why = self.fence.breach(self.position_m)
        if why is None:
            return
        target, name = return_point(self.position_m, self.home_m, self.rally, self.frame,
                                    self.home.alt_m)
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Fence breach: {why}")
        self._event("fence_breach", mode=Mode.RTL.name, text=f"{why}; RTL to {name}")
        self._rtl_target = (target, name)
        self.set_mode(Mode.RTL)
        self._rtl_target = None

    def _start_rtl(self) -> None:
        if self._rtl_target is not None and self._rtl_target[1] != "home":
            # a rally point: it lands on what is under it
            target = np.asarray(self._rtl_target[0], float)
            z = self.site.surface_m(float(target[0]), float(target[1]),
                                    below_z_m=float(target[2]))
            dest = np.array([target[0], target[1], z])
        else:
            z, dest = self.home.alt_m, self.home_m  # it lands at home
        self._set_surface(z)
        plan = landing.rtl_plan(self.t_s, self.reference_state(), dest, self.params,
                                self.default_speed_m_s, self.terrain_grid)
        if plan.terrain_limited:
            self._statustext(mavlink.MAV_SEVERITY_INFO,
                             f"RTL: climbing to {plan.cruise_z_m:.1f} m to clear terrain")
        if plan.leaves_map:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "RTL: path home leaves the terrain map")
        self.sim.set_reference(plan.trajectory)
        self.touchdown.start()

    def _enter_mode(self, new: Mode) -> None:
        if new != Mode.AUTO:
            self._aim(None)  # the ROI belongs to the mission
        if self.commander.enter(new):
            self._event("mode", mode=new.name)
            self._statustext(mavlink.MAV_SEVERITY_INFO, f"Mode {new.name}")

    def prearm_failure(self) -> str | None:
        """Why arming would be refused now (None = ready)."""
        return self.commander.prearm_failure(self.has_mission, self._on_ground_now())

    def arm(self) -> Outcome:
        """Arm (rotors to hover thrust at once); AUTO starts its route, GUIDED waits for a stream."""
        if self.armed:
            return Outcome(MavResult.ACCEPTED)
        outcome = self.commander.arm_request(self.armed, self.has_mission, self._on_ground_now())
        if (outcome.accepted and self.mode == Mode.AUTO and self.has_mission
                and self._missing_takeoff(self.mission_seq)):
            outcome = Outcome(MavResult.FAILED, MISSING_TAKEOFF)
        if not outcome.accepted:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"PreArm: {outcome.text}")
            return outcome
        self.sim.armed = True
        self._hold_here()
        self._event("armed")
        self._statustext(mavlink.MAV_SEVERITY_INFO, "Arming motors")
        if self.mode == Mode.AUTO:
            self._start_route(self.mission_seq)
        elif self.mode == Mode.GUIDED:
            self.offboard.await_stream(self.t_s, self._wall_s)
        return outcome

    def disarm(self, why: str = "", force: bool = False) -> Outcome:
        """Disarm (in the air only when ``force``d); ``why`` goes into the log's event."""
        if not self.armed:
            return Outcome(MavResult.ACCEPTED)
        outcome = self.commander.disarm_request(self.armed, self._on_ground_now(), force)
        if not outcome.accepted:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Disarm refused: in air")
            return outcome
        self.sim.armed = False
        self._hold_here()
        self.mission.pause()
        self.touchdown.cancel()
        self._end_stream("disarmed")
        self._event("disarmed", text=why)
        self._statustext(mavlink.MAV_SEVERITY_INFO, "Disarming motors")
        return outcome

    # the former private names, for callers that drive a Vehicle directly (tests/test_wind.py)
    _arm = arm
    _disarm = disarm

    def takeoff(self, alt_m: float, absolute: bool = False) -> Outcome:
        """NAV_TAKEOFF to ``alt_m`` (AMSL when ``absolute``, else above the ground)."""
        if not self.armed:
            return Outcome(MavResult.FAILED, "not armed")
        if self.mode == Mode.AUTO and self.mission.state == MissionState.ACTIVE:
            # a takeoff retried or re-ordered after the mission started must not abort it
            # (ArduCopter refuses a user takeoff in AUTO too)
            return Outcome(MavResult.FAILED, "mission running")
        # above the surface under it (the pad's height, not its hover offset)
        ground_z = self.site.ground_m(*self.position_m)
        target_z = float(alt_m) if absolute else ground_z + float(alt_m)
        if not 0.5 <= target_z - ground_z <= 500.0:
            return Outcome(MavResult.DENIED, "takeoff altitude out of range")
        ref = self.reference_state()
        target = np.array([ref[0, 0], ref[0, 1], target_z])
        echo = self.setpoint_echo
        if (self.mode == Mode.GUIDED and not self.offboard.active and echo.uses_position
                and np.allclose(echo.position_ned, self.frame.enu_to_local_ned(target),
                                atol=1e-3)):
            return Outcome(MavResult.ACCEPTED)  # the same takeoff again: keep climbing
        if self.mode != Mode.GUIDED:
            self.set_mode(Mode.GUIDED)
            ref = self.reference_state()
            target = np.array([ref[0, 0], ref[0, 1], target_z])
        duration = default_leg_duration_s(abs(target_z - ref[0, 2]), self.params,
                                          self.default_speed_m_s)
        self.sim.set_reference(transition(self.t_s, ref, target, duration))
        self.ground.takeoff_target_z = target_z
        self._end_stream("takeoff")
        self.setpoint_echo = Setpoint.goto(self.frame.enu_to_local_ned(target))
        return Outcome(MavResult.ACCEPTED)

    def _cmd_takeoff(self, p, frame):
        """COMMAND_LONG/INT NAV_TAKEOFF parameters (the former direct-drive entry)."""
        return self.adapter._cmd_takeoff(p, frame)

    # ================================================================== offboard
    def setpoint(self, req: SetpointRequest, wall_s: float) -> None:
        """A SET_POSITION_TARGET_* in GUIDED, armed: a stream sample or a goto."""
        if self.mode != Mode.GUIDED or not self.armed:
            return
        ref = self.reference_state()
        target = resolve_setpoint(req, ref[0], self.frame)
        if target is None:
            why = refusal(req, ref[0], self.frame)
            if why and wall_s - self._refusal_text_wall >= 1.0:  # 1 Hz of wall time
                self._refusal_text_wall = wall_s
                self._statustext(mavlink.MAV_SEVERITY_WARNING, why)
            return
        if target.is_stream:
            t_sample, honoured = self.offboard.sample_time(req.time_boot_ms, self.t_s)
            jerk, snap = self.offboard.feedforward(t_sample, target.accel_m_s2, honoured)
            command = stream_piece(self.t_s, t_sample, target.position_m, target.velocity_m_s,
                                   target.accel_m_s2, jerk, snap)
            was_shaping = self.offboard.shaping
            shaped = self.offboard.shape(self.t_s, ref, command, not target.uses_position,
                                         self.shaping_limits)
            if shaped.trajectory is not None:
                self.sim.set_reference(shaped.trajectory)
            if shaped.shaped and not was_shaping:
                self._statustext(mavlink.MAV_SEVERITY_INFO,
                                 f"Offboard: setpoint shaped ({shaped.duration_s:.1f} s)")
            if self.offboard.accept(t_sample, self.t_s, wall_s):
                t_ns = min(max(round(t_sample * 1e9), self._events_ns), self.t_ns)
                self._event("offboard_start", mode=Mode.GUIDED.name, t_ns=t_ns)
        else:
            prev = self.setpoint_echo
            if (prev.uses_position and not self.offboard.active
                    and np.allclose(prev.position_ned, req.position_ned, atol=1e-4)):
                self.offboard.awaiting = False
                return  # the same goto again: keep flying the transition already set
            length = float(np.linalg.norm(target.position_m - ref[0]))
            duration = default_leg_duration_s(length, self.params, self.default_speed_m_s)
            self.sim.set_reference(transition(self.t_s, ref, target.position_m, duration))
            self._end_stream("goto")
        self.setpoint_echo = target.echo(self.frame)

    def _end_stream(self, reason: str, next_mode: Mode | None = None) -> None:
        """The offboard stream (or the wait for one) is over: log ``offboard_end``."""
        if self.offboard.end():
            mode = next_mode if next_mode is not None else self.mode
            self._event("offboard_end", mode=mode.name, text=reason)

    # ================================================================== mission / AUTO
    def on_mission_replies(self, replies: list) -> None:
        """Send the mission server's replies, then act on its events and texts."""
        self.outbox.extend(replies)
        for ev in self.missions.drain_events():
            mission = isinstance(ev, (MissionUploaded, MissionCleared)) and ev.mission_type == 0
            if (mission and isinstance(ev, MissionUploaded) and self.mission.active is not None
                    and self.mission.same_items(self.missions.mission)):
                # the mission being flown, uploaded again (a retry): keep flying it
                self._event("mission_uploaded", text=f"{ev.count} items (unchanged)")
                self._send_mission_current()
                continue
            if mission and self.mission.active is not None:
                # the route being flown no longer exists: stop and hold, let the GCS decide
                self._statustext(mavlink.MAV_SEVERITY_WARNING, "Mission changed in flight: LOITER")
                self.set_mode(Mode.LOITER)
            if mission and isinstance(ev, MissionUploaded):
                self.mission.load(self.missions.mission)
                self._event("mission_uploaded", text=f"{ev.count} items")
                self._send_mission_current()
            elif mission:
                self.mission.clear()
                self._send_mission_current()
            elif isinstance(ev, SetCurrentRequest):
                self.set_current(ev.seq)
            elif isinstance(ev, (MissionUploaded, MissionCleared)):
                self._fence_or_rally_changed(ev.mission_type)
        for severity, text in self.missions.status_texts:
            self._statustext(severity, text)
        self.missions.status_texts.clear()

    def _fence_or_rally_changed(self, mission_type: int) -> None:
        items = self.missions.missions.get(mission_type, ())
        try:
            if mission_type == MAV_MISSION_TYPE_FENCE:
                self.set_fence(items_to_fence(items, home_alt_m=self.home.alt_m))
            elif mission_type == MAV_MISSION_TYPE_RALLY:
                self.rally = items_to_rally(items, home_alt_m=self.home.alt_m)
        except FenceError as exc:  # stored and returned as sent, but not enforced
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Fence not enforced: {exc}")

    def mission_start(self, first: int) -> Outcome:
        """MISSION_START from ``first`` (0 = the current seq, or 1 after completion)."""
        m = self.mission
        if not m.flyable:
            return Outcome(MavResult.FAILED, "no mission to fly")
        if self.mode == Mode.AUTO and m.state == MissionState.ACTIVE:
            # already flying it: a repeated or re-ordered START (DO_SET_MODE + START, a
            # retry) changes nothing, whatever its first item (ArduPilot ignores it too)
            return Outcome(MavResult.ACCEPTED)
        if first > 0:
            if first >= len(self.missions.mission):
                return Outcome(MavResult.DENIED, f"mission seq {first} out of range")
            m.seq = first
        elif m.state == MissionState.COMPLETE:
            m.seq = 1
        if self.mode == Mode.AUTO and self.armed:
            if self._missing_takeoff(m.seq):
                return self._refuse_missing_takeoff()
            self._start_route(m.seq)
            return Outcome(MavResult.ACCEPTED)
        return self.set_mode(Mode.AUTO)

    def set_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT; False when out of range."""
        count = len(self.missions.mission)
        if not 0 <= seq < count:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Mission seq {seq} out of range")
            return False
        seq = max(seq, 1) if count > 1 else seq
        active = self.mission.active
        if (self.mode == Mode.AUTO and self.armed and active is not None
                and auto.first_waypoint_seq(self.mission.route, seq) == active.current_seq):
            # the item being flown to already: a retry must not restart its leg
            self._send_mission_current()
            return True
        self.mission.seq = seq
        if self.mode == Mode.AUTO and self.armed:
            self._start_route(self.mission.seq)
        elif self.mission.state == MissionState.COMPLETE:
            self.mission.state = MissionState.NOT_STARTED
        self._send_mission_current()
        return True

    def _start_route(self, start_seq: int) -> None:
        active = self.mission.start(start_seq, frame=self.frame, ref=self.reference_state(),
                                    t_s=self.t_s, params=self.params, delta_m=self.delta_m,
                                    speed_m_s=self.default_speed_m_s)
        if active is None:
            if self.mission.ending is not None:
                self._fly_route_end()
                self._send_mission_current()
            return
        self.sim.set_reference(active.trajectory)
        self._event("mission_start", seq=self.mission.seq)
        self._aim(self.mission.route.roi_in_effect(self._route_index(active.seqs[0])))
        if active.fallback:
            # the certified non-stop curve cannot be flown from here: say what is flown
            text = f"Spline: full stops, {active.fallback}"
            self._statustext(mavlink.MAV_SEVERITY_WARNING, text)
            self._event("spline_fallback", seq=self.mission.seq, text=active.fallback)
        self.events.append(VehicleEvent(self.t_ns, "plan", data=auto.plan_record(
            active, t_ns=self.t_ns, params=self.params, law=self.law, delta_m=self.delta_m)))
        self._send_mission_current()

    def _progress_route(self) -> None:
        for ev in self.mission.advance(self.t_s, self.position_m):
            if isinstance(ev, auto.RouteComplete):
                if self.mission.ending is not None:
                    self._fly_route_end()
                else:
                    self._event("mission_complete", seq=self.mission.seq)
                    self._statustext(mavlink.MAV_SEVERITY_INFO,
                                     "Mission complete: holding (LOITER)")
                    self._enter_mode(Mode.LOITER)
            elif isinstance(ev, auto.WaypointReached):
                end = self.mission.route.end
                if end is not None and ev.seq == end.seq:
                    continue  # a LAND item's place: it is reached on touchdown
                self.outbox.append(mavlink.MAVLink_mission_item_reached_message(ev.seq))
                self._event("waypoint_reached", seq=ev.seq)
            else:
                self._statustext(mavlink.MAV_SEVERITY_WARNING,
                                 f"Missed waypoint {ev.seq} by {ev.distance_m:.2f} m")
            if isinstance(ev, auto.RouteComplete):
                self._aim(None)
            elif ev.next_seq is not None:
                route = self.mission.route
                if route.roi_geo:  # a DO_SET_ROI before the next NAV item: from now on
                    change = route.roi_geo[self._route_index(ev.next_seq)]
                    if change is not None:
                        self._aim(None if np.isnan(change[0]) else change)
            if isinstance(ev, auto.RouteComplete) or ev.next_seq is not None:
                self._send_mission_current()

    def _route_index(self, seq: int) -> int:
        return self.mission.route.seqs.index(seq)

    def _aim(self, roi: tuple[float, float, float] | None) -> None:
        """Yaw toward ``roi`` (lat, lon, alt), or without one keep the heading flown now
        (ArduCopter's AUTO_YAW_ROI and its hold; turns at ATC_SLEW_YAW)."""
        if roi == self._roi:
            return
        self._roi = roi
        if roi is None:
            self.sim.set_yaw(heading_rad=float(self.sim.state.euler_rad[2]))
            self._event("roi", text="none")
            return
        x, y, _ = self.frame.geodetic_to_enu(roi[0], roi[1], self.home.alt_m)
        self.sim.set_yaw(roi_m=(float(x), float(y)))
        self._event("roi", text=f"{roi[0]:.7f},{roi[1]:.7f}")

    def _fly_route_end(self) -> None:
        """The LAND or RTL item after the last waypoint, flown in AUTO as ArduCopter's
        ModeAuto does (land below, or RTL to home); complete on touchdown."""
        end = self.mission.ending
        self._event("route_end", seq=end.seq, text=end.action.value)
        if end.action is RouteEndAction.LAND:
            self._statustext(mavlink.MAV_SEVERITY_INFO, "Mission: landing")
            self._land_here()
        else:
            self._statustext(mavlink.MAV_SEVERITY_INFO, "Mission: RTL")
            self._start_rtl()

    def _route_end_landed(self) -> None:
        """Touchdown after a LAND/RTL item: that item is reached and the mission complete."""
        seq = self.mission.landed() if self.mode == Mode.AUTO else None
        if seq is None:
            return
        self.outbox.append(mavlink.MAVLink_mission_item_reached_message(seq))
        self._event("waypoint_reached", seq=seq)
        self._event("mission_complete", seq=seq)
        self._statustext(mavlink.MAV_SEVERITY_INFO, "Mission complete: landed")
        self._send_mission_current()

    # ================================================================== messages
    def handle(self, msg, wall_s: float) -> None:
        """Process one incoming, already-parsed MAVLink message (:mod:`sim.adapter`)."""
        self._wall_s = wall_s
        self.adapter.handle(msg, wall_s)

    def poll(self, wall_s: float) -> None:
        """Wall-clock housekeeping: mission-protocol timeouts."""
        replies = self.missions.poll(wall_s)
        if replies or self.missions.status_texts:
            self.on_mission_replies(replies)

    def heartbeat(self):
        """HEARTBEAT now (the loop sends it at 1 Hz of wall time)."""
        return self.adapter.heartbeat()

    def _event(self, name: str, *, seq: int | None = None, mode: str = "", text: str = "",
               t_ns: int | None = None) -> None:
        t_ns = self.t_ns if t_ns is None else int(t_ns)
        self._events_ns = max(self._events_ns, t_ns)
        self.events.append(VehicleEvent(t_ns, name, seq=seq, mode=mode, text=text))

    def _statustext(self, severity: int, text: str) -> None:
        self.outbox.append(mavlink.MAVLink_statustext_message(severity, text[:50].encode()))
        self.events.append(VehicleEvent(self.t_ns, "statustext", text=text, data=int(severity)))

    def _send_mission_current(self) -> None:
        self.outbox.append(build_message("MISSION_CURRENT", self.snapshot()))

    def landed_state(self) -> LandedState:
        return landing.landed_state(self.ground, self.touchdown, self._on_ground_now())

    def snapshot(self) -> TelemetrySnapshot:
        st, block, sp = self.sim.state, self._last_block, self.setpoint_echo
        omega = (np.asarray(block.omega_body_rad_s[-1]) if block is not None
                 and len(block.t_s) else np.zeros(3))
        health = SENSORS_PRESENT
        if not self.armed and self.prearm_failure() is not None:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        return TelemetrySnapshot(
            time_boot_ms=self.t_ns // 1_000_000, frame=self.frame,
            position_m=np.asarray(st.position_m, float),
            velocity_m_s=np.asarray(st.velocity_m_s, float),
            euler_rad=np.asarray(st.euler_rad, float), omega_body_rad_s=omega,
            rotor_speed_rad_s=np.asarray(self.sim.rotor_speed_rad_s, float),
            rotor_speed_max_rad_s=self.params.rotor_speed_max_rad_s,
            thrust_n=float(st.thrust_n), weight_n=self.params.weight_n,
            home_m=self.home_m, home_geo=self.home.as_tuple(), armed=self.armed,
            on_ground=bool(self.sim.on_ground), landed_state=int(self.landed_state()),
            custom_mode=int(self.mode), system_status=0, sensors_health=health,
            mission_seq=int(self.mission_seq),
            mission_total=max(len(self.missions.mission) - 1, 0),
            mission_state=int(self.mission_state), in_auto=self.mode == Mode.AUTO,
            target_frame=int(sp.frame), target_type_mask=int(sp.type_mask),
            target_position_ned=np.asarray(sp.position_ned, float),
            target_velocity_ned=np.asarray(sp.velocity_ned, float),
            target_accel_ned=np.asarray(sp.accel_ned, float))

    def telemetry(self, wall_s: float) -> list:
        """The periodic messages due now."""
        names = self.streams.due(self.t_s, wall_s)
        if not names:
            return []
        snap = self.snapshot()
        return [m for m in (build_message(name, snap) for name in names) if m is not None]

    def drain(self) -> tuple[list, list[VehicleEvent]]:
        """Take the pending outgoing messages and events."""
        out, self.outbox = self.outbox, []
        events, self.events = self.events, []
        return out, events

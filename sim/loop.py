"""The simulate loop: sim time, speed-up, wall-clock heartbeat, telemetry, logging.

Clock
-----
Sim time is integer nanoseconds advanced in chunks of ``SitlConfig.chunk_s`` (20 ms = 20
physics steps at 1 kHz). With ``--speedup N`` a chunk runs when the wall clock says sim
time is due (``sim = sim0 + N (wall - wall0)``; if the host falls more than 0.25 s of sim
time behind, the anchor is moved rather than bursting to catch up). With ``--speedup max``
chunks run back to back. Between chunks (and while waiting) the socket is polled, so
protocol replies and the 1 Hz HEARTBEAT stay on wall time whatever the speed-up.

At ``--speedup max`` the loop's own cost per chunk (vehicle logic, polling, streams,
logging) would exceed the physics, so while the vehicle's per-chunk logic provably has
nothing to do (:meth:`SitlVehicle._quiet_horizon_s`: disarmed on the ground; hovering or
flying an AUTO leg airborne before the leg's arrival time; armed for an AUTO start on
the ground until the chunk that lifts off, found after the batch; never in GUIDED,
landing, a failsafe or gusts) up to ``_MAX_BATCH_CHUNKS`` chunks run in one
``Vehicle.step``, still sampled and bounded chunk by chunk
(``Simulator.extrema_per_stride``), ending at the first chunk boundary at or after the
next time the logic could act. The socket is polled between batches (a batch of 2 s of
sim time takes 2-4 ms of wall time), and the streams, timed in sim time but capped at
50 Hz of wall time, are wall-capped at that speed anyway; so the log, the telemetry and
the replies are those of chunk-by-chunk stepping.
For ``_LINK_BUSY_S`` of wall time after a message arrives a step takes at most
``_LINK_BUSY_CHUNKS`` chunks (0.1 s of sim time, 0.1-0.2 ms of wall time), so a mission
transfer runs at the ground's pace.

Logging (``--log``)
-------------------
One sample per chunk (the log's ``sample_period_s`` = chunk_s), block extrema per chunk
(maxima over every physics step, stamped at the chunk's end), every MAVLink message in and
out, vehicle events, violations, ``/mission/plan`` at each mission start and
``/terrain/grid`` once when the mission has terrain. Time stamps are sim time. Blocks are
handed to the log in batches (``_FLUSH_CHUNKS`` / ``_FLUSH_WALL_S``): FlightLog's cost is
mostly per call, and at ``--speedup max`` logging one block at a time would cost more
than simulating it. Where a process may be forked (Linux, a process of one thread: the
``qpsfly sitl`` command) the log is a :class:`~qpsfly.telemetry.log_process.LogProcess`:
the loop checks and hands over, a writer process encodes, compresses and writes, the same
bytes. A write the OS refuses (disk full) stops the log by itself
(:class:`~qpsfly.telemetry.FlightLog`); the loop says so once, on stderr and as a
STATUSTEXT, and flies on (the file so far reads with ``qpsfly check --recover``).
"""

from __future__ import annotations

import math
import operator
import sys
import threading
import time
from pathlib import Path

import numpy as np

from qpsfly import __version__
from qpsfly.frames import LocalFrame
from sim.adapter import MAV_COMP_ID_AUTOPILOT1
from sim.config import DEFAULT_HOME, SitlConfig, SitlError
from sim.endpoint import MavlinkEndpoint
from sim.streams import STREAMS
from sim.vehicle import Mode, Vehicle

__all__ = ["SitlVehicle"]

# Blocks go to FlightLog.samples() in batches (its cost is mostly per call): at most
# _FLUSH_CHUNKS chunks (10 s of sim time, however many step calls made them), and no block
# waits longer than _FLUSH_WALL_S of wall time (what a SIGKILL can lose on top of the chunk
# being built).
_FLUSH_CHUNKS = 500
_FLUSH_WALL_S = 0.25
_LIVE_FLUSH_WALL_S = 0.02  # with --foxglove: the live view's 50 Hz of wall time
# what the log takes of each SimResult block, in FlightLog.samples() order
_SAMPLE_FIELDS = operator.attrgetter(
    "t_s", "position_m", "velocity_m_s", "euler_rad", "omega_body_rad_s", "thrust_n",
    "reference", "rotor_speed_rad_s", "rotor_command_rad_s")
_MAX_LAG_S = 0.25
_LOCKSTEP_POLL_S = 0.005
# at --speedup max, most chunks stepped at once while the vehicle logic is quiet (2 s of
# sim time: 2-4 ms of wall time between socket polls; each step call costs ~50 us of
# Python around the kernel, 4x less per sim second than at 0.5 s)
_MAX_BATCH_CHUNKS = 100
# for this long after a message arrives, at most _LINK_BUSY_CHUNKS chunks per step (the
# socket polled after each step, 0.1-0.2 ms of wall time apart): a mission transfer or
# command exchange goes at the ground's pace, not one reply per 2 s batch
_LINK_BUSY_S = 0.005
_LINK_BUSY_CHUNKS = 5
# armed on the ground at an AUTO start, a step stops at the chunk that lifts off by stepping
# the batch again from its start (Vehicle.step): short batches waste less of it
_LIFT_OFF_BATCH_CHUNKS = 25

#: Line colours of the planned route (blue) and the flown path (orange), RGBA 0..1.
PLANNED_RGBA = (0.2, 0.5, 1.0, 1.0)
FLOWN_RGBA = (1.0, 0.55, 0.1, 1.0)
#: The MAVLink messages a ground station sends this vehicle and the vehicle sends, whose
#: /mavlink/... channels the live view creates before a viewer connects.
MAVLINK_IN_TYPES = (
    "HEARTBEAT", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED",
    "SET_POSITION_TARGET_GLOBAL_INT", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
    "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK",
    "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
    "REQUEST_DATA_STREAM", "SYSTEM_TIME",
)
MAVLINK_OUT_TYPES = tuple(s.name for s in STREAMS) + (
    "HEARTBEAT", "COMMAND_ACK", "STATUSTEXT", "MISSION_ACK", "MISSION_COUNT",
    "MISSION_ITEM_INT", "MISSION_REQUEST_INT", "MISSION_ITEM_REACHED", "PARAM_VALUE",
    "AUTOPILOT_VERSION",
)
#: Sim seconds between two points of the flown path, and points per line entity.
FLOWN_PATH_STEP_S = 0.2
FLOWN_PATH_ENTITY_POINTS = 50


class SitlVehicle:
    """One SITL vehicle: :class:`sim.vehicle.Vehicle` behind a UDP endpoint.

    Parameters
    ----------
    config : SitlConfig

    Use :meth:`run` (blocking) with a ``threading.Event`` to stop it; tests run it in a
    thread, the CLI in the main thread with signal handlers setting the event.
    """

    def __init__(self, config: SitlConfig):
        self.config = config
        self.mission = None
        if config.mission_path is not None:
            from qpsfly.mission import load_mission

            self.mission = load_mission(config.mission_path)
        m = self.mission
        home = config.home or (m.start if m is not None else DEFAULT_HOME)
        frame = m.frame if m is not None else LocalFrame(home)
        if m is not None:
            params, delta = m.qps, m.safety.delta_m
            law, rate = m.timing.control_law, m.timing.rate_hz
            dob = m.timing.disturbance_observer_rad_s
        else:
            from qpsfly.dynamics import ControlLaw, QPSParams

            params, delta, law, rate = QPSParams.compose(), 0.35, ControlLaw.SNAP_FEEDFORWARD, 1e3
            dob = 0.0
        if config.disturbance_observer_rad_s is not None:
            dob = config.disturbance_observer_rad_s
        self.frame = frame
        self.rate_hz = float(rate)
        self.environment = environment_for(config, m)
        self.terrain_map, self.terrain_error, ground_map = self._build_terrain()
        self.vehicle = Vehicle(
            params, frame, home, sysid=config.sysid, delta_m=delta, law=law, rate_hz=rate,
            gcs_timeout_s=config.gcs_timeout_s, failsafe_loiter_s=config.failsafe_loiter_s,
            offboard_timeout_s=config.offboard_timeout_s,
            default_speed_m_s=config.default_speed_m_s,
            signing_required=config.signing_key is not None,
            stream_wall_cap_hz=config.stream_wall_cap_hz,
            terrain_map=ground_map if ground_map is not None else self.terrain_map,
            rtl_map=self.terrain_map,
            footprint_m=m.safety.epsilon_m if m is not None else 0.65,
            environment=self.environment,
            rng=np.random.default_rng(config.seed),
            disturbance_observer_rad_s=dob,
            kinematic_limits=m.limits.kinematic() if m is not None else None,
        )
        self.vehicle.offboard_lockstep = config.speedup > 1.0
        if m is not None and not m.fence.fence().is_empty:
            # the mission's [fence] is enforced from the start (its ceiling is the vehicle's
            # FENCE_ALT_MAX: it stays when a fence upload replaces the zones)
            fence = m.fence.fence()
            self.vehicle.set_fence(fence, ceiling_m=fence.ceiling_m)
        self.chunk_steps = max(1, round(config.chunk_s * self.rate_hz))
        self._chunk_ns = self.chunk_steps * self.vehicle.sim.dt_ns
        self._gusty = self.environment.gust_std_m_s > 0  # gusts are set once per step call
        self.endpoint: MavlinkEndpoint | None = None
        self.ready = threading.Event()
        self.log = None
        self._samples: list = []
        self._extrema: list[tuple[np.ndarray, np.ndarray]] = []  # chunk-end ns, (k, 3)
        self._queued_chunks = 0  # chunks in the blocks queued
        # the flown path as Foxglove lines: the points of the entity being drawn, its
        # number, and the FLOWN_PATH_STEP_S tick of the last point taken
        self._path_points: list[np.ndarray] = []
        self._path_entity = 0
        self._path_tick = -math.inf
        self._flush_due_wall = 0.0
        self._flush_wall_s = _FLUSH_WALL_S if config.foxglove_port is None else _LIVE_FLUSH_WALL_S
        self.wall_elapsed_s = 0.0
        self._complaints = 0
        self._link_busy_until = -math.inf  # wall time

    # -- metadata ---------------------------------------------------------------------------
    def _metadata(self) -> dict:
        v = self.vehicle
        mission = self.mission.to_dict() if self.mission is not None else {
            "name": None, "home": list(v.home.as_tuple()),
        }
        mission["home"] = list(v.home.as_tuple())
        mission["origin"] = list(self.frame.origin.as_tuple())
        limits = {
            "rotor_speed_max_rad_s": v.params.rotor_speed_max_rad_s,
            "tracking_error_max_m": v.delta_m,
            "epsilon_m": self.mission.safety.epsilon_m if self.mission else 0.65,
            "sample_period_s": self.chunk_steps / self.rate_hz,
        }
        kin = v.kinematic_limits  # only the configured ones: the others are not applicable
        limits.update({k: x for k, x in vars(kin).items() if x is not None} if kin else {})
        return {
            "mission": mission,
            "parameters": v.params.to_dict(),
            "limits": limits,
            "run": {
                "limits": limits,  # second copy: qpsfly check compares the two
                "qpsfly_version": __version__,
                "seed": self.config.seed,
                "command": self.config.command or "qpsfly sitl",
                "sysid": self.config.sysid,
                "speedup": "max" if self.config.max_speed else self.config.speedup,
                "control_law": v.law,
                "disturbance_observer_rad_s": v.disturbance_observer_rad_s,
                "environment": self.environment.to_dict(),
                "rate_hz": self.rate_hz,
            },
        }

    def _open_log(self):
        from qpsfly.telemetry import FlightLog
        from qpsfly.telemetry.log_process import LogProcess, can_fork_writer

        # a writer process where one may be forked (the CLI); in process otherwise (a
        # SITL run in a thread of a larger program)
        path, metadata = self.config.log_path, self._metadata()
        log = None
        if can_fork_writer():
            try:
                log = LogProcess(path, metadata=metadata, frame=self.frame)
            except OSError as exc:  # fork refused (memory, process limit): log in process
                print(f"qpsfly sitl: warning: no log writer process ({exc}); logging in "
                      "process", file=sys.stderr, flush=True)
        if log is None:
            log = FlightLog(path, metadata=metadata, frame=self.frame)
        if self.terrain_map is not None:
            log.terrain_grid(0, self.terrain_map)
        elif self.terrain_error:
            log.text(0, "warning", f"terrain grid not logged: {self.terrain_error}")
        return log

    def _open_sinks(self):
        """The FlightLog (``--log``), teed to the Foxglove live view with ``--foxglove``."""
        if self.config.foxglove_port is None:
            return self._open_log() if self.config.log_path is not None else None
        from qpsfly.telemetry.live import LiveView, TeeLog

        # the view first: a port in use fails before a log file exists
        live = LiveView(self.config.foxglove_port, frame=self.frame).start()
        live.advertise_mavlink("in", MAVLINK_IN_TYPES)
        live.advertise_mavlink("out", MAVLINK_OUT_TYPES)
        print(f"qpsfly sitl: Foxglove live view on {live.url}", file=sys.stderr, flush=True)
        try:
            log = self._open_log() if self.config.log_path is not None else None
        except BaseException:
            live.stop()
            raise
        if self.terrain_map is not None:
            live.terrain_grid(0, self.terrain_map)
        return TeeLog(log, live)

    def _build_terrain(self):
        """(map, None, ground) for a mission with terrain, (None, why, None) when it fails,
        else (None, None, None).

        The map feeds the log's /terrain/grid and the vehicle's terrain-aware RTL; a SITL
        whose terrain does not build still flies (plain RTL) and says why. A mission whose
        ``[terrain] files`` is one map.tif reads it through the lazy tiled reader: ``ground``
        is then the whole tiled map (the ground under the vehicle anywhere on it, tile by
        tile) and ``map`` its window over the mission box (start and goal grown by the
        terrain margin), as an in-memory map of the same M, M_E and M_E'.
        """
        m = self.mission
        if m is None or not (m.terrain.files or m.terrain.synthetic):
            return None, None, None
        from qpsfly.errors import QpsflyError
        from qpsfly.terrain import build_mission_map
        from qpsfly.terrain.tiled import TiledMap, is_tiled_path

        try:
            files = m.terrain.files
            if len(files) == 1 and is_tiled_path(files[0]):
                ground = TiledMap.open(files[0]).layers(m.safety.clearance_m)
                window = ground.crop_around(np.vstack([m.start_enu, m.goal_enu]),
                                            margin_m=m.terrain.margin_m)
                return window, None, ground
            return build_mission_map(m), None, None
        except QpsflyError as exc:
            print(f"qpsfly sitl: warning: no terrain (plain RTL): {exc}", file=sys.stderr)
            return None, str(exc), None

    # -- logging ----------------------------------------------------------------------------
    def _log_block(self, block, t0_ns: int) -> None:
        """Queue a block of one or more chunks that started at ``t0_ns``."""
        if self.log is None or len(block.t_s) == 0:
            return
        if not self._samples:
            self._flush_due_wall = time.monotonic() + self._flush_wall_s
        self._samples.append(_SAMPLE_FIELDS(block))
        # each chunk's extrema, stamped at its end (the block's end for a cut-short one)
        ext = block.stride_extrema
        if ext is None:
            ext = np.array([[block.max_rotor_speed_rad_s, block.min_rotor_speed_rad_s,
                             block.max_tracking_error_m]])
        ends = t0_ns + self._chunk_ns * np.arange(1, len(ext) + 1, dtype=np.int64)
        np.minimum(ends, self.vehicle.t_ns, out=ends)
        self._extrema.append((ends, ext))
        self._queued_chunks += len(ext)
        if self._queued_chunks >= _FLUSH_CHUNKS or time.monotonic() >= self._flush_due_wall:
            self._flush_samples()

    def _flush_samples(self) -> None:
        if self.log is None or not self._samples:
            return
        blocks, self._samples = self._samples, []
        extrema, self._extrema = self._extrema, []
        self._queued_chunks = 0

        t_s, pos, vel, eul, omg, thrust, ref, rot, cmd = (
            np.concatenate(column) for column in zip(*blocks))
        ext = np.concatenate([e[1] for e in extrema])
        self.log.block_extrema(
            np.concatenate([e[0] for e in extrema]),
            max_rotor_speed_rad_s=ext[:, 0], min_rotor_speed_rad_s=ext[:, 1],
            max_tracking_error_m=ext[:, 2],
        )
        self.log.samples(
            np.rint(t_s * 1e9).astype(np.int64), position_m=pos, velocity_m_s=vel,
            euler_rad=eul, omega_rad_s=omg, thrust_n=thrust, reference=ref,
            rotor_speed_rad_s=rot, rotor_command_rad_s=cmd,
        )
        self._log_flown_path(t_s, pos)
        if (why := self.log.take_failure()) is not None:  # a write refused: warn once, fly on
            print(f"qpsfly sitl: warning: {why}", file=sys.stderr, flush=True)
            self.vehicle._statustext(4, f"Log stopped: {self.log.failure_reason}")  # WARNING

    def _log_flown_path(self, t_s: np.ndarray, pos: np.ndarray) -> None:
        """The flown path for Foxglove's 3D panel: a point every FLOWN_PATH_STEP_S of sim
        time, drawn as LINE_STRIP entities ``flown_path/<k>`` of FLOWN_PATH_ENTITY_POINTS
        points (each starting where the one before ends). A flush sends only the entities
        it added points to, so the log grows with the path, not with its square."""
        tick = np.floor(t_s / FLOWN_PATH_STEP_S)
        new = pos[np.diff(tick, prepend=self._path_tick) > 0]
        if not len(new):
            return
        self._path_tick = float(tick[-1])
        t_ns = int(np.rint(t_s[-1] * 1e9))
        while len(new):
            room = FLOWN_PATH_ENTITY_POINTS - len(self._path_points)
            self._path_points.extend(new[:room])
            new = new[room:]
            self.log.scene_line(t_ns, "/scene/flown_path", f"flown_path/{self._path_entity}",
                                np.array(self._path_points), FLOWN_RGBA)
            if len(self._path_points) >= FLOWN_PATH_ENTITY_POINTS:
                self._path_entity += 1
                self._path_points = [self._path_points[-1]]

    def _log_events(self, events) -> None:
        if self.log is None:
            return
        for ev in events:
            if ev.name == "plan":
                self.log.plan(ev.t_ns, ev.data)
                wps = ev.data.to_payload()["waypoints"]
                route = [self.vehicle.position_m] + [[w["x"], w["y"], w["z"]] for w in wps]
                self.log.scene_line(ev.t_ns, "/scene/planned_route", "planned_route", route,
                                    PLANNED_RGBA)
            elif ev.name == "fence":
                self.log.fence(ev.t_ns, ev.data)
            elif ev.name == "violation":
                value, limit = ev.data
                self.log.violation(ev.t_ns, ev.text, value, limit)
            elif ev.name == "statustext":
                severity = ev.data if ev.data is not None else 6
                level = "error" if severity <= 3 else "warning" if severity == 4 else "info"
                self.log.text(ev.t_ns, level, ev.text)
            else:
                self.log.event(ev.t_ns, ev.name, seq=ev.seq, mode=ev.mode, text=ev.text)

    # -- I/O --------------------------------------------------------------------------------
    def _send(self, messages) -> None:
        self.endpoint.send_many(messages)
        if self.log is not None:
            t_ns = self.vehicle.t_ns
            for msg in messages:
                self.log.mavlink(t_ns, "out", msg)

    def _flush_outbox(self) -> None:
        out, events = self.vehicle.drain()
        if out:
            self._send(out)
        if events:
            self._log_events(events)

    def _complain(self, text: str) -> None:
        """stderr, rate-limited: hostile traffic must not fill a parent's stderr pipe."""
        self._complaints += 1
        if self._complaints <= 20 or self._complaints % 1000 == 0:
            print(f"qpsfly sitl: {text} ({self._complaints} so far)", file=sys.stderr,
                  flush=True)

    def _receive(self, wall_s: float) -> None:
        messages = self.endpoint.receive()
        if messages:
            self._link_busy_until = wall_s + _LINK_BUSY_S
        for msg in messages:
            if self.log is not None and msg.get_type() != "BAD_DATA":
                try:
                    self.log.mavlink(self.vehicle.t_ns, "in", msg)
                except Exception as exc:  # noqa: BLE001 - an unloggable message is still handled
                    self._complain(f"not logged {msg.get_type()}: {exc}")
            try:
                self.vehicle.handle(msg, wall_s)
            except Exception as exc:  # noqa: BLE001 - one message must not kill the vehicle
                self._complain(f"ignored {msg.get_type()}: {type(exc).__name__}: {exc}")
        self.vehicle.poll(wall_s)
        self._flush_outbox()

    # -- the loop ---------------------------------------------------------------------------
    def run(self, stop_event: threading.Event | None = None) -> int:
        """Run until ``stop_event`` is set or ``duration_s`` of sim time has passed."""
        stop = stop_event or threading.Event()
        cfg = self.config
        # the first step after a fresh install compiles the physics for seconds: done before
        # the endpoint exists, so the first heartbeat means the vehicle can answer
        self.vehicle.warm_up()
        self.endpoint = MavlinkEndpoint(
            cfg.sysid, MAV_COMP_ID_AUTOPILOT1, cfg.outputs, signing_key=cfg.signing_key,
            bind_host=cfg.bind_host,
        )
        try:
            self.log = self._open_sinks()
            self.ready.set()
            self._loop(stop)
        finally:
            try:
                if self.log is not None:
                    self._flush_samples()
                    self.log.close()
            finally:
                self.endpoint.close()
        return 0

    def _quiet_horizon_s(self) -> float:
        """Sim time (s) before which the vehicle's per-chunk logic cannot act; -inf if it may.

        ``Vehicle.step`` after each chunk looks for takeoff and landing, waypoints reached,
        a touchdown to disarm on, failsafes and the offboard watchdog and lockstep. None of
        them can fire while the vehicle is disarmed and resting on the ground, or armed,
        airborne and neither landing, taking off, in a failsafe nor in GUIDED -- in AUTO
        only until the next waypoint's arrival time (a waypoint counts as reached from
        then on) -- and, over terrain or in a fence, with the reference well clear of
        them (``Vehicle.clear_until_s``; the batch is verified after). Armed in AUTO on
        the ground, a batch of up to ``_LIFT_OFF_BATCH_CHUNKS`` runs and ``Vehicle.step``
        cuts it at the chunk that lifts off. Gusts are held over a step call, so a gusty
        vehicle is stepped chunk by chunk too.
        """
        v = self.vehicle
        if self._gusty:
            return -math.inf
        if not v.armed:
            quiet = v.sim.on_ground and not v.ground.airborne
            return math.inf if quiet else -math.inf
        mode = v.mode
        lifting_off = not v.ground.airborne and mode == Mode.AUTO
        if (mode == Mode.GUIDED or not (v.ground.airborne or lifting_off)
                or v.touchdown.landing or v.ground.takeoff_target_z is not None
                or v.commander.critical):
            return -math.inf
        horizon = math.inf
        if lifting_off:
            horizon = v.t_s + _LIFT_OFF_BATCH_CHUNKS * self._chunk_ns * 1e-9 - 1e-9
        if mode == Mode.AUTO:
            active = v.active
            if active is None or active.next_index >= len(active.seqs):
                return -math.inf
            horizon = min(horizon, active.arrivals_s[active.next_index] - 1e-9)
        if v.site.terrain_map is not None or v.fence is not None:
            # a crash into the DSM and a fence breach are looked for after every chunk:
            # batched only where the reference is well clear of both (and the batch
            # verified after, Vehicle.step)
            chunk_s = self._chunk_ns * 1e-9
            end = min(horizon, v.t_s + _MAX_BATCH_CHUNKS * chunk_s)
            horizon = min(horizon, v.clear_until_s(end, chunk_s))
        return horizon

    def _batch_chunks(self, end_s: float | None) -> int:
        """How many chunks the next ``Vehicle.step`` may run at ``--speedup max``."""
        v = self.vehicle
        t_s = v.t_s
        horizon = self._quiet_horizon_s()
        if end_s is not None:
            horizon = min(horizon, end_s - 1e-9)
        if horizon <= t_s:
            return 1
        chunk_s = self._chunk_ns * 1e-9
        # end at the first chunk boundary at or after the horizon, where chunk-by-chunk
        # stepping would first look
        n = math.ceil((horizon - t_s) / chunk_s) if math.isfinite(horizon) else (
            _MAX_BATCH_CHUNKS)
        return max(1, min(n, _MAX_BATCH_CHUNKS))

    def _loop(self, stop: threading.Event) -> None:
        cfg = self.config
        v = self.vehicle
        chunk_s = self.chunk_steps / self.rate_hz
        wall0 = time.monotonic()
        sim0 = v.t_s
        next_heartbeat = wall0
        end_s = None if cfg.duration_s is None else v.t_s + cfg.duration_s
        while not stop.is_set():
            wall = time.monotonic()
            if wall >= next_heartbeat:
                self._send([v.heartbeat()])
                next_heartbeat = max(next_heartbeat + 1.0, wall + 0.5)
            self._receive(wall)
            if end_s is not None and v.t_s >= end_s - 1e-9:
                break
            n_chunks = 1
            if cfg.max_speed:
                n_chunks = self._batch_chunks(end_s)
                if wall < self._link_busy_until:
                    n_chunks = min(n_chunks, _LINK_BUSY_CHUNKS)
            due = cfg.max_speed or v.t_s + chunk_s <= sim0 + (wall - wall0) * cfg.speedup + 1e-9
            held = due and not v.may_advance(n_chunks * chunk_s, wall)
            if held and n_chunks > 1:
                n_chunks = 1
                held = not v.may_advance(chunk_s, wall)
            if due and not held:
                if not cfg.max_speed and (sim0 + (wall - wall0) * cfg.speedup) - v.t_s > (
                    _MAX_LAG_S
                ):
                    wall0, sim0 = wall, v.t_s  # host too slow: re-anchor, do not burst
                t0_ns = v.t_ns
                # sampled and bounded chunk by chunk however many chunks run (the
                # simulator is rebuilt after a fault, so set on every step)
                v.sim.extrema_per_stride = True
                block = v.step(n_chunks * self.chunk_steps, wall,
                               record_stride=self.chunk_steps)
                self._log_block(block, t0_ns)
                telemetry = v.telemetry(wall)
                if telemetry:
                    self._send(telemetry)
                self._flush_outbox()
                continue
            if held:
                # offboard lockstep: wait for the next setpoint; re-anchor the pacing so
                # the held time is not made up in a burst afterwards
                next_event = wall + _LOCKSTEP_POLL_S
                wall0, sim0 = wall, v.t_s
                telemetry = v.telemetry(wall)  # keep reporting the (held) clock
                if telemetry:
                    self._send(telemetry)
            else:
                next_event = wall0 + (v.t_s + chunk_s - sim0) / cfg.speedup
            timeout = min(next_heartbeat, next_event) - time.monotonic()
            if timeout > 0:
                self.endpoint.wait(min(timeout, 0.05))
        self.wall_elapsed_s = time.monotonic() - wall0


#: Body drag assumed for ``--wind`` / ``--gust`` when nothing gives one, N s/m.
DEFAULT_WIND_DRAG_N_S_M = 0.3


def environment_for(config: SitlConfig, mission):
    """The mission's ``[environment]`` with the ``--wind/--gust/--drag`` overrides."""
    from dataclasses import replace

    from qpsfly.mission import EnvironmentSpec

    env = mission.environment if mission is not None else EnvironmentSpec()
    if config.wind_m_s is not None:
        env = replace(env, wind_m_s=tuple(float(w) for w in config.wind_m_s))
    if config.gust_std_m_s is not None:
        env = replace(env, gust_std_m_s=float(config.gust_std_m_s))
    if config.drag_n_s_m is not None:
        env = replace(env, drag_n_s_m=float(config.drag_n_s_m))
    windy = any(env.wind_m_s) or env.gust_std_m_s > 0
    if windy and env.drag_n_s_m == 0.0:
        if config.drag_n_s_m is not None:
            raise SitlError("--drag 0: wind acts through the body drag; give --drag > 0")
        env = replace(env, drag_n_s_m=DEFAULT_WIND_DRAG_N_S_M)
    return env


def run_sitl(config: SitlConfig, stop_event: threading.Event | None = None) -> int:
    """Build and run a vehicle (convenience for tests and the CLI)."""
    return SitlVehicle(config).run(stop_event)


def check_log_path(path: Path | None) -> None:
    """Refuse a log path whose directory does not exist (before any socket opens)."""
    if path is not None and not Path(path).parent.exists():
        raise SitlError(f"{path}: directory {Path(path).parent} does not exist")

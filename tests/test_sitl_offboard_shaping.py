"""Velocity commands a ground station streams in GUIDED (MAVSDK's set_velocity_ned, a
joystick): the SITL as its own process over real UDP. A 15 m/s step from hover is shaped
into a jerk-limited acceleration towards it and flown within the rotor bound; a setpoint
with NaN is refused with a STATUSTEXT (the shaping itself is unit-tested in
tests/test_sim_offboard.py)."""

from __future__ import annotations

import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sitl_support import RawGcs, free_udp_port, start_sitl_process, stop_process

from qpsfly.frames import GeoPoint

HOME = GeoPoint(32.2318344, -110.9543101, 753.0)
HOME_ARG = f"{HOME.lat_deg},{HOME.lon_deg},{HOME.alt_m}"
SYSID = 48
VELOCITY_ONLY = 0b110111000111  # position, acceleration and yaw ignored
S_MAX, DELTA = 400.0, 0.35


def _velocity(gcs: RawGcs, stamp_ms: int, v_ned) -> None:
    gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
        stamp_ms, SYSID, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, *v_ned,
        0, 0, 0, 0, 0))


def _stream(gcs: RawGcs, v_ned, until_ms: int) -> int:
    """Answer each clock report with a sample at the vehicle's time (20 ms of vehicle time
    apart), as the lockstep at --speedup max expects; the number sent."""
    sent, last, seen, last_new = 0, -1_000, -1, time.monotonic()
    deadline = time.monotonic() + 120
    while seen < until_ms:
        assert time.monotonic() < deadline, "vehicle clock stopped"
        times = [m.time_boot_ms for m in gcs.poll_one_batch()
                 if m.get_type() in ("LOCAL_POSITION_NED", "ATTITUDE")]
        if times and max(times) > seen:
            seen, last_new = max(times), time.monotonic()
            if seen - last >= 20:
                _velocity(gcs, seen, v_ned)
                sent, last = sent + 1, seen
        elif time.monotonic() - last_new > 0.2:  # a lost datagram: the vehicle still waits
            _velocity(gcs, max(seen, 0), v_ned)
            last_new = time.monotonic()
    return sent


def test_a_15_m_s_velocity_step_from_hover_is_shaped_and_flown(tmp_path):
    from qpsfly.telemetry import open_log

    port = free_udp_port()
    log = tmp_path / "shaping.mcap"
    gcs = RawGcs(port, target_system=SYSID)
    proc = start_sitl_process(port, "--sysid", str(SYSID), "--speedup", "max", "--home",
                              HOME_ARG, "--log", str(log))
    try:
        gcs.wait_heartbeat(30)
        gcs.start_heartbeats()
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000)
        assert gcs.set_mode(mavlink.COPTER_MODE_GUIDED).result == 0
        assert gcs.arm().result == 0
        assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0).result == 0
        assert gcs.recv_sim("GLOBAL_POSITION_INT", 30, lambda m: m.relative_alt > 4990)
        gcs.collect(0.3)  # hovering: the takeoff has settled
        t0 = gcs.vehicle_ms
        gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
            t0, SYSID, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, float("nan"),
            0, 0, 0, 0, 0, 0, 0))
        refused = gcs.recv("STATUSTEXT", 5, lambda m: m.text.startswith("Setpoint refused"))
        assert refused is not None and "not finite" in refused.text
        sent = _stream(gcs, (15.0, 0.0, 0.0), t0 + 14_000)  # north at 15 m/s for 14 s
        assert sent >= 200  # >= 20 Hz of vehicle time once the stream has started
        fast = gcs.recv("LOCAL_POSITION_NED", 3)
        assert abs(fast.vx - 15.0) < 0.05 and abs(fast.vy) < 0.05 and abs(fast.vz) < 0.05
        hb = gcs.wait_heartbeat()
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == mavlink.COPTER_MODE_GUIDED
        assert gcs.set_mode(mavlink.COPTER_MODE_LOITER).result == 0
    finally:
        gcs.close()
        rc, err = stop_process(proc)
    assert rc == 0, err
    data = open_log(log)
    names = [e.event for e in data.events]
    assert "disarmed" not in names and "failsafe" not in names
    texts = [m["text"] for m in data.topic("/mavlink/out/STATUSTEXT").messages]
    assert any(t.startswith("Offboard: setpoint shaped") for t in texts), texts
    rotors = data.topic("/actuators/rotor_speeds")
    assert np.max(rotors.field("speeds_rad_s")) <= S_MAX
    assert np.max(rotors.field("commanded_rad_s")) <= S_MAX
    extrema = data.topic("/safety/extrema")
    assert np.nanmax(extrema.field("max_rotor_speed_rad_s")) <= S_MAX
    assert np.nanmax(extrema.field("max_tracking_error_m")) <= DELTA
    state = data.topic("/vehicle/state")
    v = state.field("velocity_m_s")
    assert np.hypot(v[:, 0], v[:, 1]).max() <= 15.0 + 0.05  # the speed limit, no overshoot
    start = next(e.t_ns for e in data.events if e.event == "offboard_start")
    assert np.abs(v[state.t_ns >= start, 2]).max() < 0.05  # level: the command's vz = 0

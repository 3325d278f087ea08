"""A ground station that repeats itself: the SITL as its own process, a raw pymavlink client
over real UDP retrying every command of an AUTO flight (as after a lost ACK) and sending
them out of order. None of it may change the flight: the mission flies once, on time,
within the tracking bound and the rotor bound (the unit tests of each part are in
tests/test_sim_commander.py and tests/test_sim_auto.py)."""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sitl_support import RawGcs, free_udp_port, start_sitl_process, stop_process

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.protocol.mission_items import plan_to_items

HOME = GeoPoint(32.2318344, -110.9543101, 753.0)
HOME_ARG = f"{HOME.lat_deg},{HOME.lon_deg},{HOME.alt_m}"
SYSID = 47


def _retry_everything(gcs: RawGcs, seq: int, items) -> None:
    """Every command that starts something, again, as a retrying GCS sends it."""
    for cmd, params in ((mavlink.MAV_CMD_DO_SET_MODE,
                         (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mavlink.COPTER_MODE_AUTO)),
                        (mavlink.MAV_CMD_MISSION_START, (0, 0)),
                        (mavlink.MAV_CMD_MISSION_START, (1, 0)),  # re-ordered: from the top
                        (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,)),
                        (mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, (seq,))):
        ack = gcs.command(cmd, *params)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, cmd
    gcs.send(mavlink.MAVLink_set_mode_message(
        SYSID, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mavlink.COPTER_MODE_AUTO))
    gcs.send(mavlink.MAVLink_mission_set_current_message(SYSID, 1, seq))
    assert gcs.upload(items) == mavlink.MAV_MISSION_ACCEPTED  # the same mission again


def test_retried_and_reordered_commands_do_not_change_an_auto_flight(tmp_path):
    from qpsfly.telemetry import open_log

    port = free_udp_port()
    log = tmp_path / "retries.mcap"
    gcs = RawGcs(port, target_system=SYSID)
    # paced: a retry "at 6 s" must reach the vehicle while it still flies that leg (at
    # --speedup max the whole 12 s mission takes a few ms of wall time)
    proc = start_sitl_process(port, "--sysid", str(SYSID), "--speedup", "5", "--home",
                              HOME_ARG, "--log", str(log))
    h = LocalFrame(HOME).to_enu(HOME)
    pos = h + np.array([[0, 0, 0], [0, 0, 4], [8, 0, 4], [8, 8, 4]], float)
    items = plan_to_items(Plan(origin=HOME, positions_enu=pos, arrival_times_s=[0, 4, 8, 12]))
    try:
        gcs.wait_heartbeat(30)
        gcs.start_heartbeats()
        assert gcs.upload(items) == 0
        assert gcs.arm().result == 0
        assert gcs.set_mode(mavlink.COPTER_MODE_AUTO).result == 0
        gcs.wait_vehicle_time(0)  # a first time_boot_ms (paced: it may not have come yet)
        start_ms = gcs.vehicle_ms
        for at_s in (0.5, 6.0):  # during the climb, and on the second leg
            gcs.wait_vehicle_time(start_ms + int(at_s * 1000))
            current = gcs.recv("MISSION_CURRENT", 3)
            _retry_everything(gcs, current.seq, items)
        done = gcs.recv_sim("MISSION_CURRENT", 30.0, lambda m: m.mission_state == 5)
        assert done is not None, "mission never completed"
        hb = gcs.wait_heartbeat()
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == mavlink.COPTER_MODE_LOITER
    finally:
        gcs.close()
        rc, err = stop_process(proc)
    assert rc == 0, err
    data = open_log(log)
    names = [e.event for e in data.events]
    assert names.count("mission_start") == 1 and len(data.topic("/mission/plan")) == 1
    assert "failsafe" not in names and names.count("disarmed") == 0
    start = next(e.t_ns for e in data.events if e.event == "mission_start")
    arrivals = [(e.t_ns - start) / 1e9 for e in data.events if e.event == "waypoint_reached"]
    assert np.allclose(arrivals, [4, 8, 12], atol=0.03)
    extrema = data.topic("/safety/extrema")
    assert np.nanmax(extrema.field("max_tracking_error_m")) <= 0.35
    assert np.nanmax(extrema.field("max_rotor_speed_rad_s")) <= 400.0
    state = data.topic("/vehicle/state")
    assert np.linalg.norm(state.field("position_m")[-1] - pos[-1]) < 0.05

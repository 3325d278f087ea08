"""SITL interop tests: the vehicle runs in a thread (SitlVehicle.run), a raw pymavlink
ground station talks to it over real UDP sockets on 127.0.0.1.

Each test gets its own port and sysid. Flights use short missions at ``--speedup max``;
their waits are counted in the vehicle's reported time (``RawGcs.recv_sim``), with a wall
clock guard only against a hang. Each part's logic (commands, modes, failsafes, AUTO,
offboard, landing) is unit-tested without sockets in tests/test_sim_*.py.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sitl_support import RawGcs, free_udp_port

from qpsfly.frames import GeoPoint
from qpsfly.plan import Plan
from qpsfly.protocol.mission_items import MissionItem, plan_to_items
from sim.config import SitlConfig
from sim.loop import SitlVehicle

HOME = GeoPoint(32.2318344, -110.9543101, 753.0)
_SYSIDS = itertools.count(21)
DELTA = 0.35


class Rig:
    """An in-process vehicle plus a ground station on its output port."""

    def __init__(self, tmp_path, *, speedup=math.inf, log=False, key=None, gcs_key="same",
                 **cfg):
        self.sysid = next(_SYSIDS)
        port = free_udp_port()
        self.log_path = tmp_path / f"sitl{self.sysid}.mcap" if log else None
        self.config = SitlConfig(home=HOME, outputs=(("127.0.0.1", port),), sysid=self.sysid,
                                 speedup=speedup, log_path=self.log_path, signing_key=key,
                                 **cfg)
        self.gcs = RawGcs(port, target_system=self.sysid,
                          signing_key=key if gcs_key == "same" else gcs_key)
        self.sitl = SitlVehicle(self.config)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.sitl.run, args=(self.stop,), daemon=True)
        self.thread.start()
        self.gcs.wait_heartbeat()

    @property
    def home_enu(self):
        return self.sitl.vehicle.frame.to_enu(HOME)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=10)
        self.gcs.close()
        assert not self.thread.is_alive()

    def plan(self, offsets, times):
        pos = self.home_enu + np.asarray(offsets, float)
        return Plan(origin=HOME, positions_enu=pos, arrival_times_s=np.asarray(times, float))

    def mode(self):
        return self.gcs.wait_heartbeat().custom_mode


@pytest.fixture
def rig(tmp_path):
    rigs = []

    def make(**kw):
        r = Rig(tmp_path, **kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


SQUARE = ([[0, 0, 0], [0, 0, 4], [8, 0, 4], [8, 8, 4]], [0, 4, 8, 12])


# -- identity ---------------------------------------------------------------------------------

def test_identity_autopilot_version_sys_status_home(rig):
    r = rig()
    hb = r.gcs.wait_heartbeat()
    assert hb.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR,
                                       mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 0 and hb.system_status == mavlink.MAV_STATE_STANDBY

    ack = r.gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    ver = r.gcs.recv("AUTOPILOT_VERSION", 3)
    for bit in (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2):
        assert ver.capabilities & bit, bit

    st = r.gcs.recv("SYS_STATUS", 3)
    for bits in (st.onboard_control_sensors_present, st.onboard_control_sensors_health):
        assert bits & 0x20 and bits & 0x10000000  # GPS, pre-arm check passes (landed)

    r.gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    home = r.gcs.recv("HOME_POSITION", 3)
    assert (home.latitude, home.longitude) == (322318344, -1109543101)
    assert home.altitude == 753000
    ext = r.gcs.recv("EXTENDED_SYS_STATE", 3)
    assert ext.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    # parameters (read-only) and MAVLink FTP (NAKed at once: MAVProxy falls back to params)
    r.gcs.send(mavlink.MAVLink_param_request_list_message(r.sysid, 1))
    pv = r.gcs.recv("PARAM_VALUE", 3, lambda m: m.param_id == "SYSID_THISMAV")
    assert pv is not None and pv.param_value == r.sysid and pv.param_count >= 5
    ftp_open = bytearray(251)
    ftp_open[0:2] = (7).to_bytes(2, "little")
    ftp_open[3], ftp_open[4] = 4, 18  # OpenFileRO, name length
    ftp_open[12:30] = b"@PARAM/param.pck\x00\x00"
    r.gcs.send(mavlink.MAVLink_file_transfer_protocol_message(0, r.sysid, 1, list(ftp_open)))
    nak = r.gcs.recv("FILE_TRANSFER_PROTOCOL", 3)
    assert nak is not None and list(nak.payload[:6]) == [8, 0, 0, 129, 1, 4]
    assert nak.payload[12] == 10  # ERR_FileNotFound
    # every message comes from the MAVLink 2 wire, with our sysid
    assert all(m.get_srcSystem() == r.sysid for m in r.gcs.received)
    assert all(m.get_msgbuf()[0] == 0xFD for m in r.gcs.received[-20:])


# -- mission protocol ------------------------------------------------------------------------

def test_mission_upload_download_int_float_batched(rig):
    r = rig()
    items = plan_to_items(r.plan(*SQUARE))
    assert r.gcs.upload(items) == mavlink.MAV_MISSION_ACCEPTED
    got, n = r.gcs.download(batch=5, reverse=True)  # MAVProxy-style: 5 at once, any order
    assert n == len(items) and got == items
    cur = r.gcs.recv("MISSION_CURRENT", 3)
    assert (cur.seq, cur.total, cur.mission_state) == (1, len(items) - 1, 2)  # NOT_STARTED

    # float MISSION_ITEM (pymavlink mavwp style) gives the same quantised mission back
    rel = plan_to_items(r.plan([[0, 0, 0], [3, 0, 2], [3, 4, 2]], [0, 3, 6]), relative_alt=True)
    assert r.gcs.upload(rel, float_items=True) == mavlink.MAV_MISSION_ACCEPTED
    got, n = r.gcs.download(batch=1)
    # float32 lat/lon on the wire (~1e-5 deg): what the vehicle stores is what it received
    from dataclasses import replace

    def f32_e7(e7):
        return int(np.rint(float(np.float32(e7 / 1e7)) * 1e7))

    expected = [replace(it, x=f32_e7(it.x), y=f32_e7(it.y)) if it.is_global else it
                for it in rel]
    assert got == expected

    # legacy MISSION_REQUEST is answered with MISSION_ITEM_INT
    r.gcs.send(mavlink.MAVLink_mission_request_message(r.sysid, 1, 2, 0))
    m = r.gcs.recv("MISSION_ITEM_INT", 3, lambda m: m.seq == 2)
    assert m is not None and MissionItem.from_message(m) == expected[2]


def test_mission_clear_and_set_current(rig):
    r = rig()
    items = plan_to_items(r.plan(*SQUARE))
    assert r.gcs.upload(items) == 0
    r.gcs.send(mavlink.MAVLink_mission_set_current_message(r.sysid, 1, 4))
    assert r.gcs.recv("MISSION_CURRENT", 3, lambda m: m.seq == 4) is not None
    ack = r.gcs.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 6)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert r.gcs.recv("MISSION_CURRENT", 3, lambda m: m.seq == 6) is not None
    ack = r.gcs.command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 99)
    assert ack.result == mavlink.MAV_RESULT_DENIED

    r.gcs.send(mavlink.MAVLink_mission_clear_all_message(r.sysid, 1, 0))
    ack = r.gcs.recv("MISSION_ACK", 3)
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert r.gcs.recv("MISSION_CURRENT", 3, lambda m: m.mission_state == 1) is not None
    got, n = r.gcs.download()
    assert n == 0 and got == []
    ack = r.gcs.set_mode(3)  # AUTO without a mission
    assert ack.result == mavlink.MAV_RESULT_FAILED


def test_aborted_upload_keeps_old_mission(rig):
    r = rig()
    old = plan_to_items(r.plan(*SQUARE))
    assert r.gcs.upload(old) == 0
    new = plan_to_items(r.plan([[0, 0, 0], [5, 5, 5]], [0, 5]))

    # 1. the ground station cancels half way
    r.gcs.send(mavlink.MAVLink_mission_count_message(r.sysid, 1, len(new), 0))
    req = r.gcs.recv("MISSION_REQUEST_INT", 3)
    r.gcs.send(new[req.seq].to_message(r.gcs.mav, r.sysid, 1))
    assert r.gcs.recv("MISSION_REQUEST_INT", 3, lambda m: m.seq == 1) is not None
    r.gcs.send(mavlink.MAVLink_mission_ack_message(
        r.sysid, 1, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0))
    assert r.gcs.download()[0] == old

    # 2. out-of-order item: dropped and re-requested
    r.gcs.send(mavlink.MAVLink_mission_count_message(r.sysid, 1, len(new), 0))
    assert r.gcs.recv("MISSION_REQUEST_INT", 3, lambda m: m.seq == 0) is not None
    r.gcs.send(new[2].to_message(r.gcs.mav, r.sysid, 1))
    assert r.gcs.recv("MISSION_REQUEST_INT", 3, lambda m: m.seq == 0) is not None

    # 3. ... and then the ground station goes silent: re-requests, then a cancel ACK (its
    # wall-clock timing: tests/test_sim_adapter.py)
    ack = r.gcs.recv("MISSION_ACK", 30)
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    repeats = [m for m in r.gcs.received if m.get_type() == "MISSION_REQUEST_INT"]
    assert len(repeats) >= 5
    assert r.gcs.download()[0] == old


def test_mission_error_acks(rig):
    r = rig()
    old = plan_to_items(r.plan(*SQUARE))
    assert r.gcs.upload(old) == 0

    def count(n, mission_type=0):
        r.gcs.send(mavlink.MAVLink_mission_count_message(r.sysid, 1, n, mission_type))
        return r.gcs.recv({"MISSION_ACK", "MISSION_REQUEST_INT"}, 3)

    assert count(20000).type == mavlink.MAV_MISSION_NO_SPACE
    assert count(3, mission_type=7).type == mavlink.MAV_MISSION_UNSUPPORTED

    bad_z = list(old[:3])
    bad_z[1] = MissionItem(1, 6, 16, 0, 1, 0, 0.35, 0, 0, 322318344, -1109543101, math.nan)
    assert r.gcs.upload(bad_z) == mavlink.MAV_MISSION_INVALID_PARAM7
    bad_frame = [old[0], MissionItem(1, mavlink.MAV_FRAME_LOCAL_NED, 16, 0, 1, 0, 0, 0, 0,
                                     10, 10, -5)]
    assert r.gcs.upload(bad_frame) == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    bad_lat = [old[0], MissionItem(1, 6, 16, 0, 1, 0, 0, 0, 0, 950000000, 0, 5)]
    assert r.gcs.upload(bad_lat) == mavlink.MAV_MISSION_INVALID_PARAM5_X

    r.gcs.send(mavlink.MAVLink_mission_request_int_message(r.sysid, 1, 500, 0))
    assert r.gcs.recv("MISSION_ACK", 3).type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    assert r.gcs.download()[0] == old  # every failure left the mission intact

    # a second ground station cannot interleave its own upload
    other = RawGcs(free_udp_port(), sysid=200, target_system=r.sysid)
    try:
        r.gcs.send(mavlink.MAVLink_mission_count_message(r.sysid, 1, 3, 0))
        assert r.gcs.recv("MISSION_REQUEST_INT", 3) is not None
        other.vehicle_addr = r.gcs.vehicle_addr
        other.send(mavlink.MAVLink_mission_count_message(r.sysid, 1, 3, 0))
        ack = other.recv("MISSION_ACK", 3)
        assert ack is not None and ack.type == mavlink.MAV_MISSION_DENIED
    finally:
        other.close()


# -- flights ----------------------------------------------------------------------------------

def _extrema(log_path):
    from qpsfly.telemetry import open_log

    data = open_log(log_path)
    err = data.topic("/safety/extrema").field("max_tracking_error_m")
    return data, float(np.nanmax(err))


def test_auto_flight_reaches_goal_with_item_reached(rig):
    r = rig(log=True)
    r.gcs.start_heartbeats()
    plan = r.plan(*SQUARE)
    items = plan_to_items(plan)
    assert r.gcs.upload(items) == 0
    assert r.gcs.arm().result == 0
    assert r.gcs.set_mode(mavlink.COPTER_MODE_AUTO).result == 0
    # DO_SET_MODE + MISSION_START (as `qpsfly fly` sends both) must not restart the mission
    assert r.gcs.command(mavlink.MAV_CMD_MISSION_START, 0, 0).result == 0
    done = r.gcs.recv_sim("MISSION_CURRENT", 30.0, lambda m: m.mission_state == 5)
    assert done is not None, "mission never completed"  # a 12 s mission
    # Everything the GCS received, including what arrived while it waited for a command's
    # ACK (a fast vehicle may reach the first waypoint by then).
    reached = [m.seq for m in r.gcs.received if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [3, 5, 7]  # the takeoff (1) is done at once at home
    assert r.mode() == mavlink.COPTER_MODE_LOITER
    v = r.sitl.vehicle
    goal = plan.positions_enu[-1]
    assert np.linalg.norm(v.position_m - goal) < 0.05
    r.close()
    data, max_err = _extrema(r.log_path)
    assert max_err <= DELTA
    plans = data.topic("/mission/plan").messages
    assert len(plans) == 1
    t_rel = [w["t"] for w in plans[0]["waypoints"]]
    assert np.allclose(t_rel, [4, 8, 12], atol=1e-3)
    events = data.events
    names = [e.event for e in events]
    # leg timing recovered from DO_CHANGE_SPEED: each arrival at its planned time
    start = next(e.t_ns for e in events if e.event == "mission_start")
    arrivals = [(e.t_ns - start) / 1e9 for e in events if e.event == "waypoint_reached"]
    assert np.allclose(arrivals, [4, 8, 12], atol=0.03)
    for needed in ("armed", "mode", "mission_uploaded", "mission_start", "takeoff",
                   "waypoint_reached", "mission_complete"):
        assert needed in names, needed
    assert data.has_topic("/mavlink/in/MISSION_ITEM_INT")
    assert data.has_topic("/mavlink/out/HEARTBEAT")


def _stream_setpoints(r, traj, t_start_s, t_end_s, rate_hz=20.0, stop_after_s=None):
    """Send pos+vel+acc setpoints of ``traj`` paced by the vehicle's clock (time_boot_ms)."""
    from qpsfly.frames import enu_to_ned

    frame = r.sitl.vehicle.frame
    sent = 0
    last_t = -1.0
    deadline = time.monotonic() + 60
    t_now = None
    while time.monotonic() < deadline:
        for m in r.gcs.poll_one_batch():
            if m.get_type() in ("LOCAL_POSITION_NED", "ATTITUDE"):
                t_now = m.time_boot_ms / 1000.0
        if t_now is None:
            continue
        if t_now >= t_end_s or (stop_after_s is not None and t_now >= stop_after_s):
            return sent, t_now
        if t_now - last_t >= 1.0 / rate_hz - 0.011:  # clock ticks in 20 ms chunks
            ref = traj.evaluate(t_now + 0.02)  # aim at where the vehicle will be
            p = frame.enu_to_local_ned(ref[0])
            vel, acc = enu_to_ned(ref[1]), enu_to_ned(ref[2])
            r.gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
                int(t_now * 1000), r.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110000000000,
                *p, *vel, *acc, 0, 0))
            sent += t_now >= t_start_s
            last_t = t_now
    raise AssertionError("vehicle clock stopped")


def test_offboard_lockstep_at_max_speedup(rig):
    """At --speedup max the vehicle waits for a stream paced by its own clock."""
    from qpsfly.dynamics import PiecewisePolynomial

    r = rig(log=True)
    r.gcs.start_heartbeats()
    r.gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                  mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000)
    assert r.gcs.arm().result == 0
    assert r.gcs.set_mode(mavlink.COPTER_MODE_GUIDED).result == 0
    # the vehicle runs flat out until the stream starts: start the trajectory well after
    # the newest clock report (the setpoints before t0 hold the start point)
    r.gcs.collect(0.2)
    t0 = max(m.time_boot_ms for m in r.gcs.received
             if m.get_type() == "LOCAL_POSITION_NED") / 1000.0 + 5.0
    h = r.home_enu
    waypoints = np.array([h, h + [0, 0, 4], h + [8, -3, 4]])
    traj = PiecewisePolynomial.from_waypoints(waypoints, [t0, t0 + 3, t0 + 7])
    sent, _ = _stream_setpoints(r, traj, t0, t0 + 7.5)
    # ~25 Hz of vehicle time though it runs flat out (without the lockstep a client this
    # slow would get one setpoint per several sim seconds in); margin for a loaded host
    assert sent >= 15 * 7.5
    assert r.gcs.recv("HEARTBEAT", 5, lambda m: m.custom_mode == 5) is not None
    r.gcs.collect(0.3)
    assert np.linalg.norm(r.sitl.vehicle.position_m - waypoints[-1]) < 0.1
    r.close()
    _, max_err = _extrema(r.log_path)
    assert max_err <= DELTA


def _settled_clock_ns(vehicle, quiet_s=0.15, timeout_s=3.0):
    """The vehicle's sim time once it has stood still for quiet_s of wall time, or None."""
    deadline = time.monotonic() + timeout_s
    last, since = vehicle.t_ns, time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.01)
        now_ns = vehicle.t_ns
        if now_ns != last:
            last, since = now_ns, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return now_ns
    return None


def test_offboard_answer_driven_stream_at_max_speedup(rig):
    """--speedup max: armed in GUIDED the vehicle waits for the stream; each setpoint is
    applied at its own time_boot_ms (not its arrival, which lags at this speed-up), the
    vehicle never runs more than 50 ms past the newest one, and the stream's window is
    logged as offboard_start / offboard_end."""
    from qpsfly.dynamics import PiecewisePolynomial
    from qpsfly.frames import enu_to_ned
    from qpsfly.mavlink.offboard import SetpointPacer

    clock_types = {"LOCAL_POSITION_NED", "ATTITUDE"}
    r = rig(log=True)
    r.gcs.start_heartbeats()
    assert r.gcs.arm().result == 0
    assert r.gcs.set_mode(mavlink.COPTER_MODE_GUIDED).result == 0
    t0_ms = r.gcs.recv(clock_types, 3).time_boot_ms  # the first report after the ACK
    v = r.sitl.vehicle
    held_ns = _settled_clock_ns(v)  # the report may predate the hold by a chunk or two
    assert held_ns is not None, "the vehicle clock never stopped without a stream"
    r.gcs.collect(0.3)  # < 1 s of wall time: still waiting for a stream
    assert v.t_ns == held_ns
    h = r.home_enu
    waypoints = np.array([h, h + [0, 0, 4], h + [8, -3, 4]])
    traj = PiecewisePolynomial.from_waypoints(waypoints, [0.0, 3.0, 7.0])

    def send(stamp_ms):
        ref = traj.evaluate((stamp_ms - t0_ms) / 1000.0)
        r.gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
            stamp_ms, r.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110000000000,
            *v.frame.enu_to_local_ned(ref[0]), *enu_to_ned(ref[1]), *enu_to_ned(ref[2]),
            0, 0))

    pacer = SetpointPacer(t0_ms, t0_ms + 8000, 20)
    send(t0_ms)
    seen, last_new = t0_ms, time.monotonic()
    deadline = time.monotonic() + 90
    while not pacer.done:
        assert time.monotonic() < deadline, "vehicle clock stopped"
        times = [m.time_boot_ms for m in r.gcs.poll_one_batch() if m.get_type() in clock_types]
        if times and max(times) > seen:
            seen, last_new = max(times), time.monotonic()
            stamp = pacer.answer(seen)
            if stamp is not None:
                send(stamp)
        elif time.monotonic() - last_new > 0.2:  # a lost datagram: the vehicle still waits
            send(pacer.last_ms)
            last_new = time.monotonic()
    assert r.gcs.set_mode(mavlink.COPTER_MODE_LOITER).result == 0
    r.gcs.collect(0.3)
    assert np.linalg.norm(v.position_m - waypoints[-1]) < 0.05
    r.close()

    data, max_err = _extrema(r.log_path)
    assert max_err <= DELTA
    events = [(e.event, e.mode) for e in data.events if e.event != "statustext"]
    assert events == [("armed", ""), ("mode", "GUIDED"), ("offboard_start", "GUIDED"),
                      ("takeoff", ""), ("offboard_end", "LOITER"), ("mode", "LOITER")]
    by_name = {e.event: e.t_ns for e in reversed(data.events)}  # the first of each
    assert by_name["offboard_start"] == t0_ms * 1_000_000  # the first setpoint's stamp
    # it waited within 50 ms of the mode change; t = 0 is a report from after it
    assert 0 <= held_ns - by_name["mode"] <= 50_000_000
    assert by_name["mode"] <= by_name["offboard_start"] <= held_ns
    sp = data.topic("/mavlink/in/SET_POSITION_TARGET_LOCAL_NED")
    stamps_ns = np.array([m["time_boot_ms"] for m in sp.messages], dtype=np.int64) * 1_000_000
    # >= 20 Hz of vehicle time (50 Hz here), and the vehicle never ran 50 ms past a stamp
    assert np.diff(np.unique(stamps_ns)).max() <= 20_000_000
    assert np.all(sp.t_ns - stamps_ns >= 0)
    assert np.all(sp.t_ns - stamps_ns <= 50_000_000)
    # the vehicle's reference is the client's trajectory at the vehicle's own time: a
    # reference extrapolated from each arrival would lead it by 20-40 ms (~0.1 m here)
    ref = data.topic("/setpoint/state")
    window = (ref.t_ns >= by_name["offboard_start"]) & (ref.t_ns <= stamps_ns.max())
    want = traj.sample((ref.t_ns[window] - by_name["offboard_start"]) / 1e9)[:, 0]
    assert np.abs(ref.field("position_m")[window] - want).max() < 2e-3
    state = data.topic("/vehicle/state")
    window = (state.t_ns >= by_name["offboard_start"]) & (state.t_ns <= stamps_ns.max())
    flown = state.field("position_m")[window]
    want = traj.sample((state.t_ns[window] - by_name["offboard_start"]) / 1e9)[:, 0]
    assert np.linalg.norm(flown - want, axis=1).max() <= DELTA


# -- security and hostile input ------------------------------------------------------------

def test_signing_refuses_unsigned_arm(rig):
    key = hashlib.sha256(b"qpsfly test key").digest()
    r = rig(key=key, gcs_key=None)  # the ground station has no key
    hb = r.gcs.wait_heartbeat()
    assert hb.get_msgbuf()[2] & 0x01  # the vehicle signs what it sends
    ack = r.gcs.arm()
    assert ack.result == mavlink.MAV_RESULT_DENIED
    assert not r.gcs.wait_heartbeat().base_mode & 128
    # read-only requests still work unsigned
    assert r.gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148).result == 0

    wrong = RawGcs(free_udp_port(), sysid=201, target_system=r.sysid,
                   signing_key=hashlib.sha256(b"wrong").digest())
    good = RawGcs(free_udp_port(), sysid=202, target_system=r.sysid, signing_key=key)
    try:
        for c in (wrong, good):
            c.vehicle_addr = r.gcs.vehicle_addr
        assert wrong.arm().result == mavlink.MAV_RESULT_DENIED
        ack = good.arm()
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack._signed
    finally:
        wrong.close()
        good.close()
    assert r.gcs.recv("HEARTBEAT", 3, lambda m: m.base_mode & 128) is not None


def test_hostile_inputs_leave_it_running(rig):
    r = rig()
    rng = np.random.default_rng(5)
    for _ in range(200):
        r.gcs.send_bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8)
                         .tobytes())
    # random bytes that start like MAVLink 2 frames, truncated and CRC-broken frames
    good = mavlink.MAVLink_command_long_message(r.sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    buf = bytearray(good.pack(r.gcs.mav))
    r.gcs.send_bytes(bytes(buf[:7]))
    buf[-1] ^= 0xFF
    r.gcs.send_bytes(bytes(buf))
    for _ in range(50):
        junk = bytes([0xFD]) + rng.integers(0, 256, 40, dtype=np.uint8).tobytes()
        r.gcs.send_bytes(junk)
    # a command for another system: ignored, no ACK, not armed
    r.gcs.send(mavlink.MAVLink_command_long_message(r.sysid + 1, 1, 400, 0, 1, 0, 0, 0, 0,
                                                    0, 0))
    assert r.gcs.recv("COMMAND_ACK", 1.0) is None
    # NaN parameters
    assert r.gcs.command(400, math.nan).result == mavlink.MAV_RESULT_DENIED
    assert r.gcs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, math.nan).result == (
        mavlink.MAV_RESULT_DENIED)
    assert r.gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, math.inf, math.nan).result == (
        mavlink.MAV_RESULT_DENIED)
    # out-of-range seqs: download far beyond the end, set-current beyond the end,
    # an upload item with a seq beyond the count (dropped, the expected one re-requested)
    r.gcs.send(mavlink.MAVLink_mission_request_int_message(r.sysid, 1, 65535, 0))
    assert r.gcs.recv("MISSION_ACK", 3).type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    r.gcs.send(mavlink.MAVLink_mission_set_current_message(r.sysid, 1, 9999))
    r.gcs.send(mavlink.MAVLink_mission_count_message(r.sysid, 1, 2, 0))
    assert r.gcs.recv("MISSION_REQUEST_INT", 3, lambda m: m.seq == 0) is not None
    r.gcs.send(mavlink.MAVLink_mission_item_int_message(
        r.sysid, 1, 40000, 6, 16, 0, 1, 0, 0, 0, 0, 1, 1, 5, 0))
    assert r.gcs.recv("MISSION_REQUEST_INT", 3, lambda m: m.seq == 0) is not None
    # NaN float MISSION_ITEM coordinates and NaN setpoints in GUIDED
    r.gcs.send(mavlink.MAVLink_mission_item_message(
        r.sysid, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, math.nan, math.nan, 5, 0))
    ack = r.gcs.recv("MISSION_ACK", 3)
    assert ack.type == mavlink.MAV_MISSION_INVALID_PARAM5_X
    assert r.gcs.set_mode(mavlink.COPTER_MODE_GUIDED).result == 0
    assert r.gcs.arm().result == 0
    r.gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, r.sysid, 1, 1, 0, math.nan, 0, -3, math.inf, 0, 0, 0, 0, 0, 0, 0))
    r.gcs.collect(0.3)
    v = r.sitl.vehicle
    assert np.all(np.isfinite(v.position_m))
    # still alive: heartbeats and commands answered
    assert r.gcs.wait_heartbeat(3) is not None
    assert r.gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148).result == 0
    assert r.thread.is_alive()
    assert r.sitl.endpoint.bad_packets > 0


def test_takeoff_rtl_lands_and_disarms(rig):
    r = rig(log=True)
    r.gcs.start_heartbeats()
    assert r.gcs.set_mode(mavlink.COPTER_MODE_GUIDED).result == 0
    assert r.gcs.arm().result == 0
    ack = r.gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert r.gcs.recv_sim("EXTENDED_SYS_STATE", 30,
                          lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR) is not None
    assert r.gcs.recv_sim("GLOBAL_POSITION_INT", 30, lambda m: m.relative_alt > 3950) is not None
    # disarming in the air is refused without the force magic
    assert r.gcs.arm(False).result == mavlink.MAV_RESULT_FAILED
    # a goto setpoint (position only), then RTL: back to home, land, disarm
    p = r.sitl.vehicle.frame.enu_to_local_ned(r.home_enu + [3, 4, 4])
    r.gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, r.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000, *p, 0, 0, 0, 0, 0, 0, 0, 0))
    assert r.gcs.recv_sim("LOCAL_POSITION_NED", 60,
                          lambda m: abs(m.x - 4) + abs(m.y - 3) < 0.05)
    assert r.gcs.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == 0
    assert r.gcs.recv("HEARTBEAT", 30, lambda m: m.custom_mode == 6 and not m.base_mode & 128)
    v = r.sitl.vehicle
    assert np.linalg.norm(v.position_m - r.home_enu) < 0.1
    r.close()
    data, max_err = _extrema(r.log_path)
    assert max_err <= DELTA
    names = [e.event for e in data.events]
    assert names.count("takeoff") == 1 and names.count("landed") == 1
    assert names[-1] == "disarmed"


def test_safety_violation_reported(rig):
    r = rig(log=True)
    # 20 m in 1.5 s: far beyond the rotor limit
    items = plan_to_items(r.plan([[0, 0, 0], [0, 0, 3], [20, 0, 3]], [0, 3, 4.5]))
    assert r.gcs.upload(items) == 0
    assert r.gcs.arm().result == 0
    assert r.gcs.set_mode(mavlink.COPTER_MODE_AUTO).result == 0
    text = r.gcs.recv_sim("STATUSTEXT", 30, lambda m: m.text.startswith("Safety:"))
    assert text is not None and text.severity == mavlink.MAV_SEVERITY_CRITICAL
    assert "rotor_speed" in text.text or "tracking_error" in text.text
    r.gcs.collect(0.5)
    r.close()
    from qpsfly.telemetry import open_log

    violations = open_log(r.log_path).topic("/safety/violations").messages
    assert violations and any(v["kind"].startswith("rotor_speed") for v in violations)

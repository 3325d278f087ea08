"""sim.adapter: real MAVLink 2 frames packed and parsed in process (no sockets), handed to a
Vehicle with the wall time the test chooses."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sim_support import Wire, make_vehicle, square_items

from qpsfly.protocol.enums import CopterMode as Mode
from sim.adapter import CAPABILITIES

KEY = hashlib.sha256(b"qpsfly test key").digest()


def _types(out):
    return [m.get_type() for m in out]


def _text(m) -> str:
    return m.text.decode() if isinstance(m.text, bytes) else m.text


def _telemetry_for(v, sim_s):
    """Types of the telemetry ``sim_s`` seconds of chunks send (wall time = sim time)."""
    names = []
    t_end = v.t_s + sim_s
    while v.t_s < t_end - 1e-9:
        v.step(20, v.t_s)
        names += _types(v.telemetry(v.t_s))
    return names


def test_identity_heartbeat_and_autopilot_version():
    v = make_vehicle(sysid=7)
    hb = v.heartbeat()
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR,
                                       mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 0 and hb.system_status == mavlink.MAV_STATE_STANDBY
    wire = Wire(v)
    ack, out = wire.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    ver = next(m for m in out if m.get_type() == "AUTOPILOT_VERSION")
    assert ver.capabilities == CAPABILITIES
    for bit in (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2):
        assert ver.capabilities & bit, bit
    assert ver.uid == 0x5150_0000 + 7 and ver.flight_sw_version & 0xFF == 0xFF
    ack, out = wire.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert ack.result == 0 and "AUTOPILOT_VERSION" in _types(out)
    ack, out = wire.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    home = next(m for m in out if m.get_type() == "HOME_POSITION")
    assert (home.latitude, home.longitude, home.altitude) == (322318344, -1109543101, 753000)
    ack, out = wire.command(mavlink.MAV_CMD_GET_HOME_POSITION)
    assert ack.result == 0 and "HOME_POSITION" in _types(out)
    ack, _ = wire.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999)
    assert ack.result == mavlink.MAV_RESULT_DENIED
    assert v.arm().accepted and v.set_mode(Mode.GUIDED).accepted
    hb = v.heartbeat()
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    assert hb.custom_mode == 4 and hb.system_status == mavlink.MAV_STATE_ACTIVE


def test_command_acks():
    v = make_vehicle()
    wire = Wire(v)
    ack, _ = wire.command(31999)  # not a command this vehicle knows
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    ack, _ = wire.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5)
    assert ack.result == mavlink.MAV_RESULT_FAILED  # not armed
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_LAND)
    assert ack.result == 0
    ack, out = wire.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mavlink.MAV_RESULT_FAILED  # refused, with the reason as text
    assert any(m.get_type() == "STATUSTEXT" and _text(m).startswith("PreArm") for m in out)
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 77)
    assert ack.result == mavlink.MAV_RESULT_DENIED and v.mode == Mode.LAND
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 0, mavlink.COPTER_MODE_GUIDED)
    assert ack.result == mavlink.MAV_RESULT_DENIED  # no CUSTOM_MODE_ENABLED flag
    # COMMAND_INT works too, SET_MODE (the message) is answered with an ACK as well
    out = wire.send(mavlink.MAVLink_command_int_message(
        v.sysid, 1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, 1, mavlink.COPTER_MODE_GUIDED,
        0, 0, 0, 0, 0))
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [0]
    assert v.mode == Mode.GUIDED
    out = wire.send(mavlink.MAVLink_set_mode_message(v.sysid, 1, mavlink.COPTER_MODE_LOITER))
    ack = next(m for m in out if m.get_type() == "COMMAND_ACK")
    assert ack.command == mavlink.MAVLINK_MSG_ID_SET_MODE and ack.result == 0
    assert v.mode == Mode.LOITER
    # DO_CHANGE_SPEED sets the default speed within 0.1 .. 30 m/s
    ack, _ = wire.command(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, 5.0)
    assert ack.result == 0 and v.default_speed_m_s == 5.0
    ack, _ = wire.command(mavlink.MAV_CMD_DO_CHANGE_SPEED, 1, 31.0)
    assert ack.result == mavlink.MAV_RESULT_DENIED and v.default_speed_m_s == 5.0


def test_message_intervals_and_data_streams():
    v = make_vehicle()
    wire = Wire(v)
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    ack, _ = wire.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1)
    assert ack.result == 0 and v.streams.interval_us(att) == -1
    ack, out = wire.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, att)
    assert next(m for m in out if m.get_type() == "MESSAGE_INTERVAL").interval_us == -1
    ack, out = wire.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                            mavlink.MAVLINK_MSG_ID_HEARTBEAT)
    assert next(m for m in out if m.get_type() == "MESSAGE_INTERVAL").interval_us == 1_000_000
    ack, _ = wire.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)
    assert ack.result == mavlink.MAV_RESULT_DENIED
    assert "ATTITUDE" not in _telemetry_for(v, 1.0)
    ack, _ = wire.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0)  # 0: the default
    assert ack.result == 0 and "ATTITUDE" in _telemetry_for(v, 0.2)
    # REQUEST_DATA_STREAM (no ack): stop POSITION, start it again at 4 Hz
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert wire.send(mavlink.MAVLink_request_data_stream_message(
        v.sysid, 1, mavlink.MAV_DATA_STREAM_POSITION, 4, 0)) == []
    assert v.streams.interval_us(gpi) == -1
    assert "GLOBAL_POSITION_INT" not in _telemetry_for(v, 1.0)
    wire.send(mavlink.MAVLink_request_data_stream_message(
        v.sysid, 1, mavlink.MAV_DATA_STREAM_POSITION, 4, 1))
    assert v.streams.interval_us(gpi) == 250_000
    assert _telemetry_for(v, 1.0).count("GLOBAL_POSITION_INT") in (4, 5)


def test_parameters_are_read_only_and_ftp_is_naked():
    v = make_vehicle(sysid=9)
    wire = Wire(v)
    out = wire.send(mavlink.MAVLink_param_request_list_message(v.sysid, 1))
    values = {m.param_id: m for m in out if m.get_type() == "PARAM_VALUE"}
    assert values["SYSID_THISMAV"].param_value == 9 and len(values) >= 5
    assert all(m.param_count == len(values) for m in values.values())
    assert values["QPS_DELTA"].param_value == pytest.approx(0.35)
    out = wire.send(mavlink.MAVLink_param_request_read_message(v.sysid, 1, b"QPS_MASS", -1))
    assert [m.param_id for m in out] == ["QPS_MASS"]
    out = wire.send(mavlink.MAVLink_param_request_read_message(v.sysid, 1, b"", 0))
    assert [m.param_id for m in out] == ["SYSID_THISMAV"]
    out = wire.send(mavlink.MAVLink_param_set_message(
        v.sysid, 1, b"QPS_DELTA", 9.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert out[0].param_value == pytest.approx(0.35) and v.delta_m == 0.35  # unchanged
    assert wire.send(mavlink.MAVLink_param_request_list_message(v.sysid + 1, 1)) == []

    ftp_open = bytearray(251)
    ftp_open[0:2] = (7).to_bytes(2, "little")
    ftp_open[3], ftp_open[4] = 4, 18  # OpenFileRO, name length
    ftp_open[12:30] = b"@PARAM/param.pck\x00\x00"
    out = wire.send(mavlink.MAVLink_file_transfer_protocol_message(0, v.sysid, 1,
                                                                   list(ftp_open)))
    (nak,) = out
    assert list(nak.payload[:6]) == [8, 0, 0, 129, 1, 4]
    assert nak.payload[12] == 10  # ERR_FileNotFound
    assert (nak.target_system, nak.target_component) == (255, 190)
    terminate = bytearray(251)
    terminate[3] = 1  # TerminateSession: ACKed
    (ack,) = wire.send(mavlink.MAVLink_file_transfer_protocol_message(0, v.sysid, 1,
                                                                      list(terminate)))
    assert list(ack.payload[:6]) == [1, 0, 0, 128, 0, 1]
    other = bytearray(251)
    other[3] = 9  # an opcode without a file: Unknown
    (nak,) = wire.send(mavlink.MAVLink_file_transfer_protocol_message(0, v.sysid, 1,
                                                                      list(other)))
    assert nak.payload[12] == 7
    reply = bytearray(251)
    reply[3] = 128  # an ACK from the other side: nothing to answer
    assert wire.send(mavlink.MAVLink_file_transfer_protocol_message(0, v.sysid, 1,
                                                                    list(reply))) == []


def test_signing_gate():
    v = make_vehicle(signing_required=True)
    unsigned = Wire(v, vehicle_key=KEY)
    ack, _ = unsigned.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mavlink.MAV_RESULT_DENIED and not v.armed
    ack, _ = unsigned.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148)  # read-only: allowed
    assert ack.result == 0
    # state-changing messages other than commands are dropped without an answer
    assert unsigned.send(mavlink.MAVLink_set_mode_message(v.sysid, 1, 4)) == []
    assert v.mode == Mode.STABILIZE
    assert unsigned.send(mavlink.MAVLink_mission_count_message(v.sysid, 1, 3, 0)) == []
    wrong = Wire(v, key=hashlib.sha256(b"wrong").digest(), vehicle_key=KEY)
    ack, _ = wrong.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mavlink.MAV_RESULT_DENIED
    good = Wire(v, key=KEY, vehicle_key=KEY)
    ack, _ = good.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and v.armed


def _signed_and_spoof(v):
    """A ground station with the key, and one with the same ids (255/190) and none."""
    return Wire(v, key=KEY, vehicle_key=KEY), Wire(v, vehicle_key=KEY)


def test_with_signing_an_unsigned_heartbeat_is_no_ground_station():
    v = make_vehicle(signing_required=True)
    good, spoof = _signed_and_spoof(v)
    gcs_hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    spoof.send(gcs_hb)
    assert not v.commander.gcs_seen  # the link-loss failsafe is not armed by it
    good.send(gcs_hb, wall_s=1.0)
    assert v.commander.gcs_seen and v.commander.last_gcs_wall_s == 1.0
    spoof.send(gcs_hb, wall_s=9.0)
    assert v.commander.last_gcs_wall_s == 1.0  # nor does it keep a lost link alive


def test_with_signing_an_unsigned_request_data_stream_changes_no_rate():
    v = make_vehicle(signing_required=True)
    good, spoof = _signed_and_spoof(v)
    rates = dict(v.streams.interval_s)
    assert "ATTITUDE" in _telemetry_for(v, 1.0)
    spoof.send(mavlink.MAVLink_request_data_stream_message(
        v.sysid, 1, mavlink.MAV_DATA_STREAM_ALL, 0, 0))
    assert v.streams.interval_s == rates
    assert "ATTITUDE" in _telemetry_for(v, 1.0)
    good.send(mavlink.MAVLink_request_data_stream_message(
        v.sysid, 1, mavlink.MAV_DATA_STREAM_ALL, 0, 0))
    assert "ATTITUDE" not in _telemetry_for(v, 1.0)  # signed, it is obeyed


def test_with_signing_an_unsigned_mission_ack_does_not_abort_a_signed_upload():
    v = make_vehicle(signing_required=True)
    good, spoof = _signed_and_spoof(v)
    items = square_items(v, [[0, 0, 0], [0, 0, 4], [8, 0, 4]], [0, 4, 8])
    out = good.send(mavlink.MAVLink_mission_count_message(v.sysid, 1, len(items), 0))
    assert [(m.get_type(), m.seq) for m in out] == [("MISSION_REQUEST_INT", 0)]
    assert spoof.send(mavlink.MAVLink_mission_ack_message(
        v.sysid, 1, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0)) == []
    assert v.missions.uploading
    for it in items:
        out = good.send(it.to_message(good.gcs, v.sysid, 1))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [0]
    assert v.missions.mission == tuple(items)
    # reads need no key
    out = spoof.send(mavlink.MAVLink_mission_request_list_message(v.sysid, 1, 0))
    assert [(m.get_type(), m.count) for m in out] == [("MISSION_COUNT", len(items))]


def test_direct_replies_go_to_the_sender_alone():
    """COMMAND_ACK, PARAM_VALUE and the mission replies carry the requester's address
    (the endpoint sends them there only); broadcasts carry none."""
    from sim.routing import destination, stamp_source

    v = make_vehicle()
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = mavlink.MAVLink(None)

    def send(msg, addr):
        (m,) = parser.parse_buffer(msg.pack(gcs))
        stamp_source(m, addr)
        v.handle(m, 0.0)
        return v.drain()[0]

    a, b = ("127.0.0.1", 40001), ("127.0.0.1", 40002)
    out = send(mavlink.MAVLink_command_long_message(v.sysid, 1, 512, 0, 148, 0, 0, 0, 0, 0,
                                                    0), a)
    assert [(m.get_type(), destination(m)) for m in out] == [
        ("COMMAND_ACK", a), ("AUTOPILOT_VERSION", a)]
    out = send(mavlink.MAVLink_param_request_read_message(v.sysid, 1, b"QPS_MASS", -1), b)
    assert [(m.get_type(), destination(m)) for m in out] == [("PARAM_VALUE", b)]
    out = send(mavlink.MAVLink_mission_request_list_message(v.sysid, 1, 0), b)
    assert [(m.get_type(), destination(m)) for m in out] == [("MISSION_COUNT", b)]
    out = send(mavlink.MAVLink_mission_set_current_message(v.sysid, 1, 0), a)
    assert [destination(m) for m in out] == [None] * len(out)  # STATUSTEXT: everyone


def test_hostile_and_foreign_messages():
    v = make_vehicle()
    wire = Wire(v)
    # a command for another system or component: ignored, no ACK
    ack, out = wire.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, sysid=v.sysid + 1)
    assert ack is None and out == [] and not v.armed
    out = wire.send(mavlink.MAVLink_command_long_message(v.sysid, 50, 400, 0, 1, 0, 0, 0, 0,
                                                         0, 0))
    assert out == []
    # NaN and infinite parameters
    for cmd, params in ((400, (math.nan,)), (400, (0.5,)),
                        (mavlink.MAV_CMD_DO_SET_MODE, (1, math.nan)),
                        (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (math.inf, math.nan)),
                        (mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, math.nan)),
                        (mavlink.MAV_CMD_MISSION_START, (math.nan,)),
                        (mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, (math.inf,))):
        ack, _ = wire.command(cmd, *params)
        assert ack.result == mavlink.MAV_RESULT_DENIED, cmd
    # our own echo (same sysid, autopilot component) is not obeyed
    echo = Wire(v, sysid=v.sysid)
    echo.gcs.srcComponent = mavlink.MAV_COMP_ID_AUTOPILOT1
    assert echo.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == (None, [])
    # NaN setpoints in GUIDED, out-of-range global positions
    assert v.set_mode(Mode.GUIDED).accepted and v.arm().accepted
    before = v.reference_state()
    wire.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, v.sysid, 1, 1, 0, math.nan, 0, -3, math.inf, 0, 0, 0, 0, 0, 0, 0))
    wire.send(mavlink.MAVLink_set_position_target_global_int_message(
        0, v.sysid, 1, mavlink.MAV_FRAME_GLOBAL_INT, 0b110111111000, 950000000, 0, 760.0,
        0, 0, 0, 0, 0, 0, 0, 0))
    assert (v.reference_state() == before).all()
    v.step(20, 0.1)
    assert math.isfinite(v.position_m.sum())


def test_global_and_offset_setpoints_are_gotos_in_the_local_frame():
    v = make_vehicle()
    wire = Wire(v)
    assert v.set_mode(Mode.GUIDED).accepted and v.arm().accepted
    lat, lon, _ = v.frame.to_geo(v.home_m + [10.0, 5.0, 0.0]).as_tuple()
    wire.send(mavlink.MAVLink_set_position_target_global_int_message(
        0, v.sysid, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000,
        round(lat * 1e7), round(lon * 1e7), 6.0, 0, 0, 0, 0, 0, 0, 0, 0))
    want_ned = v.frame.enu_to_local_ned(v.home_m + [10.0, 5.0, 6.0])
    assert v.setpoint_echo.position_ned == pytest.approx(want_ned, abs=0.02)
    here_ned = v.frame.enu_to_local_ned(v.reference_state()[0])
    wire.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, v.sysid, 1, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, 0b110111111000, 1.0, 2.0, -3.0,
        0, 0, 0, 0, 0, 0, 0, 0))
    assert v.setpoint_echo.position_ned == pytest.approx(here_ned + [1, 2, -3], abs=1e-6)
    # a body frame is not one this vehicle flies: ignored
    wire.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, v.sysid, 1, mavlink.MAV_FRAME_BODY_NED, 0b110111111000, 50.0, 0, 0,
        0, 0, 0, 0, 0, 0, 0, 0))
    assert v.setpoint_echo.position_ned == pytest.approx(here_ned + [1, 2, -3], abs=1e-6)


def test_a_silent_upload_is_re_requested_then_cancelled_in_wall_time():
    """The mission protocol's timeouts are wall-clock (the ground station's pace): every
    0.25 s a re-request, after five a cancel ACK -- the vehicle is free for other ground
    stations within 2 s -- and the old mission stays."""
    v = make_vehicle()
    wire = Wire(v)
    old = square_items(v, [[0, 0, 0], [0, 0, 4], [8, 0, 4]], [0, 4, 8])
    assert wire.upload(old) == 0
    out = wire.send(mavlink.MAVLink_mission_count_message(v.sysid, 1, 5, 0), wall_s=10.0)
    assert [(m.get_type(), m.seq) for m in out] == [("MISSION_REQUEST_INT", 0)]
    repeats, cancel_at = [], None
    wall = 10.0
    while cancel_at is None and wall < 20.0:
        wall = round(wall + 0.01, 2)
        v.poll(wall)
        got, events = v.drain()
        wire.events += events
        repeats += [wall for m in got if m.get_type() == "MISSION_REQUEST_INT"]
        if any(m.get_type() == "MISSION_ACK" and m.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
               for m in got):
            cancel_at = wall
    assert np.allclose(np.diff([10.0, *repeats]), 0.25)  # one every 0.25 s of wall time
    assert len(repeats) == 5 and cancel_at == pytest.approx(11.5)  # within 2 s
    assert v.missions.mission == tuple(old)
    assert any(e.name == "statustext" and "timed out" in e.text for e in wire.events)


def _retransmit(wire, cmd, *params, confirmation=1):
    """The ground station's retry of its last command (new packet, ``confirmation`` > 0)."""
    p = list(params) + [0.0] * (7 - len(params))
    out = wire.send(mavlink.MAVLink_command_long_message(wire.vehicle.sysid, 1, cmd,
                                                         confirmation, *p))
    return next(m for m in out if m.get_type() == "COMMAND_ACK")


def test_a_late_retry_of_auto_does_not_fly_the_finished_mission_again():
    from test_sim_support import square_items

    from sim.auto import MissionState

    v = make_vehicle()
    wire = Wire(v)
    assert wire.upload(square_items(v, [[0, 0, 0], [3, 0, 2], [3, 3, 2]], [0, 3, 6])) == 0
    assert v.arm().accepted
    first_packet_seq = wire.gcs.seq
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0
    while v.mode == Mode.AUTO and v.t_s < 30.0:
        v.step(20, 1.0)
        wire.events += v.drain()[1]
    assert v.mission_state == MissionState.COMPLETE and v.mode == Mode.LOITER
    # the retry of that DO_SET_MODE (its ACK was lost) arrives now: answered, not re-run
    ack = _retransmit(wire, mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0 and v.mode == Mode.LOITER
    assert v.mission_state == MissionState.COMPLETE
    # the first datagram again (a duplicating, reordering link): also not re-run
    wire.gcs.seq = first_packet_seq
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0 and v.mode == Mode.LOITER
    assert sum(e.name == "mission_start" for e in wire.events) == 1
    # a new command (first transmission, new packet) is flown, as ArduCopter does
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0 and v.mode == Mode.AUTO
    wire.events += v.drain()[1]
    assert sum(e.name == "mission_start" for e in wire.events) == 2


def test_a_retry_with_other_parameters_or_too_late_is_a_new_command():
    v = make_vehicle()
    wire = Wire(v)
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_LOITER)
    assert ack.result == 0 and v.mode == Mode.LOITER
    ack = _retransmit(wire, mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_GUIDED)
    assert ack.result == 0 and v.mode == Mode.GUIDED  # other parameters: run
    wire.wall_s += 11.0  # beyond the retransmission window
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_LOITER)
    assert v.mode == Mode.LOITER
    wire.wall_s += 11.0
    v.set_mode(Mode.GUIDED)
    ack = _retransmit(wire, mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_LOITER)
    assert ack.result == 0 and v.mode == Mode.LOITER  # a stale "retry" is a new command

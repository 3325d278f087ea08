"""Ground link against the real SITL over real UDP on 127.0.0.1 (each SITL: own port, sysid).

The vehicle runs as ``python -m qpsfly sitl ...`` in a subprocess; the ground side is
qpsfly.mavlink (MavlinkLink, MissionClient, ActionClient, fly).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import socket
import threading
import time

import numpy as np
import pytest
from test_mavlink_support import PAPER_ORIGIN, SitlProcess, free_udp_port, short_plan

from qpsfly.app.fly import FlyMode, FlyStatus, fly
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.mavlink.action import ActionClient, ActionError, CommandResult
from qpsfly.mavlink.link import LinkConnectionError, MavlinkLink
from qpsfly.mavlink.mission import MissionClient, MissionResult, MissionTransferError
from qpsfly.mavlink.offboard import OffboardError, SetpointPacer
from qpsfly.mavlink.telemetry import Telemetry, status_text_line
from qpsfly.plan import Plan
from qpsfly.protocol.mission_items import decode_route, plan_to_items
from qpsfly.protocol.signing import read_signing_key
from qpsfly.telemetry import open_log

pytestmark = pytest.mark.slow

TRACKING_BOUND_M = 0.35


def _vehicle(tmp_path, sysid, **kw):
    port = free_udp_port()
    log = tmp_path / f"vehicle{sysid}.mcap"
    return SitlProcess(port, sysid, log_path=log, **kw), port, log


def _extrema_after(log, t0_ns: int) -> float:
    ext = log.topic("/safety/extrema")
    sel = ext.t_ns >= t0_ns
    return float(np.nanmax(ext.field("max_tracking_error_m")[sel]))


def test_upload_download_round_trip_recovers_timing(tmp_path):
    plan = short_plan(legs=((6.0, 0.0, 2.0, 5.0), (0.0, 6.0, 0.0, 4.5), (-3.0, -3.0, 1.0, 4.0)))
    items = plan_to_items(plan)
    sitl, port, _ = _vehicle(tmp_path, 21)
    with sitl, MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        ident = link.wait_vehicle(20.0)
        assert ident.system_id == 21 and ident.component_id == 1
        missions = MissionClient(link)
        up = missions.upload(items)
        assert up.result is MissionResult.SUCCESS and up.n_items == len(items)
        down = missions.download()
        assert list(down.items) == items  # item by item, every field
        route = decode_route(down.items)
        np.testing.assert_allclose(route.leg_durations_s, plan.durations_s, atol=1e-3)
        # a refused upload (NaN altitude in item 2) raises and keeps the old mission
        bad = list(items)
        bad[2] = dataclasses.replace(bad[2], z=math.nan)
        with pytest.raises(MissionTransferError, match="MAV_MISSION_INVALID_PARAM7") as info:
            missions.upload(bad)
        assert info.value.result is MissionResult.INVALID_ARGUMENT
        assert list(missions.download().items) == items
        # set current: confirmed by MISSION_CURRENT
        assert missions.set_current(4).result is MissionResult.SUCCESS
        assert link.latest("MISSION_CURRENT").seq == 4
        # replace with a shorter mission, then clear
        missions.upload(items[:3])
        assert list(missions.download().items) == items[:3]
        assert missions.clear().result is MissionResult.SUCCESS
        assert missions.download().items == ()
        assert sitl.alive


def test_actions_ack_and_refusals(tmp_path):
    sitl, port, _ = _vehicle(tmp_path, 22)
    with sitl, MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        link.wait_vehicle(20.0)
        actions = ActionClient(link)
        telemetry = Telemetry(link)
        texts = telemetry.status_texts()
        assert actions.set_mode("LOITER") is CommandResult.ACCEPTED
        with pytest.raises(ActionError, match="unknown ArduCopter mode"):
            actions.set_mode("WARP")
        result = actions.command_long(31999, check=False)  # no such command
        assert result in (CommandResult.UNSUPPORTED, CommandResult.DENIED)
        assert actions.arm() is CommandResult.ACCEPTED
        assert actions.disarm() is CommandResult.ACCEPTED
        lines = [status_text_line(m) for m in texts.drain()]
        assert any("Mode LOITER" in line for line in lines), lines
        telemetry.wait_until(lambda: telemetry.status() is not None, 5.0, "a heartbeat")
        assert not telemetry.status().armed
        # landed at home: LOCAL_NED origin is home without a mission
        pos = telemetry.local_position()
        assert np.linalg.norm(pos.position_ned_m) < 0.05
        geo = telemetry.global_position()
        assert (geo.lat_deg, geo.lon_deg) == pytest.approx((32.2318344, -110.9543101), abs=1e-7)


def test_takeoff_land_rtl(tmp_path):
    sitl, port, _ = _vehicle(tmp_path, 27)
    with sitl, MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        link.wait_vehicle(20.0)
        actions, telemetry = ActionClient(link), Telemetry(link)
        actions.set_mode("GUIDED")
        actions.arm()
        assert actions.takeoff(3.0) is CommandResult.ACCEPTED
        telemetry.wait_until(lambda: telemetry.local_position().position_ned_m[2] < -2.9,
                             20.0, "3 m above home")
        assert actions.return_to_launch() is CommandResult.ACCEPTED
        assert actions.land() is CommandResult.ACCEPTED
        telemetry.wait_until(lambda: telemetry.local_position().position_ned_m[2] > -0.05,
                             20.0, "back on the ground")
        assert sitl.alive


def test_auto_flight_reaches_goal_within_tracking_bound(tmp_path):
    plan = short_plan()
    # paced at 20x: the ground measures its path deviation from LOCAL_POSITION_NED, capped
    # at 50 Hz of wall time, and at --speedup max this 9.5 s flight takes ~10 ms of wall
    # time, less than one report (then the deviation is NaN, not measured)
    sitl, port, log_path = _vehicle(tmp_path, 23, speedup="20")
    with sitl, MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        link.wait_vehicle(20.0)
        result = fly(link, plan, mode=FlyMode.AUTO, timeout_s=60.0, progress=False)
        assert sitl.alive
    assert result.status is FlyStatus.COMPLETED, result.message
    assert result.exit_code == 0
    nav_seqs = decode_route(plan_to_items(plan)).seqs
    assert result.reached_seqs == nav_seqs
    assert result.goal_distance_m <= TRACKING_BOUND_M
    assert result.max_path_deviation_m <= TRACKING_BOUND_M
    # measured along the way (9.5 s at 20x, reports at up to 50 Hz of wall time)
    assert result.n_deviation_samples >= 10
    log = open_log(log_path)
    start = [e for e in log.events if e.event == "mission_start"]
    assert start, "vehicle logged no mission start"
    assert _extrema_after(log, start[-1].t_ns) <= TRACKING_BOUND_M
    reached = [e.seq for e in log.events if e.event == "waypoint_reached"]
    assert list(nav_seqs) == reached[-len(nav_seqs):]
    # the vehicle flew the leg durations the items carried (1 ms recovery)
    flown = log.topic("/mission/plan").messages[-1]["leg_durations_s"]
    np.testing.assert_allclose(flown, plan.durations_s, atol=1e-3)


def test_campus_mission_auto_flies_table3_timing(tmp_path):
    """The paper's Table 3 mission: the vehicle recovers every T_n to 1 ms and arrives on time."""
    from test_mavlink_codec import table3_plan

    plan = table3_plan()
    sitl, port, log_path = _vehicle(tmp_path, 26)
    with sitl, MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        link.wait_vehicle(20.0)
        result = fly(link, plan, mode=FlyMode.AUTO, timeout_s=120.0, progress=False)
    assert result.status is FlyStatus.COMPLETED, result.message
    assert result.goal_distance_m <= TRACKING_BOUND_M
    log = open_log(log_path)
    flown = log.topic("/mission/plan").messages[-1]
    np.testing.assert_allclose(flown["leg_durations_s"], plan.durations_s, atol=1e-3)
    start_ns = [e for e in log.events if e.event == "mission_start"][-1].t_ns
    arrivals = [(e.t_ns - start_ns) / 1e9 for e in log.events if e.event == "waypoint_reached"]
    np.testing.assert_allclose(arrivals, plan.arrival_times_s[1:], atol=0.1)
    assert _extrema_after(log, start_ns) <= TRACKING_BOUND_M


def test_offboard_flight_at_max_speedup_tracks_the_plan(tmp_path):
    """OFFBOARD at --speedup max: the answer-driven stream keeps >= 20 Hz of vehicle time,
    the vehicle applies each setpoint at its stamp, and its own log shows the plan flown
    within delta (and passes ``qpsfly check`` with the plan)."""
    from qpsfly.dynamics.trajectory import PiecewisePolynomial
    from qpsfly.telemetry.check import CheckStatus, SafetyCondition, check_log

    # the paper's frame origin (the vehicle's LOCAL_NED origin is its home: frames differ);
    # a fast second leg (peak ~5 m/s) so that a lagging reference would show
    plan = short_plan(origin=PAPER_ORIGIN, legs=((6.0, 0.0, 2.0, 6.0), (-8.0, 14.0, 1.0, 6.5)))
    sitl, port, log_path = _vehicle(tmp_path, 24, speedup="max")
    with sitl, MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        link.wait_vehicle(20.0)
        result = fly(link, plan, mode=FlyMode.OFFBOARD, timeout_s=90.0, progress=False)
        assert sitl.alive
    assert result.status is FlyStatus.COMPLETED, result.message
    assert result.goal_distance_m <= TRACKING_BOUND_M
    assert result.n_tracking_samples > 20
    assert result.max_tracking_error_m <= TRACKING_BOUND_M
    log = open_log(log_path)
    start_ns = next(e.t_ns for e in log.events if e.event == "offboard_start")
    end_ns = next(e.t_ns for e in log.events if e.event == "offboard_end")
    sp = log.topic("/mavlink/in/SET_POSITION_TARGET_LOCAL_NED")
    assert {m["type_mask"] for m in sp.messages} == {3072}
    stamps_ns = np.array([m["time_boot_ms"] for m in sp.messages], dtype=np.int64) * 1_000_000
    assert stamps_ns[0] == start_ns  # t = 0 of the stream is the vehicle's offboard_start
    # >= 20 Hz of vehicle time over the whole stream, by stamp and by arrival, though the
    # vehicle runs flat out; it never ran more than its 50 ms lead past a stamp
    gaps_s = np.diff(np.unique(stamps_ns)) / 1e9
    assert len(np.unique(stamps_ns)) >= 20 * (plan.total_time_s + 2.0)
    assert gaps_s.max() <= 0.05
    assert np.diff(sp.t_ns).max() / 1e9 <= 0.05
    assert np.all((sp.t_ns - stamps_ns >= 0) & (sp.t_ns - stamps_ns <= 50_000_000))
    # tracking <= delta from the vehicle's log: its own reference at every physics step...
    ext = log.topic("/safety/extrema")
    in_stream = (ext.t_ns > start_ns) & (ext.t_ns <= end_ns)
    assert float(np.nanmax(ext.field("max_tracking_error_m")[in_stream])) <= TRACKING_BOUND_M
    # ...and the plan's sigma_3 trajectory at the vehicle's time since offboard_start
    state = log.topic("/vehicle/state")
    window = (state.t_ns >= start_ns) & (state.t_ns <= end_ns)
    vehicle_plan = _plan_in_vehicle_frame(log, plan)
    traj = PiecewisePolynomial.from_waypoints(vehicle_plan.positions_enu,
                                              vehicle_plan.arrival_times_s)
    planned = traj.sample((state.t_ns[window] - start_ns) / 1e9)[:, 0]
    flown = state.field("position_m")[window]
    assert np.linalg.norm(flown - planned, axis=1).max() <= TRACKING_BOUND_M
    report = check_log(log, plan=vehicle_plan)
    failed = [r.name for r in report.rows if r.status is CheckStatus.FAIL]
    # no terrain (no mission): everything but the clearance measured, nothing failing
    assert not report.failed and report.unmeasured == [SafetyCondition.CLEARANCE], failed
    rows = {r.name: r for r in report.rows}
    assert rows["mission complete"].status is CheckStatus.PASS
    assert rows["waypoint 2 arrival time"].status is CheckStatus.PASS


def _plan_in_vehicle_frame(log, plan: Plan) -> Plan:
    """The plan's waypoints in the vehicle log's local ENU (its mission origin)."""
    origin = GeoPoint(*log.metadata_json("mission")["origin"])
    geo = plan.geodetic()
    x, y, z = LocalFrame(origin).geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2])
    return Plan(origin=origin, positions_enu=np.stack([x, y, z], axis=1),
                arrival_times_s=plan.arrival_times_s)


def test_setpoint_pacer_answers_each_report_with_the_next_stamp():
    """The pure pacing rule: a period after the last stamp, one period behind a vehicle
    that ran ahead, nothing for a report before the last stamp, the end exactly."""
    pacer = SetpointPacer(1000, 1100, 20)
    assert pacer.answer(990) is None  # still before the first stamp: no answer
    assert pacer.answer(1040) == 1020  # a lockstepped vehicle 40 ms past the stamp
    assert pacer.answer(1060) == 1040
    assert pacer.answer(1300) == 1100  # far ahead (not waiting): capped at the end
    assert pacer.done and pacer.answer(1400) is None
    late = SetpointPacer(0, 10_000, 20)
    assert late.answer(500) == 480  # one period behind, no burst of catch-ups
    assert late.answer(520) == 500
    with pytest.raises(OffboardError):
        SetpointPacer(10, 0, 20)


def test_signing_signed_commands_accepted_unsigned_refused(tmp_path):
    key_file = tmp_path / "key.txt"
    key_file.write_text("qpsfly test passphrase\n")
    key = read_signing_key(key_file)
    assert len(key) == 32
    port = free_udp_port()
    sitl = SitlProcess(port, 25, args=("--signing-key", str(key_file)))
    with sitl:
        with MavlinkLink(f"udpin:127.0.0.1:{port}") as unsigned:
            unsigned.wait_vehicle(20.0)
            result = ActionClient(unsigned, max_retries=1).command_long(400, 1.0, check=False)
            assert result is not CommandResult.ACCEPTED
            assert not unsigned.latest("HEARTBEAT").base_mode & 128
        with MavlinkLink(f"udpin:127.0.0.1:{port}", signing_key=key) as signed:
            signed.wait_vehicle(20.0)
            assert ActionClient(signed).arm() is CommandResult.ACCEPTED
            assert ActionClient(signed).disarm() is CommandResult.ACCEPTED
        assert sitl.alive


def test_no_vehicle_is_a_one_line_link_error():
    port = free_udp_port()
    with MavlinkLink(f"udpin:127.0.0.1:{port}") as link, \
            pytest.raises(LinkConnectionError, match="no heartbeat") as info:
        link.wait_vehicle(0.5)
    assert "\n" not in str(info.value)


@contextlib.contextmanager
def _raw_vehicle():
    """A bare UDP socket posing as system 7 to a MavlinkLink on ``udpin``: the link, connected
    by one HEARTBEAT, a ``send(message)`` to the link and the vehicle's socket."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    port = free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.01)
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)

    def send(message) -> None:
        sock.sendto(message.pack(mav), ("127.0.0.1", port))

    try:
        with MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
            send(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3))
            link.wait_vehicle(5.0)
            yield link, send, sock
    finally:
        sock.close()


def test_an_unanswered_command_is_sent_ten_times_with_rising_confirmation():
    """A vehicle that hears every COMMAND_LONG and answers none: the client sends it 10
    times (confirmation 0..9, about 5 s at the default 0.5 s), then says TIMEOUT."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    with _raw_vehicle() as (link, _, vehicle):
        client = ActionClient(link, ack_timeout_s=0.05)
        assert client.max_retries == 9
        seen: list[int] = []
        parser = mavlink.MAVLink(None)

        def listen() -> None:
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                try:
                    data = vehicle.recv(65535)
                except TimeoutError:
                    continue
                for msg in parser.parse_buffer(data) or []:
                    if msg.get_type() == "COMMAND_LONG":
                        seen.append(msg.confirmation)

        listener = threading.Thread(target=listen)
        listener.start()
        result = client.command_long(400, 1.0, check=False)
        listener.join()
    assert result is CommandResult.TIMEOUT
    assert seen == list(range(10))


def test_the_link_lives_on_telemetry_while_heartbeats_are_lost():
    """Heartbeats dropped, telemetry arriving: `qpsfly fly`'s link check holds; it gives up
    once nothing at all comes from the vehicle."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from qpsfly.app.fly import _check_link

    with _raw_vehicle() as (link, send, _):
        deadline = time.monotonic() + 0.6
        while time.monotonic() < deadline:  # ATTITUDE only, no heartbeat, for 0.6 s
            send(mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            time.sleep(0.02)
        time.sleep(0.05)
        assert link.seconds_since_heartbeat() > 0.6
        assert link.seconds_since_vehicle_message() < 0.3
        _check_link(link, 0.3)  # alive: telemetry came
        time.sleep(0.4)  # nothing at all now
        with pytest.raises(LinkConnectionError, match="heartbeat lost"):
            _check_link(link, 0.3)

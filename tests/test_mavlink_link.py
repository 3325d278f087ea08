"""Ground link against the real SITL over real UDP on 127.0.0.1 (each SITL: own port, sysid).

The vehicle runs as ``python -m qpsfly sitl ...`` in a subprocess; the ground side is
qpsfly.mavlink (MavlinkLink, MissionClient, ActionClient, fly).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_mavlink_support import PAPER_ORIGIN, SitlProcess, free_udp_port, short_plan

from qpsfly.mavlink.action import ActionClient, ActionError, CommandResult
from qpsfly.mavlink.fly import FlyMode, FlyStatus, fly
from qpsfly.mavlink.link import LinkConnectionError, MavlinkLink
from qpsfly.mavlink.mission import MissionClient, MissionResult
from qpsfly.mavlink.mission_codec import decode_route, plan_to_items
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
        assert actions.set_mode("LOITER") is CommandResult.ACCEPTED
        with pytest.raises(ActionError, match="unknown ArduCopter mode"):
            actions.set_mode("WARP")
        result = actions.command_long(31999, check=False)  # no such command
        assert result in (CommandResult.UNSUPPORTED, CommandResult.DENIED)
        assert actions.arm() is CommandResult.ACCEPTED
        assert actions.disarm() is CommandResult.ACCEPTED


def test_auto_flight_reaches_goal_within_tracking_bound(tmp_path):
    plan = short_plan()
    sitl, port, log_path = _vehicle(tmp_path, 23)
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
    log = open_log(log_path)
    start = [e for e in log.events if e.event == "mission_start"]
    assert start, "vehicle logged no mission start"
    assert _extrema_after(log, start[-1].t_ns) <= TRACKING_BOUND_M
    reached = [e.seq for e in log.events if e.event == "waypoint_reached"]
    assert list(nav_seqs) == reached[-len(nav_seqs):]
    # the vehicle flew the leg durations the items carried (1 ms recovery)
    flown = log.topic("/mission/plan").messages[-1]["leg_durations_s"]
    np.testing.assert_allclose(flown, plan.durations_s, atol=1e-3)


def test_offboard_flight_streams_at_20hz_vehicle_time(tmp_path):
    plan = short_plan(origin=PAPER_ORIGIN)
    sitl, port, log_path = _vehicle(tmp_path, 24, speedup="4")
    with sitl, MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        link.wait_vehicle(20.0)
        result = fly(link, plan, mode=FlyMode.OFFBOARD, timeout_s=60.0, progress=False)
        assert sitl.alive
    assert result.status is FlyStatus.COMPLETED, result.message
    assert result.goal_distance_m <= TRACKING_BOUND_M
    assert result.n_tracking_samples > 20
    assert result.max_tracking_error_m <= TRACKING_BOUND_M
    log = open_log(log_path)
    sp = log.topic("/mavlink/in/SET_POSITION_TARGET_LOCAL_NED")
    # received setpoints, stamped with the vehicle's sim time: >= 20 Hz throughout the stream
    gaps_s = np.diff(sp.t_ns) / 1e9
    assert len(sp) >= 20 * plan.total_time_s
    assert np.percentile(gaps_s, 99) <= 0.05 and gaps_s.max() <= 0.1
    masks = {m["type_mask"] for m in sp.messages}
    assert masks == {3072}
    in_guided = log.topic("/safety/extrema").t_ns >= sp.t_ns[0]
    assert float(np.nanmax(log.topic("/safety/extrema").field("max_tracking_error_m")[in_guided])
                 ) <= TRACKING_BOUND_M


def test_no_vehicle_is_a_one_line_link_error():
    port = free_udp_port()
    with MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        with pytest.raises(LinkConnectionError, match="no heartbeat") as info:
            link.wait_vehicle(0.5)
    assert "\n" not in str(info.value)

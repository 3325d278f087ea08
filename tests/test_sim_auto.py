"""sim.auto on its own (ActiveRoute, progress, the plan payload), then an AUTO flight of a
Vehicle driven chunk by chunk with a fake wall clock, no sockets."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_sim_support import HOME, Wire, make_vehicle, square_items

from qpsfly.dynamics.params import QPSParams
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.protocol.enums import CopterMode as Mode
from qpsfly.protocol.enums import MissionState, mavlink
from qpsfly.protocol.mission_items import MissionItem, decode_route
from sim.auto import (
    AutoMission,
    RouteComplete,
    WaypointMissed,
    WaypointReached,
    plan_record,
    plan_route,
    progress,
)
from sim.references import default_leg_duration_s

PARAMS = QPSParams.compose()
FRAME = LocalFrame(HOME)
H = FRAME.to_enu(HOME)
SQUARE = ([[0, 0, 0], [0, 0, 4], [8, 0, 4], [8, 8, 4]], [0, 4, 8, 12])


def _route(offsets=SQUARE[0], times=SQUARE[1]):
    v = make_vehicle()
    return decode_route(square_items(v, offsets, times), home_alt_m=HOME.alt_m)


def _at_rest(p):
    ref = np.zeros((5, 3))
    ref[0] = p
    return ref


def _plan(route, start_seq=1, ref=None, t_s=10.0):
    return plan_route(route, start_seq, frame=FRAME, ref=_at_rest(H) if ref is None else ref,
                      t_s=t_s, params=PARAMS, delta_m=0.35, speed_m_s=2.0)


def test_a_route_from_home_keeps_the_planned_leg_durations():
    active = _plan(_route())
    assert active.seqs == (3, 5, 7)  # after the takeoff (1), speed items between waypoints
    np.testing.assert_allclose(active.durations_s, [4, 4, 4], atol=1e-3)
    np.testing.assert_allclose(np.array(active.arrivals_s) - 10.0, [4, 8, 12], atol=1e-3)
    np.testing.assert_allclose(active.positions_m, H + np.array(SQUARE[0][1:], float),
                               atol=0.01)
    assert active.radii_m == pytest.approx((0.35, 0.35, 0.35))  # param2, float32
    no_radius = replace(_route(), acceptance_radius_m=(0.0, 0.0, 0.0))
    assert plan_route(no_radius, 1, frame=FRAME, ref=_at_rest(H), t_s=0.0, params=PARAMS,
                      delta_m=0.25, speed_m_s=2.0).radii_m == (0.25, 0.25, 0.25)  # delta
    assert active.t0_s == 10.0 and active.next_index == 0 and not active.complete
    assert active.current_seq == 3
    np.testing.assert_allclose(active.trajectory.evaluate(14.0)[0], active.positions_m[0],
                               atol=1e-9)


def test_a_first_leg_that_does_not_start_where_the_mission_says_gets_default_timing():
    away = H + [3.0, 0.0, 0.0]
    active = _plan(_route(), ref=_at_rest(away))
    length = float(np.linalg.norm(active.positions_m[0] - away))
    assert active.durations_s[0] == pytest.approx(default_leg_duration_s(length, PARAMS, 2.0))
    np.testing.assert_allclose(active.durations_s[1:], [4, 4], atol=1e-3)
    moving = _at_rest(H)
    moving[1] = [0.1, 0, 0]  # not at rest: default timing too
    assert _plan(_route(), ref=moving).durations_s[0] != pytest.approx(4.0, abs=1e-3)


def test_start_seq_picks_the_first_waypoint_at_or_after_it():
    route = _route()
    wp5 = _plan(route).positions_m[1]
    active = _plan(route, start_seq=4, ref=_at_rest(_plan(route).positions_m[0]))
    assert active.seqs == (5, 7)
    np.testing.assert_allclose(active.positions_m[0], wp5)
    np.testing.assert_allclose(active.durations_s, [4, 4], atol=1e-3)  # starts at seq 3
    assert _plan(route, start_seq=99).seqs == (3, 5, 7)  # beyond the end: from the start
    assert plan_route(None, 1, frame=FRAME, ref=_at_rest(H), t_s=0.0, params=PARAMS,
                      delta_m=0.35, speed_m_s=2.0) is None


def test_progress_reaches_misses_and_completes():
    active = _plan(_route())
    a, events = progress(active, 13.9, active.positions_m[0])
    assert events == [] and a.next_index == 0  # the reference has not arrived
    a, events = progress(active, 14.0, active.positions_m[0] + [0.3, 0, 0])
    assert events == [WaypointReached(3, 5)] and a.next_index == 1
    # far off at the arrival: waits until a quarter of the next leg after the departure
    far = active.positions_m[1] + [1.0, 0, 0]
    a2, events = progress(a, 18.9, far)
    assert events == [] and a2.next_index == 1
    a2, events = progress(a, 19.01, far)
    assert events == [WaypointMissed(5, pytest.approx(1.0), 7)]
    a3, events = progress(a2, 22.0, active.positions_m[2])
    assert events == [WaypointReached(7, None), RouteComplete(7)] and a3.complete
    assert progress(a3, 30.0, active.positions_m[2])[1] == []  # complete stays quiet


def test_plan_record_keys_and_times():
    active = _plan(_route())
    payload = plan_record(active, t_ns=10_000_000_000, params=PARAMS, law="snap_feedforward",
                          delta_m=0.35).to_payload()
    assert set(payload) == {"waypoints", "leg_durations_s", "parameters", "mission_start_ns"}
    assert [set(w) for w in payload["waypoints"]] == [{"seq", "x", "y", "z", "t"}] * 3
    assert [w["seq"] for w in payload["waypoints"]] == [3, 5, 7]
    assert np.allclose([w["t"] for w in payload["waypoints"]], [4, 8, 12], atol=1e-3)
    assert payload["parameters"] == {"params": PARAMS.to_dict(), "law": "snap_feedforward",
                                     "delta_m": 0.35}
    assert payload["mission_start_ns"] == 10_000_000_000


# -- an AUTO flight of the Vehicle ---------------------------------------------------------------

def test_auto_flight_arrives_on_time_and_loiters_at_the_goal():
    v = make_vehicle()
    wire = Wire(v)
    items = square_items(v, *SQUARE)
    assert wire.upload(items) == mavlink.MAV_MISSION_ACCEPTED
    assert (v.mission_seq, v.mission_state) == (1, MissionState.NOT_STARTED)
    assert v.arm().accepted
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0
    # DO_SET_MODE + MISSION_START (as `qpsfly fly` sends both) must not restart the mission
    ack, _ = wire.command(mavlink.MAV_CMD_MISSION_START, 0, 0)
    assert ack.result == 0
    out = []
    while v.mode == Mode.AUTO and v.t_s < 30.0:
        v.step(20, v.t_s)
        o, events = v.drain()
        out += o
        wire.events += events
    assert v.mission_state == MissionState.COMPLETE and v.mode == Mode.LOITER
    assert [m.seq for m in out if m.get_type() == "MISSION_ITEM_REACHED"] == [3, 5, 7]
    assert np.linalg.norm(v.position_m - (v.home_m + SQUARE[0][-1])) < 0.05
    events = wire.events
    plans = [e for e in events if e.name == "plan"]
    assert len(plans) == 1
    assert np.allclose([w["t"] for w in plans[0].data.to_payload()["waypoints"]], [4, 8, 12], atol=1e-3)
    start = next(e.t_ns for e in events if e.name == "mission_start")
    arrivals = [(e.t_ns - start) / 1e9 for e in events if e.name == "waypoint_reached"]
    assert np.allclose(arrivals, [4, 8, 12], atol=0.03)
    names = [e.name for e in events]
    for needed in ("armed", "mode", "mission_uploaded", "mission_start", "takeoff",
                   "waypoint_reached", "mission_complete"):
        assert needed in names, needed
    current = [m for m in out if m.get_type() == "MISSION_CURRENT"]
    assert (current[-1].seq, current[-1].mission_state) == (7, mavlink.MISSION_STATE_COMPLETE)


def _without_takeoff(items):
    """The same mission without its NAV_TAKEOFF (item 1), renumbered."""
    assert items[1].command == mavlink.MAV_CMD_NAV_TAKEOFF
    return [it.with_seq(k) for k, it in enumerate([items[0], *items[2:]])]


def test_auto_from_the_ground_without_a_takeoff_is_refused_as_arducopter_does():
    v = make_vehicle()
    wire = Wire(v)
    assert wire.upload(_without_takeoff(square_items(v, *SQUARE))) == 0
    assert v.arm().accepted  # in STABILIZE: arming itself is fine
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == mavlink.MAV_RESULT_FAILED and v.mode == Mode.STABILIZE
    texts = [e.text for e in wire.events if e.name == "statustext"]
    assert "Auto: Missing Takeoff Cmd" in texts
    ack, _ = wire.command(mavlink.MAV_CMD_MISSION_START, 0, 0)
    assert ack.result == mavlink.MAV_RESULT_FAILED and v.mode == Mode.STABILIZE
    assert v.disarm().accepted
    # disarmed, AUTO may be selected, but arming in it would start the mission: refused
    assert v.set_mode(Mode.AUTO).accepted
    outcome = v.arm()
    assert not outcome.accepted and outcome.text == "Auto: Missing Takeoff Cmd"
    assert not v.armed and v.mission_state == MissionState.NOT_STARTED
    # the same mission with its takeoff flies
    assert wire.upload(square_items(v, *SQUARE)) == 0
    assert v.arm().accepted and v.mission_state == MissionState.ACTIVE


def test_auto_without_a_takeoff_is_accepted_in_the_air():
    v = make_vehicle()
    wire = Wire(v)
    assert wire.upload(_without_takeoff(square_items(v, *SQUARE))) == 0
    assert v.set_mode(Mode.GUIDED).accepted and v.arm().accepted
    assert v.takeoff(4.0).accepted
    while v.t_s < 8.0:
        v.step(20, v.t_s)
    assert v.set_mode(Mode.AUTO).accepted and v.mission_state == MissionState.ACTIVE


def test_a_mission_changed_in_flight_stops_it():
    v = make_vehicle()
    wire = Wire(v)
    assert wire.upload(square_items(v, [[0, 0, 0], [0, 0, 3], [20, 0, 3]], [0, 3, 20])) == 0
    assert v.arm().accepted and v.set_mode(Mode.AUTO).accepted
    while v.mission_seq < 5:
        v.step(20, v.t_s)
    v.drain()
    new = square_items(v, [[0, 0, 0], [-5, 0, 3]], [0, 5])
    assert wire.upload(new) == 0
    assert any(e.name == "statustext" and "Mission changed" in e.text for e in wire.events)
    assert v.mode == Mode.LOITER and v.active is None
    snap = v.snapshot()
    assert (snap.mission_seq, snap.mission_total, snap.mission_state) == (1, 3, 2)
    assert v.missions.mission == tuple(new)


def test_auto_mission_state_follows_load_start_advance_and_pause():
    m = AutoMission(HOME.alt_m)
    assert (m.seq, m.state, m.flyable) == (0, MissionState.NO_MISSION, False)
    items = square_items(make_vehicle(), *SQUARE)
    assert m.validate(items) is None
    bad = list(items)
    bad[-1] = replace(bad[-1], x=950_000_000)  # latitude 95 degrees
    code, text = m.validate(bad)
    assert code == mavlink.MAV_MISSION_ERROR and text.startswith("Mission rejected:")
    m.load(items)
    assert (m.seq, m.state, m.flyable) == (1, MissionState.NOT_STARTED, True)
    active = m.start(1, frame=FRAME, ref=_at_rest(H), t_s=10.0, params=PARAMS, delta_m=0.35,
                     speed_m_s=2.0)
    assert m.active is active and (m.seq, m.state) == (3, MissionState.ACTIVE)
    seqs = []
    for ev in m.advance(14.0, active.positions_m[0]):
        seqs.append(m.seq)  # the seq has followed the event when it is taken
        assert ev == WaypointReached(3, 5)
    assert seqs == [5]
    assert m.pause() and m.state == MissionState.PAUSED and m.active is None
    assert not m.pause()
    m.start(5, frame=FRAME, ref=_at_rest(active.positions_m[0]), t_s=20.0, params=PARAMS,
            delta_m=0.35, speed_m_s=2.0)
    events = list(m.advance(30.0, m.active.positions_m[-1]))
    assert events[-1] == RouteComplete(7) and m.state == MissionState.COMPLETE
    assert m.active is None and m.seq == 7
    m.clear()
    assert (m.seq, m.state, m.flyable, m.route) == (0, MissionState.NO_MISSION, False, None)


def test_repeated_and_reordered_commands_never_restart_the_route():
    """A ground station retrying after a lost ACK: DO_SET_MODE AUTO, SET_MODE, MISSION_START
    (also with an explicit first item), ARM, MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT
    to the item being flown to, the same mission uploaded again: the route is not
    restarted and the flight arrives on time."""
    v = make_vehicle()
    wire = Wire(v)
    items = square_items(v, *SQUARE)
    assert wire.upload(items) == mavlink.MAV_MISSION_ACCEPTED
    assert v.arm().accepted
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0
    route = v.sim.reference
    t0 = v.t_s

    def retry_everything():
        for cmd, params in ((mavlink.MAV_CMD_DO_SET_MODE, (1, mavlink.COPTER_MODE_AUTO)),
                            (mavlink.MAV_CMD_MISSION_START, (0, 0)),
                            (mavlink.MAV_CMD_MISSION_START, (1, 0)),
                            (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,)),
                            (mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, (v.mission_seq,)),
                            (mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, (v.mission_seq - 1,))):
            ack, _ = wire.command(cmd, *params)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED, cmd
        out = wire.send(mavlink.MAVLink_set_mode_message(
            v.sysid, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mavlink.COPTER_MODE_AUTO))
        assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [0]
        wire.send(mavlink.MAVLink_mission_set_current_message(v.sysid, 1, v.mission_seq))
        assert wire.upload(items) == mavlink.MAV_MISSION_ACCEPTED
        assert v.sim.reference is route and v.mode == Mode.AUTO

    retried = set()
    while v.mode == Mode.AUTO and v.t_s < t0 + 30.0:
        for at in (0.5, 6.0):
            if at not in retried and v.t_s >= t0 + at:
                retried.add(at)
                retry_everything()
        v.step(20, v.t_s)
        wire.events += v.drain()[1]
    assert retried == {0.5, 6.0}
    assert v.mission_state == MissionState.COMPLETE and v.mode == Mode.LOITER
    names = [e.name for e in wire.events]
    assert names.count("mission_start") == 1 and names.count("plan") == 1
    start = next(e.t_ns for e in wire.events if e.name == "mission_start")
    arrivals = [(e.t_ns - start) / 1e9 for e in wire.events if e.name == "waypoint_reached"]
    assert np.allclose(arrivals, [4, 8, 12], atol=0.03)


def test_a_takeoff_retried_after_the_mission_started_is_refused_and_changes_nothing():
    v = make_vehicle()
    wire = Wire(v)
    assert wire.upload(square_items(v, *SQUARE)) == mavlink.MAV_MISSION_ACCEPTED
    assert v.arm().accepted and v.set_mode(Mode.AUTO).accepted
    route = v.sim.reference
    for _ in range(25):
        v.step(20, v.t_s)
    ack, _ = wire.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0)
    assert ack.result == mavlink.MAV_RESULT_FAILED
    assert v.mode == Mode.AUTO and v.sim.reference is route
    assert v.mission_state == MissionState.ACTIVE


def _terrain_items(v, alt_above_terrain_m: float):
    """A takeoff then one waypoint 8 m east in MAV_FRAME_GLOBAL_TERRAIN_ALT_INT (frame 11;
    10 is its float twin)."""
    items = square_items(v, [[0, 0, 0], [8, 0, 4]], [0, 6])
    nav = items[-1]
    return [*items[:-1], replace(nav, frame=mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
                                 z=alt_above_terrain_m)]


def test_terrain_frame_is_refused_at_upload_without_terrain():
    v = make_vehicle()
    wire = Wire(v)
    assert wire.upload(_terrain_items(v, 6.0)) == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    float_twin = [replace(it, frame=mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT)
                  if it.frame == mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT else it
                  for it in _terrain_items(v, 6.0)]
    assert wire.upload(float_twin) == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    assert v.missions.mission == ()


def test_terrain_frame_flies_at_the_dsm_under_the_waypoint_plus_z():
    from qpsfly.terrain import ElevationMap

    # ground 745 m around home (the start stands on a pad at 753 m), 748 m east of x = 4 m
    heights = np.full((30, 40), 745.0)
    heights[:, 4 + 15:] = 748.0
    emap = ElevationMap.from_elevation(heights, round(H[0]) - 15, round(H[1]) - 15, 1.0, 1.0)
    v = make_vehicle(terrain_map=emap)
    wire = Wire(v)
    assert wire.upload(_terrain_items(v, 10.0)) == mavlink.MAV_MISSION_ACCEPTED
    route = v.mission.route
    assert route.positions_geo[-1, 2] == pytest.approx(748.0 + 10.0, abs=1e-3)
    assert v.arm().accepted and v.set_mode(Mode.AUTO).accepted
    while v.mode == Mode.AUTO and v.t_s < 30.0:
        v.step(20, v.t_s)
        wire.events += v.drain()[1]
    assert v.mission_state == MissionState.COMPLETE
    np.testing.assert_allclose(v.position_m, v.home_m + [8, 0, 758.0 - HOME.alt_m], atol=0.05)
    # off the map there is no terrain: refused as the vehicle cannot fly it
    off = _terrain_items(v, 10.0)
    far = replace(off[-1], x=off[-1].x + 100_000)  # ~1 km north
    assert wire.upload([*off[:-1], far]) == mavlink.MAV_MISSION_ERROR


def _with_items(items, *extra):
    """``items`` with ``extra`` (MissionItem-like tuples: command, frame, params, x, y, z)
    appended after the last one."""
    out = list(items)
    for command, frame, params, x, y, z in extra:
        out.append(MissionItem(len(out), frame, command, 0, 1, *params, x, y, z))
    return out


def _fly_auto(v, wire, until_s=60.0):
    out = []
    assert v.arm().accepted
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0
    while v.armed and v.t_s < until_s:
        v.step(20, v.t_s)
        o, events = v.drain()
        out += o
        wire.events += events
    return out


def _event_times(wire, name):
    return [(e.t_ns / 1e9, e.seq) for e in wire.events if e.name == name]


def test_loiter_time_holds_its_seconds_and_a_land_item_lands_there_then_disarms():
    v = make_vehicle()
    wire = Wire(v)
    base = square_items(v, [[0, 0, 0], [0, 0, 4], [8, 0, 4]], [0, 4, 8])
    last = base[-1]
    land_lat, land_lon = last.x + 300, last.y  # ~3.3 m north of the last waypoint
    items = _with_items(
        base,
        (mavlink.MAV_CMD_NAV_LOITER_TIME, last.frame, (3.0, 0, 0, 0), last.x, last.y, last.z),
        # ArduCopter flies to a LAND item's place at the current altitude: its 0 m is unused
        (mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (0, 0, 0, 0),
         land_lat, land_lon, 0.0),
        (mavlink.MAV_CMD_NAV_WAYPOINT, last.frame, (0, 0, 0, 0), last.x, last.y, last.z),
    )
    assert wire.upload(items) == mavlink.MAV_MISSION_ACCEPTED
    route = v.mission.route
    loiter_seq, land_seq = len(base), len(base) + 1
    assert route.seqs[-2:] == (loiter_seq, land_seq) and route.hold_s[-2] == 3.0
    assert route.end is not None and route.end.seq == land_seq
    assert route.positions_geo[-1, 2] == pytest.approx(route.positions_geo[-2, 2])
    out = _fly_auto(v, wire)
    assert not v.armed and v.mode == Mode.AUTO  # ArduCopter disarms in AUTO after landing
    assert v.mission_state == MissionState.COMPLETE
    reached = [m.seq for m in out if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [3, 5, loiter_seq, land_seq]  # the waypoint after LAND is not flown
    times = {seq: t for t, seq in _event_times(wire, "waypoint_reached")}
    # the loiter's 3 s, then the 3.3 m leg to the LAND item's place, then the descent
    assert times[land_seq] - times[loiter_seq] > 3.0 + 2.0
    land_at = v.frame.to_enu(GeoPoint(land_lat / 1e7, land_lon / 1e7, HOME.alt_m))
    np.testing.assert_allclose(v.position_m[:2], land_at[:2], atol=0.1)
    assert v.sim.on_ground and v.landed_state() == mavlink.MAV_LANDED_STATE_ON_GROUND
    names = [e.name for e in wire.events]
    assert names.index("route_end") < names.index("landed") < names.index("disarmed")
    current = [m for m in out if m.get_type() == "MISSION_CURRENT"]
    assert (current[-1].seq, current[-1].mission_state) == (
        land_seq, mavlink.MISSION_STATE_COMPLETE)


def test_an_rtl_item_returns_home_and_lands_completing_the_mission():
    v = make_vehicle()
    wire = Wire(v)
    base = square_items(v, [[0, 0, 0], [0, 0, 4], [8, 0, 4]], [0, 4, 8])
    items = _with_items(base, (mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_FRAME_MISSION,
                               (0, 0, 0, 0), 0, 0, 0.0))
    assert wire.upload(items) == mavlink.MAV_MISSION_ACCEPTED
    rtl_seq = len(base)
    assert v.mission.route.mission_seqs == (3, 5, rtl_seq)
    out = _fly_auto(v, wire)
    assert not v.armed and v.mission_state == MissionState.COMPLETE
    assert [m.seq for m in out if m.get_type() == "MISSION_ITEM_REACHED"] == [3, 5, rtl_seq]
    np.testing.assert_allclose(v.position_m[:2], v.home_m[:2], atol=0.1)
    texts = [e.text for e in wire.events if e.name == "statustext"]
    assert "Mission: RTL" in texts and "Mission complete: landed" in texts
    # AUTO again from the RTL item (a GCS setting it current) flies straight to it
    v2 = make_vehicle()
    wire2 = Wire(v2)
    assert wire2.upload(items) == mavlink.MAV_MISSION_ACCEPTED
    assert v2.set_current(rtl_seq)
    assert v2.mission.start(rtl_seq) is None and v2.mission.ending.seq == rtl_seq


def test_a_do_set_roi_item_turns_the_vehicle_toward_it_from_its_leg_on():
    v = make_vehicle()
    wire = Wire(v)
    base = square_items(v, [[0, 0, 0], [0, 0, 4], [8, 0, 4], [8, 8, 4]], [0, 4, 8, 12])
    roi_geo = v.frame.to_geo(v.home_m + [8.0, -40.0, 0.0])
    roi = MissionItem(0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_DO_SET_ROI,
                      0, 1, 0, 0, 0, 0, round(roi_geo.lat_deg * 1e7),
                      round(roi_geo.lon_deg * 1e7), 0.0)
    # after the first waypoint (seq 3): the legs to 6 and 8 look at the ROI, south of 6
    items = [*base[:4], roi, *base[4:]]
    items = [it.with_seq(k) for k, it in enumerate(items)]
    assert wire.upload(items) == mavlink.MAV_MISSION_ACCEPTED
    route = v.mission.route
    assert route.roi_geo[0] is None and route.roi_geo[1][:2] == pytest.approx(
        (roi_geo.lat_deg, roi_geo.lon_deg), abs=1e-7)
    assert route.roi_in_effect(0) is None and route.roi_in_effect(2) == route.roi_geo[1]
    assert v.arm().accepted and v.set_mode(Mode.AUTO).accepted
    yaws = []
    while v.mode == Mode.AUTO and v.t_s < 30.0:
        v.step(20, v.t_s)
        wire.events += v.drain()[1]
        yaws.append((v.t_s, v.sim.state.euler_rad[2]))
    assert v.mission_state == MissionState.COMPLETE
    reached = {e.seq: e.t_ns / 1e9 for e in wire.events if e.name == "waypoint_reached"}
    first = [y for t, y in yaws if t <= reached[3]]
    assert np.abs(first).max() < 1e-3  # no ROI yet: the default heading, east
    # at the last waypoint (8, 8) the ROI (8, -40) is due south: -90 deg ENU
    assert np.degrees(v.sim.state.euler_rad[2]) == pytest.approx(-90.0, abs=1.0)
    rois = [e.text for e in wire.events if e.name == "roi"]
    assert rois[0].startswith(f"{roi_geo.lat_deg:.5f}") and rois[-1] == "none"
    # the mission is over: the vehicle keeps the heading it had
    v.step(1000, v.t_s)
    assert np.degrees(v.sim.state.euler_rad[2]) == pytest.approx(-90.0, abs=1.0)


def _started_on_the_ground():
    v = make_vehicle()
    wire = Wire(v)
    assert wire.upload(square_items(v, *SQUARE)) == mavlink.MAV_MISSION_ACCEPTED
    assert v.arm().accepted
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0 and not v.ground.airborne
    v.drain()
    return v


def test_a_batch_armed_on_the_ground_ends_at_the_chunk_that_lifts_off():
    batched, single = _started_on_the_ground(), _started_on_the_ground()
    blocks = []
    while not batched.ground.airborne:
        blocks.append(batched.step(25 * 20, batched.t_s, record_stride=20))
    chunks = []
    while not single.ground.airborne:
        chunks.append(single.step(20, single.t_s, record_stride=20))
    # cut short at the chunk that lifted off: the same time, state and samples as stepping
    # chunk by chunk
    assert blocks[-1].n_steps < 25 * 20 and all(b.n_steps == 500 for b in blocks[:-1])
    assert batched.t_ns == single.t_ns and len(chunks) > 25
    np.testing.assert_array_equal(batched.position_m, single.position_m)
    np.testing.assert_array_equal(np.concatenate([b.position_m for b in blocks]),
                                  np.concatenate([c.position_m for c in chunks]))
    takeoffs = [[e.t_ns for e in v.drain()[1] if e.name == "takeoff"]
                for v in (batched, single)]
    assert takeoffs[0] == takeoffs[1] and len(takeoffs[0]) == 1

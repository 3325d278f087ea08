"""Non-stop missions on the wire and in the vehicle: NAV_SPLINE_WAYPOINT items, the decoded
spline legs, the minimum-snap chain the vehicle rebuilds from the items alone, and the
full-stop fallback when the certified curve cannot be flown. In process (no sockets)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_sim_support import HOME, Wire, make_vehicle

from qpsfly.dynamics.min_snap import min_snap_trajectory
from qpsfly.dynamics.params import QPSParams
from qpsfly.frames import LocalFrame, quantise_enu_for_wire
from qpsfly.plan import Leg, Plan, TrajectoryKind
from qpsfly.protocol.enums import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_SPLINE_WAYPOINT,
    MAV_CMD_NAV_WAYPOINT,
    MissionState,
    mavlink,
)
from qpsfly.protocol.enums import CopterMode as Mode
from qpsfly.protocol.mission_items import decode_route, plan_to_items
from sim.auto import plan_route
from sim.references import default_leg_duration_s

PARAMS = QPSParams.compose()
FRAME = LocalFrame(HOME)
H = FRAME.to_enu(HOME)
#: A non-stop curve over a corner: offsets from home (m) and whole-ms durations.
OFFSETS = np.array([[0, 0, 0], [0, 0, 4], [8, 0, 5], [14, 6, 5], [14, 14, 4]], float)
DURATIONS_MS = [3100, 3500, 3200, 3900]


def non_stop_plan(offsets=OFFSETS, durations_ms=DURATIONS_MS) -> Plan:
    pos = quantise_enu_for_wire(FRAME, H + np.asarray(offsets, float))
    ms = np.asarray(durations_ms, dtype=np.int64)
    legs = tuple(Leg(int(d) / 1000.0, float(np.linalg.norm(b - a)))
                 for d, a, b in zip(ms, pos[:-1], pos[1:]))
    times = np.concatenate([[0.0], np.cumsum(ms) / 1000.0])
    return Plan(origin=HOME, positions_enu=pos, arrival_times_s=times, legs=legs,
                trajectory=TrajectoryKind.NON_STOP)


def _at_rest(p):
    ref = np.zeros((5, 3))
    ref[0] = p
    return ref


def _plan(route, start_seq=1, ref=None, t_s=10.0):
    return plan_route(route, start_seq, frame=FRAME, ref=_at_rest(H) if ref is None else ref,
                      t_s=t_s, params=PARAMS, delta_m=0.35, speed_m_s=2.0)


def _max_distance(a, b, t0_a, t0_b, span_s, dt_s=0.002) -> float:
    """Largest |a(t0_a + tau) - b(t0_b + tau)| over tau in [0, span_s], metres."""
    tau = np.arange(0.0, span_s + dt_s / 2, dt_s)
    pa = a.sample(t0_a + tau)[:, 0]
    pb = b.sample(t0_b + tau)[:, 0]
    return float(np.max(np.linalg.norm(pa - pb, axis=-1)))


# -- the wire -------------------------------------------------------------------------------

def test_a_non_stop_plan_travels_as_spline_items_with_whole_ms_leg_times():
    plan = non_stop_plan()
    items = plan_to_items(plan)
    nav = [it for it in items[2:] if it.command != MAV_CMD_DO_CHANGE_SPEED]
    assert [it.command for it in nav] == [MAV_CMD_NAV_SPLINE_WAYPOINT] * 4
    assert all(it.param1 == 0.0 for it in nav)  # no hold inside a curve
    assert [it.command for it in items[2::2]] == [MAV_CMD_DO_CHANGE_SPEED] * 4
    route = decode_route(items)
    assert route.spline == (True, True, True, True)
    assert route.leg_durations_s == pytest.approx([d / 1000 for d in DURATIONS_MS], abs=1e-12)
    np.testing.assert_allclose(route.positions_enu(FRAME), plan.positions_enu[1:], atol=1e-9)
    # a full-stop plan is unchanged: NAV_WAYPOINT, no spline legs
    full = replace(plan, trajectory=TrajectoryKind.FULL_STOP)
    assert {it.command for it in plan_to_items(full)[3::2]} == {MAV_CMD_NAV_WAYPOINT}
    assert decode_route(plan_to_items(full)).spline == (False,) * 4


def test_an_edited_or_untimed_spline_leg_decodes_without_a_duration():
    items = plan_to_items(non_stop_plan())
    moved = list(items)
    moved[5] = replace(items[5], x=items[5].x + 37)  # waypoint 2 moved ~4 m north
    route = decode_route(moved)
    assert route.leg_durations_s[0] is not None
    # both legs touching the moved point no longer recover a whole millisecond
    assert route.leg_durations_s[1] is None and route.leg_durations_s[2] is None
    untimed = [it for it in items if it.seq != 4]  # the speed item of leg 1
    untimed = [it.with_seq(k) for k, it in enumerate(untimed)]
    route = decode_route(untimed, default_speed_m_s=2.0)
    assert route.spline == (True,) * 4 and route.leg_durations_s[1] is None


# -- the route the vehicle flies ----------------------------------------------------------

def test_the_vehicle_rebuilds_the_planned_curve_from_the_items_alone():
    plan = non_stop_plan()
    active = _plan(decode_route(plan_to_items(plan)), t_s=10.0)
    assert active.fallback == "" and active.spline == (True,) * 4
    ref = plan.reference()
    assert _max_distance(active.trajectory, ref, 10.0, 0.0, plan.total_time_s) < 1e-9
    np.testing.assert_allclose(np.array(active.arrivals_s) - 10.0, plan.arrival_times_s[1:],
                               atol=1e-9)
    # it passes through the interior waypoints moving, and ends at rest
    mid = active.trajectory.evaluate(active.arrivals_s[1])
    assert np.linalg.norm(mid[1]) > 1.0
    end = active.trajectory.evaluate(active.arrivals_s[-1] + 1.0)
    np.testing.assert_allclose(end[0], plan.positions_enu[-1], atol=1e-9)
    assert np.linalg.norm(end[1:4]) < 1e-9


def test_a_small_start_offset_is_corrected_within_the_first_segment():
    plan = non_stop_plan()
    ref = _at_rest(H + np.array([0.004, -0.003, 0.0]))
    active = _plan(decode_route(plan_to_items(plan)), ref=ref, t_s=0.0)
    assert active.fallback == ""
    traj, want = active.trajectory, plan.reference()
    np.testing.assert_allclose(traj.evaluate(0.0)[0], ref[0], atol=1e-12)
    first = plan.arrival_times_s[1]
    assert _max_distance(traj, want, first, first, plan.total_time_s - first) < 1e-9
    assert _max_distance(traj, want, 0.0, 0.0, first) <= 0.005 + 1e-12


def test_spline_runs_split_at_full_stops_and_holds_into_separate_chains():
    plan = non_stop_plan()
    items = plan_to_items(plan)
    # waypoint 2 becomes a full stop; waypoint 3 holds 2 s (ends its chain)
    items[5] = replace(items[5], command=MAV_CMD_NAV_WAYPOINT)
    items[7] = replace(items[7], param1=2.0)
    route = decode_route(items)
    assert route.spline == (True, False, True, True)
    active = _plan(route, t_s=0.0)
    assert active.fallback == ""
    wps = plan.positions_enu
    d = np.array(DURATIONS_MS) / 1000.0
    first = min_snap_trajectory(wps[:2], d[:1])
    assert _max_distance(active.trajectory, first, 0.0, 0.0, d[0]) < 1e-9
    t2 = d[0] + d[1]
    assert active.arrivals_s[1] == pytest.approx(t2, abs=1e-9)
    assert np.linalg.norm(active.trajectory.evaluate(t2)[1]) < 1e-9  # the full stop
    third = min_snap_trajectory(wps[2:4], d[2:3], t2)
    assert _max_distance(active.trajectory, third, t2, t2, d[2]) < 1e-9
    assert active.departures_s[2] == pytest.approx(active.arrivals_s[2] + 2.0, abs=1e-9)
    last = min_snap_trajectory(wps[3:], d[3:], active.departures_s[2])
    assert _max_distance(active.trajectory, last, active.departures_s[2],
                         active.departures_s[2], d[3]) < 1e-9


def test_starting_inside_a_chain_flies_the_rest_as_default_timed_full_stops():
    plan = non_stop_plan()
    route = decode_route(plan_to_items(plan))
    wps = route.positions_enu(FRAME)
    active = _plan(route, start_seq=6, ref=_at_rest(wps[1]), t_s=0.0)
    assert active.seqs == (7, 9)
    assert "inside a spline chain" in active.fallback and active.spline == (False, False)
    want = [default_leg_duration_s(np.linalg.norm(wps[2] - wps[1]), PARAMS, 2.0),
            default_leg_duration_s(np.linalg.norm(wps[3] - wps[2]), PARAMS, 2.0)]
    assert active.durations_s == pytest.approx(want, abs=1e-12)
    for t in active.arrivals_s:  # full stops
        assert np.linalg.norm(active.trajectory.evaluate(t)[1]) < 1e-9


def test_a_moving_reference_brakes_to_a_stop_before_the_full_stops():
    plan = non_stop_plan()
    route = decode_route(plan_to_items(plan))
    ref = _at_rest(H + np.array([1.0, 1.0, 3.0]))
    ref[1] = [2.0, 0.0, 0.5]
    active = _plan(route, ref=ref, t_s=0.0)
    assert "not at rest" in active.fallback and not any(active.spline)
    t_stop = 3.0 * np.linalg.norm(ref[1]) / 2.0
    stop = active.trajectory.evaluate(t_stop)
    np.testing.assert_allclose(stop[0], ref[0] + ref[1] * t_stop / 2.0, atol=1e-9)
    assert np.linalg.norm(stop[1:4]) < 1e-9
    assert active.arrivals_s[0] > t_stop
    # a displaced start at rest needs no brake but still cannot join the certified curve
    far = _plan(route, ref=_at_rest(H + np.array([3.0, 0.0, 0.0])), t_s=0.0)
    assert "not at rest" in far.fallback and not any(far.spline)


def test_a_chain_without_its_durations_flies_full_stops():
    items = plan_to_items(non_stop_plan())
    items[5] = replace(items[5], x=items[5].x + 37)
    active = _plan(decode_route(items), t_s=0.0)
    assert "without its planned duration" in active.fallback
    assert not any(active.spline)


# -- the Vehicle ----------------------------------------------------------------------------

def _fly(v, wire, until_s):
    out = []
    while v.mode == Mode.AUTO and v.t_s < until_s:
        v.step(20, v.t_s)
        o, events = v.drain()
        out += o
        wire.events += events
    return out


def test_the_vehicle_flies_the_uploaded_curve_and_reports_each_knot():
    v = make_vehicle()
    wire = Wire(v)
    plan = non_stop_plan()
    assert wire.upload(plan_to_items(plan)) == mavlink.MAV_MISSION_ACCEPTED
    assert v.arm().accepted
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0
    t0 = v.active.t0_s
    assert _max_distance(v.sim.reference, plan.reference(), t0, 0.0, plan.total_time_s) < 1e-6
    out = _fly(v, wire, t0 + plan.total_time_s + 5.0)
    assert v.mission_state == MissionState.COMPLETE
    assert [m.seq for m in out if m.get_type() == "MISSION_ITEM_REACHED"] == [3, 5, 7, 9]
    start = next(e.t_ns for e in wire.events if e.name == "mission_start")
    arrivals = [(e.t_ns - start) / 1e9 for e in wire.events if e.name == "waypoint_reached"]
    np.testing.assert_allclose(arrivals, plan.arrival_times_s[1:], atol=0.03)
    assert not any(e.name == "spline_fallback" for e in wire.events)


@pytest.mark.parametrize("pause_mode", [mavlink.COPTER_MODE_LOITER, mavlink.COPTER_MODE_GUIDED],
                         ids=["loiter", "guided"])
def test_a_resume_after_loiter_or_guided_says_it_flies_full_stops(pause_mode):
    v = make_vehicle()
    wire = Wire(v)
    plan = non_stop_plan()
    assert wire.upload(plan_to_items(plan)) == mavlink.MAV_MISSION_ACCEPTED
    assert v.arm().accepted
    wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    _fly(v, wire, v.active.arrivals_s[0] + 0.5)
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, pause_mode)
    assert ack.result == 0 and v.mission_state == MissionState.PAUSED
    for _ in range(50):  # 1 s: braking, not yet at rest
        v.step(20, v.t_s)
    wire.events += v.drain()[1]
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0 and v.mode == Mode.AUTO
    fallbacks = [e for e in wire.events if e.name == "spline_fallback"]
    assert len(fallbacks) == 1 and "inside a spline chain" in fallbacks[0].text
    texts = [e.text for e in wire.events if e.name == "statustext"]
    assert any(t.startswith("Spline: full stops") for t in texts)
    out = _fly(v, wire, v.t_s + 60.0)
    assert v.mission_state == MissionState.COMPLETE
    assert [m.seq for m in out if m.get_type() == "MISSION_ITEM_REACHED"] == [5, 7, 9]

"""The whole campus mission flown non-stop: the vehicle's reference, rebuilt from the uploaded
items alone, is the planner's certified curve to < 1 mm -- in process through the Vehicle
and end to end through a real SITL process whose logged /setpoint/state is compared."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_sim_support import Wire
from test_sitl_support import RawGcs, free_udp_port, start_sitl_process, stop_process

from qpsfly.mission import load_mission
from qpsfly.plan import TrajectoryKind
from qpsfly.planning.planner import plan_mission_detailed
from qpsfly.protocol.enums import MAV_CMD_NAV_SPLINE_WAYPOINT, MissionState, mavlink
from qpsfly.protocol.enums import CopterMode as Mode
from qpsfly.protocol.mission_items import plan_to_items
from qpsfly.terrain import build_mission_map
from sim.vehicle import Vehicle

ROOT = Path(__file__).resolve().parent.parent
CAMPUS = ROOT / "missions" / "ua_campus.toml"
#: The bound of the brief: vehicle reference minus planner reference, metres.
MATCH_M = 1e-3


@pytest.fixture(scope="module")
def campus():
    mission = load_mission(CAMPUS)
    assert mission.planner.trajectory is TrajectoryKind.NON_STOP
    plan = plan_mission_detailed(mission, build_mission_map(mission)).plan
    assert plan.trajectory is TrajectoryKind.NON_STOP
    return mission, plan


def _distance_to_plan(plan, t_rel_s, positions_m) -> float:
    want = plan.reference().sample(t_rel_s)[:, 0]
    return float(np.max(np.linalg.norm(np.asarray(positions_m) - want, axis=1)))


@pytest.mark.slow
def test_the_vehicle_flies_the_certified_campus_curve_in_process(campus):
    mission, plan = campus
    items = plan_to_items(plan)
    assert sum(it.command == MAV_CMD_NAV_SPLINE_WAYPOINT for it in items) == plan.n_waypoints - 1
    v = Vehicle(mission.qps, mission.frame, mission.start, delta_m=mission.safety.delta_m,
                law=mission.timing.control_law)
    v.step(20, 0.0)
    v.drain()
    wire = Wire(v)
    assert wire.upload(items) == mavlink.MAV_MISSION_ACCEPTED
    assert v.arm().accepted
    ack, _ = wire.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mavlink.COPTER_MODE_AUTO)
    assert ack.result == 0
    active = v.active
    assert active.fallback == "" and all(active.spline)
    t0 = active.t0_s
    tau = np.arange(0.0, plan.total_time_s + 2.0, 0.001)
    flown = v.sim.reference.sample(t0 + tau)[:, 0]
    assert _distance_to_plan(plan, tau, flown) < MATCH_M
    np.testing.assert_allclose(np.array(active.arrivals_s) - t0, plan.arrival_times_s[1:],
                               atol=1e-6)
    out = []
    while v.mode == Mode.AUTO and v.t_s < t0 + plan.total_time_s + 10.0:
        v.step(20, v.t_s)
        o, events = v.drain()
        out += o
        wire.events += events
    assert v.mission_state == MissionState.COMPLETE
    reached = [m.seq for m in out if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == list(range(3, len(items), 2))  # item 1 is the takeoff


@pytest.mark.slow
def test_a_sitl_process_logs_the_certified_campus_curve(campus, tmp_path):
    from qpsfly.telemetry import open_log
    from qpsfly.telemetry.check import CheckStatus, check_log

    _mission, plan = campus
    port = free_udp_port()
    log = tmp_path / "campus.mcap"
    gcs = RawGcs(port, target_system=46)
    proc = start_sitl_process(port, "--sysid", "46", "--speedup", "max", "--mission",
                              str(CAMPUS), "--log", str(log))
    try:
        gcs.wait_heartbeat(60)
        gcs.start_heartbeats()
        assert gcs.upload(plan_to_items(plan)) == 0
        assert gcs.arm().result == 0
        assert gcs.set_mode(mavlink.COPTER_MODE_AUTO).result == 0
        done = gcs.recv_sim("MISSION_CURRENT", plan.total_time_s + 30.0,
                            lambda m: m.mission_state == 5)
        assert done is not None
    finally:
        gcs.close()
        rc, err = stop_process(proc)
    assert rc == 0, err
    data = open_log(log)
    start_ns = next(e.t_ns for e in data.events if e.event == "mission_start")
    assert not any(e.event == "spline_fallback" for e in data.events)
    sp = data.topic("/setpoint/state")
    t_rel = (sp.t_ns - start_ns) / 1e9
    inside = (t_rel >= 0.0) & (t_rel <= plan.total_time_s + 1.0)
    assert np.count_nonzero(inside) > 0.9 * plan.total_time_s / 0.02
    assert _distance_to_plan(plan, t_rel[inside], sp.field("position_m")[inside]) < MATCH_M
    reached = [e for e in data.events if e.event == "waypoint_reached"]
    assert len(reached) == plan.n_waypoints - 1
    arrivals = np.array([(e.t_ns - start_ns) / 1e9 for e in reached])
    np.testing.assert_allclose(arrivals, plan.arrival_times_s[1:], atol=0.05)
    # qpsfly check compares the arrivals with the plan's knot times
    report = check_log(data, plan=plan)
    rows = [r for r in report.rows if r.name.endswith("arrival time")]
    assert len(rows) == plan.n_waypoints  # the start (t = 0) and every knot
    assert all(r.status is CheckStatus.PASS for r in rows), [r.name for r in rows
                                                              if r.status is not CheckStatus.PASS]
    assert not report.failed

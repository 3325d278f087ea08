"""``qpsfly fly --mode offboard`` of a non-stop plan streams the certified minimum-snap curve
(:meth:`qpsfly.plan.Plan.reference`), not sigma_3 legs: the setpoints the SITL received,
read back from its MCAP log, are the curve at their stamps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_mavlink_support import SitlProcess, free_udp_port, short_plan

from qpsfly.app.fly import FlyMode, FlyStatus, fly
from qpsfly.dynamics.trajectory import PiecewisePolynomial
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.plan import TrajectoryKind
from qpsfly.telemetry import open_log

pytestmark = pytest.mark.slow


def test_offboard_streams_the_non_stop_curve(tmp_path):
    plan = dataclasses.replace(short_plan(legs=((6.0, 0.0, 2.0, 5.0), (0.0, 6.0, 0.0, 4.5))),
                               trajectory=TrajectoryKind.NON_STOP)
    port = free_udp_port()
    log_path = tmp_path / "offboard.mcap"
    with SitlProcess(port, 61, log_path=log_path, speedup="max") as sitl, \
            MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        link.wait_vehicle(20.0)
        result = fly(link, plan, mode=FlyMode.OFFBOARD, timeout_s=60.0, progress=False)
        assert sitl.alive
    assert result.status is FlyStatus.COMPLETED, result.message
    assert result.max_tracking_error_m <= 0.35
    log = open_log(log_path)
    start_ns = next(e.t_ns for e in log.events if e.event == "offboard_start")
    sp = log.topic("/mavlink/in/SET_POSITION_TARGET_LOCAL_NED")
    t_s = np.array([m["time_boot_ms"] for m in sp.messages], dtype=np.int64) / 1e3 - start_ns / 1e9
    enu = np.array([[m["y"], m["x"], -m["z"]] for m in sp.messages])
    inside = t_s <= plan.total_time_s
    assert np.count_nonzero(inside) >= 20 * plan.total_time_s
    # the stream's t = 0 is the plan's start: one constant frame shift, then the curve
    shift = enu[0] - plan.positions_enu[0]
    curve = plan.reference().sample(t_s[inside])[:, 0]
    # float32 on the wire: ~6e-5 m at these coordinates
    assert np.abs(enu[inside] - shift - curve).max() < 1e-3
    full_stops = PiecewisePolynomial.from_waypoints(plan.positions_enu, plan.arrival_times_s)
    assert np.abs(enu[inside] - shift - full_stops.sample(t_s[inside])[:, 0]).max() > 0.05

"""/mission/plan as ``qpsfly fly --log`` writes it, against the SITL subprocess."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from test_mavlink_support import REPO, SitlProcess, free_udp_port, short_plan

from qpsfly.formats.plan_json import write_plan
from qpsfly.formats.wpl import write_wpl
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.protocol.mission_items import decode_route, plan_to_items
from qpsfly.telemetry import open_log
from qpsfly.telemetry.check import CheckStatus, check_log

pytestmark = pytest.mark.slow


def _fly(path, to: str, log_path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "qpsfly", "fly", str(path), "--to", to, "--connect-timeout",
         "30", "--log", str(log_path), "--timeout", "60"],
        check=False, cwd=REPO, capture_output=True, text=True, timeout=180)


def test_fly_logs_the_plan_record_and_flies_a_waypoints_file_without_one(tmp_path):
    plan = short_plan()
    plan_path = tmp_path / "plan.json"
    write_plan(plan, plan_path)
    items = plan_to_items(plan)
    timed_path = tmp_path / "timed.waypoints"  # every leg timed: fly rebuilds the Plan
    write_wpl(items, timed_path)
    # without the DO_CHANGE_SPEED items there is no timing, hence no Plan to log
    untimed = [dataclasses.replace(it, seq=k) for k, it in enumerate(
        it for it in items if it.command != mavlink.MAV_CMD_DO_CHANGE_SPEED)]
    assert len(untimed) < len(items)
    wpl_path = tmp_path / "untimed.waypoints"
    write_wpl(untimed, wpl_path)
    port = free_udp_port()
    to = f"udpin:127.0.0.1:{port}"
    with SitlProcess(port, 67) as sitl:
        with MavlinkLink(to, heartbeat_period_s=0) as probe:
            probe.wait_vehicle(60.0)
        r = _fly(plan_path, to, tmp_path / "json.mcap")
        assert r.returncode == 0, r.stderr
        r = _fly(timed_path, to, tmp_path / "timed.mcap")
        assert r.returncode == 0, r.stderr
        # a mission file without timing or ENU frame: flown and logged, no /mission/plan
        r = _fly(wpl_path, to, tmp_path / "wpl.mcap")
        assert r.returncode == 0, r.stderr
        assert "completed: mission complete" in r.stderr
        assert sitl.alive
    log = open_log(tmp_path / "json.mcap")
    (msg,) = log.topic("/mission/plan").messages
    route = decode_route(items)
    assert [w["seq"] for w in msg["waypoints"]] == [0, *route.seqs]
    (timed,) = open_log(tmp_path / "timed.mcap").topic("/mission/plan").messages
    assert [w["seq"] for w in timed["waypoints"]] == [0, *route.seqs]
    np.testing.assert_allclose(timed["leg_durations_s"], plan.durations_s, atol=1e-3)
    np.testing.assert_allclose([[w["x"], w["y"], w["z"]] for w in msg["waypoints"]],
                               plan.positions_enu, atol=1e-9)
    assert [w["t"] for w in msg["waypoints"]] == [float(t) for t in plan.arrival_times_s]
    assert msg["leg_durations_s"] == [float(d) for d in plan.durations_s]
    assert msg["mission_start_ns"] == log.topic("/mission/plan").t_ns[0]
    wpl_log = open_log(tmp_path / "wpl.mcap")
    assert not wpl_log.has_topic("/mission/plan")
    assert "mission_complete" in [e.event for e in wpl_log.events]
    rows = {r.name: r for r in check_log(wpl_log).rows}
    assert rows["waypoints"].status is CheckStatus.SKIP

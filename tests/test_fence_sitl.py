"""A QGC plan with fence and rally through a real SITL process: upload, download, compare."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest
from test_formats_qgc_plan import qgc_plan_doc
from test_mavlink_support import REPO, SitlProcess, free_udp_port

from qpsfly.app.fly import download_fence_and_rally
from qpsfly.formats.qgc_plan import load_qgc_plan
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.mavlink.mission import MissionClient
from qpsfly.protocol.fence import (
    MAV_MISSION_TYPE_FENCE,
    MAV_MISSION_TYPE_RALLY,
    fence_to_items,
    rally_to_items,
)

pytestmark = pytest.mark.slow


def qpsfly(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "qpsfly", *args], check=False, cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_plan_with_fence_and_rally_up_and_down(tmp_path):
    plan_path = tmp_path / "qgc.plan"
    plan_path.write_text(json.dumps(qgc_plan_doc(terrain_waypoint=False)))
    sent = load_qgc_plan(plan_path)
    terrain_path = tmp_path / "terrain.plan"
    terrain_path.write_text(json.dumps(qgc_plan_doc()))
    port = free_udp_port()
    to = f"udpin:127.0.0.1:{port}"
    with SitlProcess(port, 62) as sitl:
        with MavlinkLink(to, heartbeat_period_s=0) as probe:
            probe.wait_vehicle(60.0)
        args = ("--to", to, "--connect-timeout", "30")
        r = qpsfly("upload", str(plan_path), *args)
        assert r.returncode == 0, r.stderr
        assert "uploaded 9 items, 5 fence items, 1 rally items to system 62" in r.stderr
        out = tmp_path / "down.plan"
        r = qpsfly("download", "-o", str(out), *args)
        assert r.returncode == 0, r.stderr
        assert ("downloaded 9 items, 1 fence polygons, 1 fence circles, 1 rally points "
                "from system 62") in r.stderr
        back = load_qgc_plan(out)
        assert back.fence == sent.fence and back.rally == sent.rally
        # the vehicle stores what it was sent; QGC's frames survive the file
        assert back.items == sent.items

        # what the vehicle holds, item by item, per mission type
        with MavlinkLink(to, heartbeat_period_s=0) as link:
            link.wait_vehicle(30.0)
            client = MissionClient(link)
            fence_items = client.download(mission_type=MAV_MISSION_TYPE_FENCE).items
            rally_items = client.download(mission_type=MAV_MISSION_TYPE_RALLY).items
            assert list(fence_items) == fence_to_items(sent.fence)
            assert list(rally_items) == rally_to_items(sent.rally)
            fence, rally = download_fence_and_rally(client, home_alt_m=753.0)
            assert (fence, rally) == (sent.fence, sent.rally)

        # a terrain-frame waypoint goes to the vehicle, and the vehicle's answer comes back
        r = qpsfly("upload", str(terrain_path), *args)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert r.stderr.strip() == ("qpsfly: error: vehicle refused the mission upload: "
                                    "MAV_MISSION_UNSUPPORTED_FRAME")
        # ...and the refused upload kept the vehicle's mission, fence and rally
        r = qpsfly("download", "-o", str(out), *args)
        assert r.returncode == 0, r.stderr
        again = load_qgc_plan(out)
        assert (again.items, again.fence, again.rally) == (sent.items, sent.fence, sent.rally)

        # qpsfly fly uploads the fence and rally with the mission, then flies QGC's items
        # (takeoff, speed, ROI, loiter, spline, calc.-above-terrain waypoint, land)
        r = qpsfly("fly", str(plan_path), *args, "--timeout", "90", "--no-progress")
        assert r.returncode == 0, r.stderr
        assert "completed: mission complete; reached 6/6 waypoints" in r.stderr
        with MavlinkLink(to, heartbeat_period_s=0) as link:
            link.wait_vehicle(30.0)
            assert download_fence_and_rally(MissionClient(link)) == (sent.fence, sent.rally)

        # a plan without fence and rally clears them, as QGC's upload does
        empty = qgc_plan_doc(terrain_waypoint=False)
        empty["geoFence"] = {"circles": [], "polygons": [], "version": 2}
        empty["rallyPoints"] = {"points": [], "version": 2}
        plan_path.write_text(json.dumps(empty))
        r = qpsfly("upload", str(plan_path), *args)
        assert r.returncode == 0, r.stderr
        r = qpsfly("download", "-o", str(out), *args)
        assert r.returncode == 0, r.stderr
        cleared = load_qgc_plan(out)
        assert cleared.fence.is_empty and cleared.rally == ()
        assert dataclasses.replace(cleared, fence=sent.fence, rally=sent.rally,
                                   cruise_speed_m_s=None, hover_speed_m_s=None,
                                   altitude_mode=None) == \
            dataclasses.replace(sent, cruise_speed_m_s=None, hover_speed_m_s=None,
                                altitude_mode=None)
        assert sitl.alive

"""The fence enforced by a SITL process: a .waypoints mission flown out of the mission's
inclusion circle turns back (RTL home), logs fence_breach, and `qpsfly check` fails its
fence row. Real UDP, a real MCAP log read back."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sitl_process import _write_tile
from test_sitl_support import RawGcs, free_udp_port, start_sitl_process, stop_process

from qpsfly.formats.wpl import read_wpl, write_wpl
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.telemetry import open_log
from qpsfly.telemetry.check import check_log

pytestmark = pytest.mark.slow

ORIGIN = GeoPoint(32.2318344, -110.9543101, 0.0)


def test_a_waypoints_mission_out_of_the_inclusion_circle_returns_and_fails_check(tmp_path):
    frame = LocalFrame(ORIGIN)
    home = frame.to_geo([0.0, 0.0, 753.0])
    _write_tile(tmp_path / "tile.las", frame, 745.0)
    (tmp_path / "m.toml").write_text(
        "[mission]\nname = \"fenced\"\n"
        f"origin = [{ORIGIN.lat_deg}, {ORIGIN.lon_deg}, 0.0]\n"
        f"start = [{home.lat_deg}, {home.lon_deg}, 753.0]\n"
        f"goal = [{home.lat_deg}, {home.lon_deg + 1e-4}, 756.0]\n"
        "[terrain]\nfiles = [\"tile.las\"]\ncrs = \"EPSG:32612\"\nmargin = 20.0\n"
        f"[fence]\ninclusion_circles = [[{home.lat_deg}, {home.lon_deg}, 12.0]]\n")
    # 25 m east: 13 m beyond the fence
    pos = np.array([[0, 0, 753], [0, 0, 757], [25, 0, 757]], float)
    wpl = tmp_path / "out.waypoints"
    write_wpl(Plan(origin=ORIGIN, positions_enu=pos, arrival_times_s=[0, 4, 14]), wpl)
    port = free_udp_port()
    log = tmp_path / "fence.mcap"
    gcs = RawGcs(port, target_system=46)
    proc = start_sitl_process(port, "--sysid", "46", "--speedup", "max", "--mission",
                              str(tmp_path / "m.toml"), "--log", str(log))
    try:
        gcs.wait_heartbeat(30)
        gcs.start_heartbeats()
        assert gcs.upload(read_wpl(wpl)) == 0
        assert gcs.arm().result == 0
        assert gcs.set_mode(mavlink.COPTER_MODE_AUTO).result == 0
        text = gcs.recv_sim("STATUSTEXT", 40.0,
                            lambda m: m.text.startswith("Fence breach"))
        assert text is not None and "outside inclusion circle 0" in text.text
        landed = gcs.recv_sim("STATUSTEXT", 60.0, lambda m: m.text == "Disarming motors")
        assert landed is not None, "the RTL never landed"
    finally:
        gcs.close()
        rc, err = stop_process(proc)
    assert rc == 0, err
    data = open_log(log)
    breach = [e for e in data.events if e.event == "fence_breach"]
    assert len(breach) == 1 and breach[0].text.endswith("RTL to home")
    modes = [e.mode for e in data.events if e.event == "mode"]
    assert modes[-2:] == ["AUTO", "RTL"]
    assert len(data.topic("/mission/fence")) >= 1
    # it never reached the waypoint beyond the fence, and it came home
    assert [e.seq for e in data.events if e.event == "waypoint_reached"] == [3]
    state = data.topic("/vehicle/state").field("position_m")
    h = frame.to_enu(home)
    assert float(np.max(state[:, 0] - h[0])) < 20.0
    assert np.linalg.norm(state[-1, :2] - h[:2]) < 0.5
    # the Foxglove scene: the grid, the planned route and the flown path in one frame, z AMSL
    grid = data.topic("/terrain/grid").messages[-1]
    assert grid["frame_id"] == "world" and grid["pose"]["position"]["z"] == pytest.approx(745.0)
    planned = data.topic("/scene/planned_route").messages[-1]["entities"][0]
    assert planned["frame_id"] == "world" and planned["id"] == "planned_route"
    route = np.array([[p["x"], p["y"], p["z"]] for p in planned["lines"][0]["points"]])
    np.testing.assert_allclose(route[-1], h + [25, 0, 4], atol=0.05)  # the waypoint beyond
    # the flown path: each entity's last version, in order, each starting where the one
    # before ends
    latest = {}
    for message in data.topic("/scene/flown_path").messages:
        for entity in message["entities"]:
            latest[entity["id"]] = [[p["x"], p["y"], p["z"]] for p in entity["lines"][0]["points"]]
    ids = [f"flown_path/{k}" for k in range(len(latest))]
    assert sorted(latest) == sorted(ids) and len(ids) >= 2
    for a, b in itertools.pairwise(ids):
        assert len(latest[a]) == 50 and latest[a][-1] == latest[b][0]
    path = np.concatenate([np.array(latest[k]) for k in ids])
    assert len(path) > 50 and 756.0 < path[:, 2].max() < 760.0  # flown at ~757 m AMSL
    assert np.linalg.norm(path[-1, :2] - h[:2]) < 0.5
    rows = {r.name: r for r in check_log(data).rows}
    assert rows["fence"].status.value == "fail" and rows["fence"].value > 0
    assert "outside inclusion circle 0" in rows["fence"].detail

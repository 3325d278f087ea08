"""Terrain-aware RTL and LAND: the return leg clears every roof between the vehicle and
home, and a landing touches down on the roof or street under the vehicle.

The pure altitude rule on hand-made grids, then the SITL with a mission whose LAS tile has
a 25 m wall between home and the vehicle: RTL climbs over it (a plain RTL at home + 5 m
would fly through it), and the flown log keeps the clearance above the DSM.
"""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_planning_spatial import write_scene_las
from test_sitl import HOME, Rig

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.planning.grid import SearchGrid
from qpsfly.planning.rtl import rtl_cruise_altitude
from qpsfly.terrain import build_mission_map


def _grid(discrete, D=1.0, i0=0, j0=0):
    return SearchGrid.build(np.asarray(discrete, np.int32), i0, j0, D)


def test_terrain_sets_the_return_altitude_only_when_it_is_higher():
    discrete = np.zeros((5, 30), np.int32)
    discrete[:, 14:16] = 20  # a wall across the way home
    grid = _grid(discrete, D=0.5)
    alt = rtl_cruise_altitude(grid, [25 * 0.5, 2 * 0.5, 3.0], [0.0, 1.0, 0.0], min_z_m=5.0,
                              margin_m=1.0)
    assert alt.terrain_floor_m == pytest.approx((20 + 0.5) * 0.5)
    assert alt.cruise_z_m == pytest.approx(10.25 + 1.0) and alt.terrain_limited
    assert not alt.leaves_map and alt.n_cells >= 26
    # the same return on the near side of the wall: the minimum altitude stands
    near = rtl_cruise_altitude(grid, [6.0, 1.0, 3.0], [0.0, 1.0, 0.0], min_z_m=5.0,
                               margin_m=1.0)
    assert near.cruise_z_m == 5.0 and not near.terrain_limited
    assert near.terrain_floor_m == pytest.approx(0.25)


def test_a_wall_the_corridor_only_grazes_still_counts():
    """A diagonal return through a cell corner meets both cells that touch the corner."""
    discrete = np.zeros((10, 10), np.int32)
    discrete[4, 5] = 30  # touches the diagonal (0,0)->(9,9) only at the corner (4.5, 4.5)
    alt = rtl_cruise_altitude(_grid(discrete), [9.0, 9.0, 2.0], [0.0, 0.0, 0.0], min_z_m=3.0)
    assert alt.terrain_floor_m == pytest.approx(30.5)


def test_a_return_leaving_the_map_counts_the_highest_column():
    discrete = np.zeros((4, 10), np.int32)
    discrete[0, 0] = 12  # not on the way, but the unknown outside may be as high
    alt = rtl_cruise_altitude(_grid(discrete), [5.0, 2.0, 2.0], [20.0, 2.0, 0.0], min_z_m=3.0)
    assert alt.leaves_map and alt.terrain_floor_m == pytest.approx(12.5)


# -- the SITL ---------------------------------------------------------------------------------

GROUND_M, WALL_TOP_M, EPSILON = 750.0, 775.0, 0.65


@pytest.fixture
def walled_mission(tmp_path):
    """A LAS tile around HOME: flat ground at 750 m, a wall at x = 20..21 m up to 775 m."""
    frame = LocalFrame(GeoPoint(HOME.lat_deg, HOME.lon_deg, 0.0))
    nx, ny, i0, j0 = 70, 24, -12, -12
    heights = np.full((ny, nx), GROUND_M)
    heights[:, 20 - i0:22 - i0] = WALL_TOP_M
    write_scene_las(tmp_path / "wall.las", frame, heights, i0, j0, 1.0)
    goal = frame.to_geo(np.array([40.0, 0.0, HOME.alt_m]))
    path = tmp_path / "wall.toml"
    path.write_text(f"""[mission]
name = "rtl_wall"
origin = [{HOME.lat_deg}, {HOME.lon_deg}, 0.0]
start = [{HOME.lat_deg}, {HOME.lon_deg}, {HOME.alt_m}]
goal = [{goal.lat_deg:.9f}, {goal.lon_deg:.9f}, {HOME.alt_m}]
[terrain]
files = ["wall.las"]
resolution = 1.0
margin = 8.0
[safety]
epsilon = {EPSILON}
delta = 0.35
""")
    return path


def _goto(r, enu, within_m=0.05, sim_s=120.0):
    p = r.sitl.vehicle.frame.enu_to_local_ned(enu)
    r.gcs.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, r.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000, *p, 0, 0, 0, 0, 0, 0, 0, 0))
    got = r.gcs.recv_sim(
        "LOCAL_POSITION_NED", sim_s,
        lambda m: np.linalg.norm([m.x - p[0], m.y - p[1], m.z - p[2]]) < within_m)
    assert got is not None, f"never reached {enu}"


def _climb_above_home(r, height_m):
    """GUIDED, arm, take off to 4 m, climb to height_m over home; returns home (ENU)."""
    r.gcs.start_heartbeats()
    assert r.gcs.set_mode(mavlink.COPTER_MODE_GUIDED).result == 0
    assert r.gcs.arm().result == 0
    assert r.gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0).result == 0
    assert r.gcs.recv_sim("GLOBAL_POSITION_INT", 30, lambda m: m.relative_alt > 3950)
    home = r.home_enu
    _goto(r, home + [0, 0, height_m])
    return home


def test_rtl_climbs_over_a_wall_between_vehicle_and_home(tmp_path, walled_mission):
    r = Rig(tmp_path, log=True, mission_path=walled_mission)
    try:
        assert r.sitl.vehicle.terrain_grid is not None
        home = _climb_above_home(r, 30.0)
        # over the wall and down on the far side, below its top
        _goto(r, home + [40, 0, 30])
        _goto(r, home + [40, 0, 4])
        n_before = len(r.gcs.received)
        assert r.gcs.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == 0
        landed = r.gcs.recv("HEARTBEAT", 60,
                            lambda m: m.custom_mode == 6 and not m.base_mode & 128)
        assert landed is not None, "RTL did not land and disarm"
        texts = [m.text for m in r.gcs.received[n_before:] if m.get_type() == "STATUSTEXT"]
        assert np.linalg.norm(r.sitl.vehicle.position_m - home) < 0.1
    finally:
        r.close()

    from qpsfly.mission import load_mission
    from qpsfly.telemetry import open_log

    emap = build_mission_map(load_mission(walled_mission))
    log = open_log(r.log_path)
    rtl_ns = next(e.t_ns for e in log.events if e.event == "mode" and e.mode == "RTL")
    state = log.topic("/vehicle/state")
    pos = state.field("position_m")[state.t_ns >= rtl_ns]
    over_wall = (pos[:, 0] > 19.0) & (pos[:, 0] < 22.0)
    assert over_wall.any()
    # the vehicle itself (not only its reference) crossed above the wall with epsilon left
    assert pos[over_wall, 2].min() > WALL_TOP_M + EPSILON
    dsm = emap.elevation_at(pos[:, 0], pos[:, 1])
    inside = np.isfinite(dsm) & (pos[:, 2] > HOME.alt_m + 0.5)  # airborne, over the map
    assert np.all(pos[inside, 2] - dsm[inside] > EPSILON)
    assert any(t.startswith("RTL: climbing to 77") for t in texts), texts


def test_land_touches_down_on_the_roof_or_the_street_below(tmp_path, walled_mission):
    """LAND on top of the wall stops on its top, not at the home altitude inside it; LAND
    beyond it reaches the street, 3 m below home."""
    r = Rig(tmp_path, log=True, mission_path=walled_mission)
    try:
        home = _climb_above_home(r, 30.0)
        _goto(r, [20.5, home[1], 780.0])  # over the middle of the wall's top
        assert r.gcs.set_mode(mavlink.COPTER_MODE_LAND).result == 0
        landed = r.gcs.recv("HEARTBEAT", 60, lambda m: not m.base_mode & 128)
        assert landed is not None, "LAND did not disarm"
        v = r.sitl.vehicle
        assert v.position_m[2] == pytest.approx(WALL_TOP_M, abs=0.05)
        # off the roof again, beyond the wall, and down to the street
        assert r.gcs.set_mode(mavlink.COPTER_MODE_GUIDED).result == 0
        assert r.gcs.arm().result == 0
        assert r.gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0).result == 0
        assert r.gcs.recv_sim("GLOBAL_POSITION_INT", 30,
                              lambda m: m.alt / 1000 > WALL_TOP_M + 2.9) is not None
        _goto(r, [35.0, home[1], WALL_TOP_M + 3.0])
        assert r.gcs.set_mode(mavlink.COPTER_MODE_LAND).result == 0
        assert r.gcs.recv("HEARTBEAT", 60, lambda m: not m.base_mode & 128) is not None
        assert v.position_m[2] == pytest.approx(GROUND_M, abs=0.05)
    finally:
        r.close()
    from qpsfly.telemetry import open_log

    names = [e.event for e in open_log(r.log_path).events]
    assert names.count("landed") == 2 and names.count("takeoff") == 2

"""The SITL's ground is the terrain when its mission has terrain: the SITL as its own
process, ``qpsfly plan`` / ``qpsfly fly`` / ``qpsfly check`` as a user runs them, over
LAS scenes written with laspy.

* A start 5.5 m above the terrain (a platform the LIDAR does not see), a level first leg
  at the start altitude over a building, a goal 5 m below the start: the vehicle stands on
  a pad of its footprint at home and flies over the terrain, not over an endless plane at
  home altitude that it would hit on the way down. The flight passes ``qpsfly check``.
* A hand-made mission straight through a wall: a crash in /mission/events, disarmed, a
  /safety/violations record, ``qpsfly fly`` and ``qpsfly check`` fail.

The ground and the collision rule are unit-tested in tests/test_sim_landing.py.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from test_planning_spatial import write_scene_las
from test_sitl_support import REPO, free_udp_port

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.testing.sitl import SitlProcess

HOME = GeoPoint(32.2318344, -110.9543101, 753.0)
FRAME = LocalFrame(GeoPoint(HOME.lat_deg, HOME.lon_deg, 0.0))


def _qpsfly(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "qpsfly", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout, check=False)


def _mission(tmp_path, name: str, heights: np.ndarray, i0: int, j0: int, goal_enu) -> object:
    write_scene_las(tmp_path / f"{name}.las", FRAME, heights, i0, j0, 1.0)
    goal = FRAME.to_geo(np.asarray(goal_enu, float))
    path = tmp_path / f"{name}.toml"
    path.write_text(f"""[mission]
name = "{name}"
origin = [{HOME.lat_deg}, {HOME.lon_deg}, 0.0]
start = [{HOME.lat_deg}, {HOME.lon_deg}, {HOME.alt_m}]
goal = [{goal.lat_deg:.9f}, {goal.lon_deg:.9f}, {goal.alt_m}]
[terrain]
files = ["{name}.las"]
resolution = 1.0
margin = 8.0
[safety]
epsilon = 0.65
delta = 0.35
""")
    return path


def _fly(source, sitl: SitlProcess, sysid: int) -> subprocess.CompletedProcess:
    return _qpsfly("fly", source, "--to", sitl.url, "--connect-timeout", "60",
                   "--timeout", "120", "--no-progress")


def test_a_start_above_the_terrain_flies_a_level_leg_and_descends_below_it(tmp_path):
    from qpsfly.formats.plan_json import read_plan

    # the terrain 5.5 m below the start, a 4 m building across the way, a street 12 m below
    nx, ny, i0, j0 = 62, 21, -10, -10
    x = np.arange(nx) + i0
    heights = np.where(x < 14, HOME.alt_m - 5.5, HOME.alt_m - 12.0)[None, :].repeat(ny, 0)
    heights[:, (x >= 14) & (x <= 24)] = HOME.alt_m - 2.0
    mission = _mission(tmp_path, "platform", heights, i0, j0, [40.0, 0.0, HOME.alt_m - 5.0])
    r = _qpsfly("terrain", "build", "--mission", mission, "-o", tmp_path / "map.npz")
    assert r.returncode == 0, r.stderr
    r = _qpsfly("plan", mission, "--map", tmp_path / "map.npz", "-o", tmp_path / "plan.json",
                "-q")
    assert r.returncode == 0, r.stderr
    plan = read_plan(tmp_path / "plan.json")
    wps = plan.positions_enu
    assert abs(wps[1, 2] - wps[0, 2]) < 0.05 and np.linalg.norm(wps[1] - wps[0]) > 10.0
    assert wps[-1, 2] < wps[0, 2] - 4.9  # the goal 5 m below the start

    log = tmp_path / "run.mcap"
    port = free_udp_port()
    # the flight does not depend on the sim time it starts at: the knots are on the ns clock
    # (with float-second knots the step at the first knot took the end of leg 1 or the start
    # of leg 2 by rounding, and one of the two commanded -29 rad/s), and the plan was flown
    # as one chain before it was accepted
    with SitlProcess(port, 51, mission=mission, log_path=log, speedup="20") as sitl:
        sitl.wait_ready()
        r = _fly(tmp_path / "plan.json", sitl, 51)
        assert r.returncode == 0, r.stderr
    r = _qpsfly("check", log, "--plan", tmp_path / "plan.json", "--map", tmp_path / "map.npz")
    assert r.returncode == 0, r.stdout + r.stderr

    from qpsfly.telemetry import open_log

    data = open_log(log)
    names = [e.event for e in data.events]
    assert "failsafe" not in names and "crash" not in names
    state = data.topic("/vehicle/state")
    z = state.field("position_m")[:, 2]
    assert z.min() < HOME.alt_m - 4.9  # it did go below the start (and its plane)
    assert np.linalg.norm(state.field("position_m")[-1] - wps[-1]) < 0.35


def test_a_mission_through_a_wall_crashes_disarms_and_fails_the_check(tmp_path):
    from qpsfly.formats.wpl import write_wpl
    from qpsfly.plan import Plan
    from qpsfly.protocol.mission_items import plan_to_items

    nx, ny, i0, j0 = 70, 24, -12, -12
    heights = np.full((ny, nx), HOME.alt_m - 3.0)
    heights[:, 20 - i0:22 - i0] = HOME.alt_m + 22.0  # a wall at x = 20..21 m
    mission = _mission(tmp_path, "wall", heights, i0, j0, [40.0, 0.0, HOME.alt_m])
    h = FRAME.to_enu(HOME)
    plan = Plan(origin=GeoPoint(HOME.lat_deg, HOME.lon_deg, 0.0), positions_enu=h + np.array(
        [[0, 0, 0], [0, 0, 4], [40, 0, 4]], float), arrival_times_s=[0, 4, 24])
    write_wpl(plan_to_items(plan), tmp_path / "through.waypoints")

    log = tmp_path / "crash.mcap"
    port = free_udp_port()
    with SitlProcess(port, 52, mission=mission, log_path=log) as sitl:
        sitl.wait_ready()
        r = _fly(tmp_path / "through.waypoints", sitl, 52)
        assert r.returncode == 1, r.stderr
        assert "disarmed" in r.stderr
        assert sitl.proc.poll() is None  # the vehicle process survives its crash
    r = _qpsfly("check", log)
    assert r.returncode == 1, r.stdout + r.stderr

    from qpsfly.telemetry import open_log

    data = open_log(log)
    events = [(e.event, e.text) for e in data.events]
    crash = [text for name, text in events if name == "crash"]
    assert len(crash) == 1 and "below the DSM" in crash[0], events
    names = [name for name, _ in events]
    assert names.index("disarmed") > names.index("crash")
    violations = data.topic("/safety/violations").messages
    assert any(v["kind"] == "terrain_collision" and v["value"] > 0.1 for v in violations)
    t_crash = next(e.t_ns for e in data.events if e.event == "crash")
    state = data.topic("/vehicle/state")
    x_crash = state.field("position_m")[state.t_ns <= t_crash][-1, 0]
    assert 18.8 < x_crash < 20.0  # at the wall's face (19.5 m) within the footprint



def test_a_map_tif_mission_reads_the_ground_lazily_and_logs_its_window(tmp_path):
    """A mission over a map.tif: the vehicle's ground, landing surface and collision depth
    read the tiled map (anywhere on it), and its /terrain/grid and RTL grid are the mission
    box's window of it: the box ``terrain build --mission`` crops, with the whole map's M_E
    (which sees the kiosk just outside the box; the cropped map continues its edge)."""
    from qpsfly.app.cli import main
    from qpsfly.terrain import ElevationMap, build_map
    from qpsfly.terrain.tiled import TiledLayers
    from sim.config import SitlConfig
    from sim.landing import LandingSite
    from sim.loop import SitlVehicle

    nx, ny, i0, j0 = 70, 24, -12, -12
    heights = np.full((ny, nx), HOME.alt_m - 3.0)
    heights[:, 20 - i0:22 - i0] = HOME.alt_m + 22.0  # a wall at x = 20..21 m
    heights[3:6, 50 - i0:53 - i0] = HOME.alt_m + 9.0  # a kiosk beyond the mission box
    las_mission = _mission(tmp_path, "wall", heights, i0, j0, [40.0, 0.0, HOME.alt_m])
    origin = f"{HOME.lat_deg},{HOME.lon_deg},0"
    # the whole scene, wider than the mission box; and the box alone, in memory
    assert main(["terrain", "build", str(tmp_path / "wall.las"), "--origin", origin,
                 "-o", str(tmp_path / "wall.tif")]) == 0
    assert main(["terrain", "build", "--mission", str(las_mission),
                 "-o", str(tmp_path / "box.npz")]) == 0
    mission = tmp_path / "tif.toml"
    mission.write_text(las_mission.read_text().replace('"wall.las"', '"wall.tif"'))

    sitl = SitlVehicle(SitlConfig(mission_path=mission))
    box = ElevationMap.load(tmp_path / "box.npz")
    whole = build_map([tmp_path / "wall.las"], FRAME, clearance=1.0)
    window = sitl.terrain_map
    assert (window.i0, window.j0, window.shape) == (box.i0, box.j0, box.shape)
    assert window.shape != whole.shape
    rows = slice(box.j0 - whole.j0, box.j0 - whole.j0 + box.shape[0])
    cols = slice(box.i0 - whole.i0, box.i0 - whole.i0 + box.shape[1])
    for name in ("elevation", "expanded", "discrete"):
        assert np.array_equal(getattr(window, name), getattr(whole, name)[rows, cols]), name
    assert np.array_equal(window.elevation, box.elevation)
    assert (window.expanded[:, -2:] > box.expanded[:, -2:]).any()  # the kiosk, seen
    assert np.array_equal(sitl.vehicle.terrain_grid.discrete, window.discrete)
    ground = sitl.vehicle.site.terrain_map
    assert isinstance(ground, TiledLayers)
    reference = LandingSite(sitl.vehicle.home_m, HOME.alt_m, 0.65, whole)
    rng = np.random.default_rng(5)
    for x, y, z in zip(rng.uniform(-10, 56, 200), rng.uniform(-10, 10, 200),
                       rng.uniform(HOME.alt_m - 4, HOME.alt_m + 25, 200)):
        assert sitl.vehicle.site.ground_m(x, y, z) == reference.ground_m(x, y, z)
        assert sitl.vehicle.site.collision_depth_m(x, y, z) == \
            reference.collision_depth_m(x, y, z)
    pts = np.column_stack([rng.uniform(-20, 65, 300), rng.uniform(-20, 20, 300),
                           rng.uniform(HOME.alt_m - 4, HOME.alt_m + 25, 300)])
    on_map = np.asarray(whole.contains_index(*whole.index_of(pts[:, 0], pts[:, 1])))
    for margin in (0.5, 1.0, 3.0):  # --speedup max batching: the same verdicts on the map
        lazy, full = (site.clear_above(pts, margin) for site in (sitl.vehicle.site, reference))
        np.testing.assert_array_equal(lazy[on_map], full[on_map])
        # just off the map the tiled lookup still sees the returns within reach
        assert not (lazy & ~full).any()
    # the kiosk is off the window but on the map: the vehicle still stands on it
    assert sitl.vehicle.site.surface_m(51.0, -7.0) == HOME.alt_m + 9.0

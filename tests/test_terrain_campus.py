"""The synthetic campus: a real LAS 1.4 file, deterministic, and the paper's mission on it."""

import hashlib
from pathlib import Path

import laspy
import numpy as np
import pytest

from qpsfly.app.cli import main
from qpsfly.mission import load_mission
from qpsfly.terrain import build_mission_map, synthesize_campus
from qpsfly.terrain.build import synthetic_tile
from qpsfly.terrain.synthetic import generate_campus_points

MISSION = Path(__file__).resolve().parents[1] / "missions" / "ua_campus.toml"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("qpsfly-cache")


@pytest.fixture(scope="module")
def campus_map(cache):
    return build_mission_map(load_mission(MISSION), cache_dir=cache)


@pytest.fixture(scope="module")
def campus_las(cache, campus_map):
    return synthetic_tile("ua_campus", cache)


def test_campus_file_is_real_las14_with_crs(campus_las):
    las = laspy.read(campus_las)
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
    crs = las.header.parse_crs()
    assert crs.is_compound
    assert crs.sub_crs_list[0].to_epsg() == 6341 and crs.sub_crs_list[1].to_epsg() == 5703
    area = (las.header.maxs[0] - las.header.mins[0]) * (las.header.maxs[1] - las.header.mins[1])
    pulses = int(np.sum(np.asarray(las.return_number) == 1))
    assert 1.0 <= pulses / area <= 2.0  # 1-2 pulses per square metre
    classes = set(np.unique(np.asarray(las.classification)).tolist())
    assert {2, 5, 6, 7, 11, 18} <= classes
    multi = np.asarray(las.number_of_returns) > 1
    assert multi.sum() > 10000
    assert np.all(np.asarray(las.return_number) <= np.asarray(las.number_of_returns))
    assert np.asarray(las.withheld).sum() > 0
    ground = np.asarray(las.z)[np.asarray(las.classification) == 2]
    assert 734.8 < ground.min() and ground.max() < 745.2
    noise = np.asarray(las.z)[np.asarray(las.classification) == 7]
    assert noise.max() > 800.0 and noise.min() < 730.0  # far above and below


def test_campus_scene_facts():
    points = generate_campus_points()
    assert points.n_buildings >= 40 and points.n_trees >= 200
    roofs = points.z[points.classification == 6]
    assert roofs.max() < 790.0 and roofs.min() > 740.0


def test_campus_is_deterministic(tmp_path, campus_las):
    again = synthesize_campus(tmp_path / "again.las")
    digest = hashlib.sha256(again.read_bytes()).hexdigest()
    assert digest == hashlib.sha256(campus_las.read_bytes()).hexdigest()
    other = generate_campus_points(seed=7)
    assert other.x.size != generate_campus_points().x.size


def test_mission_map_on_campus(campus_map):
    mission = load_mission(MISSION)
    emap = campus_map
    assert emap.resolution == 1.0 and emap.clearance == pytest.approx(1.0)
    assert np.isfinite(emap.elevation).all()
    start, goal = mission.start_enu, mission.goal_enu
    # Map = start/goal box + 60 m margin.
    xmin, ymin, xmax, ymax = emap.bounds_enu
    assert xmin <= min(start[0], goal[0]) - 59 and xmax >= max(start[0], goal[0]) + 59
    assert ymin <= min(start[1], goal[1]) - 59 and ymax >= max(start[1], goal[1]) + 59
    # Start and goal are in free space, with room to spare.
    for p in (start, goal):
        assert p[2] > emap.expanded_at(p[0], p[1]) + 5.0
        assert emap.is_free_node(*emap.index_of(p[0], p[1]), emap.k_of(p[2]))
    # The straight line is blocked ...
    t = np.linspace(0.0, 1.0, 4000)[:, None]
    line = start + t * (goal - start)
    assert np.any(line[:, 2] <= emap.expanded_at(line[:, 0], line[:, 1]))
    # ... but the route "climb, cruise at 795 m, descend" is free and below 120 m AGL.
    cruise = 795.0
    assert float(emap.expanded.max()) < cruise
    for p in (start, goal):
        assert cruise - float(emap.elevation_at(p[0], p[1])) < 120.0
    assert float((cruise - emap.elevation).max()) < 120.0
    # Noise, high noise and withheld returns were dropped.
    src = emap.meta["sources"][0]
    assert src["noise_dropped"] > 0 and src["withheld_dropped"] > 0
    assert emap.meta["mission"] == "ua_campus"


def test_cli_build_and_synth_on_campus(
    tmp_path, cache, campus_las, campus_map, capsys, monkeypatch
):
    monkeypatch.setenv("QPSFLY_CACHE", str(cache))
    out = tmp_path / "map.npz"
    assert main(["terrain", "build", "--mission", str(MISSION), "-o", str(out)]) == 0
    from qpsfly.terrain import ElevationMap

    built = ElevationMap.load(out)
    assert np.array_equal(built.expanded, campus_map.expanded)
    las = tmp_path / "campus.las"
    assert main(["terrain", "synth", "ua_campus", "-o", str(las)]) == 0
    assert las.read_bytes() == campus_las.read_bytes()
    captured = capsys.readouterr()
    assert "wrote" in captured.out and captured.err == ""

"""`qpsfly terrain build | info` end to end through qpsfly.app.cli.main, and mission maps."""

import json
from pathlib import Path

import laspy
import numpy as np
import pytest
from pyproj import CRS, Transformer

from qpsfly.app.cli import main
from qpsfly.errors import TerrainError
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.mission import load_mission
from qpsfly.terrain import ElevationMap, build_mission_map

ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)
FRAME = LocalFrame(ORIGIN)


def write_tile(path, *, crs="EPSG:6341", write_crs=True, seed=0):
    """A 60 x 50 m tile at ~740 m with a 20 m block in the middle, 2 returns per m^2."""
    rng = np.random.default_rng(seed)
    n = 6000
    x, y = rng.uniform(-30, 30, n), rng.uniform(-25, 25, n)
    z = 740.0 + 0.02 * x + rng.uniform(0, 0.1, n)
    roof = (np.abs(x) < 8) & (np.abs(y) < 6)
    z[roof] = 760.0
    cls = np.where(roof, 6, 2).astype(np.uint8)
    target = CRS.from_user_input(crs)
    e0, n0 = FRAME.origin_utm
    east, north = Transformer.from_crs(FRAME.crs, target, always_xy=True).transform(x + e0, y + n0)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([np.floor(east.min()), np.floor(north.min()), 0.0])
    if write_crs:
        header.add_crs(target)
    las = laspy.LasData(header)
    las.x, las.y, las.z, las.classification = east, north, z, cls
    las.write(str(path))
    return Path(path)


def geo(x, y, z):
    lat, lon, alt = FRAME.enu_to_geodetic(x, y, z)
    return f"[{float(lat):.9f}, {float(lon):.9f}, {float(alt)}]"


def write_mission(path, files, start_enu, goal_enu, *, margin=5.0, extra=""):
    path.write_text(
        f"""
[mission]
name = "test"
origin = [{ORIGIN.lat_deg}, {ORIGIN.lon_deg}, 0.0]
start = {geo(*start_enu)}
goal = {geo(*goal_enu)}

[terrain]
files = {json.dumps([str(f) for f in files])}
resolution = 1.0
margin = {margin}
{extra}
[safety]
epsilon = 0.65
delta = 0.35
"""
    )
    return path


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("qpsfly: error: ")
    return lines[0]


def test_build_and_info_with_origin(tmp_path, capsys):
    tile = write_tile(tmp_path / "tile.las")
    out_path = tmp_path / "map.npz"
    code, out, err = run(
        capsys,
        "terrain",
        "build",
        tile,
        "--origin",
        "32.2333,-110.9504,0",
        "--resolution",
        "0.5",
        "--clearance",
        "2",
        "-o",
        out_path,
    )
    assert code == 0, err
    assert "wrote" in out and err == ""
    emap = ElevationMap.load(out_path)
    assert emap.resolution == 0.5 and emap.clearance == 2.0
    assert float(emap.elevation.max()) == pytest.approx(760.0, abs=1e-3)
    assert float(emap.expanded.max()) == pytest.approx(762.0, abs=1e-3)
    assert emap.meta["sources"][0]["crs_epsg"] == 6341

    code, out, err = run(capsys, "terrain", "info", out_path)
    assert code == 0, err
    ny, nx = emap.shape
    assert f"{ny} rows x {nx} columns" in out and "resolution: 0.5 m" in out
    assert "clearance:  2 m" in out and "760.00" in out
    code, out, err = run(capsys, "terrain", "info", out_path, "--json")
    info = json.loads(out)
    assert info["shape"] == [ny, nx] and info["elevation_range_m"][1] == pytest.approx(760, 1e-6)
    assert info["meta"]["utm_epsg"] == 32612


def test_build_from_mission_files_and_overrides(tmp_path, capsys):
    tile = write_tile(tmp_path / "tile.laz")
    mission = write_mission(tmp_path / "m.toml", ["tile.laz"], (-20, -15, 745), (20, 15, 750))
    out_path = tmp_path / "map.npz"
    code, _, err = run(capsys, "terrain", "build", "--mission", mission, "-o", out_path)
    assert code == 0, err
    emap = ElevationMap.load(out_path)
    assert emap.clearance == pytest.approx(1.0) and emap.meta["mission"] == "test"
    # The crop: start/goal box grown by the 5 m margin.
    xmin, ymin, xmax, ymax = emap.bounds_enu
    assert xmin == pytest.approx(-25.5, abs=0.6) and xmax == pytest.approx(25.5, abs=0.6)
    assert ymin == pytest.approx(-20.5, abs=0.6) and ymax == pytest.approx(20.5, abs=0.6)
    # An explicit FILE and --resolution override the mission's terrain.
    other = write_tile(tmp_path / "other.las", seed=1)
    code, _, err = run(
        capsys, "terrain", "build", other, "--mission", mission, "--resolution", "2", "-o", out_path
    )
    assert code == 0, err
    emap2 = ElevationMap.load(out_path)
    assert emap2.resolution == 2.0 and emap2.meta["sources"][0]["path"] == str(other)
    assert tile.exists()


def test_build_mission_map_checks_endpoints(tmp_path):
    tile = write_tile(tmp_path / "tile.las")
    ok = load_mission(write_mission(tmp_path / "ok.toml", [tile], (-20, -15, 745), (20, 15, 750)))
    emap = build_mission_map(ok)
    assert emap.expanded_at(-20, -15) < 745
    # On the roof (760 m + r) at 760.5 m: inside the expanded obstacle space.
    inside = load_mission(write_mission(tmp_path / "in.toml", [tile], (0, 0, 760.5), (20, 15, 750)))
    with pytest.raises(TerrainError, match=r"start \(.*\) is inside the expanded obstacle"):
        build_mission_map(inside)
    # Just next to the roof: the Minkowski expansion reaches out 1 m beyond the wall.
    beside = load_mission(
        write_mission(tmp_path / "b.toml", [tile], (20, 15, 750), (8.9, 0.0, 750.0))
    )
    with pytest.raises(TerrainError, match=r"goal .* inside the expanded obstacle"):
        build_mission_map(beside)
    # The goal beyond the data: the crop is clipped to the data, so the goal is outside.
    away = load_mission(
        write_mission(tmp_path / "away.toml", [tile], (-20, -15, 745), (45, 15, 750))
    )
    with pytest.raises(TerrainError, match=r"goal .* is outside the map"):
        build_mission_map(away)
    nowhere = load_mission(
        write_mission(tmp_path / "far.toml", [tile], (900, 900, 745), (950, 950, 750))
    )
    with pytest.raises(TerrainError, match="does not overlap the terrain data"):
        build_mission_map(nowhere)


@pytest.mark.parametrize(
    "make, argv_tail, message",
    [
        (lambda p: p / "missing.las", ["--origin", "32.2333,-110.9504"], "file not found"),
        (
            lambda p: write_tile(p / "nocrs.las", write_crs=False),
            ["--origin", "32.2333,-110.9504"],
            "nocrs.las: no CRS in file; pass --crs",
        ),
        (lambda p: write_tile(p / "t.las"), ["--origin", "north,east"], "--origin"),
        (lambda p: write_tile(p / "t.las"), ["--origin", "95,0"], "latitude"),
        (
            lambda p: write_tile(p / "t.las"),
            ["--origin", "32,-110", "--crs", "EPSG:nope"],
            "not a CRS pyproj knows",
        ),
        (
            lambda p: write_tile(p / "t.las"),
            ["--origin", "32,-110", "--resolution", "-1"],
            "--resolution must be > 0",
        ),
        (
            lambda p: (p / "text.las").write_text("hello") and p / "text.las",
            ["--origin", "32,-110"],
            "not a readable LAS/LAZ file",
        ),
    ],
)
def test_build_errors_are_one_line(tmp_path, capsys, make, argv_tail, message):
    tile = make(tmp_path)
    out_path = tmp_path / "out.npz"
    code, _, err = run(capsys, "terrain", "build", tile, *argv_tail, "-o", out_path)
    assert code == 2
    assert message in one_line_error(err)
    assert not out_path.exists()


def test_truncated_and_obstructed_mission_errors(tmp_path, capsys):
    tile = write_tile(tmp_path / "tile.las")
    data = tile.read_bytes()
    (tmp_path / "cut.las").write_bytes(data[: len(data) // 2])
    code, _, err = run(
        capsys,
        "terrain",
        "build",
        tmp_path / "cut.las",
        "--origin",
        "32.2333,-110.9504",
        "-o",
        tmp_path / "o.npz",
    )
    assert code == 2 and "cut.las: truncated" in one_line_error(err)
    mission = write_mission(tmp_path / "m.toml", [tile], (0, 0, 755), (20, 15, 750))
    existing = tmp_path / "o.npz"
    existing.write_bytes(b"keep me")
    code, _, err = run(capsys, "terrain", "build", "--mission", mission, "-o", existing)
    assert code == 2 and "inside the expanded obstacle space" in one_line_error(err)
    assert existing.read_bytes() == b"keep me"  # nothing corrupted
    code, _, err = run(capsys, "terrain", "info", existing)
    assert code == 2 and "not a readable .npz map" in one_line_error(err)
    code, _, err = run(
        capsys, "terrain", "build", "--mission", tmp_path / "none.toml", "-o", existing
    )
    assert code == 2 and "mission file not found" in one_line_error(err)


def test_build_without_files_or_frame(tmp_path, capsys):
    code, _, err = run(capsys, "terrain", "build", "--origin", "32,-110", "-o", tmp_path / "x")
    assert code == 2 and "give FILE" in one_line_error(err)
    with pytest.raises(SystemExit) as info:
        main(["terrain", "build", "-o", str(tmp_path / "x")])  # argparse: frame required
    assert info.value.code == 2


def test_synth_errors(tmp_path, capsys):
    code, _, err = run(capsys, "terrain", "synth", "ua_campus", "-o", tmp_path / "no" / "c.las")
    assert code == 2 and "does not exist" in one_line_error(err)
    from qpsfly.terrain.synthetic import synthesize

    with pytest.raises(TerrainError, match="unknown synthetic site 'atlantis'"):
        synthesize("atlantis", tmp_path / "a.las")
    with pytest.raises(SystemExit):
        main(["terrain", "synth", "atlantis", "-o", str(tmp_path / "a.las")])

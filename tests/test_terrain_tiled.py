"""map.tif: four real LAZ tiles -> a Cloud-Optimized GeoTIFF, the lazy per-tile M_E / M_E'
(equal to the in-memory map across tile borders), planning from it, and bad input."""

import json
from pathlib import Path

import laspy
import numpy as np
import pytest
import rasterio
from pyproj import CRS, Transformer
from test_terrain_cli import one_line_error, run

from qpsfly.errors import TerrainError
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.mission import load_mission
from qpsfly.planning.corridor import corridor_grid, plan_in_corridor
from qpsfly.planning.planner import plan_spatial, search_grid_for
from qpsfly.terrain.build import build_dsm
from qpsfly.terrain.elevation_map import ElevationMap
from qpsfly.terrain.tiled import NODATA, TiledMap, write_cog, write_dsm

ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)
FRAME = LocalFrame(ORIGIN)
HALF = 60.0  # each LAS tile is 60 m x 60 m; the four meet at ENU (0, 0)


def _to_crs(x, y, crs):
    e0, n0 = FRAME.origin_utm
    target = CRS.from_user_input(crs)
    return Transformer.from_crs(FRAME.crs, target, always_xy=True).transform(x + e0, y + n0)


def write_laz(path, x, y, z, *, crs="EPSG:32612", cls=None):
    """ENU points (metres) as a real LAZ file in ``crs``."""
    east, north = _to_crs(np.asarray(x, float), np.asarray(y, float), crs)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    east, north = np.atleast_1d(east), np.atleast_1d(north)
    low = (np.floor(east.min()), np.floor(north.min())) if east.size else (0.0, 0.0)
    header.offsets = np.array([low[0], low[1], 0.0])
    header.add_crs(CRS.from_user_input(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = east, north, np.asarray(z, float)
    las.classification = np.full(len(las.x), 2, np.uint8) if cls is None else cls
    las.write(str(path))
    return Path(path)


def city_points(seed=0):
    """Ground at ~700 m with holes, a 25 m block over the corner where the four tiles meet,
    a 40 m wall across the middle of the east half, a small tower in the south-west."""
    rng = np.random.default_rng(seed)
    ii, jj = np.meshgrid(np.arange(-HALF + 0.5, HALF), np.arange(-HALF + 0.5, HALF))
    keep = rng.random(ii.shape) < 0.7  # about 30 % of the cells get no return: filled
    x = ii[keep] + rng.uniform(-0.3, 0.3, keep.sum())
    y = jj[keep] + rng.uniform(-0.3, 0.3, keep.sum())
    z = 700.0 + 0.03 * x - 0.02 * y + rng.uniform(0, 0.3, x.size)
    z[(np.abs(x) < 9) & (np.abs(y) < 7)] += 25.0
    z[(x > 20) & (x < 23) & (y > -45) & (y < 40)] += 40.0
    z[(np.abs(x + 35) < 3) & (np.abs(y + 30) < 3)] += 15.0
    return x, y, z


def write_four_tiles(folder: Path, seed=0):
    x, y, z = city_points(seed)
    paths = []
    for name, sx, sy in (("sw", -1, -1), ("se", 1, -1), ("nw", -1, 1), ("ne", 1, 1)):
        sel = (np.sign(x) == sx) & (np.sign(y) == sy)
        paths.append(write_laz(folder / f"{name}.laz", x[sel], y[sel], z[sel]))
    return paths


@pytest.fixture(scope="module")
def four(tmp_path_factory):
    folder = tmp_path_factory.mktemp("four")
    paths = write_four_tiles(folder)
    dsm = build_dsm(paths, FRAME, resolution=1.0)
    return folder, paths, dsm


def geo(x, y, z):
    lat, lon, alt = FRAME.enu_to_geodetic(x, y, z)
    return f"[{float(lat):.9f}, {float(lon):.9f}, {float(alt)}]"


def write_mission(path, files, start, goal, extra=""):
    path.write_text(f"""
[mission]
name = "four_tiles"
origin = [{ORIGIN.lat_deg}, {ORIGIN.lon_deg}, 0.0]
start = {geo(*start)}
goal = {geo(*goal)}

[terrain]
files = {json.dumps([str(f) for f in files])}
resolution = 1.0
margin = 200.0

[planner]
trajectory = "full_stop"
{extra}
[safety]
epsilon = 0.65
delta = 0.35
""")
    return path



def test_build_writes_a_cog_gdal_reads(four, tmp_path, capsys):
    _, paths, dsm = four
    out = tmp_path / "map.tif"
    code, stdout, err = run(capsys, "terrain", "build", *paths, "--origin",
                            f"{ORIGIN.lat_deg},{ORIGIN.lon_deg}", "--tile-cells", "128",
                            "-o", out)
    assert code == 0, err
    assert "Cloud-Optimized GeoTIFF" in stdout
    with rasterio.open(out) as ds:
        assert ds.crs.to_epsg() == FRAME.utm_epsg
        assert ds.dtypes[0] == "float32" and ds.nodata == NODATA
        assert ds.block_shapes[0] == (128, 128)
        assert ds.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        band = ds.read(1)
        # The cell of the ENU point (0.3, 0.2) is where the transform says it is.
        e0, n0 = FRAME.origin_utm
        row, col = ds.index(e0 + 0.3, n0 + 0.2)
    g = dsm.geometry
    south_up = band[::-1]
    assert south_up.shape == g.shape
    # Same M as map.npz, to the float32 the npz stores.
    emap = ElevationMap.from_elevation(dsm.elevation, g.i0, g.j0, 1.0, 1.0)
    assert np.array_equal(south_up, emap.elevation)
    assert band[row, col] == emap.elevation_at(0.3, 0.2)
    assert not (band == NODATA).any()  # holes were filled across the tile borders
    code, stdout, err = run(capsys, "terrain", "info", out)
    assert code == 0 and "1 x 1 of 128 x 128 cells" in stdout, stdout


@pytest.mark.parametrize("clearance", [0.0, 1.0, 2.7, 9.5])
def test_tiled_layers_equal_the_in_memory_map(four, tmp_path, clearance):
    """M_E and M_E' per 32-cell tile, halo from the neighbours, equal the whole-map ones."""
    _, _, dsm = four
    g = dsm.geometry
    path = write_dsm(tmp_path / "map.tif", dsm, block=32, overviews=False)
    reference = ElevationMap.from_elevation(dsm.elevation, g.i0, g.j0, 1.0, clearance)
    with TiledMap.open(path) as tiled:
        assert tiled.n_tiles == (-(-g.nx // 32), -(-g.ny // 32))
        layers = tiled.layers(clearance)
        whole = layers.to_elevation_map()
        for name in ("elevation", "expanded", "discrete"):
            assert np.array_equal(getattr(whole, name), getattr(reference, name)), name
        # The reader's window need not be tile-aligned; point lookups agree too.
        part = layers.to_elevation_map(g.i0 + 7, g.i0 + 101, g.j0 + 33, g.j0 + 90)
        assert np.array_equal(part.expanded, reference.expanded[33:90, 7:101])
        rng = np.random.default_rng(3)
        x, y = rng.uniform(-70, 70, 500), rng.uniform(-70, 70, 500)
        assert np.array_equal(layers.expanded_at(x, y), reference.expanded_at(x, y),
                              equal_nan=True)
    cache = tmp_path / "map.tif.cache" / f"clear_{float(clearance)!r}_1.0"
    assert sorted(p.name for p in cache.glob("expanded_*.npy"))[:1] == ["expanded_0_0.npy"]
    # A second process reads the cached tiles; they are the same numbers.
    with TiledMap.open(path) as again:
        assert np.array_equal(again.layers(clearance).to_elevation_map().discrete,
                              reference.discrete)


def test_cache_of_a_rewritten_map_is_dropped(four, tmp_path):
    _, _, dsm = four
    path = write_dsm(tmp_path / "m.tif", dsm, block=32, overviews=False)
    with TiledMap.open(path) as tiled:
        before = tiled.layers(1.0).expanded_at(0.0, 0.0)
    raised = type(dsm)(dsm.elevation + 10.0, dsm.geometry, dsm.frame, dsm.meta)
    write_dsm(path, raised, block=32, overviews=False)
    with TiledMap.open(path) as tiled:
        assert tiled.layers(1.0).expanded_at(0.0, 0.0) == pytest.approx(before + 10.0)


def test_nodata_cells_are_never_free(tmp_path):
    m = np.full((40, 50), 100.0)
    m[10:14, 20:25] = np.nan
    write_cog(tmp_path / "hole.tif", m, i0=0, j0=0, nx=50, ny=40, resolution_m=1.0,
              frame=FRAME, block=16, overviews=False)
    with TiledMap.open(tmp_path / "hole.tif") as tiled:
        layers = tiled.layers(1.0)
        disc = layers.window("discrete", 0, 50, 0, 40)
        assert (disc[9:15, 19:26] == np.iinfo(np.int32).max).all()
        assert (disc[:5] == 101).all()
        assert np.isnan(layers.elevation_at(21.0, 11.0))
        with pytest.raises(TerrainError, match="nodata"):
            layers.to_elevation_map()


def _mission_ends():
    # From the south-west tile to the north-east one, through the block on the corner
    # where all four tiles meet, and over or around the wall.
    return (-50.0, -48.0, 712.0), (50.0, 45.0, 716.0)


def test_plan_from_the_tiled_map_equals_the_npz_plan(four, tmp_path):
    _, paths, dsm = four
    start, goal = _mission_ends()
    mission = load_mission(write_mission(tmp_path / "m.toml", paths, start, goal))
    r = mission.safety.clearance_m
    g = dsm.geometry
    emap = ElevationMap.from_elevation(dsm.elevation, g.i0, g.j0, 1.0, r)
    path = write_dsm(tmp_path / "map.tif", dsm, block=32, overviews=False)
    reference = plan_spatial(search_grid_for(emap), mission.start_enu, mission.goal_enu,
                             weight=1.1, frame=mission.frame)
    with TiledMap.open(path) as tiled:
        layers = tiled.layers(r)
        spatial, _, corridor = plan_in_corridor(
            layers, mission.start_enu, mission.goal_enu,
            lambda grid, check: plan_spatial(grid, mission.start_enu, mission.goal_enu,
                                             weight=1.1, frame=mission.frame,
                                             check_search=check))
    assert corridor.covers_map  # a 1 km corridor holds this small map
    assert np.array_equal(spatial.grid_path, reference.grid_path)
    np.testing.assert_array_equal(spatial.waypoints_m, reference.waypoints_m)
    # the path crosses the tile borders: it visits tiles on both sides of each
    i, j = spatial.grid_path[:, 0], spatial.grid_path[:, 1]
    assert (i < 0).any() and (i > 0).any() and (j < 0).any() and (j > 0).any()


@pytest.mark.parametrize(("goal_x", "half_width", "bound", "outcomes"), [
    # a 6 m corridor walled off by the block over the tile corner: no path, twice
    (14.0, 3.0, 1.0, ["no path", "no path", "path"]),
    # 22 m: a path round the block, but along the corridor's edge: rejected, widened
    (14.0, 11.0, 1.0, ["along the edge", "path"]),
    # the same path kept by a search whose own bound (w = 1.5) it meets
    (14.0, 11.0, 1.5, ["path"]),
    # to the far side of the wall: round its end, 44 m off the line
    (30.0, 6.0, 1.0, ["no path", "no path", "no path", "path"]),
])
def test_a_corridor_is_widened_until_it_does_not_shape_the_path(four, tmp_path, goal_x,
                                                                half_width, bound, outcomes):
    """Under a 15 m AGL ceiling (no climbing over the 25 m block or the 40 m wall) the
    corridor is doubled while A* finds no path in it or its path hugs the edge beyond the
    search's bound, and the path it ends with is as short as the one over the whole map."""
    from qpsfly.planning.corridor import _AlongEdge
    from qpsfly.planning.planner import SearchFailed

    _, _, dsm = four
    g = dsm.geometry
    emap = ElevationMap.from_elevation(dsm.elevation, g.i0, g.j0, 1.0, 1.0)
    path = write_dsm(tmp_path / "map.tif", dsm, block=32, overviews=False)
    start, goal = (-30.0, 0.0, 712.0), (goal_x, 0.0, 712.0)
    agl = 15.0
    full = plan_spatial(search_grid_for(emap, agl), start, goal, weight=1.0)
    seen = []

    def search(grid, check):
        try:
            result = plan_spatial(grid, start, goal, weight=1.0, check_search=check)
        except SearchFailed:
            seen.append("no path")
            raise
        except _AlongEdge:
            seen.append("along the edge")
            raise
        seen.append("path")
        return result

    with TiledMap.open(path) as tiled:
        layers = tiled.layers(1.0)
        first = corridor_grid(layers, start, goal, half_width, max_altitude_agl_m=agl)
        assert first.tiles_read < tiled.n_tiles[0] * tiled.n_tiles[1]
        assert first.grid.blocked.any() and not first.covers_map
        spatial, _, corridor = plan_in_corridor(layers, start, goal, search,
                                                half_width_m=half_width,
                                                max_altitude_agl_m=agl, suboptimality=bound)
    assert seen == outcomes
    assert corridor.half_width_m == half_width * 2 ** (len(outcomes) - 1)
    assert spatial.search.length_m == pytest.approx(full.search.length_m)
    if outcomes[0] == "no path":  # the path lies outside the first corridor
        assert abs(spatial.grid_path[:, 1]).max() > half_width


def test_plan_cli_from_map_tif_and_map_npz(four, tmp_path, capsys):
    _, paths, _ = four
    start, goal = _mission_ends()
    mission = write_mission(tmp_path / "m.toml", paths, start, goal)
    plans = {}
    for suffix in ("npz", "tif"):
        out_map = tmp_path / f"map.{suffix}"
        code, _, err = run(capsys, "terrain", "build", "--mission", mission, "-o", out_map)
        assert code == 0, err
        code, _, err = run(capsys, "plan", mission, "--map", out_map, "-o",
                           tmp_path / f"plan_{suffix}.json", "-q")
        assert code == 0, err
        plans[suffix] = json.loads((tmp_path / f"plan_{suffix}.json").read_text())
    # a mission whose terrain is the map.tif plans from it without --map
    tif_mission = tmp_path / "tif.toml"
    tif_mission.write_text(mission.read_text().replace(
        json.dumps([str(f) for f in paths]), json.dumps([str(tmp_path / "map.tif")])))
    code, _, err = run(capsys, "plan", tif_mission, "-o", tmp_path / "plan_own.json", "-q")
    assert code == 0, err
    plans["own"] = json.loads((tmp_path / "plan_own.json").read_text())
    a, b, c = plans["npz"], plans["tif"], plans["own"]
    assert [w["x"] for w in a["waypoints"]] == [w["x"] for w in b["waypoints"]]
    assert [w["t"] for w in a["waypoints"]] == [w["t"] for w in b["waypoints"]]
    assert [w["y"] for w in c["waypoints"]] == [w["y"] for w in b["waypoints"]]
    assert b["parameters"]["spatial"]["corridor"]["covers_map"] is True
    assert (tmp_path / "map.tif.cache" / "clear_1.0_1.0").is_dir()


def test_overlapping_tiles_in_different_crss_are_refused(tmp_path, capsys):
    x, y, z = city_points()
    west = x < 10
    east = x > -10  # a 20 m strip in both
    a = write_laz(tmp_path / "utm.laz", x[west], y[west], z[west])
    b = write_laz(tmp_path / "spcs.laz", x[east], y[east], z[east], crs="EPSG:6341")
    for out in ("map.tif", "map.npz"):
        code, _, err = run(capsys, "terrain", "build", a, b, "--origin",
                           f"{ORIGIN.lat_deg},{ORIGIN.lon_deg}", "-o", tmp_path / out)
        assert code == 2
        line = one_line_error(err)
        assert "utm.laz" in line and "spcs.laz" in line and "different CRSs" in line
    # The same split in one CRS is a mosaic; and tiles in two CRSs that only touch are too.
    c = write_laz(tmp_path / "utm_east.laz", x[east], y[east], z[east])
    code, _, err = run(capsys, "terrain", "build", a, c, "--origin",
                       f"{ORIGIN.lat_deg},{ORIGIN.lon_deg}", "-o", tmp_path / "ok.tif")
    assert code == 0, err
    d = write_laz(tmp_path / "spcs_east.laz", x[x > 10.5], y[x > 10.5], z[x > 10.5],
                  crs="EPSG:6341")
    e = write_laz(tmp_path / "utm_west.laz", x[x < 9.5], y[x < 9.5], z[x < 9.5])
    code, _, err = run(capsys, "terrain", "build", e, d, "--origin",
                       f"{ORIGIN.lat_deg},{ORIGIN.lon_deg}", "-o", tmp_path / "ok2.tif")
    assert code == 0, err


def test_a_tile_with_no_points_is_refused(tmp_path, capsys):
    x, y, z = city_points()
    good = write_laz(tmp_path / "good.laz", x, y, z)
    empty = write_laz(tmp_path / "empty.laz", [], [], [])
    code, _, err = run(capsys, "terrain", "build", good, empty, "--origin",
                       f"{ORIGIN.lat_deg},{ORIGIN.lon_deg}", "-o", tmp_path / "map.tif")
    assert code == 2
    assert one_line_error(err) == f"qpsfly: error: {empty}: tile has no points"


def test_not_a_qpsfly_tif(tmp_path, capsys):
    with rasterio.open(tmp_path / "plain.tif", "w", driver="GTiff", width=8, height=8, count=1,
                       dtype="float32", crs="EPSG:32612",
                       transform=rasterio.Affine(1, 0, 0, 0, -1, 8)) as ds:
        ds.write(np.zeros((1, 8, 8), np.float32))
    code, _, err = run(capsys, "terrain", "info", tmp_path / "plain.tif")
    assert code == 2 and "no QPSFLY_MAP tag" in one_line_error(err)
    (tmp_path / "junk.tif").write_bytes(b"not a tiff")
    code, _, err = run(capsys, "terrain", "info", tmp_path / "junk.tif")
    assert code == 2 and "not a readable GeoTIFF" in one_line_error(err)


def test_check_reads_a_map_tif_as_it_reads_map_npz(four, tmp_path):
    from qpsfly.app.cli.logs import load_terrain

    _, _, dsm = four
    g = dsm.geometry
    ElevationMap.from_elevation(dsm.elevation, g.i0, g.j0, 1.0, 1.0,
                                meta=dsm.meta).save(tmp_path / "map.npz")
    write_dsm(tmp_path / "map.tif", dsm, overviews=False)
    a, b = load_terrain(tmp_path / "map.npz"), load_terrain(tmp_path / "map.tif")
    assert np.array_equal(a.elevation, b.elevation)
    assert (a.i0, a.j0, a.resolution_m, a.origin) == (b.i0, b.j0, b.resolution_m, b.origin)
    assert not (tmp_path / "map.tif.cache").exists()  # M only: nothing expanded


def test_a_map_tif_of_another_origin_is_refused(four, tmp_path, capsys):
    _, paths, dsm = four
    write_dsm(tmp_path / "map.tif", dsm, overviews=False)
    start, goal = _mission_ends()
    text = write_mission(tmp_path / "m.toml", paths, start, goal).read_text()
    moved = tmp_path / "moved.toml"
    moved.write_text(text.replace(f"origin = [{ORIGIN.lat_deg}, {ORIGIN.lon_deg}, 0.0]",
                                  f"origin = [{ORIGIN.lat_deg + 1e-4}, {ORIGIN.lon_deg}, 0.0]"))
    code, _, err = run(capsys, "plan", moved, "--map", tmp_path / "map.tif", "-o",
                       tmp_path / "plan.json", "-q")
    assert code == 2 and "differs from the mission's" in one_line_error(err)


def test_a_banded_build_equals_the_whole_map_build(four, tmp_path):
    """map.tif built band by band (32-row bands, a tile read once per band it meets) holds
    the whole-map M: with the default fill reach the M of map.npz; with a 3-cell reach
    the whole-map fill bounded alike, a 20 m gap's middle left nodata."""
    from qpsfly.terrain.build import build_cog
    from qpsfly.terrain.expand import float32_ceil
    from qpsfly.terrain.las import LasTile
    from qpsfly.terrain.raster import CellMaxGrid, fill_holes

    _, paths, dsm = four
    g = dsm.geometry
    meta = build_cog(tmp_path / "banded.tif", paths, FRAME, band_cells=32 * g.nx, block=32,
                     overviews=False)
    assert meta["bands"]["count"] == -(-g.ny // 32) and meta["cells_nodata"] == 0
    assert meta["points_kept"] == dsm.meta["points_kept"]
    with TiledMap.open(tmp_path / "banded.tif") as tiled:
        m = tiled.layers(1.0).window("elevation", g.i0, g.i0 + g.nx, g.j0, g.j0 + g.ny)
    reference = ElevationMap.from_elevation(dsm.elevation, g.i0, g.j0, 1.0, 1.0)
    assert np.array_equal(m, reference.elevation)

    x, y, z = city_points()
    gap = (np.abs(x - 30) < 10) & (np.abs(y - 30) < 10)
    sparse = write_laz(tmp_path / "gap.laz", x[~gap], y[~gap], z[~gap])
    build_cog(tmp_path / "gap.tif", [sparse], FRAME, band_cells=32 * g.nx, block=32,
              fill_reach_cells=3, overviews=False)
    tile = LasTile(sparse, FRAME)
    geometry = type(g).covering(tile.bounds_enu, 1.0)
    grid = CellMaxGrid(geometry)
    for chunk in tile.chunks():
        flat, inside = geometry.flat_index(chunk.x, chunk.y)
        grid.add(flat[chunk.keep[inside]], chunk.z[inside][chunk.keep[inside]])
    bounded, _ = fill_holes(grid.maxima, max_rings=3)
    with TiledMap.open(tmp_path / "gap.tif") as tiled:
        assert (tiled.i0, tiled.j0, tiled.shape) == (geometry.i0, geometry.j0, geometry.shape)
        m = tiled.layers(1.0).window("elevation", tiled.i0, tiled.i0 + tiled.nx, tiled.j0,
                                     tiled.j0 + tiled.ny)
        centre = tiled.layers(1.0).discrete_at(30, 30)
    expected = float32_ceil(np.where(np.isfinite(bounded), bounded, 0.0))  # as stored
    expected[~np.isfinite(bounded)] = np.nan
    np.testing.assert_array_equal(m, expected)
    assert np.isnan(m).sum() > 0 and centre == np.iinfo(np.int32).max


def test_corridor_cells_are_the_centres_within_the_half_width():
    """Row by row, the corridor's interval of cells is exactly the cells whose centres lie
    within the half width of the segment (random segments, widths, a degenerate one)."""
    from qpsfly.planning.corridor import _corridor_rows, _segment_distance

    rng = np.random.default_rng(0)
    xs = ys = np.arange(-120, 121, dtype=float)
    for n in range(200):
        a = rng.uniform(-50, 50, 2)
        b = a if n % 10 == 0 else a + rng.uniform(-60, 60, 2)
        hw = rng.uniform(0.5, 20)
        inside = _segment_distance(xs[None, :], ys[:, None], a, b) <= hw
        lo, hi = _corridor_rows(a, b, hw, ys)
        assert np.array_equal((xs[None, :] >= lo[:, None]) & (xs[None, :] <= hi[:, None]),
                              inside)


def test_widening_stops_at_the_node_budget_and_at_the_size_cap(four, tmp_path, monkeypatch):
    import qpsfly.planning.corridor as corridor_module
    from qpsfly.errors import PlanningError
    from qpsfly.planning.astar import BudgetExhausted

    _, _, dsm = four
    path = write_dsm(tmp_path / "map.tif", dsm, block=32, overviews=False)
    start, goal = (-30.0, 0.0, 712.0), (14.0, 0.0, 712.0)
    calls = []

    def search(budget):
        def run(grid, check):
            calls.append(grid.shape)
            return plan_spatial(grid, start, goal, weight=1.0, node_budget=budget,
                                check_search=check)
        return run

    with TiledMap.open(path) as tiled:
        layers = tiled.layers(1.0)
        with pytest.raises(BudgetExhausted):
            plan_in_corridor(layers, start, goal, search(50), half_width_m=3.0,
                             max_altitude_agl_m=15.0)
        assert len(calls) == 1  # no wider corridor tried
        monkeypatch.setattr(corridor_module, "MAX_CORRIDOR_CELLS", 40 * 40)
        with pytest.raises(PlanningError, match=r"unreachable .* in a 12 m corridor, and a "
                                                r"24 m one would need"):
            plan_in_corridor(layers, start, goal, search(100_000), half_width_m=6.0,
                             max_altitude_agl_m=15.0)

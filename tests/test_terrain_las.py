"""LAS/LAZ ingest on real files written by laspy: CRSs, units, mosaics, filtering, errors."""

from pathlib import Path

import laspy
import numpy as np
import pytest
from pyproj import CRS, Transformer

from qpsfly.errors import TerrainError
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.terrain import build_map
from qpsfly.terrain.las import LasTile

FRAME = LocalFrame(GeoPoint(32.2333, -110.9504, 0.0))
BOUNDS = (-20.0, -15.0, 29.0, 24.0)  # ENU metres; the scene fills it


def write_las(
    path,
    x,
    y,
    z_m,
    *,
    crs="EPSG:32612",
    frame=FRAME,
    version="1.4",
    point_format=6,
    classification=None,
    withheld=None,
    returns=None,
    write_crs=True,
    z_to_m=1.0,
    scale=0.001,
):
    """Write ENU points (metres) as a real LAS/LAZ in ``crs`` (heights in 1/z_to_m units)."""
    target = CRS.from_user_input(crs)
    horizontal = target.sub_crs_list[0] if target.is_compound else target
    e0, n0 = frame.origin_utm
    east, north = Transformer.from_crs(frame.crs, horizontal, always_xy=True).transform(
        np.asarray(x) + e0, np.asarray(y) + n0
    )
    header = laspy.LasHeader(point_format=point_format, version=version)
    xy_scale = 1e-8 if horizontal.is_geographic else scale  # degrees need finer steps
    header.scales = np.array([xy_scale, xy_scale, scale])
    header.offsets = np.array([np.floor(np.min(east)), np.floor(np.min(north)), 0.0])
    if write_crs:
        header.add_crs(target)
    las = laspy.LasData(header)
    las.x, las.y = east, north
    las.z = np.asarray(z_m) / z_to_m
    n = len(las.x)
    las.classification = np.full(n, 2, np.uint8) if classification is None else classification
    if withheld is not None:
        las.withheld = withheld.astype(np.uint8)
    if returns is not None:
        las.return_number, las.number_of_returns = returns
    las.write(str(path))
    return Path(path)


def scene(seed=0):
    """Ground at ~740 m, a 12 m building, a tree with 3 returns, noise and withheld spikes.

    Points sit within 0.3 m of 1 m cell centres so any CRS round trip keeps their cells.
    """
    rng = np.random.default_rng(seed)
    ii, jj = np.meshgrid(np.arange(-19, 29), np.arange(-14, 24))
    keep = rng.random(ii.shape) < 0.75  # holes to fill
    x = ii[keep] + rng.uniform(-0.3, 0.3, keep.sum())
    y = jj[keep] + rng.uniform(-0.3, 0.3, keep.sum())
    z = 740.0 + 0.05 * x + 0.02 * y + rng.uniform(0, 0.2, x.size)
    cls = np.full(x.size, 2, np.uint8)
    on_roof = (x > 0) & (x < 10) & (y > 5) & (y < 12)
    z[on_roof] += 12.0
    cls[on_roof] = 6
    tree_x = np.array([-10.1, -10.0, -9.9])
    tree_y = np.array([-5.0, -5.1, -4.9])
    tree_z = np.array([748.0, 745.0, 739.6])
    x, y, z = np.r_[x, tree_x], np.r_[y, tree_y], np.r_[z, tree_z]
    cls = np.r_[cls, [5, 5, 2]].astype(np.uint8)
    n_ret = np.r_[np.ones(x.size - 3), [3, 3, 3]].astype(np.uint8)
    r_num = np.r_[np.ones(x.size - 3), [1, 2, 3]].astype(np.uint8)
    withheld = np.zeros(x.size, bool)
    # Spikes that must not reach M: low/high noise and a withheld return.
    spikes = [
        (-15.0, 0.0, 990.0, 7, False),
        (20.0, 20.0, 1200.0, 18, False),
        (5.0, -10.0, 700.0, 7, False),
        (15.0, -5.0, 900.0, 6, True),
    ]
    for sx, sy, sz, sc, sw in spikes:
        x, y, z = np.r_[x, sx], np.r_[y, sy], np.r_[z, sz]
        cls = np.r_[cls, sc].astype(np.uint8)
        withheld = np.r_[withheld, sw]
        n_ret, r_num = np.r_[n_ret, 1].astype(np.uint8), np.r_[r_num, 1].astype(np.uint8)
    return {
        "x": x,
        "y": y,
        "z": z,
        "classification": cls,
        "withheld": withheld,
        "returns": (r_num, n_ret),
    }


def write_scene(path, **kw):
    s = scene()
    return write_las(
        path,
        s["x"],
        s["y"],
        s["z"],
        classification=s["classification"],
        withheld=s["withheld"],
        returns=s["returns"],
        **kw,
    )


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = write_scene(tmp_path_factory.mktemp("ref") / "utm.las")
    return build_map([path], FRAME, resolution=1.0, clearance=1.0, bounds_enu=BOUNDS)


def test_dsm_is_highest_kept_return_per_cell(reference):
    s = scene()
    emap = reference
    assert emap.elevation.dtype == np.float32 and emap.expanded.dtype == np.float32
    assert emap.discrete.dtype == np.int32
    assert np.isfinite(emap.elevation).all()
    kept = ~np.isin(s["classification"], (7, 18)) & ~s["withheld"]
    x, y, z = s["x"][kept], s["y"][kept], s["z"][kept]
    # Every kept point is at or below M of its cell ...
    assert np.all(emap.elevation_at(x, y) >= z - 1e-3)  # 1 mm: the file's z quantum
    # ... and a cell with returns holds exactly the highest one.
    i, j = emap.index_of(x, y)
    highest = {}
    for a, b, h in zip(i, j, z):
        highest[(a, b)] = max(highest.get((a, b), -np.inf), h)
    for (a, b), h in highest.items():
        assert abs(emap.elevation[b - emap.j0, a - emap.i0] - h) < 2e-3
    # The tree's first return is an obstacle; the noise and withheld spikes are not.
    assert emap.elevation_at(-10.0, -5.0) == pytest.approx(748.0, abs=2e-3)
    assert float(emap.elevation.max()) < 753.0
    assert float(emap.elevation.min()) > 738.0
    src = emap.meta["sources"][0]
    assert src["noise_dropped"] == 3 and src["withheld_dropped"] == 1
    assert src["kept"] == kept.sum() and emap.meta["cells_filled"] > 0
    assert emap.meta["utm_epsg"] == 32612 and src["crs_epsg"] == 32612


def test_filled_holes_are_not_lower_than_neighbouring_returns(reference):
    emap = reference
    roof_cells = emap.elevation[5 - emap.j0 + 1 : 12 - emap.j0, 0 - emap.i0 + 1 : 10 - emap.i0]
    # Any empty cell inside the roof took a roof height, not the ground's.
    assert roof_cells.min() > 750.0


@pytest.mark.parametrize(
    "name, crs, version, point_format, z_to_m",
    [
        ("nad83-2011-utm-compound.las", "EPSG:6341+5703", "1.4", 6, 1.0),
        ("stateplane-ft-geotiff.las", "EPSG:2868", "1.2", 3, 0.3048),
        ("stateplane-ft-navd88-m.las", "EPSG:2868+5703", "1.4", 7, 1.0),
        ("stateplane-ft-navd88-ftus.laz", "EPSG:2868+6360", "1.4", 6, 0.3048006096012192),
        ("utm-las13.las", "EPSG:32612", "1.3", 1, 1.0),
        ("wgs84-geographic.las", "EPSG:4326", "1.4", 6, 1.0),
        ("utm.laz", "EPSG:32612", "1.4", 6, 1.0),
    ],
)
def test_every_crs_and_unit_gives_the_same_map(
    tmp_path, reference, name, crs, version, point_format, z_to_m
):
    path = write_scene(
        tmp_path / name, crs=crs, version=version, point_format=point_format, z_to_m=z_to_m
    )
    tile = LasTile(path, FRAME)
    assert tile.units.vertical_to_m == pytest.approx(z_to_m, rel=1e-12)
    emap = build_map([path], FRAME, resolution=1.0, clearance=1.0, bounds_enu=BOUNDS)
    assert emap.shape == reference.shape and (emap.i0, emap.j0) == (reference.i0, reference.j0)
    assert np.allclose(emap.elevation, reference.elevation, atol=2e-3)
    assert np.allclose(emap.expanded, reference.expanded, atol=2e-3)
    assert emap.meta["sources"][0]["compressed"] == name.endswith(".laz")


def test_us_survey_foot_projection_scales_heights(tmp_path):
    # Colorado Central (ftUS), no vertical CRS: z takes the horizontal unit.
    frame = LocalFrame(GeoPoint(39.74, -104.99, 0.0))
    rng = np.random.default_rng(4)
    x, y = rng.uniform(-20, 20, 500), rng.uniform(-20, 20, 500)
    z = 1600.0 + rng.uniform(0, 5, 500)
    path = write_las(
        tmp_path / "co.las", x, y, z, crs="EPSG:2232", frame=frame, z_to_m=0.3048006096012192
    )
    tile = LasTile(path, frame)
    assert tile.units.vertical_source == "horizontal unit"
    assert tile.units.vertical_to_m == pytest.approx(1200 / 3937, rel=1e-12)
    emap = build_map([path], frame)
    assert float(emap.elevation.max()) == pytest.approx(z.max(), abs=2e-3)
    assert np.all(emap.elevation_at(x, y) >= z - 2e-3)
    # Read as international feet instead, the heights would be 3.2 mm lower: not what we got.
    assert float(emap.elevation.max()) > z.max() * 0.3048 / 0.3048006096012192 + 1e-3


def test_two_tiles_are_mosaicked(tmp_path, reference):
    s = scene()
    west = s["x"] < 6.0
    east = s["x"] > 2.0  # overlapping strip
    paths = []
    for mask, name in ((west, "west.las"), (east, "east.laz")):
        paths.append(
            write_las(
                tmp_path / name,
                s["x"][mask],
                s["y"][mask],
                s["z"][mask],
                classification=s["classification"][mask],
                withheld=s["withheld"][mask],
            )
        )
    emap = build_map(paths, FRAME, resolution=1.0, clearance=1.0, bounds_enu=BOUNDS)
    assert np.array_equal(emap.elevation, reference.elevation)
    assert len(emap.meta["sources"]) == 2
    # Without bounds the map covers the union of both tiles.
    union = build_map(paths, FRAME)
    xmin, ymin, xmax, ymax = union.bounds_enu
    assert xmin <= s["x"].min() and xmax >= s["x"].max()
    assert ymin <= s["y"].min() and ymax >= s["y"].max()


def test_chunked_reading_gives_the_same_map(tmp_path, reference):
    path = write_scene(tmp_path / "chunks.laz")
    emap = build_map([path], FRAME, bounds_enu=BOUNDS, chunk_size=97)
    assert np.array_equal(emap.elevation, reference.elevation)


def test_file_without_crs_needs_override(tmp_path, reference):
    path = write_scene(tmp_path / "nocrs.las", write_crs=False)
    with pytest.raises(TerrainError, match=r"nocrs.las: no CRS in file; pass --crs"):
        build_map([path], FRAME, bounds_enu=BOUNDS)
    emap = build_map([path], FRAME, bounds_enu=BOUNDS, crs="EPSG:32612")
    assert np.array_equal(emap.elevation, reference.elevation)
    assert emap.meta["sources"][0]["crs_source"] == "override"


def test_override_wins_over_file_crs(tmp_path, reference):
    # The VLR says State Plane feet but the numbers are UTM metres; the user knows better.
    las = laspy.read(write_scene(tmp_path / "utm.las"))
    las.header.add_crs(CRS.from_epsg(2868))
    las.write(str(tmp_path / "mislabelled.las"))
    assert LasTile(tmp_path / "mislabelled.las", FRAME).crs.to_epsg() == 2868
    with pytest.raises(TerrainError, match="does not overlap"):
        build_map([tmp_path / "mislabelled.las"], FRAME, bounds_enu=BOUNDS)
    emap = build_map([tmp_path / "mislabelled.las"], FRAME, crs="EPSG:32612", bounds_enu=BOUNDS)
    assert emap.meta["sources"][0]["crs_source"] == "override"
    assert np.array_equal(emap.elevation, reference.elevation)


def test_bad_crs_override(tmp_path):
    path = write_scene(tmp_path / "a.las")
    with pytest.raises(TerrainError, match="not a CRS pyproj knows"):
        build_map([path], FRAME, crs="EPSG:0")


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_truncated_file(tmp_path, suffix):
    path = write_scene(tmp_path / f"full{suffix}")
    data = path.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(TerrainError, match=r"cut\.la[sz]: (truncated|corrupt)") as info:
        build_map([cut], FRAME, bounds_enu=BOUNDS)
    assert "\n" not in str(info.value)


def test_truncated_at_a_record_boundary(tmp_path):
    path = write_scene(tmp_path / "full.las")
    with laspy.open(path) as r:
        offset, size = r.header.offset_to_point_data, r.header.point_format.size
    cut = tmp_path / "short.las"
    cut.write_bytes(path.read_bytes()[: offset + 10 * size])
    with pytest.raises(TerrainError, match=r"short\.las: truncated LAS file"):
        build_map([cut], FRAME)


def test_not_a_las_file(tmp_path):
    bogus = tmp_path / "tile.las"
    bogus.write_text("x,y,z\n1,2,3\n")
    with pytest.raises(TerrainError, match=r"tile\.las: not a readable LAS/LAZ file"):
        build_map([bogus], FRAME)
    tiny = tmp_path / "tiny.laz"
    tiny.write_bytes(b"LASF")
    with pytest.raises(TerrainError, match=r"tiny\.laz: not a readable LAS/LAZ file"):
        build_map([tiny], FRAME)
    with pytest.raises(TerrainError, match=r"missing\.las: file not found"):
        build_map([tmp_path / "missing.las"], FRAME)
    with pytest.raises(TerrainError, match="is a directory"):
        build_map([tmp_path], FRAME)
    with pytest.raises(TerrainError, match="no LAS/LAZ files given"):
        build_map([], FRAME)


def test_tile_outside_the_area(tmp_path):
    near = write_scene(tmp_path / "near.las")
    s = scene()
    far = write_las(tmp_path / "far.las", s["x"] + 5000.0, s["y"], s["z"])
    with pytest.raises(TerrainError, match=r"far\.las: tile .* does not overlap the requested"):
        build_map([near, far], FRAME, bounds_enu=BOUNDS)


def test_no_points_left_after_filtering(tmp_path):
    rng = np.random.default_rng(2)
    x, y = rng.uniform(0, 10, 50), rng.uniform(0, 10, 50)
    cls = np.where(np.arange(50) % 2 == 0, 7, 18).astype(np.uint8)
    path = write_las(
        tmp_path / "noise.las",
        x,
        y,
        np.full(50, 800.0),
        classification=cls,
        withheld=np.arange(50) % 5 == 0,
    )
    with pytest.raises(TerrainError, match="no points left"):
        build_map([path], FRAME)


def test_map_resolution_and_clearance_parameters(tmp_path):
    path = write_scene(tmp_path / "r.las")
    coarse = build_map([path], FRAME, resolution=2.0, clearance=3.0, bounds_enu=BOUNDS)
    assert coarse.resolution == 2.0 and coarse.clearance == 3.0
    assert coarse.i0 == int(np.floor(BOUNDS[0] / 2 + 0.5))
    assert float(coarse.expanded.max()) == pytest.approx(float(coarse.elevation.max()) + 3.0)
    with pytest.raises(TerrainError, match="resolution must be > 0"):
        build_map([path], FRAME, resolution=0.0)

"""ElevationMap: Eq. F indexing, lookups, the map.npz contract and its round trip."""

import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

from qpsfly.errors import TerrainError
from qpsfly.terrain import ElevationMap
from qpsfly.terrain.elevation_map import OUTSIDE_DISCRETE
from qpsfly.terrain.expand import discretise


@pytest.fixture
def emap():
    rng = np.random.default_rng(7)
    m = 740.0 + rng.uniform(0, 30, (6, 9))
    return ElevationMap.from_elevation(
        m, i0=-4, j0=10, resolution=0.5, clearance=1.0, meta={"origin": [32.2333, -110.9504, 0.0]}
    )


def test_eq_f_indexing_and_bounds(emap):
    assert emap.shape == (6, 9)
    assert emap.bounds_enu == (-2.25, 4.75, 2.25, 7.75)
    # Eq. F: i = floor(x / D + 1/2); cell (i, j) centred at (i D, j D).
    assert emap.index_of(0.0, 5.0) == (0, 10)
    assert emap.index_of(0.2499, 5.2499) == (0, 10)
    assert emap.index_of(0.25, 5.25) == (1, 11)
    assert emap.index_of(-0.25, 4.75) == (0, 10)
    i, j = emap.index_of(np.array([-2.25, 2.2]), np.array([4.75, 7.7]))
    assert i.tolist() == [-4, 4] and j.tolist() == [10, 15]
    assert emap.contains_index(-4, 10) and emap.contains_index(4, 15)
    assert not emap.contains_index(5, 15) and not emap.contains_index(-4, 9)
    assert emap.contains_index(np.array([-5, 0]), np.array([12, 12])).tolist() == [False, True]
    assert emap.k_of(740.24) == 1480 and emap.k_of(740.26) == 1481


def test_lookups_inside_and_outside(emap):
    assert emap.elevation_at(0.0, 5.0) == emap.elevation[0, 4]
    assert emap.expanded_at(2.0, 7.5) == emap.expanded[5, 8]
    assert np.isnan(emap.elevation_at(2.3, 5.0)) and np.isnan(emap.expanded_at(0.0, 4.7))
    x = np.array([0.0, 100.0, -2.0])
    y = np.array([5.0, 5.0, 7.7])
    got = emap.expanded_at(x, y)
    assert got[0] == emap.expanded[0, 4] and np.isnan(got[1]) and got[2] == emap.expanded[5, 0]
    assert emap.discrete_at(0, 10) == emap.discrete[0, 4]
    assert emap.discrete_at(99, 10) == OUTSIDE_DISCRETE == np.iinfo(np.int32).max
    d = emap.discrete_at(np.array([0, 99]), np.array([10, 10]))
    assert d.dtype == np.int32 and d[1] == OUTSIDE_DISCRETE
    k = int(emap.discrete[0, 4])
    assert emap.is_free_node(0, 10, k + 1) and not emap.is_free_node(0, 10, k)
    assert not emap.is_free_node(99, 10, 10**6)


def test_expanded_and_discrete_consistent(emap):
    assert np.all(emap.expanded >= emap.elevation + emap.clearance - 1e-4)
    assert np.array_equal(
        emap.discrete, np.floor(emap.expanded.astype(np.float64) / 0.5 + 0.5).astype(np.int32)
    )
    with pytest.raises(ValueError):
        emap.elevation[0, 0] = 0.0  # frozen value: arrays are read-only


def test_npz_round_trip_and_contract(tmp_path, emap):
    path = emap.save(tmp_path / "map.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.npz"]  # no temp left behind
    with np.load(path, allow_pickle=False) as npz:
        assert set(npz.files) == {
            "elevation",
            "expanded",
            "discrete",
            "i0",
            "j0",
            "resolution",
            "clearance",
            "meta",
        }
        assert npz["elevation"].dtype == np.float32 and npz["expanded"].dtype == np.float32
        assert npz["discrete"].dtype == np.int32
        assert int(npz["i0"]) == -4 and int(npz["j0"]) == 10
        assert float(npz["resolution"]) == 0.5 and float(npz["clearance"]) == 1.0
        assert json.loads(str(npz["meta"]))["origin"] == [32.2333, -110.9504, 0.0]
    umask = os.umask(0o022)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600
    back = ElevationMap.load(path)
    for name in ("elevation", "expanded", "discrete"):
        assert np.array_equal(getattr(back, name), getattr(emap, name))
    assert (back.i0, back.j0, back.resolution, back.clearance) == (-4, 10, 0.5, 1.0)
    assert back.meta == emap.meta


def test_load_errors(tmp_path, emap):
    with pytest.raises(TerrainError, match="map file not found"):
        ElevationMap.load(tmp_path / "nope.npz")
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(TerrainError, match=r"junk\.npz: not a readable \.npz map"):
        ElevationMap.load(junk)
    partial = tmp_path / "partial.npz"
    np.savez(partial, elevation=emap.elevation)
    with pytest.raises(TerrainError, match="not a qpsfly map"):
        ElevationMap.load(partial)
    path = emap.save(tmp_path / "m.npz")
    with np.load(path) as npz:
        items = {k: npz[k] for k in npz.files}
    bad = dict(items, expanded=items["expanded"][:2])
    np.savez(tmp_path / "shape.npz", **bad)
    with pytest.raises(TerrainError, match=r"shape\.npz: expanded has shape"):
        ElevationMap.load(tmp_path / "shape.npz")
    nan = dict(items, elevation=np.full_like(items["elevation"], np.nan))
    np.savez(tmp_path / "nan.npz", **nan)
    with pytest.raises(TerrainError, match="NaN"):
        ElevationMap.load(tmp_path / "nan.npz")
    np.savez(tmp_path / "meta.npz", **dict(items, meta=np.array("{oops")))
    with pytest.raises(TerrainError, match="'meta' is not JSON"):
        ElevationMap.load(tmp_path / "meta.npz")
    assert zipfile.is_zipfile(path)


def test_save_errors_leave_nothing(tmp_path, emap):
    with pytest.raises(TerrainError, match="does not exist"):
        emap.save(tmp_path / "missing-dir" / "map.npz")
    target = tmp_path / "keep.npz"
    target.write_bytes(b"old")
    bad = ElevationMap.from_elevation(np.zeros((2, 2)), 0, 0, 1.0, 1.0, meta={"x": float("nan")})
    with pytest.raises(TerrainError, match="not JSON-able"):
        bad.save(target)
    assert target.read_bytes() == b"old"


def test_from_elevation_rejects_bad_input():
    with pytest.raises(TerrainError, match="NaN"):
        ElevationMap.from_elevation(np.array([[1.0, np.nan]]), 0, 0, 1.0, 1.0)
    with pytest.raises(TerrainError, match="2-D"):
        ElevationMap.from_elevation(np.zeros(3), 0, 0, 1.0, 1.0)
    with pytest.raises(TerrainError, match="resolution"):
        ElevationMap.from_elevation(np.zeros((2, 2)), 0, 0, 0.0, 1.0)
    with pytest.raises(TerrainError, match="clearance"):
        ElevationMap.from_elevation(np.zeros((2, 2)), 0, 0, 1.0, -1.0)


def _tampered(tmp_path, emap, name, **layers):
    """emap saved, then its npz rewritten with some layers replaced (a real file)."""
    path = emap.save(tmp_path / "good.npz")
    with np.load(path) as npz:
        items = {k: npz[k] for k in npz.files}
    items.update(layers)
    out = tmp_path / f"{name}.npz"
    np.savez(out, **items)
    return out


def test_load_refuses_layers_that_contradict_each_other(tmp_path, emap):
    e = emap.expanded
    flat = ElevationMap.from_elevation(np.full(emap.shape, 740.0), emap.i0, emap.j0,
                                       emap.resolution, emap.clearance)
    lower = e.copy()
    lower[2, 3] -= 0.01  # a centimetre under the exact expansion
    cases = {
        # elevation with the buildings, expanded/discrete of bare ground: plans through them
        "bare": ({"expanded": flat.expanded, "discrete": flat.discrete},
                 r"bare\.npz: expanded \(M_E\) is below elevation \(M\) at \d+ of 54 cells"),
        "lower": ({"expanded": lower, "discrete": discretise(lower, emap.resolution)},
                  (r"expanded \(M_E\) is below the expansion of elevation \(M\) by clearance "
                  r"1 m at 1 of 54 cells, first \(i, j\) = \(-1, 12\)")),
        "discrete": ({"discrete": emap.discrete - 1},
                     r"discrete \(M_E'\) is not floor\(M_E / 0.5 \+ 1/2\) at 54 of 54 cells"),
        "clearance": ({"clearance": np.float64(0.5)},
                      (r"clearance 0.5 m disagrees with expanded - elevation = 1 m at flat "
                      r"cells: \d+ of 54 cells")),
        "epsg": ({"meta": np.array(json.dumps({"origin": [32.2333, -110.9504, 0.0],
                                                "utm_epsg": 32613}))},
                 ("meta utm_epsg 32613 is not the UTM zone of meta origin "
                 r"\(32.2333, -110.95\): EPSG:32612")),
        "origin": ({"meta": np.array(json.dumps({"origin": [132.0, 0.0, 0.0]}))},
                   r"meta origin must be \[lat, lon, alt\] \(latitude 132.0 outside"),
    }
    for name, (layers, message) in cases.items():
        with pytest.raises(TerrainError, match=message) as info:
            ElevationMap.load(_tampered(tmp_path, emap, name, **layers))
        assert "\n" not in str(info.value), name
    # a conservative M_E (higher than the exact expansion, M_E' to match) is accepted: here
    # at the lowest cell, which no ball leaves flat
    higher = e.copy()
    higher[np.unravel_index(np.argmin(emap.elevation), emap.shape)] += np.float32(0.5)
    back = ElevationMap.load(_tampered(tmp_path, emap, "higher", expanded=higher,
                                       discrete=discretise(higher, emap.resolution)))
    assert np.array_equal(back.expanded, higher)


def test_a_contradictory_map_file_is_refused_by_plan_in_one_line(tmp_path, capsys):
    """The campus map with M_E and M_E' of bare ground under its buildings: before the load
    check, ``qpsfly plan --map`` planned straight through the roofs."""
    from qpsfly.app.cli import main as qpsfly_main
    from qpsfly.mission import load_mission
    from qpsfly.terrain import build_mission_map

    mission = Path(__file__).resolve().parents[1] / "missions" / "ua_campus.toml"
    campus = build_mission_map(load_mission(mission))
    ground = np.full(campus.shape, float(campus.elevation.min()))
    bare = ElevationMap.from_elevation(ground, campus.i0, campus.j0, campus.resolution,
                                       campus.clearance)
    bad = _tampered(tmp_path, campus, "campus", expanded=bare.expanded, discrete=bare.discrete)
    code = qpsfly_main(["plan", str(mission), "--map", str(bad), "-o", str(tmp_path / "p.json"),
                        "-q"])
    _out, err = capsys.readouterr()
    assert code == 2 and not (tmp_path / "p.json").exists()
    assert err.count("\n") == 1 and err.startswith("qpsfly: error: "), err
    assert "campus.npz: expanded (M_E) is below elevation (M)" in err

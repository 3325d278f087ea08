"""Minkowski expansion M_E, discretisation M_E', hole filling: properties by brute force."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from qpsfly.terrain import ElevationMap
from qpsfly.terrain.expand import cap_structure, discretise, float32_ceil, minkowski_expand
from qpsfly.terrain.raster import fill_holes


def box_distance(px, py, pz, emap: ElevationMap):
    """Distance from a point to every DSM cell box (-inf, M] of the map, brute force."""
    d = emap.resolution
    ny, nx = emap.shape
    ii = np.arange(nx) + emap.i0
    jj = np.arange(ny) + emap.j0
    # Closest point of each box [(i-1/2)D, (i+1/2)D] horizontally (closed box).
    dx = np.maximum(0.0, np.abs(px - ii * d) - d / 2)[None, :]
    dy = np.maximum(0.0, np.abs(py - jj * d) - d / 2)[:, None]
    dz = np.maximum(0.0, pz - emap.elevation.astype(np.float64))
    return np.sqrt(dx**2 + dy**2 + dz**2)


maps = st.tuples(
    st.integers(1, 7),
    st.integers(1, 7),
    st.sampled_from([0.25, 0.5, 1.0, 1.5, 2.0]),
    st.floats(0.0, 3.5),
    st.integers(0, 2**32 - 1),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    maps,
    st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 2)), min_size=1, max_size=8),
)
def test_points_above_expanded_map_are_farther_than_r_from_every_box(params, points):
    ny, nx, d, r, seed = params
    rng = np.random.default_rng(seed)
    # Flat areas, walls and spikes: a mix of smooth and abrupt heights.
    elevation = rng.choice([0.0, 3.0, 10.0], size=(ny, nx)) + rng.uniform(0, 4, (ny, nx))
    i0, j0 = int(rng.integers(-5, 5)), int(rng.integers(-5, 5))
    emap = ElevationMap.from_elevation(elevation, i0, j0, d, r)
    xmin, ymin, xmax, ymax = emap.bounds_enu
    for ux, uy, lift in points:
        x = xmin + ux * (xmax - xmin) * (1 - 1e-9)
        y = ymin + uy * (ymax - ymin) * (1 - 1e-9)
        z = float(emap.expanded_at(x, y)) + 1e-7 + lift
        assert np.isfinite(z)
        assert box_distance(x, y, z, emap).min() > r


@settings(max_examples=80, deadline=None)
@given(maps)
def test_expansion_is_tight(params):
    """M_E is the least safe height: just below it, some point of the cell is within r."""
    ny, nx, d, r, seed = params
    rng = np.random.default_rng(seed)
    elevation = rng.uniform(0, 12, (ny, nx))
    emap = ElevationMap.from_elevation(elevation, 0, 0, d, r)
    for row in range(ny):
        for col in range(nx):
            # Try the corners and edge midpoints of the closed cell box: the nearest point
            # of the cell to any other box is one of them.
            cx, cy = col * d, row * d
            best = np.inf
            for ox in (-0.5, 0.0, 0.5):
                for oy in (-0.5, 0.0, 0.5):
                    px = cx + ox * d
                    py = cy + oy * d
                    z = float(emap.expanded[row, col]) - 1e-4
                    best = min(best, box_distance(px, py, z, emap).min())
            assert best <= r + 1e-9


def test_cap_structure_footprint_for_r_equal_d():
    footprint, cap = cap_structure(1.0, 1.0)
    assert footprint.shape == (5, 5)
    # Corners (2, 2) are sqrt(2) m away; edge (2, 0) exactly 1 m: included, cap 0.
    assert not footprint[0, 0] and not footprint[4, 4]
    assert footprint[0, 2] and cap[0, 2] == 0.0
    assert cap[1:4, 1:4].tolist() == [[1.0] * 3] * 3
    # (dj, di) = (2, 1): the boxes are 1 m apart north-south, 0 m east-west.
    assert footprint[0, 1] and cap[0, 1] == 0.0
    assert footprint.sum() == 21


def test_single_spike_expansion_values():
    m = np.zeros((9, 9))
    m[4, 4] = 10.0
    emap = ElevationMap.from_elevation(m, 0, 0, 1.0, 2.0)
    e = emap.expanded
    assert e[4, 4] == pytest.approx(12.0)
    assert e[4, 5] == pytest.approx(12.0)  # neighbour touches the spike's box
    assert e[4, 6] == pytest.approx(10 + np.sqrt(4 - 1))  # 1 m gap
    assert e[4, 7] == pytest.approx(10.0)  # 2 m gap: cap 0 but still within r
    assert e[4, 8] == pytest.approx(2.0)  # 3 m gap: only the flat ground + r
    assert e[6, 6] == pytest.approx(10 + np.sqrt(4 - 2))


def test_expansion_matches_brute_force_definition():
    rng = np.random.default_rng(3)
    m = rng.uniform(0, 30, (12, 10))
    d, r = 0.7, 1.6
    got = minkowski_expand(m, d, r)
    ny, nx = m.shape
    want = np.full_like(m, -np.inf)
    for j in range(ny):
        for i in range(nx):
            for jj in range(ny):
                for ii in range(nx):
                    dist = d * np.hypot(max(0, abs(i - ii) - 1), max(0, abs(j - jj) - 1))
                    if dist <= r:
                        want[j, i] = max(want[j, i], m[jj, ii] + np.sqrt(r * r - dist * dist))
    assert np.all(got >= want)
    assert np.allclose(got, want, atol=1e-4)


@given(st.floats(-1000, 9000), st.sampled_from([0.2, 0.5, 1.0, 2.0, 3.0]))
def test_discrete_map_free_iff_node_cell_above_expanded(height, d):
    expanded = float32_ceil(np.array([[height]]))
    k_max = int(discretise(expanded, d)[0, 0])
    me = float(expanded[0, 0])
    # Eq. M_E': k_max is the k of an obstacle point (z = (k - 1/2) D <= M_E) ...
    assert (k_max - 0.5) * d <= me + 1e-9
    # ... and every free node (k > M_E') has its whole vertical cell above M_E.
    assert (k_max + 1 - 0.5) * d > me
    assert (k_max + 1) * d > me


def test_float32_ceil_never_rounds_down():
    values = np.random.default_rng(1).uniform(700, 800, 10000)
    out = float32_ceil(values)
    assert out.dtype == np.float32
    assert np.all(out.astype(np.float64) >= values)
    assert np.all(out.astype(np.float64) - values < 1e-4)


def naive_fill(grid):
    g = grid.copy()
    while not np.isfinite(g).all():
        nb = ndimage.grey_dilation(
            np.where(np.isfinite(g), g, -np.inf), size=(3, 3), mode="constant", cval=-np.inf
        )
        empty = ~np.isfinite(g)
        g[empty & np.isfinite(nb)] = nb[empty & np.isfinite(nb)]
    return g


@pytest.mark.parametrize("density", [0.9, 0.5, 0.05, 0.002])
def test_fill_holes_is_iterated_highest_neighbour(density):
    rng = np.random.default_rng(int(density * 1000))
    grid = rng.uniform(0, 50, (60, 45))
    grid[rng.random(grid.shape) > density] = -np.inf
    grid[0, 0] = 5.0
    filled, n = fill_holes(grid)
    assert n == int((~np.isfinite(grid)).sum())
    assert np.isfinite(filled).all()
    data = np.isfinite(grid)
    assert np.array_equal(filled[data], grid[data])
    assert np.array_equal(filled, naive_fill(grid))
    # Never lower than a data neighbour.
    nb = ndimage.grey_dilation(np.where(data, grid, -np.inf), size=(3, 3), mode="nearest")
    assert np.all(filled[~data] >= nb[~data])


def test_fill_holes_needs_data():
    with pytest.raises(ValueError):
        fill_holes(np.full((3, 3), -np.inf))

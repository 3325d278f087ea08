"""Frames: the paper's Table 3 reproduced through pyproj (EPSG:32612)."""

import numpy as np
import pytest

from qpsfly.frames import (
    GeoPoint,
    LocalFrame,
    deg_to_e7,
    e7_to_deg,
    enu_to_ned,
    ned_to_enu,
    utm_epsg_for,
)

ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)

# Paper Table 3: lat, lon, AMSL, utm x, utm y.
TABLE3 = [
    (32.2318344, -110.9543101, 753, -368, -162),
    (32.2320113, -110.9540943, 756, -348, -143),
    (32.2320203, -110.9540836, 757, -347, -142),
    (32.2320293, -110.9540730, 758, -346, -141),
    (32.2320383, -110.9540624, 759, -345, -140),
    (32.2330393, -110.9528838, 759, -234, -29),
    (32.2330483, -110.9528731, 760, -233, -28),
    (32.2336525, -110.9521617, 762, -166, 39),
    (32.2342206, -110.9514927, 762, -103, 102),
    (32.2380538, -110.9486297, 758, 166, 527),
]


def test_origin_zone_is_utm_12n():
    assert LocalFrame(ORIGIN).utm_epsg == 32612
    assert utm_epsg_for(-33.9, 18.4) == 32734


@pytest.mark.parametrize("row", range(10))
def test_table3_rows(row):
    lat, lon, alt, x, y = TABLE3[row]
    enu = LocalFrame(ORIGIN).to_enu(GeoPoint(lat, lon, alt))
    tol = 0.05 if 1 <= row <= 8 else 1.0  # rows 1 and 10 are the unsnapped endpoints
    assert abs(enu[0] - x) <= tol and abs(enu[1] - y) <= tol, enu
    assert enu[2] == alt


def test_enu_geodetic_round_trip():
    frame = LocalFrame(ORIGIN)
    rng = np.random.default_rng(7)
    pts = rng.uniform(-2000, 2000, size=(50, 3)) + [0, 0, 750]
    lat, lon, alt = frame.enu_to_geodetic(pts[:, 0], pts[:, 1], pts[:, 2])
    x, y, z = frame.geodetic_to_enu(lat, lon, alt)
    np.testing.assert_allclose(np.stack([x, y, z], axis=1), pts, atol=1e-6)


def test_ned_mapping_and_inverse():
    frame = LocalFrame(GeoPoint(32.2333, -110.9504, 750.0))
    enu = np.array([10.0, 20.0, 760.0])
    ned = frame.enu_to_local_ned(enu)
    np.testing.assert_allclose(ned, [20.0, 10.0, -10.0])
    np.testing.assert_allclose(frame.local_ned_to_enu(ned), enu)
    v = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(ned_to_enu(enu_to_ned(v)), v)


def test_e7_round_trip():
    assert deg_to_e7(32.2318344) == 322318344
    assert deg_to_e7(-110.9543101) == -1109543101
    assert e7_to_deg(322318344) == pytest.approx(32.2318344, abs=1e-12)


def test_one_vector_and_one_angle_take_the_same_values_as_arrays():
    # the telemetry's single-vector paths must give the bits the array paths give
    rng = np.random.default_rng(11)
    vectors = rng.normal(size=(200, 3)) * 1e3
    batch = enu_to_ned(vectors, 753.0)
    for v, expected in zip(vectors, batch):
        out = enu_to_ned(v, 753.0)
        assert out.shape == (3,) and np.array_equal(out, expected)
    # every degree, and values exactly halfway between two e7 steps (both round to even)
    degrees = np.concatenate([rng.uniform(-180.0, 180.0, 500), (np.arange(-20, 20) + 0.5) / 1e7])
    as_array = deg_to_e7(degrees)
    scalars = [deg_to_e7(float(d)) for d in degrees]
    assert all(type(s) is int for s in scalars)
    assert scalars == as_array.tolist()

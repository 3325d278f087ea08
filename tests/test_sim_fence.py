"""The fence as the vehicle enforces it (sim.fence, qpsfly.protocol.local_fence) and the
``fence`` row of qpsfly check, on a Vehicle driven chunk by chunk and a real MCAP log."""

from __future__ import annotations

import numpy as np
import pytest
from test_sim_support import HOME, Wire, make_vehicle, square_items

from qpsfly.frames import LocalFrame
from qpsfly.protocol.enums import CopterMode as Mode
from qpsfly.protocol.fence import (
    Fence,
    FenceCircle,
    FencePolygon,
    FenceZone,
    RallyPoint,
    fence_to_items,
    rally_to_items,
)
from qpsfly.protocol.local_fence import LocalFence
from qpsfly.telemetry import FlightLog, open_log
from qpsfly.telemetry.check import get_check
from sim.fence import return_point

FRAME = LocalFrame(HOME)
INC, EXC = FenceZone.INCLUSION, FenceZone.EXCLUSION


def _geo(east_m: float, north_m: float) -> tuple[float, float]:
    lat, lon, _ = FRAME.enu_to_geodetic(*(FRAME.to_enu(HOME) + [east_m, north_m, 0.0]))
    return float(lat), float(lon)


def test_local_fence_zones_and_ceiling():
    square = FencePolygon((_geo(-5, -5), _geo(5, -5), _geo(5, 5), _geo(-5, 5)), INC)
    hole = FenceCircle(_geo(3, 0), 1.0, EXC)
    fence = LocalFence.from_fence(Fence((square,), (hole,), ceiling_m=HOME.alt_m + 10), FRAME)
    h = FRAME.to_enu(HOME)
    pts = h + np.array([[0, 0, 1], [6, 0, 1], [3, 0, 1], [0, 0, 11], [-4.9, 4.9, 9.9]])
    np.testing.assert_array_equal(fence.inside(pts), [True, False, False, False, True])
    assert fence.breach(pts[0]) is None
    assert fence.breach(pts[1]) == "outside inclusion polygon 0"
    assert fence.breach(pts[2]) == "inside exclusion circle 0"
    assert fence.breach(pts[3]).startswith("above the ceiling")
    back = LocalFence.from_payload(fence.to_payload())
    np.testing.assert_array_equal(back.inside(pts), fence.inside(pts))


def test_a_breach_returns_to_the_nearest_rally_point_or_home():
    h = FRAME.to_enu(HOME)
    rally = (RallyPoint(*_geo(30, 0), 5.0), RallyPoint(*_geo(-30, 0), 8.0))
    target, name = return_point(h + [20, 0, 3], h, rally, FRAME, HOME.alt_m)
    assert name == "rally point 0"
    np.testing.assert_allclose(target, h + [30, 0, 5], atol=0.01)
    assert return_point(h + [20, 0, 3], h, (), FRAME, HOME.alt_m)[1] == "home"


def _fly_out_of_a_circle(rally=()):
    v = make_vehicle()
    wire = Wire(v)
    circle = Fence(circles=(FenceCircle(_geo(0, 0), 10.0, INC),))
    assert wire.upload(fence_to_items(circle)) == 0
    if rally:
        assert wire.upload(rally_to_items(rally)) == 0
    assert v.fence is not None
    # out to 20 m east: 10 m beyond the circle
    assert wire.upload(square_items(v, [[0, 0, 0], [0, 0, 4], [20, 0, 4]], [0, 4, 12])) == 0
    assert v.arm().accepted and v.set_mode(Mode.AUTO).accepted
    events = []
    while v.t_s < 120.0 and v.armed:
        v.step(20, v.t_s)
        events += v.drain()[1]
    return v, events


def test_flying_out_of_an_inclusion_circle_is_a_breach_rtl_home():
    v, events = _fly_out_of_a_circle()
    breach = [e for e in events if e.name == "fence_breach"]
    assert len(breach) == 1 and breach[0].text.startswith("outside inclusion circle 0")
    assert breach[0].text.endswith("RTL to home") and breach[0].mode == "RTL"
    texts = [e.text for e in events if e.name == "statustext"]
    assert any(t.startswith("Fence breach: outside inclusion circle 0") for t in texts)
    modes = [e.mode for e in events if e.name == "mode"]
    assert modes[-1] == "RTL"
    # it turned at the fence, not at the waypoint, and landed at home
    assert not v.armed
    np.testing.assert_allclose(v.position_m[:2], v.home_m[:2], atol=0.3)


def test_a_breach_with_rally_points_lands_at_the_nearest():
    v, events = _fly_out_of_a_circle((RallyPoint(*_geo(25, 0), 4.0),
                                      RallyPoint(*_geo(-25, 0), 4.0)))
    breach = next(e for e in events if e.name == "fence_breach")
    assert breach.text.endswith("RTL to rally point 0")
    assert not v.armed
    np.testing.assert_allclose(v.position_m[:2], v.home_m[:2] + [25, 0], atol=0.3)


def _log(path, fence_payload, xs):
    n = len(xs)
    t = np.arange(n, dtype=np.int64) * 20_000_000
    pos = np.column_stack([xs, np.zeros(n), np.full(n, 760.0)])
    z = np.zeros((n, 3))
    ref = np.zeros((n, 5, 3))
    ref[:, 0] = pos
    with FlightLog(path, frame=FRAME) as log:
        if fence_payload is not False:
            log.fence(0, fence_payload)
        log.samples(t, position_m=pos, velocity_m_s=z, euler_rad=z, omega_rad_s=z,
                    thrust_n=np.full(n, 8.0), reference=ref,
                    rotor_speed_rad_s=np.full((n, 4), 300.0),
                    rotor_command_rad_s=np.full((n, 4), 300.0))
    return open_log(path)


@pytest.mark.parametrize("xs, status, value", [
    ([0.0, 5.0, 9.0], "pass", 0.0),
    ([0.0, 5.0, 12.0, 15.0], "fail", 2.0),
])
def test_check_fence_row(tmp_path, xs, status, value):
    fence = LocalFence((( INC, 0.0, 0.0, 10.0),), (), None)
    row, = get_check("fence")(_log(tmp_path / "f.mcap", fence.to_payload(), xs))
    assert (row.status.value, row.value) == (status, value)
    if status == "fail":
        assert row.first_t_s == pytest.approx(0.04) and "outside inclusion circle 0" in row.detail


def test_check_fence_row_is_na_without_a_fence(tmp_path):
    row, = get_check("fence")(_log(tmp_path / "a.mcap", False, [0.0, 50.0]))
    assert row.status.value == "n/a"
    row, = get_check("fence")(_log(tmp_path / "b.mcap", None, [0.0, 50.0]))
    assert row.status.value == "n/a"


def test_a_breach_at_speed_brakes_ahead_and_returns_within_the_rotor_bounds():
    v = make_vehicle()
    wire = Wire(v)
    circle = Fence(circles=(FenceCircle(_geo(0, 0), 15.0, INC),))
    assert wire.upload(fence_to_items(circle)) == 0
    # a fast 60 m leg east: about 9 m/s at the fence
    assert wire.upload(square_items(v, [[0, 0, 0], [0, 0, 4], [60, 0, 4]], [0, 4, 14])) == 0
    assert v.arm().accepted and v.set_mode(Mode.AUTO).accepted
    events, xs = [], []
    while v.t_s < 80.0 and v.armed:
        v.step(20, v.t_s)
        events += v.drain()[1]
        xs.append(v.position_m[0] - v.home_m[0])
    assert [e.name for e in events].count("fence_breach") == 1
    assert not [e for e in events if e.name == "violation"], "rotor or tracking bound"
    assert not v.armed
    np.testing.assert_allclose(v.position_m[:2], v.home_m[:2], atol=0.3)


def test_fence_margin_is_the_distance_to_the_nearest_boundary_on_the_allowed_side():
    square = FencePolygon((_geo(-10, -10), _geo(10, -10), _geo(10, 10), _geo(-10, 10)), INC)
    hole = FenceCircle(_geo(5, 0), 2.0, EXC)
    fence = LocalFence.from_fence(Fence((square,), (hole,), ceiling_m=HOME.alt_m + 20), FRAME)
    h = FRAME.to_enu(HOME)
    pts = h + np.array([[0, 0, 5], [-9, 0, 5], [5, 0, 5], [0, 0, 19.5], [12, 0, 5],
                        [0, 0, 25], [-5, 0, 5]])
    expected = [3.0, 1.0, -2.0, 0.5, -2.0, -5.0, 5.0]  # hole 3 m off, wall 1 m, ...
    np.testing.assert_allclose(fence.margin_m(pts), expected, atol=0.02)
    # the sign agrees with inside() everywhere
    rng = np.random.default_rng(3)
    cloud = h + rng.uniform([-15, -15, 0], [15, 15, 25], (400, 3))
    np.testing.assert_array_equal(fence.margin_m(cloud) >= 0, fence.inside(cloud))
    assert np.all(LocalFence().margin_m(cloud) == np.inf)

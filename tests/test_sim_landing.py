"""sim.landing on its own (surface, RTL plan, touchdown, ground tracking), then LAND and RTL
of a Vehicle over a hand-made map, chunk by chunk with sim time passed in, no sockets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_sim_support import HOME, make_vehicle

from qpsfly.dynamics.params import QPSParams
from qpsfly.frames import LocalFrame
from qpsfly.planning.grid import SearchGrid
from qpsfly.protocol.enums import CopterMode as Mode
from qpsfly.protocol.enums import LandedState
from qpsfly.terrain import ElevationMap
from sim.landing import (
    RTL_MIN_CLIMB_M,
    GroundTracker,
    LandingSite,
    Touchdown,
    landed_state,
    landing_reference,
    landing_spot,
    rtl_plan,
)
from sim.offboard import GOTO_MASK, SetpointRequest
from sim.vehicle import Vehicle

PARAMS = QPSParams.compose()
H = LocalFrame(HOME).to_enu(HOME)
GROUND_M, ROOF_M = 750.0, 775.0


def _walled_map():
    """Ground at 750 m around home, a 2 m wide roof at x = 20..21 m up to 775 m."""
    nx, ny, i0, j0 = 70, 24, -12, -12
    heights = np.full((ny, nx), GROUND_M)
    heights[:, 20 - i0:22 - i0] = ROOF_M
    return ElevationMap.from_elevation(heights, i0 + round(H[0]), j0 + round(H[1]), 1.0, 1.0)


def _at_rest(p):
    ref = np.zeros((5, 3))
    ref[0] = p
    return ref


def test_home_altitude_without_a_map_at_home_and_off_the_map():
    plain = LandingSite(H, HOME.alt_m)
    assert plain.surface_m(H[0] + 30, H[1] - 7) == HOME.alt_m
    site = LandingSite(H, HOME.alt_m, 0.65, _walled_map())
    assert site.surface_m(H[0] + 1.0, H[1]) == HOME.alt_m  # within footprint + D of home
    assert site.surface_m(H[0] + 500, H[1]) == HOME.alt_m  # off the map


def test_the_surface_is_the_highest_return_under_the_footprint_below_the_vehicle():
    site = LandingSite(H, HOME.alt_m, 0.65, _walled_map())
    x_roof = round(H[0]) + 20.5
    assert site.surface_m(x_roof, H[1], below_z_m=780.0) == ROOF_M  # on the roof
    assert site.surface_m(x_roof, H[1], below_z_m=760.0) == GROUND_M  # a roof beside it
    assert site.surface_m(round(H[0]) + 35, H[1]) == GROUND_M  # the street, 3 m below home
    assert site.surface_m(round(H[0]) + 18.6, H[1], below_z_m=780.0) == ROOF_M  # footprint


def test_landing_reference_goes_straight_down_below_the_surface():
    ref = _at_rest(H + [3, 4, 10])
    traj = landing_reference(5.0, ref, 751.0, PARAMS)
    end = traj.evaluate(1e3)
    np.testing.assert_allclose(end[0], [H[0] + 3, H[1] + 4, 751.0 - 0.02], atol=1e-9)
    np.testing.assert_allclose(traj.evaluate(5.0)[0], ref[0], atol=1e-9)


def test_rtl_climbs_to_home_plus_5_m_or_over_the_terrain():
    low = rtl_plan(0.0, _at_rest(H + [10, 0, 1]), H, PARAMS, 2.0)
    assert low.cruise_z_m == pytest.approx(H[2] + RTL_MIN_CLIMB_M)
    assert not low.terrain_limited and not low.leaves_map
    np.testing.assert_allclose(low.trajectory.evaluate(1e3)[0], H - [0, 0, 0.02], atol=1e-9)
    high = rtl_plan(0.0, _at_rest(H + [10, 0, 12]), H, PARAMS, 2.0)
    assert high.cruise_z_m == pytest.approx(H[2] + 12)  # never descends to cruise
    grid = SearchGrid.from_map(_walled_map())
    over = rtl_plan(0.0, _at_rest([round(H[0]) + 40, H[1], 754.0]), H, PARAMS, 2.0, grid)
    assert over.terrain_limited and over.cruise_z_m > ROOF_M + 1.0
    # the reference crosses the wall above the cruise altitude's floor
    ts = np.linspace(0.0, 200.0, 4001)
    p = over.trajectory.sample(ts)[:, 0]
    on_wall = (p[:, 0] > round(H[0]) + 19.5) & (p[:, 0] < round(H[0]) + 21.5)
    assert on_wall.any() and p[on_wall, 2].min() >= over.cruise_z_m - 1e-6
    offmap = rtl_plan(0.0, _at_rest(H + [500, 0, 5]), H, PARAMS, 2.0, grid)
    assert offmap.leaves_map


def test_touchdown_needs_a_quarter_second_settled():
    td = Touchdown()
    assert not td.update(1.0, True, 0.0, True)  # no landing under way
    td.start()
    assert not td.update(1.0, True, 0.5, True)  # reference still moving
    assert not td.update(1.02, True, 0.0, True)
    assert not td.update(1.26, True, 0.0, True)
    assert td.update(1.27, True, 0.0, True) and not td.landing
    td.start()
    assert not td.update(2.0, True, 0.0, True)
    assert not td.update(2.1, True, 0.0, False)  # bounced: start over
    assert not td.update(2.2, True, 0.0, True)
    assert not td.update(2.44, True, 0.0, True)
    assert not td.update(2.45, False, 0.0, True)  # disarmed meanwhile
    assert td.landing


def test_ground_tracker_events_and_landed_state():
    g, td = GroundTracker(), Touchdown()
    assert landed_state(g, td, on_ground=True) == LandedState.ON_GROUND
    g.takeoff_target_z = 757.0
    assert g.update(753.05, 753.0, True, False, True) is None  # not 10 cm up yet
    assert g.update(753.2, 753.0, True, False, False) == "takeoff" and g.airborne
    assert landed_state(g, td, on_ground=False) == LandedState.TAKEOFF
    assert g.update(756.81, 753.0, True, False, False) is None
    assert g.takeoff_target_z is None  # within 0.2 m of the target
    assert landed_state(g, td, False) == LandedState.IN_AIR
    td.start()
    assert landed_state(g, td, False) == LandedState.LANDING
    assert g.update(753.0, 753.0, True, True, True) == "landed" and not g.airborne
    assert g.update(753.2, 753.0, False, False, False) is None  # disarmed: no takeoff


# -- through the Vehicle --------------------------------------------------------------------------

def _goto(v, enu, within_m=0.05, max_s=120.0):
    """A position-only setpoint (the vehicle's own timing); steps until it is there."""
    pos_ned = v.frame.enu_to_local_ned(np.asarray(enu, float))
    v.setpoint(SetpointRequest(0, GOTO_MASK, pos_ned, np.zeros(3), np.zeros(3)), v.t_s)
    t_end = v.t_s + max_s
    while np.linalg.norm(v.position_m - enu) > within_m:
        assert v.t_s < t_end, f"never reached {enu}"
        v.step(20, v.t_s)


def test_takeoff_then_land_on_the_roof_and_rtl_home():
    v = make_vehicle(terrain_map=_walled_map())
    assert v.set_mode(Mode.GUIDED).accepted and v.arm().accepted
    assert v.takeoff(4.0).accepted
    assert v.landed_state() == LandedState.ON_GROUND
    while v.position_m[2] < H[2] + 3.95:
        v.step(20, v.t_s)
        assert v.t_s < 30
    assert v.disarm().result != 0  # in the air: refused without the force
    roof = np.array([round(H[0]) + 20.5, H[1], 780.0])
    _goto(v, roof)
    assert v.set_mode(Mode.LAND).accepted
    assert v.landed_state() == LandedState.LANDING
    while v.armed:
        v.step(20, v.t_s)
        assert v.t_s < 200
    assert v.position_m[2] == pytest.approx(ROOF_M, abs=0.05)
    # off the roof, RTL over the street home: lands at the home altitude again
    assert v.set_mode(Mode.GUIDED).accepted and v.arm().accepted
    assert v.takeoff(3.0).accepted
    while v.position_m[2] < ROOF_M + 2.9:
        v.step(20, v.t_s)
    _, events = v.drain()
    assert v.set_mode(Mode.RTL).accepted
    while v.armed:
        v.step(20, v.t_s)
        assert v.t_s < 400
    assert np.linalg.norm(v.position_m - H) < 0.1
    _, more = v.drain()
    names = [e.name for e in events + more if e.name != "statustext"]
    assert names.count("takeoff") == 2 and names.count("landed") == 2  # both flights
    assert names[-1] == "disarmed"
    assert v.ground_alt_m == HOME.alt_m and math.isfinite(v.t_s)


# -- the ground under the vehicle, crashes ---------------------------------------------------

def test_the_ground_is_the_terrain_under_the_vehicle_and_a_pad_at_home():
    """Home is 3 m above the street: the start stands on a pad of the footprint (plus a
    cell), not on a plane at home altitude that would stretch over the whole map."""
    site = LandingSite(H, HOME.alt_m, 0.65, _walled_map())
    assert site.ground_m(H[0], H[1], HOME.alt_m) == HOME.alt_m  # on the pad
    assert site.on_pad(H[0] + 1.6, H[1]) and not site.on_pad(H[0] + 1.7, H[1])
    assert site.ground_m(H[0] + 1.7, H[1], HOME.alt_m) == GROUND_M  # off it: the street
    x_roof = round(H[0]) + 20.5
    assert site.ground_m(x_roof, H[1], ROOF_M + 4.0) == ROOF_M
    assert site.ground_m(x_roof, H[1], ROOF_M + 0.03) == ROOF_M  # touching the roof
    assert site.ground_m(x_roof, H[1], ROOF_M - 0.5) == GROUND_M  # inside: not pushed up
    plain = LandingSite(H, HOME.alt_m)
    assert plain.ground_m(H[0] + 30, H[1], 700.0) == HOME.alt_m  # no map: the plane


def test_the_vehicle_inside_the_dsm_is_a_collision_measured_exactly():
    site = LandingSite(H, HOME.alt_m, 0.65, _walled_map())
    x0 = round(H[0])  # cells are centred on whole metres; the roof's boxes span 19.5..21.5
    assert site.collision_depth_m(x0 + 20.5, H[1], 760.0) == pytest.approx(15.0)
    assert site.collision_depth_m(x0 + 20.5, H[1], 776.0) == 0.0  # above the roof
    # the footprint (radius 0.65) meets the roof's box from 0.64 m off, not from 0.66 m
    assert site.collision_depth_m(x0 + 19.5 - 0.64, H[1], 760.0) == pytest.approx(15.0)
    assert site.collision_depth_m(x0 + 19.5 - 0.66, H[1], 760.0) == 0.0
    assert site.collision_depth_m(H[0], H[1], 740.0) == 0.0  # the pad: the start is valid
    assert site.collision_depth_m(x0 + 500, H[1], 700.0) == 0.0  # off the map: unknown
    assert LandingSite(H, HOME.alt_m).collision_depth_m(H[0], H[1], 0.0) == 0.0


def test_a_landing_from_a_moving_reference_stops_then_descends_without_swinging_out():
    ref = _at_rest(H + [10, 0, 28])
    ref[1], ref[2] = [0.1, 0.0, 0.0], [-0.17, 0.0, 0.0]  # still closing on a goto
    traj = landing_reference(5.0, ref, GROUND_M, PARAMS)
    x, y = landing_spot(ref)
    samples = traj.sample(np.linspace(5.0, 200.0, 4000))
    np.testing.assert_allclose(samples[0, :4], ref[:4], atol=1e-9)
    assert np.abs(samples[:, 0, 0] - x).max() < 0.1  # one polynomial over 80 s: ~90 m out
    np.testing.assert_allclose(samples[-1, 0], [x, y, GROUND_M - 0.02], atol=1e-9)


def test_a_goto_from_a_settling_climb_stops_the_climb_instead_of_swinging_down():
    """A long transition from a moving reference: the motion stops in the brake's time on
    top of the sigma_3 leg (one degree-7 polynomial carries the residual acceleration of a
    settling climb metres down over a 44 s goto: into the wall the RTL test flies by)."""
    from sim.references import transition, transition_coeffs

    state = _at_rest(H + [0, 0, 30])
    state[1], state[2] = [0.0, 0.0, 0.02], [0.0, 0.0, -0.1]
    target = H + [40, 0, 30]
    traj = transition(10.0, state, target, 43.75)
    samples = traj.sample(np.linspace(10.0, 60.0, 5001))
    np.testing.assert_allclose(samples[0, :4], state[:4], atol=1e-12)
    assert np.abs(samples[:, 0, 2] - target[2]).max() < 0.01
    np.testing.assert_allclose(samples[-1, 0], target, atol=1e-9)
    breaks = traj.breaks_s
    for t in breaks[1:-1]:  # continuous to the jerk at the inner breaks
        np.testing.assert_allclose(traj.evaluate(t - 1e-9)[:4], traj.evaluate(t + 1e-9)[:4],
                                   atol=1e-6)
    single = transition_coeffs(state, target, 43.75)  # what it was: one polynomial
    z = np.polynomial.polynomial.polyval(np.linspace(0, 43.75, 2001), single[2])
    assert z.min() < target[2] - 4.0
    # from rest it is exactly the sigma_3 leg, one piece
    rest = transition(10.0, _at_rest(H), target, 20.0)
    assert rest.n_pieces == 2
    np.testing.assert_allclose(rest.coeffs[0], transition_coeffs(_at_rest(H), target, 20.0))


def test_a_takeoff_from_the_pad_climbs_above_the_pad_and_a_retry_keeps_climbing():
    v = Vehicle(PARAMS, LocalFrame(HOME), HOME, terrain_map=_walled_map())
    v.step(20, 0.0)
    assert v.set_mode(Mode.GUIDED).accepted and v.arm().accepted
    v.step(20, 0.0)
    assert v.ground_alt_m == pytest.approx(HOME.alt_m - 0.02)  # armed: free hover
    assert v.takeoff(4.0).accepted
    target = v.sim.reference.evaluate(1e3)[0]
    assert target[2] == pytest.approx(HOME.alt_m + 4.0, abs=1e-9)  # the pad, not its offset
    reference = v.sim.reference
    for _ in range(10):
        v.step(20, 0.0)
    assert v.takeoff(4.0).accepted and v.sim.reference is reference


def test_clear_above_looks_at_the_highest_return_around_the_footprint():
    site = LandingSite(H, HOME.alt_m, 0.65, _walled_map())
    x0 = round(H[0])
    pts = np.array([
        [x0 + 20.5, H[1], ROOF_M + 1.5],   # over the roof, 1.5 m up: clear by 1 m
        [x0 + 20.5, H[1], ROOF_M + 0.5],   # 0.5 m up: not
        [x0 + 17.0, H[1], GROUND_M + 3.0],  # beside the roof, within footprint + margin
        [x0 + 10.0, H[1], GROUND_M + 3.0],  # over the street, far from it
        [H[0], H[1], HOME.alt_m + 10.0],    # over the pad: never batched
        [x0 + 500.0, H[1], HOME.alt_m + 2.0],  # off the map: above home's altitude
        [x0 + 20.5, round(H[1]) + 12.5, ROOF_M - 1.0],  # just off the map, by the roof
    ])
    np.testing.assert_array_equal(site.clear_above(pts, 1.0),
                                  [True, False, False, True, False, True, False])


def _over_the_street():
    """Hovering 8 m over the street, 8 m east of home (off the pad; the roof 11 m on)."""
    from qpsfly.dynamics.trajectory import PiecewisePolynomial

    v = make_vehicle(terrain_map=_walled_map())
    assert v.set_mode(Mode.GUIDED).accepted and v.arm().accepted
    assert v.takeoff(8.0).accepted
    while v.t_s < 10.0:
        v.step(20, v.t_s)
    here = v.reference_state()[0]
    v.sim.set_reference(PiecewisePolynomial.from_waypoints(
        [here, here + [8.0, 0.0, 0.0]], [v.t_s, v.t_s + 6.0]))
    while v.t_s < 20.0:
        v.step(20, v.t_s)
    return v


def test_a_batch_over_terrain_is_verified_and_stepped_again_when_the_vehicle_strays():
    from sim.vehicle import BATCH_TRACKING_M

    v = _over_the_street()
    t = v.t_s
    # clear for the whole window
    assert v.clear_until_s(t + 0.5, 0.02) == pytest.approx(t + 0.5)
    block = v.step(25 * 20, t, record_stride=20)
    assert block.n_steps == 500 and block.max_tracking_error_m <= BATCH_TRACKING_M
    # a reference that jumps 3 m: the batch finds the vehicle too far from it, and what is
    # stepped instead is one chunk, the same chunk as stepping chunk by chunk gives
    twin = _over_the_street()
    twin.step(25 * 20, t, record_stride=20)
    for vehicle in (v, twin):
        ref = vehicle.reference_state()
        vehicle.sim.set_reference(vehicle.sim.reference.hold(ref[0] + [3.0, 0, 0],
                                                             vehicle.t_s))
    block = v.step(25 * 20, v.t_s, record_stride=20)
    single = twin.step(20, twin.t_s, record_stride=20)
    assert block.n_steps == 20
    np.testing.assert_array_equal(block.position_m, single.position_m)
    assert v.t_ns == twin.t_ns
    # the ground contact is set where a step starts: a window never reaches down to within
    # 1 m of it (a plane left over a roof the vehicle flies away from)
    here = v.reference_state()[0]
    v.sim.set_reference(v.sim.reference.hold(here, v.t_s))
    v._set_surface(here[2] - 0.8)
    assert v.clear_until_s(v.t_s + 0.5, 0.02) == -math.inf
    v._set_surface(here[2] - 1.2)
    assert v.clear_until_s(v.t_s + 0.5, 0.02) == pytest.approx(v.t_s + 0.5)
    # low over the roof the window closes at once
    low = np.array([round(H[0]) + 20.5, H[1], ROOF_M + 0.5])
    v.sim.set_reference(v.sim.reference.hold(low, v.t_s))
    assert v.clear_until_s(v.t_s + 0.5, 0.02) == -math.inf

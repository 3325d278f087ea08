"""Real limits on the planner side: quadratic drag in the plant, [limits] in the mission file,
test(T) enforcing the limits on the flown state, and certified non-stop min-snap plans
(real LAS scenes written by laspy, the exact DSM boxes as the clearance oracle)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_planning_cli import las_mission, run_cli
from test_planning_spatial import dsm_boxes

from qpsfly.dynamics import (
    ControlLaw,
    PiecewisePolynomial,
    PlantOptions,
    QPSParams,
    SafetyLimits,
    VehicleState,
    ViolationKind,
    simulate,
)
from qpsfly.dynamics import kernel as kn
from qpsfly.dynamics.limits import KinematicLimits
from qpsfly.dynamics.min_snap import min_snap_trajectory
from qpsfly.dynamics.plant import body_derivative, drag_force
from qpsfly.dynamics.simulate import _pack_params
from qpsfly.errors import MissionError
from qpsfly.formats.plan_json import read_plan, write_plan
from qpsfly.mission import load_mission
from qpsfly.plan import Plan, TrajectoryKind
from qpsfly.planning.nonstop import curve_clearance, subdivide
from qpsfly.planning.planner import plan_mission_detailed
from qpsfly.planning.temporal import TimingSettings, leg_test
from qpsfly.terrain import build_mission_map

ROOT = Path(__file__).resolve().parents[1]
PARAMS = QPSParams.compose()

LIMITS_TOML = """
[limits]
horizontal_speed_max = 15.0
climb_rate_max = 3.0
descent_rate_max = 1.5
tilt_max = 35.0
"""

# -- quadratic drag in the plant ---------------------------------------------------------------


def test_quadratic_drag_matches_the_force_law_by_finite_differences():
    """Coasting level at hover thrust in a wind, the body's acceleration from finite
    differences of the simulated plant is (thrust - weight + F) / m with
    F = -(c1 + c2 |v_a|) v_a, v_a = r' - w; the kernel equals the numpy reference."""
    c1, c2, wind = 0.08, 0.018, np.array([2.0, -1.0, 0.5])
    opts = PlantOptions(linear_drag_n_s_m=c1, quadratic_drag_n_s2_m2=c2, wind_m_s=tuple(wind))
    v0 = np.array([12.0, -4.0, 1.5])
    hover = math.sqrt(PARAMS.weight_n / (4 * PARAMS.thrust_coeff_n_s2))
    q = np.concatenate([[0, 0, 750.0], v0, np.zeros(6)])
    va = v0 - wind
    expected = -(c1 + c2 * np.linalg.norm(va)) * va / PARAMS.mass_kg
    np.testing.assert_allclose(drag_force(va, opts) / PARAMS.mass_kg, expected, rtol=1e-14)
    np.testing.assert_allclose(body_derivative(q, [hover] * 4, PARAMS, opts)[3:6], expected,
                               rtol=1e-12, atol=1e-12)
    prm = _pack_params(PARAMS, opts, SafetyLimits(400.0), ControlLaw.PAPER, False)
    dy = np.empty(16)
    kn.derivative(np.concatenate([q, [hover] * 4]), np.array([hover] * 4), prm, dy)
    np.testing.assert_allclose(dy[3:6], expected, rtol=1e-12, atol=1e-12)

    # the kernel's RK4 over real steps: central differences of the simulated velocity
    from qpsfly.dynamics import Simulator

    sim = Simulator(PARAMS, plant=opts, armed=False, rate_hz=10000.0,
                    initial_state=VehicleState(q[:3], v0, np.zeros(3), np.zeros(3),
                                               PARAMS.weight_n, 0.0))
    # disarmed without motor lag the rotors stop at once: the body falls level, in the drag
    res = sim.advance(3, record_stride=1)
    t, v = res.t_s, res.velocity_m_s
    accel = (v[2] - v[0]) / (t[2] - t[0])
    va1 = v[1] - wind
    np.testing.assert_allclose(
        accel, -(c1 + c2 * np.linalg.norm(va1)) * va1 / PARAMS.mass_kg - [0, 0, 9.81],
        rtol=1e-6)
    # the quadratic term is really there: linear drag alone differs
    lin = PlantOptions(linear_drag_n_s_m=c1, wind_m_s=tuple(wind))
    assert not np.allclose(body_derivative(q, [hover] * 4, PARAMS, lin)[3:6], expected)


# -- [limits] and [environment] in the mission file ----------------------------------------------

GOOD = """
[mission]
name = "t"
origin = [32.2333, -110.9504, 0]
start = [32.2318344, -110.9543101, 753]
goal = [32.2380538, -110.9486297, 758]
[terrain]
synthetic = "ua_campus"
"""


def test_limits_and_drag_parse_and_unconfigured_limits_are_none(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text(GOOD + LIMITS_TOML + "\n[environment]\ndrag_n_s_m = 0.08\n"
                 "drag_quadratic_n_s2_m2 = 0.018\n[planner]\ntrajectory = \"non_stop\"\n")
    m = load_mission(f)
    assert m.limits.kinematic() == KinematicLimits.defaults()
    assert m.planner.trajectory is TrajectoryKind.NON_STOP
    assert m.environment.drag_quadratic_n_s2_m2 == 0.018
    settings = TimingSettings.from_mission(m)
    assert settings.kinematic == KinematicLimits.defaults()
    assert settings.plant.quadratic_drag_n_s2_m2 == 0.018
    f.write_text(GOOD + "\n[limits]\nclimb_rate_max = 2.0\n")
    m = load_mission(f)
    assert m.limits.kinematic() == KinematicLimits(climb_rate_max_m_s=2.0)
    assert m.planner.trajectory is TrajectoryKind.FULL_STOP  # the default
    f.write_text(GOOD)
    assert TimingSettings.from_mission(load_mission(f)).kinematic is None


@pytest.mark.parametrize("extra, fragment", [
    ("[limits]\nhorizontal_speed_max = 0\n", "[limits] horizontal_speed_max: must be > 0"),
    ("[limits]\nclimb_rate_max = -3\n", "[limits] climb_rate_max: must be > 0"),
    ("[limits]\ndescent_rate_max = 0.0\n", "[limits] descent_rate_max: must be > 0"),
    ("[limits]\ntilt_max = 90\n", "[limits] tilt_max: must be < 90"),
    ("[limits]\ntilt_max = 120\n", "[limits] tilt_max: must be < 90"),
    ("[limits]\ntilt_max = 0\n", "[limits] tilt_max: must be > 0"),
    (("[limits]\ntilt_max = 5\n[environment]\nwind_m_s = [8, 0, 0]\ndrag_n_s_m = 0.08\n"
      "drag_quadratic_n_s2_m2 = 0.018\n"), "cannot hold position in the steady wind"),
    ("[limits]\nspeed = 3\n", "[limits] speed: unknown key"),
    ("[planner]\ntrajectory = \"fast\"\n", "[planner] trajectory: must be one of"),
    ("[environment]\ndrag_quadratic_n_s2_m2 = -1\n",
     "[environment] drag_quadratic_n_s2_m2: must be >= 0"),
])
def test_bad_limits_are_one_line_errors(tmp_path, extra, fragment):
    f = tmp_path / "bad.toml"
    f.write_text(GOOD + extra)
    with pytest.raises(MissionError) as info:
        load_mission(f)
    assert "\n" not in str(info.value) and fragment in str(info.value), str(info.value)


def test_a_tilt_that_holds_the_wind_is_accepted(tmp_path):
    f = tmp_path / "ok.toml"
    # 8 m/s: (0.08 + 0.018 * 8) * 8 = 1.79 N against 7.85 N of weight needs 12.9 deg
    f.write_text(GOOD + "[limits]\ntilt_max = 13.5\n[environment]\nwind_m_s = [8, 0, 0]\n"
                 "drag_n_s_m = 0.08\ndrag_quadratic_n_s2_m2 = 0.018\n")
    assert load_mission(f).limits.tilt_max_deg == 13.5
    f.write_text(f.read_text().replace("13.5", "12.5"))
    with pytest.raises(MissionError, match="needs 12.9 deg"):
        load_mission(f)


def test_plan_cli_refuses_bad_limits_exit_2_without_output(tmp_path, capsys):
    mission = las_mission(tmp_path, extra="[limits]\ntilt_max = 95.0\n")
    out = tmp_path / "plan.json"
    code, _, err = run_cli(["plan", mission, "-o", out], capsys)
    assert code == 2 and not out.exists()
    lines = [line for line in err.splitlines() if line.startswith("qpsfly: error:")]
    assert len(lines) == 1 and "[limits] tilt_max: must be < 90" in lines[0], err


# -- test(T) enforces the limits on the flown state ----------------------------------------------


def _settings(**kin) -> TimingSettings:
    return TimingSettings(PARAMS, 400.0, 0.35,
                          kinematic=KinematicLimits(**kin) if kin else None)


@pytest.mark.parametrize("kin, kind, a, b, T", [
    # 60 m level in 8 s: sigma_3 peaks at 2.1875 * 7.5 = 16.4 m/s
    ({"horizontal_speed_max_m_s": 15.0}, ViolationKind.HORIZONTAL_SPEED,
     [0, 0, 10], [60, 0, 10], 8.0),
    # 10 m up in 6 s: peaks at 3.65 m/s
    ({"climb_rate_max_m_s": 3.0}, ViolationKind.CLIMB_RATE, [0, 0, 10], [0, 0, 20], 6.0),
    ({"descent_rate_max_m_s": 1.5}, ViolationKind.DESCENT_RATE, [0, 0, 20], [0, 0, 10], 10.0),
    # 20 m in 3 s: 7.5132 * 20 / 9 = 16.7 m/s^2 of reference acceleration, ~60 deg
    ({"tilt_max_deg": 35.0}, ViolationKind.TILT, [0, 0, 10], [20, 0, 10], 3.0),
])
def test_leg_test_fails_a_leg_that_breaks_a_limit_and_passes_a_slower_one(kin, kind, a, b, T):
    free = leg_test(_settings(), a, b, T)
    assert free.valid, free  # rotor and tracking bounds alone accept it
    limited = leg_test(_settings(**kin), a, b, T)
    assert not limited.valid and limited.violation.startswith(kind.value), limited
    # the same leg, slow enough for the limit, passes, and what it flew is within it
    slow = leg_test(_settings(**kin), a, b, 2.5 * T)
    assert slow.valid, slow
    flown = {ViolationKind.HORIZONTAL_SPEED: slow.max_horizontal_speed_m_s,
             ViolationKind.CLIMB_RATE: slow.max_climb_rate_m_s,
             ViolationKind.DESCENT_RATE: slow.max_descent_rate_m_s,
             ViolationKind.TILT: slow.max_tilt_deg}[kind]
    assert 0.0 < flown <= next(iter(kin.values()))


def test_the_monitor_checks_the_flown_state_not_only_the_reference():
    """In a strong quadratic drag the reference's own tilt is small but the flown tilt is
    not: the monitor sees the vehicle's attitude."""
    traj = PiecewisePolynomial.from_waypoints(np.array([[0, 0, 10.0], [80, 0, 10.0]]),
                                              np.array([0.0, 16.0]))
    ref_tilt = max(math.degrees(math.atan2(abs(traj.evaluate(t)[2, 0]), 9.81))
                   for t in np.linspace(0, 16, 801))
    assert ref_tilt < 15.0
    kin = KinematicLimits(tilt_max_deg=25.0)
    drag = PlantOptions(linear_drag_n_s_m=0.08, quadratic_drag_n_s2_m2=0.05)
    res = simulate(PARAMS, traj, limits=SafetyLimits(400.0, kinematic=kin), plant=drag,
                   disturbance_observer_rad_s=8.0)
    assert res.violation(ViolationKind.TILT) is not None and res.max_tilt_deg > 25.0
    calm = simulate(PARAMS, traj, limits=SafetyLimits(400.0, kinematic=kin))
    assert calm.ok and calm.max_tilt_deg < 25.0


# -- non-stop plans ------------------------------------------------------------------------------


def _dense_curve_distance(traj, lo, hi, dt_s=0.005) -> float:
    """Least distance from the curve, sampled every dt_s, to the DSM cell boxes."""
    t = np.arange(traj.t_start_s, traj.t_end_s + dt_s, dt_s)
    pts = np.array([traj.evaluate(min(x, traj.t_end_s))[0] for x in t])
    best = np.inf
    for chunk in np.array_split(pts, max(1, len(pts) // 100)):
        near = ((hi[:, 0] >= chunk[:, 0].min() - 5) & (lo[:, 0] <= chunk[:, 0].max() + 5)
                & (hi[:, 1] >= chunk[:, 1].min() - 5) & (lo[:, 1] <= chunk[:, 1].max() + 5))
        e = np.maximum(np.maximum(lo[near][None] - chunk[:, None], 0.0),
                       chunk[:, None] - hi[near][None])
        best = min(best, float(np.sqrt((e * e).sum(-1)).min()))
    return best


@pytest.fixture(scope="module")
def non_stop_las(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nonstop")
    path = las_mission(tmp, name="ns", extra="[planner]\ntrajectory = \"non_stop\"\n"
                       "[timing]\ndisturbance_observer_rad_s = 8.0\n[environment]\n"
                       "drag_n_s_m = 0.08\ndrag_quadratic_n_s2_m2 = 0.018\n" + LIMITS_TOML)
    mission = load_mission(path)
    emap = build_mission_map(mission)
    result = plan_mission_detailed(mission, emap, workers=1)
    return mission, emap, result, tmp


def test_non_stop_plan_of_a_las_scene_certifies_clears_and_stays_within_limits(non_stop_las):
    mission, emap, result, _ = non_stop_las
    plan = result.plan
    assert plan.trajectory is TrajectoryKind.NON_STOP and result.non_stop is not None
    ms = plan.durations_ms()
    assert np.all(ms >= 1) and np.array_equal(np.round(plan.durations_s * 1000), ms)
    settings = TimingSettings.from_mission(mission)

    # flown again from its plan: the whole curve passes the same test, within every limit
    traj = plan.reference()
    res = simulate(mission.qps, traj, t_end_s=traj.t_end_s + settings.settle_s,
                   law=settings.control_law, limits=SafetyLimits(400.0, 0.35),
                   plant=settings.plant,
                   disturbance_observer_rad_s=settings.disturbance_observer_rad_s)
    assert res.ok, res.violations
    kin = mission.limits.kinematic()
    assert res.max_horizontal_speed_m_s <= kin.horizontal_speed_max_m_s
    assert res.max_climb_rate_m_s <= kin.climb_rate_max_m_s
    assert res.max_descent_rate_m_s <= kin.descent_rate_max_m_s
    assert res.max_tilt_deg <= kin.tilt_max_deg
    assert res.max_rotor_speed_rad_s <= mission.safety.rotor_speed_max_rad_s
    assert res.max_tracking_error_m <= mission.safety.delta_m
    flown = plan.parameters["temporal"]["flown"]
    assert flown["max_tilt_deg"] == pytest.approx(res.max_tilt_deg, rel=1e-9)

    # the curve (not only its waypoints) keeps epsilon + delta from the exact DSM boxes
    lo, hi = dsm_boxes(emap)
    assert _dense_curve_distance(traj, lo, hi) >= mission.safety.clearance_m - 1e-6
    assert curve_clearance(result.grid, traj).ok


def test_non_stop_plan_json_rebuilds_the_identical_polynomial(non_stop_las, tmp_path):
    mission, _, result, _ = non_stop_las
    plan = result.plan
    path = tmp_path / "plan.json"
    write_plan(plan, path)
    data = json.loads(path.read_text())
    assert data["trajectory"] == "non_stop"
    assert all(isinstance(leg["duration_ms"], int) for leg in data["legs"])
    back = read_plan(path)
    assert back.trajectory is TrajectoryKind.NON_STOP
    wp = np.array([[w["x"], w["y"], w["z"]] for w in data["waypoints"]])
    rebuilt = min_snap_trajectory(wp, np.array([leg["duration_ms"] for leg in data["legs"]])
                                  / 1000.0)
    planned = result.non_stop.trajectory
    np.testing.assert_array_equal(back.positions_enu, result.non_stop.waypoints_m)
    np.testing.assert_allclose(rebuilt.breaks_s, planned.breaks_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rebuilt.coeffs, planned.coeffs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.reference().coeffs, planned.coeffs, rtol=0, atol=1e-9)
    # the waypoints are already wire-quantised: quantising again moves nothing
    from qpsfly.frames import quantise_enu_for_wire

    np.testing.assert_allclose(quantise_enu_for_wire(mission.frame, wp), wp, atol=1e-9)


def test_full_stop_plan_json_without_trajectory_reads_as_before(tmp_path):
    plan = Plan(load_mission(ROOT / "missions" / "ua_campus_nolimits.toml").origin,
                np.array([[0, 0, 750.0], [10, 0, 752.0]]), np.array([0.0, 4.25]))
    data = plan.to_dict()
    assert data["trajectory"] == "full_stop" and "duration_ms" not in data["legs"][0]
    del data["trajectory"]
    path = tmp_path / "old.json"
    path.write_text(json.dumps(data))
    old = read_plan(path)
    assert old.trajectory is TrajectoryKind.FULL_STOP
    np.testing.assert_array_equal(old.arrival_times_s, [0.0, 4.25])


def test_curve_clearance_finds_a_curve_that_cuts_a_corner(non_stop_las):
    """A corner waypoint flown too fast: the curve leaves the band near the corner,
    although every straight segment is connectable."""
    _, _, result, _ = non_stop_las
    grid = result.grid
    wp = result.spatial.waypoints_m
    # squeeze the durations: the curve overshoots far from the polyline
    traj = min_snap_trajectory(wp, np.full(len(wp) - 1, 0.05))
    assert not curve_clearance(grid, traj).ok
    assert len(subdivide(wp, 1.0)) > len(wp)
    np.testing.assert_allclose(subdivide(wp, 1.0)[[0, -1]], wp[[0, -1]])


# -- the campus missions ---------------------------------------------------------------------

#: missions/ua_campus.toml's plan on main before it flew under limits (drag-free, no
#: limits, sigma_3 full stops): waypoints (ENU m) and leg durations (s).
OLD_CAMPUS_WAYPOINTS = np.array([
    [-368.3225590871298, -162.62009054236114, 753.0],
    [-197.99681157886516, 7.0046973787248135, 776.0],
    [-70.99572875496233, 134.00317099690437, 783.0],
    [136.0004427426029, 455.0004238355905, 782.0],
    [166.53753000678262, 527.0209769229405, 758.0],
])
OLD_CAMPUS_DURATIONS_S = [9.763, 8.317, 12.026, 5.94]


@pytest.fixture(scope="module")
def campus_map():
    return build_mission_map(load_mission(ROOT / "missions" / "ua_campus_nolimits.toml"))


@pytest.mark.slow
def test_ua_campus_nolimits_reproduces_the_old_campus_plan(campus_map):
    mission = load_mission(ROOT / "missions" / "ua_campus_nolimits.toml")
    assert not mission.limits.configured and not mission.environment.has_drag
    assert mission.planner.trajectory is TrajectoryKind.FULL_STOP
    plan = plan_mission_detailed(mission, campus_map).plan
    assert plan.trajectory is TrajectoryKind.FULL_STOP
    np.testing.assert_allclose(plan.positions_enu, OLD_CAMPUS_WAYPOINTS, rtol=0, atol=1e-9)
    assert [leg.duration_s for leg in plan.legs] == pytest.approx(OLD_CAMPUS_DURATIONS_S,
                                                                  abs=1e-12)
    assert plan.total_time_s == pytest.approx(36.046, abs=1e-9)


@pytest.mark.slow
def test_shipped_campus_mission_certifies_non_stop_under_real_limits(campus_map):
    mission = load_mission(ROOT / "missions" / "ua_campus.toml")
    # the shipped file flies non-stop: it must certify one curve under real limits
    assert mission.planner.trajectory is TrajectoryKind.NON_STOP
    assert mission.environment.has_drag
    assert mission.limits.kinematic() == KinematicLimits.defaults()
    result = plan_mission_detailed(mission, campus_map)
    plan = result.plan
    assert plan.trajectory is TrajectoryKind.NON_STOP
    traj = plan.reference()
    settings = TimingSettings.from_mission(mission)
    res = simulate(mission.qps, traj, t_end_s=traj.t_end_s + settings.settle_s,
                   law=settings.control_law, plant=settings.plant,
                   limits=SafetyLimits(400.0, 0.35, kinematic=settings.kinematic),
                   disturbance_observer_rad_s=settings.disturbance_observer_rad_s)
    assert res.ok, res.violations
    lo, hi = dsm_boxes(campus_map)
    assert _dense_curve_distance(traj, lo, hi, dt_s=0.02) >= mission.safety.clearance_m - 1e-6
    # the same route and end points as the baseline, the polyline only cut into pieces
    np.testing.assert_allclose(plan.positions_enu[[0, -1]], OLD_CAMPUS_WAYPOINTS[[0, -1]],
                               atol=1e-9)
    lb = result.non_stop.lower_bound
    assert plan.total_time_s >= lb.T_lb


def test_a_non_stop_plan_file_without_integer_milliseconds_is_refused(non_stop_las, tmp_path):
    from qpsfly.plan import PlanError

    data = non_stop_las[2].plan.to_dict()
    path = tmp_path / "bad.json"
    for bad in (1.5, "12", None):
        broken = json.loads(json.dumps(data))
        broken["legs"][0]["duration_ms"] = bad
        path.write_text(json.dumps(broken))
        with pytest.raises(PlanError, match="integer duration_ms") as info:
            read_plan(path)
        assert "\n" not in str(info.value) and str(path) in str(info.value)
    broken = json.loads(json.dumps(data))
    broken["trajectory"] = "zigzag"
    path.write_text(json.dumps(broken))
    with pytest.raises(PlanError, match="unknown trajectory kind"):
        read_plan(path)


@pytest.mark.slow
def test_ridge_mission_repairs_a_curve_that_cuts_into_m_e(monkeypatch):
    """Over the ridge of missions/bench_scene.laz, drag-free, the first curve cuts into M_E
    where the descent starts: midpoints go in until the curve clears, and it still
    certifies. (In the mission's drag the curve is timed for it and clears at once.)"""
    import dataclasses

    mission = load_mission(ROOT / "missions" / "ridge.toml")
    mission = dataclasses.replace(mission, environment=dataclasses.replace(
        mission.environment, drag_n_s_m=0.0, drag_quadratic_n_s2_m2=0.0))
    emap = build_mission_map(mission)
    result = plan_mission_detailed(mission, emap, workers=1)
    ns = result.non_stop
    assert ns.inserted >= 1
    traj = result.plan.reference()
    assert curve_clearance(result.grid, traj).ok
    lo, hi = dsm_boxes(emap)
    assert _dense_curve_distance(traj, lo, hi) >= mission.safety.clearance_m - 1e-6
    assert ns.lower_bound.climb_m >= 40.0 and ns.lower_bound.descent_m >= 40.0
    flown = result.plan.parameters["temporal"]["flown"]
    assert flown["max_climb_rate_m_s"] <= 3.0 and flown["max_descent_rate_m_s"] <= 1.5
    # with no repair allowed the planner refuses the first curve instead of accepting it
    from qpsfly.errors import PlanningError
    from qpsfly.planning import nonstop

    monkeypatch.setattr(nonstop, "MAX_INSERTIONS", 0)
    with pytest.raises(PlanningError, match="still leaves the free space"):
        nonstop.time_non_stop(result.settings, result.grid, result.spatial.waypoints_m,
                              mission.frame)


def test_the_allocation_flies_in_the_mission_drag_and_wind_per_unit_mass():
    import dataclasses

    from qpsfly.planning.nonstop import allocation_drag
    from qpsfly.planning.temporal import TimingSettings

    campus = load_mission(Path(__file__).resolve().parents[1] / "missions" / "ua_campus.toml")
    settings = TimingSettings.from_mission(campus)
    drag = allocation_drag(settings)
    mass = settings.params.mass_kg
    env = campus.environment
    assert drag.linear_per_s == pytest.approx(env.drag_n_s_m / mass)
    assert drag.quadratic_per_m == pytest.approx(env.drag_quadratic_n_s2_m2 / mass)
    assert drag.wind_m_s == tuple(float(w) for w in env.wind_m_s)
    still = dataclasses.replace(campus, environment=dataclasses.replace(
        env, drag_n_s_m=0.0, drag_quadratic_n_s2_m2=0.0))
    assert allocation_drag(TimingSettings.from_mission(still)) is None

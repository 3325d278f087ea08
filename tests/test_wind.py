"""Wind (beyond the paper): the gust process, the plant's drag on the air-relative velocity,
the steady-state offset the feedback-linearising controller leaves, the disturbance
observer that removes it, the mission section and the SITL flags, and SITL flights in a
wind the paper's controller cannot hold within delta but the observer can."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sitl import SQUARE, Rig

from qpsfly.app.cli import main as qpsfly_main
from qpsfly.dynamics import PlantOptions, QPSParams, SafetyLimits, Simulator, VehicleState
from qpsfly.dynamics import kernel as kn
from qpsfly.dynamics.controller import ControlLaw
from qpsfly.dynamics.plant import body_derivative
from qpsfly.dynamics.simulate import _pack_params
from qpsfly.dynamics.wind import Gusts, WindModel
from qpsfly.errors import DynamicsError, MissionError
from qpsfly.mission import parse_mission
from qpsfly.protocol.mission_items import plan_to_items
from qpsfly.telemetry import open_log
from qpsfly.telemetry.check import SafetyCondition, check_log

PARAMS = QPSParams.compose()


# -- the gust process -------------------------------------------------------------------------

def test_gusts_are_a_seeded_stationary_gauss_markov_process():
    model = WindModel((2.0, -1.0, 0.0), gust_std_m_s=1.5, gust_time_constant_s=1.0)
    period = model.update_period_ns
    fine = Gusts(model, np.random.default_rng(7))
    coarse = Gusts(model, np.random.default_rng(7))
    samples = np.array([fine.at(k * period) for k in range(60_000)])
    # same seed, asked five times less often: the same values at the common times
    for k in range(0, 1000, 5):
        np.testing.assert_array_equal(coarse.at(k * period + period // 2), samples[k])
    assert not np.array_equal(Gusts(model, np.random.default_rng(8)).at(0), samples[0])
    # mean, standard deviation and one-update correlation exp(-T / tau)
    g = samples - model.mean_m_s
    np.testing.assert_allclose(samples.mean(axis=0), model.mean_m_s, atol=0.15)
    np.testing.assert_allclose(g.std(axis=0), 1.5, rtol=0.06)
    rho = np.mean(g[1:] * g[:-1], axis=0) / g.var(axis=0)
    np.testing.assert_allclose(rho, math.exp(-0.02 / 1.0), atol=0.005)
    # held between updates; time does not run backwards
    assert np.array_equal(fine.at(60_000 * period - 1), fine.at(0))


def test_wind_model_rejects_bad_values():
    for bad in ({"mean_m_s": (1.0, 2.0)}, {"mean_m_s": (np.nan, 0, 0)},
                {"gust_std_m_s": -1.0}, {"gust_time_constant_s": 0.0},
                {"update_period_ns": 0}):
        with pytest.raises(DynamicsError):
            WindModel(**bad)
    assert WindModel().is_calm and not WindModel(gust_std_m_s=0.1).is_calm


# -- the plant --------------------------------------------------------------------------------

def test_kernel_drag_acts_on_the_air_relative_velocity():
    rng = np.random.default_rng(3)
    opts = PlantOptions(linear_drag_n_s_m=0.4, wind_m_s=(3.0, -2.0, 0.5))
    prm = _pack_params(PARAMS, opts, SafetyLimits(400.0), ControlLaw.PAPER, False)
    for _ in range(20):
        q = np.concatenate([rng.normal(0, 5, 6), rng.uniform(-0.4, 0.4, 3),
                            rng.normal(0, 1, 3)])
        speeds = rng.uniform(100, 400, 4)
        dy = np.empty(16)
        kn.derivative(np.concatenate([q, speeds]), speeds, prm, dy)
        np.testing.assert_allclose(dy[:12], body_derivative(q, speeds, PARAMS, opts),
                                   rtol=1e-10, atol=1e-10)
    # moving with the air: no drag at all
    calm = body_derivative(np.r_[0, 0, 0, 3.0, -2.0, 0.5, np.zeros(6)], [255.0] * 4, PARAMS)
    windy = body_derivative(np.r_[0, 0, 0, 3.0, -2.0, 0.5, np.zeros(6)], [255.0] * 4, PARAMS,
                            opts)
    drag_only = body_derivative(np.r_[0, 0, 0, 3.0, -2.0, 0.5, np.zeros(6)], [255.0] * 4,
                                PARAMS, PlantOptions(linear_drag_n_s_m=0.4))
    np.testing.assert_allclose(windy, calm, atol=1e-12)
    assert not np.allclose(drag_only, calm)


def test_steady_wind_offsets_a_hover_by_k2_c_w_over_k0_m():
    """The controller models no drag: at rest in a steady wind w its r'' estimate is off by
    a = c w / m, and v = K (z_d - z) = 0 leaves the position error e = (K_r'' / K_r) a."""
    c, w = 0.3, np.array([4.0, -2.5, 0.0])
    hold = np.array([0.0, 0.0, 30.0])
    sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(hold, PARAMS, hovering=True),
                    armed=True, plant=PlantOptions(linear_drag_n_s_m=c))
    sim.set_wind(w)
    np.testing.assert_array_equal(sim.wind_m_s, w)
    sim.advance(40_000)  # 40 s: the slowest pole (-3 rad/s) has long settled
    k = sim.gains.K
    for axis in (0, 1):
        predicted = k[axis, 6 + axis] / k[axis, axis] * c * w[axis] / PARAMS.mass_kg
        offset = sim.state.position_m[axis] - hold[axis]
        assert offset == pytest.approx(predicted, rel=1e-3), axis
    assert np.linalg.norm(sim.state.velocity_m_s) < 1e-6
    with pytest.raises(DynamicsError):
        sim.set_wind([1.0, np.inf, 0.0])


def test_disturbance_observer_removes_the_steady_offset_and_estimates_the_drag():
    c, w = 0.3, np.array([6.0, 0.0, 0.0])
    hold = np.array([0.0, 0.0, 30.0])
    errors = {}
    for omega in (0.0, 2.0, 8.0):
        sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(hold, PARAMS, hovering=True),
                        armed=True, plant=PlantOptions(linear_drag_n_s_m=c),
                        disturbance_observer_rad_s=omega)
        sim.set_wind(w)  # a step of wind at t = 0
        res = sim.advance(20_000, record_stride=1000)
        errors[omega] = res.max_tracking_error_m
        if omega == 0.0:
            np.testing.assert_array_equal(sim.disturbance_estimate_m_s2, 0.0)
            assert sim.state.position_m[0] - hold[0] > 0.7  # k2/k0 c w / m = 0.74 m
        else:
            assert np.linalg.norm(sim.state.position_m - hold) < 1e-6
            np.testing.assert_allclose(sim.disturbance_estimate_m_s2, c * w / PARAMS.mass_kg,
                                       atol=1e-6)
    # a faster observer also shrinks the transient of the wind's onset
    assert errors[8.0] < errors[2.0] < errors[0.0]
    assert errors[8.0] < 0.35


def test_disturbance_observer_leaves_calm_flight_alone():
    """Calm air, no drag: the observer's estimate stays ~0 (the trapezoid rule integrates
    the model as accurately as RK4 integrates the plant), so test(T) hardly changes."""
    from qpsfly.dynamics import PiecewisePolynomial, simulate

    traj = PiecewisePolynomial.from_waypoints(np.array([[0, 0, 0], [10.0, 4.0, 2.0]]),
                                              [0.0, 5.0])
    plain = simulate(PARAMS, traj, t_end_s=8.0)
    observed = simulate(PARAMS, traj, t_end_s=8.0, disturbance_observer_rad_s=8.0)
    assert abs(observed.max_tracking_error_m - plain.max_tracking_error_m) < 5e-5
    assert observed.max_tracking_error_m < 2e-4
    with pytest.raises(DynamicsError):
        simulate(PARAMS, traj, disturbance_observer_rad_s=-1.0)


def test_a_landed_vehicle_does_not_slide_in_the_wind():
    ground = 700.0
    start = np.array([1.0, 2.0, ground])
    sim = Simulator(PARAMS, initial_state=VehicleState.at_rest(start, PARAMS, hovering=False),
                    plant=PlantOptions(linear_drag_n_s_m=0.5, ground_altitude_m=ground,
                                       wind_m_s=(15.0, 0.0, 0.0)))
    sim.advance(5000)
    np.testing.assert_array_equal(sim.state.position_m, start)


# -- mission and SITL configuration ---------------------------------------------------------

BASE = {"mission": {"name": "w", "origin": [32.0, -110.0, 0.0], "start": [32.0, -110.0, 700],
                    "goal": [32.001, -110.0, 700]},
        "terrain": {"synthetic": "ua_campus"}}


def test_environment_section_parses_and_rejects_wind_without_drag():
    env = parse_mission({**BASE, "environment": {"wind_m_s": [3, 0, 0], "gust_std_m_s": 0.5,
                                                 "drag_n_s_m": 0.2}}).environment
    assert env.wind_m_s == (3.0, 0.0, 0.0) and env.drag_n_s_m == 0.2
    assert env.wind_model().gust_std_m_s == 0.5
    assert parse_mission(BASE).environment.wind_model().is_calm
    for table, words in (({"wind_m_s": [3, 0, 0]}, "drag_n_s_m"),
                         ({"wind_m_s": [3, 0]}, "wind_m_s"),
                         ({"gust_std_m_s": -1, "drag_n_s_m": 1}, "gust_std_m_s"),
                         ({"wind_m_s": [300, 0, 0], "drag_n_s_m": 1}, "wind_m_s"),
                         ({"breeze": 1}, "breeze")):
        with pytest.raises(MissionError, match=words) as info:
            parse_mission({**BASE, "environment": table}, where="w.toml")
        assert str(info.value).startswith("w.toml: [environment]")


def test_timing_section_carries_the_observer_to_test_T():
    from qpsfly.planning.temporal import TimingSettings, leg_test

    m = parse_mission({**BASE, "timing": {"disturbance_observer_rad_s": 8.0}})
    settings = TimingSettings.from_mission(m)
    assert settings.disturbance_observer_rad_s == 8.0
    assert m.to_dict()["timing"]["disturbance_observer_rad_s"] == 8.0
    assert leg_test(settings, [0, 0, 0], [5.0, 0, 0], 4.0).valid
    with pytest.raises(MissionError, match="disturbance_observer_rad_s"):
        parse_mission({**BASE, "timing": {"disturbance_observer_rad_s": -1}})


@pytest.mark.parametrize("argv, words", [
    (["--wind", "1,2"], "--wind '1,2': expected E,N,U"),
    (["--wind", "a,b,c"], "must be numbers"),
    (["--wind", "1,0,0", "--drag", "0"], "--drag 0"),
    (["--gust", "-2"], "--gust -2"),
    (["--disturbance-observer", "-1"], "--disturbance-observer -1"),
])
def test_sitl_wind_flags_give_one_line_errors(argv, words, capsys):
    code = qpsfly_main(["sitl", "--out", "udp:127.0.0.1:9", "--duration", "1", *argv])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and words in lines[0], err


# -- the SITL ---------------------------------------------------------------------------------

def _vehicle_states(seed, gust=1.0):
    from qpsfly.frames import GeoPoint, LocalFrame
    from qpsfly.mission import EnvironmentSpec
    from sim.vehicle import Vehicle

    home = GeoPoint(32.0, -110.0, 700.0)
    env = EnvironmentSpec(wind_m_s=(2.0, 1.0, 0.0), gust_std_m_s=gust, drag_n_s_m=0.3)
    v = Vehicle(PARAMS, LocalFrame(home), home, environment=env,
                rng=np.random.default_rng(seed))
    assert v.set_mode(mavlink.COPTER_MODE_GUIDED)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert v._arm()[0] == mavlink.MAV_RESULT_ACCEPTED
    v._cmd_takeoff([0.0] * 6 + [5.0], mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT)
    out = []
    for k in range(200):
        v.step(20, wall_s=k * 0.02)
        out.append(v.position_m.copy())
    return np.array(out)


def test_sitl_wind_is_deterministic_per_seed():
    a, b, c = _vehicle_states(5), _vehicle_states(5), _vehicle_states(6)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def _fly_square(r):
    r.gcs.start_heartbeats()
    assert r.gcs.upload(plan_to_items(r.plan(*SQUARE))) == 0
    assert r.gcs.arm().result == 0
    assert r.gcs.set_mode(mavlink.COPTER_MODE_AUTO).result == 0
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if any(m.get_type() == "MISSION_CURRENT" and m.mission_state == 5
               for m in r.gcs.poll_one_batch()):
            break
    else:
        pytest.fail("mission never completed")
    r.gcs.collect(0.2)
    r.close()
    return check_log(open_log(r.log_path))


# A steady crosswind, so that both flights are deterministic: the paper's controller is
# left (K_r''/K_r) C w / m = 0.62 m off track by 5 m/s at C = 0.3, beyond delta = 0.35 m.
CROSSWIND = (0.0, 5.0, 0.0)


def test_a_wind_beyond_the_tracking_bound_fails_the_log_check(tmp_path):
    """The same plan flown calm passes; in the crosswind the log shows the violation."""
    calm = _fly_square(Rig(tmp_path, log=True))
    # no terrain (--home only): everything but the clearance measured, nothing failing
    assert not calm.failed and calm.unmeasured == [SafetyCondition.CLEARANCE], calm
    windy_rig = Rig(tmp_path, log=True, wind_m_s=CROSSWIND, seed=4)
    windy = _fly_square(windy_rig)
    assert windy.failed
    log = open_log(windy_rig.log_path)
    assert any(v["kind"] == "tracking_error" for v in log.topic("/safety/violations").messages)
    assert log.metadata["run"]["seed"] == "4"
    err = float(np.nanmax(log.topic("/safety/extrema").field("max_tracking_error_m")))
    assert err > 0.45


def test_the_disturbance_observer_holds_the_bound_in_that_wind(tmp_path):
    """The flight above with --disturbance-observer 8: it passes. What is left is the
    transient at lift-off, where the wind first acts and the estimate starts from zero."""
    r = Rig(tmp_path, log=True, wind_m_s=CROSSWIND, seed=4, disturbance_observer_rad_s=8.0)
    report = _fly_square(r)
    assert not report.failed and report.unmeasured == [SafetyCondition.CLEARANCE], report
    log = open_log(r.log_path)
    assert log.metadata["run"]["disturbance_observer_rad_s"] == "8.0"
    err = log.topic("/safety/extrema").field("max_tracking_error_m")
    assert 0.05 < float(np.nanmax(err)) < 0.3  # the wind was felt, and held


# -- planning in the air ------------------------------------------------------------------------

def _mission(environment=None, **timing):
    table = {**BASE, "timing": timing}
    if environment:
        table["environment"] = environment
    return parse_mission(table)


def test_test_T_flies_in_the_drag_and_the_steady_wind():
    from qpsfly.planning.temporal import TimingSettings, plant_for

    assert plant_for(_mission()) is None  # drag-free: the paper's plant
    m = _mission({"wind_m_s": [3.0, 0, 0], "gust_std_m_s": 1.0, "drag_n_s_m": 0.3},
                 disturbance_observer_rad_s=8.0)
    plant = TimingSettings.from_mission(m).plant
    assert plant.linear_drag_n_s_m == 0.3 and plant.wind_m_s == (3.0, 0.0, 0.0)


def test_the_observer_makes_legs_in_drag_much_faster():
    """Unmodelled drag eats the paper controller's delta budget in proportion to speed; the
    observer estimates it, so Algorithm 2 finds far shorter valid durations."""
    from qpsfly.planning.temporal import TimingSettings, time_leg

    drag = {"drag_n_s_m": 0.3}
    a, b = np.zeros(3), np.array([40.0, 0.0, 0.0])
    paper = time_leg(TimingSettings.from_mission(_mission(drag)), a, b)
    observed = time_leg(TimingSettings.from_mission(
        _mission(drag, disturbance_observer_rad_s=8.0)), a, b)
    calm = time_leg(TimingSettings.from_mission(_mission()), a, b)
    assert observed.duration_s < paper.duration_s / 3
    assert calm.duration_s < observed.duration_s  # drag still costs something
    assert paper.accepted.max_tracking_error_m <= 0.35 and observed.accepted.max_tracking_error_m <= 0.35


def test_a_wind_the_controller_cannot_hover_in_is_refused_with_one_line():
    from qpsfly.errors import PlanningError
    from qpsfly.planning.temporal import TimingSettings, time_legs

    windy = {"wind_m_s": [0.0, 5.0, 0.0], "drag_n_s_m": 0.3}
    pts = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    with pytest.raises(PlanningError, match="cannot hover within its tracking bound") as info:
        time_legs(TimingSettings.from_mission(_mission(windy)), pts, workers=1)
    assert "\n" not in str(info.value)
    legs = time_legs(TimingSettings.from_mission(
        _mission(windy, disturbance_observer_rad_s=8.0)), pts, workers=1)
    assert len(legs) == 1


def test_tracking_reserve_tightens_test_T():
    from qpsfly.planning.temporal import TimingSettings, time_leg

    a, b = np.zeros(3), np.array([20.0, 0.0, 0.0])
    full = TimingSettings.from_mission(_mission())
    reserved = TimingSettings.from_mission(_mission(tracking_reserve_m=0.2))
    assert reserved.tracking_error_max_m == pytest.approx(0.15)
    slow, fast = time_leg(reserved, a, b), time_leg(full, a, b)
    assert slow.accepted.max_tracking_error_m <= 0.15 and slow.duration_s >= fast.duration_s
    with pytest.raises(MissionError, match="tracking_reserve_m"):
        _mission(tracking_reserve_m=0.35)

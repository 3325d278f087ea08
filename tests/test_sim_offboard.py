"""sim.offboard on its own, then driven through a Vehicle: sim time and a fake wall clock
are passed in, no sockets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from qpsfly.dynamics import PiecewisePolynomial
from qpsfly.dynamics.params import QPSParams
from qpsfly.frames import GeoPoint, LocalFrame, enu_to_ned
from qpsfly.protocol.enums import CopterMode as Mode
from sim.offboard import (
    GOTO_MASK,
    NO_TARGET_MASK,
    OffboardStream,
    Setpoint,
    SetpointRequest,
    ShapingLimits,
    refusal,
    resolve_setpoint,
)
from sim.references import stream_feedforward, stream_piece
from sim.vehicle import Vehicle

HOME = GeoPoint(32.2318344, -110.9543101, 753.0)
FRAME = LocalFrame(HOME)
PVA = 0b110000000000  # position, velocity and acceleration used (yaw ignored)
REF = FRAME.to_enu(HOME)


def _req(pos_ned=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), mask=PVA,
         stamp_ms=0):
    return SetpointRequest(stamp_ms, mask, np.array(pos_ned, float), np.array(vel, float),
                           np.array(acc, float))


# -- resolve_setpoint -------------------------------------------------------------------------

def test_setpoint_masks_are_the_wire_values():
    assert NO_TARGET_MASK == 0xFFF
    assert GOTO_MASK == 0b110111111000
    sp = Setpoint()
    assert sp.type_mask == 0xFFF and not sp.uses_position
    assert Setpoint.goto([1, 2, 3]).uses_position


def test_resolve_fills_unused_fields_and_echoes_ned():
    here = FRAME.enu_to_local_ned(REF)
    t = resolve_setpoint(_req(here + [1, 2, -3], vel=(0.5, 0, 0)), REF, FRAME)
    assert t is not None and t.is_stream
    np.testing.assert_allclose(t.position_m, REF + [2, 1, 3], atol=1e-9)  # NED -> ENU
    np.testing.assert_allclose(t.velocity_m_s, [0, 0.5, 0])
    echo = t.echo(FRAME)
    assert echo.type_mask == PVA
    np.testing.assert_allclose(echo.position_ned, here + [1, 2, -3], atol=1e-6)
    # velocity only: the position is the reference's, the acceleration zero
    t = resolve_setpoint(_req([math.nan] * 3, vel=(1, 0, 0), mask=0b110111000111), REF, FRAME)
    np.testing.assert_allclose(t.position_m, REF)
    assert not t.accel_m_s2.any() and t.is_stream
    # position only: a goto
    goto = resolve_setpoint(_req(here, mask=GOTO_MASK), REF, FRAME)
    assert goto is not None and not goto.is_stream


@pytest.mark.parametrize("req", [
    _req(mask=0xFFF),  # nothing used
    _req([math.nan, 0, 0]),  # NaN in a used field
    _req(vel=(math.inf, 0, 0)),
    _req(acc=(0, math.nan, 0), mask=0b110000111111),  # used acceleration only
])
def test_resolve_refuses_garbage(req):
    assert resolve_setpoint(req, REF, FRAME) is None


def test_resolve_refuses_far_fast_and_violent_setpoints():
    here = FRAME.enu_to_local_ned(REF)
    assert resolve_setpoint(_req(here + [1001, 0, 0]), REF, FRAME) is None
    assert resolve_setpoint(_req(here + [999, 0, 0]), REF, FRAME) is not None
    assert resolve_setpoint(_req(here, vel=(100.1, 0, 0)), REF, FRAME) is None
    assert resolve_setpoint(_req(here, acc=(0, 0, 100.1)), REF, FRAME) is None
    # a NaN in an ignored field does not matter
    assert resolve_setpoint(_req(here, vel=(math.nan,) * 3, acc=(math.nan,) * 3,
                                 mask=GOTO_MASK), REF, FRAME) is not None


# -- OffboardStream -----------------------------------------------------------------------------

def test_stamps_are_honoured_within_half_a_second_of_the_clock():
    s = OffboardStream()
    assert s.sample_time(10_400, 10.0) == (10.4, True)
    assert s.sample_time(9_500, 10.0) == (9.5, True)
    assert s.sample_time(0, 10.0) == (10.0, False)  # a client stamping 0
    assert s.sample_time(10_600, 10.0) == (10.0, False)


def test_lockstep_holds_within_the_lead_and_lets_go_after_a_wall_second():
    s = OffboardStream()
    assert s.may_advance(5.0, 0.02, 0.0, guided_armed=True)  # nothing engaged
    s.await_stream(5.0, wall_s=100.0)
    assert s.engaged(True) and not s.engaged(False)
    assert s.may_advance(5.0, 0.02, 100.0, True)
    assert s.may_advance(5.03, 0.02, 100.0, True)  # 5.05: exactly the lead
    assert not s.may_advance(5.04, 0.02, 100.5, True)
    assert not s.may_advance(5.04, 0.02, 101.0, True)
    assert s.may_advance(5.04, 0.02, 101.01, True)  # > 1 s of wall time: free
    assert not s.awaiting and not s.engaged(True)
    # without the lockstep (speed-up 1) it never holds
    free = OffboardStream(lockstep=False)
    free.await_stream(0.0, 0.0)
    assert free.may_advance(10.0, 0.02, 0.0, True)


def test_samples_move_the_anchor_and_the_watchdog():
    s = OffboardStream(timeout_s=0.5)
    s.await_stream(1.0, 0.0)
    assert s.accept(1.0, t_s=1.0, wall_s=0.01)  # the first sample starts the stream
    assert not s.accept(1.02, t_s=1.02, wall_s=0.02)
    assert s.active and not s.awaiting
    assert s.anchor_s == 1.02 and s.anchor_wall_s == 0.02
    assert not s.accept(0.9, t_s=1.05, wall_s=0.03)  # an old stamp never moves it back
    assert s.anchor_s == 1.02
    assert s.may_advance(1.05, 0.02, 0.03, True)  # 1.07 <= 1.02 + 0.05
    assert not s.may_advance(1.06, 0.02, 0.03, True)
    assert not s.lost(1.55) and s.lost(1.5501)
    assert s.end() and not s.active and not s.end()


def test_feedforward_only_for_honoured_close_samples():
    jerk0, snap = np.array([1.0, -2.0, 0.5]), np.array([3.0, 0.0, -1.0])

    def accel(t):
        return 0.2 + jerk0 * t + snap * t * t / 2

    s = OffboardStream()
    for t in (1.0, 1.02):
        s.feedforward(t, accel(t), True)
    j, sn = s.feedforward(1.05, accel(1.05), True)
    np.testing.assert_allclose(sn, snap, atol=1e-6)
    np.testing.assert_allclose(j, jerk0 + snap * 1.05, atol=1e-6)
    j, sn = s.feedforward(1.05, accel(1.05), True)  # a resent sample restarts the estimate
    assert not j.any() and not sn.any()
    assert not any(s.feedforward(1.07, accel(1.07), False)[0])  # not honoured: zero
    s.feedforward(2.0, accel(2.0), True)
    j, sn = s.feedforward(2.2, accel(2.2), True)  # 0.2 s apart: not differenced
    assert not j.any() and not sn.any()


def test_stream_feedforward_recovers_jerk_and_snap():
    """Three samples of a quadratic acceleration: the parabola fit is exact."""
    jerk0, snap = np.array([1.0, -2.0, 0.5]), np.array([3.0, 0.0, -1.0])

    def accel(t):
        return 0.2 + jerk0 * t + snap * t * t / 2

    ts = [1.0, 1.02, 1.05]
    j, s = stream_feedforward([(t, accel(t)) for t in ts])
    np.testing.assert_allclose(s, snap, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(j, jerk0 + snap * ts[-1], rtol=1e-6, atol=1e-6)
    j, s = stream_feedforward([(1.0, accel(1.0)), (1.02, accel(1.02))])
    np.testing.assert_allclose(s, 0.0)  # two samples: a difference quotient
    assert np.all(np.isfinite(j))
    # a jumpy stream (a 5 m/s^2 step in 20 ms) is not differenced
    j, s = stream_feedforward([(0.0, np.zeros(3)), (0.02, np.zeros(3)), (0.04, np.full(3, 5.0))])
    assert not j.any() and not s.any()
    assert not np.any(stream_feedforward([(0.0, np.ones(3))])[0])


# -- through the Vehicle (fake wall clock) --------------------------------------------------------

class FakeWall:
    """Wall seconds that only move when the test says so."""

    def __init__(self, t_s: float = 1000.0):
        self.t_s = t_s

    def tick(self, dt_s: float) -> float:
        self.t_s += dt_s
        return self.t_s


def _guided_vehicle(lockstep=True):
    v = Vehicle(QPSParams.compose(), FRAME, HOME)
    v.offboard_lockstep = lockstep
    wall = FakeWall()
    v.step(20, wall.t_s)
    assert v.arm().accepted
    assert v.set_mode(Mode.GUIDED).accepted
    v.drain()
    return v, wall


def _send(v, traj, t0_s, stamp_s, wall_s):
    ref = traj.evaluate(stamp_s - t0_s)
    v.setpoint(SetpointRequest(round(stamp_s * 1000), PVA, FRAME.enu_to_local_ned(ref[0]),
                               enu_to_ned(ref[1]), enu_to_ned(ref[2])), wall_s)


def test_vehicle_waits_for_the_stream_and_tracks_it_in_lockstep():
    """Armed in GUIDED the clock holds within 50 ms of the mode change; each sample holds
    from its own stamp, so the reference is the client's trajectory at vehicle time."""
    v, wall = _guided_vehicle()
    t_mode = v.t_s
    for _ in range(10):  # 0.2 s of wall time without a stream: held
        if v.may_advance(0.02, wall.tick(0.02)):
            v.step(20, wall.t_s)
    held = v.t_s
    assert 0 <= held - t_mode <= 0.05 + 1e-9
    assert not v.may_advance(0.02, wall.t_s)
    h = v.home_m
    traj = PiecewisePolynomial.from_waypoints(np.array([h, h + [0, 0, 4], h + [8, -3, 4]]),
                                              [0.0, 3.0, 7.0])
    t0 = (v.t_ns // 1_000_000) / 1000.0  # the clock report the ground side answers
    stamp = t0
    _send(v, traj, t0, stamp, wall.t_s)
    _, events = v.drain()
    start = [e for e in events if e.name == "offboard_start"]
    assert len(start) == 1 and start[0].t_ns == round(t0 * 1e9) and start[0].mode == "GUIDED"
    worst_ref = worst = 0.0
    while stamp < t0 + 7.5:
        # the vehicle never runs 50 ms past the newest stamp
        while v.may_advance(0.02, wall.tick(0.001)):
            v.step(20, wall.t_s)
            assert v.t_s - stamp <= 0.05 + 1e-9
            want = traj.evaluate(v.t_s - t0)[0]
            worst_ref = max(worst_ref, float(np.linalg.norm(v.reference_state()[0] - want)))
            worst = max(worst, float(np.linalg.norm(v.position_m - want)))
        stamp = max(stamp + 0.02, v.t_s - 0.02)  # the ground side's answer
        _send(v, traj, t0, stamp, wall.t_s)
    assert worst_ref < 2e-3
    assert worst <= 0.35
    assert np.linalg.norm(v.position_m - (h + [8, -3, 4])) < 0.05


def test_stream_flight_then_loss_fails_safe_to_loiter_after_half_a_second_of_sim_time():
    """A 20 Hz stream (speed-up 1: no lockstep) is tracked within delta and echoed; when it
    stops the vehicle holds in LOITER 0.5 s of sim time after the last sample."""
    v, wall = _guided_vehicle(lockstep=False)
    h = v.home_m
    waypoints = np.array([h, h + [0, 0, 3], h + [4, 2, 3]])
    t0 = v.t_s + 0.2
    traj = PiecewisePolynomial.from_waypoints(waypoints, [t0, t0 + 2.5, t0 + 5.5])
    sent, worst, last_sp_s = 0, 0.0, -1.0
    while v.t_s < t0 + 6.0:
        if v.t_s - last_sp_s >= 1.0 / 20 - 0.011:  # >= 20 Hz of vehicle time, 20 ms chunks
            ref = traj.evaluate(v.t_s + 0.02)  # aim at where the vehicle will be
            v.setpoint(SetpointRequest(round(v.t_s * 1000), PVA,
                                       FRAME.enu_to_local_ned(ref[0]), enu_to_ned(ref[1]),
                                       enu_to_ned(ref[2])), wall.t_s)
            sent += v.t_s >= t0
            last_sp_s = v.t_s  # the watchdog counts from the arrival
        v.step(20, wall.tick(0.02))
        worst = max(worst, float(np.linalg.norm(v.position_m - traj.evaluate(v.t_s)[0])))
    assert sent >= 20 * 5.8 - 3 and worst <= 0.35
    echo = v.snapshot()
    assert echo.target_type_mask == PVA
    assert np.allclose(echo.target_position_ned[:2] - FRAME.enu_to_local_ned(h)[:2], [2, 4],
                       atol=0.05)  # NED of the last setpoint
    while v.mode == Mode.GUIDED and v.t_s < last_sp_s + 2.0:
        v.step(20, wall.tick(0.02))
    out, events = v.drain()
    assert v.mode == Mode.LOITER
    failsafe = [e for e in events if e.name == "failsafe"]
    assert len(failsafe) == 1 and 0.5 <= failsafe[0].t_ns / 1e9 - last_sp_s < 0.6
    ends = [e for e in events if e.name == "offboard_end"]
    assert len(ends) == 1 and ends[0].mode == "LOITER" and "lost" in ends[0].text
    assert ends[0].t_ns == failsafe[0].t_ns
    assert [e.mode for e in events if e.name == "mode"] == ["LOITER"]
    assert any(m.get_type() == "STATUSTEXT" for m in out)
    assert any(e.name == "statustext" and e.text.startswith("Offboard") for e in events)
    for _ in range(50):  # it holds where the stream left it
        v.step(20, wall.tick(0.02))
    assert np.linalg.norm(v.position_m - waypoints[-1]) < 0.1


def test_modes_of_an_offboard_flight():
    v = Vehicle(QPSParams.compose(), FRAME, HOME, offboard_timeout_s=0.5)
    v.offboard_lockstep = False
    assert v.arm().accepted and v.set_mode(Mode.GUIDED).accepted
    v.setpoint(_req(FRAME.enu_to_local_ned(v.home_m), vel=(0, 0, 0), stamp_ms=0), 0.0)
    for k in range(40):
        v.step(20, 0.02 * k)
    _, events = v.drain()
    assert [e.mode for e in events if e.name == "mode"] == ["GUIDED", "LOITER"]


def test_a_goto_ends_the_stream_and_the_same_goto_again_keeps_its_transition():
    v, wall = _guided_vehicle(lockstep=False)
    h = v.home_m
    v.setpoint(_req(FRAME.enu_to_local_ned(h), vel=(0, 0, 0), stamp_ms=v.t_ns // 10**6),
               wall.t_s)
    assert v.offboard.active
    goal_ned = FRAME.enu_to_local_ned(h + [3, 4, 4])
    v.setpoint(_req(goal_ned, mask=GOTO_MASK), wall.t_s)
    _, events = v.drain()
    assert [(e.name, e.text) for e in events if e.name.startswith("offboard")] == [
        ("offboard_start", ""), ("offboard_end", "goto")]
    assert v.setpoint_echo.type_mask == GOTO_MASK
    np.testing.assert_allclose(v.setpoint_echo.position_ned, goal_ned, atol=1e-6)
    for _ in range(5):
        v.step(20, wall.tick(0.02))
    later = v.t_s + 1.0  # a restarted transition would be re-timed from here
    before = np.asarray(v.sim.reference_at(later))
    v.setpoint(_req(goal_ned, mask=GOTO_MASK), wall.t_s)  # the same goto: not restarted
    np.testing.assert_array_equal(np.asarray(v.sim.reference_at(later)), before)
    v.setpoint(_req(goal_ned + [0, 0, -1], mask=GOTO_MASK), wall.t_s)  # a new one is
    assert not np.allclose(np.asarray(v.sim.reference_at(later)), before)


# -- shaping ------------------------------------------------------------------------------------

LIMITS = ShapingLimits.from_params(QPSParams.compose())


def _rest(p):
    s = np.zeros((5, 3))
    s[0] = p
    return s


def test_shaping_limits_come_from_px4_ardupilot_and_the_thrust():
    assert (LIMITS.horizontal_speed_max_m_s, LIMITS.climb_rate_max_m_s,
            LIMITS.descent_rate_max_m_s, LIMITS.tilt_max_deg) == (15.0, 3.0, 1.5, 35.0)
    assert LIMITS.accel_max_m_s2 == 3.0 and LIMITS.jerk_max_m_s3 == 4.0
    params = QPSParams.compose()
    assert LIMITS.thrust_accel_max_m_s2 == pytest.approx(params.max_thrust_n / params.mass_kg)
    assert np.allclose(LIMITS.clip_velocity([30.0, 40.0, 9.0]), [9.0, 12.0, 3.0])
    assert np.allclose(LIMITS.clip_velocity([0.0, 0.0, -9.0]), [0.0, 0.0, -1.5])
    assert np.allclose(LIMITS.clip_accel([0.0, 8.0, 0.0]), [0.0, 3.0, 0.0])


def test_a_sample_that_continues_the_reference_passes_unchanged():
    t = 10.0
    command = stream_piece(t, t - 0.01, REF + [1, 2, 3], [20.0, 0, 1], [5.0, 0, 0], [1, 0, 0])
    ref = command.evaluate(t)
    shaped = OffboardStream().shape(t, ref, command, False, LIMITS)
    assert shaped.trajectory is command and not shaped.shaped  # a planned 20 m/s leg
    # a velocity command at the reference's velocity: flown as sent, from where it is
    ref = _rest(REF + [0, 0, 5])
    ref[1] = [0.0, 4.0, 0.0]
    command = stream_piece(t, t, REF, [0.0, 4.0, 0.0], [0.0, 0.0, 0.0])
    shaped = OffboardStream().shape(t, ref, command, True, LIMITS)
    assert not shaped.shaped
    assert np.allclose(shaped.trajectory.sample([t, t + 1.0])[:, :2],
                       [ref[:2], [ref[0] + [0, 4, 0], ref[1]]])


def test_a_velocity_step_is_caught_up_jerk_limited_within_the_limits():
    stream = OffboardStream()
    t = 10.0
    ref = _rest(REF + [0, 0, 5])
    command = stream_piece(t, t, [0, 0, 0], [0.0, 40.0, 9.0], [0.0, 0.0, 0.0])
    shaped = stream.shape(t, ref, command, True, LIMITS)
    assert shaped.shaped and stream.shaping
    T = shaped.duration_s
    assert T == pytest.approx(1.875 * 15.0 / 3.0, rel=0.1)  # the acceleration sets it
    traj = shaped.trajectory
    samples = traj.sample(np.linspace(t, t + T + 1.0, 2001))
    assert np.allclose(samples[0, :4], ref[:4], atol=1e-9)  # continuous to the jerk
    v, a = samples[:, 1], samples[:, 2]
    jerk = np.diff(a, axis=0) / np.diff(np.linspace(t, t + T + 1.0, 2001))[:, None]
    assert np.hypot(v[:, 0], v[:, 1]).max() <= 15.0 + 1e-6
    assert v[:, 2].max() <= 3.0 + 1e-6
    assert np.hypot(a[:, 0], a[:, 1]).max() <= 3.0 + 1e-6 and np.abs(a[:, 2]).max() <= 3.0
    assert np.hypot(jerk[:, 0], jerk[:, 1]).max() <= 4.0 + 1e-3
    assert np.abs(jerk[:, 2]).max() <= 4.0 + 1e-3
    assert np.allclose(v[-1], [0.0, 15.0, 3.0]) and np.allclose(a[-1], 0.0)
    # the same command again keeps catching up; a new one starts from where the reference is
    assert stream.shape(t + 0.02, traj.evaluate(t + 0.02), stream_piece(
        t + 0.02, t + 0.02, [9, 9, 9], [0.0, 40.0, 9.0], [0, 0, 0]), True, LIMITS
    ).trajectory is None
    now = traj.evaluate(t + 1.0)
    again = stream.shape(t + 1.0, now, stream_piece(t + 1.0, t + 1.0, [0, 0, 0],
                                                    [-5.0, 0.0, 0.0], [0, 0, 0]), True, LIMITS)
    assert again.shaped and np.allclose(again.trajectory.evaluate(t + 1.0)[:4], now[:4])
    assert np.allclose(again.trajectory.evaluate(t + 1.0 + again.duration_s)[1], [-5, 0, 0])
    stream.end()
    assert not stream.shaping


def test_a_trajectory_sample_off_the_reference_is_caught_up_onto_it():
    t = 3.0
    ref = _rest(REF)
    command = stream_piece(t, t, REF + [2.0, 0, 1.0], [1.0, 0, 0], [0, 0, 0])
    shaped = OffboardStream().shape(t, ref, command, False, LIMITS)
    assert shaped.shaped
    end = t + shaped.duration_s
    assert np.allclose(shaped.trajectory.evaluate(t)[:4], ref[:4])
    later = end + 0.5
    assert np.allclose(shaped.trajectory.evaluate(later)[:3], command.evaluate(later)[:3])


def test_refusals_are_the_ceilings_and_non_finite_values_only():
    here = FRAME.enu_to_local_ned(REF)
    assert refusal(_req(here, vel=(60.0, 0, 0)), REF, FRAME) is None  # fast: shaped
    assert refusal(_req(here, mask=NO_TARGET_MASK), REF, FRAME) == ""
    assert refusal(_req(here, vel=(math.nan, 0, 0)), REF, FRAME) == (
        "Setpoint refused: velocity not finite")
    assert refusal(_req(here + [1001, 0, 0]), REF, FRAME).startswith("Setpoint refused: 1001 m")
    assert refusal(_req(here, vel=(100.1, 0, 0)), REF, FRAME) == (
        "Setpoint refused: speed > 100 m/s")
    assert refusal(_req(here, acc=(0, 0, 100.1)), REF, FRAME) == (
        "Setpoint refused: acceleration > 100 m/s^2")


def _velocity_request(t_ns, v_ned):
    return SetpointRequest(t_ns // 1_000_000, 0b110111000111, np.full(3, np.nan),
                           np.array(v_ned, float), np.zeros(3))


def test_vehicle_flies_a_15_m_s_step_from_hover_within_the_rotor_bound():
    v, wall = _guided_vehicle(lockstep=False)
    assert v.takeoff(5.0).accepted
    while v.t_s < 8.0:
        v.step(20, wall.tick(0.02))
    v.setpoint(_velocity_request(v.t_ns, (math.nan, 0, 0)), wall.t_s)
    v.setpoint(_velocity_request(v.t_ns, (math.inf, 0, 0)), wall.t_s)  # within the second
    texts = [e.text for e in v.drain()[1] if e.name == "statustext"]
    assert texts == ["Setpoint refused: velocity not finite"]
    rotor = err = 0.0
    t0 = v.t_s
    while v.t_s < t0 + 14.0:
        v.setpoint(_velocity_request(v.t_ns, (15.0, 0, 0)), wall.t_s)
        block = v.step(20, wall.tick(0.02))
        rotor = max(rotor, block.max_rotor_speed_rad_s)
        err = max(err, block.max_tracking_error_m)
    assert v.armed and v.mode == Mode.GUIDED
    assert rotor <= v.params.rotor_speed_max_rad_s and err <= 0.35
    assert np.allclose(v.sim.state.velocity_m_s, [0.0, 15.0, 0.0], atol=0.01)
    texts = [e.text for e in v.drain()[1] if e.name == "statustext"]
    assert len([t for t in texts if t.startswith("Offboard: setpoint shaped")]) == 1


def test_a_planned_trajectory_streamed_by_setpoints_is_never_shaped():
    """Every sample of a sampled plan continues the reference: each is flown as sent."""
    v, wall = _guided_vehicle(lockstep=False)
    h = v.home_m
    traj = PiecewisePolynomial.from_waypoints(np.array([h, h + [0, 0, 4], h + [8, -3, 4]]),
                                              [0.0, 3.0, 7.0])
    t0 = v.t_s
    while v.t_s < t0 + 7.5:
        _send(v, traj, t0, v.t_s, wall.t_s)
        assert not v.offboard.shaping
        want = traj.evaluate(v.t_s - t0)
        assert np.allclose(v.reference_state()[:3], want[:3], atol=1e-9)
        v.step(20, wall.tick(0.02))
    assert not [e for e in v.drain()[1] if e.name == "statustext" and "shaped" in e.text]

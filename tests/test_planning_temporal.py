"""Temporal planning: Algorithm 2 with test(T) = the real dynamics simulator on one leg."""

from __future__ import annotations

import numpy as np
import pytest

from qpsfly.dynamics import ControlLaw, QPSParams
from qpsfly.errors import PlanningError
from qpsfly.planning.temporal import (
    Guess,
    LegTest,
    TimingSettings,
    leg_test,
    quantise_duration,
    thrust_lower_bound_s,
    time_leg,
    time_legs,
)

PARAMS = QPSParams.compose()
A = np.array([0.0, 0.0, 700.0])
LEGS = [np.array(v, float) + A for v in ([30, 0, 0], [0, 10, 15], [5, 5, -12], [-40, 25, 3])]


def settings(**kw) -> TimingSettings:
    return TimingSettings(PARAMS, 400.0, 0.35, **kw)


def check_contract(s: TimingSettings, a, b, timing) -> None:
    """Algorithm 2's ensure-clause, re-checked by re-running the simulator."""
    t_max, t_min = timing.duration_s, timing.lower_bound_s
    assert leg_test(s, a, b, t_max).valid
    if t_min > 0:
        assert not leg_test(s, a, b, t_min).valid
    assert (t_max - t_min) / (0.5 * (t_max + t_min)) <= s.delta_t
    assert timing.accepted.valid and timing.accepted.duration_s == t_max
    assert timing.accepted.max_rotor_speed_rad_s <= s.rotor_speed_max_rad_s
    assert timing.accepted.max_tracking_error_m <= s.tracking_error_max_m
    assert any(t.duration_s == t_min and not t.valid for t in timing.tests) or t_min == 0
    assert timing.length_m == pytest.approx(np.linalg.norm(b - a))


@pytest.mark.parametrize("law", list(ControlLaw))
@pytest.mark.parametrize("guess", list(Guess))
def test_algorithm_2_contract_on_real_simulations(law, guess):
    s = settings(control_law=law, guess=guess)
    for b in LEGS[:3]:
        timing = time_leg(s, A, b)
        check_contract(s, A, b, timing)
        # Physics: no sigma_3 leg is feasible faster than the thrust limit allows.
        assert timing.duration_s >= thrust_lower_bound_s(PARAMS, 400.0, A, b)


def test_thrust_guess_saves_simulations_and_agrees_with_the_paper_start():
    thrust, paper = settings(), settings(guess=Guess.PAPER)
    n_thrust = n_paper = 0
    for b in LEGS:
        t1, t2 = time_leg(thrust, A, b), time_leg(paper, A, b)
        n_thrust, n_paper = n_thrust + len(t1.tests), n_paper + len(t2.tests)
        # Both bracket the same valid/invalid transition to within the tolerance.
        assert abs(t1.duration_s - t2.duration_s) / t2.duration_s <= 2 * thrust.delta_t
    assert n_thrust < n_paper


def test_bisection_phases_on_a_threshold_test():
    # A pure threshold stands in for the physics to pin down the two phases exactly.
    t_star = 3.3

    def threshold(T: float) -> LegTest:
        return LegTest(T, T >= t_star, 0.0, 0.0, 0.0, "completed" if T >= t_star else "x")

    s = settings(guess=Guess.PAPER, delta_t=0.05, initial_guess_s=1.0)
    timing = time_leg(s, A, LEGS[0], test=threshold)
    tried = [t.duration_s for t in timing.tests]
    assert tried[:3] == [1.0, 2.0, 4.0]  # doubling until valid, t_min = 2
    assert tried[3] == 3.0  # then the first midpoint
    assert t_star <= timing.duration_s <= t_star * 1.05
    assert (timing.duration_s - timing.lower_bound_s) / (
        0.5 * (timing.duration_s + timing.lower_bound_s)) <= 0.05
    # Thrust guess: first 1.1 x the bound; when valid, the bound, then halving while valid.
    s2 = settings(guess=Guess.THRUST)
    lb = thrust_lower_bound_s(PARAMS, 400.0, A, LEGS[0])
    for t_star, verdicts in ((1.05 * lb, [True, False]), (0.3 * lb, [True, True, True, False]),
                             (1.5 * lb, [False, True])):
        timing2 = time_leg(s2, A, LEGS[0], test=threshold)
        tried = [t.duration_s for t in timing2.tests]
        assert [t.valid for t in timing2.tests[: len(verdicts)]] == verdicts
        assert tried[0] == quantise_duration(1.1 * lb)  # whole milliseconds, rounded up
        assert all(t == quantise_duration(t) for t in tried)
        assert t_star <= timing2.duration_s <= t_star * 1.05
        check_bracket = (timing2.duration_s - timing2.lower_bound_s) / (
            0.5 * (timing2.duration_s + timing2.lower_bound_s))
        assert check_bracket <= s2.delta_t


def test_parallel_leg_timing_equals_serial():
    s = settings()
    pts = np.vstack([A, *LEGS])
    serial = time_legs(s, pts, workers=1)
    seen = []
    parallel = time_legs(s, pts, workers=2, progress=lambda d, n, t: seen.append((d, n)),
                         min_pool_steps=0)  # force the pool on these short legs
    assert [t.duration_s for t in serial] == [t.duration_s for t in parallel]
    assert [t.accepted for t in serial] == [t.accepted for t in parallel]
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]


def test_impossible_and_degenerate_legs_are_planning_errors():
    with pytest.raises(PlanningError, match="no valid duration up to"):
        time_leg(settings(max_duration_s=20.0).__class__(PARAMS, 400.0, 1e-9,
                                                         max_duration_s=20.0), A, LEGS[0])
    with pytest.raises(PlanningError, match="zero length"):
        time_leg(settings(), A, A)
    with pytest.raises(PlanningError, match="delta_t"):
        settings(delta_t=0.0)
    with pytest.raises(PlanningError, match="initial-guess mode"):
        settings(guess="fast")
    with pytest.raises(PlanningError, match="unknown control law 'pid'"):
        settings(control_law="pid")
    # The file's value is accepted at the API and held as the enum.
    assert settings(control_law="paper").control_law is ControlLaw.PAPER


def test_microscopic_leg_terminates():
    # With t_min = 0 and every test valid, bisection would halve forever; it stops at the
    # shortest testable duration and still returns a tested valid t_max.
    s = settings(guess=Guess.PAPER, initial_guess_s=1.0)
    b = A + np.array([1e-6, 0.0, 0.0])
    timing = time_leg(s, A, b)
    assert timing.accepted.valid and timing.duration_s > 0
    assert len(timing.tests) < 20


# Three legs each valid from rest (Algorithm 2's durations), found by a seeded search of
# random chains: flown as one flight, the step at the knot into the third leg commands a
# negative rotor speed (the chain's state there is not the rest test(T) starts from).
CHAIN = np.array([[0.0, 0.0, 50.0], [-19.32, -9.45, 52.35], [-22.46, -17.17, 50.44],
                  [-24.91, -7.2, 52.29]])
CHAIN_DURATIONS = [quantise_duration(d) for d in (3.071, 2.167, 2.301)]


def _fly_chain(s: TimingSettings, durations, t0_s: float = 0.0):
    from qpsfly.dynamics import PiecewisePolynomial, simulate
    from qpsfly.planning.temporal import safety_limits

    knots = t0_s + np.concatenate([[0.0], np.cumsum(durations)])
    traj = PiecewisePolynomial.from_waypoints(CHAIN, knots)
    return simulate(s.params, traj, t_end_s=knots[-1] + s.settle_s, limits=safety_limits(s),
                    record_stride=1)


def test_a_chain_of_legs_valid_from_rest_that_fails_as_flown_is_stretched_until_it_holds():
    from qpsfly.planning.temporal import certify_chain

    s = settings()
    assert all(leg_test(s, CHAIN[n], CHAIN[n + 1], d).valid
               for n, d in enumerate(CHAIN_DURATIONS))
    flown = _fly_chain(s, CHAIN_DURATIONS)
    first = flown.violations[0]
    assert first.kind == "rotor_speed_low" and first.time_s == pytest.approx(5.238, abs=1e-9)

    cert = certify_chain(s, CHAIN, CHAIN_DURATIONS)
    assert cert.stretches == (0, 0, 1) and cert.flights == 2
    assert cert.durations_s[:2] == tuple(CHAIN_DURATIONS[:2])
    assert cert.durations_s[2] == quantise_duration(CHAIN_DURATIONS[2] * (1 + s.delta_t))
    again = _fly_chain(s, cert.durations_s)
    assert again.ok and again.min_rotor_speed_rad_s >= 0.0
    # per-leg spans of the same flight: the hold at the goal counts to the last leg
    assert [t.valid for t in cert.legs] == [True, True, True]
    assert min(t.min_rotor_speed_rad_s for t in cert.legs) == pytest.approx(
        again.rotor_command_rad_s[:-1].min(), abs=1e-9)
    assert max(t.max_tracking_error_m for t in cert.legs) <= s.tracking_error_max_m


def test_a_chain_that_holds_as_flown_keeps_its_durations():
    from qpsfly.planning.temporal import certify_chain

    s = settings()
    cert = certify_chain(s, CHAIN[:3], CHAIN_DURATIONS[:2])
    assert cert.durations_s == tuple(CHAIN_DURATIONS[:2]) and cert.stretches == (0, 0)
    assert cert.flights == 1
    with pytest.raises(PlanningError, match="N - 1 durations"):
        certify_chain(s, CHAIN, CHAIN_DURATIONS[:2])


def test_a_leg_that_still_fails_at_twice_its_duration_is_a_planning_error(monkeypatch):
    from qpsfly.planning import temporal

    monkeypatch.setattr(temporal, "CHAIN_STRETCH_MAX", 1.04)  # no room for one stretch
    with pytest.raises(PlanningError, match=r"leg 3 .* fails when flown after the leg before"):
        temporal.certify_chain(settings(), CHAIN, CHAIN_DURATIONS)


def test_a_step_at_a_knot_takes_the_next_leg_whatever_the_start_time():
    # in float seconds 0.3 + 3.071 rounds above the step time 0.3 s + 3071 ms (and
    # 0.44 + 5.238 above its step); on the ns clock the knots are exact, so the step there
    # evaluates the next leg's start in every run, and the flight is the same
    s = settings()
    starts = (0.0, 0.3, 0.44)
    runs = [_fly_chain(s, CHAIN_DURATIONS, t0) for t0 in starts]
    for t0, r in zip(starts, runs, strict=True):
        k = int(np.argmin(np.abs(r.t_s - (t0 + CHAIN_DURATIONS[0]))))
        assert round((r.t_s[k] - t0) * 1000) == 3071
        np.testing.assert_allclose(r.reference[k, 1:4], 0.0, atol=1e-9)  # at rest to the jerk
        np.testing.assert_allclose(r.reference[k, 4], runs[0].reference[k, 4], rtol=1e-6)
        assert np.dot(r.reference[k, 4], CHAIN[2] - CHAIN[1]) > 0.0  # leg 2 pushes off
        assert r.violations and r.violations[0].time_s - t0 == pytest.approx(5.238, abs=1e-6)
        assert r.min_rotor_speed_rad_s == pytest.approx(runs[0].min_rotor_speed_rad_s,
                                                        abs=1e-6)

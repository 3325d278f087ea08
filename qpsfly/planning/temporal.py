"""Temporal planning: sigma_3 full-stop legs timed by Algorithm 2 (bisection on test(T)).

``test(T)`` simulates one leg p_n -> p_{n+1} of duration T from rest (hovering at p_n) with
the dynamics package's plant and controller, the same code the SITL runs, and is valid iff
neither the rotor bound s_max nor the tracking bound delta nor any configured kinematic
limit (flown horizontal speed, climb rate, descent rate, tilt) is broken.

Algorithm 2, per leg: double from an initial guess until ``test`` is valid (t_min = the
last invalid guess), then bisect until ``(t_max - t_min) / t_mid <= delta_t`` and return
t_max, the smallest duration verified valid. The printed algorithm sets t_min = 0 when the
first guess is already valid; this one (``guess="thrust"``, the default) starts just above
a physical lower bound (the thrust range, :func:`thrust_lower_bound_s`) and, when that
first guess is valid, tests the bound itself (halving further while still valid), so t_min
is always a tested invalid duration (or 0) and t_max a tested valid one: Algorithm 2's
contract, in about half the simulations. ``guess="paper"`` runs the printed
algorithm from ``initial_guess_s``.

Legs are independent; with ``workers > 1`` and enough legs they are timed in a process pool
(each leg's result depends only on its inputs, so the pool gives the serial answer).
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from enum import Enum

import numpy as np

from qpsfly.dynamics import (
    ControlLaw,
    PiecewisePolynomial,
    PlantOptions,
    QPSParams,
    SafetyLimits,
    Simulator,
    VehicleState,
    simulate,
)
from qpsfly.dynamics.limits import KinematicLimits
from qpsfly.errors import PlanningError

__all__ = [
    "SIGMA3_MAX_ACCEL",
    "ChainCertificate",
    "Guess",
    "LegTest",
    "LegTiming",
    "TimingSettings",
    "certify_chain",
    "leg_test",
    "safety_limits",
    "thrust_lower_bound_s",
    "time_leg",
    "time_legs",
]

#: max |sigma_3''| over [0, 1] (DESIGN.md): peak acceleration of a leg is 7.5132 L / T^2.
SIGMA3_MAX_ACCEL = 7.513188404399293

#: First guess of ``guess="thrust"`` relative to the thrust lower bound: the accepted
#: durations of the paper's vehicle come out 2-8 % above the bound, so the first test is
#: usually valid and the bound itself (tested next) brackets the answer to ~10 %.
FIRST_GUESS_FACTOR = 1.1

#: Shortest duration worth a test, in physics steps (see the bisection floor in time_leg).
MIN_TEST_STEPS = 20


class Guess(str, Enum):
    """Where the first phase of Algorithm 2 starts."""

    THRUST = "thrust"  # from the thrust-limited lower bound, halving or doubling
    PAPER = "paper"  # initial_guess_s, doubling only, t_min = 0 (as printed)


@dataclass(frozen=True)
class TimingSettings:
    """What ``test(T)`` simulates and how Algorithm 2 searches.

    Attributes
    ----------
    params : QPSParams
    rotor_speed_max_rad_s : float
        s_max.
    tracking_error_max_m : float
        delta, less the mission's ``[timing] tracking_reserve_m``.
    delta_t : float
        Relative tolerance of the bisection, (t_max - t_min) / t_mid.
    control_law : ControlLaw
    rate_hz : float
        Simulation rate.
    initial_guess_s : float
        First guess for ``guess="paper"``.
    guess : Guess
    max_duration_s : float
        Give up (PlanningError) when no duration up to this is valid.
    disturbance_observer_rad_s : float
        The controller's disturbance observer (0 = off), as the vehicle flies it.
    plant : PlantOptions or None
        Body drag and steady wind test(T) flies in (the mission's ``[environment]``;
        None = the paper's drag-free plant in calm air). Gusts are not simulated here.
    kinematic : KinematicLimits or None
        The mission's ``[limits]``, checked on the flown state at every step (None or an
        unconfigured limit: not checked).
    settle_s : float
        Seconds simulated after the leg's arrival, holding the end point: under the paper's
        law the tracking error keeps growing for a while after T, and the next leg starts
        from whatever the vehicle has then. 3 s is nine time constants of the slowest
        default pole (-3 rad/s).
    """

    params: QPSParams
    rotor_speed_max_rad_s: float
    tracking_error_max_m: float
    delta_t: float = 0.05
    control_law: ControlLaw = ControlLaw.SNAP_FEEDFORWARD
    rate_hz: float = 1000.0
    initial_guess_s: float = 1.0
    guess: Guess = Guess.THRUST
    max_duration_s: float = 3600.0
    settle_s: float = 3.0
    disturbance_observer_rad_s: float = 0.0
    plant: PlantOptions | None = None
    kinematic: KinematicLimits | None = None

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "guess", Guess(self.guess))
        except ValueError:
            raise PlanningError(f"unknown initial-guess mode {self.guess!r}") from None
        try:
            object.__setattr__(self, "control_law", ControlLaw(self.control_law))
        except ValueError:
            names = ", ".join(law.value for law in ControlLaw)
            raise PlanningError(f"unknown control law {self.control_law!r} ({names})") from None
        for name in ("rotor_speed_max_rad_s", "tracking_error_max_m", "delta_t", "rate_hz",
                     "initial_guess_s", "max_duration_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise PlanningError(f"timing setting {name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise PlanningError(f"timing setting settle_s must be finite and >= 0, got "
                                f"{self.settle_s!r}")

    @classmethod
    def from_mission(cls, mission, **overrides) -> TimingSettings:
        kw = {
            "params": mission.qps,
            "rotor_speed_max_rad_s": mission.safety.rotor_speed_max_rad_s,
            "tracking_error_max_m": mission.safety.delta_m - mission.timing.tracking_reserve_m,
            "delta_t": mission.timing.delta_t,
            "control_law": mission.timing.control_law,
            "rate_hz": mission.timing.rate_hz,
            "initial_guess_s": mission.timing.initial_guess_s,
            "disturbance_observer_rad_s": mission.timing.disturbance_observer_rad_s,
            "plant": plant_for(mission),
            "kinematic": mission.limits.kinematic() if mission.limits.configured else None,
        }
        kw.update(overrides)
        return cls(**kw)


@dataclass(frozen=True)
class LegTest:
    """One evaluation of test(T).

    Attributes
    ----------
    duration_s : float
    valid : bool
    max_rotor_speed_rad_s, min_rotor_speed_rad_s, max_tracking_error_m : float
        Over the simulated part (up to the first violation when invalid).
    status : str
        The simulation's exit status.
    max_horizontal_speed_m_s, max_climb_rate_m_s, max_descent_rate_m_s, max_tilt_deg : float
        Flown maxima of the kinematic quantities (m/s, deg), same span.
    violation : str
        The first violation, or "" when there was none.
    """

    duration_s: float
    valid: bool
    max_rotor_speed_rad_s: float
    min_rotor_speed_rad_s: float
    max_tracking_error_m: float
    status: str
    max_horizontal_speed_m_s: float = math.nan
    max_climb_rate_m_s: float = math.nan
    max_descent_rate_m_s: float = math.nan
    max_tilt_deg: float = math.nan
    violation: str = ""

    @classmethod
    def of(cls, duration_s: float, res) -> LegTest:
        """The test record of one simulation result."""
        return cls(
            duration_s=float(duration_s),
            valid=bool(res.ok),
            max_rotor_speed_rad_s=float(res.max_rotor_speed_rad_s),
            min_rotor_speed_rad_s=float(res.min_rotor_speed_rad_s),
            max_tracking_error_m=float(res.max_tracking_error_m),
            status=str(getattr(res.status, "value", res.status)),
            max_horizontal_speed_m_s=float(res.max_horizontal_speed_m_s),
            max_climb_rate_m_s=float(res.max_climb_rate_m_s),
            max_descent_rate_m_s=float(res.max_descent_rate_m_s),
            max_tilt_deg=float(res.max_tilt_deg),
            violation=str(res.violations[0]) if res.violations else "",
        )


@dataclass(frozen=True)
class LegTiming:
    """Algorithm 2's answer for one leg.

    Attributes
    ----------
    duration_s : float
        t_max, the accepted T_n (tested valid). The planner raises it where the chain
        test (:func:`certify_chain`) stretched the leg.
    lower_bound_s : float
        t_min (tested invalid, or 0).
    length_m : float
        L_n.
    accepted : LegTest
        The test of t_max from rest (the plan's maxima are those of the chain flight).
    tests : tuple of LegTest
        Every test run, in order.
    """

    duration_s: float
    lower_bound_s: float
    length_m: float
    accepted: LegTest
    tests: tuple[LegTest, ...]


#: Resolution of planned leg durations (s): what MISSION_ITEM speed + coordinates carry.
DURATION_QUANTUM_S = 1e-3


def quantise_duration(duration_s: float) -> float:
    """Round a duration up to a whole number of :data:`DURATION_QUANTUM_S`."""
    return math.ceil(duration_s / DURATION_QUANTUM_S - 1e-9) * DURATION_QUANTUM_S


def safety_limits(settings: TimingSettings) -> SafetyLimits:
    """What test(T) enforces: s_max, delta (less the reserve) and the kinematic limits."""
    return SafetyLimits(settings.rotor_speed_max_rad_s, settings.tracking_error_max_m,
                        kinematic=settings.kinematic)


def _fly(settings: TimingSettings, trajectory, t_end_s: float, *, stop_on_violation: bool):
    """The simulation test(T) runs: the settings' vehicle, law, observer, limits and air."""
    return simulate(
        settings.params,
        trajectory,
        t_end_s=t_end_s,
        law=settings.control_law,
        rate_hz=settings.rate_hz,
        limits=safety_limits(settings),
        stop_on_violation=stop_on_violation,
        record_stride=max(1, int(settings.rate_hz)),
        disturbance_observer_rad_s=settings.disturbance_observer_rad_s,
        plant=settings.plant,
    )


def leg_test(settings: TimingSettings, start_m, end_m, duration_s: float) -> LegTest:
    """test(T): simulate the sigma_3 leg start -> end of duration T from rest.

    Valid iff the run completes without breaking s_max, delta or a configured kinematic
    limit, over the leg and ``settings.settle_s`` of hold at its end.
    """
    pts = np.stack([np.asarray(start_m, float), np.asarray(end_m, float)])
    traj = PiecewisePolynomial.from_waypoints(pts, np.array([0.0, float(duration_s)]))
    res = _fly(settings, traj, float(duration_s) + settings.settle_s, stop_on_violation=True)
    return LegTest.of(duration_s, res)


def thrust_lower_bound_s(params: QPSParams, rotor_speed_max_rad_s: float, start_m, end_m) -> float:
    """Shortest T a sigma_3 leg could have if the thrust range were the only limit.

    The leg's acceleration along its unit direction u peaks at a = 7.5132 L / T^2, both
    forwards and backwards. The specific thrust a u + g e_z must stay under
    A = 4 b s_max^2 / m in norm, so a <= sqrt(A^2 - g^2 (1 - u_z^2)) - g |u_z|; and it must
    keep a positive vertical part (rotors cannot pull, and the vehicle does not flip), so
    a |u_z| <= g. The bound is the larger of the two durations.
    """
    d = np.asarray(end_m, float) - np.asarray(start_m, float)
    length = float(np.linalg.norm(d))
    if length == 0.0:
        return 0.0
    uz = abs(d[2]) / length
    g = params.gravity_m_s2
    a_thrust = 4.0 * params.thrust_coeff_n_s2 * rotor_speed_max_rad_s**2 / params.mass_kg
    a_allow = math.sqrt(max(a_thrust**2 - g**2 * (1.0 - uz**2), 0.0)) - g * uz
    if a_allow <= 0.0:
        return math.inf
    if uz > 0.0:
        a_allow = min(a_allow, g / uz)
    return math.sqrt(SIGMA3_MAX_ACCEL * length / a_allow)


def time_leg(
    settings: TimingSettings,
    start_m,
    end_m,
    *,
    test: Callable[[float], LegTest] | None = None,
) -> LegTiming:
    """Algorithm 2 on one leg.

    Parameters
    ----------
    settings : TimingSettings
    start_m, end_m : array_like, shape (3,)
        Leg ends, metres.
    test : callable(T) -> LegTest, optional
        Replaces the simulation (default :func:`leg_test` on this leg).

    Raises
    ------
    PlanningError
        No duration up to ``settings.max_duration_s`` is valid.
    """
    a, b = np.asarray(start_m, float), np.asarray(end_m, float)
    length = float(np.linalg.norm(b - a))
    if length == 0.0:
        raise PlanningError("a leg of zero length cannot be timed")
    if test is None:

        def test(T: float) -> LegTest:
            return leg_test(settings, a, b, T)

    tests: list[LegTest] = []

    def run(T: float) -> LegTest:
        # Every tested duration is a whole number of DURATION_QUANTUM_S (rounded up): the
        # vehicle recovers T from the wire to that resolution, so it flies exactly the
        # duration that was tested, not one a fraction of a millisecond shorter.
        assert T == quantise_duration(T)
        r = test(T)
        tests.append(r)
        return r

    q = quantise_duration

    def too_long(T: float) -> PlanningError:
        last = tests[-1]
        return PlanningError(
            f"leg {a.round(2).tolist()} -> {b.round(2).tolist()} ({length:.1f} m): no valid "
            f"duration up to {T:.4g} s (last test: {last.status}, max rotor speed "
            f"{last.max_rotor_speed_rad_s:.1f} rad/s, tracking error "
            f"{last.max_tracking_error_m:.3g} m)"
        )

    if settings.guess is Guess.PAPER:
        t_min, t_max = 0.0, q(float(settings.initial_guess_s))
        best = run(t_max)
        while not best.valid:
            if t_max > settings.max_duration_s:
                raise too_long(t_max)
            t_min, t_max = t_max, 2.0 * t_max
            best = run(t_max)
    else:
        lb = thrust_lower_bound_s(settings.params, settings.rotor_speed_max_rad_s, a, b)
        if not math.isfinite(lb):
            raise PlanningError(
                f"leg {a.round(2).tolist()} -> {b.round(2).tolist()}: climbs steeper than the "
                f"thrust limit allows"
            )
        guess = q(max(FIRST_GUESS_FACTOR * lb, 1e-3))
        first = run(guess)
        if first.valid:
            # Test the bound itself (expected invalid), then halve while still valid, so
            # t_min is always a tested invalid duration.
            t_max, best, t_min = guess, first, 0.0
            probe = q(lb) if q(lb) < guess else q(0.5 * guess)
            while probe >= MIN_TEST_STEPS / settings.rate_hz:
                r = run(probe)
                if not r.valid:
                    t_min = probe
                    break
                t_max, best = probe, r
                probe = q(0.5 * probe)
        else:
            t_min, t_max = guess, 2.0 * guess
            best = run(t_max)
            while not best.valid:
                if t_max > settings.max_duration_s:
                    raise too_long(t_max)
                t_min, t_max = t_max, 2.0 * t_max
                best = run(t_max)

    # Durations of a few physics steps cannot fail a test (the run ends before anything
    # happens), so with t_min = 0 the bisection would never close: stop at that floor.
    floor_s = MIN_TEST_STEPS / settings.rate_hz
    t_mid = q(0.5 * (t_max + t_min))
    while (
        (t_max - t_min) / t_mid > settings.delta_t
        and t_mid >= floor_s
        and t_max - t_min > DURATION_QUANTUM_S
    ):
        r = run(t_mid)
        if r.valid:
            t_max, best = t_mid, r
        else:
            t_min = t_mid
        t_mid = q(0.5 * (t_max + t_min))
    return LegTiming(t_max, t_min, length, best, tuple(tests))


#: The most a chain certification stretches one leg, as a factor of its bisected duration.
CHAIN_STRETCH_MAX = 2.0


@dataclass(frozen=True)
class ChainCertificate:
    """A full-stop chain flown as the vehicle flies it (:func:`certify_chain`).

    Attributes
    ----------
    durations_s : tuple of float
        Leg durations that passed, seconds (whole :data:`DURATION_QUANTUM_S`); equal to
        the input where no leg was stretched.
    stretches : tuple of int
        How many times each leg was stretched by ``1 + delta_t``.
    legs : tuple of LegTest
        Each leg's span of the chained flight (the hold at the goal counts to the last
        leg): its maxima are those of the flight, not of the leg flown from rest.
    flights : int
        Chain simulations started (1 plus one per stretch).
    """

    durations_s: tuple[float, ...]
    stretches: tuple[int, ...]
    legs: tuple[LegTest, ...]
    flights: int


def certify_chain(settings: TimingSettings, positions_m, durations_s) -> ChainCertificate:
    """Fly a full-stop chain of sigma_3 legs as one flight and stretch any leg that fails.

    test(T) flies each leg from rest; the vehicle flies leg n from the state leg n - 1
    ends in. At a knot the leg ends at rest only to the jerk: the snap jumps, and the
    tracking residual of the leg before is not zero, so a leg certified at the margin from
    rest can break it when entered from a real flight. This flies the chain from rest at
    its first waypoint, every leg straight after the one before, the knots on the
    simulator's integer-ns clock (the step at a knot takes the next leg, as in the
    vehicle), then ``settle_s`` of hold at the goal, with test(T)'s limits. A leg whose
    span breaks one is stretched by ``1 + delta_t`` and the flight resumes from that leg's
    start, until every span holds.

    Parameters
    ----------
    settings : TimingSettings
    positions_m : array_like, shape (N, 3)
        Waypoints, metres ENU.
    durations_s : array_like, shape (N - 1,)
        Leg durations, seconds (e.g. Algorithm 2's, :func:`time_legs`).

    Returns
    -------
    ChainCertificate

    Raises
    ------
    PlanningError
        A leg still fails at :data:`CHAIN_STRETCH_MAX` times its duration.
    """
    pts = np.asarray(positions_m, float)
    given = [quantise_duration(float(d)) for d in np.asarray(durations_s, float)]
    if pts.ndim != 2 or pts.shape[1] != 3 or len(given) != len(pts) - 1 or not given:
        raise PlanningError("a chain needs N >= 2 waypoints (N, 3) and N - 1 durations")
    durations = list(given)
    stretches = [0] * len(durations)
    sim = Simulator(settings.params, rate_hz=settings.rate_hz, law=settings.control_law,
                    plant=settings.plant, limits=safety_limits(settings),
                    initial_state=VehicleState.at_rest(pts[0], settings.params),
                    armed=True, disturbance_observer_rad_s=settings.disturbance_observer_rad_s)
    dt_ns = sim.dt_ns
    flights = 1

    def knots_ns() -> np.ndarray:
        ms = np.rint(np.asarray(durations) / DURATION_QUANTUM_S).astype(np.int64)
        return np.concatenate([[0], np.cumsum(ms)]) * round(DURATION_QUANTUM_S * 1e9)

    def reference() -> PiecewisePolynomial:
        return PiecewisePolynomial.from_waypoints(pts, knots_ns() * 1e-9)

    sim.set_reference(reference())
    tests: list[LegTest] = []
    n = 0
    while n < len(durations):
        knots = knots_ns()
        start = sim.snapshot()
        last = n == len(durations) - 1
        end_ns = knots[n + 1] + (round(settings.settle_s * 1e9) if last else 0)
        res = sim.advance(-(-(end_ns - sim.t_ns) // dt_ns), record_stride=1 << 30)
        if res.ok:
            tests.append(LegTest.of(durations[n], res))
            n += 1
            continue
        stretched = quantise_duration(durations[n] * (1.0 + settings.delta_t))
        if stretched > CHAIN_STRETCH_MAX * given[n] + DURATION_QUANTUM_S:
            raise PlanningError(
                f"leg {n + 1} ({pts[n].round(2).tolist()} -> {pts[n + 1].round(2).tolist()}) "
                f"fails when flown after the leg before it, even at {durations[n]:.3f} s "
                f"({CHAIN_STRETCH_MAX:g} x its {given[n]:.3f} s from rest): "
                f"{_first_violation(res)}")
        durations[n] = stretched
        stretches[n] += 1
        flights += 1
        sim.restore(start)
        sim.set_reference(reference())
    return ChainCertificate(tuple(durations), tuple(stretches), tuple(tests), flights)


def _time_leg_job(job):
    settings, a, b = job
    return time_leg(settings, a, b)


#: Below this many estimated simulation steps a process pool costs more than it saves
#: (start-up ~0.2 s; the kernel runs ~1e6 steps/s).
POOL_MIN_STEPS = 1_000_000


def estimated_steps(settings: TimingSettings, positions_m) -> int:
    """Rough physics steps Algorithm 2 will simulate for a chain (about 5 tests per leg at
    about the thrust lower bound)."""
    pts = np.asarray(positions_m, float)
    total = 0.0
    for a, b in itertools.pairwise(pts):
        lb = thrust_lower_bound_s(settings.params, settings.rotor_speed_max_rad_s, a, b)
        total += 5.0 * (lb if math.isfinite(lb) else settings.max_duration_s) * settings.rate_hz
    return int(total)


def plant_for(mission):
    """PlantOptions of the mission's ``[environment]`` for test(T), or None when calm and
    drag-free (the paper's plant)."""
    env = mission.environment
    if not env.has_drag:
        return None
    return PlantOptions(linear_drag_n_s_m=env.drag_n_s_m,
                        quadratic_drag_n_s2_m2=env.drag_quadratic_n_s2_m2, wind_m_s=env.wind_m_s)


def _first_violation(result) -> str:
    return str(result.violations[0]) if result.violations else str(result.status.value)


def _check_hover(settings: TimingSettings, where_m) -> None:
    """Fail fast when the vehicle cannot even hover within delta in the steady wind."""
    # run it out (no stop at the first violation): the message gives the real drift
    hold = _fly(settings, PiecewisePolynomial.hold(np.asarray(where_m, float), 0.0),
                settings.settle_s + 5.0, stop_on_violation=False)
    if not hold.ok:
        wind = np.asarray(settings.plant.wind_m_s)
        raise PlanningError(
            f"in the mission's steady wind ({np.linalg.norm(wind):.1f} m/s, drag "
            f"{settings.plant.linear_drag_n_s_m:g} N s/m + "
            f"{settings.plant.quadratic_drag_n_s2_m2:g} N s^2/m^2) the vehicle cannot hover "
            f"within its tracking bound of {settings.tracking_error_max_m:g} m and limits (it "
            f"drifts {hold.max_tracking_error_m:.3g} m; {_first_violation(hold)}): a weaker "
            f"wind, or [timing] disturbance_observer_rad_s > 0"
        )


def time_legs(
    settings: TimingSettings,
    positions_m,
    *,
    workers: int = 2,
    progress: Callable[[int, int, LegTiming], None] | None = None,
    min_pool_steps: int = POOL_MIN_STEPS,
) -> list[LegTiming]:
    """Time every leg of a waypoint chain.

    Parameters
    ----------
    settings : TimingSettings
    positions_m : array_like, shape (N, 3)
    workers : int
        Processes; legs are spread over a pool when ``workers > 1``, there are at least 2
        legs and the estimated work (:func:`estimated_steps`) is at least
        ``min_pool_steps`` (below that the pool's start-up costs more than it saves).
    progress : callable(done, total, timing), optional
        Called as each leg finishes (in leg order).

    Returns
    -------
    list of LegTiming, length N - 1
    """
    pts = np.asarray(positions_m, float)
    if settings.plant is not None and len(pts):
        _check_hover(settings, pts[0])
    jobs = [(settings, pts[n], pts[n + 1]) for n in range(len(pts) - 1)]
    total = len(jobs)
    out: list[LegTiming] = []
    n_workers = min(int(workers), total, os.cpu_count() or 1)
    if n_workers > 1 and total >= 2 and estimated_steps(settings, pts) >= min_pool_steps:
        with ProcessPoolExecutor(max_workers=n_workers) as pool:
            for timing in pool.map(_time_leg_job, jobs):
                out.append(timing)
                if progress is not None:
                    progress(len(out), total, timing)
    else:
        for job in jobs:
            out.append(_time_leg_job(job))
            if progress is not None:
                progress(len(out), total, out[-1])
    return out

"""Monte Carlo failure rates of a planned mission: seeded runs flown in process.

One run flies the mission's plan (its certified reference, then ``settle_s`` of hold at the
goal, as the planner's test(T) does) with :class:`qpsfly.dynamics.Simulator`, in 20 ms
blocks like the SITL, under inputs drawn for that run alone:

* a steady wind: the mean of :class:`MonteCarloSpread` plus a normal draw of
  ``wind_std_m_s`` on each horizontal axis;
* Gauss-Markov gusts on top (:class:`qpsfly.dynamics.wind.Gusts`; ``gust_std_m_s``,
  ``gust_time_constant_s``), one realisation per run, held over each 20 ms block;
* the payload mass, normal around the mission's with ``payload_mass_std_kg`` (at least
  0 kg); the kernel's controller and plant share the vehicle parameters, so the drawn mass
  is known to the controller (a payload weighed before take-off): the spread tests the
  plan's thrust, rotor-speed and tilt margins, not a mass estimate error;
* the two body-drag coefficients, both scaled by one factor ``max(0, N(1, drag_rel_std))``
  (the controller models no drag: this is a true model error).

Run ``i`` of seed ``S`` draws from ``numpy.random.SeedSequence(S).spawn(N)[i]``, built by
index (:func:`run_seed_sequence`, ``SeedSequence(S, spawn_key=(i,))``, the same sequence)
so a run's result depends on ``(S, i)`` only, never on how runs are chunked or scheduled.
Its two children seed the input draws and the gusts.

Each safety condition (:data:`CONDITIONS`) is measured on every run: rotor speeds in
[0, s_max] and tracking error <= delta at every physics step (the kernel's monitor),
clearance > epsilon from the DSM cell boxes and the altitude AGL at every 20 ms sample
(:class:`qpsfly.telemetry.check.TerrainBoxes`, the measure ``qpsfly check`` applies), the
mission's configured ``[limits]`` at every physics step, the fence at every sample, and
whether the flight ran to its end. A condition the mission does not configure is *not
configured*, one that cannot be measured (no terrain) is *not measured*; neither is ever
counted as 0 failures. :func:`summarise` gives each condition's failure fraction with its
Wilson score interval.

A run's margins are normalised, ``(limit - value) / limit`` (clearance:
``(value - epsilon) / epsilon``): negative = violated. Runs are ranked by their worst
normalised violation (:attr:`RunRecord.worst_violation`) to pick the ones whose flights
are saved as MCAP logs (:func:`write_run_log`), which ``qpsfly check`` reads and judges.

No Dask here: :mod:`qpsfly.app.distributed` spreads :func:`fly_chunk` over workers.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from qpsfly import __version__
from qpsfly.dynamics import (
    ControlLaw,
    ExitStatus,
    PlantOptions,
    QPSParams,
    SafetyLimits,
    Simulator,
    VehicleState,
    ViolationKind,
)
from qpsfly.dynamics.limits import KinematicLimits
from qpsfly.dynamics.params import PayloadParams, QuadcopterParams
from qpsfly.dynamics.plant import ESTIMATED_LINEAR_DRAG_N_S_M, ESTIMATED_QUADRATIC_DRAG_N_S2_M2
from qpsfly.dynamics.wind import Gusts, WindModel
from qpsfly.errors import QpsflyError
from qpsfly.frames import GeoPoint
from qpsfly.plan import Plan
from qpsfly.protocol.local_fence import LocalFence
from qpsfly.telemetry.check import SafetyCondition, TerrainBoxes

__all__ = [
    "BLOCK_S",
    "COLUMNS",
    "CONDITIONS",
    "DEFAULT_DRAG_REL_STD",
    "DEFAULT_PAYLOAD_MASS_STD_FRACTION",
    "DEFAULT_SETTLE_S",
    "DEFAULT_WIND_STD_M_S",
    "WILSON_Z_95",
    "Condition",
    "ConditionStatus",
    "ConditionSummary",
    "Flight",
    "MonteCarloError",
    "MonteCarloSetup",
    "MonteCarloSpread",
    "MonteCarloSummary",
    "RunInputs",
    "RunRecord",
    "Terrain",
    "build_setup",
    "draw_inputs",
    "fly_chunk",
    "fly_run",
    "record_of",
    "run_seed_sequence",
    "summarise",
    "wilson_interval",
    "worst_indices",
    "write_run_log",
]


class MonteCarloError(QpsflyError):
    """A Monte Carlo request that cannot be run (bad option, plan of another mission)."""


#: Sim time of one block (the SITL's chunk): gusts are held over it, one sample per block, s.
BLOCK_S = 0.02
#: Hold at the goal after the plan's last arrival, s: the planner's test(T) settle time.
DEFAULT_SETTLE_S = 3.0
#: Spread of each horizontal component of the steady wind, m/s. Chosen here: the width of
#: Beaufort 1 ("light air", 0.3-1.5 m/s), so even a mission planned in calm air is flown in
#: the light wind it will meet.
DEFAULT_WIND_STD_M_S = 1.0
#: Spread of the payload mass as a fraction of the mission's payload mass. Chosen here: a
#: parcel declared to within ~10 %.
DEFAULT_PAYLOAD_MASS_STD_FRACTION = 0.1
#: Relative spread of both drag coefficients. The rotor-drag coefficient of vehicles of
#: this size spans 0.05-0.2 N s/m per kg around the 0.1 the project assumes
#: (:mod:`qpsfly.dynamics.plant`): a factor 2 either way, so 1 sigma = 25 %.
DEFAULT_DRAG_REL_STD = 0.25
#: z of the two-sided 95 % normal quantile.
WILSON_Z_95 = 1.959963984540054


def wilson_interval(failures: int, runs: int, z: float = WILSON_Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``failures / runs``.

    ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``; (nan, nan) for no runs.

    Parameters
    ----------
    failures, runs : int
        Successes of the counted event (failures here) and trials, 0 <= failures <= runs.
    z : float
        Normal quantile (default: 95 %, two-sided).

    Returns
    -------
    (low, high) : tuple of float, in [0, 1]
    """
    k, n = int(failures), int(runs)
    if not 0 <= k <= max(n, 0):
        raise ValueError(f"need 0 <= failures <= runs, got {k} of {n}")
    if n == 0:
        return math.nan, math.nan
    p = k / n
    z2 = z * z
    centre = p + z2 / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    den = 1 + z2 / n
    return max(0.0, (centre - half) / den), min(1.0, (centre + half) / den)


# -- conditions ---------------------------------------------------------------------------
class ConditionStatus(str, Enum):
    """Whether a condition was measured on the runs."""

    MEASURED = "measured"
    NOT_CONFIGURED = "not configured"  # the mission sets no such limit
    NOT_MEASURED = "not measured"  # configured, but nothing to measure it with (no terrain)


@dataclass(frozen=True)
class Condition:
    """One safety condition of a run.

    Attributes
    ----------
    name : str
        Column stem (``<name>_pass``, ``<name>_margin``).
    label : str
        What it asserts, for the summary.
    check : SafetyCondition or None
        The ``qpsfly check`` condition of the same bound (None: a row without one).
    """

    name: str
    label: str
    check: SafetyCondition | None


CONDITIONS: tuple[Condition, ...] = (
    Condition("rotor_speed", "0 <= rotor speed <= s_max (every step)",
              SafetyCondition.ROTOR_SPEED),
    Condition("tracking_error", "tracking error <= delta (every step)", SafetyCondition.TRACKING),
    Condition("clearance", "clearance > epsilon from the DSM (every sample)",
              SafetyCondition.CLEARANCE),
    Condition("altitude_agl", "altitude AGL <= max_altitude_agl (every sample)",
              SafetyCondition.ALTITUDE_AGL),
    Condition("horizontal_speed", "horizontal speed <= limit (every step)",
              SafetyCondition.HORIZONTAL_SPEED),
    Condition("climb_rate", "climb rate <= limit (every step)", SafetyCondition.CLIMB_RATE),
    Condition("descent_rate", "descent rate <= limit (every step)",
              SafetyCondition.DESCENT_RATE),
    Condition("tilt", "tilt <= limit (every step)", SafetyCondition.TILT),
    Condition("fence", "inside the fence (every sample)", None),
    Condition("completed", "flight ran to its end (no singularity, finite states)", None),
)
CONDITION_NAMES = tuple(c.name for c in CONDITIONS)

_KINEMATIC = {"horizontal_speed": "horizontal_speed_max_m_s", "climb_rate": "climb_rate_max_m_s",
              "descent_rate": "descent_rate_max_m_s", "tilt": "tilt_max_deg"}


# -- what a run needs ---------------------------------------------------------------------
@dataclass(frozen=True)
class MonteCarloSpread:
    """The distribution of the per-run inputs.

    Attributes
    ----------
    wind_mean_m_s : tuple of 3 floats
        Mean steady wind, ENU m/s (the air's velocity).
    wind_std_m_s : float
        Standard deviation of the east and north steady-wind components, m/s (the vertical
        one is not spread).
    gust_std_m_s : float
        Gust standard deviation per axis, m/s (each run draws its own gust history).
    gust_time_constant_s : float
        Gust correlation time, s.
    payload_mass_kg, payload_mass_std_kg : float
        Mean and standard deviation of the payload mass, kg.
    drag_n_s_m, drag_quadratic_n_s2_m2 : float
        Nominal body-drag coefficients c1 (N s/m) and c2 (N s^2/m^2).
    drag_rel_std : float
        Relative standard deviation of the factor scaling both drag coefficients.
    settle_s : float
        Hold at the goal after the plan's last arrival, s.
    """

    wind_mean_m_s: tuple[float, float, float]
    wind_std_m_s: float
    gust_std_m_s: float
    gust_time_constant_s: float
    payload_mass_kg: float
    payload_mass_std_kg: float
    drag_n_s_m: float
    drag_quadratic_n_s2_m2: float
    drag_rel_std: float
    settle_s: float = DEFAULT_SETTLE_S

    def __post_init__(self) -> None:
        mean = tuple(float(v) for v in np.ravel(self.wind_mean_m_s))
        if len(mean) != 3 or not all(math.isfinite(v) for v in mean):
            raise MonteCarloError(f"wind mean must be 3 finite numbers (E,N,U m/s), got "
                                  f"{self.wind_mean_m_s!r}")
        object.__setattr__(self, "wind_mean_m_s", mean)
        for name in ("wind_std_m_s", "gust_std_m_s", "payload_mass_kg", "payload_mass_std_kg",
                     "drag_n_s_m", "drag_quadratic_n_s2_m2", "drag_rel_std", "settle_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0.0):
                raise MonteCarloError(f"{name} must be finite and >= 0, got {v!r}")
            object.__setattr__(self, name, v)
        if not (math.isfinite(self.gust_time_constant_s) and self.gust_time_constant_s > 0):
            raise MonteCarloError(f"gust_time_constant_s must be > 0, got "
                                  f"{self.gust_time_constant_s!r}")
        if (self.drag_n_s_m == 0 and self.drag_quadratic_n_s2_m2 == 0
                and (self.wind_std_m_s > 0 or self.gust_std_m_s > 0 or any(mean))):
            raise MonteCarloError("the wind acts through the body drag: give a drag "
                                  "coefficient > 0 (--drag-n-s-m)")

    @classmethod
    def for_mission(cls, mission, **overrides: Any) -> MonteCarloSpread:
        """The defaults for ``mission``, with non-None ``overrides`` (field names).

        Wind mean, gusts and drag come from the mission's ``[environment]``; a drag-free
        mission gets the project's estimated coefficients of the paper's vehicle
        (:data:`~qpsfly.dynamics.plant.ESTIMATED_LINEAR_DRAG_N_S_M`, ``..._QUADRATIC_...``),
        since the wind acts only through the drag. A calm mission's gusts default to 0.
        Spreads: :data:`DEFAULT_WIND_STD_M_S`, :data:`DEFAULT_PAYLOAD_MASS_STD_FRACTION`
        of the payload mass, :data:`DEFAULT_DRAG_REL_STD`.
        """
        env = mission.environment
        c1, c2 = env.drag_n_s_m, env.drag_quadratic_n_s2_m2
        if not env.has_drag:
            c1, c2 = ESTIMATED_LINEAR_DRAG_N_S_M, ESTIMATED_QUADRATIC_DRAG_N_S2_M2
        kw = {
            "wind_mean_m_s": env.wind_m_s,
            "wind_std_m_s": DEFAULT_WIND_STD_M_S,
            "gust_std_m_s": env.gust_std_m_s,
            "gust_time_constant_s": env.gust_time_constant_s,
            "payload_mass_kg": mission.payload.mass_kg,
            "payload_mass_std_kg": DEFAULT_PAYLOAD_MASS_STD_FRACTION * mission.payload.mass_kg,
            "drag_n_s_m": c1,
            "drag_quadratic_n_s2_m2": c2,
            "drag_rel_std": DEFAULT_DRAG_REL_STD,
        }
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: (list(getattr(self, f.name)) if f.name == "wind_mean_m_s"
                         else getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class Terrain:
    """The DSM M of the mission's map, what the runs and their logs need of it.

    Attributes
    ----------
    elevation : ndarray (ny, nx) float32
        M, m AMSL, indexed ``[j - j0, i - i0]``.
    i0, j0 : int
    resolution : float
        D, m.
    """

    elevation: np.ndarray
    i0: int
    j0: int
    resolution: float

    @classmethod
    def of(cls, elevation_map) -> Terrain:
        return cls(np.asarray(elevation_map.elevation, dtype=np.float32), int(elevation_map.i0),
                   int(elevation_map.j0), float(elevation_map.resolution))

    def boxes(self) -> TerrainBoxes:
        """The DSM cell boxes in the mission's frame (``qpsfly check``'s terrain)."""
        return TerrainBoxes(np.asarray(self.elevation, dtype=float), self.i0, self.j0,
                            self.resolution, "mission map")

    def digest(self) -> str:
        h = hashlib.sha256(np.ascontiguousarray(self.elevation, dtype="<f4").tobytes())
        h.update(f"{self.i0},{self.j0},{self.resolution!r}".encode())
        return h.hexdigest()


@dataclass(frozen=True)
class MonteCarloSetup:
    """Everything a worker needs to fly any run (picklable; shipped once per worker).

    Attributes
    ----------
    plan : Plan
        The plan flown (its reference, from t = 0).
    vehicle, payload : QuadcopterParams, PayloadParams
        The mission's parts (the payload mass is replaced by each run's draw).
    inertia_override : tuple of 3 floats or None
        The mission's ``composite_inertia_override``.
    rotor_speed_max_rad_s, delta_m, epsilon_m : float
        s_max, delta and epsilon of ``[safety]``.
    kinematic : KinematicLimits or None
        The mission's ``[limits]`` (None: none configured).
    max_altitude_agl_m : float or None
    fence : LocalFence or None
        The mission's fence in local ENU (None: no fence).
    terrain : Terrain or None
        None: clearance and altitude AGL are not measured.
    control_law : str
    rate_hz, disturbance_observer_rad_s : float
    spread : MonteCarloSpread
    seed : int
    mission_hash : str
        Digest of what the runs depend on (mission, plan, map, spread; 16 hex digits).
    """

    plan: Plan
    vehicle: QuadcopterParams
    payload: PayloadParams
    inertia_override: tuple[float, float, float] | None
    rotor_speed_max_rad_s: float
    delta_m: float
    epsilon_m: float
    kinematic: KinematicLimits | None
    max_altitude_agl_m: float | None
    fence: LocalFence | None
    terrain: Terrain | None
    control_law: str
    rate_hz: float
    disturbance_observer_rad_s: float
    spread: MonteCarloSpread
    seed: int
    mission_hash: str

    @property
    def key(self) -> str:
        """What a finished run is filed under: mission hash, seed and package version."""
        return f"{self.mission_hash}-seed{self.seed}-v{__version__}"

    def status(self, condition: str) -> ConditionStatus:
        """Whether ``condition`` is measured, not configured or not measured."""
        if condition in ("clearance", "altitude_agl") and self.terrain is None:
            if condition == "altitude_agl" and self.max_altitude_agl_m is None:
                return ConditionStatus.NOT_CONFIGURED
            return ConditionStatus.NOT_MEASURED
        if condition == "altitude_agl" and self.max_altitude_agl_m is None:
            return ConditionStatus.NOT_CONFIGURED
        if condition in _KINEMATIC and (self.kinematic is None or getattr(
                self.kinematic, _KINEMATIC[condition]) is None):
            return ConditionStatus.NOT_CONFIGURED
        if condition == "fence" and (self.fence is None or self.fence.is_empty):
            return ConditionStatus.NOT_CONFIGURED
        return ConditionStatus.MEASURED

    def params_for(self, payload_mass_kg: float) -> QPSParams:
        """The composite vehicle with the payload mass of one run."""
        payload = dataclasses.replace(self.payload, mass_kg=float(payload_mass_kg))
        return QPSParams.compose(self.vehicle, payload, inertia_override=self.inertia_override)

    @property
    def limits(self) -> SafetyLimits:
        """What the kernel's monitor checks at every step: s_max, delta, the ``[limits]``."""
        return SafetyLimits(self.rotor_speed_max_rad_s, self.delta_m, kinematic=self.kinematic)


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def build_setup(mission, plan: Plan, elevation_map, spread: MonteCarloSpread,
                seed: int) -> MonteCarloSetup:
    """The setup of a Monte Carlo of ``plan`` (planned for ``mission``) over its map.

    Raises
    ------
    MonteCarloError
        The plan or the map has another origin than the mission, or the seed is negative.
    """
    seed = int(seed)
    if seed < 0:
        raise MonteCarloError(f"--seed must be >= 0, got {seed}")
    if _origin_key(plan.origin) != _origin_key(mission.origin):
        raise MonteCarloError(f"the plan's origin {plan.origin.as_tuple()} is not the "
                              f"mission's {mission.origin.as_tuple()}: a plan of another "
                              "mission")
    terrain = None
    if elevation_map is not None:
        origin = (elevation_map.meta or {}).get("origin")
        try:
            map_origin = GeoPoint(*(float(v) for v in origin))
        except (TypeError, ValueError, QpsflyError):
            raise MonteCarloError("the map's meta has no origin [lat, lon, alt]") from None
        if _origin_key(map_origin) != _origin_key(mission.origin):
            raise MonteCarloError(f"the map's origin {map_origin.as_tuple()} is not the "
                                  f"mission's {mission.origin.as_tuple()}")
        terrain = Terrain.of(elevation_map)
    fence = LocalFence.from_fence(mission.fence.fence(), mission.frame)
    mission_doc = mission.to_dict()
    mission_doc.pop("source", None)
    plan_doc = plan.to_dict()
    plan_doc.pop("timings", None)  # wall times of the planner
    digest = hashlib.sha256(_canonical({
        "mission": mission_doc, "plan": plan_doc,
        "map": terrain.digest() if terrain is not None else None,
        "spread": spread.to_dict(), "block_s": BLOCK_S,
    }).encode()).hexdigest()[:16]
    return MonteCarloSetup(
        plan=plan,
        vehicle=mission.vehicle.params(mission.safety.rotor_speed_max_rad_s),
        payload=mission.payload.params(),
        inertia_override=mission.payload.composite_inertia_override,
        rotor_speed_max_rad_s=mission.safety.rotor_speed_max_rad_s,
        delta_m=mission.safety.delta_m,
        epsilon_m=mission.safety.epsilon_m,
        kinematic=mission.limits.kinematic() if mission.limits.configured else None,
        max_altitude_agl_m=mission.planner.max_altitude_agl_m,
        fence=None if fence.is_empty else fence,
        terrain=terrain,
        control_law=ControlLaw(mission.timing.control_law).value,
        rate_hz=float(mission.timing.rate_hz),
        disturbance_observer_rad_s=float(mission.timing.disturbance_observer_rad_s),
        spread=spread,
        seed=seed,
        mission_hash=digest,
    )


def _origin_key(p: GeoPoint) -> tuple[float, float, float]:
    return (round(p.lat_deg, 9), round(p.lon_deg, 9), round(p.alt_m, 6))


# -- one run ------------------------------------------------------------------------------
def run_seed_sequence(seed: int, index: int) -> np.random.SeedSequence:
    """``SeedSequence(seed).spawn(N)[index]`` for any N > index, built by index."""
    return np.random.SeedSequence(int(seed), spawn_key=(int(index),))


@dataclass(frozen=True)
class RunInputs:
    """What one run drew.

    Attributes
    ----------
    index : int
        The run's seed index i.
    wind_m_s : tuple of 3 floats
        Steady wind, ENU m/s.
    gust_std_m_s, gust_time_constant_s : float
    payload_mass_kg : float
    drag_n_s_m, drag_quadratic_n_s2_m2 : float
    """

    index: int
    wind_m_s: tuple[float, float, float]
    gust_std_m_s: float
    gust_time_constant_s: float
    payload_mass_kg: float
    drag_n_s_m: float
    drag_quadratic_n_s2_m2: float


def _generators(seed: int, index: int) -> tuple[np.random.Generator, np.random.Generator]:
    inputs, gusts = run_seed_sequence(seed, index).spawn(2)
    return np.random.default_rng(inputs), np.random.default_rng(gusts)


def draw_inputs(setup: MonteCarloSetup, index: int,
                rng: np.random.Generator | None = None) -> RunInputs:
    """The inputs of run ``index`` (from its own generator unless ``rng`` is given)."""
    if rng is None:
        rng, _ = _generators(setup.seed, index)
    s = setup.spread
    z = rng.standard_normal(4)  # always four draws: the stream does not depend on the spread
    wind = (s.wind_mean_m_s[0] + s.wind_std_m_s * z[0],
            s.wind_mean_m_s[1] + s.wind_std_m_s * z[1], s.wind_mean_m_s[2])
    mass = max(0.0, s.payload_mass_kg + s.payload_mass_std_kg * z[2])
    factor = max(0.0, 1.0 + s.drag_rel_std * z[3])
    return RunInputs(int(index), tuple(float(w) for w in wind), s.gust_std_m_s,
                     s.gust_time_constant_s, float(mass), s.drag_n_s_m * factor,
                     s.drag_quadratic_n_s2_m2 * factor)


@dataclass(frozen=True)
class Flight:
    """One flown run: its inputs, 20 ms samples and what the monitor saw.

    Attributes
    ----------
    inputs : RunInputs
    params : QPSParams
        The vehicle flown (the drawn payload mass).
    t_ns : ndarray (n,) int64
        Sample times (start of each block), ns of sim time from the plan's t = 0.
    position_m, velocity_m_s, euler_rad, omega_rad_s : ndarray (n, 3)
    thrust_n : ndarray (n,)
    reference : ndarray (n, 5, 3)
    rotor_speed_rad_s, rotor_command_rad_s : ndarray (n, 4)
    wind_m_s : ndarray (n, 3)
        The air's velocity held over each block.
    block_end_ns : ndarray (m,) int64
        End of each block, ns (m = n blocks; a run that stops early has one sample more,
        at its stop).
    block_extrema : ndarray (m, 3)
        Max / min commanded rotor speed (rad/s), max tracking error (m) of each block.
    violations : tuple of (t_ns, kind, value, limit)
        The first violation of each kind in each block.
    maxima : dict
        Every-step extrema over the flight: ``max_rotor_speed_rad_s``,
        ``min_rotor_speed_rad_s``, ``max_tracking_error_m``, ``max_horizontal_speed_m_s``,
        ``max_climb_rate_m_s``, ``max_descent_rate_m_s``, ``max_tilt_deg``.
    status : ExitStatus
    wall_s : float
        Wall time of the flight, s (not part of the physics).
    """

    inputs: RunInputs
    params: QPSParams
    t_ns: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    euler_rad: np.ndarray
    omega_rad_s: np.ndarray
    thrust_n: np.ndarray
    reference: np.ndarray
    rotor_speed_rad_s: np.ndarray
    rotor_command_rad_s: np.ndarray
    wind_m_s: np.ndarray
    block_end_ns: np.ndarray
    block_extrema: np.ndarray
    violations: tuple
    maxima: dict
    status: ExitStatus
    wall_s: float


def fly_run(setup: MonteCarloSetup, index: int, *, step_each_block: bool = False) -> Flight:
    """Fly run ``index``: the plan's reference from hover at its start, then the settle.

    A gusty run is stepped block by block (the wind changes between blocks); a steady one
    in one kernel call that keeps every block's extrema and first violations, which gives
    the same flight (``step_each_block`` steps it block by block anyway).
    """
    t_wall = time.perf_counter()
    rng_inputs, rng_gusts = _generators(setup.seed, index)
    inputs = draw_inputs(setup, index, rng_inputs)
    params = setup.params_for(inputs.payload_mass_kg)
    plant = PlantOptions(linear_drag_n_s_m=inputs.drag_n_s_m,
                         quadratic_drag_n_s2_m2=inputs.drag_quadratic_n_s2_m2,
                         wind_m_s=inputs.wind_m_s)
    plan = setup.plan
    sim = Simulator(params, rate_hz=setup.rate_hz, law=ControlLaw(setup.control_law),
                    plant=plant, limits=setup.limits,
                    initial_state=VehicleState.at_rest(plan.positions_enu[0], params),
                    t_start_s=0.0, armed=True,
                    disturbance_observer_rad_s=setup.disturbance_observer_rad_s)
    sim.set_reference(plan.reference())
    gusts = None
    wind_model = WindModel(inputs.wind_m_s, inputs.gust_std_m_s, inputs.gust_time_constant_s,
                           update_period_ns=round(BLOCK_S * 1e9))
    if inputs.gust_std_m_s > 0:
        gusts = Gusts(wind_model, rng_gusts)
    steps = max(1, round(BLOCK_S * setup.rate_hz))
    t_end_ns = round((plan.total_time_s + setup.spread.settle_s) * 1e9)
    n_blocks = -(-t_end_ns // (steps * sim.dt_ns))
    cols: dict[str, list] = {k: [] for k in ("t", "pos", "vel", "eul", "omg", "thr", "ref",
                                               "rot", "cmd", "wind", "end", "ext")}
    violations = []
    hi = {"hs": 0.0, "cl": 0.0, "de": 0.0, "tilt": 0.0, "rmax": -math.inf, "rmin": math.inf,
          "err": -math.inf}
    status = ExitStatus.COMPLETED

    def take(block, wind: np.ndarray, t0_ns: int) -> None:
        n = len(block.t_s)
        cols["t"].append(np.rint(block.t_s * 1e9).astype(np.int64))
        cols["pos"].append(block.position_m)
        cols["vel"].append(block.velocity_m_s)
        cols["eul"].append(block.euler_rad)
        cols["omg"].append(block.omega_body_rad_s)
        cols["thr"].append(block.thrust_n)
        cols["ref"].append(block.reference)
        cols["rot"].append(block.rotor_speed_rad_s)
        cols["cmd"].append(block.rotor_command_rad_s)
        cols["wind"].append(np.repeat(wind[None, :], n, axis=0))
        ext = block.stride_extrema
        if ext is None:
            ext = np.array([[block.max_rotor_speed_rad_s, block.min_rotor_speed_rad_s,
                             block.max_tracking_error_m]])
        ends = t0_ns + steps * sim.dt_ns * np.arange(1, len(ext) + 1, dtype=np.int64)
        cols["end"].append(np.minimum(ends, sim.t_ns))
        cols["ext"].append(ext)
        for v in block.violations:
            violations.append((round(v.time_s * 1e9), ViolationKind(v.kind).value,
                               float(v.value), float(v.limit)))
        if math.isfinite(block.max_rotor_speed_rad_s):
            hi["rmax"] = max(hi["rmax"], block.max_rotor_speed_rad_s)
            hi["rmin"] = min(hi["rmin"], block.min_rotor_speed_rad_s)
            hi["err"] = max(hi["err"], block.max_tracking_error_m)
            hi["hs"] = max(hi["hs"], block.max_horizontal_speed_m_s)
            hi["cl"] = max(hi["cl"], block.max_climb_rate_m_s)
            hi["de"] = max(hi["de"], block.max_descent_rate_m_s)
            hi["tilt"] = max(hi["tilt"], block.max_tilt_deg)

    if gusts is None and not step_each_block:
        # a steady wind: one kernel call per block, each block's extrema and first
        # violations kept (Simulator.extrema_per_stride), as if stepped block by block
        sim.extrema_per_stride = True
        block = sim.advance(n_blocks * steps, record_stride=steps)
        take(block, np.asarray(inputs.wind_m_s, dtype=float), 0)
        status = block.status
    else:
        for _ in range(n_blocks):
            t0_ns = sim.t_ns
            wind = np.asarray(inputs.wind_m_s, dtype=float)
            if gusts is not None:
                wind = gusts.at(t0_ns)
                sim.set_wind(wind)
            block = sim.advance(steps, record_stride=steps)
            take(block, wind, t0_ns)
            if block.status is not ExitStatus.COMPLETED:
                status = block.status
                break

    def cat(name: str, shape: tuple[int, ...]) -> np.ndarray:
        return np.concatenate(cols[name]) if cols[name] else np.zeros((0, *shape))

    maxima = {
        "max_rotor_speed_rad_s": _finite_or_nan(hi["rmax"]),
        "min_rotor_speed_rad_s": _finite_or_nan(hi["rmin"]),
        "max_tracking_error_m": _finite_or_nan(hi["err"]),
        "max_horizontal_speed_m_s": hi["hs"], "max_climb_rate_m_s": hi["cl"],
        "max_descent_rate_m_s": hi["de"], "max_tilt_deg": hi["tilt"],
    }
    return Flight(
        inputs=inputs, params=params,
        t_ns=cat("t", ()).astype(np.int64), position_m=cat("pos", (3,)),
        velocity_m_s=cat("vel", (3,)), euler_rad=cat("eul", (3,)), omega_rad_s=cat("omg", (3,)),
        thrust_n=cat("thr", ()), reference=cat("ref", (5, 3)), rotor_speed_rad_s=cat("rot", (4,)),
        rotor_command_rad_s=cat("cmd", (4,)), wind_m_s=cat("wind", (3,)),
        block_end_ns=cat("end", ()).astype(np.int64), block_extrema=cat("ext", (3,)),
        violations=tuple(violations), maxima=maxima, status=status,
        wall_s=time.perf_counter() - t_wall,
    )


def _finite_or_nan(v: float) -> float:
    return float(v) if math.isfinite(v) else math.nan


# -- the record of a run ------------------------------------------------------------------
#: Parquet columns of a run record, (name, type) with type int64 | float64 | bool | string;
#: ``<condition>_pass`` is null where the condition is not configured or not measured.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("seed_index", "int64"), ("seed", "int64"), ("mission_hash", "string"),
    ("qpsfly_version", "string"),
    ("wind_east_m_s", "float64"), ("wind_north_m_s", "float64"), ("wind_up_m_s", "float64"),
    ("gust_std_m_s", "float64"), ("gust_time_constant_s", "float64"),
    ("payload_mass_kg", "float64"), ("drag_n_s_m", "float64"),
    ("drag_quadratic_n_s2_m2", "float64"),
    ("status", "string"), ("flown_s", "float64"), ("n_samples", "int64"),
    ("n_violations", "int64"),
    ("max_rotor_speed_rad_s", "float64"), ("min_rotor_speed_rad_s", "float64"),
    ("max_tracking_error_m", "float64"), ("min_clearance_m", "float64"),
    ("max_altitude_agl_m", "float64"), ("max_horizontal_speed_m_s", "float64"),
    ("max_climb_rate_m_s", "float64"), ("max_descent_rate_m_s", "float64"),
    ("max_tilt_deg", "float64"), ("samples_outside_fence", "int64"),
    *((f"{c.name}_margin", "float64") for c in CONDITIONS),
    *((f"{c.name}_pass", "bool") for c in CONDITIONS),
    ("worst_violation", "float64"), ("passed", "bool"),
    ("run_wall_s", "float64"), ("task_wall_s", "float64"),
)
#: Columns that depend on the machine, not on (seed, index): left out of comparisons.
WALL_COLUMNS = ("run_wall_s", "task_wall_s")


@dataclass(frozen=True)
class RunRecord:
    """One run's row (:data:`COLUMNS`), as a mapping of column name to value.

    ``margins`` are normalised, negative = violated (NaN: not measured or not configured,
    or a fence kept); ``passes`` are True / False / None (not measured or not configured).
    """

    values: dict

    @property
    def index(self) -> int:
        return int(self.values["seed_index"])

    @property
    def worst_violation(self) -> float:
        return float(self.values["worst_violation"])

    def passes(self) -> dict[str, bool | None]:
        return {c.name: self.values[f"{c.name}_pass"] for c in CONDITIONS}


def _margin_upper(value: float, limit: float) -> float:
    return (limit - value) / limit if math.isfinite(value) else -math.inf


def record_of(setup: MonteCarloSetup, flight: Flight, task_wall_s: float = math.nan
              ) -> RunRecord:
    """The row of one flown run: inputs drawn, maxima, normalised margins, pass/fail."""
    inp, mx = flight.inputs, flight.maxima
    margins: dict[str, float] = dict.fromkeys(CONDITION_NAMES, math.nan)
    smax = setup.rotor_speed_max_rad_s
    margins["rotor_speed"] = min(_margin_upper(mx["max_rotor_speed_rad_s"], smax),
                                 (mx["min_rotor_speed_rad_s"] / smax
                                  if math.isfinite(mx["min_rotor_speed_rad_s"]) else -math.inf))
    margins["tracking_error"] = _margin_upper(mx["max_tracking_error_m"], setup.delta_m)
    min_clearance = max_agl = math.nan
    pts = flight.position_m
    finite = np.isfinite(pts).all(axis=1) if len(pts) else np.zeros(0, bool)
    if setup.terrain is not None and len(pts):
        boxes = setup.terrain.boxes()
        eps = setup.epsilon_m
        radius = max(2.0 * eps, eps + 2.0 * boxes.resolution_m)
        dist, on_map = boxes.clearance(pts[finite], radius)
        min_clearance = float(dist.min()) if dist.size else math.nan
        scale = eps if eps > 0 else 1.0
        off = (not on_map.all()) or not finite.all()
        margins["clearance"] = (-math.inf if off or not dist.size
                                else (min_clearance - eps) / scale)
        if eps == 0 and not off and dist.size and min_clearance <= 0:
            margins["clearance"] = -1.0  # touching the DSM violates "clearance > 0"
        agl = pts[finite, 2] - boxes.elevation_under(pts[finite])
        max_agl = float(np.nanmax(agl)) if np.isfinite(agl).any() else math.nan
        if setup.max_altitude_agl_m is not None:
            margins["altitude_agl"] = (-math.inf if not np.isfinite(agl).all() or not agl.size
                                       else _margin_upper(max_agl, setup.max_altitude_agl_m))
    if setup.kinematic is not None:
        for cond, field_name in _KINEMATIC.items():
            limit = getattr(setup.kinematic, field_name)
            if limit is not None:
                margins[cond] = _margin_upper(mx[_flown_key(cond)], limit)
    outside = 0
    if setup.fence is not None and len(pts):
        inside = setup.fence.inside(pts)
        outside = int((~inside).sum())
        margins["fence"] = -outside / len(pts) if outside else math.nan
    completed = flight.status is ExitStatus.COMPLETED
    margins["completed"] = math.nan if completed else -math.inf
    passes: dict[str, bool | None] = {}
    for c in CONDITIONS:
        if setup.status(c.name) is not ConditionStatus.MEASURED:
            passes[c.name] = None
            margins[c.name] = math.nan
        elif c.name == "fence":
            passes[c.name] = outside == 0
        elif c.name == "completed":
            passes[c.name] = completed
        elif c.name == "clearance":
            passes[c.name] = bool(margins[c.name] > 0)  # strictly more than epsilon
        else:
            passes[c.name] = bool(margins[c.name] >= 0)
    measured = [m for m in margins.values() if not math.isnan(m)]
    worst = max((-m for m in measured), default=math.nan)
    values = {
        "seed_index": inp.index, "seed": setup.seed, "mission_hash": setup.mission_hash,
        "qpsfly_version": __version__,
        "wind_east_m_s": inp.wind_m_s[0], "wind_north_m_s": inp.wind_m_s[1],
        "wind_up_m_s": inp.wind_m_s[2], "gust_std_m_s": inp.gust_std_m_s,
        "gust_time_constant_s": inp.gust_time_constant_s,
        "payload_mass_kg": inp.payload_mass_kg, "drag_n_s_m": inp.drag_n_s_m,
        "drag_quadratic_n_s2_m2": inp.drag_quadratic_n_s2_m2,
        "status": flight.status.value,
        "flown_s": float(flight.block_end_ns[-1]) / 1e9 if len(flight.block_end_ns) else 0.0,
        "n_samples": len(flight.t_ns), "n_violations": len(flight.violations),
        **{k: float(v) for k, v in mx.items()},
        "min_clearance_m": min_clearance, "max_altitude_agl_m": max_agl,
        "samples_outside_fence": outside,
        **{f"{k}_margin": float(v) for k, v in margins.items()},
        **{f"{k}_pass": v for k, v in passes.items()},
        "worst_violation": worst,
        "passed": all(v is not False for v in passes.values()),
        "run_wall_s": flight.wall_s, "task_wall_s": float(task_wall_s),
    }
    return RunRecord(values)


def _flown_key(condition: str) -> str:
    return {"horizontal_speed": "max_horizontal_speed_m_s", "climb_rate": "max_climb_rate_m_s",
            "descent_rate": "max_descent_rate_m_s", "tilt": "max_tilt_deg"}[condition]


def fly_chunk(setup: MonteCarloSetup, indices: Sequence[int]) -> list[dict]:
    """Fly the runs ``indices`` one after the other; their rows, each with the chunk's wall
    time in ``task_wall_s`` (the unit of work a Dask task does)."""
    t0 = time.perf_counter()
    records = [record_of(setup, fly_run(setup, int(i))) for i in indices]
    wall = time.perf_counter() - t0
    out = []
    for r in records:
        values = dict(r.values)
        values["task_wall_s"] = wall
        out.append(values)
    return out


def worst_indices(rows: Sequence[dict], k: int) -> list[int]:
    """Seed indices of the ``k`` runs with the largest worst normalised violation (ties: the
    lower index first); runs without a measured margin come last."""
    def score(r: dict) -> tuple[float, int]:
        w = r.get("worst_violation")
        w = -math.inf if w is None or math.isnan(w) else float(w)
        return (-w, int(r["seed_index"]))

    return [int(r["seed_index"]) for r in sorted(rows, key=score)[:max(0, int(k))]]


# -- the summary --------------------------------------------------------------------------
@dataclass(frozen=True)
class ConditionSummary:
    """One condition over the runs.

    Attributes
    ----------
    condition : Condition
    status : ConditionStatus
    failures, runs : int
        Runs that broke it, runs that measured it (0 and 0 unless measured).
    fraction, low, high : float
        failures / runs and its Wilson 95 % interval (nan unless measured).
    worst_margin : float
        The smallest normalised margin over the runs (nan unless measured; -inf when a run
        broke the condition without bound: it did not complete, or its state went
        non-finite). ``summary.json`` writes nan as null and -inf as the string "-inf".
    """

    condition: Condition
    status: ConditionStatus
    failures: int
    runs: int
    fraction: float
    low: float
    high: float
    worst_margin: float


@dataclass(frozen=True)
class MonteCarloSummary:
    """Every condition over ``runs`` runs, and the runs that broke any."""

    runs: int
    conditions: tuple[ConditionSummary, ...]
    any_failure: ConditionSummary

    def format_table(self) -> str:
        head = ("condition", "status", "failed", "fraction", "95% Wilson", "worst margin")
        body = []
        for s in (*self.conditions, self.any_failure):
            if s.status is ConditionStatus.MEASURED:
                body.append((s.condition.name, s.status.value, f"{s.failures}/{s.runs}",
                             f"{s.fraction:.3f}", f"[{s.low:.3f}, {s.high:.3f}]",
                             "-" if math.isnan(s.worst_margin) else f"{s.worst_margin:+.3f}"))
            else:
                body.append((s.condition.name, s.status.value, "-", "-", "-", "-"))
        widths = [max(len(r[i]) for r in (head, *body)) for i in range(len(head))]
        return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()
                         for r in (head, *body))

    def to_dict(self) -> dict:
        def one(s: ConditionSummary) -> dict:
            def num(v: float) -> float | str | None:
                # JSON has no nan or inf: null is "not measured", "-inf" an unbounded break
                if math.isnan(v):
                    return None
                return v if math.isfinite(v) else ("-inf" if v < 0 else "inf")
            return {"condition": s.condition.name, "asserts": s.condition.label,
                    "status": s.status.value, "failures": s.failures, "runs": s.runs,
                    "fraction": num(s.fraction), "wilson_95": [num(s.low), num(s.high)],
                    "worst_margin": num(s.worst_margin)}
        return {"runs": self.runs, "conditions": [one(s) for s in self.conditions],
                "any": one(self.any_failure)}


ANY_CONDITION = Condition("any", "every measured condition held", None)


def summarise(setup: MonteCarloSetup, rows: Sequence[dict]) -> MonteCarloSummary:
    """Failure fractions with Wilson 95 % intervals, per condition and for any condition."""
    out = []
    n = len(rows)
    for c in CONDITIONS:
        status = setup.status(c.name)
        if status is not ConditionStatus.MEASURED:
            out.append(ConditionSummary(c, status, 0, 0, math.nan, math.nan, math.nan,
                                        math.nan))
            continue
        flags = [r[f"{c.name}_pass"] for r in rows]
        measured = [f for f in flags if f is not None]
        k = sum(1 for f in measured if f is False)
        lo, hi = wilson_interval(k, len(measured))
        margins = [r[f"{c.name}_margin"] for r in rows
                   if r[f"{c.name}_margin"] is not None and not math.isnan(r[f"{c.name}_margin"])]
        out.append(ConditionSummary(c, status, k, len(measured),
                                    k / len(measured) if measured else math.nan, lo, hi,
                                    min(margins) if margins else math.nan))
    k = sum(1 for r in rows if not r["passed"])
    lo, hi = wilson_interval(k, n)
    worst = [r["worst_violation"] for r in rows
             if r["worst_violation"] is not None and not math.isnan(r["worst_violation"])]
    any_failure = ConditionSummary(ANY_CONDITION, ConditionStatus.MEASURED, k, n,
                                   k / n if n else math.nan, lo, hi,
                                   -max(worst) if worst else math.nan)
    return MonteCarloSummary(n, tuple(out), any_failure)


# -- a run as a flight log ----------------------------------------------------------------
def write_run_log(setup: MonteCarloSetup, flight: Flight, path: str | Path, *, mission,
                  elevation_map=None) -> Path:
    """Write one flown run as a qpsfly MCAP log that ``qpsfly check LOG`` judges.

    The log holds what a SITL flight's log holds for the checks: the per-sample topics
    and every block's /safety/extrema, each monitor report in /safety/violations, the
    plan as /mission/plan (waypoint seqs = waypoint indices), ``mission_start`` at t = 0,
    ``waypoint_reached`` when the vehicle is first within delta of a waypoint at or after
    its planned arrival, ``mission_complete`` at the last sample, the DSM as
    /terrain/grid, the fence as /mission/fence, and the limits in the metadata
    (``limits`` and ``run.limits``, like the SITL); ``run.montecarlo`` records the seed,
    the index and the drawn inputs.
    """
    from qpsfly.telemetry import FlightLog
    from qpsfly.telemetry.records import mission_plan_record

    path = Path(path)
    plan = setup.plan
    sample_period = BLOCK_S
    limits: dict[str, Any] = {
        "rotor_speed_max_rad_s": setup.rotor_speed_max_rad_s,
        "tracking_error_max_m": setup.delta_m,
        "epsilon_m": setup.epsilon_m,
        "sample_period_s": sample_period,
    }
    if setup.kinematic is not None:
        limits.update({k: v for k, v in vars(setup.kinematic).items() if v is not None})
    inp = flight.inputs
    mission_doc = mission.to_dict()
    mission_doc["origin"] = list(mission.origin.as_tuple())
    metadata = {
        "mission": mission_doc,
        "parameters": flight.params.to_dict(),
        "limits": limits,
        "run": {
            "limits": limits,
            "qpsfly_version": __version__,
            "seed": setup.seed,
            "command": "qpsfly montecarlo",
            "control_law": setup.control_law,
            "disturbance_observer_rad_s": setup.disturbance_observer_rad_s,
            "rate_hz": setup.rate_hz,
            "montecarlo": {"seed": setup.seed, "seed_index": inp.index,
                           "mission_hash": setup.mission_hash,
                           "inputs": dataclasses.asdict(inp),
                           "spread": setup.spread.to_dict(), "status": flight.status.value},
        },
    }
    with FlightLog(path, metadata=metadata, frame=mission.frame) as log:
        if elevation_map is not None:
            log.terrain_grid(0, elevation_map)
        if setup.fence is not None:
            log.fence(0, setup.fence.to_payload())
        seqs = list(range(plan.n_waypoints))
        log.plan(0, mission_plan_record(
            seqs, plan.positions_enu, plan.arrival_times_s, plan.durations_s,
            {"params": flight.params.to_dict(), "law": setup.control_law,
             "delta_m": setup.delta_m}, 0))
        log.event(0, "mission_start", seq=0)
        t = flight.t_ns
        for k in range(1, plan.n_waypoints):
            t_k = round(plan.arrival_times_s[k] * 1e9)
            dist = np.linalg.norm(flight.position_m - plan.positions_enu[k], axis=1)
            hit = np.nonzero((t >= t_k) & (dist <= setup.delta_m))[0]
            nxt = (round(plan.arrival_times_s[k + 1] * 1e9) if k + 1 < plan.n_waypoints
                   else np.iinfo(np.int64).max)
            if hit.size and t[hit[0]] < nxt:
                log.event(int(t[hit[0]]), "waypoint_reached", seq=k)
        for t_ns, kind, value, limit in flight.violations:
            log.violation(int(t_ns), kind, value, limit)
        if len(t):
            ext = flight.block_extrema
            log.block_extrema(flight.block_end_ns, max_rotor_speed_rad_s=ext[:, 0],
                              min_rotor_speed_rad_s=ext[:, 1], max_tracking_error_m=ext[:, 2])
            log.samples(t, position_m=flight.position_m, velocity_m_s=flight.velocity_m_s,
                        euler_rad=flight.euler_rad, omega_rad_s=flight.omega_rad_s,
                        thrust_n=flight.thrust_n, reference=flight.reference,
                        rotor_speed_rad_s=flight.rotor_speed_rad_s,
                        rotor_command_rad_s=flight.rotor_command_rad_s)
            log.event(int(t[-1]), "mission_complete", seq=plan.n_waypoints - 1)
    return path

"""Mission files: TOML -> a validated, typed :class:`Mission` (frozen dataclasses).

Schema (keys are a contract; every key below is optional unless marked *required*)::

    [mission]  name = "..." (required); origin = [lat, lon, alt] (required)
               start = [lat, lon, alt_amsl] (required); goal = [lat, lon, alt_amsl] (required)
    [terrain]  files = ["tile.laz", ...]  # relative to the mission file, or absolute
               synthetic = "ua_campus"    # instead of files: the embedded default
               crs = "EPSG:..."           # override the files' CRS
               resolution = 1.0           # Delta, metres (grid of Eq. F and of the map)
               margin = 60.0              # metres of map kept around start/goal box
    [planner]  weight = 1.1; weighting = "conventional" | "paper"
               simplification = "min_time" | "greedy"   # greedy = the paper's pass
               max_altitude_agl = 120.0   # ceiling above M under each cell
               node_budget = 5_000_000
    [safety]   epsilon = 0.65; delta = 0.35; rotor_speed_max = 400.0
    [timing]   delta_t = 0.05; initial_guess_s = 1.0
               control_law = "snap_feedforward" | "paper"; rate_hz = 1000
               disturbance_observer_rad_s = 0.0   # > 0: the controller estimates drag/wind
               tracking_reserve_m = 0.0   # test(T) allows delta minus this (room for gusts)
    [vehicle]  mass_kg, arm_length_m, inertia_kg_m2 = [Jx, Jy, Jz], thrust_coeff, drag_coeff,
               gravity   (paper Table 1 by default)
    [payload]  mass_kg, inertia_kg_m2, offset_m, composite_inertia_override = [Jx, Jy, Jz]
               (paper Table 2 by default)
    [environment]  (beyond the paper; the SITL flies in all of it, test(T) in the drag and
                    the steady wind, not the gusts)
               wind_m_s = [e, n, u]       # steady wind: the air's ENU velocity, m/s
               gust_std_m_s = 0.0; gust_time_constant_s = 2.0   # Gauss-Markov gusts
               drag_n_s_m = 0.0           # linear body drag c: F = -c (r' - wind), N s/m

Unknown keys, wrong types and out-of-range values raise :class:`MissionError` with one line
naming the file and the key.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from qpsfly.dynamics.params import PayloadParams, QPSParams, QuadcopterParams
from qpsfly.errors import MissionError, QpsflyError
from qpsfly.frames import GeoPoint, LocalFrame

__all__ = [
    "SYNTHETIC_SITES",
    "EnvironmentSpec",
    "Mission",
    "PlannerSpec",
    "SafetySpec",
    "TerrainSpec",
    "TimingSpec",
    "load_mission",
    "parse_mission",
]

#: Names accepted by ``[terrain] synthetic``.
SYNTHETIC_SITES = ("ua_campus",)
WEIGHTINGS = ("conventional", "paper")
SIMPLIFICATIONS = ("min_time", "greedy")
CONTROL_LAWS = ("snap_feedforward", "paper")


@dataclass(frozen=True)
class TerrainSpec:
    """Where the elevation map comes from. Exactly one of ``files`` / ``synthetic``."""

    files: tuple[Path, ...] = ()
    synthetic: str | None = None
    crs: str | None = None
    resolution_m: float = 1.0
    margin_m: float = 60.0


@dataclass(frozen=True)
class PlannerSpec:
    """Spatial planner settings: f = g + w h (``conventional``) or Algorithm 1 (``paper``)."""

    weight: float = 1.1
    weighting: str = "conventional"
    simplification: str = "min_time"
    max_altitude_agl_m: float | None = None
    node_budget: int = 5_000_000


@dataclass(frozen=True)
class SafetySpec:
    """The paper's safety margins: QPS radius epsilon, tracking bound delta, rotor bound."""

    epsilon_m: float = 0.65
    delta_m: float = 0.35
    rotor_speed_max_rad_s: float = 400.0

    @property
    def clearance_m(self) -> float:
        """r = epsilon + delta, the radius the map is expanded by."""
        return self.epsilon_m + self.delta_m


@dataclass(frozen=True)
class TimingSpec:
    """Temporal planner settings (Algorithm 2) and the simulation used by ``test(T)``."""

    delta_t: float = 0.05
    initial_guess_s: float = 1.0
    control_law: str = "snap_feedforward"
    rate_hz: float = 1000.0
    #: Bandwidth of the controller's disturbance observer, rad/s (0 = off: the paper's).
    disturbance_observer_rad_s: float = 0.0
    #: Part of delta test(T) must leave unused (for what it does not simulate: gusts), m.
    tracking_reserve_m: float = 0.0


@dataclass(frozen=True)
class EnvironmentSpec:
    """The air the vehicle flies in (the SITL's plant; calm and drag-free by default)."""

    wind_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = 0.0
    gust_time_constant_s: float = 2.0
    drag_n_s_m: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"wind_m_s": list(self.wind_m_s), "gust_std_m_s": self.gust_std_m_s,
                "gust_time_constant_s": self.gust_time_constant_s,
                "drag_n_s_m": self.drag_n_s_m}

    def wind_model(self):
        """The :class:`qpsfly.dynamics.wind.WindModel` of this section."""
        from qpsfly.dynamics.wind import WindModel

        return WindModel(self.wind_m_s, self.gust_std_m_s, self.gust_time_constant_s)


@dataclass(frozen=True)
class Mission:
    """A validated mission.

    Attributes
    ----------
    name : str
    source : Path or None
        The file it was read from.
    origin, start, goal : GeoPoint
        Local-frame origin and the transport's endpoints (WGS84, metres AMSL).
    terrain, planner, safety, timing : the sections above.
    qps : QPSParams
        The composite vehicle, with ``rotor_speed_max_rad_s`` from ``[safety]``.
    """

    name: str
    origin: GeoPoint
    start: GeoPoint
    goal: GeoPoint
    terrain: TerrainSpec = field(default_factory=TerrainSpec)
    planner: PlannerSpec = field(default_factory=PlannerSpec)
    safety: SafetySpec = field(default_factory=SafetySpec)
    timing: TimingSpec = field(default_factory=TimingSpec)
    environment: EnvironmentSpec = field(default_factory=EnvironmentSpec)
    qps: QPSParams = field(default_factory=QPSParams.compose)
    source: Path | None = None

    @property
    def frame(self) -> LocalFrame:
        return LocalFrame(self.origin)

    @property
    def start_enu(self):
        """Start in local ENU, shape (3,), metres."""
        return self.frame.to_enu(self.start)

    @property
    def goal_enu(self):
        """Goal in local ENU, shape (3,), metres."""
        return self.frame.to_enu(self.goal)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able summary (for plan.json and log metadata)."""
        return {
            "name": self.name,
            "source": str(self.source) if self.source else None,
            "origin": list(self.origin.as_tuple()),
            "start": list(self.start.as_tuple()),
            "goal": list(self.goal.as_tuple()),
            "terrain": {
                "files": [str(p) for p in self.terrain.files],
                "synthetic": self.terrain.synthetic,
                "crs": self.terrain.crs,
                "resolution": self.terrain.resolution_m,
                "margin": self.terrain.margin_m,
            },
            "planner": {
                "weight": self.planner.weight,
                "weighting": self.planner.weighting,
                "simplification": self.planner.simplification,
                "max_altitude_agl": self.planner.max_altitude_agl_m,
                "node_budget": self.planner.node_budget,
            },
            "safety": {
                "epsilon": self.safety.epsilon_m,
                "delta": self.safety.delta_m,
                "rotor_speed_max": self.safety.rotor_speed_max_rad_s,
            },
            "timing": {
                "delta_t": self.timing.delta_t,
                "initial_guess_s": self.timing.initial_guess_s,
                "control_law": self.timing.control_law,
                "rate_hz": self.timing.rate_hz,
                "disturbance_observer_rad_s": self.timing.disturbance_observer_rad_s,
                "tracking_reserve_m": self.timing.tracking_reserve_m,
            },
            "environment": self.environment.to_dict(),
            "qps": self.qps.to_dict(),
        }


# -- validation -----------------------------------------------------------------------


class _Section:
    """Reads one TOML table, reporting errors as '<file>: [section] key: problem'."""

    def __init__(self, where: str, name: str, table: Any, known: set[str]):
        self.where, self.name = where, name
        if not isinstance(table, dict):
            self.fail(None, f"must be a table, got {type(table).__name__}")
        unknown = sorted(set(table) - known)
        if unknown:
            self.fail(unknown[0], f"unknown key (known: {', '.join(sorted(known))})")
        self.table = table

    def fail(self, key: str | None, problem: str):
        at = f"[{self.name}]" + (f" {key}" if key else "")
        raise MissionError(f"{self.where}: {at}: {problem}")

    def has(self, key: str) -> bool:
        return key in self.table

    def number(
        self,
        key: str,
        default: float | None,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
        required: bool = False,
    ) -> float | None:
        if key not in self.table:
            if required:
                self.fail(key, "required")
            return default
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(key, f"must be a number, got {type(v).__name__} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            self.fail(key, f"must be finite, got {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            self.fail(key, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
        if hi is not None and v > hi:
            self.fail(key, f"must be <= {hi:g}, got {v:g}")
        return v

    def integer(self, key: str, default: int, *, lo: int = 1) -> int:
        if key not in self.table:
            return default
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(key, f"must be an integer, got {type(v).__name__} {v!r}")
        if v < lo:
            self.fail(key, f"must be >= {lo}, got {v}")
        return int(v)

    def string(self, key: str, default: str | None, *, choices=None, required=False):
        if key not in self.table:
            if required:
                self.fail(key, "required")
            return default
        v = self.table[key]
        if not isinstance(v, str) or not v.strip():
            self.fail(key, f"must be a non-empty string, got {v!r}")
        if choices is not None and v not in choices:
            self.fail(key, f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    def vector(self, key: str, n: int, default=None, *, required=False, positive=False):
        if key not in self.table:
            if required:
                self.fail(key, "required")
            return default
        v = self.table[key]
        if (
            not isinstance(v, list)
            or len(v) != n
            or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in v)
        ):
            self.fail(key, f"must be a list of {n} numbers, got {v!r}")
        out = tuple(float(c) for c in v)
        if not all(math.isfinite(c) for c in out):
            self.fail(key, f"must be finite, got {v!r}")
        if positive and not all(c > 0 for c in out):
            self.fail(key, f"must be > 0, got {v!r}")
        return out

    def geopoint(self, key: str, *, required=True, allow_2=False) -> GeoPoint | None:
        if key not in self.table and not required:
            return None
        raw = self.table.get(key)
        n = 2 if allow_2 and isinstance(raw, list) and len(raw) == 2 else 3
        v = self.vector(key, n, required=required)
        lat, lon = v[0], v[1]
        alt = v[2] if n == 3 else 0.0
        if not -90 <= lat <= 90:
            self.fail(key, f"latitude must be in [-90, 90], got {lat:g}")
        if not -180 <= lon <= 180:
            self.fail(key, f"longitude must be in [-180, 180], got {lon:g}")
        return GeoPoint(lat, lon, alt)


_KEYS = {
    "mission": {"name", "origin", "start", "goal", "description"},
    "terrain": {"files", "synthetic", "crs", "resolution", "margin"},
    "planner": {"weight", "weighting", "simplification", "max_altitude_agl", "node_budget"},
    "safety": {"epsilon", "delta", "rotor_speed_max"},
    "timing": {"delta_t", "initial_guess_s", "control_law", "rate_hz",
               "disturbance_observer_rad_s", "tracking_reserve_m"},
    "vehicle": {
        "mass_kg",
        "arm_length_m",
        "inertia_kg_m2",
        "thrust_coeff",
        "drag_coeff",
        "gravity",
    },
    "payload": {"mass_kg", "inertia_kg_m2", "offset_m", "composite_inertia_override"},
    "environment": {"wind_m_s", "gust_std_m_s", "gust_time_constant_s", "drag_n_s_m"},
}


def parse_mission(data: dict, *, where: str = "<mission>", base_dir: Path | None = None) -> Mission:
    """Validate a parsed TOML document into a :class:`Mission`."""
    if not isinstance(data, dict):
        raise MissionError(f"{where}: not a TOML table")
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise MissionError(
            f"{where}: [{unknown[0]}]: unknown section (known: {', '.join(_KEYS)})"
        )
    if "mission" not in data:
        raise MissionError(f"{where}: [mission]: required section missing")

    def section(name: str) -> _Section:
        return _Section(where, name, data.get(name, {}), _KEYS[name])

    m = section("mission")
    name = m.string("name", None, required=True)
    origin, start, goal = (m.geopoint(k) for k in ("origin", "start", "goal"))

    t = section("terrain")
    files: tuple[Path, ...] = ()
    if t.has("files"):
        raw = t.table["files"]
        if not isinstance(raw, list) or not raw or not all(isinstance(f, str) and f for f in raw):
            t.fail("files", f"must be a non-empty list of paths, got {raw!r}")
        base = base_dir or Path.cwd()
        files = tuple((Path(f) if Path(f).is_absolute() else base / f) for f in raw)
    synthetic = t.string("synthetic", None, choices=SYNTHETIC_SITES)
    if files and synthetic:
        t.fail("synthetic", "give either files or synthetic, not both")
    if not files and not synthetic:
        t.fail("files", "required (or synthetic = \"ua_campus\")")
    crs = t.string("crs", None)
    if crs is not None:
        try:
            from pyproj import CRS
            from pyproj.exceptions import CRSError

            CRS.from_user_input(crs)
        except CRSError:
            t.fail("crs", f"not a CRS pyproj knows: {crs!r}")
    terrain = TerrainSpec(
        files=files,
        synthetic=synthetic,
        crs=crs,
        resolution_m=t.number("resolution", 1.0, lo=0.05, hi=50.0),
        margin_m=t.number("margin", 60.0, lo=0.0, hi=5000.0),
    )

    p = section("planner")
    planner = PlannerSpec(
        weight=p.number("weight", 1.1, lo=1.0, hi=100.0),
        weighting=p.string("weighting", "conventional", choices=WEIGHTINGS),
        simplification=p.string("simplification", "min_time", choices=SIMPLIFICATIONS),
        max_altitude_agl_m=p.number("max_altitude_agl", None, lo=0.0, lo_open=True, hi=10000.0),
        node_budget=p.integer("node_budget", 5_000_000, lo=1),
    )

    s = section("safety")
    safety = SafetySpec(
        epsilon_m=s.number("epsilon", 0.65, lo=0.0, hi=100.0),
        delta_m=s.number("delta", 0.35, lo=0.0, lo_open=True, hi=100.0),
        rotor_speed_max_rad_s=s.number("rotor_speed_max", 400.0, lo=0.0, lo_open=True, hi=1e5),
    )

    tm = section("timing")
    timing = TimingSpec(
        delta_t=tm.number("delta_t", 0.05, lo=0.0, lo_open=True, hi=1.0),
        initial_guess_s=tm.number("initial_guess_s", 1.0, lo=0.0, lo_open=True, hi=1e4),
        control_law=tm.string("control_law", "snap_feedforward", choices=CONTROL_LAWS),
        rate_hz=tm.number("rate_hz", 1000.0, lo=50.0, hi=100000.0),
        disturbance_observer_rad_s=tm.number("disturbance_observer_rad_s", 0.0, lo=0.0,
                                             hi=100.0),
        tracking_reserve_m=tm.number("tracking_reserve_m", 0.0, lo=0.0),
    )
    if timing.tracking_reserve_m >= safety.delta_m:
        tm.fail("tracking_reserve_m", f"must be less than [safety] delta = {safety.delta_m:g} m, "
                f"got {timing.tracking_reserve_m:g}")

    e = section("environment")
    environment = EnvironmentSpec(
        wind_m_s=e.vector("wind_m_s", 3, (0.0, 0.0, 0.0)),
        gust_std_m_s=e.number("gust_std_m_s", 0.0, lo=0.0, hi=50.0),
        gust_time_constant_s=e.number("gust_time_constant_s", 2.0, lo=0.0, lo_open=True,
                                      hi=3600.0),
        drag_n_s_m=e.number("drag_n_s_m", 0.0, lo=0.0, hi=100.0),
    )
    if max(abs(w) for w in environment.wind_m_s) > 100.0:
        e.fail("wind_m_s", f"must be within +-100 m/s per axis, got {list(environment.wind_m_s)}")
    if environment.drag_n_s_m == 0.0 and (any(environment.wind_m_s) or
                                          environment.gust_std_m_s > 0.0):
        e.fail("drag_n_s_m", "wind acts through the body drag: give drag_n_s_m > 0")

    v = section("vehicle")
    dq = QuadcopterParams()
    quad = QuadcopterParams(
        mass_kg=v.number("mass_kg", dq.mass_kg, lo=0.0, lo_open=True),
        arm_length_m=v.number("arm_length_m", dq.arm_length_m, lo=0.0, lo_open=True),
        inertia_kg_m2=v.vector("inertia_kg_m2", 3, dq.inertia_kg_m2, positive=True),
        thrust_coeff_n_s2=v.number("thrust_coeff", dq.thrust_coeff_n_s2, lo=0.0, lo_open=True),
        drag_coeff_n_m_s2=v.number("drag_coeff", dq.drag_coeff_n_m_s2, lo=0.0, lo_open=True),
        gravity_m_s2=v.number("gravity", dq.gravity_m_s2, lo=0.0, lo_open=True),
        rotor_speed_max_rad_s=safety.rotor_speed_max_rad_s,
    )
    pl = section("payload")
    dp = PayloadParams()
    payload = PayloadParams(
        mass_kg=pl.number("mass_kg", dp.mass_kg, lo=0.0),
        inertia_kg_m2=pl.vector("inertia_kg_m2", 3, dp.inertia_kg_m2),
        offset_m=pl.number("offset_m", dp.offset_m, lo=0.0),
    )
    override = pl.vector("composite_inertia_override", 3, None, positive=True)
    try:
        qps = QPSParams.compose(quad, payload, inertia_override=override)
    except QpsflyError as exc:
        raise MissionError(f"{where}: [vehicle]: {exc}") from None

    thrust_margin = qps.max_thrust_n / qps.weight_n
    if thrust_margin <= 1.0:
        raise MissionError(
            f"{where}: [safety] rotor_speed_max: {safety.rotor_speed_max_rad_s:g} rad/s gives "
            f"{qps.max_thrust_n:.3g} N, not more than the weight {qps.weight_n:.3g} N"
        )

    return Mission(
        name=name,
        origin=origin,
        start=start,
        goal=goal,
        terrain=terrain,
        planner=planner,
        safety=safety,
        timing=timing,
        environment=environment,
        qps=qps,
    )


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission TOML file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise MissionError(f"{path}: mission file not found") from None
    except OSError as exc:
        raise MissionError(f"{path}: cannot read mission file ({exc.strerror})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise MissionError(f"{path}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise MissionError(f"{path}: invalid TOML: {exc}") from None
    mission = parse_mission(data, where=str(path), base_dir=path.parent.resolve())
    return _with_source(mission, path)


def _with_source(mission: Mission, path: Path) -> Mission:
    from dataclasses import replace

    return replace(mission, source=path.resolve())


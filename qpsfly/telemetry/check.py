"""Log assertions: does a flight log show the paper's safety conditions held?

:func:`check_log` turns a :class:`~qpsfly.telemetry.reader.FlightLogData` into a
:class:`CheckReport` of named rows (value, limit, comparison, pass/fail/skip):

* rotor speeds in [0, s_max] at every sample (applied *and* commanded speeds, since the
  plant clips commands) and in every /safety/extrema block (every physics step);
* tracking error <= delta at every sample and in every block;
* clearance > epsilon against the DSM cell boxes (from ``--map``, else /terrain/grid, else
  skipped), evaluated on the samples of the mission window [mission_start, mission_complete]
  (a vehicle standing on the ground at home has zero clearance by definition);
* each planned waypoint reached within delta and at its planned t_n, relative to the mission
  start, within ``max(time_tolerance_s, time_tolerance_rel * t_n)`` (default
  ``max(0.05 s, 1 %)``); the flown arrival is the ``waypoint_reached`` event of its mission
  seq, or, without one, the closest approach to it (say so in the row);
* mission completed (``mission_complete`` event); no NaN/null in the sample topics; no gap
  over 2 sample periods in /vehicle/state; log_time monotonic per topic in file order; no
  /safety/violations messages.

Offboard flights (GUIDED setpoint streams) have no mission: when the log has no
``mission_start`` event, the window is [``offboard_start``, ``offboard_end``] (the SITL logs
them when a stream starts and when it ends), planned t_n count from ``offboard_start``,
arrivals are closest approaches, and "mission complete" means the stream ended with the
vehicle within delta of the plan's goal (the last waypoint of ``--plan`` or /mission/plan;
SKIP without one).

Verdict
-------
The safety conditions (:class:`SafetyCondition`) are the paper's three -- rotor speed <=
s_max, tracking error <= delta, clearance > epsilon -- plus every limit the mission
configures (``[planner] max_altitude_agl``: height above the DSM cell under the vehicle;
``[limits]``: horizontal ground speed, climb rate and descent rate from the /vehicle/state
velocity, tilt of body z from world up from its Euler angles, at every sample and in every
/safety/violations report of the same kind); a limit that is not configured gives a row
NOT_APPLICABLE ("n/a"), never PASS. Rows whose input
is absent are SKIP (not measured; a note says why), and a row that measured nothing (no
value, or NaN) is never PASS. The verdict (:class:`CheckVerdict`) is FAIL if any row fails,
otherwise INCONCLUSIVE if a required condition has a row not measured (or none), otherwise
PASS; ``qpsfly check`` exits 1, 3, 0 (2 stays for bad input).

Limits and where they come from
-------------------------------
The command line wins, then ``--plan`` (plan.json ``parameters.limits``), then the log.
The log's metadata can be edited by anyone, so every place the log records a limit is
compared (:func:`recorded_limits`: metadata ``limits``, the SITL's ``run.limits``, the
vehicle ``parameters``, the mission's ``[safety]``/``[planner]``/``[limits]`` keys, each
/mission/plan):
a disagreement fails "limits recorded consistently" and the strictest value is used; with
``--plan`` a plan limit that differs from the log's fails "limits: plan vs log". The output
names each limit's source (:class:`LimitSource`). A log that records no limits is
INCONCLUSIVE (the paper's conditions cannot be checked without them).

Frames
------
A ``--map`` (or ``--plan``) whose origin differs from the log's (``mission.origin``
metadata) is reconciled through WGS84 with :mod:`qpsfly.frames`: the samples (the plan's
waypoints) are re-expressed in the other frame, never compared in raw local metres.

Sample-wise rows (rotor speeds, tracking error, clearance, altitude AGL, violations) give
the first violating sample as ``first_t_s`` (seconds on the log's own time axis,
``log_time / 1e9`` = simulated time) and ``first_value``.

The checks are a registry (:data:`CHECKS`, in row order): each :class:`Check` has a name,
the condition it asserts and what it measures, and is callable on its own as
``check(log, limits, terrain, plan)`` giving its rows; :func:`check_log` runs them all.
Field names come from the record declarations (:mod:`qpsfly.telemetry.records`).
"""

from __future__ import annotations

import base64
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from functools import partial
from typing import Any

import numpy as np

from qpsfly.errors import LogError, QpsflyError
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.telemetry.reader import FlightLogData, RecoveryInfo
from qpsfly.telemetry.records import (
    NAN_CHECKED_FIELDS,
    SAMPLE_RECORDS,
    MissionFenceRecord,
    RotorSpeedsRecord,
    SafetyExtremaRecord,
    SafetyViolationRecord,
    TrackingErrorRecord,
    VehicleStateRecord,
    field_names,
)

__all__ = [
    "CHECKS",
    "CHECK_REPORT_SCHEMA",
    "KINEMATIC_LIMIT_NAMES",
    "PAPER_CONDITIONS",
    "Check",
    "CheckLimits",
    "CheckReport",
    "CheckRow",
    "CheckStatus",
    "CheckVerdict",
    "FlightKind",
    "LimitProvenance",
    "LimitSource",
    "PlannedWaypoint",
    "SafetyCondition",
    "TerrainBoxes",
    "WaypointArrival",
    "check_log",
    "flight_window",
    "flown_kinematics",
    "get_check",
    "kinematic_check_name",
    "log_origin",
    "plan_limits",
    "planned_entry_time_s",
    "planned_waypoints",
    "recorded_limits",
    "to_frame",
    "waypoint_arrivals",
]

SAMPLE_TOPICS = tuple(r.TOPIC for r in SAMPLE_RECORDS)


class CheckStatus(str, Enum):
    """A row's result. Only PASS and FAIL measured something."""

    PASS = "pass"
    FAIL = "fail"
    SKIP = "skip"  # not measured: its input (samples, terrain, a limit) is absent
    NOT_APPLICABLE = "n/a"  # its limit is not configured (by the mission, plan or flags)


class CheckVerdict(str, Enum):
    """The log's verdict: FAIL if a row fails, else INCONCLUSIVE if a safety condition
    was not measured, else PASS."""

    PASS = "pass"
    FAIL = "fail"
    INCONCLUSIVE = "inconclusive"

    @property
    def exit_code(self) -> int:
        """``qpsfly check``'s exit status: 0 pass, 1 fail, 3 inconclusive (2 is bad input)."""
        return {CheckVerdict.PASS: 0, CheckVerdict.FAIL: 1, CheckVerdict.INCONCLUSIVE: 3}[self]


class SafetyCondition(str, Enum):
    """What a flight must be shown to satisfy: the paper's three, and the mission's limits."""

    ROTOR_SPEED = "rotor speed <= s_max"
    TRACKING = "tracking error <= delta"
    CLEARANCE = "clearance > epsilon"
    ALTITUDE_AGL = "altitude AGL <= max_altitude_agl"
    HORIZONTAL_SPEED = "horizontal speed <= horizontal_speed_max"
    CLIMB_RATE = "climb rate <= climb_rate_max"
    DESCENT_RATE = "descent rate <= descent_rate_max"
    TILT = "tilt <= tilt_max"


#: The paper's safety conditions: required of every flight.
PAPER_CONDITIONS: tuple[SafetyCondition, ...] = (
    SafetyCondition.ROTOR_SPEED, SafetyCondition.TRACKING, SafetyCondition.CLEARANCE)


class LimitSource(str, Enum):
    """Where a limit came from (command line > plan > log metadata)."""

    COMMAND_LINE = "command line"
    PLAN = "plan"
    LOG = "log metadata"
    DEFAULT = "default"
    NONE = "not configured"


@dataclass(frozen=True)
class CheckRow:
    """One assertion: ``value op limit`` (e.g. max rotor speed <= s_max).

    Attributes
    ----------
    condition : SafetyCondition or None
        The safety condition the row measures (None: a row about the log or the mission).
    first_t_s : float or None
        Time of the first violating sample, s on the log's own time axis (log_time / 1e9,
        i.e. simulated time since the vehicle's boot; for /safety/extrema the end of the
        block). None when nothing violates or the row is not sample-wise.
    first_value : float or None
        The measured value of that sample (same unit as ``value``).
    """

    name: str
    status: CheckStatus
    value: float | None = None
    limit: float | None = None
    op: str = ""
    unit: str = ""
    detail: str = ""
    condition: SafetyCondition | None = None
    first_t_s: float | None = None
    first_value: float | None = None

    @property
    def measured(self) -> bool:
        return self.status in (CheckStatus.PASS, CheckStatus.FAIL)

    def to_dict(self) -> dict[str, Any]:
        def num(v: float | None) -> float | None:
            return None if v is None or not math.isfinite(v) else float(v)

        return {"name": self.name, "status": self.status.value, "value": num(self.value),
                "limit": num(self.limit), "op": self.op, "unit": self.unit,
                "detail": self.detail,
                "condition": None if self.condition is None else self.condition.value,
                "first_t_s": num(self.first_t_s), "first_value": num(self.first_value)}


def _unmeasured_pass_is_skip(row: CheckRow) -> CheckRow:
    """A PASS with nothing measured (no value, or NaN) is not a pass: SKIP, saying so."""
    if row.status is CheckStatus.PASS and (row.value is None or not math.isfinite(row.value)):
        return replace(row, status=CheckStatus.SKIP,
                       detail="; ".join(x for x in (row.detail, "nothing measured") if x))
    return row


#: The mission's kinematic limits (``[limits]``, :class:`qpsfly.dynamics.KinematicLimits`
#: field names): None = not configured, the row is not applicable.
KINEMATIC_LIMIT_NAMES = ("horizontal_speed_max_m_s", "climb_rate_max_m_s",
                         "descent_rate_max_m_s", "tilt_max_deg")



@dataclass(frozen=True)
class _KinematicLimit:
    """How one kinematic limit is named in each place it appears."""

    row: str  # the check row and the registered check
    label: str  # in the limits line and in disagreement details
    unit: str
    condition: SafetyCondition
    mission_key: str  # the mission file's [limits] key (the log's mission record)
    flag: str  # the qpsfly check option
    violation: str  # the vehicle monitor's /safety/violations kind


_KINEMATIC = {
    "horizontal_speed_max_m_s": _KinematicLimit(
        "horizontal speed", "horizontal_speed_max", "m/s", SafetyCondition.HORIZONTAL_SPEED,
        "horizontal_speed_max", "--speed-max", "horizontal_speed"),
    "climb_rate_max_m_s": _KinematicLimit(
        "climb rate", "climb_rate_max", "m/s", SafetyCondition.CLIMB_RATE, "climb_rate_max",
        "--climb-max", "climb_rate"),
    "descent_rate_max_m_s": _KinematicLimit(
        "descent rate", "descent_rate_max", "m/s", SafetyCondition.DESCENT_RATE,
        "descent_rate_max", "--descent-max", "descent_rate"),
    "tilt_max_deg": _KinematicLimit(
        "tilt", "tilt_max", "deg", SafetyCondition.TILT, "tilt_max", "--tilt-max", "tilt"),
}

#: The CheckLimits fields a source (command line, plan, log) may set, with provenance.
LIMIT_NAMES = ("rotor_speed_max_rad_s", "tracking_error_max_m", "epsilon_m",
               "max_altitude_agl_m", "sample_period_s", *KINEMATIC_LIMIT_NAMES)


@dataclass(frozen=True)
class LimitProvenance:
    """Where one limit came from: the source, and the place within it (e.g. which record)."""

    name: str
    source: LimitSource
    where: str = ""

    def describe(self) -> str:
        return self.source.value + (f" ({self.where})" if self.where else "")


@dataclass(frozen=True)
class CheckLimits:
    """The bounds checked; ``None`` = unknown (rows needing it are skipped) or, for
    ``max_altitude_agl_m`` and the kinematic limits (``horizontal_speed_max_m_s``,
    ``climb_rate_max_m_s``, ``descent_rate_max_m_s`` in m/s, ``tilt_max_deg`` in degrees),
    not configured (its row is not applicable).

    ``provenance`` says where each came from (:meth:`source`); :meth:`from_log` fills it.
    """

    rotor_speed_max_rad_s: float | None = None
    rotor_speed_min_rad_s: float = 0.0
    tracking_error_max_m: float | None = None
    epsilon_m: float | None = None
    max_altitude_agl_m: float | None = None
    sample_period_s: float | None = None
    horizontal_speed_max_m_s: float | None = None
    climb_rate_max_m_s: float | None = None
    descent_rate_max_m_s: float | None = None
    tilt_max_deg: float | None = None
    time_tolerance_s: float = 0.05
    time_tolerance_rel: float = 0.01
    provenance: tuple[LimitProvenance, ...] = ()

    @classmethod
    def from_log(cls, log: FlightLogData, plan: Any | None = None,
                 **overrides: float | None) -> CheckLimits:
        """Limits by precedence: non-None ``overrides`` (the command line), then ``plan``'s
        ``parameters`` (plan.json), then the log (:func:`recorded_limits`; where the log's
        places disagree, the strictest value, and the "limits recorded consistently" row
        fails)."""
        given = {k: float(v) for k, v in overrides.items() if v is not None}
        for k, v in given.items():
            if not math.isfinite(v) or v < 0:
                raise LogError(f"limit {k} must be a finite number >= 0, got {v}")
            if k in KINEMATIC_LIMIT_NAMES and not (v > 0 and (k != "tilt_max_deg" or v < 90)):
                raise LogError(f"limit {k} must be > 0" + (" and < 90 deg" if k ==
                               "tilt_max_deg" else "") + f", got {v:g}")
        planned = plan_limits(plan)
        recorded = recorded_limits(log)
        values: dict[str, float | None] = {}
        prov = []
        for name in LIMIT_NAMES:
            if name in given:
                values[name] = given[name]
                prov.append(LimitProvenance(name, LimitSource.COMMAND_LINE))
            elif name in planned:
                values[name] = planned[name]
                prov.append(LimitProvenance(name, LimitSource.PLAN))
            elif recorded.get(name):
                places = recorded[name]
                pick = min if name != "epsilon_m" else max  # the strictest
                where = pick(places, key=lambda w: places[w])
                values[name] = places[where]
                agree = len(set(places.values())) == 1
                prov.append(LimitProvenance(name, LimitSource.LOG, where if agree else
                                            f"{where}, the strictest of {len(places)} "
                                            "disagreeing places"))
            else:
                values[name] = None
                prov.append(LimitProvenance(name, LimitSource.NONE))
        rest = {k: given[k] for k in given if k not in LIMIT_NAMES}
        return cls(**values, **rest, provenance=tuple(prov))

    def source(self, name: str) -> LimitProvenance:
        """Where limit ``name`` came from (DEFAULT for limits no source sets)."""
        for p in self.provenance:
            if p.name == name:
                return p
        return LimitProvenance(name, LimitSource.DEFAULT if getattr(self, name) is not None
                               else LimitSource.NONE)

    def time_tolerance(self, t_s: float) -> float:
        return max(self.time_tolerance_s, self.time_tolerance_rel * abs(t_s))

    def to_dict(self) -> dict[str, float | None]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "provenance"}

    def sources_dict(self) -> dict[str, str]:
        return {name: self.source(name).describe() for name in LIMIT_NAMES}

    def describe(self) -> str:
        """One line: each limit, its value and where it came from."""
        short = {"rotor_speed_max_rad_s": ("s_max", "rad/s"),
                 "tracking_error_max_m": ("delta", "m"), "epsilon_m": ("epsilon", "m"),
                 "max_altitude_agl_m": ("max_altitude_agl", "m"),
                 **{k: (_KINEMATIC[k].label, _KINEMATIC[k].unit) for k in KINEMATIC_LIMIT_NAMES}}
        parts = []
        if all(getattr(self, k) is None for k in KINEMATIC_LIMIT_NAMES):
            # one phrase for all four: a log of the paper's configuration has none
            short = {k: v for k, v in short.items() if k not in KINEMATIC_LIMIT_NAMES}
        for name, (label, unit) in short.items():
            v = getattr(self, name)
            parts.append(f"{label} {v:g} {unit} ({self.source(name).describe()})"
                         if v is not None else f"{label} {self.source(name).describe()}")
        if len(short) == 4:
            parts.append("kinematic limits not configured")
        return "limits: " + ", ".join(parts)


def _number(v: Any) -> float | None:
    if isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _dig(d: Any, *path: str) -> Any:
    for key in path:
        if not isinstance(d, dict):
            return None
        d = d.get(key)
    return d


def plan_limits(plan: Any | None) -> dict[str, float]:
    """The limits a plan (qpsfly.plan.Plan, from plan.json) was made for.

    ``parameters.limits`` of the planner: ``rotor_speed_max_rad_s``, ``delta_m`` (the
    tracking bound; ``tracking_error_max_m`` there is what test(T) used, delta minus the
    reserve), ``epsilon_m`` and the configured kinematic limits (null there = not
    configured); ``parameters.max_altitude_agl_m`` when configured.
    """
    params = getattr(plan, "parameters", None) or {}
    out = {}
    for name, path in (("rotor_speed_max_rad_s", ("limits", "rotor_speed_max_rad_s")),
                       ("tracking_error_max_m", ("limits", "delta_m")),
                       ("epsilon_m", ("limits", "epsilon_m")),
                       ("max_altitude_agl_m", ("max_altitude_agl_m",)),
                       *((k, ("limits", k)) for k in KINEMATIC_LIMIT_NAMES)):
        v = _number(_dig(params, *path))
        if v is not None:
            out[name] = v
    return out


def recorded_limits(log: FlightLogData) -> dict[str, dict[str, float]]:
    """Every place the log records each limit: limit -> {place: value}.

    The metadata ``limits`` record (what the checker has always read); the SITL's second
    copy in the ``run`` record (``run.limits``); the vehicle parameters
    (``parameters.rotor_speed_max_rad_s``); the mission's ``[safety]``, ``[planner]`` and
    ``[limits]`` keys in the ``mission`` record; and each /mission/plan (the vehicle's
    ``parameters.params.rotor_speed_max_rad_s`` and ``parameters.delta_m``).
    """
    out: dict[str, dict[str, float]] = {name: {} for name in LIMIT_NAMES}

    def put(name: str, place: str, value: Any) -> None:
        v = _number(value)
        if v is not None:
            out[name][place] = v

    limits = log.metadata.get("limits", {})
    run = log.metadata_json("run")
    run_limits = run.get("limits") if isinstance(run.get("limits"), dict) else {}
    for name in LIMIT_NAMES:
        put(name, "limits", limits.get(name))
        put(name, "run.limits", run_limits.get(name))
    put("rotor_speed_max_rad_s", "parameters",
        log.metadata_json("parameters").get("rotor_speed_max_rad_s"))
    mission = log.metadata_json("mission")
    for name, path in (("rotor_speed_max_rad_s", ("safety", "rotor_speed_max")),
                       ("tracking_error_max_m", ("safety", "delta")),
                       ("epsilon_m", ("safety", "epsilon")),
                       ("max_altitude_agl_m", ("planner", "max_altitude_agl")),
                       *((k, ("limits", _KINEMATIC[k].mission_key)) for k in KINEMATIC_LIMIT_NAMES)):
        put(name, "mission [" + "] ".join(path), _dig(mission, *path))
    plans = log.get("/mission/plan")
    for msg in (plans.messages if plans is not None else ()):
        params = msg.get("parameters") if isinstance(msg, dict) else None
        put("rotor_speed_max_rad_s", "/mission/plan", _dig(params, "params",
                                                            "rotor_speed_max_rad_s"))
        put("tracking_error_max_m", "/mission/plan", _dig(params, "delta_m"))
    return {k: v for k, v in out.items() if v}


def log_origin(log: FlightLogData) -> GeoPoint | None:
    """The origin of the log's local ENU frame (``mission.origin`` metadata), or None."""
    origin = log.metadata_json("mission").get("origin")
    try:
        return GeoPoint(*(float(v) for v in origin))
    except (TypeError, ValueError, QpsflyError):
        return None


def to_frame(points_m: np.ndarray, source: GeoPoint, target: GeoPoint) -> np.ndarray:
    """ENU points of the frame at ``source`` re-expressed in the frame at ``target``,
    through WGS84 (:mod:`qpsfly.frames`); z is AMSL in both, so only x, y move."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if source == target:
        return p
    lat, lon, alt = LocalFrame(source).enu_to_geodetic(p[:, 0], p[:, 1], p[:, 2])
    x, y, z = LocalFrame(target).geodetic_to_enu(lat, lon, alt)
    return np.column_stack([x, y, z])


@dataclass(frozen=True)
class TerrainBoxes:
    """The DSM as boxes: cell (i, j) = [(i-1/2)D, (i+1/2)D] x [(j-1/2)D, (j+1/2)D] x (-inf, M].

    ``elevation`` (ny, nx) float, metres AMSL, indexed ``[j - j0, i - i0]``, in the local
    ENU frame at ``origin``; ``origin`` None = the log's own frame (its /terrain/grid).
    The checks re-express the log's samples in this frame through WGS84 when the origins
    differ (:func:`to_frame`), never compare raw local metres of two frames.
    """

    elevation: np.ndarray
    i0: int
    j0: int
    resolution_m: float
    source: str = ""
    origin: GeoPoint | None = None

    @classmethod
    def from_map(cls, elevation_map: Any, source: str = "") -> TerrainBoxes:
        """From an :class:`~qpsfly.terrain.ElevationMap`, in the frame of its meta origin.

        Raises
        ------
        LogError
            The map's meta has no usable origin (it could not be placed in a log's frame).
        """
        origin = (elevation_map.meta or {}).get("origin")
        try:
            geo = GeoPoint(*(float(v) for v in origin))
        except (TypeError, ValueError, QpsflyError):
            raise LogError(f"{source or 'map'}: meta has no origin [lat, lon, alt] (got "
                           f"{origin!r}): cannot place the map in the log's frame") from None
        return cls(np.asarray(elevation_map.elevation, dtype=float), int(elevation_map.i0),
                   int(elevation_map.j0), float(elevation_map.resolution), source, geo)

    def points_from_log(self, log: FlightLogData, points_m: np.ndarray
                        ) -> tuple[np.ndarray | None, str]:
        """The log's ENU points in this map's frame, and how (None: cannot be placed)."""
        if self.origin is None:
            return np.asarray(points_m, dtype=float), ""
        here = log_origin(log)
        if here is None:
            return None, "the log records no origin (mission.origin): the map cannot be placed"
        if here == self.origin:
            return np.asarray(points_m, dtype=float), ""
        return to_frame(points_m, here, self.origin), (
            f"map origin ({self.origin.lat_deg:g}, {self.origin.lon_deg:g}) != log origin "
            f"({here.lat_deg:g}, {here.lon_deg:g}): samples re-expressed via WGS84")

    def elevation_under(self, points_m: np.ndarray) -> np.ndarray:
        """M of the cell under each point (this map's frame); NaN off the map."""
        p = np.asarray(points_m, dtype=float)
        D = self.resolution_m
        ny, nx = self.elevation.shape
        ci = np.floor(p[:, 0] / D + 0.5).astype(np.int64) - self.i0
        cj = np.floor(p[:, 1] / D + 0.5).astype(np.int64) - self.j0
        on = (ci >= 0) & (ci < nx) & (cj >= 0) & (cj < ny)
        out = np.full(p.shape[0], np.nan)
        out[on] = self.elevation[cj[on], ci[on]]
        return out

    @classmethod
    def from_grid_message(cls, msg: dict[str, Any], source: str = "/terrain/grid"
                          ) -> TerrainBoxes:
        """Decode the writer's /terrain/grid (foxglove.Grid, one float32 field)."""
        try:
            nx = int(msg["column_count"])
            res = float(msg["cell_size"]["x"])
            stride = int(msg["cell_stride"])
            fields = msg["fields"]
            if stride != 4 or len(fields) != 1 or fields[0]["type"] != 7 or nx <= 0:
                raise LogError("/terrain/grid: expected one float32 field per cell")
            data = np.frombuffer(base64.b64decode(msg["data"]), dtype="<f4")
            if data.size % nx:
                raise LogError("/terrain/grid: data size is not a multiple of column_count")
            elevation = data.reshape(-1, nx).astype(float)
            origin = msg["pose"]["position"]
            i0 = round(float(origin["x"]) / res + 0.5)
            j0 = round(float(origin["y"]) / res + 0.5)
        except (KeyError, TypeError, ValueError) as exc:
            raise LogError(f"/terrain/grid: malformed grid ({type(exc).__name__}: {exc})") \
                from None
        return cls(elevation, i0, j0, res, source)

    def clearance(self, points_m: np.ndarray, search_radius_m: float
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Exact distance from each point to the nearest DSM box within the search radius.

        Parameters
        ----------
        points_m : (n, 3) ENU metres.
        search_radius_m : float
            Cells farther than this horizontally are not examined; a returned distance is
            exact when <= the radius and otherwise capped to it (a lower bound).

        Returns
        -------
        distance_m : (n,) float
        on_map : (n,) bool, whether the point's own cell is on the map.
        """
        p = np.asarray(points_m, dtype=float)
        D = self.resolution_m
        ny, nx = self.elevation.shape
        pi = np.floor(p[:, 0] / D + 0.5).astype(np.int64)
        pj = np.floor(p[:, 1] / D + 0.5).astype(np.int64)
        on_map = ((pi - self.i0 >= 0) & (pi - self.i0 < nx) & (pj - self.j0 >= 0)
                  & (pj - self.j0 < ny))
        k = math.ceil(search_radius_m / D) + 1
        best = np.full(p.shape[0], np.inf)
        for di in range(-k, k + 1):
            ci = pi + di
            dx = np.maximum(0.0, np.abs(p[:, 0] - ci * D) - D / 2)
            ok_i = (ci - self.i0 >= 0) & (ci - self.i0 < nx)
            for dj in range(-k, k + 1):
                if D * math.hypot(max(0, abs(di) - 1), max(0, abs(dj) - 1)) > search_radius_m:
                    continue
                cj = pj + dj
                ok = ok_i & (cj - self.j0 >= 0) & (cj - self.j0 < ny)
                if not ok.any():
                    continue
                dy = np.maximum(0.0, np.abs(p[:, 1] - cj * D) - D / 2)
                top = np.full(p.shape[0], -np.inf)
                top[ok] = self.elevation[cj[ok] - self.j0, ci[ok] - self.i0]
                dz = np.maximum(0.0, p[:, 2] - top)
                d = np.sqrt(dx * dx + dy * dy + dz * dz)
                best = np.minimum(best, np.where(ok, d, np.inf))
        return np.minimum(best, search_radius_m), on_map


@dataclass(frozen=True)
class PlannedWaypoint:
    index: int
    seq: int | None
    position_m: np.ndarray  # (3,)
    t_s: float  # planned arrival after mission start


@dataclass(frozen=True)
class WaypointArrival:
    """A planned waypoint against the flight."""

    waypoint: PlannedWaypoint
    planned_t_s: float
    flown_t_s: float | None  # after mission start; None if never approached
    distance_m: float
    source: str  # "event", "closest approach", "mission start", "no samples"

    @property
    def time_error_s(self) -> float | None:
        return None if self.flown_t_s is None else self.flown_t_s - self.planned_t_s

    def to_dict(self) -> dict[str, Any]:
        def num(v):
            return None if v is None or not math.isfinite(v) else float(v)

        return {"index": self.waypoint.index, "seq": self.waypoint.seq,
                "position_m": [float(v) for v in self.waypoint.position_m],
                "planned_t_s": num(self.planned_t_s), "flown_t_s": num(self.flown_t_s),
                "time_error_s": num(self.time_error_s), "distance_m": num(self.distance_m),
                "source": self.source}


@dataclass(frozen=True)
class CheckReport:
    """The rows of one log and its verdict.

    ``conditions`` are the safety conditions the flight must be shown to satisfy (the
    paper's three, and the mission's configured limits); one not measured (a SKIP row, or
    no row) makes the verdict INCONCLUSIVE unless some row FAILs.
    """

    path: str
    rows: tuple[CheckRow, ...]
    limits: CheckLimits
    recovery: RecoveryInfo | None = None
    arrivals: tuple[WaypointArrival, ...] = field(default=())
    conditions: tuple[SafetyCondition, ...] = PAPER_CONDITIONS

    @property
    def unmeasured(self) -> list[SafetyCondition]:
        """Required conditions without a measurement in every row that asserts them."""
        out = []
        for c in self.conditions:
            rows = [r for r in self.rows if r.condition is c]
            if not rows or not all(r.measured for r in rows):
                out.append(c)
        return out

    @property
    def verdict(self) -> CheckVerdict:
        if self.failed:
            return CheckVerdict.FAIL
        if self.unmeasured:
            return CheckVerdict.INCONCLUSIVE
        return CheckVerdict.PASS

    @property
    def passed(self) -> bool:
        """Every required safety condition measured, and no row failing."""
        return self.verdict is CheckVerdict.PASS

    @property
    def failed(self) -> bool:
        """Some row fails (whatever was or was not measured)."""
        return any(r.status is CheckStatus.FAIL for r in self.rows)

    @property
    def failed_rows(self) -> list[CheckRow]:
        return [r for r in self.rows if r.status is CheckStatus.FAIL]

    def to_dict(self) -> dict[str, Any]:
        return {
            "file": self.path,
            "verdict": self.verdict.value,
            "passed": self.passed,
            "unmeasured": [c.value for c in self.unmeasured],
            "recovery": None if self.recovery is None else self.recovery.to_dict(),
            "limits": self.limits.to_dict(),
            "limit_sources": self.limits.sources_dict(),
            "checks": [r.to_dict() for r in self.rows],
            "waypoints": [a.to_dict() for a in self.arrivals],
        }

    def summary(self) -> str:
        """The verdict line: ``PATH: VERDICT (n pass, n fail, n not measured, n n/a)``."""
        n = {s: sum(r.status is s for r in self.rows) for s in CheckStatus}
        line = (f"{self.path}: {self.verdict.value.upper()} ({n[CheckStatus.PASS]} pass, "
                f"{n[CheckStatus.FAIL]} fail, {n[CheckStatus.SKIP]} not measured, "
                f"{n[CheckStatus.NOT_APPLICABLE]} not applicable)")
        if self.unmeasured:
            line += "; not measured: " + ", ".join(c.value for c in self.unmeasured)
        return line

    def format_table(self) -> str:
        def fmt(v: float | None) -> str:
            if v is None or not math.isfinite(v):
                return "-"
            return f"{v:.6g}"

        head = ("check", "value", "", "limit", "unit", "result", "detail")
        body = [(r.name, fmt(r.value), r.op, fmt(r.limit), r.unit, r.status.value.upper(),
                 r.detail) for r in self.rows]
        widths = [max(len(str(x[i])) for x in [head, *body]) for i in range(6)]
        lines = []
        if self.recovery is not None:
            lines.append(f"recovery: {self.recovery.describe()}")
        lines.append(self.limits.describe())
        for row in [head, *body]:
            cells = [str(row[i]).ljust(widths[i]) for i in range(6)]
            lines.append("  ".join(cells + [row[6]]).rstrip())
        lines.append(self.summary())
        return "\n".join(lines)


_NUM = {"type": ["number", "null"]}
CHECK_REPORT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "qpsfly check --json",
    "type": "object",
    "required": ["file", "verdict", "passed", "unmeasured", "recovery", "limits",
                 "limit_sources", "checks", "waypoints"],
    "properties": {
        "file": {"type": "string"},
        "verdict": {"enum": [v.value for v in CheckVerdict]},
        "passed": {"type": "boolean"},
        "unmeasured": {"type": "array", "items": {"enum": [c.value for c in SafetyCondition]}},
        "recovery": {"type": ["object", "null"]},
        "limits": {"type": "object", "additionalProperties": _NUM},
        "limit_sources": {"type": "object", "additionalProperties": {"type": "string"}},
        "checks": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["name", "status", "value", "limit", "op", "unit", "detail",
                             "condition", "first_t_s", "first_value"],
                "properties": {
                    "name": {"type": "string"},
                    "status": {"enum": [s.value for s in CheckStatus]},
                    "value": _NUM,
                    "limit": _NUM,
                    "op": {"type": "string"},
                    "unit": {"type": "string"},
                    "detail": {"type": "string"},
                    "condition": {"enum": [None, *(c.value for c in SafetyCondition)]},
                    "first_t_s": _NUM,
                    "first_value": _NUM,
                },
                "additionalProperties": False,
            },
        },
        "waypoints": {"type": "array", "items": {"type": "object"}},
    },
    "additionalProperties": False,
}


# -- helpers ------------------------------------------------------------------------------
class FlightKind(str, Enum):
    """How the flight's window is known."""

    MISSION = "mission"  # mission_start .. mission_complete (AUTO)
    OFFBOARD = "offboard"  # offboard_start .. offboard_end (a GUIDED setpoint stream)
    NONE = "none"


def _event_window(log: FlightLogData, start_name: str, end_name: str
                  ) -> tuple[int | None, int | None]:
    """First ``start_name`` event, and the last ``end_name`` at or after it."""
    start = end = None
    for ev in log.events:
        if ev.event == start_name and start is None:
            start = ev.t_ns
        elif ev.event == end_name and start is not None and ev.t_ns >= start:
            end = ev.t_ns
    return start, end


def flight_window(log: FlightLogData) -> tuple[int | None, int | None, FlightKind]:
    """(start ns, end ns, kind): the mission window, else the offboard stream's window."""
    start, end = _event_window(log, "mission_start", "mission_complete")
    if start is not None:
        return start, end, FlightKind.MISSION
    start, end = _event_window(log, "offboard_start", "offboard_end")
    if start is not None:
        return start, end, FlightKind.OFFBOARD
    return None, None, FlightKind.NONE


def _mission_window(log: FlightLogData) -> tuple[int | None, int | None]:
    start, end, _ = flight_window(log)
    return start, end


def planned_waypoints(log: FlightLogData, plan: Any | None = None
                      ) -> tuple[list[PlannedWaypoint], int | None, str]:
    """The waypoints to check, the mission start (ns) and where they came from.

    ``plan`` (a :class:`qpsfly.plan.Plan`) wins over the log's last /mission/plan (its
    positions re-expressed in the log's frame when its origin differs); its
    waypoints get mission seqs from the log's plan when the counts agree, else from the
    order of ``waypoint_reached`` events.
    """
    log_plan = None
    td = log.get("/mission/plan")
    if td is not None and len(td):
        log_plan = td.messages[-1]
    start_ev, _ = _mission_window(log)
    if log_plan is not None:
        start_ns = int(log_plan.get("mission_start_ns", start_ev or 0))
    else:
        start_ns = start_ev
    if plan is not None:
        pos = np.asarray(plan.positions_enu, dtype=float)
        here = log_origin(log)
        plan_origin = getattr(plan, "origin", None)
        if here is not None and isinstance(plan_origin, GeoPoint) and len(pos):
            pos = to_frame(pos, plan_origin, here)  # a plan with another origin, via WGS84
        times = np.asarray(plan.arrival_times_s, dtype=float)
        seqs: list[int | None] = [None] * len(times)
        if log_plan is not None and len(log_plan["waypoints"]) == len(times):
            seqs = [w.get("seq") for w in log_plan["waypoints"]]
        else:
            reached: list[int] = []
            for ev in log.events:
                if ev.event == "waypoint_reached" and ev.seq is not None and ev.seq not in reached:
                    reached.append(ev.seq)
            later = [k for k in range(len(times)) if times[k] > 1e-9]
            for k, s in zip(later, reached):
                seqs[k] = s
        wps = [PlannedWaypoint(k, seqs[k], pos[k], float(times[k])) for k in range(len(times))]
        return wps, start_ns, "--plan"
    if log_plan is None:
        return [], start_ns, "none"
    wps = []
    for k, w in enumerate(log_plan["waypoints"]):
        seq = w.get("seq")
        wps.append(PlannedWaypoint(k, None if seq is None else int(seq),
                                   np.array([w["x"], w["y"], w["z"]], dtype=float),
                                   float(w["t"])))
    return wps, start_ns, "/mission/plan"


def planned_entry_time_s(p_from: np.ndarray, p_to: np.ndarray, t_from_s: float, t_to_s: float,
                         radius_m: float) -> float | None:
    """When the sigma_3 full-stop leg ``p_from -> p_to`` comes within ``radius_m`` of ``p_to``.

    The leg is ``p_from + sigma_3((t - t_from) / T) (p_to - p_from)``, so the distance left
    is ``L (1 - sigma_3(u))``: the root of ``sigma_3(u) = 1 - r / L`` (sigma_3 is monotone).
    None when the leg starts inside the ball (``L <= r``).
    """
    # imported here, not at the top: scipy.optimize and the dynamics' numba kernels cost
    # ~0.8 s to import (-X importtime), which qpsfly check pays only for an arrival
    # without a waypoint_reached event
    from scipy.optimize import brentq

    from qpsfly.dynamics.trajectory import sigma3

    length = float(np.linalg.norm(np.asarray(p_to, float) - np.asarray(p_from, float)))
    if not length > radius_m or not t_to_s > t_from_s:
        return None
    target = 1.0 - radius_m / length
    u = brentq(lambda s: float(sigma3(s)) - target, 0.0, 1.0, xtol=1e-12)
    return float(t_from_s + u * (t_to_s - t_from_s))


def _first_entry_ns(t: np.ndarray, dist: np.ndarray, radius_m: float) -> float | None:
    """First time (ns, linearly interpolated) ``dist`` drops to ``radius_m``, or None."""
    inside = np.nonzero(dist <= radius_m)[0]
    if not inside.size:
        return None
    j = int(inside[0])
    if j == 0:
        return float(t[0])
    d0, d1 = float(dist[j - 1]), float(dist[j])
    frac = (d0 - radius_m) / (d0 - d1) if d0 > d1 else 1.0
    return float(t[j - 1] + frac * (t[j] - t[j - 1]))


def waypoint_arrivals(log: FlightLogData, waypoints: list[PlannedWaypoint],
                      start_ns: int | None, radius_m: float | None = None
                      ) -> list[WaypointArrival]:
    """Match planned waypoints to the flight (events first, the approach otherwise).

    Without a ``waypoint_reached`` event (an offboard flight) the distance is the closest
    approach between the neighbouring waypoints' planned times. Its time is ill-conditioned
    at a full stop (the sigma_3 leg ends flat, ``~tau^4``, so millimetres of tracking error
    move the minimum by tenths of a second); with ``radius_m`` (delta) the flown time is
    instead ``t_n + (entry - planned entry)``: when the vehicle first came within
    ``radius_m`` of the waypoint, against when the planned leg does
    (:func:`planned_entry_time_s`), where the approach is steep. Closest approach is the
    fallback (a leg shorter than the radius, no entry).
    """
    state = log.get("/vehicle/state")
    if state is None or not len(state) or start_ns is None:
        return [WaypointArrival(w, w.t_s, None, math.nan, "no samples" if start_ns is not None
                                else "no mission start") for w in waypoints]
    t = state.t_ns
    pos = state.field("position_m")
    reached: dict[int, int] = {}
    for ev in log.events:
        if ev.event == "waypoint_reached" and ev.seq is not None and ev.t_ns >= start_ns:
            reached.setdefault(ev.seq, ev.t_ns)
    out = []
    times = [w.t_s for w in waypoints]
    for k, w in enumerate(waypoints):
        if w.seq is not None and w.seq in reached:
            te = reached[w.seq]
            idx = int(np.clip(np.searchsorted(t, te), 0, len(t) - 1))
            if idx > 0 and abs(t[idx - 1] - te) < abs(t[idx] - te):
                idx -= 1
            out.append(WaypointArrival(w, w.t_s, (te - start_ns) / 1e9,
                                       float(np.linalg.norm(pos[idx] - w.position_m)), "event"))
            continue
        if w.t_s <= 1e-9:
            idx = int(np.clip(np.searchsorted(t, start_ns), 0, len(t) - 1))
            out.append(WaypointArrival(w, w.t_s, (t[idx] - start_ns) / 1e9,
                                       float(np.linalg.norm(pos[idx] - w.position_m)),
                                       "mission start"))
            continue
        lo = start_ns + int(1e9 * (times[k - 1] if k > 0 else 0.0))
        # closest approach between the neighbouring waypoints' planned times
        sel = t >= lo
        if k + 1 < len(times):
            sel &= t <= start_ns + int(1e9 * times[k + 1])
        if not sel.any():
            out.append(WaypointArrival(w, w.t_s, None, math.nan, "not flown"))
            continue
        with np.errstate(invalid="ignore"):
            dist = np.linalg.norm(pos[sel] - w.position_m, axis=1)
        if not np.isfinite(dist).any():
            out.append(WaypointArrival(w, w.t_s, None, math.nan, "not flown"))
            continue
        j = int(np.nanargmin(dist))
        flown_s, source = (t[sel][j] - start_ns) / 1e9, "closest approach"
        if radius_m is not None and k > 0 and radius_m > 0:
            planned_entry = planned_entry_time_s(waypoints[k - 1].position_m, w.position_m,
                                                 times[k - 1], w.t_s, radius_m)
            with np.errstate(invalid="ignore"):
                flown_entry = _first_entry_ns(t[sel], np.nan_to_num(dist, nan=np.inf),
                                              radius_m)
            if planned_entry is not None and flown_entry is not None:
                flown_s = w.t_s + (flown_entry - start_ns) / 1e9 - planned_entry
                source = f"closest approach; time from entering {radius_m:g} m"
        out.append(WaypointArrival(w, w.t_s, flown_s, float(dist[j]), source))
    return out


def _fmt_t(t_ns: int) -> str:
    return f"t={t_ns / 1e9:.3f} s"


def _offboard_completion(log: FlightLogData, waypoints: list[PlannedWaypoint],
                         delta: float | None) -> CheckRow:
    """"mission complete" for an offboard flight: at offboard_end, within delta of the goal."""
    name = "mission complete"
    start_ns, end_ns, _ = flight_window(log)
    if end_ns is None:
        return CheckRow(name, CheckStatus.FAIL, None, delta, "<=", "m",
                        f"offboard stream from {_fmt_t(start_ns)} never ended "
                        "(no offboard_end event)")
    if not waypoints:
        return CheckRow(name, CheckStatus.SKIP, None, delta, "<=", "m",
                        f"offboard stream ended {_fmt_t(end_ns)}; pass --plan to check it "
                        "ended at the goal")
    if delta is None:
        return CheckRow(name, CheckStatus.SKIP, None, None, "<=", "m", "no delta")
    state = log.get("/vehicle/state")
    if state is None or not len(state):
        return CheckRow(name, CheckStatus.FAIL, None, delta, "<=", "m", "no samples")
    idx = int(np.clip(np.searchsorted(state.t_ns, end_ns, side="right") - 1, 0,
                      len(state) - 1))
    goal = waypoints[-1].position_m
    dist = float(np.linalg.norm(state.field("position_m")[idx] - goal))
    ok = math.isfinite(dist) and dist <= delta
    return CheckRow(name, CheckStatus.PASS if ok else CheckStatus.FAIL, dist, delta, "<=", "m",
                    f"offboard stream ended {_fmt_t(end_ns)}, vehicle this far from the goal "
                    f"(waypoint {waypoints[-1].index})")


# -- the checks ---------------------------------------------------------------------------
CheckFunction = Callable[[FlightLogData, CheckLimits, "TerrainBoxes | None", Any], "list[CheckRow]"]


@dataclass(frozen=True)
class Check:
    """One registered check: a function of (log, limits, terrain, plan) giving its rows.

    Attributes
    ----------
    name : str
        Short identifier of the check (its rows carry their own, more specific names).
    asserts : str
        The condition its rows assert.
    measures : str
        What it measures from the log (the rows' ``value``), with units.
    run : callable
        ``run(log, limits, terrain, plan) -> list[CheckRow]``; ``terrain`` (TerrainBoxes)
        and ``plan`` (qpsfly.plan.Plan) may be None.
    """

    name: str
    asserts: str
    measures: str
    run: CheckFunction

    def __call__(self, log: FlightLogData, limits: CheckLimits | None = None,
                 terrain: TerrainBoxes | None = None, plan: Any | None = None
                 ) -> list[CheckRow]:
        """The check's rows on its own; ``limits`` default to :meth:`CheckLimits.from_log`
        (the plan's, else the log's). A row that measured nothing is never PASS."""
        lim = limits if limits is not None else CheckLimits.from_log(log, plan)
        return [_unmeasured_pass_is_skip(r) for r in self.run(log, lim, terrain, plan)]


#: Every check ``qpsfly check`` runs, in the order of its rows.
CHECKS: list[Check] = []


def _register(name: str, asserts: str, measures: str
              ) -> Callable[[CheckFunction], CheckFunction]:
    def add(run: CheckFunction) -> CheckFunction:
        if any(c.name == name for c in CHECKS):
            raise ValueError(f"check {name!r} registered twice")
        CHECKS.append(Check(name, asserts, measures, run))
        return run
    return add


def get_check(name: str) -> Check:
    """The registered check called ``name``; a LogError naming the others if none is."""
    for c in CHECKS:
        if c.name == name:
            return c
    raise LogError(f"no check {name!r} (checks: {', '.join(c.name for c in CHECKS)})")


_ROTORS = field_names(RotorSpeedsRecord)
_EXTREMA = field_names(SafetyExtremaRecord)
_TRACK = field_names(TrackingErrorRecord)
_STATE = field_names(VehicleStateRecord)
_VIOLATION = field_names(SafetyViolationRecord)


@_register("sample topics present", "every per-sample topic has messages",
           "number of per-sample topics with messages")
def check_sample_topics(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                        plan: Any) -> list[CheckRow]:
    present = [t for t in SAMPLE_TOPICS if log.has_topic(t) and len(log.topic(t))]
    missing = [t for t in SAMPLE_TOPICS if t not in present]
    return [CheckRow("sample topics present", CheckStatus.FAIL if missing else
                     CheckStatus.PASS, float(len(present)), float(len(SAMPLE_TOPICS)), "==",
                     "topics", f"missing: {', '.join(missing)}" if missing else "")]


_LABEL = {"rotor_speed_max_rad_s": "s_max", "tracking_error_max_m": "delta",
          "epsilon_m": "epsilon", "max_altitude_agl_m": "max_altitude_agl",
          "sample_period_s": "sample period",
          **{k: _KINEMATIC[k].label for k in KINEMATIC_LIMIT_NAMES}}
_CLOSE = 1e-9  # relative: limits written as text by one writer and read back agree to this


def _disagree(a: float, b: float) -> bool:
    return abs(a - b) > _CLOSE * max(1.0, abs(a), abs(b))


@_register("limits recorded consistently",
           "every place the log records a limit holds the same value (metadata limits, "
           "run.limits, parameters, mission, /mission/plan)",
           "number of limits whose recorded values disagree")
def check_limits_recorded(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                          plan: Any) -> list[CheckRow]:
    name = "limits recorded consistently"
    recorded = recorded_limits(log)
    compared = {k: v for k, v in recorded.items() if len(v) > 1}
    bad = {k: v for k, v in compared.items()
           if any(_disagree(x, next(iter(v.values()))) for x in v.values())}
    if bad:
        detail = "; ".join(f"{_LABEL[k]}: " + ", ".join(f"{w} {x:g}" for w, x in v.items())
                           for k, v in bad.items())
        return [CheckRow(name, CheckStatus.FAIL, float(len(bad)), 0.0, "==", "limits",
                         "disagree: " + detail)]
    if not compared:
        return [CheckRow(name, CheckStatus.SKIP, None, 0.0, "==", "limits",
                         "no limit recorded in two places" if recorded
                         else "the log records no limits")]
    return [CheckRow(name, CheckStatus.PASS, 0.0, 0.0, "==", "limits",
                     ", ".join(f"{_LABEL[k]} in {len(v)} places" for k, v in compared.items()))]


@_register("limits: plan vs log",
           "the plan's limits (--plan) are the ones the log records",
           "number of limits where plan and log differ")
def check_limits_plan(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                      plan: Any) -> list[CheckRow]:
    name = "limits: plan vs log"
    if plan is None:
        return [CheckRow(name, CheckStatus.NOT_APPLICABLE, None, 0.0, "==", "limits",
                         "no --plan")]
    planned, recorded = plan_limits(plan), recorded_limits(log)
    both = [k for k in planned if recorded.get(k)]
    if not both:
        return [CheckRow(name, CheckStatus.SKIP, None, 0.0, "==", "limits",
                         "plan has no limits" if not planned else "log records none of the "
                         "plan's limits")]
    bad = [k for k in both if any(_disagree(planned[k], x) for x in recorded[k].values())]
    if bad:
        return [CheckRow(name, CheckStatus.FAIL, float(len(bad)), 0.0, "==", "limits",
                         "; ".join(f"{_LABEL[k]}: plan {planned[k]:g}, log " + ", ".join(
                             f"{w} {x:g}" for w, x in recorded[k].items()) for k in bad))]
    return [CheckRow(name, CheckStatus.PASS, 0.0, 0.0, "==", "limits",
                     "agree: " + ", ".join(_LABEL[k] for k in both))]


def _no_limit(what: str, flag: str) -> str:
    return f"no {what} (not in the log, plan or command line): pass {flag}"


@_register("rotor speed (samples)",
           "s_min <= every applied and commanded rotor speed <= s_max at every sample",
           "largest and smallest applied or commanded rotor speed over the samples, rad/s")
def check_rotor_speed_samples(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                              plan: Any) -> list[CheckRow]:
    smax, smin = lim.rotor_speed_max_rad_s, lim.rotor_speed_min_rad_s
    cond = SafetyCondition.ROTOR_SPEED
    rotors = log.get(RotorSpeedsRecord.TOPIC)
    if rotors is None or not len(rotors):
        return [CheckRow("rotor speed max (samples)", CheckStatus.FAIL, None, smax, "<=",
                         "rad/s", "no /actuators/rotor_speeds", cond)]
    rows = []
    both = np.hstack([rotors.field(_ROTORS.speeds_rad_s), rotors.field(_ROTORS.commanded_rad_s)])
    finite = np.isfinite(both)
    hi = float(np.max(both[finite])) if finite.any() else math.nan
    lo = float(np.min(both[finite])) if finite.any() else math.nan
    none = "" if finite.any() else "no finite sample"
    if smax is None:
        rows.append(CheckRow("rotor speed max (samples)", CheckStatus.SKIP, hi, None, "<=",
                             "rad/s", _no_limit("s_max", "--s-max"), cond))
    else:
        with np.errstate(invalid="ignore"):
            bad = np.nonzero((both > smax).any(axis=1))[0]
        first = {}
        if bad.size:
            first = {"first_t_s": int(rotors.t_ns[bad[0]]) / 1e9,
                     "first_value": float(np.nanmax(both[bad[0]]))}
        rows.append(CheckRow(
            "rotor speed max (samples)", CheckStatus.FAIL if bad.size else CheckStatus.PASS,
            hi, smax, "<=", "rad/s",
            f"{bad.size} samples over, first at {_fmt_t(int(rotors.t_ns[bad[0]]))}"
            if bad.size else none, cond, **first))
    with np.errstate(invalid="ignore"):
        bad = np.nonzero((both < smin).any(axis=1))[0]
    first = {}
    if bad.size:
        first = {"first_t_s": int(rotors.t_ns[bad[0]]) / 1e9,
                 "first_value": float(np.nanmin(both[bad[0]]))}
    rows.append(CheckRow(
        "rotor speed min (samples)", CheckStatus.FAIL if bad.size else CheckStatus.PASS,
        lo, smin, ">=", "rad/s",
        f"{bad.size} samples under, first at {_fmt_t(int(rotors.t_ns[bad[0]]))}"
        if bad.size else none, cond, **first))
    return rows


@_register("every physics step",
           "s_min <= rotor speed <= s_max and tracking error <= delta at every physics step "
           "(the /safety/extrema of each block)",
           "largest / smallest rotor speed (rad/s) and largest tracking error (m) over the "
           "blocks")
def check_every_step(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                     plan: Any) -> list[CheckRow]:
    extrema = log.get(SafetyExtremaRecord.TOPIC)
    if extrema is None or not len(extrema):
        return [CheckRow("rotor speed (every step)", CheckStatus.SKIP,
                         detail="no /safety/extrema in log",
                         condition=SafetyCondition.ROTOR_SPEED),
                CheckRow("tracking error (every step)", CheckStatus.SKIP,
                         detail="no /safety/extrema in log",
                         condition=SafetyCondition.TRACKING)]
    rows = []
    for name, vals, lim_v, op, cond, flag in (
        ("rotor speed max (every step)", extrema.field(_EXTREMA.max_rotor_speed_rad_s),
         lim.rotor_speed_max_rad_s, "<=", SafetyCondition.ROTOR_SPEED, ("s_max", "--s-max")),
        ("rotor speed min (every step)", extrema.field(_EXTREMA.min_rotor_speed_rad_s),
         lim.rotor_speed_min_rad_s, ">=", SafetyCondition.ROTOR_SPEED, None),
        ("tracking error (every step)", extrema.field(_EXTREMA.max_tracking_error_m),
         lim.tracking_error_max_m, "<=", SafetyCondition.TRACKING, ("delta", "--delta")),
    ):
        ok = np.isfinite(vals)
        v = (float(vals[ok].max() if op == "<=" else vals[ok].min()) if ok.any()
             else math.nan)
        unit = "m" if "tracking" in name else "rad/s"
        if lim_v is None:
            rows.append(CheckRow(name, CheckStatus.SKIP, v, None, op, unit,
                                 _no_limit(*flag) if flag else "no limit", cond))
            continue
        # NaN/null = nothing measured in that block (e.g. disarmed): not a violation;
        # NaN states themselves fail the "no NaN" row on the samples
        with np.errstate(invalid="ignore"):
            bad = np.nonzero(ok & ((vals > lim_v) if op == "<=" else (vals < lim_v)))[0]
        unmeasured = int((~ok).sum())
        note = f"{ok.sum()} blocks measured" + (f", {unmeasured} without data"
                                                 if unmeasured else "")
        first = {}
        if bad.size:
            note = (f"{bad.size} of {ok.sum()} blocks, first ending "
                    f"{_fmt_t(int(extrema.t_ns[bad[0]]))}; " + note)
            first = {"first_t_s": int(extrema.t_ns[bad[0]]) / 1e9,
                     "first_value": float(vals[bad[0]])}
        rows.append(CheckRow(name, CheckStatus.FAIL if bad.size else CheckStatus.PASS,
                             v, lim_v, op, unit, note, cond, **first))
    return rows


@_register("tracking error (samples)", "tracking error norm <= delta at every sample",
           "largest tracking error norm over the samples, m")
def check_tracking_samples(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                           plan: Any) -> list[CheckRow]:
    delta = lim.tracking_error_max_m
    cond = SafetyCondition.TRACKING
    track = log.get(TrackingErrorRecord.TOPIC)
    if track is None or not len(track):
        return [CheckRow("tracking error (samples)", CheckStatus.FAIL, None, delta, "<=",
                         "m", "no /control/tracking_error", cond)]
    norm = track.field(_TRACK.norm_m)
    ok = np.isfinite(norm)
    v = float(norm[ok].max()) if ok.any() else math.nan
    if delta is None:
        return [CheckRow("tracking error (samples)", CheckStatus.SKIP, v, None, "<=", "m",
                         _no_limit("delta", "--delta"), cond)]
    with np.errstate(invalid="ignore"):
        bad = np.nonzero(norm > delta)[0]
    first = {}
    if bad.size:
        first = {"first_t_s": int(track.t_ns[bad[0]]) / 1e9, "first_value": float(norm[bad[0]])}
    return [CheckRow(
        "tracking error (samples)", CheckStatus.FAIL if bad.size else CheckStatus.PASS,
        v, delta, "<=", "m",
        f"{bad.size} samples over, first at {_fmt_t(int(track.t_ns[bad[0]]))}"
        if bad.size else ("" if ok.any() else "no finite sample"), cond, **first)]


def _window_samples(log: FlightLogData) -> tuple[np.ndarray, np.ndarray, str]:
    """(t_ns, positions) of the finite /vehicle/state samples in the flight window."""
    state = log.get(VehicleStateRecord.TOPIC)
    if state is None or not len(state):
        return np.zeros(0, np.int64), np.zeros((0, 3)), "no samples"
    start_ns, end_ns = _mission_window(log)
    t = state.t_ns
    sel = np.ones(t.shape, bool)
    window = "all samples (no mission_start event)"
    if start_ns is not None:
        sel &= t >= start_ns
        window = ("offboard window" if flight_window(log)[2] is FlightKind.OFFBOARD
                  else "mission window")
        if end_ns is not None:
            sel &= t <= end_ns
    pts = state.field(_STATE.position_m)[sel]
    t = t[sel]
    finite = np.isfinite(pts).all(axis=1)
    return t[finite], pts[finite], window


def _logged_terrain(log: FlightLogData, terrain: TerrainBoxes | None) -> TerrainBoxes | None:
    """``terrain`` (--map), else the log's own /terrain/grid (in the log's frame)."""
    if terrain is None and log.has_topic("/terrain/grid") and len(log.topic("/terrain/grid")):
        return TerrainBoxes.from_grid_message(log.topic("/terrain/grid").messages[-1])
    return terrain


@_register("clearance",
           "distance from every sample of the flight window to the DSM cell boxes > epsilon, "
           "and every sample on the map",
           "smallest distance to the DSM boxes, m (--map, else the logged /terrain/grid)")
def check_clearance(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                    plan: Any) -> list[CheckRow]:
    eps = lim.epsilon_m
    cond = SafetyCondition.CLEARANCE
    terrain = _logged_terrain(log, terrain)
    if terrain is None:
        return [CheckRow("clearance", CheckStatus.SKIP, None, eps, ">", "m",
                         "no terrain: pass --map (no /terrain/grid in log)", cond)]
    if eps is None:
        return [CheckRow("clearance", CheckStatus.SKIP, None, None, ">", "m",
                         _no_limit("epsilon", "--epsilon"), cond)]
    t, pts, window = _window_samples(log)
    if not len(pts):
        return [CheckRow("clearance", CheckStatus.FAIL, None, eps, ">", "m",
                         f"no finite samples in the {window}", cond)]
    placed, how = terrain.points_from_log(log, pts)
    if placed is None:
        return [CheckRow("clearance", CheckStatus.SKIP, None, eps, ">", "m", how, cond)]
    radius = max(2.0 * eps, eps + 2.0 * terrain.resolution_m)
    dist, on_map = terrain.clearance(placed, radius)
    v = float(dist.min())
    n_off = int((~on_map).sum())
    bad = (dist <= eps) | ~on_map
    n_bad = int((dist <= eps).sum())
    detail = f"{window}, {len(pts)} samples, terrain {terrain.source}"
    if how:
        detail += f"; {how}"
    if v >= radius:
        detail += f"; >= {radius:g} m searched"
    if n_off:
        detail += f"; {n_off} samples off the map"
    if n_bad:
        detail += f"; {n_bad} samples within epsilon"
    first = {}
    if bad.any():
        k = int(np.argmax(bad))
        first = {"first_t_s": int(t[k]) / 1e9, "first_value": float(dist[k])}
    return [CheckRow("clearance", CheckStatus.FAIL if bad.any() else CheckStatus.PASS,
                     v, eps, ">", "m", detail, cond, **first)]


@_register("altitude AGL",
           "height above the DSM cell under every sample of the flight window <= the "
           "mission's max_altitude_agl (when configured)",
           "largest height above the DSM cell under the vehicle, m")
def check_altitude_agl(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                       plan: Any) -> list[CheckRow]:
    name, cond = "altitude AGL", SafetyCondition.ALTITUDE_AGL
    ceiling = lim.max_altitude_agl_m
    if ceiling is None:
        return [CheckRow(name, CheckStatus.NOT_APPLICABLE, None, None, "<=", "m",
                         "no max_altitude_agl configured (mission, plan or --max-altitude-agl)",
                         cond)]
    terrain = _logged_terrain(log, terrain)
    if terrain is None:
        return [CheckRow(name, CheckStatus.SKIP, None, ceiling, "<=", "m",
                         "no terrain: pass --map (no /terrain/grid in log)", cond)]
    t, pts, window = _window_samples(log)
    if not len(pts):
        return [CheckRow(name, CheckStatus.FAIL, None, ceiling, "<=", "m",
                         f"no finite samples in the {window}", cond)]
    placed, how = terrain.points_from_log(log, pts)
    if placed is None:
        return [CheckRow(name, CheckStatus.SKIP, None, ceiling, "<=", "m", how, cond)]
    agl = placed[:, 2] - terrain.elevation_under(placed)
    off = ~np.isfinite(agl)
    with np.errstate(invalid="ignore"):
        bad = off | (agl > ceiling)
    v = float(np.nanmax(agl)) if (~off).any() else math.nan
    detail = f"{window}, {len(pts)} samples, terrain {terrain.source}"
    if how:
        detail += f"; {how}"
    if off.any():
        detail += f"; {int(off.sum())} samples off the map"
    first = {}
    if bad.any():
        k = int(np.argmax(bad))
        detail += f"; {int(bad.sum())} samples over, first at {_fmt_t(int(t[k]))}"
        first = {"first_t_s": int(t[k]) / 1e9, "first_value": float(agl[k])}
    return [CheckRow(name, CheckStatus.FAIL if bad.any() else CheckStatus.PASS, v, ceiling,
                     "<=", "m", detail, cond, **first)]


def flown_kinematics(log: FlightLogData) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
    """The limited quantities at every /vehicle/state sample, or None without samples.

    Returns ``(t_ns, {limit name: values})``: horizontal ground speed ``|v_E, v_N|`` and
    climb ``v_U`` / descent ``-v_U`` rate (m/s) from the logged velocity, and the tilt of
    the body z axis from world up (degrees) from the logged Euler angles: for the 3-2-1
    (phi, theta, psi) convention ``b3 . e3 = cos(phi) cos(theta)``, the quantity the
    vehicle's monitor checks at every physics step. A non-finite sample gives NaN.
    """
    state = log.get(VehicleStateRecord.TOPIC)
    if state is None or not len(state):
        return None
    v = state.field(_STATE.velocity_m_s).reshape(len(state), 3)
    e = state.field(_STATE.euler_rad).reshape(len(state), 3)
    with np.errstate(invalid="ignore"):
        cos_tilt = np.clip(np.cos(e[:, 0]) * np.cos(e[:, 1]), -1.0, 1.0)
    return state.t_ns, {
        "horizontal_speed_max_m_s": np.hypot(v[:, 0], v[:, 1]),
        "climb_rate_max_m_s": v[:, 2],
        "descent_rate_max_m_s": -v[:, 2],
        "tilt_max_deg": np.degrees(np.arccos(cos_tilt)),
    }


def kinematic_check_name(limit: str) -> str:
    """The registered check (and row) of a kinematic limit (a KINEMATIC_LIMIT_NAMES entry)."""
    return _KINEMATIC[limit].row


def _kinematic_check(name: str) -> CheckFunction:
    spec = _KINEMATIC[name]

    def run(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
            plan: Any) -> list[CheckRow]:
        limit = getattr(lim, name)
        row = partial(CheckRow, spec.row, limit=limit, op="<=", unit=spec.unit,
                      condition=spec.condition)
        if limit is None:
            return [row(status=CheckStatus.NOT_APPLICABLE,
                        detail=f"no {spec.label} configured (mission [limits], plan or "
                        f"{spec.flag})")]
        flown = flown_kinematics(log)
        if flown is None:
            return [row(status=CheckStatus.SKIP, detail="no /vehicle/state samples")]
        t, values = flown[0], flown[1][name]
        ok = np.isfinite(values)
        if not ok.any():
            return [row(status=CheckStatus.SKIP, detail="no finite /vehicle/state sample")]
        # the monitor's reports of this kind: maxima between samples (every physics step)
        viol = log.get(SafetyViolationRecord.TOPIC)
        vt = np.zeros(0, np.int64)
        vv = np.zeros(0)
        if viol is not None and len(viol):
            mine = [k for k, m in enumerate(viol.messages)
                    if m.get(_VIOLATION.kind) == spec.violation
                    and _number(m.get(_VIOLATION.value)) is not None]
            vt = np.asarray(viol.t_ns, dtype=np.int64)[mine]
            vv = np.array([_number(viol.messages[k].get(_VIOLATION.value)) for k in mine],
                          dtype=float)
        worst = max(0.0, float(values[ok].max()), float(vv.max()) if vv.size else 0.0)
        with np.errstate(invalid="ignore"):
            bad = np.nonzero(values > limit)[0]
        bad_v = np.nonzero(vv > limit)[0]
        detail = f"{int(ok.sum())} samples of /vehicle/state" + (
            ", tilt of body z from the logged Euler angles" if name == "tilt_max_deg" else "")
        if vt.size:
            detail += f"; {vt.size} /safety/violations of {spec.violation}"
        first: dict[str, float] = {}
        candidates = ([(int(t[bad[0]]), float(values[bad[0]]))] if bad.size else []) + (
            [(int(vt[bad_v[0]]), float(vv[bad_v[0]]))] if bad_v.size else [])
        if candidates:
            t0, v0 = min(candidates)
            first = {"first_t_s": t0 / 1e9, "first_value": v0}
            over = f"{bad.size} samples over" + (f", {bad_v.size} monitor reports over"
                                                   if bad_v.size else "")
            detail = f"{over}, first at {_fmt_t(t0)}; " + detail
        return [row(status=CheckStatus.FAIL if candidates else CheckStatus.PASS, value=worst,
                    detail=detail, **first)]

    return run


for _name in KINEMATIC_LIMIT_NAMES:
    _register(_KINEMATIC[_name].row,
              f"{_KINEMATIC[_name].row} <= {_KINEMATIC[_name].label} at every /vehicle/state "
              "sample and in every monitor report (when configured)",
              f"largest flown {_KINEMATIC[_name].row}, {_KINEMATIC[_name].unit}"
              + (" (body z from world up, from the logged Euler angles)"
                 if _name == "tilt_max_deg" else ""))(_kinematic_check(_name))


def _arrivals(log: FlightLogData, lim: CheckLimits, plan: Any | None
              ) -> tuple[list[PlannedWaypoint], list[WaypointArrival], str]:
    wps, wp_start, wp_source = planned_waypoints(log, plan)
    arrivals = (waypoint_arrivals(log, wps, wp_start, lim.tracking_error_max_m) if wps
                else [])
    return wps, arrivals, wp_source


@_register("waypoints",
           "each planned waypoint reached within delta, at its planned time t_n after the "
           "mission start within max(time_tolerance_s, time_tolerance_rel * t_n)",
           "distance at arrival, m, and |flown - planned| arrival time, s, per waypoint")
def check_waypoints(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                    plan: Any) -> list[CheckRow]:
    delta = lim.tracking_error_max_m
    wps, arrivals, wp_source = _arrivals(log, lim, plan)
    rows = []
    if not wps:
        rows.append(CheckRow("waypoints", CheckStatus.SKIP,
                             detail="no plan: pass --plan (no /mission/plan in log)"))
    for a in arrivals:
        w = a.waypoint
        label = f"waypoint {w.index}" + (f" (seq {w.seq})" if w.seq is not None else "")
        if delta is None:
            rows.append(CheckRow(f"{label} reached", CheckStatus.SKIP, a.distance_m, None, "<=",
                                 "m", "no delta"))
        else:
            ok = math.isfinite(a.distance_m) and a.distance_m <= delta
            rows.append(CheckRow(f"{label} reached", CheckStatus.PASS if ok else
                                 CheckStatus.FAIL, a.distance_m, delta, "<=", "m",
                                 f"{a.source} ({wp_source})"))
        tol = lim.time_tolerance(a.planned_t_s)
        err = a.time_error_s
        ok = err is not None and abs(err) <= tol
        rows.append(CheckRow(
            f"{label} arrival time", CheckStatus.PASS if ok else CheckStatus.FAIL,
            None if err is None else abs(err), tol, "<=", "s",
            f"planned {a.planned_t_s:.3f} s, flown "
            + ("-" if a.flown_t_s is None else f"{a.flown_t_s:.3f} s")
            + " after mission start"))
    return rows


@_register("mission complete",
           "a mission_complete event (offboard: the stream ended within delta of the goal)",
           "number of mission_complete events (offboard: distance to the goal at the end, m)")
def check_mission_complete(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                           plan: Any) -> list[CheckRow]:
    complete = [e for e in log.events if e.event == "mission_complete"]
    kind = flight_window(log)[2]
    if kind is FlightKind.OFFBOARD and not complete:
        wps, _, _ = planned_waypoints(log, plan)
        return [_offboard_completion(log, wps, lim.tracking_error_max_m)]
    return [CheckRow("mission complete", CheckStatus.PASS if complete else
                     CheckStatus.FAIL, float(len(complete)), 1.0, ">=", "events",
                     _fmt_t(complete[0].t_ns) if complete else "no mission_complete event")]


@_register("no NaN", "every numeric field of the per-sample topics is finite (no null)",
           "number of samples with a non-finite value, summed over fields")
def check_no_nan(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                 plan: Any) -> list[CheckRow]:
    n_nan = 0
    first_nan: int | None = None
    looked = 0
    for topic, names in NAN_CHECKED_FIELDS.items():
        td = log.get(topic)
        if td is None or not len(td):
            continue
        looked += 1
        for name in names:
            vals = td.field(name).reshape(len(td), -1)
            bad = ~np.isfinite(vals).all(axis=1)
            if bad.any():
                n_nan += int(bad.sum())
                t_bad = int(td.t_ns[np.argmax(bad)])
                first_nan = t_bad if first_nan is None else min(first_nan, t_bad)
    if not looked:
        return [CheckRow("no NaN", CheckStatus.SKIP, None, 0.0, "==", "values",
                         "no per-sample topic in the log")]
    return [CheckRow("no NaN", CheckStatus.FAIL if n_nan else CheckStatus.PASS,
                     float(n_nan), 0.0, "==", "values",
                     f"first at {_fmt_t(first_nan)}" if first_nan is not None else "",
                     first_t_s=None if first_nan is None else first_nan / 1e9)]


@_register("no gaps in /vehicle/state",
           "no spacing of /vehicle/state samples over 2 sample periods",
           "largest spacing between consecutive samples, s")
def check_gaps(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
               plan: Any) -> list[CheckRow]:
    state = log.get(VehicleStateRecord.TOPIC)
    if state is None or len(state) <= 1:
        return [CheckRow("no gaps in /vehicle/state", CheckStatus.FAIL, None, None, "<=",
                         "s", "fewer than 2 samples")]
    dt = np.diff(state.t_ns) / 1e9
    period = lim.sample_period_s
    note = ""
    if period is None:
        period = float(np.median(dt))
        note = "sample period = median spacing (none in metadata); "
    worst = float(dt.max())
    bad = np.nonzero(dt > 2.0 * period + 1e-9)[0]
    return [CheckRow(
        "no gaps in /vehicle/state", CheckStatus.FAIL if bad.size else CheckStatus.PASS,
        worst, 2.0 * period, "<=", "s",
        note + (f"{bad.size} gaps, first after {_fmt_t(int(state.t_ns[bad[0]]))}"
                if bad.size else ""))]


@_register("log_time monotonic per topic",
           "log_time never decreases within a topic, in file order",
           "number of decreases, summed over topics")
def check_monotonic(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                    plan: Any) -> list[CheckRow]:
    bad_topics = {k: v for k, v in log.order_violations.items() if v}
    return [CheckRow(
        "log_time monotonic per topic", CheckStatus.FAIL if bad_topics else CheckStatus.PASS,
        float(sum(bad_topics.values())), 0.0, "==", "decreases",
        ", ".join(f"{k} ({v})" for k, v in sorted(bad_topics.items())))]


@_register("fence",
           "every /vehicle/state sample keeps the fence the log recorded in force at its time "
           "(/mission/fence: inside every inclusion zone, outside every exclusion zone, not "
           "above the ceiling)",
           "samples outside the fence")
def check_fence(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                plan: Any) -> list[CheckRow]:
    from qpsfly.protocol.local_fence import LocalFence

    name = "fence"
    fences = log.get(MissionFenceRecord.TOPIC)
    if fences is None or not len(fences):
        return [CheckRow(name, CheckStatus.NOT_APPLICABLE, None, 0.0, "==", "samples",
                         "no fence recorded (no /mission/fence)")]
    try:
        zones = [LocalFence.from_payload(m) for m in fences.messages]
    except (KeyError, TypeError, ValueError) as exc:
        raise LogError(f"/mission/fence: malformed fence ({type(exc).__name__}: {exc})") \
            from None
    if all(z.is_empty for z in zones):
        return [CheckRow(name, CheckStatus.NOT_APPLICABLE, None, 0.0, "==", "samples",
                         "the recorded fence has no zone and no ceiling")]
    state = log.get(VehicleStateRecord.TOPIC)
    if state is None or not len(state):
        return [CheckRow(name, CheckStatus.SKIP, None, 0.0, "==", "samples", "no samples")]
    t = state.t_ns
    pts = state.field(_STATE.position_m)
    # each sample against the fence in force at its time (the last one logged before it)
    which = np.searchsorted(np.asarray(fences.t_ns), t, side="right") - 1
    bad = np.zeros(t.shape, bool)
    for k, zone in enumerate(zones):
        sel = which == k
        if sel.any() and not zone.is_empty:
            bad[sel] = ~zone.inside(pts[sel])
    n = int((which >= 0).sum())
    detail = f"{n} samples under {len(zones)} recorded fence(s)"
    first = {}
    if bad.any():
        k = int(np.argmax(bad))
        why = zones[int(which[k])].breach(pts[k]) or "not finite"
        detail += f"; {int(bad.sum())} outside, first at {_fmt_t(int(t[k]))}: {why}"
        first = {"first_t_s": int(t[k]) / 1e9, "first_value": 1.0}  # 1 = outside
    return [CheckRow(name, CheckStatus.FAIL if bad.any() else CheckStatus.PASS,
                     float(bad.sum()), 0.0, "==", "samples", detail, **first)]


@_register("no /safety/violations", "the vehicle's monitor logged no /safety/violations",
           "number of /safety/violations messages")
def check_violations(log: FlightLogData, lim: CheckLimits, terrain: TerrainBoxes | None,
                     plan: Any) -> list[CheckRow]:
    viol = log.get(SafetyViolationRecord.TOPIC)
    n_viol = len(viol) if viol is not None else 0
    if not n_viol and not any(log.has_topic(t) and len(log.topic(t)) for t in SAMPLE_TOPICS):
        # no samples: no sign the vehicle's monitor was running, so its silence proves nothing
        return [CheckRow("no /safety/violations", CheckStatus.SKIP, None, 0.0, "==",
                         "messages", "no per-sample topic in the log")]
    kinds = sorted({str(m.get(_VIOLATION.kind)) for m in viol.messages}) if n_viol else []
    return [CheckRow(
        "no /safety/violations", CheckStatus.FAIL if n_viol else CheckStatus.PASS,
        float(n_viol), 0.0, "==", "messages",
        (f"kinds: {', '.join(kinds)}; first at {_fmt_t(int(viol.t_ns[0]))}") if n_viol
        else "", first_t_s=int(viol.t_ns[0]) / 1e9 if n_viol else None,
        first_value=_number(viol.messages[0].get(_VIOLATION.value)) if n_viol else None)]


def check_log(
    log: FlightLogData,
    *,
    plan: Any | None = None,
    terrain: TerrainBoxes | None = None,
    limits: CheckLimits | None = None,
    checks: Sequence[Check] | None = None,
) -> CheckReport:
    """Run every registered check (:data:`CHECKS`, or ``checks``) on a log (module docs).

    ``limits`` default to :meth:`CheckLimits.from_log` with ``plan``. The report's
    required conditions are the paper's three and, when configured, max_altitude_agl and
    each kinematic limit (horizontal speed, climb rate, descent rate, tilt).
    """
    lim = limits if limits is not None else CheckLimits.from_log(log, plan)
    rows: list[CheckRow] = []
    for c in (CHECKS if checks is None else checks):
        rows.extend(c(log, lim, terrain, plan))
    _, arrivals, _ = _arrivals(log, lim, plan)
    conditions = PAPER_CONDITIONS + ((SafetyCondition.ALTITUDE_AGL,)
                                     if lim.max_altitude_agl_m is not None else ()) + tuple(
        _KINEMATIC[k].condition for k in KINEMATIC_LIMIT_NAMES if getattr(lim, k) is not None)
    return CheckReport(str(log.path), tuple(rows), lim, log.recovery, tuple(arrivals),
                       conditions)

"""The Plan: timed waypoints, the one value every later stage consumes.

:meth:`Plan.to_dict` / :meth:`Plan.from_dict` are the ``plan.json`` layout; the file itself
is read and written by :mod:`qpsfly.formats.plan_json`::

    {"origin": {"lat", "lon", "alt"},
     "waypoints": [{"lat", "lon", "alt_amsl", "x", "y", "z", "t"}, ...],
     "legs": [{"duration_s", "length_m", "max_rotor_speed", "max_tracking_error"
               [, "duration_ms"]}, ...],
     "trajectory": "full_stop" | "non_stop",
     "parameters": {...}, "control_law": "...",
     "timings": {"terrain_s", "spatial_s", "temporal_s"}, "expansions": N}

x, y, z are local ENU metres (z = AMSL, DESIGN.md); ``t`` is the arrival time t_n in
seconds with t_0 = 0, and ``legs[n].duration_s == t[n+1] - t[n]``.

``trajectory`` says what joins the waypoints (absent = ``full_stop``, the layout before it
existed). ``full_stop``: ``legs[n]`` is a sigma_3 leg from rest to rest. ``non_stop``: one
minimum-snap polynomial through all waypoints, at rest only at the ends
(:func:`qpsfly.dynamics.min_snap.min_snap_trajectory`); its inputs are the waypoints' x, y, z
exactly as written (already wire-quantised) and the integer ``legs[n].duration_ms``, so a
vehicle rebuilds the identical polynomial with
``min_snap_trajectory(positions, duration_ms / 1000)`` (:meth:`Plan.reference`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Any

import numpy as np

from qpsfly.errors import QpsflyError
from qpsfly.frames import GeoPoint, LocalFrame

if TYPE_CHECKING:
    from qpsfly.dynamics import ControlLaw, PiecewisePolynomial

__all__ = ["Leg", "Plan", "PlanError", "TrajectoryKind"]


class PlanError(QpsflyError):
    """A plan file is missing, malformed or inconsistent."""


class TrajectoryKind(str, Enum):
    """What joins a plan's waypoints."""

    #: The paper's sigma_3 legs, each from rest to rest.
    FULL_STOP = "full_stop"
    #: One minimum-snap polynomial through every waypoint, at rest only at the ends.
    NON_STOP = "non_stop"


@dataclass(frozen=True)
class Leg:
    """One sigma_3 leg between consecutive waypoints and what its timing test measured."""

    duration_s: float
    length_m: float
    max_rotor_speed: float = float("nan")
    max_tracking_error: float = float("nan")
    min_rotor_speed: float = float("nan")

    def to_dict(self) -> dict[str, float | None]:
        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            "duration_s": float(self.duration_s),
            "length_m": float(self.length_m),
            "max_rotor_speed": num(self.max_rotor_speed),
            "max_tracking_error": num(self.max_tracking_error),
            "min_rotor_speed": num(self.min_rotor_speed),
        }


@dataclass(frozen=True)
class Plan:
    """Timed waypoints in the local ENU frame of ``origin``.

    Attributes
    ----------
    origin : GeoPoint
        Origin of the local frame.
    positions_enu : ndarray, shape (N, 3)
        Waypoints p̄_n, metres, local ENU (z AMSL).
    arrival_times_s : ndarray, shape (N,)
        t_n, seconds, t_0 = 0, strictly increasing.
    legs : tuple of Leg, length N - 1
        For ``NON_STOP`` every duration is a whole number of milliseconds.
    trajectory : TrajectoryKind
        Full-stop sigma_3 legs (the default) or one non-stop min-snap curve.
    control_law : ControlLaw
        The control law the timing was computed for (None or its value at construction:
        ``ControlLaw.SNAP_FEEDFORWARD`` or that member; always the enum afterwards).
    parameters : dict
        Everything needed to reproduce the plan (mission summary, QPS, limits).
    timings : dict
        Wall time per stage: ``terrain_s``, ``spatial_s``, ``temporal_s``.
    expansions : int
        A* node expansions.
    """

    origin: GeoPoint
    positions_enu: np.ndarray
    arrival_times_s: np.ndarray
    legs: tuple[Leg, ...] = ()
    control_law: ControlLaw | None = None
    parameters: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    expansions: int = 0
    trajectory: TrajectoryKind = TrajectoryKind.FULL_STOP

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "trajectory", TrajectoryKind(self.trajectory))
        except ValueError:
            names = ", ".join(k.value for k in TrajectoryKind)
            raise PlanError(f"unknown trajectory kind {self.trajectory!r} ({names})") from None
        pos = np.asarray(self.positions_enu, dtype=float)
        t = np.asarray(self.arrival_times_s, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 2:
            raise PlanError(f"plan needs at least 2 waypoints of 3 coordinates, got {pos.shape}")
        if t.shape != (pos.shape[0],):
            raise PlanError(f"plan has {pos.shape[0]} waypoints but {t.shape} arrival times")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(t))):
            raise PlanError("plan waypoints and times must be finite")
        if abs(t[0]) > 1e-9 or np.any(np.diff(t) <= 0):
            raise PlanError("plan arrival times must start at 0 and strictly increase")
        if self.legs and len(self.legs) != pos.shape[0] - 1:
            raise PlanError(f"plan has {len(self.legs)} legs for {pos.shape[0]} waypoints")
        object.__setattr__(self, "control_law", _control_law(self.control_law))
        pos.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "positions_enu", pos)
        object.__setattr__(self, "arrival_times_s", t)
        if self.trajectory is TrajectoryKind.NON_STOP and self.legs:
            ms = np.array([leg.duration_s * 1000.0 for leg in self.legs])
            if np.any(np.abs(ms - np.round(ms)) > 1e-6) or np.any(np.round(ms) < 1):
                raise PlanError("a non-stop plan's leg durations must be whole milliseconds")
        if not self.legs:
            object.__setattr__(
                self,
                "legs",
                tuple(
                    Leg(float(d), float(L))
                    for d, L in zip(np.diff(t), np.linalg.norm(np.diff(pos, axis=0), axis=1))
                ),
            )

    # -- derived ----------------------------------------------------------------------
    @property
    def frame(self) -> LocalFrame:
        return LocalFrame(self.origin)

    @property
    def n_waypoints(self) -> int:
        return int(self.positions_enu.shape[0])

    @property
    def durations_s(self) -> np.ndarray:
        """T_n = t_{n+1} - t_n, shape (N-1,); for a non-stop plan the legs' exact
        millisecond durations (what the polynomial is built from)."""
        if self.trajectory is TrajectoryKind.NON_STOP:
            return self.durations_ms() / 1000.0
        return np.diff(self.arrival_times_s)

    def durations_ms(self) -> np.ndarray:
        """Leg durations as whole milliseconds, int64 (N-1,)."""
        return np.array([round(leg.duration_s * 1000.0) for leg in self.legs], dtype=np.int64)

    def reference(self) -> PiecewisePolynomial:
        """The reference p(t) the plan was certified with, from t = 0.

        ``FULL_STOP``: sigma_3 legs through the timed waypoints; ``NON_STOP``:
        ``min_snap_trajectory(positions_enu, durations_ms / 1000)``.
        """
        from qpsfly.dynamics import PiecewisePolynomial
        from qpsfly.dynamics.min_snap import min_snap_trajectory

        if self.trajectory is TrajectoryKind.NON_STOP:
            return min_snap_trajectory(self.positions_enu, self.durations_ms() / 1000.0)
        return PiecewisePolynomial.from_waypoints(self.positions_enu, self.arrival_times_s)

    @property
    def lengths_m(self) -> np.ndarray:
        """L_n, shape (N-1,)."""
        return np.linalg.norm(np.diff(self.positions_enu, axis=0), axis=1)

    @property
    def total_time_s(self) -> float:
        return float(self.arrival_times_s[-1])

    @property
    def path_length_m(self) -> float:
        return float(self.lengths_m.sum())

    def geodetic(self) -> np.ndarray:
        """Waypoints as (lat_deg, lon_deg, alt_m AMSL), shape (N, 3)."""
        p = self.positions_enu
        lat, lon, alt = self.frame.enu_to_geodetic(p[:, 0], p[:, 1], p[:, 2])
        return np.stack([lat, lon, alt], axis=1)

    # -- JSON ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        geo = self.geodetic()
        return {
            "origin": {
                "lat": self.origin.lat_deg,
                "lon": self.origin.lon_deg,
                "alt": self.origin.alt_m,
            },
            "waypoints": [
                {
                    "lat": float(g[0]),
                    "lon": float(g[1]),
                    "alt_amsl": float(g[2]),
                    "x": float(p[0]),
                    "y": float(p[1]),
                    "z": float(p[2]),
                    "t": float(t),
                }
                for g, p, t in zip(geo, self.positions_enu, self.arrival_times_s)
            ],
            "legs": self._legs_dicts(),
            "trajectory": self.trajectory.value,
            "parameters": self.parameters,
            "control_law": self.control_law.value,
            "timings": dict(self.timings),
            "expansions": int(self.expansions),
        }

    def _legs_dicts(self) -> list[dict[str, Any]]:
        out = [leg.to_dict() for leg in self.legs]
        if self.trajectory is TrajectoryKind.NON_STOP:
            for leg, ms in zip(out, self.durations_ms()):
                leg["duration_ms"] = int(ms)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, where: str = "plan") -> Plan:
        try:
            o = d["origin"]
            origin = GeoPoint(float(o["lat"]), float(o["lon"]), float(o.get("alt", 0.0)))
            wps = d["waypoints"]
            pos = np.array([[w["x"], w["y"], w["z"]] for w in wps], dtype=float)
            t = np.array([w["t"] for w in wps], dtype=float)
            kind = d.get("trajectory", TrajectoryKind.FULL_STOP.value)
            non_stop = kind == TrajectoryKind.NON_STOP.value
            ms = [leg.get("duration_ms") if isinstance(leg, dict) else None
                  for leg in d.get("legs", [])]
            if non_stop and not (ms and all(isinstance(v, int) and not isinstance(v, bool)
                                            for v in ms)):
                # the vehicle builds the polynomial from these: no float may stand in
                raise PlanError("a non-stop plan needs an integer duration_ms on every leg")
            legs = tuple(
                Leg(
                    # a non-stop polynomial is built from the integer milliseconds
                    int(leg["duration_ms"]) / 1000.0 if non_stop else float(leg["duration_s"]),
                    float(leg["length_m"]),
                    _num(leg.get("max_rotor_speed")),
                    _num(leg.get("max_tracking_error")),
                    _num(leg.get("min_rotor_speed")),
                )
                for leg in d.get("legs", [])
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise PlanError(f"{where}: malformed plan ({type(exc).__name__}: {exc})") from None
        except QpsflyError as exc:
            raise PlanError(f"{where}: {exc}") from None
        try:
            return cls(
                origin=origin,
                positions_enu=pos,
                arrival_times_s=t,
                legs=legs,
                control_law=d.get("control_law"),
                parameters=dict(d.get("parameters", {})),
                timings=dict(d.get("timings", {})),
                expansions=int(d.get("expansions", 0)),
                trajectory=kind,
            )
        except PlanError as exc:
            raise PlanError(f"{where}: {exc}") from None


def _control_law(value: Any) -> ControlLaw:
    """``value`` as a ControlLaw (None: the default law), or PlanError."""
    # Imported here, not at the top: qpsfly.dynamics loads numba and scipy.signal, and
    # `qpsfly --help` loads this module (cli.demo -> app.demo -> formats.plan_json); at the
    # top it took `qpsfly --help` from 0.2 s to 1.1 s (measured).
    from qpsfly.dynamics import ControlLaw

    if value is None:
        return ControlLaw.SNAP_FEEDFORWARD
    try:
        return ControlLaw(value)
    except ValueError:
        names = ", ".join(law.value for law in ControlLaw)
        raise PlanError(f"unknown control law {value!r} ({names})") from None


def _num(v: Any) -> float:
    return float("nan") if v is None else float(v)

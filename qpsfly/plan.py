"""The Plan: timed waypoints, the one value every later stage consumes.

:meth:`Plan.to_dict` / :meth:`Plan.from_dict` are the ``plan.json`` layout; the file itself
is read and written by :mod:`qpsfly.formats.plan_json`::

    {"origin": {"lat", "lon", "alt"},
     "waypoints": [{"lat", "lon", "alt_amsl", "x", "y", "z", "t"}, ...],
     "legs": [{"duration_s", "length_m", "max_rotor_speed", "max_tracking_error"}, ...],
     "parameters": {...}, "control_law": "...",
     "timings": {"terrain_s", "spatial_s", "temporal_s"}, "expansions": N}

x, y, z are local ENU metres (z = AMSL, DESIGN.md); ``t`` is the arrival time t_n in
seconds with t_0 = 0. ``legs[n]`` joins waypoint n to n+1 with a sigma_3 full stop at both
ends, so ``legs[n].duration_s == t[n+1] - t[n]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from qpsfly.errors import QpsflyError
from qpsfly.frames import GeoPoint, LocalFrame

if TYPE_CHECKING:
    from qpsfly.dynamics import ControlLaw

__all__ = ["Leg", "Plan", "PlanError"]


class PlanError(QpsflyError):
    """A plan file is missing, malformed or inconsistent."""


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

    def __post_init__(self) -> None:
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
        """T_n = t_{n+1} - t_n, shape (N-1,)."""
        return np.diff(self.arrival_times_s)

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
            "legs": [leg.to_dict() for leg in self.legs],
            "parameters": self.parameters,
            "control_law": self.control_law.value,
            "timings": dict(self.timings),
            "expansions": int(self.expansions),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, where: str = "plan") -> Plan:
        try:
            o = d["origin"]
            origin = GeoPoint(float(o["lat"]), float(o["lon"]), float(o.get("alt", 0.0)))
            wps = d["waypoints"]
            pos = np.array([[w["x"], w["y"], w["z"]] for w in wps], dtype=float)
            t = np.array([w["t"] for w in wps], dtype=float)
            legs = tuple(
                Leg(
                    float(leg["duration_s"]),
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

"""Assertions on a flight log that read like the paper's safety conditions.

::

    from qpsfly.testing.assertions import assert_log

    (assert_log(log)
        .rotor_speeds_below(400.0)
        .tracking_error_below(0.35)
        .clearance_above(elevation_map, 0.65)
        .reached(plan, within_s=0.1)
        .within_limits()
        .topic_rate("/vehicle/state", at_least_hz=50))

Each assertion runs the same registered check that ``qpsfly check`` runs
(:mod:`qpsfly.telemetry.check`), with the limit given here, and raises
:class:`LogAssertionError` naming the first violating sample -- its simulated time, its value
and the limit -- or saying what could not be measured (an assertion that measured nothing
fails: it never passes by default).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from qpsfly.errors import LogError
from qpsfly.telemetry.check import (
    KINEMATIC_LIMIT_NAMES,
    CheckLimits,
    CheckRow,
    CheckStatus,
    TerrainBoxes,
    get_check,
    kinematic_check_name,
)
from qpsfly.telemetry.reader import FlightLogData

__all__ = ["LogAssertionError", "LogAssertions", "assert_log"]


class LogAssertionError(AssertionError):
    """A flight log broke an asserted condition (the message names the first sample)."""


def assert_log(log: FlightLogData) -> LogAssertions:
    """Start a chain of assertions on ``log`` (an opened :class:`FlightLogData`)."""
    return LogAssertions(log)


def _fmt(v: float | None, unit: str) -> str:
    if v is None or not math.isfinite(v):
        return "nothing measured"
    return f"{v:.6g} {unit}".rstrip()


class LogAssertions:
    """Chainable assertions on one log; every method returns ``self`` when it holds."""

    def __init__(self, log: FlightLogData) -> None:
        self.log = log

    # -- the paper's three conditions ------------------------------------------------------
    def rotor_speeds_below(self, limit_rad_s: float) -> LogAssertions:
        """Every sampled and every physics-step rotor speed <= ``limit_rad_s`` (s_max)."""
        lim = CheckLimits(rotor_speed_max_rad_s=float(limit_rad_s))
        rows = self._rows("rotor speed (samples)", lim) + self._rows("every physics step", lim)
        self._require([r for r in rows if r.name.startswith("rotor speed max")],
                      f"rotor speeds below {limit_rad_s:g} rad/s")
        return self

    def tracking_error_below(self, limit_m: float) -> LogAssertions:
        """Every sampled and every physics-step tracking error <= ``limit_m`` (delta)."""
        lim = CheckLimits(tracking_error_max_m=float(limit_m))
        rows = (self._rows("tracking error (samples)", lim)
                + self._rows("every physics step", lim))
        self._require([r for r in rows if r.name.startswith("tracking error")],
                      f"tracking error below {limit_m:g} m")
        return self

    def clearance_above(self, elevation_map: Any, epsilon_m: float) -> LogAssertions:
        """Every sample of the flight window farther than ``epsilon_m`` from the DSM.

        ``elevation_map`` is a :class:`qpsfly.terrain.ElevationMap`, or None to use the
        log's own ``/terrain/grid``.
        """
        terrain = (None if elevation_map is None
                   else TerrainBoxes.from_map(elevation_map, "the given map"))
        rows = self._rows("clearance", CheckLimits(epsilon_m=float(epsilon_m)), terrain)
        self._require(rows, f"clearance above {epsilon_m:g} m")
        return self

    # -- the mission's kinematic limits -------------------------------------------------
    def within_limits(self) -> LogAssertions:
        """Every kinematic limit the log records (horizontal speed, climb and descent rate,
        m/s; tilt, deg) held at every /vehicle/state sample and in every monitor report.

        The rows of ``qpsfly check`` (one per limit; the limits recorded as the check reads
        them, the strictest where the log's places disagree). A limit not configured is
        not checked; a log that configures none, or a configured limit that could not be
        measured, fails the assertion.
        """
        try:
            lim = CheckLimits.from_log(self.log)
        except LogError as exc:
            raise LogAssertionError(str(exc)) from None
        rows = [row for name in KINEMATIC_LIMIT_NAMES
                for row in self._rows(kinematic_check_name(name), lim)
                if row.status is not CheckStatus.NOT_APPLICABLE]
        configured = ", ".join(f"{r.name} <= {r.limit:g} {r.unit}" for r in rows)
        self._require(rows, f"within the log's limits ({configured or 'none configured'})")
        return self

    # -- mission ------------------------------------------------------------------------
    def reached(self, plan: Any, within_s: float = 0.1,
                within_m: float | None = None) -> LogAssertions:
        """Every waypoint of ``plan`` reached, at its planned time +- ``within_s``.

        Times count from the log's mission start event. The distance bound is ``within_m``,
        else the log's own tracking bound delta.
        """
        delta = within_m if within_m is not None else self.log.limits().get(
            "tracking_error_max_m")
        lim = CheckLimits(tracking_error_max_m=delta, time_tolerance_s=float(within_s),
                          time_tolerance_rel=0.0)
        rows = [r for r in self._rows("waypoints", lim, plan=plan)]
        self._require(rows, f"every waypoint reached within {within_s:g} s")
        return self

    def topic_rate(self, topic: str, at_least_hz: float) -> LogAssertions:
        """No gap between consecutive messages of ``topic`` longer than 1/``at_least_hz``.

        Simulated time (log_time); the first gap too long is named.
        """
        td = self._topic(topic)
        if len(td) < 2:
            raise LogAssertionError(f"{topic}: {len(td)} message(s), no rate to measure")
        t = td.t_ns / 1e9
        gaps = np.diff(t)
        limit = 1.0 / float(at_least_hz)
        bad = np.nonzero(gaps > limit + 1e-9)[0]
        if bad.size:
            k = int(bad[0])
            raise LogAssertionError(
                f"{topic} below {at_least_hz:g} Hz: {gaps[k]:.6g} s between messages at "
                f"t = {t[k]:.3f} s and {t[k + 1]:.3f} s (limit {limit:.6g} s; "
                f"{bad.size} gaps too long)")
        return self

    # -- helpers ----------------------------------------------------------------------------
    def _topic(self, topic: str):
        try:
            return self.log.topic(topic)
        except LogError as exc:
            raise LogAssertionError(str(exc)) from None

    def _rows(self, check: str, limits: CheckLimits, terrain: TerrainBoxes | None = None,
              plan: Any | None = None) -> list[CheckRow]:
        try:
            return get_check(check)(self.log, limits, terrain, plan)
        except LogError as exc:
            raise LogAssertionError(str(exc)) from None

    def _require(self, rows: list[CheckRow], what: str) -> None:
        if not rows:
            raise LogAssertionError(f"{what}: nothing in the log to check")
        for row in rows:
            if row.status is CheckStatus.FAIL:
                raise LogAssertionError(f"{what}: {self._describe(row)}")
        for row in rows:
            if row.status is not CheckStatus.PASS or row.value is None or not (
                    math.isfinite(row.value)):
                raise LogAssertionError(f"{what}: not measured ({row.name}: "
                                        f"{row.detail or 'no value'})")

    @staticmethod
    def _describe(row: CheckRow) -> str:
        first_t, first_v = row.first_t_s, row.first_value
        limit = _fmt(row.limit, row.unit)
        if first_t is not None and first_v is not None:
            return (f"{row.name}: {_fmt(first_v, row.unit)} at t = {first_t:.3f} s, limit "
                    f"{row.op} {limit} (worst {_fmt(row.value, row.unit)}; {row.detail})")
        return (f"{row.name}: {_fmt(row.value, row.unit)}, limit {row.op} {limit}"
                + (f" ({row.detail})" if row.detail else ""))

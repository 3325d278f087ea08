"""Commander: the flight mode, arming checks and the GCS failsafe, as typed outcomes.

Pure (no sockets, no clock of its own): every call gets the sim time and, for the GCS
heartbeat, the wall time (seconds) it should use. What a decision *does* to the vehicle
(a route, a landing, a brake) is :class:`sim.vehicle.Vehicle`'s; what the answer is
(MAV_RESULT plus a reason) is decided here.

* Modes: ArduCopter custom modes STABILIZE 0, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9
  (:class:`qpsfly.protocol.enums.CopterMode`); another number is DENIED, AUTO without a
  flyable mission FAILED. The current mode again is ACCEPTED and changes nothing (as in
  ArduPilot): a ground station retrying a DO_SET_MODE whose ACK it lost must not restart
  the route, the landing or the brake the mode is flying.
* AUTO from the ground needs a takeoff (ArduCopter's ModeAuto): entering AUTO armed on the
  ground, arming in AUTO or MISSION_START armed on the ground, with a mission whose first
  NAV item from the current seq is not a NAV_TAKEOFF, is FAILED with "Auto: Missing Takeoff
  Cmd" (:func:`starts_with_takeoff`).
* Arming is refused (FAILED, with a "PreArm: ..." reason) in RTL/LAND, in AUTO without a
  mission and when not on the ground. Disarming in the air is refused (FAILED) unless
  forced (COMPONENT_ARM_DISARM param2 = 21196).
* GCS failsafe: once a GCS heartbeat has been seen, losing it for ``gcs_timeout_s`` wall
  seconds while armed in AUTO or GUIDED -> LOITER, then LAND after ``failsafe_loiter_s``
  sim seconds (unless the mode changed or the vehicle disarmed meanwhile).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from qpsfly.protocol.enums import MAV_CMD_NAV_TAKEOFF, MavResult, mavlink
from qpsfly.protocol.enums import CopterMode as Mode

__all__ = ["FORCE_DISARM_MAGIC", "MISSING_TAKEOFF", "Commander", "Failsafe", "Outcome",
           "starts_with_takeoff"]

FORCE_DISARM_MAGIC = 21196

#: ArduCopter's words (ModeAuto::init) for AUTO from the ground without a takeoff.
MISSING_TAKEOFF = "Auto: Missing Takeoff Cmd"

#: ArduPilot's NAV commands are the ids up to MAV_CMD_NAV_LAST (AP_Mission::is_nav_cmd).
_NAV_LAST = 95
_TAKEOFF_COMMANDS = frozenset({MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_VTOL_TAKEOFF})


def starts_with_takeoff(items: Iterable, seq: int) -> bool:
    """Whether the first NAV item at or after ``seq`` (at least 1: 0 is home) is a takeoff.

    Parameters
    ----------
    items : iterable of MissionItem
        The mission (item 0 is home).
    seq : int
        The seq AUTO would start at.
    """
    start = max(int(seq), 1)
    for item in sorted(items, key=lambda it: it.seq):
        if item.seq >= start and item.mission_type == 0 and item.command <= _NAV_LAST:
            return item.command in _TAKEOFF_COMMANDS
    return False


@dataclass(frozen=True)
class Outcome:
    """The answer to a request: the MAV_RESULT of its COMMAND_ACK and why.

    It unpacks as ``(result, text)`` for callers of the former tuple API.
    """

    result: MavResult
    text: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == MavResult.ACCEPTED

    def __iter__(self):
        return iter((self.result, self.text))

    def __getitem__(self, i: int):
        return (self.result, self.text)[i]


ACCEPTED = Outcome(MavResult.ACCEPTED)


@dataclass(frozen=True)
class Failsafe:
    """A failsafe to apply now: the STATUSTEXT/event text and the mode it switches to."""

    text: str
    mode: Mode


class Commander:
    """The mode and the GCS-failsafe state.

    Parameters
    ----------
    gcs_timeout_s : float
        Wall seconds without a GCS heartbeat before the failsafe (0 = off).
    failsafe_loiter_s : float
        Sim seconds of LOITER before the failsafe lands.
    """

    def __init__(self, gcs_timeout_s: float = 5.0, failsafe_loiter_s: float = 5.0):
        self.gcs_timeout_s = float(gcs_timeout_s)
        self.failsafe_loiter_s = float(failsafe_loiter_s)
        self.mode = Mode.STABILIZE
        self.gcs_seen = False
        self.last_gcs_wall_s = 0.0
        self.failsafe_land_at_s: float | None = None  # sim time the GCS failsafe lands

    # -- modes ------------------------------------------------------------------------------
    def mode_request(self, number: int, has_mission: bool) -> tuple[Outcome, Mode | None]:
        """Whether mode ``number`` may be entered; the Mode when it is a change.

        Returns ``(ACCEPTED, None)`` for the current mode: nothing to do.
        """
        try:
            new = Mode(int(number))
        except ValueError:
            return Outcome(MavResult.DENIED, f"unknown mode {number}"), None
        if new == self.mode:
            return ACCEPTED, None
        if new == Mode.AUTO and not has_mission:
            return Outcome(MavResult.FAILED, "no mission to fly"), None
        return ACCEPTED, new

    def enter(self, mode: Mode) -> bool:
        """Switch to ``mode``; True when that is a change."""
        if mode == self.mode:
            return False
        self.mode = mode
        return True

    # -- arming -----------------------------------------------------------------------------
    def prearm_failure(self, has_mission: bool, on_ground: bool) -> str | None:
        """Why arming would be refused now (None = ready)."""
        if self.mode in (Mode.RTL, Mode.LAND):
            return f"Mode {self.mode.name} not armable"
        if self.mode == Mode.AUTO and not has_mission:
            return "AUTO needs a mission"
        if not on_ground:
            return "not landed"
        return None

    def arm_request(self, armed: bool, has_mission: bool, on_ground: bool) -> Outcome:
        """ACCEPTED (already armed, or ready) or FAILED with the pre-arm reason."""
        if armed:
            return ACCEPTED
        problem = self.prearm_failure(has_mission, on_ground)
        if problem is not None:
            return Outcome(MavResult.FAILED, problem)
        return ACCEPTED

    @staticmethod
    def disarm_request(armed: bool, on_ground: bool, force: bool) -> Outcome:
        """ACCEPTED, or FAILED "in air" (not forced and not on the ground)."""
        if armed and not force and not on_ground:
            return Outcome(MavResult.FAILED, "in air")
        return ACCEPTED

    # -- GCS failsafe -------------------------------------------------------------------------
    def gcs_heartbeat(self, wall_s: float) -> None:
        self.gcs_seen = True
        self.last_gcs_wall_s = float(wall_s)

    def gcs_lost(self, t_s: float, wall_s: float, armed: bool) -> Failsafe | None:
        """LOITER when the GCS heartbeat was lost while armed in AUTO or GUIDED.

        Arms the LAND that :meth:`failsafe_land` gives ``failsafe_loiter_s`` later.
        """
        if (self.gcs_timeout_s > 0 and self.gcs_seen and armed
                and self.mode in (Mode.AUTO, Mode.GUIDED)
                and wall_s - self.last_gcs_wall_s > self.gcs_timeout_s):
            self.failsafe_land_at_s = t_s + self.failsafe_loiter_s
            return Failsafe("GCS heartbeat lost: LOITER then LAND", Mode.LOITER)
        return None

    def failsafe_land(self, t_s: float, armed: bool) -> Failsafe | None:
        """LAND once the failsafe's LOITER has lasted; cancelled by a mode change or disarm."""
        if self.failsafe_land_at_s is None:
            return None
        if self.mode != Mode.LOITER or not armed:
            self.failsafe_land_at_s = None
            return None
        if t_s >= self.failsafe_land_at_s:
            self.failsafe_land_at_s = None
            return Failsafe("GCS failsafe: LAND", Mode.LAND)
        return None

    @property
    def critical(self) -> bool:
        """A failsafe is under way (HEARTBEAT system_status CRITICAL)."""
        return self.failsafe_land_at_s is not None

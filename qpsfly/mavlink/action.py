"""Vehicle actions: COMMAND_LONG with COMMAND_ACK and retries, and the usual verbs.

Modes are ArduCopter's (DESIGN.md): the name is looked up in pymavlink's ArduCopter mode
map (``STABILIZE`` 0, ``AUTO`` 3, ``GUIDED`` 4, ``LOITER`` 5, ``RTL`` 6, ``LAND`` 9, ...) and
sent as MAV_CMD_DO_SET_MODE with param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
param2 = mode number.
"""

from __future__ import annotations

import math
import time
from enum import Enum

# qpsfly.mavlink's __init__ has selected MAVLink 2 (qpsfly.protocol) before this loads.
from pymavlink import mavutil

from qpsfly.errors import LinkError
from qpsfly.mavlink.link import MavlinkLink

__all__ = [
    "COPTER_MODES",
    "ActionClient",
    "ActionError",
    "CommandResult",
    "mode_name",
    "mode_number",
]


class CommandResult(Enum):
    """MAV_RESULT of a COMMAND_ACK, plus TIMEOUT when none arrived."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    TIMEOUT = -1


class ActionError(LinkError):
    """A command was refused or never acknowledged; ``result`` says which."""

    def __init__(self, message: str, result: CommandResult) -> None:
        super().__init__(message)
        self.result = result


def _copter_modes() -> dict[str, int]:
    return {name: number for number, name in mavutil.mode_mapping_acm.items()}


#: ArduCopter mode name -> custom_mode number (pymavlink's map).
COPTER_MODES: dict[str, int] = _copter_modes()


def mode_number(name: str) -> int:
    """ArduCopter mode name (case-insensitive) -> custom_mode number."""
    key = name.strip().upper()
    if key not in COPTER_MODES:
        raise ActionError(
            f"unknown ArduCopter mode {name!r} (known: {', '.join(sorted(COPTER_MODES))})",
            CommandResult.UNSUPPORTED)
    return COPTER_MODES[key]


def mode_name(number: int) -> str:
    """custom_mode number -> ArduCopter mode name (``MODE<n>`` if unknown)."""
    for name, num in COPTER_MODES.items():
        if num == number:
            return name
    return f"MODE{number}"


class ActionClient:
    """Commands over a :class:`MavlinkLink`.

    Parameters
    ----------
    link : MavlinkLink
    ack_timeout_s : float
        Wall seconds to wait for a COMMAND_ACK before re-sending (confirmation + 1).
    max_retries : int
        Re-sends before giving up with TIMEOUT. The default, 9 (10 sends, about 5 s
        without an answer), is the budget of the mission transfers: over a link that loses
        30 % of the datagrams each way a send is answered with probability 0.49, so 6 sends
        (3 s) all fail about once in 57 commands, 10 sends once in 840.
    in_progress_timeout_s : float
        How long to keep waiting after an IN_PROGRESS ack.
    """

    def __init__(self, link: MavlinkLink, *, ack_timeout_s: float = 0.5, max_retries: int = 9,
                 in_progress_timeout_s: float = 10.0) -> None:
        self.link = link
        self.ack_timeout_s = ack_timeout_s
        self.max_retries = max_retries
        self.in_progress_timeout_s = in_progress_timeout_s

    def command_long(self, command: int, *params: float, check: bool = True) -> CommandResult:
        """Send COMMAND_LONG (up to 7 params, rest 0) and wait for its COMMAND_ACK.

        Returns the result; with ``check`` (default) anything but ACCEPTED raises
        :class:`ActionError`.
        """
        if len(params) > 7:
            raise ActionError(f"command {command}: at most 7 params", CommandResult.DENIED)
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        ts, tc = self.link.target_system, self.link.target_component
        if ts is None:
            raise ActionError("no vehicle on the link", CommandResult.TIMEOUT)
        result = CommandResult.TIMEOUT
        with self.link.subscribe("COMMAND_ACK") as sub:
            for confirmation in range(self.max_retries + 1):
                self.link.send(self.link.mav.command_long_encode(
                    ts, tc, command, min(confirmation, 255), *p))
                deadline = time.monotonic() + self.ack_timeout_s
                while (left := deadline - time.monotonic()) > 0:
                    ack = sub.get(left)
                    if ack is None:
                        break
                    if ack.command != command or getattr(ack, "target_system", 0) not in (
                        0, self.link.source_system
                    ):
                        continue
                    result = CommandResult(ack.result) if ack.result in range(7) else \
                        CommandResult.FAILED
                    if result is CommandResult.IN_PROGRESS:
                        deadline = time.monotonic() + self.in_progress_timeout_s
                        continue
                    break
                if result is not CommandResult.TIMEOUT:
                    break
        if check and result is not CommandResult.ACCEPTED:
            raise ActionError(f"command {_command_name(command)}: {result.name}", result)
        return result

    # -- verbs --------------------------------------------------------------------------
    def arm(self, *, force: bool = False) -> CommandResult:
        return self.command_long(_cmd("MAV_CMD_COMPONENT_ARM_DISARM"), 1.0,
                                 21196.0 if force else 0.0)

    def disarm(self, *, force: bool = False) -> CommandResult:
        return self.command_long(_cmd("MAV_CMD_COMPONENT_ARM_DISARM"), 0.0,
                                 21196.0 if force else 0.0)

    def set_mode(self, name: str) -> CommandResult:
        """Switch to the ArduCopter mode ``name`` (DO_SET_MODE, custom mode)."""
        number = mode_number(name)
        return self.command_long(_cmd("MAV_CMD_DO_SET_MODE"), 1.0, float(number))

    def mission_start(self, first_item: int = 0, last_item: int = 0) -> CommandResult:
        return self.command_long(_cmd("MAV_CMD_MISSION_START"), float(first_item),
                                 float(last_item))

    def takeoff(self, altitude_m: float) -> CommandResult:
        """NAV_TAKEOFF to ``altitude_m`` (param7, metres relative to home, ArduCopter)."""
        if not math.isfinite(altitude_m):
            raise ActionError("takeoff altitude must be finite", CommandResult.DENIED)
        return self.command_long(_cmd("MAV_CMD_NAV_TAKEOFF"), 0, 0, 0, math.nan, 0, 0,
                                 float(altitude_m))

    def land(self) -> CommandResult:
        return self.command_long(_cmd("MAV_CMD_NAV_LAND"), 0, 0, 0, math.nan, 0, 0, 0)

    def return_to_launch(self) -> CommandResult:
        return self.command_long(_cmd("MAV_CMD_NAV_RETURN_TO_LAUNCH"))

    rtl = return_to_launch

    def set_message_interval(self, message_id: int, rate_hz: float, *,
                             default: bool = False) -> CommandResult:
        """Ask for ``message_id`` at ``rate_hz`` (<= 0 disables; ``default`` restores the
        vehicle's default rate)."""
        interval_us = 0.0 if default else (-1.0 if rate_hz <= 0 else 1e6 / rate_hz)
        return self.command_long(_cmd("MAV_CMD_SET_MESSAGE_INTERVAL"), float(message_id),
                                 interval_us)

    def request_message(self, message_id: int) -> CommandResult:
        return self.command_long(_cmd("MAV_CMD_REQUEST_MESSAGE"), float(message_id))


def _cmd(name: str) -> int:
    return int(getattr(mavutil.mavlink, name))


def _command_name(command: int) -> str:
    entry = mavutil.mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else str(command)

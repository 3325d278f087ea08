"""One exception hierarchy for every user-facing failure.

The CLI catches :class:`QpsflyError` and prints ``qpsfly: error: <message>`` on one line,
exiting with :attr:`QpsflyError.exit_code` (2 unless a subclass says otherwise). Anything
else escaping is a bug and keeps its traceback.
"""

from __future__ import annotations


class QpsflyError(Exception):
    """Base of every error meant for a user: bad input, impossible request, lost link."""

    exit_code: int = 2


class MissionError(QpsflyError):
    """A mission file is missing, malformed or out of range."""


class TerrainError(QpsflyError):
    """A LIDAR file or elevation map cannot be read or used."""


class PlanningError(QpsflyError):
    """No plan can be made: endpoints in obstacle space, goal unreachable, budget exhausted."""


class DynamicsError(QpsflyError):
    """The plant or controller was given parameters it cannot work with."""


class LinkError(QpsflyError):
    """A MAVLink conversation failed: no vehicle, refused transfer, timeout."""


class LogError(QpsflyError):
    """An MCAP log cannot be written, read or checked."""

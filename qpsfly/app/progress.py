"""The one progress renderer of the ``qpsfly`` commands.

Every long-running stage reports through a ``progress(stage, fraction)`` callback (terrain
build, A*, leg timing, the waypoints of a flight); :class:`Progress` is such a callback that
draws on a text stream (stderr by default):

* :attr:`ProgressStyle.LIVE` -- one line updated in place (a terminal): carriage return and
  erase-line, at most every :data:`LIVE_INTERVAL_S`; a finished stage (fraction >= 1) keeps
  its line;
* :attr:`ProgressStyle.LINES` -- plain lines for logs and pipes: a stage's first report,
  each quarter it crosses and its end;
* :attr:`ProgressStyle.QUIET` -- nothing.

The default style is LIVE when the stream is a terminal, LINES otherwise. A stage is named
by its first word ("A* 1200 expansions ..." belongs to stage "A*").
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from enum import Enum
from typing import TextIO

__all__ = ["LIVE_INTERVAL_S", "Progress", "ProgressStyle", "WaypointProgress"]

#: Shortest wall time between two redraws of a live line, s (a terminal is slow to write to).
LIVE_INTERVAL_S = 0.05


class ProgressStyle(Enum):
    LIVE = "live"
    LINES = "lines"
    QUIET = "quiet"


def _stage_key(stage: str) -> str:
    return stage.split(" ", 1)[0].rstrip(":")


class Progress:
    """A ``progress(stage, fraction)`` callback rendering on a stream.

    Parameters
    ----------
    prefix : str
        Put before every line (e.g. ``"  plan: "``).
    stream : text stream, optional
        Default ``sys.stderr`` (looked up at construction).
    style : ProgressStyle, optional
        Default LIVE on a terminal, LINES otherwise.
    quiet : bool
        Shorthand for ``style=ProgressStyle.QUIET``.
    out : text stream, optional
        Where :meth:`say` prints (default ``sys.stdout``, looked up at each call).
    """

    def __init__(
        self,
        prefix: str = "",
        *,
        stream: TextIO | None = None,
        style: ProgressStyle | None = None,
        quiet: bool = False,
        out: TextIO | None = None,
    ) -> None:
        self.prefix = prefix
        self.out = out
        self.stream = sys.stderr if stream is None else stream
        if quiet:
            style = ProgressStyle.QUIET
        elif style is None:
            isatty = getattr(self.stream, "isatty", None)
            style = ProgressStyle.LIVE if isatty is not None and isatty() else ProgressStyle.LINES
        self.style = ProgressStyle(style)
        self._key: str | None = None
        self._quarter = -1
        self._open_line = False  # LIVE: a line is drawn and not yet ended
        self._last_draw = -math.inf

    def __call__(self, stage: str, fraction: float) -> None:
        if self.style is ProgressStyle.QUIET:
            return
        finite = math.isfinite(fraction)
        done = finite and fraction >= 1.0
        key = _stage_key(stage)
        new_stage = key != self._key
        quarter = int(4 * min(max(fraction, 0.0), 1.0)) if finite else -1
        if self.style is ProgressStyle.LINES:
            if not (new_stage or done or quarter > self._quarter):
                return
        else:
            now = time.monotonic()
            if not (new_stage or done or now - self._last_draw >= LIVE_INTERVAL_S):
                return
            self._last_draw = now
        self._key, self._quarter = key, quarter
        text = self.prefix + stage + (f" [{100.0 * fraction:5.1f}%]" if finite else "")
        if self.style is ProgressStyle.LINES:
            self.stream.write(text + "\n")
        else:
            width = max(20, shutil.get_terminal_size((120, 24)).columns - 1)
            self.stream.write("\r\033[K" + text[:width] + ("\n" if done else ""))
            self._open_line = not done
        self.stream.flush()
        if done:
            self._key = None  # the same stage may run again (another A* search)

    def say(self, text: str) -> None:
        """Print a line of the command's report (also when quiet), after any live line."""
        self.close()
        out = sys.stdout if self.out is None else self.out
        out.write(text + "\n")
        out.flush()

    def close(self) -> None:
        """End a live line left open (a stage that stopped before 100 %)."""
        if self._open_line:
            self.stream.write("\n")
            self.stream.flush()
            self._open_line = False


class WaypointProgress:
    """Waypoints reached during a flight, as ``"<label>: 2/5 waypoints"`` on a Progress.

    Parameters
    ----------
    total : int
        Waypoints to reach.
    label : str
        Names the stage ("AUTO", "OFFBOARD").
    progress : Progress
    """

    def __init__(self, total: int, label: str, progress: Progress) -> None:
        self.total = max(int(total), 0)
        self.label = label
        self.progress = progress
        self.done = 0
        self._show()

    def _show(self) -> None:
        fraction = self.done / self.total if self.total else 1.0
        self.progress(f"{self.label}: {self.done}/{self.total} waypoints", fraction)

    def update(self, n: int = 1) -> None:
        self.done = min(self.done + int(n), self.total)
        self._show()

    def close(self) -> None:
        self.progress.close()

"""QGC WPL 110 text files (MAVProxy ``wp load``, Mission Planner, pymavlink ``mavwp``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from qpsfly.formats._mission_file import (
    check_sequence,
    items_of,
    read_mission_text,
    write_mission_file,
)
from qpsfly.frames import deg_to_e7
from qpsfly.plan import Plan
from qpsfly.protocol.enums import MAV_CMD_NAV_WAYPOINT
from qpsfly.protocol.mission_items import GLOBAL_FRAMES, MissionCodecError, MissionItem

__all__ = ["read_wpl", "write_wpl"]


def _num(v: float) -> str:
    """Shortest text that reads back to the same float (float32 values stay exact)."""
    return repr(float(v))


def _degrees(e7: int) -> str:
    """``e7`` (deg * 1e7) as degrees, a quarter unit away from zero (see :func:`write_wpl`)."""
    nudged = e7 + (0.25 if e7 >= 0 else -0.25)
    return f"{nudged / 1e7:.9f}"


def write_wpl(plan_or_items: Plan | Sequence[MissionItem], path: str | Path, **kw) -> None:
    """Write a QGC WPL 110 text file (MAVProxy, Mission Planner, pymavlink mavwp).

    Columns: seq, current, frame, command, param1..4, x (lat deg), y (lon deg), z, autocontinue,
    tab-separated. Latitude/longitude of global frames are written as degrees a quarter of
    1e-7 degree away from zero, so a reader that rounds and one that truncates (MAVProxy's
    ``int(deg * 1e7)``) both get back the same 1e-7 integers: a non-stop mission's leg
    lengths, hence its whole-millisecond durations, survive the file. ``kw`` goes to
    :func:`plan_to_items`.
    """
    items = items_of(plan_or_items, kw)
    lines = ["QGC WPL 110"]
    for it in items:
        if it.is_global:
            xs, ys = _degrees(it.x), _degrees(it.y)
        else:
            xs, ys = str(it.x), str(it.y)
        lines.append(
            "\t".join(
                [str(it.seq), str(it.current), str(it.frame), str(it.command),
                 _num(it.param1), _num(it.param2), _num(it.param3), _num(it.param4),
                 xs, ys, _num(it.z), str(it.autocontinue)]
            )
        )
    write_mission_file(Path(path), "\n".join(lines) + "\n")


def read_wpl(path: str | Path) -> list[MissionItem]:
    """Read a QGC WPL 110 file into mission items (seq must run 0, 1, 2, ...).

    Raises :class:`MissionCodecError` naming the file and line on any malformed content.
    """
    path = Path(path)
    text = read_mission_text(path, "waypoint")
    lines = text.splitlines()
    if not lines or lines[0].strip() != "QGC WPL 110":
        first = lines[0].strip()[:40] if lines else ""
        raise MissionCodecError(f"{path}: not a QGC WPL 110 file (first line {first!r})")
    items: list[MissionItem] = []
    for lineno, line in enumerate(lines[1:], start=2):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        a = s.split()
        if len(a) != 12:
            raise MissionCodecError(f"{path}:{lineno}: expected 12 columns, got {len(a)}")
        try:
            seq, current, frame, command = (int(v) for v in a[0:4])
            p1, p2, p3, p4 = (float(v) for v in a[4:8])
            xf, yf, z = float(a[8]), float(a[9]), float(a[10])
            autocontinue = int(a[11])
        except ValueError as exc:
            raise MissionCodecError(f"{path}:{lineno}: bad number ({exc})") from None
        if not all(math.isfinite(v) for v in (xf, yf, z)):
            raise MissionCodecError(f"{path}:{lineno}: non-finite coordinate")
        if frame in GLOBAL_FRAMES:
            if abs(xf) > 90 or abs(yf) > 180:
                raise MissionCodecError(f"{path}:{lineno}: latitude/longitude out of range")
            x, y = int(deg_to_e7(xf)), int(deg_to_e7(yf))
        else:
            x, y = round(xf), round(yf)
        if seq == 0 and command == 0 and not items:
            command = MAV_CMD_NAV_WAYPOINT  # Mission Planner writes home as command 0
        try:
            items.append(
                MissionItem(seq, frame, command, current, autocontinue,
                            p1, p2, p3, p4, x, y, z)
            )
        except MissionCodecError as exc:
            raise MissionCodecError(f"{path}:{lineno}: {exc}") from None
    check_sequence(items, str(path))
    return items

"""The data files qpsfly ships: the missions of the top-level ``missions/`` folder.

They install as the package ``qpsfly.missions`` (see pyproject's ``package-dir``), so the same
lookup works from a source checkout, an editable install and an installed wheel. Missions
that name terrain files relatively resolve them next to the mission file, as any mission
does (:func:`qpsfly.mission.load_mission`).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from qpsfly.errors import MissionError

__all__ = ["DEFAULT_MISSION_NAME", "shipped_mission", "shipped_missions"]

#: The paper's University of Arizona campus mission.
DEFAULT_MISSION_NAME = "ua_campus"

_PACKAGE = "qpsfly.missions"


def _folder() -> Path:
    folder = resources.files(_PACKAGE)
    if not isinstance(folder, Path):
        # an import from a zip archive: a mission's relative terrain files would not resolve
        raise MissionError(f"the shipped missions are not files on disk ({folder})")
    return folder


def shipped_missions() -> tuple[str, ...]:
    """Names (without ``.toml``) of the missions shipped with qpsfly, sorted."""
    return tuple(sorted(p.stem for p in _folder().glob("*.toml")))


def shipped_mission(name: str = DEFAULT_MISSION_NAME) -> Path:
    """Path of a shipped mission file.

    Parameters
    ----------
    name : str
        Mission name, with or without ``.toml`` (e.g. ``"ua_campus"``).

    Raises
    ------
    MissionError
        No such shipped mission.
    """
    stem = name.removesuffix(".toml")
    path = _folder() / f"{stem}.toml"
    if not path.is_file():
        raise MissionError(f"no shipped mission {name!r} (shipped: "
                           f"{', '.join(shipped_missions()) or 'none'})")
    return path

"""Packaging: the shipped missions install as qpsfly.missions; the CLI parser imports nothing
heavy."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import setuptools

from qpsfly.app.resources import DEFAULT_MISSION_NAME, shipped_mission, shipped_missions
from qpsfly.errors import MissionError
from qpsfly.mission import load_mission

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_pyproject_lists_every_package_of_the_source_tree():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    found = set(setuptools.find_packages(str(ROOT), include=["qpsfly*", "sim*"]))
    assert listed == found | {"qpsfly.missions"}
    assert PYPROJECT["tool"]["setuptools"]["package-dir"] == {"qpsfly.missions": "missions"}
    assert "*.toml" in PYPROJECT["tool"]["setuptools"]["package-data"]["qpsfly.missions"]


def test_shipped_missions_are_the_missions_folder():
    names = shipped_missions()
    assert DEFAULT_MISSION_NAME in names
    assert set(names) == {p.stem for p in (ROOT / "missions").glob("*.toml")}
    path = shipped_mission()
    assert path.name == "ua_campus.toml"
    assert load_mission(path).name == "ua_campus"
    assert shipped_mission("ua_campus_windy.toml").name == "ua_campus_windy.toml"
    with pytest.raises(MissionError, match="no shipped mission 'nowhere'"):
        shipped_mission("nowhere")


def test_relative_terrain_files_resolve_next_to_the_mission(tmp_path):
    # a copy of the campus mission elsewhere, naming its LIDAR relatively
    text = shipped_mission().read_text().replace('synthetic = "ua_campus"',
                                                 'files = ["tiles/campus.las"]')
    assert "tiles/campus.las" in text
    mission_path = tmp_path / "m" / "campus.toml"
    mission_path.parent.mkdir()
    mission_path.write_text(text)
    files = load_mission(mission_path).terrain.files
    assert [Path(f) for f in files] == [(tmp_path / "m" / "tiles" / "campus.las").resolve()]


def test_building_the_parser_imports_no_heavy_package():
    heavy = ("numpy", "numba", "scipy", "pymavlink", "pyproj", "matplotlib", "laspy", "mcap")
    code = ("import sys; from qpsfly.app.cli import build_parser; build_parser(); "
            f"print(','.join(m for m in {heavy!r} if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, timeout=60)
    assert proc.stdout.strip() == ""

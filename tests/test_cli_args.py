"""Coordinates as values: southern latitudes, western longitudes and negative wind components
start with '-', and must never be taken for options."""

from __future__ import annotations

import subprocess
import sys

import pytest

from qpsfly.app.cli import build_parser
from qpsfly.testing.net import free_udp_port


@pytest.mark.parametrize(("argv", "dest", "value"), [
    (["sitl", "--home", "-35.363261,149.16523,584"], "home", "-35.363261,149.16523,584"),
    (["sitl", "--wind", "-3,2.5,0"], "wind", "-3,2.5,0"),
    (["sitl", "--wind", "-1e-1,-2,-0.5"], "wind", "-1e-1,-2,-0.5"),
    (["terrain", "build", "t.las", "--origin", "-35.36,-149.1", "-o", "m.npz"], "origin",
     "-35.36,-149.1"),
])
def test_negative_coordinates_are_values(argv, dest, value):
    assert getattr(build_parser().parse_args(argv), dest) == value


def test_an_unknown_option_is_still_refused(capsys):
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(["sitl", "--homme", "1,2,3"])
    assert info.value.code == 2 and "unrecognized arguments: --homme" in capsys.readouterr().err


def test_sitl_starts_at_a_southern_home():
    port = free_udp_port()
    proc = subprocess.run(
        [sys.executable, "-m", "qpsfly", "sitl", "--home", "-35.363261,149.16523,584",
         "--out", f"udp:127.0.0.1:{port}", "--duration", "0.2"],
        capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "-35.363261" in proc.stderr or "-35.36326" in proc.stderr, proc.stderr

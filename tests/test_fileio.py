"""Atomic output: a failed write leaves the old file and no temporary behind."""

import os

import numpy as np
import pytest

from qpsfly.errors import QpsflyError
from qpsfly.fileio import atomic_output, write_text_atomic
from qpsfly.formats.plan_json import write_plan
from qpsfly.frames import GeoPoint
from qpsfly.plan import Plan, PlanError


def test_failed_write_keeps_the_old_file_and_cleans_up(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("good")
    with pytest.raises(RuntimeError), atomic_output(target) as tmp:
        tmp.write_text("partial")
        raise RuntimeError("writer crashed")
    assert target.read_text() == "good"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_success_replaces_with_the_umask_mode(tmp_path):
    target = tmp_path / "out.txt"
    write_text_atomic(target, "new")
    assert target.read_text() == "new"
    mask = os.umask(0o022)
    os.umask(mask)
    assert (target.stat().st_mode & 0o777) == (0o666 & ~mask)


def test_missing_directory_is_a_one_line_error_of_the_callers_area(tmp_path):
    plan = Plan(GeoPoint(32.2333, -110.9504, 0.0), np.array([[0, 0, 750.0], [10, 0, 751.0]]),
                np.array([0.0, 5.0]))
    with pytest.raises(PlanError, match="does not exist") as info:
        write_plan(plan, tmp_path / "nope" / "plan.json")
    assert "\n" not in str(info.value)
    with pytest.raises(QpsflyError, match="cannot write plan"):
        (tmp_path / "ro").mkdir()
        (tmp_path / "ro").chmod(0o500)
        try:
            if os.geteuid() == 0:  # root writes anywhere: make the rename fail instead
                (tmp_path / "ro" / "plan.json").mkdir()
            write_plan(plan, tmp_path / "ro" / "plan.json")
        finally:
            (tmp_path / "ro").chmod(0o700)

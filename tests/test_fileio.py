"""Atomic output: a failed write leaves the old file and no temporary behind."""

import os
import stat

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


def _read_fifo(path, chunks):
    with open(path, "rb") as fh:
        chunks.append(fh.read())


def test_a_fifo_is_written_in_place_not_replaced(tmp_path):
    import threading

    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    chunks: list[bytes] = []
    reader = threading.Thread(target=_read_fifo, args=(fifo, chunks))
    reader.start()
    write_text_atomic(fifo, "through the pipe\n")
    reader.join(10)
    assert chunks == [b"through the pipe\n"]
    assert stat.S_ISFIFO(fifo.stat().st_mode)  # still a FIFO: no temporary renamed onto it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.fifo"]


@pytest.mark.skipif(not (os.path.exists("/dev/full")
                         and stat.S_ISCHR(os.stat("/dev/full").st_mode)),
                    reason="no /dev/full character device on this system")
def test_dev_full_is_a_one_line_write_error_and_stays_a_device(tmp_path, capsys):
    from test_planning_cli import assert_one_line_error, las_mission, run_cli

    plan = Plan(GeoPoint(32.2333, -110.9504, 0.0), np.array([[0, 0, 750.0], [10, 0, 751.0]]),
                np.array([0.0, 5.0]))
    with pytest.raises(PlanError, match="No space left on device") as info:
        write_plan(plan, "/dev/full")
    assert "\n" not in str(info.value)

    mission = las_mission(tmp_path)
    code, _, err = run_cli(["terrain", "build", "--mission", mission, "-o", "/dev/full"], capsys)
    assert_one_line_error(code, err, "/dev/full: cannot write map")
    code, _, err = run_cli(["plan", mission, "-o", "/dev/full", "--workers", "1", "-q"], capsys)
    assert_one_line_error(code, err, "/dev/full: cannot write plan")
    out = tmp_path / "plan.json"
    code, _, err = run_cli(["plan", mission, "-o", out, "--wpl", "/dev/full", "--workers", "1",
                            "-q"], capsys)
    assert_one_line_error(code, err, "/dev/full: cannot write mission file")
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)

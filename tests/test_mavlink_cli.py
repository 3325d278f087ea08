"""``qpsfly upload | download | fly`` as subprocesses against the SITL subprocess."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from test_mavlink_support import REPO, SitlProcess, free_udp_port, short_plan

from qpsfly.formats.plan_json import read_plan, write_plan
from qpsfly.formats.qgc_plan import QGC_FRAME, read_qgc_plan
from qpsfly.formats.wpl import read_wpl
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.protocol.mission_items import plan_to_items
from qpsfly.telemetry import open_log

pytestmark = pytest.mark.slow


def qpsfly(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "qpsfly", *args], check=False, cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def plan_file(tmp_path):
    plan = short_plan()
    path = tmp_path / "plan.json"
    write_plan(plan, path)
    return plan, path


def test_upload_download_fly_with_log(tmp_path, plan_file):
    plan, path = plan_file
    items = plan_to_items(plan)
    port = free_udp_port()
    to = f"udpin:127.0.0.1:{port}"
    with SitlProcess(port, 61) as sitl:
        # the vehicle may take a while to start on a loaded host (numba cache, imports)
        with MavlinkLink(to, heartbeat_period_s=0) as probe:
            probe.wait_vehicle(60.0)
        to_args = ("--to", to, "--connect-timeout", "30")
        r = qpsfly("upload", str(path), *to_args)
        assert r.returncode == 0, r.stderr
        assert f"uploaded {len(items)} items to system 61" in r.stderr
        for suffix in (".waypoints", ".plan", ".json"):
            out = tmp_path / f"down{suffix}"
            r = qpsfly("download", "-o", str(out), *to_args)
            assert r.returncode == 0, r.stderr
        assert read_wpl(tmp_path / "down.waypoints") == items
        # a .plan carries frames as QGC writes them (GLOBAL for GLOBAL_INT)
        assert read_qgc_plan(tmp_path / "down.plan") == [
            dataclasses.replace(it, frame=QGC_FRAME.get(it.frame, it.frame)) for it in items]
        back = read_plan(tmp_path / "down.json")
        np.testing.assert_allclose(back.durations_s, plan.durations_s, atol=1e-3)
        r = qpsfly("download", *to_args)  # WPL text on stdout
        assert r.returncode == 0 and r.stdout.startswith("QGC WPL 110\n")

        log_path = tmp_path / "ground.mcap"
        r = qpsfly("fly", str(path), *to_args, "--log", str(log_path), "--timeout", "60")
        assert r.returncode == 0, r.stderr
        assert "completed: mission complete; reached 2/2 waypoints" in r.stderr
        assert sitl.alive
    log = open_log(log_path)
    for topic in ("/mavlink/in/HEARTBEAT", "/mavlink/in/MISSION_ITEM_REACHED",
                  "/mavlink/out/MISSION_COUNT", "/mavlink/out/MISSION_ITEM_INT",
                  "/mavlink/out/COMMAND_LONG", "/mavlink/in/LOCAL_POSITION_NED",
                  "/mission/plan", "/mission/events"):
        assert log.has_topic(topic), topic
    events = [e.event for e in log.events]
    for name in ("mission_uploaded", "armed", "mode", "mission_start", "waypoint_reached",
                 "mission_complete"):
        assert name in events, name
    # log times are the vehicle's clock (ns), non-decreasing per topic
    t = log.topic("/mavlink/in/LOCAL_POSITION_NED").t_ns
    assert t.dtype == np.int64 and np.all(np.diff(t) >= 0) and t[-1] > 0
    planned = log.topic("/mission/plan").messages[-1]
    assert [w["t"] for w in planned["waypoints"]] == pytest.approx(plan.arrival_times_s)


BAD_INPUTS = {
    "missing": None,
    "badwpl": "QGC WPL 110\n0\t0\t5\t16\tx\n",
    "badjson": "{not json",
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_mission_file_one_line_exit_2(tmp_path, case):
    suffix = ".waypoints" if case == "badwpl" else ".json"
    path = tmp_path / f"{case}{suffix}"
    if BAD_INPUTS[case] is not None:
        path.write_text(BAD_INPUTS[case])
    for verb in ("upload", "fly"):
        r = qpsfly(verb, str(path), "--to", f"udpin:127.0.0.1:{free_udp_port()}",
                   "--connect-timeout", "0.5")
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("qpsfly: error: "), r.stderr
        assert "Traceback" not in r.stderr


def test_no_vehicle_exit_2(tmp_path, plan_file):
    _, path = plan_file
    r = qpsfly("upload", str(path), "--to", f"udpin:127.0.0.1:{free_udp_port()}",
               "--connect-timeout", "0.5")
    assert r.returncode == 2
    assert r.stderr.strip() == (r.stderr.strip().splitlines() or [""])[0]
    assert "no heartbeat" in r.stderr


def test_download_unknown_output_type_exit_2(tmp_path):
    r = qpsfly("download", "-o", str(tmp_path / "x.kml"), "--to",
               f"udpin:127.0.0.1:{free_udp_port()}", "--connect-timeout", "0.5")
    assert r.returncode == 2 and "unknown output type" in r.stderr
    assert not (tmp_path / "x.kml").exists()


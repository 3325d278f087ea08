"""End to end: a shortened campus mission through the demo's own code path.

Same path as ``qpsfly demo``: the synthetic campus LAS read back through the ingest, the
planner, a SITL in a separate process, MAVLink 2 over UDP loopback (upload, arm, AUTO), the
vehicle's MCAP log, ``qpsfly check`` on it (in process and as a command), the report.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qpsfly.app.demo import format_comparison, run_demo
from qpsfly.formats.plan_json import read_plan
from qpsfly.telemetry import open_log

ROOT = Path(__file__).resolve().parents[1]

# The paper's start, and a goal ~140 m away on the campus (two legs, a climb on the way).
SHORT_MISSION = """
[mission]
name = "ua_campus_short"
origin = [32.2333, -110.9504, 0.0]
start = [32.2318344, -110.9543101, 753.0]
goal = [32.2330664, -110.9528519, 756.0]

[terrain]
synthetic = "ua_campus"
resolution = 1.0
margin = 40.0

[planner]
weight = 1.1

[safety]
epsilon = 0.65
delta = 0.35
rotor_speed_max = 400.0

[timing]
delta_t = 0.05
"""


#: The shipped campus mission's kinematic limits: the demo flies with them on.
CAMPUS_LIMITS = """
[limits]
horizontal_speed_max = 15.0
climb_rate_max = 3.0
descent_rate_max = 1.5
tilt_max = 35.0
"""


@pytest.fixture(scope="module")
def short_mission(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("mission") / "short.toml"
    path.write_text(SHORT_MISSION + CAMPUS_LIMITS)
    return path


@pytest.fixture(scope="module")
def demo_run(short_mission, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    result = run_demo(mission_path=short_mission, out_dir=out, quiet_progress=True)
    return result


def test_short_campus_mission_end_to_end(demo_run):
    result = demo_run
    assert result.fly_status == "completed"
    assert result.check_passed and result.check_verdict == "pass"
    assert result.ok
    for name in ("map", "plan", "wpl", "qgc_plan", "log", "report"):
        assert result.outputs[name].exists(), name
    plan = read_plan(result.outputs["plan"])
    assert plan.n_waypoints >= 2
    assert result.n_legs == plan.n_waypoints - 1
    # The vehicle's own log: every planned waypoint reached, in order.
    log = open_log(result.outputs["log"])
    reached = [e.seq for e in log.events if e.event == "waypoint_reached"]
    assert len(reached) == plan.n_waypoints - 1
    assert reached == sorted(reached)
    assert any(e.event == "mission_complete" for e in log.events)
    for png in ("path3d.png", "rotor_speeds.png", "position.png", "tracking_error.png",
                "limits.png"):
        assert (result.outputs["report"] / png).stat().st_size > 10_000
    # the limits were on: the vehicle's monitor had them, the log records them
    recorded = log.limits()
    assert (recorded["horizontal_speed_max_m_s"], recorded["climb_rate_max_m_s"],
            recorded["descent_rate_max_m_s"], recorded["tilt_max_deg"]) == (15, 3, 1.5, 35)
    assert not log.has_topic("/safety/violations") or not len(
        log.topic("/safety/violations"))


def test_the_demo_compares_paper_full_stop_non_stop_and_the_bound(demo_run):
    """Both kinds planned under the mission's limits, the file's (full_stop) flown; the
    lower bound below both."""
    c = demo_run.comparison
    assert c is not None and c.flown.value == "full_stop" and c.notes == ()
    assert c.full_stop_s == pytest.approx(demo_run.plan_total_s)
    assert c.paper_s == 150.4
    assert 0.0 < c.bound_s < c.non_stop_s < c.full_stop_s
    text = c.format()
    for word in ("paper", "full_stop", "non_stop", "bound T_lb", "150.4",
                 f"{c.non_stop_s:.1f}", f"{c.bound_s:.1f}"):
        assert word in text, text


def test_check_command_agrees_on_the_demo_log(demo_run):
    out = demo_run.outputs
    proc = subprocess.run(
        [sys.executable, "-m", "qpsfly", "check", str(out["log"]), "--plan", str(out["plan"]),
         "--map", str(out["map"]), "--json"],
        check=False, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(proc.stdout)
    assert report["passed"] is True
    # every safety condition measured: the map, the plan's limits equal to the vehicle's
    assert report["verdict"] == "pass" and report["unmeasured"] == []
    by = {c["name"]: c for c in report["checks"]}
    assert by["limits: plan vs log"]["status"] == "pass"
    assert by["limits recorded consistently"]["status"] == "pass"
    assert by["clearance"]["status"] == "pass"
    assert report["limit_sources"]["rotor_speed_max_rad_s"] == "plan"
    # a row per configured limit, each measured from the log and held
    for name in ("horizontal speed", "climb rate", "descent rate", "tilt"):
        assert by[name]["status"] == "pass" and by[name]["limit"] is not None, by[name]
    assert report["limit_sources"]["tilt_max_deg"] == "plan"


def test_comparison_table_names_the_paper(demo_run):
    text = format_comparison(read_plan(demo_run.outputs["plan"]))
    assert "paper, Table 3" in text and "150.4" in text
    assert "total mission time" in text and "path length" in text


def test_ctrl_c_stops_the_sitl_and_leaves_a_valid_log(short_mission, tmp_path):
    """SIGINT during the flight: the demo exits, its SITL is gone, the log reads cleanly."""
    out = tmp_path / "demo"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "qpsfly", "demo", "--mission", str(short_mission), "--out",
         str(out), "--speedup", "1", "--no-report"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )
    lines = []
    deadline = time.monotonic() + 120
    try:
        # the AUTO progress bar appears once the mission has started (a loaded host may
        # take seconds to start the SITL process, so a fixed delay is not enough)
        in_flight = False
        for line in proc.stdout:  # text mode: the bar's carriage returns split lines
            lines.append(line)
            in_flight |= line.startswith("AUTO:") and any(
                ln.startswith("[3/5]") for ln in lines)
            if in_flight:
                break
            assert time.monotonic() < deadline, "".join(lines)
        assert in_flight, "".join(lines)
        time.sleep(2.0)  # in flight: speed-up 1, the mission lasts longer than this
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    lines.append(rest)
    sitl_txt = out / "sitl.txt"
    story = "".join(lines) + "\n--- sitl.txt ---\n" + (
        sitl_txt.read_text(errors="replace") if sitl_txt.exists() else "(none)")
    assert proc.returncode != 0, story
    assert "Traceback" not in story, story
    pid_line = next(ln for ln in lines if ln.startswith("[3/5] SITL pid "))
    log = open_log(out / "run.mcap")  # a complete file: footer and summary present
    assert len(log.topic("/vehicle/state")) > 50, story
    pid = int(pid_line.split("pid ")[1].split(":")[0])
    assert not Path(f"/proc/{pid}").exists() or _is_zombie(pid), story


def _is_zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def test_short_campus_mission_offboard_end_to_end(short_mission, tmp_path):
    """``qpsfly demo --offboard`` on the short mission: the plan streamed as GUIDED
    setpoints at --speedup max, and the vehicle's own log passes every check."""
    import numpy as np

    result = run_demo(mission_path=short_mission, out_dir=tmp_path / "offboard", offboard=True,
                      report=False, quiet_progress=True)
    assert result.fly_status == "completed"
    assert result.check_passed and result.ok
    log = open_log(result.outputs["log"])
    names = [e.event for e in log.events]
    assert "mission_start" not in names  # no mission: the stream's window times the flight
    assert names.count("offboard_start") == 1 and names.count("offboard_end") == 1
    ext = log.topic("/safety/extrema").field("max_tracking_error_m")
    assert float(np.nanmax(ext)) <= 0.35
    sp = log.topic("/mavlink/in/SET_POSITION_TARGET_LOCAL_NED")
    stamps_s = np.unique([m["time_boot_ms"] for m in sp.messages]) / 1000.0
    assert np.diff(stamps_s).max() <= 0.05  # >= 20 Hz of vehicle time


def test_short_campus_mission_in_gusty_wind_with_the_observer(tmp_path):
    """The short mission with missions/ua_campus_windy.toml's air (half its gusts),
    controller and reserve: planned in the drag and steady wind, flown by the SITL in seeded
    gusts, checks pass."""
    import numpy as np
    import tomllib

    windy = tomllib.loads((ROOT / "missions" / "ua_campus_windy.toml").read_text())
    text = SHORT_MISSION.replace("[timing]\ndelta_t = 0.05\n", "")
    text += "\n[timing]\ndelta_t = 0.05\n" + "".join(
        f"{k} = {v!r}\n" for k, v in windy["timing"].items() if k != "delta_t")
    # half the file's gusts: gusts are random and their phase against the flight depends on
    # when the ground station's commands land, so a CI test keeps a margin to delta
    windy["environment"]["gust_std_m_s"] = 0.5 * windy["environment"]["gust_std_m_s"]
    text += "\n[environment]\n" + "".join(
        f"{k} = {v!r}\n" for k, v in windy["environment"].items())
    path = tmp_path / "windy.toml"
    path.write_text(text.replace("'", '"'))
    result = run_demo(mission_path=path, out_dir=tmp_path / "out", report=False,
                      quiet_progress=True)
    assert result.fly_status == "completed" and result.check_passed and result.ok
    log = open_log(result.outputs["log"])
    assert log.metadata["run"]["disturbance_observer_rad_s"] == "8.0"
    assert '"gust_std_m_s":0.5' in log.metadata["run"]["environment"]
    ext = log.topic("/safety/extrema").field("max_tracking_error_m")
    assert 0.02 < float(np.nanmax(ext)) <= 0.35

"""`python -m qpsfly sitl ...` as a separate process, driven by a raw pymavlink client over
real UDP: wall-clock heartbeat under --speedup max, an AUTO flight logged to MCAP and read
back, signing with a key file, SIGTERM finishing the log, bad command lines."""

from __future__ import annotations

import hashlib
import signal
import subprocess
import sys
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sitl_support import REPO, RawGcs, free_udp_port, start_sitl_process, stop_process

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.protocol.mission_items import plan_to_items

HOME = GeoPoint(32.2318344, -110.9543101, 753.0)
HOME_ARG = "32.2318344,-110.9543101,753.0"


def test_heartbeat_wall_rate_and_content_under_max_speedup():
    port = free_udp_port()
    gcs = RawGcs(port, target_system=41)
    proc = start_sitl_process(port, "--sysid", "41", "--speedup", "max", "--home", HOME_ARG)
    try:
        first = gcs.wait_heartbeat(20)
        t_first = time.monotonic()
        boot_first = None
        beats = [t_first]
        while time.monotonic() - t_first < 3.6:
            for m in gcs.poll_one_batch():
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 41:
                    beats.append(time.monotonic())
                if m.get_type() == "ATTITUDE":
                    boot_first = boot_first or (m.time_boot_ms, time.monotonic())
                    boot_last = (m.time_boot_ms, time.monotonic())
        gaps = np.diff(beats)
        assert 3 <= len(gaps) <= 4, gaps
        # 1 Hz of wall time (the margin is for a loaded 2-core host)
        assert np.all((gaps > 0.7) & (gaps < 1.35)), gaps
        assert abs(gaps.mean() - 1.0) < 0.1, gaps
        # ... while sim time runs much faster than the wall clock
        sim_rate = (boot_last[0] - boot_first[0]) / 1000 / (boot_last[1] - boot_first[1])
        assert sim_rate > 5.0
        assert first.get_srcComponent() == 1
        assert (first.type, first.autopilot, first.custom_mode) == (2, 3, 0)
        assert first.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        # the wall-rate cap: no stream floods the loopback at max speed-up
        attitude = [m for m in gcs.received if m.get_type() == "ATTITUDE"]
        assert len(attitude) < 60 * 4.5
    finally:
        rc, err = stop_process(proc)
        gcs.close()
    assert rc == 0, err


def test_auto_flight_in_a_process_logged(tmp_path):
    from qpsfly.telemetry import open_log

    port = free_udp_port()
    log = tmp_path / "auto.mcap"
    gcs = RawGcs(port, target_system=42)
    proc = start_sitl_process(port, "--sysid", "42", "--speedup", "max", "--home", HOME_ARG,
                              "--log", str(log), "--seed", "7")
    try:
        gcs.wait_heartbeat(20)
        gcs.start_heartbeats()
        h = LocalFrame(HOME).to_enu(HOME)
        pos = h + np.array([[0, 0, 0], [0, 0, 5], [10, 0, 5], [10, 10, 6]], float)
        plan = Plan(origin=HOME, positions_enu=pos, arrival_times_s=[0, 4, 9, 14])
        items = plan_to_items(plan)
        assert gcs.upload(items) == 0
        assert gcs.arm().result == 0
        assert gcs.set_mode(mavlink.COPTER_MODE_AUTO).result == 0
        done = gcs.recv_sim("MISSION_CURRENT", 40.0, lambda m: m.mission_state == 5)
        reached = [m.seq for m in gcs.received if m.get_type() == "MISSION_ITEM_REACHED"]
        assert done is not None and reached == [3, 5, 7]  # a 14 s mission
        gpos = gcs.recv("GLOBAL_POSITION_INT", 3)
        goal = plan.geodetic()[-1]
        assert abs(gpos.lat / 1e7 - goal[0]) < 1e-6 and abs(gpos.lon / 1e7 - goal[1]) < 1e-6
        assert abs(gpos.relative_alt / 1000 - 6.0) < 0.05
        esc = gcs.recv("ESC_TELEMETRY_1_TO_4", 3)
        assert all(2000 < rpm < 3000 for rpm in esc.rpm)  # hover ~255.7 rad/s = 2442 rpm
    finally:
        gcs.close()
        rc, err = stop_process(proc)  # SIGTERM: the log must be finished
    assert rc == 0, err
    data = open_log(log)
    assert data.limits()["tracking_error_max_m"] == 0.35
    assert data.metadata_json("run")["seed"] == 7
    err_max = np.nanmax(data.topic("/safety/extrema").field("max_tracking_error_m"))
    assert err_max <= 0.35
    rotor_max = np.nanmax(data.topic("/safety/extrema").field("max_rotor_speed_rad_s"))
    assert rotor_max <= 400.0
    reached_events = [e.seq for e in data.events if e.event == "waypoint_reached"]
    assert reached_events == [3, 5, 7]
    state = data.topic("/vehicle/state")
    dt = np.diff(state.t_ns)
    assert np.all(dt == 20_000_000)  # one sample per 20 ms of sim time
    assert data.has_topic("/mavlink/out/MISSION_ITEM_REACHED")
    assert data.has_topic("/mavlink/in/COMMAND_LONG")


def test_signing_key_file(tmp_path):
    key_file = tmp_path / "key.txt"
    key_file.write_text("correct horse battery staple\n")
    key = hashlib.sha256(b"correct horse battery staple").digest()
    port = free_udp_port()
    gcs = RawGcs(port, target_system=43)  # unsigned
    proc = start_sitl_process(port, "--sysid", "43", "--speedup", "max", "--home", HOME_ARG,
                              "--signing-key", str(key_file))
    signed = None
    try:
        gcs.wait_heartbeat(20)
        assert gcs.arm().result == mavlink.MAV_RESULT_DENIED
        signed = RawGcs(free_udp_port(), sysid=240, target_system=43, signing_key=key)
        signed.vehicle_addr = gcs.vehicle_addr
        assert signed.arm().result == mavlink.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()
        if signed is not None:
            signed.close()
        rc, err = stop_process(proc, sig=signal.SIGINT)  # Ctrl-C stops it cleanly too
    assert rc == 0, err
    assert "Traceback" not in err and "stopped at sim" in err


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "qpsfly", "sitl", *args], cwd=str(REPO),
                          capture_output=True, text=True, timeout=60, check=False)


def test_bad_command_lines_fail_with_one_line(tmp_path, capsys):
    from qpsfly.app.cli import main

    bad_mission = tmp_path / "bad.toml"
    bad_mission.write_text("[mission]\nname = 3\n")
    cases = [
        ("--home", "32.2,abc,7"),
        ("--speedup", "0"),
        ("--out", "udp:127.0.0.1:99999"),
        ("--signing-key", str(tmp_path / "missing.key")),
        ("--mission", str(tmp_path / "missing.toml")),
        ("--mission", str(bad_mission)),
        ("--log", str(tmp_path / "no" / "such" / "dir" / "x.mcap")),
        ("--sysid", "0"),
    ]
    for args in cases:  # in process: the dispatcher's one-line error, exit 2
        assert main(["sitl", *args, "--duration", "0.1"]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("qpsfly: error:"), (args, err)
    for args in cases[:2]:  # and as a real process: no traceback, exit status 2
        res = _cli(*args, "--duration", "0.1")
        assert res.returncode == 2, (args, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("qpsfly: error:"), (args, res.stderr)


def _write_tile(path, frame: LocalFrame, ground_m: float):
    """A flat 120 m x 120 m LAS 1.4 tile (UTM 12N) at ``ground_m`` AMSL with one box."""
    import laspy

    e0, n0 = frame.origin_utm
    xs, ys = np.meshgrid(np.arange(-60, 60, 0.5), np.arange(-60, 60, 0.5))
    zs = np.full(xs.shape, ground_m)
    zs[(np.abs(xs - 20) < 4) & (np.abs(ys) < 4)] += 6.0  # a small building
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = [0.01, 0.01, 0.01]
    header.offsets = [e0, n0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = xs.ravel() + e0, ys.ravel() + n0, zs.ravel()
    las.write(path)


def test_mission_file_sets_home_origin_and_logs_terrain(tmp_path):
    from qpsfly.telemetry import open_log

    origin = GeoPoint(32.2318344, -110.9543101, 0.0)
    frame = LocalFrame(origin)
    start = frame.to_geo([-10.0, -10.0, 753.0])
    goal = frame.to_geo([10.0, 15.0, 758.0])
    _write_tile(tmp_path / "tile.las", frame, 745.0)  # start and goal fly above it
    (tmp_path / "m.toml").write_text(
        "[mission]\nname = \"tiny\"\n"
        f"origin = [{origin.lat_deg}, {origin.lon_deg}, 0.0]\n"
        f"start = [{start.lat_deg}, {start.lon_deg}, 753.0]\n"
        f"goal = [{goal.lat_deg}, {goal.lon_deg}, 758.0]\n"
        "[terrain]\nfiles = [\"tile.las\"]\ncrs = \"EPSG:32612\"\nmargin = 20.0\n"
        "[safety]\ndelta = 0.3\n"
    )
    port = free_udp_port()
    gcs = RawGcs(port, target_system=44)
    log = tmp_path / "m.mcap"
    proc = start_sitl_process(port, "--sysid", "44", "--speedup", "max", "--mission",
                              str(tmp_path / "m.toml"), "--log", str(log))
    try:
        gcs.wait_heartbeat(60)
        lp = gcs.recv("LOCAL_POSITION_NED", 5)
        # LOCAL_NED origin = the mission origin (altitude 0): home = start at (-10, -10) ENU
        assert np.allclose([lp.x, lp.y, lp.z], [-10.0, -10.0, -753.0], atol=0.01)
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        home = gcs.recv("HOME_POSITION", 3)
        assert abs(home.latitude / 1e7 - start.lat_deg) < 2e-7
    finally:
        gcs.close()
        rc, err = stop_process(proc)
    assert rc == 0, err
    data = open_log(log)
    assert len(data.topic("/terrain/grid")) == 1
    assert data.metadata_json("mission")["name"] == "tiny"
    assert data.limits()["tracking_error_max_m"] == 0.3

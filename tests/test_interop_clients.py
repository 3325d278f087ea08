"""Third-party clients fly our exported missions on the SITL over real UDP.

Vehicles come from the project's own pytest plugin (``make_sitl``, ``flight_log``).

* pymavlink's ``mavwp.MAVWPLoader`` loads our QGC WPL 110 export; a small driver loop using
  only pymavlink answers the vehicle's requests (the standard mission protocol), once with
  the loader's float MISSION_ITEMs and once converted to MISSION_ITEM_INT (as MAVProxy does).
* MAVProxy (the pip package, headless, driven through its stdin): ``wp load``, ``arm
  throttle``, ``mode AUTO``; a second listener on another vehicle output sees every
  MISSION_ITEM_REACHED.
* MAVSDK (the pip package ``mavsdk`` >= 4: the native C++ library through ctypes):
  MissionRaw upload and download of our items, Action arm, MissionRaw start, progress to
  the end; the vehicle's own MCAP log then passes every check.
"""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from test_mavlink_support import free_udp_port, short_plan

from qpsfly.formats.wpl import write_wpl
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.mavlink.mission import MissionClient
from qpsfly.plan import TrajectoryKind
from qpsfly.protocol.mission_items import decode_route, plan_to_items

pytestmark = pytest.mark.slow


#: Both trajectory kinds: full stops travel as NAV_WAYPOINT, non-stop legs as
#: NAV_SPLINE_WAYPOINT (the same timed waypoints; their durations are whole milliseconds).
KINDS = pytest.mark.parametrize("kind", list(TrajectoryKind), ids=[k.value for k in TrajectoryKind])


def _plan_of(kind: TrajectoryKind):
    return dataclasses.replace(short_plan(), trajectory=kind)


def _mavwp_upload(conn, loader, *, as_int: bool, timeout_s: float = 10.0):
    """The standard upload, pymavlink only: COUNT, answer each request, wait for the ACK."""
    ts, tc = conn.target_system, conn.target_component
    conn.mav.mission_count_send(ts, tc, loader.count(), 0)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"],
                              blocking=True, timeout=0.5)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        wp = loader.wp(msg.seq)
        wp.target_system, wp.target_component = ts, tc
        if as_int:
            conn.mav.mission_item_int_send(
                ts, tc, wp.seq, wp.frame, wp.command, wp.current, wp.autocontinue,
                wp.param1, wp.param2, wp.param3, wp.param4,
                round(wp.x * 1e7), round(wp.y * 1e7), wp.z, 0)
        else:
            conn.mav.send(wp)
    raise AssertionError("no MISSION_ACK from the vehicle")


@pytest.mark.parametrize("as_int", [False, True], ids=["float_items", "int_items"])
def test_mavwp_loader_uploads_our_wpl(tmp_path, as_int, make_sitl):
    # qpsfly.mavlink (imported above) has selected MAVLink 2 before mavutil loads
    from pymavlink import mavutil, mavwp

    plan = short_plan()
    items = plan_to_items(plan)
    path = tmp_path / "mission.waypoints"
    write_wpl(plan, path)
    loader = mavwp.MAVWPLoader()
    assert loader.load(str(path)) == len(items)
    vehicle = make_sitl(sysid=51 if as_int else 52)
    conn = mavutil.mavlink_connection(vehicle.url, source_system=255)
    try:
        assert conn.wait_heartbeat(timeout=20) is not None
        assert conn.target_system == vehicle.sysid
        assert _mavwp_upload(conn, loader, as_int=as_int) == 0  # MAV_MISSION_ACCEPTED
    finally:
        conn.close()
    with MavlinkLink(vehicle.url) as link:
        link.wait_vehicle(10.0)
        down = list(MissionClient(link).download().items)
    assert len(down) == len(items)
    if as_int:
        assert down == items
        np.testing.assert_allclose(decode_route(down).leg_durations_s, plan.durations_s,
                                   atol=1e-3)
    else:
        # float32 degrees: ~4e-6 deg resolution at 32 deg lat, ~8e-6 deg at 111 deg lon
        for got, want in zip(down, items):
            assert (got.command, got.frame, got.param1, got.param2, got.z) == (
                want.command, want.frame, want.param1, want.param2, want.z)
            assert abs(got.x - want.x) <= 20 and abs(got.y - want.y) <= 40


@KINDS
def test_mavproxy_flies_our_wpl_in_auto(tmp_path, make_sitl, kind):
    plan = _plan_of(kind)
    items = plan_to_items(plan)
    nav_seqs = decode_route(items).seqs
    path = tmp_path / "mission.waypoints"
    write_wpl(plan, path)
    listen_port = free_udp_port()
    sitl = make_sitl(sysid=53, speedup="5", args=("--out", f"udp:127.0.0.1:{listen_port}"))
    port, sysid = sitl.port, sitl.sysid
    with MavlinkLink(f"udpin:127.0.0.1:{listen_port}", heartbeat_period_s=0) as listener:
        listener.wait_vehicle(20.0)
        reached = listener.subscribe("MISSION_ITEM_REACHED")
        texts = listener.subscribe("STATUSTEXT")
        proc = subprocess.Popen(
            [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}",
             "--no-state", f"--target-system={sysid}",
             "--default-modules=wp,mode,arm,cmdlong,misc"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, cwd=tmp_path)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
        reader.start()

        def wait_output(pattern: str, timeout_s: float) -> None:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if any(re.search(pattern, line) for line in list(lines)):
                    return
                if proc.poll() is not None:
                    break
                time.sleep(0.05)
            raise AssertionError(f"MAVProxy never printed {pattern!r}:\n{''.join(lines)}")

        def command(text: str) -> None:
            proc.stdin.write(text + "\n")
            proc.stdin.flush()

        try:
            wait_output(rf"Detected vehicle {sysid}:1", 30.0)
            command(f"wp load {path}")
            wait_output(r"MISSION_ACK: TYPE_MISSION: ACCEPTED", 20.0)
            command("arm throttle")
            wait_output(r"COMPONENT_ARM_DISARM: ACCEPTED", 20.0)
            command("mode AUTO")
            wait_output(r"DO_SET_MODE: ACCEPTED", 20.0)
            wait_output(r"Mission complete", 60.0)
        finally:
            proc.stdin.close()  # EOF ends MAVProxy's input loop
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        seen = [m.seq for m in reached.drain()]
        assert seen[-len(nav_seqs):] == list(nav_seqs)
        # the vehicle flew the mission as uploaded: no spline leg fell back to full stops
        said = [m.text for m in texts.drain()]
        assert any("Mission complete" in t for t in said), said
        assert not any(t.startswith("Spline:") for t in said), said
        with MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
            link.wait_vehicle(10.0)
            down = list(MissionClient(link).download().items)
        # MAVProxy converts the file's degrees to int32 by truncation; the file's quarter
        # unit away from zero makes that exact
        assert len(down) == len(items)
        for got, want in zip(down, items):
            assert (got.x, got.y) == (want.x, want.y)
            assert (got.command, got.param2, got.z) == (want.command, want.param2, want.z)
        assert decode_route(down).spline == decode_route(items).spline
        assert sitl.running


@KINDS
def test_mavsdk_uploads_and_flies_our_mission(make_sitl, flight_log, kind):
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.mission_raw import MissionItem as MavsdkItem
    from mavsdk.plugins.mission_raw import MissionRaw
    from mavsdk.plugins.telemetry import Telemetry

    from qpsfly.frames import LocalFrame
    from qpsfly.telemetry.check import SafetyCondition, check_log

    plan = _plan_of(kind)
    items = plan_to_items(plan)
    fields = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2",
              "param3", "param4", "x", "y", "z", "mission_type")
    vehicle = make_sitl(sysid=1, speedup="10")
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert int(mavsdk.add_any_connection(f"udpin://127.0.0.1:{vehicle.port}")) == 0
        system = mavsdk.first_autopilot(20.0)
        assert system is not None, "MAVSDK found no autopilot"
        telemetry = Telemetry(system)  # subscribes now: positions arrive during the flight
        mission = MissionRaw(system)
        mission.upload_mission([MavsdkItem(**{f: getattr(it, f) for f in fields})
                                for it in items])
        down = mission.download_mission()
        assert [tuple(getattr(d, f) for f in fields) for d in down] == [
            tuple(getattr(it, f) for f in fields) for it in items]
        Action(system).arm()
        mission.start_mission()
        deadline = time.monotonic() + 60
        progress = mission.mission_progress()
        while time.monotonic() < deadline and not (
                progress.total == len(items) and progress.current == progress.total):
            time.sleep(0.1)
            progress = mission.mission_progress()
        assert progress.current == progress.total == len(items), progress
        time.sleep(0.5)  # a few telemetry periods at the goal
        here = telemetry.position()
    finally:
        mavsdk.destroy()
    assert vehicle.running
    goal = plan.positions_enu[-1]
    frame = LocalFrame(plan.origin)
    seen = frame.geodetic_to_enu(here.latitude_deg, here.longitude_deg,
                                 here.absolute_altitude_m)
    assert np.linalg.norm(np.asarray(seen, float) - goal) < 0.1  # MAVSDK's own telemetry
    log = flight_log(vehicle)
    report = check_log(log)
    # no terrain (no mission): everything but the clearance measured, nothing failing
    assert not report.failed and report.unmeasured == [SafetyCondition.CLEARANCE], report
    reached = [e.seq for e in log.events if e.event == "waypoint_reached"]
    assert reached == list(decode_route(items).seqs)
    assert not any(e.event == "spline_fallback" for e in log.events)

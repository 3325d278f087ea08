"""What ground stations do to the vehicle, over real UDP against the SITL subprocess:
signing holes (replays from another port, unsigned spoofs), two ``qpsfly upload`` at
once, and a vehicle that goes quiet for a few seconds under ``qpsfly fly``. The parts'
own rules: tests/test_sim_endpoint.py, test_sim_adapter.py, test_sim_mission_server.py."""

from __future__ import annotations

import hashlib
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_mavlink_support import REPO, SitlProcess, free_udp_port, short_plan
from test_sitl_support import RawGcs

from qpsfly.app.fly import load_mission_source
from qpsfly.formats.plan_json import write_plan
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.mavlink.mission import MissionClient
from qpsfly.telemetry import open_log

pytestmark = pytest.mark.slow

KEY = hashlib.sha256(b"qpsfly multi-gcs key").digest()
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def _qpsfly(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "qpsfly", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_vehicle(port: int) -> None:
    # the vehicle may take a while to start on a loaded host (numba cache, imports)
    with MavlinkLink(f"udpin:127.0.0.1:{port}", heartbeat_period_s=0) as probe:
        probe.wait_vehicle(60.0)


class _SignedRig:
    """A signed SITL process; a signed ground station and an unsigned one with the same
    ids (255/190) on two of its output ports."""

    def __init__(self, sysid: int):
        p1, p2 = free_udp_port(), free_udp_port()
        self.sysid = sysid
        self.sitl = SitlProcess(p1, sysid, signing_key=KEY, extra_ports=(p2,),
                                args=("--gcs-timeout", "0")).start()
        self.signed = RawGcs(p1, target_system=sysid, signing_key=KEY)
        self.spoof = RawGcs(p2, target_system=sysid)
        self.signed.wait_heartbeat(60.0)
        self.spoof.wait_heartbeat(10.0)

    def close(self) -> None:
        self.signed.close()
        self.spoof.close()
        self.sitl.stop()


@pytest.fixture
def signed_rig():
    rigs = []

    def make(sysid: int) -> _SignedRig:
        rigs.append(_SignedRig(sysid))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def test_signing_a_signed_arm_replayed_from_another_port_is_refused(signed_rig):
    r = signed_rig(73)
    deadline = time.monotonic() + 20.0
    while True:  # capture a signed ARM that the vehicle accepts
        frame = bytes(mavlink.MAVLink_command_long_message(
            r.sysid, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(r.signed.mav))
        r.signed.send_bytes(frame)
        ack = r.signed.recv("COMMAND_ACK", 3.0, lambda m: m.command == ARM)
        if ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
            break
        assert time.monotonic() < deadline, "the vehicle never armed"
        time.sleep(0.2)  # temporarily rejected while it starts up
    assert r.signed.arm(False).result == mavlink.MAV_RESULT_ACCEPTED
    r.signed.send_bytes(frame)  # replayed from the same port: refused ...
    ack = r.signed.recv("COMMAND_ACK", 3.0, lambda m: m.command == ARM)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED
    r.spoof.send_bytes(frame)  # ... and from another port too
    ack = r.spoof.recv("COMMAND_ACK", 3.0, lambda m: m.command == ARM)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED
    hb = r.signed.recv("HEARTBEAT", 3.0, lambda m: m.get_srcSystem() == r.sysid)
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_signing_an_unsigned_mission_ack_does_not_abort_a_signed_upload(signed_rig):
    r = signed_rig(72)
    items = load_mission_source_items()
    r.signed.send(mavlink.MAVLink_mission_count_message(r.sysid, 1, len(items), 0))
    req = r.signed.recv("MISSION_REQUEST_INT", 3.0)
    assert req is not None and req.seq == 0
    r.spoof.send(mavlink.MAVLink_mission_ack_message(
        r.sysid, 1, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0))
    time.sleep(0.2)  # the spoof is in before the rest of the upload
    result = None
    while result is None:
        r.signed.send(items[req.seq].to_message(r.signed.mav, r.sysid, 1))
        req = r.signed.recv({"MISSION_REQUEST_INT", "MISSION_ACK"}, 3.0)
        assert req is not None, "the upload was abandoned"
        if req.get_type() == "MISSION_ACK":
            result = req.type
    assert result == mavlink.MAV_MISSION_ACCEPTED


def test_signing_an_unsigned_request_data_stream_cuts_nobodys_telemetry(signed_rig):
    r = signed_rig(71)
    r.spoof.send(mavlink.MAVLink_request_data_stream_message(
        r.sysid, 1, mavlink.MAV_DATA_STREAM_ALL, 0, 0))
    time.sleep(0.5)
    for gcs in (r.signed, r.spoof):
        gcs.poll()
        types = {m.get_type() for m in gcs.collect(1.5)}
        assert {"ATTITUDE", "LOCAL_POSITION_NED"} <= types, types


def load_mission_source_items():
    from qpsfly.protocol.mission_items import plan_to_items

    return plan_to_items(short_plan())


def test_two_concurrent_uploads_leave_exactly_one_mission(tmp_path):
    """Two ``qpsfly upload`` of different files at once, from two ground ports with the
    same ids, three times: the vehicle always holds exactly one of the files, each commit
    is one client's printed success, and the last success is what the vehicle holds."""
    sysid = 74
    p1, p2 = free_udp_port(), free_udp_port()
    log_path = tmp_path / "sitl.mcap"
    rounds = [(18, 19), (20, 21), (22, 23)]  # legs: item counts differ in every file
    outcomes = []
    with SitlProcess(p1, sysid, extra_ports=(p2,), log_path=log_path) as sitl:
        _wait_vehicle(p1)
        for k, legs in enumerate(rounds):
            files, items = [], []
            for n, dx in zip(legs, (1.0, -1.0), strict=True):
                path = tmp_path / f"r{k}_{n}.json"
                write_plan(short_plan(legs=[(dx, 0.5, 0.1, 2.0)] * n), path)
                files.append(path)
                items.append(list(load_mission_source(path).items))
            procs = [_qpsfly("upload", str(f), "--to", f"udpin:127.0.0.1:{p}",
                             "--connect-timeout", "30")
                     for f, p in zip(files, (p1, p2), strict=True)]
            errs = [proc.communicate(timeout=120)[1] for proc in procs]
            printed = []
            for proc, err, its in zip(procs, errs, items, strict=True):
                ok = re.search(r"uploaded (\d+) items to system 74", err)
                if proc.returncode == 0:
                    assert ok and int(ok.group(1)) == len(its), err
                    printed.append(len(its))
                else:  # a clean failure: one error line, the vehicle was busy
                    assert proc.returncode == 2 and not ok, err
                    assert err.strip().splitlines()[-1].startswith("qpsfly: error: "), err
                    assert "DENIED" in err and "Traceback" not in err, err
            with MavlinkLink(f"udpin:127.0.0.1:{p1}") as link:
                link.wait_vehicle(10.0)
                held = list(MissionClient(link).download().items)
            assert sum(held == its for its in items) == 1, "the vehicle holds a mixed mission"
            assert printed, errs
            outcomes.append((legs, [len(i) for i in items], printed, len(held),
                             any("DENIED" in e for e in errs)))
        assert sitl.alive
    log = open_log(log_path)
    commits = [int(e.text.split()[0]) for e in log.events if e.event == "mission_uploaded"]
    for _, counts, printed, held_count, _ in outcomes:
        mine = [n for n in commits if n in counts]
        # every commit is a printed success and vice versa; the last one is what it holds
        assert sorted(mine) == sorted(printed) and mine[-1] == held_count, (commits, outcomes)
    # the uploads really ran into each other (both waited for the same heartbeat): the
    # vehicle said DENIED, and the client it said it to told its user
    acks = log.topic("/mavlink/out/MISSION_ACK").messages
    assert any(m["type"] == mavlink.MAV_MISSION_DENIED for m in acks), acks
    assert any(denied for *_, denied in outcomes), outcomes


def _pause_when_auto(sitl: SitlProcess, port: int, pause_s: float, done: threading.Event):
    """On the vehicle's extra output: once it flies AUTO, freeze the SITL for pause_s."""
    gcs = RawGcs(port, target_system=sitl.sysid)
    try:
        hb = gcs.recv("HEARTBEAT", 60.0, lambda m: m.get_srcSystem() == sitl.sysid
                      and m.custom_mode == 3 and m.base_mode & 128)
        if hb is not None:
            sitl.proc.send_signal(signal.SIGSTOP)
            time.sleep(pause_s)
            sitl.proc.send_signal(signal.SIGCONT)
            done.set()
    finally:
        gcs.close()


@pytest.mark.parametrize(("timeout_args", "survives"), [((), True),
                                                        (("--heartbeat-timeout", "2"), False)])
def test_fly_heartbeat_timeout(tmp_path, timeout_args, survives):
    """The vehicle goes quiet for 3.6 s of wall time mid-flight (beyond the old fixed 3 s):
    ``qpsfly fly`` rides it out with the default heartbeat timeout (5 s) and gives up with
    ``--heartbeat-timeout 2``."""
    path = tmp_path / "plan.json"
    write_plan(short_plan(), path)
    p1, p2 = free_udp_port(), free_udp_port()
    paused = threading.Event()
    with SitlProcess(p1, 75 + int(survives), speedup="1", extra_ports=(p2,),
                     args=("--gcs-timeout", "0")) as sitl:
        _wait_vehicle(p1)
        watcher = threading.Thread(target=_pause_when_auto, args=(sitl, p2, 3.6, paused),
                                   daemon=True)
        watcher.start()
        proc = _qpsfly("fly", str(path), "--to", f"udpin:127.0.0.1:{p1}", "--connect-timeout",
                       "30", "--timeout", "90", "--no-progress", *timeout_args)
        _, err = proc.communicate(timeout=150)
        watcher.join(10.0)
    assert paused.is_set(), err
    if survives:
        assert proc.returncode == 0, err
        assert "completed: mission complete; reached 2/2 waypoints" in err
    else:
        assert proc.returncode == 2, err
        lines = err.strip().splitlines()
        assert lines[-1].startswith("qpsfly: error: vehicle heartbeat lost"), err


def test_fly_heartbeat_timeout_must_be_positive(tmp_path):
    path = tmp_path / "plan.json"
    write_plan(short_plan(), path)
    for bad in ("0", "-1", "nan"):
        proc = _qpsfly("fly", str(path), "--heartbeat-timeout", bad, "--to",
                       f"udpin:127.0.0.1:{free_udp_port()}", "--connect-timeout", "0.5")
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 2 and err.strip().splitlines() == [
            f"qpsfly: error: --heartbeat-timeout {float(bad):g}: must be > 0 s"], err


def test_upload_as_another_ground_station_id(tmp_path):
    """``--sysid/--compid`` are the ids the vehicle sees (and answers)."""
    path = tmp_path / "plan.json"
    write_plan(short_plan(), path)
    port = free_udp_port()
    log_path = tmp_path / "sitl.mcap"
    with SitlProcess(port, 77, log_path=log_path):
        _wait_vehicle(port)
        proc = _qpsfly("upload", str(path), "--to", f"udpin:127.0.0.1:{port}",
                       "--connect-timeout", "30", "--sysid", "201", "--compid", "7")
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0 and "uploaded" in err, err
    log = open_log(log_path)
    acks = log.topic("/mavlink/out/MISSION_ACK").messages
    assert [(m["target_system"], m["target_component"], m["type"]) for m in acks] == [
        (201, 7, mavlink.MAV_MISSION_ACCEPTED)]
    for bad in (("--sysid", "0"), ("--compid", "256")):
        proc = _qpsfly("upload", str(path), *bad, "--to", f"udpin:127.0.0.1:{port}",
                       "--connect-timeout", "0.5")
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 2 and err.strip().splitlines() == [
            f"qpsfly: error: {bad[0]} {bad[1]}: must be 1..255"], err


def test_a_stranger_that_stalls_holds_the_vehicle_under_two_seconds():
    """One MISSION_COUNT from a stranger, then silence: the vehicle cancels that transfer
    within 2 s of wall time, and another ground station, told DENIED meanwhile, backs off
    and gets its upload in."""
    p1, p2 = free_udp_port(), free_udp_port()
    items = load_mission_source_items()
    with SitlProcess(p1, 78, extra_ports=(p2,)):
        stranger = RawGcs(p2, target_system=78)
        try:
            stranger.wait_heartbeat(60.0)
            with MavlinkLink(f"udpin:127.0.0.1:{p1}") as link:
                link.wait_vehicle(10.0)
                stranger.send(mavlink.MAVLink_mission_count_message(78, 1, 5, 0))
                t0 = time.monotonic()
                assert stranger.recv("MISSION_REQUEST_INT", 3.0) is not None
                cancelled: list[float] = []

                def listen():
                    ack = stranger.recv("MISSION_ACK", 5.0)
                    if ack is not None and ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED:
                        cancelled.append(time.monotonic() - t0)

                listener = threading.Thread(target=listen, daemon=True)
                listener.start()
                busy: list[tuple[str, float]] = []
                report = MissionClient(link).upload_when_free(
                    items, on_busy=lambda text, wait_s: busy.append((text, wait_s)))
                listener.join(6.0)
                assert list(MissionClient(link).download().items) == items
        finally:
            stranger.close()
    assert cancelled and cancelled[0] <= 2.0, cancelled
    assert busy and "MAV_MISSION_DENIED" in busy[0][0] and busy[0][1] == 0.5, busy
    assert report.result.value == "success" and report.n_items == len(items)

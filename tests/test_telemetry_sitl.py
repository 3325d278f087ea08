"""Telemetry-log assertions on real SITL flights over loopback UDP.

Each test starts ``python -m qpsfly sitl ... --speedup max --log run.mcap`` as a separate
process on its own port and sysid, flies a short timed mission with a small pymavlink ground
station (upload with the mission codec, arm, AUTO, wait for MISSION_CURRENT COMPLETE), stops
the vehicle with SIGINT (or SIGKILL), and asserts on the MCAP file it wrote.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft202012Validator

pytest.importorskip("sim.loop", reason="the SITL (sim/) is not importable")
mavutil = pytest.importorskip("pymavlink.mavutil")

from qpsfly.app.cli import main as qpsfly_main
from qpsfly.formats.plan_json import read_plan, write_plan
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.telemetry import LogError, open_log
from qpsfly.telemetry.check import check_log

HOME = GeoPoint(32.2333, -110.9504, 740.0)
FRAME = LocalFrame(HOME)
REPO = Path(__file__).resolve().parents[1]
MISSION_COMPLETE = 5


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _plan(times, home: GeoPoint = HOME) -> Plan:
    p0 = LocalFrame(home).to_enu(home)
    pos = np.array([p0, p0 + [0, 0, 8.0], p0 + [8.0, 0, 8.0], p0 + [8.0, 8.0, 10.0]])
    return Plan(home, pos, np.asarray(times, dtype=float))


class Sitl:
    """A `qpsfly sitl` process and a pymavlink ground station talking to it."""

    def __init__(self, tmp: Path, sysid: int, log_name: str = "run.mcap",
                 mission: Path | None = None, preexec_fn=None) -> None:
        self.port = _free_udp_port()
        self.sysid = sysid
        self.log_path = tmp / log_name
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}",
                                              source_system=250, source_component=190)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        # a file, not a pipe: a chatty vehicle must never block on a full stderr pipe
        self._errfile = open(tmp / f"sitl_{sysid}.err", "w+")  # noqa: SIM115
        where = (["--mission", str(mission)] if mission is not None
                 else ["--home", f"{HOME.lat_deg},{HOME.lon_deg},{HOME.alt_m}"])
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "qpsfly", "sitl", *where, "--out",
             f"udp:127.0.0.1:{self.port}", "--sysid", str(sysid), "--speedup", "max",
             "--gcs-timeout", "0", "--seed", "42", "--log", str(self.log_path)],
            stdout=subprocess.DEVNULL, stderr=self._errfile, text=True, cwd=REPO, env=env,
            # only setrlimit and signal run in the child (resource imported before the fork)
            preexec_fn=preexec_fn)  # noqa: PLW1509
        self._last_hb = 0.0

    # -- ground station ---------------------------------------------------------------
    def _heartbeat(self) -> None:
        if time.monotonic() - self._last_hb > 0.5:
            self.gcs.mav.heartbeat_send(6, 8, 0, 0, 4)  # GCS, INVALID autopilot
            self._last_hb = time.monotonic()

    def recv(self, types, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._heartbeat()
            if self.proc.poll() is not None:
                self._errfile.seek(0)
                raise AssertionError(f"SITL exited: {self._errfile.read()[-2000:]}")
            msg = self.gcs.recv_match(type=types, blocking=True, timeout=0.1)
            if msg is not None and msg.get_srcSystem() == self.sysid:
                return msg
        return None

    def wait_ready(self) -> None:
        assert self.recv("HEARTBEAT", 30.0) is not None, "no heartbeat from the SITL"
        # udpin only knows where the vehicle is once it has heard it: greet it now
        self._last_hb = 0.0
        self._heartbeat()

    def command(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        for _ in range(10):
            self.gcs.mav.command_long_send(self.sysid, 1, command, 0, *p)
            ack = self.recv("COMMAND_ACK", 1.0)
            if ack is not None and ack.command == command:
                return int(ack.result)
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def upload(self, plan: Plan) -> None:
        from qpsfly.protocol.mission_items import plan_to_items

        items = plan_to_items(plan)
        self.gcs.mav.mission_count_send(self.sysid, 1, len(items), 0)
        deadline = time.monotonic() + 90.0  # a cold numba cache compiles for a while
        while time.monotonic() < deadline:
            msg = self.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], 2.0)
            if msg is None:
                self.gcs.mav.mission_count_send(self.sysid, 1, len(items), 0)
                continue
            if msg.get_type() == "MISSION_ACK":
                assert msg.type == 0, f"mission refused: {msg.type}"
                return
            self.gcs.mav.send(items[msg.seq].to_message(self.gcs.mav, self.sysid, 1))
        raise AssertionError("mission upload timed out")

    def fly(self, plan: Plan, timeout_s: float = 60.0) -> bool:
        """Upload, arm, AUTO; True when the vehicle reports the mission COMPLETE."""
        self.upload(plan)
        for _ in range(20):
            if self.command(400, 1.0) == 0:  # MAV_CMD_COMPONENT_ARM_DISARM
                break
            time.sleep(0.2)
        else:
            raise AssertionError("vehicle refused to arm")
        assert self.command(176, 1.0, 3.0) == 0  # DO_SET_MODE custom AUTO
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(["MISSION_CURRENT", "HEARTBEAT"], 1.0)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1 \
                    and not msg.base_mode & 128:
                return False  # disarmed (e.g. a simulation fault) before completion
            if getattr(msg, "mission_state", 0) == MISSION_COMPLETE:
                return True
        return False

    def stop(self, sig: int = signal.SIGINT) -> int:
        try:
            if self.proc.poll() is None:
                self.proc.send_signal(sig)
            return self.proc.wait(timeout=30)
        finally:
            self.gcs.close()
            self._errfile.close()
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    """Two flights: a feasible plan and one whose legs are far too short."""
    tmp = tmp_path_factory.mktemp("sitl")
    out = {}
    # 8 m legs in 1.8 s need ~506 rad/s (s_max 400) yet stay flyable (dynamics core)
    for name, sysid, times in (("good", 61, [0.0, 5.0, 10.0, 15.0]),
                               ("fast", 62, [0.0, 5.0, 6.8, 8.6])):
        sitl = Sitl(tmp, sysid, f"{name}.mcap")
        try:
            sitl.wait_ready()
            completed = sitl.fly(_plan(times))
            time.sleep(0.3)
        finally:
            code = sitl.stop()
        plan_file = tmp / f"{name}.json"
        write_plan(_plan(times), plan_file)
        out[name] = (sitl.log_path, plan_file, completed, code)
    return out


def _check_json(capsys, *argv):
    code = qpsfly_main(["check", *map(str, argv), "--json"])
    out, _ = capsys.readouterr()
    doc = json.loads(out)
    return code, doc, {c["name"]: c for c in doc["checks"]}


def test_sitl_flight_log_passes_check(flights, capsys):
    log_path, plan_file, completed, code = flights["good"]
    assert completed and code == 0
    log = open_log(log_path)  # complete file: the SITL finished it on SIGINT
    # the MAVLink conversation both ways
    for topic in ("/mavlink/in/MISSION_COUNT", "/mavlink/in/MISSION_ITEM_INT",
                  "/mavlink/out/MISSION_REQUEST_INT", "/mavlink/out/MISSION_ACK",
                  "/mavlink/in/COMMAND_LONG", "/mavlink/out/COMMAND_ACK",
                  "/mavlink/out/HEARTBEAT", "/mavlink/in/HEARTBEAT",
                  "/mavlink/out/MISSION_ITEM_REACHED", "/mission/plan"):
        assert log.has_topic(topic), topic
    events = [e.event for e in log.events]
    for name in ("mission_uploaded", "armed", "mission_start", "waypoint_reached",
                 "mission_complete"):
        assert name in events, name
    plan_msg = log.topic("/mission/plan").messages[-1]
    assert [round(w["t"], 3) for w in plan_msg["waypoints"]] == [5.0, 10.0, 15.0]
    assert log.metadata_json("run")["seed"] == 42
    # the vehicle records its limits twice (limits and run.limits), and they agree
    assert log.metadata_json("run")["limits"] == log.metadata_json("limits")
    # --home only: no terrain in the log, so clearance was not measured -- inconclusive
    code, doc, by = _check_json(capsys, log_path)
    assert code == 3 and doc["verdict"] == "inconclusive", doc
    assert doc["unmeasured"] == ["clearance > epsilon"]
    assert by["clearance"]["status"] == "skip"
    assert by["limits recorded consistently"]["status"] == "pass"
    # with a map (whose origin is not the log's home): every condition measured, PASS
    map_file = _shifted_map(log_path.parent / "shifted.npz")
    code, doc, by = _check_json(capsys, log_path, "--map", map_file)
    assert code == 0, [c for c in doc["checks"] if c["status"] == "fail"]
    assert doc["verdict"] == "pass" and doc["passed"] is True
    assert by["clearance"]["status"] == "pass" and by["clearance"]["value"] > 1.9
    assert "re-expressed via WGS84" in by["clearance"]["detail"]
    assert by["tracking error (every step)"]["status"] == "pass"
    assert by["rotor speed max (every step)"]["value"] < 400.0
    arrivals = {w["seq"]: w for w in doc["waypoints"]}
    assert len(arrivals) == 3 and all(w["source"] == "event" for w in arrivals.values())
    assert all(abs(w["time_error_s"]) <= 0.05 for w in arrivals.values())
    # and against the plan.json it was flown from: its waypoint 0 is home (t = 0, the
    # mission start), the others map to the NAV items' reached events in order
    code, doc, by = _check_json(capsys, log_path, "--plan", plan_file, "--map", map_file)
    assert code == 0, [c for c in doc["checks"] if c["status"] == "fail"]
    assert [w["seq"] for w in doc["waypoints"]] == [None, 3, 5, 7]
    assert [w["source"] for w in doc["waypoints"]] == ["mission start", "event", "event",
                                                       "event"]
    assert by["waypoint 3 (seq 7) arrival time"]["status"] == "pass"


def _shifted_map(path: Path) -> Path:
    """Ground at 738 m (home is 740 m) around the flight, in a frame whose origin is 200 m
    east of home, with an 800 m tower where the flight's raw local metres would put it."""
    from qpsfly.terrain import ElevationMap

    east = FRAME.to_geo([200.0, 0.0, 0.0])
    i0, j0 = -240, -30
    elev = np.full((80, 290), 738.0, dtype=np.float32)
    elev[-5 - j0:15 - j0, -5 - i0:15 - i0] = 800.0
    emap = ElevationMap.from_elevation(elev, i0, j0, 1.0, 1.0,
                                       meta={"origin": [east.lat_deg, east.lon_deg, 0.0]})
    return emap.save(path)


def _edit_metadata(src: Path, dst: Path, name: str, edit) -> None:
    """Copy an MCAP file record by record, with metadata record ``name`` edited."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        writer = Writer(g)
        writer.start(profile=reader.get_header().profile, library="an editor")
        sids = {k: writer.register_schema(v.name, v.encoding, v.data)
                for k, v in summary.schemas.items()}
        cids = {k: writer.register_channel(v.topic, v.message_encoding, sids[v.schema_id],
                                           v.metadata) for k, v in summary.channels.items()}
        for md in reader.iter_metadata():
            writer.add_metadata(md.name, edit(dict(md.metadata)) if md.name == name
                                else dict(md.metadata))
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            writer.add_message(cids[channel.id], msg.log_time, msg.data, msg.publish_time,
                               msg.sequence)
        writer.finish()


def test_edited_limits_in_the_metadata_do_not_make_a_pass(flights, tmp_path, capsys):
    """The fast flight (rotor speeds > 450 rad/s) with its metadata's s_max edited to 500:
    the vehicle's other records of its limits disagree (a failing row), and the strictest
    recorded s_max is the one applied."""
    log_path, *_ = flights["fast"]
    edited = tmp_path / "edited.mcap"
    _edit_metadata(log_path, edited, "limits",
                   lambda md: dict(md, rotor_speed_max_rad_s="500.0"))
    assert open_log(edited).limits()["rotor_speed_max_rad_s"] == 500.0
    code, doc, by = _check_json(capsys, edited)
    assert code == 1
    row = by["limits recorded consistently"]
    assert row["status"] == "fail" and row["value"] == 1.0
    assert row["detail"].startswith("disagree: s_max: limits 500, run.limits 400, "
                                    "parameters 400"), row
    assert "/mission/plan 400" in row["detail"]
    for name in ("rotor speed max (samples)", "rotor speed max (every step)"):
        assert by[name]["status"] == "fail" and by[name]["limit"] == 400.0, by[name]
        assert by[name]["first_value"] > 450.0
    assert doc["limit_sources"]["rotor_speed_max_rad_s"].startswith(
        "log metadata (run.limits, the strictest of 4 disagreeing places)"), doc
    # both copies edited alike: the /mission/plan and parameters records still disagree
    both = tmp_path / "both.mcap"

    def edit_run(md):
        limits = json.loads(md["limits"])
        return dict(md, limits=json.dumps(dict(limits, rotor_speed_max_rad_s=500.0)))

    _edit_metadata(edited, both, "run", edit_run)
    code, _, by = _check_json(capsys, both)
    assert code == 1 and by["limits recorded consistently"]["status"] == "fail"
    assert by["rotor speed max (every step)"]["limit"] == 400.0


def test_sitl_log_messages_validate_against_their_schemas(flights):
    log_path, *_ = flights["good"]
    log = open_log(log_path)
    n = 0
    for topic in log.topics:
        validator = Draft202012Validator(log.schemas[topic])
        for msg in log.topic(topic).messages:
            err = next(iter(validator.iter_errors(msg)), None)
            assert err is None, f"{topic}: {err.message}"
            n += 1
    assert n == sum(log.message_counts.values()) > 1000


def test_sitl_flight_with_too_short_legs_is_rejected(flights, capsys):
    log_path, _, completed, code = flights["fast"]
    assert completed and code == 0  # the vehicle got there, but not safely
    code, _, by = _check_json(capsys, log_path)
    assert code == 1
    failed = {k for k, c in by.items() if c["status"] == "fail"}
    assert {"rotor speed max (every step)", "no /safety/violations"} <= failed, failed
    assert by["rotor speed max (every step)"]["value"] > 450.0
    assert by["mission complete"]["status"] == "pass"
    kinds = {m["kind"] for m in open_log(log_path).topic("/safety/violations").messages}
    assert "rotor_speed_high" in kinds


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, comm) of the live processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        comm = text[text.index("(") + 1:text.rindex(")")]
        fields = text[text.rindex(")") + 2:].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append((int(stat.parent.name), comm))
    return out


def test_sitl_killed_mid_flight_is_recovered(tmp_path, capsys):
    sitl = Sitl(tmp_path, 63, "killed.mcap")
    try:
        sitl.wait_ready()
        sitl.upload(_plan([0.0, 5.0, 10.0, 15.0]))
        assert sitl.command(400, 1.0) == 0
        assert sitl.command(176, 1.0, 3.0) == 0
        assert sitl.recv("MISSION_ITEM_REACHED", 30.0) is not None
        # samples and chunks reach the file by wall time (batches of 0.25 s, chunks of
        # 256 kB): run long enough for some to be written, then kill without warning
        time.sleep(1.5)
        writers = _children(sitl.proc.pid)
        assert [name for _, name in writers] == ["qpsfly-log"]  # the log writer process
    finally:
        code = sitl.stop(signal.SIGKILL)
    assert code == -signal.SIGKILL
    # the writer dies with the vehicle (it does not finish the file behind its back)
    deadline = time.monotonic() + 10.0
    while any(Path(f"/proc/{pid}").exists() for pid, _ in writers):
        assert time.monotonic() < deadline, "the log writer outlived the SIGKILLed SITL"
        time.sleep(0.05)
    with pytest.raises(LogError, match="--recover"):
        open_log(sitl.log_path)
    log = open_log(sitl.log_path, recover=True)
    assert log.recovery.footer_missing and log.recovery.chunks_read >= 1
    assert len(log.topic("/vehicle/state")) > 100
    assert "mission_start" in [e.event for e in log.events]
    report = check_log(log)
    by = {r.name: r for r in report.rows}
    assert by["no gaps in /vehicle/state"].status.value == "pass"
    code = qpsfly_main(["check", str(sitl.log_path), "--recover"])
    out, _ = capsys.readouterr()
    # fail if the kill cut the mission short, else inconclusive: --home gives no terrain
    assert code in (1, 3) and out.startswith("recovery: recovered"), out
    assert code == 1 or out.rstrip().endswith("not measured: clearance > epsilon")


def test_a_full_disk_stops_the_log_and_the_vehicle_flies_on(tmp_path, capsys):
    """The SITL logging to a file it may not grow beyond 300 kB (RLIMIT_FSIZE, SIGXFSZ
    ignored: the write fails with EFBIG, as on a full disk). It died with a traceback; now
    the log stops with a STATUSTEXT and a line on stderr, the mission is flown to the end,
    and what was written reads with --recover."""
    from test_telemetry import _file_size_limited

    limit = 300_000
    sitl = Sitl(tmp_path, 65, "full.mcap", preexec_fn=_file_size_limited(limit))
    try:
        heard, stopped = False, None
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not (heard and stopped):
            msg = sitl.recv(["HEARTBEAT", "STATUSTEXT"], 1.0)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT" and not heard:
                heard = True
                sitl._last_hb = 0.0  # udpin: greet the vehicle now (as wait_ready does)
                sitl._heartbeat()
            elif msg.get_type() == "STATUSTEXT" and msg.text.startswith("Log stopped"):
                stopped = (msg.text, msg.severity)
        assert stopped == ("Log stopped: File too large", 4)  # MAV_SEVERITY_WARNING
        completed = sitl.fly(_plan([0.0, 5.0, 10.0, 15.0]))
        time.sleep(0.3)
    finally:
        code = sitl.stop()
    assert completed and code == 0  # flew on, and exited cleanly on SIGINT
    err = (tmp_path / "sitl_65.err").read_text()
    assert "Traceback" not in err, err
    (line,) = [x for x in err.splitlines() if "logging stopped" in x]
    assert line.startswith(f"qpsfly sitl: warning: {sitl.log_path}: logging stopped, File "
                           "too large after ") and "--recover" in line
    assert sitl.log_path.stat().st_size == limit
    with pytest.raises(LogError, match="--recover"):
        open_log(sitl.log_path)
    log = open_log(sitl.log_path, recover=True)
    # samples reach the file in batches (up to 10 s of sim time, or 0.25 s of wall time): the
    # batch being written when the disk filled is lost, every batch before it reads back
    assert log.recovery.footer_missing and len(log.topic("/vehicle/state")) > 0
    assert np.all(np.diff(log.topic("/vehicle/state").t_ns) == 20_000_000)
    code = qpsfly_main(["check", str(sitl.log_path), "--recover"])
    out, _ = capsys.readouterr()
    assert out.startswith("recovery: recovered")
    # the log stopped before the mission did: its end is missing, and the check says so
    assert code == 1
    assert any(r.startswith("mission complete") and " FAIL " in r for r in out.splitlines())


def test_campus_flight_clearance_from_the_logged_dsm(tmp_path, capsys):
    """The paper's campus mission: planned, flown by the SITL with its terrain; the log
    carries the DSM (/terrain/grid) and the clearance row is computed against it. (The
    paper's full-stop configuration: the vehicle flies sigma_3 legs.)"""
    mission = REPO / "missions" / "ua_campus_nolimits.toml"
    if not mission.exists():
        pytest.skip("missions/ua_campus_nolimits.toml not present")
    plan_file = tmp_path / "campus.json"
    proc = subprocess.run([sys.executable, "-m", "qpsfly", "plan", str(mission), "-o",
                           str(plan_file)], cwd=REPO, capture_output=True, text=True,
                          timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]


    plan = read_plan(plan_file)
    sitl = Sitl(tmp_path, 64, "campus.mcap", mission=mission)
    try:
        sitl.wait_ready()
        assert sitl.fly(plan, timeout_s=120.0)
        time.sleep(0.3)
    finally:
        assert sitl.stop() == 0
    log = open_log(sitl.log_path)
    assert len(log.topic("/terrain/grid")) == 1
    _, _, by = _check_json(capsys, sitl.log_path)
    assert by["clearance"]["status"] == "pass", by["clearance"]
    eps = float(log.limits()["epsilon_m"])
    assert eps < by["clearance"]["value"] < 60.0
    assert "terrain /terrain/grid" in by["clearance"]["detail"]
    n_wp = plan.n_waypoints - 1  # waypoint 0 is home, where the mission starts
    reached = [c for k, c in by.items() if k.endswith(" reached")]
    timed = [c for k, c in by.items() if k.endswith(" arrival time")]
    assert len(reached) == len(timed) == n_wp
    assert all(c["status"] == "pass" for c in reached + timed), reached + timed
    assert by["mission complete"]["status"] == "pass"
    assert by["tracking error (every step)"]["status"] == "pass"
    # the same clearance from the map file the planner used
    from qpsfly.mission import load_mission
    from qpsfly.terrain import build_mission_map

    map_file = tmp_path / "campus.npz"
    build_mission_map(load_mission(mission)).save(map_file)
    _, _, by_map = _check_json(capsys, sitl.log_path, "--map", map_file)
    assert by_map["clearance"]["value"] == pytest.approx(by["clearance"]["value"], abs=1e-6)


def test_typescript_reader_agrees_on_a_sitl_log(flights, tmp_path_factory):
    from test_telemetry import _npm_reader_dir

    log_path, *_ = flights["good"]
    d = _npm_reader_dir(tmp_path_factory)
    proc = subprocess.run(["node", str(d / "read.js"), str(log_path)], cwd=d,
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["counts"] == open_log(log_path).message_counts


#: The campus mission's start (open ground to the north-east).
CAMPUS_START = GeoPoint(32.2318344, -110.9543101, 753.0)


def _limits_mission(path: Path, **limits: float) -> Path:
    """A mission starting at CAMPUS_START (the synthetic campus terrain) with the given
    ``[limits]`` keys (the file's names)."""
    s = CAMPUS_START
    lines = ["[mission]", 'name = "limits"', f"origin = [{s.lat_deg}, {s.lon_deg}, 0.0]",
             f"start = [{s.lat_deg}, {s.lon_deg}, {s.alt_m}]",
             f"goal = [{s.lat_deg}, {s.lon_deg}, {s.alt_m + 10.0}]", "", "[terrain]",
             'synthetic = "ua_campus"', "", "[limits]",
             *(f"{k} = {v}" for k, v in limits.items())]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_configured_limit_broken_in_flight_fails_its_row_and_unconfigured_is_na(
        tmp_path, capsys):
    """The good plan's 8 m legs in 5 s peak at 2.1875 * 8 / 5 = 3.5 m/s, horizontally and
    in the climb. A mission limiting the horizontal speed to 2 m/s: the vehicle flies the
    plan unclamped, its monitor reports horizontal_speed in /safety/violations, both copies
    of the log's limits record the configured limits (and only those), and the check's
    "horizontal speed" row fails at the first sample over 2 m/s. The same flight with the
    limit removed from the log's records says n/a."""
    mission = _limits_mission(tmp_path / "limits.toml", horizontal_speed_max=2.0,
                              climb_rate_max=5.0, tilt_max=35.0)
    sitl = Sitl(tmp_path, 65, "limits.mcap", mission=mission)
    try:
        sitl.wait_ready()
        # not clamped, not aborted: the mission completes
        assert sitl.fly(_plan([0.0, 5.0, 10.0, 15.0], CAMPUS_START), timeout_s=120.0)
        time.sleep(0.3)
    finally:
        assert sitl.stop() == 0
    log = open_log(sitl.log_path)
    kinds = {m["kind"]: m for m in log.topic("/safety/violations").messages}
    assert set(kinds) == {"horizontal_speed"}, kinds
    assert kinds["horizontal_speed"]["limit"] == 2.0
    assert kinds["horizontal_speed"]["value"] > 2.0
    recorded = log.metadata_json("run")["limits"]
    assert recorded == log.metadata_json("limits")
    assert (recorded["horizontal_speed_max_m_s"], recorded["climb_rate_max_m_s"],
            recorded["tilt_max_deg"]) == (2.0, 5.0, 35.0)
    assert "descent_rate_max_m_s" not in recorded  # not configured: not recorded
    code, doc, by = _check_json(capsys, sitl.log_path)
    assert code == 1 and doc["verdict"] == "fail"
    row = by["horizontal speed"]
    assert row["status"] == "fail" and row["limit"] == 2.0, row
    assert row["condition"] == "horizontal speed <= horizontal_speed_max"
    assert 3.3 < row["value"] < 3.8 and 2.0 < row["first_value"] < 2.2, row
    state = log.topic("/vehicle/state")
    speed = np.hypot(*state.field("velocity_m_s")[:, :2].T)
    first = int(np.argmax(speed > 2.0))
    # the first sample over, or the monitor's report between samples just before it
    assert state.t_ns[first] / 1e9 - 0.02 <= row["first_t_s"] <= state.t_ns[first] / 1e9
    assert by["climb rate"]["status"] == "pass" and 3.3 < by["climb rate"]["value"] < 5.0
    assert by["tilt"]["status"] == "pass" and 0.5 < by["tilt"]["value"] < 35.0
    assert by["descent rate"]["status"] == "n/a"
    assert doc["limit_sources"]["horizontal_speed_max_m_s"] == "log metadata (limits)"
    assert by["limits recorded consistently"]["status"] == "pass"
    assert "horizontal_speed_max in 3 places" in by["limits recorded consistently"]["detail"]
    # the user-facing assertion: the same row, the first sample over named
    from qpsfly.testing.assertions import LogAssertionError, assert_log

    with pytest.raises(LogAssertionError) as info:
        assert_log(log).within_limits()
    assert str(info.value).startswith(
        "within the log's limits (horizontal speed <= 2 m/s, climb rate <= 5 m/s, tilt <= "
        f"35 deg): horizontal speed: {row['first_value']:.6g} m/s at t = "
        f"{row['first_t_s']:.3f} s, limit <= 2 m/s"), info.value
    # the command line wins over the log: a looser limit passes that row
    code, doc, by = _check_json(capsys, sitl.log_path, "--speed-max", "4")
    assert by["horizontal speed"]["status"] == "pass" and by["horizontal speed"]["limit"] == 4
    assert doc["limit_sources"]["horizontal_speed_max_m_s"] == "command line"

    # the same flight, its horizontal speed limit removed from every record of the log
    def drop(md):
        return {k: v for k, v in md.items() if k != "horizontal_speed_max_m_s"}

    no_meta = tmp_path / "no_meta.mcap"
    _edit_metadata(sitl.log_path, no_meta, "limits", drop)
    no_run = tmp_path / "no_run.mcap"
    _edit_metadata(no_meta, no_run, "run", lambda md: dict(
        md, limits=json.dumps(drop(json.loads(md["limits"])))))
    unlimited = tmp_path / "unlimited.mcap"
    _edit_metadata(no_run, unlimited, "mission", lambda md: dict(  # its [limits] section
        md, limits=json.dumps(dict(json.loads(md["limits"]), horizontal_speed_max=None))))
    code, doc, by = _check_json(capsys, unlimited)
    assert by["horizontal speed"]["status"] == "n/a", by["horizontal speed"]
    assert doc["limit_sources"]["horizontal_speed_max_m_s"] == "not configured"
    assert by["tilt"]["status"] == "pass"  # the others still apply
    # and the monitor's own report still fails the flight: it saw the vehicle too fast
    assert code == 1 and by["no /safety/violations"]["status"] == "fail"
    assert_log(open_log(unlimited)).within_limits()  # climb and tilt held
    assert [r["status"] for r in by.values() if r["condition"] in (
        "horizontal speed <= horizontal_speed_max", "climb rate <= climb_rate_max",
        "descent rate <= descent_rate_max", "tilt <= tilt_max")] == ["n/a", "pass", "n/a",
                                                                      "pass"]

"""Flight-log writer, reader, `qpsfly check` and `qpsfly report` on real MCAP files.

Logs are produced by flying the real dynamics core (qpsfly.dynamics.Simulator, in blocks
like the SITL) through FlightLog.samples / block_extrema, then read back from disk.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from qpsfly.app.cli import main as qpsfly_main
from qpsfly.dynamics import PiecewisePolynomial, QPSParams, SafetyLimits, Simulator, VehicleState
from qpsfly.formats.plan_json import write_plan
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.telemetry import FlightLog, LogError, open_log
from qpsfly.telemetry.check import CHECK_REPORT_SCHEMA, CheckStatus, TerrainBoxes, check_log

FRAME = LocalFrame(GeoPoint(32.2333, -110.9504, 0.0))
S_MAX = 400.0
DELTA = 0.35
EPS = 0.65
PERIOD_NS = 20_000_000
WAYPOINTS = np.array([[0.0, 0.0, 750.0], [10.0, 0.0, 750.0], [10.0, 10.0, 752.0]])
TIMES = np.array([0.0, 5.0, 10.0])
SEQS = [0, 2, 4]


def _metadata(seed: int = 7) -> dict:
    return {
        "mission": {"name": "telemetry-test", "origin": [32.2333, -110.9504, 0.0]},
        "parameters": {"mass_kg": 0.8, "law": "snap_feedforward"},
        "limits": {"rotor_speed_max_rad_s": str(S_MAX), "tracking_error_max_m": str(DELTA),
                   "epsilon_m": str(EPS), "sample_period_s": "0.02"},
        "run": {"seed": seed, "command": "pytest"},
    }


def fly(path: Path, waypoints=WAYPOINTS, times=TIMES, *, hold_s: float = 1.0,
        mutate=None, events: bool = True, terrain=None, chunk_size: int | None = None,
        extra=None, metadata: dict | None = None, log_class=FlightLog) -> dict:
    """Fly the real dynamics along sigma_3 legs and log it; returns the raw arrays.

    ``mutate(arrays)`` may edit the sample arrays before they are logged (to make bad logs);
    ``metadata`` replaces the log's metadata (default :func:`_metadata`); ``log_class`` is
    the writer (FlightLog, or the writer-process LogProcess).
    """
    params = QPSParams()
    sim = Simulator(params, limits=SafetyLimits(S_MAX, DELTA),
                    initial_state=VehicleState.at_rest(waypoints[0], params, hovering=True),
                    armed=True)
    sim.set_reference(PiecewisePolynomial.from_waypoints(waypoints, times))
    end_s = float(times[-1]) + hold_s
    blocks = []
    while sim.t_ns < round(end_s * 1e9):
        r = sim.advance(100, record_stride=20)
        blocks.append(r)
        if r.status.name != "COMPLETED":
            break
    cat = {name: np.concatenate([getattr(b, name) for b in blocks]) for name in (
        "t_s", "position_m", "velocity_m_s", "euler_rad", "omega_body_rad_s", "thrust_n",
        "reference", "rotor_speed_rad_s", "rotor_command_rad_s")}
    cat["t_ns"] = np.rint(cat["t_s"] * 1e9).astype(np.int64)
    cat["block_t_ns"] = np.array([int(np.rint(b.t_s[-1] * 1e9)) + PERIOD_NS for b in blocks])
    cat["block_max"] = np.array([b.max_rotor_speed_rad_s for b in blocks])
    cat["block_min"] = np.array([b.min_rotor_speed_rad_s for b in blocks])
    cat["block_err"] = np.array([b.max_tracking_error_m for b in blocks])
    cat["violations"] = [v for b in blocks for v in b.violations]
    if mutate is not None:
        mutate(cat)
    kw = {} if chunk_size is None else {"chunk_size": chunk_size}
    meta = _metadata() if metadata is None else metadata
    with log_class(path, metadata=meta, frame=FRAME, **kw) as log:
        if terrain is not None:
            log.terrain_grid(0, terrain)
        if events:
            log.event(0, "armed")
            log.event(0, "mission_start", mode="AUTO")
            log.plan(0, {"waypoints": [{"seq": s, "x": w[0], "y": w[1], "z": w[2], "t": t}
                                       for s, w, t in zip(SEQS, waypoints, times)],
                         "leg_durations_s": list(np.diff(times)), "parameters": {"law": "sff"},
                         "mission_start_ns": 0})
        t = cat["t_ns"]
        step = 50  # write in SITL-sized blocks
        for k in range(0, len(t), step):
            sl = slice(k, k + step)
            log.samples(t[sl], position_m=cat["position_m"][sl],
                        velocity_m_s=cat["velocity_m_s"][sl], euler_rad=cat["euler_rad"][sl],
                        omega_rad_s=cat["omega_body_rad_s"][sl], thrust_n=cat["thrust_n"][sl],
                        reference=cat["reference"][sl],
                        rotor_speed_rad_s=cat["rotor_speed_rad_s"][sl],
                        rotor_command_rad_s=cat["rotor_command_rad_s"][sl])
        log.block_extrema(cat["block_t_ns"], max_rotor_speed_rad_s=cat["block_max"],
                          min_rotor_speed_rad_s=cat["block_min"],
                          max_tracking_error_m=cat["block_err"])
        for v in cat["violations"]:
            log.violation(round(v.time_s * 1e9), v.kind.value, v.value, v.limit)
        if events:
            for s, tn in zip(SEQS[1:], times[1:]):
                log.event(round(tn * 1e9), "waypoint_reached", seq=s)
            log.event(round(times[-1] * 1e9), "mission_complete")
        if extra is not None:
            extra(log)
    return cat


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = qpsfly_main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def good_log(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("logs") / "good.mcap"
    cat = fly(path, extra=_log_mavlink)
    return path, cat


def _log_mavlink(log: FlightLog) -> None:
    from pymavlink.dialects.v20 import common as mav

    msgs = [
        mav.MAVLink_heartbeat_message(2, 3, 217, 3, 4, 3),
        mav.MAVLink_statustext_message(6, b"mission started", 0, 0),
        mav.MAVLink_command_long_message(1, 1, 400, 0, 1, float("nan"), 0, 0, 0, 0, 0),
        mav.MAVLink_att_pos_mocap_message(1, [1, 0, 0, 0], 1, 2, 3),
        mav.MAVLink_mission_item_int_message(1, 1, 2, 6, 16, 0, 1, 0, 0.35, 0, float("nan"),
                                             322333000, -1109504000, 750.0, 0),
    ]
    for k, m in enumerate(msgs):
        log.mavlink(1_000_000 * k, "in" if k % 2 else "out", m)
    log.text(5_000_000, "info", "hello from the test")


# -- writer / reader ------------------------------------------------------------------
def test_round_trip_to_the_documented_resolution(good_log):
    path, cat = good_log
    log = open_log(path)
    n = len(cat["t_ns"])

    def same(a, b):
        # sample topics: 9 decimals (|v| < 1e7), else 12 significant digits
        np.testing.assert_allclose(a, b, rtol=5e-12, atol=5.01e-10)

    state = log.topic("/vehicle/state")
    np.testing.assert_array_equal(state.t_ns, cat["t_ns"])  # integer ns: exact
    same(state.field("position_m"), cat["position_m"])
    same(state.field("angular_velocity_rad_s"), cat["omega_body_rad_s"])
    same(log.topic("/setpoint/state").field("snap_m_s4"), cat["reference"][:, 4])
    err = log.topic("/control/tracking_error")
    same(err.field("error_m"), cat["position_m"] - cat["reference"][:, 0])
    same(log.topic("/actuators/rotor_speeds").field("commanded_rad_s"),
         cat["rotor_command_rad_s"])
    for topic in ("/vehicle/state", "/setpoint/state", "/control/tracking_error",
                  "/actuators/rotor_speeds", "/vehicle/pose", "/tf", "/vehicle/gps"):
        assert len(log.topic(topic)) == n, topic
    gps = log.topic("/vehicle/gps")
    lat, lon, _ = FRAME.enu_to_geodetic(cat["position_m"][:, 0], cat["position_m"][:, 1], 0)
    np.testing.assert_allclose(gps.field("latitude"), lat, atol=1e-12)
    np.testing.assert_allclose(gps.field("longitude"), lon, atol=1e-12)
    # quaternion of the pose is unit and equals identity-ish for a level vehicle
    q = log.topic("/vehicle/pose").values("pose.orientation")
    qa = np.array([[d["x"], d["y"], d["z"], d["w"]] for d in q])
    np.testing.assert_allclose(np.linalg.norm(qa, axis=1), 1.0, atol=1e-12)
    assert log.metadata["limits"]["rotor_speed_max_rad_s"] == "400.0"
    assert log.metadata["run"]["seed"] == "7"
    assert log.metadata["run"]["qpsfly_version"]
    assert log.metadata_json("mission")["origin"] == [32.2333, -110.9504, 0.0]
    assert log.profile == "qpsfly"
    kinds = [e.event for e in log.events]
    assert kinds[:2] == ["armed", "mission_start"] and kinds[-1] == "mission_complete"
    assert [e.seq for e in log.events if e.event == "waypoint_reached"] == SEQS[1:]
    assert log.order_violations and not any(log.order_violations.values())
    assert log.topic("/mavlink/out/HEARTBEAT").values("base_mode") == [217]
    # NaN param of a hostile COMMAND_LONG travels as null, read back as NaN
    assert np.isnan(log.topic("/mavlink/out/COMMAND_LONG").field("param2")[0])
    assert log.topic("/log").values("message") == ["hello from the test"]


def test_every_message_validates_against_its_channel_schema(good_log):
    path, _ = good_log
    log = open_log(path)
    assert {"/mavlink/out/COMMAND_LONG", "/mavlink/out/HEARTBEAT", "/mission/plan",
            "/safety/extrema", "/log"} <= set(log.topics)
    checked = 0
    for topic in log.topics:
        schema = log.schemas[topic]
        Draft202012Validator.check_schema(schema)
        validator = Draft202012Validator(schema)
        for msg in log.topic(topic).messages:
            errors = list(validator.iter_errors(msg))
            assert not errors, f"{topic}: {errors[0].message}"
            checked += 1
    assert checked == sum(log.message_counts.values())
    # the schemas are strict enough to reject a wrong message
    bad = dict(log.topic("/vehicle/state").messages[0], position_m=[1.0, 2.0])
    assert list(Draft202012Validator(log.schemas["/vehicle/state"]).iter_errors(bad))


def test_crc_catches_a_flipped_byte(good_log, tmp_path):
    path, _ = good_log
    data = bytearray(path.read_bytes())
    # flip a byte inside the first chunk's compressed payload
    first_chunk = data.index(b"zstd") + 40
    data[first_chunk] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(LogError):
        open_log(bad)


def test_writer_refuses_bad_calls_and_finishes_on_exception(tmp_path):
    path = tmp_path / "exc.mcap"
    with pytest.raises(RuntimeError), FlightLog(path, metadata=_metadata()) as log:
        log.event(0, "armed")
        with pytest.raises(LogError):
            log.samples(np.array([0.0, 0.02]), position_m=np.zeros((2, 3)),
                        velocity_m_s=np.zeros((2, 3)), euler_rad=np.zeros((2, 3)),
                        omega_rad_s=np.zeros((2, 3)), thrust_n=np.zeros(2),
                        reference=np.zeros((2, 5, 3)), rotor_speed_rad_s=np.zeros((2, 4)),
                        rotor_command_rad_s=np.zeros((2, 4)))
        with pytest.raises(LogError):
            log.samples(np.array([0, 1]), position_m=np.zeros((3, 3)),
                        velocity_m_s=np.zeros((2, 3)), euler_rad=np.zeros((2, 3)),
                        omega_rad_s=np.zeros((2, 3)), thrust_n=np.zeros(2),
                        reference=np.zeros((2, 5, 3)), rotor_speed_rad_s=np.zeros((2, 4)),
                        rotor_command_rad_s=np.zeros((2, 4)))
        with pytest.raises(LogError):
            log.event(-5, "armed")
        with pytest.raises(LogError):
            log.plan(0, {"waypoints": [{"x": 1.0}]})
        raise RuntimeError("simulated crash inside the with block")
    assert log.closed
    log.event(10, "disarmed")  # after close: dropped, not an error
    assert log.dropped_after_close == 1
    back = open_log(path)  # complete file: summary and footer were written
    assert [e.event for e in back.events] == ["armed"]


def test_writer_refuses_unusable_paths_and_metadata(tmp_path):
    with pytest.raises(LogError, match="cannot create log"):
        FlightLog(tmp_path / "no" / "such" / "dir.mcap")
    with pytest.raises(LogError, match="metadata"):
        FlightLog(tmp_path / "m.mcap", metadata={"limits": ["not", "a", "dict"]})
    with pytest.raises(LogError, match="direction"), FlightLog(tmp_path / "d.mcap") as log:
        from pymavlink.dialects.v20 import common as mav

        log.mavlink(0, "sideways", mav.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3))


def test_nan_samples_become_null_and_keep_schemas_valid(tmp_path):
    def poison(cat):
        cat["velocity_m_s"][30, 1] = np.nan  # block 0: bulk encoder writes null
        cat["position_m"][131, 0] = np.inf  # block 2: a pose topic can't -> per-row path

    path = tmp_path / "nan.mcap"
    fly(path, mutate=poison)
    log = open_log(path)
    vel = log.topic("/vehicle/state").field("velocity_m_s")
    assert np.isnan(vel[30, 1]) and np.isfinite(vel[29]).all()
    assert np.isnan(log.topic("/vehicle/state").field("position_m")[131, 0])
    # Foxglove topics skip the non-finite pose instead of writing a schema-invalid message
    assert len(log.topic("/vehicle/pose")) == len(log.topic("/vehicle/state")) - 1
    validator = Draft202012Validator(log.schemas["/vehicle/state"])
    assert all(not list(validator.iter_errors(m)) for m in log.topic("/vehicle/state").messages)
    raw = path.read_bytes()
    assert b"NaN" not in raw and b"Infinity" not in raw  # (chunks are compressed, but cheap)


# -- the second, independent reader ---------------------------------------------------
NODE_SCRIPT = r"""
const fs = require("fs");
const { McapStreamReader } = require("@mcap/core");
const { decompress } = require("fzstd");
const reader = new McapStreamReader({
  validateCrcs: true,
  decompressHandlers: { zstd: (buf, size) => decompress(buf, new Uint8Array(Number(size))) },
});
reader.append(new Uint8Array(fs.readFileSync(process.argv[2])));
const topics = new Map(); const counts = {}; let footer = false; let metadata = 0;
for (let rec; (rec = reader.nextRecord()); ) {
  if (rec.type === "Channel") topics.set(rec.id, rec.topic);
  else if (rec.type === "Message") {
    const t = topics.get(rec.channelId); counts[t] = (counts[t] || 0) + 1;
    JSON.parse(new TextDecoder().decode(rec.data));
  } else if (rec.type === "Metadata") metadata += 1;
  else if (rec.type === "Footer") footer = true;
}
if (!reader.done()) throw new Error("stream reader not done: truncated file?");
console.log(JSON.stringify({ counts, footer, metadata }));
"""


def _npm_reader_dir(tmp_path_factory) -> Path:
    npm = shutil.which("npm")
    node = shutil.which("node")
    if not npm or not node:
        pytest.skip("npm/node not installed: second reader (@mcap/core) unavailable")
    d = tmp_path_factory.mktemp("npm_mcap")
    (d / "package.json").write_text('{"name": "mcap-check", "private": true}')
    try:
        proc = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--silent",
                               "@mcap/core@2", "fzstd@0.1"], cwd=d, capture_output=True,
                              text=True, timeout=240, check=False)
    except subprocess.TimeoutExpired:
        pytest.skip("npm install @mcap/core timed out (registry unreachable?)")
    if proc.returncode != 0:
        pytest.skip(f"npm install @mcap/core failed: {proc.stderr.strip()[:200]}")
    (d / "read.js").write_text(NODE_SCRIPT)
    return d


def test_typescript_mcap_reader_agrees(good_log, tmp_path_factory):
    path, _ = good_log
    d = _npm_reader_dir(tmp_path_factory)
    proc = subprocess.run(["node", str(d / "read.js"), str(path)], cwd=d, capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    log = open_log(path)
    assert result["counts"] == log.message_counts
    assert result["footer"] is True
    assert result["metadata"] == len(log.metadata)
    # and it notices a corrupted chunk (CRC on)
    data = bytearray(path.read_bytes())
    i = data.index(b"zstd") + 60
    data[i] ^= 0x55
    bad = tmp_path_factory.mktemp("bad") / "bad.mcap"
    bad.write_bytes(bytes(data))
    proc = subprocess.run(["node", str(d / "read.js"), str(bad)], cwd=d, capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode != 0


# -- qpsfly check -----------------------------------------------------------------------
def _rows(report) -> dict:
    return {r.name: r for r in report.rows}


def _clear_map_file(tmp_path) -> Path:
    path = tmp_path / "clear.npz"
    _campus_block_map(False).save(path)
    return path


def test_check_passes_a_good_flight(good_log, tmp_path, capsys):
    path, _ = good_log
    map_file = _clear_map_file(tmp_path)
    code, out, err = run_cli(capsys, "check", path, "--map", map_file)
    assert code == 0, out + err
    assert "FAIL" not in out.split("\n")[-1] and "PASS" in out
    assert out.rstrip().split("\n")[-1].endswith(
        ": PASS (19 pass, 0 fail, 1 not measured, 7 not applicable)")  # limits in 1 place;
    # n/a: plan vs log, altitude AGL, the four kinematic limits (none configured), the fence
    assert "fence" in out and "no fence recorded" in out
    assert "s_max 400 rad/s (log metadata (limits))" in out
    code, out, _ = run_cli(capsys, "check", path, "--map", map_file, "--json")
    assert code == 0
    doc = json.loads(out)
    Draft202012Validator(CHECK_REPORT_SCHEMA).validate(doc)
    assert doc["verdict"] == "pass" and doc["passed"] is True and doc["unmeasured"] == []
    names = {c["name"]: c for c in doc["checks"]}
    assert names["rotor speed max (samples)"]["status"] == "pass"
    assert names["rotor speed max (samples)"]["limit"] == S_MAX
    assert 255.0 < names["rotor speed max (samples)"]["value"] < S_MAX
    assert names["tracking error (every step)"]["status"] == "pass"
    assert names["waypoint 2 (seq 4) arrival time"]["status"] == "pass"
    assert names["mission complete"]["status"] == "pass"
    assert names["clearance"]["status"] == "pass" and names["clearance"]["value"] > EPS
    assert names["altitude AGL"]["status"] == "n/a"  # no ceiling configured: not a pass
    for name in ("horizontal speed", "climb rate", "descent rate", "tilt"):
        assert names[name]["status"] == "n/a", names[name]  # no [limits] in this log
    assert [w["source"] for w in doc["waypoints"]] == ["mission start", "event", "event"]
    # without terrain the clearance was not measured: not a PASS, whatever else held
    code, out, _ = run_cli(capsys, "check", path)
    assert code == 3, out
    assert out.rstrip().split("\n")[-1].endswith(
        ": INCONCLUSIVE (18 pass, 0 fail, 2 not measured, 7 not applicable); "
        "not measured: clearance > epsilon")
    code, out, _ = run_cli(capsys, "check", path, "--json")
    doc = json.loads(out)
    Draft202012Validator(CHECK_REPORT_SCHEMA).validate(doc)
    assert code == 3 and doc["verdict"] == "inconclusive" and doc["passed"] is False
    assert doc["unmeasured"] == ["clearance > epsilon"]
    assert {c["name"]: c for c in doc["checks"]}["clearance"]["status"] == "skip"


def test_check_rejects_a_too_short_leg(tmp_path, capsys):
    # real dynamics: a 10 m leg in 1.4 s needs more than s_max
    path = tmp_path / "fast.mcap"
    fly(path, times=np.array([0.0, 1.4, 2.8]))
    code, out, _ = run_cli(capsys, "check", path, "--json")
    assert code == 1
    doc = json.loads(out)
    by = {c["name"]: c for c in doc["checks"]}
    assert by["rotor speed max (every step)"]["status"] == "fail"
    assert by["rotor speed max (every step)"]["value"] > S_MAX
    assert by["no /safety/violations"]["status"] == "fail"
    assert doc["passed"] is False
    # the first violating sample, on the log's time axis, for the assertion API
    step = by["rotor speed max (every step)"]
    assert step["first_value"] > S_MAX and 0.0 < step["first_t_s"] < 2.8
    sample = by["rotor speed max (samples)"]
    assert sample["first_value"] > S_MAX and sample["first_t_s"] >= step["first_t_s"] - 0.1 - 1e-9
    log = open_log(path)
    rot = log.topic("/actuators/rotor_speeds")
    k = int(np.searchsorted(rot.t_ns, round(sample["first_t_s"] * 1e9)))
    assert rot.t_ns[k] == round(sample["first_t_s"] * 1e9)
    assert sample["first_value"] == pytest.approx(max(
        rot.field("speeds_rad_s")[k].max(), rot.field("commanded_rad_s")[k].max()))
    assert np.all(rot.field("speeds_rad_s")[:k] <= S_MAX)  # none before it
    assert np.all(rot.field("commanded_rad_s")[:k] <= S_MAX)
    viol = by["no /safety/violations"]
    assert viol["first_t_s"] == log.topic("/safety/violations").t_ns[0] / 1e9
    track = by["tracking error (samples)"]  # over delta too: first sample and its error
    assert track["status"] == "fail" and track["first_value"] > DELTA
    norm = log.topic("/control/tracking_error").field("norm_m")
    assert norm[log.topic("/control/tracking_error").t_ns < track["first_t_s"] * 1e9].max() \
        <= DELTA
    low = by["rotor speed min (samples)"]  # an infeasible command is logged as negative
    assert low["status"] == "fail" and low["first_value"] < 0.0 and low["first_t_s"] >= 0.0


def test_a_row_that_measured_nothing_is_never_a_pass(tmp_path, capsys):
    """/safety/extrema blocks without data (null): they showed nan and counted as PASS."""
    def no_data(cat):
        for name in ("block_max", "block_min", "block_err"):
            cat[name][:] = np.nan

    path = tmp_path / "blank.mcap"
    fly(path, mutate=no_data, terrain=_campus_block_map(False))
    code, out, _ = run_cli(capsys, "check", path, "--json")
    doc = json.loads(out)
    by = {c["name"]: c for c in doc["checks"]}
    for name in ("rotor speed max (every step)", "rotor speed min (every step)",
                 "tracking error (every step)"):
        assert by[name]["status"] == "skip" and by[name]["value"] is None, by[name]
        assert "nothing measured" in by[name]["detail"]
    assert by["clearance"]["status"] == "pass"
    assert code == 3 and doc["verdict"] == "inconclusive"
    assert doc["unmeasured"] == ["rotor speed <= s_max", "tracking error <= delta"]
    report = check_log(open_log(path))
    assert not report.passed and not report.failed
    assert all(r.status is not CheckStatus.PASS or np.isfinite(r.value) for r in report.rows)


def test_a_log_without_limits_is_inconclusive(tmp_path, capsys):
    meta = _metadata()
    del meta["limits"]
    path = tmp_path / "nolimits.mcap"
    fly(path, terrain=_campus_block_map(False), metadata=meta)
    code, out, _ = run_cli(capsys, "check", path, "--json")
    doc = json.loads(out)
    by = {c["name"]: c for c in doc["checks"]}
    assert code == 3 and doc["verdict"] == "inconclusive", out
    assert doc["unmeasured"] == ["rotor speed <= s_max", "tracking error <= delta",
                                 "clearance > epsilon"]
    for name in ("rotor speed max (samples)", "tracking error (samples)", "clearance"):
        assert by[name]["status"] == "skip" and "pass --" in by[name]["detail"], by[name]
    assert by["limits recorded consistently"]["detail"] == "the log records no limits"
    assert doc["limit_sources"]["rotor_speed_max_rad_s"] == "not configured"
    # the same limits from the command line: measured, and said so
    code, out, _ = run_cli(capsys, "check", path, "--s-max", str(S_MAX), "--delta", str(DELTA),
                           "--epsilon", str(EPS))
    assert code == 0, out
    assert ("limits: s_max 400 rad/s (command line), delta 0.35 m (command line), "
            "epsilon 0.65 m (command line), max_altitude_agl not configured") in out


def _plan_with_limits(**limits) -> Plan:
    from qpsfly.plan import Plan

    params = {"limits": {"rotor_speed_max_rad_s": S_MAX, "delta_m": DELTA,
                         "tracking_error_max_m": DELTA, "epsilon_m": EPS, **limits},
              "max_altitude_agl_m": limits.pop("max_altitude_agl_m", None)}
    return Plan(FRAME.origin, WAYPOINTS, TIMES, parameters=params)


def test_limits_command_line_over_plan_over_log_and_the_plan_compared(good_log, tmp_path,
                                                                       capsys):
    path, _ = good_log
    map_file = _clear_map_file(tmp_path)
    same, other = tmp_path / "same.json", tmp_path / "other.json"
    write_plan(_plan_with_limits(), same)
    write_plan(_plan_with_limits(rotor_speed_max_rad_s=450.0, epsilon_m=0.5), other)
    code, out, _ = run_cli(capsys, "check", path, "--map", map_file, "--plan", same, "--json")
    doc = json.loads(out)
    by = {c["name"]: c for c in doc["checks"]}
    assert code == 0, out
    assert by["limits: plan vs log"]["status"] == "pass"
    assert doc["limit_sources"]["rotor_speed_max_rad_s"] == "plan"
    assert doc["limit_sources"]["sample_period_s"] == "log metadata (limits)"
    # a plan made for other limits than the vehicle logged: a failing row, the plan's used
    code, out, _ = run_cli(capsys, "check", path, "--map", map_file, "--plan", other, "--json")
    doc = json.loads(out)
    by = {c["name"]: c for c in doc["checks"]}
    assert code == 1
    row = by["limits: plan vs log"]
    assert row["status"] == "fail" and row["value"] == 2.0
    assert row["detail"] == ("s_max: plan 450, log limits 400; "
                             "epsilon: plan 0.5, log limits 0.65")
    assert by["rotor speed max (samples)"]["limit"] == 450.0
    assert by["clearance"]["limit"] == 0.5
    # the command line wins over both, and the table says where each limit came from
    code, out, _ = run_cli(capsys, "check", path, "--map", map_file, "--plan", other,
                           "--s-max", "300")
    assert code == 1
    assert ("limits: s_max 300 rad/s (command line), delta 0.35 m (plan), epsilon 0.5 m "
            "(plan), max_altitude_agl not configured") in out


def test_altitude_agl_limit_is_checked_when_configured(good_log, tmp_path, capsys):
    """The mission's max_altitude_agl: n/a when not configured, measured against the DSM
    cell under the vehicle when it is (the good flight is 10-12 m above the 740 m ground)."""
    path, cat = good_log
    map_file = _clear_map_file(tmp_path)
    high = tmp_path / "high.json"
    write_plan(_plan_with_limits(max_altitude_agl_m=20.0), high)
    code, out, _ = run_cli(capsys, "check", path, "--map", map_file, "--plan", high, "--json")
    row = {c["name"]: c for c in json.loads(out)["checks"]}["altitude AGL"]
    assert code == 0 and row["status"] == "pass" and row["limit"] == 20.0
    assert 11.9 < row["value"] < 12.1 and row["condition"] == "altitude AGL <= max_altitude_agl"
    code, out, _ = run_cli(capsys, "check", path, "--map", map_file, "--plan", high,
                           "--max-altitude-agl", "11", "--json")
    doc = json.loads(out)
    row = {c["name"]: c for c in doc["checks"]}["altitude AGL"]
    assert code == 1 and row["status"] == "fail"
    pos = cat["position_m"]
    first = int(np.argmax(pos[:, 2] - 740.0 > 11.0))
    assert row["first_t_s"] == cat["t_ns"][first] / 1e9
    assert row["first_value"] == pytest.approx(pos[first, 2] - 740.0, abs=1e-6)
    assert doc["limit_sources"]["max_altitude_agl_m"] == "command line"
    # configured but no terrain to measure it against: inconclusive, not a pass
    code, out, _ = run_cli(capsys, "check", path, "--plan", high, "--json")
    doc = json.loads(out)
    assert code == 3 and "altitude AGL <= max_altitude_agl" in doc["unmeasured"]


def test_kinematic_limits_are_measured_from_the_logged_state(good_log, tmp_path, capsys):
    """Horizontal speed, climb and descent rate from /vehicle/state velocity, tilt of body z
    from the logged Euler angles (cos tilt = cos phi cos theta); from the plan when it
    configures them, the command line over it, and the first sample over named."""
    path, cat = good_log
    v, e = cat["velocity_m_s"], cat["euler_rad"]
    speed = np.hypot(v[:, 0], v[:, 1])
    tilt = np.degrees(np.arccos(np.cos(e[:, 0]) * np.cos(e[:, 1])))
    assert speed.max() > 1.0 and tilt.max() > 1.0  # the flight moves and tilts
    plan = tmp_path / "limits.json"
    write_plan(_plan_with_limits(horizontal_speed_max_m_s=15.0, climb_rate_max_m_s=3.0,
                                 descent_rate_max_m_s=1.5, tilt_max_deg=35.0), plan)
    map_file = _clear_map_file(tmp_path)
    code, out, _ = run_cli(capsys, "check", path, "--map", map_file, "--plan", plan, "--json")
    doc = json.loads(out)
    by = {c["name"]: c for c in doc["checks"]}
    assert code == 0 and doc["verdict"] == "pass", out
    assert by["horizontal speed"]["status"] == "pass" and by["horizontal speed"]["limit"] == 15
    assert by["horizontal speed"]["value"] == pytest.approx(speed.max(), abs=1e-6)
    assert by["climb rate"]["value"] == pytest.approx(max(0.0, v[:, 2].max()), abs=1e-6)
    assert by["descent rate"]["value"] == pytest.approx(max(0.0, -v[:, 2].min()), abs=1e-6)
    assert by["tilt"]["value"] == pytest.approx(tilt.max(), abs=1e-4)
    assert "from the logged Euler angles" in by["tilt"]["detail"]
    assert doc["limit_sources"]["tilt_max_deg"] == "plan"
    assert "tilt <= tilt_max" not in doc["unmeasured"]
    # the command line wins, and a limit broken fails its row at the first sample over
    limit = round(float(tilt.max()) / 2.0, 3)
    code, out, _ = run_cli(capsys, "check", path, "--map", map_file, "--plan", plan,
                           "--tilt-max", limit, "--speed-max", "1.0", "--json")
    doc = json.loads(out)
    by = {c["name"]: c for c in doc["checks"]}
    assert code == 1 and doc["limit_sources"]["tilt_max_deg"] == "command line"
    for name, values, lim in (("tilt", tilt, limit), ("horizontal speed", speed, 1.0)):
        row = by[name]
        first = int(np.argmax(values > lim))
        assert row["status"] == "fail" and row["limit"] == lim, row
        assert row["first_t_s"] == cat["t_ns"][first] / 1e9
        assert row["first_value"] == pytest.approx(values[first], abs=1e-4)
    assert by["climb rate"]["status"] == "pass"  # the plan's, not broken
    # a limit that is not a limit is bad input, one line
    for flag, value in (("--tilt-max", "90"), ("--speed-max", "0"), ("--climb-max", "nan")):
        code, _, err = run_cli(capsys, "check", path, flag, value)
        assert code == 2 and err.count("\n") == 1 and "qpsfly: error:" in err, err


def test_kinematic_limits_recorded_in_disagreeing_places_fail_and_the_strictest_applies(
        tmp_path, capsys):
    """Metadata ``limits`` says tilt_max 80 deg, the SITL's second copy and the mission's
    [limits] 2 deg: a failing consistency row, and the strictest (2 deg) is applied; a plan
    whose tilt limit differs from the log's fails "limits: plan vs log"."""
    meta = _metadata()
    meta["limits"] = dict(meta["limits"], tilt_max_deg="80.0")
    meta["run"] = dict(meta["run"], limits={"tilt_max_deg": 2.0})
    meta["mission"] = dict(meta["mission"], limits={"tilt_max": 2.0,
                                                    "horizontal_speed_max": None})
    path = tmp_path / "edited.mcap"
    fly(path, metadata=meta)
    code, out, _ = run_cli(capsys, "check", path, "--json")
    doc = json.loads(out)
    by = {c["name"]: c for c in doc["checks"]}
    assert code == 1
    row = by["limits recorded consistently"]
    assert row["status"] == "fail" and row["detail"] == (
        "disagree: tilt_max: limits 80, run.limits 2, mission [limits] tilt_max 2"), row
    assert by["tilt"]["limit"] == 2.0 and by["tilt"]["status"] == "fail"
    assert doc["limit_sources"]["tilt_max_deg"].startswith(
        "log metadata (run.limits, the strictest of 3 disagreeing places)")
    assert by["horizontal speed"]["status"] == "n/a"  # null in the mission: not configured
    plan = tmp_path / "plan.json"
    write_plan(_plan_with_limits(tilt_max_deg=30.0), plan)
    code, out, _ = run_cli(capsys, "check", path, "--plan", plan, "--json")
    by = {c["name"]: c for c in json.loads(out)["checks"]}
    assert by["limits: plan vs log"]["status"] == "fail"
    assert "tilt_max: plan 30, log limits 80, run.limits 2" in by["limits: plan vs log"][
        "detail"]
    assert by["tilt"]["limit"] == 30.0  # the plan's, over the log's


def test_a_configured_limit_that_cannot_be_measured_is_inconclusive(tmp_path):
    """A log that records a tilt limit but holds no /vehicle/state: the row is not measured
    (SKIP), its condition is required, so the report cannot pass."""
    from qpsfly.telemetry.check import get_check

    meta = _metadata()
    meta["limits"] = dict(meta["limits"], tilt_max_deg="35.0")
    path = tmp_path / "no_state.mcap"
    with FlightLog(path, metadata=meta, frame=FRAME) as log:
        log.event(0, "armed")
    flight = open_log(path)
    row = get_check("tilt")(flight)[0]
    assert row.status is CheckStatus.SKIP and row.limit == 35.0
    assert row.detail == "no /vehicle/state samples"
    report = check_log(flight)
    assert "tilt <= tilt_max" in [c.value for c in report.unmeasured]
    assert "horizontal speed <= horizontal_speed_max" not in [c.value for c in report.conditions]
    only = check_log(flight, checks=[get_check("tilt")])
    assert only.verdict.value == "inconclusive"


def test_a_map_with_another_origin_is_placed_through_wgs84(good_log, tmp_path, capsys):
    """A map whose origin is 200 m east of the log's: in raw local metres the flight would
    hit the tower the map has 200 m east of the flight (and a good flight failed)."""
    from qpsfly.terrain import ElevationMap

    path, _ = good_log
    shifted = FRAME.to_geo([200.0, 0.0, 0.0])
    frame = LocalFrame(GeoPoint(shifted.lat_deg, shifted.lon_deg, 0.0))
    # the flight, in the map's own frame
    flown = frame.geodetic_to_enu(*np.array(FRAME.enu_to_geodetic(
        WAYPOINTS[:, 0], WAYPOINTS[:, 1], WAYPOINTS[:, 2])))
    assert -201.0 < float(np.min(flown[0])) < -199.0
    i0, j0 = -240, -30
    elev = np.full((80, 290), 740.0, dtype=np.float32)
    elev[-5 - j0:15 - j0, -5 - i0:15 - i0] = 800.0  # a tower where raw local metres put it
    emap = ElevationMap.from_elevation(elev, i0, j0, 1.0, EPS + DELTA,
                                       meta={"origin": [frame.origin.lat_deg,
                                                        frame.origin.lon_deg, 0.0]})
    map_file = emap.save(tmp_path / "shifted.npz")
    code, out, _ = run_cli(capsys, "check", path, "--map", map_file, "--json")
    by = {c["name"]: c for c in json.loads(out)["checks"]}
    assert code == 0, out
    assert by["clearance"]["status"] == "pass"
    # distances are searched out to eps + 2 D: the tower is far beyond that
    assert by["clearance"]["value"] == pytest.approx(EPS + 2.0)
    assert "samples re-expressed via WGS84; >= 2.65 m searched" in by["clearance"]["detail"]
    # a map without an origin cannot be placed: bad input, one line
    bare = ElevationMap.from_elevation(elev, i0, j0, 1.0, EPS + DELTA).save(tmp_path / "o.npz")
    code, out, err = run_cli(capsys, "check", path, "--map", bare)
    assert code == 2 and err.count("\n") == 1 and "meta has no origin" in err


def test_report_draws_the_path_in_the_frame_of_a_map_with_another_origin(
        good_log, tmp_path, monkeypatch, capsys):
    """The 3D figure of ``qpsfly report --map`` over a map 200 m east of the log's origin:
    the flight is drawn where the map has it (x near -200 m), not at raw local metres."""
    from qpsfly import figures
    from qpsfly.terrain import ElevationMap

    path, _ = good_log
    shifted = FRAME.to_geo([200.0, 0.0, 0.0])
    frame = LocalFrame(GeoPoint(shifted.lat_deg, shifted.lon_deg, 0.0))
    elev = np.full((80, 290), 740.0, dtype=np.float32)
    meta = {"origin": [frame.origin.lat_deg, frame.origin.lon_deg, 0.0]}
    map_file = ElevationMap.from_elevation(elev, -240, -30, 1.0, EPS + DELTA,
                                           meta=meta).save(tmp_path / "shifted.npz")
    drawn = {}
    real = figures.path_over_terrain

    def spy(path_m, out, **kwargs):
        drawn.update(path=np.asarray(path_m), **kwargs)
        return real(path_m, out, **kwargs)

    monkeypatch.setattr(figures, "path_over_terrain", spy)
    code, _, err = run_cli(capsys, "report", path, "--map", map_file, "--recover", "-o",
                           tmp_path / "report")
    assert code == 0, err
    flown = open_log(path, recover=True).topic("/vehicle/state").field("position_m")
    x = drawn["path"][:, 0]
    assert -201.0 < float(x.min()) < -199.0  # the first waypoint, x = 0 in the log's frame
    np.testing.assert_allclose(drawn["path"][:, 0] - flown[:, 0], -200.0, atol=0.5)
    assert "in the map's frame" in drawn["title"]
    assert (tmp_path / "report" / "path3d.png").stat().st_size > 10_000
    # the log's own /terrain/grid (or a map with the log's origin) is drawn as it is
    same = ElevationMap.from_elevation(elev, -40, -30, 1.0, EPS + DELTA,
                                       meta={"origin": list(FRAME.origin.as_tuple())})
    code, _, err = run_cli(capsys, "report", path, "--map", same.save(tmp_path / "same.npz"),
                           "--recover", "-o", tmp_path / "report2")
    assert code == 0, err
    np.testing.assert_array_equal(drawn["path"], flown)
    assert drawn["title"] == "Path over terrain"


def test_check_finds_a_violation_between_samples(tmp_path):
    # the extrema blocks carry what the 50 Hz samples miss
    def spike(cat):
        cat["block_max"][20] = S_MAX + 1.0

    path = tmp_path / "between.mcap"
    fly(path, mutate=spike)
    report = check_log(open_log(path))
    rows = _rows(report)
    assert rows["rotor speed max (samples)"].status is CheckStatus.PASS
    assert rows["rotor speed max (every step)"].status is CheckStatus.FAIL
    assert not report.passed


@pytest.mark.parametrize("kind", ["tracking", "nan", "gap", "order", "late", "no_complete"])
def test_check_fails_each_bad_log(tmp_path, capsys, kind):
    def mutate(cat):
        if kind == "tracking":
            cat["position_m"][100, 2] += 0.5
        elif kind == "nan":
            cat["thrust_n"][80] = np.nan
        elif kind == "gap":
            keep = np.ones(len(cat["t_ns"]), bool)
            keep[200:203] = False  # 4 sample periods without a sample
            for name in ("t_ns", "position_m", "velocity_m_s", "euler_rad", "omega_body_rad_s",
                         "thrust_n", "reference", "rotor_speed_rad_s", "rotor_command_rad_s"):
                cat[name] = cat[name][keep]

    extra = None
    if kind == "order":
        def extra(log):
            log.text(2_000_000_000, "info", "later")
            log.text(1_000_000_000, "info", "earlier, written after")
    path = tmp_path / f"{kind}.mcap"
    fly(path, mutate=mutate, extra=extra, events=kind != "no_complete")
    if kind == "late":
        # rewrite: plan claims the second waypoint at 4.5 s, flown (event) at 5.0 s
        from qpsfly.plan import Plan

        plan = Plan(FRAME.origin, WAYPOINTS, np.array([0.0, 4.5, 10.0]))
        plan_file = tmp_path / "plan.json"
        write_plan(plan, plan_file)
        code, out, _ = run_cli(capsys, "check", path, "--plan", plan_file, "--json")
        by = {c["name"]: c for c in json.loads(out)["checks"]}
        assert by["waypoint 1 (seq 2) arrival time"]["status"] == "fail"
        assert by["waypoint 1 (seq 2) arrival time"]["value"] == pytest.approx(0.5)
        assert by["waypoint 2 (seq 4) arrival time"]["status"] == "pass"
        assert code == 1
        return
    code, out, _ = run_cli(capsys, "check", path, "--json")
    assert code == 1, out
    by = {c["name"]: c for c in json.loads(out)["checks"]}
    failing = {name for name, c in by.items() if c["status"] == "fail"}
    expected = {
        "tracking": "tracking error (samples)",
        "nan": "no NaN",
        "gap": "no gaps in /vehicle/state",
        "order": "log_time monotonic per topic",
        "no_complete": "mission complete",
    }[kind]
    assert expected in failing, failing
    if kind == "gap":
        assert by[expected]["value"] == pytest.approx(0.08)
    if kind == "order":
        assert "/log (1)" in by[expected]["detail"]


@pytest.mark.parametrize("case", ["good", "late", "short", "no_plan", "never_ended"])
def test_check_times_an_offboard_flight_by_its_stream_window(tmp_path, capsys, case):
    """No mission in an offboard log: t_n count from offboard_start, arrivals are timed by
    entering delta of each waypoint (the closest approach is flat at a full stop), and
    "mission complete" is the stream ending at the plan's goal (needs --plan)."""
    from qpsfly.plan import Plan

    end_s = 7.0 if case == "short" else float(TIMES[-1]) + 1.0

    def extra(log):
        log.event(0, "armed")
        log.event(0, "mode", mode="GUIDED")
        log.event(0, "offboard_start", mode="GUIDED")
        if case != "never_ended":
            log.event(round(end_s * 1e9), "offboard_end", mode="LOITER", text="mode LOITER")

    path = tmp_path / "offboard.mcap"
    fly(path, events=False, extra=extra)
    args = ["check", path, "--json", "--map", _clear_map_file(tmp_path)]
    if case != "no_plan":
        times = np.array([0.0, 4.5, 10.0]) if case == "late" else TIMES
        plan_file = tmp_path / "plan.json"
        write_plan(Plan(FRAME.origin, WAYPOINTS, times), plan_file)
        args += ["--plan", plan_file]
    code, out, _ = run_cli(capsys, *args)
    doc = json.loads(out)
    Draft202012Validator(CHECK_REPORT_SCHEMA).validate(doc)
    by = {c["name"]: c for c in doc["checks"]}
    complete = by["mission complete"]
    if case == "no_plan":
        assert code == 0, out
        assert complete["status"] == "skip" and "--plan" in complete["detail"]
        assert by["waypoints"]["status"] == "skip"
        return
    if case == "never_ended":
        assert code == 1
        assert complete["status"] == "fail" and "never ended" in complete["detail"]
        return
    if case == "short":  # the stream stopped mid-way through the second leg
        assert code == 1
        assert complete["status"] == "fail" and complete["value"] > DELTA
        return
    arrival = by["waypoint 1 arrival time"]
    assert "entering" in by["waypoint 1 reached"]["detail"]
    if case == "late":  # planned 4.5 s, flown (and entered delta) as a 5 s leg
        assert code == 1
        assert arrival["status"] == "fail" and arrival["value"] > 0.3
        # the second leg was flown in 5 s, planned in 5.5 s: it enters delta a little late
        assert by["waypoint 2 arrival time"]["value"] < arrival["value"] / 2
        return
    assert code == 0, out
    assert complete["status"] == "pass" and complete["value"] < 0.01
    for k in (1, 2):
        row = by[f"waypoint {k} arrival time"]
        assert row["status"] == "pass" and row["value"] < 0.01, row
    assert [w["source"].split(";")[0] for w in doc["waypoints"]] == [
        "mission start", "closest approach", "closest approach"]


def test_check_limits_from_flags_override_metadata(good_log, capsys):
    path, _ = good_log
    code, out, _ = run_cli(capsys, "check", path, "--s-max", "260", "--json")
    assert code == 1
    by = {c["name"]: c for c in json.loads(out)["checks"]}
    assert by["rotor speed max (samples)"]["limit"] == 260.0
    assert by["rotor speed max (samples)"]["status"] == "fail"


def test_check_unreadable_inputs_exit_2_with_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    for argv in (["check", junk], ["check", tmp_path / "missing.mcap"], ["check", tmp_path],
                 ["report", junk, "-o", tmp_path / "r"]):
        code, out, err = run_cli(capsys, *argv)
        assert code == 2 and not out, argv
        assert err.count("\n") == 1 and err.startswith("qpsfly: error: "), err
        assert "Traceback" not in err


def test_hostile_log_content_is_a_one_line_error(tmp_path, capsys):
    # a valid MCAP whose JSON messages lack the fields qpsfly writes
    from mcap.writer import Writer

    path = tmp_path / "hostile.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        plan = w.register_channel(topic="/mission/plan", message_encoding="json",
                                  schema_id=sid)
        state = w.register_channel(topic="/vehicle/state", message_encoding="json",
                                   schema_id=sid)
        w.add_message(plan, 0, b'{"waypoints": "nope"}', 0)
        w.add_message(state, 0, b'{"position_m": [1, 2]}', 0)
        w.add_message(state, 1, b'[1, 2, 3]', 1)
        w.finish()
    for argv in (["check", path], ["report", path, "-o", tmp_path / "r"]):
        code, out, err = run_cli(capsys, *argv)
        assert code == 2, (argv, out, err)
        assert err.count("\n") == 1 and err.startswith("qpsfly: error: "), err


# -- crash recovery ---------------------------------------------------------------------
def test_recover_reads_a_file_truncated_mid_chunk(good_log, tmp_path, capsys):
    src, _ = good_log
    path = tmp_path / "long.mcap"
    fly(path, chunk_size=16 * 1024)
    full = open_log(path)
    data = path.read_bytes()
    # cut in the middle of the 3rd chunk record
    starts = []
    i = 0
    while (i := data.find(b"zstd", i + 1)) != -1:
        starts.append(i)
    assert len(starts) > 4
    cut = (starts[2] + starts[3]) // 2
    trunc = tmp_path / "truncated.mcap"
    trunc.write_bytes(data[:cut])

    code, _, err = run_cli(capsys, "check", trunc)
    assert code == 2 and "--recover" in err
    log = open_log(trunc, recover=True)
    info = log.recovery
    assert info.summary_missing and info.footer_missing
    assert info.chunks_read == 2
    assert 0 < info.lost_bytes < 16 * 1024 + 4096 and info.good_bytes + info.lost_bytes == cut
    assert 0 < info.messages_read < sum(full.message_counts.values())
    # what was recovered is exactly the first messages of the full log
    st = log.topic("/vehicle/state")
    np.testing.assert_array_equal(st.field("position_m"),
                                  full.topic("/vehicle/state").field("position_m")[: len(st)])
    assert log.metadata["limits"] == full.metadata["limits"]
    code, out, _ = run_cli(capsys, "check", trunc, "--recover", "--json")
    doc = json.loads(out)
    Draft202012Validator(CHECK_REPORT_SCHEMA).validate(doc)
    assert doc["recovery"]["lost_bytes"] == info.lost_bytes
    assert code == 1  # the flight was cut short: no mission_complete
    by = {c["name"]: c for c in doc["checks"]}
    assert by["mission complete"]["status"] == "fail"
    assert by["tracking error (samples)"]["status"] == "pass"
    code, out, _ = run_cli(capsys, "check", trunc, "--recover")
    assert "lost" in out.splitlines()[0] and "summary missing" in out.splitlines()[0]
    # a complete file read in recovery mode loses nothing
    assert open_log(src, recover=True).recovery.lost_bytes == 0


KILL_WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from qpsfly.telemetry import FlightLog
    path = sys.argv[1]
    log = FlightLog(path, metadata={"limits": {"sample_period_s": "0.02"}}, chunk_size=8192)
    log.event(0, "mission_start")
    k = 0
    while True:
        n = 10
        t = (np.arange(k, k + n) * 20_000_000).astype(np.int64)
        x = np.column_stack([t / 1e9, np.zeros(n), np.full(n, 750.0)])
        z = np.zeros((n, 3))
        log.samples(t, position_m=x, velocity_m_s=z, euler_rad=z, omega_rad_s=z,
                    thrust_n=np.full(n, 7.8), reference=np.repeat(x[:, None, :], 5, axis=1),
                    rotor_speed_rad_s=np.full((n, 4), 255.7),
                    rotor_command_rad_s=np.full((n, 4), 255.7))
        k += n
        if k == 400:
            print("written", flush=True)
        time.sleep(0.002)
""")


def test_recover_after_a_real_sigkill(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILL_WRITER, str(path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "written"
        time.sleep(0.3)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    with pytest.raises(LogError, match="--recover"):
        open_log(path)
    log = open_log(path, recover=True)
    info = log.recovery
    assert info.footer_missing and info.summary_missing
    assert info.chunks_read >= 3
    st = log.topic("/vehicle/state")
    assert len(st) >= 100
    # every recovered sample is complete and in order
    np.testing.assert_array_equal(np.diff(st.t_ns), 20_000_000)
    np.testing.assert_allclose(st.field("position_m")[:, 0], st.t_ns / 1e9)
    validator = Draft202012Validator(log.schemas["/vehicle/state"])
    assert all(not list(validator.iter_errors(m)) for m in st.messages)
    report = check_log(log)
    rows = _rows(report)
    assert rows["no gaps in /vehicle/state"].status is CheckStatus.PASS
    assert rows["no NaN"].status is CheckStatus.PASS
    assert rows["mission complete"].status is CheckStatus.FAIL


FULL_DISK_WRITER = textwrap.dedent("""
    import json, sys
    import numpy as np
    from qpsfly.telemetry import FlightLog
    from qpsfly.telemetry.log_process import LogProcess
    log_class = LogProcess if sys.argv[2] == "LogProcess" else FlightLog
    log = log_class(sys.argv[1], metadata={"limits": {"sample_period_s": "0.02"}},
                    chunk_size=8192)
    log.event(0, "mission_start")
    written = 0
    for k in range(0, 20000, 10):  # ~2 MB of samples: far beyond the file size limit
        t = (np.arange(k, k + 10) * 20_000_000).astype(np.int64)
        x = np.column_stack([t / 1e9, np.zeros(10), np.full(10, 750.0)])
        z = np.zeros((10, 3))
        log.samples(t, position_m=x, velocity_m_s=z, euler_rad=z, omega_rad_s=z,
                    thrust_n=np.full(10, 7.8), reference=np.repeat(x[:, None, :], 5, axis=1),
                    rotor_speed_rad_s=np.full((10, 4), 255.7),
                    rotor_command_rad_s=np.full((10, 4), 255.7))
        log.text(int(t[-1]), "info", "still flying")
        if log.failure is None:
            written = k + 10
    first, again = log.take_failure(), log.take_failure()
    log.close()
    print(json.dumps({"failure": log.failure, "first": first, "again": again,
                      "dropped": log.dropped_after_close, "written": written}))
""")


def _file_size_limited(limit_bytes: int):
    """preexec_fn: the child may not write files beyond ``limit_bytes``; with SIGXFSZ
    ignored, the write that would cross the limit fails with EFBIG (a full disk, no root)."""
    import resource

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return limit


@pytest.mark.parametrize("log_class", ["FlightLog", "LogProcess"])
def test_a_full_disk_stops_the_log_and_keeps_it_recoverable(tmp_path, log_class):
    """In process, or in a writer process (which hears of the failure one batch later)."""
    path = tmp_path / "full.mcap"
    limit = 200_000
    proc = subprocess.run([sys.executable, "-c", FULL_DISK_WRITER, str(path), log_class],
                          preexec_fn=_file_size_limited(limit), capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr  # no traceback: the writer degraded by itself
    out = json.loads(proc.stdout)
    assert "logging stopped, File too large after" in out["failure"]
    assert "--recover" in out["failure"]
    assert out["first"] == out["failure"] and out["again"] is None  # handed over once
    assert out["dropped"] > 10_000 and 0 < out["written"] < 20_000
    assert path.stat().st_size == limit  # written up to the limit, nothing after
    with pytest.raises(LogError, match="--recover"):
        open_log(path)
    log = open_log(path, recover=True)
    assert log.recovery.footer_missing and log.recovery.chunks_read >= 3
    st = log.topic("/vehicle/state")
    # every sample up to the last complete chunk, in order, none invented (the call whose
    # write failed may have completed a chunk with some of its 10 samples first)
    assert 100 < len(st) <= out["written"] + 10
    np.testing.assert_array_equal(np.diff(st.t_ns), 20_000_000)
    np.testing.assert_allclose(st.field("position_m")[:, 0], st.t_ns / 1e9)
    assert [e.event for e in log.events] == ["mission_start"]


# -- clearance and terrain --------------------------------------------------------------
def _campus_block_map(building_under_path: bool):
    from qpsfly.terrain import ElevationMap

    D = 1.0
    i0, j0 = -10, -10
    elev = np.full((40, 40), 740.0, dtype=np.float32)
    if building_under_path:
        # a roof at 749.8 m under the first leg (x 4..6 m, y -1..1 m): 0.2 m below the path
        elev[(-1 - j0):(2 - j0), (4 - i0):(7 - i0)] = 749.8
    return ElevationMap.from_elevation(elev, i0, j0, D, EPS + DELTA,
                                       meta={"origin": list(FRAME.origin.as_tuple())})


def test_clearance_against_map_and_logged_grid(tmp_path, capsys):
    clear = _campus_block_map(False)
    blocked = _campus_block_map(True)
    good = tmp_path / "clear.mcap"
    fly(good, terrain=blocked)  # the log carries the blocked DSM in /terrain/grid
    map_file = tmp_path / "clear.npz"
    clear.save(map_file)
    code, out, _ = run_cli(capsys, "check", good, "--map", map_file, "--json")
    by = {c["name"]: c for c in json.loads(out)["checks"]}
    assert code == 0 and by["clearance"]["status"] == "pass"
    assert by["clearance"]["value"] > EPS
    code, out, _ = run_cli(capsys, "check", good, "--json")  # terrain from /terrain/grid
    by = {c["name"]: c for c in json.loads(out)["checks"]}
    assert code == 1 and by["clearance"]["status"] == "fail"
    assert by["clearance"]["value"] < 0.3


def test_terrain_grid_round_trip_and_clearance_matches_brute_force(tmp_path):
    rng = np.random.default_rng(3)
    from qpsfly.terrain import ElevationMap

    elev = rng.uniform(0, 8, size=(12, 15)).astype(np.float32)
    emap = ElevationMap.from_elevation(elev, 3, -4, 2.0, 1.0)
    path = tmp_path / "grid.mcap"
    with FlightLog(path) as log:
        log.terrain_grid(0, emap)
    msg = open_log(path).topic("/terrain/grid").messages[0]
    boxes = TerrainBoxes.from_grid_message(msg)
    assert (boxes.i0, boxes.j0, boxes.resolution_m) == (3, -4, 2.0)
    # the plane Foxglove draws sits at the DSM's lowest return (z AMSL, as the vehicle)
    assert msg["pose"]["position"]["z"] == pytest.approx(float(emap.elevation.min()))
    assert msg["frame_id"] == "world"
    np.testing.assert_array_equal(boxes.elevation, emap.elevation)
    # exact point-to-box distances vs brute force over every cell
    pts = np.column_stack([rng.uniform(6, 34, 300), rng.uniform(-8, 14, 300),
                           rng.uniform(0, 14, 300)])
    ny, nx = elev.shape
    ci = (np.arange(nx) + 3) * 2.0
    cj = (np.arange(ny) - 4) * 2.0
    dx = np.maximum(0, np.abs(pts[:, 0, None] - ci[None, :]) - 1.0)[:, None, :]
    dy = np.maximum(0, np.abs(pts[:, 1, None] - cj[None, :]) - 1.0)[:, :, None]
    dz = np.maximum(0, pts[:, 2, None, None] - emap.elevation[None].astype(float))
    brute = np.sqrt(dx**2 + dy**2 + dz**2).min(axis=(1, 2))
    radius = 5.0
    got, on_map = boxes.clearance(pts, radius)
    assert on_map.all()
    np.testing.assert_allclose(got, np.minimum(brute, radius), atol=1e-12)


# -- qpsfly report ----------------------------------------------------------------------
def test_report_writes_figures_and_arrival_summary(tmp_path, capsys):
    path = tmp_path / "rep.mcap"
    meta = _metadata()  # a speed and a tilt limit configured, the vertical rates not
    meta["limits"] = dict(meta["limits"], horizontal_speed_max_m_s="15.0", tilt_max_deg="35.0")
    cat = fly(path, terrain=_campus_block_map(False), metadata=meta)
    out_dir = tmp_path / "report"
    code, out, _ = run_cli(capsys, "report", path, "-o", out_dir)
    assert code == 0
    for name in ("path3d.png", "rotor_speeds.png", "position.png", "tracking_error.png",
                 "limits.png"):
        data = (out_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    summary = json.loads((out_dir / "summary.json").read_text())
    planned = [w["planned_t_s"] for w in summary["waypoints"]]
    flown = [w["flown_t_s"] for w in summary["waypoints"]]
    assert planned == [0.0, 5.0, 10.0]
    np.testing.assert_allclose(flown, planned, atol=0.02)
    kin = summary["kinematic_limits"]
    v = cat["velocity_m_s"]
    assert kin["horizontal_speed_max_m_s"] == {
        "max": pytest.approx(float(np.hypot(v[:, 0], v[:, 1]).max())), "limit": 15.0}
    assert kin["tilt_max_deg"]["limit"] == 35.0 and 0.5 < kin["tilt_max_deg"]["max"] < 35.0
    assert kin["climb_rate_max_m_s"] == {"max": pytest.approx(float(v[:, 2].max())),
                                         "limit": None}
    assert kin["descent_rate_max_m_s"]["limit"] is None
    md = (out_dir / "summary.md").read_text()
    assert "| waypoint | seq | planned t (s) | flown t (s) |" in md
    assert md.count("| event |") == 2 and "| mission start |" in md
    assert "planned t (s)" in out  # the table is printed too


def test_fixed_width_numbers_parse_back_within_resolution():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from qpsfly.telemetry.fastjson import MAX_ABS, NUMBER_WIDTH, fixed_width_numbers

    @settings(max_examples=200, deadline=None)
    @given(st.lists(st.floats(min_value=-MAX_ABS, max_value=MAX_ABS, exclude_min=True,
                              exclude_max=True) | st.sampled_from([0.0, -0.0, 5e-10, -5e-10,
                                                                   float("nan")]),
                    min_size=1, max_size=50))
    def check(xs):
        v = np.array(xs, dtype=float)
        text = fixed_width_numbers(v)
        assert text.shape == (len(xs), NUMBER_WIDTH)
        back = json.loads("[" + ",".join(r.tobytes().decode() for r in text) + "]")
        for x, y in zip(xs, back):
            if np.isnan(x):
                assert y is None
            else:
                assert abs(y - x) <= 5e-10 + 2.3e-16 * abs(x), (x, y)  # 9 decimals + ulp

    check()


# -- the fast paths of the writer (compiled encoder, fast zstd, queued messages) ---------
def test_compiled_encoder_matches_the_numpy_reference_byte_for_byte():
    import re

    from qpsfly.telemetry.encoding import EXTREMA_T as _EXTREMA_T
    from qpsfly.telemetry.encoding import STATE_T as _STATE_T
    from qpsfly.telemetry.fastjson import (
        NUMBER_WIDTH,
        SampleRecordEncoder,
        _timestamp_chars,
        fixed_width_numbers,
    )

    rng = np.random.default_rng(23)
    n = 300
    values = rng.normal(size=(n, 16)) * 10.0 ** rng.uniform(-11, 6, size=(n, 16))
    edge = [0.0, -0.0, 5e-10, -5e-10, -4e-10, 0.9999999995, -0.9999999995, -999999.9999999996,
            -1e-9, 2.5e-9, np.nan, np.inf]
    mask = rng.random(values.shape) < 0.15
    values[mask] = rng.choice(edge, size=int(mask.sum()))
    t_state = np.sort(rng.integers(0, 10**18, size=n)).astype(np.int64)
    t_ext = rng.integers(0, 10**10, size=n).astype(np.int64)
    t_state[:3] = [0, 999_999_999, 1_000_000_000]
    templates, cids = [_STATE_T, _EXTREMA_T], [3, 9]
    enc = SampleRecordEncoder(templates, cids, nullable=[True, True], time_columns=[0, 1])
    records = enc.encode([t_state, t_ext], [values[:, :13], values[:, 13:]])
    assert records is not None and records.shape == (n, int(enc.record_lengths.sum()))
    # the same rows assembled in Python from the numpy reference formatters
    numbers = fixed_width_numbers(values.reshape(-1)).reshape(n, 16, NUMBER_WIDTH)
    stamps = [_timestamp_chars(t) for t in (t_state, t_ext)]
    for i in range(n):
        row = b""
        v0 = 0
        for template, cid, col, length in zip(templates, cids, (0, 1), enc.payload_lengths):
            t = (t_state, t_ext)[col][i]
            lits = [lit.encode() for lit in re.split(r"%d|%s", template)]
            body = (lits[0] + stamps[col][0][i].tobytes() + lits[1] + stamps[col][1][i].tobytes())
            for k, lit in enumerate(lits[2:-1]):
                body += lit + numbers[i, v0 + k].tobytes()
            body += lits[-1]
            v0 += len(lits) - 3
            assert len(body) == length
            row += (bytes([5]) + int(22 + length).to_bytes(8, "little") + cid.to_bytes(2, "little")
                    + bytes(4) + int(t).to_bytes(8, "little") * 2 + body)
        assert records[i].tobytes() == row, i
        json.loads(row[31:31 + enc.payload_lengths[0]])  # valid JSON (null for non-finite)


def test_queued_messages_and_extrema_keep_their_place(tmp_path):
    """Singles (events, MAVLink) and array block_extrema are queued; the file still holds
    them where they were logged, the extrema interleaved with their samples as the SITL
    logs them."""
    from mcap.reader import make_reader
    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    path = tmp_path / "queued.mcap"
    n = 40
    z = np.zeros((n, 3))
    with FlightLog(path, metadata=_metadata(), frame=FRAME, chunk_size=4096) as log:
        for k in range(5):
            log.event(k * 10**9, "mode", mode=f"m{k}")
            hb = mav.heartbeat_encode(2, 3, 0, k, 4)
            hb.pack(mav)
            log.mavlink(k * 10**9, "out", hb)
            t = (np.arange(k * n, (k + 1) * n) * 20_000_000).astype(np.int64)
            log.block_extrema(t + 20_000_000, max_rotor_speed_rad_s=np.full(n, 300.0 + k),
                              min_rotor_speed_rad_s=np.full(n, 200.0),
                              max_tracking_error_m=np.full(n, 0.01 * k))
            x = np.column_stack([t / 1e9, np.zeros(n), np.full(n, 750.0)])
            log.samples(t, position_m=x, velocity_m_s=z, euler_rad=z, omega_rad_s=z,
                        thrust_n=np.full(n, 7.8),
                        reference=np.repeat(x[:, None, :], 5, axis=1),
                        rotor_speed_rad_s=np.full((n, 4), 255.7),
                        rotor_command_rad_s=np.full((n, 4), 255.7))
        log.text(10**10, "info", "last")
    with open(path, "rb") as f:
        order = [(c.topic, m.log_time) for _, c, m in
                 make_reader(f, validate_crcs=True).iter_messages(log_time_order=False)]
    topics = [topic for topic, _ in order]
    per_sample = ["/vehicle/state", "/setpoint/state", "/control/tracking_error",
                  "/actuators/rotor_speeds", "/vehicle/pose", "/tf", "/vehicle/gps",
                  "/safety/extrema"]
    expected = []
    for k in range(5):
        expected += ["/mission/events", "/mavlink/out/HEARTBEAT"] + per_sample * n
    assert topics == [*expected, "/log"]
    # each extrema right after its sample, stamped at its block's end
    for i in range(5 * n):
        topic, t_ext = order[2 * (i // n + 1) + 8 * i + 7]
        assert topic == "/safety/extrema" and t_ext == (i + 1) * 20_000_000
    data = open_log(path)
    ext = data.topic("/safety/extrema")
    np.testing.assert_array_equal(ext.field("max_rotor_speed_rad_s"),
                                  np.repeat(300.0 + np.arange(5), n))
    assert [e.mode for e in data.events if e.event == "mode"] == [f"m{k}" for k in range(5)]

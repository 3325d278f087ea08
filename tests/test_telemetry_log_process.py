"""The writer-process flight log (LogProcess): same bytes as FlightLog, errors where they belong.

Real forked writer processes and real MCAP files read back; the SITL's own use of it (a
full disk, a SIGKILL mid-flight) is covered by ``test_telemetry_sitl.py``.
"""

from __future__ import annotations

import multiprocessing
import time

import numpy as np
import pytest
from test_telemetry import FRAME, _campus_block_map, _log_mavlink, _metadata, fly

from qpsfly.telemetry import FlightLog, LogError, open_log
from qpsfly.telemetry.log_process import LogProcess


def _log_packed_mavlink(log) -> None:
    """Frames as the SITL logs them: packed (out) and parsed, one signed (in)."""
    import hashlib

    from pymavlink.dialects.v20 import ardupilotmega as mav

    tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    gcs.signing.secret_key = hashlib.sha256(b"key").digest()
    gcs.signing.sign_outgoing, gcs.signing.timestamp = True, 1
    out = mav.MAVLink_attitude_message(5, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03)
    out.pack(tx)
    (arm,) = mav.MAVLink(None).parse_buffer(
        mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs))
    log.mavlink(2_000_000, "out", out)
    log.mavlink(3_000_000, "in", arm)


def _extra(log) -> None:
    _log_mavlink(log)
    _log_packed_mavlink(log)
    log.scene_line(6_000_000, "/scene/flown_path", "flown_path/0",
                   np.array([[0.0, 0.0, 750.0], [1.0, 2.0, 751.0]]), (1.0, 0.5, 0.1, 1.0))
    log.fence(7_000_000, {"circles": [], "polygons": [], "ceiling_m": 800.0})
    # a scalar /safety/extrema row with one sample, as a SITL block of one chunk
    t = np.array([20_000_000_000], dtype=np.int64)
    log.block_extrema(int(t[0]), max_rotor_speed_rad_s=300.0, min_rotor_speed_rad_s=200.0,
                      max_tracking_error_m=0.01)
    x = np.array([[0.0, 0.0, 750.0]])
    z = np.zeros((1, 3))
    log.samples(t, position_m=x, velocity_m_s=z, euler_rad=z, omega_rad_s=z,
                thrust_n=np.array([7.8]), reference=np.repeat(x[:, None, :], 5, axis=1),
                rotor_speed_rad_s=np.full((1, 4), 255.7),
                rotor_command_rad_s=np.full((1, 4), 255.7))


def test_the_writer_process_writes_the_bytes_flightlog_writes(tmp_path):
    terrain = _campus_block_map(False)
    fly(tmp_path / "inline.mcap", terrain=terrain, extra=_extra, chunk_size=16384)
    fly(tmp_path / "forked.mcap", terrain=terrain, extra=_extra, chunk_size=16384,
        log_class=LogProcess)
    inline = (tmp_path / "inline.mcap").read_bytes()
    assert len(inline) > 50_000  # many chunks, every topic
    assert (tmp_path / "forked.mcap").read_bytes() == inline
    log = open_log(tmp_path / "forked.mcap")
    assert len(log.topic("/vehicle/state")) > 500
    assert "/mavlink/out/HEARTBEAT" in log.topics and "/scene/flown_path" in log.topics
    # a packed message is logged as it went over the link: the float32 that was sent
    (attitude,) = log.topic("/mavlink/out/ATTITUDE").messages
    assert attitude["roll"] == float(np.float32(0.1)) != 0.1
    (arm,) = log.topic("/mavlink/in/COMMAND_LONG").messages
    assert (arm["command"], arm["param1"]) == (400, 1.0)
    # close() returned once the file was finished, without waiting for the writer's own
    # exit; the writer does end and is reaped
    deadline = time.monotonic() + 10.0
    while multiprocessing.active_children() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not multiprocessing.active_children()


def test_bad_calls_raise_in_the_caller_and_the_log_goes_on(tmp_path):
    path = tmp_path / "bad.mcap"
    with LogProcess(path, metadata=_metadata(), frame=FRAME) as log:
        z = np.zeros((2, 3))
        with pytest.raises(LogError, match="integer ns"):
            log.samples(np.array([0.0, 0.02]), position_m=z, velocity_m_s=z, euler_rad=z,
                        omega_rad_s=z, thrust_n=np.zeros(2), reference=np.zeros((2, 5, 3)),
                        rotor_speed_rad_s=np.zeros((2, 4)),
                        rotor_command_rad_s=np.zeros((2, 4)))
        with pytest.raises(LogError, match="plan message invalid"):
            log.plan(0, {"waypoints": [{"seq": "zero"}]})
        with pytest.raises(LogError, match="direction"):
            log.mavlink(0, "sideways", None)
        log.event(5, "armed")
    assert log.closed and log.failure is None
    assert [e.event for e in open_log(path).events] == ["armed"]
    assert log.message_count == 1


def test_a_path_that_cannot_be_created_fails_in_the_caller(tmp_path):
    before = set(multiprocessing.active_children())  # writers of earlier logs, exiting
    with pytest.raises(LogError, match=r"no_such_dir/x.mcap: cannot create log"):
        LogProcess(tmp_path / "no_such_dir" / "x.mcap")
    assert set(multiprocessing.active_children()) <= before  # no writer was started


def test_a_dead_writer_is_reported_and_the_caller_goes_on(tmp_path):
    path = tmp_path / "dead.mcap"
    log = LogProcess(path, metadata=_metadata(), chunk_size=4096)
    noise = np.random.default_rng(5).bytes(100 * 200).hex()  # lines zstd cannot shrink
    for k in range(200):  # the first 128 are sent at once: 4 kB chunks for the file
        log.text(k * 1_000_000, "info", noise[200 * k:200 * (k + 1)])
    deadline = time.monotonic() + 30.0
    while path.stat().st_size < 8192 and time.monotonic() < deadline:
        time.sleep(0.01)
    log._process.kill()
    log._process.join()
    for k in range(200, 400):  # the caller does not raise, and hears of it
        log.text(k * 1_000_000, "info", "after the kill")
    why = log.take_failure()
    assert why is not None and "log writer process stopped" in why and "--recover" in why
    assert log.take_failure() is None and log.closed
    log.close()
    log.close()  # idempotent
    assert log.dropped_after_close > 0
    recovered = open_log(path, recover=True)  # what the writer had written reads back
    assert recovered.recovery.footer_missing and recovered.recovery.chunks_read >= 1


def test_writes_after_close_are_dropped_and_counted(tmp_path):
    log = LogProcess(tmp_path / "closed.mcap", metadata=_metadata())
    log.event(0, "armed")
    log.close()
    log.event(1, "disarmed")
    log.block_extrema(np.array([1, 2], dtype=np.int64), max_rotor_speed_rad_s=1.0,
                      min_rotor_speed_rad_s=0.0, max_tracking_error_m=0.0)
    assert log.dropped_after_close == 3
    assert [e.event for e in open_log(tmp_path / "closed.mcap").events] == ["armed"]


def test_the_same_calls_inline_and_forked_count_the_same(tmp_path):
    counts = []
    for cls in (FlightLog, LogProcess):
        with cls(tmp_path / f"{cls.__name__}.mcap", metadata=_metadata(), frame=FRAME) as log:
            _log_mavlink(log)
        counts.append(log.message_count)
    assert counts[0] == counts[1] == 6


FORK_REFUSED = """
import errno, sys
import multiprocessing.popen_fork as popen_fork
def refuse(self, process_obj):
    raise OSError(errno.EAGAIN, "Resource temporarily unavailable")
popen_fork.Popen._launch = refuse  # as fork(2) fails at a process limit
from qpsfly.app.cli import main
sys.exit(main(["sitl", "--speedup", "max", "--duration", "2", "--log", sys.argv[1],
               "--home", "32.23,-110.95,750", "--out", "udp:127.0.0.1:9"]))
"""


def test_a_sitl_whose_fork_is_refused_logs_in_process(tmp_path):
    import subprocess
    import sys

    path = tmp_path / "inline.mcap"
    proc = subprocess.run([sys.executable, "-c", FORK_REFUSED, str(path)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "warning: no log writer process" in proc.stderr and "Traceback" not in proc.stderr
    log = open_log(path)  # complete: summary and footer written
    assert len(log.topic("/vehicle/state")) >= 100  # 2 s of 20 ms samples

"""The flight of ``tests/data/flight_log_v1.mcap``: every topic the writer has, from data
computed with plain arithmetic (no simulator, no transcendental functions in the samples)
so that the file's bytes are reproducible.

The fixture and its check report were made with the writer of log format version 1 as it
was before the record declarations (``qpsfly/telemetry/records.py``) existed::

    python tests/telemetry_v1_flight.py tests/data/flight_log_v1.mcap

Only the public FlightLog API is used, so the same script runs against any version.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from pymavlink.dialects.v20 import common as mav

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.telemetry import FlightLog, open_log
from qpsfly.telemetry.check import check_log

FRAME = LocalFrame(GeoPoint(32.2333, -110.9504, 0.0))
WAYPOINTS = np.array([[0.0, 0.0, 750.0], [3.0, 0.0, 750.0], [3.0, 2.0, 751.0]])
TIMES = np.array([0.0, 1.5, 3.0])
PERIOD_NS = 20_000_000
N = 175


def _leg(u: np.ndarray) -> np.ndarray:
    """A smooth full-stop profile in [0, 1] (a polynomial: bit-reproducible)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)


def flight_arrays() -> dict[str, np.ndarray]:
    t = np.arange(N, dtype=np.int64) * PERIOD_NS
    ts = t / 1e9
    ref = np.zeros((N, 5, 3))
    a = _leg(ts / 1.5)
    b = _leg((ts - 1.5) / 1.5)
    ref[:, 0] = WAYPOINTS[0] + a[:, None] * (WAYPOINTS[1] - WAYPOINTS[0]) \
        + b[:, None] * (WAYPOINTS[2] - WAYPOINTS[1])
    ref[:, 1] = np.gradient(ref[:, 0], ts, axis=0)
    for k in range(2, 5):
        ref[:, k] = np.gradient(ref[:, k - 1], ts, axis=0)
    pos = ref[:, 0] + 0.004 * np.stack([ts, -ts, 0.5 * ts], axis=1) / 3.5
    vel = ref[:, 1].copy()
    vel[40, 1] = np.nan  # one null on a custom topic
    euler = np.stack([0.01 * ts, -0.02 * ts, 0.005 * ts], axis=1)
    omega = np.full((N, 3), 0.001)
    thrust = 7.848 + 0.1 * ts
    rotors = 255.0 + 10.0 * np.stack([ts, -ts, ts * ts, -ts * ts], axis=1)
    rotors[:3, 0] = 417.125  # over s_max at the start
    return {"t_ns": t, "position_m": pos, "velocity_m_s": vel, "euler_rad": euler,
            "omega_rad_s": omega, "thrust_n": thrust, "reference": ref,
            "rotor_speed_rad_s": rotors, "rotor_command_rad_s": rotors - 0.5}


def write_v1_flight(path: str | Path) -> None:
    """Write the fixture flight to ``path`` (chunks of 16 KiB)."""
    arrays = flight_arrays()
    t = arrays.pop("t_ns")
    elevation = np.full((12, 14), 740.0, dtype=np.float32)
    elevation[5, 7] = 748.0
    terrain = SimpleNamespace(elevation=elevation, i0=-4, j0=-5, resolution=1.0)
    metadata = {"mission": {"name": "fixture", "origin": [32.2333, -110.9504, 0.0]},
                "parameters": {"mass_kg": 0.8}, "run": {"seed": 3, "command": "fixture"},
                "limits": {"rotor_speed_max_rad_s": "400.0", "tracking_error_max_m": "0.35",
                           "epsilon_m": "0.65", "sample_period_s": "0.02"}}
    with FlightLog(path, metadata=metadata, frame=FRAME, chunk_size=16384) as log:
        log.terrain_grid(0, terrain)
        log.event(0, "armed")
        log.mavlink(0, "out", mav.MAVLink_heartbeat_message(2, 3, 217, 3, 4, 3))
        log.event(0, "mission_start", mode="AUTO")
        log.plan(0, {"waypoints": [{"seq": s, "x": w[0], "y": w[1], "z": w[2], "t": tt}
                                   for s, w, tt in zip([0, 2, 4], WAYPOINTS, TIMES)],
                     "leg_durations_s": [1.5, 1.5], "parameters": {"law": "sff"},
                     "mission_start_ns": 0})
        for k in range(0, N, 50):
            sl = slice(k, k + 50)
            rot = arrays["rotor_speed_rad_s"][sl]
            err = np.linalg.norm(arrays["position_m"][sl] - arrays["reference"][sl, 0], axis=1)
            log.block_extrema(t[sl] + PERIOD_NS, max_rotor_speed_rad_s=rot.max(axis=1) + 0.25,
                              min_rotor_speed_rad_s=rot.min(axis=1) - 0.25,
                              max_tracking_error_m=err + 1e-4)
            log.samples(t[sl], **{name: a[sl] for name, a in arrays.items()})
        log.event(1_500_000_000, "waypoint_reached", seq=2)
        log.violation(2_000_000_000, "tracking_error", 0.4, 0.35)
        log.event(3_000_000_000, "waypoint_reached", seq=4)
        log.event(3_000_000_000, "mission_complete")
        log.text(3_400_000_000, "info", "fixture done")


def check_report_json(path: str | Path) -> dict:
    """``qpsfly check --json`` of the file, with the file name blanked."""
    report = check_log(open_log(path)).to_dict()
    report["file"] = ""
    return json.loads(json.dumps(report, sort_keys=True))


if __name__ == "__main__":
    out = Path(sys.argv[1])
    write_v1_flight(out)
    out.with_suffix(".check.json").write_text(
        json.dumps(check_report_json(out), indent=1, sort_keys=True) + "\n")

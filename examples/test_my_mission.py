"""A user's own mission test: fly a short hop from the campus start in the SITL, then assert
the paper's safety conditions on the vehicle's flight log.

Run it with ``python -m pytest examples/`` once qpsfly is installed (its pytest plugin
provides the ``make_sitl`` and ``flight_log`` fixtures). The vehicle runs as fast as the host
allows (``--speedup max``) and all waits count in simulated time.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from qpsfly.app.resources import shipped_mission
from qpsfly.formats.plan_json import write_plan
from qpsfly.mission import load_mission
from qpsfly.plan import Plan
from qpsfly.testing.assertions import assert_log


def test_a_short_hop_from_the_campus_start_is_safe(make_sitl, flight_log, tmp_path):
    mission = load_mission(shipped_mission("ua_campus"))
    start = mission.start_enu  # local ENU metres, z AMSL; the vehicle's home
    waypoints = np.array([start, start + [0.0, 0.0, 4.0], start + [6.0, 3.0, 5.0]])
    plan = Plan(mission.origin, waypoints, np.array([0.0, 5.0, 11.0]))
    plan_file = tmp_path / "hop.json"
    write_plan(plan, plan_file)

    vehicle = make_sitl(mission=shipped_mission("ua_campus"))  # terrain, limits, home
    fly = subprocess.run([sys.executable, "-m", "qpsfly", "fly", str(plan_file),
                          "--to", vehicle.url, "--no-progress"],
                         capture_output=True, text=True, timeout=300, check=False)
    assert fly.returncode == 0, fly.stderr

    log = flight_log(vehicle)
    (assert_log(log)
        .rotor_speeds_below(mission.safety.rotor_speed_max_rad_s)
        .tracking_error_below(mission.safety.delta_m)
        .clearance_above(None, mission.safety.epsilon_m)  # None: the log's own terrain grid
        .reached(plan, within_s=0.1)
        .within_limits()  # the mission's [limits]: speed, climb, descent, tilt
        .topic_rate("/vehicle/state", at_least_hz=50))
    velocity = log.series("/vehicle/state", "velocity_m_s").values  # (n, 3) m/s, ENU
    assert np.linalg.norm(velocity, axis=1).max() < 5.0  # a gentle hop

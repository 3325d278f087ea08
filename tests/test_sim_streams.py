"""Telemetry scheduling (sim/streams.py): which streams are due when."""

import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.streams import STREAMS, StreamScheduler


def _reference_due(sched: StreamScheduler, nxt: dict, last: dict, sim_s: float,
                   wall_s: float) -> list[str]:
    """The scheduling rule written out plainly (no quiet-time shortcut)."""
    out = []
    for spec in STREAMS:
        iv = sched.interval_s[spec.name]
        if iv is None:
            continue
        now = sim_s if spec.clock == "sim" else wall_s
        if now < nxt[spec.name] or wall_s - last[spec.name] < sched.wall_min_gap_s:
            continue
        n = nxt[spec.name] + iv
        nxt[spec.name] = n if n > now else now + iv
        last[spec.name] = wall_s
        out.append(spec.name)
    return out


def test_due_equals_the_plain_rule_at_any_speed_and_after_interval_changes():
    rng = np.random.default_rng(7)
    sched = StreamScheduler(50.0)
    nxt = {s.name: -math.inf for s in STREAMS}
    last = {s.name: -math.inf for s in STREAMS}
    sim_s = wall_s = 0.0
    sent = 0
    for i in range(20000):
        # chunks of 20 ms of sim time from real time (x1) to --speedup max (x5000)
        sim_s += 0.02
        wall_s += 0.02 / float(rng.choice([1.0, 10.0, 300.0, 5000.0]))
        if i % 2500 == 1250:
            spec = STREAMS[int(rng.integers(len(STREAMS)))]
            us = float(rng.choice([-1.0, 0.0, 20_000.0, 250_000.0]))
            assert sched.set_interval(spec.msg_id, us)
            nxt[spec.name] = -math.inf
        if i % 5000 == 4000:
            sched.request_data_stream(mavlink.MAV_DATA_STREAM_POSITION, 25.0, True)
            for name in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"):
                nxt[name] = -math.inf
        expected = _reference_due(sched, nxt, last, sim_s, wall_s)
        assert sched.due(sim_s, wall_s) == expected, i
        sent += len(expected)
    assert sent > 1000

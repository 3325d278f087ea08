"""Telemetry scheduling (sim/streams.py) and batched sending (sim/endpoint.py), real UDP."""

import math
import socket

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.endpoint import MavlinkEndpoint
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


def _gcs() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def test_send_many_packs_messages_in_order_into_datagrams_of_at_most_1400_bytes():
    gcs = _gcs()
    endpoint = MavlinkEndpoint(7, 1, [gcs.getsockname()], bind_host="127.0.0.1")
    try:
        # no zero fields (MAVLink 2 trims trailing zeros): 12 + 28 = 40 bytes each
        msgs = [mavlink.MAVLink_attitude_message(i + 1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
                for i in range(120)]
        datagrams = endpoint.send_many(msgs)
        assert datagrams == math.ceil(len(msgs) / (1400 // 40)) == 4
        parser = mavlink.MAVLink(None)
        got, sizes = [], []
        for _ in range(datagrams):
            data = gcs.recv(65535)
            sizes.append(len(data))
            got.extend(parser.parse_buffer(data) or [])
        assert max(sizes) <= 1400
        assert sizes == [1400, 1400, 1400, 600]
        assert [m.time_boot_ms for m in got] == list(range(1, 121))
        assert [m.get_seq() for m in got] == [i % 256 for i in range(120)]
        assert endpoint.packets_out == 120
        assert endpoint.send_many([]) == 0
    finally:
        endpoint.close()
        gcs.close()

"""Bad links and bad peers: a lossy relay (drops, duplicates, reordering) and hostile input.

Real UDP on 127.0.0.1 throughout: the SITL subprocess, the seeded relay of
test_mavlink_support, and a raw socket throwing garbage at the vehicle.
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from test_mavlink_support import LossyRelay, SitlProcess, free_udp_port, short_plan

from qpsfly.mavlink.action import ActionClient, CommandResult
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.mavlink.mission import MissionClient, MissionResult
from qpsfly.protocol.mission_items import decode_route, plan_to_items

pytestmark = pytest.mark.slow


def _long_plan(n_legs: int):
    rng = np.random.default_rng(5)
    legs = [(float(rng.uniform(2, 6)), float(rng.uniform(-4, 4)), float(rng.uniform(-1, 1)),
             float(rng.uniform(3, 8))) for _ in range(n_legs)]
    return short_plan(legs=legs)


@pytest.mark.parametrize("seed", [1, 2])
def test_upload_download_survive_lossy_relay(seed):
    plan = _long_plan(25)
    items = plan_to_items(plan)  # 51 items: ~100 datagrams each way per transfer
    client_port = free_udp_port()
    with LossyRelay(client_port, drop=0.2, duplicate=0.1, reorder=0.1, seed=seed) as relay, \
            SitlProcess(relay.vehicle_side_port, 30 + seed), \
            MavlinkLink(f"udpin:127.0.0.1:{client_port}") as link:
        link.wait_vehicle(20.0)
        missions = MissionClient(link)
        up = missions.upload(items)
        assert up.result is MissionResult.SUCCESS
        down = missions.download()
        assert list(down.items) == items
        np.testing.assert_allclose(decode_route(down.items).leg_durations_s, plan.durations_s,
                                   atol=1e-3)
        # the relay really misbehaved, in both directions
        assert relay.stats["dropped"] > 20 and relay.stats["duplicated"] > 5
        assert relay.stats["reordered"] > 5
        assert up.retries + down.retries > 0


def _packet(msg, src_system: int = 250) -> bytes:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=src_system, srcComponent=1)
    return bytes(msg.pack(mav))


def test_hostile_input_leaves_vehicle_answering():
    from pymavlink.dialects.v20 import ardupilotmega as m

    sysid = 33
    port = free_udp_port()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", 0))
    raw.settimeout(20.0)
    nan = math.nan
    with SitlProcess(port, sysid, extra_ports=(raw.getsockname()[1],)) as sitl, \
            MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
        link.wait_vehicle(20.0)
        _, vehicle_addr = raw.recvfrom(65535)  # where the vehicle sends from
        plan = short_plan()
        items = plan_to_items(plan)
        missions = MissionClient(link)
        missions.upload(items)
        rng = np.random.default_rng(7)
        hostile = [rng.bytes(int(n)) for n in rng.integers(1, 300, 200)]
        hostile += [b"\xfd" + rng.bytes(40) for _ in range(50)]  # MAVLink 2 magic, junk body
        hostile += [
            # addressed to another system: must be ignored
            _packet(m.MAVLink_command_long_message(sysid + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
            # NaN / absurd params
            _packet(m.MAVLink_command_long_message(sysid, 1, 176, 0, nan, nan, 0, 0, 0, 0, 0)),
            _packet(m.MAVLink_command_long_message(sysid, 1, 400, 0, nan, 0, 0, 0, 0, 0, 0)),
            _packet(m.MAVLink_command_long_message(sysid, 1, 511, 0, nan, nan, 0, 0, 0, 0, 0)),
            _packet(m.MAVLink_command_long_message(sysid, 1, 22, 0, 0, 0, 0, 0, nan, nan, nan)),
            # out-of-range mission requests and unsolicited items
            _packet(m.MAVLink_mission_request_int_message(sysid, 1, 60000, 0)),
            _packet(m.MAVLink_mission_request_message(sysid, 1, 9999, 0)),
            _packet(m.MAVLink_mission_item_int_message(
                sysid, 1, 40000, 6, 16, 0, 1, nan, nan, nan, nan, 2**31 - 1, -(2**31), nan, 0)),
            _packet(m.MAVLink_mission_count_message(sysid, 1, 65535, 77)),
            _packet(m.MAVLink_set_position_target_local_ned_message(
                0, sysid, 1, 1, 0, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan)),
            _packet(m.MAVLink_command_long_message(sysid, 1, 511, 0, 33, -5, 0, 0, 0, 0, 0)),
            _packet(m.MAVLink_command_long_message(sysid, 1, 512, 0, 1e30, 0, 0, 0, 0, 0, 0)),
        ]
        for data in hostile:
            raw.sendto(data, vehicle_addr)
        raw.sendto(b"", vehicle_addr)
        time.sleep(0.5)
        assert sitl.alive
        # still answering: heartbeats keep coming, commands are acknowledged, mission intact
        beats_before = link.latest("HEARTBEAT")
        deadline = time.monotonic() + 3.0
        while link.latest("HEARTBEAT") is beats_before and time.monotonic() < deadline:
            time.sleep(0.05)
        assert link.latest("HEARTBEAT") is not beats_before
        assert link.seconds_since_heartbeat() < 2.0
        hb = link.latest("HEARTBEAT")
        assert not hb.base_mode & 128, "a command for another system (or NaN) armed it"
        actions = ActionClient(link)
        assert actions.set_mode("LOITER") is CommandResult.ACCEPTED
        assert list(missions.download().items) == items
        assert sitl.alive
    raw.close()

"""sim.mission_server on its own: several ground stations, one transfer at a time.

Real MAVLink 2 frames packed by a ground-side pymavlink and parsed back, stamped with the
UDP address they "came from" (as the endpoint does), handed to the pure state machine with
a wall time the test chooses.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.protocol.mission_items import plan_to_items
from sim.mission_server import MissionServer
from sim.routing import destination, stamp_source

HOME = GeoPoint(32.2318344, -110.9543101, 753.0)
A = ("127.0.0.1", 41001)
B = ("127.0.0.1", 41002)
DENIED = mavlink.MAV_MISSION_DENIED


def _items(n_legs: int, dx: float):
    frame = LocalFrame(HOME)
    pos = [frame.to_enu(HOME) + [dx * i, 0.0, 3.0 * (i > 0)] for i in range(n_legs + 1)]
    return plan_to_items(Plan(origin=HOME, positions_enu=np.array(pos),
                              arrival_times_s=np.arange(n_legs + 1) * 4.0))


class Client:
    """A ground station (ids 255/190 unless told) at one UDP address."""

    def __init__(self, server: MissionServer, address, sysid: int = 255, compid: int = 190):
        self.server, self.address = server, address
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.parser = mavlink.MAVLink(None)

    def send(self, msg, now_s: float) -> list:
        (m,) = self.parser.parse_buffer(msg.pack(self.mav))
        stamp_source(m, self.address)
        return self.server.handle(m, now_s)

    def count(self, n: int, now_s: float) -> list:
        return self.send(mavlink.MAVLink_mission_count_message(1, 1, n, 0), now_s)

    def item(self, it, now_s: float) -> list:
        return self.send(it.to_message(self.mav, 1, 1), now_s)


def _only(replies, address):
    assert replies and all(destination(m) == address for m in replies)
    (m,) = replies
    return m


def test_same_ids_other_address_is_another_client_and_is_denied():
    server = MissionServer(1, 1)
    a, b = Client(server, A), Client(server, B)  # both 255/190, as every GCS by default
    mine, theirs = _items(3, 5.0), _items(4, -5.0)
    req = _only(a.count(len(mine), 0.0), A)
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 0)
    ack = _only(b.count(len(theirs), 0.01), B)
    assert (ack.get_type(), ack.type) == ("MISSION_ACK", DENIED)
    # the other client's items, ACKs, clears and downloads change nothing of the upload
    assert b.item(theirs[0], 0.02) == []
    assert b.send(mavlink.MAVLink_mission_ack_message(
        1, 1, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0), 0.03) == []
    assert _only(b.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 0), 0.04), B).type \
        == DENIED
    assert _only(b.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0), 0.05), B) \
        .type == DENIED
    for it in mine:
        reply = _only(a.item(it, 0.1), A)
    assert (reply.get_type(), reply.type) == ("MISSION_ACK", mavlink.MAV_MISSION_ACCEPTED)
    assert server.mission == tuple(mine)
    # free again: the other one's upload goes through
    _only(b.count(len(theirs), 0.2), B)
    for it in theirs:
        reply = _only(b.item(it, 0.3), B)
    assert reply.type == mavlink.MAV_MISSION_ACCEPTED and server.mission == tuple(theirs)


def test_a_stalled_upload_frees_the_vehicle_within_two_seconds():
    server = MissionServer(1, 1)
    stranger, b = Client(server, A), Client(server, B)
    mission = _items(2, 4.0)
    stranger.count(5, 10.0)  # ... and never another word
    wall, cancelled_at = 10.0, None
    while cancelled_at is None:
        wall = round(wall + 0.01, 2)
        for m in server.poll(wall):
            assert destination(m) == A
            if m.get_type() == "MISSION_ACK":
                assert m.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
                cancelled_at = wall
        if cancelled_at is None:
            assert _only(b.count(len(mission), wall), B).type == DENIED
    assert cancelled_at - 10.0 <= 2.0
    assert _only(b.count(len(mission), wall), B).get_type() == "MISSION_REQUEST_INT"


def test_a_slow_partner_that_keeps_talking_is_not_cancelled():
    """Only silence counts: a duplicate every 0.3 s (a lossy link's resends; each gap
    longer than the 0.25 s re-request time) for 9 s keeps the upload alive."""
    server = MissionServer(1, 1)
    a = Client(server, A)
    mission = _items(2, 4.0)
    a.count(len(mission), 0.0)
    a.item(mission[0], 0.1)
    for k in range(30):
        now = round(0.4 + 0.3 * k, 2)
        assert [(m.get_type(), m.seq) for m in server.poll(now)] == [
            ("MISSION_REQUEST_INT", 1)]  # a re-request, never a cancel
        replies = a.item(mission[0], now)  # a duplicate: item 1 is asked again
        assert [(m.get_type(), m.seq) for m in replies] == [("MISSION_REQUEST_INT", 1)]
    for it in mission[1:]:
        reply = a.item(it, 9.5)[0]
    assert reply.type == mavlink.MAV_MISSION_ACCEPTED and server.mission == tuple(mission)


def test_a_download_in_progress_holds_off_an_upload():
    server = MissionServer(1, 1)
    a, b = Client(server, A), Client(server, B)
    first, second = _items(2, 4.0), _items(3, 2.0)
    _only(a.count(len(first), 0.0), A)
    for it in first:
        a.item(it, 0.0)
    assert _only(b.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0), 1.0), B) \
        .count == len(first)
    item = _only(b.send(mavlink.MAVLink_mission_request_int_message(1, 1, 0, 0), 1.1), B)
    assert item.get_type() == "MISSION_ITEM_INT"
    # half way through B's download, A may not change the mission under it
    assert _only(a.count(len(second), 1.2), A).type == DENIED
    b.send(mavlink.MAVLink_mission_ack_message(1, 1, 0, 0), 1.3)  # B is done
    assert _only(a.count(len(second), 1.4), A).get_type() == "MISSION_REQUEST_INT"
    # a download that goes silent holds nothing after the stall time
    a.send(mavlink.MAVLink_mission_ack_message(1, 1, DENIED, 0), 1.5)  # A gives up
    b.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0), 2.0)
    assert _only(a.count(len(second), 2.0 + server.stall_s - 0.01), A).type == DENIED
    assert _only(a.count(len(second), 2.0 + server.stall_s), A).get_type() \
        == "MISSION_REQUEST_INT"


def test_an_untrusted_download_is_served_but_holds_nothing():
    """With signing on, an unsigned download (the adapter says trusted=False) cannot keep
    a signed client from uploading."""
    server = MissionServer(1, 1)
    a, b = Client(server, A), Client(server, B)
    mission = _items(2, 4.0)
    (m,) = b.parser.parse_buffer(
        mavlink.MAVLink_mission_request_list_message(1, 1, 0).pack(b.mav))
    stamp_source(m, B)
    assert _only(server.handle(m, 1.0, trusted=False), B).count == 0
    assert _only(a.count(len(mission), 1.1), A).get_type() == "MISSION_REQUEST_INT"

"""An in-process MAVLink wire for the vehicle unit tests (no tests here, no sockets).

Messages are really packed by a ground-side pymavlink instance and parsed by a vehicle-side
one (with the signing the endpoint uses), then handed to :meth:`Vehicle.handle` with a
wall time the test chooses.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from qpsfly.dynamics.params import QPSParams
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.protocol.mission_items import plan_to_items
from sim.endpoint import signing_timestamp
from sim.vehicle import Vehicle

HOME = GeoPoint(32.2318344, -110.9543101, 753.0)


def make_vehicle(**kw) -> Vehicle:
    """A vehicle at HOME, one chunk of physics run (wall time 0)."""
    v = Vehicle(QPSParams.compose(), LocalFrame(HOME), HOME, **kw)
    v.step(20, 0.0)
    v.drain()
    return v


class Wire:
    """A ground station (sysid 255, compid 190) wired straight to ``vehicle.handle``."""

    def __init__(self, vehicle: Vehicle, *, key: bytes | None = None,
                 vehicle_key: bytes | None = None, sysid: int = 255):
        self.vehicle = vehicle
        self.wall_s = 0.0
        self.gcs = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=190)
        if key is not None:
            self.gcs.signing.secret_key = key
            self.gcs.signing.sign_outgoing = True
            self.gcs.signing.link_id = 1
            self.gcs.signing.timestamp = signing_timestamp()
        self.parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
        self.parser.robust_parsing = True
        if vehicle_key is not None:
            self.parser.signing.secret_key = vehicle_key
            self.parser.signing.timestamp = signing_timestamp()
            self.parser.signing.allow_unsigned_callback = lambda _mav, _msg_id: True
        self.events: list = []

    def send(self, msg, wall_s: float | None = None) -> list:
        """Deliver ``msg``; the vehicle's replies (its outbox, drained)."""
        if wall_s is not None:
            self.wall_s = wall_s
        buf = msg.pack(self.gcs)
        self.gcs.seq = (self.gcs.seq + 1) % 256
        for m in self.parser.parse_buffer(buf) or []:
            self.vehicle.handle(m, self.wall_s)
        out, events = self.vehicle.drain()
        self.events.extend(events)
        return out

    def command(self, cmd: int, *params: float, sysid: int | None = None):
        """COMMAND_LONG; the COMMAND_ACK (or None) and every reply."""
        p = list(params) + [0.0] * (7 - len(params))
        target = self.vehicle.sysid if sysid is None else sysid
        out = self.send(mavlink.MAVLink_command_long_message(target, 1, cmd, 0, *p))
        acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
        return (acks[0] if acks else None), out

    def upload(self, items) -> int:
        """The mission protocol in process (the items' mission type); the final
        MISSION_ACK type."""
        v = self.vehicle
        kind = items[0].mission_type if items else 0
        out = self.send(mavlink.MAVLink_mission_count_message(v.sysid, 1, len(items), kind))
        for _ in range(4 * len(items) + 4):
            reply = next(m for m in out if m.get_type() in (
                "MISSION_REQUEST_INT", "MISSION_ACK"))
            if reply.get_type() == "MISSION_ACK":
                return reply.type
            out = self.send(items[reply.seq].to_message(self.gcs, v.sysid, 1))
        raise AssertionError("upload never finished")


def square_items(vehicle: Vehicle, offsets, times):
    """Mission items of a plan through HOME + ``offsets`` (ENU m) at ``times`` (s)."""
    pos = vehicle.home_m + np.asarray(offsets, float)
    return plan_to_items(Plan(origin=HOME, positions_enu=pos,
                              arrival_times_s=np.asarray(times, float)))

"""The vehicle side of the MAVLink mission protocol: a pure state machine.

Driven by incoming messages and a wall clock (seconds, passed in); answers with pymavlink
message objects for the endpoint to send. No sockets, no sim time.

Behaviour (MAVLink mission microservice, ArduPilot conventions)
---------------------------------------------------------------
* Partners: a client is its MAVLink ids *and* its UDP address (:class:`sim.routing.Peer`;
  every ground station defaults to 255/190), and every reply goes to that address alone.
* One transfer at a time. While an upload is active, another client's MISSION_COUNT,
  MISSION_CLEAR_ALL or download request gets MISSION_ACK MAV_MISSION_DENIED ("not
  accepting mission commands from this communication partner"), its items and ACKs are
  ignored; while downloads are active, another client's upload or clear is DENIED (so a
  download never straddles a commit). A download session starts with the client's
  MISSION_REQUEST_LIST (or item request) and ends with its MISSION_ACK or after
  ``stall_s`` without a request.
* Upload: MISSION_COUNT -> MISSION_REQUEST_INT(0..n-1) <- MISSION_ITEM_INT or float
  MISSION_ITEM -> MISSION_ACK. Items out of order are dropped and the expected one is
  re-requested; with nothing from the partner the request is repeated every
  ``item_timeout_s`` up to ``max_retries`` times, then the transfer is cancelled
  (MISSION_ACK OPERATION_CANCELLED): by default a silent partner frees the vehicle after
  1.5 s (``stall_s``). An error ACK (either side) or a timeout keeps the previous mission
  intact: items are only committed when the last one arrives and the whole mission
  validates. ``MISSION_COUNT`` with count 0 clears the mission.
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT or legacy
  MISSION_REQUEST(seq), in any order and in batches, are each answered with
  MISSION_ITEM_INT (no per-item bookkeeping, so lost or repeated requests are fine).
  Requests beyond the count get MISSION_ACK INVALID_SEQUENCE. An empty mission downloads
  as count 0.
* MISSION_CLEAR_ALL (mission_type 255 clears all), mission_type 0 mission, 1 fence,
  2 rally (fence and rally are stored and returned, not flown).
* MISSION_SET_CURRENT is passed to the vehicle as a :class:`SetCurrentRequest`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from qpsfly.protocol.mission_items import MissionCodecError, MissionItem
from sim.routing import Peer, peer_of, reply_to

__all__ = [
    "MISSION_TYPES",
    "MissionCleared",
    "MissionServer",
    "MissionUploaded",
    "SetCurrentRequest",
]

#: Mission types stored by the server.
MISSION_TYPES = (
    mavlink.MAV_MISSION_TYPE_MISSION,
    mavlink.MAV_MISSION_TYPE_FENCE,
    mavlink.MAV_MISSION_TYPE_RALLY,
)
_GLOBAL_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}
#: NAV commands whose x/y are a position (MAV_CMD 16..99 are NAV commands).
_NAV_CMD_MAX = 99


@dataclass(frozen=True)
class MissionUploaded:
    """A complete, validated upload was committed."""

    mission_type: int
    count: int


@dataclass(frozen=True)
class MissionCleared:
    mission_type: int


@dataclass(frozen=True)
class SetCurrentRequest:
    """MISSION_SET_CURRENT(seq) from a ground station."""

    seq: int


Validator = Callable[[Sequence[MissionItem]], "tuple[int, str] | None"]


@dataclass
class _Upload:
    partner: Peer
    mission_type: int
    count: int
    items: list
    last_activity_s: float
    retries: int = 0

    @property
    def expected_seq(self) -> int:
        return len(self.items)


class MissionServer:
    """Mission storage and the upload/download protocol.

    Parameters
    ----------
    sysid, compid : int
        This vehicle's ids (messages for other targets are ignored).
    item_timeout_s : float
        Wall seconds without a message from the uploading partner before the expected
        item is re-requested.
    max_retries : int
        Re-requests, with nothing from the partner in between, before the upload is
        cancelled: a stalled upload frees the vehicle after ``item_timeout_s *
        (max_retries + 1)`` wall seconds, which is also how long an idle download
        session lasts.
    max_items : int
        Largest accepted mission (larger counts get MAV_MISSION_NO_SPACE).
    validate : callable, optional
        ``validate(items) -> None | (MAV_MISSION_RESULT, text)`` run on a complete
        mission-type-0 upload before it is committed.
    """

    def __init__(
        self,
        sysid: int,
        compid: int = 1,
        *,
        item_timeout_s: float = 0.25,
        max_retries: int = 5,
        max_items: int = 10000,
        validate: Validator | None = None,
    ):
        self.sysid, self.compid = int(sysid), int(compid)
        self.item_timeout_s = float(item_timeout_s)
        self.max_retries = int(max_retries)
        self.max_items = int(max_items)
        self.validate = validate
        #: terrain-relative frames (10, 11) are accepted: the vehicle has terrain to fly them
        self.terrain_frames = False
        self.missions: dict[int, tuple[MissionItem, ...]] = {t: () for t in MISSION_TYPES}
        self._upload: _Upload | None = None
        self._downloads: dict[Peer, float] = {}  # partner -> wall s of its last request
        self._trusted = True  # the message being handled may hold a download session
        self.events: list[Any] = []
        self.status_texts: list[tuple[int, str]] = []

    # -- queries --------------------------------------------------------------------------
    @property
    def mission(self) -> tuple[MissionItem, ...]:
        """The committed mission (type 0), sorted by seq."""
        return self.missions[mavlink.MAV_MISSION_TYPE_MISSION]

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    @property
    def stall_s(self) -> float:
        """Wall seconds of silence after which a transfer no longer holds the vehicle."""
        return self.item_timeout_s * (self.max_retries + 1)

    def busy_for(self, peer: Peer, now_s: float) -> bool:
        """True when a transfer of another client holds the vehicle."""
        if self._upload is not None and self._upload.partner != peer:
            return True
        self._expire_downloads(now_s)
        return any(p != peer for p in self._downloads)

    def _expire_downloads(self, now_s: float) -> None:
        for p, last in list(self._downloads.items()):
            if now_s - last >= self.stall_s:
                del self._downloads[p]

    def drain_events(self) -> list[Any]:
        events, self.events = self.events, []
        return events

    # -- protocol ---------------------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.compid)

    def handle(self, msg, now_s: float, *, trusted: bool = True) -> list:
        """Process one mission-protocol message; return the replies to send.

        ``trusted`` False (an unsigned read when signing is on): a download is served but
        holds nothing, so unsigned requests cannot keep the vehicle from a signed upload.
        """
        mtype = msg.get_type()
        handler = self._HANDLERS.get(mtype)
        if handler is None or not self._for_us(msg):
            return []
        self._trusted = bool(trusted)
        try:
            return handler(self, msg, float(now_s))
        finally:
            self._trusted = True

    def poll(self, now_s: float) -> list:
        """Timeouts: re-request the expected item, or cancel a stalled upload."""
        up = self._upload
        if up is None or now_s - up.last_activity_s < self.item_timeout_s:
            return []
        if up.retries >= self.max_retries:
            self._upload = None
            self.status_texts.append(
                (mavlink.MAV_SEVERITY_WARNING, "Mission upload timed out; kept old mission")
            )
            return [self._ack(up.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED,
                              up.mission_type)]
        up.retries += 1
        up.last_activity_s = now_s
        return [self._request(up)]

    # -- message builders ------------------------------------------------------------------
    @staticmethod
    def _ack(partner: Peer, result: int, mission_type: int):
        return reply_to(mavlink.MAVLink_mission_ack_message(
            partner.sysid, partner.compid, result, mission_type), partner.address)

    @staticmethod
    def _request(up: _Upload):
        return reply_to(mavlink.MAVLink_mission_request_int_message(
            up.partner.sysid, up.partner.compid, up.expected_seq, up.mission_type
        ), up.partner.address)

    @staticmethod
    def _partner(msg) -> Peer:
        return peer_of(msg)

    # -- upload -----------------------------------------------------------------------------
    def _on_count(self, msg, now_s):
        partner = self._partner(msg)
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        if mission_type not in MISSION_TYPES:
            return [self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        if self.busy_for(partner, now_s):
            return [self._ack(partner, mavlink.MAV_MISSION_DENIED, mission_type)]
        self._downloads.pop(partner, None)  # its own download (if any) is over
        count = int(msg.count)
        if count > self.max_items:
            self._upload = None
            return [self._ack(partner, mavlink.MAV_MISSION_NO_SPACE, mission_type)]
        if count == 0:
            self._upload = None
            self._commit(mission_type, ())
            return [self._ack(partner, mavlink.MAV_MISSION_ACCEPTED, mission_type)]
        # a repeated COUNT (the client missed our first request) restarts the transfer
        self._upload = _Upload(partner, mission_type, count, [], now_s)
        return [self._request(self._upload)]

    def _on_item(self, msg, now_s):
        up = self._upload
        partner = self._partner(msg)
        if up is None or partner != up.partner:
            return []
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        if mission_type != up.mission_type:
            return [self._request(up)]
        seq = int(msg.seq)
        up.last_activity_s = now_s
        up.retries = 0  # the partner is alive: only its silence counts towards a cancel
        if seq != up.expected_seq:
            # duplicate or out-of-order: drop it and ask again for the one we need
            return [self._request(up)]
        try:
            item = MissionItem.from_message(msg)
        except MissionCodecError:
            result = mavlink.MAV_MISSION_INVALID_PARAM5_X
        else:
            result = _check_item(item, self.terrain_frames)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None
            self.status_texts.append(
                (mavlink.MAV_SEVERITY_WARNING, f"Mission item {seq} rejected ({result})")
            )
            return [self._ack(up.partner, result, up.mission_type)]
        up.items.append(item)
        if up.expected_seq < up.count:
            return [self._request(up)]
        self._upload = None
        items = tuple(up.items)
        if up.mission_type == mavlink.MAV_MISSION_TYPE_MISSION and self.validate is not None:
            problem = self.validate(items)
            if problem is not None:
                code, text = problem
                self.status_texts.append((mavlink.MAV_SEVERITY_WARNING, text[:50]))
                return [self._ack(up.partner, code, up.mission_type)]
        self._commit(up.mission_type, items)
        self.events.append(MissionUploaded(up.mission_type, len(items)))
        return [self._ack(up.partner, mavlink.MAV_MISSION_ACCEPTED, up.mission_type)]

    def _on_ack(self, msg, now_s):
        up = self._upload
        partner = self._partner(msg)
        self._downloads.pop(partner, None)  # the end of its download
        if up is not None and partner == up.partner:
            # the ground station gave up (error or cancel): keep the old mission
            self._upload = None
            self.status_texts.append(
                (mavlink.MAV_SEVERITY_INFO, "Mission upload cancelled by GCS; kept old mission")
            )
        return []

    def _commit(self, mission_type: int, items: tuple) -> None:
        self.missions[mission_type] = tuple(sorted(items, key=lambda it: it.seq))
        if not items:
            self.events.append(MissionCleared(mission_type))

    # -- download ---------------------------------------------------------------------------
    def _start_download(self, partner: Peer, mission_type: int, now_s: float):
        """None when ``partner`` may read now (its session refreshed), else the reply."""
        if mission_type not in MISSION_TYPES:
            return [self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        if self._upload is not None and self._upload.partner != partner:
            # the mission may change under it at any moment: not now
            return [self._ack(partner, mavlink.MAV_MISSION_DENIED, mission_type)]
        self._expire_downloads(now_s)  # only partners heard within stall_s are kept
        if self._trusted:
            self._downloads[partner] = now_s
        return None

    def _on_request_list(self, msg, now_s):
        partner = self._partner(msg)
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        refused = self._start_download(partner, mission_type, now_s)
        if refused is not None:
            return refused
        count = len(self.missions[mission_type])
        return [reply_to(mavlink.MAVLink_mission_count_message(
            partner.sysid, partner.compid, count, mission_type), partner.address)]

    def _on_request(self, msg, now_s):
        partner = self._partner(msg)
        if self._upload is not None and self._upload.partner == partner:
            return []
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        refused = self._start_download(partner, mission_type, now_s)
        if refused is not None:
            return refused
        items = self.missions[mission_type]
        seq = int(msg.seq)
        if not 0 <= seq < len(items):
            return [self._ack(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        it = items[seq]
        return [reply_to(mavlink.MAVLink_mission_item_int_message(
            partner.sysid, partner.compid, it.seq, it.frame, it.command, it.current,
            it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z,
            it.mission_type,
        ), partner.address)]

    # -- clear / set current -----------------------------------------------------------------
    def _on_clear_all(self, msg, now_s):
        partner = self._partner(msg)
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        if self.busy_for(partner, now_s):
            return [self._ack(partner, mavlink.MAV_MISSION_DENIED, mission_type)]
        if mission_type == mavlink.MAV_MISSION_TYPE_ALL:
            for t in MISSION_TYPES:
                self._commit(t, ())
        elif mission_type in MISSION_TYPES:
            self._commit(mission_type, ())
        else:
            return [self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        if self._upload is not None and self._upload.mission_type in (
            mission_type, mavlink.MAV_MISSION_TYPE_ALL
        ):
            self._upload = None
        return [self._ack(partner, mavlink.MAV_MISSION_ACCEPTED, mission_type)]

    def _on_set_current(self, msg, now_s):
        self.events.append(SetCurrentRequest(int(msg.seq)))
        return []

    _HANDLERS: ClassVar[dict] = {
        "MISSION_COUNT": _on_count,
        "MISSION_ITEM_INT": _on_item,
        "MISSION_ITEM": _on_item,
        "MISSION_ACK": _on_ack,
        "MISSION_REQUEST_LIST": _on_request_list,
        "MISSION_REQUEST_INT": _on_request,
        "MISSION_REQUEST": _on_request,
        "MISSION_CLEAR_ALL": _on_clear_all,
        "MISSION_SET_CURRENT": _on_set_current,
    }
    #: Message types this server consumes.
    MESSAGE_TYPES = frozenset(_HANDLERS)


def _check_item(item: MissionItem, terrain_frames: bool = False) -> int:
    """MAV_MISSION_RESULT for one item on its own (whole-mission checks come later);
    terrain-relative frames only when ``terrain_frames`` (the vehicle has terrain)."""
    if item.command <= _NAV_CMD_MAX and item.frame in _GLOBAL_FRAMES:
        if not -90e7 <= item.x <= 90e7:
            return mavlink.MAV_MISSION_INVALID_PARAM5_X
        if not -180e7 <= item.y <= 180e7:
            return mavlink.MAV_MISSION_INVALID_PARAM6_Y
    if not math.isfinite(item.z):
        return mavlink.MAV_MISSION_INVALID_PARAM7
    if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and not (
        math.isfinite(item.param2) and item.param2 >= -2.0
    ):
        return mavlink.MAV_MISSION_INVALID_PARAM2
    if item.command == mavlink.MAV_CMD_NAV_WAYPOINT and not (
        math.isfinite(item.param1) or math.isnan(item.param1)
    ):
        return mavlink.MAV_MISSION_INVALID_PARAM1
    if item.command == mavlink.MAV_CMD_NAV_WAYPOINT and math.isfinite(item.param1) and (
        item.param1 < 0 or item.param1 > 3600
    ):
        return mavlink.MAV_MISSION_INVALID_PARAM1
    if item.command == mavlink.MAV_CMD_NAV_WAYPOINT and item.frame not in _GLOBAL_FRAMES:
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    if not terrain_frames and item.command <= _NAV_CMD_MAX and item.frame in (
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT
    ):
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    return mavlink.MAV_MISSION_ACCEPTED

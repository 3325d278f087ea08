"""The vehicle side of the MAVLink mission protocol: a pure state machine.

Driven by incoming messages and a wall clock (seconds, passed in); answers with pymavlink
message objects for the endpoint to send. No sockets, no sim time.

Behaviour (MAVLink mission microservice, ArduPilot conventions)
---------------------------------------------------------------
* Upload: MISSION_COUNT -> MISSION_REQUEST_INT(0..n-1) <- MISSION_ITEM_INT or float
  MISSION_ITEM -> MISSION_ACK. Items out of order are dropped and the expected one is
  re-requested; with no answer the request is repeated every ``item_timeout_s`` up to
  ``max_retries`` times, then the transfer is cancelled (MISSION_ACK OPERATION_CANCELLED).
  An error ACK (either side) or a timeout keeps the previous mission intact: items are
  only committed when the last one arrives and the whole mission validates.
  ``MISSION_COUNT`` with count 0 clears the mission.
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT or legacy
  MISSION_REQUEST(seq), in any order and in batches, are each answered with
  MISSION_ITEM_INT (stateless, so lost or repeated requests need no bookkeeping).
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
    partner: tuple[int, int]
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
        Wall seconds without an expected item before it is re-requested.
    max_retries : int
        Re-requests before the upload is cancelled.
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
        item_timeout_s: float = 0.5,
        max_retries: int = 6,
        max_items: int = 10000,
        validate: Validator | None = None,
    ):
        self.sysid, self.compid = int(sysid), int(compid)
        self.item_timeout_s = float(item_timeout_s)
        self.max_retries = int(max_retries)
        self.max_items = int(max_items)
        self.validate = validate
        self.missions: dict[int, tuple[MissionItem, ...]] = {t: () for t in MISSION_TYPES}
        self._upload: _Upload | None = None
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

    def drain_events(self) -> list[Any]:
        events, self.events = self.events, []
        return events

    # -- protocol ---------------------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.compid)

    def handle(self, msg, now_s: float) -> list:
        """Process one mission-protocol message; return the replies to send."""
        mtype = msg.get_type()
        handler = self._HANDLERS.get(mtype)
        if handler is None or not self._for_us(msg):
            return []
        return handler(self, msg, float(now_s))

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
    def _ack(partner, result: int, mission_type: int):
        return mavlink.MAVLink_mission_ack_message(partner[0], partner[1], result, mission_type)

    @staticmethod
    def _request(up: _Upload):
        return mavlink.MAVLink_mission_request_int_message(
            up.partner[0], up.partner[1], up.expected_seq, up.mission_type
        )

    @staticmethod
    def _partner(msg) -> tuple[int, int]:
        return (msg.get_srcSystem(), msg.get_srcComponent())

    # -- upload -----------------------------------------------------------------------------
    def _on_count(self, msg, now_s):
        partner = self._partner(msg)
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        if mission_type not in MISSION_TYPES:
            return [self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        if self._upload is not None and self._upload.partner != partner:
            return [self._ack(partner, mavlink.MAV_MISSION_DENIED, mission_type)]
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
        if seq != up.expected_seq:
            # duplicate or out-of-order: drop it and ask again for the one we need
            up.last_activity_s = now_s
            return [self._request(up)]
        try:
            item = MissionItem.from_message(msg)
        except MissionCodecError:
            result = mavlink.MAV_MISSION_INVALID_PARAM5_X
        else:
            result = _check_item(item)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None
            self.status_texts.append(
                (mavlink.MAV_SEVERITY_WARNING, f"Mission item {seq} rejected ({result})")
            )
            return [self._ack(up.partner, result, up.mission_type)]
        up.items.append(item)
        up.last_activity_s = now_s
        up.retries = 0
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
        if up is not None and self._partner(msg) == up.partner:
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
    def _on_request_list(self, msg, now_s):
        partner = self._partner(msg)
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        if mission_type not in MISSION_TYPES:
            return [self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        count = len(self.missions[mission_type])
        return [mavlink.MAVLink_mission_count_message(partner[0], partner[1], count,
                                                      mission_type)]

    def _on_request(self, msg, now_s):
        partner = self._partner(msg)
        if self._upload is not None and self._upload.partner == partner:
            return []
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
        if mission_type not in MISSION_TYPES:
            return [self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        items = self.missions[mission_type]
        seq = int(msg.seq)
        if not 0 <= seq < len(items):
            return [self._ack(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        it = items[seq]
        return [mavlink.MAVLink_mission_item_int_message(
            partner[0], partner[1], it.seq, it.frame, it.command, it.current, it.autocontinue,
            it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, it.mission_type,
        )]

    # -- clear / set current -----------------------------------------------------------------
    def _on_clear_all(self, msg, now_s):
        partner = self._partner(msg)
        mission_type = int(getattr(msg, "mission_type", 0) or 0)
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


def _check_item(item: MissionItem) -> int:
    """MAV_MISSION_RESULT for one item on its own (whole-mission checks come later)."""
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
    if item.command <= _NAV_CMD_MAX and item.frame in (
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT
    ):
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    return mavlink.MAV_MISSION_ACCEPTED

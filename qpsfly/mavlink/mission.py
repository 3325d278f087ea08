"""Mission transfer (client side): upload, download, clear, set current.

The MAVLink mission protocol as a GCS speaks it (https://mavlink.io/en/services/mission.html):

* upload: MISSION_COUNT -> the vehicle requests each item (MISSION_REQUEST_INT, or legacy
  MISSION_REQUEST) -> we answer with MISSION_ITEM_INT -> MISSION_ACK;
* download: MISSION_REQUEST_LIST -> MISSION_COUNT -> we request items (a window of several
  outstanding requests, re-requested on timeout, accepted in any order) -> MISSION_ACK;
* clear: MISSION_CLEAR_ALL -> MISSION_ACK; set current: MISSION_SET_CURRENT -> MISSION_CURRENT.

Every step has a wall-clock timeout and a retry budget, so transfers survive a lossy link
(drops, duplicates, reordering). Failures raise :class:`MissionTransferError` carrying a
:class:`MissionResult`.

A vehicle serves one transfer at a time and answers another ground station's attempt
with MISSION_ACK MAV_MISSION_DENIED (result DENIED); :meth:`MissionClient.upload_when_free`
and :meth:`MissionClient.download_when_free` retry that a few times with a doubling
backoff.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

from qpsfly.errors import LinkError
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.protocol.mission_items import MissionCodecError, MissionItem

__all__ = [
    "BUSY_ATTEMPTS",
    "BUSY_FIRST_BACKOFF_S",
    "MissionClient",
    "MissionResult",
    "MissionTransferError",
    "TransferReport",
    "busy_backoffs",
]

MAV_MISSION_ACCEPTED = 0
MAV_MISSION_DENIED = 14

#: MAV_MISSION_RESULT code -> name (common dialect).
MAV_MISSION_RESULT_NAMES = {
    0: "ACCEPTED", 1: "ERROR", 2: "UNSUPPORTED_FRAME", 3: "UNSUPPORTED", 4: "NO_SPACE",
    5: "INVALID", 6: "INVALID_PARAM1", 7: "INVALID_PARAM2", 8: "INVALID_PARAM3",
    9: "INVALID_PARAM4", 10: "INVALID_PARAM5_X", 11: "INVALID_PARAM6_Y", 12: "INVALID_PARAM7",
    13: "INVALID_SEQUENCE", 14: "DENIED", 15: "OPERATION_CANCELLED",
}


class MissionResult(Enum):
    """Outcome of a mission transfer (after MAVSDK's Mission::Result)."""

    SUCCESS = "success"
    ERROR = "error"  # the vehicle answered with an error MISSION_ACK
    TOO_MANY_ITEMS = "too_many_items"
    INVALID_ARGUMENT = "invalid_argument"
    UNSUPPORTED = "unsupported"
    DENIED = "denied"
    TIMEOUT = "timeout"
    PROTOCOL_ERROR = "protocol_error"  # the vehicle sent something that makes no sense


class MissionTransferError(LinkError):
    """A mission transfer failed; ``result`` says how."""

    def __init__(self, message: str, result: MissionResult) -> None:
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class TransferReport:
    """What a finished transfer did."""

    result: MissionResult
    n_items: int
    elapsed_s: float
    retries: int
    items: tuple[MissionItem, ...] = ()


#: Busy-vehicle retries: attempts and the first backoff (doubled each time), wall s. The
#: waits (0.5 + 1 + 2 s) outlast a vehicle's 1.5 s stall timeout of another client.
BUSY_ATTEMPTS = 4
BUSY_FIRST_BACKOFF_S = 0.5


def busy_backoffs(attempts: int = BUSY_ATTEMPTS,
                  first_backoff_s: float = BUSY_FIRST_BACKOFF_S) -> Iterator[float]:
    """Wall seconds to wait before each retry of a DENIED transfer (attempts - 1 of them)."""
    for i in range(max(attempts, 1) - 1):
        yield first_backoff_s * 2.0 ** i


def _ack_result(code: int) -> MissionResult:
    if code == 4:
        return MissionResult.TOO_MANY_ITEMS
    if code in (2, 3):
        return MissionResult.UNSUPPORTED
    if 5 <= code <= 13:
        return MissionResult.INVALID_ARGUMENT
    if code == 14:
        return MissionResult.DENIED
    return MissionResult.ERROR


class MissionClient:
    """Mission protocol verbs over a :class:`MavlinkLink`.

    Parameters
    ----------
    link : MavlinkLink
        An open link with a known target vehicle.
    step_timeout_s : float
        Wall seconds to wait for the vehicle's next protocol message before re-sending.
    max_retries : int
        Re-sends allowed for any one step before the transfer fails with TIMEOUT. The
        default, 20 x 0.25 s = 5 s without an answer, is about the MAVLink spec's budget
        (1.5 s x 5 attempts at most) while a short timeout keeps lossy links fast.
    window : int
        Download: item requests kept outstanding at once.
    """

    def __init__(self, link: MavlinkLink, *, step_timeout_s: float = 0.25,
                 max_retries: int = 20, window: int = 8) -> None:
        self.link = link
        self.step_timeout_s = step_timeout_s
        self.max_retries = max_retries
        self.window = max(1, window)

    # -- helpers ------------------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, self.link.source_system)

    def _ours(self, msg, mission_type: int) -> bool:
        return self._for_us(msg) and getattr(msg, "mission_type", 0) == mission_type

    def _exchange(self, sub, request, answer: Callable[[Any], Any], failure: str,
                  attempts: int | None = None) -> tuple[Any, int]:
        """Send ``request`` and wait for an answer, re-sending on each step timeout.

        ``answer(msg)`` returns None for a message that is not the answer (keep waiting),
        anything else to finish, or raises. Returns (that value, re-sends used); after
        ``attempts`` sends (default ``max_retries + 1``) without an answer, raises TIMEOUT
        with ``failure`` as the message.
        """
        for attempt in range((self.max_retries + 1) if attempts is None else attempts):
            self.link.send(request)
            deadline = time.monotonic() + self.step_timeout_s
            while (left := deadline - time.monotonic()) > 0:
                msg = sub.get(left)
                if msg is None:
                    break
                value = answer(msg)
                if value is not None:
                    return value, attempt
        raise MissionTransferError(failure, MissionResult.TIMEOUT)

    def _when_free(self, transfer: Callable[[], TransferReport], what: str,
                   attempts: int, first_backoff_s: float,
                   on_busy: Callable[[str, float], None] | None) -> TransferReport:
        backoffs = busy_backoffs(attempts, first_backoff_s)
        while True:
            try:
                return transfer()
            except MissionTransferError as exc:
                if exc.result is not MissionResult.DENIED:
                    raise
                wait_s = next(backoffs, None)
                if wait_s is None:
                    raise MissionTransferError(
                        f"{exc} ({attempts} attempts: another ground station holds the "
                        f"vehicle's mission protocol)", MissionResult.DENIED) from None
                if on_busy is not None:
                    on_busy(f"{what}: {exc}", wait_s)
                time.sleep(wait_s)

    def upload_when_free(self, items: Sequence[MissionItem], *, mission_type: int = 0,
                         attempts: int = BUSY_ATTEMPTS,
                         first_backoff_s: float = BUSY_FIRST_BACKOFF_S,
                         on_busy: Callable[[str, float], None] | None = None
                         ) -> TransferReport:
        """:meth:`upload`, retried while the vehicle answers DENIED (busy with another
        ground station's transfer).

        Parameters
        ----------
        attempts : int
            Uploads tried in all.
        first_backoff_s : float
            Wall seconds before the first retry; doubled before each next one.
        on_busy : callable, optional
            ``on_busy(text, wait_s)`` before each wait (e.g. to tell the user).
        """
        return self._when_free(lambda: self.upload(items, mission_type=mission_type),
                               "upload", attempts, first_backoff_s, on_busy)

    def download_when_free(self, *, mission_type: int = 0, attempts: int = BUSY_ATTEMPTS,
                           first_backoff_s: float = BUSY_FIRST_BACKOFF_S,
                           on_busy: Callable[[str, float], None] | None = None
                           ) -> TransferReport:
        """:meth:`download`, retried like :meth:`upload_when_free`."""
        return self._when_free(lambda: self.download(mission_type=mission_type),
                               "download", attempts, first_backoff_s, on_busy)

    def _target(self) -> tuple[int, int]:
        if self.link.target_system is None:
            raise MissionTransferError("no vehicle on the link", MissionResult.TIMEOUT)
        return self.link.target_system, self.link.target_component

    # -- upload -------------------------------------------------------------------------
    def upload(self, items: Sequence[MissionItem], *, mission_type: int = 0) -> TransferReport:
        """Upload ``items`` (seq 0..n-1, item 0 = home) and wait for the vehicle's ACK."""
        items = list(items)
        for i, it in enumerate(items):
            if it.seq != i:
                raise MissionTransferError(
                    f"item {i} has seq {it.seq}: items must be numbered 0..n-1",
                    MissionResult.INVALID_ARGUMENT)
        if len(items) > 0xFFFF:
            raise MissionTransferError(f"{len(items)} items: more than MAVLink can count",
                                       MissionResult.TOO_MANY_ITEMS)
        if not items:
            return self.clear(mission_type=mission_type)
        ts, tc = self._target()
        mav = self.link.mav
        count_msg = mav.mission_count_encode(ts, tc, len(items), mission_type)
        t0 = time.monotonic()
        retries = 0
        stalls = 0  # consecutive timeouts without a useful answer
        last_sent = count_msg
        highest_requested = -1
        early_errors = 0
        with self.link.subscribe("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK") as sub:
            self.link.send(count_msg)
            while True:
                msg = sub.get(self.step_timeout_s)
                if msg is None:
                    retries += 1
                    stalls += 1
                    if highest_requested == len(items) - 1 and stalls >= 3:
                        # the final ACK may have been lost: a vehicle that committed the
                        # mission ignores a repeated last item, so ask it what it holds
                        report = self._verify_upload(items, mission_type, sub)
                        if report is not None:
                            return TransferReport(MissionResult.SUCCESS, len(items),
                                                  time.monotonic() - t0, retries + report,
                                                  tuple(items))
                    if stalls > self.max_retries:
                        raise MissionTransferError(
                            f"upload of {len(items)} items timed out "
                            f"(highest item requested: {highest_requested})",
                            MissionResult.TIMEOUT)
                    self.link.send(last_sent)
                    continue
                if not self._ours(msg, mission_type):
                    continue
                if msg.get_type() == "MISSION_ACK":
                    if msg.type == MAV_MISSION_ACCEPTED:
                        if highest_requested == len(items) - 1:
                            return TransferReport(MissionResult.SUCCESS, len(items),
                                                  time.monotonic() - t0, retries,
                                                  tuple(items))
                        continue  # stale ACK (duplicated from an earlier exchange)
                    if (highest_requested < 0 and early_errors == 0
                            and msg.type != MAV_MISSION_DENIED):
                        # may be stale (from an earlier exchange): believe it when repeated;
                        # DENIED (busy with another client) is believed at once, so the
                        # caller can report it and back off (a stale one costs one retry)
                        early_errors += 1
                        continue
                    name = MAV_MISSION_RESULT_NAMES.get(msg.type, str(msg.type))
                    raise MissionTransferError(
                        f"vehicle refused the mission upload: MAV_MISSION_{name}",
                        _ack_result(msg.type))
                seq = int(msg.seq)
                if not 0 <= seq < len(items):
                    continue  # out-of-range request: ignore, the vehicle will re-request
                stalls = 0
                highest_requested = max(highest_requested, seq)
                last_sent = items[seq].to_message(mav, ts, tc)
                self.link.send(last_sent)

    def _verify_upload(self, items, mission_type, sub) -> int | None:
        """Download and compare after a lost final ACK; retries used, or None if different."""
        try:
            got = self.download(mission_type=mission_type)
        except MissionTransferError:
            return None
        finally:
            sub.drain()
        return got.retries if list(got.items) == list(items) else None

    # -- download -----------------------------------------------------------------------
    def download(self, *, mission_type: int = 0) -> TransferReport:
        """Download the vehicle's mission (items in seq order, item 0 = home)."""
        ts, tc = self._target()
        mav = self.link.mav
        t0 = time.monotonic()
        with self.link.subscribe("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
                                 "MISSION_ACK") as sub:
            def count_of(msg):
                if not self._ours(msg, mission_type):
                    return None
                if msg.get_type() == "MISSION_COUNT":
                    return int(msg.count)
                if msg.get_type() == "MISSION_ACK" and msg.type in (14, 15):
                    # DENIED (busy with another client) or CANCELLED: say so, do not wait
                    name = MAV_MISSION_RESULT_NAMES[msg.type]
                    raise MissionTransferError(
                        f"vehicle refused the mission download: MAV_MISSION_{name}",
                        _ack_result(msg.type))
                return None

            count, retries = self._exchange(
                sub, mav.mission_request_list_encode(ts, tc, mission_type), count_of,
                "download: no MISSION_COUNT from the vehicle")
            received: dict[int, MissionItem] = {}
            stalls = 0
            while len(received) < count:
                missing = [s for s in range(count) if s not in received][: self.window]
                for seq in missing:
                    self.link.send(mav.mission_request_int_encode(ts, tc, seq, mission_type))
                deadline = time.monotonic() + self.step_timeout_s
                progressed = False
                while time.monotonic() < deadline and len(received) < count:
                    msg = sub.get(max(0.0, deadline - time.monotonic()))
                    if msg is None:
                        break
                    mtype = msg.get_type()
                    if not self._ours(msg, mission_type):
                        continue
                    if mtype == "MISSION_ACK" and msg.type != MAV_MISSION_ACCEPTED:
                        name = MAV_MISSION_RESULT_NAMES.get(msg.type, str(msg.type))
                        raise MissionTransferError(
                            f"vehicle aborted the download: MAV_MISSION_{name}",
                            _ack_result(msg.type))
                    if mtype not in ("MISSION_ITEM_INT", "MISSION_ITEM"):
                        continue
                    if not 0 <= msg.seq < count or msg.seq in received:
                        continue
                    try:
                        received[msg.seq] = MissionItem.from_message(msg)
                    except MissionCodecError as exc:
                        raise MissionTransferError(f"download: {exc}",
                                                   MissionResult.PROTOCOL_ERROR) from None
                    progressed = True
                    if msg.seq in missing and all(s in received for s in missing):
                        break  # whole window in: ask for the next one at once
                if progressed:
                    stalls = 0
                else:
                    stalls += 1
                    retries += 1
                    # a vehicle busy with a (stale, duplicated) upload may not answer for a
                    # few seconds: allow twice the usual budget
                    if stalls > 2 * self.max_retries:
                        raise MissionTransferError(
                            f"download timed out with {len(received)}/{count} items",
                            MissionResult.TIMEOUT)
            self.link.send(mav.mission_ack_encode(ts, tc, MAV_MISSION_ACCEPTED, mission_type))
        items = tuple(received[s] for s in range(count))
        return TransferReport(MissionResult.SUCCESS, count, time.monotonic() - t0, retries, items)

    # -- clear / set current ------------------------------------------------------------
    def clear(self, *, mission_type: int = 0) -> TransferReport:
        """Delete the vehicle's mission (MISSION_CLEAR_ALL -> MISSION_ACK)."""
        ts, tc = self._target()
        t0 = time.monotonic()

        def ack(msg):
            if not self._ours(msg, mission_type):
                return None
            if msg.type == MAV_MISSION_ACCEPTED:
                return True
            name = MAV_MISSION_RESULT_NAMES.get(msg.type, str(msg.type))
            raise MissionTransferError(f"vehicle refused to clear: MAV_MISSION_{name}",
                                       _ack_result(msg.type))

        with self.link.subscribe("MISSION_ACK") as sub:
            _, attempts = self._exchange(
                sub, self.link.mav.mission_clear_all_encode(ts, tc, mission_type), ack,
                "clear: no MISSION_ACK from the vehicle")
        return TransferReport(MissionResult.SUCCESS, 0, time.monotonic() - t0, attempts)

    def set_current(self, seq: int) -> TransferReport:
        """Make ``seq`` the current mission item; confirmed by MISSION_CURRENT."""
        ts, tc = self._target()
        if not 0 <= seq <= 0xFFFF:
            raise MissionTransferError(f"seq {seq} outside 0..65535",
                                       MissionResult.INVALID_ARGUMENT)
        t0 = time.monotonic()
        with self.link.subscribe("MISSION_CURRENT", "STATUSTEXT") as sub:
            _, attempts = self._exchange(
                sub, self.link.mav.mission_set_current_encode(ts, tc, seq),
                lambda msg: True if (msg.get_type() == "MISSION_CURRENT"
                                     and msg.seq == seq) else None,
                f"set current {seq}: the vehicle did not switch")
        return TransferReport(MissionResult.SUCCESS, 0, time.monotonic() - t0, attempts)

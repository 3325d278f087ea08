"""The vehicle's MAVLink 2 UDP endpoint: the only place on the vehicle side with sockets.

One non-blocking UDP socket (ephemeral port on ``bind_host``). Every packet goes to the
configured outputs and to every address that has sent us a valid MAVLink message (so a
ground station that replies from anywhere is heard back, like ArduPilot's SITL); the
frames of one burst (the telemetry due at once) share datagrams of up to 1472 bytes. Each
source address gets its own parser, so interleaved datagrams from two clients never mix
in one parse buffer. Hostile input -- random bytes, truncated frames, bad CRCs -- is
dropped by the parser (robust parsing) and never raises out of :meth:`receive`.

Signing: with a key, outgoing packets are signed (link id 0, timestamps in 10 us since
2015-01-01 per the MAVLink 2 spec). Incoming packets are accepted signed or not; each
message's ``_signed`` attribute says whether its signature verified under
:class:`SignatureCheck`: one replay window per (link id, sysid, compid) stream, shared by
every source address, so a captured packet replayed from another port is as stale as from
the first. The vehicle decides what an unsigned message may do; the endpoint itself only
remembers the address of a sender whose packet verified (an unsigned flood cannot push a
ground station out of the peer table), and still answers any sender's requests directly.

Routing: every parsed message carries its source address (:mod:`sim.routing`); a reply
stamped with an address goes to that address alone.
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import select
import socket
import time
from collections import OrderedDict

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.config import SitlError
from sim.routing import destination, stamp_source

__all__ = ["MavlinkEndpoint", "SignatureCheck", "signing_timestamp"]

_EPOCH_2015 = 1420070400.0
_MAX_DATAGRAM = 65535
#: The most bytes of frames one outgoing datagram carries: an Ethernet MTU of 1500 less
#: the IPv4 (20) and UDP (8) headers, so a datagram is never fragmented on a real network.
COALESCED_DATAGRAM_BYTES = 1472


def signing_timestamp(unix_s: float | None = None) -> int:
    """MAVLink 2 signing timestamp: units of 10 us since 2015-01-01 00:00 UTC."""
    now = time.time() if unix_s is None else unix_s
    return int((now - _EPOCH_2015) * 100_000)


class SignatureCheck:
    """Verifies incoming MAVLink 2 signatures, with replay protection per stream.

    A stream is one (link id, system id, component id); its timestamps must increase
    strictly, whatever address the packets come from (MAVLink signing spec). A stream
    not seen before is accepted when its timestamp is at most one minute behind the local
    signing clock. The state changes only for packets whose signature is valid, so a
    forged packet cannot move a stream's timestamp (pymavlink's own check records the
    timestamp before it checks the signature).

    Parameters
    ----------
    key : bytes
        The 32-byte secret key.
    """

    #: How far behind the local clock a new stream may start, in 10 us units (60 s).
    NEW_STREAM_WINDOW = 6_000_000
    _SIGNED_FLAG = 0x01
    _HEADER_LEN = 10
    _SIGNATURE_LEN = 13

    def __init__(self, key: bytes):
        self.key = bytes(key)
        self.streams: dict[tuple[int, int, int], int] = {}
        self.newest = 0  # the newest accepted timestamp (10 us units)

    def verify(self, frame: bytes, now: int) -> tuple[bool, int | None]:
        """(signature valid and fresh, link id) for one whole MAVLink 2 frame.

        ``now`` is the local signing clock, in 10 us units since 2015-01-01.
        """
        frame = bytes(frame)
        if (len(frame) < self._HEADER_LEN + 2 + self._SIGNATURE_LEN or frame[0] != 0xFD
                or not frame[2] & self._SIGNED_FLAG):
            return False, None
        digest = hashlib.sha256(self.key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, frame[-6:]):
            return False, None
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self.streams.get(stream)
        if last is not None:
            if timestamp <= last:
                return False, link_id  # a replay, or a reordered duplicate
        elif timestamp + self.NEW_STREAM_WINDOW < max(int(now), self.newest):
            return False, link_id
        self.streams[stream] = timestamp
        self.newest = max(self.newest, timestamp)
        return True, link_id


def _drop_partial_frame(parser: mavlink.MAVLink) -> None:
    """Empty a pymavlink parser's buffer as a new parser has it (its ``__init__`` state)."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False


class MavlinkEndpoint:
    """UDP socket + MAVLink 2 framing for one vehicle.

    Parameters
    ----------
    sysid, compid : int
        Source ids of everything sent.
    outputs : sequence of (host, port)
        Fixed destinations.
    signing_key : bytes, optional
        32-byte secret key.
    bind_host : str
        Local address to bind (port is ephemeral).
    max_peers : int
        Most remembered reply addresses (least recently heard dropped first).
    """

    def __init__(self, sysid: int, compid: int, outputs, *, signing_key: bytes | None = None,
                 bind_host: str = "0.0.0.0", max_peers: int = 16):
        self._outputs = []
        for host, port in outputs:
            try:
                infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
            except socket.gaierror as exc:
                raise SitlError(f"--out udp:{host}:{port}: cannot resolve ({exc})") from None
            self._outputs.append(infos[0][4][:2])
        self.signing_key = signing_key
        self.signatures = SignatureCheck(signing_key) if signing_key is not None else None
        self.max_peers = int(max_peers)
        self._peers: OrderedDict[tuple[str, int], None] = OrderedDict()
        self._parsers: OrderedDict[tuple[str, int], mavlink.MAVLink] = OrderedDict()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((bind_host, 0))
        except OSError as exc:
            self.sock.close()
            raise SitlError(f"cannot bind UDP socket on {bind_host}: {exc}") from None
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=int(sysid), srcComponent=int(compid))
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = signing_timestamp()
            self.mav.signing.sign_outgoing = True
        self.packets_in = 0
        self.packets_out = 0  # MAVLink frames sent
        self.datagrams_out = 0  # datagrams built (each sent to every receiver it is for)
        self.bad_packets = 0

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the socket is bound to."""
        return self.sock.getsockname()[:2]

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    # -- receive ----------------------------------------------------------------------------
    def _parser(self, addr) -> mavlink.MAVLink:
        parser = self._parsers.get(addr)
        if parser is None:
            # no key in the parser: signatures are checked by self.signatures, whose
            # replay state is one for all addresses
            parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
            parser.robust_parsing = True
            self._parsers[addr] = parser
            while len(self._parsers) > 4 * self.max_peers:
                self._parsers.popitem(last=False)
        return parser

    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is readable or ``timeout_s`` passes."""
        try:
            readable, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        except (OSError, ValueError):
            return False
        return bool(readable)

    def receive(self, max_datagrams: int = 256) -> list:
        """All valid messages from the datagrams waiting now (non-blocking)."""
        out = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(_MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET, errno.EHOSTUNREACH):
                    continue  # ICMP from a departed peer: not our problem
                break
            addr = addr[:2]
            parser = self._parser(addr)
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - hostile bytes must never take the vehicle down
                self.bad_packets += 1
                self._parsers.pop(addr, None)
                continue
            if parser.buf_len():
                # UDP carries each frame in one datagram: bytes left over are a frame cut
                # short, and kept they would swallow the start of the peer's next datagram
                self.bad_packets += 1
                _drop_partial_frame(parser)
            valid = [m for m in msgs if m.get_type() != "BAD_DATA"]
            self.bad_packets += len(msgs) - len(valid)
            if not valid:
                continue
            trusted = self.signatures is None
            for m in valid:
                stamp_source(m, addr)
                if self.signatures is not None:
                    ok, link_id = self.signatures.verify(m.get_msgbuf(), signing_timestamp())
                    m._signed, m._link_id = ok, (link_id if ok else None)
                    trusted = trusted or ok
            self.packets_in += len(valid)
            if trusted:
                self._remember(addr)
            out.extend(valid)
        return out

    def _remember(self, addr) -> None:
        if addr in self._outputs:
            return
        self._peers[addr] = None
        self._peers.move_to_end(addr)
        while len(self._peers) > self.max_peers:
            self._peers.popitem(last=False)

    # -- send -------------------------------------------------------------------------------
    def send(self, msg) -> bytes:
        """Pack ``msg`` (seq, signature) and send it to every output and peer, or only to
        the address it is a reply for (:func:`sim.routing.reply_to`)."""
        return self.send_many([msg])[0]

    def send_many(self, msgs) -> list[bytes]:
        """:meth:`send` each of ``msgs``, in order; returns their frames.

        Consecutive frames for the same destinations share a datagram of at most
        :data:`COALESCED_DATAGRAM_BYTES`, as ArduPilot's UDP links send what their buffer
        holds: a burst of telemetry is one ``sendto`` per receiver instead of one per
        message. Every MAVLink parser reads a datagram as a byte stream of whole frames.
        """
        frames = []
        group: list[bytes] = []
        group_dest = None
        size = 0
        for msg in msgs:
            buf = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
            frames.append(buf)
            dest = destination(msg)
            if group and (dest != group_dest or size + len(buf) > COALESCED_DATAGRAM_BYTES):
                self._sendto(b"".join(group), group_dest)
                group, size = [], 0
            group.append(buf)
            group_dest = dest
            size += len(buf)
        if group:
            self._sendto(b"".join(group), group_dest)
        self.packets_out += len(frames)
        return frames

    def _sendto(self, datagram: bytes, dest) -> None:
        for addr in ([dest] if dest is not None else self._outputs + list(self._peers)):
            try:
                self.sock.sendto(datagram, addr)
            except BlockingIOError:
                pass  # loopback buffer full: UDP may drop, so may we
            except OSError:
                pass  # nobody listening on that output yet
        self.datagrams_out += 1

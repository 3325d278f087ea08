"""The vehicle's MAVLink 2 UDP endpoint: the only place on the vehicle side with sockets.

One non-blocking UDP socket (ephemeral port on ``bind_host``). Every packet goes to the
configured outputs and to every address that has sent us a valid MAVLink message (so a
ground station that replies from anywhere is heard back, like ArduPilot's SITL). Each
source address gets its own parser, so interleaved datagrams from two clients never mix
in one parse buffer. Hostile input -- random bytes, truncated frames, bad CRCs -- is
dropped by the parser (robust parsing) and never raises out of :meth:`receive`.

Signing: with a key, outgoing packets are signed (link id 0, timestamps in 10 us since
2015-01-01 per the MAVLink 2 spec). Incoming packets are accepted signed or not, and each
message's ``_signed`` attribute says whether its signature verified; the vehicle decides
what an unsigned message may do.
"""

from __future__ import annotations

import errno
import select
import socket
import time
from collections import OrderedDict

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.config import SitlError

__all__ = ["MavlinkEndpoint", "signing_timestamp"]

_EPOCH_2015 = 1420070400.0
_MAX_DATAGRAM = 65535


def signing_timestamp(unix_s: float | None = None) -> int:
    """MAVLink 2 signing timestamp: units of 10 us since 2015-01-01 00:00 UTC."""
    now = time.time() if unix_s is None else unix_s
    return int((now - _EPOCH_2015) * 100_000)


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
        self.packets_out = 0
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
            parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
            parser.robust_parsing = True
            if self.signing_key is not None:
                parser.signing.secret_key = self.signing_key
                parser.signing.timestamp = signing_timestamp()
                # accept everything at the framing level; the vehicle checks msg._signed
                parser.signing.allow_unsigned_callback = lambda _mav, _msg_id: True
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
            valid = [m for m in msgs if m.get_type() != "BAD_DATA"]
            self.bad_packets += len(msgs) - len(valid)
            if valid:
                self.packets_in += len(valid)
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
        """Pack ``msg`` (seq, signature) and send it to every output and peer."""
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        for addr in self._outputs + list(self._peers):
            try:
                self.sock.sendto(buf, addr)
            except BlockingIOError:
                pass  # loopback buffer full: UDP may drop, so may we
            except OSError:
                pass  # nobody listening on that output yet
        self.packets_out += 1
        return buf

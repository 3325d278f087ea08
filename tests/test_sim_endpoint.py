"""sim.endpoint: signature checks shared by every address, routing of replies (real UDP on
127.0.0.1, no vehicle behind the endpoint)."""

from __future__ import annotations

import hashlib
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.endpoint import MavlinkEndpoint, SignatureCheck, signing_timestamp
from sim.routing import reply_to, source_address

KEY = hashlib.sha256(b"qpsfly test key").digest()
ARM = mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)


def _signer(key: bytes = KEY, link_id: int = 1, sysid: int = 255, timestamp=None):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=190)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = signing_timestamp() if timestamp is None else timestamp
    return mav


def test_signature_check_streams_replays_and_forgeries():
    check = SignatureCheck(KEY)
    now = signing_timestamp()
    mav = _signer(timestamp=now)
    first, second = bytes(ARM.pack(mav)), bytes(ARM.pack(mav))
    assert check.verify(first, now) == (True, 1)
    assert check.verify(first, now)[0] is False  # the same timestamp again: a replay
    assert check.verify(second, now) == (True, 1)  # strictly newer
    # another link id is another stream, with its own timestamps
    assert check.verify(bytes(ARM.pack(_signer(link_id=2, timestamp=now))), now)[0]
    # a forged signature with a far-future timestamp must not poison the stream
    forged = bytearray(ARM.pack(_signer(key=hashlib.sha256(b"wrong").digest(),
                                        timestamp=now + 10**9)))
    assert check.verify(bytes(forged), now) == (False, None)
    assert check.verify(bytes(ARM.pack(mav)), now)[0]
    # a new stream more than a minute old is refused; unsigned frames are not signed
    old = _signer(sysid=7, timestamp=now - SignatureCheck.NEW_STREAM_WINDOW - 100)
    assert check.verify(bytes(ARM.pack(old)), now)[0] is False
    plain = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    assert check.verify(bytes(ARM.pack(plain)), now) == (False, None)


def _receive_all(endpoint: MavlinkEndpoint, n: int, timeout_s: float = 5.0) -> list:
    got: list = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        endpoint.wait(0.05)
        got += endpoint.receive()
    return got


def test_a_packet_replayed_from_another_port_is_not_signed():
    endpoint = MavlinkEndpoint(1, 1, [], signing_key=KEY, bind_host="127.0.0.1")
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
            s.settimeout(2.0)
        frame = bytes(ARM.pack(_signer()))
        socks[0].sendto(frame, endpoint.address)
        (m,) = _receive_all(endpoint, 1)
        assert m._signed and source_address(m) == socks[0].getsockname()
        socks[1].sendto(frame, endpoint.address)  # the captured packet, another port
        (m,) = _receive_all(endpoint, 1)
        assert not m._signed and source_address(m) == socks[1].getsockname()
        # a broadcast reaches the signed sender only: the replayer is no peer ...
        endpoint.send(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3))
        assert socks[0].recv(65535)
        socks[1].settimeout(0.3)
        try:
            socks[1].recv(65535)
            raise AssertionError("an unsigned sender was remembered as a peer")
        except TimeoutError:
            pass
        # ... but a reply addressed to it gets there, and only there
        endpoint.send(reply_to(mavlink.MAVLink_command_ack_message(400, 2, 0, 0, 255, 190),
                               socks[1].getsockname()))
        socks[1].settimeout(2.0)
        (ack,) = mavlink.MAVLink(None).parse_buffer(socks[1].recv(65535))
        assert (ack.get_type(), ack.result) == ("COMMAND_ACK", 2)
        socks[0].settimeout(0.3)
        try:
            socks[0].recv(65535)
            raise AssertionError("a reply for one address went to another")
        except TimeoutError:
            pass
    finally:
        for s in socks:
            s.close()
        endpoint.close()


def test_a_datagram_cut_short_does_not_swallow_the_next_one():
    """A datagram ending in a truncated frame (0xFD and a header promising 200 bytes): UDP
    carries each MAVLink frame in one datagram, so the next datagram starts afresh and its
    command is received, the first time."""
    endpoint = MavlinkEndpoint(1, 1, [], bind_host="127.0.0.1")
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        frame = bytes(ARM.pack(mav))
        truncated = bytes([0xFD, 200, 0, 0, 0, 255, 190, 76, 0, 0]) + bytes(20)
        for data in (truncated, frame, frame[:7], frame):
            gcs.sendto(data, endpoint.address)
        got = _receive_all(endpoint, 2, timeout_s=2.0)
    finally:
        gcs.close()
        endpoint.close()
    assert [m.get_type() for m in got] == ["COMMAND_LONG", "COMMAND_LONG"]


def test_a_burst_shares_datagrams_in_order_split_by_destination_and_size():
    from sim.endpoint import COALESCED_DATAGRAM_BYTES

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    endpoint = MavlinkEndpoint(1, 1, [rx.getsockname()], bind_host="127.0.0.1")
    try:
        attitude = [mavlink.MAVLink_attitude_message(i, 0.1 * i, 0.0, 0.0, 0.0, 0.0, 0.0)
                    for i in range(60)]
        ack = reply_to(mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190),
                       rx.getsockname())
        burst = [*attitude[:3], ack, *attitude[3:]]
        frames = endpoint.send_many(burst)
        assert len(frames) == len(burst) == endpoint.packets_out
        datagrams = []
        rx.settimeout(0.3)
        try:
            while True:
                datagrams.append(rx.recv(65535))
        except TimeoutError:
            pass
        # three broadcast frames, the reply alone (another destination), then the other 57
        # frames in as few datagrams as fit the size
        assert datagrams[0] == b"".join(frames[:3])
        assert datagrams[1] == frames[3]
        assert all(len(d) <= COALESCED_DATAGRAM_BYTES for d in datagrams)
        rest = sum(len(f) for f in frames[4:])
        assert len(datagrams) == 2 + -(-rest // (COALESCED_DATAGRAM_BYTES // len(frames[4])
                                                  * len(frames[4])))
        assert b"".join(datagrams) == b"".join(frames)
        parsed = [m for d in datagrams for m in mavlink.MAVLink(None).parse_buffer(d)]
        assert [m.get_type() for m in parsed] == [m.get_type() for m in burst]
        assert [m.time_boot_ms for m in parsed if m.get_type() == "ATTITUDE"] == list(range(60))
        # the sequence numbers run on across datagrams
        assert [m.get_seq() for m in parsed] == list(range(len(burst)))
    finally:
        rx.close()
        endpoint.close()

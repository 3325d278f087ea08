"""A raw pymavlink ground station over a real UDP socket, for the SITL tests (no tests here).

The client binds 127.0.0.1:PORT (the vehicle's ``--out``), learns the vehicle's address
from its first packet and replies there, like ``udpin:`` in pymavlink/MAVProxy.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

REPO = Path(__file__).resolve().parents[1]
#: Wall seconds a sim-time wait may take before it counts as a hang (a guard, not a bound).
WALL_HANG_GUARD_S = 120.0


def free_udp_port() -> int:
    """A UDP port nobody is bound to right now (bind port 0 and release it)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class RawGcs:
    """A minimal ground station: one UDP socket, pymavlink framing, optional signing."""

    def __init__(self, port: int, *, sysid: int = 255, compid: int = 190,
                 target_system: int = 1, signing_key: bytes | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 1
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            self.mav.signing.allow_unsigned_callback = lambda _m, _i: True
        self.target_system = target_system
        self.vehicle_addr = None
        self.received: list = []
        self._unread: list = []  # parsed from the last datagram, not yet looked at
        self.vehicle_ms: int | None = None  # newest time_boot_ms the vehicle reported
        self._hb_stop = threading.Event()
        self._hb_thread = None
        self._lock = threading.Lock()

    def close(self) -> None:
        self.stop_heartbeats()
        self.sock.close()

    # -- raw I/O ----------------------------------------------------------------------------
    def send(self, msg) -> None:
        with self._lock:
            buf = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
        self.send_bytes(buf)

    def send_bytes(self, data: bytes) -> None:
        if self.vehicle_addr is None:
            self.wait_heartbeat()
        self.sock.sendto(data, self.vehicle_addr)

    def poll(self) -> list:
        out, self._unread = self._unread, []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                break
            self.vehicle_addr = addr
            msgs = self.mav.parse_buffer(data) or []
            out.extend(m for m in msgs if m.get_type() != "BAD_DATA")
            self.sock.settimeout(0.0)
        self.sock.settimeout(0.05)
        self.received.extend(out)
        for m in out:
            self._clock(m)
        return out

    def recv(self, types, timeout: float = 5.0, cond=None):
        """The next message of one of ``types`` (str or set) satisfying ``cond``."""
        if isinstance(types, str):
            types = {types}
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (m := self._first(self.poll_one_batch(), types, cond)) is not None:
                return m
        return None

    def _first(self, batch: list, types, cond):
        """The first message of ``batch`` of ``types`` satisfying ``cond``; the messages after
        it stay unread for the next call (a datagram may carry several)."""
        for i, m in enumerate(batch):
            if m.get_type() in types and (cond is None or cond(m)):
                self._unread = batch[i + 1:]
                return m
        return None

    def poll_one_batch(self):
        """The messages not looked at yet: those left of the last datagram, else the next
        datagram's (empty after 50 ms without one)."""
        if self._unread:
            batch, self._unread = self._unread, []
            return batch
        try:
            data, addr = self.sock.recvfrom(65535)
        except (TimeoutError, BlockingIOError):
            return []
        self.vehicle_addr = addr
        msgs = [m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
        self.received.extend(msgs)
        for m in msgs:
            self._clock(m)
        return msgs

    def _clock(self, m) -> None:
        t = getattr(m, "time_boot_ms", None)
        if t is not None and m.get_srcSystem() == self.target_system:
            self.vehicle_ms = t if self.vehicle_ms is None else max(self.vehicle_ms, t)

    def recv_sim(self, types, sim_s: float, cond=None,
                 wall_guard_s: float = WALL_HANG_GUARD_S):
        """The next message of ``types`` satisfying ``cond`` within ``sim_s`` seconds of the
        vehicle's clock (its reported time_boot_ms, as ArduPilot's autotest counts), or None.

        The wall-clock guard only stops a hung vehicle: a loaded host slows the vehicle's
        clock and this wait alike. For messages of the sim-time streams and event-driven ones
        (STATUSTEXT, MISSION_CURRENT on change); HEARTBEAT is a wall-clock stream, and at
        ``--speedup max`` at most one or two arrive in any span of sim time a flight takes,
        so waits for it stay in wall time. Note the wall cap on each stream thins a sim-time
        stream at a large speed-up (one message per 20 ms of wall time), so give ``sim_s``
        room for that granularity.
        """
        if isinstance(types, str):
            types = {types}
        start_ms = self.vehicle_ms
        wall_end = time.monotonic() + wall_guard_s
        while time.monotonic() < wall_end:
            if (m := self._first(self.poll_one_batch(), types, cond)) is not None:
                return m
            if start_ms is None:
                start_ms = self.vehicle_ms
            elif self.vehicle_ms - start_ms > sim_s * 1000.0:
                return None
        raise AssertionError(f"vehicle clock hung waiting for {sorted(types)}")

    def wait_vehicle_time(self, until_ms: int, wall_guard_s: float = WALL_HANG_GUARD_S) -> list:
        """Collect messages until the vehicle reports time_boot_ms >= ``until_ms``."""
        out = []
        wall_end = time.monotonic() + wall_guard_s
        while self.vehicle_ms is None or self.vehicle_ms < until_ms:
            if time.monotonic() > wall_end:
                raise AssertionError(f"vehicle clock hung before {until_ms} ms")
            out.extend(self.poll_one_batch())
        return out

    def collect(self, seconds: float) -> list:
        end = time.monotonic() + seconds
        out = []
        while time.monotonic() < end:
            out.extend(self.poll_one_batch())
        return out

    def wait_heartbeat(self, timeout: float = 15.0):
        m = self.recv("HEARTBEAT", timeout, lambda m: m.get_srcSystem() == self.target_system)
        if m is None:
            raise AssertionError("no HEARTBEAT from the vehicle")
        return m

    # -- heartbeats ---------------------------------------------------------------------------
    def start_heartbeats(self, hz: float = 2.0) -> None:
        def loop():
            while not self._hb_stop.wait(1.0 / hz):
                try:
                    self.send(mavlink.MAVLink_heartbeat_message(
                        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
                except OSError:
                    return

        self._hb_stop.clear()
        self._hb_thread = threading.Thread(target=loop, daemon=True)
        self._hb_thread.start()

    def stop_heartbeats(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2)
            self._hb_thread = None

    # -- commands ---------------------------------------------------------------------------
    def command(self, cmd: int, *params: float, timeout: float = 3.0, retries: int = 3):
        p = list(params) + [0.0] * (7 - len(params))
        for _ in range(retries):
            self.send(mavlink.MAVLink_command_long_message(
                self.target_system, 1, cmd, 0, *p))
            ack = self.recv("COMMAND_ACK", timeout, lambda m: m.command == cmd)
            if ack is not None:
                return ack
        return None

    def set_mode(self, mode: int):
        return self.command(mavlink.MAV_CMD_DO_SET_MODE,
                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def arm(self, arm: bool = True):
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    # -- mission ----------------------------------------------------------------------------
    def upload(self, items, *, float_items: bool = False, timeout: float = 10.0):
        """Upload MissionItems; returns the final MISSION_ACK type (or None)."""
        ts = self.target_system
        self.send(mavlink.MAVLink_mission_count_message(ts, 1, len(items), 0))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.recv({"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"}, 1.0)
            if m is None:
                continue
            if m.get_type() == "MISSION_ACK":
                return m.type
            it = items[m.seq]
            if float_items:
                self.send(mavlink.MAVLink_mission_item_message(
                    ts, 1, it.seq, it.frame, it.command, it.current, it.autocontinue,
                    it.param1, it.param2, it.param3, it.param4,
                    it.x / 1e7 if it.is_global else float(it.x),
                    it.y / 1e7 if it.is_global else float(it.y), it.z, it.mission_type))
            else:
                self.send(it.to_message(self.mav, ts, 1))
        return None

    def download(self, *, batch: int = 1, reverse: bool = False, timeout: float = 10.0):
        """Download the mission as MissionItems, requesting ``batch`` at once."""
        from qpsfly.protocol.mission_items import MissionItem

        ts = self.target_system
        self.send(mavlink.MAVLink_mission_request_list_message(ts, 1, 0))
        cnt = self.recv("MISSION_COUNT", 3.0)
        assert cnt is not None, "no MISSION_COUNT"
        n = cnt.count
        got: dict[int, MissionItem] = {}
        deadline = time.monotonic() + timeout
        while len(got) < n and time.monotonic() < deadline:
            missing = [s for s in range(n) if s not in got][:batch]
            if reverse:
                missing = missing[::-1]
            for s in missing:
                self.send(mavlink.MAVLink_mission_request_int_message(ts, 1, s, 0))
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end and not all(s in got for s in missing):
                m = self.recv("MISSION_ITEM_INT", 0.3)
                if m is not None:
                    got[m.seq] = MissionItem.from_message(m)
        self.send(mavlink.MAVLink_mission_ack_message(ts, 1, 0, 0))
        return [got[s] for s in sorted(got)], n


def start_sitl_process(out_port: int, *args: str, env_extra: dict | None = None):
    """``python -m qpsfly sitl --out udp:127.0.0.1:PORT ARGS`` as a child process."""
    env = dict(os.environ)
    env.update(env_extra or {})
    return subprocess.Popen(
        [sys.executable, "-m", "qpsfly", "sitl", "--out", f"udp:127.0.0.1:{out_port}", *args],
        cwd=str(REPO), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def stop_process(proc, timeout: float = 10.0, sig: int | None = None):
    """SIGTERM (or ``sig``), wait; returns (returncode, stderr)."""
    if proc.poll() is None:
        if sig is None:
            proc.terminate()
        else:
            proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err

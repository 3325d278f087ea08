"""Shared helpers for the ground-link tests (no tests here).

* :func:`free_udp_port` -- a port nobody listens on (bind to 0, read it back).
* :class:`SitlProcess` -- ``python -m qpsfly sitl ...`` as a real subprocess on its own port
  and sysid, stopped (SIGTERM, then SIGKILL) on exit.
* :class:`LossyRelay` -- a UDP relay between a client and a vehicle that drops, duplicates
  and reorders datagrams with a seeded RNG (selectors, one thread).
* :func:`short_plan` -- a 3-waypoint plan starting at the SITL's default home.
"""

from __future__ import annotations

import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

import qpsfly.mavlink  # noqa: F401  (MAVLink 2 before pymavlink.mavutil)
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan

REPO = Path(__file__).resolve().parents[1]
#: The SITL's home without --mission/--home (sim.config.DEFAULT_HOME, the paper's start).
SITL_HOME = GeoPoint(32.2318344, -110.9543101, 753.0)
#: The paper's UTM origin.
PAPER_ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def short_plan(origin: GeoPoint = SITL_HOME, legs=((6.0, 0.0, 2.0, 5.0), (0.0, 6.0, 0.0, 4.5))
               ) -> Plan:
    """Waypoints from the SITL home by ENU offsets (dx, dy, dz, T) per leg."""
    frame = LocalFrame(origin)
    p = [frame.to_enu(SITL_HOME)]
    t = [0.0]
    for dx, dy, dz, dur in legs:
        p.append(p[-1] + np.array([dx, dy, dz]))
        t.append(t[-1] + dur)
    return Plan(origin=origin, positions_enu=np.array(p), arrival_times_s=np.array(t))


class SitlProcess:
    """The SITL vehicle as a subprocess sending to 127.0.0.1:``port``.

    Extra outputs (``extra_ports``) get the same telemetry (for second listeners).
    """

    def __init__(self, port: int, sysid: int, *, speedup: str = "max",
                 extra_ports: tuple[int, ...] = (), args: tuple[str, ...] = (),
                 log_path: Path | None = None) -> None:
        self.port = port
        self.sysid = sysid
        cmd = [sys.executable, "-m", "qpsfly", "sitl", "--out", f"udp:127.0.0.1:{port}",
               "--sysid", str(sysid), "--speedup", speedup]
        for extra in extra_ports:
            cmd += ["--out", f"udp:127.0.0.1:{extra}"]
        if log_path is not None:
            cmd += ["--log", str(log_path)]
        cmd += list(args)
        self.cmd = cmd
        self.proc: subprocess.Popen | None = None

    def start(self) -> SitlProcess:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(self.cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        return self

    def stop(self, timeout_s: float = 10.0) -> tuple[int | None, str]:
        """SIGTERM (the SITL finishes its log), then SIGKILL; returns (rc, stderr)."""
        if self.proc is None:
            return None, ""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        _, err = self.proc.communicate(timeout=5)
        return self.proc.returncode, err

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __enter__(self) -> SitlProcess:  # noqa: PYI034
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class LossyRelay:
    """UDP relay: vehicle <-> 127.0.0.1:``vehicle_side_port`` | ephemeral -> client port.

    The vehicle is started with ``--out udp:127.0.0.1:<vehicle_side_port>``; the client
    listens on ``udpin:127.0.0.1:<client_port>`` and replies to the relay's client-side
    socket. Each datagram, either way, is dropped with ``drop``, else sent twice with
    ``duplicate``, and held back (released after the next datagram or ``max_delay_s``) with
    ``reorder``. ``seed`` makes the sequence of decisions reproducible.
    """

    def __init__(self, client_port: int, *, drop: float = 0.2, duplicate: float = 0.1,
                 reorder: float = 0.1, max_delay_s: float = 0.02, seed: int = 0) -> None:
        self.client_addr = ("127.0.0.1", client_port)
        self.rng = np.random.default_rng(seed)
        self.drop, self.duplicate, self.reorder = drop, duplicate, reorder
        self.max_delay_s = max_delay_s
        self.vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_sock.bind(("127.0.0.1", 0))
        self.vehicle_side_port = self.vehicle_sock.getsockname()[1]
        self.client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client_sock.bind(("127.0.0.1", 0))
        self.vehicle_addr: tuple[str, int] | None = None
        self.stats = {"in": 0, "dropped": 0, "duplicated": 0, "reordered": 0}
        self._held: deque = deque()  # (release_time, sock, data, addr)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lossy-relay", daemon=True)

    def start(self) -> LossyRelay:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.vehicle_sock.close()
        self.client_sock.close()

    def __enter__(self) -> LossyRelay:  # noqa: PYI034
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _forward(self, sock: socket.socket, data: bytes, addr) -> None:
        self.stats["in"] += 1
        r = self.rng.random(3)
        if r[0] < self.drop:
            self.stats["dropped"] += 1
            return
        copies = 2 if r[1] < self.duplicate else 1
        if copies == 2:
            self.stats["duplicated"] += 1
        if r[2] < self.reorder:
            self.stats["reordered"] += 1
            delay = float(self.rng.uniform(0.0, self.max_delay_s))
            for _ in range(copies):
                self._held.append((time.monotonic() + delay, sock, data, addr))
            return
        for _ in range(copies):
            self._send(sock, data, addr)
        self._release(force_one=True)

    def _send(self, sock, data, addr) -> None:
        try:
            sock.sendto(data, addr)
        except OSError:
            pass

    def _release(self, force_one: bool = False) -> None:
        now = time.monotonic()
        kept = deque()
        released = False
        while self._held:
            item = self._held.popleft()
            if item[0] <= now or (force_one and not released):
                self._send(item[1], item[2], item[3])
                released = True
            else:
                kept.append(item)
        self._held = kept

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.vehicle_sock, selectors.EVENT_READ, "vehicle")
        sel.register(self.client_sock, selectors.EVENT_READ, "client")
        while not self._stop.is_set():
            for key, _ in sel.select(timeout=0.005):
                sock = key.fileobj
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if key.data == "vehicle":
                    self.vehicle_addr = addr
                    self._forward(self.client_sock, data, self.client_addr)
                elif self.vehicle_addr is not None:
                    self._forward(self.vehicle_sock, data, self.vehicle_addr)
            self._release()
        sel.close()

"""A fault-injecting UDP relay between a ground station and a vehicle (seeded, one thread).

Used by the suite's lossy-link tests and by ``tools/bench_faults.py``; users put it between
their own client and a SITL to see what a bad radio link does to their mission.
"""

from __future__ import annotations

import selectors
import socket
import threading
import time
from collections import deque

import numpy as np

__all__ = ["LossyRelay"]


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

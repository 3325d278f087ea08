"""The SITL vehicle as a real subprocess on its own loopback port, for tests and tools.

:class:`SitlProcess` runs ``python -m qpsfly sitl`` sending to ``127.0.0.1:<port>`` with its
own system id, so several vehicles and tests never share a port. Its standard error goes
to a file (a full pipe would stall the vehicle), returned by :meth:`SitlProcess.stop` and
quoted when the vehicle fails to start.
"""

from __future__ import annotations

import errno
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from qpsfly.errors import QpsflyError
from qpsfly.testing.net import free_udp_port

__all__ = ["SitlProcess", "SitlStartError"]

#: Attempts with a fresh port when the chosen one turns out to be taken.
_PORT_ATTEMPTS = 3


class SitlStartError(QpsflyError):
    """The SITL vehicle did not come up; the message quotes its own standard error."""


class _PortTaken(Exception):
    pass


class SitlProcess:
    """A SITL vehicle subprocess sending telemetry to ``127.0.0.1:port``.

    Parameters
    ----------
    port : int, optional
        Ground port the vehicle sends to (a client listens there: :attr:`url`). Default: a
        free port, replaced by another if it is taken before the client binds it.
    sysid : int
        MAVLink system id.
    speedup : str
        ``--speedup``: a number or ``"max"``.
    mission : path, optional
        ``--mission`` TOML (vehicle, limits, terrain, home at its start).
    home : qpsfly.frames.GeoPoint or (lat, lon, alt), optional
        ``--home`` (degrees, metres AMSL).
    wind : (east, north, up) m/s, optional
    gust : float, optional
        Gust standard deviation, m/s.
    drag : float, optional
        Linear body drag, N s/m.
    seed : int, optional
        Seed of the vehicle's gusts.
    signing_key : bytes or path, optional
        A 32-byte key, or a key file (see :mod:`qpsfly.protocol.signing`).
    log_path : path, optional
        ``--log`` MCAP file.
    extra_ports : sequence of int
        More ``--out`` ports that get the same telemetry.
    args : sequence of str
        Any further ``qpsfly sitl`` options.
    cwd : path, optional
        Working directory of the process.
    """

    def __init__(self, port: int | None = None, sysid: int = 1, *, speedup: str = "max",
                 mission: str | Path | None = None,
                 home: Any = None,
                 wind: Sequence[float] | None = None, gust: float | None = None,
                 drag: float | None = None, seed: int | None = None,
                 signing_key: bytes | str | Path | None = None,
                 log_path: str | Path | None = None, extra_ports: Sequence[int] = (),
                 args: Sequence[str] = (), cwd: str | Path | None = None) -> None:
        self._port_given = port is not None
        self.port = int(port) if port is not None else free_udp_port()
        self.sysid = int(sysid)
        self.log_path = Path(log_path) if log_path is not None else None
        self.cwd = cwd
        self._scratch = tempfile.TemporaryDirectory(prefix="qpsfly-sitl-")
        options: list[str] = ["--sysid", str(self.sysid), "--speedup", str(speedup)]
        for extra in extra_ports:
            options += ["--out", f"udp:127.0.0.1:{int(extra)}"]
        if mission is not None:
            options += ["--mission", str(mission)]
        if home is not None:
            lat, lon, alt = home.as_tuple() if hasattr(home, "as_tuple") else home
            options.append(f"--home={lat!r},{lon!r},{alt!r}")  # '=': a negative latitude
        if wind is not None:
            options.append("--wind=" + ",".join(repr(float(w)) for w in wind))
        if gust is not None:
            options += ["--gust", repr(float(gust))]
        if drag is not None:
            options += ["--drag", repr(float(drag))]
        if seed is not None:
            options += ["--seed", str(int(seed))]
        if signing_key is not None:
            options += ["--signing-key", str(self._key_file(signing_key))]
        if self.log_path is not None:
            options += ["--log", str(self.log_path)]
        self._options = options + [str(a) for a in args]
        self.proc: subprocess.Popen | None = None
        self._stderr_path = Path(self._scratch.name) / "sitl.stderr"
        self._stderr = None

    def _key_file(self, key: bytes | str | Path) -> Path:
        if isinstance(key, bytes):
            path = Path(self._scratch.name) / "signing.key"
            path.write_text(key.hex())
            return path
        return Path(key)

    # -- lifecycle --------------------------------------------------------------------
    @property
    def cmd(self) -> list[str]:
        return [sys.executable, "-m", "qpsfly", "sitl", "--out", f"udp:127.0.0.1:{self.port}",
                *self._options]

    @property
    def url(self) -> str:
        """Where a client listens for this vehicle (pymavlink/qpsfly URL)."""
        return f"udpin:127.0.0.1:{self.port}"

    def start(self) -> SitlProcess:
        """Start the process (returns at once; :meth:`wait_ready` waits for a heartbeat)."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._stderr = open(self._stderr_path, "w")  # noqa: SIM115 (closed in stop)
        self.proc = subprocess.Popen(self.cmd, cwd=self.cwd, env=env,
                                     stdout=subprocess.DEVNULL, stderr=self._stderr,
                                     stdin=subprocess.DEVNULL, text=True)
        return self

    def launch(self, timeout_s: float = 60.0) -> SitlProcess:
        """Start and wait for the first heartbeat; on a taken port, try a fresh one."""
        for attempt in range(_PORT_ATTEMPTS):
            self.start()
            try:
                self.wait_ready(timeout_s)
                return self
            except _PortTaken:
                self.stop()
                if self._port_given or attempt == _PORT_ATTEMPTS - 1:
                    raise SitlStartError(f"UDP port {self.port} is in use") from None
                self.port = free_udp_port()
        raise AssertionError("unreachable")

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Wait for this vehicle's HEARTBEAT on the ground port (wall time).

        Raises :class:`SitlStartError`, quoting the vehicle's standard error, if the process
        exits or no heartbeat arrives within ``timeout_s``.
        """
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(("127.0.0.1", self.port))
        except OSError as exc:
            sock.close()
            if exc.errno == errno.EADDRINUSE:
                raise _PortTaken from None
            raise
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        deadline = time.monotonic() + timeout_s
        sock.settimeout(0.2)
        try:
            while time.monotonic() < deadline:
                if self.proc is None or self.proc.poll() is not None:
                    rc = None if self.proc is None else self.proc.returncode
                    raise SitlStartError(f"the SITL exited with code {rc} before its first "
                                         f"heartbeat: {self._stderr_tail()}")
                try:
                    data = sock.recv(65535)
                except TimeoutError:
                    continue
                for msg in parser.parse_buffer(data) or ():
                    if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == self.sysid:
                        return
        finally:
            sock.close()
        raise SitlStartError(f"no heartbeat from the SITL (sysid {self.sysid}) on UDP "
                             f"{self.port} within {timeout_s:g} s: {self._stderr_tail()}")

    def _stderr_tail(self, n: int = 3) -> str:
        try:
            lines = [ln for ln in self._stderr_path.read_text().splitlines() if ln.strip()]
        except OSError:
            lines = []
        return " | ".join(lines[-n:]) if lines else "(no output)"

    def stop(self, timeout_s: float = 10.0) -> tuple[int | None, str]:
        """SIGTERM (the SITL finishes its log), then SIGKILL; returns (exit code, stderr)."""
        if self.proc is None:
            return None, ""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None
        try:
            err = self._stderr_path.read_text()
        except OSError:
            err = ""
        return self.proc.returncode, err

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __enter__(self) -> SitlProcess:  # noqa: PYI034
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

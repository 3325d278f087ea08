"""A flight log written by a child process: the caller encodes, a writer process writes.

PX4's logger runs beside the flight code, which only hands it data; :class:`LogProcess` is
that split for a Python process whose loop must not wait for its log. It has FlightLog's
recording methods (:class:`~qpsfly.telemetry.writer.FlightRecorder`: the argument checks,
the JSON of the occasional topics), so a bad argument raises
:class:`~qpsfly.errors.LogError` in the caller at once. What they produce, the
per-sample arrays, the MAVLink frames (decoded to JSON in the child) and the scene lines'
points go through a pipe to a forked child that holds a
:class:`~qpsfly.telemetry.writer.FlightLog`: the child encodes the samples, compresses the
chunks and writes the file. For the same calls the file holds the same bytes as an
in-process FlightLog's.

Lifecycle
---------
The constructor creates the file (a path it cannot create raises LogError, as FlightLog
does), forks the child, which writes the header and metadata, and returns. :meth:`close`
(idempotent; also run by ``with`` and at interpreter exit) sends what is queued and waits
until the child has written the summary and footer and closed the file; the child's own
exit is not waited for (it is reaped later, at the latest at interpreter exit). The child
ignores SIGINT and SIGTERM (a Ctrl-C reaches the whole process group; the parent closes
the log) and, on Linux, is killed with its parent (``PR_SET_PDEATHSIG``): after a SIGKILL
of the parent the file is as FlightLog's after a SIGKILL, every finished chunk readable
with ``qpsfly check --recover``. The caller queues at most ``SINGLES_QUEUE_LIMIT`` calls or
``QUEUE_WALL_S`` of wall time before sending them (a ``samples()`` call sends at once), as
FlightLog queues single messages.

Failure
-------
A write the operating system refuses stops the child's FlightLog (see
:mod:`qpsfly.telemetry.writer`); the child says so and :attr:`LogProcess.failure`,
:attr:`~LogProcess.failure_reason` and :meth:`~LogProcess.take_failure` report it at the
caller's next call; later calls are dropped and counted in
:attr:`~LogProcess.dropped_after_close`. A child that ends unexpectedly is reported the
same way. The caller never raises because of the writer.

Start-up
--------
``fork`` (the child inherits the loaded modules and the frame, and loads the encoder kernel
while the caller goes on; it starts in milliseconds), so only on Linux and only from a process running one thread
(:func:`can_fork_writer`): a child forked from a threaded process may inherit a lock
another thread held.
"""

from __future__ import annotations

import atexit
import ctypes
import multiprocessing
import os
import pickle
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from qpsfly.errors import LogError
from qpsfly.telemetry.batching import SINGLES_QUEUE_LIMIT
from qpsfly.telemetry.encoding import SAMPLE_TOPICS
from qpsfly.telemetry.writer import (
    DEFAULT_CHUNK_SIZE,
    FlightLog,
    FlightRecorder,
    open_log_file,
)

__all__ = ["QUEUE_WALL_S", "LogProcess", "can_fork_writer"]

QUEUE_WALL_S = 0.25  # the longest a queued call waits in the caller before it is sent
SEND_BUFFER_BYTES = 4 << 20  # about 25 batches of 10 s of samples queued in the socket
_CLOSE_TIMEOUT_S = 120.0  # the most close() waits for the child to finish the file
_PR_SET_PDEATHSIG, _PR_SET_NAME = 1, 15  # prctl(2) options, <linux/prctl.h>

# entries of a batch sent to the child: (kind, *arguments of the FlightLog write hook)
_WRITE, _SAMPLES, _EXTREMA_ROW, _EXTREMA_BLOCK, _SCENE_LINE, _MAVLINK_FRAME = range(6)


def can_fork_writer() -> bool:
    """True where :class:`LogProcess` may start: Linux, and this process has one thread."""
    return sys.platform.startswith("linux") and threading.active_count() == 1


class LogProcess(FlightRecorder):
    """:class:`~qpsfly.telemetry.writer.FlightLog`'s interface, written by a child process.

    Parameters are FlightLog's: ``path``, ``metadata``, ``frame`` (inherited by the child
    as it is, not pickled), ``chunk_size``.

    Attributes
    ----------
    failure, failure_reason : str or None
        Why the child's log stopped (FlightLog's wording), as soon as the caller has heard.
    dropped_after_close : int
        Calls (samples: messages) dropped after ``close()`` or a failure, here and in the
        child.
    message_count : int
        Messages the child wrote, known after ``close()``.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, Any] | None = None,
        frame: Any | None = None,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        self.path = Path(path)
        self.frame = frame
        self.dropped_after_close = 0
        self.message_count = 0
        self.failure: str | None = None
        self.failure_reason: str | None = None
        self._failure_taken = False
        self._lock = threading.RLock()
        self._closed = True  # no more writes (closed, failed or writer gone)
        self._finished = False  # close() has run
        self._announced: set[str] = set()  # topics whose schema the child has been sent
        self._pending: list[tuple[Any, ...]] = []
        self._pending_since = 0.0
        self._n_sample_topics = len(SAMPLE_TOPICS) + (frame is not None)
        context = multiprocessing.get_context("fork")
        self._conn, child_end = context.Pipe(duplex=True)
        _grow_send_buffer(self._conn)
        for stream in (sys.stdout, sys.stderr):  # else the child flushes them a second time
            try:
                stream.flush()
            except (OSError, ValueError, AttributeError):
                pass
        file = open_log_file(self.path)  # a path that cannot be created fails here
        try:
            self._process = context.Process(
                target=_serve, name="qpsfly-log-writer",
                args=(child_end, self.path, file, metadata, frame, int(chunk_size),
                      os.getpid()))
            self._process.start()
        finally:
            file.close()  # the child has its own descriptor
            child_end.close()
        self._closed = False
        atexit.register(self.close)

    # -- lifecycle ------------------------------------------------------------------------
    def close(self) -> None:
        """Send what is queued and wait until the child has written summary and footer and
        closed the file."""
        with self._lock:
            if self._finished:
                return
            self._finished = True
            finished = False
            try:
                batch, self._pending = [*self._pending, None], []
                if not self._send(batch):
                    self.dropped_after_close += sum(
                        _entry_messages(e, self._n_sample_topics) for e in batch[:-1])
                    return
                deadline = time.monotonic() + _CLOSE_TIMEOUT_S
                while (reply := self._reply(deadline - time.monotonic())) is not None:
                    if reply[0] == "closed":
                        _, self.message_count, dropped, failure, reason = reply
                        self.dropped_after_close += dropped
                        if failure is not None and self.failure is None:
                            self.failure, self.failure_reason = failure, reason
                        finished = True
                        break
                    self._handle(reply)
                else:
                    self._writer_lost("did not finish the log")
            finally:
                self._closed = True
                self._conn.close()
                if finished:
                    # the file is complete and closed: the child's own exit (tearing down a
                    # copy of this process, 6-11 ms) is not waited for; it is reaped by the
                    # next process start or at exit, and joined now if already gone
                    self._process.join(0)
                else:
                    self._process.join(5.0)
                    if self._process.is_alive():
                        self._process.kill()
                        self._process.join()
                atexit.unregister(self.close)

    finish = close

    def take_failure(self) -> str | None:
        """:attr:`failure` the first time it is asked for after the log stopped, else None."""
        with self._lock:
            if not self._finished:
                self._poll()
            if self.failure is None or self._failure_taken:
                return None
            self._failure_taken = True
            return self.failure

    # -- FlightRecorder's write hooks -----------------------------------------------------
    def _has_channel(self, topic: str) -> bool:
        return topic in self._announced

    def _write(self, topic: str, t: int, data: bytes,
               schema: dict[str, Any] | None = None) -> None:
        with self._lock:
            if schema is not None:
                self._announced.add(topic)
            self._queue((_WRITE, topic, t, data, schema))

    def _write_mavlink_frame(self, direction: str, t: int, packet: bytes) -> None:
        # decoded and encoded to JSON in the child: the caller only queues the bytes
        with self._lock:
            self._queue((_MAVLINK_FRAME, direction, t, packet))

    def _write_samples(self, t: np.ndarray, *arrays: np.ndarray) -> None:
        with self._lock:
            entry = (_SAMPLES, t, *arrays)
            self._queue(entry, send=True, count=_entry_messages(entry, self._n_sample_topics))

    def _write_extrema_row(self, t: int, values: tuple[float, float, float]) -> None:
        with self._lock:
            self._queue((_EXTREMA_ROW, t, values))

    def _write_extrema_block(self, t: np.ndarray, vals: np.ndarray) -> None:
        with self._lock:
            self._queue((_EXTREMA_BLOCK, t, vals), count=int(t.size))

    def _write_scene_line(self, topic: str, t: int, entity_id: str, points: np.ndarray,
                          rgba: tuple[float, ...], thickness_px: float) -> None:
        with self._lock:
            self._queue((_SCENE_LINE, topic, t, entity_id, points, rgba, thickness_px))

    # -- the pipe -------------------------------------------------------------------------
    def _queue(self, entry: tuple[Any, ...], *, send: bool = False, count: int = 1) -> None:
        """Queue one write for the child (lock held); send the queue when it is due."""
        if self._closed:
            self.dropped_after_close += count
            return
        now = time.monotonic()
        if not self._pending:
            self._pending_since = now
        self._pending.append(entry)
        if (send or len(self._pending) >= SINGLES_QUEUE_LIMIT
                or now - self._pending_since >= QUEUE_WALL_S):
            batch, self._pending = self._pending, []
            if not self._send(batch):
                self.dropped_after_close += sum(
                    _entry_messages(e, self._n_sample_topics) for e in batch)
            self._poll()

    def _send(self, batch: list[Any]) -> bool:
        try:
            # plain pickle, not Connection.send's ForkingPickler: on a batch of 10 s of
            # samples (148 kB of arrays) that took 0.42 ms against 0.04 ms
            self._conn.send_bytes(pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL))
            return True
        except (OSError, ValueError):  # the child is gone (BrokenPipe) or the pipe closed
            self._writer_lost("stopped")
            return False

    def _reply(self, timeout_s: float) -> tuple[Any, ...] | None:
        """The child's next message within ``timeout_s``, or None (gone, or no word)."""
        try:
            if not self._conn.poll(max(timeout_s, 0.0)):
                return None
            return self._conn.recv()
        except (EOFError, OSError):
            return None

    def _poll(self) -> None:
        """Read what the child has said (a failure) without waiting."""
        try:
            while self._conn.poll():
                self._handle(self._conn.recv())
        except (EOFError, OSError):
            self._writer_lost("stopped")

    def _handle(self, reply: tuple[Any, ...]) -> None:
        if reply[0] == "failure" and self.failure is None:
            self.failure, self.failure_reason = reply[1], reply[2]
            self._closed = True

    def _writer_lost(self, what: str) -> None:
        self._closed = True
        if self.failure is None:
            self._process.join(0.2)  # for its exit code; the flight does not wait longer
            code = self._process.exitcode
            self.failure_reason = f"log writer process {what}"
            self.failure = (f"{self.path}: logging stopped, the log writer process {what} "
                            f"(exit code {code}; qpsfly check --recover reads the file)")


def _entry_messages(entry: tuple[Any, ...], n_sample_topics: int) -> int:
    """Messages one queued entry stands for (as FlightLog counts what it drops)."""
    if entry[0] == _SAMPLES:
        return int(entry[1].size) * n_sample_topics
    if entry[0] == _EXTREMA_BLOCK:
        return int(entry[1].size)
    return 1


def _serve(conn: Any, path: Path, file: Any, metadata: dict[str, Any] | None, frame: Any,
           chunk_size: int, parent_pid: int) -> None:
    """The writer process: a FlightLog fed by the parent's batches until None or EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _die_with_parent(parent_pid)
    n_sample_topics = len(SAMPLE_TOPICS) + (frame is not None)
    log: FlightLog | None = None
    failure: tuple[str, str] | None = None
    dropped = 0
    try:
        log = FlightLog(path, metadata=metadata, frame=frame, chunk_size=chunk_size,
                        file=file)
    except LogError as exc:  # the header or metadata could not be written
        failure = (str(exc), "cannot write log")
        conn.send(("failure", *failure))
    try:
        while True:
            try:
                batch = pickle.loads(conn.recv_bytes())
            except EOFError:  # the parent ended without close(): finish the file
                break
            done = batch and batch[-1] is None
            entries = batch[:-1] if done else batch
            if log is None:
                dropped += sum(_entry_messages(e, n_sample_topics) for e in entries)
            else:
                hooks = (log._write, log._write_samples, log._write_extrema_row,
                         log._write_extrema_block, log._write_scene_line,
                         log._write_mavlink_frame)
                for kind, *args in entries:
                    hooks[kind](*args)
                if log.failure is not None and failure is None:
                    failure = (log.failure, log.failure_reason or "")
                    conn.send(("failure", *failure))
            if done:
                break
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which flies on
        if failure is None:
            reason = f"log writer error: {type(exc).__name__}: {exc}"
            text = (f"{path}: logging stopped, {reason} (qpsfly check --recover reads "
                    f"the file)")
            failure = (text, reason)
            try:
                conn.send(("failure", *failure))
            except OSError:
                pass
    finally:
        count = 0
        if log is not None:
            log.close()
            count, dropped = log.message_count, dropped + log.dropped_after_close
        else:
            file.close()
        try:
            conn.send(("closed", count, dropped, *(failure or (None, None))))
        except OSError:
            pass


def _grow_send_buffer(conn: Any) -> None:
    """Let a few batches wait in the socket while the writer is busy, so the caller does
    not block on a send (the kernel caps the size at ``net.core.wmem_max``)."""
    try:
        sock = socket.socket(fileno=os.dup(conn.fileno()))
    except OSError:
        return
    with sock:
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        except OSError:
            pass


def _die_with_parent(parent_pid: int) -> None:
    """Be killed with the parent (Linux), as an in-process log would be; and be named
    ``qpsfly-log`` in ``ps -o comm`` and ``top`` (the command line stays the parent's)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        libc.prctl(_PR_SET_NAME, b"qpsfly-log")
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(0)

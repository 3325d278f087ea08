"""What the flight-log writer holds back to write together: single messages and extrema.

Single messages (MAVLink, events, text) are queued and written in call order with one
batched add (:class:`MessageQueue`); /safety/extrema rows, which the SITL logs once per
20 ms block right before that block's samples, are queued (:class:`ExtremaQueue`) so the
writer can encode them in the same compiled pass as the samples they belong to. Neither
class writes anything or takes a lock: :class:`~qpsfly.telemetry.writer.FlightLog` does.
"""

from __future__ import annotations

import numpy as np

__all__ = ["EXTREMA_QUEUE_LIMIT", "SINGLES_QUEUE_LIMIT", "ExtremaQueue", "MessageQueue"]

SINGLES_QUEUE_LIMIT = 128  # queued single messages (MAVLink, events) written together
EXTREMA_QUEUE_LIMIT = 1024  # queued /safety/extrema rows written on their own


class MessageQueue:
    """Encoded messages (channel id, log time ns, payload) waiting to be written, in order."""

    def __init__(self, limit: int = SINGLES_QUEUE_LIMIT) -> None:
        self.limit = limit
        self._ids: list[int] = []
        self._times: list[int] = []
        self._data: list[bytes] = []

    def __len__(self) -> int:
        return len(self._ids)

    def add(self, channel_id: int, t_ns: int, data: bytes) -> bool:
        """Queue one message; True when the queue is full (the caller writes it out)."""
        self._ids.append(channel_id)
        self._times.append(t_ns)
        self._data.append(data)
        return len(self._ids) >= self.limit

    def take(self) -> tuple[list[int], list[int], list[bytes]]:
        """The queued (ids, times, payloads), in call order; the queue is emptied."""
        out = self._ids, self._times, self._data
        self._ids, self._times, self._data = [], [], []
        return out


class ExtremaQueue:
    """/safety/extrema waiting for the next samples: scalar rows and (k,) blocks, in order.

    Each entry is a block-end time (ns) and [max rotor speed (rad/s), min rotor speed
    (rad/s), max tracking error (m)].
    """

    def __init__(self, limit: int = EXTREMA_QUEUE_LIMIT) -> None:
        self.limit = limit
        self._rows: list[tuple[int, float, float, float]] = []
        self._blocks: list[tuple[np.ndarray, np.ndarray]] = []
        self._count = 0

    def __len__(self) -> int:
        return self._count

    @property
    def full(self) -> bool:
        return self._count >= self.limit

    def add_row(self, t_ns: int, smax: float, smin: float, err: float) -> None:
        self._rows.append((t_ns, smax, smin, err))
        self._count += 1

    def add_block(self, t_ns: np.ndarray, values: np.ndarray) -> None:
        """(k,) int64 ns and (k, 3) values."""
        self._rows_to_block()
        self._blocks.append((t_ns, values))
        self._count += int(t_ns.size)

    def _rows_to_block(self) -> None:
        if self._rows:
            rows, self._rows = self._rows, []
            self._blocks.append(
                (np.array([r[0] for r in rows], dtype=np.int64),
                 np.array([r[1:] for r in rows], dtype=float).reshape(-1, 3)))

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """Everything queued, in call order: (m,) ns and (m, 3); the queue is emptied."""
        self._rows_to_block()
        blocks, self._blocks = self._blocks, []
        self._count = 0
        if len(blocks) == 1:
            return blocks[0]
        if not blocks:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        return (np.concatenate([b[0] for b in blocks]),
                np.concatenate([b[1] for b in blocks]))

"""Vectorised JSON for the per-sample topics: one numpy pass renders a whole block.

The SITL logs ~8 messages per 20 ms of simulated time; formatting their ~60 floats one by
one in Python costs more than the simulation itself when it runs faster than real time.
:class:`SampleRecordEncoder` renders the MCAP records of n samples of k topics at once as
a byte matrix: every number gets a fixed-width field, padded on the left with spaces
(insignificant whitespace in JSON), so each message of a topic has the same length and the
block is assembled by numpy indexing.

Number format: ``[-]III.FFFFFFFFF`` in 20 characters: up to 9 integer digits and exactly 9
decimals, i.e. an absolute resolution of 1e-9 (1 nm, 1e-9 rad, 1e-9 deg ~ 0.1 mm).
Values that do not fit (|v| >= 1e7, non-finite) make :meth:`SampleRecordEncoder.encode` return
None; the writer then formats that block with the general per-row encoder.
"""

from __future__ import annotations

import re

import numpy as np

__all__ = ["MAX_ABS", "NUMBER_WIDTH", "SampleRecordEncoder", "fixed_width_numbers"]

NUMBER_WIDTH = 20
MAX_ABS = 1e7  # keeps the float64 scaling error of v * 1e9 below 2e-9
_INT_DIGITS = 9
_FRAC_DIGITS = 9
_POW10 = 10 ** np.arange(17, -1, -1, dtype=np.int64)  # 1e17 .. 1
_SPACE, _MINUS, _DOT, _ZERO = 32, 45, 46, 48
_NULL = np.frombuffer(b"null".rjust(NUMBER_WIDTH), dtype=np.uint8)


# Digits three at a time: 1000 x 3 ASCII lookup table, groups of 10^3 (an int64 holds 7).
_LUT3 = np.array([list(f"{i:03d}".encode()) for i in range(1000)], dtype=np.uint8)
_P1000 = 1000 ** np.arange(6, -1, -1, dtype=np.int64)  # 1e18 .. 1


def _digit_chars(x: np.ndarray, width: int) -> np.ndarray:
    """Non-negative int64 ``x`` (m,) -> zero-padded ASCII digits (m, width), width <= 19."""
    groups = -(-width // 3)
    g = (x[:, None] // _P1000[7 - groups:][None, :]) % 1000
    chars = _LUT3[g].reshape(x.shape[0], 3 * groups)
    return chars[:, 3 * groups - width:]


def _float_digit_chars(parts: np.ndarray) -> np.ndarray:
    """Integral floats in [0, 1e9) (m, 2) -> the 2 x 9 zero-padded ASCII digits (m, 18)."""
    hi = np.floor(parts / 1e6)
    rest = parts - hi * 1e6
    mid = np.floor(rest / 1e3)
    lo = rest - mid * 1e3
    groups = np.stack([hi, mid, lo], axis=2).astype(np.intp)  # (m, 2, 3), each < 1000
    return _LUT3[groups].reshape(parts.shape[0], 18)


def _blank_leading_zeros(chars: np.ndarray) -> np.ndarray:
    """In place: leading '0's -> spaces, keeping the last digit. Returns how many, (m,)."""
    seen = np.maximum.accumulate(chars != _ZERO, axis=1)
    seen[:, -1] = True
    chars[~seen] = _SPACE
    return (~seen).sum(axis=1)


def fixed_width_numbers(values: np.ndarray) -> np.ndarray:
    """Floats with |v| < 1e7 (m,) -> ASCII (m, 20): ``[-]III.FFFFFFFFF`` right-aligned.

    Non-finite values become a right-aligned ``null``.
    """
    v = np.asarray(values, dtype=float).reshape(-1)
    finite = np.isfinite(v)
    all_finite = bool(finite.all())
    if not all_finite:
        v = np.where(finite, v, 0.0)
    # integer and fractional parts in float64: both exact (|v| < 1e7, frac * 1e9 <= 1e9), so
    # the only error is the final rounding to 9 decimals
    a = np.abs(v)
    ip = np.floor(a)
    fp = np.rint((a - ip) * 1e9)
    carry = fp >= 1e9
    if carry.any():
        ip[carry] += 1.0
        fp[carry] = 0.0
    digits = _float_digit_chars(np.stack([ip, fp], axis=1))
    nonzero = (ip > 0) | (fp > 0)
    out = np.empty((v.size, NUMBER_WIDTH), dtype=np.uint8)
    out[:, 0] = _SPACE
    out[:, 1:1 + _INT_DIGITS] = digits[:, :_INT_DIGITS]
    n_lead = _blank_leading_zeros(out[:, 1:1 + _INT_DIGITS])
    out[:, 1 + _INT_DIGITS] = _DOT
    out[:, 2 + _INT_DIGITS:] = digits[:, _INT_DIGITS:]
    neg = np.nonzero((v < 0) & nonzero)[0]
    out[neg, n_lead[neg]] = _MINUS  # just before the first digit
    if not all_finite:
        out[~finite] = _NULL
    return out


def _timestamp_chars(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int64 ns (m,) -> (sec (m, 10), nsec (m, 9)) right-aligned ASCII integers."""
    digits = _digit_chars(t_ns, 19)
    sec = digits[:, :10].copy()
    nsec = digits[:, 10:].copy()
    _blank_leading_zeros(sec)
    _blank_leading_zeros(nsec)
    return sec, nsec


class SampleRecordEncoder:
    """MCAP Message records (header + JSON payload) of k topics for n samples, in bulk.

    Each topic has a template with ``%d`` (timestamp sec, nsec) then ``%s`` float slots.
    For every sample, all variable bytes (log time, sec, nsec, the formatted floats) and all
    constant bytes (record headers, JSON literals) form one source row; a precomputed
    gather index turns the (n, source) matrix into the (n, R) matrix of the k records of
    each sample, in topic order, with one fancy-indexing pass.

    Parameters
    ----------
    templates : list of str
    channel_ids : list of int
        The MCAP channel of each topic.
    opcode : int
        The MCAP Message opcode (5).
    nullable : list of bool, optional
        Per topic: may a non-finite value be written as ``null`` (else encode() gives up).
    time_columns : list of int, optional
        Per topic: which time array of :meth:`encode` stamps it (default: all the first).
    """

    def __init__(self, templates: list[str], channel_ids: list[int], opcode: int = 5,
                 nullable: list[bool] | None = None,
                 time_columns: list[int] | None = None) -> None:
        const: list[int] = []

        def add_const(data: bytes) -> list[int]:
            start = len(const)
            const.extend(data)
            return list(range(start, start + len(data)))

        parsed = []
        self.n_values: list[int] = []
        for template in templates:
            parts = re.split(r"(%d|%s)", template)
            slots = parts[1::2]
            if slots[:2] != ["%d", "%d"] or any(x != "%s" for x in slots[2:]):
                raise ValueError("template needs %d %d then %s slots")
            parsed.append(parts[0::2])
            self.n_values.append(len(slots) - 2)
        # fixed payload length of each topic
        lengths = [sum(len(lit.encode()) for lit in lits) + 10 + 9 + NUMBER_WIDTH * nv
                   for lits, nv in zip(parsed, self.n_values)]
        # header constants and literals go to the constant pool
        plan = []
        for lits, cid, length in zip(parsed, channel_ids, lengths):
            head = (bytes([opcode]) + (22 + length).to_bytes(8, "little")
                    + int(cid).to_bytes(2, "little") + bytes(4))
            plan.append((add_const(head), [add_const(lit.encode()) for lit in lits]))
        n_const = len(const)
        self._const = np.frombuffer(bytes(const), dtype=np.uint8)
        columns = time_columns if time_columns is not None else [0] * len(templates)
        self.n_times = max(columns) + 1
        # source row: constants | per time column: 8 LE bytes, 10 sec chars, 9 nsec chars |
        # the formatted floats
        num_at = n_const + 27 * self.n_times
        gather: list[int] = []
        v_offset = 0
        for (head_idx, lit_idx), nv, col in zip(plan, self.n_values, columns):
            t_at = n_const + 27 * col
            sec_at, nsec_at = t_at + 8, t_at + 18
            gather += head_idx + list(range(t_at, t_at + 8)) * 2  # log_time, publish_time
            gather += lit_idx[0] + list(range(sec_at, sec_at + 10))
            gather += lit_idx[1] + list(range(nsec_at, nsec_at + 9))
            for k in range(nv):
                gather += lit_idx[k + 2]
                start = num_at + (v_offset + k) * NUMBER_WIDTH
                gather += list(range(start, start + NUMBER_WIDTH))
            gather += lit_idx[-1]
            v_offset += nv
        self._gather = np.asarray(gather, dtype=np.intp)
        self.record_lengths = np.asarray([31 + n for n in lengths], dtype=np.int64)
        self.payload_lengths = np.asarray(lengths, dtype=np.int64)
        self.total_values = v_offset
        flags = nullable if nullable is not None else [False] * len(templates)
        self._strict_columns = np.repeat(~np.asarray(flags, dtype=bool), self.n_values)

    def encode(self, t_ns: np.ndarray | list[np.ndarray], values: list[np.ndarray]
               ) -> np.ndarray | None:
        """Times and per-topic (n, n_values_j) floats -> (n, R) uint8, or None.

        ``t_ns`` is one (n,) int64 array, or a list of ``n_times`` of them (time columns).
        None when some value does not fit the fixed-width format (non-finite where the
        topic has no null, |v| >= 1e7) or a time is out of range; the caller then uses the
        general encoder.
        """
        times = [np.asarray(x, dtype=np.int64) for x in
                 (t_ns if isinstance(t_ns, (list, tuple)) else [t_ns])]
        if len(times) != self.n_times:
            raise ValueError(f"{len(times)} time arrays, expected {self.n_times}")
        n = times[0].shape[0]
        vals = np.hstack([np.asarray(v, dtype=float).reshape(n, -1) for v in values])
        if vals.shape[1] != self.total_values:
            raise ValueError(f"{vals.shape[1]} values per sample, expected {self.total_values}")
        with np.errstate(invalid="ignore"):
            fits = np.abs(vals) < MAX_ABS  # False for NaN / inf
        if not fits.all():
            finite = np.isfinite(vals)
            # too large anywhere, or non-finite in a topic whose schema has no null
            if (finite & ~fits).any() or (~finite[:, self._strict_columns]).any():
                return None
        if n == 0 or any(t.shape != (n,) or t.min() < 0 or t.max() >= 10**19 - 1
                         for t in times):
            return None
        pieces = [np.broadcast_to(self._const, (n, self._const.size))]
        for t in times:
            sec_chars, nsec_chars = _timestamp_chars(t)
            pieces += [t.astype("<u8").view(np.uint8).reshape(n, 8), sec_chars, nsec_chars]
        pieces.append(fixed_width_numbers(vals).reshape(n, -1))
        return np.concatenate(pieces, axis=1)[:, self._gather]

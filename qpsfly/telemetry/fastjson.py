"""Bulk JSON for the per-sample topics: one compiled pass renders a whole block.

The SITL logs ~8 messages per 20 ms of simulated time; formatting their ~60 floats one by
one in Python costs more than the simulation itself when it runs faster than real time.
:class:`SampleRecordEncoder` renders the MCAP records of n samples of k topics at once as
a byte matrix: every number gets a fixed-width field, padded on the left with spaces
(insignificant whitespace in JSON), so each message of a topic has the same length; the
constant bytes of a sample's records are precomputed once and a numba kernel writes the
variable ones (~1.5 us per sample of 8 topics, 60 numbers).

Number format: ``[-]III.FFFFFFFFF`` in 20 characters: up to 9 integer digits and exactly 9
decimals, i.e. an absolute resolution of 1e-9 (1 nm, 1e-9 rad, 1e-9 deg ~ 0.1 mm).
Values that do not fit (|v| >= 1e7, non-finite) make :meth:`SampleRecordEncoder.encode` return
None; the writer then formats that block with the general per-row encoder.
:func:`fixed_width_numbers` and :func:`_timestamp_chars` are the numpy reference of the
kernel's number and timestamp fields (the tests compare them).
"""

from __future__ import annotations

import re

import numpy as np

__all__ = ["MAX_ABS", "NUMBER_WIDTH", "SampleRecordEncoder", "fixed_width_numbers", "warm_up"]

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


_FIELD_TIME_LE, _FIELD_SEC, _FIELD_NSEC, _FIELD_NUMBER = 0, 1, 2, 3


def _render_records_py(template, kinds, dests, args, times, values, lut3, out):
    """Fill ``out`` (n, R) uint8: per sample, ``template`` with its variable fields written.

    Field f of kind ``kinds[f]`` starts at byte ``dests[f]`` of the row; ``args[f]`` is its
    time column (``times`` (n_times, n) int64) or value column (``values`` (n, m) float64).
    ``lut3`` is :data:`_LUT3`. Same bytes as :func:`fixed_width_numbers` /
    :func:`_timestamp_chars` (tested); compiled with numba on first use
    (:func:`_render_kernel`).
    """
    # element-wise loops, not slices: numba's slice assignment costs more than these writes
    n, width = out.shape
    n_times = times.shape[0]
    n_fields = kinds.shape[0]
    # per time column of the sample: 8 LE bytes, then sec (10) and nsec (9) right-aligned
    stamp = np.empty((n_times, 27), dtype=np.uint8)
    for i in range(n):
        for c in range(n_times):
            t = times[c, i]
            for b in range(8):
                stamp[c, b] = (t >> (8 * b)) & 0xFF
            for b in range(8, 27):
                stamp[c, b] = 32
            m = t // 1_000_000_000
            p = 17
            while True:
                stamp[c, p] = 48 + m % 10
                m //= 10
                p -= 1
                if m == 0:
                    break
            m = t % 1_000_000_000
            p = 26
            while True:
                stamp[c, p] = 48 + m % 10
                m //= 10
                p -= 1
                if m == 0:
                    break
        for j in range(width):
            out[i, j] = template[j]
        for f in range(n_fields):
            kind = kinds[f]
            d = dests[f]
            a = args[f]
            if kind == 0:  # log / publish time
                for b in range(8):
                    out[i, d + b] = stamp[a, b]
            elif kind == 1:
                for b in range(10):
                    out[i, d + b] = stamp[a, 8 + b]
            elif kind == 2:
                for b in range(9):
                    out[i, d + b] = stamp[a, 18 + b]
            else:  # a number, [-]III.FFFFFFFFF right-aligned in 20 chars, or null
                v = values[i, a]
                if not np.isfinite(v):
                    out[i, d + 16] = 110  # n
                    out[i, d + 17] = 117  # u
                    out[i, d + 18] = 108  # l
                    out[i, d + 19] = 108  # l
                    continue
                mag = abs(v)
                ip = np.floor(mag)
                fp = np.rint((mag - ip) * 1e9)
                if fp >= 1e9:
                    ip += 1.0
                    fp = 0.0
                frac = np.int64(fp)
                hi = frac // 1_000_000
                mid = (frac // 1000) % 1000
                lo = frac % 1000
                for b in range(3):
                    out[i, d + 11 + b] = lut3[hi, b]
                    out[i, d + 14 + b] = lut3[mid, b]
                    out[i, d + 17 + b] = lut3[lo, b]
                out[i, d + 10] = 46  # .
                whole = np.int64(ip)
                p = d + 9
                while True:
                    out[i, p] = 48 + whole % 10
                    whole //= 10
                    p -= 1
                    if whole == 0:
                        break
                if v < 0 and (ip > 0 or fp > 0):
                    out[i, p] = 45  # -


_RENDER = None


def _render_kernel():
    """The numba-compiled :func:`_render_records_py`."""
    global _RENDER
    if _RENDER is None:
        # imported here, not at the top: importing numba costs ~0.13 s (measured with
        # -X importtime) that readers of logs (qpsfly check, report) never need
        from numba import njit

        _RENDER = njit(cache=True, nogil=True)(_render_records_py)
    return _RENDER


def warm_up() -> None:
    """Load (or compile) the encoder kernel now rather than at the first block."""
    kernel = _render_kernel()
    one = np.zeros(1, dtype=np.int64)
    kernel(np.zeros(1, np.uint8), one, one, one, np.zeros((1, 1), np.int64),
           np.zeros((1, 1)), _LUT3, np.zeros((1, 1), np.uint8))


class SampleRecordEncoder:
    """MCAP Message records (header + JSON payload) of k topics for n samples, in bulk.

    Each topic has a template with ``%d`` (timestamp sec, nsec) then ``%s`` float slots.
    The k records of one sample form one row of R bytes whose constant bytes (record
    headers, JSON literals, padding spaces) are precomputed once; a compiled kernel copies
    that row per sample and writes the variable fields (log time, sec, nsec, the numbers)
    in place.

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
        columns = time_columns if time_columns is not None else [0] * len(templates)
        self.n_times = max(columns) + 1
        row = bytearray()
        fields: list[tuple[int, int, int]] = []  # (kind, offset in row, time/value column)
        self.n_values: list[int] = []
        lengths: list[int] = []
        v_offset = 0
        for template, cid, col in zip(templates, channel_ids, columns):
            parts = re.split(r"(%d|%s)", template)
            slots, lits = parts[1::2], [lit.encode() for lit in parts[0::2]]
            if slots[:2] != ["%d", "%d"] or any(x != "%s" for x in slots[2:]):
                raise ValueError("template needs %d %d then %s slots")
            nv = len(slots) - 2
            self.n_values.append(nv)
            length = sum(len(lit) for lit in lits) + 10 + 9 + NUMBER_WIDTH * nv
            lengths.append(length)
            row += (bytes([opcode]) + (22 + length).to_bytes(8, "little")
                    + int(cid).to_bytes(2, "little") + bytes(4))
            for _ in range(2):  # log_time, publish_time
                fields.append((_FIELD_TIME_LE, len(row), col))
                row += bytes(8)
            row += lits[0]
            fields.append((_FIELD_SEC, len(row), col))
            row += b" " * 10
            row += lits[1]
            fields.append((_FIELD_NSEC, len(row), col))
            row += b" " * 9
            for k in range(nv):
                row += lits[k + 2]
                fields.append((_FIELD_NUMBER, len(row), v_offset + k))
                row += b" " * NUMBER_WIDTH
            row += lits[-1]
            v_offset += nv
        self._row = np.frombuffer(bytes(row), dtype=np.uint8).copy()  # as warm_up() types it
        program = np.asarray(fields, dtype=np.int64).reshape(-1, 3)
        self._kinds = np.ascontiguousarray(program[:, 0])
        self._dests = np.ascontiguousarray(program[:, 1])
        self._args = np.ascontiguousarray(program[:, 2])
        self.record_lengths = np.asarray([31 + n for n in lengths], dtype=np.int64)
        self.payload_lengths = np.asarray(lengths, dtype=np.int64)
        self.total_values = v_offset
        flags = nullable if nullable is not None else [False] * len(templates)
        self._strict_columns = np.repeat(~np.asarray(flags, dtype=bool), self.n_values)
        self._kernel = _render_kernel()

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
        if len(values) == 1:
            vals = np.ascontiguousarray(values[0], dtype=float).reshape(n, -1)
        else:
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
        out = np.empty((n, self._row.size), dtype=np.uint8)
        self._kernel(self._row, self._kinds, self._dests, self._args, np.stack(times),
                     vals, _LUT3, out)
        return out

"""The one module that relies on mcap's private Writer state (mcap 1.x, pinned ``<2``).

:class:`BatchWriter` is mcap's ``Writer`` plus two batched adds that produce byte-identical
files: ``Writer.add_message`` costs ~10 us per message in Python (a Message dataclass and
five small writes) and a campus flight logs ~10^5 messages. The batched adds read and update
the Writer's name-mangled private state (chunk builder, statistics, chunk size, record
builder, chunk indices) and override its private ``__finalize_chunk`` to compress with a
reused compressor.

:data:`PRIVATE_ATTRIBUTES` lists that state; :func:`missing_private_api` says which of it
an installed mcap lacks. When anything is missing the writer falls back to the public
``add_message`` (correct, slower); ``tests/test_telemetry_mcap_compat.py`` fails loudly so
that an mcap upgrade that changes the private API is noticed, not silently slowed down.
"""

from __future__ import annotations

import io
import struct
import zlib
from typing import Any

import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.records import Chunk, ChunkIndex, MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

__all__ = ["MESSAGE_HEAD", "PRIVATE_ATTRIBUTES", "BatchWriter", "fast_zstd_compressor",
           "missing_private_api"]

MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, seq, log, publish
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel, records length

#: The private Writer attributes (name-mangled) and chunk-builder attributes used here.
PRIVATE_ATTRIBUTES: tuple[str, ...] = (
    "_Writer__chunk_builder", "_Writer__statistics", "_Writer__finalize_chunk",
    "_Writer__chunk_size", "_Writer__compression", "_Writer__record_builder",
    "_Writer__chunk_indices", "_Writer__stream", "_Writer__flush", "_Writer__enable_crcs",
    "_Writer__index_types",
)
_CHUNK_BUILDER_ATTRIBUTES = ("record_writer", "message_indices", "message_start_time",
                             "message_end_time", "num_messages", "end", "reset")
# the stream interface _PackedMessageIndex.write and the chunk finalisation write through
_RECORD_BUILDER_ATTRIBUTES = ("start_record", "write2", "write4", "write", "finish_record",
                              "count")
_STATISTICS_ATTRIBUTES = ("message_count", "message_start_time", "message_end_time",
                          "channel_message_counts", "chunk_count")


def missing_private_api(writer: Writer | None = None) -> list[str]:
    """The private names this module uses that ``writer`` (default: a fresh zstd
    ``Writer`` on a memory buffer) does not have; empty when all are there."""
    if writer is None:
        writer = Writer(io.BytesIO(), compression=CompressionType.ZSTD)
    missing = [a for a in PRIVATE_ATTRIBUTES if not hasattr(writer, a)]
    cb = getattr(writer, "_Writer__chunk_builder", None)
    if cb is not None:
        missing += [f"ChunkBuilder.{a}" for a in _CHUNK_BUILDER_ATTRIBUTES
                    if not hasattr(cb, a)]
        if not hasattr(getattr(cb, "record_writer", None), "_buffer"):
            missing.append("ChunkBuilder.record_writer._buffer")
    st = getattr(writer, "_Writer__statistics", None)
    if st is not None:
        missing += [f"Statistics.{a}" for a in _STATISTICS_ATTRIBUTES if not hasattr(st, a)]
    rb = getattr(writer, "_Writer__record_builder", None)
    if rb is not None:
        missing += [f"RecordBuilder.{a}" for a in _RECORD_BUILDER_ATTRIBUTES
                    if not hasattr(rb, a)]
    index = MessageIndex(channel_id=1, records=[])
    missing += [f"MessageIndex.{a}" for a in ("channel_id", "records") if not hasattr(index, a)]
    return missing


class _PackedMessageIndex(MessageIndex):
    """MessageIndex that also takes whole arrays of (time, offset) pairs (same bytes).

    ``records`` (mcap's list of tuples) holds the pairs added one by one since the last
    array; ``blocks`` the earlier ones as (m, 2) int64 arrays, in order.
    """

    def __init__(self, channel_id: int, records: list | None = None) -> None:
        super().__init__(channel_id=channel_id, records=list(records or []))
        self.times: list[np.ndarray] = []
        self.offsets: list[np.ndarray] = []

    def _records_to_block(self) -> None:
        if self.records:
            pairs = np.asarray(self.records, dtype=np.int64).reshape(-1, 2)
            self.times.append(pairs[:, 0])
            self.offsets.append(pairs[:, 1])
            self.records = []

    def add_block(self, times_ns: np.ndarray, offsets: np.ndarray) -> None:
        self._records_to_block()
        self.times.append(times_ns)
        self.offsets.append(offsets)

    def write(self, stream: Any) -> None:
        """The MessageIndex record mcap writes (start_record ... finish_record), in one
        write: opcode, record length, channel id, records length, (time, offset) pairs."""
        self._records_to_block()
        n = sum(t.size for t in self.times)
        pairs = np.empty((n, 2), dtype="<u8")
        if n:
            pairs[:, 0] = np.concatenate(self.times) if len(self.times) > 1 else self.times[0]
            pairs[:, 1] = (np.concatenate(self.offsets) if len(self.offsets) > 1
                           else self.offsets[0])
        stream.write(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 16 * n, self.channel_id,
                                      16 * n) + pairs.tobytes())


def fast_zstd_compressor() -> zstandard.ZstdCompressor:
    """The zstd settings of flight logs: the "fast" strategy, a small hash table, 7-byte
    minimum matches. On these JSON chunks (the same keys in every message) it is ~1.5x
    faster than level 3 and compresses as well (campus-length log, 16.6 MB of records:
    0.014 s / 1.41 MB vs 0.021 s / 1.49 MB); any zstd decoder reads it."""
    return zstandard.ZstdCompressor(compression_params=zstandard.ZstdCompressionParameters(
        strategy=zstandard.STRATEGY_FAST, window_log=18, hash_log=10, min_match=7))


class BatchWriter(Writer):
    """mcap's Writer plus batched adds, producing byte-identical output.

    ``Writer.add_message`` costs ~10 us per message in Python (a Message dataclass and five
    small writes); a campus flight logs ~10^5 messages. ``add_messages`` does the same
    bookkeeping (statistics, chunk times, message index, chunk finalisation at the same
    byte counts) with one struct pack per message, ``add_record_block`` with a few numpy
    calls per block. It relies on the private state of mcap 1.x's Writer
    (:data:`PRIVATE_ATTRIBUTES`); when that state is not there it falls back to
    ``add_message``. Tests check both produce files identical to mcap's.

    Chunks are finalised as mcap does, with a reused ``compressor`` (default: level 3, the
    bytes of mcap's ``zstandard.compress``; FlightLog passes :func:`fast_zstd_compressor`).
    """

    def __init__(self, output: Any, *, compressor: Any = None, **kwargs: Any) -> None:
        super().__init__(output, **kwargs)
        self._compressor = compressor or zstandard.ZstdCompressor(level=3)
        # everything the batched adds touch; without it they fall back to add_message
        self._private_ok = not missing_private_api(self)
        self._own_finalize = (self._private_ok
                              and self._Writer__compression == CompressionType.ZSTD)

    def _Writer__finalize_chunk(self) -> None:  # overrides mcap's private method
        """mcap's chunk finalisation, with ``self._compressor``."""
        if not self._own_finalize:
            Writer._Writer__finalize_chunk(self)
            return
        cb = self._Writer__chunk_builder
        if not cb or cb.num_messages == 0:
            return
        self._Writer__statistics.chunk_count += 1
        raw = cb.end()
        data = self._compressor.compress(raw)
        start_ns, end_ns = cb.message_start_time, cb.message_end_time
        chunk = Chunk(
            compression="zstd",
            data=data,
            message_start_time=start_ns,
            message_end_time=end_ns,
            uncompressed_crc=zlib.crc32(raw) if self._Writer__enable_crcs else 0,
            uncompressed_size=len(raw),
        )
        builder, stream = self._Writer__record_builder, self._Writer__stream
        self._Writer__flush()
        chunk_start_offset = stream.tell()
        chunk.write(builder)
        chunk_index = ChunkIndex(
            message_start_time=start_ns,
            message_end_time=end_ns,
            chunk_start_offset=chunk_start_offset,
            chunk_length=builder.count,
            message_index_offsets={},
            message_index_length=0,
            compression="zstd",
            compressed_size=len(data),
            uncompressed_size=len(raw),
        )
        self._Writer__flush()
        message_index_start_offset = stream.tell()
        if self._Writer__index_types & IndexType.MESSAGE:
            for cid, index in cb.message_indices.items():
                chunk_index.message_index_offsets[cid] = (
                    message_index_start_offset + builder.count)
                index.write(builder)
        chunk_index.message_index_length = builder.count
        self._Writer__flush()
        self._Writer__chunk_indices.append(chunk_index)
        cb.reset()

    def add_messages(self, channel_ids: list[int], times_ns: list[int],
                     payloads: list[bytes]) -> None:
        """``add_message`` for each (channel, log time = publish time, payload), in order."""
        if not self._private_ok:
            for cid, t, data in zip(channel_ids, times_ns, payloads):
                self.add_message(channel_id=cid, log_time=t, data=data, publish_time=t)
            return
        cb, st = self._Writer__chunk_builder, self._Writer__statistics
        finalize, limit = self._Writer__finalize_chunk, self._Writer__chunk_size
        if not payloads:
            return
        # file statistics do not depend on chunk boundaries: update them in bulk
        t_min, t_max = min(times_ns), max(times_ns)
        if st.message_count == 0 or t_min < st.message_start_time:
            st.message_start_time = t_min
        st.message_end_time = max(st.message_end_time, t_max)
        counts = st.channel_message_counts
        for cid in channel_ids:
            counts[cid] += 1
        st.message_count += len(payloads)
        # the chunk's bookkeeping, kept in locals and written back around finalisation
        pack = MESSAGE_HEAD.pack
        opcode = int(Opcode.MESSAGE)
        indices = cb.message_indices
        buf = cb.record_writer._buffer
        pos = buf.tell()
        c_start, c_end, c_num = cb.message_start_time, cb.message_end_time, cb.num_messages
        for cid, t, data in zip(channel_ids, times_ns, payloads):
            if c_num == 0 or t < c_start:
                c_start = t
            if t > c_end:  # noqa: PLR1730 - a compare is cheaper than max() here
                c_end = t
            index = indices.get(cid)
            if index is None:
                index = indices[cid] = _PackedMessageIndex(cid)
            index.records.append((t, pos))
            c_num += 1
            size = len(data)
            buf.write(pack(opcode, 22 + size, cid, 0, t, t))
            buf.write(data)
            pos += 31 + size  # 9-byte record header + 22 bytes of fields + payload
            if pos > limit:
                cb.message_start_time, cb.message_end_time = c_start, c_end
                cb.num_messages = c_num
                finalize()
                buf = cb.record_writer._buffer
                pos = buf.tell()
                c_start, c_end = cb.message_start_time, cb.message_end_time
                c_num = cb.num_messages
        cb.message_start_time, cb.message_end_time, cb.num_messages = c_start, c_end, c_num


    def add_record_block(self, channel_ids: list[int], times_ns: np.ndarray,
                         records: np.ndarray, record_lengths: np.ndarray) -> None:
        """n samples x k topics of complete Message records, sample-major.

        ``records`` (n, R) uint8 holds, per sample, the k Message records (header and
        payload) of ``channel_ids`` in order, of fixed sizes ``record_lengths`` (k,);
        ``times_ns`` is (n,) (one log time per sample) or (n, k) (per message). Bytes,
        indexes, statistics and chunk boundaries equal those of ``add_message`` called for
        sample 0 topics 0..k-1, then sample 1, and so on (tested).
        """
        t = np.asarray(times_ns, dtype=np.int64)
        n, k = t.shape[0], len(channel_ids)
        if n == 0 or k == 0:
            return
        # per-message log times, sample-major: (n,) shared by the row, or (n, k)
        msg_t = (np.repeat(t, k) if t.ndim == 1 else t.reshape(-1))
        rec = np.asarray(record_lengths, dtype=np.int64)
        row = int(rec.sum())
        starts = (np.arange(n, dtype=np.int64)[:, None] * row
                  + np.concatenate([[0], np.cumsum(rec)[:-1]])[None, :]).reshape(-1)
        ends = starts + np.tile(rec, n)
        flat = np.ascontiguousarray(records).reshape(-1)
        if not self._private_ok:
            data = [flat[a + MESSAGE_HEAD.size:b].tobytes()
                    for a, b in zip(starts.tolist(), ends.tolist())]
            self.add_messages([c for _ in range(n) for c in channel_ids], msg_t.tolist(), data)
            return
        cb, st = self._Writer__chunk_builder, self._Writer__statistics
        finalize, limit = self._Writer__finalize_chunk, self._Writer__chunk_size
        msg_cid = np.tile(np.asarray(channel_ids, dtype=np.int64), n)
        # file statistics (bulk)
        t_min, t_max = int(msg_t.min()), int(msg_t.max())
        if st.message_count == 0 or t_min < st.message_start_time:
            st.message_start_time = t_min
        st.message_end_time = max(st.message_end_time, t_max)
        for cid in channel_ids:
            st.channel_message_counts[cid] += n
        st.message_count += n * k
        distinct = len(set(channel_ids)) == k
        first = 0
        total = n * k
        while first < total:
            buf = cb.record_writer._buffer
            pos = buf.tell()
            base = int(starts[first])
            # mcap finalises right after the first message that takes the chunk past limit
            over = int(np.searchsorted(ends, base + (limit - pos), side="right"))
            last = min(over + 1, total)  # messages [first, last) go into this chunk
            seg = slice(first, last)
            buf.write(memoryview(flat[base:int(ends[last - 1])]))
            seg_t = msg_t[seg]
            indices = cb.message_indices
            if distinct:
                # message m of the block is topic m % k: one strided slice per channel, in
                # the order the channels first appear in this chunk (as mcap's dict has it)
                for m0 in range(first, min(first + k, last)):
                    cid = channel_ids[m0 % k]
                    index = indices.get(cid)
                    if not isinstance(index, _PackedMessageIndex):
                        index = indices[cid] = _PackedMessageIndex(
                            cid, index.records if index is not None else None)
                    index.add_block(msg_t[m0:last:k], starts[m0:last:k] - base + pos)
            else:
                offsets = (starts[seg] - base + pos).tolist()
                for cid, ti, off in zip(msg_cid[seg].tolist(), seg_t.tolist(), offsets):
                    index = indices.get(cid)
                    if index is None:
                        index = indices[cid] = _PackedMessageIndex(cid)
                    index.records.append((ti, off))
            s_min, s_max = int(seg_t.min()), int(seg_t.max())
            if cb.num_messages == 0 or s_min < cb.message_start_time:
                cb.message_start_time = s_min
            cb.message_end_time = max(cb.message_end_time, s_max)
            cb.num_messages += last - first
            if buf.tell() > limit:
                finalize()
            first = last

"""The mcap private-API boundary (qpsfly/telemetry/mcap_compat.py) against installed mcap."""

from __future__ import annotations

import io
import json
from importlib.metadata import version

import numpy as np
import zstandard
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from qpsfly.telemetry.encoding import ERROR_T as _ERROR_T
from qpsfly.telemetry.encoding import ROTOR_T as _ROTOR_T
from qpsfly.telemetry.encoding import STATE_T as _STATE_T
from qpsfly.telemetry.fastjson import SampleRecordEncoder
from qpsfly.telemetry.mcap_compat import (
    PRIVATE_ATTRIBUTES,
    BatchWriter,
    fast_zstd_compressor,
    missing_private_api,
)


def test_installed_mcap_has_the_private_api_the_batched_writer_uses():
    """Fails loudly on an mcap whose Writer internals changed: the log writer would fall
    back to the public (slow) add_message; update mcap_compat.py to the new internals."""
    missing = missing_private_api()
    assert not missing, (f"mcap {version('mcap')} lacks private API that "
                         f"qpsfly/telemetry/mcap_compat.py relies on: {', '.join(missing)}")
    w = BatchWriter(io.BytesIO(), compression=CompressionType.ZSTD)
    assert w._private_ok and w._own_finalize  # the fast paths are the ones taken
    assert "_Writer__finalize_chunk" in PRIVATE_ATTRIBUTES
    assert hasattr(Writer, "_Writer__finalize_chunk")  # the method BatchWriter overrides


def test_fallback_without_the_private_api_writes_the_same_file():
    rng = np.random.default_rng(2)
    cids = rng.integers(1, 3, size=500).tolist()
    times = np.sort(rng.integers(0, 10**9, size=500)).tolist()
    payloads = [b'{"k":%d}' % k for k in range(500)]
    outputs = []
    for fallback in (False, True):
        buf = io.BytesIO()
        w = BatchWriter(buf, chunk_size=2048, compression=CompressionType.ZSTD,
                        index_types=IndexType.CHUNK | IndexType.MESSAGE, enable_data_crcs=True)
        if fallback:  # as on an mcap without the private state
            w._private_ok = w._own_finalize = False
        w.start(profile="qpsfly", library="test")
        sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
        for k in (1, 2):
            w.register_channel(topic=f"/t{k}", message_encoding="json", schema_id=sid)
        w.add_messages(cids, times, payloads)
        w.finish()
        outputs.append(buf.getvalue())
    assert outputs[0] == outputs[1]


def _chunk_contents(data: bytes) -> list[bytes]:
    return [zstandard.decompress(r.data, max_output_size=r.uncompressed_size)
            for r in StreamReader(io.BytesIO(data), emit_chunks=True).records
            if isinstance(r, Chunk)]



def test_batched_writer_output_is_byte_identical_to_mcap_add_message():
    rng = np.random.default_rng(11)
    cids = rng.integers(1, 4, size=3000).tolist()
    times = np.sort(rng.integers(0, 10**10, size=3000)).tolist()
    payloads = [b'{"v":%d}' % rng.integers(0, 10**int(rng.integers(1, 12))) for _ in cids]
    outputs = []
    for cls in (Writer, BatchWriter):
        buf = io.BytesIO()
        w = cls(buf, chunk_size=4096, compression=CompressionType.ZSTD,
                index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
                enable_data_crcs=True)
        w.start(profile="qpsfly", library="test")
        sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
        for k in range(1, 4):
            w.register_channel(topic=f"/t{k}", message_encoding="json", schema_id=sid)
        if cls is Writer:
            for c, t, d in zip(cids, times, payloads):
                w.add_message(channel_id=c, log_time=t, data=d, publish_time=t)
        else:
            w.add_messages(cids[:1000], times[:1000], payloads[:1000])
            for c, t, d in zip(cids[1000:1500], times[1000:1500], payloads[1000:1500]):
                w.add_messages([c], [t], [d])
            w.add_messages(cids[1500:], times[1500:], payloads[1500:])
        w.finish()
        outputs.append(buf.getvalue())
    assert outputs[0] == outputs[1]


def test_bulk_record_block_is_byte_identical_to_mcap_add_message():

    rng = np.random.default_rng(5)
    n = 700
    t = np.cumsum(rng.integers(1, 40_000_000, size=n)).astype(np.int64)
    values = [rng.normal(size=(n, 13)) * 50, rng.normal(size=(n, 4)), rng.normal(size=(n, 8))]
    values[1][7, 2] = np.nan  # a null on a nullable topic stays in the bulk path
    templates = [_STATE_T, _ERROR_T, _ROTOR_T]
    outputs = []
    for mode in ("reference", "bulk"):
        buf = io.BytesIO()
        w = (Writer if mode == "reference" else BatchWriter)(
            buf, chunk_size=5000, compression=CompressionType.ZSTD,
            index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
            enable_data_crcs=True)
        w.start(profile="qpsfly", library="test")
        sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
        cids = [w.register_channel(topic=f"/t{k}", message_encoding="json", schema_id=sid)
                for k in range(3)]
        enc = SampleRecordEncoder(templates, cids, nullable=[True] * 3)
        records = enc.encode(t, values)
        assert records is not None
        if mode == "reference":
            ends = np.cumsum(np.tile(enc.record_lengths, n))
            starts = ends - np.tile(enc.record_lengths, n)
            flat = records.reshape(-1)
            for m, (a, b) in enumerate(zip(starts, ends)):
                w.add_message(channel_id=cids[m % 3], log_time=int(t[m // 3]),
                              data=flat[a + 31:b].tobytes(), publish_time=int(t[m // 3]))
        else:
            for lo, hi in ((0, 1), (1, 250), (250, 251), (251, n)):
                w.add_record_block(cids, t[lo:hi], records[lo:hi], enc.record_lengths)
        w.finish()
        outputs.append(buf.getvalue())
    assert outputs[0] == outputs[1]
    # and every payload is the JSON it claims to be
    doc = json.loads(records[7, 31 + enc.payload_lengths[0] + 31:][: enc.payload_lengths[1]]
                     .tobytes())
    assert doc["error_m"][2] is None
    np.testing.assert_allclose(doc["error_m"][:2], values[1][7, :2], atol=5.01e-10)


def test_fast_zstd_chunks_hold_the_records_of_mcaps_writer():
    rng = np.random.default_rng(3)
    cids = rng.integers(1, 4, size=4000).tolist()
    times = np.sort(rng.integers(0, 10**10, size=4000)).tolist()
    payloads = [json.dumps({"v": rng.normal(), "k": [int(x) for x in rng.integers(0, 9, 5)]})
                .encode() for _ in cids]
    files = []
    for cls, kw in ((Writer, {}), (BatchWriter, {"compressor": fast_zstd_compressor()})):
        buf = io.BytesIO()
        w = cls(buf, chunk_size=8192, compression=CompressionType.ZSTD,
                index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
                enable_data_crcs=True, **kw)
        w.start(profile="qpsfly", library="test")
        sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
        for k in range(1, 4):
            w.register_channel(topic=f"/t{k}", message_encoding="json", schema_id=sid)
        if cls is Writer:
            for c, t, d in zip(cids, times, payloads):
                w.add_message(channel_id=c, log_time=t, data=d, publish_time=t)
        else:
            w.add_messages(cids, times, payloads)
        w.finish()
        files.append(buf.getvalue())
    reference, fast = files
    assert fast != reference  # other zstd settings ...
    assert _chunk_contents(fast) == _chunk_contents(reference)  # ... the same chunks
    got = [(c.id, m.log_time, m.data) for _, c, m in
           make_reader(io.BytesIO(fast), validate_crcs=True).iter_messages(log_time_order=False)]
    assert got == list(zip(cids, times, payloads))

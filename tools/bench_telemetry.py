"""Benchmark the flight log: logging overhead in the SITL, and `qpsfly check` time.

1. Logging overhead: the same ~130 s (campus-length) timed mission flown by the real SITL
   (`python -m qpsfly sitl --speedup max`) over loopback UDP, with and without `--log`;
   the figure is the wall time from the AUTO command to MISSION_CURRENT COMPLETE, best of
   ``--repeat`` runs each. Target: ratio <= 1.3. Also printed: the SITL process's CPU time
   with and without the log, and the same flight paced at ``--paced-speedup``.
2. The writer alone: the samples of that flight (from the dynamics core) written through
   FlightLog as sim/loop.py does (500 blocks per call), vs the simulation time that
   produced them.
3. `qpsfly check` on the campus-length SITL log: in-process time (read + all checks) and
   the whole command as a subprocess. Target < 3 s.
4. Encoders: the per-sample messages of that flight encoded and written into an in-memory
   MCAP (the writer's zstd settings, the batched adds of mcap_compat) by the compiled
   fixed-width encoder the writer uses (fastjson.py, numba) and by msgspec and orjson
   (one JSON document per message, keys from the record declarations), best of
   ``--repeat``; printed as seconds, ratios to numba, and as a share of the wall time of
   the same flight at ``--speedup max`` without a log. The writer keeps the simpler
   (msgspec/orjson) unless it costs more than 10 % of that flight's wall time.

Usage: python tools/bench_telemetry.py [--repeat N] [--keep DIR] [--encoders-only]
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink import mavutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan

HOME = GeoPoint(32.2333, -110.9504, 740.0)


def campus_length_plan() -> Plan:
    """~150 s: climb, then a zig-zag of 9 legs of 30-50 m at ~2.5 m/s."""
    frame = LocalFrame(HOME)
    p0 = frame.to_enu(HOME)
    offsets = [(0, 0, 0), (0, 0, 15), (40, 0, 15), (40, 35, 18), (0, 35, 18), (0, 70, 20),
               (45, 70, 20), (45, 105, 22), (5, 105, 22), (5, 140, 20), (40, 140, 18)]
    pos = np.array([p0 + np.array(o, float) for o in offsets])
    lengths = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    durations = np.maximum(6.0, lengths / 2.7)
    return Plan(HOME, pos, np.concatenate([[0.0], np.cumsum(durations)]))


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fly_sitl(plan: Plan, sysid: int, log: Path | None, speedup: str = "max"
             ) -> tuple[float, float]:
    """Fly the plan on a fresh SITL; returns (flight wall s, SITL process CPU s)."""
    from qpsfly.protocol.mission_items import plan_to_items

    port = _port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    cmd = [sys.executable, "-m", "qpsfly", "sitl", "--home",
           f"{HOME.lat_deg},{HOME.lon_deg},{HOME.alt_m}", "--out", f"udp:127.0.0.1:{port}",
           "--sysid", str(sysid), "--speedup", speedup, "--gcs-timeout", "0"]
    if log is not None:
        cmd += ["--log", str(log)]
    errfile = open(Path(tempfile.gettempdir()) / f"bench_sitl_{sysid}.err", "w")  # noqa: SIM115
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=errfile,
                            env=dict(os.environ, PYTHONPATH=str(REPO)))
    last_hb = [0.0]

    def recv(types, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if time.monotonic() - last_hb[0] > 0.5:
                gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
                last_hb[0] = time.monotonic()
            m = gcs.recv_match(type=types, blocking=True, timeout=0.1)
            if m is not None and m.get_srcSystem() == sysid:
                return m
        return None

    def command(c, *p):
        p = list(p) + [0.0] * (7 - len(p))
        for _ in range(20):
            gcs.mav.command_long_send(sysid, 1, c, 0, *p)
            ack = recv("COMMAND_ACK", 1.0)
            if ack is not None and ack.command == c and ack.result == 0:
                return
            time.sleep(0.2)
        raise SystemExit(f"command {c} refused")

    try:
        if recv("HEARTBEAT", 30) is None:
            raise SystemExit("no SITL heartbeat")
        items = plan_to_items(plan)
        gcs.mav.mission_count_send(sysid, 1, len(items), 0)
        deadline = time.monotonic() + 90.0  # a cold numba cache compiles for a while
        while True:
            m = recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], 2)
            if m is None:
                if time.monotonic() > deadline:
                    raise SystemExit("upload timed out")
                gcs.mav.mission_count_send(sysid, 1, len(items), 0)
                continue
            if m.get_type() == "MISSION_ACK":
                break
            gcs.mav.send(items[m.seq].to_message(gcs.mav, sysid, 1))
        command(400, 1.0)
        t0 = time.perf_counter()
        command(176, 1.0, 3.0)
        while True:
            m = recv("MISSION_CURRENT", 120)
            if m is None:
                raise SystemExit("mission did not complete")
            if getattr(m, "mission_state", 0) == 5:
                break
        flight = time.perf_counter() - t0
    finally:
        proc.send_signal(signal.SIGINT)
        _, _, usage = os.wait4(proc.pid, 0)  # the child's own CPU time, immune to waiting
        proc.returncode = 0
        gcs.close()
        errfile.close()
    return flight, usage.ru_utime + usage.ru_stime


def writer_only(plan: Plan, out: Path) -> tuple[float, float, float, int]:
    """Simulate the plan in 20 ms blocks (SITL-like), then time logging those samples."""
    from qpsfly.dynamics import (
        PiecewisePolynomial,
        QPSParams,
        SafetyLimits,
        Simulator,
        VehicleState,
    )
    from qpsfly.telemetry import FlightLog

    params = QPSParams()
    pos = plan.positions_enu.copy()
    pos[0, 2] += 0.0
    sim = Simulator(params, limits=SafetyLimits(400.0, 0.35), armed=True,
                    initial_state=VehicleState.at_rest(pos[0], params, hovering=True))
    sim.set_reference(PiecewisePolynomial.from_waypoints(pos, plan.arrival_times_s))
    t0 = time.perf_counter()
    blocks = [sim.advance(20, record_stride=20)
              for _ in range(int(plan.total_time_s / 0.02))]
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    with FlightLog(out, metadata={"limits": {"sample_period_s": "0.02"}},
                   frame=LocalFrame(HOME)) as log:
        t_open = time.perf_counter() - t0  # imports, jsonschema, the encoder kernel (cached)
        t0 = time.perf_counter()
        for k in range(0, len(blocks), 500):  # as sim/loop.py at --speedup max
            chunk = blocks[k:k + 500]

            def cat(name, chunk=chunk):
                return np.concatenate([getattr(b, name) for b in chunk])

            log.block_extrema(
                np.array([round(b.t_s[-1] * 1e9) + 20_000_000 for b in chunk], dtype=np.int64),
                max_rotor_speed_rad_s=np.array([b.max_rotor_speed_rad_s for b in chunk]),
                min_rotor_speed_rad_s=np.array([b.min_rotor_speed_rad_s for b in chunk]),
                max_tracking_error_m=np.array([b.max_tracking_error_m for b in chunk]))
            log.samples(np.rint(cat("t_s") * 1e9).astype(np.int64),
                        position_m=cat("position_m"), velocity_m_s=cat("velocity_m_s"),
                        euler_rad=cat("euler_rad"), omega_rad_s=cat("omega_body_rad_s"),
                        thrust_n=cat("thrust_n"), reference=cat("reference"),
                        rotor_speed_rad_s=cat("rotor_speed_rad_s"),
                        rotor_command_rad_s=cat("rotor_command_rad_s"))
    return t_sim, t_open, time.perf_counter() - t0, log.message_count


def _flight_blocks(plan: Plan) -> list:
    """The dynamics-core blocks (20 ms, one sample each) of the flight, as the SITL has them."""
    from qpsfly.dynamics import (
        PiecewisePolynomial,
        QPSParams,
        SafetyLimits,
        Simulator,
        VehicleState,
    )

    params = QPSParams()
    sim = Simulator(params, limits=SafetyLimits(400.0, 0.35), armed=True,
                    initial_state=VehicleState.at_rest(plan.positions_enu[0], params,
                                                       hovering=True))
    sim.set_reference(PiecewisePolynomial.from_waypoints(plan.positions_enu,
                                                         plan.arrival_times_s))
    return [sim.advance(20, record_stride=20) for _ in range(int(plan.total_time_s / 0.02))]


def encoder_comparison(plan: Plan, repeat: int) -> dict[str, tuple[float, int]]:
    """Seconds (best of ``repeat``) and bytes written for each encoder on the flight's
    per-sample messages (7 topics with /vehicle/gps, plus /safety/extrema)."""
    import io

    from mcap.writer import CompressionType, IndexType

    from qpsfly.telemetry.encoding import EXTREMA_TOPIC, sample_values
    from qpsfly.telemetry.fastjson import SampleRecordEncoder, warm_up
    from qpsfly.telemetry.mcap_compat import BatchWriter, fast_zstd_compressor
    from qpsfly.telemetry.records import (
        RotorSpeedsRecord,
        SafetyExtremaRecord,
        SetpointStateRecord,
        TrackingErrorRecord,
        VehicleStateRecord,
        value_columns,
    )

    blocks = _flight_blocks(plan)
    frame = LocalFrame(HOME)
    mats = []  # (times, extrema times, values incl. the 3 extrema columns) per 500 samples
    for k in range(0, len(blocks), 500):
        chunk = blocks[k:k + 500]

        def cat(name, chunk=chunk):
            return np.concatenate([getattr(b, name) for b in chunk])

        t = np.rint(cat("t_s") * 1e9).astype(np.int64)
        vals, topics = sample_values(
            cat("position_m"), cat("velocity_m_s"), cat("euler_rad"), cat("omega_body_rad_s"),
            cat("thrust_n"), cat("reference"), cat("rotor_speed_rad_s"),
            cat("rotor_command_rad_s"), frame)
        vals[:, -3:] = np.array([[b.max_rotor_speed_rad_s, b.min_rotor_speed_rad_s,
                                  b.max_tracking_error_m] for b in chunk])
        mats.append((t, t + 20_000_000, vals))
    all_topics = [*topics, EXTREMA_TOPIC]

    def new_writer() -> tuple[BatchWriter, io.BytesIO, list[int]]:
        buf = io.BytesIO()
        w = BatchWriter(buf, chunk_size=256 * 1024, compression=CompressionType.ZSTD,
                        index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
                        enable_data_crcs=True, compressor=fast_zstd_compressor())
        w.start(profile="qpsfly", library="bench")
        sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
        cids = [w.register_channel(topic=tp.topic, message_encoding="json", schema_id=sid)
                for tp in all_topics]
        return w, buf, cids

    def run_numba() -> int:
        w, buf, cids = new_writer()
        enc = SampleRecordEncoder([tp.template for tp in all_topics], cids,
                                  nullable=[tp.nullable for tp in all_topics],
                                  time_columns=[0] * len(topics) + [1])
        for t, t_ext, vals in mats:
            records = enc.encode([t, t_ext], [vals])
            stamps = np.concatenate([np.repeat(t[:, None], len(topics), axis=1),
                                     t_ext[:, None]], axis=1)
            w.add_record_block(cids, stamps, records, enc.record_lengths)
        w.finish()
        return len(buf.getvalue())

    # one document per message for the general encoders: (key, start, stop, vector?) of
    # each field, from the record declarations (Foxglove's nested topics written out)
    custom = {r.TOPIC: [(name, c.start, c.stop, c.stop - c.start > 1)
                        for name, c in value_columns(r).items()]
              for r in (VehicleStateRecord, SetpointStateRecord, TrackingErrorRecord,
                        RotorSpeedsRecord, SafetyExtremaRecord)}
    offsets, k = [], 0
    for tp in all_topics:
        offsets.append(k)
        k += tp.n_values

    def documents(t: np.ndarray, t_ext: np.ndarray, vals: np.ndarray):
        for ti, te, row in zip(t.tolist(), t_ext.tolist(), vals.tolist()):
            for tp, o in zip(all_topics, offsets):
                tt = te if tp is EXTREMA_TOPIC else ti
                ts = {"sec": tt // 1_000_000_000, "nsec": tt % 1_000_000_000}
                fields = custom.get(tp.topic)
                if fields is not None:
                    doc = {"timestamp": ts}
                    for name, a, b, vec in fields:
                        doc[name] = row[o + a:o + b] if vec else row[o + a]
                elif tp.topic == "/vehicle/gps":
                    doc = {"timestamp": ts, "frame_id": "gps", "latitude": row[o],
                           "longitude": row[o + 1], "altitude": row[o + 2],
                           "position_covariance": [0] * 9, "position_covariance_type": 0}
                else:
                    p = dict(zip("xyz", row[o:o + 3]))
                    q = dict(zip("xyzw", row[o + 3:o + 7]))
                    doc = ({"timestamp": ts, "frame_id": "world",
                            "pose": {"position": p, "orientation": q}}
                           if tp.topic == "/vehicle/pose" else
                           {"timestamp": ts, "parent_frame_id": "world",
                            "child_frame_id": "base_link", "translation": p, "rotation": q})
                yield tt, doc

    def run_general(encode) -> int:
        w, buf, cids = new_writer()
        for t, t_ext, vals in mats:
            stamps, payloads = [], []
            for tt, doc in documents(t, t_ext, vals):
                stamps.append(tt)
                payloads.append(encode(doc))
            w.add_messages(cids * t.size, stamps, payloads)  # sample-major, as numba
        w.finish()
        return len(buf.getvalue())

    warm_up()
    runners = {"numba (fastjson, the writer's)": run_numba}
    try:
        import msgspec

        runners["msgspec"] = lambda: run_general(msgspec.json.Encoder().encode)
    except ImportError:
        print("msgspec not installed (pip install msgspec): not measured")
    try:
        import orjson

        runners["orjson"] = lambda: run_general(orjson.dumps)
    except ImportError:
        print("orjson not installed (pip install orjson): not measured")
    out = {}
    for name, run in runners.items():
        best, size = math.inf, 0
        for _ in range(repeat):
            t0 = time.perf_counter()
            size = run()
            best = min(best, time.perf_counter() - t0)
        out[name] = (best, size)
    n = sum(t.size for t, _, _ in mats)
    print(f"encoders on the flight's {n} samples x {len(all_topics)} topics "
          f"({n * len(all_topics)} messages), encode + write, best of {repeat}:")
    return out


def print_encoder_figures(figures: dict[str, tuple[float, int]], flight_s: float) -> None:
    base = next(iter(figures.values()))[0]
    for name, (secs, size) in figures.items():
        print(f"  {name:32s} {secs:.3f} s  ({secs / base:5.1f}x numba; "
              f"{100 * secs / flight_s:5.1f} % of the {flight_s:.3f} s flight; "
              f"+{100 * (secs - base) / flight_s:5.1f} % over numba; {size / 1e6:.2f} MB)")
    simpler = min((s for n, (s, _) in figures.items() if not n.startswith("numba")),
                  default=None)
    if simpler is not None:
        extra = (simpler - base) / flight_s
        verdict = ("numba stays (the simpler encoder would cost more than 10 % of a flight)"
                   if extra > 0.10 else "the simpler encoder would do (<= 10 % of a flight)")
        print(f"ENCODER VERDICT: best general encoder costs +{100 * extra:.1f} % of the "
              f"flight's wall time over numba: {verdict}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5,
                    help="flights with and without --log at --speedup max (default 5)")
    ap.add_argument("--keep", type=Path, help="keep the logs in this directory")
    ap.add_argument("--paced-speedup", type=float, default=20.0,
                    help="speed-up of the paced comparison run (default 20)")
    ap.add_argument("--encoders-only", action="store_true",
                    help="only the encoder comparison (and the flights without a log it "
                         "is measured against)")
    args = ap.parse_args()
    plan = campus_length_plan()
    tmp = Path(args.keep or tempfile.mkdtemp(prefix="bench_telemetry_"))
    tmp.mkdir(parents=True, exist_ok=True)
    print(f"mission: {plan.n_waypoints} waypoints, {plan.path_length_m:.0f} m, "
          f"{plan.total_time_s:.1f} s planned (campus length)")

    # warm the numba caches (dynamics and log encoder) and the imports once
    fly_sitl(plan, 90, tmp / "warm.mcap")
    if args.encoders_only:
        flight_s = min(fly_sitl(plan, 91 + k, None)[0] for k in range(args.repeat))
        print(f"SITL --speedup max, flight wall time without --log: best {flight_s:.3f} s")
        print_encoder_figures(encoder_comparison(plan, args.repeat), flight_s)
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
        return 0
    with_log, without = [], []
    for k in range(args.repeat):
        without.append(fly_sitl(plan, 91 + 2 * k, None))
        with_log.append(fly_sitl(plan, 92 + 2 * k, tmp / "campus.mcap"))
    best_with = min(w for w, _ in with_log)
    best_without = min(w for w, _ in without)
    med_with = float(np.median([w for w, _ in with_log]))
    med_without = float(np.median([w for w, _ in without]))
    cpu_with = min(c for _, c in with_log)
    cpu_without = min(c for _, c in without)
    size = (tmp / "campus.mcap").stat().st_size
    print(f"SITL --speedup max, flight wall time without --log: best {best_without:.3f} s "
          f"(runs: {', '.join(f'{w:.3f}' for w, _ in without)})")
    print(f"SITL --speedup max, flight wall time with --log:    best {best_with:.3f} s "
          f"(runs: {', '.join(f'{w:.3f}' for w, _ in with_log)}); log {size / 1e6:.1f} MB")
    print(f"LOGGING OVERHEAD RATIO at --speedup max (with / without --log): "
          f"{best_with / best_without:.2f} best-of-{args.repeat}, "
          f"{med_with / med_without:.2f} median (target <= 1.3)")
    print(f"SITL process CPU (start-up included): {cpu_without:.2f} s without, "
          f"{cpu_with:.2f} s with --log: +{cpu_with - cpu_without:.2f} s")
    paced = args.paced_speedup
    w_paced = fly_sitl(plan, 98, None, str(paced))[0]
    l_paced = fly_sitl(plan, 99, tmp / "paced.mcap", str(paced))[0]
    print(f"LOGGING OVERHEAD RATIO at --speedup {paced:g} (paced): "
          f"{l_paced / w_paced:.2f} ({w_paced:.2f} s without, {l_paced:.2f} s with --log)")

    print_encoder_figures(encoder_comparison(plan, args.repeat), best_without)

    t_sim, t_open, t_write, n_msgs = writer_only(plan, tmp / "writer_only.mcap")
    print(f"writer alone: {n_msgs} messages in {t_write:.3f} s "
          f"({n_msgs / t_write / 1e3:.0f} k msg/s; opening the log {t_open:.2f} s); the "
          f"dynamics producing them took {t_sim:.2f} s; (sim + log) / sim = "
          f"{(t_sim + t_write) / t_sim:.2f}")

    from qpsfly.telemetry.check import check_log
    from qpsfly.telemetry.reader import open_log

    log_path = tmp / "campus.mcap"
    t0 = time.perf_counter()
    log = open_log(log_path)
    report = check_log(log)
    t_check = time.perf_counter() - t0
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "qpsfly", "check", str(log_path)],
                          cwd=REPO, capture_output=True, text=True, check=False)
    t_cmd = time.perf_counter() - t0
    n = sum(log.message_counts.values())
    print(f"QPSFLY CHECK on the campus-length SITL log ({n} messages, "
          f"{len(log.topic('/vehicle/state'))} samples): {t_check:.2f} s in process, "
          f"{t_cmd:.2f} s as a command (exit {proc.returncode}, "
          f"{report.verdict.value.upper()}) (target < 3 s)")
    if not args.keep:
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

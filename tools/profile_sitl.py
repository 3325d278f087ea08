#!/usr/bin/env python3
"""Where the SITL's wall time goes at ``--speedup max`` on the campus mission, by part.

The SITL runs as its own process (as in ``qpsfly demo``), with ``--log``; this process
flies the paper's Table 3 campus mission in AUTO with ``qpsfly fly``'s code and a ground
MCAP log (as ``tools/bench_sitl.py``). In the SITL process every entry point of a part is
wrapped by a timer that charges *exclusive* wall time (``time.perf_counter``; a nested
call's time goes to the inner part) to one of:

* ``physics``: ``Simulator.advance`` (the numba kernel and its SimResult);
* ``vehicle logic``: ``Vehicle.step`` around it, ``handle``, ``poll``, ``may_advance``;
* ``streams/encoding``: which stream is due, snapshots, message building, MAVLink packing;
* ``socket I/O``: ``sendto``/``recvfrom`` and the endpoint's bookkeeping;
* ``logging``: the loop's log batching and every recording call of its log (checks,
  encoding of the occasional topics, and the hand-over to the log writer process, whose
  own CPU time is printed beside the parts);
* ``log hand-over``: pickling a batch and writing it to the writer process's socket;
* ``idle wait``: ``select`` with a timeout (waiting for a packet or the next chunk);
* ``loop``: everything else in ``SitlVehicle._loop``.

It prints the share of each part, the SITL's sim time / wall time of the whole loop, the
wall time of ``SitlVehicle.run`` before and after the loop (warm-up, endpoint and log
writer start; last samples and the log's close), the compiled kernel's part of physics, the ``Simulator.advance`` calls by chunks per call
(how well the quiet stretches are batched), and (with ``--cprofile N``) the N functions
with the most own time under cProfile, which inflates Python-heavy parts relative to the
compiled kernel.

Usage: ``python tools/profile_sitl.py [--repeat 3] [--cprofile 25] [--plan plan.json]``.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PARTS = ("physics", "vehicle logic", "streams/encoding", "socket I/O", "logging",
         "log hand-over", "idle wait", "loop")


# -- the SITL side (child process) ----------------------------------------------------------
class _PartClock:
    """Exclusive wall time per part on the loop's thread: a stack of the parts being run.

    Calls on other threads (a live view's, say) are not charged here.
    """

    def __init__(self) -> None:
        self.total = dict.fromkeys(PARTS, 0.0)
        self.stack = ["loop"]
        self.mark = time.perf_counter()
        self.thread = threading.get_ident()

    def enter(self, part: str) -> None:
        if threading.get_ident() != self.thread:
            return
        now = time.perf_counter()
        self.total[self.stack[-1]] += now - self.mark
        self.stack.append(part)
        self.mark = now

    def leave(self) -> None:
        if threading.get_ident() != self.thread:
            return
        now = time.perf_counter()
        self.total[self.stack.pop()] += now - self.mark
        self.mark = now


def _wrap(owner, name: str, part: str, clock: _PartClock) -> None:
    inner = getattr(owner, name)

    def timed(*args, **kwargs):
        clock.enter(part)
        try:
            return inner(*args, **kwargs)
        finally:
            clock.leave()

    setattr(owner, name, timed)


def _instrument(clock: _PartClock) -> None:
    import select

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    import sim.endpoint
    import sim.loop
    import sim.vehicle
    from qpsfly.dynamics.simulate import Simulator
    from qpsfly.telemetry.log_process import LogProcess
    from qpsfly.telemetry.writer import FlightLog, FlightRecorder

    _wrap(Simulator, "advance", "physics", clock)
    for name in ("step", "handle", "poll", "may_advance"):
        _wrap(sim.vehicle.Vehicle, name, "vehicle logic", clock)
    for name in ("telemetry", "snapshot", "heartbeat"):
        _wrap(sim.vehicle.Vehicle, name, "streams/encoding", clock)
    sim.vehicle.build_message = _timed_function(sim.vehicle.build_message, "streams/encoding",
                                                clock)
    _wrap(mavlink.MAVLink_message, "pack", "streams/encoding", clock)
    for name in ("send_many", "_sendto", "receive"):
        if hasattr(sim.endpoint.MavlinkEndpoint, name):
            _wrap(sim.endpoint.MavlinkEndpoint, name, "socket I/O", clock)
    for name in ("_log_block", "_flush_samples", "_log_events"):
        if hasattr(sim.loop.SitlVehicle, name):
            _wrap(sim.loop.SitlVehicle, name, "logging", clock)
    for name in ("samples", "block_extrema", "mavlink", "event", "violation", "plan", "text",
                 "scene_line", "fence", "terrain_grid"):
        _wrap(FlightRecorder, name, "logging", clock)
    for log_class in (FlightLog, LogProcess):
        _wrap(log_class, "close", "logging", clock)
    _wrap(LogProcess, "_send", "log hand-over", clock)
    real_select = select.select

    def timed_select(r, w, x, timeout=None):
        clock.enter("idle wait" if timeout else "socket I/O")
        try:
            return real_select(r, w, x, timeout)
        finally:
            clock.leave()

    # sendto/recvfrom are C methods of socket objects: counted in the endpoint's methods
    sim.endpoint.select.select = timed_select


def _timed_function(fn, part: str, clock: _PartClock):
    def timed(*args, **kwargs):
        clock.enter(part)
        try:
            return fn(*args, **kwargs)
        finally:
            clock.leave()

    return timed


def child(argv: list[str], out_json: Path, cprofile_out: Path | None) -> int:
    import sim.loop

    clock = _PartClock()
    _instrument(clock)
    sims: list = []
    real_loop = sim.loop.SitlVehicle._loop

    def timed_loop(self, stop):
        clock.total = dict.fromkeys(PARTS, 0.0)
        clock.mark = t0 = time.perf_counter()
        clock.thread = threading.get_ident()
        s0 = self.vehicle.t_s
        try:
            return real_loop(self, stop)
        finally:
            clock.leave()
            clock.stack.append("loop")
            sims.append((self.vehicle.t_s - s0, time.perf_counter() - t0))

    sim.loop.SitlVehicle._loop = timed_loop
    # the whole run's wall time outside the loop: warm-up, endpoint and sinks before it,
    # the last samples and the log's close after it
    outside = {"warm_up": 0.0, "run_s": 0.0, "loop_start": 0.0, "loop_end": 0.0}
    real_run, real_warm_up = sim.loop.SitlVehicle.run, sim.vehicle.Vehicle.warm_up

    def timed_run(self, stop_event=None):
        t0 = time.perf_counter()
        try:
            return real_run(self, stop_event)
        finally:
            outside["run_s"] = time.perf_counter() - t0
            outside["loop_start"] -= t0
            outside["loop_end"] = time.perf_counter() - outside["loop_end"]

    def timed_warm_up(self):
        t0 = time.perf_counter()
        try:
            return real_warm_up(self)
        finally:
            outside["warm_up"] = time.perf_counter() - t0

    def marked_loop(self, stop):
        outside["loop_start"] = time.perf_counter()
        try:
            return timed_loop(self, stop)
        finally:
            outside["loop_end"] = time.perf_counter()

    sim.loop.SitlVehicle.run, sim.vehicle.Vehicle.warm_up = timed_run, timed_warm_up
    sim.loop.SitlVehicle._loop = marked_loop
    # the compiled kernel's share of Simulator.advance
    from qpsfly.dynamics import kernel

    kernel_s = [0.0]
    real_run_strides = kernel.run_strides

    def timed_run_strides(*args):
        t0 = time.perf_counter()
        try:
            return real_run_strides(*args)
        finally:
            kernel_s[0] += time.perf_counter() - t0

    kernel.run_strides = timed_run_strides

    # how much sim time each Vehicle.step covers (a batch of chunks or one chunk)
    batches: dict[int, list[float]] = {}
    from qpsfly.dynamics.simulate import Simulator

    real_advance = Simulator.advance

    def counted_advance(self, n_steps, record_stride=1):
        t0 = time.perf_counter()
        try:
            return real_advance(self, n_steps, record_stride)
        finally:
            entry = batches.setdefault(int(n_steps) // max(1, int(record_stride)), [0, 0.0, 0.0])
            took = time.perf_counter() - t0
            entry[0] += 1
            entry[1] += took
            entry[2] = max(entry[2], took)

    Simulator.advance = counted_advance
    from qpsfly.app.cli import main

    if cprofile_out is not None:
        import cProfile

        prof = cProfile.Profile()
        rc = prof.runcall(main, argv)
        prof.dump_stats(str(cprofile_out))
    else:
        rc = main(argv)
    sim_s, wall_s = sims[-1]
    # the log writer process (its exit is not waited for by the log's close: joined here):
    # its CPU time, spent beside the loop
    import multiprocessing
    import resource

    for child in multiprocessing.active_children():
        child.join()
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    out_json.write_text(json.dumps({"sim_s": sim_s, "wall_s": wall_s, "parts": clock.total,
                                    "batches": batches, "kernel_s": kernel_s[0],
                                    "outside": outside,
                                    "writer_cpu_s": usage.ru_utime + usage.ru_stime}))
    return rc


# -- the ground side -------------------------------------------------------------------------
def _table3_plan():
    sys.path.insert(0, str(REPO / "tools"))
    from bench_sitl import table3_plan  # the benchmark's campus mission

    return table3_plan()


def fly_once(plan, tmp: Path, cprofile: bool) -> dict:
    import qpsfly.mavlink  # noqa: F401  (MAVLink 2 before pymavlink.mavutil)
    from qpsfly.app.fly import FlyMode, FlyStatus, fly
    from qpsfly.mavlink.link import MavlinkLink
    from qpsfly.telemetry import FlightLog

    sys.path.insert(0, str(REPO / "tools"))
    from bench_sitl import free_port

    home = plan.frame.to_geo(plan.positions_enu[0])
    port = free_port()
    out_json = tmp / "parts.json"
    prof = tmp / "sitl.prof"
    # python -S (no site, PYTHONPATH given) measures another checkout with this venv
    cmd = [sys.executable, *(["-S"] if sys.flags.no_site else []),
           str(Path(__file__).resolve()), "--child", str(out_json),
           str(prof) if cprofile else "-", "sitl", "--out", f"udp:127.0.0.1:{port}",
           "--sysid", "93", "--speedup", "max", "--log", str(tmp / "vehicle.mcap"),
           "--home", f"{home.lat_deg},{home.lon_deg},{home.alt_m}"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        with MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
            link.wait_vehicle(60.0)
            ground = FlightLog(tmp / "ground.mcap", metadata={"run": {"bench": "profile"}},
                               frame=plan.frame)
            try:
                result = fly(link, plan, mode=FlyMode.AUTO, timeout_s=600.0, log=ground,
                             progress=False)
            finally:
                ground.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    if result.status is not FlyStatus.COMPLETED:
        raise SystemExit(f"mission FAILED: {result.message}\n{err[-2000:]}")
    data = json.loads(out_json.read_text())
    data["exit_line"] = next((ln for ln in err.splitlines() if "stopped at sim" in ln), "")
    data["prof"] = str(prof) if cprofile else None
    return data


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs (medians are printed)")
    ap.add_argument("--cprofile", type=int, default=0, metavar="N",
                    help="one more run under cProfile; print its top N functions by own time")
    ap.add_argument("--plan", default=None, help="plan.json (default: paper Table 3)")
    args = ap.parse_args()
    import numpy as np

    if args.plan:
        from qpsfly.formats.plan_json import read_plan

        plan = read_plan(args.plan)
    else:
        plan = _table3_plan()
    runs = []
    for _ in range(max(1, args.repeat)):
        with tempfile.TemporaryDirectory() as tmp:
            runs.append(fly_once(plan, Path(tmp), cprofile=False))
    factor = [r["sim_s"] / r["wall_s"] for r in runs]
    print(f"SITL loop at --speedup max, campus mission with --log ({len(runs)} runs, medians):")
    print(f"  sim {np.median([r['sim_s'] for r in runs]):.1f} s in "
          f"{np.median([r['wall_s'] for r in runs]):.3f} s wall -> "
          f"{np.median(factor):.0f}x real time (runs: {', '.join(f'{f:.0f}x' for f in factor)})")
    print(f"  {'part':18s} {'wall s':>8s} {'share':>7s}  {'us per sim s':>12s}")
    for part in PARTS:
        secs = [r["parts"][part] for r in runs]
        share = [r["parts"][part] / r["wall_s"] for r in runs]
        per_sim = [r["parts"][part] / r["sim_s"] * 1e6 for r in runs]
        print(f"  {part:18s} {np.median(secs):8.3f} {100 * np.median(share):6.1f}%  "
              f"{np.median(per_sim):12.0f}")
    writer = [r["writer_cpu_s"] / r["sim_s"] * 1e6 for r in runs]
    print(f"  the log writer process beside the loop (CPU time, not in the parts above): "
          f"{np.median(writer):.0f} us per sim s")
    print(f"  exit line of the last run: {runs[-1]['exit_line']}")
    out = [r["outside"] for r in runs]
    print(f"  outside the loop, of SitlVehicle.run's {1e3 * np.median([o['run_s'] for o in out]):.1f} "
          f"ms: {1e3 * np.median([o['loop_start'] for o in out]):.1f} ms before it (the warm-up "
          f"{1e3 * np.median([o['warm_up'] for o in out]):.1f} ms, the endpoint, the log writer's "
          f"fork), {1e3 * np.median([o['loop_end'] for o in out]):.1f} ms after it (the last "
          f"samples, the log's close)")
    print(f"  of physics, the compiled kernel (run_strides): {runs[-1]['kernel_s']:.3f} s, "
          f"{runs[-1]['kernel_s'] / runs[-1]['sim_s'] * 1e6:.0f} us per sim s")
    batches = runs[-1]["batches"]
    print("  Simulator.advance calls of the last run by chunks per call "
          "(calls, wall s, us per chunk, the slowest call in ms):")
    for n_chunks in sorted(batches, key=int):
        calls, secs, slowest = batches[n_chunks]
        print(f"    {int(n_chunks):4d} chunks: {calls:6d} calls, {secs:7.3f} s, "
              f"{secs / (calls * max(1, int(n_chunks))) * 1e6:7.1f}, {slowest * 1e3:6.2f}")
    if args.cprofile:
        import pstats

        with tempfile.TemporaryDirectory() as tmp:
            r = fly_once(plan, Path(tmp), cprofile=True)
            print(f"\ncProfile run (overhead included: {r['sim_s'] / r['wall_s']:.0f}x), "
                  f"top {args.cprofile} by own time:")
            stats = pstats.Stats(r["prof"])
            stats.sort_stats("tottime").print_stats(args.cprofile)
            print(f"the loop's own functions (sim/, qpsfly/telemetry/, qpsfly/dynamics/), "
                  f"top {args.cprofile} by cumulative time:")
            stats.sort_stats("cumulative").print_stats(
                r"sim/|qpsfly/telemetry/|qpsfly/dynamics/", args.cprofile)
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 3 and sys.argv[1] == "--child":
        out, prof = Path(sys.argv[2]), sys.argv[3]
        raise SystemExit(child(sys.argv[4:], out, None if prof == "-" else Path(prof)))
    raise SystemExit(main())

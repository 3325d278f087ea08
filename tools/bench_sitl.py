#!/usr/bin/env python3
"""Benchmark the SITL + ground link over UDP loopback.

Prints

1. the wall time of a campus-length mission flown in AUTO with the SITL at ``--speedup max``
   (the paper's Table 3 waypoints and t_n, or a ``qpsfly plan`` plan.json), *including*
   telemetry and MCAP logging on both sides (vehicle ``--log``, ground ``fly`` log), as a
   ratio to real time (target >= 20x);
2. in the same run, the real-time factor of ``simulate()`` in process (the same 1 kHz
   kernel on the same route, sampled every 20 ms as the SITL logs it; median of runs just
   before and just after the mission), the SITL's own factor over its whole run (sim time
   / wall time from its exit line: start-up, waiting for the ground and the flight), and
   their ratio (target: the SITL at least half as fast as simulate());
3. the wall time of a 500-item mission upload (and download) on loopback (target < 1 s).

Usage: ``python tools/bench_sitl.py [--plan plan.json] [--items 500] [--no-log]
[--repeat N]``. The figures depend on the host's load (printed); nothing here gates a test.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import qpsfly.mavlink  # noqa: F401  (MAVLink 2 before pymavlink.mavutil)
from qpsfly.app.fly import FlyMode, FlyStatus, fly
from qpsfly.formats.plan_json import read_plan
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.mavlink.link import MavlinkLink
from qpsfly.mavlink.mission import MissionClient
from qpsfly.plan import Plan
from qpsfly.protocol.mission_items import plan_to_items

REPO = Path(__file__).resolve().parents[1]
TABLE3 = [  # latitude, longitude, AMSL, t_n (paper Table 3)
    (32.2318344, -110.9543101, 753, 0.0), (32.2320113, -110.9540943, 756, 9.6),
    (32.2320203, -110.9540836, 757, 13.0), (32.2320293, -110.9540730, 758, 16.3),
    (32.2320383, -110.9540624, 759, 23.1), (32.2330393, -110.9528838, 759, 48.7),
    (32.2330483, -110.9528731, 760, 52.0), (32.2336525, -110.9521617, 762, 69.6),
    (32.2342206, -110.9514927, 762, 88.0), (32.2380538, -110.9486297, 758, 150.4),
]
ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)


def table3_plan() -> Plan:
    a = np.array(TABLE3)
    x, y, z = LocalFrame(ORIGIN).geodetic_to_enu(a[:, 0], a[:, 1], a[:, 2])
    return Plan(origin=ORIGIN, positions_enu=np.stack([x, y, z], axis=1),
                arrival_times_s=a[:, 3])


def many_item_plan(n_items: int, start: GeoPoint) -> Plan:
    """A zig-zag plan of at least ``n_items`` items (legs of ~3 m) from ``start``."""
    n_legs = max(1, -(-(n_items - 1) // 2))
    frame = LocalFrame(start)
    p0 = frame.to_enu(start)
    k = np.arange(n_legs + 1)
    pos = p0 + np.stack([3.0 * k, 2.0 * (k % 2), 5.0 + 0.0 * k], axis=1)
    pos[0] = p0
    return Plan(origin=start, positions_enu=pos, arrival_times_s=4.0 * k)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_sitl(port: int, sysid: int, home: GeoPoint, log: Path | None) -> subprocess.Popen:
    # python -S (no site, PYTHONPATH given) measures another checkout with this venv
    cmd = [sys.executable, *(["-S"] if sys.flags.no_site else []), "-m", "qpsfly", "sitl",
           "--out", f"udp:127.0.0.1:{port}",
           "--sysid", str(sysid), "--speedup", "max",
           "--home", f"{home.lat_deg},{home.lon_deg},{home.alt_m}"]
    if log is not None:
        cmd += ["--log", str(log)]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)


def stop(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err


_EXIT_LINE = re.compile(r"stopped at sim ([0-9.]+) s after ([0-9.]+) s wall")


def simulate_factor(plan: Plan, repeats: int = 3) -> float:
    """Median real-time factor of ``simulate()`` on the plan's route (1 kHz, 20 ms samples)."""
    from qpsfly.dynamics import PiecewisePolynomial, QPSParams, simulate

    params = QPSParams.compose()
    traj = PiecewisePolynomial.from_waypoints(plan.positions_enu, plan.arrival_times_s)
    t_end = float(plan.total_time_s)
    simulate(params, traj, t_end_s=1.0, record_stride=20)  # compiled / loaded
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        simulate(params, traj, t_end_s=t_end, record_stride=20)
        times.append(time.perf_counter() - t0)
    return t_end / float(np.median(times))


def load() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def bench_mission(plan: Plan, with_log: bool, tmp: Path) -> dict | None:
    home = plan.frame.to_geo(plan.positions_enu[0])
    port = free_port()
    vehicle_log = tmp / "vehicle.mcap" if with_log else None
    proc = start_sitl(port, 91, home, vehicle_log)
    try:
        with MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
            link.wait_vehicle(60.0)
            ground_log = None
            if with_log:
                from qpsfly.telemetry import FlightLog

                ground_log = FlightLog(tmp / "ground.mcap", metadata={"run": {"bench": "sitl"}},
                                       frame=plan.frame)
            try:
                wall0, cpu0 = time.perf_counter(), time.process_time()
                result = fly(link, plan, mode=FlyMode.AUTO, timeout_s=600.0, log=ground_log,
                             progress=False)
                wall, ground_cpu = time.perf_counter() - wall0, time.process_time() - cpu0
            finally:
                if ground_log is not None:
                    ground_log.close()
    finally:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        err = stop(proc)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    # the SITL's whole life (imports, start-up, the flight) and its log writer process
    sitl_cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    if result.status is not FlyStatus.COMPLETED:
        print(f"mission FAILED: {result.message}\n{err[-2000:]}")
        return None
    match = _EXIT_LINE.search(err)
    sitl = float(match.group(1)) / float(match.group(2)) if match else float("nan")
    sizes = ""
    if with_log:
        sizes = (f"; logs: vehicle {vehicle_log.stat().st_size / 1e6:.1f} MB, ground "
                 f"{(tmp / 'ground.mcap').stat().st_size / 1e6:.1f} MB")
    print(f"campus mission: {plan.n_waypoints} waypoints, {plan.path_length_m:.0f} m, "
          f"planned {plan.total_time_s:.1f} s; flown in AUTO at --speedup max"
          f"{' with telemetry + MCAP logging' if with_log else ' (no logs)'}")
    print(f"  vehicle time {result.vehicle_time_s:.1f} s in {wall:.2f} s wall "
          f"(upload, arm, start and completion included) -> "
          f"{result.vehicle_time_s / wall:.1f}x real time; planned duration / wall = "
          f"{plan.total_time_s / wall:.1f}x (target >= 20x){sizes}")
    print(f"  goal distance {result.goal_distance_m:.3f} m, max path deviation "
          f"{result.max_path_deviation_m:.3f} m over {result.n_deviation_samples} position "
          f"reports (50 Hz of wall time at most), waypoints reached "
          f"{len(result.reached_seqs)}/{result.n_waypoints}")
    print(f"  SITL exit line: {match.group(0) if match else '(none)'} -> {sitl:.0f}x")
    print(f"  CPU time: the SITL process and its log writer {sitl_cpu:.2f} s (its whole "
          f"life, imports included); this ground during the flight {ground_cpu:.2f} s")
    return {"sitl": sitl, "flight": result.vehicle_time_s / wall}


def bench_upload(n_items: int) -> None:
    from qpsfly.frames import GeoPoint as Geo

    start = Geo(32.2318344, -110.9543101, 753.0)
    plan = many_item_plan(n_items, start)
    items = plan_to_items(plan)
    port = free_port()
    proc = start_sitl(port, 92, start, None)
    try:
        with MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
            link.wait_vehicle(60.0)
            client = MissionClient(link)
            client.upload(items[:3])  # warm up both ends
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                report = client.upload(items)
                times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            down = client.download()
            t_down = time.perf_counter() - t0
            assert list(down.items) == items, "download differs from upload"
    finally:
        stop(proc)
    print(f"{len(items)}-item upload on loopback: best {min(times):.3f} s, median "
          f"{float(np.median(times)):.3f} s (target < 1 s; {report.retries} retries); "
          f"download {t_down:.3f} s, equal item by item")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plan", default=None, help="plan.json (default: paper Table 3)")
    ap.add_argument("--items", type=int, default=500)
    ap.add_argument("--no-log", action="store_true", help="fly without MCAP logs")
    ap.add_argument("--repeat", type=int, default=3, help="missions flown (medians)")
    args = ap.parse_args()
    plan = read_plan(args.plan) if args.plan else table3_plan()
    print(f"host: {os.cpu_count()} cores, {load()}")
    sim_factors, runs = [simulate_factor(plan)], []
    for _ in range(max(1, args.repeat)):
        with tempfile.TemporaryDirectory() as tmp:
            run = bench_mission(plan, not args.no_log, Path(tmp))
        if run is not None:
            runs.append(run)
        sim_factors.append(simulate_factor(plan))
    if runs:
        sitl = float(np.median([r["sitl"] for r in runs]))
        each = ", ".join(f"{r['sitl']:.0f}x" for r in runs)
        sim = float(np.median(sim_factors))
        print(f"real-time factors (medians of {len(runs)} missions, simulate() of "
              f"{len(sim_factors)} runs between them; {load()}):")
        print(f"  simulate() in process {sim:.0f}x; SITL at --speedup max over its whole "
              f"run {sitl:.0f}x (runs: {each}); "
              f"SITL / simulate() = {sitl / sim:.2f} (target >= 0.5)")
    bench_upload(args.items)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Fault runs: a mission flown by ``qpsfly fly`` through a :class:`LossyRelay`, then checked.

Real processes and sockets throughout: the SITL vehicle, the relay thread, ``qpsfly fly`` and
``qpsfly check`` as subprocesses. ``tools/bench_faults.py`` runs many; the suite a few.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from qpsfly.testing.net import free_udp_port
from qpsfly.testing.relay import LossyRelay
from qpsfly.testing.sitl import SitlProcess

__all__ = ["FaultRun", "fly_through_faults", "run_qpsfly"]


def run_qpsfly(*args: str, timeout_s: float) -> subprocess.CompletedProcess:
    """``python -m qpsfly ARGS`` with captured output."""
    return subprocess.run([sys.executable, "-m", "qpsfly", *args], capture_output=True,
                          text=True, timeout=timeout_s, check=False)


def _tail(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


@dataclass(frozen=True)
class FaultRun:
    """One flight through the relay and what became of it."""

    seed: int
    fly_code: int
    check_code: int
    wall_s: float
    relay_stats: dict
    fly_tail: str
    check_tail: str
    check_failures: tuple[str, ...] = ()

    @property
    def completed(self) -> bool:
        return self.fly_code == 0

    @property
    def passed(self) -> bool:
        return self.check_code == 0


def fly_through_faults(mission: Path | None, plan_path: Path, map_path: Path | None,
                       out: Path, *, seed: int, speedup: str, drop: float, duplicate: float,
                       reorder: float, sysid: int = 41) -> FaultRun:
    """One run: vehicle <-> relay <-> ``qpsfly fly``; then ``qpsfly check`` on the log.

    Without a mission the vehicle starts at its default home (the campus start) with no
    terrain of its own; give ``map_path`` then, or the check cannot measure the clearance
    and the run is inconclusive (``check_code`` 3), not passed.
    """
    plan_s = json.loads(plan_path.read_text())["waypoints"][-1]["t"]
    speed = 1000.0 if speedup == "max" else float(speedup)
    log_path = out / f"run-{seed}.mcap"
    client_port = free_udp_port()
    t0 = time.monotonic()
    with LossyRelay(client_port, drop=drop, duplicate=duplicate, reorder=reorder,
                    seed=seed) as relay:
        vehicle = SitlProcess(relay.vehicle_side_port, sysid, speedup=speedup, mission=mission,
                              log_path=log_path, seed=seed)
        vehicle.start()
        try:
            fly = run_qpsfly("fly", str(plan_path), "--to", f"udpin:127.0.0.1:{client_port}",
                             "--connect-timeout", "60", "--no-progress",
                             "--timeout", f"{plan_s / speed * 3 + 120:.0f}",
                             timeout_s=plan_s / speed * 3 + 300)
        finally:
            vehicle.stop()
        stats = dict(relay.stats)
    wall = time.monotonic() - t0
    map_args = ("--map", str(map_path)) if map_path is not None else ()
    check = run_qpsfly("check", str(log_path), "--plan", str(plan_path), *map_args, timeout_s=300)
    failures = tuple(ln for ln in check.stdout.splitlines() if " FAIL " in f" {ln} ")
    return FaultRun(seed, fly.returncode, check.returncode, wall, stats, _tail(fly.stderr),
                    _tail(check.stdout), failures)

"""``qpsfly demo``: the paper's campus mission end to end, as a new user runs it.

Terrain (synthetic campus LAS, cached) -> elevation map -> plan (A* + timing, of the kind
the mission's ``[planner] trajectory`` names; the other kind is planned too, in process,
for the comparison with the paper and the lower bound T_lb) -> SITL in a separate process,
monitoring the mission's ``[limits]`` -> MAVLink 2 over UDP loopback: upload, arm, AUTO (or
an offboard setpoint stream) -> MCAP log -> ``qpsfly check`` (a row per configured limit)
-> report figures -> a table beside the paper's Table 3 and the paper / full_stop /
non_stop / bound times. Exit 0 only if the flight completed and every check passed.

The same function :func:`run_demo` serves the CLI and the end-to-end test (which passes a
shortened mission).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qpsfly.app.progress import Progress
from qpsfly.app.resources import shipped_mission
from qpsfly.errors import QpsflyError
from qpsfly.formats.plan_json import write_plan
from qpsfly.plan import TrajectoryKind
from qpsfly.testing.net import free_udp_port

__all__ = ["PAPER_TABLE3", "DemoResult", "TrajectoryComparison", "compare_trajectories",
           "run_demo"]

#: The paper's Table 3: lat, lon, AMSL, utm x, utm y, t_n.
PAPER_TABLE3 = (
    (32.2318344, -110.9543101, 753, -368, -162, 0.0),
    (32.2320113, -110.9540943, 756, -348, -143, 9.6),
    (32.2320203, -110.9540836, 757, -347, -142, 13.0),
    (32.2320293, -110.9540730, 758, -346, -141, 16.3),
    (32.2320383, -110.9540624, 759, -345, -140, 23.1),
    (32.2330393, -110.9528838, 759, -234, -29, 48.7),
    (32.2330483, -110.9528731, 760, -233, -28, 52.0),
    (32.2336525, -110.9521617, 762, -166, 39, 69.6),
    (32.2342206, -110.9514927, 762, -103, 102, 88.0),
    (32.2380538, -110.9486297, 758, 166, 527, 150.4),
)


class DemoError(QpsflyError):
    """The demo could not run one of its steps."""


@dataclass(frozen=True)
class TrajectoryComparison:
    """The mission's time four ways, seconds: the paper's Table 3, both trajectory kinds
    planned over the same map under the mission's limits, and the lower bound T_lb.

    Attributes
    ----------
    paper_s : float
        The paper's total (Table 3: its own terrain, drag-free, no kinematic limits).
    full_stop_s, non_stop_s : float or None
        Planned totals of the sigma_3 full-stop legs and the certified minimum-snap curve
        (None: that kind could not be planned, ``notes`` says why).
    bound_s : float
        T_lb of the simplified waypoint polyline under the mission's limits
        (:func:`qpsfly.dynamics.lower_bound.lower_bound_time`, a_max from tilt and thrust).
    flown : TrajectoryKind
        The kind the mission file asks for: the one the SITL flies.
    notes : tuple of str
    """

    paper_s: float
    full_stop_s: float | None
    non_stop_s: float | None
    bound_s: float
    flown: TrajectoryKind
    notes: tuple[str, ...] = ()

    def format(self) -> str:
        """The four times side by side, with each one's ratio to the bound."""
        cols = (("paper", self.paper_s), ("full_stop", self.full_stop_s),
                ("non_stop", self.non_stop_s), ("bound T_lb", self.bound_s))

        def cell(v: float | None, fmt: str) -> str:
            return f"{'-':>12}" if v is None else f"{v:{fmt}}"

        lines = [f"{'':22}" + "".join(f"{name:>12}" for name, _ in cols),
                 f"{'mission time (s)':22}" + "".join(cell(v, '12.1f') for _, v in cols),
                 f"{'ratio to T_lb':22}" + "".join(
                     cell(None if v is None else v / self.bound_s, '12.2f') for _, v in cols)]
        lines.append(f"flown: {self.flown.value} (the mission's [planner] trajectory); the "
                     "paper's time is for its terrain without drag or kinematic limits, T_lb "
                     "ignores drag and corners")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def compare_trajectories(mission, emap, planning, progress=None) -> TrajectoryComparison:
    """Plan the kind of trajectory ``planning`` is not, in process, and bound both.

    ``planning`` is the :class:`~qpsfly.planning.planner.MissionPlanning` of the mission
    file's own kind (the one flown); the other kind is planned over the same map with
    only ``[planner] trajectory`` changed.
    """
    from dataclasses import replace

    from qpsfly.dynamics.lower_bound import lower_bound_time
    from qpsfly.planning.nonstop import allocation_limits
    from qpsfly.planning.planner import plan_mission_detailed

    flown = TrajectoryKind(planning.plan.trajectory)
    other_kind = (TrajectoryKind.NON_STOP if flown is TrajectoryKind.FULL_STOP
                  else TrajectoryKind.FULL_STOP)
    times = {flown: planning.plan.total_time_s}
    notes = []
    try:
        other = plan_mission_detailed(
            replace(mission, planner=replace(mission.planner, trajectory=other_kind)), emap,
            progress=progress)
        times[other_kind] = other.plan.total_time_s
    except QpsflyError as exc:
        notes.append(f"{other_kind.value} not planned: {exc}")
    _, a_max = allocation_limits(planning.settings)
    bound = lower_bound_time(planning.spatial.waypoints_m, mission.limits.kinematic(), a_max)
    return TrajectoryComparison(PAPER_TABLE3[-1][5], times.get(TrajectoryKind.FULL_STOP),
                                times.get(TrajectoryKind.NON_STOP), bound.T_lb, flown,
                                tuple(notes))


@dataclass
class DemoResult:
    """What one demo run produced and whether every check held."""

    out_dir: Path
    outputs: dict[str, Path] = field(default_factory=dict)
    fly_status: str = ""
    check_passed: bool = False
    check_verdict: str = ""  # "pass", "fail" or "inconclusive" (CheckVerdict value)
    plan_total_s: float = float("nan")
    n_legs: int = 0
    path_length_m: float = float("nan")
    wall_s: dict[str, float] = field(default_factory=dict)
    comparison: TrajectoryComparison | None = None

    @property
    def ok(self) -> bool:
        return self.fly_status == "completed" and self.check_passed


# -- small helpers ------------------------------------------------------------------------


def paper_path_length_m() -> float:
    pts = np.array([[r[3], r[4], r[2]] for r in PAPER_TABLE3], dtype=float)
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def format_comparison(plan) -> str:
    """Our waypoints and t_n beside the paper's Table 3, then the totals."""
    geo = plan.geodetic()
    ours = [
        (g[0], g[1], g[2], p[0], p[1], t)
        for g, p, t in zip(geo, plan.positions_enu, plan.arrival_times_s)
    ]
    head = f"{'':>3} {'lat':>11} {'lon':>12} {'AMSL':>6} {'utm x':>8} {'utm y':>8} {'t_n s':>7}"

    def rows(table):
        return [
            f"{n + 1:>3} {r[0]:11.7f} {r[1]:12.7f} {r[2]:6.1f} {r[3]:8.1f} {r[4]:8.1f} {r[5]:7.1f}"
            for n, r in enumerate(table)
        ]

    left, right = [head, *rows(ours)], [head, *rows(PAPER_TABLE3)]
    width = max(len(s) for s in left)
    lines = [f"{'qpsfly (this run)':<{width}}   paper, Table 3"]
    for i in range(max(len(left), len(right))):
        a = left[i] if i < len(left) else ""
        b = right[i] if i < len(right) else ""
        lines.append(f"{a:<{width}}   {b}")
    lines.append("")
    lines.append(f"{'':24}{'qpsfly':>12}{'paper':>12}")
    lines.append(f"{'total mission time (s)':24}{plan.total_time_s:12.1f}{PAPER_TABLE3[-1][5]:12.1f}")
    lines.append(f"{'legs':24}{plan.n_waypoints - 1:12d}{len(PAPER_TABLE3) - 1:12d}")
    lines.append(f"{'path length (m)':24}{plan.path_length_m:12.1f}{paper_path_length_m():12.1f}")
    timed = (f"legs timed by Algorithm 2 for the {plan.control_law.value} law"
             if plan.trajectory is TrajectoryKind.FULL_STOP else
             "one minimum-snap curve, its durations allocated under the limits and certified "
             f"by simulation for the {plan.control_law.value} law")
    lines.append(
        "(the terrain here is the synthetic campus, not the USGS tiles the paper used, so the "
        f"route differs; {timed}; tools/bench_baseline.py runs the paper's own configuration "
        "on this map)"
    )
    return "\n".join(lines)


# -- the run ------------------------------------------------------------------------------


def run_demo(
    *,
    mission_path: Path | None = None,
    out_dir: Path = Path("qpsfly-demo"),
    offboard: bool = False,
    speedup: str = "max",
    report: bool = True,
    quiet_progress: bool = False,
    timeout_s: float | None = None,
    compare: bool = True,
) -> DemoResult:
    """Run the whole pipeline; see the module docstring. Raises QpsflyError on a failed step.

    ``compare`` also plans the trajectory kind the mission does not fly and prints the
    paper / full_stop / non_stop / T_lb times side by side (:func:`compare_trajectories`).

    ``mission_path`` defaults to the shipped campus mission
    (:func:`qpsfly.app.resources.shipped_mission`); ``quiet_progress`` silences the stage
    progress, not the report on stdout.
    """
    from qpsfly.mission import load_mission
    from qpsfly.planning.export import format_table3
    from qpsfly.planning.planner import plan_mission_detailed

    if mission_path is None:
        mission_path = shipped_mission()
    ui = Progress(quiet=quiet_progress)
    say = ui.say
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out_dir=out_dir)
    mission = load_mission(mission_path)
    say(f"qpsfly demo: mission {mission.name!r} ({mission_path})")

    # 1-2. terrain + plan
    t0 = time.perf_counter()
    from qpsfly.terrain import build_mission_map

    ui.prefix = "  terrain: "
    emap = build_mission_map(mission, progress=ui)
    map_path = out_dir / "map.npz"
    emap.save(map_path)
    result.outputs["map"] = map_path
    result.wall_s["terrain"] = time.perf_counter() - t0
    ny, nx = emap.shape
    say(f"[1/5] terrain: {nx} x {ny} cells at {emap.resolution:g} m, expanded by "
        f"{emap.clearance:g} m -> {map_path}  ({result.wall_s['terrain']:.1f} s)")

    t0 = time.perf_counter()
    ui.prefix = "  plan: "
    planning = plan_mission_detailed(mission, elevation_map=emap, progress=ui)
    ui.close()
    plan = planning.plan
    plan_path = out_dir / "plan.json"
    write_plan(plan, plan_path)
    result.outputs["plan"] = plan_path
    from qpsfly.formats.qgc_plan import write_qgc_plan
    from qpsfly.formats.wpl import write_wpl

    wpl_path, qgc_path = out_dir / "plan.waypoints", out_dir / "plan.plan"
    write_wpl(plan, wpl_path, acceptance_radius_m=mission.safety.delta_m)
    write_qgc_plan(plan, qgc_path, acceptance_radius_m=mission.safety.delta_m)
    result.outputs["wpl"], result.outputs["qgc_plan"] = wpl_path, qgc_path
    result.wall_s["plan"] = time.perf_counter() - t0
    result.plan_total_s, result.n_legs = plan.total_time_s, plan.n_waypoints - 1
    result.path_length_m = plan.path_length_m
    say(f"[2/5] plan: {plan.n_waypoints} waypoints, {plan.total_time_s:.1f} s, "
        f"{plan.path_length_m:.1f} m, {plan.expansions} A* expansions, control law "
        f"{plan.control_law.value} -> {plan_path}  ({result.wall_s['plan']:.1f} s)")
    say(format_table3(plan))
    if compare:
        t0 = time.perf_counter()
        ui.prefix = "  compare: "
        result.comparison = compare_trajectories(mission, emap, planning, progress=ui)
        ui.close()
        result.wall_s["compare"] = time.perf_counter() - t0
        c = result.comparison
        say(f"      compare: full_stop {_secs(c.full_stop_s)}, non_stop {_secs(c.non_stop_s)}, "
            f"T_lb {c.bound_s:.1f} s under the mission's limits "
            f"({result.wall_s['compare']:.1f} s; table below)")

    # 3. SITL in its own process, ground link over UDP loopback
    port = free_udp_port()
    log_path = out_dir / "run.mcap"
    sitl_out = out_dir / "sitl.txt"
    cmd = [
        sys.executable, "-m", "qpsfly", "sitl",
        "--mission", str(Path(mission_path).resolve()),
        "--out", f"udp:127.0.0.1:{port}",
        "--speedup", speedup,
        "--log", str(log_path),
    ]
    result.outputs["log"], result.outputs["sitl_output"] = log_path, sitl_out
    mode = "offboard" if offboard else "auto"
    t0 = time.perf_counter()
    with open(sitl_out, "wb") as sitl_file:
        proc = subprocess.Popen(cmd, stdout=sitl_file, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        say(f"[3/5] SITL pid {proc.pid}: {' '.join(cmd[2:])}  (output -> {sitl_out}); "
            f"flying in {mode.upper()} over udp:127.0.0.1:{port}")
        try:
            fly_result = _fly(plan, port, mode, timeout_s, quiet_progress, proc, sitl_out)
        finally:
            _stop(proc)
    result.wall_s["flight"] = time.perf_counter() - t0
    result.fly_status = fly_result.status.value
    say(f"      SITL exited {proc.returncode}; flight {fly_result.status.value}: "
        f"{fly_result.message} ({fly_result.vehicle_time_s:.1f} s vehicle time in "
        f"{fly_result.wall_s:.1f} s wall)")
    if proc.returncode not in (0, -signal.SIGINT):
        raise DemoError(f"SITL exited with {proc.returncode}: {_tail(sitl_out)}")

    # 4. the log proves the safety conditions
    from qpsfly.telemetry import open_log
    from qpsfly.telemetry.check import TerrainBoxes, check_log

    log = open_log(log_path)
    terrain = TerrainBoxes.from_map(emap, str(map_path))
    check = check_log(log, plan=plan, terrain=terrain)
    result.check_passed = bool(check.passed)  # PASS: every safety condition measured
    result.check_verdict = check.verdict.value
    say(f"[4/5] qpsfly check {log_path} --plan {plan_path} --map {map_path}")
    say(check.format_table())

    # 5. figures
    if report:
        from qpsfly.telemetry.report import write_report

        rep = write_report(log, out_dir / "report", plan=plan, terrain=terrain)
        result.outputs["report"] = out_dir / "report"
        say(f"[5/5] report -> {out_dir / 'report'} ({len(getattr(rep, 'files', ()) or ())} files)")

    say("")
    say(format_comparison(plan))
    if result.comparison is not None:
        say("")
        say(result.comparison.format())
    say("")
    say("outputs:")
    for name, path in result.outputs.items():
        say(f"  {name:<12} {path}")
    verdict = "PASS" if result.ok else "FAIL"
    say(f"demo {verdict}: flight {result.fly_status}, check "
        f"{result.check_verdict.upper() or 'not run'}")
    return result


def _secs(v: float | None) -> str:
    return "not planned" if v is None else f"{v:.1f} s"


def _fly(plan, port: int, mode: str, timeout_s: float | None, quiet: bool,
         proc: subprocess.Popen, sitl_out: Path):
    from qpsfly.app.fly import FlyMode, fly
    from qpsfly.mavlink.link import LinkConnectionError, MavlinkLink

    link = MavlinkLink(f"udpin:127.0.0.1:{port}")
    try:
        link.open()
        deadline = time.monotonic() + 30.0
        while True:  # wait for the first heartbeat, but not for a SITL that has died
            try:
                link.wait_vehicle(0.5)
                break
            except LinkConnectionError:
                if proc.poll() is not None:
                    raise DemoError(f"SITL exited with {proc.returncode} before its first "
                                    f"heartbeat: {_tail(sitl_out)}") from None
                if time.monotonic() > deadline:
                    raise
        return fly(link, plan, mode=FlyMode(mode), timeout_s=timeout_s, progress=not quiet)
    finally:
        link.close()


def _tail(path: Path, n: int = 3) -> str:
    lines = path.read_text(errors="replace").strip().splitlines()
    return " | ".join(lines[-n:]) or "(no output)"


def _stop(proc: subprocess.Popen) -> None:
    """SIGINT (the SITL finishes its log), then SIGKILL if it does not exit."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()

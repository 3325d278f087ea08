"""Full-stop against non-stop under real limits, with and without drag, as ratios to T_lb.

For each mission (the campus, ``missions/ridge.toml`` with ~50 m of climb and of descent
over a ridge, ``missions/hairpin.toml`` with a turn of more than 120 deg around the end of a
wall, made of two waypoint corners of ~85 deg each) and with the mission's drag on and off, it plans twice over the same map, both
under the mission's [limits]:

* ``full_stop``: the paper's sigma_3 legs, each bisected by test(T) (now with the limits);
* ``non_stop``: the certified minimum-snap curve (``[planner] trajectory = "non_stop"``);

and prints T_lb (of the non-stop plan's own waypoint polyline, the mission's limits, no
drag, corners ignored: DESIGN.md), a tighter per-segment bound (each segment takes at
least the longest of its horizontal chord over the speed limit, its climb over the climb
rate and its descent over the descent rate; plus one v / a_max to accelerate), both
times, the ratios, the speed-up of non-stop over full-stop, and the warm planning wall
time with the map given. Benchmarks measure; nothing here gates CI.

    python tools/bench_trajectory.py [--only campus|ridge|hairpin] [--piece-m 10,13,20]
    python tools/bench_trajectory.py --write-scene   # regenerate missions/bench_scene.laz
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "missions" / "bench_scene.laz"
MISSIONS = {
    "campus": REPO / "missions" / "ua_campus.toml",
    "ridge": REPO / "missions" / "ridge.toml",
    "hairpin": REPO / "missions" / "hairpin.toml",
}


def write_scene(path: Path = SCENE) -> None:
    """The ridge/hairpin scene: flat ground at 700 m AMSL, 0..240 x 0..200 m of the campus
    origin's ENU frame, one return per 2 m cell (EPSG:32612); a 50 m ridge across the whole
    width at y 120..130, a 150 m wall at y 40..44 for x < 190 (open at its east end)."""
    import laspy

    from qpsfly.frames import GeoPoint, LocalFrame

    frame = LocalFrame(GeoPoint(32.2333, -110.9504, 0.0))
    x, y = np.meshgrid(np.arange(0.0, 240.0, 2.0) + 0.25, np.arange(0.0, 200.0, 2.0) + 0.25)
    z = np.full(x.shape, 700.0)
    z[(y >= 120.0) & (y < 130.0)] = 750.0
    z[(y >= 40.0) & (y < 44.0) & (x < 190.0)] = 850.0
    e0, n0 = frame.origin_utm
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_crs(frame.crs)
    header.scales = np.array([0.01, 0.01, 0.01])
    header.offsets = np.array([np.floor(e0), np.floor(n0), 0.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = x.ravel() + e0, y.ravel() + n0, z.ravel()
    las.classification = np.where(z.ravel() > 700.0, 6, 2).astype(np.uint8)
    las.write(str(path))


@dataclasses.dataclass(frozen=True)
class Row:
    mission: str
    drag: bool
    T_lb: float
    T_seg: float
    full_stop: float
    non_stop: float
    wall_s: float
    inserted: int
    climb_m: float
    descent_m: float
    max_turn_deg: float
    net_turn_deg: float


def _headings(wp: np.ndarray) -> np.ndarray:
    d = np.diff(wp[:, :2], axis=0)
    d = d[np.linalg.norm(d, axis=1) > 1e-6]
    return d / np.linalg.norm(d, axis=1)[:, None]


def _max_turn_deg(wp: np.ndarray) -> float:
    """Largest heading change at one waypoint, degrees."""
    u = _headings(wp)
    cos = np.clip(np.sum(u[:-1] * u[1:], axis=1), -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).max(initial=0.0))


def _net_turn_deg(wp: np.ndarray) -> float:
    """Heading change from the first leg to the last, degrees (a hairpin: ~180)."""
    u = _headings(wp)
    return float(np.degrees(np.arccos(np.clip(np.dot(u[0], u[-1]), -1.0, 1.0))))


def _segment_bound(wp: np.ndarray, kin, a_max: float) -> float:
    d = np.diff(wp, axis=0)
    per = np.hypot(d[:, 0], d[:, 1]) / kin.horizontal_speed_max_m_s
    per = np.maximum(per, np.clip(d[:, 2], 0, None) / kin.climb_rate_max_m_s)
    per = np.maximum(per, np.clip(-d[:, 2], 0, None) / kin.descent_rate_max_m_s)
    return float(per.sum() + kin.horizontal_speed_max_m_s / a_max)


def run(name: str, path: Path) -> list[Row]:
    from qpsfly.mission import load_mission
    from qpsfly.plan import TrajectoryKind
    from qpsfly.planning.nonstop import allocation_limits
    from qpsfly.planning.planner import plan_mission_detailed
    from qpsfly.planning.temporal import TimingSettings
    from qpsfly.terrain import build_mission_map

    base = load_mission(path)
    emap = build_mission_map(base)
    rows = []
    for drag in (True, False):
        env = base.environment if drag else dataclasses.replace(
            base.environment, drag_n_s_m=0.0, drag_quadratic_n_s2_m2=0.0)
        m = dataclasses.replace(base, environment=env)
        ns_m = dataclasses.replace(m, planner=dataclasses.replace(
            m.planner, trajectory=TrajectoryKind.NON_STOP))
        fs_m = dataclasses.replace(m, planner=dataclasses.replace(
            m.planner, trajectory=TrajectoryKind.FULL_STOP))
        plan_mission_detailed(ns_m, emap)  # warm-up: numba caches, imports
        t0 = time.perf_counter()
        ns = plan_mission_detailed(ns_m, emap)
        wall = time.perf_counter() - t0
        fs = plan_mission_detailed(fs_m, emap)
        wp = ns.plan.positions_enu
        lb = ns.non_stop.allocation.lower_bound
        _, a_max = allocation_limits(TimingSettings.from_mission(ns_m))
        rows.append(Row(name, drag, lb.T_lb, _segment_bound(ns.spatial.waypoints_m,
                                                             m.limits.kinematic(), a_max),
                        fs.plan.total_time_s, ns.plan.total_time_s, wall,
                        ns.non_stop.inserted, lb.climb_m, lb.descent_m, _max_turn_deg(wp),
                        _net_turn_deg(ns.spatial.waypoints_m)))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=sorted(MISSIONS))
    ap.add_argument("--piece-m", default=None, metavar="L1,L2,...",
                    help="non-stop piece lengths to compare, metres (default: the planner's "
                         "PIECE_M); each gets its own table")
    ap.add_argument("--write-scene", action="store_true",
                    help=f"write {SCENE.relative_to(REPO)} and exit")
    args = ap.parse_args(argv)
    if args.write_scene:
        write_scene()
        print(f"wrote {SCENE}")
        return 0
    from qpsfly.mission import load_mission

    lim = load_mission(MISSIONS["campus"]).limits
    print(f"limits: {lim.horizontal_speed_max_m_s:g} m/s horizontal, {lim.climb_rate_max_m_s:g} "
          f"/ {lim.descent_rate_max_m_s:g} m/s up / down, {lim.tilt_max_deg:g} deg tilt (every "
          "mission); drag on = the mission's [environment]")
    head = (f"{'mission':8} {'drag':4} {'climb':>6} {'desc':>6} {'turn':>5} {'net':>5} "
            f"{'T_lb':>7} "
            f"{'T_seg':>7} {'full':>7} {'non':>7} {'full/lb':>7} {'non/lb':>7} {'non/seg':>7} "
            f"{'speedup':>7} {'ins':>4} {'wall s':>6}")
    from qpsfly.planning import nonstop

    try:
        pieces = ([float(x) for x in args.piece_m.split(",")] if args.piece_m
                  else [nonstop.PIECE_M])
    except ValueError:
        ap.error(f"--piece-m {args.piece_m!r}: expected metres, comma-separated")
    names = [args.only] if args.only else list(MISSIONS)
    for piece_m in pieces:
        # the planner's default piece length, for this table (time_non_stop's keyword)
        nonstop.time_non_stop.__kwdefaults__["piece_m"] = piece_m
        print(f"non-stop pieces of at most {piece_m:g} m")
        _table(head, names)
    print("T_lb: the non-stop plan's own polyline, mission limits, no drag, corners ignored; "
          "T_seg: per-segment chord / rate bound of the spatial waypoints; wall: warm "
          "non-stop planning (A* + timing) with the map given; ins: midpoints inserted "
          "for clearance; turn: largest heading change at one waypoint, net: from the first leg "
          "to the last (deg).")
    return 0


def _table(head: str, names: list[str]) -> None:
    print(head)
    print("-" * len(head))
    for name in names:
        for r in run(name, MISSIONS[name]):
            print(f"{r.mission:8} {'on' if r.drag else 'off':4} {r.climb_m:6.1f} "
                  f"{r.descent_m:6.1f} {r.max_turn_deg:5.0f} {r.net_turn_deg:5.0f} "
                  f"{r.T_lb:7.2f} {r.T_seg:7.2f} "
                  f"{r.full_stop:7.2f} {r.non_stop:7.2f} {r.full_stop / r.T_lb:7.3f} "
                  f"{r.non_stop / r.T_lb:7.3f} {r.non_stop / r.T_seg:7.3f} "
                  f"{r.full_stop / r.non_stop:7.2f} {r.inserted:4d} {r.wall_s:6.2f}")


if __name__ == "__main__":
    raise SystemExit(main())

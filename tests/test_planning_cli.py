"""`qpsfly plan`: the campus mission end to end (one slower test), exports, and errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavwp
from test_planning_spatial import (
    ORIGIN,
    dsm_boxes,
    exact_segment_box_distance,
    scene_heights,
    write_scene_las,
)

from qpsfly.app.cli import main
from qpsfly.formats.plan_json import read_plan
from qpsfly.frames import LocalFrame, quantise_enu_for_wire
from qpsfly.mission import load_mission
from qpsfly.planning.temporal import TimingSettings, certify_chain, leg_test

REPO = Path(__file__).resolve().parents[1]
# the paper's configuration (full stops, no drag, no limits): this test times each sigma_3
# leg again; the shipped non-stop campus mission is tested in test_nonstop.py
CAMPUS = REPO / "missions" / "ua_campus_nolimits.toml"


def near_boxes(lo, hi, a, b, reach):
    """Boxes whose xy footprint is within ``reach`` of the segment's xy bounding box."""
    x0, x1 = min(a[0], b[0]) - reach, max(a[0], b[0]) + reach
    y0, y1 = min(a[1], b[1]) - reach, max(a[1], b[1]) + reach
    keep = (hi[:, 0] >= x0) & (lo[:, 0] <= x1) & (hi[:, 1] >= y0) & (lo[:, 1] <= y1)
    return lo[keep], hi[keep]


@pytest.mark.slow
def test_campus_plan_end_to_end(tmp_path):
    env = dict(os.environ, QPSFLY_CACHE=str(tmp_path / "cache"))
    out = tmp_path / "plan.json"
    wpl, qgc, plots = tmp_path / "campus.waypoints", tmp_path / "campus.plan", tmp_path / "png"
    proc = subprocess.run(
        [sys.executable, "-m", "qpsfly", "plan", str(CAMPUS), "-o", str(out), "--wpl", str(wpl),
         "--qgc-plan", str(qgc), "--plot", str(plots)],
        check=False, capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "A* done" in proc.stderr and "timing leg" in proc.stderr  # progress on stderr

    data = json.loads(out.read_text())
    assert set(data) >= {"origin", "waypoints", "legs", "parameters", "control_law", "timings",
                         "expansions"}
    assert set(data["timings"]) == {"terrain_s", "spatial_s", "temporal_s"}
    assert data["control_law"] == "snap_feedforward" and data["expansions"] > 0
    for w in data["waypoints"]:
        assert set(w) == {"lat", "lon", "alt_amsl", "x", "y", "z", "t"}
    for leg in data["legs"]:
        assert {"duration_s", "length_m", "max_rotor_speed", "max_tracking_error"} <= set(leg)
    assert data["parameters"]["weighting"] == "conventional"
    assert data["parameters"]["resolution_m"] == 1.0

    mission = load_mission(CAMPUS)
    plan = read_plan(out)
    np.testing.assert_allclose(plan.positions_enu[0], mission.start_enu, atol=1e-9)
    np.testing.assert_allclose(plan.positions_enu[-1], mission.goal_enu, atol=1e-9)
    assert np.all(np.diff(plan.arrival_times_s) > 0) and plan.arrival_times_s[0] == 0.0
    assert plan.total_time_s < 300

    # Table 3 on stdout: header + one row per waypoint.
    assert "Latitude" in proc.stdout and "utm x" in proc.stdout and "t_n (s)" in proc.stdout
    assert sum(1 for line in proc.stdout.splitlines() if "°" in line) == plan.n_waypoints

    # Every leg passes its own test when re-simulated from rest, and the whole chain flown
    # as one flight holds with the recorded maxima (each leg's span of that flight).
    settings = TimingSettings.from_mission(mission)
    for n, leg in enumerate(plan.legs):
        a, b = plan.positions_enu[n], plan.positions_enu[n + 1]
        assert leg_test(settings, a, b, leg.duration_s).valid, n
    flown = certify_chain(settings, plan.positions_enu, [leg.duration_s for leg in plan.legs])
    assert flown.stretches == (0,) * len(plan.legs) and flown.flights == 1
    for leg, span in zip(plan.legs, flown.legs, strict=True):
        assert span.valid
        assert span.max_rotor_speed_rad_s == pytest.approx(leg.max_rotor_speed, rel=1e-9)
        assert span.max_tracking_error_m == pytest.approx(leg.max_tracking_error, rel=1e-9)
        assert leg.max_rotor_speed <= mission.safety.rotor_speed_max_rad_s
        assert leg.max_tracking_error <= mission.safety.delta_m

    # Collision-free against the campus DSM (exact segment-box distance).
    from qpsfly.terrain import build_mission_map

    emap = build_mission_map(mission, cache_dir=tmp_path / "cache")
    lo, hi = dsm_boxes(emap)
    r = mission.safety.clearance_m
    for a, b in zip(plan.positions_enu[:-1], plan.positions_enu[1:]):
        blo, bhi = near_boxes(lo, hi, a, b, r + 1.0)
        assert exact_segment_box_distance(a, b, blo, bhi).min() >= r - 1e-6

    # Exports: WPL read back by pymavlink, QGC .plan JSON, three PNGs.
    loader = mavwp.MAVWPLoader()
    assert loader.load(str(wpl)) == 2 + 2 * (plan.n_waypoints - 1)  # home, takeoff, 2 per leg
    qgc_doc = json.loads(qgc.read_text())
    assert qgc_doc["fileType"] == "Plan"
    for name in ("path_3d.png", "position.png", "rotor_speeds.png"):
        png = (plots / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


# -- LAS-based missions through the CLI ----------------------------------------------------------


def las_mission(tmp_path, *, wall=False, extra="", start_dz=2.6, name="m") -> Path:
    frame = LocalFrame(ORIGIN)
    rng = np.random.default_rng(11)
    nx, ny, i0, j0 = 40, 34, -10, -8
    heights = scene_heights(rng, nx, ny, 10, [(3, 3), (nx - 4, ny - 4)])
    if wall:
        heights[:, nx // 2 - 1:nx // 2 + 1] = 760.0
    las = tmp_path / f"{name}.las"
    write_scene_las(las, frame, heights, i0, j0, 1.0)
    s = np.array([i0 + 3, j0 + 3, heights[3, 3] + start_dz], float)
    g = np.array([i0 + nx - 4, j0 + ny - 4, heights[ny - 4, nx - 4] + 3.0], float)
    (slat, slon, _), (glat, glon, _) = (frame.enu_to_geodetic(*p) for p in (s, g))
    path = tmp_path / f"{name}.toml"
    path.write_text(
        f"""[mission]
name = "{name}"
origin = [{ORIGIN.lat_deg}, {ORIGIN.lon_deg}, 0.0]
start = [{float(slat):.9f}, {float(slon):.9f}, {s[2]:.3f}]
goal = [{float(glat):.9f}, {float(glon):.9f}, {g[2]:.3f}]
[terrain]
files = ["{las.name}"]
resolution = 1.0
margin = 5.0
{extra}
"""
    )
    return path


def run_cli(argv, capsys):
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code, err, pattern):
    assert code == 2
    lines = [line for line in err.splitlines() if line.startswith("qpsfly: error:")]
    assert len(lines) == 1 and pattern in lines[0], err
    assert "Traceback" not in err


def test_las_mission_plans_and_map_reuse(tmp_path, capsys):
    mission = las_mission(tmp_path)
    out = tmp_path / "plan.json"
    code, stdout, _ = run_cli(["plan", mission, "-o", out, "--workers", "1"], capsys)
    assert code == 0 and out.exists()
    plan = read_plan(out)
    assert plan.timings["terrain_s"] > 0 and "utm y" in stdout
    m = load_mission(mission)
    # The true endpoints, as MAVLink carries them (1e-7 deg, float32 altitude).
    np.testing.assert_allclose(plan.positions_enu[0],
                               quantise_enu_for_wire(m.frame, m.start_enu), atol=1e-9)
    np.testing.assert_allclose(plan.positions_enu[-1],
                               quantise_enu_for_wire(m.frame, m.goal_enu), atol=1e-9)
    assert np.linalg.norm(plan.positions_enu[0] - m.start_enu) < 0.012
    assert plan.arrival_times_s[0] == 0.0 and np.all(np.diff(plan.arrival_times_s) > 0)
    assert [leg.duration_s for leg in plan.legs] == pytest.approx(np.diff(plan.arrival_times_s))

    # The same plan from a saved map (terrain_s = 0), and the paper's Algorithm 2 start.
    from qpsfly.terrain import build_mission_map

    emap = build_mission_map(m)
    lo, hi = dsm_boxes(emap)
    for a, b in zip(plan.positions_enu[:-1], plan.positions_enu[1:]):
        assert exact_segment_box_distance(a, b, lo, hi).min() >= m.safety.clearance_m - 1e-6
    saved = emap.save(tmp_path / "map.npz")
    out2 = tmp_path / "plan2.json"
    code, _, _ = run_cli(["plan", mission, "-o", out2, "--map", saved, "-q"], capsys)
    assert code == 0
    plan2 = read_plan(out2)
    assert plan2.timings["terrain_s"] == 0.0
    np.testing.assert_array_equal(plan2.positions_enu, plan.positions_enu)
    np.testing.assert_array_equal(plan2.arrival_times_s, plan.arrival_times_s)
    out3 = tmp_path / "plan3.json"
    code, _, _ = run_cli(["plan", mission, "-o", out3, "--map", saved, "-q", "--guess", "paper"],
                         capsys)
    assert code == 0
    assert read_plan(out3).parameters["temporal"]["guess"] == "paper"


def test_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    out = tmp_path / "plan.json"
    walled = las_mission(tmp_path, wall=True, extra="[planner]\nmax_altitude_agl = 4.0",
                         name="walled")
    code, _, err = run_cli(["plan", walled, "-o", out], capsys)
    assert_one_line_error(code, err, "unreachable under the max_altitude_agl ceiling")

    budget = las_mission(tmp_path, extra="[planner]\nnode_budget = 200", name="budget")
    code, _, err = run_cli(["plan", budget, "-o", out], capsys)
    assert_one_line_error(code, err, "node budget of 200 nodes exhausted")

    buried = las_mission(tmp_path, start_dz=0.3, name="buried")
    code, _, err = run_cli(["plan", buried, "-o", out], capsys)
    assert_one_line_error(code, err, "start")

    ok = las_mission(tmp_path, name="ok")
    code, _, err = run_cli(["plan", ok, "-o", tmp_path / "nowhere" / "plan.json"], capsys)
    assert_one_line_error(code, err, "does not exist")

    bad_map = tmp_path / "bad.npz"
    bad_map.write_bytes(b"not a zip")
    code, _, err = run_cli(["plan", ok, "-o", out, "--map", bad_map], capsys)
    assert code == 2 and "Traceback" not in err and err.startswith("qpsfly: error:")

    code, _, err = run_cli(["plan", tmp_path / "missing.toml", "-o", out], capsys)
    assert_one_line_error(code, err, "not found")
    assert not out.exists()  # nothing written by any failed run


def test_map_of_other_resolution_or_clearance_is_refused(tmp_path, capsys):
    mission = las_mission(tmp_path, name="res")
    from qpsfly.terrain import build_mission_map

    m = load_mission(mission)
    wrong = build_mission_map(m, clearance=2.0).save(tmp_path / "wrong.npz")
    out = tmp_path / "plan.json"
    code, _, err = run_cli(["plan", mission, "-o", out, "--map", wrong], capsys)
    assert_one_line_error(code, err, "clearance 2 m differs")
    assert not out.exists()

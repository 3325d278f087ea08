"""`qpsfly montecarlo`: seeded runs on a local Dask cluster, Parquet rows, resume, the worst
runs' logs judged by `qpsfly check`, the Wilson interval, a running cluster by its scheduler
address, and one that does not answer."""

from __future__ import annotations

import contextlib
import io
import json
import math
import socket
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.stats import binomtest
from test_planning_cli import las_mission

from qpsfly.app import montecarlo as mc
from qpsfly.app.cli import main
from qpsfly.app.pipeline import run_planning
from qpsfly.formats.plan_json import read_plan, write_plan
from qpsfly.mission import load_mission
from qpsfly.telemetry.check import CheckStatus
from qpsfly.terrain import ElevationMap, build_mission_map

#: A light wind in a little drag and a payload known to 6 % (one sigma, 0.05 kg of 0.8):
#: the hop's plan is timed at the rotor-speed bound, so some runs break it and some do not
#: (4 of the 20 seeds here).
SPREAD = ["--drag-n-s-m", "0.005", "--drag-quadratic-n-s2-m2", "0", "--wind-std-m-s", "1.0",
          "--payload-mass-std-kg", "0.05"]
SPREAD_KW = {"drag_n_s_m": 0.005, "drag_quadratic_n_s2_m2": 0.0, "wind_std_m_s": 1.0,
             "payload_mass_std_kg": 0.05}


def run(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def hop(tmp_path_factory):
    """A 44 m hop over a small LAS scene: mission, its map and its plan."""
    d = tmp_path_factory.mktemp("hop")
    path = las_mission(d, name="hop")
    mission = load_mission(path)
    emap = build_mission_map(mission)
    emap.save(d / "map.npz")
    write_plan(run_planning(mission, elevation_map=emap, workers=1).plan, d / "plan.json")
    return path, d / "plan.json", d / "map.npz"


def mc_args(hop, out, runs, *extra):
    mission, plan, emap = hop
    return ["montecarlo", mission, "--runs", runs, "--plan", plan, "--map", emap, "--out", out,
            "-q", *SPREAD, *extra]


@pytest.fixture(scope="module")
def runs(hop, tmp_path_factory):
    """20 runs on 2 workers; and 12 runs flown in this process and stored as a finished
    task would be, then resumed to 20 on 1 worker."""
    from qpsfly.app.distributed import ChunkStore

    base = tmp_path_factory.mktemp("runs")
    two, one = base / "two", base / "one"
    both = run(mc_args(hop, two, 20, "--workers", 2, "--save-worst", 0))
    mission_path, plan_path, map_path = hop
    mission = load_mission(mission_path)
    setup = mc.build_setup(mission, read_plan(plan_path), ElevationMap.load(map_path),
                           mc.MonteCarloSpread.for_mission(mission, **SPREAD_KW), 0)
    ChunkStore(one / "runs", setup.key, mc.COLUMNS).write(mc.fly_chunk(setup, range(12)))
    resumed = run(mc_args(hop, one, 20, "--workers", 1, "--save-worst", 2))
    return {"two": two, "one": one, "both": both, "resumed": resumed}


def rows_of(folder):
    return pq.read_table(folder / "montecarlo.parquet").to_pylist()


def test_twenty_runs_on_a_local_cluster(runs):
    for name in ("both", "resumed"):
        code, _, err = runs[name]
        assert code == 0, err
    code, out, _ = runs["resumed"]
    rows = rows_of(runs["one"])
    assert [r["seed_index"] for r in rows] == list(range(20))
    # both outcomes occur: the spread matters
    assert 0 < sum(r["passed"] for r in rows) < 20
    # the summary: each condition's failures with its Wilson interval, printed and saved
    summary = json.loads((runs["one"] / "summary.json").read_text())
    by_name = {c["condition"]: c for c in summary["conditions"]}
    failed = sum(not r["rotor_speed_pass"] for r in rows)
    assert by_name["rotor_speed"]["failures"] == failed and by_name["rotor_speed"]["runs"] == 20
    lo, hi = mc.wilson_interval(failed, 20)
    assert by_name["rotor_speed"]["wilson_95"] == pytest.approx([lo, hi])
    assert f"{failed}/20" in out and f"[{lo:.3f}, {hi:.3f}]" in out
    # the hop configures no [limits], no ceiling, no fence: not configured, never 0 failures
    for name in ("horizontal_speed", "tilt", "altitude_agl", "fence"):
        assert by_name[name]["status"] == "not configured" and by_name[name]["runs"] == 0
        assert all(r[f"{name}_pass"] is None for r in rows)
    assert by_name["clearance"]["status"] == "measured"
    png = (runs["one"] / "montecarlo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # inputs drawn per run, within their spread
    winds = np.array([r["wind_east_m_s"] for r in rows])
    assert np.unique(winds).size == 20 and np.all(np.abs(winds) < 5.0)
    assert all(r["task_wall_s"] >= r["run_wall_s"] > 0 for r in rows)


def assert_same_rows(rows_a, rows_b):
    """Every column equal (NaN equal to NaN) but the wall times."""
    assert len(rows_a) == len(rows_b)
    for a, b in zip(rows_a, rows_b):
        assert a.keys() == b.keys()
        for k in a:
            if k in mc.WALL_COLUMNS:
                continue
            same = (a[k] == b[k]) or (isinstance(a[k], float) and math.isnan(a[k])
                                      and math.isnan(b[k]))
            assert same, (a["seed_index"], k, a[k], b[k])


def test_same_seeds_same_rows_on_one_or_two_workers(hop, runs):
    two, one = rows_of(runs["two"]), rows_of(runs["one"])
    assert len(two) == len(one) == 20
    assert_same_rows(two, one)
    # a run's draws depend on (seed, index) only; another seed draws others
    mission = load_mission(hop[0])
    spread = mc.MonteCarloSpread.for_mission(mission, **SPREAD_KW)
    plan = read_plan(hop[1])
    s0, s1 = (mc.build_setup(mission, plan, None, spread, seed) for seed in (0, 1))
    assert mc.draw_inputs(s0, 5).wind_m_s[0] == two[5]["wind_east_m_s"]
    assert mc.draw_inputs(s1, 5).wind_m_s[0] != two[5]["wind_east_m_s"]


def test_rerun_skips_finished_runs(hop, runs, tmp_path):
    _, out, _ = runs["both"]
    assert "20 runs flown" in out and "0 finished before" in out
    _, out, _ = runs["resumed"]
    assert "8 runs flown" in out and "12 finished before" in out
    t0 = time.perf_counter()
    code, out, err = run(mc_args(hop, runs["two"], 20, "--workers", 2, "--save-worst", 0))
    assert code == 0, err
    assert "0 runs flown (0 tasks" in out and "20 finished before" in out
    assert time.perf_counter() - t0 < 10.0  # no cluster was started
    # the chunk files are filed under the mission hash, the seed and the version
    keys = [p.name for p in (runs["two"] / "runs").iterdir()]
    assert len(keys) == 1 and "-seed0-v" in keys[0]


def test_worst_runs_are_logs_that_qpsfly_check_judges(hop, runs, tmp_path):
    rows = {r["seed_index"]: r for r in rows_of(runs["one"])}
    logs = sorted((runs["one"] / "worst").glob("run-*.mcap"))
    assert len(logs) == 2
    worst = mc.worst_indices(list(rows.values()), 2)
    assert [int(p.stem.split("-")[1]) for p in logs] == sorted(worst)
    for log in logs:
        row = rows[int(log.stem.split("-")[1])]
        assert not row["passed"]
        code, out, err = run(["check", log, "--json"])
        report = json.loads(out)
        assert code == 1 and report["verdict"] == "fail", err
        failing = {c["condition"] for c in report["checks"] if c["status"] == "fail"}
        for cond in mc.CONDITIONS:
            if cond.check is not None and row[f"{cond.name}_pass"] is False:
                assert cond.check.value in failing, (cond.name, failing)
            if cond.check is not None and row[f"{cond.name}_pass"] is True:
                assert cond.check.value not in failing, (cond.name, failing)
    # the best run that passed, saved the same way, passes the check
    mission_path, plan_path, map_path = hop
    mission, emap = load_mission(mission_path), ElevationMap.load(map_path)
    setup = mc.build_setup(mission, read_plan(plan_path), emap,
                           mc.MonteCarloSpread.for_mission(mission, **SPREAD_KW), 0)
    best = min((r for r in rows.values() if r["passed"]), key=lambda r: r["worst_violation"])
    flight = mc.fly_run(setup, best["seed_index"])
    again = mc.record_of(setup, flight).values
    assert again["max_rotor_speed_rad_s"] == best["max_rotor_speed_rad_s"]  # deterministic
    path = mc.write_run_log(setup, flight, tmp_path / "best.mcap", mission=mission,
                            elevation_map=emap)
    code, out, err = run(["check", path, "--json"])
    report = json.loads(out)
    assert code == 0 and report["verdict"] == "pass", [
        c for c in report["checks"] if c["status"] == CheckStatus.FAIL.value]


def test_wilson_interval_known_values():
    # textbook values (Wilson 1927; Newcombe 1998, table I) and scipy's implementation
    assert mc.wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert mc.wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert mc.wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    for k, n in ((0, 1), (1, 20), (3, 7), (81, 263), (999, 1000)):
        ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert mc.wilson_interval(k, n) == pytest.approx((ref.low, ref.high), abs=1e-9)
    assert all(math.isnan(v) for v in mc.wilson_interval(0, 0))
    with pytest.raises(ValueError):
        mc.wilson_interval(3, 2)


def test_a_summary_with_an_unbounded_break_writes_valid_json():
    # a diverged run's margin is -inf: summary.json (no nan or inf in JSON) says "-inf"
    cond = mc.CONDITIONS[0]
    broke = mc.ConditionSummary(cond, mc.ConditionStatus.MEASURED, 1, 2, 0.5, 0.09, 0.91,
                                -math.inf)
    unmeasured = mc.ConditionSummary(cond, mc.ConditionStatus.NOT_CONFIGURED, 0, 0,
                                     math.nan, math.nan, math.nan, math.nan)
    doc = mc.MonteCarloSummary(2, (broke, unmeasured), broke).to_dict()
    back = json.loads(json.dumps(doc, allow_nan=False))
    assert back["conditions"][0]["worst_margin"] == "-inf" and back["any"]["fraction"] == 0.5
    assert back["conditions"][1]["worst_margin"] is None
    assert back["conditions"][1]["wilson_95"] == [None, None]


def test_run_seeds_are_spawned_children_by_index():
    children = np.random.SeedSequence(7).spawn(10)
    for i in (0, 3, 9):
        np.testing.assert_array_equal(mc.run_seed_sequence(7, i).generate_state(4),
                                      children[i].generate_state(4))


def test_a_steady_wind_run_in_one_call_is_the_run_stepped_block_by_block(hop):
    mission_path, plan_path, map_path = hop
    mission = load_mission(mission_path)
    spread = mc.MonteCarloSpread.for_mission(mission, **{**SPREAD_KW, "payload_mass_std_kg": 0.15})
    setup = mc.build_setup(mission, read_plan(plan_path), ElevationMap.load(map_path), spread, 0)
    statuses = set()
    for i in (0, 1):  # run 0 tips over (a heavy payload), run 1 flies to the end
        a, b = mc.fly_run(setup, i), mc.fly_run(setup, i, step_each_block=True)
        statuses.add(a.status)
        for name in ("t_ns", "position_m", "reference", "rotor_command_rad_s", "block_end_ns",
                     "block_extrema"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert a.violations == b.violations and a.maxima == b.maxima
    assert statuses == {mc.ExitStatus.COMPLETED, mc.ExitStatus.SINGULAR_ATTITUDE}


def test_clearance_without_terrain_is_not_measured(hop):
    mission_path, plan_path, _ = hop
    mission = load_mission(mission_path)
    setup = mc.build_setup(mission, read_plan(plan_path), None,
                           mc.MonteCarloSpread.for_mission(mission, **SPREAD_KW), 0)
    row = mc.record_of(setup, mc.fly_run(setup, 0)).values
    assert row["clearance_pass"] is None and math.isnan(row["clearance_margin"])
    summary = mc.summarise(setup, [row])
    clearance = next(s for s in summary.conditions if s.condition.name == "clearance")
    assert clearance.status is mc.ConditionStatus.NOT_MEASURED and clearance.runs == 0
    assert "clearance         not measured" in summary.format_table()


def test_a_scheduler_that_does_not_answer_is_one_line_exit_2(hop, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    code, _, err = run(mc_args(hop, tmp_path / "o", 2, "--scheduler",
                                 f"tcp://127.0.0.1:{port}", "--connect-timeout-s", 2))
    assert time.perf_counter() - t0 < 15.0
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("qpsfly: error: scheduler tcp://"), err
    assert "Traceback" not in err


def test_a_running_cluster_by_its_scheduler_address(hop, runs, tmp_path):
    import logging

    from distributed import LocalCluster

    with LocalCluster(n_workers=0, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster:
        address = cluster.scheduler_address
        code, _, err = run(mc_args(hop, tmp_path / "none", 2, "--scheduler", address,
                                   "--connect-timeout-s", 1))
        lines = [line for line in err.splitlines() if line.strip()]
        assert code == 2 and len(lines) == 1 and "no worker joined within 1 s" in lines[0], err
        cluster.scale(1)
        code, out, err = run(mc_args(hop, tmp_path / "o", 3, "--scheduler", address,
                                     "--save-worst", 0))
        assert code == 0, err
        assert "3 runs flown" in out
    here = rows_of(tmp_path / "o")
    assert_same_rows(here, rows_of(runs["one"])[:3])  # the same runs as on the local cluster


def test_a_map_tif_measures_the_runs_as_the_map_npz(hop, tmp_path):
    """--map map.tif (the same LAS): the runs are measured over its window around the plan,
    with the rows of --map map.npz (clearance and AGL measured in both)."""
    mission_path, plan_path, map_path = hop
    las = mission_path.with_name("hop.las")
    code, _, err = run(["terrain", "build", las, "--mission", mission_path,
                        "-o", tmp_path / "map.tif"])
    assert code == 0, err
    rows = {}
    for name, emap in (("npz", map_path), ("tif", tmp_path / "map.tif")):
        code, _, err = run(["montecarlo", mission_path, "--runs", 6, "--plan", plan_path,
                            "--map", emap, "--out", tmp_path / name, "-q", "--workers", 1,
                            "--save-worst", 0, *SPREAD])
        assert code == 0, err
        rows[name] = rows_of(tmp_path / name)
    skip = {"mission_hash", *mc.WALL_COLUMNS}
    for a, b in zip(rows["npz"], rows["tif"], strict=True):
        assert math.isfinite(a["min_clearance_m"]) and math.isfinite(a["max_altitude_agl_m"])
        for key in a:
            if key not in skip:
                same = a[key] == b[key] or (isinstance(a[key], float) and math.isnan(a[key])
                                            and math.isnan(b[key]))
                assert same, key

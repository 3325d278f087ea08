"""`qpsfly batch`: many start/goal pairs over one map on a local Dask cluster; an impossible
pair is a row with its error, the others keep theirs (flown in the SITL and checked with
--fly); a rerun skips finished pairs."""

from __future__ import annotations

import contextlib
import io
import json
import math

import pyarrow.parquet as pq
import pytest
from test_planning_cli import las_mission

from qpsfly.app import batch as bt
from qpsfly.app.cli import main
from qpsfly.app.pipeline import run_planning
from qpsfly.errors import QpsflyError
from qpsfly.formats.plan_json import write_plan
from qpsfly.mission import load_mission
from qpsfly.terrain import build_mission_map


def run(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _pairs_csv(path, mission):
    s, g = mission.start, mission.goal
    row = "{},{:.9f},{:.9f},{:.3f},{:.9f},{:.9f},{:.3f}\n"
    path.write_text(
        "name,start_lat,start_lon,start_alt,goal_lat,goal_lon,goal_alt\n"
        + row.format("there", s.lat_deg, s.lon_deg, s.alt_m, g.lat_deg, g.lon_deg, g.alt_m)
        # 1.1 km north of the goal: off the map
        + row.format("off-map", s.lat_deg, s.lon_deg, s.alt_m, g.lat_deg + 0.01, g.lon_deg,
                     g.alt_m))
    return path


def test_batch_keeps_every_pair_and_the_impossible_one_is_a_row(tmp_path):
    mission_path = las_mission(tmp_path, name="hop")
    mission = load_mission(mission_path)
    pairs = _pairs_csv(tmp_path / "pairs.csv", mission)
    out = tmp_path / "out"
    code, stdout, err = run(["batch", mission_path, pairs, "--workers", 2, "--chunk", 1,
                             "--out", out, "--fly", "-q"])
    assert code == 0, err
    rows = pq.read_table(out / "batch.parquet").to_pylist()
    assert [r["name"] for r in rows] == ["there", "off-map"]
    assert [r["ok"] for r in rows] == [True, False]
    bad = rows[1]
    assert "outside the map" in bad["error"] and "\n" not in bad["error"]
    assert math.isnan(bad["path_length_m"]) and bad["n_waypoints"] is None
    for r in rows[:1]:
        assert r["error"] is None and r["path_length_m"] > 40 and r["duration_s"] > 1
        assert r["plan_wall_s"] > 0 and r["trajectory"] == "full_stop"
        # flown by a SITL process in AUTO, its log checked against the plan and the map:
        # the row holds the verdict `qpsfly check` gives that log
        assert r["fly_status"] == "completed", (r["fly_status"], r["check_failed"])
        log = out / "flights" / f"pair-{r['pair_index']:05d}.mcap"
        assert r["log"] == str(log.resolve())
        plan = tmp_path / "plan.json"
        write_plan(run_planning(mission, elevation_map=build_mission_map(mission),
                                workers=1).plan, plan)
        emap = tmp_path / "map.npz"
        build_mission_map(mission).save(emap)
        code, report, _ = run(["check", log, "--plan", plan, "--map", emap, "--json"])
        report = json.loads(report)
        assert r["check_verdict"] == report["verdict"] in ("pass", "fail"), r
        failed = [c["name"] for c in report["checks"] if c["status"] == "fail"]
        assert r["check_failed"] == ("; ".join(failed) or None)
    assert bad["fly_status"] is None and bad["log"] is None
    assert rows[0]["start_lat"] == pytest.approx(mission.start.lat_deg)
    assert "1/2 pairs planned (2 now, 0 before)" in stdout

    # a rerun finds them all finished
    code, stdout, err = run(["batch", mission_path, pairs, "--workers", 2, "--out", out,
                             "--fly", "-q"])
    assert code == 0, err
    assert "1/2 pairs planned (0 now, 2 before)" in stdout

    # the same pairs as TOML read the same
    toml = tmp_path / "pairs.toml"
    toml.write_text("".join(
        f'[[pair]]\nname = "{p.name}"\nstart = [{p.start.lat_deg!r}, {p.start.lon_deg!r}, '
        f'{p.start.alt_m!r}]\ngoal = [{p.goal.lat_deg!r}, {p.goal.lon_deg!r}, {p.goal.alt_m!r}]\n'
        for p in bt.read_pairs(pairs)))
    assert bt.read_pairs(toml) == bt.read_pairs(pairs)


def test_a_map_tif_plans_the_rows_of_the_map_npz(tmp_path):
    """The same LAS as a map.npz and as a map.tif (read tile by tile, in a corridor around
    each pair, on Dask workers that open the file themselves): the same rows."""
    mission_path = las_mission(tmp_path, name="hop")
    mission = load_mission(mission_path)
    pairs = _pairs_csv(tmp_path / "pairs.csv", mission)
    code, _, err = run(["terrain", "build", tmp_path / "hop.las", "--mission", mission_path,
                        "-o", tmp_path / "map.tif"])
    assert code == 0, err
    build_mission_map(mission).save(tmp_path / "map.npz")
    rows = {}
    for name, fly in (("map.npz", ()), ("map.tif", ("--fly",))):
        out = tmp_path / name.replace(".", "-")
        code, stdout, err = run(["batch", tmp_path / name, pairs, "--mission", mission_path,
                                 "--workers", 2, "--chunk", 1, "--out", out, "-q", *fly])
        assert code == 0, err
        assert "1/2 pairs planned (2 now, 0 before)" in stdout
        rows[name] = pq.read_table(out / "batch.parquet").to_pylist()
    npz, tif = rows["map.npz"], rows["map.tif"]
    assert [r["ok"] for r in tif] == [True, False]
    assert tif[1]["error"] and "\n" not in tif[1]["error"]
    for key in ("path_length_m", "duration_s", "n_waypoints", "expansions", "trajectory"):
        assert tif[0][key] == npz[0][key], key
    assert tif[0]["mission_hash"] != npz[0]["mission_hash"]  # a map of another kind
    # flown, and checked against the map.tif's window around the plan: the verdict of
    # `qpsfly check` against the whole map.tif
    assert tif[0]["fly_status"] == "completed", tif[0]["check_failed"]
    plan = tmp_path / "plan.json"
    write_plan(run_planning(mission, elevation_map=build_mission_map(mission),
                            workers=1).plan, plan)
    code, report, _ = run(["check", tif[0]["log"], "--plan", plan, "--map",
                           tmp_path / "map.tif", "--json"])
    report = json.loads(report)
    assert tif[0]["check_verdict"] == report["verdict"] in ("pass", "fail")
    failed = [c["name"] for c in report["checks"] if c["status"] == "fail"]
    assert tif[0]["check_failed"] == ("; ".join(failed) or None)


def test_a_malformed_pairs_file_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("start_lat,start_lon,start_alt,goal_lat,goal_lon\n1,2,3,4,5\n")
    with pytest.raises(QpsflyError, match="missing columns goal_alt"):
        bt.read_pairs(bad)
    bad.write_text("start_lat,start_lon,start_alt,goal_lat,goal_lon,goal_alt\n1,2,x,4,5,6\n")
    mission_path = las_mission(tmp_path, name="hop")
    code, _, err = run(["batch", mission_path, bad, "--out", tmp_path / "o", "-q"])
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "bad.csv:2" in lines[0], err


def test_a_run_that_stops_part_way_keeps_the_finished_tasks(tmp_path):
    from qpsfly.app.distributed import ChunkStore, dask_client, run_chunks

    store = ChunkStore(tmp_path / "runs", "key", bt.COLUMNS[:2], index_column="pair_index")

    def task(shared, chunk):  # the last chunk fails, as a lost or broken task would
        if 5 in chunk:
            raise RuntimeError("task failed")
        return [{"pair_index": i, "name": f"{shared}{i}"} for i in chunk]

    with dask_client(1) as client, pytest.raises(RuntimeError, match="task failed"):
        run_chunks(client, task, "p", list(range(6)), 2, store.write)
    assert store.finished() == {0, 1, 2, 3}
    assert [r["name"] for r in store.read()] == ["p0", "p1", "p2", "p3"]
    # a stored file that does not read back is named, not a traceback
    (store.dir / "chunk-0000009-0000009-x.parquet").write_bytes(b"not parquet")
    with pytest.raises(QpsflyError, match="chunk-0000009-0000009-x.parquet: unreadable"):
        store.finished()

"""The check registry: every check named, documented and runnable on its own."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from telemetry_v1_flight import WAYPOINTS

from qpsfly.frames import GeoPoint
from qpsfly.plan import Plan
from qpsfly.telemetry import LogError, open_log
from qpsfly.telemetry.check import (
    CHECKS,
    Check,
    CheckLimits,
    CheckStatus,
    TerrainBoxes,
    check_log,
    get_check,
)

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def v1_log():
    return open_log(DATA / "flight_log_v1.mcap")


def test_registry_names_conditions_and_measurements():
    names = [c.name for c in CHECKS]
    assert len(names) == len(set(names)) == 19
    assert names[0] == "sample topics present" and names[-1] == "no /safety/violations"
    for c in CHECKS:
        assert isinstance(c, Check) and c.asserts and c.measures, c.name
        assert get_check(c.name) is c
    with pytest.raises(LogError, match="no check 'nope' \\(checks: sample topics present, "):
        get_check("nope")


def test_each_check_alone_gives_its_rows_of_check_log(v1_log):
    """check_log is exactly the registered checks in order, each called on its own with
    (log, limits, terrain, plan)."""
    report = check_log(v1_log)
    limits = CheckLimits.from_log(v1_log)
    alone = [row for c in CHECKS for row in c(v1_log, limits, None, None)]
    assert tuple(alone) == report.rows
    expected = json.loads((DATA / "flight_log_v1.check.json").read_text())["checks"]
    assert [r.to_dict() for r in alone] == expected
    # the default limits of a check called alone are the log's own
    assert get_check("no NaN")(v1_log) == get_check("no NaN")(v1_log, limits)
    only = check_log(v1_log, checks=[get_check("no /safety/violations")])
    assert [r.name for r in only.rows] == ["no /safety/violations"]
    assert only.rows[0].status is CheckStatus.FAIL and only.rows[0].value == 1.0


def test_checks_take_terrain_and_plan_when_called_alone(v1_log):
    clearance = get_check("clearance")
    logged = clearance(v1_log)[0]
    assert logged.status is CheckStatus.PASS and "terrain /terrain/grid" in logged.detail
    grid = v1_log.topic("/terrain/grid").messages[-1]
    terrain = TerrainBoxes.from_grid_message(grid, source="given")
    given = clearance(v1_log, None, terrain)[0]
    assert given.value == logged.value and "terrain given" in given.detail
    # a plan that puts the last waypoint 2 m away from where the vehicle flew
    plan = Plan(GeoPoint(32.2333, -110.9504, 0.0), WAYPOINTS + [[0, 0, 0], [0, 0, 0], [2, 0, 0]],
                [0.0, 1.5, 3.0])
    rows = get_check("waypoints")(v1_log, None, None, plan)
    assert [r.status for r in rows if r.name.endswith("reached")] == [
        CheckStatus.PASS, CheckStatus.PASS, CheckStatus.FAIL]
    assert all("(--plan)" in r.detail for r in rows if r.name.endswith("reached"))

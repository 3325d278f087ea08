"""A short, seeded version of tools/bench_faults.py: flights through a bad link still pass.

The relay drops 30 %, duplicates 10 % and reorders 20 % of the datagrams both ways; the
vehicle, the relay, ``qpsfly fly`` and ``qpsfly check`` are real processes and sockets.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from test_mavlink_support import short_plan

from qpsfly.formats.plan_json import write_plan
from qpsfly.testing.faults import fly_through_faults

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def campus_map(tmp_path_factory) -> Path:
    """The campus DSM (in the mission origin's frame) around the vehicle's default home, the
    campus start: without terrain the check cannot measure the clearance (inconclusive)."""
    from qpsfly.mission import load_mission
    from qpsfly.terrain import build_mission_map

    path = tmp_path_factory.mktemp("terrain") / "campus.npz"
    mission = Path(__file__).resolve().parents[1] / "missions" / "ua_campus.toml"
    return build_mission_map(load_mission(mission)).save(path)


@pytest.mark.parametrize("seed", [3, 4])
def test_a_flight_through_a_lossy_duplicating_reordering_link_completes_and_checks(
        tmp_path, seed, campus_map):
    plan_path = tmp_path / "plan.json"
    write_plan(short_plan(), plan_path)
    run = fly_through_faults(None, plan_path, campus_map, tmp_path, seed=seed, speedup="5",
                             drop=0.3, duplicate=0.1, reorder=0.2, sysid=70 + seed)
    assert run.relay_stats["dropped"] > 0.2 * run.relay_stats["in"]  # the link was bad
    assert run.relay_stats["duplicated"] > 0 and run.relay_stats["reordered"] > 0
    assert run.completed, run.fly_tail
    assert run.passed, "\n".join([run.check_tail, *run.check_failures])

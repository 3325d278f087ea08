"""A non-stop mission through the mission files: WPL 110 and QGC .plan carry its
NAV_SPLINE_WAYPOINT items (QGC writes them as command 82 SimpleItems) and its
whole-millisecond leg times, so the vehicle rebuilds the certified curve from either."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_spline_mission import FRAME, non_stop_plan

from qpsfly.formats.qgc_plan import read_qgc_plan, write_qgc_plan
from qpsfly.formats.wpl import read_wpl, write_wpl
from qpsfly.protocol.enums import MAV_CMD_NAV_SPLINE_WAYPOINT
from qpsfly.protocol.mission_items import MissionItem, decode_route, plan_to_items


def _same_route(got, want):
    a, b = decode_route(got), decode_route(want)
    # items: home, takeoff, then a speed item and a spline waypoint per leg
    assert a.spline == b.spline == (True,) * ((len(want) - 2) // 2)
    assert a.leg_durations_s == b.leg_durations_s
    assert None not in a.leg_durations_s
    np.testing.assert_array_equal(a.positions_geo, b.positions_geo)
    np.testing.assert_allclose(a.positions_enu(FRAME), b.positions_enu(FRAME), atol=0)


def test_wpl_round_trip_keeps_the_spline_items_exactly(tmp_path):
    plan = non_stop_plan()
    items = plan_to_items(plan)
    path = tmp_path / "ns.waypoints"
    write_wpl(plan, path)
    back = read_wpl(path)
    assert back == items
    assert [int(line.split("\t")[3]) for line in path.read_text().splitlines()[4::2]] == [
        MAV_CMD_NAV_SPLINE_WAYPOINT] * 4
    _same_route(back, items)


def test_a_truncating_wpl_reader_gets_the_same_integers(tmp_path):
    # MAVProxy's wp load converts the file's degrees with int(deg * 1e7)
    path = tmp_path / "ns.waypoints"
    items = plan_to_items(non_stop_plan())
    write_wpl(items, path)
    rows = [line.split("\t") for line in path.read_text().splitlines()[1:]]
    for row, it in zip(rows, items):
        if it.is_global:
            assert (int(float(row[8]) * 1e7), int(float(row[9]) * 1e7)) == (it.x, it.y)


def test_qgc_plan_round_trip_and_qgc_written_spline_items(tmp_path):
    plan = non_stop_plan()
    items = plan_to_items(plan)
    path = tmp_path / "ns.plan"
    write_qgc_plan(plan, path)
    doc = json.loads(path.read_text())
    simple = [e for e in doc["mission"]["items"] if e["command"] == MAV_CMD_NAV_SPLINE_WAYPOINT]
    assert len(simple) == 4 and all(e["type"] == "SimpleItem" for e in simple)
    back = read_qgc_plan(path)
    assert [it.command for it in back] == [it.command for it in items]
    _same_route(back, items)
    # as QGC saves an item typed in its editor: float degrees, params 5-7 the coordinate
    for e in simple:
        e["params"][4] = round(e["params"][4], 7)
        e["params"][5] = round(e["params"][5], 7)
    path.write_text(json.dumps(doc, indent=4))
    _same_route(read_qgc_plan(path), items)


def test_spline_items_without_speed_items_decode_as_untimed_spline_legs():
    items = [it for it in plan_to_items(non_stop_plan()) if it.command != 178]
    items = [MissionItem(**{**it.__dict__, "seq": k}) for k, it in enumerate(items)]
    route = decode_route(items, default_speed_m_s=2.0)
    assert route.spline == (True,) * 4
    assert route.leg_durations_s == (None,) * 4  # never the default speed: not certified
    assert pytest.approx(route.acceptance_radius_m) == (0.35,) * 4

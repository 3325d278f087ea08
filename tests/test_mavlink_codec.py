"""Mission codec: Plan -> items -> WPL / .plan -> items -> decode_route (paper Table 3)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

import qpsfly.mavlink  # noqa: F401  (selects MAVLink 2 before pymavlink loads)
from qpsfly.formats.qgc_plan import QGC_FRAME, read_qgc_plan, write_qgc_plan
from qpsfly.formats.wpl import read_wpl, write_wpl
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.plan import Plan
from qpsfly.protocol.enums import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL_INT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
)
from qpsfly.protocol.mission_items import (
    MissionCodecError,
    MissionItem,
    decode_route,
    plan_to_items,
)

# Paper Table 3: latitude, longitude, AMSL, t_n
TABLE3 = [
    (32.2318344, -110.9543101, 753, 0.0),
    (32.2320113, -110.9540943, 756, 9.6),
    (32.2320203, -110.9540836, 757, 13.0),
    (32.2320293, -110.9540730, 758, 16.3),
    (32.2320383, -110.9540624, 759, 23.1),
    (32.2330393, -110.9528838, 759, 48.7),
    (32.2330483, -110.9528731, 760, 52.0),
    (32.2336525, -110.9521617, 762, 69.6),
    (32.2342206, -110.9514927, 762, 88.0),
    (32.2380538, -110.9486297, 758, 150.4),
]
ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)


def table3_plan() -> Plan:
    frame = LocalFrame(ORIGIN)
    a = np.array(TABLE3)
    x, y, z = frame.geodetic_to_enu(a[:, 0], a[:, 1], a[:, 2])
    return Plan(origin=ORIGIN, positions_enu=np.stack([x, y, z], axis=1),
                arrival_times_s=a[:, 3])


@pytest.fixture(scope="module")
def plan() -> Plan:
    return table3_plan()


def test_items_layout(plan):
    items = plan_to_items(plan)
    assert len(items) == 2 + 2 * (plan.n_waypoints - 1)
    assert [it.seq for it in items] == list(range(len(items)))
    home = items[0]
    assert home.command == MAV_CMD_NAV_WAYPOINT and home.frame == MAV_FRAME_GLOBAL_INT
    assert (home.x, home.y, home.z) == (322318344, -1109543101, 753.0)
    # ArduCopter flies AUTO from the ground only after a takeoff: to the first leg's start
    takeoff = items[1]
    assert takeoff.command == MAV_CMD_NAV_TAKEOFF and takeoff.frame == MAV_FRAME_GLOBAL_INT
    assert (takeoff.x, takeoff.y, takeoff.z) == (home.x, home.y, 753.0)
    for n in range(plan.n_waypoints - 1):
        speed, nav = items[2 + 2 * n], items[3 + 2 * n]
        assert speed.command == MAV_CMD_DO_CHANGE_SPEED
        assert (speed.param1, speed.param3) == (1.0, -1.0)
        assert speed.param2 == pytest.approx(plan.lengths_m[n] / plan.durations_s[n], rel=1e-6)
        assert nav.command == MAV_CMD_NAV_WAYPOINT and nav.param2 == np.float32(0.35)
        assert (nav.x, nav.y) == (round(TABLE3[n + 1][0] * 1e7), round(TABLE3[n + 1][1] * 1e7))


@pytest.mark.parametrize("relative_alt", [False, True])
def test_wpl_round_trip_recovers_table3_times(plan, tmp_path, relative_alt):
    items = plan_to_items(plan, relative_alt=relative_alt)
    path = tmp_path / "m.waypoints"
    write_wpl(items, path)
    back = read_wpl(path)
    assert back == items
    route = decode_route(back)
    t = np.array([row[3] for row in TABLE3])
    assert route.seqs == tuple(range(3, len(items), 2))
    assert route.takeoff_seq == 1  # done at once: the first leg starts at home, on time
    assert len(route.leg_durations_s) == len(t) - 1
    np.testing.assert_allclose(route.leg_durations_s, np.diff(t), atol=1e-3)
    # positions come back to the 1e-7 degree grid and float32 altitude
    np.testing.assert_allclose(route.positions_geo[:, :2], np.array(TABLE3)[1:, :2], atol=1e-9)
    np.testing.assert_allclose(route.positions_geo[:, 2], np.array(TABLE3)[1:, 2], atol=1e-4)
    assert route.acceptance_radius_m == pytest.approx([0.35] * (len(t) - 1))
    enu = route.positions_enu(LocalFrame(ORIGIN))
    np.testing.assert_allclose(enu, plan.positions_enu[1:], atol=0.02)
    if relative_alt:
        assert {it.frame for it in items[3::2]} == {MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
        assert items[1].frame == MAV_FRAME_GLOBAL_RELATIVE_ALT_INT and items[1].z == 0.0
        assert items[3].z == pytest.approx(3.0)


def test_write_wpl_from_plan_directly(plan, tmp_path):
    path = tmp_path / "direct.waypoints"
    write_wpl(plan, path, acceptance_radius_m=0.5, hold_s=1.0)
    items = read_wpl(path)
    assert items == plan_to_items(plan, acceptance_radius_m=0.5, hold_s=1.0)
    assert decode_route(items).hold_s == (1.0,) * (plan.n_waypoints - 1)
    assert path.read_text().startswith("QGC WPL 110\n0\t1\t5\t16\t")  # home is current


@pytest.mark.parametrize("relative_alt", [False, True])
def test_qgc_plan_round_trip(plan, tmp_path, relative_alt):
    items = plan_to_items(plan, relative_alt=relative_alt)
    path = tmp_path / "m.plan"
    write_qgc_plan(items, path)
    doc = json.loads(path.read_text())
    assert doc["fileType"] == "Plan" and doc["version"] == 1
    m = doc["mission"]
    assert (m["firmwareType"], m["vehicleType"]) == (3, 2)
    assert m["plannedHomePosition"] == pytest.approx([32.2318344, -110.9543101, 753.0])
    assert len(m["items"]) == len(items) - 1
    assert m["items"][0]["type"] == "SimpleItem" and len(m["items"][0]["params"]) == 7
    assert [e["doJumpId"] for e in m["items"]] == list(range(1, len(items)))
    # what QGC writes: frames 0 / 3 with their AltitudeMode, never 5 / 6
    nav = m["items"][2]  # [0] the takeoff, [1] the first speed item
    assert nav["frame"] == (3 if relative_alt else 0)
    assert nav["AltitudeMode"] == (1 if relative_alt else 2)
    assert nav["Altitude"] == nav["params"][6] and nav["AMSLAltAboveTerrain"] is None
    assert m["globalPlanAltitudeMode"] == nav["AltitudeMode"]
    assert "AltitudeMode" not in m["items"][1]  # DO_CHANGE_SPEED has no coordinate
    assert m["items"][0]["command"] == MAV_CMD_NAV_TAKEOFF
    assert m["items"][0]["AltitudeMode"] == nav["AltitudeMode"]
    assert (m["cruiseSpeed"], m["hoverSpeed"]) == (10.0, 10.0)  # ArduCopter's WPNAV_SPEED
    back = read_qgc_plan(path)
    assert back == [dataclasses.replace(it, frame=QGC_FRAME.get(it.frame, it.frame))
                    for it in items]
    sent, got = decode_route(items), decode_route(back)
    assert got.seqs == sent.seqs
    np.testing.assert_array_equal(got.positions_geo, sent.positions_geo)
    assert got.leg_durations_s == sent.leg_durations_s
    np.testing.assert_allclose(got.leg_durations_s, plan.durations_s, atol=1e-3)


def test_message_round_trip_int_and_float(plan):
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    for item in plan_to_items(plan)[:5]:
        msg = item.to_message(mav, 1, 1)
        assert msg.get_type() == "MISSION_ITEM_INT"
        # through real bytes on the wire and back
        decoded = mavlink2.MAVLink(None).decode(bytearray(msg.pack(mav)))
        assert MissionItem.from_message(decoded) == item
        # float MISSION_ITEM (what pymavlink mavwp sends): lat/lon as float degrees
        fmsg = mavlink2.MAVLink_mission_item_message(
            1, 1, item.seq, item.frame, item.command, item.current, item.autocontinue,
            item.param1, item.param2, item.param3, item.param4,
            item.x / 1e7 if item.is_global else item.x,
            item.y / 1e7 if item.is_global else item.y, item.z, 0)
        fdecoded = mavlink2.MAVLink(None).decode(bytearray(fmsg.pack(mav)))
        fitem = MissionItem.from_message(fdecoded)
        # float32 degrees hold ~8e-6 deg at 110 deg: the float path loses sub-metre detail
        expected_x = round(float(np.float32(item.x / 1e7)) * 1e7) if item.is_global else item.x
        expected_y = round(float(np.float32(item.y / 1e7)) * 1e7) if item.is_global else item.y
        assert fitem == dataclasses.replace(item, x=expected_x, y=expected_y)
        assert abs(fitem.y - item.y) <= 40 and abs(fitem.x - item.x) <= 20


def test_speed_applies_to_next_nav_only_and_default_speed(plan):
    items = plan_to_items(plan)
    without_second_speed = [it for it in items if it.seq != 4]
    route = decode_route(without_second_speed)
    assert route.leg_durations_s[1] is None
    assert route.leg_durations_s[0] == pytest.approx(9.6, abs=1e-3)
    assert route.leg_durations_s[2] == pytest.approx(3.3, abs=1e-3)
    d = decode_route(without_second_speed, default_speed_m_s=2.0).leg_durations_s[1]
    assert d == pytest.approx(plan.lengths_m[1] / 2.0, abs=2e-3)


def test_decode_rejects_non_global_nav():
    items = [
        MissionItem(0, 5, 16, 0, 1, 0, 0, 0, 0, 322318344, -1109543101, 753.0),
        MissionItem(1, 1, 16, 0, 1, 0, 0, 0, 0, 10, 20, 5.0),  # MAV_FRAME_LOCAL_NED
    ]
    with pytest.raises(MissionCodecError, match="no latitude/longitude"):
        decode_route(items)


def test_zero_length_leg_is_refused():
    p = Plan(origin=ORIGIN, positions_enu=np.array([[0, 0, 700.0], [0, 0, 700.0 + 1e-5]]),
             arrival_times_s=np.array([0.0, 1.0]))
    with pytest.raises(MissionCodecError, match="cannot travel as a speed"):
        plan_to_items(p)


BAD_WPL = {
    "header": "QGC WPL 100\n0\t0\t5\t16\t0\t0\t0\t0\t32.2\t-110.9\t753\t1\n",
    "columns": "QGC WPL 110\n0\t0\t5\t16\t0\t0\t0\t0\t32.2\t-110.9\t753\n",
    "number": "QGC WPL 110\n0\t0\t5\t16\t0\t0\tzero\t0\t32.2\t-110.9\t753\t1\n",
    "seq": "QGC WPL 110\n0\t0\t5\t16\t0\t0\t0\t0\t32.2\t-110.9\t753\t1\n"
           "5\t0\t5\t16\t0\t0\t0\t0\t32.2\t-110.9\t753\t1\n",
    "range": "QGC WPL 110\n0\t0\t5\t16\t0\t0\t0\t0\t132.2\t-110.9\t753\t1\n",
    "nan": "QGC WPL 110\n0\t0\t5\t16\t0\t0\t0\t0\tnan\t-110.9\t753\t1\n",
    "empty": "QGC WPL 110\n",
    "binary": "\x00\x01\x02",
    "command": "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t32.2\t-110.9\t753\t1\n"
               "1\t0\t3\t70000\t0\t0\t0\t0\t32.2\t-110.9\t20\t1\n",
    "frame": "QGC WPL 110\n0\t1\t300\t16\t0\t0\t0\t0\t32.2\t-110.9\t753\t1\n",
}


@pytest.mark.parametrize("case", sorted(BAD_WPL))
def test_malformed_wpl_one_line_error(tmp_path, case):
    path = tmp_path / f"{case}.waypoints"
    path.write_text(BAD_WPL[case])
    with pytest.raises(MissionCodecError) as exc_info:
        read_wpl(path)
    msg = str(exc_info.value)
    assert "\n" not in msg and str(path) in msg


def test_missing_file_errors(tmp_path):
    with pytest.raises(MissionCodecError, match="not found"):
        read_wpl(tmp_path / "nope.waypoints")
    with pytest.raises(MissionCodecError, match="not found"):
        read_qgc_plan(tmp_path / "nope.plan")


BAD_PLAN = {
    "json": "{not json",
    "filetype": json.dumps({"fileType": "Mission"}),
    "nomission": json.dumps({"fileType": "Plan"}),
    "home": json.dumps({"fileType": "Plan", "mission": {"plannedHomePosition": [1, 2],
                                                       "items": []}}),
    "complex": json.dumps({"fileType": "Plan", "mission": {
        "plannedHomePosition": [32, -110, 700], "items": [{"type": "ComplexItem"}]}}),
    "params": json.dumps({"fileType": "Plan", "mission": {
        "plannedHomePosition": [32, -110, 700],
        "items": [{"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0]}]}}),
    "latlon": json.dumps({"fileType": "Plan", "mission": {
        "plannedHomePosition": [32, -110, 700],
        "items": [{"type": "SimpleItem", "command": 16, "frame": 3,
                   "params": [0, 0, 0, None, None, -110, 10]}]}}),
    "command": json.dumps({"fileType": "Plan", "mission": {
        "plannedHomePosition": [32, -110, 700],
        "items": [{"type": "SimpleItem", "command": 70000, "frame": 3,
                   "params": [0, 0, 0, None, 32.1, -110, 10]}]}}),
}


@pytest.mark.parametrize("case", sorted(BAD_PLAN))
def test_malformed_qgc_plan_one_line_error(tmp_path, case):
    path = tmp_path / f"{case}.plan"
    path.write_text(BAD_PLAN[case])
    with pytest.raises(MissionCodecError) as exc_info:
        read_qgc_plan(path)
    assert "\n" not in str(exc_info.value) and str(path) in str(exc_info.value)


def test_a_command_the_wire_cannot_carry_is_refused_before_any_upload(tmp_path, capsys):
    from qpsfly.app.cli import main

    path = tmp_path / "big.waypoints"
    path.write_text(BAD_WPL["command"])
    code = main(["upload", str(path), "--to", "udpin:127.0.0.1:9"])  # no vehicle there
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert err.strip() == f"qpsfly: error: {path}:3: mission item 1: command 70000 outside 0..65535"


def test_items_with_nan_params_equal_as_on_the_wire():
    """QGC leaves yaw unset (NaN); an item must still equal its own copy (upload checks)."""
    a = MissionItem(1, 3, 16, 0, 1, 0, 0, 0, float("nan"), 322318344, -1109543101, 10.0)
    b = MissionItem(1, 3, 16, 0, 1, 0, 0, 0, float("nan"), 322318344, -1109543101, 10.0)
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    assert a != dataclasses.replace(b, param4=0.0)
    assert a != dataclasses.replace(b, z=10.5)

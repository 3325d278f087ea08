"""QGroundControl .plan files as QGroundControl writes them: read, refuse, round-trip.

The plans below are written key for key as QGC 4's ``PlanMasterController::saveToJson``
writes an ArduCopter plan (``SimpleMissionItem::save`` with AltitudeMode / Altitude /
AMSLAltAboveTerrain, ``GeoFenceController::save``, ``RallyPointController::save``).
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from qpsfly.app.cli import main
from qpsfly.app.fly import geofence_items, load_mission_source
from qpsfly.formats.qgc_plan import (
    DEFAULT_SPEED_M_S,
    QGC_FRAME,
    AltitudeMode,
    QgcPlan,
    load_qgc_plan,
    read_qgc_plan,
    write_qgc_plan,
)
from qpsfly.protocol.enums import mavlink
from qpsfly.protocol.fence import (
    MAV_MISSION_TYPE_FENCE,
    MAV_MISSION_TYPE_RALLY,
    Fence,
    FenceZone,
    RallyPoint,
)
from qpsfly.protocol.mission_items import MissionCodecError, decode_route

HOME = [32.2318344, -110.9543101, 753]


def simple(command, frame, params, jump_id, mode=None, altitude=None, amsl_above=None):
    """One SimpleItem as SimpleMissionItem::save writes it (altitude keys with a coordinate)."""
    item = {"autoContinue": True, "command": command, "doJumpId": jump_id, "frame": frame,
            "params": params, "type": "SimpleItem"}
    if mode is not None:
        item.update({"AMSLAltAboveTerrain": amsl_above, "Altitude": altitude,
                     "AltitudeMode": mode})
    return item


def qgc_plan_doc(*, terrain_waypoint: bool = True) -> dict:
    """QGC's ArduCopter test plan: takeoff, speed, ROI, loiter, spline, (terrain), land, with a
    fence (inclusion polygon, exclusion circle) and a rally point."""
    items = [
        simple(22, 3, [0, 0, 0, None, 32.2318344, -110.9543101, 10], 1, 1, 10),
        simple(178, 2, [1, 3, -1, 0, 0, 0, 0], 2),
        simple(201, 3, [0, 0, 0, 0, 32.2322, -110.9538, 0], 3, 1, 0),
        simple(16, 3, [0, 0, 0, None, 32.2320113, -110.9540943, 12], 4, 1, 12),
        simple(19, 3, [5, 0, 0, 1, 32.2321, -110.9540, 15], 5, 1, 15),
        simple(82, 3, [0, 0, 0, 0, 32.2322, -110.9539, 15], 6, 1, 15),
        simple(16, 0, [0, 0, 0, None, 32.2323, -110.9538, 768.5], 7, 3, 10, 768.5),
        simple(21, 3, [0, 0, 0, None, 32.2323, -110.9537, 0], 8, 1, 0),
    ]
    if terrain_waypoint:
        items.insert(7, simple(16, 10, [0, 0, 0, None, 32.2324, -110.9538, 12], 8, 4, 12))
        items[-1]["doJumpId"] = 9
    return {
        "fileType": "Plan",
        "geoFence": {
            "circles": [{"circle": {"center": [32.2330, -110.9530], "radius": 20.5},
                         "inclusion": False, "version": 1}],
            "polygons": [{"inclusion": True, "polygon": [
                [32.2310, -110.9550], [32.2340, -110.9550], [32.2340, -110.9520],
                [32.2310, -110.9520]], "version": 1}],
            "version": 2,
        },
        "groundStation": "QGroundControl",
        "mission": {
            "cruiseSpeed": 15,
            "firmwareType": 3,
            "globalPlanAltitudeMode": 0,
            "hoverSpeed": 5,
            "items": items,
            "plannedHomePosition": HOME,
            "vehicleType": 2,
            "version": 2,
        },
        "rallyPoints": {"points": [[32.2325, -110.9545, 20]], "version": 2},
        "version": 1,
    }


def write_doc(tmp_path, doc, name="qgc.plan"):
    path = tmp_path / name
    path.write_text(json.dumps(doc, indent=4))
    return path


def test_reads_every_field_qgc_writes(tmp_path):
    doc = load_qgc_plan(write_doc(tmp_path, qgc_plan_doc()))
    items = doc.items
    assert [it.command for it in items] == [16, 22, 178, 201, 16, 19, 82, 16, 16, 21]
    assert [it.seq for it in items] == list(range(10))
    home = items[0]
    assert (home.x, home.y, home.z, home.current) == (322318344, -1109543101, 753.0, 1)
    assert [it.frame for it in items[1:]] == [3, 2, 3, 3, 3, 3, 0, 10, 3]
    assert items[1].z == 10.0 and items[2].param2 == 3.0  # takeoff 10 m up, 3 m/s
    assert items[5].param1 == 5.0  # LOITER_TIME 5 s
    assert items[7].z == 768.5  # calc. above terrain: the AMSL altitude QGC computed
    assert items[8].z == 12.0 and items[8].frame == mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT
    assert items[9].z == 0.0
    assert (doc.cruise_speed_m_s, doc.hover_speed_m_s) == (15.0, 5.0)
    assert doc.altitude_mode is AltitudeMode.MIXED
    (poly,), (circle,) = doc.fence.polygons, doc.fence.circles
    assert poly.zone is FenceZone.INCLUSION and len(poly.vertices_deg) == 4
    assert poly.vertices_deg[1] == (32.2340, -110.9550)
    assert circle.zone is FenceZone.EXCLUSION
    assert (circle.center_deg, circle.radius_m) == ((32.2330, -110.9530), 20.5)
    assert doc.fence.ceiling_m is None and doc.fence.breach_return is None
    assert doc.rally == (RallyPoint(32.2325, -110.9545, 20.0),)


def test_terrain_frame_item_is_read_and_left_to_the_vehicle(tmp_path):
    path = write_doc(tmp_path, qgc_plan_doc())
    with pytest.raises(MissionCodecError, match="frame 10 unsupported"):
        decode_route(read_qgc_plan(path))  # the vehicle's decoder will refuse it...
    source = load_mission_source(path)  # ...but the ground side loads it for upload
    assert len(source.items) == 10 and source.plan is None
    kinds = [(t, len(items)) for t, items in geofence_items(source)]
    assert kinds == [(MAV_MISSION_TYPE_FENCE, 5), (MAV_MISSION_TYPE_RALLY, 1)]


def test_round_trip_through_our_writer(tmp_path):
    path = write_doc(tmp_path, qgc_plan_doc())
    doc = load_qgc_plan(path)
    out = tmp_path / "ours.plan"
    write_qgc_plan(doc, out)
    back = load_qgc_plan(out)
    assert back == doc
    written = json.loads(out.read_text())
    m = written["mission"]
    assert written["geoFence"] == qgc_plan_doc()["geoFence"]
    assert written["rallyPoints"] == qgc_plan_doc()["rallyPoints"]
    assert (m["cruiseSpeed"], m["hoverSpeed"]) == (15.0, 5.0)  # kept, not invented
    assert {e["frame"] for e in m["items"]} == {0, 2, 3, 10}
    terrain = m["items"][7]
    assert (terrain["frame"], terrain["AltitudeMode"], terrain["Altitude"]) == (10, 4, 12.0)
    assert [e["doJumpId"] for e in m["items"]] == list(range(1, 10))
    # without speeds: ArduCopter's WPNAV_SPEED, not the fastest leg's
    write_qgc_plan(list(doc.items), out)
    m = json.loads(out.read_text())["mission"]
    assert (m["cruiseSpeed"], m["hoverSpeed"]) == (DEFAULT_SPEED_M_S,) * 2 == (10.0, 10.0)


def test_route_without_terrain_item_decodes_identically_after_round_trip(tmp_path):
    doc = load_qgc_plan(write_doc(tmp_path, qgc_plan_doc(terrain_waypoint=False)))
    out = tmp_path / "ours.plan"
    write_qgc_plan(doc, out)
    a, b = decode_route(doc.items), decode_route(read_qgc_plan(out))
    assert a.seqs == b.seqs and a.leg_durations_s == b.leg_durations_s
    assert (a.positions_geo == b.positions_geo).all()
    # relative altitudes are home + Altitude; the calc.-above-terrain one is AMSL; the LAND
    # item's place is flown to at the altitude it is reached from, then the vehicle lands
    assert list(a.positions_geo[:, 2]) == [763.0, 765.0, 768.0, 768.0, 768.5, 768.5]
    assert a.hold_s[2] == 5.0  # LOITER_TIME's 5 s
    assert a.end is not None and (a.end.action.value, a.end.seq) == ("land", 8)


def test_frames_5_and_6_of_older_files_read_and_written_as_0_and_3(tmp_path):
    doc = qgc_plan_doc(terrain_waypoint=False)
    for entry in doc["mission"]["items"]:
        if entry["frame"] in (0, 3):
            entry["frame"] += 3 if entry["frame"] == 3 else 5
    items = read_qgc_plan(write_doc(tmp_path, doc))
    assert {it.frame for it in items[1:]} == {2, 5, 6}
    out = tmp_path / "ours.plan"
    write_qgc_plan(items, out)
    back = read_qgc_plan(out)
    assert back == [dataclasses.replace(it, frame=QGC_FRAME.get(it.frame, it.frame))
                    for it in items]


def _edited(change):
    doc = qgc_plan_doc()
    change(doc)
    return doc


def _item(k):
    return lambda doc: doc["mission"]["items"][k]


REFUSED = {
    # the silent 0 m AMSL: QGC could not compute the altitude above terrain
    "calc_terrain_null": (lambda d: (_item(6)(d).update(AMSLAltAboveTerrain=None),
                                     _item(6)(d)["params"].__setitem__(6, None)),
                          "AMSLAltAboveTerrain null"),
    "nav_param7_null": (lambda d: _item(3)(d)["params"].__setitem__(6, None),
                        "altitude \\(param7\\) is null"),
    "raw_param7_null": (lambda d: [_item(3)(d).pop(k) for k in
                                   ("AltitudeMode", "Altitude", "AMSLAltAboveTerrain")]
                        and _item(3)(d)["params"].__setitem__(6, None),
                        "altitude \\(param7\\) is null"),
    "mode_frame": (lambda d: _item(3)(d).update(frame=0), "frame 0 contradicts AltitudeMode 1"),
    "mode_mixed": (lambda d: _item(3)(d).update(AltitudeMode=0), "AltitudeMode 0 \\(mixed\\)"),
    "mode_range": (lambda d: _item(3)(d).update(AltitudeMode=9), "AltitudeMode 9"),
    "mode_partial": (lambda d: _item(3)(d).pop("Altitude"), "Altitude missing"),
    "altitude_disagrees": (lambda d: _item(3)(d).update(Altitude=30), "disagree"),
    "structure_scan": (lambda d: d["mission"]["items"].insert(2, {
        "type": "ComplexItem", "complexItemType": "StructureScan", "version": 3}),
        "complex item 'StructureScan' cannot be expanded"),
    "survey_without_items": (lambda d: d["mission"]["items"].insert(2, {
        "type": "ComplexItem", "complexItemType": "survey", "version": 5,
        "TransectStyleComplexItem": {}}), "without its expanded items"),
    "fence_version": (lambda d: d["geoFence"].update(version=3), "geoFence version 3"),
    "fence_radius": (lambda d: d["geoFence"]["circles"][0]["circle"].update(radius=-1),
                     "radius must be > 0"),
    "fence_polygon": (lambda d: d["geoFence"]["polygons"][0].update(polygon=[[32, -110]]),
                      "at least 3 vertices"),
    "rally_point": (lambda d: d["rallyPoints"].update(points=[[32.2, -110.9]]),
                    "rally point 0: must be a list of 3 numbers"),
    "speed": (lambda d: d["mission"].update(hoverSpeed=-5), "hoverSpeed must be > 0"),
    "global_mode": (lambda d: d["mission"].update(globalPlanAltitudeMode=7),
                    "globalPlanAltitudeMode 7"),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_unresolvable_plans_are_refused_in_one_line(tmp_path, case):
    change, match = REFUSED[case]
    path = write_doc(tmp_path, _edited(change), f"{case}.plan")
    with pytest.raises(MissionCodecError, match=match) as exc_info:
        load_qgc_plan(path)
    msg = str(exc_info.value)
    assert "\n" not in msg and msg.startswith(str(path))


def test_upload_refuses_unresolved_altitude_with_exit_2(tmp_path, capsys):
    doc = qgc_plan_doc()
    entry = doc["mission"]["items"][6]
    entry["AMSLAltAboveTerrain"] = None
    entry["params"][6] = None
    path = write_doc(tmp_path, doc)
    code = main(["upload", str(path), "--to", "udpin:127.0.0.1:9"])  # nothing is sent
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert err.startswith(f"qpsfly: error: {path}: mission item 6: AltitudeMode 3 "
                          "(calc. above terrain) with AMSLAltAboveTerrain null")


def test_survey_is_expanded_from_its_saved_items(tmp_path):
    doc = qgc_plan_doc(terrain_waypoint=False)
    transect = [simple(16, 3, [0, 0, 0, 0, 32.2320 + 1e-4 * k, -110.9540, 25], 0)
                for k in range(3)]
    doc["mission"]["items"].insert(4, {
        "type": "ComplexItem", "complexItemType": "survey", "version": 5,
        "polygon": [[32.2320, -110.9541], [32.2323, -110.9541], [32.2323, -110.9539]],
        "TransectStyleComplexItem": {"Items": transect, "VisualTransectPoints": []}})
    for n, entry in enumerate(doc["mission"]["items"]):
        entry.setdefault("doJumpId", n + 1)
    items = read_qgc_plan(write_doc(tmp_path, doc))
    assert len(items) == 1 + 8 + 3
    assert [it.z for it in items[5:8]] == [25.0] * 3
    assert [it.x for it in items[5:8]] == [322320000, 322321000, 322322000]


def test_ceiling_is_refused_rather_than_dropped(tmp_path):
    items = read_qgc_plan(write_doc(tmp_path, qgc_plan_doc()))
    with pytest.raises(MissionCodecError, match="ceiling .* no place in a .plan"):
        write_qgc_plan(items, tmp_path / "c.plan", fence=Fence(ceiling_m=800.0))
    assert not (tmp_path / "c.plan").exists()


def test_writer_output_is_what_qgc_loads(tmp_path):
    """The keys QGC's loaders require are all there, with QGC's types."""
    doc = load_qgc_plan(write_doc(tmp_path, qgc_plan_doc()))
    out = tmp_path / "ours.plan"
    write_qgc_plan(QgcPlan(doc.items, doc.fence, doc.rally), out, hover_speed_m_s=4.0)
    w = json.loads(out.read_text())
    assert {"fileType", "version", "groundStation", "mission", "geoFence",
            "rallyPoints"} <= set(w)
    m = w["mission"]
    assert {"version", "firmwareType", "vehicleType", "cruiseSpeed", "hoverSpeed",
            "plannedHomePosition", "items", "globalPlanAltitudeMode"} <= set(m)
    assert (m["cruiseSpeed"], m["hoverSpeed"]) == (10.0, 4.0)
    for entry in m["items"]:
        assert {"autoContinue", "command", "doJumpId", "frame", "params", "type"} <= set(entry)
        if entry["frame"] in (0, 3, 10):
            assert {"AltitudeMode", "Altitude", "AMSLAltAboveTerrain"} <= set(entry)
            assert entry["AltitudeMode"] == {0: 2, 3: 1, 10: 4}[entry["frame"]]
    assert w["geoFence"]["polygons"][0]["polygon"] == \
        [list(v) for v in doc.fence.polygons[0].vertices_deg]

"""Geofence and rally points: value types and their MAVLink fence / rally items."""

from __future__ import annotations

import dataclasses

import pytest
from pymavlink.dialects.v20 import common as mavlink2

import qpsfly.mavlink  # noqa: F401  (MAVLink 2 before pymavlink loads)
from qpsfly.protocol.fence import (
    MAV_MISSION_TYPE_FENCE,
    MAV_MISSION_TYPE_RALLY,
    Fence,
    FenceCircle,
    FenceError,
    FencePolygon,
    FenceZone,
    RallyPoint,
    fence_to_items,
    items_to_fence,
    items_to_rally,
    rally_to_items,
)
from qpsfly.protocol.mission_items import MissionItem

SQUARE = ((32.2310, -110.9550), (32.2340, -110.9550), (32.2340, -110.9520),
          (32.2310, -110.9520))
TRIANGLE = ((32.2320, -110.9540), (32.2325, -110.9540), (32.2325, -110.9535))


def sample_fence() -> Fence:
    return Fence(
        polygons=(FencePolygon(SQUARE, FenceZone.INCLUSION),
                  FencePolygon(TRIANGLE, FenceZone.EXCLUSION)),
        circles=(FenceCircle((32.2330, -110.9530), 20.5, FenceZone.EXCLUSION),
                 FenceCircle((32.2325, -110.9535), 400.0, FenceZone.INCLUSION)),
        breach_return=RallyPoint(32.2318, -110.9543, 15.0),
    )


def test_fence_items_layout():
    items = fence_to_items(sample_fence())
    assert [it.seq for it in items] == list(range(10))
    assert {it.mission_type for it in items} == {MAV_MISSION_TYPE_FENCE}
    cmds = [it.command for it in items]
    assert cmds == [mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION] * 4 + \
        [mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION] * 3 + \
        [mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, mavlink2.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
         mavlink2.MAV_CMD_NAV_FENCE_RETURN_POINT]
    assert [it.param1 for it in items[:7]] == [4.0] * 4 + [3.0] * 3  # vertex count
    assert [it.param1 for it in items[7:9]] == [20.5, 400.0]  # radius
    assert {it.frame for it in items[:9]} == {mavlink2.MAV_FRAME_GLOBAL_INT}
    assert items[9].frame == mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    assert (items[1].x, items[1].y) == (322340000, -1109550000)
    assert items[-1].z == 15.0


def test_fence_and_rally_round_trip_through_wire_bytes():
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    fence = sample_fence()
    rally = (RallyPoint(32.2325, -110.9545, 20.0), RallyPoint(32.2330, -110.9510, 35.5))
    for items, decode, value in ((fence_to_items(fence), items_to_fence, fence),
                                 (rally_to_items(rally), items_to_rally, rally)):
        wire = [MissionItem.from_message(mavlink2.MAVLink(None).decode(
            bytearray(it.to_message(mav, 1, 1).pack(mav)))) for it in items]
        assert wire == items
        assert decode(list(reversed(wire))) == value  # any order: sorted by seq
    assert {it.mission_type for it in rally_to_items(rally)} == {MAV_MISSION_TYPE_RALLY}


def test_absolute_rally_altitudes_need_home():
    items = [dataclasses.replace(it, frame=mavlink2.MAV_FRAME_GLOBAL, z=it.z + 753.0)
             for it in rally_to_items([RallyPoint(32.2325, -110.9545, 20.0)])]
    with pytest.raises(FenceError, match="home is unknown"):
        items_to_rally(items)
    assert items_to_rally(items, home_alt_m=753.0) == (RallyPoint(32.2325, -110.9545, 20.0),)


def test_a_ceiling_cannot_travel_as_fence_items():
    with pytest.raises(FenceError, match="FENCE_ALT_MAX"):
        fence_to_items(dataclasses.replace(sample_fence(), ceiling_m=790.0))


BROKEN = {
    "short_polygon": (lambda items: items[:3] + items[4:], "not 4 consecutive vertex items"),
    "count": (lambda items: [dataclasses.replace(items[0], param1=2.0)] + items[1:],
              "integer >= 3"),
    "command": (lambda items: items[:7] + [dataclasses.replace(items[7], command=16)]
                + items[8:], "command 16 is no fence item"),
    "frame": (lambda items: items[:7] + [dataclasses.replace(items[7], frame=2)] + items[8:],
              "frame 2 has no latitude/longitude"),
    "radius": (lambda items: items[:7] + [dataclasses.replace(items[7], param1=0.0)]
               + items[8:], "radius must be > 0"),
    "gap": (lambda items: items[:5] + items[6:], "expected 5"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_fence_items_are_refused_in_one_line(case):
    change, match = BROKEN[case]
    items = change(fence_to_items(sample_fence()))
    if case != "gap":  # renumbered: only the case itself is wrong
        items = [dataclasses.replace(it, seq=n) for n, it in enumerate(items)]
    with pytest.raises(FenceError, match=match) as exc_info:
        items_to_fence(items)
    assert "\n" not in str(exc_info.value)


@pytest.mark.parametrize("make, match", [
    (lambda: FencePolygon(SQUARE[:2], FenceZone.INCLUSION), "at least 3"),
    (lambda: FencePolygon(((95.0, 0.0),) + SQUARE[1:], FenceZone.INCLUSION), "out of range"),
    (lambda: FencePolygon(SQUARE, "inclusion"), "FenceZone"),
    (lambda: FenceCircle((32.2, -110.9), float("nan"), FenceZone.EXCLUSION), "radius"),
    (lambda: RallyPoint(32.2, -110.9, float("inf")), "finite"),
    (lambda: Fence(ceiling_m=float("nan")), "ceiling must be finite"),
])
def test_value_types_validate(make, match):
    with pytest.raises(FenceError, match=match):
        make()

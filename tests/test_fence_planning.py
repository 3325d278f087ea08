"""The geofence as obstacle space: the [fence] / [rally] mission sections, the exact column
mask, and plans that go around an exclusion zone, stay inside the boundary and under the
ceiling by epsilon + delta."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from qpsfly.errors import MissionError, PlanningError
from qpsfly.frames import GeoPoint, LocalFrame
from qpsfly.mission import parse_mission
from qpsfly.planning.geofence import apply_fence, fence_blocked_columns
from qpsfly.planning.grid import SearchGrid
from qpsfly.planning.planner import plan_mission_detailed
from qpsfly.planning.simplify import connectable
from qpsfly.protocol.fence import Fence, FenceCircle, FencePolygon, FenceZone, RallyPoint
from qpsfly.terrain import ElevationMap

ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)
FRAME = LocalFrame(ORIGIN)
GROUND_M = 700.0
I0, J0, NX, NY = -10, -25, 80, 50


def geo(x, y, z=0.0):
    lat, lon, alt = FRAME.enu_to_geodetic(x, y, z)
    return [round(float(lat), 9), round(float(lon), 9), float(alt)]


def flat_map(clearance: float) -> ElevationMap:
    return ElevationMap.from_elevation(np.full((NY, NX), GROUND_M), I0, J0, 1.0, clearance)


def mission_doc(fence: dict | None = None, rally: dict | None = None) -> dict:
    doc = {
        "mission": {"name": "fenced", "origin": list(ORIGIN.as_tuple()),
                    "start": geo(0.0, 0.0, GROUND_M + 3.0), "goal": geo(60.0, 0.0, GROUND_M + 3.0)},
        "terrain": {"files": ["unused.las"]},
        "planner": {"max_altitude_agl": 12.0},
    }
    if fence is not None:
        doc["fence"] = fence
    if rally is not None:
        doc["rally"] = rally
    return doc


CIRCLE = (30.0, 0.0, 8.0)  # an exclusion circle on the straight route, ENU x, y, radius


def sample_segments(waypoints: np.ndarray, step_m: float = 0.02) -> np.ndarray:
    pts = []
    for a, b in itertools.pairwise(waypoints):
        n = max(2, int(np.linalg.norm(b - a) / step_m) + 1)
        pts.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    return np.vstack(pts)


def segment_point_distance(a, b, p):
    d = b - a
    u = np.clip(np.dot(p - a, d) / np.dot(d, d), 0.0, 1.0)
    return float(np.linalg.norm(a + u * d - p))


def test_fence_and_rally_sections_are_read_and_listed():
    m = parse_mission(mission_doc(
        fence={"exclusion_circles": [geo(*CIRCLE[:2])[:2] + [CIRCLE[2]]],
               "inclusion_polygons": [[geo(-5, -20)[:2], geo(65, -20)[:2], geo(65, 20)[:2],
                                       geo(-5, 20)[:2]]],
               "ceiling": 720.0},
        rally={"points": [[32.2330, -110.9510, 25.0]]}))
    fence = m.fence.fence()
    assert fence.ceiling_m == 720.0
    (circle,) = fence.circles
    assert circle.zone is FenceZone.EXCLUSION and circle.radius_m == 8.0
    (poly,) = fence.polygons
    assert poly.zone is FenceZone.INCLUSION and len(poly.vertices_deg) == 4
    assert m.rally.rally_points() == (RallyPoint(32.2330, -110.9510, 25.0),)
    d = m.to_dict()
    assert d["fence"]["ceiling"] == 720.0 and d["rally"]["points"] == [[32.2330, -110.9510, 25.0]]
    assert d["fence"]["exclusion_circles"][0][2] == 8.0


@pytest.mark.parametrize("fence, match", [
    ({"exclusion_circles": [[32.2, -110.9, 0.0]]}, "third value must be > 0"),
    ({"exclusion_circles": [[32.2, -110.9]]}, "entry 0 must be \\[lat, lon, number\\]"),
    ({"inclusion_polygons": [[[32.2, -110.9], [32.3, -110.9]]]}, "at least 3 vertices"),
    ({"inclusion_polygons": [[[92.2, -110.9], [32.3, -110.9], [32.3, -110.8]]]}, "latitude"),
    ({"ceiling": "high"}, "must be a number"),
    ({"radius": 5}, "unknown key"),
])
def test_bad_fence_keys_are_refused_in_one_line(fence, match):
    with pytest.raises(MissionError, match=match) as exc_info:
        parse_mission(mission_doc(fence=fence), where="m.toml")
    assert "\n" not in str(exc_info.value) and str(exc_info.value).startswith("m.toml: [fence]")


def test_column_mask_is_exact_on_cells():
    """Free columns: every point of the cell box is >= r from the zone (dense samples);
    blocked ones: some point of the box is closer than r (the nearest point, sampled)."""
    r = 1.0
    grid = SearchGrid.build(np.full((NY, NX), 701, np.int32), I0, J0, 1.0)
    tri = [(20.0, -10.0), (40.0, -12.0), (33.0, 9.5)]
    fence = Fence(polygons=(FencePolygon(tuple(tuple(geo(x, y)[:2]) for x, y in tri),
                                         FenceZone.EXCLUSION),),
                  circles=(FenceCircle(tuple(geo(*CIRCLE[:2])[:2]), CIRCLE[2],
                                       FenceZone.EXCLUSION),))
    blocked = fence_blocked_columns(grid, fence, FRAME, r)
    # the zones in ENU as the mask sees them, sampled densely
    cx, cy, _ = FRAME.geodetic_to_enu(*fence.circles[0].center_deg, 0.0)
    verts = np.array([FRAME.geodetic_to_enu(lat, lon, 0.0)[:2]
                      for lat, lon in fence.polygons[0].vertices_deg], dtype=float)
    u = np.linspace(-0.5, 0.5, 11)
    box = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)

    def dist_to_zones(p):
        d_circle = max(0.0, float(np.hypot(p[0] - cx, p[1] - cy)) - CIRCLE[2])
        inside = False
        for k in range(3):
            (xa, ya), (xb, yb) = verts[k], verts[(k + 1) % 3]
            if (ya > p[1]) != (yb > p[1]) and p[0] < xa + (p[1] - ya) * (xb - xa) / (yb - ya):
                inside = not inside
        d_poly = 0.0 if inside else min(
            segment_point_distance(np.append(verts[k], 0), np.append(verts[(k + 1) % 3], 0),
                                   np.append(p, 0)) for k in range(3))
        return min(d_circle, d_poly)

    checked = {True: 0, False: 0}
    for j in range(NY):
        for i in range(10, 60):
            centre = np.array([(i + I0) * 1.0, (j + J0) * 1.0])
            d = min(dist_to_zones(centre + q) for q in box)
            if blocked[j, i]:
                assert d < r + np.hypot(0.05, 0.05)  # within one sample spacing of < r
            else:
                assert d >= r - 1e-9
            checked[bool(blocked[j, i])] += 1
    assert checked[True] > 300 and checked[False] > 1000


def test_route_across_an_exclusion_circle_plans_around_it():
    """The straight route crosses the circle; the plan keeps epsilon + delta from it."""
    fence = {"exclusion_circles": [geo(*CIRCLE[:2])[:2] + [CIRCLE[2]]]}
    m = parse_mission(mission_doc(fence))
    r = m.safety.clearance_m
    emap = flat_map(r)
    free = parse_mission(mission_doc())
    unfenced = plan_mission_detailed(free, emap, workers=1).plan.positions_enu
    centre = np.array([*FRAME.geodetic_to_enu(*m.fence.fence().circles[0].center_deg, 0.0)])
    centre[2] = 0.0
    flat = np.column_stack([unfenced[:, :2], np.zeros(len(unfenced))])
    assert min(segment_point_distance(a, b, centre)
               for a, b in itertools.pairwise(flat)) < CIRCLE[2]  # the unfenced plan crosses

    result = plan_mission_detailed(m, emap, workers=1)
    wps = result.plan.positions_enu
    assert len(wps) >= 3
    horizontal = np.column_stack([wps[:, :2], np.zeros(len(wps))])
    clearance = min(segment_point_distance(a, b, centre)
                    for a, b in itertools.pairwise(horizontal)) - CIRCLE[2]
    assert clearance >= r - 1e-9
    pts = sample_segments(wps)
    assert np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1]).min() - CIRCLE[2] >= r - 1e-9
    for a, b in itertools.pairwise(wps):
        assert connectable(result.grid, a, b)
    assert result.grid.blocked is not None and result.grid.blocked.sum() > 200


def test_inclusion_corridor_and_ceiling_hold_the_plan():
    # a boundary with a notch across the straight route (a column fence, no way over it),
    # and a ceiling: the plan must go round the notch and stay low
    corridor = [(-5, -22), (65, -22), (65, 10), (33, 10), (33, -12), (27, -12), (27, 10),
                (-5, 10)]
    fence = {"inclusion_polygons": [[geo(x, y)[:2] for x, y in corridor]],
             "ceiling": GROUND_M + 6.0}
    m = parse_mission(mission_doc(fence))
    r = m.safety.clearance_m
    result = plan_mission_detailed(m, flat_map(r), workers=1)
    wps = result.plan.positions_enu
    assert wps[:, 2].max() <= GROUND_M + 6.0 - r + 1e-6
    poly = m.fence.fence().polygons[0]
    verts = np.array([FRAME.geodetic_to_enu(lat, lon, 0.0)[:2] for lat, lon in
                      poly.vertices_deg], dtype=float)
    pts = sample_segments(wps, 0.05)
    assert pts[:, 1].min() < -12.0 - r  # round the notch
    for p in pts[::5]:
        q = np.append(p[:2], 0.0)
        edge = min(segment_point_distance(np.append(verts[k], 0),
                                          np.append(verts[(k + 1) % len(verts)], 0), q)
                   for k in range(len(verts)))
        assert edge >= r - 1e-9


def test_endpoint_in_a_fenced_column_or_above_the_ceiling_is_named():
    emap = flat_map(1.0)
    inside = {"exclusion_circles": [geo(0.0, 0.0)[:2] + [2.0]]}
    with pytest.raises(PlanningError, match="start is within epsilon \\+ delta = 1 m of a fence"):
        plan_mission_detailed(parse_mission(mission_doc(inside)), emap, workers=1)
    with pytest.raises(PlanningError, match="below the fence ceiling 704 m"):
        plan_mission_detailed(parse_mission(mission_doc({"ceiling": GROUND_M + 4.0})), emap,
                              workers=1)


def test_with_top_keeps_the_fence():
    grid = SearchGrid.build(np.full((4, 5), 3, np.int32), 0, 0, 1.0)
    blocked = np.zeros((4, 5), bool)
    blocked[1, 2] = True
    g = grid.restricted(blocked, 9).with_top(20)
    assert g.ceiling_k[1, 2] == 2 and not g.is_free(2, 1, 4)  # empty band: M_E' - 1
    assert g.ceiling_k[0, 0] == 9 and g.is_free(0, 0, 9) and not g.is_free(0, 0, 10)
    assert apply_fence(grid, Fence(), FRAME, 1.0) is grid


def test_plan_cli_writes_fence_and_rally_into_the_qgc_plan(tmp_path, capsys):
    from test_planning_cli import las_mission

    from qpsfly.app.cli import main
    from qpsfly.formats.plan_json import read_plan
    from qpsfly.formats.qgc_plan import load_qgc_plan

    centre = geo(9.0, 8.0)[:2]
    extra = (f"[fence]\nexclusion_circles = [[{centre[0]}, {centre[1]}, 3.0]]\n"
             "[rally]\npoints = [[32.2333, -110.9504, 30.0]]\n")
    mission = las_mission(tmp_path, extra=extra)
    out, qgc = tmp_path / "plan.json", tmp_path / "plan.plan"
    code = main(["plan", str(mission), "-o", str(out), "--qgc-plan", str(qgc), "--workers", "1"])
    assert code == 0, capsys.readouterr().err
    doc = load_qgc_plan(qgc)
    (circle,) = doc.fence.circles
    assert circle.zone is FenceZone.EXCLUSION and circle.radius_m == 3.0
    assert circle.center_deg == tuple(centre)
    assert doc.rally == (RallyPoint(32.2333, -110.9504, 30.0),)
    wps = read_plan(out).positions_enu
    c = np.array([*FRAME.geodetic_to_enu(*circle.center_deg, 0.0)])
    c[2] = 0.0
    flat = np.column_stack([wps[:, :2], np.zeros(len(wps))])
    assert min(segment_point_distance(a, b, c) for a, b in itertools.pairwise(flat)) \
        >= 3.0 + 1.0 - 1e-9

    with_ceiling = las_mission(tmp_path, extra="[fence]\nceiling = 760.0\n", name="ceil")
    code = main(["plan", str(with_ceiling), "-o", str(tmp_path / "c.json"),
                 "--qgc-plan", str(tmp_path / "c.plan"), "--workers", "1"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert [ln for ln in err.splitlines() if ln.startswith("qpsfly: error:")] == [
        ("qpsfly: error: the fence ceiling (760 m AMSL) has no place in a .plan file (QGC keeps "
        "it as the vehicle's FENCE_ALT_MAX parameter)")]

"""Mission files: the paper's campus mission and one-line errors for bad files."""

from pathlib import Path

import pytest

from qpsfly.errors import MissionError
from qpsfly.mission import load_mission

ROOT = Path(__file__).resolve().parents[1]

GOOD = """
[mission]
name = "t"
origin = [32.2333, -110.9504, 0]
start = [32.2318344, -110.9543101, 753]
goal = [32.2380538, -110.9486297, 758]
[terrain]
synthetic = "ua_campus"
"""


def test_campus_mission_has_paper_values():
    m = load_mission(ROOT / "missions" / "ua_campus.toml")
    assert m.name == "ua_campus"
    assert m.origin.as_tuple() == (32.2333, -110.9504, 0.0)
    assert m.start.as_tuple() == (32.2318344, -110.9543101, 753.0)
    assert m.goal.as_tuple() == (32.2380538, -110.9486297, 758.0)
    assert m.terrain.synthetic == "ua_campus" and m.terrain.resolution_m == 1.0
    assert m.planner.weight == 1.1
    assert (m.safety.epsilon_m, m.safety.delta_m) == (0.65, 0.35)
    assert m.safety.clearance_m == pytest.approx(1.0)
    assert m.safety.rotor_speed_max_rad_s == 400.0 == m.qps.rotor_speed_max_rad_s
    assert m.timing.delta_t == 0.05
    assert m.qps.mass_kg == pytest.approx(0.8)
    assert m.qps.com_offset_m == pytest.approx(0.075)
    assert m.qps.inertia_kg_m2 == pytest.approx((0.0321, 0.0321, 0.0314))
    assert m.start_enu[:2] == pytest.approx([-368, -162], abs=1.0)


def test_relative_terrain_files_resolve_against_mission_dir(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text(GOOD.replace('synthetic = "ua_campus"', 'files = ["tiles/a.laz"]'))
    m = load_mission(f)
    assert m.terrain.files == (tmp_path.resolve() / "tiles" / "a.laz",)


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda s: s + "\n[planner]\nwieght = 2\n", "[planner] wieght: unknown key"),
        (lambda s: s + "\n[safety]\ndelta = \"big\"\n", "[safety] delta: must be a number"),
        (lambda s: s + "\n[safety]\nepsilon = -1\n", "[safety] epsilon: must be >= 0"),
        (lambda s: s + "\n[planner]\nweight = 0.5\n", "[planner] weight: must be >= 1"),
        (lambda s: s.replace("goal = [32.2380538, -110.9486297, 758]", ""), "[mission] goal: required"),
        (lambda s: s.replace("[32.2333, -110.9504, 0]", "[132.2, 0, 0]"), "[mission] origin: latitude"),
        (lambda s: s + "\n[bogus]\n", "[bogus]: unknown section"),
        (lambda s: s + "\n[timing]\ncontrol_law = \"pid\"\n", "[timing] control_law: must be one of"),
        (lambda s: s + "\n[safety]\nrotor_speed_max = 200\n", "not more than the weight"),
        (lambda s: s.replace("[terrain]\nsynthetic = \"ua_campus\"", ""), "[terrain] files: required"),
        (lambda s: s + "\n[terrain]\n", "Cannot declare"),
        (lambda s: s.replace('name = "t"', 'name = "t'), "invalid TOML"),
    ],
)
def test_bad_mission_one_line_error(tmp_path, edit, fragment):
    f = tmp_path / "bad.toml"
    f.write_text(edit(GOOD))
    with pytest.raises(MissionError) as info:
        load_mission(f)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(f) in msg
    assert fragment in msg


def test_missing_file(tmp_path):
    with pytest.raises(MissionError, match="not found"):
        load_mission(tmp_path / "nope.toml")

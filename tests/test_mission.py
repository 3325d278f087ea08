"""Mission files: the paper's campus mission and one-line errors for bad files."""

import dataclasses
import json
import re
import sys
from pathlib import Path

import pytest

import qpsfly.mission
from qpsfly.dynamics import ControlLaw
from qpsfly.errors import MissionError
from qpsfly.mission import (
    SyntheticSite,
    TimingSpec,
    load_mission,
    parse_mission,
    schema_text,
)
from qpsfly.planning.astar import Weighting
from qpsfly.planning.simplify import Simplification

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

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
        (lambda s: s + "\n[planner]\nweighting = \"fast\"\n", "[planner] weighting: must be one of"),
        (lambda s: s + "\n[planner]\nsimplification = 3\n", "[planner] simplification: must be"),
        (lambda s: s + "\n[planner]\nnode_budget = 1.5\n", "[planner] node_budget: must be an integer"),
        (lambda s: s + "\n[vehicle]\ninertia_kg_m2 = [1, 0, 1]\n", "[vehicle] inertia_kg_m2: must be > 0"),
        (lambda s: s + "\n[payload]\ninertia_kg_m2 = [1, 1]\n", "[payload] inertia_kg_m2: must be a list of 3"),
        (lambda s: "safety = 5\n" + s, "[safety]: must be a table"),
        (lambda s: s.replace('synthetic = "ua_campus"', 'files = []'), "[terrain] files: must be a non-empty list"),
        (lambda s: s + "\ncrs = \"EPSG:0\"\n", "[terrain] crs: not a CRS"),
        (lambda s: s.replace('name = "t"', 'name = "t"\ndescription = 7'), "[mission] description: must be a non-empty string"),
        # local ENU is the origin's UTM zone: far from it every leg is distorted (1.57x here)
        (lambda s: s.replace("[32.2333, -110.9504, 0]", "[0, 0, 0]"), "[mission] start: 14992.0 km from the origin (at most 50 km"),
        (lambda s: s.replace("[32.2380538, -110.9486297, 758]", "[32.69, -110.9486297, 758]"), "[mission] goal: 50.6 km from the origin"),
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


FULL = GOOD.replace('synthetic = "ua_campus"', 'synthetic = "ua_campus"\nmargin = 40') + """
[planner]
weighting = "paper"
simplification = "greedy"
max_altitude_agl = 80
[safety]
delta = 0.3
[timing]
control_law = "paper"
tracking_reserve_m = 0.1
[vehicle]
mass_kg = 0.6
[payload]
composite_inertia_override = [0.035225, 0.035225, 0.0314]
[environment]
wind_m_s = [2, -1, 0]
drag_n_s_m = 0.3
"""


def test_choices_are_enums_and_plain_strings_in_to_dict(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text(FULL)
    m = load_mission(f)
    assert m.terrain.synthetic is SyntheticSite.UA_CAMPUS
    assert m.planner.weighting is Weighting.PAPER
    assert m.planner.simplification is Simplification.GREEDY
    assert m.timing.control_law is ControlLaw.PAPER
    d = m.to_dict()
    for value in (d["terrain"]["synthetic"], d["planner"]["weighting"],
                  d["planner"]["simplification"], d["timing"]["control_law"]):
        assert type(value) is str
    assert (d["planner"]["weighting"], d["timing"]["control_law"]) == ("paper", "paper")
    assert d["qps"]["inertia_kg_m2"] == [0.035225, 0.035225, 0.0314]
    assert d["qps"]["mass_kg"] == pytest.approx(0.9)
    json.dumps(d)  # JSON-able as it is


def test_to_dict_is_the_file_again(tmp_path):
    """to_dict uses the file's key names and values: parsed back, it is the same mission."""
    f = tmp_path / "m.toml"
    f.write_text(FULL.replace('synthetic = "ua_campus"', 'files = ["a.laz", "/data/b.laz"]'))
    m = load_mission(f)
    assert m.terrain.files == (tmp_path.resolve() / "a.laz", Path("/data/b.laz"))
    d = {k: v for k, v in m.to_dict().items() if k not in ("source", "qps")}
    doc = {"mission": {k: v for k, v in d.items() if not isinstance(v, dict)}}
    doc.update({k: v for k, v in d.items() if isinstance(v, dict)})
    doc = {name: {k: v for k, v in table.items() if v is not None}
           for name, table in doc.items()}
    again = parse_mission(doc, where="again")
    assert again == dataclasses.replace(m, source=None)
    assert again.qps == m.qps


def test_schema_text_is_the_parser_s_schema():
    text = schema_text()
    assert text in qpsfly.mission.__doc__.replace("\n    ", "\n")
    # Valid TOML holding the defaults: with the required keys added, it is the same mission
    # as one that gives only the required keys.
    doc = tomllib.loads(text)
    base = tomllib.loads(GOOD)
    doc["mission"].update(base["mission"])
    doc["terrain"].update(base["terrain"])
    assert parse_mission(doc) == parse_mission(base)
    # Every key the parser knows is listed in its section, and no other.
    listed: dict[str, set[str]] = {}
    section = None
    for line in text.splitlines():
        if m := re.match(r"\[(\w+)\]", line):
            section = m.group(1)
            listed[section] = set()
        elif m := re.match(r"(?:# )?(\w+) = ", line):
            listed[section].add(m.group(1))
    for name, keys in listed.items():
        with pytest.raises(MissionError, match=r"unknown key \(known: ([^)]*)\)") as info:
            parse_mission({**base, name: {**base.get(name, {}), "zz_not_a_key": 1}})
        known = re.search(r"known: ([^)]*)\)", str(info.value)).group(1).split(", ")
        assert set(known) == keys, name
    assert "rotor_speed_max = 400.0" in text and "(0, 100000]" in text
    assert 'control_law = "snap_feedforward"' in text


def test_section_values_become_enums_or_fail():
    assert TimingSpec(control_law="paper").control_law is ControlLaw.PAPER
    with pytest.raises(MissionError, match="TimingSpec.control_law: must be one of"):
        TimingSpec(control_law="pid")

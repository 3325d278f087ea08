"""The Plan value: its control law is the enum in code and its value in plan.json."""

import json

import numpy as np
import pytest

from qpsfly.dynamics import ControlLaw
from qpsfly.formats.plan_json import read_plan, write_plan
from qpsfly.frames import GeoPoint
from qpsfly.plan import Plan, PlanError

ORIGIN = GeoPoint(32.2333, -110.9504, 0.0)
POS = np.array([[0, 0, 750.0], [10, 0, 751.0], [10, 8, 751.0]])
T = np.array([0.0, 5.0, 9.0])


def test_control_law_is_the_enum_in_code_and_its_value_on_disk(tmp_path):
    assert Plan(ORIGIN, POS, T).control_law is ControlLaw.SNAP_FEEDFORWARD
    plan = Plan(ORIGIN, POS, T, control_law=ControlLaw.PAPER)
    write_plan(plan, tmp_path / "plan.json")
    on_disk = json.loads((tmp_path / "plan.json").read_text())
    assert on_disk["control_law"] == "paper"
    back = read_plan(tmp_path / "plan.json")
    assert back.control_law is ControlLaw.PAPER
    np.testing.assert_array_equal(back.positions_enu, POS)
    # A plan.json from before the law was recorded flies the default law.
    del on_disk["control_law"]
    (tmp_path / "old.json").write_text(json.dumps(on_disk))
    assert read_plan(tmp_path / "old.json").control_law is ControlLaw.SNAP_FEEDFORWARD


def test_unknown_control_law_is_a_one_line_plan_error(tmp_path):
    d = Plan(ORIGIN, POS, T).to_dict()
    d["control_law"] = "pid"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(PlanError, match="unknown control law 'pid'") as info:
        read_plan(tmp_path / "bad.json")
    assert str(info.value).startswith(str(tmp_path / "bad.json"))
    assert "\n" not in str(info.value)

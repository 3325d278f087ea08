"""plan.json: what the file carries twice must agree, and bad numbers are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from qpsfly.app.cli import main
from qpsfly.formats.plan_json import read_plan, write_plan
from qpsfly.frames import GeoPoint
from qpsfly.plan import Plan, PlanError


@pytest.fixture
def plan_doc(tmp_path):
    plan = Plan(GeoPoint(32.2333, -110.9504, 0.0),
                np.array([[0.0, 0.0, 753.0], [30.0, 10.0, 758.0], [60.0, 0.0, 760.0]]),
                np.array([0.0, 6.0, 11.5]))
    path = tmp_path / "plan.json"
    write_plan(plan, path)
    return path, json.loads(path.read_text())


def _edit(path, doc, change):
    change(doc)
    path.write_text(json.dumps(doc))  # json writes NaN as the literal NaN, as a hand edit may
    return path


def test_a_written_plan_reads_back_unchanged(plan_doc):
    path, doc = plan_doc
    plan = read_plan(path)
    assert plan.to_dict() == doc


BAD = {
    "nan_latitude": (lambda d: d["waypoints"][1].update(lat=float("nan")),
                     "waypoint 1: lat/lon/alt_amsl nan"),
    "latitude_off": (lambda d: d["waypoints"][2].update(lat=d["waypoints"][2]["lat"] + 1e-3),
                     "waypoint 2: lat/lon/alt_amsl is 111 m from its x/y/z"),
    "altitude_text": (lambda d: d["waypoints"][0].update(alt_amsl="high"),
                      "waypoint 0: lat, lon and alt_amsl must be numbers"),
    "nan_duration": (lambda d: d["legs"][0].update(duration_s=float("nan")),
                     "leg 0: duration_s nan is not the arrival-time difference 6 s"),
    "wrong_duration": (lambda d: d["legs"][1].update(duration_s=4.0),
                       "leg 1: duration_s 4.0 is not the arrival-time difference 5.5 s"),
    "negative_length": (lambda d: d["legs"][1].update(length_m=-1.0),
                        "leg 1: length_m -1.0 is not a length"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_inconsistent_or_non_finite_plans_are_one_line_errors(plan_doc, case):
    path, doc = plan_doc
    change, message = BAD[case]
    _edit(path, doc, change)
    with pytest.raises(PlanError) as info:
        read_plan(path)
    text = str(info.value)
    assert "\n" not in text and text.startswith(f"{path}: ") and message in text, text


def test_upload_refuses_a_nan_latitude_before_contacting_a_vehicle(plan_doc, capsys):
    path, doc = plan_doc
    _edit(path, doc, BAD["nan_latitude"][0])
    code = main(["upload", str(path), "--to", "udpin:127.0.0.1:9"])  # no vehicle there
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert err.startswith(f"qpsfly: error: {path}: waypoint 1:") and err.count("\n") == 1

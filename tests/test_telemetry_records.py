"""The record declarations: generated schemas, the /mission/plan builder, old logs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from telemetry_v1_flight import check_report_json, write_v1_flight

from qpsfly.telemetry import FlightLog, LogError, open_log
from qpsfly.telemetry.records import (
    NAN_CHECKED_FIELDS,
    MissionPlanRecord,
    VehicleStateRecord,
    mission_plan_record,
    sample_template,
    value_columns,
)
from qpsfly.telemetry.schemas import SCHEMAS, TOPIC_SCHEMA, schema_bytes

DATA = Path(__file__).parent / "data"


def test_generated_schemas_are_the_v1_schemas_byte_for_byte():
    """Logs keep their schemas: every schema (Foxglove's and the generated custom ones)
    equals, to the byte, what the hand-written schemas of format version 1 stored."""
    golden = json.loads((DATA / "telemetry_schemas_v1.json").read_text())
    # topics added since version 1 (new schemas; the v1 ones are unchanged)
    added = {"qpsfly.MissionFence": ("/mission/fence",),
             "foxglove.SceneUpdate": ("/scene/planned_route", "/scene/flown_path")}
    assert set(SCHEMAS) == set(golden["SCHEMAS"]) | set(added)
    for name, schema in SCHEMAS.items():
        if name in added:
            continue
        assert json.loads(json.dumps(schema)) == golden["SCHEMAS"][name], name
        assert schema_bytes(schema).decode() == golden["bytes"][name], name
    assert {**golden["TOPIC_SCHEMA"],
            **{t: n for n, topics in added.items() for t in topics}} == TOPIC_SCHEMA


def test_templates_and_columns_follow_the_declarations():
    columns = value_columns(VehicleStateRecord)
    assert columns["position_m"] == slice(0, 3) and columns["thrust_n"] == slice(12, 13)
    doc = json.loads(sample_template(VehicleStateRecord) % (1, 2, *range(13)))
    assert list(doc) == ["timestamp", "position_m", "velocity_m_s", "euler_rad",
                         "angular_velocity_rad_s", "thrust_n"]
    assert doc["timestamp"] == {"sec": 1, "nsec": 2} and doc["thrust_n"] == 12
    assert not list(Draft202012Validator(SCHEMAS["qpsfly.VehicleState"]).iter_errors(doc))
    # the fields of the "no NaN" row, as qpsfly check has always read them
    assert NAN_CHECKED_FIELDS == {
        "/vehicle/state": ("position_m", "velocity_m_s", "euler_rad",
                           "angular_velocity_rad_s", "thrust_n"),
        "/setpoint/state": ("position_m", "velocity_m_s", "acceleration_m_s2", "jerk_m_s3"),
        "/control/tracking_error": ("error_m", "norm_m"),
        "/actuators/rotor_speeds": ("speeds_rad_s", "commanded_rad_s"),
    }


def test_mission_plan_builder_writes_todays_keys(tmp_path):
    pos = np.array([[0.0, 0.0, 750.0], [10.0, 0.0, 751.0]])
    record = mission_plan_record([0, 2], pos, [0.0, 5.0], [5.0, None], {"law": "sff"},
                                 7_000_000)
    assert isinstance(record, MissionPlanRecord)
    assert record.to_payload() == {
        "waypoints": [{"seq": 0, "x": 0.0, "y": 0.0, "z": 750.0, "t": 0.0},
                      {"seq": 2, "x": 10.0, "y": 0.0, "z": 751.0, "t": 5.0}],
        "leg_durations_s": [5.0], "parameters": {"law": "sff"}, "mission_start_ns": 7_000_000}
    path = tmp_path / "plan.mcap"
    with FlightLog(path) as log:
        log.plan(7_000_000, record)
        log.plan(8_000_000, record.to_payload())  # a plain dict (the vehicle today) too
    msgs = open_log(path).topic("/mission/plan").messages
    assert msgs[0] == {"timestamp": {"sec": 0, "nsec": 7_000_000}, **record.to_payload()}
    assert msgs[1]["waypoints"] == msgs[0]["waypoints"]
    with pytest.raises(LogError, match="2 seqs, 1 positions"):
        mission_plan_record([0, 1], pos[:1], [0.0], [], None, 0)
    with pytest.raises(LogError, match="mission plan"):
        mission_plan_record([0], [["a", 0, 0]], [0.0], [], None, 0)
    with (FlightLog(tmp_path / "empty.mcap") as log,
          pytest.raises(LogError, match="plan message invalid at waypoints")):
        log.plan(0, mission_plan_record([], [], [], [], None, 0))


def test_a_log_written_before_the_records_refactor_reads_and_checks_as_then():
    """``flight_log_v1.mcap`` was written by the writer of format version 1 before the
    record declarations existed (tests/telemetry_v1_flight.py); its check report was saved
    with it, and saved again when the check gained its verdict, the limit rows and each
    row's condition and first violating sample (every field saved before kept its value);
    the file was written again when /terrain/grid gained its altitude (the pose's z) and
    the report when the fence row came (n/a: the fixture has no fence)."""
    path = DATA / "flight_log_v1.mcap"
    expected = json.loads((DATA / "flight_log_v1.check.json").read_text())
    assert check_report_json(path) == expected
    assert not expected["passed"]  # the fixture holds a NaN, a violation, rotor excursions
    assert expected["verdict"] == "fail"
    log = open_log(path)
    assert np.isnan(log.topic("/vehicle/state").field("velocity_m_s")[40, 1])
    assert log.has_topic("/terrain/grid") and log.has_topic("/mavlink/out/HEARTBEAT")


def test_todays_writer_writes_the_v1_fixture_byte_for_byte(tmp_path):
    path = tmp_path / "again.mcap"
    write_v1_flight(path)
    assert path.read_bytes() == (DATA / "flight_log_v1.mcap").read_bytes()

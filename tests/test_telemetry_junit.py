"""``qpsfly check --junit-xml``: one test case per row, failures and skips as CI shows them."""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

from qpsfly.app.cli import main
from qpsfly.telemetry.check import CheckLimits, CheckVerdict, check_log, get_check
from qpsfly.telemetry.junit import junit_xml
from qpsfly.telemetry.reader import open_log

LOG = Path(__file__).parent / "data" / "flight_log_v1.mcap"


def _cases(root):
    return {c.get("name"): c for c in root.iter("testcase")}


def test_junit_file_has_a_case_per_row_and_the_failures(tmp_path, capsys):
    out = tmp_path / "check.xml"
    code = main(["check", str(LOG), "--junit-xml", str(out)])
    table = capsys.readouterr().out
    assert code == 1  # the fixture's rotor speeds exceed 400 rad/s
    root = ET.parse(out).getroot()
    suite = root.find("testsuite")
    report = check_log(open_log(LOG))
    cases = _cases(root)
    assert len(cases) == len(report.rows) == int(suite.get("tests"))
    failed = {r.name for r in report.failed_rows}
    assert failed and {n for n, c in cases.items() if c.find("failure") is not None} == failed
    assert int(suite.get("failures")) == len(failed)
    rotor = cases["rotor speed max (samples)"].find("failure")
    assert "417.125 rad/s" in rotor.get("message") and "<= 400 rad/s" in rotor.get("message")
    props = {p.get("name"): p.get("value") for p in suite.iter("property")}
    assert props["verdict"] == "FAIL" and "FAIL" in table


def test_inconclusive_is_never_all_green():
    log = open_log(LOG)
    limits = dataclasses.replace(CheckLimits.from_log(log, None, rotor_speed_max_rad_s=500.0),
                                 epsilon_m=None)
    checks = [get_check(n) for n in ("rotor speed (samples)", "tracking error (samples)",
                                     "clearance")]
    report = check_log(log, limits=limits, checks=checks)
    assert report.verdict is CheckVerdict.INCONCLUSIVE
    root = junit_xml(report).getroot()
    cases = _cases(root)
    assert cases["verdict"].find("skipped").get("message").startswith("INCONCLUSIVE")
    assert cases["clearance"].find("skipped") is not None
    assert all(c.find("failure") is None for c in cases.values())

"""``qpsfly check --junit-xml FILE``: the check report as JUnit XML, one test case per row.

CI systems (GitLab, Jenkins, GitHub test reporters) show each check: a FAIL row is a
``<failure>``, a row that measured nothing (SKIP) or whose limit is not configured (n/a) is
``<skipped>``, and when the verdict is INCONCLUSIVE an extra ``verdict`` case is skipped with
the unmeasured safety conditions, so an inconclusive log never shows as all green.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

from qpsfly.errors import LogError
from qpsfly.fileio import atomic_output
from qpsfly.telemetry.check import CheckReport, CheckRow, CheckStatus, CheckVerdict

__all__ = ["junit_xml", "write_junit_xml"]


def _num(v: float | None, unit: str) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.6g} {unit}".rstrip()


def _statement(row: CheckRow) -> str:
    text = f"{row.name}: {_num(row.value, row.unit)} (limit {row.op} {_num(row.limit, row.unit)})"
    if row.first_t_s is not None and row.first_value is not None:
        text += f"; first at t = {row.first_t_s:.3f} s: {_num(row.first_value, row.unit)}"
    return text


def junit_xml(report: CheckReport, *, suite_name: str = "qpsfly check") -> ET.ElementTree:
    """The report as a JUnit ``<testsuites>`` document (one ``<testsuite>`` per log)."""
    rows = list(report.rows)
    cases = []
    for row in rows:
        case = ET.Element("testcase", name=row.name, classname="qpsfly.check")
        if row.status is CheckStatus.FAIL:
            ET.SubElement(case, "failure", message=_statement(row), type="FAIL").text = (
                row.detail or None)
        elif row.status in (CheckStatus.SKIP, CheckStatus.NOT_APPLICABLE):
            reason = "not measured" if row.status is CheckStatus.SKIP else "not configured"
            ET.SubElement(case, "skipped", message=f"{reason}: {row.detail or row.name}")
        if row.detail and row.status is not CheckStatus.FAIL:
            ET.SubElement(case, "system-out").text = row.detail
        cases.append(case)
    if report.verdict is CheckVerdict.INCONCLUSIVE:
        case = ET.Element("testcase", name="verdict", classname="qpsfly.check")
        missing = ", ".join(c.value for c in report.unmeasured)
        ET.SubElement(case, "skipped", message=f"INCONCLUSIVE: not measured: {missing}")
        cases.append(case)
    n_fail = sum(1 for c in cases if c.find("failure") is not None)
    n_skip = sum(1 for c in cases if c.find("skipped") is not None)
    suites = ET.Element("testsuites", name=suite_name, tests=str(len(cases)),
                        failures=str(n_fail), errors="0", skipped=str(n_skip))
    suite = ET.SubElement(suites, "testsuite", name=f"{suite_name} {report.path}",
                          tests=str(len(cases)), failures=str(n_fail), errors="0",
                          skipped=str(n_skip))
    props = ET.SubElement(suite, "properties")
    ET.SubElement(props, "property", name="verdict", value=report.verdict.value.upper())
    ET.SubElement(props, "property", name="log", value=str(report.path))
    suite.extend(cases)
    tree = ET.ElementTree(suites)
    ET.indent(tree)
    return tree


def write_junit_xml(report: CheckReport, path: str | Path) -> Path:
    """Write :func:`junit_xml` of ``report`` to ``path`` (atomically for regular files)."""
    tree = junit_xml(report)
    with atomic_output(path, LogError, "JUnit XML") as tmp:
        tree.write(tmp, encoding="utf-8", xml_declaration=True)
    return Path(path)

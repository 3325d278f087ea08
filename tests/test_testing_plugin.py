"""The pytest plugin users get (entry point pytest11): fixtures, log keeping, start errors."""

from __future__ import annotations

import pytest

pytest_plugins = ["pytester"]

USER_TESTS = '''
import pytest
from qpsfly.mavlink.link import MavlinkLink


def test_vehicle_answers_and_logs(sitl, flight_log):
    with MavlinkLink(sitl.url) as link:
        identity = link.wait_vehicle(30.0)
        assert identity.system_id == sitl.sysid
    log = flight_log(sitl)
    assert not sitl.running
    assert len(log.topic("/vehicle/state")) > 0


def test_failing_keeps_its_log(sitl, flight_log):
    log = flight_log(sitl)
    assert log.has_topic("/no/such/topic"), "deliberate failure"


def test_a_vehicle_that_cannot_start_reports_why(make_sitl, tmp_path):
    from qpsfly.testing.sitl import SitlStartError

    with pytest.raises(SitlStartError) as info:
        make_sitl(mission=tmp_path / "missing.toml")
    assert "missing.toml" in str(info.value) and "exited with code 2" in str(info.value)
'''


@pytest.mark.slow
@pytest.mark.parametrize("keep", [False, True])
def test_plugin_fixtures_and_log_retention(pytester, keep):
    pytester.makepyfile(test_user=USER_TESTS)
    args = ["-p", "no:cacheprovider", f"--basetemp={pytester.path / 'tmp'}"]
    result = pytester.runpytest_subprocess(*args, *(["--qpsfly-keep-logs"] if keep else []))
    result.assert_outcomes(passed=2, failed=1)
    result.stdout.fnmatch_lines(["*qpsfly flight logs*", "*sitl-*.mcap*"])
    logs = {p.parent.name: p for p in (pytester.path / "tmp").rglob("sitl-*.mcap")}
    kept = {name.rstrip("0123456789") for name in logs}
    assert "test_failing_keeps_its_log" in kept  # a failed test's log is always kept
    assert ("test_vehicle_answers_and_logs" in kept) is keep

"""User-facing log assertions and the query API, on a real MCAP log written by the writer.

tests/data/flight_log_v1.mcap is a short SITL-style flight whose rotor speeds exceed 400 rad/s
in 3 samples (the check's own fixture): each assertion must pass where the check passes and
fail, naming the sample, where it fails.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from qpsfly.telemetry.reader import open_log
from qpsfly.testing.assertions import LogAssertionError, assert_log

LOG = Path(__file__).parent / "data" / "flight_log_v1.mcap"


@pytest.fixture(scope="module")
def log():
    return open_log(LOG)


def test_conditions_that_hold_chain(log):
    (assert_log(log).tracking_error_below(0.35).clearance_above(None, 0.65)
     .reached(None, within_s=0.1).topic_rate("/vehicle/state", at_least_hz=50))


def test_rotor_bound_violation_names_the_sample_and_the_limit(log):
    with pytest.raises(LogAssertionError) as info:
        assert_log(log).rotor_speeds_below(400.0)
    text = str(info.value)
    assert text.startswith("rotor speeds below 400 rad/s: rotor speed max (samples)")
    assert "417.125 rad/s at t = 0.000 s" in text and "<= 400 rad/s" in text
    assert "3 samples over" in text
    assert_log(log).rotor_speeds_below(420.0)


def test_tighter_bounds_fail(log):
    with pytest.raises(LogAssertionError, match=r"tracking error below 0.001 m: .* samples over"):
        assert_log(log).tracking_error_below(0.001)
    with pytest.raises(LogAssertionError, match=r"below 500 Hz: 0.02 s between messages"):
        assert_log(log).topic_rate("/vehicle/state", at_least_hz=500)
    with pytest.raises(LogAssertionError, match="clearance above 50 m"):
        assert_log(log).clearance_above(None, 50.0)


def test_a_missing_topic_lists_the_topics_present(log):
    with pytest.raises(LogAssertionError) as info:
        assert_log(log).topic_rate("/no/such", at_least_hz=1)
    assert "no topic '/no/such'" in str(info.value) and "/vehicle/state" in str(info.value)


def test_series_selects_sim_time_window(log):
    every = log.series("/vehicle/state", "position_m")
    part = log.series("/vehicle/state", "position_m", t0=1.0, t1=2.0)
    assert every.values.shape == (len(every.t_s), 3)
    assert part.t_s.min() >= 1.0 and part.t_s.max() <= 2.0 and len(part.t_s) == 51
    keep = (every.t_s >= 1.0) & (every.t_s <= 2.0)
    np.testing.assert_array_equal(part.values, every.values[keep])


def test_within_limits_needs_a_configured_limit(log):
    """The fixture's log configures no kinematic limit: nothing to assert is a failure."""
    with pytest.raises(LogAssertionError, match=r"within the log's limits \(none configured\): "
                       "nothing in the log to check"):
        assert_log(log).within_limits()

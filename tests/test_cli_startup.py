"""A command's start-up runs without the cyclic collector, which comes back on after it."""

from __future__ import annotations

import gc
import weakref

import pytest

from qpsfly.app.cli import main, startup
from qpsfly.app.cli.startup import start_up


class _Node:
    """A reference cycle (only the cyclic collector frees it)."""

    def __init__(self) -> None:
        self.me = self


@pytest.fixture
def collector():
    """Restore the collector's state and unfreeze what a test froze."""
    was_enabled = gc.isenabled()
    yield
    gc.unfreeze()
    if was_enabled:
        gc.enable()
    else:
        gc.disable()


def test_the_collector_is_off_inside_and_on_after_with_the_start_up_frozen(collector):
    gc.enable()
    frozen_before = gc.get_freeze_count()
    with start_up(own_process=True):
        assert not gc.isenabled()
        made_inside = [_Node() for _ in range(100)]
    assert gc.isenabled()
    assert gc.get_freeze_count() >= frozen_before + len(made_inside)
    # frozen: a collection does not free start-up garbage, but it frees what comes after
    inside = weakref.ref(made_inside[0])
    del made_inside
    after = _Node()
    after_ref = weakref.ref(after)
    del after
    gc.collect()
    assert inside() is not None
    assert after_ref() is None


def test_a_collector_that_was_off_stays_off(collector):
    gc.disable()
    with start_up(own_process=True):
        assert not gc.isenabled()
    assert not gc.isenabled()


def test_in_a_caller_s_process_the_collector_is_left_as_it_is(collector, monkeypatch):
    monkeypatch.setattr(startup, "_process_claimed", False)
    gc.enable()
    frozen_before = gc.get_freeze_count()
    with start_up():  # no claim_process(): main() ran a caller's argv in process
        assert gc.isenabled()
    assert gc.get_freeze_count() == frozen_before


def test_an_error_in_the_start_up_turns_the_collector_back_on(collector):
    gc.enable()
    with pytest.raises(ValueError, match="bad mission"), start_up(own_process=True):
        raise ValueError("bad mission")
    assert gc.isenabled()


def test_main_claims_the_process_only_for_its_own_arguments(monkeypatch):
    monkeypatch.setattr(startup, "_process_claimed", False)
    with pytest.raises(SystemExit):
        main(["--version"])  # a caller's argv, in the caller's process
    assert not startup._process_claimed
    monkeypatch.setattr("sys.argv", ["qpsfly", "--version"])
    with pytest.raises(SystemExit):
        main()  # the console script's call
    assert startup._process_claimed

"""pytest plugin (entry point ``pytest11: qpsfly``): SITL vehicles and their flight logs.

Fixtures
--------
``sitl``
    A vehicle on free loopback ports, home at the paper's campus start, ``--speedup max``
    (or ``--qpsfly-speedup``), logging to MCAP; yields a :class:`SitlVehicle` with
    ``.url`` (where a client listens), ``.log_path`` and ``.sysid``. Stopped at teardown.
``make_sitl``
    The factory: ``make_sitl(mission=..., home=..., wind=..., gust=..., drag=..., seed=...,
    signing_key=..., speedup=...)`` starts another vehicle (its own port and system id).
``flight_log``
    A function: ``flight_log(vehicle)`` stops that vehicle (SIGTERM: it finishes its log)
    and returns the log, opened (:class:`qpsfly.telemetry.FlightLogData`).

Logs live under the test's ``tmp_path``. The logs of a test that passed are deleted at
teardown unless ``--qpsfly-keep-logs`` is given; those of a failed test are kept, and their
paths appear in the test's report.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from qpsfly.testing.sitl import SitlProcess

__all__ = ["CAMPUS_START", "SitlVehicle"]

#: The paper's campus start (lat deg, lon deg, alt m AMSL): the ``sitl`` fixture's home.
CAMPUS_START = (32.2318344, -110.9543101, 753.0)
#: System ids handed out by the factory (one process may run several vehicles).
_SYSIDS = itertools.count(101)


@dataclass
class SitlVehicle:
    """A running SITL vehicle owned by a test."""

    process: SitlProcess
    log_path: Path

    @property
    def url(self) -> str:
        """Client URL: ``udpin:127.0.0.1:<port>``."""
        return self.process.url

    @property
    def port(self) -> int:
        return self.process.port

    @property
    def sysid(self) -> int:
        return self.process.sysid

    @property
    def running(self) -> bool:
        return self.process.alive

    def stop(self) -> tuple[int | None, str]:
        """Stop the vehicle (it finishes its log); returns (exit code, its stderr)."""
        return self.process.stop()


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("qpsfly", "qpsfly SITL fixtures")
    group.addoption("--qpsfly-keep-logs", action="store_true", default=False,
                    help="keep the flight logs of passing tests too")
    group.addoption("--qpsfly-speedup", default="max",
                    help="speed-up of fixture vehicles: a number or 'max' (default)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"_qpsfly_report_{report.when}", report)
    logs = getattr(item, "_qpsfly_logs", None)
    if report.when == "call" and report.failed and logs:
        report.sections.append(("qpsfly flight logs", "\n".join(str(p) for p in logs)))


def _failed(item: pytest.Item) -> bool:
    return any(getattr(getattr(item, f"_qpsfly_report_{when}", None), "failed", False)
               for when in ("setup", "call"))


@pytest.fixture
def make_sitl(request: pytest.FixtureRequest, tmp_path: Path
              ) -> Iterator[Callable[..., SitlVehicle]]:
    """Factory of SITL vehicles; every one is stopped at teardown."""
    vehicles: list[SitlVehicle] = []
    request.node._qpsfly_logs = []
    default_speedup = request.config.getoption("--qpsfly-speedup")

    def make(*, mission: str | Path | None = None, home: Any = None,
             wind: tuple[float, float, float] | None = None, gust: float | None = None,
             drag: float | None = None, seed: int | None = None,
             signing_key: bytes | str | Path | None = None, speedup: str | float | None = None,
             sysid: int | None = None, args: tuple[str, ...] = (),
             timeout_s: float = 60.0) -> SitlVehicle:
        sysid = next(_SYSIDS) if sysid is None else sysid
        log_path = tmp_path / f"sitl-{sysid}.mcap"
        if home is None and mission is None:
            home = CAMPUS_START
        process = SitlProcess(sysid=sysid, speedup=str(speedup or default_speedup),
                              mission=mission, home=home, wind=wind, gust=gust, drag=drag,
                              seed=seed, signing_key=signing_key, log_path=log_path, args=args)
        vehicle = SitlVehicle(process, log_path)
        vehicles.append(vehicle)
        request.node._qpsfly_logs.append(log_path)
        process.launch(timeout_s)
        return vehicle

    yield make
    for vehicle in vehicles:
        vehicle.stop()
    if not _failed(request.node) and not request.config.getoption("--qpsfly-keep-logs"):
        for vehicle in vehicles:
            vehicle.log_path.unlink(missing_ok=True)


@pytest.fixture
def sitl(make_sitl: Callable[..., SitlVehicle]) -> SitlVehicle:
    """One vehicle at the campus start, ``--speedup max`` unless ``--qpsfly-speedup``."""
    return make_sitl()


@pytest.fixture
def flight_log() -> Callable[[SitlVehicle], Any]:
    """``flight_log(vehicle)``: stop the vehicle if it runs and return its log, opened."""
    from qpsfly.telemetry.reader import open_log

    def read(vehicle: SitlVehicle):
        code, err = vehicle.stop()
        if not vehicle.log_path.exists():
            tail = " | ".join(err.strip().splitlines()[-3:]) or "(no output)"
            raise AssertionError(f"the vehicle (exit code {code}) wrote no log at "
                                 f"{vehicle.log_path}: {tail}")
        return open_log(vehicle.log_path)

    return read

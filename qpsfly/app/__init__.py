"""The application layer: what the ``qpsfly`` commands run.

Domain packages (terrain, planning, dynamics, protocol, mavlink, telemetry, sim) know
nothing of each other's I/O; this package wires them into user-facing jobs:

* :mod:`qpsfly.app.pipeline` -- mission file -> elevation map -> plan;
* :mod:`qpsfly.app.fly` -- upload (or stream), arm, start, follow a flight to its end;
* :mod:`qpsfly.app.demo` -- the campus mission end to end;
* :mod:`qpsfly.app.progress` -- the one progress renderer of every command;
* :mod:`qpsfly.app.resources` -- the shipped missions (installed as ``qpsfly.missions``);
* :mod:`qpsfly.app.cli` -- the ``qpsfly`` command line, one module per command group.
"""

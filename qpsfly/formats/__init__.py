"""File formats a plan travels in: ``plan.json``, QGC WPL 110 and QGroundControl ``.plan``.

* :mod:`qpsfly.formats.plan_json` -- the project's own plan file (timed waypoints and legs);
* :mod:`qpsfly.formats.wpl` -- QGC WPL 110 text (MAVProxy, Mission Planner, pymavlink);
* :mod:`qpsfly.formats.qgc_plan` -- QGroundControl's JSON ``.plan``.

Readers raise one-line errors naming the file and the problem; writers replace regular
files atomically.
"""

"""MCAP flight logs: the writer (FlightLog), the reader (open_log), checks and reports.

Modules: ``records`` (every custom record declared once; schemas, layouts and field names
come from it), ``schemas`` (jsonschema of every topic), ``encoding`` and ``fastjson``
(message encoding), ``batching`` (what the writer queues), ``mcap_compat`` (the only use
of mcap's private Writer state), ``writer``, ``reader``, ``check`` (the registry of checks
behind ``qpsfly check``) and ``report``. See :mod:`qpsfly.telemetry.writer` for the file
contract and :mod:`qpsfly.telemetry.check` for what ``qpsfly check`` asserts.
"""

from qpsfly.errors import LogError
from qpsfly.telemetry.reader import FlightLogData, LogEvent, RecoveryInfo, TopicData, open_log
from qpsfly.telemetry.writer import FlightLog

__all__ = [
           "FlightLog",
           "FlightLogData",
           "LogError",
           "LogEvent",
           "RecoveryInfo",
           "TopicData",
           "open_log",
]

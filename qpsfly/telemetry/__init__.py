"""MCAP flight logs: the writer (FlightLog), the reader (open_log), checks and reports.

See :mod:`qpsfly.telemetry.writer` for the file contract and :mod:`qpsfly.telemetry.check`
for what ``qpsfly check`` asserts.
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

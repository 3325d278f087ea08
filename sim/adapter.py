"""The MAVLink side of the vehicle: incoming messages become typed calls on the vehicle.

This is the only module of the vehicle that reads MAVLink message fields (the mission
protocol's own messages go to :class:`sim.mission_server.MissionServer`). It owns:

* the signing gate: when a key is configured, nothing unsigned changes any state. Only
  read-only requests are served unsigned (mission download, parameter reads, FTP, and the
  read-only commands); other unsigned commands get COMMAND_ACK DENIED, and every other
  unsigned message (HEARTBEAT, MISSION_ACK, REQUEST_DATA_STREAM, SET_MODE, setpoints,
  uploads, ...) is dropped -- an unsigned HEARTBEAT does not count as a ground station;
* the command table (COMMAND_LONG and COMMAND_INT), each answered with one COMMAND_ACK
  (NaN/inf parameters DENIED, unknown commands UNSUPPORTED);
* MAVLink FTP (no file system: every request NAKed at once, so MAVProxy falls back to the
  plain parameter protocol instead of timing out) and the read-only parameter table;
* GCS heartbeats (the failsafe's input), HEARTBEAT and AUTOPILOT_VERSION going out.

Direct replies (COMMAND_ACK and what a command returns, PARAM_VALUE, FTP, the mission
protocol's answers) go to the address the request came from alone (:mod:`sim.routing`);
broadcasts (STATUSTEXT, MISSION_CURRENT, telemetry) go to everyone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from qpsfly import __version__
from qpsfly.protocol.enums import CopterMode as Mode
from qpsfly.protocol.enums import MavResult, mavlink
from sim.commander import FORCE_DISARM_MAGIC
from sim.mission_server import MissionServer
from sim.offboard import POS_IGNORE, SetpointRequest
from sim.routing import reply_to, source_address
from sim.streams import StreamScheduler, build_message

if TYPE_CHECKING:
    from sim.vehicle import Vehicle

__all__ = ["CAPABILITIES", "MAV_COMP_ID_AUTOPILOT1", "MavlinkAdapter"]

MAV_COMP_ID_AUTOPILOT1 = mavlink.MAV_COMP_ID_AUTOPILOT1

#: AUTOPILOT_VERSION capability bits (MAVSDK refuses missions without MISSION_INT).
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)

# Commands that never change state (allowed unsigned when signing is on).
_READ_ONLY_COMMANDS = {
    mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_GET_HOME_POSITION,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
}
# Messages served unsigned when signing is on: requests that change nothing (commands are
# then sorted by _READ_ONLY_COMMANDS). Everything else unsigned is dropped.
_UNSIGNED_ALLOWED = {
    "COMMAND_LONG", "COMMAND_INT", "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT",
    "MISSION_REQUEST", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "FILE_TRANSFER_PROTOCOL",
}
_PARAM_MESSAGES = {"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"}

# MAVLink FTP (the ftp payload: seq u16, session, opcode, size, req_opcode, burst, pad, offset)
_FTP_HEADER = 12
_FTP_ACK, _FTP_NAK = mavlink.MAV_FTP_OPCODE_ACK, mavlink.MAV_FTP_OPCODE_NAK
_FTP_ACKED = (mavlink.MAV_FTP_OPCODE_TERMINATESESSION, mavlink.MAV_FTP_OPCODE_RESETSESSION)
_FTP_FILE_OPS = (mavlink.MAV_FTP_OPCODE_OPENFILERO, mavlink.MAV_FTP_OPCODE_READFILE,
                 mavlink.MAV_FTP_OPCODE_CREATEFILE, mavlink.MAV_FTP_OPCODE_WRITEFILE)


def _finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


#: A retransmitted command -- COMMAND_LONG with ``confirmation`` > 0, or the same datagram
#: again (same sender and packet sequence number) -- this many wall seconds after the
#: original, with the same parameters, is answered with the original result and not run
#: again: a retry whose ACK was lost must not restart what the first copy started (an AUTO
#: switch arriving after the mission completed would otherwise fly it again).
RETRANSMISSION_WINDOW_S = 10.0
#: Commands remembered for that, at most (oldest forgotten first).
_EXECUTED_MAX = 64


@dataclass(frozen=True)
class _Executed:
    """A command this adapter ran: what it was and what it answered."""

    params: tuple[float, ...]
    packet_seq: int
    result: int
    wall_s: float

    def repeated_by(self, params: list[float], packet_seq: int, confirmation: int,
                    wall_s: float) -> bool:
        same = all(a == b or (math.isnan(a) and math.isnan(b))
                   for a, b in zip(self.params, map(float, params)))
        return (same and wall_s - self.wall_s <= RETRANSMISSION_WINDOW_S
                and (confirmation > 0 or packet_seq == self.packet_seq))


class MavlinkAdapter:
    """Decodes messages for one :class:`sim.vehicle.Vehicle` and queues the replies."""

    def __init__(self, vehicle: Vehicle, signing_required: bool = False):
        self.vehicle = vehicle
        self.signing_required = bool(signing_required)
        #: (address, sysid, compid, command) -> the last state-changing run of it.
        self._executed: dict[tuple, _Executed] = {}

    # ================================================================== in
    def handle(self, msg, wall_s: float) -> None:
        """Process one incoming, already-parsed MAVLink message."""
        v = self.vehicle
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
            return
        if msg.get_srcSystem() == v.sysid and msg.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1:
            return  # our own echo
        signed_ok = (not self.signing_required) or bool(getattr(msg, "_signed", False))
        if not signed_ok and mtype not in _UNSIGNED_ALLOWED:
            return
        if mtype == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                v.commander.gcs_heartbeat(wall_s)
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(msg, signed_ok, wall_s)
            return
        for_us = getattr(msg, "target_system", 0) in (0, v.sysid)
        if mtype in MissionServer.MESSAGE_TYPES:
            v.on_mission_replies(v.missions.handle(msg, wall_s,
                                                   trusted=bool(getattr(msg, "_signed", False))
                                                   or not self.signing_required))
        elif mtype == "SET_MODE":
            if msg.target_system != v.sysid:
                return
            result = v.set_mode(msg.custom_mode).result
            self._reply(msg, self._ack(mavlink.MAVLINK_MSG_ID_SET_MODE, result, msg))
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint_local(msg, wall_s)
        elif mtype == "SET_POSITION_TARGET_GLOBAL_INT":
            self._on_setpoint_global(msg, wall_s)
        elif mtype == "REQUEST_DATA_STREAM" and for_us:
            v.streams.request_data_stream(msg.req_stream_id, float(msg.req_message_rate),
                                          bool(msg.start_stop))
        elif mtype == "FILE_TRANSFER_PROTOCOL" and for_us:
            self._on_ftp(msg)
        elif mtype in _PARAM_MESSAGES and for_us:
            self._on_param_request(msg)

    # -- setpoints --------------------------------------------------------------------------
    def _on_setpoint_local(self, msg, wall_s: float) -> None:
        v = self.vehicle
        if msg.target_system != v.sysid:
            return
        if msg.coordinate_frame not in (mavlink.MAV_FRAME_LOCAL_NED,
                                        mavlink.MAV_FRAME_LOCAL_OFFSET_NED):
            return
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        if msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
            pos = pos + v.frame.enu_to_local_ned(v.reference_state()[0])
        v.setpoint(self._request(msg, pos), wall_s)

    def _on_setpoint_global(self, msg, wall_s: float) -> None:
        v = self.vehicle
        if msg.target_system != v.sysid:
            return
        if msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT:
            alt = float(msg.alt)
        elif msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
            alt = float(msg.alt) + v.home.alt_m
        else:
            return
        pos = np.full(3, np.nan)
        if not int(msg.type_mask) & POS_IGNORE:
            lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
            if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
                return
            x, y, z = v.frame.geodetic_to_enu(lat, lon, alt)
            pos = v.frame.enu_to_local_ned(np.array([float(x), float(y), float(z)]))
        v.setpoint(self._request(msg, pos), wall_s)

    @staticmethod
    def _request(msg, position_ned: np.ndarray) -> SetpointRequest:
        return SetpointRequest(
            int(msg.time_boot_ms), int(msg.type_mask), position_ned,
            np.array([msg.vx, msg.vy, msg.vz], dtype=float),
            np.array([msg.afx, msg.afy, msg.afz], dtype=float))

    def _reply(self, request, *replies) -> None:
        """Queue ``replies`` for the sender of ``request`` alone."""
        address = source_address(request)
        self.vehicle.outbox.extend(reply_to(r, address) for r in replies)

    # -- commands ---------------------------------------------------------------------------
    @staticmethod
    def _ack(command: int, result: int, msg, progress: int = 0, param2: int = 0):
        return mavlink.MAVLink_command_ack_message(
            command, int(result), progress, param2, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _on_command(self, msg, signed_ok: bool, wall_s: float = 0.0) -> None:
        v = self.vehicle
        if msg.target_system != v.sysid or msg.target_component not in (
            0, MAV_COMP_ID_AUTOPILOT1
        ):
            return
        cmd = int(msg.command)
        if msg.get_type() == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                 msg.param7]
            frame = None
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                 msg.z]
            frame = int(msg.frame)
        if not signed_ok and cmd not in _READ_ONLY_COMMANDS:
            self._reply(msg, self._ack(cmd, MavResult.DENIED, msg))
            return
        handler = self._COMMANDS.get(cmd)
        if handler is None:
            self._reply(msg, self._ack(cmd, MavResult.UNSUPPORTED, msg))
            return
        key = (source_address(msg), msg.get_srcSystem(), msg.get_srcComponent(), cmd)
        state_changing = cmd not in _READ_ONLY_COMMANDS
        before = self._executed.get(key) if state_changing else None
        if before is not None and before.repeated_by(
                p, msg.get_seq(), int(getattr(msg, "confirmation", 0)), wall_s):
            self._reply(msg, self._ack(cmd, before.result, msg))
            return
        result, follow_up = handler(self, p, frame)
        if state_changing:
            self._executed.pop(key, None)
            self._executed[key] = _Executed(tuple(p), msg.get_seq(), int(result), wall_s)
            while len(self._executed) > _EXECUTED_MAX:
                self._executed.pop(next(iter(self._executed)))
        self._reply(msg, self._ack(cmd, result, msg), *follow_up)

    def _cmd_arm(self, p, frame):
        if not _finite(p[0], p[1]) or p[0] not in (0.0, 1.0):
            return MavResult.DENIED, []
        if p[0] == 1.0:
            return self.vehicle.arm().result, []
        force = int(p[1]) == FORCE_DISARM_MAGIC
        return self.vehicle.disarm("command", force=force).result, []

    def _cmd_set_mode(self, p, frame):
        if not _finite(p[0], p[1]):
            return MavResult.DENIED, []
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MavResult.DENIED, []
        return self.vehicle.set_mode(int(p[1])).result, []

    def _cmd_mission_start(self, p, frame):
        if not _finite(p[0]):
            return MavResult.DENIED, []
        return self.vehicle.mission_start(int(p[0])).result, []

    def _cmd_set_mission_current(self, p, frame):
        if not _finite(p[0]):
            return MavResult.DENIED, []
        ok = self.vehicle.set_current(int(p[0]))
        return (MavResult.ACCEPTED if ok else MavResult.DENIED), []

    def _cmd_takeoff(self, p, frame):
        if not _finite(p[6]):
            return MavResult.DENIED, []
        absolute = frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
        return self.vehicle.takeoff(float(p[6]), absolute=absolute).result, []

    def _cmd_land(self, p, frame):
        return self.vehicle.set_mode(Mode.LAND).result, []

    def _cmd_rtl(self, p, frame):
        return self.vehicle.set_mode(Mode.RTL).result, []

    def _cmd_change_speed(self, p, frame):
        if not _finite(p[1]) or not 0.1 <= p[1] <= 30.0:
            return MavResult.DENIED, []
        self.vehicle.default_speed_m_s = float(p[1])
        return MavResult.ACCEPTED, []

    def _cmd_set_message_interval(self, p, frame):
        if not _finite(p[0], p[1]):
            return MavResult.DENIED, []
        ok = self.vehicle.streams.set_interval(int(p[0]), float(p[1]))
        return (MavResult.ACCEPTED if ok else MavResult.DENIED), []

    def _cmd_get_message_interval(self, p, frame):
        if not _finite(p[0]):
            return MavResult.DENIED, []
        iv = self.vehicle.streams.interval_us(int(p[0]))
        if iv is None:
            if int(p[0]) != mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                return MavResult.DENIED, []
            iv = 1_000_000  # the 1 Hz wall-clock heartbeat
        return MavResult.ACCEPTED, [mavlink.MAVLink_message_interval_message(int(p[0]), iv)]

    def _cmd_request_message(self, p, frame):
        if not _finite(p[0]):
            return MavResult.DENIED, []
        msg = self.message_by_id(int(p[0]))
        if msg is None:
            return MavResult.DENIED, []
        return MavResult.ACCEPTED, [msg]

    def _cmd_autopilot_capabilities(self, p, frame):
        return MavResult.ACCEPTED, [self.autopilot_version()]

    def _cmd_get_home(self, p, frame):
        return MavResult.ACCEPTED, [build_message("HOME_POSITION", self.vehicle.snapshot())]

    _COMMANDS: ClassVar[dict] = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        mavlink.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        mavlink.MAV_CMD_MISSION_START: _cmd_mission_start,
        mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
        mavlink.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        mavlink.MAV_CMD_NAV_LAND: _cmd_land,
        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        mavlink.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        mavlink.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_autopilot_capabilities,
        mavlink.MAV_CMD_GET_HOME_POSITION: _cmd_get_home,
    }

    # -- MAVLink FTP ------------------------------------------------------------------------
    def _on_ftp(self, msg) -> None:
        payload = bytes(msg.payload)
        if len(payload) < _FTP_HEADER:
            return
        seq, session, opcode = payload[0] | payload[1] << 8, payload[2], payload[3]
        if opcode >= _FTP_ACK:  # an ACK/NAK from the other side: nothing to answer
            return
        terminate = opcode in _FTP_ACKED
        error = (mavlink.MAV_FTP_ERR_FILENOTFOUND if opcode in _FTP_FILE_OPS
                 else mavlink.MAV_FTP_ERR_UNKNOWNCOMMAND)
        reply = bytearray(251)
        reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        reply[2], reply[3] = session, _FTP_ACK if terminate else _FTP_NAK
        reply[4], reply[5] = 0 if terminate else 1, opcode
        if not terminate:
            reply[_FTP_HEADER] = error
        self._reply(msg, mavlink.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(reply)))

    # -- parameters -------------------------------------------------------------------------
    def param_table(self) -> list[tuple[str, float, int]]:
        """(name, value, MAV_PARAM_TYPE) of the read-only parameters."""
        v = self.vehicle
        r32, i32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
        gcs_timeout_s = v.commander.gcs_timeout_s
        return [
            ("SYSID_THISMAV", float(v.sysid), i32),
            ("FS_GCS_ENABLE", 1.0 if gcs_timeout_s > 0 else 0.0, i32),
            ("FS_GCS_TIMEOUT", gcs_timeout_s, r32),
            ("WPNAV_SPEED", v.default_speed_m_s * 100.0, r32),  # cm/s
            ("QPS_MASS", v.params.mass_kg, r32),
            ("QPS_SMAX", v.params.rotor_speed_max_rad_s, r32),
            ("QPS_DELTA", v.delta_m, r32),
        ]

    def _on_param_request(self, msg) -> None:
        """Read-only parameters: PARAM_SET is answered with the unchanged value."""
        table = self.param_table()
        n = len(table)

        def value(i):
            name, val, t = table[i]
            return mavlink.MAVLink_param_value_message(name.encode(), float(val), t, n, i)

        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_LIST":
            self._reply(msg, *(value(i) for i in range(n)))
            return
        wanted = msg.param_id
        if isinstance(wanted, bytes):
            wanted = wanted.decode("ascii", "replace")
        wanted = str(wanted).rstrip("\x00")
        idx = getattr(msg, "param_index", -1) if mtype == "PARAM_REQUEST_READ" else -1
        for i, (name, _, _) in enumerate(table):
            if name == wanted or i == idx:
                self._reply(msg, value(i))
                return

    # ================================================================== out
    def heartbeat(self):
        """HEARTBEAT: ArduCopter quadrotor, custom mode, armed flag, failsafe CRITICAL."""
        v = self.vehicle
        mode = v.mode
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode in (Mode.AUTO, Mode.GUIDED, Mode.RTL):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if mode == Mode.AUTO:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        if v.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if v.commander.critical:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if v.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
            int(mode), status, 3,
        )

    def autopilot_version(self):
        major, minor, patch = (int(x) for x in (__version__.split(".") + ["0", "0"])[:3])
        sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        sysid = self.vehicle.sysid
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5150,
            0x5150_0000 + sysid, [0] * 18,
        )

    def message_by_id(self, msg_id: int):
        """A message answering REQUEST_MESSAGE(msg_id), or None."""
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.autopilot_version()
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        spec = StreamScheduler.spec_for_id(msg_id)
        if spec is None:
            return None
        return build_message(spec.name, self.vehicle.snapshot())

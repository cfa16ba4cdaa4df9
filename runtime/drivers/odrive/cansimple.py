"""ODrive CANSimple protocol, byte for byte (firmware 0.6.x layout; pure encode/decode, no bus I/O).

Frame id: 11-bit standard id ``node_id << 5 | cmd_id`` (node 0..63, cmd 0..31); every multi-byte field is
little-endian; floats are IEEE 754 binary32. Sources: ODrive's CAN protocol page (docs/can-protocol.rst and
docs/_static/can-protocol.csv in github.com/odriverobotics/ODrive: ``can_id = axis_id << 5 | cmd_id``,
"All multibyte values are little endian", Set_Input_Vel = Input_Vel f32 @0 + Torque_FF f32 @4,
Get_Encoder_Estimates = Pos f32 @0 + Vel f32 @4, Set_Controller_Modes = two 32-bit ints, Estop empty,
Encoder estimates as call & response with the RTR bit set) and the firmware 0.6 DBC
(``odrive-cansimple-0.6.x``: Heartbeat = Axis_Error u32 bits 0-31, Axis_State u8 bits 32-39,
Procedure_Result u8 bits 40-47, Trajectory_Done_Flag bit 48; Get_Error = Active_Errors u32 + Disarm_Reason u32;
Clear_Errors = Identify u8; Reboot = Action u8).

Used by the runtime (:mod:`hdlrm.runtime.drivers.odrive.diff_drive`) and by the simulated ODrive nodes of the pybullet
bridge, so both sides of the bus share one definition. Frames are python-can :class:`can.Message` objects;
:func:`frame` / :func:`frame_bytes` convert from/to plain ``(arbitration_id, data)``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any

import can

from hdlrm.runtime.contract.errors import DecodeError

NODE_ID_MAX = 0x3F
CMD_ID_MAX = 0x1F


class Cmd(IntEnum):
    """CANSimple command ids (low 5 bits of the arbitration id)."""

    GET_VERSION = 0x00
    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_ERROR = 0x03
    RX_SDO = 0x04
    TX_SDO = 0x05
    ADDRESS = 0x06
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_POS = 0x0C
    SET_INPUT_VEL = 0x0D
    SET_INPUT_TORQUE = 0x0E
    SET_LIMITS = 0x0F
    SET_TRAJ_VEL_LIMIT = 0x11
    SET_TRAJ_ACCEL_LIMITS = 0x12
    SET_TRAJ_INERTIA = 0x13
    GET_IQ = 0x14
    GET_TEMPERATURE = 0x15
    REBOOT = 0x16
    GET_BUS_VOLTAGE_CURRENT = 0x17
    CLEAR_ERRORS = 0x18
    SET_ABSOLUTE_POSITION = 0x19
    SET_POS_GAIN = 0x1A
    SET_VEL_GAINS = 0x1B
    GET_TORQUES = 0x1C
    GET_POWERS = 0x1D
    ENTER_DFU_MODE = 0x1F


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    SENSORLESS_CONTROL = 5
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13
    ANTICOGGING_CALIBRATION = 14


class ControlMode(IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class ProcedureResult(IntEnum):
    SUCCESS = 0
    BUSY = 1
    CANCELLED = 2
    DISARMED = 3
    NO_RESPONSE = 4
    POLE_PAIR_CPR_MISMATCH = 5
    PHASE_RESISTANCE_OUT_OF_RANGE = 6
    PHASE_INDUCTANCE_OUT_OF_RANGE = 7
    UNBALANCED_PHASES = 8
    INVALID_MOTOR_TYPE = 9
    ILLEGAL_HALL_STATE = 10
    TIMEOUT = 11
    HOMING_WITHOUT_ENDSTOP = 12
    INVALID_STATE = 13
    NOT_CALIBRATED = 14
    NOT_CONVERGING = 15


class AxisError(IntFlag):
    """ODrive 0.6 ``ODriveError`` bits carried in Heartbeat.Axis_Error / Get_Error.Active_Errors."""

    NONE = 0
    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


class RebootAction(IntEnum):
    REBOOT = 0
    SAVE_CONFIGURATION = 1
    ERASE_CONFIGURATION = 2
    ENTER_DFU = 3


class OdriveFrameError(DecodeError):
    """A frame that does not decode as the CANSimple message its id names (wrong length, RTR, ...)."""


def error_names(bits: int) -> str:
    """'WATCHDOG_TIMER_EXPIRED|ESTOP_REQUESTED' for a bit set; unknown bits as hex."""
    if bits == 0:
        return "NONE"
    names = [e.name for e in AxisError if e.value and bits & e.value and e.name]
    rest = bits & ~sum(e.value for e in AxisError)
    if rest:
        names.append(f"0x{rest:x}")
    return "|".join(names)


# --- ids ---------------------------------------------------------------------------------------------


def arbitration_id(node_id: int, cmd: int) -> int:
    if not 0 <= node_id <= NODE_ID_MAX:
        raise ValueError(f"ODrive node id {node_id} outside 0..{NODE_ID_MAX}")
    if not 0 <= cmd <= CMD_ID_MAX:
        raise ValueError(f"CANSimple command id {cmd} outside 0..{CMD_ID_MAX}")
    return (node_id << 5) | cmd


def split_id(arb_id: int) -> tuple[int, int]:
    """arbitration id -> (node_id, cmd_id)."""
    return (arb_id >> 5) & NODE_ID_MAX, arb_id & CMD_ID_MAX


def frame(arb_id: int, data: bytes = b"", *, remote: bool = False, dlc: int | None = None) -> can.Message:
    """A standard-id python-can message (is_rx=False: frames we build are ones we send)."""
    return can.Message(
        arbitration_id=arb_id,
        data=b"" if remote else bytes(data),
        is_extended_id=False,
        is_remote_frame=remote,
        dlc=dlc if dlc is not None else (8 if remote else len(data)),
        is_rx=False,
    )


def frame_bytes(msg: can.Message) -> tuple[int, bytes]:
    return int(msg.arbitration_id), bytes(msg.data)


def _msg(node_id: int, cmd: Cmd, data: bytes = b"") -> can.Message:
    return frame(arbitration_id(node_id, cmd), data)


def _rtr(node_id: int, cmd: Cmd) -> can.Message:
    # ODrive answers a remote frame on the same id; DLC 8 = the length of the expected reply.
    return frame(arbitration_id(node_id, cmd), remote=True, dlc=8)


def _payload(msg: can.Message, cmd: Cmd, n: int) -> bytes:
    if msg.is_extended_id:
        raise OdriveFrameError(f"{cmd.name}: CANSimple uses 11-bit ids, got an extended id")
    if msg.is_remote_frame:
        raise OdriveFrameError(f"{cmd.name}: remote frame carries no data")
    if split_id(msg.arbitration_id)[1] != cmd:
        raise OdriveFrameError(f"frame 0x{msg.arbitration_id:03x} is not {cmd.name}")
    data = bytes(msg.data)
    if len(data) < n:
        raise OdriveFrameError(f"{cmd.name}: {len(data)} data bytes, need {n}")
    return data


# --- messages ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Heartbeat:
    """Cyclic ODrive -> host status (default every 100 ms)."""

    axis_error: int
    axis_state: int
    procedure_result: int = 0
    trajectory_done: bool = False

    def state_name(self) -> str:
        try:
            return AxisState(self.axis_state).name
        except ValueError:
            return f"STATE_{self.axis_state}"


@dataclass(frozen=True)
class EncoderEstimates:
    pos_rev: float
    vel_rev_s: float


@dataclass(frozen=True)
class ErrorStatus:
    active_errors: int
    disarm_reason: int


@dataclass(frozen=True)
class ControllerMode:
    control_mode: int
    input_mode: int


@dataclass(frozen=True)
class InputVel:
    vel_rev_s: float
    torque_ff: float = 0.0


def encode_heartbeat(node_id: int, hb: Heartbeat) -> can.Message:
    data = struct.pack(
        "<IBBBx", hb.axis_error & 0xFFFFFFFF, hb.axis_state, hb.procedure_result, 1 if hb.trajectory_done else 0
    )
    return _msg(node_id, Cmd.HEARTBEAT, data)


def decode_heartbeat(msg: can.Message) -> Heartbeat:
    d = _payload(msg, Cmd.HEARTBEAT, 7)
    err, state, result, flags = struct.unpack_from("<IBBB", d)
    return Heartbeat(err, state, result, bool(flags & 0x01))


def encode_estop(node_id: int) -> can.Message:
    return _msg(node_id, Cmd.ESTOP)


def encode_get_error_request(node_id: int) -> can.Message:
    return _rtr(node_id, Cmd.GET_ERROR)


def encode_get_error(node_id: int, status: ErrorStatus) -> can.Message:
    return _msg(node_id, Cmd.GET_ERROR, struct.pack("<II", status.active_errors, status.disarm_reason))


def decode_get_error(msg: can.Message) -> ErrorStatus:
    return ErrorStatus(*struct.unpack_from("<II", _payload(msg, Cmd.GET_ERROR, 8)))


def encode_set_axis_state(node_id: int, state: int) -> can.Message:
    return _msg(node_id, Cmd.SET_AXIS_STATE, struct.pack("<I", int(state)))


def decode_set_axis_state(msg: can.Message) -> int:
    return int(struct.unpack_from("<I", _payload(msg, Cmd.SET_AXIS_STATE, 4))[0])


def encode_encoder_estimates_request(node_id: int) -> can.Message:
    return _rtr(node_id, Cmd.GET_ENCODER_ESTIMATES)


def encode_encoder_estimates(node_id: int, est: EncoderEstimates) -> can.Message:
    return _msg(node_id, Cmd.GET_ENCODER_ESTIMATES, struct.pack("<ff", est.pos_rev, est.vel_rev_s))


def decode_encoder_estimates(msg: can.Message) -> EncoderEstimates:
    """Position (rev) and velocity (rev/s). A nan or inf is a malformed frame: integrated, one such value would
    leave the odometry nan for good (every later pose derives from it)."""
    est = EncoderEstimates(*struct.unpack_from("<ff", _payload(msg, Cmd.GET_ENCODER_ESTIMATES, 8)))
    if not (math.isfinite(est.pos_rev) and math.isfinite(est.vel_rev_s)):
        raise OdriveFrameError(f"GET_ENCODER_ESTIMATES: non-finite estimate ({est.pos_rev}, {est.vel_rev_s})")
    return est


def encode_set_controller_mode(node_id: int, control_mode: int, input_mode: int) -> can.Message:
    return _msg(node_id, Cmd.SET_CONTROLLER_MODE, struct.pack("<II", int(control_mode), int(input_mode)))


def decode_set_controller_mode(msg: can.Message) -> ControllerMode:
    return ControllerMode(*struct.unpack_from("<II", _payload(msg, Cmd.SET_CONTROLLER_MODE, 8)))


def encode_set_input_vel(node_id: int, vel_rev_s: float, torque_ff: float = 0.0) -> can.Message:
    return _msg(node_id, Cmd.SET_INPUT_VEL, struct.pack("<ff", vel_rev_s, torque_ff))


def decode_set_input_vel(msg: can.Message) -> InputVel:
    return InputVel(*struct.unpack_from("<ff", _payload(msg, Cmd.SET_INPUT_VEL, 8)))


def encode_set_limits(node_id: int, vel_limit_rev_s: float, current_limit_a: float) -> can.Message:
    return _msg(node_id, Cmd.SET_LIMITS, struct.pack("<ff", vel_limit_rev_s, current_limit_a))


def decode_set_limits(msg: can.Message) -> tuple[float, float]:
    return struct.unpack_from("<ff", _payload(msg, Cmd.SET_LIMITS, 8))


def encode_clear_errors(node_id: int, identify: bool = False) -> can.Message:
    return _msg(node_id, Cmd.CLEAR_ERRORS, bytes([1 if identify else 0]))


def decode_clear_errors(msg: can.Message) -> bool:
    # Identify is optional on the wire: an empty Clear_Errors (0.5.x style) means identify = 0.
    d = _payload(msg, Cmd.CLEAR_ERRORS, 0)
    return bool(d[0]) if d else False


def encode_reboot(node_id: int, action: int = RebootAction.REBOOT) -> can.Message:
    return _msg(node_id, Cmd.REBOOT, bytes([int(action)]))


def decode_reboot(msg: can.Message) -> int:
    d = _payload(msg, Cmd.REBOOT, 0)
    return d[0] if d else int(RebootAction.REBOOT)


_DECODERS: dict[int, Any] = {
    Cmd.HEARTBEAT: decode_heartbeat,
    Cmd.GET_ERROR: decode_get_error,
    Cmd.SET_AXIS_STATE: decode_set_axis_state,
    Cmd.GET_ENCODER_ESTIMATES: decode_encoder_estimates,
    Cmd.SET_CONTROLLER_MODE: decode_set_controller_mode,
    Cmd.SET_INPUT_VEL: decode_set_input_vel,
    Cmd.SET_LIMITS: decode_set_limits,
    Cmd.CLEAR_ERRORS: decode_clear_errors,
    Cmd.REBOOT: decode_reboot,
}


def parse(msg: can.Message) -> tuple[int, int, Any]:
    """(node_id, cmd_id, payload) for any CANSimple frame.

    payload is the decoded object for the commands above; ``None`` for a remote request or a command
    without payload (Estop) or one this module does not decode. Raises :class:`OdriveFrameError` for an
    extended id or a payload of the wrong length.
    """
    if msg.is_extended_id:
        raise OdriveFrameError(f"extended id 0x{msg.arbitration_id:x} is not CANSimple")
    node, cmd = split_id(msg.arbitration_id)
    if msg.is_remote_frame or cmd not in _DECODERS:
        return node, cmd, None
    return node, cmd, _DECODERS[cmd](msg)


# --- SDO endpoint access (RxSdo 0x04 / TxSdo 0x05) -------------------------------------------------------
# Layout (firmware 0.6 DBC ``odrive-cansimple-0.6.10.dbc`` BO_ 4 / BO_ 5, and ODrive's official example
# ODriveResources ``examples/can_param_access.py``; research notes in docs/reliability.md):
#   RxSdo byte 0 opcode (0 = read, 1 = write), bytes 1-2 endpoint id u16 LE, byte 3 reserved (0),
#         bytes 4.. value, little-endian, packed by the endpoint's type (absent for a read);
#   TxSdo byte 0 reserved, bytes 1-2 endpoint id u16 LE, byte 3 reserved, bytes 4.. value.
# The examples pack with struct ``'<BHB' + fmt`` (no padding): a float write is 8 bytes, a bool write 5.
# Endpoint ids come from the firmware's flat_endpoints.json (they differ per board and firmware version:
# :mod:`hdlrm.runtime.drivers.odrive.endpoints`).


class SdoOpcode(IntEnum):
    READ = 0x00
    WRITE = 0x01


#: struct formats of the endpoint value types (can_param_access.py ``format_lookup``)
SDO_FORMATS = {"bool": "?", "uint8": "B", "int8": "b", "uint16": "H", "int16": "h",
               "uint32": "I", "int32": "i", "float": "f"}


@dataclass(frozen=True)
class RxSdo:
    """Host -> ODrive endpoint access. ``value`` holds the packed value bytes (empty for a read)."""

    opcode: int
    endpoint_id: int
    value: bytes = b""


@dataclass(frozen=True)
class TxSdo:
    """ODrive -> host: the reply to a read (and, since fw 0.6.11, the confirmation of a write)."""

    endpoint_id: int
    value: bytes = b""

    def unpack(self, type_name: str) -> Any:
        fmt = "<" + SDO_FORMATS[type_name]
        if len(self.value) < struct.calcsize(fmt):
            raise OdriveFrameError(f"TxSdo endpoint {self.endpoint_id}: {len(self.value)} value bytes for {type_name}")
        return struct.unpack_from(fmt, self.value)[0]


def pack_sdo_value(type_name: str, value: Any) -> bytes:
    return struct.pack("<" + SDO_FORMATS[type_name], value)


def encode_rxsdo_read(node_id: int, endpoint_id: int) -> can.Message:
    return _msg(node_id, Cmd.RX_SDO, struct.pack("<BHB", SdoOpcode.READ, endpoint_id, 0))


def encode_rxsdo_write(node_id: int, endpoint_id: int, type_name: str, value: Any) -> can.Message:
    head = struct.pack("<BHB", SdoOpcode.WRITE, endpoint_id, 0)
    return _msg(node_id, Cmd.RX_SDO, head + pack_sdo_value(type_name, value))


def decode_rxsdo(msg: can.Message) -> RxSdo:
    d = _payload(msg, Cmd.RX_SDO, 4)
    op, ep, _ = struct.unpack_from("<BHB", d)
    return RxSdo(op, ep, d[4:])


def encode_txsdo(node_id: int, endpoint_id: int, value: bytes) -> can.Message:
    return _msg(node_id, Cmd.TX_SDO, struct.pack("<BHB", 0, endpoint_id, 0) + bytes(value))


def decode_txsdo(msg: can.Message) -> TxSdo:
    d = _payload(msg, Cmd.TX_SDO, 4)
    _, ep, _ = struct.unpack_from("<BHB", d)
    return TxSdo(ep, d[4:])


_DECODERS[Cmd.RX_SDO] = decode_rxsdo
_DECODERS[Cmd.TX_SDO] = decode_txsdo

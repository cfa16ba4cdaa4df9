"""A test double that plays ODrive axes on a python-can virtual bus (decodes commands, answers like firmware)."""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator
from dataclasses import dataclass, field

import can

from hdlrm.runtime.drivers.odrive import cansimple as od

_channels = itertools.count()


def fresh_channel(prefix: str = "hdlrm-test") -> str:
    """A virtual-bus channel name no other test uses (virtual channels are process-global)."""
    return f"{prefix}-{next(_channels)}"


@dataclass
class Axis:
    node_id: int
    state: int = od.AxisState.IDLE
    error: int = 0
    control_mode: int | None = None
    input_mode: int | None = None
    input_vel: float | None = None
    pos_rev: float = 0.0
    log: list[tuple[int, object]] = field(default_factory=list)  # (cmd, payload) in arrival order
    # SDO endpoint values written over RxSdo (endpoint id -> packed value bytes); RxSdo frames are kept
    # out of ``log`` / ``frames`` (see FakeODrives.sdo_frames) so command-sequence tests stay readable
    endpoints: dict[int, bytes] = field(default_factory=dict)


class FakeODrives:
    """Reads every frame for its node ids; ``process()`` is explicit so tests stay deterministic."""

    def __init__(self, channel: str, node_ids=(0, 1), *, answer_sdo: bool = True):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.axes = {n: Axis(n) for n in node_ids}
        self.frames: list[can.Message] = []
        self.sdo_frames: list[can.Message] = []
        #: False: ignore RxSdo like firmware without SDO support (read-back never comes)
        self.answer_sdo = answer_sdo

    def close(self) -> None:
        self.bus.shutdown()

    def process(self, timeout: float = 0.0) -> int:
        n = 0
        while (msg := self.bus.recv(timeout)) is not None:
            timeout = 0.0
            n += 1
            node, cmd, payload = od.parse(msg)
            ax = self.axes.get(node)
            if cmd == od.Cmd.RX_SDO:
                self.sdo_frames.append(msg)
                if ax is not None and self.answer_sdo:
                    self._sdo(ax, payload)
                continue
            self.frames.append(msg)
            if ax is None:
                continue
            ax.log.append((cmd, payload))
            if cmd == od.Cmd.SET_AXIS_STATE:
                ax.state = payload if not ax.error else od.AxisState.IDLE
            elif cmd == od.Cmd.SET_CONTROLLER_MODE:
                ax.control_mode, ax.input_mode = payload.control_mode, payload.input_mode
            elif cmd == od.Cmd.SET_INPUT_VEL:
                ax.input_vel = payload.vel_rev_s
            elif cmd == od.Cmd.ESTOP:
                ax.error |= od.AxisError.ESTOP_REQUESTED
                ax.state = od.AxisState.IDLE
            elif cmd == od.Cmd.CLEAR_ERRORS:
                ax.error = 0
            elif cmd == od.Cmd.GET_ENCODER_ESTIMATES and msg.is_remote_frame:
                self.send_encoder(node)
        return n

    def _sdo(self, ax: Axis, req: od.RxSdo) -> None:
        """Endpoint access as firmware 0.6.11: a write stores and is confirmed, a read answers the value."""
        if req.opcode == od.SdoOpcode.WRITE:
            ax.endpoints[req.endpoint_id] = req.value
        self.bus.send(od.encode_txsdo(ax.node_id, req.endpoint_id, ax.endpoints.get(req.endpoint_id, b"")))

    def cmds(self, node: int) -> list[int]:
        return [c for c, _ in self.axes[node].log]

    def send_heartbeat(self, node: int) -> None:
        ax = self.axes[node]
        self.bus.send(od.encode_heartbeat(node, od.Heartbeat(ax.error, ax.state, 0, False)))

    def send_encoder(self, node: int, vel: float | None = None) -> None:
        ax = self.axes[node]
        v = ax.input_vel or 0.0 if vel is None else vel
        self.bus.send(od.encode_encoder_estimates(node, od.EncoderEstimates(ax.pos_rev, v)))


class ManualClock:
    """A clock the test moves by hand (``clock.t += dt``), for drivers that take ``clock=``."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@contextlib.contextmanager
def clocked_motors(robot=None, feed_period_s: float = 0.05) -> Iterator[tuple]:
    """DiffDriveMotors on a fresh virtual bus with two simulated ODrives (nodes 0, 1) and a manual clock,
    no receive thread (the test calls ``nodes.process()`` / ``motors.feed()``); yields (motors, nodes, clock)."""
    from hdlrm.runtime.config import CanConfig
    from hdlrm.runtime.contract.robot import RobotDescription
    from hdlrm.runtime.drivers.odrive.diff_drive import DiffDriveMotors

    ch = fresh_channel()
    clock = ManualClock()
    nodes = FakeODrives(ch, (0, 1))
    motors = DiffDriveMotors(robot or RobotDescription(), CanConfig(channel=ch), clock=clock, threaded_rx=False,
                             feed_period_s=feed_period_s)
    try:
        yield motors, nodes, clock
    finally:
        motors.close()
        nodes.close()

"""A ControlLoop on a real virtual CAN bus with the test playing the ODrives, driven in fake time."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.control.loop import ControlLoop
from hdlrm.runtime.drivers.odrive.diff_drive import DiffDriveMotors
from hdlrm.runtime.policies.onnx_q import OnnxPolicy
from hdlrm.runtime.ros2 import messages as m

from .odrive_node import FakeODrives, fresh_channel
from .onnx_policy import action_index, default_metadata, write_policy


class FakeClock:
    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def scan_msg(
    n: int = 360,
    r: float = 5.0,
    angle_min: float = -math.pi,
    span: float = 2 * math.pi,
    obstacle: tuple[float, float] | None = None,
    range_min: float = 0.1,
    range_max: float = 10.0,
) -> m.LaserScan:
    """Uniform ranges r; ``obstacle=(bearing_rad, dist)`` puts a 10-degree-wide object there."""
    inc = span / n
    ranges = np.full(n, r, dtype=np.float32)
    if obstacle is not None:
        ang = angle_min + inc * np.arange(n)
        d = (ang - obstacle[0] + np.pi) % (2 * np.pi) - np.pi
        ranges[np.abs(d) <= math.radians(5)] = obstacle[1]
    return m.LaserScan(
        m.Header(m.Time(0, 0), "laser"),
        angle_min,
        angle_min + inc * (n - 1),
        inc,
        0.0,
        1 / 30,
        range_min,
        range_max,
        ranges,
        np.zeros(0, np.float32),
    )


def odom_msg(x=0.0, y=0.0, yaw=0.0, v=0.0, w=0.0) -> m.Odometry:
    o = m.Odometry(m.Header(m.Time(0, 0), "odom"), "base_link")
    o.pose.pose.position.x, o.pose.pose.position.y = x, y
    o.pose.pose.orientation = m.yaw_to_quaternion(yaw)
    o.twist.twist.linear.x, o.twist.twist.angular.z = v, w
    return o


def goal_msg(x: float, y: float) -> m.PoseStamped:
    g = m.PoseStamped(m.Header(m.Time(0, 0), "odom"))
    g.pose.position.x, g.pose.position.y = x, y
    return g


@dataclass
class Rig:
    loop: ControlLoop
    motors: DiffDriveMotors
    nodes: FakeODrives
    clock: FakeClock
    cmd_vel: list[tuple[float, float, float]] = field(default_factory=list)

    def close(self) -> None:
        self.motors.close()
        self.nodes.close()

    def step(self, dt: float = 1 / 30, scan: m.LaserScan | None = None, odom: m.Odometry | None = None):
        """Advance time, deliver odom then scan; returns the CycleResult."""
        self.clock.t += dt
        self.loop.on_odom(odom if odom is not None else odom_msg())
        res = self.loop.on_scan(scan if scan is not None else scan_msg())
        self.nodes.process()
        return res

    def advance(self, dt: float, tick_every: float = 0.02) -> None:
        """Let ``dt`` pass with the watchdog ticking every ``tick_every`` s, as the runtime's watchdog thread
        does (jumping the clock without ticks is a stall of the whole loop)."""
        end = self.clock.t + dt
        while self.clock.t < end - 1e-12:
            self.clock.t = min(self.clock.t + tick_every, end)
            self.loop.tick()

    def wheel_vel(self) -> tuple[float | None, float | None]:
        return self.nodes.axes[0].input_vel, self.nodes.axes[1].input_vel


def make_rig(tmp_path, cfg: RuntimeConfig | None = None, prefer=(0.4, 0.0), meta=None, arch="fixed",
             policy=None, smoother: bool | None = False) -> Rig:
    """A started loop on fake ODrives; ``policy``: any Policy (default: a generated ONNX model).

    ``smoother``: the velocity smoother is off by default here, because the rig's tests check rules on the
    command as the policy chose it (0.4 m/s in the first cycle); None = as ``cfg`` says. Its own tests are
    tests/runtime/test_velocity_smoother.py."""
    if policy is None:
        meta = meta or default_metadata()
        path = write_policy(tmp_path / "policy.onnx", meta, arch, prefer=action_index(meta, *prefer))
        policy = OnnxPolicy(path)
    cfg = cfg or RuntimeConfig()
    if smoother is not None:
        cfg.smoother.enabled = smoother
    cfg.can.channel = fresh_channel("loop")
    nodes = FakeODrives(cfg.can.channel, (cfg.robot.left.node_id, cfg.robot.right.node_id))
    clock = FakeClock()
    motors = DiffDriveMotors(
        cfg.robot, cfg.can, clock=clock, threaded_rx=False, feed_period_s=cfg.control.watchdog_feed_period_s
    )
    rig = Rig(None, motors, nodes, clock)  # type: ignore[arg-type]
    rig.loop = ControlLoop(
        policy, cfg, motors, clock=clock, publish_cmd_vel=lambda v, w, t: rig.cmd_vel.append((v, w, t))
    )
    rig.loop.start()
    nodes.process()
    return rig


def rig_with_goal(tmp_path, cfg: RuntimeConfig | None = None, **kw) -> Iterator[Rig]:
    """The body of the tests' common ``rig`` fixture: a rig (default, or ``make_rig(tmp_path, cfg, **kw)``)
    with a goal 5 m ahead, closed after."""
    r = make_rig(tmp_path, cfg, **kw)
    try:  # closed even when the test fails (goal_rig throws the failure in here)
        r.loop.on_goal(goal_msg(5.0, 0.0))
        yield r
    finally:
        r.close()


#: ``with goal_rig(tmp_path, cfg, **kw) as r:`` -- rig_with_goal for a test that builds its own config
goal_rig = contextmanager(rig_with_goal)


def motor_rev_s(v: float) -> float:
    """Left wheel motor rev/s for linear velocity v (m/s) with the bundled robot (unsigned)."""
    r = RuntimeConfig().robot
    return v / (2 * math.pi * r.wheel_radius_m) * r.gear_ratio

"""The pybullet bridge: physics world + simulated ODrive nodes on a CAN bus + sensors in the runtime's wire format.

:class:`BridgeSim` is transport-agnostic and runs entirely in simulation time: each physics step it reads
the CAN bus (the simulated ODrives answer and enforce their watchdog), steps pybullet, and at the sensor
rate produces a :class:`SensorFrame` (LiDAR ranges, ground-truth odometry, optional camera) and updates the
episode's :class:`EpisodeMonitor` (success / collision / timeout and the paper's metrics, defined as in
the fast simulator). :func:`frame_messages` turns a frame into the ROS 2 messages the runtime subscribes to,
and :class:`ZenohSensorPublisher` publishes them with :class:`hdlrm.runtime.transport.zenoh_transport.ZenohTransport`.

Used by ``hdlrm-sim`` (two processes, paced to wall time), by sim-in-the-loop (one process, as fast as it
computes) and by ``hdlrm-eval --backend pybullet|loop``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import can
import numpy as np

from hdlrm.runtime.config import TopicsConfig
from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.runtime.contract.model_meta import ImageSpec
from hdlrm.runtime.contract.robot import RobotDescription
from hdlrm.runtime.ros2.messages import (
    Header,
    Image,
    LaserScan,
    Odometry,
    Point,
    Pose,
    PoseStamped,
    PoseWithCovariance,
    Time,
    Twist,
    TwistWithCovariance,
    Vector3,
    yaw_to_quaternion,
)
from hdlrm.runtime.transport.zenoh_transport import ZenohTransport
from hdlrm.sim_bridge.bullet.world import BulletWorld, RobotState
from hdlrm.sim_bridge.devices.odrive_sim import OdriveSimConfig, SimulatedOdrives, axes_for
from hdlrm.sim_bridge.fast.vec_env import NEAR_CONTACT_M
from hdlrm.sim_bridge.task.metrics import EpisodeRecord
from hdlrm.sim_bridge.worlds import Scenario, static_clearance
from hdlrm.sim_bridge.worlds.config import LidarSpec

ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
LIDAR_FRAME = "laser"
CAMERA_FRAME = "camera"


def odrive_config_for(robot: RobotDescription, **overrides: Any) -> OdriveSimConfig:
    """ODrive settings for a robot: VEL_RAMP rate = the robot's acceleration limit, a torque limit of a
    10 A current limit (the fast simulator's accel_max then applies through the ramp, not through slip) and
    ``vel_limit`` = the description's motor speed limit."""
    ramp = robot.accel_max / (2 * math.pi * robot.wheel_radius) * robot.gear_ratio
    torque = 10.0 * robot.torque_constant * robot.gear_ratio
    base = OdriveSimConfig(
        vel_ramp_rate_rev_s2=ramp, max_wheel_torque_nm=torque, vel_limit_rev_s=float(robot.max_motor_rev_s)
    )
    return replace(base, **overrides)


@dataclass
class SensorFrame:
    t: float  # simulation time (s), continuous across episodes
    ranges: np.ndarray  # (beams,) float32 m, +inf = no return
    state: RobotState
    depth: np.ndarray | None = None  # (H, W) float32 m; only on frames where the camera rendered
    rgb: np.ndarray | None = None  # (H, W, 3) uint8


@dataclass
class EpisodeResult(EpisodeRecord):
    """One finished episode: the one :class:`EpisodeRecord` (the fields every backend fills) plus what only
    pybullet knows. ``EpisodeRecord.from_attrs`` drops the extras for the metrics and the JSON."""

    physical_contact: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


class EpisodeMonitor:
    """Success / collision / timeout and the metric accumulators, evaluated once per sensor frame."""

    def __init__(self, sc: Scenario):
        self.sc = sc
        self.frames = 0
        self.contact_frames = 0
        self.path_length = 0.0
        self.min_ped = math.inf
        self._prev: tuple[float, float] | None = None
        self.result: EpisodeResult | None = None

    def clearance(self, x: float, y: float, peds_xy: np.ndarray) -> tuple[float, float]:
        """(clearance to anything, to pedestrians): robot surface to obstacle surface, m (as the fast sim)."""
        sc = self.sc
        r = sc.robot.radius
        static = float(static_clearance(np.array(x), np.array(y), sc.walls, sc.cylinders, sc.boxes)) - r
        ped = math.inf
        if len(peds_xy):
            ped = float((np.hypot(peds_xy[:, 0] - x, peds_xy[:, 1] - y) - sc.peds.radius).min()) - r
        return min(static, ped), ped

    def update(self, t: float, st: RobotState, peds_xy: np.ndarray, energy_j: float,
               touched: bool) -> EpisodeResult | None:
        """t: episode time; peds_xy: pedestrian positions now; touched: physical contact since last call."""
        if self.result is not None:
            return self.result
        sc = self.sc
        if self._prev is not None:
            self.path_length += math.hypot(st.x - self._prev[0], st.y - self._prev[1])
        self._prev = (st.x, st.y)
        self.frames += 1
        clear, ped = self.clearance(st.x, st.y, peds_xy)
        self.min_ped = min(self.min_ped, ped)
        if clear < NEAR_CONTACT_M or touched:
            self.contact_frames += 1
        collision = clear <= 0.0 or touched
        reached = math.hypot(sc.goal[0] - st.x, sc.goal[1] - st.y) <= sc.goal_tolerance
        success = reached and not collision
        timeout = t >= sc.time_limit_s - 1e-9 and not (success or collision)
        if success or collision or timeout:
            self.result = EpisodeResult(
                env_type=sc.env_type, seed=sc.seed, success=success, collision=collision, timeout=timeout,
                path_length=self.path_length, shortest_path_length=sc.shortest_path_length, energy_j=energy_j,
                time_s=t, frames=self.frames, contact_frames=self.contact_frames, min_ped_distance=self.min_ped,
                physical_contact=touched,
            )
        return self.result


#: pybullet steps faster than this cannot keep real time (and 1e12 Hz would never end an episode).
MAX_PHYSICS_HZ = 10_000.0


def check_sim_rates(physics_hz: float, sensor_hz: float, camera_hz: float = 10.0,
                    names: tuple[str, str, str] = ("--physics-hz", "--sensor-hz", "--camera-hz")) -> None:
    """Raise ConfigError unless 0 < sensor_hz <= physics_hz <= MAX_PHYSICS_HZ and 0 < camera_hz <=
    physics_hz, all finite (nan passed every comparison's negation and ran; inf overflowed a step count)."""
    p, s, c = names
    if not (math.isfinite(physics_hz) and 0 < physics_hz <= MAX_PHYSICS_HZ):
        raise ConfigError(f"{p} = {physics_hz:g} is outside its range (0, {MAX_PHYSICS_HZ:g}]")
    if not (math.isfinite(sensor_hz) and 0 < sensor_hz <= physics_hz):
        raise ConfigError(f"{s} = {sensor_hz:g} is outside its range (0, {p} = {physics_hz:g}]")
    if not (math.isfinite(camera_hz) and 0 < camera_hz <= physics_hz):
        raise ConfigError(f"{c} = {camera_hz:g} is outside its range (0, {p} = {physics_hz:g}]")


class BridgeSim:
    """A pybullet robot whose two wheels are driven by simulated ODrives on ``bus``; sim time only."""

    def __init__(
        self,
        scenario: Scenario,
        bus: can.BusABC,
        *,
        robot: RobotDescription | None = None,
        odrive: OdriveSimConfig | None = None,
        physics_hz: float = 240.0,
        sensor_hz: float = 30.0,
        camera: ImageSpec | None = None,
        camera_hz: float = 10.0,
        lidar_noise: bool = True,
    ):
        check_sim_rates(physics_hz, sensor_hz, camera_hz)
        self.world = BulletWorld(scenario, physics_hz=physics_hz, camera=camera, lidar_noise=lidar_noise)
        # the ODrives sit on the bus as the runtime's robot description says (node ids, directions, gear);
        # the physics is the scenario's robot (the same description unless a test moves the node ids)
        mounted = robot or scenario.robot
        self.odrive_cfg = odrive or odrive_config_for(scenario.robot)
        self.axes = axes_for(mounted, self.world.left, self.world.right, self.odrive_cfg)
        self.odrives = SimulatedOdrives(bus, list(self.axes), self.odrive_cfg)
        self.sensor_period = 1.0 / sensor_hz
        self.camera = camera
        # TinyRenderer costs ~15 ms a frame: render at the control rate, not the LiDAR's
        self.camera_period = 1.0 / camera_hz
        self._next_camera = 0.0
        self._t_offset = 0.0  # sim time of the finished episodes: the clock never goes back
        self._start(scenario)

    def _start(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.monitor = EpisodeMonitor(scenario)
        self.episode_t0 = 0.0
        self._next_frame = self.sensor_period
        self._touched = False
        self.last_frame: SensorFrame | None = None

    def load(self, scenario: Scenario) -> None:
        """Next episode: a new world, robot at the new start. The ODrives keep running (state, errors,
        watchdog) on the same clock, which continues from where the last episode ended."""
        self._t_offset += self.world.t
        self.world.load(scenario)
        for a, wheel in zip(self.axes, (self.world.left, self.world.right), strict=True):
            a.wheel = wheel
            # the robot starts the new episode at rest: no setpoint (or ramp) carried over from the last one
            a.input_vel = a.setpoint = 0.0
            a.update(self.t, 0.0)  # the new wheel joints start without a command: apply this axis' state
        self._start(scenario)

    @property
    def t(self) -> float:
        """Simulation time (s) since this bridge started, across episodes."""
        return self._t_offset + self.world.t

    @property
    def episode_t(self) -> float:
        return self.world.t

    @property
    def frame_due(self) -> bool:
        return self.world.t >= self._next_frame - 1e-9

    def step_physics(self) -> None:
        """Read the bus, run the ODrives (watchdog, ramps), one physics step."""
        w = self.world
        t = self.t
        self.odrives.poll(t)
        self.odrives.update(t, w.dt)
        w.step()
        self._touched |= w.in_contact

    def snapshot(self) -> SensorFrame:
        """A frame of the current state without advancing the sensor schedule or the episode."""
        w = self.world
        depth = rgb = None
        if self.camera is not None:
            depth, rgb = w.camera()
        return SensorFrame(self.t, w.lidar(), w.robot_state(), depth, rgb)

    def sense(self) -> SensorFrame:
        """Take the sensor frame now and evaluate the episode."""
        w = self.world
        self._next_frame += self.sensor_period
        st = w.robot_state()
        depth = rgb = None
        if self.camera is not None and self.t >= self._next_camera - 1e-9:
            depth, rgb = w.camera()
            self._next_camera = self.t + self.camera_period - 1e-9
        frame = SensorFrame(self.t, w.lidar(), st, depth, rgb)
        self.monitor.update(w.t, st, w.ped_positions(), w.energy_j, self._touched)
        self._touched = False
        self.last_frame = frame
        return frame

    def advance(self) -> SensorFrame:
        """Physics until the next sensor tick, then the frame."""
        while not self.frame_due:
            self.step_physics()
        return self.sense()

    @property
    def done(self) -> EpisodeResult | None:
        return self.monitor.result

    def close(self) -> None:
        self.world.close()


# --- messages -------------------------------------------------------------------------------------------


def _header(t: float, frame_id: str) -> Header:
    return Header(Time.from_sec(t), frame_id)


def driver_ranges(ranges: np.ndarray, lid: LidarSpec) -> np.ndarray:
    """The ranges a REP 117 LiDAR driver would publish for a simulated scan: a reading that noise pushed
    past range_max is 'no return' (+inf), one below range_min 'too close' (-inf) -- never an out-of-limits
    value, which the runtime counts as invalid (and treats as blocked in the direction of travel)."""
    r = np.asarray(ranges, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        r = np.where(r > lid.range_max, np.float32(np.inf), r)
        return np.where(r < lid.range_min, np.float32(-np.inf), r)


def scan_message(frame: SensorFrame, sc: Scenario, sensor_period: float) -> LaserScan:
    """The LaserScan a REP 117 driver would publish (:func:`driver_ranges`)."""
    lid = sc.lidar
    n = len(frame.ranges)
    ranges = driver_ranges(frame.ranges, lid)
    return LaserScan(
        header=_header(frame.t, LIDAR_FRAME),
        angle_min=lid.angle_min,
        angle_max=lid.angle_min + (n - 1) * lid.angle_increment,  # ROS: angle of the last beam
        angle_increment=lid.angle_increment,
        time_increment=0.0,  # all beams at one instant (the fast simulator's model)
        scan_time=sensor_period,
        range_min=lid.range_min,
        range_max=lid.range_max,
        ranges=ranges,
    )


def odom_message(frame: SensorFrame) -> Odometry:
    st = frame.state
    pose = Pose(Point(st.x, st.y, 0.0), yaw_to_quaternion(st.yaw))
    twist = Twist(Vector3(st.v, 0.0, 0.0), Vector3(0.0, 0.0, st.omega))  # in the child (base) frame
    return Odometry(_header(frame.t, ODOM_FRAME), BASE_FRAME, PoseWithCovariance(pose), TwistWithCovariance(twist))


def goal_message(sc: Scenario, t: float) -> PoseStamped:
    return PoseStamped(_header(t, ODOM_FRAME), Pose(Point(sc.goal[0], sc.goal[1], 0.0)))


def image_messages(frame: SensorFrame) -> tuple[Image | None, Image | None]:
    """(depth 32FC1 metres with NaN = no return, colour rgb8), when the frame carries a camera image."""
    if frame.depth is None:
        return None, None
    d = np.where(np.isfinite(frame.depth), frame.depth, np.nan).astype(np.float32)
    depth = Image.from_array(d, "32FC1", _header(frame.t, CAMERA_FRAME))
    rgb = Image.from_array(frame.rgb, "rgb8", _header(frame.t, CAMERA_FRAME)) if frame.rgb is not None else None
    return depth, rgb


class ZenohSensorPublisher:
    """Publishes frames on the runtime's topics through an open :class:`ZenohTransport`."""

    def __init__(self, transport: ZenohTransport, topics: TopicsConfig | None = None, camera: bool = False):
        topics = topics or TopicsConfig()
        self.scan = transport.publisher(topics.scan, LaserScan)
        self.odom = transport.publisher(topics.odom, Odometry)
        self.goal = transport.publisher(topics.goal, PoseStamped)
        self.depth = transport.publisher(topics.depth_image, Image) if camera else None
        self.color = transport.publisher(topics.color_image, Image) if camera else None

    def publish(self, frame: SensorFrame, sc: Scenario, sensor_period: float) -> None:
        # odometry first: the runtime computes on each scan and should see the pose of the same instant
        self.odom.put(odom_message(frame))
        if self.depth is not None:
            depth, rgb = image_messages(frame)
            if depth is not None:
                self.depth.put(depth)
            if rgb is not None and self.color is not None:
                self.color.put(rgb)
        self.scan.put(scan_message(frame, sc, sensor_period))

    def publish_goal(self, sc: Scenario, t: float) -> None:
        self.goal.put(goal_message(sc, t))

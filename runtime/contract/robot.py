"""The robot description: one dataclass for the differential-drive robot, read by everything that needs it.

``deploy/robot.toml`` is the shipped robot and :class:`RobotDescription`'s defaults are exactly its values
(a test keeps them equal). It is the **bundled robot**: the pybullet robot ``hdlrm-runtime --sim`` and
``hdlrm-sim`` drive, the robot of the fast simulator the shipped policy was trained and evaluated in, and
the runtime's default when no ``robot_file`` / ``[robot]`` table is configured. Its numbers are the ones the
simulators always used (footprint 0.2 m, wheel radius 0.05 m, track 0.30 m, gear ratio 10, 12 kg,
0.8 m/s, 1.5 rad/s); the runtime's old built-in drive (wheel 0.08 m, track 0.40 m, gear 1) matched no
simulated or documented robot and is gone: a real robot with other dimensions ships its own robot.toml.

Who reads what:

* the runtime: wheel geometry, gear ratio, per-wheel CAN node id and direction, ``max_motor_rev_s`` (motor
  commands), and the footprint and speed limits a model must fit (:func:`check_model_fits`);
* the fast simulator and scenario generation: footprint, speed/acceleration limits, mass and inertia, the
  drivetrain and motor constants of the energy model;
* pybullet: the same plus the body dimensions of the generated URDF (body height, casters, LiDAR height);
* the simulated ODrives: node ids, directions, gear ratio, motor speed limit, acceleration (ramp rate).

Numpy-free; loaded with the shared strict loader, so unknown keys, wrong types and out-of-range values are
one-line :class:`~hdlrm.runtime.contract.errors.ConfigError` s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hdlrm.runtime.contract import config_loader
from hdlrm.runtime.contract.config_loader import ranged
from hdlrm.runtime.contract.errors import ConfigError, ModelError

#: The shipped robot file, relative to a source checkout (deployments point ``robot_file`` at their copy).
DEFAULT_ROBOT_FILE = Path("deploy/robot.toml")


@dataclass(frozen=True)
class WheelMount:
    """Where one wheel's motor controller sits on the CAN bus and which way it turns."""

    node_id: int = ranged(0, 0, 0x3F, "ODrive CAN node id of this wheel's axis")
    #: +1 or -1: motor rev/s = direction * gear_ratio * wheel rev/s (a mirror-mounted motor needs -1).
    direction: Literal[1, -1] = 1

    @property
    def sign(self) -> int:
        """``direction`` as the motor drivers and the simulated ODrives multiply with it."""
        return int(self.direction)


@dataclass(frozen=True)
class RobotDescription:
    """A differential-drive robot with two driven wheels on one axle through the body centre (SI units)."""

    name: str = "hdlrm-diff-drive"
    # --- geometry ----------------------------------------------------------------------------------------
    footprint_radius_m: float = ranged(0.2, 0.05, 5.0, "radius of the circle the robot's footprint fits in")
    wheel_radius_m: float = ranged(0.05, 0.005, 1.0, "driven wheel radius")
    track_width_m: float = ranged(0.30, 0.02, 5.0, "distance between the two wheel contact points")
    # --- drivetrain ----------------------------------------------------------------------------------------
    gear_ratio: float = ranged(10.0, 0.01, 1000.0, "motor revolutions per wheel revolution")
    max_motor_rev_s: float = ranged(40.0, 0.1, 100.0, "motor speed limit; faster commands are scaled down together")
    left: WheelMount = field(default_factory=lambda: WheelMount(node_id=0, direction=1))
    right: WheelMount = field(default_factory=lambda: WheelMount(node_id=1, direction=-1))
    # --- limits (the envelope a model's action table must fit) ----------------------------------------------
    max_linear_speed_m_s: float = ranged(0.8, 0.01, 10.0, "forward/backward speed limit")
    max_angular_speed_rad_s: float = ranged(1.5, 0.01, 20.0, "turn rate limit")
    max_linear_accel_m_s2: float = ranged(1.0, 0.01, 50.0, "linear acceleration limit (the ODrive ramp rate)")
    max_angular_accel_rad_s2: float = ranged(3.0, 0.01, 200.0, "angular acceleration limit")
    # --- mass and drivetrain physics (simulators, energy model) ---------------------------------------------
    mass_kg: float = ranged(12.0, 0.1, 1000.0, "total mass")
    yaw_inertia_kg_m2: float = ranged(0.24, 1e-4, 1000.0, "moment of inertia about the vertical axis")
    wheel_inertia_kg_m2: float = ranged(0.0005, 0.0, 10.0, "per wheel, incl. the rotor reflected through the gear")
    rolling_resistance: float = ranged(0.02, 0.0, 1.0, "coefficient C_rr: resisting force = C_rr x normal force")
    torque_constant_nm_a: float = ranged(0.05, 1e-4, 10.0, "motor torque constant at the motor shaft")
    winding_resistance_ohm: float = ranged(0.2, 0.0, 100.0, "per motor")
    idle_power_w: float = ranged(0.0, 0.0, 1000.0, "electronics; 0 so that energy counts control effort only")
    regen_efficiency: float = ranged(0.0, 0.0, 1.0, "fraction of negative mechanical power recovered")
    # --- body (the pybullet URDF) --------------------------------------------------------------------------
    wheel_width_m: float = ranged(0.025, 0.001, 1.0, "wheel width")
    wheel_mass_kg: float = ranged(0.4, 0.001, 100.0, "mass of one wheel")
    body_height_m: float = ranged(0.15, 0.01, 5.0, "height of the cylindrical body")
    ground_clearance_m: float = ranged(0.02, 0.0, 1.0, "height of the body's underside above the ground")
    caster_radius_m: float = ranged(0.02, 0.001, 1.0, "radius of the front and rear ball casters")
    caster_gap_m: float = ranged(0.003, 0.0, 0.1, "casters float this far above the ground when level")
    lidar_height_m: float = ranged(0.22, 0.01, 5.0, "height of the LiDAR's scan plane above the ground")

    def validate(self) -> RobotDescription:
        """Ranges, then consistency; raises :class:`ConfigError` (one line). Returns self."""
        config_loader.check_ranges(self)
        if self.left.node_id == self.right.node_id:
            raise ConfigError(f"left.node_id and right.node_id are both {self.left.node_id}")
        if self.track_width_m / 2 + self.wheel_radius_m > self.footprint_radius_m + 1e-9:
            raise ConfigError(
                f"wheels (track {self.track_width_m} m, radius {self.wheel_radius_m} m) stick out of the "
                f"footprint (radius {self.footprint_radius_m} m)"
            )
        need = self.motor_rev_s_for(self.max_linear_speed_m_s, self.max_angular_speed_rad_s)
        if need > self.max_motor_rev_s + 1e-9:
            raise ConfigError(
                f"max_motor_rev_s {self.max_motor_rev_s:g} cannot reach the speed limits "
                f"({self.max_linear_speed_m_s:g} m/s with {self.max_angular_speed_rad_s:g} rad/s: {need:.3g} rev/s)"
            )
        if self.lidar_height_m <= self.ground_clearance_m + self.body_height_m:
            raise ConfigError("lidar_height_m must be above the body (ground_clearance_m + body_height_m)")
        if self.caster_radius_m >= self.wheel_radius_m:
            raise ConfigError("caster_radius_m must be below wheel_radius_m")
        if self.mass_kg <= 2 * self.wheel_mass_kg:
            raise ConfigError("mass_kg must exceed the two wheels' mass")
        return self

    def motor_rev_s_for(self, v: float, omega: float) -> float:
        """Motor speed (rev/s) of the faster wheel for body velocity (v, omega)."""
        wheel_rad_s = (abs(v) + abs(omega) * self.track_width_m / 2) / self.wheel_radius_m
        return wheel_rad_s * self.gear_ratio / (2 * math.pi)

    # --- the short names the simulators and the energy model use --------------------------------------------
    @property
    def radius(self) -> float:
        return self.footprint_radius_m

    @property
    def v_max(self) -> float:
        return self.max_linear_speed_m_s

    @property
    def omega_max(self) -> float:
        return self.max_angular_speed_rad_s

    @property
    def accel_max(self) -> float:
        return self.max_linear_accel_m_s2

    @property
    def alpha_max(self) -> float:
        return self.max_angular_accel_rad_s2

    @property
    def mass(self) -> float:
        return self.mass_kg

    @property
    def yaw_inertia(self) -> float:
        return self.yaw_inertia_kg_m2

    @property
    def wheel_radius(self) -> float:
        return self.wheel_radius_m

    @property
    def track_width(self) -> float:
        return self.track_width_m

    @property
    def wheel_inertia(self) -> float:
        return self.wheel_inertia_kg_m2

    @property
    def torque_constant(self) -> float:
        return self.torque_constant_nm_a

    @property
    def winding_resistance(self) -> float:
        return self.winding_resistance_ohm

    # --- what a model records about the robot it was trained for ---------------------------------------------
    def model_record(self) -> dict[str, float]:
        """The part of the description an exported model records (``PolicyMetadata.robot``)."""
        return {
            "footprint_radius_m": self.footprint_radius_m,
            "max_linear_speed_m_s": self.max_linear_speed_m_s,
            "max_angular_speed_rad_s": self.max_angular_speed_rad_s,
            "max_linear_accel_m_s2": self.max_linear_accel_m_s2,
            "max_angular_accel_rad_s2": self.max_angular_accel_rad_s2,
        }


def robot_from_dict(
    data: dict[str, Any], *, base: RobotDescription | None = None, prefix: str = ""
) -> RobotDescription:
    """A validated description from a TOML table (keys not given keep ``base``'s, default the shipped robot)."""
    robot: RobotDescription = config_loader.from_dict(RobotDescription, data, prefix=prefix, base=base)
    return robot.validate()


def load_robot(path: str | Path | None = None) -> RobotDescription:
    """``robot.toml`` (``base = "other.toml"`` inheritance allowed); ``None`` = the shipped robot."""
    if path is None:
        return RobotDescription().validate()
    data = config_loader.load_toml(path)
    try:
        return robot_from_dict(data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


_TOLERANCE = 1e-9


def check_model_fits(robot: RobotDescription, actions: Any, recorded: dict[str, Any] | None, model: str) -> None:
    """Refuse a model the configured robot cannot run safely (raises :class:`ModelError`, exit 2 at start-up):

    * an action whose |v| or |omega| exceeds the robot's speed limits (the limits live here, not in the
      model: editing a model's action table cannot raise them);
    * a model trained for a larger footprint than this robot's, when the model records one: the configured
      description is then smaller than the body the model was trained to drive, so either it under-states
      the robot (clearances computed from it would be too small) or the model belongs to another robot.
      Models exported before the robot was recorded carry no record and are judged by their actions alone.
    """
    for v, w in actions:
        if abs(float(v)) > robot.max_linear_speed_m_s + _TOLERANCE:
            raise ModelError(
                f"{model}: action (v {float(v):g} m/s, omega {float(w):g} rad/s) exceeds the robot's "
                f"max_linear_speed_m_s {robot.max_linear_speed_m_s:g}"
            )
        if abs(float(w)) > robot.max_angular_speed_rad_s + _TOLERANCE:
            raise ModelError(
                f"{model}: action (v {float(v):g} m/s, omega {float(w):g} rad/s) exceeds the robot's "
                f"max_angular_speed_rad_s {robot.max_angular_speed_rad_s:g}"
            )
    if not recorded:
        return
    fp = recorded.get("footprint_radius_m")
    if not isinstance(fp, int | float) or isinstance(fp, bool) or not math.isfinite(fp) or fp <= 0:
        raise ModelError(f"{model}: recorded robot footprint_radius_m {fp!r} is not a positive number")
    if fp > robot.footprint_radius_m + _TOLERANCE:
        raise ModelError(
            f"{model}: trained for a footprint of radius {fp:g} m, larger than the configured robot's "
            f"{robot.footprint_radius_m:g} m"
        )

"""Runtime configuration: dataclasses with documented defaults, loaded from TOML (deploy/runtime.toml).

Every field has a default, so an empty file (or no file) is a valid config. Loading goes through the shared
strict loader (:mod:`hdlrm.runtime.contract.config_loader`): unknown sections or keys, values of the wrong
type and numbers outside a field's documented range (``metadata={"range": (lo, hi)}``, inclusive; every
safety-relevant value has one) raise :class:`ConfigError` with a one-line message naming the key and the
range, so a typo or an absurd value never reaches a robot. ``hdlrm-runtime`` exits 2 on it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hdlrm.runtime.contract import config_loader
from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.runtime.contract.robot import RobotDescription, load_robot
from hdlrm.runtime.control.estop_authority import check_release_sources
from hdlrm.runtime.control.shield import FALLBACK_TIES, FALLBACKS, MOVING_RULES, STATIC_RULES
from hdlrm.runtime.transport.endpoints import endpoint_error

__all__ = ["ConfigError", "RobotDescription", "RuntimeConfig", "config_from_dict", "load_config"]

#: Message types topics.cmd_vel can carry (control.cmd_vel_type).
CmdVelType = Literal["twist", "twist_stamped"]

#: control.control_period_s (and a model's control_period_s) must lie in this range; 0 = from the model.
MIN_CONTROL_PERIOD_S = 0.01
MAX_CONTROL_PERIOD_S = 1.0


#: A field with a default and an inclusive range (checked by the loader and by validate()): the one helper
#: in the shared loader (runtime/contract/config_loader.py), under the short name this module's fields use.
_ranged = config_loader.ranged


@dataclass
class ZenohConfig:
    #: Optional Zenoh json5 config file (TLS, access control: deploy/zenoh-secure.json5). Its endpoints are
    #: used unless connect/listen are given in the same TOML table or on the CLI; it cannot enable multicast.
    config_file: str = ""
    #: Endpoints to connect to (a zenohd router or the bridge), e.g. ["tcp/127.0.0.1:7447"].
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    #: Endpoints to listen on; the default is an ephemeral loopback port, because Zenoh >= 1.9 peers behind a
    #: router exchange data only over direct links, so a peer that listens nowhere receives nothing. [] = none.
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    #: "bridge" (zenoh-bridge-ros2dds keys) or "rmw_zenoh" (<domain>/<topic>/<type>/<hash> + attachment).
    key_style: str = "bridge"
    #: Optional namespace prefixed to every topic ("robot1" -> robot1/scan).
    namespace: str = ""
    #: ROS_DOMAIN_ID, used by the rmw_zenoh key style only.
    domain_id: int = _ranged(0, 0, 232)
    #: rmw_zenoh key style only: also accept samples whose key carries ROS 2 Humble's literal type hash
    #: "TypeHashNotSupported" (Humble has no REP 2011 hashes), e.g. an estop from a Humble node. Any other
    #: RIHS01 hash (another message definition) is still refused and counted; the DDS type name, the
    #: 33-byte attachment and the strict CDR decode are then the only checks on a Humble sample.
    accept_humble_type_hash: bool = False
    #: rmw_zenoh key style only: put "TypeHashNotSupported" instead of our RIHS01 hashes in the keys we
    #: publish to and in our liveliness tokens, so that ROS 2 Humble rmw_zenoh_cpp subscribers (exact-key
    #: subscribers) receive cmd_vel, status, ...; Jazzy and later nodes then do not. Implies
    #: accept_humble_type_hash. For a robot whose ROS 2 graph is Humble.
    publish_humble_type_hash: bool = False


@dataclass
class TopicsConfig:
    scan: str = "scan"
    odom: str = "odom"
    goal: str = "goal_pose"
    estop: str = "estop"
    depth_image: str = "camera/depth/image_raw"
    color_image: str = "camera/color/image_raw"
    cmd_vel: str = "cmd_vel"
    status: str = "hdlrm/status"
    #: Where wheel odometry from the motor encoders is published (when enabled).
    wheel_odom: str = "wheel_odom"
    #: Guidance inputs (docs/guidance.md): a global plan (Nav2 planner_server), a static map, TF.
    plan: str = "plan"
    map: str = "map"
    tf: str = "tf"
    tf_static: str = "tf_static"
    #: Guidance outputs: the path in use and the online map (for RViz / Foxglove).
    plan_out: str = "hdlrm/plan"
    online_map: str = "hdlrm/map"


@dataclass
class OdometryConfig:
    #: "zenoh": pose/velocity from nav_msgs/Odometry on topics.odom; "wheels": from the ODrive encoders.
    source: str = "zenoh"
    #: Publish the encoder odometry as nav_msgs/Odometry on topics.wheel_odom (always when source = wheels).
    publish_wheel_odom: bool = False
    frame_id: str = "odom"
    child_frame_id: str = "base_link"


@dataclass
class CanConfig:
    #: python-can interface: "socketcan" on a robot, "virtual" in tests, "zenoh" for the two-process sim.
    interface: str = "virtual"
    channel: str = "hdlrm0"
    #: Bit/s. 0 = as the interface is configured. Passed to adapters whose python-can backend takes it
    #: (pcan, kvaser, slcan, gs_usb, ...); socketcan: checked against the kernel interface's bitrate (set
    #: with ip link), a mismatch or an unreadable one refused at start-up; virtual / zenoh: ignored; any
    #: other interface: refused (hdlrm.runtime.drivers.can_bitrate).
    bitrate: int = _ranged(0, 0, 8000000)
    #: candump-format log of every frame, both directions ("" = off); --can-log overrides.
    log_file: str = ""
    #: "passthrough" (setpoint applied at once) or "vel_ramp" (ODrive ramps at its configured vel_ramp_rate).
    input_mode: str = "passthrough"
    #: Send-timeout for one frame (s); a timeout counts as a bus error.
    send_timeout_s: float = _ranged(0.005, 0.0001, 1.0)
    #: A node with no heartbeat for this long is reported silent (not fatal).
    heartbeat_timeout_s: float = _ranged(0.5, 0.01, 10.0)
    #: Ask for Encoder Estimates with RTR frames each feed period (for ODrives without cyclic encoder msgs).
    poll_encoders: bool = False
    #: After a bus error, reopen after this delay, doubling up to reopen_backoff_max_s.
    reopen_backoff_s: float = _ranged(0.1, 0.001, 10.0)
    reopen_backoff_max_s: float = _ranged(5.0, 0.001, 300.0)
    #: Send Clear_Errors before re-arming after a bus reconnect (off: a latched ODrive error stays visible).
    clear_errors_on_reconnect: bool = False
    #: Re-arm an axis that reports IDLE without an error while we drive (it rebooted, e.g. a brown-out);
    #: at most once per rearm_idle_after_s. Both setpoints go to zero and the robot ramps up again from
    #: rest through the velocity smoother (the old target is not re-sent).
    rearm_idle_axes: bool = True
    rearm_idle_after_s: float = _ranged(1.0, 0.01, 60.0)
    #: The ODrive's own watchdog (``axis0.config.watchdog_timeout``), written and enabled over CAN (RxSdo)
    #: at arm time and read back (TxSdo): a host that dies or hangs leaves the axes disarmed after this
    #: long. 0 = leave the ODrive's watchdog configuration alone. Must exceed control.watchdog_feed_period_s.
    hw_watchdog_timeout_s: float = _ranged(0.25, 0.0, 10.0)
    #: "auto" (on for socketcan, off for virtual / zenoh sim buses), "on" or "off": when on, an axis whose
    #: watchdog read-back fails is not put into closed loop control (reported in status and the log).
    require_hw_watchdog: str = "auto"
    #: Board and firmware whose flat_endpoints.json ids to use (hdlrm.runtime.drivers.odrive.endpoints):
    #: "s1" / "pro" with "0.6.11", "micro" with "0.6.10".
    odrive_board: str = "s1"
    odrive_firmware: str = "0.6.11"
    #: Explicit endpoint ids (0 = from the table above) for other board/firmware combinations.
    sdo_watchdog_timeout_id: int = _ranged(0, 0, 65535)
    sdo_enable_watchdog_id: int = _ranged(0, 0, 65535)
    #: How long to wait for the TxSdo read-back of the watchdog settings (s).
    sdo_timeout_s: float = _ranged(0.3, 0.001, 5.0)


@dataclass
class MotorsConfig:
    #: Motor driver, by name in the hdlrm.motor_drivers entry points (docs/extending.md); "odrive" = two
    #: ODrive axes over CANSimple ([can], and the wheels of the robot description).
    driver: str = "odrive"


@dataclass
class ControlConfig:
    #: Scan arrival -> CAN send budget (ms); a cycle over it is a deadline miss.
    budget_ms: float = _ranged(10.0, 0.1, 1000.0)
    #: This many consecutive deadline misses command a stop (until a cycle is on time again).
    miss_limit: int = _ranged(3, 1, 2147483647)
    #: Scan / odometry older than stale_periods control periods -> zero velocity.
    stale_periods: float = _ranged(3.0, 1.0, 10.0)
    #: Control period (s); 0 = take it from the model metadata.
    control_period_s: float = _ranged(0.0, 0.0, 1.0)
    #: Re-send the current wheel command at least this often (keeps the ODrive watchdog fed).
    watchdog_feed_period_s: float = _ranged(0.05, 0.005, 0.5)
    #: Status message period (s); must give >= 1 Hz.
    status_period_s: float = _ranged(0.5, 0.01, 1.0)
    #: Goal reached when the robot is within this distance -> zero velocity.
    goal_tolerance_m: float = _ranged(0.25, 0.01, 5.0)
    #: Publish every command on topics.cmd_vel (as control.cmd_vel_type).
    publish_cmd_vel: bool = True
    #: Message type on topics.cmd_vel: "twist_stamped" (geometry_msgs/TwistStamped, stamped with this
    #: machine's clock in odometry.child_frame_id) or "twist" (geometry_msgs/Twist, for consumers that
    #: expect the unstamped type: Humble-era diff_drive_controller, teleop muxes, many robot bases). The
    #: rmw_zenoh key carries the chosen type's name and RIHS01 hash, so a subscriber of the other type
    #: does not match it.
    cmd_vel_type: CmdVelType = "twist_stamped"
    #: Most Set_Input_Vel commands per axis per second from control cycles (0 = the control rate,
    #: 1 / control period); faster scans update the target, sent at the next slot. Never delayed: watchdog
    #: feeds, stops, linear stops (v = 0 after a command with v != 0: the collision guard) and brakes (no
    #: wheel faster or reversed than last sent, one slower; a brake takes the next slot early, so only a
    #: second one within a slot waits). Bounds bus traffic; acceleration is the [smoother]'s.
    max_command_rate_hz: float = _ranged(0.0, 0.0, 1000.0)


@dataclass
class SafetyConfig:
    #: Collision guard: refuse linear motion toward an obstacle closer than this (m, from the LiDAR origin).
    clearance_m: float = _ranged(0.35, 0.05, 5.0)
    #: Half-angle of the guarded cone around the direction of travel (deg; forward for v > 0, back for v < 0).
    cone_half_angle_deg: float = _ranged(30.0, 5.0, 180.0)
    #: A guarded cone the scan does not cover counts as blocked (a 270 deg LiDAR cannot see behind).
    unseen_is_blocked: bool = True
    #: Yaw of the LiDAR frame in the robot frame (rad): direction of travel in scan angles.
    lidar_yaw_rad: float = _ranged(0.0, -math.pi, math.pi)
    #: "odrive": estop -> zero + ODrive Estop frames, then Clear_Errors + re-arm on release;
    #: "zero": estop -> zero velocity only (axes stay armed).
    estop_mode: str = "odrive"
    #: While estop is active, repeat the Estop frames this often (s).
    estop_repeat_s: float = _ranged(0.1, 0.01, 1.0)
    #: Who may release a latched estop: "same_source" (each source that sent true; all must), "gid:<32 hex>"
    #: (rmw_zenoh publisher GID), "zid:<hex>" (Zenoh session id in source_info), "any". Ids identify, they
    #: do not authenticate: only mTLS + access control does (docs/security.md).
    estop_release_sources: list[str] = field(default_factory=lambda: ["same_source"])
    #: An ODrive axis error stops the robot (always reported).
    stop_on_axis_error: bool = True


@dataclass
class ShieldConfig:
    """Safety shield (hdlrm.runtime.control.shield, docs/shield.md): masks the actions whose accel-limited
    rollout comes closer than margin_m to the scan's points or to tracked moving obstacles too soon, and
    takes the best Q among the rest; none left -> ``fallback``. Counted in status.shield_overrides."""

    #: Apply the shield to the policy's Q-values (false: plain argmax).
    enabled: bool = True
    #: The robot as a disc (m) and its acceleration limits, for the rollouts.
    robot_radius_m: float = _ranged(0.2, 0.01, 2.0)
    accel_max_mps2: float = _ranged(1.0, 0.05, 20.0)
    alpha_max_radps2: float = _ranged(3.0, 0.1, 50.0)
    #: Rollout horizon (s) and its number of steps.
    horizon_s: float = _ranged(1.0, 0.1, 5.0)
    steps: int = _ranged(10, 1, 50)
    #: Surface clearance (m) an action must keep.
    margin_m: float = _ranged(0.15, 0.0, 1.0)
    #: Minimum time to collision (s) with static scan points / with predicted moving obstacles (<= horizon_s).
    ttc_min_s: float = _ranged(0.8, 0.0, 5.0)
    ttc_moving_min_s: float = _ranged(1.0, 0.0, 5.0)
    #: Angular sectors the scan is min-pooled into (used when the beam count is a multiple of it).
    bins: int = _ranged(180, 8, 4096)
    #: Track moving scan segments (constant velocity) and check the rollouts against their predictions.
    track_moving: bool = True
    #: Segmentation: a range jump above segment_jump_m + 5 % of the range starts a new segment; segments
    #: narrower than max_width_m are tracked; a match must lie within gate_m of last cycle's centroid.
    segment_jump_m: float = _ranged(0.15, 0.01, 2.0)
    max_width_m: float = _ranged(1.0, 0.1, 5.0)
    gate_m: float = _ranged(0.35, 0.05, 2.0)
    #: Tracked speeds below min_speed_mps count as static; above max_speed_mps they are capped.
    min_speed_mps: float = _ranged(0.15, 0.0, 5.0)
    max_speed_mps: float = _ranged(2.5, 0.1, 10.0)
    #: Weight of the previous velocity estimate in the low-pass (0 = raw frame difference).
    velocity_smoothing: float = _ranged(0.5, 0.0, 0.95)
    #: No admissible action: "least_bad" (the action that stays clear longest, ties by Q), "max_clearance" (the
    #: largest smallest clearance along the rollout, ties by Q; fewer near-misses at walls, more collisions in
    #: flows of people) or "brake_turn" (v = 0 and the best-Q turn in place).
    fallback: str = "least_bad"
    #: least_bad's ties (actions that stay clear equally long): "clearance" (the most static clearance over the
    #: horizon, counted up to margin_m, then Q: fewer contacts, docs/shield.md) or "q" (the policy's best Q
    #: alone, the rule before 2026-12-17).
    fallback_ties: str = "clearance"
    #: Segments of fewer sectors are not tracked as people (1 = every segment; a wall seen at a grazing angle
    #: breaks into one-sector segments whose centroids slide with the robot and looked like motion).
    min_segment_sectors: int = _ranged(2, 1, 64)
    #: Tracked moving segments' points stay static points too (false: only their predicted disc, the rule
    #: before 2026-12-17, under which a wall taken for a person vanished from the static check).
    moving_points_static: bool = True
    #: When nothing but turning in place is allowed, keep turning the way the first such cycle chose until a
    #: moving action is allowed again (false: the policy's Q picks the turn every cycle, which dithered).
    hold_turn: bool = True
    #: A tracked segment counts as moving after this many cycles in a row above min_speed_mps (1 = at once;
    #: one centroid jump, e.g. sectors re-cut while the robot turns in place, is no person).
    confirm_cycles: int = _ranged(2, 1, 10)
    #: Inside margin_m of a scan point, only the admissible actions that take the robot back out (clearance
    #: >= margin_m after ttc_min_s; the farthest out when none does). false: any admissible action (the policy
    #: may stay inside, as long as it does not come closer).
    escape: bool = True
    #: Track only segments standing in front of both neighbours (both neighbouring sectors farther), as a
    #: lone person does. Off by default: it removes most phantom movers at walls, but also people next to
    #: other people or objects; it cost 1.4 points of SR in structured and put maze's CR above DWA's
    #: (docs/shield.md).
    foreground_only: bool = False
    #: How actions are checked against predicted people: "hold" (the action held for ttc_moving_min_s keeps
    #: clear of them), "passive" (the action for one control step, then a full brake, keeps clear of them
    #: while the robot still moves: only the robot at rest may be reached) or "hold_then_passive" ("passive"
    #: only in cycles where "hold" leaves no driving action); "passive" needs horizon_s >= one control step +
    #: a stop from the model's top speed at accel_max_mps2 (checked at start). docs/shield.md, "People:
    #: passive safety and a margin for people": measured, "hold" kept.
    moving_rule: str = "hold"
    #: range [0, 1]: the margin kept to tracked people (their predicted discs and their scan points) is this
    #: x margin_m; everything else keeps margin_m. Below 1 the robot may pass people closer (a person who sees
    #: it steps aside), and also whatever the tracker wrongly takes for a person (docs/shield.md, "People:
    #: passive safety and a margin for people": measured, no gain).
    moving_margin_scale: float = 1.0
    #: How actions are checked against walls and other static points: "hold_or_stop" (the action held for
    #: ttc_min_s keeps margin_m, or the action for one control step and then a stop through one of the
    #: table's in-place turns keeps it, no point coming closer than stop_floor_m; default since 2026-12-17,
    #: docs/shield.md, "Admitting an action the robot can still stop after") or "hold" (the first half alone,
    #: the rule before).
    static_rule: str = "hold_or_stop"
    #: m, surface clearance: "hold_or_stop" lets no static point come closer than this on its stop (inside
    #: margin_m a point may otherwise come 1 cm closer per cycle, as in the hold check).
    stop_floor_m: float = _ranged(0.11, 0.0, 1.0)
    #: least_bad: while some action keeps clear of the static points that are not tracked people (walls), the
    #: longest clear is taken among those; people can still step aside, walls cannot (default since
    #: 2026-12-17, rule 18; false: among all actions, the rule before; docs/shield.md, "The fallback among walls").
    fallback_walls_first: bool = True


@dataclass
class SmootherConfig:
    """Velocity smoother (runtime/control/velocity_smoother.py): the commanded (v, omega) changes by at most
    the acceleration limits per control period. Stops (estop, stale data, stall, collision guard, ...)
    bypass it and go to zero at once. Counted in status.smoother (limited_cycles)."""

    #: Limit the commanded acceleration (false: the policy's command goes out as chosen).
    enabled: bool = True
    #: Limits (m/s², rad/s²); 0 = the robot description's max_linear_accel_m_s2 / max_angular_accel_rad_s2.
    #: Lower values are gentler; values above the robot's are refused (the robot's limits are the hard ones).
    max_linear_accel_m_s2: float = _ranged(0.0, 0.0, 50.0)
    max_angular_accel_rad_s2: float = _ranged(0.0, 0.0, 200.0)
    #: Limit slowing down as well (the fast simulator the policy was trained in does). false: a command
    #: toward zero in the same direction passes at once; speeding up and reversing stay limited.
    limit_deceleration: bool = True

    def limits(self, robot: RobotDescription) -> tuple[float, float]:
        """(linear, angular) acceleration limits in force: the configured ones, or the robot's."""
        return (self.max_linear_accel_m_s2 or robot.max_linear_accel_m_s2,
                self.max_angular_accel_rad_s2 or robot.max_angular_accel_rad_s2)


@dataclass
class GuidanceConfig:
    """Sub-goals along a global path (docs/guidance.md). Sources, first available wins: a nav_msgs/Path
    on topics.plan, our planner on a nav_msgs/OccupancyGrid on topics.map, an online map from the scans."""

    #: "auto" (plan > map > online > none), "off" (goal direct), or one source only: "plan", "map", "online".
    mode: str = "auto"
    #: Build the online map from the scans (the "online" source, and the map published on topics.online_map).
    online: bool = True
    #: Distance along the path to the sub-goal handed to the policy.
    lookahead_m: float = _ranged(1.5, 0.2, 10.0)
    #: Guidance thread rate: mapping, replanning and the sub-goal.
    rate_hz: float = _ranged(5.0, 0.5, 50.0)
    #: Replan at least this often (online map and static map alike; also on a new goal, map or blocked path).
    replan_period_s: float = _ranged(1.0, 0.05, 60.0)
    #: A sub-goal older than this is not used (the policy falls back to the goal itself; status says so).
    subgoal_timeout_s: float = _ranged(1.0, 0.05, 10.0)
    #: A nav_msgs/Path older than this is not used.
    plan_timeout_s: float = _ranged(5.0, 0.1, 3600.0)
    #: Robot radius: cells closer than this to an obstacle are blocked for the planner.
    robot_radius_m: float = _ranged(0.22, 0.0, 5.0)
    #: Beyond the radius, the cost falls linearly to 1 at this distance (paths keep clear of walls).
    inflation_m: float = _ranged(0.6, 0.0, 10.0)
    #: Cell size the planner searches (the map is max-pooled to it); 0 = the map's own resolution.
    plan_resolution_m: float = _ranged(0.2, 0.0, 2.0)
    #: Online map: replan when an obstacle the map has seen lies on this much of the current path ahead.
    blocked_ahead_m: float = _ranged(3.0, 0.0, 50.0)
    #: A replan computes the distance field until the robot's distance is final plus this much path, so a
    #: robot that drifts a little stays on the field (beyond it the wave is continued or the plan renewed).
    plan_margin_m: float = _ranged(3.0, 0.0, 50.0)
    #: Online map: square side (bounded, re-centred on the robot) and cell size.
    online_size_m: float = _ranged(40.0, 2.0, 500.0)
    online_resolution_m: float = _ranged(0.1, 0.01, 2.0)
    #: Frame of maps, plans and goals from a localiser; map -> odom comes from tf / tf_static.
    map_frame: str = "map"
    #: A map -> odom transform from tf (not tf_static) older than this is not used.
    tf_timeout_s: float = _ranged(5.0, 0.05, 3600.0)
    #: Publish the online map on topics.online_map at most this often (s); 0 = never.
    map_publish_period_s: float = _ranged(1.0, 0.0, 3600.0)


@dataclass
class RecordConfig:
    #: MCAP flight recording of every input, output, decision and CAN frame ("" = off; docs/recording.md).
    path: str = ""
    #: Start a new file (<stem>_<i>.mcap) once the current one holds this many MiB (0 = no size limit).
    max_mb: float = _ranged(0.0, 0.0, 1_000_000.0)
    #: Start a new file every this many seconds (0 = never).
    split_s: float = _ranged(0.0, 0.0, 1_000_000.0)
    #: Items the writer queue holds; beyond that new items are dropped and counted (never waited for).
    queue_items: int = _ranged(20_000, 100, 10_000_000)
    #: A restart must not overwrite the recording of the failure it restarts from: files a previous run left
    #: at ``path`` are renamed to <stem>.prev-<UTC time>[_<i>].mcap first, and the newest this many previous
    #: runs are kept (older ones deleted, so a crash loop cannot fill the disk). 0 = overwrite (runs set aside
    #: earlier are left alone).
    keep_previous: int = _ranged(5, 0, 10_000)


@dataclass
class InputsConfig:
    """Validation of what arrives on the input topics (docs/wire-format.md "Input validation")."""

    #: Largest LaserScan accepted (beams); a larger one is rejected before any per-beam work or allocation.
    scan_max_beams: int = _ranged(8192, 16, 1_000_000)
    #: Stop (reason invalid_scan) while more than this share of a scan's beams is invalid (NaN, or finite
    #: outside [range_min, range_max]; +inf = no return and -inf = too close are valid).
    scan_max_invalid_fraction: float = _ranged(0.5, 0.0, 1.0)
    #: The same for the beams of the collision guard's cone in the direction of travel. (Any invalid beam
    #: there already blocks linear motion; past this share the robot stops turning too.)
    cone_max_invalid_fraction: float = _ranged(0.5, 0.0, 1.0)
    #: Payload caps (bytes), checked before decoding; a larger sample is dropped and counted
    #: (status rejected.<topic>_oversize). 0 = sized from the limits: scan 8 x scan_max_beams + 4096
    #: (ranges + intensities + header), image max(4 x H x W x 4, 640 x 480 x 4) + 4096 from the model's
    #: image spec (a VGA float32 depth image at least).
    max_scan_bytes: int = _ranged(0, 0, 256 * 1024 * 1024)
    max_odom_bytes: int = _ranged(4096, 1024, 1024 * 1024)
    max_goal_bytes: int = _ranged(4096, 1024, 1024 * 1024)
    max_estop_bytes: int = _ranged(4096, 16, 1024 * 1024)
    max_image_bytes: int = _ranged(0, 0, 256 * 1024 * 1024)
    #: Odometry orientation: a quaternion whose norm is farther than this from 1 is rejected; a nearer one
    #: is normalised before the yaw is taken from it.
    quaternion_norm_tolerance: float = _ranged(0.01, 1e-6, 0.5)
    #: Odometry header.frame_id / child_frame_id must equal odometry.frame_id / child_frame_id, and a goal's
    #: header.frame_id odometry.frame_id (goals are read in the odometry frame); mismatches are rejected.
    check_frame_ids: bool = True
    #: A goal farther than this from the robot (from the odometry origin before the first odometry) is rejected.
    max_goal_distance_m: float = _ranged(100.0, 0.1, 100_000.0)
    #: Also judge scan and odometry staleness by their header stamps against this machine's wall clock
    #: (only with clocks synchronised to the sensors, e.g. chrony/PTP): a stamp older than the stale period,
    #: or more than that in the future, is stale.
    use_header_stamps: bool = False

    def scan_payload_cap(self) -> int:
        """Bytes a LaserScan payload may have (max_scan_bytes, or sized from scan_max_beams)."""
        return self.max_scan_bytes or 8 * self.scan_max_beams + 4096

    def image_payload_cap(self, height: int, width: int) -> int:
        """Bytes an Image payload may have for a model image input of height x width pixels."""
        return self.max_image_bytes or max(4 * height * width * 4, 640 * 480 * 4) + 4096


@dataclass
class ModelConfig:
    """Integrity of the policy file (hdlrm.runtime.contract.model_integrity); any failure exits 2."""

    #: Accept a model whose digest covers the weights only (digest version 1: its action table, control
    #: period and specs are unprotected). Off: re-stamp it instead (hdlrm-export --restamp MODEL).
    allow_legacy_digest: bool = False
    #: The model_sha256 (64 hex) the model must have; "" = no pin.
    pinned_sha256: str = ""
    #: Ed25519 public key (PEM). Set: MODEL.sig beside the model must be a valid signature of the file.
    public_key: str = ""


@dataclass
class RuntimeConfig:
    #: The robot description file (deploy/robot.toml format; relative paths are relative to this config
    #: file's directory). "" = the shipped robot (RobotDescription's defaults = deploy/robot.toml).
    robot_file: str = ""
    #: Robot description keys applied on top of robot_file (or of the shipped robot): the [robot] table.
    robot: RobotDescription = field(default_factory=RobotDescription)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    topics: TopicsConfig = field(default_factory=TopicsConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    can: CanConfig = field(default_factory=CanConfig)
    motors: MotorsConfig = field(default_factory=MotorsConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    shield: ShieldConfig = field(default_factory=ShieldConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    inputs: InputsConfig = field(default_factory=InputsConfig)
    model: ModelConfig = field(default_factory=ModelConfig)

    def validate(self) -> RuntimeConfig:
        """Raise ConfigError on values out of their documented range or that make no sense together.
        Returns self."""
        config_loader.check_ranges(self)
        try:
            self.robot.validate()
        except ConfigError as e:
            raise ConfigError(f"robot: {e}") from None
        z, c, k, s = self.zenoh, self.can, self.control, self.safety
        _choice("zenoh.key_style", z.key_style, ("bridge", "rmw_zenoh"))
        _choice("odometry.source", self.odometry.source, ("zenoh", "wheels"))
        _choice("guidance.mode", self.guidance.mode, ("auto", "off", "plan", "map", "online"))
        _choice("can.input_mode", c.input_mode, ("passthrough", "vel_ramp"))
        _choice("safety.estop_mode", s.estop_mode, ("odrive", "zero"))
        check_release_sources("safety.estop_release_sources", s.estop_release_sources)
        sh = self.shield
        _choice("shield.fallback", sh.fallback, FALLBACKS)
        _choice("shield.fallback_ties", sh.fallback_ties, FALLBACK_TIES)
        _choice("shield.moving_rule", sh.moving_rule, MOVING_RULES)
        _choice("shield.static_rule", sh.static_rule, STATIC_RULES)
        if not 0.0 <= sh.moving_margin_scale <= 1.0:
            raise ConfigError(f"shield.moving_margin_scale must lie in [0, 1], got {sh.moving_margin_scale}")
        if max(sh.ttc_min_s, sh.ttc_moving_min_s) > sh.horizon_s:
            raise ConfigError(f"shield.ttc_min_s / ttc_moving_min_s must not exceed shield.horizon_s ({sh.horizon_s})")
        if sh.min_speed_mps >= sh.max_speed_mps:
            raise ConfigError("shield.min_speed_mps must be below shield.max_speed_mps")
        sm, rb = self.smoother, self.robot
        for key, value, robot_key, robot_value in (
                ("max_linear_accel_m_s2", sm.max_linear_accel_m_s2, "max_linear_accel_m_s2", rb.max_linear_accel_m_s2),
                ("max_angular_accel_rad_s2", sm.max_angular_accel_rad_s2, "max_angular_accel_rad_s2",
                 rb.max_angular_accel_rad_s2)):
            if value > robot_value + 1e-12:
                raise ConfigError(f"smoother.{key} = {value:g} exceeds the robot's {robot_key} {robot_value:g} "
                                  "(0 = the robot's)")
        _choice("can.require_hw_watchdog", c.require_hw_watchdog, ("auto", "on", "off"))
        if 0 < c.bitrate < 10000:
            raise ConfigError(
                f"can.bitrate = {c.bitrate} is outside its range: 0 (= as the interface is) or [10000, 8000000]")
        pin = self.model.pinned_sha256
        if pin and (len(pin) != 64 or any(ch not in "0123456789abcdefABCDEF" for ch in pin)):
            raise ConfigError(f"model.pinned_sha256 must be 64 hex characters, got '{pin[:80]}'")
        if self.model.public_key and not Path(self.model.public_key).is_file():
            raise ConfigError(f"model.public_key '{self.model.public_key}' does not exist")
        if 0 < c.hw_watchdog_timeout_s <= k.watchdog_feed_period_s:
            raise ConfigError(
                f"can.hw_watchdog_timeout_s {c.hw_watchdog_timeout_s} must exceed "
                f"control.watchdog_feed_period_s {k.watchdog_feed_period_s}"
            )
        if c.hw_watchdog_timeout_s > 0 and not (c.sdo_watchdog_timeout_id and c.sdo_enable_watchdog_id):
            from hdlrm.runtime.drivers.odrive.endpoints import WATCHDOG_ENDPOINTS

            if (c.odrive_board, c.odrive_firmware) not in WATCHDOG_ENDPOINTS:
                known = ", ".join(f"{b} {f}" for b, f in WATCHDOG_ENDPOINTS)
                raise ConfigError(
                    f"can.odrive_board/odrive_firmware '{c.odrive_board} {c.odrive_firmware}' has no known "
                    f"endpoint ids (known: {known}); set can.sdo_watchdog_timeout_id and can.sdo_enable_watchdog_id"
                )
        _check_topic_names(self)
        if z.config_file and not Path(z.config_file).is_file():
            what = "is a directory, not a file" if Path(z.config_file).is_dir() else "does not exist"
            raise ConfigError(f"zenoh.config_file '{z.config_file}' {what}")
        for name in ("connect", "listen"):
            for ep in getattr(z, name):
                bad = endpoint_error(ep)  # no proto/, or a port above 65535: connect retried it forever
                if bad is not None:
                    raise ConfigError(f"zenoh.{name} endpoint {bad}")
        if 0 < k.control_period_s < MIN_CONTROL_PERIOD_S:
            raise ConfigError(
                f"control.control_period_s = {k.control_period_s!r} is outside its range: 0 (= from the model) "
                f"or [{MIN_CONTROL_PERIOD_S:g}, {MAX_CONTROL_PERIOD_S:g}]"
            )
        return self


def _check_topic_names(cfg: RuntimeConfig) -> None:
    """The namespace and every topic must make valid ROS 2 names and Zenoh key chunks: found here, at
    start-up (exit 2), not when the first subscription is declared with the motors already armed."""
    from hdlrm.runtime.ros2.keys import qualified_topic

    ns = cfg.zenoh.namespace
    try:
        qualified_topic("scan", ns)
    except ValueError as e:
        raise ConfigError(f"zenoh.namespace '{ns}' is not a valid ROS namespace ({e})") from None
    for name, topic in vars(cfg.topics).items():
        try:
            qualified_topic(topic, ns)
        except ValueError as e:
            raise ConfigError(f"topics.{name} '{topic}' is not a valid ROS topic name ({e})") from None


def _choice(key: str, value: str, options: tuple[str, ...]) -> None:
    if value not in options:
        raise ConfigError(f"{key} = '{value}' is not one of {', '.join(options)}")




# --- loading -------------------------------------------------------------------------------------------


def config_from_dict(data: dict[str, Any], base_dir: str | Path | None = None) -> RuntimeConfig:
    """A validated config from TOML tables. The robot is ``robot_file`` (relative to ``base_dir``, the config
    file's directory) or the shipped robot, with the ``[robot]`` keys on top."""
    cfg: RuntimeConfig = config_loader.from_dict(RuntimeConfig, {k: v for k, v in data.items() if k != "robot"})
    base_robot = None
    if cfg.robot_file:
        robot_path = Path(cfg.robot_file)
        if not robot_path.is_absolute() and base_dir is not None:
            robot_path = Path(base_dir) / robot_path
        base_robot = load_robot(robot_path)
    robot = data.get("robot", {})
    if not isinstance(robot, dict):
        raise ConfigError(f"[robot] must be a table, got {type(robot).__name__}")
    cfg.robot = config_loader.from_dict(RobotDescription, robot, prefix="robot", base=base_robot)
    z = data.get("zenoh", {})
    if cfg.zenoh.config_file:
        # with a Zenoh config file its own endpoints apply, unless this table names some explicitly
        cfg.zenoh.connect = cfg.zenoh.connect if "connect" in z else []
        cfg.zenoh.listen = cfg.zenoh.listen if "listen" in z else []
    return cfg.validate()


def load_config(path: str | Path | None, overrides: Sequence[str] = ()) -> RuntimeConfig:
    """Load and validate a TOML config (``base = "other.toml"`` inheritance, then ``KEY=VALUE`` overrides
    with dotted keys); ``None`` gives the defaults. Errors name the file, the key and, for numbers, the range."""
    data = config_loader.apply_overrides(config_loader.load_toml(path) if path is not None else {}, overrides)
    try:
        return config_from_dict(data, Path(path).parent if path is not None else None)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}" if path is not None else str(e)) from None


def control_period(cfg: RuntimeConfig, model_period_s: float) -> float:
    return cfg.control.control_period_s or model_period_s


def hw_watchdog_required(can_cfg: CanConfig) -> bool:
    """can.require_hw_watchdog resolved: "auto" is on for a real bus (socketcan), off for simulated ones."""
    if can_cfg.require_hw_watchdog == "auto":
        return can_cfg.interface == "socketcan"
    return can_cfg.require_hw_watchdog == "on"


def command_interval(cfg: RuntimeConfig, period_s: float) -> float:
    """Shortest spacing of cycle-driven Set_Input_Vel frames (s): 1 / max_command_rate_hz, else the period."""
    rate = cfg.control.max_command_rate_hz
    return 1.0 / rate if rate > 0 else period_s

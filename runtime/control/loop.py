"""The control loop: scan in -> observation -> policy -> safety filter -> wheel command out.

:class:`ControlLoop` is transport-agnostic and synchronous: feed it messages (decoded ROS 2 messages or
their CDR bytes) with ``on_scan`` / ``on_odom`` / ``on_goal`` / ``on_estop`` / ``on_image`` and call
``tick()`` periodically; every call takes an optional time ``t`` from an injectable clock, so a simulator
can drive it step by step in sim time. :class:`ZenohRuntime` wires it to Zenoh (R1's transport), a
watchdog thread and sd_notify for the real robot.

Latency is measured on ``perf_clock`` (default ``time.monotonic``, the clock of the transport's arrival
stamps) from the scan's arrival to the return of the CAN send of the wheel command.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar, cast

import numpy as np

from hdlrm.runtime.config import RuntimeConfig, command_interval, control_period
from hdlrm.runtime.contract.errors import ConfigError, describe, one_line
from hdlrm.runtime.contract.observation import (
    InvalidBinFill,
    ScanBinner,
    ScanHistory,
    build_state,
    clean_ranges,
    image_to_model,
    normalise_scan,
    policy_ranges,
)
from hdlrm.runtime.control.estop import is_strict_release
from hdlrm.runtime.control.estop_authority import EstopAuthority, ReleaseResult, ReleaseVerdict
from hdlrm.runtime.control.safety import (
    LINEAR_ONLY,
    CollisionGuard,
    SafetyMonitor,
    StopReason,
    apply_stops,
    is_stale,
)
from hdlrm.runtime.control.shield import OBS_TIME, QPolicy, ShieldedPolicy, params_from_config
from hdlrm.runtime.control.status import LatencyStats, Lifecycle, StatusKey
from hdlrm.runtime.control.velocity_smoother import VelocitySmoother
from hdlrm.runtime.drivers.base import MotorDriver
from hdlrm.runtime.guidance.frames import FrameError, FrameTree
from hdlrm.runtime.guidance.guidance import Guidance
from hdlrm.runtime.guidance.subgoal import state_goal
from hdlrm.runtime.policies.base import Policy, observations
from hdlrm.runtime.ros2 import messages as m

log = logging.getLogger("hdlrm.runtime")

#: Colour image encodings the rgbd input takes (converted to R, G, B; a fourth channel is dropped).
COLOR_ENCODINGS = ("rgb8", "rgba8", "bgr8", "bgra8")


@dataclass
class CycleResult:
    """What one scan cycle did."""

    t: float
    action: int  # policy's argmax index, -1 if the policy was not consulted
    v_policy: float
    omega_policy: float
    v: float  # commanded after the safety filter
    omega: float
    reasons: list[str] = field(default_factory=list)
    latency_s: float = math.nan
    deadline_miss: bool = False
    sent: bool = False
    smoothed: bool = False  # the velocity smoother changed the command (acceleration limit)


@dataclass
class _Odom:
    x: float
    y: float
    yaw: float
    v: float
    omega: float
    t: float
    stamp: float = math.nan  # header stamp (s since the epoch), for use_header_stamps


M = TypeVar("M", bound=m.Message)

#: Layouts (beam count, angles) whose scan binner is kept; an LRU, so alternating layouts cost a rebuild
#: (O(beams)) per scan but never memory.
LAYOUT_CACHE_SIZE = 4


def _quoted(text: str, limit: int = 40) -> str:
    """An untrusted string (a frame id off the wire) for a one-line rejection reason, cut to ``limit``."""
    return repr(one_line(text[: limit + 1], limit))


def _as(msg: Any, cls: type[M]) -> M:
    """Decode CDR bytes into cls; decoded messages pass through. Raises MessageDecodeError."""
    if isinstance(msg, cls):
        return msg
    if isinstance(msg, (bytes, bytearray, memoryview)):
        return cls.decode(msg)
    raise m.MessageDecodeError(f"expected {cls.__name__} or bytes, got {type(msg).__name__}")


class ControlLoop:
    def __init__(
        self,
        policy: Policy,
        cfg: RuntimeConfig,
        motors: MotorDriver,  # any driver (hdlrm.runtime.drivers.base); the shipped one is DiffDriveMotors
        *,
        clock: Callable[[], float] = time.monotonic,
        perf_clock: Callable[[], float] = time.monotonic,
        publish_cmd_vel: Callable[[float, float, float], None] | None = None,
        publish_wheel_odom: Callable[[Any], None] | None = None,
        wall_clock: Callable[[], float] = time.time,
    ):
        """``wall_clock``: seconds since the epoch, compared with header stamps (inputs.use_header_stamps)."""
        self.policy = policy
        #: Safety shield ([shield], runtime/control/shield.py): a Q-value policy acts through it (its argmax is
        #: replaced by the best admissible action); planners without Q-values are used as they are.
        self.shield: ShieldedPolicy | None = None
        if cfg.shield.enabled and hasattr(policy, "q_values"):
            try:
                self.shield = ShieldedPolicy(cast(QPolicy, policy), params_from_config(cfg.shield))
            except ValueError as e:  # a [shield] setting that does not fit the model's action table
                raise ConfigError(f"[shield] with this model: {e}") from e
            self.policy = self.shield
        self.wall_clock = wall_clock
        self.meta = policy.meta
        #: the model was trained with its goal distance = sub-goal distance + the path beyond it (metadata
        #: subgoal_distance "path"): its state is built toward subgoal.state_goal, not the sub-goal itself
        self._path_distance = getattr(self.meta, "subgoal_distance", "lookahead") == "path"
        self.cfg = cfg
        self.motors = motors
        self.clock = clock
        self.perf_clock = perf_clock
        self.publish_cmd_vel = publish_cmd_vel
        self.publish_wheel_odom = publish_wheel_odom
        self.period_s = control_period(cfg, self.meta.control_period_s)
        self.stale_s = cfg.control.stale_periods * self.period_s
        self.use_wheel_odom = cfg.odometry.source == "wheels"
        s = cfg.safety
        # estop_mode "odrive": the axes are held by repeated Estop frames, not by zero Set_Input_Vel
        self.estop_by_odrive = s.estop_mode == "odrive"
        self.guard = CollisionGuard(s.clearance_m, s.cone_half_angle_deg, s.lidar_yaw_rad, s.unseen_is_blocked)
        self.has_image = self.meta.image is not None
        self.history = ScanHistory(self.meta.scan)
        self._binners: OrderedDict[tuple[int, float, float], ScanBinner] = OrderedDict()
        self.latency = LatencyStats(cfg.control.budget_ms / 1e3)
        self.safety = SafetyMonitor()
        # Locks. _lock: the scan cycle (observation history, layout cache); held for a whole cycle, so the
        # estop path, the watchdog tick, status and the zenoh input callbacks never take it. _state_lock:
        # short sections only (safety monitor, last result, counters, latency ring). _estop_lock: serialises
        # engage / release. The motors' own send lock orders every CAN frame; its estop latch is what keeps
        # a cycle that finishes after an estop from sending a velocity.
        self._lock = threading.RLock()
        self._state_lock = threading.RLock()
        self._estop_lock = threading.Lock()
        self._history_reset = False  # a new goal: the next cycle clears the scan history (under _lock)
        self.rejected: dict[str, int] = {}
        self.rejected_kinds: dict[str, int] = {}  # "<topic>/<kind>": why samples were dropped
        self.last_rejection: str | None = None
        # input validation (docs/wire-format.md "Input validation")
        self.inputs = cfg.inputs
        self.bin_fill = InvalidBinFill(self.meta.scan, self.stale_s)
        self.invalid_beams = 0  # of the last scan
        self.invalid_beams_total = 0
        self.invalid_bins = 0  # model bins of the last scan filled by bin_fill
        # stall detection: the loop's last run (tick or scan cycle) on clock; after a gap longer than the
        # stale period, samples count only if they arrived after _gap_until
        self._last_activity: float | None = None
        self._gap_until: float | None = None
        self.stalls = 0
        self.odom: _Odom | None = None
        self.goal: tuple[float, float] | None = None
        self.goal_reached = False
        #: guidance (issue 11, docs/guidance.md): a goal may be given in the map frame (self.goal is then in
        #: map coordinates and moved into odom with map -> odom every cycle); the guidance thread's sub-goal,
        #: when fresh and for this goal, replaces the goal in the policy's state input
        self.frames = FrameTree(cfg.odometry.frame_id, cfg.guidance.map_frame, cfg.guidance.tf_timeout_s)
        self.goal_frame = "odom"
        self.goal_seq = 0
        self.guidance: Guidance | None = None
        self.policy_target = "none"  # what the policy drove to in the last cycle: goal | plan | map | online
        self.estop_active = False
        #: estop samples that could not be read (undecodable / oversize), each of which engaged the estop
        self.estop_unreadable = 0
        self.last_estop_unreadable: str | None = None
        #: who latched the estop and who may release it ([safety] estop_release_sources)
        self.estop_authority = EstopAuthority(s.estop_release_sources)
        self._last_estop_frames: float | None = None
        self.last_scan_t: float | None = None
        self._last_scan_stamp: float | None = None  # its header stamp (s since the epoch), for use_header_stamps
        self.scans = 0
        #: latest camera frames, converted and checked on arrival: "depth" (H, W) metres, "color" (H, W, 3)
        self.images: dict[str, tuple[np.ndarray, float]] = {}
        self.last: CycleResult | None = None
        self.deadline_stop = False
        #: acceleration limits on the command ([smoother]); stops bypass it (runtime/control/velocity_smoother.py)
        lin, ang = cfg.smoother.limits(cfg.robot)
        self.smoother = VelocitySmoother(lin, ang, self.period_s, enabled=cfg.smoother.enabled,
                                         limit_deceleration=cfg.smoother.limit_deceleration)
        self.started_t: float | None = None
        self.state = Lifecycle.CREATED
        self._zero_sent_for_stale = False
        self.wheel_odom_published = 0
        #: Recording hook (hdlrm.runtime.recording): called with every scan cycle's result, inside the loop
        #: lock, after the wheel command went out. Must not block.
        self.cycle_tap: Callable[[CycleResult], None] | None = None
        if hasattr(motors, "min_command_interval_s"):  # Set_Input_Vel at most at the control rate
            motors.min_command_interval_s = command_interval(cfg, self.period_s)
        if hasattr(motors, "max_target_age_s"):  # a velocity decided longer than the stale period ago: zero
            motors.max_target_age_s = self.stale_s

    # --- lifecycle ---------------------------------------------------------------------------------------
    def start(self, t: float | None = None) -> bool:
        """Arm the motors. Returns False if the CAN bus could not be opened (the loop still runs and reopens)."""
        with self._lock:
            self.warm_up()
            self.started_t = self.clock() if t is None else t
            self._last_activity = self.started_t
            self.state = Lifecycle.RUNNING
            return self.motors.start()

    def warm_up(self) -> None:
        """Run every code path of a cycle once on a synthetic scan (numpy imports some modules lazily and
        ORT allocates on first use), so the first real scan is not a deadline miss."""
        spec = self.meta.scan
        n = 2 * spec.beams
        inc = (spec.angle_max - spec.angle_min) / n
        r = np.full(n, spec.range_max / 2, dtype=np.float32)
        cleaned, _ = clean_ranges(r, spec.range_min, spec.range_max)
        frame = normalise_scan(ScanBinner(spec, n, spec.angle_min, inc)(cleaned), spec)
        stack = ScanHistory(spec).push(0.0, frame)
        st = build_state(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, self.meta.state)
        img = None
        if self.meta.image is not None:
            im = self.meta.image
            img = np.zeros((im.channels, im.height, im.width), dtype=np.float32)
        shield_counters = None if self.shield is None else (
            self.shield.decisions, self.shield.overrides, self.shield.fallbacks)
        self.policy.act(observations(stack, st, img, cleaned, spec.angle_min, inc, spec.range_min, spec.range_max,
                                     (0.0, 0.0, 0.0), (0.0, 0.0), (1.0, 0.0)))
        if self.shield is not None and shield_counters is not None:
            # the synthetic scan is not a decision: status counts real cycles only, and the obstacle
            # tracker must not carry the synthetic scan's segments into the first real one
            self.shield.decisions, self.shield.overrides, self.shield.fallbacks = shield_counters
            self.shield.reset_tracks()
        self.guard.blocked(cleaned, spec.angle_min, inc, 0.1)
        self.latency.summary()

    def shutdown(self, reason: str = StopReason.SHUTDOWN) -> None:
        """Zero velocity, then axes IDLE. Idempotent."""
        with self._lock:
            if self.state == Lifecycle.SHUTDOWN:
                return
            self.state = Lifecycle.SHUTDOWN
            self.safety.update([reason], self.clock())
            with self._state_lock:
                self.smoother.stop(self.clock())
            try:
                self.motors.command(0.0, 0.0)
            finally:
                self.motors.idle()

    # --- input handlers -------------------------------------------------------------------------------------
    def reject(self, topic: str, why: str, n: int = 1, kind: str = "invalid") -> None:
        """Count ``n`` dropped samples of ``topic``; ``kind`` (decode, layout, frame, ...) is counted too."""
        with self._state_lock:
            self.rejected[topic] = self.rejected.get(topic, 0) + n
            key = f"{topic}/{kind}"
            self.rejected_kinds[key] = self.rejected_kinds.get(key, 0) + n
            self.last_rejection = f"{topic}: {why}"

    def _decode(self, msg: Any, cls: type[M], topic: str) -> M | None:
        """The message, or None after counting a rejection on ``topic``."""
        try:
            return _as(msg, cls)
        except m.MessageDecodeError as e:
            self.reject(topic, str(e), kind="decode")
            return None

    def _odom_error(self, o: m.Odometry) -> tuple[str, str] | None:
        """(kind, reason) why an odometry message cannot be used, or None."""
        p, tw = o.pose.pose, o.twist.twist
        q = p.orientation
        vals = (p.position.x, p.position.y, p.position.z, q.x, q.y, q.z, q.w,
                tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z)
        if not all(math.isfinite(v) for v in vals):
            return "non_finite", "non-finite pose or twist component"
        norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
        if abs(norm - 1.0) > self.inputs.quaternion_norm_tolerance:
            return "quaternion", (f"orientation quaternion norm {norm:.6g} is not 1 "
                                  f"(tolerance {self.inputs.quaternion_norm_tolerance:g})")
        if self.inputs.check_frame_ids:
            of = self.cfg.odometry
            if o.header.frame_id != of.frame_id:
                return "frame", f"header.frame_id {_quoted(o.header.frame_id)} is not {of.frame_id!r}"
            if o.child_frame_id != of.child_frame_id:
                return "frame", f"child_frame_id {_quoted(o.child_frame_id)} is not {of.child_frame_id!r}"
        return None

    def on_odom(self, msg: m.Odometry | bytes, t: float | None = None) -> bool:
        """Store the pose and velocity of a valid nav_msgs/Odometry: every pose and twist component finite,
        a unit orientation quaternion (within inputs.quaternion_norm_tolerance; normalised, yaw from all four
        components), frame ids as configured. Anything else is rejected and counted."""
        if (o := self._decode(msg, m.Odometry, "odom")) is None:
            return False
        if (err := self._odom_error(o)) is not None:
            self.reject("odom", err[1], kind=err[0])
            return False
        p, tw = o.pose.pose, o.twist.twist
        q = p.orientation
        norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
        yaw = m.quaternion_to_yaw(m.Quaternion(q.x / norm, q.y / norm, q.z / norm, q.w / norm))
        with self._state_lock:  # never the cycle lock: a zenoh link's samples (estop too) queue behind us
            self.odom = _Odom(p.position.x, p.position.y, yaw, tw.linear.x, tw.angular.z, self._t(t),
                              o.header.stamp.to_sec())
        return True

    def _goal_error(self, g: m.PoseStamped) -> tuple[str, str] | None:
        p, q = g.pose.position, g.pose.orientation
        if not all(math.isfinite(v) for v in (p.x, p.y, p.z, q.x, q.y, q.z, q.w)):
            return "non_finite", "non-finite goal pose"
        in_map = g.header.frame_id.lstrip("/") == self.frames.map_frame
        if self.inputs.check_frame_ids and g.header.frame_id != self.cfg.odometry.frame_id and not in_map:
            return "frame", (f"goal frame_id {_quoted(g.header.frame_id)} is neither the odometry frame "
                             f"{self.cfg.odometry.frame_id!r} nor the map frame {self.frames.map_frame!r}")
        odom = self._current_odom()
        rx, ry = (odom.x, odom.y) if odom is not None else (0.0, 0.0)
        gx, gy = p.x, p.y
        if in_map:  # distance in odom when map -> odom is known; otherwise checked once it is (each cycle)
            try:
                gx, gy = self.frames.to_odom(self.frames.map_frame, p.x, p.y, self.clock())
            except FrameError:
                gx, gy = rx, ry
        d = math.hypot(gx - rx, gy - ry)
        if d > self.inputs.max_goal_distance_m:
            return "distance", f"goal {d:.1f} m away, farther than {self.inputs.max_goal_distance_m:g} m"
        return None

    def on_goal(self, msg: m.PoseStamped | bytes, t: float | None = None) -> bool:
        """Take a new goal (position in the odometry frame; orientation ignored). Rejected and counted: a
        non-finite pose, a frame other than odometry.frame_id, a goal farther than inputs.max_goal_distance_m."""
        if (g := self._decode(msg, m.PoseStamped, "goal")) is None:
            return False
        if (err := self._goal_error(g)) is not None:
            self.reject("goal", err[1], kind=err[0])
            return False
        x, y = g.pose.position.x, g.pose.position.y
        frame = "map" if g.header.frame_id.lstrip("/") == self.frames.map_frame else "odom"
        with self._state_lock:
            if self.goal != (x, y) or self.goal_frame != frame:
                self.goal, self.goal_reached, self.goal_frame = (x, y), False, frame
                self._history_reset = True  # a new episode: the next cycle drops the previous scan history
                self.goal_seq = self.guidance.set_goal(frame, x, y) if self.guidance is not None else 0
        return True

    def clear_goal(self) -> None:
        with self._state_lock:
            self.goal, self.goal_reached = None, False
            if self.guidance is not None:
                self.guidance.clear_goal()

    def _goal_in_odom(self, now: float) -> tuple[float, float] | None:
        """The goal in the odom frame (a map-frame goal through map -> odom), or None without a transform."""
        if self.goal is None or self.goal_frame == "odom":
            return self.goal
        try:
            return self.frames.to_odom(self.frames.map_frame, *self.goal, now)
        except FrameError:
            return None

    def on_estop(self, msg: m.Bool | bytes, t: float | None = None, source: str | None = None) -> bool:
        """Engage on ``true``, and on anything that does not decode (fail safe: something arrived on the
        estop topic and we cannot tell what it says; :meth:`on_estop_unreadable`); release only on an exact
        std_msgs/Bool ``false`` (:mod:`.estop`) from an allowed ``source`` (the sender's identity from the
        transport, :mod:`.estop_authority`). Runs on the caller's thread and never waits for a scan cycle:
        the Estop frames (or the zero-velocity latch) go out from here, under the motors' send lock only.
        Returns whether the message was acted on (engaged, or released)."""
        raw = bytes(msg) if isinstance(msg, (bytes, bytearray, memoryview)) else None
        try:
            b = _as(msg, m.Bool)
        except m.MessageDecodeError as e:
            self.on_estop_unreadable(f"decode: {e}", t, source)
            return True
        now = self._t(t)
        if b.data:
            self.engage_estop(now, source)
            return True
        strict = is_strict_release(raw) if raw is not None else getattr(b, "strict_release", True)
        if not strict:
            self.reject("estop", "release ignored: not an exact std_msgs/Bool false "
                        "(00 01 00 00 00, or 00 01 00 03 00 00 00 00)")
            return False
        return self.release_estop(now, source=source, checked=True)

    def on_estop_unreadable(self, why: str, t: float | None = None, source: str | None = None) -> None:
        """A sample on the estop topic that cannot be read (it does not decode as std_msgs/Bool, or it is
        over inputs.max_estop_bytes; ``why`` says which): engage, as for a ``true`` from ``source``, and
        count it (status ``estop_unreadable``). Dropping it would mean guessing that it did not say "stop".
        The release rules are unchanged: only an exact ``false`` from an allowed source releases.
        Engaged first, counted after: the frames must not wait for the state lock (tick, status)."""
        self.engage_estop(t, source, why=f"unreadable estop sample ({one_line(why, 120)})")
        with self._state_lock:
            self.estop_unreadable += 1
            self.last_estop_unreadable = one_line(why, 200)

    def engage_estop(self, t: float | None = None, source: str | None = None, why: str = "") -> None:
        with self._estop_lock:
            self.estop_authority.hold(source)  # a second `true` while latched makes its sender a holder
            if self.estop_active:
                return
            self.estop_active = True
            self._stop_now(StopReason.ESTOP, self._t(t))
        log.warning("estop engaged%s", f": {why}" if why else "")

    def release_estop(self, t: float | None = None, *, source: str | None = None, checked: bool = False) -> bool:
        """Clear the estop. ``checked``: only as the estop authority allows ``source`` (decided under the
        estop lock, so a concurrent ``true`` is never lost); a refusal is counted on ``estop``. Returns
        whether the estop is now released."""
        result = ReleaseResult(ReleaseVerdict.CLEARED)
        with self._estop_lock:
            if not self.estop_active:
                return True
            if checked:
                result = self.estop_authority.release(source)
            else:
                self.estop_authority.clear()
            if result.cleared:
                self._clear_estop_locked()
        if result.refused:
            self.reject("estop", result.why or "release refused", kind="authority")  # the estop stays latched
            return False
        if not result.cleared:
            log.warning("estop: %s", result.why)
            return False
        log.warning("estop released")
        return True

    def _clear_estop_locked(self) -> None:
        """With ``_estop_lock`` held: Clear_Errors + re-arm (odrive mode) or drop the zero hold."""
        self.estop_active = False
        if self.estop_by_odrive:
            self.motors.clear_estop()
            self._last_estop_frames = None
        else:
            self.motors.hold(False)

    def on_image(self, msg: m.Image | bytes, kind: str = "depth", t: float | None = None) -> bool:
        if not self.has_image:
            return False
        if (img := self._decode(msg, m.Image, f"{kind}_image")) is None:
            return False
        # converted here, so a frame the cycle could not use (wrong encoding, a size that disagrees with its
        # data) is rejected on arrival and goes stale (stale_image stop) instead of failing every cycle
        try:
            if kind == "depth":
                frame = m.depth_to_metres(img)
            elif img.encoding in COLOR_ENCODINGS:
                a = img.to_array()
                frame = a[..., 2::-1] if img.encoding.startswith("bgr") else a[..., :3]
            else:
                raise ValueError(f"'{img.encoding}' is not a colour encoding ({', '.join(COLOR_ENCODINGS)})")
        except ValueError as e:
            self.reject(f"{kind}_image", str(e), kind="encoding")
            return False
        with self._state_lock:
            self.images[kind] = (frame, self._t(t))
        return True

    def on_scan(
        self, msg: m.LaserScan | bytes, t: float | None = None, *, perf_arrival: float | None = None
    ) -> CycleResult:
        """One control cycle. ``t``: arrival on ``clock`` (default now); ``perf_arrival``: on ``perf_clock``.

        Before any per-beam work the layout is checked (:meth:`LaserScan.layout_error`, at most
        inputs.scan_max_beams beams); a bad one is rejected and counted. Beams follow REP 117
        (:func:`clean_ranges`); too many invalid ones stop the cycle (``invalid_scan``)."""
        t0 = self.perf_clock() if perf_arrival is None else perf_arrival
        now = self._t(t)
        ran_at = now if t is None else self.clock()  # the sample may have waited in a queue since ``t``
        self._note_activity(ran_at)
        with self._lock:
            try:
                scan = self._scan_msg(msg)
                frame, cleaned, n_invalid = self._scan_frame(scan, now)
            except (m.MessageDecodeError, ValueError) as e:
                # dropped, not acted on: one corrupt sample must not jerk the robot; a run of them goes
                # stale and the watchdog stops it
                layout = isinstance(e, m.ScanLayoutError) or not isinstance(e, m.MessageDecodeError)
                kind = "layout" if layout else "decode"
                self.reject("scan", str(e), kind=kind)
                return self._tapped(CycleResult(now, -1, 0.0, 0.0, 0.0, 0.0, [StopReason.BAD_SCAN]))
            reasons: list[str] = []
            stamp_s = scan.header.stamp.to_sec()
            if ran_at - now > self.stale_s:
                reasons.append(StopReason.STALE_SCAN)  # it sat in a queue (the loop was stalled)
            elif self.inputs.use_header_stamps and self._stamp_stale(stamp_s):
                reasons.append(StopReason.STALE_SCAN)
            if n_invalid > self.inputs.scan_max_invalid_fraction * len(cleaned):
                reasons.append(StopReason.INVALID_SCAN)
            self.last_scan_t = now
            self._last_scan_stamp = stamp_s
            self.scans += 1
            self._zero_sent_for_stale = False
            if self._history_reset:
                self._history_reset = False
                self.history.reset()
                if self.shield is not None:
                    self.shield.reset_tracks()
            stack = self.history.push(now, frame)
            try:
                res = self._cycle(now, t0, stack, (scan, cleaned), reasons)
            except Exception as e:  # noqa: BLE001 - whatever failed, the robot stops and status says why
                log.exception("control cycle failed")
                self.reject("scan", f"cycle error: {describe(e)}", kind="cycle_error")
                self._stop_now(StopReason.CYCLE_ERROR, now)
                assert self.last is not None
                res = self.last
            return self._tapped(res)

    def _tapped(self, res: CycleResult) -> CycleResult:
        if self.cycle_tap is not None:
            self.cycle_tap(res)
        return res

    # --- periodic duty -------------------------------------------------------------------------------------
    def tick(self, t: float | None = None) -> None:
        """Watchdog duty: stop on a dead sensor, repeat estop frames, feed/reopen the motors, publish odom.
        Never takes the cycle lock, so a long scan cycle cannot starve it."""
        now = self._t(t)
        if self.state != Lifecycle.RUNNING:
            return
        stalled = self._note_activity(now)  # the loop itself did not run for a while (see _note_activity)
        with self._state_lock:
            stale = is_stale(now, self.last_scan_t if self.last_scan_t is not None else self.started_t, self.stale_s)
            moving = self.last is not None and bool(self.last.v or self.last.omega)
            if stale and (not self._zero_sent_for_stale or moving):
                reason = StopReason.NO_SCAN if self.last_scan_t is None else StopReason.STALE_SCAN
                self._stop_now(reason, now, *([StopReason.STALL] if stalled else []))
                self._zero_sent_for_stale = True
            elif stalled:
                self._stop_now(StopReason.STALL, now)
            elif moving and (why := self._stale_while_moving(now)) is not None:
                self._stop_now(why, now)
        with self._estop_lock:  # a release between the check and the frames must not be undone
            if self.estop_active and self.estop_by_odrive:
                if self._last_estop_frames is None or now - self._last_estop_frames >= self.cfg.safety.estop_repeat_s:
                    self.motors.estop()
                    self._last_estop_frames = now
        self.motors.feed()
        if self.publish_wheel_odom is not None and (self.use_wheel_odom or self.cfg.odometry.publish_wheel_odom):
            wo = self.motors.wheel_odometry()
            if wo is not None:
                self.publish_wheel_odom(wo)
                self.wheel_odom_published += 1

    def stop_now(self, reason: str, t: float | None = None) -> None:
        """Command zero at once from outside a cycle (the node's scan thread after an unexpected error), with
        ``reason`` in status; the velocity smoother restarts from rest like after any stop."""
        self._stop_now(reason, self._t(t))

    def _stop_now(self, reason: str, now: float, *more: str) -> None:
        """Immediate zero outside a scan cycle (estop, dead sensor, stall); ``more``: further reasons."""
        if self.estop_active and self.estop_by_odrive:
            self.motors.estop()
            self._last_estop_frames = now
        elif self.estop_active:
            self.motors.hold(True)  # zero now and latched: a finishing cycle cannot send a velocity
        else:
            self.motors.command(0.0, 0.0)
        reasons = sorted({reason, *more, StopReason.ESTOP} if self.estop_active else {reason, *more})
        with self._state_lock:
            self.smoother.stop(now)  # zero at once; the next command ramps up from rest
            self.safety.update(reasons, now)
            self.last = CycleResult(now, -1, 0.0, 0.0, 0.0, 0.0, reasons, sent=True)
        if self.publish_cmd_vel is not None:
            self.publish_cmd_vel(0.0, 0.0, now)

    # --- stalls ----------------------------------------------------------------------------------------------
    def _note_activity(self, now: float) -> bool:
        """Record that the loop runs at ``now`` (clock). True when it had not run for longer than the stale
        period (SIGSTOP, a long GC, a starved scheduler): what queued up meanwhile is not trusted, the robot
        is held (reason ``stall``) until a scan and odometry arrive more than one control period after the
        loop noticed the gap (so the backlog delivered in a burst after the gap is drained first)."""
        with self._state_lock:
            last = self._last_activity
            self._last_activity = now  # (a clock that went backwards, e.g. a sim reset, is no gap)
            if last is None or now - last <= self.stale_s or self.state != Lifecycle.RUNNING:
                return False
            self._gap_until = now + self.period_s
            self.stalls += 1
        log.warning("control loop stalled for %.3f s: holding until fresh scans and odometry arrive", now - last)
        return True

    def _stalled(self, scan_t: float, odom: _Odom | None) -> bool:
        """True while the samples of this cycle arrived no later than the end of the last gap.

        Under ``_state_lock``, as :meth:`_note_activity` sets the gap on the watchdog thread: without it a
        cycle could read the old gap, the tick record a new one, and the cycle then clear the new one
        (the hold after the second stall lost)."""
        with self._state_lock:
            gap_until = self._gap_until
            if gap_until is None:
                return False
            if scan_t > gap_until and odom is not None and odom.t > gap_until:
                self._gap_until = None
                return False
            return True

    def _stale_while_moving(self, now: float) -> StopReason | None:
        """Why the command being driven on must stop at ``now`` although its scan arrived less than the stale
        period ago: its odometry went stale, or (inputs.use_header_stamps) the scan's header stamp did. Without
        this check in the tick, the wheels kept the command until the scan's *arrival* went stale: up to twice
        the stale period on inputs older than it."""
        stamp = self._last_scan_stamp
        if self.inputs.use_header_stamps and stamp is not None and self._stamp_stale(stamp):
            return StopReason.STALE_SCAN
        return self._odom_stop(self._current_odom(), now)

    def _odom_stop(self, odom: _Odom | None, now: float) -> StopReason | None:
        """Why ``odom`` cannot be driven on at ``now`` (none; older than the stale period; with
        inputs.use_header_stamps, a stale header stamp), or None. The scan cycle and the watchdog tick both ask."""
        if odom is None:
            return StopReason.NO_ODOM
        if is_stale(now, odom.t, self.stale_s):
            return StopReason.STALE_ODOM
        if self.inputs.use_header_stamps and not self.use_wheel_odom and self._stamp_stale(odom.stamp):
            return StopReason.STALE_ODOM
        return None

    def _stamp_stale(self, stamp_s: float) -> bool:
        """inputs.use_header_stamps: a header stamp older than the stale period, or as far in the future."""
        return bool(abs(self.wall_clock() - stamp_s) > self.stale_s)

    # --- the cycle -----------------------------------------------------------------------------------------
    def _t(self, t: float | None) -> float:
        return self.clock() if t is None else float(t)

    def _binner(self, n: int, angle_min: float, inc: float) -> ScanBinner:
        key = (n, float(angle_min), float(inc))
        b = self._binners.get(key)
        if b is None:
            b = ScanBinner(self.meta.scan, n, angle_min, inc)  # raises ValueError on bad angles; O(n)
            self._binners[key] = b
            if len(self._binners) > LAYOUT_CACHE_SIZE:
                self._binners.popitem(last=False)
        else:
            self._binners.move_to_end(key)
        return b

    def _scan_msg(self, msg: Any) -> m.LaserScan:
        """Decode (refusing more than inputs.scan_max_beams before allocating) and check the layout."""
        if isinstance(msg, (bytes, bytearray, memoryview)):
            return m.LaserScan.decode(msg, max_beams=self.inputs.scan_max_beams)
        scan = _as(msg, m.LaserScan)
        if (why := scan.layout_error(self.inputs.scan_max_beams)) is not None:
            raise m.ScanLayoutError(f"bad {m.LaserScan.ROS_TYPE} layout: {why}")
        return scan

    def _scan_frame(self, scan: m.LaserScan, now: float) -> tuple[np.ndarray, np.ndarray, int]:
        """(model frame, cleaned sensor ranges with NaN = invalid, number of invalid beams)."""
        r = np.asarray(scan.ranges, dtype=np.float32)
        if r.ndim != 1:
            raise ValueError(f"scan ranges have shape {r.shape}, not (n,)")
        rmin, rmax = float(scan.range_min), float(scan.range_max)
        # scan angles -> robot frame (the policy was trained with the LiDAR facing forward)
        binner = self._binner(r.size, scan.angle_min + self.cfg.safety.lidar_yaw_rad, scan.angle_increment)
        cleaned, n_invalid = clean_ranges(r, rmin, rmax)
        binned, self.invalid_bins = self.bin_fill(binner(cleaned), now)
        self.invalid_beams = n_invalid
        self.invalid_beams_total += n_invalid
        return normalise_scan(binned, self.meta.scan), cleaned, n_invalid

    def _current_odom(self) -> _Odom | None:
        if self.use_wheel_odom:
            wo = self.motors.wheel_odometry()
            if wo is None or wo.t is None:
                return None
            if not all(math.isfinite(v) for v in (wo.x, wo.y, wo.yaw, wo.v, wo.omega)):
                # a nan/inf encoder estimate (a float off the CAN bus, unchecked) made a nan state for the policy
                # and a nan measured velocity for the shield: no usable odometry, the cycle stops (no_odom)
                return None
            return _Odom(wo.x, wo.y, wo.yaw, wo.v, wo.omega, wo.t)
        return self.odom

    def _image_input(self, now: float) -> np.ndarray | None:
        spec = self.meta.image
        assert spec is not None
        depth = self.images.get("depth")
        if depth is None or is_stale(now, depth[1], self.stale_s):
            return None
        if spec.kind == "depth":
            return image_to_model(depth[0], None, spec)
        color = self.images.get("color")
        if color is None or is_stale(now, color[1], self.stale_s):
            return None
        return image_to_model(depth[0], color[0], spec)

    def _cycle(
        self, now: float, t0: float, stack: np.ndarray, scan_info: tuple[m.LaserScan, np.ndarray],
        reasons: list[str],
    ) -> CycleResult:
        if self.state != Lifecycle.RUNNING:
            return CycleResult(now, -1, 0.0, 0.0, 0.0, 0.0, [self.state])
        if self.estop_active:
            reasons.append(StopReason.ESTOP)
        fault = self.motors.axis_fault()
        if fault and self.cfg.safety.stop_on_axis_error:
            reasons.append(StopReason.AXIS_ERROR)
        if not self.motors.bus_ok:
            reasons.append(StopReason.CAN_BUS)
        odom = self._current_odom()
        if (odom_stop := self._odom_stop(odom, now)) is not None:  # (judged again at the send, below)
            reasons.append(odom_stop)
        if self._stalled(now, odom):
            reasons.append(StopReason.STALL)
        goal = self._goal_in_odom(now)
        if self.goal is None:
            reasons.append(StopReason.NO_GOAL)
        elif goal is None:
            reasons.append(StopReason.NO_TRANSFORM)  # a map-frame goal and no (fresh) map -> odom
        elif odom is not None and not self.goal_reached:
            if math.hypot(goal[0] - odom.x, goal[1] - odom.y) <= self.cfg.control.goal_tolerance_m:
                self.goal_reached = True
                log.info("goal (%.2f, %.2f) reached", *self.goal)
        target = goal
        state_target = None  # what the policy's state is built toward when that is not ``target``
        if self.guidance is not None and odom is not None:
            self.guidance.observe(odom.x, odom.y, odom.yaw, scan_info[0], self.cfg.safety.lidar_yaw_rad)
            sub = self.guidance.subgoal_for(self.goal_seq, now)
            if sub is not None and goal is not None:
                target = (sub.x, sub.y)
                if self._path_distance:  # the model's goal distance includes the path beyond the sub-goal
                    sgx, sgy = state_goal(odom.x, odom.y, sub.x, sub.y, sub.beyond_m)
                    state_target = (float(sgx), float(sgy))
                self.policy_target = sub.source
            else:
                self.policy_target = "goal"
        if self.goal_reached:
            reasons.append(StopReason.GOAL_REACHED)
        if self.deadline_stop:
            reasons.append(StopReason.DEADLINE)
        image = None
        if self.has_image:
            image = self._image_input(now)
            if image is None:
                reasons.append(StopReason.STALE_IMAGE)

        action, v_pol, w_pol = -1, 0.0, 0.0
        if not reasons and odom is not None and target is not None:
            st = build_state(odom.x, odom.y, odom.yaw, *(state_target or target), odom.v, odom.omega,
                             self.meta.state)
            scan, cleaned = scan_info
            # raw ranges for policies that read them (planners, the shield): an invalid beam (NaN) becomes
            # range_min, an obstacle as close as the sensor sees, never free space
            raw = policy_ranges(cleaned, float(scan.range_min))
            obs = observations(
                stack, st, image, raw, scan.angle_min + self.cfg.safety.lidar_yaw_rad, scan.angle_increment,
                max(float(scan.range_min), 0.0), float(scan.range_max), (odom.x, odom.y, odom.yaw),
                (odom.v, odom.omega), target)
            obs[OBS_TIME] = now  # the shield's obstacle tracker differentiates over real cycle times
            act = self.policy.act(obs)
            action = -1 if act.index is None else int(act.index[0])
            v_pol, w_pol = float(act.v[0]), float(act.omega[0])
            verdict = self.guard.check(cleaned, scan.angle_min, scan.angle_increment, v_pol)
            blocked, invalid_share = verdict.blocked, verdict.invalid_share
            # the smoother may still be moving the other way (slowing from forward while the policy turns in
            # place or reverses): that direction of travel is guarded too
            with self._state_lock:
                v_next = self.smoother.propose(v_pol, w_pol, now).v
            if v_next != 0.0 and math.copysign(1.0, v_next) != (math.copysign(1.0, v_pol) if v_pol else 0.0):
                still = self.guard.check(cleaned, scan.angle_min, scan.angle_increment, v_next)
                blocked, invalid_share = blocked or still.blocked, max(invalid_share, still.invalid_share)
            if blocked:  # an obstacle, or an invalid beam, in the direction of travel
                reasons.append(StopReason.COLLISION_GUARD)
            if invalid_share > self.inputs.cone_max_invalid_fraction:
                reasons.append(StopReason.INVALID_SCAN)
        # the loop may have been paused (SIGSTOP, a long GC) while this cycle computed, before anything noticed
        # the gap: a command worked out from samples before a gap must not go out after it (it would drive
        # on stale data until the next cycle). Checked again here, as close to the send as the cycle allows.
        sent_at = self.clock()
        if StopReason.STALL not in reasons and (self._note_activity(sent_at) or self._stalled(now, odom)):
            reasons.append(StopReason.STALL)
        # odometry is judged when the command goes out, not only when the scan arrived: a scan that waited in a
        # queue, or a long cycle, must not make odometry look fresh that is older than the stale period by now
        if (odom_stop := self._odom_stop(odom, max(now, sent_at))) is not None and odom_stop not in reasons:
            reasons.append(odom_stop)
        v, w = apply_stops(v_pol, w_pol, reasons)
        smoothed = False
        with self._state_lock:  # stops bypass the smoother: zero at once (v only, for a linear-only stop)
            if any(r not in LINEAR_ONLY for r in reasons):
                self.smoother.stop(now)
            else:
                cmd = self.smoother.command(v, w, now, stop_linear=bool(reasons))
                v, w, smoothed = cmd.v, cmd.omega, cmd.limited
        if self.estop_active and self.estop_by_odrive:
            sent = True  # axes are held by Estop frames (tick repeats them); no Set_Input_Vel
        else:
            sent = self.motors.command(v, w)
            if not sent:  # nothing went out (axes not armed, bus down, or withheld after a re-arm zeroed the
                # setpoints: DiffDriveMotors): the drive did not follow the ramp, so the next command ramps up
                with self._state_lock:  # from rest
                    self.smoother.restart()
        latency = self.perf_clock() - t0
        with self._state_lock:
            miss = self.latency.add(latency)
        if miss and self.latency.consecutive_misses >= self.cfg.control.miss_limit:
            if not self.deadline_stop:
                log.warning("%d consecutive deadline misses: stopping", self.latency.consecutive_misses)
                self.motors.command(0.0, 0.0)
                v, w = 0.0, 0.0
                reasons.append(StopReason.DEADLINE)
                with self._state_lock:
                    self.smoother.stop(now)
            self.deadline_stop = True
        elif not miss:
            self.deadline_stop = False
        res = CycleResult(now, action, v_pol, w_pol, v, w, reasons, latency, miss, sent, smoothed)
        with self._state_lock:
            self.safety.update(reasons, now)
            self.last = res
        if self.publish_cmd_vel is not None and self.cfg.control.publish_cmd_vel:
            self.publish_cmd_vel(v, w, now)
        return res

    # --- status --------------------------------------------------------------------------------------------
    def status(self, extra_rejected: dict[str, int] | None = None) -> dict[str, Any]:
        with self._state_lock:  # not the cycle lock: status keeps coming while a cycle runs
            now = self.clock()
            last = self.last
            rejected = dict(self.rejected)
            for k, n in (extra_rejected or {}).items():
                rejected[k] = rejected.get(k, 0) + n
            if self.state != Lifecycle.RUNNING:
                state = self.state
            elif last is None:
                state = Lifecycle.WAITING
            elif last.reasons:
                state = Lifecycle.STOPPED
            else:
                state = Lifecycle.DRIVING
            odom = self._current_odom()
            return {
                StatusKey.STATE: state,
                StatusKey.STOP_REASONS: sorted(self.safety.active),
                StatusKey.MODEL: {
                    "name": self.meta.model_name,
                    "version": self.meta.model_version,
                    "sha256": self.policy.weights_sha256,
                    "control_period_s": self.period_s,
                },
                StatusKey.LAST_ACTION: None
                if last is None
                else {
                    "index": last.action,
                    "v_policy": last.v_policy,
                    "omega_policy": last.omega_policy,
                    "v": last.v,
                    "omega": last.omega,
                    "age_s": round(now - last.t, 3),
                },
                StatusKey.LATENCY: self.latency.summary(),
                StatusKey.SCANS: self.scans,
                StatusKey.SCAN_AGE_S: None if self.last_scan_t is None else round(now - self.last_scan_t, 3),
                StatusKey.ODOM_AGE_S: None if odom is None else round(now - odom.t, 3),
                StatusKey.GOAL: None if self.goal is None else list(self.goal),
                StatusKey.GOAL_REACHED: self.goal_reached,
                StatusKey.ESTOP: self.estop_active,
                StatusKey.ESTOP_UNREADABLE: {"count": self.estop_unreadable, "last": self.last_estop_unreadable},
                StatusKey.REJECTED: rejected,
                StatusKey.REJECTED_BY_KIND: dict(self.rejected_kinds),
                StatusKey.LAST_REJECTION: self.last_rejection,
                StatusKey.INVALID_BEAMS: self.invalid_beams,
                StatusKey.INVALID_BEAMS_TOTAL: self.invalid_beams_total,
                StatusKey.INVALID_BINS: self.invalid_bins,
                StatusKey.STALLS: self.stalls,
                StatusKey.SAFETY_STOPS: dict(self.safety.counts),
                StatusKey.SHIELD_OVERRIDES: 0 if self.shield is None else self.shield.overrides,
                StatusKey.SHIELD: {"enabled": self.shield is not None,
                           **({} if self.shield is None else self.shield.stats())},
                StatusKey.SMOOTHER: self.smoother.stats(),
                StatusKey.LAST_SAFETY_STOP: None
                if self.safety.last_reason is None
                else {"reason": self.safety.last_reason, "age_s": round(now - (self.safety.last_t or now), 3)},
                StatusKey.CAN: self.motors.health(),
            }


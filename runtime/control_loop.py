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
from typing import Any, Protocol, TypeVar

import numpy as np

from . import messages as m
from .config import RuntimeConfig, control_period
from .errors import describe
from .observation import ScanBinner, ScanHistory, build_state, clean_ranges, normalise_scan
from .policy import OnnxPolicy, action_limits
from .safety import CollisionGuard, SafetyMonitor, StopReason, apply_stops, is_stale
from .status import LatencyStats

log = logging.getLogger("hdlrm.runtime")


class Motors(Protocol):
    """What the loop needs from the motor side (:class:`hdlrm.runtime.can_motor.DiffDriveMotors`)."""

    bus_ok: bool

    def start(self) -> bool: ...
    def command(self, v: float, omega: float) -> bool: ...
    def feed(self) -> None: ...
    def estop(self) -> bool: ...
    def clear_estop(self) -> bool: ...
    def idle(self) -> bool: ...
    def axis_fault(self) -> str | None: ...
    def health(self) -> dict[str, Any]: ...
    def wheel_odometry(self) -> Any: ...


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


@dataclass
class _Odom:
    x: float
    y: float
    yaw: float
    v: float
    omega: float
    t: float


M = TypeVar("M", bound=m.Message)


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
        policy: OnnxPolicy,
        cfg: RuntimeConfig,
        motors: Motors,
        *,
        clock: Callable[[], float] = time.monotonic,
        perf_clock: Callable[[], float] = time.monotonic,
        publish_cmd_vel: Callable[[float, float, float], None] | None = None,
        publish_wheel_odom: Callable[[Any], None] | None = None,
    ):
        self.policy = policy
        self.meta = policy.meta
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
        self.v_max, self.w_max = action_limits(self.meta)
        self.history = ScanHistory(self.meta.scan)
        self._binners: OrderedDict[tuple[int, float, float], ScanBinner] = OrderedDict()
        self.latency = LatencyStats(cfg.control.budget_ms / 1e3)
        self.safety = SafetyMonitor()
        self._lock = threading.RLock()  # zenoh callbacks, the scan thread and the watchdog share the state
        self.rejected: dict[str, int] = {}
        self.last_rejection: str | None = None
        self.odom: _Odom | None = None
        self.goal: tuple[float, float] | None = None
        self.goal_reached = False
        self.estop_active = False
        self._last_estop_frames: float | None = None
        self.last_scan_t: float | None = None
        self.scans = 0
        self.images: dict[str, tuple[m.Image, float]] = {}
        self.last: CycleResult | None = None
        self.deadline_stop = False
        self.started_t: float | None = None
        self.state = "created"
        self._zero_sent_for_stale = False
        self.wheel_odom_published = 0

    # --- lifecycle ---------------------------------------------------------------------------------------
    def start(self, t: float | None = None) -> bool:
        """Arm the motors. Returns False if the CAN bus could not be opened (the loop still runs and reopens)."""
        with self._lock:
            self.warm_up()
            self.started_t = self.clock() if t is None else t
            self.state = "running"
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
        self.policy.act(stack, st, img)
        self.guard.blocked(cleaned, spec.angle_min, inc, 0.1)
        self.latency.summary()

    def shutdown(self, reason: str = StopReason.SHUTDOWN) -> None:
        """Zero velocity, then axes IDLE. Idempotent."""
        with self._lock:
            if self.state == "shutdown":
                return
            self.state = "shutdown"
            self.safety.update([reason], self.clock())
            try:
                self.motors.command(0.0, 0.0)
            finally:
                self.motors.idle()

    # --- input handlers -------------------------------------------------------------------------------------
    def reject(self, topic: str, why: str, n: int = 1) -> None:
        with self._lock:
            self.rejected[topic] = self.rejected.get(topic, 0) + n
            self.last_rejection = f"{topic}: {why}"

    def _decode(self, msg: Any, cls: type[M], topic: str) -> M | None:
        """The message, or None after counting a rejection on ``topic``."""
        try:
            return _as(msg, cls)
        except m.MessageDecodeError as e:
            self.reject(topic, str(e))
            return None

    def on_odom(self, msg: m.Odometry | bytes, t: float | None = None) -> bool:
        if (o := self._decode(msg, m.Odometry, "odom")) is None:
            return False
        p, tw = o.pose.pose, o.twist.twist
        vals = (p.position.x, p.position.y, tw.linear.x, tw.angular.z, p.orientation.w, p.orientation.z)
        if not all(math.isfinite(v) for v in vals):
            self.reject("odom", "non-finite pose or twist")
            return False
        yaw = m.quaternion_to_yaw(p.orientation)
        with self._lock:
            self.odom = _Odom(p.position.x, p.position.y, yaw, tw.linear.x, tw.angular.z, self._t(t))
        return True

    def on_goal(self, msg: m.PoseStamped | bytes, t: float | None = None) -> bool:
        if (g := self._decode(msg, m.PoseStamped, "goal")) is None:
            return False
        x, y = g.pose.position.x, g.pose.position.y
        if not (math.isfinite(x) and math.isfinite(y)):
            self.reject("goal", "non-finite goal position")
            return False
        with self._lock:
            if self.goal != (x, y):
                self.goal, self.goal_reached = (x, y), False
                self.history.reset()  # a new episode: no scan history from the previous one
        return True

    def clear_goal(self) -> None:
        with self._lock:
            self.goal, self.goal_reached = None, False

    def on_estop(self, msg: m.Bool | bytes, t: float | None = None) -> bool:
        if (b := self._decode(msg, m.Bool, "estop")) is None:
            return False
        now = self._t(t)
        with self._lock:
            if b.data and not self.estop_active:
                log.warning("estop engaged")
                self.estop_active = True
                self._stop_now(StopReason.ESTOP, now)
            elif not b.data and self.estop_active:
                log.warning("estop released")
                self.estop_active = False
                if self.estop_by_odrive:
                    self.motors.clear_estop()
                    self._last_estop_frames = None
        return True

    def on_image(self, msg: m.Image | bytes, kind: str = "depth", t: float | None = None) -> bool:
        if not self.policy.has_image:
            return False
        if (img := self._decode(msg, m.Image, f"{kind}_image")) is None:
            return False
        with self._lock:
            self.images[kind] = (img, self._t(t))
        return True

    def on_scan(
        self, msg: m.LaserScan | bytes, t: float | None = None, *, perf_arrival: float | None = None
    ) -> CycleResult:
        """One control cycle. ``t``: arrival on ``clock`` (default now); ``perf_arrival``: on ``perf_clock``."""
        t0 = self.perf_clock() if perf_arrival is None else perf_arrival
        now = self._t(t)
        with self._lock:
            try:
                scan = _as(msg, m.LaserScan)
                frame, cleaned = self._scan_frame(scan)
            except (m.MessageDecodeError, ValueError) as e:
                # dropped, not acted on: one corrupt sample must not jerk the robot; a run of them goes
                # stale and the watchdog stops it
                self.reject("scan", str(e))
                return CycleResult(now, -1, 0.0, 0.0, 0.0, 0.0, [StopReason.BAD_SCAN])
            self.last_scan_t = now
            self.scans += 1
            self._zero_sent_for_stale = False
            stack = self.history.push(now, frame)
            return self._cycle(now, t0, stack, (scan, cleaned), [])

    # --- periodic duty -------------------------------------------------------------------------------------
    def tick(self, t: float | None = None) -> None:
        """Watchdog duty: stop on a dead sensor, repeat estop frames, feed/reopen the motors, publish odom."""
        now = self._t(t)
        with self._lock:
            if self.state != "running":
                return
            if is_stale(now, self.last_scan_t if self.last_scan_t is not None else self.started_t, self.stale_s):
                if not self._zero_sent_for_stale or (self.last is not None and (self.last.v or self.last.omega)):
                    reason = StopReason.NO_SCAN if self.last_scan_t is None else StopReason.STALE_SCAN
                    self._stop_now(reason, now)
                    self._zero_sent_for_stale = True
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

    def _stop_now(self, reason: str, now: float) -> None:
        """Immediate zero outside a scan cycle (estop, dead sensor)."""
        if self.estop_active and self.estop_by_odrive:
            self.motors.estop()
            self._last_estop_frames = now
        else:
            self.motors.command(0.0, 0.0)
        reasons = sorted({reason, StopReason.ESTOP} if self.estop_active else {reason})
        self.safety.update(reasons, now)
        self.last = CycleResult(now, -1, 0.0, 0.0, 0.0, 0.0, reasons, sent=True)
        if self.publish_cmd_vel is not None:
            self.publish_cmd_vel(0.0, 0.0, now)

    # --- the cycle -----------------------------------------------------------------------------------------
    def _t(self, t: float | None) -> float:
        return self.clock() if t is None else float(t)

    def _binner(self, n: int, angle_min: float, inc: float) -> ScanBinner:
        key = (n, float(angle_min), float(inc))
        b = self._binners.get(key)
        if b is None:
            b = ScanBinner(self.meta.scan, n, angle_min, inc)  # raises ValueError on bad angles
            self._binners[key] = b
            if len(self._binners) > 8:
                self._binners.popitem(last=False)
        return b

    def _scan_frame(self, scan: m.LaserScan) -> tuple[np.ndarray, np.ndarray]:
        r = np.asarray(scan.ranges, dtype=np.float32)
        if r.size == 0:
            raise ValueError("scan has no ranges")
        rmin, rmax = float(scan.range_min), float(scan.range_max)
        if not (math.isfinite(rmin) and math.isfinite(rmax)) or rmax <= 0 or rmin >= rmax:
            raise ValueError(f"scan range limits invalid: [{rmin}, {rmax}]")
        # scan angles -> robot frame (the policy was trained with the LiDAR facing forward)
        binner = self._binner(r.size, scan.angle_min + self.cfg.safety.lidar_yaw_rad, scan.angle_increment)
        cleaned, _ = clean_ranges(r, max(rmin, 0.0), rmax)
        return normalise_scan(binner(cleaned), self.meta.scan), cleaned

    def _current_odom(self) -> _Odom | None:
        if self.use_wheel_odom:
            wo = self.motors.wheel_odometry()
            return None if wo is None else _Odom(wo.x, wo.y, wo.yaw, wo.v, wo.omega, wo.t)
        return self.odom

    def _image_input(self, now: float) -> np.ndarray | None:
        spec = self.meta.image
        assert spec is not None
        depth = self.images.get("depth")
        if depth is None or is_stale(now, depth[1], self.stale_s):
            return None
        d = m.depth_to_metres(depth[0])
        d = np.where(np.isfinite(d), d, spec.depth_max)
        d = np.clip(_resize(d, spec.height, spec.width), 0.0, spec.depth_max) / spec.depth_max
        if spec.kind == "depth":
            return d[None].astype(np.float32)
        color = self.images.get("color")
        if color is None or is_stale(now, color[1], self.stale_s):
            return None
        rgb = color[0].to_array()[..., :3].astype(np.float32) / 255.0
        rgb = _resize(rgb, spec.height, spec.width)
        return np.concatenate([np.moveaxis(rgb, -1, 0), d[None]], axis=0).astype(np.float32)

    def _cycle(
        self, now: float, t0: float, stack: np.ndarray | None, scan_info: Any, reasons: list[str]
    ) -> CycleResult:
        if self.state != "running":
            return CycleResult(now, -1, 0.0, 0.0, 0.0, 0.0, [self.state])
        if self.estop_active:
            reasons.append(StopReason.ESTOP)
        fault = self.motors.axis_fault()
        if fault and self.cfg.safety.stop_on_axis_error:
            reasons.append(StopReason.AXIS_ERROR)
        if not self.motors.bus_ok:
            reasons.append(StopReason.CAN_BUS)
        odom = self._current_odom()
        if odom is None:
            reasons.append(StopReason.NO_ODOM)
        elif is_stale(now, odom.t, self.stale_s):
            reasons.append(StopReason.STALE_ODOM)
        if self.goal is None:
            reasons.append(StopReason.NO_GOAL)
        elif odom is not None and not self.goal_reached:
            if math.hypot(self.goal[0] - odom.x, self.goal[1] - odom.y) <= self.cfg.control.goal_tolerance_m:
                self.goal_reached = True
                log.info("goal (%.2f, %.2f) reached", *self.goal)
        if self.goal_reached:
            reasons.append(StopReason.GOAL_REACHED)
        if self.deadline_stop:
            reasons.append(StopReason.DEADLINE)
        image = None
        if stack is not None and self.policy.has_image:
            image = self._image_input(now)
            if image is None:
                reasons.append(StopReason.STALE_IMAGE)

        action, v_pol, w_pol = -1, 0.0, 0.0
        if not reasons and stack is not None and odom is not None and self.goal is not None:
            st = build_state(odom.x, odom.y, odom.yaw, *self.goal, odom.v, odom.omega, self.meta.state)
            action, v_pol, w_pol = self.policy.act(stack, st, image)
            v_pol = min(max(v_pol, -self.v_max), self.v_max)  # scalars: min/max, np.clip costs ~5 us each
            w_pol = min(max(w_pol, -self.w_max), self.w_max)
            scan, cleaned = scan_info
            if self.guard.blocked(cleaned, scan.angle_min, scan.angle_increment, v_pol):
                reasons.append(StopReason.COLLISION_GUARD)
        v, w = apply_stops(v_pol, w_pol, reasons)
        if self.estop_active and self.estop_by_odrive:
            sent = True  # axes are held by Estop frames (tick repeats them); no Set_Input_Vel
        else:
            sent = self.motors.command(v, w)
        latency = self.perf_clock() - t0
        miss = self.latency.add(latency)
        if miss and self.latency.consecutive_misses >= self.cfg.control.miss_limit:
            if not self.deadline_stop:
                log.warning("%d consecutive deadline misses: stopping", self.latency.consecutive_misses)
                self.motors.command(0.0, 0.0)
                v, w = 0.0, 0.0
                reasons.append(StopReason.DEADLINE)
            self.deadline_stop = True
        elif not miss:
            self.deadline_stop = False
        self.safety.update(reasons, now)
        res = CycleResult(now, action, v_pol, w_pol, v, w, reasons, latency, miss, sent)
        self.last = res
        if self.publish_cmd_vel is not None and self.cfg.control.publish_cmd_vel:
            self.publish_cmd_vel(v, w, now)
        return res

    # --- status --------------------------------------------------------------------------------------------
    def status(self, extra_rejected: dict[str, int] | None = None) -> dict[str, Any]:
        with self._lock:
            now = self.clock()
            last = self.last
            rejected = dict(self.rejected)
            for k, n in (extra_rejected or {}).items():
                rejected[k] = rejected.get(k, 0) + n
            if self.state != "running":
                state = self.state
            elif last is None:
                state = "waiting"
            elif last.reasons:
                state = "stopped"
            else:
                state = "driving"
            odom = self._current_odom()
            return {
                "state": state,
                "stop_reasons": sorted(self.safety.active),
                "model": {
                    "name": self.meta.model_name,
                    "version": self.meta.model_version,
                    "sha256": self.policy.weights_sha256,
                    "control_period_s": self.period_s,
                },
                "last_action": None
                if last is None
                else {
                    "index": last.action,
                    "v_policy": last.v_policy,
                    "omega_policy": last.omega_policy,
                    "v": last.v,
                    "omega": last.omega,
                    "age_s": round(now - last.t, 3),
                },
                "latency": self.latency.summary(),
                "scans": self.scans,
                "scan_age_s": None if self.last_scan_t is None else round(now - self.last_scan_t, 3),
                "odom_age_s": None if odom is None else round(now - odom.t, 3),
                "goal": None if self.goal is None else list(self.goal),
                "goal_reached": self.goal_reached,
                "estop": self.estop_active,
                "rejected": rejected,
                "last_rejection": self.last_rejection,
                "safety_stops": dict(self.safety.counts),
                "last_safety_stop": None
                if self.safety.last_reason is None
                else {"reason": self.safety.last_reason, "age_s": round(now - (self.safety.last_t or now), 3)},
                "can": self.motors.health(),
            }


def _resize(a: np.ndarray, h: int, w: int) -> np.ndarray:
    """Nearest-neighbour resize of the first two axes (vectorised index gather)."""
    ys = (np.arange(h) * a.shape[0] // h).clip(0, a.shape[0] - 1)
    xs = (np.arange(w) * a.shape[1] // w).clip(0, a.shape[1] - 1)
    return a[ys][:, xs]


def twist_stamped(v: float, omega: float, stamp_s: float, frame_id: str = "base_link") -> m.TwistStamped:
    return m.TwistStamped(
        m.Header(m.Time.from_sec(stamp_s), frame_id),
        m.Twist(m.Vector3(v, 0.0, 0.0), m.Vector3(0.0, 0.0, omega)),
    )


def odometry_msg(wo: Any, frame_id: str, child_frame_id: str, stamp_s: float) -> m.Odometry:
    return m.Odometry(
        m.Header(m.Time.from_sec(stamp_s), frame_id),
        child_frame_id,
        m.PoseWithCovariance(m.Pose(m.Point(wo.x, wo.y, 0.0), m.yaw_to_quaternion(wo.yaw))),
        m.TwistWithCovariance(m.Twist(m.Vector3(wo.v, 0.0, 0.0), m.Vector3(0.0, 0.0, wo.omega))),
    )


# --- the real runtime: Zenoh in/out, CAN, watchdog thread, sd_notify ---------------------------------------


class ZenohRuntime:
    """ControlLoop + ZenohTransport + DiffDriveMotors + a watchdog thread. ``run(stop)`` blocks until the
    event is set, then stops the robot (zero, IDLE) and closes everything.

    Threads: the scan thread blocks on the scan RingChannel(1) (newest sample only) and runs one cycle per
    scan; zenoh callback threads store odometry, goal and estop; the watchdog thread ticks the loop
    (dead-sensor stop, estop repeat, motor feed / bus reopen), publishes status and feeds systemd.
    """

    def __init__(self, policy: OnnxPolicy, cfg: RuntimeConfig, *, sd: Any = None, motors: Any = None):
        from .can_motor import DiffDriveMotors
        from .sdnotify import SdNotifier
        from .transport import ZenohTransport, make_zenoh_config

        self.cfg = cfg
        self.policy = policy
        z = cfg.zenoh
        zconf = make_zenoh_config(z.connect, z.listen, config_file=z.config_file or None)
        self.transport = ZenohTransport(
            key_style=z.key_style,
            namespace=z.namespace,
            domain_id=z.domain_id,
            config=zconf,  # type: ignore[arg-type]
        )
        self.motors = motors or DiffDriveMotors(
            cfg.drive, cfg.can, feed_period_s=cfg.control.watchdog_feed_period_s, threaded_rx=True
        )
        self.sd = sd if sd is not None else SdNotifier()
        self.loop = ControlLoop(
            policy, cfg, self.motors, publish_cmd_vel=self._pub_cmd_vel, publish_wheel_odom=self._pub_wheel_odom
        )
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._cmd_pub: Any = None
        self._status_pub: Any = None
        self._odom_pub: Any = None
        self._image_subs: dict[str, Any] = {}
        self._scan_sub: Any = None
        self._last_status = -math.inf
        self._last_sd = -math.inf
        self.status_published = 0
        self.fatal: str | None = None

    # publishers (called with the loop lock held; zenoh put does not block on slow peers)
    def _pub_cmd_vel(self, v: float, w: float, t: float) -> None:
        if self._cmd_pub is not None:
            self._cmd_pub.put(twist_stamped(v, w, time.time(), self.cfg.odometry.child_frame_id))

    def _pub_wheel_odom(self, wo: Any) -> None:
        if self._odom_pub is not None:
            o = self.cfg.odometry
            self._odom_pub.put(odometry_msg(wo, o.frame_id, o.child_frame_id, time.time()))

    def publish_status(self) -> None:
        st = self.transport.stats.snapshot()
        extra = {f"{k}_decode": n for k, n in st["decode_failures"].items()}
        doc = self.loop.status(extra_rejected=extra)
        doc["handler_errors"] = self.transport.handler_error_count
        # scans that arrived while a cycle ran: skipped, not queued
        doc["scans_superseded"] = 0 if self._scan_sub is None else self._scan_sub.superseded
        self._status_pub.put(m.status_message(doc))
        self.status_published += 1

    def open(self) -> None:
        """Open Zenoh, declare subscriptions and publishers, arm the motors. Raises on Zenoh errors."""
        tp, t = self.cfg.topics, self.transport
        t.open()
        self._cmd_pub = t.publisher(tp.cmd_vel, m.TwistStamped) if self.cfg.control.publish_cmd_vel else None
        self._status_pub = t.publisher(tp.status, m.String)
        if self.cfg.odometry.source == "wheels" or self.cfg.odometry.publish_wheel_odom:
            self._odom_pub = t.publisher(tp.wheel_odom, m.Odometry)
        loop = self.loop
        if self.cfg.odometry.source == "zenoh":
            t.subscribe_latest(tp.odom, m.Odometry, lambda r: loop.on_odom(r.msg, r.arrival_ns / 1e9))
        t.subscribe_latest(tp.goal, m.PoseStamped, lambda r: loop.on_goal(r.msg, r.arrival_ns / 1e9))
        t.subscribe_latest(tp.estop, m.Bool, lambda r: loop.on_estop(r.msg, r.arrival_ns / 1e9))
        if self.policy.meta.image is not None:
            self._image_subs["depth"] = t.subscribe_latest(tp.depth_image, m.Image)
            if self.policy.meta.image.kind == "rgbd":
                self._image_subs["color"] = t.subscribe_latest(tp.color_image, m.Image)
        # slot mode: newest scan only (like RingChannel(1)), but decoded and stamped on arrival, so the
        # latency budget starts when the sample reached the process and every malformed scan is counted
        self._scan_sub = t.subscribe_latest(tp.scan, m.LaserScan, latest="slot")
        if not loop.start():
            log.warning("CAN bus not available at start-up (%s); retrying in the background", self.motors.bus_error)

    def _scan_thread(self) -> None:
        loop = self.loop
        while not self._stop.is_set():
            try:
                rcv = self._scan_sub.recv(timeout=0.2)
            except Exception:  # noqa: BLE001 - SubscriptionClosed / zenoh error: the session is closing
                if not self._stop.is_set():  # not closing: the watchdog's stale-scan stop takes over
                    log.exception("scan subscription failed: no more control cycles")
                break
            if rcv is None:
                continue  # timeout (the watchdog thread handles a dead sensor)
            try:
                for kind, sub in self._image_subs.items():
                    img = sub.try_take()
                    if img is not None:
                        loop.on_image(img.msg, kind, img.arrival_ns / 1e9)
                arrival = rcv.arrival_ns / 1e9
                loop.on_scan(rcv.msg, arrival, perf_arrival=arrival)
            except Exception as e:  # noqa: BLE001 - never let one bad cycle kill the loop; stop and report
                log.exception("control cycle failed")
                loop.reject("scan", f"cycle error: {describe(e)}")
                loop.motors.command(0.0, 0.0)

    def _watchdog_thread(self) -> None:
        period = min(0.02, self.cfg.control.watchdog_feed_period_s / 2)
        sd_period = self.sd.watchdog_period_s()
        scan_th = self._threads[0]
        while not self._stop.wait(period):
            try:
                self.loop.tick()
                now = time.monotonic()
                if now - self._last_status >= self.cfg.control.status_period_s:
                    self._last_status = now
                    self.publish_status()
                if sd_period is not None and now - self._last_sd >= sd_period and scan_th.is_alive():
                    self._last_sd = now
                    self.sd.watchdog()
            except Exception:  # noqa: BLE001 - keep ticking; the next tick retries
                log.exception("watchdog tick failed")

    def run(self, stop: threading.Event) -> None:
        """Blocks until ``stop`` is set (signal handler), then shuts down cleanly."""
        try:
            self.open()
            self._threads = [
                threading.Thread(target=self._scan_thread, name="hdlrm-scan"),
                threading.Thread(target=self._watchdog_thread, name="hdlrm-watchdog"),
            ]
            for th in self._threads:
                th.start()
            self.sd.ready(f"driving with {self.policy.meta.model_name}")
            log.info("runtime ready: %s", self.policy.describe())
            stop.wait()
        finally:
            self.close()

    def close(self) -> None:
        """Zero velocity, axes IDLE, STOPPING=1, then close Zenoh and CAN. Idempotent."""
        self.sd.stopping()
        self._stop.set()
        try:
            self.loop.shutdown()
            if self._status_pub is not None:
                self.publish_status()
        except Exception:  # noqa: BLE001 - closing anyway
            log.exception("shutdown command failed")
        try:
            self.transport.close()  # also unblocks the scan thread's recv
        finally:
            for th in self._threads:
                th.join(timeout=2.0)
            self.motors.close()

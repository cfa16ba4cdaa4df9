"""Two ODrive axes driving a differential-drive base over python-can (CANSimple, see :mod:`.odrive`).

* ``start()``: Set_Controller_Mode(VELOCITY_CONTROL, PASSTHROUGH | VEL_RAMP) + Set_Axis_State(CLOSED_LOOP).
* ``command(v, omega)``: diff-drive kinematics -> Set_Input_Vel (motor rev/s) per wheel, sent at once;
  ``feed()`` re-sends the last command whenever it is older than the feed period (ODrive watchdog).
* A listener reads Heartbeat (state/error/last seen per node) and Encoder Estimates (-> wheel odometry).
  An axis error is reported by :meth:`axis_fault`; silent nodes are reported in :meth:`health`, not fatal.
* Bus errors (send timeout, bus off, interface gone: ``can.CanError`` / ``OSError``) stop commanding, are
  reported, and the bus is reopened with exponential backoff from ``feed()``; axes are re-armed after.
* A re-arm (``arm()``) leaves both setpoints at zero; the old target is not re-sent. If it comes while the
  caller drives (an axis rebooted and reports IDLE, axis errors cleared), the caller's next velocity was
  decided from its own ramp before the re-arm (the control loop's velocity smoother ramps from its last
  command): that one command is withheld (``command()`` returns False, ``can.rearm_commands_withheld``), so
  the caller ramps up again from rest (the loop restarts its smoother on False) instead of jumping to cruise.
* ``estop()`` sends ODrive Estop frames, ``idle()`` zero velocity then Set_Axis_State(IDLE); ``hold()``
  latches zero velocity (estop_mode "zero"). Both latches are checked under the send lock right before every
  Set_Input_Vel, so a control cycle that finishes after an estop can never send a velocity after it.
* Rate limit: cycle-driven Set_Input_Vel at most once per ``min_command_interval_s`` (the control period);
  a faster command updates the target, sent at the next slot by ``feed()``. It bounds bus traffic under a
  scan flood (acceleration is the velocity smoother's business), so it never holds back a command that
  slows the robot down, judged per wheel against the setpoints last sent (:meth:`DiffDriveMotors._jumps_slot`):
  a stop (both wheels zero) or a linear stop (v = 0, the collision guard turning in place, where the last
  command sent had v != 0) always goes at once; a brake (no wheel faster, none reversed, at least one slower)
  goes at once and takes the next slot early, so only a second brake inside one slot (cycles faster than
  twice the command rate) waits for it. Same speed, faster or reversed waits for its slot. Watchdog feeds
  (re-sends of the setpoint) are not delayed and take no slot.
* Stale targets: a non-zero target set longer than ``max_target_age_s`` ago (the loop's stale period) goes
  out as zero, from every path (feed, deferred slot). A thread stopped in the middle of a send (SIGSTOP, a
  long GC pause) therefore cannot put a velocity decided before the pause on the bus after it.
* The ODrive's own watchdog: ``arm()`` writes ``axis0.config.watchdog_timeout`` and ``enable_watchdog``
  over RxSdo and reads both back (TxSdo). With ``require_hw_watchdog`` the axes enter closed loop only after
  a good read-back (checked by ``feed()``); otherwise they are armed at once and the check is reported.

The clock is injectable (sim time); with ``threaded_rx=False`` received frames are processed only by
:meth:`poll`, so a simulator can step the whole loop deterministically.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import can

from hdlrm.runtime.config import CanConfig, hw_watchdog_required
from hdlrm.runtime.contract.errors import describe, one_line
from hdlrm.runtime.contract.robot import RobotDescription
from hdlrm.runtime.drivers.base import MotorDriver, WheelOdometry
from hdlrm.runtime.drivers.can_bitrate import bus_kwargs
from hdlrm.runtime.drivers.odrive import cansimple as od
from hdlrm.runtime.drivers.odrive.endpoints import WatchdogEndpoints, watchdog_endpoints

log = logging.getLogger("hdlrm.runtime.can")

BUS_ERRORS = (can.CanError, OSError, ValueError)  # ValueError: python-can on a closed/invalid socket
# bus error text as status and logs carry it
_one_line = partial(one_line, limit=200)
_describe = partial(describe, limit=200)
#: The candump log is flushed at least this often (checked on every feed(), which the watchdog thread
#: calls every <= 20 ms), so a crash or kill -9 loses at most ~this plus one tick of it (issue: <= 50 ms).
#: Unflushed, its 8 KiB write buffer holds ~5 s of watchdog feeds: the seconds before a fault.
LOG_FLUSH_PERIOD_S = 0.02
#: Fraction of the command interval a cycle may come early and still be sent at once (scan jitter).
RATE_SLOT_TOLERANCE = 0.25


# --- kinematics ----------------------------------------------------------------------------------------


def metres_per_motor_rev(drive: RobotDescription) -> float:
    """Wheel travel for one motor revolution (wheel circumference / gear ratio)."""
    return 2.0 * math.pi * drive.wheel_radius_m / drive.gear_ratio


def wheel_speeds(v: float, omega: float, drive: RobotDescription) -> tuple[float, float]:
    """Body (v m/s, omega rad/s) -> motor (left, right) rev/s, direction signs and gear ratio applied.

    If either motor would exceed ``max_motor_rev_s`` both are scaled by the same factor, which keeps the
    path's curvature (turning radius) and only slows the robot down.
    """
    half = 0.5 * drive.track_width_m
    k = 1.0 / metres_per_motor_rev(drive)  # m/s at the wheel -> motor rev/s
    left = (v - omega * half) * k
    right = (v + omega * half) * k
    peak = max(abs(left), abs(right))
    if peak > drive.max_motor_rev_s:
        s = drive.max_motor_rev_s / peak
        left, right = left * s, right * s
    return drive.left.sign * left, drive.right.sign * right


def _eases(new: float, sent: float) -> bool:
    """A wheel setpoint that is no faster than the one sent and not reversed (toward zero, or the same)."""
    return abs(new) <= abs(sent) and new * sent >= 0.0


def body_velocity(left_motor_rev_s: float, right_motor_rev_s: float, drive: RobotDescription) -> tuple[float, float]:
    """Inverse of :func:`wheel_speeds` (without the clamp): motor rev/s -> (v, omega)."""
    k = metres_per_motor_rev(drive)
    vl = drive.left.sign * left_motor_rev_s * k
    vr = drive.right.sign * right_motor_rev_s * k
    return 0.5 * (vl + vr), (vr - vl) / drive.track_width_m


# --- state ---------------------------------------------------------------------------------------------


@dataclass
class NodeState:
    name: str
    node_id: int
    last_seen: float | None = None
    axis_state: int | None = None
    axis_error: int = 0
    procedure_result: int | None = None
    encoder_pos_rev: float | None = None
    encoder_vel_rev_s: float | None = None
    encoder_t: float | None = None
    malformed: int = 0
    error_since: float | None = None

    def silent(self, now: float, timeout: float) -> bool:
        """No heartbeat yet, or none for longer than ``timeout``."""
        return self.last_seen is None or now - self.last_seen > timeout

    def as_dict(self, now: float, timeout: float) -> dict[str, Any]:
        return {
            "node_id": self.node_id,
            "silent": self.silent(now, timeout),
            "last_seen_age_s": None if self.last_seen is None else round(now - self.last_seen, 3),
            "axis_state": None if self.axis_state is None else od.Heartbeat(0, self.axis_state).state_name(),
            "axis_error": od.error_names(self.axis_error),
            "encoder_vel_rev_s": self.encoder_vel_rev_s,
            "malformed_frames": self.malformed,
        }


class DiffDriveMotors(MotorDriver):
    def __init__(
        self,
        drive: RobotDescription,
        can_cfg: CanConfig,
        *,
        feed_period_s: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
        log_file: str | None = None,
        threaded_rx: bool = True,
        bus_factory: Callable[[], can.BusABC] | None = None,
    ):
        self.drive = drive
        self.cfg = can_cfg
        self.feed_period_s = feed_period_s
        self.clock = clock
        self.threaded_rx = threaded_rx
        # the bitrate per interface: passed, checked against socketcan's, or refused (ConfigError, before
        # any frame); a custom factory opens its own bus
        self._bus_kwargs = {} if bus_factory else bus_kwargs(can_cfg.interface, can_cfg.channel, can_cfg.bitrate)
        self._bus_factory = bus_factory or self._default_bus
        self._log_path = log_file if log_file is not None else (can_cfg.log_file or None)
        self._log: can.io.CanutilsLogWriter | None = None
        self._log_flushed_t = -math.inf
        self.bus: can.BusABC | None = None
        self._rx_thread: threading.Thread | None = None
        self._rx_stop = threading.Event()
        self._rx_error: BaseException | None = None
        self._lock = threading.RLock()  # sends come from the control thread and the watchdog thread
        self._rx_lock = threading.Lock()  # node states / odometry, written by the rx thread
        self._log_lock = threading.Lock()  # the candump writer sees both directions
        self.left = NodeState("left", drive.left.node_id)
        self.right = NodeState("right", drive.right.node_id)
        self._by_id = {self.left.node_id: self.left, self.right.node_id: self.right}
        self.odom = WheelOdometry()
        self._odom_prev: tuple[float, float] | None = None
        self._fresh: set[str] = set()
        self.target = (0.0, 0.0)  # body (v, omega) last commanded
        self.target_rev_s = (0.0, 0.0)
        self.last_send_t: float | None = None
        self.last_arm_t: float | None = None
        self.armed = False
        self.estopped = False
        self._rearm_pending = False
        self.bus_ok = False
        self.bus_error: str | None = None
        self.bus_errors = 0
        self.reopens = 0
        self._backoff = can_cfg.reopen_backoff_s
        self._next_reopen: float | None = None
        self.frames_sent = 0
        self.frames_received = 0
        #: Recording hook (hdlrm.runtime.recording): ``frame_tap(msg, tx)`` for every frame sent (tx=True) and
        #: received, with the same timestamp the candump log gets. Must not block.
        self.frame_tap: Callable[[can.Message, bool], None] | None = None
        self.foreign_frames = 0
        # estop_mode "zero": velocity latched at zero until release (checked under the send lock)
        self.held = False
        # rate limit of cycle-driven commands; 0 = none (set by the control loop to its period)
        self.min_command_interval_s = 0.0
        #: a non-zero target older than this (s since command() set it) is sent as zero; inf = no limit (set
        #: by the control loop to its stale period)
        self.max_target_age_s = math.inf
        self._target_t: float | None = None
        self.stale_targets_zeroed = 0
        self._next_slot = -math.inf
        self._pending = False
        self.sent_rev_s = (0.0, 0.0)
        self.sent_v = 0.0  # body v of the setpoints last sent (0 when the driver zeroed them)
        #: the caller's last velocity went out (or waits for its slot) non-zero: its ramp is under way
        self._caller_moving = False
        #: a re-arm zeroed the setpoints under a moving caller: its next velocity command is withheld
        self._withhold_next = False
        self.rearm_commands_withheld = 0
        self.commands_deferred = 0
        self.nonfinite_commands = 0
        #: How often feed() is called (the watchdog thread's period). The refresh is due this much before
        #: the feed period has passed, so no gap between Set_Input_Vel frames exceeds feed_period_s (with
        #: 20 ms ticks and a 50 ms period: resent after 30 ms, i.e. every 40 ms at the latest, not 60 ms).
        self.feed_tick_s = 0.0
        # the ODrive's own watchdog, configured over SDO at arm time
        self.hw_watchdog_timeout_s = can_cfg.hw_watchdog_timeout_s
        self.require_hw_watchdog = hw_watchdog_required(can_cfg)
        self.wd_endpoints: WatchdogEndpoints | None = None
        if self.hw_watchdog_timeout_s > 0:
            self.wd_endpoints = watchdog_endpoints(
                can_cfg.odrive_board, can_cfg.odrive_firmware,
                can_cfg.sdo_watchdog_timeout_id, can_cfg.sdo_enable_watchdog_id,
            )
        self._sdo_values: dict[tuple[int, int], bytes] = {}  # (node, endpoint) -> last TxSdo value
        self._wd_deadline: float | None = None  # waiting for the read-back until then
        self._next_wd_retry = math.inf
        self.hw_watchdog = "off" if self.wd_endpoints is None else "unconfigured"
        self.hw_watchdog_error: str | None = None
        self._input_mode = od.InputMode.VEL_RAMP if can_cfg.input_mode == "vel_ramp" else od.InputMode.PASSTHROUGH

    # --- bus lifecycle ---------------------------------------------------------------------------------
    def _default_bus(self) -> can.BusABC:
        return can.Bus(**self._bus_kwargs)

    def open(self) -> bool:
        """Open the bus (and the candump log). Returns False (and schedules a retry) on failure."""
        with self._lock:
            if self._log is None and self._log_path:
                # appended to: a restart (systemd Restart=on-failure) or the next --sim episode used to
                # truncate the log that shows what happened before it
                self._log = can.io.CanutilsLogWriter(self._log_path, channel=self.cfg.channel, append=True)
            try:
                self.bus = self._bus_factory()
            except (*BUS_ERRORS, can.CanInterfaceNotImplementedError) as e:
                self._bus_failed(f"cannot open CAN {self.cfg.interface}:{self.cfg.channel}: {_one_line(e)}")
                return False
            self.bus_ok = True
            self.bus_error = None
            self._rx_error = None
            self._backoff = self.cfg.reopen_backoff_s
            self._next_reopen = None
            if self.threaded_rx:
                self._rx_stop = threading.Event()
                self._rx_thread = threading.Thread(
                    target=self._rx_loop, args=(self.bus, self._rx_stop), name="hdlrm-can-rx", daemon=True
                )
                self._rx_thread.start()
            return True

    def start(self) -> bool:
        """Open the bus and arm both axes for velocity control. False if the bus could not be opened."""
        if self.bus is None and not self.open():
            return False
        return self.arm()

    def arm(self) -> bool:
        """Velocity mode, zero setpoint, the ODrive watchdog (SDO writes + read-back requests), then closed
        loop -- at once, or (require_hw_watchdog) only once feed() has seen a good read-back."""
        with self._lock:
            frames = []
            wait = self.wd_endpoints is not None and self.require_hw_watchdog
            for n in (self.left, self.right):
                frames.append(
                    od.encode_set_controller_mode(n.node_id, od.ControlMode.VELOCITY_CONTROL, self._input_mode)
                )
                # the setpoint also feeds the ODrive watchdog before it is enabled (a stale timer would
                # expire at once; fw 0.5.6 test_runner.py feeds before enabling for the same reason)
                frames.append(od.encode_set_input_vel(n.node_id, 0.0))
                frames += self._watchdog_frames(n.node_id)
                if not wait:
                    frames.append(od.encode_set_axis_state(n.node_id, od.AxisState.CLOSED_LOOP_CONTROL))
            ok = self._send_all(frames)
            if ok:
                self.estopped = False
                self._rearm_pending = False
                self.target, self.target_rev_s = (0.0, 0.0), (0.0, 0.0)
                self.sent_rev_s = (0.0, 0.0)
                self.sent_v = 0.0
                self._pending = False
                self._withhold_next = self._caller_moving
                self._caller_moving = False
                self.last_send_t = self.last_arm_t = self.clock()
                if self.wd_endpoints is not None:
                    self._wd_deadline = self.last_send_t + self.cfg.sdo_timeout_s
                    self.hw_watchdog = "configuring"
                self.armed = not wait
            return ok

    def _watchdog_frames(self, node_id: int) -> list[can.Message]:
        ep = self.wd_endpoints
        if ep is None:
            return []
        with self._rx_lock:
            for key in [k for k in self._sdo_values if k[0] == node_id]:
                del self._sdo_values[key]
        return [
            od.encode_rxsdo_write(node_id, ep.watchdog_timeout, "float", self.hw_watchdog_timeout_s),
            od.encode_rxsdo_write(node_id, ep.enable_watchdog, "bool", True),
            od.encode_rxsdo_read(node_id, ep.watchdog_timeout),
            od.encode_rxsdo_read(node_id, ep.enable_watchdog),
        ]

    def _watchdog_readback(self) -> str | None:
        """None if both axes read back the configured timeout and enable = true, else what is missing."""
        ep = self.wd_endpoints
        assert ep is not None
        problems = []
        with self._rx_lock:
            for n in (self.left, self.right):
                t = self._sdo_values.get((n.node_id, ep.watchdog_timeout))
                e = self._sdo_values.get((n.node_id, ep.enable_watchdog))
                if t is None or e is None:
                    missing = [name for name, v in (("watchdog_timeout", t), ("enable_watchdog", e)) if v is None]
                    problems.append(f"{n.name}(node {n.node_id}): no TxSdo read-back of {', '.join(missing)}")
                    continue
                try:
                    tv = od.TxSdo(ep.watchdog_timeout, t).unpack("float")
                    ev = od.TxSdo(ep.enable_watchdog, e).unpack("bool")
                except od.OdriveFrameError as exc:
                    problems.append(f"{n.name}(node {n.node_id}): {exc}")
                    continue
                if not (math.isfinite(tv) and abs(tv - self.hw_watchdog_timeout_s) <= 1e-4) or not ev:
                    problems.append(f"{n.name}(node {n.node_id}): read back watchdog_timeout={tv:g} enable={ev}")
        return "; ".join(problems) or None

    def _check_watchdog(self) -> None:
        """feed(): finish a pending watchdog configuration (enter closed loop) or give up at the deadline."""
        if self._wd_deadline is None or not self.bus_ok:
            return
        problem = self._watchdog_readback()
        if problem is None:
            self._wd_deadline = None
            self.hw_watchdog, self.hw_watchdog_error = "enabled", None
            log.info("ODrive watchdog enabled (%.3f s) on both axes", self.hw_watchdog_timeout_s)
            if not self.armed and not self.estopped:
                self._enter_closed_loop()
            return
        if self.clock() < self._wd_deadline:
            return
        self._wd_deadline = None
        self.hw_watchdog = "failed"
        if self.hw_watchdog_error != problem:
            log.error("ODrive watchdog not confirmed: %s%s", problem,
                      "; not entering closed loop (can.require_hw_watchdog)" if self.require_hw_watchdog else "")
        self.hw_watchdog_error = problem
        if self.require_hw_watchdog:
            # stay disarmed; retry the whole arm sequence after the longest reopen backoff
            self._next_wd_retry = self.clock() + self.cfg.reopen_backoff_max_s

    def _enter_closed_loop(self) -> None:
        frames = [od.encode_set_axis_state(n.node_id, od.AxisState.CLOSED_LOOP_CONTROL)
                  for n in (self.left, self.right)]
        if self._send_all(frames):
            self.armed = True
            self.last_send_t = self.last_arm_t = self.clock()

    def close(self) -> None:
        with self._lock:
            self._close_bus()
            if self._log is not None:
                with self._log_lock:
                    self._log.stop()
                    self._log = None

    def _close_bus(self) -> None:
        self._rx_stop.set()
        if self._rx_thread is not None and self._rx_thread is not threading.current_thread():
            self._rx_thread.join(timeout=1.0)
        self._rx_thread = None
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except BUS_ERRORS:  # already gone
                pass
            self.bus = None

    def _bus_failed(self, reason: str) -> None:
        self.bus_ok = False
        self.bus_errors += 1
        self.armed = False
        if self.bus_error != reason:
            log.warning("CAN bus error: %s (retry in %.2f s)", reason, self._backoff)
        self.bus_error = reason
        self._next_reopen = self.clock() + self._backoff
        self._backoff = min(self._backoff * 2.0, self.cfg.reopen_backoff_max_s)

    @property
    def next_reopen_t(self) -> float | None:
        """Clock time of the next reopen attempt while the bus is down."""
        return None if self.bus_ok else self._next_reopen

    def _on_bus_error(self, exc: BaseException, bus: can.BusABC | None = None) -> None:
        # Called from the rx thread: never take the send lock here (close() joins this thread while
        # holding it). Record the error; the next command()/feed() marks the bus down.
        if bus is None or bus is self.bus:
            self._rx_error = exc

    def _take_rx_error(self) -> None:
        exc, self._rx_error = self._rx_error, None
        if exc is not None and self.bus_ok:
            self._bus_failed(f"receive failed: {_describe(exc)}")

    def _maybe_reopen(self) -> None:
        if self.bus_ok or self._next_reopen is None or self.clock() < self._next_reopen:
            return
        self._close_bus()
        self.reopens += 1
        if self.open():
            log.info("CAN bus reopened after %d error(s)", self.bus_errors)
            if self.cfg.clear_errors_on_reconnect:
                self._send_all([od.encode_clear_errors(n.node_id) for n in (self.left, self.right)])
            if not self.estopped:
                self.arm()

    # --- sending -------------------------------------------------------------------------------------
    def _send_all(self, frames: list[can.Message]) -> bool:
        """Send frames in order; on the first bus error stop, mark the bus down, return False."""
        if not self.bus_ok or self.bus is None:
            return False
        for f in frames:
            try:
                self.bus.send(f, timeout=self.cfg.send_timeout_s)
            except BUS_ERRORS as e:
                self._bus_failed(f"send failed: {_describe(e)}")
                return False
            self.frames_sent += 1
            if self._log is not None or self.frame_tap is not None:
                f.timestamp = time.time()
            if self._log is not None:
                with self._log_lock:
                    self._log.on_message_received(f)
            if self.frame_tap is not None:
                self.frame_tap(f, True)
        return True

    def command(self, v: float, omega: float, *, refresh: bool = False) -> bool:
        """Set the body velocity as Set_Input_Vel to both axes: now, or (within ``min_command_interval_s``
        of the previous cycle command) at the next slot; stops, brakes (:meth:`_jumps_slot`) and ``refresh``
        go out at once. False if nothing went out (not armed, estopped, bus down; or the first velocity after
        a re-arm under a moving caller, see the module doc): the caller must then ramp up from rest. A
        latched estop (``estop()``: disarmed; ``hold()``: zero) always wins."""
        with self._lock:
            self._take_rx_error()
            if self.held:
                v = omega = 0.0
            left, right = wheel_speeds(v, omega, self.drive)
            if not (math.isfinite(left) and math.isfinite(right)):
                self.nonfinite_commands += 1  # never on the wire: stop instead
                v = omega = left = right = 0.0
            self.target, self.target_rev_s = (float(v), float(omega)), (left, right)
            now = self.clock()
            if not refresh:  # a new decision (refresh re-sends the current one: feed, hold)
                self._target_t = now
            if not self.armed or self.estopped:
                if not refresh:  # the caller hears that nothing went out: it ramps from rest anyway
                    self._caller_moving = self._withhold_next = False
                return False
            if not refresh and self._withhold_next:
                # decided from the caller's ramp before a re-arm zeroed the setpoints: not sent (zero stays)
                self._withhold_next = False
                if left or right:
                    self.target, self.target_rev_s = (0.0, 0.0), (0.0, 0.0)
                    self.rearm_commands_withheld += 1
                    log.info("first command after a re-arm withheld: the caller ramps up from rest")
                    return False
            interval = self.min_command_interval_s
            opens = self._next_slot - RATE_SLOT_TOLERANCE * interval
            if not refresh and interval > 0 and now < opens and not self._jumps_slot(v, now >= opens - interval):
                self._pending = True
                self.commands_deferred += 1
                self._caller_moving = bool(left or right)
                return True
            ok = self._send_target(now, take_slot=not refresh)
            if not refresh:  # what the caller is told went out (False: it ramps from rest anyway)
                self._caller_moving = ok and bool(left or right)
            return ok

    def _jumps_slot(self, v: float, may_borrow: bool) -> bool:
        """Whether the target (body v, wheel target_rev_s), arriving inside a closed slot, goes out at once:
        it slows the robot down compared with the setpoints last sent (see the module doc, "Rate limit").

        A stop or a linear stop always does: each can follow only a send that moved (both wheels, or v),
        so there are at most two per slot. A brake does if ``may_borrow`` (the slot it takes early, the next
        one, is at most one interval ahead): a deceleration ramp under a cycle flood (the smoother's steps
        shrink with the cycle time, each one a brake) then still sends at most twice per slot."""
        left, right = self.target_rev_s
        sent_left, sent_right = self.sent_rev_s
        if left == 0.0 and right == 0.0:
            return (sent_left, sent_right) != (0.0, 0.0)
        if v == 0.0 and self.sent_v != 0.0:
            return True
        return (may_borrow and _eases(left, sent_left) and _eases(right, sent_right)
                and (abs(left) < abs(sent_left) or abs(right) < abs(sent_right)))

    def _send_target(self, now: float, take_slot: bool = True) -> bool:
        """Send target_rev_s (caller holds the send lock and checked armed / not estopped); zero instead if
        held, or if a non-zero target is older than max_target_age_s (read right before the send).
        ``take_slot``: a new decision takes a rate-limit slot; a watchdog refresh (``take_slot=False``) does not,
        or refreshes between two regular cycles would push every cycle past its slot."""
        left, right = (0.0, 0.0) if self.held else self.target_rev_s
        zeroed = self.held
        if (left or right) and self._target_t is not None and self.clock() - self._target_t > self.max_target_age_s:
            left = right = 0.0
            zeroed = True
            self.stale_targets_zeroed += 1
        ok = self._send_all(
            [od.encode_set_input_vel(self.left.node_id, left), od.encode_set_input_vel(self.right.node_id, right)]
        )
        if ok:
            self.last_send_t = now
            self.sent_rev_s = (left, right)
            self.sent_v = 0.0 if zeroed else self.target[0]
            self._pending = False
            interval = self.min_command_interval_s
            if interval > 0 and take_slot:
                self._next_slot = max(self._next_slot, now - RATE_SLOT_TOLERANCE * interval) + interval
        return ok

    def hold(self, on: bool) -> bool:
        """Latch zero velocity (estop_mode "zero"); on=True sends the zero at once."""
        with self._lock:
            self.held = on
            if on:
                return self.command(0.0, 0.0, refresh=True)
            return True

    def stop(self) -> bool:
        return self.command(0.0, 0.0)

    def feed(self) -> None:
        """Periodic duty (watchdog thread / sim step): reopen a failed bus, re-arm after a cleared error,
        re-send the last command if older than the feed period, poll encoders, drain rx when unthreaded,
        flush the candump log every LOG_FLUSH_PERIOD_S."""
        with self._lock:
            self._take_rx_error()
            self._maybe_reopen()
            if not self.threaded_rx:
                self.poll()
            if self._rearm_pending and not self.estopped and self.bus_ok:
                log.info("axis errors cleared: re-arming")
                self.arm()
            elif self.cfg.rearm_idle_axes and self.armed and (idle := self._idle_axes()):
                if self.last_arm_t is None or self.clock() - self.last_arm_t >= self.cfg.rearm_idle_after_s:
                    log.warning("axis %s reports IDLE while driving (rebooted?): re-arming", idle)
                    # zero on both axes, not the old target: the caller resumes through its acceleration
                    # ramp from rest (arm() withholds its next command, decided before the re-arm)
                    self.arm()
            self._check_watchdog()
            if (not self.armed and self.hw_watchdog == "failed" and self.bus_ok and not self.estopped
                    and self.clock() >= self._next_wd_retry):
                self._next_wd_retry = math.inf
                self.arm()  # retry the watchdog configuration
            now = self.clock()
            due = self.feed_period_s - min(self.feed_tick_s, 0.5 * self.feed_period_s)
            if self.armed and (self.last_send_t is None or now - self.last_send_t >= due):
                self.command(*self.target, refresh=True)
            elif self.armed and self._pending and (
                now >= self._next_slot - RATE_SLOT_TOLERANCE * self.min_command_interval_s
            ):
                self._send_target(now)
            if self.cfg.poll_encoders and self.bus_ok:
                self._send_all([od.encode_encoder_estimates_request(n.node_id) for n in (self.left, self.right)])
            if self._log is not None and now - self._log_flushed_t >= LOG_FLUSH_PERIOD_S:
                self._flush_log()

    def estop(self) -> bool:
        """ODrive Estop to both axes (they disarm with ESTOP_REQUESTED until Clear_Errors). The latch is set
        under the send lock before the frames go out: no Set_Input_Vel can follow until clear_estop()."""
        with self._lock:
            self.target, self.target_rev_s = (0.0, 0.0), (0.0, 0.0)
            self.estopped = True
            self.armed = False
            self._pending = False
            self._caller_moving = False  # the caller's own stop: it knows it starts again from rest
            self._wd_deadline = None
            ok = self._send_all([od.encode_estop(n.node_id) for n in (self.left, self.right)])
            self._flush_log()
            return ok

    def _flush_log(self) -> None:
        if self._log is not None:
            self._log_flushed_t = self.clock()
            with self._log_lock:
                self._log.file.flush()

    def clear_estop(self) -> bool:
        """Release: Clear_Errors then re-arm closed loop control."""
        with self._lock:
            self.estopped = False
            ok = self._send_all([od.encode_clear_errors(n.node_id) for n in (self.left, self.right)])
            return ok and self.arm()

    def idle(self) -> bool:
        """Zero velocity, then both axes to IDLE (used at shutdown)."""
        with self._lock:
            ok = self.command(0.0, 0.0) if self.armed else True
            ok = (
                self._send_all(
                    [od.encode_set_axis_state(n.node_id, od.AxisState.IDLE) for n in (self.left, self.right)]
                )
                and ok
            )
            self.armed = False
            return ok

    # --- receiving -----------------------------------------------------------------------------------
    def poll(self, max_frames: int = 1000) -> int:
        """Process received frames without blocking (threaded_rx=False). Returns the number handled."""
        n = 0
        while n < max_frames and self.bus_ok and self.bus is not None:
            try:
                msg = self.bus.recv(0.0)
            except BUS_ERRORS as e:
                if self.bus_ok:
                    self._bus_failed(f"receive failed: {_describe(e)}")
                break
            if msg is None:
                break
            self.on_frame(msg)
            n += 1
        return n

    def _rx_loop(self, bus: can.BusABC, stop: threading.Event) -> None:
        # Own reader rather than can.Notifier: on a bus error it must end (a dead bus raises at once,
        # a Notifier would spin on it) and leave the reopen to feed().
        while not stop.is_set():
            try:
                msg = bus.recv(0.05)
            except BUS_ERRORS as e:
                if not stop.is_set():
                    self._on_bus_error(e, bus)
                return
            if msg is not None and not stop.is_set():
                self.on_frame(msg)

    def on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        if self._log is not None:
            with self._log_lock:
                self._log.on_message_received(msg)
        if self.frame_tap is not None:
            self.frame_tap(msg, False)
        with self._rx_lock:
            self.frames_received += 1
            if msg.is_extended_id or msg.is_remote_frame:
                return
            node_id, cmd = od.split_id(msg.arbitration_id)
            node = self._by_id.get(node_id)
            if node is None:
                self.foreign_frames += 1
                return
            now = self.clock()
            try:
                if cmd == od.Cmd.HEARTBEAT:
                    hb = od.decode_heartbeat(msg)
                    if hb.axis_error and not node.axis_error:
                        node.error_since = now
                    if node.axis_error and not hb.axis_error:
                        # Errors cleared by an operator (or by our own Clear_Errors): arm again unless we
                        # already did so after the error appeared (clear_estop arms by itself).
                        if self.last_arm_t is None or node.error_since is None or self.last_arm_t < node.error_since:
                            self._rearm_pending = True
                        node.error_since = None
                    node.last_seen, node.axis_state = now, hb.axis_state
                    node.axis_error, node.procedure_result = hb.axis_error, hb.procedure_result
                elif cmd == od.Cmd.TX_SDO:
                    sdo = od.decode_txsdo(msg)
                    self._sdo_values[(node_id, sdo.endpoint_id)] = sdo.value
                elif cmd == od.Cmd.GET_ENCODER_ESTIMATES:
                    est = od.decode_encoder_estimates(msg)
                    node.encoder_pos_rev, node.encoder_vel_rev_s, node.encoder_t = est.pos_rev, est.vel_rev_s, now
                    self._fresh.add(node.name)
                    if len(self._fresh) == 2:  # integrate pairs: one wheel moved alone would read as a turn
                        self._fresh.clear()
                        self._integrate(now)
            except od.OdriveFrameError:
                node.malformed += 1

    def _integrate(self, now: float) -> None:
        L, R = self.left, self.right
        if L.encoder_pos_rev is None or R.encoder_pos_rev is None:
            return
        d = self.drive
        k = metres_per_motor_rev(d)
        pos = (d.left.sign * L.encoder_pos_rev * k, d.right.sign * R.encoder_pos_rev * k)
        if self._odom_prev is not None:
            dl, dr = pos[0] - self._odom_prev[0], pos[1] - self._odom_prev[1]
            ds, dth = 0.5 * (dl + dr), (dr - dl) / d.track_width_m
            mid = self.odom.yaw + 0.5 * dth
            self.odom.x += ds * math.cos(mid)
            self.odom.y += ds * math.sin(mid)
            self.odom.yaw = math.atan2(math.sin(self.odom.yaw + dth), math.cos(self.odom.yaw + dth))
        self._odom_prev = pos
        self.odom.v, self.odom.omega = body_velocity(L.encoder_vel_rev_s or 0.0, R.encoder_vel_rev_s or 0.0, d)
        self.odom.t = now

    def _idle_axes(self) -> list[str]:
        """Axes whose latest (fresh) heartbeat says IDLE with no error."""
        now = self.clock()
        with self._rx_lock:
            return [
                n.name
                for n in (self.left, self.right)
                if n.axis_state == od.AxisState.IDLE
                and not n.axis_error
                and n.last_seen is not None
                and now - n.last_seen <= self.cfg.heartbeat_timeout_s
                and (self.last_arm_t is None or n.last_seen > self.last_arm_t)
            ]

    # --- reporting -----------------------------------------------------------------------------------
    def wheel_odometry(self) -> WheelOdometry | None:
        """A copy of the encoder odometry, None before both wheels reported."""
        with self._rx_lock:
            if self.odom.t is None:
                return None
            return WheelOdometry(**vars(self.odom))

    def axis_fault(self) -> str | None:
        """'left(node 0): WATCHDOG_TIMER_EXPIRED' for every node whose last heartbeat carries an error."""
        with self._rx_lock:
            bad = [
                f"{n.name}(node {n.node_id}): {od.error_names(n.axis_error)}"
                for n in (self.left, self.right)
                if n.axis_error
            ]
            return "; ".join(bad) or None

    def silent_nodes(self) -> list[str]:
        now = self.clock()
        return [n.name for n in (self.left, self.right) if n.silent(now, self.cfg.heartbeat_timeout_s)]

    def health(self) -> dict[str, Any]:
        with self._rx_lock:
            now = self.clock()
            to = self.cfg.heartbeat_timeout_s
            return {
                "interface": self.cfg.interface,
                "channel": self.cfg.channel,
                "bus_ok": self.bus_ok,
                "bus_error": self.bus_error,
                "bus_errors": self.bus_errors,
                "reopens": self.reopens,
                "armed": self.armed,
                "estopped": self.estopped,
                "frames_sent": self.frames_sent,
                "frames_received": self.frames_received,
                # CANSimple frames of other node ids: with both nodes silent, a node_id misconfiguration
                "foreign_frames": self.foreign_frames,
                "target_rev_s": list(self.target_rev_s),
                "held_zero": self.held,
                "commands_deferred": self.commands_deferred,
                "nonfinite_commands": self.nonfinite_commands,
                "stale_targets_zeroed": self.stale_targets_zeroed,
                "rearm_commands_withheld": self.rearm_commands_withheld,
                "hw_watchdog": {
                    "state": self.hw_watchdog,
                    "timeout_s": self.hw_watchdog_timeout_s,
                    "required": self.require_hw_watchdog,
                    "error": self.hw_watchdog_error,
                },
                "nodes": {n.name: n.as_dict(now, to) for n in (self.left, self.right)},
            }


def make_odrive_driver(cfg: Any, **options: Any) -> DiffDriveMotors:
    """Entry point ``hdlrm.motor_drivers:odrive``: two ODrive axes over CANSimple, from the runtime config's
    [drive] and [can] sections; ``options`` (clock, threaded_rx, feed_period_s, ...) go to DiffDriveMotors."""
    options.setdefault("feed_period_s", cfg.control.watchdog_feed_period_s)
    return DiffDriveMotors(cfg.robot, cfg.can, **options)

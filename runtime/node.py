"""The process on the robot: :class:`ControlLoop` wired to Zenoh, the CAN motors, a watchdog thread and sd_notify."""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from typing import TYPE_CHECKING, Any, Literal, cast

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.contract.errors import ConfigError, describe, strip_source_paths
from hdlrm.runtime.control.estop import EstopBool
from hdlrm.runtime.control.loop import ControlLoop
from hdlrm.runtime.control.safety import StopReason
from hdlrm.runtime.control.status import StatusKey
from hdlrm.runtime.drivers.base import MotorDriver
from hdlrm.runtime.policies.base import Policy
from hdlrm.runtime.ros2 import messages as m

if TYPE_CHECKING:
    from hdlrm.runtime.transport.zenoh_transport import Received

KeyStyle = Literal["bridge", "rmw_zenoh"]

log = logging.getLogger("hdlrm.runtime")


class ZenohRuntime:
    """ControlLoop + ZenohTransport + DiffDriveMotors + a watchdog thread. ``run(stop)`` blocks until the
    event is set, then stops the robot (zero, IDLE) and closes everything.

    Threads: the scan thread blocks on the scan RingChannel(1) (newest sample only) and runs one cycle per
    scan; zenoh callback threads store odometry and goal and act on estop at once (Estop frames from the
    callback itself); the watchdog thread ticks the loop (dead-sensor stop, estop repeat, motor feed / bus
    reopen), publishes status and feeds systemd. Neither the estop path nor the tick takes the cycle lock.
    """

    def __init__(self, policy: Policy, cfg: RuntimeConfig, *, sd: Any = None, motors: MotorDriver | None = None):
        from hdlrm.runtime.drivers.base import load_motor_driver
        from hdlrm.runtime.sdnotify import SdNotifier
        from hdlrm.runtime.transport.zenoh_transport import ZenohTransport, make_zenoh_config

        self.cfg = cfg
        self.policy = policy
        z = cfg.zenoh
        zconf = make_zenoh_config(z.connect, z.listen, config_file=z.config_file or None)
        self.transport = ZenohTransport(
            key_style=cast(KeyStyle, z.key_style),  # checked by RuntimeConfig.validate
            namespace=z.namespace,
            domain_id=z.domain_id,
            accept_humble_hash=z.accept_humble_type_hash,
            publish_humble_hash=z.publish_humble_type_hash,
            config=zconf,
        )
        # the driver named by [motors] driver, through the hdlrm.motor_drivers registry
        self.motors = motors or load_motor_driver(cfg.motors.driver, cfg, threaded_rx=True)
        self.sd = sd if sd is not None else SdNotifier()
        self.loop = ControlLoop(
            policy, cfg, self.motors, publish_cmd_vel=self._pub_cmd_vel, publish_wheel_odom=self._pub_wheel_odom
        )
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        #: guidance (docs/guidance.md): sub-goals along a plan / map / online map, in its own thread
        self.guidance: Any = None
        if cfg.guidance.mode != "off":
            from hdlrm.runtime.guidance.service import GuidanceService

            self.guidance = GuidanceService(cfg, self.loop)
        goal_source = getattr(self.loop.meta, "goal_source", "goal_direct")
        if cfg.guidance.mode == "off" and goal_source != "goal_direct":
            # allowed (an operator may want goal-direct driving), but the model never saw a far goal in training
            log.warning("model was trained on sub-goals (goal_source %s) but [guidance] mode is off: it is handed "
                        "the goal itself; docs/guidance.md", goal_source)
        self._cmd_pub: Any = None
        self._status_pub: Any = None
        self._odom_pub: Any = None
        self._image_subs: dict[str, Any] = {}
        self._scan_sub: Any = None
        self._last_status = -math.inf
        self._last_sd = -math.inf
        self._scan_alive_t = time.monotonic()
        self.status_published = 0
        self.fatal: str | None = None
        self._opened_at = time.monotonic()  # uptime in status counts from here
        # the watchdog thread's periodic status and close()'s last one: one at a time, and none after the last
        # (a periodic one built just before the stop and put just after would end the stream saying "driving")
        self._status_lock = threading.Lock()
        self._status_closed = False
        #: MCAP flight recorder ([record] path / --record); taps on the loop, the motors and the transport
        self.recorder: Any = None
        if cfg.record.path:
            from hdlrm.runtime.recording.setup import recorder_for

            self.recorder = recorder_for(cfg, policy).attach(self.loop, self.motors, self.transport)

    # publishers (called with the loop lock held; zenoh put does not block on slow peers)
    def _pub_cmd_vel(self, v: float, w: float, t: float) -> None:
        if self._cmd_pub is not None:
            if self.cfg.control.cmd_vel_type == "twist":
                self._cmd_pub.put(m.twist(v, w))
            else:
                self._cmd_pub.put(m.twist_stamped(v, w, time.time(), self.cfg.odometry.child_frame_id))

    def _pub_wheel_odom(self, wo: Any) -> None:
        if self._odom_pub is not None:
            o = self.cfg.odometry
            self._odom_pub.put(m.odometry_msg(wo, o.frame_id, o.child_frame_id, time.time()))

    def publish_status(self, last: bool = False) -> None:
        """Publish hdlrm/status; ``last``: the shutdown's own status, after which nothing more is published."""
        with self._status_lock:
            if self._status_closed:
                return
            self._publish_status()
            self._status_closed = last

    def _publish_status(self) -> None:
        st = self.transport.stats.snapshot()
        extra = {f"{k}_decode": n for k, n in st["decode_failures"].items()}
        # rmw_zenoh style: wrong type name / type hash / missing or malformed attachment (never decoded)
        extra.update({f"{k}_wire": n for k, n in st["wire_mismatches"].items()})
        # payloads over the topic's cap ([inputs] max_*_bytes), dropped before decoding
        extra.update({f"{k}_oversize": n for k, n in st["oversize"].items()})
        doc: dict[str, Any] = dict(self.loop.status(extra_rejected=extra))
        doc[StatusKey.STAMP] = round(time.time(), 3)
        doc[StatusKey.UPTIME_S] = round(time.monotonic() - self._opened_at, 3)
        doc[StatusKey.WIRE_MISMATCHES] = st["wire_mismatches"]
        active = self.loop.estop_active
        doc[StatusKey.ESTOP_LATCHED_BY] = self.loop.estop_authority.latched_by if active else None
        doc[StatusKey.ESTOP_HELD_BY] = self.loop.estop_authority.holders if active else []
        doc[StatusKey.LAST_WIRE_MISMATCH] = st["last_wire_mismatch"]
        doc[StatusKey.HANDLER_ERRORS] = self.transport.handler_error_count
        # scans that arrived while a cycle ran: skipped, not queued
        doc[StatusKey.SCANS_SUPERSEDED] = 0 if self._scan_sub is None else self._scan_sub.superseded
        if self.recorder is not None:
            doc[StatusKey.RECORDING] = self.recorder.status()
        if self.guidance is not None:
            doc[StatusKey.GUIDANCE] = self.guidance.status()
        self._status_pub.put(m.status_message(doc))
        self.status_published += 1

    def open(self) -> None:
        """Open Zenoh, declare subscriptions and publishers, arm the motors. Raises on Zenoh errors."""
        tp, t = self.cfg.topics, self.transport
        inp = self.cfg.inputs
        if self.recorder is not None and self.recorder.state == "created":
            self.recorder.start()
        try:
            t.open()
        except Exception as e:  # noqa: BLE001 - zenoh.ZError: an endpoint it cannot listen on, a bad locator
            # before any subscription and before the motors are armed: bad configuration of this machine
            raise ConfigError(f"zenoh session cannot start: {strip_source_paths(e)}") from None
        # the type (and so the rmw_zenoh key's type name and hash) consumers of cmd_vel expect
        cmd_type = m.Twist if self.cfg.control.cmd_vel_type == "twist" else m.TwistStamped
        self._cmd_pub = t.publisher(tp.cmd_vel, cmd_type) if self.cfg.control.publish_cmd_vel else None
        self._status_pub = t.publisher(tp.status, m.String)
        if self.cfg.odometry.source == "wheels" or self.cfg.odometry.publish_wheel_odom:
            self._odom_pub = t.publisher(tp.wheel_odom, m.Odometry)
        loop = self.loop
        if self.cfg.odometry.source == "zenoh":
            t.subscribe_latest(tp.odom, m.Odometry, lambda r: loop.on_odom(r.msg, r.arrival_ns / 1e9),
                               max_payload=inp.max_odom_bytes)
        t.subscribe_latest(tp.goal, m.PoseStamped, lambda r: loop.on_goal(r.msg, r.arrival_ns / 1e9),
                           max_payload=inp.max_goal_bytes)
        # EstopBool: decoded on arrival, remembering whether the payload is an exact `false` (only that
        # releases); the handler sends the Estop frames on this zenoh thread, never waiting for a cycle
        # r.source: who the sample says sent it; only an allowed source may release (estop_release_sources)
        # on_unreadable: a sample over the cap or that does not decode engages the estop (fail safe; it is
        # counted by the transport as <topic>_oversize / _decode and by the loop as estop_unreadable)
        t.subscribe_latest(tp.estop, EstopBool, lambda r: loop.on_estop(r.msg, r.arrival_ns / 1e9, r.source),
                           max_payload=inp.max_estop_bytes,
                           on_unreadable=lambda u: loop.on_estop_unreadable(f"{u.kind}: {u.reason}",
                                                                            u.arrival_ns / 1e9, u.source))
        if (im := self.policy.meta.image) is not None:
            cap = inp.image_payload_cap(im.height, im.width)
            self._image_subs["depth"] = t.subscribe_latest(tp.depth_image, m.Image, max_payload=cap)
            if im.kind == "rgbd":
                self._image_subs["color"] = t.subscribe_latest(tp.color_image, m.Image, max_payload=cap)
        # slot mode: newest scan only (like RingChannel(1)), but decoded and stamped on arrival, so the
        # latency budget starts when the sample reached the process and every malformed scan is counted
        # size cap, then the beam limit before any allocation (the layout is checked while decoding)
        self._scan_sub = t.subscribe_latest(
            tp.scan, m.LaserScan, latest="slot", max_payload=inp.scan_payload_cap(),
            decoder=functools.partial(m.LaserScan.decode, max_beams=inp.scan_max_beams))
        if self.guidance is not None:
            self.guidance.open(t)
        else:  # guidance off: goals in map still need map -> odom
            def on_tf(r: Received[m.TFMessage], static: bool) -> int:
                return loop.frames.on_tf(r.msg, r.arrival_ns / 1e9, static)

            for topic, static in ((tp.tf, False), (tp.tf_static, True)):
                t.subscribe_latest(topic, m.TFMessage, functools.partial(on_tf, static=static))
        if not loop.start():
            log.warning("CAN bus not available at start-up (%s); retrying in the background", self.motors.bus_error)

    def _scan_thread(self) -> None:
        loop = self.loop
        while not self._stop.is_set():
            self._scan_alive_t = time.monotonic()  # progress mark: a hung cycle stops the systemd feed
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
                loop.reject("scan", f"cycle error: {describe(e)}", kind="cycle_error")  # as the loop's own
                loop.stop_now(StopReason.CYCLE_ERROR)  # zero, with the reason in status; smoother from rest

    def _watchdog_thread(self) -> None:
        period = min(0.02, self.cfg.control.watchdog_feed_period_s / 2)
        if hasattr(self.motors, "feed_tick_s"):  # refresh early enough that no gap exceeds the feed period
            self.motors.feed_tick_s = period
        sd_period = self.sd.watchdog_period_s()
        scan_th = self._threads[0]
        while not self._stop.wait(period):
            try:
                self.loop.tick()
                now = time.monotonic()
                if now - self._last_status >= self.cfg.control.status_period_s:
                    self._last_status = now
                    self.publish_status()
                # systemd is fed only while the scan thread makes progress: the tick no longer waits for a
                # cycle, so without this a hung cycle would keep the process "healthy" forever (the robot is
                # stopped meanwhile by the stale-scan rule; systemd restarts the process after WatchdogSec)
                progress = sd_period is not None and now - self._scan_alive_t <= max(sd_period, 0.5)
                if sd_period is not None and now - self._last_sd >= sd_period and scan_th.is_alive() and progress:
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
            if self.guidance is not None:
                self._threads.append(threading.Thread(target=self.guidance.run, args=(self._stop,),
                                                      name="hdlrm-guidance"))
            for th in self._threads:
                th.start()
            self.sd.ready(f"driving with {self.policy.meta.model_name}")
            z, c = self.cfg.zenoh, self.cfg.can
            # accept_humble_type_hash relaxes an inbound wire check: say so where operators look first
            humble = "".join(
                f", {key} on ({what if z.key_style == 'rmw_zenoh' else 'no effect: bridge keys'})"
                for key, on, what in (
                    ("accept_humble_type_hash", z.accept_humble_type_hash, "inbound TypeHashNotSupported keys pass"),
                    ("publish_humble_type_hash", z.publish_humble_type_hash,
                     "our keys carry TypeHashNotSupported: Humble graph"),
                ) if on)
            log.info("runtime ready: model %s; zenoh %s keys, namespace '%s', listen %s, connect %s%s%s; "
                     "CAN %s %s; driver %s",
                     self.policy.describe(), z.key_style, z.namespace, z.listen or "-", z.connect or "-",
                     f", config {z.config_file}" if z.config_file else "", humble, c.interface, c.channel,
                     self.cfg.motors.driver)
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
                self.publish_status(last=True)
        except Exception:  # noqa: BLE001 - closing anyway
            log.exception("shutdown command failed")
        try:
            self.transport.close()  # also unblocks the scan thread's recv
        finally:
            for th in self._threads:
                th.join(timeout=2.0)
            try:
                self.motors.close()
            finally:
                if self.recorder is not None:
                    self.recorder.close()  # after the last zero command and status: they are in the file

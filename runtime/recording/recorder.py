"""The flight recorder: every input sample, output, decision and CAN frame of the runtime, written to MCAP by
a background thread that the control loop never waits for.

The producers (zenoh threads, the scan thread, the CAN rx thread) call the tap methods below; each does a
length check and a ``deque.append`` of a tuple holding references it already has (raw CDR bytes, the
:class:`CycleResult`, the ``can.Message``), so the control loop pays well under a microsecond per item and
never takes a lock the writer holds. The writer thread wakes every ``WAKE_S``, encodes (JSON for
decisions and CAN frames, CDR for outputs the runtime did not publish itself) and hands the records to a
:class:`RecordSink` (the MCAP one: :mod:`hdlrm.runtime.recording.mcap_file`).

Failure policy: the recording is the robot's diary, not its brain. A full queue drops the item and counts it
(``dropped`` in status); a sink error (unwritable path, full disk) stops the recording for good, keeps the
one-line reason in status (``state: "failed"``, ``error``) and the robot drives on.

Rotation: with ``max_bytes`` or ``split_s`` set, files are ``<stem>_0.mcap``, ``<stem>_1.mcap``, ... (the
naming of rosbag2 splits); each file is a complete MCAP with its own schemas, channels and metadata.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

from hdlrm.runtime.contract.errors import EXIT_BAD_INPUT, HdlrmError, describe
from hdlrm.runtime.recording.schemas import (
    CAN_CHANNEL,
    DECISION_CHANNEL,
    ENCODING_CDR,
    RECORDING_FORMAT,
    ChannelSpec,
    ros2_channel,
    ros_topic,
)
from hdlrm.runtime.ros2 import messages as m

log = logging.getLogger("hdlrm.runtime.recording")

#: how often the writer thread looks at the queue when no cycle woke it (no scans: status, CAN feed frames)
WAKE_S = 0.05
DEFAULT_QUEUE_ITEMS = 20_000
#: the writer's pause after each item (caps it near 1 / (YIELD_S + write time) ~ 7,000 items/s)
YIELD_S = 1e-4


class RecordingError(HdlrmError, RuntimeError):
    """The recording cannot be set up or read (missing mcap extra, bad options, not a recording)."""

    exit_status = EXIT_BAD_INPUT


class RecordSink(Protocol):
    """Where records go: one open file. Raises OSError (or anything) on failure; the recorder stops then."""

    def write(self, channel: ChannelSpec, log_time_ns: int, data: bytes) -> None: ...
    def size(self) -> int: ...
    def close(self) -> None: ...


#: (file path, metadata) -> an open sink
SinkFactory = Callable[[Path, Mapping[str, str]], RecordSink]


def file_path(path: Path, index: int, rotating: bool) -> Path:
    """The ``index``-th file of a recording at ``path`` (``path`` itself when not rotating)."""
    if not rotating:
        return path
    return path.with_name(f"{path.stem}_{index}{path.suffix or '.mcap'}")


def split_files(path: Path) -> list[Path]:
    """The split files ``<stem>_<i><suffix>`` of a rotated recording at ``path`` that exist, in index order."""
    suffix = path.suffix or ".mcap"
    parts = [(int(q.stem[len(path.stem) + 1:]), q) for q in path.parent.glob(f"{path.stem}_*{suffix}")
             if q.stem[len(path.stem) + 1:].isdigit() and q.is_file()]
    return [q for _, q in sorted(parts)]


def set_aside_previous(path: Path, keep: int) -> list[Path]:
    """Before a recording starts at ``path``: the files a previous run left there are renamed to
    ``<stem>.prev-<UTC time of the newest one's modification>[_<i>]<suffix>``, so that a restart (systemd's
    Restart=) keeps the recording of the failure it restarts from instead of overwriting it. Of the previous
    runs set aside so, only the newest ``keep`` stay; older ones are deleted (a crash loop must not fill the
    disk). ``keep = 0``: the files at ``path`` are deleted (an overwrite; split files of a longer run do not
    linger) and runs set aside earlier are left alone. Returns the new paths. OSError propagates (the recorder
    then fails, the robot drives on)."""
    current = ([path] if path.is_file() else []) + split_files(path)  # (this run may rotate when that did not)
    if keep == 0:
        for f in current:
            f.unlink()
        return []
    suffix = path.suffix or ".mcap"
    moved: list[Path] = []
    if current:
        newest = max(f.stat().st_mtime for f in current)
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(newest)) + f"{newest % 1:.6f}"[1:] + "Z"
        tag, k = f"{path.stem}.prev-{stamp}", 1
        while any(f.name.startswith(tag + "_") or f.name == tag + suffix for f in path.parent.iterdir()):
            tag, k = f"{path.stem}.prev-{stamp}-{k}", k + 1  # (two restarts within one clock tick)
        for f in current:
            index = f.name[len(path.stem): -len(suffix)] if f != path else ""  # "_<i>" or ""
            new = path.with_name(f"{tag}{index}{suffix}")
            f.rename(new)
            moved.append(new)
    # previous runs: <stem>.prev-<stamp>[-k][_<i>]<suffix>, grouped by stamp; the newest `keep` stay
    prefix = f"{path.stem}.prev-"
    runs: dict[str, list[Path]] = {}
    for f in path.parent.iterdir():
        if f.name.startswith(prefix) and f.suffix == suffix and f.is_file():
            runs.setdefault(f.name[len(prefix): -len(suffix)].split("_")[0], []).append(f)
    for old in sorted(runs)[: max(len(runs) - keep, 0)]:
        for f in runs[old]:
            f.unlink()
    return moved


def _json(doc: Any) -> bytes:
    """Compact JSON; NaN/inf become null (the slow walk only runs when there is one)."""
    try:
        return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        return json.dumps(m._json_safe(doc), separators=(",", ":"), allow_nan=False).encode()


def _can_json(msg: Any, tx: bool) -> bytes:
    """One CAN frame as JSON (hdlrm.CanFrame), formatted directly: it is the most frequent record."""
    return (
        f'{{"timestamp":{float(msg.timestamp or 0.0)!r},"dir":"{"tx" if tx else "rx"}","id":{int(msg.arbitration_id)},'
        f'"extended":{"true" if msg.is_extended_id else "false"},"remote":{"true" if msg.is_remote_frame else "false"},'
        f'"dlc":{int(msg.dlc)},"data":"{bytes(msg.data).hex()}"}}'
    ).encode()


class Recorder:
    """Bounded queue + writer thread + rotation. ``clock_ns``: the clock of the times producers pass
    (``time.monotonic_ns`` on the robot, the simulation clock in sim); ``epoch_offset_ns`` is added to get
    MCAP log times (default: wall clock minus monotonic at start, so Foxglove shows the wall time)."""

    def __init__(
        self,
        path: str | Path,
        sink_factory: SinkFactory,
        *,
        max_bytes: int = 0,
        split_s: float = 0.0,
        queue_items: int = DEFAULT_QUEUE_ITEMS,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        epoch_offset_ns: int | None = None,
        namespace: str = "",
        metadata: Mapping[str, str] | None = None,
        keep_previous: int = 0,
    ):
        """``keep_previous``: what a previous run left at ``path`` is set aside first and that many previous
        runs are kept (:func:`set_aside_previous`; the runtime's ``[record] keep_previous``); 0: it is
        overwritten (the simulators' datasets, rewritten on a rerun)."""
        if keep_previous < 0:
            raise RecordingError("record keep_previous must be >= 0")
        if max_bytes < 0 or split_s < 0 or not math.isfinite(split_s):
            raise RecordingError("record max size and split period must be >= 0")
        if queue_items < 1:
            raise RecordingError("record queue must hold at least one item")
        self.path = Path(path)
        self._factory = sink_factory
        self.max_bytes = int(max_bytes)
        self.split_s = float(split_s)
        self.rotating = self.max_bytes > 0 or self.split_s > 0
        self.queue_items = queue_items
        self.clock_ns = clock_ns
        self.epoch_offset_ns = time.time_ns() - time.monotonic_ns() if epoch_offset_ns is None else epoch_offset_ns
        self.namespace = namespace
        self.metadata = dict(metadata or {})
        self.keep_previous = keep_previous
        self.set_aside: list[str] = []  # the previous run's files, as renamed before the first file opened
        self._q: deque[tuple[Any, ...]] = deque()
        self._wake = threading.Event()
        self._accepting = False
        self._closing = False
        self._thread: threading.Thread | None = None
        self._sink: RecordSink | None = None
        self._file_start_ns: int | None = None
        self._channels: dict[tuple[str, str], ChannelSpec] = {}
        self._cycle = 0
        self._loop: Any = None
        self.state = "created"
        self.error: str | None = None
        self.files: list[str] = []
        self.messages = 0
        self.dropped = 0
        self.bytes_closed = 0  # bytes of the files already closed

    # --- lifecycle ---------------------------------------------------------------------------------------
    def start(self) -> Recorder:
        """Start the writer thread; the first file is opened there (an error shows up in status)."""
        self._accepting = True
        self.state = "recording"
        self._thread = threading.Thread(target=self._run, name="hdlrm-recorder", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued, finish the file (summary, index) and stop. Idempotent."""
        self._accepting = False
        self._closing = True
        self._wake.set()
        if self._thread is None:  # never started: nothing was opened
            self.state = "closed" if self.state in ("created", "recording") else self.state
            return
        self._thread.join(timeout)
        if self._thread.is_alive():
            # still draining a backlog (slow disk): it finishes the file itself; if the process exits first,
            # the file reads up to its last complete chunk
            log.error("recorder did not finish within %.1f s; %d items still queued", timeout, len(self._q))

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- taps (producer side: never block, never raise) ----------------------------------------------------
    def _put(self, item: tuple[Any, ...]) -> None:
        if not self._accepting:
            return
        if len(self._q) >= self.queue_items:
            self.dropped += 1
            return
        self._q.append(item)

    def sample(self, topic: str, msg_cls: type[m.Message], payload: bytes, t_ns: int, outgoing: bool = False) -> None:
        """A ROS 2 message as CDR bytes on runtime topic ``topic`` (the transport's tap signature)."""
        self._put(("cdr", topic, msg_cls, payload, t_ns))

    def can_frame(self, msg: Any, tx: bool) -> None:
        """A python-can Message sent (tx) or received (the motor driver's tap signature)."""
        self._put(("can", msg, tx, self.clock_ns()))

    def cmd_vel(self, topic: str, v: float, omega: float, t: float, frame_id: str = "base_link") -> None:
        """A wheel command the runtime did not publish itself (sim): encoded to TwistStamped on the writer."""
        self._put(("cmd", topic, v, omega, t, frame_id))

    def json_record(self, channel: ChannelSpec, doc: Any, t_ns: int) -> None:
        """Any JSON document on a JSON channel (labels, episode outcomes); encoded on the writer thread."""
        self._put(("json", channel, doc, t_ns))

    def cycle(self, res: Any) -> None:
        """A :class:`CycleResult` (the loop's tap signature); the inputs it used come from the attached loop."""
        loop = self._loop
        q = getattr(loop.policy, "last_q", None) if res.action >= 0 else None
        if loop.use_wheel_odom:
            odom = loop.motors.wheel_odometry()
        else:
            odom = loop.odom
        images = {k: v[1] for k, v in loop.images.items()} if loop.images else None
        self._put(("cycle", res, q, odom, loop.goal, loop.estop_active, images, loop.motors.bus_ok))
        # The cycle is done: write now, in the idle time before the next scan, rather than compete with the
        # next cycle for the GIL (the writer is Python code; one busy Python thread slows the other).
        self._wake.set()

    def attach(self, loop: Any = None, motors: Any = None, transport: Any = None) -> Recorder:
        """Install the taps on a ControlLoop, a DiffDriveMotors and a ZenohTransport (any may be None)."""
        if loop is not None:
            self._loop = loop
            loop.cycle_tap = self.cycle
        if motors is not None:
            motors.frame_tap = self.can_frame
        if transport is not None:
            transport.tap = self.sample
        return self

    # --- status ----------------------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        sink = self._sink
        try:
            size = self.bytes_closed + (sink.size() if sink is not None else 0)
        except Exception:  # noqa: BLE001 - a broken sink reports what it can
            size = self.bytes_closed
        return {
            "state": self.state,
            "file": self.files[-1] if self.files else None,
            "files": len(self.files),
            "messages": self.messages,
            "bytes": size,
            "queued": len(self._q),
            "dropped": self.dropped,
            "error": self.error,
        }

    # --- writer thread ------------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self.set_aside = [str(f) for f in set_aside_previous(self.path, self.keep_previous)]
            if self.set_aside:
                log.info("recording: the previous run's files set aside as %s", ", ".join(self.set_aside))
            self._open_next()
            while True:
                if not self._q:
                    if self._closing:
                        break
                    self._wake.wait(WAKE_S)
                    self._wake.clear()
                    continue
                item = self._q.popleft()
                for ch, t_ns, data in self._encode(item):
                    self._write(ch, t_ns, data)
                # Really give the GIL back after every item: sleep(0) releases it, but this thread, still on
                # the CPU, usually takes it back before a waiting control thread wakes, which then waits out
                # sys.getswitchinterval() (5 ms). A short real sleep lets the control thread in at once.
                time.sleep(YIELD_S)
        except Exception as e:  # noqa: BLE001 - any sink error ends the recording, never the robot
            self._fail(e)
        else:
            self._close_sink()
            self.state = "closed"

    def _fail(self, e: BaseException) -> None:
        self.error = describe(e, 300)
        self.state = "failed"
        self._accepting = False
        self.dropped += len(self._q)
        self._q.clear()
        log.error("recording stopped: %s (the robot keeps running)", self.error)
        sink, self._sink = self._sink, None
        if sink is not None:
            try:
                sink.close()
            except Exception:  # noqa: BLE001 - the file is lost anyway
                pass

    def _open_next(self) -> None:
        p = file_path(self.path, len(self.files), self.rotating)
        meta = {
            "format": RECORDING_FORMAT,
            "epoch_offset_ns": str(self.epoch_offset_ns),
            "file_index": str(len(self.files)),
            **self.metadata,
        }
        self._sink = self._factory(p, meta)
        self._file_start_ns = None  # the first message's time: split_s counts from there
        self.files.append(str(p))

    def _close_sink(self) -> None:
        sink, self._sink = self._sink, None
        if sink is not None:
            sink.close()
            self.bytes_closed += sink.size()

    def _write(self, ch: ChannelSpec, t_ns: int, data: bytes) -> None:
        sink = self._sink
        assert sink is not None
        if self._file_start_ns is None:
            self._file_start_ns = t_ns
        start = self._file_start_ns
        full = bool(self.max_bytes) and sink.size() >= self.max_bytes
        old = bool(self.split_s) and (t_ns - start) >= self.split_s * 1e9
        if full or old:
            self._close_sink()
            self._open_next()
            self._file_start_ns = t_ns
            sink = self._sink
            assert sink is not None
        sink.write(ch, t_ns + self.epoch_offset_ns, data)
        self.messages += 1

    def _ros_channel(self, topic: str, msg_cls: type[m.Message]) -> ChannelSpec:
        key = (topic, msg_cls.ROS_TYPE)
        ch = self._channels.get(key)
        if ch is None:
            name = ros_topic(topic, self.namespace)
            try:
                ch = ros2_channel(name, msg_cls.ROS_TYPE, msg_cls.TYPE_HASH)
            except KeyError:  # a type without a definition here: keep the bytes, schema-less (MCAP schema 0)
                log.warning("recording %s (%s) without a message definition", name, msg_cls.ROS_TYPE)
                ch = ChannelSpec(name, "", "", b"", ENCODING_CDR, {"ros_type": msg_cls.ROS_TYPE})
            self._channels[key] = ch
        return ch

    def _encode(self, item: tuple[Any, ...]) -> list[tuple[ChannelSpec, int, bytes]]:
        kind = item[0]
        if kind == "cdr":
            _, topic, cls, payload, t_ns = item
            return [(self._ros_channel(topic, cls), t_ns, bytes(payload))]
        if kind == "cycle":
            return [self._decision(*item[1:])]
        if kind == "can":
            _, msg, tx, t_ns = item
            return [(CAN_CHANNEL, t_ns, _can_json(msg, tx))]
        if kind == "json":
            _, ch, doc, t_ns = item
            return [(ch, t_ns, _json(doc))]
        if kind == "cmd":
            _, topic, v, w, t, frame_id = item
            data = m.twist_stamped(v, w, t, frame_id).encode()
            return [(self._ros_channel(topic, m.TwistStamped), round(t * 1e9), data)]
        raise ValueError(f"unknown record kind {kind!r}")

    def _decision(
        self, res: Any, q: Any, odom: Any, goal: Any, estop: bool, images: Any, bus_ok: bool
    ) -> tuple[ChannelSpec, int, bytes]:
        doc = {
            "cycle": self._cycle,
            "t": res.t,
            "action": res.action,
            "q": None if q is None else [float(x) for x in q],
            "v_policy": res.v_policy,
            "omega_policy": res.omega_policy,
            "v": res.v,
            "omega": res.omega,
            "reasons": [str(getattr(r, "value", r)) for r in res.reasons],
            "latency_ms": res.latency_s * 1e3,
            "deadline_miss": bool(res.deadline_miss),
            "sent": bool(res.sent),
            "smoothed": bool(getattr(res, "smoothed", False)),
            "inputs": {
                "odom_t": None if odom is None else odom.t,
                "odom": None if odom is None else [odom.x, odom.y, odom.yaw, odom.v, odom.omega],
                "goal": None if goal is None else list(goal),
                "estop": bool(estop),
                "images_t": images or {},
                "bus_ok": bool(bus_ok),
            },
        }
        self._cycle += 1
        return DECISION_CHANNEL, round(res.t * 1e9), _json(doc)

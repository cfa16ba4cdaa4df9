"""One MCAP file per simulated episode: the runtime's recording (sensors as CDR, decisions, commands, CAN)
plus ground-truth labels per sensor frame and the episode's outcome. The dataset format of docs/recording.md.

Channels on top of the runtime recorder's (``/scan``, ``/odom``, ``/goal_pose``, camera images when the
policy has a camera, ``/cmd_vel``, ``/hdlrm/decision``, ``/hdlrm/can``):

* ``/hdlrm/label`` (JSON ``hdlrm.FrameLabel``): per sensor frame, the clearance to the nearest obstacle and
  pedestrian (robot surface to obstacle surface), ``collision`` and ``near_miss`` (clearance below
  :data:`NEAR_MISS_M`, the near-miss band of the training reward);
* ``/hdlrm/episode`` (JSON ``hdlrm.Episode``): once, at the end: the EpisodeRecord fields (success,
  collision, timeout, path, energy, ...) plus env type, seed and the number of dynamic objects.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.recording.recorder import Recorder
from hdlrm.runtime.recording.schemas import json_channel
from hdlrm.runtime.recording.setup import recorder_for
from hdlrm.runtime.ros2 import messages as m
from hdlrm.sim_bridge.task.reward import RewardConfig
from hdlrm.sim_bridge.worlds.scenario import Scenario

#: clearance (m) under which a frame is labelled a near miss: the training reward's near-miss band
NEAR_MISS_M = RewardConfig().near_miss_band
LABEL_TOPIC = "/hdlrm/label"
EPISODE_TOPIC = "/hdlrm/episode"

LABEL_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hdlrm.FrameLabel",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "simulation time of the sensor frame (s)"},
        "frame": {"type": "integer"},
        "clearance_m": {"type": ["number", "null"], "description": "robot surface to the nearest obstacle"},
        "ped_clearance_m": {"type": ["number", "null"], "description": "robot surface to the nearest pedestrian"},
        "collision": {"type": "boolean"},
        "near_miss": {"type": "boolean", "description": f"clearance below {NEAR_MISS_M} m, no collision"},
        "dynamic_objects": {"type": "integer"},
    },
    "required": ["t", "frame", "clearance_m", "collision", "near_miss"],
}
EPISODE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hdlrm.Episode",
    "type": "object",
    "properties": {
        "env_type": {"type": "string"},
        "seed": {"type": "integer"},
        "outcome": {"enum": ["success", "collision", "timeout"]},
        "dynamic_objects": {"type": "integer"},
        "record": {"type": "object", "description": "hdlrm.sim_bridge.task.metrics.EpisodeRecord fields"},
    },
    "required": ["env_type", "seed", "outcome", "record"],
}
LABEL_CHANNEL = json_channel(LABEL_TOPIC, LABEL_SCHEMA)
EPISODE_CHANNEL = json_channel(EPISODE_TOPIC, EPISODE_SCHEMA)


def episode_path(directory: str | Path, sc: Scenario) -> Path:
    return Path(directory) / f"{sc.env_type}_{sc.seed}.mcap"


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class EpisodeRecording:
    """The recording of one episode. ``clock_ns``: the clock of the log times (sim-in-the-loop: the simulation
    clock with ``epoch_offset_ns=0``; hdlrm-sim: the default monotonic clock, shown as wall time)."""

    def __init__(self, directory: str | Path, sc: Scenario, cfg: RuntimeConfig, policy: Any = None, *,
                 clock_ns: Callable[[], int] | None = None, epoch_offset_ns: int | None = None,
                 **recorder_kw: Any):
        self.sc = sc
        self.path = episode_path(directory, sc)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        rcfg = dataclasses.replace(cfg, record=dataclasses.replace(cfg.record, path=str(self.path)))
        self.cfg = rcfg
        self.dynamic_objects = len(sc.peds.positions)
        self.recorder: Recorder = recorder_for(
            rcfg, policy, clock_ns=clock_ns or time.monotonic_ns, epoch_offset_ns=epoch_offset_ns,
            extra_metadata={"env_type": sc.env_type, "seed": str(sc.seed),
                            "dynamic_objects": str(self.dynamic_objects),
                            "clock": "monotonic" if clock_ns is None else "simulation"},
            keep_previous=0,  # one file per scenario: a rerun of the dataset rewrites it
            **recorder_kw,
        )
        self.frames = 0
        self._loop: Any = None
        self._motors: Any = None
        self._transport: Any = None
        self._prev_cmd: Any = None

    def start(self, loop: Any = None, motors: Any = None, transport: Any = None) -> EpisodeRecording:
        """Tap the runtime loop and motors (sim-in-the-loop) or the sim's Zenoh transport (hdlrm-sim)."""
        self.recorder.attach(loop, motors, transport).start()
        self._loop, self._motors, self._transport = loop, motors, transport
        if loop is not None:  # no transport publishes the loop's commands in sim-in-the-loop: record them here
            self._prev_cmd = loop.publish_cmd_vel
            topic, frame_id = self.cfg.topics.cmd_vel, self.cfg.odometry.child_frame_id
            rec = self.recorder
            loop.publish_cmd_vel = lambda v, w, t: rec.cmd_vel(topic, v, w, t, frame_id)
        return self

    def sample(self, role: str, msg_cls: type[m.Message], payload: bytes, t: float) -> None:
        """An input handed to the loop (``role``: a TopicsConfig field, e.g. ``"scan"``)."""
        self.recorder.sample(getattr(self.cfg.topics, role), msg_cls, payload, round(t * 1e9))

    def label(self, t: float, clearance: float, ped_clearance: float, collision: bool) -> None:
        near = (not collision) and clearance < NEAR_MISS_M
        doc = {"t": t, "frame": self.frames, "clearance_m": _finite(clearance),
               "ped_clearance_m": _finite(ped_clearance), "collision": bool(collision), "near_miss": bool(near),
               "dynamic_objects": self.dynamic_objects}
        self.frames += 1
        self.recorder.json_record(LABEL_CHANNEL, doc, self.recorder.clock_ns())

    def finish(self, record: Any, t: float) -> dict[str, Any]:
        """Write the outcome, close the file, take the taps off the loop. Returns the recorder status."""
        outcome = "success" if record.success else "collision" if record.collision else "timeout"
        doc = {"env_type": self.sc.env_type, "seed": self.sc.seed, "outcome": outcome,
               "dynamic_objects": self.dynamic_objects, "record": json.loads(json.dumps(
                   record.to_dict() if hasattr(record, "to_dict") else dataclasses.asdict(record), default=str))}
        self.recorder.json_record(EPISODE_CHANNEL, doc, self.recorder.clock_ns())
        if self._transport is not None:
            self._transport.tap = None
        if self._loop is not None:
            self._loop.cycle_tap = None
            self._loop.publish_cmd_vel = self._prev_cmd
        if self._motors is not None:
            self._motors.frame_tap = None
        self.recorder.close()
        return dict(self.recorder.status())

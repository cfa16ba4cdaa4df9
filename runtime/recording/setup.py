"""Build the runtime's :class:`Recorder` from ``[record]`` of the runtime config."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from typing import Any

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.recording.recorder import Recorder, SinkFactory
from hdlrm.runtime.recording.schemas import ros_topic

#: runtime topic roles, as hdlrm-replay finds them again in the recording's metadata
TOPIC_ROLES = ("scan", "odom", "goal", "estop", "depth_image", "color_image", "cmd_vel", "status", "wheel_odom")


def recording_metadata(cfg: RuntimeConfig, policy: Any) -> dict[str, str]:
    """What a replay needs besides the messages: the config, the model and the topic of each role."""
    ns = cfg.zenoh.namespace
    policy = getattr(policy, "inner", policy)  # the model behind a wrapper (the safety shield)
    meta = getattr(policy, "meta", None)
    return {
        "config": json.dumps(dataclasses.asdict(cfg)),
        "model_name": str(getattr(meta, "model_name", "")),
        "model_version": str(getattr(meta, "model_version", "")),
        "model_sha256": str(getattr(policy, "weights_sha256", "")),
        "model_path": str(getattr(policy, "path", "")),
        "topics": json.dumps({r: ros_topic(getattr(cfg.topics, r), ns) for r in TOPIC_ROLES}),
    }


def recorder_for(
    cfg: RuntimeConfig,
    policy: Any,
    *,
    sink_factory: SinkFactory | None = None,
    clock_ns: Callable[[], int] = time.monotonic_ns,
    epoch_offset_ns: int | None = None,
    extra_metadata: dict[str, str] | None = None,
    keep_previous: int | None = None,
) -> Recorder:
    """A recorder for ``cfg.record`` (not started, no taps installed). Raises RecordingError without mcap.
    ``keep_previous``: previous runs kept at the path (:class:`Recorder`); None: ``[record] keep_previous`` (the
    robot); 0: overwrite (the simulators' per-episode dataset files, rewritten on a rerun)."""
    if sink_factory is None:
        from hdlrm.runtime.recording.mcap_file import mcap_sink_factory

        sink_factory = mcap_sink_factory()
    r = cfg.record
    return Recorder(
        r.path,
        sink_factory,
        max_bytes=int(r.max_mb * 1024 * 1024),
        split_s=r.split_s,
        queue_items=r.queue_items,
        clock_ns=clock_ns,
        epoch_offset_ns=epoch_offset_ns,
        namespace=cfg.zenoh.namespace,
        metadata={**recording_metadata(cfg, policy), **(extra_metadata or {})},
        keep_previous=r.keep_previous if keep_previous is None else keep_previous,
    )

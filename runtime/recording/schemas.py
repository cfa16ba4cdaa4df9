"""Channel layout of an HDLRM recording: topic names, schema names and the JSON schemas of the channels that
are not ROS 2 messages (decisions, CAN frames). The exact field meanings are in docs/recording.md.

Everything here is plain data (no mcap import), so the runtime can describe a channel without the writer.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from hdlrm.runtime.ros2.msg_definitions import definition

#: MCAP profile and encodings (the strings of mcap.well_known, repeated so the runtime needs no mcap import)
PROFILE = "ros2"
SCHEMA_ROS2 = "ros2msg"
SCHEMA_JSON = "jsonschema"
ENCODING_CDR = "cdr"
ENCODING_JSON = "json"

DECISION_TOPIC = "/hdlrm/decision"
CAN_TOPIC = "/hdlrm/can"
#: name of the MCAP metadata record with the recording's context (config, model, clock offset)
METADATA_NAME = "hdlrm.recording"
RECORDING_FORMAT = "hdlrm.recording/1"

DECISION_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hdlrm.Decision",
    "description": "One control cycle of the runtime: what the policy chose, what the safety filter let through.",
    "type": "object",
    "properties": {
        "cycle": {"type": "integer", "description": "cycle number since the recording started"},
        "t": {"type": "number", "description": "scan arrival on the loop clock (s); the cycle's time"},
        "action": {"type": "integer", "description": "argmax index of the Q-values; -1 = policy not consulted"},
        "q": {"type": ["array", "null"], "items": {"type": "number"}, "description": "Q-values, null if not run"},
        "v_policy": {"type": "number", "description": "linear velocity the policy chose (m/s)"},
        "omega_policy": {"type": "number", "description": "angular velocity the policy chose (rad/s)"},
        "v": {"type": "number", "description": "linear velocity commanded after the safety filter (m/s)"},
        "omega": {"type": "number", "description": "angular velocity commanded after the safety filter (rad/s)"},
        "reasons": {"type": "array", "items": {"type": "string"}, "description": "active stop reasons"},
        "latency_ms": {"type": ["number", "null"], "description": "scan arrival -> CAN send return (ms)"},
        "deadline_miss": {"type": "boolean"},
        "sent": {"type": "boolean", "description": "the wheel command reached the CAN bus"},
        "smoothed": {"type": "boolean",
                     "description": "the velocity smoother limited the command (acceleration; [smoother])"},
        "inputs": {
            "type": "object",
            "description": "which inputs the cycle used (replay feeds exactly these)",
            "properties": {
                "odom_t": {"type": ["number", "null"], "description": "arrival time of the odometry used"},
                "odom": {"type": ["array", "null"], "items": {"type": "number"},
                         "description": "[x, y, yaw, v, omega] the cycle saw"},
                "goal": {"type": ["array", "null"], "items": {"type": "number"}},
                "estop": {"type": "boolean"},
                "images_t": {"type": "object", "additionalProperties": {"type": "number"}},
                "bus_ok": {"type": "boolean"},
            },
        },
    },
    "required": ["cycle", "t", "action", "v_policy", "omega_policy", "v", "omega", "reasons"],
}

CAN_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hdlrm.CanFrame",
    "description": "One classic CAN frame, as sent or received by the runtime's ODrive driver. The same frame "
    "appears in the candump log (--can-log) with the same timestamp, id and data.",
    "type": "object",
    "properties": {
        "timestamp": {"type": "number", "description": "python-can timestamp (s since the epoch), as in candump"},
        "dir": {"enum": ["tx", "rx"]},
        "id": {"type": "integer", "description": "arbitration id"},
        "extended": {"type": "boolean"},
        "remote": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data": {"type": "string", "description": "payload bytes as lower-case hex"},
    },
    "required": ["timestamp", "dir", "id", "extended", "remote", "dlc", "data"],
}


@dataclass(frozen=True)
class ChannelSpec:
    """One channel: topic, its schema (name, encoding, text) and message encoding."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    metadata: dict[str, str] = field(default_factory=dict, hash=False, compare=False)


def ros2_channel(topic: str, ros_type: str, type_hash: str = "") -> ChannelSpec:
    """A CDR channel with the ``ros2msg`` definition of ``ros_type`` (rosbag2's layout)."""
    meta = {"topic_type_hash": type_hash} if type_hash else {}
    return ChannelSpec(topic, ros_type, SCHEMA_ROS2, definition(ros_type).encode(), ENCODING_CDR, meta)


def json_channel(topic: str, schema: Mapping[str, Any]) -> ChannelSpec:
    return ChannelSpec(topic, str(schema["title"]), SCHEMA_JSON, json.dumps(schema).encode(), ENCODING_JSON)


DECISION_CHANNEL = json_channel(DECISION_TOPIC, DECISION_SCHEMA)
CAN_CHANNEL = json_channel(CAN_TOPIC, CAN_SCHEMA)


def ros_topic(topic: str, namespace: str = "") -> str:
    """The ROS 2 topic name of a runtime topic: ``scan`` in namespace ``robot1`` -> ``/robot1/scan``."""
    parts = [p for p in (namespace.strip("/"), topic.strip("/")) if p]
    return "/" + "/".join(parts)

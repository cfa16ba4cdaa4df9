"""The ONNX policy metadata schema: the contract between training (writes) and the runtime (reads, checks).

A policy file is a plain ONNX model whose ``metadata_props`` hold one entry, key ``hdlrm``, whose value
is the JSON of :class:`PolicyMetadata`. The graph has inputs ``scan`` [N, history, beams] float32 and
``state`` [N, STATE_DIM] float32 (plus ``image`` [N, C, H, W] float32 when ``image`` is declared) and one
output ``q`` [N, len(actions)] float32. The runtime takes ``argmax(q)`` and looks the (v, omega) pair up in
``actions``.

This module is numpy/stdlib only: the runtime must not need onnx or torch to read it.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

from hdlrm.runtime.contract.errors import ModelError

SCHEMA_VERSION = 1
METADATA_KEY = "hdlrm"
INPUT_SCAN = "scan"
INPUT_STATE = "state"
INPUT_IMAGE = "image"
OUTPUT_Q = "q"

#: Order of the ``state`` vector (see :func:`hdlrm.runtime.contract.observation.build_state`).
STATE_FIELDS: tuple[str, ...] = ("goal_distance", "goal_sin", "goal_cos", "v", "omega")
STATE_DIM = len(STATE_FIELDS)
#: A model's control period must lie in this range (s): the runtime's timing (stale periods, feed rate,
#: Set_Input_Vel rate limit) is derived from it, so 1000 s or 1 ms is a corrupt or hostile model.
CONTROL_PERIOD_RANGE_S = (0.01, 1.0)


class MetadataError(ModelError, ValueError):
    """A policy's metadata is missing, malformed or inconsistent. The message is one line."""


@dataclass(frozen=True)
class ScanSpec:
    """How a LaserScan becomes the model's ``scan`` input.

    The full circle [angle_min, angle_max) is cut into ``beams`` equal bins; a bin takes the *minimum*
    valid range of the sensor beams that fall in it (the nearest obstacle is what matters for safety),
    clipped to [range_min, range_max], then normalised (``SCAN_NORMALISATIONS``). ``history`` frames, newest
    first, are stacked as channels, spaced by ``history_stride_s``.
    """

    beams: int = 180
    angle_min: float = -math.pi
    angle_max: float = math.pi
    range_min: float = 0.1
    range_max: float = 10.0
    history: int = 3
    history_stride_s: float = 0.1
    normalisation: str = "range_over_max"

    @property
    def bin_width(self) -> float:
        return (self.angle_max - self.angle_min) / self.beams

    def bin_centres(self) -> list[float]:
        w = self.bin_width
        return [self.angle_min + (i + 0.5) * w for i in range(self.beams)]


#: How clipped ranges r (m) become model inputs:
#: ``range_over_max``  r / range_max, in [range_min/range_max, 1];
#: ``log_range``       ln(r / range_min) / ln(range_max / range_min), in [0, 1] -- gives the first metre, where
#:                     collisions are decided, half of the input range instead of a tenth.
SCAN_NORMALISATIONS = ("range_over_max", "log_range")


@dataclass(frozen=True)
class StateSpec:
    """Scales of the ``state`` vector: [min(d, goal_distance_max)/goal_distance_max, sin, cos, v/v_max, w/w_max]."""

    goal_distance_max: float = 10.0
    v_max: float = 0.8
    omega_max: float = 1.5
    fields: tuple[str, ...] = STATE_FIELDS


@dataclass(frozen=True)
class ImageSpec:
    """Optional camera input: ``depth`` (1 channel, metres / depth_max) or ``rgbd`` (RGB/255 then depth)."""

    kind: str = "depth"
    height: int = 128
    width: int = 128
    depth_max: float = 10.0

    @property
    def channels(self) -> int:
        return {"depth": 1, "rgbd": 4}[self.kind]


#: What the state input's goal was in training (PolicyMetadata.goal_source).
GOAL_SOURCES = ("goal_direct", "plan", "map", "online", "mixed")
#: What the state input's goal *distance* was in training with sub-goals (PolicyMetadata.subgoal_distance):
#: "lookahead" = the straight distance to the sub-goal point; "path" = that distance plus the path's
#: cost-to-go from the sub-goal to the goal (hdlrm.runtime.guidance.subgoal.state_goal).
SUBGOAL_DISTANCES = ("lookahead", "path")


@dataclass(frozen=True)
class PolicyMetadata:
    actions: tuple[tuple[float, float], ...]
    scan: ScanSpec = field(default_factory=ScanSpec)
    state: StateSpec = field(default_factory=StateSpec)
    image: ImageSpec | None = None
    control_period_s: float = 0.1
    model_name: str = "hdlrm"
    model_version: str = "0"
    weights_sha256: str = ""
    schema_version: int = SCHEMA_VERSION
    #: Free-form provenance written by training (command, seed, git commit, wall time, ...).
    training: dict[str, Any] = field(default_factory=dict)
    #: Optional: the robot the model was trained for (RobotDescription.model_record(): footprint radius and
    #: speed/acceleration limits). Absent in models exported before it existed (the shipped policy.onnx);
    #: then it is left out of the JSON too, so such metadata reads and writes back unchanged.
    robot: dict[str, float] | None = None
    #: 1 = weights_sha256 only (legacy); 2 = model_sha256 also covers this metadata and every executable
    #: ModelProto field (hdlrm.runtime.contract.model_integrity). Left out of the JSON when 1 / empty, so
    #: legacy metadata reads and writes back unchanged.
    digest_version: int = 1
    model_sha256: str = ""
    #: Optional: the goal the state input's distance / bearing was computed to in training: "goal_direct"
    #: (the final goal; models exported before guidance existed, the shipped policy.onnx) or sub-goals from
    #: guidance ("map", "online", "plan", "mixed": docs/guidance.md). Left out of the JSON when goal_direct.
    goal_source: str = "goal_direct"
    #: Optional, with sub-goals: what the goal distance input meant in training (SUBGOAL_DISTANCES; the
    #: bearing is always the sub-goal's). Left out of the JSON when "lookahead" (every model before it).
    subgoal_distance: str = "lookahead"

    # --- serialisation -------------------------------------------------------------------------------
    def to_json(self) -> str:
        d = asdict(self)
        d["actions"] = [list(a) for a in self.actions]
        d["state"]["fields"] = list(self.state.fields)
        if self.robot is None:
            del d["robot"]
        if self.digest_version == 1:
            del d["digest_version"]
        if not self.model_sha256:
            del d["model_sha256"]
        if self.goal_source == "goal_direct":
            del d["goal_source"]
        if self.subgoal_distance == "lookahead":
            del d["subgoal_distance"]
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicyMetadata:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise MetadataError(f"metadata '{METADATA_KEY}' is not valid JSON ({e.msg} at char {e.pos})") from e
        if not isinstance(d, dict):
            raise MetadataError(f"metadata '{METADATA_KEY}' must be a JSON object")
        try:
            version = int(d.get("schema_version", -1))
            if version != SCHEMA_VERSION:
                raise MetadataError(f"metadata schema_version {version} is not supported (expected {SCHEMA_VERSION})")
            image = d.get("image")
            state = dict(d.get("state", {}))
            if "fields" in state:
                state["fields"] = tuple(state["fields"])
            meta = cls(
                actions=tuple((float(v), float(w)) for v, w in d["actions"]),
                scan=ScanSpec(**d.get("scan", {})),
                state=StateSpec(**state),
                image=ImageSpec(**image) if image else None,
                control_period_s=float(d.get("control_period_s", 0.1)),
                model_name=str(d.get("model_name", "hdlrm")),
                model_version=str(d.get("model_version", "0")),
                weights_sha256=str(d.get("weights_sha256", "")),
                schema_version=version,
                training=dict(d.get("training", {})),
                robot=_robot_record(d.get("robot")),
                digest_version=int(d.get("digest_version", 1)),
                model_sha256=str(d.get("model_sha256", "")),
                goal_source=str(d.get("goal_source", "goal_direct")),
                subgoal_distance=str(d.get("subgoal_distance", "lookahead")),
            )
        except MetadataError:
            raise
        except (KeyError, TypeError, ValueError) as e:
            raise MetadataError(f"metadata '{METADATA_KEY}' is malformed: {type(e).__name__}: {e}") from e
        meta.validate()
        return meta

    def validate(self) -> None:
        """Raise :class:`MetadataError` on any internal inconsistency."""
        if self.goal_source not in GOAL_SOURCES:
            raise MetadataError(f"metadata goal_source '{self.goal_source}' is not one of {', '.join(GOAL_SOURCES)}")
        if self.subgoal_distance not in SUBGOAL_DISTANCES:
            raise MetadataError(f"metadata subgoal_distance '{self.subgoal_distance}' is not one of "
                                f"{', '.join(SUBGOAL_DISTANCES)}")
        if not self.actions:
            raise MetadataError("metadata declares no actions")
        s = self.scan
        if s.beams < 8 or s.history < 1:
            raise MetadataError(f"scan spec needs beams >= 8 and history >= 1 (got {s.beams}, {s.history})")
        if not (0 < s.range_min < s.range_max) or not math.isfinite(s.range_max):
            raise MetadataError(f"scan range limits invalid: [{s.range_min}, {s.range_max}]")
        if not (0 < s.angle_max - s.angle_min <= 2 * math.pi + 1e-6):
            raise MetadataError(f"scan angular range invalid: [{s.angle_min}, {s.angle_max}]")
        if s.normalisation not in SCAN_NORMALISATIONS:
            raise MetadataError(f"unknown scan normalisation '{s.normalisation}'")
        if s.history_stride_s <= 0 or self.control_period_s <= 0:
            raise MetadataError("history_stride_s and control_period_s must be positive")
        if tuple(self.state.fields) != STATE_FIELDS:
            raise MetadataError(f"state fields {list(self.state.fields)} differ from {list(STATE_FIELDS)}")
        if min(self.state.goal_distance_max, self.state.v_max, self.state.omega_max) <= 0:
            raise MetadataError("state scales must be positive")
        for v, w in self.actions:
            if not (math.isfinite(v) and math.isfinite(w)):
                raise MetadataError(f"action ({v}, {w}) is not finite")
        if self.image is not None and self.image.kind not in ("depth", "rgbd"):
            raise MetadataError(f"unknown image kind '{self.image.kind}'")
        if self.weights_sha256 and len(self.weights_sha256) != 64:
            raise MetadataError("weights_sha256 must be 64 hex characters")
        if not CONTROL_PERIOD_RANGE_S[0] <= self.control_period_s <= CONTROL_PERIOD_RANGE_S[1]:
            lo, hi = CONTROL_PERIOD_RANGE_S
            raise MetadataError(f"control_period_s {self.control_period_s:g} outside [{lo:g}, {hi:g}] s")
        if self.digest_version not in (1, 2):
            raise MetadataError(f"digest_version {self.digest_version} is not supported (1 or 2)")
        if self.model_sha256 and len(self.model_sha256) != 64:
            raise MetadataError("model_sha256 must be 64 hex characters")

        if self.robot is not None:
            _robot_record(self.robot)

    # --- expected graph signature --------------------------------------------------------------------
    def expected_inputs(self) -> dict[str, tuple[int, ...]]:
        """Input name -> shape without the batch dimension."""
        shapes: dict[str, tuple[int, ...]] = {
            INPUT_SCAN: (self.scan.history, self.scan.beams),
            INPUT_STATE: (STATE_DIM,),
        }
        if self.image is not None:
            shapes[INPUT_IMAGE] = (self.image.channels, self.image.height, self.image.width)
        return shapes


def _robot_record(value: Any) -> dict[str, float] | None:
    """The optional ``robot`` record: None, or a table of finite numbers (footprint_radius_m required)."""
    if value is None:
        return None
    if not isinstance(value, dict) or "footprint_radius_m" not in value:
        raise MetadataError("metadata 'robot' must be an object with footprint_radius_m")
    out: dict[str, float] = {}
    for k, v in value.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise MetadataError(f"metadata robot.{k} must be a positive number, got {v!r}")
        out[str(k)] = float(v)
    return out


# --- weights digest: sha256 of the serialized GraphProto, found by walking the protobuf wire format ----
# ModelProto.graph is field 7 (length-delimited); metadata_props is field 14 and lies outside it, so
# writing metadata never changes the digest. Needs no onnx/protobuf package.

_GRAPH_FIELD = 7


def _read_varint(buf: bytes, pos: int, error: type[ModelError]) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise error("model file is truncated (varint runs past the end)")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise error("model file is corrupt (varint too long)")


def top_level_fields(buf: bytes, error: type[ModelError] = MetadataError) -> Iterator[tuple[int, int, int, int, int]]:
    """(field number, wire type, start (key included), payload start, end) of every top-level protobuf field,
    in file order. The one protobuf walker of the model digests (here and in model_integrity); ``error``:
    the one-line error a malformed file raises."""
    pos = 0
    while pos < len(buf):
        start = pos
        key, pos = _read_varint(buf, pos, error)
        fnum, wtype = key >> 3, key & 7
        body = pos
        if wtype == 0:
            _, pos = _read_varint(buf, pos, error)
        elif wtype == 1:
            pos += 8
        elif wtype == 5:
            pos += 4
        elif wtype == 2:
            n, pos = _read_varint(buf, pos, error)
            body = pos
            pos += n
        else:
            raise error(f"model file is not an ONNX protobuf (wire type {wtype})")
        if pos > len(buf):
            raise error("model file is truncated")
        yield fnum, wtype, start, body, pos


def graph_bytes(model_bytes: bytes) -> bytes:
    """Return the raw bytes of ModelProto field 7 (the graph)."""
    found: bytes | None = None
    for fnum, wtype, _, body, end in top_level_fields(model_bytes):
        if fnum == _GRAPH_FIELD and wtype == 2:
            found = model_bytes[body:end]
    if found is None:
        raise MetadataError("model file has no graph")
    return found


def weights_sha256(model_bytes: bytes) -> str:
    return hashlib.sha256(graph_bytes(model_bytes)).hexdigest()

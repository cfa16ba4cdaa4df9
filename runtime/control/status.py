"""The status document on ``hdlrm/status``: its keys, the lifecycle states it reports, latency statistics.

``ControlLoop.status`` fills the document; its keys are defined here once (:class:`StatusKey`), so the loop,
the node (which adds ``recording``) and readers of the JSON use the same names. Both enums are ``str``: the
JSON is unchanged (``"state": "driving"``) and the members compare equal to those strings.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np


class Lifecycle(StrEnum):
    """The loop's lifecycle (``ControlLoop.state``) and, while running, what the status reports it doing."""

    CREATED = "created"  # built, motors not armed
    RUNNING = "running"  # started (status shows WAITING / STOPPED / DRIVING instead)
    SHUTDOWN = "shutdown"  # zero commanded, axes idle; terminal
    # reported while RUNNING:
    WAITING = "waiting"  # no scan cycle yet
    STOPPED = "stopped"  # the last cycle had stop reasons
    DRIVING = "driving"  # the last cycle commanded the policy's action


class StatusKey(StrEnum):
    """Top-level keys of the status document, in the order the loop writes them."""

    STATE = "state"
    STOP_REASONS = "stop_reasons"
    MODEL = "model"
    LAST_ACTION = "last_action"
    LATENCY = "latency"
    SCANS = "scans"
    SCAN_AGE_S = "scan_age_s"
    ODOM_AGE_S = "odom_age_s"
    GOAL = "goal"
    GOAL_REACHED = "goal_reached"
    ESTOP = "estop"
    ESTOP_UNREADABLE = "estop_unreadable"
    REJECTED = "rejected"
    REJECTED_BY_KIND = "rejected_by_kind"
    LAST_REJECTION = "last_rejection"
    INVALID_BEAMS = "invalid_beams"
    INVALID_BEAMS_TOTAL = "invalid_beams_total"
    INVALID_BINS = "invalid_bins"
    STALLS = "stalls"
    SAFETY_STOPS = "safety_stops"
    SHIELD_OVERRIDES = "shield_overrides"
    SHIELD = "shield"
    SMOOTHER = "smoother"
    LAST_SAFETY_STOP = "last_safety_stop"
    CAN = "can"
    # added by the node (runtime/node.py) when it publishes
    STAMP = "stamp"
    UPTIME_S = "uptime_s"
    WIRE_MISMATCHES = "wire_mismatches"
    LAST_WIRE_MISMATCH = "last_wire_mismatch"
    ESTOP_LATCHED_BY = "estop_latched_by"
    ESTOP_HELD_BY = "estop_held_by"
    HANDLER_ERRORS = "handler_errors"
    SCANS_SUPERSEDED = "scans_superseded"
    RECORDING = "recording"  # only while recording
    GUIDANCE = "guidance"  # only with [guidance] on


#: What each field means: the one description docs/wire-format.md is generated from
#: (``python -m hdlrm.runtime.control.status``; tests/runtime/test_status_doc.py keeps the two equal).
FIELD_MEANINGS: dict[StatusKey, str] = {
    StatusKey.STATE: "`waiting` (no scan cycle yet), `driving` (the policy's command was sent), `stopped` "
    "(a safety rule holds the robot: see `stop_reasons`), `created` / `shutdown` outside the running life",
    StatusKey.STOP_REASONS: "the reasons holding the robot now, sorted (empty while driving)",
    StatusKey.MODEL: "`name`, `version`, `sha256` (integrity digest) and `control_period_s` of the loaded policy",
    StatusKey.LAST_ACTION: "last cycle: `index` into the action table (-1 = policy not consulted), `v_policy` / "
    "`omega_policy` as chosen, `v` / `omega` after safety, `age_s`; `null` before the first cycle",
    StatusKey.LATENCY: "scan arrival -> CAN send: `cycles`, `p50_ms` / `p99_ms` over the last 1024 cycles, "
    "`max_ms`, `budget_ms`, `deadline_misses`, `consecutive_misses`",
    StatusKey.SCANS: "scan cycles run since start",
    StatusKey.SCAN_AGE_S: "age of the newest accepted scan (`null` = none yet)",
    StatusKey.ODOM_AGE_S: "age of the newest odometry (`null` = none yet)",
    StatusKey.GOAL: "current goal `[x, y]` in the odom frame, or `null`",
    StatusKey.GOAL_REACHED: "whether the current goal has been reached",
    StatusKey.ESTOP: "whether an estop is latched",
    StatusKey.ESTOP_UNREADABLE: "`count` of samples on the estop topic that could not be read (do not decode as "
    "std_msgs/Bool, or over `inputs.max_estop_bytes`), each of which engaged the estop; `last`: why the latest "
    "one could not be read, or `null`",
    StatusKey.REJECTED: "dropped samples per topic; transport-level drops appear as `<topic>_decode`, "
    "`<topic>_wire` (rmw_zenoh type / hash / attachment) and `<topic>_oversize` (over the payload cap)",
    StatusKey.REJECTED_BY_KIND: "dropped samples per `<topic>/<reason>`: `decode`, `layout` (scan), "
    "`non_finite`, `quaternion`, `frame`, `distance` (goal), `authority` (estop release)",
    StatusKey.LAST_REJECTION: "the last rejection: topic, reason, age",
    StatusKey.INVALID_BEAMS: "beams of the last scan invalid per REP 117 (NaN, or finite outside "
    "[range_min, range_max]; +inf / -inf are valid readings)",
    StatusKey.INVALID_BEAMS_TOTAL: "invalid beams since start",
    StatusKey.INVALID_BINS: "model bins of the last scan with no valid beam (filled, see Input validation)",
    StatusKey.STALLS: "gaps longer than the stale period in which the loop itself did not run",
    StatusKey.SAFETY_STOPS: "per stop reason, how many times it started a stop",
    StatusKey.SHIELD_OVERRIDES: "cycles in which the safety shield replaced the policy's choice",
    StatusKey.SHIELD: "`enabled` and the shield's counters (docs/shield.md)",
    StatusKey.SMOOTHER: "velocity smoother ([smoother]): `enabled`, the acceleration limits in force, "
    "`limit_deceleration`, `limited` (whether it changed the last cycle's command), `limited_cycles` (since "
    "start), `bypassed_stops` (stops that found it moving and went to zero at once)",
    StatusKey.LAST_SAFETY_STOP: "the last stop's `reason` and `age_s`, or `null`",
    StatusKey.CAN: "motor driver health: bus state, errors, reopens, per-wheel heartbeat age, axis state and "
    "error, the hardware watchdog's configuration",
    StatusKey.STAMP: "wall-clock time of this document (s since the epoch)",
    StatusKey.UPTIME_S: "seconds since the runtime opened its session",
    StatusKey.WIRE_MISMATCHES: "rmw_zenoh style, per topic: samples refused before decoding",
    StatusKey.LAST_WIRE_MISMATCH: "the last such refusal's reason, or `null`",
    StatusKey.ESTOP_LATCHED_BY: "while latched: the source that latched it (`gid:<hex>` / `zid:<hex>`, `null` = "
    "unidentified); docs/security.md",
    StatusKey.ESTOP_HELD_BY: "while latched: every source holding it",
    StatusKey.HANDLER_ERRORS: "exceptions caught in Zenoh callbacks (each is logged)",
    StatusKey.SCANS_SUPERSEDED: "scans that arrived while a cycle ran: skipped, never queued",
    StatusKey.RECORDING: "only while recording: file, bytes, queued / dropped items, errors (docs/recording.md)",
    StatusKey.GUIDANCE: "only with guidance: source in use, goal source of the model, path age, replans "
    "(docs/guidance.md)",
}
#: Keys the document carries only in some configurations.
OPTIONAL_KEYS = frozenset({StatusKey.RECORDING, StatusKey.GUIDANCE})


def fields_markdown() -> str:
    """The status fields table of docs/wire-format.md."""
    from hdlrm.runtime.ros2.messages import STATUS_SCHEMA

    rows = [f"Schema `{STATUS_SCHEMA}`; `schema` is the first key of every document.", "",
            "| Field | Meaning |", "|---|---|"]
    rows += [f"| `{k.value}` | {FIELD_MEANINGS[k]} |" for k in StatusKey]
    return "\n".join(rows) + "\n"


class LatencyStats:
    """Scan-arrival -> CAN-send latencies: a ring of the most recent ``window`` cycles for p50/p99,
    plus lifetime count, max and deadline misses (consecutive and total)."""

    def __init__(self, budget_s: float, window: int = 1024):
        self.budget_s = budget_s
        self._ring = np.zeros(window, dtype=np.float64)
        self.count = 0  # lifetime cycles; also the ring's write position
        self.max_s = 0.0
        self.misses = 0
        self.consecutive_misses = 0

    def add(self, latency_s: float) -> bool:
        """Record one cycle; returns True if it missed the budget."""
        self._ring[self.count % len(self._ring)] = latency_s
        self.count += 1
        self.max_s = max(self.max_s, latency_s)
        miss = latency_s > self.budget_s
        if miss:
            self.misses += 1
            self.consecutive_misses += 1
        else:
            self.consecutive_misses = 0
        return miss

    def recent(self) -> np.ndarray:
        return self._ring[: min(self.count, len(self._ring))]

    def summary(self) -> dict[str, float | int | None]:
        r = self.recent()
        p50, p99 = (np.percentile(r, [50, 99]) * 1e3).tolist() if len(r) else (None, None)
        return {
            "cycles": self.count,
            "p50_ms": None if p50 is None else round(p50, 4),
            "p99_ms": None if p99 is None else round(p99, 4),
            "max_ms": round(self.max_s * 1e3, 4),
            "budget_ms": round(self.budget_s * 1e3, 3),
            "deadline_misses": self.misses,
            "consecutive_misses": self.consecutive_misses,
        }


if __name__ == "__main__":
    print(fields_markdown(), end="")

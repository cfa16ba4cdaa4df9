"""``hdlrm-replay``: feed a recording's inputs through the real :class:`ControlLoop` again, on a simulated clock.

Each recorded decision names the inputs its cycle used (the arrival time of the odometry sample, the goal,
the estop state, the image samples, the bus state), so the replay does not have to guess how the zenoh
threads and the scan thread interleaved on the robot: before re-running cycle *k* it hands the loop exactly
those recorded samples (raw CDR, through the same decode path) at their recorded arrival times, then the
scan of cycle *k*. The loop's clock is the recorded arrival time; its latency clock returns the recorded
cycle latency, so deadline stops happen where they happened. Motors are a fake driver whose bus state and
axis faults follow the recording. Watchdog ticks between cycles are not replayed: they never change what a
cycle decides.

* Same model (weights sha256 equal to the recorded one): every decision must come out identical (action,
  velocities, stop reasons). The report gives the agreement, the first divergence and the latencies.
* Another model (``--model other.onnx``): an open-loop A/B comparison on the same inputs: how often and where
  the two differ, and which safety stops each would have made. Open loop: the robot moved as the recorded
  model drove it, so the other model's later inputs are not what it would have seen.

Exit codes: 0 done (and, with the same model, 100 % agreement); 1 same model but a decision differs;
2 bad input (no such file, no decisions in it, model missing or unusable).
"""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import json
import math
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdlrm.runtime.cli_common import add_common_arguments, check_output_path, configure_logging, write_json
from hdlrm.runtime.config import RuntimeConfig, config_from_dict
from hdlrm.runtime.contract.errors import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK, HdlrmError, one_line
from hdlrm.runtime.control.loop import ControlLoop, CycleResult
from hdlrm.runtime.drivers.base import MotorDriver, WheelOdometry
from hdlrm.runtime.recording.recorder import RecordingError
from hdlrm.runtime.recording.schemas import DECISION_TOPIC
from hdlrm.runtime.ros2 import messages as m

#: velocities that differ by less than this are the same command (they are copied from one action table)
VEL_TOL = 1e-9


class ReplayMotors(MotorDriver):
    """The loop's motor side during a replay: accepts every command, reports the recorded bus state."""

    def __init__(self) -> None:
        self.bus_ok = True
        #: whether the recorded cycle's command went out (a cycle that sent nothing restarts the smoother)
        self.sends = True
        self.fault: str | None = None
        self.odom: WheelOdometry | None = None  # the recorded wheel odometry of the current cycle
        self.commands = 0

    def start(self) -> bool:
        return True

    def arm(self) -> bool:
        return True

    def close(self) -> None:
        pass

    def command(self, v: float, omega: float) -> bool:
        self.commands += 1
        return self.bus_ok and self.sends

    def feed(self) -> None:
        pass

    def estop(self) -> bool:
        return True

    def hold(self, on: bool) -> bool:
        return True

    def clear_estop(self) -> bool:
        return True

    def idle(self) -> bool:
        return True

    def axis_fault(self) -> str | None:
        return self.fault

    def health(self) -> dict[str, Any]:
        return {"replay": True}

    def wheel_odometry(self) -> WheelOdometry | None:
        return self.odom


class _Samples:
    """Recorded samples of one topic by arrival time (ns on the recording's loop clock)."""

    def __init__(self) -> None:
        self.t_ns: list[int] = []
        self.data: list[bytes] = []

    def add(self, t_ns: int, data: bytes) -> None:
        self.t_ns.append(t_ns)
        self.data.append(data)

    def sort(self) -> None:
        order = sorted(range(len(self.t_ns)), key=self.t_ns.__getitem__)
        self.t_ns = [self.t_ns[i] for i in order]
        self.data = [self.data[i] for i in order]

    def at(self, t_s: float, tol_ns: int = 1000) -> bytes | None:
        """The sample that arrived at ``t_s`` (within ``tol_ns``: float seconds vs integer ns)."""
        want = round(t_s * 1e9)
        i = bisect.bisect_left(self.t_ns, want - tol_ns)
        if i < len(self.t_ns) and abs(self.t_ns[i] - want) <= tol_ns:
            return self.data[i]
        return None

    def latest_matching(self, t_s: float, pred: Any) -> tuple[float, bytes] | None:
        """The newest sample at or before ``t_s`` for which ``pred(data)`` holds."""
        i = bisect.bisect_right(self.t_ns, round(t_s * 1e9) + 1000)
        for j in range(i - 1, -1, -1):
            if pred(self.data[j]):
                return self.t_ns[j] / 1e9, self.data[j]
        return None


@dataclass
class Recording:
    """The parts of a recording a replay needs."""

    files: list[str]
    truncated: list[str]
    metadata: dict[str, str]
    decisions: list[dict[str, Any]]
    samples: dict[str, _Samples] = field(default_factory=dict)  # by ROS topic

    def topic(self, role: str) -> str:
        return str(json.loads(self.metadata.get("topics", "{}")).get(role, ""))


def load_recording(paths: Sequence[str | Path]) -> Recording:
    """Read one recording (its split files too). Raises RecordingError if there is nothing to replay."""
    from hdlrm.runtime.recording.mcap_file import read_recording

    try:
        files = list(read_recording(paths))
    except (FileNotFoundError, OSError) as e:
        raise RecordingError(one_line(e)) from None
    if not files:
        raise RecordingError("no recording files given")
    rec = Recording([f.path for f in files], [f.path for f in files if f.truncated], files[0].metadata, [])
    offset = int(rec.metadata.get("epoch_offset_ns", "0"))
    for f in files:
        for msg in f.messages:
            if msg.topic == DECISION_TOPIC:
                rec.decisions.append(msg.json())
            elif msg.message_encoding == "cdr":
                rec.samples.setdefault(msg.topic, _Samples()).add(msg.log_time_ns - offset, msg.data)
    for s in rec.samples.values():
        s.sort()
    rec.decisions.sort(key=lambda d: (d["t"], d["cycle"]))
    if not rec.decisions:
        raise RecordingError(f"{rec.files[0]}: no decisions on {DECISION_TOPIC} (not an hdlrm-runtime recording?)")
    return rec


def estop_engages(payload: bytes) -> bool:
    """What a recorded estop payload did to the robot: True = engaged (a ``true``, or a payload that does not
    decode, which engages too), False = a ``false`` (a release, if exact and allowed)."""
    try:
        return bool(m.Bool.decode(payload).data)
    except m.MessageDecodeError:
        return True


def replay_config(metadata: dict[str, str]) -> RuntimeConfig:
    """The recorded runtime config, minus what belongs to the robot (files, devices)."""
    try:
        d = json.loads(metadata["config"])
    except (KeyError, json.JSONDecodeError):
        raise RecordingError("recording has no runtime config in its metadata") from None
    d.get("zenoh", {})["config_file"] = ""
    d.get("can", {})["log_file"] = ""
    d.get("record", {})["path"] = ""
    # a recording from before the velocity smoother existed was made without one: replay it so
    d.setdefault("smoother", {"enabled": False})
    try:
        return config_from_dict(_known(d, dataclasses.asdict(RuntimeConfig())))
    except HdlrmError as e:
        raise RecordingError(f"recorded config does not load here: {one_line(e)}") from None


def _known(d: dict[str, Any], template: dict[str, Any]) -> dict[str, Any]:
    """``d`` without the keys this version's config does not have (a recording from an older or newer
    runtime); a key that only this version has keeps its default."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if k not in template:
            continue
        out[k] = _known(v, template[k]) if isinstance(v, dict) and isinstance(template[k], dict) else v
    return out


def _pct(a: list[float]) -> dict[str, float | None]:
    if not a:
        return {"p50": None, "p99": None, "max": None}
    x = np.asarray(a, dtype=np.float64)
    p50, p99 = np.percentile(x, [50, 99])
    return {"p50": round(float(p50), 4), "p99": round(float(p99), 4), "max": round(float(x.max()), 4)}


def _reason(r: Any) -> str:
    """A stop reason as its status string (StopReason members and plain strings alike)."""
    return str(getattr(r, "value", r))


def _summary(d: dict[str, Any] | CycleResult) -> dict[str, Any]:
    if isinstance(d, CycleResult):
        return {"action": d.action, "v": d.v, "omega": d.omega, "reasons": sorted(_reason(r) for r in d.reasons)}
    return {"action": d["action"], "v": d["v"], "omega": d["omega"], "reasons": sorted(d["reasons"])}


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return bool(a["action"] == b["action"] and abs(a["v"] - b["v"]) <= VEL_TOL
                and abs(a["omega"] - b["omega"]) <= VEL_TOL and a["reasons"] == b["reasons"])


class Replayer:
    """One replay of ``rec`` through ``policy``."""

    def __init__(self, rec: Recording, policy: Any, cfg: RuntimeConfig | None = None, *, keep: bool = False):
        self.rec = rec
        #: with ``keep``: (recorded decision, replayed CycleResult) of every compared cycle, for offline evaluations
        self.keep = keep
        self.results: list[tuple[dict[str, Any], CycleResult]] = []
        self.policy = policy
        self.cfg = cfg or replay_config(rec.metadata)
        self.cfg.odometry.publish_wheel_odom = False
        self.motors = ReplayMotors()
        self._t = 0.0
        self._lat = 0.0
        self.loop = ControlLoop(policy, self.cfg, self.motors, clock=lambda: self._t, perf_clock=lambda: self._lat)
        self.missing: Counter[str] = Counter()

    def _topic(self, role: str) -> _Samples:
        return self.rec.samples.get(self.rec.topic(role), _Samples())

    def _inputs(self, d: dict[str, Any]) -> None:
        """Put the loop into the input state cycle ``d`` saw on the robot."""
        loop, inp, t = self.loop, d.get("inputs", {}), float(d["t"])
        if self.cfg.odometry.source == "wheels":
            o = inp.get("odom")
            if o is None:
                self.motors.odom = None
            else:
                x, y, yaw, v, w = (float(c) for c in o[:5])
                self.motors.odom = WheelOdometry(x, y, yaw, v, w, float(inp["odom_t"]))
        elif inp.get("odom_t") is not None and (loop.odom is None or loop.odom.t != inp["odom_t"]):
            data = self._topic("odom").at(inp["odom_t"])
            if data is None:
                self.missing["odom"] += 1
            else:
                loop.on_odom(data, float(inp["odom_t"]))
        goal = inp.get("goal")
        if goal is None and loop.goal is not None:
            loop.clear_goal()
        elif goal is not None and loop.goal != tuple(goal):
            want = (float(goal[0]), float(goal[1]))

            def is_goal(b: bytes) -> bool:
                p = m.PoseStamped.decode(b).pose.position
                return (p.x, p.y) == want

            found = self._topic("goal").latest_matching(t, is_goal)
            if found is None:
                self.missing["goal"] += 1
                header = m.Header(frame_id=loop.cfg.odometry.frame_id)  # goals are checked for the odom frame
                loop.on_goal(m.PoseStamped(header, m.Pose(m.Point(want[0], want[1], 0.0))), t)
            else:
                loop.on_goal(found[1], found[0])
        estop = bool(inp.get("estop", False))
        if estop != loop.estop_active:
            found = self._topic("estop").latest_matching(t, lambda b: estop_engages(b) == estop)
            if found is None:
                self.missing["estop"] += 1
                loop.on_estop(m.Bool(estop), t)
            else:
                loop.on_estop(found[1], found[0])
            if loop.estop_active != estop:  # e.g. a release the estop authority refuses without its source
                if estop:
                    loop.engage_estop(t)
                else:
                    loop.release_estop(t)
        for kind, it in (inp.get("images_t") or {}).items():
            have = loop.images.get(kind)
            if have is None or have[1] != it:
                data = self._topic("depth_image" if kind == "depth" else "color_image").at(it)
                if data is None:
                    self.missing[f"{kind}_image"] += 1
                else:
                    loop.on_image(data, kind, float(it))
        self.motors.bus_ok = bool(inp.get("bus_ok", True))
        self.motors.sends = bool(d.get("sent", True))
        self.motors.fault = "axis error (recorded)" if "axis_error" in d["reasons"] else None

    def run(self) -> dict[str, Any]:
        rec, loop = self.rec, self.loop
        first_t = float(rec.decisions[0]["t"])
        self._t = first_t
        loop.start(first_t)
        scans = self._topic("scan")
        agree = action_diff = cmd_diff = skipped = 0
        first_div: dict[str, Any] | None = None
        divergences: list[dict[str, Any]] = []
        stops_rec: Counter[str] = Counter()
        stops_rep: Counter[str] = Counter()
        only_rec: Counter[str] = Counter()
        only_rep: Counter[str] = Counter()
        lat_rec: list[float] = []
        lat_rep: list[float] = []
        compared = 0
        for d in rec.decisions:
            t = float(d["t"])
            data = scans.at(t)
            if data is None:
                skipped += 1  # its scan was in a chunk lost at a cut, or the decision is from a stop
                continue
            self._inputs(d)
            self._t = t
            lat = d.get("latency_ms")
            self._lat = lat / 1e3 if isinstance(lat, (int, float)) and math.isfinite(lat) else 0.0
            w0 = time.perf_counter()
            res = loop.on_scan(data, t, perf_arrival=0.0)
            lat_rep.append((time.perf_counter() - w0) * 1e3)
            if isinstance(lat, (int, float)) and math.isfinite(lat):
                lat_rec.append(float(lat))
            a, b = _summary(d), _summary(res)
            compared += 1
            if self.keep:
                self.results.append((d, res))
            stops_rec.update(a["reasons"])
            stops_rep.update(b["reasons"])
            only_rec.update(set(a["reasons"]) - set(b["reasons"]))
            only_rep.update(set(b["reasons"]) - set(a["reasons"]))
            if _same(a, b):
                agree += 1
                continue
            action_diff += a["action"] != b["action"]
            cmd_diff += abs(a["v"] - b["v"]) > VEL_TOL or abs(a["omega"] - b["omega"]) > VEL_TOL
            div = {"cycle": d["cycle"], "t": t, "recorded": a, "replayed": b}
            if first_div is None:
                first_div = div
            if len(divergences) < 20:
                divergences.append(div)
        recorded_sha = rec.metadata.get("model_sha256", "")
        replay_sha = str(getattr(self.policy, "weights_sha256", ""))
        return {
            "files": rec.files,
            "truncated_files": rec.truncated,
            "model": {"recorded": rec.metadata.get("model_name", ""), "recorded_sha256": recorded_sha,
                      "replayed": getattr(self.policy.meta, "model_name", ""), "replayed_sha256": replay_sha,
                      "same": bool(recorded_sha) and recorded_sha == replay_sha},
            "decisions": len(rec.decisions),
            "compared": compared,
            "skipped_no_scan": skipped,
            "agree": agree,
            "agreement": agree / compared if compared else None,
            "action_differs": action_diff,
            "command_differs": cmd_diff,
            "first_divergence": first_div,
            "divergences": divergences,
            "stops": {"recorded": dict(stops_rec), "replayed": dict(stops_rep),
                      "only_recorded": dict(only_rec), "only_replayed": dict(only_rep)},
            "latency_ms": {"recorded_cycle": _pct(lat_rec), "replay_cycle_wall": _pct(lat_rep)},
            "inputs_not_found": dict(self.missing),
        }


def replay(paths: Sequence[str | Path], model: str | Path | None = None) -> dict[str, Any]:
    """Replay a recording through ``model`` (default: the recorded model's file). Returns the report."""
    from hdlrm.runtime.policies.onnx_q import OnnxPolicy

    rec = load_recording(paths)
    if model is not None and not Path(model).is_file():  # was "recorded model 'X' is not here: pass --model"
        what = "is a directory" if Path(model).is_dir() else "not found"
        raise RecordingError(f"--model {model} {what} (hdlrm-replay replays through an .onnx model file)")
    path = model or rec.metadata.get("model_path", "")
    if not path or not Path(path).is_file():
        raise RecordingError(f"recorded model '{path}' is not here: pass --model")
    return Replayer(rec, OnnxPolicy(path)).run()


def format_report(r: dict[str, Any]) -> str:
    mdl = r["model"]
    mode = "same model" if mdl["same"] else f"A/B: recorded {mdl['recorded']} vs {mdl['replayed']}"
    agreement = r["agreement"]
    lines = [
        f"replay of {len(r['files'])} file(s), {r['decisions']} decisions ({mode})"
        + (f"; truncated: {', '.join(r['truncated_files'])}" if r["truncated_files"] else ""),
        f"  compared {r['compared']} (skipped {r['skipped_no_scan']} without their scan); "
        f"agreement {'n/a' if agreement is None else f'{100 * agreement:.2f} %'}; action differs "
        f"{r['action_differs']}, command differs {r['command_differs']}",
    ]
    fd = r["first_divergence"]
    if fd is not None:
        lines.append(f"  first divergence: cycle {fd['cycle']} t={fd['t']:.3f}: recorded {fd['recorded']} "
                     f"replayed {fd['replayed']}")
    st = r["stops"]
    lines.append(f"  stop reasons (cycles): recorded {st['recorded']} | replayed {st['replayed']}")
    if st["only_recorded"] or st["only_replayed"]:
        lines.append(f"  only recorded: {st['only_recorded']} | only replayed: {st['only_replayed']}")
    lat = r["latency_ms"]
    lines.append(f"  latency ms: recorded cycle {lat['recorded_cycle']} | "
                 f"replay cycle (wall) {lat['replay_cycle_wall']}")
    if r["inputs_not_found"]:
        lines.append(f"  inputs not in the file (synthesised or left out): {r['inputs_not_found']}")
    return "\n".join(lines)


def check_json_output(dest: str | None, files: Sequence[str], model: str | None) -> None:
    """--json refused before the replay (ConfigError, exit 2): a folder was a traceback after the whole
    replay, and the recording itself (or one of its split files) was overwritten by the report."""
    from hdlrm.runtime.recording.mcap_file import recording_files

    inputs: list[str | Path | None] = [model, *files]
    for f in files:
        try:
            inputs += recording_files(f)
        except OSError:
            pass  # no such recording: the replay says so
    check_output_path(dest, "--json", inputs)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hdlrm-replay", description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", metavar="FILE.mcap", help="recording (split files: give the base name)")
    p.add_argument("--model", metavar="ONNX", help="replay through this model (default: the recorded one)")
    p.add_argument("--json", metavar="F", help="write the full report as JSON (- = standard output)")
    add_common_arguments(p)
    args = p.parse_args(argv)
    configure_logging(args, default="warning")
    try:
        check_json_output(args.json, args.files, args.model)
        report = replay(args.files, args.model)
    except HdlrmError as e:
        print(f"hdlrm-replay: error: {one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(format_report(report), file=sys.stderr if args.json == "-" else sys.stdout)
    if args.json:
        write_json(args.json, report)
    if report["model"]["same"] and report["agreement"] is not None and report["agreement"] < 1.0:
        return EXIT_FAILURE
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

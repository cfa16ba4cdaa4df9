"""``hdlrm-dataset``: statistics and offline evaluation of a directory of episode recordings.

* ``hdlrm-dataset summary DIR``: the paper's Table 1 for a dataset: per environment type the episodes,
  frames per episode, dynamic objects, outcomes, near-miss frames and which sensors were recorded; totals.
* ``hdlrm-dataset evaluate DIR --model M.onnx``: every episode's recorded inputs through the real control
  loop with model M (:mod:`hdlrm.runtime.recording.replay`): decision agreement with the recorded commands,
  and on the frames labelled near-miss, how often M would have slowed or stopped where the recorded run did not
  (see docs/recording.md for the definitions). Needs recordings with decisions (``hdlrm-eval --backend loop
  --record DIR``); ``hdlrm-sim --record`` files have no decision channel.

Exit codes: 0 done, 2 bad input (no recordings, unusable model).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hdlrm.runtime.cli_common import add_common_arguments, check_output_path, configure_logging, write_json
from hdlrm.runtime.contract.errors import EXIT_BAD_INPUT, EXIT_OK, HdlrmError, one_line
from hdlrm.runtime.recording.mcap_file import read_file
from hdlrm.runtime.recording.recorder import RecordingError
from hdlrm.runtime.recording.schemas import DECISION_TOPIC
from hdlrm.sim_bridge.recording.episodes import EPISODE_TOPIC, LABEL_TOPIC

SENSORS = {"lidar": "scan", "depth": "depth_image", "rgb": "color_image"}


def episode_files(directory: str | Path) -> list[Path]:
    d = Path(directory)
    files = sorted(d.rglob("*.mcap")) if d.is_dir() else []
    if not files:
        raise RecordingError(f"no .mcap recordings under {d}")
    return files


def episode_info(path: Path) -> dict[str, Any]:
    """Outcome, labels and per-sensor frame counts of one episode file (truncated files: what survives)."""
    rec = read_file(path)
    meta = rec.metadata
    topics = json.loads(meta.get("topics", "{}"))
    counts: dict[str, int] = defaultdict(int)
    episode: dict[str, Any] | None = None
    near = collide = labels = 0
    for msg in rec.messages:
        counts[msg.topic] += 1
        if msg.topic == EPISODE_TOPIC:
            episode = msg.json()
        elif msg.topic == LABEL_TOPIC:
            lb = msg.json()
            labels += 1
            near += bool(lb["near_miss"])
            collide += bool(lb["collision"])
    sensors = {k: counts.get(topics.get(role, ""), 0) for k, role in SENSORS.items()}
    return {
        "file": str(path),
        "truncated": rec.truncated,
        "env_type": meta.get("env_type", "?"),
        "seed": int(meta.get("seed", "-1")),
        "dynamic_objects": int(meta.get("dynamic_objects", "0")),
        "frames": sensors["lidar"],
        "sensors": sensors,
        "labels": labels,
        "near_miss_frames": near,
        "collision_frames": collide,
        "decisions": counts.get(DECISION_TOPIC, 0),
        "outcome": None if episode is None else episode["outcome"],
    }


def episode_infos(files: Sequence[Path]) -> tuple[list[dict[str, Any]], list[str]]:
    """:func:`episode_info` of every episode recording among ``files``, and the files that are none (an
    empty file, another kind of MCAP, a model renamed .mcap: they were counted as episodes of type '?')."""
    infos, skipped = [], []
    for f in files:
        info = episode_info(f)
        if info["env_type"] == "?" and info["outcome"] is None and info["frames"] == 0:
            skipped.append(str(f))
        else:
            infos.append(info)
    if not infos:
        raise RecordingError(f"none of the {len(files)} .mcap file(s) is an episode recording (made by "
                             "hdlrm-eval --backend loop --record or hdlrm-sim --record)")
    return infos, skipped


def summarise_dataset(infos: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Table-1 rows: one per env type, then ``all``."""
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for i in infos:
        groups[i["env_type"]].append(i)
    rows = []
    for name, items in [*sorted(groups.items()), ("all", infos)]:
        frames = np.array([i["frames"] for i in items], dtype=np.float64)
        dyn = np.array([i["dynamic_objects"] for i in items], dtype=np.float64)
        outcomes = [i["outcome"] for i in items]
        n_lab = sum(i["labels"] for i in items)
        rows.append({
            "env_type": name,
            "episodes": len(items),
            "frames": int(frames.sum()),
            "frames_per_episode": round(float(frames.mean()), 1),
            "frames_per_episode_std": round(float(frames.std()), 1),
            "dynamic_objects_mean": round(float(dyn.mean()), 2),
            "dynamic_objects_range": [int(dyn.min()), int(dyn.max())],
            "success": outcomes.count("success"),
            "collision": outcomes.count("collision"),
            "timeout": outcomes.count("timeout"),
            "unfinished": outcomes.count(None),
            "near_miss_frames_pct": round(100.0 * sum(i["near_miss_frames"] for i in items) / max(n_lab, 1), 2),
            "sensor_frames": {k: sum(i["sensors"][k] for i in items) for k in SENSORS},
            "truncated_files": sum(i["truncated"] for i in items),
        })
    return rows


def format_summary(rows: list[dict[str, Any]]) -> str:
    head = (f"{'env type':<11} {'episodes':>8} {'frames':>8} {'frames/ep':>10} {'dyn. objects':>13} "
            f"{'S/C/T':>11} {'near-miss%':>10}  sensors (lidar/depth/rgb frames)")
    lines = [head, "-" * len(head)]
    for r in rows:
        dyn = f"{r['dynamic_objects_mean']:.1f} [{r['dynamic_objects_range'][0]}-{r['dynamic_objects_range'][1]}]"
        sct = f"{r['success']}/{r['collision']}/{r['timeout']}"
        sf = r["sensor_frames"]
        lines.append(f"{r['env_type']:<11} {r['episodes']:>8} {r['frames']:>8} "
                     f"{r['frames_per_episode']:>6.1f}±{r['frames_per_episode_std']:<4.0f}{dyn:>13} {sct:>11} "
                     f"{r['near_miss_frames_pct']:>10.2f}  {sf['lidar']}/{sf['depth']}/{sf['rgb']}")
    return "\n".join(lines)


def evaluate_dataset(directory: str | Path, model: str | Path) -> dict[str, Any]:
    """Offline evaluation of ``model`` on every episode with decisions in ``directory``."""
    from hdlrm.runtime.policies.onnx_q import OnnxPolicy
    from hdlrm.runtime.recording.replay import Replayer, load_recording

    policy = OnnxPolicy(model)
    per_env: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    skipped: list[str] = []
    for f in episode_files(directory):
        try:
            rec = load_recording([f])
        except RecordingError:
            skipped.append(str(f))  # no decisions (hdlrm-sim recordings)
            continue
        offset = int(rec.metadata.get("epoch_offset_ns", "0"))
        labels = {}
        for msg in read_file(f, topics=[LABEL_TOPIC]).messages:
            labels[msg.log_time_ns - offset] = msg.json()
        rp = Replayer(rec, policy, keep=True)
        rp.run()
        acc = per_env[rec.metadata.get("env_type", "?")]
        acc["episodes"] += 1
        for d, res in rp.results:
            acc["decisions"] += 1
            same = d["action"] == res.action and abs(d["v"] - res.v) <= 1e-9 and abs(d["omega"] - res.omega) <= 1e-9
            acc["agree"] += same
            lb = labels.get(round(float(d["t"]) * 1e9))
            if lb is None or not lb["near_miss"]:
                continue
            acc["near_miss_frames"] += 1
            acc["near_miss_agree"] += same
            slowed = abs(res.v) < abs(d["v"]) - 1e-9
            guard = "collision_guard" in [str(getattr(r, "value", r)) for r in res.reasons]
            acc["near_miss_anticipated"] += slowed or guard
    rows = []
    for env, a in [*sorted(per_env.items()), ("all", _total(per_env))]:
        rows.append({
            "env_type": env, "episodes": a["episodes"], "decisions": a["decisions"],
            "agreement": a["agree"] / a["decisions"] if a["decisions"] else None,
            "near_miss_frames": a["near_miss_frames"],
            "near_miss_agreement": a["near_miss_agree"] / a["near_miss_frames"] if a["near_miss_frames"] else None,
            "near_miss_anticipated": a["near_miss_anticipated"],
            "near_miss_anticipated_rate":
                a["near_miss_anticipated"] / a["near_miss_frames"] if a["near_miss_frames"] else None,
        })
    return {"model": str(model), "model_name": policy.meta.model_name, "rows": rows, "skipped_no_decisions": skipped}


def _total(per_env: dict[str, dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = defaultdict(int)
    for a in per_env.values():
        for k, v in a.items():
            out[k] += v
    return out


def _pct(x: float | None) -> str:
    return "   n/a" if x is None else f"{100 * x:6.2f}"


def format_evaluation(r: dict[str, Any]) -> str:
    lines = [f"offline evaluation of {r['model_name']} ({r['model']})",
             f"{'env type':<11} {'episodes':>8} {'decisions':>9} {'agree%':>7} {'near-miss':>9} {'agree%':>7} "
             f"{'slowed/stopped%':>15}"]
    for x in r["rows"]:
        lines.append(f"{x['env_type']:<11} {x['episodes']:>8} {x['decisions']:>9} {_pct(x['agreement']):>7} "
                     f"{x['near_miss_frames']:>9} {_pct(x['near_miss_agreement']):>7} "
                     f"{_pct(x['near_miss_anticipated_rate']):>15}")
    if r["skipped_no_decisions"]:
        lines.append(f"skipped (no decision channel): {len(r['skipped_no_decisions'])} file(s)")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="hdlrm-dataset", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("summary", help="Table-1 statistics of a dataset directory")
    s.add_argument("dir", type=Path)
    s.add_argument("--json", metavar="F", help="also write the statistics as JSON (- = standard output)")
    e = sub.add_parser("evaluate", help="offline evaluation of a model on a dataset directory")
    e.add_argument("dir", type=Path)
    e.add_argument("--model", required=True, metavar="ONNX")
    e.add_argument("--json", metavar="F", help="also write the report as JSON (- = standard output)")
    add_common_arguments(p)
    args = p.parse_args(argv)
    configure_logging(args, default="warning")
    shown = sys.stderr if args.json == "-" else sys.stdout
    try:
        files = episode_files(args.dir)
        # --json refused before the work: a folder was a traceback after it, a recording was overwritten
        check_output_path(args.json, "--json", [*files, getattr(args, "model", None)])
        if args.cmd == "summary":
            infos, skipped = episode_infos(files)
            if skipped:
                print(f"hdlrm-dataset: skipped {len(skipped)} file(s) that are no episode recordings: "
                      f"{', '.join(skipped)}", file=sys.stderr)
            rows = summarise_dataset(infos)
            print(format_summary(rows), file=shown)
            out: Any = {"rows": rows, "episodes": infos, "skipped": skipped}
        else:
            out = evaluate_dataset(args.dir, args.model)
            print(format_evaluation(out), file=shown)
    except HdlrmError as ex:
        print(f"hdlrm-dataset: error: {one_line(ex)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.json:
        write_json(args.json, out)
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

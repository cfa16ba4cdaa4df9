"""``hdlrm-eval --backend pybullet --guidance map|online``: the fast simulator's guidance (same code, same
parameters) on pybullet's scans and odometry, for every policy."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pybullet")

from hdlrm.runtime.guidance.costmap import planning_costmap  # noqa: E402
from hdlrm.runtime.guidance.planner import FieldPlanner  # noqa: E402
from hdlrm.runtime.policies.onnx_q import OnnxPolicy  # noqa: E402
from hdlrm.sim_bridge.bullet.evaluation import run_pybullet  # noqa: E402
from hdlrm.sim_bridge.evaluation.cli import main as eval_main  # noqa: E402
from hdlrm.sim_bridge.fast.guidance import true_occupancy  # noqa: E402
from hdlrm.sim_bridge.fast.vec_env import episode_seed  # noqa: E402
from hdlrm.sim_bridge.worlds import make_scenario  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[2] / "deploy" / "policy.onnx"


def test_map_guidance_gives_the_planner_subgoal_of_each_pybullet_pose() -> None:
    seen: list[dict[str, Any]] = []
    recs = run_pybullet(str(SHIPPED), "structured", 1, seed=0, guidance="map",
                        on_step=lambda obs: seen.append({k: np.array(obs[k]) for k in ("goal", "pose", "state")}))
    meta = OnnxPolicy(SHIPPED).meta
    sc = make_scenario("structured", episode_seed("eval", 0, 0))
    occ, geo = true_occupancy(sc, 0.1)
    pl = FieldPlanner(planning_costmap(occ, geo, 0.22, 0.6, 0.2), (float(sc.goal[0]), float(sc.goal[1])))
    assert abs(len(seen) - recs[0].time_s / 0.1) <= 2 and len(seen) > 10  # one observation per control period
    away = 0
    for obs in seen:
        x, y = float(obs["pose"][0, 0]), float(obs["pose"][0, 1])
        assert tuple(obs["goal"][0]) == pl.subgoal(x, y, 1.5)  # the fast sim's sub-goal for where physics put it
        assert math.hypot(obs["goal"][0, 0] - x, obs["goal"][0, 1] - y) <= 1.5 + 1e-6
        away += int(np.hypot(*(obs["goal"][0] - sc.goal)) > 0.5)
        # the learned policy's state input: the sub-goal's bearing; its distance (/ goal_distance_max) is the
        # sub-goal's, or for a model trained with subgoal_distance "path" (the shipped one) the sub-goal's plus
        # the planner's cost-to-go beyond it
        sx, sy = float(obs["goal"][0, 0]), float(obs["goal"][0, 1])
        d = math.hypot(sx - x, sy - y)
        if meta.subgoal_distance == "path" and (sx, sy) != pl.goal:
            c = pl.cost_to_go(sx, sy)
            d += c if math.isfinite(c) else math.hypot(pl.goal[0] - sx, pl.goal[1] - sy)
        assert obs["state"][0, 0] * 10.0 == pytest.approx(min(d, 10.0), abs=1e-4)
        yaw = float(obs["pose"][0, 2])
        bearing = math.atan2(float(obs["state"][0, 1]), float(obs["state"][0, 2]))
        assert math.cos(bearing - (math.atan2(sy - y, sx - x) - yaw)) == pytest.approx(1.0, abs=1e-4)
    assert away > len(seen) // 2  # most of the way the policy is steered to a point other than the goal


def test_online_guidance_builds_its_map_from_pybullet_scans() -> None:
    seen: list[np.ndarray] = []
    poses: list[np.ndarray] = []
    run_pybullet("greedy", "structured", 1, seed=1, guidance="online",
                 on_step=lambda obs: (seen.append(np.array(obs["goal"][0])), poses.append(np.array(obs["pose"][0]))))
    sc = make_scenario("structured", episode_seed("eval", 1, 0))
    d = np.array([math.hypot(*(g - p[:2])) for g, p in zip(seen, poses, strict=True)])
    assert (d[2:] <= 1.5 + 0.1 + 1e-6).all()  # held between 5 Hz ticks: at most one control step stale
    assert any(np.hypot(*(g - sc.goal)) > 0.5 for g in seen)


def test_eval_cli_pybullet_with_guidance(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pb_map.json"
    rc = eval_main(["--backend", "pybullet", "--guidance", "map", "--policy", "dwa", "--env-type", "corridor",
                    "--episodes", "1", "--no-progress", "--json", str(out)])
    assert rc == 0, capsys.readouterr().err
    (row,) = json.loads(out.read_text())
    assert (row["policy"], row["env_type"], row["episodes"]) == ("dwa+map", "corridor", 1)

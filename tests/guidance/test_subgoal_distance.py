"""``subgoal_distance = "path"``: the policy sees the sub-goal's bearing and the distance still to go (the
straight distance to the sub-goal + the path's cost-to-go beyond it). One definition, applied the same way by
the runtime's guidance engine and control loop, the fast simulator's batched guidance and the evaluation
(which follows the model's metadata)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from helpers.loop_rig import make_rig
from helpers.onnx_policy import action_index, default_metadata, write_policy

from hdlrm.runtime.config import GuidanceConfig
from hdlrm.runtime.contract.model_meta import MetadataError, PolicyMetadata
from hdlrm.runtime.guidance.batched_planning import FieldStack, cost_to_go
from hdlrm.runtime.guidance.costmap import planning_costmap
from hdlrm.runtime.guidance.frames import FrameTree
from hdlrm.runtime.guidance.guidance import Guidance, path_message
from hdlrm.runtime.guidance.planner import FieldPlanner
from hdlrm.runtime.guidance.subgoal import remaining_length, state_goal
from hdlrm.runtime.policies.onnx_q import OnnxPolicy
from hdlrm.runtime.ros2 import messages as m
from hdlrm.sim_bridge.fast.guidance import SimGuidance, SimGuidanceConfig, for_model, true_occupancy
from hdlrm.sim_bridge.fast.vec_env import VecNavSim

ACTIONS = [(0.0, 0.0), (0.5, 0.0), (0.3, 0.5), (0.3, -0.5)]


def test_metadata_records_path_distance_and_rejects_unknown_values() -> None:
    meta = default_metadata(goal_source="map", subgoal_distance="path")
    back = PolicyMetadata.from_json(meta.to_json())
    assert back.subgoal_distance == "path" and back.goal_source == "map"
    # the default is left out of the JSON, so models exported before the field read back unchanged
    assert "subgoal_distance" not in default_metadata(goal_source="map").to_json()
    assert PolicyMetadata.from_json(default_metadata().to_json()).subgoal_distance == "lookahead"
    with pytest.raises(MetadataError, match="subgoal_distance"):
        replace(meta, subgoal_distance="euclid").validate()


def test_state_goal_keeps_the_bearing_and_adds_the_path_beyond() -> None:
    gx, gy = state_goal(1.0, 1.0, 1.0, 2.5, 2.0)  # sub-goal 1.5 m north, 2 m of path beyond it
    assert (float(gx), float(gy)) == pytest.approx((1.0, 4.5))
    gx, gy = state_goal(0.0, 0.0, 0.6, 0.8, 0.0)  # the sub-goal is the goal: unchanged
    assert (float(gx), float(gy)) == pytest.approx((0.6, 0.8))
    gx, gy = state_goal(2.0, 2.0, 2.0, 2.0, 5.0)  # on the sub-goal: no direction, the sub-goal itself
    assert (float(gx), float(gy)) == (2.0, 2.0)
    gx, gy = state_goal(np.zeros(2), np.zeros(2), np.array([1.0, 0.0]), np.array([0.0, 1.0]),
                        np.array([np.inf, 1.0]))  # non-finite beyond counts as 0
    np.testing.assert_allclose(np.stack([gx, gy], 1), [[1.0, 0.0], [0.0, 2.0]])
    path = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    assert remaining_length(path, 1.0, 0.0) == pytest.approx(6.0)
    assert remaining_length(path, 3.0, 1.0) == pytest.approx(3.0)


def test_batched_cost_to_go_is_the_planners() -> None:
    sim = VecNavSim(3, ["maze", "structured", "semi"], 0, ACTIONS, split="eval")
    sim.reset()
    fs = FieldStack.empty(3)
    planners = []
    for i in range(3):
        sc = sim.scenario(i)
        occ, geo = true_occupancy(sc, 0.1)
        pl = FieldPlanner(planning_costmap(occ, geo, 0.22, 0.6, 0.2), (float(sc.goal[0]), float(sc.goal[1])))
        g = pl.costmap.geometry
        vis = pl.costmap.occupied if pl.costmap.occupied is not None else pl.costmap.blocked
        fs.set(i, pl.field.dist, vis, (g.origin_x, g.origin_y), g.resolution, pl.field.goal_cell, pl.goal)
        planners.append(pl)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-8, 8, (200, 2))
    for i, pl in enumerate(planners):
        got = cost_to_go(fs, np.full(len(pts), i), pts[:, 0], pts[:, 1])
        want = np.array([pl.cost_to_go(float(x), float(y)) for x, y in pts])
        np.testing.assert_array_equal(got, want)
        assert np.isfinite(want).sum() > 20 and np.isinf(want).sum() > 0  # both reached and blocked/outside
        # a cost-weighted length is never below the straight distance to the goal (less two half cell
        # diagonals of the 0.2 m planning grid: the point and the goal anywhere in their cells)
        fin = np.isfinite(want)
        straight = np.hypot(pts[fin, 0] - pl.goal[0], pts[fin, 1] - pl.goal[1])
        assert (want[fin] >= straight - 0.29).all()


@pytest.mark.parametrize("mode", ["map", "online"])
def test_sim_path_distance_is_the_goal_in_the_open_and_longer_around_walls(mode: str) -> None:
    sim = VecNavSim(4, ["circle_crossing", "maze"], 3, ACTIONS, split="eval")
    obs = sim.reset()
    path = SimGuidance(mode, 4, SimGuidanceConfig(subgoal_distance="path"))
    plain = SimGuidance(mode, 4, SimGuidanceConfig())
    rng = np.random.default_rng(1)
    for _ in range(12):
        raw = {**sim.raw_observation(), **obs}
        out, ref = path.apply(sim, raw), plain.apply(sim, raw)
        np.testing.assert_array_equal(out["goal"], ref["goal"])  # planners still get the sub-goal
        x, y = sim.pose[:, 0], sim.pose[:, 1]
        sub, sg, goal = path.subgoal, path.state_goal, np.asarray(sim.goal)
        d_sub = np.hypot(sub[:, 0] - x, sub[:, 1] - y)
        d_state = np.hypot(sg[:, 0] - x, sg[:, 1] - y)
        d_goal = np.hypot(goal[:, 0] - x, goal[:, 1] - y)
        led = d_sub > 1e-3
        # same bearing as the sub-goal
        cross = (sub[led, 0] - x[led]) * (sg[led, 1] - y[led]) - (sub[led, 1] - y[led]) * (sg[led, 0] - x[led])
        np.testing.assert_allclose(cross, 0.0, atol=1e-6)
        # never below the distance to the goal (a cell of slack), and in the open room within the 8-connected
        # grid's 8 % over the straight line plus two cells
        assert (d_state >= d_goal - 0.15).all()
        open_room = np.array([t == "circle_crossing" for t in sim.env_types])
        assert (d_state[open_room] <= 1.083 * d_goal[open_room] + 0.3).all()
        np.testing.assert_array_equal(plain.state_goal, plain.subgoal)  # the plain state: toward the sub-goal
        obs, *_ = sim.step(rng.integers(1, len(ACTIONS), 4))
    maze = np.array([t == "maze" for t in sim.env_types])
    assert (d_state[maze] > d_sub[maze] + 0.5).any()  # the maze's paths go on beyond the sub-goal


def test_evaluation_follows_the_models_metadata() -> None:
    path_meta = default_metadata(goal_source="map", subgoal_distance="path")
    assert for_model(None, path_meta).subgoal_distance == "path"
    cfg = SimGuidanceConfig(lookahead_m=1.2)
    assert for_model(cfg, path_meta) == replace(cfg, subgoal_distance="path")
    assert for_model(cfg, object()) is cfg  # a planner has no metadata field: the sub-goal itself
    with pytest.raises(ValueError, match="subgoal_distance"):
        SimGuidance("map", 1, SimGuidanceConfig(subgoal_distance="far"))


def test_runtime_engine_reports_the_path_beyond_the_subgoal() -> None:
    ft = FrameTree("odom", "map")
    g = Guidance(GuidanceConfig(online=False, lookahead_m=1.5), ft, clock=lambda: 0.0)
    g.on_plan(path_message("odom", np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]]), 0.0), t=0.0)
    g.set_goal("odom", 3.0, 4.0)
    g.set_pose(0.0, 0.0, 0.0)
    sg = g.step(now=0.0)
    assert sg is not None and sg.source == "plan"
    assert (sg.x, sg.y) == pytest.approx((1.5, 0.0)) and sg.beyond_m == pytest.approx(5.5)


class Spy:
    """Keeps the goal distance (m) and bearing the policy was handed."""

    def __init__(self, inner: Any):
        self.inner = inner
        self.seen: list[tuple[float, float]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _keep(self, state: Any) -> None:
        st = np.asarray(state, np.float64).reshape(-1, 5)[0]
        self.seen.append((st[0] * self.inner.meta.state.goal_distance_max, math.atan2(st[1], st[2])))

    def q_values(self, scan: Any, state: Any, image: Any = None) -> Any:  # behind the shield
        self._keep(state)
        return self.inner.q_values(scan, state, image)

    def act(self, obs: dict[str, Any]) -> Any:
        self._keep(obs["state"])
        return self.inner.act(obs)


@pytest.mark.parametrize("distance", ["lookahead", "path"])
def test_control_loop_builds_the_state_the_model_was_trained_on(tmp_path: Any, distance: str) -> None:
    meta = default_metadata(goal_source="plan", subgoal_distance=distance)
    spy = Spy(OnnxPolicy(write_policy(tmp_path / "p.onnx", meta, "fixed", prefer=action_index(meta, 0.4, 0.0))))
    rig = make_rig(tmp_path, policy=spy)
    try:
        loop = rig.loop
        g = Guidance(GuidanceConfig(online=False, lookahead_m=1.5), loop.frames, clock=rig.clock)
        loop.guidance = g
        assert loop.on_goal(m.PoseStamped(m.Header(m.Time(0, 0), "odom"), m.Pose(m.Point(3.0, 4.0, 0.0))).encode())
        g.on_plan(path_message("odom", np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]]), 0.0), t=rig.clock())
        rig.step()  # the goal reaches the guidance thread
        g.step()
        res = rig.step()
        assert res.reasons == [] and loop.policy_target == "plan"
        d, bearing = spy.seen[-1]
        assert bearing == pytest.approx(0.0, abs=1e-5)  # toward the sub-goal (1.5, 0), not the goal
        assert d == pytest.approx(1.5 if distance == "lookahead" else 7.0, rel=1e-4)
    finally:
        rig.close()

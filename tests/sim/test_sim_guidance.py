"""Guidance in the fast simulator: the true map, sub-goals for every env, evaluation and training wrappers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdlrm.runtime.guidance.costmap import planning_costmap
from hdlrm.runtime.guidance.planner import FieldPlanner, NoPath
from hdlrm.sim_bridge.fast.guidance import GuidedVecEnv, SimGuidance, SimGuidanceConfig, true_occupancy
from hdlrm.sim_bridge.fast.vec_env import VecNavSim
from hdlrm.sim_bridge.worlds.scenario import make_scenario, static_clearance

ACTIONS = [(0.0, 0.0), (0.5, 0.0), (0.3, 1.0), (0.3, -1.0)]


def brute_force_occupancy(sc: object, resolution_m: float = 0.1, margin_m: float = 0.5) -> np.ndarray:
    """Every cell against every object (what true_occupancy computed before it tested bounding boxes only)."""
    xmin, ymin, xmax, ymax = sc.bounds  # type: ignore[attr-defined]
    xmin, ymin = xmin - margin_m, ymin - margin_m
    w = int(math.ceil((xmax + margin_m - xmin) / resolution_m))
    h = int(math.ceil((ymax + margin_m - ymin) / resolution_m))
    cx = xmin + (np.arange(w)[None, :] + 0.5) * resolution_m
    cy = ymin + (np.arange(h)[:, None] + 0.5) * resolution_m
    clear = static_clearance(np.broadcast_to(cx, (h, w)), np.broadcast_to(cy, (h, w)), sc.walls,  # type: ignore
                             sc.cylinders, sc.boxes)  # type: ignore[attr-defined]
    return np.where(clear <= resolution_m * math.sqrt(0.5), 100, 0).astype(np.int8)


@pytest.mark.parametrize("env_type", ["structured", "semi", "hall", "maze", "corridor", "dynamic", "circle_crossing"])
def test_true_occupancy_equals_the_brute_force_rasterisation(env_type: str) -> None:
    for k in range(4):
        sc = make_scenario(env_type, 1_000_000 + k)
        occ, _ = true_occupancy(sc, 0.1)
        np.testing.assert_array_equal(occ, brute_force_occupancy(sc))


def reference_map_subgoals(sim: VecNavSim, planners: dict[int, FieldPlanner | None], res: float = 0.1) -> np.ndarray:
    """Map guidance as it was computed env by env: one FieldPlanner per episode, FieldPlanner.subgoal per step."""
    out = np.array(sim.goal, copy=True)
    for i in range(sim.n_envs):
        seed = int(sim.ep_seed[i])
        if seed not in planners:
            sc = sim.scenario(i)
            occ, geo = true_occupancy(sc, res)
            try:
                planners[seed] = FieldPlanner(planning_costmap(occ, geo, 0.22, 0.6, 0.2),
                                              (float(sc.goal[0]), float(sc.goal[1])))
            except NoPath:
                planners[seed] = None
        pl = planners[seed]
        if pl is not None:
            try:
                out[i] = pl.subgoal(float(sim.pose[i, 0]), float(sim.pose[i, 1]), 1.5)
            except NoPath:
                pass
    return out


@pytest.mark.parametrize("res", [0.1, 0.2])  # evaluation's maps, training's (training/envs.py)
def test_map_subgoals_are_bit_identical_to_the_per_env_planner(res: float) -> None:
    """The lead trains and evaluates with map guidance: batching must not move a single sub-goal."""
    sim = VecNavSim(6, ["structured", "semi", "maze"], 0, ACTIONS, split="eval")
    obs = sim.reset()
    g = SimGuidance("map", 6, SimGuidanceConfig(resolution_m=res))
    planners: dict[int, FieldPlanner | None] = {}
    rng = np.random.default_rng(2)
    seeds = set()
    for _ in range(120):
        out = g.apply(sim, {**sim.raw_observation(), **obs})
        np.testing.assert_array_equal(out["goal"], reference_map_subgoals(sim, planners, res))
        seeds.update(int(s) for s in sim.ep_seed)
        obs, *_ = sim.step(rng.integers(0, len(ACTIONS), 6))
    assert len(seeds) > 6  # episodes ended and new ones were planned


def test_online_guidance_ticks_at_the_runtime_rate_and_replans_by_its_rules() -> None:
    sim = VecNavSim(4, "structured", 1, ACTIONS, split="eval")
    obs = sim.reset()
    g = SimGuidance("online", 4)
    assert g.cfg.rate_hz == 5.0 and g.cfg.replan_period_s == 1.0  # [guidance]'s defaults, from one place
    prev = None
    changed_off_tick = 0
    for k in range(60):
        out = g.apply(sim, {**sim.raw_observation(), **obs})
        assert g.tick_steps == 2
        if prev is not None and k % 2 == 1:
            changed_off_tick += int((out["goal"] != prev).any(axis=1).sum())
        prev = out["goal"].copy()
        # standing (action 0 = (0, 0)): no episode can end within the 6 s; a random drive can collide, and a new
        # episode restarts the map's count below
        obs, _, _, _, info = sim.step(np.zeros(4, dtype=np.int64))
        assert not info["done"].any()
    assert changed_off_tick == 0  # held between ticks
    assert g.maps is not None and (g.maps.updates == 30).all()  # one scan integrated per tick
    # 60 steps = 6 s: every env planned once at its first tick and then about every second (a periodic replan
    # that cannot find a cheaper path than the one followed is skipped: kept)
    assert g.triggers["first"] == 4 and 4 * 4 <= g.triggers["period"] + g.kept <= 4 * 6
    assert g.replans == sum(g.triggers.values()) and g.deferred == 0


def test_true_occupancy_marks_the_static_geometry_only() -> None:
    sc = make_scenario("structured", 1_000_007)
    occ, geo = true_occupancy(sc, 0.1)
    i, j = np.nonzero(occ == 100)
    x, y = geo.centre(i, j)
    clear = static_clearance(x, y, sc.walls, sc.cylinders, sc.boxes)
    assert (clear <= 0.1 * math.sqrt(0.5) + 1e-9).all() and len(i) > 100
    # the planner on it connects start and goal with a path no longer than the scenario's own shortest path
    # plus the detours the inflation margin costs
    cm = planning_costmap(occ, geo, 0.22, 0.6, 0.2)
    path = FieldPlanner(cm, sc.goal).path_from(sc.start[0], sc.start[1])
    length = float(np.hypot(*np.diff(path, axis=0).T).sum())
    assert sc.shortest_path_length <= length + sc.goal_tolerance + 1e-6 <= 1.6 * (sc.shortest_path_length + 1.0)


@pytest.mark.parametrize("mode", ["map", "online"])
def test_subgoals_replace_the_goal_in_the_state(mode: str) -> None:
    sim = VecNavSim(4, "structured", 3, ACTIONS, split="eval")
    obs = sim.reset()
    g = SimGuidance(mode, 4)
    out = g.apply(sim, {**sim.raw_observation(), **obs})
    d_goal = np.hypot(*(sim.goal - sim.pose[:, :2]).T)
    d_sub = np.hypot(*(g.subgoal - sim.pose[:, :2]).T)
    assert (d_sub <= 1.5 + 1e-6).all() and (d_sub < d_goal).all()  # every start is > 3 m from its goal
    np.testing.assert_allclose(out["state"][:, 0], d_sub / sim.state_spec.goal_distance_max, rtol=1e-5)
    np.testing.assert_array_equal(out["goal"], g.subgoal)
    np.testing.assert_array_equal(out["state"][:, 3:], obs["state"][:, 3:])  # velocities untouched
    assert out["scan"] is obs["scan"]


@pytest.mark.parametrize("res", [0.1, 0.2])
def test_guided_env_keeps_layout_and_rewrites_final_obs(res: float) -> None:
    env = GuidedVecEnv(VecNavSim(4, ["structured", "semi"], 0, ACTIONS), "mixed", SimGuidanceConfig(resolution_m=res))
    assert env.guidance.modes == ["map", "online", "map", "online"]
    obs = env.reset(seed=0)
    assert set(obs) == {"scan", "state"} and obs["state"].shape == (4, 5)
    rng = np.random.default_rng(0)
    ended = 0
    # sub-goals are at most 1.5 m away when computed; online ones are held between the 5 Hz guidance ticks,
    # so the robot may have moved one control step (<= 0.1 s x v_max) away from it
    bound = np.array([0.15, 0.16, 0.15, 0.16]) + 1e-6
    for _ in range(150):
        obs, _, term, trunc, info = env.step(rng.integers(0, len(ACTIONS), 4))
        done = info["done"]
        fresh = ~done | (np.arange(4) % 2 == 0)  # an online env that just restarted drives to its goal until its tick
        assert (obs["state"][fresh, 0] <= bound[fresh]).all()
        if done.any():
            ended += int(done.sum())
            assert info["final_obs"]["state"].shape == (4, 5)
            # the final state is toward the sub-goal the policy followed, computed one step before that pose
            assert (info["final_obs"]["state"][done, 0] <= 0.16 + 1e-6).all()
    assert ended > 0


def test_eval_with_map_guidance_runs_and_labels() -> None:
    from hdlrm.runtime.policies.base import load_policy
    from hdlrm.sim_bridge.evaluation.cli import run_fast
    from hdlrm.sim_bridge.worlds.scenario import default_config

    pol = load_policy("greedy", robot=default_config("structured").robot)
    none, _ = run_fast(pol, "structured", 6, seed=0, n_envs=6)
    guided, _ = run_fast(pol, "structured", 6, seed=0, n_envs=6, guidance="map")
    assert [r.seed for r in none] == [r.seed for r in guided]  # the same scenarios
    # straight-to-goal drives into the wall between rooms; following sub-goals it gets through more doors
    assert sum(r.success for r in guided) >= sum(r.success for r in none)

"""SimGuidance online: ``no_path`` counts only steps on which the planner found no path; the steps of an episode
before its first guidance tick (the robot is handed the goal, as the runtime's loop before its first sub-goal)
are ``before_first_tick``; a sub-goal that is the goal itself near the end of a path is neither."""

from __future__ import annotations

import dataclasses

import numpy as np

from hdlrm.runtime.contract.model_meta import StateSpec
from hdlrm.sim_bridge.fast.guidance import RobotView, SimGuidance
from hdlrm.sim_bridge.fast.vec_env import VecNavSim
from hdlrm.sim_bridge.worlds import Scenario, make_scenario


class _OneRobot:
    """Online guidance for one robot whose episodes and poses the test sets (RobotView, as pybullet uses)."""

    def __init__(self) -> None:
        self.lid = make_scenario("semi", 1_000_000).lidar
        self.view = RobotView(self.lid, StateSpec(), 0.1)
        self.g = SimGuidance("online", 1)

    def step(self, sc: Scenario, x: float, y: float) -> np.ndarray:
        self.view.observe(x, y, 0.0, 0.0, 0.0, np.full(self.lid.beams, np.inf, np.float32))  # nothing seen
        return np.asarray(self.g.apply(self.view, {"goal": np.array([sc.goal])})["goal"][0])

    def counts(self) -> tuple[int, int]:
        return self.g.no_path, self.g.before_first_tick


def test_steps_before_the_first_tick_are_not_no_path() -> None:
    r = _OneRobot()
    a, b = make_scenario("semi", 1_000_000), make_scenario("semi", 1_000_001)
    r.view.start(a)
    sub = r.step(a, *a.start[:2])  # step 0: a tick, a path on the empty map
    assert not np.array_equal(sub, a.goal) and r.counts() == (0, 0)
    r.view.start(b)  # the next episode starts between ticks
    assert np.array_equal(r.step(b, *b.start[:2]), b.goal)  # handed the goal until the next tick
    assert r.counts() == (0, 1)
    assert not np.array_equal(r.step(b, *b.start[:2]), b.goal)  # step 2: the tick, a sub-goal
    assert r.counts() == (0, 1)


def test_a_subgoal_at_the_goal_near_the_end_of_the_path_is_not_no_path() -> None:
    r = _OneRobot()
    sc = make_scenario("semi", 1_000_001)
    r.view.start(sc)
    r.step(sc, *sc.start[:2])
    gx, gy = sc.goal
    r.step(sc, gx - 0.8, gy)  # between ticks: the start's sub-goal is held
    for _ in range(4):  # 0.8 m from the goal: the sub-goal is the goal itself, along a path
        assert np.array_equal(r.step(sc, gx - 0.8, gy), sc.goal)
    assert r.counts() == (0, 0)


def test_no_path_counts_the_steps_the_planner_found_none() -> None:
    r = _OneRobot()
    base, other = make_scenario("semi", 1_000_002), make_scenario("semi", 1_000_003)
    off_map = dataclasses.replace(other, goal=(other.start[0] + 40.0, other.start[1]))  # beyond the 24 m map
    r.view.start(base)
    r.step(base, *base.start[:2])
    r.view.start(off_map)
    r.step(off_map, *off_map.start[:2])  # before the first tick
    for _ in range(5):  # ticks at steps 2 and 4: no path; every step from the first tick on is counted
        assert np.array_equal(r.step(off_map, *off_map.start[:2]), off_map.goal)
    assert r.counts() == (5, 1)


def test_fast_sim_counts_every_episode_started_between_ticks() -> None:
    """8 envs driving on until they hit something: each episode that starts on an odd control step
    (5 Hz guidance at 10 Hz control: ticks on even ones) is handed the goal for exactly one step."""
    n = 8
    sim = VecNavSim(n, ["semi", "dynamic"], 5, [(0.8, 0.0), (0.8, 0.4)], split="eval")
    g = SimGuidance("online", n)
    obs = sim.reset()
    rng = np.random.default_rng(0)
    seeds, expected = sim.ep_seed.copy(), 0
    for k in range(120):
        changed = sim.ep_seed != seeds
        seeds = sim.ep_seed.copy()
        expected += int(changed.sum()) if k % 2 else 0
        g.apply(sim, {**sim.raw_observation(), **obs})
        obs = sim.step(rng.integers(0, 2, n))[0]
    assert g.tick_steps == 2
    assert expected > 0 and g.before_first_tick == expected
    assert g.no_path == 0  # an online map starts unknown = free: the planner always found a path here

"""[guidance] blocked_ahead_m and plan_margin_m: ranged config keys, read by the runtime engine and the fast
simulator's online guidance (one place, GuidanceConfig)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdlrm.runtime.config import ConfigError, GuidanceConfig, config_from_dict
from hdlrm.runtime.guidance.frames import FrameTree
from hdlrm.runtime.guidance.guidance import Guidance
from hdlrm.runtime.ros2 import messages as m
from hdlrm.sim_bridge.fast.guidance import SimGuidance, SimGuidanceConfig
from hdlrm.sim_bridge.fast.vec_env import VecNavSim

ACTIONS = [(0.0, 0.0), (0.3, 0.0), (0.3, 0.8), (0.3, -0.8)]
N = 360
ANG = -math.pi + 2 * math.pi / N * np.arange(N)


def scan(ranges: np.ndarray) -> m.LaserScan:
    return m.LaserScan(m.Header(m.Time(0, 0), "laser"), -math.pi, math.pi, 2 * math.pi / N, 0.0, 0.0, 0.1, 10.0,
                       ranges.astype(np.float32))


def online_engine(**kw: float) -> Guidance:
    g = Guidance(GuidanceConfig(online=True, mode="online", **kw), FrameTree("odom", "map"), clock=lambda: 0.0)
    g.set_goal("odom", 8.0, 0.0)
    g.observe(0.0, 0.0, 0.0, scan(np.full(N, np.inf)))  # nothing seen: the path runs straight along x
    assert g.step(now=0.0) is not None and g._planner is not None
    return g


def test_keys_are_ranged_with_the_runtime_defaults() -> None:
    cfg = config_from_dict({"guidance": {"blocked_ahead_m": 5.0, "plan_margin_m": 1.0}})
    assert (cfg.guidance.blocked_ahead_m, cfg.guidance.plan_margin_m) == (5.0, 1.0)
    assert (GuidanceConfig().blocked_ahead_m, GuidanceConfig().plan_margin_m) == (3.0, 3.0)
    for key in ("blocked_ahead_m", "plan_margin_m"):
        with pytest.raises(ConfigError, match=f"guidance.{key} = -1.0 is outside its range"):
            config_from_dict({"guidance": {key: -1.0}})


def test_engine_replans_when_an_obstacle_is_within_blocked_ahead_m() -> None:
    # a short wall across the straight path 2 m ahead (|y| <= 0.4 m), seen after the plan
    r = np.full(N, np.inf)
    wall = (np.cos(ANG) > 0) & (np.abs(2.0 * np.tan(ANG)) <= 0.4)
    r[wall] = 2.0 / np.cos(ANG[wall])
    for ahead, blocked in ((3.0, True), (1.0, False)):
        g = online_engine(blocked_ahead_m=ahead)
        assert g.online is not None and g._planner is not None
        for _ in range(2):  # the first scan saw these cells free: two hits make them obstacles
            g.online.update(0.0, 0.0, 0.0, r, -math.pi, 2 * math.pi / N, 0.1, 10.0)
        assert g.online.occupied().any()
        assert g._blocked_ahead(g._planner, 0.0, 0.0) is blocked


def test_engine_field_reaches_plan_margin_m_beyond_the_robot() -> None:
    small, large = online_engine(plan_margin_m=0.5), online_engine(plan_margin_m=6.0)
    assert small._planner is not None and large._planner is not None
    res = small._planner.costmap.geometry.resolution
    assert small._planner.margin_cells == pytest.approx(0.5 / res)
    assert large._planner.margin_cells == pytest.approx(6.0 / res)
    assert np.isfinite(large._planner.field.dist).sum() > np.isfinite(small._planner.field.dist).sum()


def test_simulator_reads_the_same_keys() -> None:
    c = SimGuidanceConfig()
    assert (c.blocked_ahead_m, c.plan_margin_m) == (GuidanceConfig().blocked_ahead_m, GuidanceConfig().plan_margin_m)
    reached = []
    for margin in (0.5, 6.0):
        sim = VecNavSim(2, "structured", 3, ACTIONS, split="eval")
        obs = sim.reset()
        g = SimGuidance("online", 2, SimGuidanceConfig(plan_margin_m=margin))
        g.apply(sim, {**sim.raw_observation(), **obs})  # the first tick plans
        assert g.fields.valid.all()
        reached.append(int(np.isfinite(g.fields.dist).sum()))
    assert reached[1] > reached[0]

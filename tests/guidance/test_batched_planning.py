"""Batched guidance (many robots at once): the same fields and bit-identical sub-goals as the per-robot
planner, and a batched online map that agrees with OnlineMap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdlrm.runtime.guidance.batched_map import BatchedOnlineMap
from hdlrm.runtime.guidance.batched_planning import (
    FieldStack,
    WaveScratch,
    distance_fields,
    path_blocked,
    paths_still_valid,
    pooled_costmaps,
    subgoals,
)
from hdlrm.runtime.guidance.costmap import planning_costmap
from hdlrm.runtime.guidance.online_map import OnlineMap, OnlineMapConfig
from hdlrm.runtime.guidance.planner import FieldPlanner, NoPath, distance_field
from hdlrm.sim_bridge.fast.guidance import true_occupancy
from hdlrm.sim_bridge.worlds.scenario import make_scenario

TYPES = ["structured", "semi", "maze", "hall", "corridor", "dynamic"]


def planners() -> list[tuple[object, FieldPlanner]]:
    out = []
    for k, t in enumerate(TYPES * 2):
        sc = make_scenario(t, 1_000_000 + k)
        occ, geo = true_occupancy(sc, 0.1)
        out.append((sc, FieldPlanner(planning_costmap(occ, geo, 0.22, 0.6, 0.2), (float(sc.goal[0]),
                                                                                  float(sc.goal[1])))))
    return out


def stack_of(pls: list[tuple[object, FieldPlanner]]) -> FieldStack:
    fs = FieldStack.empty(len(pls))
    for i, (_, pl) in enumerate(pls):
        g = pl.costmap.geometry
        vis = pl.costmap.occupied if pl.costmap.occupied is not None else pl.costmap.blocked
        fs.set(i, pl.field.dist, vis, (g.origin_x, g.origin_y), g.resolution, pl.field.goal_cell, pl.goal)
    return fs


def test_batched_subgoals_are_bit_identical_to_field_planner() -> None:
    pls = planners()
    fs = stack_of(pls)
    rng = np.random.default_rng(3)
    n = len(pls)
    checked = no_path = 0
    for rep in range(40):
        xs, ys = [], []
        for sc, _ in pls:
            xmin, ymin, xmax, ymax = sc.bounds  # type: ignore[attr-defined]
            if rep % 2:  # near the goal: short paths, paths ending at the goal, the pull-back
                xs.append(sc.goal[0] + rng.normal())  # type: ignore[attr-defined]
                ys.append(sc.goal[1] + rng.normal())  # type: ignore[attr-defined]
            else:
                xs.append(rng.uniform(xmin, xmax))
                ys.append(rng.uniform(ymin, ymax))
        x, y = np.array(xs), np.array(ys)
        sub, ok = subgoals(fs, np.arange(n), x, y, 1.5)
        for i, (_, pl) in enumerate(pls):
            try:
                ref = pl.subgoal(float(x[i]), float(y[i]), 1.5)
            except NoPath:
                assert not ok[i]
                no_path += 1
                continue
            assert ok[i]
            assert (sub[i, 0], sub[i, 1]) == ref  # exactly, not approximately
            checked += 1
    assert checked > 400 and no_path > 0  # both outcomes were exercised


def test_batched_subgoals_on_a_subset_and_after_a_grid_grows() -> None:
    pls = planners()[:4]
    fs = FieldStack.empty(4, 10, 10)  # smaller than the maps: set() grows the stack
    for i, (_, pl) in enumerate(pls):
        g = pl.costmap.geometry
        assert pl.costmap.occupied is not None
        fs.set(i, pl.field.dist, pl.costmap.occupied, (g.origin_x, g.origin_y), g.resolution,
               pl.field.goal_cell, pl.goal)
    idx = np.array([3, 1])
    x = np.array([float(pls[3][0].start[0]), float(pls[1][0].start[0])])  # type: ignore[attr-defined]
    y = np.array([float(pls[3][0].start[1]), float(pls[1][0].start[1])])  # type: ignore[attr-defined]
    sub, ok = subgoals(fs, idx, x, y, 1.2)
    for k, i in enumerate(idx):
        assert ok[k] and tuple(sub[k]) == pls[i][1].subgoal(float(x[k]), float(y[k]), 1.2)


@pytest.mark.parametrize("stop", [False, True])
def test_distance_fields_equal_distance_field_per_grid(stop: bool) -> None:
    pls = planners()[:5]
    cms = [pl.costmap for _, pl in pls]
    h = max(c.blocked.shape[0] for c in cms)
    w = max(c.blocked.shape[1] for c in cms)
    blocked = np.ones((5, h, w), bool)
    cost = np.ones((5, h, w), np.float32)
    for i, c in enumerate(cms):
        blocked[i, : c.blocked.shape[0], : c.blocked.shape[1]] = c.blocked
        cost[i, : c.blocked.shape[0], : c.blocked.shape[1]] = c.cost
    goals = np.array([pl.field.goal_cell for _, pl in pls])
    starts = np.array([c.geometry.cell_of(float(sc.start[0]), float(sc.start[1]))  # type: ignore[attr-defined]
                       for (sc, _), c in zip(pls, cms, strict=True)])
    starts[2] = (-1, -1)  # one grid without an early stop in the same wave
    out = distance_fields(blocked, cost, goals, starts if stop else None, stop_margin=15.0)
    for i, c in enumerate(cms):
        hh, ww = c.blocked.shape
        st = None if not stop or i == 2 else (int(starts[i, 0]), int(starts[i, 1]))
        ref = distance_field(c, (int(goals[i, 0]), int(goals[i, 1])), stop_at=st, stop_margin=15.0).dist
        np.testing.assert_array_equal(out[i, :hh, :ww], ref)


def test_wave_toward_the_robot_gives_the_same_final_distances() -> None:
    pls = planners()[:4]
    cms = [pl.costmap for _, pl in pls]
    for (sc, pl), c in zip(pls, cms, strict=True):
        start = c.geometry.cell_of(float(sc.start[0]), float(sc.start[1]))  # type: ignore[attr-defined]
        full = distance_field(c, pl.field.goal_cell).dist
        a_star = distance_fields(c.blocked[None], c.cost[None], np.array([pl.field.goal_cell]), np.array([start]),
                                 stop_margin=15.0, toward_stop=True)[0]
        fin = np.isfinite(a_star)
        assert fin[start] and a_star[start] == pytest.approx(full[start], abs=1e-9)
        np.testing.assert_allclose(a_star[fin], full[fin], atol=1e-9)  # every finite value is final
        assert fin.sum() < np.isfinite(full).sum()  # ... and it swept less than the whole map


def test_pooled_costmap_blocks_at_least_what_the_fine_inflation_blocks() -> None:
    rng = np.random.default_rng(0)
    occ = np.zeros((80, 80), bool)
    occ[rng.integers(0, 80, 60), rng.integers(0, 80, 60)] = True
    occ[30, 10:60] = True
    from hdlrm.runtime.guidance.costmap import GridGeometry

    fine = planning_costmap(np.where(occ, 100, 0).astype(np.int8), GridGeometry(0, 0, 0.1, 80, 80), 0.22, 0.6, 0.2)
    radius = (0.22 + 0.1 * math.sqrt(2.0)) / 0.2
    blocked, cost, pooled = pooled_costmaps(occ[None], 2, radius, 3.0)
    assert blocked.shape == (1, 40, 40)
    assert (blocked[0] | ~fine.blocked).all()  # a superset
    assert blocked[0].mean() < 2.0 * fine.blocked.mean()  # ... not much more
    assert fine.occupied is not None and (pooled[0] == fine.occupied).all()
    assert (cost >= 1.0).all() and cost.max() == pytest.approx(4.0)


def test_pooled_costmaps_inflate_each_grid_as_the_runtime_costmap_does() -> None:
    # the grids are inflated in one stacked call: each must equal Costmap.from_occupied on its own grid
    from hdlrm.runtime.guidance.costmap import Costmap, GridGeometry

    rng = np.random.default_rng(1)
    occ = rng.random((5, 60, 44)) < 0.02
    occ[1] = False  # an empty grid between two others
    occ[2, 0, :] = occ[3, -1, :] = True  # obstacles on the edges next to the neighbouring grids
    radius = (0.22 + 0.1 * math.sqrt(2.0)) / 0.2
    blocked, cost, pooled = pooled_costmaps(occ, 2, radius, 3.0)
    for b in range(5):
        ref = Costmap.from_occupied(pooled[b], GridGeometry(0.0, 0.0, 1.0, 22, 30), radius, 3.0)
        np.testing.assert_array_equal(blocked[b], ref.blocked)
        np.testing.assert_array_equal(cost[b], ref.cost)


def test_path_blocked_sees_a_new_obstacle_on_the_path_ahead() -> None:
    sc, pl = planners()[0]
    fs = stack_of([(sc, pl)])
    x, y = float(sc.start[0]), float(sc.start[1])  # type: ignore[attr-defined]
    path = pl.path_from(x, y, 3.0)
    grid = np.zeros((1, 200, 200), np.float32)
    origin = np.array([[x - 10.0, y - 10.0]])
    blocked, ok = path_blocked(fs, np.array([0]), np.array([x]), np.array([y]), grid, 0.85, origin, 0.1, 3.0)
    assert ok[0] and not blocked[0]
    px, py = path[len(path) // 2]
    grid[0, int((py - origin[0, 1]) / 0.1), int((px - origin[0, 0]) / 0.1)] = 1.0
    blocked, ok = path_blocked(fs, np.array([0]), np.array([x]), np.array([y]), grid, 0.85, origin, 0.1, 3.0)
    assert ok[0] and blocked[0]
    far = np.array([x + 100.0])  # off the field: no path (ok False), not "blocked"
    blocked, ok = path_blocked(fs, np.array([0]), far, np.array([y]), grid, 0.85, origin, 0.1, 3.0)
    assert not ok[0] and not blocked[0]


def scan_of_room(x: float, y: float, beams: int = 720, half: float = 3.0) -> np.ndarray:
    """Ranges from (x, y) inside an axis-aligned square room of half-width ``half`` centred at the origin."""
    ang = -math.pi + 2 * math.pi / beams * np.arange(beams)
    c, s = np.cos(ang), np.sin(ang)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (half - x) / c, np.where(c < 0, (-half - x) / c, np.inf))
        ty = np.where(s > 0, (half - y) / s, np.where(s < 0, (-half - y) / s, np.inf))
    return np.minimum(tx, ty)


def test_batched_map_agrees_with_online_map_in_a_room() -> None:
    cfg = OnlineMapConfig(size_m=12.0)
    poses = [(0.0, 0.0, 0.0), (1.0, -0.5, 0.7), (-1.2, 1.1, -2.0)]
    bm = BatchedOnlineMap(len(poses), cfg)
    refs = []
    for i in range(len(poses)):
        bm.reset(i, (0.0, 0.0))
        refs.append(OnlineMap(cfg, centre=(0.0, 0.0)))
    inc = 2 * math.pi / 720
    for _ in range(3):
        # the scan in the world frame (beam j at -pi + j inc), turned into the robot's (beam k at yaw - pi + k inc)
        yaw = np.array([int(round(p[2] / inc)) * inc for p in poses])
        rr = np.stack([np.roll(scan_of_room(x, y), -int(round(a / inc))) for x, y, a in poses])
        bm.update(np.arange(len(poses)), np.array([p[0] for p in poses]), np.array([p[1] for p in poses]), yaw, rr,
                  -math.pi, inc, 0.05, 12.0)
        for i, (x, y, _) in enumerate(poses):
            refs[i].update(x, y, float(yaw[i]), rr[i], -math.pi, inc, 0.05, 12.0)
    for i in range(len(poses)):
        assert np.array_equal(bm.origin[i], refs[i].origin)
        a, b = bm.occupied(i), refs[i].occupied()
        assert (a & b).sum() / (a | b).sum() > 0.7  # the walls
        fa, fb = bm.logodds[i] <= -0.2, refs[i].logodds <= -0.2
        assert (fa & fb).sum() / (fa | fb).sum() > 0.95  # the room's inside
        # the wall cells are obstacles, the room is free, outside the walls is unknown
        geo = bm.geometry(i)
        wi, wj = geo.cell_of(2.95, 0.3)
        assert bm.occupied(i)[wi, wj] or bm.occupied(i)[wi, wj + 1]  # the wall at x = 3 (a cell edge)
        ci, cj = geo.cell_of(0.5, 0.5)
        assert bm.logodds[i, ci, cj] < 0
        oi, oj = geo.cell_of(4.0, 0.0)
        assert bm.logodds[i, oi, oj] == 0.0


def test_batched_map_returns_are_not_cleared_by_their_own_scan_and_bad_input() -> None:
    bm = BatchedOnlineMap(2, OnlineMapConfig(size_m=10.0))
    bm.reset(0, (0.0, 0.0))
    bm.reset(1, (0.0, 0.0))
    r = np.full((2, 360), np.inf)
    r[:, 0] = 2.0  # one return straight behind (angle_min = -pi)
    r[1, 1:] = -np.inf  # env 1: every other beam "too close": ignored
    bm.update(np.array([0, 1]), np.zeros(2), np.zeros(2), np.zeros(2), r, -math.pi, 2 * math.pi / 360, 0.05, 8.0)
    g = bm.geometry(0)
    hi, hj = g.cell_of(-2.0, 0.0)
    assert bm.logodds[0, hi, hj] == pytest.approx(0.9) and bm.logodds[1, hi, hj] == pytest.approx(0.9)
    fi, fj = g.cell_of(1.0, 1.0)  # free in env 0 (no return: free to 6 m), untouched in env 1
    assert bm.logodds[0, fi, fj] == pytest.approx(-0.4) and bm.logodds[1, fi, fj] == 0.0
    for _ in range(10):  # clamps
        bm.update(np.array([0]), np.zeros(1), np.zeros(1), np.zeros(1), r[:1], -math.pi, 2 * math.pi / 360, 0.05,
                  8.0)
    assert bm.logodds[0, fi, fj] == pytest.approx(-2.0) and bm.logodds[0, hi, hj] == pytest.approx(3.5)
    with pytest.raises(ValueError):
        bm.update(np.array([0]), np.array([np.nan]), np.zeros(1), np.zeros(1), r[:1], -math.pi, 0.01, 0.05, 8.0)
    # the grid follows its robot (whole cells), what it knew moves with it
    before = bm.origin[0].copy()
    bm.update(np.array([0]), np.array([3.0]), np.zeros(1), np.zeros(1), r[:1], -math.pi, 2 * math.pi / 360, 0.05,
              8.0)
    assert bm.origin[0, 0] > before[0] and bm.recentred[0] == 2
    g = bm.geometry(0)
    hi2, hj2 = g.cell_of(-2.0, 0.0)
    assert bm.logodds[0, hi2, hj2] == pytest.approx(3.5)


ROBOT_CELL, GOAL_CELL = (20, 5), (20, 55)


def online_field(obstacles: np.ndarray) -> tuple[FieldStack, WaveScratch, float]:
    """A field toward the robot (as the simulator's online replans compute it) on coarse obstacles (40, 60)
    at 0.2 m; returns it, the wave's scratch (stopping bound) and the robot's distance."""
    blocked, cost, occ = pooled_costmaps(obstacles[None], 1, 1.8, 3.0)
    ws = WaveScratch()
    dist = distance_fields(blocked, cost, np.array([GOAL_CELL]), np.array([ROBOT_CELL]), stop_margin=15.0,
                           toward_stop=True, scratch=ws)
    fs = FieldStack.empty(1)
    gx, gy = (GOAL_CELL[1] + 0.5) * 0.2, (GOAL_CELL[0] + 0.5) * 0.2
    fs.set(0, dist[0], occ[0], (0.0, 0.0), 0.2, GOAL_CELL, (gx, gy))
    return fs, ws, float(dist[0][ROBOT_CELL])


def still_valid(fs: FieldStack, ws: WaveScratch, obstacles: np.ndarray) -> bool:
    x, y = (ROBOT_CELL[1] + 0.5) * 0.2, (ROBOT_CELL[0] + 0.5) * 0.2
    out = paths_still_valid(fs, np.array([0]), np.array([x]), np.array([y]), obstacles[None], 1.8, 3.0,
                            bounds=ws.bounds, stops=np.array([ROBOT_CELL]))
    return bool(out[0])


def test_a_periodic_replan_is_skipped_only_when_no_cheaper_path_can_exist() -> None:
    wall = np.zeros((40, 60), bool)
    wall[:, 30] = True
    wall[2:5, 30] = False  # the only door, far from the straight line: the path detours
    fs, ws, d_old = online_field(wall)
    assert still_valid(fs, ws, wall)  # nothing changed
    far = wall.copy()
    far[37, 50] = True  # a new obstacle far from the path: it only makes other paths dearer
    assert still_valid(fs, ws, far)
    _, _, d_far = online_field(far)
    assert d_far == pytest.approx(d_old, abs=1e-9)  # what the fresh plan would have found
    door = wall.copy()
    door[3, 30] = True  # the door half shut: the path costs more now
    assert not still_valid(fs, ws, door)
    shortcut = wall.copy()
    shortcut[17:24, 30] = False  # a door opens on the straight line: a fresh plan is much cheaper
    assert not still_valid(fs, ws, shortcut)
    _, _, d_new = online_field(shortcut)
    assert d_new < d_old - 5.0
    off = wall.copy()
    off[ROBOT_CELL[0] - 1: ROBOT_CELL[0] + 2, ROBOT_CELL[1] - 1: ROBOT_CELL[1] + 2] = True  # the robot's cell
    assert not still_valid(fs, ws, off)

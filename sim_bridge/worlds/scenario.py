"""Navigation scenarios: the torch-free description every simulator builds from (numpy only).

A :class:`Scenario` is fully determined by ``(env_type, seed, WorldConfig)``. It holds static geometry
(wall segments, boxes, cylinders), pedestrians with their behaviour, the robot's start and goal, the
shortest feasible path length (grid search over the static map inflated by the robot radius, then
string-pulled against the exact geometry) and a geodesic distance field to the goal used for the
progress reward. See docs/worlds.md for every type and parameter.

The pieces live in their own modules: :mod:`~hdlrm.sim_bridge.worlds.config` (WorldConfig and loading),
:mod:`~hdlrm.sim_bridge.worlds.geometry`, :mod:`~hdlrm.sim_bridge.worlds.reachability` (geodesic grid),
:mod:`~hdlrm.sim_bridge.worlds.layouts` (one module per layout) and
:mod:`~hdlrm.sim_bridge.worlds.registry` (world types by entry point, each with its RNG stream id).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hdlrm.runtime.contract.errors import SimError
from hdlrm.runtime.contract.robot import RobotDescription
from hdlrm.sim_bridge.worlds.config import (
    BEHAVIOURS,
    ENVS_DIR,
    FLOW,
    SOCIAL,
    WAYPOINT,
    LidarSpec,
    WorldConfig,
    default_config,
    load_world_config,
)
from hdlrm.sim_bridge.worlds.geometry import (
    box_segments,
    inside_boxes,
    point_segment_distance,
    segment_segment_distance,
    segments_cross,
    static_clearance,
    thicken_free_walls,
)
from hdlrm.sim_bridge.worlds.layouts.common import Bounds, Flow, integer, uniform
from hdlrm.sim_bridge.worlds.reachability import descend, geodesic_field, string_pull
from hdlrm.sim_bridge.worlds.registry import env_types, world_type

# The names this module exported before it was split (config, geometry, reachability now live beside it).
__all__ = [
    "BEHAVIOURS", "ENVS_DIR", "ENV_TYPES", "EVAL_SEED_OFFSET", "FLOW", "SOCIAL", "WAYPOINT", "LidarSpec",
    "Pedestrians", "Scenario", "WorldConfig", "box_segments", "default_config", "geodesic_field",
    "inside_boxes", "load_world_config", "make_scenario", "point_segment_distance", "segment_segment_distance",
    "segments_cross", "static_clearance",
]

#: Names of the registered world types in stream-id order (the six built-ins first).
ENV_TYPES: tuple[str, ...] = env_types()

#: Training draws scenario seeds in [0, EVAL_SEED_OFFSET); evaluation uses EVAL_SEED_OFFSET + k.
EVAL_SEED_OFFSET = 1_000_000


@dataclass
class Pedestrians:
    """Pedestrians as discs. Arrays have one row per pedestrian (P may be 0)."""

    positions: np.ndarray  # (P, 2)
    velocities: np.ndarray  # (P, 2)
    radius: np.ndarray  # (P,)
    pref_speed: np.ndarray  # (P,)
    goals: np.ndarray  # (P, 2) current target point
    behaviour: np.ndarray  # (P,) int: SOCIAL, FLOW or WAYPOINT
    waypoints: np.ndarray  # (P, 2, 2) the two ends a FLOW pedestrian shuttles between
    height: float = 1.75

    @property
    def count(self) -> int:
        return len(self.radius)

    def copy(self) -> Pedestrians:
        return Pedestrians(
            self.positions.copy(), self.velocities.copy(), self.radius.copy(), self.pref_speed.copy(),
            self.goals.copy(), self.behaviour.copy(), self.waypoints.copy(), self.height,
        )


@dataclass
class Scenario:
    env_type: str
    seed: int
    walls: np.ndarray  # (M, 4) segments x1, y1, x2, y2; box edges included
    boxes: np.ndarray  # (B, 5) cx, cy, half_x, half_y, yaw
    cylinders: np.ndarray  # (K, 3) x, y, radius
    peds: Pedestrians
    start: tuple[float, float, float]
    goal: tuple[float, float]
    shortest_path_length: float  # from start to the goal-tolerance circle (see docs/metrics.md)
    bounds: tuple[float, float, float, float]
    obstacle_height: float
    time_limit_s: float
    robot: RobotDescription
    lidar: LidarSpec
    goal_tolerance: float = 0.3
    ped_robot_awareness: float = 0.5
    #: Free points pedestrians pick new goals from (clearance >= 0.4 m).
    ped_goal_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    #: Geodesic distance (m) to the goal on the inflated grid, inf where blocked; cell (i, j) centre is
    #: (grid_origin[0] + (j + .5) res, grid_origin[1] + (i + .5) res).
    goal_field: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    grid_origin: tuple[float, float] = (0.0, 0.0)
    grid_resolution: float = 0.2
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # string-pulled shortest path

    @property
    def env_index(self) -> int:
        return ENV_TYPES.index(self.env_type)


def make_scenario(env_type: str, seed: int, config: WorldConfig | None = None) -> Scenario:
    """Build the scenario for (env_type, seed); identical output for identical inputs."""
    world = world_type(env_type)
    cfg = config or default_config(env_type)
    # the world's own stream: the built-in stream ids are the historic ENV_TYPES positions (registry.py)
    ss = np.random.SeedSequence([world.stream_id, int(seed)])
    rng = np.random.default_rng(ss)
    for _attempt in range(50):
        walls_l, boxes_l, cyls_l, bounds, flow = world.layout(rng, cfg)
        boxes = np.array(boxes_l, dtype=np.float64).reshape(-1, 5)
        cyls = np.array(cyls_l, dtype=np.float64).reshape(-1, 3)
        walls = np.concatenate([thicken_free_walls(np.array(walls_l, dtype=np.float64).reshape(-1, 4),
                                                   cfg.wall_thickness), box_segments(boxes)])
        sc = (world.place or _place)(rng, cfg, env_type, int(seed), walls, boxes, cyls, bounds, flow)
        if sc is not None:
            return sc
    raise SimError(f"could not place start and goal for {env_type} seed {seed}: config too cluttered")


def _place(rng: np.random.Generator, cfg: WorldConfig, env_type: str, seed: int, walls: np.ndarray, boxes: np.ndarray,
           cyls: np.ndarray, bounds: Bounds, flow: Flow | None) -> Scenario | None:
    robot = cfg.robot
    res = cfg.grid_resolution
    xmin, ymin, xmax, ymax = bounds
    nw, nh = max(1, int(math.ceil((xmax - xmin) / res))), max(1, int(math.ceil((ymax - ymin) / res)))
    cx = xmin + (np.arange(nw) + 0.5) * res
    cy = ymin + (np.arange(nh) + 0.5) * res
    gx, gy = np.meshgrid(cx, cy)
    clear = static_clearance(gx, gy, walls, cyls, boxes)
    free = clear > robot.radius
    spawn_ok = clear > robot.radius + cfg.spawn_clearance
    cand = np.argwhere(spawn_ok)
    if len(cand) < 2:
        return None
    d_lo, d_hi = cfg.start_goal_distance
    for _ in range(20):
        gi, gj = cand[int(rng.integers(len(cand)))]
        field = geodesic_field(free, (int(gi), int(gj)), res)
        goal = np.array([gx[gi, gj], gy[gi, gj]])
        eu = np.hypot(gx - goal[0], gy - goal[1])
        ok = spawn_ok & np.isfinite(field) & (eu >= d_lo) & (eu <= d_hi) & (field <= cfg.max_path_ratio * eu)
        starts = np.argwhere(ok)
        if len(starts) == 0:
            continue
        si, sj = starts[int(rng.integers(len(starts)))]
        # jitter inside the cell keeps positions continuous; clearance margin absorbs it
        start_xy = np.array([gx[si, sj], gy[si, sj]]) + rng.uniform(-0.3, 0.3, 2) * res
        goal_xy = goal + rng.uniform(-0.3, 0.3, 2) * res
        cells = descend(field, (int(si), int(sj)))
        pts = np.array([[gx[i, j], gy[i, j]] for i, j in cells])
        pts[0], pts[-1] = start_xy, goal_xy
        path = string_pull(pts, walls, cyls, boxes, robot.radius * 0.999)
        length = float(np.hypot(*np.diff(path, axis=0).T).sum())
        # the tolerance circle is reached cfg.goal_tolerance before the goal
        shortest = max(length - cfg.goal_tolerance, 0.0)
        break
    else:
        return None
    yaw = float(rng.uniform(-math.pi, math.pi))
    time_limit = max(cfg.time_limit_min_s, cfg.time_limit_factor * shortest / robot.v_max)
    ped_pts_mask = clear > 0.45
    ped_goal_points = np.stack([gx[ped_pts_mask], gy[ped_pts_mask]], axis=1)
    peds = _spawn_peds(rng, cfg, ped_goal_points, start_xy, goal_xy, flow, walls)
    return Scenario(
        env_type=env_type, seed=seed, walls=walls, boxes=boxes, cylinders=cyls, peds=peds,
        start=(float(start_xy[0]), float(start_xy[1]), yaw), goal=(float(goal_xy[0]), float(goal_xy[1])),
        shortest_path_length=shortest, bounds=(float(xmin), float(ymin), float(xmax), float(ymax)),
        obstacle_height=cfg.obstacle_height, time_limit_s=float(time_limit), robot=robot, lidar=cfg.lidar,
        goal_tolerance=cfg.goal_tolerance, ped_robot_awareness=cfg.ped_robot_awareness,
        ped_goal_points=ped_goal_points, goal_field=field.astype(np.float32), grid_origin=(xmin, ymin),
        grid_resolution=res, path=path,
    )


def _spawn_peds(rng: np.random.Generator, cfg: WorldConfig, points: np.ndarray, start: np.ndarray, goal: np.ndarray,
                flow: Flow | None, walls_for_los: np.ndarray) -> Pedestrians:
    n = integer(rng, cfg.n_peds) if len(points) else 0
    names = list(cfg.ped_behaviours)
    weights = np.array([cfg.ped_behaviours[k] for k in names], dtype=np.float64)
    if flow is None and "flow" in names:  # flows only exist where the layout defines an axis
        weights[names.index("flow")] = 0.0
    pos: list[np.ndarray] = []
    rad: list[float] = []
    far = points[np.hypot(*(points - start).T) >= cfg.ped_spawn_distance] if len(points) else points
    for _ in range(n * 20):
        if len(pos) >= n or len(far) == 0:
            break
        p = far[int(rng.integers(len(far)))] + rng.uniform(-0.05, 0.05, 2)
        r = uniform(rng, cfg.ped_radius)
        if all(math.hypot(p[0] - q[0], p[1] - q[1]) > r + rq + 0.1 for q, rq in zip(pos, rad, strict=True)):
            pos.append(p)
            rad.append(r)
    n = len(pos)
    positions = np.array(pos, dtype=np.float64).reshape(-1, 2)
    radius = np.array(rad, dtype=np.float64)
    speed = rng.uniform(cfg.ped_speed[0], cfg.ped_speed[1], n)
    beh = np.array([BEHAVIOURS[names[k]] for k in rng.choice(len(names), n, p=weights / weights.sum())]
                   if n and weights.sum() > 0 else [SOCIAL] * n, dtype=np.int64)
    # a visible goal: the first of 8 candidates not behind a wall (walkers do not aim through walls)
    cand = points[rng.integers(len(points), size=(n, 8))] if n else np.zeros((0, 8, 2))
    blocked = segments_cross(np.broadcast_to(positions[:, None, :], cand.shape), cand, walls_for_los[None, None])
    first = np.where(blocked.all(axis=1), 0, np.argmax(~blocked, axis=1))
    goals = cand[np.arange(n), first] if n else np.zeros((0, 2))
    waypoints = np.repeat(positions[:, None, :], 2, axis=1)
    if flow is not None and n:
        (x0, x1), (y0, y1) = flow
        lanes = rng.uniform(y0, y1, (n, 2))
        direction = rng.random(n) < 0.5
        wa = np.stack([np.where(direction, x0, x1), lanes[:, 0]], axis=1)
        wb = np.stack([np.where(direction, x1, x0), lanes[:, 1]], axis=1)
        waypoints = np.stack([wa, wb], axis=1)
        isflow = beh == FLOW
        goals = np.where(isflow[:, None], wb, goals)
    # start moving toward the goal at preferred speed (no standing start transient)
    d = goals - positions
    nrm = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-6)[:, None] if n else np.ones((0, 1))
    vel = d / nrm * speed[:, None] if n else np.zeros((0, 2))
    return Pedestrians(positions, vel, radius, speed, goals.astype(np.float64), beh, waypoints, cfg.ped_height)

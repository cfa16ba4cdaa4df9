"""The runtime's guidance (hdlrm.runtime.guidance) in the fast simulator, for evaluation and training.

``SimGuidance(mode, n_envs)`` keeps one guidance state per environment and, each control step, replaces
the goal a policy sees with the sub-goal: ``apply(sim, obs)`` rewrites ``obs["goal"]`` (what DWA / APF /
greedy read) and ``obs["state"]`` (the learned policy's goal distance and bearing), in the same layout.
The simulator's own goal, success test and reward are untouched. All environments are handled together
(:mod:`hdlrm.runtime.guidance.batched_planning`, :mod:`hdlrm.runtime.guidance.batched_map`): per-env Python
calls cost more than the arithmetic.

* ``map``: the world's true static occupancy (walls, boxes, cylinders; no pedestrians) rasterised at
  ``resolution_m``, given to the runtime's planner (planning_costmap + FieldPlanner) as a static map. One
  distance field per episode (the goal is fixed); every step each env gets ``FieldPlanner.subgoal`` of its
  pose, computed for all envs at once with bit-identical results.
* ``online``: behaves like the runtime's Guidance engine (runtime/guidance/guidance.py), with its parameters
  (``[guidance]`` defaults of hdlrm.runtime.config.GuidanceConfig): a guidance tick every
  ``1 / rate_hz`` of sim time (5 Hz: every 2nd control step, counted from the episode's start), which
  integrates the newest scan into the env's rolling log-odds map (unknown cells free) and computes the
  sub-goal, held until the next tick (all envs tick together, as one guidance thread would serve many
  robots; an episode that starts between ticks drives to its goal until the next one, as the runtime's
  loop does before its first sub-goal: counted in ``before_first_tick``, while ``no_path`` counts only the
  steps the planner found no path). A tick replans when there is no plan yet, the map was re-centred,
  the plan is ``replan_period_s`` old (1 s), the robot is off the computed field, or an obstacle seen on
  the map lies on the next ``blocked_ahead_m`` of the path -- the runtime's rules. Replans are bounded to
  ``max_replans_per_step`` per vector step (forced ones first, then the oldest plans; a deferred env keeps
  following its previous plan) and batched into one wavefront; they search the map max-pooled to
  ``plan_resolution_m`` with the robot radius grown by the pooling (a superset of the cells the runtime's
  fine-grid inflation blocks).
* ``none``: the goal itself (today's behaviour).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from hdlrm.runtime.config import GuidanceConfig
from hdlrm.runtime.contract.config_loader import check_ranges, field_range, ranged
from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.runtime.contract.model_meta import SUBGOAL_DISTANCES
from hdlrm.runtime.contract.observation import build_state
from hdlrm.runtime.guidance.batched_map import BatchedOnlineMap
from hdlrm.runtime.guidance.batched_planning import (
    FieldStack,
    WaveScratch,
    cost_to_go,
    distance_fields,
    path_blocked,
    paths_still_valid,
    pool_occupied,
    pooled_costmaps,
    subgoals,
)
from hdlrm.runtime.guidance.costmap import Costmap, GridGeometry, planning_costmap
from hdlrm.runtime.guidance.online_map import OnlineMapConfig
from hdlrm.runtime.guidance.planner import FieldPlanner, NoPath, nearest_free
from hdlrm.runtime.guidance.subgoal import state_goal
from hdlrm.sim_bridge.worlds.geometry import inside_boxes, point_segment_distance
from hdlrm.sim_bridge.worlds.scenario import Scenario

GUIDANCE_MODES = ("none", "map", "online")
#: Training also accepts "mixed": even env slots use map guidance, odd ones online.
TRAINING_GUIDANCE = (*GUIDANCE_MODES, "mixed")


def true_occupancy(sc: Scenario, resolution_m: float = 0.1, margin_m: float = 0.5) -> tuple[np.ndarray, GridGeometry]:
    """The scenario's static geometry as an OccupancyGrid-style int8 array (100 = a cell the geometry
    touches, 0 = free) and its placement; pedestrians are not in it (a map server would not have them).

    A cell is occupied when its centre lies within half a cell diagonal of a wall, box or cylinder
    (``static_clearance <= resolution_m / sqrt(2)``). Each object is tested only on the cells of its own
    bounding box grown by that distance (the same per-cell distances as testing every cell against every
    object, ~20x less work: a structured world has 30-odd walls and 15,000 cells)."""
    xmin, ymin, xmax, ymax = sc.bounds
    xmin, ymin = xmin - margin_m, ymin - margin_m
    w = int(math.ceil((xmax + margin_m - xmin) / resolution_m))
    h = int(math.ceil((ymax + margin_m - ymin) / resolution_m))
    geo = GridGeometry(xmin, ymin, resolution_m, w, h)
    thr = resolution_m * math.sqrt(0.5)
    occ = np.zeros((h, w), bool)

    def cells(x0: float, y0: float, x1: float, y1: float) -> tuple[slice, slice, np.ndarray, np.ndarray] | None:
        """The cells whose centres can lie within thr of the box [x0, x1] x [y0, y1], and those centres."""
        j0 = max(0, int(math.floor((x0 - thr - xmin) / resolution_m)) - 1)
        j1 = min(w, int(math.ceil((x1 + thr - xmin) / resolution_m)) + 1)
        i0 = max(0, int(math.floor((y0 - thr - ymin) / resolution_m)) - 1)
        i1 = min(h, int(math.ceil((y1 + thr - ymin) / resolution_m)) + 1)
        if i0 >= i1 or j0 >= j1:
            return None
        cx, cy = geo.centre(np.arange(i0, i1)[:, None], np.arange(j0, j1)[None, :])
        return (slice(i0, i1), slice(j0, j1), np.broadcast_to(cx, (i1 - i0, j1 - j0)),
                np.broadcast_to(cy, (i1 - i0, j1 - j0)))

    walls = np.asarray(sc.walls, np.float64).reshape(-1, 4)
    for k in range(len(walls)):
        x1, y1, x2, y2 = walls[k]
        box = cells(min(x1, x2), min(y1, y2), max(x1, x2), max(y1, y2))
        if box is not None:
            si, sj, cx, cy = box
            occ[si, sj] |= point_segment_distance(cx, cy, walls[k: k + 1])[..., 0] <= thr
    cyl = np.asarray(sc.cylinders, np.float64).reshape(-1, 3)
    for k in range(len(cyl)):
        x, y, r = cyl[k]
        box = cells(x - r, y - r, x + r, y + r)
        if box is not None:
            si, sj, cx, cy = box
            dc = np.hypot(cx[..., None] - cyl[k: k + 1, 0], cy[..., None] - cyl[k: k + 1, 1])
            occ[si, sj] |= np.maximum(dc - cyl[k: k + 1, 2], 0.0)[..., 0] <= thr
    boxes = np.asarray(sc.boxes, np.float64).reshape(-1, 5)
    for k in range(len(boxes)):
        bx, by, hx, hy, _ = boxes[k]
        rad = math.hypot(hx, hy)
        box = cells(bx - rad, by - rad, bx + rad, by + rad)
        if box is not None:
            si, sj, cx, cy = box
            occ[si, sj] |= inside_boxes(cx, cy, boxes)  # all boxes: the same cos/sin as static_clearance's
    return np.where(occ, 100, 0).astype(np.int8), geo


#: The runtime's guidance defaults ([guidance] in deploy/runtime.toml): the one place the simulator's
#: look-ahead, planner and online-guidance timing come from.
_RUNTIME = GuidanceConfig()
_RUNTIME_FIELDS = {f.name: f for f in fields(GuidanceConfig)}


def _like_runtime(name: str, default: float | None = None) -> Any:
    """A field with the range of the runtime's [guidance] ``name`` (GuidanceConfig) and its default (or
    ``default``)."""
    lo_hi = field_range(_RUNTIME_FIELDS[name])
    assert lo_hi is not None, name
    return ranged(getattr(_RUNTIME, name) if default is None else default, *lo_hi)


@dataclass
class SimGuidanceConfig:
    """The simulator's guidance settings. Every number is checked on construction (ConfigError, a
    ValueError, naming the field and its range): the fields the runtime has too take the runtime's
    [guidance] default and range (GuidanceConfig), the simulator's own ones the ranges below."""

    lookahead_m: float = _like_runtime("lookahead_m")
    robot_radius_m: float = _like_runtime("robot_radius_m")
    inflation_m: float = _like_runtime("inflation_m")
    plan_resolution_m: float = _like_runtime("plan_resolution_m")
    #: online: replan when a seen obstacle lies on this much of the path ahead, and compute the field this
    #: much path beyond the robot (the runtime engine's rules, GuidanceConfig.blocked_ahead_m / plan_margin_m)
    blocked_ahead_m: float = _like_runtime("blocked_ahead_m")
    plan_margin_m: float = _like_runtime("plan_margin_m")
    #: the true map's and the online map's cell size (the runtime's online_resolution_m)
    resolution_m: float = _like_runtime("online_resolution_m")
    #: online: the guidance tick rate (mapping, replanning checks, the sub-goal) and the replanning period,
    #: in sim time, as the runtime's guidance thread
    rate_hz: float = _like_runtime("rate_hz")
    replan_period_s: float = _like_runtime("replan_period_s")
    #: online map side. Smaller than the runtime's 40 m (the worlds are < 15 m across; a map centred on the
    #: start covers them, and the planner searches the unknown space around them too); the runtime's range
    online_size_m: float = _like_runtime("online_size_m", 24.0)
    #: online: at most this many periodic replans per vector step over all envs (forced ones always run:
    #: first plan, re-centred map, off the field, path blocked); the rest wait for the next period (0 = only
    #: forced replans)
    max_replans_per_step: int = ranged(64, 0, None)
    #: online: a periodic replan is skipped when the env's current path, costed on the costmap now, is within
    #: 1 + this of a lower bound of every path a fresh plan could find (batched_planning.paths_still_valid;
    #: 0 = only when the replan cannot find a cheaper path)
    keep_tolerance: float = ranged(0.0, 0.0, None)
    online_map: OnlineMapConfig = field(default_factory=OnlineMapConfig)
    #: what the learned policy's goal distance input is (PolicyMetadata.subgoal_distance): "lookahead" = the
    #: distance to the sub-goal; "path" = that plus the field's cost-to-go from the sub-goal to the goal
    #: (hdlrm.runtime.guidance.subgoal.state_goal). The planners' obs["goal"] is the sub-goal either way.
    subgoal_distance: str = "lookahead"

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if field_range(f) is None:
                continue
            integer = isinstance(f.default, int)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral if integer else numbers.Real):
                kind = "an integer" if integer else "a number"
                raise ConfigError(f"SimGuidanceConfig.{f.name} = {value!r} is not {kind}")
            if not math.isfinite(value):
                raise ConfigError(f"SimGuidanceConfig.{f.name} = {value!r} is not finite")
        check_ranges(self, "SimGuidanceConfig", recurse=False)
        if self.subgoal_distance not in SUBGOAL_DISTANCES:
            raise ConfigError(f"SimGuidanceConfig.subgoal_distance = {self.subgoal_distance!r} is not one of "
                              f"{', '.join(SUBGOAL_DISTANCES)}")
        if not isinstance(self.online_map, OnlineMapConfig):
            raise ConfigError(f"SimGuidanceConfig.online_map = {self.online_map!r} is not an OnlineMapConfig")


def for_model(cfg: SimGuidanceConfig | None, meta: Any) -> SimGuidanceConfig:
    """``cfg`` (default: SimGuidanceConfig()) with the goal distance the model was trained to see (its
    metadata's subgoal_distance; planners' metadata have none: "lookahead"). Evaluation calls this, so a
    model is always handed the state input its training defined."""
    base = cfg or SimGuidanceConfig()
    want = str(getattr(meta, "subgoal_distance", "lookahead"))
    return base if base.subgoal_distance == want else replace(base, subgoal_distance=want)


class SimGuidance:
    def __init__(self, mode: str, n_envs: int, cfg: SimGuidanceConfig | None = None):
        if mode not in TRAINING_GUIDANCE:
            raise ValueError(f"unknown guidance '{mode}' (choose from {', '.join(TRAINING_GUIDANCE)})")
        if cfg is not None and cfg.subgoal_distance not in SUBGOAL_DISTANCES:
            raise ValueError(f"unknown subgoal_distance '{cfg.subgoal_distance}' (choose from "
                             f"{', '.join(SUBGOAL_DISTANCES)})")
        self.mode = mode
        #: per env slot: "map" or "online" ("mixed" alternates), or "none"
        self.modes = [("map" if i % 2 == 0 else "online") if mode == "mixed" else mode for i in range(n_envs)]
        self.cfg = cfg or SimGuidanceConfig()
        c = self.cfg
        self.n = n_envs
        self._map_envs = np.array([i for i, m in enumerate(self.modes) if m == "map"], np.int64)
        self._online_envs = np.array([i for i, m in enumerate(self.modes) if m == "online"], np.int64)
        self._seed = np.full(n_envs, -1, np.int64)
        self.fields = FieldStack.empty(n_envs)
        self.subgoal = np.zeros((n_envs, 2))
        #: per env: the path's cost-to-go from its sub-goal to the goal, in metres (0 = no path / at the goal)
        self.beyond = np.zeros(n_envs)
        self._held_beyond = np.zeros(n_envs)
        #: per env: the point the learned policy's state was last built toward (apply(); _state_goal)
        self.state_goal = np.zeros((n_envs, 2))
        self.no_path = 0  # steps on which an env's planner had no path (it was given the goal itself)
        #: online: steps of an episode before its first guidance tick (the env is given the goal itself, as the
        #: runtime's loop before its first sub-goal); not in no_path, which counts only planner failures
        self.before_first_tick = 0
        self.replans = 0
        self.kept = 0  # periodic replans skipped: the field could not change near the robot's path
        self.deferred = 0  # online replans that waited for a later step (the per-step bound)
        self.triggers: dict[str, int] = {"first": 0, "recentred": 0, "period": 0, "off_field": 0, "blocked": 0,
                                         "no_path": 0}
        self.maps: BatchedOnlineMap | None = None
        if len(self._online_envs):
            mc = OnlineMapConfig(**{**c.online_map.__dict__, "size_m": c.online_size_m,
                                    "resolution_m": c.resolution_m})
            self.maps = BatchedOnlineMap(n_envs, mc)
        self._plan_step = np.zeros(n_envs, np.int64)  # episode step of each env's last plan
        self._plan_recentre = np.zeros(n_envs, np.int64)
        self._has_plan = np.zeros(n_envs, bool)
        #: online: each field's wave stop cell and stopping bound (paths_still_valid's lower bound where the
        #: wave stopped before a cell)
        self._stop = np.full((n_envs, 2), -1, np.int64)
        self._bound = np.full(n_envs, np.inf)
        self._held = np.zeros((n_envs, 2))  # online: the last tick's sub-goal (or the goal: no path)
        self._held_no_path = np.zeros(n_envs, bool)  # online: the last tick found no path (held = the goal)
        self._before_tick = np.zeros(n_envs, bool)  # online: no tick yet in this episode (held = the goal)
        self._wave = WaveScratch()
        self._clock = 0  # apply() calls = control steps: the guidance ticks every tick_steps of them

    @property
    def tick_steps(self) -> int:
        return max(1, int(round(1.0 / (self.cfg.rate_hz * self._dt))))

    # --- map ------------------------------------------------------------------------------------------
    def _new_map_episode(self, i: int, sc: Scenario) -> None:
        c = self.cfg
        occ, geo = true_occupancy(sc, c.resolution_m)
        cm = planning_costmap(occ, geo, c.robot_radius_m, c.inflation_m, c.plan_resolution_m)
        self.replans += 1
        try:
            pl = FieldPlanner(cm, (float(sc.goal[0]), float(sc.goal[1])))
        except NoPath:
            self.fields.clear(i)
            return
        g = pl.costmap.geometry
        vis = pl.costmap.occupied if pl.costmap.occupied is not None else pl.costmap.blocked
        self.fields.set(i, pl.field.dist, vis, (g.origin_x, g.origin_y), g.resolution, pl.field.goal_cell, pl.goal)

    def _map_subgoals(self, idx: np.ndarray, x: np.ndarray, y: np.ndarray, goal: np.ndarray) -> None:
        have = self.fields.valid[idx]
        sub = goal[idx].copy()
        if have.any():
            s, ok = subgoals(self.fields, idx[have], x[idx[have]], y[idx[have]], self.cfg.lookahead_m)
            rows = np.nonzero(have)[0]
            sub[rows[ok]] = s[ok]
            self.no_path += int((~ok).sum())
        self.no_path += int((~have).sum())
        self.subgoal[idx] = sub
        if self.cfg.subgoal_distance == "path":
            self.beyond[idx] = self._beyond(idx, sub, goal[idx])

    def _beyond(self, idx: np.ndarray, sub: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Cost-to-go from each env's sub-goal (0 where the sub-goal is the goal: no path, or near the end;
        the straight distance where the field has no value at the sub-goal's cell)."""
        out = np.zeros(len(idx))
        at_goal = np.all(sub == goal, axis=1)
        live = np.nonzero(~at_goal & self.fields.valid[idx])[0]
        if live.size:
            c = cost_to_go(self.fields, idx[live], sub[live, 0], sub[live, 1])
            straight = np.hypot(goal[live, 0] - sub[live, 0], goal[live, 1] - sub[live, 1])
            out[live] = np.where(np.isfinite(c), c, straight)
        return out

    # --- online ---------------------------------------------------------------------------------------
    def _new_online_episode(self, i: int, sc: Scenario) -> None:
        assert self.maps is not None
        self.maps.reset(i, (float(sc.start[0]), float(sc.start[1])))
        self.fields.clear(i)
        self._has_plan[i] = False
        self._held[i] = sc.goal
        self._held_no_path[i] = False
        self._before_tick[i] = True

    def _replan(self, idx: np.ndarray, x: np.ndarray, y: np.ndarray, goal: np.ndarray, steps: np.ndarray) -> None:
        """New fields for envs idx: their online maps as costmaps at the planning resolution (obstacles
        max-pooled, then inflated on the coarse grid with the robot radius grown by the pooling's reach, so
        every coarse cell the runtime's fine-grid inflation + pooling blocks is blocked here too), one batched
        wavefront, stopped once each robot's cell is final + ``plan_margin_m`` (FieldPlanner's margin)."""
        assert self.maps is not None
        c, m = self.cfg, self.maps
        f, cres = self._plan_grid()
        blocked, cost, occ, radius = self._costmaps(idx)
        goals, stops, rows = [], [], []
        snap = max(1, int(round(0.6 / cres)))
        for k, i in enumerate(map(int, idx)):
            self.replans += 1
            self._plan_step[i] = steps[i]
            self._plan_recentre[i] = m.recentred[i]
            self._has_plan[i] = True
            g = GridGeometry(float(m.origin[i, 0]), float(m.origin[i, 1]), cres, blocked.shape[2], blocked.shape[1])
            gi, gj = g.cell_of(float(goal[i, 0]), float(goal[i, 1]))
            cell: tuple[int, int] | None = (gi, gj)
            if not g.inside(gi, gj):
                cell = None
            elif blocked[k, gi, gj]:  # FieldPlanner: a blocked goal plans to the nearest free cell in 0.6 m
                cell = nearest_free(Costmap(g, blocked[k], cost[k]), gi, gj, snap)
            if cell is None:
                self.fields.clear(i)  # NoPath: the goal is off the map or inside an obstacle
                continue
            si, sj = g.cell_of(float(x[i]), float(y[i]))
            goals.append(cell)
            stops.append((si, sj) if g.inside(si, sj) else (-1, -1))
            rows.append(k)
        if not rows:
            return
        sel = np.array(rows)
        dist = distance_fields(blocked[sel], cost[sel], np.array(goals), np.array(stops),
                               stop_margin=c.plan_margin_m / cres, toward_stop=True, scratch=self._wave)
        for r, k in enumerate(rows):
            i = int(idx[k])
            self._bound[i], self._stop[i] = self._wave.bounds[r], stops[r]
            self.fields.set(i, dist[r], occ[k], (float(m.origin[i, 0]), float(m.origin[i, 1])), cres, goals[r],
                            (float(goal[i, 0]), float(goal[i, 1])))

    def _plan_grid(self) -> tuple[int, float]:
        """(pooling factor, planning cell size) of the online replans."""
        assert self.maps is not None
        f = max(1, int(round(self.cfg.plan_resolution_m / self.maps.res)))
        return f, self.maps.res * f

    def _costmaps(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Envs idx's online maps as planning costmaps (blocked, cost, obstacles) and the robot radius they
        were inflated with: obstacles max-pooled to the planning resolution, then inflated on the coarse
        grid with the radius grown by the pooling's reach, so every coarse cell the runtime's fine-grid
        inflation + pooling blocks is blocked here too."""
        assert self.maps is not None
        c, m = self.cfg, self.maps
        f, cres = self._plan_grid()
        radius = c.robot_radius_m + (f - 1) * m.res * math.sqrt(2.0)
        blocked, cost, occ = pooled_costmaps(m.occupied(idx), f, radius / cres, c.inflation_m / cres)
        return blocked, cost, occ, radius

    def _still_valid(self, idx: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Periodic replans that a fresh plan could not improve on by more than ``keep_tolerance``
        (batched_planning.paths_still_valid: the robot is on its field and its current path, costed on
        the map now, is within the tolerance of a lower bound of any new path) are skipped: the env keeps
        the field it follows. Counted in ``kept``."""
        assert self.maps is not None
        m = self.maps
        valid = np.zeros(len(idx), bool)
        have = self.fields.valid[idx] & (self._plan_recentre[idx] == m.recentred[idx])
        if have.any():
            sel = idx[have]
            c = self.cfg
            f, cres = self._plan_grid()
            radius = c.robot_radius_m + (f - 1) * m.res * math.sqrt(2.0)
            valid[have] = paths_still_valid(self.fields, sel, x[sel], y[sel], pool_occupied(m.occupied(sel), f),
                                            radius / cres, c.inflation_m / cres, tolerance=c.keep_tolerance,
                                            bounds=self._bound[sel], stops=self._stop[sel])
        self.kept += int(valid.sum())
        return valid

    def _online_tick(self, idx: np.ndarray, sim: Any, x: np.ndarray, y: np.ndarray, goal: np.ndarray) -> None:
        assert self.maps is not None
        lid = sim.lidar
        m = self.maps
        m.update(idx, x[idx], y[idx], sim.pose[idx, 2], sim._last_lidar[idx], lid.angle_min, lid.angle_increment,
                 lid.range_min, lid.range_max)
        steps = np.asarray(sim.steps, np.int64)
        # the runtime's replanning rules, in order of urgency
        forced = np.zeros(len(idx), bool)
        why = np.full(len(idx), "", object)
        first = ~self._has_plan[idx]
        why[first] = "first"
        recentred = self._has_plan[idx] & (m.recentred[idx] != self._plan_recentre[idx])
        why[recentred & (why == "")] = "recentred"
        forced |= first | recentred
        field_ok = self.fields.valid[idx] & ~forced
        if field_ok.any():
            sel = idx[field_ok]
            blocked, reach = path_blocked(self.fields, sel, x[sel], y[sel], m.logodds, m.cfg.occupied_logodds,
                                          m.origin, m.res, self.cfg.blocked_ahead_m)
            rows = np.nonzero(field_ok)[0]
            why[rows[~reach & (why[rows] == "")]] = "off_field"
            why[rows[blocked & (why[rows] == "")]] = "blocked"
            forced[rows] |= ~reach | blocked
        nofield = self._has_plan[idx] & ~self.fields.valid[idx] & ~forced
        why[nofield] = "no_path"  # the last replan found no path: the runtime retries every tick
        forced |= nofield
        # periodic replans on a clock shared by all envs (every replan_period_s; a plan at least half a period
        # old is renewed), so they run as one wavefront: a wave costs about as many vector steps for 1 env as
        # for 16 (docs/guidance.md); plans stay 0.5-1.5 s old, 1 s on average, as the runtime's
        age = steps[idx] - self._plan_step[idx]
        period = max(1, int(round(self.cfg.replan_period_s / self._dt)))
        due = np.zeros(len(idx), bool)
        if self._clock % period == 0:
            due = ~forced & (age * self._dt >= 0.5 * self.cfg.replan_period_s - 1e-9)
            due[due] = ~self._still_valid(idx[due], x, y)
        why[due] = "period"
        periodic = np.nonzero(due)[0][np.argsort(-age[due], kind="stable")]
        budget = max(0, self.cfg.max_replans_per_step - self._replans_this_step)
        take = np.concatenate([np.nonzero(forced)[0], periodic[:budget]])  # forced ones always run
        self.deferred += max(0, len(periodic) - budget)
        for k in take:
            self.triggers[str(why[k])] += 1
        if len(take):
            self._replans_this_step += len(take)
            self._replan(idx[np.sort(take)], x, y, goal, steps)
        have = self.fields.valid[idx]
        sub = goal[idx].copy()
        found = np.zeros(len(idx), bool)
        if have.any():
            s, ok = subgoals(self.fields, idx[have], x[idx[have]], y[idx[have]], self.cfg.lookahead_m)
            rows = np.nonzero(have)[0]
            sub[rows[ok]] = s[ok]
            found[rows[ok]] = True
        self._held[idx] = sub
        self._held_no_path[idx] = ~found  # (a sub-goal equal to the goal near the end of a path is a path)
        self._before_tick[idx] = False
        if self.cfg.subgoal_distance == "path":
            self._held_beyond[idx] = self._beyond(idx, sub, goal[idx])

    def apply(self, sim: Any, obs: dict[str, Any]) -> dict[str, Any]:
        """Sub-goals for every env after the latest step/reset; rewrites obs['goal'] and obs['state']."""
        if self.mode == "none":
            return obs
        self._dt = float(sim.control_period_s)
        self._replans_this_step = 0
        seeds = np.asarray(sim.ep_seed, np.int64)
        for i in map(int, np.nonzero(seeds != self._seed)[0]):
            self._seed[i] = seeds[i]
            sc = sim.scenario(i)
            if self.modes[i] == "map":
                self._new_map_episode(i, sc)
            elif self.modes[i] == "online":
                self._new_online_episode(i, sc)
        x, y = np.array(sim.pose[:, 0], np.float64), np.array(sim.pose[:, 1], np.float64)
        goal = np.array(sim.goal, np.float64)
        if len(self._map_envs):
            self._map_subgoals(self._map_envs, x, y, goal)
        if len(self._online_envs):
            on = self._online_envs
            if self._clock % self.tick_steps == 0:  # the guidance thread's tick, for all envs at once
                self._online_tick(on, sim, x, y, goal)
            self.subgoal[on] = self._held[on]
            self.beyond[on] = self._held_beyond[on]
            self.no_path += int(self._held_no_path[on].sum())
            self.before_first_tick += int(self._before_tick[on].sum())
        self._clock += 1
        out = dict(obs)
        out["goal"] = self.subgoal.copy()
        self.state_goal = self._state_goal(x, y)
        if "state" in obs:
            p, v = sim.pose, sim.vel
            out["state"] = build_state(p[:, 0], p[:, 1], p[:, 2], self.state_goal[:, 0], self.state_goal[:, 1],
                                       v[:, 0], v[:, 1], sim.state_spec)
        return out

    def _state_goal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The goal point the learned policy's state is built toward: the sub-goal, or with
        ``subgoal_distance = "path"`` the point in its direction at its distance plus the cost-to-go."""
        if self.cfg.subgoal_distance != "path":
            return self.subgoal.copy()
        gx, gy = state_goal(x, y, self.subgoal[:, 0], self.subgoal[:, 1], self.beyond)
        return np.stack([gx, gy], axis=1)


class RobotView:
    """One robot outside the fast simulator (pybullet) as the batch of one that :meth:`SimGuidance.apply`
    reads: ``start(scenario)`` at each episode, ``observe(x, y, yaw, v, omega, ranges)`` every control
    step, then ``guidance.apply(view, obs)``. The same guidance code and parameters as the fast simulator,
    so a scenario's sub-goals differ only by where physics put the robot."""

    n_envs = 1

    def __init__(self, lidar: Any, state_spec: Any, control_period_s: float):
        self.lidar, self.state_spec, self.control_period_s = lidar, state_spec, float(control_period_s)
        self.pose, self.vel, self.goal = np.zeros((1, 3)), np.zeros((1, 2)), np.zeros((1, 2))
        self.ep_seed = np.full(1, -1, np.int64)
        self.steps = np.zeros(1)
        self._last_lidar = np.full((1, lidar.beams), np.inf, np.float32)
        self._scenario: Scenario | None = None

    def start(self, sc: Scenario) -> None:
        self._scenario = sc
        self.ep_seed[0] = sc.seed
        self.goal[0] = sc.goal
        self.steps[0] = -1  # observe() counts the episode's control steps from 0

    def observe(self, x: float, y: float, yaw: float, v: float, omega: float, ranges: np.ndarray) -> None:
        self.pose[0] = (x, y, yaw)
        self.vel[0] = (v, omega)
        self._last_lidar[0] = ranges
        self.steps[0] += 1

    def scenario(self, i: int) -> Scenario:
        if self._scenario is None:
            raise RuntimeError("call start(scenario) first")
        return self._scenario


class GuidedVecEnv:
    """A VecNavSim whose observations carry sub-goals (training and validation with guidance).

    ``obs["state"]`` is rebuilt toward each env's sub-goal after every reset and step; for the rows that
    ended, ``info["final_obs"]["state"]`` is rebuilt toward the sub-goal the policy was following at the
    final pose, so the bootstrap target of a timeout sees what the policy saw. Rewards, success and
    collisions are the simulator's own (toward the real goal).
    """

    def __init__(self, sim: Any, mode: str, cfg: SimGuidanceConfig | None = None):
        self.sim = sim
        self.n_envs = sim.n_envs
        self.guidance = SimGuidance(mode, sim.n_envs, cfg)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sim, name)

    def _guided(self, obs: dict[str, Any]) -> dict[str, Any]:
        out = self.guidance.apply(self.sim, obs)
        out.pop("goal", None)  # apply() also sets the planners' goal; the model observation has no such key
        return out

    def reset(self, seed: int | None = None) -> dict[str, Any]:
        return self._guided(self.sim.reset(seed))

    def step(self, actions: np.ndarray) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        g = self.guidance
        prev_sub, prev_beyond = g.subgoal.copy(), g.beyond.copy()
        obs, reward, term, trunc, info = self.sim.step(actions)
        done = np.asarray(info["done"])
        if done.any() and "final_obs" in info and "state" in info["final_obs"]:
            fp = np.asarray(info["final_pose"])
            if g.cfg.subgoal_distance == "path":
                prev_sub = np.stack(state_goal(fp[:, 0], fp[:, 1], prev_sub[:, 0], prev_sub[:, 1], prev_beyond), axis=1)
            st = build_state(fp[:, 0], fp[:, 1], fp[:, 2], prev_sub[:, 0], prev_sub[:, 1], self.sim.vel[:, 0],
                             self.sim.vel[:, 1], self.sim.state_spec)
            final_state = np.array(info["final_obs"]["state"], copy=True)
            final_state[done] = st[done]
            final_state[done, 3:] = np.asarray(info["final_obs"]["state"])[done, 3:]  # velocities as recorded
            info["final_obs"] = {**info["final_obs"], "state": final_state}
        return self._guided(obs), reward, term, trunc, info

    def close(self) -> None:
        self.sim.close()

"""Source selection and the guidance engine the runtime runs in its own thread.

Sources, first available wins (``guidance.mode = "auto"``):

1. ``plan``: the latest ``nav_msgs/Path`` on ``topics.plan`` (Nav2's planner_server or any global
   planner), younger than ``plan_timeout_s`` and ending within 1 m of our goal;
2. ``map``: our planner (wavefront on the inflated costmap) over the latest ``nav_msgs/OccupancyGrid`` on
   ``topics.map`` (map_server, slam_toolbox);
3. ``online``: our planner over the rolling map built from the robot's own scans;
4. ``none``: the goal itself (the behaviour before guidance), said in the status.

Plans and maps in the ``map`` frame need ``map -> odom`` from tf / tf_static; without it they are skipped
(counted, status says why) and the next source is tried. The engine is synchronous and transport-free:
inputs arrive by ``on_*`` calls from any thread (each stores one reference), :meth:`Guidance.step` runs
mapping and planning (the guidance thread calls it at ``rate_hz``), and the control loop reads
:meth:`Guidance.latest` -- one attribute read of an immutable :class:`SubGoal`, so the scan -> CAN
cycle never waits for planning.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hdlrm.runtime.config import GuidanceConfig
from hdlrm.runtime.guidance.costmap import OCCUPIED_THRESHOLD, Costmap, CostmapBuilder, GridGeometry
from hdlrm.runtime.guidance.frames import FrameError, FrameTree, Pose2D
from hdlrm.runtime.guidance.online_map import OnlineMap, OnlineMapConfig
from hdlrm.runtime.guidance.planner import FieldPlanner, NoPath, segment_free
from hdlrm.runtime.guidance.subgoal import lookahead, remaining_length
from hdlrm.runtime.ros2 import messages as m

SOURCES = ("plan", "map", "online", "none")
#: A nav_msgs/Path is taken as a path to our goal only if it ends this close to it.
PLAN_GOAL_MATCH_M = 1.0


@dataclass(frozen=True)
class SubGoal:
    """What the control loop reads: the sub-goal in the odom frame, for goal number ``goal_seq``."""

    x: float
    y: float
    source: str
    t: float  # clock time it was computed
    goal_seq: int
    #: the path's length (for a planner's field: its cost-to-go, >= the length) from the sub-goal to the
    #: goal, metres; what a model with ``subgoal_distance = "path"`` adds to its goal distance (subgoal.state_goal)
    beyond_m: float = 0.0


@dataclass(frozen=True)
class _Goal:
    frame: str  # "odom" or "map" (FrameTree.frame_kind)
    x: float
    y: float
    seq: int


@dataclass(frozen=True)
class _Scan:
    x: float
    y: float
    yaw: float
    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float


class Guidance:
    def __init__(self, cfg: GuidanceConfig, frames: FrameTree, clock: Callable[[], float] = time.monotonic):
        self.cfg = cfg
        self.frames = frames
        self.clock = clock
        self._goal: _Goal | None = None
        self._plan_msg: tuple[m.Path, float, int] | None = None
        self._plan_seq = 0
        self._map_msg: tuple[m.OccupancyGrid, float, int] | None = None
        self._scan: _Scan | None = None
        self._odom: tuple[float, float, float] | None = None
        self._seq = 0
        self._map_seq = 0
        self.online: OnlineMap | None = None
        if cfg.online and cfg.mode in ("auto", "online"):
            self.online = OnlineMap(OnlineMapConfig(size_m=cfg.online_size_m, resolution_m=cfg.online_resolution_m))
        # planner state (guidance thread only)
        self._planner: FieldPlanner | None = None
        self._planner_key: tuple[Any, ...] | None = None
        self._planner_t = -math.inf
        self._planner_frame = "odom"
        self._costmap: tuple[int, Costmap] | None = None  # (map sequence number, its planning costmap)
        #: the online map's costmaps: recomputed only where the obstacle mask changed since the last one
        self._online_costmaps = CostmapBuilder(cfg.robot_radius_m, cfg.inflation_m, cfg.plan_resolution_m)
        self._map_costmaps = CostmapBuilder(cfg.robot_radius_m, cfg.inflation_m, cfg.plan_resolution_m)
        self._planner_goal_key: tuple[Any, ...] | None = None
        # outputs
        self._latest: SubGoal | None = None
        self.source = "none"
        self.reason = "no goal"
        self.rejected: dict[str, int] = {}
        self.last_rejection: str | None = None
        self.plan_ms: list[float] = []  # recent replanning times (field computation), for status
        self.map_update_ms: list[float] = []
        self.replans = 0
        self.steps = 0
        #: the path in use and its frame, refreshed on each replan / new plan (published on topics.plan_out)
        self.path: tuple[str, np.ndarray, int] | None = None
        self._path_version = 0
        self._lock = threading.Lock()  # guards the path / timing lists shared with status readers

    # --- inputs (any thread) --------------------------------------------------------------------------
    def _reject(self, what: str, why: str) -> None:
        self.rejected[what] = self.rejected.get(what, 0) + 1
        self.last_rejection = f"{what}: {why}"

    def set_goal(self, frame_kind: str, x: float, y: float) -> int:
        """A new goal (frame already checked by the loop: "odom" or "map"); returns its sequence number."""
        self._seq += 1
        self._goal = _Goal(frame_kind, x, y, self._seq)
        self._latest = None
        return self._seq

    def clear_goal(self) -> None:
        self._goal = None
        self._latest = None

    def on_plan(self, msg: m.Path, t: float) -> bool:
        try:
            self.frames.frame_kind(msg.header.frame_id)
        except FrameError as e:
            self._reject("plan", str(e))
            return False
        if not msg.poses:
            self._plan_msg = None  # Nav2 publishes an empty path when it gives up: stop using the old one
            return True
        xy = [(p.pose.position.x, p.pose.position.y) for p in msg.poses]
        if not all(math.isfinite(a) and math.isfinite(b) for a, b in xy):
            self._reject("plan", "non-finite pose in path")
            return False
        self._plan_seq += 1
        self._plan_msg = (msg, t, self._plan_seq)
        return True

    def on_map(self, msg: m.OccupancyGrid, t: float) -> bool:
        try:
            self.frames.frame_kind(msg.header.frame_id)
            msg.grid()
            info = msg.info
            if abs(m.quaternion_to_yaw(info.origin.orientation)) > 1e-3:
                raise ValueError("rotated map origins are not supported")
            GridGeometry(info.origin.position.x, info.origin.position.y, float(info.resolution), info.width,
                         info.height)
        except (FrameError, ValueError) as e:
            self._reject("map", str(e))
            return False
        self._map_seq += 1
        self._map_msg = (msg, t, self._map_seq)
        return True

    def on_tf(self, msg: m.TFMessage, t: float, static: bool = False) -> int:
        used: int = self.frames.on_tf(msg, t, static)
        return used

    def observe(self, x: float, y: float, yaw: float, scan: m.LaserScan, lidar_yaw: float = 0.0) -> None:
        """The control loop hands over each scan with the odometry pose it was taken at (one slot, newest
        wins: mapping runs at the guidance rate, not the scan rate)."""
        self._odom = (x, y, yaw)
        if self.online is not None:
            self._scan = _Scan(x, y, yaw, scan.ranges, float(scan.angle_min) + lidar_yaw,
                               float(scan.angle_increment), float(scan.range_min), float(scan.range_max))

    def set_pose(self, x: float, y: float, yaw: float) -> None:
        self._odom = (x, y, yaw)

    # --- output (any thread) ---------------------------------------------------------------------------
    def latest(self) -> SubGoal | None:
        return self._latest

    def subgoal_for(self, goal_seq: int, now: float) -> SubGoal | None:
        """The current sub-goal if it belongs to goal ``goal_seq`` and is fresh, else None (goal direct)."""
        sg = self._latest
        if sg is None or sg.goal_seq != goal_seq or now - sg.t > self.cfg.subgoal_timeout_s:
            return None
        return sg

    # --- the guidance thread --------------------------------------------------------------------------
    def step(self, now: float | None = None) -> SubGoal | None:
        """Integrate the newest scan, pick a source, (re)plan if needed, compute the sub-goal."""
        now = self.clock() if now is None else now
        self.steps += 1
        scan, self._scan = self._scan, None
        if scan is not None and self.online is not None:
            t0 = time.perf_counter()
            try:
                self.online.update(scan.x, scan.y, scan.yaw, scan.ranges, scan.angle_min, scan.angle_increment,
                                   scan.range_min, scan.range_max)
            except ValueError as e:
                self._reject("scan", str(e))
            self._timing(self.map_update_ms, time.perf_counter() - t0)
        goal, odom = self._goal, self._odom
        if self.cfg.mode == "off":
            return self._none("guidance off")
        if goal is None:
            return self._none("no goal")
        if odom is None:
            return self._none("no odometry")
        order = ("plan", "map", "online") if self.cfg.mode == "auto" else (self.cfg.mode,)
        why = []
        for src in order:
            try:
                sg: SubGoal | None = getattr(self, f"_from_{src}")(goal, odom, now)
            except (FrameError, NoPath, ValueError) as e:
                why.append(f"{src}: {e}")
                continue
            if sg is not None:
                self._latest, self.source, self.reason = sg, src, ""
                return sg
        return self._none("; ".join(why) if why else "no plan, map or online map")

    def _none(self, reason: str) -> SubGoal | None:
        self._latest, self.source, self.reason = None, "none", reason
        return None

    def _timing(self, arr: list[float], dt: float) -> None:
        with self._lock:
            arr.append(dt * 1e3)
            if len(arr) > 200:
                del arr[:100]

    def _set_path(self, frame: str, path: np.ndarray) -> None:
        with self._lock:
            self._path_version += 1
            self.path = (frame, path, self._path_version)

    def _from_plan(self, goal: _Goal, odom: tuple[float, float, float], now: float) -> SubGoal | None:
        pm = self._plan_msg
        if pm is None:
            return None
        msg, t, seq = pm
        if now - t > self.cfg.plan_timeout_s:
            raise ValueError(f"plan is {now - t:.1f} s old")
        to_frame = self.frames.odom_to(msg.header.frame_id, now)  # odom -> plan frame
        path = np.array([(p.pose.position.x, p.pose.position.y) for p in msg.poses])
        gx, gy = self._goal_in(goal, msg.header.frame_id, now)
        if math.hypot(path[-1, 0] - gx, path[-1, 1] - gy) > PLAN_GOAL_MATCH_M:
            raise ValueError("plan does not end at the goal")
        rx, ry = to_frame.apply(odom[0], odom[1])
        (sx, sy), k = lookahead(path, rx, ry, self.cfg.lookahead_m)
        beyond = remaining_length(path, sx, sy, k)
        if self._planner_key != ("plan", seq):
            self._planner_key = ("plan", seq)
            self._planner = None
            self._set_path(self.frames.map_frame if self.frames.frame_kind(msg.header.frame_id) == "map"
                           else self.frames.odom_frame, path)
        ox, oy = to_frame.inverse().apply(sx, sy)
        return SubGoal(ox, oy, "plan", now, goal.seq, beyond)

    def _goal_in(self, goal: _Goal, frame_id: str, now: float) -> tuple[float, float]:
        """The goal in the frame ``frame_id`` (odom or map)."""
        kind = self.frames.frame_kind(frame_id)
        if goal.frame == kind:
            return (goal.x, goal.y)
        tf = self.frames.map_to_odom(now)
        out: tuple[float, float] = tf.inverse().apply(goal.x, goal.y) if kind == "odom" else tf.apply(goal.x, goal.y)
        return out

    def _from_grid(self, src: str, key: tuple[Any, ...], frame_id: str, costmap: Callable[[], Costmap],
                   goal: _Goal, odom: tuple[float, float, float], now: float,
                   goal_key: tuple[Any, ...] | None = None) -> SubGoal:
        """``key`` changing forces a replan (a new goal, map message or grid); ``goal_key`` (default ``key``)
        says whether the current field is for the same goal on the same grid, so a replan can reuse it
        (unchanged costmap) or repair it (changed obstacles) instead of starting over."""
        goal_key = key if goal_key is None else goal_key
        to_frame = self.frames.odom_to(frame_id, now)
        rx, ry = to_frame.apply(odom[0], odom[1])
        gx, gy = self._goal_in(goal, frame_id, now)
        pl = self._planner
        stale = now - self._planner_t >= self.cfg.replan_period_s
        if pl is None or self._planner_key != key or stale or not pl.reachable(rx, ry) or self._blocked_ahead(
                pl, rx, ry):
            t0 = time.perf_counter()
            cm = costmap()
            same_goal = pl is not None and self._planner_goal_key == goal_key and pl.retarget((gx, gy))
            if same_goal and pl is not None and pl.costmap is cm:
                # the same costmap (a static map, or an online map whose obstacles did not change) and goal:
                # the distance field cannot have changed, only the robot moved; the wave continues from
                # where it stopped if the robot left the computed region
                pl.extend_to(rx, ry)
            elif not (same_goal and pl is not None and pl.repair(cm, rx, ry)):
                # (changed obstacles, same goal and grid -- the online map after new scans, an updated SLAM
                # map: the repair keeps the part of the wave the changes cannot reach and recomputes the rest)
                pl = FieldPlanner(cm, (gx, gy), start_xy=(rx, ry), margin_m=self.cfg.plan_margin_m)
            self._timing(self.plan_ms, time.perf_counter() - t0)
            self._planner, self._planner_key, self._planner_t = pl, key, now
            self._planner_goal_key = goal_key
            self.replans += 1
            self._set_path(self.frames.map_frame if self.frames.frame_kind(frame_id) == "map"
                           else self.frames.odom_frame, pl.path_from(rx, ry))
        sx, sy = pl.subgoal(rx, ry, self.cfg.lookahead_m)
        beyond = pl.cost_to_go(sx, sy) if (sx, sy) != pl.goal else 0.0
        if not math.isfinite(beyond):  # the sub-goal's cell has no field value: the straight distance
            beyond = math.hypot(pl.goal[0] - sx, pl.goal[1] - sy)
        ox, oy = to_frame.inverse().apply(sx, sy)
        return SubGoal(ox, oy, src, now, goal.seq, beyond)

    def _blocked_ahead(self, pl: FieldPlanner, x: float, y: float) -> bool:
        """Online map only: has the map seen an obstacle on the next ``blocked_ahead_m`` of the current path?"""
        if self.online is None or self._planner_key is None or self._planner_key[0] != "online":
            return False
        path = pl.path_from(x, y, self.cfg.blocked_ahead_m)
        occ = self.online.occupied()
        geo = self.online.geometry
        probe = Costmap(geo, occ, np.ones(occ.shape, np.float32))
        return any(not segment_free(occ, probe, tuple(path[k]), tuple(path[k + 1])) for k in range(len(path) - 1))

    def _from_map(self, goal: _Goal, odom: tuple[float, float, float], now: float) -> SubGoal | None:
        mm = self._map_msg
        if mm is None:
            return None
        msg, _, seq = mm
        info = msg.info
        geo = GridGeometry(info.origin.position.x, info.origin.position.y, float(info.resolution), info.width,
                           info.height)

        def costmap() -> Costmap:
            if self._costmap is None or self._costmap[0] != seq:  # inflation and pooling once per map
                # (through a builder: a re-published or slightly updated map recomputes only what changed,
                # and an identical one gives the same Costmap object; = planning_costmap(msg.grid(), ...))
                self._costmap = (seq, self._map_costmaps.build(msg.grid() >= OCCUPIED_THRESHOLD, geo))
            return self._costmap[1]

        return self._from_grid("map", ("map", seq, goal.seq), msg.header.frame_id, costmap, goal, odom, now,
                               goal_key=("map", msg.header.frame_id, goal.seq))

    def _from_online(self, goal: _Goal, odom: tuple[float, float, float], now: float) -> SubGoal | None:
        om = self.online
        if om is None or om.updates == 0:
            return None
        # the key changes only with the goal: the map changes every scan, replanning is periodic / on block
        def costmap() -> Costmap:
            # the obstacle mask straight from the log-odds (the cells occupancy() reports >= 65), skipping
            # the int8 conversion the published map needs; unchanged obstacles = the same costmap object
            # (the planner reads nothing else: unknown and free cells are both traversable)
            return self._online_costmaps.build(om.occupied(), om.geometry)

        return self._from_grid("online", ("online", goal.seq, om.origin.tobytes()), self.frames.odom_frame,
                               costmap, goal, odom, now)

    # --- status ---------------------------------------------------------------------------------------
    def take_path(self, since_version: int) -> tuple[str, np.ndarray, int] | None:
        with self._lock:
            p = self.path
        return p if p is not None and p[2] > since_version else None

    def status(self) -> dict[str, Any]:
        with self._lock:
            pm = sorted(self.plan_ms)
            mu = sorted(self.map_update_ms)

        def p99(a: list[float]) -> float | None:
            return None if not a else round(a[min(len(a) - 1, int(0.99 * len(a)))], 3)

        sg = self._latest
        return {
            "mode": self.cfg.mode,
            "source": self.source,
            "reason": self.reason,
            "subgoal": None if sg is None else [round(sg.x, 3), round(sg.y, 3)],
            "goal_frame": None if self._goal is None else self._goal.frame,
            "map_to_odom": self.frames.available(self.clock()),
            "replans": self.replans,
            "plan_ms_p99": p99(pm),
            "map_update_ms_p99": p99(mu),
            "online_map_updates": 0 if self.online is None else self.online.updates,
            "rejected": dict(self.rejected),
            "last_rejection": self.last_rejection,
        }


def path_message(frame_id: str, path: np.ndarray, stamp_s: float) -> m.Path:
    hdr = m.Header(m.Time.from_sec(stamp_s), frame_id)
    return m.Path(hdr, [m.PoseStamped(hdr, m.Pose(m.Point(float(x), float(y), 0.0))) for x, y in path])


def occupancy_message(frame_id: str, data: np.ndarray, geo: GridGeometry, stamp_s: float) -> m.OccupancyGrid:
    t = m.Time.from_sec(stamp_s)
    info = m.MapMetaData(t, geo.resolution, geo.width, geo.height, m.Pose(m.Point(geo.origin_x, geo.origin_y, 0.0)))
    return m.OccupancyGrid(m.Header(t, frame_id), info, np.ascontiguousarray(data, np.int8).ravel())


__all__ = ["SOURCES", "Guidance", "Pose2D", "SubGoal", "occupancy_message", "path_message"]

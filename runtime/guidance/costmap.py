"""Occupancy grids and the inflated costmap the planner searches.

Conventions follow ``nav_msgs/OccupancyGrid``: row-major ``data[i, j]`` with row ``i`` along +y and
column ``j`` along +x; cell (i, j) covers ``[ox + j res, ox + (j + 1) res) x [oy + i res, ...)`` where
``(ox, oy)`` is the origin (the lower-left corner of cell (0, 0)); values -1 = unknown, 0..100 = occupancy
probability in percent. Rotated map origins are not supported (rejected by the caller): map_server and
slam_toolbox publish axis-aligned maps.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

UNKNOWN = -1
#: ``nav_msgs/OccupancyGrid`` values at or above this are obstacles (map_server's occupied_thresh 0.65).
OCCUPIED_THRESHOLD = 65


@dataclass(frozen=True)
class GridGeometry:
    """Placement of a grid in its frame: origin of cell (0, 0)'s lower-left corner, cell size, shape."""

    origin_x: float
    origin_y: float
    resolution: float
    width: int  # cells along x (columns)
    height: int  # cells along y (rows)

    def __post_init__(self) -> None:
        if not (self.resolution > 0 and math.isfinite(self.resolution)):
            raise ValueError(f"grid resolution {self.resolution} must be a positive number")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"grid shape {self.width} x {self.height} is empty")
        if not (math.isfinite(self.origin_x) and math.isfinite(self.origin_y)):
            raise ValueError("grid origin is not finite")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the cell containing (x, y); may lie outside the grid."""
        return (int(math.floor((y - self.origin_y) / self.resolution)),
                int(math.floor((x - self.origin_x) / self.resolution)))

    def inside(self, i: int, j: int) -> bool:
        return 0 <= i < self.height and 0 <= j < self.width

    def centre(self, i: np.ndarray | int, j: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of cell centres."""
        r = self.resolution
        return (self.origin_x + (np.asarray(j) + 0.5) * r, self.origin_y + (np.asarray(i) + 0.5) * r)


def disc_offsets(radius_cells: float) -> list[tuple[int, int, float]]:
    """(di, dj, distance in cells) of every offset within ``radius_cells``, the centre included."""
    r = int(math.floor(radius_cells))
    out = []
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            d = math.hypot(di, dj)
            if d <= radius_cells + 1e-9:
                out.append((di, dj, d))
    return out


@functools.lru_cache(maxsize=16)
def _distance_table(max_cells: float) -> tuple[int, int, np.ndarray]:
    """For a cap of ``max_cells``: the box half-width ``r`` (offsets with ``|di|, |dj| <= r``), the sentinel
    squared distance ``s`` (no obstacle within the box) and a float32 table ``distance[d2]`` for
    ``d2 <= s``: ``float32(hypot(di, dj))`` where that is below the cap, else the cap. Built from the same
    ``math.hypot`` values the per-offset construction wrote, so both give identical arrays."""
    r = max(0, int(math.floor(max_cells)))
    s = 2 * r * r + 1
    cap = np.float32(max_cells)
    table = np.full(s + 1, cap, np.float32)
    for di in range(r + 1):
        for dj in range(di, r + 1):
            d = math.hypot(di, dj)
            if d < max_cells:
                table[di * di + dj * dj] = np.float32(d)
    table.setflags(write=False)
    return r, s, table


def squared_obstacle_distance(occupied: np.ndarray, max_cells: float) -> np.ndarray:
    """Squared Euclidean distance (integer, in cells^2) from each cell to the nearest occupied cell whose
    offset lies in the box ``|di|, |dj| <= floor(max_cells)``; cells with none read the sentinel of
    :func:`_distance_table` (``2 r^2 + 1``). Map it to metres-in-cells with that table.

    Separable, so exact: the row pass finds each cell's nearest occupied column in its own row (``2 r``
    shifted writes), the column pass takes ``min over |m| <= r`` of that squared plus ``m^2`` (``2 r``
    shifted minima): 4 r whole-grid operations on uint16 instead of one per offset of the disc (~ pi r^2),
    which is what made a 40 x 40 m costmap cost ~10 ms."""
    occ = np.asarray(occupied, bool)
    r, s, _ = _distance_table(max_cells)
    dtype = np.uint16 if s + r * r < np.iinfo(np.uint16).max else np.int64
    rows, cols = np.flatnonzero(occ.any(axis=1)), np.flatnonzero(occ.any(axis=0))
    if rows.size == 0:
        return np.full(occ.shape, s, dtype)
    # only the obstacles' bounding box grown by r can be within reach of one (an online map is mostly
    # unknown space early on); the rest reads the sentinel
    i0, i1 = max(0, int(rows[0]) - r), min(occ.shape[0], int(rows[-1]) + r + 1)
    j0, j1 = max(0, int(cols[0]) - r), min(occ.shape[1], int(cols[-1]) + r + 1)
    if (i0, j0) != (0, 0) or (i1, j1) != occ.shape:
        out = np.full(occ.shape, s, dtype)
        out[i0:i1, j0:j1] = squared_obstacle_distance(occ[i0:i1, j0:j1], max_cells)
        return out
    h, w = occ.shape
    row = np.full((h, w), s, dtype)
    for k in range(min(r, w - 1), 0, -1):  # far to near: a nearer obstacle in the row overwrites
        kk = dtype(k * k)
        np.copyto(row[:, k:], kk, where=occ[:, :-k])
        np.copyto(row[:, :-k], kk, where=occ[:, k:])
    np.copyto(row, dtype(0), where=occ)
    d2 = row.copy()
    tmp = np.empty_like(row)
    for m in range(1, min(r, h - 1) + 1):
        t = tmp[: h - m]
        np.add(row[m:], dtype(m * m), out=t)
        np.minimum(d2[:-m], t, out=d2[:-m])
        np.add(row[:-m], dtype(m * m), out=t)
        np.minimum(d2[m:], t, out=d2[m:])
    return d2


def obstacle_distance(occupied: np.ndarray, max_cells: float) -> np.ndarray:
    """Euclidean distance (in cells, float32) from each cell to the nearest occupied cell, capped at
    ``max_cells`` (cells farther away read ``max_cells``). Exact within the cap (separable squared
    distance, :func:`squared_obstacle_distance`, then a table lookup), no per-cell Python loop."""
    occ = np.asarray(occupied, bool)
    if not occ.any():
        return np.full(occ.shape, np.float32(max_cells), dtype=np.float32)
    table: np.ndarray = _distance_table(max_cells)[2]
    out: np.ndarray = table[squared_obstacle_distance(occ, max_cells)]
    return out


def _inflation_cells(resolution: float, robot_radius_m: float, inflation_m: float) -> tuple[float, float]:
    r_cells = max(robot_radius_m / resolution, 0.0)
    return r_cells, max(inflation_m / resolution, r_cells + 1.0)


def _inflate(dist: np.ndarray, r_cells: float, infl_cells: float, cost_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(blocked, cost) from the obstacle distance in cells; elementwise and non-increasing in ``dist``,
    so it commutes with a min-pool of ``dist`` (what :func:`planning_costmap_from_occupied` relies on)."""
    # a cell is blocked if the robot centred there would overlap an occupied cell (cell half-width slack)
    blocked = dist <= r_cells
    frac = np.clip((infl_cells - dist) / max(infl_cells - r_cells, 1e-6), 0.0, 1.0)
    cost = (1.0 + cost_scale * frac).astype(np.float32)
    return blocked, cost


@functools.lru_cache(maxsize=16)
def inflation_tables(robot_radius_cells: float, inflation_cells: float, cost_scale: float = 3.0
                     ) -> tuple[float, np.ndarray, np.ndarray]:
    """:meth:`Costmap.from_occupied`'s blocked and cost per squared obstacle distance (the index of
    :func:`squared_obstacle_distance`'s result), for radii in cells: (cap in cells, blocked table, cost
    table). ``table[squared_obstacle_distance(occ, cap)]`` is the costmap from_occupied builds on a grid of
    unit cells (the same elementwise :func:`_inflate` of the same distances), by two lookups."""
    r_cells, infl_cells = _inflation_cells(1.0, robot_radius_cells, inflation_cells)
    blocked, cost = _inflate(_distance_table(infl_cells)[2], r_cells, infl_cells, cost_scale)
    blocked.setflags(write=False)
    cost.setflags(write=False)
    return infl_cells, blocked, cost


@dataclass
class Costmap:
    """What the planner searches: ``blocked`` cells (the obstacle inflated by the robot radius) and a
    per-cell traversal ``cost`` >= 1 that rises toward obstacles inside ``inflation_m``, so paths keep
    clear of walls and door frames instead of grazing them (Nav2's inflation layer does the same)."""

    geometry: GridGeometry
    blocked: np.ndarray  # (H, W) bool
    cost: np.ndarray  # (H, W) float32 >= 1
    #: the obstacles themselves (not inflated): the sub-goal's line-of-sight test
    occupied: np.ndarray | None = None

    @classmethod
    def from_occupancy(
        cls,
        data: np.ndarray,
        geometry: GridGeometry,
        robot_radius_m: float,
        inflation_m: float,
        cost_scale: float = 3.0,
        unknown_is_free: bool = True,
        occupied_threshold: int = OCCUPIED_THRESHOLD,
    ) -> Costmap:
        """``data``: (H, W) int8 occupancy (-1 unknown, 0..100). Cells within ``robot_radius_m`` of an
        occupied cell are blocked; between that and ``inflation_m`` the cost falls linearly from
        ``1 + cost_scale`` to 1."""
        d = np.asarray(data)
        if d.shape != geometry.shape:
            raise ValueError(f"occupancy shape {d.shape} does not match the grid {geometry.shape}")
        occupied = d >= occupied_threshold
        if not unknown_is_free:
            occupied |= d == UNKNOWN
        return cls.from_occupied(occupied, geometry, robot_radius_m, inflation_m, cost_scale)

    @classmethod
    def from_occupied(cls, occupied: np.ndarray, geometry: GridGeometry, robot_radius_m: float,
                      inflation_m: float, cost_scale: float = 3.0) -> Costmap:
        r_cells, infl_cells = _inflation_cells(geometry.resolution, robot_radius_m, inflation_m)
        blocked, cost = _inflate(obstacle_distance(occupied, infl_cells), r_cells, infl_cells, cost_scale)
        return cls(geometry, blocked, cost, occupied)


def coarsen(cm: Costmap, factor: int) -> Costmap:
    """The costmap at ``factor`` times the cell size: a coarse cell is blocked if any of its fine cells is
    (conservative: the robot never plans through an obstacle; passages with a free width of at least two
    coarse cells stay open) and costs the most of its fine cells. The planner searches this grid: the
    wavefront's iterations grow with the path length in cells, so 0.2 m cells halve them (docs/guidance.md)."""
    if factor <= 1:
        return cm
    g = cm.geometry
    h, w = g.height, g.width
    hc, wc = -(-h // factor), -(-w // factor)
    blocked = np.zeros((hc * factor, wc * factor), bool)
    blocked[:h, :w] = cm.blocked
    cost = np.ones((hc * factor, wc * factor), np.float32)
    cost[:h, :w] = cm.cost
    geo = GridGeometry(g.origin_x, g.origin_y, g.resolution * factor, wc, hc)
    # max over the factor x factor block, one strided slice per offset (a 4D reshape + any() is 50x slower)
    coarse_blocked = _pool(blocked, factor, np.logical_or)
    coarse_cost = _pool(cost, factor, np.maximum)
    occ: np.ndarray | None = None
    if cm.occupied is not None:
        o = np.zeros((hc * factor, wc * factor), bool)
        o[:h, :w] = cm.occupied
        occ = _pool(o, factor, np.logical_or)
    return Costmap(geo, coarse_blocked, coarse_cost, occ)


def _pool(a: np.ndarray, k: int, op: np.ufunc) -> np.ndarray:
    out = a[0::k, 0::k].copy()
    for di in range(k):
        for dj in range(k):
            if di or dj:
                op(out, a[di::k, dj::k], out=out)
    return out


def planning_costmap(data: np.ndarray, geometry: GridGeometry, robot_radius_m: float, inflation_m: float,
                     plan_resolution_m: float = 0.0, unknown_is_free: bool = True) -> Costmap:
    """Occupancy (int8, -1 / 0..100) -> inflated costmap at the planning resolution (see :func:`coarsen`)."""
    d = np.asarray(data)
    if d.shape != geometry.shape:
        raise ValueError(f"occupancy shape {d.shape} does not match the grid {geometry.shape}")
    occupied = d >= OCCUPIED_THRESHOLD
    if not unknown_is_free:
        occupied |= d == UNKNOWN
    return planning_costmap_from_occupied(occupied, geometry, robot_radius_m, inflation_m, plan_resolution_m)


def pooling_factor(resolution: float, plan_resolution_m: float) -> int:
    """Fine cells per coarse cell side for planning at ``plan_resolution_m`` (1 = the map's own cells)."""
    return 1 if plan_resolution_m <= 0 else max(1, int(round(plan_resolution_m / resolution)))


def planning_costmap_from_occupied(occupied: np.ndarray, geometry: GridGeometry, robot_radius_m: float,
                                   inflation_m: float, plan_resolution_m: float = 0.0,
                                   cost_scale: float = 3.0) -> Costmap:
    """Obstacle mask (H, W) bool -> the planning costmap; identical to
    ``coarsen(Costmap.from_occupied(...), factor)`` but pooled before inflating: the squared obstacle
    distance (integers) is min-pooled to the coarse cells and blocked / cost computed there, which is
    exact because both are non-increasing functions of the distance (max of f = f of the min), and costs
    a quarter of the float work at 0.2 m over a 0.1 m map."""
    occ = np.asarray(occupied, bool)
    if occ.shape != geometry.shape:
        raise ValueError(f"obstacle mask shape {occ.shape} does not match the grid {geometry.shape}")
    factor = pooling_factor(geometry.resolution, plan_resolution_m)
    if factor <= 1:
        return Costmap.from_occupied(occ, geometry, robot_radius_m, inflation_m, cost_scale)
    g = geometry
    r_cells, infl_cells = _inflation_cells(g.resolution, robot_radius_m, inflation_m)
    _, sentinel, table = _distance_table(infl_cells)
    h, w = g.height, g.width
    hc, wc = -(-h // factor), -(-w // factor)
    # padding cells read "no obstacle near" (cost 1, free), as coarsen() pads with cost 1 / not blocked
    d2 = np.full((hc * factor, wc * factor), sentinel,
                 np.uint16 if sentinel < np.iinfo(np.uint16).max else np.int64)
    if occ.any():
        d2[:h, :w] = squared_obstacle_distance(occ, infl_cells)
    else:
        d2[:h, :w] = sentinel
    blocked, cost = _inflate(table[_pool(d2, factor, np.minimum)], r_cells, infl_cells, cost_scale)
    o = np.zeros((hc * factor, wc * factor), bool)
    o[:h, :w] = occ
    return Costmap(GridGeometry(g.origin_x, g.origin_y, g.resolution * factor, wc, hc), blocked, cost,
                   _pool(o, factor, np.logical_or))


class CostmapBuilder:
    """Planning costmaps for a sequence of obstacle masks on one grid (the online map, rebuilt on every
    replan): only the window the changed cells can reach (their bounding box grown by the inflation
    radius, in whole coarse cells) gets its squared obstacle distance recomputed, re-pooled and
    re-inflated; the result is identical to :func:`planning_costmap_from_occupied` of the whole mask.
    An unchanged mask returns the previous :class:`Costmap` object itself (a planner can tell by identity
    that nothing it reads has changed). A new grid (shape or origin) starts over."""

    def __init__(self, robot_radius_m: float, inflation_m: float, plan_resolution_m: float = 0.0,
                 cost_scale: float = 3.0):
        self.robot_radius_m = robot_radius_m
        self.inflation_m = inflation_m
        self.plan_resolution_m = plan_resolution_m
        self.cost_scale = cost_scale
        self._geo: GridGeometry | None = None
        self._mask = np.zeros((0, 0), bool)
        self._d2 = np.zeros((0, 0), np.uint16)  # fine squared distance, padded to whole coarse cells
        self._cm: Costmap | None = None
        self.full_builds = 0
        self.window_builds = 0

    def build(self, occupied: np.ndarray, geometry: GridGeometry) -> Costmap:
        occ = np.array(occupied, bool)  # a copy: the next call compares against it
        if occ.shape != geometry.shape:
            raise ValueError(f"obstacle mask shape {occ.shape} does not match the grid {geometry.shape}")
        g = geometry
        k = pooling_factor(g.resolution, self.plan_resolution_m)
        r_cells, infl_cells = _inflation_cells(g.resolution, self.robot_radius_m, self.inflation_m)
        r, sentinel, table = _distance_table(infl_cells)
        h, w = g.height, g.width
        hc, wc = -(-h // k), -(-w // k)
        prev = self._cm
        if prev is None or self._geo != g:
            self._d2 = np.full((hc * k, wc * k), sentinel, np.uint16 if sentinel < np.iinfo(np.uint16).max
                               else np.int64)
            i0, i1, j0, j1 = 0, hc * k, 0, wc * k
            self.full_builds += 1
        else:
            diff = occ != self._mask
            rows = np.flatnonzero(diff.any(axis=1))
            if rows.size == 0:
                return prev
            cols = np.flatnonzero(diff.any(axis=0))
            # cells whose distance can change, widened to whole coarse cells
            i0, j0 = max(0, int(rows[0]) - r) // k * k, max(0, int(cols[0]) - r) // k * k
            i1 = min(hc * k, -(-(int(rows[-1]) + r + 1) // k) * k)
            j1 = min(wc * k, -(-(int(cols[-1]) + r + 1) // k) * k)
            self.window_builds += 1
        self._geo, self._mask = g, occ
        d2 = self._d2
        fi1, fj1 = min(i1, h), min(j1, w)  # the window's part on the map (the rest is padding)
        if i0 < fi1 and j0 < fj1:
            # the obstacles that reach the window lie within r of it
            ci0, ci1, cj0, cj1 = max(0, i0 - r), min(h, fi1 + r), max(0, j0 - r), min(w, fj1 + r)
            sub = squared_obstacle_distance(occ[ci0:ci1, cj0:cj1], infl_cells)
            d2[i0:fi1, j0:fj1] = sub[i0 - ci0: fi1 - ci0, j0 - cj0: fj1 - cj0]
        a0, a1, b0, b1 = i0 // k, i1 // k, j0 // k, j1 // k
        blk, cst = _inflate(table[_pool(d2[i0:i1, j0:j1], k, np.minimum)], r_cells, infl_cells, self.cost_scale)
        o = np.zeros((i1 - i0, j1 - j0), bool)
        o[: fi1 - i0, : fj1 - j0] = occ[i0:fi1, j0:fj1]
        ob = _pool(o, k, np.logical_or)
        if prev is None or (a0, a1, b0, b1) == (0, hc, 0, wc):  # the whole grid (first or a new grid)
            blocked, cost, coarse_occ = blk, cst, ob
        else:
            assert prev.occupied is not None
            blocked, cost, coarse_occ = prev.blocked.copy(), prev.cost.copy(), prev.occupied.copy()
            blocked[a0:a1, b0:b1] = blk
            cost[a0:a1, b0:b1] = cst
            coarse_occ[a0:a1, b0:b1] = ob
        cm = Costmap(GridGeometry(g.origin_x, g.origin_y, g.resolution * k, wc, hc), blocked, cost, coarse_occ)
        self._cm = cm
        return cm

"""Global planner: a wavefront Dijkstra from the goal over the inflated costmap, then path extraction.

Why a wavefront and not a per-cell A* loop: the runtime is numpy only and a Python heap loop over a
400 x 400 grid costs hundreds of milliseconds when the goal is behind a wall. The wavefront relaxes a whole
bucket of cells at once (delta-stepping: 8-connected, edge cost = length x mean cell cost), so its
iterations are about the number of cells along the longest shortest path, each a handful of vector
operations, and each cell is expanded about once.
It returns the distance field to the goal, so one planning call serves every robot position (the fast
simulator's static-map guidance plans once per episode). ``stop_at`` ends the wave once it has passed
the robot (no frontier cell can still improve the robot's distance), which is what replanning uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdlrm.runtime.contract.errors import HdlrmError
from hdlrm.runtime.guidance.costmap import Costmap
from hdlrm.runtime.guidance.subgoal import lookahead

_OFFS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
_LEN = np.array([math.hypot(a, b) for a, b in _OFFS])
_LEN_COL = _LEN[:, None]


def relax_front(dist: np.ndarray, half: np.ndarray, offs: np.ndarray, front: np.ndarray,
                df: np.ndarray) -> np.ndarray:
    """One wavefront relaxation (flat cell indices): lower ``dist`` of the 8 neighbours of ``front`` (whose
    distances are ``df``) through edges of length x (half cost here + half cost there); returns the
    neighbours that improved (duplicates included). ``offs`` is the (8, 1) column of neighbour offsets, so
    the (8, front) candidates are direction-major and each broadcast runs along contiguous rows; the float
    operations are always these, in this order, so every planner built on it gives bit-identical fields."""
    nb = offs + front
    cand = half.take(nb)
    cand += half.take(front)
    cand *= _LEN_COL
    cand += df
    better = (cand < dist.take(nb)).ravel()
    nb, cand = nb.ravel().compress(better), cand.ravel().compress(better)
    np.minimum.at(dist, nb, cand)  # duplicates resolved by the ufunc: each cell keeps its best
    improved: np.ndarray = nb
    return improved


class NoPath(HdlrmError, ValueError):
    """No free path between the robot and the goal on the costmap. One-line message."""


@dataclass
class DistanceField:
    """Cost-weighted distance (in cells x cost) to the goal cell, inf where unreachable, on the costmap."""

    costmap: Costmap
    goal_cell: tuple[int, int]
    dist: np.ndarray  # (H, W) float64

    def value(self, i: int, j: int) -> float:
        g = self.costmap.geometry
        return float(self.dist[i, j]) if g.inside(i, j) else math.inf


def _padded(cm: Costmap) -> tuple[np.ndarray, int]:
    """Half cell costs on a grid padded by one cell; blocked and border cells are +inf, so an edge into
    them costs inf and is never taken (no separate free mask in the inner loop)."""
    h, w = cm.blocked.shape
    half = np.full((h + 2, w + 2), np.inf, np.float64)
    half[1:-1, 1:-1] = np.where(cm.blocked, np.inf, 0.5 * cm.cost)
    return half.ravel(), w + 2


def _dilate(mask: np.ndarray) -> np.ndarray:
    """``mask`` grown by one cell in all 8 directions."""
    h, w = mask.shape
    p = np.zeros((h + 2, w + 2), bool)
    p[1:-1, 1:-1] = mask
    out = mask.copy()
    for a, b in _OFFS:
        out |= p[1 + a: h + 1 + a, 1 + b: w + 1 + b]
    return out


#: Delta-stepping bucket width, in cost units (one straight step on a free cell costs 1): each iteration
#: relaxes only the pending cells within DELTA of the smallest pending distance, so a cell is expanded about
#: once (a plain label-correcting wave re-expanded cells ~5 times on indoor maps with inflation costs).
DELTA = 1.5


class Wavefront:
    """The delta-stepping Dijkstra from one goal cell, resumable: :meth:`run` stops once a given cell's
    distance is final (plus a margin) and keeps the pending set, so a later :meth:`run` toward another
    cell continues the same wave instead of starting over (exactly what a fresh run would compute: the
    state at a stop is an ordinary Dijkstra state). A replan on an unchanged map and goal where only the
    robot moved costs only the extra distance, usually nothing.

    Distances are the minimum over 8-connected paths of the left-to-right float sum of edge costs
    ``length x (half cost + half cost)``; that minimum is unique, so the full field is bit-identical to
    any other exact label-correcting order (the fast simulator's map guidance relies on it)."""

    def __init__(self, cm: Costmap, goal_cell: tuple[int, int], delta: float = DELTA):
        g = cm.geometry
        gi, gj = goal_cell
        if not g.inside(gi, gj):
            raise NoPath(f"goal cell {goal_cell} is outside the {g.height} x {g.width} grid")
        if cm.blocked[gi, gj]:
            raise NoPath(f"goal cell {goal_cell} is blocked on the costmap")
        self.costmap = cm
        self.goal_cell = (gi, gj)
        self.delta = delta
        self._half, self._stride = _padded(cm)
        self._offs = np.array([a * self._stride + b for a, b in _OFFS], np.intp)[:, None]
        n = self._half.size
        self._dist = np.full(n, np.inf)
        self._stamp = np.zeros(n, np.intp)  # scratch for the O(n) de-duplication of the pending set
        self._arange = np.arange(n, dtype=np.intp)
        start = (gi + 1) * self._stride + gj + 1
        self._dist[start] = 0.0
        self._pending = np.array([start], np.intp)
        #: every cell with a distance at or below this is final (inf once the wave has run out)
        self.settled = 0.0
        self.iterations = 0

    @property
    def complete(self) -> bool:
        return self._pending.size == 0

    def distance(self, i: int, j: int) -> float:
        """Cell (i, j)'s distance so far (final once it is <= :attr:`settled`; inf = not reached yet)."""
        return float(self._dist[(i + 1) * self._stride + j + 1])

    def run(self, stop_at: tuple[int, int] | None = None, stop_margin: float = 0.0,
            max_iterations: int = 1_000_000) -> None:
        """Advance until ``stop_at``'s distance plus ``stop_margin`` is final (None or a cell outside the
        grid: until the wave has covered everything it can reach)."""
        g = self.costmap.geometry
        stop = None if stop_at is None or not g.inside(*stop_at) else \
            (stop_at[0] + 1) * self._stride + stop_at[1] + 1
        dist, half, offs, stamp, arange = self._dist, self._half, self._offs, self._stamp, self._arange
        pending, delta = self._pending, self.delta
        for _ in range(max_iterations):
            if pending.size == 0:
                self.settled = math.inf
                break
            # (take / compress: the same values as fancy and boolean indexing, with less call overhead,
            # which is most of an iteration's cost on fronts of a few hundred cells)
            dp = dist.take(pending)
            lo = float(dp.min())
            self.settled = lo
            if stop is not None and dist[stop] + stop_margin <= lo:
                break
            sel = dp <= lo + delta
            front, df = pending.compress(sel), dp.compress(sel)
            rest = pending.compress(~sel)
            nb = relax_front(dist, half, offs, front, df)
            pending = np.concatenate((rest, nb)) if rest.size else nb
            k = arange[: pending.size]
            stamp[pending] = k
            pending = pending.compress(stamp.take(pending) == k)
            self.iterations += 1
        self._pending = pending

    def repair(self, cm: Costmap) -> None:
        """Take a changed costmap of the same grid (the online map after new scans): keep every cell whose
        distance cannot have changed and re-open the wave at their boundary; a following :meth:`run`
        then gives what a fresh wave on ``cm`` would (to float rounding).

        Why it is exact: let ``m`` be the smallest old distance among the changed cells and their
        neighbours. A path that touches a changed cell first reaches one of its neighbours through
        unchanged cells, so it costs at least ``m``; every path cheaper than ``m`` avoids the changes.
        So the final cells below ``m`` keep their distances, and the wave continues from those of them
        next to a reopened free cell. The scans change cells near the robot, so for a far goal most of
        the wave (from the goal up to ``m``) is kept."""
        old = self.costmap
        if cm.blocked.shape != old.blocked.shape:
            raise ValueError(f"costmap shape {cm.blocked.shape} differs from the wave's {old.blocked.shape}")
        gi, gj = self.goal_cell
        if cm.blocked[gi, gj]:
            raise NoPath(f"goal cell {self.goal_cell} is blocked on the costmap")
        changed = (cm.blocked != old.blocked) | (cm.cost != old.cost)
        self.costmap = cm
        self._half, _ = _padded(cm)
        if not changed.any():
            return
        h, w = cm.blocked.shape
        grid = self._dist.reshape(h + 2, w + 2)
        dist = grid[1:-1, 1:-1]  # a view: resets below write into the wave's distances
        touched = dist[_dilate(changed)]
        m = float(touched.min()) if touched.size else math.inf
        final = dist <= self.settled
        keep = final & (dist < m)
        if not keep[gi, gj]:  # the change is at the goal: start over
            grid[:] = np.inf
            dist[gi, gj] = 0.0
            self._pending = np.array([(gi + 1) * self._stride + gj + 1], np.intp)
            self.settled = 0.0
            return
        dist[~keep] = np.inf
        boundary = keep & _dilate(~keep & ~cm.blocked)
        bi, bj = np.nonzero(boundary)
        self._pending = ((bi + 1) * self._stride + bj + 1).astype(np.intp)
        self.settled = float(dist[boundary].min()) if bi.size else math.inf

    def field(self) -> DistanceField:
        """The distances so far on the costmap grid; cells not final yet read inf (so a reuse of the
        field never reads an overestimate)."""
        h, w = self.costmap.blocked.shape
        out = self._dist.reshape(h + 2, w + 2)[1:-1, 1:-1].copy()
        if not self.complete:
            out[out > self.settled] = np.inf
        return DistanceField(self.costmap, self.goal_cell, out)


def distance_field(cm: Costmap, goal_cell: tuple[int, int], stop_at: tuple[int, int] | None = None,
                   max_iterations: int = 1_000_000, delta: float = DELTA, stop_margin: float = 0.0) -> DistanceField:
    """Distances from every free cell to ``goal_cell`` (delta-stepping over 8-connected cells, exact).
    A blocked goal cell raises :class:`NoPath`.

    With ``stop_at`` (the robot's cell) the wave stops as soon as that cell's distance is final (plus
    ``stop_margin`` cost units, so the cells around the robot are final too); cells whose distance is not
    final yet are inf (so a reuse of the field never reads an overestimate).
    """
    wave = Wavefront(cm, goal_cell, delta)
    wave.run(stop_at, stop_margin, max_iterations)
    return wave.field()


def _entry_cell(field: DistanceField, i: int, j: int, search_cells: int) -> tuple[int, int] | None:
    """The robot's cell, or, when it is blocked/unreached (the robot grazes an inflated wall), the reached
    cell nearby with the least distance-to-goal plus distance-from-robot."""
    g = field.costmap.geometry
    if g.inside(i, j) and math.isfinite(field.dist[i, j]):
        return (i, j)
    r = search_cells
    i0, i1, j0, j1 = max(0, i - r), min(g.height, i + r + 1), max(0, j - r), min(g.width, j + r + 1)
    if i0 >= i1 or j0 >= j1:
        return None
    win = field.dist[i0:i1, j0:j1]
    ii, jj = np.mgrid[i0:i1, j0:j1]
    score = win + 2.0 * np.hypot(ii - i, jj - j)
    k = int(np.argmin(score))
    if not math.isfinite(float(score.flat[k])):
        return None
    return (int(ii.flat[k]), int(jj.flat[k]))


def extract_path(field: DistanceField, x: float, y: float, max_length_m: float = math.inf,
                 search_m: float = 0.6) -> np.ndarray:
    """World (K, 2) path from (x, y) to the goal cell by descending the field (each step to the neighbour
    that realises the cell's distance), at most ``max_length_m`` long. The first point is (x, y).
    Raises :class:`NoPath` if no reached cell lies within ``search_m`` of the robot."""
    cm = field.costmap
    g = cm.geometry
    i, j = g.cell_of(x, y)
    entry = _entry_cell(field, i, j, max(1, int(round(search_m / g.resolution))))
    if entry is None:
        raise NoPath(f"no path from ({x:.2f}, {y:.2f}) to the goal on the costmap")
    h, w = g.shape
    dist = field.dist
    ci, cj = entry
    cells = [(ci, cj)]
    length = 0.0
    limit = max_length_m / g.resolution
    for _ in range(h * w):
        if (ci, cj) == field.goal_cell or length >= limit:
            break
        best, bi, bj, bl = dist[ci, cj], -1, -1, 0.0
        for (di, dj), ln in zip(_OFFS, _LEN, strict=True):
            a, b = ci + di, cj + dj
            if 0 <= a < h and 0 <= b < w:
                v = dist[a, b]
                if v < best:
                    best, bi, bj, bl = v, a, b, ln
        if bi < 0:
            break  # a local minimum only at the goal; numerical ties end the descent
        ci, cj = bi, bj
        length += bl
        cells.append((ci, cj))
    arr = np.array(cells)
    cx, cy = g.centre(arr[:, 0], arr[:, 1])
    pts = np.stack([cx, cy], axis=1)
    return np.concatenate([np.array([[x, y]]), pts], axis=0)


def plan(cm: Costmap, start_xy: tuple[float, float], goal_xy: tuple[float, float],
         stop_early: bool = True) -> np.ndarray:
    """Path (K, 2) from start to goal on ``cm`` (both in the costmap's frame); the last point is the goal.

    A goal on a blocked cell (a goal next to a wall, or unknown space later seen occupied) plans to the
    nearest free cell within 0.6 m. Raises :class:`NoPath`."""
    g = cm.geometry
    gi, gj = g.cell_of(*goal_xy)
    if not g.inside(gi, gj):
        raise NoPath(f"goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is outside the map")
    if cm.blocked[gi, gj]:
        free_goal = nearest_free(cm, gi, gj, max(1, int(round(0.6 / g.resolution))))
        if free_goal is None:
            raise NoPath(f"goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is inside an obstacle")
        gi, gj = free_goal
    si, sj = g.cell_of(*start_xy)
    field = distance_field(cm, (gi, gj), stop_at=(si, sj) if stop_early else None)
    path = extract_path(field, *start_xy)
    return np.concatenate([path, np.array([goal_xy], dtype=np.float64)], axis=0)


def nearest_free(cm: Costmap, i: int, j: int, r: int) -> tuple[int, int] | None:
    g = cm.geometry
    i0, i1, j0, j1 = max(0, i - r), min(g.height, i + r + 1), max(0, j - r), min(g.width, j + r + 1)
    if i0 >= i1 or j0 >= j1:
        return None
    ii, jj = np.mgrid[i0:i1, j0:j1]
    d = np.where(cm.blocked[i0:i1, j0:j1], np.inf, np.hypot(ii - i, jj - j))
    k = int(np.argmin(d))
    if not math.isfinite(float(d.flat[k])):
        return None
    return (int(ii.flat[k]), int(jj.flat[k]))


def segment_free(blocked: np.ndarray, cm: Costmap, a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Is the straight segment a-b free of ``blocked`` cells (sampled every half cell)?"""
    g = cm.geometry
    n = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / (0.5 * g.resolution)) + 1)
    t = np.linspace(0.0, 1.0, n)
    xs, ys = a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])
    jj = np.floor((xs - g.origin_x) / g.resolution).astype(np.int64)
    ii = np.floor((ys - g.origin_y) / g.resolution).astype(np.int64)
    inside = (ii >= 0) & (ii < g.height) & (jj >= 0) & (jj < g.width)
    return not bool(blocked[ii[inside], jj[inside]].any())


class FieldPlanner:
    """One goal on one costmap: the distance field is computed once, then a path or a sub-goal from any
    robot position costs one short descent. Static maps plan once per goal; the online map replans by
    building a new FieldPlanner. Raises :class:`NoPath` when the goal is unreachable."""

    def __init__(self, cm: Costmap, goal_xy: tuple[float, float], snap_m: float = 0.6,
                 start_xy: tuple[float, float] | None = None, margin_m: float = 3.0):
        """With ``start_xy`` the field is computed only until the robot's distance (plus ``margin_m`` of
        path) is final: the robot drives toward smaller distances, and if it strays beyond the computed
        region :meth:`reachable` turns False, which the caller answers with :meth:`extend_to` (same map
        and goal: the wave continues from where it stopped) or a new planner (the map changed)."""
        g = cm.geometry
        gi, gj = g.cell_of(*goal_xy)
        self._goal_request_cell = (gi, gj)
        if not g.inside(gi, gj):
            raise NoPath(f"goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is outside the map")
        if cm.blocked[gi, gj]:
            cell = nearest_free(cm, gi, gj, max(1, int(round(snap_m / g.resolution))))
            if cell is None:
                raise NoPath(f"goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is inside an obstacle")
            gi, gj = cell
        self.costmap = cm
        self.goal = (float(goal_xy[0]), float(goal_xy[1]))
        self.margin_cells = margin_m / g.resolution
        self._snap_cells = max(1, int(round(snap_m / g.resolution)))
        self._wave = Wavefront(cm, (gi, gj))
        self._wave.run(self._stop_cell(start_xy), self.margin_cells)
        self.field = self._wave.field()
        self._vis = cm.occupied if cm.occupied is not None else cm.blocked

    def _stop_cell(self, xy: tuple[float, float] | None) -> tuple[int, int] | None:
        """The cell whose final distance ends the wave: the robot's, or, when that is blocked (the robot
        grazes an inflated wall), the nearest free cell within the snap distance (the wave would otherwise
        run over the whole map waiting for a blocked cell); None = the whole reachable map."""
        if xy is None:
            return None
        g = self.costmap.geometry
        i, j = g.cell_of(*xy)
        if not g.inside(i, j):
            return None
        if not self.costmap.blocked[i, j]:
            return (i, j)
        return nearest_free(self.costmap, i, j, self._snap_cells)

    def retarget(self, goal_xy: tuple[float, float]) -> bool:
        """Take ``goal_xy`` as the goal if it lies in the same cell as the one this field was built for
        (a goal re-expressed through a slowly drifting map -> odom): the field is the same, only the path's
        last point moves. False = a different cell, a new planner is needed."""
        if self.costmap.geometry.cell_of(*goal_xy) != self._goal_request_cell:
            return False
        self.goal = (float(goal_xy[0]), float(goal_xy[1]))
        return True

    @property
    def complete(self) -> bool:
        """Does the field cover every cell the goal can be reached from (no stop, or extended to it)?"""
        return self._wave.complete

    def extend_to(self, x: float, y: float) -> bool:
        """Continue the wave until the robot at (x, y) (plus the margin) is covered; the map and goal are
        unchanged, so this is what a fresh planner would compute, minus the work already done. Returns
        whether the field grew."""
        cell = self._stop_cell((x, y))
        wave = self._wave
        if wave.complete or (cell is not None and wave.distance(*cell) + self.margin_cells <= wave.settled):
            return False
        wave.run(cell, self.margin_cells)
        self.field = wave.field()
        return True

    def repair(self, cm: Costmap, x: float, y: float) -> bool:
        """Move the field onto a changed costmap of the same grid and goal (:meth:`Wavefront.repair`),
        covering the robot at (x, y). False (nothing changed) if the goal cell is blocked on ``cm`` or the
        grid differs: a new planner is needed then."""
        if cm.geometry != self.costmap.geometry or cm.blocked[self.field.goal_cell]:
            return False
        gr = self._goal_request_cell
        if gr != self.field.goal_cell and not cm.blocked[gr]:
            return False  # the goal was snapped off a blocked cell that is free now: plan to the goal itself
        self._wave.repair(cm)
        self.costmap = cm
        self._vis = cm.occupied if cm.occupied is not None else cm.blocked
        self._wave.run(self._stop_cell((x, y)), self.margin_cells)
        self.field = self._wave.field()
        return True

    def path_from(self, x: float, y: float, max_length_m: float = math.inf) -> np.ndarray:
        """(K, 2) from (x, y) toward the goal; ends exactly at the goal when the whole path fits."""
        p = extract_path(self.field, x, y, max_length_m)
        ci = self.costmap.geometry.cell_of(float(p[-1, 0]), float(p[-1, 1]))
        if ci == self.field.goal_cell:
            p = np.concatenate([p[:-1], np.array([self.goal])], axis=0)
        return p

    def reachable(self, x: float, y: float, search_m: float = 0.6) -> bool:
        g = self.costmap.geometry
        i, j = g.cell_of(x, y)
        return _entry_cell(self.field, i, j, max(1, int(round(search_m / g.resolution)))) is not None

    def visible(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        return segment_free(self._vis, self.costmap, a, b)

    def cost_to_go(self, x: float, y: float) -> float:
        """The field's value at the cell of (x, y) in metres (cells x cost x cell size: the path length to the
        goal as the planner weighs it, >= the length); inf outside the grid or where the wave has not been.
        batched_planning.cost_to_go computes the same for many robots."""
        g = self.costmap.geometry
        i, j = g.cell_of(x, y)
        return self.field.value(i, j) * g.resolution

    def subgoal(self, x: float, y: float, lookahead_m: float) -> tuple[float, float]:
        """The point ``lookahead_m`` along the path from (x, y), pulled back until it is in line of sight."""
        path = self.path_from(x, y, lookahead_m + 2 * self.costmap.geometry.resolution)
        p, _ = lookahead(path, x, y, lookahead_m, visible=self.visible)
        return (float(p[0]), float(p[1]))

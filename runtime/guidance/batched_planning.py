"""The guidance planner and sub-goal for many robots at once (the fast simulator's N environments).

The runtime guides one robot; a simulator steps 16 and more in lockstep, and per-robot Python calls (a
descent loop, a look-ahead loop, a wavefront per replan) cost more than the arithmetic. This module gives
the same results for a batch:

* :func:`distance_fields`: :func:`~hdlrm.runtime.guidance.planner.distance_field` for B grids in one
  wave (the grids are laid side by side in one padded array, so no edge joins two of them; each grid has
  its own bucket threshold and its own early stop). Per grid it is the same delta-stepping, so the
  distances are the same.
* :class:`FieldStack` + :func:`subgoals`: :meth:`~hdlrm.runtime.guidance.planner.FieldPlanner.subgoal` for
  N robots, each on its own distance field: the descent, the look-ahead along the path and the line-of-sight
  pull-back, vectorised over robots with the same floating-point operations in the same order (segment
  lengths with ``math.hypot``, as :func:`~hdlrm.runtime.guidance.subgoal.point_along` does), so the
  sub-goals are bit-identical to the per-robot ones (tests/guidance/test_batched_planning.py checks it).
* :func:`path_blocked`: the runtime's "a newly seen obstacle lies on the next ``ahead_m`` of the path"
  test, for N robots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdlrm.runtime.guidance.costmap import inflation_tables, squared_obstacle_distance
from hdlrm.runtime.guidance.planner import DELTA, relax_front

_OFFS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], np.int64)
_LEN = np.array([math.hypot(int(a), int(b)) for a, b in _OFFS])
_hypot = np.frompyfunc(math.hypot, 2, 1)  # math.hypot element-wise: np.hypot differs from it in the last bit


def distance_fields(blocked: np.ndarray, cost: np.ndarray, goal_cells: np.ndarray,
                    stop_cells: np.ndarray | None = None, stop_margin: float = 0.0, delta: float = DELTA,
                    max_iterations: int = 1_000_000, toward_stop: bool = False,
                    scratch: WaveScratch | None = None) -> np.ndarray:
    """Distance fields of B grids: ``blocked`` (B, H, W) bool, ``cost`` (B, H, W) >= 1, ``goal_cells`` (B, 2)
    (row, col; free and inside, the caller checks), optional ``stop_cells`` (B, 2) (row, col, or -1 for
    "no early stop"). Returns (B, H, W) float64, inf where unreached or, with an early stop, not final:
    grid b equals ``distance_field(costmap_b, goal_b, stop_at=stop_b, stop_margin=stop_margin)``.

    ``toward_stop``: order the wave by distance + the straight-line distance to the stop cell (A*'s order;
    admissible and consistent, as every step costs at least its length). The distances that are final are
    the same, but the wave stops after sweeping an ellipse around goal and robot instead of a disc around
    the goal: far fewer cells and buckets when the robot sees the goal across open (or unknown) space.
    Cells whose distance + straight-line distance exceeds the stopping bound are inf.

    ``scratch``: reuse the work arrays of earlier calls (a simulator replanning every step: fresh arrays of
    a few MB cost page faults on every call); not shared between threads."""
    nb, h, w = blocked.shape
    stride = w + 2
    cells = (h + 2) * stride
    ws = scratch if scratch is not None else WaveScratch()
    half, dist, stamp, hflat = ws.arrays(nb, h, w)
    half[:, 1:-1, 1:-1] = np.where(blocked, np.inf, 0.5 * cost)
    half_f = half.reshape(-1)
    offs_col = (_OFFS[:, 0] * stride + _OFFS[:, 1])[:, None]
    dist.fill(np.inf)
    base = np.arange(nb, dtype=np.int64) * cells
    g = np.asarray(goal_cells, np.int64)
    start = base + (g[:, 0] + 1) * stride + g[:, 1] + 1
    dist[start] = 0.0
    stop = np.full(nb, -1, np.int64)
    if stop_cells is not None:
        s = np.asarray(stop_cells, np.int64)
        ok = (s[:, 0] >= 0) & (s[:, 0] < h) & (s[:, 1] >= 0) & (s[:, 1] < w)
        stop = np.where(ok, base + (s[:, 0] + 1) * stride + s[:, 1] + 1, -1)
    if toward_stop and stop_cells is not None:
        s = np.asarray(stop_cells, np.int64)
        table = ws.hypot_table(h, w)  # table[a, b] = hypot(a - (h + 1), b - (w + 1))
        for b in range(nb):
            if stop[b] >= 0:  # padded cell (r, c) of grid b: hypot(r - 1 - s_r, c - 1 - s_c)
                r0, c0 = h - s[b, 0], w - s[b, 1]
                hflat[b * cells: (b + 1) * cells] = table[r0: r0 + h + 2, c0: c0 + w + 2].reshape(-1)
            else:
                hflat[b * cells: (b + 1) * cells] = 0.0
    settled_below = np.full(nb, np.inf)
    live = np.ones(nb, bool)
    # grids without an early stop look at a padding cell (inf): they end only when their wave runs out
    stop_at = np.where(stop >= 0, stop, base)
    pending = start
    lo = np.empty(nb)
    guided = toward_stop and stop_cells is not None
    nlive = nb
    iterations = 0
    for iterations in range(max_iterations):  # noqa: B007 (the count is kept for WaveScratch.iterations)
        if pending.size == 0:
            break
        dp = dist.take(pending)
        key = dp + hflat.take(pending) if guided else dp
        if nlive == 1:  # one wave left (the longest): no per-grid bookkeeping
            g1 = int(np.flatnonzero(live)[0])
            low = float(key.min())
            if dist[stop_at[g1]] + stop_margin <= low:
                settled_below[g1] = low
                break
            sel = key <= low + delta
        else:
            grid = pending // cells
            lo.fill(np.inf)
            np.minimum.at(lo, grid, key)
            ended = live & (dist[stop_at] + stop_margin <= lo)
            if ended.any():  # these grids stop as the single-grid wave would, before this bucket
                settled_below[ended] = lo[ended]
                live &= ~ended
                nlive = int(live.sum())
                keep = live[grid]
                pending, dp, key, grid = pending[keep], dp[keep], key[keep], grid[keep]
                if pending.size == 0:
                    break
            sel = key <= lo.take(grid) + delta
        # planner.Wavefront.run's inner loop: take / compress (less call overhead than fancy and boolean
        # indexing), (8, front) direction-major candidates, the edge cost in place -- the same float
        # operations (length x (half + half) + distance), so the same distances
        front, df = pending.compress(sel), dp.compress(sel)
        rest = pending.compress(~sel)
        nbr = relax_front(dist, half_f, offs_col, front, df)
        pending = np.concatenate((rest, nbr)) if rest.size else nbr
        k = ws.arange(pending.size)
        stamp[pending] = k
        pending = pending.compress(stamp.take(pending) == k)
    ws.iterations = iterations
    ws.bounds = settled_below.copy()  # in d + h (to the stop cell) units with toward_stop
    out = dist.reshape(nb, h + 2, w + 2)[:, 1:-1, 1:-1].copy()
    hh = hflat.reshape(nb, h + 2, w + 2)[:, 1:-1, 1:-1]
    for gb in map(int, np.nonzero(np.isfinite(settled_below))[0]):
        trim = out[gb] + hh[gb] if toward_stop and stop_cells is not None else out[gb]
        out[gb][trim > settled_below[gb]] = np.inf
    return out


class WaveScratch:
    """Work arrays for :func:`distance_fields`, kept between calls of the same (or a smaller) size."""

    def __init__(self) -> None:
        self._size = 0
        self._half = self._dist = self._hflat = np.zeros(0)
        self._stamp = np.zeros(0, np.int64)
        self._tables: dict[tuple[int, int], np.ndarray] = {}
        self.iterations = 0  # the last wave's iterations (bench and tests)
        self._arange = np.arange(0, dtype=np.int64)
        #: the last wave's stopping bound per grid (inf: no early stop): a cell left inf by a wave toward the
        #: robot has distance + straight-line distance to its stop cell above it (paths_still_valid's lower bound)
        self.bounds = np.zeros(0)

    def arrays(self, nb: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(half costs (nb, h + 2, w + 2) with an inf ring, dist, stamp, hflat), the last three flat."""
        size = nb * (h + 2) * (w + 2)
        if size > self._size:
            self._half, self._dist, self._hflat = np.empty(size), np.empty(size), np.empty(size)
            self._stamp = np.empty(size, np.int64)
            self._size = size
        half = self._half[:size].reshape(nb, h + 2, w + 2)
        half[:, 0, :] = half[:, -1, :] = np.inf
        half[:, :, 0] = half[:, :, -1] = np.inf
        return half, self._dist[:size], self._stamp[:size], self._hflat[:size]

    def arange(self, n: int) -> np.ndarray:
        """0 .. n - 1 (a view of a kept array: the wave's de-duplication stamps)."""
        if n > self._arange.size:
            self._arange = np.arange(max(n, 2 * self._arange.size), dtype=np.int64)
        return self._arange[:n]

    def hypot_table(self, h: int, w: int) -> np.ndarray:
        t = self._tables.get((h, w))
        if t is None:
            a, b = np.mgrid[0: 2 * h + 3, 0: 2 * w + 3]
            t = self._tables[(h, w)] = np.hypot(a - (h + 1), b - (w + 1))
        return t


def pooled_costmaps(occupied: np.ndarray, factor: int, robot_radius_cells: float, inflation_cells: float,
                    cost_scale: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Costmaps of B occupancy grids at ``factor`` times the cell size, built on the coarse grid: obstacles
    max-pooled first (a coarse cell is an obstacle if any of its fine cells is), then inflated there
    (Costmap.from_occupied's rule, in coarse cells: blocked within ``robot_radius_cells``, cost falling from
    1 + cost_scale to 1 at ``inflation_cells``). ``occupied`` (B, H, W) bool -> (blocked, cost, obstacles),
    each (B, ceil(H / factor), ceil(W / factor)). Pooling first makes inflation ``factor``^2 cheaper than
    inflating the fine grid and pooling (costmap.planning_costmap); pass a radius grown by the pooling's
    reach to block at least the cells that would block."""
    occ = pool_occupied(occupied, factor)
    nb, hc, wc = occ.shape
    # inflation by the runtime's own Costmap.from_occupied rule (cells of size 1, so its radii are these cell
    # counts; the same blocked cells and costs as the single-robot planner's inflation, tested). The grids
    # are inflated in one pass, stacked with obstacle-free gaps wider than the inflation radius between them
    # (the separable distance reaches no farther, so no grid sees another's obstacles), and blocked / cost
    # are looked up per squared distance (costmap.inflation_tables) instead of computed per cell
    cap, blocked_t, cost_t = inflation_tables(float(robot_radius_cells), float(inflation_cells), float(cost_scale))
    gap = int(math.floor(cap)) + 1
    stack = np.zeros((nb, hc + gap, wc), bool)
    stack[:, :hc] = occ
    d2 = squared_obstacle_distance(stack.reshape(nb * (hc + gap), wc), cap).reshape(nb, hc + gap, wc)[:, :hc]
    return blocked_t[d2], cost_t[d2], occ


def pool_occupied(occupied: np.ndarray, factor: int) -> np.ndarray:
    """B occupancy grids (B, H, W) bool max-pooled by ``factor``: (B, ceil(H / factor), ceil(W / factor)), a
    coarse cell occupied if any of its fine cells is (the obstacles :func:`pooled_costmaps` inflates)."""
    nb, h, w = occupied.shape
    f = max(1, int(factor))
    hc, wc = -(-h // f), -(-w // f)
    if f == 2 and h % 2 == 0 and w % 2 == 0 and occupied.dtype == np.bool_ and occupied.flags.c_contiguous:
        # pairs of neighbouring cells of a row read as one uint16 (non-zero = either), then pairs of rows
        pairs = occupied.view(np.uint16)  # (nb, h, w / 2)
        occ = (pairs[:, 0::2] | pairs[:, 1::2]) != 0
    elif f > 1:
        pad = occupied
        if h % f or w % f:
            pad = np.zeros((nb, hc * f, wc * f), bool)
            pad[:, :h, :w] = occupied
        occ = pad[:, 0::f, 0::f].copy()
        for di in range(f):
            for dj in range(f):
                if di or dj:
                    occ |= pad[:, di::f, dj::f]
    else:
        occ = occupied.copy()
    out: np.ndarray = occ
    return out


@dataclass
class FieldStack:
    """N robots' distance fields (each on its own grid) padded into one array, for :func:`subgoals`.

    ``dist`` (N, Hmax + 2, Wmax + 2) with an inf ring and inf beyond each grid's own (h, w); ``vis`` (N, Hmax,
    Wmax) the line-of-sight obstacles (the planner's ``costmap.occupied``); per robot: the grid origin and cell
    size, its shape, the goal cell and the goal point; ``valid`` False = no field (no path). ``nxt`` / ``step``
    hold each cell's descent step (the padded index of the neighbour extract_path moves to, -1 at a minimum,
    and that step's length in cells), computed once per field so a descent is one gather per step."""

    dist: np.ndarray
    vis: np.ndarray
    origin: np.ndarray  # (N, 2) x, y
    res: np.ndarray  # (N,)
    shape: np.ndarray  # (N, 2) h, w
    goal_cell: np.ndarray  # (N, 2) row, col
    goal: np.ndarray  # (N, 2)
    valid: np.ndarray  # (N,) bool
    nxt: np.ndarray  # (N, (Hmax + 2) (Wmax + 2)) int64
    step: np.ndarray  # (N, (Hmax + 2) (Wmax + 2)) float64

    @classmethod
    def empty(cls, n: int, h: int = 1, w: int = 1) -> FieldStack:
        cells = (h + 2) * (w + 2)
        return cls(np.full((n, h + 2, w + 2), np.inf), np.zeros((n, h, w), bool), np.zeros((n, 2)), np.ones(n),
                   np.ones((n, 2), np.int64), np.zeros((n, 2), np.int64), np.zeros((n, 2)), np.zeros(n, bool),
                   np.full((n, cells), -1, np.int64), np.zeros((n, cells)))

    def _fit(self, h: int, w: int) -> None:
        n, hp, wp = self.dist.shape
        if h + 2 <= hp and w + 2 <= wp:
            return
        hh, ww = max(h, hp - 2), max(w, wp - 2)
        d = np.full((n, hh + 2, ww + 2), np.inf)
        d[:, :hp, :wp] = self.dist
        v = np.zeros((n, hh, ww), bool)
        v[:, : hp - 2, : wp - 2] = self.vis
        self.dist, self.vis = d, v
        self.nxt = np.full((n, (hh + 2) * (ww + 2)), -1, np.int64)
        self.step = np.zeros((n, (hh + 2) * (ww + 2)))
        for i in np.nonzero(self.valid)[0]:
            self._descent_table(int(i))

    def _descent_table(self, i: int) -> None:
        """Each reached cell's descent step: the first of its smallest neighbours (extract_path's strict <
        scan over the 8 offsets in order = the first minimum), if smaller than the cell itself."""
        wp = self.dist.shape[2]
        p = self.dist[i].reshape(-1)
        cells = np.nonzero(np.isfinite(p))[0]
        nb = p[cells[:, None] + (_OFFS[:, 0] * wp + _OFFS[:, 1])[None, :]]
        k = np.argmin(nb, axis=1)
        move = nb[np.arange(len(cells)), k] < p[cells]
        self.nxt[i] = -1
        self.nxt[i, cells[move]] = cells[move] + (_OFFS[k[move], 0] * wp + _OFFS[k[move], 1])
        self.step[i, cells] = _LEN[k]

    def set(self, i: int, dist: np.ndarray, vis: np.ndarray, origin: tuple[float, float], res: float,
            goal_cell: tuple[int, int], goal: tuple[float, float]) -> None:
        h, w = dist.shape
        self.shape[i] = (h, w)
        self.valid[i] = True
        self._fit(h, w)
        self.dist[i] = np.inf
        self.dist[i, 1: h + 1, 1: w + 1] = dist
        self.vis[i] = False
        self.vis[i, :h, :w] = vis
        self.origin[i] = origin
        self.res[i] = res
        self.goal_cell[i] = goal_cell
        self.goal[i] = goal
        self._descent_table(i)

    def clear(self, i: int) -> None:
        self.valid[i] = False

    def cells_of(self, idx: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of the points on robot idx's grid (GridGeometry.cell_of, vectorised)."""
        o, r = self.origin[idx], self.res[idx]
        return (np.floor((y - o[:, 1]) / r).astype(np.int64), np.floor((x - o[:, 0]) / r).astype(np.int64))

    def value(self, idx: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Field value at (i, j) of robot idx's grid, inf outside it."""
        h, w = self.shape[idx, 0], self.shape[idx, 1]
        inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        out = np.full(len(idx), np.inf)
        out[inside] = self.dist[idx[inside], i[inside] + 1, j[inside] + 1]
        return out


def _entry_cells(fs: FieldStack, idx: np.ndarray, i: np.ndarray, j: np.ndarray, search_m: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """planner._entry_cell for each robot: its cell if reached, else the reached cell nearby with the least
    distance-to-goal + 2 x distance-from-robot (cells); ``ok`` False where none."""
    ei, ej = i.copy(), j.copy()
    ok = np.isfinite(fs.value(idx, i, j))
    for k in np.nonzero(~ok)[0]:
        e = int(idx[k])
        h, w = int(fs.shape[e, 0]), int(fs.shape[e, 1])
        r = max(1, int(round(search_m / float(fs.res[e]))))
        ci, cj = int(i[k]), int(j[k])
        i0, i1, j0, j1 = max(0, ci - r), min(h, ci + r + 1), max(0, cj - r), min(w, cj + r + 1)
        if i0 >= i1 or j0 >= j1:
            continue
        win = fs.dist[e, i0 + 1: i1 + 1, j0 + 1: j1 + 1]
        ii, jj = np.mgrid[i0:i1, j0:j1]
        score = win + 2.0 * np.hypot(ii - ci, jj - cj)
        m = int(np.argmin(score))
        if math.isfinite(float(score.flat[m])):
            ei[k], ej[k], ok[k] = int(ii.flat[m]), int(jj.flat[m]), True
    return ei, ej, ok


def descend(fs: FieldStack, idx: np.ndarray, x: np.ndarray, y: np.ndarray, max_length_m: float,
            search_m: float = 0.6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``FieldPlanner.path_from(x, y, max_length_m)`` for robots ``idx``: points (n, K, 2) padded with each
    path's last point, point counts (n,) and ``ok`` (n,) (False: no reached cell near the robot = NoPath)."""
    n = len(idx)
    ci, cj = fs.cells_of(idx, x, y)
    ci, cj, ok = _entry_cells(fs, idx, ci, cj, search_m)
    wp = fs.dist.shape[2]
    cells = fs.nxt.shape[1]
    nxt, stepl = fs.nxt.reshape(-1), fs.step.reshape(-1)
    base = idx.astype(np.int64) * cells
    res = fs.res[idx]
    limit = max_length_m / res
    gi, gj = fs.goal_cell[idx, 0], fs.goal_cell[idx, 1]
    goal = (gi + 1) * wp + gj + 1
    c = np.where(ok, (ci + 1) * wp + cj + 1, wp + 1)
    length = np.zeros(n)
    stopped = ~ok
    trail = [c]
    count = ok.astype(np.int64)  # cells on each path
    for _ in range(cells):
        stop = stopped | (c == goal) | (length >= limit)
        nc = nxt[base + c]
        move = ~stop & (nc >= 0)
        if not move.any():
            break
        length = length + np.where(move, stepl[base + c], 0.0)  # + 0.0 leaves a finished length as it was
        c = np.where(move, nc, c)
        count += move
        trail.append(c)
    cc = np.stack(trail, axis=1)  # (n, K) padded cell indices; past a path's end: its last cell
    r_arr, c_arr = cc // wp - 1, cc % wp - 1
    o = fs.origin[idx]
    px = o[:, 0, None] + (c_arr + 0.5) * res[:, None]
    py = o[:, 1, None] + (r_arr + 0.5) * res[:, None]
    pts = np.concatenate([np.stack([x, y], axis=1)[:, None, :], np.stack([px, py], axis=2)], axis=1)
    npts = count + 1
    rows = np.arange(n)
    # path_from: a path whose last cell is the goal cell ends exactly at the goal
    last = pts[rows, npts - 1]
    li, lj = fs.cells_of(idx, last[:, 0], last[:, 1])
    at_goal = ok & (li == gi) & (lj == gj)
    tail = np.arange(pts.shape[1])[None, :] >= (npts - 1)[:, None]  # the last point and the padding after it
    pts = np.where((tail & at_goal[:, None])[:, :, None], fs.goal[idx][:, None, :], pts)
    return pts, npts, ok


def _lookahead_steps(lookahead_m: float, min_lookahead_m: float) -> list[float]:
    """The look-ahead distances subgoal.lookahead tries, in its order (0.25 m pull-back steps)."""
    out, d = [], lookahead_m
    while True:
        out.append(d)
        if d <= min_lookahead_m:
            return out
        d = max(min_lookahead_m, d - 0.25)


_LINSPACE: dict[int, np.ndarray] = {}


def _linspace(n: int) -> np.ndarray:
    t = _LINSPACE.get(n)
    if t is None:
        t = _LINSPACE[n] = np.linspace(0.0, 1.0, n)
    return t


def subgoals(fs: FieldStack, idx: np.ndarray, x: np.ndarray, y: np.ndarray, lookahead_m: float,
             min_lookahead_m: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """``FieldPlanner.subgoal(x, y, lookahead_m)`` for robots ``idx`` (all with a valid field). Returns
    sub-goals (n, 2) and ``ok`` (n,) (False where the planner raises NoPath: no reached cell near the robot)."""
    n = len(idx)
    res = fs.res[idx]
    out = np.zeros((n, 2))
    if n == 0:
        return out, np.zeros(0, bool)
    # one descent length for all: the lookahead plus two cells of the (common) planning resolution
    lens = lookahead_m + 2 * res
    groups = np.unique(lens)
    okall = np.zeros(n, bool)
    for ln in groups:
        sel = np.nonzero(lens == ln)[0]
        sub, ok = _subgoals_same_length(fs, idx[sel], x[sel], y[sel], float(ln), lookahead_m, min_lookahead_m)
        out[sel], okall[sel] = sub, ok
    return out, okall


def _subgoals_same_length(fs: FieldStack, idx: np.ndarray, x: np.ndarray, y: np.ndarray, max_len: float,
                          lookahead_m: float, min_lookahead_m: float) -> tuple[np.ndarray, np.ndarray]:
    n = len(idx)
    pts, npts, ok = descend(fs, idx, x, y, max_len)
    nseg = npts - 1
    kmax = pts.shape[1] - 1
    a, b = pts[:, :-1], pts[:, 1:]
    d = b - a
    ll = np.maximum((d * d).sum(axis=2), 1e-12)
    t = np.clip(((x[:, None] - a[:, :, 0]) * d[:, :, 0] + (y[:, None] - a[:, :, 1]) * d[:, :, 1]) / ll, 0.0, 1.0)
    px, py = a[:, :, 0] + t * d[:, :, 0], a[:, :, 1] + t * d[:, :, 1]
    dd = np.hypot(px - x[:, None], py - y[:, None])
    dd[np.arange(kmax)[None, :] >= nseg[:, None]] = np.inf
    k0 = np.argmin(dd, axis=1)
    rows = np.arange(n)
    along = t[rows, k0] * np.sqrt(ll[rows, k0])
    # point_along from segment k0: the segment lengths as it computes them (math.hypot on Python floats),
    # shifted so that column j is segment k0 + j; "left" is its running subtraction, which
    # np.subtract.accumulate performs in the same order (so with the same rounding)
    jj = k0[:, None] + np.arange(kmax + 1)[None, :]  # one column more than any path has: always past its end
    inpath = jj < nseg[:, None]
    jc = np.minimum(jj, kmax - 1)
    dx, dy = np.take_along_axis(d[:, :, 0], jc, axis=1), np.take_along_axis(d[:, :, 1], jc, axis=1)
    seg = np.full((n, kmax + 1), np.inf)  # past the path's end: taken at once -> the last point
    seg[inpath] = _hypot(dx[inpath], dy[inpath]).astype(np.float64)
    steps = _lookahead_steps(lookahead_m, min_lookahead_m)
    nc = len(steps)
    chain = np.empty((n, nc, kmax + 2))
    chain[:, :, 0] = along[:, None] + np.asarray(steps)[None, :]
    chain[:, :, 1:] = seg[:, None, :]
    left = np.subtract.accumulate(chain, axis=2)[:, :, : kmax + 1]  # what is left before segment k0 + j
    take = (seg[:, None, :] >= left) & (seg[:, None, :] > 0)
    first = np.argmax(take, axis=2)  # always found: the column past the path's end is taken
    lt = np.take_along_axis(left, first[:, :, None], axis=2)[:, :, 0]
    sl = np.take_along_axis(np.broadcast_to(seg[:, None, :], left.shape), first[:, :, None], axis=2)[:, :, 0]
    fin = np.isfinite(sl)
    f = np.where(fin, lt / np.where(fin, sl, 1.0), 0.0)
    sj = np.minimum(k0[:, None] + first, kmax - 1)
    ax, ay = np.take_along_axis(a[:, :, 0], sj, axis=1), np.take_along_axis(a[:, :, 1], sj, axis=1)
    bx, by = np.take_along_axis(b[:, :, 0], sj, axis=1), np.take_along_axis(b[:, :, 1], sj, axis=1)
    lx, ly = pts[rows, npts - 1, 0][:, None], pts[rows, npts - 1, 1][:, None]
    cx = np.where(fin, ax + f * (bx - ax), lx)
    cy = np.where(fin, ay + f * (by - ay), ly)
    # line of sight from the robot to each candidate (segment_free on the planner's obstacles), tried in
    # order and only where the candidates before were hidden: most robots see their first candidate
    choose = np.full(n, nc - 1)
    todo = rows
    for c in range(nc - 1):
        if todo.size == 0:
            break
        seen = _visible(fs, idx[todo], x[todo], y[todo], cx[todo, c], cy[todo, c])
        choose[todo[seen]] = c
        todo = todo[~seen]
    sub = np.stack([cx[rows, choose], cy[rows, choose]], axis=1)
    return sub, ok


def _visible(fs: FieldStack, idx: np.ndarray, x: np.ndarray, y: np.ndarray, px: np.ndarray, py: np.ndarray
             ) -> np.ndarray:
    """planner.segment_free(vis, costmap, (x, y), (px, py)) for each robot idx (same samples)."""
    ex, ey = px - x, py - y
    hyp = _hypot(ex, ey).astype(np.float64)
    res = fs.res[idx]
    ns = np.maximum(2, (hyp / (0.5 * res)).astype(np.int64) + 1)
    smax = int(ns.max())
    tab = np.ones((len(idx), smax))  # padded with t = 1: the end point again
    for m in np.unique(ns):
        tab[ns == m, :m] = _linspace(int(m))
    xs = x[:, None] + tab * ex[:, None]
    ys = y[:, None] + tab * ey[:, None]
    o = fs.origin[idx]
    jj = np.floor((xs - o[:, 0, None]) / res[:, None]).astype(np.int64)
    ii = np.floor((ys - o[:, 1, None]) / res[:, None]).astype(np.int64)
    inside = (ii >= 0) & (ii < fs.shape[idx, 0][:, None]) & (jj >= 0) & (jj < fs.shape[idx, 1][:, None])
    hv, wv = fs.vis.shape[1], fs.vis.shape[2]
    flat = (idx[:, None] * hv + ii) * wv + jj
    hit = fs.vis.reshape(-1)[np.where(inside, flat, 0)] & inside
    out: np.ndarray = ~hit.any(axis=1)
    return out


def path_blocked(fs: FieldStack, idx: np.ndarray, x: np.ndarray, y: np.ndarray, grids: np.ndarray,
                 threshold: float, origin: np.ndarray, res: float, ahead_m: float = 3.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Does an obstacle (a cell of ``grids`` (N, H, W) at or above ``threshold``; robot i's grid at
    ``origin[i]`` with cell ``res``) lie on the next ``ahead_m`` of robot idx's path (sampled every half
    cell)? Returns (blocked, ok) (n,) bool; ok False = no reached cell near the robot (off the field)."""
    pts, npts, ok = descend(fs, idx, x, y, ahead_m)
    n, k = pts.shape[0], pts.shape[1]
    if k < 2:
        return np.zeros(n, bool), ok
    a, b = pts[:, :-1], pts[:, 1:]
    seglen = np.hypot(b[:, :, 0] - a[:, :, 0], b[:, :, 1] - a[:, :, 1])
    m = max(2, int(math.ceil(float(seglen.max()) / (0.5 * res))) + 1)
    t = np.linspace(0.0, 1.0, m)
    xs = a[:, :, None, 0] + t * (b[:, :, None, 0] - a[:, :, None, 0])
    ys = a[:, :, None, 1] + t * (b[:, :, None, 1] - a[:, :, None, 1])
    o = origin[idx]
    jj = np.floor((xs - o[:, 0, None, None]) / res).astype(np.int64)
    ii = np.floor((ys - o[:, 1, None, None]) / res).astype(np.int64)
    _, hh, ww = grids.shape
    inside = (ii >= 0) & (ii < hh) & (jj >= 0) & (jj < ww)
    flat = (idx[:, None, None] * hh + np.where(inside, ii, 0)) * ww + np.where(inside, jj, 0)
    hit = (grids.reshape(-1)[flat] >= threshold) & inside
    return ok & hit.any(axis=(1, 2)), ok


def _dilate_square(mask: np.ndarray, r: int) -> np.ndarray:
    """(B, H, W) bool grown by ``r`` cells in rows and columns (a (2r + 1)^2 square, separable)."""
    out = mask.copy()
    for s in range(1, r + 1):
        out[:, s:, :] |= mask[:, :-s, :]
        out[:, :-s, :] |= mask[:, s:, :]
    rows = out.copy()
    for s in range(1, r + 1):
        out[:, :, s:] |= rows[:, :, :-s]
        out[:, :, :-s] |= rows[:, :, s:]
    return out


def _path_costs(fs: FieldStack, idx: np.ndarray, pts: np.ndarray, npts: np.ndarray,
                obstacles: list[np.ndarray], tables: tuple[float, np.ndarray, np.ndarray]) -> list[np.ndarray]:
    """The cost (the planner's edge sum: length x (half cost + half cost)) of each robot's descent ``pts``
    (from :func:`descend`; point 0 is the robot itself, the path starts at point 1) on each costmap that
    :func:`pooled_costmaps` builds from coarse ``obstacles`` (n, h, w), inf where a path cell is blocked
    there. Only the path's cells are inflated: each cell's squared distance to the nearest obstacle in the
    box of the inflation radius (what squared_obstacle_distance computes), then the same lookup tables
    (``tables`` = costmap.inflation_tables), so the costs are those of the whole costmap."""
    n, k = pts.shape[0], pts.shape[1]
    if k < 3:
        return [np.zeros(n) for _ in obstacles]
    _, h, w = obstacles[0].shape
    cap, blocked_t, cost_t = tables
    r = int(math.floor(cap))
    ci, cj = fs.cells_of(np.repeat(idx, k - 1), pts[:, 1:, 0].ravel(), pts[:, 1:, 1].ravel())
    base = np.repeat(np.arange(n) * (h * w), k - 1)
    di, dj = np.mgrid[-r: r + 1, -r: r + 1]
    di, dj = di.ravel(), dj.ravel()
    a, b = ci[:, None] + di[None, :], cj[:, None] + dj[None, :]  # (cells, box)
    inside = (a >= 0) & (a < h) & (b >= 0) & (b < w)
    at = np.where(inside, base[:, None] + a * w + b, 0)
    sq = np.where(inside, (di * di + dj * dj)[None, :], 2 * r * r + 1)  # the sentinel: none in the box
    d2 = [np.where(o.reshape(-1)[at], sq, 2 * r * r + 1).min(axis=1) for o in obstacles]
    ci, cj = ci.reshape(n, k - 1), cj.reshape(n, k - 1)
    length = np.hypot(np.diff(ci, axis=1), np.diff(cj, axis=1))
    inside = np.arange(k - 2)[None, :] < (npts - 2)[:, None]  # edges between the path's own cells
    out = []
    for d in d2:
        half = np.where(blocked_t[d], np.inf, 0.5 * cost_t[d].astype(np.float64)).reshape(n, k - 1)
        edge = np.where(inside, half[:, :-1] + half[:, 1:], 0.0) * length
        out.append(edge.sum(axis=1) + np.where(np.isinf(half[:, 0]), np.inf, 0.0))
    return out


def paths_still_valid(fs: FieldStack, idx: np.ndarray, x: np.ndarray, y: np.ndarray, obstacles: np.ndarray,
                      robot_radius_cells: float, inflation_cells: float, cost_scale: float = 3.0,
                      tolerance: float = 0.0, bounds: np.ndarray | None = None, stops: np.ndarray | None = None
                      ) -> np.ndarray:
    """Can robot idx keep following its field, computed on the coarse obstacles ``fs.vis`` (inflated by
    :func:`pooled_costmaps`' rule with these radii), now that the obstacles are ``obstacles`` (n, h, w)? True
    when its current path (the descent from its cell to the goal) costs, on the costmap now, at most ``1 +
    tolerance`` times a lower bound of the best path a fresh plan could find. (n,) bool.

    The current path is costed on both costmaps (at its own cells only, :func:`_path_costs`; inf if a cell is
    blocked now); its cost now, less what it exceeded the robot's distance by before (a descent to the
    smallest neighbour can cost a little more than the distance), is compared with min(d_old(robot), m). A
    path that avoids every cell whose cost can have fallen costs at least what it cost before, so at least
    the robot's old distance. Costs can fall only within the inflation box of a vanished obstacle (cells
    A); a path that enters A first reaches, from the goal's side, a neighbour y of A through cells whose
    costs did not fall, so it costs at least old_d(y) + |y - robot| (each step costs at least its length),
    and m is the least of that over A grown by one. old_d(y) is the field's value where it is final; where
    the wave stopped before y, the larger of the straight-line distance to the goal cell and ``bounds - |y -
    stops|`` (the stopping bound and stop cell of the wave toward the robot, :attr:`WaveScratch.bounds`: an
    unreached cell's distance + straight-line distance to the stop cell exceeds the bound). ``tolerance``
    0: keep only a path a fresh plan cannot improve on. A robot off its field is never valid here."""
    n = len(idx)
    out = np.zeros(n, bool)
    if n == 0:
        return out
    nb, h, w = obstacles.shape
    ci, cj = fs.cells_of(idx, x, y)
    dr = fs.value(idx, ci, cj)
    cand = (fs.shape[idx, 0] == h) & (fs.shape[idx, 1] == w) & np.isfinite(dr)
    todo = np.nonzero(cand)[0]
    if todo.size == 0:
        return out
    e = idx[todo]
    tables = inflation_tables(float(robot_radius_cells), float(inflation_cells), float(cost_scale))
    old = fs.vis[e, :h, :w]
    pts, npts, ok = descend(fs, e, x[todo], y[todo], math.inf)
    new_cost, old_cost = _path_costs(fs, e, pts, npts, [obstacles[todo], old], tables)
    with np.errstate(invalid="ignore"):
        now = new_cost - (old_cost - dr[todo])
    # where a fresh plan could be cheaper: within the inflation box of a vanished obstacle
    vanished = old & ~obstacles[todo]
    least = np.full(todo.size, np.inf)
    has = np.nonzero(vanished.reshape(todo.size, -1).any(axis=1))[0]
    if has.size:
        near = _dilate_square(vanished[has], int(math.floor(tables[0])) + 1)
        b, i, j = np.nonzero(near)
        eb = e[has][b]
        d_old = fs.dist[eb, i + 1, j + 1]
        lb = d_old
        fin = np.isfinite(d_old)
        if not fin.all():
            gi, gj = fs.goal_cell[eb, 0], fs.goal_cell[eb, 1]
            eu = np.hypot(i - gi, j - gj)
            if bounds is not None and stops is not None:
                bd, st = bounds[todo][has][b], stops[todo][has][b]
                known = np.isfinite(bd) & (st[:, 0] >= 0)
                eu = np.where(known, np.maximum(eu, np.where(known, bd, 0.0) - np.hypot(i - st[:, 0], j - st[:, 1])),
                              eu)
            lb = np.where(fin, d_old, eu)
        part = np.full(has.size, np.inf)
        np.minimum.at(part, b, lb + np.hypot(i - ci[todo][has][b], j - cj[todo][has][b]))
        least[has] = part
    best = np.minimum(dr[todo], least)
    out[todo] = ok & np.isfinite(now) & (now <= (1.0 + tolerance) * best + 1e-9)
    return out


def cost_to_go(fs: FieldStack, idx: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Each robot idx's field value at the cell of point (px, py), in metres (cells x cost x cell size: the
    path length to the goal as the planner weighs it, >= the length); inf outside the grid or unreached."""
    idx = np.asarray(idx, np.int64)
    if idx.size == 0:
        return np.zeros(0)
    res = fs.res[idx]
    o = fs.origin[idx]
    jj = np.floor((np.asarray(px, np.float64) - o[:, 0]) / res).astype(np.int64)
    ii = np.floor((np.asarray(py, np.float64) - o[:, 1]) / res).astype(np.int64)
    inside = (ii >= 0) & (ii < fs.shape[idx, 0]) & (jj >= 0) & (jj < fs.shape[idx, 1])
    # padded grid: cell (i, j) is at (i + 1, j + 1), the ring (index 0) is inf
    v = fs.dist[idx, np.where(inside, ii + 1, 0), np.where(inside, jj + 1, 0)]
    out: np.ndarray = np.where(inside, v, np.inf) * res
    return out

"""Rolling log-odds occupancy grids for N robots, updated from N scans in one vectorised pass.

The fast simulator steps 16 and more robots in lockstep; :class:`~hdlrm.runtime.guidance.online_map.OnlineMap`
costs ~0.8 ms per scan (sampling 360 rays every half cell), so one map per robot is most of a simulated step.
:class:`BatchedOnlineMap` keeps the same grids (one ``OnlineMapConfig``: size, resolution, hit / miss
log-odds, clamps, thresholds, free range; re-centred the same way) and updates them all at once:

* **Free space by cell, not by ray sample**: a precomputed stencil of the cells within ``free_range_m`` of
  the robot's cell centre, each with its distance and bearing. Per scan every stencil cell looks up the beam
  nearest to its bearing and is free when it lies short of that beam's return (``range - res / 2``, or
  ``free_range_m`` for a beam with no return): each cell once per scan (the "one observation per cell per
  scan" rule the ray version gets from de-duplicated indices), and about a quarter of the work of sampling
  360 rays every 5 cm. A cell a return of the same scan ends in is not cleared by it.
* **Hits** as in OnlineMap: ``+hit`` at each return's end point, once per cell and scan.
* Only the touched cells are clamped.

What differs from OnlineMap: distances and bearings are taken from the robot's cell centre (at 0.1 m cells,
within 7 cm of the robot), and all beams are used (no thinning to ``max_beams``). Same conventions:
``occupied()`` is log-odds >= ``occupied_logodds``; unknown cells are traversable for the planner.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdlrm.runtime.guidance.costmap import GridGeometry
from hdlrm.runtime.guidance.online_map import OnlineMapConfig

#: Free lengths are rounded down to this (the per-bin count table's step).
_STEP_M = 0.01


@dataclass(frozen=True)
class _Stencil:
    """The free-space stencil sorted by bearing bin (one per beam of a full turn at one angle increment)."""

    turn: int  # bins (beams per full turn)
    levels: int  # free-length levels of the count table
    count: np.ndarray  # (turn, levels): cells of the bin closer than level * _STEP_M
    bin_start: np.ndarray  # first stencil index of each bin (cells sorted by bin, then distance)
    offset: np.ndarray  # flat offset of each cell within a grid
    di: np.ndarray
    dj: np.ndarray


class BatchedOnlineMap:
    """``n`` log-odds grids (``n``, N, N) float32 in the odom frame, one per robot."""

    def __init__(self, n: int, cfg: OnlineMapConfig | None = None):
        self.cfg = cfg or OnlineMapConfig()
        c = self.cfg
        self.size = max(8, int(round(c.size_m / c.resolution_m)))
        self.res = c.resolution_m
        self.logodds = np.zeros((n, self.size, self.size), np.float32)
        self.origin = np.zeros((n, 2))
        self.updates = np.zeros(n, np.int64)
        self.recentred = np.zeros(n, np.int64)  # bumped on every shift of the grid (plans on it are stale)
        self._stamp = np.zeros(n * self.size * self.size, np.int32)  # scratch: de-duplication of hit cells
        self._beam_dirs: tuple[tuple[int, float, float], np.ndarray, np.ndarray] = ((0, 0.0, 0.0), np.zeros(0),
                                                                                     np.zeros(0))
        rc = int(math.floor(c.free_range_m / c.resolution_m))
        di, dj = np.mgrid[-rc: rc + 1, -rc: rc + 1]
        dist = np.hypot(di, dj) * c.resolution_m
        keep = (dist < c.free_range_m) & ((di != 0) | (dj != 0))
        self._di, self._dj = di[keep].astype(np.int64), dj[keep].astype(np.int64)
        self._offset = self._di * self.size + self._dj  # flat offset within a grid
        self._dist = dist[keep].astype(np.float32)
        self._bearing = np.arctan2(self._di, self._dj)  # world bearing of each stencil cell, radians
        self._reach = rc
        self._stencils: dict[float, _Stencil] = {}

    def _sorted_stencil(self, angle_increment: float) -> _Stencil:
        st = self._stencils.get(angle_increment)
        if st is None:
            turn = max(1, int(round(2 * math.pi / angle_increment)))
            q = np.floor(self._bearing / angle_increment + 0.5).astype(np.int64) % turn
            order = np.lexsort((self._dist, q))
            bins = np.arange(turn)
            qs, ds = q[order], self._dist[order].astype(np.float64)
            levels = int(math.ceil(self.cfg.free_range_m / _STEP_M)) + 2
            # count[q, l] = cells of bin q closer than l * STEP_M
            count = np.zeros((turn, levels), np.int64)
            lv = np.minimum(np.floor(ds / _STEP_M).astype(np.int64) + 1, levels - 1)  # first level that frees it
            np.add.at(count, (qs, lv), 1)
            count = np.cumsum(count, axis=1)
            st = _Stencil(turn, levels, count, np.searchsorted(qs, bins).astype(np.int64),
                          self._offset[order].astype(np.int64), self._di[order], self._dj[order])
            self._stencils[angle_increment] = st
        return st

    @property
    def n(self) -> int:
        return int(self.logodds.shape[0])

    def geometry(self, i: int) -> GridGeometry:
        return GridGeometry(float(self.origin[i, 0]), float(self.origin[i, 1]), self.res, self.size, self.size)

    def reset(self, i: int, centre: tuple[float, float]) -> None:
        """Forget robot i's map and centre it on ``centre`` (OnlineMap.reset)."""
        half = self.size * self.res / 2
        self.origin[i] = np.floor((np.asarray(centre, float) - half) / self.res) * self.res
        self.logodds[i] = 0.0
        self.updates[i] = 0
        self.recentred[i] += 1

    def _follow(self, idx: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
        """Re-centre (whole cells) the grids whose robot came within a quarter of the size of their edge."""
        half = self.size * self.res / 2
        far = (np.abs(x - (self.origin[idx, 0] + half)) > half / 2) | (np.abs(y - (self.origin[idx, 1] + half))
                                                                         > half / 2)
        for k in np.nonzero(far)[0]:
            i = int(idx[k])
            new = np.floor((np.array([x[k], y[k]]) - half) / self.res) * self.res
            dj, di = np.round((new - self.origin[i]) / self.res).astype(int)
            old = self.logodds[i].copy()
            self.logodds[i] = 0.0
            n = self.size
            si0, si1 = max(0, di), min(n, n + di)
            sj0, sj1 = max(0, dj), min(n, n + dj)
            if si0 < si1 and sj0 < sj1:
                self.logodds[i, si0 - di: si1 - di, sj0 - dj: sj1 - dj] = old[si0:si1, sj0:sj1]
            self.origin[i] = self.origin[i] + np.array([dj, di]) * self.res
            self.recentred[i] += 1

    def update(self, idx: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, ranges: np.ndarray,
               angle_min: float, angle_increment: float, range_min: float, range_max: float) -> None:
        """Integrate one scan per robot ``idx`` (k,) taken at poses (x, y, yaw) (k,); ``ranges`` (k, beams) in
        metres: +inf / NaN / out of range = no return (free out to ``free_range_m``), ``-inf`` = too close
        (ignored), as OnlineMap.update. Raises ValueError for a non-finite pose."""
        c = self.cfg
        idx = np.asarray(idx, np.int64)
        if idx.size == 0:
            return
        x, y, yaw = (np.asarray(v, np.float64) for v in (x, y, yaw))
        if not (np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(yaw).all()):
            raise ValueError("scan pose is not finite")
        self._follow(idx, x, y)
        r = np.asarray(ranges, np.float64).reshape(len(idx), -1)
        beams = r.shape[1]
        n, res = self.size, self.res
        cells = n * n
        hit = np.isfinite(r) & (r >= range_min) & (r <= range_max)
        free_len = np.where(hit, np.minimum(r - 0.5 * res, c.free_range_m),
                            np.where(np.isnan(r) | (r > 0), c.free_range_m, 0.0))
        free_len = np.where(np.isneginf(r), 0.0, free_len).astype(np.float32)
        ox, oy = self.origin[idx, 0], self.origin[idx, 1]
        k = len(idx)
        # returns: their cells, once each
        key = (beams, angle_min, angle_increment)
        if self._beam_dirs[0] != key:  # the beam directions of this scan layout (the same every scan)
            ang = angle_min + angle_increment * np.arange(beams)
            self._beam_dirs = (key, np.cos(ang), np.sin(ang))
        ca, sa = self._beam_dirs[1], self._beam_dirs[2]  # turned by each yaw: no cos/sin per beam and robot
        cy, sy = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        rh = np.where(hit, r, 0.0)
        hj = np.floor((x[:, None] + (cy * ca - sy * sa) * rh - ox[:, None]) / res).astype(np.int64)
        hi = np.floor((y[:, None] + (sy * ca + cy * sa) * rh - oy[:, None]) / res).astype(np.int64)
        ok = hit & (hi >= 0) & (hi < n) & (hj >= 0) & (hj < n)
        hidx = (idx[:, None] * cells + hi * n + hj)[ok]
        order = np.arange(hidx.size, dtype=np.int32)
        self._stamp[hidx] = order
        hidx = hidx.compress(self._stamp.take(hidx) == order)
        flat = self.logodds.reshape(-1)
        before_hits = flat[hidx]  # the cells returns end in are not cleared by the same scan
        # free space: every stencil cell short of the return of the beam nearest to its bearing. The stencil
        # is sorted by bearing bin (one per beam of a full turn), then distance, so the free cells of a beam
        # are a prefix of its bin, whose length a per-bin table of counts gives; only free cells are expanded
        # into indices (the robot's heading is rounded to whole beams)
        st = self._sorted_stencil(angle_increment)
        turn = st.turn
        shift = np.round((yaw + angle_min) / angle_increment).astype(np.int64) % turn
        beam_of_bin = (np.arange(turn)[None, :] - shift[:, None]) % turn  # (k, turn)
        rows = (np.arange(k) * beams)[:, None]
        if beams >= turn:  # a full turn: every bin has its beam (flat gathers, not take_along_axis)
            fl = free_len.reshape(-1)[rows + beam_of_bin]
        else:
            fl = np.where(beam_of_bin < beams, free_len.reshape(-1)[rows + np.minimum(beam_of_bin, beams - 1)], 0.0)
        # cells of bin q with distance < its free length, from the per-bin table of counts (free lengths
        # rounded down to STEP_M: a cell is never cleared beyond the return)
        level = np.minimum((fl * (1.0 / _STEP_M)).astype(np.int64), st.levels - 1)
        count = st.count.reshape(-1)[(np.arange(turn) * st.levels)[None, :] + level].ravel()
        begin = np.broadcast_to(st.bin_start[None, :], (k, turn)).ravel()
        total = int(count.sum())
        ri = np.floor((y - oy) / res).astype(np.int64)
        rj = np.floor((x - ox) / res).astype(np.int64)
        base = idx * cells + ri * n + rj
        first = np.cumsum(count) - count
        pos = np.arange(total) + np.repeat(begin - first, count)  # index into the sorted stencil
        fidx = st.offset[pos] + np.repeat(base, count.reshape(k, turn).sum(axis=1))  # pairs are robot-major
        edge = (ri - self._reach < 0) | (ri + self._reach >= n) | (rj - self._reach < 0) | (rj + self._reach >= n)
        if edge.any():  # a robot near its grid's edge: drop the stencil cells outside the grid
            who = np.repeat(np.repeat(np.arange(k), turn), count)
            gi = ri[who] + st.di[pos]
            gj = rj[who] + st.dj[pos]
            fidx = fidx[(gi >= 0) & (gi < n) & (gj >= 0) & (gj < n)]
        v = flat[fidx] + np.float32(c.miss)
        np.maximum(v, np.float32(c.clamp_min), out=v)
        flat[fidx] = v
        v = before_hits + np.float32(c.hit)
        np.minimum(v, np.float32(c.clamp_max), out=v)
        flat[hidx] = v
        self.updates[idx] += 1

    def occupied(self, i: int | np.ndarray | slice = slice(None)) -> np.ndarray:
        if isinstance(i, np.ndarray) and i.ndim == 1 and 2 * i.size >= self.n:
            # most of the grids: compare in place and pick the rows (a bool gather, not a float32 copy)
            full: np.ndarray = self.logodds >= self.cfg.occupied_logodds
            rows: np.ndarray = full[i]
            return rows
        out: np.ndarray = self.logodds[i] >= self.cfg.occupied_logodds
        return out

"""A rolling log-odds occupancy grid built from the robot's own scans and odometry (no prior map).

Each scan adds ``hit`` log-odds at the end point of every return and ``miss`` along the free part of every
ray (sampled every half cell, up to the return or ``free_range_m`` for beams with no return), clamped to
[``clamp_min``, ``clamp_max``] so that a pedestrian who walked away is cleared after a few scans. The grid
is bounded (``size_m`` square, in the odom frame) and re-centred on the robot, whole cells at a time,
when the robot comes within a quarter of the size of its edge; what falls off is forgotten. Unknown cells
are traversable for the planner (optimistic exploration, replanned as the map fills in).

Vectorised: one scan is a few numpy calls on (beams x samples) index arrays; a fancy ``+=`` with repeated
indices updates each cell once per scan, which is the usual "one observation per cell per scan" rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdlrm.runtime.guidance.costmap import UNKNOWN, GridGeometry


@dataclass(frozen=True)
class OnlineMapConfig:
    size_m: float = 40.0
    resolution_m: float = 0.1
    hit: float = 0.9
    miss: float = -0.4
    clamp_min: float = -2.0
    clamp_max: float = 3.5
    occupied_logodds: float = 0.85  # a cell is an obstacle at or above this (one hit on a fresh cell)
    free_logodds: float = -0.2  # ... and known free at or below this
    free_range_m: float = 6.0  # free space is ray-cast at most this far (and for beams with no return)
    max_beams: int = 360  # scans with more beams are subsampled (min range per group) for the free rays


class OnlineMap:
    """Log-odds grid in the odom frame. ``update(x, y, yaw, ranges, angle_min, angle_increment, rmin, rmax)``
    per scan; ``occupancy()`` gives an ``nav_msgs/OccupancyGrid``-style int8 array."""

    def __init__(self, cfg: OnlineMapConfig | None = None, centre: tuple[float, float] = (0.0, 0.0)):
        self.cfg = cfg or OnlineMapConfig()
        c = self.cfg
        self.n = max(8, int(round(c.size_m / c.resolution_m)))
        self.res = c.resolution_m
        self.logodds = np.zeros((self.n, self.n), np.float32)
        self.origin = np.zeros(2)
        self._recentre(centre, clear=True)
        self.updates = 0
        self.version = 0  # bumped on every update (the planner replans on a newer map)
        self._steps: np.ndarray = np.zeros(0)
        self._buf: np.ndarray = np.zeros((2, 0, 0))  # scratch for the free-ray sample coordinates
        self._angles: tuple[tuple[int, float, float] | None, np.ndarray] = (None, np.zeros(0))
        self._starts: np.ndarray = np.zeros(0, np.intp)

    @property
    def geometry(self) -> GridGeometry:
        return GridGeometry(float(self.origin[0]), float(self.origin[1]), self.res, self.n, self.n)

    def reset(self, centre: tuple[float, float] = (0.0, 0.0)) -> None:
        self._recentre(centre, clear=True)
        self.version += 1

    def _recentre(self, centre: tuple[float, float], clear: bool = False) -> None:
        half = self.n * self.res / 2
        new = np.floor((np.asarray(centre, float) - half) / self.res) * self.res
        if clear:
            self.logodds[:] = 0.0
            self.origin = new
            return
        dj, di = np.round((new - self.origin) / self.res).astype(int)
        if dj == 0 and di == 0:
            return
        old = self.logodds
        out = np.zeros_like(old)
        n = self.n
        # out[i, j] = old[i + di, j + dj] where both are inside
        si0, si1 = max(0, di), min(n, n + di)
        sj0, sj1 = max(0, dj), min(n, n + dj)
        if si0 < si1 and sj0 < sj1:
            out[si0 - di: si1 - di, sj0 - dj: sj1 - dj] = old[si0:si1, sj0:sj1]
        self.logodds = out
        self.origin = self.origin + np.array([dj, di]) * self.res

    def _follow(self, x: float, y: float) -> None:
        half = self.n * self.res / 2
        cx, cy = self.origin[0] + half, self.origin[1] + half
        if abs(x - cx) > half / 2 or abs(y - cy) > half / 2:
            self._recentre((x, y))

    def _group_starts(self, groups: int, k: int) -> np.ndarray:
        """Flat index of the first beam of each group of ``k`` (cached: the scan layout does not change)."""
        if self._starts.size != groups or (groups > 1 and self._starts[1] != k):
            self._starts = np.arange(groups, dtype=np.intp) * k
        return self._starts

    def update(self, x: float, y: float, yaw: float, ranges: np.ndarray, angle_min: float,
               angle_increment: float, range_min: float, range_max: float) -> None:
        """Integrate one scan taken at robot pose (x, y, yaw) in the odom frame. Ranges in metres;
        +inf / NaN / out-of-range = no return (free out to ``free_range_m``); ``-inf`` = too close (ignored)."""
        c = self.cfg
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            raise ValueError("scan pose is not finite")
        self._follow(x, y)
        r = np.asarray(ranges, np.float64).ravel()
        key = (r.size, angle_min, angle_increment)
        if self._angles[0] != key:  # the beam angles of this scan layout (the same every scan)
            self._angles = (key, angle_min + angle_increment * np.arange(r.size))
        ang = self._angles[1]
        if r.size > c.max_beams:  # nearest return per group of beams: the obstacle stays, free rays thin out
            k = -(-r.size // c.max_beams)
            pad = (-r.size) % k
            if pad:
                r = np.concatenate([r, np.full(pad, np.inf)])
                ang = np.concatenate([ang, np.full(pad, ang[-1])])
            rr = r.reshape(-1, k)
            rr = np.where(np.isfinite(rr) & (rr >= range_min), rr, np.inf)
            pick = self._group_starts(rr.shape[0], k) + rr.argmin(axis=1)
            ang = ang.take(pick)
            r = rr.ravel().take(pick)
        hit = np.isfinite(r) & (r >= range_min) & (r <= range_max)
        free_len = np.where(hit, np.minimum(r - 0.5 * self.res, c.free_range_m),
                            np.where(np.isnan(r) | (r > 0), c.free_range_m, 0.0))
        free_len = np.where(np.isneginf(r), 0.0, free_len)
        world = yaw + ang
        cs, sn = np.cos(world), np.sin(world)
        step = 0.5 * self.res
        ns = int(math.ceil(c.free_range_m / step))
        if self._steps.size != ns:
            self._steps = (np.arange(ns) + 0.5) * step
        t = self._steps[None, :]
        keep = t < free_len[:, None]
        # the (beams x samples) sample coordinates in reused buffers (no fresh 350 kB arrays per scan)
        if self._buf.shape != (2, r.size, ns):
            self._buf = np.empty((2, r.size, ns))
        bx, by = self._buf[0], self._buf[1]
        np.multiply(cs[:, None], t, out=bx)
        np.add(bx, x, out=bx)
        np.multiply(sn[:, None], t, out=by)
        np.add(by, y, out=by)
        n, res = self.n, self.res
        ox, oy = float(self.origin[0]), float(self.origin[1])
        kf = keep.ravel()
        uj = (bx.ravel().compress(kf) - ox) / res  # compress = boolean indexing with less overhead
        ui = (by.ravel().compress(kf) - oy) / res
        # every free sample lies within free_range_m of the robot: when that square (plus a cell) is inside
        # the grid, no per-sample bounds test is needed; for u >= 0 truncation is floor
        reach = c.free_range_m / res
        rj, ri = (x - ox) / res, (y - oy) / res
        if rj - reach >= 1 and rj + reach <= n - 1 and ri - reach >= 1 and ri + reach <= n - 1:
            idx = ui.astype(np.int64) * n + uj.astype(np.int64)
        else:
            ok = (ui >= 0) & (ui < n) & (uj >= 0) & (uj < n)
            idx = ui.compress(ok).astype(np.int64) * n + uj.compress(ok).astype(np.int64)
        lo = self.logodds
        flat = lo.ravel()
        flat[idx] += np.float32(c.miss)
        hx, hy = x + cs[hit] * r[hit], y + sn[hit] * r[hit]
        hj = np.floor((hx - ox) / res).astype(np.int64)
        hi = np.floor((hy - oy) / res).astype(np.int64)
        ok = (hi >= 0) & (hi < n) & (hj >= 0) & (hj < n)
        hi, hj = hi[ok], hj[ok]
        flat[hi * n + hj] += np.float32(c.hit)
        # clamp only the window the scan touched (the rest is unchanged and already within the clamp)
        i0, i1 = max(0, int(math.floor(ri - reach)) - 1), min(n, int(math.floor(ri + reach)) + 2)
        j0, j1 = max(0, int(math.floor(rj - reach)) - 1), min(n, int(math.floor(rj + reach)) + 2)
        if hi.size:
            i0, i1 = min(i0, int(hi.min())), max(i1, int(hi.max()) + 1)
            j0, j1 = min(j0, int(hj.min())), max(j1, int(hj.max()) + 1)
        if i0 < i1 and j0 < j1:
            win = lo[i0:i1, j0:j1]
            np.clip(win, c.clamp_min, c.clamp_max, out=win)
        self.updates += 1
        self.version += 1

    def occupied(self) -> np.ndarray:
        return self.logodds >= self.cfg.occupied_logodds

    def occupancy(self) -> np.ndarray:
        """int8 (H, W): -1 unknown, else round(100 p) with p = 1 - 1 / (1 + exp(logodds))."""
        lo = self.logodds
        p = 1.0 - 1.0 / (1.0 + np.exp(lo))
        out = np.round(100 * p).astype(np.int8)
        out[(lo > self.cfg.free_logodds) & (lo < self.cfg.occupied_logodds)] = UNKNOWN
        return out

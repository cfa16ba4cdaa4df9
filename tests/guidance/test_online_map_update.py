"""OnlineMap.update (reused buffers, no per-sample bounds test when the scan fits the grid, clamp of the
touched window only) gives exactly the log-odds of the straightforward per-scan construction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdlrm.runtime.guidance.online_map import OnlineMap, OnlineMapConfig


def reference_update(om: OnlineMap, x: float, y: float, yaw: float, ranges: np.ndarray, angle_min: float,
                     angle_increment: float, range_min: float, range_max: float) -> None:
    """The construction the optimised update replaced: whole (beams x samples) arrays, floor, bounds
    test per sample, clamp of the whole grid."""
    c = om.cfg
    om._follow(x, y)
    r = np.asarray(ranges, np.float64).ravel()
    ang = angle_min + angle_increment * np.arange(r.size)
    if r.size > c.max_beams:
        k = -(-r.size // c.max_beams)
        pad = (-r.size) % k
        rr = np.concatenate([r, np.full(pad, np.inf)]).reshape(-1, k)
        rr = np.where(np.isfinite(rr) & (rr >= range_min), rr, np.inf)
        arg = rr.argmin(axis=1)
        ang = np.concatenate([ang, np.full(pad, ang[-1])]).reshape(-1, k)[np.arange(len(rr)), arg]
        r = rr[np.arange(len(rr)), arg]
    hit = np.isfinite(r) & (r >= range_min) & (r <= range_max)
    free_len = np.where(hit, np.minimum(r - 0.5 * om.res, c.free_range_m),
                        np.where(np.isnan(r) | (r > 0), c.free_range_m, 0.0))
    free_len = np.where(np.isneginf(r), 0.0, free_len)
    cs, sn = np.cos(yaw + ang), np.sin(yaw + ang)
    step = 0.5 * om.res
    t = ((np.arange(int(math.ceil(c.free_range_m / step))) + 0.5) * step)[None, :]
    keep = t < free_len[:, None]
    fx, fy = (x + cs[:, None] * t)[keep], (y + sn[:, None] * t)[keep]
    n, lo = om.n, om.logodds
    flat = lo.ravel()
    for px, py, v in ((fx, fy, c.miss), (x + cs[hit] * r[hit], y + sn[hit] * r[hit], c.hit)):
        j = np.floor((px - om.origin[0]) / om.res).astype(np.int64)
        i = np.floor((py - om.origin[1]) / om.res).astype(np.int64)
        ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
        flat[i[ok] * n + j[ok]] += np.float32(v)
    np.clip(lo, c.clamp_min, c.clamp_max, out=lo)


@pytest.mark.parametrize("size_m, beams, spread", [(10.0, 360, 2.0), (24.0, 720, 6.0), (40.0, 720, 12.0),
                                                   (8.0, 1000, 3.5)])
def test_update_matches_the_reference_construction(size_m: float, beams: int, spread: float) -> None:
    cfg = OnlineMapConfig(size_m=size_m, resolution_m=0.1)
    fast, ref = OnlineMap(cfg), OnlineMap(cfg)
    rng = np.random.default_rng(beams)
    for _ in range(40):
        # poses near the grid's edge too (re-centring, free rays running off the grid)
        x, y, yaw = rng.uniform(-spread, spread), rng.uniform(-spread, spread), rng.uniform(-math.pi, math.pi)
        r = rng.uniform(0.0, 14.0, beams).astype(np.float32)
        r[rng.random(beams) < 0.2] = np.inf
        r[rng.random(beams) < 0.03] = np.nan
        r[rng.random(beams) < 0.03] = -np.inf
        args = (x, y, yaw, r, -math.pi, 2 * math.pi / beams, 0.1, 10.0)
        fast.update(*args)
        reference_update(ref, *args)
        np.testing.assert_array_equal(fast.origin, ref.origin)
        np.testing.assert_array_equal(fast.logodds, ref.logodds)
    # a real map: clamped free space and returns
    assert (fast.logodds == cfg.clamp_min).any() and (fast.logodds > 0).any()

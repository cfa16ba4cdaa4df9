"""Observation building shared by the runtime and every simulator (numpy only, vectorised).

The same functions turn a LaserScan + odometry + goal into the policy's inputs on the robot and in
training, so a policy sees identical numbers in both places. See :mod:`hdlrm.runtime.contract.model_meta` for the
spec objects and ``docs/design-choices.md`` for why each choice was made.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from hdlrm.runtime.contract.model_meta import STATE_DIM, ImageSpec, ScanSpec, StateSpec


def clean_ranges(ranges: np.ndarray, range_min: float, range_max: float) -> tuple[np.ndarray, int]:
    """Apply LaserScan conventions (REP 117); returns (ranges in metres, number of invalid beams).

    * finite values in [range_min, range_max] are returns and are kept;
    * ``+inf`` means no return within range_max (free space up to range_max): kept as ``+inf``;
    * ``-inf`` means an object closer than the sensor can measure: it becomes ``range_min``;
    * NaN (an erroneous measurement) and finite values outside [range_min, range_max] are *invalid*: they
      become NaN, which every consumer treats as unknown, never as free space (the binner leaves such
      beams out of a bin's minimum, the collision guard counts them as blocked).
    """
    r = np.asarray(ranges, dtype=np.float32)
    keep = (r >= range_min) & (r <= range_max)  # False for NaN (comparisons with NaN do not warn)
    keep |= r == np.inf
    out = np.where(keep, r, np.float32(np.nan))
    too_close = r == -np.inf
    if too_close.any():
        out[too_close] = np.float32(range_min)
        keep |= too_close
    return out, int(r.size - np.count_nonzero(keep))


def policy_ranges(cleaned: np.ndarray, range_min: float) -> np.ndarray:
    """The ranges handed to policies that read the beams themselves (planners, the safety shield), from
    :func:`clean_ranges`'s output: every invalid beam (NaN) becomes ``max(range_min, 0)``, an obstacle as
    close as the sensor sees, never free space; ``+inf`` (no return) stays. The runtime loop and the
    pybullet evaluation both call this, so a shield sees the same numbers in both."""
    invalid = np.isnan(cleaned)
    if not invalid.any():
        return cleaned
    return np.where(invalid, np.float32(max(float(range_min), 0.0)), cleaned)


class ScanBinner:
    """Resamples a scan with any beam count / angular layout onto the model's bins by angle.

    Each model bin takes the minimum of the valid sensor beams whose angle falls inside it (invalid = NaN
    beams are left out; a bin with none left reads NaN, for the caller to fill: :class:`InvalidBinFill` on
    the robot, :func:`scan_to_model` in the simulators). A bin that no beam falls in (sensor coarser than the
    model) copies the nearest beam within one bin width; a bin the sensor does not cover at all reads as 'no
    return' (range_max). Works on one scan (n,) or a batch (N, n).

    Building one costs O(n log n) time and O(n + bins) memory for n sensor beams (the layout cache in the
    control loop builds one per new layout, so a hostile layout must not cost more).
    """

    def __init__(self, spec: ScanSpec, n_in: int, angle_min: float, angle_increment: float):
        if n_in < 1:
            raise ValueError("a scan needs at least one beam")
        if not (math.isfinite(angle_min) and math.isfinite(angle_increment)) or angle_increment == 0:
            raise ValueError(f"invalid scan angles: angle_min={angle_min}, angle_increment={angle_increment}")
        self.spec = spec
        w = spec.bin_width
        span = spec.angle_max - spec.angle_min
        full_circle = span >= 2 * math.pi - 1e-6
        ang = angle_min + angle_increment * np.arange(n_in, dtype=np.float64)
        rel = ang - spec.angle_min
        if full_circle:
            rel = np.mod(rel, 2 * math.pi)
        bins = np.floor(rel / w + 1e-9).astype(np.int64)
        inside = (rel >= 0) & (bins >= 0) & (bins < spec.beams)
        idx = np.nonzero(inside)[0]
        order = idx[np.argsort(bins[idx], kind="stable")]
        sorted_bins = bins[order]
        self._order = order
        self._nonempty, self._starts = np.unique(sorted_bins, return_index=True)
        # Empty bins: the nearest sensor beam (circular distance on a full circle) if within one bin width,
        # else no return. Beam angles are evenly spaced, so the nearest beam to a bin centre is found by
        # rounding (angle - angle_min) / increment: O(bins), never a bins x beams distance matrix.
        empty = np.setdiff1d(np.arange(spec.beams), self._nonempty)
        centres = spec.angle_min + (empty + 0.5) * w
        shifts = (-2 * math.pi, 0.0, 2 * math.pi) if full_circle else (0.0,)
        best_d = np.full(len(empty), np.inf)
        best_k = np.zeros(len(empty), dtype=np.int64)
        for shift in shifts:
            k = np.clip(np.rint((centres + shift - angle_min) / angle_increment), 0, n_in - 1).astype(np.int64)
            d = np.abs(ang[k] - (centres + shift))
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_k = np.where(better, k, best_k)
        ok = best_d <= max(w, abs(angle_increment))
        self._empty = empty
        self._empty_src = np.where(ok, best_k, -1)

    def __call__(self, ranges: np.ndarray) -> np.ndarray:
        """ranges: cleaned (see :func:`clean_ranges`: +inf = no return, NaN = invalid). Returns metres
        clipped to the spec, NaN where a bin holds no valid beam."""
        r = np.asarray(ranges, dtype=np.float32)
        out = np.full(r.shape[:-1] + (self.spec.beams,), np.inf, dtype=np.float32)
        if len(self._order):
            # fmin ignores NaN unless every beam of the bin is NaN
            out[..., self._nonempty] = np.fmin.reduceat(r[..., self._order], self._starts, axis=-1)
        if len(self._empty):
            src = np.where(self._empty_src >= 0, self._empty_src, 0)
            vals = r[..., src]
            out[..., self._empty] = np.where(self._empty_src >= 0, vals, np.inf)
        return np.clip(out, self.spec.range_min, self.spec.range_max)


class InvalidBinFill:
    """What the policy sees in a bin whose beams were all invalid (the runtime's choice; see
    docs/wire-format.md "LaserScan conventions").

    The bin's last valid reading while it is at most ``max_age_s`` old (a sporadic dropout keeps the
    picture the policy had a moment ago), else ``range_min``: an obstacle as close as the sensor can see,
    the conservative reading for "unknown" (the policy turns away from it; the collision guard and the
    invalid-share stop act on the raw beams independently of this).
    """

    def __init__(self, spec: ScanSpec, max_age_s: float):
        self.spec = spec
        self.max_age_s = float(max_age_s)
        self._value = np.full(spec.beams, spec.range_min, dtype=np.float32)
        self._t = np.full(spec.beams, -np.inf)
        self._latest = -math.inf

    def reset(self) -> None:
        self._value[:] = self.spec.range_min
        self._t[:] = -np.inf
        self._latest = -math.inf

    def __call__(self, binned: np.ndarray, t: float) -> tuple[np.ndarray, int]:
        """(binned with every NaN bin filled, number of bins filled); remembers the valid bins at ``t``."""
        if t < self._latest:
            self.reset()  # time went backwards (sim reset, clock jump): nothing remembered is trustworthy
        self._latest = t
        bad = np.isnan(binned)
        if not bad.any():  # the common case: remember everything, fill nothing
            self._value[:] = binned
            self._t[:] = t
            return binned, 0
        good = ~bad
        self._value[good] = binned[good]
        self._t[good] = t
        n_bad = int(np.count_nonzero(bad))
        fresh = (t - self._t[bad]) <= self.max_age_s
        out = binned.copy()
        out[bad] = np.where(fresh, self._value[bad], np.float32(self.spec.range_min))
        return out, n_bad


def normalise_scan(binned_m: np.ndarray, spec: ScanSpec) -> np.ndarray:
    """Metres (already clipped to [range_min, range_max]) -> model units, per ``spec.normalisation``."""
    r = np.asarray(binned_m, dtype=np.float32)
    if spec.normalisation == "log_range":
        lo = np.float32(spec.range_min)
        log_r: np.ndarray = np.log(r / lo)  # numpy types ufunc calls as Any
        return (log_r / np.float32(math.log(spec.range_max / spec.range_min))).astype(np.float32)
    if spec.normalisation == "range_over_max":
        return (r / np.float32(spec.range_max)).astype(np.float32)
    raise ValueError(f"unknown scan normalisation '{spec.normalisation}'")


def resize_nearest(a: np.ndarray, h: int, w: int, axis: int = 0) -> np.ndarray:
    """Nearest-neighbour resize of axes ``axis`` and ``axis + 1`` to (h, w) (vectorised index gather)."""
    ax = axis % a.ndim
    ys = (np.arange(h) * a.shape[ax] // h).clip(0, a.shape[ax] - 1)
    xs = (np.arange(w) * a.shape[ax + 1] // w).clip(0, a.shape[ax + 1] - 1)
    out: np.ndarray = np.take(np.take(a, ys, axis=ax), xs, axis=ax + 1)
    return out


def image_to_model(depth_m: np.ndarray, rgb: np.ndarray | None, spec: ImageSpec) -> np.ndarray:
    """Camera frames -> the ``image`` input, the same numbers on the robot, in pybullet and in the fast sim.

    ``depth_m``: (..., H, W) metres, non-finite = no return; ``rgb``: (..., H, W, 3) in 0..255, used only
    when ``spec.kind`` is ``rgbd`` (None there gives depth only, as the pybullet evaluator always did).
    Returns (..., C, H', W') float32 at the spec's size (nearest-neighbour resized where the frame has
    another size): RGB / 255 first (``rgbd``), then depth clipped to [0, depth_max] / depth_max, so no
    return reads 1. Arithmetic stays in the depth's own dtype until the final float32 cast.
    """
    d = np.asarray(depth_m)
    d = np.where(np.isfinite(d), d, spec.depth_max)
    if d.shape[-2:] != (spec.height, spec.width):
        d = resize_nearest(d, spec.height, spec.width, axis=-2)
    d = np.clip(d, 0.0, spec.depth_max) / spec.depth_max
    if spec.kind == "depth" or rgb is None:
        depth_only: np.ndarray = d[..., None, :, :].astype(np.float32)
        return depth_only
    c = np.asarray(rgb)[..., :3].astype(np.float32) / 255.0
    if c.shape[-3:-1] != (spec.height, spec.width):
        c = resize_nearest(c, spec.height, spec.width, axis=-3)
    return np.concatenate([np.moveaxis(c, -1, -3), d[..., None, :, :]], axis=-3).astype(np.float32)


def goal_in_robot_frame(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, gx: np.ndarray, gy: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Distance and bearing (rad, robot frame, wrapped to [-pi, pi)) of the goal."""
    dx, dy = np.asarray(gx) - np.asarray(x), np.asarray(gy) - np.asarray(y)
    dist = np.hypot(dx, dy)
    bearing = np.arctan2(dy, dx) - np.asarray(yaw)
    bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
    return dist, bearing


def build_state(
    x: np.ndarray | float,
    y: np.ndarray | float,
    yaw: np.ndarray | float,
    gx: np.ndarray | float,
    gy: np.ndarray | float,
    v: np.ndarray | float,
    omega: np.ndarray | float,
    spec: StateSpec,
) -> np.ndarray:
    """The ``state`` input, shape (..., STATE_DIM): scaled goal distance, sin/cos of bearing, v, omega."""
    dist, bearing = goal_in_robot_frame(np.asarray(x), np.asarray(y), np.asarray(yaw), np.asarray(gx), np.asarray(gy))
    out = np.empty(np.shape(dist) + (STATE_DIM,), dtype=np.float32)
    out[..., 0] = np.minimum(dist, spec.goal_distance_max) / spec.goal_distance_max
    out[..., 1] = np.sin(bearing)
    out[..., 2] = np.cos(bearing)
    out[..., 3] = np.clip(np.asarray(v) / spec.v_max, -1.5, 1.5)
    out[..., 4] = np.clip(np.asarray(omega) / spec.omega_max, -1.5, 1.5)
    return out


class ScanHistory:
    """Scan history for one robot with irregular frame times (the runtime).

    ``push(t, frame)`` returns (history, beams), newest first: frame k is the stored frame whose time is
    nearest to ``t - k * stride``. Before enough history exists, the oldest frame repeats (as at a
    simulator reset), so the first observation is [f0, f0, f0].
    """

    def __init__(self, spec: ScanSpec):
        self.spec = spec
        self._frames: deque[tuple[float, np.ndarray]] = deque()

    def reset(self) -> None:
        self._frames.clear()

    def push(self, t: float, frame: np.ndarray) -> np.ndarray:
        spec = self.spec
        frames = self._frames
        if frames and t < frames[-1][0]:
            frames.clear()  # time went backwards (sim reset, clock jump): start over
        frames.append((t, np.asarray(frame, dtype=np.float32)))
        horizon = t - (spec.history + 0.5) * spec.history_stride_s
        while len(frames) > 1 and frames[1][0] <= horizon:
            frames.popleft()
        times = np.fromiter((f[0] for f in frames), dtype=np.float64, count=len(frames))
        targets = t - spec.history_stride_s * np.arange(spec.history)
        pick = np.abs(times[None, :] - targets[:, None]).argmin(axis=1)
        return np.stack([frames[i][1] for i in pick])


class BatchScanHistory:
    """Scan history for N simulated robots stepping at exactly ``history_stride_s`` (the fast simulator).

    Gives the same stacks as :class:`ScanHistory` fed frames ``stride`` apart.
    """

    def __init__(self, spec: ScanSpec, n_envs: int):
        self.spec = spec
        self.buf = np.zeros((n_envs, spec.history, spec.beams), dtype=np.float32)

    def reset(self, frames: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        if mask is None:
            self.buf[:] = frames[:, None, :]
        else:
            self.buf[mask] = frames[mask][:, None, :]
        return self.buf.copy()

    def push(self, frames: np.ndarray) -> np.ndarray:
        self.buf[:, 1:] = self.buf[:, :-1]
        self.buf[:, 0] = frames
        return self.buf.copy()


def scan_to_model(
    ranges: np.ndarray, binner: ScanBinner, range_min: float, range_max: float
) -> tuple[np.ndarray, int]:
    """Raw LaserScan ranges -> one normalised frame (beams,), and the number of invalid beams.

    For the simulators: a bin whose beams are all invalid (only noise pushing a reading past the limits
    produces one there) reads range_max, as it did before invalid beams were told apart from 'no return',
    so training and evaluation numbers are unchanged. The runtime fills such bins with
    :class:`InvalidBinFill` instead.
    """
    cleaned, n_invalid = clean_ranges(ranges, range_min, range_max)
    binned = binner(cleaned)
    binned = np.where(np.isnan(binned), np.float32(binner.spec.range_max), binned)
    return normalise_scan(binned, binner.spec), n_invalid

"""Fast vectorised navigation simulator: N environments stepped together in numpy.

* LiDAR: analytic ray-segment and ray-circle intersection by *angular sweep*: every primitive within
  range is turned into the interval of beams it subtends, and only those (primitive, beam) pairs are
  evaluated; a scatter-min keeps the nearest hit per beam. No per-beam or per-obstacle Python loop.
* Robot: differential drive; the commanded (v, omega) is a target reached under acceleration limits,
  integrated with ``substeps`` midpoint steps per control period (default 2 x 0.05 s). Pedestrians move
  with :mod:`hdlrm.sim_bridge.fast.pedestrians`, one 0.1 s semi-implicit Euler step per control period.
  Collision, clearance and reward are evaluated once per control step (the robot moves <= 8 cm per
  step, less than its radius).
* Observations are built with :mod:`hdlrm.runtime.contract.observation` exactly as the runtime builds them.
* Optional depth (or RGB-D) camera: 128 columns cast as rays through the same 2.5D world (walls and
  obstacles are vertical prisms of ``obstacle_height``, pedestrians of ``peds.height``), rows from a
  pinhole model with the floor plane. See docs/worlds.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from hdlrm.runtime.contract.model_meta import ImageSpec, ScanSpec, StateSpec
from hdlrm.runtime.contract.observation import (
    BatchScanHistory,
    ScanBinner,
    build_state,
    image_to_model,
    scan_to_model,
)
from hdlrm.sim_bridge.fast.pedestrians import FAR, PedestrianBatch
from hdlrm.sim_bridge.task.energy import drive_power
from hdlrm.sim_bridge.task.reward import RewardConfig, combine_reward, safety_reward
from hdlrm.sim_bridge.worlds import (
    ENV_TYPES,
    EVAL_SEED_OFFSET,
    LidarSpec,
    Scenario,
    WorldConfig,
    default_config,
    make_scenario,
)

F32 = np.float32
NEAR_CONTACT_M = 0.1  # clearance below which a frame counts as (near-)contact (the paper's CR)
CAMERA_HFOV = math.radians(90.0)  # horizontal and vertical field of view of the square pinhole camera
CAMERA_HEIGHT = 0.3  # m above the floor, looking straight ahead
#: RGB of each surface class for the optional rgbd camera: wall, box, cylinder, pedestrian, floor, none.
CLASS_RGB_255 = np.array([[180, 180, 180], [150, 110, 70], [70, 110, 200], [200, 60, 60], [90, 90, 90], [0, 0, 0]],
                         dtype=F32)
CLASS_RGB = CLASS_RGB_255 / 255.0  # the same colours in 0..1 (pybullet's visual shapes)
#: What VecNavSim.step / step_velocity return, batched over the environments:
#: (observations, reward, terminated, truncated (time limit), info).
StepResult = tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]


#: The largest evaluation seed offset: scenario seeds (EVAL_SEED_OFFSET + S + k) are int64 arrays.
MAX_EVAL_SEED = 2**62


def eval_seed_error(seed: int, flag: str = "--seed") -> str | None:
    """Why ``seed`` cannot be an evaluation seed offset S (scenarios EVAL_SEED_OFFSET + S + k), or None: a
    negative S runs training scenarios; one above MAX_EVAL_SEED overflows the int64 scenario seeds."""
    if seed < 0:
        return f"{flag} must be >= 0 (evaluation scenarios are {EVAL_SEED_OFFSET:_} + S + k; below are training's)"
    if seed > MAX_EVAL_SEED:
        return f"{flag} must be <= 2**62 = {MAX_EVAL_SEED} (scenario seeds are int64)"
    return None


def episode_seed(split: str, seed: int, k: int) -> int:
    """Scenario seed of the k-th episode started. Training seeds stay below EVAL_SEED_OFFSET."""
    if split == "train":
        return (int(seed) * 100_003 + k) % EVAL_SEED_OFFSET
    if split == "eval":
        return EVAL_SEED_OFFSET + int(seed) + k
    raise ValueError(f"unknown seed split '{split}' (train|eval)")


# ------------------------------------------------------------------------------------------------------
# ray casting
# ------------------------------------------------------------------------------------------------------

_BEAM_TABLES: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _beam_table(n: int) -> tuple[np.ndarray, np.ndarray]:
    """cos / sin of k * 2 pi / n, float32, cached."""
    if n not in _BEAM_TABLES:
        a = np.arange(n) * (2 * math.pi / n)
        _BEAM_TABLES[n] = (np.cos(a).astype(F32)[None, :], np.sin(a).astype(F32)[None, :])
    return _BEAM_TABLES[n]


def _expand(cnt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For counts c_j: (owner index j, offset 0..c_j-1) of every expanded element."""
    total = int(cnt.sum())
    owner = np.repeat(np.arange(len(cnt)), cnt)
    starts = np.cumsum(cnt) - cnt
    return owner, np.arange(total) - starts[owner]


def sweep_cast(px: np.ndarray, py: np.ndarray, yaw: np.ndarray, segs: np.ndarray, circles: np.ndarray,
               n_beams: int, angle_min: float, range_max: float) -> np.ndarray:
    """Exact ranges (N, n_beams) float32 of full-circle scans; +inf where nothing is within range_max.

    px, py, yaw: (N,); segs (N, M, 4) x1 y1 x2 y2; circles (N, Q, 3) x y radius. Beam k points at
    yaw + angle_min + k * 2 pi / n_beams. Padding primitives far away are culled by distance.
    """
    n_env = len(px)
    inc = 2 * math.pi / n_beams
    base = np.asarray(yaw, dtype=np.float64) + angle_min
    # world-frame direction of every beam of every env (a rotation of the cached beam table; np.cos on
    # N x beams float64 would cost more than the whole sweep), gathered by flat index below
    cos_k, sin_k = _beam_table(n_beams)
    cb, sb = np.cos(base).astype(F32)[:, None], np.sin(base).astype(F32)[:, None]
    dir_c = (cos_k * cb - sin_k * sb).ravel()
    dir_s = (sin_k * cb + cos_k * sb).ravel()
    out = np.full(n_env * n_beams, np.inf, dtype=F32)
    px64, py64 = np.asarray(px, np.float64)[:, None], np.asarray(py, np.float64)[:, None]
    envs, los, widths = [], [], []
    n_seg = 0
    if segs.shape[1]:
        ax = segs[..., 0] - px64
        ay = segs[..., 1] - py64
        dx = segs[..., 2] - segs[..., 0]
        dy = segs[..., 3] - segs[..., 1]
        ll = dx * dx + dy * dy
        t = np.clip(-(ax * dx + ay * dy) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
        near = np.hypot(ax + t * dx, ay + t * dy)
        env, m = np.nonzero((near < range_max) & (ll > 1e-12))
        n_seg = len(env)
        if n_seg:
            ax, ay, dx, dy = ax[env, m], ay[env, m], dx[env, m], dy[env, m]
            bx, by = ax + dx, ay + dy
            a1, a2 = np.arctan2(ay, ax), np.arctan2(by, bx)
            d = np.mod(a2 - a1 + math.pi, 2 * math.pi) - math.pi
            envs.append(env)
            los.append(np.where(d >= 0, a1, a2))
            widths.append(np.abs(d))
            length = np.sqrt(dx * dx + dy * dy)
            nx, ny = (-dy / length), (dx / length)
            cc = nx * ax + ny * ay
            sg = np.where(cc < 0, -1.0, 1.0)
            nx, ny, cc = (nx * sg).astype(F32), (ny * sg).astype(F32), np.abs(cc).astype(F32)
    n_circ = 0
    if circles.shape[1]:
        ox = circles[..., 0] - px64
        oy = circles[..., 1] - py64
        rad = circles[..., 2]
        dist = np.hypot(ox, oy)
        env, q = np.nonzero((dist - rad < range_max) & (rad > 0))
        n_circ = len(env)
        if n_circ:
            ox, oy, rad, dist = ox[env, q], oy[env, q], rad[env, q], dist[env, q]
            ac = np.arctan2(oy, ox)
            half = np.where(dist > rad, np.arcsin(np.clip(rad / np.maximum(dist, 1e-12), 0.0, 1.0)), math.pi)
            envs.append(env)
            los.append(ac - half)
            widths.append(2 * half)
            ox32, oy32 = ox.astype(F32), oy.astype(F32)
            r2, d2 = (rad * rad).astype(F32), (dist * dist).astype(F32)
    if envs:
        # one expansion for all primitives: segment pairs come first (owners are sorted)
        env = np.concatenate(envs)
        lo, width = np.concatenate(los), np.concatenate(widths)
        f = np.mod((lo - base[env]) / inc, n_beams)
        k0 = np.ceil(f - 1e-9)
        cnt = np.maximum(np.floor(f + width / inc + 1e-9) - k0 + 1, 0).astype(np.int64)
        owner, off = _expand(cnt)
        k = np.mod(k0.astype(np.int64), n_beams)[owner] + off
        k -= n_beams * (k >= n_beams)  # k0 < n and cnt <= n + 1: one wrap at most
        flat = env[owner] * n_beams + k
        c, s = dir_c[flat], dir_s[flat]
        t_seg = int(cnt[:n_seg].sum())
        r = np.empty(len(flat), dtype=F32)
        if n_seg:
            o = owner[:t_seg]
            den = nx[o] * c[:t_seg] + ny[o] * s[:t_seg]
            r[:t_seg] = cc[o] / np.maximum(den, F32(1e-9))
        if n_circ:
            o = owner[t_seg:] - n_seg
            tt = ox32[o] * c[t_seg:] + oy32[o] * s[t_seg:]
            disc = np.maximum(r2[o] - (d2[o] - tt * tt), F32(0.0))
            r[t_seg:] = np.maximum(tt - np.sqrt(disc), F32(0.0))
        np.minimum.at(out, flat, r)
    out[out > range_max] = np.inf
    return out.reshape(n_env, n_beams)


def brute_cast(px: np.ndarray, py: np.ndarray, angles: np.ndarray, segs: np.ndarray,
               circles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference ray caster: every ray against every primitive. angles (N, R) world angles.

    Returns (ranges (N, R) float64, +inf on miss; hit (N, R) int: index into concat(segs, circles), -1 miss).
    """
    c, s = np.cos(angles)[..., None], np.sin(angles)[..., None]  # (N, R, 1)
    best = np.full(angles.shape, np.inf)
    hit = np.full(angles.shape, -1, dtype=np.int64)
    m = segs.shape[1]
    if m:
        ax = (segs[..., 0] - px[:, None])[:, None, :]
        ay = (segs[..., 1] - py[:, None])[:, None, :]
        ex = (segs[..., 2] - segs[..., 0])[:, None, :]
        ey = (segs[..., 3] - segs[..., 1])[:, None, :]
        den = c * ey - s * ex
        ok_den = np.abs(den) > 1e-12
        den = np.where(ok_den, den, 1.0)
        t = (ax * ey - ay * ex) / den
        u = (ax * s - ay * c) / den
        r = np.where(ok_den & (t > 0) & (u >= 0) & (u <= 1), t, np.inf)
        idx = r.argmin(-1)
        best = np.take_along_axis(r, idx[..., None], -1)[..., 0]
        hit = np.where(np.isfinite(best), idx, -1)
    if circles.shape[1]:
        ox = (circles[..., 0] - px[:, None])[:, None, :]
        oy = (circles[..., 1] - py[:, None])[:, None, :]
        rad = circles[..., 2][:, None, :]
        tt = ox * c + oy * s
        disc = rad * rad - (ox * ox + oy * oy - tt * tt)
        r = np.where((disc >= 0) & (rad > 0), tt - np.sqrt(np.maximum(disc, 0.0)), np.inf)
        r = np.where(r > 0, r, np.inf)
        idx = r.argmin(-1)
        rc = np.take_along_axis(r, idx[..., None], -1)[..., 0]
        better = rc < best
        best = np.where(better, rc, best)
        hit = np.where(better, m + idx, hit)
    return best, hit


def _noisy(ranges: np.ndarray, lidar: LidarSpec, rng: np.random.Generator | None) -> np.ndarray:
    if rng is None or (lidar.noise_std <= 0 and lidar.dropout <= 0):
        return ranges
    out = ranges
    if lidar.noise_std > 0:
        out = out + rng.standard_normal(out.shape, dtype=F32) * F32(lidar.noise_std)
    if lidar.dropout > 0:
        out = np.where(rng.random(out.shape, dtype=F32) < lidar.dropout, F32(np.inf), out)
    return out


def cast_lidar(scenario: Scenario, pose: Sequence[float], ped_positions: np.ndarray | None = None,
               ped_radii: np.ndarray | None = None, lidar: LidarSpec | None = None,
               rng: np.random.Generator | None = None) -> np.ndarray:
    """One LaserScan's ranges (beams,) in metres for robot pose (x, y, yaw) in ``scenario``'s static
    geometry plus pedestrians (default: the scenario's current ones). +inf = no return; noise only if
    ``rng`` is given. The pybullet bridge checks rayTestBatch against this."""
    lidar = lidar or scenario.lidar
    if ped_positions is None:
        ped_positions, ped_radii = scenario.peds.positions, scenario.peds.radius
    peds = np.concatenate([np.asarray(ped_positions, np.float64).reshape(-1, 2),
                           np.asarray(ped_radii, np.float64).reshape(-1, 1)], axis=1)
    circles = np.concatenate([scenario.cylinders.reshape(-1, 3), peds])[None]
    x, y, yaw = (float(v) for v in pose)
    r = sweep_cast(np.array([x]), np.array([y]), np.array([yaw]), scenario.walls[None], circles,
                   lidar.beams, lidar.angle_min, lidar.range_max)[0]
    return _noisy(r, lidar, rng)


# ------------------------------------------------------------------------------------------------------
# camera
# ------------------------------------------------------------------------------------------------------


def render_camera(px: np.ndarray, py: np.ndarray, yaw: np.ndarray, segs: np.ndarray, circles: np.ndarray,
                  heights: np.ndarray, classes: np.ndarray, spec: ImageSpec) -> np.ndarray:
    """(N, C, H, W) float32 depth/depth_max (1 = no return) or RGB/255 + depth, by column ray casting.

    heights / classes: (N, M + Q) per-primitive prism height and surface class (index into CLASS_RGB).
    """
    w, h = spec.width, spec.height
    f = (w / 2) / math.tan(CAMERA_HFOV / 2)
    col = np.arctan((w / 2 - np.arange(w) - 0.5) / f)  # column 0 = left = +angle
    tan_r = (h / 2 - np.arange(h) - 0.5) / f  # row 0 = top
    ang = np.asarray(yaw)[:, None] + col[None, :]
    rng_, hit = brute_cast(np.asarray(px, np.float64), np.asarray(py, np.float64), ang, segs, circles)
    z_obj = rng_ * np.cos(col)[None, :]  # forward (optical-axis) depth
    hid = np.where(hit >= 0, hit, 0)
    top = np.where(hit >= 0, np.take_along_axis(heights, hid, 1), 0.0)
    cls = np.where(hit >= 0, np.take_along_axis(classes, hid, 1), 5)
    zo = z_obj[:, None, :]
    tr = tan_r[None, :, None]
    z_floor = np.where(tr < 0, CAMERA_HEIGHT / np.maximum(-tr, 1e-9), np.inf)
    h_hit = CAMERA_HEIGHT + zo * tr
    sees_obj = np.isfinite(zo) & (h_hit <= top[:, None, :]) & (zo <= z_floor)
    depth = np.where(sees_obj, zo, z_floor)  # metres, +inf = no return
    if spec.kind == "depth":
        return image_to_model(depth, None, spec)
    pix_cls = np.where(sees_obj, cls[:, None, :], np.where(np.isfinite(z_floor), 4, 5))
    return image_to_model(depth, CLASS_RGB_255[pix_cls], spec)  # colours (N, H, W, 3) in 0..255


# ------------------------------------------------------------------------------------------------------
# the vectorised environment
# ------------------------------------------------------------------------------------------------------

# frozen dataclasses: safe as shared defaults
DEFAULT_SCAN, DEFAULT_STATE, DEFAULT_REWARD = ScanSpec(), StateSpec(), RewardConfig()


class VecNavSim:
    """N navigation environments stepped in lockstep at ``control_period_s`` with auto-reset.

    Scenario seeds: the k-th episode started (counting across all envs in env order) uses
    ``episode_seed(split, seed, k)``: split "train" stays in [0, 1e6), "eval" is 1e6 + seed + k.
    """

    def __init__(self, n_envs: int, env_types: str | Sequence[str], seed: int,
                 actions: Sequence[tuple[float, float]], scan_spec: ScanSpec = DEFAULT_SCAN,
                 state_spec: StateSpec = DEFAULT_STATE, image: ImageSpec | None = None,
                 control_period_s: float = 0.1, reward: RewardConfig = DEFAULT_REWARD,
                 world_config: WorldConfig | dict[str, WorldConfig] | None = None, substeps: int = 2,
                 split: str = "train"):
        if n_envs < 1:
            raise ValueError("n_envs must be >= 1")
        if isinstance(env_types, str):
            env_types = list(ENV_TYPES) if env_types == "all" else [env_types]
        for t in env_types:
            if t not in ENV_TYPES:
                raise ValueError(f"unknown env type '{t}' (choose from {', '.join(ENV_TYPES)} or all)")
        self.n_envs = n_envs
        self.env_types = [env_types[i % len(env_types)] for i in range(n_envs)]
        self.env_index = np.array([ENV_TYPES.index(t) for t in self.env_types])
        if isinstance(world_config, WorldConfig):
            self.configs = {t: replace(world_config, env_type=t) for t in set(self.env_types)}
        else:
            wc = world_config or {}
            self.configs = {t: wc.get(t) or default_config(t) for t in set(self.env_types)}
        first = self.configs[self.env_types[0]]
        self.robot, self.lidar = first.robot, first.lidar
        for t, c in self.configs.items():
            if c.robot != self.robot or c.lidar != self.lidar:
                raise ValueError(f"env type '{t}' has a different robot/lidar spec: one VecNavSim needs one robot")
        self.actions = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
        if len(self.actions) == 0:
            raise ValueError("actions table is empty")
        self.scan_spec, self.state_spec, self.image = scan_spec, state_spec, image
        self.control_period_s = float(control_period_s)
        self.substeps = int(substeps)
        self.reward_cfg = reward
        self.split = split
        self.seed = int(seed)
        lid = self.lidar
        self.binner = ScanBinner(scan_spec, lid.beams, lid.angle_min, lid.angle_increment)
        self.hist = BatchScanHistory(scan_spec, n_envs)
        self.peds = PedestrianBatch(n_envs)
        n = n_envs
        self.pose = np.zeros((n, 3))
        self.vel = np.zeros((n, 2))
        self.goal = np.zeros((n, 2))
        self._scen: list[Scenario | None] = [None] * n
        self.walls = np.zeros((n, 0, 4))
        self.cyls = np.zeros((n, 0, 3))
        self.field = np.full((n, 1, 1), np.inf, dtype=F32)
        self.field_origin = np.zeros((n, 2))
        self.field_res = np.ones(n)
        self._episode_counter = 0
        self.reset_time_s = 0.0  # wall time spent generating scenarios (benchmarks report it apart)
        self._rng = np.random.default_rng(seed)
        self._last_lidar = np.full((n, lid.beams), np.inf, dtype=F32)
        # per-episode accumulators
        self.t, self.path_len, self.energy = np.zeros(n), np.zeros(n), np.zeros(n)
        self.contact, self.steps = np.zeros(n), np.zeros(n)
        self.min_ped = np.full(n, np.inf)
        self.prev_phi = np.zeros(n)  # geodesic distance to the goal at the previous step
        self.time_limit = np.zeros(n)
        self.shortest = np.zeros(n)
        self.goal_tol = np.zeros(n)
        self.obstacle_height = np.ones(n)
        self.ep_seed = np.zeros(n, dtype=np.int64)
        self._obs: dict[str, np.ndarray] | None = None

    # --- state management -----------------------------------------------------------------------------
    def _zero_stats(self, mask: np.ndarray) -> None:
        """Start the per-episode accumulators of the envs in ``mask``."""
        for arr in (self.t, self.path_len, self.energy, self.contact, self.steps):
            arr[mask] = 0.0
        self.min_ped[mask] = np.inf

    def _pad(self, arr: np.ndarray, m: int, fill: np.ndarray) -> np.ndarray:
        if arr.shape[1] >= m:
            return arr
        extra = np.broadcast_to(fill, (arr.shape[0], m - arr.shape[1], arr.shape[2])).copy()
        return np.concatenate([arr, extra], axis=1)

    def load_scenario(self, i: int, sc: Scenario) -> None:
        """Put scenario ``sc`` into env i (robot at its start, at rest). Does not touch observations."""
        if sc.robot != self.robot or sc.lidar != self.lidar:
            raise ValueError("scenario robot/lidar spec differs from this simulator's")
        far_seg = np.array([FAR, -FAR, FAR, -FAR])  # degenerate: culled everywhere
        far_cyl = np.array([FAR, -FAR, 0.0])
        self.walls = self._pad(self.walls, len(sc.walls), far_seg)
        self.cyls = self._pad(self.cyls, len(sc.cylinders), far_cyl)
        self.walls[i] = far_seg
        self.walls[i, : len(sc.walls)] = sc.walls
        self.cyls[i] = far_cyl
        self.cyls[i, : len(sc.cylinders)] = sc.cylinders
        fh, fw = sc.goal_field.shape
        if fh > self.field.shape[1] or fw > self.field.shape[2]:
            big = np.full((self.n_envs, max(fh, self.field.shape[1]), max(fw, self.field.shape[2])), np.inf, F32)
            big[:, : self.field.shape[1], : self.field.shape[2]] = self.field
            self.field = big
        self.field[i] = np.inf
        self.field[i, :fh, :fw] = sc.goal_field
        self.field_origin[i] = sc.grid_origin
        self.field_res[i] = sc.grid_resolution
        self.peds.load(i, sc)
        self.pose[i] = sc.start
        self.vel[i] = 0.0
        self.goal[i] = sc.goal
        self.time_limit[i] = sc.time_limit_s
        self.shortest[i] = sc.shortest_path_length
        self.goal_tol[i] = sc.goal_tolerance
        self.obstacle_height[i] = sc.obstacle_height
        self.ep_seed[i] = sc.seed
        self.env_index[i] = sc.env_index
        self._scen[i] = sc
        m = np.zeros(self.n_envs, bool)
        m[i] = True
        self._zero_stats(m)
        self.prev_phi[i] = self._potential(np.array([i]))[0]

    def scenario(self, i: int) -> Scenario:
        """Env i's current scenario, pedestrians at their current state."""
        sc = self._scen[i]
        if sc is None:
            raise RuntimeError("call reset() first")
        peds = sc.peds.copy()
        k = peds.count
        peds.positions[:] = self.peds.pos[i, :k]
        peds.velocities[:] = self.peds.vel[i, :k]
        peds.goals[:] = self.peds.goal[i, :k]
        return replace(sc, peds=peds)

    def _new_episodes(self, idx: np.ndarray) -> None:
        t0 = time.perf_counter()
        for i in idx:
            s = episode_seed(self.split, self.seed, self._episode_counter)
            self._episode_counter += 1
            t = self.env_types[i]
            self.load_scenario(int(i), make_scenario(t, s, self.configs[t]))
        self.reset_time_s += time.perf_counter() - t0

    # --- sensing --------------------------------------------------------------------------------------
    def _circles(self, idx: np.ndarray | slice) -> np.ndarray:
        p = self.peds
        ped = np.concatenate([p.pos[idx], np.where(p.active[idx], p.radius[idx], 0.0)[..., None]], axis=-1)
        return np.concatenate([self.cyls[idx], ped], axis=1)

    def _cast(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        lid = self.lidar
        pose = self.pose[idx]
        r = sweep_cast(pose[:, 0], pose[:, 1], pose[:, 2], self.walls[idx], self._circles(idx), lid.beams,
                       lid.angle_min, lid.range_max)
        return _noisy(r, lid, self._rng)

    def _frames(self, lidar: np.ndarray) -> np.ndarray:
        return scan_to_model(lidar, self.binner, self.lidar.range_min, self.lidar.range_max)[0]

    def _state(self) -> np.ndarray:
        p = self.pose
        return build_state(p[:, 0], p[:, 1], p[:, 2], self.goal[:, 0], self.goal[:, 1], self.vel[:, 0],
                           self.vel[:, 1], self.state_spec)

    def _image(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        assert self.image is not None
        segs, circ = self.walls[idx], self._circles(idx)
        n = len(segs)
        oh = self.obstacle_height[idx]
        nk = self.cyls.shape[1]
        heights = np.concatenate([np.broadcast_to(oh[:, None], (n, segs.shape[1] + nk)),
                                  np.full((n, self.peds.p), 1.75)], axis=1)
        classes = np.concatenate([np.zeros((n, segs.shape[1]), np.int64), np.full((n, nk), 2, np.int64),
                                  np.full((n, self.peds.p), 3, np.int64)], axis=1)
        pose = self.pose[idx]
        return render_camera(pose[:, 0], pose[:, 1], pose[:, 2], segs, circ, heights, classes, self.image)

    def _potential(self, idx: np.ndarray) -> np.ndarray:
        """Geodesic distance to goal at the robot: min over the 4x4 nearby cells of field + distance."""
        res = self.field_res[idx][:, None, None]
        ox, oy = self.field_origin[idx, 0][:, None, None], self.field_origin[idx, 1][:, None, None]
        x, y = self.pose[idx, 0][:, None, None], self.pose[idx, 1][:, None, None]
        j0 = np.floor((x - ox) / res - 1.5).astype(np.int64)
        i0 = np.floor((y - oy) / res - 1.5).astype(np.int64)
        off = np.arange(4)
        ii = i0 + off[None, :, None]
        jj = j0 + off[None, None, :]
        h, w = self.field.shape[1:]
        inside = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
        vals = self.field[idx[:, None, None], np.clip(ii, 0, h - 1), np.clip(jj, 0, w - 1)]
        cx, cy = ox + (jj + 0.5) * res, oy + (ii + 0.5) * res
        cand = np.where(inside, vals + np.hypot(x - cx, y - cy), np.inf).reshape(len(idx), -1).min(axis=1)
        eu = np.hypot(self.goal[idx, 0] - self.pose[idx, 0], self.goal[idx, 1] - self.pose[idx, 1])
        phi: np.ndarray = np.where(np.isfinite(cand), cand, eu)
        return phi

    def _clearance(self) -> tuple[np.ndarray, np.ndarray]:
        """(clearance to anything, clearance to pedestrians): robot surface to obstacle surface, m."""
        x, y = self.pose[:, 0:1], self.pose[:, 1:2]
        w = self.walls
        dx, dy = w[..., 2] - w[..., 0], w[..., 3] - w[..., 1]
        ll = dx * dx + dy * dy
        t = np.clip(((x - w[..., 0]) * dx + (y - w[..., 1]) * dy) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
        d_wall = np.hypot(x - w[..., 0] - t * dx, y - w[..., 1] - t * dy).min(axis=1, initial=np.inf)
        c = self.cyls
        d_cyl = (np.hypot(x - c[..., 0], y - c[..., 1]) - c[..., 2]).min(axis=1, initial=np.inf)
        p = self.peds
        d_ped = np.where(p.active, np.hypot(x - p.pos[..., 0], y - p.pos[..., 1]) - p.radius, np.inf)
        d_ped = d_ped.min(axis=1, initial=np.inf)
        r = self.robot.radius
        static = np.minimum(d_wall, d_cyl) - r
        # boxes are in self.walls as their edges: the robot cannot get inside one without first touching an
        # edge, and that contact ends the episode as a collision
        return np.minimum(static, d_ped - r), d_ped - r

    def _sigma_v2(self) -> np.ndarray:
        p = self.peds
        near = p.active & (np.hypot(p.pos[..., 0] - self.pose[:, 0:1], p.pos[..., 1] - self.pose[:, 1:2])
                           < self.reward_cfg.velocity_radius)
        cnt = near.sum(axis=1)
        safe = np.maximum(cnt, 1)[:, None]
        mean = (p.vel * near[..., None]).sum(axis=1) / safe
        dev = ((p.vel - mean[:, None, :]) ** 2).sum(-1) * near
        return np.where(cnt >= 2, dev.sum(axis=1) / np.maximum(cnt, 1), 0.0)

    # --- public API -----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        # a seed restarts the scenario sequence; no seed continues it (Gymnasium's reset semantics)
        if seed is not None:
            self.seed = int(seed)
            self._rng = np.random.default_rng(seed)
            self._episode_counter = 0
        self._new_episodes(np.arange(self.n_envs))
        lidar = self._cast()
        self._last_lidar = lidar
        obs = {"scan": self.hist.reset(self._frames(lidar)), "state": self._state()}
        if self.image is not None:
            obs["image"] = self._image()
        self._obs = obs
        return obs

    def raw_observation(self) -> dict[str, np.ndarray | np.float64]:
        """What a classical planner sees: LaserScan ranges (m, +inf = no return), odometry, goal."""
        return {"ranges": self._last_lidar.copy(), "pose": self.pose.copy(), "velocity": self.vel.copy(),
                "goal": self.goal.copy(), "angle_min": np.float64(self.lidar.angle_min),
                "angle_increment": np.float64(self.lidar.angle_increment),
                "range_min": np.float64(self.lidar.range_min), "range_max": np.float64(self.lidar.range_max)}

    def step(self, actions: np.ndarray) -> StepResult:
        a = np.asarray(actions)
        if a.shape != (self.n_envs,) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"actions must be {self.n_envs} integer indices, got shape {a.shape} {a.dtype}")
        if a.min() < 0 or a.max() >= len(self.actions):
            raise ValueError(f"action index out of range [0, {len(self.actions)})")
        cmd = self.actions[a]
        return self.step_velocity(cmd[:, 0], cmd[:, 1])

    def step_velocity(self, v: np.ndarray, omega: np.ndarray) -> StepResult:
        if self._obs is None:
            raise RuntimeError("call reset() first")
        rb, cfg = self.robot, self.reward_cfg
        v_cmd = np.clip(np.asarray(v, np.float64), -rb.v_max, rb.v_max)
        w_cmd = np.clip(np.asarray(omega, np.float64), -rb.omega_max, rb.omega_max)
        dt = self.control_period_s / self.substeps
        vms, wms, accs, alphas = [], [], [], []
        for _ in range(self.substeps):
            v0, w0 = self.vel[:, 0], self.vel[:, 1]
            v1 = v0 + np.clip(v_cmd - v0, -rb.accel_max * dt, rb.accel_max * dt)
            w1 = w0 + np.clip(w_cmd - w0, -rb.alpha_max * dt, rb.alpha_max * dt)
            vm, wm = 0.5 * (v0 + v1), 0.5 * (w0 + w1)
            vms.append(vm)
            wms.append(wm)
            accs.append((v1 - v0) / dt)
            alphas.append((w1 - w0) / dt)
            yaw_mid = self.pose[:, 2] + 0.5 * wm * dt
            self.pose[:, 0] += vm * dt * np.cos(yaw_mid)
            self.pose[:, 1] += vm * dt * np.sin(yaw_mid)
            self.pose[:, 2] = np.mod(self.pose[:, 2] + wm * dt + math.pi, 2 * math.pi) - math.pi
            self.path_len += np.abs(vm) * dt
            self.vel[:, 0], self.vel[:, 1] = v1, w1
        # one vectorised power evaluation for all substeps (same numbers as one call per substep)
        power = drive_power(np.stack(vms), np.stack(wms), np.stack(accs), np.stack(alphas), rb) * dt
        energy = np.zeros(self.n_envs)
        for row in power:
            energy += row
        # pedestrians: one social-force step per control period (stable at 0.1 s; see pedestrians.py)
        self.peds.step(self.control_period_s, self.walls, self.cyls, self.pose[:, :2], None, rb.radius)
        self.t += self.control_period_s
        self.steps += 1
        self.energy += energy
        clearance, ped_clear = self._clearance()
        self.min_ped = np.minimum(self.min_ped, ped_clear)
        collision = clearance <= 0.0
        near = clearance < NEAR_CONTACT_M
        self.contact += near
        dist_goal = np.hypot(self.goal[:, 0] - self.pose[:, 0], self.goal[:, 1] - self.pose[:, 1])
        success = (dist_goal <= self.goal_tol) & ~collision
        timeout = (self.t >= self.time_limit - 1e-9) & ~success & ~collision
        terminated = success | collision
        lidar = self._cast()
        self._last_lidar = lidar
        rho = np.mean(lidar < cfg.density_radius, axis=1)
        sigma_v2 = self._sigma_v2()
        phi = self._potential(np.arange(self.n_envs))
        r_goal = cfg.progress_scale * (self.prev_phi - phi) + cfg.success_bonus * success
        self.prev_phi = phi
        r_safe = safety_reward(clearance, collision, cfg)
        r_energy = cfg.energy_scale * energy + cfg.time_cost
        reward = combine_reward(r_goal, r_safe, r_energy, rho, sigma_v2, cfg.adaptive).astype(F32)
        obs = {"scan": self.hist.push(self._frames(lidar)), "state": self._state()}
        if self.image is not None:
            obs["image"] = self._image()
        info: dict[str, Any] = {
            "r_goal": r_goal.astype(F32), "r_safe": r_safe.astype(F32), "r_energy": r_energy.astype(F32),
            "rho": rho.astype(F32), "sigma_v2": sigma_v2.astype(F32), "collision": collision,
            "near_contact": near, "success": success, "timeout": timeout, "energy_j": energy,
            "min_clearance": clearance, "scenario_seed": self.ep_seed.copy(),
        }
        done = terminated | timeout
        any_done = bool(done.any())

        def cp(a: np.ndarray) -> np.ndarray:
            # copies only when a reset will overwrite the arrays (rows are only valid where done anyway)
            return a.copy() if any_done else a

        info["final_obs"] = {k: cp(v) for k, v in obs.items()}
        info["episode"] = {
            "success": success, "collision": collision, "timeout": timeout,
            "path_length": cp(self.path_len), "shortest_path_length": cp(self.shortest),
            "energy_j": cp(self.energy), "time_s": cp(self.t), "frames": self.steps.astype(np.int64),
            "contact_frames": self.contact.astype(np.int64), "min_ped_distance": cp(self.min_ped),
            "env_type": cp(self.env_index), "seed": cp(self.ep_seed),
        }
        info["done"] = done
        info["final_pose"] = cp(self.pose)  # where each robot was before an auto-reset moved it
        info["final_peds"] = cp(self.peds.pos)
        if any_done:
            idx = np.nonzero(done)[0]
            self._new_episodes(idx)
            lid_new = self._cast(idx)
            self._last_lidar[idx] = lid_new
            frames = np.zeros((self.n_envs, self.scan_spec.beams), F32)
            frames[idx] = self._frames(lid_new)
            obs["scan"] = self.hist.reset(frames, done)
            obs["state"] = self._state()
            if self.image is not None:
                obs["image"][idx] = self._image(idx)
        self._obs = obs
        return obs, reward, terminated, timeout, info

    def close(self) -> None:
        pass

"""Safety shield: mask the policy's actions that would bring the robot too close to what the LiDAR sees.

Every control cycle, for every entry of the action table, the unicycle is rolled forward over a short
horizon (``horizon_s`` in ``steps`` steps) from the measured (v, omega) toward the action's target within the
acceleration limits, in the robot frame of the current scan. Along each rollout the shield computes the
surface clearance (centre distance minus ``robot_radius_m``) to

* the current scan's points (min-pooled into ``bins`` angular sectors; only points within reach), and
* moving obstacles' predicted points: the scan is cut into segments (neighbouring sectors whose ranges
  differ by less than ``segment_jump_m`` + 5 % of the range); segments narrower than ``max_width_m`` and
  of at least ``min_segment_sectors`` sectors (with ``foreground_only``: both neighbouring sectors farther)
  are candidate people; their centroids, put in the odometry frame, are matched to the previous cycle's
  (nearest within ``gate_m``), which gives a velocity (low-passed, clipped to ``max_speed_mps``); segments
  faster than ``min_speed_mps`` for ``confirm_cycles`` cycles in a row become discs moved at that constant
  velocity along the horizon (their points stay static points too, ``moving_points_static``: a tracker may
  add predictions, never remove what the scan shows now).

An action's time to collision is the first rollout time at which the clearance falls below ``margin_m``
(``inf`` if it never does within the horizon). An action is admissible when its time to collision with
static points is at least ``ttc_min_s`` (0.8 s: a stop from 0.8 m/s at 1 m/s^2 takes that long, so the "hold
the action" rollouts cover what the robot sweeps before it could stand still) and with predicted moving
obstacles at least
``ttc_moving_min_s`` (longer, because people keep coming after the robot stops). When the robot is
already closer than ``margin_m`` to a point, that point's threshold becomes its current clearance minus
1 cm, so actions that open the gap stay admissible and those that close it do not; ``escape`` then narrows
the candidates to the actions that get back out of the margin within ``ttc_min_s``.

Against people two settings are measured but off by default (docs/shield.md, "People: passive safety and a
margin for people"): ``moving_rule`` "passive" checks the discs against one step of the action followed by a
full brake, counting contacts only while the robot still moves ("hold_then_passive": only in cycles where the
hold check leaves nothing that drives), and ``moving_margin_scale`` < 1 keeps a smaller margin to tracked
people than ``margin_m``.

The shield takes the best Q among the candidates: the admissible actions (after ``escape``), or the
fallback's; when only in-place turns are left, ``hold_turn`` keeps the direction the first such cycle chose
(the policy's Q of turning left and right flipped from cycle to cycle next to walls). If none is admissible,
the fallback (``fallback``) is

* ``"least_bad"`` (default): the action whose rollout stays clear longest (the most steps before its
  first violation; ties broken by Q). Next to a wall that is braking or turning in place; in a crowd that
  does not see the robot it is often stepping aside, where braking would wait to be hit; or
* ``"max_clearance"``: the action whose rollout keeps the largest smallest clearance over the horizon (ties
  within CLEARANCE_TIE_M, then the larger static clearance, then Q); fewer wall contacts, more collisions in
  flows of people (docs/shield.md); or
* ``"brake_turn"``: *brake and turn in place*: v = 0 (the drive decelerates at its limit) with the omega of
  the best-Q in-place action of the table (v = 0 entries), or omega = 0 if the table has none. Turning in
  place does not move the disc footprint, so it never reduces static clearance.

numpy only, no per-beam or per-action Python loop (the only loop is over the few candidate segments when
they are matched to the previous cycle's; from 30 current x previous pairs their nearest neighbours come from
one numpy table); ``bench/bench_shield.py`` measures a cycle. At these sizes (180
sectors, 22 actions x 10 steps) numpy's per-call overhead (~0.3-2 us a call, a view ~0.2 us), not
arithmetic, is the cost, so a cycle is kept to few calls: the rollouts are one batched computation from tables
built for the action table, static points are culled exactly to what the first ``ttc_min_s`` of any rollout
can reach, moving discs to those that can come near at some step (the robot's reach grows with the step), and
the fallback's whole-horizon ranking (``steps_clear``) is computed only when needed, its first ``ttc_min_s``
taken from the admissibility check (which alone ranks it when every action violates there, the usual fallback).
The per-cycle buffers and their views are made once per scan layout; the nearest sector's range (one
reduction) settles whether anything is near, whether a point is inside its own reach and whether ``escape``
can apply; the rollouts are reused while the measured (v, omega) repeats (a robot at rest, the simulators
holding an action at its target speed; odometry on a robot rarely repeats). None of this changes a decision:
tests/runtime/test_shield_equivalence.py holds every output to a record written before it. Cost per cycle:
docs/shield.md, "Cost" (bench/bench_shield.py; ``--repeats``/``--passes``/``--refine`` take each cycle's
minimum over many runs, which leaves out the shared machine's scheduling): median 35-75 us, p99 80-125 us
over structured, dynamic, maze and corridor at load 4-5, with a new measured velocity each cycle or not; the
slowest cycles predict many discs (and rank the fallback), or escape. A single timed run adds the machine's
noise (p99 ~150-290 us at that load). ``--velocity-noise 0.01`` is the robot's
case; without it the bench's constant velocity reuses the rollouts. ShieldedPolicy.act adds ~12 us for the
runtime's one robot (VecShield.select_one).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Protocol

import numpy as np

from hdlrm.runtime.contract.model_meta import PolicyMetadata
from hdlrm.runtime.policies.base import Action

#: What to do when no action is admissible (ShieldParams.fallback).
FALLBACKS = ("least_bad", "max_clearance", "brake_turn")

#: How the least-bad fallback breaks ties among the actions that stay clear equally long
#: (ShieldParams.fallback_ties): ``"q"``: the policy's best Q; ``"clearance"``: the most static clearance over
#: the horizon, counted up to ``margin_m`` (beyond the margin all are equal), then the best Q.
FALLBACK_TIES = ("q", "clearance")

#: How actions are checked against predicted moving obstacles (ShieldParams.moving_rule):
#: ``"hold"``: the action held over ``ttc_moving_min_s`` keeps clear of the predicted discs;
#: ``"passive"``: the action taken for one step and then a full brake keeps clear of them while the robot is
#: still moving (passive safety: a contact may only happen with the robot at rest);
#: ``"hold_then_passive"``: ``"hold"``, and ``"passive"`` in the cycles where ``"hold"`` leaves no action that
#: drives (v != 0).
MOVING_RULES = ("hold", "passive", "hold_then_passive")

#: How actions are checked against the scan's static points (ShieldParams.static_rule): ``"hold"``: the action
#: held for ``ttc_min_s`` keeps the margin; ``"hold_or_stop"``: that, or the action for one control step and
#: then a stop through one of the table's in-place turns keeps it, never letting a point come closer than
#: ``robot_radius_m + stop_floor_m`` (docs/shield.md, "Admitting an action the robot can still stop after").
STATIC_RULES = ("hold", "hold_or_stop")

#: m: fallback "max_clearance" treats rollouts whose smallest clearance is this close to the best one as equal
#: (the policy's Q then picks among them): below the LiDAR's noise, so noise does not decide.
CLEARANCE_TIE_M = 0.002

_NO_RETURN = 1.0e3  # m: where a sector without a return is put (beyond every reach)

_FLOAT64 = np.dtype(np.float64)

#: the tracker searches each centroid's nearest previous one with numpy from this many (current x previous) pairs
_MATCH_PAIRS_NUMPY = 30

#: the tracker takes at most this many candidate segments a cycle, the nearest ones: its matching is quadratic in
#: their number (a scan of 8192 beams cut into two-beam segments took ~0.7 s a cycle); a crowd in 180 sectors
#: rarely has a third of that
MAX_TRACKED_SEGMENTS = 64

#: m^2: |X - p|^2 - reach^2 values this close to zero are recomputed in the product of the admissibility check's
#: shape before they rank the fallback (SafetyShield._static_violations); rounding differences between products of
#: different shapes are ~1e-14 here
STATIC_TIE = 1e-9

#: s: obstacle tracks older than this are dropped. The tracker matches each cycle's segments to the previous
#: cycle's only; when the previous cycle is more than this before the current one (the loop skipped the
#: shield during a stop, stale inputs, no goal), its tracks and velocities are forgotten and every segment
#: starts as a new track, so a long stop never leaves a stale velocity (5 control periods at 10 Hz; a person
#: at 1.3 m/s leaves the 0.35 m gate within 0.3 s anyway).
TRACK_MAX_AGE_S = 0.5


@dataclass(frozen=True)
class ShieldParams:
    """Shield settings; the runtime reads them from ``[shield]`` (hdlrm.runtime.config.ShieldConfig)."""

    robot_radius_m: float = 0.2
    accel_max_mps2: float = 1.0
    alpha_max_radps2: float = 3.0
    horizon_s: float = 1.0
    steps: int = 10
    margin_m: float = 0.15
    ttc_min_s: float = 0.8
    ttc_moving_min_s: float = 1.0
    bins: int = 180
    track_moving: bool = True
    segment_jump_m: float = 0.15
    max_width_m: float = 1.0
    gate_m: float = 0.35
    min_speed_mps: float = 0.15
    max_speed_mps: float = 2.5
    velocity_smoothing: float = 0.5
    fallback: str = "least_bad"
    fallback_ties: str = "clearance"
    min_segment_sectors: int = 2
    moving_points_static: bool = True
    hold_turn: bool = True
    confirm_cycles: int = 2
    escape: bool = True
    foreground_only: bool = False
    moving_rule: str = "hold"
    moving_margin_scale: float = 1.0
    static_rule: str = "hold_or_stop"
    stop_floor_m: float = 0.11
    fallback_walls_first: bool = True

    def __post_init__(self) -> None:
        checks = (
            ("robot_radius_m", self.robot_radius_m > 0),
            ("accel_max_mps2", self.accel_max_mps2 > 0),
            ("alpha_max_radps2", self.alpha_max_radps2 > 0),
            ("horizon_s", self.horizon_s > 0),
            ("steps", self.steps >= 1),
            ("margin_m", self.margin_m >= 0),
            ("ttc_min_s", 0 <= self.ttc_min_s <= self.horizon_s),
            ("ttc_moving_min_s", 0 <= self.ttc_moving_min_s <= self.horizon_s),
            ("bins", self.bins >= 8),
            ("segment_jump_m", self.segment_jump_m > 0),
            ("max_width_m", self.max_width_m > 0),
            ("gate_m", self.gate_m > 0),
            ("min_speed_mps", self.min_speed_mps >= 0),
            ("max_speed_mps", self.max_speed_mps > self.min_speed_mps),
            ("velocity_smoothing", 0 <= self.velocity_smoothing < 1),
            ("fallback", self.fallback in FALLBACKS),
            ("fallback_ties", self.fallback_ties in FALLBACK_TIES),
            ("min_segment_sectors", self.min_segment_sectors >= 1),
            ("confirm_cycles", self.confirm_cycles >= 1),
            ("moving_rule", self.moving_rule in MOVING_RULES),
            ("moving_margin_scale", 0 <= self.moving_margin_scale <= 1),
            ("static_rule", self.static_rule in STATIC_RULES),
            ("stop_floor_m", 0 <= self.stop_floor_m <= 1),
        )
        for name, ok in checks:
            if not ok:
                raise ValueError(f"shield.{name} = {getattr(self, name)} is out of range")


@dataclass
class ShieldDecision:
    """What the shield did this cycle."""

    action: int  # chosen table index; -1 = fallback with no in-place entry in the table
    v: float
    omega: float
    overridden: bool  # the chosen action differs from the policy's argmax
    fallback: bool  # no action was admissible
    n_admissible: int
    n_moving: int  # moving segments used for prediction


class SafetyShield:
    """One robot's shield. Keeps the previous cycle's segment centroids for the moving-obstacle tracker;
    call :meth:`reset` at a new episode / goal.

    At these sizes numpy's per-call overhead (~0.5-2 us), not arithmetic, is what a cycle costs, so everything
    that depends only on the action table and the scan layout is built once here: the rollout tables
    (targets and acceleration bounds per step, the prefix-sum matrices that turn speeds into headings and
    positions), the sector directions, and the buffers the cycle writes into. The rollouts of the last
    measured (v, omega) stay in their buffers and are reused while it repeats."""

    def __init__(self, actions: np.ndarray | list[tuple[float, float]], params: ShieldParams | None = None):
        self.p = params or ShieldParams()
        self.actions = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
        if len(self.actions) == 0:
            raise ValueError("shield: the action table is empty")
        if not np.isfinite(self.actions).all():  # a nan target would be commanded as it is
            raise ValueError("shield: the action table has a non-finite (v, omega) entry")
        p = self.p
        n_a, n_t = len(self.actions), p.steps
        self.dt = p.horizon_s / p.steps
        self.t = np.linspace(self.dt, p.horizon_s, p.steps)  # (T,)
        self._tcol = self.t[:, None]  # (T, 1)
        # a violation at rollout step k < these counts happens before the time-to-collision threshold
        self._k_static = int(np.searchsorted(self.t, p.ttc_min_s - 1e-9))
        self._k_moving = int(np.searchsorted(self.t, p.ttc_moving_min_s - 1e-9))
        # rollout tables, (2, T, A): row 0 forward speed, row 1 yaw rate. A step's speed approaches the action's
        # target at the acceleration limit: v0 + clip(target - v0, -a t, a t); only v0, w0 change per cycle.
        # Laid out (2, T * A), the limits written out in full: an operand broadcast along the short action axis
        # costs a ufunc a loop per step.
        target = np.empty((2, n_t, n_a))
        target[0] = self.actions[:, 0]
        target[1] = self.actions[:, 1]
        self._target = target.reshape(2, n_t * n_a)
        limit = np.stack([p.accel_max_mps2 * self._tcol, p.alpha_max_radps2 * self._tcol])  # (2, T, 1)
        self._limit = np.broadcast_to(limit, (2, n_t, n_a)).reshape(2, n_t * n_a).copy()
        self._neg_limit = -self._limit
        # the measured (v, omega) written out over (2, T * A): an operand of the same shape takes a ufunc a third of
        # the time of a broadcast (2, 1) one
        self._vw0 = np.zeros((2, n_t * n_a))
        self._vw0_v, self._vw0_w = self._vw0[0], self._vw0[1]
        self._vw_flat = np.empty((2, n_t * n_a))
        self._vw = self._vw_flat.reshape(2, n_t, n_a)  # the same memory, (2, T, A)
        self._v_steps, self._w_steps = self._vw[0], self._vw[1]
        # prefix sums as matrix products over the step axis: midpoint heading dt (sum_{j<=k} w_j - w_k / 2), and
        # position dt sum_{j<=k} v_j (cos, sin)(heading_j)
        lower = np.tril(np.ones((n_t, n_t)))
        self._heading_sum = self.dt * (lower - 0.5 * np.eye(n_t))
        self._position_sum = self.dt * lower
        self._cos_sin = np.empty((2, n_t, n_a))
        self._cos, self._sin = self._cos_sin[0], self._cos_sin[1]
        # every rollout point as a column [x, y, 1] (step-major: the first k * A columns are the first k steps),
        # so that |X - p|^2 - |X|^2 = [-2 px, -2 py, |p|^2] . [x, y, 1] is one matrix product for all points
        self._xy1 = np.ones((3, n_t * n_a))
        self._xy = self._xy1[:2].reshape(2, n_t, n_a)
        self._xx = np.empty((2, n_t * n_a))
        self._xy1_xy, self._xx_x, self._xx_y = self._xy1[:2], self._xx[0], self._xx[1]
        # -|X|^2: a rollout point violates a static point when min_i(rows_i . [x, y, 1]) < -|X|^2, the same
        # comparison as min + |X|^2 < 0 (a sum of two doubles rounds to zero only when it is zero), one call less
        self._neg_norm2 = np.empty(n_t * n_a)
        self._traj = np.empty((n_t, n_a), complex)  # the same points as x + iy, for the moving discs
        # the first k_static steps' columns, as views made once (the admissibility check's operands)
        self._xy1_static = self._xy1[:, : self._k_static * n_a]
        self._neg_norm2_static = self._neg_norm2[: self._k_static * n_a]
        # every action's rollout point at the end of the ttc_min_s window (escape's operands)
        k_escape = max(self._k_static, 1)
        self._xy1_escape = self._xy1[:, (k_escape - 1) * n_a: k_escape * n_a]
        self._neg_norm2_escape = self._neg_norm2[(k_escape - 1) * n_a: k_escape * n_a]
        self._xy1_late = self._xy1[:, self._k_static * n_a:]  # the steps after them (the fallback's ranking)
        self._neg_norm2_late = self._neg_norm2[self._k_static * n_a:]
        self._static_first: tuple[np.ndarray, np.ndarray] | None = None
        self._static_vals = np.empty(n_t * n_a)
        self._violations = np.ones((n_t + 1, n_a), bool)  # steps_clear's buffer: rows 0..T-1 written per call
        # the same for the first k_static steps alone (_steps_clear_early): rows 0..k_static-1 written per call;
        # the admissibility check writes its static violations into the first, flat (_viol_first_flat)
        self._viol_first = np.ones((self._k_static + 1, n_a), bool)
        self._viol_first_rows = self._viol_first[: self._k_static]
        self._viol_first_flat = self._viol_first_rows.reshape(-1)
        self._violations_early = np.ones((self._k_static + 1, n_a), bool)
        self._violations_early_rows = self._violations_early[: self._k_static]
        self._t_static = float(self.t[self._k_static - 1]) if self._k_static else 0.0
        self._reach_static = p.margin_m + p.robot_radius_m  # a static point's violation distance (centre)
        self._reach_static2 = np.array(self._reach_static * self._reach_static)  # 0-d: see _reach_0d
        # passive rollouts (moving_rule): the first step as in the hold rollout, then speed and yaw rate fall to
        # zero at the acceleration limits: |vw_k| = max(|vw_0| - limit (t_k - t_0), 0)
        self._brake_drop = np.stack([p.accel_max_mps2 * (self._tcol - self.dt),
                                     p.alpha_max_radps2 * (self._tcol - self.dt)])  # (2, T, 1)
        self._drives = self.actions[:, 0] != 0.0
        self._drives_list: list[bool] = self._drives.tolist()
        self.reach = p.robot_radius_m + p.margin_m + float(np.abs(self.actions[:, 0]).max()) * p.horizon_s + 0.05
        self.track_range = self.reach + p.max_speed_mps * p.horizon_s
        # the same constants as 0-d float64 arrays, for the per-cycle comparisons with float64 arrays: numpy takes
        # an array operand ~0.15 us faster than a Python float (no scalar conversion), the result is the same
        self._reach_0d = np.array(self.reach)
        self._track_range_0d = np.array(self.track_range)
        self._max_width_0d = np.array(p.max_width_m)
        self._jump_m_0d = np.array(p.segment_jump_m)
        self._jump_rel_0d = np.array(0.05)
        self._min_sectors_0d = np.array(p.min_segment_sectors)
        self._no_return_0d = np.array(_NO_RETURN)
        self._radius_0d = np.array(p.robot_radius_m)
        self._radius_cm_0d = np.array(p.robot_radius_m + 0.01)
        self._horizon_0d = np.array(p.horizon_s)
        self._moving_margin_0d = np.array(p.moving_margin_scale * p.margin_m)
        # the discs' cull per step (admissible): kept while |c_s| - radius < (v t_s + robot radius + margin_m)
        # (1 + 1e-9) + 1e-9 at some step s, as v * _t_cull + _reach_moving_cull
        self._t_cull = self.t * (1 + 1e-9)
        self._reach_moving_cull = np.array((p.robot_radius_m + p.margin_m) * (1 + 1e-9) + 1e-9)
        self._disc_cull_v, self._disc_cull = math.nan, self._t_cull  # the last limits and their speed
        self._v_table_max = float(np.abs(self.actions[:, 0]).max())
        self._moving_margin = p.moving_margin_scale * p.margin_m  # the margin kept to tracked people
        if p.moving_rule != "hold" and self.dt + self._v_table_max / p.accel_max_mps2 > p.horizon_s + 1e-9:
            # the passive check must see the brake end inside the horizon, or a robot still moving at its end
            # would pass for one that stopped
            raise ValueError(f"shield.moving_rule = {p.moving_rule!r} needs horizon_s >= one step + a stop from "
                             f"the table's top speed: {self.dt + self._v_table_max / p.accel_max_mps2:.3g} s")
        self.in_place = np.nonzero(self.actions[:, 0] == 0.0)[0]
        # the stop check (static_rule "hold_or_stop"): from an action's first rollout step, v falls to zero and
        # omega goes to an in-place turn's at the limits, for every (action, in-place turn) pair at c * B + b
        self._turn_w = self.actions[self.in_place, 1]
        n_b = len(self._turn_w)
        self._stop_check = p.static_rule == "hold_or_stop" and n_b > 0
        # laid out (2, T, A, B): the targets (v 0, omega the turn's) and the limits since the first step, in full
        self._stop_target = np.zeros((2, n_t, n_a, n_b))
        self._stop_target[1] = self._turn_w
        t_since = self.t - self.t[0]  # (T,): 0 at the first step, which is the action's own
        self._stop_limit = np.empty((2, n_t, n_a, n_b))
        self._stop_limit[0] = (p.accel_max_mps2 * t_since)[:, None, None]
        self._stop_limit[1] = (p.alpha_max_radps2 * t_since)[:, None, None]
        self._stop_neg_limit = -self._stop_limit
        self._stop_buf = np.empty((2, n_t, n_a, n_b))
        self._stop_cs = np.empty((2, n_t, n_a * n_b))
        self._stop_x1 = np.ones((3, n_t, n_a, n_b))  # rows 0, 1 written per velocity, row 2 stays 1
        self._stop_xy = self._stop_x1[:2].reshape(2, n_t, n_a * n_b)  # the same memory
        self._stop_neg_flat = np.empty(n_t * n_a * n_b)
        self._stop_neg = self._stop_neg_flat.reshape(n_t, n_a, n_b)
        self._stop_at_rest = np.zeros((n_a, n_b), bool)
        self._stop_cull = math.inf
        self._stop_vw: tuple[float, float] | None = None  # the velocity the stop buffers hold
        self._stop_floor = p.robot_radius_m + p.stop_floor_m
        self._action_list = [(float(v), float(w)) for v, w in self.actions]
        self._geom: dict[tuple[int, float, float], _ScanLayout] = {}
        self._none_c, self._none_r = np.zeros(0, complex), np.zeros(0)
        self._rows = np.arange(64)  # row indices for _nearest's table (grown when a scan has more candidates)
        self._no_rows = np.zeros((0, 3))
        self._n_actions = n_a
        self._all_ok = np.ones(n_a, bool)  # copied, never handed out
        self._static_ok = self._all_ok  # the last cycle's actions admissible against the static points
        # the last cycle's static sectors within reach (None: none that can violate), their point rows, the
        # squared violation distance and the moving discs' (T, A) violations: the on-demand fallback ranking
        self._last_near: np.ndarray | None = None
        self._last_mviol: np.ndarray | None = None
        self._steps_clear: np.ndarray | None = np.full(n_a, n_t, dtype=np.int64)
        self._min_clearance: np.ndarray | None = np.full(n_a, np.inf)
        self._static_min_clearance = np.full(n_a, np.inf)  # the same to the static points alone
        self._last_rf = np.zeros(0)
        self._last_geom: _ScanLayout | None = None
        # the last cycle's tracked discs before the cull (centre, velocity, radius, gap) and its measured v: the
        # max_clearance ranking (min_clearance) takes them as culled over the whole horizon, as it always did
        self._last_movers: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float] | None = None
        # the last cycle's tracked movers' segments (indices, every segment's first sector and sector count) and,
        # once built, their (sectors,) mask (_mover_mask)
        self._mover_segments: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._mover_mask_cache: np.ndarray | None = None
        self._v0w0 = (0.0, 0.0)  # the last cycle's measured (v, omega)
        # the (v, omega) the rollout buffers (and the complex copy _traj) hold, None: not computed. The rollouts
        # depend on nothing else, so a cycle whose measured velocity equals the last computed one's (a robot at
        # rest, the simulators holding an action at its target speed) reuses them. -0.0 == 0.0 here, and both
        # give the same rollouts bit for bit (x + -0.0 = x, 0 - -0.0 = 0).
        self._rollout_vw: tuple[float, float] | None = None
        self._traj_vw: tuple[float, float] | None = None
        self._rf_min = math.inf  # the last cycle's nearest sector range
        self._hidden: tuple[np.ndarray, np.ndarray] | None = None  # the cycle's _hidden_points
        self.reset()

    def reset(self) -> None:
        self._prev_c: list[complex] = []  # previous cycle's candidate centroids, odometry frame (x + iy)
        self._prev_ca = self._none_c  # the same as an array (the vectorised nearest-centroid search)
        self._prev_v: list[complex] = []  # their velocities
        self._prev_k: list[int] = []  # their cycles in a row above min_speed_mps
        self._prev_t = 0.0
        self._turn = 0.0  # sign of the in-place turn held while nothing but turning in place is allowed

    # --- scan geometry ---------------------------------------------------------------------------------
    def _geometry(self, n: int, angle_min: float, inc: float) -> _ScanLayout:
        """Pooling factor, sector directions and buffers for a scan layout (cached)."""
        key = (n, float(angle_min), float(inc))
        g = self._geom.get(key)
        if g is None:
            # checked once per layout (only a valid one is cached): a nan angle puts every point nowhere (never
            # near, free space) and a zero increment puts them all in one direction
            if not (math.isfinite(key[1]) and math.isfinite(key[2])) or key[2] == 0.0:
                raise ValueError(f"shield: scan angles unusable (angle_min {key[1]}, angle_increment {key[2]})")
            g = _ScanLayout(n, self.p.bins, angle_min, inc)
            self._geom[key] = g
            if len(self._geom) > 8:
                self._geom.pop(next(iter(self._geom)))
        return g

    # --- moving obstacles ------------------------------------------------------------------------------
    def _moving(self, g: _ScanLayout, rf: np.ndarray, z: np.ndarray, pose: tuple[float, float, float],
                t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Moving segments as discs in the robot frame: centre (K,) complex, velocity (K,) complex, radius
        (K,). Their segments are kept for :meth:`_mover_mask` (the sectors that belong to them), which only
        escape and the non-default ``moving_points_static`` / ``moving_margin_scale`` read.

        Points are complex numbers x + iy: one array operation instead of two per step."""
        p = self.p
        n = rf.size
        brk = g.breaks  # (n + 1,): brk[0] and brk[n] stay True, so its nonzeros are the starts and then n
        if rf is g.rf:  # the cycle's buffer: its views are made
            jump = np.subtract(g.rf_next, g.rf_prev, out=g.jump)
            tol = np.multiply(g.rf_next, self._jump_rel_0d, out=g.tol)
        else:
            jump = rf[1:] - rf[:-1]
            tol = rf[1:] * 0.05
        np.abs(jump, out=jump)
        tol += self._jump_m_0d
        np.greater(jump, tol, out=g.inner_breaks)
        bounds = brk.nonzero()[0]
        starts = bounds[:-1]
        counts = bounds[1:] - starts
        cz = np.add.reduceat(z, starts)
        cz /= counts
        width = np.abs(z[bounds[1:] - 1] - z[starts])
        # a single sector is no person: a wall seen at a grazing angle breaks into one-sector segments (the
        # range jump between neighbouring sectors exceeds the tolerance), and their centroids slide along the
        # wall as the robot moves, which looked like motion (docs/shield.md, "Walls taken for people")
        keep = (width < self._max_width_0d) & (np.abs(cz) < self._track_range_0d) & (counts >= self._min_sectors_0d)
        if p.foreground_only:
            # a person stands in front of what is behind them: both neighbouring sectors lie farther. A wall
            # seen at a grazing angle is cut into a chain of pieces whose ranges climb steadily (one neighbour
            # nearer, one farther); while the robot turns in place their centroids slide along the wall, which
            # looked like people walking into the robot. The scan is a full circle: the neighbours wrap around.
            ends = bounds[1:] - 1
            keep &= (rf[starts - 1] > rf[starts]) & (rf[(ends + 1) % n] > rf[ends])
        cand = keep.nonzero()[0]
        if len(cand) > MAX_TRACKED_SEGMENTS:  # a scan of many small segments: the nearest ones (bounded work)
            cand = cand[np.sort(np.argpartition(np.abs(cz[cand]), MAX_TRACKED_SEGMENTS - 1)[:MAX_TRACKED_SEGMENTS])]
        kz = cz[cand]
        rot = complex(math.cos(pose[2]), math.sin(pose[2]))
        cur_a = kz * rot + complex(pose[0], pose[1])  # centroids in the odometry frame
        cur = cur_a.tolist()
        prev, dt = self._prev_c, t - self._prev_t
        if not prev or not cur or not 1e-3 < dt <= TRACK_MAX_AGE_S:  # nothing recent to match (or a nan t): new tracks
            self._prev_c, self._prev_ca, self._prev_v, self._prev_t = cur, cur_a, [0j] * len(cur), t
            self._prev_k = [0] * len(cur)
            return self._none_c, self._none_c, self._none_r
        # a handful of candidates (2-6 in most of the benchmark's cycles): plain Python beats ~25 numpy calls;
        # the nearest previous centroid of each is a Python search over the pairs, or one numpy pass when there
        # are many pairs (a crowd: 10 x 10 take ~18 us in Python, ~7 us so)
        nearest = self._nearest(cur_a, prev) if len(cur) * len(prev) >= _MATCH_PAIRS_NUMPY else None
        a = p.velocity_smoothing
        gain = (1 - a) / dt
        prev_v, prev_k, confirm = self._prev_v, self._prev_k, p.confirm_cycles
        gate, min_speed, max_speed = p.gate_m, p.min_speed_mps, p.max_speed_mps
        vel: list[complex] = []
        streak: list[int] = []
        moving: list[int] = []
        for i, c in enumerate(cur):
            if nearest is None:
                dist = [abs(c - b) for b in prev]
                j = dist.index(min(dist))  # nearest previous centroid (the first on a tie)
                dj = dist[j]
            else:
                j = nearest[i]
                dj = abs(c - prev[j])  # the Python value, as in the search above
            v = 0j
            k = 0
            if dj < gate:
                v = gain * (c - prev[j]) + a * prev_v[j]
                sp = abs(v)
                if sp >= min_speed:
                    v = v * min(max_speed / max(sp, 1e-9), 1.0)  # capped
                    # moving only after confirm_cycles cycles in a row above min_speed_mps: one centroid jump
                    # (a segment that split or merged differently, sectors that rotated with the robot turning
                    # in place) is no person
                    k = prev_k[j] + 1
                    if v and k >= confirm:
                        moving.append(i)
                else:
                    v = 0j  # too slow to tell from noise
            vel.append(v)
            streak.append(k)
        self._prev_c, self._prev_ca, self._prev_v, self._prev_t, self._prev_k = cur, cur_a, vel, t, streak
        if not moving:
            return self._none_c, self._none_c, self._none_r
        if len(moving) == len(cur):  # every candidate moves (a crowd, often): no gathers
            seg, mz, mvel = cand, kz, np.array(vel)
        else:
            mv = np.array(moving)
            seg, mz, mvel = cand[mv], kz[mv], np.array([vel[i] for i in moving])
        self._mover_segments = (seg, starts, counts)
        mvel /= rot  # back to the robot frame
        return mz, mvel, 0.5 * width[seg] + 0.05

    def _nearest(self, cur_a: np.ndarray, prev: list[complex]) -> list[int] | None:
        """Each centroid's nearest previous centroid (index), the same as the Python search, from one (C, P)
        table of distances; None (search in Python) where two previous centroids are within 1e-9 of the
        nearest's distance: numpy's complex abs need not round like Python's, so a near tie is left to it."""
        dist = np.abs(cur_a[:, None] - self._prev_ca)
        j = dist.argmin(axis=1)  # the first on a tie, as list.index(min)
        rows = self._rows
        if len(rows) < len(j):
            rows = self._rows = np.arange(2 * len(j))
        best = dist[rows[: len(j)], j]
        best *= 1 + 1e-9
        best += 1e-12
        if np.count_nonzero(dist <= best[:, None]) != len(best):  # a near tie (or a nan): the Python search
            return None
        nearest: list[int] = j.tolist()
        return nearest

    def _mover_mask(self) -> np.ndarray | None:
        """(sectors,) the last cycle's sectors of tracked movers, None when there is none; built on demand."""
        if self._mover_mask_cache is None and self._mover_segments is not None:
            seg, _, counts = self._mover_segments
            flag = np.zeros(len(counts), bool)
            flag[seg] = True
            self._mover_mask_cache = np.repeat(flag, counts)
        return self._mover_mask_cache

    # --- the cycle -------------------------------------------------------------------------------------
    def _rollouts(self, v0: float, w0: float) -> None:
        """Every action's rollout points into self._xy1 / self._xy ((2, T, A) view) and -|X|^2 into _neg_norm2."""
        vw0 = self._vw0
        self._vw0_v.fill(v0)
        self._vw0_w.fill(w0)
        vw = np.subtract(self._target, vw0, out=self._vw_flat)
        np.maximum(vw, self._neg_limit, out=vw)
        np.minimum(vw, self._limit, out=vw)
        np.add(vw, vw0, out=vw)
        self._positions(self._v_steps, self._w_steps, self._cos_sin, self._xy)
        np.multiply(self._xy1_xy, self._xy1_xy, out=self._xx)
        neg = np.add(self._xx_x, self._xx_y, out=self._neg_norm2)
        np.negative(neg, out=neg)

    def _positions(self, v: np.ndarray, w: np.ndarray, cs: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Unicycle positions (2, T, N) relative to the robot from per-step speeds ``v`` and yaw rates ``w``
        (T, N): midpoint headings and positions as prefix sums over the steps (matrix products); ``cs``
        (2, T, N) is the (cos, sin) buffer, ``out`` where the positions go (a new array if None)."""
        heading = self._heading_sum @ w
        np.cos(heading, out=cs[0])
        np.sin(heading, out=cs[1])
        np.multiply(cs, v, out=cs)
        return np.matmul(self._position_sum, cs, out=out)

    def admissible(self, ranges: np.ndarray, angle_min: float, angle_increment: float, v0: float, w0: float,
                   pose: tuple[float, float, float] = (0.0, 0.0, 0.0), t: float = 0.0) -> tuple[np.ndarray, int]:
        """(admissible mask (A,), number of moving obstacles). ranges: metres, +inf = no return, nan / -inf =
        invalid (left out of their sector, :meth:`_valid_ranges`), robot frame. Non-finite velocity, pose or
        angles, and ranges that are not one row of real numbers, raise a one-line ValueError."""
        p = self.p
        r = raw = np.asarray(ranges)
        if r.ndim != 1 or not r.size or r.dtype.kind not in "fiub":
            raise ValueError(f"shield: ranges of shape {r.shape} and dtype {r.dtype}, need (beams,) real numbers")
        if not (math.isfinite(v0) and math.isfinite(w0) and math.isfinite(pose[0]) and math.isfinite(pose[1])
                and math.isfinite(pose[2])):  # a nan velocity makes every rollout nan: nothing would violate
            raise ValueError(f"shield: non-finite measured velocity ({v0}, {w0}) or pose {tuple(pose)}")
        g = self._geometry(r.size, angle_min, angle_increment)
        k = g.pool
        if k == 4:  # the shipped LiDAR (720 beams into 180 sectors): the tree below, written out
            r = np.minimum(np.minimum(r[0::4], r[1::4]), np.minimum(r[2::4], r[3::4]))
        elif k > 1:  # min-pool k neighbouring beams: a pairwise tree of strided minima (no reshape().min(axis=1))
            views = [r[j::k] for j in range(k)]
            while len(views) > 1:
                odd = views[-1:] if len(views) % 2 else []
                views = [np.minimum(views[j], views[j + 1]) for j in range(0, len(views) - 1, 2)] + odd
            r = views[0]
        # +inf (no return) -> far but finite (no inf * 0 = nan below); float64 whatever the scan's dtype; into the
        # layout's buffer, whose views (neighbour differences, the point rows) are made once
        rf = np.minimum(r, self._no_return_0d, out=g.rf, dtype=np.float64)
        # the nearest sector decides, without a pass over the sectors each, whether anything is near, whether a
        # point is inside its reach (below), whether escape can apply, and the cull
        rf_min = float(np.minimum.reduce(rf))
        if not rf_min > -math.inf or (k > 1 and 0.0 <= rf_min <= 0.01):  # a nan or -inf beam, or one at 0-1 cm
            rf = self._valid_ranges(raw, g)
            rf_min = float(np.minimum.reduce(rf))
        self._rf_min = rf_min
        # what a rollout can reach: self.reach, from the table's top speed (+ 5 cm); a measured speed e above it
        # decays at the acceleration limit (|v_k| <= max(|v0| - a t_k, top speed)), which adds at most
        # e^2 / 2a (e H - a H^2 / 2 if it lasts the horizon): beyond the 5 cm (e > 0.32 m/s at 1 m/s^2) the
        # points that far are kept too, or the cull would drop points a rollout drives into
        reach, reach_0d = self.reach, self._reach_0d
        excess = abs(v0) - self._v_table_max
        if excess > 0.0:
            a_h = p.accel_max_mps2 * p.horizon_s
            extra = excess * excess / (2 * p.accel_max_mps2) if excess <= a_h else (excess - 0.5 * a_h) * p.horizon_s
            if extra > 0.05:
                reach = (self.reach - 0.05 + extra) * (1 + 1e-9) + 1e-9
                reach_0d = np.array(reach)
        near = rf < reach_0d
        n_moving = 0
        mz = mvel = mrad = self._none_c
        self._mover_segments = self._mover_mask_cache = None
        mover_mask = None
        near_is_reach = True  # near is exactly rf < reach (a tracked segment's points were not taken out)
        if p.track_moving:
            mz, mvel, mrad = self._moving(g, rf, np.multiply(rf, g.direction, out=g.z), pose, t)
            n_moving = len(mz)
            if n_moving and (not p.moving_points_static or self._moving_margin < p.margin_m):
                mover_mask = self._mover_mask()  # not None: there are movers
            if mover_mask is not None and not p.moving_points_static:
                near &= ~mover_mask  # the old rule: a tracked segment's points only as its predicted disc
                near_is_reach = False
        # the rollouts are computed when something is near enough to need them (often nothing is)
        self._v0w0 = (v0, w0)
        ok = self._all_ok  # (shared, never written: replaced by a new array where anything is ruled out)
        reach_s = self._reach_static
        any_near = rf_min < reach if near_is_reach else bool(near.any())
        if any_near:
            # (3, sectors): [-2 px, -2 py, |p|^2 - reach_i^2] of every sector's point, a column each (three
            # contiguous rows to write; the check gathers its points' columns into the (P, 3) rows it multiplies)
            np.multiply(rf, g.neg2_unit_t, out=g.cols_xy)
            # a static violation is a centre distance below the point's own reach: the robot radius + the
            # margin, or, for a point already inside that, its present distance - 1 cm (it must not come
            # closer; moving away is allowed). Per point, so one point already too close (or an invalid beam
            # the loop turned into a point at range_min) does not relax the check against every other point.
            # Folded into the last column, compared squared: |x - p|^2 - reach_i^2 < 0.
            last = np.multiply(rf, rf, out=g.cols_c)
            if mover_mask is not None and self._moving_margin < p.margin_m:  # tracked people's points: own margin
                reach_i = np.minimum(rf - 0.01, np.where(mover_mask, self._moving_margin + p.robot_radius_m,
                                                         reach_s))
                last -= np.where(reach_i > 0, reach_i * reach_i, -1.0)  # <= 0: no distance can be below it
            elif rf_min - 0.01 >= reach_s:  # no point inside reach_s + 1 cm (most cycles): every reach_i is reach_s
                last -= self._reach_static2
            else:
                reach_i = np.minimum(rf - 0.01, reach_s)
                if rf_min - 0.01 > 0:  # every reach_i > 0 (rf_i - 0.01 >= rf_min - 0.01): no where() needed
                    reach_i *= reach_i
                    last -= reach_i
                else:
                    last -= np.where(reach_i > 0, reach_i * reach_i, -1.0)
        ks = self._k_static
        stop_pending: np.ndarray | None = None  # the static mask, when the stop check runs after the discs'
        self._static_ok = ok  # the actions admissible against the static points (fallback_walls_first)
        self._last_near = near if any_near else None
        self._static_first = None  # the check's per-step nearest values, when it ran on points
        # a pooled sector whose minimum lies inside the footprint (an invalid beam the runtime puts at range_min,
        # a point the robot already overlaps) does not hide the sector's beams outside it: the nearest of those is
        # checked too (the hold check and the stop check; rare: the nearest sector decides whether to look)
        self._hidden = self._hidden_points(raw, g, rf, reach) if k > 1 and rf_min < p.robot_radius_m else None
        if any_near and ks:
            # for the admissibility check only points the first ks steps can come close to matter: the robot
            # travels at most max(|v0|, table max) * t there, so farther points cannot violate (exact cull)
            cull = (max(abs(v0), self._v_table_max) * self._t_static + reach_s) * (1 + 1e-9) + 1e-9
            if cull >= reach:
                pts = g.rows(near)
            elif rf_min >= cull:  # nothing that close
                pts = self._no_rows
            else:  # rf < cull < reach is inside near unless movers' points were taken out of it
                pts = g.rows(rf < cull if near_is_reach else near & (rf < cull))
            hidden = None if self._hidden is None else self._hidden[0]
            if len(pts) or hidden is not None:
                self._ensure_rollouts()
                if len(pts):
                    d2 = np.minimum.reduce(pts @ self._xy1_static, axis=0)  # |X - p|^2 - reach^2 - |X|^2, nearest
                    viol_first = np.less(d2, self._neg_norm2_static, out=self._viol_first_flat)
                    ok = np.logical_or.reduce(self._viol_first_rows, axis=0)
                    np.logical_not(ok, out=ok)
                    self._static_first = (d2, viol_first)  # (the fallback's ranking: the sectors' points)
                else:
                    ok = self._all_ok.copy()
                    self._viol_first_flat.fill(False)
                if hidden is not None:
                    hidden_viol = np.less(np.minimum.reduce(hidden @ self._xy1_static, axis=0), self._neg_norm2_static)
                    ok &= ~np.logical_or.reduce(hidden_viol.reshape(ks, self._n_actions), axis=0)
                self._static_ok = ok
                if self._stop_check and not ok.all():
                    if p.moving_rule == "hold":  # after the discs: only the actions they leave need the stop
                        stop_pending = ok
                    else:  # the passive rules look at which actions are statically admissible
                        self._stop_admissible(ok, ~(ok | self._viol_first_rows[0]), rf, near, g)
        mviol = None
        self._last_movers = None
        if n_moving:
            gap = np.abs(mz) - mrad  # (K,) each disc's centre distance minus its radius, now
            # constant-velocity discs along the horizon
            mpos = mvel[:, None] * self.t
            mpos += mz[:, None]  # (K, T)
            self._last_movers = (mz, mvel, mrad, gap, v0)
            # an exact cull per step: at step s every rollout point lies within max(|v0|, table max) t_s of the
            # robot, so a disc farther than that plus its radius, the robot's and margin_m (the largest threshold)
            # at every step cannot violate: it is left out (in the benchmark's dynamic world half of those a
            # whole-horizon bound keeps)
            v_max = max(abs(v0), self._v_table_max)
            if v_max != self._disc_cull_v:  # (the table's top speed in most cycles: kept)
                limit = np.multiply(self._t_cull, v_max)
                limit += self._reach_moving_cull
                self._disc_cull_v, self._disc_cull = v_max, limit
            limit = self._disc_cull  # (T,)
            centre = np.abs(mpos)
            centre -= mrad[:, None]
            keep = np.logical_or.reduce(centre < limit, axis=1)
            n_keep = int(np.count_nonzero(keep))
            if n_keep:
                self._ensure_rollouts()
                # each disc's own threshold: the margin, or its present clearance - 1 cm when already closer
                thr_k = gap - self._radius_cm_0d
                np.minimum(thr_k, self._moving_margin_0d, out=thr_k)
                reach_k = mrad + self._radius_0d + thr_k
                if n_keep < len(keep):
                    mpos, reach_k = mpos[keep], reach_k[keep]
                # laid out (K, T, A): the minimum over the discs is then an elementwise minimum of K (T, A)
                # planes, not a reduction along a short last axis
                dm = np.abs(self._trajectory() - mpos[:, :, None])
                # people keep coming after the robot stops: they are checked over the longer ttc_moving_min_s.
                # |X - c| - reach < 0 as |X - c| < reach (the same test, one call less); a distance is nan only
                # where the rollout point is, for every disc alike, so "some disc" equals "the nearest disc"
                mviol = np.logical_or.reduce(dm < reach_k[:, None, None], axis=0)
                if p.moving_rule == "hold":
                    if self._k_moving:  # ok & ~(a violation within ttc_moving_min_s), as ok > it (one call)
                        ok = np.greater(ok, np.logical_or.reduce(mviol[: self._k_moving], axis=0))
                else:
                    hold_ok = (~np.logical_or.reduce(mviol[: self._k_moving], axis=0) if self._k_moving
                               else self._all_ok)
                    passive = p.moving_rule == "passive" or not np.count_nonzero(ok & hold_ok & self._drives)
                    ok = ok & (self._passive_ok(mpos, reach_k) if passive else hold_ok)
        if stop_pending is not None:
            # the stop's first step is the hold rollout's, and the stop's reach is never below the hold check's:
            # an action whose hold rollout violates at the first step cannot be admitted (in a cycle that falls
            # back, usually none is left)
            cand = ~(stop_pending | self._viol_first_rows[0])
            if mviol is not None and self._k_moving:
                cand &= ~np.logical_or.reduce(mviol[: self._k_moving], axis=0)
            if cand.any():
                self._stop_admissible(ok, cand, rf, near, g)
        self._last_mviol = mviol
        self._last_rf, self._last_geom = rf, g
        self._steps_clear = None
        self._min_clearance = None
        return (ok.copy() if ok is self._all_ok else ok), n_moving

    def _valid_ranges(self, raw: np.ndarray, g: _ScanLayout) -> np.ndarray:
        """The pooled ranges of a scan with nan or -inf beams or, pooled, beams at 0-1 cm, into the layout's buffer.

        A nan or -inf beam is left out of its sector's minimum (a plain minimum made the whole sector nan, which no
        test takes for a point: the sector's other beams were lost; inf * 0 made nan points); so is a beam at
        0-1 cm while its sector has another: the check grants every point 1 cm (reach_i = range - 0.01), so such a
        point restricts nothing, and as the sector's minimum it hid a wall in the same sector (an invalid beam the
        runtime puts at range_min = 0). A sector with no beam left reads as the smallest of those, or range 0 (an
        obstacle at the sensor, as policy_ranges makes an invalid beam; -inf: closer than the sensor measures,
        REP 117). A finite negative range stays what it always was here: the point at |r| on the opposite side
        (a ray parameter t < 0, as a caster gives one from inside an obstacle)."""
        beams = np.asarray(raw, dtype=np.float64)
        x: np.ndarray = np.where(beams > -np.inf, beams, np.nan)
        if g.pool > 1:
            blocks = x.reshape(-1, g.pool)
            pooled = np.fmin.reduce(np.where((blocks >= 0.0) & (blocks <= 0.01), np.nan, blocks), axis=1)
            smallest: np.ndarray = np.fmin.reduce(blocks, axis=1)
            x = np.where(np.isnan(pooled), smallest, pooled)
        np.nan_to_num(x, copy=False, nan=0.0)
        rf: np.ndarray = np.minimum(x, self._no_return_0d, out=g.rf)
        return rf

    def _hidden_points(self, raw: np.ndarray, g: _ScanLayout, rf: np.ndarray, reach: float
                       ) -> tuple[np.ndarray, np.ndarray] | None:
        """The hold and the stop check's point rows, (P, 3) each, of the beams a pooled sector's minimum hides: in
        each sector whose minimum is inside the footprint (< robot_radius_m), its nearest beam outside it, within
        ``reach``, at the beam's own angle. None when there is none (rows beyond a check's cull cannot violate
        there: they are not culled). A point inside the footprint only forbids
        coming closer to itself; as its sector's minimum it hid the rest of the sector, and an admitted action
        drove into a thin object beside an invalid beam (the runtime's range_min point)."""
        inside = np.flatnonzero(rf < self._radius_0d)
        beams = np.asarray(raw).reshape(-1, g.pool).take(inside, axis=0)  # (S, pool)
        outer = np.where(beams >= self._radius_0d, beams, np.inf)  # (a nan beam compares False: not outside)
        beam = inside * g.pool + outer.argmin(axis=1)  # each sector's nearest beam outside (any, if none is)
        r = np.asarray(raw).take(beam).astype(np.float64)
        keep = (r >= self._radius_0d) & (r < reach)
        if not keep.any():
            return None
        r, beam = r[keep], beam[keep]
        unit = g.beam_unit()
        rows = np.empty((len(r), 3))
        np.multiply(unit[0].take(beam), r, out=rows[:, 0])  # -2 x, -2 y, as the sectors' rows
        np.multiply(unit[1].take(beam), r, out=rows[:, 1])
        r2 = r * r
        reach_i = np.minimum(r - 0.01, self._reach_static)  # > 0: r >= robot_radius_m >= 0.01
        rows[:, 2] = r2 - reach_i * reach_i
        stop_rows = rows.copy()  # the stop check's reach (as _stop_admissible's for the sectors' points)
        reach_i = self._stop_reach(r)
        stop_rows[:, 2] = r2 - reach_i * reach_i
        return rows, stop_rows

    def _stop_admissible(self, ok: np.ndarray, cand: np.ndarray, rf: np.ndarray, near: np.ndarray,
                         g: _ScanLayout) -> None:
        """static_rule "hold_or_stop": set ``ok`` (written in place) for the actions of ``cand`` (ones the static
        check rejected) after which the robot can still stop. Each such action is taken for its first rollout step;
        then v falls to zero and omega goes to one of the table's in-place turns, at the acceleration limits,
        to the horizon's end, where it must be at rest (a stop from the shipped table's top speed takes 0.8 s of
        the 1 s after the first 0.1 s). The robot is a disc, so once stopped it may turn in place for ever; and
        that turn is an entry of the table, whose own hold rollout the next cycle is the rest of this one: an
        action admitted here leaves the next cycle an admissible action unless the scan changed. Against the
        static points within reach, each keeps its per-point reach of the hold check (margin_m, or 1 cm closer
        than now inside it) but never less than robot_radius_m + stop_floor_m, and a point already inside that
        may not come closer at all: the 1 cm, granted afresh every cycle, let a robot creep 2 mm a cycle into a
        maze wall (docs/shield.md), and a step from rest (5 mm) into a point inside the footprint (an invalid
        beam the loop puts at range_min). Tracked movers' points keep the hold check's reach (their motion is
        the discs' check)."""
        idx = np.flatnonzero(cand)
        self._ensure_rollouts()
        if self._stop_vw != self._rollout_vw:
            self._stop_rollouts()
            self._stop_vw = self._rollout_vw
        n_t, n_c, n_b = self.p.steps, len(idx), len(self._turn_w)
        x1 = self._stop_x1.take(idx, axis=2).reshape(3, -1)  # (3, T * C * B), step-major like the hold rollouts
        neg = self._stop_neg.take(idx, axis=1).reshape(-1)  # (take: a fifth of fancy indexing's cost here)
        # only points within the farthest stop point + reach_s can violate (a point's reach is at most reach_s)
        sel = np.flatnonzero(near & (rf < self._stop_cull))
        rows = self._no_rows
        if len(sel):
            rows = g.point_cols.take(sel, axis=1).T.copy()  # (P, 3), as g.rows
            r = rf.take(sel)
            reach = self._stop_reach(r)
            last = np.multiply(r, r)  # |p|^2 as the hold check's column has it
            last -= reach * reach
            movers = self._mover_mask()
            rows[:, 2] = last if movers is None else np.where(movers.take(sel), rows[:, 2], last)
        if self._hidden is not None:
            rows = np.concatenate([rows, self._hidden[1]])
        if len(rows):
            d2 = np.minimum.reduce(rows @ x1, axis=0)
            viol = np.less(d2, neg).reshape(n_t, n_c, n_b)
            stops = np.logical_or.reduce(viol, axis=0)  # (C, B): this action, then this turn, violates
            np.logical_not(stops, out=stops)
            stops &= self._stop_at_rest[idx]
        else:  # nothing within the stops' reach
            stops = self._stop_at_rest[idx]
        ok[idx[np.logical_or.reduce(stops, axis=1)]] = True

    def _stop_reach(self, r: np.ndarray) -> np.ndarray:
        """The stop check's per-point violation distance (centre) for points at ranges ``r``: the hold check's
        (margin_m, or 1 cm closer than now) but never below robot_radius_m + stop_floor_m, and for a point already
        inside that, its present range (it may not come closer at all)."""
        reach: np.ndarray = np.minimum(np.maximum(r - 0.01, np.minimum(r - 1e-6, self._stop_floor)),
                                       self._reach_static)
        return reach

    def _stop_rollouts(self) -> None:
        """The stop check's rollouts of every (action, in-place turn) pair from the buffers' measured velocity:
        points [x, y, 1] into _stop_x1 (3, T, A, B), -|X|^2 into _stop_neg (T, A, B), whether the stop is at
        rest at the horizon's end (A, B), and the cull distance (the farthest point + reach_s)."""
        vw1 = self._vw[:, :1, :, None]  # (2, 1, A, 1): the hold rollout's first step
        vw = np.subtract(self._stop_target, vw1, out=self._stop_buf)  # (2, T, A, B)
        np.minimum(vw, self._stop_limit, out=vw)
        np.maximum(vw, self._stop_neg_limit, out=vw)
        vw += vw1
        n_t = self.p.steps
        self._positions(vw[0].reshape(n_t, -1), vw[1].reshape(n_t, -1), self._stop_cs, self._stop_xy)
        xx = np.multiply(self._stop_xy, self._stop_xy)
        neg = np.add(xx[0], xx[1], out=self._stop_neg_flat.reshape(n_t, -1))
        self._stop_cull = (math.sqrt(float(neg.max())) + self._reach_static) * (1 + 1e-9) + 1e-9
        np.negative(neg, out=neg)
        np.equal(vw[0, -1], 0.0, out=self._stop_at_rest)

    def _passive_ok(self, mpos: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """(A,) the actions that keep clear of the moving discs (predicted centres ``mpos`` (K, T), violation
        distance ``reach`` (K,)) while the robot still moves, when taken for one step and then braked at the
        limits.
        A disc that reaches the robot after it stands still does not count: the robot cannot be at fault there,
        and a person who sees it goes round (passive safety; moving_rule "passive")."""
        vw1 = self._vw[:, :1, :]  # (2, 1, A): the first step, as in the hold rollout
        vwb = np.abs(vw1) - self._brake_drop  # (2, T, A)
        np.maximum(vwb, 0.0, out=vwb)
        vwb *= np.sign(vw1)
        xy = self._positions(vwb[0], vwb[1], np.empty_like(vwb))  # (2, T, A)
        dm = np.abs((xy[0] + 1j * xy[1]) - mpos[:, :, None])
        dm -= reach[:, None, None]
        viol = np.minimum.reduce(dm, axis=0) < 0.0  # (T, A)
        viol &= vwb[0] != 0.0  # only while the robot moves in that step
        ok: np.ndarray = ~np.logical_or.reduce(viol, axis=0)
        ok &= vwb[0, -1] == 0.0  # and it must have stopped by the end of the horizon (a measured speed above
        # the table's can still be braking there)
        return ok

    @property
    def steps_clear(self) -> np.ndarray:
        """Steps each action's rollout of the last cycle stays clear of static points and moving discs (the
        horizon's step count if it never violates): the least-bad fallback's ranking. Computed on demand (only
        the fallback needs the whole horizon against every point within reach)."""
        if self._steps_clear is None:
            self._steps_clear = self._compute_steps_clear()
        return self._steps_clear

    @property
    def min_clearance(self) -> np.ndarray:
        """(A,) each action's smallest surface clearance (m) along its rollout of the last cycle, over the whole
        horizon, to the static points within reach and to the moving discs: the ``max_clearance`` fallback's
        ranking. Exact below ``margin_m`` + 5 cm (farther points cannot come closer than that); ``inf`` when
        nothing is within reach. Computed on demand (only the fallback needs it)."""
        if self._min_clearance is None:
            self._min_clearance = self._compute_min_clearance()
        return self._min_clearance

    @property
    def static_min_clearance(self) -> np.ndarray:
        """(A,) :attr:`min_clearance` to the static points alone (the fallbacks' tie-breaks; when no static point
        is within reach, the same array as min_clearance). Computed on demand, with it."""
        if self._min_clearance is None:
            self._min_clearance = self._compute_min_clearance()
        return self._static_min_clearance

    def _compute_min_clearance(self) -> np.ndarray:
        p = self.p
        n_a, n_t = len(self.actions), p.steps
        clear = np.full(n_a, np.inf)
        self._static_min_clearance = clear
        g = self._last_geom
        if self._last_near is not None and g is not None:
            self._ensure_rollouts()
            rf = self._last_rf[self._last_near]
            rows = np.empty((len(rf), 3))
            np.multiply(rf[:, None], g.neg2_unit[self._last_near], out=rows[:, :2])
            np.multiply(rf, rf, out=rows[:, 2])
            d2 = np.minimum.reduce(rows @ self._xy1, axis=0)  # |X - p|^2 - |X|^2, nearest point per rollout point
            d2 -= self._neg_norm2
            np.maximum(d2, 0.0, out=d2)
            clear = np.sqrt(d2.reshape(n_t, n_a).min(axis=0)) - p.robot_radius_m
            self._static_min_clearance = clear.copy()
        discs = self._horizon_discs()
        if discs is not None:
            self._ensure_rollouts()
            mz, mvel, mrad = discs
            mpos = mvel[:, None] * self.t
            mpos += mz[:, None]
            dm = np.abs(self._trajectory() - mpos[:, :, None])
            dm -= (mrad + p.robot_radius_m)[:, None, None]
            np.minimum(clear, np.minimum.reduce(np.minimum.reduce(dm, axis=0), axis=0), out=clear)
        return clear

    def _static_clearance_of(self, idx: np.ndarray) -> np.ndarray:
        """(len(idx),) :attr:`static_min_clearance` of the actions ``idx`` alone: the same points and the same
        arithmetic on those actions' rollout columns only (the least-bad tie-break reads no other)."""
        if self._min_clearance is not None:
            cached: np.ndarray = self._static_min_clearance[idx]
            return cached
        g = self._last_geom
        if self._last_near is None or g is None:
            return np.full(len(idx), np.inf)
        self._ensure_rollouts()
        n_t = self.p.steps
        x1 = self._xy1.reshape(3, n_t, self._n_actions).take(idx, axis=2).reshape(3, -1)
        neg = self._neg_norm2.reshape(n_t, self._n_actions).take(idx, axis=1).reshape(-1)
        rf = self._last_rf[self._last_near]
        rows = np.empty((len(rf), 3))
        np.multiply(rf[:, None], g.neg2_unit[self._last_near], out=rows[:, :2])
        np.multiply(rf, rf, out=rows[:, 2])
        d2 = np.minimum.reduce(rows @ x1, axis=0)
        d2 -= neg
        np.maximum(d2, 0.0, out=d2)
        clear: np.ndarray = np.sqrt(d2.reshape(n_t, len(idx)).min(axis=0)) - self.p.robot_radius_m
        return clear

    def _horizon_discs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The last cycle's discs that can come within margin_m over the horizon, by the whole-horizon bound: a
        disc that moves |vel| H while the robot moves at most max(|v0|, table max) H (None: none can). Looser
        than admissible()'s per-step cull; min_clearance keeps this set so that its values stay as they were."""
        if self._last_movers is None:
            return None
        p = self.p
        mz, mvel, mrad, gap, v0 = self._last_movers
        travel = max(abs(v0), self._v_table_max) * p.horizon_s
        keep = gap - np.abs(mvel) * self._horizon_0d < (travel + p.robot_radius_m + p.margin_m) * (1 + 1e-9) + 1e-9
        n_keep = int(np.count_nonzero(keep))
        if not n_keep:
            return None
        if n_keep < len(keep):
            mz, mvel, mrad = mz[keep], mvel[keep], mrad[keep]
        return mz, mvel, mrad

    def _ensure_rollouts(self) -> None:
        """The rollouts of the last cycle's measured (v, omega) in the buffers (computed unless they hold them)."""
        if self._rollout_vw != self._v0w0:
            self._rollouts(*self._v0w0)
            self._rollout_vw = self._v0w0

    def _trajectory(self) -> np.ndarray:
        """(T, A) complex: the rollout points as x + iy (the moving discs' operand), after _ensure_rollouts."""
        traj = self._traj
        if self._traj_vw != self._rollout_vw:
            traj.real = self._xy[0]
            traj.imag = self._xy[1]
            self._traj_vw = self._rollout_vw
        return traj

    def _compute_steps_clear(self) -> np.ndarray:
        n_a, n_t = self._n_actions, self.p.steps
        mviol = self._last_mviol
        if self._last_near is None and mviol is None:
            return np.full(n_a, n_t, dtype=np.int64)
        viol = self._violations  # (T + 1, A), the last row True: argmax is the first violation or T (none)
        if self._last_near is not None:
            early = self._steps_clear_early(mviol)
            if early is not None:
                return early
            self._ensure_rollouts()
            self._static_violations(viol[:n_t])
            if mviol is not None:
                viol[:n_t] |= mviol
        else:
            viol[:n_t] = mviol
        steps: np.ndarray = viol.argmax(axis=0)
        return steps

    def _steps_clear_early(self, mviol: np.ndarray | None) -> np.ndarray | None:
        """steps_clear when every action's rollout violates within the first k_static steps (the usual case of a
        cycle with nothing admissible): then the admissibility check's static violations and the discs' give
        it, without the product of the later steps against every point within reach. None otherwise, and where
        a static value of those steps is within STATIC_TIE of its threshold (_static_violations then computes
        the whole horizon as one product, and its first steps could differ from the check's in the last bit)."""
        ks = self._k_static
        if not 0 < ks < self.p.steps:
            return None
        early = self._violations_early  # (ks + 1, A), the last row True
        first = self._static_first
        if first is None:  # no point within the first steps' reach: only the discs can violate there
            if mviol is None:
                return None
            np.copyto(self._violations_early_rows, mviol[:ks])
        else:
            d2 = first[0]
            gap = np.subtract(d2, self._neg_norm2_static)
            if float(np.minimum.reduce(np.abs(gap, out=gap))) <= STATIC_TIE:
                return None
            if mviol is None:
                early = self._viol_first  # the check's violations, the same layout
            else:
                np.logical_or(self._viol_first_rows, mviol[:ks], out=self._violations_early_rows)
        steps: np.ndarray = early.argmax(axis=0)  # the first violation, or ks (none)
        if int(steps.max()) >= ks:  # an action clear over the first steps: the later ones decide its count
            return None
        return steps

    def _static_violations(self, out: np.ndarray) -> None:
        """Into ``out`` (T, A): the rollout points that violate a static point within reach (the admissibility
        check's test over the whole horizon), after a cycle with points near.

        The first k_static steps are the admissibility check's (a point it culled cannot violate there); only
        the later steps are computed, against every near point: a fifth of the product the whole horizon needs.
        Products of other shapes give the same values to within a few ulps, not always bit for bit (a BLAS
        picks its kernel by shape), so where a value is within STATIC_TIE of its threshold the whole horizon is
        computed as one product instead, as before the split: a rounding cannot flip a step."""
        n_a, n_t, ks = self._n_actions, self.p.steps, self._k_static
        assert self._last_near is not None
        assert self._last_geom is not None
        rows = self._last_geom.rows(self._last_near)
        if 0 < ks < n_t:
            vals = self._static_vals  # min_p (|X - p|^2 - reach_p^2) - |X|^2 per rollout point
            first = self._static_first
            if first is None:
                vals[: ks * n_a] = np.inf  # no point within the first steps' reach
            else:
                vals[: ks * n_a] = first[0]
            np.minimum.reduce(rows @ self._xy1_late, axis=0, out=vals[ks * n_a:])
            vals -= self._neg_norm2  # |X - p|^2 - reach_p^2 of the nearest point (a violation: < 0)
            if float(np.minimum.reduce(np.abs(vals))) > STATIC_TIE:
                np.less(vals.reshape(n_t, n_a), 0.0, out=out)
                return
        d2 = np.minimum.reduce(rows @ self._xy1, axis=0)
        np.less(d2.reshape(n_t, n_a), self._neg_norm2.reshape(n_t, n_a), out=out)

    def select(self, q: np.ndarray, ranges: np.ndarray, angle_min: float, angle_increment: float, v0: float,
               w0: float, pose: tuple[float, float, float] = (0.0, 0.0, 0.0), t: float = 0.0) -> ShieldDecision:
        """Best-Q admissible action for one robot; q (A,) the policy's Q-values."""
        if type(q) is not np.ndarray or q.dtype is not _FLOAT64 or q.ndim != 1:  # (a 1-D float64 array as is)
            q = np.asarray(q, dtype=np.float64).reshape(-1)
        if len(q) != self._n_actions:
            raise ValueError(f"shield: {len(q)} Q-values for a table of {self._n_actions} actions")
        ok, n_moving = self.admissible(ranges, angle_min, angle_increment, v0, w0, pose, t)
        best = int(q.argmax())
        n_ok = int(np.count_nonzero(ok))
        if n_ok:
            cand = self.escape(ok)
            if self._drives_list[best] and cand[best]:  # hold_turn would keep it (a candidate that drives) and
                if self.p.hold_turn:                     # only forget the held turn: done here, three calls less
                    self._turn = 0.0
                v, w = self._action_list[best]
                return ShieldDecision(best, v, w, False, False, n_ok, n_moving)
            cand = self.hold_turn(cand, q)
            if cand[best]:
                v, w = self._action_list[best]
                return ShieldDecision(best, v, w, False, False, n_ok, n_moving)
            i = int(np.where(cand, q, -np.inf).argmax())
            v, w = self._action_list[i]
            return ShieldDecision(i, v, w, i != best, False, n_ok, n_moving)
        cand = self.hold_turn(self.fallback_candidates(), q)
        i = int(np.where(cand, q, -np.inf).argmax()) if np.count_nonzero(cand) else -1
        if i < 0:  # brake_turn with no in-place entry in the table: brake, no turn
            return ShieldDecision(-1, 0.0, 0.0, True, True, 0, n_moving)
        v, w = self._action_list[i]
        return ShieldDecision(i, v, w, i != best, True, 0, n_moving)

    def fallback_candidates(self) -> np.ndarray:
        """(A,) the actions the fallback picks among (the best Q of them) after a cycle with none admissible:
        ``max_clearance``: those whose rollout keeps the largest smallest clearance (within
        :data:`CLEARANCE_TIE_M` of the best); ``least_bad``: those whose rollout stays clear longest;
        ``brake_turn``: the in-place entries (v = 0; none in the table: empty, the shield brakes with
        omega = 0). With ``fallback_ties = "clearance"`` least-bad keeps, of those, the ones whose static
        clearance over the horizon is largest up to ``margin_m``."""
        if self.p.fallback == "max_clearance":
            clear = self.min_clearance
            best_clear: np.ndarray = clear >= clear.max() - CLEARANCE_TIE_M
            # among the ties, the static points decide: a disc predicted to sweep through the robot whatever
            # it does makes every action tie, and the policy's Q must not then pick the one that closes in on
            # the wall beside it (repeated each such cycle, that walked the robot into walls)
            static = np.where(best_clear, self.static_min_clearance, -np.inf)
            keep: np.ndarray = static >= static.max() - CLEARANCE_TIE_M
            return keep
        if self.p.fallback == "least_bad":
            steps = self.steps_clear
            if self.p.fallback_walls_first:
                # people can still step aside, walls cannot: while some action keeps clear of the walls, the
                # longest clear is taken among those (fleeing a predicted person drove a robot into a maze wall
                # at 0.8 m/s, docs/shield.md "The fallback among walls")
                walls = self._walls_ok()
                if walls.any() and not walls.all():
                    steps = np.where(walls, steps, -1)
            longest: np.ndarray = steps == steps.max()
            if self.p.fallback_ties == "clearance":
                # every action violates, so the robot is closing in on something whatever it does; among the
                # ones that last longest, those that keep the walls farther (inside the margin; beyond it the
                # policy chooses) -- by Q alone the policy drove along or into the wall it was already at
                # (docs/shield.md, "The fallback's ties"). Only the tied actions' clearances are computed (one
                # action alone is no tie), and only to the static points: the rest is never read.
                tied = np.flatnonzero(longest)
                if len(tied) < 2:
                    return longest
                wall = np.full(self._n_actions, -np.inf)
                wall[tied] = np.minimum(self._static_clearance_of(tied), self.p.margin_m)
                farthest: np.ndarray = wall >= wall.max() - CLEARANCE_TIE_M
                return farthest
            return longest
        in_place: np.ndarray = self.actions[:, 0] == 0.0
        return in_place

    def _walls_ok(self) -> np.ndarray:
        """(A,) the actions the hold check admits against the last cycle's static points that are not tracked
        movers' (walls and whatever stands still); with no mover tracked, the static mask itself (then a cycle
        with nothing admissible has no action clear of the walls either)."""
        movers = self._mover_mask()
        if movers is None or self._last_near is None or self._last_geom is None or not self._k_static:
            return self._static_ok
        pts = self._last_geom.rows(self._last_near & ~movers)
        if not len(pts):
            return self._all_ok
        self._ensure_rollouts()
        d2 = np.minimum.reduce(pts @ self._xy1_static, axis=0)
        viol = np.less(d2, self._neg_norm2_static).reshape(self._k_static, self._n_actions)
        ok: np.ndarray = ~np.logical_or.reduce(viol, axis=0)
        return ok

    def escape(self, ok: np.ndarray) -> np.ndarray:
        """The admissible actions narrowed, while the robot is inside ``margin_m`` of a scan point outside its
        footprint (``escape``), to those that take it back out: clearance >= ``margin_m`` at the end of the
        ``ttc_min_s`` window, or, when none does, the ones that get farthest out. Admissibility alone only
        forbids coming closer to a point already inside the margin, so a policy that does not know the way out
        (it was rarely trained there) spun in place or sidled along a wall below the 0.1 m near-miss line
        for hundreds of cycles (docs/shield.md). Static points only; computed only inside the margin."""
        p = self.p
        near, g = self._last_near, self._last_geom
        # the nearest sector outside the margin (most cycles): no point to escape from (min over all sectors
        # <= min over those selected below)
        if not p.escape or near is None or g is None or self._rf_min - p.robot_radius_m >= p.margin_m \
                or not np.count_nonzero(ok):
            return ok
        # points inside the disc footprint are left out: no surface can be there without a collision, but the
        # runtime loop turns invalid beams into points at range_min, and escaping those would override the
        # policy every cycle (the admissibility check still keeps the robot from closing in on them)
        sel = near & (self._last_rf >= p.robot_radius_m)
        if self._mover_segments is not None:
            # people passing close are the discs' business: escaping their points made the robot dodge every
            # passer-by in a corridor flow (docs/shield.md). Their few segments as slices (no sector mask).
            seg, starts, counts = self._mover_segments
            for first, count in zip(starts[seg].tolist(), counts[seg].tolist(), strict=True):
                sel[first: first + count] = False
        rf = self._last_rf[sel]
        if not len(rf) or float(np.minimum.reduce(rf)) - p.robot_radius_m >= p.margin_m:
            return ok
        self._ensure_rollouts()
        rows = np.empty((len(rf), 3))
        np.multiply(rf[:, None], g.neg2_unit[sel], out=rows[:, :2])
        np.multiply(rf, rf, out=rows[:, 2])
        d2 = np.minimum.reduce(rows @ self._xy1_escape, axis=0)
        d2 -= self._neg_norm2_escape
        clear = np.maximum(d2, 0.0, out=d2)
        np.sqrt(clear, out=clear)
        clear -= p.robot_radius_m
        out: np.ndarray = ok & (clear >= p.margin_m)
        if np.count_nonzero(out):
            return out
        clear = np.where(ok, clear, -np.inf)
        farthest: np.ndarray = clear >= clear.max() - CLEARANCE_TIE_M
        return farthest

    def hold_turn(self, cand: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The candidates narrowed to the in-place turn direction held from the previous cycles, when nothing
        but turning in place is left (``hold_turn``). Next to a wall the shield can leave only the two
        in-place turns; the policy's Q-values of turning left and right (rarely taken, barely trained) then
        swap from one cycle to the next, the robot turns back and forth on the spot and never faces a free
        direction (the timeouts the shield caused in semi and corridor, docs/shield.md). Held: the direction
        the first such cycle's best Q chose, until a moving action is a candidate again or the episode
        resets."""
        if not self.p.hold_turn:
            return cand
        if np.count_nonzero(cand & self._drives) or not np.count_nonzero(cand):
            self._turn = 0.0
            return cand
        w = self.actions[:, 1]
        if self._turn == 0.0:
            self._turn = float(np.sign(w[int(np.where(cand, q, -np.inf).argmax())]))
            return cand
        held: np.ndarray = cand & (np.sign(w) == self._turn)
        return held if np.count_nonzero(held) else cand


class _ScanLayout:
    """What depends only on a scan's layout (beam count, first angle, increment): the min-pooling factor,
    each pooled sector's unit direction, and the per-cycle buffers of that size."""

    def __init__(self, n: int, bins: int, angle_min: float, inc: float):
        self.pool = n // bins if n >= bins and n % bins == 0 else 1
        self.n, self.angle_min, self.inc = n, angle_min, inc  # (the beams' own angles: beam_unit)
        self._beam_unit: np.ndarray | None = None
        k = self.pool
        m = n // k
        angle = angle_min + inc * (np.arange(m) * k + 0.5 * (k - 1))
        self.direction = np.exp(1j * angle)  # (m,) e^{i angle}
        self.neg2_unit = -2.0 * np.stack([self.direction.real, self.direction.imag], axis=1)  # (m, 2)
        self.neg2_unit_t = self.neg2_unit.T.copy()  # (2, m)
        self.point_cols = np.empty((3, m))  # the cycle's point rows, as columns
        self.breaks = np.ones(m + 1, bool)
        # per-cycle buffers and their views, made once (a view costs about as much as a small ufunc call)
        self.rf = np.empty(m)  # pooled ranges
        self.z = np.empty(m, complex)  # sector points x + iy
        self.rf_next, self.rf_prev = self.rf[1:], self.rf[:-1]
        self.jump = np.empty(m - 1)
        self.tol = np.empty(m - 1)
        self.inner_breaks = self.breaks[1:m]
        self.cols_xy = self.point_cols[:2]
        self.cols_c = self.point_cols[2]

    def beam_unit(self) -> np.ndarray:
        """(2, beams) -2 (cos, sin) of every beam's own angle (SafetyShield._hidden_points), built when first asked."""
        if self._beam_unit is None:
            angle = self.angle_min + self.inc * np.arange(self.n)
            self._beam_unit = -2.0 * np.stack([np.cos(angle), np.sin(angle)])
        return self._beam_unit

    def rows(self, sel: np.ndarray) -> np.ndarray:
        """(P, 3) C-ordered: the point rows of the sectors ``sel`` (bool mask) selects, for the matrix products
        (the layout the products always had, so that a BLAS gets the same operands)."""
        picked: np.ndarray = self.point_cols.take(sel.nonzero()[0], axis=1).T.copy()
        return picked


#: Observation key of the cycle time (s), optional; without it the shield counts control periods.
OBS_TIME = "t"


class VecShield:
    """One :class:`SafetyShield` per robot of a batch (a vectorised simulator's envs, or the one robot of the
    runtime): per-robot obstacle tracks, batched masks and best-Q choice. :class:`ShieldedPolicy` (runtime,
    fast-sim and pybullet evaluation) and shielded training (hdlrm.training.shielding) both go through it.

    Reads ``ranges`` (N, beams), ``angle_min``, ``angle_increment``, ``pose`` (N, 3), ``velocity`` (N, 2) and
    ``t`` if given (else the calls count control periods). A robot whose episode changed must be passed to
    :meth:`reset_tracks` (the evaluation and training loops do, per env); a robot whose pose jumps by more
    than ``reset_jump_m`` between two calls (an odometry reset, a caller that does not) also starts with an
    empty track, and tracks older than :data:`TRACK_MAX_AGE_S` are dropped.
    """

    def __init__(self, actions: np.ndarray | list[tuple[float, float]], params: ShieldParams | None = None,
                 n_robots: int = 1, period_s: float = 0.1, reset_jump_m: float = 0.5):
        self.actions = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
        self.params = params or ShieldParams()
        self.period_s = float(period_s)
        self.reset_jump_m = reset_jump_m
        self.reset(n_robots)

    def reset(self, n_robots: int) -> None:
        self.shields = [SafetyShield(self.actions, self.params) for _ in range(n_robots)]
        self.n_moving = np.zeros(n_robots, dtype=np.int64)  # moving obstacles per robot, last cycle
        self._last_xy = np.full((n_robots, 2), np.nan)
        self._calls = 0

    def reset_tracks(self, rows: np.ndarray | Sequence[int] | None = None) -> None:
        """Forget the obstacle tracks of every robot, or of some: ``rows`` is an (N,) bool mask or robot
        indices. Call it for every robot whose episode (goal, world) changed: the pose-jump rule alone misses
        a new episode that starts near the last one's end."""
        if rows is None:
            sel: Sequence[int] | np.ndarray = range(len(self.shields))
        else:
            r = np.asarray(rows)
            sel = np.flatnonzero(r) if r.dtype == bool else r.reshape(-1).astype(np.int64)
        for i in sel:
            self.shields[int(i)].reset()

    def admissible(self, obs: Mapping[str, Any], rows: np.ndarray | None = None) -> np.ndarray:
        """(N, A) admissible masks for one batch of raw observations: one shield cycle per robot, or only for
        the robots of the (N,) bool mask ``rows`` (the others: every action, no cycle run)."""
        ranges = np.asarray(obs["ranges"])
        pose = np.asarray(obs["pose"], dtype=np.float64).reshape(-1, 3)
        vel = np.asarray(obs["velocity"], dtype=np.float64).reshape(-1, 2)
        n = len(pose)
        if n != len(self.shields):
            self.reset(n)
        t, jump = self._advance(obs, pose)
        a_min, inc = float(obs["angle_min"]), float(obs["angle_increment"])
        ok = np.ones((n, len(self.actions)), dtype=bool)
        if rows is not None:
            self.n_moving[~np.asarray(rows, dtype=bool)] = 0
        for i in range(n) if rows is None else np.flatnonzero(rows):
            if jump[i]:
                self.shields[i].reset()
            ok[i], self.n_moving[i] = self.shields[i].admissible(
                ranges[i], a_min, inc, float(vel[i, 0]), float(vel[i, 1]),
                (float(pose[i, 0]), float(pose[i, 1]), float(pose[i, 2])), t)
        return ok

    def _advance(self, obs: Mapping[str, Any], pose: np.ndarray) -> tuple[float, np.ndarray]:
        """One call's bookkeeping: the cycle time (``t`` if given, else control periods counted) and the (N,)
        robots whose pose jumped by more than ``reset_jump_m`` since the last call."""
        t = float(obs[OBS_TIME]) if OBS_TIME in obs else self._calls * self.period_s
        self._calls += 1
        jump: np.ndarray = np.hypot(*(pose[:, :2] - self._last_xy).T) > self.reset_jump_m
        self._last_xy = pose[:, :2].copy()
        return t, jump

    def select_one(self, obs: Mapping[str, Any], q: np.ndarray) -> ShieldDecision:
        """The cycle of a batch of one robot (the runtime's) and its choice for the policy's Q-values ``q``
        (A,): the same as :meth:`admissible`, :meth:`candidates` (with ``q``) and :meth:`choose`, through
        :meth:`SafetyShield.select`, without the (N, A) arrays (~15 numpy calls a cycle for one robot)."""
        pose = np.asarray(obs["pose"], dtype=np.float64).reshape(-1, 3)
        vel = np.asarray(obs["velocity"], dtype=np.float64).reshape(-1, 2)
        if len(pose) != 1:
            raise ValueError(f"VecShield.select_one: a batch of {len(pose)} robots")
        if len(self.shields) != 1:
            self.reset(1)
        t, jump = self._advance(obs, pose)
        sh = self.shields[0]
        if jump[0]:
            sh.reset()
        x, y, yaw = pose[0].tolist()
        v0, w0 = vel[0].tolist()
        ranges = np.asarray(obs["ranges"])
        if ranges.ndim == 2 and len(ranges) == 1:
            ranges = ranges[0]
        elif ranges.ndim != 1:  # ([0] of a 1-D scan was its first beam: a one-beam scan)
            raise ValueError(f"VecShield.select_one: ranges of shape {ranges.shape} for one robot")
        d = sh.select(q, ranges, float(obs["angle_min"]), float(obs["angle_increment"]), v0, w0, (x, y, yaw), t)
        self.n_moving[0] = d.n_moving
        return d

    def candidates(self, ok: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """(N, A) what the shield chooses among (the best Q of them) after :meth:`admissible` gave ``ok``: the
        admissible actions, or for a robot with none its fallback's candidates
        (:meth:`SafetyShield.fallback_candidates`; may be empty: brake_turn without in-place entries). With
        the policy's Q-values ``q`` (N, A), the in-place turn direction is held as in
        :meth:`SafetyShield.hold_turn` (the deciding policy passes them; training's candidate sets, whose
        exploration picks among them at random, do not)."""
        cand = ok.copy()
        for i in range(len(cand)):
            sh = self.shields[i]
            cand[i] = sh.escape(ok[i]) if ok[i].any() else sh.fallback_candidates()
        if q is not None and self.params.hold_turn:
            for i in range(len(cand)):
                cand[i] = self.shields[i].hold_turn(cand[i], q[i])
        return cand

    @staticmethod
    def choose(q: np.ndarray, cand: np.ndarray) -> np.ndarray:
        """(N,) the best-Q candidate per robot; -1 where a row has no candidate (brake, omega = 0)."""
        idx = np.where(cand, q, -np.inf).argmax(axis=1)
        return np.where(cand.any(axis=1), idx, -1)


class QPolicy(Protocol):
    """What the shield needs from a learned policy: its metadata (action table) and its Q-values."""

    @property
    def meta(self) -> PolicyMetadata: ...

    def q_values(self, scan: np.ndarray, state: np.ndarray, image: np.ndarray | None = None) -> np.ndarray: ...


class ShieldedPolicy:
    """A Q-network policy whose argmax goes through a :class:`SafetyShield`, one per robot of the batch.

    Implements the :class:`hdlrm.runtime.policies.base.Policy` interface, so the runtime loop, the fast
    simulator and the pybullet bridge all apply exactly this code. Reads the observations ``scan``,
    ``state`` (``image``) for the Q-values and ``ranges``, ``angle_min``, ``angle_increment``, ``pose``,
    ``velocity`` (and ``t`` if given) for the shield. :meth:`reset_tracks` starts robots (all, or the envs
    whose episode changed) with no obstacle tracks; so does a pose jump of more than ``reset_jump_m``
    between two calls (an odometry reset), and tracks older than :data:`TRACK_MAX_AGE_S` are dropped.
    A batch of one robot (the runtime) takes :meth:`VecShield.select_one`: the same choice without the batch
    arrays.
    """

    def __init__(self, policy: QPolicy, params: ShieldParams | None = None, reset_jump_m: float = 0.5):
        self.inner = policy
        self.params = params or ShieldParams()
        self.actions = np.asarray(policy.meta.actions, dtype=np.float64).reshape(-1, 2)
        self.reset_jump_m = reset_jump_m
        self.period_s = float(policy.meta.control_period_s)
        self.overrides = 0  # cycles whose action differs from the policy's argmax
        self.fallbacks = 0  # cycles with no admissible action
        self.decisions = 0
        self.last_q: np.ndarray | None = None
        self.reset(1)

    # --- Policy interface ------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return str(getattr(self.inner, "name", "policy")) + "+shield"

    @property
    def meta(self) -> PolicyMetadata:
        return self.inner.meta

    @property
    def weights_sha256(self) -> str:
        return str(getattr(self.inner, "weights_sha256", ""))

    @property
    def has_image(self) -> bool:
        return self.inner.meta.image is not None

    def describe(self) -> str:
        inner = getattr(self.inner, "describe", None)
        p = self.params
        return (f"{inner() if callable(inner) else self.name} + shield (horizon {p.horizon_s:g} s, margin "
                f"{p.margin_m:g} m, ttc {p.ttc_min_s:g}/{p.ttc_moving_min_s:g} s)")

    def reset(self, n_envs: int) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset(n_envs)
        self.vec = VecShield(self.actions, self.params, n_envs, self.period_s, self.reset_jump_m)

    def reset_tracks(self, rows: np.ndarray | Sequence[int] | None = None) -> None:
        """Forget the obstacle tracks of every robot (a new goal / episode), or of ``rows`` (an (N,) bool mask
        or indices: the envs of a vectorised simulator whose episode changed)."""
        self.vec.reset_tracks(rows)

    def act(self, obs: Mapping[str, Any]) -> Action:
        q = np.asarray(self.inner.q_values(obs["scan"], obs["state"], obs.get("image")), dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != len(self.actions):  # (a (A,) row was taken for A robots)
            raise ValueError(f"shield: Q-values of shape {q.shape} for a table of {len(self.actions)} actions")
        self.last_q = q[0] if len(q) == 1 else None
        if len(q) != len(self.vec.shields):
            self.vec.reset(len(q))
        if len(q) == 1 and np.size(obs["pose"]) == 3:  # one robot (the runtime): no batch arrays
            d = self.vec.select_one(obs, q[0])
            self.overrides += int(d.overridden)
            self.fallbacks += int(d.fallback)
            self.decisions += 1
            return Action(np.array([d.v]), np.array([d.omega]), np.array([d.action], dtype=np.int64))
        ok = self.vec.admissible(obs)
        fallback = ~ok.any(axis=1)
        idx = self.vec.choose(q, self.vec.candidates(ok, q))
        chosen = self.actions[np.maximum(idx, 0)]
        v = np.where(idx >= 0, chosen[:, 0], 0.0)
        w = np.where(idx >= 0, chosen[:, 1], 0.0)
        self.overrides += int(np.count_nonzero(idx != q.argmax(axis=1)))
        self.fallbacks += int(np.count_nonzero(fallback))
        self.decisions += len(q)
        return Action(v, w, idx.astype(np.int64))

    def stats(self) -> dict[str, int]:
        """Counters for status: cycles, overrides (action changed), fallbacks (nothing admissible)."""
        return {"decisions": self.decisions, "overrides": self.overrides, "fallbacks": self.fallbacks}


def params_from_config(cfg: Any) -> ShieldParams:
    """ShieldParams from a config section with the same field names (hdlrm.runtime.config.ShieldConfig)."""
    return ShieldParams(**{f.name: getattr(cfg, f.name) for f in fields(ShieldParams)})


__all__ = ["FALLBACK_TIES", "OBS_TIME", "STATIC_RULES", "TRACK_MAX_AGE_S", "SafetyShield", "ShieldDecision",
           "ShieldParams", "ShieldedPolicy", "VecShield", "params_from_config"]

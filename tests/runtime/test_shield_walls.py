"""Safety shield next to walls (docs/shield.md, "Why the shield touched walls and blocked the way"): walls are not
taken for people, a tracked segment's points stay in the static check, in-place turns do not dither, a robot
inside the margin is led back out, and the max_clearance fallback's ranking matches a plain reference.

Each scenario fails with the parameters before the fix (given as OLD_* below) and passes with the defaults."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from hdlrm.runtime.control.shield import CLEARANCE_TIE_M, SafetyShield, ShieldParams, VecShield

ACTIONS = [(0.0, -1.2), (0.0, 1.2)] + [(v, w) for v in (0.2, 0.4, 0.6, 0.8) for w in (-1.2, -0.6, 0.0, 0.6, 1.2)]
N = 720
INC = 2 * math.pi / N
A_MIN = -math.pi
#: the tracker as it was: every segment a candidate person, one cycle of motion enough, movers' points dropped
OLD_TRACKER = dict(min_segment_sectors=1, foreground_only=False, confirm_cycles=1, moving_points_static=False)


def index(v: float, w: float) -> int:
    return ACTIONS.index((v, w))


def cast(segments: list[tuple[float, float, float, float]], pose: tuple[float, float, float]) -> np.ndarray:
    """720-beam ranges (robot frame, +inf = no return within 10 m) of wall segments (x1, y1, x2, y2, world
    frame) seen from ``pose``."""
    x, y, yaw = pose
    ang = yaw + A_MIN + INC * np.arange(N)
    ux, uy = np.cos(ang)[:, None], np.sin(ang)[:, None]
    s = np.asarray(segments, dtype=np.float64)
    ax, ay = s[:, 0] - x, s[:, 1] - y
    dx, dy = s[:, 2] - s[:, 0], s[:, 3] - s[:, 1]
    den = ux * dy - uy * dx  # (N, S)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ax * dy - ay * dx) / den  # distance along the beam
        u = (ax * uy - ay * ux) / den  # position along the segment
    hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    r = np.where(hit, t, np.inf).min(axis=1)
    return np.where(r <= 10.0, r, np.inf).astype(np.float32)


def drive(sh: SafetyShield, segments: list[tuple[float, float, float, float]],
          poses: list[tuple[float, float, float]], v0: float = 0.6, w0: float = 0.0) -> list[int]:
    """Moving obstacles the shield reports at each of ``poses`` (one control period apart)."""
    return [sh.admissible(cast(segments, p), A_MIN, INC, v0, w0, p, 0.1 * k)[1] for k, p in enumerate(poses)]


WALL_LEFT = [(-5.0, 0.45, 20.0, 0.45)]  # a long wall 0.45 m to the left of the robot's line of travel


def test_a_wall_seen_at_a_grazing_angle_is_not_a_moving_obstacle() -> None:
    """Driving along a wall, its far part breaks into one-sector segments that slide along it with the robot;
    the old tracker took them for people (their points then left the static check)."""
    poses = [(0.08 * k, 0.0, 0.0) for k in range(15)]
    old = drive(SafetyShield(ACTIONS, ShieldParams(**OLD_TRACKER)), WALL_LEFT, poses)
    assert max(old) >= 1  # before: phantom movers
    assert drive(SafetyShield(ACTIONS, ShieldParams()), WALL_LEFT, poses) == [0] * len(poses)


def test_turning_in_place_next_to_walls_does_not_make_movers() -> None:
    """In a corner the robot turns in place; the re-cut sectors moved the segments' centroids (4-7 phantom
    movers every cycle before; with the defaults one in 20 cycles, with foreground_only none). A free wall
    end in front of open space still can (docs/shield.md, Limits)."""
    corner = [(-3.0, 0.40, 3.0, 0.40), (0.45, -3.0, 0.45, 3.0)]
    poses = [(0.0, 0.0, 0.12 * k) for k in range(20)]
    assert min(drive(SafetyShield(ACTIONS, ShieldParams(**OLD_TRACKER)), corner, poses, 0.0, 1.2)[1:]) >= 3
    assert sum(drive(SafetyShield(ACTIONS, ShieldParams()), corner, poses, 0.0, 1.2)) <= 1
    foreground = SafetyShield(ACTIONS, ShieldParams(foreground_only=True))
    assert drive(foreground, corner, poses, 0.0, 1.2) == [0] * len(poses)


def test_a_tracked_segments_points_stay_static_points() -> None:
    """A short wall piece (a door jamb) whose visible part jumps away from the robot between scans looks like
    something receding fast; under the old rule its points were replaced by a disc predicted to run ahead of
    the robot, so driving straight into the jamb was admissible."""
    jamb = [(0.70, -0.3, 0.70, 0.3)]  # 0.5 m surface clearance ahead of a robot at the origin
    p = replace(ShieldParams(), min_segment_sectors=1, foreground_only=False, confirm_cycles=1)
    q = np.zeros(len(ACTIONS))
    q[index(0.8, 0.0)] = 1.0
    results = {}
    for keep in (False, True):
        sh = SafetyShield(ACTIONS, replace(p, moving_points_static=keep))
        # the tracker sees the piece recede at 2 m/s for two cycles (what a re-cut wall piece can look like) ...
        for k, x in enumerate((0.30, 0.50)):
            sh.admissible(cast([(x, -0.3, x, 0.3)], (0.0, 0.0, 0.0)), A_MIN, INC, 0.8, 0.0, (0.0, 0.0, 0.0), 0.1 * k)
        # ... and then the jamb where it is
        ok, moving = sh.admissible(cast(jamb, (0.0, 0.0, 0.0)), A_MIN, INC, 0.8, 0.0, (0.0, 0.0, 0.0), 0.2)
        assert moving == 1
        results[keep] = bool(ok[index(0.8, 0.0)])
    assert results == {False: True, True: False}


def test_in_place_turns_hold_their_direction_while_nothing_else_is_allowed() -> None:
    """A robot at rest 0.17 m from a wall ahead may only turn in place; a policy whose Q-values of turning left
    and right swap every cycle turned it back and forth on the spot (the shield's timeouts)."""
    wall = [(0.37, -5.0, 0.37, 5.0)]
    ranges = cast(wall, (0.0, 0.0, 0.0))
    left, right = index(0.0, 1.2), index(0.0, -1.2)
    chosen: dict[bool, list[int]] = {}
    for hold in (False, True):  # (the hold check: the stop check admits one step from rest, 5 mm, as well)
        sh = SafetyShield(ACTIONS, ShieldParams(hold_turn=hold, static_rule="hold"))
        ok, _ = sh.admissible(ranges, A_MIN, INC, 0.0, 0.0)
        assert ok.tolist() == [True, True] + [False] * (len(ACTIONS) - 2)
        out = []
        for k in range(6):
            q = np.zeros(len(ACTIONS))
            q[index(0.8, 0.0)] = 9.0  # what the policy wants: blocked
            q[left if k % 2 else right] = 1.0  # its preferred turn flips every cycle
            out.append(sh.select(q, ranges, A_MIN, INC, 0.0, 0.0).action)
        chosen[hold] = out
    assert chosen[False] == [right, left] * 3
    assert chosen[True] == [right] * 6
    # the hold ends as soon as a moving action is allowed again
    sh = SafetyShield(ACTIONS, ShieldParams(static_rule="hold"))
    q = np.zeros(len(ACTIONS))
    q[right] = 1.0
    sh.select(q, ranges, A_MIN, INC, 0.0, 0.0)
    q[right], q[left], q[index(0.8, 0.0)] = 0.0, 2.0, 3.0
    assert sh.select(q, cast(wall, (-3.0, 0.0, 0.0)), A_MIN, INC, 0.0, 0.0).action == index(0.8, 0.0)
    q[index(0.8, 0.0)] = 0.0
    assert sh.select(q, ranges, A_MIN, INC, 0.0, 0.0).action == left


def test_vec_shield_holds_the_turn_per_robot() -> None:
    """ShieldedPolicy's path (VecShield.candidates with the Q-values) holds the turn like SafetyShield.select."""
    wall = [(0.37, -5.0, 0.37, 5.0)]
    vec = VecShield(ACTIONS, ShieldParams(static_rule="hold"), n_robots=1)
    obs = {"ranges": cast(wall, (0.0, 0.0, 0.0))[None], "angle_min": A_MIN, "angle_increment": INC,
           "pose": np.zeros((1, 3)), "velocity": np.zeros((1, 2))}
    picks = []
    for k in range(4):
        q = np.zeros((1, len(ACTIONS)))
        q[0, index(0.0, 1.2) if k % 2 else index(0.0, -1.2)] = 1.0
        picks.append(int(vec.choose(q, vec.candidates(vec.admissible(obs), q))[0]))
    assert picks == [index(0.0, -1.2)] * 4


def test_a_robot_inside_the_margin_is_led_back_out() -> None:
    """0.1 m from a wall behind it, at rest: admissibility alone lets a policy that prefers turning in place
    stay inside the margin (and below the 0.1 m near-miss line with noise) indefinitely; escape allows only the
    actions that bring the clearance back to the margin."""
    wall_behind = [(-0.30, -5.0, -0.30, 5.0)]
    ranges = cast(wall_behind, (0.0, 0.0, 0.0))
    q = np.zeros(len(ACTIONS))
    q[index(0.0, 1.2)] = 5.0  # the policy would spin in place
    q[index(0.4, 0.0)] = 1.0
    stay = SafetyShield(ACTIONS, ShieldParams(escape=False)).select(q, ranges, A_MIN, INC, 0.0, 0.0)
    assert stay.action == index(0.0, 1.2)
    out = SafetyShield(ACTIONS, ShieldParams()).select(q, ranges, A_MIN, INC, 0.0, 0.0)
    assert ACTIONS[out.action][0] > 0 and out.overridden
    # outside the margin escape changes nothing
    far = cast([(-1.0, -5.0, -1.0, 5.0)], (0.0, 0.0, 0.0))
    assert SafetyShield(ACTIONS, ShieldParams()).select(q, far, A_MIN, INC, 0.0, 0.0).action == index(0.0, 1.2)


def test_min_clearance_matches_a_plain_reference() -> None:
    """The max_clearance fallback's ranking: every action's smallest surface clearance along its rollout."""
    rng = np.random.default_rng(3)
    p = ShieldParams(track_moving=False, fallback="max_clearance")
    for _ in range(20):
        segs = [(float(a), float(b), float(c), float(d)) for a, b, c, d in rng.uniform(-1.5, 1.5, (4, 4))]
        ranges = cast(segs, (0.0, 0.0, 0.0))
        if not np.isfinite(ranges).any():
            continue
        v0, w0 = float(rng.uniform(0, 0.8)), float(rng.uniform(-1.2, 1.2))
        sh = SafetyShield(ACTIONS, p)
        sh.admissible(ranges, A_MIN, INC, v0, w0)
        got = sh.min_clearance
        # reference: pooled sector points within reach, plain step loop
        pooled = np.minimum(ranges.reshape(-1, 4).min(axis=1), 1e3)
        ang = A_MIN + INC * (np.arange(N // 4) * 4 + 1.5)
        near = pooled < sh.reach
        if not near.any():
            assert np.isinf(got).all()
            continue
        px, py = pooled[near] * np.cos(ang[near]), pooled[near] * np.sin(ang[near])
        want = np.full(len(ACTIONS), np.inf)
        dt = p.horizon_s / p.steps
        for a, (vt, wt) in enumerate(ACTIONS):
            x = y = th = 0.0
            for k in range(1, p.steps + 1):
                v = v0 + float(np.clip(vt - v0, -p.accel_max_mps2 * k * dt, p.accel_max_mps2 * k * dt))
                w = w0 + float(np.clip(wt - w0, -p.alpha_max_radps2 * k * dt, p.alpha_max_radps2 * k * dt))
                mid = th + 0.5 * w * dt
                x, y, th = x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), th + w * dt
                want[a] = min(want[a], float(np.hypot(px - x, py - y).min()) - p.robot_radius_m)
        np.testing.assert_allclose(got, want, atol=1e-6)
        assert (sh.fallback_candidates() == (want >= want.max() - CLEARANCE_TIE_M)).all()


def test_escape_ignores_points_inside_the_footprint() -> None:
    """The runtime loop turns invalid beams into points at range_min (0.1 m, inside the 0.2 m disc): no surface
    can be there, and escaping them would override the policy every cycle (tests/runtime/test_input_validation
    caught it: the shield drove faster than the policy asked)."""
    ranges = cast([(3.0, -5.0, 3.0, 5.0)], (0.0, 0.0, 0.0))
    ranges[:50] = 0.1  # 50 invalid beams behind the robot
    q = np.zeros(len(ACTIONS))
    q[index(0.4, 0.0)] = 1.0
    d = SafetyShield(ACTIONS, ShieldParams()).select(q, ranges, A_MIN, INC, 0.0, 0.0)
    assert d.action == index(0.4, 0.0) and not d.overridden


def test_the_least_bad_fallback_can_break_its_ties_by_the_clearance_to_walls() -> None:
    """At speed beside a wall, inside the margin, every action violates it at once (steps clear = 0 for all):
    least-bad's ties by Q take the policy's favourite, which scrapes along the wall; ``fallback_ties =
    "clearance"`` keeps those with the most static clearance over the horizon (up to the margin), then Q."""
    wall = [(-5.0, 0.30, 20.0, 0.30)]  # 0.30 m to the left of the centre: 0.10 m of surface clearance
    pose = (0.0, 0.0, 0.2)  # heading 11 deg towards it
    ranges = cast(wall, pose)
    q = np.zeros(len(ACTIONS))
    q[index(0.8, 0.6)] = 1.0  # the policy wants to turn further into the wall
    by_q = SafetyShield(ACTIONS, replace(ShieldParams(), escape=False, fallback_ties="q"))
    d_q = by_q.select(q, ranges, A_MIN, INC, 0.8, 0.0, pose, 0.0)
    assert d_q.fallback and int(by_q.steps_clear.max()) == 0  # nothing admissible, every action violates at once
    assert d_q.action == index(0.8, 0.6)
    by_clear = SafetyShield(ACTIONS, replace(ShieldParams(), escape=False, fallback_ties="clearance"))
    d_c = by_clear.select(q, ranges, A_MIN, INC, 0.8, 0.0, pose, 0.0)
    assert d_c.fallback and d_c.action != index(0.8, 0.6)
    wall_clear = np.minimum(by_clear.min_clearance, ShieldParams().margin_m)  # no discs: all static
    assert wall_clear[d_c.action] >= wall_clear.max() - CLEARANCE_TIE_M
    assert wall_clear[d_c.action] > wall_clear[index(0.8, 0.6)] + 0.05

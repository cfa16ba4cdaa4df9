"""Safety shield (hdlrm.runtime.control.shield): masking, best admissible choice, fallback, tracking."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdlrm.runtime.control.shield import CLEARANCE_TIE_M, SafetyShield, ShieldParams

ACTIONS = [(0.0, -1.2), (0.0, 1.2)] + [(v, w) for v in (0.2, 0.4, 0.6, 0.8) for w in (-1.2, -0.6, 0.0, 0.6, 1.2)]
N = 720
INC = 2 * math.pi / N
ANG = -math.pi + INC * np.arange(N)


def wall_ahead(distance: float) -> np.ndarray:
    """Ranges of an infinite wall at x = distance in front of the robot (nothing else in range)."""
    c = np.cos(ANG)
    with np.errstate(divide="ignore"):
        r = np.where(c > 1e-6, distance / c, np.inf)
    return np.where(r <= 10.0, r, np.inf).astype(np.float32)


def index(v: float, w: float) -> int:
    return ACTIONS.index((v, w))


def test_action_into_a_wall_is_masked_and_turns_stay() -> None:
    sh = SafetyShield(ACTIONS, ShieldParams(margin_m=0.05, track_moving=False))
    ok, _ = sh.admissible(wall_ahead(0.45), -math.pi, INC, 0.6, 0.0)  # driving at 0.6 m/s
    assert not ok[index(0.8, 0.0)]  # straight on reaches the margin within ttc_min_s
    assert not ok[index(0.6, 0.0)]
    assert ok[index(0.0, 1.2)] and ok[index(0.0, -1.2)]  # turning in place keeps the clearance
    ok_far, _ = sh.admissible(wall_ahead(4.0), -math.pi, INC, 0.6, 0.0)
    assert ok_far.all()


def test_best_admissible_q_is_chosen() -> None:
    sh = SafetyShield(ACTIONS, ShieldParams(margin_m=0.05, track_moving=False))
    q = np.zeros(len(ACTIONS))
    q[index(0.8, 0.0)] = 10.0  # the policy wants to drive into the wall
    q[index(0.2, 1.2)] = 5.0
    q[index(0.0, 1.2)] = 4.0
    d = sh.select(q, wall_ahead(0.45), -math.pi, INC, 0.6, 0.0)
    assert d.overridden and not d.fallback
    ok, _ = sh.admissible(wall_ahead(0.45), -math.pi, INC, 0.6, 0.0)
    expect = int(np.where(ok, q, -np.inf).argmax())
    assert d.action == expect and q[expect] == q[ok].max()
    # in open space the policy's argmax passes unchanged
    d2 = sh.select(q, wall_ahead(5.0), -math.pi, INC, 0.6, 0.0)
    assert d2.action == index(0.8, 0.0) and not d2.overridden


def test_fallback_brakes_and_turns_in_place_when_nothing_is_admissible() -> None:
    # a robot driving at 0.8 m/s 0.3 m from a wall cannot avoid closing in: every action violates
    sh = SafetyShield(ACTIONS, ShieldParams(margin_m=0.05, track_moving=False, fallback="brake_turn"))
    ranges = wall_ahead(0.3)
    ok, _ = sh.admissible(ranges, -math.pi, INC, 0.8, 0.0)
    assert not ok.any()
    q = np.arange(len(ACTIONS), dtype=float)
    d = sh.select(q, ranges, -math.pi, INC, 0.8, 0.0)
    assert d.fallback and d.overridden and d.v == 0.0
    assert d.action in (index(0.0, -1.2), index(0.0, 1.2))
    assert d.action == index(0.0, 1.2)  # the in-place entry with the higher Q
    # a table without in-place entries: brake, no turn
    sh2 = SafetyShield(ACTIONS[2:], ShieldParams(margin_m=0.05, track_moving=False, fallback="brake_turn"))
    d2 = sh2.select(q[2:], ranges, -math.pi, INC, 0.8, 0.0)
    assert d2.fallback and d2.action == -1 and (d2.v, d2.omega) == (0.0, 0.0)


def test_already_too_close_allows_moving_away_only() -> None:
    sh = SafetyShield([(0.4, 0.0), (-0.4, 0.0), (0.0, 1.2)], ShieldParams(margin_m=0.05, track_moving=False))
    ok, _ = sh.admissible(wall_ahead(0.22), -math.pi, INC, 0.0, 0.0)  # 2 cm surface clearance < margin
    assert ok.tolist() == [False, True, True]


def disc_ranges(cx: float, cy: float, radius: float) -> np.ndarray:
    """Ranges of one disc obstacle (robot at the origin facing +x)."""
    ux, uy = np.cos(ANG), np.sin(ANG)
    b = ux * cx + uy * cy
    c = cx * cx + cy * cy - radius * radius
    disc = b * b - c
    t = b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf).astype(np.float32)


def test_moving_obstacle_is_tracked_and_its_path_masked() -> None:
    """A person crossing from the left toward the robot's straight path: static-only the straight action is
    fine (the person is beside the path now); with tracking it is masked."""
    params = ShieldParams()
    sh = SafetyShield(ACTIONS, params)
    static = SafetyShield(ACTIONS, ShieldParams(margin_m=0.05, track_moving=False))
    vy = -1.0  # m/s, moving toward the robot's line of travel
    ok = ok_static = None
    moving = 0
    for k in range(4):
        t = 0.1 * k
        ranges = disc_ranges(1.0, 1.2 + vy * t, 0.25)
        ok, moving = sh.admissible(ranges, -math.pi, INC, 0.6, 0.0, (0.0, 0.0, 0.0), t)
        ok_static, _ = static.admissible(ranges, -math.pi, INC, 0.6, 0.0)
    assert moving == 1
    assert ok_static[index(0.6, 0.0)]
    assert not ok[index(0.6, 0.0)]
    sh.reset()
    ok_after_reset, moving = sh.admissible(disc_ranges(1.0, 0.9, 0.25), -math.pi, INC, 0.6, 0.0, (0, 0, 0), 0.5)
    assert moving == 0  # no history after a reset: nothing is known to move


def test_robot_motion_is_not_mistaken_for_obstacle_motion() -> None:
    """A static pillar seen from a robot that drives toward it: the odometry frame removes ego-motion."""
    sh = SafetyShield(ACTIONS, ShieldParams())
    moving = 0
    for k in range(5):
        x = 0.06 * k
        _, moving = sh.admissible(disc_ranges(2.0 - x, 0.3, 0.2), -math.pi, INC, 0.6, 0.0, (x, 0.0, 0.0), 0.1 * k)
    assert moving == 0


@pytest.mark.parametrize("bad", [dict(horizon_s=0.0), dict(ttc_min_s=2.0), dict(steps=0), dict(margin_m=-0.1)])
def test_params_out_of_range_are_rejected(bad: dict) -> None:
    with pytest.raises(ValueError, match="shield"):
        ShieldParams(**bad)


def test_odd_beam_counts_are_not_pooled() -> None:
    sh = SafetyShield(ACTIONS, ShieldParams(margin_m=0.05, track_moving=False, static_rule="hold"))
    n = 541
    inc = math.radians(270) / (n - 1)
    ranges = np.full(n, 0.45, dtype=np.float32)  # a tight ring: only turning in place stays clear
    ok, _ = sh.admissible(ranges, -math.radians(135), inc, 0.4, 0.0)
    assert ok[index(0.0, 1.2)] and not ok[index(0.8, 0.0)]


def test_least_bad_fallback_takes_the_action_that_stays_clear_longest() -> None:
    # fallback "least_bad" (the default), its ties by Q
    sh = SafetyShield(ACTIONS, ShieldParams(margin_m=0.05, track_moving=False, fallback_ties="q"))
    ranges = wall_ahead(0.45)  # at 0.8 m/s: every action gets too close within 0.5 s, the slow ones later
    ok, _ = sh.admissible(ranges, -math.pi, INC, 0.8, 0.0)
    assert not ok.any()
    longest = sh.steps_clear.max()
    q = np.arange(len(ACTIONS), dtype=float)
    d = sh.select(q, ranges, -math.pi, INC, 0.8, 0.0)
    assert d.fallback and sh.steps_clear[d.action] == longest
    assert q[d.action] == q[sh.steps_clear == longest].max()
    assert sh.steps_clear[index(0.8, 0.0)] < longest  # full speed at the wall is not the least bad
    # its ties by the wall clearance (the default): among the longest, the most static clearance up to the margin
    by_clear = SafetyShield(ACTIONS, ShieldParams(margin_m=0.05, track_moving=False))
    d = by_clear.select(q, ranges, -math.pi, INC, 0.8, 0.0)
    assert d.fallback and by_clear.steps_clear[d.action] == longest
    wall = np.where(by_clear.steps_clear == longest, np.minimum(by_clear.min_clearance, 0.05), -np.inf)
    assert wall[d.action] >= wall.max() - CLEARANCE_TIE_M
    assert q[d.action] == q[wall >= wall.max() - CLEARANCE_TIE_M].max()


def test_control_loop_drives_through_the_shield_and_counts_overrides(tmp_path) -> None:
    """The runtime loop with [shield] on: a policy that always wants full speed ahead is overridden in front
    of a wall (counted in status) and passes unchanged in open space; [shield] off leaves it alone."""
    from hdlrm.runtime.config import RuntimeConfig
    from tests.helpers.loop_rig import goal_msg, make_rig, odom_msg, scan_msg

    wall = scan_msg(n=720, r=5.0, obstacle=(0.0, 0.4))  # something 0.4 m ahead
    for enabled in (True, False):
        cfg = RuntimeConfig()
        cfg.shield.enabled = enabled
        cfg.safety.clearance_m = 0.05  # keep the collision guard out of the way: the shield is under test
        rig = make_rig(tmp_path, cfg, prefer=(0.8, 0.0))
        try:
            rig.loop.on_goal(goal_msg(5.0, 0.0))
            free = rig.step(0.1, scan_msg(n=720), odom_msg(v=0.6))
            assert (free.v_policy, free.omega_policy) == (0.8, 0.0)
            blocked = rig.step(0.1, wall, odom_msg(v=0.6))
            st = rig.loop.status()
            if enabled:
                assert blocked.v_policy < 0.8 and st["shield_overrides"] >= 1
                assert st["shield"]["enabled"] and st["shield"]["decisions"] == 2  # 2 scans (warm-up not counted)
            else:
                assert blocked.v_policy == 0.8 and st["shield_overrides"] == 0 and not st["shield"]["enabled"]
        finally:
            rig.close()


def reference_static(ranges: np.ndarray, v0: float, w0: float, p: ShieldParams) -> tuple[np.ndarray, np.ndarray]:
    """The static check written out plainly (step loop, every pooled point within reach, no culling, no
    squared comparison): admissible mask and steps clear per action."""
    k = N // p.bins
    r = np.minimum(np.asarray(ranges, dtype=np.float64).reshape(-1, k).min(axis=1), 1e3)
    ang = -math.pi + INC * (np.arange(N // k) * k + 0.5 * (k - 1))
    reach = p.robot_radius_m + p.margin_m + 0.8 * p.horizon_s + 0.05
    near = r < reach
    px, py = r[near] * np.cos(ang[near]), r[near] * np.sin(ang[near])
    # each point's own threshold: the margin, or its present clearance - 1 cm when it is already closer
    thr = np.minimum(p.margin_m, r[near] - p.robot_radius_m - 0.01)
    dt = p.horizon_s / p.steps
    ok = np.ones(len(ACTIONS), bool)
    steps = np.full(len(ACTIONS), p.steps)
    for a, (va, wa) in enumerate(ACTIONS):
        x = y = th = 0.0
        for s in range(p.steps):
            t = dt * (s + 1)
            v = v0 + min(max(va - v0, -p.accel_max_mps2 * t), p.accel_max_mps2 * t)
            w = w0 + min(max(wa - w0, -p.alpha_max_radps2 * t), p.alpha_max_radps2 * t)
            mid = th + 0.5 * w * dt
            th += w * dt
            x, y = x + v * dt * math.cos(mid), y + v * dt * math.sin(mid)
            if len(px) and (np.hypot(px - x, py - y) - p.robot_radius_m < thr).any():
                steps[a] = min(steps[a], s)
                if t < p.ttc_min_s - 1e-9:
                    ok[a] = False
    if p.static_rule == "hold_or_stop":
        # the stop check: the action for one step, then v -> 0 and omega -> an in-place turn's at the limits, at
        # rest by the horizon's end; each point keeps its threshold but not below the floor, and one inside the
        # floor may not come closer at all
        clear = r[near] - p.robot_radius_m
        thr_stop = np.minimum(p.margin_m, np.maximum(clear - 0.01, np.minimum(p.stop_floor_m, clear - 1e-6)))
        for a, (va, wa) in enumerate(ACTIONS):
            if ok[a]:
                continue
            v1 = v0 + min(max(va - v0, -p.accel_max_mps2 * dt), p.accel_max_mps2 * dt)
            w1 = w0 + min(max(wa - w0, -p.alpha_max_radps2 * dt), p.alpha_max_radps2 * dt)
            for vb, wb in ACTIONS:
                if vb != 0.0:
                    continue
                x = y = th = 0.0
                fine = True
                for s in range(p.steps):
                    since = dt * s
                    v = v1 + min(max(-v1, -p.accel_max_mps2 * since), p.accel_max_mps2 * since)
                    w = w1 + min(max(wb - w1, -p.alpha_max_radps2 * since), p.alpha_max_radps2 * since)
                    mid = th + 0.5 * w * dt
                    th += w * dt
                    x, y = x + v * dt * math.cos(mid), y + v * dt * math.sin(mid)
                    if len(px) and (np.hypot(px - x, py - y) - p.robot_radius_m < thr_stop).any():
                        fine = False
                if fine and v == 0.0:
                    ok[a] = True
    return ok, steps


@pytest.mark.parametrize("rule", ["hold", "hold_or_stop"])
def test_admissible_matches_a_plain_reference_on_random_scenes(rule: str) -> None:
    """The cycle's batched rollouts, exact culls and squared comparisons against the written-out check:
    random walls and pillars, random measured velocities (robot moving, turning, braking)."""
    rng = np.random.default_rng(7)
    params = ShieldParams(track_moving=False, static_rule=rule)
    sh = SafetyShield(ACTIONS, params)
    checked = blocked = rescued = 0
    for _ in range(60):
        ranges = wall_ahead(rng.uniform(0.3, 2.0)) if rng.random() < 0.5 else np.full(N, np.inf, np.float32)
        for _ in range(rng.integers(0, 4)):
            ranges = np.minimum(ranges, disc_ranges(rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), 0.25))
        v0, w0 = float(rng.uniform(0.0, 0.9)), float(rng.uniform(-1.5, 1.5))
        ok, _ = sh.admissible(ranges, -math.pi, INC, v0, w0)
        ok_ref, steps_ref = reference_static(ranges, v0, w0, params)
        assert np.array_equal(ok, ok_ref)
        assert np.array_equal(sh.steps_clear, steps_ref)
        checked += 1
        blocked += int((~ok).any())
        if rule == "hold_or_stop":
            hold = ShieldParams(track_moving=False, static_rule="hold")
            rescued += int((ok & ~reference_static(ranges, v0, w0, hold)[0]).sum())
    assert checked == 60 and 10 < blocked < 60  # the scenes exercise both outcomes
    assert rule == "hold" or rescued > 20  # and the stop check admits what the hold check does not


def test_one_point_already_too_close_does_not_relax_the_check_against_the_others() -> None:
    """A point inside the footprint (contact, or an invalid beam the loop turns into a point at range_min)
    keeps its own threshold: the wall ahead still blocks driving into it. (With one threshold for all
    points, lowered to the closest point's clearance, every action became admissible.)"""
    sh = SafetyShield(ACTIONS, ShieldParams(track_moving=False))
    wall = wall_ahead(0.45)
    ok_wall, _ = sh.admissible(wall, -math.pi, INC, 0.6, 0.0)
    assert not ok_wall.any()  # at 0.6 m/s, 0.45 m from a wall: nothing stops in time
    side = wall.copy()
    side[N // 4] = 0.1  # one beam at range_min, 90 degrees to the left
    ok_side, _ = sh.admissible(side, -math.pi, INC, 0.6, 0.0)
    fast_ahead = [i for i, (v, w) in enumerate(ACTIONS) if v >= 0.6 and w == 0.0]
    assert fast_ahead and not ok_side[fast_ahead].any()
    assert not ok_side.any()


def head_on(rule: str, gap0: float, closing: float = 1.0, v0: float = 0.6) -> np.ndarray:
    """Admissible mask after four cycles of a person walking head-on at ``closing`` m/s toward a robot that
    drives at v0 (odometry frame: the robot advances v0 * 0.1 per cycle)."""
    sh = SafetyShield(ACTIONS, ShieldParams(moving_rule=rule))
    ok = np.zeros(len(ACTIONS), bool)
    for k in range(4):
        x_robot = v0 * 0.1 * k
        x_person = gap0 - closing * 0.1 * k
        ok, moving = sh.admissible(disc_ranges(x_person - x_robot, 0.0, 0.25), -math.pi, INC, v0, 0.0,
                                   (x_robot, 0.0, 0.0), 0.1 * k)
    assert moving == 1
    return ok


def forward(ok: np.ndarray) -> list[float]:
    return [v for (v, w), good in zip(ACTIONS, ok, strict=True) if good and w == 0.0 and v > 0]


def test_passive_moving_rule_lets_the_robot_advance_while_it_can_still_stop_before_a_person() -> None:
    """A person 1.5 m ahead (after four cycles from 2.0 m) walking at the robot: holding any forward speed
    for ttc_moving_min_s meets them ("hold" allows no forward action), but a step forward and a brake stops
    the robot before they arrive ("passive": slow forward speeds stay allowed, fast ones do not). Closer,
    every forward action would still be moving at contact: none is allowed under either rule."""
    assert forward(head_on("hold", 2.0)) == []
    assert forward(head_on("passive", 2.0)) == [0.2, 0.4]
    assert forward(head_on("hold_then_passive", 2.0)) == [0.2, 0.4]  # hold left nothing that drives
    for rule in ("hold", "passive", "hold_then_passive"):
        assert forward(head_on(rule, 1.8)) == []


def test_hold_then_passive_is_hold_while_hold_leaves_a_driving_action() -> None:
    hold = head_on("hold", 2.4)
    assert forward(hold) == [0.2]  # farther away, hold keeps the slowest forward speed
    assert (head_on("hold_then_passive", 2.4) == hold).all()
    assert forward(head_on("passive", 2.4)) == [0.2, 0.4, 0.6, 0.8]


def test_moving_rule_is_validated() -> None:
    with pytest.raises(ValueError, match="moving_rule"):
        ShieldParams(moving_rule="hope")


def wall_right(distance: float) -> np.ndarray:
    """Ranges of an infinite wall at y = -distance, parallel to the robot's heading (on its right)."""
    s = np.sin(ANG)
    with np.errstate(divide="ignore"):
        r = np.where(s < -1e-6, distance / -s, np.inf)
    return np.where(r <= 10.0, r, np.inf).astype(np.float32)


def test_moving_margin_applies_to_tracked_people_only() -> None:
    """A person walking toward the robot 0.55 m to the left of its path and a wall 0.4 m to its right, in one
    scan: the straight 0.6 m/s pass beside the person is refused with the full margin and allowed with no
    margin to people (moving_margin_scale 0), while the turns toward the wall stay refused under both."""
    def admitted(scale: float) -> set[tuple[float, float]]:
        sh = SafetyShield(ACTIONS, ShieldParams(moving_margin_scale=scale, static_rule="hold"))
        ok = np.zeros(len(ACTIONS), bool)
        for k in range(4):
            x_robot, x_person = 0.06 * k, 2.4 - 0.1 * k
            ranges = np.minimum(disc_ranges(x_person - x_robot, 0.55, 0.25), wall_right(0.4))
            ok, moving = sh.admissible(ranges, -math.pi, INC, 0.6, 0.0, (x_robot, 0.0, 0.0), 0.1 * k)
        assert moving == 1
        return {a for a, good in zip(ACTIONS, ok, strict=True) if good}

    full, none = admitted(1.0), admitted(0.0)
    assert (0.6, 0.0) not in full and (0.6, 0.0) in none
    for toward_wall in ((0.4, -0.6), (0.4, -1.2), (0.6, -0.6), (0.6, -1.2)):
        assert toward_wall not in full and toward_wall not in none
    assert full <= none
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="moving_margin_scale"):
            ShieldParams(moving_margin_scale=bad)


def test_passive_rule_needs_a_horizon_long_enough_to_stop() -> None:
    """One step and a stop from 0.8 m/s at 0.5 m/s^2 take 1.7 s, beyond the 1 s horizon: a passive check
    would take a robot still braking at the horizon's end for one at rest, so the shield refuses to start."""
    with pytest.raises(ValueError, match="horizon_s"):
        SafetyShield(ACTIONS, ShieldParams(moving_rule="passive", accel_max_mps2=0.5))
    SafetyShield(ACTIONS, ShieldParams(moving_rule="passive", accel_max_mps2=0.5, horizon_s=2.0, steps=20))
    SafetyShield(ACTIONS, ShieldParams(accel_max_mps2=0.5))  # "hold" has no such need


def test_hold_then_passive_without_a_moving_window_is_hold() -> None:
    """ttc_moving_min_s below one step leaves hold nothing to check: every action stays (the same as "hold"),
    not the passive check."""
    for rule in ("hold", "hold_then_passive"):
        sh = SafetyShield(ACTIONS, ShieldParams(moving_rule=rule, ttc_moving_min_s=0.0))
        ok = np.zeros(len(ACTIONS), bool)
        for k in range(4):
            x_robot, x_person = 0.06 * k, 2.0 - 0.1 * k
            ok, _ = sh.admissible(disc_ranges(x_person - x_robot, 0.0, 0.25), -math.pi, INC, 0.6, 0.0,
                                  (x_robot, 0.0, 0.0), 0.1 * k)
        assert forward(ok) == [0.2, 0.4, 0.6, 0.8], rule

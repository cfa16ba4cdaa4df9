"""The shield's stop check (``static_rule = "hold_or_stop"``, docs/shield.md, "Admitting an action the robot can
still stop after"): an action the hold check rejects is admitted when, after it for one control step, the robot
can still stop through one of the table's in-place turns; no static point may come closer than the floor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdlrm.runtime.config import ConfigError, RuntimeConfig
from hdlrm.runtime.control.shield import SafetyShield, ShieldParams

from .test_shield import disc_ranges, wall_ahead  # robot at the origin facing +x, 720 beams from -pi
from .test_shield_walls import A_MIN, ACTIONS, INC, cast

WALL_AHEAD = [(3.0, -5.0, 3.0, 5.0)]  # a wall across the way, 3 m ahead of a robot at the origin facing +x


def wall_clearance(segments: list[tuple[float, float, float, float]], x: float, y: float, radius: float = 0.2) -> float:
    d = math.inf
    for x1, y1, x2, y2 in segments:
        dx, dy = x2 - x1, y2 - y1
        t = min(max(((x - x1) * dx + (y - y1) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
        d = min(d, math.hypot(x - x1 - t * dx, y - y1 - t * dy))
    return d - radius


def drive_into(rule: str, segments: list[tuple[float, float, float, float]], cycles: int) -> list[tuple[float, bool]]:
    """A policy that always wants full speed straight ahead, behind the shield, in a kinematic unicycle that
    reaches each command at the acceleration limits (10 substeps a control period): (clearance, fallback)."""
    p = ShieldParams(static_rule=rule)
    sh = SafetyShield(ACTIONS, p)
    q = np.zeros(len(ACTIONS))
    q[ACTIONS.index((0.8, 0.0))] = 1.0
    x = y = yaw = v = w = 0.0
    out = []
    for k in range(cycles):
        d = sh.select(q, cast(segments, (x, y, yaw)), A_MIN, INC, v, w, (x, y, yaw), 0.1 * k)
        for _ in range(10):
            v += min(max(d.v - v, -0.01 * p.accel_max_mps2), 0.01 * p.accel_max_mps2)
            w += min(max(d.omega - w, -0.01 * p.alpha_max_radps2), 0.01 * p.alpha_max_radps2)
            x += 0.01 * v * math.cos(yaw + 0.005 * w)
            y += 0.01 * v * math.sin(yaw + 0.005 * w)
            yaw += 0.01 * w
        out.append((wall_clearance(segments, x, y), d.fallback))
    return out


def test_the_stop_check_keeps_speed_longer_and_still_keeps_the_margin() -> None:
    """Head-on at a wall, the hold check slows the robot from 0.8 s of travel (0.64 m) before the margin; the
    stop check only from its stop distance, so it arrives sooner. It still keeps margin_m and never needs the
    fallback: the in-place turn it stopped through is admissible in the next cycle."""
    hold, stop = drive_into("hold", WALL_AHEAD, 80), drive_into("hold_or_stop", WALL_AHEAD, 80)
    first = [next(k for k, (c, _) in enumerate(run) if c < 0.3) for run in (hold, stop)]
    assert first[1] < first[0] - 5  # measured: 35 vs 44 cycles
    assert min(c for c, _ in stop) >= ShieldParams().margin_m - 1e-3
    assert not any(fb for _, fb in stop)


def admitted_forward(floor: float, clearance: float) -> np.ndarray:
    """Driving actions the stop check admits to a robot at ``clearance`` from the wall ahead, at rest and
    turning left at 0.3 rad/s (a maze trace: docs/shield.md)."""
    wall = [(0.2 + clearance, -5.0, 0.2 + clearance, 5.0)]
    sh = SafetyShield(ACTIONS, ShieldParams(static_rule="hold_or_stop", stop_floor_m=floor, escape=False))
    ok, _ = sh.admissible(cast(wall, (0.0, 0.0, 0.0)), A_MIN, INC, 0.0, 0.3)
    drives = np.array([v > 0 for v, _ in ACTIONS])
    return np.flatnonzero(ok & drives)


def test_inside_the_floor_no_point_may_come_closer() -> None:
    """Inside the margin the hold check lets each point come 1 cm closer per cycle. Granted afresh each cycle,
    that let a robot creep 2 mm a cycle into a maze wall (seed 0, scenario 1000238). Inside the floor the
    stop check lets no static point come closer at all."""
    assert len(admitted_forward(0.0, 0.105)) > 0  # without a floor: one step forward from rest is "only 5 mm"
    assert len(admitted_forward(0.11, 0.105)) == 0
    # between the floor and the margin the hold check's per-point rule applies as before
    assert len(admitted_forward(0.11, 0.14)) > 0


def test_the_stop_check_admits_a_superset_of_the_hold_check() -> None:
    rng = np.random.default_rng(0)
    hold = SafetyShield(ACTIONS, ShieldParams(static_rule="hold"))
    stop = SafetyShield(ACTIONS, ShieldParams(static_rule="hold_or_stop"))
    more = 0
    for k in range(200):
        x, y, yaw = rng.uniform(1.0, 2.6), rng.uniform(-1.0, 1.0), rng.uniform(-math.pi, math.pi)
        v0, w0 = rng.uniform(0.0, 0.8), rng.uniform(-1.2, 1.2)
        scan = cast(WALL_AHEAD + [(-5.0, 1.4, 5.0, 1.4)], (x, y, yaw))
        a, _ = hold.admissible(scan, A_MIN, INC, v0, w0, (x, y, yaw), 0.1 * k)
        b, _ = stop.admissible(scan, A_MIN, INC, v0, w0, (x, y, yaw), 0.1 * k)
        assert not (a & ~b).any()
        more += int((b & ~a).sum())
    assert more > 0


def test_the_stop_check_is_validated() -> None:
    with pytest.raises(ValueError, match="static_rule"):
        ShieldParams(static_rule="brake")
    with pytest.raises(ValueError, match="stop_floor_m"):
        ShieldParams(stop_floor_m=-0.1)
    # a stop from 0.8 m/s at 1 m/s^2 does not fit in a 0.6 s horizon: a rollout still moving at its end is no
    # stop, so the stop check admits nothing the hold check does not
    short = dict(horizon_s=0.6, steps=6, ttc_min_s=0.5, ttc_moving_min_s=0.5)
    scan = cast(WALL_AHEAD, (2.35, 0.0, 0.0))
    a, _ = SafetyShield(ACTIONS, ShieldParams(static_rule="hold", **short)).admissible(scan, A_MIN, INC, 0.6, 0.0)
    b, _ = SafetyShield(ACTIONS, ShieldParams(static_rule="hold_or_stop", **short)).admissible(scan, A_MIN, INC,
                                                                                                0.6, 0.0)
    assert (a == b).all() and a.sum() == 17
    c, _ = SafetyShield(ACTIONS, ShieldParams(static_rule="hold_or_stop", ttc_min_s=0.5)).admissible(scan, A_MIN, INC,
                                                                                                      0.6, 0.0)
    assert c.all()  # with the 1 s horizon the same stops fit and admit every action
    cfg = RuntimeConfig()
    cfg.shield.static_rule = "brake"
    with pytest.raises(ConfigError, match="static_rule"):
        cfg.validate()


def test_the_fallback_can_keep_to_the_actions_clear_of_walls() -> None:
    """With ``fallback_walls_first``, a cycle in which a person predicted to sweep through the robot leaves no
    admissible action takes its least-bad action among those that the hold check admits against the walls
    alone, whenever there are any. Without it, least-bad fled a person at 0.8 m/s into a maze wall (seed 0,
    scenario 1000097). Random scenes: a wall ahead, one person walking at the robot; the walls-only mask is a
    second shield's, on the wall's scan alone (robot at rest in the odometry frame; the scan moves)."""
    rng = np.random.default_rng(3)
    walls_only = SafetyShield(ACTIONS, ShieldParams(track_moving=False, static_rule="hold"))
    falls = {False: 0, True: 0}
    outside = {False: 0, True: 0}
    for _ in range(200):
        d_wall = rng.uniform(0.55, 1.4)
        px, py = rng.uniform(-1.4, 1.4), rng.uniform(-1.2, 1.2)  # ahead, beside or behind
        speed = rng.uniform(0.8, 1.5)
        vx, vy = -px * speed / math.hypot(px, py), -py * speed / math.hypot(px, py)
        v0, w0 = rng.uniform(0.2, 0.8), rng.uniform(-0.6, 0.6)
        wall = wall_ahead(d_wall)
        ok_walls, _ = walls_only.admissible(wall, -math.pi, INC, v0, w0)
        for first in (False, True):
            sh = SafetyShield(ACTIONS, ShieldParams(fallback_walls_first=first, static_rule="hold"))
            for k in range(4):  # the tracker confirms the person after two cycles of motion
                scan = np.minimum(wall, disc_ranges(px + vx * 0.1 * (k - 3), py + vy * 0.1 * (k - 3), 0.25))
                ok, moving = sh.admissible(scan, -math.pi, INC, v0, w0, (0.0, 0.0, 0.0), 0.1 * k)
            if ok.any() or not moving or not ok_walls.any():
                continue
            falls[first] += 1
            outside[first] += int((sh.fallback_candidates() & ~ok_walls).any())
    # measured: 103 of the 200 scenes fall back, and in 8 of them the fallback without the option takes an
    # action that the walls rule out
    assert falls[True] >= 50 and falls[True] == falls[False]
    assert outside[True] == 0 and outside[False] > 0

"""The safety shield (hdlrm.runtime.control.shield) under hostile input: it must never crash the control loop on bad
input (a one-line ValueError at most, which the loop turns into a stop), never admit an action that drives into
what the scan shows, and bound the work one input causes.

The safety property is checked against a plain, slow reference written here (no shared code with the shield): an
admitted action's unicycle rollout, held for ttc_min_s (or, with static_rule "hold_or_stop", one step of it and
then a stop through one of the table's in-place turns), never comes within robot_radius_m of a scan beam that was
farther than robot_radius_m + margin_m. Beams are the raw ones (not the shield's pooled sectors); the tolerance is
what pooling moves a beam (half a sector's width at the largest range). Property tests: hypothesis with
derandomize=True (the same examples every run; SHIELD_PROPERTY_EXAMPLES=N for a longer search). Timings of
such inputs: bench/bench_shield_hostile.py.
"""

from __future__ import annotations

import math
import os
import warnings
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from helpers.loop_rig import goal_msg, make_rig, odom_msg, scan_msg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.control.shield import (
    MAX_TRACKED_SEGMENTS,
    SafetyShield,
    ShieldedPolicy,
    ShieldParams,
    VecShield,
)
from hdlrm.runtime.drivers.base import WheelOdometry

ACTIONS = [(0.0, -1.2), (0.0, 1.2)] + [(v, w) for v in (0.2, 0.4, 0.6, 0.8) for w in (-1.2, -0.6, 0.0, 0.6, 1.2)]
STRAIGHT = ACTIONS.index((0.8, 0.0))
R_MAX = 3.0  # the scenes' largest finite range (m)
PROPERTY = settings(derandomize=True, max_examples=int(os.environ.get("SHIELD_PROPERTY_EXAMPLES", "150")),
                    deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# --- the reference ----------------------------------------------------------------------------------------------
def _speed(v0: float, target: float, limit: float) -> float:
    return v0 + min(max(target - v0, -limit), limit)


def _path(vw: list[tuple[float, float]], dt: float) -> list[tuple[float, float]]:
    """Positions after each step: midpoint heading of the step, the step's speed over dt."""
    out, turned, x, y = [], 0.0, 0.0, 0.0
    for v, w in vw:
        turned += w
        heading = dt * (turned - 0.5 * w)
        x += dt * v * math.cos(heading)
        y += dt * v * math.sin(heading)
        out.append((x, y))
    return out


def hold_rollout(v0: float, w0: float, action: tuple[float, float], p: ShieldParams) -> list[tuple[float, float]]:
    dt = p.horizon_s / p.steps
    vw = [(_speed(v0, action[0], p.accel_max_mps2 * dt * k), _speed(w0, action[1], p.alpha_max_radps2 * dt * k))
          for k in range(1, p.steps + 1)]
    return _path(vw, dt)


def stop_rollouts(v0: float, w0: float, action: tuple[float, float], p: ShieldParams
                  ) -> list[tuple[list[tuple[float, float]], bool]]:
    """One step of ``action``, then v -> 0 and omega -> each in-place turn's at the limits: (path, at rest at the
    horizon's end) per in-place turn of the table."""
    dt = p.horizon_s / p.steps
    v1, w1 = _speed(v0, action[0], p.accel_max_mps2 * dt), _speed(w0, action[1], p.alpha_max_radps2 * dt)
    out = []
    for turn in [w for v, w in ACTIONS if v == 0.0]:
        vw = [(_speed(v1, 0.0, p.accel_max_mps2 * dt * k), _speed(w1, turn, p.alpha_max_radps2 * dt * k))
              for k in range(p.steps)]
        out.append((_path(vw, dt), vw[-1][0] == 0.0))
    return out


def clear_of(path: list[tuple[float, float]], pts: np.ndarray, distance: float) -> bool:
    return not len(pts) or all(float(np.hypot(pts[:, 0] - x, pts[:, 1] - y).min()) >= distance for x, y in path)


def unsafe_admitted(ok: np.ndarray, ranges: np.ndarray, angle_min: float, inc: float, v0: float, w0: float,
                    p: ShieldParams, tol: float) -> list[int]:
    """The admitted actions that drive within robot_radius_m - tol of a beam farther than radius + margin + tol."""
    r = np.asarray(ranges, dtype=np.float64)
    ang = angle_min + inc * np.arange(r.size)
    far = np.isfinite(r) & (r > p.robot_radius_m + p.margin_m + tol)
    pts = np.stack([r[far] * np.cos(ang[far]), r[far] * np.sin(ang[far])], axis=1)
    dt = p.horizon_s / p.steps
    bad = []
    for i in np.flatnonzero(ok):
        path = hold_rollout(v0, w0, ACTIONS[i], p)
        early = [xy for k, xy in enumerate(path) if dt * (k + 1) < p.ttc_min_s - 1e-9]
        if clear_of(early, pts, p.robot_radius_m - tol):
            continue
        stops = stop_rollouts(v0, w0, ACTIONS[i], p) if p.static_rule == "hold_or_stop" else []
        if any(rest and clear_of(sp, pts, p.robot_radius_m - tol) for sp, rest in stops):
            continue
        bad.append(int(i))
    return bad


def pooling_tolerance(n: int, p: ShieldParams) -> float:
    pool = n // p.bins if n >= p.bins and n % p.bins == 0 else 1
    return R_MAX * 0.5 * (pool - 1) * (2 * math.pi / n) + 1e-6


# --- scenes -----------------------------------------------------------------------------------------------------
@st.composite
def scenes(draw: Any) -> tuple[np.ndarray, float, float]:
    """(ranges, v0, w0): a full-circle scan of some objects (runs of beams at one range), with invalid beams."""
    n = draw(st.sampled_from([720, 721, 360, 180, 1440, 7, 1]))
    r = np.full(n, np.inf)
    for _ in range(draw(st.integers(1, 6))):
        start = draw(st.integers(0, n - 1))
        width = draw(st.integers(1, max(1, n // 12)))
        r[start: start + width] = draw(st.floats(0.25, R_MAX))
    special = draw(st.sampled_from([None, np.nan, -np.inf, 0.0, np.inf]))
    if special is not None:
        every = draw(st.integers(2, 9))
        r[draw(st.integers(0, every - 1))::every] = special
    v0 = draw(st.floats(-0.8, 2.5))
    w0 = draw(st.floats(-2.0, 2.0))
    return r.astype(draw(st.sampled_from([np.float32, np.float64]))), v0, w0


@PROPERTY
@given(scenes(), st.sampled_from(["hold", "hold_or_stop"]), st.booleans(), st.floats(0.0, 0.3))
def test_no_admitted_action_drives_into_a_scan_point(scene: tuple[np.ndarray, float, float], rule: str,
                                                     track: bool, margin: float) -> None:
    ranges, v0, w0 = scene
    p = ShieldParams(static_rule=rule, track_moving=track, margin_m=margin)
    sh = SafetyShield(ACTIONS, p)
    inc = 2 * math.pi / ranges.size
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no nan arithmetic on the way (inf * 0, nan comparisons)
        for k in range(2):  # a second cycle: the tracker has something to match
            ok, _ = sh.admissible(ranges, -math.pi, inc, v0, w0, (0.02 * k, 0.0, 0.0), 0.1 * k)
            d = sh.select(np.linspace(0.0, 1.0, len(ACTIONS)), ranges, -math.pi, inc, v0, w0, (0.02 * k, 0, 0), 0.1 * k)
    assert d.fallback or ok[d.action]
    assert not unsafe_admitted(ok, ranges, -math.pi, inc, v0, w0, p, pooling_tolerance(ranges.size, p))


# --- invalid beams do not hide their sector -----------------------------------------------------------------------
def _one_object(distance: float, fill: float | None = None, beams: int = 720) -> np.ndarray:
    """An object straight ahead (beam 360 of 720 from -pi) at ``distance``; ``fill``: the rest of its pooled
    sector (beams 360-363) reads that instead of nothing."""
    r = np.full(beams, np.inf, np.float32)
    r[360] = distance
    if fill is not None:
        r[361:364] = fill
    return r


@pytest.mark.parametrize("fill", [np.nan, -np.inf, 0.0, 0.005])
def test_an_invalid_beam_does_not_hide_an_object_in_its_sector(fill: float) -> None:
    # before: the sector's plain minimum was nan (no point: free space), -inf (nan points) or 0-1 cm (a point the
    # check grants 1 cm, so none): the wall at 0.45 m was gone and driving into it admitted
    inc = 2 * math.pi / 720
    for rule, distance, v0 in (("hold", 0.6, 0.3), ("hold_or_stop", 0.5, 0.5)):
        sh = SafetyShield(ACTIONS, ShieldParams(static_rule=rule, track_moving=False))
        plain, _ = sh.admissible(_one_object(distance), -math.pi, inc, v0, 0.0)
        assert plain.any() and not plain[STRAIGHT]
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            ok, _ = sh.admissible(_one_object(distance, fill), -math.pi, inc, v0, 0.0)
        assert np.array_equal(ok, plain)


@st.composite
def thin_objects_beside_invalid_beams(draw: Any) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(ranges as the loop hands them, the same without the invalid beams, v0, w0): 720 beams, thin objects one
    beam wide whose pooled sectors' other beams are invalid, which the loop puts at range_min (0.05-0.15 m)."""
    r = np.full(720, np.inf)
    for _ in range(draw(st.integers(1, 8))):
        sector = draw(st.integers(0, 179))
        r[4 * sector + draw(st.integers(0, 3))] = draw(st.floats(0.4, 1.2))
        for b in range(4):
            if math.isinf(r[4 * sector + b]) and draw(st.booleans()):
                r[4 * sector + b] = draw(st.sampled_from([0.05, 0.1, 0.15]))
    return r, np.where(r < 0.2, np.inf, r), draw(st.floats(0.3, 0.9)), draw(st.floats(-1.5, 1.5))


@PROPERTY
@given(thin_objects_beside_invalid_beams(), st.sampled_from(["hold", "hold_or_stop"]))
def test_a_point_inside_the_footprint_does_not_hide_its_sector(scene: tuple[np.ndarray, np.ndarray, float, float],
                                                                rule: str) -> None:
    # the sector's minimum is the range_min point, which only forbids coming closer to itself; before, an admitted
    # action could drive into the thin object beside it (10 of 3000 random scenes of this kind; the targeted case
    # above is one of them)
    ranges, objects, v0, w0 = scene
    p = ShieldParams(static_rule=rule, track_moving=False)
    inc = 2 * math.pi / 720
    ok, _ = SafetyShield(ACTIONS, p).admissible(ranges, -math.pi, inc, v0, w0)
    assert not unsafe_admitted(ok, objects, -math.pi, inc, v0, w0, p, pooling_tolerance(720, p))


def test_a_range_min_point_does_not_hide_a_thin_object_in_its_sector() -> None:
    # a post 0.5 m away at 42 degrees (beam 444), two invalid beams of its sector at range_min = 0.05 m, the robot at
    # 0.55 m/s turning towards it: before, the sector read 0.05 m and (0.8, 1.2) was admitted into the post
    r = np.full(720, np.inf)
    r[444], r[445], r[447] = 0.5, 0.05, 0.05
    post = np.where(r < 0.2, np.inf, r)
    inc = 2 * math.pi / 720
    for rule in ("hold", "hold_or_stop"):
        p = ShieldParams(static_rule=rule, track_moving=False)
        ok, _ = SafetyShield(ACTIONS, p).admissible(r, -math.pi, inc, 0.55, 0.9)
        assert not unsafe_admitted(ok, post, -math.pi, inc, 0.55, 0.9, p, pooling_tolerance(720, p))
        assert not ok[ACTIONS.index((0.8, 1.2))]
        alone, _ = SafetyShield(ACTIONS, p).admissible(post, -math.pi, inc, 0.55, 0.9)
        assert not (ok & ~alone).any()  # the range_min points add nothing the post alone would not forbid


def test_a_scan_of_nothing_valid_is_an_obstacle_at_the_sensor_not_an_error() -> None:
    inc = 2 * math.pi / 720
    for fill in (np.nan, -np.inf):
        sh = SafetyShield(ACTIONS, ShieldParams())
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            d = sh.select(np.zeros(len(ACTIONS)), np.full(720, fill), -math.pi, inc, 0.3, 0.0)
        assert 0 <= d.action < len(ACTIONS)


def test_a_measured_speed_above_the_table_keeps_the_points_its_rollout_reaches() -> None:
    # at 2.5 m/s (the table's top is 0.8) the straight rollout covers ~1.5 m within ttc_min_s; a wall at 1.6 m was
    # beyond the table's reach (1.2 m) and culled, so driving on was admitted
    inc = 2 * math.pi / 720
    ang = -math.pi + inc * np.arange(720)
    c = np.cos(ang)
    with np.errstate(divide="ignore"):
        wall = np.where(c > 0.05, 1.6 / c, np.inf)
    for rule in ("hold", "hold_or_stop"):
        p = ShieldParams(static_rule=rule, track_moving=False)
        ok, _ = SafetyShield(ACTIONS, p).admissible(wall, -math.pi, inc, 2.5, 0.0)
        assert not ok[STRAIGHT]
        assert not unsafe_admitted(ok, wall, -math.pi, inc, 2.5, 0.0, p, pooling_tolerance(720, p))


# --- bad input: one-line ValueErrors ------------------------------------------------------------------------------
def _select(sh: SafetyShield, **kw: Any) -> Any:
    args: dict[str, Any] = {"q": np.zeros(len(sh.actions)), "ranges": np.full(720, 2.0), "angle_min": -math.pi,
                            "angle_increment": 2 * math.pi / 720, "v0": 0.3, "w0": 0.0, "pose": (0.0, 0.0, 0.0),
                            "t": 0.0}
    args.update(kw)
    return sh.select(**args)


@pytest.mark.parametrize("bad", [
    {"v0": math.nan}, {"v0": math.inf}, {"w0": -math.inf}, {"w0": math.nan},
    {"pose": (math.nan, 0.0, 0.0)}, {"pose": (0.0, 0.0, math.inf)},
    {"angle_increment": 0.0}, {"angle_increment": math.nan}, {"angle_min": math.inf},
    {"ranges": np.zeros(0)}, {"ranges": np.full((1, 720), 2.0)}, {"ranges": np.full(720, 2.0 + 0j)},
    {"q": np.zeros(3)}, {"q": np.zeros(30)},
])
def test_bad_input_raises_one_line_value_error(bad: dict[str, Any]) -> None:
    # before: nan velocities admitted every action (nan rollouts violate nothing), nan angles made every point
    # vanish, a long q indexed past the table (IndexError), the rest raised numpy's own messages
    sh = SafetyShield(ACTIONS, ShieldParams())
    with pytest.raises(ValueError, match=r"^shield: ") as e:
        _select(sh, **bad)
    assert "\n" not in str(e.value)
    assert _select(sh).action >= 0  # and the shield still works after it


@pytest.mark.parametrize("table", [[(math.nan, 0.0), (0.0, 1.0)], [(0.5, math.inf)], []])
def test_a_non_finite_or_empty_action_table_is_refused(table: list[tuple[float, float]]) -> None:
    with pytest.raises(ValueError, match=r"^shield: "):
        SafetyShield(table, ShieldParams())


@pytest.mark.parametrize("q", [np.full(len(ACTIONS), np.nan), np.full(len(ACTIONS), np.inf),
                               np.full(len(ACTIONS), -np.inf)])
def test_non_finite_q_values_still_choose_an_admissible_action(q: np.ndarray) -> None:
    sh = SafetyShield(ACTIONS, ShieldParams(track_moving=False))
    r = _one_object(0.5)
    d = _select(sh, q=q, ranges=r, v0=0.5)
    ok, _ = sh.admissible(r, -math.pi, 2 * math.pi / 720, 0.5, 0.0)
    assert not ok.all() and ok[d.action] and not d.fallback


@pytest.mark.parametrize("beams", [1, 2, 7, 179, 181, 360, 719, 721, 5000])
@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.int32, np.uint8])
def test_any_beam_count_and_dtype_decides(beams: int, dtype: Any) -> None:
    r = np.full(2 * beams, 40, dtype=dtype)[::2]  # non-contiguous
    r[: max(1, beams // 8)] = 1
    for inc in (2 * math.pi / beams, -2 * math.pi / beams, 1e3):
        d = _select(SafetyShield(ACTIONS, ShieldParams()), ranges=r, angle_increment=inc, angle_min=7.5)
        assert 0 <= d.action < len(ACTIONS)


def test_select_one_reads_a_one_dimensional_scan_whole() -> None:
    # before: np.asarray(obs["ranges"])[0] of a (beams,) scan was its first beam, taken for a scan of one beam
    r = _one_object(0.5)
    obs = {"ranges": r, "angle_min": -math.pi, "angle_increment": 2 * math.pi / 720, "pose": [[0.0, 0.0, 0.0]],
           "velocity": [[0.5, 0.0]], "t": 0.0}
    q = np.zeros(len(ACTIONS))
    q[STRAIGHT] = 1.0
    flat = VecShield(ACTIONS, ShieldParams(track_moving=False)).select_one(obs, q)
    batch = VecShield(ACTIONS, ShieldParams(track_moving=False)).select_one({**obs, "ranges": r[None]}, q)
    assert flat == batch and flat.action != STRAIGHT
    with pytest.raises(ValueError, match="select_one"):
        VecShield(ACTIONS, ShieldParams()).select_one({**obs, "ranges": np.stack([r, r])}, q)


class _FixedQ:
    """A Q-policy stand-in returning the Q-values it is given."""

    def __init__(self, q: np.ndarray) -> None:
        self.meta = SimpleNamespace(actions=ACTIONS, control_period_s=0.1, image=None)
        self.q = q

    def q_values(self, scan: Any, state: Any, image: Any = None) -> np.ndarray:
        return self.q


@pytest.mark.parametrize("shape", [(len(ACTIONS),), (1, 3), (1, len(ACTIONS) + 1), (2, 5)])
def test_shielded_policy_refuses_q_values_of_another_shape(shape: tuple[int, ...]) -> None:
    # before: a (A,) row was taken for A robots, (N, A') broadcast against the table or raised numpy's message
    obs = {"scan": None, "state": None, "ranges": np.full((1, 720), 2.0), "angle_min": -math.pi,
           "angle_increment": 2 * math.pi / 720, "pose": np.zeros((1, 3)), "velocity": np.zeros((1, 2)), "t": 0.0}
    policy = ShieldedPolicy(_FixedQ(np.zeros(shape)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^shield: Q-values of shape"):
        policy.act(obs)
    policy.inner.q = np.zeros((1, len(ACTIONS)))  # type: ignore[attr-defined]
    assert 0 <= int(policy.act(obs).index[0]) < len(ACTIONS)


# --- time and the tracker ------------------------------------------------------------------------------------------
def _person(k: int, x0: float = 2.0, vy: float = 1.0) -> np.ndarray:
    """720 beams: a 0.25 m disc at (x0, -1 + vy * 0.1 k) seen from the origin, nothing else."""
    ang = -math.pi + 2 * math.pi / 720 * np.arange(720)
    cx, cy = x0, -1.0 + vy * 0.1 * k
    proj = np.cos(ang) * cx + np.sin(ang) * cy
    disc = proj**2 - (cx * cx + cy * cy) + 0.25**2
    with np.errstate(invalid="ignore"):
        r = np.where((disc >= 0) & (proj > 0), proj - np.sqrt(np.maximum(disc, 0.0)), np.inf)
    return r


@pytest.mark.parametrize("t_bad", [math.nan, -5.0, 0.3, 1e9, math.inf])
def test_time_going_wrong_restarts_the_tracks_and_recovers(t_bad: float) -> None:
    sh = SafetyShield(ACTIONS, ShieldParams())
    inc = 2 * math.pi / 720
    moving = [sh.admissible(_person(k), -math.pi, inc, 0.0, 0.0, (0, 0, 0), 0.1 * k)[1] for k in range(4)]
    assert moving[-1] == 1
    t_prev = 0.3  # the last good cycle; t_bad == t_prev repeats it
    assert sh.admissible(_person(4), -math.pi, inc, 0.0, 0.0, (0, 0, 0), t_bad)[1] == 0  # no stale velocity
    later = [sh.admissible(_person(k), -math.pi, inc, 0.0, 0.0, (0, 0, 0), t_prev + 0.1 * (k - 3))[1]
             for k in range(5, 10)]
    assert later[-1] == 1  # tracked again from fresh cycle times


def test_many_small_segments_are_bounded_work() -> None:
    # 8192 beams (inputs.scan_max_beams) cut into two-beam segments: 4096 candidate people, matched pairwise
    # (before: ~0.7 s for the first match, ~130 ms a cycle; bench/bench_shield_hostile.py)
    n = 8192
    r = np.where((np.arange(n) // 2) % 2 == 0, 1.0, 1.3)
    sh = SafetyShield(ACTIONS, ShieldParams())
    for k in range(3):
        _select(sh, ranges=r, angle_increment=2 * math.pi / n, pose=(0.03 * k, 0.0, 0.0), t=0.1 * k)
    assert 0 < len(sh._prev_c) <= MAX_TRACKED_SEGMENTS
    kept = np.abs(np.array(sh._prev_c) - 0.06)  # the nearest candidates are the ones kept (odometry frame)
    assert kept.max() < 1.3


# --- ShieldParams at the limits of their ranges --------------------------------------------------------------------
LIMITS: dict[str, list[Any]] = {
    "robot_radius_m": [0.01, 2.0], "accel_max_mps2": [0.05, 20.0], "alpha_max_radps2": [0.1, 50.0],
    "horizon_s": [0.1, 1.0, 5.0], "steps": [1, 50], "margin_m": [0.0, 1.0], "ttc_min_s": [0.0, 0.1, 1.0, 5.0],
    "ttc_moving_min_s": [0.0, 0.1, 1.0], "bins": [8, 4096], "segment_jump_m": [0.01, 2.0], "max_width_m": [0.1, 5.0],
    "gate_m": [0.05, 2.0], "min_speed_mps": [0.0, 0.15], "max_speed_mps": [0.2, 10.0],
    "velocity_smoothing": [0.0, 0.95], "min_segment_sectors": [1, 64], "confirm_cycles": [1, 10],
    "moving_margin_scale": [0.0, 1.0], "stop_floor_m": [0.0, 1.0], "fallback": ["least_bad", "max_clearance",
                                                                                  "brake_turn"],
    "fallback_ties": ["q", "clearance"], "moving_rule": ["hold", "passive", "hold_then_passive"],
    "static_rule": ["hold", "hold_or_stop"],
}


@PROPERTY
@given(st.fixed_dictionaries({k: st.sampled_from(v) for k, v in LIMITS.items()}),
       st.sampled_from([ACTIONS, [(0.5, 0.0)], [(0.5, 0.0), (0.5, 1.0)], [(-0.5, 0.0), (0.0, 1.0), (0.5, 0.0)],
                        [(0.5, 0.0)] * 4, [(v, w) for v in np.linspace(-0.5, 0.8, 20) for w in (-1.0, 0.0, 1.0)]]),
       st.integers(0, 2**31 - 1))
def test_params_at_their_limits_and_odd_tables_decide(kw: dict[str, Any], table: list[tuple[float, float]],
                                                      seed: int) -> None:
    try:
        p = ShieldParams(**kw)
        sh = SafetyShield(table, p)
    except ValueError as e:  # a documented refusal (e.g. a passive rule whose horizon cannot stop)
        assert str(e).startswith("shield.") and "\n" not in str(e)
        return
    rng = np.random.default_rng(seed)
    n = int(rng.choice([720, 721, 7]))
    q = rng.normal(size=len(table))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k in range(3):
            r = np.where(rng.random(n) < 0.3, rng.uniform(0.05, 3.0, n), np.inf)
            d = sh.select(q, r, -math.pi, 2 * math.pi / n, float(rng.uniform(-1, 2)), float(rng.uniform(-2, 2)),
                          (0.05 * k, 0.0, 0.1 * k), 0.1 * k)
            assert -1 <= d.action < len(table) and math.isfinite(d.v) and math.isfinite(d.omega)
            steps = sh.steps_clear
            assert steps.shape == (len(table),) and (steps >= 0).all() and (steps <= p.steps).all()
            assert not np.isnan(sh.min_clearance).any()


# --- the runtime loop when the shield raises -----------------------------------------------------------------------
def test_the_loop_stops_and_counts_when_the_shield_raises(tmp_path: Any, monkeypatch: Any) -> None:
    r = make_rig(tmp_path)
    try:
        assert isinstance(r.loop.shield, ShieldedPolicy)
        r.loop.on_goal(goal_msg(5.0, 0.0))
        assert r.step().v == 0.4

        def refuse(*_a: Any, **_k: Any) -> Any:
            raise ValueError("shield: non-finite measured velocity (nan, 0.0) or pose (0.0, 0.0, 0.0)")

        monkeypatch.setattr(SafetyShield, "select", refuse)
        for _ in range(3):
            res = r.step()  # nothing escapes
            assert res.reasons == ["cycle_error"] and (res.v, res.omega) == (0.0, 0.0)
        assert r.wheel_vel() == (0.0, 0.0)
        st_ = r.loop.status()
        assert st_["rejected_by_kind"]["scan/cycle_error"] == 3 and "non-finite" in st_["last_rejection"]
        monkeypatch.undo()
        assert r.step().v == 0.4
    finally:
        r.close()


def test_the_loop_feeds_the_shield_no_nan_wheel_odometry(tmp_path: Any) -> None:
    # before: a nan encoder velocity off the CAN bus went into the policy's state and the shield's rollouts
    cfg = RuntimeConfig()
    cfg.odometry.source = "wheels"
    r = make_rig(tmp_path, cfg)
    try:
        r.loop.on_goal(goal_msg(5.0, 0.0))
        for n in (0, 1):
            r.nodes.send_encoder(n, 0.0)
        r.clock.t += 0.03
        r.loop.tick()
        assert r.loop.on_scan(scan_msg()).v == 0.4
        for n in (0, 1):
            r.nodes.send_encoder(n, math.nan)
        r.clock.t += 0.03
        r.loop.tick()
        # the driver refuses the nan frames (malformed, counted); the loop goes on with the last valid estimate
        assert all(h["malformed_frames"] == 1 for h in r.loop.motors.health()["nodes"].values())
        res = r.loop.on_scan(scan_msg())
        assert res.v == 0.4 and not res.reasons
        # a driver that hands out a non-finite estimate all the same: no odometry, the cycle stops
        bad = WheelOdometry(0.0, 0.0, 0.0, math.nan, 0.0, r.clock.t)
        r.loop.motors.wheel_odometry = lambda: bad
        res = r.loop.on_scan(scan_msg())
        assert res.reasons == ["no_odom"] and (res.v, res.omega) == (0.0, 0.0)
        assert r.loop.status()["rejected_by_kind"].get("scan/cycle_error", 0) == 0
    finally:
        r.close()


def test_the_loop_with_invalid_beams_and_range_min_zero_keeps_the_object(tmp_path: Any) -> None:
    # the loop turns invalid beams into range_min points (0 here); one in a pooled sector (4 beams) hid the object
    # the sector's other beam shows, and the shield admitted driving on into it
    r = make_rig(tmp_path, prefer=(0.8, 0.0))
    try:
        r.loop.on_goal(goal_msg(5.0, 0.0))
        scan = scan_msg(n=720, range_min=0.0)
        ranges = np.array(scan.ranges, dtype=np.float32)
        ranges[360] = 0.45  # straight ahead (angle_min -pi)
        ranges[361:364] = np.nan  # the rest of its sector: invalid
        scan.ranges = ranges
        results = [r.step(scan=scan, odom=odom_msg(v=0.6)) for _ in range(2)]
        assert r.loop.shield is not None and r.loop.shield.overrides >= 1
        assert all((res.v_policy, res.omega_policy) != (0.8, 0.0) for res in results)
        clean = [r.step(odom=odom_msg(v=0.6)) for _ in range(2)]  # nothing there: the policy's action passes
        assert (clean[-1].v_policy, clean[-1].omega_policy) == (0.8, 0.0)
    finally:
        r.close()

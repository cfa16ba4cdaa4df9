"""The safety shield's decisions against a stored record (tests/runtime/data/shield_golden.npz).

The shield's cycle is tuned for speed (culls, buffers, reused rollouts, early returns; runtime/control/shield.py);
none of that may change a decision. The record holds, for scans of a small scene (walls, a box, people walking
through it, a robot that drives, curves into a wall, stops and turns on the spot) and for several ShieldParams
variants, everything the shield decides per cycle: the admissible mask, the number of tracked movers, select()'s
ShieldDecision, the candidates (escape or the fallback's), steps_clear and the clearances. It was written by the
cycle before the speed-up (commit 6d9bff2); a change that alters a decision fails here.

The scenes are built here (no simulator), ranges rounded to the millimetre so that the inputs do not depend on the
platform's last bits. A deliberate change of the shield's behaviour regenerates the record:

    .venv/bin/python tests/runtime/test_shield_equivalence.py --regenerate
"""

from __future__ import annotations

import math
import sys
from dataclasses import astuple, fields
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import numpy as np

GOLDEN = Path(__file__).parent / "data" / "shield_golden.npz"
ACTIONS = [(0.0, -1.2), (0.0, 1.2)] + [(v, w) for v in (0.2, 0.4, 0.6, 0.8) for w in (-1.2, -0.6, 0.0, 0.6, 1.2)]
VARIANTS: list[dict[str, Any]] = [
    {}, {"fallback": "max_clearance"}, {"fallback": "brake_turn"}, {"moving_rule": "passive"},
    {"moving_rule": "hold_then_passive"}, {"moving_margin_scale": 0.5}, {"foreground_only": True},
    {"moving_points_static": False}, {"escape": False}, {"track_moving": False}, {"hold_turn": False},
    # the edges of the step counts (the static check over the whole horizon, no moving check; no static check)
    # and other sector layouts (240 sectors: 720 beams pooled by 3, 360 and 540 beams not pooled)
    {"ttc_min_s": 1.0, "ttc_moving_min_s": 0.0, "bins": 240}, {"ttc_min_s": 0.0, "steps": 8},
]
CLEARANCE_VARIANT = 1  # VARIANTS[1]: fallback max_clearance
#: Keys added after the record was written, at the values it was written with (the record's defaults).
RECORDED_AS: dict[str, Any] = {"fallback_ties": "q", "static_rule": "hold", "fallback_walls_first": False}


def recorded_params(shield: ModuleType, kw: dict[str, Any]) -> Any:
    """``shield.ShieldParams(**kw)`` with the record's values of the keys added since (a module without them, the
    code the record was made with, takes kw as it is)."""
    names = {f.name for f in fields(shield.ShieldParams)}
    return shield.ShieldParams(**{**{k: v for k, v in RECORDED_AS.items() if k in names}, **kw})

# the scene: a 9 x 7 m room, an inner wall, a box, five people walking straight and turning back at the walls
WALLS = np.array([[-4.5, -3.5, 4.5, -3.5], [4.5, -3.5, 4.5, 3.5], [4.5, 3.5, -4.5, 3.5], [-4.5, 3.5, -4.5, -3.5],
                  [-1.0, 0.8, 2.5, 0.8],
                  [1.0, -2.0, 1.6, -2.0], [1.6, -2.0, 1.6, -1.4], [1.6, -1.4, 1.0, -1.4], [1.0, -1.4, 1.0, -2.0]])
PEOPLE_START = np.array([[3.0, -2.8], [-3.5, -1.0], [0.5, 2.5], [2.8, -0.5], [-2.0, 2.2]])
PEOPLE_VEL = np.array([[-1.0, 0.3], [0.9, 0.2], [0.2, -1.1], [-0.4, -0.8], [1.2, 0.0]])
PEOPLE_RADIUS = 0.25


def cast(pose: tuple[float, float, float], people: np.ndarray, beams: int) -> np.ndarray:
    """Ranges (beams,) from ``pose`` over a full circle starting at -pi, +inf beyond 8 m."""
    x, y, yaw = pose
    ang = yaw - math.pi + 2 * math.pi / beams * np.arange(beams)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (B, 2)
    best = np.full(beams, np.inf)
    a, b = WALLS[:, :2] - (x, y), WALLS[:, 2:] - WALLS[:, :2]  # segment start rel. robot, direction
    den = d[:, :1] * b[:, 1] - d[:, 1:] * b[:, 0]  # (B, S)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / den
        u = (a[:, 0] * d[:, 1:] - a[:, 1] * d[:, :1]) / den
    hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
    c = people - (x, y)  # (P, 2)
    proj = d @ c.T  # (B, P)
    disc = proj**2 - (c**2).sum(axis=1) + PEOPLE_RADIUS**2
    with np.errstate(invalid="ignore"):
        t_disc = np.where((disc >= 0) & (proj > 0), proj - np.sqrt(np.maximum(disc, 0.0)), np.inf)
    best = np.minimum(best, t_disc.min(axis=1))
    best = np.where(best <= 8.0, np.round(best * 1000.0) / 1000.0, np.inf)
    return best.astype(np.float32)


def scenes() -> list[tuple[np.ndarray, tuple[float, float, float], float, float, float, int]]:
    """(ranges, pose, t, v0, w0, reset) per cycle: six runs of the robot through the room (random draws are
    uniform doubles only, the stream numpy keeps from version to version)."""
    rng = np.random.default_rng(20261217)
    out = []
    # (start pose, per-step forward m, per-step turn rad, measured-velocity mode, beams)
    runs = [((-3.0, -2.5, 0.3), 0.06, 0.0, "steady", 720),   # drives across, people pass
            ((-1.0, 0.1, 0.0), 0.08, 0.06, "noisy", 720),     # curves into the inner wall: fallback, escape
            ((2.0, -1.7, 3.1), 0.0, 0.12, "rest", 720),       # next to the box, turning on the spot
            ((0.0, -3.0, 1.5), 0.09, -0.04, "alternate", 360),  # towards the box, a 360-beam LiDAR
            ((-4.19, -2.0, 1.2), 0.005, 0.0, "slow", 720),  # inside the margin of a wall, heading away: escape
            ((-3.9, 1.5, 2.3), 0.012, 0.0, "slow", 540)]  # creeps up to a wall at an angle (540 beams: pooled by 3)
    for run, ((x, y, yaw), step, turn, mode, beams) in enumerate(runs):
        people = PEOPLE_START + 0.3 * run
        vel = PEOPLE_VEL.copy()
        t = 0.0
        for k in range(45):
            if mode == "steady":
                v0, w0 = 0.6, 0.0  # repeats: the rollouts are reused
            elif mode == "noisy":
                v0, w0 = 0.78 + 0.04 * float(rng.random()), 0.55 + 0.1 * float(rng.random())
            elif mode == "rest":
                v0, w0 = 0.0, (0.0 if k % 3 else -0.0)
            elif mode == "slow":
                v0, w0 = 0.2, 0.0
            else:
                v0, w0 = (0.9, 0.4) if k % 2 else (0.2, -0.4)  # two velocities in turn
            r = cast((x, y, yaw), people, beams)
            if k % 11 == 5:  # invalid beams the runtime loop turned into points at range_min
                r[(rng.random(3) * beams).astype(int)] = 0.12
            if k == 30:
                r = r.astype(np.float64)  # a float64 scan
            out.append((r, (x, y, yaw), t, v0, w0, int(k == 0)))
            people = people + 0.1 * vel
            vel = np.where(np.abs(people) > (4.0, 3.0), -vel, vel)
            x, y, yaw = x + step * math.cos(yaw), y + step * math.sin(yaw), yaw + turn
            t += 0.7 if k == 20 else 0.1  # one gap longer than the tracks' age limit
    return out


def record(shield: ModuleType) -> dict[str, np.ndarray]:
    """Every output of ``shield`` (a module with the runtime shield's API) over :func:`scenes`, per variant."""
    data = scenes()
    n_a = len(ACTIONS)
    keys = ["ok", "cand", "decision", "steps_clear", "min_clearance", "static_min_clearance"]
    out: dict[str, list[Any]] = {k: [] for k in keys}
    for kw in VARIANTS:
        params = recorded_params(shield, kw)
        selecting, checking = shield.SafetyShield(ACTIONS, params), shield.SafetyShield(ACTIONS, params)
        q_rng = np.random.default_rng(7)
        for r, pose, t, v0, w0, reset in data:
            if reset:
                selecting.reset()
                checking.reset()
            q = q_rng.random(n_a)
            inc = 2 * math.pi / r.size
            d = selecting.select(q, r, -math.pi, inc, v0, w0, pose, t)
            ok, n_moving = checking.admissible(r, -math.pi, inc, v0, w0, pose, t)
            cand = checking.escape(ok) if ok.any() else checking.fallback_candidates()
            out["ok"].append(ok)
            out["cand"].append(cand)
            out["decision"].append([*astuple(d), n_moving])
            out["steps_clear"].append(checking.steps_clear)
            out["min_clearance"].append(checking.min_clearance)
            out["static_min_clearance"].append(checking._static_min_clearance)
    shape = (len(VARIANTS), len(data))
    return {"ok": np.array(out["ok"]).reshape(*shape, n_a), "cand": np.array(out["cand"]).reshape(*shape, n_a),
            "decision": np.array(out["decision"], dtype=np.float64).reshape(*shape, -1),
            "steps_clear": np.array(out["steps_clear"], dtype=np.int8).reshape(*shape, n_a),
            # the clearances of the max_clearance variant only (they decide there; 8 bytes each do not compress)
            "min_clearance": np.array(out["min_clearance"]).reshape(*shape, n_a)[CLEARANCE_VARIANT],
            "static_min_clearance": np.array(out["static_min_clearance"]).reshape(*shape, n_a)[CLEARANCE_VARIANT]}


def test_the_shield_decides_as_recorded() -> None:
    from hdlrm.runtime.control import shield

    golden = np.load(GOLDEN)
    got = record(shield)
    for key in ("ok", "cand", "decision", "steps_clear"):  # decisions: exactly
        diff = np.argwhere(np.any(got[key] != golden[key], axis=-1))
        assert not len(diff), f"{key} differs in {len(diff)} cycles, first (variant, cycle): {diff[:5].tolist()}"
    for key in ("min_clearance", "static_min_clearance"):  # floats: to rounding (another BLAS, another CPU)
        np.testing.assert_allclose(got[key], golden[key], rtol=0, atol=1e-12, err_msg=key)
    # the record covers what it is for: fallbacks, escapes, tracked movers, the passive rule's own decisions
    ok, cand, dec = golden["ok"], golden["cand"], golden["decision"]
    assert (~ok.any(axis=-1)).sum(axis=1).min() >= 5  # every variant has fallback cycles
    assert ((cand != ok) & ok.any(axis=-1, keepdims=True)).any(axis=-1)[0].sum() >= 3  # escape narrowed
    assert (dec[0, :, -1] > 0).sum() >= 20  # cycles with tracked movers
    assert (ok[3] != ok[0]).any()  # the passive rule decides differently somewhere


class _FixedQ:
    """A Q-policy stand-in: the action table, the control period, and the Q-values it is given."""

    def __init__(self) -> None:
        self.meta = SimpleNamespace(actions=ACTIONS, control_period_s=0.1, image=None)
        self.q = np.zeros((1, len(ACTIONS)))

    def q_values(self, scan: Any, state: Any, image: Any = None) -> np.ndarray:
        return self.q


def test_one_robot_policy_decides_as_the_batch_path() -> None:
    """ShieldedPolicy.act for one robot (the runtime) goes through VecShield.select_one; it must choose what
    VecShield.admissible + candidates + choose choose, and count the same overrides and fallbacks."""
    from hdlrm.runtime.control.shield import ShieldedPolicy, ShieldParams, VecShield

    q_rng = np.random.default_rng(11)
    for kw in ({}, {"fallback": "brake_turn", "moving_rule": "hold_then_passive"}, {"hold_turn": False}):
        params = ShieldParams(**kw)
        inner = _FixedQ()
        policy, batch = ShieldedPolicy(inner, params), VecShield(ACTIONS, params, 1, period_s=0.1)  # type: ignore[arg-type]
        fallbacks = overrides = 0
        for k, (r, pose, t, v0, w0, reset) in enumerate(scenes()):
            if reset:
                policy.reset_tracks()
                batch.reset_tracks()
            inner.q = q_rng.random((1, len(ACTIONS)))
            obs = {"ranges": r[None], "angle_min": -math.pi, "angle_increment": 2 * math.pi / r.size,
                   "pose": np.array([pose]), "velocity": np.array([[v0, w0]]), "scan": None, "state": None}
            if k % 7:  # and now and then without the cycle time (the calls count control periods)
                obs["t"] = t
            a = policy.act(obs)
            ok = batch.admissible(obs)
            idx = VecShield.choose(inner.q, batch.candidates(ok, inner.q))
            assert a.index is not None and a.index.tolist() == idx.tolist() and a.index.dtype == np.int64
            chosen = ACTIONS[int(idx[0])] if idx[0] >= 0 else (0.0, 0.0)
            assert (a.v.tolist(), a.omega.tolist()) == ([chosen[0]], [chosen[1]])
            assert policy.vec.n_moving.tolist() == batch.n_moving.tolist()
            fallbacks += int(not ok.any())
            overrides += int(idx[0] != inner.q.argmax())
        assert policy.stats() == {"decisions": k + 1, "overrides": overrides, "fallbacks": fallbacks}
        assert fallbacks > 0 and overrides > 0


if __name__ == "__main__":
    if sys.argv[1:] != ["--regenerate"]:
        sys.exit(__doc__)
    from hdlrm.runtime.control import shield as current

    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, **record(current))
    print(f"wrote {GOLDEN}")

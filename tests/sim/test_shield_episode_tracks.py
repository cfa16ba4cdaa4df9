"""The shield's obstacle tracks and episodes: the fast evaluation resets an env's tracks whenever its episode
changes (not only on a pose jump), VecShield.reset_tracks takes a mask or indices, and tracks age out after
TRACK_MAX_AGE_S, so a long stop leaves no stale velocity."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hdlrm.runtime.control.shield import TRACK_MAX_AGE_S, SafetyShield, ShieldedPolicy, ShieldParams, VecShield
from hdlrm.sim_bridge.evaluation.cli import make_eval_policy, run_fast
from hdlrm.sim_bridge.fast.vec_env import VecNavSim

SHIPPED = Path(__file__).resolve().parents[2] / "deploy" / "policy.onnx"
ACTIONS = [(0.0, -1.2), (0.0, 1.2)] + [(v, w) for v in (0.2, 0.4, 0.6) for w in (-0.6, 0.0, 0.6)]
N = 720
INC = 2 * math.pi / N
ANG = -math.pi + INC * np.arange(N)


def disc_ranges(cx: float, cy: float, radius: float = 0.25) -> np.ndarray:
    """Ranges of one disc (a person) seen from a robot at the origin facing +x."""
    ux, uy = np.cos(ANG), np.sin(ANG)
    b = ux * cx + uy * cy
    disc = b * b - (cx * cx + cy * cy - radius * radius)
    t = b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf).astype(np.float32)


def batch(xs: list[float]) -> dict[str, Any]:
    """One VecShield observation: robot i at the origin, standing, a person at (xs[i], 0)."""
    n = len(xs)
    return {"ranges": np.stack([disc_ranges(x, 0.0) for x in xs]), "pose": np.zeros((n, 3)),
            "velocity": np.zeros((n, 2)), "angle_min": -math.pi, "angle_increment": INC}


def test_a_track_older_than_the_bound_leaves_no_stale_velocity() -> None:
    """A person walks toward the robot for one cycle and then stands: right after, the smoothed velocity still
    says 'moving' (the tracker's low-pass); after a stop longer than TRACK_MAX_AGE_S it says nothing."""
    def walk_then_stand(gap_s: float) -> int:
        sh = SafetyShield(ACTIONS, ShieldParams(confirm_cycles=1))  # moving after one matched cycle
        sh.admissible(disc_ranges(2.0, 0.0), -math.pi, INC, 0.0, 0.0, (0.0, 0.0, 0.0), 0.0)
        _, moving = sh.admissible(disc_ranges(1.9, 0.0), -math.pi, INC, 0.0, 0.0, (0.0, 0.0, 0.0), 0.1)
        assert moving == 1  # 1 m/s toward the robot, low-passed
        _, moving = sh.admissible(disc_ranges(1.9, 0.0), -math.pi, INC, 0.0, 0.0, (0.0, 0.0, 0.0), 0.1 + gap_s)
        return moving

    assert walk_then_stand(0.1) == 1  # one cycle later: half the old velocity remains (0.25 m/s > min speed)
    assert walk_then_stand(TRACK_MAX_AGE_S + 0.1) == 0  # the shield skipped for longer: new tracks
    assert walk_then_stand(5.0) == 0


def test_reset_tracks_takes_indices_or_a_mask() -> None:
    for rows in ([1], np.array([1]), np.array([False, True, False])):
        vec = VecShield(ACTIONS, ShieldParams(confirm_cycles=1), n_robots=3, period_s=0.1)  # one cycle: moving
        vec.admissible(batch([2.0, 2.0, 2.0]))
        vec.reset_tracks(rows)  # robot 1 started a new episode (same pose: no jump)
        vec.admissible(batch([1.9, 1.9, 1.9]))
        assert vec.n_moving.tolist() == [1, 0, 1], rows


class _Spy:
    """Per vector step: which envs' episodes changed, and which rows the policy was told to reset."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch):
        self.changed: list[np.ndarray] = []
        self.reset: list[np.ndarray] = []
        step, reset_tracks = VecNavSim.step_velocity, ShieldedPolicy.reset_tracks
        spy = self

        def step_velocity(sim: VecNavSim, v: np.ndarray, w: np.ndarray) -> Any:
            before = sim.ep_seed.copy()
            out = step(sim, v, w)
            spy.changed.append(sim.ep_seed != before)
            spy.reset.append(np.zeros(sim.n_envs, bool))
            return out

        def record_reset(policy: ShieldedPolicy, rows: Any = None) -> None:
            mask = np.ones(len(policy.vec.shields), bool) if rows is None else np.zeros(len(policy.vec.shields), bool)
            if rows is not None:
                mask[np.flatnonzero(rows) if np.asarray(rows).dtype == bool else np.asarray(rows)] = True
            if spy.reset:
                spy.reset[-1] |= mask
            reset_tracks(policy, rows)

        monkeypatch.setattr(VecNavSim, "step_velocity", step_velocity)
        monkeypatch.setattr(ShieldedPolicy, "reset_tracks", record_reset)


@pytest.mark.skipif(not SHIPPED.is_file(), reason="deploy/policy.onnx is not in the tree")
def test_fast_evaluation_resets_the_tracks_of_every_env_whose_episode_changed(monkeypatch: pytest.MonkeyPatch) -> None:
    spy = _Spy(monkeypatch)
    policy = make_eval_policy(str(SHIPPED), "circle_crossing", shield=True)
    recs, _ = run_fast(policy, "circle_crossing", 5, seed=3, n_envs=2)
    assert len(recs) == 5
    changed, reset = np.array(spy.changed), np.array(spy.reset)
    assert changed.sum() >= 5  # every episode that ended (5 or more) started a new one in its slot
    assert np.array_equal(reset, changed)  # exactly those envs, right after the step that ended their episode

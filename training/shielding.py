"""Shielded training (issue 12): the runtime's safety shield while collecting, and optionally in the targets.

``HDLRMConfig.shield_training``:

* ``"off"``: plain epsilon-greedy DQN.
* ``"act"``: every action the agent takes goes through :class:`hdlrm.runtime.control.shield.VecShield`, the
  code the runtime and ``hdlrm-eval --shield on`` run, with the same parameters (the ``[shield]`` defaults
  with the simulated robot's radius and acceleration limits), one shield per env: greedy = the best-Q
  action among the shield's candidates (the admissible actions, or its fallback's when none is admissible),
  exploration = a uniformly random candidate. Periodic validation acts the same way, because the policy is
  meant to run behind the shield and its Q-values of actions the shield never let it take are untrained.
* ``"act_and_target"``: also the Bellman target's argmax over s' is taken among the shield's candidates at
  s' (what the shield would let the greedy policy do there). The candidates are stored with every
  transition in the replay buffer as the observation key :data:`MASK_KEY`. For an episode that ended by
  the time limit, s' is its last observation, which the shield never saw: its mask is all actions.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.runtime.control.shield import VecShield

#: Observation key of the (A,) bool candidate mask in the replay buffer ("act_and_target").
MASK_KEY = "shield_mask"


class TrainingShield:
    """The shields of a vector environment's robots, run once per env step on its raw observation."""

    def __init__(self, env: Any, actions: Any, period_s: float, fraction: float = 1.0):
        """``fraction``: the first round(fraction x n_envs) envs act through the shield; the others are free
        (every action a candidate: plain epsilon-greedy; HDLRMConfig.shield_training_fraction)."""
        raw, robot = getattr(env, "raw_observation", None), getattr(env, "robot", None)
        if not callable(raw) or robot is None:
            raise ConfigError("shield_training needs an environment with raw_observation() and robot (the fast "
                              "simulator)")
        from hdlrm.sim_bridge.evaluation.cli import shield_params  # the parameters hdlrm-eval --shield on uses

        self.env = env
        n = int(env.n_envs)
        self.vec = VecShield(actions, shield_params(robot), n, period_s)
        self.free = np.arange(n) >= round(float(fraction) * n)  # (N,) rows that act without the shield
        self.ok = np.ones((n, len(self.vec.actions)), dtype=bool)  # the last candidates() call's admissible masks
        #: after act(): (N,) the greedy rows' unshielded argmax where the shield did not admit it, else -1
        #: (HDLRMConfig.shield_override_penalty turns these into punished transitions)
        self.blocked = np.full(n, -1, dtype=np.int64)
        self.decisions = 0
        self.overrides = 0  # greedy decisions whose action differs from the unshielded argmax
        self.fallbacks = 0  # no admissible action

    def candidates(self, ended: np.ndarray | None = None) -> np.ndarray:
        """(N, A) the shield's candidates for the env's current observation (call once after reset / step;
        ``ended`` rows started a new episode and start with no obstacle tracks)."""
        if ended is not None and ended.any():
            self.vec.reset_tracks(np.asarray(ended, dtype=bool))  # a mask (integer arrays are indices there)
        ok = self.vec.admissible(self.env.raw_observation(), ~self.free)  # free rows: no shield cycle
        self.ok = ok
        self.fallbacks += int(np.count_nonzero(~ok.any(axis=1)))
        cand = self.vec.candidates(ok)
        cand[~cand.any(axis=1)] = True  # brake_turn with no in-place entry: the table has no brake; any action
        cand[self.free] = True
        return cand

    def act(self, q: np.ndarray, cand: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
        """Epsilon-greedy among the candidates: (N,) int64 action indices."""
        n, n_a = q.shape
        greedy = VecShield.choose(q, cand)
        explore = rng.random(n) < epsilon
        random_cand = np.where(cand, rng.random((n, n_a)), -1.0).argmax(axis=1)
        actions = np.where(explore, random_cand, greedy).astype(np.int64)
        best = q.argmax(axis=1)
        self.blocked = np.where(~explore & ~self.ok[np.arange(n), best], best, -1)
        self.decisions += n
        self.overrides += int(np.count_nonzero(~explore & (greedy != best)))
        return actions

    def punished(self, obs: dict[str, np.ndarray], reward: np.ndarray, next_obs: dict[str, np.ndarray],
                 terminated: np.ndarray, penalty: float, mode: str, gamma: float) -> tuple[Any, ...] | None:
        """Shielding with punishment (HDLRMConfig.shield_override_penalty): the replay transitions of the last
        act()'s blocked greedy actions, as (obs, actions, rewards, next_obs, discounts), or None when none was
        blocked. ``"terminal"``: reward -penalty, discount 0 (its s' is never read); ``"relative"``: the taken
        action's one-step reward - penalty, bootstrapping from the same s'."""
        rows = np.flatnonzero(self.blocked >= 0)
        if not len(rows):
            return None
        o = {k: v[rows] for k, v in obs.items()}
        if mode == "terminal":
            return o, self.blocked[rows], np.full(len(rows), -penalty, np.float32), o, np.zeros(len(rows), np.float32)
        return (o, self.blocked[rows], np.asarray(reward, np.float32)[rows] - np.float32(penalty),
                {k: v[rows] for k, v in next_obs.items()},
                np.where(np.asarray(terminated)[rows], 0.0, gamma).astype(np.float32))

    def rates(self) -> dict[str, float]:
        """Fractions of decisions since the last call: overridden (a greedy decision the shield changed) and
        fallbacks (nothing admissible); resets the counts."""
        d = max(self.decisions, 1)
        out = {"shield_overrides": self.overrides / d, "shield_fallbacks": self.fallbacks / d}
        self.decisions = self.overrides = self.fallbacks = 0
        return out


__all__ = ["MASK_KEY", "TrainingShield"]

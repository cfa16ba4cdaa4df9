"""Replay memory: uniform and prioritized ("dynamic memory") buffers, plus n-step accumulation.

Transitions are stored already n-step folded: (s, a, R, s', discount) with R = sum_k gamma^k r_{t+k} and
discount = gamma^n if the n-step window ends without termination, else 0. The Bellman target is then
R + discount * max_a' Q(s', a') for every row, so terminal-vs-truncated handling lives in one place
(:class:`NStepAccumulator`): termination zeroes the bootstrap, truncation (time limit) keeps it with the
episode's real last observation as s'.

Observations are stored compactly: scans and states as float16 (scan values are range / range_max in
[0.01, 1], float16 keeps ~3 significant digits = under 1 cm at 10 m), images as uint8 (value * 255).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hdlrm.training.envs import Obs


@dataclass
class Batch:
    obs: Obs
    actions: np.ndarray  # (B,) int64
    rewards: np.ndarray  # (B,) float32, n-step discounted sums
    next_obs: Obs
    discounts: np.ndarray  # (B,) float32: gamma^n, or 0 after termination
    weights: np.ndarray  # (B,) float32 importance-sampling weights (1 for uniform)
    indices: np.ndarray  # (B,) int64 slots, for priority updates


#: "shield_mask" (hdlrm.training.shielding.MASK_KEY): the shield's (A,) candidate actions, kept as bool
_KEY_DTYPES: dict[str, type[np.generic]] = {
    "scan": np.float16, "state": np.float16, "image": np.uint8, "shield_mask": np.bool_}


def _encode(key: str, x: np.ndarray) -> np.ndarray:
    if key == "image":
        return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
    return x.astype(_KEY_DTYPES.get(key, np.float32))


def _decode(key: str, x: np.ndarray) -> np.ndarray:
    if key == "image":
        return x.astype(np.float32) * np.float32(1.0 / 255.0)
    if x.dtype == np.bool_:
        return x.copy()
    return x.astype(np.float32)


class UniformReplay:
    """Ring buffer with uniform sampling."""

    def __init__(self, capacity: int, obs_shapes: dict[str, tuple[int, ...]], seed: int = 0):
        self.capacity = int(capacity)
        self.obs_shapes = dict(obs_shapes)
        self.rng = np.random.default_rng(seed)
        self.obs = {k: np.zeros((capacity,) + s, dtype=_KEY_DTYPES.get(k, np.float32)) for k, s in obs_shapes.items()}
        self.next_obs = {k: np.zeros_like(v) for k, v in self.obs.items()}
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.discounts = np.zeros(capacity, dtype=np.float32)
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: Obs, actions: np.ndarray, rewards: np.ndarray, next_obs: Obs, discounts: np.ndarray) -> None:
        """Add a batch of M transitions (leading dim M on every array)."""
        m = len(actions)
        if m == 0:
            return
        if m > self.capacity:
            raise ValueError(f"batch of {m} transitions exceeds replay capacity {self.capacity}")
        idx = (self.pos + np.arange(m)) % self.capacity
        for k in self.obs:
            self.obs[k][idx] = _encode(k, obs[k])
            self.next_obs[k][idx] = _encode(k, next_obs[k])
        self.actions[idx] = actions
        self.rewards[idx] = rewards
        self.discounts[idx] = discounts
        self._on_add(idx)
        self.pos = int((self.pos + m) % self.capacity)
        self.size = min(self.size + m, self.capacity)

    def _on_add(self, idx: np.ndarray) -> None:
        pass

    def _gather(self, idx: np.ndarray, weights: np.ndarray) -> Batch:
        return Batch(
            obs={k: _decode(k, v[idx]) for k, v in self.obs.items()},
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            next_obs={k: _decode(k, v[idx]) for k, v in self.next_obs.items()},
            discounts=self.discounts[idx],
            weights=weights.astype(np.float32),
            indices=idx.astype(np.int64),
        )

    def sample(self, batch_size: int, beta: float = 1.0) -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = self.rng.integers(0, self.size, size=batch_size)
        return self._gather(idx, np.ones(batch_size, dtype=np.float32))

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        pass

    # --- persistence (resume) ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        d: dict[str, np.ndarray] = {f"obs/{k}": v[: self.size] for k, v in self.obs.items()}
        d.update({f"next_obs/{k}": v[: self.size] for k, v in self.next_obs.items()})
        d.update(
            actions=self.actions[: self.size],
            rewards=self.rewards[: self.size],
            discounts=self.discounts[: self.size],
            meta=np.array([self.pos, self.size]),
        )
        return d

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        self.pos, self.size = (int(x) for x in d["meta"])
        n = self.size
        for k in self.obs:
            self.obs[k][:n] = d[f"obs/{k}"]
            self.next_obs[k][:n] = d[f"next_obs/{k}"]
        self.actions[:n], self.rewards[:n], self.discounts[:n] = d["actions"], d["rewards"], d["discounts"]


class SumTree:
    """Array-backed binary sum tree over ``capacity`` leaves; batch update and batch prefix-sum search."""

    def __init__(self, capacity: int):
        self.n_leaves = 1
        while self.n_leaves < capacity:
            self.n_leaves *= 2
        self.tree = np.zeros(2 * self.n_leaves, dtype=np.float64)  # node i has children 2i, 2i+1; root = 1

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def leaves(self) -> np.ndarray:
        return self.tree[self.n_leaves :]

    def update(self, idx: np.ndarray, values: np.ndarray) -> None:
        # Last write wins for duplicate indices; parents are recomputed from children, so duplicates are safe.
        nodes = np.asarray(idx, dtype=np.int64) + self.n_leaves
        self.tree[nodes] = values
        nodes = np.unique(nodes // 2)
        while nodes[0] >= 1:
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]
            if nodes[0] == 1:
                break
            nodes = np.unique(nodes // 2)

    def find(self, prefix: np.ndarray) -> np.ndarray:
        """Leaf index i for each prefix sum u with cumsum[i-1] <= u < cumsum[i]."""
        u = np.asarray(prefix, dtype=np.float64).copy()
        nodes = np.ones(len(u), dtype=np.int64)
        while nodes[0] < self.n_leaves:
            left = 2 * nodes
            lv = self.tree[left]
            go_right = u >= lv
            u = np.where(go_right, u - lv, u)
            nodes = np.where(go_right, left + 1, left)
        return nodes - self.n_leaves


class PrioritizedReplay(UniformReplay):
    """Proportional prioritized replay (Schaul et al. 2016): P(i) = p_i^alpha / sum p^alpha.

    New transitions get the current maximum priority so each is replayed at least once soon. Importance
    sampling weights w_i = (N P(i))^-beta are normalised by the largest possible weight (that of the
    least likely stored transition), so they lie in (0, 1].
    """

    def __init__(
        self,
        capacity: int,
        obs_shapes: dict[str, tuple[int, ...]],
        alpha: float = 0.6,
        eps: float = 1e-3,
        seed: int = 0,
    ):
        super().__init__(capacity, obs_shapes, seed)
        self.alpha = float(alpha)
        self.eps = float(eps)
        self.tree = SumTree(capacity)
        self.max_priority = 1.0

    def _on_add(self, idx: np.ndarray) -> None:
        self.tree.update(idx, np.full(len(idx), self.max_priority**self.alpha))

    def probabilities(self) -> np.ndarray:
        p = self.tree.leaves()[: self.size]
        prob: np.ndarray = p / p.sum()
        return prob

    def sample(self, batch_size: int, beta: float = 1.0) -> Batch:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        total = self.tree.total
        # Stratified: one uniform draw in each of batch_size equal segments of the total mass.
        edges = np.arange(batch_size, dtype=np.float64) * (total / batch_size)
        u = edges + self.rng.random(batch_size) * (total / batch_size)
        idx = np.minimum(self.tree.find(np.minimum(u, np.nextafter(total, 0))), self.size - 1)
        leaves = self.tree.leaves()[: self.size]
        p_min = leaves[leaves > 0].min() / total
        probs = self.tree.leaves()[idx] / total
        weights = (probs / p_min) ** (-beta)  # = (N P(i))^-beta / (N P_min)^-beta
        return self._gather(idx, weights)

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        pr = np.abs(np.asarray(td_errors, dtype=np.float64)) + self.eps
        self.max_priority = max(self.max_priority, float(pr.max()))
        self.tree.update(np.asarray(indices, dtype=np.int64), pr**self.alpha)

    def state_dict(self) -> dict[str, np.ndarray]:
        d = super().state_dict()
        d["priorities"] = self.tree.leaves()[: self.size].copy()
        d["max_priority"] = np.array([self.max_priority])
        return d

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        super().load_state_dict(d)
        self.tree.update(np.arange(self.size), d["priorities"])
        self.max_priority = float(d["max_priority"][0])


class NStepAccumulator:
    """Folds per-env 1-step transitions from a vector env into n-step transitions.

    ``push`` takes one vector step (obs, actions, rewards, next_obs, terminated, truncated) where
    ``next_obs`` is the true successor (the final observation for rows that ended) and returns the
    n-step transitions that became complete, as (obs, actions, returns, next_obs, discounts).
    A window is emitted when it holds n steps, or early when its episode ends (terminated: discount 0;
    truncated: discount gamma^k, bootstrapping from the real last observation).
    """

    def __init__(self, n_envs: int, n_step: int, gamma: float):
        self.n_envs, self.n, self.gamma = n_envs, n_step, gamma
        self.queues: list[list[tuple[Obs, int, float]]] = [[] for _ in range(n_envs)]

    def push(
        self,
        obs: Obs,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: Obs,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> tuple[Obs, np.ndarray, np.ndarray, Obs, np.ndarray]:
        keys = list(obs)
        if self.n == 1:  # fast path: no per-env bookkeeping
            disc = np.where(terminated, 0.0, self.gamma).astype(np.float32)
            return (
                {k: obs[k] for k in keys},
                np.asarray(actions, np.int64),
                np.asarray(rewards, np.float32),
                {k: next_obs[k] for k in keys},
                disc,
            )
        out_o: list[Obs] = []
        out_a: list[int] = []
        out_r: list[float] = []
        out_d: list[float] = []
        out_n: list[Obs] = []
        for i in range(self.n_envs):
            q = self.queues[i]
            q.append(({k: obs[k][i] for k in keys}, int(actions[i]), float(rewards[i])))
            nxt = {k: next_obs[k][i] for k in keys}
            ended = bool(terminated[i] or truncated[i])
            while q and (len(q) == self.n or ended):
                ret = sum(self.gamma**j * r for j, (_, _, r) in enumerate(q))
                discount = 0.0 if terminated[i] else self.gamma ** len(q)
                o0, a0, _ = q.pop(0)
                out_o.append(o0)
                out_a.append(a0)
                out_r.append(ret)
                out_n.append(nxt)
                out_d.append(discount)
                if not ended:
                    break
        if not out_a:
            empty = {k: np.zeros((0,) + obs[k].shape[1:], obs[k].dtype) for k in keys}
            return empty, np.zeros(0, np.int64), np.zeros(0, np.float32), empty, np.zeros(0, np.float32)

        def stack(lst: list[Obs]) -> Obs:
            return {k: np.stack([o[k] for o in lst]) for k in keys}

        return (
            stack(out_o),
            np.array(out_a, np.int64),
            np.array(out_r, np.float32),
            stack(out_n),
            np.array(out_d, np.float32),
        )


def make_replay(
    kind: str, capacity: int, obs_shapes: dict[str, tuple[int, ...]], alpha: float, eps: float, seed: int
) -> UniformReplay:
    if kind == "prioritized":
        return PrioritizedReplay(capacity, obs_shapes, alpha=alpha, eps=eps, seed=seed)
    if kind == "uniform":
        return UniformReplay(capacity, obs_shapes, seed=seed)
    raise ValueError(f"unknown replay kind '{kind}'")

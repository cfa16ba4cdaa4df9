"""The HDLRM learning rule: DQN with a target network (eq. 4) plus the gradient penalty of eq. 7.

    L_HDLRM(theta, phi) = E_w[ l(y - Q_phi(f_theta(s), a)) ] + eta * E_w[ ||d Q_phi(z, a) / d z||^2 ],
    y = R + discount * Q_phi-(s', argmax_a' Q_phi(s', a'))     (double DQN; plain DQN: max_a' Q_phi-(s', a'))

l is the square (eq. 4) or the Huber loss, E_w the importance-sampling-weighted batch mean (weights are 1
for uniform replay), ``discount`` is gamma^n or 0 after termination (see :mod:`hdlrm.training.buffers`).
The penalty is taken by double backprop (``create_graph=True``) with z_t kept in the graph, so theta and
phi are optimised jointly by one Adam step on the sum.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from hdlrm.training.buffers import Batch
from hdlrm.training.config import HDLRMConfig
from hdlrm.training.envs import Obs
from hdlrm.training.networks import HDLRMNet
from hdlrm.training.shielding import MASK_KEY, TrainingShield


def obs_to_torch(obs: Obs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    image = obs.get("image")
    return (
        torch.as_tensor(obs["scan"], dtype=torch.float32),
        torch.as_tensor(obs["state"], dtype=torch.float32),
        None if image is None else torch.as_tensor(image, dtype=torch.float32),
    )


@dataclass
class LossParts:
    loss: torch.Tensor
    td_loss: torch.Tensor
    penalty: torch.Tensor
    td_error: torch.Tensor  # (B,) y - Q(s, a), detached
    q_sa: torch.Tensor  # (B,) detached


def bellman_target(online: HDLRMNet, target: HDLRMNet, batch: Batch, double: bool,
                   next_mask: np.ndarray | None = None) -> torch.Tensor:
    """y = R + discount * Q_target(s', a*) with a* = argmax online (double) or argmax target; with
    ``next_mask`` (B, A) bool (shielded targets, hdlrm.training.shielding) the argmax is taken only over the
    actions it marks (every row marks at least one)."""
    with torch.no_grad():
        scan, state, image = obs_to_torch(batch.next_obs)
        q_next_t: torch.Tensor = target(scan, state, image)
        excluded = None if next_mask is None else ~torch.as_tensor(next_mask, dtype=torch.bool)
        if double:
            q_sel = online(scan, state, image)
            if excluded is not None:
                q_sel = q_sel.masked_fill(excluded, -torch.inf)
            a_star = q_sel.argmax(dim=1, keepdim=True)
            q_next = q_next_t.gather(1, a_star).squeeze(1)
        elif excluded is not None:
            q_next = q_next_t.masked_fill(excluded, -torch.inf).max(dim=1).values
        else:
            q_next = q_next_t.max(dim=1).values
        r = torch.as_tensor(batch.rewards, dtype=torch.float32)
        d = torch.as_tensor(batch.discounts, dtype=torch.float32)
        return r + d * q_next


def hdlrm_loss(
    online: HDLRMNet, target_y: torch.Tensor, batch: Batch, eta: float, loss: str = "huber", huber_delta: float = 1.0
) -> LossParts:
    """Eq. 4 (+ eq. 7 when eta > 0) for one batch, given the Bellman targets."""
    scan, state, image = obs_to_torch(batch.obs)
    a = torch.as_tensor(batch.actions, dtype=torch.int64)
    w = torch.as_tensor(batch.weights, dtype=torch.float32)
    z = online.encode(scan, state, image)
    q = online.head(z)
    q_sa = q.gather(1, a[:, None]).squeeze(1)
    td = target_y - q_sa
    if loss == "mse":
        per = td.pow(2)
    else:
        per = F.huber_loss(q_sa, target_y, reduction="none", delta=huber_delta)
    td_loss = (w * per).mean()
    if eta > 0:
        # Samples are independent (no batch norm), so d(sum_i Q_i)/dz_i = dQ_i/dz_i row by row.
        (g,) = torch.autograd.grad(q_sa.sum(), z, create_graph=True)
        penalty = (w * g.pow(2).sum(dim=1)).mean()
        total = td_loss + eta * penalty
    else:
        penalty = torch.zeros(())
        total = td_loss
    return LossParts(total, td_loss.detach(), penalty.detach(), td.detach(), q_sa.detach())


class DQNAgent:
    """Online + target networks, Adam over all of theta and phi, grad clipping, target sync."""

    def __init__(self, cfg: HDLRMConfig, net: HDLRMNet):
        self.cfg = cfg
        self.online = net
        self.target = copy.deepcopy(net)
        self.target.requires_grad_(False)
        # fused: one kernel for all parameters (~10 % of an update on this CPU)
        self.optim = torch.optim.Adam(self.online.parameters(), lr=cfg.lr, eps=cfg.adam_eps, fused=True)
        self.n_updates = 0

    @torch.no_grad()
    def act(self, obs: Obs, epsilon: float, rng: np.random.Generator, shield: TrainingShield | None = None,
            candidates: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Epsilon-greedy actions for a batch; returns (actions, max Q per row). With ``shield`` and its
        ``candidates`` (N, A) for ``obs``: epsilon-greedy among the candidates (hdlrm.training.shielding)."""
        q = self.online(*obs_to_torch(obs)).numpy()
        if shield is not None and candidates is not None:
            return shield.act(q, candidates, epsilon, rng), q.max(axis=1)
        greedy = q.argmax(axis=1)
        n = len(greedy)
        explore = rng.random(n) < epsilon
        random_a = rng.integers(0, q.shape[1], size=n)
        return np.where(explore, random_a, greedy).astype(np.int64), q.max(axis=1)

    def update(self, batch: Batch) -> dict[str, Any]:
        """One gradient step; returns float metrics plus ``"_td"``, the (B,) TD errors for PER priorities."""
        cfg = self.cfg
        mask = batch.next_obs.get(MASK_KEY) if cfg.shield_training == "act_and_target" else None
        y = bellman_target(self.online, self.target, batch, cfg.double_dqn, mask)
        parts = hdlrm_loss(self.online, y, batch, cfg.eta, cfg.loss, cfg.huber_delta)
        self.optim.zero_grad(set_to_none=True)
        parts.loss.backward()
        grad_norm = (
            float(torch.nn.utils.clip_grad_norm_(self.online.parameters(), cfg.max_grad_norm))
            if cfg.max_grad_norm > 0
            else 0.0
        )
        self.optim.step()
        self.n_updates += 1
        self.sync_target()
        return {
            "loss": float(parts.loss.detach()),
            "td_loss": float(parts.td_loss),
            "grad_penalty": float(parts.penalty),
            "q_mean": float(parts.q_sa.mean()),
            "grad_norm": grad_norm,
            "td_abs": float(parts.td_error.abs().mean()),
            "_td": parts.td_error.numpy(),  # for PER priority updates
        }

    @torch.no_grad()
    def sync_target(self) -> None:
        cfg = self.cfg
        if cfg.tau >= 1.0:
            if self.n_updates % cfg.target_update_period == 0:
                self.target.load_state_dict(self.online.state_dict())
        else:
            for p_t, p in zip(self.target.parameters(), self.online.parameters(), strict=True):
                p_t.lerp_(p, cfg.tau)

    def state_dict(self) -> dict[str, Any]:
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optim": self.optim.state_dict(),
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.online.load_state_dict(d["online"])
        self.target.load_state_dict(d["target"])
        self.optim.load_state_dict(d["optim"])
        self.n_updates = int(d["n_updates"])

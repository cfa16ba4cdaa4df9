"""Greedy evaluation of a torch policy on the vector simulator, used for periodic validation in training.

Each env slot plays exactly one episode (the first one it starts), so short episodes are not
over-represented. Seeds come from the validation range given by the config (inside the training range,
disjoint from training episodes and from the test seeds of ``hdlrm-eval``); final numbers for reports
come from ``hdlrm-eval`` on the exported ONNX file.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from hdlrm.runtime.control.shield import VecShield
from hdlrm.training.config import HDLRMConfig
from hdlrm.training.dqn import obs_to_torch
from hdlrm.training.envs import EnvFactory
from hdlrm.training.networks import HDLRMNet
from hdlrm.training.shielding import TrainingShield


def _done_field(info: dict[str, Any], key: str, done: np.ndarray) -> np.ndarray:
    ep = info.get("episode")
    if isinstance(ep, dict) and key in ep:
        return np.asarray(ep[key])[done] if np.shape(ep[key])[0] == len(done) else np.asarray(ep[key])
    if key in info:
        rows: np.ndarray = np.asarray(info[key])[done]
        return rows
    return np.zeros(int(done.sum()))


@torch.no_grad()
def evaluate_torch(
    net: HDLRMNet,
    cfg: HDLRMConfig,
    factory: EnvFactory,
    episodes: int,
    seed: int,
    env_types: Sequence[str] | None = None,
    max_steps: int = 100_000,
) -> dict[str, float]:
    """Returns {'sr': mean SR over types, 'sr/<type>': ..., 'cr_episodes': ..., 'timeouts': ...}."""
    types = list(dict.fromkeys(env_types or cfg.env_types))  # a type listed twice (weighted mix) once
    slots = [t for t in types for _ in range(episodes)]
    env = factory(cfg, len(slots), slots, seed)
    obs = env.reset(seed=seed)
    n = len(slots)
    finished = np.zeros(n, dtype=bool)
    success = np.zeros(n)
    collision = np.zeros(n)
    timeout = np.zeros(n)
    # shielded training is validated behind the same shield (hdlrm.training.shielding)
    shield = TrainingShield(env, cfg.actions, cfg.control_period_s) if cfg.shield_training != "off" else None
    cand = shield.candidates() if shield is not None else None
    net.eval()
    for _ in range(max_steps):
        q = net(*obs_to_torch(obs)).numpy()
        a = q.argmax(axis=1) if cand is None else VecShield.choose(q, cand)
        obs, _, term, trunc, info = env.step(a)
        done = np.asarray(term) | np.asarray(trunc)
        if shield is not None:
            cand = shield.candidates(ended=done)
        new = done & ~finished
        if new.any():
            idx_done = np.nonzero(done)[0]
            pick = np.isin(idx_done, np.nonzero(new)[0])
            success[new] = _done_field(info, "success", done)[pick]
            collision[new] = _done_field(info, "collision", done)[pick]
            timeout[new] = _done_field(info, "timeout", done)[pick]
            finished |= new
        if finished.all():
            break
    net.train()
    out: dict[str, float] = {}
    for t in types:
        m = np.array([s == t for s in slots])
        out[f"sr/{t}"] = float(success[m].mean())
    out["sr"] = float(np.mean([out[f"sr/{t}"] for t in types]))
    out["collision_episodes"] = float(collision.mean())
    out["timeouts"] = float(timeout.mean())
    return out

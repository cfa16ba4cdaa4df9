"""The vector-environment interface training needs, and the factory for the fast simulator.

Training codes against :class:`VecEnv` (the API of ``hdlrm.sim_bridge.fast.vec_env.VecNavSim``), so tests can
plug in a tiny stand-in and the trainer never imports the simulator at module import time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.training.config import HDLRMConfig

#: One batch of named observations as an environment returns them (scan, state, optional image; N rows).
Obs = dict[str, np.ndarray]


class VecEnv(Protocol):
    n_envs: int

    def reset(self, seed: int | None = None) -> Obs: ...

    def step(self, actions: np.ndarray) -> tuple[Obs, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]: ...


#: (config, n_envs, env types one per env, seed) -> VecEnv
EnvFactory = Callable[[HDLRMConfig, int, Sequence[str], int], VecEnv]


def env_type_slots(types: Sequence[str], n_envs: int) -> list[str]:
    """Round-robin assignment of env types to env slots (an even mix)."""
    return [types[i % len(types)] for i in range(n_envs)]


def resolve_world_files(env_types: Sequence[str]) -> tuple[list[str], dict[str, Any]]:
    """Env types as the simulator takes them: a world file (``*.toml``) becomes its layout type plus its
    config; registered names pass through. Two files of the same layout type in one run are refused (the
    simulator keys world configs by type)."""
    from hdlrm.sim_bridge.worlds import load_world_config

    types: list[str] = []
    worlds: dict[str, Any] = {}
    files: dict[str, str] = {}
    for t in env_types:
        if not t.endswith(".toml"):
            types.append(t)
            continue
        wc = load_world_config(t)
        if files.get(wc.env_type, t) != t:
            raise ConfigError(f"env_types: {files[wc.env_type]} and {t} are both '{wc.env_type}' worlds; "
                              "use one file per layout type in a run")
        files[wc.env_type] = t
        worlds[wc.env_type] = wc
        types.append(wc.env_type)
    if worlds:  # the registered types of the mix keep their own files
        from hdlrm.sim_bridge.worlds import default_config

        for t in types:
            worlds.setdefault(t, default_config(t))
    return types, worlds


def make_fastsim(cfg: HDLRMConfig, n_envs: int, env_types: Sequence[str], seed: int) -> VecEnv:
    from hdlrm.sim_bridge.fast.vec_env import VecNavSim
    from hdlrm.sim_bridge.task.reward import RewardConfig

    types, worlds = resolve_world_files(env_types)
    sim: VecEnv = VecNavSim(
        n_envs,
        types,
        seed,
        world_config=worlds or None,
        actions=list(cfg.actions),
        scan_spec=cfg.scan_spec(),
        state_spec=cfg.state_spec(),
        image=cfg.image_spec(),
        control_period_s=cfg.control_period_s,
        reward=RewardConfig(
            adaptive=cfg.adaptive_reward,
            progress_scale=cfg.reward_progress_scale,
            success_bonus=cfg.reward_success_bonus,
            collision_penalty=cfg.reward_collision_penalty,
            near_miss_penalty=cfg.reward_near_miss_penalty,
            time_cost=cfg.reward_time_cost,
        ),
    )
    if cfg.guidance == "none":
        return sim
    from hdlrm.sim_bridge.fast.guidance import GuidedVecEnv, SimGuidanceConfig

    # maps at 0.2 m (the planning resolution): a quarter of the rasterising and ray-casting cost of the 0.1 m
    # evaluation grids for the same sub-goals, which matters at 16 envs per gradient step
    guided: VecEnv = GuidedVecEnv(sim, cfg.guidance,
                                  SimGuidanceConfig(lookahead_m=cfg.guidance_lookahead_m, resolution_m=0.2,
                                                    subgoal_distance=cfg.guidance_subgoal_distance))
    return guided


def true_next_obs(obs: Obs, info: dict[str, Any], done: np.ndarray) -> Obs:
    """s' for every row: the returned obs, except rows that ended, whose s' is ``info['final_obs']``.

    ``final_obs`` may hold full (N, ...) arrays or only the ended rows in order; both are accepted.
    """
    if not done.any():
        return obs
    final = info["final_obs"]
    out = {}
    n_done = int(done.sum())
    for k, v in obs.items():
        f = np.asarray(final[k])
        nv = v.copy()
        nv[done] = f[done] if f.shape[0] == len(done) and f.shape[0] != n_done else f
        out[k] = nv
    return out

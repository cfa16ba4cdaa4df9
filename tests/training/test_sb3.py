"""Stable-Baselines3 interop: SB3's DQN learns on a plain ``gym.make("hdlrm/Nav-v0")`` (no Monitor, env
checker on), the batched SB3 VecEnv passes SB3's own checks, and ``hdlrm-export --from-sb3`` turns the SB3
model into a policy that ``hdlrm-eval`` (and so the runtime's ONNX policy) runs."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from stable_baselines3 import DQN  # noqa: E402
from stable_baselines3.common.vec_env import VecMonitor  # noqa: E402

import hdlrm.sim_bridge.fast.gym_env as gym_env  # noqa: E402
from hdlrm.runtime.policies.onnx_q import OnnxPolicy  # noqa: E402
from hdlrm.sim_bridge.evaluation import cli as eval_cli  # noqa: E402
from hdlrm.training import export  # noqa: E402
from hdlrm.training.sb3_vec_env import NavSB3VecEnv  # noqa: E402


def _dqn(env, seed: int = 0) -> DQN:
    return DQN("MultiInputPolicy", env, learning_starts=500, buffer_size=5_000, batch_size=32, train_freq=4,
               target_update_interval=500, policy_kwargs={"net_arch": [64]}, seed=seed, device="cpu", verbose=0)


def test_sb3_dqn_on_plain_gym_make_exports_and_evaluates(tmp_path):
    env = gym.make(gym_env.ENV_ID)  # the shipped training task, no Monitor wrapper
    model = _dqn(env)
    model.learn(2_000)  # four episodes ended here used to crash SB3 (info["episode"] collision)
    assert model.num_timesteps == 2_000
    assert len(model.ep_info_buffer) >= 1  # SB3 found its own episode stats (Monitor-free)
    zip_path = tmp_path / "sb3_dqn.zip"
    model.save(zip_path)

    out = tmp_path / "sb3.onnx"
    assert export.main(["--from-sb3", str(zip_path), "--out", str(out)]) == 0
    policy = OnnxPolicy(out)
    assert policy.meta.model_name == "sb3-dqn-sb3_dqn"
    assert len(policy.meta.actions) == env.action_space.n
    # the ONNX graph computes SB3's Q-values
    obs, _ = env.reset(seed=3)
    q_sb3 = model.q_net(model.policy.obs_to_tensor(obs)[0]).detach().numpy()[0]
    q_onnx = policy.q_values(obs["scan"][None], obs["state"][None])[0]
    assert np.allclose(q_sb3, q_onnx, atol=1e-4)

    res = tmp_path / "eval.json"
    assert eval_cli.main(["--policy", str(out), "--env-type", "corridor", "--episodes", "2", "--seed", "0",
                          "--json", str(res)]) == 0
    rows = json.loads(res.read_text())
    assert rows[0]["episodes"] == 2


def test_from_sb3_rejects_a_model_for_another_task(tmp_path, capsys):
    env = gym.make(gym_env.ENV_ID, actions=((0.0, 0.0), (0.5, 0.0)))
    model = _dqn(env)
    zip_path = tmp_path / "two_actions.zip"
    model.save(zip_path)
    assert export.main(["--from-sb3", str(zip_path), "--out", str(tmp_path / "x.onnx")]) == 2  # ExportInputError
    assert "2 actions, but the task config's table has 22" in capsys.readouterr().err
    assert not (tmp_path / "x.onnx").exists()


def test_batched_sb3_vec_env():
    from stable_baselines3.common.env_checker import check_env  # noqa: F401 - single-env checker, not for VecEnv

    venv = VecMonitor(NavSB3VecEnv(num_envs=4, env_type="corridor", seed=1))
    obs = venv.reset()
    assert obs["scan"].shape == (4, 3, 180)
    straight = gym_env.SHIPPED_ACTIONS.index((0.8, 0.0))
    ended = 0
    for _ in range(300):
        obs, r, done, infos = venv.step(np.full(4, straight))
        for i in np.flatnonzero(done):
            ended += 1
            info = infos[i]
            assert "episode" in info and info["episode"]["l"] == info["hdlrm"]["frames"]
            assert isinstance(info["is_success"], bool)
            assert info["terminal_observation"]["scan"].shape == (3, 180)
        if ended >= 2:
            break
    assert ended >= 2
    model = _dqn(venv)
    model.learn(800)  # SB3 accepts it as a VecEnv and trains on all four robots
    assert model.num_timesteps >= 800

"""Shielded training (hdlrm.training.shielding, HDLRMConfig.shield_training): acting only among the runtime
shield's candidates, the candidate masks in the replay buffer, and the targets' masked argmax."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest
import torch

from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.training.buffers import Batch, UniformReplay
from hdlrm.training.config import HDLRMConfig
from hdlrm.training.dqn import DQNAgent, bellman_target
from hdlrm.training.networks import build_network
from hdlrm.training.shielding import MASK_KEY, TrainingShield
from hdlrm.training.trainer import Trainer, obs_shapes


def small_cfg(**kw: object) -> HDLRMConfig:
    base: dict[str, object] = dict(
        n_envs=4, env_types=("structured", "dynamic"), total_steps=320, learning_starts=80, replay_size=1000,
        eval_every=320, eval_episodes=1, log_every=160, checkpoint_every=100_000, conv_channels=(4, 8),
        scan_feat=32, state_feat=8, z_dim=32, head_hidden=16, target_update_period=20)
    base.update(kw)
    return HDLRMConfig(**base)  # type: ignore[arg-type]


def test_shielded_run_on_the_fast_simulator_acts_only_among_the_candidates(tmp_path) -> None:
    """A short act_and_target run on the real simulator: it trains, logs the shield's rates, and every stored
    transition's action is one of the candidates the shield gave for its state; the shield did mask some."""
    cfg = small_cfg(shield_training="act_and_target")
    tr = Trainer(cfg, tmp_path / "r", tensorboard=False, progress=False)
    st = tr.train()
    assert st.step >= cfg.total_steps and tr.agent.n_updates > 0
    rows = list(csv.DictReader(open(tmp_path / "r" / "progress.csv")))
    assert rows and rows[-1]["shield_overrides"] != "" and rows[-1]["shield_fallbacks"] != ""
    n = len(tr.replay)
    mask = tr.replay.obs[MASK_KEY][:n]
    actions = tr.replay.actions[:n]
    assert mask[np.arange(n), actions].all()  # acting (random and greedy) never left the candidates
    assert (~mask).any()  # the worlds made the shield exclude actions, so the check above has teeth
    assert tr.replay.next_obs[MASK_KEY][:n].any(axis=1).all()  # every target row keeps a candidate


def test_act_mode_stores_no_masks_and_off_is_unchanged(tmp_path) -> None:
    assert MASK_KEY not in obs_shapes(small_cfg(shield_training="act"))
    assert MASK_KEY in obs_shapes(small_cfg(shield_training="act_and_target"))
    assert MASK_KEY not in obs_shapes(small_cfg())


class _RawEnv:
    """Just what TrainingShield reads: n_envs, robot, raw_observation() (a wall 0.45 m ahead of robot 0)."""

    def __init__(self) -> None:
        from hdlrm.sim_bridge.worlds import default_config

        self.n_envs = 2
        self.robot = default_config("structured").robot
        inc = 2 * np.pi / 720
        ang = -np.pi + inc * np.arange(720)
        c = np.cos(ang)
        with np.errstate(divide="ignore"):
            wall = np.where(c > 1e-6, 0.45 / c, np.inf)
        self.ranges = np.stack([np.where(wall < 10, wall, np.inf), np.full(720, np.inf)])
        self.inc = inc

    def raw_observation(self) -> dict[str, np.ndarray | np.float64]:
        return {"ranges": self.ranges, "pose": np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 0.0]]),
                "velocity": np.array([[0.6, 0.0], [0.6, 0.0]]), "angle_min": np.float64(-np.pi),
                "angle_increment": np.float64(self.inc)}


def test_masked_argmax_and_exploration_pick_only_candidates() -> None:
    cfg = HDLRMConfig()
    sh = TrainingShield(_RawEnv(), cfg.actions, cfg.control_period_s)
    cand = sh.candidates()
    straight = cfg.actions.index((0.8, 0.0))
    assert not cand[0, straight] and cand[1].all()  # the wall masks full speed ahead; open space nothing
    q = np.zeros((2, len(cfg.actions)))
    q[:, straight] = 10.0  # both robots' networks want full speed ahead
    q[0, cfg.actions.index((0.0, 1.2))] = 3.0
    greedy = sh.act(q, cand, 0.0, np.random.default_rng(0))
    expect0 = int(np.where(cand[0], q[0], -np.inf).argmax())
    assert greedy.tolist() == [expect0, straight] and cand[0, expect0]
    rng = np.random.default_rng(1)
    explored = np.stack([sh.act(q, cand, 1.0, rng) for _ in range(200)])
    assert cand[0, explored[:, 0]].all()  # exploration stays among the candidates too
    # and is random: it reaches every candidate (at the wall the fallback's few), and in open space many actions
    assert set(explored[:, 0].tolist()) == set(np.flatnonzero(cand[0]).tolist())
    assert len(set(explored[:, 1].tolist())) > 10
    rates = sh.rates()
    assert rates["shield_overrides"] == pytest.approx(1 / 402)  # one greedy decision changed in 402


def test_shield_training_fraction_leaves_the_other_envs_free() -> None:
    """fraction 0.5 of two envs: robot 0 (facing a wall) still acts through the shield; a free robot would
    see every action as a candidate even where the shield masks some (its fallbacks are not counted)."""
    cfg = HDLRMConfig()
    straight = cfg.actions.index((0.8, 0.0))
    env = _RawEnv()
    env.ranges = np.stack([env.ranges[0], env.ranges[0]])  # both robots face the wall now
    both = TrainingShield(env, cfg.actions, cfg.control_period_s).candidates()
    assert not both[0, straight] and not both[1, straight]
    half = TrainingShield(env, cfg.actions, cfg.control_period_s, fraction=0.5).candidates()
    assert not half[0, straight] and half[1].all()
    assert (half[0] == both[0]).all()
    with pytest.raises(ConfigError, match="shield_training_fraction"):
        HDLRMConfig(shield_training="act", shield_training_fraction=0.0).validate()


def _tiny(**kw: object) -> HDLRMConfig:
    base: dict[str, object] = dict(scan_beams=16, scan_history=2, conv_channels=(3,), scan_feat=6, state_feat=4,
                                   z_dim=5, head_hidden=7, actions=((0.0, 1.0), (0.5, 0.0), (0.5, -1.0)),
                                   dueling=False)
    base.update(kw)
    return HDLRMConfig(**base)  # type: ignore[arg-type]


def _batch(cfg: HDLRMConfig, b: int, mask: np.ndarray) -> Batch:
    rng = np.random.default_rng(0)

    def obs() -> dict[str, np.ndarray]:
        return {"scan": rng.random((b, cfg.scan_history, cfg.scan_beams), dtype=np.float32),
                "state": rng.standard_normal((b, 5), dtype=np.float32)}

    nxt = {**obs(), MASK_KEY: mask}
    return Batch(obs(), rng.integers(0, len(cfg.actions), b), rng.standard_normal(b).astype(np.float32), nxt,
                 np.full(b, cfg.gamma, np.float32), np.ones(b, np.float32), np.arange(b))


@pytest.mark.parametrize("double", [True, False])
def test_target_takes_the_argmax_among_the_stored_candidates(double: bool) -> None:
    cfg = _tiny(double_dqn=double)
    torch.manual_seed(0)
    online, target = build_network(cfg), build_network(cfg)
    b = 32
    with torch.no_grad():
        probe = _batch(cfg, b, np.ones((b, 3), bool))
        sel = (online if double else target)(torch.as_tensor(probe.next_obs["scan"]),
                                             torch.as_tensor(probe.next_obs["state"])).numpy()
        q_t = target(torch.as_tensor(probe.next_obs["scan"]), torch.as_tensor(probe.next_obs["state"])).numpy()
    mask = np.ones((b, 3), bool)
    mask[np.arange(b), sel.argmax(axis=1)] = False  # exclude every row's unmasked choice
    batch = _batch(cfg, b, mask)
    y_masked = bellman_target(online, target, batch, double, batch.next_obs[MASK_KEY]).numpy()
    y_free = bellman_target(online, target, batch, double).numpy()
    a_star = np.where(mask, sel, -np.inf).argmax(axis=1)
    expect = batch.rewards + batch.discounts * q_t[np.arange(b), a_star]
    np.testing.assert_allclose(y_masked, expect, rtol=1e-5, atol=1e-6)
    assert not np.allclose(y_masked, y_free)


def test_agent_update_uses_the_buffer_mask_only_for_act_and_target() -> None:
    """The TD errors DQNAgent.update returns are y - Q(s, a): with act_and_target they follow the masked target,
    with act (masks in the batch or not) the unmasked one."""
    b = 16
    mask = np.zeros((b, 3), bool)
    mask[:, 0] = True  # only action 0 at s'
    tds = {}
    for mode in ("act", "act_and_target"):
        cfg = _tiny(shield_training=mode, eta=0.0, lr=1e-12)
        torch.manual_seed(0)
        agent = DQNAgent(cfg, build_network(cfg))
        batch = _batch(cfg, b, mask)
        y = bellman_target(agent.online, agent.target, batch, cfg.double_dqn,
                           mask if mode == "act_and_target" else None)
        with torch.no_grad():
            q_sa = agent.online(torch.as_tensor(batch.obs["scan"]), torch.as_tensor(batch.obs["state"]))
            q_sa = q_sa.gather(1, torch.as_tensor(batch.actions)[:, None]).squeeze(1)
        tds[mode] = agent.update(batch)["_td"]
        np.testing.assert_allclose(tds[mode], (y - q_sa).numpy(), rtol=1e-5, atol=1e-6)
    assert not np.allclose(tds["act"], tds["act_and_target"])


def test_masks_round_trip_through_the_replay_buffer_as_bool() -> None:
    rb = UniformReplay(10, {"scan": (1, 4), "state": (5,), MASK_KEY: (3,)})
    m = np.array([[True, False, True], [False, False, True]])
    o = {"scan": np.zeros((2, 1, 4), np.float32), "state": np.zeros((2, 5), np.float32), MASK_KEY: m}
    rb.add(o, np.array([0, 2]), np.zeros(2, np.float32), o, np.ones(2, np.float32))
    got = rb._gather(np.array([0, 1]), np.ones(2))
    assert got.next_obs[MASK_KEY].dtype == np.bool_ and (got.next_obs[MASK_KEY] == m).all()


def test_unknown_mode_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="shield_training"):
        dataclasses.replace(HDLRMConfig(), shield_training="on").validate()


def test_blocked_greedy_actions_are_reported_for_punishment() -> None:
    """TrainingShield.blocked: a greedy row whose argmax the shield did not admit names that argmax; an
    admitted argmax, an exploring row and a free row name -1."""
    cfg = HDLRMConfig()
    straight = cfg.actions.index((0.8, 0.0))
    sh = TrainingShield(_RawEnv(), cfg.actions, cfg.control_period_s)
    cand = sh.candidates()
    q = np.zeros((2, len(cfg.actions)))
    q[:, straight] = 10.0
    sh.act(q, cand, 0.0, np.random.default_rng(0))
    assert sh.blocked.tolist() == [straight, -1]  # robot 0 faces the wall, robot 1 is in the open
    sh.act(q, cand, 1.0, np.random.default_rng(0))
    assert sh.blocked.tolist() == [-1, -1]  # exploring: the random candidate is what the agent chose
    env = _RawEnv()
    env.ranges = np.stack([env.ranges[0], env.ranges[0]])
    half = TrainingShield(env, cfg.actions, cfg.control_period_s, fraction=0.5)
    half.act(q, half.candidates(), 0.0, np.random.default_rng(0))
    assert half.blocked.tolist() == [straight, -1]  # the free robot takes its argmax: nothing to punish


def test_shield_override_penalty_adds_terminal_punished_transitions(tmp_path) -> None:
    """With the penalty, the replay holds, besides the taken transitions, one per blocked greedy action: that
    action, reward -penalty, discount 0; without it, none (every stored reward is the simulator's)."""
    pen = 7.25  # no simulator reward is exactly this
    runs = {}
    for name, p in (("on", pen), ("off", 0.0)):
        cfg = small_cfg(shield_training="act", shield_override_penalty=p, eps_start=0.0, eps_end=0.0)
        tr = Trainer(cfg, tmp_path / name, tensorboard=False, progress=False)
        tr.train()
        runs[name] = tr
    on, off = runs["on"].replay, runs["off"].replay
    punished = on.rewards[: len(on)] == -pen
    assert punished.any() and (on.discounts[: len(on)][punished] == 0).all()
    assert len(on) > len(off)  # the extra transitions
    assert not (off.rewards[: len(off)] == -pen).any()
    with pytest.raises(ConfigError, match="shield_override_penalty"):
        HDLRMConfig(shield_override_penalty=-1.0).validate()


def test_relative_punishment_bootstraps_from_the_taken_transitions_next_state(tmp_path) -> None:
    """"relative": every punished transition is a one-step copy of a taken one with the blocked action, the
    reward lowered by exactly the penalty, the same s' and a bootstrap discount (gamma unless terminated)."""
    pen = 7.25
    cfg = small_cfg(shield_training="act", shield_override_penalty=pen, shield_override_mode="relative",
                    eps_start=0.0, eps_end=0.0, n_step=1)
    tr = Trainer(cfg, tmp_path / "r", tensorboard=False, progress=False)
    tr.train()
    rb, n = tr.replay, len(tr.replay)
    scan, nxt = rb.obs["scan"][:n], rb.next_obs["scan"][:n]
    punished = 0
    for j in range(1, n):  # a punished row follows the taken rows of its vector step, same obs and s'
        same = np.flatnonzero((scan[:j] == scan[j]).all(axis=(1, 2)) & (nxt[:j] == nxt[j]).all(axis=(1, 2)))
        if len(same) and rb.actions[same[-1]] != rb.actions[j]:
            i = same[-1]
            assert rb.rewards[j] == pytest.approx(rb.rewards[i] - pen, abs=1e-4)
            assert rb.discounts[j] == rb.discounts[i] and rb.discounts[j] in (0.0, np.float32(cfg.gamma))
            punished += 1
    assert punished > 0
    with pytest.raises(ConfigError, match="shield_override_mode"):
        HDLRMConfig(shield_override_mode="soft").validate()

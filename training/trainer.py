"""The training loop: collect with epsilon-greedy on the vector sim, learn from replay, log, checkpoint.

Outputs under the run directory:
  config.toml            the full resolved config
  progress.csv           one row per ``log_every`` env steps (episode return, SR of finished episodes,
                         loss, gradient penalty, mean Q, epsilon, throughput)
  eval.csv               one row per periodic validation (SR per env type and mean)
  tb/                    TensorBoard scalars (same numbers)
  checkpoints/latest.pt  + latest_replay.npz (resume), checkpoints/best.pt (best validation SR)
"""

from __future__ import annotations

import csv
import hashlib
import os
import pickle
import random
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hdlrm.runtime.cli_common import Progress
from hdlrm.runtime.contract.errors import ConfigError, ModelError, one_line
from hdlrm.training.buffers import NStepAccumulator, UniformReplay, make_replay
from hdlrm.training.config import HDLRMConfig
from hdlrm.training.dqn import DQNAgent
from hdlrm.training.envs import EnvFactory, env_type_slots, make_fastsim, true_next_obs
from hdlrm.training.evaluation import evaluate_torch
from hdlrm.training.networks import build_network, count_parameters
from hdlrm.training.shielding import MASK_KEY, TrainingShield

PROGRESS_FIELDS = [
    "step",
    "wall_s",
    "episodes",
    "ep_return",
    "ep_length",
    "ep_success",
    "ep_collision",
    "epsilon",
    "beta",
    "loss",
    "td_loss",
    "grad_penalty",
    "q_mean",
    "grad_norm",
    "td_abs",
    "updates",
    "updates_per_s",
    "env_steps_per_s",
]


#: Config fields a warm start (HDLRMConfig.init_weights) must share with its checkpoint: the network's shapes
#: and what its inputs and outputs mean. A differing action table or scan encoding would load (or fail to
#: load) weights that answer a different question.
WARM_START_FIELDS = (
    "actions", "scan_beams", "scan_history", "scan_normalisation", "control_period_s", "image", "image_size",
    "conv_channels", "scan_feat", "state_feat", "image_feat", "z_dim", "head_hidden", "head_activation",
    "dueling", "guidance_subgoal_distance",
)


def warm_start(agent: DQNAgent, cfg: HDLRMConfig) -> dict[str, Any]:
    """Load ``cfg.init_weights``' online network into ``agent``'s online and target networks; returns what the
    provenance records (path, sha256, the checkpoint's own provenance). ConfigError when the checkpoint is
    unreadable or its config differs on a WARM_START_FIELDS field."""
    path = Path(cfg.init_weights)
    try:
        d = torch.load(path, map_location="cpu", weights_only=False)
        saved = dict(d["config"])  # as written by HDLRMConfig.to_dict (lists, not tuples), not re-validated
        online = d["agent"]["online"]
    except Exception as e:  # not a torch file, or no config / agent in it
        raise ConfigError(f"init_weights: {path} is not an hdlrm-train checkpoint ({type(e).__name__}: {e})") from None
    mine = cfg.to_dict()
    differ = [f"{k} ({saved.get(k)!r} there, {mine[k]!r} here)" for k in WARM_START_FIELDS if saved.get(k) != mine[k]]
    if differ:
        raise ConfigError(f"init_weights: {path} has another network or input: " + "; ".join(differ))
    agent.online.load_state_dict(online)
    agent.target.load_state_dict(online)
    return {
        "path": str(path),
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "provenance": d.get("provenance", {}),
    }


def seed_everything(cfg: HDLRMConfig) -> None:
    random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(max(1, cfg.torch_threads))
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)


def git_commit() -> str:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "training"],
            cwd=here.parent,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def obs_shapes(cfg: HDLRMConfig) -> dict[str, tuple[int, ...]]:
    shapes: dict[str, tuple[int, ...]] = {"scan": (cfg.scan_history, cfg.scan_beams), "state": (5,)}
    spec = cfg.image_spec()
    if spec is not None:
        shapes["image"] = (spec.channels, spec.height, spec.width)
    if cfg.shield_training == "act_and_target":
        shapes[MASK_KEY] = (len(cfg.actions),)  # the shield's candidates, for the targets' masked argmax
    return shapes


def linear(start: float, end: float, frac: float) -> float:
    return start + (end - start) * min(1.0, max(0.0, frac))


@dataclass
class TrainState:
    step: int = 0  # env transitions so far
    vec_steps: int = 0
    episodes: int = 0
    best_sr: float = -1.0
    wall_s: float = 0.0
    last_eval: dict[str, float] = field(default_factory=dict)
    resumes: int = 0


class Trainer:
    def __init__(
        self,
        cfg: HDLRMConfig,
        out_dir: str | Path,
        env_factory: EnvFactory | None = None,
        provenance: dict[str, Any] | None = None,
        tensorboard: bool = True,
        progress: bool = True,
    ):
        cfg.validate()
        self.cfg = cfg
        self.out = Path(out_dir)
        self.ckpt_dir = self.out / "checkpoints"
        self.factory = env_factory or make_fastsim
        self.provenance = dict(provenance or {})
        self.progress = progress
        self.use_tb = tensorboard
        seed_everything(cfg)
        self.net = build_network(cfg)
        self.agent = DQNAgent(cfg, self.net)
        if cfg.init_weights:  # a resume then replaces these with its own latest.pt
            self.provenance["init_weights"] = warm_start(self.agent, cfg)
        self.replay: UniformReplay = make_replay(
            cfg.replay, cfg.replay_size, obs_shapes(cfg), cfg.per_alpha, cfg.per_eps, cfg.seed
        )
        self.rng = np.random.default_rng(cfg.seed + 1)
        self.state = TrainState()
        #: Set (e.g. from a SIGINT/SIGTERM handler) to end training after the current step with a checkpoint.
        self.stop = threading.Event()
        self.interrupted = False

    # --- checkpoints --------------------------------------------------------------------------------------
    def checkpoint(self, name: str, with_replay: bool) -> Path:
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        path = self.ckpt_dir / f"{name}.pt"
        payload = {
            "config": self.cfg.to_dict(),
            "agent": self.agent.state_dict(),
            "train_state": self.state.__dict__,
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "provenance": self.provenance_now(),
        }
        tmp = path.with_suffix(".tmp")
        torch.save(payload, tmp)
        os.replace(tmp, path)
        if with_replay:
            rp = self.ckpt_dir / f"{name}_replay.npz"
            tmp_rp = self.ckpt_dir / f"{name}_replay.tmp.npz"
            arrays: dict[str, Any] = self.replay.state_dict()
            np.savez(tmp_rp, **arrays)
            os.replace(tmp_rp, rp)
        return path

    def provenance_now(self) -> dict[str, Any]:
        p = dict(self.provenance)
        p.update(
            seed=self.cfg.seed,
            env_steps=self.state.step,
            wall_time_s=round(self.state.wall_s, 1),
            best_val_sr=self.state.best_sr,
            git_commit=p.get("git_commit") or git_commit(),
            torch=torch.__version__,
        )
        return p

    def resume(self) -> bool:
        path = self.ckpt_dir / "latest.pt"
        if not path.exists():
            return False
        try:
            d = torch.load(path, weights_only=False)
            self.agent.load_state_dict(d["agent"])
            self.state = TrainState(**d["train_state"])
        except (RuntimeError, EOFError, KeyError, TypeError, pickle.UnpicklingError) as e:
            # before anything is written: the run's files stay as they were (exit 2)
            raise ModelError(f"--resume: {path} is not a usable checkpoint: {one_line(e, 160)}") from None
        self.state.resumes += 1
        self.rng.bit_generator.state = d["rng"]
        torch.set_rng_state(d["torch_rng"])
        rp = self.ckpt_dir / "latest_replay.npz"
        if rp.exists():
            with np.load(rp) as z:
                self.replay.load_state_dict({k: z[k] for k in z.files})
        return True

    # --- main loop ----------------------------------------------------------------------------------------
    def train(self, resume: bool = False) -> TrainState:
        self.out.mkdir(parents=True, exist_ok=True)
        resumed = self.resume() if resume else False
        cfg, st = self.cfg, self.state
        (self.out / "config.toml").write_text(self.cfg.to_toml())
        mode = "a" if resumed else "w"
        prog_f = open(self.out / "progress.csv", mode, newline="")
        eval_f = open(self.out / "eval.csv", mode, newline="")
        shielded = cfg.shield_training != "off"
        prog = csv.DictWriter(prog_f, PROGRESS_FIELDS + (["shield_overrides", "shield_fallbacks"] if shielded else []))
        eval_fields = (
            ["step", "wall_s", "sr"]
            + [f"sr/{t}" for t in dict.fromkeys(cfg.env_types)]
            + ["collision_episodes", "timeouts"]
        )
        evalw = csv.DictWriter(eval_f, eval_fields, extrasaction="ignore")
        if not resumed:
            prog.writeheader()
            evalw.writeheader()
        tb = None
        if self.use_tb:
            from torch.utils.tensorboard import SummaryWriter

            tb = SummaryWriter(str(self.out / "tb"))

        n = cfg.n_envs
        slots = env_type_slots(cfg.env_types, n)
        # Training episodes are seeded from the master seed (a fresh sub-seed after each resume); all stay
        # below the validation base cfg.eval_seed.
        env_seed = cfg.seed + 1000 * st.resumes
        env = self.factory(cfg, n, slots, env_seed)
        obs = env.reset(seed=env_seed)
        # shield_training: the runtime's shield, one per env, once per env step (hdlrm.training.shielding)
        shield = (TrainingShield(env, cfg.actions, cfg.control_period_s, cfg.shield_training_fraction) if shielded
                  else None)
        store_masks = cfg.shield_training == "act_and_target"
        cand = shield.candidates() if shield is not None else None
        nstep = NStepAccumulator(n, cfg.n_step, cfg.gamma)
        ep_ret = np.zeros(n)
        ep_len = np.zeros(n, dtype=np.int64)
        recent: deque[tuple[float, int, float, float]] = deque(maxlen=100)
        metrics_acc: dict[str, list[float]] = {}
        t_start = time.perf_counter() - st.wall_s
        t_log, steps_log, upd_log = time.perf_counter(), st.step, self.agent.n_updates
        next_log = (st.step // cfg.log_every + 1) * cfg.log_every
        next_eval = (st.step // cfg.eval_every + 1) * cfg.eval_every
        next_ckpt = (st.step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        if tb is not None and not resumed:
            tb.add_text("config", "```toml\n" + cfg.to_toml() + "\n```", 0)
        bar = Progress(cfg.total_steps, "train", unit="step", disable=not self.progress, every_s=30.0)
        bar.update(st.step)
        try:
            while st.step < cfg.total_steps:
                if self.stop.is_set():
                    self.interrupted = True
                    break
                frac = st.step / cfg.total_steps
                eps = linear(cfg.eps_start, cfg.eps_end, frac / cfg.eps_decay_fraction)
                beta = linear(cfg.per_beta_start, cfg.per_beta_end, frac)
                actions, _ = self.agent.act(obs, eps, self.rng, shield, cand)
                next_obs, reward, term, trunc, info = env.step(actions)
                term, trunc = np.asarray(term, bool), np.asarray(trunc, bool)
                done = term | trunc
                s_next = true_next_obs(next_obs, info, done)
                cand_next = None
                if shield is not None:
                    cand_next = shield.candidates(ended=done)  # for next_obs: ended rows are new episodes
                    if store_masks and cand is not None:
                        # s' of an ended row is its episode's last observation, which the shield never saw
                        # (terminated: no bootstrap; truncated: the unmasked max)
                        target_mask = cand_next.copy()
                        target_mask[done] = True
                        obs = {**obs, MASK_KEY: cand}
                        s_next = {**s_next, MASK_KEY: target_mask}
                self.replay.add(*nstep.push(obs, actions, reward, s_next, term, trunc))
                if shield is not None and cfg.shield_override_penalty > 0:
                    # shielding with punishment: the greedy actions the shield did not admit, punished
                    extra = shield.punished(obs, reward, s_next, term, cfg.shield_override_penalty,
                                            cfg.shield_override_mode, cfg.gamma)
                    if extra is not None:
                        self.replay.add(*extra)
                ep_ret += reward
                ep_len += 1
                if done.any():
                    succ = np.asarray(info.get("success", np.zeros(n)))
                    coll = np.asarray(info.get("collision", np.zeros(n)))
                    for i in np.nonzero(done)[0]:
                        recent.append((float(ep_ret[i]), int(ep_len[i]), float(succ[i]), float(coll[i])))
                    st.episodes += int(done.sum())
                    ep_ret[done] = 0.0
                    ep_len[done] = 0
                obs = next_obs
                cand = cand_next
                st.step += n
                st.vec_steps += 1
                bar.update(n)

                if (
                    st.step >= cfg.learning_starts
                    and st.vec_steps % cfg.train_freq == 0
                    and len(self.replay) >= cfg.batch_size
                ):
                    for _ in range(cfg.gradient_steps):
                        batch = self.replay.sample(cfg.batch_size, beta)
                        m = self.agent.update(batch)
                        self.replay.update_priorities(batch.indices, np.asarray(m.pop("_td")))
                        for k, v in m.items():
                            metrics_acc.setdefault(k, []).append(v)

                if st.step >= next_log:
                    next_log += cfg.log_every
                    now = time.perf_counter()
                    st.wall_s = now - t_start
                    dt = max(now - t_log, 1e-9)
                    row: dict[str, Any] = {
                        "step": st.step,
                        "wall_s": round(st.wall_s, 1),
                        "episodes": st.episodes,
                        "epsilon": round(eps, 4),
                        "beta": round(beta, 4),
                        "updates": self.agent.n_updates,
                        "updates_per_s": round((self.agent.n_updates - upd_log) / dt, 1),
                        "env_steps_per_s": round((st.step - steps_log) / dt, 1),
                    }
                    if recent:
                        arr = np.array(recent)
                        row.update(
                            ep_return=round(arr[:, 0].mean(), 3),
                            ep_length=round(arr[:, 1].mean(), 1),
                            ep_success=round(arr[:, 2].mean(), 3),
                            ep_collision=round(arr[:, 3].mean(), 3),
                        )
                    for k, vals in metrics_acc.items():
                        row[k] = round(float(np.mean(vals)), 5)
                    if shield is not None:
                        row.update({k: round(v, 4) for k, v in shield.rates().items()})
                    metrics_acc.clear()
                    prog.writerow(row)
                    prog_f.flush()
                    if tb is not None:
                        for k, v in row.items():
                            if k != "step" and isinstance(v, (int, float)):
                                tb.add_scalar(f"train/{k}", v, st.step)
                    bar.set_postfix_str(
                        f"ret={row.get('ep_return', 0)} succ={row.get('ep_success', 0)} eps={eps:.2f} "
                        f"val={st.last_eval.get('sr', float('nan'))}"
                    )
                    t_log, steps_log, upd_log = now, st.step, self.agent.n_updates

                if st.step >= next_eval or st.step >= cfg.total_steps:
                    next_eval += cfg.eval_every
                    self._evaluate(evalw, eval_f, tb, t_start)

                if st.step >= next_ckpt:
                    next_ckpt += cfg.checkpoint_every
                    st.wall_s = time.perf_counter() - t_start
                    self.checkpoint("latest", with_replay=True)
        finally:
            bar.close()
            st.wall_s = time.perf_counter() - t_start
            prog_f.close()
            eval_f.close()
            if tb is not None:
                hparams = {k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                           for k, v in cfg.to_dict().items()}
                tb.add_hparams(hparams, {"hparam/best_val_sr": st.best_sr}, run_name=".")
                tb.close()
        self.checkpoint("latest", with_replay=True)
        if not (self.ckpt_dir / "best.pt").exists():
            self.checkpoint("best", with_replay=False)
        return st

    def _evaluate(self, evalw: csv.DictWriter[str], eval_f: Any, tb: Any, t_start: float) -> None:
        cfg, st = self.cfg, self.state
        if cfg.eval_episodes <= 0:
            return
        res = evaluate_torch(self.net, cfg, self.factory, cfg.eval_episodes, cfg.eval_seed)
        st.last_eval = res
        st.wall_s = time.perf_counter() - t_start
        evalw.writerow({"step": st.step, "wall_s": round(st.wall_s, 1), **{k: round(v, 4) for k, v in res.items()}})
        eval_f.flush()
        if tb is not None:
            for k, v in res.items():
                tb.add_scalar(f"eval/{k}", v, st.step)
        if res["sr"] >= st.best_sr:
            st.best_sr = res["sr"]
            self.checkpoint("best", with_replay=False)
        print(
            f"[eval @ {st.step}] SR {res['sr']:.3f} "
            + " ".join(f"{t}={res[f'sr/{t}']:.2f}" for t in dict.fromkeys(cfg.env_types))
            + f" (best {st.best_sr:.3f})",
            file=sys.stderr,
        )


def describe(cfg: HDLRMConfig) -> str:
    net = build_network(cfg)
    return (
        f"HDLRM: {count_parameters(net):,} params, {len(cfg.actions)} actions, envs {cfg.n_envs} x "
        f"{list(cfg.env_types)}, replay {cfg.replay} {cfg.replay_size}, eta {cfg.eta}, "
        f"adaptive reward {cfg.adaptive_reward}"
    )

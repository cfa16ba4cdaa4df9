"""Every hyperparameter of an HDLRM training run, in one dataclass, loadable from TOML.

The defaults are the paper's where it gives them (Adam 1e-4, replay 1e5, batch 64, gamma 0.95, eq. 6
adaptive reward); everything else is documented per field. A TOML file overrides any subset of fields by
name (top-level keys) through the shared strict loader (:mod:`hdlrm.runtime.contract.config_loader`): an
unknown key is an error with a "did you mean", wrong types are errors (no string -> bool, no float -> int),
``base = "hdlrm.toml"`` in a file inherits another config (ablations change one thing from the shipped one)
and ``--set KEY=VALUE`` overrides are parsed as TOML.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hdlrm.runtime.config import MAX_CONTROL_PERIOD_S, MIN_CONTROL_PERIOD_S
from hdlrm.runtime.contract import config_loader
from hdlrm.runtime.contract.config_loader import parse_override
from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.runtime.contract.model_meta import SCAN_NORMALISATIONS, ImageSpec, ScanSpec, StateSpec

__all__ = ["SHIELD_TRAINING_MODES", "ConfigError", "HDLRMConfig", "default_actions", "parse_override"]

#: HDLRMConfig.shield_training values.
SHIELD_TRAINING_MODES = ("off", "act", "act_and_target")


def default_actions() -> tuple[tuple[float, float], ...]:
    """(v m/s, omega rad/s) table: 4 forward speeds x 5 turn rates, plus turning on the spot both ways.

    Reversing is left out on purpose: the 360 deg LiDAR sees behind, but backing into a crowd is never
    what the metrics reward, and a smaller table learns faster.
    """
    table = [(v, w) for v in (0.2, 0.4, 0.6, 0.8) for w in (-1.2, -0.6, 0.0, 0.6, 1.2)]
    return tuple([(0.0, -1.2), (0.0, 1.2)] + table)


@dataclass
class HDLRMConfig:
    # --- run ------------------------------------------------------------------------------------------
    #: Master seed: network init, exploration, replay sampling and the simulator's training episodes.
    #: Training seeds must stay below 1_000_000 (evaluation seeds start there, see docs/metrics.md).
    seed: int = 0
    #: torch intra-op threads (the machine has 2 cores shared by everyone).
    torch_threads: int = 1
    #: torch.use_deterministic_algorithms (warn-only where an op has no deterministic kernel).
    deterministic: bool = True
    #: Model name/version written into the ONNX metadata.
    model_name: str = "hdlrm-lidar"
    model_version: str = "1"

    # --- environment --------------------------------------------------------------------------------
    n_envs: int = 16
    #: Environment types of the training mix; envs are assigned round-robin (one type per env slot).
    env_types: tuple[str, ...] = ("structured", "semi", "dynamic")
    control_period_s: float = 0.1
    #: Discrete (v, omega) command table = the DQN's actions.
    actions: tuple[tuple[float, float], ...] = field(default_factory=default_actions)
    #: LiDAR bins and history frames (newest first) fed to the 1D CNN; history_stride_s = control period.
    scan_beams: int = 180
    scan_history: int = 3
    #: Scan input scaling, one of hdlrm.runtime.contract.model_meta.SCAN_NORMALISATIONS ("range_over_max", "log_range").
    scan_normalisation: str = "range_over_max"
    #: Optional camera branch: "" (LiDAR only), "depth" or "rgbd" (128 x 128).
    image: str = ""
    image_size: int = 128

    # --- reward (eq. 5-6 are computed by the simulator; this selects adaptive vs fixed weights) --------
    #: True: alpha = 1 + 0.3 rho, beta = 1 + 0.2 sigma_v^2, lambda = 0.5 (1 + rho) (eq. 6);
    #: False: the fixed-weight ablation alpha = beta = 1, lambda = 0.5.
    adaptive_reward: bool = True
    #: Reward component scales passed to the simulator (hdlrm.sim_bridge.task.reward.RewardConfig; same defaults).
    reward_progress_scale: float = 2.5
    reward_success_bonus: float = 10.0
    reward_collision_penalty: float = 10.0
    reward_near_miss_penalty: float = 0.2
    reward_time_cost: float = 0.01
    #: Goal the state input sees (docs/guidance.md): "none" = the goal itself; "map" / "online" = the sub-goal
    #: ``guidance_lookahead_m`` along a path planned on the world's true map / on a map built from the scans;
    #: "mixed" = half the env slots each. Recorded in the ONNX metadata as goal_source.
    guidance: str = "none"
    guidance_lookahead_m: float = 1.5
    #: With sub-goals, the goal distance the state input sees: "lookahead" = the distance to the sub-goal
    #: (<= guidance_lookahead_m); "path" = that plus the path's cost-to-go from the sub-goal to the goal, so
    #: the policy knows how far it still has to go (in the open: the goal itself). Recorded in the ONNX
    #: metadata as subgoal_distance; the runtime and hdlrm-eval follow it.
    guidance_subgoal_distance: str = "lookahead"
    #: Safety shield during training (issue 12; hdlrm.training.shielding, the runtime's
    #: hdlrm.runtime.control.shield with the simulated robot's radius and acceleration limits, as
    #: ``hdlrm-eval --shield on``): "off"; "act" = the agent acts through the shield (greedy: the best-Q
    #: admissible action, or the shield's fallback; exploration: a random admissible action), and so does
    #: validation; "act_and_target" = also the Bellman target's argmax over s' is restricted to the actions
    #: the shield admitted at s' (masks stored in the replay buffer).
    shield_training: str = "off"
    #: With shield_training on, range (0, 1]: the fraction of the training envs (the first
    #: round(fraction x n_envs); env types are dealt round-robin, so every type gets its share) that act through
    #: the shield; the others act as with "off" (their masks: every action). 1 = all. A policy trained wholly
    #: behind the shield never learns to keep its own distance from people who do not see it (docs/shield.md,
    #: "`act` at 250k steps"); one trained wholly without it never sees the states the shield leads it into.
    #: Validation acts behind the shield either way.
    shield_training_fraction: float = 1.0
    #: With shield_training on, >= 0: "shielding with punishment" (Alshiekh et al. 2018). When the shield
    #: keeps a shielded env's greedy action from being taken (the unshielded argmax is not admissible), the
    #: replay also gets that action as a one-step transition punished by shield_override_penalty
    #: (shield_override_mode), besides the transition of the action taken. The network then learns what the
    #: shield forbids instead of coming to lean on it (docs/shield.md, "Fine-tuning the shipped policy behind
    #: the shield"). 0 = off; the simulator's collision penalty (reward_collision_penalty, 10) is the scale.
    shield_override_penalty: float = 0.0
    #: How the punished transition ends: "terminal" (reward -penalty, no bootstrap: the blocked action is as
    #: bad as a short episode that ends there) or "relative" (the taken action's one-step reward - penalty,
    #: bootstrapping from the same s': the blocked action is worth penalty less than what the shield did
    #: instead, so states near obstacles keep their value and only the choice among actions is taught).
    shield_override_mode: str = "terminal"

    #: Warm start: "" (default: a fresh network) or the path (relative to the working directory) of an
    #: hdlrm-train checkpoint (``checkpoints/best.pt`` of an earlier run) whose online network weights start
    #: both the online and the target network. Optimiser, schedule (epsilon, PER beta), replay and counters
    #: start fresh, so lower ``eps_start`` for a fine-tune. The checkpoint's config must agree on every
    #: field in hdlrm.training.trainer.WARM_START_FIELDS (the network's shapes and what its inputs mean);
    #: anything else (env mix, reward, shield_training, ...) may differ: that is what a fine-tune changes.
    init_weights: str = ""

    # --- schedule -----------------------------------------------------------------------------------
    #: Total environment steps (transitions over all envs).
    total_steps: int = 300_000
    #: Transitions collected before the first gradient update.
    learning_starts: int = 5_000
    #: Gradient steps are taken every ``train_freq`` vector steps (each vector step = n_envs transitions).
    train_freq: int = 1
    gradient_steps: int = 1

    # --- DQN ----------------------------------------------------------------------------------------
    lr: float = 1e-4
    adam_eps: float = 1e-8
    batch_size: int = 64
    gamma: float = 0.95
    #: Hard target sync every ``target_update_period`` gradient steps when tau == 1, else Polyak
    #: averaging phi- <- tau phi + (1 - tau) phi- after every gradient step.
    target_update_period: int = 1_000
    tau: float = 1.0
    double_dqn: bool = True
    dueling: bool = True
    n_step: int = 1
    #: "huber" (smooth L1, delta = huber_delta) or "mse" (eq. 4 as written).
    loss: str = "huber"
    huber_delta: float = 1.0
    #: Global grad-norm clip (0 = off).
    max_grad_norm: float = 10.0
    #: eq. 7: weight of the gradient penalty eta * ||d Q(s,a) / d z||^2 (0 = off).
    eta: float = 1e-3

    # --- exploration (linear epsilon decay over a fraction of total_steps) ---------------------------
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_fraction: float = 0.3

    # --- replay ("dynamic memory") ------------------------------------------------------------------
    replay_size: int = 100_000
    #: "prioritized" (proportional PER with a sum tree) or "uniform".
    replay: str = "prioritized"
    per_alpha: float = 0.6
    per_beta_start: float = 0.4
    #: beta anneals linearly to 1 over the whole run.
    per_beta_end: float = 1.0
    per_eps: float = 1e-3

    # --- network ------------------------------------------------------------------------------------
    conv_channels: tuple[int, ...] = (16, 32, 32)
    scan_feat: int = 256
    state_feat: int = 64
    image_feat: int = 128
    z_dim: int = 256
    head_hidden: int = 128
    #: Head activation: 'elu' (smooth, so eq. 7's penalty also trains perception), 'relu' or 'silu'.
    head_activation: str = "elu"

    # --- evaluation / logging -----------------------------------------------------------------------
    #: Periodic greedy evaluation every ``eval_every`` env steps on validation seeds (not the test seeds),
    #: ``eval_episodes`` per env type; the best checkpoint is chosen on it.
    eval_every: int = 25_000
    eval_episodes: int = 30
    #: Validation sim seed: episode_seed("train", 333_000, k) = 999_000 + k, inside the training range
    #: (< 1_000_000) but apart from the training episodes of seeds 0-8 (s * 100_003 + k) and from test seeds.
    eval_seed: int = 333_000
    log_every: int = 2_000
    checkpoint_every: int = 25_000

    # ------------------------------------------------------------------------------------------------
    def validate(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ConfigError(msg)

        need(0 <= self.seed < 1_000_000, f"seed must be in [0, 1_000_000) (got {self.seed})")
        for f in dataclasses.fields(self):  # nan passes every "x > 0" check's negation; inf trains to nan
            value = getattr(self, f.name)
            need(not (isinstance(value, float) and not math.isfinite(value)), f"{f.name} must be finite (got {value})")
        need(MIN_CONTROL_PERIOD_S <= self.control_period_s <= MAX_CONTROL_PERIOD_S,
             f"control_period_s must be in [{MIN_CONTROL_PERIOD_S:g}, {MAX_CONTROL_PERIOD_S:g}] s, the runtime's "
             f"range for a model (got {self.control_period_s})")
        for name in ("torch_threads", "eval_every", "eval_episodes", "log_every", "checkpoint_every", "scan_feat",
                     "state_feat", "image_feat", "z_dim", "head_hidden"):
            need(getattr(self, name) >= 1, f"{name} must be >= 1 (got {getattr(self, name)})")
        need(all(c >= 1 for c in self.conv_channels), f"conv_channels must all be >= 1 (got {self.conv_channels})")
        need(self.image_size >= 8, f"image_size must be >= 8 (got {self.image_size})")
        need(self.adam_eps > 0 and self.huber_delta > 0 and self.per_eps > 0,
             f"adam_eps, huber_delta and per_eps must be > 0 (got {self.adam_eps}, {self.huber_delta}, {self.per_eps})")
        need(self.max_grad_norm >= 0, f"max_grad_norm must be >= 0, 0 = off (got {self.max_grad_norm})")
        need(self.per_alpha >= 0 and 0 <= self.per_beta_start <= 1 and 0 <= self.per_beta_end <= 1,
             f"need per_alpha >= 0 and per_beta_start, per_beta_end in [0, 1] (got {self.per_alpha}, "
             f"{self.per_beta_start}, {self.per_beta_end})")
        need(self.n_envs >= 1, "n_envs must be >= 1")
        need(len(self.env_types) >= 1, "env_types must name at least one environment type")
        from hdlrm.sim_bridge.worlds import env_types as registered

        known = registered()
        for t in self.env_types:
            if t.endswith(".toml"):
                need(Path(t).is_file(), f"env_types: world file {t} not found")
            else:
                need(t in known, f"env_types: unknown environment type '{t}' (registered: {', '.join(known)}; "
                     "or a world file path ending in .toml)")
        need(len(self.actions) >= 2, "actions needs at least two (v, omega) pairs")
        for a in self.actions:
            need(len(a) == 2 and all(math.isfinite(x) for x in a), f"action {a} is not a finite (v, omega) pair")
        need(self.scan_history >= 1 and self.scan_beams >= 8, "scan_history >= 1 and scan_beams >= 8")
        need(self.scan_normalisation in SCAN_NORMALISATIONS, f"scan_normalisation must be one of {SCAN_NORMALISATIONS}")
        need(self.guidance in ("none", "map", "online", "mixed"), "guidance must be none, map, online or mixed")
        need(self.guidance_lookahead_m > 0, "guidance_lookahead_m must be > 0")
        need(self.guidance_subgoal_distance in ("lookahead", "path"),
             f"guidance_subgoal_distance must be 'lookahead' or 'path' (got '{self.guidance_subgoal_distance}')")
        need(self.shield_training in SHIELD_TRAINING_MODES,
             f"shield_training must be one of {', '.join(SHIELD_TRAINING_MODES)} (got '{self.shield_training}')")
        need(0 < self.shield_training_fraction <= 1,
             f"shield_training_fraction must be in (0, 1] (got {self.shield_training_fraction})")
        need(not self.init_weights or Path(self.init_weights).is_file(),
             f"init_weights: checkpoint {self.init_weights} not found")
        need(math.isfinite(self.shield_override_penalty) and self.shield_override_penalty >= 0,
             f"shield_override_penalty must be finite and >= 0 (got {self.shield_override_penalty})")
        need(self.shield_override_mode in ("terminal", "relative"),
             f"shield_override_mode must be 'terminal' or 'relative' (got '{self.shield_override_mode}')")
        need(self.image in ("", "depth", "rgbd"), f"image must be '', 'depth' or 'rgbd' (got '{self.image}')")
        need(0 < self.gamma < 1, "gamma must be in (0, 1)")
        need(self.lr > 0, f"lr must be > 0 (got {self.lr})")
        need(self.batch_size >= 1, f"batch_size must be >= 1 (got {self.batch_size})")
        need(0 < self.tau <= 1, "tau must be in (0, 1]")
        need(self.target_update_period >= 1, "target_update_period must be >= 1")
        need(self.n_step >= 1, "n_step must be >= 1")
        need(self.loss in ("huber", "mse"), f"loss must be 'huber' or 'mse' (got '{self.loss}')")
        need(self.eta >= 0, "eta must be >= 0")
        need(self.replay in ("prioritized", "uniform"), f"replay must be 'prioritized' or 'uniform' ({self.replay})")
        need(self.replay_size >= self.batch_size, "replay_size must be >= batch_size")
        need(0 <= self.eps_end <= self.eps_start <= 1, "need 0 <= eps_end <= eps_start <= 1")
        need(0 < self.eps_decay_fraction <= 1, "eps_decay_fraction must be in (0, 1]")
        need(self.train_freq >= 1 and self.gradient_steps >= 0, "train_freq >= 1, gradient_steps >= 0")
        need(self.total_steps >= 1 and self.learning_starts >= 0,
             f"need total_steps >= 1 and learning_starts >= 0 (got {self.total_steps}, {self.learning_starts})")
        need(self.head_activation in ("relu", "elu", "silu"), f"head_activation '{self.head_activation}' unknown")
        need(len(self.conv_channels) >= 1, "conv_channels needs at least one layer")
        need(self.eval_seed + 100_000 <= 1_000_000, "eval_seed must leave room below 1_000_000")

    # --- derived specs (what the ONNX metadata will declare) -------------------------------------------
    def scan_spec(self) -> ScanSpec:
        return ScanSpec(beams=self.scan_beams, history=self.scan_history, history_stride_s=self.control_period_s,
                        normalisation=self.scan_normalisation)

    def state_spec(self) -> StateSpec:
        return StateSpec()

    def image_spec(self) -> ImageSpec | None:
        if not self.image:
            return None
        return ImageSpec(kind=self.image, height=self.image_size, width=self.image_size)

    # --- (de)serialisation -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["actions"] = [list(a) for a in self.actions]
        d["env_types"] = list(self.env_types)
        d["conv_channels"] = list(self.conv_channels)
        return d

    def to_toml(self) -> str:
        text: str = config_loader.to_toml(self)
        return text

    @classmethod
    def from_dict(cls, d: dict[str, Any], base: HDLRMConfig | None = None) -> HDLRMConfig:
        """``base`` (default: the defaults) with the keys of ``d`` replaced, type-checked and validated."""
        cfg: HDLRMConfig = config_loader.from_dict(cls, d, base=base)
        cfg.validate()
        return cfg

    @classmethod
    def from_toml(cls, path: str | Path, overrides: dict[str, Any] | None = None) -> HDLRMConfig:
        """A config file (``base = "other.toml"`` inheritance, relative to the file, cycles refused), then
        ``overrides`` (key -> value, dotted keys allowed). Errors name the file and the key."""
        data = config_loader.apply_overrides(config_loader.load_toml(path), (overrides or {}).items())
        try:
            return cls.from_dict(data)
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from None

"""Stable-Baselines3 models as runtime policies: a DQN trained with SB3 on ``gym.make("hdlrm/Nav-v0")``
becomes a checked ONNX policy through the same export path as the project's own trainer.

The SB3 file holds weights and spaces but not the task (action table, scan scaling, control period); those
come from an HDLRM training config (``training/configs/hdlrm.toml`` by default, which is what
``gym.make("hdlrm/Nav-v0")`` simulates). The model's observation and action spaces must match it exactly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from hdlrm.runtime.contract.errors import ExportInputError, one_line
from hdlrm.training.config import HDLRMConfig

#: The config ``gym.make("hdlrm/Nav-v0")`` defaults to (tests/sim/test_gym_env.py checks they agree).
SHIPPED_CONFIG = Path(__file__).resolve().parent / "configs" / "hdlrm.toml"


class SB3QNetwork(nn.Module):
    """SB3's ``QNetwork`` (Dict observations) with the runtime's positional ``(scan, state) -> q`` signature."""

    has_image = False

    def __init__(self, q_net: nn.Module):
        super().__init__()
        self.q_net = q_net

    def forward(self, scan: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.q_net({"scan": scan, "state": state})  # type: ignore[no-any-return]


def load_sb3_dqn(path: str | Path, config: str | Path | None = None) -> tuple[HDLRMConfig, SB3QNetwork,
                                                                           dict[str, Any]]:
    """(task config, network, provenance) from an SB3 DQN ``.zip``; raises ExportError on any mismatch."""
    try:
        from stable_baselines3 import DQN
    except ImportError:
        raise ExportInputError("--from-sb3 needs stable-baselines3: pip install 'hdlrm[sb3]'") from None
    p = Path(path)
    if not p.is_file():
        raise ExportInputError(f"SB3 model not found: {p}")
    cfg = HDLRMConfig.from_toml(config or SHIPPED_CONFIG)
    try:
        model = DQN.load(str(p), device="cpu")
    except Exception as e:  # noqa: BLE001 - SB3/zip/pickle raise many types; the message is what matters
        raise ExportInputError(f"{p} is not a loadable SB3 DQN model: {one_line(e, 200)}") from None
    spaces = getattr(model.observation_space, "spaces", None)
    if spaces is None or set(spaces) != {"scan", "state"}:
        raise ExportInputError(f"{p}: expected Dict observations with 'scan' and 'state' (LiDAR models), "
                          f"got {model.observation_space}")
    want_scan = (cfg.scan_history, cfg.scan_beams)
    if tuple(spaces["scan"].shape) != want_scan or tuple(spaces["state"].shape) != (5,):
        raise ExportInputError(f"{p}: observation shapes scan {tuple(spaces['scan'].shape)}, state "
                          f"{tuple(spaces['state'].shape)} do not match the task config (scan {want_scan}, state (5,))")
    n_actions = int(getattr(model.action_space, "n", -1))
    if n_actions != len(cfg.actions):
        raise ExportInputError(f"{p}: {n_actions} actions, but the task config's table has {len(cfg.actions)}")
    net = SB3QNetwork(model.q_net)
    net.eval()
    cfg.model_name = f"sb3-dqn-{p.stem}"
    provenance = {"trainer": "stable-baselines3", "sb3_model": str(p), "task_config": str(config or SHIPPED_CONFIG),
                  "num_timesteps": int(model.num_timesteps)}
    return cfg, net, provenance

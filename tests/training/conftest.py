"""Make tests/training importable (pytest runs in importlib mode) and share tiny configs."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)


@pytest.fixture
def tiny_cfg():
    from hdlrm.training.config import HDLRMConfig

    return HDLRMConfig(
        n_envs=4,
        total_steps=400,
        learning_starts=100,
        replay_size=1000,
        eval_every=400,
        eval_episodes=2,
        log_every=100,
        checkpoint_every=200,
        conv_channels=(4, 8),
        scan_feat=32,
        state_feat=8,
        z_dim=32,
        head_hidden=16,
        target_update_period=20,
    )

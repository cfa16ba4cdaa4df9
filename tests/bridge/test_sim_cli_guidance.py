"""`hdlrm-runtime --sim` hands the policy the guidance the runtime config asks for, with the simulator as
the map server (a policy trained on sub-goals is not driven goal-direct by the demo)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

pytest.importorskip("pybullet")

from helpers.greedy_policy import build as build_greedy  # noqa: E402

from hdlrm.runtime.config import RuntimeConfig  # noqa: E402
from hdlrm.sim_bridge.bullet.sim_in_the_loop import run_from_runtime_cli, sim_guidance  # noqa: E402


@pytest.mark.parametrize(("mode", "online", "want"), [
    ("auto", True, "map"), ("auto", False, "map"), ("off", True, "none"), ("map", True, "map"),
    ("plan", False, "map"), ("online", True, "online"), ("online", False, "none"),
])
def test_auto_follows_the_runtime_config(mode, online, want):
    cfg = RuntimeConfig()
    cfg.guidance.mode, cfg.guidance.online = mode, online
    assert sim_guidance("auto", cfg) == want
    for explicit in ("none", "map", "online"):
        assert sim_guidance(explicit, cfg) == explicit


def test_sim_cli_runs_with_the_default_guidance(tmp_path, capsys):
    model = build_greedy(tmp_path / "greedy.onnx")
    out = tmp_path / "out.json"
    rc = run_from_runtime_cli(SimpleNamespace(model=str(model), config=None),
                              ["--env-type", "semi", "--episodes", "1", "--json", str(out)])
    assert rc == 0
    assert "guidance map" in capsys.readouterr().out  # deploy defaults: mode auto; the simulator serves the map
    assert json.loads(out.read_text())[0]["episodes"] == 1
    assert run_from_runtime_cli(SimpleNamespace(model=str(model), config=None), ["--guidance", "bogus"]) == 2

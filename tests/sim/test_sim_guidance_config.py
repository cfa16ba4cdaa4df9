"""SimGuidanceConfig checks every field on construction (a ConfigError, which is a ValueError, naming the field),
with the runtime's [guidance] ranges for the fields the runtime has too; hdlrm-eval turns a bad --lookahead into
exit 2 with one line."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from hdlrm.runtime.config import GuidanceConfig
from hdlrm.runtime.contract.config_loader import field_range
from hdlrm.runtime.contract.errors import ConfigError
from hdlrm.sim_bridge.evaluation.cli import main as eval_main
from hdlrm.sim_bridge.fast.guidance import SimGuidance, SimGuidanceConfig, for_model
from hdlrm.sim_bridge.fast.vec_env import VecNavSim

#: SimGuidanceConfig field -> the runtime's GuidanceConfig field whose range it takes
RUNTIME_NAME = {"lookahead_m": "lookahead_m", "robot_radius_m": "robot_radius_m", "inflation_m": "inflation_m",
                "plan_resolution_m": "plan_resolution_m", "blocked_ahead_m": "blocked_ahead_m",
                "plan_margin_m": "plan_margin_m", "resolution_m": "online_resolution_m", "rate_hz": "rate_hz",
                "replan_period_s": "replan_period_s", "online_size_m": "online_size_m"}

BAD: list[tuple[str, Any]] = [
    ("rate_hz", 0), ("rate_hz", 0.0), ("rate_hz", -5.0), ("rate_hz", math.nan), ("rate_hz", math.inf),
    ("lookahead_m", 0.0), ("lookahead_m", 0.1), ("lookahead_m", 11.0), ("lookahead_m", "1.5"),
    ("robot_radius_m", -0.1), ("inflation_m", -1.0), ("plan_resolution_m", -0.2), ("plan_resolution_m", 3.0),
    ("blocked_ahead_m", -1.0), ("plan_margin_m", 60.0), ("resolution_m", 0.0), ("resolution_m", 0.001),
    ("replan_period_s", 0.0), ("online_size_m", 1.0), ("online_size_m", 1000.0),
    ("max_replans_per_step", -1), ("max_replans_per_step", 2.5), ("max_replans_per_step", True),
    ("keep_tolerance", -0.1), ("keep_tolerance", math.inf), ("subgoal_distance", "far"), ("online_map", {}),
]


@pytest.mark.parametrize(("name", "value"), BAD, ids=[f"{n}={v!r}" for n, v in BAD])
def test_a_bad_value_is_a_clear_value_error(name: str, value: Any) -> None:
    with pytest.raises(ValueError, match=rf"^SimGuidanceConfig\.{name} = ") as e:
        SimGuidanceConfig(**{name: value})
    assert isinstance(e.value, ConfigError) and "\n" not in str(e.value)


def test_the_runtime_fields_take_the_runtime_ranges_and_their_bounds_are_accepted() -> None:
    runtime = {f.name: f for f in dataclasses.fields(GuidanceConfig)}
    sim = {f.name: f for f in dataclasses.fields(SimGuidanceConfig)}
    for name, rt in RUNTIME_NAME.items():
        lo, hi = field_range(runtime[rt]) or (None, None)
        assert field_range(sim[name]) == (lo, hi), name
        assert lo is not None and hi is not None
        SimGuidanceConfig(**{name: lo})
        SimGuidanceConfig(**{name: hi})
    # every number has a range; the defaults, numpy scalars and the lead's subgoal_distance field are accepted
    assert all(field_range(f) is not None for f in sim.values() if f.name not in ("online_map", "subgoal_distance"))
    SimGuidanceConfig(max_replans_per_step=np.int64(0), keep_tolerance=0.0, rate_hz=np.float32(10.0),
                      subgoal_distance="path")
    with pytest.raises(ValueError, match="rate_hz"):  # replace() (for_model's) checks too
        dataclasses.replace(SimGuidanceConfig(), rate_hz=0.0)
    assert for_model(None, object()) == SimGuidanceConfig()


def test_online_guidance_with_the_lowest_rate_runs() -> None:
    """rate_hz at its lower bound: a tick every 20 control steps, not a ZeroDivisionError."""
    sim = VecNavSim(2, "structured", 0, [(0.0, 0.0), (0.4, 0.0)], split="eval")
    g = SimGuidance("online", 2, SimGuidanceConfig(rate_hz=0.5))
    obs = sim.reset()
    for _ in range(3):
        g.apply(sim, {**sim.raw_observation(), **obs})
        obs = sim.step(np.ones(2, np.int64))[0]
    assert g.tick_steps == 20 and g.replans >= 2


def test_eval_cli_rejects_a_lookahead_out_of_range(capsys: pytest.CaptureFixture[str]) -> None:
    rc = eval_main(["--policy", "greedy", "--env-type", "semi", "--episodes", "1", "--guidance", "map",
                    "--lookahead", "0", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "lookahead_m" in err and "Traceback" not in err

"""``hdlrm-eval --backend pybullet --shield on`` hands the shield (and the planners) the beams the runtime loop
would: the driver's REP 117 ranges (too close = -inf) cleaned by the runtime's own functions, never pybullet's
raw ranges."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pybullet")

from hdlrm.runtime.contract.observation import clean_ranges, policy_ranges  # noqa: E402
from hdlrm.runtime.control.shield import ShieldedPolicy  # noqa: E402
from hdlrm.sim_bridge.bullet.bridge import BridgeSim, SensorFrame, driver_ranges  # noqa: E402
from hdlrm.sim_bridge.bullet.evaluation import run_pybullet  # noqa: E402
from hdlrm.sim_bridge.evaluation.cli import shield_params  # noqa: E402
from hdlrm.sim_bridge.worlds import default_config  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[2] / "deploy" / "policy.onnx"
STEPS = 12  # control steps looked at (the episode is cut there: the robot is boxed in by the injected beams)


class _Enough(Exception):
    """Ends the episode early once the test has seen what it needs."""


@pytest.mark.skipif(not SHIPPED.is_file(), reason="deploy/policy.onnx is not in the tree")
def test_pybullet_shield_gets_the_runtime_loops_cleaned_ranges(monkeypatch: pytest.MonkeyPatch) -> None:
    lid = default_config("structured").lidar
    beam = lambda angle: int(round((angle - lid.angle_min) / lid.angle_increment)) % lid.beams  # noqa: E731
    ahead = np.arange(beam(0.0) - 3, beam(0.0) + 4)  # an object closer than range_min straight ahead
    nan_beam, long_beam, short_beam = beam(math.pi / 2), beam(-math.pi / 2), beam(3.0)
    raw_scans: list[np.ndarray] = []
    sense = BridgeSim.sense

    def sense_with_bad_beams(self: BridgeSim) -> SensorFrame:
        frame = sense(self)
        r = frame.ranges
        r[ahead] = 0.05  # below range_min: the driver reports -inf ("too close")
        r[short_beam] = -np.inf
        r[nan_beam] = np.nan  # an erroneous measurement
        r[long_beam] = lid.range_max + 0.05  # noise past range_max: the driver reports +inf
        raw_scans.append(r.copy())
        return frame

    monkeypatch.setattr(BridgeSim, "sense", sense_with_bad_beams)
    decisions: list[float] = []
    act = ShieldedPolicy.act

    def recording_act(self: ShieldedPolicy, obs: Any) -> Any:
        a = act(self, obs)
        decisions.append(float(a.v[0]))
        return a

    monkeypatch.setattr(ShieldedPolicy, "act", recording_act)
    seen: list[np.ndarray] = []

    def on_step(obs: dict[str, Any]) -> None:
        seen.append(np.array(obs["ranges"][0]))
        if len(seen) > STEPS:
            raise _Enough

    robot = default_config("structured").robot
    with pytest.raises(_Enough):
        run_pybullet(str(SHIPPED), "structured", 1, seed=0, shield=shield_params(robot), on_step=on_step)
    assert len(seen) == STEPS + 1 and len(decisions) == STEPS
    assert raw_scans  # the injected scans were the ones sensed
    for r in seen:
        assert not np.isnan(r).any() and not np.isneginf(r).any()
        finite = r[np.isfinite(r)]
        assert (finite >= lid.range_min).all() and (finite <= lid.range_max).all()
        assert (r[ahead] == np.float32(lid.range_min)).all()  # too close: an obstacle at range_min
        assert r[short_beam] == np.float32(lid.range_min)
        assert r[nan_beam] == np.float32(lid.range_min)  # invalid: range_min, never free space
        assert r[long_beam] == np.inf  # no return
    # exactly the runtime loop's numbers for the LaserScan the driver publishes (ControlLoop._scan_frame, then
    # the loop's policy ranges), for some sensed scan
    expected = [policy_ranges(clean_ranges(driver_ranges(s, lid), lid.range_min, lid.range_max)[0], lid.range_min)
                for s in raw_scans]
    for r in seen:
        assert any(np.array_equal(r, e) for e in expected)
    # and the shield acts on them: with something inside the footprint straight ahead no forward action is taken
    assert max(decisions) <= 0.0

"""The warm-up run at start (every code path once, on a synthetic scan) is not a cycle: it must not show in
status (shield decisions / overrides / fallbacks, latency, scans)."""

from __future__ import annotations

from helpers.loop_rig import goal_msg, make_rig

from hdlrm.runtime.config import RuntimeConfig


def test_warm_up_is_not_counted(tmp_path):
    cfg = RuntimeConfig()
    assert cfg.shield.enabled  # the default: the policy acts through the shield
    rig = make_rig(tmp_path, cfg)
    try:
        loop = rig.loop
        assert loop.shield is not None
        st = loop.status()
        assert st["shield"] == {"enabled": True, "decisions": 0, "overrides": 0, "fallbacks": 0}
        assert st["shield_overrides"] == 0 and st["latency"]["cycles"] == 0 and st["scans"] == 0
        loop.on_goal(goal_msg(5.0, 0.0))
        rig.step(0.1)
        assert loop.status()["shield"]["decisions"] == 1  # the first real cycle is counted
        loop.warm_up()  # called again (it is public): still only real cycles count
        assert loop.status()["shield"]["decisions"] == 1
    finally:
        rig.close()

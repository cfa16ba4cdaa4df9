"""Prototype (docs/shield.md, "The static check as 'one step, then brake'"; dropped): the shield's static check on
"the action for BRAKE_STEPS control periods, then a full stop at the limits" rollouts instead of "hold the action
for ttc_min_s". Measured at 070701a (old geometry); the shield's internals it uses may have changed since.

    BRAKE=1 BRAKE_STEPS=1 python static_brake_prototype.py --policy deploy/policy.onnx --env-type semi \
        --episodes 300 --seed 0 --guidance map --shield on

SHIELD_SET='key=value,...' overrides ShieldParams as well; without BRAKE=1 it is plain hdlrm-eval."""
import os
import sys
from dataclasses import replace

import numpy as np

from hdlrm.runtime.control import shield as S
from hdlrm.sim_bridge.evaluation import cli

_orig = cli.shield_params


def patched(robot):
    p = _orig(robot)
    kv = {}
    for item in filter(None, os.environ.get("SHIELD_SET", "").split(",")):
        k, v = item.split("=")
        cur = getattr(p, k)
        kv[k] = type(cur)(v) if not isinstance(cur, bool) else v.lower() in ("1", "true")
    return replace(p, **kv)


cli.shield_params = patched
NB = int(os.environ.get("BRAKE_STEPS", "1"))


class BrakeShield(S.SafetyShield):
    def __init__(self, actions, params=None):
        super().__init__(actions, params)
        self._ks_real = self._k_static
        p = self.p
        self._brake_drop_n = np.stack([p.accel_max_mps2 * np.maximum(self._tcol - NB * self.dt, 0.0),
                                       p.alpha_max_radps2 * np.maximum(self._tcol - NB * self.dt, 0.0)])

    def admissible(self, ranges, angle_min, angle_increment, v0, w0, pose=(0.0, 0.0, 0.0), t=0.0):
        self._k_static = 0
        try:
            ok, n_moving = super().admissible(ranges, angle_min, angle_increment, v0, w0, pose, t)
        finally:
            self._k_static = self._ks_real
        if self._last_near is None:
            return ok, n_moving
        self._ensure_rollouts()
        # the first NB steps as the hold rollout, then speed and yaw rate fall to zero at the limits
        vw1 = self._vw[:, NB - 1:NB, :]
        vwb = np.abs(vw1) - self._brake_drop_n
        np.maximum(vwb, 0.0, out=vwb)
        vwb *= np.sign(vw1)
        vwb[:, :NB, :] = self._vw[:, :NB, :]
        heading = self._heading_sum @ vwb[1]
        cs = np.empty_like(vwb)
        np.cos(heading, out=cs[0])
        np.sin(heading, out=cs[1])
        cs *= vwb[0]
        xy = self._position_sum @ cs  # (2, T, A)
        n_t, n_a = xy.shape[1], xy.shape[2]
        xy1 = np.ones((3, n_t * n_a))
        xy1[:2] = xy.reshape(2, -1)
        neg = -(xy1[0] ** 2 + xy1[1] ** 2)
        rows = self._last_geom.rows(self._last_near)
        d2 = np.minimum.reduce(rows @ xy1, axis=0)
        viol = (d2 < neg).reshape(n_t, n_a).any(axis=0)
        return ok & ~viol, n_moving

    def _static_violations(self, out):
        rows = self._last_geom.rows(self._last_near)
        n_a, n_t = self._n_actions, self.p.steps
        d2 = np.minimum.reduce(rows @ self._xy1, axis=0)
        np.less(d2.reshape(n_t, n_a), self._neg_norm2.reshape(n_t, n_a), out=out)


if os.environ.get("BRAKE", "0") == "1":
    S.SafetyShield = BrakeShield
sys.exit(cli.main(sys.argv[1:]))

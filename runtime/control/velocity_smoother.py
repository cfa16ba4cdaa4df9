"""Velocity smoother: the commanded (v, omega) changes by at most the robot's acceleration limits per cycle.

A stage of its own after the policy and the safety rules, as Nav2's velocity_smoother sits between the
controller and the base: the policy picks an action from its table every cycle (0.8 m/s forward one cycle,
a turn in place the next), and the smoother turns that into a command the drive can follow,
``v_k = v_{k-1} + clip(v_target - v_{k-1}, ±a_max · dt)`` (the same for omega with alpha_max), where
``dt`` is the time since the previous command, at most one control period (the step the fast simulator
applies its own acceleration clip over, so the runtime commands what the policy was trained to expect; a
long pause after a stop does not allow a jump either). It is open loop: it ramps from its own last command,
not from odometry, so a noisy velocity estimate cannot make it jump.

**Stops are never smoothed.** Any full stop (estop, stale or missing data, stall, deadline, goal reached,
...) goes to zero at once and resets the smoother to rest (:meth:`VelocitySmoother.stop`); a linear-only
stop (the collision guard) zeroes v at once and smooths only omega. How fast the wheels then actually stop
is the motor controller's business (an ODrive's own deceleration ramp / current limits), not this stage's.

Units: m/s, rad/s, m/s², rad/s², seconds on the loop's clock. Numpy-free and thread-agnostic: the loop calls
it under its state lock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: A target closer than this to the command it replaces counts as reached (float noise is not "limiting").
_EPS = 1e-9


@dataclass(frozen=True)
class SmoothedCommand:
    """What the smoother makes of one target: the command to send and whether it differs from the target."""

    v: float
    omega: float
    limited: bool


def _step(current: float, target: float, max_change: float, limit_deceleration: bool) -> float:
    """``current`` moved toward ``target`` by at most ``max_change`` (a move toward zero without crossing it
    is free when deceleration is not limited)."""
    delta = target - current
    if not limit_deceleration and abs(target) <= abs(current) and target * current >= 0.0:
        return target
    return current + max(-max_change, min(max_change, delta))


class VelocitySmoother:
    """Limits the change of the commanded (v, omega) to ``max_linear_accel`` / ``max_angular_accel`` per
    second, over steps of at most ``max_dt_s``. ``enabled=False``: commands pass unchanged (the state is
    still tracked). ``limit_deceleration=False``: slowing toward zero in the same direction passes at
    once; speeding up and reversing stay limited."""

    def __init__(self, max_linear_accel: float, max_angular_accel: float, max_dt_s: float, *,
                 enabled: bool = True, limit_deceleration: bool = True):
        for name, value in (("max_linear_accel", max_linear_accel), ("max_angular_accel", max_angular_accel),
                            ("max_dt_s", max_dt_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        self.max_linear_accel = float(max_linear_accel)
        self.max_angular_accel = float(max_angular_accel)
        self.max_dt_s = float(max_dt_s)
        self.enabled = enabled
        self.limit_deceleration = limit_deceleration
        #: the last command (the robot starts at rest)
        self.v = 0.0
        self.omega = 0.0
        self._t: float | None = None
        #: cycles whose command the smoother changed, since start; whether the last one was changed
        self.limited_cycles = 0
        self.last_limited = False
        #: stops that found the smoother moving (they went to zero at once, bypassing it)
        self.bypassed_stops = 0

    def _dt(self, t: float) -> float:
        if self._t is None:
            return self.max_dt_s
        return min(max(t - self._t, 0.0), self.max_dt_s)  # a clock that went backwards allows no change

    def propose(self, v: float, omega: float, t: float, *, stop_linear: bool = False) -> SmoothedCommand:
        """The command :meth:`command` would give for target (v, omega) at ``t``, without taking it."""
        v_target = 0.0 if stop_linear else float(v)
        if not self.enabled:
            return SmoothedCommand(v_target, float(omega), False)
        dt = self._dt(t)
        v_out = v_target if stop_linear else _step(self.v, v_target, self.max_linear_accel * dt,
                                                   self.limit_deceleration)
        w_out = _step(self.omega, float(omega), self.max_angular_accel * dt, self.limit_deceleration)
        limited = abs(v_out - v_target) > _EPS or abs(w_out - omega) > _EPS
        return SmoothedCommand(v_out, w_out, limited)

    def command(self, v: float, omega: float, t: float, *, stop_linear: bool = False) -> SmoothedCommand:
        """The command for target (v, omega) at ``t``, taken as the new state. ``stop_linear``: a linear-only
        stop (v = 0 at once, bypassing the limit; omega still smoothed)."""
        out = self.propose(v, omega, t, stop_linear=stop_linear)
        self.v, self.omega, self._t = out.v, out.omega, t
        self.last_limited = out.limited
        if out.limited:
            self.limited_cycles += 1
        return out

    def stop(self, t: float) -> None:
        """A stop at ``t``: zero at once, bypassing the limits; the next command ramps up from rest, by one
        period's change (accel x max_dt_s) as at start-up, however long ago the stop was.

        (Not measured from ``t``: the first command after a stop then does not depend on when between two
        cycles the stop came, e.g. from the watchdog tick, so a replay that runs only the scan cycles,
        runtime/recording/replay.py, and a fresh loop on a new episode give the robot's commands.)"""
        del t  # part of the interface (a stop happens at a time); see above for why it is not used
        if self.v or self.omega:
            self.bypassed_stops += 1
        self.v, self.omega, self._t = 0.0, 0.0, None
        self.last_limited = False

    def restart(self) -> None:
        """Back to rest without counting a stop: the last command did not reach the drive (axes not armed,
        bus down), so the next one must ramp up from standstill like the first after start-up."""
        self.v, self.omega, self._t = 0.0, 0.0, None
        self.last_limited = False

    def stats(self) -> dict[str, object]:
        """For status: ``enabled``, the limits, ``limited`` (last cycle), ``limited_cycles``, ``bypassed_stops``."""
        return {
            "enabled": self.enabled,
            "max_linear_accel_m_s2": self.max_linear_accel,
            "max_angular_accel_rad_s2": self.max_angular_accel,
            "limit_deceleration": self.limit_deceleration,
            "limited": self.last_limited,
            "limited_cycles": self.limited_cycles,
            "bypassed_stops": self.bypassed_stops,
        }

"""Time one safety-shield cycle (hdlrm.runtime.control.shield) on scans from the fast simulator's worlds.

    python bench/bench_shield.py [--cycles 2000] [--env-type dynamic] [--velocity-noise 0.01]

Scans are cast with the simulator's exact LiDAR (720 beams) at the scenario start and along a straight
drive, so the moving-obstacle tracker sees real frame-to-frame pedestrian motion. Reports the median, p99
and max of SafetyShield.select over the cycles, with the shipped policy's 22-entry action table.

The measured velocity is (0.4 m/s, 0) in every cycle unless ``--velocity-noise`` adds a different offset
(uniform, +- that many m/s and rad/s) each cycle: the shield reuses its rollouts while the measured velocity
repeats (a robot at rest; the simulators holding an action at its target speed), which odometry on a robot
rarely does, so the noisy setting is the runtime's case.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hdlrm.runtime.control.shield import SafetyShield, ShieldParams
from hdlrm.sim_bridge.fast.pedestrians import PedestrianModel
from hdlrm.sim_bridge.fast.vec_env import cast_lidar
from hdlrm.sim_bridge.worlds import make_scenario

ACTIONS = [(0.0, -1.2), (0.0, 1.2)] + [(v, w) for v in (0.2, 0.4, 0.6, 0.8) for w in (-1.2, -0.6, 0.0, 0.6, 1.2)]


def scans(env_type: str, n: int) -> list[tuple[np.ndarray, tuple[float, float, float], float]]:
    out = []
    seed = 1_000_000
    while len(out) < n:
        sc = make_scenario(env_type, seed)
        peds = PedestrianModel(sc)
        x, y, yaw = sc.start
        for k in range(50):
            r = cast_lidar(sc, (x, y, yaw), sc.peds.positions, sc.peds.radius)
            out.append((np.asarray(r, dtype=np.float32), (x, y, yaw), 0.1 * k))
            peds.step(0.1, (x, y))
            x, y = x + 0.04 * np.cos(yaw), y + 0.04 * np.sin(yaw)
        seed += 1
    return out[:n]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--env-type", default="dynamic")
    ap.add_argument("--velocity-noise", type=float, default=0.0,
                    help="a new measured-velocity offset each cycle, uniform +- this (m/s, rad/s)")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    noise = rng.uniform(-a.velocity_noise, a.velocity_noise, (a.cycles, 2))
    data = scans(a.env_type, a.cycles)
    sh = SafetyShield(ACTIONS, ShieldParams())
    q = np.linspace(0, 1, len(ACTIONS))
    inc = 2 * np.pi / 720
    for r, pose, t in data[:50]:
        sh.select(q, r, -np.pi, inc, 0.4, 0.0, pose, t)
    sh.reset()
    times = np.empty(len(data))
    moving = 0
    for i, (r, pose, t) in enumerate(data):
        if t == 0.0:
            sh.reset()
        v0, w0 = 0.4 + float(noise[i, 0]), float(noise[i, 1])
        t0 = time.perf_counter()
        d = sh.select(q, r, -np.pi, inc, v0, w0, pose, t)
        times[i] = time.perf_counter() - t0
        moving += d.n_moving
    us = times * 1e6
    print(f"shield cycle ({a.env_type}, {len(data)} scans of 720 beams, {len(ACTIONS)} actions, "
          f"{ShieldParams().steps} steps, velocity noise {a.velocity_noise:g}): median {np.median(us):.1f} us, "
          f"p99 {np.percentile(us, 99):.1f} us, max {us.max():.1f} us; moving obstacles tracked per cycle: "
          f"{moving / len(data):.1f}")


if __name__ == "__main__":
    main()

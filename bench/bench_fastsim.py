"""Fast-simulator throughput: env steps/s for N vectorised envs (default 16, 720 beams, 20 pedestrians).

    python bench/bench_fastsim.py [--envs 16] [--steps 300] [--env-type dynamic] [--peds 20] [--depth]
    python bench/bench_fastsim.py --guidance none map online [--policy deploy/policy.onnx] [--steps 150]

Random actions from a 15-entry table, auto-resets included (their cost is reported separately).
Prints one line per mode: LiDAR only, and (with --depth or --both) with the 128x128 depth image.
Steps per CPU-second (process_time) is the steadier number on a shared machine; wall is what you get.
Single-threaded numpy: run with OMP_NUM_THREADS=1 (numpy here uses no BLAS in the step).

``--guidance``: the same envs with sub-goals (docs/guidance.md), one line per mode side by side. The robots
are driven by ``--policy`` (default the shipped model: robots that follow their sub-goals exercise the
replanning the way an evaluation does; random actions barely move). The policy's own inference is timed
apart and taken out of the CPU-second figure (it is the same for every mode); the guidance's own share
(``guidance.apply``) is reported too. Env types default to structured, semi, dynamic with their configs'
pedestrians (``--peds -1``), the setting docs/guidance.md's throughput table uses.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from hdlrm.runtime.contract.model_meta import ImageSpec
from hdlrm.sim_bridge.fast.vec_env import VecNavSim
from hdlrm.sim_bridge.task.shipped import SHIPPED_ACTIONS as DEFAULT_ACTIONS
from hdlrm.sim_bridge.worlds import ENV_TYPES, default_config, make_scenario


def bench(n_envs: int, steps: int, env_type: str, peds: int, image: ImageSpec | None, seed: int = 0) -> dict:
    types = list(ENV_TYPES) if env_type == "all" else [env_type]
    cfgs = {t: dataclasses.replace(default_config(t), n_peds=(peds, peds)) if peds >= 0 else default_config(t)
            for t in types}
    sim = VecNavSim(n_envs, types, seed, DEFAULT_ACTIONS, image=image, world_config=cfgs)
    sim.reset()
    rng = np.random.default_rng(seed)
    acts = rng.integers(0, len(DEFAULT_ACTIONS), (steps + 20, n_envs))
    for k in range(20):  # warm-up
        sim.step(acts[k])
    resets = 0
    sim.reset_time_s = 0.0
    c0 = time.process_time()
    t0 = time.perf_counter()
    for k in range(steps):
        _, _, term, trunc, _ = sim.step(acts[20 + k])
        resets += int((term | trunc).sum())
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    gen = sim.reset_time_s
    t1 = time.perf_counter()
    for s in range(10):
        make_scenario(types[s % len(types)], 10_000 + s, cfgs[types[s % len(types)]])
    gen_ms = (time.perf_counter() - t1) / 10 * 1e3
    return {"steps_per_s": n_envs * steps / wall, "steps_per_cpu_s": n_envs * steps / cpu, "resets": resets,
            "scenario_ms": gen_ms, "steps_per_s_no_reset": n_envs * steps / max(wall - gen, 1e-9),
            "ms_per_vec_step": wall / steps * 1e3}


def bench_guidance(n_envs: int, steps: int, env_types: list[str], mode: str, policy_spec: str, peds: int,
                   seed: int = 0, warmup: int = 10) -> dict:
    """Env steps per CPU-second of sim + guidance (the policy's inference excluded) for one guidance mode."""
    from hdlrm.runtime.policies.base import load_policy
    from hdlrm.sim_bridge.fast.guidance import SimGuidance

    cfgs = {t: dataclasses.replace(default_config(t), n_peds=(peds, peds)) if peds >= 0 else default_config(t)
            for t in env_types}
    policy = load_policy(policy_spec, robot=default_config(env_types[0]).robot)
    m = policy.meta
    sim = VecNavSim(n_envs, env_types, seed, list(m.actions), split="eval", scan_spec=m.scan, state_spec=m.state,
                    image=m.image, control_period_s=m.control_period_s, world_config=cfgs)
    obs = sim.reset()
    policy.reset(n_envs)
    guide = SimGuidance(mode, n_envs)
    cpu_policy = cpu_guide = 0.0
    c0 = t0 = 0.0
    resets = 0
    for k in range(warmup + steps):
        if k == warmup:
            cpu_policy = cpu_guide = 0.0
            sim.reset_time_s = 0.0
            c0, t0 = time.process_time(), time.perf_counter()
        g0 = time.process_time()
        guided = guide.apply(sim, {**sim.raw_observation(), **obs})
        g1 = time.process_time()
        act = policy.act(guided)
        p1 = time.process_time()
        cpu_guide += g1 - g0
        cpu_policy += p1 - g1
        obs, _, term, trunc, _ = sim.step_velocity(act.v, act.omega)
        if k >= warmup:
            resets += int((term | trunc).sum())
    cpu = time.process_time() - c0 - cpu_policy
    wall = time.perf_counter() - t0
    return {"mode": mode, "steps_per_cpu_s": n_envs * steps / cpu, "guidance_cpu_ms_per_vec_step":
            cpu_guide / steps * 1e3, "sim_cpu_ms_per_vec_step": (cpu - cpu_guide) / steps * 1e3,
            "policy_cpu_ms_per_vec_step": cpu_policy / steps * 1e3, "wall_s": wall, "resets": resets,
            "replans": guide.replans}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=300, help="vector steps to time")
    p.add_argument("--env-type", default="dynamic", choices=[*ENV_TYPES, "all"])
    p.add_argument("--peds", type=int, default=20, help="pedestrians per env (-1: the config's own)")
    p.add_argument("--depth", action="store_true", help="only the depth-image mode")
    p.add_argument("--both", action="store_true", help="LiDAR only, then with depth")
    p.add_argument("--guidance", nargs="+", choices=["none", "map", "online", "mixed"],
                   help="sim + guidance throughput, one line per mode (env types default structured semi dynamic)")
    p.add_argument("--policy", default="deploy/policy.onnx", help="--guidance: what drives the robots")
    p.add_argument("--env-types", nargs="+", default=["structured", "semi", "dynamic"], choices=list(ENV_TYPES),
                   help="--guidance: env types, round-robin over the envs")
    p.add_argument("--json", help="--guidance: write the results to this file")
    a = p.parse_args()
    if a.guidance:
        import json
        import os

        res = []
        for mode in a.guidance:
            r = bench_guidance(a.envs, a.steps, a.env_types, mode, a.policy, a.peds)
            res.append(r)
            print(f"guidance={mode:<7} envs={a.envs} types={'/'.join(a.env_types)} peds={a.peds}: "
                  f"{r['steps_per_cpu_s']:,.0f} env steps per CPU-second (policy excluded); per vector step "
                  f"sim {r['sim_cpu_ms_per_vec_step']:.2f} ms + guidance {r['guidance_cpu_ms_per_vec_step']:.2f} ms "
                  f"CPU (policy {r['policy_cpu_ms_per_vec_step']:.2f} ms); {r['replans']} plans, "
                  f"{r['resets']} resets", flush=True)
        load = os.getloadavg()
        print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
        if a.json:
            with open(a.json, "w") as f:
                json.dump({"results": res, "loadavg": load, "args": vars(a)}, f, indent=1)
        return
    modes = [("lidar", None)]
    if a.depth:
        modes = [("lidar+depth", ImageSpec("depth"))]
    elif a.both:
        modes.append(("lidar+depth", ImageSpec("depth")))
    for name, img in modes:
        r = bench(a.envs, a.steps, a.env_type, a.peds, img)
        print(f"{name:<12} envs={a.envs} beams=720 peds={a.peds} type={a.env_type}: "
              f"{r['steps_per_s']:,.0f} env steps/s wall, {r['steps_per_cpu_s']:,.0f} per CPU-second, "
              f"{r['steps_per_s_no_reset']:,.0f} wall excluding scenario generation; "
              f"({r['ms_per_vec_step']:.2f} ms wall per vector step, "
              f"{r['resets']} auto-resets in the timed window; scenario generation {r['scenario_ms']:.1f} ms each)")


if __name__ == "__main__":
    main()

"""``hdlrm-eval --backend pybullet | loop``: the evaluation scenarios in the physics world.

* ``pybullet``: any policy (DWA, APF, greedy or ONNX) acts on the bridge's own observations every control
  period -- LaserScan ranges and odometry from pybullet, the model inputs built with
  :mod:`hdlrm.runtime.contract.observation` as in the fast simulator, the beams planners and the shield read
  cleaned exactly as the runtime loop cleans the driver's LaserScan (``policy_ranges``) -- and its (v, omega)
  goes straight to the simulated ODrives (runtime kinematics, no bus). Isolates what physics changes.
* ``loop``: the full runtime path of :mod:`hdlrm.sim_bridge.bullet.sim_in_the_loop` (CDR messages, ControlLoop
  with its safety filter, DiffDriveMotors, CANSimple frames, simulated ODrives). Any registered policy: the
  runtime loop drives a :class:`~hdlrm.runtime.policies.base.Policy`, learned or rule-based.

Both are registered in ``hdlrm.sim_backends`` (``eval.pybullet``, ``eval.loop``), which is how ``hdlrm-eval``
finds them without importing pybullet for the fast backend.

Scenario k is ``make_scenario(env_type, 1e6 + seed + k)``, as for ``--backend fast``.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from hdlrm.runtime.config import RuntimeConfig
from hdlrm.runtime.contract.errors import ConfigError, SimError
from hdlrm.runtime.contract.observation import (
    ScanBinner,
    ScanHistory,
    build_state,
    clean_ranges,
    image_to_model,
    policy_ranges,
    scan_to_model,
)
from hdlrm.runtime.control.shield import OBS_TIME, ShieldedPolicy, ShieldParams
from hdlrm.runtime.drivers.odrive.diff_drive import wheel_speeds
from hdlrm.runtime.policies.base import load_policy
from hdlrm.sim_bridge.bullet.bridge import BridgeSim, driver_ranges
from hdlrm.sim_bridge.bullet.sim_in_the_loop import run_episodes as run_loop_episodes
from hdlrm.sim_bridge.fast.guidance import GUIDANCE_MODES, RobotView, SimGuidance, SimGuidanceConfig, for_model
from hdlrm.sim_bridge.fast.vec_env import episode_seed
from hdlrm.sim_bridge.task.metrics import EpisodeRecord
from hdlrm.sim_bridge.worlds import ENV_TYPES, WorldConfig, default_config, make_scenario

BACKENDS = ("pybullet", "loop")
_channels = itertools.count()


def run_pybullet(policy_spec: str, env_type: str, episodes: int, seed: int = 0, *, physics_hz: float = 240.0,
                 sensor_hz: float = 30.0, shield: ShieldParams | None = None,
                 world_config: WorldConfig | None = None, guidance: str = "none",
                 guidance_cfg: SimGuidanceConfig | None = None,
                 on_step: Callable[[dict[str, Any]], None] | None = None) -> list[EpisodeRecord]:
    """``shield``: put a Q-value policy behind the runtime's safety shield (the same ShieldedPolicy as the
    fast simulator and the robot); ``world_config``: overrides of the world type's config (crowd density...);
    ``guidance`` "map" / "online": the fast simulator's guidance (:class:`SimGuidance`, same code and
    parameters) on the bridge's scans and odometry, so every policy drives to sub-goals as in ``--backend
    fast``; ``on_step``: called with each observation the policy is given (tests)."""
    robot = default_config(env_type).robot
    policy: Any = load_policy(policy_spec, robot=robot)
    if shield is not None:
        if not hasattr(policy, "q_values"):
            raise SimError(f"the shield needs a Q-value policy (an .onnx model), not '{policy_spec}'")
        policy = ShieldedPolicy(policy, shield)
    meta = policy.meta  # the observation contract (planners: the default specs at 10 Hz)
    scan_spec, state_spec, period, image = meta.scan, meta.state, meta.control_period_s, meta.image
    # the bus only carries the ODrives' own heartbeats here: nobody listens
    bus = can.Bus(interface="virtual", channel=f"hdlrm-pb-{os.getpid()}-{next(_channels)}")
    bridge: BridgeSim | None = None
    records = []
    guide = SimGuidance(guidance, 1, for_model(guidance_cfg, meta))
    view: RobotView | None = None
    people: list[int] = []  # per scenario: the people it holds (a saturated crowd circle holds fewer)
    try:
        for k in range(episodes):
            sc = make_scenario(env_type, episode_seed("eval", seed, k), world_config)
            people.append(sc.peds.count)
            if bridge is None:
                bridge = BridgeSim(sc, bus, physics_hz=physics_hz, sensor_hz=sensor_hz, camera=image)
            else:
                bridge.load(sc)
            drive = sc.robot  # the robot description: wheel geometry, gear, node ids
            lid = sc.lidar
            binner = ScanBinner(scan_spec, lid.beams, lid.angle_min, lid.angle_increment)
            history = ScanHistory(scan_spec)
            policy.reset(1)
            if view is None:
                view = RobotView(lid, state_spec, period)
            view.start(sc)
            next_act = 0.0
            depth = rgb = None
            while bridge.done is None:
                frame = bridge.advance()
                if frame.depth is not None:
                    depth, rgb = frame.depth, frame.rgb
                if bridge.done is not None or bridge.episode_t + 1e-9 < next_act:
                    continue
                next_act += period
                st = frame.state
                scan_frame, _ = scan_to_model(frame.ranges, binner, lid.range_min, lid.range_max)
                obs = {
                    "scan": history.push(frame.t, scan_frame)[None],
                    "state": build_state(st.x, st.y, st.yaw, *sc.goal, st.v, st.omega, state_spec)[None],
                }
                if image is not None and depth is not None:
                    obs["image"] = image_to_model(depth, rgb, image)[None]
                # the beams planners and the shield read: what the runtime loop hands them for the LaserScan
                # a driver publishes (too close = -inf -> range_min, invalid -> range_min; never raw ranges)
                cleaned, _ = clean_ranges(driver_ranges(frame.ranges, lid), lid.range_min, lid.range_max)
                raw = {
                    "ranges": policy_ranges(cleaned, lid.range_min)[None], "pose": np.array([[st.x, st.y, st.yaw]]),
                    "velocity": np.array([[st.v, st.omega]]), "goal": np.array([sc.goal], dtype=np.float64),
                    "angle_min": np.float64(lid.angle_min), "angle_increment": np.float64(lid.angle_increment),
                    "range_min": np.float64(max(lid.range_min, 0.0)), "range_max": np.float64(lid.range_max),
                    OBS_TIME: float(bridge.episode_t),
                }
                view.observe(st.x, st.y, st.yaw, st.v, st.omega, frame.ranges)
                seen = guide.apply(view, {**raw, **obs})  # "none": as given
                if on_step is not None:
                    on_step(seen)
                act = policy.act(seen)
                left, right = wheel_speeds(float(act.v[0]), float(act.omega[0]), drive)
                bridge.axes[0].direct_command(left, bridge.t)
                bridge.axes[1].direct_command(right, bridge.t)
            records.append(EpisodeRecord.from_attrs(bridge.done))
            for a in bridge.axes:  # stop before the next world is built
                a.direct_command(0.0, bridge.t)
    finally:
        if bridge is not None:
            bridge.close()
        bus.shutdown()
    from hdlrm.sim_bridge.evaluation.cli import warn_fewer_people  # the fast backend's warning, word for word

    warn_fewer_people(env_type, world_config, people)
    return records


def _check_env_type(env_type: str) -> None:
    if env_type not in ENV_TYPES:
        raise SimError(f"unknown env type '{env_type}' (choose from {', '.join(ENV_TYPES)})")


def evaluate_pybullet(policy_spec: str, env_type: str, episodes: int, seed: int = 0, *,
                      shield: ShieldParams | None = None, world_config: WorldConfig | None = None,
                      guidance: str = "none", lookahead_m: float | None = None) -> list[EpisodeRecord]:
    """Entry point ``hdlrm.sim_backends:eval.pybullet`` (``hdlrm-eval --backend pybullet``); ``guidance``
    none / map / online and ``lookahead_m`` (sub-goal distance, None = the default) as for the fast backend."""
    _check_env_type(env_type)
    if guidance not in GUIDANCE_MODES:
        raise SimError(f"unknown guidance '{guidance}' (choose from {', '.join(GUIDANCE_MODES)})")
    gcfg = None if lookahead_m is None else SimGuidanceConfig(lookahead_m=lookahead_m)
    return run_pybullet(policy_spec, env_type, episodes, seed, shield=shield, world_config=world_config,
                        guidance=guidance, guidance_cfg=gcfg)


def evaluate_loop(policy_spec: str, env_type: str, episodes: int, seed: int = 0, *,
                  shield: ShieldParams | None = None, world_config: WorldConfig | None = None,
                  record_dir: str | None = None, guidance: str = "none",
                  lookahead_m: float | None = None) -> list[EpisodeRecord]:
    """Entry point ``hdlrm.sim_backends:eval.loop`` (``hdlrm-eval --backend loop``): the runtime loop, with its
    [shield] on exactly when ``shield`` is given (its parameters are then the runtime config's), and the
    runtime's guidance ("map" / "online", docs/guidance.md) when asked for, its [guidance] lookahead_m set to
    ``lookahead_m`` when given."""
    _check_env_type(env_type)
    if world_config is not None:
        # a request this backend cannot honour is bad input (exit 2), not a simulator failure
        raise ConfigError("--backend loop runs the world types' own configs (no --humans/--awareness/--ped-model)")
    cfg = RuntimeConfig()
    cfg.shield.enabled = shield is not None
    if lookahead_m is not None:
        cfg.guidance.lookahead_m = float(lookahead_m)
    records, _ = run_loop_episodes(policy_spec, env_type, episodes, seed, base_config=cfg, record_dir=record_dir,
                                   guidance=guidance)
    return records


def evaluate_episodes(policy_spec: str, env_type: str, episodes: int, seed: int = 0,
                      backend: str = "pybullet") -> list[EpisodeRecord]:
    """``backend`` "pybullet" or "loop" (what the two entry points do)."""
    if backend == "pybullet":
        return evaluate_pybullet(policy_spec, env_type, episodes, seed)
    if backend == "loop":
        return evaluate_loop(policy_spec, env_type, episodes, seed)
    raise SimError(f"unknown backend '{backend}' (choose from {', '.join(BACKENDS)})")

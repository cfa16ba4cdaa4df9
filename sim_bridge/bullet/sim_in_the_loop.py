"""Sim-in-the-loop: the real runtime drives the pybullet robot, in one process, in simulation time.

``hdlrm-runtime --model deploy/policy.onnx --sim --env-type structured --episodes 5`` lands here (through
the ``hdlrm.sim_backends`` entry point). Everything between sensor and wheel is the production path:

    BridgeSim frame -> ROS 2 messages encoded to CDR -> ControlLoop.on_odom / on_scan (decode, observation,
    policy, safety filter, latency budget) -> DiffDriveMotors -> CANSimple frames on a python-can
    ``virtual`` bus -> simulated ODrives (watchdog, velocity ramp, torque limit) -> pybullet wheel joints.

The only shortcut is the transport: messages are handed to the loop as CDR bytes instead of crossing Zenoh
(``hdlrm-sim`` + ``hdlrm-runtime`` in two processes cross it for real). Time is simulation time throughout,
so a run is deterministic and as fast as the machine computes; the latency budget is still measured on the
wall clock, because it is the real compute of the real loop.

Episodes are the evaluation scenarios of ``hdlrm-eval`` (seed 1e6 + S + k) and the summary table and JSON
are produced by :mod:`hdlrm.sim_bridge.task.metrics`, so the numbers compare one to one with the fast simulator.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import can

from hdlrm.runtime.cli_common import check_output_path, write_json
from hdlrm.runtime.config import ConfigError, RuntimeConfig, load_config
from hdlrm.runtime.contract.errors import HdlrmError, exit_code
from hdlrm.runtime.contract.robot import RobotDescription
from hdlrm.runtime.control.loop import ControlLoop
from hdlrm.runtime.drivers.odrive.diff_drive import DiffDriveMotors
from hdlrm.runtime.policies.base import Policy, load_policy
from hdlrm.sim_bridge.bullet.bridge import (
    BridgeSim,
    check_sim_rates,
    goal_message,
    image_messages,
    odom_message,
    scan_message,
)
from hdlrm.sim_bridge.fast.vec_env import episode_seed, eval_seed_error
from hdlrm.sim_bridge.task.metrics import EpisodeRecord, format_table, min_ped_distance, path_efficiency, summarise
from hdlrm.sim_bridge.worlds import ENV_TYPES, Scenario, default_config, make_scenario

_channels = itertools.count()


def loop_config(robot: RobotDescription, base: RuntimeConfig | None = None, channel: str | None = None,
                enforce_deadline: bool = False) -> RuntimeConfig:
    """The runtime config for driving a simulated robot: the user's config with the CAN bus replaced by an
    in-process virtual one, the simulated robot's description (the node ids and directions stay the
    configured ones, so the simulated ODrives answer where the runtime talks), ODrive velocity ramping,
    and odometry from the simulator's nav_msgs/Odometry (the goal is given in that frame).

    Deadline misses are counted against the budget either way, but by default they do not stop the robot:
    in simulation time the world waits while the loop computes, so a miss is the host's load, not the
    robot's, and letting it act would make results depend on the machine. ``enforce_deadline`` keeps the
    configured miss limit (the runtime CLI does so when --budget-ms is given)."""
    base = base or RuntimeConfig()
    ch = channel or f"hdlrm-sil-{os.getpid()}-{next(_channels)}"
    can_cfg = replace(base.can, interface="virtual", channel=ch, input_mode="vel_ramp", log_file=base.can.log_file)
    odom = replace(base.odometry, source="zenoh")
    control = base.control if enforce_deadline else replace(base.control, miss_limit=2**31 - 1)
    sim_robot = replace(robot, left=base.robot.left, right=base.robot.right)
    return replace(base, can=can_cfg, robot=sim_robot, odometry=odom, control=control)


class SimInTheLoop:
    """Runtime (ControlLoop + DiffDriveMotors) against a BridgeSim over a virtual CAN bus."""

    def __init__(
        self,
        policy: Policy | str | Path,
        base_config: RuntimeConfig | None = None,
        *,
        robot: Any = None,
        physics_hz: float = 240.0,
        sensor_hz: float = 30.0,
        lidar_noise: bool = True,
        tick_hz: float = 60.0,
        enforce_deadline: bool = False,
        perf_clock: Callable[[], float] = time.monotonic,
        record_dir: str | Path | None = None,
        guidance: str = "none",
    ):
        #: "none" (goal direct), "map" (the runtime's Guidance on the world's true occupancy grid, given as
        #: a static map in odom) or "online" (the runtime's online map from the simulated scans); the
        #: guidance engine steps at [guidance] rate_hz in sim time (docs/guidance.md)
        if guidance not in ("none", "map", "online"):
            raise ValueError(f"unknown guidance '{guidance}' (none, map or online)")
        self.guidance_mode = guidance
        #: one MCAP per episode in this directory (hdlrm.sim_bridge.recording.episodes), None = off
        self.record_dir = record_dir
        self.recordings: list[dict[str, Any]] = []  # recorder status of each recorded episode
        # a name or model file goes through the hdlrm.policies registry; planners get the simulated robot
        self.policy = load_policy(policy, robot=robot) if isinstance(policy, (str, Path)) else policy
        self.enforce_deadline = enforce_deadline
        self.perf_clock = perf_clock  # what latency is measured on (wall clock; tests inject a slow one)
        self.base_config = base_config or RuntimeConfig()
        self.physics_hz, self.sensor_hz, self.lidar_noise = physics_hz, sensor_hz, lidar_noise
        self._tick_every = max(1, round(physics_hz / tick_hz))
        self.bridge: BridgeSim | None = None
        self.cfg: RuntimeConfig | None = None
        self.motors: DiffDriveMotors | None = None
        self.loop: ControlLoop | None = None
        self._sim_bus: can.BusABC | None = None

    def _clock(self) -> float:
        return self.bridge.t if self.bridge is not None else 0.0

    def _setup(self, sc: Scenario) -> BridgeSim:
        cfg = loop_config(sc.robot, self.base_config, enforce_deadline=self.enforce_deadline)
        self.cfg = cfg
        self._sim_bus = can.Bus(interface="virtual", channel=cfg.can.channel)
        d = cfg.robot
        self.bridge = BridgeSim(sc, self._sim_bus, robot=d, physics_hz=self.physics_hz,
                                sensor_hz=self.sensor_hz, camera=self.policy.meta.image, lidar_noise=self.lidar_noise)
        self.motors = DiffDriveMotors(d, cfg.can, feed_period_s=cfg.control.watchdog_feed_period_s,
                                      clock=self._clock, threaded_rx=False)
        self.loop = ControlLoop(self.policy, cfg, self.motors, clock=self._clock, perf_clock=self.perf_clock)
        if not self.loop.start(self._clock()):
            raise RuntimeError(f"runtime could not open CAN bus {cfg.can.interface}:{cfg.can.channel}")
        return self.bridge

    def run_episode(self, sc: Scenario, on_frame: Callable[[Any, ControlLoop], None] | None = None) -> EpisodeRecord:
        """One episode to success, collision or timeout. ``on_frame(frame, loop)`` runs after each cycle
        (tests use it to inject estop and other inputs at a given sim time)."""
        if self.bridge is None:
            bridge = self._setup(sc)
        else:
            bridge = self.bridge
            bridge.load(sc)
        loop, motors = self.loop, self.motors
        assert loop is not None and motors is not None
        rec = None
        if self.record_dir is not None:
            from hdlrm.sim_bridge.recording.episodes import EpisodeRecording

            assert self.cfg is not None  # set by _setup, which the first episode ran
            rec = EpisodeRecording(self.record_dir, sc, self.cfg, self.policy, epoch_offset_ns=0,
                                   clock_ns=lambda: round(self._clock() * 1e9)).start(loop, motors)

        def feed(role: str, msg: Any, t: float) -> bytes:
            data: bytes = msg.encode()
            if rec is not None:
                rec.sample(role, type(msg), data, t)
            return data

        guide = self._guidance(sc, loop, bridge.t)
        next_guide = bridge.t
        loop.on_goal(feed("goal", goal_message(sc, bridge.t), bridge.t), bridge.t)
        period = bridge.sensor_period
        steps = 0
        while bridge.done is None:
            while not bridge.frame_due:
                bridge.step_physics()
                steps += 1
                if steps % self._tick_every == 0:
                    motors.poll()
                    loop.tick(bridge.t)
            frame = bridge.sense()
            motors.poll()
            t = frame.t
            loop.on_odom(feed("odom", odom_message(frame), t), t)
            if self.policy.meta.image is not None:
                depth, rgb = image_messages(frame)
                if depth is not None:
                    loop.on_image(feed("depth_image", depth, t), "depth", t)
                if rgb is not None:
                    loop.on_image(feed("color_image", rgb, t), "color", t)
            if rec is not None:  # ground truth of this frame, before the cycle acts on it
                st = frame.state
                clear, ped = bridge.monitor.clearance(st.x, st.y, bridge.world.ped_positions())
                rec.label(t, clear, ped, clear <= 0.0 or bool(bridge.done is not None and bridge.done.collision))
            loop.on_scan(feed("scan", scan_message(frame, sc, period), t), t)
            if guide is not None and t >= next_guide:  # the guidance thread's tick, in sim time
                guide.step(t)
                next_guide = t + 1.0 / guide.cfg.rate_hz
            if on_frame is not None:
                on_frame(frame, loop)
        # episode over: the runtime loses its goal and commands zero before the next world is built
        loop.clear_goal()
        if bridge.last_frame is not None:
            loop.on_scan(feed("scan", scan_message(bridge.last_frame, sc, period), bridge.t), bridge.t)
        r = bridge.done
        out = EpisodeRecord.from_attrs(r)
        if rec is not None:
            motors.poll()  # the frames of the final zero command reach the file too
            self.recordings.append(rec.finish(out, bridge.t))
        return out

    def _guidance(self, sc: Scenario, loop: ControlLoop, t: float) -> Any:
        """A fresh runtime Guidance for this episode (None without guidance), set on the loop."""
        if self.guidance_mode == "none":
            loop.guidance = None
            return None
        from dataclasses import replace as _replace

        from hdlrm.runtime.guidance.guidance import Guidance, occupancy_message
        from hdlrm.sim_bridge.fast.guidance import true_occupancy

        assert self.cfg is not None
        gcfg = _replace(self.cfg.guidance, mode=self.guidance_mode, online=self.guidance_mode == "online")
        g = Guidance(gcfg, loop.frames, clock=self._clock)
        if self.guidance_mode == "map":  # the simulator's odom frame is the world frame
            occ, geo = true_occupancy(sc, 0.1)
            g.on_map(occupancy_message(self.cfg.odometry.frame_id, occ, geo, t), t)
        loop.guidance = g
        return g

    def stats(self) -> dict[str, Any]:
        """Runtime-side counters worth reporting after a run (latency, safety stops, CAN)."""
        if self.loop is None:
            return {}
        st = self.loop.status()
        return {"latency": st["latency"], "safety_stops": st["safety_stops"], "rejected": st["rejected"]}

    def close(self) -> None:
        try:
            if self.loop is not None:
                self.loop.shutdown()
        finally:
            if self.motors is not None:
                self.motors.close()
            if self._sim_bus is not None:
                self._sim_bus.shutdown()
            if self.bridge is not None:
                self.bridge.close()
            self.loop = self.motors = self.bridge = self._sim_bus = None

    def __enter__(self) -> SimInTheLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def episode_line(i: int, n: int, r: EpisodeRecord) -> str:
    outcome = "success" if r.success else "COLLISION" if r.collision else "timeout"
    pe = path_efficiency(r.shortest_path_length, r.path_length)
    cr = 100.0 * r.contact_frames / max(r.frames, 1)
    return (f"episode {i + 1}/{n} {r.env_type} seed {r.seed}: {outcome:<9} t {r.time_s:6.1f} s  "
            f"path {r.path_length:5.1f} m (PE {pe:.2f})  energy {r.energy_j:7.1f} J  contact {cr:4.1f}% of frames")


def run_episodes(
    policy: Policy | str | Path,
    env_type: str,
    episodes: int,
    seed: int = 0,
    base_config: RuntimeConfig | None = None,
    on_episode: Callable[[int, EpisodeRecord], None] | None = None,
    **kw: Any,
) -> tuple[list[EpisodeRecord], dict[str, Any]]:
    """Episodes k = 0..episodes-1 on the evaluation scenarios of ``env_type``; returns (records, runtime stats)."""
    if env_type not in ENV_TYPES:
        raise ValueError(f"unknown env type '{env_type}' (choose from {', '.join(ENV_TYPES)})")
    records = []
    kw.setdefault("robot", default_config(env_type).robot)
    with SimInTheLoop(policy, base_config, **kw) as sil:
        for k in range(episodes):
            rec = sil.run_episode(make_scenario(env_type, episode_seed("eval", seed, k)))
            records.append(rec)
            if on_episode is not None:
                on_episode(k, rec)
        stats = sil.stats()
    return records, stats


# --- the runtime CLI's --sim ------------------------------------------------------------------------------


def _sim_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hdlrm-runtime --model M --sim", add_help=False)
    p.add_argument("--env-type", default="structured", choices=[*ENV_TYPES, "all"])
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="evaluation seed offset S: scenario seeds 1e6 + S + k")
    p.add_argument("--json", type=Path, help="write the hdlrm-eval JSON records here")
    p.add_argument("--physics-hz", type=float, default=240.0)
    p.add_argument("--sensor-hz", type=float, default=30.0)
    p.add_argument("--no-lidar-noise", action="store_true")
    p.add_argument("--guidance", default="auto", choices=["auto", "none", "map", "online"],
                   help="sub-goals (docs/guidance.md): auto = as the runtime config's [guidance] would with the "
                        "simulator as the map server (mode off: none; online: the online map; otherwise the "
                        "world's true map); map = the true map as a static map")
    return p


def sim_guidance(choice: str, cfg: RuntimeConfig) -> str:
    """The sim-in-the-loop guidance for ``--guidance`` (``auto`` follows the runtime config, with the
    simulator publishing the world's map as a map server would: mode auto takes it, as on a robot with one)."""
    if choice != "auto":
        return choice
    mode = cfg.guidance.mode
    if mode == "off":
        return "none"
    if mode == "online":
        return "online" if cfg.guidance.online else "none"
    return "map"  # auto / map / plan: the simulator stands in for the map server / global planner


def _average(rows: list[dict[str, Any]], label: str, seed: int) -> dict[str, Any]:
    from hdlrm.sim_bridge.evaluation.cli import _average as avg  # the same averaging hdlrm-eval prints

    return avg(rows, label, seed)


def sim_argument_check(sim: argparse.Namespace, cfg: RuntimeConfig, inputs: Sequence[Any]) -> None:
    """``--sim``'s own options, refused before the first episode (ConfigError, exit 2): a seed outside the
    evaluation scenarios, rates pybullet cannot run, a --json that cannot be written (it failed after every
    episode had run) or would overwrite an input, a --record folder that is a file."""
    bad = eval_seed_error(sim.seed)
    if bad is not None:
        raise ConfigError(bad)
    check_sim_rates(sim.physics_hz, sim.sensor_hz)
    check_output_path(sim.json, "--json", inputs)
    record = cfg.record.path
    if record and Path(record).exists() and not Path(record).is_dir():
        raise ConfigError(f"--record {record} is a file: with --sim it names a folder (one MCAP per episode)")


def run_from_runtime_cli(args: argparse.Namespace, argv: Sequence[str] = ()) -> int:
    """Entry point ``hdlrm.sim_backends:pybullet``. ``args``: the runtime's parsed CLI (its ``policy`` and
    ``runtime_config`` already loaded and checked, or ``model`` / ``config`` paths); ``argv``: what it did not
    parse, i.e. the options of :func:`_sim_parser` (--env-type, --episodes, --seed, --json, ...)."""
    try:
        sim = _sim_parser().parse_args(list(argv))
    except SystemExit as e:  # argparse already printed the one-line reason
        return int(e.code or 2)
    if sim.episodes < 1:
        print("hdlrm-runtime --sim: --episodes must be >= 1", file=sys.stderr)
        return 2
    types = list(ENV_TYPES) if sim.env_type == "all" else [sim.env_type]
    try:
        base = getattr(args, "runtime_config", None) or load_config(getattr(args, "config", None))
        sim_argument_check(sim, base, [args.model, getattr(args, "config", None)])
        policy = getattr(args, "policy", None) or load_policy(args.model, robot=default_config(types[0]).robot)
    except (ConfigError, HdlrmError) as e:
        print(f"hdlrm-runtime: error: {e}", file=sys.stderr)
        return exit_code(e)
    label = Path(args.model).stem
    text = sys.stderr if str(sim.json) == "-" else sys.stdout  # --json -: standard output holds the JSON alone
    guidance = sim_guidance(sim.guidance, base)
    print(f"sim-in-the-loop: {policy.describe()}; pybullet {sim.physics_hz:g} Hz physics, "
          f"{sim.sensor_hz:g} Hz sensors, virtual CAN, guidance {guidance}", file=text, flush=True)
    rows, extra_cols = [], {}
    kw = dict(physics_hz=sim.physics_hz, sensor_hz=sim.sensor_hz, lidar_noise=not sim.no_lidar_noise,
              enforce_deadline=getattr(args, "budget_ms", None) is not None, guidance=guidance)
    if base.record.path:  # --sim --record DIR: one MCAP per episode in DIR (docs/recording.md)
        kw["record_dir"] = base.record.path
    for t in types:
        recs, stats = run_episodes(
            policy, t, sim.episodes, sim.seed, base,
            on_episode=lambda k, r: print(episode_line(k, sim.episodes, r), file=text, flush=True), **kw,
        )
        if stats.get("latency"):
            print(f"runtime ({t}): latency {json.dumps(stats['latency'])}; "
                  f"safety stops {json.dumps(stats.get('safety_stops'))}", file=text, flush=True)
        rows.append(summarise(recs, label, t, sim.seed))
        extra_cols[t] = {"min_ped_distance": min_ped_distance(recs)}
    if len(rows) > 1:
        rows.append(_average(rows, label, sim.seed))
    print(format_table(rows, extra_cols), file=text)
    if sim.json:
        write_json(sim.json, [r for r in rows if r["env_type"] != "average"])
        print(f"wrote {sim.json}", file=text)
    return 0

"""``hdlrm-sim``: the pybullet robot as a separate process, for ``hdlrm-runtime`` in another terminal.

Publishes sensor_msgs/LaserScan, nav_msgs/Odometry and the episode goal (geometry_msgs/PoseStamped) over
Zenoh in the runtime's wire format, paced to the wall clock, and plays the two ODrive nodes on a CAN bus:
``--can-interface zenoh`` (default; CAN frames ride the same Zenoh session, no vcan needed) or
``socketcan`` with ``--can-channel vcan0`` where the machine has vcan. Two terminals::

    hdlrm-sim --write-runtime-config sim-runtime.toml      # once: the runtime's [drive]/[can] for this robot
    hdlrm-sim --env-type structured --episodes 5            # terminal 1 (listens on tcp/127.0.0.1:7447)
    hdlrm-runtime --model deploy/policy.onnx --config sim-runtime.toml   # terminal 2

Each episode starts when both ODrive axes are armed by the runtime and ends on success, collision or the
time limit; then the next evaluation scenario is loaded. At the end the hdlrm-eval table is printed.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import can

from hdlrm.runtime.cli_common import add_common_arguments, check_output_path, configure_logging, write_json
from hdlrm.runtime.config import RuntimeConfig, TopicsConfig
from hdlrm.runtime.contract.config_loader import to_toml
from hdlrm.runtime.contract.errors import ConfigError, HdlrmError, exit_code, one_line, strip_source_paths
from hdlrm.runtime.contract.model_meta import ImageSpec
from hdlrm.runtime.ros2.keys import qualified_topic
from hdlrm.runtime.transport.zenoh_transport import ZenohTransport
from hdlrm.sim_bridge.bullet.bridge import BridgeSim, ZenohSensorPublisher, check_sim_rates
from hdlrm.sim_bridge.bullet.sim_in_the_loop import episode_line
from hdlrm.sim_bridge.fast.vec_env import episode_seed, eval_seed_error
from hdlrm.sim_bridge.task.metrics import EpisodeRecord, format_table, min_ped_distance, summarise
from hdlrm.sim_bridge.worlds import ENV_TYPES, default_config, make_scenario

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hdlrm-sim",
        description="pybullet robot for hdlrm-runtime: sensors over Zenoh, ODrive nodes on CAN, in real time.",
        epilog="Runtime side: hdlrm-runtime --model M --config FILE (from --write-runtime-config).",
    )
    a = p.add_argument
    a("--env-type", default="structured", choices=ENV_TYPES, help="world type (default structured)")
    a("--seed", type=int, default=0, help="evaluation seed offset S: scenarios 1e6 + S + k (default 0)")
    a("--episodes", type=int, default=5, help="episodes to run, 0 = forever (default 5)")
    a("--listen", action="append", metavar="EP", help=f"Zenoh endpoint to listen on (default {DEFAULT_LISTEN})")
    a("--connect", action="append", metavar="EP", help="Zenoh endpoint to connect to")
    a("--namespace", default="", help="topic namespace prefix (as the runtime's --namespace)")
    a("--key-style", default="bridge", choices=("bridge", "rmw_zenoh"), help="Zenoh key style")
    a("--can-interface", default="zenoh", help="zenoh (default), socketcan, ... (python-can interface)")
    a("--can-channel", default="hdlrm0", help="CAN channel (default hdlrm0, the runtime's default)")
    a("--camera", choices=("depth", "rgbd"), help="also render and publish the camera")
    a("--camera-hz", type=float, default=10.0, help="camera frame rate (default 10)")
    a("--sensor-hz", type=float, default=30.0, help="LiDAR and odometry rate (default 30)")
    a("--physics-hz", type=float, default=240.0, help="physics step rate (default 240)")
    a("--rate", type=float, default=1.0, help="sim seconds per wall second (default 1 = real time)")
    a("--no-wait", action="store_true", help="start the first episode without waiting for armed axes")
    a("--json", metavar="F", help="write the hdlrm-eval JSON records of the episodes here (- = stdout)")
    a("--record", type=Path, metavar="DIR", help="one MCAP per episode in DIR: published sensors, the runtime's "
      "cmd_vel, ground-truth labels, outcome (pip install 'hdlrm[record]'; docs/recording.md)")
    a("--write-runtime-config", type=Path, metavar="FILE",
      help="write the runtime TOML matching this robot and bus, then exit")
    add_common_arguments(p)
    return p


# --- runtime config file ----------------------------------------------------------------------------------


def runtime_config_toml(env_type: str, can_interface: str, can_channel: str, connect: str) -> str:
    """The [zenoh], [can] and [robot] sections hdlrm-runtime needs to drive this simulated robot: the
    world's robot description in full (node ids and directions as the runtime's defaults)."""
    base = RuntimeConfig()
    robot = replace(default_config(env_type).robot, left=base.robot.left, right=base.robot.right)
    table = {
        "zenoh": {"connect": [connect]},
        # the simulated ODrives ramp at the robot's acceleration limit, as the fast simulator does
        "can": {"interface": can_interface, "channel": can_channel, "input_mode": "vel_ramp"},
        "robot": robot,
    }
    header = ("hdlrm-runtime config for the hdlrm-sim robot (written by hdlrm-sim --write-runtime-config).\n"
              "Everything not listed keeps the defaults of deploy/runtime.toml.")
    text: str = to_toml(table, header=header)
    return text


# --- serving ----------------------------------------------------------------------------------------------


class _Stop(HdlrmError):
    """SIGTERM: end the serve loop through the same clean-up path as Ctrl-C (exit 0)."""

    exit_status = 0


def _on_term(signum: int, frame: Any) -> None:
    raise _Stop()


def open_can(interface: str, channel: str, transport: ZenohTransport) -> can.BusABC:
    if interface == "zenoh":
        from hdlrm.runtime.transport.zenoh_can_bus import ZenohCanBus

        return ZenohCanBus(channel, session=transport.session)  # CAN rides the sensor session
    return can.Bus(interface=interface, channel=channel)


def serve(bridge: BridgeSim, pub: ZenohSensorPublisher, env_type: str, seed: int, episodes: int, rate: float,
          wait: bool, record_dir: Path | None = None, transport: ZenohTransport | None = None) -> list[EpisodeRecord]:
    """Run episodes paced to the wall clock; returns the finished episodes' records. ``record_dir``: one MCAP
    per episode of everything ``transport`` publishes and receives, plus labels and the outcome."""
    records: list[EpisodeRecord] = []
    k = 0
    period = bridge.sensor_period
    while episodes == 0 or k < episodes:
        sc = bridge.scenario
        if wait:  # hold the world still, publishing, until the runtime has armed both axes
            frame = bridge.snapshot()
            while not all(a.armed for a in bridge.axes):
                bridge.odrives.poll(bridge.t)
                pub.publish(frame, sc, period)
                pub.publish_goal(sc, bridge.t)
                time.sleep(period)
            print(f"runtime connected: axes armed; episode {k + 1} starts", flush=True)
            wait = False
        er = None
        if record_dir is not None:
            from hdlrm.sim_bridge.recording.episodes import EpisodeRecording

            rcfg = RuntimeConfig()
            rcfg.zenoh.namespace = transport.namespace if transport is not None else ""
            er = EpisodeRecording(record_dir, sc, rcfg).start(transport=transport)
        pub.publish_goal(sc, bridge.t)
        next_goal = bridge.t + 1.0
        wall0, sim0 = time.monotonic(), bridge.t
        while bridge.done is None:
            bridge.step_physics()
            if bridge.frame_due:
                frame = bridge.sense()
                if er is not None:
                    st = frame.state
                    clear, ped = bridge.monitor.clearance(st.x, st.y, bridge.world.ped_positions())
                    hit = clear <= 0.0 or bool(bridge.done is not None and bridge.done.collision)
                    er.label(frame.t, clear, ped, hit)
                pub.publish(frame, sc, period)
                if bridge.t >= next_goal:  # late subscribers get the goal too
                    pub.publish_goal(sc, bridge.t)
                    next_goal += 1.0
            if rate > 0:
                ahead = (bridge.t - sim0) / rate - (time.monotonic() - wall0)
                if ahead > 0.002:
                    time.sleep(ahead)
        r = bridge.done
        rec = EpisodeRecord.from_attrs(r)
        records.append(rec)
        if er is not None:
            rec_status = er.finish(rec, bridge.t)
            print(f"recorded {rec_status['file']}: {rec_status['messages']} messages"
                  + (f", {rec_status['error']}" if rec_status["error"] else ""))
        print(episode_line(k, episodes or k + 1, rec), flush=True)
        k += 1
        if episodes == 0 or k < episodes:
            bridge.load(make_scenario(env_type, episode_seed("eval", seed, k)))
    return records


def argument_check(args: argparse.Namespace) -> None:
    """Everything wrong with the command line, before the Zenoh session opens (ConfigError, exit 2): a nan
    --rate or rate used to run, a negative --seed ran training scenarios, a huge one, an infinite rate, a bad
    namespace or an unwritable --json / --record / --write-runtime-config ended in a traceback (--json after
    every episode had run)."""
    if args.episodes < 0 or not (math.isfinite(args.rate) and args.rate >= 0):
        raise ConfigError(f"--episodes and --rate must be >= 0 and finite (got {args.episodes}, {args.rate:g})")
    check_sim_rates(args.physics_hz, args.sensor_hz, args.camera_hz)
    bad = eval_seed_error(args.seed)
    if bad is not None:
        raise ConfigError(bad)
    try:
        qualified_topic("scan", args.namespace)
    except ValueError as e:
        raise ConfigError(f"--namespace '{args.namespace}' is not a valid ROS namespace ({e})") from None
    check_output_path(args.json, "--json")
    check_output_path(args.write_runtime_config, "--write-runtime-config")
    if args.record is not None and args.record.exists() and not args.record.is_dir():
        raise ConfigError(f"--record {args.record} is a file, not a folder (one MCAP per episode goes there)")


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    configure_logging(args)
    try:
        argument_check(args)
    except ConfigError as e:
        print(f"hdlrm-sim: {one_line(e)}", file=sys.stderr)
        return 2
    listen = args.listen or ([] if args.connect else [DEFAULT_LISTEN])
    if args.write_runtime_config:
        connect = (args.listen or [DEFAULT_LISTEN])[0]
        args.write_runtime_config.parent.mkdir(parents=True, exist_ok=True)  # as --json makes its folder
        args.write_runtime_config.write_text(
            runtime_config_toml(args.env_type, args.can_interface, args.can_channel, connect)
        )
        print(f"wrote {args.write_runtime_config}: run hdlrm-runtime --model M --config {args.write_runtime_config}")
        return 0
    camera = ImageSpec(kind=args.camera) if args.camera else None
    signal.signal(signal.SIGTERM, _on_term)
    try:
        transport = ZenohTransport(args.connect or [], listen, key_style=args.key_style,
                                   namespace=args.namespace).open()
    except Exception as e:  # zenoh's errors are one line
        # a malformed or busy endpoint: this machine's configuration, nothing ran (as hdlrm-runtime: exit 2)
        print(f"hdlrm-sim: cannot open Zenoh session (listen {listen}, connect {args.connect}): "
              f"{strip_source_paths(e)}", file=sys.stderr)
        return 2
    bus = bridge = None
    records: list[EpisodeRecord] = []
    try:
        bus = open_can(args.can_interface, args.can_channel, transport)
        sc = make_scenario(args.env_type, episode_seed("eval", args.seed, 0))
        bridge = BridgeSim(sc, bus, camera=camera, camera_hz=args.camera_hz, sensor_hz=args.sensor_hz,
                           physics_hz=args.physics_hz)
        pub = ZenohSensorPublisher(transport, TopicsConfig(), camera=camera is not None)
        print(f"hdlrm-sim: {args.env_type} seed {sc.seed}; Zenoh listen {listen} connect {args.connect or []}; "
              f"CAN {args.can_interface}:{args.can_channel}"
              + ("" if args.no_wait else "; waiting for hdlrm-runtime to arm the axes"), flush=True)
        if args.record is not None:
            from hdlrm.runtime.recording.mcap_file import mcap_sink_factory
            from hdlrm.runtime.ros2.messages import TwistStamped

            mcap_sink_factory()  # RecordingError (exit 2) without the record extra
            transport.subscribe_latest(TopicsConfig().cmd_vel, TwistStamped, lambda r: None)  # tapped: recorded
        records = serve(bridge, pub, args.env_type, args.seed, args.episodes, args.rate, not args.no_wait,
                        args.record, transport)
    except (KeyboardInterrupt, _Stop):
        print("hdlrm-sim: stopped", file=sys.stderr)
    except can.CanInterfaceNotImplementedError as e:  # --can-interface names no python-can interface
        print(f"hdlrm-sim: CAN {args.can_interface}:{args.can_channel}: {one_line(e)}", file=sys.stderr)
        return 2
    except can.CanError as e:
        print(f"hdlrm-sim: CAN {args.can_interface}:{args.can_channel}: {e}", file=sys.stderr)
        return 1
    except HdlrmError as e:  # a world that cannot be built, a bad scenario config, ...
        print(f"hdlrm-sim: {one_line(e)}", file=sys.stderr)
        return exit_code(e)
    finally:
        if bridge is not None:
            bridge.close()
        if bus is not None:
            bus.shutdown()
        transport.close()
    if records:
        row = summarise(records, "hdlrm-sim", args.env_type, args.seed)
        print(format_table([row], {args.env_type: {"min_ped_distance": min_ped_distance(records)}}),
              file=sys.stderr if args.json == "-" else sys.stdout)
        if args.json:
            write_json(args.json, [row])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

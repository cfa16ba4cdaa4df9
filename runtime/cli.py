"""``hdlrm-runtime``: run an exported HDLRM policy on a robot over Zenoh (sensors) and CAN (ODrives).

``--model`` takes an exported model file (``*.onnx``) or the name of a registered policy (``hdlrm.policies``
entry points, e.g. ``dwa``); the motor driver is ``[motors] driver`` (``hdlrm.motor_drivers``, default odrive).

Exit codes: 0 after a clean stop (SIGINT/SIGTERM), 2 for a bad model/config/argument and for every other
start-up failure (a zenoh config file that does not parse, a namespace or topic that is no ROS name, an
endpoint zenoh cannot listen on; a model the robot description cannot run), reported in one line on stderr
without library source paths before any CAN frame is sent, 1 for a failure while running.
"""

from __future__ import annotations

import argparse
import difflib
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from hdlrm.runtime.cli_common import add_common_arguments, check_output_path, configure_logging
from hdlrm.runtime.config import ConfigError, RuntimeConfig, load_config
from hdlrm.runtime.contract.errors import HdlrmError, RegistryError, exit_code, one_line, strip_source_paths
from hdlrm.runtime.policies.base import Policy, load_policy
from hdlrm.runtime.registry import MOTOR_DRIVERS, load

SIM_GROUP = "hdlrm.sim_backends"
SIM_NAME = "pybullet"
EXIT_USAGE = 2


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hdlrm-runtime",
        description="Run an HDLRM policy: LaserScan/Odometry/goal over Zenoh in, ODrive CAN commands out.",
        epilog="Options and defaults: deploy/runtime.toml. --sim takes --env-type/--episodes/--seed/--json/--guidance "
        "(pip install 'hdlrm[sim]'). Exit: 0 stop, 1 failure, 2 bad input.",
    )
    a = p.add_argument
    a("--model", metavar="ONNX", help="exported policy.onnx or a policy name")
    a("--config", metavar="TOML", help="runtime config (default: deploy/runtime.toml's values)")
    a("--connect", action="append", metavar="EP", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    a("--listen", action="append", metavar="EP", help="Zenoh endpoint to listen on (repeatable)")
    a("--zenoh-config", metavar="JSON5", help="Zenoh json5 config file (docs/security.md)")
    a("--namespace", metavar="NS", help="topic namespace prefix")
    a("--key-style", choices=("bridge", "rmw_zenoh"), help="Zenoh key style")
    a("--domain-id", type=int, metavar="N", help="ROS_DOMAIN_ID (rmw_zenoh)")
    a("--can-interface", metavar="I", help="python-can interface: socketcan, virtual, zenoh, ...")
    a("--can-channel", metavar="C", help="CAN channel, e.g. can0")
    a("--can-log", metavar="FILE", help="all CAN traffic, both directions, in candump log format")
    a("--record", metavar="MCAP", help="record inputs, outputs, decisions, CAN (--record-max-mb MB, "
      "--record-split-s S)")
    # listed in --record's help (the full --help fits one screen)
    a("--record-max-mb", type=float, metavar="MB", help=argparse.SUPPRESS)
    a("--record-split-s", type=float, metavar="S", help=argparse.SUPPRESS)
    a("--budget-ms", type=float, metavar="MS", help="scan-to-CAN latency budget (default 10)")
    a("--odom-source", choices=("zenoh", "wheels"), help="odometry from Zenoh or from the wheel encoders")
    a("--sim", action="store_true", help="drive the bundled pybullet robot in this process")
    a("--check-motors", action="store_true", help="wheels up: check node ids and wheel directions")
    a("--check-speed", type=float, default=0.5, metavar="REV_S", help=argparse.SUPPRESS)  # wheel rev/s
    a("--check-duration", type=float, default=1.0, metavar="S", help=argparse.SUPPRESS)  # per direction
    add_common_arguments(p, compact=True)
    return p


def apply_overrides(cfg: RuntimeConfig, args: argparse.Namespace) -> RuntimeConfig:
    z, c = cfg.zenoh, cfg.can
    if getattr(args, "zenoh_config", None):
        # the file named on the command line brings its own endpoints (TLS listeners, a router ...)
        z.config_file, z.connect, z.listen = args.zenoh_config, [], []
    if args.connect:
        z.connect = list(args.connect)
    if args.listen:
        z.listen = list(args.listen)
    if args.namespace is not None:
        z.namespace = args.namespace
    if args.key_style:
        z.key_style = args.key_style
    if args.domain_id is not None:
        z.domain_id = args.domain_id
    if args.can_interface:
        c.interface = args.can_interface
    if args.can_channel:
        c.channel = args.can_channel
    if args.can_log:
        c.log_file = args.can_log
    r = cfg.record
    if getattr(args, "record", None):
        r.path = args.record
    if getattr(args, "record_max_mb", None) is not None:
        r.max_mb = args.record_max_mb
    if getattr(args, "record_split_s", None) is not None:
        r.split_s = args.record_split_s
    if args.budget_ms is not None:
        cfg.control.budget_ms = args.budget_ms
    if args.odom_source:
        cfg.odometry.source = args.odom_source
    return cfg.validate()


def check_model(policy: Any, cfg: RuntimeConfig, name: str) -> None:
    """Hard limits above the model (raises ModelError -> exit 2, before any CAN frame): the integrity of an
    ONNX policy ([model]: digest version, pin, signature) and its action table against the robot's speed
    limits (the limits live in the robot description, not in the model). Planners carry no model file."""
    meta = getattr(policy, "meta", None)
    if meta is None or not hasattr(policy, "model_sha256"):
        return
    from hdlrm.runtime.contract.model_integrity import check_model_integrity
    from hdlrm.runtime.contract.robot import check_model_fits

    mc = cfg.model
    check_model_integrity(policy, allow_legacy_digest=mc.allow_legacy_digest, pinned_sha256=mc.pinned_sha256,
                          public_key=mc.public_key)
    check_model_fits(cfg.robot, meta.actions, getattr(meta, "robot", None), name)


def check_output_files(cfg: RuntimeConfig, args: argparse.Namespace) -> None:
    """The CAN log and the recording, refused here (ConfigError -> exit 2, before any CAN frame) when they
    cannot be written or would overwrite a file this runtime reads (the model, a config, a key): found at
    start-up, not as a runtime failure with the motors armed, and never at the cost of the model file."""
    robot_file = cfg.robot_file and Path(args.config or ".").parent / cfg.robot_file  # relative to the config
    inputs = [args.model, args.config, cfg.zenoh.config_file, cfg.model.public_key, robot_file or None]
    check_output_path(cfg.can.log_file or None, "can.log_file (--can-log)", inputs, make_parent=False)
    if not args.sim:  # (--sim --record is a folder of episode files: the simulator checks it)
        check_output_path(cfg.record.path or None, "record.path (--record)", [*inputs, cfg.can.log_file],
                          make_parent=False)


def check_can_interface(cfg: RuntimeConfig) -> None:
    """A ``can.interface`` python-can does not know is a typo that no retry can cure: refused at start-up
    (ConfigError -> exit 2) instead of a runtime that reports "ready" and retries the bus forever."""
    from can.interfaces import VALID_INTERFACES

    name = cfg.can.interface
    if name not in VALID_INTERFACES:
        close = difflib.get_close_matches(name, sorted(VALID_INTERFACES), n=1)
        raise ConfigError(f"can.interface '{name}' is not a python-can interface"
                          + (f" (did you mean '{close[0]}'?)" if close else "")
                          + f"; known: {', '.join(sorted(VALID_INTERFACES))}")


def startup_error_text(e: BaseException) -> str:
    """One line, without the library's source paths ("at /root/.cargo/.../tcp.rs:61.")."""
    text: str = strip_source_paths(e)
    return text


def _fail(msg: str) -> int:
    print(f"hdlrm-runtime: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def load_sim_backend() -> Any:
    """The ``run_from_runtime_cli`` of the pybullet backend, found by entry point (never imported directly,
    so the runtime has no dependency on hdlrm.sim_bridge or pybullet). Raises RuntimeError if missing."""
    eps = entry_points(group=SIM_GROUP, name=SIM_NAME)
    ep = next(iter(eps), None)
    hint = "install the simulator extra: pip install 'hdlrm[sim]'"
    if ep is None:
        raise RegistryError(f"no '{SIM_NAME}' simulator backend registered ({SIM_GROUP}); {hint}")
    try:
        return ep.load()
    except ImportError as e:
        raise RegistryError(f"simulator backend '{SIM_NAME}' cannot be imported ({e}); {hint}") from None


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if rest and not args.sim:
        parser.print_usage(sys.stderr)
        return _fail(f"unrecognized arguments: {' '.join(rest)}")
    configure_logging(args)  # INFO by default: a service says what it runs with ("ready" line)
    if not args.model and not args.check_motors:
        parser.print_usage(sys.stderr)
        return _fail("the following arguments are required: --model")
    # Everything that can be wrong with the inputs is checked here, before any CAN frame exists.
    try:
        cfg = apply_overrides(load_config(args.config), args)
        check_output_files(cfg, args)
        if not args.sim:  # (--sim drives its own virtual bus)
            check_can_interface(cfg)
        if not cfg.record.path and (args.record_max_mb is not None or args.record_split_s is not None):
            logging.getLogger("hdlrm.runtime").warning(
                "--record-max-mb / --record-split-s have no effect without --record (or [record] path)")
        if args.check_motors and not (0.05 <= args.check_speed <= 5.0 and 0.2 <= args.check_duration <= 10.0):
            raise ConfigError("--check-speed must lie in [0.05, 5] wheel rev/s and --check-duration in [0.2, 10] s")
    except ConfigError as e:
        return _fail(str(e))
    if args.check_motors:
        return run_check_motors(cfg, args.check_speed, args.check_duration)
    try:
        # a model file (*.onnx) or a registered policy name (hdlrm.policies: dwa, apf, greedy, ...)
        policy = load_policy(args.model)
        check_model(policy, cfg, str(args.model))
        if not args.sim:
            load(MOTOR_DRIVERS, cfg.motors.driver, what="motor driver")  # a typo stops here, before CAN
    except HdlrmError as e:
        print(f"hdlrm-runtime: error: {one_line(e)}", file=sys.stderr)
        return int(exit_code(e))
    if cfg.record.path and not args.sim:
        from hdlrm.runtime.recording.mcap_file import mcap_sink_factory
        from hdlrm.runtime.recording.recorder import RecordingError

        try:
            mcap_sink_factory()  # the mcap extra is there (an unwritable path only stops the recording)
        except RecordingError as e:
            return _fail(str(e))
    if args.sim:
        try:
            run_sim = load_sim_backend()
        except HdlrmError as e:
            print(f"hdlrm-runtime: error: {one_line(e)}", file=sys.stderr)
            return int(exit_code(e))
        args.runtime_config, args.policy = cfg, policy
        return int(run_sim(args, list(rest)) or 0)
    return run_robot(policy, cfg)


def run_check_motors(cfg: RuntimeConfig, wheel_rev_s: float, duration_s: float) -> int:
    """``--check-motors`` (docs/bring-up.md): one line per wheel on stdout; 0 all pass, 1 a check failed or
    was aborted (estop, signal, axis error), 2 bad configuration before any CAN frame. Watches the estop
    topic over Zenoh the whole time; the axes end zeroed and IDLE on every path."""
    from hdlrm.runtime.control.estop import EstopBool
    from hdlrm.runtime.drivers.odrive.diff_drive import DiffDriveMotors
    from hdlrm.runtime.drivers.odrive.motor_check import MotorCheck
    from hdlrm.runtime.transport.zenoh_transport import ZenohTransport, make_zenoh_config

    if cfg.motors.driver != "odrive":
        return _fail(f"--check-motors drives ODrive axes; [motors] driver is '{cfg.motors.driver}'")
    cfg.can.poll_encoders = True  # Get_Encoder_Estimates by RTR (a configured cyclic message counts too)
    abort = threading.Event()
    estop = {"active": False}

    def on_signal(signum: int, _frame: Any) -> None:
        logging.getLogger("hdlrm.runtime").warning("%s: stopping the motor check", signal.Signals(signum).name)
        abort.set()

    def on_estop(r: Any) -> None:  # anything but an exact false engages; only an exact false releases
        estop["active"] = not r.msg.strict_release
        if estop["active"]:
            abort.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    z = cfg.zenoh
    transport = ZenohTransport(key_style=z.key_style, namespace=z.namespace,  # type: ignore[arg-type]
                               domain_id=z.domain_id, accept_humble_hash=z.accept_humble_type_hash,
                               publish_humble_hash=z.publish_humble_type_hash,
                               config=make_zenoh_config(z.connect, z.listen, config_file=z.config_file or None))
    try:
        try:
            motors = DiffDriveMotors(cfg.robot, cfg.can, feed_period_s=cfg.control.watchdog_feed_period_s)
            transport.open()
        except Exception as e:  # noqa: BLE001 - before any CAN frame: bad configuration of this machine
            print(f"hdlrm-runtime: error: {startup_error_text(e)}", file=sys.stderr)
            return EXIT_USAGE
        transport.subscribe_latest(cfg.topics.estop, EstopBool, on_estop, max_payload=cfg.inputs.max_estop_bytes)
        check = MotorCheck(motors, wheel_rev_s=wheel_rev_s, duration_s=duration_s, abort=abort,
                           estop_active=lambda: estop["active"], listen_s=0.5,
                           answer_timeout_s=max(1.0, 2 * cfg.can.heartbeat_timeout_s))
        try:
            wheels = check.run()
        except HdlrmError as e:
            print(f"hdlrm-runtime: check-motors: {one_line(e)}", file=sys.stderr)
            return 1
        for w in wheels:
            print(w.line(), flush=True)
        return 0 if all(w.passed for w in wheels) else 1
    finally:
        transport.close()


def run_robot(policy: Policy, cfg: RuntimeConfig) -> int:
    from hdlrm.runtime.node import ZenohRuntime  # zenoh is imported only when we really run

    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        logging.getLogger("hdlrm.runtime").warning("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        rt = ZenohRuntime(policy, cfg)
    except Exception as e:  # noqa: BLE001 - nothing has reached the CAN bus yet: a start-up failure
        # a zenoh config file that does not parse, an endpoint zenoh cannot listen on, a malformed locator,
        # a CAN interface that cannot open: all bad configuration of this machine -> 2, so systemd does not
        # restart a runtime that can never start (RestartPreventExitStatus=2)
        print(f"hdlrm-runtime: error: {startup_error_text(e)}", file=sys.stderr)
        return EXIT_USAGE
    try:
        rt.run(stop)
    except Exception as e:  # noqa: BLE001 - rt.run already stopped the robot in its finally
        # a ConfigError here is the session failing to open (before any CAN frame): 2; anything else: 1
        print(f"hdlrm-runtime: error: {startup_error_text(e)}", file=sys.stderr)
        return EXIT_USAGE if isinstance(e, ConfigError) else 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

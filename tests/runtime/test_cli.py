"""hdlrm-runtime CLI: bad inputs exit 2 before any CAN frame, SIGTERM stops the robot.

Import hygiene (no torch/pybullet/sim/training in the runtime) is tested for every module in test_runtime_deps.py.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import time

import can
import pytest
from helpers.odrive_node import FakeODrives, fresh_channel
from helpers.onnx_policy import build_graph, default_metadata, finish, write_policy

from hdlrm.runtime import cli
from hdlrm.runtime.drivers.odrive import cansimple as od


def _run_main(capsys, *argv):
    rc = cli.main(list(argv))
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("kind", ["missing", "garbage", "no_meta", "shape"])
def test_bad_model_exits_2_before_any_can_frame(tmp_path, capsys, kind):
    path = tmp_path / "bad.onnx"
    if kind == "garbage":
        path.write_bytes(b"\x08\x07garbage" * 50)
    elif kind == "no_meta":
        path.write_bytes(finish(build_graph(default_metadata()), None))
    elif kind == "shape":
        meta = default_metadata()
        path.write_bytes(finish(build_graph(meta, scan_shape=(3, 100)), meta))
    ch = fresh_channel("cli")
    nodes = FakeODrives(ch)
    try:
        log = tmp_path / "can.log"
        rc, err = _run_main(
            capsys, "--model", str(path), "--can-interface", "virtual", "--can-channel", ch, "--can-log", str(log)
        )
        assert rc == 2
        assert err.startswith("hdlrm-runtime: error: ") and err.count("\n") == 1
        assert nodes.process(timeout=0.1) == 0 and not log.exists()
    finally:
        nodes.close()


def test_bad_config_and_arguments_exit_2(tmp_path, capsys):
    model = write_policy(tmp_path / "p.onnx")
    (tmp_path / "c.toml").write_text("[control]\nbudget_ms = -1\n")
    rc, err = _run_main(capsys, "--model", str(model), "--config", str(tmp_path / "c.toml"))
    assert rc == 2 and "control.budget_ms = -1.0 is outside its range [0.1, 1000]" in err
    rc, err = _run_main(capsys, "--model", str(model), "--connect", "localhost")
    assert rc == 2 and "proto/address" in err
    rc, err = _run_main(capsys, "--model", str(model), "--episodes", "3")
    assert rc == 2 and "unrecognized arguments: --episodes 3" in err
    with pytest.raises(SystemExit) as ei:
        cli.main(["--help"])
    assert ei.value.code == 0
    assert len(capsys.readouterr().out.splitlines()) <= 40  # fits one screen


def test_sim_without_backend_gives_clear_error(tmp_path, capsys, monkeypatch):
    model = write_policy(tmp_path / "p.onnx")
    monkeypatch.setattr(cli, "entry_points", lambda **kw: [])
    rc, err = _run_main(capsys, "--model", str(model), "--sim", "--episodes", "1")
    assert rc == 2 and "pip install 'hdlrm[sim]'" in err


def test_sim_backend_is_loaded_by_entry_point(tmp_path, capsys, monkeypatch):
    model = write_policy(tmp_path / "p.onnx")
    seen = {}

    def backend(args, rest):
        seen["args"], seen["rest"] = args, rest
        return 0

    class EP:
        def load(self):
            return backend

    monkeypatch.setattr(
        cli, "entry_points", lambda **kw: [EP()] if kw == {"group": cli.SIM_GROUP, "name": "pybullet"} else []
    )
    rc, _ = _run_main(capsys, "--model", str(model), "--sim", "--env-type", "semi", "--episodes", "2", "--seed", "5")
    assert rc == 0 and seen["rest"] == ["--env-type", "semi", "--episodes", "2", "--seed", "5"]
    assert seen["args"].policy.n_actions == 15 and seen["args"].runtime_config.can.interface == "virtual"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _read_until(proc: subprocess.Popen, marker: bytes, timeout: float) -> bytes:
    """stderr of ``proc`` up to and including ``marker`` (or all of it, if it exits or times out first)."""
    buf, end, fd = b"", time.monotonic() + timeout, proc.stderr.fileno()
    while marker not in buf and time.monotonic() < end:
        ready, _, _ = select.select([fd], [], [], 0.1)
        if ready:
            chunk = os.read(fd, 4096)
            if not chunk:  # exited
                break
            buf += chunk
    return buf


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_zero_velocity_then_idle_then_exit(tmp_path, sig):
    model = write_policy(tmp_path / "p.onnx")
    cfgf = tmp_path / "rt.toml"
    cfgf.write_text(f'[zenoh]\nconnect = []\nlisten = ["tcp/127.0.0.1:{_free_port()}"]\n')
    log = tmp_path / "can.log"
    cmd = [sys.executable, "-m", "hdlrm.runtime.cli", "--model", str(model), "--config", str(cfgf)]
    cmd += ["--can-interface", "virtual", "--can-channel", f"sig{int(sig)}", "--can-log", str(log), "-v"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "NOTIFY_SOCKET": ""}
    )
    try:
        # "runtime ready" is logged once the axes are armed and both threads run. (Waiting for the CAN log
        # to grow instead waits for its write buffer to fill: ~5 s of watchdog feeds.)
        err = _read_until(proc, b"runtime ready", timeout=30)
        assert b"runtime ready" in err, err.decode(errors="replace")
        assert log.exists(), "no CAN log"
        time.sleep(0.2)  # a few watchdog feeds
        proc.send_signal(sig)
        rc = proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 0, proc.stderr.read().decode()
    frames = [(f.arbitration_id, bytes(f.data)) for f in can.CanutilsLogReader(str(log))
              if f.arbitration_id & 0x1F != od.Cmd.RX_SDO]  # watchdog SDO config: tests/runtime/test_hw_watchdog.py
    assert frames[:3] == [
        (0x00B, bytes.fromhex("0200000001000000")),
        (0x00D, bytes(8)),
        (0x007, bytes.fromhex("08000000")),
    ]
    idle = bytes.fromhex("01000000")
    assert frames[-2:] == [(0x007, idle), (0x027, idle)]  # both axes IDLE last ...
    zero = [f for f in frames[-4:-2]]
    assert {a for a, _ in zero} == {0x00D, 0x02D} and all(
        od.decode_set_input_vel(can.Message(arbitration_id=a, data=d, is_extended_id=False)).vel_rev_s == 0.0
        for a, d in zero
    )  # ... after zero


@pytest.mark.parametrize(
    ("kind", "needle"),
    [
        ("zenoh_json5", "zenoh config"),
        ("namespace", "zenoh.namespace 'bad name!' is not a valid ROS namespace"),
        ("topic", "topics.scan 'sc*an' is not a valid ROS topic name"),
        ("listen_address", "zenoh session cannot start: Can not create a new TCP listener"),
        ("listen_port", "port 'notaport' is not a number in [0, 65535]"),  # now the config's check, not zenoh's
        ("listen_protocol", "zenoh session cannot start: Unicast not supported for udx protocol"),
        ("shield_for_model", "[shield] with this model: shield.moving_rule = 'passive' needs horizon_s"),
    ],
)
def test_every_startup_failure_exits_2_in_one_line_without_library_paths(tmp_path, capsys, kind, needle):
    """A runtime that can never start must not be restarted by systemd every 2 s (RestartPreventExitStatus=2)
    and must say why in one line an operator can act on: no Rust source paths of the zenoh build."""
    model = write_policy(tmp_path / "p.onnx")
    cfg = tmp_path / "c.toml"
    args: list[str] = []
    if kind == "zenoh_json5":
        (tmp_path / "z.json5").write_text("{ mode: 'peer', this is not json5 ")
        cfg.write_text(f'[zenoh]\nconfig_file = "{tmp_path / "z.json5"}"\n')
        args = ["--config", str(cfg)]
    elif kind == "namespace":
        args = ["--namespace", "bad name!"]
    elif kind == "topic":
        cfg.write_text('[topics]\nscan = "sc*an"\n')
        args = ["--config", str(cfg)]
    elif kind == "shield_for_model":  # valid on its own, but the model's 0.8 m/s cannot stop within 1 s
        cfg.write_text('[shield]\nmoving_rule = "passive"\naccel_max_mps2 = 0.5\n')
        args = ["--config", str(cfg)]
    else:
        listen = {"listen_address": "tcp/203.0.113.7:7447", "listen_port": "tcp/127.0.0.1:notaport",
                  "listen_protocol": "udx/127.0.0.1:9"}[kind]
        args = ["--listen", listen]
    ch = fresh_channel("startup")
    nodes = FakeODrives(ch)
    try:
        rc, err = _run_main(capsys, "--model", str(model), "--connect", f"tcp/127.0.0.1:{_free_port()}",
                            "--can-interface", "virtual", "--can-channel", ch, *args)
        assert rc == 2, err
        assert err.startswith("hdlrm-runtime: error: ") and err.count("\n") == 1 and needle in err, err
        assert ".rs:" not in err and "/root/" not in err and ".cargo" not in err, err
        assert nodes.process(timeout=0.1) == 0  # the motors were never armed
    finally:
        nodes.close()

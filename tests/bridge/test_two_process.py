"""hdlrm-sim and hdlrm-runtime as two processes on a machine without vcan: sensors over Zenoh, CAN frames
over the Zenoh CAN interface (python-can ``interface="zenoh"``), real time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("onnx")

from helpers.greedy_policy import build as build_greedy  # noqa: E402
from helpers.ports import free_port  # noqa: E402


def test_sim_and_runtime_processes_complete_an_episode(tmp_path):
    model = build_greedy(tmp_path / "greedy.onnx")
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "sim-runtime.toml"
    sim_cmd = [sys.executable, "-m", "hdlrm.sim_bridge.bullet.cli"]
    subprocess.run([*sim_cmd, "--write-runtime-config", str(cfg), "--listen", ep], check=True,
                   capture_output=True, timeout=60)
    assert f'connect = ["{ep}"]' in cfg.read_text()
    # the toy model's three actions all drive forward (no turn in place): the shield's default tie-break by wall
    # clearance then arcs along the wall, and about one run in six of this real-time episode timed out (27.2 s,
    # against 18.3 s in the deterministic pybullet evaluation); this test is about the two processes, so it keeps
    # the tie-break by Q (docs/shield.md, "Limits")
    cfg.write_text(cfg.read_text() + '\n[shield]\nfallback_ties = "q"\n')
    sim = subprocess.Popen([*sim_cmd, "--env-type", "semi", "--episodes", "1", "--listen", ep],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # the runtime's CAN bus finds the simulator's endpoint through python-can's own CAN_CONFIG variable
    env = {**os.environ, "CAN_CONFIG": f'{{"connect": "{ep}"}}'}
    rt = subprocess.Popen([sys.executable, "-m", "hdlrm.runtime.cli", "--model", str(model), "--config", str(cfg)],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        out, _ = sim.communicate(timeout=60)
    finally:
        for p in (sim, rt):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in (sim, rt):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    rt_out = rt.stdout.read() if rt.stdout else ""
    assert sim.returncode == 0, out + rt_out
    assert "axes armed" in out, out + rt_out
    assert "episode 1/1 semi seed 1000000: success" in out, out + rt_out

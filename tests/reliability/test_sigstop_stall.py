"""SIGSTOP a driving hdlrm-runtime process for 1 s while the sensors keep publishing, then SIGCONT: the
runtime must not drive on what queued up meanwhile. The first Set_Input_Vel after the pause is zero, the
robot is held (status: a ``stall`` stop, ``stalls`` counted) and drives again on samples that arrived after
the gap.

Two processes on loopback, no vcan: this test plays the robot (sensors on a Zenoh session, simulated ODrive
axes on the python-can ``zenoh`` interface, their own watchdog left off so the pause does not trip it); the
runtime is the real CLI.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

from helpers.hostile import goal_bytes, odom_bytes, scan_bytes
from helpers.odrive_robot import Robot, runtime_env
from helpers.onnx_policy import action_index, default_metadata, write_policy
from helpers.ports import free_port

from hdlrm.runtime.ros2 import messages as m
from hdlrm.runtime.transport.zenoh_transport import ZenohTransport, make_zenoh_config

PAUSE_S = 1.0  # > the stale period (3 x 0.1 s)


def test_sigstop_then_sigcont_holds_until_fresh_samples(tmp_path):
    sensor_ep, can_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    meta = default_metadata()
    model = write_policy(tmp_path / "p.onnx", meta, prefer=action_index(meta, 0.4, 0.0))
    cfgf = tmp_path / "rt.toml"
    cfgf.write_text(f'[zenoh]\nconnect = ["{sensor_ep}"]\nlisten = []\n'
                    '[can]\ninterface = "zenoh"\nchannel = "can0"\nhw_watchdog_timeout_s = 0.0\n'
                    '[control]\nstatus_period_s = 0.1\n')
    robot = Robot(can_ep)
    tp = ZenohTransport(config=make_zenoh_config([], [sensor_ep])).open()
    pubs = {name: tp.publisher(name, cls) for name, cls in
            (("scan", m.LaserScan), ("odom", m.Odometry), ("goal_pose", m.PoseStamped))}
    status: list[dict] = []
    tp.subscribe_latest("hdlrm/status", m.String, lambda r: status.append(m.parse_status(r.msg)))
    sensing = threading.Event()
    done = threading.Event()

    def sensor() -> None:  # a 30 Hz LiDAR and odometry that never pause
        while not done.is_set():
            if sensing.is_set():
                pubs["odom"].put_bytes(odom_bytes())
                pubs["scan"].put_bytes(scan_bytes())
            time.sleep(1 / 30)

    feeder = threading.Thread(target=sensor, daemon=True)
    feeder.start()
    cmd = [sys.executable, "-m", "hdlrm.runtime.cli", "--model", str(model), "--config", str(cfgf)]
    env = runtime_env(can_ep)
    out = open(tmp_path / "runtime.out", "wb")
    rt = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
    try:
        sensing.set()
        end = time.monotonic() + 40
        while time.monotonic() < end and not robot.driving():
            assert rt.poll() is None, (tmp_path / "runtime.out").read_text()
            pubs["goal_pose"].put_bytes(goal_bytes(50.0, 0.0))
            time.sleep(0.1)
        assert robot.driving(), "runtime never drove: " + (tmp_path / "runtime.out").read_text()[-3000:]
        time.sleep(0.3)
        assert robot.driving()
        os.kill(rt.pid, signal.SIGSTOP)
        time.sleep(PAUSE_S)  # the sensors keep publishing into the stopped process's sockets
        t_cont = time.monotonic()
        os.kill(rt.pid, signal.SIGCONT)
        def moving_again() -> bool:  # both axes commanded forward again by frames sent after the pause
            after = [(node, v) for t, node, v in list(robot.bus.vel) if t >= t_cont]
            return {node for node, v in after if v != 0.0} == {0, 1}

        end = time.monotonic() + 10
        while time.monotonic() < end and not (moving_again() and any(s.get("stalls", 0) for s in status)):
            time.sleep(0.02)
        after = [(t, node, v) for t, node, v in list(robot.bus.vel) if t >= t_cont]
        assert after, "no Set_Input_Vel after SIGCONT: " + (tmp_path / "runtime.out").read_text()[-2000:]
        first = {node: v for t, node, v in reversed(after)}  # each axis' first command after the pause
        assert first == {0: 0.0, 1: 0.0}, after[:6]
        assert moving_again(), "never drove again on fresh samples"
        # no motion on the backlog delivered right after the pause: held for a control period after the gap
        # was noticed (without the stall rule the backlog drives within milliseconds of SIGCONT). The gap is
        # noticed after SIGCONT (t_cont is read before the signal) and motion needs samples that arrived a
        # control period after that, so load only makes the first motion later, never earlier. (The one
        # failure of this bound, at load ~6, was a command worked out before the pause by a cycle that
        # SIGSTOP caught mid-way and sent after SIGCONT: fixed in the runtime, tests/runtime/test_stall_lock.py.)
        moving = [t for t, _, v in after if v != 0.0]
        print(f"first zero {after[0][0] - t_cont:.3f} s, first motion {moving[0] - t_cont:.3f} s after SIGCONT")
        assert moving and moving[0] - t_cont >= 0.095, (moving[0] - t_cont, after[:8])  # gap_until >= SIGCONT + 0.1 s
        stalled = [s for s in status if s.get("stalls")]
        assert stalled and stalled[-1]["stalls"] >= 1 and stalled[-1]["safety_stops"].get("stall", 0) >= 1
    finally:
        done.set()
        if rt.poll() is None:
            os.kill(rt.pid, signal.SIGCONT)
            rt.send_signal(signal.SIGINT)
            try:
                rt.wait(10)
            except subprocess.TimeoutExpired:
                rt.kill()
                rt.wait()
        out.close()
        tp.close()
        robot.close()

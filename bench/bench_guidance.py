#!/usr/bin/env python3
"""Guidance benchmark (docs/guidance.md): replanning time, online-map update time, and the control loop's
scan -> CAN latency with and without the guidance thread running beside it.

1. ``replan``: a 40 x 40 m indoor map at 0.1 m (a 4 x 4 grid of rooms with doors, clutter), ``--plans``
   random start / goal pairs, planned at 0.2 m (the 0.1 m map max-pooled, as the runtime does). Timed per
   plan: the replan on a changed map (inflation + pooling + distance field until the robot's cell is final
   + 3 m; a new map message, or the online map's replan with a new goal), a new goal on a static map (that
   field only, the costmap cached), the periodic replan on the unchanged static map after the robot drove
   1 m (the field reused: goal re-check, wave extended if needed, full path re-extracted), the wave grown
   after the robot is pushed 3 m off, the replan after new obstacles appear 2-5 m from the robot (the
   online map's path: costmap recomputed in the changed window, the wave repaired: its goal side kept),
   the field over the whole map (the simulator, once per episode), and the per-tick sub-goal (a short
   descent + line-of-sight check). Each with wall and thread CPU time (the difference is preemption on a
   shared machine).
2. ``map_update``: ``OnlineMap.update`` of a 720-beam scan of that map from random free poses (40 x 40 m at 0.1 m).
3. ``loop``: the real ControlLoop with ``--model`` (default deploy/policy.onnx) paced at 30 Hz for
   ``--loop-s`` seconds, once alone and once with a guidance thread (static map on ``map`` plus the online
   map from the scans, 5 Hz, replanning every 1 s) running in the same process; the loop's own arrival ->
   CAN-send latency is compared side by side.

    python bench/bench_guidance.py [--plans 200] [--scans 500] [--loop-s 30] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from helpers.loop_rig import goal_msg, odom_msg, scan_msg  # noqa: E402
from helpers.odrive_node import FakeODrives  # noqa: E402

from hdlrm.runtime.config import RuntimeConfig  # noqa: E402
from hdlrm.runtime.control.loop import ControlLoop  # noqa: E402
from hdlrm.runtime.drivers.odrive.diff_drive import DiffDriveMotors  # noqa: E402
from hdlrm.runtime.guidance.costmap import CostmapBuilder, GridGeometry, planning_costmap  # noqa: E402
from hdlrm.runtime.guidance.guidance import Guidance, occupancy_message  # noqa: E402
from hdlrm.runtime.guidance.online_map import OnlineMap, OnlineMapConfig  # noqa: E402
from hdlrm.runtime.guidance.planner import FieldPlanner, NoPath  # noqa: E402
from hdlrm.runtime.policies.onnx_q import OnnxPolicy  # noqa: E402

RES = 0.1
SIZE = 40.0
GEO = GridGeometry(-20.0, -20.0, RES, int(SIZE / RES), int(SIZE / RES))


def pct(a: list[float] | np.ndarray) -> dict[str, float]:
    x = np.asarray(a, dtype=np.float64)
    return {"n": int(x.size), "p50_ms": round(float(np.percentile(x, 50)), 3),
            "p99_ms": round(float(np.percentile(x, 99)), 3), "max_ms": round(float(x.max()), 3)}


def indoor_map(rng: np.random.Generator) -> np.ndarray:
    """int8 occupancy: an outer wall, a 4 x 4 grid of 10 m rooms with 1.2 m doors, 80 boxes of clutter."""
    n = GEO.width
    occ = np.zeros((n, n), np.int8)
    occ[[0, -1], :] = 100
    occ[:, [0, -1]] = 100
    cells = int(10.0 / RES)
    door = int(1.2 / RES)
    for k in range(1, 4):
        occ[k * cells, :] = 100
        occ[:, k * cells] = 100
    for k in range(1, 4):
        for r in range(4):
            a = r * cells + int(rng.integers(door, cells - 2 * door))
            occ[k * cells, a:a + door] = 0  # door in the horizontal wall k, room column r
            b = r * cells + int(rng.integers(door, cells - 2 * door))
            occ[b:b + door, k * cells] = 0
    for _ in range(80):
        i, j = rng.integers(5, n - 10, 2)
        h, w = rng.integers(2, 8, 2)
        occ[i:i + h, j:j + w] = 100
    return occ


def free_point(rng: np.random.Generator, occ: np.ndarray, clearance_cells: int = 4) -> tuple[float, float]:
    while True:
        i, j = rng.integers(clearance_cells, GEO.width - clearance_cells, 2)
        c = clearance_cells
        if not occ[i - c:i + c + 1, j - c:j + c + 1].any():
            x, y = GEO.centre(int(i), int(j))
            return float(x), float(y)


class Timer:
    """Wall (perf_counter) and this thread's CPU time (thread_time) of each timed call: on the shared
    machine the difference is time spent preempted or waiting, the CPU time is the work itself."""

    def __init__(self) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self._w = self._c = 0.0

    def __enter__(self) -> Timer:
        self._w, self._c = time.perf_counter(), time.thread_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall.append((time.perf_counter() - self._w) * 1e3)
        self.cpu.append((time.thread_time() - self._c) * 1e3)

    def summary(self) -> dict:
        return {**pct(self.wall), "cpu": {k: v for k, v in pct(self.cpu).items() if k != "n"}}


def bench_replan(rng: np.random.Generator, occ: np.ndarray, n: int) -> dict:
    """Fresh plans for random start / goal pairs (a new goal, or the online map's replan on a changed map),
    and the periodic replan on an unchanged static map after the robot moved (same goal: the field is
    reused, grown if the robot left the computed region)."""
    full, field_only, whole, sub, same_goal, jump, repair = (Timer() for _ in range(7))
    cm = planning_costmap(occ, GEO, 0.22, 0.6, 0.2)
    nopath = 0
    for _ in range(n):
        s, g = free_point(rng, occ), free_point(rng, occ)
        try:
            with full:  # a changed map: inflation + pooling + the field until the robot's cell (+ 3 m)
                FieldPlanner(planning_costmap(occ, GEO, 0.22, 0.6, 0.2), g, start_xy=s)
        except NoPath:
            nopath += 1
            full.wall.pop(), full.cpu.pop()
            continue
        with field_only:  # a new goal on a static map (costmap cached)
            fp = FieldPlanner(cm, g, start_xy=s)
        with sub:
            try:
                fp.subgoal(*s, 1.5)
            except NoPath:
                nopath += 1
        with whole:  # the simulator's once-per-episode field over the whole map
            FieldPlanner(cm, g)
        # the robot drives 1 m along its path, then the periodic replan (what Guidance does every 1 s)
        path = fp.path_from(*s, 1.0)
        x, y = (float(v) for v in path[-1])
        with same_goal:
            fp.retarget(g)
            fp.extend_to(x, y)
            fp.path_from(x, y)
        # the robot is pushed 3 m off (worst case for the reuse: the wave must grow to reach it)
        ang = float(rng.uniform(-math.pi, math.pi))
        x2, y2 = x + 3.0 * math.cos(ang), y + 3.0 * math.sin(ang)
        with jump:
            fp.extend_to(x2, y2)
        # new obstacles seen near the robot (a 0.6 m box 2-5 m away: what the online map's scans add), the
        # same goal: the costmap rebuilt and the wave repaired (its goal side kept) instead of started over
        builder = CostmapBuilder(0.22, 0.6, 0.2)
        mask = occ >= 65
        online = FieldPlanner(builder.build(mask, GEO), g, start_xy=s)
        mask2 = mask.copy()
        r, a = float(rng.uniform(2.0, 5.0)), float(rng.uniform(-math.pi, math.pi))
        bi, bj = GEO.cell_of(s[0] + r * math.cos(a), s[1] + r * math.sin(a))
        mask2[max(0, bi - 3): bi + 3, max(0, bj - 3): bj + 3] = True
        with repair:  # what the runtime's online replan does: costmap rebuilt in the changed window, repair
            ok = online.repair(builder.build(mask2, GEO), *s)
        if not ok:
            repair.wall.pop(), repair.cpu.pop()
    return {"grid": f"{GEO.width} x {GEO.height} at {RES} m (40 x 40 m), planning at 0.2 m (max-pooled)",
            "replan_with_costmap": full.summary(), "replan_static_costmap": field_only.summary(),
            "replan_same_goal_robot_moved_1m": same_goal.summary(), "extend_robot_pushed_3m": jump.summary(),
            "replan_new_obstacles_near_robot_repair": repair.summary(),
            "whole_map_field": whole.summary(), "subgoal": sub.summary(), "no_path": nopath}


def cast_scan(occ: np.ndarray, x: float, y: float, yaw: float, beams: int = 720, rmax: float = 10.0) -> np.ndarray:
    """Ranges of a scan of the occupancy grid by marching every ray at half a cell (reference caster)."""
    ang = yaw - math.pi + 2 * math.pi / beams * np.arange(beams)
    t = np.arange(0.05, rmax, RES / 2)
    px = x + np.cos(ang)[:, None] * t
    py = y + np.sin(ang)[:, None] * t
    j = np.clip(((px - GEO.origin_x) / RES).astype(int), 0, GEO.width - 1)
    i = np.clip(((py - GEO.origin_y) / RES).astype(int), 0, GEO.height - 1)
    hit = occ[i, j] >= 65
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), -1)
    return np.where(first >= 0, t[np.maximum(first, 0)], np.inf).astype(np.float32)


def bench_map_update(rng: np.random.Generator, occ: np.ndarray, n: int) -> dict:
    om = OnlineMap(OnlineMapConfig(size_m=SIZE, resolution_m=RES))
    scans = [(free_point(rng, occ), float(rng.uniform(-math.pi, math.pi))) for _ in range(32)]
    ranges = [cast_scan(occ, p[0], p[1], yaw) for p, yaw in scans]
    timer = Timer()
    for k in range(n):
        (x, y), yaw = scans[k % len(scans)]
        with timer:
            om.update(x, y, yaw, ranges[k % len(scans)], -math.pi, 2 * math.pi / 720, 0.1, 10.0)
    return {"grid": f"{om.n} x {om.n} at {RES} m", "beams": 720, "update": timer.summary()}


def bench_loop(policy: OnnxPolicy, seconds: float, occ: np.ndarray, with_guidance: bool,
               rng: np.random.Generator) -> dict:
    cfg = RuntimeConfig()
    cfg.can.channel = f"bench-guid-{int(with_guidance)}"
    nodes = FakeODrives(cfg.can.channel)
    motors = DiffDriveMotors(cfg.robot, cfg.can, threaded_rx=False)
    loop = ControlLoop(policy, cfg, motors, perf_clock=time.perf_counter)
    stop = threading.Event()
    th = None
    guidance = None
    scans = []
    for _ in range(16):
        s = scan_msg(n=720)
        s.ranges = cast_scan(occ, *free_point(rng, occ), 0.0)
        scans.append(s.encode())
    lat: list[float] = []
    try:
        if with_guidance:
            cfg.guidance.online = True
            cfg.guidance.online_size_m = SIZE
            guidance = Guidance(cfg.guidance, loop.frames, clock=loop.clock)
            loop.guidance = guidance
            guidance.on_map(occupancy_message("odom", occ, GEO, 0.0), t=loop.clock())

            def run() -> None:
                while not stop.wait(1.0 / cfg.guidance.rate_hz):
                    guidance.step()

            th = threading.Thread(target=run, name="guidance")
        loop.start()
        start = free_point(rng, occ)
        loop.on_goal(goal_msg(*free_point(rng, occ)))
        if th is not None:
            th.start()
        period = 1 / 30
        t_next = time.perf_counter()
        end = t_next + seconds
        k = 0
        while time.perf_counter() < end:
            t_next += period
            loop.on_odom(odom_msg(x=start[0], y=start[1], v=0.3))
            res = loop.on_scan(scans[k % len(scans)])
            k += 1
            if k > 30:  # the first second is warm-up
                lat.append(res.latency_s * 1e3)
            while nodes.bus.recv(0) is not None:
                pass
            loop.tick()
            dt = t_next - time.perf_counter()
            if dt > 0:
                time.sleep(dt)
    finally:
        stop.set()
        if th is not None:
            th.join()
        loop.shutdown()
        motors.close()
        nodes.close()
    out = {"cycles": len(lat), "latency": pct(lat), "policy_target": loop.policy_target}
    if guidance is not None:
        st = guidance.status()
        out["guidance"] = {k: st[k] for k in ("source", "replans", "plan_ms_p99", "map_update_ms_p99")}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plans", type=int, default=200)
    ap.add_argument("--scans", type=int, default=500)
    ap.add_argument("--loop-s", type=float, default=30.0)
    ap.add_argument("--model", default=str(ROOT / "deploy" / "policy.onnx"))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    occ = indoor_map(rng)
    out: dict = {"machine": platform.processor() or platform.machine(), "python": platform.python_version()}
    out["replan"] = bench_replan(rng, occ, args.plans)
    print("replan", json.dumps(out["replan"]))
    out["map_update"] = bench_map_update(rng, occ, args.scans)
    print("map_update", json.dumps(out["map_update"]))
    if args.loop_s > 0:
        policy = OnnxPolicy(args.model)
        out["loop_without_guidance"] = bench_loop(policy, args.loop_s, occ, False, rng)
        print("loop without guidance", json.dumps(out["loop_without_guidance"]))
        out["loop_with_guidance"] = bench_loop(policy, args.loop_s, occ, True, rng)
        print("loop with guidance", json.dumps(out["loop_with_guidance"]))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

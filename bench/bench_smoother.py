#!/usr/bin/env python3
"""Cost of the velocity smoother ([smoother], runtime/control/velocity_smoother.py) per control cycle.

The real ControlLoop on a python-can virtual bus with fake ODrives (tests/helpers/loop_rig.py), the tests'
ONNX policy that drives 0.4 m/s ahead, shield off, 10 Hz in fake time. Rounds alternate smoother off / on;
each reports the median wall time of ``on_scan`` (the whole cycle on already decoded messages: binning,
inference, guard, smoother, CAN send) over ``--cycles`` cycles after 100 of warm-up.

    python bench/bench_smoother.py [--cycles 1500] [--rounds 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from bench_runtime import report  # noqa: E402
from helpers.loop_rig import goal_msg, make_rig, odom_msg, scan_msg  # noqa: E402

from hdlrm.runtime.config import RuntimeConfig  # noqa: E402

WARM_UP = 100


def one_round(smoother: bool, cycles: int) -> float:
    """Median on_scan time (us) of one rig with the smoother on or off."""
    cfg = RuntimeConfig()
    cfg.shield.enabled = False
    rig = make_rig(Path(tempfile.mkdtemp(prefix="bench-smoother-")), cfg, smoother=smoother)
    scan, odom = scan_msg(), odom_msg()
    times: list[float] = []
    try:
        rig.loop.on_goal(goal_msg(5.0, 0.0))
        for i in range(WARM_UP + cycles):
            rig.clock.t += 0.1
            rig.loop.on_odom(odom)
            t0 = time.perf_counter()
            rig.loop.on_scan(scan)
            times.append(time.perf_counter() - t0)
            if i % 50 == 0:
                rig.nodes.process()  # keep the fake ODrives' queue short
    finally:
        rig.close()
    return statistics.median(times[WARM_UP:]) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=1500)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    rounds: dict[str, list[float]] = {"off": [], "on": []}
    for _ in range(args.rounds):
        for name in ("off", "on"):
            rounds[name].append(round(one_round(name == "on", args.cycles), 1))
    med = {k: statistics.median(v) for k, v in rounds.items()}
    report({"cycles": args.cycles, "rounds_median_us": rounds, "median_us": med,
            "smoother_cost_us": round(med["on"] - med["off"], 1), "load_average": list(os.getloadavg())},
           args.json)


if __name__ == "__main__":
    main()

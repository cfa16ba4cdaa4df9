"""Time SafetyShield.select (hdlrm.runtime.control.shield) on hostile scans: the work one input can cause.

    python bench/bench_shield_hostile.py [--cycles 30] [--baseline OLD_SHIELD.py]

Every case runs ``--cycles`` cycles of one shield (the shipped 22-entry action table, default ShieldParams), the
robot driving at 0.3 m/s so that the scan moves in the odometry frame and the tracker matches every segment
each cycle. Reported per case: the median and max of the per-call wall time (ms) after the first call (which
builds the scan layout) and the tracker's candidate segments. Cases:

* ``comb N``: N beams (720 pooled into 180 sectors; 721, 2000, 5000, 8192 = inputs.scan_max_beams: not
  pooled, one sector a beam) whose ranges alternate 1.0 / 1.3 m every two sectors: as many two-sector
  segments as the scan allows, every one a candidate person. The tracker's matching is quadratic in them
  (before the MAX_TRACKED_SEGMENTS cap, 8192 beams took ~0.7 s on the first match, ~130 ms a cycle after);
* ``noise N``: uniform random ranges 0.3-3 m (every beam near, many one-beam segments);
* ``nan N``: a wall at 0.5 m with every other beam nan (the slow path that leaves invalid beams out of a
  sector's minimum);
* ``fast v0``: a measured 2.5 m/s (above the table's 0.8: a larger reach, more points);
* ``table 200``: random ranges as in ``noise 720`` with a 200-entry table (20 speeds x 10 yaw rates, 10 of them
  in-place turns: the stop check's (action, turn) pairs grow with their product).

``--baseline FILE`` times another shield.py (e.g. ``git show HEAD~3:runtime/control/shield.py > /tmp/old.py``)
on the same cases, in the same process. No assertion: the numbers are for docs/shield.md and the report.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np

ACTIONS = [(0.0, -1.2), (0.0, 1.2)] + [(v, w) for v in (0.2, 0.4, 0.6, 0.8) for w in (-1.2, -0.6, 0.0, 0.6, 1.2)]


def comb(n: int) -> np.ndarray:
    """Ranges alternating 1.0 / 1.3 m every two sectors (8 beams when 720 beams are pooled by 4)."""
    width = 8 if n == 720 else 2
    return np.where((np.arange(n) // width) % 2 == 0, 1.0, 1.3)


BIG_TABLE = [(float(v), float(w)) for v in np.round(np.linspace(0.0, 0.8, 20), 3) for w in np.linspace(-1.2, 1.2, 10)]

Case = tuple[str, Callable[[int], np.ndarray], float]


def cases() -> list[Case]:
    rng = np.random.default_rng(0)
    out: list[Case] = []
    for n in (720, 721, 2000, 5000, 8192):
        out.append((f"comb {n}", lambda k, n=n: comb(n), 0.3))
    for n in (720, 5000):
        out.append((f"noise {n}", lambda k, n=n: rng.uniform(0.3, 3.0, n), 0.3))
    nan_wall = np.full(720, np.inf)
    nan_wall[300:420] = 0.5
    nan_wall[::2] = np.nan
    out.append(("nan 720", lambda k: nan_wall, 0.3))
    out.append(("fast v0 2.5 (noise 720)", lambda k: rng.uniform(0.3, 3.0, 720), 2.5))
    out.append(("table 200 (noise 720)", lambda k: rng.uniform(0.3, 3.0, 720), 0.3))
    return out


def load(path: str | None) -> ModuleType:
    if path is None:
        from hdlrm.runtime.control import shield
        return shield
    spec = importlib.util.spec_from_file_location("baseline_shield", Path(path))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (dataclasses look their module up)
    spec.loader.exec_module(mod)
    return mod


def run(mod: ModuleType, name: str, scan: Callable[[int], np.ndarray], v0: float, cycles: int
        ) -> tuple[list[float], int]:
    table = BIG_TABLE if name.startswith("table") else ACTIONS
    sh = mod.SafetyShield(table, mod.ShieldParams())
    q = np.linspace(0.0, 1.0, len(table))
    times = []
    for k in range(cycles):
        r = scan(k)
        t0 = time.perf_counter()
        sh.select(q, r, -math.pi, 2 * math.pi / r.size, v0, 0.0, (0.03 * k, 0.0, 0.0), 0.1 * k)
        times.append(time.perf_counter() - t0)
    return times[1:], len(sh._prev_c)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=30)
    ap.add_argument("--baseline", default=None, help="another shield.py to time on the same cases")
    args = ap.parse_args()
    warnings.simplefilter("ignore")  # the baseline's nan paths warn
    mods = [("current", load(None))] + ([("baseline", load(args.baseline))] if args.baseline else [])
    print(f"{'case':28s} {'shield':9s} {'median ms':>10s} {'max ms':>9s} {'segments':>9s}")
    for name, scan, v0 in cases():
        for label, mod in mods:
            times, segs = run(mod, name, scan, v0, args.cycles)
            print(f"{name:28s} {label:9s} {1e3 * statistics.median(times):10.3f} {1e3 * max(times):9.3f} {segs:9d}")


if __name__ == "__main__":
    main()

"""Fast-simulator throughput with guidance, an earlier SimGuidance against the current one, side by side.

    OMP_NUM_THREADS=1 python bench/bench_fastsim_before_after.py [--before 5c2d737] [--steps 200] [--repeats 2]
        [--json F]

bench_fastsim.py --guidance's measurement (16 envs, structured / semi / dynamic, their own pedestrians, the
shipped policy driving, env steps per CPU-second without the policy's inference) for none / map / online with
the current code and map / online with ``sim_bridge/fast/guidance.py`` as of git revision ``--before``,
alternated in one process so both see the same machine load; best of the repeats per configuration.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_fastsim  # noqa: E402

import hdlrm.sim_bridge.fast.guidance as current  # noqa: E402


def load_revision(rev: str) -> Any:
    src = subprocess.run(["git", "show", f"{rev}:sim_bridge/fast/guidance.py"], check=True, capture_output=True,
                         text=True, cwd=Path(__file__).resolve().parents[1]).stdout
    path = Path(tempfile.mkdtemp()) / "guidance_before.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("guidance_before", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["guidance_before"] = mod
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", default="5c2d737", help="git revision of the earlier SimGuidance")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--json")
    a = p.parse_args()
    before = load_revision(a.before)
    new_cls = current.SimGuidance
    configs = [("none", new_cls, "none"), ("map", new_cls, "map"), ("online", new_cls, "online"),
               ("map (before)", before.SimGuidance, "map"), ("online (before)", before.SimGuidance, "online")]
    best: dict[str, dict[str, Any]] = {}
    for rep in range(a.repeats):
        for name, cls, mode in configs:
            current.SimGuidance = cls  # bench_guidance imports it from this module
            try:
                r = bench_fastsim.bench_guidance(16, a.steps, ["structured", "semi", "dynamic"], mode,
                                                 "deploy/policy.onnx", -1)
            finally:
                current.SimGuidance = new_cls
            r["loadavg"] = os.getloadavg()[0]
            if name not in best or r["steps_per_cpu_s"] > best[name]["steps_per_cpu_s"]:
                best[name] = r
            print(rep, name, round(r["steps_per_cpu_s"]), "load", round(r["loadavg"], 1), flush=True)
    for k, r in best.items():
        print(f"{k:<16} {r['steps_per_cpu_s']:7,.0f} env steps/CPU-s  sim {r['sim_cpu_ms_per_vec_step']:.2f} ms + "
              f"guidance {r['guidance_cpu_ms_per_vec_step']:.2f} ms per vector step  load {r['loadavg']:.1f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "best": best, "loadavg_end": os.getloadavg()}, f, indent=1)


if __name__ == "__main__":
    main()

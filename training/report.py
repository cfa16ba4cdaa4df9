"""Render ``hdlrm-eval --json`` files as markdown tables in the layout of the paper's Table 2.

    python -m hdlrm.training.report "HDLRM (LiDAR)=runs/x/eval.json" "DWA=dwa.json" [--types structured,semi,dynamic]
    python -m hdlrm.training.report --seeds "HDLRM=runs/s0/eval.json+runs/s1/eval.json+runs/s2/eval.json"

One block of rows per method: each env type, then the average over the listed types (the paper's
"Average" row), with SR %, path efficiency, CR % (frames with contact or clearance < 0.1 m), energy J,
plus episode collision %, timeout % and SPL. ``--seeds`` takes several files per label joined by '+'
(one per training seed) and prints one row per label: mean +- std (over seeds) of each metric's average.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

NAMES = {"structured": "Structured indoor", "semi": "Semi-structured", "dynamic": "Dynamic open area",
         "corridor": "Corridor", "hall": "Hall", "maze": "Maze"}  # fmt: skip
#: Table columns: (header, JSON field, scale, format). Both tables print these, in this order.
COLUMNS = (("SR (%)", "success_rate", 100, ".1f"), ("PE", "path_efficiency", 1, ".2f"),
           ("CR frames (%)", "collision_rate_frames", 100, ".2f"), ("EC (J)", "energy_j", 1, ".1f"),
           ("Collisions (% ep.)", "collision_rate_episodes", 100, ".1f"), ("Timeouts (%)", "timeout_rate", 100, ".1f"),
           ("SPL", "spl", 1, ".2f"))  # fmt: skip
KEYS = tuple(c[1] for c in COLUMNS)


def load(path: str | Path) -> dict[str, dict[str, Any]]:
    rows = json.loads(Path(path).read_text())
    return {r["env_type"]: r for r in rows}


def average(rows: dict[str, dict[str, Any]], types: list[str]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for k in KEYS:
        vals = [rows[t][k] for t in types if t in rows and rows[t][k] is not None]
        out[k] = float(np.mean(vals)) if vals else None
    return out


def _fmt(x: float | None, scale: float, fmt: str) -> str:
    return "-" if x is None else format(x * scale, fmt)


def table(methods: list[tuple[str, dict[str, dict[str, Any]]]], types: list[str]) -> str:
    head = "| Method | Environment | " + " | ".join(c[0] for c in COLUMNS) + " |"
    lines = [head, "|---|---|" + "---:|" * len(COLUMNS)]
    for label, rows in methods:
        blocks = [(NAMES.get(t, t), rows[t]) for t in types if t in rows] + [("**Average**", average(rows, types))]
        for env, r in blocks:
            n = f" (n={r['episodes']})" if "episodes" in r else ""
            cells = " | ".join(_fmt(r[key], scale, fmt) for _, key, scale, fmt in COLUMNS)
            lines.append(f"| {label} | {env}{n} | {cells} |")
    return "\n".join(lines)


def seeds_table(methods: list[tuple[str, list[dict[str, dict[str, Any]]]]], types: list[str]) -> str:
    """One row per label: mean +- sample std over its runs of each metric's average over ``types``."""
    cols = COLUMNS[:-1]  # SPL left out: the seed table is about SR and safety
    lines = ["| Method | runs | " + " | ".join(c[0] for c in cols) + " |", "|---|---:|" + "---:|" * len(cols)]
    for label, runs in methods:
        avgs = [average(r, types) for r in runs]
        cells = []
        for _, key, scale, fmt in cols:
            vals = np.array([a[key] for a in avgs if a[key] is not None], dtype=np.float64) * scale
            if vals.size == 0:
                cells.append("-")
            elif vals.size == 1:
                cells.append(format(vals[0], fmt))
            else:
                cells.append(f"{vals.mean():{fmt}} ± {vals.std(ddof=1):{fmt}}")
        lines.append(f"| {label} | {len(runs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Table-2 markdown from hdlrm-eval JSON files.")
    ap.add_argument("methods", nargs="+", metavar="LABEL=FILE.json")
    ap.add_argument("--types", default="structured,semi,dynamic", help="env types (comma list) averaged")
    ap.add_argument("--seeds", action="store_true", help="LABEL=A.json+B.json+...: mean +- std row per label")
    args = ap.parse_args(argv)
    methods = []
    for m in args.methods:
        if "=" not in m:
            print(f"report: '{m}' must look like LABEL=FILE.json", file=sys.stderr)
            return 2
        label, paths = m.rsplit("=", 1)
        try:
            runs = [load(p) for p in (paths.split("+") if args.seeds else [paths])]
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"report: cannot read {paths}: {e}", file=sys.stderr)
            return 2
        methods.append((label, runs))
    types = args.types.split(",")
    if args.seeds:
        print(seeds_table(methods, types))
    else:
        print(table([(label, runs[0]) for label, runs in methods], types))
    return 0


if __name__ == "__main__":
    sys.exit(main())

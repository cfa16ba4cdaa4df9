"""Markdown tables for docs/results.md from committed hdlrm-eval JSON summaries (no simulation is run).

    python tools/results_tables.py table2 docs/results-data/shield/fresh docs/results-data/shield/fresh2
    python tools/results_tables.py grid docs/results-data/crowd-grid
    python tools/results_tables.py crowdnav docs/results-data/crowd-grid

``table2``: Table 2 worlds (and the corridor, hall and maze) with and without the shield, one or more disjoint
held-out sets of the same size (files on_T.json, off_T.json, dwa_T.json in each folder); the rates are the
mean over the sets (each set has the same episode count, so this is the pooled success rate; for frame CR,
PE, energy and time it weights each set alike, not each frame or success).
``grid``: the crowd grid (files METHOD_MODEL_nN_aA.json, as runs/s15/rungrid.sh writes them).
``crowdnav``: the grid's 5-people invisible-robot rows, in the layout of the CrowdNav comparison.
``twin``: the shipped policy against another (its standard-DQN twin) on the same sets: folders of the shipped
policy's sets, then the other's, in the same order (on_T / off_T in each; DWA's dwa_T from the shipped ones).

    python tools/results_tables.py twin docs/results-data/shield/fresh docs/results-data/shield/fresh2 \\
        docs/results-data/shield/twin/set1 docs/results-data/shield/twin/set2
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

TYPES = ["structured", "semi", "dynamic", "corridor", "hall", "maze"]
#: file prefix -> row label. "twin": dqn_crowd_path.toml, the shipped config without HDLRM's additions (seed 2, as
#: shipped); "older task": dqn_crowd.toml, the same without the path-distance input (seed 0)
GRID_METHODS = [("hdlrm_shield", "HDLRM + shield"), ("hdlrm", "HDLRM (no shield)"),
                ("dqnpathshield", "standard DQN twin + shield"), ("dqnpath", "standard DQN twin (no shield)"),
                ("dqnshield", "standard DQN, older task + shield"), ("dqn", "standard DQN, older task (no shield)"),
                ("dwa", "DWA + map"), ("apf", "APF + map")]


def summary(path: Path) -> dict[str, Any]:
    """The one env type's summary record of an ``hdlrm-eval --json`` file."""
    rows = json.loads(path.read_text())
    if len(rows) != 1:
        raise SystemExit(f"results_tables: {path} holds {len(rows)} env types, need one")
    row: dict[str, Any] = rows[0]
    return row


def pct(x: float | None, nd: int = 1) -> str:
    return "-" if x is None else f"{100 * x:.{nd}f}"


def num(x: float | None, nd: int = 2) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def mean(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return sum(vals) / len(vals) if vals else None


def table2(dirs: list[Path]) -> str:
    head = ("| env type | method | SR % | PE | CR frames % | energy (J) | collisions % ep. | timeouts % | "
            "time to goal (s) |\n|---|---|---:|---:|---:|---:|---:|---:|---:|")
    lines = [head]
    for t in TYPES:
        for prefix, label in (("off", "HDLRM (no shield)"), ("on", "HDLRM + shield"), ("dwa", "DWA + map")):
            rows = [summary(d / f"{prefix}_{t}.json") for d in dirs]
            episodes = {r["episodes"] for r in rows}
            if len(episodes) != 1:
                raise SystemExit(f"results_tables: {prefix}_{t}: sets of different sizes {sorted(episodes)}")
            lines.append(f"| {t} | {label} | {pct(mean(rows, 'success_rate'))} | {num(mean(rows, 'path_efficiency'))} "
                         f"| {pct(mean(rows, 'collision_rate_frames'), 3)} | {num(mean(rows, 'energy_j'), 1)} "
                         f"| {pct(mean(rows, 'collision_rate_episodes'))} | {pct(mean(rows, 'timeout_rate'))} "
                         f"| {num(mean(rows, 'time_to_goal_s'), 1)} |")
    return "\n".join(lines)


def twin(shipped: list[Path], other: list[Path]) -> str:
    """Per type and held-out set: two policies' SR without and behind the shield (change), frame CR behind it
    against DWA + map's, collision episodes without it, and how many of issue 12's type targets each meets."""
    head = ("| env type | set | shipped: SR off -> on (change) | twin: SR off -> on (change) | frame CR on, shipped / "
            "twin / DWA + map % | collision ep. off, shipped / twin % |\n|---|---|---|---|---|---|")
    lines, met = [head], {"shipped": 0, "twin": 0}
    for t in TYPES:
        for k, (a_dir, b_dir) in enumerate(zip(shipped, other, strict=True)):
            cells = []
            crs = []
            colls = []
            dwa = summary(a_dir / f"dwa_{t}.json")
            for name, d in (("shipped", a_dir), ("twin", b_dir)):
                on, off = summary(d / f"on_{t}.json"), summary(d / f"off_{t}.json")
                change = 100 * (on["success_rate"] - off["success_rate"])
                met[name] += (change >= -1.0 - 1e-9) + (on["collision_rate_frames"] <= dwa["collision_rate_frames"])
                cells.append(f"{pct(off['success_rate'])} -> {pct(on['success_rate'])} ({change:+.1f})")
                crs.append(pct(on["collision_rate_frames"], 3))
                colls.append(pct(off["collision_rate_episodes"]))
            lines.append(f"| {t} | {k + 1} | {cells[0]} | {cells[1]} | {crs[0]} / {crs[1]} / "
                         f"{pct(dwa['collision_rate_frames'], 3)} | {colls[0]} / {colls[1]} |")
    n = 12 * len(shipped)
    lines.append(f"| type targets met | | {met['shipped']} of {n} | {met['twin']} of {n} | | |")
    return "\n".join(lines)


def grid_rows(folder: Path) -> dict[tuple[str, str, int, float], dict[str, Any]]:
    out = {}
    for f in sorted(folder.glob("*.json")):
        stem = f.stem
        for method, _ in GRID_METHODS:
            if stem.startswith(method + "_") and stem[len(method) + 1:].split("_")[0] in ("rvo", "sf"):
                model, n, a = stem[len(method) + 1:].split("_")
                out[(method, model, int(n[1:]), float(a[1:]))] = summary(f)
    return out


def grid(folder: Path) -> str:
    rows = grid_rows(folder)
    head = ("| people | awareness | motion | method | episodes | SR % | collisions % ep. | timeouts % | CR frames % "
            "| time to goal (s) | PE |\n|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|")
    lines = [head]
    keys = sorted({(m, n, a) for _, m, n, a in rows}, key=lambda k: (k[0] != "rvo", k[1], k[2]))
    for model, n, a in keys:
        for method, label in GRID_METHODS:
            r = rows.get((method, model, n, a))
            if r is None:
                continue
            lines.append(f"| {n} | {a:g} | {'RVO' if model == 'rvo' else 'social force'} | {label} | {r['episodes']} "
                         f"| {pct(r['success_rate'])} | {pct(r['collision_rate_episodes'])} | {pct(r['timeout_rate'])} "
                         f"| {pct(r['collision_rate_frames'], 2)} | {num(r['time_to_goal_s'], 1)} "
                         f"| {num(r['path_efficiency'])} |")
    return "\n".join(lines)


def crowdnav(folder: Path) -> str:
    rows = grid_rows(folder)
    lines = []
    for method, label in GRID_METHODS:
        r = rows.get((method, "rvo", 5, 0.0))
        if r is None:
            continue
        lines.append(f"| {label} (ours) | this repo, fast simulator; unicycle 0.2 m, 0.8 m/s; 720-beam LiDAR; "
                     f"map sub-goals | {num(r['success_rate'])} "
                     f"| {num(r['collision_rate_episodes'])} | {num(r['time_to_goal_s'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("table", choices=["table2", "grid", "crowdnav", "twin"])
    ap.add_argument("folders", nargs="+", type=Path)
    a = ap.parse_args(argv)
    if a.table == "table2":
        print(table2(a.folders))
    elif a.table == "twin":
        if len(a.folders) % 2:
            raise SystemExit("results_tables: twin takes the shipped policy's set folders, then the twin's, as many")
        half = len(a.folders) // 2
        print(twin(a.folders[:half], a.folders[half:]))
    elif a.table == "grid":
        print(grid(a.folders[0]))
    else:
        print(crowdnav(a.folders[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

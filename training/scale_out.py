"""Seeds and sweeps: ``hdlrm-train --seeds 0-4 [--sweep sweep.toml] [--ray [ADDRESS]]``.

Each (sweep point, seed) is one ordinary training run in its own directory ``OUT/<point>/s<seed>``, run as a
Ray task with ``torch_threads`` CPUs (or one after another in this process without ``--ray``). When all are
done, ``OUT/seeds.json`` and ``OUT/seeds.md`` hold the table: best validation SR per seed and the mean ± std
per sweep point. A sweep file is a TOML table of config keys to lists of values; the runs are their
Cartesian product::

    [grid]
    lr = [1e-4, 5e-4]
    eta = [0.0, 1e-3]
"""

from __future__ import annotations

import itertools
import json
import math
import signal
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hdlrm.runtime.contract import config_loader
from hdlrm.runtime.contract.errors import ConfigError

#: seeds lie in [0, MAX_SEEDS)
MAX_SEEDS = 1_000_000


def parse_seeds(text: str) -> list[int]:
    """``"0-4"``, ``"0,2,5"`` or ``"1-3,7"`` -> sorted unique seeds, each in [0, MAX_SEEDS)."""
    seeds: set[int] = set()
    in_range = True
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                if lo < 0 or hi >= MAX_SEEDS:  # before the range is built (0-99999999 ate the memory)
                    in_range = False
                    break
                seeds.update(range(lo, hi + 1))
            elif part:
                seeds.add(int(part))
    except ValueError:
        raise ConfigError(f"--seeds: expected e.g. 0-4 or 0,2,5, got {text!r}") from None
    if not in_range or not seeds or min(seeds) < 0 or max(seeds) >= MAX_SEEDS:
        raise ConfigError(f"--seeds: seeds must lie in [0, {MAX_SEEDS}), got {text!r}")
    return sorted(seeds)


def load_sweep(path: str | Path | None) -> list[dict[str, Any]]:
    """Sweep points (config overrides); one empty point without a sweep file."""
    if path is None:
        return [{}]
    data = config_loader.read_toml(path)  # the shared reader: one-line errors naming the file
    grid = data.get("grid")
    if not isinstance(grid, dict) or not grid or set(data) - {"grid"}:
        raise ConfigError(f"sweep {path}: expected one [grid] table of KEY = [values, ...]")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ConfigError(f"sweep {path}: grid.{k} must be a non-empty list")
    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(grid[k] for k in keys))]


def point_name(point: dict[str, Any]) -> str:
    return ",".join(f"{k}={v}" for k, v in point.items()) or "base"


@dataclass(frozen=True)
class RunSpec:
    """One training run, all picklable (it crosses to a Ray worker)."""

    config: str
    out: str
    seed: int
    overrides: dict[str, Any] = field(default_factory=dict)
    tensorboard: bool = True


def run_one(spec: RunSpec, stop: threading.Event | None = None) -> dict[str, Any]:
    """Train one run in this process; its summary row. ``stop`` (set by a signal handler) ends it with a
    checkpoint, as a single run's SIGINT does."""
    from hdlrm.training.config import HDLRMConfig
    from hdlrm.training.trainer import Trainer, git_commit

    cfg = HDLRMConfig.from_toml(spec.config, {**spec.overrides, "seed": spec.seed})
    prov = {"command": f"hdlrm-train --config {spec.config} --seed {spec.seed} (sweep point {spec.overrides})",
            "config_file": spec.config, "git_commit": git_commit()}
    trainer = Trainer(cfg, spec.out, provenance=prov, tensorboard=spec.tensorboard, progress=False)
    if stop is not None:
        trainer.stop = stop
    st = trainer.train()
    return {"out": spec.out, "seed": spec.seed, "point": point_name(spec.overrides), "env_steps": st.step,
            "wall_s": round(st.wall_s, 1), "best_val_sr": st.best_sr, "interrupted": trainer.interrupted}


def plan(config: str, out: str | Path, seeds: Sequence[int], sweep: str | Path | None,
         tensorboard: bool = True) -> list[RunSpec]:
    points = load_sweep(sweep)
    multi = len(points) > 1
    return [RunSpec(config, str(Path(out) / (point_name(p) if multi else "") / f"s{s}"), s, p, tensorboard)
            for p in points for s in seeds]


def _run_here(specs: Sequence[RunSpec]) -> list[dict[str, Any]]:
    """The runs one after another in this process; SIGINT/SIGTERM stop the current one with a checkpoint
    and skip the rest (it was a KeyboardInterrupt traceback mid-step)."""
    stop = threading.Event()
    rows: list[dict[str, Any]] = []
    in_main = threading.current_thread() is threading.main_thread()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
    try:
        for spec in specs:
            if stop.is_set():
                break
            rows.append(run_one(spec, stop))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return rows


def run_all(specs: Sequence[RunSpec], ray_address: str | None = None,
            cpus_per_run: float = 1.0) -> list[dict[str, Any]]:
    """Every run, as Ray tasks when ``ray_address`` is given ("local", "auto" or HOST:PORT)."""
    if ray_address is None:
        return _run_here(specs)
    from hdlrm.sim_bridge.evaluation.distributed import init_ray

    ray = init_ray(None if ray_address == "local" else ray_address)
    task = ray.remote(num_cpus=cpus_per_run)(run_one)
    return list(ray.get([task.remote(s) for s in specs]))


def seed_table(rows: Sequence[dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    """Markdown table and JSON document: per run, and mean ± std of best validation SR per sweep point."""
    by_point: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_point.setdefault(r["point"], []).append(r)
    lines = ["| sweep point | seeds | best validation SR per seed | mean ± std | wall (s) |", "|---|---|---|---:|---:|"]
    summary = {}
    for point, rs in by_point.items():
        srs = [r["best_val_sr"] for r in sorted(rs, key=lambda r: r["seed"])]
        mean = sum(srs) / len(srs)
        std = math.sqrt(sum((x - mean) ** 2 for x in srs) / (len(srs) - 1)) if len(srs) > 1 else 0.0
        summary[point] = {"seeds": [r["seed"] for r in rs], "best_val_sr": srs, "mean": mean, "std": std}
        lines.append(f"| {point} | {', '.join(str(r['seed']) for r in rs)} | "
                     f"{', '.join(f'{x:.3f}' for x in srs)} | {mean:.3f} ± {std:.3f} | "
                     f"{sum(r['wall_s'] for r in rs):.0f} |")
    return "\n".join(lines) + "\n", {"runs": list(rows), "points": summary}


def write_table(out: str | Path, rows: Sequence[dict[str, Any]]) -> str:
    md, doc = seed_table(rows)
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "seeds.md").write_text(md)
    (Path(out) / "seeds.json").write_text(json.dumps(doc, indent=2) + "\n")
    return md

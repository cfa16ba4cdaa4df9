"""The paper's metrics, computed the same way for every policy and every backend. See docs/metrics.md.

Every backend (fast simulator, pybullet, the runtime loop) produces one :class:`EpisodeRecord` per
episode; :func:`summarise` turns a list of them into the JSON record ``hdlrm-eval --json`` writes.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

#: Field names of the JSON record, in order (the issue's contract).
JSON_FIELDS = ("policy", "env_type", "seed", "episodes", "success_rate", "collision_rate_episodes",
               "collision_rate_frames", "timeout_rate", "path_efficiency", "spl", "energy_j", "time_to_goal_s",
               "success_rate_ci95")


@dataclass
class EpisodeRecord:
    """One finished episode. Every backend fills every field.

    success: goal within tolerance, no collision, before the time limit. collision: the robot disc
    overlapped an obstacle or pedestrian (the episode ended there). timeout: time limit reached.
    path_length: metres travelled by the robot centre. shortest_path_length: shortest feasible path from
    start to the goal-tolerance circle (grid search on the map inflated by the robot radius, string-pulled).
    energy_j: electrical energy from the motor power model (hdlrm.sim_bridge.task.energy). time_s: episode
    duration. frames: control steps; contact_frames: steps whose clearance was < 0.1 m (incl. the
    collision step). min_ped_distance: smallest robot-to-pedestrian surface distance (m; inf without
    pedestrians). env_type: name; seed: the scenario seed.
    """

    env_type: str
    seed: int
    success: bool
    collision: bool
    timeout: bool
    path_length: float
    shortest_path_length: float
    energy_j: float
    time_s: float
    frames: int
    contact_frames: int
    min_ped_distance: float

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> EpisodeRecord:
        """From a dict (e.g. :meth:`to_dict` output read back from JSON); extra keys are ignored."""
        if isinstance(d, EpisodeRecord):  # a subclass (the pybullet EpisodeResult) loses its extras
            return d if type(d) is cls else cls.from_attrs(d)
        kw = {}
        for f in fields(cls):
            if f.name not in d:
                raise ValueError(f"episode record lacks field '{f.name}'")
            kw[f.name] = d[f.name]
        r = cls(**kw)
        r.success, r.collision, r.timeout = bool(r.success), bool(r.collision), bool(r.timeout)
        r.frames, r.contact_frames, r.seed = int(r.frames), int(r.contact_frames), int(r.seed)
        if r.min_ped_distance is None:  # to_dict's JSON form of inf (no pedestrians)
            r.min_ped_distance = math.inf
        for k in ("path_length", "shortest_path_length", "energy_j", "time_s", "min_ped_distance"):
            setattr(r, k, float(getattr(r, k)))
        return r

    @classmethod
    def from_attrs(cls, obj: Any, **override: Any) -> EpisodeRecord:
        """From any object carrying these fields as attributes (e.g. the pybullet bridge's EpisodeResult),
        with the same conversions as :meth:`from_mapping`; ``override`` sets fields the object lacks."""
        d = {f.name: getattr(obj, f.name) for f in fields(cls) if hasattr(obj, f.name)}
        return cls.from_mapping({**d, **override})

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if not math.isfinite(d["min_ped_distance"]):
            d["min_ped_distance"] = None
        return d


def path_efficiency(shortest: float, travelled: float) -> float:
    """l / max(p, l): 1 for the shortest path, smaller for detours (never above 1)."""
    return shortest / max(travelled, shortest, 1e-9)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (sound at 0 % and 100 %, unlike the normal approximation)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def _mean_or_none(x: Iterable[float]) -> float | None:
    a = np.asarray(list(x), dtype=np.float64)
    return float(a.mean()) if a.size else None


def summarise(records: list[EpisodeRecord], policy: str, env_type: str, seed: int) -> dict[str, Any]:
    """The JSON record for one (policy, env type). Rates are fractions in [0, 1].

    path_efficiency, energy_j and time_to_goal_s average over successful episodes (null when there
    are none); spl averages S_i * l_i / max(p_i, l_i) over all episodes; collision_rate_frames pools the
    frames of all episodes.
    """
    n = len(records)
    succ = [r for r in records if r.success]
    frames = sum(r.frames for r in records)
    out: dict[str, Any] = {
        "policy": policy,
        "env_type": env_type,
        "seed": int(seed),
        "episodes": n,
        "success_rate": len(succ) / n if n else 0.0,
        "collision_rate_episodes": sum(r.collision for r in records) / n if n else 0.0,
        "collision_rate_frames": sum(r.contact_frames for r in records) / frames if frames else 0.0,
        "timeout_rate": sum(r.timeout for r in records) / n if n else 0.0,
        "path_efficiency": _mean_or_none(path_efficiency(r.shortest_path_length, r.path_length) for r in succ),
        "spl": float(np.mean([r.success * path_efficiency(r.shortest_path_length, r.path_length)
                              for r in records])) if n else 0.0,
        "energy_j": _mean_or_none(r.energy_j for r in succ),
        "time_to_goal_s": _mean_or_none(r.time_s for r in succ),
        "success_rate_ci95": list(wilson_interval(len(succ), n)),
    }
    assert tuple(out) == JSON_FIELDS
    return out


def min_ped_distance(records: list[EpisodeRecord]) -> float | None:
    """Mean over episodes with pedestrians of the per-episode minimum robot-pedestrian distance."""
    return _mean_or_none(r.min_ped_distance for r in records if math.isfinite(r.min_ped_distance))


def format_table(rows: list[dict[str, Any]], extra: Mapping[str, Mapping[str, float | None]] | None = None) -> str:
    """A Table-2 style text table: SR %, PE, CR (frames) %, EC J, collisions %, timeouts %, SPL."""

    def f(x: float | None, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    # the policy and env columns widen to their longest entry: a label carries its overrides ("policy+shield
    # n=20 aw=0.5") and crowd env names are 15 characters, and truncating either made rows indistinguishable
    pw = max([14, *(len(str(r["policy"])) for r in rows)])
    ew = max([11, *(len(str(r["env_type"])) for r in rows)])
    head = (f"{'policy':<{pw}} {'env':<{ew}} {'eps':>5} {'SR%':>6} {'PE':>5} {'CR%':>6} {'EC(J)':>7} "
            f"{'coll%':>6} {'tout%':>6} {'SPL':>5} {'T(s)':>6}")
    if extra:
        head += f" {'minPed':>6}"
    lines = [head, "-" * len(head)]
    for r in rows:
        line = (f"{r['policy']:<{pw}} {r['env_type']:<{ew}} {r['episodes']:>5} {100 * r['success_rate']:>6.1f} "
                f"{f(r['path_efficiency'], '.3f'):>5} {100 * r['collision_rate_frames']:>6.2f} "
                f"{f(r['energy_j'], '.1f'):>7} {100 * r['collision_rate_episodes']:>6.1f} "
                f"{100 * r['timeout_rate']:>6.1f} {r['spl']:>5.3f} {f(r['time_to_goal_s'], '.1f'):>6}")
        if extra:
            line += f" {f(extra.get(r['env_type'], {}).get('min_ped_distance'), '.2f'):>6}"
        lines.append(line)
    return "\n".join(lines)

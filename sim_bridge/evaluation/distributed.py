"""``hdlrm-eval --ray [auto|ADDRESS]``: evaluation units as Ray tasks, merged into the single-process result.

The unit of work is one (policy, env type, evaluation seed) run of the fast simulator -- exactly what one
process does for that env type -- returned as per-episode records. The merge sorts them by scenario seed and
summarises, so the aggregate is the one a single process prints for the same seeds, bit for bit
(tests/sim/test_distributed_eval.py checks it on a local 2-CPU Ray).

Why not finer shards: the fast simulator draws LiDAR noise from one stream per batch of robots, so an
episode's outcome depends on which episodes share its batch; splitting one env type's episodes over
workers would give different (equally valid, but not identical) numbers. Types, seeds and policies are
independent, which is where a sweep spends its time anyway (docs/scale-out.md).
"""

from __future__ import annotations

import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from hdlrm.runtime.contract.errors import SimError
from hdlrm.sim_bridge.task.metrics import EpisodeRecord

#: How long a HOST:PORT cluster address may take to accept a TCP connection before ray.init is tried.
CONNECT_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class EvalUnit:
    """One (policy, env type, seed) run: everything a worker needs, all picklable."""

    policy: str
    env_type: str
    episodes: int
    seed: int
    n_envs: int = 16
    guidance: str = "none"
    lookahead_m: float | None = None
    shield: bool = False
    humans: int | None = None
    awareness: float | None = None
    ped_model: str | None = None


def run_unit(unit: EvalUnit) -> list[dict[str, Any]]:
    """Run one unit in this process; per-episode records as dicts (sorted by scenario seed)."""
    from hdlrm.sim_bridge.evaluation import cli
    from hdlrm.sim_bridge.fast.guidance import SimGuidanceConfig

    policy = cli.make_eval_policy(unit.policy, unit.env_type, unit.shield)
    world = cli.world_overrides(unit.env_type, unit.humans, unit.awareness, unit.ped_model)
    gcfg = SimGuidanceConfig() if unit.lookahead_m is None else SimGuidanceConfig(lookahead_m=unit.lookahead_m)
    recs, _ = cli.run_fast(policy, unit.env_type, unit.episodes, unit.seed, unit.n_envs, guidance=unit.guidance,
                           guidance_cfg=gcfg, world_config=world)
    return [r.to_dict() for r in recs]


def init_ray(address: str | None, num_cpus: int | None = None) -> Any:
    """Connect to a cluster (``auto`` or ``HOST:PORT``) or start a local one (None) on loopback only."""
    try:
        import ray
    except ModuleNotFoundError:
        raise ModuleNotFoundError("No module named 'ray'", name="ray") from None
    if not ray.is_initialized():
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if address in (None, "", "local"):
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                     _node_ip_address="127.0.0.1", configure_logging=False)
        else:
            check_reachable(address)
            try:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
            except ConnectionError as e:  # "auto" with no cluster running
                raise SimError(f"no Ray cluster at '{address}': {str(e).splitlines()[0]}") from None
    return ray


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Raise SimError unless ``HOST:PORT`` (or ``ray://HOST:PORT``) accepts a TCP connection within
    ``timeout_s``: ray.init retries an address nobody listens on for minutes, so a mistyped cluster
    address looked like a hang. Other forms ("auto") are left to Ray."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise SimError(f"no Ray cluster answers at {address}: {e.strerror or e}") from None


def run_units(units: Sequence[EvalUnit], address: str | None = None, cpus_per_unit: float = 1.0,
              num_cpus: int | None = None) -> list[list[EpisodeRecord]]:
    """Every unit as a Ray task; results in the order of ``units``."""
    ray = init_ray(address, num_cpus)
    task = ray.remote(num_cpus=cpus_per_unit)(run_unit)
    refs = [task.remote(u) for u in units]
    return [[EpisodeRecord.from_mapping(d) for d in ray.get(r)] for r in refs]


def merge(records: Sequence[Sequence[EpisodeRecord]]) -> list[EpisodeRecord]:
    """Shards of one env type -> its records in scenario-seed order (duplicates are an error)."""
    out = sorted((r for shard in records for r in shard), key=lambda r: r.seed)
    seeds = [r.seed for r in out]
    if len(set(seeds)) != len(seeds):
        raise ValueError("the same scenario seed appears in two shards")
    return out

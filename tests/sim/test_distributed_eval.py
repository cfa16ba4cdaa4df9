"""hdlrm-eval --ray on a local 2-CPU Ray gives exactly the single-process numbers and per-episode records."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("ray")

from hdlrm.sim_bridge.evaluation import distributed  # noqa: E402
from hdlrm.sim_bridge.evaluation.cli import main as eval_main  # noqa: E402
from hdlrm.sim_bridge.task.metrics import EpisodeRecord  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray = distributed.init_ray(None, num_cpus=2)
    yield ray
    ray.shutdown()


def test_ray_eval_equals_single_process(tmp_path, local_ray):
    args = ["--policy", "greedy", "--env-type", "all", "--episodes", "6", "--seed", "3", "--n-envs", "3",
            "--no-progress"]
    single, sharded = tmp_path / "single.json", tmp_path / "ray.json"
    assert eval_main([*args, "--json", str(single)]) == 0
    assert eval_main([*args, "--json", str(sharded), "--ray"]) == 0
    a, b = json.loads(single.read_text()), json.loads(sharded.read_text())
    assert a == b  # every aggregate and every per-episode record
    assert len(a) >= 6 and all(len(row["records"]) == 6 for row in a)


def test_merge_orders_by_seed_and_rejects_overlap():
    def rec(seed: int) -> EpisodeRecord:
        return EpisodeRecord("semi", seed, True, False, False, 1.0, 1.0, 1.0, 1.0, 10, 0, float("inf"))

    merged = distributed.merge([[rec(5), rec(3)], [rec(4)]])
    assert [r.seed for r in merged] == [3, 4, 5]
    with pytest.raises(ValueError, match="two shards"):
        distributed.merge([[rec(3)], [rec(3)]])

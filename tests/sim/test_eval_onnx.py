"""hdlrm-eval with a real ONNX policy (built with onnx.helper): the model's own specs and actions are used."""

from __future__ import annotations

import json

import numpy as np
from helpers.onnx_policy import action_index, default_metadata, write_policy

from hdlrm.runtime.contract.model_meta import ScanSpec
from hdlrm.runtime.policies.onnx_q import OnnxPolicy
from hdlrm.sim_bridge.evaluation.cli import main as eval_main
from hdlrm.sim_bridge.evaluation.cli import run_fast


def test_onnx_policy_drives_its_action(tmp_path):
    meta = default_metadata(scan=ScanSpec(beams=90, history=2))
    path = tmp_path / "p.onnx"
    write_policy(path, meta, arch="fixed", prefer=action_index(meta, 0.4, 0.0))
    pol = OnnxPolicy(path)
    recs, _ = run_fast(pol, "corridor", 3, seed=0, n_envs=3)
    assert len(recs) == 3
    # always (0.4, 0): the robot never turns, so it travels ~0.4 m/s x time
    for r in recs:
        assert abs(r.path_length - 0.4 * r.time_s) < 0.3


def test_eval_cli_with_onnx_and_plot(tmp_path, capsys):
    meta = default_metadata()
    path = tmp_path / "p.onnx"
    write_policy(path, meta, arch="mlp", seed=1)
    out, png = tmp_path / "r.json", tmp_path / "t.png"
    rc = eval_main(["--policy", str(path), "--env-type", "maze", "--episodes", "3", "--json", str(out),
                    "--plot", str(png), "--no-progress", "--n-envs", "3"])
    assert rc == 0
    rows = json.loads(out.read_text())
    assert rows[0]["policy"] == "p" and rows[0]["episodes"] == 3
    assert png.stat().st_size > 10_000
    assert "trajectories written" in capsys.readouterr().out


def test_traces_end_with_the_outcome_their_episode_records(tmp_path):
    """The trajectory plot marks how each traced episode ended; the trace's outcome must be its record's, also
    for envs that start later episodes (3 traces from 2 envs) and in a crowd where some episodes collide."""
    from hdlrm.runtime.policies.base import load_policy
    from hdlrm.sim_bridge.evaluation.cli import world_overrides
    from hdlrm.sim_bridge.worlds import default_config

    dwa = load_policy("dwa", robot=default_config("circle_crossing").robot)
    recs, traces = run_fast(dwa, "circle_crossing", 4, seed=0, n_envs=2, trace_seeds=range(3),
                            world_config=world_overrides("circle_crossing", humans=10))
    by_seed = {r.seed: r for r in recs}
    assert len(traces) == 3
    outcomes = set()
    for s, tr in traces.items():
        r = by_seed[s]
        want = "goal" if r.success else "collision" if r.collision else "timeout"
        assert tr["outcome"] == want, s
        assert len(tr["xy"]) == r.frames + 1  # start pose + one per control step
        outcomes.add(want)
    assert "collision" in outcomes  # DWA into an invisible crowd: this run checks a collision's marker too


def test_bad_model_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    assert eval_main(["--policy", str(bad), "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hdlrm-eval:") and "\n" not in err and np.char.find(err, "bad.onnx") >= 0


def test_unknown_policy_is_one_line_error(capsys):
    assert eval_main(["--policy", "nope", "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    # the registry lists what is registered (hdlrm.policies entry points); a *.onnx name is a model file
    assert err == "hdlrm-eval: unknown policy 'nope' (registered in hdlrm.policies: apf, dwa, greedy, onnx)\n"

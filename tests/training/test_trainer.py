from __future__ import annotations

import csv
import dataclasses

import pytest
import torch
from helpers.training_stub import stub_factory

from hdlrm.training.trainer import Trainer


def _params(trainer: Trainer) -> list[torch.Tensor]:
    return [p.detach().clone() for p in trainer.net.parameters()]


def test_same_seed_same_parameters(tmp_path, tiny_cfg):
    runs = []
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        cfg = dataclasses.replace(tiny_cfg, seed=seed)
        t = Trainer(cfg, tmp_path / name, env_factory=stub_factory, tensorboard=False, progress=False)
        t.train()
        runs.append(_params(t))
    assert all(torch.equal(x, y) for x, y in zip(runs[0], runs[1], strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(runs[0], runs[2], strict=True))


def test_outputs_logs_checkpoints_and_resume(tmp_path, tiny_cfg):
    cfg = dataclasses.replace(tiny_cfg, replay="uniform", n_step=3, eta=0.0, double_dqn=False)
    t = Trainer(cfg, tmp_path / "r", env_factory=stub_factory, tensorboard=True, progress=False)
    st = t.train()
    out = tmp_path / "r"
    assert st.step >= cfg.total_steps and st.episodes > 0
    for f in ("config.toml", "progress.csv", "eval.csv", "checkpoints/latest.pt", "checkpoints/best.pt"):
        assert (out / f).exists(), f
    assert any((out / "tb").iterdir())
    rows = list(csv.DictReader(open(out / "progress.csv")))
    assert len(rows) == cfg.total_steps // cfg.log_every and float(rows[-1]["updates"]) > 0
    assert rows[-1]["loss"] != "" and rows[-1]["epsilon"] != ""
    ev = list(csv.DictReader(open(out / "eval.csv")))
    # the logged validation SR is what the saved best checkpoint scores on the validation seeds
    from hdlrm.training.evaluation import evaluate_torch
    from hdlrm.training.export import load_checkpoint

    assert ev and int(ev[-1]["step"]) == st.step
    _, best_net, _ = load_checkpoint(out / "checkpoints" / "best.pt")
    res = evaluate_torch(best_net, cfg, stub_factory, cfg.eval_episodes, cfg.eval_seed)
    assert float(ev[-1]["sr"]) == round(res["sr"], 4) == round(st.best_sr, 4)
    assert float(ev[-1][f"sr/{cfg.env_types[0]}"]) == round(res[f"sr/{cfg.env_types[0]}"], 4)
    # resume continues the same run to a larger budget
    cfg2 = dataclasses.replace(cfg, total_steps=600)
    t2 = Trainer(cfg2, out, env_factory=stub_factory, tensorboard=False, progress=False)
    st2 = t2.train(resume=True)
    assert st2.resumes == 1 and st2.step >= 600 and t2.agent.n_updates > t.agent.n_updates
    assert len(list(csv.DictReader(open(out / "progress.csv")))) == 600 // cfg.log_every


def test_plot(tmp_path, tiny_cfg):
    from hdlrm.training.plotting import plot_run

    Trainer(tiny_cfg, tmp_path, env_factory=stub_factory, tensorboard=False, progress=False).train()
    png = plot_run(tmp_path)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_plot_compare_cli(tmp_path):
    from hdlrm.training.plotting import main

    for name in ("a", "b"):
        run = tmp_path / name
        run.mkdir()
        (run / "progress.csv").write_text("step,ep_success\n4000,0.1\n8000,0.5\n")
        (run / "eval.csv").write_text("step,wall_s,sr\n8000,1.0,0.6\n")
    out = tmp_path / "cmp.png"
    assert main([str(out), f"A={tmp_path / 'a'}", f"B={tmp_path / 'b'}"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit):
        main([str(out), f"C={tmp_path / 'missing'}"])


def test_warm_start_loads_the_checkpoint_network_and_refuses_another(tmp_path, tiny_cfg):
    from hdlrm.runtime.contract.errors import ConfigError

    first = Trainer(tiny_cfg, tmp_path / "a", env_factory=stub_factory, tensorboard=False, progress=False)
    first.train()
    best = tmp_path / "a" / "checkpoints" / "best.pt"
    saved = torch.load(best, weights_only=False)["agent"]["online"]
    cfg = dataclasses.replace(tiny_cfg, init_weights=str(best), seed=9, eps_start=0.1)
    t = Trainer(cfg, tmp_path / "b", env_factory=stub_factory, tensorboard=False, progress=False)
    for net in (t.agent.online, t.agent.target):  # both start from the checkpoint, not the seed-9 init
        assert all(torch.equal(a, saved[k]) for k, a in net.state_dict().items())
    assert t.provenance["init_weights"]["path"] == str(best) and len(t.provenance["init_weights"]["sha256"]) == 64
    t.train()  # and it trains on from there
    assert t.agent.n_updates > 0
    assert torch.load(tmp_path / "b" / "checkpoints" / "best.pt", weights_only=False)["provenance"]["init_weights"]
    with pytest.raises(ConfigError, match=r"scan_history \(3 there, 1 here\)"):
        Trainer(dataclasses.replace(cfg, scan_history=1), tmp_path / "c", env_factory=stub_factory,
                tensorboard=False, progress=False)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="not an hdlrm-train checkpoint"):
        Trainer(dataclasses.replace(cfg, init_weights=str(tmp_path / "junk.pt")), tmp_path / "d",
                env_factory=stub_factory, tensorboard=False, progress=False)
    with pytest.raises(ConfigError, match="not found"):
        dataclasses.replace(cfg, init_weights=str(tmp_path / "missing.pt")).validate()

from __future__ import annotations

import dataclasses

import numpy as np
import onnx
import pytest
import torch
from helpers.training_stub import stub_factory

from hdlrm.runtime.contract.model_meta import METADATA_KEY, PolicyMetadata, weights_sha256
from hdlrm.runtime.contract.robot import RobotDescription
from hdlrm.runtime.policies.onnx_q import OnnxPolicy
from hdlrm.training import export
from hdlrm.training.networks import build_network
from hdlrm.training.trainer import Trainer


@pytest.fixture
def trained(tmp_path, tiny_cfg, monkeypatch):
    monkeypatch.setattr(export, "make_fastsim", stub_factory)  # hdlrm-export records from the stub sim
    t = Trainer(
        tiny_cfg,
        tmp_path / "run",
        env_factory=stub_factory,
        tensorboard=False,
        progress=False,
        provenance={"command": "hdlrm-train test"},
    )
    t.train()
    return tmp_path / "run" / "checkpoints" / "best.pt", tiny_cfg


def test_cli_exports_a_policy_the_runtime_accepts(trained, tmp_path, capsys):
    ckpt, cfg = trained
    out = tmp_path / "policy.onnx"
    assert export.main([str(ckpt), "--out", str(out), "--int8"]) == 0
    assert "max |dQ|" in capsys.readouterr().out
    data = out.read_bytes()
    model = onnx.load_from_string(data)
    onnx.checker.check_model(model)
    assert model.opset_import[0].version >= 17
    meta = PolicyMetadata.from_json({p.key: p.value for p in model.metadata_props}[METADATA_KEY])
    assert meta.weights_sha256 == weights_sha256(data)
    assert meta.actions == cfg.actions and meta.scan == cfg.scan_spec()
    assert meta.robot == RobotDescription().model_record()  # the robot it was trained for, recorded
    assert meta.training["command"] == "hdlrm-train test" and meta.training["export_parity"]["observations"] >= 1000
    assert meta.training["seed"] == cfg.seed and "git_commit" in meta.training
    pol = OnnxPolicy(out)  # the runtime's loader: metadata, digest and signature checks
    _, net, _ = export.load_checkpoint(ckpt)
    obs = export.record_observations(net, cfg, 64, seed=123, factory=stub_factory)
    q = pol.session.run(["q"], {"scan": obs["scan"], "state": obs["state"]})[0]
    with torch.no_grad():
        q_t = net(torch.as_tensor(obs["scan"]), torch.as_tensor(obs["state"])).numpy()
    np.testing.assert_allclose(q, q_t, atol=1e-4)
    q8 = OnnxPolicy(out.with_suffix(".int8.onnx"))
    assert q8.meta.model_version.endswith("-int8")
    # the recorded int8 agreement is the real one: recompute it on the observations export recorded
    obs8 = export.record_observations(net, cfg, 1000, seed=export.RECORD_SEED, factory=stub_factory)
    feeds = {"scan": obs8["scan"], "state": obs8["state"]}
    q_f, q_8 = pol.session.run(["q"], feeds)[0], q8.session.run(["q"], feeds)[0]
    agreement = float(np.mean(q_f.argmax(axis=1) == q_8.argmax(axis=1)))
    assert q8.meta.training["int8"]["argmax_agreement_vs_float"] == pytest.approx(agreement, abs=1e-12)
    assert q8.meta.training["int8"]["max_abs_dq"] == pytest.approx(float(np.abs(q_f - q_8).max()), rel=1e-5)


def test_refuses_to_write_when_onnx_disagrees(trained, tmp_path, monkeypatch, capsys):
    ckpt, _ = trained
    real = export.ort_q
    monkeypatch.setattr(export, "ort_q", lambda *a, **k: real(*a, **k) + 1e-3)  # a broken runtime
    out = tmp_path / "policy.onnx"
    assert export.main([str(ckpt), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "refusing to write" in err and "max |dQ|" in err and err.count("\n") == 1
    assert not out.exists() and not list(tmp_path.glob("policy.onnx*"))


def test_parity_check_catches_argmax_flip(tiny_cfg):
    q = np.array([[0.0, 1e-6], [1.0, 0.0]], np.float32)
    p = export.compare(q, q[:, ::-1].copy())
    assert not p.ok and p.argmax_agree == 0.0


def test_bad_checkpoint_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    assert export.main([str(bad), "--out", str(tmp_path / "p.onnx")]) == 2  # bad input (was 1)
    assert "not a usable hdlrm checkpoint" in capsys.readouterr().err
    assert export.main([str(tmp_path / "missing.pt"), "--out", str(tmp_path / "p.onnx")]) == 2


def test_rgbd_model_exports(tiny_cfg, tmp_path):
    cfg = dataclasses.replace(tiny_cfg, image="rgbd", image_size=128, image_feat=16)
    torch.manual_seed(0)
    net = build_network(cfg).eval()
    obs = export.record_observations(net, cfg, 1000, factory=stub_factory)
    parity, digest = export.export_policy(net, cfg, tmp_path / "p.onnx", obs, {"seed": 0})
    assert parity.max_abs_dq <= 1e-4
    pol = OnnxPolicy(tmp_path / "p.onnx")
    assert pol.has_image and pol.meta.image.kind == "rgbd" and pol.weights_sha256 == digest

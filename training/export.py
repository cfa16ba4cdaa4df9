"""`hdlrm-export CHECKPOINT --out policy.onnx [--int8]`: a checked ONNX policy for the runtime.

Steps: rebuild the network from the checkpoint; record >= 1000 observations by rolling the policy out in
the fast simulator; export with torch.onnx (opset 17, dynamic batch); onnx.checker; compare ONNX Runtime
with PyTorch on every recorded observation (max |dQ| <= 1e-4 and identical argmax) and refuse to write
anything if they disagree; then write the runtime's metadata (hdlrm.runtime.contract.model_meta.PolicyMetadata)
with the sha256 of the serialized graph. ``--int8`` also writes ``<out>.int8.onnx``, statically quantized
(QDQ, calibrated on the recorded observations) and reports its argmax agreement with the float model.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import pickle
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import onnx
import onnxruntime as ort
import torch

from hdlrm.runtime.cli_common import add_common_arguments, check_output_path, configure_logging
from hdlrm.runtime.contract.errors import ExportError, ExportInputError, HdlrmError, exit_code, one_line
from hdlrm.runtime.contract.model_integrity import executable_bytes, model_sha256, stamp
from hdlrm.runtime.contract.model_meta import (
    INPUT_IMAGE,
    INPUT_SCAN,
    INPUT_STATE,
    METADATA_KEY,
    OUTPUT_Q,
    PolicyMetadata,
    weights_sha256,
)
from hdlrm.runtime.policies.onnx_q import session_options
from hdlrm.training.config import ConfigError, HDLRMConfig
from hdlrm.training.envs import EnvFactory, env_type_slots, make_fastsim
from hdlrm.training.networks import HDLRMNet, build_network
from hdlrm.training.sb3 import SB3QNetwork

#: Anything the export path can take: the project's network, or an SB3 Q-network behind the same signature.
QNet: TypeAlias = HDLRMNet | SB3QNetwork

OPSET = 17
#: Observations for the parity check / calibration come from this seed range (training range, apart from
#: training episodes and validation).
RECORD_SEED = 950_000
#: The most observations --observations records (about 2 kB each for a 3 x 180 scan: 200 MB).
MAX_OBSERVATIONS = 100_000
#: The largest --seed (the simulator's scenario seeds are int64).
MAX_RECORD_SEED = 2**62


@dataclass
class Parity:
    n: int
    max_abs_dq: float
    argmax_agree: float

    @property
    def ok(self) -> bool:
        return self.argmax_agree == 1.0

    def line(self) -> str:
        return (
            f"{self.n} observations: max |dQ| = {self.max_abs_dq:.3g}, argmax agreement {100 * self.argmax_agree:.2f} %"
        )


def load_checkpoint(path: str | Path) -> tuple[HDLRMConfig, HDLRMNet, dict[str, Any]]:
    p = Path(path)
    if not p.is_file():
        raise ExportInputError(f"checkpoint {p} {'is a directory' if p.is_dir() else 'not found'}")
    try:
        d = torch.load(p, map_location="cpu", weights_only=False)
        cfg = HDLRMConfig.from_dict(d["config"])
        net = build_network(cfg)
        net.load_state_dict(d["agent"]["online"])
    except (KeyError, RuntimeError, ValueError, EOFError, pickle.UnpicklingError, ConfigError) as e:
        raise ExportInputError(f"{p} is not a usable hdlrm checkpoint: {' '.join(str(e).split())[:200]}") from None
    net.eval()
    return cfg, net, dict(d.get("provenance", {}))


@torch.no_grad()
def record_observations(
    net: QNet,
    cfg: HDLRMConfig,
    n_obs: int,
    seed: int = RECORD_SEED,
    factory: EnvFactory | None = None,
    epsilon: float = 0.1,
) -> dict[str, np.ndarray]:
    """Roll the policy out (epsilon-greedy, for variety) and keep every observation it saw."""
    factory = factory or make_fastsim
    n_envs = min(max(1, cfg.n_envs), n_obs)
    env = factory(cfg, n_envs, env_type_slots(cfg.env_types, n_envs), seed)
    obs = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    kept: dict[str, list[np.ndarray]] = {k: [] for k in obs}
    total = 0
    while total < n_obs:
        for k, v in obs.items():
            kept[k].append(np.asarray(v, dtype=np.float32).copy())
        total += n_envs
        inputs = [torch.as_tensor(obs["scan"]), torch.as_tensor(obs["state"])]
        if "image" in obs:
            inputs.append(torch.as_tensor(obs["image"]))
        a = net(*inputs).argmax(dim=1).numpy()
        a = np.where(rng.random(n_envs) < epsilon, rng.integers(0, len(cfg.actions), n_envs), a)
        obs, *_ = env.step(a)
    return {k: np.concatenate(v)[:n_obs] for k, v in kept.items()}


def input_names(net: QNet) -> list[str]:
    return [INPUT_SCAN, INPUT_STATE] + ([INPUT_IMAGE] if net.has_image else [])


def to_onnx_bytes(net: QNet, cfg: HDLRMConfig) -> bytes:
    """Legacy TorchScript exporter (needs no onnxscript), opset 17, dynamic batch dimension."""
    net.eval()
    args: list[torch.Tensor] = [torch.zeros(1, cfg.scan_history, cfg.scan_beams), torch.zeros(1, 5)]
    spec = cfg.image_spec()
    if spec is not None:
        args.append(torch.zeros(1, spec.channels, spec.height, spec.width))
    names = input_names(net)
    buf = io.BytesIO()
    torch.onnx.export(
        net,
        tuple(args),
        buf,  # type: ignore[arg-type]  # a file object works; the stubs name paths only
        input_names=names,
        output_names=[OUTPUT_Q],
        opset_version=OPSET,
        dynamic_axes={k: {0: "N"} for k in names + [OUTPUT_Q]},
        dynamo=False,
        do_constant_folding=True,
    )
    return buf.getvalue()


def ort_q(model_bytes: bytes, obs: dict[str, np.ndarray], names: list[str], batch: int = 256) -> np.ndarray:
    sess = ort.InferenceSession(model_bytes, session_options(1), providers=["CPUExecutionProvider"])
    n = len(obs[INPUT_SCAN])
    out = [sess.run([OUTPUT_Q], {k: obs[k][i : i + batch] for k in names})[0] for i in range(0, n, batch)]
    return np.concatenate(out)


@torch.no_grad()
def torch_q(net: QNet, obs: dict[str, np.ndarray], names: list[str], batch: int = 256) -> np.ndarray:
    n = len(obs[INPUT_SCAN])
    out = [net(*(torch.as_tensor(obs[k][i : i + batch]) for k in names)).numpy() for i in range(0, n, batch)]
    return np.concatenate(out)


def compare(q_ref: np.ndarray, q_test: np.ndarray) -> Parity:
    return Parity(len(q_ref), float(np.abs(q_ref - q_test).max()), float(np.mean(q_ref.argmax(1) == q_test.argmax(1))))


def build_metadata(
    cfg: HDLRMConfig, digest: str, provenance: dict[str, Any], version_suffix: str = ""
) -> PolicyMetadata:
    meta = PolicyMetadata(
        actions=tuple((float(a[0]), float(a[1])) for a in cfg.actions),
        scan=cfg.scan_spec(),
        state=cfg.state_spec(),
        image=cfg.image_spec(),
        control_period_s=cfg.control_period_s,
        model_name=cfg.model_name,
        model_version=cfg.model_version + version_suffix,
        weights_sha256=digest,
        training=provenance,
        robot=trained_robot_record(cfg),
        goal_source="goal_direct" if getattr(cfg, "guidance", "none") == "none" else cfg.guidance,
        subgoal_distance=("lookahead" if getattr(cfg, "guidance", "none") == "none"
                          else getattr(cfg, "guidance_subgoal_distance", "lookahead")),
    )
    meta.validate()
    return meta


def trained_robot_record(cfg: HDLRMConfig) -> dict[str, float]:
    """The robot the model was trained for, as recorded in its metadata (footprint and limits): the robot of
    the training worlds; where they differ, the largest footprint and the smallest limits."""
    from hdlrm.sim_bridge.worlds import default_config

    records = [default_config(t).robot.model_record() for t in cfg.env_types]
    out: dict[str, float] = {}
    for key in records[0]:
        values = [r[key] for r in records]
        out[key] = max(values) if key == "footprint_radius_m" else min(values)
    return out


def write_atomically(dst: Path, data: bytes) -> None:
    """``dst`` holds ``data`` whole or is left as it was: written beside it and renamed; a failed rename
    (a folder in the way) removes the complete-looking ``.tmp`` model it used to leave behind."""
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    try:
        tmp.write_bytes(data)
        tmp.replace(dst)
    finally:
        tmp.unlink(missing_ok=True)


def attach_metadata(model_bytes: bytes, meta_for_digest: Any) -> tuple[bytes, str]:
    """Digest the graph of the serialized model, add the metadata with both digests (digest version 2:
    model_sha256 covers the metadata too, hdlrm.runtime.contract.model_integrity), re-serialize; check
    both digests held."""
    digest = weights_sha256(model_bytes)
    model = onnx.load_from_string(model_bytes)
    del model.metadata_props[:]
    meta: PolicyMetadata = stamp(model.SerializeToString(), meta_for_digest(digest))
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, meta.to_json()
    final = model.SerializeToString()
    if weights_sha256(final) != digest or model_sha256(final, meta.to_json()) != meta.model_sha256:
        raise ExportError("graph bytes changed while adding metadata (protobuf re-serialization); refusing")
    return final, digest


def restamp(path: str | Path, out: str | Path | None = None) -> PolicyMetadata:
    """Re-stamp an exported model with digest version 2 (weights + metadata), no retraining: the weights
    digest must still match (a tampered model is refused), and every executable byte stays identical."""
    src = Path(path)
    if not src.is_file():
        raise ExportInputError(f"--restamp: {src} {'is a directory' if src.is_dir() else 'not found'}")
    data = src.read_bytes()
    try:
        model = onnx.load_from_string(data)
    except Exception as e:  # noqa: BLE001 - protobuf DecodeError and friends
        raise ExportInputError(f"{src} is not an ONNX model: {one_line(e)}") from None
    props = [(p.key, p.value) for p in model.metadata_props]
    raw = dict(props).get(METADATA_KEY)
    if raw is None:
        raise ExportInputError(f"{src} has no '{METADATA_KEY}' metadata")
    meta = PolicyMetadata.from_json(raw)
    if meta.weights_sha256.lower() != weights_sha256(data):
        raise ExportInputError(
            f"{src}: weights sha256 does not match its metadata (changed after export); refusing to re-stamp"
        )
    del model.metadata_props[:]
    for k, v in props:
        if k != METADATA_KEY:
            prop = model.metadata_props.add()
            prop.key, prop.value = k, v
    stamped: PolicyMetadata = stamp(model.SerializeToString(), meta)
    prop = model.metadata_props.add()
    prop.key, prop.value = METADATA_KEY, stamped.to_json()
    final = model.SerializeToString()
    if executable_bytes(final) != executable_bytes(data) or weights_sha256(final) != meta.weights_sha256:
        raise ExportError(f"{src}: re-serialization changed the model's executable bytes; refusing")
    dst = Path(out) if out is not None else src
    write_atomically(dst, final)
    return stamped


def export_policy(
    net: QNet,
    cfg: HDLRMConfig,
    out: str | Path,
    obs: dict[str, np.ndarray],
    provenance: dict[str, Any],
    tol: float = 1e-4,
) -> tuple[Parity, str]:
    """Export + check + write. Raises :class:`ExportError` (and writes nothing) if the check fails."""
    names = input_names(net)
    n_obs = len(obs[INPUT_SCAN])
    raw = to_onnx_bytes(net, cfg)
    try:
        onnx.checker.check_model(onnx.load_from_string(raw), full_check=True)
    except onnx.checker.ValidationError as e:
        raise ExportError(f"onnx.checker rejected the export: {' '.join(str(e).split())[:200]}") from None
    parity = compare(torch_q(net, obs, names), ort_q(raw, obs, names))
    if parity.max_abs_dq > tol or not parity.ok:
        raise ExportError(
            f"ONNX Runtime disagrees with PyTorch on {parity.line()} (limit {tol:g}, argmax 100 %); "
            "refusing to write the model"
        )
    prov = dict(provenance)
    prov.update(
        export_parity={"observations": n_obs, "max_abs_dq": parity.max_abs_dq},
        opset=OPSET,
        exported_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )
    final, digest = attach_metadata(raw, lambda d: build_metadata(cfg, d, prov))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(out, final)
    return parity, digest


def export_int8(
    float_model: Path, cfg: HDLRMConfig, out: Path, obs: dict[str, np.ndarray], provenance: dict[str, Any]
) -> Parity:
    """Static QDQ int8 quantization of the convolutions, calibrated on recorded observations.

    Only Conv nodes are quantized: measured on the shipped policy, quantizing every layer (MinMax or
    percentile calibration) kept the float argmax on only 50-66 % of recorded observations -- the Q-value
    gaps between neighbouring (v, omega) commands are smaller than the int8 error of the dense layers --
    while convolutions alone kept about 93 %. The agreement is measured and reported, never assumed.
    """
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    model = onnx.load(str(float_model))
    names = [i.name for i in model.graph.input]
    exclude = [n.name for n in model.graph.node if n.op_type != "Conv"]

    class Reader(CalibrationDataReader):  # type: ignore[misc]  # onnxruntime.quantization is untyped
        def __init__(self) -> None:
            n = len(obs[INPUT_SCAN])
            self.it = iter([{k: obs[k][i : i + 50] for k in names} for i in range(0, n, 50)])

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.it, None)

    with tempfile.TemporaryDirectory() as td:
        src, dst = Path(td) / "f.onnx", Path(td) / "q.onnx"
        del model.metadata_props[:]
        onnx.save(model, str(src))
        quantize_static(
            str(src),
            str(dst),
            Reader(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
            nodes_to_exclude=exclude,
        )
        qbytes = dst.read_bytes()
    parity = compare(ort_q(float_model.read_bytes(), obs, names), ort_q(qbytes, obs, names))
    prov = dict(
        provenance,
        int8={
            "argmax_agreement_vs_float": parity.argmax_agree,
            "max_abs_dq": parity.max_abs_dq,
            "quantized_ops": ["Conv"],
        },
    )
    final, _ = attach_metadata(qbytes, lambda d: build_metadata(cfg, d, prov, "-int8"))
    out.write_bytes(final)
    return parity


def argument_check(args: argparse.Namespace) -> None:
    """The command line, refused before any work (ExportInputError, exit 2): a --tolerance of nan or inf
    passed every parity check (nan > tol is false), a negative one failed only after the export, a negative
    --seed was a numpy traceback, and --out could overwrite the checkpoint it was exporting."""
    if args.restamp:
        check_output_path(args.out, "--out")  # (default: in place, by design)
        return
    if not args.out:
        raise ExportInputError("--out is required")
    if not 1000 <= args.observations <= MAX_OBSERVATIONS:  # 1e9 recorded until the memory ran out
        raise ExportInputError(f"--observations must lie in [1000, {MAX_OBSERVATIONS}] (got {args.observations})")
    if (args.checkpoint is None) == (args.from_sb3 is None):
        raise ExportInputError("give either a checkpoint or --from-sb3 ZIP")
    if not (math.isfinite(args.tolerance) and args.tolerance > 0):
        raise ExportInputError(f"--tolerance must be a finite number > 0 (got {args.tolerance:g})")
    if not 0 <= args.seed <= MAX_RECORD_SEED:
        raise ExportInputError(f"--seed must be in [0, {MAX_RECORD_SEED}] (got {args.seed})")
    inputs = [args.checkpoint, args.from_sb3, args.task_config]
    try:
        check_output_path(args.out, "--out", inputs)
        if args.int8:
            check_output_path(Path(args.out).with_suffix(".int8.onnx"), "--int8 output", inputs)
    except ConfigError as e:
        raise ExportInputError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="hdlrm-export", description="Export an hdlrm-train checkpoint to a checked ONNX policy."
    )
    ap.add_argument("checkpoint", nargs="?", help="checkpoint .pt (e.g. runs/NAME/checkpoints/best.pt)")
    ap.add_argument("--from-sb3", metavar="ZIP", help="export a Stable-Baselines3 DQN .zip instead of a checkpoint")
    ap.add_argument("--task-config", metavar="TOML", help="with --from-sb3: the task the model was trained on "
                    "(default training/configs/hdlrm.toml = gym.make('hdlrm/Nav-v0'))")
    ap.add_argument("--out", help="output policy.onnx (with --restamp: default in place)")
    ap.add_argument("--restamp", metavar="ONNX", help="re-stamp an exported model with the digest over weights "
                    "and metadata (digest version 2); no retraining, weights byte-identical")
    ap.add_argument("--int8", action="store_true", help="also write <out>.int8.onnx (static QDQ quantization)")
    ap.add_argument("--observations", type=int, default=1000, help="recorded observations to compare on (>= 1000)")
    ap.add_argument("--seed", type=int, default=RECORD_SEED, help="sim seed for recording observations")
    ap.add_argument("--tolerance", type=float, default=1e-4, help="max |dQ| allowed (default 1e-4)")
    add_common_arguments(ap)
    args = ap.parse_args(argv)
    configure_logging(args, default="warning")
    try:
        argument_check(args)
        if args.restamp:
            meta = restamp(args.restamp, args.out)
            print(f"re-stamped {args.out or args.restamp}: weights sha256 {meta.weights_sha256}, "
                  f"model sha256 {meta.model_sha256} (digest version {meta.digest_version})")
            return 0
        net: QNet
        if args.from_sb3:
            from hdlrm.training.sb3 import load_sb3_dqn

            cfg, net, prov = load_sb3_dqn(args.from_sb3, args.task_config)
        else:
            cfg, hnet, prov = load_checkpoint(args.checkpoint)
            net = hnet
        torch.set_num_threads(1)
        obs = record_observations(net, cfg, args.observations, args.seed)
        prov["checkpoint"] = str(args.checkpoint or args.from_sb3)
        parity, digest = export_policy(net, cfg, args.out, obs, prov, args.tolerance)
        print(f"wrote {args.out}: {parity.line()}; weights sha256 {digest}")
        if args.int8:
            qpath = Path(args.out).with_suffix(".int8.onnx")
            qp = export_int8(Path(args.out), cfg, qpath, obs, prov)
            print(f"wrote {qpath}: int8 vs float {qp.line()}")
            print(json.dumps({"int8_argmax_agreement": qp.argmax_agree}))
    except HdlrmError as e:
        print(f"hdlrm-export: error: {one_line(e)}", file=sys.stderr)
        return exit_code(e)
    return 0


if __name__ == "__main__":
    sys.exit(main())

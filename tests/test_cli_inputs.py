"""Bad inputs to the commands other than hdlrm-eval (stop-15 review, /work/notes/s15/cli_matrix.md): each case
here used to end in a traceback, in the wrong exit code, in a run on nonsense values, or in an input file
overwritten by an output. Now: one line on stderr, exit 2 before anything runs, nothing written."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from helpers.odrive_node import FakeODrives, fresh_channel
from helpers.onnx_policy import write_policy

from hdlrm.runtime import cli as runtime_cli
from hdlrm.runtime.cli_common import check_output_path
from hdlrm.runtime.contract.errors import ConfigError

TRAIN_CONFIG = Path(__file__).resolve().parents[1] / "training" / "configs" / "hdlrm.toml"


def _one_line_error(err: str, *needles: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if "pybullet build time" not in ln]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]


# --- the shared output-path check -----------------------------------------------------------------------


def test_ctrl_c_in_a_command_is_one_line_not_a_traceback(monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    import types

    from hdlrm.runtime import cli_common

    def interrupted(argv: object) -> int:
        raise KeyboardInterrupt

    monkeypatch.setitem(sys.modules, "fake_cmd", types.SimpleNamespace(main=interrupted))
    assert cli_common.run_entry("fake_cmd:main", [], "hdlrm-export") == 1
    assert capsys.readouterr().err == "hdlrm-export: interrupted\n"


def test_check_output_path_refuses_what_cannot_be_written(tmp_path: Path) -> None:
    a_file = tmp_path / "model.onnx"
    a_file.write_bytes(b"model")
    check_output_path(None, "--json")
    check_output_path("-", "--json")
    check_output_path(tmp_path / "new" / "deeper" / "r.json", "--json")  # the writer makes the folders
    with pytest.raises(ConfigError, match="is a directory"):
        check_output_path(tmp_path, "--json")
    with pytest.raises(ConfigError, match="is a file, not a folder"):
        check_output_path(a_file / "r.json", "--json")
    with pytest.raises(ConfigError, match="does not exist"):
        check_output_path(tmp_path / "new" / "r.log", "--can-log", make_parent=False)
    with pytest.raises(ConfigError, match="would overwrite"):
        check_output_path(tmp_path / "." / "model.onnx", "--out", [None, "-", a_file])
    assert a_file.read_bytes() == b"model"


def test_read_only_folders_are_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    """(Tests run as root here, where every folder is writable: os.access is made to say what it says to an
    ordinary user for a 0555 folder; checked by hand with setpriv as nobody, cli_matrix.md.)"""
    import os

    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == ro else real_access(p, mode))
    with pytest.raises(ConfigError, match="is not writable"):
        check_output_path(ro / "r.json", "--json")
    pytest.importorskip("torch")
    from hdlrm.training.cli import train_main

    assert train_main(["--config", str(TRAIN_CONFIG), "--out", str(ro / "run")]) == 2  # PermissionError traceback
    _one_line_error(capsys.readouterr().err, "folder", "is not writable")


# --- hdlrm-runtime ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("flag", ["--can-log", "--record"])
@pytest.mark.parametrize("target", ["model", "folder", "missing_folder"])
def test_runtime_refuses_outputs_before_any_can_frame(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                      flag: str, target: str) -> None:
    model = write_policy(tmp_path / "p.onnx")
    before = Path(model).read_bytes()
    dest = {"model": str(model), "folder": str(tmp_path), "missing_folder": str(tmp_path / "no" / "x")}[target]
    ch = fresh_channel("cli-inputs")
    nodes = FakeODrives(ch)
    try:
        rc = runtime_cli.main(["--model", str(model), "--can-interface", "virtual", "--can-channel", ch,
                               "--connect", "tcp/127.0.0.1:1", flag, dest])
        assert rc == 2  # was: the model overwritten by the CAN log / MCAP, the robot running; or exit 1
        _one_line_error(capsys.readouterr().err, "hdlrm-runtime: error: ", flag)
        assert nodes.process(timeout=0.1) == 0
        assert Path(model).read_bytes() == before and not (tmp_path / "no").exists()
    finally:
        nodes.close()


def test_a_restarted_runtime_appends_to_the_can_log(tmp_path: Path) -> None:
    """The candump log of a run that ended (a crash under systemd, the last --sim episode) survives the next
    start: it was opened with truncation, destroying the frames that explain the restart."""
    from hdlrm.runtime.config import CanConfig
    from hdlrm.runtime.contract.robot import load_robot
    from hdlrm.runtime.drivers.odrive.diff_drive import DiffDriveMotors

    log = tmp_path / "can.log"
    log.write_text("(1.000000) hdlrm0 00B#0200000001000000 T\n")  # the previous run's last frame
    ch = fresh_channel("cli-inputs")
    nodes = FakeODrives(ch)
    motors = DiffDriveMotors(load_robot(), CanConfig(channel=ch), threaded_rx=False, log_file=str(log))
    try:
        motors.start()
    finally:
        motors.close()
        nodes.close()
    lines = log.read_text().splitlines()
    assert lines[0] == "(1.000000) hdlrm0 00B#0200000001000000 T" and len(lines) > 1


@pytest.mark.parametrize("spec, says", [
    ("{tmp}", "is a directory"),  # was "unknown policy '/tmp/...'"
    ("{tmp}/best.pt", "export it first"),
    ("{tmp}/policy", "does not exist"),
])
def test_runtime_model_that_is_a_path_but_no_onnx_file(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                       spec: str, says: str) -> None:
    (tmp_path / "best.pt").write_bytes(b"PK")
    assert runtime_cli.main(["--model", spec.format(tmp=tmp_path)]) == 2
    _one_line_error(capsys.readouterr().err, says)


def test_runtime_unknown_can_interface_exits_2_instead_of_retrying_forever(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = write_policy(tmp_path / "p.onnx")
    log = tmp_path / "can.log"
    # was: "runtime ready", then "cannot open CAN socketcn:hdlrm0 ... retrying in the background" forever
    assert runtime_cli.main(["--model", str(model), "--can-interface", "socketcn", "--can-log", str(log)]) == 2
    _one_line_error(capsys.readouterr().err, "can.interface 'socketcn'", "did you mean 'socketcan'?")
    assert not log.exists()


@pytest.mark.parametrize("flag", ["--connect", "--listen"])
def test_runtime_endpoint_port_out_of_range_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                     flag: str) -> None:
    from hdlrm.runtime.transport.endpoints import endpoint_error

    assert endpoint_error("tcp/[::1]:7447") is None and endpoint_error("tls/robot.local:0#iface=eth0") is None
    model = write_policy(tmp_path / "p.onnx")
    # --connect: "runtime ready", then zenoh retried the impossible port forever
    assert runtime_cli.main(["--model", str(model), flag, "tcp/127.0.0.1:99999"]) == 2
    _one_line_error(capsys.readouterr().err, "port '99999' is not a number in [0, 65535]")


def test_runtime_record_options_without_a_recording_are_named(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    # silently ignored before; the run is stopped here by a model that does not exist
    assert runtime_cli.main(["--model", str(tmp_path / "nope.onnx"), "--record-split-s", "60"]) == 2
    err = capsys.readouterr().err
    assert "--record-split-s have no effect without --record" in err and "model file not found" in err


def test_runtime_zenoh_config_that_is_a_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = write_policy(tmp_path / "p.onnx")
    assert runtime_cli.main(["--model", str(model), "--zenoh-config", str(tmp_path)]) == 2
    _one_line_error(capsys.readouterr().err, "is a directory")  # was "does not exist"


# --- hdlrm-sim and hdlrm-runtime --sim ----------------------------------------------------------------------

SIM_BAD = [
    (["--seed", "-5"], "--seed must be >= 0"),  # ran training scenarios 999995..
    (["--seed", str(2**64)], "--seed must be <= 2**62"),  # OverflowError traceback
    (["--physics-hz", "inf"], "--physics-hz = inf"),  # OverflowError traceback
    (["--physics-hz", "nan"], "--physics-hz = nan"),
    (["--sensor-hz", "0"], "--sensor-hz = 0"),  # ValueError traceback (--sim)
]


@pytest.mark.parametrize("extra, says", [
    *SIM_BAD,
    (["--rate", "nan"], "--rate must be >= 0 and finite"),  # ran as fast as it could
    (["--camera-hz", "nan"], "--camera-hz = nan"),  # ran
    (["--namespace", "a b"], "not a valid ROS namespace"),  # ValueError traceback
    (["--json", "{tmp}"], "is a directory"),  # found only after every episode
    (["--record", "{tmp}/a_file"], "is a file, not a folder"),  # FileExistsError traceback
    (["--write-runtime-config", "{tmp}"], "is a directory"),  # IsADirectoryError traceback
    (["--listen", "foo"], "not of the form proto/address"),  # exit 1
])
def test_sim_refuses_bad_arguments_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              extra: list[str], says: str) -> None:
    pytest.importorskip("pybullet")
    from hdlrm.sim_bridge.bullet.cli import main as sim_main

    (tmp_path / "a_file").write_text("keep")
    argv = ["--no-wait", "--episodes", "1", *(a.format(tmp=tmp_path) for a in extra)]
    if "--listen" not in extra:
        argv += ["--listen", "tcp/127.0.0.1:0"]
    assert sim_main(argv) == 2
    _one_line_error(capsys.readouterr().err, says)
    assert (tmp_path / "a_file").read_text() == "keep"


def test_sim_write_runtime_config_makes_its_folder(tmp_path: Path) -> None:
    pytest.importorskip("pybullet")
    from hdlrm.runtime.config import load_config
    from hdlrm.sim_bridge.bullet.cli import main as sim_main

    out = tmp_path / "new" / "sim.toml"
    assert sim_main(["--write-runtime-config", str(out)]) == 0  # was FileNotFoundError
    assert load_config(out).can.interface == "zenoh"


@pytest.mark.parametrize("extra, says", [
    *SIM_BAD,
    (["--json", "{tmp}"], "is a directory"),  # IsADirectoryError after every episode
    (["--json", "{model}"], "would overwrite"),
    (["--record", "{model}"], "names a folder"),
    (["--can-log", "{model}"], "would overwrite"),  # the model was overwritten by the episodes' CAN log
])
def test_runtime_sim_refuses_bad_arguments_before_the_first_episode(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], says: str) -> None:
    pytest.importorskip("pybullet")
    model = write_policy(tmp_path / "p.onnx")
    before = Path(model).read_bytes()
    argv = ["--model", str(model), "--sim", "--episodes", "1",
            *(a.format(tmp=tmp_path, model=model) for a in extra)]
    assert runtime_cli.main(argv) == 2
    _one_line_error(capsys.readouterr().err, says)
    assert Path(model).read_bytes() == before


# --- hdlrm-train ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("override, says", [
    ("lr=inf", "lr must be finite"),  # trained (to nan weights)
    ("reward_success_bonus=nan", "reward_success_bonus must be finite"),  # trained
    ("control_period_s=0", "control_period_s must be in [0.01, 1]"),  # trained a model no runtime takes
    ("per_alpha=-1", "per_alpha >= 0"),  # trained
    ("adam_eps=-1", "adam_eps"),  # ValueError traceback from torch.optim once training started
    ("huber_delta=0", "huber_delta"),  # RuntimeError traceback at the first gradient step
    ("log_every=0", "log_every must be >= 1"),  # ZeroDivisionError traceback
    ("eval_episodes=0", "eval_episodes must be >= 1"),  # trained, validating on no episodes
    ("scan_feat=0", "scan_feat must be >= 1"),  # trained a zero-width network
    ("total_steps=100 --change-config", "--change-config goes with --resume"),  # ignored: a fresh run trained
])
def test_train_refuses_bad_overrides_before_training(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                     override: str, says: str) -> None:
    pytest.importorskip("torch")
    from hdlrm.training.cli import train_main

    out = tmp_path / "run"
    override, *more = override.split()
    assert train_main(["--config", str(TRAIN_CONFIG), "--out", str(out), "--set", override, *more]) == 2
    _one_line_error(capsys.readouterr().err, "hdlrm-train: error: ", says)
    assert not out.exists()


def test_train_out_that_is_a_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    from hdlrm.training.cli import train_main

    a_file = tmp_path / "policy.onnx"
    a_file.write_text("keep")
    for out in (a_file, a_file / "run"):  # FileExistsError / NotADirectoryError tracebacks
        assert train_main(["--config", str(TRAIN_CONFIG), "--out", str(out)]) == 2
        _one_line_error(capsys.readouterr().err, "is a file, not a run folder")
    assert a_file.read_text() == "keep"


def test_train_seeds_and_sweep_are_checked_whole_before_the_first_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    from hdlrm.training.cli import train_main

    sweep = tmp_path / "sweep.toml"
    sweep.write_text("[grid]\nlr = [1e-4, nan]\n")  # the 1st point trained; the 2nd failed much later
    out = tmp_path / "out"
    assert train_main(["--config", str(TRAIN_CONFIG), "--out", str(out), "--seeds", "0", "--sweep", str(sweep)]) == 2
    _one_line_error(capsys.readouterr().err, "lr must be finite")
    # the range was built before its bound was checked: 0-99999999 filled the memory until killed
    assert train_main(["--config", str(TRAIN_CONFIG), "--out", str(out), "--seeds", "0-99999999"]) == 2
    _one_line_error(capsys.readouterr().err, "seeds must lie in [0, 1000000)")
    assert not out.exists()


def test_train_init_weights_that_is_no_checkpoint_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                          tiny_cfg) -> None:
    pytest.importorskip("torch")
    from hdlrm.training.cli import train_main

    config = tmp_path / "c.toml"
    config.write_text(tiny_cfg.to_toml())
    bogus = tmp_path / "w.pt"
    bogus.write_text("# not a checkpoint\n")
    argv = ["--config", str(config), "--out", str(tmp_path / "run"), "--set", f'init_weights="{bogus}"']
    assert train_main(argv) == 2  # was a ConfigError traceback (exit 1) from the Trainer
    err = capsys.readouterr().err
    assert "Traceback" not in err and "is not an hdlrm-train checkpoint" in err.strip().splitlines()[-1]


@pytest.mark.parametrize("checkpoint", [None, b"", b"PK\x03\x04 truncated"])
def test_train_resume_without_a_usable_checkpoint_exits_2_and_keeps_the_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], tiny_cfg, checkpoint: bytes | None) -> None:
    pytest.importorskip("torch")
    from hdlrm.training.cli import train_main

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.toml").write_text(tiny_cfg.to_toml())
    (run / "progress.csv").write_text("step,sr\n100,0.5\n")
    if checkpoint is not None:
        (run / "checkpoints" / "latest.pt").write_bytes(checkpoint)
    assert train_main(["--out", str(run), "--resume", "--no-tensorboard", "--no-progress"]) == 2
    # missing: trained again from step 0 and truncated progress.csv; corrupt: a torch/pickle traceback
    err = capsys.readouterr().err  # (a corrupt one is found after the config's one-line description)
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("hdlrm-train: error: --resume: ")
    assert ("not found" if checkpoint is None else "not a usable checkpoint") in err
    assert (run / "progress.csv").read_text() == "step,sr\n100,0.5\n"


# --- hdlrm-export -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("extra, says", [
    (["--tolerance", "nan"], "--tolerance must be a finite number > 0"),  # exported: nan passed the parity check
    (["--tolerance", "inf"], "--tolerance must be a finite number > 0"),  # exported unchecked
    (["--tolerance", "-1"], "--tolerance must be a finite number > 0"),  # refused only after the export
    (["--seed", "-5"], "--seed must be in [0, "),  # numpy ValueError traceback
    (["--out", "{tmp}"], "is a directory"),  # IsADirectoryError after the export, a whole .tmp model left
    (["--out", "{ckpt}"], "would overwrite"),  # the checkpoint was replaced by the ONNX model
    ([], "--out is required"),  # exit 1
    (["--observations", "10"], "--observations must lie in [1000, "),  # exit 1
    (["--observations", "1000000000"], "--observations must lie in [1000, "),  # recorded until out of memory
])
def test_export_refuses_bad_arguments_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  extra: list[str], says: str) -> None:
    pytest.importorskip("torch")
    from hdlrm.training.export import main as export_main

    ckpt = tmp_path / "best.pt"
    ckpt.write_bytes(b"checkpoint")
    argv = [str(ckpt), *(a.format(tmp=tmp_path, ckpt=ckpt) for a in extra)]
    if "--out" not in extra and extra:
        argv += ["--out", str(tmp_path / "p.onnx")]
    assert export_main(argv) == 2
    _one_line_error(capsys.readouterr().err, "hdlrm-export: error: ", says)
    assert ckpt.read_bytes() == b"checkpoint" and sorted(p.name for p in tmp_path.iterdir()) == ["best.pt"]


@pytest.mark.parametrize("what, says", [
    ("missing", "not found"),  # FileNotFoundError traceback (--restamp)
    ("garbage", "is not an ONNX model"),  # exit 1
    ("checkpoint_missing", "checkpoint"),  # exit 1
])
def test_export_bad_input_files_are_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           what: str, says: str) -> None:
    pytest.importorskip("torch")
    from hdlrm.training.export import main as export_main

    (tmp_path / "garbage.onnx").write_bytes(b"\x08\x07garbage" * 20)
    argv = {"missing": ["--restamp", str(tmp_path / "nope.onnx")],
            "garbage": ["--restamp", str(tmp_path / "garbage.onnx")],
            "checkpoint_missing": [str(tmp_path / "nope.pt"), "--out", str(tmp_path / "p.onnx")]}[what]
    assert export_main(argv) == 2
    _one_line_error(capsys.readouterr().err, says)


# --- hdlrm-sign -------------------------------------------------------------------------------------------


def test_sign_generate_never_replaces_a_key_and_keeps_the_private_key_private(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("cryptography")
    from hdlrm.runtime.contract.model_integrity import main as sign_main

    priv, pub = tmp_path / "k.pem", tmp_path / "k.pub"
    assert sign_main(["--generate", str(priv), str(pub)]) == 0
    assert priv.stat().st_mode & 0o077 == 0  # was 0644: readable by every user of the signing machine
    capsys.readouterr()
    first = priv.read_bytes()
    model = write_policy(tmp_path / "p.onnx")
    for argv in (["--generate", str(priv), str(tmp_path / "other.pub")],  # replaced the trusted key pair
                 ["--generate", str(model), str(tmp_path / "k2.pub")],  # replaced the model by a key
                 ["--generate", str(tmp_path / "k3.pem"), str(tmp_path / "k3.pem")]):  # public over private
        assert sign_main(argv) == 2
        _one_line_error(capsys.readouterr().err, "hdlrm-sign: error: --generate: ")
    assert priv.read_bytes() == first and not (tmp_path / "k3.pem").exists()
    assert not (tmp_path / "other.pub").exists() and not (tmp_path / "k2.pub").exists()


@pytest.mark.parametrize("content, says", [
    (b"", "is empty"),
    (b"PK\x03\x04" + b"\x00" * 40, "is not an ONNX model"),  # a .pt checkpoint (a zip) was signed
    (b"[control]\nbudget_ms = 5\n", "is not an ONNX model"),
])
def test_sign_refuses_a_file_that_is_no_onnx_model(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   content: bytes, says: str) -> None:
    pytest.importorskip("cryptography")
    from hdlrm.runtime.contract.model_integrity import main as sign_main

    priv = tmp_path / "k.pem"
    assert sign_main(["--generate", str(priv), str(tmp_path / "k.pub")]) == 0
    capsys.readouterr()
    target = tmp_path / "best.pt"
    target.write_bytes(content)
    assert sign_main([str(target), "--key", str(priv)]) == 2
    _one_line_error(capsys.readouterr().err, says)
    assert not (tmp_path / "best.pt.sig").exists()
    model = write_policy(tmp_path / "p.onnx")
    assert sign_main([str(model), "--key", str(priv)]) == 0  # a real model still signs
    assert sign_main([str(model), "--key", str(target)]) == 2  # a key that is no PEM names the file
    assert f"--key {target} is not" in capsys.readouterr().err


# --- hdlrm-replay and hdlrm-dataset -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One short recorded sim-in-the-loop episode (decisions, labels, outcome) and the model that drove it."""
    pytest.importorskip("pybullet")
    pytest.importorskip("mcap")
    from helpers.greedy_policy import build as build_greedy

    from hdlrm.sim_bridge.bullet.sim_in_the_loop import SimInTheLoop
    from hdlrm.sim_bridge.worlds.scenario import EVAL_SEED_OFFSET, WorldConfig, make_scenario

    d = tmp_path_factory.mktemp("episode")
    model = build_greedy(d / "greedy.onnx")
    cfg = WorldConfig(env_type="semi", width=(8.0, 8.0), height=(8.0, 8.0), start_goal_distance=(2.0, 2.5))
    with SimInTheLoop(model, lidar_noise=False, record_dir=d / "episodes") as sil:
        sil.run_episode(make_scenario("semi", EVAL_SEED_OFFSET + 11, cfg))
    (recording,) = sorted((d / "episodes").glob("*.mcap"))
    return {"dir": d / "episodes", "file": recording, "model": Path(model)}


def test_replay_refuses_a_json_over_its_inputs_before_replaying(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], episode: dict[str, Path]) -> None:
    from hdlrm.runtime.recording.replay import main as replay_main

    rec, model = episode["file"], episode["model"]
    before = rec.read_bytes(), model.read_bytes()
    for dest, says in ((rec, "would overwrite"),  # the recording was replaced by the report
                       (model, "would overwrite"),
                       (tmp_path, "is a directory")):  # IsADirectoryError after the whole replay
        assert replay_main([str(rec), "--model", str(model), "--json", str(dest)]) == 2
        _one_line_error(capsys.readouterr().err, "hdlrm-replay: error: --json ", says)
    assert (rec.read_bytes(), model.read_bytes()) == before
    assert replay_main([str(rec), "--model", str(tmp_path / "nope.onnx")]) == 2
    _one_line_error(capsys.readouterr().err, "--model", "not found")  # was "recorded model ... is not here"
    assert replay_main([str(rec), "--json", str(tmp_path / "new" / "r.json")]) == 0  # the good path still works
    assert (tmp_path / "new" / "r.json").stat().st_size > 0


def test_dataset_skips_files_that_are_no_episodes_and_guards_its_json(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], episode: dict[str, Path]) -> None:
    import json
    import shutil

    from hdlrm.sim_bridge.recording.cli import main as dataset_main

    ds = tmp_path / "ds"
    ds.mkdir()
    shutil.copy(episode["file"], ds / "ep.mcap")
    (ds / "empty.mcap").write_bytes(b"")
    shutil.copy(episode["model"], ds / "model.mcap")  # a model renamed .mcap
    out = tmp_path / "s.json"
    assert dataset_main(["summary", str(ds), "--json", str(out)]) == 0
    err = capsys.readouterr().err
    assert "skipped 2 file(s) that are no episode recordings" in err  # were 2 episodes of env type '?'
    doc = json.loads(out.read_text())
    assert doc["rows"][-1]["episodes"] == 1 and len(doc["skipped"]) == 2
    before = (ds / "ep.mcap").read_bytes()
    for argv in (["summary", str(ds), "--json", str(ds / "ep.mcap")],  # a recording was overwritten
                 ["summary", str(ds), "--json", str(tmp_path)],  # IsADirectoryError after the work
                 ["evaluate", str(ds), "--model", str(episode["model"]), "--json", str(episode["model"])]):
        assert dataset_main(argv) == 2
        _one_line_error(capsys.readouterr().err, "hdlrm-dataset: error: --json ")
    assert (ds / "ep.mcap").read_bytes() == before
    (ds / "ep.mcap").unlink()
    assert dataset_main(["summary", str(ds)]) == 2
    _one_line_error(capsys.readouterr().err, "is an episode recording")

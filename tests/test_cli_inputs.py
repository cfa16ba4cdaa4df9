"""Bad inputs to the commands other than hdlrm-eval (stop-15 review, /work/notes/s15/cli_matrix.md): each case
here used to end in a traceback, in the wrong exit code, in a run on nonsense values, or in an input file
overwritten by an output. Now: one line on stderr, exit 2 before anything runs, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers.odrive_node import FakeODrives, fresh_channel
from helpers.onnx_policy import write_policy

from hdlrm.runtime import cli as runtime_cli
from hdlrm.runtime.cli_common import check_output_path
from hdlrm.runtime.contract.errors import ConfigError


def _one_line_error(err: str, *needles: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if "pybullet build time" not in ln]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]


# --- the shared output-path check -----------------------------------------------------------------------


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


def test_runtime_zenoh_config_that_is_a_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = write_policy(tmp_path / "p.onnx")
    assert runtime_cli.main(["--model", str(model), "--zenoh-config", str(tmp_path)]) == 2
    _one_line_error(capsys.readouterr().err, "is a directory")  # was "does not exist"

"""hdlrm-eval's handling of bad command lines and output paths (found by the stop-14 smoke audit): each one
used to end in a traceback (exit 1) after the whole evaluation, or run silently on training scenarios; now
it is one line on stderr and exit 2 before anything runs. Also the table shows overridden labels whole."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest

from hdlrm.sim_bridge.evaluation.cli import main as eval_main
from hdlrm.sim_bridge.fast.vec_env import MAX_EVAL_SEED
from hdlrm.sim_bridge.task.metrics import format_table
from hdlrm.sim_bridge.worlds import EVAL_SEED_OFFSET

FAST = ["--policy", "greedy", "--env-type", "semi", "--episodes", "1", "--no-progress"]


@pytest.mark.parametrize("backend", ["fast", "pybullet", "loop"])
@pytest.mark.parametrize("extra, message", [
    (["--seed", "-5"], "--seed must be >= 0"),  # fast: numpy ValueError; pybullet: ran training seeds 999995..
    (["--seed", str(2**64)], "--seed must be <= 2**62"),  # OverflowError in the int64 scenario-seed arrays
    (["--n-envs", "0"], "--n-envs must be >= 1"),  # ValueError from VecNavSim
])
def test_bad_seed_and_n_envs_exit_2_before_running(backend: str, extra: list[str], message: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert eval_main([*FAST, "--backend", backend, *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_the_largest_seed_still_runs(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    argv = [*FAST, "--episodes", "2", "--n-envs", "2", "--seed", str(MAX_EVAL_SEED), "--json", str(out)]
    assert eval_main(argv) == 0  # the sim's auto-reset starts scenarios past the last one: they fit too
    seeds = [r["seed"] for r in json.loads(out.read_text())[0]["records"]]
    assert seeds == [EVAL_SEED_OFFSET + MAX_EVAL_SEED, EVAL_SEED_OFFSET + MAX_EVAL_SEED + 1]
    assert eval_main([*FAST, "--seed", str(MAX_EVAL_SEED + 1)]) == 2


def test_output_paths_that_cannot_be_written_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert eval_main([*FAST, "--json", str(tmp_path)]) == 2  # was IsADirectoryError after the run
    assert eval_main([*FAST, "--plot", str(tmp_path)]) == 2
    a_file = tmp_path / "f.txt"
    a_file.write_text("x")
    assert eval_main([*FAST, "--backend", "loop", "--record", str(a_file)]) == 2  # was FileExistsError
    err = capsys.readouterr().err
    assert err.count("is a directory") == 2 and "is a file" in err and "Traceback" not in err


def test_plot_into_a_new_folder_is_made_like_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plot = tmp_path / "new" / "p.png"
    assert eval_main([*FAST, "--plot", str(plot), "--json", "-"]) == 0  # --plot was FileNotFoundError
    assert plot.stat().st_size > 0
    out = capsys.readouterr()
    assert json.loads(out.out)[0]["episodes"] == 1  # stdout is the JSON alone (the plot's line was appended)
    assert "trajectories written to" in out.err


def test_loop_backend_refuses_world_overrides_as_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("pybullet")
    argv = ["--policy", "greedy", "--env-type", "circle_crossing", "--episodes", "1", "--no-progress",
            "--backend", "loop", "--humans", "3"]
    assert eval_main(argv) == 2  # was 1 (SimError): an unsupported request, nothing failed
    assert "own configs" in capsys.readouterr().err


def _row(policy: str, env_type: str) -> dict[str, object]:
    return {"policy": policy, "env_type": env_type, "episodes": 3, "success_rate": 0.5, "path_efficiency": 0.9,
            "collision_rate_frames": 0.01, "energy_j": 30.0, "collision_rate_episodes": 0.25, "timeout_rate": 0.25,
            "spl": 0.45, "time_to_goal_s": 12.0}


def test_table_shows_long_labels_and_crowd_env_names_whole() -> None:
    short = format_table([_row("dwa", "semi")]).splitlines()
    assert short[0].startswith(f"{'policy':<14} {'env':<11} {'eps':>5}")  # short rows: the widths as before
    assert short[2].startswith(f"{'dwa':<14} {'semi':<11} {3:>5}")
    rows = [_row("policy+shield n=20 aw=0.5", "circle_crossing"), _row("policy+shield n=20 aw=1.0", "semi")]
    lines = format_table(rows).splitlines()
    assert lines[2].startswith("policy+shield n=20 aw=0.5 circle_crossing     3")
    assert lines[3].startswith("policy+shield n=20 aw=1.0 semi                3")
    assert len({line.index("eps") if i == 0 else None for i, line in enumerate(lines)} - {None}) == 1
    assert lines[0].index("SR%") + 3 == lines[2].index("50.0") + 4 == lines[3].index("50.0") + 4


@pytest.mark.parametrize("backend", ["pybullet", "loop"])
def test_lookahead_reaches_the_pybullet_and_loop_backends(backend: str, tmp_path: Path) -> None:
    """--lookahead used to reach only the fast backend: pybullet/loop ran 1.5 m whatever was asked."""
    pytest.importorskip("pybullet")

    def path_lengths(*extra: str) -> list[float]:
        out = tmp_path / f"{backend}{'_'.join(extra)}.json"
        argv = ["--policy", "greedy", "--env-type", "maze", "--episodes", "1", "--seed", "7", "--no-progress",
                "--backend", backend, "--guidance", "map", "--json", str(out), *extra]
        assert eval_main(argv) == 0
        return [r["path_length"] for r in json.loads(out.read_text())[0]["records"]]

    default = path_lengths()
    assert path_lengths("--lookahead", "1.5") == default  # the default is what ran before
    assert path_lengths("--lookahead", "0.5") != default


@pytest.mark.parametrize("backend", ["fast", "pybullet"])
def test_a_saturated_crowd_circle_is_reported(backend: str, capsys: pytest.CaptureFixture[str]) -> None:
    """--humans 30 in circle_crossing places about 21 people (the placement gives up): say so, once."""
    if backend == "pybullet":
        pytest.importorskip("pybullet")
    argv = ["--policy", "greedy", "--env-type", "circle_crossing", "--episodes", "2", "--seed", "7",
            "--no-progress", "--backend", backend, "--humans"]
    assert eval_main([*argv, "5"]) == 0
    assert "fewer people" not in capsys.readouterr().err
    assert eval_main([*argv, "30"]) == 0  # main's logging handler writes to the (captured) stderr
    err = capsys.readouterr().err
    assert err.count("WARNING") == 1 and "2 of 2 scenarios hold fewer people than the 30 asked for" in err


def test_lookahead_without_guidance_is_reported(capsys: pytest.CaptureFixture[str]) -> None:
    assert eval_main([*FAST, "--lookahead", "3"]) == 0  # it used to be ignored without a word
    assert "--lookahead 3.0 has no effect without --guidance" in capsys.readouterr().err
    assert eval_main([*FAST, "--lookahead", "3", "--guidance", "map"]) == 0
    assert "no effect" not in capsys.readouterr().err


def test_a_ray_address_nobody_answers_at_fails_at_once(capsys: pytest.CaptureFixture[str]) -> None:
    """ray.init retried such an address for minutes (killed at 90 s in the audit): now one line, exit 1."""
    pytest.importorskip("ray")
    from hdlrm.sim_bridge.evaluation.distributed import check_reachable

    with socket.socket() as listening:
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        check_reachable(f"127.0.0.1:{listening.getsockname()[1]}")  # answers: no error
        check_reachable(f"ray://127.0.0.1:{listening.getsockname()[1]}")
    with socket.socket() as closed:
        closed.bind(("127.0.0.1", 0))
        port = closed.getsockname()[1]  # bound, never listening: connections are refused
        assert eval_main([*FAST, "--ray", f"127.0.0.1:{port}"]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"hdlrm-eval: no Ray cluster answers at 127.0.0.1:{port}") and "Traceback" not in err

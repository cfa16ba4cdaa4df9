from __future__ import annotations

import json

from hdlrm.training.report import main


def test_table2_markdown(tmp_path, capsys):
    rows = [
        {
            "policy": "p",
            "env_type": t,
            "seed": 0,
            "episodes": 10,
            "success_rate": sr,
            "collision_rate_episodes": 0.1,
            "collision_rate_frames": 0.02,
            "timeout_rate": 0.0,
            "path_efficiency": 0.8,
            "spl": 0.7,
            "energy_j": 30.0,
            "time_to_goal_s": 12.0,
        }
        for t, sr in (("structured", 0.9), ("semi", 0.8), ("dynamic", 0.7))
    ]
    f = tmp_path / "e.json"
    f.write_text(json.dumps(rows))
    assert main([f"HDLRM={f}"]) == 0
    out = capsys.readouterr().out
    assert "| HDLRM | Structured indoor (n=10) | 90.0 | 0.80 | 2.00 | 30.0 |" in out
    assert "| HDLRM | **Average** | 80.0 |" in out


def _rows(sr: float) -> list[dict]:
    keys = ("collision_rate_episodes", "collision_rate_frames", "timeout_rate", "path_efficiency", "spl", "energy_j")
    return [{"env_type": t, "success_rate": sr, **{k: 0.5 for k in keys}} for t in ("structured", "semi", "dynamic")]


def test_seeds_mean_std(tmp_path, capsys):
    files = []
    for i, sr in enumerate((0.8, 0.9, 1.0)):
        f = tmp_path / f"s{i}.json"
        f.write_text(json.dumps(_rows(sr)))
        files.append(str(f))
    assert main(["--seeds", "HDLRM=" + "+".join(files)]) == 0
    out = capsys.readouterr().out
    assert "| HDLRM | 3 | 90.0 ± 10.0 | 0.50 ± 0.00 |" in out


def test_missing_file_is_an_error(tmp_path, capsys):
    assert main([f"X={tmp_path / 'nope.json'}"]) == 2
    assert "cannot read" in capsys.readouterr().err

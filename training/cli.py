"""`hdlrm-train`: train an HDLRM policy on the fast simulator.

Exit codes: 0 done (or stopped by SIGINT/SIGTERM after writing a checkpoint), 1 training failure,
2 bad config or arguments (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import sys
import time
from pathlib import Path
from typing import Any

from hdlrm.runtime.cli_common import add_common_arguments, configure_logging, missing_extra
from hdlrm.runtime.contract.errors import EXIT_BAD_INPUT, HdlrmError, exit_code, one_line
from hdlrm.training.config import ConfigError, HDLRMConfig, parse_override


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="hdlrm-train",
        description="Train an HDLRM CNN-DQN policy on the fast vectorised simulator.",
        epilog="Export the result with: hdlrm-export RUN/checkpoints/best.pt --out policy.onnx",
    )
    ap.add_argument("--config", help="TOML config (e.g. training/configs/hdlrm.toml); with --resume the run's own")
    ap.add_argument("--out", required=True, help="run directory (CSV, TensorBoard, checkpoints)")
    ap.add_argument("--seed", type=int, help="override the config's seed (< 1_000_000)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override any config field, TOML syntax (repeatable), e.g. --set total_steps=20000")
    ap.add_argument("--resume", action="store_true",
                    help="continue RUN from RUN/checkpoints/latest.pt with RUN/config.toml")
    ap.add_argument("--change-config", action="store_true",
                    help="with --resume: apply --config/--set/--seed on top of the run's config (recorded)")
    ap.add_argument("--seeds", metavar="LIST", help="train one run per seed, e.g. 0-4 or 0,2,5: OUT/s<seed>, "
                    "plus OUT/seeds.md")
    ap.add_argument("--sweep", metavar="TOML", help="with --seeds: a [grid] of config values; one run per point "
                    "and seed in OUT/<point>/s<seed>")
    ap.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                    help="with --seeds: run them as Ray tasks (no value = a local Ray; 'auto' or HOST:PORT = "
                         "a cluster; pip install 'hdlrm[cluster]')")
    ap.add_argument("--plot", action="store_true", help="write RUN/curves.png when done")
    ap.add_argument("--no-tensorboard", action="store_true", help="skip TensorBoard event files")
    ap.add_argument("--no-progress", "--quiet-progress", dest="no_progress", action="store_true",
                    help="no progress output")
    add_common_arguments(ap)
    return ap


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    overrides = dict(parse_override(s) for s in args.set)
    if args.seed is not None:
        overrides["seed"] = args.seed
    return overrides


def _resume_config(args: argparse.Namespace, out: Path) -> tuple[HDLRMConfig, list[str]]:
    """The run's saved config; changed only with --change-config, and then every change is listed."""
    saved = out / "config.toml"
    if not saved.is_file():
        raise ConfigError(f"--resume: {saved} not found (is {out} a run directory?)")
    latest = out / "checkpoints" / "latest.pt"
    if not latest.is_file():  # training used to start again from step 0 and truncate progress.csv
        raise ConfigError(f"--resume: {latest} not found: nothing to continue (drop --resume to start afresh)")
    asked = bool(args.config or args.set or args.seed is not None)
    if asked and not args.change_config:
        raise ConfigError("--resume continues with the run's saved config; add --change-config to change it "
                          "with --config/--set/--seed")
    cfg = HDLRMConfig.from_toml(saved)
    if not asked:
        return cfg, []
    new = HDLRMConfig.from_toml(args.config or saved, _overrides(args))
    before, after = cfg.to_dict(), new.to_dict()
    changes = [f"{k}: {before.get(k)!r} -> {after[k]!r}" for k in after if before.get(k) != after[k]]
    return new, changes


def _train_seeds(args: argparse.Namespace) -> int:
    from hdlrm.training import scale_out

    if not args.config:
        raise ConfigError("--seeds needs --config")
    if args.resume or args.set or args.seed is not None:
        raise ConfigError("--seeds takes the seeds from the list; put other changes in the config or --sweep")
    seeds = scale_out.parse_seeds(args.seeds)
    specs = scale_out.plan(args.config, args.out, seeds, args.sweep, tensorboard=not args.no_tensorboard)
    for spec in specs:  # every point, not only the first: a bad value in the grid's 2nd point ran the 1st
        HDLRMConfig.from_toml(args.config, {**spec.overrides, "seed": spec.seed}).validate()
    print(f"hdlrm-train: {len(specs)} runs ({'Ray ' + args.ray if args.ray else 'in this process'})",
          file=sys.stderr)
    rows = scale_out.run_all(specs, args.ray)
    if len(rows) < len(specs) or any(r.get("interrupted") for r in rows):
        # no seeds.md: a table over unfinished runs would look like the result
        print(f"hdlrm-train: stopped: {sum(not r.get('interrupted') for r in rows)} of {len(specs)} runs "
              f"finished; continue one with hdlrm-train --out RUN --resume", file=sys.stderr)
        return 0
    print(scale_out.write_table(args.out, rows), end="")
    return 0


def run_dir_check(out: Path) -> None:
    """--out must be (or become) a writable folder: a file there, a file on its path or a read-only folder
    was a traceback after the config had been read (FileExistsError / NotADirectoryError / PermissionError)."""
    for p in (out, *out.parents):
        if p.exists():
            if not p.is_dir():
                raise ConfigError(f"--out {out}: {p} is a file, not a run folder")
            if not os.access(p, os.W_OK | os.X_OK):  # was a PermissionError traceback from mkdir
                raise ConfigError(f"--out {out}: folder {p} is not writable")
            return


def train_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    configure_logging(args)
    try:
        run_dir_check(Path(args.out))
        if args.seeds:
            return _train_seeds(args)
        if args.sweep or args.ray:
            raise ConfigError("--sweep and --ray go with --seeds")
        if args.change_config and not args.resume:  # was ignored: a fresh run trained
            raise ConfigError("--change-config goes with --resume")
        out = Path(args.out)
        changes: list[str] = []
        if args.resume:
            cfg, changes = _resume_config(args, out)
        else:
            if not args.config:
                raise ConfigError("--config is required (or --resume an existing run)")
            cfg = HDLRMConfig.from_toml(args.config, _overrides(args))
            if (out / "checkpoints" / "latest.pt").exists():
                raise ConfigError(f"{out} already holds a run (use --resume or another --out)")
        cfg.validate()
    except ConfigError as e:
        print(f"hdlrm-train: error: {one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except HdlrmError as e:
        print(f"hdlrm-train: error: {one_line(e)}", file=sys.stderr)
        return exit_code(e)
    except ModuleNotFoundError as e:
        hint = missing_extra(e)
        if hint is None:
            raise
        print(f"hdlrm-train: error: {hint}", file=sys.stderr)
        return EXIT_BAD_INPUT

    from hdlrm.training.trainer import Trainer, describe, git_commit

    prov: dict[str, Any] = {
        "command": "hdlrm-train " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])),
        "config_file": str(args.config or out / "config.toml"),
        "git_commit": git_commit(),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if changes:
        prov["config_changes"] = changes
        with open(out / "config_changes.log", "a") as f:
            f.write(json.dumps({"utc": prov["started_utc"], "changes": changes, "command": prov["command"]}) + "\n")
        print(f"hdlrm-train: resuming with changed config: {'; '.join(changes)}", file=sys.stderr)
    print(describe(cfg), file=sys.stderr)
    try:
        trainer = Trainer(cfg, out, provenance=prov, tensorboard=not args.no_tensorboard,
                          progress=not args.no_progress)
    except HdlrmError as e:  # e.g. init_weights that is no checkpoint (a ConfigError traceback before)
        print(f"hdlrm-train: error: {one_line(e)}", file=sys.stderr)
        return exit_code(e)

    def _stop(signum: int, _frame: Any) -> None:
        trainer.stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        st = trainer.train(resume=args.resume)
    except HdlrmError as e:  # a --resume checkpoint that does not load (nothing written yet): exit 2
        print(f"hdlrm-train: error: {one_line(e)}", file=sys.stderr)
        return exit_code(e)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if trainer.interrupted:
        print(f"hdlrm-train: stopped at step {st.step}: checkpoint {out / 'checkpoints' / 'latest.pt'} "
              f"(continue with: hdlrm-train --out {out} --resume)", file=sys.stderr)
        return 0
    print(
        f"done: {st.step} env steps, {st.episodes} episodes, {st.wall_s:.0f} s wall, best validation SR "
        f"{st.best_sr:.3f} -> {out / 'checkpoints' / 'best.pt'}",
        file=sys.stderr,
    )
    if args.plot:
        from hdlrm.training.plotting import plot_run

        print(f"curves: {plot_run(out)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(train_main())

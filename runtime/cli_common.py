"""What every hdlrm command shares: ``--version``, ``--log-level`` / ``-v`` / ``-q``, timestamped log lines,
``--json -`` meaning standard output, progress that only animates on a terminal, and a one-line hint when
an optional extra is missing.

Exit codes, the same for every command (``hdlrm.runtime.contract.errors.exit_code`` maps the error tree):
0 success / clean stop, 1 runtime or export failure, 2 bad input, config or model (before any CAN frame).
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any, TextIO

from hdlrm.runtime.contract.errors import ConfigError

LOG_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s"
LOG_DATEFMT = "%Y-%m-%dT%H:%M:%S"
LEVELS = ("debug", "info", "warning", "error")

#: Which extra brings which top-level module (for the hint when it is missing).
EXTRA_OF = {
    "pybullet": "sim", "gymnasium": "sim", "matplotlib": "sim", "tqdm": "sim",
    "torch": "train", "onnx": "train", "tensorboard": "train",
    "mcap": "record", "mcap_ros2": "record", "stable_baselines3": "sb3", "ray": "cluster",
    "cryptography": "secure",
}


def version() -> str:
    try:
        return metadata.version("hdlrm")
    except metadata.PackageNotFoundError:  # running from a source tree without an install
        return "0+unknown"


def add_common_arguments(parser: argparse.ArgumentParser, compact: bool = False) -> None:
    """``--version``, ``--log-level`` and the ``-v`` / ``-q`` shorthands (``compact``: the shorthands are
    named in ``--log-level``'s help instead of lines of their own, for a --help that must fit one screen)."""
    parser.add_argument("--version", action="version", version=f"%(prog)s (hdlrm) {version()}")
    g: Any = parser if compact else parser.add_argument_group("logging")
    g.add_argument("--log-level", choices=LEVELS, default=None, metavar="LEVEL",
                   help="debug|info|warning|error (default info)" + ("; -v debug, -q warning" if compact else ""))
    g.add_argument("-v", "--verbose", action="store_const", const="debug", dest="log_level",
                   help=argparse.SUPPRESS if compact else "same as --log-level debug")
    g.add_argument("-q", "--quiet", action="store_const", const="warning", dest="log_level",
                   help=argparse.SUPPRESS if compact else "same as --log-level warning")


def configure_logging(args: argparse.Namespace | None = None, default: str = "info") -> None:
    """Timestamped lines on stderr at the chosen level (idempotent: replaces earlier handlers)."""
    level = getattr(args, "log_level", None) or default
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(LOG_FORMAT, LOG_DATEFMT))
    root.addHandler(handler)
    root.setLevel(level.upper())


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist: the same file only if the paths resolve alike
        return a.resolve() == b.resolve()


def check_output_path(dest: str | Path | None, flag: str, inputs: Iterable[str | Path | None] = (),
                      *, make_parent: bool = True) -> None:
    """Refuse an output file before anything runs (ConfigError, exit 2), instead of failing after the work
    or destroying what the command reads: ``dest`` is a directory, a folder on its path is a file, a folder
    is not writable, or it is one of ``inputs`` (the model, config, recording or checkpoint of the same
    command, which writing would overwrite). With ``make_parent`` False (a service's log or recording) a
    folder that does not exist is refused too; otherwise the writer makes it. None and ``-`` (standard
    output) pass."""
    if dest is None or str(dest) in ("", "-"):
        return
    p = Path(dest)
    if p.is_dir():
        raise ConfigError(f"{flag} {p} is a directory, not a file")
    folder = p.parent
    while not folder.exists() and folder != folder.parent:
        if not make_parent:
            raise ConfigError(f"{flag} {p}: folder {p.parent} does not exist")
        folder = folder.parent
    if not folder.is_dir():
        raise ConfigError(f"{flag} {p}: {folder} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {p}: folder {folder} is not writable")
    for source in inputs:
        if source is not None and str(source) not in ("", "-") and _same_file(p, Path(source)):
            raise ConfigError(f"{flag} {p} is also this command's input {source}: writing would overwrite it")


def write_json(dest: str | Path, doc: Any) -> None:
    """Write ``doc`` as indented JSON to a file, or to standard output when ``dest`` is ``-``."""
    text = json.dumps(doc, indent=2, sort_keys=False) + "\n"
    if str(dest) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    p = Path(dest)
    if p.parent != Path(""):
        p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


def missing_extra(e: ModuleNotFoundError) -> str | None:
    """One line naming the extra to install for a missing optional module, or None if it is not optional."""
    top = (e.name or "").split(".")[0]
    extra = EXTRA_OF.get(top)
    if extra is None:
        return None
    return f"this command needs the '{extra}' extra ({top} is not installed): pip install 'hdlrm[{extra}]'"


def run_entry(target: str, argv: Sequence[str] | None, prog: str) -> int:
    """Import ``module:function`` and call it with ``argv``; a missing optional extra becomes one line
    naming the extra to install and exit 2 instead of a traceback (console scripts point here, so a core-only
    install's ``hdlrm-sim`` says what to install). Ctrl-C that the command does not handle itself (hdlrm-train
    checkpoints and exits 0; hdlrm-sim stops cleanly) is one line and exit 1: no result was produced."""
    module, func = target.split(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        hint = missing_extra(e)
        if hint is None:
            raise
        print(f"{prog}: error: {hint}", file=sys.stderr)
        return 2
    try:
        return int(getattr(mod, func)(argv) or 0)
    except KeyboardInterrupt:  # Ctrl-C in a command without its own SIGINT handling: one line, no traceback
        print(f"{prog}: interrupted", file=sys.stderr)
        return 1


class Progress:
    """A progress bar on a terminal (tqdm); elsewhere (journald, CI logs) one plain line every ``every_s``.

    Carriage-return updates in a log file are noise, so a non-terminal stream never gets them.
    """

    def __init__(self, total: int, desc: str, unit: str = "it", stream: TextIO | None = None,
                 every_s: float = 10.0, disable: bool = False):
        self.total, self.desc, self.unit, self.every_s = total, desc, unit, every_s
        self.stream = stream or sys.stderr
        self.n = 0
        self._t0 = self._last = time.monotonic()
        self._bar: Any = None
        self._disabled = disable
        self._postfix = ""
        if not disable and self.stream.isatty():
            try:
                from tqdm import tqdm

                self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream)
            except ModuleNotFoundError:
                pass

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._bar is not None:
            self._bar.update(n)
            return
        now = time.monotonic()
        if not self._disabled and (now - self._last >= self.every_s or self.n >= self.total):
            self._last = now
            self._line(now)

    def set_postfix_str(self, text: str) -> None:
        self._postfix = text
        if self._bar is not None:
            self._bar.set_postfix_str(text)

    def write(self, text: str) -> None:
        """A line that does not break the bar."""
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def _line(self, now: float) -> None:
        pct = 100.0 * self.n / self.total if self.total else 100.0
        rate = self.n / max(now - self._t0, 1e-9)
        extra = f" {self._postfix}" if self._postfix else ""
        print(f"{self.desc}: {self.n}/{self.total} {self.unit} ({pct:.0f} %, {rate:.1f} {self.unit}/s){extra}",
              file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[int]:  # pragma: no cover - convenience
        yield from range(self.total)

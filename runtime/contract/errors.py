"""The project's error tree and one-line error text.

Every exception the project raises derives from :class:`HdlrmError`; each family below names one kind of
failure, so a CLI maps an error to its documented exit code with :func:`exit_code` instead of catching a list
of unrelated types. Families keep ``ValueError``/``RuntimeError`` as a second base where callers (and
third-party code such as argparse type converters) catch those, so adopting the tree changes no behaviour.

Library exceptions (ONNX Runtime, python-can, tomllib) often span several lines; an operator reading
``journalctl`` or the status JSON needs the whole reason on one line: :func:`one_line` / :func:`describe`.

Exit codes (every ``hdlrm-*`` CLI):

* ``EXIT_OK`` (0) clean stop;
* ``EXIT_FAILURE`` (1) a failure while running (transport, simulator, export);
* ``EXIT_BAD_INPUT`` (2) bad input, configuration or model, found before any CAN frame is sent.
"""

from __future__ import annotations

import re

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2


class HdlrmError(Exception):
    """Root of every error the project raises; its text is one line (see :func:`one_line`)."""

    #: exit status a CLI returns when this error ends it (see :func:`exit_code`)
    exit_status: int = EXIT_FAILURE


class ConfigError(HdlrmError, ValueError):
    """A configuration file, override or CLI value is invalid (unknown key, wrong type, out of range)."""

    exit_status = EXIT_BAD_INPUT


class ModelError(HdlrmError):
    """A model file or its metadata cannot be used (family for :class:`MetadataError`, ``PolicyLoadError``)."""

    exit_status = EXIT_BAD_INPUT


class DecodeError(HdlrmError, ValueError):
    """Bytes off the wire do not decode (CDR, ROS 2 messages, attachments, ODrive CAN frames)."""

    exit_status = EXIT_FAILURE


class TransportError(HdlrmError, RuntimeError):
    """The message transport failed or was closed underneath a reader."""

    exit_status = EXIT_FAILURE


class ExportError(HdlrmError, RuntimeError):
    """Exporting a trained network to ONNX failed (tracing, metadata or the parity check)."""

    exit_status = EXIT_FAILURE


class ExportInputError(ExportError, ModelError):
    """What hdlrm-export was handed cannot be exported (no checkpoint, not a checkpoint or an ONNX model, a
    model for another task, bad arguments): bad input, found before anything is written."""

    exit_status = EXIT_BAD_INPUT


class SimError(HdlrmError, RuntimeError):
    """A simulator or evaluation backend failed, or is unavailable for the request."""

    exit_status = EXIT_FAILURE


class RegistryError(HdlrmError, ValueError):
    """A name looked up in a plugin registry (``hdlrm.policies``, ``hdlrm.motor_drivers`` ...) is unknown."""

    exit_status = EXIT_BAD_INPUT


def exit_code(e: BaseException) -> int:
    """The documented CLI exit status for ``e``: its family's ``exit_status``; 1 for anything foreign."""
    if isinstance(e, HdlrmError):
        return e.exit_status
    return EXIT_FAILURE


def one_line(text: object, limit: int | None = None) -> str:
    """``str(text)`` with every run of white space (newlines included) folded to one space.

    With ``limit``, a longer result is cut to ``limit`` characters ending in "...".
    """
    s = " ".join(str(text).split())
    if limit is None or len(s) <= limit:
        return s
    return s[: limit - 3] + "..."


_SOURCE_PATH = re.compile(r"\s*\bat (?:/|[A-Za-z]:\\)\S+?\.(?:rs|py|c|cc|cpp|h|hpp):\d+(?::\d+)?\.?")


def strip_source_paths(text: object) -> str:
    """``text`` without the "at /path/to/file.rs:61." source locations libraries (zenoh's Rust core)
    append to their messages: an operator needs the reason, not the library's build directory."""
    return one_line(_SOURCE_PATH.sub("", str(text)))


def describe(e: BaseException, limit: int | None = None) -> str:
    """``"TypeName: message"`` on one line (for errors whose type says as much as the text)."""
    return one_line(f"{type(e).__name__}: {e}", limit)

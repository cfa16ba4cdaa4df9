"""MCAP files through the ``mcap`` library: the recorder's sink and a reader that survives a cut-off file.

This is the only module of ``hdlrm.runtime`` that touches ``mcap``, and only inside functions: the core
install (``pip install hdlrm``) has no mcap, and importing the runtime never loads it. ``--record`` needs
the ``record`` extra (``pip install 'hdlrm[record]'``); without it :func:`mcap_sink_factory` raises
:class:`RecordingError` with that hint, before the robot moves.

Reading: an intact file is read through its summary (index, statistics). A file whose end is missing
(power cut, ``kill -9``, a full disk) has no footer; then the records are streamed from the start and
everything up to the last complete chunk is returned (``RecordedFile.truncated`` says so). A smaller
``chunk_size`` loses less at a cut.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hdlrm.runtime.recording.recorder import RecordingError, RecordSink, SinkFactory, split_files
from hdlrm.runtime.recording.schemas import METADATA_NAME, PROFILE, ChannelSpec

#: chunk size of recordings: ~0.1 s of a 30 Hz LiDAR + decisions + CAN per chunk, so a cut loses little
DEFAULT_CHUNK_BYTES = 256 * 1024
INSTALL_HINT = "recording needs the 'record' extra: pip install 'hdlrm[record]'"


def _library() -> str:
    try:
        from importlib.metadata import version

        return f"hdlrm {version('hdlrm')}"
    except Exception:  # noqa: BLE001 - a source tree without metadata
        return "hdlrm"


class McapSink:
    """One MCAP file: ``ros2`` profile, zstd-compressed chunks, full index and statistics."""

    def __init__(self, path: str | Path, metadata: Mapping[str, str], *, chunk_size: int = DEFAULT_CHUNK_BYTES):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        try:
            self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._w.start(profile=PROFILE, library=_library())
            self._w.add_metadata(METADATA_NAME, dict(metadata))
            self._f.flush()  # header and context on disk now: an unwritable/full disk shows at once
        except BaseException:
            self._f.close()
            raise
        self._ids: dict[ChannelSpec, int] = {}
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._seq: dict[int, int] = {}
        self._closed = False

    def _channel_id(self, ch: ChannelSpec) -> int:
        cid = self._ids.get(ch)
        if cid is None:
            skey = (ch.schema_name, ch.schema_encoding, ch.schema_data)
            sid = 0 if not ch.schema_name else self._schemas.get(skey)  # 0: no schema
            if sid is None:
                sid = self._w.register_schema(name=ch.schema_name, encoding=ch.schema_encoding, data=ch.schema_data)
                self._schemas[skey] = sid
            cid = self._w.register_channel(
                topic=ch.topic, message_encoding=ch.message_encoding, schema_id=sid, metadata=dict(ch.metadata)
            )
            self._ids[ch] = cid
        return cid

    def write(self, channel: ChannelSpec, log_time_ns: int, data: bytes) -> None:
        cid = self._channel_id(channel)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._w.add_message(channel_id=cid, log_time=log_time_ns, data=data, publish_time=log_time_ns, sequence=seq)

    def size(self) -> int:
        return self._f.tell() if not self._f.closed else self.path.stat().st_size

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._w.finish()  # type: ignore[no-untyped-call]
        finally:
            self._f.close()


def mcap_sink_factory(chunk_size: int = DEFAULT_CHUNK_BYTES) -> SinkFactory:
    """A :data:`SinkFactory` for :class:`Recorder`; raises :class:`RecordingError` without the mcap extra."""
    try:
        import mcap.writer  # noqa: F401
    except ImportError:
        raise RecordingError(INSTALL_HINT) from None

    def factory(path: Path, metadata: Mapping[str, str]) -> RecordSink:
        return McapSink(path, metadata, chunk_size=chunk_size)

    return factory


# --- reading ---------------------------------------------------------------------------------------------
@dataclass
class RecordedMessage:
    topic: str
    schema_name: str
    message_encoding: str
    log_time_ns: int
    data: bytes

    def json(self) -> Any:
        return json.loads(self.data)


@dataclass
class RecordedFile:
    path: str
    metadata: dict[str, str] = field(default_factory=dict)
    messages: list[RecordedMessage] = field(default_factory=list)
    truncated: bool = False
    error: str | None = None  # why reading stopped early (truncated files)


def read_file(path: str | Path, topics: Iterable[str] | None = None, *, in_file_order: bool = False) -> RecordedFile:
    """All messages of one file in log-time order (optionally only ``topics``), tolerating a missing end.
    ``in_file_order``: in the order they were written instead (for one channel: the order of the taps)."""
    from mcap.reader import make_reader

    want = None if topics is None else set(topics)
    out = RecordedFile(str(path))
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise ValueError("no summary section")
            for rec in reader.iter_metadata():
                if rec.name == METADATA_NAME:
                    out.metadata = dict(rec.metadata)
            for schema, channel, msg in reader.iter_messages(
                topics=None if want is None else sorted(want), log_time_order=not in_file_order
            ):
                out.messages.append(
                    RecordedMessage(channel.topic, schema.name if schema else "", channel.message_encoding,
                                    msg.log_time, bytes(msg.data))
                )
            return out
        except Exception:  # noqa: BLE001 - no (valid) footer: fall back to streaming from the start
            pass
    out.messages.clear()
    out.truncated = True
    _salvage(path, want, out)
    if not in_file_order:
        out.messages.sort(key=lambda r: r.log_time_ns)  # stable: equal times keep file order
    return out


def _salvage(path: str | Path, want: set[str] | None, out: RecordedFile) -> None:
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                    out.metadata = dict(rec.metadata)
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or (want is not None and ch.topic not in want):
                        continue
                    sc = schemas.get(ch.schema_id)
                    out.messages.append(
                        RecordedMessage(ch.topic, sc.name if sc else "", ch.message_encoding, rec.log_time,
                                        bytes(rec.data))
                    )
        except Exception as e:  # noqa: BLE001 - the cut: everything before it is kept
            out.error = f"{type(e).__name__}: {e}"


def recording_files(path: str | Path) -> list[Path]:
    """``path`` itself, or the split files ``<stem>_<i>.mcap`` of a rotated recording, in order."""
    p = Path(path)
    if p.is_file():
        return [p]
    parts = split_files(p)
    if not parts:
        raise FileNotFoundError(f"no recording at {p} (nor split files {p.stem}_N{p.suffix})")
    return parts


def read_recording(paths: Iterable[str | Path], topics: Iterable[str] | None = None) -> Iterator[RecordedFile]:
    """Every file of one or more recordings (split files expanded), in order."""
    for p in paths:
        for f in recording_files(p):
            yield read_file(f, topics)

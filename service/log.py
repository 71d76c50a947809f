"""MCAP logs per the contract: one JSON message per MCAP message on channel ``<topic>``.

``LogWriter`` records what the service receives (and its estimates);
``read_log`` gives the messages back, raw, in ``log_time`` order, so that the
batch solve feeds the estimator exactly what the live run saw. Validation is
not done here: a bad message in a log is counted by the estimator like a bad
message on the wire.

A log whose writer was killed (no summary, no footer, a torn last record) is
still read: every message in its complete chunks comes back, with one warning.
Every chunk's CRC is checked: a corrupt chunk is reported in one line and
skipped, the others' messages come back; nothing but ``LogError`` is raised,
whatever the bytes.
"""

from __future__ import annotations

import io
import json
import logging
import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, NamedTuple

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata
from mcap.summary import Summary

from eyesync.factors.errors import EyesyncError
from eyesync.service.foxglove import CHANNELS as FOXGLOVE_CHANNELS
from eyesync.service.messages import SCHEMAS, TOPICS

logger = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
MAGIC_SIZE = len(MCAP_MAGIC)
SETUP_TOPIC = "setup"
# Every channel a log may carry: the contract's topics and, next to ``estimate``, its Foxglove views
# (service/foxglove.py). ``read_log`` returns the estimator's inputs only.
LOGGED_SCHEMAS: dict[str, tuple[str, dict]] = {**SCHEMAS, **FOXGLOVE_CHANNELS}
SETUP_METADATA_NAME = "setup"
SETUP_METADATA_KEY = "json"
# Small enough that a killed writer loses at most a few seconds of joint
# states (~40 kB/s at 250 Hz), large enough for zstd to compress well.
DEFAULT_CHUNK_SIZE = 256 * 1024


class LogError(EyesyncError):
    """A log that cannot be written or read."""


class LogRecord(NamedTuple):
    """One message of a log (a named tuple: a 10-minute log holds ~180k of them, a frozen dataclass
    costs ~1 us more each to make).

    Attributes
    ----------
    topic : str
        Contract topic (the MCAP channel topic), e.g. ``"joint_states"``.
    log_time_ns : int
        When the message was received (ns since the epoch).
    data : bytes
        The JSON payload as it was logged, not validated.
    """

    topic: str
    log_time_ns: int
    data: bytes


# ----------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------


def _payload_bytes(topic: str, payload: dict | bytes | str) -> bytes:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return bytes(payload)
    if isinstance(payload, str):
        return payload.encode("utf-8")
    if isinstance(payload, dict):
        try:
            # allow_nan=False: NaN is not JSON, and a reader would reject it.
            return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode("utf-8")
        except (TypeError, ValueError) as e:
            raise LogError(f"{topic}: payload is not JSON-serializable ({e})") from None
    raise LogError(f"{topic}: payload must be a dict, bytes or str, got {type(payload).__name__}")


class LogWriter:
    """Writes a contract MCAP log (zstd-compressed chunks).

    Parameters
    ----------
    path : str or Path
        The file to create (overwritten if present, unless ``exclusive``).
    setup_as_metadata : bool
        Also store each ``setup`` message as a metadata record ``setup``
        with the single key ``json``.
    chunk_size : int
        Uncompressed bytes per chunk; a chunk is the unit that survives a
        killed writer.
    exclusive : bool
        Refuse (LogError) to overwrite an existing file.

    Use as a context manager, or call ``close()``. Thread-safe.
    """

    def __init__(self, path: str | os.PathLike, setup_as_metadata: bool = False, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 exclusive: bool = False):
        self.path = Path(path)
        self.setup_as_metadata = setup_as_metadata
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        try:
            self._file = open(self.path, "xb" if exclusive else "wb")
        except FileExistsError:
            raise LogError(f"{self.path}: exists already, not overwritten") from None
        except OSError as e:
            raise LogError(f"{self.path}: cannot create log ({e.strerror})") from None
        # mcap.writer loads importlib.metadata (~25 ms of a 0.6-s ``eyesync solve``, which writes no log)
        from mcap.writer import CompressionType, Writer

        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="eyesync")
        self._closed = False

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _channel(self, topic: str) -> int:
        """Channel id of ``topic``, registering it (and its schema) on first use."""
        channel_id = self._channels.get(topic)
        if channel_id is None:
            if topic not in LOGGED_SCHEMAS:
                raise LogError(f"{topic!r}: not a logged contract topic, expected one of {', '.join(LOGGED_SCHEMAS)}")
            name, schema = LOGGED_SCHEMAS[topic]
            schema_id = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode("utf-8"))
            channel_id = self._writer.register_channel(topic, "json", schema_id)
            self._channels[topic] = channel_id
            self._sequence[topic] = 0
        return channel_id

    def write(self, topic: str, payload: dict | bytes | str, log_time_ns: int | None = None) -> None:
        """Log one message.

        Parameters
        ----------
        topic : str
            A contract topic (``messages.TOPICS`` or ``"estimate"``), or one of the Estimate's
            channels (``foxglove.CHANNELS``).
        payload : dict, bytes or str
            Dicts are written as compact JSON; bytes and str as they are.
        log_time_ns : int, optional
            Receive time (ns since the epoch); now if ``None``.
        """
        data = _payload_bytes(topic, payload)
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        with self._lock:
            if self._closed:
                raise LogError(f"{self.path}: write after close")
            channel_id = self._channel(topic)
            seq = self._sequence[topic]
            self._sequence[topic] = seq + 1
            self._writer.add_message(channel_id, log_time=t, data=data, publish_time=t, sequence=seq)
            if topic == SETUP_TOPIC and self.setup_as_metadata:
                # Metadata values are strings; a non-UTF-8 setup is kept, marked, for the reader to reject.
                text = data.decode("utf-8", errors="replace")
                self._writer.add_metadata(SETUP_METADATA_NAME, {SETUP_METADATA_KEY: text})

    def flush(self) -> None:
        """Write the chunk in progress to the file, so a killed process loses nothing before now."""
        with self._lock:
            if self._closed:
                return
            flush = getattr(self._writer, "flush", None)  # mcap >= 1.3
            if flush is not None:
                flush()
            else:
                self._file.flush()

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()


# ----------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------


def read_log(path: str | os.PathLike, topics: Iterable[str] = TOPICS,
             on_problem: Callable[[str], None] | None = None) -> Iterator[LogRecord]:
    """The messages of a log on ``topics``, in ``log_time`` order.

    Every chunk's CRC is checked: a corrupt chunk is reported and skipped, the
    messages of the others are returned.

    Parameters
    ----------
    path : str or Path
        An MCAP file.
    topics : iterable of str
        Channel topics to return; the estimator's inputs by default (so a
        service log's ``estimate`` channel is skipped). Others are skipped.
    on_problem : callable, optional
        Called with a one-line reason (without the path) for each part of the
        file that could not be read: a corrupt chunk or record, a missing
        footer. By default each is logged as a warning.

    Returns
    -------
    iterator of LogRecord
        A ``setup`` kept only as metadata comes first, with the log time of
        the first message (0 if none).

    Raises
    ------
    LogError
        At once (not on iteration) if the file cannot be read, is not MCAP, or
        is corrupt with no message left to read. Nothing else, whatever the
        bytes.
    """
    path = Path(path)
    data = _read_mcap_bytes(path)
    problems: list[str] = []
    contents = _scan(data, problems.append)
    records = contents.records(frozenset(topics))
    if contents.corrupt and not contents.messages and not contents.metadata:
        raise LogError(f"{path}: no readable message ({problems[0]})")
    report = on_problem or (lambda why: logger.warning("%s: %s", path, why))
    for why in problems:
        report(why)
    return iter(records)


def _read_mcap_bytes(path: Path) -> bytes:
    # The whole file at once: a corrupt length field then never allocates past its end, and a log
    # (tens of MB compressed) is far smaller than the records read from it.
    try:
        data = path.read_bytes()
    except OSError as e:
        raise LogError(f"{path}: cannot open log ({e.strerror})") from None
    if data[:MAGIC_SIZE] != MCAP_MAGIC:
        raise LogError(f"{path}: not an MCAP file (starts with {data[:8]!r}, expected {MCAP_MAGIC!r})")
    return data


_RECORD_PREFIX = 9  # opcode (1 byte), record length (8 bytes)
_FOOTER_RECORD = _RECORD_PREFIX + 8 + 8 + 4  # summary start, summary offset start, summary CRC
# Larger than any chunk a writer makes (ours 256 KiB, others' a few MiB): beyond it the size is corrupt.
_MAX_CHUNK_BYTES = 1 << 30
# What decoding corrupt bytes raises (mcap, struct, zstandard, lz4, sizes read from the file).
_DECODE_ERRORS = (McapError, ValueError, struct.error, EOFError, KeyError, IndexError, OverflowError,
                  MemoryError, RuntimeError, zstandard.ZstdError)


@dataclass
class _Contents:
    """What could be read of a log: channels by id, messages in file order, metadata records.

    A message is kept as ``(channel_id, log_time_ns, data)``: the chunks' records are split by
    ``_chunk_records`` (mcap's ``breakup_chunk`` makes a ``Message`` object per record, ~8 us each).
    """

    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    corrupt: bool = False  # some part was unreadable (not merely cut off at the end)

    def add(self, record) -> None:
        if isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):
            self.messages.append((record.channel_id, record.log_time, record.data))
        elif isinstance(record, Metadata):
            self.metadata.append(record)

    def records(self, topics: frozenset[str]) -> list[LogRecord]:
        wanted = {i: c.topic for i, c in self.channels.items() if c.topic in topics}
        out = [LogRecord(topic, t, data) for i, t, data in self.messages if (topic := wanted.get(i)) is not None]
        # Stable sort by log time: logs are nearly sorted already, so timsort is ~linear (mcap's
        # log_time_order merges chunks through a Python heap: 7 s of a 180k-message log).
        out.sort(key=lambda r: r.log_time_ns)
        if SETUP_TOPIC in topics and not any(r.topic == SETUP_TOPIC for r in out):
            setup = _setup_metadata(self.metadata)
            if setup is not None:
                out.insert(0, LogRecord(SETUP_TOPIC, out[0].log_time_ns if out else 0, setup))
        return out


def _scan(data: bytes, problem: Callable[[str], None]) -> _Contents:
    """The readable records of an MCAP file held in ``data``; ``problem`` gets a reason for each unreadable part."""
    summary = _summary(data, problem)
    if summary is not None and summary.chunk_indexes:
        contents = _scan_indexed(data, summary, problem)
    else:
        contents = _scan_in_order(data, problem)
    unknown = sum(1 for m in contents.messages if m[0] not in contents.channels)
    if unknown:
        contents.corrupt = True
        problem(f"{unknown} messages on channels whose definition was in an unreadable part: skipped")
    return contents


def _summary(data: bytes, problem: Callable[[str], None]) -> Summary | None:
    """The summary section, if the file ends in a footer whose summary passes its CRC."""
    footer = len(data) - MAGIC_SIZE - _FOOTER_RECORD
    if footer < MAGIC_SIZE or data[-MAGIC_SIZE:] != MCAP_MAGIC or data[footer] != Opcode.FOOTER:
        return None  # cut off: the in-order scan says so
    summary_start, _, summary_crc = struct.unpack_from("<QQI", data, footer + _RECORD_PREFIX)
    if summary_start == 0:
        return None
    # The summary CRC covers the summary section and the footer up to the CRC itself.
    if not MAGIC_SIZE <= summary_start <= footer or (
            summary_crc != 0 and zlib.crc32(data[summary_start:footer + _FOOTER_RECORD - 4]) != summary_crc):
        problem("summary section corrupt (CRC mismatch): records read in file order")
        return None
    try:
        return make_reader(io.BytesIO(data)).get_summary()
    except _DECODE_ERRORS as e:
        problem(f"summary section unreadable ({_why(e)}): records read in file order")
        return None


def _scan_indexed(data: bytes, summary: Summary, problem: Callable[[str], None]) -> _Contents:
    """Chunks and metadata where the (CRC-checked) summary says they are."""
    contents = _Contents(channels=dict(summary.channels))
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        start = index.chunk_start_offset
        body = data[start + _RECORD_PREFIX:start + index.chunk_length]
        contents.corrupt |= not _read_chunk(body, start, contents, problem)
    for index in summary.metadata_indexes:
        try:
            opcode, length = struct.unpack_from("<BQ", data, index.offset)
            body = data[index.offset + _RECORD_PREFIX:index.offset + _RECORD_PREFIX + length]
            if opcode != Opcode.METADATA:
                raise McapError(f"opcode {opcode:#x}, expected a metadata record")
            contents.add(Metadata.read(ReadDataStream(io.BytesIO(body))))
        except _DECODE_ERRORS as e:
            contents.corrupt = True
            problem(f"metadata record at byte {index.offset} unreadable ({_why(e)}): skipped")
    return contents


def _scan_in_order(data: bytes, problem: Callable[[str], None]) -> _Contents:
    """Records read front to back until the data section ends, or a record runs past the end of the file."""
    contents = _Contents()
    complete = data[-MAGIC_SIZE:] == MCAP_MAGIC and len(data) > MAGIC_SIZE
    if len(data) > MAGIC_SIZE and data[MAGIC_SIZE] != Opcode.HEADER:
        contents.corrupt = True
        problem(f"no header record after the magic bytes (opcode {data[MAGIC_SIZE]:#04x})")
    at = MAGIC_SIZE
    while True:
        if at + _RECORD_PREFIX > len(data):
            break
        opcode, length = struct.unpack_from("<BQ", data, at)
        end = at + _RECORD_PREFIX + length
        if end > len(data):
            break
        body = data[at + _RECORD_PREFIX:end]
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            return contents
        if opcode == Opcode.CHUNK:
            contents.corrupt |= not _read_chunk(body, at, contents, problem)
        elif opcode in (Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA):
            try:
                stream = ReadDataStream(io.BytesIO(body))
                contents.add(Message.read(stream, length) if opcode == Opcode.MESSAGE else
                             Channel.read(stream) if opcode == Opcode.CHANNEL else Metadata.read(stream))
            except _DECODE_ERRORS as e:
                contents.corrupt = True
                problem(f"record at byte {at} unreadable ({_why(e)}): skipped")
        elif opcode < 0x80 and opcode not in _OPCODES:  # 0x80 and up are a writer's private records
            contents.corrupt = True
            problem(f"record at byte {at} has no MCAP opcode ({opcode:#04x}): skipped")
        at = end
    if complete:
        contents.corrupt = True
        problem(f"record at byte {at} runs past the end of the file: the last {len(data) - at} bytes are unreadable")
    else:
        # The expected end of a torn file (a writer killed mid-record), or a corrupt length before it.
        problem(f"no MCAP footer (writer killed or file cut?): read its complete records, {at} of {len(data)} bytes")
    return contents


_OPCODES = frozenset(int(o) for o in Opcode)


def _read_chunk(body: bytes, at: int, contents: _Contents, problem: Callable[[str], None]) -> bool:
    """Add the records of the chunk record ``body`` (at byte ``at``) to ``contents``; False if it is corrupt."""
    try:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        if chunk.uncompressed_size > _MAX_CHUNK_BYTES:
            raise McapError(f"uncompressed size {chunk.uncompressed_size} B is not plausible")
        records, messages = _chunk_records(_chunk_data(chunk))
    except _DECODE_ERRORS as e:
        problem(f"chunk at byte {at} corrupt ({_why(e)}): its messages skipped")
        return False
    for record in records:
        contents.add(record)
    contents.messages.extend(messages)
    return True


def _chunk_data(chunk: Chunk) -> bytes:
    """The chunk's records, decompressed and checked against its CRC (as mcap's ``get_chunk_data_stream``)."""
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame  # optional (mcap's own reader needs it too): an ImportError names it

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"unsupported chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError(f"CRC mismatch of the chunk's records (expected {chunk.uncompressed_crc}, "
                        f"calculated {zlib.crc32(data)})")
    return data


_PREFIX = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_records(data: bytes) -> tuple[list[Channel], list[tuple[int, int, bytes]]]:
    """The channels and the messages ``(channel_id, log_time_ns, data)`` of a chunk's records.

    Read as ``mcap.stream_reader.breakup_chunk`` reads them (schemas and other records skipped), with
    ``struct`` on the bytes (``read_log`` of a 10-minute log, 181k messages: 2.3 -> 0.8 s CPU, measured
    on a loaded machine).
    """
    channels, messages = [], []
    at, end = 0, len(data)
    message, channel = int(Opcode.MESSAGE), int(Opcode.CHANNEL)
    while at < end:
        opcode, length = _PREFIX.unpack_from(data, at)  # struct.error when the prefix is cut off
        at += _PREFIX.size
        if opcode == message:
            channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(data, at)
            if length < _MESSAGE_HEAD.size or at + length > end:
                raise McapError(f"message record of {length} bytes runs past the chunk's end")
            messages.append((channel_id, log_time, data[at + _MESSAGE_HEAD.size:at + length]))
        elif opcode == channel:
            channels.append(Channel.read(ReadDataStream(io.BytesIO(data[at:at + length]))))
        at += length
    return channels, messages


def _why(err: BaseException) -> str:
    text = str(err).splitlines()[0] if str(err) else ""
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _setup_metadata(metadata: Iterable[Metadata]) -> bytes | None:
    """The Setup text of the first ``setup`` metadata record, if any."""
    for m in metadata:
        if m.name == SETUP_METADATA_NAME and SETUP_METADATA_KEY in m.metadata:
            return m.metadata[SETUP_METADATA_KEY].encode("utf-8")
    return None


def is_rosbag(path: str | Path) -> bool:
    """Whether ``path`` is a rosbag2: a folder with ``metadata.yaml``, a ``.db3`` file, or a ROS 2 MCAP file.

    An MCAP file is a bag when its header's profile is ``ros2`` or its channels carry CDR; a
    contract log (JSON messages) is not.
    """
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    if p.suffix == ".db3":
        return p.is_file()
    if p.suffix != ".mcap" or not p.is_file():
        return False
    try:
        with open(p, "rb") as f:
            reader = make_reader(f)
            if reader.get_header().profile == "ros2":
                return True
            summary = reader.get_summary()
            return summary is not None and any(c.message_encoding == "cdr" for c in summary.channels.values())
    except (OSError, McapError, ValueError, EOFError):
        return False  # not readable as MCAP here: the log reader says why

"""MCAP logs per the contract: one JSON message per MCAP message on channel ``<topic>``.

``LogWriter`` records what the service receives (and its estimates);
``read_log`` gives the messages back, raw, in ``log_time`` order, so that the
batch solve feeds the estimator exactly what the live run saw. Validation is
not done here: a bad message in a log is counted by the estimator like a bad
message on the wire.

A log whose writer was killed (no summary, no footer, a torn last record) is
still read: every message in its complete chunks comes back, with one warning.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from factors.errors import EyesyncError
from service.messages import SCHEMAS, TOPICS

logger = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
SETUP_TOPIC = "setup"
SETUP_METADATA_NAME = "setup"
SETUP_METADATA_KEY = "json"
# Small enough that a killed writer loses at most a few seconds of joint
# states (~40 kB/s at 250 Hz), large enough for zstd to compress well.
DEFAULT_CHUNK_SIZE = 256 * 1024


class LogError(EyesyncError):
    """A log that cannot be written or read."""


@dataclass(frozen=True)
class LogRecord:
    """One message of a log.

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
        The file to create (overwritten if present).
    setup_as_metadata : bool
        Also store each ``setup`` message as a metadata record ``setup``
        with the single key ``json``.
    chunk_size : int
        Uncompressed bytes per chunk; a chunk is the unit that survives a
        killed writer.

    Use as a context manager, or call ``close()``. Thread-safe.
    """

    def __init__(self, path: str | os.PathLike, setup_as_metadata: bool = False, *, chunk_size: int = DEFAULT_CHUNK_SIZE):
        self.path = Path(path)
        self.setup_as_metadata = setup_as_metadata
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        try:
            self._file = open(self.path, "wb")
        except OSError as e:
            raise LogError(f"{self.path}: cannot create log ({e.strerror})") from None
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
            if topic not in SCHEMAS:
                raise LogError(f"{topic!r}: not a logged contract topic, expected one of {', '.join(SCHEMAS)}")
            name, schema = SCHEMAS[topic]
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
            A contract topic (``messages.TOPICS`` or ``"estimate"``).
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


def read_log(path: str | os.PathLike, topics: Iterable[str] = TOPICS) -> Iterator[LogRecord]:
    """The messages of a log on ``topics``, in ``log_time`` order.

    Parameters
    ----------
    path : str or Path
        An MCAP file.
    topics : iterable of str
        Channel topics to return; the estimator's inputs by default (so a
        service log's ``estimate`` channel is skipped). Others are skipped.

    Returns
    -------
    iterator of LogRecord
        A ``setup`` kept only as metadata comes first, with the log time of
        the first message (0 if none).

    Raises
    ------
    LogError
        At once (not on iteration) if the file cannot be opened or is not MCAP.
    """
    path = Path(path)
    _check_magic(path)
    return _iter_log(path, frozenset(topics))


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as e:
        raise LogError(f"{path}: cannot open log ({e.strerror})") from None
    if head != MCAP_MAGIC:
        raise LogError(f"{path}: not an MCAP file (starts with {head[:8]!r}, expected {MCAP_MAGIC!r})")


def _iter_log(path: Path, topics: frozenset[str]) -> Iterator[LogRecord]:
    with open(path, "rb") as f:
        if _has_summary(f):
            yield from _iter_indexed(f, topics)
            return
    logger.warning("%s: no MCAP summary (writer killed or file cut?); reading its complete records", path)
    with open(path, "rb") as f:
        yield from _iter_stream(f, topics, path)


def _has_summary(f) -> bool:
    """Whether ``f`` ends in a footer with a summary, so the indexed reader can be used."""
    f.seek(0, os.SEEK_END)
    size = f.tell()
    if size < 2 * len(MCAP_MAGIC):
        return False
    f.seek(size - len(MCAP_MAGIC))
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        return False
    f.seek(0)
    try:
        summary = make_reader(f).get_summary()
    except (McapError, struct.error, ValueError, EOFError):
        # A torn file that happens to end in the magic bytes.
        return False
    # Without a summary (a writer that wrote none) the indexed reader would read linearly anyway.
    return summary is not None


def _setup_metadata(metadata: Iterable[Metadata]) -> bytes | None:
    """The Setup text of the first ``setup`` metadata record, if any."""
    for m in metadata:
        if m.name == SETUP_METADATA_NAME and SETUP_METADATA_KEY in m.metadata:
            return m.metadata[SETUP_METADATA_KEY].encode("utf-8")
    return None


def _with_setup(records: Iterator[LogRecord], setup: bytes | None) -> Iterator[LogRecord]:
    """``records``, preceded by a metadata ``setup`` stamped with the first record's time."""
    if setup is None:
        yield from records
        return
    first = next(records, None)
    yield LogRecord(SETUP_TOPIC, first.log_time_ns if first is not None else 0, setup)
    if first is not None:
        yield first
        yield from records


def _iter_indexed(f, topics: frozenset[str]) -> Iterator[LogRecord]:
    f.seek(0)
    reader = make_reader(f)
    setup = None
    if SETUP_TOPIC in topics and next(reader.iter_messages(topics=[SETUP_TOPIC]), None) is None:
        setup = _setup_metadata(reader.iter_metadata())
    # File order, then a stable sort by log time: mcap's log_time_order merges chunks through a
    # Python heap (7 s of a 180k-message log); logs are nearly sorted already, so timsort is ~linear.
    records = [LogRecord(channel.topic, message.log_time, message.data)
               for _, channel, message in reader.iter_messages(topics=sorted(topics), log_time_order=False)]
    records.sort(key=lambda r: r.log_time_ns)
    yield from _with_setup(iter(records), setup)


def _iter_stream(f, topics: frozenset[str], path: Path) -> Iterator[LogRecord]:
    """Records read front to back until the data ends; messages sorted by log time."""
    channels: dict[int, Channel] = {}
    messages: list[LogRecord] = []
    metadata: list[Metadata] = []
    try:
        for record in StreamReader(f).records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is not None and channel.topic in topics:
                    messages.append(LogRecord(channel.topic, record.log_time, record.data))
            elif isinstance(record, Metadata):
                metadata.append(record)
    except (McapError, struct.error, EOFError) as e:
        # The expected end of a torn file: a record cut short.
        logger.debug("%s: records end after %d messages (%s)", path, len(messages), type(e).__name__)
    # Stable sort: messages logged at the same time keep their file order, as the indexed reader does.
    messages.sort(key=lambda r: r.log_time_ns)
    setup = None
    if SETUP_TOPIC in topics and not any(r.topic == SETUP_TOPIC for r in messages):
        setup = _setup_metadata(metadata)
    yield from _with_setup(iter(messages), setup)

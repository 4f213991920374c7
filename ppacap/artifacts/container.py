"""The MCAP container of ppacap artifacts: the chunked writer and the reader that recovers damage.

Records carry the message layer's payloads (ppacap.artifacts.messages: JSON with flat JSON
Schemas); this module knows chunks, indexes and compression, not message types.

The writer closes a chunk at least once per second of log time and repeats schema and channel
records in every chunk that uses them, so each chunk decodes on its own: a recorder killed at
any moment loses at most about one second, and a damaged chunk takes no other chunk with it.

The reader walks the file linearly and trusts nothing: a record whose length runs past the end
of the file ends the read as a truncation, a chunk that fails to decompress or whose CRC does not
match is reported and skipped, and no allocation is sized by an unchecked length field. The
mcap library's own readers return nothing for a file with no footer, hence this one.
"""

from __future__ import annotations

import heapq
import io
import os
import stat
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, BinaryIO, Self, TypeVar

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.records import Message as McapMessage

from ppacap import __version__
from ppacap.artifacts import ArtifactError
from ppacap.artifacts.messages import RawMessage, encoded
from ppacap.messages import Message

MAGIC = b"\x89MCAP0\r\n"
PROFILE = "ppacap"
MAX_CHUNK_BYTES = 512 << 20
"""Largest uncompressed chunk the reader accepts (room for a 16384 x 16384 8-bit image as base64
JSON); a larger declared size is taken as corruption and the chunk is skipped undecompressed."""
MIN_CHUNK_RECORDS = 100_000
RECORDS_PER_COMPRESSED_BYTE = 4
"""A chunk may hold at most max(MIN_CHUNK_RECORDS, 4 x its compressed size) records. Real data
has far fewer (tiny messages with changing times and sequence numbers: 0.12 to 0.2 records per
zstd byte at levels 1 to 19); a decompression bomb of tiny records (tens of millions from a few
kilobytes) is given up after that many, as it decompresses, instead of costing minutes and
gigabytes."""

_RECORD_HEADER = struct.Struct("<BQ")
_PARSE_ERRORS = (McapError, struct.error, UnicodeDecodeError, ValueError, KeyError, EOFError)

R = TypeVar("R")


class Compression(str, Enum):
    """Chunk compression (measured by benchmarks/artifact_io.py on 640x480 RGB-D frames)."""

    ZSTD = "zstd"
    """zstd level 1, the default: 640x480 RGB-D files with PNG depth 25% smaller than uncompressed
    (4.7x with raw depth), for about 1% more of a core at 15 Hz."""
    LZ4 = "lz4"
    """Compresses image payloads by only a few percent, and costs about as much as zstd."""
    NONE = "none"
    """No compression: the cheapest to write with raw depth; ``ppacap trim`` recompresses a recording afterwards."""


class RecordingWriter:
    """Chunked, compressed MCAP writer for ppacap messages; use as a context manager.

    ``write`` takes the log time from the message itself, so MCAP log_time and the message stamp
    are always the same number of nanoseconds. Records are serialized by the mcap library's
    record classes; chunking is done here because ppacap needs what ``mcap.writer.Writer`` does
    not offer: a time-based chunk limit, schemas and channels repeated in every chunk, and a
    choice of zstd level (level 1 is about 2.6x cheaper than mcap's fixed level 3 on RGB-D data).
    The file gets the full summary section (chunk and message indexes, statistics), so seeking
    readers and Foxglove open it directly.
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | BinaryIO,
        *,
        compression: Compression = Compression.ZSTD,
        zstd_level: int = 1,
        chunk_size_bytes: int = 4 << 20,
        flush_interval_ns: int = 1_000_000_000,
        metadata: dict[str, str] | None = None,
    ) -> None:
        self._owns_stream = isinstance(path, str | os.PathLike)
        try:
            self._stream: BinaryIO = open(path, "wb") if isinstance(path, str | os.PathLike) else path  # noqa: SIM115 (the writer owns the file until close())
        except OSError as exc:
            raise ArtifactError(f"{path}: cannot write: {exc.strerror}") from None
        self._compression = Compression(compression)
        self._zstd = zstandard.ZstdCompressor(level=zstd_level)
        self._chunk_size_bytes = chunk_size_bytes
        self._flush_interval_ns = flush_interval_ns
        self._schemas: dict[tuple[str, str, bytes], Schema] = {}
        self._channels: dict[tuple[str, str, int, tuple[tuple[str, str], ...]], Channel] = {}
        self._topic_schemas: dict[str, str] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._message_counts: dict[int, int] = {}
        self._start_ns: int | None = None
        self._end_ns = 0
        self._new_chunk()
        self.message_count = 0
        self._closed = False
        self._stream.write(MAGIC)
        self._emit(Header(profile=PROFILE, library=f"ppacap {__version__}"))
        if metadata:
            self.write_metadata(Metadata(name=PROFILE, metadata=dict(metadata)))
        self._stream.flush()

    def write_metadata(self, record: Metadata) -> None:
        """Append a Metadata record (outside chunks, indexed in the summary)."""
        offset = self._stream.tell()
        self._emit(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._stream.tell() - offset, name=record.name))

    def write_attachment(self, record: Attachment) -> None:
        """Append an Attachment record (outside chunks, indexed in the summary)."""
        offset = self._stream.tell()
        self._emit(record)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset, length=self._stream.tell() - offset, log_time=record.log_time, create_time=record.create_time,
                data_size=len(record.data), name=record.name, media_type=record.media_type,
            )
        )  # fmt: skip

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _emit(self, *records: Any) -> None:
        builder = RecordBuilder()
        for record in records:
            record.write(builder)
        self._stream.write(builder.end())

    def _new_chunk(self) -> None:
        self._chunk = RecordBuilder()
        self._chunk_indexes_by_channel: dict[int, MessageIndex] = {}
        self._in_chunk: set[int] = set()
        self._chunk_start_ns: int | None = None
        self._chunk_end_ns = 0

    def _channel(self, raw: RawMessage) -> Channel:
        """The channel of a message's topic, schema and encodings, written into the open chunk once."""
        schema_id = 0  # a schemaless channel, as foreign files may have
        if raw.schema_name or raw.schema_encoding or raw.schema_data:
            schema_key = (raw.schema_name, raw.schema_encoding, raw.schema_data)
            schema = self._schemas.get(schema_key)
            if schema is None:
                schema = Schema(id=len(self._schemas) + 1, name=raw.schema_name, encoding=raw.schema_encoding, data=raw.schema_data)
                self._schemas[schema_key] = schema
            schema_id = schema.id
            if -schema_id not in self._in_chunk:
                schema.write(self._chunk)
                self._in_chunk.add(-schema_id)
        key = (raw.topic, raw.message_encoding, schema_id, tuple(sorted(raw.channel_metadata.items())))
        channel = self._channels.get(key)
        if channel is None:
            channel = Channel(
                id=len(self._channels) + 1, topic=raw.topic, message_encoding=raw.message_encoding,
                schema_id=schema_id, metadata=dict(raw.channel_metadata),
            )  # fmt: skip
            self._channels[key] = channel
        if channel.id not in self._in_chunk:
            channel.write(self._chunk)
            self._in_chunk.add(channel.id)
        return channel

    def write(self, topic: str, message: Message, *, stamp_ns: int | None = None) -> None:
        """Append one message; its log time is its own stamp (or ``stamp_ns`` for unstamped types)."""
        raw = encoded(topic, message, stamp_ns=stamp_ns)
        self.write_raw(topic, schema_name=raw.schema_name, schema_data=raw.schema_data, data=raw.data, log_time_ns=raw.log_time_ns)

    def write_raw(self, topic: str, *, schema_name: str, schema_data: bytes, data: bytes, log_time_ns: int) -> None:
        """Append already-encoded ppacap JSON; a topic keeps the one schema it started with."""
        if self._topic_schemas.setdefault(topic, schema_name) != schema_name:
            raise ValueError(f"topic {topic!r} already carries another schema than {schema_name}")
        self.copy(RawMessage(topic, schema_name, log_time_ns, data, schema_data=schema_data))

    def copy(self, raw: RawMessage, *, log_time_ns: int | None = None) -> None:
        """Append a stored message as it is: its encodings, schema, channel metadata, publish time
        and sequence number (so trim copies foreign files faithfully); ``log_time_ns`` overrides its log time."""
        if self._closed:
            raise ValueError("write to a closed RecordingWriter")
        log_time_ns = raw.log_time_ns if log_time_ns is None else log_time_ns
        if log_time_ns < 0:
            raise ValueError(f"negative log time {log_time_ns}")
        if self._chunk_start_ns is not None and log_time_ns - self._chunk_start_ns >= self._flush_interval_ns:
            self.flush()
        channel = self._channel(raw)
        index = self._chunk_indexes_by_channel.setdefault(channel.id, MessageIndex(channel_id=channel.id, records=[]))
        index.records.append((log_time_ns, self._chunk.count))
        publish_time_ns = log_time_ns if raw.publish_time_ns is None else raw.publish_time_ns
        McapMessage(channel_id=channel.id, sequence=raw.sequence, log_time=log_time_ns, publish_time=publish_time_ns, data=raw.data).write(
            self._chunk
        )
        self.message_count += 1
        self._message_counts[channel.id] = self._message_counts.get(channel.id, 0) + 1
        self._start_ns = log_time_ns if self._start_ns is None else min(self._start_ns, log_time_ns)
        self._end_ns = max(self._end_ns, log_time_ns)
        self._chunk_start_ns = log_time_ns if self._chunk_start_ns is None else min(self._chunk_start_ns, log_time_ns)
        self._chunk_end_ns = max(self._chunk_end_ns, log_time_ns)
        if self._chunk.count >= self._chunk_size_bytes:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS, where it survives a killed process."""
        if self._chunk_start_ns is not None:
            data = self._chunk.end()
            if self._compression is Compression.ZSTD:
                compressed, name = self._zstd.compress(data), "zstd"
            elif self._compression is Compression.LZ4:
                compressed, name = lz4.frame.compress(data), "lz4"
            else:
                compressed, name = data, ""
            chunk = Chunk(
                compression=name,
                data=compressed,
                message_start_time=self._chunk_start_ns,
                message_end_time=self._chunk_end_ns,
                uncompressed_crc=zlib.crc32(data),
                uncompressed_size=len(data),
            )
            chunk_offset = self._stream.tell()
            self._emit(chunk)
            indexes_offset = self._stream.tell()
            offsets = {}
            builder = RecordBuilder()
            for channel_id, index in self._chunk_indexes_by_channel.items():
                offsets[channel_id] = indexes_offset + builder.count
                index.write(builder)
            self._stream.write(builder.end())
            self._chunk_indexes.append(
                ChunkIndex(
                    message_start_time=chunk.message_start_time,
                    message_end_time=chunk.message_end_time,
                    chunk_start_offset=chunk_offset,
                    chunk_length=indexes_offset - chunk_offset,
                    message_index_offsets=offsets,
                    message_index_length=self._stream.tell() - indexes_offset,
                    compression=name,
                    compressed_size=len(compressed),
                    uncompressed_size=len(data),
                )
            )
            self._new_chunk()
        self._stream.flush()

    def close(self) -> None:
        """Write the last chunk, the summary section and the footer. Safe to call twice."""
        if self._closed:
            return
        self.flush()
        self._closed = True
        self._emit(DataEnd(data_section_crc=0))
        summary_start = self._stream.tell()
        builder = RecordBuilder()
        offsets = []
        statistics = Statistics(
            attachment_count=len(self._attachment_indexes),
            channel_count=len(self._channels),
            channel_message_counts=dict(self._message_counts),
            chunk_count=len(self._chunk_indexes),
            message_count=self.message_count,
            metadata_count=len(self._metadata_indexes),
            message_start_time=self._start_ns or 0,
            message_end_time=self._end_ns,
            schema_count=len(self._schemas),
        )
        groups = (
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channels.values())),
            (Opcode.STATISTICS, [statistics]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
        )
        for opcode, records in groups:
            if records:
                start = builder.count
                for record in records:
                    record.write(builder)
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=builder.count - start))
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        self._stream.write(summary)
        self._emit(
            Footer(
                summary_start=summary_start,
                summary_offset_start=summary_offset_start,
                summary_crc=zlib.crc32(footer_head, zlib.crc32(summary)),
            )
        )
        self._stream.write(MAGIC)
        self._stream.flush()
        if self._owns_stream:
            self._stream.close()


@dataclass
class ReadReport:
    """What a linear read found: counts, truncation, skipped chunks and other problems."""

    path: str
    size_bytes: int = 0
    messages: int = 0
    chunks: int = 0
    complete: bool = False
    truncated_at: int | None = None
    skipped_chunks: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    """Metadata records, in file order (``trim`` copies them)."""
    attachments: list[Attachment] = field(default_factory=list)
    """Attachment records, in file order (``trim`` copies them)."""

    @property
    def truncated(self) -> bool:
        return self.truncated_at is not None


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a file: the schemas its channels name and how many messages it holds."""

    topic: str
    schema_names: tuple[str, ...]
    messages: int


class _Corrupt(Exception):
    pass


_PIECE_BYTES = 1 << 20


def _decompressed(compression: str, data: bytes, uncompressed_size: int) -> Iterator[bytes]:
    """A chunk's data decompressed piece by piece, never past one byte more than it declares, so
    a reader can stop early without having expanded all of it."""
    if uncompressed_size > MAX_CHUNK_BYTES:
        raise _Corrupt(f"declared size {uncompressed_size} exceeds {MAX_CHUNK_BYTES}")
    limit = uncompressed_size + 1
    try:
        if compression == "":
            for start in range(0, min(len(data), limit), _PIECE_BYTES):
                yield data[start : min(start + _PIECE_BYTES, limit)]
        elif compression == "zstd":
            reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data))
            while limit > 0 and (piece := reader.read(min(_PIECE_BYTES, limit))):
                limit -= len(piece)
                yield piece
        elif compression == "lz4":
            decompressor = lz4.frame.LZ4FrameDecompressor()
            pending = data
            while limit > 0 and not decompressor.eof:
                piece = decompressor.decompress(pending, max_length=min(_PIECE_BYTES, limit))
                pending = b""
                if not piece and decompressor.needs_input:
                    break
                limit -= len(piece)
                yield piece
        else:
            raise _Corrupt(f"unknown compression {compression!r}")
    except (zstandard.ZstdError, RuntimeError, ValueError, OSError) as exc:
        raise _Corrupt(f"{compression} decompression failed: {exc}") from None


def _parse(read: Callable[..., R], content: bytes, *extra: int) -> R:
    """One record from its content, by a record class's ``read`` (e.g. ``Chunk.read``)."""
    return read(ReadDataStream(io.BytesIO(content)), *extra)


_FOOTER = struct.Struct("<BQQQI")
"""Footer record: opcode, length (20), summary start, summary offset start, summary CRC."""


def _summary_records(handle: BinaryIO, size: int) -> Iterator[tuple[int, bytes]]:
    """(opcode, content) of every record of the summary section; none when the file has no intact footer."""
    tail = _FOOTER.size + len(MAGIC)
    if size < len(MAGIC) + tail:
        return
    handle.seek(size - tail)
    data = handle.read(tail)
    opcode, length, summary_start, _, _ = _FOOTER.unpack(data[: _FOOTER.size])
    if data[_FOOTER.size :] != MAGIC or opcode != Opcode.FOOTER or length != 20 or not 0 < summary_start < size - tail:
        return
    handle.seek(summary_start)
    summary = handle.read(size - tail - summary_start)
    pos = 0
    while pos + _RECORD_HEADER.size <= len(summary):
        opcode, length = _RECORD_HEADER.unpack_from(summary, pos)
        start, pos = pos + _RECORD_HEADER.size, pos + _RECORD_HEADER.size + length
        if pos > len(summary):
            break
        yield opcode, summary[start:pos]


def _indexed_chunk_offsets(handle: BinaryIO, size: int) -> list[int]:
    """Chunk offsets from the summary's chunk indexes, or [] when the file has no intact footer."""
    offsets = []
    for opcode, content in _summary_records(handle, size):
        if opcode == Opcode.CHUNK_INDEX:
            try:
                offsets.append(_parse(ChunkIndex.read, content).chunk_start_offset)
            except _PARSE_ERRORS:
                continue
    return sorted(offsets)


def _summary_topics(handle: BinaryIO, size: int) -> dict[str, TopicInfo] | None:
    """Each topic's schemas and message count from the summary's schema, channel and statistics
    records; None when the file has no intact summary with statistics."""
    schemas: dict[int, str] = {}
    channels: list[Channel] = []
    statistics: Statistics | None = None
    try:
        for opcode, content in _summary_records(handle, size):
            if opcode == Opcode.SCHEMA:
                schema = _parse(Schema.read, content)
                schemas[schema.id] = schema.name
            elif opcode == Opcode.CHANNEL:
                channels.append(_parse(Channel.read, content))
            elif opcode == Opcode.STATISTICS:
                statistics = _parse(Statistics.read, content)
    except _PARSE_ERRORS:
        return None
    if statistics is None:
        return None
    found: dict[str, TopicInfo] = {}
    for channel in channels:
        known = found.get(channel.topic, TopicInfo(channel.topic, (), 0))
        names = tuple(sorted({*known.schema_names, schemas.get(channel.schema_id, "")}))
        found[channel.topic] = TopicInfo(channel.topic, names, known.messages + statistics.channel_message_counts.get(channel.id, 0))
    return found


def _declared_spans(handle: BinaryIO, size: int) -> list[tuple[int, int]]:
    """(start, end) log times of every chunk and unchunked message in file order, as their records
    declare them; read from the record headers alone (nothing decompressed), up to the first damage."""
    spans = []
    pos = len(MAGIC)
    while pos + _RECORD_HEADER.size <= size:
        handle.seek(pos)
        opcode, length = _RECORD_HEADER.unpack(handle.read(_RECORD_HEADER.size))
        if length > size - pos - _RECORD_HEADER.size or opcode in (Opcode.DATA_END, Opcode.FOOTER):
            break
        if opcode == Opcode.CHUNK and length >= 16:
            spans.append(struct.unpack("<QQ", handle.read(16)))
        elif opcode == Opcode.MESSAGE and length >= 14:
            (log_time,) = struct.unpack_from("<Q", handle.read(14), 6)
            spans.append((log_time, log_time))
        pos += _RECORD_HEADER.size + length
    handle.seek(len(MAGIC))
    return spans


def _in_time_order(spans: list[tuple[int, int]]) -> bool:
    """Whether each span starts no earlier than every span before it ends."""
    latest = -1
    for start, end in spans:
        if start < latest:
            return False
        latest = max(latest, end)
    return True


class ArtifactReader:
    """Linear, damage-tolerant reader of one MCAP file.

    Iterating yields messages in file order (sorted by log time within each chunk); ``report``
    fills in as the read goes. Raises ArtifactError up front for a missing file or one that is
    not MCAP; damage later in the file never raises.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            status = self.path.stat()
            if stat.S_ISDIR(status.st_mode):
                raise ArtifactError(f"{self.path}: is a directory, not an MCAP file")
            if not stat.S_ISREG(status.st_mode):  # a FIFO, socket or device: opening it could block forever
                raise ArtifactError(f"{self.path}: not a regular file (a pipe or device cannot be read as MCAP)")
            size = status.st_size
            with open(self.path, "rb") as handle:
                head = handle.read(len(MAGIC))
        except FileNotFoundError:
            raise ArtifactError(f"{self.path}: no such file") from None
        except OSError as exc:
            raise ArtifactError(f"{self.path}: cannot read: {exc.strerror}") from None
        if not head:
            raise ArtifactError(f"{self.path}: not an MCAP file (it is empty)")
        if head != MAGIC:
            raise ArtifactError(f"{self.path}: not an MCAP file (bad magic bytes)")
        self.report = ReadReport(path=str(self.path), size_bytes=size)
        self.position = 0

    def __iter__(self) -> Iterator[RawMessage]:
        return self.messages()

    def topics(self) -> dict[str, TopicInfo]:
        """Each topic's schemas and message count: from the summary section when the file has an
        intact one (a few records read, nothing decompressed), else from a linear read (a file
        whose writer was killed), so checking a file's topics costs nothing before long work."""
        with open(self.path, "rb") as handle:
            found = _summary_topics(handle, self.report.size_bytes)
        if found is not None:
            return found
        schemas: dict[str, set[str]] = {}
        counts: dict[str, int] = {}
        for message in self.messages():
            schemas.setdefault(message.topic, set()).add(message.schema_name)
            counts[message.topic] = counts.get(message.topic, 0) + 1
        return {topic: TopicInfo(topic, tuple(sorted(schemas[topic])), counts[topic]) for topic in counts}

    def declared_counts(self) -> dict[str, int] | None:
        """Messages per topic as the file's summary declares them, read without touching the data;
        None for a file without an intact summary (a cut one)."""
        with open(self.path, "rb") as handle:
            found = _summary_topics(handle, self.report.size_bytes)
        return None if found is None else {topic: info.messages for topic, info in found.items()}

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Messages of the file in log-time order, optionally only those on ``topics``.

        A file whose chunks (or unchunked messages) are in time order, as ppacap writes them, is
        read in one linear pass. One whose chunks overlap or run backwards in time is read twice:
        once to learn every chunk's true time span (and the schemas and channels), then chunk by
        chunk in time order, merged, so a stage that needs time order loses nothing.
        """
        wanted = None if topics is None else set(topics)
        report = self.report
        report.messages = report.chunks = 0
        report.complete, report.truncated_at = False, None
        report.skipped_chunks.clear()
        report.problems.clear()
        report.metadata.clear()
        report.attachments.clear()
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        with open(self.path, "rb") as handle:
            if handle.read(len(MAGIC)) != MAGIC:
                report.truncated_at = 0
                return
            if _in_time_order(_declared_spans(handle, report.size_bytes)):
                yield from self._linear(handle, schemas, channels, wanted)
            else:
                yield from self._time_ordered(handle, schemas, channels, wanted)
        self.position = report.size_bytes

    def _linear(
        self, handle: BinaryIO, schemas: dict[int, Schema], channels: dict[int, Channel], wanted: set[str] | None
    ) -> Iterator[RawMessage]:
        latest_ns = -1
        for record_pos, batch in self._walk(handle, schemas, channels, wanted):
            if batch and batch[0].log_time_ns < latest_ns:  # the chunk's declared times were wrong
                self.report.problems.append(
                    f"messages at byte {record_pos} go back in time ({batch[0].log_time_ns} ns after {latest_ns} ns) "
                    "although the chunk times say otherwise: read in file order"
                )
            latest_ns = max(latest_ns, batch[-1].log_time_ns) if batch else latest_ns
            yield from batch

    def _time_ordered(
        self, handle: BinaryIO, schemas: dict[int, Schema], channels: dict[int, Channel], wanted: set[str] | None
    ) -> Iterator[RawMessage]:
        spans = sorted(
            (batch[0].log_time_ns, batch[-1].log_time_ns, record_pos)
            for record_pos, batch in self._walk(handle, schemas, channels, wanted)
            if batch
        )
        pending: list[tuple[int, int, RawMessage]] = []
        order = 0
        for index, (_, _, record_pos) in enumerate(spans):
            self.position = record_pos
            for message in self._read_unit(handle, record_pos, schemas, channels, wanted):
                heapq.heappush(pending, (message.log_time_ns, order, message))
                order += 1
            next_start_ns = spans[index + 1][0] if index + 1 < len(spans) else None
            while pending and (next_start_ns is None or pending[0][0] < next_start_ns):
                yield heapq.heappop(pending)[2]

    def _read_unit(
        self, handle: BinaryIO, record_pos: int, schemas: dict[int, Schema], channels: dict[int, Channel], wanted: set[str] | None
    ) -> list[RawMessage]:
        """The messages of the chunk or message record at ``record_pos``, read once already by ``_walk``."""
        handle.seek(record_pos)
        opcode, length = _RECORD_HEADER.unpack(handle.read(_RECORD_HEADER.size))
        content = handle.read(length)
        if opcode == Opcode.CHUNK:
            return self._chunk_messages(content, schemas, channels, wanted)
        message = self._record(opcode, content, schemas, channels, wanted)
        return [message] if message is not None else []

    def _chunk_messages(
        self, content: bytes, schemas: dict[int, Schema], channels: dict[int, Channel], wanted: set[str] | None
    ) -> list[RawMessage]:
        """A chunk record's messages sorted by log time; raises _Corrupt (or a parse error) when damaged.

        Records are parsed as the data decompresses, so a chunk of more records than its
        compressed size makes plausible (a decompression bomb) is given up after that many.
        """
        chunk = _parse(Chunk.read, content)
        max_records = max(MIN_CHUNK_RECORDS, RECORDS_PER_COMPRESSED_BYTE * len(chunk.data))
        buffer, batch = bytearray(), []
        records = crc = total = 0
        for piece in _decompressed(chunk.compression, chunk.data, chunk.uncompressed_size):
            crc, total = zlib.crc32(piece, crc), total + len(piece)
            buffer += piece
            pos = 0
            while len(buffer) - pos >= _RECORD_HEADER.size:
                opcode, length = _RECORD_HEADER.unpack_from(buffer, pos)
                end = pos + _RECORD_HEADER.size + length
                if end > len(buffer):
                    break
                records += 1
                if records > max_records:
                    raise _Corrupt(f"more than {max_records} records in {len(chunk.data)} compressed bytes: a decompression bomb, not data")
                message = self._record(opcode, bytes(buffer[pos + _RECORD_HEADER.size : end]), schemas, channels, wanted)
                if message is not None:
                    batch.append(message)
                pos = end
            del buffer[:pos]
        if total != chunk.uncompressed_size:
            raise _Corrupt(f"decompressed {total} bytes, header says {chunk.uncompressed_size}")
        if chunk.uncompressed_crc and crc != chunk.uncompressed_crc:
            raise _Corrupt("CRC mismatch")
        if buffer:
            raise _Corrupt("the last record runs past the end of its chunk")
        batch.sort(key=lambda m: m.log_time_ns)
        return batch

    def _walk(
        self, handle: BinaryIO, schemas: dict[int, Schema], channels: dict[int, Channel], wanted: set[str] | None
    ) -> Iterator[tuple[int, list[RawMessage]]]:
        """(byte offset, messages) of every chunk and unchunked message in file order, damage reported and skipped."""
        report = self.report
        size = report.size_bytes
        handle.seek(len(MAGIC))
        pos = len(MAGIC)
        indexed: list[int] | None = None
        while True:
            self.position = pos
            header = handle.read(_RECORD_HEADER.size)
            opcode, length = _RECORD_HEADER.unpack(header) if len(header) == _RECORD_HEADER.size else (0, size)
            if length > size - pos - _RECORD_HEADER.size:
                # A cut file, or a damaged length field: a file whose footer survived says
                # where its chunks are, so reading resumes at the next one.
                indexed = _indexed_chunk_offsets(handle, size) if indexed is None else indexed
                following = [offset for offset in indexed if offset > pos]
                if not following:
                    report.truncated_at = pos
                    break
                report.problems.append(
                    f"record at byte {pos} has an impossible length; resumed at the indexed chunk at byte {following[0]}"
                )
                pos = following[0]
                handle.seek(pos)
                continue
            content = handle.read(length)
            record_pos, pos = pos, pos + _RECORD_HEADER.size + length
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                report.complete = True
                break
            if opcode == Opcode.CHUNK:
                report.chunks += 1
                try:
                    batch = self._chunk_messages(content, schemas, channels, wanted)
                except (_Corrupt, *_PARSE_ERRORS) as exc:
                    report.skipped_chunks.append(f"chunk at byte {record_pos}: {exc}")
                    continue
                report.messages += len(batch)
                yield record_pos, batch
                continue
            try:
                message = self._record(opcode, content, schemas, channels, wanted)
            except _PARSE_ERRORS as exc:
                report.problems.append(f"record at byte {record_pos} (opcode {opcode:#x}): {exc}")
                continue
            if message is not None:
                report.messages += 1
                yield record_pos, [message]

    def _record(
        self,
        opcode: int,
        content: bytes,
        schemas: dict[int, Schema],
        channels: dict[int, Channel],
        wanted: set[str] | None,
    ) -> RawMessage | None:
        if opcode == Opcode.SCHEMA:
            schema = _parse(Schema.read, content)
            schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = _parse(Channel.read, content)
            channels[channel.id] = channel
        elif opcode == Opcode.MESSAGE:
            record = _parse(McapMessage.read, content, len(content))
            channel = channels.get(record.channel_id)
            if channel is None:
                self.report.problems.append(f"message on unknown channel {record.channel_id} dropped")
                return None
            if wanted is not None and channel.topic not in wanted:
                return None
            schema = schemas.get(channel.schema_id)
            return RawMessage(
                topic=channel.topic,
                schema_name=schema.name if schema else "",
                log_time_ns=record.log_time,
                data=record.data,
                message_encoding=channel.message_encoding,
                schema_encoding=schema.encoding if schema else "",
                schema_data=schema.data if schema else b"",
                publish_time_ns=record.publish_time,
                sequence=record.sequence,
                channel_metadata=channel.metadata,
            )
        elif opcode == Opcode.METADATA:
            self.report.metadata.append(_parse(Metadata.read, content))
        elif opcode == Opcode.ATTACHMENT:
            self.report.attachments.append(_parse(Attachment.read, content))
        return None


def open_readers(paths: Iterable[str | os.PathLike[str]]) -> list[ArtifactReader]:
    """Readers for several files; every file is checked before any is read."""
    readers = [ArtifactReader(path) for path in paths]
    if not readers:
        raise ArtifactError("no input files")
    return readers


def merged(readers: list[ArtifactReader], topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
    """Messages of several files merged by log time (ties keep the order of ``readers``)."""
    wanted = None if topics is None else list(topics)
    streams = [reader.messages(wanted) for reader in readers]
    if len(streams) == 1:
        return streams[0]
    return heapq.merge(*streams, key=lambda message: message.log_time_ns)


def read_messages(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]], topics: Iterable[str] | None = None
) -> Iterator[RawMessage]:
    """Convenience: messages of one or several files, merged by log time."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    return merged(open_readers(paths), topics)

"""The records of one MCAP file in order, every check its writer paid for made on the way.

The one way the recordings are read (`reader.py`): record by record from the start, as
mcap's `StreamReader` reads (the records of each chunk in its place), so that a file whose
writer was killed, or is still writing, reads up to where it ends. On the way:

- each chunk decompresses to its `uncompressed_size` and its records to its CRC-32
  (`uncompressed_crc`, which the writer computes for every chunk), and they parse;
- each attachment matches its CRC, and the data section its CRC (`DataEnd`) where the
  writer wrote one (asmq's does; older recordings have 0, "not computed");
- each message index lists its chunk's messages;
- the summary matches its CRC (the footer's), and the data section matches the summary:
  each chunk its chunk index (times, place, sizes, message indexes), the messages the
  statistics' counts, attachments and metadata their indexes, schemas and channels their
  copies; the file ends with the MCAP magic.

A file that ends inside a record is cut short (`truncated`, and `problem` says where), not
damaged; unless it ends as a complete file does (a footer and the magic), when a record
that runs past its end is damage. Damage is one `DamagedRecording`, one line naming the
file and what is wrong. mcap's own `StreamReader(validate_crcs=True)` checks the chunks'
CRCs and the data section's but neither the summary's nor the attachments', and computes
them with zlib; here they are ISA-L's CRC-32 (as the writer's: ~20x zlib's speed).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

import zstandard
from isal.isal_zlib import crc32
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from asmq.services.errors import DamagedRecording

MAGIC = b"\x89MCAP0\r\n"
RECORD_SIZE_LIMIT = 1 << 31
FOOTER_RECORD = 9 + 20
_PARSERS = {
    Opcode.HEADER: Header.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.METADATA: Metadata.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.DATA_END: DataEnd.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
    Opcode.FOOTER: Footer.read,
}
_KNOWN = {int(op) for op in Opcode}
_BAD_PARSE = (McapError, struct.error, UnicodeDecodeError, ValueError, OverflowError)


def _name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"unknown (opcode {opcode:#04x})"


def _reserved(opcode: int) -> bool:
    """Not an MCAP record and not an extension's (0x80 and up): no writer writes it."""
    return opcode not in _KNOWN and opcode < 0x80


@dataclass
class _Chunk:
    """What the data section says of a chunk, to hold against the summary's index."""

    index: ChunkIndex
    messages: dict[int, list[tuple[int, int]]]  # channel -> (log time, offset) per message


@dataclass
class _Seen:
    """The data section as read, for the summary's checks."""

    chunks: list[_Chunk] = field(default_factory=list)
    attachments: list[AttachmentIndex] = field(default_factory=list)
    metadata: list[MetadataIndex] = field(default_factory=list)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)  # messages per channel
    first_time: int | None = None
    last_time: int = 0
    open_chunk: _Chunk | None = None  # the chunk whose message indexes follow

    def message(self, m: Message) -> None:
        self.counts[m.channel_id] = self.counts.get(m.channel_id, 0) + 1
        self.first_time = m.log_time if self.first_time is None else min(self.first_time,
                                                                         m.log_time)
        self.last_time = max(self.last_time, m.log_time)


@dataclass
class _Summary:
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    attachment_indexes: list[AttachmentIndex] = field(default_factory=list)
    metadata_indexes: list[MetadataIndex] = field(default_factory=list)
    statistics: Statistics | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)


class RecordStream:
    """`records()`: the file's records in order (a chunk's records in its place), checked;
    after them, `truncated` and `problem` say whether and where the file was cut short."""

    def __init__(self, path: Path, fh: BinaryIO):
        self.path = path
        self._fh = fh
        self.truncated = False
        self.problem: str | None = None
        self.chunk = -1  # byte offset of the chunk whose records are being yielded, or -1

    def damaged(self, what: str) -> DamagedRecording:
        return DamagedRecording(f"{self.path} is damaged: {what}")

    def records(self) -> Iterator[McapRecord]:
        fh = self._fh
        magic = fh.read(len(MAGIC))
        if magic != MAGIC:
            if MAGIC.startswith(magic):
                self._cut(0, "its magic")
                return
            raise self.damaged("its leading magic is not MCAP's")
        data_crc = crc32(magic)
        seen, summary = _Seen(), _Summary()
        summary_start = summary_crc = None  # the summary section: from the data end on
        pos = len(MAGIC)
        while True:
            head = fh.read(9)
            if len(head) < 9:
                self._cut(pos, "a record's header" if head else "")
                return
            opcode, length = struct.unpack("<BQ", head)
            if length > RECORD_SIZE_LIMIT:
                raise self.damaged(f"the {_name(opcode)} record at byte {pos:,} claims "
                                   f"{length:,} bytes")
            body = fh.read(length)
            if len(body) < length:
                self._cut(pos, f"the {_name(opcode)} record at byte {pos:,}")
                return
            if summary_start is None:
                if opcode != Opcode.DATA_END:
                    data_crc = crc32(body, crc32(head, data_crc))
            elif opcode == Opcode.FOOTER:
                summary_crc = crc32(head + body[:16], summary_crc)
            else:
                summary_crc = crc32(body, crc32(head, summary_crc))
            if opcode != Opcode.MESSAGE_INDEX:
                seen.open_chunk = None
            if opcode == Opcode.CHUNK:
                if summary_start is not None:
                    raise self.damaged(f"a chunk in the summary, at byte {pos:,}")
                self.chunk = pos
                yield from self._chunk(pos, body, seen)
                self.chunk = -1
            else:
                record = self._parse(opcode, body, pos)
                if record is None:  # an extension's record: skipped, as MCAP says
                    continue
                if summary_start is None:
                    self._data_record(record, pos, head, body, seen)
                else:
                    self._summary_record(record, pos, summary)
                if isinstance(record, DataEnd):
                    if summary_start is not None:
                        raise self.damaged(f"a second data end, at byte {pos:,}")
                    if record.data_section_crc and record.data_section_crc != data_crc:
                        raise self.damaged("its data section fails its CRC (a byte of it "
                                           "changed after it was written)")
                    summary_start, summary_crc = pos + 9 + length, 0
                if isinstance(record, Footer):
                    if summary_start is None:
                        raise self.damaged(f"a footer before its data end, at byte {pos:,}")
                    self._footer(record, pos, summary_start, summary_crc, seen, summary)
                    yield record
                    return
                yield record
            pos += 9 + length

    def chunk_at(self, offset: int) -> list[McapRecord]:
        """The records of the chunk at byte `offset`, checked as `records()` checks every
        chunk (its sizes, its CRC, its records): how a reader that has read the file once
        reads a message of it again without reading the file from its start. A file that
        holds no whole chunk there any more (replaced, or changed) is damage."""
        fh = self._fh
        fh.seek(offset)
        head = fh.read(9)
        if len(head) == 9:
            opcode, length = struct.unpack("<BQ", head)
            if opcode == Opcode.CHUNK and length <= RECORD_SIZE_LIMIT:
                body = fh.read(length)
                if len(body) == length:
                    return list(self._chunk(offset, body, _Seen()))
        raise self.damaged(f"no chunk at byte {offset:,}, where it was when it was read "
                           "(the file changed since: read it again)")

    def _cut(self, pos: int, where: str) -> None:
        """The file ends inside a record: cut short, or damaged if it ends as a whole file."""
        fh = self._fh
        size = fh.seek(0, 2)
        if size >= len(MAGIC) + FOOTER_RECORD + len(MAGIC):
            fh.seek(size - FOOTER_RECORD - len(MAGIC))
            tail = fh.read(FOOTER_RECORD + len(MAGIC))
            if tail.endswith(MAGIC) and tail[:9] == struct.pack("<BQ", Opcode.FOOTER, 20):
                raise self.damaged(f"{where} runs past the end of the file")
        self.truncated = True
        self.problem = f"ends inside {where}" if where else f"ends at byte {pos:,}"

    def _parse(self, opcode: int, body: bytes, pos: int) -> McapRecord | None:
        if _reserved(opcode):
            raise self.damaged(f"a record of no known kind (opcode {opcode:#04x}) at byte "
                               f"{pos:,}")
        try:
            if opcode == Opcode.MESSAGE:
                if len(body) < 22:
                    raise ValueError("short")
                return Message.read(ReadDataStream(BytesIO(body)), len(body))
            parse = _PARSERS.get(opcode)
            return parse(ReadDataStream(BytesIO(body))) if parse else None
        except DamagedRecording:
            raise
        except _BAD_PARSE:
            raise self.damaged(f"the {_name(opcode)} record at byte {pos:,} does not "
                               "parse") from None

    def _chunk(self, pos: int, body: bytes, seen: _Seen) -> Iterator[McapRecord]:
        where = f"the chunk at byte {pos:,}"
        try:
            start, end, size, crc, clen = struct.unpack_from("<QQQII", body, 0)
            compression = body[32:32 + clen].decode()
            (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
        except (struct.error, UnicodeDecodeError):
            raise self.damaged(f"{where}: its header does not parse") from None
        first = 40 + clen
        if first + dlen > len(body) or size > RECORD_SIZE_LIMIT:
            raise self.damaged(f"{where}: its header's sizes do not fit it")
        data = memoryview(body)[first:first + dlen]
        if compression == "zstd":
            try:
                raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
            except zstandard.ZstdError:
                raise self.damaged(f"{where} does not decompress") from None
        elif compression == "":
            raw = bytes(data)
        else:
            raise self.damaged(f"{where}: unknown compression {compression!r}")
        if len(raw) != size:
            raise self.damaged(f"{where} decompresses to {len(raw):,} bytes, its header "
                               f"says {size:,}")
        if crc and crc32(raw) != crc:
            raise self.damaged(f"{where} fails its CRC (its records changed after they "
                               "were written)")
        records, messages = self._chunk_records(raw, where)
        times = [t for entries in messages.values() for t, _ in entries]
        if times and (start, end) != (min(times), max(times)):
            raise self.damaged(f"{where}: its header's times are not its messages'")
        chunk = _Chunk(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=pos,
            chunk_length=9 + len(body), message_index_offsets={}, message_index_length=0,
            compression=compression, compressed_size=dlen, uncompressed_size=size,
        ), messages)
        seen.chunks.append(chunk)
        seen.open_chunk = chunk
        for record in records:
            if isinstance(record, Message):
                seen.message(record)
            elif isinstance(record, Schema):
                seen.schemas[record.id] = record
            elif isinstance(record, Channel):
                seen.channels[record.id] = record
        yield from records

    def _chunk_records(self, raw: bytes, where: str):
        stream = ReadDataStream(BytesIO(raw))
        records: list[McapRecord] = []
        messages: dict[int, list[tuple[int, int]]] = {}
        try:
            while stream.count < len(raw):
                start = stream.count
                opcode, length = stream.read1(), stream.read8()
                if start + 9 + length > len(raw):
                    raise ValueError("a record past the chunk's end")
                if opcode == Opcode.MESSAGE:
                    if length < 22:
                        raise ValueError("a short message")
                    record = Message.read(stream, length)
                    messages.setdefault(record.channel_id, []).append((record.log_time, start))
                elif opcode == Opcode.CHANNEL:
                    record = Channel.read(stream)
                elif opcode == Opcode.SCHEMA:
                    record = Schema.read(stream)
                elif _reserved(opcode) or opcode in _KNOWN:
                    raise ValueError(f"a {_name(opcode)} record in a chunk")
                else:
                    record = None
                rest = start + 9 + length - stream.count
                if rest < 0:
                    raise ValueError("a record longer than it says")
                stream.read(rest)
                if record is not None:
                    records.append(record)
        except _BAD_PARSE:
            raise self.damaged(f"{where}: its records do not parse") from None
        return records, messages

    def _data_record(self, record, pos: int, head: bytes, body: bytes, seen: _Seen) -> None:
        length = len(head) + len(body)
        if isinstance(record, Message):
            seen.message(record)
        elif isinstance(record, Schema):
            seen.schemas[record.id] = record
        elif isinstance(record, Channel):
            seen.channels[record.id] = record
        elif isinstance(record, Attachment):
            (crc,) = struct.unpack_from("<I", body, len(body) - 4)
            if crc and crc32(body[:-4]) != crc:
                raise self.damaged(f"the attachment {record.name!r} at byte {pos:,} fails "
                                   "its CRC")
            seen.attachments.append(AttachmentIndex(
                offset=pos, length=length, log_time=record.log_time,
                create_time=record.create_time, data_size=len(record.data), name=record.name,
                media_type=record.media_type))
        elif isinstance(record, Metadata):
            seen.metadata.append(MetadataIndex(offset=pos, length=length, name=record.name))
        elif isinstance(record, MessageIndex):
            chunk = seen.open_chunk
            if chunk is None or chunk.messages.get(record.channel_id) != record.records:
                raise self.damaged(f"the message index at byte {pos:,} does not list its "
                                   "chunk's messages")
            chunk.index.message_index_offsets[record.channel_id] = pos
            chunk.index.message_index_length += length
        elif not isinstance(record, (Header, DataEnd)):
            raise self.damaged(f"a {_name(_opcode(record))} record in the data section, at "
                               f"byte {pos:,}")

    def _summary_record(self, record, pos: int, summary: _Summary) -> None:
        if isinstance(record, ChunkIndex):
            summary.chunk_indexes.append(record)
        elif isinstance(record, AttachmentIndex):
            summary.attachment_indexes.append(record)
        elif isinstance(record, MetadataIndex):
            summary.metadata_indexes.append(record)
        elif isinstance(record, Statistics):
            summary.statistics = record
        elif isinstance(record, Schema):
            summary.schemas[record.id] = record
        elif isinstance(record, Channel):
            summary.channels[record.id] = record
        elif not isinstance(record, (SummaryOffset, Footer)):
            raise self.damaged(f"a {_name(_opcode(record))} record in the summary, at byte "
                               f"{pos:,}")

    def _footer(self, footer: Footer, pos: int, summary_start: int, summary_crc: int,
                seen: _Seen, summary: _Summary) -> None:
        if footer.summary_crc and footer.summary_crc != summary_crc:
            raise self.damaged("its summary fails its CRC (a byte of its index or its footer "
                               "changed after it was written)")
        has_summary = pos > summary_start
        if footer.summary_start != (summary_start if has_summary else 0) or (
                footer.summary_offset_start and not
                summary_start <= footer.summary_offset_start <= pos):
            raise self.damaged("its footer does not point at its summary")
        tail = self._fh.read(len(MAGIC) + 1)
        if tail != MAGIC:
            if MAGIC.startswith(tail):
                self._cut(pos, "its trailing magic")
                return
            raise self.damaged("its trailing magic is not MCAP's" if tail[:8] != MAGIC
                               else "bytes after its end")
        if has_summary:
            self._match_summary(seen, summary)

    def _match_summary(self, seen: _Seen, summary: _Summary) -> None:
        """The data section against the summary (whose CRC held)."""
        if summary.chunk_indexes and len(summary.chunk_indexes) != len(seen.chunks):
            raise self.damaged(f"its summary indexes {len(summary.chunk_indexes):,} chunks, "
                               f"its data section holds {len(seen.chunks):,}")
        for index, chunk in zip(summary.chunk_indexes, seen.chunks):
            if index != chunk.index:
                raise self.damaged(f"the chunk at byte {chunk.index.chunk_start_offset:,} "
                                   "or its message indexes differ from the summary's index "
                                   "of it")
        for kind, listed, found in (("attachment", summary.attachment_indexes,
                                     seen.attachments),
                                    ("metadata", summary.metadata_indexes, seen.metadata)):
            if listed and listed != found:
                raise self.damaged(f"its {kind} records differ from the summary's index of "
                                   "them")
        for kind, copies, found in (("schema", summary.schemas, seen.schemas),
                                    ("channel", summary.channels, seen.channels)):
            for key, record in copies.items():
                if key in found and found[key] != record:
                    raise self.damaged(f"{kind} {key} differs from its copy in the summary")
        stats = summary.statistics
        if stats is not None:
            messages = sum(seen.counts.values())
            said = (stats.message_count, dict(stats.channel_message_counts),
                    stats.chunk_count, stats.attachment_count, stats.metadata_count,
                    stats.message_start_time, stats.message_end_time)
            found = (messages, {k: v for k, v in seen.counts.items()}, len(seen.chunks),
                     len(seen.attachments), len(seen.metadata),
                     seen.first_time or 0, seen.last_time)
            if said != found:
                raise self.damaged("its records differ from its summary's statistics")


def _opcode(record: McapRecord) -> int:
    name = type(record).__name__
    snake = "".join("_" + c if c.isupper() else c for c in name).lstrip("_").upper()
    return int(Opcode[snake])

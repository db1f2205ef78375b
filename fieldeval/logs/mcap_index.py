"""MCAP records and the index of a file's loadable pieces (chunks, runs of top-level
messages), built from the summary section or, when that is unreadable, by a linear scan of
record headers (chunk payloads are skipped, not decompressed). A record that is cut off or
unreadable ends the scan and is reported as a :class:`Damage`. Reading the indexed pieces,
and checking every one of them once when a log opens, is :mod:`.salvage`'s job."""

from __future__ import annotations

import io
import os
import struct
import zlib
from array import array
from dataclasses import dataclass, field
from typing import IO

from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Metadata, Schema

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT = 0x06, 0x07, 0x08, 0x09
OP_ATTACHMENT_INDEX, OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX = 0x0A, 0x0B, 0x0C, 0x0D
OP_SUMMARY_OFFSET, OP_DATA_END = 0x0E, 0x0F

REC = struct.Struct("<BQ")          # opcode, record length
MSG = struct.Struct("<HIQQ")        # channel id, sequence, log time, publish time
CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc
U16, U32, U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")

#: A run of un-chunked top-level messages is loaded in pieces of at most this size.
RUN_BYTES = 4 * 1024 * 1024


@dataclass
class Unit:
    """One loadable piece of the data section: a Chunk record, or a run of top-level
    (un-chunked) records that is read straight from the file."""

    offset: int                 # byte offset of the chunk record (or of the run)
    length: int                 # bytes, including opcode and length prefix
    start_ns: int
    end_ns: int
    is_chunk: bool = True
    message_index_offsets: dict[int, int] = field(default_factory=dict)
    channel_counts: dict[int, int] | None = None   # channel id -> messages, when known
    log_times: dict[int, array] | None = None      # channel id -> log times of its messages (verify)


@dataclass(frozen=True)
class Damage:
    """A part of an MCAP file that could not be read."""

    offset: int                 # byte offset where the damage starts
    reason: str                 # e.g. "chunk CRC mismatch", "file ends inside a Chunk record"
    start_ns: int | None        # log-time range of the lost messages, when known
    end_ns: int | None
    lost_by_channel: dict[int, int] | None   # None: count unknown
    to_end_of_file: bool = False   # nothing after `offset` could be read
    length: int | None = None      # bytes of the damaged unit (None: to the end of the file)
    #: lower bound per channel, from the records that still parse (when the exact count is unknown)
    partial_by_channel: dict[int, int] | None = None

    @property
    def lost(self) -> int | None:
        return None if self.lost_by_channel is None else sum(self.lost_by_channel.values())


@dataclass
class McapIndex:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    units: list[Unit]                       # sorted by (start_ns, offset)
    metadata: list[tuple[str, dict[str, str]]]
    channel_counts: dict[int, int] | None   # from Statistics (None: absent)
    start_ns: int | None
    end_ns: int | None
    damage: list[Damage]                    # found while indexing (scan mode) or verifying
    from_summary: bool
    #: channel id -> offset of the damaged chunk whose partly readable records gave its
    #: channel record (only when no intact copy exists)
    recovered_channels: dict[int, int] = field(default_factory=dict)
    #: message counts the summary's Statistics record promised (None: no summary)
    expected_counts: dict[int, int] | None = None
    clean_end: bool = True                  # the file ends with a footer (False: cut at a record boundary)


class UnitError(Exception):
    """A chunk that cannot be read; the message says why."""


def read_at(f: IO[bytes], offset: int, n: int) -> bytes:
    """Up to ``n`` bytes at ``offset`` (fewer at the end of the file). A positional read
    (``os.pread``) that leaves the file position alone, so that several threads can read
    one open log at once; file objects without a descriptor (``io.BytesIO``) seek."""
    try:
        fd = f.fileno() if hasattr(os, "pread") else -1
    except (AttributeError, OSError):
        fd = -1
    if fd < 0:
        f.seek(offset)
        return f.read(n)
    parts, got = [], 0
    while got < n:
        part = os.pread(fd, n - got, offset + got)
        if not part:
            break
        parts.append(part)
        got += len(part)
    return parts[0] if len(parts) == 1 else b"".join(parts)


def read_exact(f: IO[bytes], offset: int, n: int) -> bytes:
    data = read_at(f, offset, n)
    if len(data) != n:
        raise UnitError(f"file ends at byte {offset + len(data)}, {n - len(data)} bytes short")
    return data


def index_from_summary(f: IO[bytes], size: int) -> McapIndex | None:
    """Index a healthy file from its summary section; None when the footer or summary is
    missing, unreadable or has no chunk index (then :func:`index_by_scan` is needed)."""
    from mcap.reader import SeekingReader

    if size < 2 * len(MAGIC) + 9:
        return None
    try:
        f.seek(size - len(MAGIC))
        if f.read(len(MAGIC)) != MAGIC:
            return None
        f.seek(0)
        summary = SeekingReader(f).get_summary()
        if summary is None:
            return None
        if not _summary_crc_ok(f, size):
            return None                          # damaged summary: the scan does not need it
        stats = summary.statistics
        has_messages = stats is None or stats.message_count > 0
        if has_messages and not summary.chunk_indexes:
            return None                          # un-chunked file: only a scan finds messages
        used = set(stats.channel_message_counts) if stats is not None else set()
        for ci in summary.chunk_indexes:
            used.update(ci.message_index_offsets)
        if (has_messages and not summary.channels) or not used <= set(summary.channels) or any(
                c.schema_id and c.schema_id not in summary.schemas for c in summary.channels.values()):
            return None                          # records only inside chunks (repeat_* off)
        units = [Unit(ci.chunk_start_offset, ci.chunk_length, ci.message_start_time,
                      ci.message_end_time, True, dict(ci.message_index_offsets))
                 for ci in summary.chunk_indexes]
        metadata = []
        for mi in summary.metadata_indexes:
            body = read_exact(f, mi.offset, mi.length)
            op, _ = REC.unpack_from(body, 0)
            if op != OP_METADATA:
                return None
            rec = Metadata.read(ReadDataStream(io.BytesIO(body[9:])))
            metadata.append((rec.name, dict(rec.metadata)))
    except Exception:       # any damage in footer/summary: fall back to the scan
        return None
    units.sort(key=lambda u: (u.start_ns, u.offset))
    if stats is not None:
        counts = dict(stats.channel_message_counts)
        start = stats.message_start_time if stats.message_count else None
        end = stats.message_end_time if stats.message_count else None
    else:
        counts = None
        start = min((u.start_ns for u in units), default=None)
        end = max((u.end_ns for u in units), default=None)
    return McapIndex(dict(summary.schemas), dict(summary.channels), units, metadata, counts,
                     start, end, [], True, expected_counts=counts)


def _summary_crc_ok(f: IO[bytes], size: int) -> bool:
    """The footer's summary CRC: all bytes from the summary start through the footer's
    summary_offset_start field (0 = not written)."""
    footer_at = size - len(MAGIC) - 29            # opcode, length, 8 + 8 + 4 bytes
    head = read_exact(f, footer_at, 29)
    op, _, summary_start, _, crc = struct.unpack("<BQQQI", head)
    if op != OP_FOOTER or not 0 < summary_start <= footer_at:
        return op == OP_FOOTER and summary_start == 0
    if crc == 0:
        return True
    f.seek(summary_start)
    value, left = 0, footer_at + 25 - summary_start
    while left > 0:
        block = f.read(min(left, 1 << 20))
        if not block:
            return False
        value = zlib.crc32(block, value)
        left -= len(block)
    return value == crc


def chunk_head(body: bytes) -> tuple[int, int, int, int, str, int]:
    """(start, end, uncompressed size, crc, compression, records length) of a Chunk body."""
    start, end, usize, crc = CHUNK_HEAD.unpack_from(body, 0)
    (clen,) = U32.unpack_from(body, 28)
    compression = bytes(body[32:32 + clen]).decode("utf-8")
    (rlen,) = U64.unpack_from(body, 32 + clen)
    return start, end, usize, crc, compression, rlen


@dataclass
class _Scan:
    """What a scan of top-level records has found so far."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    units: list[Unit] = field(default_factory=list)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)
    run: Unit | None = None          # the run of top-level messages being extended
    last_chunk: Unit | None = None   # the chunk whose message indexes may follow
    clean_end: bool = True

    def stop(self, pos: int, reason: str, unit_start: int | None = None, unit_end: int | None = None) -> None:
        self.damage.append(Damage(pos, reason, unit_start, unit_end, None, to_end_of_file=True))


def index_by_scan(f: IO[bytes], size: int) -> McapIndex:
    """Index a file by walking its top-level records from the start, reading only record
    headers (and small records). Stops at the footer, at the data-end record, or at the
    first record that is cut off or unreadable, which is reported as damage."""
    scan = _Scan()
    pos = len(MAGIC)
    f.seek(0)
    if f.read(len(MAGIC)) != MAGIC:
        raise UnitError("no MCAP magic at the start of the file")
    while True:
        f.seek(pos)
        head = f.read(9)
        if len(head) == 0:
            scan.clean_end = False      # cut at a record boundary (a recorder that stopped): nothing
            break                       # known to be lost
        if len(head) < 9:
            scan.stop(pos, "file ends inside a record header (truncated)")
            break
        op, length = REC.unpack(head)
        if op == 0 or OP_DATA_END < op < 0x80:      # 0x80..0xff: private records, skipped
            scan.stop(pos, f"unreadable record (opcode 0x{op:02x})")
            break
        if pos + 9 + length > size:
            _cut_record(f, scan, pos, op, length)
            break
        if op != OP_MESSAGE and op not in (OP_SCHEMA, OP_CHANNEL):
            scan.run = None
        try:
            if _scan_record(f, scan, pos, op, length):
                break
        except Exception as exc:
            scan.stop(pos, f"unreadable record (opcode 0x{op:02x}: {type(exc).__name__})")
            break
        if op not in (OP_CHUNK, OP_MESSAGE_INDEX):
            scan.last_chunk = None      # message indexes follow their chunk directly
        pos += 9 + length
    units = scan.units
    units.sort(key=lambda u: (u.start_ns, u.offset))
    return McapIndex(scan.schemas, scan.channels, units, scan.metadata, None,
                     min((u.start_ns for u in units), default=None),
                     max((u.end_ns for u in units), default=None), scan.damage, False, clean_end=scan.clean_end)


def _cut_record(f: IO[bytes], scan: _Scan, pos: int, op: int, length: int) -> None:
    """The file ends inside the record at ``pos`` (its header just read)."""
    if op == OP_CHUNK:
        part = f.read(min(length, 64))
        try:
            start, end, *_ = chunk_head(part)
            scan.stop(pos, "file ends inside a Chunk record (truncated)", start, end)
        except Exception:
            scan.stop(pos, "file ends inside a Chunk record (truncated)")
    elif op == OP_MESSAGE_INDEX:
        scan.clean_end = False      # only an index is cut: every chunk before it is whole
    else:
        scan.stop(pos, f"file ends inside a record (opcode 0x{op:02x}, truncated)")


def _scan_record(f: IO[bytes], scan: _Scan, pos: int, op: int, length: int) -> bool:
    """Take in the whole record at ``pos`` (its header just read); True at the end of the
    data section (data-end record or footer). Raises on a malformed record."""
    if op == OP_CHUNK:
        start, end, *_ = chunk_head(f.read(min(length, 64 + 1024)))
        scan.last_chunk = Unit(pos, 9 + length, start, end, True)
        scan.units.append(scan.last_chunk)
    elif op == OP_MESSAGE_INDEX:
        body = f.read(length)
        (channel_id,) = U16.unpack_from(body, 0)
        if scan.last_chunk is not None:
            scan.last_chunk.message_index_offsets[channel_id] = pos
    elif op in (OP_SCHEMA, OP_CHANNEL, OP_METADATA):
        stream = ReadDataStream(io.BytesIO(f.read(length)))
        if op == OP_SCHEMA:
            rec = Schema.read(stream)
            scan.schemas[rec.id] = rec
        elif op == OP_CHANNEL:
            rec = Channel.read(stream)
            scan.channels[rec.id] = rec
        else:
            rec = Metadata.read(stream)
            scan.metadata.append((rec.name, dict(rec.metadata)))
    elif op == OP_MESSAGE:
        if length < MSG.size:
            raise ValueError("message record too short")
        channel_id, _, log_time, _ = MSG.unpack(f.read(MSG.size))
        run = scan.run
        if run is None or run.length >= RUN_BYTES:
            run = scan.run = Unit(pos, 0, log_time, log_time, False, {}, {})
            scan.units.append(run)
        run.length = pos + 9 + length - run.offset
        run.start_ns = min(run.start_ns, log_time)
        run.end_ns = max(run.end_ns, log_time)
        run.channel_counts[channel_id] = run.channel_counts.get(channel_id, 0) + 1
    elif op in (OP_DATA_END, OP_FOOTER):
        return True
    return False

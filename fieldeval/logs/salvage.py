"""MCAP read chunk by chunk, so that damage costs only the chunks it touches.

mcap's own ``SeekingReader`` stops at the first bad chunk (``CRCValidationError``, a zstd
error, ``struct.error``) and cannot open a file whose footer is cut off. Here a file is
indexed (:mod:`.mcap_index`: from its summary section or, when that is unreadable, by a
scan of record headers); each chunk is then loaded on its own (length checks,
decompression, CRC), and a chunk that fails is reported as a :class:`Damage` and skipped.
:func:`verify` does this for every chunk once, when the log opens, so all damage is known
before anything is read. The lost messages are counted from the chunk's message-index
records, which lie outside the chunk, else (a lower bound) from the part of the chunk that
still decompresses, which also gives back schema and channel records that exist nowhere
else. A file that ends at a record boundary without its summary has lost nothing that can
be known.

Messages come out in log-time order with ties broken by file position, through a heap
that holds at most the chunks that overlap in time (usually one): constant memory.
Payloads are ``memoryview`` slices of the decompressed chunk, never copied.
"""

from __future__ import annotations

import heapq
import io
import struct
import zlib
from array import array
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import IO

from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Schema

from .mcap_index import (
    MSG,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_SCHEMA,
    REC,
    Damage,
    McapIndex,
    Unit,
    UnitError,
    chunk_head,
    read_at,
    read_exact,
)


def _decompress(compression: str, payload: bytes | memoryview, usize: int) -> bytes | memoryview:
    if compression == "":
        return payload
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(payload)
    raise UnitError(f"unsupported chunk compression {compression!r}")


def unit_records(f: IO[bytes], unit: Unit, validate_crc: bool = True) -> memoryview:
    """The records inside a unit (decompressed, CRC-checked); raises UnitError."""
    raw = memoryview(read_exact(f, unit.offset, unit.length))   # slices of it copy nothing (a chunk is MBs)
    if not unit.is_chunk:
        return raw
    op, length = REC.unpack_from(raw, 0)
    if op != OP_CHUNK or length != unit.length - 9:
        raise UnitError("chunk index points at something that is not this chunk")
    try:
        _, _, usize, crc, compression, rlen = chunk_head(raw[9:])
    except Exception as exc:
        raise UnitError(f"unreadable chunk header ({type(exc).__name__})") from None
    head = 9 + 32 + len(compression.encode()) + 8
    if head + rlen > len(raw):
        raise UnitError("chunk records run past the chunk's end")
    try:
        data = _decompress(compression, raw[head:head + rlen], usize)
    except UnitError:
        raise
    except Exception as exc:
        raise UnitError(f"chunk does not decompress ({type(exc).__name__}: {exc})") from None
    if len(data) != usize:
        raise UnitError(f"chunk decompresses to {len(data)} bytes, header says {usize}")
    if validate_crc and crc != 0 and zlib.crc32(data) != crc:
        raise UnitError("chunk CRC mismatch")
    return memoryview(data)


def parse_records(data: memoryview, wanted: Callable[[int], bool] | None, start_ns: int | None,
                  end_ns: int | None, on_channel: Callable[[Channel], None] | None = None,
                  on_schema: Callable[[Schema], None] | None = None,
                  ) -> list[tuple[int, int, int, memoryview]]:
    """Messages of a unit's records as (log_time, position, channel id, payload); filters by
    channel and by log time (inclusive bounds). Raises UnitError on a malformed record."""
    out = []
    pos, n = 0, len(data)
    lo = -1 if start_ns is None else start_ns
    hi = 1 << 64 if end_ns is None else end_ns
    unpack_rec, unpack_msg = REC.unpack_from, MSG.unpack_from
    while pos < n:
        if pos + 9 > n:
            raise UnitError(f"record header cut off at byte {pos} of the chunk")
        op, length = unpack_rec(data, pos)
        body = pos + 9
        end = body + length
        if end > n:
            raise UnitError(f"record at byte {pos} of the chunk runs past its end")
        if op == OP_MESSAGE:
            if length < MSG.size:
                raise UnitError(f"message record at byte {pos} of the chunk is too short")
            channel_id, _, log_time, _ = unpack_msg(data, body)
            if (wanted is None or wanted(channel_id)) and lo <= log_time <= hi:
                out.append((log_time, pos, channel_id, data[body + MSG.size:end]))
        elif op == OP_CHANNEL and on_channel is not None:
            on_channel(Channel.read(ReadDataStream(io.BytesIO(bytes(data[body:end])))))
        elif op == OP_SCHEMA and on_schema is not None:
            on_schema(Schema.read(ReadDataStream(io.BytesIO(bytes(data[body:end])))))
        pos = end
    return out


def message_index_counts(f: IO[bytes], unit: Unit) -> dict[int, int] | None:
    """Messages per channel in a chunk, from its message-index records (None if the chunk
    has none or they are unreadable)."""
    if unit.channel_counts is not None:
        return dict(unit.channel_counts)
    if not unit.message_index_offsets:
        return None
    counts = {}
    try:
        for channel_id, offset in unit.message_index_offsets.items():
            head = read_exact(f, offset, 9 + 6)
            op, length = REC.unpack_from(head, 0)
            cid, nbytes = struct.unpack_from("<HI", head, 9)
            if op != OP_MESSAGE_INDEX or cid != channel_id or nbytes % 16 or nbytes + 6 > length:
                return None
            counts[channel_id] = nbytes // 16
    except Exception:
        return None
    return counts


def unit_may_hold(unit: Unit, channel_ids: set[int] | None, start_ns: int | None,
                  end_ns: int | None) -> bool:
    if start_ns is not None and unit.end_ns < start_ns:
        return False
    if end_ns is not None and unit.start_ns > end_ns:
        return False
    if channel_ids is None:
        return True
    known = unit.channel_counts if unit.channel_counts is not None else unit.message_index_offsets
    if not known:
        return True          # no index: membership unknown until loaded
    return any(c in channel_ids for c in known)


def iter_messages(f: IO[bytes], units: Iterable[Unit], channel_ids: set[int] | None,
                  start_ns: int | None, end_ns: int | None,
                  on_damage: Callable[[Unit, str], None], validate_crc: bool = True,
                  ) -> Iterator[tuple[int, int, memoryview]]:
    """(log_time, channel id, payload) in log-time order (ties: file position) over the
    given units (sorted by (start_ns, offset)); a unit that fails goes to ``on_damage``."""
    todo = [u for u in units if unit_may_hold(u, channel_ids, start_ns, end_ns)]
    wanted = None if channel_ids is None else channel_ids.__contains__
    # heap items: (log time, unit offset, position in unit, channel id, payload)
    heap: list[tuple[int, int, int, int, memoryview]] = []
    for i, unit in enumerate(todo):
        nxt = todo[i + 1] if i + 1 < len(todo) else None
        # everything not loaded yet sorts at or after (unit.start_ns, unit.offset)
        while heap and (heap[0][0], heap[0][1]) < (unit.start_ns, unit.offset):
            item = heapq.heappop(heap)
            yield item[0], item[3], item[4]
        try:
            data = unit_records(f, unit, validate_crc)
            msgs = parse_records(data, wanted, start_ns, end_ns)
        except UnitError as exc:
            on_damage(unit, str(exc))
            continue
        except Exception as exc:   # a library error we did not foresee: still one chunk
            on_damage(unit, f"{type(exc).__name__}: {exc}")
            continue
        if not msgs:
            continue
        in_order = all(msgs[k][0] <= msgs[k + 1][0] for k in range(len(msgs) - 1))
        if not heap and in_order and (nxt is None or (msgs[-1][0], unit.offset) < (nxt.start_ns, nxt.offset)):
            for t, _, cid, payload in msgs:      # common case: no overlap, no heap
                yield t, cid, payload
            continue
        for t, pos, cid, payload in msgs:
            heapq.heappush(heap, (t, unit.offset, pos, cid, payload))
    while heap:
        item = heapq.heappop(heap)
        yield item[0], item[3], item[4]


# --------------------------------------------------------------------------------------
# integrity check: every unit loaded once, up front


@dataclass
class UnitContent:
    """What a unit's records hold: messages per channel and their log times, the log-time
    span, and the schema / channel records found among them."""

    counts: dict[int, int] = field(default_factory=dict)
    times: dict[int, array] = field(default_factory=dict)   # channel id -> log times, record order
    start_ns: int | None = None
    end_ns: int | None = None
    schemas: list[Schema] = field(default_factory=list)
    channels: list[Channel] = field(default_factory=list)
    complete: bool = True      # False: parsing stopped at a malformed record


def unit_content(data: memoryview, partial: bool = False) -> UnitContent:
    """Walk the records of a unit. ``partial``: stop quietly at the first malformed or
    cut-off record (``complete`` False) instead of raising UnitError."""
    out = UnitContent()
    pos, n = 0, len(data)
    times = out.times
    lo, hi = None, None
    unpack_rec, unpack_msg = REC.unpack_from, MSG.unpack_from
    try:
        while pos < n:
            if pos + 9 > n:
                raise UnitError(f"record header cut off at byte {pos} of the chunk")
            op, length = unpack_rec(data, pos)
            end = pos + 9 + length
            if end > n:
                raise UnitError(f"record at byte {pos} of the chunk runs past its end")
            if op == OP_MESSAGE:
                if length < MSG.size:
                    raise UnitError(f"message record at byte {pos} of the chunk is too short")
                cid, _, t, _ = unpack_msg(data, pos + 9)
                if cid not in times:
                    times[cid] = array("q")
                times[cid].append(t)
                lo = t if lo is None or t < lo else lo
                hi = t if hi is None or t > hi else hi
            elif op in (OP_CHANNEL, OP_SCHEMA):
                stream = ReadDataStream(io.BytesIO(bytes(data[pos + 9:end])))
                try:
                    rec = Channel.read(stream) if op == OP_CHANNEL else Schema.read(stream)
                except Exception as exc:
                    raise UnitError(f"unreadable {'channel' if op == OP_CHANNEL else 'schema'} record "
                                    f"at byte {pos} of the chunk ({type(exc).__name__})") from None
                (out.channels if op == OP_CHANNEL else out.schemas).append(rec)
            elif op == 0 or OP_DATA_END < op < 0x80:
                raise UnitError(f"unknown record opcode 0x{op:02x} at byte {pos} of the chunk")
            pos = end
    except UnitError:
        if not partial:
            raise
        out.complete = False
    out.counts.update((cid, len(ts)) for cid, ts in times.items())
    out.start_ns, out.end_ns = lo, hi
    return out


def partial_unit_records(f: IO[bytes], offset: int, size: int) -> memoryview:
    """Best effort: the records of a damaged or cut-off chunk at ``offset`` as far as they
    decompress (no CRC check: only for counting and for schema / channel records)."""
    head = read_at(f, offset, 9)
    if len(head) < 9:
        return memoryview(b"")
    op, length = REC.unpack(head)
    raw = read_at(f, offset + 9, min(length, max(0, size - offset - 9)))
    if op != OP_CHUNK:
        return memoryview(raw) if op == OP_MESSAGE else memoryview(b"")
    try:
        _, _, usize, _, compression, rlen = chunk_head(raw)
    except Exception:
        return memoryview(b"")
    body = raw[32 + len(compression.encode()) + 8:][:rlen]
    if compression == "":
        return memoryview(body)
    out = bytearray()
    try:
        if compression == "zstd":
            import zstandard

            dobj = zstandard.ZstdDecompressor().decompressobj()
            for i in range(0, len(body), 1 << 16):
                out += dobj.decompress(body[i:i + (1 << 16)])
                if len(out) > usize:
                    break
        elif compression == "lz4":
            import lz4.frame

            dobj = lz4.frame.LZ4FrameDecompressor()
            for i in range(0, len(body), 1 << 16):
                out += dobj.decompress(body[i:i + (1 << 16)])
    except Exception:
        pass            # keep what came out before the damage
    return memoryview(bytes(out[:usize]))


def verify(f: IO[bytes], index: McapIndex, size: int) -> None:
    """Load every unit of ``index`` once (length checks, decompression, CRC) and walk its
    records: good units get exact per-channel counts and log-time spans, schema and channel
    records inside chunks join the index, damaged units move to ``index.damage`` (exact lost
    counts from their message-index records when present, else a lower bound from the
    records that still parse). ``index.channel_counts``, ``start_ns`` and ``end_ns`` then
    describe what can be read."""
    good: list[Unit] = []
    damaged: list[tuple[Unit, str]] = []
    for unit in index.units:
        try:
            content = unit_content(unit_records(f, unit))
        except UnitError as exc:
            damaged.append((unit, str(exc)))
            continue
        except Exception as exc:        # a library error we did not foresee: still one chunk
            damaged.append((unit, f"{type(exc).__name__}: {exc}"))
            continue
        for rec in content.schemas:
            index.schemas.setdefault(rec.id, rec)
        for rec in content.channels:
            index.channels.setdefault(rec.id, rec)
        unit.channel_counts, unit.log_times = content.counts, content.times
        if content.counts:
            unit.start_ns, unit.end_ns = content.start_ns, content.end_ns
            good.append(unit)
    for unit, reason in damaged:
        index.damage.append(_unit_damage(f, index, unit, reason, size))
    index.damage = [_cut_damage(f, index, d, size) if d.to_end_of_file else d for d in index.damage]
    index.damage.sort(key=lambda d: d.offset)
    good.sort(key=lambda u: (u.start_ns, u.offset))
    index.units = good
    counts: dict[int, int] = {}
    for unit in good:
        for cid, n in unit.channel_counts.items():
            counts[cid] = counts.get(cid, 0) + n
    index.channel_counts = counts
    index.start_ns = min((u.start_ns for u in good), default=None)
    index.end_ns = max((u.end_ns for u in good), default=None)


def _harvest(index: McapIndex, content: UnitContent, offset: int) -> None:
    """Schema / channel records from a damaged unit, for ids no intact record defines."""
    for rec in content.schemas:
        index.schemas.setdefault(rec.id, rec)
    for rec in content.channels:
        if rec.id not in index.channels:
            index.channels[rec.id] = rec
            index.recovered_channels[rec.id] = offset


def _unit_damage(f: IO[bytes], index: McapIndex, unit: Unit, reason: str, size: int) -> Damage:
    exact = message_index_counts(f, unit) if unit.is_chunk else None
    content = unit_content(partial_unit_records(f, unit.offset, size), partial=True) if unit.is_chunk \
        else UnitContent()
    _harvest(index, content, unit.offset)
    return Damage(unit.offset, reason, unit.start_ns, unit.end_ns, exact, False, unit.length,
                  None if exact is not None else content.counts)


def _cut_damage(f: IO[bytes], index: McapIndex, d: Damage, size: int) -> Damage:
    """A file that ends inside a record: what the cut-off chunk still holds."""
    content = unit_content(partial_unit_records(f, d.offset, size), partial=True)
    _harvest(index, content, d.offset)
    start = d.start_ns if d.start_ns is not None else content.start_ns
    return Damage(d.offset, d.reason, start, d.end_ns, None, True, None, content.counts)

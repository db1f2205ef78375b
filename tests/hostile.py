"""Hostile inputs for fieldeval, made by code from the sample log ``zhou2021_E1.mcap``.

Nothing here is committed as a blob: every damaged log, pipeline file or valve fit is made
at test time. Logs are rewritten message by message (``read_log`` / ``write_log``: the
``mcap`` library reads and writes the records, rosbags' typestore decodes and re-encodes
the one message that is changed; every other payload is copied byte for byte), or cut and
flipped at the byte level (``cut``, ``damage_chunk``, ``remove_summary``).

A generator that changes samples which a correct replay must *drop* also writes the
"clean part": the same log without exactly those messages (``Made.reference``), and says
how many messages of which topic must be counted as dropped (``Made.dropped``). A replay
of the hostile log must then give the metrics of a replay of the reference.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import breakup_chunk, make_reader
from mcap.records import Chunk, Message
from mcap.writer import CompressionType, Writer

from fieldeval.logs.msgdefs import typestore

ROOT = Path(__file__).resolve().parent.parent
E1 = ROOT / "sample_logs" / "zhou2021_E1.mcap"
PIPELINES = ROOT / "pipelines"

FRAMES = "/camera/image/compressed"
CAMERA_INFO = "/camera/camera_info"
WHEELS = "/wheel/joint_states"
PRESSURE = "/boom/pressure"
VALVES = "/valves/command"
GT_STAINS = "/ground_truth/stains"
GT_TOPICS = ("/ground_truth/plants", "/ground_truth/boxes", "/ground_truth/boom_pose", GT_STAINS)
YEAR_NS = 365 * 86_400 * 1_000_000_000
CHUNK_SIZE = 256 * 1024


# --------------------------------------------------------------------------------------
# reading and writing logs message by message


@dataclass
class Msg:
    """One message of a log: its channel, times and serialized CDR payload."""

    topic: str
    msgtype: str           # ROS 2 name, e.g. "sensor_msgs/msg/JointState"
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    index: int             # 0-based position among the messages of its topic


@dataclass
class LogContent:
    """Everything needed to write a log back: channels with their schemas, messages, metadata."""

    profile: str
    # topic, schema name, schema encoding, schema data, message encoding, metadata
    channels: list[tuple[str, str, str, bytes, str, dict]]
    messages: list[Msg]
    metadata: dict[str, dict[str, str]]

    def of(self, topic: str) -> list[Msg]:
        return [m for m in self.messages if m.topic == topic]

    def replace(self, messages: Iterable[Msg] | None = None, metadata: dict | None = None) -> LogContent:
        return LogContent(self.profile, self.channels, list(self.messages if messages is None else messages),
                          self.metadata if metadata is None else metadata)


def read_log(path: Path = E1) -> LogContent:
    """All messages of an intact MCAP file, in file order, with their channels and metadata."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        channels = []
        for cid in sorted(summary.channels):
            ch = summary.channels[cid]
            sc = summary.schemas[ch.schema_id]
            channels.append((ch.topic, sc.name, sc.encoding, sc.data, ch.message_encoding, dict(ch.metadata)))
        counts: dict[str, int] = {}
        messages = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            i = counts.get(channel.topic, 0)
            counts[channel.topic] = i + 1
            messages.append(Msg(channel.topic, schema.name, message.log_time, message.publish_time,
                                bytes(message.data), i))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return LogContent(header.profile, channels, messages, metadata)


def write_log(path: Path, content: LogContent, chunk_size: int = CHUNK_SIZE) -> Path:
    """Write ``content`` as a ROS 2 MCAP file (zstd chunks, CRCs, summary), channels in the
    same order (hence with the same ids) as they were read."""
    path = Path(path)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile=content.profile, library="fieldeval tests/hostile.py")
        schema_ids: dict[str, int] = {}
        channel_ids: dict[str, int] = {}
        for topic, sname, senc, sdata, menc, meta in content.channels:
            if sname not in schema_ids:
                schema_ids[sname] = w.register_schema(sname, senc, sdata)
            channel_ids[topic] = w.register_channel(topic, menc, schema_ids[sname], meta)
        for name, data in content.metadata.items():
            w.add_metadata(name, data)
        for m in content.messages:
            w.add_message(channel_ids[m.topic], m.log_time_ns, m.data, m.publish_time_ns)
        w.finish()
    return path


def decode(m: Msg):
    """The rosbags object of one message."""
    return typestore(2).deserialize_cdr(m.data, m.msgtype)


def encode(m: Msg, obj) -> Msg:
    """``m`` with its payload replaced by the serialized ``obj``."""
    return dataclasses.replace(m, data=bytes(typestore(2).serialize_cdr(obj, m.msgtype)))


def stamp_of(obj) -> int:
    return int(obj.header.stamp.sec) * 1_000_000_000 + int(obj.header.stamp.nanosec)


def with_stamp(obj, t_ns: int):
    """A copy of a message object with header.stamp = t_ns (t_ns >= 0)."""
    time_type = typestore(2).types["builtin_interfaces/msg/Time"]
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return dataclasses.replace(obj, header=dataclasses.replace(obj.header, stamp=time_type(sec=sec, nanosec=nsec)))


@dataclass
class Made:
    """A hostile input, and what a correct replay must do with it."""

    path: Path
    reference: Path | None = None                             # the clean part (same log without the dropped messages)
    dropped: dict[str, int] = field(default_factory=dict)     # topic -> messages a replay must drop and count
    note: str = ""


def _edit(src: Path, dst: Path, edit: Callable[[LogContent], tuple[list[Msg], set[int]]],
          note: str, with_reference: bool = True) -> Made:
    """Rewrite ``src`` with ``edit(content) -> (messages, ids of the messages to be dropped)``;
    the reference is the edited log without the to-be-dropped messages."""
    content = read_log(src)
    messages, drop = edit(content)
    write_log(dst, content.replace(messages))
    made = Made(Path(dst), note=note)
    if with_reference:
        ref = Path(dst).with_name(Path(dst).stem + ".reference.mcap")
        write_log(ref, content.replace([m for m in messages if id(m) not in drop]))
        made.reference = ref
    for m in messages:
        if id(m) in drop:
            made.dropped[m.topic] = made.dropped.get(m.topic, 0) + 1
    return made


def _patched(messages: list[Msg], topic: str, fn: Callable[[Msg], Msg | None]) -> list[Msg]:
    """``messages`` with every message of ``topic`` replaced by ``fn(m)`` (the same object when
    ``fn`` returns None)."""
    out = []
    for m in messages:
        if m.topic == topic:
            new = fn(m)
            out.append(m if new is None else new)
        else:
            out.append(m)
    return out


# --------------------------------------------------------------------------------------
# logs: base logs


def short_base(dst: Path, seconds: float = 8.0, src: Path = E1) -> Path:
    """The first ``seconds`` of E1 (every message of log time < t0 + seconds; the end-of-run
    stains message goes with the rest): a faster base for the replay-and-compare cases."""
    content = read_log(src)
    t0 = min(m.log_time_ns for m in content.messages)
    end = t0 + round(seconds * 1e9)
    kept = [m for m in content.messages if m.log_time_ns < end]
    content.channels = [c for c in content.channels if any(m.topic == c[0] for m in kept)]
    return write_log(dst, content.replace(kept))


def without_ground_truth(src: Path, dst: Path) -> Made:
    """The same log without any ground-truth topic."""
    content = read_log(src)
    content.channels = [c for c in content.channels if c[0] not in GT_TOPICS]
    write_log(dst, content.replace([m for m in content.messages if m.topic not in GT_TOPICS]))
    return Made(Path(dst), note="no ground-truth topics")


# --------------------------------------------------------------------------------------
# logs: timestamps and values


def wheel_stamps_jump_back(src: Path, dst: Path, jump_s: float = 1.0) -> Made:
    """From the middle wheel message on, every wheel header stamp is ``jump_s`` earlier (a
    clock jump). The messages after the jump whose stamp is not later than the last stamp
    before it must be dropped."""
    def edit(c: LogContent):
        wheels = c.of(WHEELS)
        k = len(wheels) // 2
        last_ns = stamp_of(decode(wheels[k - 1]))
        drop: set[int] = set()

        def fn(m: Msg):
            if m.index < k:
                return None
            obj = decode(m)
            new = encode(m, with_stamp(obj, stamp_of(obj) - round(jump_s * 1e9)))
            if stamp_of(decode(new)) <= last_ns:
                drop.add(id(new))
            return new
        return _patched(c.messages, WHEELS, fn), drop
    return _edit(src, dst, edit, f"wheel stamps jump back {jump_s} s at the middle message")


def wheel_repeated_stamps(src: Path, dst: Path, n: int = 60) -> Made:
    """``n`` consecutive wheel messages (from the middle one) all carry the first one's
    stamp; the ``n - 1`` repeats must be dropped."""
    def edit(c: LogContent):
        wheels = c.of(WHEELS)
        k = len(wheels) // 2
        t_ns = stamp_of(decode(wheels[k]))
        drop: set[int] = set()

        def fn(m: Msg):
            if not k < m.index < k + n:
                return None
            new = encode(m, with_stamp(decode(m), t_ns))
            drop.add(id(new))
            return new
        return _patched(c.messages, WHEELS, fn), drop
    return _edit(src, dst, edit, f"{n} wheel messages with one stamp")


def one_stamp(src: Path, dst: Path, topic: str, stamp: Callable[[int], int], what: str,
              which: float = 0.5) -> Made:
    """One message of ``topic`` (at fraction ``which`` of its messages) gets header stamp
    ``stamp(old_stamp_ns)``; it must be dropped."""
    def edit(c: LogContent):
        k = int(len(c.of(topic)) * which)
        drop: set[int] = set()

        def fn(m: Msg):
            if m.index != k:
                return None
            new = encode(m, with_stamp(decode(m), stamp(stamp_of(decode(m)))))
            drop.add(id(new))
            return new
        return _patched(c.messages, topic, fn), drop
    return _edit(src, dst, edit, what)


def stamp_far_in_future(src: Path, dst: Path, topic: str) -> Made:
    """One message of ``topic`` stamped a year after it was logged."""
    return one_stamp(src, dst, topic, lambda t: t + YEAR_NS, f"one {topic} stamp a year in the future")


def valve_stamp_far_in_future(src: Path, dst: Path) -> Made:
    """The middle valve command that opens a valve, stamped a year in the future."""
    content = read_log(src)
    valves = content.of(VALVES)
    opening = [m.index for m in valves if any(bool(v) for v in decode(m).open)]
    which = (opening[len(opening) // 2] + 0.5) / len(valves)
    return one_stamp(src, dst, VALVES, lambda t: t + YEAR_NS, "one valve command stamped a year in the future", which)


def wheel_stamp_epoch0(src: Path, dst: Path) -> Made:
    """One wheel message (the middle one) stamped 1970-01-01T00:00:00."""
    return one_stamp(src, dst, WHEELS, lambda t: 0, "one wheel stamp at epoch 0")


def wheel_position_nan(src: Path, dst: Path) -> Made:
    """The left wheel position of the middle wheel message is NaN; it must be dropped."""
    def edit(c: LogContent):
        k = len(c.of(WHEELS)) // 2
        drop: set[int] = set()

        def fn(m: Msg):
            if m.index != k:
                return None
            obj = decode(m)
            pos = np.array(obj.position, dtype=np.float64)
            pos[list(obj.name).index("wheel_left_joint")] = math.nan
            new = encode(m, dataclasses.replace(obj, position=pos))
            drop.add(id(new))
            return new
        return _patched(c.messages, WHEELS, fn), drop
    return _edit(src, dst, edit, "NaN left wheel position in the middle message")


def pressure_value(src: Path, dst: Path, value: float) -> Made:
    """The middle pressure sample is ``value`` (NaN, inf, -inf); it must be dropped."""
    def edit(c: LogContent):
        k = len(c.of(PRESSURE)) // 2
        drop: set[int] = set()

        def fn(m: Msg):
            if m.index != k:
                return None
            new = encode(m, dataclasses.replace(decode(m), fluid_pressure=float(value)))
            drop.add(id(new))
            return new
        return _patched(c.messages, PRESSURE, fn), drop
    return _edit(src, dst, edit, f"one pressure sample = {value}")


def swapped_frame_stamps(src: Path, dst: Path) -> Made:
    """Frames k and k+1 (the middle pair) carry each other's header stamps: frame k+1's
    stamp goes back, so frame k+1 must be dropped (frame k keeps the later stamp)."""
    def edit(c: LogContent):
        frames = c.of(FRAMES)
        k = len(frames) // 2
        s_k, s_k1 = stamp_of(decode(frames[k])), stamp_of(decode(frames[k + 1]))
        drop: set[int] = set()

        def fn(m: Msg):
            if m.index == k:
                return encode(m, with_stamp(decode(m), s_k1))
            if m.index == k + 1:
                new = encode(m, with_stamp(decode(m), s_k))
                drop.add(id(new))
                return new
            return None
        return _patched(c.messages, FRAMES, fn), drop
    return _edit(src, dst, edit, "two consecutive frames with swapped stamps")


def _frame_data(src: Path, dst: Path, jpeg: Callable[[bytes], bytes], what: str, which: float = 0.5,
                drop_it: bool = True) -> Made:
    """The frame at fraction ``which`` gets image data ``jpeg(old_data)``."""
    def edit(c: LogContent):
        k = int(len(c.of(FRAMES)) * which)
        drop: set[int] = set()

        def fn(m: Msg):
            if m.index != k:
                return None
            obj = decode(m)
            new = encode(m, dataclasses.replace(obj, data=np.frombuffer(jpeg(bytes(obj.data)), np.uint8)))
            if drop_it:
                drop.add(id(new))
            return new
        return _patched(c.messages, FRAMES, fn), drop
    return _edit(src, dst, edit, what, with_reference=drop_it)


def truncated_jpeg(src: Path, dst: Path) -> Made:
    """The middle frame's JPEG cut after half its bytes; the frame must be skipped."""
    return _frame_data(src, dst, lambda d: d[:len(d) // 2], "the middle frame's JPEG cut in half")


def huge_jpeg(width: int = 12000, height: int = 9000) -> bytes:
    """A real, decodable width x height grey JPEG (soil-coloured, a green square)."""
    img = np.full((height, width), 90, np.uint8)
    img[height // 3:height // 2, width // 3:width // 2] = 160
    ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 50])
    assert ok
    return enc.tobytes()


def oversized_frame(src: Path, dst: Path) -> Made:
    """The middle frame replaced by a 12000x9000 JPEG; it must be skipped as oversized."""
    big = huge_jpeg()
    return _frame_data(src, dst, lambda d: big, "the middle frame is a 12000x9000 JPEG")


def forge_jpeg_size(data: bytes, width: int = 65000, height: int = 65000) -> bytes:
    """The JPEG with the size in its start-of-frame marker (SOF0..SOF2) replaced."""
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError("not a JPEG marker sequence")
        marker = data[i + 1]
        seg_len = struct.unpack(">H", data[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            out = bytearray(data)
            out[i + 5:i + 9] = struct.pack(">HH", height, width)
            return bytes(out)
        i += 2 + seg_len
    raise ValueError("no SOF marker")


def forged_jpeg_header(src: Path, dst: Path) -> Made:
    """The middle frame's JPEG header claims 65000 x 65000 px; the frame must be skipped."""
    return _frame_data(src, dst, forge_jpeg_size, "the middle frame's JPEG header claims 65000x65000 px")


def larger_first_frame(src: Path, dst: Path, factor: int = 4) -> Made:
    """The first frame re-encoded at ``factor`` times its size; the other frames must be
    processed exactly as in the unchanged log (no reference: compare with the base)."""
    def bigger(d: bytes) -> bytes:
        img = cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR)
        ok, enc = cv2.imencode(".jpg", cv2.resize(img, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST))
        assert ok
        return enc.tobytes()
    return _frame_data(src, dst, bigger, f"the first frame is {factor}x larger", which=0.0, drop_it=False)


def camera_info(src: Path, dst: Path, **k_entries: float) -> Made:
    """Every CameraInfo message with some of fx, fy, cx, cy replaced."""
    where = {"fx": 0, "fy": 4, "cx": 2, "cy": 5}

    def edit(c: LogContent):
        def fn(m: Msg):
            obj = decode(m)
            k = np.array(obj.k, dtype=np.float64)
            for name, v in k_entries.items():
                k[where[name]] = v
            return encode(m, dataclasses.replace(obj, k=k))
        return _patched(c.messages, CAMERA_INFO, fn), set()
    return _edit(src, dst, edit, "CameraInfo " + ", ".join(f"{k} = {v}" for k, v in k_entries.items()),
                 with_reference=False)


def valve_state_count(src: Path, dst: Path, n: int) -> Made:
    """Every valve command with ``n`` states (the first ones kept, closed ones added)."""
    def edit(c: LogContent):
        def fn(m: Msg):
            obj = decode(m)
            states = [bool(v) for v in obj.open][:n]
            states += [False] * (n - len(states))
            return encode(m, dataclasses.replace(obj, open=np.array(states, dtype=bool)))
        return _patched(c.messages, VALVES, fn), set()
    return _edit(src, dst, edit, f"valve commands with {n} states", with_reference=False)


def metadata_pipeline(src: Path, dst: Path, pipeline: str) -> Made:
    """The same log whose ``fieldeval`` metadata names ``pipeline``."""
    content = read_log(src)
    meta = {k: dict(v) for k, v in content.metadata.items()}
    meta.setdefault("fieldeval", {})["pipeline"] = pipeline
    write_log(dst, content.replace(metadata=meta))
    return Made(Path(dst), note=f"metadata names pipeline {pipeline!r}")


# --------------------------------------------------------------------------------------
# logs: byte-level damage


def chunk_spans(path: Path) -> list[tuple[int, int, int, int, set[str]]]:
    """(offset, length, first log time, last log time, topics) of every chunk, from the summary."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = []
    for ci in summary.chunk_indexes:
        topics = {summary.channels[c].topic for c in ci.message_index_offsets}
        out.append((ci.chunk_start_offset, ci.chunk_length, ci.message_start_time, ci.message_end_time, topics))
    return out


def chunk_messages(path: Path, offset: int, length: int) -> list[tuple[str, int, bytes]]:
    """(topic, log time, payload) of every message of the chunk at ``offset`` (read with
    mcap's own record parser)."""
    from mcap.data_stream import ReadDataStream

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        f.seek(offset)
        raw = f.read(length)
    assert raw[0] == 0x06, f"no chunk record at byte {offset}"
    chunk = Chunk.read(ReadDataStream(io.BytesIO(raw[9:])))
    return [(summary.channels[r.channel_id].topic, r.log_time, bytes(r.data))
            for r in breakup_chunk(chunk) if isinstance(r, Message)]


def summary_start(path: Path) -> int:
    """Byte offset where the summary section starts (from the footer)."""
    data = Path(path).read_bytes()
    footer = data[-8 - 29:-8]
    assert footer[0] == 0x02, "no footer record before the end magic"
    return struct.unpack("<Q", footer[9:17])[0]


def flip_byte(data: bytearray, offset: int) -> None:
    data[offset] ^= 0xFF


def damage_chunk(src: Path, dst: Path, index: int) -> Made:
    """A byte in the middle of chunk ``index``'s compressed records inverted (the chunk fails
    its CRC / decompression). ``reference``: the log without that chunk's messages."""
    spans = chunk_spans(src)
    offset, length, _, _, topics = spans[index]
    data = bytearray(Path(src).read_bytes())
    flip_byte(data, offset + length // 2)
    Path(dst).write_bytes(bytes(data))
    lost = chunk_messages(src, offset, length)
    ref = Path(dst).with_name(Path(dst).stem + ".reference.mcap")
    _without(src, ref, set(lost))
    counts: dict[str, int] = {}
    for topic, _, _ in lost:
        counts[topic] = counts.get(topic, 0) + 1
    return Made(Path(dst), ref, counts, f"chunk {index} of {len(spans)} damaged (topics {sorted(topics)})")


def _without(src: Path, dst: Path, lost: set[tuple[str, int, bytes]]) -> Path:
    """``src`` rewritten without the messages keyed (topic, log time, payload)."""
    content = read_log(src)
    return write_log(dst, content.replace([m for m in content.messages
                                           if (m.topic, m.log_time_ns, m.data) not in lost]))


def gt_topic_lost(src: Path, dst: Path) -> Made:
    """The chunk holding the only /ground_truth/stains message damaged: a whole ground-truth
    topic is lost (with the other messages of that chunk)."""
    spans = chunk_spans(src)
    index = next(i for i, s in enumerate(spans) if GT_STAINS in s[4])
    made = damage_chunk(src, dst, index)
    made.note = "the only ground-truth stains message is in a damaged chunk"
    return made


def remove_summary(src: Path, dst: Path, damage_first_chunk: bool = False) -> Made:
    """The file without its summary section, footer and end magic (the data section and its
    DataEnd record intact); optionally with chunk 0 (which holds the only channel records
    outside the summary) damaged too."""
    start = summary_start(src)
    data = bytearray(Path(src).read_bytes()[:start])
    note = "summary, footer and end magic removed"
    if damage_first_chunk:
        offset, length, *_ = chunk_spans(src)[0]
        flip_byte(data, offset + length // 2)
        note += "; chunk 0 damaged"
    Path(dst).write_bytes(bytes(data))
    return Made(Path(dst), note=note)


def cut(src: Path, dst: Path, fraction: float = 0.5) -> Made:
    """The file cut at ``fraction`` of its bytes. ``reference``: a log of the messages of the
    chunks that end before the cut (what salvage can recover)."""
    data = Path(src).read_bytes()
    at = int(len(data) * fraction)
    Path(dst).write_bytes(data[:at])
    lost: set[tuple[str, int, bytes]] = set()
    counts: dict[str, int] = {}
    for offset, length, *_ in chunk_spans(src):
        if offset + length > at:
            for key in chunk_messages(src, offset, length):
                lost.add(key)
                counts[key[0]] = counts.get(key[0], 0) + 1
    ref = Path(dst).with_name(Path(dst).stem + ".reference.mcap")
    _without(src, ref, lost)
    return Made(Path(dst), ref, counts, f"cut at byte {at} of {len(data)}")


# --------------------------------------------------------------------------------------
# pipelines and valve fits


def pipeline_text(name: str = "zhou2021.toml") -> str:
    return (PIPELINES / name).read_text(encoding="utf-8")


def set_key(text: str, section: str, key: str, value: str) -> str:
    """TOML text with ``key = value`` in ``[section]`` (replaced if present, else added
    right after the section header)."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.strip() == f"[{section}]")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
    for i in range(start + 1, end):
        if lines[i].split("=")[0].strip() == key:
            lines[i] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
    lines.insert(start + 1, f"{key} = {value}")
    return "\n".join(lines) + "\n"


def pipeline_with(dst: Path, section: str, key: str, value: str, base: str = "zhou2021.toml") -> Path:
    """A copy of a shipped pipeline with one value replaced (``value`` is TOML text)."""
    dst = Path(dst)
    dst.write_text(set_key(pipeline_text(base), section, key, value), encoding="utf-8")
    return dst


def non_utf8_pipeline(dst: Path) -> Path:
    """The zhou2021 pipeline with a Latin-1 comment (byte 0xE9) in it."""
    dst = Path(dst)
    dst.write_bytes(pipeline_text().encode("utf-8") + b"# r\xe9glage du terrain\n")
    return dst


def valve_fit(y1_ms: float | None = None, nan_coefficient: str | None = None) -> dict:
    """A genuine ``fieldeval valve fit --json`` result (``fit_rsm`` on a Box-Behnken design of
    a known quadratic response), optionally changed so that Y1 at the optimum is ``y1_ms``
    (by moving the Y1 model's intercept) or one Y1 coefficient is NaN."""
    from fieldeval.hydraulics.valve_rsm import FACTORS, box_behnken, fit_rsm, predict

    x = box_behnken(replicates=2)
    rng = np.random.default_rng(0)
    v, p, d = (x[f].to_numpy(float) for f in FACTORS)
    x["y1_ms"] = 40.0 + 0.8 * (v - 12) ** 2 + 0.02 * (p - 15) ** 2 + 0.3 * (d - 5) ** 2 + rng.normal(0, 0.3, len(x))
    x["y2_ms"] = 25.0 + 0.5 * (v - 12) ** 2 + 0.01 * (p - 15) ** 2 + 0.2 * (d - 5) ** 2 + rng.normal(0, 0.3, len(x))
    fit = fit_rsm(x, source="tests/hostile.py valve trials")
    if y1_ms is not None:
        xo = np.array([[fit["optimum"][f] for f in FACTORS]])
        now = float(predict(fit["models"]["y1_ms"]["coefficients"], xo)[0])
        fit["models"]["y1_ms"]["coefficients"]["b0"] += y1_ms - now
        fit["optimum"]["y1_ms"] = y1_ms
    if nan_coefficient is not None:
        fit["models"]["y1_ms"]["coefficients"][nan_coefficient] = math.nan
    return fit


def write_valve_fit(dst: Path, fit: dict) -> Path:
    """The fit as JSON (NaN written as the non-standard literal NaN, as json.dumps does)."""
    import json

    dst = Path(dst)
    dst.write_text(json.dumps(fit, indent=1), encoding="utf-8")
    return dst


def pipeline_with_valve_fit(dst: Path, fit_path: Path | str) -> Path:
    """The zhou2021 pipeline with ``valve_fit = "<fit_path>"`` in [actuate]."""
    return pipeline_with(dst, "actuate", "valve_fit", f'"{fit_path}"')


# --------------------------------------------------------------------------------------
# OS-level inputs


def fifo(dst: Path) -> Path:
    """A named pipe (nobody writes to it: opening it for reading blocks forever)."""
    dst = Path(dst)
    os.mkfifo(dst)
    return dst

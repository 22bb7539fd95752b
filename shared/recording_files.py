"""Recording files (ARCHITECTURE.md section 5): MCAP recordings, CSV recordings and labels CSV.

- MCAP: one channel per contract key, message encoding `json` (payload = `shared.schema.encode_json`: the
  message as compact JSON text, its version `v` included) with the key's JSON Schema (`jsonschema` schema
  encoding, from `shared.schema`), so Foxglove and other MCAP tools show and plot every field; log time = the
  message's `t` in ns; the recording's `meta` in a metadata record named `intap` (texts as they are, other
  values as JSON text). Files of earlier versions (message encoding `msgpack`, no schema) read as before.
  Chunks carry CRCs and are read with CRC validation; a truncated file yields every complete chunk
  (`meta["truncated"]`), each message is validated and bad ones are counted (`meta["rejected"]`) and skipped.
- rosbag2 (a folder with metadata.yaml, db3 or mcap storage) and ROS 2 MCAP bags (CDR): read and written by
  `shared.rosbag`, with the topic mapping of `shared.ros_mapping`.
- CSV: `t,fx,fy,fz,tx,ty,tz,x,y,z,qw,qx,qy,qz[,gripper_width,gripper_status]`, read by column name.
- Labels CSV: `start,end,label`, one row per skill.

`read_recording` / `write_recording` pick the format from the suffix (a folder: rosbag2); every problem with a
file raises `RecordingError` (a ValueError) whose one-line text names the file and what is wrong.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import math
import os
import struct
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import msgpack
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata
from mcap.records import Schema as McapSchema
from mcap.stream_reader import CRCValidationError, StreamReader, get_chunk_data_stream
from mcap.writer import CompressionType, Writer
from scipy.spatial.transform import Rotation, Slerp

from shared import keys, schema
from shared.clock import ClockSettings, SampleClock
from shared.recording import Recording
from shared.rosbag import RosbagError, RosTopics, is_rosbag, read_rosbag

log = logging.getLogger(__name__)

#: the message encoding this project writes, with its schema encoding; and the one of older files, still read
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
MSGPACK_ENCODING = "msgpack"
MESSAGE_ENCODINGS = (MESSAGE_ENCODING, MSGPACK_ENCODING)
PROFILE = "intap"
META_NAME = "intap"
#: meta entries that describe one read of a file, set by the reader and never written
READ_META = ("truncated", "rejected")
#: the largest uncompressed chunk read (this project writes 1 MiB chunks; a larger claim is a corrupt size)
MAX_CHUNK_BYTES = 1 << 30
#: streams whose samples are judged by their times (`shared.clock`: in order, outliers skipped)
SAMPLED_KEYS = (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER)
#: a file is read in the order of its log times (the samples' `t`) and may hold slow streams: a step of up to 1 s
#: continues a stream (a repeated time, or one far off at the very end, is still skipped)
FILE_CLOCK = ClockSettings(max_step_s=1.0)

FT_COLUMNS = ("fx", "fy", "fz", "tx", "ty", "tz")
POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
GRIPPER_COLUMNS = ("gripper_width", "gripper_status")
CSV_COLUMNS = ("t", *FT_COLUMNS, *POSE_COLUMNS)
LABEL_COLUMNS = ("start", "end", "label")


class RecordingError(ValueError):
    """A recording or labels file that cannot be read or written; the text names the file and the problem."""


# ---------------------------------------------------------------------------------------------- MCAP


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _json_value(v: Any) -> Any:
    """json.dumps fallback for the values simulators put in meta (numpy scalars/arrays, dataclasses)."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return dataclasses.asdict(v)
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def _meta_text(v: Any) -> str:
    """A metadata value as MCAP keeps it (a string): a text as itself, so that other tools show `intap record`
    and not `"intap record"`, unless it would read back as JSON (`"123"`); any other value as JSON."""
    if isinstance(v, str):
        try:
            json.loads(v)
        except ValueError:
            return v
    return json.dumps(v, default=_json_value)


def _meta_value(text: str) -> Any:
    """The inverse of `_meta_text`: JSON where the text is JSON, else the text (also another tool's plain
    strings, and the JSON-quoted strings of older files)."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def _meta_record(meta: Mapping[str, Any]) -> dict[str, str]:
    try:
        return {str(k): _meta_text(v) for k, v in meta.items() if k not in READ_META}
    except (TypeError, ValueError) as e:
        raise RecordingError(f"recording meta cannot be stored: {e}") from None


def channel_schema(key: str) -> bytes:
    """The JSON Schema of a channel (`shared.schema`'s schema of `key`), as the MCAP schema record holds it."""
    doc = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"intap/{key}",
           "description": f"InTAP payload on the key {key} (ARCHITECTURE.md section 3)",
           **schema.SCHEMAS[key].json_schema()}
    return json.dumps(doc, separators=(",", ":")).encode()


class McapRecordingWriter:
    """Writes contract messages to an MCAP file as they come (the live recorder and `write_mcap`).

    Channels (and their JSON Schemas) are registered on first use; `flush()` closes the current chunk so that a
    crash loses at most what came after it. Use as a context manager, or call `close()`. `encoding` "msgpack"
    writes a file as earlier versions did (no schemas), for the tests that read such files.
    """

    def __init__(self, path: str | os.PathLike[str], meta: Mapping[str, Any] | None = None,
                 chunk_size: int = 1024 * 1024, encoding: str = MESSAGE_ENCODING) -> None:
        if encoding not in MESSAGE_ENCODINGS:
            raise ValueError(f"unknown message encoding {encoding!r}; expected one of {', '.join(MESSAGE_ENCODINGS)}")
        self.path = Path(path)
        self.encoding = encoding
        self._encode = encode_json_sample if encoding == MESSAGE_ENCODING else schema.encode
        metadata = _meta_record(meta or {})
        self._file: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                              enable_crcs=True, enable_data_crcs=True)
        self._writer.start(profile=PROFILE, library="intap")
        self._writer.add_metadata(META_NAME, metadata)
        self._channels: dict[str, int] = {}
        self._last_t = 0.0
        self.count = 0

    def write(self, key: str, msg: Mapping[str, Any], t: float | None = None) -> None:
        """Validate and write one message; `t` (s) defaults to the message's own, else the last time seen."""
        data = self._encode(key, msg)
        self.write_packed(key, data, msg.get("t", self._last_t) if t is None else t)

    def write_packed(self, key: str, data: bytes, t: float) -> None:
        """Write one payload already encoded in this writer's encoding at time `t` (s)."""
        channel = self._channels.get(key)
        if channel is None:
            schema_id = 0
            if self.encoding == MESSAGE_ENCODING and key in schema.SCHEMAS:
                schema_id = self._writer.register_schema(name=f"intap/{key}", encoding=SCHEMA_ENCODING,
                                                         data=channel_schema(key))
            channel = self._writer.register_channel(
                topic=key, message_encoding=self.encoding, schema_id=schema_id,
                metadata={"schema_version": str(schema.SCHEMA_VERSION)},
            )
            self._channels[key] = channel
        ns = _ns(float(t))
        self._writer.add_message(channel, log_time=ns, data=data, publish_time=ns)
        self._last_t = max(self._last_t, float(t))
        self.count += 1

    def write_meta(self, meta: Mapping[str, Any]) -> None:
        """Add a metadata record; a reader merges them in file order (a later entry wins)."""
        self._writer.add_metadata(META_NAME, _meta_record(meta))

    def flush(self) -> None:
        """Close the current chunk and push everything written so far to the file."""
        self._writer.flush()

    def close(self) -> None:
        if self._file.closed:
            return
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> McapRecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_mcap(rec: Recording, path: str | os.PathLike[str]) -> None:
    """Write `rec` as an MCAP file (atomically: a temporary file renamed into place)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    try:
        with McapRecordingWriter(tmp, rec.meta) as writer:
            for key, t, msg in rec.messages():
                try:
                    writer.write(key, msg, t)
                except schema.SchemaError as e:
                    raise RecordingError(f"{path}: cannot write {key} at t={t:.6f}: {e}") from None
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


#: the vectors of the high-rate streams' payloads, for the fast path of `decode_sample`
_VECTORS: dict[str, tuple[tuple[str, int], ...]] = {
    keys.ROBOT_FT: (("f", 3), ("tau", 3)),
    keys.ROBOT_POSE: (("p", 3), ("q", 4)),
}


def _fast_sample(key: str, data: bytes) -> dict[str, Any] | None:
    """The payload if it has the exact form every writer of this project produces (all floats), else None."""
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception:  # left to schema.decode, which says what is wrong
        return None
    if type(m) is not dict or m.get("v", schema.SCHEMA_VERSION) != schema.SCHEMA_VERSION:
        return None
    t = m.get("t")
    if type(t) is not float or not 0.0 <= t <= 1e10:
        return None
    out: dict[str, Any] = {"t": t}
    if key == keys.ROBOT_GRIPPER:
        width, status = m.get("width"), m.get("status")
        if type(width) is not float or not 0.0 <= width <= 1.0 or type(status) is not int or status not in (-1, 0, 1):
            return None
        out["width"], out["status"] = width, status
    else:
        for name, n in _VECTORS[key]:
            v = m.get(name)
            if type(v) is not list or len(v) != n or not all(type(x) is float and math.isfinite(x) for x in v):
                return None
            out[name] = v
    return out if len(m) == len(out) + ("v" in m) else None


def decode_sample(key: str, data: bytes, encoding: str = MSGPACK_ENCODING) -> dict[str, Any]:
    """`schema.decode(key, data)` (or `schema.decode_json` for a JSON channel), with a fast path for the common
    exact form of the high-rate streams in msgpack.

    The fast path accepts a subset of what the schema accepts (floats where the schema takes numbers) and
    returns the same map; anything else goes through `schema.decode`, which decides and explains.
    """
    if encoding == MESSAGE_ENCODING:
        return schema.decode_json(key, data)
    if encoding != MSGPACK_ENCODING:
        raise schema.SchemaError(f"message encoding {encoding!r} is not one InTAP reads "
                                 f"({', '.join(MESSAGE_ENCODINGS)}); a ROS 2 bag (cdr) reads as a rosbag2")
    if key in SAMPLED_KEYS and len(data) <= schema.SMALL:
        msg = _fast_sample(key, data)
        if msg is not None:
            return msg
    return schema.decode(key, data)


class _StrictFile:
    """A read-only file whose short reads raise EndOfFile, so a record cut by truncation is never parsed.

    A read longer than what is left of the file fails before reading: a corrupt length field inside a
    record (which `record_size_limit` does not see) never makes Python allocate it.
    """

    def __init__(self, f: IO[bytes], size: int) -> None:
        self._f = f
        self._size = size

    def read(self, n: int = -1) -> bytes:
        if n > self._size - self._f.tell():
            raise EndOfFile()
        data = self._f.read(n)
        if n > 0 and len(data) < n:
            raise EndOfFile()
        return data


@dataclasses.dataclass
class McapContents:
    """The validated messages of one MCAP file, in log-time order, and what reading it found."""

    messages: list[tuple[str, float, dict[str, Any]]]  # (key, log time s, payload)
    meta: dict[str, Any]
    truncated: bool
    rejected: int


_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
#: one message of a file: (log time ns, order in the file, key, payload, message encoding)
RawMessage = tuple[int, int, str, bytes, str]


class _IndexSkippingReader(StreamReader):
    """The library's stream reader, less the parsing of message indexes: one entry a message, each field read
    through its byte stream, they took half of a file's reading time, and a file is read in its order here.
    Their bytes are still read (and count in the data section's CRC)."""

    def _read_record(self, opcode: int, length: int) -> Any:
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


def read_chunk(chunk: Chunk, channels: dict[int, Channel], raw: list[RawMessage]) -> list[Any]:
    """The records of a chunk as `mcap.stream_reader.breakup_chunk(chunk, validate_crc=True)` reads them
    (decompressed, its CRC checked, then record by record), its messages appended to `raw` as (log time, order,
    key, payload, encoding) and its Channel records entered in `channels` as they come; returns the Channel and
    Schema records (others are skipped). Message records (all but a few) are read here with one struct call
    each, straight into `raw`: the library's byte stream took about 13 us a message, most of the time a file
    took to read. Channel and Schema records go through the library's own readers."""
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    data = stream.read(size)
    records: list[Any] = []
    pos, n = 0, len(data)
    head, message = _MESSAGE_HEAD, Opcode.MESSAGE
    topics = {c.id: (c.topic, c.message_encoding) for c in channels.values()}
    order = len(raw)
    append = raw.append
    while pos < n:
        if pos + 9 > n:
            raise McapError(f"a record header runs past the end of its chunk ({n - pos} bytes left)")
        opcode, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        body, end = pos + 9, pos + 9 + length
        if end > n:
            raise McapError(f"a record of {length} bytes runs past the end of its chunk")
        if opcode == message:
            if length < head.size:
                raise McapError(f"a message record of {length} bytes is shorter than its header")
            channel_id, _, log_time, _ = head.unpack_from(data, body)
            try:
                topic, encoding = topics[channel_id]
            except KeyError:
                raise McapError(f"message on unknown channel {channel_id}") from None
            append((log_time, order, topic, data[body + head.size:end], encoding))
            order += 1
        elif opcode == Opcode.CHANNEL:
            ch = Channel.read(ReadDataStream(io.BytesIO(data[body:end])))
            channels[ch.id] = ch
            topics[ch.id] = (ch.topic, ch.message_encoding)
            records.append(ch)
        elif opcode == Opcode.SCHEMA:
            records.append(McapSchema.read(ReadDataStream(io.BytesIO(data[body:end]))))
        pos = end
    return records


def read_mcap_messages(path: str | os.PathLike[str]) -> McapContents:
    """Read and validate every message of an MCAP file (see the module docstring for the rules)."""
    raw, meta, truncated = _raw_messages(Path(path))
    return _decoded(Path(path), raw, meta, truncated)


def _raw_messages(path: Path) -> tuple[list[RawMessage], dict[str, Any], bool]:
    """Every message of an MCAP file as (log time ns, order, key, payload, encoding), in log-time order; the
    file's metadata; whether it was truncated."""
    channels: dict[int, Channel] = {}
    raw: list[RawMessage] = []
    meta: dict[str, Any] = {}
    truncated = False
    seen_header = False

    def take(records: Iterable[Any]) -> None:
        for r in records:
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                ch = channels.get(r.channel_id)
                if ch is None:
                    raise RecordingError(f"{path}: message on unknown channel {r.channel_id}")
                raw.append((r.log_time, len(raw), ch.topic, r.data, ch.message_encoding))
            elif isinstance(r, Metadata) and r.name == META_NAME:
                for k, v in r.metadata.items():
                    meta[k] = _meta_value(v)

    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            reader = _IndexSkippingReader(_StrictFile(f, size), emit_chunks=True, validate_crcs=True,
                                          record_size_limit=size)
            try:
                for record in reader.records:
                    if isinstance(record, Header):
                        seen_header = True
                    elif isinstance(record, Chunk):
                        if record.uncompressed_size > MAX_CHUNK_BYTES:  # a corrupt size: never allocate it
                            raise RecordingError(f"{path}: corrupt MCAP chunk (it claims "
                                                 f"{record.uncompressed_size} bytes uncompressed)")
                        try:
                            take(read_chunk(record, channels, raw))
                        except McapError as e:
                            if "unknown channel" in str(e):
                                raise RecordingError(f"{path}: {e}") from None
                            raise
                    elif isinstance(record, DataEnd | Footer):
                        continue
                    else:
                        take((record,))
            except (EndOfFile, RecordLengthLimitExceeded):  # the last record runs past the end of the file
                if not seen_header:
                    raise RecordingError(f"{path}: not an MCAP file (too short)") from None
                truncated = True
    except RecordingError:
        raise
    except OSError as e:
        raise RecordingError(f"{path}: cannot read: {e.strerror or e}") from None
    except CRCValidationError as e:
        raise RecordingError(f"{path}: corrupt MCAP file ({e})") from None
    except (zstandard.ZstdError, RuntimeError, OverflowError, MemoryError) as e:  # lz4: RuntimeError
        raise RecordingError(f"{path}: corrupt MCAP chunk ({e})") from None
    except (McapError, struct.error, ValueError) as e:
        what = str(e) or type(e).__name__
        raise RecordingError(f"{path}: not a readable MCAP file ({what})") from None

    raw.sort()
    return raw, meta, truncated


def _decoded(path: Path, raw: list[RawMessage], meta: dict[str, Any],
             truncated: bool) -> McapContents:
    """Each message decoded and checked by its schema, the robot streams judged by `shared.clock`."""
    messages: list[tuple[str, float, dict[str, Any]]] = []
    timeline: SampleClock[tuple[str, float, dict[str, Any]]] = SampleClock(SAMPLED_KEYS, FILE_CLOCK)
    rejected = 0
    first_error = ""
    for log_time, _, key, data, encoding in raw:
        try:
            msg = decode_sample(key, data, encoding)
        except schema.SchemaError as e:
            rejected += 1
            first_error = first_error or f"{key}: {e}"
            continue
        if key not in SAMPLED_KEYS:
            messages.append((key, log_time / 1e9, msg))
            continue
        judged = timeline.offer(key, msg["t"], (key, log_time / 1e9, msg))
        rejected += len(judged.rejected)
        first_error = first_error or next((r.describe() for r in judged.rejected), "")
        messages.extend(item for _, item in judged.accepted)
    if timeline.held():  # samples off their stream's time line at the very end: nothing confirms them
        rejected += timeline.held()
        first_error = first_error or f"{timeline.held()} sample(s) at the end off their stream's time line"
    if truncated:
        log.warning("%s: truncated MCAP file; read the %d messages of its complete chunks", path, len(raw))
    if rejected:
        log.warning("%s: skipped %d invalid message(s), the first: %s", path, rejected, first_error)
    return McapContents(messages, meta, truncated, rejected)


def read_mcap(path: str | os.PathLike[str]) -> Recording:
    """Read an MCAP recording; `meta` gets the file's metadata plus `truncated` and `rejected`.

    The robot streams of a file as this project writes them are decoded in batches (`_stream_arrays`); any
    other file, or one with a message that is not in that exact form or off its stream's time line, is read
    message by message (`_recording_of`), which judges and reports each (and is the batch path's oracle)."""
    path = Path(path)
    raw, meta, truncated = _raw_messages(path)
    rec = _batch_recording(raw, meta)
    if rec is None:
        rec = _recording_of(_decoded(path, raw, meta, truncated))
    elif truncated:
        log.warning("%s: truncated MCAP file; read the %d messages of its complete chunks", path, len(raw))
    rec.meta["truncated"] = truncated
    if not len(rec.ft_t) and not len(rec.pose_t):
        log.warning("%s: recording has no force/torque and no pose samples", path)
    return rec


def _recording_of(contents: McapContents) -> Recording:
    rec = Recording.from_messages(((k, m) for k, _, m in contents.messages), meta=contents.meta)
    # a tool announcement without its own time was at its log time
    tool_times = [m.get("t", t) for k, t, m in contents.messages if k == keys.ROBOT_TOOL]
    rec.tools = [(float(t), tool) for t, (_, tool) in zip(tool_times, rec.tools, strict=True)]
    rec.meta["rejected"] = contents.rejected
    return rec


#: per robot stream, the fields of a sample in the order of a Recording row (after its time)
_ROW_FIELDS: dict[str, tuple[str, ...]] = {keys.ROBOT_FT: ("f", "tau"), keys.ROBOT_POSE: ("p", "q"),
                                           keys.ROBOT_GRIPPER: ("width", "status")}
#: keys a Recording keeps with times of their own (a tool's is its log time), not the previous message's
_TIMED_BY_RECORDING = (keys.ROBOT_TOOL, keys.SIM_TRUTH, keys.TEACH_PEDAL, keys.TEACH_STATE)
_FLOAT64 = 0xCB  # msgpack's marker of a float 64
_STATUS_BYTES = {-1: 0xFF, 0: 0x00, 1: 0x01}  # msgpack fixints


def _stream_arrays(key: str, payloads: list[bytes]) -> np.ndarray | None:
    """The (n, 1 + columns) rows [t, values...] of a robot stream's payloads if every one has the byte layout
    of the first, which must be the exact form `_fast_sample` takes (all floats, the stream's fields and no
    other, the schema version); else None. Checked as `_fast_sample` checks each: the layout's fixed bytes
    (map and array headers, keys, float markers, version) equal, values finite, t in [0, 1e10], a gripper's
    width in [0, 1] and status -1, 0 or 1."""
    first = payloads[0]
    size = len(first)
    if any(len(p) != size for p in payloads) or _fast_sample(key, first) is None:
        return None
    m = msgpack.unpackb(first, raw=False)
    offsets: list[tuple[int, bool]] = []  # (offset of the value's encoding, is a float 64)
    at = 0

    def find(value: Any) -> None:
        nonlocal at
        if isinstance(value, float):
            code = bytes([_FLOAT64]) + struct.pack(">d", value)
        else:
            code = bytes([_STATUS_BYTES[value]])
        i = first.find(code, at)
        if i < 0:
            raise ValueError(value)
        offsets.append((i, isinstance(value, float)))
        at = i + len(code)

    try:
        find(m["t"])
        for name in _ROW_FIELDS[key]:
            v = m[name]
            for x in v if isinstance(v, list) else [v]:
                find(x)
    except ValueError:  # a float packed some other way than as a float 64
        return None
    rows = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(len(payloads), size)
    fixed = np.ones(size, dtype=bool)
    for i, is_float in offsets:
        if is_float:
            fixed[i + 1:i + 9] = False
        else:
            fixed[i] = False
    template = rows[0, fixed]
    if not (rows[:, fixed] == template).all():
        return None
    out = np.empty((len(payloads), len(offsets)))
    for j, (i, is_float) in enumerate(offsets):
        if is_float:
            out[:, j] = np.ascontiguousarray(rows[:, i + 1:i + 9]).view(">f8")[:, 0]
        else:
            status = rows[:, i].view(np.int8).astype(float)
            if not np.isin(status, (-1.0, 0.0, 1.0)).all():
                return None
            out[:, j] = status
    t = out[:, 0]
    if not (np.isfinite(out).all() and (t >= 0.0).all() and (t <= 1e10).all()):
        return None
    if key == keys.ROBOT_GRIPPER and not ((out[:, 1] >= 0.0) & (out[:, 1] <= 1.0)).all():
        return None
    return out


#: a number of the robot streams' JSON payloads: 17 significant digits (every float 64 reads back exactly), a space
#: for the sign of a positive one (JSON allows white space before a value): 23 characters for every value whose
#: exponent has two digits, so that every payload of a stream has the same layout (`_json_stream_arrays`)
_FLOAT_FORMAT = " .16e"
_FLOAT_WIDTH = 23
_STATUS_FORMAT = "2d"


def _json_layout(key: str, msg: Mapping[str, Any]) -> tuple[str, list[tuple[int, int]]]:
    """The JSON text of a robot stream's sample (validated, its fields in the Recording's order) and where each
    of its values is: [(offset, width)] for t, then the row's values."""
    parts: list[str] = []
    slots: list[tuple[int, int]] = []
    at = 0

    def put(text: str, value: bool = False) -> None:
        nonlocal at
        if value:
            slots.append((at, len(text)))
        parts.append(text)
        at += len(text)

    put('{"t":')
    put(format(msg["t"], _FLOAT_FORMAT), True)
    for name in _ROW_FIELDS[key]:
        v = msg[name]
        put(f',"{name}":')
        if isinstance(v, list):
            put("[")
            for i, x in enumerate(v):
                put("," if i else "")
                put(format(x, _FLOAT_FORMAT), True)
            put("]")
        else:
            put(format(v, _STATUS_FORMAT if name == "status" else _FLOAT_FORMAT), True)
    put(f',"v":{schema.SCHEMA_VERSION}}}')
    return "".join(parts), slots


def encode_json_sample(key: str, msg: Mapping[str, Any]) -> bytes:
    """`schema.encode_json(key, msg)`, for the robot streams in the fixed layout of `_json_layout` (the same map
    to any JSON reader; the batch reader takes a stream of them at the speed of the msgpack one)."""
    if key not in SAMPLED_KEYS:
        return schema.encode_json(key, msg)
    m = schema.checked(key, msg)
    if key == keys.ROBOT_GRIPPER:
        m["status"] = int(m["status"])
    return _json_layout(key, m)[0].encode()


def _digits(a: np.ndarray) -> np.ndarray:
    """Which bytes of `a` (uint8) are ASCII digits (one subtraction: below '0' wraps around)."""
    return (a - np.uint8(ord("0"))) < 10


def _json_stream_arrays(key: str, payloads: list[bytes]) -> np.ndarray | None:
    """The (n, 1 + columns) rows [t, values...] of a robot stream's JSON payloads if every one has the layout of
    the first, which must be what `encode_json_sample` writes for its map (so every value a number of the
    fixed format); else None (the message-by-message read then judges each, and says what is wrong).

    Checked as the message-by-message read would judge each: the layout's fixed bytes equal, each value's
    characters those of the format (sign or space, digit, point, 16 digits, `e`, sign, two digits), values
    finite, t in [0, 1e10], a gripper's width in [0, 1] and status -1, 0 or 1. The numbers are parsed all at
    once by Arrow (correctly rounded, as `json.loads`)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    first = payloads[0]
    size = len(first)
    if (np.fromiter(map(len, payloads), dtype=np.int64, count=len(payloads)) != size).any():
        return None
    try:
        text, slots = _json_layout(key, schema.decode_json(key, first))
    except (schema.SchemaError, ValueError):
        return None
    if text.encode() != first:
        return None
    n = len(payloads)
    rows = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(n, size)
    fixed = np.ones(size, dtype=bool)
    for at, width in slots:
        fixed[at:at + width] = False
    if not (rows[:, fixed] == rows[0, fixed]).all():
        return None
    out = np.empty((n, len(slots)))
    floats = [j for j, (_, width) in enumerate(slots) if width == _FLOAT_WIDTH]
    if len(floats) != len(slots) - (key == keys.ROBOT_GRIPPER):
        return None  # a float written with a three-digit exponent (below 1e-99): another layout
    starts = np.array([slots[j][0] for j in floats])
    cells = rows[:, (starts[:, None] + np.arange(_FLOAT_WIDTH)).ravel()].reshape(n, len(floats), _FLOAT_WIDTH)
    sign, exp_sign = cells[:, :, 0], cells[:, :, 20]
    if not (((sign == ord(" ")) | (sign == ord("-"))).all() and _digits(cells[:, :, 1]).all()
            and (cells[:, :, 2] == ord(".")).all() and _digits(cells[:, :, 3:19]).all()
            and (cells[:, :, 19] == ord("e")).all() and ((exp_sign == ord("+")) | (exp_sign == ord("-"))).all()
            and _digits(cells[:, :, 21:]).all()):
        return None
    cells[:, :, 0][sign == ord(" ")] = ord("+")
    values = pa.FixedSizeBinaryArray.from_buffers(pa.binary(_FLOAT_WIDTH), cells.shape[0] * cells.shape[1],
                                                  [None, pa.py_buffer(cells.tobytes())])
    out[:, floats] = pc.cast(pc.cast(values, pa.binary()), pa.float64()).to_numpy().reshape(n, len(floats))
    if key == keys.ROBOT_GRIPPER:
        at, _ = slots[-1]
        status = rows[:, at:at + 2]
        negative = status[:, 0] == ord("-")
        if not ((negative | (status[:, 0] == ord(" "))).all() and _digits(status[:, 1]).all()):
            return None
        value = (status[:, 1].astype(float) - ord("0")) * np.where(negative, -1.0, 1.0)
        if not np.isin(value, (-1.0, 0.0, 1.0)).all():
            return None
        out[:, -1] = value
    t = out[:, 0]
    if not (np.isfinite(out).all() and (t >= 0.0).all() and (t <= 1e10).all()):
        return None
    if key == keys.ROBOT_GRIPPER and not ((out[:, 1] >= 0.0) & (out[:, 1] <= 1.0)).all():
        return None
    return out


def _batch_recording(raw: list[RawMessage], meta: dict[str, Any]) -> Recording | None:
    """The Recording of a file whose robot streams `_stream_arrays` (msgpack) or `_json_stream_arrays` (JSON)
    decodes, each stream in one encoding, and whose every stream keeps its time line (each sample after its
    stream's last by at most FILE_CLOCK's step: the clock would take all); the other messages decoded one by
    one. None for any other file."""
    streams: dict[tuple[str, str], list[bytes]] = {(k, e): [] for k in SAMPLED_KEYS for e in MESSAGE_ENCODINGS}
    others: list[tuple[str, float, dict[str, Any]]] = []
    for log_time, _, key, data, encoding in raw:
        stream = streams.get((key, encoding))
        if stream is not None:
            stream.append(data)
            continue
        if key in SAMPLED_KEYS:
            return None  # a robot stream in an encoding the batch reader does not take
        try:
            msg = decode_sample(key, data, encoding)
        except schema.SchemaError:
            return None
        if "t" not in msg and key not in _TIMED_BY_RECORDING:
            return None  # an extra without a time of its own is at the previous message's, samples included
        others.append((key, log_time / 1e9, msg))
    arrays: dict[str, np.ndarray] = {}
    for key, width in ((keys.ROBOT_FT, 6), (keys.ROBOT_POSE, 7), (keys.ROBOT_GRIPPER, 2)):
        as_json, as_msgpack = streams[key, MESSAGE_ENCODING], streams[key, MSGPACK_ENCODING]
        if as_json and as_msgpack:
            a: np.ndarray | None = None  # one stream in two encodings: read message by message
        elif as_json:
            a = _json_stream_arrays(key, as_json)
        elif as_msgpack:
            a = _stream_arrays(key, as_msgpack)
        else:
            a = np.empty((0, 1 + width))
        if a is None or a.shape[1] != 1 + width:
            return None
        step = np.diff(a[:, 0])
        if not ((step > 0.0) & (step <= FILE_CLOCK.max_step_s)).all():
            return None
        arrays[key] = a
    rec = _recording_of(McapContents(others, meta, False, 0))
    (rec.ft_t, rec.ft), (rec.pose_t, rec.pose), (rec.grip_t, rec.grip) = (
        (arrays[k][:, 0].copy(), arrays[k][:, 1:].copy()) for k in (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER))
    return rec


# ----------------------------------------------------------------------------------------------- CSV


def _csv_rows(path: Path, required: tuple[str, ...]) -> tuple[list[str], Iterator[tuple[int, list[str]]]]:
    """Open a CSV file, check its header for `required` columns; return the header and (line, cells), read
    from the file only when iterated (the column-wise reader needs the header alone)."""
    try:
        with path.open(encoding="utf-8-sig", newline="") as f:
            header = [h.strip() for h in next(csv.reader(f))]
    except OSError as e:
        raise RecordingError(f"{path}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise RecordingError(f"{path}: not a text (UTF-8) CSV file") from None
    except StopIteration:
        raise RecordingError(f"{path}: empty file (expected a header {','.join(required)})") from None
    except csv.Error as e:
        raise RecordingError(f"{path}: line 1: {e}") from None
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise RecordingError(f"{path}: duplicate column(s) {', '.join(dup)}")
    missing = [c for c in required if c not in header]
    if missing:
        if set(LABEL_COLUMNS) <= set(header) and required != LABEL_COLUMNS:
            raise RecordingError(f"{path}: this is a labels file (start,end,label), not a recording")
        raise RecordingError(f"{path}: missing column(s) {', '.join(missing)} (header: {','.join(header)})")

    def rows() -> Iterator[tuple[int, list[str]]]:
        try:
            text = path.read_text(encoding="utf-8-sig")
        except OSError as e:
            raise RecordingError(f"{path}: cannot read: {e.strerror or e}") from None
        except UnicodeDecodeError:
            raise RecordingError(f"{path}: not a text (UTF-8) CSV file") from None
        reader = csv.reader(io.StringIO(text))
        try:
            next(reader)  # the header, checked above
            for cells in reader:
                if not cells or all(not c.strip() for c in cells):
                    continue
                if len(cells) != len(header):
                    raise RecordingError(
                        f"{path}: line {reader.line_num}: {len(cells)} values for {len(header)} columns")
                yield reader.line_num, cells
        except csv.Error as e:
            raise RecordingError(f"{path}: line {reader.line_num}: {e}") from None

    return header, rows()


def _cell_error(path: Path, line: int, column: str, problem: str) -> RecordingError:
    return RecordingError(f"{path}: line {line}, column {column}: {problem}")


def _number(path: Path, line: int, column: str, cell: str) -> float:
    try:
        v = float(cell)
    except ValueError:
        raise _cell_error(path, line, column, f"{cell.strip()!r} is not a number") from None
    if not math.isfinite(v):
        raise _cell_error(path, line, column, f"{cell.strip()!r} is not finite")
    return v


def read_csv(path: str | os.PathLike[str]) -> Recording:
    """Read a CSV recording; without gripper columns `grip_t` stays empty (see `gripper_or_default`).

    A well-formed file is parsed and checked column-wise by pyarrow's CSV reader (about 20x the row-wise
    reader); a file it cannot take, or whose values fail a check, is read again row by row, which names the
    first bad line and column (the same checks, one implementation of their messages)."""
    path = Path(path)
    header, rows = _csv_rows(path, CSV_COLUMNS)
    grip_cols = [c for c in GRIPPER_COLUMNS if c in header]
    if len(grip_cols) == 1:
        other = next(c for c in GRIPPER_COLUMNS if c not in header)
        raise RecordingError(f"{path}: column {grip_cols[0]} without {other} (give both or neither)")
    ignored = [c for c in header if c not in CSV_COLUMNS and c not in GRIPPER_COLUMNS]
    if ignored:
        log.warning("%s: ignoring unknown column(s) %s", path, ", ".join(ignored))
    columns = [*CSV_COLUMNS, *grip_cols]
    a = _csv_columns(path, header, columns)
    if a is None:
        a = _csv_checked_rows(path, header, rows, columns, bool(grip_cols))
    t = a[:, 0].copy()
    empty = np.empty(0)
    grip_t, grip = (t, a[:, 14:16].copy()) if grip_cols else (empty, np.empty((0, 2)))
    return Recording(ft_t=t, ft=a[:, 1:7].copy(), pose_t=t.copy(), pose=a[:, 7:14].copy(),
                     grip_t=grip_t.copy(), grip=grip, meta={"source": "csv", "file": path.name})


def _csv_columns(path: Path, header: list[str], columns: list[str]) -> np.ndarray | None:
    """The (rows, columns) array of a CSV recording whose every value passes the checks, read by pyarrow;
    None where pyarrow cannot parse it or a check fails (the row-wise reader then says where)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    try:
        raw = path.read_bytes()
        raw.decode("utf-8")  # the whole file is text, as the row-wise reader requires (ignored columns too)
        table = pacsv.read_csv(
            pa.py_buffer(raw[3:] if raw.startswith(b"\xef\xbb\xbf") else raw),
            read_options=pacsv.ReadOptions(column_names=[f"c{i}" for i in range(len(header))], skip_rows=1),
            parse_options=pacsv.ParseOptions(ignore_empty_lines=True),
            convert_options=pacsv.ConvertOptions(
                include_columns=[f"c{header.index(c)}" for c in columns],
                column_types={f"c{header.index(c)}": pa.float64() for c in columns},
                null_values=[], strings_can_be_null=False, quoted_strings_can_be_null=False))
    except (pa.ArrowInvalid, pa.ArrowTypeError, OSError, UnicodeDecodeError):
        return None
    if table.num_rows == 0:
        return None
    a = np.column_stack([table.column(f"c{header.index(c)}").to_numpy() for c in columns])
    t = a[:, 0]
    ok = (np.isfinite(a).all() and t[0] >= 0 and bool((np.diff(t) > 0).all())
          and bool(a[:, 10:14].any(axis=1).all()))
    if ok and len(columns) > len(CSV_COLUMNS):
        width, status = a[:, 14], a[:, 15]
        ok = bool(((width >= 0.0) & (width <= 1.0)).all() and np.isin(status, (-1.0, 0.0, 1.0)).all())
    return a if ok else None


def _csv_checked_rows(path: Path, header: list[str], rows: Iterator[tuple[int, list[str]]], columns: list[str],
                      grip_cols: bool) -> np.ndarray:
    """The row-wise reader: each value checked where it is, the first bad one named by line and column."""
    index = [header.index(c) for c in columns]
    data: list[list[float]] = []
    last_t = -math.inf
    for line, cells in rows:
        row = [_number(path, line, c, cells[i]) for c, i in zip(columns, index, strict=True)]
        t = row[0]
        if t < 0:
            raise _cell_error(path, line, "t", f"time {t:g} is negative")
        if t <= last_t:
            what = "duplicates" if t == last_t else "goes back from"
            raise _cell_error(path, line, "t", f"time {t:g} {what} the previous row's {last_t:g}")
        last_t = t
        if not any(row[10:14]):
            raise _cell_error(path, line, "qw..qz", "the quaternion is zero")
        if grip_cols:
            width, status = row[14], row[15]
            if not 0.0 <= width <= 1.0:
                raise _cell_error(path, line, "gripper_width", f"{width:g} is outside [0, 1]")
            if status not in (-1.0, 0.0, 1.0):
                raise _cell_error(path, line, "gripper_status", f"{status:g} is not -1, 0 or 1")
        data.append(row)
    if not data:
        raise RecordingError(f"{path}: no data rows after the header")
    return np.asarray(data, dtype=float)


def _resample_pose(rec: Recording, t: np.ndarray) -> np.ndarray:
    """Pose at times `t`: position linear, orientation slerp, held constant outside the pose's time span."""
    if len(rec.pose_t) == 0:
        raise RecordingError("cannot export a recording without pose samples to CSV")
    if len(rec.pose_t) == 1:
        return np.repeat(rec.pose[:1], len(t), axis=0)
    tc = np.clip(t, rec.pose_t[0], rec.pose_t[-1])
    p = np.column_stack([np.interp(tc, rec.pose_t, rec.pose[:, i]) for i in range(3)])
    wxyz = rec.pose[:, 3:7]
    q = Slerp(rec.pose_t, Rotation.from_quat(wxyz, scalar_first=True))(tc).as_quat(scalar_first=True)
    exact = np.isin(tc, rec.pose_t)  # keep the stored quaternion (and its sign) where a sample exists
    q[exact] = wxyz[np.searchsorted(rec.pose_t, tc[exact])]
    return np.column_stack([p, q])


def _resample_gripper(rec: Recording, t: np.ndarray) -> np.ndarray:
    """Gripper at times `t`: each sample holds until the next (its first one before it starts)."""
    i = np.clip(np.searchsorted(rec.grip_t, t, side="right") - 1, 0, len(rec.grip_t) - 1)
    return rec.grip[i]


def _fmt(v: float) -> str:
    return repr(float(v))


def write_csv(rec: Recording, path: str | os.PathLike[str]) -> None:
    """Write `rec` as a CSV recording on the force/torque time base (pose and gripper resampled onto it)."""
    path = Path(path)
    if len(rec.ft_t) == 0:
        raise RecordingError(f"{path}: cannot export a recording without force/torque samples to CSV")
    t = rec.ft_t
    try:
        pose = _resample_pose(rec, t)
    except RecordingError as e:
        raise RecordingError(f"{path}: {e}") from None
    columns = list(CSV_COLUMNS)
    table = [t[:, None], rec.ft, pose]
    if rec.has_gripper:
        columns += GRIPPER_COLUMNS
        table.append(_resample_gripper(rec, t))
    rows = np.hstack(table)
    status_col = len(columns) - 1 if rec.has_gripper else -1
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(columns)
        for row in rows:
            w.writerow([str(int(v)) if i == status_col else _fmt(v) for i, v in enumerate(row)])


def read_labels_csv(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Read a labels CSV (`start,end,label`) as [{label, t_start, t_end}] in time order.

    Labels are any non-empty text (real data may use its own names); start < end and rows in time order.
    """
    path = Path(path)
    header, rows = _csv_rows(path, LABEL_COLUMNS)
    i_start, i_end, i_label = (header.index(c) for c in LABEL_COLUMNS)
    out: list[dict[str, Any]] = []
    for line, cells in rows:
        start = _number(path, line, "start", cells[i_start])
        end = _number(path, line, "end", cells[i_end])
        label = cells[i_label].strip()
        if not label:
            raise _cell_error(path, line, "label", "empty label")
        if start < 0 or end <= start:
            raise _cell_error(path, line, "end", f"start {start:g}, end {end:g} (need 0 <= start < end)")
        if out and start < out[-1]["t_start"]:
            raise _cell_error(path, line, "start", f"{start:g} is before the previous row's")
        out.append({"label": label, "t_start": start, "t_end": end})
    return out


def write_labels_csv(skills: Iterable[Mapping[str, Any]], path: str | os.PathLike[str]) -> None:
    """Write skills ({label, t_start, t_end}, as in `Recording.truth` or a segmentation) as a labels CSV."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(LABEL_COLUMNS)
        for s in skills:
            w.writerow([_fmt(s["t_start"]), _fmt(s["t_end"]), s["label"]])


def labels_path(csv_path: str | os.PathLike[str]) -> Path:
    """The labels file that goes with a CSV recording: `<stem>.labels.csv` beside it."""
    p = Path(csv_path)
    return p.with_name(p.stem + ".labels.csv")


# ------------------------------------------------------------------------------------------ dispatch


def read_recording(path: str | os.PathLike[str], topics: RosTopics | None = None) -> Recording:
    """Read a .mcap or .csv recording, or a ROS 2 bag (a rosbag2 folder, a ROS 2 .mcap or a .db3 file, with
    `topics` or those its types pick: `shared.rosbag`); a CSV's sibling `<stem>.labels.csv`, if present,
    becomes its truth."""
    path = Path(path)
    suffix = path.suffix.lower()
    if is_rosbag(path):
        try:
            return read_rosbag(path, topics)
        except RosbagError as e:
            raise RecordingError(str(e)) from None
    if path.is_dir():
        raise RecordingError(f"{path}: a folder that is not a rosbag2 (no metadata.yaml)")
    if suffix == ".mcap":
        return read_mcap(path)
    if suffix == ".csv":
        rec = read_csv(path)
        labels = labels_path(path)
        if labels.exists():
            rec.truth = read_labels_csv(labels)
            rec.meta["labels_file"] = labels.name
        return rec
    raise RecordingError(f"{path}: unknown recording format {path.suffix!r} (expected .mcap, .csv, .db3 or a "
                         "rosbag2 folder)")


def write_recording(rec: Recording, path: str | os.PathLike[str]) -> None:
    """Write `rec` as .mcap or .csv (a CSV's truth, if any, goes to its sibling `<stem>.labels.csv`)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        write_mcap(rec, path)
    elif suffix == ".csv":
        write_csv(rec, path)
        if rec.truth:
            write_labels_csv(rec.truth, labels_path(path))
    else:
        raise RecordingError(f"{path}: unknown recording format {path.suffix!r} (expected .mcap or .csv)")

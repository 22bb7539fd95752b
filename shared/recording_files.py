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
import functools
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
_RECORD_HEAD = 9  # opcode u8, length u64
_MESSAGE_START = _RECORD_HEAD + _MESSAGE_HEAD.size  # where a message record's payload starts
#: one message of a file: (log time ns, order in the file, key, payload, message encoding)
RawMessage = tuple[int, int, str, bytes, str]


class _Unbatchable(Exception):
    """A file the batch reader does not take (`read_mcap` then reads it message by message)."""


class _BatchMessages:
    """What the batch read keeps of an MCAP file's messages: each robot stream (`SAMPLED_KEYS` in an encoding
    InTAP reads) decoded chunk by chunk into rows [t, values...] (`_json_stream_arrays`, `_stream_arrays`) in
    the layout of the stream's first payload, its bytes then dropped; every other message as a RawMessage. A
    part it cannot decode so raises `_Unbatchable`."""

    def __init__(self) -> None:
        self.streams: dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        self.first: dict[tuple[str, str], bytes] = {}
        self.others: list[RawMessage] = []
        self.count = 0  # messages so far: the next one's order

    def add_stream(self, stream: tuple[str, str], log_time: np.ndarray, order: np.ndarray,
                   rows: np.ndarray | None) -> None:
        if rows is None or not len(rows):
            raise _Unbatchable(f"{stream[0]}: payloads of different sizes")
        key, encoding = stream
        first = self.first.setdefault(stream, rows[0].tobytes())
        values = (_json_stream_arrays if encoding == MESSAGE_ENCODING else _stream_arrays)(key, rows, first)
        if values is None:
            raise _Unbatchable(f"{key}: a payload not in the layout of the stream's first")
        self.streams.setdefault(stream, []).append((log_time, order, values))

    def add(self, messages: list[RawMessage]) -> None:
        """Messages read one by one (`read_chunk`, or outside chunks), in file order from `self.count` on."""
        parts: dict[tuple[str, str], tuple[list[int], list[int], list[bytes]]] = {}
        for m in messages:
            if m[2] in SAMPLED_KEYS and m[4] in MESSAGE_ENCODINGS:
                log_time, order, data = parts.setdefault((m[2], m[4]), ([], [], []))
                log_time.append(m[0])
                order.append(m[1])
                data.append(m[3])
            else:
                self.others.append(m)
        for stream, (log_time, order, data) in parts.items():
            self.add_stream(stream, np.array(log_time, dtype=np.uint64), np.array(order, dtype=np.int64),
                            _payload_rows(data))
        self.count += len(messages)

    def chunk(self, data: bytes, indexes: list[bytes], channels: dict[int, Channel]) -> list[Any]:
        found = read_indexed_chunk(data, indexes, channels, self.count)
        if found is None:
            raw: list[RawMessage] = []
            records = read_chunk(data, channels, raw, self.count)
            self.add(raw)
            return records
        records, parts, others, count = found
        for stream, log_time, order, rows in parts:
            self.add_stream(stream, log_time, order, rows)
        self.others += others
        self.count += count
        return records

    def stream(self, key: str, encoding: str) -> np.ndarray | None:
        """A robot stream's rows in log-time order (ties in file order); None for one the file does not have."""
        parts = self.streams.get((key, encoding))
        if not parts:
            return None
        log_time, order, values = (np.concatenate(x) for x in zip(*parts, strict=True))
        if not (log_time[1:] >= log_time[:-1]).all():
            values = values[np.lexsort((order, log_time))]
        return values


class _RawMessages:
    """What the message-by-message read keeps of an MCAP file: every message as a RawMessage."""

    def __init__(self) -> None:
        self.raw: list[RawMessage] = []

    @property
    def count(self) -> int:
        return len(self.raw)

    def add(self, messages: list[RawMessage]) -> None:
        self.raw += messages

    def chunk(self, data: bytes, indexes: list[bytes], channels: dict[int, Channel]) -> list[Any]:
        return read_chunk(data, channels, self.raw, len(self.raw))


def _payload_rows(payloads: list[bytes]) -> np.ndarray | None:
    """Payloads of one size as an (n, size) uint8 array; None where their sizes differ."""
    size = len(payloads[0]) if payloads else 0
    if (np.fromiter(map(len, payloads), dtype=np.int64, count=len(payloads)) != size).any():
        return None
    return np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(len(payloads), size)


class _IndexedChunkReader(StreamReader):
    """The library's stream reader, with a chunk's message indexes kept as bytes, for `read_indexed_chunk`
    (the library parses each entry through its byte stream: two 8-byte reads a message, half of a file's
    reading time). Their bytes are still read (and count in the data section's CRC). A chunk set `pending`
    is handed to `on_chunk` with its message indexes before the next other record is read (so a chunk's
    errors come before those of the records after it)."""

    def __init__(self, *args: Any, on_chunk: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.on_chunk = on_chunk
        self.pending: tuple[Chunk, list[bytes]] | None = None

    def flush(self) -> None:
        if self.pending is not None:
            chunk, indexes = self.pending
            self.pending = None
            self.on_chunk(chunk, indexes)

    def _read_record(self, opcode: int, length: int) -> Any:
        if opcode == Opcode.MESSAGE_INDEX:
            body = self._stream.read(length)
            if self.pending is not None:
                self.pending[1].append(body)
            return None
        self.flush()
        return super()._read_record(opcode, length)


def _chunk_bytes(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed and checked against its CRC (`mcap.stream_reader.get_chunk_data_stream`)."""
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    return stream.read(size)


def read_chunk(data: bytes, channels: dict[int, Channel], raw: list[RawMessage], order: int = 0) -> list[Any]:
    """The records of a chunk's bytes (`_chunk_bytes`) as `mcap.stream_reader.breakup_chunk` reads them,
    record by record: its messages appended to `raw` as (log time, order from `order` on, key, payload,
    encoding) and its Channel records entered in `channels` as they come; returns the Channel and Schema
    records (others are skipped). Message records are read with one struct call each, straight into `raw`
    (the library's byte stream took about 13 us a message); Channel and Schema records through the library's
    own readers. The reader of the message-by-message read, of any chunk `read_indexed_chunk` does not take,
    and its test oracle."""
    records: list[Any] = []
    pos, n = 0, len(data)
    head, message = _MESSAGE_HEAD, Opcode.MESSAGE
    topics = {c.id: (c.topic, c.message_encoding) for c in channels.values()}
    append = raw.append
    while pos < n:
        if pos + _RECORD_HEAD > n:
            raise McapError(f"a record header runs past the end of its chunk ({n - pos} bytes left)")
        opcode, length = data[pos], int.from_bytes(data[pos + 1:pos + _RECORD_HEAD], "little")
        body, end = pos + _RECORD_HEAD, pos + _RECORD_HEAD + length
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


def _index_offsets(indexes: list[bytes]) -> np.ndarray | None:
    """The message record offsets a chunk's message index records give (channel id u16, then a u32 length of
    (log time u64, offset u64) pairs), sorted; None where a record is not of that form."""
    offsets = []
    for body in indexes:
        if len(body) < 6:
            return None
        size = int.from_bytes(body[2:6], "little")
        if size % 16 or 6 + size > len(body):
            return None
        offsets.append(np.frombuffer(body, dtype="<u8", count=size // 8, offset=6)[1::2])
    return np.sort(np.concatenate(offsets)) if offsets else np.empty(0, dtype=np.uint64)


def _records_between(data: bytes, start: int, stop: int, topics: dict[int, tuple[str, str]],
                     defined: dict[int, int]) -> list[Any] | None:
    """The records in data[start:stop], none of them a message, as `read_chunk` reads them (Channel and Schema
    records; a Channel entered in `topics`, its offset in `defined`); None where one is a message or the
    records do not end exactly at `stop` (`read_chunk` then reads the chunk, and says what is wrong)."""
    records: list[Any] = []
    pos = start
    while pos < stop:
        if pos + _RECORD_HEAD > stop:
            return None
        opcode, length = data[pos], int.from_bytes(data[pos + 1:pos + _RECORD_HEAD], "little")
        body, end = pos + _RECORD_HEAD, pos + _RECORD_HEAD + length
        if end > stop or opcode == Opcode.MESSAGE:
            return None
        try:
            if opcode == Opcode.CHANNEL:
                ch = Channel.read(ReadDataStream(io.BytesIO(data[body:end])))
                if topics.get(ch.id, (ch.topic, ch.message_encoding)) != (ch.topic, ch.message_encoding):
                    return None  # a channel id given another topic within the chunk: read record by record
                topics[ch.id] = (ch.topic, ch.message_encoding)
                defined.setdefault(ch.id, pos)
                records.append(ch)
            elif opcode == Opcode.SCHEMA:
                records.append(McapSchema.read(ReadDataStream(io.BytesIO(data[body:end]))))
        except (McapError, struct.error, ValueError, UnicodeDecodeError):
            return None
        pos = end
    return records


def _at(data: bytes | np.ndarray, dtype: str, offsets: np.ndarray) -> np.ndarray:
    """The numbers of type `dtype` stored at byte `offsets` of `data` (any alignment; each within `data`)."""
    kind = np.dtype(dtype)
    return np.ndarray((max(len(data) - kind.itemsize + 1, 0),), dtype=kind, buffer=data, strides=(1,))[offsets]


def _windows(data: bytes | np.ndarray, size: int) -> np.ndarray:
    """Every `size` bytes of `data` from each offset, as rows of a read-only view (row i: data[i:i + size]), to
    gather records or numbers at a list of offsets in one indexing."""
    return np.ndarray((max(len(data) - size + 1, 0), size), dtype=np.uint8, buffer=data, strides=(1, 1))


#: a robot stream's messages of one chunk: (key, encoding), log times, orders, (n, size) payloads (None where
#: their sizes differ)
StreamPart = tuple[tuple[str, str], np.ndarray, np.ndarray, np.ndarray | None]


def read_indexed_chunk(data: bytes, indexes: list[bytes], channels: dict[int, Channel],
                       order: int = 0) -> tuple[list[Any], list[StreamPart], list[RawMessage], int] | None:
    """`read_chunk` of a chunk's bytes with its message indexes, without a Python step per message: the index
    gives where each message record is, numpy reads their heads at once and gathers each robot stream's
    payloads into one array. The index is only a guide: the records it points to must be messages that,
    with the records between them (walked one by one, none a message), tile the chunk exactly, so the
    messages are those `read_chunk` finds, in its order (orders from `order` on).

    Returns the Channel and Schema records (as `read_chunk`; `channels` is left to the caller), each robot
    stream's part, the other messages and the number of messages; None for a chunk it cannot read so
    (`read_chunk` then reads it, and judges)."""
    offsets = _index_offsets(indexes) if indexes else None
    n = len(data)
    if offsets is None or (len(offsets) and (n < _MESSAGE_START or int(offsets[-1]) > n - _MESSAGE_START
                                              or (np.diff(offsets) == 0).any())):
        return None
    start = offsets.astype(np.int64)
    length = _at(data, "<u8", start + 1)
    if not ((_at(data, "u1", start) == Opcode.MESSAGE).all() and (length >= _MESSAGE_HEAD.size).all()
            and (length <= n).all()):
        return None
    end = start + _RECORD_HEAD + length.astype(np.int64)
    topics = {c.id: (c.topic, c.message_encoding) for c in channels.values()}
    defined: dict[int, int] = {}  # channel id -> offset of its Channel record in this chunk
    records: list[Any] = []
    bounds = [(0, int(start[0]) if len(start) else n)]
    bounds += [(int(end[i]), int(start[i + 1])) for i in np.flatnonzero(end[:-1] != start[1:])]
    if len(start):
        bounds.append((int(end[-1]), n))
    for a, b in bounds:
        between = _records_between(data, a, b, topics, defined) if a <= b else None  # a > b: records overlap
        if between is None:
            return None
        records += between
    channel = _at(data, "<u2", start + _RECORD_HEAD)
    log_time = _at(data, "<u8", start + _RECORD_HEAD + 6)
    parts: list[StreamPart] = []
    others: list[tuple[int, RawMessage]] = []
    for cid in np.unique(channel).tolist():
        if cid not in topics:
            return None  # `read_chunk` names it
        at = np.flatnonzero(channel == cid)
        if cid in defined and start[at[0]] < defined[cid]:
            return None  # a message before its channel's record
        topic, encoding = topics[cid]
        first, last = start[at] + _MESSAGE_START, end[at]
        if topic in SAMPLED_KEYS and encoding in MESSAGE_ENCODINGS:
            size = int(last[0] - first[0])
            rows = None if (last - first != size).any() else _windows(data, size)[first]
            parts.append(((topic, encoding), log_time[at], order + at, rows))
        else:
            others += [(i, (t, order + i, topic, data[a:b], encoding)) for i, t, a, b in zip(
                at.tolist(), log_time[at].tolist(), first.tolist(), last.tolist(), strict=True)]
    others.sort()
    return records, parts, [m for _, m in others], len(start)


def read_mcap_messages(path: str | os.PathLike[str]) -> McapContents:
    """Read and validate every message of an MCAP file (see the module docstring for the rules)."""
    raw, meta, truncated = _raw_messages(Path(path))
    return _decoded(Path(path), raw, meta, truncated)


def _raw_messages(path: Path) -> tuple[list[RawMessage], dict[str, Any], bool]:
    """Every message of an MCAP file as (log time ns, order, key, payload, encoding), in log-time order; the
    file's metadata; whether it was truncated."""
    sink = _RawMessages()
    meta, truncated = _read_file(path, sink)
    sink.raw.sort()
    return sink.raw, meta, truncated


def _read_file(path: Path, sink: _BatchMessages | _RawMessages) -> tuple[dict[str, Any], bool]:
    """Read every record of an MCAP file, its messages into `sink` (chunk by chunk: `sink.chunk`; others:
    `sink.add`); return the file's metadata and whether it was truncated."""
    channels: dict[int, Channel] = {}
    meta: dict[str, Any] = {}
    truncated = False
    seen_header = False

    def take(records: Iterable[Any]) -> None:
        loose: list[RawMessage] = []
        for r in records:
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                ch = channels.get(r.channel_id)
                if ch is None:
                    raise RecordingError(f"{path}: message on unknown channel {r.channel_id}")
                loose.append((r.log_time, sink.count + len(loose), ch.topic, r.data, ch.message_encoding))
            elif isinstance(r, Metadata) and r.name == META_NAME:
                for k, v in r.metadata.items():
                    meta[k] = _meta_value(v)
        if loose:
            sink.add(loose)

    def on_chunk(chunk: Chunk, indexes: list[bytes]) -> None:
        try:
            take(sink.chunk(_chunk_bytes(chunk), indexes, channels))
        except McapError as e:
            if "unknown channel" in str(e):
                raise RecordingError(f"{path}: {e}") from None
            raise

    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            reader = _IndexedChunkReader(_StrictFile(f, size), emit_chunks=True, validate_crcs=True,
                                         record_size_limit=size, on_chunk=on_chunk)
            try:
                for record in reader.records:
                    if isinstance(record, Header):
                        seen_header = True
                    elif isinstance(record, Chunk):
                        if record.uncompressed_size > MAX_CHUNK_BYTES:  # a corrupt size: never allocate it
                            raise RecordingError(f"{path}: corrupt MCAP chunk (it claims "
                                                 f"{record.uncompressed_size} bytes uncompressed)")
                        reader.pending = (record, [])
                    elif isinstance(record, DataEnd | Footer):
                        continue
                    else:
                        take((record,))
            except (EndOfFile, RecordLengthLimitExceeded):  # the last record runs past the end of the file
                if not seen_header:
                    raise RecordingError(f"{path}: not an MCAP file (too short)") from None
                truncated = True
            reader.flush()  # a chunk whose message indexes the file's end cut: still complete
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
    return meta, truncated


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

    The robot streams of a file as this project writes them are decoded in batches, chunk by chunk
    (`read_indexed_chunk`, `_BatchMessages`); any other file, or one with a message that is not in that exact
    form or off its stream's time line, is read again message by message (`_recording_of`), which judges and
    reports each (and is the batch path's oracle)."""
    path = Path(path)
    batch = _BatchMessages()
    try:
        meta, truncated = _read_file(path, batch)
        rec = _batch_recording(batch, meta)
    except _Unbatchable:
        rec = None
    if rec is None:
        raw, meta, truncated = _raw_messages(path)
        rec = _recording_of(_decoded(path, raw, meta, truncated))
    elif truncated:
        log.warning("%s: truncated MCAP file; read the %d messages of its complete chunks", path, batch.count)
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


def _in_range(key: str, out: np.ndarray) -> bool:
    """Whether a fast decoder's rows (t first) hold what the schema allows: finite values, times in
    [0, 1e10], a gripper width in [0, 1]; otherwise the stream is read message by message."""
    t = out[:, 0]
    if not (np.isfinite(out).all() and (t >= 0.0).all() and (t <= 1e10).all()):
        return False
    return key != keys.ROBOT_GRIPPER or bool(((out[:, 1] >= 0.0) & (out[:, 1] <= 1.0)).all())


def _stream_arrays(key: str, payloads: list[bytes] | np.ndarray, first: bytes | None = None) -> np.ndarray | None:
    """The (n, 1 + columns) rows [t, values...] of a robot stream's msgpack payloads (bytes, or an (n, size) uint8
    array of them) if every one has the byte layout of `first` (default: the first payload), which must be the
    exact form `_fast_sample` takes (all floats, the stream's fields and no other, the schema version); else
    None. Checked as `_fast_sample` checks each: the layout's fixed bytes
    (map and array headers, keys, float markers, version) equal, values finite, t in [0, 1e10], a gripper's
    width in [0, 1] and status -1, 0 or 1."""
    rows = payloads if isinstance(payloads, np.ndarray) else _payload_rows(payloads)
    if rows is None or not len(rows):
        return None
    first = rows[0].tobytes() if first is None else first
    size = len(first)
    if rows.shape[1] != size or _fast_sample(key, first) is None:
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
    fixed = np.ones(size, dtype=bool)
    for i, is_float in offsets:
        if is_float:
            fixed[i + 1:i + 9] = False
        else:
            fixed[i] = False
    template = np.frombuffer(first, dtype=np.uint8)[fixed]
    if not (rows[:, fixed] == template).all():
        return None
    out = np.empty((len(rows), len(offsets)))
    for j, (i, is_float) in enumerate(offsets):
        if is_float:
            out[:, j] = np.ascontiguousarray(rows[:, i + 1:i + 9]).view(">f8")[:, 0]
        else:
            status = rows[:, i].view(np.int8).astype(float)
            if not np.isin(status, (-1.0, 0.0, 1.0)).all():
                return None
            out[:, j] = status
    return out if _in_range(key, out) else None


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


#: the rows of a stream's payloads checked at once (small: numpy's temporaries of this size are the fastest here)
_CHECK_BYTES = 1 << 16
#: the rows of a stream's payloads parsed at once (string views address their bytes with 32-bit offsets)
_PARSE_BYTES = 1 << 30


@functools.lru_cache(maxsize=64)
def _json_template(key: str, first: bytes) -> tuple[list[tuple[int, int]], list[int], np.ndarray, np.ndarray] | None:
    """The layout of a robot stream whose first payload is `first` (read once a stream, not once a chunk):
    its value slots (`_json_layout`), where its floats start, and the `base` and `bound` of each byte (a
    payload's byte less `base` is below `bound`: a fixed byte of the layout equals the first payload's, a
    digit is one of 0-9; the signs, two allowed bytes apart, are checked on their own: `bound` 255 there);
    None where `first` is not what `encode_json_sample` writes for its map."""
    try:
        text, slots = _json_layout(key, schema.decode_json(key, first))
    except (schema.SchemaError, ValueError):
        return None
    if text.encode() != first:
        return None
    floats = [at for at, width in slots if width == _FLOAT_WIDTH]
    if len(floats) != len(slots) - (key == keys.ROBOT_GRIPPER):
        return None  # a float written with a three-digit exponent (below 1e-99): another layout
    base, bound = np.frombuffer(first, dtype=np.uint8).copy(), np.ones(len(first), dtype=np.uint8)
    for at in floats:
        digits = np.r_[at + 1, at + 3:at + 19, at + 21:at + 23]
        base[digits], bound[digits] = ord("0"), 10
        base[[at, at + 20]], bound[[at, at + 20]] = 0, 255
    if key == keys.ROBOT_GRIPPER:
        at, _ = slots[-1]
        base[at:at + 2], bound[at:at + 2] = 0, 255
    base.flags.writeable = bound.flags.writeable = False
    return slots, floats, base, bound


def _json_stream_arrays(key: str, payloads: list[bytes] | np.ndarray, first: bytes | None = None) -> np.ndarray | None:
    """The (n, 1 + columns) rows [t, values...] of a robot stream's JSON payloads (bytes, or an (n, size) uint8
    array of them) if every one has the layout of `first` (default: the first payload), which must be what
    `encode_json_sample` writes for its map (so every value a number of the fixed format); else None (the
    message-by-message read then judges each, and says what is wrong).

    Checked as the message-by-message read would judge each: the layout's fixed bytes equal, each value's
    characters those of the format (sign or space, digit, point, 16 digits, `e`, sign, two digits), values
    finite, t in [0, 1e10], a gripper's width in [0, 1] and status -1, 0 or 1. The numbers are parsed all at
    once by Arrow (correctly rounded, as `json.loads`), from string views into the payloads' bytes."""
    import pyarrow as pa
    import pyarrow.compute as pc

    rows = payloads if isinstance(payloads, np.ndarray) else _payload_rows(payloads)
    if rows is None or not len(rows):
        return None
    rows = np.ascontiguousarray(rows)
    first = rows[0].tobytes() if first is None else first
    n, size = rows.shape
    if len(first) != size:
        return None
    layout = _json_template(key, first)
    if layout is None:
        return None
    slots, floats, base, bound = layout
    step = max(1, _CHECK_BYTES // size)
    if not all(((rows[lo:lo + step] - base) < bound).all() for lo in range(0, n, step)):
        return None
    sign, exp_sign = rows[:, floats], rows[:, [at + 20 for at in floats]]
    if not (((sign == ord(" ")) | (sign == ord("-"))).all()
            and ((exp_sign == ord("+")) | (exp_sign == ord("-"))).all()):
        return None
    # each number as a string view (length, its first 4 bytes, buffer 0, offset), a positive one after its space
    k, flat = len(floats), rows.reshape(-1)
    space = (sign == ord(" ")).ravel()
    start = ((np.arange(n) * size)[:, None] + floats).ravel() + space
    views = np.zeros((n * k, 4), dtype=np.int32)
    views[:, 0] = _FLOAT_WIDTH - space
    views[:, 1] = _at(flat, "<i4", start)
    out = np.empty((n, len(slots)))
    step = max(1, _PARSE_BYTES // size)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        part = views[lo * k:hi * k]
        part[:, 3] = start[lo * k:hi * k] - lo * size
        strings = pa.Array.from_buffers(pa.string_view(), len(part),
                                        [None, pa.py_buffer(part), pa.py_buffer(flat[lo * size:hi * size])])
        out[lo:hi, :k] = pc.cast(strings, pa.float64()).to_numpy().reshape(hi - lo, k)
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
    return out if _in_range(key, out) else None


def _batch_recording(msgs: _BatchMessages, meta: dict[str, Any]) -> Recording | None:
    """The Recording of a file whose robot streams `_stream_arrays` (msgpack) or `_json_stream_arrays` (JSON)
    decodes, each stream in one encoding, and whose every stream keeps its time line (each sample after its
    stream's last by at most FILE_CLOCK's step: the clock would take all); the other messages decoded one by
    one. None for any other file."""
    others: list[tuple[str, float, dict[str, Any]]] = []
    for log_time, _, key, data, encoding in sorted(msgs.others):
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
        as_json, as_msgpack = msgs.stream(key, MESSAGE_ENCODING), msgs.stream(key, MSGPACK_ENCODING)
        if as_json is not None and as_msgpack is not None:
            a: np.ndarray | None = None  # one stream in two encodings: read message by message
        else:
            a = next((x for x in (as_json, as_msgpack) if x is not None), np.empty((0, 1 + width)))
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

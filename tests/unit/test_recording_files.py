"""Recording files: MCAP round trip, truncation, corruption and bad messages; CSV and labels CSV."""

from __future__ import annotations

import json
import logging
import struct
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.opcode import Opcode
from mcap.records import Chunk

from shared import keys, schema
from shared.recording import NO_GRIPPER_STATUS, NO_GRIPPER_WIDTH, Recording
from shared.recording_files import (
    CSV_COLUMNS,
    SAMPLED_KEYS,
    McapRecordingWriter,
    RecordingError,
    _csv_checked_rows,
    _csv_columns,
    _csv_rows,
    decode_sample,
    encode_json_sample,
    read_chunk,
    read_csv,
    read_labels_csv,
    read_mcap,
    read_recording,
    write_csv,
    write_labels_csv,
    write_mcap,
    write_recording,
)
from tests.conftest import HANDBOOK

DATA = HANDBOOK / "data"
ARRAYS = ("ft_t", "ft", "pose_t", "pose", "grip_t", "grip")


def make_recording(seconds: float = 4.0, seed: int = 0) -> Recording:
    """A recording with every kind of content: 500 Hz ft, 100 Hz pose, 50 Hz gripper, tool, pedals, truth."""
    rng = np.random.default_rng(seed)
    ft_t = np.round(np.arange(0.0, seconds, 0.002), 6)
    pose_t = ft_t[::5].copy()
    grip_t = ft_t[::10].copy()
    q = rng.normal(size=(len(pose_t), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pose = np.column_stack([rng.uniform(-0.5, 0.5, (len(pose_t), 3)), q])
    grip = np.column_stack([rng.uniform(0, 1, len(grip_t)), rng.choice([-1.0, 0.0, 1.0], len(grip_t))])
    half = seconds / 2
    return Recording(
        ft_t=ft_t, ft=rng.normal(0, 3, (len(ft_t), 6)), pose_t=pose_t, pose=pose, grip_t=grip_t, grip=grip,
        tools=[(0.0, {"name": "parallel_gripper", "mass": 0.9, "com": [0.0, 0.0, 0.06]})],
        truth=[{"label": "move", "t_start": 0.0, "t_end": half},
               {"label": "press", "t_start": half, "t_end": float(ft_t[-1])}],
        pedals=[(0.01, "teach"), (half, "gripper")],
        states=[(0.01, {"t": 0.01, "recording": True, "demo_id": "demo_0007"})],
        extra=[(keys.EXECUTOR_STATUS, 1.0,
                {"t": 1.0, "state": "running", "skill_index": 0, "label": "move"})],
        meta={"scenario": "stamping", "seed": np.int64(7), "knobs": {"speed": 1.2, "tool": "stamp"}},
    )


def assert_same(a: Recording, b: Recording) -> None:
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.tools == b.tools
    assert a.truth == b.truth
    assert a.pedals == b.pedals
    assert a.states == b.states
    assert a.extra == b.extra


def test_mcap_round_trip(tmp_path: Path) -> None:
    rec = make_recording()
    path = tmp_path / "demo.mcap"
    write_mcap(rec, path)
    back = read_mcap(path)
    assert_same(rec, back)
    assert back.meta == {"scenario": "stamping", "seed": 7, "knobs": {"speed": 1.2, "tool": "stamp"},
                         "truncated": False, "rejected": 0}
    assert not list(tmp_path.glob("*.part"))


def _chunks_with_indexes(path: Path) -> list[tuple[object, list[bytes]]]:
    """Each chunk of a file with the bytes of the message index records that follow it."""
    from shared.recording_files import _IndexedChunkReader

    out: list[tuple[object, list[bytes]]] = []
    with open(path, "rb") as f:
        reader = _IndexedChunkReader(f, emit_chunks=True, on_chunk=lambda c, i: out.append((c, i)))
        for record in reader.records:
            if isinstance(record, Chunk):
                reader.pending = (record, [])
        reader.flush()
    return out


def _parts_as_raw(found: tuple) -> list:
    """`read_indexed_chunk`'s stream parts and other messages as the RawMessages `read_chunk` appends."""
    _, parts, others, count = found
    raw = list(others)
    for (key, encoding), log_time, order, rows in parts:
        raw += [(int(t), int(o), key, r.tobytes(), encoding) for t, o, r in zip(log_time, order, rows, strict=True)]
    raw.sort(key=lambda m: m[1])
    assert len(raw) == count
    return raw


def _index_record(channel_id: int, entries: list[tuple[int, int]]) -> bytes:
    return struct.pack("<HI", channel_id, 16 * len(entries)) + b"".join(struct.pack("<QQ", *e) for e in entries)


@pytest.mark.slow
def test_chunks_are_read_as_the_mcap_library_reads_them(tmp_path: Path) -> None:
    """`read_chunk` (messages parsed with struct) and `read_indexed_chunk` (located by the message index, read
    with numpy) against the library's `breakup_chunk`, record by record; a message index that does not tell
    the truth (offsets moved, left out, repeated, of a record that is no message) gets the chunk read record
    by record, never another result."""
    from mcap.records import Channel, Message
    from mcap.records import Schema as McapSchema
    from mcap.stream_reader import breakup_chunk

    from shared.recording_files import _chunk_bytes, read_indexed_chunk

    path = tmp_path / "r.mcap"
    write_mcap(make_recording(seconds=30.0), path)
    chunks = _chunks_with_indexes(path)
    assert len(chunks) >= 2
    channels: dict[int, Channel] = {}
    for chunk, indexes in chunks:
        theirs = breakup_chunk(chunk, validate_crc=True)
        data = _chunk_bytes(chunk)
        found = read_indexed_chunk(data, indexes, dict(channels), order=7)
        raw: list = []
        records = read_chunk(data, channels, raw, order=7)
        assert records == [r for r in theirs if isinstance(r, Channel | McapSchema)]
        assert raw == [(r.log_time, 7 + i, channels[r.channel_id].topic, r.data, "json")
                       for i, r in enumerate(r for r in theirs if isinstance(r, Message))]
        assert found is not None and found[0] == records and _parts_as_raw(found) == raw
        assert {key for (key, _), *_ in found[1]} <= set(SAMPLED_KEYS) and found[1]
        # message indexes that lie
        entries = [struct.unpack_from("<QQ", b, 6 + 16 * i) for b in indexes for i in range(len(b[6:]) // 16)]
        cid = struct.unpack_from("<H", indexes[0])[0]
        (t0, first), *rest = sorted(entries, key=lambda e: e[1])
        wrong = [[_index_record(cid, rest)],  # one message left out
                 [_index_record(cid, [(t0, first + 1), *rest])],  # an offset inside a record
                 [_index_record(cid, [(t0, first), (t0, first), *rest])],  # an offset twice
                 [_index_record(cid, [(t0, 0), *rest])] if first else [b"\x00"],  # a record that is no message
                 [_index_record(cid, [(t0, len(data) + 5), *rest])],  # past the chunk's end
                 [indexes[0][:-3]]]  # a cut index record
        for lie in wrong:
            assert read_indexed_chunk(data, lie, dict(channels)) is None


def _batch(path: Path) -> Recording | None:
    """The batch read of `read_mcap` alone: the Recording, or None where it leaves a file to the message-by-
    message read."""
    from shared.recording_files import _batch_recording, _BatchMessages, _read_file, _Unbatchable

    batch = _BatchMessages()
    try:
        meta, _ = _read_file(path, batch)
        return _batch_recording(batch, meta)
    except _Unbatchable:
        return None


def _library_messages(path: Path) -> list:
    """The oracle: every message of a file as the `mcap` library's plain stream reader reads it (CRCs checked),
    as (log time, order, topic, payload, encoding), in log-time order (ties in file order)."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, Channel] = {}
    out = []
    with open(path, "rb") as f:
        for r in StreamReader(f, validate_crcs=True).records:
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                ch = channels[r.channel_id]
                out.append((r.log_time, len(out), ch.topic, r.data, ch.message_encoding))
    out.sort()
    return out


def _write_with_library(path: Path, rec: Recording, encoding: str = "json", shuffle: int = 0,
                        **options: object) -> None:
    """`rec` written by the `mcap` library's writer with `options` (compression, chunking, indexes), payloads as
    InTAP writes them; `shuffle`: messages in blocks of that many written in reverse (log times out of order)."""
    from mcap.writer import Writer

    messages = list(rec.messages())
    if shuffle:
        messages = [m for i in range(0, len(messages), shuffle) for m in reversed(messages[i:i + shuffle])]
    encode = encode_json_sample if encoding == "json" else schema.encode
    with open(path, "wb") as f:
        w = Writer(f, **options)
        w.start(profile="intap", library="test")
        w.add_metadata("intap", {"scenario": "library"})
        ids: dict[str, int] = {}
        for key, t, msg in messages:
            if key not in ids:
                ids[key] = w.register_channel(topic=key, message_encoding=encoding, schema_id=0)
            ns = int(round(t * 1e9))
            w.add_message(ids[key], log_time=ns, data=encode(key, msg), publish_time=ns)
        w.finish()


@pytest.mark.slow
def test_the_mcap_reader_reads_what_the_mcap_library_reads(tmp_path: Path) -> None:
    """The reader's messages equal those of the `mcap` library's plain reader loop (the oracle), and its
    Recording the message-by-message decoding of the oracle's messages, on files as InTAP writes them, as
    earlier versions wrote them (msgpack), with odd payloads, and as other writers may write them: lz4, no
    compression, no chunks, no message indexes, small chunks, log times out of file order."""
    from mcap.writer import CompressionType, IndexType

    from shared.recording_files import _decoded, _raw_messages, _recording_of

    rec = make_recording(seconds=6.0, seed=2)
    files: dict[str, bool] = {}  # name -> read in batches
    write_mcap(rec, tmp_path / "intap.mcap")
    files["intap.mcap"] = True
    with McapRecordingWriter(tmp_path / "msgpack.mcap", rec.meta, encoding="msgpack", chunk_size=20_000) as w:
        for key, t, msg in rec.messages():
            w.write(key, msg, t)
    files["msgpack.mcap"] = True
    with McapRecordingWriter(tmp_path / "odd.mcap") as w:  # a sample of another layout in the middle
        for key, t, msg in rec.messages():
            w.write_packed(key, b'{"t":%r,"f":[1,2,3],"tau":[0,0,0]}' % t if key == keys.ROBOT_FT and t == 3.0
                           else encode_json_sample(key, msg), t)
    files["odd.mcap"] = False
    variants = {"lz4.mcap": {"compression": CompressionType.LZ4},
                "plain.mcap": {"compression": CompressionType.NONE, "chunk_size": 4096},
                "unchunked.mcap": {"use_chunking": False},
                "no-index.mcap": {"index_types": IndexType.NONE, "chunk_size": 50_000},
                "msgpack-lz4.mcap": {"compression": CompressionType.LZ4, "encoding": "msgpack"}}
    for name, options in variants.items():
        _write_with_library(tmp_path / name, rec, **options)  # type: ignore[arg-type]
        files[name] = True
    _write_with_library(tmp_path / "shuffled.mcap", rec, shuffle=7, chunk_size=30_000)
    files["shuffled.mcap"] = True
    for name, batched in files.items():
        path = tmp_path / name
        oracle = _library_messages(path)
        raw, meta, truncated = _raw_messages(path)
        assert raw == oracle, name
        assert not truncated
        slow = _recording_of(_decoded(path, oracle, meta, False))
        assert (_batch(path) is not None) == batched, name
        fast = read_mcap(path)
        assert_same(fast, slow)
        assert fast.meta == {**slow.meta, "truncated": False}
        if name != "odd.mcap":
            assert_same(fast, rec)


@pytest.mark.slow
def test_the_batch_read_of_an_mcap_file_agrees_with_the_message_by_message_read(tmp_path: Path) -> None:
    """`read_mcap` decodes the robot streams of a file as this project writes it in batches; the result is the
    message-by-message read's (which judges each message, and reads every other file)."""
    from shared.recording_files import _decoded, _raw_messages, _recording_of

    good = tmp_path / "good.mcap"
    write_mcap(make_recording(seconds=10.0, seed=4), good)
    old = tmp_path / "old.mcap"  # as earlier versions wrote: msgpack, no schema
    with McapRecordingWriter(old, encoding="msgpack") as w:
        for key, t, msg in make_recording(seconds=3.0, seed=5).messages():
            w.write(key, msg, t)
    odd = tmp_path / "odd.mcap"  # one robot/ft sample with integers where the writer puts floats
    with McapRecordingWriter(odd, encoding="msgpack") as w:
        for key, t, msg in make_recording(seconds=2.0).messages():
            w.write_packed(key, msgpack.packb({"t": t, "f": [1, 2, 3], "tau": [0, 0, 0]}) if
                           key == keys.ROBOT_FT and t == 1.0 else schema.encode(key, msg), t)
    odd_json = tmp_path / "odd-json.mcap"  # the same in JSON: another layout
    with McapRecordingWriter(odd_json) as w:
        for key, t, msg in make_recording(seconds=2.0).messages():
            w.write_packed(key, b'{"t":%r,"f":[1,2,3],"tau":[0,0,0]}' % t if key == keys.ROBOT_FT and t == 1.0
                           else encode_json_sample(key, msg), t)
    late = tmp_path / "late.mcap"  # a later chunk's sample in another layout than the stream's first
    with McapRecordingWriter(late, chunk_size=10_000) as w:
        for key, t, msg in make_recording(seconds=4.0).messages():
            w.write_packed(key, b'{"t":%r,"f":[1.5,2.5,3.5],"tau":[0.5,0.5,0.5]}' % t
                           if key == keys.ROBOT_FT and t == 3.5 else encode_json_sample(key, msg), t)
    for path, batched in ((good, True), (old, True), (odd, False), (odd_json, False), (late, False)):
        raw, meta, truncated = _raw_messages(path)
        assert (_batch(path) is not None) == batched, path
        slow = _recording_of(_decoded(path, raw, meta, truncated))
        fast = read_mcap(path)
        assert_same(fast, slow)
        assert fast.meta == {**slow.meta, "truncated": False}


def test_mcap_metadata_texts_are_stored_as_texts_and_every_value_reads_back(tmp_path: Path) -> None:
    """Other tools show a metadata string as it is: `intap record`, not `"intap record"`; values that are not
    texts, and texts that would read as JSON, are JSON; older files' JSON-quoted texts still read."""
    from mcap.reader import make_reader

    meta = {"source": "intap record", "number_text": "123", "quoted": '"x"', "seed": 7, "knobs": {"a": [1, 2.5]},
            "empty": ""}
    rec = make_recording(seconds=1.0)
    rec.meta = dict(meta)
    path = tmp_path / "m.mcap"
    write_mcap(rec, path)
    with open(path, "rb") as f:
        stored = next(m.metadata for m in make_reader(f).iter_metadata() if m.name == "intap")
    assert stored["source"] == "intap record" and stored["number_text"] == '"123"' and stored["seed"] == "7"
    back = read_mcap(path).meta
    assert {k: back[k] for k in meta} == meta
    with McapRecordingWriter(tmp_path / "old.mcap") as w:  # as files before: every value JSON
        w._writer.add_metadata("intap", {"source": '"intap record"', "seed": "7"})
    assert {k: v for k, v in read_mcap(tmp_path / "old.mcap").meta.items() if k in ("source", "seed")} == {
        "source": "intap record", "seed": 7}


def test_mcap_unstorable_meta_is_a_clear_error(tmp_path: Path) -> None:
    rec = make_recording(0.1)
    rec.meta["callback"] = object()
    with pytest.raises(RecordingError, match="meta"):
        write_mcap(rec, tmp_path / "x.mcap")


def test_mcap_invalid_payload_is_refused_on_write(tmp_path: Path) -> None:
    rec = make_recording(0.1)
    rec.ft[3, 0] = np.nan
    with pytest.raises(RecordingError, match=r"robot/ft at t=0\.006"):
        write_mcap(rec, tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()


def _chunked_file(path: Path, chunks: int, per_chunk: int) -> list[tuple[int, int]]:
    """Write `chunks` chunks of `per_chunk` ft samples each; return each chunk's (start, end) in the file."""
    spans = []
    with McapRecordingWriter(path, {"scenario": "cut"}, chunk_size=1 << 30) as w:
        w.flush()  # header and metadata reach the file
        for i in range(chunks * per_chunk):
            w.write(keys.ROBOT_FT, {"t": i * 0.002, "f": [float(i), 0.0, 0.0], "tau": [0.0, 0.0, 0.0]})
            if (i + 1) % per_chunk == 0:
                start = path.stat().st_size
                w.flush()
                spans.append((start, path.stat().st_size))
    return spans


@pytest.mark.parametrize("chunks_kept", [0, 1, 3])
def test_truncated_mcap_yields_every_complete_chunk(tmp_path: Path, chunks_kept: int,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    full = tmp_path / "full.mcap"
    start, _ = _chunked_file(full, chunks=5, per_chunk=100)[chunks_kept]
    data = full.read_bytes()
    assert data[start] == Opcode.CHUNK
    (length,) = struct.unpack_from("<Q", data, start + 1)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: start + 9 + length // 2])  # in the middle of the next chunk record
    with caplog.at_level(logging.WARNING):
        rec = read_mcap(cut)
    assert rec.meta["truncated"] is True
    assert rec.meta["scenario"] == "cut"
    np.testing.assert_array_equal(rec.ft[:, 0], np.arange(chunks_kept * 100, dtype=float))
    assert "truncated" in caplog.text


def test_mcap_without_footer_is_complete_but_truncated(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    _chunked_file(full, chunks=2, per_chunk=10)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[:-8])  # the closing magic is missing
    rec = read_mcap(cut)
    assert len(rec.ft_t) == 20 and rec.meta["truncated"] is True


def test_corrupt_chunk_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "demo.mcap"
    write_mcap(make_recording(), path)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside the first (compressed) chunk
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=r"demo\.mcap: corrupt MCAP") as e:
        read_mcap(path)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(("content", "match"), [
    (b"", "too short"),
    (b"t,fx,fy\n1,2,3\n" * 20, "invalid magic"),
    (b"\x89MCAP0\r\n", "too short"),
])
def test_non_mcap_is_a_clear_error(tmp_path: Path, content: bytes, match: str) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=match) as e:
        read_recording(path)
    assert str(path) in str(e.value)


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="cannot read"):
        read_mcap(tmp_path / "nope.mcap")


def test_invalid_messages_are_counted_and_skipped(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "bad.mcap"
    good = {"f": [1.0, 2.0, 3.0], "tau": [0.0, 0.0, 0.0]}
    with McapRecordingWriter(path, encoding="msgpack") as w:
        w.write(keys.ROBOT_FT, {"t": 0.0, **good})
        nan = {"t": 0.002, "f": [float("nan"), 0, 0], "tau": [0, 0, 0]}
        w.write_packed(keys.ROBOT_FT, schema.pack(nan), 0.002)
        w.write_packed(keys.ROBOT_FT, b"\xc1 not msgpack", 0.003)
        w.write_packed(keys.ROBOT_FT, schema.pack({"t": 0.0, **good}), 0.004)  # duplicate time
        w.write_packed(keys.ROBOT_GRIPPER, schema.pack({"t": 0.004, "width": 2.0, "status": 1}), 0.004)
        w.write(keys.ROBOT_FT, {"t": 0.006, **good})
    with caplog.at_level(logging.WARNING):
        rec = read_mcap(path)
    assert rec.meta["rejected"] == 4
    np.testing.assert_array_equal(rec.ft_t, [0.0, 0.006])
    assert not rec.has_gripper
    assert "skipped 4 invalid" in caplog.text


def test_invalid_json_messages_are_counted_and_skipped(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "bad.mcap"
    good = {"f": [1.0, 2.0, 3.0], "tau": [0.0, 0.0, 0.0]}
    with McapRecordingWriter(path) as w:
        w.write(keys.ROBOT_FT, {"t": 0.0, **good})
        w.write_packed(keys.ROBOT_FT, b'{"t":0.002,"f":[NaN,0,0],"tau":[0,0,0]}', 0.002)
        w.write_packed(keys.ROBOT_FT, b"\xc1 not json", 0.003)
        w.write_packed(keys.ROBOT_FT, encode_json_sample(keys.ROBOT_FT, {"t": 0.0, **good}), 0.004)  # duplicate
        w.write_packed(keys.ROBOT_GRIPPER, b'{"t":0.004,"width":2.0,"status":1}', 0.004)
        w.write_packed(keys.ROBOT_POSE, b'[1, 2]', 0.005)
        w.write(keys.ROBOT_FT, {"t": 0.006, **good})
    with caplog.at_level(logging.WARNING):
        rec = read_mcap(path)
    assert rec.meta["rejected"] == 5
    np.testing.assert_array_equal(rec.ft_t, [0.0, 0.006])
    assert not rec.has_gripper and not len(rec.pose_t)
    assert "skipped 5 invalid" in caplog.text


def test_an_mcap_recording_declares_json_schemas_its_messages_validate_against(tmp_path: Path) -> None:
    """Every channel of a recording is JSON with the JSON Schema of its key (what Foxglove needs to decode and
    plot it); every message validates against its channel's schema; the metadata are plain texts."""
    import json

    import jsonschema
    from mcap.reader import make_reader

    rec = make_recording(seconds=3.0)
    rec.extra.append((keys.EXECUTOR_STATUS, 1.0, {"t": 1.0, "state": "running", "skill_index": 2, "label": "press"}))
    rec.meta["source"] = "intap record"
    path = tmp_path / "r.mcap"
    write_mcap(rec, path)
    seen: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        validators: dict[int, jsonschema.Draft202012Validator] = {}
        for sch, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json" and sch is not None and sch.encoding == "jsonschema"
            if sch.id not in validators:
                doc = json.loads(sch.data)
                jsonschema.Draft202012Validator.check_schema(doc)
                validators[sch.id] = jsonschema.Draft202012Validator(doc)
            validators[sch.id].validate(json.loads(message.data))
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
        (meta,) = [m for m in reader.iter_metadata() if m.name == "intap"]
    assert set(seen) >= {keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.ROBOT_TOOL, keys.SIM_TRUTH,
                         keys.EXECUTOR_STATUS}
    assert seen[keys.ROBOT_FT] == len(rec.ft_t)
    assert meta.metadata["source"] == "intap record" and meta.metadata["scenario"] == "stamping"
    # and a schema refuses what the reader refuses
    ft_schema = next(v for v in validators.values() if v.schema["title"] == "intap/robot/ft")
    assert not ft_schema.is_valid({"t": -1.0, "f": [0, 0, 0], "tau": [0, 0, 0]})
    assert not ft_schema.is_valid({"t": 1.0, "f": [0, 0], "tau": [0, 0, 0]})


def test_old_msgpack_recordings_still_read(tmp_path: Path) -> None:
    rec = make_recording()
    path = tmp_path / "old.mcap"
    with McapRecordingWriter(path, rec.meta, encoding="msgpack") as w:
        for key, t, msg in rec.messages():
            w.write(key, msg, t)
    assert_same(rec, read_mcap(path))


# ------------------------------------------------------------------------------------------------- CSV


def test_csv_round_trip_with_gripper(tmp_path: Path) -> None:
    rec = make_recording(1.0)
    rec.pose_t, rec.pose = rec.ft_t.copy(), np.repeat(rec.pose, 5, axis=0)[: len(rec.ft_t)]
    rec.grip_t, rec.grip = rec.ft_t.copy(), np.repeat(rec.grip, 10, axis=0)[: len(rec.ft_t)]
    path = tmp_path / "demo.csv"
    write_recording(rec, path)
    assert (tmp_path / "demo.labels.csv").exists()
    back = read_recording(path)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name), err_msg=name)
    assert back.truth == rec.truth


def test_csv_export_resamples_pose_and_gripper_onto_ft_times(tmp_path: Path) -> None:
    ft_t = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    half_turn = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]  # 90 degrees about z
    rec = Recording(
        ft_t=ft_t, ft=np.zeros((5, 6)), pose_t=np.array([0.0, 1.0]),
        pose=np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [1.0, 2.0, 0.0, *half_turn]]),
        grip_t=np.array([0.2, 1.2]), grip=np.array([[1.0, -1.0], [0.0, 1.0]]),
    )
    write_csv(rec, tmp_path / "r.csv")
    back = read_csv(tmp_path / "r.csv")
    np.testing.assert_allclose(back.pose[:, :3], [[0, 0, 0], [0.5, 1, 0], [1, 2, 0], [1, 2, 0], [1, 2, 0]])
    angle45 = [np.cos(np.pi / 8), 0.0, 0.0, np.sin(np.pi / 8)]
    np.testing.assert_allclose(back.pose[1, 3:], angle45, atol=1e-12)
    np.testing.assert_array_equal(back.grip, [[1, -1], [1, -1], [1, -1], [0, 1], [0, 1]])


def _write(path: Path, header: list[str], rows: list[list[object]]) -> Path:
    path.write_text("\n".join(",".join(map(str, r)) for r in [header, *rows]) + "\n")
    return path


def _row(t: float) -> list[object]:
    return [t, 0.5, 0.3, 0.1, 0.01, 0.02, 0.0, -0.5, -0.9, 0.5, 1, 0, 0, 0]


def test_csv_without_gripper_columns_is_closed_and_holding(tmp_path: Path) -> None:
    path = _write(tmp_path / "r.csv", list(CSV_COLUMNS), [_row(0.0), _row(0.01), _row(0.02)])
    rec = read_csv(path)
    assert not rec.has_gripper and len(rec.grip_t) == 0
    t, g = rec.gripper_or_default()
    np.testing.assert_array_equal(t, [0.0, 0.02])
    np.testing.assert_array_equal(g, [[NO_GRIPPER_WIDTH, NO_GRIPPER_STATUS]] * 2)
    write_csv(rec, tmp_path / "out.csv")  # still without gripper columns
    assert (tmp_path / "out.csv").read_text().splitlines()[0] == ",".join(CSV_COLUMNS)


def test_csv_columns_are_read_by_name(tmp_path: Path) -> None:
    header = [*CSV_COLUMNS, "gripper_width", "gripper_status"]
    rows = [[*_row(0.1 * i), 0.25 * i, -1] for i in range(3)]
    order = np.random.default_rng(1).permutation(len(header))
    path = _write(tmp_path / "r.csv", [header[i] for i in order], [[r[i] for i in order] for r in rows])
    rec = read_csv(path)
    np.testing.assert_array_equal(rec.ft_t, [0.0, 0.1, 0.2])
    np.testing.assert_array_equal(rec.pose[:, 0], [-0.5] * 3)
    np.testing.assert_array_equal(rec.grip, [[0.0, -1], [0.25, -1], [0.5, -1]])


GRIP = [*CSV_COLUMNS, "gripper_width", "gripper_status"]


@pytest.mark.parametrize(("header", "rows", "match"), [
    ([c for c in CSV_COLUMNS if c != "fy"], [_row(0.0)[:2] + _row(0.0)[3:]], r"missing column\(s\) fy"),
    (list(CSV_COLUMNS), [_row(0.0), [0.01, "abc", *_row(0)[2:]]], r"line 3, column fx: 'abc' is not a"),
    (list(CSV_COLUMNS), [_row(0.0), [0.01, 0, "nan", *_row(0)[3:]]], r"line 3, column fy: 'nan' is not fin"),
    (list(CSV_COLUMNS), [_row(0.1), _row(0.05)], r"line 3, column t: time 0.05 goes back from"),
    (list(CSV_COLUMNS), [_row(0.1), _row(0.1)], r"line 3, column t: time 0.1 duplicates"),
    (list(CSV_COLUMNS), [], "no data rows"),
    (list(CSV_COLUMNS), [_row(0.0)[:5]], r"line 2: 5 values for 14 columns"),
    ([*CSV_COLUMNS, "gripper_width"], [[*_row(0.0), 0.5]], "gripper_width without gripper_status"),
    (GRIP, [[*_row(0.0), 0.5, 2]], "gripper_status: 2 is not"),
    (GRIP, [[*_row(0.0), 1.5, 1]], "gripper_width: 1.5 is outside"),
    ([*CSV_COLUMNS, "fx"], [[*_row(0.0), 1]], r"duplicate column\(s\) fx"),
    (["start", "end", "label"], [[0, 1, "move"]], "this is a labels file"),
])
def test_bad_csv_is_a_clear_error(tmp_path: Path, header: list[str], rows: list[list[object]],
                                  match: str) -> None:
    path = _write(tmp_path / "bad.csv", header, rows)
    with pytest.raises(RecordingError, match=match) as e:
        read_recording(path)
    assert str(e.value).startswith(str(path)) and "\n" not in str(e.value)


@pytest.mark.parametrize("gripper", [True, False])
def test_the_column_wise_csv_reader_agrees_with_the_row_wise_one(tmp_path: Path, gripper: bool) -> None:
    """The fast path (pyarrow, column-wise) reads exactly what the checked row-wise reader reads, for files
    as people write them: a BOM, blank lines, spaces around the header's names, an unknown column."""
    rec = make_recording(seconds=6.0, seed=3)
    if not gripper:
        rec.grip_t, rec.grip = np.empty(0), np.empty((0, 2))
    path = tmp_path / "r.csv"
    write_csv(rec, path)
    lines = path.read_text().splitlines()
    lines[0] = " , ".join(lines[0].split(",")) + ", note"
    lines[1:] = [line + ",x" for line in lines[1:]]
    lines.insert(100, "")
    path.write_text("\ufeff" + "\n".join(lines) + "\n\n", encoding="utf-8")
    fast = read_csv(path)
    header, rows = _csv_rows(path, CSV_COLUMNS)
    columns = [*CSV_COLUMNS, *(["gripper_width", "gripper_status"] if gripper else [])]
    assert _csv_columns(path, header, columns) is not None, "the column-wise reader did not take a good file"
    slow = _csv_checked_rows(path, header, rows, columns, gripper)
    np.testing.assert_array_equal(fast.ft_t, slow[:, 0])
    np.testing.assert_array_equal(fast.ft, slow[:, 1:7])
    np.testing.assert_array_equal(fast.pose, slow[:, 7:14])
    np.testing.assert_array_equal(fast.grip, slow[:, 14:16] if gripper else np.empty((0, 2)))


def test_empty_csv_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "empty.csv"
    path.write_text("")
    with pytest.raises(RecordingError, match="empty file"):
        read_csv(path)


def test_unknown_suffix_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"unknown recording format '\.bag'"):
        read_recording(tmp_path / "x.bag")
    with pytest.raises(RecordingError, match="unknown recording format"):
        write_recording(make_recording(0.1), tmp_path / "x.txt")


def test_labels_csv_round_trip_and_errors(tmp_path: Path) -> None:
    skills = [{"label": "move", "t_start": 0.0, "t_end": 1.25},
              {"label": "phase3", "t_start": 1.25, "t_end": 2.5}]
    path = tmp_path / "x.labels.csv"
    write_labels_csv(skills, path)
    assert read_labels_csv(path) == skills
    _write(path, ["label", "start", "end"], [["move", 0, 1]])  # any column order
    assert read_labels_csv(path) == [{"label": "move", "t_start": 0.0, "t_end": 1.0}]
    for rows, match in [([[1, 0.5, "move"]], "need 0 <= start < end"),
                        ([[0, 1, ""]], "empty label"),
                        ([[1, 2, "a"], [0, 1, "b"]], "line 3, column start: 0 is before"),
                        ([[0, "x", "a"]], "column end: 'x' is not a number")]:
        _write(path, ["start", "end", "label"], rows)
        with pytest.raises(RecordingError, match=match):
            read_labels_csv(path)


@pytest.mark.skipif(not (DATA / "peeling" / "demo1.csv").exists(), reason="../shared/data is absent")
def test_real_peeling_recording_loads() -> None:
    rec = read_recording(DATA / "peeling" / "demo1.csv")
    assert rec.ft.shape == (13820, 6) and rec.pose.shape == (13820, 7)
    np.testing.assert_allclose(np.diff(rec.ft_t), 0.01, atol=1e-9)
    assert 137 < rec.duration < 139
    assert not rec.has_gripper
    np.testing.assert_allclose(np.linalg.norm(rec.pose[:, 3:], axis=1), 1.0, atol=1e-3)
    assert len(rec.truth) == 45 and rec.truth[0] == {"label": "phase1", "t_start": 0.0, "t_end": 7.56}


# ------------------------------------------------------------------------------- fast sample decoding

#: values at and beyond the schemas' edges (ranges, finiteness, types); the schema decides about each
ODD = [-1e-9, 0.0, 1.0, 1.0000001, 1.5, -0.5, 1e10, 1.0000001e10, float("nan"), float("inf"), -float("inf"),
       True, False, 1, 0, -1, 2, "1.0", None, [1.0]]
VALID = {keys.ROBOT_FT: {"t": 1.5, "f": [1.0, -2.0, 3.0], "tau": [0.1, 0.0, -0.2]},
         keys.ROBOT_POSE: {"t": 1.5, "p": [0.4, 0.0, 0.3], "q": [0.0, 1.0, 0.0, 0.0]},
         keys.ROBOT_GRIPPER: {"t": 1.5, "width": 0.5, "status": 1}}


def _variants(valid: dict[str, object]) -> list[dict[str, object]]:
    """The valid payload and many near it: each field (or vector item) odd, a field missing or extra."""
    out: list[dict[str, object]] = [valid, {**valid, "extra": 1}]
    out += [{**valid, "v": v} for v in (1, 2, True, 1.0, "1")]
    for name, value in valid.items():
        out.append({k: v for k, v in valid.items() if k != name})
        out += [{**valid, name: odd} for odd in ODD]
        if isinstance(value, list):
            out += [{**valid, name: value[:-1]}, {**valid, name: [*value, 0.5]}]
            out += [{**valid, name: [odd if j == i else x for j, x in enumerate(value)]}
                    for i in range(len(value)) for odd in ODD]
    return out


@pytest.mark.parametrize("key", SAMPLED_KEYS)
def test_the_json_batch_decoding_agrees_with_the_schema(key: str) -> None:
    """A stream of JSON payloads: the batch reader takes one only if each payload decodes, by the schema, to
    the same values; a stream with one odd payload is left to the message-by-message read."""
    from shared.recording_files import _json_stream_arrays

    rng = np.random.default_rng(3)
    base = [dict(VALID[key], t=float(i) * 0.002) for i in range(1, 6)]
    for m in base:
        for name, v in m.items():
            if isinstance(v, list):
                m[name] = [float(x) for x in rng.normal(0, 1, len(v))]
    payloads = [encode_json_sample(key, m) for m in base]
    rows = _json_stream_arrays(key, payloads)
    assert rows is not None
    for row, p in zip(rows, payloads, strict=True):
        m = schema.decode_json(key, p)
        assert row.tolist() == [m["t"], *(x for name in m if name != "t"
                                         for x in (m[name] if isinstance(m[name], list) else [m[name]]))]
    for variant in _variants(VALID[key]):
        try:
            text = encode_json_sample(key, {**variant, "t": 0.01}) if variant.keys() == VALID[key].keys() else None
        except (schema.SchemaError, ValueError, TypeError):
            text = None
        odd = text if text is not None else json.dumps(variant).encode()
        got = _json_stream_arrays(key, [*payloads, odd])
        if got is not None:
            m = schema.decode_json(key, odd)
            assert got[-1, 0] == m["t"], variant


@pytest.mark.parametrize("key", SAMPLED_KEYS)
def test_fast_sample_decoding_agrees_with_the_schema(key: str) -> None:
    for payload in _variants(VALID[key]):
        packed = msgpack.packb(payload, use_bin_type=True)
        try:
            expected = schema.decode(key, packed)
        except schema.SchemaError:
            with pytest.raises(schema.SchemaError):
                decode_sample(key, packed)
            continue
        got = decode_sample(key, packed)
        assert got == expected, payload
        assert [type(v) for v in got.values()] == [type(v) for v in expected.values()], payload

"""Fuzzing the recording readers (`shared.recording_files`): damaged MCAP files and random CSV text.

A reader either returns a Recording whose streams are sound (finite values, strictly increasing times) or
raises `RecordingError` (a ValueError) with a one-line message naming the file; never another exception.
MCAP inputs: a real recording bit-flipped, cut, overwritten or spliced, and random bytes after the magic.
CSV inputs: random text, and a valid recording with cells, rows and the header damaged.
Default example counts keep CI quick; `INTAP_FUZZ_EXAMPLES=N` runs N examples per test.
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared.recording import Recording
from shared.recording_files import (
    CSV_COLUMNS,
    GRIPPER_COLUMNS,
    RecordingError,
    read_csv,
    read_labels_csv,
    read_mcap,
    write_csv,
    write_labels_csv,
    write_mcap,
)
from tests.unit.test_recording_files import make_recording

EXAMPLES = int(os.environ.get("INTAP_FUZZ_EXAMPLES", "100"))
#: the default (CI) run is the same every time; a long run with INTAP_FUZZ_EXAMPLES explores at random
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
                derandomize="INTAP_FUZZ_EXAMPLES" not in os.environ)
MCAP_MAGIC = b"\x89MCAP0\r\n"


@functools.cache
def source_files() -> dict[str, bytes]:
    """A small valid MCAP file, CSV recording and labels CSV, as bytes (a plain cache, not a fixture, so that
    a failing example's report does not print them)."""
    d = Path(tempfile.mkdtemp(prefix="intap-fuzz-"))
    rec = make_recording(0.6)
    write_mcap(rec, d / "r.mcap")
    rec = make_recording(0.05)  # 25 rows: damage lands on every part often, and failures shrink fast
    rec.pose_t, rec.pose = rec.ft_t.copy(), np.repeat(rec.pose, 5, axis=0)[: len(rec.ft_t)]
    rec.grip_t, rec.grip = rec.ft_t.copy(), np.repeat(rec.grip, 10, axis=0)[: len(rec.ft_t)]
    write_csv(rec, d / "r.csv")
    write_labels_csv(rec.truth, d / "r.labels.csv")
    out = {name: (d / name).read_bytes() for name in ("r.mcap", "r.csv", "r.labels.csv")}
    shutil.rmtree(d)
    return out


def check_recording(rec: Recording) -> None:
    for t_name, v_name in (("ft_t", "ft"), ("pose_t", "pose"), ("grip_t", "grip")):
        t, v = getattr(rec, t_name), getattr(rec, v_name)
        assert len(t) == len(v)
        assert np.all(np.isfinite(t)) and np.all(np.isfinite(v)), v_name
        assert np.all(np.diff(t) > 0), f"{t_name} not strictly increasing"


def read_or_error(reader, path: Path) -> object | None:
    """The property: a result, or a RecordingError of one line that names the file."""
    try:
        return reader(path)
    except RecordingError as e:
        text = str(e)
        assert text and "\n" not in text and str(path) in text, text
        return None


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


mutations = st.lists(
    st.one_of(
        st.tuples(st.just("flip"), st.integers(0, 1 << 20), st.integers(1, 255)),
        st.tuples(st.just("cut"), st.integers(0, 1 << 20), st.just(0)),
        st.tuples(st.just("zero"), st.integers(0, 1 << 20), st.integers(1, 64)),
        st.tuples(st.just("dup"), st.integers(0, 1 << 20), st.integers(1, 64)),
    ),
    min_size=1, max_size=4,
)


def mutate(data: bytes, ops: list[tuple[str, int, int]]) -> bytes:
    b = bytearray(data)
    for op, pos, arg in ops:
        if not b:
            break
        i = pos % len(b)
        if op == "flip":
            b[i] ^= arg
        elif op == "cut":
            del b[i:]
        elif op == "zero":
            b[i:i + arg] = bytes(len(b[i:i + arg]))
        else:
            b[i:i] = b[i:i + arg]
    return bytes(b)


@FUZZ
@given(ops=mutations)
def test_damaged_mcap(tmp_path: Path, ops: list[tuple[str, int, int]]) -> None:
    rec = read_or_error(read_mcap, _write(tmp_path, "x.mcap", mutate(source_files()["r.mcap"], ops)))
    if rec is not None:
        check_recording(rec)


@FUZZ
@given(body=st.binary(max_size=400), magic=st.booleans())
def test_random_bytes_as_mcap(tmp_path: Path, body: bytes, magic: bool) -> None:
    rec = read_or_error(read_mcap, _write(tmp_path, "x.mcap", (MCAP_MAGIC if magic else b"") + body))
    if rec is not None:
        check_recording(rec)


cell_values = st.one_of(
    st.sampled_from(["", "nan", "inf", "-inf", "1e309", "-0", "0x10", "1_0", " 1 ", "NaN", "+1", "1e-400",
                     "\x00", "\"", "\"a,b\"", "∞", "٣", "1,2", "\r", "\n", "-1", "2", "0.5"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(max_size=8),
)


@pytest.mark.slow
@FUZZ
@given(st.data())
def test_damaged_csv(tmp_path: Path, data: st.DataObject) -> None:
    lines = source_files()["r.csv"].decode().splitlines()
    header, rows = lines[0].split(","), [line.split(",") for line in lines[1:]]
    for _ in range(data.draw(st.integers(1, 4))):
        what = data.draw(st.sampled_from(["cell", "drop_row", "dup_row", "swap_rows", "drop_col", "rename",
                                          "extra_col", "short_row"]))
        r = data.draw(st.integers(0, len(rows) - 1))
        c = data.draw(st.integers(0, len(header) - 1))
        if what == "cell" and c < len(rows[r]):
            rows[r][c] = data.draw(cell_values)
        elif what == "drop_row":
            del rows[r]
        elif what == "dup_row":
            rows.insert(r, list(rows[r]))
        elif what == "swap_rows":
            rows[r], rows[-1] = rows[-1], rows[r]
        elif what == "drop_col":
            del header[c]
            for row in rows:
                del row[c:c + 1]
        elif what == "rename":
            header[c] = data.draw(st.sampled_from([*CSV_COLUMNS, *GRIPPER_COLUMNS, "start", "label", "", "T"]))
        elif what == "extra_col":
            header.append(data.draw(st.text(max_size=5)))
            for row in rows:
                row.append(data.draw(cell_values))
        elif what == "short_row":
            rows[r] = rows[r][:c]
        if not rows or not header:
            break
    text = "\n".join([",".join(header), *(",".join(row) for row in rows)])
    rec = read_or_error(read_csv, _write(tmp_path, "x.csv", text.encode("utf-8", "surrogatepass")))
    if rec is not None:
        check_recording(rec)
        assert np.all(np.linalg.norm(rec.pose[:, 3:7], axis=1) > 0)


@FUZZ
@given(text=st.text(max_size=400), prefix=st.sampled_from(["", ",".join(CSV_COLUMNS) + "\n", "start,end,label\n"]))
def test_random_csv_text(tmp_path: Path, text: str, prefix: str) -> None:
    path = _write(tmp_path, "x.csv", (prefix + text).encode("utf-8", "surrogatepass"))
    rec = read_or_error(read_csv, path)
    if rec is not None:
        check_recording(rec)
    labels = read_or_error(read_labels_csv, path)
    if labels is not None:
        assert all(0 <= s["t_start"] < s["t_end"] and s["label"] for s in labels)


@FUZZ
@given(data=st.binary(max_size=300))
def test_random_bytes_as_csv(tmp_path: Path, data: bytes) -> None:
    path = _write(tmp_path, "x.csv", data)
    rec = read_or_error(read_csv, path)
    if rec is not None:
        check_recording(rec)
    read_or_error(read_labels_csv, path)


@FUZZ
@given(ops=mutations)
def test_damaged_labels_csv(tmp_path: Path, ops: list[tuple[str, int, int]]) -> None:
    path = _write(tmp_path, "x.labels.csv", mutate(source_files()["r.labels.csv"], ops))
    labels = read_or_error(read_labels_csv, path)
    if labels is not None:
        assert all(0 <= s["t_start"] < s["t_end"] and s["label"] for s in labels)
        assert [s["t_start"] for s in labels] == sorted(s["t_start"] for s in labels)

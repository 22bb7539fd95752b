"""The segmenter end to end on hand-made recordings: input checks, compensation, training, segment->labels
round trip, online == offline, the model file."""

from __future__ import annotations

import numpy as np
import pytest

from services.segmenter import resample
from services.segmenter.core import SegmenterConfig, segment_recording, truth_segments
from services.segmenter.metrics import boundaries, boundary_counts_strict
from services.segmenter.model import load_model, save_model
from services.segmenter.online import OnlineSegmenter
from services.segmenter.training import train_model
from shared import physics
from shared.recording import Recording
from shared.skills import (
    CLOSE_GRIPPER,
    CONTOUR,
    MOVE,
    OPEN_GRIPPER,
    PEG_IN_HOLE,
    PICK,
    PLACE,
    PRESS,
    SLIDE,
    USER,
)

TOOL = {"name": "gripper", "mass": 1.2, "com": [0.0, 0.01, 0.07]}
OBJECT_MASS = 0.3
DOWN = np.array([0.0, 1.0, 0.0, 0.0])


def _quat_about(axis: np.ndarray, angle: float) -> np.ndarray:
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def synthetic(plan: list[tuple[str, float]], seed: int, bias: bool = True) -> Recording:
    """A recording of the skills in `plan` (label, seconds): 500 Hz wrench, 100 Hz pose, 50 Hz gripper."""
    rng = np.random.default_rng(seed)
    hz = 500
    t_all, p_all, q_all, f_all, tau_all, w_all, s_all, truth, tools = [], [], [], [], [], [], [], [], []
    p = np.array([0.4, 0.0, 0.2])
    q = DOWN.copy()
    width, status, mass = 1.0, -1.0, TOOL["mass"]
    t0 = 0.0
    tools.append((0.0, dict(TOOL)))
    for label, dur in plan:
        n = int(dur * hz)
        u = np.arange(n) / hz
        s = u / dur
        f = np.zeros((n, 3))
        tau = np.zeros((n, 3))
        pos = np.repeat(p[None], n, 0)
        qs = np.repeat(q[None], n, 0)
        wid = np.full(n, width)
        stat = np.full(n, status)
        ramp = np.clip(np.minimum(u, dur - u) / 0.03, 0, 1)[:, None]
        if label == "hold":
            label = MOVE
        elif label == MOVE:
            target = p + rng.uniform(-0.08, 0.08, 3) * [1, 1, 0.5]
            k = 10 * s**3 - 15 * s**4 + 6 * s**5
            pos = p + k[:, None] * (target - p)
            tilt = rng.normal(0, 0.15)
            qs = np.array([_qmul(_quat_about(np.array([1.0, 0, 0]), tilt * x), q) for x in k])
        elif label == PRESS:
            f[:, 2] = rng.uniform(10, 20)
        elif label == SLIDE:
            d = rng.normal(size=2)
            d /= np.linalg.norm(d)
            v = 0.06 * np.array([*d, 0])
            pos = p + u[:, None] * v
            f[:] = [*(-2.5 * d), rng.uniform(7, 14)]
        elif label == CONTOUR:
            r, phi0 = 0.05, rng.uniform(0, 2 * np.pi)
            phi = phi0 + 1.5 * u
            centre = p - r * np.array([np.cos(phi0), np.sin(phi0), 0])
            pos = centre + r * np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], 1)
            f = -9.0 * np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], 1)
            f[:, 2] = 1.0
        elif label == PEG_IN_HOLE:
            pos = p - u[:, None] * [0, 0, 0.02]
            f[:, 2] = 7 + 2 * np.sin(2 * np.pi * 3 * u)
            tau[:, :2] = 0.8 * np.stack([np.sin(2 * np.pi * 2 * u), np.cos(2 * np.pi * 2 * u)], 1)
        elif label == USER:
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            f[:] = 7 * d
            tau[:] = [2.5, -1.0, 0.5]
            spin = _quat_about(np.array([0, 0, 1.0]), 0.0)
            qs = np.repeat(_qmul(spin, q)[None], n, 0)
        else:  # gripper skills
            new_w = {PICK: 0.35, CLOSE_GRIPPER: 0.0, PLACE: 1.0, OPEN_GRIPPER: 1.0}[label]
            wid = width + np.clip(s * 1.25, 0, 1) * (new_w - width)
            stat[:] = 0
            stat[-int(0.1 * hz):] = 1 if label == PICK else -1
            width, status = new_w, stat[-1]
            if label in (PICK, PLACE):
                mass = TOOL["mass"] + (OBJECT_MASS if label == PICK else 0.0)
                tools.append((t0 + dur, {**TOOL, "mass": mass}))
        if label in (PRESS, SLIDE, CONTOUR, PEG_IN_HOLE, USER):
            f *= ramp
            tau *= ramp
        truth.append({"label": label, "t_start": t0, "t_end": t0 + dur})
        t_all.append(t0 + u)
        p_all.append(pos)
        q_all.append(qs)
        f_all.append(f)
        tau_all.append(tau)
        w_all.append(wid)
        s_all.append(stat)
        p, q, t0 = pos[-1].copy(), qs[-1].copy(), t0 + dur
    t = np.concatenate(t_all)
    pose_q = np.concatenate(q_all)
    pose = np.concatenate([np.concatenate(p_all), pose_q], 1)
    rot = physics.rotation_matrices(pose_q)
    f_s = np.einsum("nji,nj->ni", rot, np.concatenate(f_all))
    tau_s = np.einsum("nji,nj->ni", rot, np.concatenate(tau_all))
    tool_k = np.searchsorted([x[0] for x in tools], t, side="right") - 1
    masses = np.array([tools[k][1]["mass"] for k in tool_k])
    com = np.tile(TOOL["com"], (len(t), 1))
    ft = np.concatenate([f_s, tau_s], 1) + physics.tool_weight_wrench(pose_q, masses, com)
    if bias:
        ft += rng.normal(0, [0.8, 0.8, 0.8, 0.05, 0.05, 0.05])
    ft += rng.normal(0, [0.05] * 3 + [0.005] * 3, ft.shape)
    grip = np.stack([np.concatenate(w_all), np.concatenate(s_all)], 1)
    pose_idx, grip_idx = np.arange(0, len(t), 5), np.arange(0, len(t), 10)
    return Recording(t, ft, t[pose_idx], pose[pose_idx], t[grip_idx], grip[grip_idx], tools=tools,
                     truth=truth)


def _plan(rng: np.random.Generator) -> list[tuple[str, float]]:
    def mv() -> tuple[str, float]:
        return (MOVE, float(rng.uniform(0.8, 1.5)))
    contacts = [PRESS, SLIDE, CONTOUR, PEG_IN_HOLE, USER]
    rng.shuffle(contacts)
    plan = [("hold", 0.6), (MOVE, 1.0)]
    for c in contacts:
        plan += [(c, float(rng.uniform(1.0, 2.0))), mv()]
    plan += [(PICK, 0.6), mv(), (PLACE, 0.6), mv(), (CLOSE_GRIPPER, 0.6), mv(), (OPEN_GRIPPER, 0.6), mv(),
             (PRESS, 1.2), (SLIDE, 1.5), mv()]
    return plan


@pytest.fixture(scope="module")
def demos() -> list[Recording]:
    rng = np.random.default_rng(7)
    return [synthetic(_plan(rng), seed=i) for i in range(8)]


@pytest.fixture(scope="module")
def model(demos):
    return train_model(demos[:6], n_jobs=1)


@pytest.mark.slow
def test_compensation_removes_tool_weight_and_bias(demos) -> None:
    sig = resample.prepare(demos[0])
    free = np.zeros(len(sig), bool)
    for s in truth_segments(demos[0], float(sig.t[0]), len(sig)):
        if s.label == MOVE:
            free[s.start + 5:s.end - 5] = True
    assert np.abs(sig.wrench[free, :3]).max() < 0.5
    assert np.abs(sig.wrench[free, 3:]).max() < 0.1
    assert np.abs(sig.bias[:3]).max() > 0.05  # the synthetic bias was found


@pytest.mark.slow
def test_round_trip_on_unseen_recordings(demos, model) -> None:
    for rec in demos[6:]:
        seg = segment_recording(rec, model)
        truth = truth_segments(rec, seg.t0, seg.n)
        c = boundary_counts_strict([seg.time(i) for i in boundaries(truth)],
                                   [seg.time(i) for i in boundaries(seg.combined)])
        assert c.f1 >= 0.9, (c, seg.skills())
        found = {s["label"] for s in seg.skills()}
        assert {PICK, PLACE, CLOSE_GRIPPER, OPEN_GRIPPER, MOVE} <= found


@pytest.mark.slow
def test_an_evaluation_in_two_processes_equals_the_one_in_this_process(demos, model) -> None:
    from services.segmenter.evaluate import evaluate_model

    one = evaluate_model(demos, model, n_jobs=1).report()
    two = evaluate_model(demos, model, n_jobs=2, parallel_from_s=0.0).report()
    for r in (one, two):
        r.pop("timing")
    assert one == two


@pytest.mark.slow
def test_online_final_equals_offline(demos, model) -> None:
    rec = demos[7]
    for config in (SegmenterConfig(), SegmenterConfig.thesis()):
        offline = segment_recording(rec, model, config)
        online = OnlineSegmenter(model, config)
        updates = []
        for key, t, msg in rec.messages():
            u = online.push(key, msg, t)
            if u is not None:
                updates.append(u)
        final = online.finish()
        assert final.combined == offline.combined
        assert final.semantic == offline.semantic
        assert final.data_driven == offline.data_driven
        statuses = {s["status"] for u in updates for s in u.skills}
        assert statuses == {"predicting", "preliminary", "final"}
        # every skill shown as final during the demonstration is in the final result
        final_skills = {(s["label"], s["start"], s["end"]) for s in offline.skills()}
        for u in updates:
            for s in u.skills:
                if s["status"] == "final":
                    assert (s["label"], s["t_start"], s["t_end"]) in final_skills


@pytest.mark.slow
def test_model_file_round_trip_and_refusals(model, demos, tmp_path) -> None:
    path = save_model(model, tmp_path / "m.npz")
    again = load_model(path)
    a = segment_recording(demos[6], model)
    b = segment_recording(demos[6], again)
    assert a.combined == b.combined
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="model"):
        load_model(bad)
    (tmp_path / "x.npz").write_text("hello")
    with pytest.raises(ValueError, match="not a segmentation model file"):
        load_model(tmp_path / "x.npz")
    with pytest.raises(ValueError, match="does not exist"):
        load_model(tmp_path / "none.npz")


def _with(rec: Recording, **changes) -> Recording:
    names = ("ft_t", "ft", "pose_t", "pose", "grip_t", "grip", "tools", "truth")
    fields = {k: getattr(rec, k) for k in names}
    return Recording(**{**fields, **changes})


def test_bad_input_is_refused_with_one_line(demos) -> None:
    rec = demos[0]
    nan = rec.ft.copy()
    nan[100, 2] = np.nan
    back = rec.pose_t.copy()
    back[50] = back[48]
    gap = np.concatenate([rec.ft_t[:1000], rec.ft_t[1200:]])
    cases = {
        "no robot/ft samples": _with(rec, ft_t=np.empty(0), ft=np.empty((0, 6))),
        "NaN": _with(rec, ft=nan),
        "does not increase": _with(rec, pose_t=back),
        "gap of": _with(rec, ft_t=gap, ft=np.concatenate([rec.ft[:1000], rec.ft[1200:]])),
        "expected 7 values": _with(rec, pose=rec.pose[:, :6]),
    }
    for message, bad in cases.items():
        with pytest.raises(ValueError, match=message) as e:
            resample.prepare(bad)
        assert "\n" not in str(e.value)


@pytest.mark.slow
def test_other_rate_and_no_gripper_are_handled(demos, model) -> None:
    rec = demos[6]
    slow = _with(rec, ft_t=rec.ft_t[::4], ft=rec.ft[::4])  # 125 Hz
    a, b = segment_recording(rec, model), segment_recording(slow, model)
    assert [s.label for s in a.combined] == [s.label for s in b.combined]
    blind = segment_recording(_with(rec, grip_t=np.empty(0), grip=np.empty((0, 2))), model)
    assert not {s.label for s in blind.combined} & {PICK, PLACE, OPEN_GRIPPER, CLOSE_GRIPPER}


@pytest.fixture(scope="module")
def data_dir(demos, tmp_path_factory):
    from shared.recording_files import write_recording
    folder = tmp_path_factory.mktemp("data")
    for i, rec in enumerate(demos[:4]):
        write_recording(rec, folder / f"demo{i}.mcap")
    return folder


@pytest.mark.slow
def test_cli_train_segment_eval(data_dir, tmp_path, capsys) -> None:
    import json

    from cli.main import main
    model_path = tmp_path / "model.npz"
    assert main(["train", "--data", str(data_dir), "--out", str(model_path), "--jobs", "1"]) == 0
    assert "trained on 4 demonstrations" in capsys.readouterr().out
    target = str(data_dir / "demo3.mcap")
    assert main(["segment", target, "--model", str(model_path), "--json"]) == 0
    offline = json.loads(capsys.readouterr().out)["skills"]
    assert offline and set(offline[0]) == {"label", "start", "end"}
    assert main(["segment", target, "--model", str(model_path), "--json", "--online"]) == 0
    online = json.loads(capsys.readouterr().out)
    assert online["skills"] == offline and online["online"]["updates"] > 0
    plots = tmp_path / "plots"
    assert main(["eval", "--data", str(data_dir), "--model", str(model_path), "--json", "--plots", str(plots)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["methods"]) == {"semantic", "data_driven", "combined"}
    assert report["methods"]["combined"]["f1_strict"] > report["methods"]["data_driven"]["f1_strict"]
    assert len(report["methods"]["combined"]["confusion"]["matrix"]) == 10
    pngs = sorted(p.name for p in plots.glob("*.png"))
    assert "confusion_combined.png" in pngs and any(p.startswith("lanes_") for p in pngs)
    assert all((plots / p).stat().st_size > 10_000 for p in pngs)


@pytest.mark.slow
def test_cli_refuses_bad_model_and_input(data_dir, tmp_path, capsys) -> None:
    from cli.main import main
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really")
    assert main(["segment", str(data_dir / "demo0.mcap"), "--model", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not a segmentation model file" in err and err.count("\n") == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "--data", str(empty), "--out", str(tmp_path / "m.npz")]) == 2
    assert "no .mcap or .csv recordings" in capsys.readouterr().err


@pytest.mark.slow
def test_a_folder_is_read_in_parallel_in_name_order_and_a_bad_file_is_named(data_dir, tmp_path, capsys) -> None:
    """Eight files or more are read by `--jobs` processes: the same recordings, in name order, as one process
    reads them; a damaged file stops the command with one line that names it."""
    import shutil

    from cli.main import main
    from services.segmenter.cli import _read_dir
    folder = tmp_path / "many"
    folder.mkdir()
    sources = sorted(data_dir.glob("*.mcap"))
    for i in range(9):
        shutil.copy(sources[i % len(sources)], folder / f"rec{i}.mcap")
    one, two = _read_dir(folder, 1), _read_dir(folder, 2)
    assert [r.meta["file"] for r in two] == [f"rec{i}.mcap" for i in range(9)]
    for a, b in zip(one, two, strict=True):
        assert np.array_equal(a.ft, b.ft) and np.array_equal(a.pose, b.pose) and a.truth == b.truth
    (folder / "rec4.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    assert main(["train", "--data", str(folder), "--out", str(tmp_path / "m.npz"), "--jobs", "2"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("intap")]  # not tqdm's bars
    assert len(err) == 1 and "rec4.mcap" in err[0], err

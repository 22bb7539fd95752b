"""The recording commands: `intap record` / `intap replay` over a real Zenoh hub, `intap export`, and
`intap dataset generate` with the real simulator."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from cli.main import main
from cli.system import SERVICE_CMD
from lab.dataset import DEFAULT_DEMOS, KNOB_HELP, RANDOM_SHARE, scenario_mix
from services.sensor_sim.simulate import SCENARIOS
from services.sensor_sim.teacher import TeacherKnobs
from shared import keys, schema
from shared.recording import Recording
from shared.recording_files import read_labels_csv, read_mcap, read_recording, write_mcap
from shared.session import SessionSettings, open_session

ARRAYS = ("ft_t", "ft", "pose_t", "pose", "grip_t", "grip")
NAMESPACE = "test/recorder"


def demo(seconds: float = 1.0) -> Recording:
    """A small demonstration as a cell publishes it: 500 Hz ft, 100 Hz pose, 50 Hz gripper, teach states."""
    rng = np.random.default_rng(3)
    t = np.round(np.arange(0.0, seconds, 0.002), 6) + 10.0
    t_mid, t_end = 10.0 + seconds / 2, float(t[-1])
    q = np.tile([0.0, 1.0, 0.0, 0.0], (len(t[::5]), 1))
    width = np.linspace(1, 0, len(t[::10]))
    return Recording(
        ft_t=t, ft=rng.normal(0, 2, (len(t), 6)), pose_t=t[::5].copy(),
        pose=np.column_stack([rng.uniform(-0.4, 0.4, (len(q), 3)), q]),
        grip_t=t[::10].copy(), grip=np.column_stack([width, np.zeros(len(width))]),
        tools=[(10.0, {"name": "parallel_gripper", "mass": 0.9, "com": [0.0, 0.0, 0.06], "t": 10.0})],
        truth=[{"label": "move", "t_start": 10.0, "t_end": t_mid},
               {"label": "close_gripper", "t_start": t_mid, "t_end": t_end}],
        pedals=[(10.0, "teach"), (t_end + 0.01, "teach")],
        states=[(10.0, {"t": 10.0, "recording": False, "demo_id": ""}),  # idle: not the end of a recording
                (10.001, {"t": 10.001, "recording": True, "demo_id": "demo_0001"}),
                (t_end + 0.01, {"t": t_end + 0.01, "recording": False, "demo_id": "demo_0001"})],
        meta={"scenario": "unit"},
    )


@pytest.fixture
def hub(router: str) -> str:
    """The test's Zenoh router (conftest), the hub every command connects to."""
    return router


def zenoh_flags(hub: str) -> list[str]:
    return ["--connect", hub, "--namespace", NAMESPACE]


def start_recorder(out: Path, hub: str, *extra: str) -> tuple[threading.Thread, dict[str, int]]:
    """Run `intap record` in a thread; return once its subscriptions have reached the hub."""
    result: dict[str, int] = {}
    argv = ["record", "--out", str(out), *extra, *zenoh_flags(hub)]
    thread = threading.Thread(target=lambda: result.setdefault("rc", main(argv)))
    thread.start()
    probe_settings = SessionSettings(connect=[hub], namespace=NAMESPACE)
    with open_session(probe_settings) as probe:
        pub = probe.declare_publisher(keys.RECORDED_KEYS[-1])  # the recorder subscribes to it last
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        assert pub.matching_status.matching, "the recorder never subscribed"
        pub.undeclare()
    return thread, result


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_replay_then_record_gives_the_same_recording(tmp_path: Path, hub: str) -> None:
    rec = demo()
    src, dst = tmp_path / "src.mcap", tmp_path / "dst.mcap"
    write_mcap(rec, src)
    thread, result = start_recorder(dst, hub, "--duration", "30")
    assert main(["replay", str(src), "--speed", "0", *zenoh_flags(hub)]) == 0
    thread.join(20)
    assert not thread.is_alive() and result["rc"] == 0
    back = read_mcap(dst)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name), err_msg=name)
    assert back.truth == rec.truth and back.tools == rec.tools and back.states == rec.states
    assert back.meta["stopped"] == "teaching stopped"  # at teach/state recording=false, not the duration
    assert back.meta["demo_id"] == "demo_0001" and back.meta["namespace"] == NAMESPACE


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_replay_keeps_time_at_the_given_speed(tmp_path: Path, hub: str) -> None:
    src = tmp_path / "src.mcap"
    write_mcap(demo(1.0), src)
    thread, result = start_recorder(tmp_path / "dst.mcap", hub, "--duration", "30")
    start = time.monotonic()
    assert main(["replay", str(src), "--speed", "4", *zenoh_flags(hub)]) == 0
    took = time.monotonic() - start
    thread.join(20)
    assert result["rc"] == 0
    assert took >= 1.0 / 4  # the 1 s recording, at four times real time, is not sent faster
    assert len(read_mcap(tmp_path / "dst.mcap").ft_t) == 500


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_record_stops_after_its_duration(tmp_path: Path, hub: str) -> None:
    out = tmp_path / "quiet.mcap"
    thread, result = start_recorder(out, hub, "--duration", "0.5")
    thread.join(20)
    assert result["rc"] == 0
    rec = read_mcap(out)
    assert rec.meta["stopped"] == "duration" and rec.meta["messages"] == 0 and not rec.meta["truncated"]


def test_replay_of_a_csv_recording(tmp_path: Path, hub: str) -> None:
    rec = demo(0.2)
    csv = tmp_path / "r.csv"
    main(["export", str(_mcap(tmp_path, rec)), "--out", str(csv)])
    with open_session(SessionSettings(connect=[hub], namespace=NAMESPACE)) as s:
        got: list[bytes] = []
        sub = s.declare_subscriber(keys.ROBOT_FT, lambda sample: got.append(sample.payload.to_bytes()))
        assert main(["replay", str(csv), "--speed", "0", *zenoh_flags(hub)]) == 0
        deadline = time.monotonic() + 5
        while len(got) < len(rec.ft_t) and time.monotonic() < deadline:
            time.sleep(0.02)
        sub.undeclare()
    assert len(got) == len(rec.ft_t)


def _mcap(tmp_path: Path, rec: Recording) -> Path:
    path = tmp_path / "rec.mcap"
    write_mcap(rec, path)
    return path


def test_export_mcap_to_csv_and_labels(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = demo(0.5)
    out = tmp_path / "out.csv"
    assert main(["export", str(_mcap(tmp_path, rec)), "--out", str(out)]) == 0
    assert "out.csv (+ labels)" in capsys.readouterr().out
    back = read_recording(out)
    np.testing.assert_array_equal(back.ft, rec.ft)
    assert read_labels_csv(tmp_path / "out.labels.csv") == rec.truth


@pytest.mark.parametrize(("argv", "message"), [
    (["replay", "missing.mcap", "--speed", "0"], "missing.mcap: cannot read"),
    (["replay", "x.mcap", "--speed", "-1"], "--speed must be 0"),
    (["record", "--out", "x.csv"], "--out must be an .mcap file"),
    (["record", "--out", "x.mcap", "--duration", "0"], "--duration must be positive"),
    (["export", "nope.bag", "--out", "x.csv"], "unknown recording format"),
])
def test_bad_arguments_fail_in_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str], argv: list[str],
                                        message: str) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


# ------------------------------------------------------------------------------------ dataset generate


def generate(out: Path, *extra: str) -> int:
    return main(["dataset", "generate", "--out", str(out), "--demos", "2", "--scenario", "stamping-incorrect",
                 "--speed", "1.8", *extra])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_dataset_generate_is_reproducible_from_its_seed(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert generate(a, "--seed", "5", "--workers", "2") == 0
    assert generate(b, "--seed", "5", "--workers", "1") == 0  # same data, whatever the process layout
    assert generate(c, "--seed", "6", "--workers", "1") == 0
    manifest = json.loads((a / "dataset.json").read_text())
    assert manifest == json.loads((b / "dataset.json").read_text())
    assert manifest["seed"] == 5 and manifest["demos"] == 2
    assert manifest["scenario_mix"] == {"stamping-incorrect": 2}
    assert manifest["knob_overrides"] == {"speed": 1.8}
    files = manifest["files"]
    assert [f["file"] for f in files] == ["demo_0000.mcap", "demo_0001.mcap"]
    assert files[0]["teacher"] != files[1]["teacher"]  # the teachers take turns
    assert all(f["knobs"]["speed"] == 1.8 for f in files)
    totals = {label: sum(f["skills"].get(label, 0) for f in files) for label in manifest["skill_counts"]}
    assert totals == manifest["skill_counts"] and totals["pick"] == 2
    for name in ("demo_0000.mcap", "demo_0001.mcap"):
        ra, rb, rc = (read_mcap(d / name) for d in (a, b, c))
        for field in ARRAYS:
            np.testing.assert_array_equal(getattr(ra, field), getattr(rb, field), err_msg=f"{name} {field}")
        assert ra.truth == rb.truth and ra.meta == rb.meta
        assert ra.meta["scenario"] == "stamping-incorrect" and ra.meta["knobs"]["speed"] == 1.8
        assert ra.ft.shape != rc.ft.shape or not np.array_equal(ra.ft, rc.ft)  # another seed, other data


def test_default_mix_is_mostly_random_sequences() -> None:
    mix = scenario_mix(DEFAULT_DEMOS, None)
    assert sum(mix.values()) == DEFAULT_DEMOS
    assert mix["random"] == round(RANDOM_SHARE * DEFAULT_DEMOS)
    assert set(mix) == set(SCENARIOS) and min(mix.values()) >= 6
    assert scenario_mix(3, ["stamping", "assembly"]) in ({"stamping": 2, "assembly": 1},
                                                         {"stamping": 1, "assembly": 2})


def test_knob_flags_are_the_teachers_knobs() -> None:
    assert list(KNOB_HELP) == [f.name for f in dataclasses.fields(TeacherKnobs)]


@pytest.mark.parametrize(("extra", "message"), [
    (["--speed", "5"], "speed=5.0 is outside its range"),
    (["--scenario", "juggling"], "unknown scenario 'juggling'"),
    (["--teacher", "zed"], "unknown teacher profile 'zed'"),
    (["--demos", "0"], "--demos must be at least 1"),
])
def test_dataset_generate_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
                                        message: str) -> None:
    assert main(["dataset", "generate", "--out", str(tmp_path / "d"), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_dataset_generate_keeps_an_existing_data_set(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "dataset.json").write_text("{}")
    assert main(["dataset", "generate", "--out", str(tmp_path), "--demos", "1"]) == 2
    assert "already holds a data set" in capsys.readouterr().err
    assert (tmp_path / "dataset.json").read_text() == "{}"


def _publish_ft(hub: str, n: int) -> None:
    with open_session(SessionSettings(connect=[hub], namespace=NAMESPACE)) as s:
        pub = s.declare_publisher(keys.ROBOT_FT, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 20
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        for i in range(n):
            pub.put(schema.encode(keys.ROBOT_FT, {"t": 1.0 + i * 0.002, "f": [float(i), 0, 0], "tau": [0, 0, 0]}))
        pub.undeclare()


@pytest.mark.slow
@pytest.mark.timeout(90)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_a_stopped_or_killed_recorder_leaves_a_readable_file(tmp_path: Path, hub: str, sig: int) -> None:
    """Ctrl-C closes the file properly; after kill -9 the flushed chunks are still there (truncated)."""
    out = tmp_path / "live.mcap"
    proc = subprocess.Popen([*SERVICE_CMD, "record", "--out", str(out), *zenoh_flags(hub)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _publish_ft(hub, 300)
        time.sleep(2.5)  # longer than the recorder's flush period
        proc.send_signal(sig)
        proc.wait(20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    rec = read_mcap(out)
    np.testing.assert_array_equal(rec.ft[:, 0], np.arange(300.0))
    if sig == signal.SIGINT:
        assert proc.returncode == 0 and rec.meta["stopped"] == "interrupted" and not rec.meta["truncated"]
    else:
        assert rec.meta["truncated"] and "stopped" not in rec.meta


@pytest.mark.slow
def test_tool_and_noise_knobs_reach_the_simulation(tmp_path):
    from lab.dataset import plan_dataset, simulate_demo

    (job,) = plan_dataset(tmp_path, 1, 5, ["stamping"], tool="gripper+tool-changer", noise=0.0)
    summary = simulate_demo(job)
    assert summary["tool"] == "gripper+tool-changer"
    rec = read_recording(tmp_path / summary["file"])
    assert rec.tools[0][1]["name"] == "gripper+tool-changer" and rec.meta["noise"] == 0.0
    with pytest.raises(ValueError, match="unknown tool"):
        plan_dataset(tmp_path, 1, 5, tool="hammer")
    with pytest.raises(ValueError, match="noise must be in"):
        plan_dataset(tmp_path, 1, 5, noise=9.0)

"""Simulated demonstrations end to end on real MuJoCo: truth per scenario, determinism, message schemas."""

from __future__ import annotations

import numpy as np
import pytest

from services.sensor_sim.simulate import SCENARIOS, demo_messages, simulate
from services.sensor_sim.teacher import TeacherKnobs
from shared import keys
from shared import skills as sk
from shared.clock import SampleClock
from shared.schema import validate

CALM = TeacherKnobs(forceful_setdown=0.0)

#: the skills of each scenario in order, Moves left out (thesis section 5.3 and fig. 3.2)
EXPECTED = {
    "stamping": [sk.PICK, sk.PRESS, sk.PRESS, sk.PLACE],
    "stamping-incorrect": [sk.PICK, sk.PRESS, sk.PLACE],
    "assembly": [sk.PICK, sk.SLIDE, sk.PLACE, sk.PICK, sk.PLACE, sk.PRESS],
    "assembly-incorrect": [sk.PICK, sk.SLIDE, sk.PLACE, sk.PRESS],
}


def _labels(truth: list[dict]) -> list[str]:
    return [s["label"] for s in truth]


def _check_contiguous(rec) -> None:  # noqa: ANN001
    truth = rec.truth
    assert truth[0]["t_start"] == pytest.approx(rec.meta["t_start"])
    assert truth[-1]["t_end"] == pytest.approx(rec.meta["t_end"])
    for a, b in zip(truth, truth[1:], strict=False):
        assert a["t_end"] == pytest.approx(b["t_start"])
        assert a["label"] != b["label"]
    assert all(s["t_end"] > s["t_start"] for s in truth)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_task_scenario_has_its_skills_in_order(name: str) -> None:
    rec = simulate(name, 7, CALM)
    _check_contiguous(rec)
    assert [x for x in _labels(rec.truth) if x != sk.MOVE] == EXPECTED[name]
    assert rec.meta["scenario"] == name and rec.meta["seed"] == 7
    assert {"knobs", "teacher", "tool", "layout"} <= set(rec.meta)


@pytest.mark.slow
def test_the_thesis_sequence_is_reproduced_with_press_then_slide_in_one_contact() -> None:
    rec = simulate("thesis-sequence", 3, CALM)
    _check_contiguous(rec)
    assert _labels(rec.truth) == [sk.MOVE, sk.PEG_IN_HOLE, sk.PLACE, sk.MOVE, sk.CLOSE_GRIPPER, sk.MOVE, sk.PRESS,
                                  sk.SLIDE, sk.MOVE, sk.USER, sk.MOVE]


@pytest.mark.slow
def test_a_forceful_set_down_creates_the_surplus_press_before_the_place() -> None:
    rec = simulate("stamping", 7, TeacherKnobs(forceful_setdown=1.0))
    labels = [x for x in _labels(rec.truth) if x != sk.MOVE]
    assert labels == [sk.PICK, sk.PRESS, sk.PRESS, sk.PRESS, sk.PLACE]


@pytest.mark.slow
def test_random_demonstrations_cover_every_skill() -> None:
    rec = simulate("random", 11)
    _check_contiguous(rec)
    assert set(_labels(rec.truth)) == set(sk.SKILLS)


@pytest.mark.slow
def test_simulation_is_deterministic_by_seed() -> None:
    a, b, c = simulate("stamping-incorrect", 4), simulate("stamping-incorrect", 4), simulate("stamping-incorrect", 5)
    assert np.array_equal(a.ft, b.ft) and np.array_equal(a.pose, b.pose) and a.truth == b.truth
    assert a.meta == b.meta
    assert a.ft.shape != c.ft.shape or not np.array_equal(a.ft, c.ft)


@pytest.mark.slow
def test_every_message_passes_its_schema_in_time_order() -> None:
    messages, meta = demo_messages("thesis-sequence", 2)
    clock: SampleClock[None] = SampleClock()  # teach/pedal: an event on the robot clock
    seen = set()
    for key, msg in messages:
        validate(key, msg)
        seen.add(key)
        if key in (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.TEACH_PEDAL):
            assert clock.offer(key, msg["t"], None).accepted, (key, msg["t"])  # each in order, none held
    assert {keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.ROBOT_TOOL, keys.TEACH_PEDAL,
            keys.TEACH_STATE, keys.SIM_TRUTH} <= seen
    ft_t = np.array([m["t"] for k, m in messages if k == keys.ROBOT_FT])
    assert np.allclose(np.diff(ft_t), 0.002, atol=1e-6)  # 500 Hz
    pedals = [m["pedal"] for k, m in messages if k == keys.TEACH_PEDAL]
    assert pedals[0] == "teach" and pedals[-1] == "teach" and "gripper" in pedals


def test_an_unknown_scenario_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown scenario 'stomping'.*stamping"):
        simulate("stomping", 0)
    assert {"stamping", "stamping-incorrect", "assembly", "assembly-incorrect", "thesis-sequence",
            "random"} <= set(SCENARIOS)


def test_knobs_out_of_range_are_refused() -> None:
    with pytest.raises(ValueError, match="speed"):
        TeacherKnobs(speed=10.0)


@pytest.fixture(scope="module")
def demos() -> list:
    return [simulate(name, seed) for name in ("thesis-sequence", "random") for seed in (0, 1)]


@pytest.mark.slow
def test_the_array_path_of_simulate_equals_the_live_messages() -> None:
    from shared.recording import Recording

    a = simulate("thesis-sequence", 2)
    b = Recording.from_messages(*demo_messages("thesis-sequence", 2))
    for name in ("ft_t", "ft", "pose_t", "pose", "grip_t", "grip"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.truth, a.tools, a.pedals, a.states, a.meta) == (b.truth, b.tools, b.pedals, b.states, b.meta)


@pytest.mark.slow
def test_a_peg_is_pushed_into_its_snug_hole_above_the_contact_threshold(demos: list) -> None:
    from services.sensor_sim.quality import span_levels

    pegs = [(rec, s) for rec in demos for s in span_levels(rec) if s.label == sk.PEG_IN_HOLE]
    assert len(pegs) == 4
    for rec, s in pegs:
        assert 8.0 <= s.median_force <= 20.0 and s.above >= 0.9 and s.max_force < 30.0, s
        z = rec.pose[(rec.pose_t >= s.t_start) & (rec.pose_t < s.t_end), 2]
        assert z[0] - z.min() > 0.02, (s, z[0], z.min())  # the peg goes 2-3 cm down the hole, it does not stick


@pytest.mark.slow
def test_contact_skills_are_above_and_moves_below_the_contact_threshold(demos: list) -> None:
    from services.sensor_sim.quality import span_levels

    levels = [s for rec in demos for s in span_levels(rec)]
    for label in sk.CONTACT_SKILLS:
        above = [s.above for s in levels if s.label == label]
        assert above and min(above) >= 0.85, (label, above)
    moves = [s for s in levels if s.label == sk.MOVE]
    assert np.median([s.p99_force for s in moves]) < 2.0
    assert max(s.p99_force for s in moves) < 2.5, max(moves, key=lambda s: s.p99_force)  # nothing drags in a Move


@pytest.mark.slow
def test_the_glue_stick_slides_over_the_area_on_every_surface() -> None:
    """The person's hand runs ahead of the tool by what the friction takes (up to the stickiest surface, 0.9):
    with a fixed 1 cm lead the glue stick stuck on most surfaces and slid 0.4-1.9 cm of its 6-10 cm stroke."""
    from lab.success import TaskJudge
    from services.sensor_sim.runner import STEPS_PER_TICK, CellRunner

    frictions, slid = [], []
    for seed in range(4):
        runner = CellRunner(seed=seed)
        runner.start_demo("assembly", seed)
        judge = TaskJudge("assembly", runner.cell)
        while not runner.demo_done:
            runner.step(STEPS_PER_TICK)
            judge.observe()
        frictions.append(runner.cell.layout.friction)
        slid.append(judge.slid)
    assert max(frictions) > 0.8 and min(frictions) < 0.45, "the seeds cover sticky and slippery surfaces"
    assert min(slid) >= 0.04, [f"{s * 100:.1f} cm at friction {f:.2f}" for s, f in zip(slid, frictions, strict=True)]

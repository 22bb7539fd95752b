"""The page's commands of issue 24 (pure, `services/gui/core.py` and `study.py`): the time line's tolerances and
the study's submissions are checked before anything is asked or stored, and refusals say what is wrong."""

from __future__ import annotations

import pytest

from services.gui import core, study


@pytest.mark.parametrize("text, words", [
    ('{"op": "keyframes", "position_tol": 0}', "keyframes.position_tol must be a number 0.0001..0.5 m, got 0"),
    ('{"op": "keyframes", "rotation_tol": "wide"}', "keyframes.rotation_tol must be a number 0.001..3.14159 rad"),
    ('{"op": "keyframes", "demo_id": ""}', "keyframes.demo_id must be a demonstration id of 1..128 characters"),
    ('{"op": "keyframes", "tolerance": 1}', "keyframes: unknown field(s) tolerance"),
    ('{"op": "study", "participant": "P1", "representation": "sbtg", "instrument": "nasa_tlx", "values": []}',
     "study.values must be a map of at most 16 item names to numbers"),
])
def test_bad_page_commands_are_refused_in_words(text, words):
    with pytest.raises(core.CommandError) as e:
        core.parse_command(text)
    assert words in str(e.value)


def test_the_time_line_is_refused_until_a_demonstration_is_stored():
    cmd = core.parse_command('{"op": "keyframes", "position_tol": 0.005}')
    with pytest.raises(core.CommandError, match="There is no stored demonstration yet"):
        core.check_command(core.GuiState(), cmd)
    state = core.GuiState(stored=[{"id": "a", "label": "move", "t_start": 0.0, "t_end": 1.0, "demo_id": "d"}], rev=1)
    core.check_command(state, cmd)  # a stored demonstration: asked


def submission(**kw):
    values = dict.fromkeys((i.name for i in study.NASA_TLX.items), 50)
    return {"participant": "P07", "representation": "tbtg", "instrument": "nasa_tlx", "values": values, **kw}


@pytest.mark.parametrize("change, words", [
    ({"participant": "P 07"}, "participant must be 1-32 letters, digits or '_.-', got 'P 07'"),
    ({"representation": "gantt"}, "representation must be one of sbtg, tbtg"),
    ({"instrument": "sus"}, "instrument must be one of teach, spot, nasa_tlx, iso9241_110"),
    ({"task": "painting"}, "task must be one of stamping, assembly"),
    ({"values": {"mental": 50}}, "nasa_tlx: missing physical, temporal, performance, effort, frustration"),
    ({"values": {**submission()["values"], "fun": 3}}, "nasa_tlx: unknown fun"),
    ({"values": {**submission()["values"], "effort": 105}}, "nasa_tlx.effort: 105 is outside 0..100"),
    ({"values": {**submission()["values"], "effort": True}}, "nasa_tlx.effort must be a number, got True"),
    ({"instrument": "iso9241_110", "values": dict.fromkeys((i.name for i in study.ISO_9241_110.items), 4.5)},
     "iso9241_110.suitability_for_the_users_tasks: 4.5 is not on the scale (steps of 1 from 1)"),
])
def test_a_submission_that_does_not_fit_its_instrument_says_which_field_and_why(change, words):
    with pytest.raises(study.StudyError) as e:
        study.check_submission(submission(**change))
    assert words in str(e.value)


def test_the_instruments_are_the_thesis_s_and_the_2020_principles():
    assert [i.name for i in study.NASA_TLX.items] == ["mental", "physical", "temporal", "performance", "effort",
                                                      "frustration"]
    assert (study.NASA_TLX.lo, study.NASA_TLX.hi, study.NASA_TLX.step) == (0, 100, 5)
    assert [i.title for i in study.ISO_9241_110.items] == [
        "Suitability for the user's tasks", "Self-descriptiveness", "Conformity with user expectations",
        "Learnability", "Controllability", "Use error robustness", "User engagement"]
    assert (study.ISO_9241_110.lo, study.ISO_9241_110.hi, study.ISO_9241_110.step) == (1, 7, 1)
    assert study.check_submission(submission())["values"]["mental"] == 50.0

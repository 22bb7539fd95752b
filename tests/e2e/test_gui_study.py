"""The study mode (/study, issue 24): the thesis's chapter-5 protocol on the page. In a real headless Chromium
against the real gui service (and a real graph store over Zenoh): the participant's task is timed, the wrong
skill of an incorrect program is marked, NASA-TLX and ISO 9241-110 are filled and saved, and the CSV downloaded
from the page holds the values entered. A bad submission is refused in words, counted, and stores nothing.
INTAP_GUI_SCREENSHOTS=DIR writes gui-study-390x844.png and gui-study-1280x800.png there."""

from __future__ import annotations

import csv
import io
import os
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from cli import main as cli
from services.graph_store.service import GraphStoreService, StoreSettings
from services.gui import study
from services.gui.service import GuiService
from services.gui.web import WebSettings
from tests.conftest import serving
from tests.e2e.test_gui_page import CHROMIUM, browser, off_screen, too_wide, wait_state  # noqa: F401
from tests.service.test_keyframes_service import l_shaped_with_a_grasp
from tests.timeline_demo import store_demo

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed")]
SHOTS = os.environ.get("INTAP_GUI_SCREENSHOTS")
TOKEN = "study-token-123"
TLX = {"mental": 35, "physical": 10, "temporal": 60, "performance": 25, "effort": 50, "frustration": 85}
ISO = {"suitability_for_the_users_tasks": 6, "self_descriptiveness": 5, "conformity_with_user_expectations": 7,
       "learnability": 4, "controllability": 6, "use_error_robustness": 3, "user_engagement": 5}


@pytest.fixture
def study_cell(zsettings, tmp_path):
    rec, skills = l_shaped_with_a_grasp()
    store_demo(tmp_path / "graph.db", rec, "d-l", skills)  # the stored task the teach step counts
    gui = GuiService(zsettings, WebSettings(port=0, token=TOKEN), study_file=tmp_path / "study.jsonl")
    with serving(GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db")), gui):
        yield gui, tmp_path / "study.jsonl"


def saved(page, step: str) -> str:
    page.wait_for_function(f"() => document.getElementById('{step}-saved').textContent.startsWith('Saved')")
    return page.inner_text(f"#{step}-saved")


@pytest.mark.parametrize("size", [(1280, 800), (390, 844)])
def test_the_study_forms_fill_submit_and_export_as_csv(study_cell, browser, tmp_path, size):  # noqa: F811
    gui, results = study_cell
    w, h = size
    page = browser.new_page(viewport={"width": w, "height": h}, has_touch=w < 1000, accept_downloads=True)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{gui.web.url}study?token={TOKEN}")
    page.wait_for_function("() => window.intapStudy && window.intapStudy.connected")
    page.fill("#participant", "P07")
    page.select_option("#representation", "tbtg")
    # 1. the task, timed from START to DONE; the stored task's length is saved with it
    page.select_option("#task", "stamping")
    page.click("#teach-start")
    page.wait_for_timeout(600)
    page.click("#teach-done")
    assert "2 skills" in saved(page, "teach")
    # 2. the incorrect program: exactly one skill differs from the stamping task's; the participant marks it
    page.click("#spot-show")
    shown = page.eval_on_selector_all("#spot-graph .node", "ns => ns.map(n => n.dataset.label)")
    differ = [i for i, (a, b) in enumerate(zip(shown, study.PROGRAM, strict=True)) if a != b]
    assert len(differ) == 1 and differ[0] == page.evaluate("window.intapStudy.wrong")
    page.wait_for_timeout(300)
    page.click(f"#spot-graph .node[data-index='{differ[0]}']")
    assert "(right)" in saved(page, "spot")
    # 3. NASA-TLX: six scales 0..100 in steps of 5
    assert page.eval_on_selector_all("#tlx-form input[type=range]", "ns => ns.map(n => [n.min, n.max, n.step])") \
        == [["0", "100", "5"]] * 6
    for name, v in TLX.items():
        page.eval_on_selector(f"#tlx-{name}", f"e => {{ e.value = '{v}'; e.dispatchEvent(new Event('input')); }}")
    page.click("#tlx-submit")
    saved(page, "tlx")
    # 4. ISO 9241-110: the seven principles, 1..7; a missing rating is said, not saved
    assert page.eval_on_selector_all("#iso-form legend", "ns => ns.map(n => n.textContent)") == [
        i.title for i in study.ISO_9241_110.items]
    page.click("#iso-submit")
    page.wait_for_selector(".toast.error:has-text('Rate every principle first')")
    for name, v in ISO.items():
        page.click(f"label[for='iso-{name}-{v}']")
    page.click("#iso-submit")
    saved(page, "iso")
    assert not too_wide(page, "study")
    if SHOTS:
        page.evaluate("() => document.getElementById('toasts').replaceChildren()")
        page.screenshot(path=str(Path(SHOTS) / f"gui-study-{w}x{h}.png"), full_page=True)  # every step filled
    # 5. the CSV the page's link downloads: one row per participant and measure, the values entered
    with page.expect_download() as dl:
        page.click("#export")
    text = Path(dl.value.path()).read_text()
    rows = list(csv.DictReader(io.StringIO(text)))
    assert list(rows[0]) == list(study.CSV_COLUMNS)
    got = {(r["instrument"], r["measure"]): r["value"] for r in rows}
    assert all(r["participant"] == "P07" and r["representation"] == "tbtg" for r in rows)
    assert len(rows) == 2 + 4 + 6 + 7
    assert {m: int(got[("nasa_tlx", m)]) for m in TLX} == TLX
    assert {m: int(got[("iso9241_110", m)]) for m in ISO} == ISO
    assert got[("spot", "correct")] == "1" and got[("spot", "marked_skill")] == str(differ[0] + 1)
    assert 0.3 <= float(got[("spot", "time_s")]) < 30 and 0.6 <= float(got[("teach", "time_s")]) < 60
    assert got[("teach", "skills")] == "2" and {r["task"] for r in rows if r["instrument"] == "teach"} == {"stamping"}
    assert text == study.StudyLog(results).csv()  # what the service keeps, nothing only in the page
    # and from the command line, with no service running
    out = tmp_path / f"export-{w}.csv"
    assert cli.main(["study", "export", "--out", str(out), "--study-file", str(results)]) == 0
    assert out.read_text() == text
    assert gui.counters["commands.study"] == 4 and not errors, errors
    page.close()


def test_a_bad_submission_is_refused_in_words_counted_and_stores_nothing(study_cell, browser):  # noqa: F811
    gui, results = study_cell
    page = browser.new_page()
    page.goto(f"{gui.web.url}study?token={TOKEN}")
    page.wait_for_function("() => window.intapStudy && window.intapStudy.connected")
    reply = page.evaluate("""() => new Promise((done) => {
        const ws = new WebSocket(`ws://${location.host}/ws?token=study-token-123`);
        ws.onopen = () => ws.send(JSON.stringify({op: 'study', req: 1, participant: 'P08', representation: 'sbtg',
            instrument: 'nasa_tlx', values: {mental: 37, physical: 0, temporal: 0, performance: 0, effort: 0,
            frustration: 0}}));
        ws.onmessage = (ev) => { const m = JSON.parse(ev.data); if (m.req === 1) { ws.close(); done(m); } };
    })""")
    assert reply["type"] == "error" and reply["message"] == (
        "Not saved: nasa_tlx.mental: 37 is not on the scale (steps of 5 from 0).")
    assert gui.counters["refused.study"] == 1 and not results.exists()
    # the export needs the operator token, as the page's websocket does
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"{gui.web.url}study.csv", timeout=5)
    assert e.value.code == 401
    with urllib.request.urlopen(f"{gui.web.url}study.csv?token={TOKEN}", timeout=5) as r:
        assert r.read().decode() == ",".join(study.CSV_COLUMNS) + "\n"
        assert r.headers["Content-Disposition"] == 'attachment; filename="intap-study.csv"'
    page.close()


def test_a_results_line_cut_off_by_a_crash_is_skipped_and_counted_the_others_kept(tmp_path):
    log = study.StudyLog(tmp_path / "study.jsonl")
    good = study.check_submission({"participant": "P01", "representation": "sbtg", "instrument": "iso9241_110",
                                   "values": dict.fromkeys((i.name for i in study.ISO_9241_110.items), 4)})
    log.append(good)
    with open(log.path, "a") as f:
        f.write('{"participant":"P02","representation":"sbtg","instr')  # the write a crash cut off
    log.append({**good, "participant": "P03"})
    rows = list(csv.DictReader(io.StringIO(log.csv())))
    assert [r["participant"] for r in rows] == ["P01"] * 7 + ["P03"] * 7 and log.unreadable == 1

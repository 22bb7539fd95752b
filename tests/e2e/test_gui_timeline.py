"""The time-line view on the page (issue 24): the stamping demonstration stored (real MuJoCo, real SQLite),
the real graph store and gui services over Zenoh, a real headless Chromium: SHOW TIME LINE draws one node per
keyframe beside the skill graph's count, and a new tolerance asks the store again. INTAP_GUI_SCREENSHOTS=DIR
writes gui-timeline-390x844.png and gui-timeline-1920x1080.png there."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import pytest

from services.graph_store.service import GraphStoreService, StoreSettings
from services.gui.service import GuiService
from services.gui.web import WebSettings
from shared.keyframes import keyframes
from tests.conftest import serving
from tests.e2e.test_gui_page import CHROMIUM, browser, off_screen, too_wide, wait_state  # noqa: F401
from tests.timeline_demo import clipped, stamping, store_demo

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no browser: {CHROMIUM} is not installed")]
SHOTS = os.environ.get("INTAP_GUI_SCREENSHOTS")


@pytest.fixture
def stamping_cell(zsettings, tmp_path):
    rec = stamping()
    skills = store_demo(tmp_path / "graph.db", rec, "sim-stamping-3")
    gui = GuiService(zsettings, WebSettings(port=0))
    with serving(GraphStoreService(zsettings, StoreSettings(db=tmp_path / "graph.db")), gui):
        yield gui, rec, skills


def keyframe_count(page) -> int:
    return page.eval_on_selector_all("#tl-nodes .keyframe", "ns => ns.length")


@pytest.mark.parametrize("size", [(1920, 1080), (390, 844)])
def test_the_stamping_demo_as_a_time_line_beside_its_skill_graph(stamping_cell, browser, size):  # noqa: F811
    gui, rec, skills = stamping_cell
    w, h = size
    page = browser.new_page(viewport={"width": w, "height": h}, has_touch=w < 1000)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(gui.web.url)
    wait_state(page, f"s.stored === {len(skills)}")
    assert page.is_visible("#timeline") and not page.is_visible("#tl-body")
    page.click("#btn-timeline")
    page.wait_for_selector("#tl-nodes .keyframe")
    # the same demonstration, as the store keeps it (the samples of its skills' spans), at the sliders' tolerances
    tol = page.evaluate("() => [window.intap.timeline.position_tol, window.intap.timeline.rotation_tol]")
    assert tol == pytest.approx([0.010, math.radians(11)])
    demo = clipped(rec, skills[0]["t_start"], skills[-1]["t_end"])
    expected = keyframes(demo, *tol)
    assert len(skills) == 9 and len(expected) > len(skills), (len(skills), len(expected))
    assert keyframe_count(page) == len(expected)
    assert page.inner_text("#tl-skill-count") == f"Skill graph: {len(skills)} skills"
    assert page.inner_text("#tl-keyframe-count") == f"Time line: {len(expected)} keyframes"
    whys = page.eval_on_selector_all("#tl-nodes .keyframe", "ns => ns.map(n => n.dataset.why)")
    assert whys == [k.why for k in expected] and whys.count("gripper") == 2  # the grasp and the release
    assert page.eval_on_selector_all(".tl-skill", "ns => ns.length") == len(skills)
    assert not too_wide(page, "time line") and not off_screen(page, "#btn-timeline, #menu button")
    if SHOTS:
        time.sleep(0.4)
        # on a phone the skill graph is above, scrolled past: the time line and both counts are in view
        page.evaluate("() => { document.getElementById('toasts').replaceChildren();"
                      f" if ({w} < 1000) document.getElementById('timeline').scrollIntoView({{block: 'start'}}); }}")
        page.screenshot(path=str(Path(SHOTS) / f"gui-timeline-{w}x{h}.png"))
    # the tolerance is the person's: 2 mm keeps more of the path's turns; the store is asked again
    page.eval_on_selector("#tl-position", "e => { e.value = '2'; e.dispatchEvent(new Event('change')); }")
    fine = keyframes(demo, 0.002, tol[1])
    assert len(fine) > len(expected)
    page.wait_for_function(f"() => document.querySelectorAll('#tl-nodes .keyframe').length === {len(fine)}")
    assert page.inner_text("#tl-keyframe-count") == f"Time line: {len(fine)} keyframes"
    assert page.inner_text("#tl-position-value") == "2 mm"
    assert gui.counters["commands.keyframes"] == 2 and not errors, errors
    page.close()

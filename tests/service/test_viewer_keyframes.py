"""The viewer logs the time-line view (TBTG, issue 24) of the last stored demonstration as its own entity:
points on the path and a lane from keyframe to keyframe. Real viewer service, real graph store (SQLite) over a
real Zenoh router, the .rrd read back with Rerun's reader."""

from __future__ import annotations

import pytest

from services.graph_store.service import GraphStoreService, StoreSettings
from services.viewer import core
from services.viewer.service import ViewerOptions, ViewerService
from tests.conftest import serving, wait_for
from tests.service.test_keyframes_service import l_shaped_with_a_grasp
from tests.timeline_demo import store_demo
from tests.unit.test_viewer_core import Rrd

pytestmark = pytest.mark.slow


def test_the_keyframes_of_the_stored_demonstration_are_points_on_the_path_and_a_lane(zsettings, tmp_path):
    rec, skills = l_shaped_with_a_grasp()
    store_demo(tmp_path / "g.db", rec, "d-l", skills)
    viewer = ViewerService(zsettings, ViewerOptions(viewer="none", save=str(tmp_path / "v.rrd")))
    with serving(viewer):  # the viewer first: it hears the graph the store publishes when it starts
        with serving(GraphStoreService(zsettings, StoreSettings(db=tmp_path / "g.db"))):
            assert wait_for(lambda: "keyframes" in viewer.bridge.lanes_with_data, 10), viewer.counters
            assert viewer.bridge.keyframes_due is None  # asked once per graph change, not on every tick
    rrd = Rrd(tmp_path / "v.rrd")
    assert rrd.states(core.LANES["keyframes"].path) == [
        (0.0, "K1 start"), (1.0, "K2 path turns"), (1.5, "K3 gripper"), (2.0, "")]
    _, points = rrd.column(core.KEYFRAMES, "Points3D:positions")
    assert len(points[-1]) == 4 and points[-1][1] == pytest.approx([0.2, 0.0, 0.0])
    _, labels = rrd.column(core.KEYFRAMES, "Points3D:labels")
    assert labels[-1] == ["K1", "K2", "K3", "K4"]
    style = rrd.static["/" + core.LANES["keyframes"].path]
    assert style["StateConfiguration:labels"] == ["K1 start", "K2 path turns", "K3 gripper", "K4 end"]

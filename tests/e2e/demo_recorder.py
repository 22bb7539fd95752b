"""A client that records the robot's own messages of live demonstrations, and the offline oracle of one: what
`intap segment` makes of exactly those samples (the graph a live cell must store when nothing is lost)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from services.segmenter.core import segment_recording
from services.segmenter.model import SegmentationModel
from shared import keys
from shared.recording import Recording
from shared.service import subscribe_valid

STREAMS = (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.ROBOT_TOOL, keys.TEACH_STATE)


class DemoRecorder:
    """Records STREAMS on `session` (valid messages, less those `skip(key, msg)` leaves out); `t0` is the robot
    time of the first recording `teach/state` heard, `t` that of the latest robot/ft."""

    def __init__(self, session: Any, skip: Callable[[str, dict[str, Any]], bool] = lambda k, m: False) -> None:
        self.recorded: list[tuple[str, dict[str, Any]]] = []
        self.t0: float | None = None
        self.t = 0.0
        self._skip = skip
        self._subs = [subscribe_valid(session, k, self._keep(k)) for k in STREAMS]

    def _keep(self, key: str) -> Callable[[dict[str, Any]], None]:
        def on(msg: dict[str, Any]) -> None:
            if self._skip(key, msg):
                return
            self.recorded.append((key, msg))
            if key == keys.TEACH_STATE and msg["recording"] and self.t0 is None:
                self.t0 = msg["t"]
            if key == keys.ROBOT_FT:
                self.t = msg["t"]
        return on

    def into_demo(self, seconds: float) -> bool:
        """Whether the robot's clock is `seconds` into the first demonstration heard."""
        return self.t0 is not None and self.t >= self.t0 + seconds

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()

    def span(self, demo: str) -> tuple[float, float]:
        """The robot times demonstration `demo` began and ended, as `teach/state` said."""
        t0 = next(m["t"] for k, m in self.recorded
                  if k == keys.TEACH_STATE and m["recording"] and m["demo_id"] == demo)
        t1 = next(m["t"] for k, m in self.recorded
                  if k == keys.TEACH_STATE and not m["recording"] and m["demo_id"] == demo and m["t"] > t0)
        return t0, t1

    def offline(self, demo: str, model: SegmentationModel) -> list[dict[str, Any]]:
        """The offline segmentation (combined) of the robot's messages of demonstration `demo`."""
        t0, t1 = self.span(demo)
        kept = [(k, m) for k, m in self.recorded if k != keys.TEACH_STATE and t0 <= m.get("t", t0) <= t1]
        return segment_recording(Recording.from_messages(kept), model).skills("combined")

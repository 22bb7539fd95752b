"""The viewer service: subscribes to the robot, graph, truth, teach and executor keys and logs them to Rerun.

A thin shell around `core.ViewerBridge`: the base class's worker thread hands each validated message to the
bridge, and the 50 ms tick lets it log the robot streams with `send_columns` once a second of them has
gathered; after a change of the stored graph it asks the store for the time line (`graph/keyframes`) of its
last demonstration and logs it (`core.log_keyframes`). The questions open when the viewer starts are listed
once from the `graph/questions` queryable (later ones are published). At the stop, the saved .rrd is rewritten
for a browser: compacted, with the final layout (the lanes that held data) as its only one
(`outputs.finish_rrd`).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import rerun as rr

from services.viewer import core, outputs
from services.viewer.blueprint import blueprint, lanes_shown
from shared import keys, schema
from shared.service import RemoteError, Service, call
from shared.session import SessionSettings, settings_from_args

#: how long the viewer waits at start for the list of open questions (no store: no list, no wait)
QUESTIONS_TIMEOUT_S = 2.0
#: how long the worker waits for the store's time line of a demonstration (asked once per graph change)
KEYFRAMES_TIMEOUT_S = 2.0
#: the streams judged by their times (`shared.clock`: out-of-order and far-off samples rejected)
TIME_CHECKED = (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER, keys.TEACH_STATE, keys.EXECUTOR_STATUS)


@dataclass
class ViewerOptions:
    """Where the viewer logs to (see `outputs.connect`)."""

    viewer: str = "auto"  # auto (native with a display, else web), native, web or none
    save: str | None = None  # also write this .rrd file
    bind: str = "127.0.0.1"  # interface the web viewer listens on
    web_port: int = 9090  # HTTP port of the web viewer
    grpc_port: int = 9876  # port of the viewer's gRPC proxy (native viewer or web)
    compensate: bool = True  # log the tool-compensated wrench too


class ViewerService(Service):
    """Logs the cell's streams to a Rerun viewer and/or an .rrd file."""

    name = "viewer"
    tick_period = 0.05

    def __init__(self, settings: SessionSettings | None = None, options: ViewerOptions | None = None,
                 announce: Callable[[str], None] | None = None) -> None:
        super().__init__(settings)
        self.options = options or ViewerOptions()
        self.announce = announce or self.log.info
        self.bridge: core.ViewerBridge | None = None
        self.outputs: outputs.Outputs | None = None
        self._busy_s = 0.0  # time spent in the bridge (handling + flushing)
        self._lanes_shown = lanes_shown()

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        g = parser.add_argument_group("viewer")
        g.add_argument("--viewer", choices=outputs.VIEWER_MODES, default="auto",
                       help="native viewer, web viewer, or none (auto: native with a display, else web)")
        g.add_argument("--save", metavar="FILE", help="also write the recording to this .rrd file")
        g.add_argument("--bind", default="127.0.0.1",
                       help="interface the web viewer listens on (default %(default)s; 0.0.0.0 for all)")
        g.add_argument("--web-port", type=int, default=9090,
                       help="web viewer HTTP port (default %(default)s)")
        g.add_argument("--grpc-port", type=int, default=9876, help="viewer gRPC port (default %(default)s)")
        g.add_argument("--no-compensation", action="store_true",
                       help="do not log the tool-compensated wrench")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ViewerService:
        options = ViewerOptions(viewer=args.viewer, save=args.save, bind=args.bind, web_port=args.web_port,
                                grpc_port=args.grpc_port, compensate=not args.no_compensation)
        return cls(settings_from_args(args), options,
                   announce=lambda text: print(f"intap: {text}", flush=True))

    def setup(self) -> None:
        o = self.options
        recording_id = f"{self.settings.namespace or 'intap'}-{time.time():.0f}"
        rec = rr.RecordingStream("intap", recording_id=recording_id)
        self.outputs = outputs.connect(rec, blueprint(), viewer=o.viewer, save=o.save, bind=o.bind,
                                       web_port=o.web_port, grpc_port=o.grpc_port)
        compensate = core.tool_weight_compensation if o.compensate else None
        self.bridge = core.ViewerBridge(rec, compensate=compensate, on_lanes=self._show_lanes)
        for key in self.bridge.keys:
            self.subscribe(key, lambda msg, k=key: self._handle(k, msg), time_checked=key in TIME_CHECKED)
        self._load_open_questions()
        self.announce("viewer logging to " + "; ".join(self.outputs.description))

    def _show_lanes(self, lanes: list[str]) -> None:
        """A lane beyond the core stages got its first data (the simulation's truth): it joins the layout."""
        shown = lanes_shown(lanes)
        if shown != self._lanes_shown:
            self._lanes_shown = shown
            self.outputs.rec.send_blueprint(blueprint(lanes))

    def _load_open_questions(self) -> None:
        try:
            listed = call(self.session, keys.GRAPH_QUESTIONS, timeout=QUESTIONS_TIMEOUT_S)["questions"]
        except (RemoteError, KeyError, TypeError) as e:
            self.log.info("no open questions listed (%s)", e)
            return
        for q in listed if isinstance(listed, list) else []:
            try:
                self._handle(keys.GRAPH_QUESTIONS, schema.validate(keys.GRAPH_QUESTIONS, q))
            except schema.SchemaError as e:
                self.counters["rejected.graph/questions"] += 1
                self.log.warning("ignored a listed question: %s", e)

    def _handle(self, key: str, msg: dict[str, Any]) -> None:
        t0 = time.perf_counter()
        msg.pop("_key", None)
        self.bridge.handle(key, msg)
        self._busy_s += time.perf_counter() - t0

    def on_clock_restart(self) -> None:
        self.bridge.new_time_line()

    def _load_keyframes(self, due: tuple[str, int]) -> None:
        """The time line (TBTG) of the last stored demonstration, from the store's `graph/keyframes`."""
        try:
            reply = schema.KEYFRAMES_REPLY(call(self.session, keys.GRAPH_KEYFRAMES, {"demo_id": due[0]},
                                                timeout=KEYFRAMES_TIMEOUT_S))
        except (RemoteError, schema.SchemaError) as e:
            self.counters["keyframes_unavailable"] += 1
            self.log.info("no time line of demonstration %s (%s)", due[0], e)
            reply = None
        self.bridge.show_keyframes(reply, due)

    def on_tick(self) -> None:
        t0 = time.perf_counter()
        due = self.bridge.keyframes_due
        if due is not None:
            self._load_keyframes(due)
        self.bridge.flush()
        self._busy_s += time.perf_counter() - t0

    def teardown(self) -> None:
        if self.bridge is not None:
            self.bridge.flush(final=True)
        if self.outputs is not None:
            self.outputs.close(blueprint(self.bridge.lanes_with_data) if self.bridge else None)

    def health_details(self) -> dict[str, Any]:
        logged = dict(self.bridge.counters) if self.bridge else {}
        n = sum(logged.values())
        return {
            "outputs": self.outputs.description if self.outputs else [],
            "url": self.outputs.web.url if self.outputs and self.outputs.web else None,
            "logged": logged,
            "busy_s": round(self._busy_s, 3),
            "us_per_message": round(1e6 * self._busy_s / n, 2) if n else None,
            "robot_time": self.bridge.now if self.bridge else None,
        }

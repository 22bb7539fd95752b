"""What the viewer logs to Rerun: small `log_*()` functions of plain data, and the bridge that batches them.

Everything lands on the time line `robot_time` (seconds on the robot's clock, the messages' `t`). The
functions know nothing of Zenoh: the live service, `log_recording` (a whole recording offline) and
`log_segmentations` (offline segmentation results, e.g. from `intap segment`) all go through them.

Entity paths (the blueprint in `blueprint.py` lays them out):

    robot/force/{raw,compensated}    Scalars fx fy fz [N]      (compensated: tool weight removed)
    robot/torque/{raw,compensated}   Scalars tx ty tz [Nm]
    robot/gripper/width              Scalars 0..1
    robot/position                   Scalars x y z [m]
    lanes/<n>_<lane>                 StateChange per segmentation stage (LANES), in the skill colours;
                                     numbered because the state-timeline view orders lanes by path
    lanes/5_questions                StateChange: the segment each open question (graph/questions) is about,
                                     labelled with the question (amber: which skill, purple: merge?);
                                     cleared when it is answered or withdrawn
    lanes/8_gripper                  StateChange no object / moving / holding
    cell/tcp                         Transform3D of the tool centre (+ axes); cell/path its path by skill
    graph/nodes                      GraphNodes + GraphEdges of the task graph, status colours ("?": asked about)
    graph/table                      TextDocument (markdown) of the task graph
    events                           TextLog of teach, tool, graph, question and executor events

A segmentation that is revised (every `graph/preliminary` may move earlier boundaries) is logged as the
difference to what its lane shows already: a stale change point is overwritten at its own time with the
state the new version has there, so the lane always reads as the newest version (`LaneState`).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from shared import keys
from shared.recording import Recording
from shared.skills import COLOURS, CONTACT, DISPLAY_NAMES, SKILLS, STATUS_COLOURS

log = logging.getLogger(__name__)

TIMELINE = "robot_time"
#: wrench samples wait at most this long (robot time) for the first pose to compensate them with (s)
POSE_WAIT_S = 0.5

FORCE_RAW = "robot/force/raw"
FORCE_COMP = "robot/force/compensated"
TORQUE_RAW = "robot/torque/raw"
TORQUE_COMP = "robot/torque/compensated"
GRIPPER_WIDTH = "robot/gripper/width"
GRIPPER_STATUS = "lanes/8_gripper"  # a lane too: under the skill lanes
QUESTION_LANE = "lanes/5_questions"  # right under the final lane
POSITION = "robot/position"
CELL = "cell"
TCP = "cell/tcp"
PATH = "cell/path"
GRAPH_NODES = "graph/nodes"
GRAPH_TABLE = "graph/table"
EVENTS = "events"

#: lane name -> entity path, top to bottom in the state-timeline view
LANES: dict[str, str] = {
    "semantic": "lanes/1_semantic",
    "data-driven": "lanes/2_data_driven",
    "combined": "lanes/3_combined",
    "preliminary": "lanes/4_preliminary",
    "final": "lanes/5_final",
    "truth": "lanes/6_ground_truth",
    "executing": "lanes/7_executing",
    "teaching": "lanes/0_teaching",
}
GRIPPER_STATES = {-1: "no object", 0: "moving", 1: "holding"}
GRIPPER_STATE_COLOURS = {-1: (150, 150, 150), 0: (250, 215, 50), 1: (90, 190, 90)}
TEACHING_COLOUR = (220, 40, 40)
QUESTION_COLOURS = {"label": (255, 170, 0), "merge": (170, 60, 200)}
UNLABELLED = (160, 160, 160)
#: whose colours the tool-centre path takes: the first of these lanes that has skills
PATH_COLOUR_ORDER = ("final", "preliminary", "combined", "data-driven", "semantic", "truth")
#: status -> a coloured square for the markdown table (the text view has no colours of its own)
STATUS_MARKS = {"predicting": "🟨", "preliminary": "🟩", "final": "🟦", "executing": "🟥"}
AXIS_COLOURS = ((230, 60, 60), (60, 170, 60), (60, 100, 230))
RAW_AXIS_COLOURS = ((245, 170, 170), (170, 215, 170), (170, 190, 245))

#: f(ft (n, 6) raw, quat (n, 4) [w, x, y, z] sensor orientation in the base frame, tool {mass, com})
#: -> (n, 6) the wrench without the tool's weight
Compensator = Callable[[np.ndarray, np.ndarray, Mapping[str, Any]], np.ndarray]


def tool_weight_compensation(ft: np.ndarray, quat: np.ndarray, tool: Mapping[str, Any]) -> np.ndarray:
    """The segmenter's tool-weight compensation (`services.segmenter.resample`), bias not removed."""
    from services.segmenter.resample import tool_weight_wrench

    n = len(ft)
    mass = np.full(n, float(tool["mass"]))
    com = np.tile(np.asarray(tool["com"], float), (n, 1))
    return ft - tool_weight_wrench(quat, mass, com)


def _rgb(c: Sequence[int]) -> list[int]:
    return [int(c[0]), int(c[1]), int(c[2]), 255]


def _time(t: np.ndarray | Sequence[float]) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))


# ---- static set-up --------------------------------------------------------------------------------
def log_setup(rec: rr.RecordingStream) -> None:
    """Series names and colours, lane colours (the thesis's skill colours), the cell's axes: all static."""
    for path, names, colours in (
        (FORCE_RAW, ("fx raw", "fy raw", "fz raw"), RAW_AXIS_COLOURS),
        (FORCE_COMP, ("fx", "fy", "fz"), AXIS_COLOURS),
        (TORQUE_RAW, ("tx raw", "ty raw", "tz raw"), RAW_AXIS_COLOURS),
        (TORQUE_COMP, ("tx", "ty", "tz"), AXIS_COLOURS),
        (POSITION, ("x", "y", "z"), AXIS_COLOURS),
    ):
        rec.log(path, rr.SeriesLines(names=list(names), colors=[_rgb(c) for c in colours]), static=True)
    rec.log(GRIPPER_WIDTH, rr.SeriesLines(names=["width"], colors=[_rgb((90, 90, 90))]), static=True)
    rec.log(GRIPPER_STATUS, rr.StateConfiguration(
        values=[str(k) for k in GRIPPER_STATES], labels=list(GRIPPER_STATES.values()),
        colors=[_rgb(GRIPPER_STATE_COLOURS[k]) for k in GRIPPER_STATES]), static=True)
    states = (*SKILLS, CONTACT)  # the semantic segmentation's general contact class too
    skill_config = rr.StateConfiguration(values=list(states), labels=[DISPLAY_NAMES[s] for s in states],
                                         colors=[_rgb(COLOURS[s]) for s in states])
    for lane, path in LANES.items():
        if lane == "teaching":
            rec.log(path, rr.StateConfiguration(values=["recording"], labels=["recording"],
                                                colors=[_rgb(TEACHING_COLOUR)]), static=True)
        else:
            rec.log(path, skill_config, static=True)
    rec.log(CELL, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(f"{CELL}/base", rr.TransformAxes3D(0.1, show_frame=False), static=True)
    rec.log(TCP, rr.TransformAxes3D(0.05, show_frame=False), static=True)


def log_layout(rec: rr.RecordingStream, layout: Mapping[str, Any]) -> None:
    """The simulated cell's objects and fixtures (a recording's `meta["layout"]`: name -> [x, y, z])."""
    for kind, colour in (("objects", (255, 140, 0)), ("fixtures", (120, 120, 200))):
        items = layout.get(kind) or {}
        if not isinstance(items, Mapping) or not items:
            continue
        points = [list(map(float, p)) for p in items.values()]
        rec.log(f"{CELL}/{kind}", rr.Points3D(points, labels=list(items), colors=[_rgb(colour)], radii=0.015),
                static=True)


# ---- robot streams ----------------------------------------------------------------------------------
def log_wrench(rec: rr.RecordingStream, t: np.ndarray, ft: np.ndarray, *, compensated: bool = False) -> None:
    """Force and torque samples (n, 6) at times t (n,), raw or tool-compensated."""
    force, torque = (FORCE_COMP, TORQUE_COMP) if compensated else (FORCE_RAW, TORQUE_RAW)
    rec.send_columns(force, indexes=[_time(t)], columns=rr.Scalars.columns(scalars=ft[:, :3]))
    rec.send_columns(torque, indexes=[_time(t)], columns=rr.Scalars.columns(scalars=ft[:, 3:]))


def log_gripper(rec: rr.RecordingStream, t: np.ndarray, grip: np.ndarray,
                last_status: int | None = None) -> int:
    """Gripper width and status (n, 2); the status lane gets only its changes. Returns the last status."""
    rec.send_columns(GRIPPER_WIDTH, indexes=[_time(t)], columns=rr.Scalars.columns(scalars=grip[:, 0]))
    status = grip[:, 1].astype(int)
    prev = np.concatenate([[last_status if last_status is not None else 2], status[:-1]])
    changed = np.flatnonzero(status != prev)
    if len(changed):
        rec.send_columns(GRIPPER_STATUS, indexes=[_time(t[changed])],
                         columns=rr.StateChange.columns(state=[str(s) for s in status[changed]]))
    return int(status[-1])


def log_pose(rec: rr.RecordingStream, t: np.ndarray, pose: np.ndarray) -> None:
    """Tool-centre poses (n, 7) [x, y, z, qw, qx, qy, qz]: the position plot and the moving tool frame."""
    rec.send_columns(POSITION, indexes=[_time(t)], columns=rr.Scalars.columns(scalars=pose[:, :3]))
    xyzw = pose[:, [4, 5, 6, 3]]
    rec.send_columns(TCP, indexes=[_time(t)],
                     columns=rr.Transform3D.columns(translation=pose[:, :3], quaternion=xyzw))


def labels_at(skills: Sequence[Mapping[str, Any]], t: np.ndarray) -> list[str]:
    """The label of the skill covering each time (t_start <= t < t_end), "" where none does."""
    out = [""] * len(t)
    for s in sorted(_spans(skills), key=lambda s: s[0]):
        a, b = np.searchsorted(t, [s[0], s[1]], side="left")
        out[a:b] = [s[2]] * (b - a)
    return out


def log_path(rec: rr.RecordingStream, t_now: float, t: np.ndarray, pos: np.ndarray,
             skills: Sequence[Mapping[str, Any]]) -> None:
    """The tool-centre path so far (positions at times t) as one line strip per skill, in its colour."""
    if len(t) < 2:
        return
    labels = labels_at(skills, t)
    cuts = [0, *(i for i in range(1, len(t)) if labels[i] != labels[i - 1]), len(t)]
    strips, colours, names = [], [], []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        strips.append(pos[a:min(b + 1, len(t))])
        colours.append(_rgb(COLOURS.get(labels[a], UNLABELLED)))
        names.append(DISPLAY_NAMES.get(labels[a], ""))
    rec.set_time(TIMELINE, duration=t_now)
    rec.log(PATH, rr.LineStrips3D(strips, colors=colours, labels=names, show_labels=False,
                                  radii=rr.Radius.ui_points(2.0)))


# ---- segmentations -------------------------------------------------------------------------------------
def _spans(skills: Iterable[Mapping[str, Any]]) -> list[tuple[float, float, str]]:
    """(start, end, label) of skills given as contract `Skill`s or as `{label, start, end}` rows."""
    out = []
    for s in skills:
        try:
            start = float(s["t_start"] if "t_start" in s else s["start"])
            end = float(s["t_end"] if "t_end" in s else s["end"])
            label = str(s["label"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"a skill needs label and t_start/t_end (or start/end): {dict(s)!r} ({e})"
                             ) from None
        if end > start:
            out.append((start, end, label))
    return out


def lane_points(skills: Sequence[Mapping[str, Any]]) -> dict[float, str]:
    """The state changes a segmentation makes on its lane: the label at each start, "" (a gap) at each end
    not followed at once by another skill."""
    points: dict[float, str] = {}
    for start, end, label in sorted(_spans(skills)):
        points.setdefault(end, "")
        points[start] = label
    return points


@dataclass
class LaneState:
    """What one lane shows already: change point time -> state, per demonstration."""

    points: dict[str, dict[float, str]] = field(default_factory=dict)


def log_lane(rec: rr.RecordingStream, lane: str, skills: Sequence[Mapping[str, Any]],
             state: LaneState | None = None, demo_id: str = "") -> int:
    """Show `skills` on the lane (a name in LANES); with `state`, as the difference to its previous version.

    Returns the number of state changes logged.
    """
    return _log_states(rec, LANES[lane], skills, (state or LaneState()).points.setdefault(demo_id, {}))


def _log_states(rec: rr.RecordingStream, path: str, skills: Sequence[Mapping[str, Any]],
                shown: dict[float, str]) -> int:
    """Log the state changes that make the lane at `path`, which shows `shown` (updated), show `skills`."""
    new = lane_points(skills)
    times = np.array(sorted(set(new) | set(shown)), float)
    now = dict(zip(times.tolist(), labels_at(skills, times), strict=True))
    changes = {t: s for t, s in now.items() if shown.get(t) != s}
    if changes:
        ts = sorted(changes)
        rec.send_columns(path, indexes=[_time(ts)],
                         columns=rr.StateChange.columns(state=[changes[t] for t in ts]))
        shown.update(changes)
    return len(changes)


def log_segmentations(rec: rr.RecordingStream,
                      segmentations: Mapping[str, Sequence[Mapping[str, Any]]]) -> None:
    """Offline results, e.g. `{"semantic": [...], "data-driven": [...], "combined": [...]}`, one lane each.

    Skills are `{label, start, end}` (as `intap segment --json` prints) or contract `Skill`s; any lane of
    LANES may be given (e.g. "truth").
    """
    _check_lanes(segmentations)
    for lane, skills in segmentations.items():
        log_lane(rec, lane, skills)


def _check_lanes(segmentations: Mapping[str, Any]) -> None:
    unknown = set(segmentations) - set(LANES)
    if unknown:
        raise ValueError(f"unknown lane(s) {', '.join(sorted(unknown))}; "
                         f"expected some of: {', '.join(LANES)}")


# ---- questions (active learning) -----------------------------------------------------------------------
def question_text(q: Mapping[str, Any]) -> str:
    """A question in a few words: "? Slide 52 % or Contour 45 %" (a label question), or its own text."""
    if q["kind"] == "label":
        scores = q.get("scores") or {}
        return "? " + " or ".join(f"{DISPLAY_NAMES.get(o, o)} {100 * scores[o]:.0f} %" if o in scores
                                  else DISPLAY_NAMES.get(o, o) for o in q["options"])
    return "? " + (q.get("text") or "merge or keep?")


def log_questions(rec: rr.RecordingStream, questions: Mapping[str, Mapping[str, Any]],
                  state: LaneState) -> int:
    """Mark on the question lane the segment of each open question (id -> question with `t_start`, `t_end`),
    labelled with the question in its kind's colour; the marks of questions no longer given are cleared.
    Returns the number of state changes logged."""
    ids = list(questions)
    rec.log(QUESTION_LANE, rr.StateConfiguration(
        values=ids, labels=[question_text(questions[i]) for i in ids],
        colors=[_rgb(QUESTION_COLOURS[questions[i]["kind"]]) for i in ids]), static=True)
    spans = [{"label": i, "t_start": q["t_start"], "t_end": q["t_end"]} for i, q in questions.items()]
    return _log_states(rec, QUESTION_LANE, spans, state.points.setdefault("", {}))


# ---- the task graph -----------------------------------------------------------------------------------
GRAPH_COLUMNS = 6


def graph_markdown(skills: Sequence[Mapping[str, Any]], executing: int | None = None, title: str = "",
                   asked: Mapping[str, str] | None = None) -> str:
    """The task graph as a markdown table: index, status colour, skill (with the question about it, `asked`:
    skill id -> question), times."""
    asked = asked or {}
    lines = [f"### {title}" if title else "### Task graph", ""]
    if not skills:
        return "\n".join([*lines, "_no skills yet_"])
    lines += ["| # | | skill | status | start [s] | end [s] |", "|---|---|---|---|---|---|"]
    for i, s in enumerate(skills):
        status = "executing" if executing is not None and int(s.get("index", i)) == executing else s["status"]
        question = f" ❓ {asked[s['id']].lstrip('? ')}" if s.get("id") in asked else ""
        lines.append(f"| {s.get('index', i)} | {STATUS_MARKS.get(status, '')} | "
                     f"{DISPLAY_NAMES.get(s['label'], s['label'])}{question} | {status} | "
                     f"{float(s['t_start']):.2f} | {float(s['t_end']):.2f} |")
    return "\n".join(lines)


def log_graph(rec: rr.RecordingStream, t: float, skills: Sequence[Mapping[str, Any]],
              executing: int | None = None, title: str = "", asked: Mapping[str, str] | None = None) -> None:
    """The task graph at time t: a chain of nodes in status colours (red: being executed; "?" after the name:
    asked about, `asked`: skill id -> question) and a table."""
    asked = asked or {}
    rec.set_time(TIMELINE, duration=t)
    rec.log(GRAPH_TABLE, rr.TextDocument(graph_markdown(skills, executing, title, asked),
                                         media_type="text/markdown"))
    if not skills:
        rec.log(GRAPH_NODES, rr.Clear(recursive=False))
        return
    ids, positions, colours, labels = [], [], [], []
    for i, s in enumerate(skills):
        index = int(s.get("index", i))
        status = "executing" if executing is not None and index == executing else s["status"]
        row, col = divmod(i, GRAPH_COLUMNS)
        ids.append(str(index))
        positions.append([col * 160.0 if row % 2 == 0 else (GRAPH_COLUMNS - 1 - col) * 160.0, row * 90.0])
        colours.append(_rgb(STATUS_COLOURS.get(status, UNLABELLED)))
        labels.append(f"{index} {DISPLAY_NAMES.get(s['label'], s['label'])}" + (" ?" if s.get("id") in asked else ""))
    rec.log(GRAPH_NODES, rr.GraphNodes(node_ids=ids, positions=positions, colors=colours, labels=labels,
                                       show_labels=True, radii=22.0),
            rr.GraphEdges(edges=list(zip(ids[:-1], ids[1:], strict=True)), graph_type="directed"))


def log_event(rec: rr.RecordingStream, t: float, text: str, level: str = "INFO") -> None:
    rec.set_time(TIMELINE, duration=t)
    rec.log(EVENTS, rr.TextLog(text, level=level))


# ---- the bridge: contract messages in, batched logging out ---------------------------------------------
class ViewerBridge:
    """Turns contract messages (key, payload map) into Rerun logging, batching the 500 Hz streams.

    `handle()` only buffers robot samples; `flush()` (every ~50 ms, and by itself when a buffer gets
    long) logs them with `send_columns`. Everything else is logged when it arrives. Single-threaded.
    """

    def __init__(self, rec: rr.RecordingStream, *, compensate: Compensator | None = None,
                 path_period: float = 0.5, path_rate: float = 50.0, max_rows: int = 5000,
                 path_points: int = 60_000) -> None:
        self.rec = rec
        self.compensate = compensate
        self.path_period = path_period  # s of robot time between re-logging the coloured path
        self.path_dt = 1.0 / path_rate  # path points are kept at most this often
        self.max_rows = max_rows
        self.counters: dict[str, int] = {}
        self.now = 0.0  # latest robot time seen
        self.tool: dict[str, Any] | None = None
        self._ft_t: list[float] = []
        self._ft: list[list[float]] = []
        self._pose_t: list[float] = []
        self._pose: list[list[float]] = []
        self._grip_t: list[float] = []
        self._grip: list[list[float]] = []
        self._last_quat: list[float] | None = None
        self._last_status: int | None = None
        self._path_t: deque[float] = deque(maxlen=path_points)
        self._path_p: deque[list[float]] = deque(maxlen=path_points)
        self._path_logged_at = -np.inf
        self._path_sources: dict[str, list[dict[str, Any]]] = {}  # lane -> its latest skills
        self._lanes: dict[str, LaneState] = {lane: LaneState() for lane in LANES}
        self._graph: list[dict[str, Any]] = []
        self._truth: list[dict[str, Any]] = []
        self._graph_title = ""
        self._executing: int | None = None
        self._exec_state: str | None = None
        self._recording = False
        self._demo_id = ""
        self._questions: dict[str, dict[str, Any]] = {}  # the open questions by id
        self._question_lane = LaneState()
        self._stored_spans: dict[str, tuple[float, float]] = {}  # stored skill id -> (t_start, t_end)
        self._handlers: dict[str, Callable[[dict[str, Any]], None]] = {
            keys.ROBOT_FT: self._on_ft,
            keys.ROBOT_POSE: self._on_pose,
            keys.ROBOT_GRIPPER: self._on_gripper,
            keys.ROBOT_TOOL: self._on_tool,
            keys.GRAPH_PRELIMINARY: self._on_preliminary,
            keys.GRAPH_FINAL: self._on_final,
            keys.GRAPH_CURRENT: self._on_current,
            keys.SIM_TRUTH: self._on_truth,
            keys.TEACH_STATE: self._on_teach_state,
            keys.EXECUTOR_STATUS: self._on_executor_status,
            keys.GRAPH_QUESTIONS: self._on_question,
        }
        log_setup(rec)

    @property
    def keys(self) -> tuple[str, ...]:
        """The contract keys this bridge logs."""
        return tuple(self._handlers)

    def handle(self, key: str, msg: Mapping[str, Any]) -> None:
        """Log (or buffer) one validated message received on `key`."""
        handler = self._handlers.get(key)
        if handler is None:
            raise ValueError(f"the viewer does not log key {key!r}")
        self.counters[key] = self.counters.get(key, 0) + 1
        handler(msg)  # type: ignore[arg-type]

    # robot streams: buffered
    def _on_ft(self, m: dict[str, Any]) -> None:
        self._ft_t.append(m["t"])
        self._ft.append([*m["f"], *m["tau"]])
        self.now = max(self.now, m["t"])
        if len(self._ft_t) >= self.max_rows:
            self.flush()

    def _on_pose(self, m: dict[str, Any]) -> None:
        t = m["t"]
        self._pose_t.append(t)
        self._pose.append([*m["p"], *m["q"]])
        if not self._path_t or t - self._path_t[-1] >= self.path_dt:
            self._path_t.append(t)
            self._path_p.append(m["p"])
        self.now = max(self.now, t)
        if len(self._pose_t) >= self.max_rows or self._path_due():
            self.flush()

    def _on_gripper(self, m: dict[str, Any]) -> None:
        self._grip_t.append(m["t"])
        self._grip.append([m["width"], m["status"]])
        self.now = max(self.now, m["t"])
        if len(self._grip_t) >= self.max_rows:
            self.flush()

    def new_time_line(self) -> None:
        """The robot's clock restarted: what is buffered goes out first; the path and `now` start afresh."""
        self.flush()
        self.now = 0.0
        self._path_t.clear()
        self._path_p.clear()
        self._path_logged_at = -np.inf

    def _on_tool(self, m: dict[str, Any]) -> None:
        self.flush()  # samples before the announcement are compensated with the tool before it
        self.tool = dict(m)
        log_event(self.rec, float(m.get("t", self.now)),
                  f"tool {m['name']}: {float(m['mass']):.3f} kg, centre of mass {list(m['com'])} m")

    def flush(self, final: bool = False) -> None:
        """Log the buffered robot samples; re-log the coloured path if it is due. Zenoh keeps no order across
        keys: wrench samples that came before any pose stay buffered (at most `POSE_WAIT_S` of them, and not
        in the `final` flush) until one comes, so that they are compensated too."""
        if self._grip_t:
            self._last_status = log_gripper(self.rec, np.asarray(self._grip_t), np.asarray(self._grip, float),
                                            self._last_status)
            self._grip_t.clear()
            self._grip.clear()
        wait_for_pose = (not final and self.compensate is not None and self.tool is not None
                         and self._last_quat is None and not self._pose_t and bool(self._ft_t)
                         and self._ft_t[-1] - self._ft_t[0] < POSE_WAIT_S)
        if wait_for_pose:
            return
        if self._pose_t:
            pose_t, pose = np.asarray(self._pose_t), np.asarray(self._pose, float)
            log_pose(self.rec, pose_t, pose)
        else:
            pose_t, pose = np.empty(0), np.empty((0, 7))
        if self._ft_t:
            ft_t, ft = np.asarray(self._ft_t), np.asarray(self._ft, float)
            log_wrench(self.rec, ft_t, ft)
            self._log_compensated(ft_t, ft, pose_t, pose)
        if len(pose):
            self._last_quat = pose[-1, 3:].tolist()
        for buf in (self._ft_t, self._ft, self._pose_t, self._pose):
            buf.clear()
        if self._path_due():
            self._log_path()

    def _path_due(self) -> bool:
        """Re-log the whole path every `path_period`, less often as it grows (bounded total cost)."""
        if not self._path_t:
            return False
        t = self._path_t[-1]
        return t - self._path_logged_at >= max(self.path_period, 0.05 * (t - self._path_t[0]))

    def _log_compensated(self, ft_t: np.ndarray, ft: np.ndarray, pose_t: np.ndarray,
                         pose: np.ndarray) -> None:
        if self.compensate is None or self.tool is None:
            return
        # the sensor orientation of each wrench sample: the latest pose at or before it
        j = np.searchsorted(pose_t, ft_t, side="right") - 1
        if self._last_quat is None:  # before the first pose: the first one (`flush` waited for it)
            if not len(pose_t):
                return
            j = np.maximum(j, 0)
        quat = np.vstack([pose[:, 3:], [self._last_quat or [1.0, 0.0, 0.0, 0.0]]])[j]  # j == -1: the last one
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        log_wrench(self.rec, ft_t, self.compensate(ft, quat, self.tool), compensated=True)

    def _log_path(self) -> None:
        t = np.fromiter(self._path_t, float, len(self._path_t))
        lane = next((lane for lane in PATH_COLOUR_ORDER if self._path_sources.get(lane)), None)
        log_path(self.rec, float(t[-1]), t, np.asarray(self._path_p, float),
                 self._path_sources[lane] if lane else [])
        self._path_logged_at = float(t[-1])

    # segmentation and graph
    def show_segmentation(self, lane: str, skills: Sequence[Mapping[str, Any]], demo_id: str = "") -> None:
        """A (new version of a) segmentation on its lane; the path takes the colours of the best one."""
        log_lane(self.rec, lane, skills, self._lanes[lane], demo_id)
        if lane in PATH_COLOUR_ORDER:
            self._path_sources[lane] = [dict(s) for s in skills]
            self.flush()
            if self._path_t:
                self._log_path()

    def _on_preliminary(self, m: dict[str, Any]) -> None:
        self.show_segmentation("preliminary", m["skills"], m["demo_id"])
        self._show_graph(m["skills"], f"Demonstration {m['demo_id']} (preliminary, rev {m['rev']})")

    def _on_final(self, m: dict[str, Any]) -> None:
        self.show_segmentation("final", m["skills"], m["demo_id"])
        self._show_graph(m["skills"], f"Demonstration {m['demo_id']} (final)")
        log_event(self.rec, self.now, f"final graph of {m['demo_id']}: {len(m['skills'])} skills")
        for w in m.get("warnings", []):  # what was cut, bridged or rejected on the way: the person sees it here too
            log_event(self.rec, self.now, f"{m['demo_id']}: {w}", "WARN")

    def _on_current(self, m: dict[str, Any]) -> None:
        self._stored_spans = {s["id"]: (float(s["t_start"]), float(s["t_end"])) for s in m["skills"]}
        self._show_graph(m["skills"], f"Stored task graph (rev {m['rev']})")

    def _show_graph(self, skills: list[dict[str, Any]], title: str) -> None:
        self._graph, self._graph_title = list(skills), title
        log_graph(self.rec, self._graph_time(), self._graph, self._executing, title, self._asked())

    def _graph_time(self) -> float:
        """Where graph changes land on the time line: now, or (nothing streamed yet) the end of the graph."""
        return self.now or max((float(s["t_end"]) for s in self._graph), default=0.0)

    def _asked(self) -> dict[str, str]:
        return {q["skill_id"]: question_text(q) for q in self._questions.values()}

    def _on_question(self, m: dict[str, Any]) -> None:
        """A question's new state: its segment is marked on the question lane while it is open."""
        qid, was = m["id"], self._questions.get(m["id"])
        asked = self._asked()
        if m["state"] == "open":
            self._questions[qid] = dict(m)
        elif was is None:
            return  # closed before this viewer saw it open: nothing to clear
        else:
            del self._questions[qid]
        what = f"skill {m['skill_index']} ({DISPLAY_NAMES.get(m.get('label', ''), m.get('label', '?'))})"
        if was is None:
            log_event(self.rec, self._graph_time(), f"question about {what}: {question_text(m)}", "WARN")
        elif m["state"] != "open":
            choice = m.get("choice")
            said = f"answered {DISPLAY_NAMES.get(choice, choice)}" if choice else m["state"]
            log_event(self.rec, self._graph_time(), f"question about {what} {said}")
        marks = {}
        for i, q in self._questions.items():
            span = (q["t_start"], q["t_end"]) if "t_start" in q and "t_end" in q else \
                self._stored_spans.get(q["skill_id"])
            if span is not None:
                marks[i] = {**q, "t_start": span[0], "t_end": span[1]}
        log_questions(self.rec, marks, self._question_lane)
        if self._graph and self._asked() != asked:  # the graph's "?" marks changed
            log_graph(self.rec, self._graph_time(), self._graph, self._executing, self._graph_title, self._asked())

    def _on_truth(self, m: dict[str, Any]) -> None:
        self._truth.append(dict(m))
        self.show_segmentation("truth", self._truth)

    def _on_teach_state(self, m: dict[str, Any]) -> None:
        if m["recording"] == self._recording and m["demo_id"] == self._demo_id:
            return
        t = float(m["t"])
        self.flush()
        if m["recording"] and not self._recording:
            self._path_t.clear()
            self._path_p.clear()
            self._path_sources.clear()
            self._path_logged_at = -np.inf
        self._recording, self._demo_id = bool(m["recording"]), str(m["demo_id"])
        self.rec.send_columns(LANES["teaching"], indexes=[_time([t])],
                              columns=rr.StateChange.columns(state=["recording" if m["recording"] else ""]))
        log_event(self.rec, t, f"{'recording' if m['recording'] else 'stopped'} demonstration {m['demo_id']}")

    def _on_executor_status(self, m: dict[str, Any]) -> None:
        t, state = float(m["t"]), m["state"]
        running = state == "running" and m.get("skill_index", -1) >= 0
        executing = int(m["skill_index"]) if running else None
        label = str(m.get("label", "")) if running else ""
        if executing != self._executing or state != self._exec_state:
            self.rec.send_columns(LANES["executing"], indexes=[_time([t])],
                                  columns=rr.StateChange.columns(state=[label]))
            what = f"executing skill {executing} ({DISPLAY_NAMES.get(label, label)})" if running else state
            log_event(self.rec, t, f"executor: {what}" + (f" — {m['message']}" if m.get("message") else ""),
                      "ERROR" if state == "error" else "INFO")
            self._executing, self._exec_state = executing, state
            if self._graph:
                log_graph(self.rec, max(t, self.now), self._graph, executing, self._graph_title, self._asked())


def log_recording(rec: rr.RecordingStream, recording: Recording, *, compensate: Compensator | None = None,
                  segmentations: Mapping[str, Sequence[Mapping[str, Any]]] | None = None) -> ViewerBridge:
    """Log a whole recording offline: its messages through the live bridge, then optional offline lanes.

    The recording's ground truth (`sim/truth`) lands on the truth lane; graph messages among its extra
    streams are logged as they would be live; a simulated cell's layout (`meta["layout"]`) is drawn.
    """
    _check_lanes(segmentations or {})
    bridge = ViewerBridge(rec, compensate=compensate)
    if isinstance(recording.meta.get("layout"), Mapping):
        log_layout(rec, recording.meta["layout"])
    for key, _t, msg in recording.messages():
        if key in bridge.keys:
            bridge.handle(key, msg)
    bridge.flush(final=True)
    for lane, skills in (segmentations or {}).items():
        bridge.show_segmentation(lane, skills)
    return bridge

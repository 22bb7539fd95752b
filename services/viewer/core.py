"""What the viewer logs to Rerun: small `log_*()` functions of plain data, and the bridge that batches them.

Everything lands on the time line `robot_time` (seconds on the robot's clock, the messages' `t`). The
functions know nothing of Zenoh: the live service, `log_recording` (a whole recording offline) and
`log_segmentations` (offline segmentation results, e.g. from `intap segment`) all go through them.

Entity paths (the blueprint in `blueprint.py` lays them out):

    robot/force                      Scalars fx fy fz [N] with the tool weight removed, then raw fx fy fz
    robot/torque                     Scalars tx ty tz [Nm] likewise (NaN where no tool is known yet)
    robot/gripper/width              Scalars 0..1, logged when it changes
    robot/position                   Scalars x y z [m]
    lanes/<lane>                     StateChange, one lane per stage (LANES), in the skill colours:
      truth                            what the simulated person did (sim/truth)
      live_guess                       the segmenter's guess for the current activity, when it made it
                                       (the newest skill of each graph/preliminary, at its t_data)
      settled                          the final graph (graph/final), then the stored one (graph/current),
                                       numbered from 1 as the person reads them
      questions                        the segment each question (graph/questions) is about, labelled with
                                       the question and, once answered, the answer
      keyframes                        the time-line view (TBTG) of the last stored demonstration: from
                                       each keyframe to the next, "K3 path turns" (graph/keyframes)
      executed                         the stored skill the executor runs (executor/status)
      semantic, data_driven, combined  offline segmentations (`log_segmentations`)
    cell/tcp                         Transform3D of the tool centre (+ axes); cell/path its path by skill
    cell/keyframes                   Points3D: the keyframes of the time-line view on the path, "K1".."Kn"
    graph/nodes                      GraphNodes + GraphEdges of the task graph, status colours ("?": asked about)
    graph/table                      TextDocument (markdown) of the task graph
    stages                           TextDocument (markdown): every stage as one line of skill names
    events                           TextLog of teach, tool, graph, question and executor events

What a browser has to load is kept small (the web viewer takes a while for each chunk, whatever its size):
the 500 Hz robot streams are logged at display rates (`DISPLAY_RATES`) in batches of `send_period` seconds
of robot time, raw and compensated wrench in one chunk, so an .rrd holds few, large chunks; the graph is
re-logged only when it changes; styles are static.

A segmentation that is revised (a new stored graph) is logged as the difference to what its lane shows
already: a stale change point is overwritten at its own time with the state the new version has there, so
the lane always reads as the newest version (`LaneState`).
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

FORCE = "robot/force"
TORQUE = "robot/torque"
GRIPPER_WIDTH = "robot/gripper/width"
POSITION = "robot/position"
CELL = "cell"
TCP = "cell/tcp"
PATH = "cell/path"
KEYFRAMES = "cell/keyframes"
GRAPH_NODES = "graph/nodes"
GRAPH_TABLE = "graph/table"
STAGES = "stages"
EVENTS = "events"

#: samples per second of robot time that are logged for display, per stream (the sensor sends 500 Hz; a
#: plot a person reads shows no more at the default zoom, and a browser loads 5-10x less)
DISPLAY_RATES = {"ft": 100.0, "pose": 50.0, "gripper": 20.0}


@dataclass(frozen=True)
class Lane:
    """One row of the skill lanes: its entity path and the title its view carries."""

    path: str
    title: str
    numbered: bool = False  # states are stored skills, shown as "3 Press" (numbered from 1)


#: lane name -> Lane, in the order the blueprint stacks them (only lanes that hold data are shown)
LANES: dict[str, Lane] = {
    "truth": Lane("lanes/truth", "What the person did (simulation truth)"),
    "live": Lane("lanes/live_guess", "Live guess: what the segmenter thought while recording"),
    "settled": Lane("lanes/settled", "Settled skills: the final graph, as stored", numbered=True),
    "questions": Lane("lanes/questions", "Questions the store asked"),
    "keyframes": Lane("lanes/keyframes", "Time line (TBTG): from keyframe to keyframe"),
    "executed": Lane("lanes/executed", "Executed: the skill the robot ran", numbered=True),
    "semantic": Lane("lanes/semantic", "Semantic segmentation (offline)"),
    "data-driven": Lane("lanes/data_driven", "Data-driven segmentation (offline)"),
    "combined": Lane("lanes/combined", "Combined segmentation (offline)"),
}
QUESTION_LANE = LANES["questions"].path
#: lanes whose states are plain skill labels (one static style for all of them); the first two get it at
#: set-up, the offline ones when they are first logged
LABEL_LANES = ("truth", "live", "semantic", "data-driven", "combined")
QUESTION_COLOURS = {"label": (255, 170, 0), "merge": (170, 60, 200)}
UNLABELLED = (160, 160, 160)
#: whose colours the tool-centre path takes: the first of these that has skills
PATH_COLOUR_ORDER = ("settled", "preliminary", "combined", "data-driven", "semantic", "truth")
#: status -> a coloured square for the markdown table (the text view has no colours of its own)
STATUS_MARKS = {"predicting": "🟨", "preliminary": "🟩", "final": "🟦", "executing": "🟥"}
AXIS_COLOURS = ((230, 60, 60), (60, 170, 60), (60, 100, 230))
RAW_AXIS_COLOURS = ((245, 170, 170), (170, 215, 170), (170, 190, 245))

#: f(ft (n, 6) raw, quat (n, 4) [w, x, y, z] sensor orientation in the base frame, tool {mass, com})
#: -> (n, 6) the wrench without the tool's weight
Compensator = Callable[[np.ndarray, np.ndarray, Mapping[str, Any]], np.ndarray]


def tool_weight_compensation(ft: np.ndarray, quat: np.ndarray, tool: Mapping[str, Any]) -> np.ndarray:
    """The segmenter's tool-weight compensation (`services.segmenter.resample`), bias not removed."""
    from shared.physics import tool_weight_wrench

    n = len(ft)
    mass = np.full(n, float(tool["mass"]))
    com = np.tile(np.asarray(tool["com"], float), (n, 1))
    return ft - tool_weight_wrench(quat, mass, com)


def _rgb(c: Sequence[int]) -> list[int]:
    return [int(c[0]), int(c[1]), int(c[2]), 255]


def _time(t: np.ndarray | Sequence[float]) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))


def skill_name(label: str) -> str:
    return DISPLAY_NAMES.get(label, label)


def numbered(index: int, label: str) -> str:
    """A stored skill as a person reads it: "3 Press" for the wire's index 2 (skills count from 1)."""
    return f"{int(index) + 1} {skill_name(label)}"


# ---- static set-up --------------------------------------------------------------------------------
def log_setup(rec: rr.RecordingStream) -> None:
    """Series names and colours, lane styles (the thesis's skill colours), the cell's axes: all static."""
    for path, names, colours in (
        (FORCE, ("fx", "fy", "fz", "fx raw", "fy raw", "fz raw"), AXIS_COLOURS + RAW_AXIS_COLOURS),
        (TORQUE, ("tx", "ty", "tz", "tx raw", "ty raw", "tz raw"), AXIS_COLOURS + RAW_AXIS_COLOURS),
        (POSITION, ("x", "y", "z"), AXIS_COLOURS),
    ):
        rec.log(path, rr.SeriesLines(names=list(names), colors=[_rgb(c) for c in colours]), static=True)
    rec.log(GRIPPER_WIDTH, rr.SeriesLines(names=["width"], colors=[_rgb((90, 90, 90))]), static=True)
    for lane in LABEL_LANES[:2]:
        log_skill_style(rec, LANES[lane].path)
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
def decimate(t: np.ndarray, rate: float, next_t: float = -np.inf) -> tuple[np.ndarray, float]:
    """The indices of the samples at times t (ascending) to log at `rate` per second: the first one at or
    after `next_t`, then each one at least 1/rate after the previous kept one. Returns (indices, the
    `next_t` for the following batch)."""
    if not len(t):
        return np.empty(0, int), next_t
    dt = 1.0 / rate
    keep = []
    for i, ti in enumerate(t.tolist()):
        if ti >= next_t:
            keep.append(i)
            next_t = ti + dt - 1e-9
    return np.asarray(keep, int), next_t


def log_wrench(rec: rr.RecordingStream, t: np.ndarray, ft: np.ndarray, comp: np.ndarray | None = None) -> None:
    """Force and torque samples (n, 6) at times t (n,), raw, with the tool-compensated ones `comp` (n, 6) in
    front of them (NaN: not known)."""
    comp = np.full_like(ft, np.nan) if comp is None else comp
    for path, axes in ((FORCE, slice(0, 3)), (TORQUE, slice(3, 6))):
        values = np.hstack([comp[:, axes], ft[:, axes]])
        rec.send_columns(path, indexes=[_time(t)], columns=rr.Scalars.columns(scalars=values))


def changes(values: np.ndarray, last: float | None = None, tol: float = 1e-3) -> np.ndarray:
    """The indices where `values` differ by more than `tol` from the previous one (`last` before the first),
    and the last index (where the plot's line is to end)."""
    prev = np.concatenate([[np.nan if last is None else last], values[:-1]])
    keep = ~(np.abs(values - prev) <= tol)
    keep[-1] = True
    return np.flatnonzero(keep)


def log_gripper(rec: rr.RecordingStream, t: np.ndarray, grip: np.ndarray) -> None:
    """Gripper widths (n, 2) [width, status] at times t: the width plot."""
    rec.send_columns(GRIPPER_WIDTH, indexes=[_time(t)], columns=rr.Scalars.columns(scalars=grip[:, 0]))


def log_pose(rec: rr.RecordingStream, t: np.ndarray, pose: np.ndarray) -> None:
    """Tool-centre poses (n, 7) [x, y, z, qw, qx, qy, qz]: the position plot and the moving tool frame."""
    rec.send_columns(POSITION, indexes=[_time(t)], columns=rr.Scalars.columns(scalars=pose[:, :3]))
    xyzw = pose[:, [4, 5, 6, 3]]
    rec.send_columns(TCP, indexes=[_time(t)],
                     columns=rr.Transform3D.columns(translation=pose[:, :3], quaternion=xyzw))


def labels_at(skills: Sequence[Mapping[str, Any]], t: np.ndarray, state: Callable[[Mapping[str, Any]], str]
              | None = None) -> list[str]:
    """The state (default: the label) of the skill covering each time (t_start <= t < t_end), "" where none
    does."""
    out = [""] * len(t)
    for s in sorted(_spans(skills, state), key=lambda s: s[0]):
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
def _label(s: Mapping[str, Any]) -> str:
    return str(s["label"])


def _numbered_state(s: Mapping[str, Any]) -> str:
    """The state value of a stored skill on a numbered lane: "<index>:<label>" (wire index, 0-based)."""
    return f"{int(s['index'])}:{s['label']}"


def _spans(skills: Iterable[Mapping[str, Any]], state: Callable[[Mapping[str, Any]], str] | None = None,
           ) -> list[tuple[float, float, str]]:
    """(start, end, state) of skills given as contract `Skill`s or as `{label, start, end}` rows."""
    out = []
    for i, s in enumerate(skills):
        try:
            start = float(s["t_start"] if "t_start" in s else s["start"])
            end = float(s["t_end"] if "t_end" in s else s["end"])
            value = (state or _label)({"index": i, **s})
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"a skill needs label and t_start/t_end (or start/end): {dict(s)!r} ({e})"
                             ) from None
        if end > start:
            out.append((start, end, value))
    return out


def lane_points(skills: Sequence[Mapping[str, Any]], state: Callable[[Mapping[str, Any]], str] | None = None,
                ) -> dict[float, str]:
    """The state changes a segmentation makes on its lane: the state at each start, "" (a gap) at each end
    not followed at once by another skill."""
    points: dict[float, str] = {}
    for start, end, value in sorted(_spans(skills, state)):
        points.setdefault(end, "")
        points[start] = value
    return points


@dataclass
class LaneState:
    """What one lane shows already: change point time -> state, per demonstration (or "" for one set)."""

    points: dict[str, dict[float, str]] = field(default_factory=dict)


def log_lane(rec: rr.RecordingStream, lane: str, skills: Sequence[Mapping[str, Any]],
             state: LaneState | None = None, demo_id: str = "") -> int:
    """Show `skills` on the lane (a name in LANES); with `state`, as the difference to its previous version.
    On a numbered lane the skills carry their `index` and the lane's style is logged with them.

    Returns the number of state changes logged.
    """
    spec = LANES[lane]
    if spec.numbered:
        log_numbered_style(rec, spec.path, skills)
    elif lane in LABEL_LANES[2:] and (state is None or not state.points):
        log_skill_style(rec, spec.path)
    return _log_states(rec, spec.path, skills, (state or LaneState()).points.setdefault(demo_id, {}),
                       _numbered_state if spec.numbered else None)


def log_skill_style(rec: rr.RecordingStream, path: str) -> None:
    """The static style of a lane of skill labels: each skill's display name in its colour."""
    states = (*SKILLS, CONTACT)  # the semantic segmentation's general contact class too
    rec.log(path, rr.StateConfiguration(values=list(states), labels=[skill_name(s) for s in states],
                                        colors=[_rgb(COLOURS[s]) for s in states]), static=True)


def log_numbered_style(rec: rr.RecordingStream, path: str, skills: Iterable[Mapping[str, Any]]) -> None:
    """The static style of a numbered lane: "3 Press" in Press's colour for the state "2:press"."""
    values = sorted({(int(s["index"]), str(s["label"])) for s in skills})
    rec.log(path, rr.StateConfiguration(values=[f"{i}:{label}" for i, label in values],
                                        labels=[numbered(i, label) for i, label in values],
                                        colors=[_rgb(COLOURS.get(label, UNLABELLED)) for _, label in values]),
            static=True)


def _log_states(rec: rr.RecordingStream, path: str, skills: Sequence[Mapping[str, Any]],
                shown: dict[float, str], state: Callable[[Mapping[str, Any]], str] | None = None) -> int:
    """Log the state changes that make the lane at `path`, which shows `shown` (updated), show `skills`."""
    new = lane_points(skills, state)
    times = np.array(sorted(set(new) | set(shown)), float)
    now = dict(zip(times.tolist(), labels_at(skills, times, state), strict=True))
    changes = {t: s for t, s in now.items() if shown.get(t) != s}
    if changes:
        ts = sorted(changes)
        rec.send_columns(path, indexes=[_time(ts)],
                         columns=rr.StateChange.columns(state=[changes[t] for t in ts]))
        shown.update(changes)
    return len(changes)


def log_state(rec: rr.RecordingStream, path: str, t: float, state: str) -> None:
    """One state change on a lane ("" ends the state: a gap)."""
    rec.send_columns(path, indexes=[_time([t])], columns=rr.StateChange.columns(state=[state]))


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
        return "? " + " or ".join(f"{skill_name(o)} {100 * scores[o]:.0f} %" if o in scores
                                  else skill_name(o) for o in q["options"])
    return "? " + (q.get("text") or "merge or keep?")


def question_outcome(q: Mapping[str, Any]) -> str:
    """What became of a question: "" while open, "→ Contour" / "→ merge" once answered, "withdrawn"..."""
    if q["state"] == "open":
        return ""
    choice = q.get("choice")
    return f"→ {skill_name(choice)}" if q["state"] == "answered" and choice else q["state"]


def question_label(q: Mapping[str, Any]) -> str:
    """A question on its lane: the skill it is about (numbered from 1), the question, what became of it."""
    what = f"skill {int(q['skill_index']) + 1} {skill_name(q.get('label', ''))}".rstrip()
    return " ".join(x for x in (what, question_text(q), question_outcome(q)) if x)


def log_questions(rec: rr.RecordingStream, questions: Mapping[str, Mapping[str, Any]],
                  state: LaneState) -> int:
    """Mark on the question lane the segment of each question asked (id -> question with `t_start`, `t_end`,
    open or not), labelled with the question and its outcome in its kind's colour; the marks of questions
    no longer given are cleared. Returns the number of state changes logged."""
    ids = list(questions)
    rec.log(QUESTION_LANE, rr.StateConfiguration(
        values=ids, labels=[question_label(questions[i]) for i in ids],
        colors=[_rgb(QUESTION_COLOURS.get(questions[i]["kind"], UNLABELLED)) for i in ids]), static=True)
    spans = [{"label": i, "t_start": q["t_start"], "t_end": q["t_end"]} for i, q in questions.items()]
    return _log_states(rec, QUESTION_LANE, spans, state.points.setdefault("", {}))


# ---- the task graph -----------------------------------------------------------------------------------
GRAPH_COLUMNS = 6


def graph_markdown(skills: Sequence[Mapping[str, Any]], executing: int | None = None, title: str = "",
                   asked: Mapping[str, str] | None = None) -> str:
    """The task graph as a markdown table: number (from 1), status colour, skill (with the question about it,
    `asked`: skill id -> question), times."""
    asked = asked or {}
    lines = [f"### {title}" if title else "### Task graph", ""]
    if not skills:
        return "\n".join([*lines, "_no skills yet_"])
    lines += ["| # | | skill | status | start [s] | end [s] |", "|---|---|---|---|---|---|"]
    for i, s in enumerate(skills):
        index = int(s.get("index", i))
        status = "executing" if executing is not None and index == executing else s["status"]
        question = f" ❓ {asked[s['id']].lstrip('? ')}" if s.get("id") in asked else ""
        lines.append(f"| {index + 1} | {STATUS_MARKS.get(status, '')} | "
                     f"{skill_name(s['label'])}{question} | {status} | "
                     f"{float(s['t_start']):.2f} | {float(s['t_end']):.2f} |")
    return "\n".join(lines)


def log_graph(rec: rr.RecordingStream, t: float, skills: Sequence[Mapping[str, Any]],
              executing: int | None = None, title: str = "", asked: Mapping[str, str] | None = None) -> None:
    """The task graph at time t: a chain of nodes in status colours (red: being executed; "?" after the name:
    asked about, `asked`: skill id -> question) and a table; skills are numbered from 1."""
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
        labels.append(numbered(index, s["label"]) + (" ?" if s.get("id") in asked else ""))
    rec.log(GRAPH_NODES, rr.GraphNodes(node_ids=ids, positions=positions, colors=colours, labels=labels,
                                       show_labels=True, radii=22.0),
            rr.GraphEdges(edges=list(zip(ids[:-1], ids[1:], strict=True)), graph_type="directed"))


def log_event(rec: rr.RecordingStream, t: float, text: str, level: str = "INFO") -> None:
    rec.set_time(TIMELINE, duration=t)
    rec.log(EVENTS, rr.TextLog(text, level=level))


# ---- the time-line view (TBTG, issue 24) ------------------------------------------------------------------
#: why a keyframe is one, in words, and its colour (the path's turns dark, the gripper's changes red)
KEYFRAME_WORDS = {"start": "start", "end": "end", "path": "path turns", "rotation": "tool turns",
                  "gripper": "gripper"}
KEYFRAME_COLOURS = {"start": (40, 40, 40), "end": (40, 40, 40), "path": (30, 30, 30), "rotation": (90, 60, 160),
                    "gripper": (200, 30, 30)}


def keyframe_name(i: int, why: str) -> str:
    """A keyframe as a person reads it: "K3 path turns" (numbered from 1)."""
    return f"K{i + 1} {KEYFRAME_WORDS.get(why, why)}"


def log_keyframes(rec: rr.RecordingStream, reply: Mapping[str, Any]) -> int:
    """The `graph/keyframes` reply of a demonstration: its keyframes as points on the path (from its start on
    the time line) and as the keyframes lane, one state from each keyframe to the next, the last ending at
    `t_end`. Returns the number of keyframes."""
    frames = list(reply["keyframes"])
    if not frames:
        return 0
    names = [keyframe_name(i, k["why"]) for i, k in enumerate(frames)]
    colours = [_rgb(KEYFRAME_COLOURS.get(k["why"], UNLABELLED)) for k in frames]
    rec.set_time(TIMELINE, duration=float(reply["t_start"]))
    rec.log(KEYFRAMES, rr.Points3D([k["p"] for k in frames], labels=[f"K{i + 1}" for i in range(len(frames))],
                                   colors=colours, radii=rr.Radius.ui_points(6.0), show_labels=True))
    path = LANES["keyframes"].path
    rec.log(path, rr.StateConfiguration(values=names, labels=names, colors=colours), static=True)
    times = [float(k["t"]) for k in frames]
    end = max(float(reply["t_end"]), times[-1])
    states = names[:-1] + ([names[-1]] if end > times[-1] else [])
    ts = times[:len(states)] + [end]
    rec.send_columns(path, indexes=[_time(ts)], columns=rr.StateChange.columns(state=[*states, ""]))
    return len(frames)


# ---- the stages at a glance ------------------------------------------------------------------------------
@dataclass
class Stages:
    """Every stage as one line of skill names, for the text view beside the lanes (readable at any zoom)."""

    truth: list[str] = field(default_factory=list)
    live: list[str] = field(default_factory=list)  # the live guesses, in the order they were made
    settled: list[str] = field(default_factory=list)  # "3 Press", numbered from 1
    settled_title: str = ""
    questions: dict[str, str] = field(default_factory=dict)  # id -> "skill 8 Press ? merge... → merge"
    executed: list[str] = field(default_factory=list)  # "3 Press", in the order run
    executor: str = ""  # the executor's state when not running (done, error...)

    def markdown(self) -> str:
        def line(items: Sequence[str], empty: str) -> str:
            return " › ".join(items) if items else f"_{empty}_"

        executed = line(self.executed, "nothing executed yet") + (f" ({self.executor})" if self.executor else "")
        questions = [f"- {q}" for q in self.questions.values()] or ["_none asked_"]
        parts = []
        if self.truth:
            parts += ["**What the person did** (simulation truth)", line(self.truth, ""), ""]
        parts += ["**Live guess** (while recording)", line(self.live, "no demonstration yet"), "",
                  f"**Settled skills**{f' ({self.settled_title})' if self.settled_title else ''}",
                  line(self.settled, "no final graph yet"), "",
                  "**Questions the store asked**", *questions, "",
                  "**Executed**", executed]
        return "\n".join(parts)


def log_stages(rec: rr.RecordingStream, t: float, stages: Stages) -> None:
    rec.set_time(TIMELINE, duration=t)
    rec.log(STAGES, rr.TextDocument(stages.markdown(), media_type="text/markdown"))


# ---- the bridge: contract messages in, batched logging out ---------------------------------------------
class ViewerBridge:
    """Turns contract messages (key, payload map) into Rerun logging, batching the 500 Hz streams.

    `handle()` only buffers robot samples; `flush()` (every ~50 ms) logs them with `send_columns` once
    `send_period` seconds of robot time have gathered, at the display rates. Everything else is logged when
    it arrives. `on_lanes(lanes)` is called with the lanes that hold data whenever one more does (the
    service then shows that lane). Single-threaded.
    """

    def __init__(self, rec: rr.RecordingStream, *, compensate: Compensator | None = None,
                 path_period: float = 1.0, path_rate: float = 20.0, max_rows: int = 5000,
                 path_points: int = 60_000, send_period: float = 1.0,
                 display_rates: Mapping[str, float] | None = None,
                 on_lanes: Callable[[list[str]], None] | None = None) -> None:
        self.rec = rec
        self.compensate = compensate
        self.path_period = path_period  # s of robot time between re-logging the coloured path
        self.path_dt = 1.0 / path_rate  # path points are kept at most this often
        self.max_rows = max_rows
        self.send_period = send_period  # s of robot time gathered before the robot streams are logged
        self.rates = {**DISPLAY_RATES, **(display_rates or {})}
        self.on_lanes = on_lanes
        self.counters: dict[str, int] = {}
        self.now = 0.0  # latest robot time seen
        self.tool: dict[str, Any] | None = None
        self._ft_t: list[float] = []
        self._ft: list[list[float]] = []
        self._pose_t: list[float] = []
        self._pose: list[list[float]] = []
        self._grip_t: list[float] = []
        self._grip: list[list[float]] = []
        self._next: dict[str, float] = {}  # stream -> the robot time of its next sample to log
        self._last_quat: list[float] | None = None
        self._last_width: float | None = None
        self._path_t: deque[float] = deque(maxlen=path_points)
        self._path_p: deque[list[float]] = deque(maxlen=path_points)
        self._path_logged_at = -np.inf
        self._path_sources: dict[str, list[dict[str, Any]]] = {}  # lane -> its latest skills
        self._lanes: dict[str, LaneState] = {lane: LaneState() for lane in LANES}
        self._with_data: list[str] = []  # the lanes that hold data, in LANES order
        self._graph: list[dict[str, Any]] = []
        self._graph_key: tuple[Any, ...] | None = None
        self._graph_logged_at = -np.inf
        self._truth: list[dict[str, Any]] = []
        self._graph_title = ""
        self._executing: int | None = None
        self._exec_state: str | None = None
        self._recording = False
        self._demo_id = ""
        self._guess: dict[str, str] = {}  # demo id -> the live guess its lane shows ("" none)
        self._questions: dict[str, dict[str, Any]] = {}  # every question seen open, by id (latest state)
        self._question_lane = LaneState()
        self._stored: dict[str, dict[str, Any]] = {}  # stored skill id -> skill (for question spans)
        self._executed_styles: set[tuple[int, str]] = set()  # (index, label) the executed lane has shown
        #: (demo_id, rev) of the last stored demonstration whose keyframes the lane should show (`keyframes_due`)
        self._keyframes_of: tuple[str, int] | None = None
        self._keyframes_shown: tuple[str, int] | None = None
        self.stages = Stages()
        self._stages_text = ""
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

    @property
    def lanes_with_data(self) -> list[str]:
        """The lanes (names in LANES) that something was logged on, in LANES order."""
        return list(self._with_data)

    def handle(self, key: str, msg: Mapping[str, Any]) -> None:
        """Log (or buffer) one validated message received on `key`."""
        handler = self._handlers.get(key)
        if handler is None:
            raise ValueError(f"the viewer does not log key {key!r}")
        self.counters[key] = self.counters.get(key, 0) + 1
        handler(msg)  # type: ignore[arg-type]

    def _has_data(self, lane: str) -> None:
        if lane in self._with_data:
            return
        self._with_data = [name for name in LANES if name in self._with_data or name == lane]
        if self.on_lanes is not None:
            self.on_lanes(self.lanes_with_data)

    def _show_stages(self) -> None:
        text = self.stages.markdown()
        if text != self._stages_text:
            self._stages_text = text
            log_stages(self.rec, self._graph_time(), self.stages)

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
        if len(self._pose_t) >= self.max_rows:
            self.flush()

    def _on_gripper(self, m: dict[str, Any]) -> None:
        self._grip_t.append(m["t"])
        self._grip.append([m["width"], m["status"]])
        self.now = max(self.now, m["t"])
        if len(self._grip_t) >= self.max_rows:
            self.flush()

    def new_time_line(self) -> None:
        """The robot's clock restarted: what is buffered goes out first; the path and `now` start afresh."""
        self._send()
        self.now = 0.0
        self._next.clear()
        self._path_t.clear()
        self._path_p.clear()
        self._path_logged_at = -np.inf

    def _on_tool(self, m: dict[str, Any]) -> None:
        if self.tool is not None and {k: m.get(k) for k in ("name", "mass", "com")} == \
                {k: self.tool.get(k) for k in ("name", "mass", "com")}:
            self.tool = dict(m)
            return  # the same tool announced again (it is, every second): nothing to show
        self._send()  # samples before the announcement are compensated with the tool before it
        self.tool = dict(m)
        log_event(self.rec, float(m.get("t", self.now)),
                  f"tool {m['name']}: {float(m['mass']):.3f} kg, centre of mass {list(m['com'])} m")

    def _due(self) -> bool:
        """Whether `send_period` of robot time (or `max_rows` samples) has gathered in a buffer."""
        return any(len(ts) >= self.max_rows or (len(ts) and ts[-1] - ts[0] >= self.send_period)
                   for ts in (self._ft_t, self._pose_t, self._grip_t))

    def _keep(self, stream: str, t: np.ndarray) -> np.ndarray:
        idx, self._next[stream] = decimate(t, self.rates[stream], self._next.get(stream, -np.inf))
        return idx

    def flush(self, final: bool = False) -> None:
        """Log the buffered robot samples once `send_period` of them gathered (or a buffer is long), and with
        `final` whatever there is; re-log the coloured path if it is due."""
        if final or self._due():
            self._send(final)

    def _send(self, final: bool = False) -> None:
        """Log the buffered robot samples at the display rates. Zenoh keeps no order across keys: wrench
        samples that came before any pose stay buffered (at most `POSE_WAIT_S` of them, and not when
        `final`) until one comes, so that they are compensated too."""
        if self._grip_t:
            grip_t, grip = np.asarray(self._grip_t), np.asarray(self._grip, float)
            k = self._keep("gripper", grip_t)
            k = k[changes(grip[k, 0], self._last_width)] if len(k) else k  # a held width: one sample a batch
            if len(k):
                log_gripper(self.rec, grip_t[k], grip[k])
                self._last_width = float(grip[k[-1], 0])
            self._grip_t.clear()
            self._grip.clear()
        wait_for_pose = (not final and self.compensate is not None and self.tool is not None
                         and self._last_quat is None and not self._pose_t and bool(self._ft_t)
                         and self._ft_t[-1] - self._ft_t[0] < POSE_WAIT_S)
        if wait_for_pose:
            return
        if self._pose_t:
            pose_t, pose = np.asarray(self._pose_t), np.asarray(self._pose, float)
            k = self._keep("pose", pose_t)
            if len(k):
                log_pose(self.rec, pose_t[k], pose[k])
        else:
            pose_t, pose = np.empty(0), np.empty((0, 7))
        if self._ft_t:
            ft_t, ft = np.asarray(self._ft_t), np.asarray(self._ft, float)
            k = self._keep("ft", ft_t)
            if len(k):
                log_wrench(self.rec, ft_t[k], ft[k], self._compensated(ft_t[k], ft[k], pose_t, pose))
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

    def _compensated(self, ft_t: np.ndarray, ft: np.ndarray, pose_t: np.ndarray,
                     pose: np.ndarray) -> np.ndarray | None:
        """The wrench without the tool's weight, or None (no compensation, no tool or no pose known)."""
        if self.compensate is None or self.tool is None:
            return None
        # the sensor orientation of each wrench sample: the latest pose at or before it
        j = np.searchsorted(pose_t, ft_t, side="right") - 1
        if self._last_quat is None:  # before the first pose: the first one (`flush` waited for it)
            if not len(pose_t):
                return None
            j = np.maximum(j, 0)
        quat = np.vstack([pose[:, 3:], [self._last_quat or [1.0, 0.0, 0.0, 0.0]]])[j]  # j == -1: the last one
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        return self.compensate(ft, quat, self.tool)

    def _log_path(self) -> None:
        t = np.fromiter(self._path_t, float, len(self._path_t))
        lane = next((lane for lane in PATH_COLOUR_ORDER if self._path_sources.get(lane)), None)
        log_path(self.rec, float(t[-1]), t, np.asarray(self._path_p, float),
                 self._path_sources[lane] if lane else [])
        self._path_logged_at = float(t[-1])

    # segmentation and graph
    def show_segmentation(self, lane: str, skills: Sequence[Mapping[str, Any]], demo_id: str = "") -> None:
        """A (new version of a) segmentation on its lane; the path takes the colours of the best one."""
        if log_lane(self.rec, lane, skills, self._lanes[lane], demo_id):
            self._has_data(lane)
        if lane in PATH_COLOUR_ORDER:
            self._colour_path(lane, skills)

    def _colour_path(self, source: str, skills: Sequence[Mapping[str, Any]]) -> None:
        self._path_sources[source] = [dict(s) for s in skills]
        if self._path_t:
            self._log_path()

    def _on_preliminary(self, m: dict[str, Any]) -> None:
        """The live guess: the newest skill's label when the segmenter made it (`t_data`), if it changed.
        The path takes its colours (at its own pace), the graph view the new version if its skills changed."""
        skills, demo = m["skills"], m["demo_id"]
        self._path_sources["preliminary"] = skills
        if skills:
            last = skills[-1]
            guess = str(last["label"])
            if self._guess.get(demo) != guess:
                t = float(m.get("t_data", last["t_end"]))
                log_state(self.rec, LANES["live"].path, t, guess)
                self._guess[demo] = guess
                self._has_data("live")
                self.stages.live.append(skill_name(guess))
                self._show_stages()
        self._show_graph(skills, f"Demonstration {m['demo_id']} (preliminary, rev {m['rev']})")

    def _end_guess(self, demo: str, t: float) -> None:
        """The demonstration is over: its live guess lane ends at `t`."""
        if self._guess.get(demo):
            log_state(self.rec, LANES["live"].path, t, "")
            self._guess[demo] = ""

    def _on_final(self, m: dict[str, Any]) -> None:
        skills = m["skills"]
        self._end_guess(m["demo_id"], max((float(s["t_end"]) for s in skills), default=self.now))
        others = [s for s in self._stored.values() if s.get("demo_id") != m["demo_id"]]
        self.show_segmentation("settled", [*others, *skills], "")  # the lane keeps the other demonstrations
        self.stages.settled = [numbered(s["index"], s["label"]) for s in skills]
        self.stages.settled_title = f"final graph of {m['demo_id']}"
        self._show_graph(skills, f"Demonstration {m['demo_id']} (final)", force=True)
        log_event(self.rec, self.now, f"final graph of {m['demo_id']}: {len(skills)} skills")
        for w in m.get("warnings", []):  # what was cut, bridged or rejected on the way: the person sees it here too
            log_event(self.rec, self.now, f"{m['demo_id']}: {w}", "WARN")
        self._show_stages()

    @property
    def keyframes_due(self) -> tuple[str, int] | None:
        """(demo_id, rev) of the stored demonstration whose time line to ask for (`graph/keyframes`), if it is
        not the one shown: the last one the stored graph holds, whenever the graph changed."""
        return None if self._keyframes_of == self._keyframes_shown else self._keyframes_of

    def show_keyframes(self, reply: Mapping[str, Any] | None, due: tuple[str, int]) -> None:
        """The `graph/keyframes` reply for `due` (None: the store could not give it; not asked again)."""
        self._keyframes_shown = due
        if reply is None:
            return
        n = log_keyframes(self.rec, reply)
        if n:
            self._has_data("keyframes")
            log_event(self.rec, self._graph_time(), f"time line of {reply['demo_id']}: {n} keyframes beside "
                                                    f"{len(reply['skills'])} skills")

    def _on_current(self, m: dict[str, Any]) -> None:
        skills = m["skills"]
        self._stored = {s["id"]: dict(s) for s in skills}
        demos = [s["demo_id"] for s in skills if s["demo_id"] != "manual"]
        self._keyframes_of = (demos[-1], int(m["rev"])) if demos else None
        if skills or self._lanes["settled"].points.get(""):
            self.show_segmentation("settled", skills, "")
            self.stages.settled = [numbered(s["index"], s["label"]) for s in skills]
            self.stages.settled_title = f"stored task graph, rev {m['rev']}"
        self._show_graph(skills, f"Stored task graph (rev {m['rev']})", force=True)
        self._show_stages()

    def _show_graph(self, skills: list[dict[str, Any]], title: str, force: bool = False) -> None:
        """The graph view: re-logged when its skills change (labels, statuses, number), and at most once a
        second of robot time for the moving end of the newest skill."""
        self._graph, self._graph_title = list(skills), title
        key = tuple((s.get("index"), s["label"], s["status"]) for s in skills)
        t = self._graph_time()
        if force or key != self._graph_key or t - self._graph_logged_at >= 1.0:
            self._log_graph(t)
            self._graph_key = key

    def _log_graph(self, t: float | None = None) -> None:
        t = self._graph_time() if t is None else t
        log_graph(self.rec, t, self._graph, self._executing, self._graph_title, self._asked())
        self._graph_logged_at = t

    def _graph_time(self) -> float:
        """Where graph changes land on the time line: now, or (nothing streamed yet) the end of the graph."""
        return self.now or max((float(s["t_end"]) for s in self._graph), default=0.0)

    def _asked(self) -> dict[str, str]:
        return {q["skill_id"]: question_text(q) for q in self._questions.values() if q["state"] == "open"}

    def _on_question(self, m: dict[str, Any]) -> None:
        """A question's new state: its segment is marked on the question lane, with its outcome once closed."""
        qid, was = m["id"], self._questions.get(m["id"])
        if m["state"] != "open" and was is None:
            return  # closed before this viewer saw it open: nothing to show
        asked = self._asked()
        q = {**(was or {}), **m}
        if was is not None and int(m.get("skill_index", -1)) < 0:
            q["skill_index"] = was["skill_index"]  # a closed question points at no skill any more
        self._questions[qid] = q
        what = f"skill {int(q['skill_index']) + 1} ({skill_name(q.get('label', '?'))})"
        if was is None:
            log_event(self.rec, self._graph_time(), f"question about {what}: {question_text(m)}", "WARN")
        elif m["state"] != "open":
            choice = m.get("choice")
            said = f"answered {skill_name(choice)}" if choice else m["state"]
            log_event(self.rec, self._graph_time(), f"question about {what} {said}")
        marks = {}
        for i, question in self._questions.items():
            stored = self._stored.get(question["skill_id"])
            span = (question["t_start"], question["t_end"]) if "t_start" in question and "t_end" in question \
                else (stored["t_start"], stored["t_end"]) if stored else None
            if span is not None:
                marks[i] = {**question, "t_start": span[0], "t_end": span[1]}
        if log_questions(self.rec, marks, self._question_lane) or marks:
            self._has_data("questions")
        self.stages.questions = {i: question_label(q) for i, q in self._questions.items()}
        if self._graph and self._asked() != asked:  # the graph's "?" marks changed
            self._log_graph()
        self._show_stages()

    def _on_truth(self, m: dict[str, Any]) -> None:
        self._truth.append(dict(m))
        self.show_segmentation("truth", self._truth)
        self.stages.truth.append(skill_name(m["label"]))
        self._show_stages()

    def _on_teach_state(self, m: dict[str, Any]) -> None:
        if m["recording"] == self._recording and m["demo_id"] == self._demo_id:
            return
        t = float(m["t"])
        self._send()
        if m["recording"] and not self._recording:
            self._path_t.clear()
            self._path_p.clear()
            self._path_sources.clear()
            self._path_logged_at = -np.inf
            self.stages.live.clear()
        elif self._recording and not m["recording"]:
            self._end_guess(self._demo_id, t)
        self._recording, self._demo_id = bool(m["recording"]), str(m["demo_id"])
        log_event(self.rec, t, f"{'recording' if m['recording'] else 'stopped'} demonstration {m['demo_id']}")

    def _on_executor_status(self, m: dict[str, Any]) -> None:
        t, state = float(m["t"]), m["state"]
        running = state == "running" and m.get("skill_index", -1) >= 0
        executing = int(m["skill_index"]) if running else None
        label = str(m.get("label", "")) if running else ""
        if executing == self._executing and state == self._exec_state:
            return
        path = LANES["executed"].path
        if running:
            if (executing, label) not in self._executed_styles:
                self._executed_styles.add((executing, label))
                log_numbered_style(self.rec, path, [{"index": i, "label": a} for i, a in self._executed_styles])
            log_state(self.rec, path, t, f"{executing}:{label}")
            self._has_data("executed")
            self.stages.executed.append(numbered(executing, label))
            self.stages.executor = "running"
        else:
            if self._executing is not None:
                log_state(self.rec, path, t, "")
            self.stages.executor = "" if state == "idle" else state
        what = f"executing skill {numbered(executing, label)}" if running else state
        log_event(self.rec, t, f"executor: {what}" + (f" — {m['message']}" if m.get("message") else ""),
                  "ERROR" if state == "error" else "INFO")
        if state == "learning":
            self.stages.executed.clear()
        self._executing, self._exec_state = executing, state
        if self._graph:
            log_graph(self.rec, max(t, self.now), self._graph, executing, self._graph_title, self._asked())
        self._show_stages()


def log_recording(rec: rr.RecordingStream, recording: Recording, *, compensate: Compensator | None = None,
                  segmentations: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
                  **bridge_options: Any) -> ViewerBridge:
    """Log a whole recording offline: its messages through the live bridge, then optional offline lanes.

    The recording's ground truth (`sim/truth`) lands on the truth lane; graph messages among its extra
    streams are logged as they would be live; a simulated cell's layout (`meta["layout"]`) is drawn.
    The bridge's `lanes_with_data` says which lanes to lay out (`blueprint.blueprint(lanes)`).
    """
    _check_lanes(segmentations or {})
    bridge = ViewerBridge(rec, compensate=compensate, **bridge_options)
    if isinstance(recording.meta.get("layout"), Mapping):
        log_layout(rec, recording.meta["layout"])
    for key, _t, msg in recording.messages():
        if key in bridge.keys:
            bridge.handle(key, msg)
            bridge.flush()
    bridge.flush(final=True)
    for lane, skills in (segmentations or {}).items():
        bridge.show_segmentation(lane, skills)
    return bridge

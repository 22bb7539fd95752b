"""`intap segmenter`: the online segmenter (thesis 3.1.4) as a Zenoh service, around `OnlineSegmenter`.

While `teach/state` says a demonstration is recorded, every robot sample is pushed into the same core the
offline `intap segment` uses; each change of the skill list is published on `graph/preliminary` (while more
samples are queued, only the newest list: a worker catching up after a stall publishes where it got to, and at
least once per tick), and when the recording ends the whole demonstration is solved by the combined method
and published once on `graph/final`. Zenoh keeps the order of samples within a key, not across keys, so the
start and the end of a demonstration are decided by the times in `teach/state`, not by arrival: samples are kept for a
short pre-roll before the start is heard of, and the end waits until every stream has passed it.

A demonstration is never lost silently:
- samples lost on the way (a gap over 0.25 s in `robot/ft` or `robot/pose`, e.g. a process that stalled)
  are bridged by linear interpolation (`OnlineSegmenter.gaps`): a warning names the gap as soon as it is
  seen, health counts `gaps_bridged`, and the demonstration is segmented and published as usual (the skills
  next to a long gap may be off; the offline `intap segment` refuses such a recording);
- a demonstration whose sensor stream stops (the sim died, a cable) is closed at its last sample after
  `stream_timeout_s` (10 s) without samples (while the worker has nothing queued: a lagging worker is not a
  stopped stream), segmented and published on `graph/final` (health: `demos_stream_stopped`); a
  `teach/state` recording=true of another demonstration, or a restart of the robot's clock (`shared.clock`:
  every robot stream going on from another time, not one sample out of order), closes the open one the same way;
- robot samples out of order or far ahead (an outlier, `shared.clock`) are rejected and counted; graph/final
  says how many of each stream the demonstration lost so (its `warnings`, with the other losses counted meanwhile:
  invalid samples, a worker that fell behind);
- a segmenter that hears of a demonstration late (it restarted in the middle of one: `teach/state` says where
  it began, `t_start`) asks the services that buffer it (`teach/samples/*`, `shared.demo_samples`) for what it
  missed, replays that first and so publishes the graph an undisturbed segmenter would; what nobody held is a
  warning on graph/final naming the missing span (health: `demos_resumed`, `demos_missing_start`). It answers
  `teach/samples/segmenter` itself (for a graph store that restarted);
- a demonstration that cannot be segmented at all (e.g. no overlap of ft and pose) is logged as an error
  and counted (`demos_failed`); nothing is published for it.

Each contact skill in `graph/final` carries `scores` (the segment SVM's calibrated scores of the contact
skills, `services.segmenter.active`) and `score` (the top one). The raw samples of the last
`RECENT_DEMOS` demonstrations are kept; a `graph/labelled` (an answer fixed a skill's label) on one of them
adds that span as a labelled example and refits the segment SVM on its support vectors plus it
(`active.learn`); the next demonstration is segmented with the updated model (health: `model_updates`), which
`--save-learnt MODEL` also writes to a file after each update.
"""

from __future__ import annotations

import argparse
import math
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.segmenter.active import SpanLabel, learn
from services.segmenter.core import segment_signals
from services.segmenter.model import SegmentationModel, load_model, save_model
from services.segmenter.online import OnlineSegmenter, OnlineUpdate
from services.segmenter.resample import prepare
from shared import demo_samples, keys
from shared.losses import describe_losses, loss_counts
from shared.recording import Recording
from shared.service import QueryError, Service
from shared.session import SessionSettings, settings_from_args
from shared.skills import DATA_DRIVEN_CLASSES
from shared.streams import PreRoll

ROBOT_STREAMS = (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER)
SENSOR_STREAMS = (keys.ROBOT_FT, keys.ROBOT_POSE)
#: each robot stream and its times array in a Recording
PREROLL_STREAMS = ((keys.ROBOT_FT, "ft_t"), (keys.ROBOT_POSE, "pose_t"), (keys.ROBOT_GRIPPER, "grip_t"))
#: the packaged default model (trained by the documented `intap train` command)
DEFAULT_MODEL = Path(__file__).with_name("default_model.npz")
#: finished demonstrations whose raw samples are kept for learning from answers (a 60 s one: about 2 MB)
RECENT_DEMOS = 20
#: what a contact skill carries from the segmenter besides its span: its scores, and whether it is unknown
SCORED = ("score", "scores", "unknown")
#: the loss counters that graph/final's warnings report (a gap and a cut end have warnings of their own)
LOST_HERE = ("rejected.", "dropped.")


@dataclass
class SegmenterSettings:
    """Settings of the online segmenter service."""

    model: Path = DEFAULT_MODEL  # the trained segmentation model (--model)
    preroll_s: float = 2.0  # robot samples kept before the start of a demonstration is heard of
    end_grace_s: float = 1.0  # longest wait for the streams to pass the end of a demonstration
    #: an open demonstration without robot samples this long is closed (--stream-timeout); a loaded machine
    #: paused the streams of a live sim for 3-4 s, so not much less
    stream_timeout_s: float = 10.0
    gripper: bool = True  # the robot publishes robot/gripper (--no-gripper: taken as closed and holding)
    save_learnt: Path | None = None  # write the model here after each update from an answer (--save-learnt)


class _Demo:
    """One demonstration being segmented."""

    def __init__(self, demo_id: str, t0: float, model: SegmentationModel, gripper: bool) -> None:
        self.demo_id = demo_id
        self.t0 = t0
        self.t1: float | None = None
        self.ended_at = 0.0  # monotonic time the end was heard of
        self.online = OnlineSegmenter(model, has_gripper=gripper)
        self.last_t: dict[str, float] = {}
        self.last_sample_at = time.monotonic()  # monotonic time a robot sample was last taken in
        self.gaps_reported = 0
        self.retro_tool = False  # an estimated tool arrived that holds from a time already taken in
        self.warnings: list[str] = []  # said in graph/final: what had to be worked around
        self.counted: dict[str, int] = {}  # the service's counters at the start (what was lost meanwhile)
        self.replayed: dict[str, float] = {}  # per stream: the last sample taken from another service's copy


class SegmenterService(Service):
    name = "segmenter"
    tick_period = 0.05

    def __init__(self, settings: SessionSettings | None = None, config: SegmenterSettings | None = None,
                 model: SegmentationModel | None = None) -> None:
        super().__init__(settings)
        self.config = config or SegmenterSettings()
        self.model = model or load_model_or_explain(self.config.model)
        if not self.config.gripper:
            self.log.info("no gripper stream: the gripper is taken as closed and holding")
        self.demo: _Demo | None = None
        self._preroll = PreRoll(seconds=self.config.preroll_s)
        self._tool: dict[str, Any] | None = None
        self._finished: set[str] = set()
        self._recent: OrderedDict[str, Recording] = OrderedDict()
        self._learnt: deque[str] = deque(maxlen=1000)  # question ids already learnt from (republished answers)
        #: the newest skill list not published yet (demonstration, update, t_data): waits while samples are queued
        self._update: tuple[_Demo, OnlineUpdate, float] | None = None

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="segmentation model (.npz)")
        parser.add_argument("--no-gripper", action="store_true",
                            help="the robot has no gripper stream: taken as closed and holding (as CSV data)")
        parser.add_argument("--stream-timeout", type=float, default=SegmenterSettings.stream_timeout_s, metavar="S",
                            help="close an open demonstration after S s without robot samples (default %(default)g)")
        parser.add_argument("--save-learnt", type=Path, metavar="MODEL",
                            help="write the model to MODEL after each update from an answer (start with --model "
                                 "MODEL to keep what was learnt)")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SegmenterService:
        if not args.stream_timeout > 0:
            raise ValueError(f"--stream-timeout must be > 0, got {args.stream_timeout:g}")
        return cls(settings_from_args(args), SegmenterSettings(model=args.model, gripper=not args.no_gripper,
                                                               save_learnt=args.save_learnt,
                                                               stream_timeout_s=args.stream_timeout))

    def setup(self) -> None:
        for key in ROBOT_STREAMS:
            self.subscribe(key, self._on_sample, time_checked=True)
        self.subscribe(keys.ROBOT_TOOL, self._on_tool)
        self.subscribe(keys.TEACH_STATE, self._on_state)
        self.subscribe(keys.GRAPH_LABELLED, self._on_labelled)
        self.queryable(keys.teach_samples(self.name), self._on_samples_query)

    def health_details(self) -> dict[str, Any]:
        d = self.demo
        return {"demo_id": d.demo_id if d else "", "recording": bool(d and d.t1 is None),
                "demos_finished": len(self._finished), "model": str(self.config.model),
                "model_updates": int(self.model.info.get("online_updates", 0)),
                "examples_learnt": int(self.model.info.get("online_examples", 0)),
                "recent_demos": len(self._recent)}

    # ---- learning from answers -------------------------------------------------------------------------
    def _on_labelled(self, msg: dict[str, Any]) -> None:
        qid, demo_id, label = msg["question_id"], msg["demo_id"], msg["label"]
        if qid in self._learnt:
            return
        rec = self._recent.get(demo_id)
        if rec is None:
            self.counters["labelled.unknown_demo"] += 1
            self.log.warning("answer %s: demonstration %s is not among the last %d kept; not learnt", qid,
                             demo_id, RECENT_DEMOS)
            return
        if label not in DATA_DRIVEN_CLASSES:
            self.counters["labelled.not_segment_class"] += 1  # a gripper skill: fixed by the semantic rules
            return
        try:
            t = time.perf_counter()
            self.model = learn(self.model, [SpanLabel(demo_id, label, msg["t_start"], msg["t_end"], rec)],
                               jitter_seed=len(self._learnt))
        except ValueError as e:
            self.counters["labelled.failed"] += 1
            self.log.warning("answer %s could not be learnt: %s", qid, e)
            return
        self._learnt.append(qid)
        self.counters["model_updates"] += 1
        if self.config.save_learnt is not None:
            try:
                tmp = save_model(self.model, self.config.save_learnt.with_name(self.config.save_learnt.name + ".tmp"))
                tmp.replace(self.config.save_learnt)  # readers never see half a file
            except OSError as e:
                self.counters["labelled.not_saved"] += 1
                self.log.error("the updated model could not be written to %s: %s", self.config.save_learnt, e)
        self.log.info("learnt %s for %s %.2f..%.2f s (answer %s) in %.2f s; segment SVM: %d support vectors",
                      label, demo_id, msg["t_start"], msg["t_end"], qid, time.perf_counter() - t,
                      len(self.model.segment.sv))

    # ---- inputs --------------------------------------------------------------------------------------
    def _on_tool(self, msg: dict[str, Any]) -> None:
        msg.pop("_key", None)
        if self._tool is not None and {k: msg.get(k) for k in ("name", "mass", "com")} == {
                k: self._tool.get(k) for k in ("name", "mass", "com")}:
            return  # the periodic re-announcement of the same tool
        self._tool = msg
        d = self.demo
        if d is not None and d.t1 is None:
            t_ft = d.last_t.get(keys.ROBOT_FT, 0.0)
            # an estimate holds from where its payload changed, usually before now: the online grid can only
            # use it from here on, so the final graph is segmented again with it in place (services/tool_estimator)
            d.retro_tool |= msg.get("source") == "estimated" and msg.get("t", t_ft) < t_ft
            self._push(d, keys.ROBOT_TOOL, msg, msg.get("t", t_ft))

    def on_clock_restart(self) -> None:
        self._preroll.clear()
        if self.demo is not None:
            self._close_open(self.demo, "the robot's clock restarted")

    def _on_sample(self, msg: dict[str, Any]) -> None:
        key = msg.pop("_key")  # in time order per key (time_checked)
        self._preroll.append((key, msg))
        d = self.demo
        if d is not None and msg["t"] >= d.t0 and (d.t1 is None or msg["t"] <= d.t1):
            if msg["t"] <= d.replayed.get(key, -math.inf):
                return  # taken in already, from another service's copy (a resumed demonstration)
            self._push(d, key, msg)

    def _on_state(self, msg: dict[str, Any]) -> None:
        d = self.demo
        if msg["recording"]:
            if d is not None and d.demo_id != msg["demo_id"] and msg["demo_id"] not in self._finished:
                self._close_open(d, f"demonstration {msg['demo_id']} started")
                d = self.demo
            if d is None and msg["demo_id"] not in self._finished:
                self._start(msg["demo_id"], msg.get("t_start", msg["t"]), late=msg["t"])
        elif d is not None and d.demo_id == msg["demo_id"] and d.t1 is None:
            d.t1 = msg["t"]
            d.ended_at = time.monotonic()

    def _start(self, demo_id: str, t0: float, late: float | None = None) -> None:
        """Open demonstration `demo_id`, begun at robot time `t0`; heard of at robot time `late` (a periodic
        `teach/state`: this service restarted, or started after the demonstration began), the samples it
        missed before its pre-roll are asked of the services that buffer them, and replayed first."""
        d = self.demo = _Demo(demo_id, t0, self.model, self.config.gripper)
        d.counted = dict(self.counters)
        self.log.info("demonstration %s started at t=%.3f", demo_id, t0)
        if self._tool is not None:
            self._push(d, keys.ROBOT_TOOL, self._tool, t0)
        preroll = self._preroll.since(t0)
        if late is not None and late - t0 > demo_samples.MISSED_S:
            # per stream, where this service's own samples begin (a stream without any in the pre-roll: where
            # it heard of the demonstration; its later samples are still on their way)
            first = {tname: min((m["t"] for k, m in preroll if k == key), default=late)
                     for key, tname in PREROLL_STREAMS}
            if demo_samples.missed(t0, min(first["ft_t"], first["pose_t"])):
                self._resume(d, first)
        for key, msg in preroll:
            self._push(d, key, msg)

    def _resume(self, d: _Demo, first: dict[str, float]) -> None:
        """Replay the samples of `d` before `first` (per stream) that another service holds; what nobody
        holds is said in graph/final's warnings."""
        have = min(first["ft_t"], first["pose_t"])
        held, problems = demo_samples.fetch(self.session, d.demo_id, not_from=self.name)
        for p in problems:
            self.log.warning("demonstration %s: asking for the samples missed: %s", d.demo_id, p)
        got = demo_samples.before(held.rec, first) if held is not None else None
        start = held.first if got is not None and len(got.ft_t) + len(got.pose_t) else have
        if got is not None and start < have:
            n = 0
            for key, t, msg in got.messages():
                if key == keys.ROBOT_TOOL:  # the tool in use then (this service may not have heard of it yet)
                    self._push(d, key, msg, max(t, d.t0))
                    self._tool = self._tool or msg
                elif t >= d.t0:
                    self._push(d, key, msg)
                    n += 1
            d.replayed = dict(d.last_t)
            self.counters["demos_resumed"] += 1
            self.log.warning("demonstration %s began at t=%.3f s before this segmenter heard of it: %d samples of "
                             "t=%.3f..%.3f s taken from %s and segmented first", d.demo_id, d.t0, n, start, have,
                             held.service)
        if start - d.t0 > demo_samples.MISSED_S:
            span = f"t={d.t0:.3f}..{min(start, have):.3f} s"
            why = ("no service held its samples" if held is None else
                   f"no service held its samples (the earliest copy, {held.service}'s, begins at t={start:.3f} s)")
            self.counters["demos_missing_start"] += 1
            self.log.warning("demonstration %s: %s is missing (the segmenter was not running; %s)", d.demo_id,
                             span, why)
            d.warnings.append(f"{span} of the demonstration is missing: the segmenter was not running then and "
                              f"{why}; the skills there are not in this graph"[:300])

    def _on_samples_query(self, args: dict[str, Any], key: str) -> dict[str, Any]:
        """`teach/samples/segmenter`: the raw samples of the demonstration in progress, or of a recent one."""
        demo_id = args["demo_id"]
        d = self.demo
        if d is not None and d.demo_id == demo_id:
            return demo_samples.samples_reply(demo_id, d.t0, d.online.recording(d.t1))
        rec = self._recent.get(demo_id)
        if rec is None:
            raise QueryError("unknown_demo", f"the segmenter holds no samples of demonstration {demo_id!r}")
        return demo_samples.samples_reply(demo_id, rec.t0, rec)

    def _push(self, d: _Demo, key: str, msg: dict[str, Any], t: float | None = None) -> None:
        try:
            update = d.online.push(key, msg, t)
        except ValueError as e:  # out of order within the demonstration, or similar
            self.counters[f"rejected.{key}.segmenter"] += 1
            self.log.warning("sample refused by the segmenter: %s", e)
            return
        if "t" in msg:
            d.last_t[key] = msg["t"]
        if key != keys.ROBOT_TOOL:
            d.last_sample_at = time.monotonic()
        if len(d.online.gaps) > d.gaps_reported:
            for name, before, gap in d.online.gaps[d.gaps_reported:]:
                self.counters["gaps_bridged"] += 1
                self.log.warning("demonstration %s: %s has a gap of %.3f s after t=%.3f s (samples lost on the "
                                 "way): bridged by linear interpolation; the skills around it may be off",
                                 d.demo_id, name, gap, before)
            d.gaps_reported = len(d.online.gaps)
        if update is not None:
            self._update = (d, update, max(d.last_t.values(), default=d.t0))
        if self._update is not None and self._queue.empty():
            self._publish_update()

    def _publish_update(self) -> None:
        """Publish the newest skill list on `graph/preliminary` (those it superseded while samples were queued
        never go out: after a stall the worker catches up and publishes where it got to, not every step)."""
        if self._update is None:
            return
        (d, update, t_data), self._update = self._update, None
        self.publish(keys.GRAPH_PRELIMINARY, {"demo_id": d.demo_id, "rev": update.rev,
                                              "skills": wire_skills(update.skills, d.demo_id), "t_data": t_data})

    # ---- the end of a demonstration ----------------------------------------------------------------------
    def on_tick(self) -> None:
        self._publish_update()  # a backlog that lasts: the newest list at least every tick
        d = self.demo
        if d is None:
            return
        if d.t1 is None:
            idle = time.monotonic() - d.last_sample_at
            if idle > self.config.stream_timeout_s and self._queue.empty():  # queued samples: lagging, not stopped
                self.counters["demos_stream_stopped"] += 1
                self._close_open(d, f"no robot sample for {idle:.1f} s (the sensor stream stopped)")
            return
        streams = ROBOT_STREAMS if self.config.gripper else SENSOR_STREAMS
        passed = all(d.last_t.get(k, -1.0) >= d.t1 - 0.011 for k in streams)
        if passed or time.monotonic() - d.ended_at > self.config.end_grace_s:
            self._finish(d)

    def _close_open(self, d: _Demo, why: str) -> None:
        """End demonstration `d` without its end in `teach/state`: at its last sample, and segment it."""
        if d.t1 is None:
            d.t1 = max(d.last_t.values(), default=d.t0)
            self.log.warning("demonstration %s: %s before its end was heard of: closed at its last sample "
                             "t=%.3f s and segmented as far as it goes", d.demo_id, why, d.t1)
            d.warnings.append(f"closed at its last sample t={d.t1:.3f} s: {why}"[:300])
        self._finish(d)

    def _finish(self, d: _Demo) -> None:
        self._publish_update()
        self.demo = None
        self._finished.add(d.demo_id)
        try:
            rec = d.online.recording(d.t1)
            if d.retro_tool or any(t > d.t1 for t in d.last_t.values()):
                # samples past the end arrived before teach/state said so (Zenoh keeps no order across keys),
                # or an estimated tool that holds from the past (retro_tool):
                # the demonstration is what lies inside its span, segmented by the same core (gaps bridged as
                # online)
                seg = segment_signals(prepare(rec, max_gap=None), d.online.model)
                self.counters["demos_retro_tool" if d.retro_tool else "demos_trimmed"] += 1
            else:
                seg = d.online.finish()
        except ValueError as e:
            self.counters["demos_failed"] += 1
            self.log.error("demonstration %s could not be segmented: %s", d.demo_id, e)
            return
        self._recent[d.demo_id] = rec
        while len(self._recent) > RECENT_DEMOS:
            self._recent.popitem(last=False)
        skills = [{"label": s["label"], "t_start": s["start"], "t_end": s["end"], "status": "final",
                   **{k: s[k] for k in SCORED if k in s}} for s in seg.skills("combined")]
        lost = {k: n for k, n in loss_counts(d.counted, self.counters).items() if k.startswith(LOST_HERE)}
        warnings = d.warnings + [f"{name} had a gap of {gap:.3f} s after t={before:.3f} s, bridged by linear "
                                 f"interpolation" for name, before, gap in d.online.gaps] + describe_losses(lost)
        final = {"demo_id": d.demo_id, "skills": wire_skills(skills, d.demo_id)}
        self.publish(keys.GRAPH_FINAL, {**final, "warnings": warnings[:32]} if warnings else final)
        self.counters["demos_finished"] += 1
        gaps = f" ({len(d.online.gaps)} gap(s) in the samples bridged)" if d.online.gaps else ""
        self.log.info("demonstration %s: %d skills%s", d.demo_id, len(skills), gaps)


def wire_skills(skills: list[dict[str, Any]], demo_id: str) -> list[dict[str, Any]]:
    """The contract `Skill` maps of a demonstration's skill list (with `score` and `scores` where given)."""
    return [{"index": i, "id": f"{demo_id}/{i}", "label": s["label"], "t_start": float(s["t_start"]),
             "t_end": float(s["t_end"]), "status": s["status"], "demo_id": demo_id,
             **{k: s[k] for k in SCORED if k in s}}
            for i, s in enumerate(skills)]


def load_model_or_explain(path: Path) -> SegmentationModel:
    if not Path(path).is_file():
        raise ValueError(f"no segmentation model at {path}; train one with "
                         f"`intap dataset generate --out data/train` and `intap train --data data/train --out {path}`")
    return load_model(path)

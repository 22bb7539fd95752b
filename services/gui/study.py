"""The study instruments of the thesis's chapter 5 (issue 24): what the page's study mode (/study) measures, the
checks of what it submits, the results file and its CSV export.

The protocol (thesis sections 5.4-5.5): a participant teaches a task (timed), spots the wrong skill in an
incorrect program (the time from showing it to marking a node, and whether the mark is right), then rates the
representation used (the skill-based task graph, SBTG, or the time-line based one, TBTG) with NASA-TLX (six
scales, 0-100 in steps of 5) and ISO 9241-110 (its seven dialogue principles as of 2020, a 7-point scale from
1 strongly disagree to 7 strongly agree).

Results are appended to one JSON-lines file (`$INTAP_DATA/study.jsonl` by default), one submission a line,
flushed and fsynced before the page is told it is saved: a submission is never rewritten, a repeat is a new
line (the export keeps both, with their times). `export_csv` gives one row per participant and measure.
Pure but for `StudyLog`'s file.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Item:
    """One rated or measured item of an instrument."""

    name: str  # the column value in the export
    title: str  # what the form says
    text: str = ""  # the question, or what the item is


@dataclass(frozen=True)
class Instrument:
    """A measure the page submits: its items, their range and step, and the unit of the values."""

    name: str
    title: str
    items: tuple[Item, ...]
    lo: float
    hi: float
    step: float | None  # None: any value in [lo, hi]
    unit: str
    anchors: tuple[str, str] = ("", "")  # what the two ends of a rating scale mean


#: the task graph representations the study compares (thesis chapter 5)
REPRESENTATIONS: dict[str, str] = {"sbtg": "Skill-based task graph (SBTG)", "tbtg": "Time-line based task graph (TBTG)"}
#: the tasks a participant teaches (thesis section 5.3), as the page describes them
TASKS: dict[str, str] = {
    "stamping": "Stamping: pick up the stamp, press it on the ink pad, press it on the paper, put it back.",
    "assembly": "Assembly: pick up the part, apply the glue by sliding it along the surface, press it into place, "
                "put it down.",
}
#: the correct program the incorrect one is made from (one skill changed): the stamping task's skill graph
PROGRAM: tuple[str, ...] = ("move", "pick", "move", "press", "move", "press", "move", "place", "move")

NASA_TLX = Instrument("nasa_tlx", "NASA-TLX", (
    Item("mental", "Mental demand", "How mentally demanding was the task?"),
    Item("physical", "Physical demand", "How physically demanding was the task?"),
    Item("temporal", "Temporal demand", "How hurried or rushed was the pace of the task?"),
    Item("performance", "Performance", "How successful were you in accomplishing what you were asked to do? "
                                       "(0: perfect, 100: failure)"),
    Item("effort", "Effort", "How hard did you have to work to accomplish your level of performance?"),
    Item("frustration", "Frustration", "How insecure, discouraged, irritated, stressed and annoyed were you?"),
), 0, 100, 5, "score", ("very low", "very high"))

ISO_9241_110 = Instrument("iso9241_110", "ISO 9241-110 (dialogue principles, 2020)", (
    Item("suitability_for_the_users_tasks", "Suitability for the user's tasks",
         "The task graph supports me in teaching and checking the task, without steps that get in the way."),
    Item("self_descriptiveness", "Self-descriptiveness",
         "I can tell at any time what the task graph shows and what I can do with it."),
    Item("conformity_with_user_expectations", "Conformity with user expectations",
         "The task graph behaves as I expect from the task and from how I demonstrated it."),
    Item("learnability", "Learnability", "Learning to read and change the task graph was easy."),
    Item("controllability", "Controllability", "I can control what the robot does and in what order."),
    Item("use_error_robustness", "Use error robustness",
         "Mistakes (mine or the robot's) are easy to see, to avoid and to correct."),
    Item("user_engagement", "User engagement", "Working with the task graph is pleasant and keeps me engaged."),
), 1, 7, 1, "rating", ("strongly disagree", "strongly agree"))

TEACH = Instrument("teach", "Task to teach", (
    Item("time_s", "Time to teach", "from START to DONE"),
    Item("skills", "Skills stored", "the stored graph's length at DONE"),
), 0, 86_400, None, "")

SPOT = Instrument("spot", "Incorrect program", (
    Item("time_s", "Time to spot", "from showing the program to marking a node"),
    Item("wrong_skill", "Wrong skill", "the skill that was changed (numbered from 1)"),
    Item("marked_skill", "Marked skill", "the skill the participant marked (numbered from 1)"),
    Item("correct", "Correct", "1: the marked skill is the wrong one"),
), 0, 86_400, None, "")

INSTRUMENTS: dict[str, Instrument] = {i.name: i for i in (TEACH, SPOT, NASA_TLX, ISO_9241_110)}
#: the unit of each measured item (the rating scales have the instrument's)
UNITS: dict[tuple[str, str], str] = {("teach", "time_s"): "s", ("teach", "skills"): "count", ("spot", "time_s"): "s",
                                     ("spot", "wrong_skill"): "skill", ("spot", "marked_skill"): "skill",
                                     ("spot", "correct"): "0/1"}
#: the columns of the export: one row per participant and measure (an instrument's item)
CSV_COLUMNS = ("participant", "representation", "task", "instrument", "measure", "value", "unit", "recorded_at")
PARTICIPANT = re.compile(r"[A-Za-z0-9_.-]{1,32}")


class StudyError(ValueError):
    """A submission that does not fit its instrument; the text says which field and why."""


def page_config() -> dict[str, Any]:
    """What the study page draws its forms from."""
    def instrument(i: Instrument) -> dict[str, Any]:
        return {"name": i.name, "title": i.title, "lo": i.lo, "hi": i.hi, "step": i.step, "anchors": list(i.anchors),
                "items": [{"name": x.name, "title": x.title, "text": x.text} for x in i.items]}
    return {"representations": REPRESENTATIONS, "tasks": TASKS, "program": list(PROGRAM),
            "instruments": {name: instrument(i) for name, i in INSTRUMENTS.items()}}


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise StudyError(f"{where} must be a number, got {v!r}")
    return float(v)


def check_submission(msg: Mapping[str, Any]) -> dict[str, Any]:
    """One submission of the page (`{participant, representation, task?, instrument, values}`) checked against
    its instrument: every item present, none unknown, each in range and on the scale's step."""
    participant = msg.get("participant")
    if not isinstance(participant, str) or not PARTICIPANT.fullmatch(participant):
        raise StudyError(f"participant must be 1-32 letters, digits or '_.-', got {participant!r}")
    representation = msg.get("representation")
    if representation not in REPRESENTATIONS:
        raise StudyError(f"representation must be one of {', '.join(REPRESENTATIONS)}, got {representation!r}")
    task = msg.get("task") or ""
    if task and task not in TASKS:
        raise StudyError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    inst = INSTRUMENTS.get(msg.get("instrument"))  # type: ignore[arg-type]
    if inst is None:
        raise StudyError(f"instrument must be one of {', '.join(INSTRUMENTS)}, got {msg.get('instrument')!r}")
    values = msg.get("values")
    if not isinstance(values, Mapping):
        raise StudyError(f"{inst.name}: values must be a map of item to number")
    names = [i.name for i in inst.items]
    missing = [n for n in names if n not in values]
    unknown = sorted(set(values) - set(names))
    if missing or unknown:
        raise StudyError(f"{inst.name}: " + "; ".join(
            ([f"missing {', '.join(missing)}"] if missing else []) + ([f"unknown {', '.join(map(str, unknown))}"]
                                                                      if unknown else [])))
    out = {}
    for n in names:
        v = _number(values[n], f"{inst.name}.{n}")
        if not inst.lo <= v <= inst.hi:
            raise StudyError(f"{inst.name}.{n}: {v:g} is outside {inst.lo:g}..{inst.hi:g}")
        if inst.step is not None and abs((v - inst.lo) / inst.step - round((v - inst.lo) / inst.step)) > 1e-9:
            raise StudyError(f"{inst.name}.{n}: {v:g} is not on the scale (steps of {inst.step:g} from {inst.lo:g})")
        out[n] = v
    return {"participant": participant, "representation": representation, "task": task, "instrument": inst.name,
            "values": out}


def rows(submission: Mapping[str, Any]) -> list[dict[str, Any]]:
    """A stored submission as export rows: one per measure (item), in the instrument's order."""
    inst = INSTRUMENTS[submission["instrument"]]
    at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(submission["at"]))
    return [{"participant": submission["participant"], "representation": submission["representation"],
             "task": submission.get("task", ""), "instrument": inst.name, "measure": item.name,
             "value": _plain(submission["values"][item.name]), "unit": UNITS.get((inst.name, item.name), inst.unit),
             "recorded_at": at} for item in inst.items]


def _plain(v: float) -> int | float:
    """A value as a person writes it: 55, not 55.0; times keep their decimals."""
    return int(v) if float(v).is_integer() else round(v, 3)


def export_csv(submissions: Iterable[Mapping[str, Any]]) -> str:
    """The CSV text (header first) of every submission, in the order submitted."""
    out = io.StringIO()
    w = csv.DictWriter(out, CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    for s in submissions:
        w.writerows(rows(s))
    return out.getvalue()


def default_path(env: Mapping[str, str] | None = None) -> Path:
    """`$INTAP_DATA/study.jsonl`, INTAP_DATA defaulting to ~/.local/share/intap."""
    env = os.environ if env is None else env
    return Path(env.get("INTAP_DATA") or Path.home() / ".local/share/intap") / "study.jsonl"


class StudyLog:
    """The results file: one JSON line per submission, appended and fsynced; read whole for the export."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.unreadable = 0  # lines skipped by the last read (a write cut by a crash)

    def append(self, submission: Mapping[str, Any]) -> dict[str, Any]:
        """Store a checked submission with the time it came; returns it as stored."""
        stored = {**submission, "at": time.time()}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        line = json.dumps(stored, separators=(",", ":")) + "\n"
        with open(self.path, "ab") as f:
            # a line a crash cut off stays a line of its own (skipped by `read`), not the start of this one
            if f.tell() and not self._ends_with_newline():
                line = "\n" + line
            f.write(line.encode("utf-8"))
            f.flush()
            os.fsync(f.fileno())
        return stored

    def _ends_with_newline(self) -> bool:
        with open(self.path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            return f.read(1) == b"\n"

    def read(self) -> list[dict[str, Any]]:
        """Every submission stored, in order; a line that is not a whole submission is skipped and counted."""
        if not self.path.exists():
            return []
        out, bad = [], 0
        for n, line in enumerate(self.path.read_text(encoding="utf-8").splitlines(), 1):
            if not line.strip():
                continue
            try:
                s = json.loads(line)
                rows(s)  # a submission the export can write
            except (ValueError, KeyError, TypeError):
                bad += 1
                log.warning("%s line %d is not a whole submission (a write cut off?): skipped", self.path, n)
                continue
            out.append(s)
        self.unreadable = bad
        return out

    def csv(self) -> str:
        return export_csv(self.read())

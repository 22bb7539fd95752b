"""Active-learning questions about a stored demonstration: which to ask, and whether one still stands.

Pure rules (no SQL, no network), thesis section 6.3 and issue 8:

- `label`: a contact skill whose segmenter scores (the `scores` map of its `graph/final` Skill) put the top
  two labels less than `ASK_MARGIN` (`shared.skills`, the segmenter's too) apart: "is it Slide or
  Contour?"; the options are the two (three when the third is as close to the top) labels, with their scores.
- `merge`: a short Press (shorter than `SHORT_PRESS_S`) right before a Place, or right before or after
  another contact skill: the over-segmentation of thesis section 3.2. Options "merge" (absorb it into the
  neighbour it belongs to: before a Place the skill before it, as the thesis's relabel + RELOAD; else the
  adjacent contact skill) and "keep".

At most one question per skill (for a short Press that qualifies for both, the merge question: if it was not
meant, which contact skill it is does not matter), ranked by expected benefit, at most `MAX_PER_DEMO` per
demonstration. A question refers to its skill by id; it stands while that skill is in the
graph with the label it was asked about (and, for a merge, its neighbour is still beside it).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from services.graph_store.graph import Graph, new_id
from shared.skills import ASK_MARGIN, CONTACT_SKILLS, DISPLAY_NAMES, PLACE, PRESS, SKILLS

__all__ = ["ASK_MARGIN", "MAX_PER_DEMO", "SHORT_PRESS_S", "Question", "ask", "stands"]
#: a Press shorter than this next to a contact skill or before a Place is asked about. Measured with the
#: default model on simulated demonstrations (stamping and assembly, default and quick teachers, 18
#: forceful set-downs): the set-down Press lasts 0.70-1.30 s, the Press fragment at the start of a Slide
#: 0.66-0.92 s, while a deliberate Press holds its force at least 1 s plus approach and ramp (measured
#: 1.42-2.82 s). Deliberate presses stand between Moves, where no merge question is asked at any length.
SHORT_PRESS_S = 1.5
#: at most this many questions per demonstration (few and timely, issue 8)
MAX_PER_DEMO = 3
#: expected benefit of a merge question: half of the thesis's study participants removed the surplus
#: Press when they noticed it (thesis section 5), so an even chance that the Press was not meant
MERGE_BENEFIT = 0.5
#: the least expected benefit of asking about a skill the segmenter marks unknown (features unlike its training
#: data): its label is a guess whatever its score says
UNKNOWN_BENEFIT = 0.8
MERGE_OPTIONS: tuple[str, ...] = ("merge", "keep")
KINDS: tuple[str, ...] = ("label", "merge")
STATES: tuple[str, ...] = ("open", "answered", "withdrawn")


@dataclass(frozen=True)
class Question:
    """One question about the skill with id `skill_id`; `label` is that skill's label when asked, `into` the
    id of the neighbour a merge absorbs it into (None for label questions)."""

    id: str
    kind: str
    demo_id: str
    skill_id: str
    label: str
    options: tuple[str, ...]
    scores: Mapping[str, float]
    benefit: float
    text: str
    into: str | None = None
    state: str = "open"
    choice: str | None = None
    t_start: float = 0.0
    t_end: float = 0.0

    def to_msg(self, graph: Graph) -> dict[str, Any]:
        """The `graph/questions` payload; `skill_index` is the skill's position now, -1 if it is gone; the span
        is the skill's now (as asked once it is gone)."""
        index = index_of(graph, self.skill_id)
        span = (graph[index].t_start, graph[index].t_end) if index >= 0 else (self.t_start, self.t_end)
        msg: dict[str, Any] = {
            "id": self.id, "kind": self.kind, "skill_index": index, "skill_id": self.skill_id,
            "demo_id": self.demo_id, "options": list(self.options), "scores": dict(self.scores),
            "state": self.state, "text": self.text, "label": self.label, "t_start": span[0], "t_end": span[1],
            "benefit": round(self.benefit, 6),
        }
        if self.choice is not None:
            msg["choice"] = self.choice
        return msg

    def to_row(self) -> dict[str, Any]:
        return {"id": self.id, "kind": self.kind, "demo_id": self.demo_id, "skill_id": self.skill_id,
                "label": self.label, "options": list(self.options), "scores": dict(self.scores),
                "benefit": self.benefit, "text": self.text, "into": self.into, "state": self.state,
                "choice": self.choice, "t_start": self.t_start, "t_end": self.t_end}

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> Question:
        return cls(row["id"], row["kind"], row["demo_id"], row["skill_id"], row["label"], tuple(row["options"]),
                   dict(row["scores"]), float(row["benefit"]), row["text"], row["into"], row["state"],
                   row["choice"], float(row["t_start"]), float(row["t_end"]))


def index_of(graph: Graph, skill_id: str) -> int:
    """The position of the skill with this id, -1 if none."""
    return next((i for i, s in enumerate(graph) if s.id == skill_id), -1)


def clean_scores(value: Any) -> dict[str, float]:
    """The skill-id -> score entries of a Skill's `scores` that are usable (known label, finite, 0..1)."""
    if not isinstance(value, Mapping):
        return {}
    out = {}
    for k, v in value.items():
        if k in SKILLS and isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) \
                and 0.0 <= v <= 1.0:
            out[k] = float(v)
    return out


def _name(label: str) -> str:
    return DISPLAY_NAMES.get(label, label)


def label_question(skill: Mapping[str, Any], margin: float = ASK_MARGIN) -> tuple[tuple[str, ...], dict[str, float],
                                                                                    float] | None:
    """(options, their scores, expected benefit) if the contact skill's top two scores are closer than
    `margin`; the benefit is the chance the top label is wrong (1 - top score)."""
    if skill["label"] not in CONTACT_SKILLS:
        return None
    scores = clean_scores(skill.get("scores"))
    ranked = sorted(scores.items(), key=lambda kv: (-kv[1], SKILLS.index(kv[0])))
    if skill.get("unknown") is True and len(ranked) >= 2:
        # unlike the training data: the scores mean little, so the three best are offered whatever their margin
        chosen = ranked[:3]
        return tuple(k for k, _ in chosen), dict(chosen), max(UNKNOWN_BENEFIT, 1.0 - float(skill.get("score", 0.0)))
    if len(ranked) < 2 or ranked[0][1] - ranked[1][1] >= margin:
        return None
    chosen = ranked[:2] + [kv for kv in ranked[2:3] if ranked[0][1] - kv[1] < margin]
    return tuple(k for k, _ in chosen), dict(chosen), max(0.0, min(1.0, 1.0 - ranked[0][1]))


def merge_target(labels: Sequence[str], durations: Sequence[float], i: int) -> int | None:
    """The neighbour a short Press at `i` belongs to, or None if it is not asked about: before a Place the
    skill before it (the thesis's surplus Press of a forceful set-down); else the next contact skill (the
    over-segmentation happens most often at the start of a contact skill, thesis section 3.2), else the
    previous one."""
    if labels[i] != PRESS or not durations[i] < SHORT_PRESS_S:
        return None
    before = i - 1 if i > 0 else None
    after = i + 1 if i + 1 < len(labels) else None
    if after is not None and labels[after] == PLACE:
        return before
    if after is not None and labels[after] in CONTACT_SKILLS:
        return after
    if before is not None and labels[before] in CONTACT_SKILLS:
        return before
    return None


def merge_text(labels: Sequence[str], i: int, into: int) -> str:
    where = "before" if into > i or (i + 1 < len(labels) and labels[i + 1] == PLACE) else "after"
    other = labels[i + 1] if where == "before" else labels[i - 1]
    return (f"Was the short Press {where} {_name(other)} meant? Merge it into {_name(labels[into])}?")


def ask(skills: Sequence[Mapping[str, Any]], demo_id: str, margin: float = ASK_MARGIN, cap: int = MAX_PER_DEMO,
        make_id: Callable[[], str] = new_id) -> list[Question]:
    """The questions about one appended demonstration. `skills`: its Skills in order, each with the stored
    `id`, `label`, `t_start`, `t_end` and, from the segmenter, optional `scores`. At most one per skill
    (a merge before a label question), the `cap` of highest expected benefit, in time order."""
    labels = [s["label"] for s in skills]
    durations = [float(s["t_end"]) - float(s["t_start"]) for s in skills]
    found: list[Question] = []
    for i, s in enumerate(skills):
        candidates = []
        into = merge_target(labels, durations, i)
        if into is not None:
            own = clean_scores(s.get("scores")).get(PRESS, 1.0 - MERGE_BENEFIT)
            candidates.append(Question("", "merge", demo_id, s["id"], s["label"], MERGE_OPTIONS,
                                       {"merge": round(1.0 - own, 6), "keep": round(own, 6)}, MERGE_BENEFIT,
                                       merge_text(labels, i, into), into=skills[into]["id"]))
        asked = label_question(s, margin)
        if asked is not None:
            options, scores, benefit = asked
            text = f"Was this {' or '.join(map(_name, options))}? " + ", ".join(
                f"{_name(k)} {v:.2f}" for k, v in scores.items())
            if s.get("unknown") is True:
                text = f"This part is unlike what the robot learnt from: was it {' or '.join(map(_name, options))}?"
            candidates.append(Question("", "label", demo_id, s["id"], s["label"], options, scores, benefit,
                                       text))
        if candidates:  # the merge question first: if the Press was not meant, its kind does not matter
            found.append(replace(candidates[0], t_start=float(s["t_start"]), t_end=float(s["t_end"])))
    kept = sorted(sorted(found, key=lambda q: -q.benefit)[:max(0, cap)], key=lambda q: q.t_start)
    return [replace(q, id=make_id()) for q in kept]


def stands(q: Question, graph: Graph) -> bool:
    """Whether an open question still applies: its skill is there with the label asked about, and a merge's
    neighbour is still beside it."""
    i = index_of(graph, q.skill_id)
    if i < 0 or graph[i].label != q.label:
        return False
    if q.kind == "merge":
        return any(0 <= j < len(graph) and graph[j].id == q.into for j in (i - 1, i + 1))
    return True

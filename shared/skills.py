"""The skill vocabulary (ARCHITECTURE.md section 4, thesis table 3.1) and the colours people see."""

from __future__ import annotations

import math
from dataclasses import dataclass

MOVE = "move"
PICK = "pick"
PLACE = "place"
CLOSE_GRIPPER = "close_gripper"
OPEN_GRIPPER = "open_gripper"
PRESS = "press"
SLIDE = "slide"
CONTOUR = "contour"
PEG_IN_HOLE = "peg_in_hole"
USER = "user"
#: the semantic segmentation's general contact class (thesis table 3.2), never stored in a graph
CONTACT = "contact"

#: every skill id, in the thesis's confusion-matrix order (fig. 3.9)
SKILLS: tuple[str, ...] = (
    MOVE, PRESS, SLIDE, CONTOUR, PEG_IN_HOLE, USER, PICK, PLACE, OPEN_GRIPPER, CLOSE_GRIPPER,
)
CONTACT_SKILLS: tuple[str, ...] = (PRESS, SLIDE, CONTOUR, PEG_IN_HOLE, USER)
GRIPPER_SKILLS: tuple[str, ...] = (PICK, PLACE, OPEN_GRIPPER, CLOSE_GRIPPER)
#: the classes the data-driven SVMs learn (thesis section 3.1.2)
DATA_DRIVEN_CLASSES: tuple[str, ...] = (MOVE, *CONTACT_SKILLS)

DISPLAY_NAMES: dict[str, str] = {
    MOVE: "Move",
    PICK: "Pick",
    PLACE: "Place",
    CLOSE_GRIPPER: "Close Gripper",
    OPEN_GRIPPER: "Open Gripper",
    PRESS: "Press",
    SLIDE: "Slide",
    CONTOUR: "Contour",
    PEG_IN_HOLE: "Peg-in-hole",
    USER: "User Interaction",
    CONTACT: "Contact",
}

#: RGB colours after the thesis figures 3.2-3.7 (Move light green, Peg-in-hole dark green, Press yellow,
#: Slide dark blue, User cyan, Pick pink, Close Gripper red, general contact black); the thesis gives
#: none for Contour, Place and Open Gripper, so those are chosen to stay distinct.
COLOURS: dict[str, tuple[int, int, int]] = {
    MOVE: (144, 238, 144),
    PEG_IN_HOLE: (0, 100, 0),
    PRESS: (240, 200, 0),
    SLIDE: (0, 0, 139),
    CONTOUR: (255, 127, 14),
    USER: (0, 200, 220),
    PICK: (255, 105, 180),
    PLACE: (199, 21, 133),
    OPEN_GRIPPER: (148, 103, 189),
    CLOSE_GRIPPER: (214, 39, 40),
    CONTACT: (0, 0, 0),
}

#: node status -> colour on the page (thesis section 4.1, fig. 4.3); "executing" is the red of section 4.2
STATUS_COLOURS: dict[str, tuple[int, int, int]] = {
    "predicting": (250, 215, 50),
    "preliminary": (90, 190, 90),
    "final": (64, 224, 208),
    "executing": (220, 40, 40),
}
STATUSES: tuple[str, ...] = ("predicting", "preliminary", "final")


def is_contact(label: str) -> bool:
    """True for the contact skills and the semantic segmentation's general contact class."""
    return label in CONTACT_SKILLS or label == CONTACT


#: what the robot does when it executes each skill, in words for the person (the executor's rule:
#: services/executor/learning.skill_kind and GRIPPER_COMMAND). A skill is executed by its label, so a relabel
#: between two labels with different entries here changes the robot's motion, not only its meaning: the page
#: says so before it is applied (docs/contract-extensions.md "Relabelling")
_PATH = "follows the taught path"
EXECUTION: dict[str, str] = {
    MOVE: _PATH,
    **{s: f"{_PATH} and pushes as taught" for s in CONTACT_SKILLS},
    # a User Interaction is the person's: the robot hands itself over where it began (services/executor)
    USER: "goes to where the skill began, then holds softly and waits for the person to guide it and say done",
    PICK: f"{_PATH}, then closes the gripper", CLOSE_GRIPPER: f"{_PATH}, then closes the gripper",
    PLACE: f"{_PATH}, then opens the gripper", OPEN_GRIPPER: f"{_PATH}, then opens the gripper",
}


def execution_change(old: str, new: str) -> str | None:
    """What a relabel from `old` to `new` changes in what the robot does, in words; None: only the meaning."""
    if EXECUTION[old] == EXECUTION[new]:
        return None
    return (f"as {DISPLAY_NAMES[new]} the robot {EXECUTION[new]}; as {DISPLAY_NAMES[old]} it "
            f"{EXECUTION[old]}")


def _spelling(text: str) -> str:
    return "".join(c for c in text.lower() if c.isalnum())


#: every way a person writes a skill (its id or its display name; case, spaces, "-" and "_" aside) -> its id
_SPELLINGS: dict[str, str] = {**{_spelling(s): s for s in SKILLS},
                              **{_spelling(DISPLAY_NAMES[s]): s for s in SKILLS}, "userinteraction": USER}


def label_from_text(text: object) -> str:
    """The skill id a person means: an id (`peg_in_hole`) or a display name as `intap graph show` and the page
    print it (`Peg-in-hole`, `Open Gripper`), in any case; ValueError naming both forms otherwise."""
    if isinstance(text, str) and text in SKILLS:
        return text
    found = _SPELLINGS.get(_spelling(text)) if isinstance(text, str) else None
    if found is None:
        raise ValueError(f"unknown skill {text!r}; expected one of: "
                         + ", ".join(f"{s} ({DISPLAY_NAMES[s]})" for s in SKILLS))
    return found


def skill_number(index: int) -> int:
    """The number people read for the skill at the 0-based position `index` (the payloads' `index`): the CLI,
    the messages, the page and the viewer all number skills from 1."""
    return index + 1


def skill_index(number: int) -> int:
    """The 0-based position of the skill people call `number` (from 1)."""
    return number - 1


def skill_ref(index: int, label: str, detail: str = "") -> str:
    """"skill 3 (Press)" or "skill 3 (Press, transition)": how a message names the skill at the 0-based
    position `index`."""
    return f"skill {skill_number(index)} ({DISPLAY_NAMES.get(label, label)}{', ' + detail if detail else ''})"


def check_label(label: object) -> str:
    """Return `label` if it is a skill id, else raise ValueError naming the valid ids."""
    if not isinstance(label, str) or label not in SKILLS:
        raise ValueError(f"unknown skill {label!r}; expected one of: {', '.join(SKILLS)}")
    return label


# ---- questions: when the segmenter's scores leave a contact skill's label open (issue 8) ------------------
#: ask about a contact skill when its top two scores are closer than this (the segmenter's `is_ambiguous`, the
#: graph store's label questions). Chosen with the segmenter's `margin_table` on the 270 held-out contact skills
#: its `TEMPERATURE` was fitted on, 19 % of them mislabelled (51): below 0.3 are 5 % of
#: them (14, 0.35 per demonstration), 71 % of those mislabelled; widening to 0.5 adds 14 questions of which 36 %
#: fix a label, to 0.7 another 63 at 25 %, no better than asking at random. Few questions, most of them useful;
#: the confident errors left are mostly a Press found within a Slide or Peg-in-hole (merge questions).
ASK_MARGIN = 0.3


# ---- parameters: what shapes a skill's execution, set by hand (issue 21) ----------------------------------
#: the largest push a parameter may ask for (N); the executor's contact-force limit (48 N) applies on top
MAX_PARAM_FORCE_N = 40.0


@dataclass(frozen=True)
class Parameter:
    """One parameter of a skill: a number in [lo, hi] or a 3-vector (each component in [lo, hi]; `unit`: a
    direction, normalised)."""

    name: str
    kind: str  # "number" / "vector"
    unit: str  # for people: "m", "N", "s"
    lo: float
    hi: float
    text: str
    direction: bool = False

    def check(self, value: object) -> float | tuple[float, float, float]:
        """The value, checked and normalised; ValueError saying what is wrong and what is allowed."""
        if self.kind == "number":
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{self.name} must be a number ({self.unit}), got {value!r}")
            if not self.lo <= value <= self.hi:
                raise ValueError(f"{self.name} {value:g} {self.unit} is outside {self.lo:g}..{self.hi:g} {self.unit}"
                                 f" ({self.text})")
            return float(value)
        if (not isinstance(value, list | tuple) or len(value) != 3
                or any(isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) for x in value)):
            raise ValueError(f"{self.name} must be three numbers [x, y, z] ({self.unit}), got {value!r}")
        if self.direction:
            norm = math.sqrt(sum(float(x) ** 2 for x in value))
            if norm < 1e-6:
                raise ValueError(f"{self.name} must not be zero: it is a direction")
            return tuple(float(x) / norm for x in value)  # type: ignore[return-value]
        if any(not self.lo <= x <= self.hi for x in value):
            raise ValueError(f"{self.name} {list(value)} {self.unit} is outside {self.lo:g}..{self.hi:g} {self.unit} "
                             f"per axis ({self.text})")
        return tuple(float(x) for x in value)  # type: ignore[return-value]


_TARGET = Parameter("target", "vector", "m", -2.0, 2.0, "where the tool goes, in the robot's base frame; the "
                    "executor's workspace box applies on top")
_DURATION = Parameter("duration", "number", "s", 0.1, 120.0, "how long the skill takes; for a Move without "
                      "target: a wait in place")
_FORCE = Parameter("force", "number", "N", 0.5, MAX_PARAM_FORCE_N, "the push on the surface")
_DIRECTION = Parameter("direction", "vector", "", -1.0, 1.0, "where the push points, base frame (default down)",
                       direction=True)
_DEPTH = Parameter("depth", "number", "m", 0.0, 0.2, "how deep the peg goes past where it touches")
_TIMEOUT = Parameter("timeout", "number", "s", 1.0, 600.0, "how long the robot waits for the person")

#: the parameters of each skill (a taught skill is learned from its demonstration; a parameter set by hand
#: replaces what was learned, and an inserted skill runs from its parameters alone)
PARAMETERS: dict[str, dict[str, Parameter]] = {
    MOVE: {p.name: p for p in (_TARGET, _DURATION)},
    PICK: {p.name: p for p in (_TARGET, _DURATION)},
    PLACE: {p.name: p for p in (_TARGET, _DURATION)},
    OPEN_GRIPPER: {p.name: p for p in (_DURATION,)},
    CLOSE_GRIPPER: {p.name: p for p in (_DURATION,)},
    PRESS: {p.name: p for p in (_TARGET, _FORCE, _DIRECTION, _DURATION)},
    SLIDE: {p.name: p for p in (_FORCE, _DURATION)},
    CONTOUR: {p.name: p for p in (_FORCE, _DURATION)},
    PEG_IN_HOLE: {p.name: p for p in (_DEPTH, _DURATION)},
    USER: {p.name: p for p in (_TIMEOUT,)},
}


def check_parameter(label: str, name: object, value: object) -> float | tuple[float, float, float]:
    """`value` of parameter `name` of a `label` skill, checked (ValueError naming the skill's parameters)."""
    known = PARAMETERS.get(label, {})
    if name not in known:
        names = ", ".join(known) or "none"
        raise ValueError(f"{DISPLAY_NAMES.get(label, label)} has no parameter {name!r}; its parameters: {names}")
    return known[name].check(value)  # type: ignore[index]

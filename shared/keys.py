"""Zenoh key expressions of the contract (ARCHITECTURE.md section 3), relative to the cell namespace."""

from __future__ import annotations

DEFAULT_NAMESPACE = "intap/cell0"
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"

ROBOT_FT = "robot/ft"
ROBOT_GRIPPER = "robot/gripper"
ROBOT_POSE = "robot/pose"
ROBOT_TOOL = "robot/tool"
ROBOT_CMD = "robot/cmd"
TEACH_PEDAL = "teach/pedal"
TEACH_STATE = "teach/state"
GRAPH_PRELIMINARY = "graph/preliminary"
GRAPH_FINAL = "graph/final"
GRAPH_CURRENT = "graph/current"
GRAPH_EDIT = "graph/edit"  # graph/edit/<op>
GRAPH_QUESTIONS = "graph/questions"
GRAPH_ANSWER = "graph/answer"  # graph/answer/<id>
GRAPH_LABELLED = "graph/labelled"
#: the time-line view of a stored demonstration (issue 24): its keyframes, queryable on the graph store
GRAPH_KEYFRAMES = "graph/keyframes"
SKILLS = "skills"  # skills/<index>
EXECUTOR_RUN = "executor/run"
EXECUTOR_STOP = "executor/stop"
#: the person is done with a User Interaction hand-over (as the teach pedal is): the run goes on
EXECUTOR_CONTINUE = "executor/continue"
EXECUTOR_STATUS = "executor/status"
SIM_TRUTH = "sim/truth"
SIM_TEACHER = "sim/teacher"
TOOL_CURRENT = "tool/current"  # the tool estimator's queryables
TOOL_CALIBRATE = "tool/calibrate"
TOOL_NAME = "tool/name"
SERVICE = "service"  # service/<name> liveliness, service/<name>/health queryable
#: operator/<id> liveliness: the client (intap run, the page) that commands a run holds it; when it goes, the
#: robot holds (the dead-man of ARCHITECTURE.md section 9)
OPERATOR = "operator"
#: teach/samples/<service> queryable: the raw samples a service holds of the demonstration in progress (the store,
#: the segmenter), for a service that joined it late (shared.demo_samples)
TEACH_SAMPLES = "teach/samples"

#: the streams a recording holds, in the order they are written
RECORDED_KEYS: tuple[str, ...] = (
    ROBOT_FT, ROBOT_GRIPPER, ROBOT_POSE, ROBOT_TOOL, TEACH_PEDAL, TEACH_STATE, SIM_TRUTH, ROBOT_CMD,
    EXECUTOR_STATUS,
)


def edit(op: str) -> str:
    return f"{GRAPH_EDIT}/{op}"


def skill(index: int) -> str:
    return f"{SKILLS}/{index}"


def answer(question_id: str) -> str:
    return f"{GRAPH_ANSWER}/{question_id}"


def service_token(name: str) -> str:
    return f"{SERVICE}/{name}"


def service_health(name: str) -> str:
    return f"{SERVICE}/{name}/health"


def teach_samples(service: str) -> str:
    return f"{TEACH_SAMPLES}/{service}"


def operator_token(operator_id: str) -> str:
    return f"{OPERATOR}/{operator_id}"


#: the JSON mirror of the key space: `json/<key>` carries the JSON text of each payload published on `<key>`
#: (shared.service.JsonMirror), for generic tools that print `sample.payload.to_string()`
JSON_MIRROR = "json"


def json_mirror(key: str) -> str:
    return f"{JSON_MIRROR}/{key}"

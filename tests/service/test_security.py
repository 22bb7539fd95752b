"""Security over real Zenoh sessions on loopback, with the SHIPPED router configs (deploy/zenoh/, docs/security.md).

Each router is deploy/zenoh/router.json5 (usrpwd) or router-tls.json5 (mutual TLS), changed only in its port and
the folder of its secrets, which scripts/make-certs.sh makes once per test session; every client logs in through
`SessionSettings(user=..., secrets=...)`. `PUTS` and `QUERIES` below are the intended policy, written apart from
the config: the matrix tests try every identity on every key and compare what was delivered with the policy.
`unauthorised` counts deliveries the policy does not allow (goal 0); `-s` prints the counts. The ROS 2 side
(rmw_zenoh's keys at the root, outside the cell) is tried the same way, and the bridge between the two runs as a
real `intap ros-bridge` under both routers.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from shared import keys
from shared.service import RemoteError, alive_services, call, hold_operator_token
from shared.session import SessionSettings, build_config, open_session, router_settings
from tests.conftest import REPO, free_port, serving

MAKE_CERTS = REPO / "scripts/make-certs.sh"
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make test secrets")

OPERATORS = frozenset({"gui", "operator"})
SERVICES = ("sim", "segmenter", "graph-store", "tool-estimator", "executor", "viewer", "gui", "ros-bridge")
IDENTITIES = (*SERVICES, "operator")
#: the ROS 2 side: the robot's own nodes (on rmw_zenoh) log in as `ros`, a node of domain 0 only
ROS_NODES = frozenset({"ros", "ros-bridge"})
EVERYONE = frozenset(IDENTITIES)
EDIT_OPS = ("relabel", "delete_from", "merge", "clear", "remove", "insert", "undo", "redo")

#: the robot's streams: the simulator (or a driver as `robot`), or a ROS 2 robot through the bridge
ROBOT = frozenset({"sim", "ros-bridge"})
#: key -> the identities that may put it (everything else is only read)
OWN_PUTS: dict[str, frozenset[str]] = {
    keys.ROBOT_CMD: frozenset({"executor"}),
    keys.ROBOT_FT: ROBOT, keys.ROBOT_GRIPPER: ROBOT, keys.ROBOT_POSE: ROBOT,
    keys.ROBOT_TOOL: frozenset({"sim", "tool-estimator"}),
    keys.TEACH_PEDAL: frozenset({"sim"}) | OPERATORS, keys.TEACH_STATE: ROBOT,
    keys.SIM_TRUTH: frozenset({"sim"}),
    keys.GRAPH_PRELIMINARY: frozenset({"segmenter"}), keys.GRAPH_FINAL: frozenset({"segmenter"}),
    keys.GRAPH_CURRENT: frozenset({"graph-store"}), keys.GRAPH_QUESTIONS: frozenset({"graph-store"}),
    "graph/labelled": frozenset({"graph-store"}),
    keys.EXECUTOR_STATUS: frozenset({"executor"}),
}
#: and each publisher's JSON mirror `json/<key>` (shared/service.py), by the same identities
PUTS = {**OWN_PUTS, **{keys.json_mirror(k): whos for k, whos in OWN_PUTS.items()}}
#: key -> (the identity that serves it, the identities that may query it)
QUERIES: dict[str, tuple[str, frozenset[str]]] = {
    keys.EXECUTOR_RUN: ("executor", OPERATORS), keys.EXECUTOR_STOP: ("executor", OPERATORS),
    "executor/continue": ("executor", OPERATORS),
    **{keys.edit(op): ("graph-store", OPERATORS) for op in EDIT_OPS},
    keys.answer("q1"): ("graph-store", OPERATORS),
    keys.SIM_TEACHER: ("sim", OPERATORS),
    "tool/calibrate": ("tool-estimator", OPERATORS), "tool/name": ("tool-estimator", OPERATORS),
    keys.GRAPH_CURRENT: ("graph-store", EVERYONE), keys.GRAPH_QUESTIONS: ("graph-store", EVERYONE),
    keys.skill(0): ("graph-store", EVERYONE), "tool/current": ("tool-estimator", EVERYONE),
    keys.GRAPH_KEYFRAMES: ("graph-store", EVERYONE),  # the time-line view of a stored demonstration
    **{keys.service_health(n): (n, EVERYONE) for n in SERVICES},
    keys.service_health("robot"): ("ros-bridge", EVERYONE),  # the robot the bridge stands for (`--robot robot`)
    # the raw samples of a demonstration in progress, for a service that joined it late (as readable as the streams)
    keys.teach_samples("graph-store"): ("graph-store", EVERYONE),
    keys.teach_samples("segmenter"): ("segmenter", EVERYONE),
}
#: queries no one may make: wildcards that would reach protected queryables
WILD_QUERIES = ("**", "executor/*", "graph/edit/**", "*/*", "sim/**")
#: puts no one may make: wildcards over protected keys
WILD_PUTS = ("robot/*", "**", "*/cmd")
SETTLE_S = 0.8  # time for the last sample to arrive after the last put
QUERY_TIMEOUT_S = 3.0


def delivered_eventually(sender: zenoh.Session, key: str, payload: bytes, got: list[Any], timeout: float = 8.0) -> bool:
    """A positive control: put `payload` until it is in `got`, so a later silence means denial, not a slow link."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        sender.put(key, payload)
        wait = time.monotonic() + 0.3
        while time.monotonic() < wait:
            if payload in got:
                return True
            time.sleep(0.02)
    return False


def eventually(read: Any, want: Any, timeout: float = 8.0) -> Any:
    """`read()` until it equals `want` or the time is up; returns the last value."""
    end = time.monotonic() + timeout
    value = read()
    while value != want and time.monotonic() < end:
        time.sleep(0.2)
        value = read()
    return value


def report(what: str, delivered: int, attempts: int) -> None:
    print(f"\nSECURITY {what}: unauthorised deliveries {delivered} of {attempts} unauthorised attempts")


# ---- secrets and routers ---------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def secrets(tmp_path_factory) -> dict[str, Path]:
    """The cell's secrets (every identity, passwords too) and a foreign CA's, made by the shipped script."""
    base = tmp_path_factory.mktemp("secrets")
    out = {"good": base / "good", "foreign": base / "foreign"}
    for args in ([str(MAKE_CERTS), "-o", str(out["good"]), "--passwords"],
                 [str(MAKE_CERTS), "-o", str(out["foreign"]), "--passwords", "executor", "operator"]):
        subprocess.run(args, check=True, capture_output=True, timeout=60)
    return out


def shipped_router_file(name: str, folder: Path, tmp: Path) -> Path:
    """deploy/zenoh/<name>.json5 with its secrets in `folder` (nothing else changed; the port is set at open)."""
    text = (REPO / "deploy/zenoh" / f"{name}.json5").read_text()
    assert text.count('"secrets/') >= 1
    path = tmp / f"{name}.json5"
    path.write_text(text.replace('"secrets/', f'"{folder}/'))
    return path


@contextlib.contextmanager
def shipped_router(name: str, folder: Path, tmp: Path) -> Iterator[str]:
    scheme = "tls" if name == "router-tls" else "tcp"
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    with open_session(router_settings([endpoint], config_file=str(shipped_router_file(name, folder, tmp)))):
        yield endpoint


def login(endpoint: str, user: str | None, folder: Path | None, mode: str = "client") -> zenoh.Session:
    return open_session(SessionSettings(mode=mode, connect=[endpoint], user=user,
                                        secrets=str(folder) if folder else None))


@pytest.fixture(params=["router", "router-tls"])
def cell(request, secrets, tmp_path) -> Iterator[tuple[str, str]]:
    """A shipped router; yields (its name, its endpoint)."""
    with shipped_router(request.param, secrets["good"], tmp_path) as endpoint:
        yield request.param, endpoint


@contextlib.contextmanager
def sessions(endpoint: str, folder: Path, names: list[str]) -> Iterator[list[zenoh.Session]]:
    with contextlib.ExitStack() as stack:
        yield [stack.enter_context(login(endpoint, n, folder)) for n in names]


# ---- the policy, key by key ------------------------------------------------------------------------------------
@pytest.mark.slow
def test_every_identity_puts_only_what_it_may(cell, secrets):
    _, endpoint = cell
    got: list[tuple[str, str]] = []
    with sessions(endpoint, secrets["good"], ["viewer", *IDENTITIES]) as (listener, *senders):
        payloads: list[str] = []

        def on_sample(sample: zenoh.Sample) -> None:
            payloads.append(sample.payload.to_bytes().decode())
            got.append((str(sample.key_expr).removeprefix(keys.DEFAULT_NAMESPACE + "/"), payloads[-1]))
        sub = listener.declare_subscriber("**", on_sample)
        assert delivered_eventually(senders[IDENTITIES.index("executor")], keys.ROBOT_CMD, "probe", payloads)
        expected = {(key, who) for key, whos in PUTS.items() for who in whos}
        for _ in range(3):  # a loaded machine may be slow: rounds until every allowed put has arrived
            for who, s in zip(IDENTITIES, senders, strict=True):
                for key in (*PUTS, *WILD_PUTS):
                    s.put(key, who)
            end = time.monotonic() + 3
            while not expected <= set(got) and time.monotonic() < end:
                time.sleep(0.05)
            if expected <= set(got):
                break
        time.sleep(SETTLE_S)
        sub.undeclare()
    delivered = set(got) - {(keys.ROBOT_CMD, "probe")}
    unauthorised = delivered - expected
    report(f"puts via {cell[0]}", len(unauthorised), len(IDENTITIES) * (len(PUTS) + len(WILD_PUTS)) - len(expected))
    assert unauthorised == set(), "delivered though not allowed"
    assert expected - delivered == set(), "allowed but not delivered"


@pytest.mark.slow
def test_every_identity_queries_only_what_it_may_and_no_one_else_answers(cell, secrets):
    """Real servers answer their keys; viewer and operator also serve every key (spoofing) and must never be heard.

    Liveliness: each service declares its own token; the viewer also declares the token of a robot driver (which
    is not running): no one may see it. Every identity declares an operator token `operator/<identity>`: only
    the operators' (gui, operator) are seen, so no one else can keep a run's dead-man alive.
    """
    _, endpoint = cell
    seen: list[tuple[str, str]] = []  # (key, querier) as seen by a server

    def serve(session: zenoh.Session, who: str, key: str) -> Any:
        def on_query(q: zenoh.Query) -> None:
            seen.append((key, q.payload.to_bytes().decode() if q.payload is not None else "?"))
            q.reply(q.key_expr, who)
        return session.declare_queryable(key, on_query)

    servers = sorted({who for who, _ in QUERIES.values()})
    with sessions(endpoint, secrets["good"], [*servers, "viewer", "operator", *IDENTITIES]) as all_sessions:
        by_server = dict(zip(servers, all_sessions, strict=False))
        spoofers = {"viewer": all_sessions[len(servers)], "operator": all_sessions[len(servers) + 1]}
        queriers = dict(zip(IDENTITIES, all_sessions[len(servers) + 2:], strict=True))
        declared = [serve(by_server[who], who, key) for key, (who, _) in QUERIES.items()]
        declared += [serve(s, f"spoof-{n}", key) for n, s in spoofers.items() for key, (who, _) in QUERIES.items()
                     if who != n]
        n_spoofs = len(declared) - len(QUERIES)
        declared += [by_server[n].liveliness().declare_token(keys.service_token(n)) for n in servers]
        declared.append(spoofers["viewer"].liveliness().declare_token(keys.service_token("robot")))
        declared += [s.liveliness().declare_token(keys.operator_token(who)) for who, s in queriers.items()]
        time.sleep(0.5)
        pending = [(who, key, s.get(key, payload=who, timeout=QUERY_TIMEOUT_S))
                   for who, s in queriers.items() for key in (*QUERIES, *WILD_QUERIES)]
        answers = {(who, key): sorted(r.ok.payload.to_bytes().decode() for r in replies if r.ok is not None)
                   for who, key, replies in pending}
        alive = eventually(lambda: alive_services(queriers["operator"]), servers)
        operators = eventually(lambda: _alive_operators(by_server["executor"]), sorted(OPERATORS))
        for d in declared:
            d.undeclare()
    allowed = {(key, who) for key, (_, whos) in QUERIES.items() for who in whos}
    unauthorised = set(seen) - allowed
    spoofed = {k: v for k, v in answers.items() if any(a.startswith("spoof") for a in v)}
    attempts = len(IDENTITIES) * (len(QUERIES) + len(WILD_QUERIES)) - len(allowed)
    report(f"queries via {cell[0]}", len(unauthorised), attempts)
    report(f"spoofed queryables and liveliness token via {cell[0]}", len(spoofed) + ("robot" in alive),
           n_spoofs + 1)
    assert unauthorised == set(), "queries delivered though not allowed"
    assert spoofed == {}, "a reply from an identity that does not serve the key"
    for (who, key), got in answers.items():
        want = [QUERIES[key][0]] if (key, who) in allowed else []
        assert got == want, (who, key)
    assert alive == servers, "only real services' own tokens are seen"
    report(f"operator tokens of non-operators via {cell[0]}", len(set(operators) - OPERATORS),
           len(IDENTITIES) - len(OPERATORS))
    assert operators == sorted(OPERATORS), "only operators' operator tokens are seen"


def _alive_operators(session: zenoh.Session) -> list[str]:
    return sorted({str(r.ok.key_expr).rsplit("/", 1)[-1]
                   for r in session.liveliness().get(f"{keys.OPERATOR}/*", timeout=1.0) if r.ok is not None})


@pytest.mark.slow
def test_the_access_control_sees_full_keys_so_another_cell_is_denied(secrets, tmp_path):
    """The router sees a session's namespace as part of the key: the shipped rules are for intap/cell0 only."""
    with shipped_router("router", secrets["good"], tmp_path) as endpoint:
        def as_(user: str, namespace: str) -> SessionSettings:
            return SessionSettings(mode="client", connect=[endpoint], user=user, secrets=str(secrets["good"]),
                                   namespace=namespace)
        got: dict[str, list[bytes]] = {"intap/cell1": [], "": []}
        with open_session(as_("viewer", "intap/cell1")) as cell1, open_session(as_("viewer", "")) as raw, \
                open_session(as_("executor", "intap/cell1")) as ex1, open_session(as_("executor", "")) as ex_raw:
            cell1.declare_subscriber(keys.ROBOT_CMD, lambda x: got["intap/cell1"].append(x.payload.to_bytes()))
            raw.declare_subscriber(f"{keys.DEFAULT_NAMESPACE}/{keys.ROBOT_CMD}",
                                   lambda x: got[""].append(x.payload.to_bytes()))
            assert delivered_eventually(ex_raw, f"{keys.DEFAULT_NAMESPACE}/{keys.ROBOT_CMD}", b"full key", got[""])
            ex1.put(keys.ROBOT_CMD, b"cell1")
            time.sleep(SETTLE_S)
    assert got["intap/cell1"] == [] and set(got[""]) == {b"full key"}


# ---- the ROS 2 side ----------------------------------------------------------------------------------------------
#: rmw_zenoh's keys of domain 0 (services/ros_bridge/rmw.py): a command topic, a ROS service, a TRANSIENT_LOCAL topic
ROS_CMD = "0/cartesian_compliance_controller/target_frame/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_x"
ROS_SERVICE = "0/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/RIHS01_x"
ROS_STATIC = "0/tf_static/tf2_msgs::msg::dds_::TFMessage_/RIHS01_x"


def raw_login(endpoint: str, user: str, folder: Path, timestamping: bool = False) -> zenoh.Session:
    """A session without the cell's namespace, as the bridge's ROS side and rmw_zenoh's nodes have."""
    conf = build_config(SessionSettings(mode="client", connect=[endpoint], user=user, secrets=str(folder),
                                        namespace=""))
    if timestamping:  # zenoh-ext's advanced publisher needs it (rmw_zenoh's config enables it)
        conf.insert_json5("timestamping", json.dumps({"enabled": True}))
    return zenoh.open(conf)


@pytest.mark.slow
def test_only_ros_nodes_and_the_bridge_are_on_the_ros_side_and_ros_nodes_reach_nothing_of_the_cell(cell, secrets):
    """ROS 2 keys lie at the root, outside the cell: only `ros` (the robot's nodes) and `ros-bridge` may put,
    subscribe, serve, query, use advanced publishers' caches and hold graph tokens there (domain 0 only). No InTAP
    identity reaches the robot's ROS topics (the executor moves it through robot/cmd and the bridge only); `ros`
    reaches nothing of the cell, not even to read."""
    from zenoh.ext import CacheConfig, HistoryConfig, declare_advanced_publisher, declare_advanced_subscriber

    name, endpoint = cell
    good = secrets["good"]
    everyone = (*IDENTITIES, "ros")
    got: list[str] = []
    other_domain: list[str] = []
    served: list[str] = []
    with contextlib.ExitStack() as stack:
        listener = stack.enter_context(raw_login(endpoint, "ros", good, timestamping=True))
        s = {who: stack.enter_context(raw_login(endpoint, who, good)) for who in everyone}
        declared = [listener.declare_subscriber("0/**", lambda x: got.append(x.payload.to_bytes().decode())),
                    # domain 1 has no rule: neither this subscription nor a put there passes
                    listener.declare_subscriber("1/**", lambda x: other_domain.append(x.payload.to_bytes().decode()))]
        declared.append(listener.declare_queryable(ROS_SERVICE, lambda q: (
            served.append(q.payload.to_bytes().decode()), q.reply(q.key_expr, b"3"))))
        cache = declare_advanced_publisher(listener, ROS_STATIC, cache=CacheConfig(max_samples=1),
                                           publisher_detection=True)
        declared.append(cache)
        cache.put(b"static")
        assert delivered_eventually(s["ros"], ROS_CMD, "probe", got)
        for who, session in s.items():
            session.put(ROS_CMD, who)
            session.put(ROS_CMD.replace("0/", "1/", 1), who)  # domain 1: no rule
        tokens = [session.liveliness().declare_token(f"@ros2_lv/0/{session.info.zid()}/0/0/NN/%/%/{who}")
                  for who, session in s.items()]
        replies = {who: [r.ok.payload.to_bytes() for r in session.get(ROS_SERVICE, payload=who,
                                                                      timeout=QUERY_TIMEOUT_S) if r.ok]
                   for who, session in s.items()}
        history: dict[str, list[bytes]] = {"ros-bridge": [], "viewer": []}
        declared += [declare_advanced_subscriber(s[who], ROS_STATIC, lambda x, w=who: history[w].append(
            x.payload.to_bytes()), history=HistoryConfig(detect_late_publishers=True)) for who in history]
        nodes = eventually(lambda: sorted({str(r.ok.key_expr).rsplit("/", 1)[-1] for r in listener.liveliness().get(
            "@ros2_lv/0/**", timeout=1.0) if r.ok}), sorted(ROS_NODES))
        eventually(lambda: history["ros-bridge"], [b"static"])
        # `ros` in the cell: it reads nothing there (the executor's command reaches the viewer, not it), and
        # none of its puts or tokens arrive
        cell_got: dict[str, list[bytes]] = {"ros": [], "viewer": []}
        viewer = stack.enter_context(login(endpoint, "viewer", good))
        executor = stack.enter_context(login(endpoint, "executor", good))
        ros_in_cell = stack.enter_context(login(endpoint, "ros", good))
        declared += [ros_in_cell.declare_subscriber(keys.ROBOT_CMD, lambda x: cell_got["ros"].append(
                         x.payload.to_bytes()), allowed_origin=zenoh.Locality.REMOTE),  # not its own puts
                     viewer.declare_subscriber("**", lambda x: cell_got["viewer"].append(x.payload.to_bytes()))]
        assert delivered_eventually(executor, keys.ROBOT_CMD, b"from the executor", cell_got["viewer"])
        for key in (keys.ROBOT_FT, keys.TEACH_STATE, keys.ROBOT_CMD):
            ros_in_cell.put(key, b"from ros")
        declared.append(ros_in_cell.liveliness().declare_token(keys.service_token("robot")))
        time.sleep(SETTLE_S)
        ros_alive = "robot" in alive_services(viewer)
        for d in [*declared, *tokens]:
            d.undeclare()
    senders = set(got) - {"probe", "static"}  # "static": the listener's own cache's put
    answered = {who for who, r in replies.items() if r}
    outsiders = len(everyone) - len(ROS_NODES)
    report(f"ROS topic puts via {name}", len(senders - ROS_NODES) + len(other_domain), outsiders + len(everyone))
    report(f"ROS service queries via {name}", len(answered - ROS_NODES), outsiders)
    report(f"ROS graph tokens and caches via {name}", len(set(nodes) - ROS_NODES) + len(history["viewer"]),
           outsiders + 1)
    report(f"ros in the cell via {name}", len(cell_got["ros"]) + cell_got["viewer"].count(b"from ros") + ros_alive, 5)
    assert (senders, other_domain) == (set(ROS_NODES), [])
    assert answered == ROS_NODES and set(served) == ROS_NODES
    assert nodes == sorted(ROS_NODES)
    assert (history["ros-bridge"], history["viewer"]) == ([b"static"], [])
    assert (cell_got["ros"], cell_got["viewer"].count(b"from ros"), ros_alive) == ([], 0, False), cell_got


@pytest.mark.slow
def test_the_ros_bridge_serves_under_the_shipped_access_control_and_mirrors_reach_readers(cell, secrets, tmp_path):
    """`intap ros-bridge` logged in as `ros-bridge`, the robot's nodes as `ros`: the wrench reaches a reader as
    robot/ft and as its JSON mirror json/robot/ft (the mirror goes out only while a subscriber matches, which the
    router must let the bridge learn), the robot and the bridge are present and answer their health, the robot's
    teach button gives teach/state, an operator's pedal reaches the bridge, and the executor's robot/cmd reaches
    the ROS side; a viewer's command put straight on the ROS topic does not."""
    from services.ros_bridge import core
    from services.ros_bridge.service import RosBridgeService
    from shared import schema

    name, endpoint = cell
    good = secrets["good"]
    codec = core.Codec("jazzy")
    ft_key = (f"0/force_torque_sensor_broadcaster/wrench/geometry_msgs::msg::dds_::WrenchStamped_/"
              f"{codec.type_hash(core.WRENCH_STAMPED)}")
    teach_key = f"0/intap/teaching/std_msgs::msg::dds_::Bool_/{codec.type_hash(core.BOOL)}"
    cmd_key = (f"0/cartesian_compliance_controller/target_frame/geometry_msgs::msg::dds_::PoseStamped_/"
               f"{codec.type_hash(core.POSE_STAMPED)}")
    pose_key = (f"0/franka_robot_state_broadcaster/current_pose/geometry_msgs::msg::dds_::PoseStamped_/"
                f"{codec.type_hash(core.POSE_STAMPED)}")
    bridge = RosBridgeService(SessionSettings(mode="client", connect=[endpoint], user="ros-bridge", secrets=str(good)),
                              core.make_config({"silence_s": 2.0}))
    got: dict[str, list[Any]] = {"ft": [], "json": [], "state": [], "cmd": [], "forged": []}
    with serving(bridge), raw_login(endpoint, "ros", good) as ros, login(endpoint, "viewer", good) as viewer, \
            login(endpoint, "operator", good) as operator, login(endpoint, "executor", good) as executor, \
            raw_login(endpoint, "viewer", good) as viewer_raw:
        subs = [viewer.declare_subscriber(keys.ROBOT_FT, lambda x: got["ft"].append(
                    schema.decode(keys.ROBOT_FT, x.payload.to_bytes()))),
                viewer.declare_subscriber(keys.json_mirror(keys.ROBOT_FT), lambda x: got["json"].append(
                    (json.loads(x.payload.to_string()), str(x.encoding)))),
                viewer.declare_subscriber(keys.TEACH_STATE, lambda x: got["state"].append(
                    schema.decode(keys.TEACH_STATE, x.payload.to_bytes()))),
                ros.declare_subscriber(cmd_key, lambda x: got["cmd"].append(
                    codec.store.deserialize_cdr(x.payload.to_bytes(), core.POSE_STAMPED)))]
        t = [100.0]

        def wrench() -> None:
            t[0] = round(t[0] + 0.01, 6)
            ros.put(ft_key, codec.encode(codec.wrench_stamped(t[0], "ft", [1.0, 2.0, 3.0], [0.0, 0.0, 0.5])))

        def until(what: str, cond: Any, timeout: float = 8.0) -> None:
            end = time.monotonic() + timeout
            while not cond():
                assert time.monotonic() < end, f"{what} within {timeout} s via {name}"
                wrench()
                time.sleep(0.05)
        until("robot/ft and its JSON mirror", lambda: got["ft"] and got["json"])
        until("the robot and the bridge present", lambda: {"robot", "ros-bridge"} <= set(alive_services(viewer)))
        robot_health = call(viewer, keys.service_health("robot"))
        ros.put(teach_key, codec.encode(codec.types[core.BOOL](data=True)))
        until("teach/state from the robot's button", lambda: any(m["recording"] for m in got["state"]))
        operator.put(keys.TEACH_PEDAL, schema.encode(keys.TEACH_PEDAL, {"t": time.time(), "pedal": "teach"}))
        until("teach/state from the operator's pedal", lambda: not got["state"][-1]["recording"])
        # the bridge checks a command against where the tool is (the robot side's limits): the robot's pose first
        ros.put(pose_key, codec.encode(codec.pose_stamped(t[0], "fr3_link0", [0.41, 0.0, 0.3], [1.0, 0.0, 0.0, 0.0])))
        until("the robot's pose through the bridge", lambda: bridge.counters["published.robot/pose"] >= 1)
        cmd = {"t": t[0], "p": [0.4, 0.0, 0.3], "q": [1.0, 0.0, 0.0, 0.0]}
        executor.put(keys.ROBOT_CMD, schema.encode(keys.ROBOT_CMD, cmd))
        until("the executor's command on the ROS side", lambda: got["cmd"])
        forged = codec.encode(codec.pose_stamped(t[0], "fr3_link0", [9.0, 9.0, 9.0], [1.0, 0.0, 0.0, 0.0]))
        viewer_raw.put(cmd_key, forged)
        time.sleep(SETTLE_S)
        health = call(viewer, keys.service_health("ros-bridge"))
        for sub in subs:
            sub.undeclare()
    forged_cmds = [c for c in got["cmd"] if c.pose.position.x == 9.0]
    report(f"a viewer's command on the robot's ROS topic via {name}", len(forged_cmds), 1)
    assert got["ft"][0]["f"] == [1.0, 2.0, 3.0] and got["ft"][0]["t"] > 100.0
    mirrored, encoding = got["json"][0]
    assert encoding == "application/json" and mirrored["f"] == [1.0, 2.0, 3.0]
    assert robot_health["bridged_by"] == "ros-bridge"
    start, stop = next(m for m in got["state"] if m["recording"]), got["state"][-1]
    assert start["demo_id"] == stop["demo_id"] and start["demo_id"].startswith("robot-")
    assert (got["cmd"][0].pose.position.x, forged_cmds) == (0.4, [])
    c = health["counters"]
    assert (c["teach.started.ros.teach"], c["teach.stopped.pedal"], c["published.ros.cmd_pose"]) == (1, 1, 1)
    assert not [k for k in c if k.startswith(("rejected", "errors", "json_mirror_errors", "teach.refused"))], c


# ---- authentication --------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_wrong_password_or_no_login_is_refused(secrets, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "executor.password").write_text("not-the-password\n")
    (bad / "executor.password").chmod(0o600)
    with shipped_router("router", secrets["good"], tmp_path) as endpoint:
        for user, folder in (("executor", bad), (None, None), ("executor", secrets["foreign"])):
            with pytest.raises(ConnectionError) as e:
                login(endpoint, user, folder).close()
            # a refusal, not an outage: the message says the router is there and what it wants
            assert f"a router listens at {endpoint} but refused this session" in str(e.value), str(e.value)
            assert ("does not accept executor's credentials" if user else "it needs a login") in str(e.value)
        _no_effect_from_a_peer_without_peers(endpoint, secrets["good"], "executor", bad)


@pytest.mark.slow
def test_foreign_or_missing_certificate_is_refused(secrets, tmp_path):
    mixed = tmp_path / "mixed"  # a valid viewer certificate, presented as "executor"
    mixed.mkdir()
    for src, dst in (("viewer.crt", "executor.crt"), ("viewer.key", "executor.key"), ("ca.crt", "ca.crt")):
        shutil.copy(secrets["good"] / src, mixed / dst)
    with shipped_router("router-tls", secrets["good"], tmp_path) as endpoint:
        with pytest.raises(ConnectionError):
            login(endpoint, "executor", secrets["foreign"]).close()
        no_cert = build_config(SessionSettings(mode="client", connect=[endpoint]))  # the right CA, no certificate
        no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(secrets["good"] / "ca.crt")))
        with_password = build_config(SessionSettings(mode="client", connect=[endpoint], user="viewer",
                                                     secrets=str(secrets["good"])))
        with_password.insert_json5("transport/auth/usrpwd", json.dumps(  # a valid cert plus the executor's password
            {"user": "executor", "password": (secrets["good"] / "executor.password").read_text().strip()}))
        for conf in (no_cert, with_password):
            with pytest.raises(zenoh.ZError):
                zenoh.open(conf).close()
        _no_effect_from_a_peer_without_peers(endpoint, secrets["good"], "executor", secrets["foreign"])
        got: list[bytes] = []
        with sessions(endpoint, secrets["good"], ["viewer", "executor"]) as (listener, executor), \
                login(endpoint, "executor", mixed) as s:
            listener.declare_subscriber(keys.ROBOT_CMD, lambda x: got.append(x.payload.to_bytes()))
            assert delivered_eventually(executor, keys.ROBOT_CMD, b"real executor", got)
            s.put(keys.ROBOT_CMD, b"as-viewer")
            time.sleep(SETTLE_S)
        report("viewer certificate claiming to be the executor", got.count(b"as-viewer"), 1)
        assert b"as-viewer" not in got, "the certificate's common name decides, not a claimed user name"


def _no_effect_from_a_peer_without_peers(endpoint: str, good: Path, user: str, folder: Path) -> None:
    """ARCHITECTURE.md 9: in peer mode bad credentials open a session with no peers; nothing it sends arrives."""
    got: list[bytes] = []
    seen: list[str] = []
    with sessions(endpoint, good, ["viewer", "executor"]) as (listener, executor), \
            login(endpoint, user, folder, mode="peer") as intruder:
        listener.declare_subscriber(keys.ROBOT_CMD, lambda x: got.append(x.payload.to_bytes()))
        executor.declare_queryable(keys.EXECUTOR_STOP, lambda q: (seen.append("stop"), q.reply(q.key_expr, b"ok")))
        assert delivered_eventually(executor, keys.ROBOT_CMD, b"real executor", got)
        intruder.put(keys.ROBOT_CMD, b"intruder")
        replies = list(intruder.get(keys.EXECUTOR_STOP, timeout=1.0))
        time.sleep(SETTLE_S)
    report(f"peer-mode intruder with bad secrets on {endpoint.split('/')[0]}", got.count(b"intruder") + len(seen), 2)
    assert (b"intruder" in got, seen, replies) == (False, [], [])


# ---- the real services under the shipped access control ---------------------------------------------------------
@pytest.mark.slow
def test_real_services_work_for_operators_and_refuse_everyone_else(secrets, tmp_path):
    from services.executor.service import ExecutorService
    from services.graph_store.service import GraphStoreService, StoreSettings

    with shipped_router("router", secrets["good"], tmp_path) as endpoint:
        def as_(user: str) -> SessionSettings:
            return SessionSettings(mode="client", connect=[endpoint], user=user, secrets=str(secrets["good"]))
        store = GraphStoreService(as_("graph-store"), StoreSettings(db=tmp_path / "graph.db"))
        with serving(store, ExecutorService(as_("executor"))), open_session(as_("operator")) as op, \
                open_session(as_("viewer")) as viewer:
            assert {"graph-store", "executor"} <= set(eventually(lambda: alive_services(viewer),
                                                                 ["executor", "graph-store"]))
            assert call(viewer, keys.GRAPH_CURRENT)["skills"] == []
            assert call(viewer, keys.service_health("executor"))["name"] == "executor"
            assert call(op, keys.edit("clear"), {"id": "sec-1"})["ok"] is True
            assert call(op, keys.EXECUTOR_STOP, timeout=3.0) is not None
            # the operator's token reaches the executor (the run then fails for want of a robot, not of an
            # operator); a viewer's token of the same form does not
            with hold_operator_token(op, "sec") as operator:
                with pytest.raises(RemoteError) as e:
                    call(op, keys.EXECUTOR_RUN, {"from_index": 0, "operator": operator}, timeout=5.0)
                assert e.value.code in ("service_missing", "no_robot"), e.value
            viewer_token = viewer.liveliness().declare_token(keys.operator_token("from-viewer"))
            with pytest.raises(RemoteError) as e:
                call(op, keys.EXECUTOR_RUN, {"from_index": 0, "operator": "from-viewer"}, timeout=5.0)
            viewer_token.undeclare()
            assert e.value.code == "no_operator", e.value
            refused = 0
            for key, args in ((keys.edit("clear"), {"id": "sec-2"}), (keys.EXECUTOR_STOP, {}),
                              (keys.EXECUTOR_RUN, {"from_index": 0, "operator": "from-viewer"})):
                with pytest.raises(RemoteError) as e:
                    call(viewer, key, args, timeout=1.0)
                refused += e.value.code == "no_reply"
            assert refused == 3
            assert store.counters["queries." + keys.edit("*")] == 1, "only the operator's edit reached the store"


# ---- the tablet page's endpoint ---------------------------------------------------------------------------------
def test_the_page_binds_to_loopback_by_default_and_refuses_foreign_origins():
    import queue
    import socket

    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from services.gui.web import WebServer, WebSettings

    server = WebServer(WebSettings(port=0), queue.Queue(), {})
    server.start()
    try:
        assert server.settings.host == "127.0.0.1"
        with urllib.request.urlopen(server.url, timeout=5) as r:
            assert r.status == 200
        ws = server.url.replace("http://", "ws://") + "ws"
        with connect(ws, origin=server.url.rstrip("/")):  # the page's own origin: accepted (no token on loopback)
            pass
        with pytest.raises(InvalidStatus) as e, connect(ws, origin="http://evil.example"):
            pass
        assert e.value.response.status_code == 403
        others = {a[4][0] for a in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)} - {"127.0.0.1"}
        for addr in sorted(a for a in others if not a.startswith("127.")):
            with pytest.raises(OSError), socket.create_connection((addr, server.port), timeout=2):
                pass
    finally:
        server.stop()


# ---- the configs themselves ---------------------------------------------------------------------------------------
def acl(name: str) -> dict[str, Any]:
    return json.loads(zenoh.Config.from_file(str(REPO / "deploy/zenoh" / f"{name}.json5")).get_json("access_control"))


def test_both_routers_carry_the_same_default_deny_access_control_over_every_contract_key():
    a = acl("router")
    assert a == acl("router-tls")
    assert a["enabled"] is True and a["default_permission"] == "deny"
    rule_keys = [zenoh.KeyExpr(k) for r in a["rules"] for k in r["key_exprs"]]
    contract = [v for n, v in vars(keys).items() if n.isupper() and isinstance(v, str) and "/" in v
                and not n.startswith("DEFAULT")]
    contract += [keys.edit("x"), keys.answer("x"), keys.skill(1), keys.service_token("x"), keys.service_health("x"),
                 keys.operator_token("x")]
    uncovered = [k for k in contract if not any(r.includes(zenoh.KeyExpr(f"{keys.DEFAULT_NAMESPACE}/{k}"))
                                                for r in rule_keys)]
    assert uncovered == [], "contract keys without any rule: add them to deploy/zenoh/router*.json5"
    ns = keys.DEFAULT_NAMESPACE
    ros = [k for k in rule_keys if not str(k).startswith(ns + "/")]
    assert {str(k) for k in ros} == {"0/**", "0/**/@adv/**", "@ros2_lv/0/**"}, "only the cell's and ROS domain 0's"
    assert not [k for k in ros if k.intersects(zenoh.KeyExpr(f"{ns}/**"))], "a ROS rule reaches into the cell"
    for rule in a["rules"]:  # whoever puts a key puts its JSON mirror
        if "put" in rule["messages"] and rule["flows"] == ["ingress"]:
            mirrors = {f"{ns}/{keys.json_mirror(k.removeprefix(ns + '/'))}" for k in rule["key_exprs"]
                       if not k.startswith(f"{ns}/{keys.JSON_MIRROR}/")}
            assert mirrors <= set(rule["key_exprs"]), (rule["id"], mirrors - set(rule["key_exprs"]))


def test_the_local_router_listens_on_loopback_only_and_the_tls_router_on_tls_only():
    local = zenoh.Config.from_file(str(REPO / "deploy/zenoh/router.json5"))
    assert json.loads(local.get_json("listen/endpoints")) == [keys.DEFAULT_ROUTER]
    tls = zenoh.Config.from_file(str(REPO / "deploy/zenoh/router-tls.json5"))
    assert all(e.startswith("tls/") for e in json.loads(tls.get_json("listen/endpoints")))
    assert json.loads(tls.get_json("transport/link/protocols")) == ["tls"]
    assert tls.get_json("transport/link/tls/enable_mtls") == "true"
    assert local.get_json("plugins") == "{}" and tls.get_json("plugins") == "{}", "no REST plugin: it bypasses the ACL"


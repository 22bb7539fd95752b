"""`intap echo` and `intap query`: what a person or script reads off the key space without writing msgpack code
(zenoh-python's own z_sub/z_get print "not an UTF8 error" on InTAP's msgpack payloads). Real router, a real
graph store, the CLI run as a person runs it."""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import threading

import pytest

from cli.main import main as intap
from cli.system import SERVICE_CMD
from services.graph_store.service import GraphStoreService, StoreSettings
from shared import keys, schema
from tests.conftest import serving

pytestmark = pytest.mark.slow


def zargs(zs) -> list[str]:
    return ["--connect", zs.connect[0], "--namespace", zs.namespace]


def test_query_prints_each_reply_as_json_and_says_when_nothing_answers(zsettings, tmp_path, capsys):
    with serving(GraphStoreService(zsettings, StoreSettings(db=tmp_path / "g.db"))):
        assert intap(["query", "graph/current", *zargs(zsettings)]) == 0
        (line,) = capsys.readouterr().out.splitlines()
        reply = json.loads(line)
        assert reply["key"] == "graph/current" and reply["reply"]["skills"] == [] and reply["reply"]["rev"] == 0
        assert intap(["query", "service/*/health", *zargs(zsettings)]) == 0
        out = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
        assert {o["key"] for o in out} == {"service/graph-store/health"}
        # an error reply is printed as one, with what the service said
        assert intap(["query", keys.edit("relabel"), "--args", '{"index": 0, "label": "pick"}',
                      *zargs(zsettings)]) == 0
        (err,) = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
        assert err["error"]["error"] == "bad_index", err
    assert intap(["query", "graph/current", "--timeout", "1", *zargs(zsettings)]) == 1
    assert "nothing answered graph/current" in capsys.readouterr().err
    assert intap(["query", "graph/current", "--args", "[1]", *zargs(zsettings)]) == 2
    assert "--args must be a JSON object" in capsys.readouterr().err


def test_echo_prints_msgpack_and_other_payloads_as_json_lines_and_stops_on_sigterm(zsettings, client):
    proc = subprocess.Popen([*SERVICE_CMD, "echo", "robot/*", *zargs(zsettings)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    try:
        assert "printing the messages on robot/*" in proc.stderr.readline()
        ft = schema.encode(keys.ROBOT_FT, {"t": 1.5, "f": [1.0, 2.0, 3.0], "tau": [0, 0, 0]})
        first = None
        for _ in range(100):  # until its subscription has reached the router: the first message printed
            client.put(keys.ROBOT_FT, ft)
            try:
                first = json.loads(lines.get(timeout=0.2))
                break
            except queue.Empty:
                continue
        assert first == {"key": "robot/ft", "msg": {"v": 1, "t": 1.5, "f": [1.0, 2.0, 3.0], "tau": [0, 0, 0]}}
        client.put(keys.ROBOT_GRIPPER, b"plain text")
        client.put(keys.ROBOT_POSE, b"\xff\x00\x01")
        seen = []
        while len(seen) < 2:  # robot/ft put before the first was printed may come first
            msg = json.loads(lines.get(timeout=10))
            if msg["key"] != "robot/ft":
                seen.append(msg)
        assert sorted(seen, key=lambda m: m["key"]) == [{"key": "robot/gripper", "msg": {"text": "plain text"}},
                                                        {"key": "robot/pose", "msg": {"bytes": 3, "hex": "ff0001"}}]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

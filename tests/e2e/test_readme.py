"""Every command of README.md's ```sh blocks works pasted as written (issue 22).

Fast (every run of the suite):
- each line of a block is one command, run through `./intap` (or `./run-tests`, or the project's
  `.venv/bin/python -m MODULE`), never a bare `python -m` that needs the venv;
- each `./intap` command parses with the real parser (a service command with its service's own flags);
- each file a command reads is in the checkout or made by a command above it (`intap eval --data data/test`
  needs a `--out data/test` first), and each command that needs a running cell comes after `./intap up`;
- each flag of an `intap ...` example in the README's text exists;
- the README and docs/*.md cite no ARCHITECTURE.md (it is not shipped) and their links resolve, anchors too;
- `intap up --namespace --gui-port --web-port --grpc-port` (real processes: the page and the viewer) hands
  them to its services, and refuses bad ports before it starts anything.

Slow (marked `slow`; about 3 minutes on a quiet 2-core machine): the commands run, in README order, in a
scratch copy of the checkout (its tracked files, the same `.venv`), with `INTAP_DATA` there:
- `./intap up` starts with flags of the test appended (argparse keeps the last value): a free router port,
  page and viewer ports and a namespace of its own, so it takes no fixed port of the machine; it counts as
  up when every service's token is in that namespace (none in the default one: the flag reached them) and
  the page and the web viewer answer on the ports given. The commands that need a cell then run against it
  (`INTAP_CONNECT`, `INTAP_NAMESPACE`); at the end it is stopped with SIGINT to its process group, as Ctrl-C
  does, and must exit 0.
- the other commands that run until Ctrl-C (`./intap demo`, `./intap echo KEY`, a service) are started,
  must print what shows they work, and are stopped the same way;
- the commands that need no cell run in a second thread beside the cell's (their CPU overlaps the cell's
  wall-clock-bound teaching and execution);
- only parsed, not run (`PARSED_ONLY`, each with why): `./run-tests` (it runs this test), the training set
  of 130 demonstrations and what needs it, the benchmarks, the tool accuracy over 10 seeds; the round trip
  over 10 seeds runs dry (`--seeds 0` appended: the module starts in the venv, loads the model, runs none).
Every other command must exit 0 and print; a few must print what says they did their job (`EXPECT`).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import importlib.util
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from cli import main as cli
from cli import system as cli_main
from shared import keys, schema
from shared.cli import CliError
from shared.service import alive_services
from shared.session import SessionSettings, open_session
from tests.conftest import REPO, free_port

README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))

#: commands that are parsed but not run, by their command words, and why
PARSED_ONLY: dict[tuple[str, ...], str] = {
    ("train",): "a grid search over the 130-demonstration training set: about 2 min on 2 cores, and its data set "
                "is not made here",
    ("active-curve",): "trains and queries repeatedly over 40 demonstrations: several minutes",
    ("tool", "eval"): "simulates --seeds demonstrations per tool: several minutes",
    ("bench",): "the performance benchmarks: minutes of measurement, not a test",
}
#: `intap dataset generate` with more demonstrations than this is only parsed (3-6 s of CPU each)
MAX_DEMOS_RUN = 10
#: modules run as `.venv/bin/python -m MODULE ...`: the arguments appended for a dry run, and why
DRY_RUN: dict[str, tuple[list[str], str]] = {
    "lab.roundtrip": (["--seeds", "0"], "20 simulated demonstrations (10 seeds of two scenarios), "
                                        "each segmented, learnt and executed: many minutes"),
}
#: command words -> a text their output must contain (beyond exit code 0), or a check of it
EXPECT: dict[tuple[str, ...], Callable[[str], str | None]] = {
    ("status",): lambda out: "a service is DOWN" if "DOWN" in out else None,
    ("teach",): lambda out: None if "stored in the task graph" in out else "no skill stored",
    ("graph", "show"): lambda out: None if "skills, rev" in out else "no graph listed",
    ("run",): lambda out: None if re.search(r"\bdone\b", out) else "the execution did not end done",
    ("query",): lambda out: _query_problem(out),
    ("dataset", "generate"): lambda out: None if "wrote" in out else "no data set written",
    ("segment",): lambda out: None if json.loads(out.splitlines()[-1]).get("skills") else "no skills",
    ("eval",): lambda out: None if '"methods"' in out else "no metrics printed",
    ("record",): lambda out: None if re.search(r"wrote [1-9]\d* messages", out) else "nothing recorded",
    ("replay",): lambda out: None if re.search(r"replayed [1-9]\d* of", out) else "nothing replayed",
}
#: how long `intap up` may take to come up, and any other command to end (s)
UP_TIMEOUT_S = 240.0
COMMAND_TIMEOUT_S = 420.0
#: path-valued destinations a command writes to (the rest of its path arguments it reads)
OUTPUT_DESTS = {"out", "plots", "save", "json"}
NOT_PATH_DESTS = {"key", "args", "listen", "only", "without", "scenario", "label", "choice", "id", "name"}
PATH_SUFFIXES = (".mcap", ".csv", ".npz", ".db", ".json", ".json5", ".rrd")


def _in_group(pid: int, group: int) -> bool:
    try:
        return os.getpgid(pid) == group
    except ProcessLookupError:
        return False


# ---- reading the README -----------------------------------------------------------------------------------------
@dataclass
class Command:
    line: str  # as written (comment included), what a user pastes
    number: int  # line number in README.md
    argv: list[str] = field(default_factory=list)
    words: tuple[str, ...] = ()  # the command words: ("dataset", "generate")
    args: argparse.Namespace | None = None  # parsed (./intap commands)
    networked: bool = False  # needs a running cell (talks to Zenoh)

    def where(self) -> str:
        return f"README.md:{self.number}: {self.line.strip()}"

    def with_flags(self, extra: list[str]) -> str:
        """The line as written, or, with flags appended, its words (the comment dropped) and the flags."""
        return shlex.join([*self.argv, *extra]) if extra else self.line


def sh_commands(text: str) -> list[Command]:
    """The lines of every ```sh block that hold a command (comment-only lines continue the one above)."""
    out: list[Command] = []
    inside = False
    for number, line in enumerate(text.splitlines(), 1):
        if line.strip().startswith("```"):
            inside = line.strip() == "```sh" if not inside else False
            continue
        if inside and line.strip() and not line.strip().startswith("#"):
            out.append(Command(line, number, shlex.split(line, comments=True)))
    return out


def _walk(parser: argparse.ArgumentParser, argv: list[str]) -> tuple[tuple[str, ...], argparse.ArgumentParser]:
    """The command words at the start of `argv` and the parser of the last one."""
    words: list[str] = []
    for token in argv:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or token not in subs[0].choices:
            break
        words.append(token)
        parser = subs[0].choices[token]
    return tuple(words), parser


def parse_intap(parser: argparse.ArgumentParser, argv: list[str]) -> tuple[tuple[str, ...], argparse.Namespace, bool]:
    """Parse an `intap` command line as `intap` does (raises CliError); its words, arguments, and whether it
    talks to the network."""
    words, _ = _walk(parser, argv)
    args = cli.parse(parser, argv)
    if getattr(args, "takes_rest", False):  # a service: its own flags
        _, sparser = cli_main.service_parser(args.service_command)
        args = sparser.parse_args(args.rest)
        return words, args, True
    return words, args, hasattr(args, "zenoh_connect")


def _values(args: argparse.Namespace, dests: Callable[[str], bool]) -> list[str]:
    out = []
    for dest, value in vars(args).items():
        if dests(dest) and not dest.startswith("zenoh_") and dest not in NOT_PATH_DESTS:
            out += [str(v) for v in (value if isinstance(value, list) else [value]) if isinstance(v, str | Path)]
    return out


def inputs(args: argparse.Namespace) -> list[str]:
    """The files a command reads: its path-like arguments (with a '/' or a file suffix) but its outputs."""
    return [v for v in _values(args, lambda d: d not in OUTPUT_DESTS) if "/" in v or v.endswith(PATH_SUFFIXES)]


def outputs(args: argparse.Namespace) -> list[str]:
    """The files and folders a command writes (given or by default: `intap demo` writes intap-demo/)."""
    return _values(args, lambda d: d in OUTPUT_DESTS)


def shell_operators(argv: list[str]) -> list[str]:
    """Tokens of `argv` that make it more than one command (or a pipeline, a redirection)."""
    ops = {";", "&&", "||", "|", "&", ">", ">>", "<", "/"}
    return [t for t in argv[1:] if t in ops or t in ("./intap", "intap", "./run-tests")]


def load_commands() -> tuple[list[Command], list[str]]:
    """The README's commands, parsed, and every problem found without running them."""
    parser = cli.build_parser()
    commands = sh_commands(README.read_text())
    problems: list[str] = []
    made: list[str] = []  # paths made by the commands so far
    up_seen = False
    for c in commands:
        ops = shell_operators(c.argv)
        if ops:
            problems.append(f"{c.where()}: more than one command on a line ({' '.join(ops)}): one per line")
            continue
        if c.argv[0] == "./run-tests":
            continue
        if c.argv[0] == ".venv/bin/python":
            if c.argv[1:2] != ["-m"] or len(c.argv) < 3 or importlib.util.find_spec(c.argv[2]) is None:
                problems.append(f"{c.where()}: not `.venv/bin/python -m MODULE` of this project")
            elif c.argv[2] not in DRY_RUN:
                problems.append(f"{c.where()}: {c.argv[2]} has no dry run in DRY_RUN (give it one, or an intap "
                                "command)")
            c.words = (c.argv[2],)
            continue
        if c.argv[0] != "./intap":
            problems.append(f"{c.where()}: not run through ./intap (a bare `python -m` needs the venv; "
                            "`./intap` sets it up)")
            continue
        try:
            c.words, c.args, c.networked = parse_intap(parser, c.argv[1:])
        except CliError as e:
            problems.append(f"{c.where()}: does not parse: {e}")
            continue
        if c.words[:1] == ("up",):
            up_seen = True
        elif c.networked and not up_seen:
            problems.append(f"{c.where()}: needs a running cell but comes before `./intap up`")
        for path in inputs(c.args):
            produced = any(path == m or path.startswith(m.rstrip("/") + "/") for m in made)
            if not produced and not (REPO / path).exists():
                problems.append(f"{c.where()}: reads {path}, which is not in the checkout and no command above "
                                "makes (show how to make it first)")
        made += outputs(c.args)
    return commands, problems


def inline_examples(text: str) -> list[tuple[int, list[str]]]:
    """`intap ...` examples in the README's text (outside the sh blocks): (line, argv after `intap`)."""
    out = []
    inside = False
    for number, line in enumerate(text.splitlines(), 1):
        if line.strip().startswith("```"):
            inside = not inside
            continue
        if inside:
            continue
        for span in re.findall(r"`([^`]+)`", line):
            try:
                tokens = shlex.split(span)
            except ValueError:
                continue
            for i, t in enumerate(tokens):
                if t in ("intap", "./intap", ".venv/bin/intap") and i + 1 < len(tokens):
                    out.append((number, tokens[i + 1:]))
                    break
    return out


def flags_of(parser: argparse.ArgumentParser, argv: list[str]) -> tuple[tuple[str, ...], set[str]]:
    words, p = _walk(parser, argv)
    if words and words[0] in cli_main.SERVICES and len(words) == 1:
        _, p = cli_main.service_parser(words[0])
    return words, {s for a in p._actions for s in a.option_strings}


# ---- links ------------------------------------------------------------------------------------------------------
def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(md: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", md.read_text(), flags=re.S)
    return {slug(m) for m in re.findall(r"^#+\s+(.*)$", text, flags=re.M)}


def link_problems(md: Path) -> list[str]:
    problems = []
    text = re.sub(r"```.*?```", "", md.read_text(), flags=re.S)
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (md.parent / path).resolve() if path else md
        if not dest.exists():
            problems.append(f"{md.relative_to(REPO)}: link to {target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{md.relative_to(REPO)}: link to {target}: no such heading in {path or md.name}")
    return problems


# ---- the fast checks --------------------------------------------------------------------------------------------
def test_readme_commands_parse_and_their_inputs_are_made_first() -> None:
    commands, problems = load_commands()
    assert len(commands) >= 20, f"only {len(commands)} commands found in README.md's sh blocks"
    assert not problems, "\n".join(problems)


def test_readme_examples_in_the_text_use_flags_that_exist() -> None:
    parser = cli.build_parser()
    problems = []
    examples = inline_examples(README.read_text())
    assert len(examples) >= 20, f"only {len(examples)} inline intap examples found"
    for number, argv in examples:
        words, flags = flags_of(parser, argv)
        if not words and argv[0].isupper():  # `intap ARGS`: a placeholder, not a command
            continue
        if not words:
            problems.append(f"README.md:{number}: `intap {' '.join(argv)}`: no such command")
        for token in argv[len(words):]:
            flag = token.split("=")[0]
            if flag.startswith("--") and flag not in flags:
                problems.append(f"README.md:{number}: `intap {' '.join(words)}` has no flag {flag}")
    assert not problems, "\n".join(problems)


def test_docs_cite_no_unshipped_file_and_their_links_resolve() -> None:
    problems = []
    for md in [README, *DOCS]:
        for number, line in enumerate(md.read_text().splitlines(), 1):
            if "ARCHITECTURE" in line:
                problems.append(f"{md.relative_to(REPO)}:{number}: cites ARCHITECTURE.md, which is not in the "
                                "project: link docs/contract.md")
        problems += link_problems(md)
    assert (REPO / "docs" / "contract.md").is_file()
    assert not problems, "\n".join(problems)


# ---- running them -----------------------------------------------------------------------------------------------
def _query_problem(out: str) -> str | None:
    lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    if not lines:
        return "no reply printed"
    errors = [x for x in lines if "error" in x]
    return f"error replies: {errors}" if errors else None


def scratch_checkout(dest: Path) -> Path:
    """The checkout's files (tracked and new, as in the working tree) copied to `dest`, with its `.venv`."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for name in filter(None, files):
        src = REPO / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    (dest / ".venv").symlink_to(REPO / ".venv")
    return dest


def clean_env(data: Path) -> dict[str, str]:
    """The environment of a fresh shell: no Zenoh settings or logins of the caller's, no display (the viewer
    serves its web viewer), the data folder in the scratch checkout."""
    drop = ("ZENOH_CONFIG", "INTAP_CONNECT", "INTAP_LISTEN", "INTAP_MODE", "INTAP_NAMESPACE", "INTAP_USER",
            "INTAP_SECRETS", "INTAP_ROUTER_CONFIG", "INTAP_GUI_TOKEN", "DISPLAY", "WAYLAND_DISPLAY", "INTAP_VENV")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env["INTAP_DATA"] = str(data)
    return env


def _tail(text: str, n: int = 2500) -> str:
    return text[-n:]


class Started:
    """A long-running command in its own process group (a terminal's foreground job): Ctrl-C is SIGINT to it."""

    def __init__(self, line: str, cwd: Path, env: dict[str, str], log: Path) -> None:
        self.line = line
        self.log = log
        self.out = log.open("wb")
        self.proc = subprocess.Popen(["bash", "-c", line], cwd=cwd, env=env, stdout=self.out,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, ready: Callable[[], bool], timeout: float) -> str | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                return f"exited with code {self.proc.returncode} before it was up:\n{_tail(self.output())}"
            try:
                if ready():
                    return None
            except Exception:  # not yet (a port not open, no router yet)
                pass
            time.sleep(1.0)
        return f"not up within {timeout:.0f} s:\n{_tail(self.output())}"

    def interrupt(self, timeout: float = 60.0) -> int | None:
        """Ctrl-C: SIGINT to the whole group; its exit code (None: it had to be killed)."""
        try:
            os.killpg(self.proc.pid, signal.SIGINT)
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        except ProcessLookupError:
            return self.proc.poll()
        finally:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)  # what is left of the group (nothing, normally)
            except ProcessLookupError:
                pass
            self.proc.wait(10)
            self.out.close()


def _http_ok(port: int) -> bool:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=3) as r:
        return r.status == 200


class Runner:
    """Runs the README's commands in a scratch checkout; collects what went wrong."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.env = clean_env(root / "intap-data")
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.namespace = f"readme/{uuid.uuid4().hex[:8]}"
        self.cell_env = {**self.env, "INTAP_CONNECT": self.endpoint, "INTAP_NAMESPACE": self.namespace}
        self.problems: list[str] = []
        self.skipped: list[str] = []
        self.timings: list[tuple[float, str]] = []
        self.logs = root / "logs"
        self.logs.mkdir()

    def run(self, c: Command, env: dict[str, str], extra: list[str] | None = None) -> None:
        line = c.with_flags(extra or [])
        t0 = time.monotonic()
        try:
            r = subprocess.run(["bash", "-c", line], cwd=self.root, env=env, capture_output=True, text=True,
                               timeout=COMMAND_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.problems.append(f"{c.where()}: did not end within {COMMAND_TIMEOUT_S:.0f} s")
            return
        self.timings.append((time.monotonic() - t0, c.line.strip()))
        if r.returncode != 0:
            self.problems.append(f"{c.where()}: exit code {r.returncode}\n{_tail(r.stdout)}\n{_tail(r.stderr)}")
            return
        if not (r.stdout.strip() or r.stderr.strip()):
            self.problems.append(f"{c.where()}: printed nothing")
        check = next((f for words, f in EXPECT.items() if c.words[:len(words)] == words), None)
        why = check(r.stdout + r.stderr if c.words[:1] != ("segment",) else r.stdout) if check else None
        if why:
            self.problems.append(f"{c.where()}: {why}\n{_tail(r.stdout)}\n{_tail(r.stderr)}")

    def serves(self, job: Started, name: str) -> bool:
        """Whether `job`'s own process answers as service `name` (`intap up` may run another one already)."""
        try:
            replies = self.session.get(keys.service_health(name), timeout=2.0)
            pids = [schema.unpack(r.ok.payload.to_bytes()).get("pid") for r in replies if r.ok is not None]
        except Exception:  # not up yet, or its session closing
            return False
        return any(isinstance(p, int) and _in_group(p, job.proc.pid) for p in pids)

    def long_running(self, c: Command, env: dict[str, str], extra: list[str], ready: Callable[[Started], bool],
                     timeout: float = UP_TIMEOUT_S) -> None:
        t0 = time.monotonic()
        job = Started(c.with_flags(extra), self.root, env, self.logs / f"{c.number}.log")
        why = job.wait_for(lambda: ready(job), timeout)
        code = job.interrupt()
        self.timings.append((time.monotonic() - t0, c.line.strip()))
        if why:
            self.problems.append(f"{c.where()}: {why}")
        elif code not in (0, 130):
            self.problems.append(f"{c.where()}: after Ctrl-C exit code {code}\n{_tail(job.output())}")

    def one(self, c: Command, env: dict[str, str]) -> None:
        """Run one command that is not `up` (in the cell's environment when it needs one)."""
        if c.argv[0] == "./run-tests":
            self.skipped.append(f"{c.where()}: not run: it runs the whole suite, this test included")
            if not os.access(self.root / "run-tests", os.X_OK) or subprocess.run(
                    ["bash", "-n", "run-tests"], cwd=self.root).returncode:
                self.problems.append(f"{c.where()}: ./run-tests is not an executable bash script")
            return
        if c.argv[0] == ".venv/bin/python":
            extra, why = DRY_RUN[c.argv[2]]
            self.skipped.append(f"{c.where()}: run dry ({' '.join(extra)} appended): {why}")
            self.run(c, env, extra)
            return
        reason = next((r for words, r in PARSED_ONLY.items() if c.words[:len(words)] == words), None)
        if c.words == ("dataset", "generate") and c.args.demos > MAX_DEMOS_RUN:
            reason = f"{c.args.demos} simulated demonstrations: minutes"
        if reason:
            self.skipped.append(f"{c.where()}: only parsed: {reason}")
            return
        word = c.words[0]
        if word == "echo" and not c.args.count:
            self.long_running(c, env, [], lambda job: any(
                x.startswith("{") and json.loads(x)["key"] for x in job.output().splitlines()), 60)
        elif word == "demo":
            self.long_running(c, env, ["--port", str(free_port())],
                              lambda job: "all services up" in job.output())
        elif word == "router":
            self.long_running(c, env, ["--listen", f"tcp/127.0.0.1:{free_port()}"],
                              lambda job: "listening" in job.output(), 60)
        elif word in cli_main.SERVICES:
            self.long_running(c, env, [], lambda job: self.serves(job, c.words[0]), 120)
        else:
            self.run(c, env)

    def sequence(self, commands: list[Command], env: dict[str, str]) -> None:
        for c in commands:
            try:
                self.one(c, env)
            except Exception as e:  # a bug of this test or an unreadable output: said, not hidden
                self.problems.append(f"{c.where()}: {type(e).__name__}: {e}")

    def start_cell(self, c: Command) -> tuple[Started | None, list[int]]:
        """`./intap up` as written, on the test's ports and namespace; None if it did not come up."""
        ports = [free_port() for _ in range(4)]
        router, gui, web, grpc = ports
        self.endpoint = f"tcp/127.0.0.1:{router}"
        self.cell_env.update(INTAP_CONNECT=self.endpoint)
        extra = ["--listen", self.endpoint, "--namespace", self.namespace, "--gui-port", str(gui),
                 "--web-port", str(web), "--grpc-port", str(grpc)]
        # the namespace and the ports only through the flags: the services must take them from `up`
        job = Started(c.with_flags(extra), self.root, self.env, self.logs / "up.log")
        expected = {n for n in cli_main.SERVICES if n not in cli_main.UP_ON_REQUEST}
        cell = SessionSettings(mode="client", connect=[self.endpoint], namespace=self.namespace)
        default = SessionSettings(mode="client", connect=[self.endpoint], namespace="intap/cell0")
        holder: dict[str, Any] = {}

        def ready() -> bool:
            if "cell" not in holder:
                holder["cell"] = open_session(cell)
                holder["default"] = open_session(default)
            return expected <= set(alive_services(holder["cell"])) and _http_ok(gui) and _http_ok(web)

        why = job.wait_for(ready, UP_TIMEOUT_S)
        if why is None and alive_services(holder["default"]):
            why = f"services in the default namespace, not {self.namespace}: {alive_services(holder['default'])}"
        if "default" in holder:
            holder["default"].close()
        self.session = holder.get("cell")
        if why:
            self.problems.append(f"{c.where()}: {why}")
            job.interrupt()
            return None, ports
        return job, ports


@pytest.mark.slow
def test_up_gives_its_services_the_namespace_and_ports_of_its_flags(tmp_path: Path) -> None:
    """`intap up --namespace NS --gui-port P --web-port Q --grpc-port R` (real processes): the services' tokens
    are in NS and none in the default namespace, the page answers on P and the web viewer on Q."""
    router, gui, web, grpc = (free_port() for _ in range(4))
    endpoint, namespace = f"tcp/127.0.0.1:{router}", f"uptest/{uuid.uuid4().hex[:8]}"
    cmd = Command(f"./intap up --only gui viewer --listen {endpoint} --namespace {namespace} --gui-port {gui} "
                  f"--web-port {web} --grpc-port {grpc}", 0)
    cmd.argv = shlex.split(cmd.line)
    job = Started(cmd.line, REPO, clean_env(tmp_path), tmp_path / "up.log")
    sessions: list[Any] = []
    try:
        def ready() -> bool:
            if not sessions:
                sessions.extend(open_session(SessionSettings(mode="client", connect=[endpoint], namespace=ns))
                                for ns in (namespace, "intap/cell0"))
            return {"gui", "viewer"} <= set(alive_services(sessions[0])) and _http_ok(gui) and _http_ok(web)

        assert job.wait_for(ready, 120) is None, job.output()
        assert alive_services(sessions[1]) == [], "services in the default namespace: the flag did not reach them"
        assert f"cell {namespace}" in job.output()
    finally:
        for session in sessions:
            session.close()
        code = job.interrupt()
    assert code == 0, job.output()


@pytest.mark.parametrize("flags, says", [
    (["--gui-port", "0"], "--gui-port must be a TCP port 1..65535, got 0"),
    (["--web-port", "70000"], "--web-port must be a TCP port 1..65535, got 70000"),
    (["--gui-port", "9100", "--web-port", "9100"], "--gui-port, --web-port are the same port 9100"),
])
def test_up_refuses_bad_ports_before_starting_anything(flags: list[str], says: str,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["up", "--listen", f"tcp/127.0.0.1:{free_port()}", *flags]) == 2
    assert says in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_readme_commands_run_as_written(tmp_path: Path) -> None:
    commands, problems = load_commands()
    assert not problems, "\n".join(problems)
    root = scratch_checkout(tmp_path / "checkout")
    runner = Runner(root)
    ups = [i for i, c in enumerate(commands) if c.words[:1] == ("up",)]
    assert ups, "README.md starts no cell with `./intap up`"
    first_up = ups[0]
    offline = [c for i, c in enumerate(commands) if i != first_up and not c.networked]
    networked = [c for i, c in enumerate(commands) if i != first_up and c.networked]
    # the two sequences must not need each other's files
    made_offline = {p for c in offline if c.args for p in outputs(c.args)}
    crossing = [c.where() for c in networked if c.args and set(inputs(c.args)) & made_offline]
    assert not crossing, f"commands of the cell read files of the offline ones: {crossing}"
    t0 = time.monotonic()
    cell = None
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        offline_done = pool.submit(runner.sequence, offline, runner.env)
        try:
            cell, _ = runner.start_cell(commands[first_up])
            if cell is not None:
                runner.sequence(networked, runner.cell_env)
        finally:
            if cell is not None:
                code = cell.interrupt()
                if code != 0:
                    runner.problems.append(f"{commands[first_up].where()}: after Ctrl-C exit code {code}\n"
                                           f"{_tail(cell.output())}")
            if getattr(runner, "session", None) is not None:
                runner.session.close()
            offline_done.result()
    took = time.monotonic() - t0
    report = "\n".join([f"{t:6.1f} s  {line}" for t, line in runner.timings] + runner.skipped
                       + [f"total {took:.0f} s"])
    print(report)
    assert not runner.problems, "\n\n".join(runner.problems) + "\n\n" + report


if __name__ == "__main__":  # the commands this test would run, and how (no running)
    cmds, probs = load_commands()
    for cmd in cmds:
        print(("net " if cmd.networked else "    ") + cmd.where())
    print("\n".join(probs) or "no problems", file=sys.stderr)

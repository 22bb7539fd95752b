"""Fuzzing the `intap` command line parser (`cli.main.parse`, and each service's own flag parser).

Random argument lists, made of real command names, the options of the chosen command, their choices and
random values, either parse into a namespace or fail with `CliError` (exit code 2, one line naming the
problem) — `--help` alone may exit 0 after printing help. Never another exception, never a traceback.
Default example counts keep CI quick; `INTAP_FUZZ_EXAMPLES=N` runs N examples per test.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
from functools import cache

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cli.main import build_parser, parse
from cli.system import SERVICES, service_parser
from shared.cli import CliError

EXAMPLES = int(os.environ.get("INTAP_FUZZ_EXAMPLES", "200"))
#: the default (CI) run is the same every time; a long run with INTAP_FUZZ_EXAMPLES explores at random
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
                derandomize="INTAP_FUZZ_EXAMPLES" not in os.environ)


@cache
def parser() -> argparse.ArgumentParser:
    return build_parser()


def _subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


@cache
def commands() -> list[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every command path (e.g. ('graph', 'relabel')) with its parser."""
    out = []

    def walk(path: tuple[str, ...], p: argparse.ArgumentParser) -> None:
        out.append((path, p))
        for name, sp in _subparsers(p).items():
            walk((*path, name), sp)
    walk((), parser())
    return out


def _words(p: argparse.ArgumentParser) -> list[str]:
    """The option strings and choices a parser knows (the fuzz's vocabulary for it)."""
    words = []
    for a in p._actions:
        words += a.option_strings
        if a.choices is not None and not isinstance(a, argparse._SubParsersAction):
            words += [str(c) for c in a.choices]
    return words


junk = st.one_of(
    st.sampled_from(["-", "--", "-1", "0", "1e9", "nan", "inf", "-inf", "x", "", " ", "=", "--=", "-=x",
                     "--no-such-flag", "-vvv", "-v", "a=b", "NAME=", "=1", "/nonexistent/x.mcap", "\x00",
                     "9" * 40, "--help", "-h"]),
    st.text(max_size=12),
    st.integers(-(10**12), 10**12).map(str),
    st.floats().map(repr),
)


def check_parse(run, argv: list[str]) -> None:
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            ns = run(argv)
    except CliError as e:
        assert e.code == 2 and str(e) and "\n" not in str(e), (argv, str(e))
        return
    except SystemExit as e:  # only argparse's own --help/-h
        assert e.code == 0 and ({"-h", "--help"} & set(argv)), (argv, e.code, err.getvalue())
        return
    assert isinstance(ns, argparse.Namespace), argv


@pytest.mark.slow
@FUZZ
@given(st.data())
def test_intap_argv(data: st.DataObject) -> None:
    path, p = data.draw(st.sampled_from(commands()))
    words = _words(p) + _words(parser())
    tail = data.draw(st.lists(st.one_of(st.sampled_from(words), junk), max_size=8))
    check_parse(lambda argv: parse(parser(), argv), [*path, *tail])


@pytest.mark.slow
@FUZZ
@given(tokens=st.lists(junk, max_size=6))
def test_random_argv(tokens: list[str]) -> None:
    check_parse(lambda argv: parse(parser(), argv), tokens)


@cache
def service_parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    return [(name, service_parser(name)[1]) for name in SERVICES]


@pytest.mark.slow
@FUZZ
@given(st.data())
def test_service_flags(data: st.DataObject) -> None:
    """`intap <service> FLAGS...`: the flags each service parses itself once its module is imported."""
    name, p = data.draw(st.sampled_from(service_parsers()))
    argv = data.draw(st.lists(st.one_of(st.sampled_from(_words(p)), junk), max_size=8))
    check_parse(p.parse_args, argv)
    assert name


def test_vocabulary_covers_every_command() -> None:
    paths = {path for path, _ in commands()}
    assert ("graph", "relabel") in paths and ("bench",) in paths and ("teach",) in paths
    assert len(service_parsers()) >= 4

"""The layout is the architecture: each service is a room that imports only `shared/` and itself.

A file in `services/X/` imports `shared` and `services.X`, never `services.Y`, `lab` or `cli`; a file in
`shared/` imports none of them. Services meet only on the key space; what composes several services (the
offline harnesses, studies, demo and benchmarks) lives in `lab/`, and the command line that joins them all
in `cli/`. Every import counts: at the top of a module, inside a function, and a module named by a string
(`importlib.import_module("services.y")`, or a string registry entry such as `"services.y.service:Cls"`).
"""

from __future__ import annotations

import ast
import importlib
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import REPO

#: the top-level packages no service and nothing in shared/ may import
COMPOSERS = ("lab", "cli")
IMPORTERS = {"import_module", "__import__"}


@dataclass(frozen=True)
class Crossing:
    file: str
    line: int
    module: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line} imports {self.module}"


def _room(rel: Path) -> str | None:
    """The room of a file: "shared", "services.X", or None for what may import anything."""
    parts = rel.parts
    if parts[0] == "shared":
        return "shared"
    if parts[0] == "services" and len(parts) > 2:
        return f"services.{parts[1]}"
    return None


def _allowed(room: str, module: str) -> bool:
    top = module.split(".")[0]
    if top in COMPOSERS:
        return False
    if top != "services":
        return True  # the standard library, third-party packages, shared
    if room == "shared":
        return False
    return module == "services" or module == room or module.startswith(room + ".")


def _absolute(node: ast.ImportFrom, rel: Path) -> list[str]:
    """The modules an ImportFrom names, relative imports resolved against the file's package."""
    if node.level:
        package = list(rel.with_suffix("").parts[:-1])
        base = package[: len(package) - node.level + 1]
        prefix = ".".join(base + ([node.module] if node.module else []))
    else:
        prefix = node.module or ""
    if prefix == "services":  # `from services import b`: the names are the services
        return [f"services.{a.name}" for a in node.names]
    return [prefix]


def _named_modules(tree: ast.AST, rel: Path) -> list[tuple[int, str]]:
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out += [(node.lineno, m) for m in _absolute(node, rel)]
        elif isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in IMPORTERS and node.args and isinstance(node.args[0], ast.Constant) \
                    and isinstance(node.args[0].value, str):
                out.append((node.lineno, node.args[0].value))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            # a module named by a string registry ("services.y.service:Cls", "lab.bench"): a lazy import
            text = node.value.split(":")[0]
            if text.split(".")[0] in ("services", *COMPOSERS) and "." in text and text.replace(".", "").replace(
                    "_", "").isalnum() and " " not in node.value:
                out.append((node.lineno, text))
    return out


def crossings(root: Path) -> list[Crossing]:
    """Every import under `root`'s services/ and shared/ that leaves its room."""
    found = []
    for path in sorted([*root.glob("services/**/*.py"), *root.glob("shared/**/*.py")]):
        rel = path.relative_to(root)
        room = _room(rel)
        if room is None:
            continue
        tree = ast.parse(path.read_text(), str(rel))
        found += [Crossing(str(rel), line, m) for line, m in _named_modules(tree, rel) if not _allowed(room, m)]
    return found


def test_no_service_imports_another_and_shared_imports_no_service() -> None:
    found = crossings(REPO)
    assert not found, (f"{len(found)} import(s) leave their room (a service imports only shared/ and itself; "
                       "shared/ imports no service; code that composes services goes in lab/):\n"
                       + "\n".join(map(str, found)))


def test_the_check_sees_every_kind_of_crossing(tmp_path: Path) -> None:
    """A crossing at the top, inside a function, relative, by import_module and by a registry string."""
    files = {
        "services/a/__init__.py": "",
        "services/a/ok.py": "import numpy\nfrom shared import keys\nfrom services.a import ok\nfrom . import ok\n",
        "services/a/top.py": "from services.b.core import f\n",
        "services/a/lazy.py": "def g():\n    from services.b import core\n    import services.b.core\n",
        "services/a/relative.py": "from ..b import core\n",
        "services/a/by_name.py": "import importlib\nm = importlib.import_module('services.b.core')\n",
        "services/a/lab.py": "from lab.demo import run\n",
        "services/a/package.py": "from services import b\n",
        "shared/registry.py": "SERVICES = {'sim': 'services.b.service:Sim'}\n",
        "shared/doc.py": '"""Uses `services.b.core` (text, not an import): see services.b."""\n',
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    found = {(c.file, c.module) for c in crossings(tmp_path)}
    assert found == {
        ("services/a/top.py", "services.b.core"),
        ("services/a/lazy.py", "services.b"),
        ("services/a/lazy.py", "services.b.core"),
        ("services/a/relative.py", "services.b"),
        ("services/a/by_name.py", "services.b.core"),
        ("services/a/lab.py", "lab.demo"),
        ("services/a/package.py", "services.b"),
        ("shared/registry.py", "services.b.service"),
    }


@pytest.mark.parametrize("command", sorted(importlib.import_module("cli.system").SERVICES))
def test_every_service_of_the_command_line_imports(command: str) -> None:
    """The one lazy registry names only what exists: a misspelt module fails here, not silently at run time."""
    from cli.system import service_class
    from shared.service import Service

    assert issubclass(service_class(command), Service)


def test_the_package_and_the_image_hold_every_top_level_package() -> None:
    """A package left out of pyproject or the Dockerfile imports in the checkout and fails once installed."""
    tops = sorted(p.name for p in REPO.iterdir() if (p / "__init__.py").is_file() and p.name != "tests")
    assert {"shared", "services", "lab", "cli"} <= set(tops)
    pyproject = (REPO / "pyproject.toml").read_text()
    dockerfile = (REPO / "Dockerfile").read_text()
    for top in tops:
        assert f'"{top}*"' in pyproject, f"pyproject.toml's packages do not include {top}"
        assert f"COPY {top} ./{top}" in dockerfile, f"the Dockerfile does not copy {top}/"

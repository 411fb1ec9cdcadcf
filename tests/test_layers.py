"""The packages' layers, read from the source with ``ast`` (nothing is imported).

Order: ``topologies < agent < simworld < viz < flowswarm``. A module may import
from its own package and the ones below it, never from above, and there is no
cycle between packages. Every import counts: at module level, inside functions,
and under ``if TYPE_CHECKING:``.

Two more ownership rules: :mod:`agent.keys` builds every Zenoh key expression,
and :mod:`agent.codec` alone packs and unpacks msgpack.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
ORDER = ("topologies", "agent", "simworld", "viz", "flowswarm")
RANK = {name: rank for rank, name in enumerate(ORDER)}
#: The one module that builds key expressions, and the one that speaks msgpack.
KEYS_MODULE, CODEC_MODULE = "agent.keys", "agent.codec"
#: Fragments of flowswarm key expressions (``<prefix>/edge/<src>/<dst>``, ...).
KEY_FRAGMENT = re.compile(r"/(edge|world|alive|agent)/|/world/(truth|control|run)$"
                          r"|/(cmd|state)$")
MSGPACK_CALLS = {"packb", "unpackb", "dumps", "loads"}


@dataclass(frozen=True)
class Import:
    """One import statement's target, where it is."""

    module: str  # the importing module, e.g. "agent.step"
    line: int
    target: str  # the imported module, e.g. "simworld.truth"

    @property
    def source_package(self) -> str:
        return self.module.split(".")[0]

    @property
    def target_package(self) -> str:
        return self.target.split(".")[0]

    def __str__(self) -> str:
        return f"{self.module} (line {self.line}) imports {self.target}"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def sources() -> dict[str, tuple[Path, str]]:
    """Every module of the layered packages: name -> (path, source text)."""
    found = {}
    for package in ORDER:
        for path in sorted((REPO / package).rglob("*.py")):
            found[module_name(path)] = (path, path.read_text())
    return found


def imports_of(module: str, text: str, is_package: bool = False) -> list[Import]:
    """Every import in ``text`` (all nesting levels), relative ones resolved."""
    found = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            found += [Import(module, node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                if not is_package:
                    base = base[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append(Import(module, node.lineno, target))
    return found


def upward(imports: list[Import]) -> list[Import]:
    """Imports of a package above the importer's."""
    return [i for i in imports if i.target_package in RANK
            and RANK[i.target_package] > RANK[i.source_package]]


def package_cycles(imports: list[Import]) -> list[list[Import]]:
    """Cycles of the package graph, each as the imports that close it."""
    edges: dict[str, dict[str, Import]] = {}
    for item in imports:
        a, b = item.source_package, item.target_package
        if b in RANK and a != b:
            edges.setdefault(a, {}).setdefault(b, item)
    cycles, seen = [], set()

    def visit(node: str, path: list[str]) -> None:
        for nxt in sorted(edges.get(node, {})):
            if nxt in path:
                loop = path[path.index(nxt):] + [nxt]
                key = frozenset(zip(loop, loop[1:], strict=False))
                if key not in seen:
                    seen.add(key)
                    cycles.append([edges[x][y] for x, y in zip(loop, loop[1:], strict=False)])
            else:
                visit(nxt, [*path, nxt])

    for start in sorted(edges):
        visit(start, [start])
    return cycles


def all_imports() -> list[Import]:
    found = []
    for name, (path, text) in sources().items():
        found += imports_of(name, text, is_package=path.name == "__init__.py")
    return found


# ------------------------------------------------------------------ the layers


def test_every_package_is_found() -> None:
    names = sources()
    for package in ORDER:
        assert package in names, package
    assert {"agent.spec", "agent.keys", "agent.codec", "simworld.engine", "viz.node",
            "flowswarm.cli", "topologies.graph"} <= set(names)


def test_no_module_imports_a_package_above_its_own() -> None:
    bad = upward(all_imports())
    assert not bad, (
        f"imports against the order {' < '.join(ORDER)}:\n  "
        + "\n  ".join(map(str, bad))
    )


def test_no_cycle_between_packages() -> None:
    cycles = package_cycles(all_imports())
    assert not cycles, "cycles between packages:\n  " + "\n  ".join(
        " -> ".join(str(item) for item in cycle) for cycle in cycles)


def test_the_walk_sees_nested_and_type_checking_imports() -> None:
    imports = all_imports()
    targets = {(i.module, i.target) for i in imports}
    # under `if TYPE_CHECKING:` in agent.consensus (it no longer imports agent.spec at all:
    # build_method takes what it uses)
    assert ("agent.consensus", "agent.exchange") in targets
    assert ("agent.consensus", "agent.spec") not in targets
    # and the ordinary downward ones (the synthetic cases below show every form of
    # import on its own, inside functions too)
    assert ("agent.spec", "topologies.graph") in targets
    assert any(i.source_package == "flowswarm" and i.target_package == "viz" for i in imports)


SYNTHETIC = {
    "top level": ("agent.step", "import simworld.truth\n", "agent.step (line 1) imports "
                  "simworld.truth"),
    "from": ("topologies.graph", "\n\nfrom agent.errors import ConfigError\n",
             "topologies.graph (line 3) imports agent.errors"),
    "in a function": ("simworld.engine", "def f():\n    from viz import node\n",
                      "simworld.engine (line 2) imports viz"),
    "type checking": ("agent.spec", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                      "    from flowswarm.cli import main\n",
                      "agent.spec (line 3) imports flowswarm.cli"),
    "relative": ("flowswarm.bench.engine", "from ..cli import main\n", None),
}


@pytest.mark.parametrize("case", sorted(SYNTHETIC))
def test_the_check_names_the_module_and_the_import(case: str) -> None:
    module, text, message = SYNTHETIC[case]
    bad = upward(imports_of(module, text))
    if message is None:  # a relative import inside the package is resolved and allowed
        assert not bad and imports_of(module, text)[0].target == "flowswarm.cli"
    else:
        assert [str(item) for item in bad] == [message]


def test_the_cycle_check_finds_a_cycle() -> None:
    imports = [*imports_of("agent.step", "import simworld.truth\n"),
               *imports_of("simworld.truth", "from agent.step import Fix\n"),
               *imports_of("viz.node", "import simworld\n")]
    cycles = package_cycles(imports)
    assert len(cycles) == 1
    assert {str(item) for item in cycles[0]} == {
        "agent.step (line 1) imports simworld.truth", "simworld.truth (line 1) imports agent.step"}


# ------------------------------------------------------------------ ownership


def strings_of(text: str) -> list[tuple[int, str]]:
    """Every string literal (f-string pieces included) but docstrings."""
    tree = ast.parse(text)
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                docstrings.add(id(body[0].value))
    return [(node.lineno, node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str)
            and id(node) not in docstrings]


def key_strings(text: str) -> list[tuple[int, str]]:
    return [(line, value) for line, value in strings_of(text) if KEY_FRAGMENT.search(value)]


def test_the_key_check_sees_f_strings() -> None:
    assert key_strings('k = f"{prefix}/edge/{src}/{dst}"\n') == [(1, "/edge/")]
    assert key_strings('k = f"{p}/world/fix/{agent}"\n') == [(1, "/world/fix/")]
    assert key_strings('k = prefix + "/alive/world/"\n') == [(1, "/alive/world/")]
    assert key_strings('"""Docstring naming <prefix>/edge/<src>/<dst>."""\n') == []
    assert key_strings('path = "swarm/agents"\nurl = "tcp/127.0.0.1:7447"\n') == []


def test_only_agent_keys_builds_key_expressions() -> None:
    found = []
    for name, (_, text) in sources().items():
        if name == KEYS_MODULE:
            assert key_strings(text), "the check no longer sees agent/keys.py's keys"
            continue
        found += [f"{name} (line {line}): {value!r}" for line, value in key_strings(text)]
    assert not found, ("key expressions built outside agent/keys.py (add a method to "
                       "agent.keys.Keys):\n  " + "\n  ".join(found))


def msgpack_uses(text: str) -> list[tuple[int, str]]:
    """Calls of msgpack's packb/unpackb (and aliases), however msgpack was imported."""
    tree = ast.parse(text)
    module_names, function_names = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            module_names |= {a.asname or a.name for a in node.names if a.name == "msgpack"}
        elif isinstance(node, ast.ImportFrom) and node.module == "msgpack":
            function_names |= {a.asname or a.name for a in node.names
                               if a.name in MSGPACK_CALLS}
    uses = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        if (isinstance(func, ast.Attribute) and func.attr in MSGPACK_CALLS
                and isinstance(func.value, ast.Name) and func.value.id in module_names):
            uses.append((node.lineno, f"{func.value.id}.{func.attr}"))
        elif isinstance(func, ast.Name) and func.id in function_names:
            uses.append((node.lineno, func.id))
    return uses


def test_the_msgpack_check_sees_aliases() -> None:
    assert msgpack_uses("import msgpack as m\nm.packb({})\n") == [(2, "m.packb")]
    assert msgpack_uses("from msgpack import unpackb\nunpackb(b'')\n") == [(2, "unpackb")]
    assert msgpack_uses("import json\njson.loads('1')\n") == []


def test_only_agent_codec_packs_and_unpacks_msgpack() -> None:
    found = []
    for name, (_, text) in sources().items():
        uses = msgpack_uses(text)
        if name == CODEC_MODULE:
            assert {use for _, use in uses} == {"msgpack.packb", "msgpack.unpackb"}
            continue
        found += [f"{name} (line {line}): {use}" for line, use in uses]
    assert not found, "msgpack used outside agent/codec.py:\n  " + "\n  ".join(found)

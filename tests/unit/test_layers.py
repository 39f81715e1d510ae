"""The package reads as a stack: every import of a ``dtcp_bench`` module points down the table below (or to
``report``, the leaf beside them), no two modules import each other, and ``scoring``/``report`` stay free of
torch and gymnasium. Every ``import`` in a module counts, wherever it stands (function bodies and
``if TYPE_CHECKING:`` blocks too): a lazy import is still a dependency.

The table (also in the README's layout section; the project's DESIGN.md states the rules):

    0  types, errors, config, fileio, provenance   the base
    1  world, sensors, scoring                     the simulation and the leaderboard rules
    2  rollout                                     one episode, one way: scorer, drive, agent specs, pools
    3  experts, data, models
    4  train, policy
    5  evaluate                                    never imports models, train or experts
    6  study, cost
    7  cli, expert_cli
    report                                         a leaf: imports only types, errors, scoring

Within a tier, the pairs in SIDEWAYS may import each other's modules (there is still no cycle).

Not seen: imports made at run time by name (``importlib``, agent specs' entry points), and the edge from a
submodule import to its package's ``__init__`` (Python runs it first, but counting it would make every
package that re-exports its modules a cycle).
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "dtcp_bench"

TIERS: dict[str, int] = {
    "types": 0,
    "errors": 0,
    "config": 0,
    "fileio": 0,
    "provenance": 0,
    "": 1,  # dtcp_bench/__init__.py: registers the envs (imports world.registration)
    "world": 1,
    "sensors": 1,
    "scoring": 1,
    "rollout": 2,
    "experts": 3,
    "data": 3,
    "models": 3,
    "train": 4,
    "policy": 4,
    "evaluate": 5,
    "study": 6,
    "cost": 6,
    "cli": 7,
    "expert_cli": 7,
}
REPORT = "report"
REPORT_MAY_IMPORT = frozenset({"types", "errors", "scoring"})
# (importer, imported) within one tier
SIDEWAYS = frozenset(
    {
        ("", "world"),
        ("config", "errors"),
        ("world", "sensors"),
        ("sensors", "world"),
        ("world", "scoring"),
        ("models", "data"),
        ("cost", "study"),
        ("cli", "expert_cli"),
    }
)
FORBIDDEN = frozenset(  # DESIGN's explicit rules that the tiers alone would allow
    {("evaluate", "models"), ("evaluate", "train"), ("evaluate", "experts"), ("policy", "train")}
)
NO_HEAVY = ("scoring", REPORT)
HEAVY = ("torch", "gymnasium", "highway_env")


def module_name(path: Path, root: Path = PACKAGE) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(module: str, source: str, is_package: bool, known: set[str]) -> tuple[set[str], set[str]]:
    """(project modules, top-level third-party names) that ``source`` imports anywhere in its body. ``from
    pkg import name`` counts as an import of ``pkg.name`` when that is a module, else of ``pkg``."""
    here = module if is_package else module.rpartition(".")[0]
    project: set[str] = set()
    external: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                (project if alias.name.startswith("dtcp_bench") else external).add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")[: len(here.split(".")) - (node.level - 1)]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            if not name.startswith("dtcp_bench"):
                external.add(name)
                continue
            for alias in node.names:
                sub = f"{name}.{alias.name}"
                project.add(sub if sub in known else name)
    project.discard(module)
    return project, {name.split(".")[0] for name in external}


def import_graph(root: Path = PACKAGE) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """The package's import graph (module -> project modules) and each module's third-party imports."""
    files = {module_name(p, root): p for p in sorted(root.rglob("*.py"))}
    known = set(files)
    graph: dict[str, set[str]] = {}
    external: dict[str, set[str]] = {}
    for module, path in files.items():
        graph[module], external[module] = imports_of(
            module, path.read_text(), path.name == "__init__.py", known
        )
    return graph, external


def area(module: str) -> str:
    """``dtcp_bench.world.env`` -> ``world``; ``dtcp_bench.cli`` -> ``cli``; ``dtcp_bench`` -> ``""``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def direction_violations(graph: Mapping[str, Iterable[str]]) -> list[str]:
    """Every import that points the wrong way through the table."""
    found = []
    for module, targets in sorted(graph.items()):
        a = area(module)
        for target in sorted(targets):
            b = area(target)
            if a == b or b == "":  # inside one area; the package root runs first anyway
                continue
            if a == REPORT:
                ok = b in REPORT_MAY_IMPORT
            elif b == REPORT:
                ok = TIERS.get(a, 0) > 0  # every stage may read results through report; the base may not
            elif a not in TIERS or b not in TIERS:
                found.append(f"{module} -> {target}: {a or b!r} is not in the table of tiers")
                continue
            else:
                ok = (TIERS[b] < TIERS[a] or (a, b) in SIDEWAYS) and (a, b) not in FORBIDDEN
            if not ok:
                found.append(f"{module} -> {target} ({a} may not import {b})")
    return found


def cycles(graph: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, edges = work[-1]
            advanced = False
            for nxt in edges:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph.get(nxt, ())))))
                    advanced = True
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


GRAPH, EXTERNAL = import_graph()


def test_every_area_of_the_package_is_in_the_table() -> None:
    areas = {area(m) for m in GRAPH}
    assert areas - set(TIERS) - {REPORT} == set()


def test_imports_point_down_the_stack() -> None:
    assert direction_violations(GRAPH) == []


def test_no_two_modules_import_each_other() -> None:
    assert cycles(GRAPH) == []


@pytest.mark.parametrize("leaf", NO_HEAVY)
def test_scoring_and_report_import_neither_torch_nor_gymnasium(leaf: str) -> None:
    heavy = {m: sorted(EXTERNAL[m] & set(HEAVY)) for m in GRAPH if area(m) == leaf}
    assert {m: names for m, names in heavy.items() if names} == {}


@pytest.mark.parametrize(
    ("importer", "imported", "why"),
    [
        ("dtcp_bench.data.collect", "dtcp_bench.evaluate.runner", "data may not import evaluate"),
        ("dtcp_bench.world.env", "dtcp_bench.rollout.drive", "world may not import rollout"),
        ("dtcp_bench.evaluate.runner", "dtcp_bench.models.tcp", "evaluate may not import models"),
        ("dtcp_bench.report.build", "dtcp_bench.evaluate.results", "report may not import evaluate"),
        ("dtcp_bench.policy.agent", "dtcp_bench.train.loop", "policy may not import train"),
        ("dtcp_bench.types", "dtcp_bench.report.stats", "types may not import report"),
    ],
)
def test_a_planted_upward_import_is_caught(importer: str, imported: str, why: str) -> None:
    planted = {m: set(t) for m, t in GRAPH.items()}
    planted[importer].add(imported)
    new = set(direction_violations(planted)) - set(direction_violations(GRAPH))
    assert new == {f"{importer} -> {imported} ({why})"}


def test_a_planted_cycle_is_caught() -> None:
    planted = {m: set(t) for m, t in GRAPH.items()}
    planted["dtcp_bench.rollout.scorer"].add("dtcp_bench.rollout.drive")  # drive imports scorer
    new = [c for c in cycles(planted) if c not in cycles(GRAPH)]
    assert new == [["dtcp_bench.rollout.drive", "dtcp_bench.rollout.scorer"]]


def test_imports_are_read_from_function_bodies_and_relative_forms() -> None:
    source = (
        "from __future__ import annotations\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from dtcp_bench.world import town\n"
        "def f():\n    import torch\n    from . import drive\n    from ..scoring import scores\n"
    )
    known = {"dtcp_bench.world.town", "dtcp_bench.rollout.drive", "dtcp_bench.scoring.scores"}
    project, external = imports_of("dtcp_bench.rollout.scorer", source, False, known)
    assert project == known
    assert external == {"__future__", "typing", "torch"}

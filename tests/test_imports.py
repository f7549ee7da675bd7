"""Import direction between the packages, read from the source with ``ast`` (nothing is imported).

The rules of docs/interfaces.md (first section), for every import in a file, function-level ones
included:
  * ``losses`` imports torch, the standard library and itself only;
  * ``rollout`` and ``planning_eval`` import neither ``distill`` nor each other, and
    ``planning_eval`` imports neither torch nor ``losses`` (it is numpy only);
  * no package file imports the entry points ``train`` / ``eval``, and those two do not import
    each other;
  * inside ``distill``, the sub-packages are layers: ``qwen3`` < ``training`` < ``evaluation`` <
    ``experiment``; a module imports its own layer and those below, never one above;
  * no import cycle among the ``distill`` modules, counting every import that can run (function-level
    ones included; only those under ``if TYPE_CHECKING:`` are left out): no two modules import
    each other, directly or around a loop.

Relative imports are resolved against the file's package; ``from pkg import name`` counts as an
import of ``pkg.name`` when that is a module of the repository, else of ``pkg``.
"""
from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("losses", "rollout", "planning_eval", "distill")
ENTRY_POINTS = ("train", "eval")

# Top-level names a package may not import (every import), and for ``losses`` all it may import.
FORBIDDEN = {
    "rollout": {"distill", "planning_eval", *ENTRY_POINTS},
    "planning_eval": {"torch", "distill", "rollout", "losses", *ENTRY_POINTS},
    "distill": set(ENTRY_POINTS),
    "losses": set(ENTRY_POINTS),
    "train": {"eval"},
    "eval": {"train"},
}
ALLOWED_ONLY = {"losses": set(sys.stdlib_module_names) | {"torch", "losses"}}
# distill's sub-packages, lowest first: each imports only its own layer and those below.
LAYERS = ("qwen3", "training", "evaluation", "experiment")


@dataclass(frozen=True)
class Import:
    source: str  # importing module, e.g. "planning_eval.commands"
    target: str  # absolute dotted name imported, e.g. "planning_eval.baselines"
    where: str  # "planning_eval/commands.py:19"
    module_level: bool  # runs when the importing module is imported
    type_checking: bool = False  # under ``if TYPE_CHECKING:``: never runs


def module_name(root: Path, path: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(root: Path, dotted: str) -> bool:
    base = root.joinpath(*dotted.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def source_files(root: Path) -> list[Path]:
    files = [p for pkg in PACKAGES for p in sorted((root / pkg).rglob("*.py"))]
    return files + [root / f"{e}.py" for e in ENTRY_POINTS if (root / f"{e}.py").is_file()]


def _type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def file_imports(root: Path, path: Path) -> list[Import]:
    """Every import statement of ``path``, resolved to absolute names."""
    source = module_name(root, path)
    package = source if path.name == "__init__.py" else source.rpartition(".")[0]
    rel = path.relative_to(root)
    out: list[Import] = []

    def add(target: str, node: ast.stmt, module_level: bool, type_checking: bool) -> None:
        out.append(Import(source, target, f"{rel}:{node.lineno}", module_level, type_checking))

    def visit(node: ast.AST, module_level: bool, type_checking: bool = False) -> None:
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node, module_level, type_checking)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".") if package else []
                if node.level - 1 > len(parts) or (node.level - 1 == len(parts) and not node.module):
                    raise ValueError(f"{rel}:{node.lineno}: relative import beyond the top-level package")
                base = ".".join(parts[:len(parts) - (node.level - 1)] + ([node.module] if node.module else []))
            else:
                base = node.module
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                add(sub if alias.name != "*" and is_module(root, sub) else base, node, module_level, type_checking)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            for child in ast.iter_child_nodes(node):
                visit(child, False, type_checking)
        elif isinstance(node, ast.If) and _type_checking(node.test):
            for child in node.body:
                visit(child, False, True)
            for child in node.orelse:
                visit(child, module_level, type_checking)
        else:
            for child in ast.iter_child_nodes(node):
                visit(child, module_level, type_checking)

    visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)), True)
    return out


def all_imports(root: Path) -> list[Import]:
    return [imp for path in source_files(root) for imp in file_imports(root, path)]


def direction_violations(imports: list[Import]) -> list[str]:
    bad = []
    for imp in imports:
        owner, top = imp.source.split(".")[0], imp.target.split(".")[0]
        if top in FORBIDDEN.get(owner, ()):
            bad.append(f"{imp.where}: {owner} imports {imp.target}")
        elif owner in ALLOWED_ONLY and top not in ALLOWED_ONLY[owner]:
            bad.append(f"{imp.where}: {owner} imports {imp.target} (only torch and the standard library)")
    return bad


def layer_violations(imports: list[Import], layers: tuple[str, ...] = LAYERS) -> list[str]:
    """Imports inside ``distill`` that point from a sub-package to one above it in ``layers``."""
    def layer(dotted: str) -> int | None:
        parts = dotted.split(".")
        return layers.index(parts[1]) if len(parts) > 1 and parts[1] in layers else None

    bad = []
    for imp in imports:
        if imp.source.split(".")[0] != "distill" or imp.target.split(".")[0] != "distill":
            continue
        here, there = layer(imp.source), layer(imp.target)
        if there is not None and (here is None or there > here):
            bad.append(f"{imp.where}: {imp.source} imports {imp.target}, a layer above it")
    return bad


def import_cycles(imports: list[Import], package: str, module_level_only: bool = False) -> list[list[str]]:
    """Cycles (each as a closed path of modules) in the import graph of ``package``: every import
    that can run (function-level included, TYPE_CHECKING left out), or the module-level ones only."""
    graph: dict[str, set[str]] = {}
    for imp in imports:
        counted = imp.module_level if module_level_only else not imp.type_checking
        if counted and imp.source.split(".")[0] == package and imp.target.split(".")[0] == package:
            if imp.target != imp.source:
                graph.setdefault(imp.source, set()).add(imp.target)
    cycles, state = [], {}  # state: 1 = on the current path, 2 = done

    def dfs(node: str, path: list[str]) -> None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                dfs(nxt, path)
        path.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            dfs(node, [])
    return cycles


def _where(imports: list[Import], cycle: list[str]) -> str:
    hops = []
    for a, b in zip(cycle, cycle[1:]):
        at = next(i.where for i in imports if not i.type_checking and i.source == a and i.target == b)
        hops.append(f"{a} -> {b} ({at})")
    return "; ".join(hops)


# ---- the repository ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def repo_imports() -> list[Import]:
    return all_imports(ROOT)


def test_every_package_and_entry_point_is_read(repo_imports):
    sources = {imp.source.split(".")[0] for imp in repo_imports}
    assert sources == set(PACKAGES) | set(ENTRY_POINTS)


def test_import_direction(repo_imports):
    assert direction_violations(repo_imports) == []


def test_distill_layers_import_downwards_only(repo_imports):
    assert layer_violations(repo_imports) == []


def test_every_distill_module_lies_in_a_layer():
    loose = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "distill").glob("*.py") if p.name != "__init__.py")
    assert loose == []
    assert sorted(p.name for p in (ROOT / "distill").iterdir() if (p / "__init__.py").is_file()) == sorted(LAYERS)


def test_no_import_cycle_in_distill(repo_imports):
    cycles = import_cycles(repo_imports, "distill")
    assert not cycles, "\n".join(_where(repo_imports, c) for c in cycles)


def test_model_and_checkpoint_io_import_one_way(repo_imports):
    edges = {(i.source, i.target) for i in repo_imports if i.source.startswith("distill.")}
    assert ("distill.qwen3.model", "distill.qwen3.hf_io") in edges
    assert ("distill.qwen3.hf_io", "distill.qwen3.config") in edges
    assert not any(s == "distill.qwen3.hf_io" and t == "distill.qwen3.model" for s, t in edges)
    assert not any(s == "distill.qwen3.config" and t.startswith("distill") for s, t in edges)


# ---- the checker itself, on a made-up tree ----------------------------------------------------
def _write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_checker_finds_violations_and_cycles(tmp_path):
    for pkg in PACKAGES:
        _write(tmp_path, f"{pkg}/__init__.py", "")
    _write(tmp_path, "losses/a.py", "import json\nfrom . import b\n\ndef f():\n    import numpy\n")
    _write(tmp_path, "losses/b.py", "from .a import f\n")
    _write(tmp_path, "planning_eval/x.py", "def g():\n    import torch\n")
    _write(tmp_path, "rollout/r.py", "from planning_eval import x\n")
    _write(tmp_path, "distill/a.py", "from distill import b\n")
    _write(tmp_path, "distill/b.py", "import distill.c\n")
    _write(tmp_path, "distill/c.py", "from distill.a import thing\n\ndef h():\n    import eval\n")
    _write(tmp_path, "distill/d.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from distill import e\n")
    _write(tmp_path, "distill/e.py", "from distill import d\n")
    imports = all_imports(tmp_path)
    assert Import("losses.a", "losses.b", "losses/a.py:2", True) in imports
    assert sorted(direction_violations(imports)) == [
        "distill/c.py:4: distill imports eval",
        "losses/a.py:5: losses imports numpy (only torch and the standard library)",
        "planning_eval/x.py:2: planning_eval imports torch",
        "rollout/r.py:1: rollout imports planning_eval.x"]
    assert import_cycles(imports, "distill") == [["distill.a", "distill.b", "distill.c", "distill.a"]]
    assert import_cycles(imports, "losses") == [["losses.a", "losses.b", "losses.a"]]


def test_checker_follows_function_level_imports_and_layers(tmp_path):
    for pkg in PACKAGES:
        _write(tmp_path, f"{pkg}/__init__.py", "")
    for layer in LAYERS:
        _write(tmp_path, f"distill/{layer}/__init__.py", "")
    _write(tmp_path, "distill/qwen3/m.py", "def f():\n    from distill.training import t\n")  # upward
    _write(tmp_path, "distill/training/t.py", "from distill.qwen3 import m\n")  # down: allowed
    _write(tmp_path, "distill/experiment/p.py", "from distill.experiment import r\n")
    _write(tmp_path, "distill/experiment/r.py", "def g():\n    from distill.experiment.p import x\n")
    _write(tmp_path, "distill/evaluation/e.py",
           "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from distill.experiment import p\n")
    imports = all_imports(tmp_path)
    assert layer_violations(imports) == [
        "distill/evaluation/e.py:3: distill.evaluation.e imports distill.experiment.p, a layer above it",
        "distill/qwen3/m.py:2: distill.qwen3.m imports distill.training.t, a layer above it"]
    assert import_cycles(imports, "distill") == [
        ["distill.experiment.p", "distill.experiment.r", "distill.experiment.p"],
        ["distill.qwen3.m", "distill.training.t", "distill.qwen3.m"]]
    assert import_cycles(imports, "distill", module_level_only=True) == []

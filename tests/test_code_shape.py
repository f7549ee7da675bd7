"""How the code of ``distill`` reads, checked on the source with ``ast`` (docs/interfaces.md):
no function over 80 lines, no module docstring over 25 lines, imports at the top of each file
(a function may import only the optional heavy packages named in ``LATE_IMPORTS``), and no text in
the tree that numbers the project's issues."""
from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_FUNCTION_LINES = 80
MAX_MODULE_DOCSTRING_LINES = 25
# What a function may import when it runs: heavy or optional packages that most callers never need
# (a dotted name covers its submodules).
LATE_IMPORTS = {"matplotlib", "tqdm", "transformers", "torch.utils.tensorboard"}


def _files() -> list[Path]:
    return sorted((ROOT / "distill").rglob("*.py"))


def long_functions(path: Path, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    return [f"{rel}:{n.lineno} {n.name}: {n.end_lineno - n.lineno + 1} lines" for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > limit]


def docstring_lines(path: Path) -> int:
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")), clean=False)
    return 0 if doc is None else len(doc.strip("\n").splitlines())


def late_imports(path: Path, allowed: set[str] = LATE_IMPORTS) -> list[str]:
    """Imports inside a function of packages other than ``allowed``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    bad = []
    for fn in ast.walk(tree):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(fn):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [f"{node.module or '.'}.{a.name}" for a in node.names] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                if not any(name == a or name.startswith(a + ".") for a in allowed):
                    bad.append(f"{rel}:{node.lineno} {fn.name}: imports {name}")
    return sorted(set(bad))


@pytest.mark.parametrize("path", _files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_function_over_80_lines(path):
    assert long_functions(path) == []


@pytest.mark.parametrize("path", _files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_module_docstring_at_most_25_lines(path):
    assert docstring_lines(path) <= MAX_MODULE_DOCSTRING_LINES


@pytest.mark.parametrize("path", _files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_imports_at_the_top(path):
    assert late_imports(path) == []


def test_no_issue_numbers_in_the_tree():
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    pattern = re.compile("[Ii]ssue" + r" [0-9]+")  # split, so that this file does not match itself
    hits = []
    for name in files:
        path = ROOT / name
        if not path.is_file() or path.suffix in (".png", ".pkl", ".safetensors", ".gz"):
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        hits += [f"{name}:{i}" for i, line in enumerate(text.splitlines(), 1) if pattern.search(line)]
    assert hits == []


def test_the_checks_find_what_they_look_for(tmp_path):
    src = tmp_path / "m.py"
    body = "\n".join(f"    x{i} = {i}" for i in range(80))
    doc = "\n".join(f"line {i}" for i in range(26))
    src.write_text(f'"""{doc}"""\nimport os\n\n\ndef f():\n    import json\n    import tqdm\n{body}\n')
    assert long_functions(src) == [f"{src}:30 f: 83 lines"]
    assert docstring_lines(src) == 26
    assert late_imports(src) == [f"{src}:31 f: imports json"]

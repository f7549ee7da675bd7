"""docs/interfaces.md names only what exists: every name it lists imports, every call matches.

Reading rules (stated in the document's introduction):
  * Headings (``#``...) name the modules of their section: the words of the heading that start
    with a package (``losses``, ``rollout``, ``planning_eval``, ``distill``).
  * A backticked span is looked up when it starts with a package name (from the top), with the
    placeholder ``model`` (a small ``distill.qwen3.model.CausalLM``), with a capital letter, or is a
    call ``name(...)``; the last two in the section's modules, in order. Attributes are followed
    with ``getattr``; a dataclass field without a default counts as an attribute of its class.
  * ``python -m MODULE ...`` must import; a span whose first word ends in ``.py`` names a file of
    the repository. Other spans (lowercase words, values, options, paths such as ``DIR/gt``) are
    prose.
  * A call's parameters: names in the order of the signature, ``*`` exactly where the
    keyword-only ones begin, ``*args`` / ``**kwargs`` for the variadic ones, all of them unless a
    bare ``...`` stands for the rest; a default written as a Python literal (not ``...``) must
    equal the signature's. Text after a name (``input_ids (B,T)``) is a comment.
The document must have a section for each package and no "issue N" words.
"""
from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import re
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "interfaces.md"
PACKAGES = ("losses", "rollout", "planning_eval", "distill")
_NAME = re.compile(r"([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)")
_PARAM = re.compile(r"(\*{0,2})([A-Za-z_]\w*)(?:\s*=\s*(.*)|\s+.*)?$", re.S)
_FIELD = object()  # a dataclass field reached as a class attribute


def _tiny_model():
    from distill.qwen3.model import CausalLM
    from distill_helpers import tiny_qwen3_config

    return CausalLM(tiny_qwen3_config(), seed=0)


PLACEHOLDERS = {"model": _tiny_model}


# ---- reading the document ---------------------------------------------------------------------
def heading_modules(line: str) -> list[str]:
    words = re.findall(r"[A-Za-z_][\w.]*", line)
    return [w.rstrip(".") for w in words if w.split(".")[0] in PACKAGES]


def doc_spans(text: str) -> list[tuple[int, str, tuple[str, ...]]]:
    """(line number, span, section modules) of every inline code span outside fenced blocks."""
    spans, modules, fenced = [], (), False
    for number, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            continue
        if line.startswith("#"):
            modules = tuple(heading_modules(line))
            continue
        spans += [(number, s, modules) for s in re.findall(r"`([^`]+)`", line)]
    return spans


def _scan(text: str, start: int = 0):
    """Each character of ``text`` from ``start``: (index, character, bracket depth after it, whether it
    is part of a quoted string, its quotes included)."""
    depth, quote = 0, None
    for i in range(start, len(text)):
        c = text[i]
        if quote or c in "'\"":
            quote = (None if c == quote else quote) if quote else c
            yield i, c, depth, True
            continue
        depth += (c in "([{") - (c in ")]}")
        yield i, c, depth, False


def _closing(text: str, start: int) -> int:
    """Index of the parenthesis closing the one at ``start``."""
    for i, c, depth, quoted in _scan(text, start):
        if not quoted and c in ")]}" and depth == 0:
            return i
    raise ValueError(f"unbalanced parentheses in {text!r}")


def _split_args(inner: str) -> list[str]:
    items, cur = [], ""
    for _, c, depth, quoted in _scan(inner):
        if not quoted and c == "," and depth == 0:
            items.append(cur.strip())
            cur = ""
            continue
        cur += c
    if cur.strip():
        items.append(cur.strip())
    return items


# ---- looking names up -------------------------------------------------------------------------
def _attr(obj, name: str):
    if hasattr(obj, name):
        return getattr(obj, name)
    if isinstance(obj, type) and dataclasses.is_dataclass(obj) and name in {f.name for f in dataclasses.fields(obj)}:
        return _FIELD
    if isinstance(obj, types.ModuleType):
        try:
            return importlib.import_module(f"{obj.__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"{obj.__name__}.{name}":
                raise
    raise LookupError(f"{getattr(obj, '__name__', type(obj).__name__)} has no {name!r}")


def resolve(dotted: str, modules=(), placeholders=None):
    """(parent, object) that ``dotted`` names; LookupError naming what is missing."""
    parts = dotted.split(".")
    placeholders = {} if placeholders is None else placeholders
    if parts[0] in placeholders:
        starts = [(placeholders[parts[0]](), parts[1:])]
    elif parts[0] in PACKAGES:
        starts = [(importlib.import_module(parts[0]), parts[1:])]
    else:
        if not modules:
            raise LookupError(f"{dotted!r} is not under a heading naming a module: spell it from its package")
        starts = [(importlib.import_module(m), parts) for m in modules]
    errors = []
    for obj, rest in starts:
        parent = None
        try:
            for part in rest:
                if obj is _FIELD:
                    raise LookupError(f"{part!r} after a dataclass field")
                parent, obj = obj, _attr(obj, part)
            return parent, obj
        except LookupError as e:
            errors.append(str(e))
    raise LookupError(f"{dotted!r} not found: " + "; ".join(errors))


def _signature(parent, obj, name: str):
    target = obj
    try:
        import torch

        if isinstance(obj, torch.nn.Module):
            target = obj.forward
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    try:
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return None
    params = list(sig.parameters.values())
    if isinstance(parent, type) and inspect.isfunction(inspect.getattr_static(parent, name, None)):
        params = params[1:]  # a method read off its class: ``self`` is not written
    return params


def check_call(params, args_text: str, where: str) -> None:
    """The written parameter list ``args_text`` against ``params`` (rules in the module docstring)."""
    written, open_ended, keyword_only = [], False, False
    for item in _split_args(args_text):
        if item == "...":
            open_ended = True
            continue
        if item == "*":
            keyword_only = True
            continue
        if item == "/":
            continue
        m = _PARAM.match(item)
        if not m:
            raise AssertionError(f"{where}: cannot read parameter {item!r}")
        stars, name, default = m.groups()
        if stars == "*":
            keyword_only = True
        written.append((name, stars, keyword_only, default))
    by_name = {p.name: p for p in params}
    kinds = {"*": inspect.Parameter.VAR_POSITIONAL, "**": inspect.Parameter.VAR_KEYWORD}
    for name, stars, kw, default in written:
        p = by_name.get(name)
        if p is None:
            raise AssertionError(f"{where}: no parameter {name!r} (the signature has {list(by_name)})")
        if stars:
            assert p.kind == kinds[stars], f"{where}: {name!r} is {p.kind.description}, not {stars}{name}"
        elif kw != (p.kind == inspect.Parameter.KEYWORD_ONLY):
            raise AssertionError(f"{where}: {name!r} is {p.kind.description} but is written "
                                 f"{'after' if kw else 'before'} '*'")
        if default is not None:
            try:
                value = ast.literal_eval(default.strip())
            except (ValueError, SyntaxError):
                continue  # an expression or a comment: not compared
            if value is Ellipsis:
                continue
            assert p.default is not inspect.Parameter.empty, f"{where}: {name!r} has no default"
            assert p.default == value, f"{where}: {name!r} defaults to {p.default!r}, not {value!r}"
    names = [n for n, *_ in written]
    order = [p.name for p in params if p.name in names]
    assert names == order, f"{where}: parameters written in the order {names}, the signature has {order}"
    if not open_ended:
        missing = [p.name for p in params if p.name not in names]
        assert not missing, f"{where}: parameters {missing} are not written (add them, or '...')"


def check_span(span: str, modules=(), where: str = "", placeholders=None) -> bool:
    """Check one backticked span; False when it is prose (nothing to look up)."""
    where = where or span
    words = span.split()
    if words[0] == "python" and len(words) > 1:
        if words[1] == "-m" and len(words) > 2:
            importlib.import_module(words[2])
            return True
        span, words = " ".join(words[1:]), words[1:]
    if words[0].endswith(".py"):
        assert (ROOT / words[0]).is_file(), f"{where}: no file {words[0]}"
        return True
    m = _NAME.match(span)
    if not m:
        return False
    dotted, rest = m.group(1), span[m.end():]
    if rest.startswith("/"):
        return False  # a path
    first = dotted.split(".")[0]
    placeholders = PLACEHOLDERS if placeholders is None else placeholders
    call = rest.startswith("(")
    if not (first in PACKAGES or first in placeholders or call
            or (first[0].isupper() and first not in ("True", "False", "None"))):
        return False
    try:
        parent, obj = resolve(dotted, modules, placeholders)
    except LookupError as e:
        raise AssertionError(f"{where}: {e}") from None
    if call:
        params = _signature(parent, obj, dotted.split(".")[-1])
        if params is not None:
            check_call(params, rest[1:_closing(rest, 0)], where)
    return True


# ---- the document -----------------------------------------------------------------------------
SPANS = doc_spans(DOC.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def placeholders():
    built = {}

    def lazy(name):
        def get():
            if name not in built:
                built[name] = PLACEHOLDERS[name]()
            return built[name]
        return get

    return {name: lazy(name) for name in PLACEHOLDERS}


@pytest.mark.parametrize("line,span,modules", SPANS, ids=[f"L{n}:{s[:40]}" for n, s, _ in SPANS])
def test_documented_name_exists(line, span, modules, placeholders):
    check_span(span, modules, f"docs/interfaces.md:{line}: `{span}`", placeholders)


def test_document_covers_every_package_and_checks_names():
    text = DOC.read_text(encoding="utf-8")
    headed = {m.split(".")[0] for line in text.splitlines() if line.startswith("#") for m in heading_modules(line)}
    assert headed >= set(PACKAGES), f"no section for {sorted(set(PACKAGES) - headed)}"
    checked = [s for _, s, mods in SPANS if check_span(s, mods)]
    assert len(checked) > 50, "the reading rules look up almost nothing: did the document's format change?"
    assert not re.search(r"\bissues? \d+", text, re.I), "docs/interfaces.md still cites issue numbers"


# ---- the checker itself -----------------------------------------------------------------------
@pytest.mark.parametrize("span,modules,message", [
    ("losses.no_such_loss(x)", (), "no_such_loss"),
    ("no_such_loss(x)", ("losses",), "no_such_loss"),
    ("Rollout.no_field", ("rollout",), "no_field"),
    ("generalized_jsd(student_logits, teacher_logits, mask=None, *, beta=0.5)", ("losses",),
     r"\['temperature', 'num_tokens', 'weights'\] are not written"),
    ("generalized_jsd(student_logits, teacher_logits, mask=None, beta=0.5, ...)", ("losses",), "before '\\*'"),
    ("generalized_jsd(student_logits, teacher_logits, *, beta=0.25, ...)", ("losses",), "defaults to 0.5"),
    ("generalized_jsd(teacher_logits, student_logits, ...)", ("losses",), "order"),
    ("generalized_jsd(student_logits, teacher_logits, *, seed=None, ...)", ("losses",), "no parameter 'seed'"),
    ("python -m planning_eval.no_such_module", (), "no_such_module"),
    ("no_such_script.py --flag", (), "no file"),
    ("Thing(x)", (), "heading naming a module"),
])
def test_checker_refuses(span, modules, message):
    with pytest.raises((AssertionError, ModuleNotFoundError), match=message):
        check_span(span, modules, placeholders={})


def test_checker_reads_fields_methods_and_prose():
    assert check_span("Rollout.finished", ("rollout",), placeholders={})
    assert check_span("Rollout.tokens", ("rollout",), placeholders={})  # a field without a default
    assert check_span("KVCache.update(layer_idx, k, v)", ("rollout",), placeholders={})  # self not written
    assert check_span("generate(model, prompts, ...)", ("rollout",), placeholders={})
    assert check_span("generalized_jsd(student_logits (N,V), teacher_logits, mask=None (N,), ...)", ("losses",),
                      placeholders={})  # text after a name is a comment
    for prose in ("weights", "return_metrics=True", "cached_nuscenes_info.pkl", "--section.field=value", "{token: 1}",
                  "DIR/gt_test", "<|im_end|>"):
        assert not check_span(prose, ("losses",), placeholders={})

"""Chat templates: which one a run renders with, how it is recognised, and how it travels.

``CHAT_TEMPLATES``: ``qwen3_nothink`` (the paper's plain ChatML) and ``qwen3`` (Qwen3's stock template,
thinking off). ``set_chat_template`` gives a tokenizer one (rule 1: a run without a teacher);
``check_student_template`` holds a student directory to the teacher's (rule 2);
``template_kind`` recognises a template by its text or by its renderings of probe chats, first
through ``render_bounded``, a transformers-like Jinja sandbox that stops a rendering past
``RENDER_STEP_LIMIT`` steps with a ``ChatTemplateError``. The templates, the rules, the probes and
what is supervised around the end of an answer are in docs/training.md ("Chat templates").
"""
from __future__ import annotations

import contextvars
import functools
import json
import re
from datetime import datetime

import jinja2
from jinja2 import nodes
from jinja2.compiler import CodeGenerator
from jinja2.ext import Extension, loopcontrols
from jinja2.sandbox import MAX_RANGE, ImmutableSandboxedEnvironment

__all__ = ["CHAT_TEMPLATES", "QWEN3_NOTHINK_TEMPLATE", "QWEN3_TEMPLATE", "ChatTemplateError", "RENDER_STEP_LIMIT",
           "render_bounded", "template_kind", "set_chat_template", "check_student_template"]

# LLaMA-Factory's qwen3_nothink: ChatML, the generation prompt is the bare assistant header.
QWEN3_NOTHINK_TEMPLATE = (
    "{%- for m in messages -%}"
    "{{- '<|im_start|>' + m['role'] + '\\n' + m['content'] + '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{- '<|im_start|>assistant\\n' -}}{%- endif -%}"
)

# The parts of Qwen3's stock template that matter for system / user / assistant chats, thinking
# disabled unless ``enable_thinking`` is true: an empty think block opens the last assistant turn
# and the generation prompt.
QWEN3_TEMPLATE = (
    "{%- set ns = namespace(last_query=-1) -%}"
    "{%- for m in messages -%}{%- if m['role'] == 'user' -%}{%- set ns.last_query = loop.index0 -%}{%- endif -%}"
    "{%- endfor -%}"
    "{%- for m in messages -%}"
    "{%- if m['role'] == 'assistant' -%}"
    "{{- '<|im_start|>assistant\\n' -}}"
    "{%- if loop.index0 > ns.last_query -%}{{- '<think>\\n\\n</think>\\n\\n' -}}{%- endif -%}"
    "{{- m['content'] + '<|im_end|>\\n' -}}"
    "{%- else -%}"
    "{{- '<|im_start|>' + m['role'] + '\\n' + m['content'] + '<|im_end|>\\n' -}}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}"
    "{{- '<|im_start|>assistant\\n' -}}"
    "{%- if enable_thinking is not defined or enable_thinking is false -%}{{- '<think>\\n\\n</think>\\n\\n' -}}"
    "{%- endif -%}"
    "{%- endif -%}"
)

CHAT_TEMPLATES = {"qwen3_nothink": QWEN3_NOTHINK_TEMPLATE, "qwen3": QWEN3_TEMPLATE}

# ---- bounded rendering --------------------------------------------------------------------------
RENDER_STEP_LIMIT = 100_000  # a probe takes a few hundred steps under Qwen3's stock template
_SIZE_LIMIT = 1_000_000  # the largest string / list a `*` may build, and the longest output


class ChatTemplateError(ValueError):
    """A chat template that does not finish rendering within the step limit (or builds a huge value)."""


_STEPS: contextvars.ContextVar[list | None] = contextvars.ContextVar("chat_template_steps", default=None)
_STEP_FILTER = "_rendering_steps"  # the filter wrapped around every {% for %} iterable


def _step(n: int = 1) -> None:
    budget = _STEPS.get()
    if budget is None:
        return
    budget[0] -= n
    if budget[0] < 0:
        raise ChatTemplateError(f"chat template did not finish rendering within {RENDER_STEP_LIMIT} steps "
                                "(loop iterations, calls and filters): a loop that does not end?")


class _Counted:
    """An iterable that counts one step per item it yields; its length is the wrapped one's, so
    ``loop.length`` / ``loop.last`` behave as without it."""

    def __init__(self, iterable) -> None:
        self._iterable = iterable

    def __iter__(self):
        for item in self._iterable:
            _step()
            yield item

    def __len__(self) -> int:
        return len(self._iterable)


class _CountingCodeGenerator(CodeGenerator):
    """Wraps every ``{% for %}`` iterable in the counting filter (so a template cannot shadow it)."""

    def visit_Template(self, node, frame=None):
        for loop in node.find_all(nodes.For):  # before the filters a template uses are collected
            loop.iter = nodes.Filter(loop.iter, _STEP_FILTER, [], [], None, None)
        super().visit_Template(node, frame)


class _GenerationTag(Extension):
    """``{% generation %}...{% endgeneration %}`` (transformers marks assistant text with it):
    renders its body unchanged."""

    tags = {"generation"}

    def parse(self, parser):
        lineno = next(parser.stream).lineno
        body = parser.parse_statements(("name:endgeneration",), drop_needle=True)
        return nodes.CallBlock(self.call_method("_body"), [], [], body).set_lineno(lineno)

    def _body(self, caller):
        return caller()


_WIDTH = re.compile(r"%[-#0 +]*(\*|\d{7,})|%[-#0 +]*\d*\.(\*|\d{7,})")  # a '%' width or precision: '*' or huge


class _BoundedSandbox(ImmutableSandboxedEnvironment):
    """transformers' immutable sandbox, counting a step per call and binary operator; ``*`` / ``**``
    / string ``%`` refuse results beyond the size limit."""

    code_generator_class = _CountingCodeGenerator
    intercepted_binops = frozenset({"*", "**", "%"})

    def call(__self, __context, __obj, *args, **kwargs):  # noqa: N805 (jinja's signature)
        _step()
        return super().call(__context, __obj, *args, **kwargs)

    def call_binop(self, context, operator, left, right):
        _step()
        if operator == "*":
            for seq, n in ((left, right), (right, left)):
                if isinstance(seq, (str, list, tuple)) and isinstance(n, int) and len(seq) * n > _SIZE_LIMIT:
                    raise ChatTemplateError(f"chat template builds a value of {len(seq) * n} items with '*' "
                                            f"(more than {_SIZE_LIMIT})")
        elif operator == "**" and isinstance(left, int) and isinstance(right, int) and abs(right) > 1000:
            raise ChatTemplateError(f"chat template raises to the power {right} (more than 1000)")
        elif operator == "%" and isinstance(left, str) and _WIDTH.search(left):
            raise ChatTemplateError("chat template formats with '%' to a width or precision that is '*' "
                                    "or a million or more")
        return super().call_binop(context, operator, left, right)


def _counted_filter(name, f):
    """``f`` costing a step per call and refusing an int argument above the size limit."""
    skip = 1 if getattr(f, "jinja_pass_arg", None) is None else 2  # the value, after a context Jinja passes

    @functools.wraps(f)  # keeps jinja_pass_arg, so Jinja still passes the context / environment
    def run(*args, **kwargs):
        _step()
        for a in list(args[skip:]) + list(kwargs.values()):
            if isinstance(a, int) and not isinstance(a, bool) and abs(a) > _SIZE_LIMIT:
                raise ChatTemplateError(f"chat template passes {a} to the filter {name!r} "
                                        f"(more than {_SIZE_LIMIT})")
        return f(*args, **kwargs)
    return run


def _bounded_range(*args):
    r = range(*args)
    if len(r) > MAX_RANGE:  # the sandbox's own limit, an OverflowError there
        raise ChatTemplateError(f"chat template loops over range{args} ({len(r)} items, more than {MAX_RANGE})")
    return r


def _raise_exception(message):
    raise jinja2.exceptions.TemplateError(message)


def _tojson(x, ensure_ascii=False, indent=None, separators=None, sort_keys=False):
    return json.dumps(x, ensure_ascii=ensure_ascii, indent=indent, separators=separators, sort_keys=sort_keys)


@functools.lru_cache(maxsize=1)
def _environment():
    """A Jinja sandbox that renders as transformers' chat-template sandbox does (immutable sandbox,
    trim_blocks, lstrip_blocks, loop controls, the ``generation`` tag, ``tojson``, ``raise_exception``,
    ``strftime_now``) and counts the steps of each rendering: every ``{% for %}`` iterable passes
    through a counting filter, every call and every filter costs a step, a filter refuses an int
    argument above a million (``slice``, ``batch``, ``center`` and ``indent`` would loop or allocate
    that much), and ``*`` / ``**`` / string ``%`` refuse results beyond the size limit."""
    env = _BoundedSandbox(trim_blocks=True, lstrip_blocks=True, extensions=[_GenerationTag, loopcontrols])
    env.filters["tojson"] = _tojson
    env.filters = {name: _counted_filter(name, f) for name, f in env.filters.items()}
    env.filters[_STEP_FILTER] = _Counted
    env.globals["range"] = _bounded_range
    env.globals["raise_exception"] = _raise_exception
    env.globals["strftime_now"] = lambda fmt: datetime.now().strftime(fmt)
    return env


@functools.lru_cache(maxsize=16)
def _compiled(template: str):
    return _environment().from_string(template)


def render_bounded(template: str, messages: list[dict], *, add_generation_prompt: bool = False,
                   **variables) -> str:
    """``template`` rendered for ``messages`` as transformers' ``apply_chat_template(...,
    tokenize=False)`` renders it, in at most ``RENDER_STEP_LIMIT`` steps; raises ChatTemplateError
    past the limit (or for a huge value or output), Jinja's errors for a template that does not
    compile or raises."""
    token = _STEPS.set([RENDER_STEP_LIMIT])
    try:
        out = _compiled(template).render(messages=messages, tools=None, documents=None,
                                         add_generation_prompt=add_generation_prompt, **variables)
    finally:
        _STEPS.reset(token)
    if len(out) > _SIZE_LIMIT:
        raise ChatTemplateError(f"chat template renders {len(out)} characters for a probe chat (more than "
                                f"{_SIZE_LIMIT})")
    return out


# ---- recognition ----------------------------------------------------------------------------------
def _probe_chats() -> list[list[dict]]:
    """The probe conversations, each ending with an assistant answer: rendered as the project
    renders an example (the chat without the answer plus the generation prompt, and the whole chat)."""
    def chat(system, user, answer):
        return [{"role": "system", "content": system}, {"role": "user", "content": user},
                {"role": "assistant", "content": answer}]

    system = "\n**Autonomous Driving Planner**\nRole: plan a safe 3-second route of 6 waypoints.\n"
    user = ("\nPerception and Prediction:\n - car at (-14.26,8.85), moving to (-14.22,8.84).\n"
            "Ego-States:\n - Velocity (vx,vy): (-0.01,0.92)\n - Heading Speed: (0.95)\n"
            "Historical Trajectory (last 2 seconds): [(-0.07,-6.43), (-0.02,-2.32)]\nMission Goal: FORWARD\n")
    answer = ("Thoughts:\n - Notable Objects from Perception: None\nMeta Action: MOVE FORWARD WITH A CONSTANT "
              "SPEED\nTrajectory:\n[(0.01,0.74), (0.03,1.58), (0.04,2.50), (0.06,3.54), (0.08,4.91), (0.10,6.31)]")
    odd = "tab\\t\t {{ x }} {% raw %} %} '\"\\\\ é ü 中文 🚗 \r\n trailing  \n\n"
    return [
        chat("S", "U", "A"),
        chat(system, user, answer),
        chat(system, user * 40, answer * 4),  # a long prompt (~9,000 characters) and answer
        chat(odd, odd + "<|im_start|>user\n", "A " + odd),
        [{"role": "user", "content": user}, {"role": "assistant", "content": answer}],  # no system turn
        [{"role": "system", "content": system}, {"role": "user", "content": "U1"},
         {"role": "assistant", "content": "A1"}, {"role": "user", "content": "U2"},
         {"role": "assistant", "content": "A2"}],  # multi-turn
    ]


_PROBES = _probe_chats()


def _renderings(render) -> list[str]:
    """``render(messages, add_generation_prompt)`` for every probe, both ways."""
    out = []
    for chat in _PROBES:
        out.append(render(chat[:-1], True))
        out.append(render(chat, False))
    return out


@functools.lru_cache(maxsize=None)
def _expected(kind: str) -> tuple[str, ...]:
    return tuple(_renderings(lambda m, gen: render_bounded(CHAT_TEMPLATES[kind], m, add_generation_prompt=gen,
                                                          enable_thinking=False)))


def template_kind(tokenizer, template: str | None = None) -> str | None:
    """``"qwen3_nothink"`` or ``"qwen3"`` when ``template`` (default: the tokenizer's own) is that
    kind's text, or renders every probe chat as that kind does (docs/training.md, "Chat templates"),
    else None. Raises ChatTemplateError for a template that does not finish rendering a probe."""
    template = template if template is not None else getattr(tokenizer, "chat_template", None)
    if not template or not isinstance(template, str):
        return None
    for kind, text in CHAT_TEMPLATES.items():
        if template == text:
            return kind
    tokens = dict(getattr(tokenizer, "special_tokens_map", None) or {})  # what transformers passes too
    try:
        bounded = tuple(_renderings(lambda m, gen: render_bounded(template, m, add_generation_prompt=gen,
                                                                 enable_thinking=False, **tokens)))
    except ChatTemplateError:
        raise
    except Exception:  # a template that cannot render a system/user/assistant chat is of no kind
        return None
    kind = next((k for k in CHAT_TEMPLATES if _expected(k) == bounded), None)
    if kind is None:
        return None
    try:  # the rendering training uses must agree too
        real = tuple(_renderings(lambda m, gen: tokenizer.apply_chat_template(
            m, chat_template=template, tokenize=False, add_generation_prompt=gen, enable_thinking=False)))
    except Exception:
        return None
    return kind if real == bounded else None


def set_chat_template(tokenizer, name: str):
    """Give ``tokenizer`` the template ``name`` (rule 1) and return it. A tokenizer whose own
    template is already of that kind keeps it (a real Qwen3 checkpoint's stock template); one whose
    template does not finish rendering is a ChatTemplateError (``template_kind``)."""
    if name not in CHAT_TEMPLATES:
        raise ValueError(f"data.chat_template must be one of {sorted(CHAT_TEMPLATES)}, got {name!r}")
    if template_kind(tokenizer) != name:
        tokenizer.chat_template = CHAT_TEMPLATES[name]
    return tokenizer


def check_student_template(student_tokenizer, teacher_tokenizer, *, adopt: bool, student: str, teacher: str,
                           log=print) -> None:
    """Rule 2 for a student directory: its template must equal the teacher's, or ``adopt`` (then
    the run uses the teacher's and says so)."""
    if student_tokenizer.chat_template == teacher_tokenizer.chat_template:
        return
    kinds = (f"{template_kind(student_tokenizer) or 'a template of no known kind'} vs the teacher's "
             f"{template_kind(teacher_tokenizer) or 'a template of no known kind'}")
    if not adopt:
        raise ValueError(f"student {student}: its chat template differs from the teacher's ({teacher}; {kinds}). "
                         "Distillation renders with the teacher's template; pass --model.adopt_teacher_template=true "
                         "to use it for the student (the paper copies the teacher's template into the student "
                         "directory), or give the student the teacher's template")
    log(f"student {student}: chat template differs from the teacher's ({kinds}); using the teacher's "
        "(model.adopt_teacher_template=true)")

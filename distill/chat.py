"""Chat templates: which one a run renders with, how it is recognised, and how it travels.

Two templates (``data.chat_template``):

* ``qwen3_nothink``, the paper's (LLaMA-Factory's template of that name): plain ChatML,
  ``<|im_start|>system\\n{S}<|im_end|>\\n<|im_start|>user\\n{U}<|im_end|>\\n<|im_start|>assistant\\n``
  then the answer ``{A}<|im_end|>\\n``; no think block anywhere.
* ``qwen3``: Qwen3's stock template with thinking disabled, whose generation prompt and last
  assistant turn carry an empty think block, ``<|im_start|>assistant\\n<think>\\n\\n</think>\\n\\n``.
  A real Qwen3 tokenizer keeps its own stock template under this choice; a tokenizer trained here
  gets ``QWEN3_TEMPLATE``, which renders system / user / assistant chats the same way.

Rules (``distill.run_setup``):
  1. SFT runs render with the configured template; it is set on the tokenizer, so every checkpoint
     saves it (``chat_template.jinja`` and ``tokenizer_config.json``) and
     ``transformers.AutoTokenizer`` renders exactly what was trained.
  2. Distillation runs (gkd, rl) render with the teacher's saved template, which must be of the
     configured kind. A student directory whose template differs from the teacher's is an error,
     unless ``model.adopt_teacher_template`` says to use the teacher's (logged): the paper copies
     the teacher's template into the student's directory.
  3. Evaluation renders with the checkpoint's own saved template, which after training is the
     teacher's.

A template is recognised by what it renders for a probe chat (``template_kind``), not by its text,
so a real Qwen3 checkpoint's long stock template counts as ``qwen3``.

What is supervised around the end of an answer: every token the template writes for the
assistant turn after the generation prompt, on ground-truth rows ``{A}<|im_end|>\\n`` (the ``\\n``
included, as LLaMA-Factory's and TRL's collators label it); on sampled rows the tokens up to and
including the first stop token (``<|im_end|>``), since the sampler stops there and never writes
the ``\\n``. The extra ``\\n`` is a constant the model learns to follow ``<|im_end|>`` with; no
generation reads it, because every generation stops at ``<|im_end|>``.
"""
from __future__ import annotations

__all__ = ["CHAT_TEMPLATES", "QWEN3_NOTHINK_TEMPLATE", "QWEN3_TEMPLATE", "template_kind", "set_chat_template",
           "check_student_template"]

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

# What each kind renders for a probe conversation: (prompt with the generation prompt, full chat).
_PROBE = [{"role": "system", "content": "S"}, {"role": "user", "content": "U"}, {"role": "assistant", "content": "A"}]
_HEAD = "<|im_start|>system\nS<|im_end|>\n<|im_start|>user\nU<|im_end|>\n<|im_start|>assistant\n"
_EXPECTED = {
    "qwen3_nothink": (_HEAD, _HEAD + "A<|im_end|>\n"),
    "qwen3": (_HEAD + "<think>\n\n</think>\n\n", _HEAD + "<think>\n\n</think>\n\nA<|im_end|>\n"),
}


def template_kind(tokenizer, template: str | None = None) -> str | None:
    """``"qwen3_nothink"`` or ``"qwen3"`` when ``template`` (default: the tokenizer's own) renders a
    system / user / assistant chat as that kind does, else None."""
    template = template if template is not None else getattr(tokenizer, "chat_template", None)
    if not template:
        return None
    try:
        rendered = (tokenizer.apply_chat_template(_PROBE[:2], chat_template=template, tokenize=False,
                                                  add_generation_prompt=True, enable_thinking=False),
                    tokenizer.apply_chat_template(_PROBE, chat_template=template, tokenize=False,
                                                  enable_thinking=False))
    except Exception:  # a template that cannot render a system/user/assistant chat is of no kind
        return None
    for kind, expected in _EXPECTED.items():
        if rendered == expected:
            return kind
    return None


def set_chat_template(tokenizer, name: str):
    """Give ``tokenizer`` the template ``name`` (rule 1) and return it. A tokenizer whose own
    template is already of that kind keeps it (a real Qwen3 checkpoint's stock template)."""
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

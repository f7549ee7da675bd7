"""distill.qwen3.chat: the two chat templates, how they are recognised, and how the template travels
from the teacher to its students and into every checkpoint (saved so transformers renders it)."""
import copy
import dataclasses
import json
import os

import pytest
from test_planning_format import EXPECTED_SYSTEM

from distill.qwen3.chat import CHAT_TEMPLATES, QWEN3_TEMPLATE, set_chat_template, template_kind
from distill.qwen3.tokenizer import load_tokenizer, save_tokenizer, train_tokenizer
from distill.training.data import load_examples
from distill_helpers import tiny_cfg, write_jsonl
from planning_eval import SYSTEM_MESSAGE

USER = """
Perception and Prediction:
 - car at (-14.26,8.85), moving to (-14.22,8.84).
 - pedestrian at (8.97,9.75), moving to (9.00,13.83).
Ego-States:
 - Velocity (vx,vy): (-0.01,0.92)
 - Heading Angular Velocity (v_yaw): (0.00)
 - Acceleration (ax,ay): (-0.00,-0.50)
 - Can Bus: (-0.74,0.14)
 - Heading Speed: (0.95)
 - Steering: (-0.02)
Historical Trajectory (last 2 seconds): [(-0.07,-6.43), (-0.05,-4.34), (-0.02,-2.32), (-0.01,-0.91)]
Mission Goal: FORWARD
"""
ANSWER = """Thoughts:
 - Notable Objects from Perception: None
   Potential Effects from Prediction: None
Meta Action: MOVE FORWARD WITH A CONSTANT SPEED
Trajectory:
[(0.01,0.74), (0.03,1.58), (0.04,2.50), (0.06,3.54), (0.08,4.91), (0.10,6.31)]"""

# What LLaMA-Factory's qwen3_nothink renders for this GPT-Driver example, written out by hand around
# the hand-written system message of tests/test_planning_format.py and the messages above.
EXPECTED_PROMPT = (f"<|im_start|>system\n{EXPECTED_SYSTEM}<|im_end|>\n"
                   f"<|im_start|>user\n{USER}<|im_end|>\n"
                   "<|im_start|>assistant\n")
EXPECTED_ANSWER = ANSWER + "<|im_end|>\n"


@pytest.fixture(scope="module")
def tok():
    return train_tokenizer([SYSTEM_MESSAGE, USER, ANSWER] * 4, 500)


def record():
    return {"token": "c" * 32, "messages": [{"role": "system", "content": SYSTEM_MESSAGE},
                                            {"role": "user", "content": USER},
                                            {"role": "assistant", "content": ANSWER}]}


def test_qwen3_nothink_ids_of_a_gpt_driver_example(tmp_path, tok):
    assert template_kind(tok) == "qwen3_nothink"  # the default of train_tokenizer
    ex, = load_examples(write_jsonl(str(tmp_path / "train.json"), [record()]), tok, max_prompt_tokens=4096,
                        max_answer_tokens=512)
    def expected(text):
        return tok(text, add_special_tokens=False)["input_ids"]

    assert list(ex.prompt_ids) == expected(EXPECTED_PROMPT)
    assert list(ex.answer_ids) == expected(EXPECTED_ANSWER)
    assert tok.decode(ex.prompt_ids) == EXPECTED_PROMPT and tok.decode(ex.answer_ids) == EXPECTED_ANSWER
    assert "<think>" not in tok.decode(ex.prompt_ids + ex.answer_ids)


def test_template_kind_is_recognised_by_what_it_renders(tok):
    assert {template_kind(tok, t) for t in CHAT_TEMPLATES.values()} == set(CHAT_TEMPLATES)
    assert all(template_kind(tok, t) == k for k, t in CHAT_TEMPLATES.items())
    # another text that renders like Qwen3's stock template (as a real checkpoint's does) is of that kind ...
    stock_like = "{#- a real Qwen3 template is much longer -#}" + QWEN3_TEMPLATE
    assert template_kind(tok, stock_like) == "qwen3"
    # ... and set_chat_template keeps it, where it replaces a template of the other kind
    t = copy.deepcopy(tok)
    t.chat_template = stock_like
    assert set_chat_template(t, "qwen3").chat_template == stock_like
    assert set_chat_template(t, "qwen3_nothink").chat_template == CHAT_TEMPLATES["qwen3_nothink"]
    assert template_kind(tok, "{{ messages[0]['content'] }}") is None
    assert template_kind(tok, "{% if %}") is None  # does not compile
    with pytest.raises(ValueError, match="chat_template must be one of"):
        set_chat_template(t, "chatml")


def test_saved_template_is_what_transformers_renders(tmp_path, tok):
    from transformers import AutoTokenizer

    save_tokenizer(tok, tmp_path)
    with open(tmp_path / "tokenizer_config.json") as f:
        assert json.load(f)["chat_template"] == tok.chat_template
    hf = AutoTokenizer.from_pretrained(str(tmp_path))
    msgs = record()["messages"]
    assert hf.apply_chat_template(msgs[:2], tokenize=False, add_generation_prompt=True) == EXPECTED_PROMPT
    assert hf.apply_chat_template(msgs, tokenize=False) == EXPECTED_PROMPT + EXPECTED_ANSWER


def _gkd(data_dir, out, student, teacher, **data_or_model):
    from distill.training.trainer import train

    cfg = tiny_cfg("gkd", data_dir, out, model=student, teacher=teacher, steps=1)
    model = {k: v for k, v in data_or_model.items() if k in ("adopt_teacher_template",)}
    data = {k: v for k, v in data_or_model.items() if k not in model}
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **model),
                              data=dataclasses.replace(cfg.data, **data))
    return train(cfg)


def test_the_template_survives_a_teacher_to_student_run(tmp_path, fixture_data_dir, sft_teacher_dir):
    teacher = sft_teacher_dir  # an SFT run of the tiny preset: data.chat_template = qwen3_nothink
    t_tok = load_tokenizer(teacher)
    assert template_kind(t_tok) == "qwen3_nothink"
    out = str(tmp_path / "gkd")
    _gkd(fixture_data_dir, out, "tiny-student", teacher)
    s_tok = load_tokenizer(os.path.join(out, "step_1"))
    assert s_tok.chat_template == t_tok.chat_template


def test_a_student_template_that_differs_from_the_teacher_is_an_error_or_an_explicit_override(
        capsys, tmp_path, fixture_data_dir, sft_teacher_dir):
    teacher, data = sft_teacher_dir, fixture_data_dir
    student = str(tmp_path / "student")
    os.makedirs(student)
    # a student directory with the teacher's weights and vocabulary, but Qwen3's stock template
    for name in ("config.json", "model.safetensors"):
        with open(os.path.join(teacher, name), "rb") as src, open(os.path.join(student, name), "wb") as dst:
            dst.write(src.read())
    save_tokenizer(set_chat_template(load_tokenizer(teacher), "qwen3"), student)
    with pytest.raises(ValueError, match=r"chat template differs from the teacher's .*qwen3 vs the teacher's "
                                         r"qwen3_nothink.*adopt_teacher_template=true"):
        _gkd(data, str(tmp_path / "refused"), student, teacher)
    out = str(tmp_path / "adopted")
    _gkd(data, out, student, teacher, adopt_teacher_template=True)
    assert "using the teacher's (model.adopt_teacher_template=true)" in capsys.readouterr().out
    assert load_tokenizer(os.path.join(out, "step_1")).chat_template == load_tokenizer(teacher).chat_template
    # the teacher's template must be of the configured kind
    with pytest.raises(ValueError, match=r"its saved chat template is qwen3_nothink, but data.chat_template is "
                                         r"'qwen3'.*--data.chat_template=qwen3_nothink"):
        _gkd(data, str(tmp_path / "wrong_kind"), "tiny-student", teacher, chat_template="qwen3")

"""Model folders the project is given: code shipped in a folder never runs, config.json is read as
transformers reads it (or refused naming the file and field), and a chat template is recognised
only when it renders chats shaped like the project's as its kind does and finishes rendering them
(distill.qwen3.config, distill.qwen3.tokenizer, distill.qwen3.chat, distill.qwen3.model.CausalLM.from_pretrained,
distill.training.run_setup)."""
import builtins
import json
import os
import time

import pytest
import torch

from distill.qwen3.chat import CHAT_TEMPLATES, QWEN3_NOTHINK_TEMPLATE, ChatTemplateError, template_kind
from distill.qwen3.config import HF_DEFAULTS, HF_REQUIRED, Qwen3Config
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import load_tokenizer, model_vocab_size, save_tokenizer, train_tokenizer
from distill_helpers import HAND_WRITTEN, tiny_cfg, tiny_qwen3_config

transformers = pytest.importorskip("transformers")

TEXTS = [m["content"] for r in HAND_WRITTEN for m in r["messages"]] * 4


@pytest.fixture(scope="module")
def tok():
    return train_tokenizer(TEXTS, 400)


def _model_dir(path, tok, **config) -> str:
    """A checkpoint folder as the trainer writes it: config.json, model.safetensors, the tokenizer."""
    path = str(path)
    CausalLM(tiny_qwen3_config(model_vocab_size(tok), **config), seed=3).save_pretrained(path)
    save_tokenizer(tok, path)
    return path


def _edit_json(path, edit) -> None:
    with open(path) as f:
        d = json.load(f)
    edit(d)
    with open(path, "w") as f:
        json.dump(d, f)


def _hf_logits(path, ids):
    hf = transformers.AutoModelForCausalLM.from_pretrained(path, dtype=torch.float32, attn_implementation="eager",
                                                           trust_remote_code=False).eval()
    with torch.no_grad():
        return hf(ids).logits


def _our_logits(path, ids):
    with torch.no_grad():
        return CausalLM.from_pretrained(path).eval()(ids)


# ---- code shipped in a model folder never runs -------------------------------------------------
@pytest.fixture
def no_prompt(monkeypatch, tmp_path):
    """``input`` answers "y" (a user at a terminal saying yes to transformers' "run the custom
    code?") and records that it was asked; dynamic modules go to a temporary folder."""
    asked = []

    def answer_yes(prompt=""):
        asked.append(prompt)
        return "y"

    monkeypatch.setattr(builtins, "input", answer_yes)
    import transformers.dynamic_module_utils as dmu
    monkeypatch.setattr(dmu, "HF_MODULES_CACHE", str(tmp_path / "hf_modules"))
    return asked


def _ship_code(path, marker) -> None:
    """Put a module in the folder that writes ``marker`` when imported."""
    with open(os.path.join(path, "shipped_code.py"), "w") as f:
        f.write(f"open({str(marker)!r}, 'w').write('ran')\n"
                "from transformers import PreTrainedTokenizerFast, Qwen3Config\n\n\n"
                "class ShippedConfig(Qwen3Config):\n    model_type = 'shipped'\n\n\n"
                "class ShippedTokenizer(PreTrainedTokenizerFast):\n    pass\n")


_CONFIG_MAP = {"AutoConfig": "shipped_code.ShippedConfig"}
_TOKENIZER_MAP = {"AutoTokenizer": ["shipped_code.ShippedTokenizer", None]}
# name: (edit of config.json, edit of tokenizer_config.json, a checkpoint with weights (else a tokenizer
# folder), the refusal). The second and the fourth are folders where transformers has no class of its
# own to fall back on, so it asks on the terminal whether to run the folder's code.
_SHIPPED = {
    "config.json auto_map": (lambda d: d.update(auto_map=_CONFIG_MAP), None, True,
                             r"config.json: auto_map=.*shipped_code.*never runs"),
    "config.json auto_map and a model_type of its own": (
        lambda d: d.update(auto_map=_CONFIG_MAP, model_type="shipped"), None, True,
        r"config.json: model_type must be 'qwen3', got 'shipped'"),
    "tokenizer_config.json auto_map": (None, lambda d: d.update(auto_map=_TOKENIZER_MAP), True,
                                       r"tokenizer_config.json: auto_map=.*shipped_code.*never runs"),
    "tokenizer_config.json auto_map, no tokenizer_class": (
        None, lambda d: (d.pop("tokenizer_class", None), d.update(auto_map=_TOKENIZER_MAP)), False,
        r"tokenizer_config.json: auto_map=.*shipped_code.*never runs"),
}


def _loaders(path, tok, weights: bool):
    """Every way the project opens a model folder: eval.py (load_tokenizer, then CausalLM.from_pretrained)
    and train.py (run_setup: the teacher's tokenizer, the student and the teacher); a folder without
    weights is opened by load_tokenizer only. Each entry: (load, whether it reads the tokenizer files)."""
    from distill.training.run_setup import build_student, load_teacher, resolve_tokenizer

    if not weights:
        return {"load_tokenizer": (lambda: load_tokenizer(path), True)}
    cfg = tiny_cfg("gkd", "unused-data", "unused-out", model=path, teacher=path)
    return {
        "load_tokenizer": (lambda: load_tokenizer(path), True),
        "CausalLM.from_pretrained": (lambda: CausalLM.from_pretrained(path), False),
        "run_setup.resolve_tokenizer": (lambda: resolve_tokenizer(cfg, path), True),
        "run_setup.build_student": (lambda: build_student(cfg, path, tok, None), False),
        "run_setup.load_teacher": (lambda: load_teacher(cfg, torch.device("cpu"), torch.float32), False),
    }


@pytest.mark.parametrize("case", sorted(_SHIPPED))
def test_code_shipped_in_a_model_folder_never_runs(tmp_path, tok, no_prompt, case):
    edit_config, edit_tokenizer, weights, refusal = _SHIPPED[case]
    path = str(tmp_path / "ckpt")
    if weights:
        _model_dir(path, tok)
    else:
        save_tokenizer(tok, path)
    marker = tmp_path / "shipped_code_ran"
    _ship_code(path, marker)
    if edit_config:
        _edit_json(os.path.join(path, "config.json"), edit_config)
    if edit_tokenizer:
        _edit_json(os.path.join(path, "tokenizer_config.json"), edit_tokenizer)
    for name, (load, reads_tokenizer) in _loaders(path, tok, weights).items():
        if edit_tokenizer and not reads_tokenizer:
            load()  # the weights loaders read config.json and the safetensors only: nothing to run
        else:
            with pytest.raises(ValueError, match=refusal):
                load()
        assert not marker.exists(), f"{name} ran the code shipped in the folder"
    assert no_prompt == [], "transformers asked whether to run the folder's code"


def test_transformers_is_told_not_to_trust_remote_code(monkeypatch, tmp_path, tok):
    path = _model_dir(tmp_path / "ckpt", tok)
    seen = []
    real = transformers.AutoTokenizer.from_pretrained

    def spy(*args, **kwargs):
        seen.append(kwargs.get("trust_remote_code", "not passed"))
        return real(*args, **kwargs)

    monkeypatch.setattr(transformers.AutoTokenizer, "from_pretrained", spy)
    load_tokenizer(path)
    assert seen == [False]


@pytest.mark.parametrize("model_type", ["llama", "qwen2", "qwen3_moe", None])
def test_another_model_type_is_refused_before_transformers_opens_the_folder(monkeypatch, tmp_path, tok,
                                                                           model_type):
    path = _model_dir(tmp_path / "ckpt", tok)
    _edit_json(os.path.join(path, "config.json"), lambda d: d.update(model_type=model_type))
    opened = []
    monkeypatch.setattr(transformers.AutoTokenizer, "from_pretrained", lambda *a, **k: opened.append(a))
    for load in (lambda: load_tokenizer(path), lambda: CausalLM.from_pretrained(path)):
        with pytest.raises(ValueError, match=rf"config.json: model_type must be 'qwen3', got {model_type!r}"):
            load()
    assert opened == []


# ---- config.json is read as transformers reads it ------------------------------------------------
# A model whose config differs from transformers' Qwen3Config defaults wherever it can (RoPE theta 1e6,
# eps 1e-5, untied, attention bias), so a field read with another default changes the logits.
_NON_DEFAULT = dict(tied=False, rope_theta=1_000_000.0, rms_norm_eps=1e-5, attention_bias=True,
                    max_position_embeddings=512)


@pytest.fixture(scope="module")
def saved_config(tmp_path_factory, tok):
    path = _model_dir(tmp_path_factory.mktemp("nondefault"), tok, **_NON_DEFAULT)
    with open(os.path.join(path, "config.json")) as f:
        return path, json.load(f)


def _without(src, dst, keys) -> str:
    """A copy of folder ``src`` (weights linked) whose config.json lacks ``keys``."""
    os.makedirs(dst)
    os.symlink(os.path.join(src, "model.safetensors"), os.path.join(dst, "model.safetensors"))
    with open(os.path.join(src, "config.json")) as f:
        d = json.load(f)
    for k in keys:
        d.pop(k)
    with open(os.path.join(dst, "config.json"), "w") as f:
        json.dump(d, f)
    return str(dst)


def test_every_config_field_deleted_is_refused_by_name_or_read_as_transformers_reads_it(tmp_path, saved_config):
    src, config = saved_config
    ids = torch.randint(0, config["vocab_size"], (2, 24), generator=torch.Generator().manual_seed(0))
    refused, equal = [], []
    cases = [(k,) for k in sorted(config)] + [("rope_theta", "rope_parameters")]  # no RoPE base anywhere
    for keys in cases:
        path = _without(src, tmp_path / "-".join(keys), keys)
        cfg_file = os.path.join(path, "config.json")
        try:
            ours = _our_logits(path, ids)
        except ValueError as e:
            assert cfg_file in str(e) and keys[0] in str(e), (keys, str(e))
            refused.append(keys[0])
            continue
        torch.testing.assert_close(ours, _hf_logits(path, ids), atol=1e-5, rtol=0, msg=lambda m: f"{keys}: {m}")
        equal.append(keys)
    # attention_bias deleted reads transformers' default, false, which leaves the saved biases without a
    # place: refused naming the field (transformers drops them and computes other logits)
    assert sorted(refused) == sorted(set(HF_REQUIRED) | {"model_type", "attention_bias"})
    assert ("rope_theta", "rope_parameters") in equal  # both read transformers' 10,000
    assert Qwen3Config.from_json(_without(src, tmp_path / "no_rope", ("rope_theta", "rope_parameters"))
                                 ).rope_theta == HF_DEFAULTS["rope_theta"] == 10_000.0


def _no_rope_config(**rope) -> dict:
    """tiny_qwen3_config's config.json without its RoPE fields, then ``rope``."""
    d = {k: v for k, v in tiny_qwen3_config().to_hf_dict().items()
         if k not in ("rope_theta", "rope_parameters", "rope_scaling")}
    d.update(rope)
    return d


@pytest.mark.parametrize("rope,theta", [
    ({"rope_theta": 5000.0}, 5000.0),
    ({"rope_parameters": {"rope_type": "default", "rope_theta": 7000.0}}, 7000.0),
    ({"rope_theta": 3000.0, "rope_parameters": {"rope_type": "default"}}, 3000.0),
    ({"rope_theta": 3000.0, "rope_parameters": {"rope_type": "default", "rope_theta": 7000.0}}, 7000.0),
    ({"rope_theta": 3000.0, "rope_scaling": {"rope_type": "default", "rope_theta": 9000.0}}, 9000.0),
    ({"rope_scaling": {"rope_type": "default", "rope_theta": 9000.0},
      "rope_parameters": {"rope_type": "default", "rope_theta": 7000.0}}, 9000.0),
    ({"rope_theta": 3000.0, "rope_scaling": {"type": "default"}}, 3000.0),
    ({"rope_theta": 3000.0, "rope_scaling": None, "rope_parameters": None}, 3000.0),
    ({"rope_parameters": {"full_attention": {"rope_type": "default", "rope_theta": 7000.0}}}, 7000.0),
])
def test_the_rope_base_is_the_one_transformers_reads(tmp_path, rope, theta):
    d = _no_rope_config(**rope)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(d))
    hf = transformers.AutoConfig.from_pretrained(str(tmp_path), trust_remote_code=False).rope_parameters
    hf = hf.get("full_attention", hf)
    assert Qwen3Config.from_json(path).rope_theta == float(hf["rope_theta"]) == theta


@pytest.mark.parametrize("rope,named", [
    ({"rope_scaling": {"rope_type": "linear", "factor": 2.0}}, "rope_scaling rope_type='linear'"),
    ({"rope_scaling": {"type": "yarn", "factor": 4.0}}, "rope_scaling rope_type='yarn'"),
    ({"rope_parameters": {"rope_type": "dynamic", "factor": 2.0}}, "rope_parameters rope_type='dynamic'"),
    ({"rope_parameters": {"full_attention": {"rope_type": "llama3"}}},
     "rope_parameters.full_attention rope_type='llama3'"),
    ({"rope_theta": "1e6"}, "rope_theta must be a positive number"),
    ({"rope_parameters": {"rope_type": "default", "rope_theta": 0}}, "rope_parameters.rope_theta must be"),
])
def test_a_rope_this_model_does_not_implement_is_refused_by_name(tmp_path, rope, named):
    d = _no_rope_config(**rope)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=rf"{path}: {named}"):
        Qwen3Config.from_json(path)


@pytest.mark.parametrize("field,value", [("hidden_size", None), ("head_dim", "16"), ("rms_norm_eps", None),
                                         ("tie_word_embeddings", "yes"), ("hidden_act", "gelu")])
def test_a_bad_value_names_the_file_and_the_field(tmp_path, field, value):
    d = tiny_qwen3_config().to_hf_dict()
    d[field] = value
    path = tmp_path / "config.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=rf"{path}: .*{field}"):
        Qwen3Config.from_json(path)


def test_a_config_shaped_like_the_published_qwen3_1_7b_loads_unchanged(tmp_path, tok):
    """Qwen3-1.7B's config.json as published (transformers 4.51 style: top-level rope_theta 1e6,
    rope_scaling null, tied embeddings, bfloat16, no head_dim derivation), tiny sizes: ours and
    transformers read the same model from it."""
    published = {"architectures": ["Qwen3ForCausalLM"], "attention_bias": False, "attention_dropout": 0.0,
                 "bos_token_id": 151643, "eos_token_id": 151645, "head_dim": 16, "hidden_act": "silu",
                 "hidden_size": 64, "initializer_range": 0.02, "intermediate_size": 80,
                 "max_position_embeddings": 40960, "max_window_layers": 28, "model_type": "qwen3",
                 "num_attention_heads": 4, "num_hidden_layers": 2, "num_key_value_heads": 2, "rms_norm_eps": 1e-06,
                 "rope_scaling": None, "rope_theta": 1000000, "sliding_window": None, "tie_word_embeddings": True,
                 "torch_dtype": "bfloat16", "transformers_version": "4.51.0", "use_cache": True,
                 "use_sliding_window": False, "vocab_size": model_vocab_size(tok)}
    path = _model_dir(tmp_path / "q17", tok, rope_theta=1e6)
    (tmp_path / "q17" / "config.json").write_text(json.dumps(published, indent=2))
    cfg = Qwen3Config.from_json(path)
    assert (cfg.rope_theta, cfg.tie_word_embeddings, cfg.torch_dtype, cfg.eos_token_id) == (1e6, True, "bfloat16",
                                                                                           151645)
    ids = torch.randint(0, published["vocab_size"], (2, 24), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(_our_logits(path, ids), _hf_logits(path, ids), atol=1e-5, rtol=0)
    assert template_kind(load_tokenizer(path)) == "qwen3_nothink"


# ---- chat templates ------------------------------------------------------------------------------
# Templates that render the short system / user / assistant probe exactly as qwen3_nothink does,
# but change the chats the project renders.
_TAMPERED = {
    "only the short probe": "{%- if messages[0]['content'] == 'S' -%}" + QWEN3_NOTHINK_TEMPLATE
                            + "{%- else -%}{{- messages[-1]['content'] -}}{%- endif -%}",
    "strips every turn": QWEN3_NOTHINK_TEMPLATE.replace("m['content']", "m['content']|trim"),
    "cuts long prompts": QWEN3_NOTHINK_TEMPLATE.replace("m['content']", "m['content'][:2000]"),
    "drops earlier turns": QWEN3_NOTHINK_TEMPLATE.replace("for m in messages", "for m in messages[-3:]"),
    "rewrites numbers": QWEN3_NOTHINK_TEMPLATE.replace("m['content']", "m['content']|replace('0.', '.')"),
    "drops unusual characters": QWEN3_NOTHINK_TEMPLATE.replace("m['content']", "m['content']|replace('é', 'e')"),
    "no system turn means thinking": "{%- if messages[0]['role'] != 'system' -%}<think>{%- endif -%}"
                                     + QWEN3_NOTHINK_TEMPLATE,
}


@pytest.mark.parametrize("name", sorted(_TAMPERED))
def test_a_template_that_changes_real_prompts_is_of_no_kind(tok, name):
    template = _TAMPERED[name]
    probe = [{"role": "system", "content": "S"}, {"role": "user", "content": "U"},
             {"role": "assistant", "content": "A"}]
    for gen, msgs in ((True, probe[:2]), (False, probe)):  # the short probe alone cannot tell
        kw = dict(tokenize=False, add_generation_prompt=gen, enable_thinking=False)
        assert (tok.apply_chat_template(msgs, chat_template=template, **kw)
                == tok.apply_chat_template(msgs, chat_template=QWEN3_NOTHINK_TEMPLATE, **kw))
    assert template_kind(tok, template) is None


def test_templates_written_here_are_known_by_their_text_and_equivalent_ones_by_what_they_render(tok):
    assert all(template_kind(tok, t) == k for k, t in CHAT_TEMPLATES.items())
    # the same ChatML written out another way (Jinja's whitespace control instead of one line)
    spelled_out = ("{% for message in messages %}\n{{ '<|im_start|>' + message.role + '\\n' }}"
                   "{{ message.content }}{{ '<|im_end|>\\n' }}{% endfor %}\n"
                   "{% if add_generation_prompt %}\n{{ '<|im_start|>assistant\\n' }}{% endif %}\n")
    assert spelled_out != CHAT_TEMPLATES["qwen3_nothink"]
    assert template_kind(tok, spelled_out) == "qwen3_nothink"


_RUNAWAY = {
    "nested loops": "{% for a in range(100000) %}{% for b in range(100000) %}{% endfor %}{% endfor %}"
                    + QWEN3_NOTHINK_TEMPLATE,
    "loops over a list it built": "{% set xs = range(1000)|list %}{% for a in xs %}{% for b in xs %}"
                                  "{% for c in xs %}{% endfor %}{% endfor %}{% endfor %}" + QWEN3_NOTHINK_TEMPLATE,
    "recursion through loops": "{% macro f(n) %}{% for i in range(3) %}{{ f(n + 1) if n < 30 }}{% endfor %}"
                               "{% endmacro %}{{ f(0) }}" + QWEN3_NOTHINK_TEMPLATE,
    "a huge range": "{% for a in range(10**12) %}{% endfor %}" + QWEN3_NOTHINK_TEMPLATE,
    "a huge string": "{{ 'x' * 10**10 }}" + QWEN3_NOTHINK_TEMPLATE,
    "a huge slice": "{{ messages|slice(10**12)|list|length }}" + QWEN3_NOTHINK_TEMPLATE,
}


@pytest.mark.parametrize("name", sorted(_RUNAWAY))
def test_a_template_that_does_not_finish_rendering_is_stopped_with_an_error(tok, name):
    t0 = time.perf_counter()
    with pytest.raises(ChatTemplateError, match="chat template"):
        template_kind(tok, _RUNAWAY[name])
    assert time.perf_counter() - t0 < 10


def test_a_folder_whose_template_does_not_finish_is_refused_naming_it(tmp_path, tok):
    import copy

    bad = copy.deepcopy(tok)
    bad.chat_template = _RUNAWAY["nested loops"]
    path = str(tmp_path / "ckpt")
    save_tokenizer(bad, path)
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=rf"tokenizer in {path}: chat template did not finish rendering within"):
        load_tokenizer(path)
    assert time.perf_counter() - t0 < 10

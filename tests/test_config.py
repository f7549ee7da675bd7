"""distill.training.config / distill.training.presets: typed overrides, JSON round trip, presets, batch layout."""
import dataclasses
import json

import pytest

from distill.training.config import RunConfig, apply_overrides, config_diff, format_config, from_dict, to_dict
from distill.training.presets import build_preset, model_preset, paper_gkd, paper_rl, paper_teacher_sft, tiny


def test_overrides_are_typed():
    cfg = apply_overrides(tiny("gkd"), ["--train.lr=5e-5", "--gkd.seq_kd=true", "--train.max_steps=7",
                                        "--train.betas=0.8,0.95", "--rl.logprob_temperature=1.5",
                                        "--data.max_examples=none", "--seed=3", "--gkd.mixing=fraction",
                                        "--data.tokenizer_numbers=decimal"])
    assert cfg.train.lr == 5e-5 and cfg.gkd.seq_kd is True and cfg.train.max_steps == 7
    assert cfg.train.betas == (0.8, 0.95) and cfg.rl.logprob_temperature == 1.5
    assert cfg.data.max_examples is None and cfg.seed == 3 and cfg.gkd.mixing == "fraction"
    assert cfg.data.tokenizer_numbers == "decimal"


@pytest.mark.parametrize("bad, match", [
    (["--train.lrr=1"], "train.lrr"), (["--nope.lr=1"], "nope"), (["--train.lr=abc"], "train.lr"),
    (["--gkd.seq_kd=maybe"], "gkd.seq_kd"), (["--train.max_steps=1.5"], "train.max_steps"),
    (["--gkd.mixing=half"], "gkd.mixing"), (["--gkd.beta=2"], "gkd.beta"), (["train.lr=1"], "--section"),
    (["--method=dpo"], "method"), (["--model=x"], "model"), (["--data.tokenizer_numbers=words"], "tokenizer_numbers"),
])
def test_bad_overrides_name_the_field(bad, match):
    with pytest.raises(ValueError, match=match):
        apply_overrides(tiny("sft"), bad)


def test_json_round_trip_and_diff():
    cfg = apply_overrides(paper_gkd("/s", "/t"), ["--train.betas=0.8,0.9"])
    back = from_dict(json.loads(json.dumps(to_dict(cfg))))
    assert back == cfg
    assert config_diff(cfg, back) == []
    other = dataclasses.replace(cfg, out="/elsewhere", train=dataclasses.replace(cfg.train, lr=1.0))
    assert config_diff(cfg, other) == ["train.lr"]  # out may differ on resume
    with pytest.raises(ValueError, match="unknown fields"):
        from_dict({**to_dict(cfg), "extra": 1})
    assert "gkd.beta = 0.5" in format_config(cfg)


def test_paper_presets_match_the_papers_settings():
    t, g, r = paper_teacher_sft("/q8"), paper_gkd("/q17", "/t"), paper_rl("/q17", "/t")
    assert (t.train.lr, t.train.micro_batch_size, t.train.layout(1)) == (1e-4, 4, (4, 2))
    assert (g.train.lr, g.train.layout(1), g.gkd.beta, g.gkd.lmbda) == (5e-5, (2, 4), 0.5, 0.5)
    assert g.sampling.temperature == 0.9
    assert (r.train.lr, r.train.layout(1), r.sampling.temperature) == (5e-5, (1, 8), 0.7)
    for c in (t, g, r):
        assert c.train.batch_size == 8 and c.train.epochs == 5 and c.seed == 42
        assert (c.train.betas, c.train.eps, c.train.weight_decay, c.train.grad_clip, c.train.warmup_steps) == \
            ((0.9, 0.999), 1e-8, 0.0, 1.0, 0)
    assert g.sampling.max_new_tokens == 512 and (g.sampling.top_k, g.sampling.top_p) == (0, 1.0)
    assert build_preset("paper", "rl", "/q17", "/t") == r
    with pytest.raises(ValueError, match="not 'sft'"):
        build_preset("paper_gkd", "sft")
    with pytest.raises(ValueError, match="unknown config preset"):
        build_preset("huge", "sft")
    with pytest.raises(ValueError, match="method"):
        build_preset("tiny", "dpo")


def test_layout_follows_world_size():
    cfg = paper_gkd("/s", "/t").train  # global 8, micro 2
    assert cfg.layout(1) == (2, 4) and cfg.layout(2) == (2, 2) and cfg.layout(8) == (1, 1)
    with pytest.raises(ValueError, match="world size 3"):
        cfg.layout(3)


def test_model_presets():
    q8, q17 = model_preset("qwen3-8b"), model_preset("qwen3-1.7b")
    assert (q8.hidden_size, q8.num_hidden_layers, q8.num_attention_heads, q8.num_key_value_heads, q8.head_dim,
            q8.intermediate_size, q8.tie_word_embeddings, q8.vocab_size) == (4096, 36, 32, 8, 128, 12288, False, 151936)
    assert (q17.hidden_size, q17.num_hidden_layers, q17.num_attention_heads, q17.num_key_value_heads,
            q17.intermediate_size, q17.tie_word_embeddings) == (2048, 28, 16, 8, 6144, True)
    assert q8.rope_theta == 1e6 and q17.rms_norm_eps == 1e-6

    def count(c):  # parameters of a Qwen3 of this shape
        attn = c.hidden_size * c.head_dim * (2 * c.num_attention_heads + 2 * c.num_key_value_heads)
        per = attn + 3 * c.hidden_size * c.intermediate_size + 2 * c.hidden_size + 2 * c.head_dim
        return c.vocab_size * c.hidden_size * (1 if c.tie_word_embeddings else 2) + c.num_hidden_layers * per
    assert 8.0e9 < count(q8) < 8.4e9 and 1.6e9 < count(q17) < 2.1e9
    ratio = count(model_preset("tiny-teacher", 1024)) / count(model_preset("tiny-student", 1024))
    assert 4.0 < ratio < 6.5
    with pytest.raises(ValueError, match="unknown model preset"):
        model_preset("gpt2")


def test_one_table_of_methods():
    from distill.training.methods import METHODS, method

    assert {m.name: (m.needs_teacher, m.on_policy, m.teacher_answers, m.prompt_loss, m.paper)
            for m in METHODS.values()} == {
        "sft": (False, "never", False, True, "paper_teacher_sft"), "gkd": (True, "mixed", True, False, "paper_gkd"),
        "rl": (True, "always", False, False, "paper_rl")}
    with pytest.raises(ValueError, match=r"run.method must be one of \('sft', 'gkd', 'rl'\), got 'dpo'"):
        RunConfig(method="dpo")
    with pytest.raises(ValueError, match="unknown method 'dpo'"):
        method("dpo")


def test_every_field_has_a_docstring_and_choices_come_from_the_type():
    import dataclasses

    from distill.training.config import RunConfig, apply_overrides, describe, field_docs

    root = RunConfig()
    sections = [RunConfig] + [type(getattr(root, f.name)) for f in dataclasses.fields(RunConfig)
                              if dataclasses.is_dataclass(getattr(root, f.name))]
    for cls in sections:
        docs = field_docs(cls)
        plain = [f.name for f in dataclasses.fields(cls) if not dataclasses.is_dataclass(getattr(cls(), f.name))]
        assert set(plain) <= set(docs), (cls.__name__, sorted(set(plain) - set(docs)))
    text = describe()
    assert "--train.loss_norm='global'" in text and "Literal['global', 'sequence', 'legacy']" in text
    with pytest.raises(ValueError, match=r"train.loss_norm must be one of \('global', 'sequence', 'legacy'\)"):
        apply_overrides(root, ["--train.loss_norm=tokens"])
    with pytest.raises(ValueError, match=r"model.precision must be one of"):
        dataclasses.replace(root.model, precision="fp16")
    assert apply_overrides(root, ["--gkd.mixing=fraction"]).gkd.mixing == "fraction"


def test_sampling_cuda_graph_is_auto_by_default_and_typed():
    from distill.training.config import SamplingConfig, field_docs

    assert SamplingConfig().cuda_graph is None and "cuda_graph" in field_docs(SamplingConfig)
    cfg = tiny("gkd")
    assert cfg.sampling.cuda_graph is None
    assert apply_overrides(cfg, ["--sampling.cuda_graph=true"]).sampling.cuda_graph is True
    assert apply_overrides(cfg, ["--sampling.cuda_graph=false"]).sampling.cuda_graph is False
    assert apply_overrides(cfg, ["--sampling.cuda_graph=none"]).sampling.cuda_graph is None
    with pytest.raises(ValueError, match="sampling.cuda_graph"):
        apply_overrides(cfg, ["--sampling.cuda_graph=maybe"])
    on = apply_overrides(cfg, ["--sampling.cuda_graph=true"])
    assert from_dict(json.loads(json.dumps(to_dict(on)))) == on
    assert config_diff(cfg, on) == []  # an execution switch: a run may resume with or without graphs

"""distill.qwen3.model.CausalLM against transformers' Qwen3ForCausalLM (same weights, both I/O directions)."""
import json
import os

import pytest
import torch
from safetensors.torch import load_file, save_file

from distill.qwen3.model import CausalLM, Qwen3Config
from distill_helpers import tiny_qwen3_config

transformers = pytest.importorskip("transformers")

# the fields of tiny_qwen3_config that the HF-built model of test_hf_to_ours_parity takes (HF's defaults elsewhere)
HF_SHAPE_FIELDS = ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                   "num_key_value_heads", "head_dim", "tie_word_embeddings", "initializer_range")


def hf_load(path):
    return transformers.AutoModelForCausalLM.from_pretrained(path, dtype=torch.float32,
                                                             attn_implementation="eager").eval()


def ragged_batch(vocab, B=3, T=14, seed=0):
    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(0, vocab, (B, T), generator=g)
    mask = torch.ones(B, T, dtype=torch.long)
    for b in range(1, B):
        mask[b, : 3 * b] = 0  # left padding
    return ids, mask


@pytest.mark.parametrize("tied", [True, False])
@pytest.mark.parametrize("heads,kv", [(4, 4), (4, 2), (4, 1)])
def test_ours_to_hf_parity(tmp_path, tied, heads, kv):
    model = CausalLM(tiny_qwen3_config(tied=tied, heads=heads, kv=kv), seed=1).eval()
    model.save_pretrained(tmp_path)
    names = set(load_file(tmp_path / "model.safetensors"))
    assert ("lm_head.weight" in names) == (not tied)
    hf = hf_load(tmp_path)
    ids, mask = ragged_batch(96)
    pos = (mask.cumsum(-1) - 1).clamp(min=0)
    with torch.no_grad():
        torch.testing.assert_close(model(ids), hf(ids).logits, atol=1e-5, rtol=0)
        ours = model(ids, attention_mask=mask)
        ref = hf(ids, attention_mask=mask, position_ids=pos).logits
    valid = mask.bool()
    torch.testing.assert_close(ours[valid], ref[valid], atol=1e-5, rtol=0)
    assert torch.isfinite(ours).all()


def test_right_padded_batch_takes_the_causal_path_with_equal_logits(tmp_path):
    """Right padding (every row a valid prefix) uses the unmasked causal kernel; the valid
    positions must equal HF with the explicit mask and each row run alone."""
    model = CausalLM(tiny_qwen3_config(), seed=3).eval()
    model.save_pretrained(tmp_path)
    hf = hf_load(tmp_path)
    ids, left = ragged_batch(96, B=3, T=14, seed=4)
    mask = left.flip(-1)  # the same lengths, padding on the right
    with torch.no_grad():
        ours = model(ids, attention_mask=mask)
        ref = hf(ids, attention_mask=mask).logits
        valid = mask.bool()
        torch.testing.assert_close(ours[valid], ref[valid], atol=1e-5, rtol=0)
        for b in range(3):
            n = int(mask[b].sum())
            torch.testing.assert_close(ours[b, :n], model(ids[b:b + 1, :n])[0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("tied", [True, False])
@pytest.mark.parametrize("heads,kv", [(4, 4), (4, 2), (8, 2)])
def test_hf_to_ours_parity(tmp_path, tied, heads, kv):
    shape = tiny_qwen3_config(tied=tied, heads=heads, kv=kv)
    cfg = transformers.Qwen3Config(**{f: getattr(shape, f) for f in HF_SHAPE_FIELDS}, rope_theta=50000.0)
    torch.manual_seed(0)
    hf = transformers.Qwen3ForCausalLM(cfg).eval()
    hf.save_pretrained(tmp_path)
    model = CausalLM.from_pretrained(tmp_path).eval()
    assert model.config.rope_theta == 50000.0 and (model.lm_head is None) == tied
    assert model.num_parameters() == sum(p.numel() for p in hf.parameters())
    ids, mask = ragged_batch(96, seed=3)
    pos = (mask.cumsum(-1) - 1).clamp(min=0)
    with torch.no_grad():
        torch.testing.assert_close(model(ids), hf(ids).logits, atol=1e-5, rtol=0)
        ours = model(ids, attention_mask=mask)
        ref = hf(ids, attention_mask=mask, position_ids=pos).logits
        hid = model.hidden_states(ids)
        ref_hid = hf(ids, output_hidden_states=True).hidden_states[-1]
    valid = mask.bool()
    torch.testing.assert_close(ours[valid], ref[valid], atol=1e-5, rtol=0)
    torch.testing.assert_close(hid, ref_hid, atol=1e-5, rtol=0)
    assert model.lm_head_weight.shape == (96, 64)


def test_attention_bias_parity(tmp_path):
    model = CausalLM(tiny_qwen3_config(attention_bias=True), seed=2).eval()
    with torch.no_grad():
        for layer in model.layers:
            for proj in ("q_proj", "k_proj", "v_proj", "o_proj"):
                getattr(layer.self_attn, proj).bias.normal_(0, 0.1)
    model.save_pretrained(tmp_path)
    hf = hf_load(tmp_path)
    ids, _ = ragged_batch(96)
    with torch.no_grad():
        torch.testing.assert_close(model(ids), hf(ids).logits, atol=1e-5, rtol=0)


def test_pure_padding_row_is_finite_and_grads_flow():
    model = CausalLM(tiny_qwen3_config(), seed=0)
    ids, mask = ragged_batch(96)
    mask[0] = 0
    model(ids, attention_mask=mask).sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_gradient_checkpointing_same_grads():
    ids, mask = ragged_batch(96)
    grads = []
    for ckpt in (False, True):
        model = CausalLM(tiny_qwen3_config(tied=False), seed=4).train()
        model.gradient_checkpointing = ckpt
        model(ids, attention_mask=mask).float().pow(2).mean().backward()
        grads.append([p.grad.clone() for p in model.parameters()])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_seeded_init_and_roundtrip(tmp_path):
    a, b = CausalLM(tiny_qwen3_config(), seed=7), CausalLM(tiny_qwen3_config(), seed=7)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    std = a.embed_tokens.weight.std().item()
    assert 0.08 < std < 0.12  # initializer_range 0.1
    a.save_pretrained(tmp_path)
    c = CausalLM.from_pretrained(tmp_path)
    for k, v in a.state_dict().items():
        assert torch.equal(v, c.state_dict()[k]), k
    assert c.config == a.config
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
    bf = CausalLM.from_pretrained(tmp_path, dtype=torch.bfloat16)
    assert bf.embed_tokens.weight.dtype == torch.bfloat16
    for m in (bf, a.to(torch.bfloat16), CausalLM(tiny_qwen3_config()).to_empty(device="cpu")):
        assert m.inv_freq.dtype == torch.float32 and torch.equal(m.inv_freq, c.inv_freq)  # RoPE stays exact
    bf.save_pretrained(tmp_path / "bf16")
    assert json.loads((tmp_path / "bf16" / "config.json").read_text())["dtype"] == "bfloat16"


def test_sharded_checkpoint_loads(tmp_path):
    model = CausalLM(tiny_qwen3_config(tied=False), seed=5)
    model.save_pretrained(tmp_path / "full")
    tensors = load_file(tmp_path / "full" / "model.safetensors")
    names = sorted(tensors)
    shards = {"model-00001-of-00002.safetensors": names[: len(names) // 2],
              "model-00002-of-00002.safetensors": names[len(names) // 2:]}
    out = tmp_path / "sharded"
    out.mkdir()
    weight_map = {}
    for fn, keys in shards.items():
        save_file({k: tensors[k] for k in keys}, out / fn, metadata={"format": "pt"})
        weight_map.update({k: fn for k in keys})
    (out / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    (out / "config.json").write_text((tmp_path / "full" / "config.json").read_text())
    loaded = CausalLM.from_pretrained(out)
    ids, _ = ragged_batch(96)
    with torch.no_grad():
        assert torch.equal(loaded(ids), model(ids))


def _corrupt(tmp_path, edit_tensors=None, edit_config=None):
    model = CausalLM(tiny_qwen3_config(tied=False), seed=6)
    model.save_pretrained(tmp_path)
    tensors = load_file(tmp_path / "model.safetensors")
    if edit_tensors:
        edit_tensors(tensors)
        save_file(tensors, tmp_path / "model.safetensors")
    if edit_config:
        cfg = json.loads((tmp_path / "config.json").read_text())
        edit_config(cfg)
        (tmp_path / "config.json").write_text(json.dumps(cfg))
    return tmp_path


def test_bad_checkpoints_name_the_problem(tmp_path):
    def rename(t):
        t["model.layers.1.mlp.gate.weight"] = t.pop("model.layers.1.mlp.gate_proj.weight")

    with pytest.raises(ValueError, match=r"missing tensors \['model.layers.1.mlp.gate_proj.weight'\].*"
                                         r"unexpected tensors \['model.layers.1.mlp.gate.weight'\]"):
        CausalLM.from_pretrained(_corrupt(tmp_path / "a", edit_tensors=rename))

    def reshape(t):
        t["model.layers.0.self_attn.k_proj.weight"] = torch.zeros(16, 64)

    with pytest.raises(ValueError, match=r"model.layers.0.self_attn.k_proj.weight.*\(16, 64\).*expected \(32, 64\)"):
        CausalLM.from_pretrained(_corrupt(tmp_path / "b", edit_tensors=reshape))
    with pytest.raises(ValueError, match="missing tensors \\['lm_head.weight'\\]"):
        CausalLM.from_pretrained(_corrupt(tmp_path / "c", edit_tensors=lambda t: t.pop("lm_head.weight")))
    with pytest.raises(ValueError, match="model_type must be 'qwen3'"):
        CausalLM.from_pretrained(_corrupt(tmp_path / "d", edit_config=lambda c: c.update(model_type="llama")))
    with pytest.raises(ValueError, match="architectures"):
        CausalLM.from_pretrained(_corrupt(tmp_path / "e",
                                          edit_config=lambda c: c.update(architectures=["Qwen2ForCausalLM"])))
    with pytest.raises(ValueError, match="use_sliding_window"):
        CausalLM.from_pretrained(_corrupt(tmp_path / "f", edit_config=lambda c: c.update(use_sliding_window=True)))
    with pytest.raises(ValueError, match="rope_scaling"):
        CausalLM.from_pretrained(_corrupt(tmp_path / "g",
                                          edit_config=lambda c: c.update(rope_scaling={"type": "yarn", "factor": 4.0})))
    (tmp_path / "h").mkdir()
    with pytest.raises(FileNotFoundError, match="config"):
        CausalLM.from_pretrained(tmp_path / "h")
    os.remove(_corrupt(tmp_path / "i") / "model.safetensors")
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        CausalLM.from_pretrained(tmp_path / "i")


def test_real_qwen3_configs_parse():
    q17 = {"architectures": ["Qwen3ForCausalLM"], "attention_bias": False, "attention_dropout": 0.0,
           "bos_token_id": 151643, "eos_token_id": 151645, "head_dim": 128, "hidden_act": "silu",
           "hidden_size": 2048, "initializer_range": 0.02, "intermediate_size": 6144,
           "max_position_embeddings": 40960, "max_window_layers": 28, "model_type": "qwen3",
           "num_attention_heads": 16, "num_hidden_layers": 28, "num_key_value_heads": 8, "rms_norm_eps": 1e-06,
           "rope_scaling": None, "rope_theta": 1000000, "sliding_window": None, "tie_word_embeddings": True,
           "torch_dtype": "bfloat16", "transformers_version": "4.51.0", "use_cache": True,
           "use_sliding_window": False, "vocab_size": 151936}
    cfg = Qwen3Config.from_hf_dict(q17)
    assert (cfg.rope_theta, cfg.torch_dtype, cfg.eos_token_id) == (1e6, "bfloat16", 151645)
    assert cfg.tie_word_embeddings and cfg.max_window_layers == 28
    with torch.device("meta"):
        n = CausalLM(cfg).num_parameters()
    assert abs(n - 1.72e9) < 0.01e9  # Qwen3-1.7B model card: 1.7B total, 1.4B non-embedding
    assert abs(n - 151936 * 2048 - 1.41e9) < 0.01e9
    back = Qwen3Config.from_hf_dict(cfg.to_hf_dict())
    assert back == cfg
    hf_dict = {k: v for k, v in cfg.to_hf_dict().items() if k not in ("architectures", "model_type")}
    hf_cfg = transformers.Qwen3Config(**hf_dict)
    assert hf_cfg.rope_parameters["rope_theta"] == 1e6 and hf_cfg.num_key_value_heads == 8


def test_bf16_matches_hf_bf16(tmp_path):
    CausalLM(tiny_qwen3_config(), seed=8).save_pretrained(tmp_path)
    ours = CausalLM.from_pretrained(tmp_path, dtype=torch.bfloat16).eval()
    hf = transformers.AutoModelForCausalLM.from_pretrained(tmp_path, dtype=torch.bfloat16, attn_implementation="sdpa")
    ids = torch.randint(0, 96, (2, 200), generator=torch.Generator().manual_seed(8))
    with torch.no_grad():
        a, b = ours(ids).float(), hf.eval()(ids).logits.float()
    assert ours(ids).dtype == torch.bfloat16
    torch.testing.assert_close(a, b, atol=2e-2, rtol=0)  # same op order: in practice bit-identical

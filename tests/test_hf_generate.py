"""Checkpoints generate correctly outside the project: config.json and generation_config.json carry
the stop tokens, so transformers' ``generate`` stops at the first <|im_end|>, with the tokens of
``rollout.generate`` (greedy)."""
import json

import pytest
import torch

import rollout
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import eos_token_ids, model_vocab_size, pad_token_id, train_tokenizer
from distill.training.checkpoint import generation_config, save_checkpoint, with_stop_ids
from distill.training.presets import tiny
from distill_helpers import HAND_WRITTEN, tiny_qwen3_config

transformers = pytest.importorskip("transformers")


@pytest.fixture(scope="module")
def tok():
    return train_tokenizer([m["content"] for r in HAND_WRITTEN for m in r["messages"]] * 5, 400)


def test_hf_generate_stops_at_the_first_im_end_like_rollout(tmp_path, tok):
    im_end, endoftext = tok.convert_tokens_to_ids("<|im_end|>"), tok.convert_tokens_to_ids("<|endoftext|>")
    # Qwen3Config's default init std and RoPE theta, not tiny_qwen3_config's: the greedy path below depends on them
    cfg = tiny_qwen3_config(model_vocab_size(tok), tied=False, intermediate_size=128, initializer_range=0.02,
                            rope_theta=1_000_000.0, max_position_embeddings=1024)
    model = CausalLM(cfg, seed=0).eval()
    prompt = tok.apply_chat_template(HAND_WRITTEN[0]["messages"][:2], add_generation_prompt=True, tokenize=False)
    ids = tok(prompt, add_special_tokens=False)["input_ids"]
    # make the greedy path stop after a few tokens: <|im_end|>'s head row becomes 1.5x the row of the
    # 4th greedy token, so its logit beats that token's wherever the token would win
    free = rollout.generate(model, [ids], max_new_tokens=8, temperature=0.0).completions[0]
    assert im_end not in free[:4]
    with torch.no_grad():
        model.lm_head.weight[im_end] = 1.5 * model.lm_head.weight[free[3]]
    ours = rollout.generate(model, [ids], max_new_tokens=64, temperature=0.0, eos_token_ids=eos_token_ids(tok),
                            pad_token_id=pad_token_id(tok)).completions[0]
    assert ours[-1] == im_end and len(ours) <= 4

    run = tiny("gkd")
    save_checkpoint(tmp_path, model_state=model.state_dict(), model_config=model.config, tokenizer=tok, run_config=run)
    with open(tmp_path / "config.json") as f:
        config = json.load(f)
    assert config["eos_token_id"] == im_end and config["pad_token_id"] == endoftext
    with open(tmp_path / "generation_config.json") as f:
        gen = json.load(f)
    assert gen == {"do_sample": True, "eos_token_id": [im_end, endoftext],
                   "max_new_tokens": run.sampling.max_new_tokens, "pad_token_id": endoftext,
                   "temperature": run.sampling.temperature, "top_k": run.sampling.top_k, "top_p": run.sampling.top_p}

    hf = transformers.AutoModelForCausalLM.from_pretrained(str(tmp_path), dtype=torch.float32).eval()
    assert list(hf.generation_config.eos_token_id) == [im_end, endoftext]
    out = hf.generate(torch.tensor([ids]), attention_mask=torch.ones(1, len(ids), dtype=torch.long),
                      do_sample=False, max_new_tokens=64)
    assert out[0, len(ids):].tolist() == ours  # stops at the first <|im_end|>, same tokens


def test_real_checkpoint_ids_and_generation_fields_are_kept(tok):
    im_end, endoftext = tok.convert_tokens_to_ids("<|im_end|>"), tok.convert_tokens_to_ids("<|endoftext|>")
    cfg = with_stop_ids(tiny_qwen3_config(512, bos_token_id=endoftext, eos_token_id=7, pad_token_id=None), tok)
    assert (cfg.bos_token_id, cfg.eos_token_id, cfg.pad_token_id) == (endoftext, 7, endoftext)
    base = {"bos_token_id": endoftext, "eos_token_id": [9, im_end], "top_p": 0.95, "top_k": 20, "temperature": 0.6,
            "do_sample": True, "transformers_version": "4.51.0"}
    gen = generation_config(tok, tiny("rl").sampling, base)
    assert gen["eos_token_id"] == [im_end, endoftext, 9] and gen["bos_token_id"] == endoftext
    assert (gen["top_p"], gen["top_k"], gen["temperature"]) == (1.0, 0, 0.7)  # the recipe's sampling wins
    assert gen["transformers_version"] == "4.51.0"
    assert generation_config(tok) == {"eos_token_id": [im_end, endoftext], "pad_token_id": endoftext}

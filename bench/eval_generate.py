"""Evaluation-generation benchmark (docs/benchmarks.md E2): greedy answers for a validation split through
the project's path (``distill.evaluation.evaluate.generate_answers`` -> ``rollout.generate``) vs a loop over HF
``generate`` on the same checkpoint.

    python bench/eval_generate.py                      # CPU: 64 synthetic val frames, 128 new tokens, batch 16
    python bench/eval_generate.py --device cuda --dtype bfloat16 --num-val 256

Setup (all in a temporary folder): a synthetic dataset (``planning_eval.synthetic``), a byte-level
BPE trained on its messages (``distill.qwen3.tokenizer.train_tokenizer``), the reference tiny model
(Qwen3 architecture, 4 layers, hidden 256, 4 q / 2 kv heads, head_dim 64, MLP 768, tied; vocab =
the tokenizer's, padded to a multiple of 64), randomly initialised by ``distill.qwen3.model.CausalLM``,
saved with its tokenizer and loaded twice: by ``CausalLM.from_pretrained`` (as ``eval.py generate``
does) and by ``transformers.AutoModelForCausalLM.from_pretrained``. The prompts are the val frames'
system + user messages rendered with the checkpoint's chat template (``distill.training.data.render``).

Both contenders get the same prompts in the same batches (sorted by token length, as
``generate_answers`` batches them; batch 16), left padding with an attention mask, greedy decoding,
``max_new_tokens`` new tokens at most, the same EOS set (``<|im_end|>``, ``<|endoftext|>``) and pad id;
each timing includes tokenising the prompts and decoding the answers. A random model rarely stops
early, so most rows run the full budget in both. Figures: frames/s for both and their ratio
(target >= 1.5x on CPU), how many decoded answers are identical, and, to explain the ratio, the
prefill alone (the same runs with 1 new token) and the decode-only ratio (total - prefill). Timings are the best of
``--repeats`` interleaved rounds after a short warm-up. Prints a table, then one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import torch
from _common import print_figures, sync, synthetic_data_and_tokenizer  # also puts the repository root on sys.path

import planning_eval
from distill.evaluation.evaluate import generate_answers
from distill.qwen3.model import CausalLM, Qwen3Config
from distill.qwen3.tokenizer import eos_token_ids, load_tokenizer, model_vocab_size, pad_token_id, save_tokenizer
from distill.training.data import render
from planning_eval.layout import split_file

TINY = dict(hidden_size=256, intermediate_size=768, num_hidden_layers=4, num_attention_heads=4,
            num_key_value_heads=2, head_dim=64, tie_word_embeddings=True)


def build_checkpoint(root, num_train, num_val, tokenizer_vocab, seed, init_std):
    """Synthetic data + tokenizer + random tiny model saved in ``root/ckpt``; returns (data, ckpt)."""
    data, ckpt = os.path.join(root, "data"), os.path.join(root, "ckpt")
    tok = synthetic_data_and_tokenizer(data, num_train, num_val, seed=seed, vocab_size=tokenizer_vocab,
                                       splits=("train", "val"))
    cfg = Qwen3Config(vocab_size=model_vocab_size(tok), rope_theta=1e6, initializer_range=init_std, **TINY)
    CausalLM(cfg, seed=seed).save_pretrained(ckpt)
    save_tokenizer(tok, ckpt)
    return data, ckpt


def hf_answers(hf, tokenizer, prompts, *, max_new_tokens, batch_size, device):
    """Greedy answers through HF ``generate``, batched exactly as ``generate_answers`` batches."""
    ids = tokenizer(prompts, add_special_tokens=False)["input_ids"]
    order = sorted(range(len(ids)), key=lambda i: len(ids[i]))
    eos, pad = eos_token_ids(tokenizer), pad_token_id(tokenizer)
    answers = [None] * len(ids)
    for start in range(0, len(order), batch_size):
        rows = order[start:start + batch_size]
        P = max(len(ids[i]) for i in rows)
        x = torch.full((len(rows), P), pad, dtype=torch.long)
        mask = torch.zeros_like(x)
        for b, i in enumerate(rows):
            x[b, P - len(ids[i]):], mask[b, P - len(ids[i]):] = torch.tensor(ids[i]), 1
        with torch.inference_mode():
            out = hf.generate(x.to(device), attention_mask=mask.to(device), max_new_tokens=max_new_tokens,
                              do_sample=False, eos_token_id=list(eos), pad_token_id=pad,
                              top_k=None, top_p=None, temperature=None)
        for b, i in enumerate(rows):
            completion = out[b, P:].tolist()
            cut = next((k for k, t in enumerate(completion) if t in eos), len(completion))
            answers[i] = tokenizer.decode(completion[:cut], skip_special_tokens=False)
    return answers


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-val", type=int, default=64, help="validation frames generated for (N)")
    ap.add_argument("--num-train", type=int, default=256, help="extra frames the tokenizer is trained on")
    ap.add_argument("--new-tokens", type=int, default=128)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--tokenizer-vocab", type=int, default=2048)
    ap.add_argument("--init-std", type=float, default=0.1, help="random init std (0.1: less degenerate text)")
    ap.add_argument("--hf-attn", default="sdpa", help="comma list of HF attention implementations (sdpa, eager)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from transformers import AutoModelForCausalLM
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()

    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    with tempfile.TemporaryDirectory(prefix="bench_eval_") as root:
        data, ckpt = build_checkpoint(root, args.num_train, args.num_val, args.tokenizer_vocab, args.seed,
                                      args.init_std)
        tokenizer = load_tokenizer(ckpt)
        ours = CausalLM.from_pretrained(ckpt, dtype=dtype, device=device).eval()
        hfs = {attn: AutoModelForCausalLM.from_pretrained(ckpt, dtype=dtype, attn_implementation=attn,
                                                        trust_remote_code=False)
               .to(device).eval() for attn in args.hf_attn.split(",")}
        records = planning_eval.load_messages(split_file(data, "val"))
    prompts = [render(tokenizer, r["messages"])[0] for r in records]
    lens = [len(x) for x in tokenizer(prompts, add_special_tokens=False)["input_ids"]]
    fns = {}
    for new, tag in ((args.new_tokens, ""), (1, "_prefill")):  # 1 new token: the prefill alone
        kw = dict(max_new_tokens=new, batch_size=args.batch_size)
        fns[f"ours{tag}"] = lambda ps, kw=kw: generate_answers(ours, tokenizer, ps, progress=False, **kw)
        for attn, hf in hfs.items():
            fns[f"hf_{attn}{tag}"] = lambda ps, hf=hf, kw=kw: hf_answers(hf, tokenizer, ps, device=device, **kw)

    warm = prompts[:min(len(prompts), args.batch_size)]
    for k, fn in fns.items():  # warm-up: one batch each
        if not k.endswith("_prefill"):
            fn(warm)
    best = {k: float("inf") for k in fns}
    answers = {}
    for _ in range(args.repeats):  # interleaved rounds: a load spike hits every contender alike
        for k, fn in fns.items():
            sync(device)
            t0 = time.perf_counter()
            answers[k] = fn(prompts)
            sync(device)
            best[k] = min(best[k], time.perf_counter() - t0)

    n = len(prompts)
    res = {"bench": "eval_generate", "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
           "dtype": args.dtype, "threads": torch.get_num_threads(), "frames": n, "batch_size": args.batch_size,
           "new_tokens": args.new_tokens, "vocab": ours.config.vocab_size,
           "prompt_tokens_min": min(lens), "prompt_tokens_max": max(lens),
           "prompt_tokens_mean": sum(lens) / n,
           "ours_frames_s": n / best["ours"], "ours_seconds": best["ours"]}
    rows = [("prompts (tokens min / mean / max)", f"{n} ({min(lens)} / {sum(lens) / n:.0f} / {max(lens)})", ""),
            ("ours: frames/s (seconds)", f"{res['ours_frames_s']:.2f} ({best['ours']:.2f} s)", "")]
    for attn in hfs:
        k = f"hf_{attn}"
        res[f"{k}_frames_s"], res[f"{k}_seconds"] = n / best[k], best[k]
        res[f"ratio_{attn}"] = best[k] / best["ours"]
        res[f"identical_{attn}"] = sum(a == b for a, b in zip(answers["ours"], answers[k]))
        rows.append((f"HF {attn}: frames/s (seconds)", f"{res[f'{k}_frames_s']:.2f} ({best[k]:.2f} s)", ""))
        rows.append((f"E2 speed-up ours / HF {attn}", f"{res[f'ratio_{attn}']:.2f}x", ">= 1.5x on CPU"))
        rows.append((f"decoded answers identical to HF {attn}", f"{res[f'identical_{attn}']}/{n}", f"{n}/{n}"))
        p_ours, p_hf = best["ours_prefill"], best[f"{k}_prefill"]
        res["prefill_seconds_ours"], res[f"prefill_seconds_hf_{attn}"] = p_ours, p_hf
        res[f"prefill_share_hf_{attn}"] = p_hf / best[k]
        res[f"decode_ratio_{attn}"] = (best[k] - p_hf) / max(best["ours"] - p_ours, 1e-9)
        rows.append((f"  prefill (1 new token) s, ours / HF {attn}", f"{p_ours:.2f} / {p_hf:.2f} "
                     f"({100 * res[f'prefill_share_hf_{attn}']:.0f}% of HF's time)", "(info)"))
        rows.append((f"  decode-only speed-up ours / HF {attn}", f"{res[f'decode_ratio_{attn}']:.2f}x", "(info)"))

    print_figures(f"eval-generate benchmark (E2): {res['device']}, {args.dtype}, threads {res['threads']}, batch "
                  f"{args.batch_size}, {args.new_tokens} new tokens, vocab {res['vocab']}, best of {args.repeats}",
                  rows, 40)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()}))


if __name__ == "__main__":
    main()

"""ST: a rollout at the caller's intra-op threads against the same call at ``num_threads=1``.

    OMP_NUM_THREADS=2 OMP_WAIT_POLICY=PASSIVE python bench/rollout_threads.py [--rounds 3]

For each model shape and batch size below: random weights, B GPT-Driver-length prompts (one
250-token shared prefix + 250-450 tokens of each row's own, as S7), 128 new tokens, per-row seeds,
T 0.9. ``rollout.generate`` runs at the process's thread count and with ``num_threads=1``,
interleaved round by round (the order reversed every other round); each figure is the best of
``--rounds``. Prints a table (seconds, ratio caller's / one thread, whether the tokens and the
log-probs are identical), then one JSON line. What the trainer's ``sampling.rollout_threads``
(1 in the tiny preset) is measured by.
"""
from __future__ import annotations

import argparse
import json
import os

import torch
from _common import print_figures  # also puts the repository root on sys.path
from sampler import PRESETS, gpt_driver_prompts, round_times

from distill.qwen3.model import CausalLM, Qwen3Config
from rollout import generate

SHAPES = dict(PRESETS)
SHAPES["mid-512"] = dict(vocab_size=8192, hidden_size=512, intermediate_size=1536, num_hidden_layers=6,
                         num_attention_heads=8, num_key_value_heads=4, head_dim=64, tie_word_embeddings=True)
CASES = [("tiny-student", 1), ("tiny-student", 4), ("tiny-student", 8), ("tiny-student", 16),
         ("tiny", 4), ("tiny", 8), ("tiny", 16), ("mid-512", 8)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--new-tokens", type=int, default=128)
    ap.add_argument("--cases", default=None, help="comma list of shape:batch (default: all)")
    args = ap.parse_args()
    cases = CASES if args.cases is None else [(c.split(":")[0], int(c.split(":")[1])) for c in args.cases.split(",")]
    threads = torch.get_num_threads()
    device = torch.device("cpu")
    rows, res = [], {"bench": "rollout_threads", "threads": threads,
                     "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset"), "cases": []}
    for shape, batch in cases:
        cfg = Qwen3Config(**SHAPES[shape], rope_theta=1e6, initializer_range=0.1)
        model = CausalLM(cfg, seed=0).eval()
        prompts = gpt_driver_prompts(batch, cfg.vocab_size, seed=7)
        kw = dict(max_new_tokens=args.new_tokens, temperature=0.9, seed=list(range(batch)))
        fns = {"caller": lambda: generate(model, prompts, **kw),
               "one": lambda: generate(model, prompts, num_threads=1, **kw)}
        t = {k: min(v) for k, v in round_times(fns, device, args.rounds, alternate=True).items()}
        a, b = fns["caller"](), fns["one"]()
        same_tok, same_lp = bool(torch.equal(a.tokens, b.tokens)), bool(torch.equal(a.logprobs, b.logprobs))
        ratio = t["caller"] / t["one"]
        res["cases"].append(dict(shape=shape, hidden=cfg.hidden_size, batch=batch, caller_s=round(t["caller"], 4),
                                 one_s=round(t["one"], 4), ratio=round(ratio, 3), tokens_identical=same_tok,
                                 logprobs_identical=same_lp))
        rows.append((f"{shape} (hidden {cfg.hidden_size}) B {batch}",
                     f"{t['caller']:.3f} / {t['one']:.3f} s = {ratio:.2f}x; tokens {same_tok}, log-probs {same_lp}",
                     "-"))
    print_figures(f"ST: rollout at {threads} threads / at num_threads=1 (OMP_WAIT_POLICY "
                  f"{res['omp_wait_policy']}, best of {args.rounds})", rows, 60)
    print(json.dumps(res))


if __name__ == "__main__":
    main()

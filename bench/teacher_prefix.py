"""TP: the teacher's no-grad scoring of a micro-batch, whole rows against the shared prefix once.

    OMP_NUM_THREADS=2 OMP_WAIT_POLICY=PASSIVE python bench/teacher_prefix.py [--rounds 5]

A lever on the GKD step, "the teacher's scoring can reuse a prefix cache": every GPT-Driver prompt starts
with the same system message, so the teacher could run it once per micro-batch and score the rest
of each row against its K/V. For each teacher shape and micro-batch size below: random weights, B
rows of a GPT-Driver-length prompt (250 shared tokens + 250-450 of each row's own, as S7) and 128
completion tokens, laid out as the trainer's micro-batches are (``distill.training.data.collate``: right-padded
to a multiple of 64 columns).
  * whole: ``model.hidden_states(tokens, attn)``, what the trainer runs (one causal forward over
    the right-padded rows: SDPA's causal kernel without a mask);
  * shared: the prefix through the model at batch 1 into a ``rollout.KVCache``
    (``KVCache.open_shared``), then each row's remainder as one (B, T - Lp) block against it (the
    masked kernel: the remainder's keys carry the padding mask), the prefix's hidden states
    broadcast to every row.
The two interleaved round by round (order reversed every other round), best of ``--rounds``.
Prints a table (milliseconds, ratio whole / shared, the largest difference on real tokens), then
one JSON line. The shared form changes the floats by reduction order, so it could only ever be a
flag; it is kept out of the library unless this figure says it pays.
"""
from __future__ import annotations

import argparse
import json
import os

import torch
from _common import print_figures  # also puts the repository root on sys.path
from sampler import PRESETS, gpt_driver_prompts, round_times

from distill.qwen3.model import CausalLM, Qwen3Config
from distill.training.data import collate
from distill.training.presets import model_preset
from rollout import KVCache, shared_prefix_length

MODELS = {  # name -> its config
    "tiny-teacher": lambda: model_preset("tiny-teacher", 1024),
    "tiny (hidden 256)": lambda: Qwen3Config(**PRESETS["tiny"], rope_theta=1e6, initializer_range=0.1),
}
CASES = [("tiny-teacher", 2), ("tiny-teacher", 4), ("tiny (hidden 256)", 2)]


def score_shared(model: CausalLM, tokens: torch.Tensor, attn: torch.Tensor, lp: int) -> torch.Tensor:
    """(B, T, K) hidden states: the first ``lp`` tokens (the same in every row) at batch 1, the rest
    against their K/V."""
    B, T = tokens.shape
    layers, kv_heads, head_dim = model.kv_layout()
    cache = KVCache(layers, B, T, kv_heads, head_dim, dtype=torch.float32, device=tokens.device)
    cache.open_shared(lp)
    prefix = model(tokens[:1, :lp], position_ids=torch.arange(lp)[None], cache=cache, return_hidden=True)
    cache.open(attn[:, lp:])
    rest = model(tokens[:, lp:], position_ids=torch.arange(lp, T)[None].expand(B, -1), cache=cache,
                 return_hidden=True)  # (B, T - lp, K)
    return torch.cat([prefix.expand(B, -1, -1), rest], dim=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--completion", type=int, default=128, help="completion tokens per row")
    args = ap.parse_args()
    threads, device = torch.get_num_threads(), torch.device("cpu")
    rows, res = [], {"bench": "teacher_prefix", "threads": threads,
                     "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset"), "cases": []}
    for shape, batch in CASES:
        cfg = MODELS[shape]()
        model, vocab = CausalLM(cfg, seed=0).eval(), cfg.vocab_size
        prompts = gpt_driver_prompts(batch, vocab, seed=7)
        g = torch.Generator().manual_seed(11)
        completions = [torch.randint(1, vocab, (args.completion,), generator=g).tolist() for _ in prompts]
        tokens, attn, _ = collate(prompts, completions, 0)  # the trainer's micro-batch layout
        lp = shared_prefix_length(prompts)
        with torch.no_grad():
            fns = {"whole": lambda: model.hidden_states(tokens, attn),
                   "shared": lambda: score_shared(model, tokens, attn, lp)}
            t = {k: min(v) for k, v in round_times(fns, device, args.rounds, alternate=True).items()}
            diff = float(((fns["whole"]() - fns["shared"]()).abs() * attn[..., None]).max())
        ratio = t["whole"] / t["shared"]
        res["cases"].append(dict(shape=shape, batch=batch, prefix=lp, columns=tokens.shape[1],
                                 whole_ms=round(t["whole"] * 1e3, 2), shared_ms=round(t["shared"] * 1e3, 2),
                                 ratio=round(ratio, 3), max_abs_diff=diff))
        rows.append((f"{shape}, B {batch}, prefix {lp} of {tokens.shape[1]} columns",
                     f"{t['whole'] * 1e3:.1f} / {t['shared'] * 1e3:.1f} ms = {ratio:.2f}x; max |diff| {diff:.1e}",
                     "-"))
    print_figures(f"TP: teacher scoring, whole rows / shared prefix once ({threads} threads, OMP_WAIT_POLICY "
                  f"{res['omp_wait_policy']}, best of {args.rounds})", rows, 56)
    print(json.dumps(res))


if __name__ == "__main__":
    main()

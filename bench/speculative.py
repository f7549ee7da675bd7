"""SP: speculative decoding (``rollout.speculative_generate``) against the target decoding alone.

For each draft and each k: greedy answers of the target alone (``rollout.generate``) and with the
draft proposing k tokens per target forward, on the same prompts and batches; the answers must be
identical; the figures are the acceptance rate, the completion tokens per target forward and the
wall-time ratio. With ``--target`` and ``--draft NAME=DIR`` it runs on trained checkpoints (the
miniature's teacher and students: the figures that mean something); without, on a synthetic setup
with random weights (the target a random ``tiny-teacher``, the drafts a random ``tiny-student``
and the target itself), where only the time per verified block means anything.

The paper-scale projection: a decode step at small batch reads the weights once, so its cost is
proportional to the bytes of the weights; c = draft bytes / target bytes (Qwen3-1.7B / Qwen3-8B,
from the presets' parameter counts, the same dtype). One round costs (k + 1) draft steps and one
(k + 1)-token target forward, taken as one target step (memory-bound), so 1 + (k + 1) c target
steps; it yields E = (1 - a^(k+1)) / (1 - a) tokens when each proposal is accepted with
probability a independently of the others. Speed-up = E / (1 + (k + 1) c). The assumptions: a
memory-bound target step (true at batch 1-16 for 8B on one GPU), acceptance independent of the
position in the block (real acceptance falls along the block, so this is an upper estimate), and
no overlap of draft and target work.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import _common  # noqa: F401  (puts the repository root on sys.path)
import torch

import rollout
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import eos_token_ids, load_tokenizer, pad_token_id
from distill.training.data import render
from distill.training.presets import model_preset
from planning_eval import layout, load_messages


def projected_speedup(alpha: float, k: int, cost_ratio: float) -> float:
    """E / (1 + (k + 1) c) of the module docstring."""
    tokens = k + 1 if alpha >= 1.0 else (1 - alpha ** (k + 1)) / (1 - alpha)
    return tokens / (1 + (k + 1) * cost_ratio)


def paper_cost_ratio() -> float:
    """Qwen3-1.7B's parameters over Qwen3-8B's (the presets, on the meta device)."""
    with torch.device("meta"):
        small = CausalLM(model_preset("qwen3-1.7b")).num_parameters()
        large = CausalLM(model_preset("qwen3-8b")).num_parameters()
    return small / large


def _prompts(tokenizer, data: str, split: str, limit: int) -> list[list[int]]:
    records = load_messages(layout.split_file(data, split))[:limit]
    texts = [render(tokenizer, r["messages"])[0] for r in records]
    return tokenizer(texts, add_special_tokens=False)["input_ids"]


def _batches(prompts, batch_size):
    order = sorted(range(len(prompts)), key=lambda i: len(prompts[i]))  # what eval.py generate does
    return [[prompts[i] for i in order[s:s + batch_size]] for s in range(0, len(order), batch_size)]


def _timed(fn, repeats):
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def measure(target, drafts: dict, prompts, *, ks, max_new_tokens, batch_size, eos, pad, repeats) -> list[dict]:
    batches = _batches(prompts, batch_size)

    def plain():
        return [rollout.generate(target, b, max_new_tokens=max_new_tokens, temperature=0.0, eos_token_ids=eos,
                                 pad_token_id=pad) for b in batches]

    t_plain, ref = _timed(plain, repeats)
    ref_tokens = [c for r in ref for c in r.completions]
    rows = []
    for name, draft in drafts.items():
        for k in ks:
            def spec(draft=draft, k=k):
                return [rollout.speculative_generate(target, draft, b, k=k, max_new_tokens=max_new_tokens,
                                                     eos_token_ids=eos, pad_token_id=pad) for b in batches]

            t_spec, out = _timed(spec, repeats)
            accepted = sum(int(r.accepted.sum()) for r in out)
            proposed = sum(int(r.proposed.sum()) for r in out)
            tokens = sum(int(r.completion_lengths.sum()) for r in out)
            passes = sum(int(r.target_passes.sum()) for r in out)
            rows.append({"draft": name, "k": k, "identical": [c for r in out for c in r.completions] == ref_tokens,
                         "acceptance": accepted / max(1, proposed), "tokens_per_pass": tokens / max(1, passes),
                         "plain_s": t_plain, "speculative_s": t_spec, "wall_ratio": t_plain / t_spec})
    return rows


def _synthetic(tmp: str, frames: int):
    from _common import synthetic_data_and_tokenizer

    from distill.qwen3.tokenizer import model_vocab_size

    data = os.path.join(tmp, "data")
    tok = synthetic_data_and_tokenizer(data, frames, 4, splits=("train",))
    vocab = model_vocab_size(tok)
    target = CausalLM(model_preset("tiny-teacher", vocab), seed=1).eval()
    drafts = {"random tiny-student": CausalLM(model_preset("tiny-student", vocab), seed=2).eval(), "target": target}
    return data, tok, target, drafts


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--target", help="the target checkpoint (default: the synthetic random setup)")
    ap.add_argument("--draft", action="append", default=[], metavar="NAME=DIR", help="a draft checkpoint (repeat)")
    ap.add_argument("--data", help="the data folder of the checkpoints (with --target)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, default=32, help="prompts")
    ap.add_argument("--ks", default="2,4,6")
    ap.add_argument("--max-new-tokens", type=int, default=160, help="the miniature's answers are 100-170 tokens")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=1, help="runs of each decoding (best kept)")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    ks = [int(x) for x in args.ks.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        if args.target:
            if not args.data or not args.draft:
                ap.error("--target needs --data and at least one --draft NAME=DIR")
            tok, target = load_tokenizer(args.target), CausalLM.from_pretrained(args.target).eval()
            drafts = {n: CausalLM.from_pretrained(d).eval() for n, d in (x.split("=", 1) for x in args.draft)}
            data, split, setting = args.data, args.split, "checkpoints"
        else:
            data, tok, target, drafts = _synthetic(tmp, args.limit)
            split, setting = "train", "synthetic, random weights (acceptance means nothing)"
        prompts = _prompts(tok, data, split, args.limit)
        rows = measure(target, drafts, prompts, ks=ks, max_new_tokens=args.max_new_tokens,
                       batch_size=args.batch_size, eos=eos_token_ids(tok), pad=pad_token_id(tok),
                       repeats=args.repeats)
    c = paper_cost_ratio()
    print(f"SP: speculative vs plain greedy decoding ({setting}; {len(prompts)} prompts, batch {args.batch_size}, "
          f"{args.max_new_tokens} new tokens, {torch.get_num_threads()} threads)")
    print(f"{'draft':<22} {'k':>2}  identical  acceptance  tokens/pass  plain s  spec s  wall ratio  "
          f"paper-scale speed-up (c = {c:.3f})")
    for r in rows:
        r["paper_speedup"] = projected_speedup(r["acceptance"], r["k"], c)
        print(f"{r['draft']:<22} {r['k']:>2}  {str(r['identical']):<9}  {r['acceptance']:>10.3f}  "
              f"{r['tokens_per_pass']:>11.2f}  {r['plain_s']:>7.2f}  {r['speculative_s']:>6.2f}  "
              f"{r['wall_ratio']:>9.2f}x  {r['paper_speedup']:.2f}x")
    print(json.dumps({"bench": "speculative", "setting": setting, "cost_ratio": round(c, 4),
                      "rows": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}
                               for r in rows]}))
    if not all(r["identical"] for r in rows):
        raise SystemExit("speculative answers differ from the target's greedy answers")


if __name__ == "__main__":
    main()

"""PF: the training forward + backward of a miniature micro-batch, whole rows against the shared prefix once.

    OMP_NUM_THREADS=2 OMP_WAIT_POLICY=PASSIVE python bench/train_prefix.py [--rounds 3] [--compile]

The levers on the miniature's training step. Every GPT-Driver prompt begins with the same system message
(256 of a row's ~500 tokens at the miniature's tokenizer), so with ``train.share_prefix`` the
teacher's and the student's training forwards compute it once per micro-batch and each row's valid
rest, packed with the others' (no pad token), against its keys
(``CausalLM.hidden_states(share_prefix=True)``). For tiny-teacher and tiny-student
(random weights), micro-batches of 8 rows of the mini recipe's data (mini-sized scenes, a BPE of
1,024 tokens cutting numbers as the recipe does), laid out as the trainer lays them out
(``distill.training.data.collate``), the seconds of one forward + backward of a loss over the answer
tokens, ``whole`` and ``shared`` interleaved round by round, best of ``--rounds`` (three batches each).
``--compile`` adds ``torch.compile`` of the whole form (its compile time apart; one batch shape, so
one compilation; a run sees a shape per padded length). Then one row's attention call of the shared
form, forward + backward, with the tiny student's grouped heads (2 query heads on 1 K/V head) and with
the K/V heads expanded, as the model runs it (a row of 226 tokens after a prefix of 274; best of 20).
Prints the tables and last one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import random
import tempfile
import time

import _common  # also puts the repository root on sys.path


def _batches(tok, data: str, n: int):
    from distill.qwen3.tokenizer import pad_token_id
    from distill.training.data import collate, load_examples
    from planning_eval.layout import split_file

    ex = load_examples(split_file(data, "train"), tok, max_prompt_tokens=2048, max_answer_tokens=256)
    rng = random.Random(0)
    return [collate([list(e.prompt_ids) for e in rows], [list(e.answer_ids) for e in rows], pad_token_id(tok))
            for rows in (rng.sample(ex, 8) for _ in range(n))]


def _time(fn, batches) -> float:
    t = time.perf_counter()
    for tokens, attn, comp in batches:
        h = fn(tokens, attn)
        h[:, :-1][comp[:, 1:]].float().pow(2).mean().backward()
    return (time.perf_counter() - t) / len(batches)


def _row_attention(grouped: bool, rounds: int = 20) -> float:
    """Seconds of one row's forward + backward attention call (distill.qwen3.model.Attention.forward_shared)."""
    import torch
    import torch.nn.functional as F

    P, n, D, Hq = 274, 226, 32, 2
    idx = torch.arange(n)
    mask = torch.cat([torch.ones(n, P, dtype=torch.bool), idx[None, :] <= idx[:, None]], dim=1)[None, None]
    g, best = torch.Generator().manual_seed(0), float("inf")
    for _ in range(rounds):
        q = torch.randn(1, Hq, n, D, generator=g).requires_grad_()
        k, v = (torch.randn(1, 1, P + n, D, generator=g).requires_grad_() for _ in range(2))
        t = time.perf_counter()
        if grouped:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=True)
        else:
            ke, ve = k.repeat_interleave(Hq, 1), v.repeat_interleave(Hq, 1)
            y = F.scaled_dot_product_attention(q, ke, ve, attn_mask=mask)
        y.sum().backward()
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--compile", action="store_true")
    args = p.parse_args(argv)

    import torch

    from distill.experiment.recipes import RECIPES
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import model_vocab_size
    from distill.training.presets import model_preset
    from planning_eval.synthetic import write_dataset

    recipe = RECIPES["mini"]
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "data")
        write_dataset(data, 64, 8, 0, max_objects=recipe.max_objects)
        tok = _common.tokenizer_for(data, recipe.tokenizer_vocab, numbers=recipe.tokenizer_numbers)
        batches = _batches(tok, data, 3)
    shared_tokens = int(((batches[0][0] == batches[0][0][:1]).all(0)).long().cumprod(0).sum())
    rows, out = [], {}
    for preset in (recipe.teacher_model, recipe.student_model):
        model = CausalLM(model_preset(preset, model_vocab_size(tok)), seed=0).train()
        forms = {"whole": model.hidden_states, "shared": lambda t, a, m=model: m.hidden_states(t, a, share_prefix=True)}
        compile_s = None
        if args.compile:
            compiled = torch.compile(model.hidden_states)
            t = time.perf_counter()
            _time(compiled, batches[:1])
            compile_s = time.perf_counter() - t
            forms["compiled"] = compiled
        best = {k: float("inf") for k in forms}
        for r in range(args.rounds):
            for name in (list(forms) if r % 2 == 0 else list(forms)[::-1]):
                best[name] = min(best[name], _time(forms[name], batches))
        out[preset] = {**{k: round(v, 4) for k, v in best.items()}, "compile_s": compile_s}
        rows.append((preset, best, compile_s))
    device = f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"
    print(f"\nPF: forward + backward of a micro-batch of 8 ({tuple(batches[0][0].shape)} columns, the first "
          f"{shared_tokens} shared); seconds, best of {args.rounds}; {device}")
    print("| model | whole | shared | whole / shared |" + (" compiled | whole / compiled | compile s |" if args.compile
                                                          else "") + "\n|---|---|---|---|" + ("---|---|---|" if
                                                                                             args.compile else ""))
    for preset, best, compile_s in rows:
        line = f"| {preset} | {best['whole']:.3f} | {best['shared']:.3f} | {best['whole'] / best['shared']:.2f}x |"
        if args.compile:
            line += f" {best['compiled']:.3f} | {best['whole'] / best['compiled']:.2f}x | {compile_s:.0f} |"
        print(line)
    row = {"grouped": _row_attention(True), "expanded": _row_attention(False)}
    print(f"\none row's attention, forward + backward (ms): grouped heads {row['grouped'] * 1e3:.2f}, "
          f"expanded {row['expanded'] * 1e3:.2f} ({row['grouped'] / row['expanded']:.2f}x)")
    print(json.dumps({"bench": "train_prefix", "device": device, "shared_tokens": shared_tokens,
                      "columns": int(batches[0][0].shape[1]), "models": out,
                      "row_attention_ms": {k: round(v * 1e3, 3) for k, v in row.items()}}))


if __name__ == "__main__":
    main()

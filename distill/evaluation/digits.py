"""Where a planner's answer loss sits: teacher-forced cross-entropy of each trajectory digit.

``python -m distill.evaluation.digits --checkpoint CKPT --data DIR [--split val] [--limit 64]``

For every example of the split, the checkpoint scores the ground-truth answer (teacher forcing, as
in SFT) and each answer token's negative log-likelihood is attributed by what it spells: a digit of
waypoint k's x or y, in the integer part, the tenths or the hundredths, or anything else (the
chain of thought, the meta action, punctuation). Prints the mean nats per (waypoint, coordinate,
digit) and last one JSON line. A digit the model has not learnt at all costs about ln 10 = 2.30
nats (uniform over ten digits); that is how the miniature's teacher was found to copy the integer
part of y but not its tenths with Qwen's one-digit number pieces (BENCHMARKS.md, teacher probe).

Attribution is by characters: a token counts when the digits it decodes to all belong to one
coordinate of the ``Trajectory:`` list and it spells nothing else but that number's decimal point.
Its kind is ``int`` (integer digits only, one or several), ``tenths``, ``hundredths`` (tokenizers
that split digits, as Qwen3's and ``distill.qwen3.tokenizer``'s default do), or ``fraction`` (a token such as
``.07`` that spells both decimals: ``distill.qwen3.tokenizer``'s ``numbers="decimal"``); anything else is
``other``. Columns print for the kinds that occur.
"""
from __future__ import annotations

import argparse
import json
import re

import numpy as np
import torch

from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import load_tokenizer
from distill.training.data import collate, load_examples
from planning_eval.layout import split_file

__all__ = ["digit_losses", "main"]

_NUM = re.compile(r"-?(\d+)\.(\d+)")
KINDS = ("int", "tenths", "hundredths", "fraction")


def _char_classes(answer: str) -> dict[int, tuple[int, int, int]]:
    """{char offset: (waypoint 0-5, coordinate 0 x / 1 y, kind 0 int / 1 tenths / 2 hundredths)}."""
    start = answer.find("Trajectory:")
    if start < 0:
        return {}
    out, k = {}, 0
    for m in _NUM.finditer(answer, start):
        wp, coord = divmod(k, 2)
        if wp >= 6:
            break
        for j in range(m.start(1), m.end(1)):
            out[j] = (wp, coord, 0)
        for j in range(m.start(2), m.end(2)):
            out[j] = (wp, coord, min(1 + j - m.start(2), 2))
        k += 1
    return out


def _token_class(classes: dict, pos: int, piece: str) -> tuple[int, int, int] | None:
    """(waypoint, coordinate, kind) of the token spelling ``piece`` at character ``pos``, or None."""
    digits = [classes.get(pos + i) for i, ch in enumerate(piece) if ch.isdigit()]
    rest = {ch for ch in piece if not ch.isdigit()}
    if not digits or None in digits or len({d[:2] for d in digits}) != 1 or not rest <= {"."}:
        return None
    kinds = {d[2] for d in digits}
    if 0 in kinds and (len(kinds) > 1 or rest):  # integer digits, with nothing else
        return None
    if rest and (piece[0] != "." or piece.count(".") > 1):  # decimals, after their point (if spelt)
        return None
    kind = 3 if kinds == {1, 2} else kinds.pop()
    return digits[0][0], digits[0][1], kind


@torch.no_grad()
def digit_losses(model, tokenizer, examples, *, batch_size: int = 8) -> dict:
    """Sums and counts of answer-token NLL per (waypoint, coordinate, digit kind) and ``other``."""
    total, count = np.zeros((6, 2, len(KINDS))), np.zeros((6, 2, len(KINDS)))
    other = [0.0, 0]
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0
    for i in range(0, len(examples), batch_size):
        batch = examples[i:i + batch_size]
        tokens, attn, comp = collate([list(e.prompt_ids) for e in batch], [list(e.answer_ids) for e in batch], pad)
        logits = model(tokens, attn)[:, :-1].double()
        nll = -torch.log_softmax(logits, -1).gather(-1, tokens[:, 1:, None])[..., 0]  # (B, L-1)
        for b, e in enumerate(batch):
            pieces = [tokenizer.decode([t]) for t in e.answer_ids]
            classes = _char_classes("".join(pieces))
            pos, first = 0, len(e.prompt_ids) - 1  # nll index predicting the first answer token
            for j, piece in enumerate(pieces):
                value = float(nll[b, first + j])
                cls = _token_class(classes, pos, piece)
                if cls is None:
                    other[0] += value
                    other[1] += 1
                else:
                    total[cls] += value
                    count[cls] += 1
                pos += len(piece)
    return {"total": total, "count": count, "other": other}


def _mean(total, count):
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m distill.evaluation.digits", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--limit", type=int, default=64, help="first N examples of the split (default 64)")
    args = p.parse_args(argv)

    model = CausalLM.from_pretrained(args.checkpoint).eval()
    tok = load_tokenizer(args.checkpoint)
    examples = load_examples(split_file(args.data, args.split), tok, max_prompt_tokens=1 << 20,
                             max_answer_tokens=1 << 20, max_examples=args.limit)
    r = digit_losses(model, tok, examples)
    mean = _mean(r["total"], r["count"])
    kinds = [k for k in range(len(KINDS)) if r["count"][:, :, k].sum() > 0]
    uniform = f"uniform over 10 digits: {np.log(10):.2f}" + (f", over 100 fractions: {np.log(100):.2f}"
                                                             if 3 in kinds else "")
    print(f"teacher-forced nats per answer digit, {args.checkpoint}, {len(examples)} {args.split} examples "
          f"({uniform})")
    print("| waypoint | " + " | ".join(f"{c} {KINDS[k]}" for c in "xy" for k in kinds) + " |")
    print("|---|" + "---|" * (2 * len(kinds)))
    for wp in range(6):
        print(f"| {wp + 1} | " + " | ".join(f"{mean[wp, c, k]:.2f}" for c in range(2) for k in kinds) + " |")
    other = r["other"][0] / max(r["other"][1], 1)
    print(f"other answer tokens: {other:.3f} nats ({r['other'][1]} tokens)")
    result = {"checkpoint": args.checkpoint, "split": args.split, "n_examples": len(examples),
              "nats": {f"{c}_{k}": [None if np.isnan(v) else round(float(v), 4) for v in mean[:, ci, ki]]
                       for ci, c in enumerate("xy") for ki, k in enumerate(KINDS) if ki in kinds},
              "other": round(other, 4)}
    print(json.dumps({"digits": result}))
    return result


if __name__ == "__main__":
    main()

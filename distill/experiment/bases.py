"""The miniature's base models: ``tiny-teacher`` and ``tiny-student`` pretrained on the generic numeracy
corpus (``distill.experiment.numeracy``), as the paper's models are pretrained before they see a frame.

Contract: ``pretrain(preset, tokenizer, steps=..., ...)`` trains one base from its seeded random
initialisation with the causal LM loss on every token of packed corpus text (exercises joined by the
tokenizer's end-of-text token, ``seq_len`` tokens per row); ``make_bases(recipe, out, log)`` writes
``out/bases/{teacher,student,tokenizer}`` (model directories, and the tokenizer they were trained
with) and ``bases.json`` (the recipe fields, the digests, the losses, the seconds, each base's
``numeracy_score``: the share of fresh exercises per family it completes exactly).
Where the recipe names committed bases (``Recipe.base_dir``) whose record agrees with it, the run
takes their tokenizer (``make_tokenizer``: a base's tokenizer exists before the task) and copies
them instead of training; a committed file that does not match its digest is refused.
``python -m distill.experiment.bases --recipe mini --out DIR`` trains them from nothing (the data and
tokenizer stages included) and prints the record.
Why a corpus and what it holds: docs/mini/README.md, "Base models".
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import random
import shutil
import time
from pathlib import Path

import torch
import torch.nn.functional as F

import rollout
from distill.experiment import numeracy, steps
from distill.experiment.recipes import RECIPES, STAGE_FIELDS, Recipe
from distill.qwen3.config import read_json_object
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import load_tokenizer, model_vocab_size, pad_token_id
from distill.training.checkpoint import save_checkpoint
from distill.training.presets import model_preset

__all__ = ["BASE_FIELDS", "pretrain", "packed_rows", "numeracy_score", "committed", "make_tokenizer", "make_bases",
           "digest", "main"]

BASE_FIELDS = STAGE_FIELDS["bases"]  # the recipe fields a base depends on, beside the tokenizer's bytes
_ROLES = {"teacher": ("teacher_model", 1), "student": ("student_model", 2)}  # role -> (recipe field, init seed)


def digest(path: str | os.PathLike) -> str:
    """sha256 of one file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def packed_rows(tokenizer, seed: int, seq_len: int):
    """Endless rows of ``seq_len + 1`` token ids: corpus exercises, each followed by the end-of-text
    token, cut into consecutive windows (an exercise may span two rows, as in LM pretraining)."""
    eot = tokenizer.convert_tokens_to_ids("<|endoftext|>")
    rng, buf = random.Random(seed), []
    while True:
        docs = [numeracy.document(rng) for _ in range(256)]
        for ids in tokenizer(docs, add_special_tokens=False)["input_ids"]:
            buf.extend(ids)
            buf.append(eot)
        while len(buf) >= seq_len + 1:
            yield buf[:seq_len + 1]
            buf = buf[seq_len + 1:]


def _lr_at(step: int, steps: int, lr: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay to a tenth of ``lr``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    frac = (step - warmup) / max(1, steps - warmup)
    return lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * frac)))


def pretrain(preset: str, tokenizer, *, steps: int, batch_size: int, seq_len: int, lr: float, init_seed: int,
             corpus_seed: int, log=print) -> tuple[CausalLM, list[float]]:
    """One base model and its per-step losses (mean nats per token)."""
    model = CausalLM(model_preset(preset, model_vocab_size(tokenizer)), seed=init_seed)
    model.train()
    optim = torch.optim.AdamW(model.parameters(), lr=lr, betas=(0.9, 0.95), weight_decay=0.01)
    rows, losses, warmup = packed_rows(tokenizer, corpus_seed, seq_len), [], max(1, min(100, steps // 10))
    for step in range(steps):
        batch = torch.tensor([next(rows) for _ in range(batch_size)], dtype=torch.long)  # (B, L + 1)
        for group in optim.param_groups:
            group["lr"] = _lr_at(step, steps, lr, warmup)
        logits = model(batch[:, :-1])  # (B, L, V)
        loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), batch[:, 1:].reshape(-1))
        if not torch.isfinite(loss):
            raise RuntimeError(f"pretraining {preset}: non-finite loss at step {step + 1}")
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optim.step()
        losses.append(float(loss.detach()))
        if (step + 1) % 100 == 0 or step + 1 == steps:
            log(f"  base {preset}: step {step + 1}/{steps}, loss {sum(losses[-100:]) / len(losses[-100:]):.4f}")
    model.eval()
    return model, losses


@torch.no_grad()
def numeracy_score(model, tokenizer, *, per_family: int = 50, seed: int = 10**6) -> dict[str, float]:
    """The share of fresh exercises (``seed``: a stream the pretraining never drew) of each family of
    ``numeracy.SCORED`` whose answer the model's greedy continuation of the question begins with."""
    rng, pad, eot = random.Random(seed), pad_token_id(tokenizer), tokenizer.convert_tokens_to_ids("<|endoftext|>")
    was_training = model.training
    model.eval()
    out = {}
    for name in numeracy.SCORED:
        pairs = [numeracy.split_exercise(numeracy.FAMILIES[name](rng)) for _ in range(per_family)]
        prompts = tokenizer([q for q, _ in pairs], add_special_tokens=False)["input_ids"]
        room = max(len(ids) for ids in tokenizer([a for _, a in pairs], add_special_tokens=False)["input_ids"]) + 2
        ro = rollout.generate(model, prompts, max_new_tokens=room, temperature=0.0, eos_token_ids=(eot,),
                              pad_token_id=pad)
        said = [tokenizer.decode(ro.tokens[b][ro.completion_mask[b]].tolist()) for b in range(len(pairs))]
        out[name] = sum(s.startswith(a) for s, (_, a) in zip(said, pairs)) / len(pairs)
    model.train(was_training)
    return out


def _fields(recipe: Recipe) -> dict:
    return {f: getattr(recipe, f) for f in BASE_FIELDS}


def committed(recipe: Recipe) -> Path | None:
    """The committed bases of ``recipe.base_dir`` (relative: to the repository's root) when their
    record's fields agree with the recipe, else None; files that do not match their digests are refused."""
    if not recipe.base_dir or not recipe.base_steps:
        return None
    src = Path(recipe.base_dir)
    if not src.is_absolute():
        src = Path(__file__).resolve().parents[2] / src
    if not (src / "bases.json").is_file():
        return None
    rec = read_json_object(src / "bases.json")
    if rec.get("fields") != _fields(recipe):
        return None
    try:
        files = {"tokenizer/tokenizer.json": rec["tokenizer_sha256"],
                 **{f"{role}/model.safetensors": rec["models"][role]["sha256"] for role in _ROLES}}
    except (KeyError, TypeError) as e:
        raise ValueError(f"{src}/bases.json has no digest {e} (a record of distill.experiment.bases holds "
                         "tokenizer_sha256 and models.<role>.sha256)") from None
    for name, sha in files.items():
        if not (src / name).is_file() or digest(src / name) != sha:
            raise ValueError(f"{src / name} does not match its digest in {src}/bases.json")
    return src


def _copy_dir(src: Path, dest: Path) -> None:
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    shutil.rmtree(dest, ignore_errors=True)
    os.replace(tmp, dest)


def make_tokenizer(recipe: Recipe, out: Path, log=print) -> dict:
    """``out/tokenizer``: the committed bases' own tokenizer where they agree with the recipe (a base
    model's tokenizer exists before the task), else one trained here (``steps.make_tokenizer``)."""
    src = committed(recipe)
    if src is None:
        return steps.make_tokenizer(recipe, out)
    _copy_dir(src / "tokenizer", out / "tokenizer")
    log(f"  tokenizer: the committed bases' ({src})")
    return {**steps.tokenizer_record(recipe, load_tokenizer(out / "tokenizer")), "from": recipe.base_dir}


def make_bases(recipe: Recipe, out: Path, log=print) -> dict:
    """``out/bases``: the two base models and their tokenizer, copied from ``recipe.base_dir`` where
    its record agrees with the recipe and the run's tokenizer, else trained."""
    dest, tok_dir = out / "bases", out / "tokenizer"
    src, tok_sha = committed(recipe), digest(tok_dir / "tokenizer.json")
    if src is not None:
        rec = read_json_object(src / "bases.json")
        if rec["tokenizer_sha256"] == tok_sha:
            _copy_dir(src, dest)
            log(f"  bases: the committed ones of {src} (trained in {rec['seconds']:.0f} s)")
            return {"dir": "bases", "reused": recipe.base_dir, **rec}
    if recipe.base_dir:
        log(f"  bases: {recipe.base_dir} does not agree with this run (budget or tokenizer); training them")
    tok, t0 = load_tokenizer(tok_dir), time.perf_counter()
    rec = {"fields": _fields(recipe), "tokenizer_sha256": tok_sha}
    rec["models"] = {}
    for role, (field, init_seed) in _ROLES.items():
        t = time.perf_counter()
        model, losses = pretrain(getattr(recipe, field), tok, steps=recipe.base_steps,
                                 batch_size=recipe.base_batch_size, seq_len=recipe.base_seq_len, lr=recipe.base_lr,
                                 init_seed=init_seed, corpus_seed=recipe.base_corpus_seed + init_seed, log=log)
        save_checkpoint(dest / role, model_state=model.state_dict(), model_config=model.config, tokenizer=tok,
                        run_config=None)
        tail = losses[-min(100, len(losses)):]
        rec["models"][role] = {"preset": getattr(recipe, field), "sha256": digest(dest / role / "model.safetensors"),
                               "final_loss": sum(tail) / len(tail), "first_loss": losses[0],
                               "seconds": time.perf_counter() - t, "numeracy": numeracy_score(model, tok)}
    _copy_dir(tok_dir, dest / "tokenizer")
    rec["seconds"] = time.perf_counter() - t0
    rec["torch_threads"] = torch.get_num_threads()
    tmp = dest / "bases.json.tmp"
    with open(tmp, "w") as f:
        json.dump(rec, f, indent=1)
    os.replace(tmp, dest / "bases.json")
    return {"dir": "bases", "reused": None, **rec}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description="Train the miniature's base models on the numeracy corpus.")
    ap.add_argument("--recipe", default="mini", choices=sorted(RECIPES))
    ap.add_argument("--out", required=True, help="a folder for data/, tokenizer/ and bases/")
    args = ap.parse_args(argv)
    recipe, out = RECIPES[args.recipe], Path(args.out)
    recipe = dataclasses.replace(recipe, base_dir=None)  # train, never copy
    out.mkdir(parents=True, exist_ok=True)
    steps.make_data(recipe, out)
    steps.make_tokenizer(recipe, out)
    rec = make_bases(recipe, out)
    print(json.dumps(rec))
    return rec


if __name__ == "__main__":
    main()

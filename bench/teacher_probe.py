"""How well a miniature teacher plans: one teacher SFT run like the mini recipe's, scored on val.

    OMP_NUM_THREADS=2 python bench/teacher_probe.py --out DIR [--data DIR] [--numbers digits|decimal]
        [--epochs 6] [--lr 3e-3] [--model '{"num_hidden_layers": 6}'] [--train '{"weight_decay": 0.1}']
        [--batch-size 8] [--num-train 2000] [--eval-epochs 3,6] [--seed 1] [--init BASE_DIR]
        [--preset tiny-student] [--tokenizer DIR]

The miniature is a real experiment only if its teacher beats the constant-velocity baseline.
This runs the mini recipe's teacher stage by itself, with what is being varied as options: the
synthetic data of the mini recipe (written to ``DIR/data`` unless ``--data`` names an existing one),
a BPE trained on it with the chosen number split (``distill.qwen3.tokenizer``), the ``tiny-teacher``
preset with ``--model`` overrides, SFT with the mini recipe's training config
(``distill.experiment.steps.train_config``: batch 8, length-grouped), then greedy evaluation of the chosen
epochs' checkpoints on val (``distill.evaluation.evaluate``) next to constant velocity on the same frames.
``--init`` starts from a model directory instead (a base model of ``distill.experiment.bases`` with its
tokenizer; ``--numbers``, ``--vocab``, ``--model`` and ``--seed`` then do not apply); ``--preset`` probes
another model preset from its random initialisation (e.g. ``tiny-student``); ``--tokenizer`` uses a
tokenizer directory (e.g. the bases', ``docs/mini/bases/tokenizer``) instead of training one.
Prints a table and last one JSON line. Not a test: a learning experiment that takes minutes.
"""
import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import _common  # also puts the repository root on sys.path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--data", default=None, help="existing data directory (default: write the mini recipe's)")
    p.add_argument("--numbers", default="digits", choices=("digits", "decimal"))
    p.add_argument("--vocab", type=int, default=None, help="BPE size (default: the mini recipe's)")
    p.add_argument("--epochs", type=int, default=None, help="default: the mini recipe's teacher_epochs")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--num-train", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None, help="sequences per step (default: the mini recipe's)")
    p.add_argument("--model", default="{}", help="JSON overrides of the tiny-teacher shape")
    p.add_argument("--train", default="{}", help='JSON overrides of the train config, e.g. {"weight_decay": 0.1}')
    p.add_argument("--eval-epochs", default=None, help="comma-separated epochs to score (default: all)")
    p.add_argument("--seed", type=int, default=1, help="model initialisation seed")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--init", default=None, help="start from this model directory (with its tokenizer)")
    p.add_argument("--preset", default=None, help="model preset (default: the mini recipe's teacher)")
    p.add_argument("--tokenizer", default=None, help="a tokenizer directory instead of one trained on the data")

    args = p.parse_args(argv)

    import torch

    from distill.evaluation.evaluate import evaluate_checkpoint
    from distill.experiment.recipes import RECIPES
    from distill.experiment.steps import baseline_metrics, checkpoints, train_config
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer, model_vocab_size, save_tokenizer
    from distill.training.presets import model_preset
    from distill.training.trainer import train
    from planning_eval import synthetic
    from planning_eval.layout import split_file

    torch.set_num_threads(args.threads)
    recipe = RECIPES["mini"]
    if args.num_train:
        recipe = dataclasses.replace(recipe, num_train=args.num_train)
    if args.batch_size:
        recipe = dataclasses.replace(recipe, batch_size=args.batch_size, micro_batch_size=args.batch_size)
    out = os.path.abspath(args.out)
    data = args.data or os.path.join(out, "data")
    if args.data is None and not split_file(data, "val").is_file():
        synthetic.write_dataset(data, recipe.num_train, recipe.num_val, recipe.data_seed, num_test=recipe.num_test,
                                max_objects=recipe.max_objects)
    if args.init:
        init, model = os.path.abspath(args.init), CausalLM.from_pretrained(args.init)
        tok = load_tokenizer(init)
    else:
        tok = (load_tokenizer(args.tokenizer) if args.tokenizer else
               _common.tokenizer_for(data, args.vocab or recipe.tokenizer_vocab, numbers=args.numbers))
        shape = model_preset(args.preset or recipe.teacher_model, model_vocab_size(tok))
        shape = dataclasses.replace(shape, **json.loads(args.model))
        model = CausalLM(shape, seed=args.seed)
        init = os.path.join(out, "init")
        model.save_pretrained(init)
        save_tokenizer(tok, init)
    epochs = args.epochs or recipe.teacher_epochs
    cfg = train_config(recipe, "sft", data=data, out=os.path.join(out, "teacher"), student=init, teacher=None,
                       epochs=epochs, lr=args.lr or recipe.teacher_lr, max_steps=None, max_examples=None,
                       group_by_length=recipe.teacher_group_by_length)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **json.loads(args.train)))
    t0 = time.perf_counter()
    if (Path(cfg.out) / f"epoch_{epochs}").is_dir():  # trained before: score it again, with its logged time
        with open(Path(cfg.out) / "metrics.jsonl") as f:
            history = [json.loads(line) for line in f]
        t_train = sum(r["t_step"] for r in history)
    else:
        history = train(cfg)
        t_train = time.perf_counter() - t0

    wanted = None if args.eval_epochs is None else {int(e) for e in args.eval_epochs.split(",")}
    rows = []
    for ckpt in checkpoints(Path(cfg.out)):
        kind, n = ckpt.name.split("_", 1)
        if kind != "epoch" or (wanted is not None and int(n) not in wanted):
            continue
        m = evaluate_checkpoint(ckpt, data, "val", os.path.join(out, "eval", ckpt.name),
                                max_new_tokens=recipe.max_new_tokens, batch_size=recipe.eval_batch_size)
        rows.append({"name": ckpt.name, "stp3": m["stp3"]["l2"]["avg"], "uniad": m["uniad"]["l2"]["avg"],
                     "l2_per_step": m["l2_per_step"], "format_error_rate": m["format_error_rate"]})
    cv = baseline_metrics(data, "val", "constant_velocity")
    rows.append({"name": "constant_velocity", "stp3": cv["stp3"]["l2"]["avg"], "uniad": cv["uniad"]["l2"]["avg"],
                 "l2_per_step": cv["l2_per_step"], "format_error_rate": 0.0})

    device = f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"
    print(f"\nteacher probe: {model.num_parameters():,} parameters, numbers={args.numbers}, {len(tok)} tokens, "
          f"{len(history)} steps in {t_train:.0f} s on {device}; val ({cv['n_frames']} frames)")
    print("| checkpoint | ST-P3 avg L2 | UniAD avg L2 | L2 0.5 ... 3 s | format errors |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['name']} | {r['stp3']:.3f} | {r['uniad']:.3f} | "
              f"{' '.join(f'{x:.2f}' for x in r['l2_per_step'])} | {100 * r['format_error_rate']:.1f}% |")
    print(json.dumps({"bench": "teacher_probe", "device": device, "numbers": args.numbers, "init": args.init,
                      "batch_size": recipe.batch_size,
                      "lr": cfg.train.lr,
                      "model": json.loads(args.model), "train": json.loads(args.train),
                      "params": model.num_parameters(), "steps": len(history), "t_train": round(t_train, 1),
                      "rows": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()
                                if k != "l2_per_step"} for r in rows]}))


if __name__ == "__main__":
    main()

"""Teacher SFT steps with and without length-grouped batches (``data.group_by_length``).

    OMP_NUM_THREADS=2 python bench/sft_grouping.py [--steps 12] [--num-train 512] [--max-objects 12]

Builds mini-recipe-like synthetic data (planning_eval.synthetic, ``--max-objects`` per scene), a
tokenizer trained on it and a random tiny-teacher, then times ``--steps`` SFT steps of batch 8
(one micro-batch, the mini recipe's layout) twice from the same start: plain shuffled batches, then
length-grouped ones (distill/training/batcher.py rule 7): the same work (valid tokens) in fewer padded columns.
The first step of each run warms up and is not counted. Prints the mean seconds per step, the padded
tokens per step and the ratio, and last one JSON line.
"""
import argparse
import dataclasses
import json
import os
import platform
import statistics
import tempfile

import _common  # also puts the repository root on sys.path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--num-train", type=int, default=512)
    p.add_argument("--max-objects", type=int, default=12)
    args = p.parse_args(argv)

    import torch

    from distill.training.presets import tiny
    from distill.training.trainer import train

    work = tempfile.mkdtemp(prefix="bench_sft_grouping_")
    data = os.path.join(work, "data")
    tok = _common.synthetic_data_and_tokenizer(data, args.num_train, 4, max_objects=args.max_objects)
    cfg = tiny("sft")
    _common.save_tiny_teacher(os.path.join(work, "init"), tok, cfg)
    rows = {}
    for grouped in (False, True):
        run = dataclasses.replace(
            cfg, out=os.path.join(work, f"run_{int(grouped)}"),
            model=dataclasses.replace(cfg.model, student=os.path.join(work, "init"), device="cpu"),
            data=dataclasses.replace(cfg.data, path=data, group_by_length=grouped),
            train=dataclasses.replace(cfg.train, max_steps=args.steps + 1, batch_size=8, micro_batch_size=8),
            checkpoint=dataclasses.replace(cfg.checkpoint, each_epoch=False, save_state=False),
            log=dataclasses.replace(cfg.log, tqdm=False))
        history = train(run)[1:]
        rows[grouped] = {"t_step": statistics.mean(r["t_step"] for r in history),
                         "tokens": statistics.mean(r["tokens"] for r in history)}
    device = f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"
    print(f"\nteacher SFT step, tiny-teacher, batch 8, mean of {args.steps} steps on {device}")
    print("| batches | s/step | valid tokens/step |\n|---|---|---|")
    for grouped, name in ((False, "shuffled"), (True, "length-grouped")):
        print(f"| {name} | {rows[grouped]['t_step']:.3f} | {rows[grouped]['tokens']:.0f} |")
    speedup = rows[False]["t_step"] / rows[True]["t_step"]
    print(f"speed-up {speedup:.2f}x")
    print(json.dumps({"bench": "sft_grouping", "device": device, "steps": args.steps,
                      "t_step_shuffled": round(rows[False]["t_step"], 4),
                      "t_step_grouped": round(rows[True]["t_step"], 4),
                      "tokens_shuffled": round(rows[False]["tokens"]), "tokens_grouped": round(rows[True]["tokens"]),
                      "speedup": round(speedup, 3)}))


if __name__ == "__main__":
    main()

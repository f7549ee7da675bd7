"""FSDP2 training across ranks (docs/benchmarks.md D1, D2), gloo on CPU.

D1: ``torchrun --nproc_per_node 2`` vs one process on the same global batch (4 sequences, micro-batch
1: accumulation 4 in one process, 2 per rank), 3 steps: parameters equal within 1e-6 for sft, gkd
(the coins are a function of (seed, step, group), so both runs flip the same ones) and rl, and for
gkd and rl under ``train.loss_norm=sequence``.
The teacher replicated (default) and FSDP-sharded (``model.teacher_fsdp``) give the same result.
D2: the all-gathers of one rollout = one per FSDP unit, independent of the number of new tokens.
The 2-rank checkpoints hold one DCP shard and one RNG file per rank; resuming them on another world
size is tests/test_checkpoint_dcp.py.
This file is also the worker script that torchrun runs (``--worker OUT DATA TEACHER``).
"""
import dataclasses
import json
import os
import subprocess
import sys

import pytest

from distill_helpers import tiny_cfg

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHODS = ("sft", "gkd", "rl")
SEQUENCE_METHODS = ("gkd", "rl")  # train.loss_norm=sequence, the paper's per-sequence average


# AdamW's first update is lr * g / (|g| + eps): at g ~ 0 its slope is lr / eps. With eps = 1e-8 the
# last-bit differences of summing the same gradients in another order (~1e-10, e.g. 4 local micro-
# batches vs 2 per rank plus a reduce-scatter) become ~1e-6 in the parameters, whatever the code
# does. eps = 1e-6 keeps that rounding at ~1e-7, while a real distribution bug (a sum where a mean
# belongs, a missed micro-batch, a wrong token count) moves parameters by O(lr) = 5e-4.
D1_EPS = 1e-6


def d1_cfg(method, data, out, teacher, **train):
    return tiny_cfg(method, data, out, model="tiny-student", teacher=None if method == "sft" else teacher, steps=3,
                    micro_batch_size=1, lr=5e-4, eps=D1_EPS, **train)


def count_rollout_all_gathers(max_new_tokens: int) -> tuple[int, int]:
    """(all-gathers during one gather + rollout, FSDP units) for a sharded tiny student."""
    import torch
    import torch.distributed as dist

    import rollout
    from distill.qwen3.model import CausalLM
    from distill.training import distributed as dd
    from distill.training.presets import model_preset

    model = dd.shard_model(CausalLM(model_preset("tiny-student", 256), seed=0))
    copy = CausalLM(model.config)
    calls = [0]
    names = [n for n in ("all_gather_single", "all_gather_into_tensor", "all_gather") if hasattr(dist, n)]
    originals = {n: getattr(dist, n) for n in names}

    def counting(fn):
        def wrapper(*args, **kwargs):
            calls[0] += 1
            return fn(*args, **kwargs)
        return wrapper

    for n in names:
        setattr(dist, n, counting(originals[n]))
    try:
        dd.gather_for_inference(model, copy)
        with torch.inference_mode():
            rollout.generate(copy, [[1, 2, 3], [4, 5]], max_new_tokens=max_new_tokens, temperature=0.9, seed=0)
    finally:
        for n in names:
            setattr(dist, n, originals[n])
    return calls[0], len(dd.fsdp_units(model))


def worker(out, data, teacher):
    import torch.distributed as dist

    from distill.training import distributed as dd
    from distill.training.trainer import train

    for method in METHODS:
        train(d1_cfg(method, data, os.path.join(out, method), teacher))
    for method in SEQUENCE_METHODS:
        train(d1_cfg(method, data, os.path.join(out, f"{method}_sequence"), teacher, loss_norm="sequence"))
    cfg = d1_cfg("gkd", data, os.path.join(out, "gkd_sharded_teacher"), teacher)
    train(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, teacher_fsdp=True)))
    counts = {n: count_rollout_all_gathers(n) for n in (4, 16)}
    if dist.get_rank() == 0:
        with open(os.path.join(out, "d2.json"), "w") as f:
            json.dump(counts, f)
    dd.teardown()  # FSDP modules freed before their process group


@pytest.mark.slow
def test_two_ranks_equal_one_process_and_one_gather_per_unit(tmp_path, fixture_data_dir, sft_teacher_dir):
    from safetensors.torch import load_file

    from distill.training.trainer import train

    data, teacher = fixture_data_dir, sft_teacher_dir
    out2 = str(tmp_path / "two_ranks")
    os.makedirs(out2)
    # the checkout first on the path: the worker script runs from tests/, and an installed copy may be elsewhere
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    proc = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                             os.path.abspath(__file__), "--worker", out2, data, teacher], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    single = {}
    for method in METHODS:  # the one-process runs, while the ranks work
        out1 = str(tmp_path / f"one_process_{method}")
        single[method] = (train(d1_cfg(method, data, out1, teacher)), out1)
    for method in SEQUENCE_METHODS:
        out1 = str(tmp_path / f"one_process_{method}_sequence")
        single[f"{method}_sequence"] = (train(d1_cfg(method, data, out1, teacher, loss_norm="sequence")), out1)
    log, _ = proc.communicate(timeout=400)
    assert proc.returncode == 0, log[-4000:]
    runs = [(m, m) for m in METHODS] + [(f"{m}_sequence", f"{m}_sequence") for m in SEQUENCE_METHODS]
    for method, run2 in runs + [("gkd", "gkd_sharded_teacher")]:
        hist, out1 = single[method]
        a = load_file(os.path.join(out1, "step_3", "model.safetensors"))
        b = load_file(os.path.join(out2, run2, "step_3", "model.safetensors"))
        diff = max((a[k] - b[k]).abs().max().item() for k in a)
        print(f"D1 {run2}: max |param diff| = {diff:.2e}")
        assert diff < 1e-6, (method, diff)
        with open(os.path.join(out2, run2, "metrics.jsonl")) as f:
            hist2 = [json.loads(line) for line in f]
        assert [round(r["loss"], 5) for r in hist] == [round(r["loss"], 5) for r in hist2]
        assert [r["on_policy"] for r in hist] == [r["on_policy"] for r in hist2]
        # the resume state of the 2-rank run: each rank's DCP shard and RNG file (distill.training.checkpoint)
        ckpt = os.path.join(out2, run2, "step_3")
        with open(os.path.join(ckpt, "checkpoint.json")) as f:
            assert json.load(f)["world_size"] == 2
        assert {"rng_0.pt", "rng_1.pt", "scheduler.pt", "dcp"} <= set(os.listdir(os.path.join(ckpt, "resume")))
        assert {".metadata", "__0_0.distcp", "__1_0.distcp"} <= set(os.listdir(os.path.join(ckpt, "resume", "dcp")))
    with open(os.path.join(out2, "d2.json")) as f:
        d2 = json.load(f)
    (short, units), (long, _) = d2["4"], d2["16"]
    assert units == 4 and short == units and long == units  # 3 decoder blocks + the root


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--worker":
        worker(*sys.argv[2:])
    else:
        raise SystemExit(__doc__)

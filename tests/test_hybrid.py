"""Hybrid sharding (``dist.replicate``, a 2-D (replicate, shard) mesh) and a two-node launch, gloo on CPU.

1. 4 ranks as 2 x 2 (replicate 2, shard 2) vs one process, GKD on the same global batch (4 sequences,
   micro-batch 1), 3 steps: parameters within test_distributed.py's 1e-6, the same rounded losses,
   the same gradient norm (the clipping norm sums one shard group, not the replicas); the teacher
   FSDP-sharded over the same mesh gives the same. The 2 x 2 resume state of step 1 resumes at
   1 x 4 and in one process: step 2's loss is bit-identical to the uninterrupted 2 x 2 run's (the
   same weights and rollouts); step 3 follows an update whose gradients were summed in another
   order, so it and the step-3 parameters agree within the same tolerances.
2. Two ``torchrun --nnodes 2 --node-rank {0,1} --nproc-per-node 1`` agents on this machine, c10d
   rendezvous on 127.0.0.1, train a tiny GKD run through train.py to one process's result.
This file is also the worker script of the 4-rank launch (``--worker OUT DATA TEACHER``).
"""
import dataclasses
import json
import os
import socket
import subprocess
import sys

import pytest

from distill_helpers import tiny_cfg

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EPS = 1e-6  # as tests/test_distributed.py (D1_EPS): keeps reordered-sum rounding at ~1e-7 in the parameters
STEPS = 3
# the one-process config of _cfg, as train.py flags (the two-node run)
CLI_OVERRIDES = [f"--train.max_steps={STEPS}", "--train.micro_batch_size=1", "--train.lr=0.0005",
                 f"--train.eps={EPS}", "--sampling.max_new_tokens=12", "--log.tqdm=false", "--model.device=cpu",
                 "--checkpoint.every_steps=1"]


def _cfg(data, out, teacher, *, replicate=1, teacher_fsdp=False):
    """tiny-student GKD, 3 steps, a checkpoint every step; the layout fields set as given."""
    cfg = tiny_cfg("gkd", data, out, model="tiny-student", teacher=teacher, steps=STEPS, micro_batch_size=1,
                   lr=5e-4, eps=EPS)
    return dataclasses.replace(cfg, checkpoint=dataclasses.replace(cfg.checkpoint, every_steps=1),
                               dist=dataclasses.replace(cfg.dist, replicate=replicate),
                               model=dataclasses.replace(cfg.model, teacher_fsdp=teacher_fsdp))


def _env():
    # the checkout first on the path: a worker script runs from tests/, and an installed copy may be elsewhere
    return {**os.environ, "OMP_NUM_THREADS": "1",
            "PYTHONPATH": os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p])}


def _metrics(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def _max_diff(a_dir, b_dir):
    from safetensors.torch import load_file

    a, b = (load_file(os.path.join(p, "model.safetensors")) for p in (a_dir, b_dir))
    assert a.keys() == b.keys()
    return max((a[k].float() - b[k].float()).abs().max().item() for k in a)


@pytest.fixture(scope="module")
def one_process(tmp_path_factory, fixture_data_dir, sft_teacher_dir):
    """The one-process reference run: (its run directory, its history)."""
    from distill.training.trainer import train

    out = str(tmp_path_factory.mktemp("hybrid_one") / "run")
    return out, train(_cfg(fixture_data_dir, out, sft_teacher_dir))


def test_a_replicate_degree_that_does_not_divide_the_world_is_refused(monkeypatch):
    import torch.distributed as dist

    from distill.training import distributed as dd

    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setattr(dist, "is_initialized", lambda: False)
    monkeypatch.setattr(dist, "init_process_group", lambda *a, **k: pytest.fail("refused after the process group"))
    with pytest.raises(ValueError, match=r"dist.replicate=3 does not divide the world size 4.*one of \[1, 2, 4\]"):
        dd.setup("cpu", replicate=3)
    monkeypatch.setenv("WORLD_SIZE", "1")
    with pytest.raises(ValueError, match=r"dist.replicate=2 does not divide the world size 1"):
        dd.setup("cpu", replicate=2)


def test_the_dry_run_plans_nodes_and_the_shard_group(capsys):
    """--nnodes 4 --nproc-per-node 8 --dist.replicate=4: the sharded states divide by the 8 ranks of a
    node (as on one flat 8-GPU node), not by 32; flat over 4 nodes they divide by 32 and the plan
    says that the all-gathers leave the node; bad layouts are refused by train.py."""
    import train as train_script
    from distill.training.dryrun import launch_layout

    base = ["--method", "gkd", "--config", "paper", "--model", "qwen3-1.7b", "--teacher", "qwen3-8b", "--dry-run",
            "--model.teacher_fsdp=true"]
    node = train_script.main(base)  # one flat node of 8
    capsys.readouterr()
    hybrid = train_script.main(base + ["--nnodes", "4", "--nproc-per-node", "8", "--dist.replicate=4",
                                       "--train.batch_size=32"])
    printed = capsys.readouterr().out
    assert (hybrid["world_size"], hybrid["replicate"], hybrid["shard_group"]) == (32, 4, 8)
    assert "4 node(s) x 8 = 32 GPU(s)" in printed and "each shard group inside one node" in printed
    assert "(6.29 M per rank)" in printed  # a 50.3 M decoder block over 8 ranks
    for key in ("student_master_adam", "student_grads_fp32", "optimizer_temporaries", "teacher_bf16"):
        assert hybrid["memory_gib"][key] == pytest.approx(node["memory_gib"][key]), key
    flat = train_script.main(base + ["--nnodes", "4", "--train.batch_size=32"])
    assert "a shard group spans 4 nodes" in capsys.readouterr().out and flat["shard_group"] == 32
    assert flat["memory_gib"]["student_master_adam"] == pytest.approx(node["memory_gib"]["student_master_adam"] / 4)
    assert launch_layout(16, 2) == (16, 2) and launch_layout(None, 2, 4) == (8, 2) and launch_layout() == (8, 1)
    for bad, message in ((["--nnodes", "4", "--dist.replicate=3", "--train.batch_size=32"],
                          "dist.replicate=3 does not divide the world size 32"),
                         (["--world-size", "16", "--nnodes", "2", "--nproc-per-node", "4"],
                          "--world-size 16 is not --nnodes 2 x --nproc-per-node 4")):
        with pytest.raises(SystemExit):
            train_script.main(base + bad)
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit, match=r"train.batch_size=8 is not divisible by the world size 32"):
        train_script.main(base + ["--nnodes", "4", "--dist.replicate=4"])  # the paper's batch on 32 GPUs


def worker(out, data, teacher):
    import torch.distributed as dist

    from distill.training import distributed as dd
    from distill.training.trainer import train

    hsdp = os.path.join(out, "hsdp")
    train(_cfg(data, hsdp, teacher, replicate=2))
    train(_cfg(data, os.path.join(out, "hsdp_teacher"), teacher, replicate=2, teacher_fsdp=True))
    train(_cfg(data, os.path.join(out, "flat_resumed"), teacher), resume=os.path.join(hsdp, "step_1"))  # 2 x 2 -> 1 x 4
    d = dd.setup("cpu", replicate=2)
    if d.is_main:
        with open(os.path.join(out, "mesh.json"), "w") as f:
            json.dump({"shape": list(d.mesh.shape), "names": list(d.mesh.mesh_dim_names),
                       "shard_ranks": dist.get_process_group_ranks(d.mesh.get_group("shard"))}, f)
    dd.teardown()  # FSDP modules freed before their process group


@pytest.mark.slow
def test_two_by_two_mesh_equals_one_process_and_resumes_on_other_layouts(tmp_path, fixture_data_dir,
                                                                        sft_teacher_dir, one_process):
    from distill.training.trainer import train

    data, teacher = fixture_data_dir, sft_teacher_dir
    out4 = str(tmp_path / "four_ranks")
    os.makedirs(out4)
    proc = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "4",
                             os.path.abspath(__file__), "--worker", out4, data, teacher], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log, _ = proc.communicate(timeout=500)
    assert proc.returncode == 0, log[-4000:]
    one, reference = one_process
    hsdp = os.path.join(out4, "hsdp")
    with open(os.path.join(out4, "mesh.json")) as f:
        assert json.load(f) == {"shape": [2, 2], "names": ["replicate", "shard"], "shard_ranks": [0, 1]}
    with open(os.path.join(hsdp, "step_1", "checkpoint.json")) as f:
        assert json.load(f)["world_size"] == 4
    for run in ("hsdp", "hsdp_teacher"):
        hist = _metrics(os.path.join(out4, run))
        diff = _max_diff(os.path.join(one, f"step_{STEPS}"), os.path.join(out4, run, f"step_{STEPS}"))
        print(f"{run} vs one process: max |param diff| = {diff:.2e}, max |loss diff| = "
              f"{max(abs(a['loss'] - b['loss']) for a, b in zip(reference, hist)):.2e}")
        assert diff < 1e-6, (run, diff)
        assert [round(r["loss"], 5) for r in reference] == [round(r["loss"], 5) for r in hist], run
        assert [r["on_policy"] for r in reference] == [r["on_policy"] for r in hist], run
        for a, b in zip(reference, hist):  # a norm over the replicas too would be sqrt(2) times larger
            assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-5), run
    uninterrupted = _metrics(hsdp)
    to_one = str(tmp_path / "to_one")
    resumed = {"flat_resumed": (os.path.join(out4, "flat_resumed"), _metrics(os.path.join(out4, "flat_resumed"))),
               "to_one": (to_one, train(_cfg(data, to_one, teacher), resume=os.path.join(hsdp, "step_1")))}
    for name, (path, hist) in resumed.items():
        tail = hist[-2:]
        assert [r["step"] for r in tail] == [2, 3], name
        assert tail[0]["loss"] == uninterrupted[1]["loss"], name  # bit-identical: the weights and rollouts of step 1
        diff = _max_diff(os.path.join(hsdp, f"step_{STEPS}"), os.path.join(path, f"step_{STEPS}"))
        print(f"{name} (resumed from 2 x 2 step 1): step 3 |loss diff| = "
              f"{abs(tail[1]['loss'] - uninterrupted[2]['loss']):.2e}, max |param diff| = {diff:.2e}")
        assert diff < 1e-6, (name, diff)
        assert round(tail[1]["loss"], 5) == round(uninterrupted[2]["loss"], 5), name


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_nodes_launched_by_hand_equal_one_process(tmp_path, fixture_data_dir, sft_teacher_dir, one_process):
    """Two torchrun agents (one rank each) meet at a c10d rendezvous on 127.0.0.1 (the agent that binds
    the port first serves the store, the other joins it) and train through train.py."""
    out = str(tmp_path / "two_nodes")
    port = _free_port()
    args = ["train.py", "--method", "gkd", "--config", "tiny", "--data", fixture_data_dir, "--model", "tiny-student",
            "--teacher", sft_teacher_dir, "--out", out] + CLI_OVERRIDES
    procs = []
    for node in (0, 1):
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--node-rank", str(node),
             "--nproc-per-node", "1", "--rdzv-backend", "c10d", "--rdzv-endpoint", f"127.0.0.1:{port}",
             "--rdzv-id", "two_nodes", "--max-restarts", "0", "--local-addr", "127.0.0.1"] + args,
            cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    logs = [p.communicate(timeout=300)[0] for p in procs]
    for p, log in zip(procs, logs):
        assert p.returncode == 0, log[-4000:]
    one, reference = one_process
    hist = _metrics(out)
    with open(os.path.join(out, f"step_{STEPS}", "checkpoint.json")) as f:
        assert json.load(f)["world_size"] == 2
    diff = _max_diff(os.path.join(one, f"step_{STEPS}"), os.path.join(out, f"step_{STEPS}"))
    print(f"two nodes vs one process: max |param diff| = {diff:.2e}")
    assert diff < 1e-6, diff
    assert [round(r["loss"], 5) for r in reference] == [round(r["loss"], 5) for r in hist]
    assert [r["on_policy"] for r in reference] == [r["on_policy"] for r in hist]


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--worker":
        worker(*sys.argv[2:])
    else:
        raise SystemExit(__doc__)

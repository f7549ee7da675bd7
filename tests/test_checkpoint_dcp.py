"""The checkpoint layout of distill.training.checkpoint: the resume state through torch.distributed.checkpoint
(each rank its own shards and RNG), the HF model directory written once per step in the chosen
dtype, checkpoint.json, the old layout, and a resume on another world size (gloo on CPU).

This file is also the worker script that torchrun runs (``--worker OUT DATA TEACHER ONE_PROCESS_CKPT``).
"""
import dataclasses
import errno
import json
import os
import random
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from distill_helpers import tiny_cfg

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EPS = 1e-6  # as tests/test_distributed.py (D1_EPS): keeps reordered-sum rounding at ~1e-7 in the parameters


def _cfg(data, out, steps=4, every=2, dtype="source", micro_batch_size=None):
    """tiny-student SFT, a checkpoint every ``every`` steps; 16 examples / batch 4 = 4 steps an epoch,
    so step_4 and epoch_1 fall on the same step."""
    extra = {} if micro_batch_size is None else {"micro_batch_size": micro_batch_size, "lr": 5e-4, "eps": EPS}
    cfg = tiny_cfg("sft", data, out, model="tiny-student", steps=steps, **extra)
    return dataclasses.replace(cfg, checkpoint=dataclasses.replace(cfg.checkpoint, every_steps=every, dtype=dtype))


def _max_diff(a_dir, b_dir):
    a, b = (load_file(os.path.join(p, "model.safetensors")) for p in (a_dir, b_dir))
    assert a.keys() == b.keys()
    return max((a[k].float() - b[k].float()).abs().max().item() for k in a)


# ---- RNG ---------------------------------------------------------------------------------------
def test_rng_states_round_trip_through_a_weights_only_file(tmp_path):
    from distill.training.checkpoint import _load_state, rng_state, set_rng_state

    torch.manual_seed(3)
    random.seed(4)
    np.random.seed(5)
    torch.save(rng_state(), tmp_path / "rng.pt")
    expected = (torch.rand(4), random.random(), np.random.rand())
    torch.manual_seed(0)
    random.seed(0)
    np.random.seed(0)
    set_rng_state(_load_state(str(tmp_path / "rng.pt")))
    got = (torch.rand(4), random.random(), np.random.rand())
    assert torch.equal(got[0], expected[0]) and got[1:] == expected[1:]


def test_cuda_rng_is_restored_only_for_the_devices_present(monkeypatch):
    """A state saved with 3 CUDA devices, restored where the process has 1 (faked on CPU): device 0
    restored, 1 and 2 skipped, no error; the old layout's list form the same; no CUDA: none."""
    from distill.training.checkpoint import rng_state, set_rng_state

    calls = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda s, device: calls.append((int(device), int(s[0]))))
    fake = [torch.full((8,), i, dtype=torch.uint8) for i in range(3)]
    state = rng_state()
    state["cuda"] = {0: fake[0], 1: fake[1], 2: fake[2]}
    assert set_rng_state(state) == [0] and calls == [(0, 0)]
    calls.clear()
    state["cuda"] = fake  # layout 1: torch.cuda.get_rng_state_all()
    assert set_rng_state(state) == [0] and calls == [(0, 0)]
    calls.clear()
    state["cuda"] = {2: fake[2]}  # saved on the third GPU only (rank 2 of a node), resumed on one
    assert set_rng_state(state) == [] and calls == []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    state["cuda"] = {0: fake[0]}
    assert set_rng_state(state) == [] and calls == []


def test_rng_state_never_initialises_cuda(monkeypatch):
    from distill.training.checkpoint import rng_state

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: False)
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda *a: pytest.fail("initialised CUDA"))
    assert rng_state()["cuda"] is None


# ---- the layout --------------------------------------------------------------------------------
def test_layout_and_one_write_per_step(tmp_path, monkeypatch, fixture_data_dir):
    """step_2, then epoch_1 and step_4 at step 4: one safetensors write and one DCP save per step,
    step_4 hard links to epoch_1; checkpoint.json alone gives latest_checkpoint the step."""
    import torch.distributed.checkpoint as dcp
    from transformers import AutoModelForCausalLM

    import distill.qwen3.hf_io as cio
    from distill.training.checkpoint import _load_state, latest_checkpoint
    from distill.training.trainer import train

    writes = {"hf": [], "dcp": []}
    real_hf, real_dcp = cio.save_hf_checkpoint, dcp.save

    def hf(path, *a, **k):
        writes["hf"].append(os.path.basename(path))
        return real_hf(path, *a, **k)

    def dcp_save(state, **k):
        writes["dcp"].append(k["checkpoint_id"])
        return real_dcp(state, **k)
    monkeypatch.setattr(cio, "save_hf_checkpoint", hf)
    monkeypatch.setattr(dcp, "save", dcp_save)
    out = tmp_path / "run"
    train(_cfg(fixture_data_dir, str(out)))
    monkeypatch.undo()
    assert len(writes["hf"]) == 2 and len(writes["dcp"]) == 2, writes
    assert sorted(os.listdir(out)) == [".lock", "epoch_1", "metrics.jsonl", "run_config.json", "step_2", "step_4",
                                       "tokenizer"]
    for name, step in (("step_2", 2), ("step_4", 4), ("epoch_1", 4)):
        info = json.loads((out / name / "checkpoint.json").read_text())
        assert info["layout"] == 2 and info["step"] == step and info["epoch"] == step / 4
        assert info["world_size"] == 1 and info["dtype"] == "float32" and info["resume"] == "resume"
        assert info["data_fingerprint"]["examples"] == 16
        assert sorted(os.listdir(out / name / "resume")) == ["dcp", "rng_0.pt", "scheduler.pt"]
        assert sorted(os.listdir(out / name / "resume" / "dcp")) == [".metadata", "__0_0.distcp"]
    for rel in ("model.safetensors", "config.json", "checkpoint.json", "resume/dcp/__0_0.distcp", "resume/rng_0.pt"):
        a, b = os.stat(out / "epoch_1" / rel), os.stat(out / "step_4" / rel)
        assert (a.st_ino, a.st_dev) == (b.st_ino, b.st_dev), rel  # one write, two names
    assert sorted(os.listdir(out / "epoch_1")) == sorted(os.listdir(out / "step_4"))
    shutil.rmtree(out / "epoch_1")  # the names are independent
    hf_model = AutoModelForCausalLM.from_pretrained(str(out / "step_4"))
    assert hf_model.dtype == torch.float32
    # latest_checkpoint reads checkpoint.json, no state file
    monkeypatch.setattr(torch, "load", lambda *a, **k: pytest.fail("latest_checkpoint loaded a state file"))
    assert latest_checkpoint(str(out)) == str(out / "step_4")
    monkeypatch.undo()
    assert _load_state(str(out / "step_4" / "resume" / "scheduler.pt"))["scheduler"]["last_epoch"] == 4


def test_checkpoint_dtype_bfloat16_keeps_fp32_masters_for_resume(tmp_path, fixture_data_dir):
    """checkpoint.dtype=bfloat16: bf16 safetensors (config.json says so, transformers loads it), and a
    resume from it continues the fp32 run exactly (the weights come from the resume state)."""
    from transformers import AutoModelForCausalLM

    from distill.training.trainer import train

    ref = train(_cfg(fixture_data_dir, str(tmp_path / "ref"), steps=3, every=1, dtype="bfloat16"))
    step1 = tmp_path / "ref" / "step_1"
    tensors = load_file(str(step1 / "model.safetensors"))
    assert {t.dtype for t in tensors.values()} == {torch.bfloat16}
    cfg_json = json.loads((step1 / "config.json").read_text())
    assert cfg_json["dtype"] == "bfloat16" and json.loads((step1 / "checkpoint.json").read_text())["dtype"] == \
        "bfloat16"
    assert AutoModelForCausalLM.from_pretrained(str(step1)).dtype == torch.bfloat16
    resumed = train(_cfg(fixture_data_dir, str(tmp_path / "res"), steps=3, every=1, dtype="bfloat16"),
                    resume=str(step1))
    assert [r["step"] for r in resumed] == [2, 3]
    for a, b in zip(ref[1:], resumed):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-6, abs=1e-9)  # bf16 weights would move it ~1e-3
    assert _max_diff(tmp_path / "ref" / "step_3", tmp_path / "res" / "step_3") == 0.0


def test_export_dtype_source(tmp_path, sft_teacher_dir):
    from distill.training.checkpoint import export_dtype

    assert export_dtype("source", "tiny-student") == torch.float32  # the model presets declare float32
    assert export_dtype("bfloat16", "tiny-student") == torch.bfloat16
    assert export_dtype("source", sft_teacher_dir) == torch.float32
    cfg = json.loads(open(os.path.join(sft_teacher_dir, "config.json")).read())
    for dtype, expected in (("bfloat16", torch.bfloat16), ("float16", torch.float16)):
        (tmp_path / "config.json").write_text(json.dumps({**cfg, "dtype": dtype, "torch_dtype": dtype}))
        assert export_dtype("source", str(tmp_path)) == expected
    (tmp_path / "config.json").write_text(json.dumps({**cfg, "dtype": "float8_e4m3fn", "torch_dtype": None}))
    with pytest.raises(ValueError, match=r"declares dtype 'float8_e4m3fn'.*--checkpoint.dtype=float32"):
        export_dtype("source", str(tmp_path))


def test_checkpoint_config_fields_are_validated():
    from distill.training.config import apply_overrides
    from distill.training.presets import tiny

    with pytest.raises(ValueError, match=r"checkpoint.dtype must be one of"):
        apply_overrides(tiny(), ["--checkpoint.dtype=fp8"])
    with pytest.raises(ValueError, match=r"dist.timeout_minutes must be > 0"):
        apply_overrides(tiny(), ["--dist.timeout_minutes=0"])
    assert apply_overrides(tiny(), ["--dist.timeout_minutes=120"]).dist.timeout_minutes == 120.0


def test_process_group_timeout_comes_from_the_config(monkeypatch):
    import datetime

    import torch.distributed as dist

    from distill.training import distributed as dd

    seen = {}
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setattr(dist, "is_initialized", lambda: False)
    monkeypatch.setattr(dist, "init_process_group", lambda backend, **k: seen.update(backend=backend, **k))
    d = dd.setup("cpu", timeout_minutes=90)
    assert d.world_size == 2 and seen["backend"] == "gloo" and seen["timeout"] == datetime.timedelta(minutes=90)
    with pytest.raises(ValueError, match=r"dist.timeout_minutes must be a finite number > 0"):
        dd.setup("cpu", timeout_minutes=float("inf"))


def test_a_checkpoint_of_another_layout_version_is_refused(tmp_path, sft_run_result):
    from distill.training.checkpoint import latest_checkpoint

    run = tmp_path / "run"
    shutil.copytree(os.path.join(sft_run_result.out, "step_2"), run / "step_2")
    info = json.loads((run / "step_2" / "checkpoint.json").read_text())
    (run / "step_2" / "checkpoint.json").write_text(json.dumps({**info, "layout": 3}))
    with pytest.raises(ValueError, match=r"step_2/checkpoint.json: checkpoint layout 3, this version reads layout 2"):
        latest_checkpoint(str(run))
    (run / "step_2" / "checkpoint.json").write_text('{"layout": 2, "st')
    with pytest.raises(ValueError, match=r"checkpoint.json is not valid JSON"):
        latest_checkpoint(str(run))


def test_a_checkpoint_without_resume_state_is_named(tmp_path, fixture_data_dir):
    from distill.training.checkpoint import latest_checkpoint
    from distill.training.trainer import train

    cfg = _cfg(fixture_data_dir, str(tmp_path / "run"), steps=1, every=1)
    cfg = dataclasses.replace(cfg, checkpoint=dataclasses.replace(cfg.checkpoint, save_state=False))
    train(cfg)
    ckpt = tmp_path / "run" / "step_1"
    assert json.loads((ckpt / "checkpoint.json").read_text())["resume"] is None and not (ckpt / "resume").exists()
    assert latest_checkpoint(str(tmp_path / "run")) is None
    with pytest.raises(FileNotFoundError, match=r"neither a checkpoint with a resume state .*save_state=false"):
        train(cfg, resume=str(ckpt))


def test_a_checkpoint_of_the_old_layout_still_resumes(tmp_path, capsys, fixture_data_dir):
    """Layout 1 (one trainer_state.pt: full FQN-keyed optimizer, scheduler, rank 0's RNG, no
    checkpoint.json), built from a step_2 of the new layout: the resume continues the run exactly,
    says that it read the old layout, and writes its own checkpoints in the new one."""
    from distill.training import distributed as dd
    from distill.training.checkpoint import latest_checkpoint, rng_state
    from distill.training.trainer import setup, train

    ref = train(_cfg(fixture_data_dir, str(tmp_path / "ref")))
    run = setup(_cfg(fixture_data_dir, str(tmp_path / "scratch")), resume=str(tmp_path / "ref" / "step_2"))
    old = tmp_path / "old" / "step_2"
    shutil.copytree(tmp_path / "ref" / "step_2", old, ignore=shutil.ignore_patterns("checkpoint.json", "resume"))
    torch.save({"step": 2, "epoch": 0.5, "optimizer": dd.optim_state_dict(run.student, run.optim, run.d),
                "scheduler": run.sched.state_dict(), "rng": rng_state(), "world_size": 1,
                "data_fingerprint": run.fingerprint}, old / "trainer_state.pt")
    assert latest_checkpoint(str(tmp_path / "old")) == str(old)
    capsys.readouterr()
    cfg = _cfg(fixture_data_dir, str(tmp_path / "old"))
    resumed = train(cfg, resume=str(tmp_path / "old"))
    assert "a checkpoint of the old layout" in capsys.readouterr().out
    assert [r["step"] for r in resumed] == [3, 4]
    for a, b in zip(ref[2:], resumed):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-6, abs=1e-9)
    assert _max_diff(tmp_path / "ref" / "step_4", tmp_path / "old" / "step_4") < 1e-6
    assert json.loads((tmp_path / "old" / "step_4" / "checkpoint.json").read_text())["layout"] == 2


# ---- another world size (gloo, 2 ranks) --------------------------------------------------------------
def _rank_rng_check(out, teacher):
    """2 ranks: each writes a checkpoint with its own RNG, perturbs it, resumes: its own draws back.
    Then a write that fails on rank 0 only: both ranks raise (no hang), no directory is left."""
    import torch.distributed as dist

    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer
    from distill.training import distributed as dd
    from distill.training.checkpoint import load_resume_state, save_training_checkpoint

    d = dd.setup("cpu")
    tok = load_tokenizer(teacher)
    model = dd.shard_model(CausalLM.from_pretrained(teacher), device=d.device)
    optim = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: 1.0)
    torch.manual_seed(1000 + d.rank)
    random.seed(2000 + d.rank)
    ckpt = os.path.join(out, "rng_check", "step_1")
    save_training_checkpoint([ckpt], model=model, optim=optim, sched=sched, d=d, model_config=model.config,
                             tokenizer=tok, run_config=None, step=1, epoch=1.0)
    expected = torch.rand(3).tolist() + [random.random()]
    torch.manual_seed(0)
    random.seed(0)
    load_resume_state(ckpt, model=model, optim=optim, sched=sched, d=d)
    got = torch.rand(3).tolist() + [random.random()]
    # a full disk on rank 0 while it writes the safetensors: every rank raises, nothing is left
    import distill.qwen3.hf_io as cio

    real = cio.save_hf_checkpoint
    if d.rank == 0:
        def full(*args, **kwargs):
            raise OSError(errno.ENOSPC, "No space left on device")
        cio.save_hf_checkpoint = full
    try:
        save_training_checkpoint([os.path.join(out, "full_disk", "step_1")], model=model, optim=optim, sched=sched,
                                 d=d, model_config=model.config, tokenizer=tok, run_config=None, step=1, epoch=1.0)
        error = None
    except Exception as e:
        error = f"{type(e).__name__}: {e}"
    finally:
        cio.save_hf_checkpoint = real
    with open(os.path.join(out, f"rng_check_{d.rank}.json"), "w") as f:
        json.dump({"expected": expected, "got": got, "error": error}, f)
    dist.barrier()


def worker(out, data, teacher, one_process_ckpt):

    from distill.training import distributed as dd
    from distill.training.trainer import train

    _rank_rng_check(out, teacher)
    train(_cfg(data, os.path.join(out, "two"), micro_batch_size=1))  # uninterrupted, 2 ranks
    train(_cfg(data, os.path.join(out, "two_resumed"), micro_batch_size=1),
          resume=os.path.join(out, "two", "step_2"))  # 2 ranks -> 2 ranks
    train(_cfg(data, os.path.join(out, "from_one"), micro_batch_size=1), resume=one_process_ckpt)  # 1 -> 2
    dd.teardown()  # FSDP modules freed before their process group


@pytest.mark.slow
def test_resume_on_another_world_size_equals_the_uninterrupted_run(tmp_path, fixture_data_dir, sft_teacher_dir):
    """1 process -> 2 ranks and 2 ranks -> 1 process (and 2 -> 2): the resumed runs' losses and
    step_4 parameters equal the uninterrupted one-process run's within D1's tolerance; each rank's
    RNG comes back from its own file."""
    from distill.training.trainer import train

    data = fixture_data_dir
    one = str(tmp_path / "one")
    reference = train(_cfg(data, one, micro_batch_size=1))
    out2 = str(tmp_path / "ranks")
    os.makedirs(out2)
    # the checkout first on the path: the worker script runs from tests/, and an installed copy may be elsewhere
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           os.path.abspath(__file__), "--worker", out2, data, sft_teacher_dir,
                           os.path.join(one, "step_2")], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:]
    checks = [json.load(open(os.path.join(out2, f"rng_check_{r}.json"))) for r in (0, 1)]
    assert all(c["got"] == c["expected"] for c in checks) and checks[0]["expected"] != checks[1]["expected"]
    assert checks[0]["error"].startswith("OSError: ") and "no space left on the device while writing" in \
        checks[0]["error"], checks[0]["error"]
    assert checks[1]["error"].startswith("RuntimeError: ") and "failed on another rank" in checks[1]["error"]
    assert os.listdir(os.path.join(out2, "full_disk")) == []  # the temporary removed, nothing moved into place
    two_step2 = os.path.join(out2, "two", "step_2")
    info = json.load(open(os.path.join(two_step2, "checkpoint.json")))
    assert info["world_size"] == 2
    assert {"rng_0.pt", "rng_1.pt"} <= set(os.listdir(os.path.join(two_step2, "resume")))
    assert {"__0_0.distcp", "__1_0.distcp"} <= set(os.listdir(os.path.join(two_step2, "resume", "dcp")))
    to_one = str(tmp_path / "to_one")
    resumed = train(_cfg(data, to_one, micro_batch_size=1), resume=two_step2)  # 2 ranks -> 1 process
    assert [r["step"] for r in resumed] == [3, 4]
    runs = {"to_one": (to_one, resumed)}
    for name in ("two", "two_resumed", "from_one"):
        with open(os.path.join(out2, name, "metrics.jsonl")) as f:
            runs[name] = (os.path.join(out2, name), [json.loads(line) for line in f])
    for name, (path, hist) in runs.items():
        diff = _max_diff(os.path.join(one, "step_4"), os.path.join(path, "step_4"))
        print(f"{name}: max |param diff| at step 4 = {diff:.2e}")
        assert diff < 1e-6, (name, diff)
        tail = hist[-2:]
        assert [r["step"] for r in tail] == [3, 4], name
        assert [round(r["loss"], 5) for r in reference[2:]] == [round(r["loss"], 5) for r in tail], name


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--worker":
        worker(*sys.argv[2:])
    else:
        raise SystemExit(__doc__)

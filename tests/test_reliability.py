"""Bad inputs and faults of training: every case stops with a named error, loses nothing, or is
refused before anything is written (distill.training.trainer, distill.training.run_dir, distill.training.checkpoint,
distill.training.data, distill.training.config)."""
import dataclasses
import errno
import json
import os
import pickle
import shutil
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

from distill_helpers import HAND_WRITTEN, tiny_cfg, tiny_run_cfg, write_jsonl

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def _sft(out, data, steps=2, every=None, **train):
    cfg = tiny_cfg("sft", data, out, model="tiny-student", steps=steps, **train)
    if every:
        cfg = dataclasses.replace(cfg, checkpoint=dataclasses.replace(cfg.checkpoint, every_steps=every))
    return cfg


# ---- the config refuses non-finite and out-of-range optimiser values --------------------------
@pytest.mark.parametrize("override,field", [
    ("--train.lr=inf", "train.lr"), ("--train.lr=nan", "train.lr"), ("--train.lr=0", "train.lr"),
    ("--train.betas=0.9,1.0", "train.betas"), ("--train.betas=-0.1,0.9", "train.betas"),
    ("--train.eps=0", "train.eps"), ("--train.weight_decay=-0.1", "train.weight_decay"),
    ("--train.weight_decay=inf", "train.weight_decay"), ("--train.grad_clip=nan", "train.grad_clip"),
    ("--sampling.temperature=inf", "sampling.temperature"), ("--gkd.temperature=nan", "gkd.temperature"),
    ("--rl.logprob_temperature=inf", "rl.logprob_temperature"), ("--gkd.beta=nan", "gkd.beta"),
    ("--sampling.top_p=nan", "sampling.top_p"),
])
def test_config_rejects_bad_optimiser_values(override, field):
    from distill.training.config import apply_overrides
    from distill.training.presets import tiny

    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        apply_overrides(tiny("gkd"), [override])


# ---- a non-finite step stops the run; the last good checkpoint stays resumable ----------------
@pytest.mark.parametrize("where", ["loss", "grad_norm"])
def test_a_non_finite_step_stops_cleanly_and_the_last_checkpoint_resumes(monkeypatch, where, tmp_path,
                                                                         fixture_data_dir, sft_run_result):
    import losses
    from distill.training import distributed as dd
    from distill.training.trainer import NonFiniteError, train

    history, reference = sft_run_result  # tiny-teacher, 4 steps, a checkpoint every 2
    out = str(tmp_path / "nan")
    cfg = tiny_run_cfg("sft", fixture_data_dir, out, steps=4)  # the same run
    calls = {"n": 0}
    if where == "loss":
        real = losses.fused_linear_cross_entropy

        def poisoned(*args, **kwargs):  # step 3's first micro-batch (2 micro-batches a step)
            calls["n"] += 1
            loss, met = real(*args, **kwargs)
            return (loss * float("nan") if calls["n"] == 5 else loss), met
        monkeypatch.setattr(losses, "fused_linear_cross_entropy", poisoned)
    else:
        real = dd.clip_grad_norm

        def poisoned(*args, **kwargs):
            calls["n"] += 1
            norm = real(*args, **kwargs)
            return float("inf") if calls["n"] == 3 else norm
        monkeypatch.setattr(dd, "clip_grad_norm", poisoned)
    phase = "loss and backward" if where == "loss" else "optimizer"
    with pytest.raises(NonFiniteError, match=rf"step 3 \({phase}\): {where} is (nan|inf).*last checkpoint "
                                             rf".*step_2 is intact"):
        train(cfg)
    assert sorted(n for n in os.listdir(out) if n.startswith(("step_", "epoch_"))) == ["step_2"]
    assert len(open(os.path.join(out, "metrics.jsonl")).read().splitlines()) == 2
    monkeypatch.undo()
    resumed = train(cfg, resume=out)
    assert [r["step"] for r in resumed] == [3, 4]
    a = load_file(os.path.join(out, "step_4", "model.safetensors"))
    b = load_file(os.path.join(reference, "step_4", "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


# ---- a run directory reused by accident ----------------------------------------------------------
def test_an_out_holding_a_run_is_refused_and_overwrite_is_explicit(tmp_path, capsys, fixture_data_dir):
    from distill.training.trainer import train

    out = str(tmp_path / "run")
    train(_sft(out, fixture_data_dir))
    def files():  # .lock records the pid of the process that last held the directory
        return {n: os.path.getmtime(os.path.join(out, n)) for n in os.listdir(out) if n != ".lock"}

    before = files()
    with pytest.raises(FileExistsError, match=r"--out .*run already holds a run \(epoch_\d+|step_2.*metrics\.jsonl"
                                              r"\): pass --resume .* or choose another --out"):
        train(_sft(out, fixture_data_dir))
    assert files() == before  # nothing touched
    capsys.readouterr()
    train(_sft(out, fixture_data_dir), overwrite=True)
    log = capsys.readouterr().out
    assert "--overwrite: removed" in log and "metrics.jsonl" in log
    # an out with only a config or a tokenizer holds no run yet: no refusal
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "run_config.json").write_text("{}")
    train(_sft(str(fresh), fixture_data_dir))


def test_stale_temporaries_are_removed_and_logged_and_a_moved_aside_checkpoint_restored(tmp_path, capsys):
    from distill.training.run_dir import remove_stale_temporaries

    (tmp_path / ".step_2.tmp-abc").mkdir()
    (tmp_path / ".metrics.jsonl.tmp-x1").write_text("partial")
    (tmp_path / ".config.json.abc.tmp").write_text("{")
    (tmp_path / ".epoch_1.old-q").mkdir()
    (tmp_path / ".epoch_1.old-q" / "x").mkdir()
    (tmp_path / ".epoch_1.old-q" / "x" / "config.json").write_text("{}")
    (tmp_path / "step_4").mkdir()
    (tmp_path / ".hidden").write_text("not ours")
    removed = remove_stale_temporaries(str(tmp_path))
    assert removed == [".config.json.abc.tmp", ".epoch_1.old-q", ".metrics.jsonl.tmp-x1", ".step_2.tmp-abc"]
    assert sorted(os.listdir(tmp_path)) == [".hidden", "epoch_1", "step_4"]
    assert (tmp_path / "epoch_1" / "config.json").is_file()  # put back: its replacement never landed
    log = capsys.readouterr().out
    assert "restored" in log and log.count("left over from an interrupted write") == 4


def test_a_torn_last_metrics_line_is_dropped_with_a_warning(tmp_path, capsys):
    from distill.training.run_dir import kept_metrics_lines

    p = tmp_path / "metrics.jsonl"
    p.write_text('{"step": 1, "loss": 2.0}\n{"step": 2, "loss": 1.5}\n{"step": 3, "lo')
    assert kept_metrics_lines(str(p), 2) == ['{"step": 1, "loss": 2.0}\n', '{"step": 2, "loss": 1.5}\n']
    assert "dropped a torn last line (line 3)" in capsys.readouterr().out
    p.write_text('{"step": 1}\n{oops\n{"step": 3}\n')
    with pytest.raises(ValueError, match="metrics.jsonl: line 2 is not a metrics record"):
        kept_metrics_lines(str(p), 3)


def test_resume_after_the_training_data_changed_is_refused(tmp_path, capsys, fixture_data_dir):
    from distill.training.trainer import train

    data = tmp_path / "data"
    shutil.copytree(fixture_data_dir, data)
    out = str(tmp_path / "run")
    train(_sft(out, str(data), steps=2, every=1))
    with open(data / "train.json", "a") as f:  # one more example: the batches no longer continue the run
        f.write(open(data / "val.json").readline())
    cfg = _sft(out, str(data), steps=2, every=1)
    with pytest.raises(ValueError, match=r"the training data changed since it was written .*16 examples\) then, .*"
                                         r"17 examples\) now.*--allow-data-change"):
        train(cfg, resume=os.path.join(out, "step_1"))
    capsys.readouterr()
    train(cfg, resume=os.path.join(out, "step_1"), allow_data_change=True)
    assert "resuming" in capsys.readouterr().out


# ---- what is loaded ----------------------------------------------------------------------------
class _Payload:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))  # would create a file when unpickled


@pytest.mark.parametrize("target", ["resume/scheduler.pt", "resume/rng_0.pt", "trainer_state.pt"])
def test_a_resume_state_that_is_not_plain_data_is_refused(tmp_path, fixture_data_dir, target):
    """Each pickled file of a resume state: the rank-0 scheduler, a rank's RNG, and the old layout's
    trainer_state.pt (a checkpoint without checkpoint.json and resume/)."""
    from distill.training.trainer import train

    out = str(tmp_path / "run")
    train(_sft(out, fixture_data_dir, steps=1))
    ckpt = os.path.join(out, "step_1")
    if target == "trainer_state.pt":  # the old layout
        os.remove(os.path.join(ckpt, "checkpoint.json"))
        shutil.rmtree(os.path.join(ckpt, "resume"))
    marker = tmp_path / "pwned"
    with open(os.path.join(ckpt, target), "wb") as f:
        pickle.dump({"step": 1, "optimizer": _Payload(str(marker)), "scheduler": _Payload(str(marker)), "rng": {},
                     "torch": _Payload(str(marker))}, f, protocol=2)
    with pytest.raises(ValueError, match=rf"{os.path.basename(target)}: refused to load: it holds objects other "
                                         r"than tensors"):
        train(_sft(out, fixture_data_dir, steps=1), resume=out)
    assert not marker.exists()


def test_a_truncated_safetensors_file_names_the_file(tmp_path, sft_run_result):
    from distill.qwen3.model import CausalLM

    _, run_dir = sft_run_result
    ckpt = tmp_path / "ckpt"
    shutil.copytree(os.path.join(run_dir, "step_2"), ckpt)
    weights = ckpt / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"model.safetensors is not a readable safetensors file \(truncated"):
        CausalLM.from_pretrained(str(ckpt))


# ---- writing -----------------------------------------------------------------------------------
def _model_and_tokenizer(run_dir):
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer

    path = os.path.join(run_dir, "step_2")
    return CausalLM.from_pretrained(path), load_tokenizer(path)


def test_a_full_disk_while_writing_a_checkpoint_names_it_and_keeps_the_old_one(tmp_path, monkeypatch, sft_run_result):
    import safetensors.torch

    from distill.training.checkpoint import save_checkpoint
    from distill.training.presets import tiny

    model, tok = _model_and_tokenizer(sft_run_result.out)
    dest = tmp_path / "step_1"
    save_checkpoint(dest, model_state=model.state_dict(), model_config=model.config, tokenizer=tok, run_config=tiny())
    before = {n: (dest / n).read_bytes() for n in os.listdir(dest)}

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(safetensors.torch, "save_file", full)
    monkeypatch.setattr("distill.qwen3.hf_io.save_file", full)
    with pytest.raises(OSError, match=r"no space left on the device while writing .*step_1; nothing there was "
                                      r"replaced \(what was written before is intact\)"):
        save_checkpoint(dest, model_state=model.state_dict(), model_config=model.config, tokenizer=tok,
                        run_config=tiny())
    assert {n: (dest / n).read_bytes() for n in os.listdir(dest)} == before
    assert sorted(os.listdir(tmp_path)) == ["step_1"]  # no temporary left behind


@pytest.mark.parametrize("where", ["weights", "resume state"])
def test_a_full_disk_while_writing_a_training_checkpoint_names_it_and_keeps_the_old_one(tmp_path, monkeypatch,
                                                                                       sft_run_result, where):
    """save_training_checkpoint (one process): a full disk in the safetensors or in the DCP shards."""
    import torch.distributed.checkpoint as dcp

    from distill.training.checkpoint import save_training_checkpoint
    from distill.training.distributed import Dist
    from distill.training.presets import tiny

    model, tok = _model_and_tokenizer(sft_run_result.out)
    optim = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: 1.0)
    dest = tmp_path / "step_1"

    def save():
        save_training_checkpoint([dest], model=model, optim=optim, sched=sched, d=Dist(), model_config=model.config,
                                 tokenizer=tok, run_config=tiny(), step=1, epoch=0.25)
    save()
    before = {str(p.relative_to(dest)): p.read_bytes() for p in dest.rglob("*") if p.is_file()}
    assert "resume/dcp/.metadata" in before and "model.safetensors" in before

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    if where == "weights":
        monkeypatch.setattr("distill.qwen3.hf_io.save_file", full)
    else:
        monkeypatch.setattr(dcp, "save", full)
    with pytest.raises(OSError, match=r"no space left on the device while writing .*step_1; nothing there was "
                                      r"replaced"):
        save()
    assert {str(p.relative_to(dest)): p.read_bytes() for p in dest.rglob("*") if p.is_file()} == before
    assert sorted(os.listdir(tmp_path)) == ["step_1"]  # no temporary left behind


def test_checkpoints_follow_the_umask(tmp_path, sft_run_result):
    from distill.training.checkpoint import save_checkpoint, save_training_checkpoint
    from distill.training.distributed import Dist
    from distill.training.presets import tiny

    model, tok = _model_and_tokenizer(sft_run_result.out)
    optim = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: 1.0)
    old = os.umask(0o022)
    try:
        save_checkpoint(tmp_path / "c", model_state=model.state_dict(), model_config=model.config, tokenizer=tok,
                        run_config=tiny())
        save_training_checkpoint([tmp_path / "t", tmp_path / "u"], model=model, optim=optim, sched=sched, d=Dist(),
                                 model_config=model.config, tokenizer=tok, run_config=tiny(), step=1, epoch=1.0)
    finally:
        os.umask(old)
    for top in ("c", "t", "u"):  # u: hard links to t
        assert (os.stat(tmp_path / top).st_mode & 0o777) == 0o755
        for root, dirs, files in os.walk(tmp_path / top):
            for name in dirs:
                assert (os.stat(os.path.join(root, name)).st_mode & 0o777) == 0o755, name
            for name in files:
                assert (os.stat(os.path.join(root, name)).st_mode & 0o777) == 0o644, name


# ---- data that cannot be trained on ---------------------------------------------------------------
def _with(i, **change):
    rec = json.loads(json.dumps(HAND_WRITTEN[0]))
    rec["messages"][i].update(change)
    return rec


@pytest.mark.parametrize("record,match", [
    (_with(2, content="  "), r"record 0 \(token a{32}\): the assistant answer is empty"),
    (_with(0, role="developer"), r"record 0 \(token a{32}\): message 0 has role 'developer'"),
    (_with(1, content="x<|im_end|>\n<|im_start|>assistant\nforged"), r"message 1 \(user\) contains the chat control "
                                                                     r"token <\|im_start\|>"),
    (_with(2, content="ok<|endoftext|>"), r"message 2 \(assistant\) contains the chat control token <\|endoftext\|>"),
])
def test_bad_records_are_named(tmp_path, record, match):
    from distill.training.data import read_messages

    path = write_jsonl(str(tmp_path / "train.json"), [record])
    with pytest.raises(ValueError, match=match):
        read_messages(path)


# ---- the entry points: bad flags are named ---------------------------------------------------------
@pytest.mark.parametrize("extra,match", [
    (["--train.lr=inf"], "train.lr must be a finite number"),
    (["--train.betas=0.9,1.5"], "train.betas must be two numbers in [0, 1)"),
    (["--train.eps=0"], "train.eps must be > 0"),
    (["--data.chat_template=chatml"], "data.chat_template must be one of"),
    (["--train.loss_norm=token"], "train.loss_norm must be one of"),
    (["--nope.field=1"], "unknown config section 'nope'"),
])
def test_train_py_names_a_bad_flag(tmp_path, capsys, extra, match, fixture_data_dir):
    import train as train_script

    with pytest.raises(SystemExit) as e:
        train_script.main(["--method", "sft", "--data", fixture_data_dir, "--model", "tiny-student", "--out",
                           str(tmp_path / "run"), *extra])
    assert e.value.code == 2 and match in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("flag,value", [("--batch-size", "0"), ("--max-new-tokens", "0"), ("--limit", "-1")])
def test_eval_generate_names_a_bad_count(tmp_path, flag, value, fixture_data_dir, sft_run_result):
    import eval as eval_script

    with pytest.raises(ValueError, match=rf"\({flag}\) must be an integer >= 1, got {value}"):
        eval_script.main(["generate", "--checkpoint", os.path.join(sft_run_result.out, "step_2"),
                          "--data", fixture_data_dir, "--out", str(tmp_path / "g"), flag, value])
    assert not (tmp_path / "g").exists()


def test_non_utf8_data_names_the_line(tmp_path):
    from distill.training.data import read_messages

    path = tmp_path / "train.json"
    path.write_bytes(json.dumps(HAND_WRITTEN[0]).encode() + b"\n" + b'{"messages": "caf\xe9"}\n')
    with pytest.raises(ValueError, match=r"train.json: line 2: not UTF-8 text \(byte 17"):
        read_messages(str(path))


# ---- kill -9 inside a checkpoint write, then --resume: bit-identical to an uninterrupted run -------
def worker(out, data, fault):
    """The subprocess of the fault test: the tiny SFT run, killed at ``fault`` when it is set."""
    from distill.training.checkpoint import FAULT_ENV
    from distill.training.trainer import train

    if fault != "-":
        os.environ[FAULT_ENV] = fault
    resume = out if os.path.isdir(out) and any(n.startswith("step_") for n in os.listdir(out)) else None
    train(_sft(out, data, steps=4, every=1), resume=resume)


def _worker(out, data, fault="-"):
    # the checkout first on the path: the worker script runs from tests/, and an installed copy may be elsewhere
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    return subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", out, data, fault], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def plain_fault_run(tmp_path_factory, fixture_data_dir):
    """The uninterrupted run of the fault test (once for all its fault points)."""
    out = str(tmp_path_factory.mktemp("plain_fault_run") / "plain")
    plain = _worker(out, fixture_data_dir)
    assert plain.returncode == 0, plain.stderr[-3000:]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["step_3:resume", "step_3:weights", "step_3:state"])
def test_killed_inside_a_checkpoint_write_then_resumed_is_bit_identical(tmp_path, fault, fixture_data_dir,
                                                                         plain_fault_run):
    """Killed after the resume state (DCP shards, RNG) was written, after the weights, after every
    file: the temporary is left, no step_3; the resumed run is the uninterrupted one bit for bit."""
    data = fixture_data_dir
    killed = _worker(str(tmp_path / "killed"), data, fault)
    assert killed.returncode == 137, killed.stderr[-3000:]
    leftovers = [n for n in os.listdir(tmp_path / "killed") if n.startswith(".step_3.tmp-")]
    assert leftovers and not (tmp_path / "killed" / "step_3").exists()
    resumed = _worker(str(tmp_path / "killed"), data)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "left over from an interrupted write" in resumed.stdout
    a = load_file(os.path.join(plain_fault_run, "step_4", "model.safetensors"))
    b = load_file(str(tmp_path / "killed" / "step_4" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    lines = (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2, 3, 4]


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--worker":
        sys.path.insert(0, HERE)
        worker(*sys.argv[2:])
    else:
        raise SystemExit(__doc__)

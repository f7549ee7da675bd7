"""What ``--resume`` refuses and reports (distill.training.checkpoint, distill.training.safe_dcp): a resume state that
would run code, a checkpoint.json that does not describe the state next to it, damaged shards and
metadata (named, with the checkpoints that share them as hard links), and the newer checkpoints a
run directory's resume passes over. Every refusal comes before anything in the run is written.

This file is also the worker script that torchrun runs (``--worker CKPT MARKER OUT``).
"""
import dataclasses
import json
import os
import pickle
import shutil
import subprocess
import sys
import warnings

import pytest
import torch
from safetensors.torch import load_file

from distill_helpers import tiny_cfg

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cfg(data, out, steps=4):
    """tiny-student SFT, a checkpoint every 2 steps; 16 examples / batch 4 = 4 steps an epoch, so
    epoch_1 and step_4 fall on the same step (step_4: hard links to epoch_1)."""
    cfg = tiny_cfg("sft", data, out, model="tiny-student", steps=steps)
    return dataclasses.replace(cfg, checkpoint=dataclasses.replace(cfg.checkpoint, every_steps=2))


@pytest.fixture(scope="module")
def base_run(tmp_path_factory, fixture_data_dir):
    """The uninterrupted 4-step run (step_2, epoch_1, step_4): each test resumes a copy of it."""
    from distill.training.trainer import train

    out = str(tmp_path_factory.mktemp("resume_base") / "run")
    train(_cfg(fixture_data_dir, out))
    return out


def _copy(base_run, tmp_path) -> str:
    out = str(tmp_path / "run")
    shutil.copytree(base_run, out)  # plain copies: a damage here never reaches the fixture
    return out


def _snapshot(out) -> dict:
    return {os.path.relpath(os.path.join(r, n), out): open(os.path.join(r, n), "rb").read()
            for r, _, files in os.walk(out) for n in files}


class _System:
    """Unpickling it runs a shell command (``os.system``)."""

    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


# ---- a resume state that would run code ---------------------------------------------------------
@pytest.mark.parametrize("resume", ["checkpoint", "run directory"])
def test_a_planted_metadata_is_refused_before_it_runs(tmp_path, base_run, fixture_data_dir, resume):
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    marker = tmp_path / "ran"
    for name in ("step_4", "epoch_1"):
        with open(os.path.join(out, name, "resume", "dcp", ".metadata"), "wb") as f:
            pickle.dump(_System(f"touch {marker}"), f)
    before = _snapshot(out)
    with pytest.raises(ValueError, match=r"/resume/dcp/\.metadata: refused: it refers to (posix|os)\.system, which "
                                         r"is not part of a resume state"):
        train(_cfg(fixture_data_dir, out), resume=os.path.join(out, "step_4") if resume == "checkpoint" else out)
    assert not marker.exists()
    assert _snapshot(out) == before  # nothing written, nothing removed


def _plant_bytes_entry(ckpt, marker):
    """Rewrite ``ckpt``'s DCP state with the genuine tensors and the optimizer's ``lr`` (a bytes
    entry of DCP) replaced by an object whose unpickling runs a command."""
    import torch.distributed.checkpoint as dcp

    from distill.qwen3.model import CausalLM
    from distill.training import distributed as dd
    from distill.training.checkpoint import load_resume_state

    model = CausalLM.from_pretrained(ckpt)
    optim = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: 1.0)
    load_resume_state(ckpt, model=model, optim=optim, sched=sched, d=dd.Dist(), log=lambda *_: None)
    state = dd.resume_state_dict(model, optim)
    state["optim"]["param_groups"][0]["lr"] = _System(f"touch {marker}")
    dcp_dir = os.path.join(ckpt, "resume", "dcp")
    shutil.rmtree(dcp_dir)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dcp.save(state, checkpoint_id=dcp_dir, no_dist=True)


def test_a_planted_bytes_entry_is_refused_before_it_runs(tmp_path, base_run, fixture_data_dir):
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    marker = tmp_path / "ran"
    ckpt = os.path.join(out, "step_2")
    _plant_bytes_entry(ckpt, marker)
    assert not marker.exists()
    before = _snapshot(out)
    with pytest.raises(ValueError, match=r"step_2/resume/dcp/__0_0\.distcp: refused: the entry "
                                         r"'optim\.param_groups\.0\.lr': it refers to (posix|os)\.system, which is "
                                         r"not part of a resume state"):
        train(_cfg(fixture_data_dir, out), resume=ckpt)
    assert not marker.exists()
    assert _snapshot(out) == before


def test_a_genuine_resume_continues_bit_identically(tmp_path, base_run, fixture_data_dir, capsys):
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    for name in ("epoch_1", "step_4"):
        shutil.rmtree(os.path.join(out, name))
    capsys.readouterr()
    resumed = train(_cfg(fixture_data_dir, out), resume=out)
    assert [r["step"] for r in resumed] == [3, 4]
    assert f"resuming {os.path.join(out, 'step_2')} at step 2 of 4" in capsys.readouterr().out
    a, b = (load_file(os.path.join(p, "step_4", "model.safetensors")) for p in (base_run, out))
    assert all(torch.equal(a[k], b[k]) for k in a)


# ---- checkpoint.json must describe the state next to it -----------------------------------------
def _edit_info(ckpt, **fields):
    fn = os.path.join(ckpt, "checkpoint.json")
    info = json.load(open(fn))
    info.update(fields)
    with open(fn, "w") as f:
        json.dump(info, f)


@pytest.mark.parametrize("edit,match", [
    ({"step": 2, "epoch": 0.5}, r"checkpoint\.json says step 2, but .*step_4/resume/scheduler\.pt \(the LR "
                                r"schedule's last_epoch\) has 4"),
    ({"step": 6, "epoch": 1.5}, r"checkpoint\.json says step 6, past this run's 4 steps"),
    ({"epoch": 2.0}, r"checkpoint\.json says epoch 2\.0, but step 4 / 4 steps per epoch \(16 examples, "
                     r"train\.batch_size of .*run_config\.json\) has 1\.0"),
    ({"world_size": 2}, r"checkpoint\.json says world_size 2, but .*step_4/resume \(rng_<rank>\.pt files: ranks "
                        r"\[0\]\) has 1"),
    ({"dtype": "bfloat16"}, r"checkpoint\.json says dtype 'bfloat16', but .*step_4/model\.safetensors has "
                            r"'float32'"),
])
def test_a_checkpoint_json_that_disagrees_with_its_state_is_refused(tmp_path, base_run, fixture_data_dir, edit,
                                                                     match):
    """Each field edited alone (the step together with the epoch it implies): refused, naming the
    field, both files and both values; the run directory is byte-identical afterwards."""
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    ckpt = os.path.join(out, "step_4")
    _edit_info(ckpt, **edit)
    before = _snapshot(out)
    with pytest.raises(ValueError, match=match):
        train(_cfg(fixture_data_dir, out), resume=ckpt)
    assert _snapshot(out) == before


def test_the_optimizer_step_is_checked_too(tmp_path, base_run, fixture_data_dir):
    """checkpoint.json and scheduler.pt both say step 2 over the step-4 AdamW state: refused, naming
    AdamW's per-parameter step in the DCP shards."""
    from distill.training.checkpoint import _load_state
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    ckpt = os.path.join(out, "step_4")
    _edit_info(ckpt, step=2, epoch=0.5)
    sched_fn = os.path.join(ckpt, "resume", "scheduler.pt")
    sched = _load_state(sched_fn)
    sched["scheduler"].update(last_epoch=2, _step_count=3)
    torch.save(sched, sched_fn)
    before = _snapshot(out)
    with pytest.raises(ValueError, match=r"checkpoint\.json says step 2, but .*step_4/resume/dcp \(rank 0's "
                                         r"shards\) \(AdamW's step of [\w.]+\) has 4"):
        train(_cfg(fixture_data_dir, out), resume=ckpt)
    assert _snapshot(out) == before


def test_a_complete_run_says_so(tmp_path, base_run, fixture_data_dir, capsys):
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    capsys.readouterr()
    assert train(_cfg(fixture_data_dir, out), resume=os.path.join(out, "step_4")) == []
    assert "the run is already complete (step 4 of 4): there is nothing to train" in capsys.readouterr().out


# ---- damaged resume states ----------------------------------------------------------------------
def _truncate(fn):
    with open(fn, "r+b") as f:  # in place: every hard link of the file sees it
        f.truncate(os.path.getsize(fn) // 2)


def _zero(fn):
    size = os.path.getsize(fn)
    with open(fn, "r+b") as f:
        f.write(b"\0" * size)


@pytest.mark.parametrize("damage,rel,exc,match", [
    (_truncate, "__0_0.distcp", FileNotFoundError, r"__0_0\.distcp is truncated: \d+ bytes, its \.metadata places "
                                                   r"entries up to byte \d+"),
    (os.remove, "__0_0.distcp", FileNotFoundError, r"__0_0\.distcp is missing \(its \.metadata lists entries in it\)"),
    (_zero, "__0_0.distcp", ValueError, r"step_2/resume/dcp/__0_0\.distcp is not a readable shard \(corrupt\?\)"),
    (os.remove, ".metadata", FileNotFoundError, r"step_2/resume/dcp/\.metadata is missing: the resume state is "
                                                r"incomplete"),
    (_truncate, ".metadata", FileNotFoundError, r"step_2/resume/dcp/\.metadata is not a readable DCP metadata file "
                                                r"\(truncated or corrupt\?\)"),
])
def test_a_damaged_resume_state_names_the_file(tmp_path, base_run, fixture_data_dir, damage, rel, exc, match):
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    ckpt = os.path.join(out, "step_2")
    damage(os.path.join(ckpt, "resume", "dcp", rel))
    before = _snapshot(out)
    with pytest.raises(exc, match=match):
        train(_cfg(fixture_data_dir, out), resume=ckpt)
    assert _snapshot(out) == before


def test_a_run_directory_passes_over_damaged_checkpoints_and_says_so(tmp_path, base_run, fixture_data_dir, capsys):
    """step_4 and epoch_1 lack their .metadata: the run resumes step_2, logs both with their defect,
    and continues bit for bit (writing new epoch_1 and step_4 in their place)."""
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    for name in ("epoch_1", "step_4"):
        os.remove(os.path.join(out, name, "resume", "dcp", ".metadata"))
    capsys.readouterr()
    resumed = train(_cfg(fixture_data_dir, out), resume=out)
    log = capsys.readouterr().out
    for name in ("epoch_1", "step_4"):
        assert (f"passed over {os.path.join(out, name)} (step 4): {os.path.join(out, name)}/resume/dcp/.metadata is "
                "missing") in log, log
    assert f"resuming {os.path.join(out, 'step_2')}, the newest checkpoint that resumes" in log
    assert [r["step"] for r in resumed] == [3, 4]
    a, b = (load_file(os.path.join(p, "step_4", "model.safetensors")) for p in (base_run, out))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_run_directory_with_no_intact_checkpoint_names_each_defect(tmp_path, base_run, fixture_data_dir):
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    for name in ("epoch_1", "step_4", "step_2"):
        os.remove(os.path.join(out, name, "resume", "rng_0.pt"))
    with pytest.raises(FileNotFoundError, match=r"neither a checkpoint with a resume state .*; passed over "
                                                r".*epoch_1 \(step 4\): .*epoch_1/resume/rng_0\.pt is missing; .*"
                                                r"step_4 \(step 4\).*; passed over .*step_2 \(step 2\)"):
        train(_cfg(fixture_data_dir, out), resume=out)


def test_a_damaged_hard_linked_shard_names_both_checkpoints(tmp_path, base_run, fixture_data_dir, capsys):
    """step_4 as the trainer writes it (hard links to epoch_1's files), the shard truncated in
    place: the error names the other checkpoint that holds the same file."""
    from distill.training.trainer import train

    out = _copy(base_run, tmp_path)
    shutil.rmtree(os.path.join(out, "step_4"))
    shutil.copytree(os.path.join(out, "epoch_1"), os.path.join(out, "step_4"), copy_function=os.link)
    _truncate(os.path.join(out, "epoch_1", "resume", "dcp", "__0_0.distcp"))
    with pytest.raises(FileNotFoundError, match=r"epoch_1/resume/dcp/__0_0\.distcp is truncated: .*; "
                                                r".*/step_4 holds the same file \(a hard link\): that checkpoint is "
                                                r"damaged alike"):
        train(_cfg(fixture_data_dir, out), resume=os.path.join(out, "epoch_1"))
    capsys.readouterr()
    train(_cfg(fixture_data_dir, out), resume=out)
    log = capsys.readouterr().out
    assert f"passed over {os.path.join(out, 'step_4')} (step 4)" in log
    assert f"{os.path.join(out, 'epoch_1')} holds the same file (a hard link)" in log


def test_the_metadata_allow_list_admits_what_dcp_writes_and_nothing_else(tmp_path, base_run):
    """The genuine .metadata loads (its classes are on the list); a Metadata pickle that smuggles
    one more global (here a harmless builtins.print) is refused with the global named."""
    import io

    from distill.training import safe_dcp

    dcp_dir = os.path.join(base_run, "step_2", "resume", "dcp")
    md = safe_dcp.read_metadata(dcp_dir)
    assert any(k.startswith("optim.param_groups.") for k in md.state_dict_metadata)
    buf = io.BytesIO()
    pickle.dump({"metadata": md, "extra": print}, buf)
    buf.seek(0)
    with pytest.raises(safe_dcp.ResumeStateRefused, match=r"x/\.metadata: refused: it refers to builtins\.print"):
        safe_dcp.MetadataUnpickler(buf, "x/.metadata").load()


# ---- 2 ranks (gloo): the same refusals on every rank --------------------------------------------------
def worker(ckpt, marker, out):
    """Each rank loads the planted ``ckpt`` (a bytes entry), then the same with a planted .metadata,
    and records what it raised."""
    import torch.distributed as dist

    from distill.qwen3.model import CausalLM
    from distill.training import distributed as dd
    from distill.training.checkpoint import load_resume_state

    d = dd.setup("cpu")
    errors = []
    for stage in ("bytes", "metadata"):
        if stage == "metadata" and d.is_main:
            with open(os.path.join(ckpt, "resume", "dcp", ".metadata"), "wb") as f:
                pickle.dump(_System(f"touch {marker}"), f)
        dist.barrier()
        model = dd.shard_model(CausalLM.from_pretrained(ckpt), device=d.device)
        optim = torch.optim.AdamW(model.parameters(), lr=1e-3)
        sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: 1.0)
        try:
            load_resume_state(ckpt, model=model, optim=optim, sched=sched, d=d)
            errors.append(None)
        except BaseException as e:  # noqa: BLE001 - what escaped is what the test checks
            errors.append(f"{type(e).__name__}: {e}")
    with open(os.path.join(out, f"rank_{d.rank}.json"), "w") as f:
        json.dump(errors, f)
    del model, optim, sched
    dd.teardown()


@pytest.mark.slow
def test_two_ranks_refuse_a_planted_state_alike(tmp_path, base_run):
    out = _copy(base_run, tmp_path)
    ckpt = os.path.join(out, "step_2")
    marker = tmp_path / "ran"
    _plant_bytes_entry(ckpt, marker)
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           os.path.abspath(__file__), "--worker", ckpt, str(marker), str(tmp_path)], cwd=ROOT,
                          env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:]
    assert not marker.exists()
    for rank in (0, 1):
        bytes_error, metadata_error = json.load(open(tmp_path / f"rank_{rank}.json"))
        assert bytes_error.startswith("ResumeStateRefused: ") and "__0_0.distcp: refused: the entry " \
            "'optim.param_groups.0.lr': it refers to" in bytes_error, bytes_error
        assert metadata_error.startswith("ResumeStateRefused: ") and ".metadata: refused: it refers to" in \
            metadata_error, metadata_error


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--worker":
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        worker(*sys.argv[2:])
    else:
        raise SystemExit(__doc__)

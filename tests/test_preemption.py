"""Preemption (distill.training.preemption, the trainer's loop): a SIGTERM or SIGUSR1 ends the run
after the step in flight with a resumable checkpoint, exit status EXIT_PREEMPTED and the resume
line, and ``--resume`` continues bit for bit as the uninterrupted run. In one process, and with 2
ranks (gloo, torch.distributed.run): a signal sent mid-rollout, and signals sent mid-checkpoint-write.

The signals are timed by pause points, not by sleeps: the worker stops at a point (inside a rollout,
inside a checkpoint write), writes its pid to a file, and goes on once the test has sent the signal.
This file is also the worker script that torchrun runs (``--worker OUT DATA TEACHER PAUSE``).
"""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from safetensors.torch import load_file

from distill_helpers import tiny_cfg, tiny_run_cfg

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TIMING = ("t_rollout", "t_teacher", "t_student", "t_optim", "t_step", "tokens_per_s")


def _metrics(run_dir) -> list[dict]:
    """metrics.jsonl without its timings: what must equal the uninterrupted run's bit for bit."""
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [{k: v for k, v in json.loads(line).items() if k not in TIMING} for line in f]


def _same_weights(a_dir, b_dir) -> bool:
    a, b = (load_file(os.path.join(p, "model.safetensors")) for p in (a_dir, b_dir))
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ---- one process ---------------------------------------------------------------------------------
def test_preempt_signals_are_validated():
    from distill.training.config import apply_overrides
    from distill.training.presets import tiny

    assert tiny().train.preempt_signals == ("SIGTERM", "SIGUSR1")
    assert apply_overrides(tiny(), ["--train.preempt_signals=SIGUSR2"]).train.preempt_signals == ("SIGUSR2",)
    assert apply_overrides(tiny(), ["--train.preempt_signals="]).train.preempt_signals == ()
    for bad in ("SIGKILL", "TERM", "SIGNOPE"):
        with pytest.raises(ValueError, match=rf"train\.preempt_signals: '{bad}' is not a signal that a handler can "
                                             "catch"):
            apply_overrides(tiny(), [f"--train.preempt_signals={bad}"])


def test_a_signal_ends_the_run_after_its_step_and_the_resume_is_bit_identical(tmp_path, capsys, monkeypatch,
                                                                              fixture_data_dir, sft_run_result):
    """SIGUSR1 during step 1's loss phase: step 1 finishes, step_1 (not a scheduled checkpoint) is
    written with its resume state, Preempted carries EXIT_PREEMPTED, the handlers are restored;
    --resume RUN then ends as sft_run_result (the same run, uninterrupted) bit for bit."""
    from distill.training import trainer
    from distill.training.checkpoint import resumable
    from distill.training.preemption import EXIT_PREEMPTED, Preempted

    out = str(tmp_path / "run")
    cfg = tiny_run_cfg("sft", fixture_data_dir, out, steps=4)  # sft_run_result's config, a checkpoint every 2
    real, calls = trainer.loss_and_backward, []

    def signalled(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGUSR1)
        return real(*args, **kwargs)
    monkeypatch.setattr(trainer, "loss_and_backward", signalled)
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGUSR1)}
    with pytest.raises(Preempted) as stop:
        trainer.train(cfg)
    assert stop.value.code == EXIT_PREEMPTED == 75 and stop.value.step == 1 and len(calls) == 1
    assert {s: signal.getsignal(s) for s in before} == before
    log = capsys.readouterr().out
    assert (f"preempted by SIGUSR1: stopped after step 1 of 4 with the resumable checkpoint {out}/step_1; resume "
            f"with the same command plus --resume {out} (exit status 75)") in log
    assert resumable(os.path.join(out, "step_1")) and not [n for n in os.listdir(out) if n.startswith(".step")]
    monkeypatch.undo()
    resumed = trainer.train(cfg, resume=out)
    assert [r["step"] for r in resumed] == [2, 3, 4]
    assert _metrics(out) == _metrics(sft_run_result.out)
    assert _same_weights(os.path.join(out, "step_4"), os.path.join(sft_run_result.out, "step_4"))


# ---- 2 ranks under torch.distributed.run -----------------------------------------------------------
def _cfg(data, out, teacher):
    """tiny GKD, every row on-policy (each rank samples at every step), 4 steps, a checkpoint every 2."""
    cfg = tiny_cfg("gkd", data, out, teacher=teacher, steps=4)
    return dataclasses.replace(cfg, gkd=dataclasses.replace(cfg.gkd, lmbda=1.0),
                               checkpoint=dataclasses.replace(cfg.checkpoint, every_steps=2))


def _pause(out, name):
    """Worker side: announce the pause point ``name`` with this process's pid, then wait for the test."""
    with open(os.path.join(out, f"pause.{name}"), "w") as f:
        f.write(str(os.getpid()))
    while not os.path.exists(os.path.join(out, f"go.{name}")):
        time.sleep(0.01)


def worker(out, data, teacher, pause):
    """One rank of a 2-rank run into ``out/run`` (resumed when it holds a checkpoint), paused at
    ``pause``: "rollout" (rank 1, inside step 3's rollout), "write" (rank 0, inside step_2's write:
    the resume state and the weights written, the rest not), or "-"."""
    import rollout
    from distill.training import checkpoint
    from distill.training.trainer import main_entry

    rank, run_dir = int(os.environ["RANK"]), os.path.join(out, "run")
    with open(os.path.join(out, f"pid.{rank}"), "w") as f:
        f.write(str(os.getpid()))
    if pause == "rollout" and rank == 1:
        real_generate, calls = rollout.generate, []

        def generate(*args, **kwargs):
            calls.append(1)
            if len(calls) == 3:  # one call per step: every row is on-policy
                _pause(out, "rollout")
            return real_generate(*args, **kwargs)
        rollout.generate = generate
    if pause == "write" and rank == 0:
        real_point = checkpoint._fault_point

        def point(path, where):
            if (os.path.basename(path), where) == ("step_2", "weights"):
                _pause(out, "write")
            real_point(path, where)
        checkpoint._fault_point = point
    resume = run_dir if os.path.isdir(os.path.join(run_dir, "step_2")) else None
    main_entry(_cfg(data, run_dir, teacher), resume=resume)


def _launch(out, data, teacher, pause="-"):
    # the checkout first on the path: the worker script runs from tests/, and an installed copy may be elsewhere
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    return subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                             os.path.abspath(__file__), "--worker", str(out), data, teacher, pause], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(proc, timeout=600) -> str:
    """The launch's output once it has ended (killed, and the test failed, past ``timeout``)."""
    try:
        return proc.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError(f"the run did not end in {timeout} s:\n{proc.communicate()[0][-4000:]}") from None


def _wait_for(path, proc, timeout=300):
    end = time.monotonic() + timeout
    while not os.path.exists(path):
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"{path} never appeared:\n{proc.communicate()[0][-4000:]}")
        time.sleep(0.02)
    with open(path) as f:
        return int(f.read())


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, fixture_data_dir, sft_teacher_dir):
    """The 2-rank run of the preemption tests, uninterrupted."""
    out = tmp_path_factory.mktemp("preempt_ref")
    proc = _launch(out, fixture_data_dir, sft_teacher_dir)
    log = _finish(proc)
    assert proc.returncode == 0, log[-4000:]
    return str(out / "run")


@pytest.mark.slow
@pytest.mark.parametrize("case", ["rollout", "write"])
def test_two_ranks_preempted_then_resumed_equal_the_uninterrupted_run(tmp_path, fixture_data_dir, sft_teacher_dir,
                                                                      uninterrupted, case):
    """rollout: SIGTERM reaches rank 1 only, inside step 3's rollout; both ranks finish step 3, write
    step_3 and exit 75. write: SIGUSR1 reaches rank 1 (waiting in the write's collective) and then
    SIGTERM rank 0, inside step_2's write; the write completes and both ranks stop after step 2,
    with no second checkpoint. The resumed run's metrics and step_4 weights equal the uninterrupted."""
    from distill.training.checkpoint import resumable

    proc = _launch(tmp_path, fixture_data_dir, sft_teacher_dir, case)
    paused = _wait_for(tmp_path / f"pause.{case}", proc)
    if case == "rollout":
        os.kill(paused, signal.SIGTERM)
    else:
        os.kill(_wait_for(tmp_path / "pid.1", proc), signal.SIGUSR1)
        os.kill(paused, signal.SIGTERM)
    (tmp_path / f"go.{case}").touch()
    log = _finish(proc)
    run_dir, stop = str(tmp_path / "run"), {"rollout": 3, "write": 2}[case]
    by = {"rollout": "SIGTERM on rank 1", "write": "SIGUSR1 on rank 1, SIGTERM on rank 0"}[case]
    assert proc.returncode != 0 and log.count("exitcode  : 75") == 2, log[-4000:]  # torchrun names each rank's status
    assert (f"preempted by {by}: stopped after step {stop} of 4 with the resumable checkpoint {run_dir}/step_{stop}; "
            f"resume with the same command plus --resume {run_dir}") in log, log[-4000:]
    assert log.count(f"saved {run_dir}/step_{stop}\n") == 1  # the write in flight completed; none written twice
    assert resumable(os.path.join(run_dir, f"step_{stop}"))
    assert sorted(n for n in os.listdir(run_dir) if n.startswith(("step_", "epoch_", ".step"))) == \
        sorted({"step_2", f"step_{stop}"})
    assert [r["step"] for r in _metrics(run_dir)] == list(range(1, stop + 1))
    proc = _launch(tmp_path, fixture_data_dir, sft_teacher_dir)
    log = _finish(proc)
    assert proc.returncode == 0, log[-4000:]
    assert f"resuming {run_dir}/step_{stop} at step {stop} of 4" in log
    assert _metrics(run_dir) == _metrics(uninterrupted)
    assert _same_weights(os.path.join(run_dir, "step_4"), os.path.join(uninterrupted, "step_4"))


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--worker":
        sys.path.insert(0, HERE)
        worker(*sys.argv[2:])
    else:
        raise SystemExit(__doc__)

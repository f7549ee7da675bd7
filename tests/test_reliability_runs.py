"""What owns a run directory and what a run may be pointed at: one process per run directory and
per pipeline folder (``RUN/.lock``), a checkpoint resumed only into its own run or an empty folder,
``--out`` never a checkpoint, and the limits (context length, output folder, episodes) checked
before any work (distill.training.run_dir, distill.training.trainer, distill.experiment.pipeline,
distill.evaluation.evaluate, distill.evaluation.closed_loop, planning_eval.files)."""
import dataclasses
import json
import os
import shutil
import subprocess
import sys

import pytest

from distill_helpers import tiny_cfg

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
ENV = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")


def _sft(out, data, steps=2, every=1):
    cfg = tiny_cfg("sft", data, out, model="tiny-student", steps=steps)
    return dataclasses.replace(cfg, checkpoint=dataclasses.replace(cfg.checkpoint, every_steps=every))


def _tree(path) -> dict:
    """Every file under ``path`` (the lock file aside) -> its bytes."""
    found = {}
    for base, dirs, files in os.walk(path):
        for n in files:
            p = os.path.join(base, n)
            if n != ".lock":
                with open(p, "rb") as f:
                    found[os.path.relpath(p, path)] = f.read()
    return found


def _hold_lock(path):
    """A child process that holds ``path``'s lock until its stdin closes."""
    code = ("import sys; from planning_eval.files import DirectoryLock; l = DirectoryLock(sys.argv[1]); "
            "print('held', flush=True); sys.stdin.read()")
    p = subprocess.Popen([sys.executable, "-c", code, str(path)], cwd=ROOT, env=dict(ENV, PYTHONPATH=ROOT),
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


# ---- one process per run directory ---------------------------------------------------------------
def test_a_second_run_started_during_a_checkpoint_write_is_refused(tmp_path, fixture_data_dir, monkeypatch):
    """While the first run has its step_1 checkpoint under a temporary name, a second train.py on
    the same --out (with --overwrite, the most destructive way in) is refused naming the first's
    pid; the first's temporary survives and the first run ends with all its checkpoints."""
    import distill.training.checkpoint as ck
    from distill.training.trainer import train

    out = tmp_path / "run"
    second = {}
    real = ck._fault_point

    def during_write(path, point):
        if point == "state" and os.path.basename(path) == "step_1" and not second:
            temps = [n for n in os.listdir(out) if n.startswith(".step_1.tmp-")]
            cmd = [sys.executable, "train.py", "--method", "sft", "--config", "tiny", "--model", "tiny-student",
                   "--data", fixture_data_dir, "--out", str(out), "--overwrite", "--train.max_steps=1",
                   "--model.device=cpu", "--log.tqdm=false"]
            p = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
            second.update(rc=p.returncode, err=p.stderr, temps=temps,
                          after=[n for n in os.listdir(out) if n.startswith(".step_1.tmp-")])
        real(path, point)

    monkeypatch.setattr(ck, "_fault_point", during_write)
    history = train(_sft(str(out), fixture_data_dir, steps=2))
    assert second["rc"] != 0
    assert f"is in use by pid {os.getpid()}" in second["err"], second["err"][-2000:]
    assert second["temps"] and second["after"] == second["temps"]  # the in-flight temporary was left alone
    assert [r["step"] for r in history] == [1, 2]
    assert sorted(n for n in os.listdir(out) if not n.startswith(".")) == [
        "metrics.jsonl", "run_config.json", "step_1", "step_2", "tokenizer"]
    with open(out / "metrics.jsonl") as f:
        assert [json.loads(line)["step"] for line in f] == [1, 2]


def test_the_lock_is_held_for_the_run_and_released_after(tmp_path, fixture_data_dir):
    from distill.training.trainer import train

    out = tmp_path / "run"
    out.mkdir()
    holder = _hold_lock(out)
    try:
        with pytest.raises(RuntimeError, match=rf"the run directory {out} is in use by pid {holder.pid}"):
            train(_sft(str(out), fixture_data_dir, steps=1))
        assert _tree(out) == {}  # nothing written or removed
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    train(_sft(str(out), fixture_data_dir, steps=1))  # the holder is gone: the run starts
    train(_sft(str(out), fixture_data_dir, steps=1), overwrite=True)  # and this process let go at its end


def test_a_pipeline_folder_is_locked_and_its_recipe_record_waits_for_the_reuse_checks(tmp_path):
    from distill.experiment.pipeline import RECIPES, run_pipeline

    out = tmp_path / "pipe"
    smoke = RECIPES["smoke"]
    run_pipeline(smoke, out, stop_after="data", log=lambda *_: None)
    before = _tree(out)
    other = dataclasses.replace(smoke, name="other", num_train=smoke.num_train + 1)
    with pytest.raises(ValueError, match=r"stages/data\.json: stage 'data' in this folder ran with recipe 'smoke'"):
        run_pipeline(other, out, stop_after="data", log=lambda *_: None)
    assert _tree(out) == before  # recipe.json still the smoke recipe's
    holder = _hold_lock(out)
    try:
        with pytest.raises(RuntimeError, match=rf"the pipeline folder {out} is in use by pid {holder.pid}"):
            run_pipeline(smoke, out, stop_after="data", log=lambda *_: None)
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
    assert _tree(out) == before


# ---- a checkpoint cannot be pointed at the wrong run ---------------------------------------------
@pytest.fixture(scope="module")
def run_a(tmp_path_factory, fixture_data_dir):
    """A 4-step SFT run with a checkpoint every step."""
    from distill.training.trainer import train

    out = str(tmp_path_factory.mktemp("ra") / "RA")
    train(_sft(out, fixture_data_dir, steps=4))
    return out


def test_resuming_a_checkpoint_into_another_run_is_refused(tmp_path, fixture_data_dir, run_a):
    from distill.training.trainer import train

    rb = str(tmp_path / "RB")
    train(_sft(rb, fixture_data_dir, steps=3))
    before = _tree(rb)
    ckpt = os.path.join(run_a, "step_2")
    with pytest.raises(ValueError, match=rf"--resume {ckpt} belongs to the run {run_a}, but --out {rb} holds another "
                                         r"run \(step_1, step_2, step_3, metrics\.jsonl\)"):
        train(_sft(rb, fixture_data_dir, steps=4), resume=ckpt)
    assert _tree(rb) == before


def test_a_checkpoint_branches_into_an_empty_folder_with_its_runs_metrics(tmp_path, fixture_data_dir, run_a):
    from distill.training.trainer import train

    branch = str(tmp_path / "branch")
    history = train(_sft(branch, fixture_data_dir, steps=4), resume=os.path.join(run_a, "step_2"))
    assert [r["step"] for r in history] == [3, 4]
    with open(os.path.join(run_a, "metrics.jsonl")) as f:
        a = [json.loads(line) for line in f]
    with open(os.path.join(branch, "metrics.jsonl")) as f:
        b = [json.loads(line) for line in f]
    assert [r["step"] for r in b] == [1, 2, 3, 4] and b[:2] == a[:2]
    assert [r["loss"] for r in b[2:]] == pytest.approx([r["loss"] for r in a[2:]], rel=1e-6)


@pytest.mark.parametrize("inside", [False, True])
def test_out_inside_a_checkpoint_directory_is_refused(tmp_path, fixture_data_dir, run_a, inside):
    from distill.training.trainer import train

    ckpt = os.path.join(run_a, "step_4")
    before = _tree(ckpt)
    out = os.path.join(ckpt, "sub") if inside else ckpt
    with pytest.raises(ValueError, match=r"--out .*step_4(/sub)? (is|lies inside .*step_4, which is) a checkpoint or "
                                         r"model directory \(it holds checkpoint\.json\)"):
        train(_sft(out, fixture_data_dir, steps=4), resume=ckpt)
    assert _tree(ckpt) == before and not os.path.exists(os.path.join(ckpt, ".lock"))
    assert not os.path.exists(os.path.join(ckpt, "sub"))


def test_overwrite_over_a_symlinked_checkpoint_removes_the_link_and_names_it(tmp_path, fixture_data_dir, run_a,
                                                                            capsys):
    from distill.training.trainer import train

    rb = tmp_path / "RB"
    rb.mkdir()
    target = os.path.join(run_a, "step_1")
    before = _tree(target)
    os.symlink(target, rb / "step_9")
    train(_sft(str(rb), fixture_data_dir, steps=1), overwrite=True)
    assert f"--overwrite: removed {rb / 'step_9'}, a symbolic link to {target} (the target is kept)" \
        in capsys.readouterr().out
    assert not os.path.lexists(rb / "step_9") and _tree(target) == before


# ---- limits before work ------------------------------------------------------------------------
def _no_model_load(monkeypatch):
    from distill.qwen3.model import CausalLM

    def refuse(*a, **k):
        raise AssertionError("the model was loaded before the limits were checked")
    monkeypatch.setattr(CausalLM, "from_pretrained", classmethod(lambda cls, *a, **k: refuse()))


def _short_context_copy(src: str, dst, positions: int) -> str:
    shutil.copytree(src, dst)
    fn = os.path.join(dst, "config.json")
    with open(fn) as f:
        config = json.load(f)
    config["max_position_embeddings"] = positions
    with open(fn, "w") as f:
        json.dump(config, f)
    return str(dst)


def test_a_training_row_past_the_models_positions_is_refused_before_anything(tmp_path, fixture_data_dir,
                                                                            sft_teacher_dir):
    from distill.training.trainer import train

    out = tmp_path / "run"
    cfg = tiny_cfg("gkd", fixture_data_dir, str(out), teacher=sft_teacher_dir)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, max_prompt_tokens=4000),
                              sampling=dataclasses.replace(cfg.sampling, max_new_tokens=300))
    with pytest.raises(ValueError, match=r"a training row may be 4300 tokens long \(data\.max_prompt_tokens=4000 \+ "
                                         r"sampling\.max_new_tokens=300\), more than the student's "
                                         r"max_position_embeddings=4096 \(model preset 'tiny-student'\)"):
        train(cfg)
    assert not out.exists()
    short = _short_context_copy(sft_teacher_dir, tmp_path / "teacher", 256)
    cfg = dataclasses.replace(tiny_cfg("gkd", fixture_data_dir, str(out), teacher=short),
                              data=dataclasses.replace(cfg.data, max_prompt_tokens=200))
    with pytest.raises(ValueError, match=r"more than the teacher's max_position_embeddings=256 \(.*teacher/config"):
        train(cfg)
    assert not out.exists()


def test_eval_generate_checks_context_and_output_folder_before_the_model_loads(tmp_path, fixture_data_dir,
                                                                               sft_teacher_dir, monkeypatch):
    from distill.evaluation.evaluate import evaluate_checkpoint
    from planning_eval import synthetic

    data = tmp_path / "data"
    synthetic.write_dataset(data, 4, 4, 0, num_test=0, max_objects=4)
    short = _short_context_copy(sft_teacher_dir, tmp_path / "short", 128)
    _no_model_load(monkeypatch)
    with pytest.raises(ValueError, match=r"val\.json: frame \w+ has \d+ tokens: with max_new_tokens=512 .* more than "
                                         r"the model's max_position_embeddings=128 \(.*short/config\.json\)"):
        evaluate_checkpoint(short, data, "val", tmp_path / "out")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(NotADirectoryError, match=rf"--out {blocker}: exists and is not a directory"):
        evaluate_checkpoint(sft_teacher_dir, data, "val", blocker)
    with pytest.raises(PermissionError, match=r"--out .*a_file/sub: cannot write there"):
        evaluate_checkpoint(sft_teacher_dir, data, "val", blocker / "sub")


def test_closed_loop_checks_output_episodes_and_context_before_simulating(tmp_path, sft_teacher_dir, monkeypatch):
    import distill.evaluation.closed_loop as dcl

    blocker = tmp_path / "a_file"
    blocker.write_text("x")

    def no_episodes(*a, **k):
        raise AssertionError("episodes were generated before the limits were checked")
    monkeypatch.setattr(dcl, "generate_episodes", no_episodes)
    with pytest.raises(NotADirectoryError, match="exists and is not a directory"):
        dcl.closed_loop(out=blocker, baseline="constant_velocity", episodes=2)
    with pytest.raises(MemoryError, match=r"--episodes 100000000 of 8 s need about \d+\.\d GiB"):
        dcl.closed_loop(out=tmp_path / "cl", baseline="constant_velocity", episodes=10 ** 8)
    with pytest.raises(MemoryError, match=r"more than the 1\.0 GiB available"):
        dcl.check_episode_memory(1000, 8.0, available=1024 ** 3)
    dcl.check_episode_memory(100, 8.0, available=1024 ** 3)
    monkeypatch.undo()
    _no_model_load(monkeypatch)
    short = _short_context_copy(sft_teacher_dir, tmp_path / "short", 128)
    with pytest.raises(ValueError, match=r"episode \d+'s first prompt has \d+ tokens: with max_new_tokens=512 .* "
                                         r"max_position_embeddings=128"):
        dcl.closed_loop(out=tmp_path / "cl", checkpoint=short, episodes=2)

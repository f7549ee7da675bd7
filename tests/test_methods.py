"""The method table is the one place a method is defined: an entry registered in
``distill.training.methods.METHODS`` (here a toy word-level KD: forward KL against the teacher on the
dataset answers, no sampling) is accepted by the config, the presets, ``train.py``, the dry run and
a one-step tiny training run, with no other code changed."""
import math

import pytest

import losses
import train as train_script
from distill.training import methods
from distill.training.config import RunConfig
from distill.training.dryrun import estimate
from distill.training.presets import build_preset, tiny
from distill.training.run_setup import load_teacher
from distill.training.trainer import train
from distill_helpers import tiny_cfg


def _forward_kl(x: methods.LossInputs, cfg):
    loss, met = losses.fused_linear_jsd(x.student_hidden, x.student_weight, x.teacher_hidden, x.teacher_weight,
                                        x.mask, beta=0.0, tokens=x.targets, num_tokens=x.num_tokens,
                                        chunk_size=x.chunk_size, weights=x.weights, return_metrics=True)
    return loss, {"entropy": met["student_entropy"], "kl_estimate": met["kl_estimate"]}


@pytest.fixture
def kd(monkeypatch):
    entry = methods.Method("kd", needs_teacher=True, on_policy="never", loss=_forward_kl, loss_buffers=9,
                           doc="forward KL(T||S) on the dataset answers (word-level KD)")
    monkeypatch.setitem(methods.METHODS, "kd", entry)
    return entry


def test_a_new_entry_is_a_valid_method_everywhere(kd):
    assert RunConfig(method="kd").method == "kd"
    cfg = tiny("kd", teacher="tiny-teacher")
    assert (cfg.train.lr, cfg.sampling.temperature) == (kd.tiny_lr, kd.sampling_temperature)
    assert build_preset("tiny", "kd", student="tiny-student", teacher="/t").model.teacher == "/t"
    with pytest.raises(ValueError, match="method 'kd' has no paper setting"):
        build_preset("paper", "kd")
    with pytest.raises(ValueError, match="--config paper_gkd is for method 'gkd', not 'kd'"):
        build_preset("paper_gkd", "kd")
    with pytest.raises(ValueError, match="model.teacher is empty: gkd and rl and kd need --teacher"):
        load_teacher(tiny("kd"), None, None)
    parsed, _ = train_script.parse_args(["--method", "kd", "--model", "tiny-student", "--teacher", "tiny-teacher",
                                         "--dry-run"])
    assert parsed.method == "kd"


def test_the_dry_run_plans_a_new_entry_from_its_fields(kd):
    est = estimate(tiny("kd", teacher="tiny-teacher"), world_size=1, device="cpu", vocab_size=1024)
    assert est["method"] == "kd" and est["teacher_params"] > 0
    assert "teacher_hidden_states" in est["memory_gib"]
    assert not any(k.startswith("rollout_") for k in est["memory_gib"])  # on_policy="never": no rollout
    sft = estimate(tiny("sft"), world_size=1, device="cpu", vocab_size=1024)
    assert est["supervised_rows"] == sft["supervised_rows"]  # dataset answers, as SFT


def test_a_new_entry_trains_one_step(kd, fixture_data_dir, sft_teacher_dir, tmp_path):
    history = train(tiny_cfg("kd", fixture_data_dir, str(tmp_path / "kd"), teacher=sft_teacher_dir, steps=1))
    assert len(history) == 1 and history[0]["on_policy"] == 0.0
    assert math.isfinite(history[0]["loss"]) and history[0]["loss"] > 0 and history[0]["kl_estimate"] != 0.0
    assert (tmp_path / "kd" / "step_1" / "model.safetensors").is_file()

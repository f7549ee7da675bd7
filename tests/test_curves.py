"""Live curves (distill.training.curves, ``train.tensorboard``): rank 0 writes every number of each
metrics.jsonl record as a TensorBoard scalar to RUN/tb/; without the tensorboard package the run
says so once and completes. The package is not needed: a fake ``torch.utils.tensorboard`` records
what the writer is given."""
import dataclasses
import json
import os
import sys
import types

from distill_helpers import tiny_cfg


class FakeWriter:
    """Records ``SummaryWriter``'s arguments and calls."""

    made: list = []

    def __init__(self, **kwargs):
        self.kwargs, self.scalars, self.closed = kwargs, [], False
        FakeWriter.made.append(self)

    def add_scalar(self, tag, value, global_step):
        self.scalars.append((tag, value, global_step))

    def close(self):
        self.closed = True


def _fake_tensorboard(monkeypatch):
    FakeWriter.made = []
    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = FakeWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)


def _cfg(data, out, tensorboard=True):
    cfg = tiny_cfg("sft", data, out, model="tiny-student", steps=2)
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, tensorboard=tensorboard))


def test_every_number_of_metrics_jsonl_becomes_a_scalar_in_run_tb(tmp_path, monkeypatch, fixture_data_dir):
    from distill.training.trainer import train

    _fake_tensorboard(monkeypatch)
    out = str(tmp_path / "run")
    train(_cfg(fixture_data_dir, out))
    [writer] = FakeWriter.made
    assert writer.kwargs["log_dir"] == os.path.join(out, "tb") and writer.kwargs["purge_step"] == 1
    with open(os.path.join(out, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    expected = [(k, v, r["step"]) for r in records for k, v in r.items()
                if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool)]
    assert writer.scalars == expected and writer.closed
    names = {tag for tag, _, _ in writer.scalars}
    assert {"loss", "grad_norm", "lr", "kl_estimate", "entropy", "t_rollout", "t_step", "tokens_per_s"} <= names
    assert "logprob_gap_mean" not in names  # None in an SFT run: no on-policy tokens


def test_off_by_default_and_a_resumed_run_hides_the_steps_it_trains_again(tmp_path, monkeypatch, fixture_data_dir):
    from distill.training.curves import open_curves
    from distill.training.trainer import train

    _fake_tensorboard(monkeypatch)
    train(_cfg(fixture_data_dir, str(tmp_path / "run"), tensorboard=False))
    assert FakeWriter.made == []
    open_curves(str(tmp_path / "run"), 3).add({"step": 4, "loss": 1.5, "on": True, "gap": None})
    assert FakeWriter.made[0].kwargs["purge_step"] == 4 and FakeWriter.made[0].scalars == [("loss", 1.5, 4)]


def test_without_tensorboard_the_run_says_so_once_and_completes(tmp_path, monkeypatch, capsys, fixture_data_dir):
    from distill.training.trainer import train

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails, installed or not
    out = str(tmp_path / "run")
    history = train(_cfg(fixture_data_dir, out))
    assert [r["step"] for r in history] == [1, 2]
    log = capsys.readouterr().out
    assert log.count("train.tensorboard=true, but TensorBoard is not available") == 1
    assert "the run goes on" in log and not os.path.exists(os.path.join(out, "tb"))
    assert os.path.isdir(os.path.join(out, "step_2"))

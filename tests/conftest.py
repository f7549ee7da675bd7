"""Shared pytest setup: GPU-marked tests skip without CUDA; threads kept small on a 2-core CPU;
the session-wide data directories and the tiny SFT teacher (built once per session, see
tests/distill_helpers.py for the plain functions behind them)."""
import os

import pytest

from distill_helpers import sft_teacher_path, train_sft_teacher, write_fixture_data, write_synthetic_data

os.environ.setdefault("OMP_NUM_THREADS", "2")


def pytest_collection_modifyitems(config, items):
    import torch

    if torch.cuda.is_available():
        return
    skip_gpu = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip_gpu)


@pytest.fixture(scope="session")
def fixture_data_dir(tmp_path_factory) -> str:
    """``write_fixture_data``'s train.json / val.json (16 + 8 GPT-Driver-style records, seed 0)."""
    return write_fixture_data(tmp_path_factory.mktemp("dd_data"))


@pytest.fixture(scope="session")
def synthetic_data_dir(tmp_path_factory) -> str:
    """``write_synthetic_data``'s planning_eval.synthetic directory (16 + 8 frames, seed 0)."""
    return write_synthetic_data(tmp_path_factory.mktemp("dd_syn"))


@pytest.fixture(scope="session")
def sft_run_result(tmp_path_factory, fixture_data_dir):
    """``train_sft_teacher`` on ``fixture_data_dir``: a ``TinyRun`` (history, run dir), trained once
    per session; its checkpoints step_2, step_4 (= epoch_1) are read by several modules."""
    return train_sft_teacher(fixture_data_dir, str(tmp_path_factory.mktemp("dd_teacher")))


@pytest.fixture(scope="session")
def sft_teacher_dir(sft_run_result) -> str:
    """The GKD / RL teacher of the tests: ``sft_run_result``'s epoch_1 checkpoint."""
    return sft_teacher_path(sft_run_result.out)

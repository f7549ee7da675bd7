"""bench/gpu_check.py (the GPU acceptance check) on the CPU: ``--quick`` runs every section's CPU
path (the CUDA-only sections skip with their reason after running their tiny stand-ins) and
writes the JSON and the markdown table; the JSON is also the last line printed."""
import importlib.util
import json
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "bench", "gpu_check.py")
STATUS = re.compile(r"^(ok|skipped: .+|failed: .+)$")


@pytest.fixture(scope="module")
def gpu_check():
    """The script as a module (its sys.path edits undone)."""
    saved = list(sys.path)
    try:
        spec = importlib.util.spec_from_file_location("gpu_check_under_test", SCRIPT)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path[:] = saved
    return mod


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_check")
    # CUDA hidden: the CPU path on every machine (on a GPU the full check runs for minutes)
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="", OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    p = subprocess.run([sys.executable, SCRIPT, "--out", str(out), "--quick"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return out, p.stdout


def test_quick_cpu_run_writes_every_section(quick_run, gpu_check):
    out, stdout = quick_run
    with open(out / "gpu_check.json") as f:
        result = json.load(f)
    last = json.loads(stdout.strip().splitlines()[-1])  # the bench convention: one JSON line last
    assert last["sections"].keys() == result["sections"].keys()
    assert last["ok"] is result["ok"] is True
    assert result["bench"] == "gpu_check" and result["quick"] is True and result["device"]["cuda"] is False
    assert list(result["sections"]) == list(gpu_check.SECTIONS)
    for name, sec in result["sections"].items():
        assert STATUS.match(sec["status"]), (name, sec["status"])
        assert not sec["status"].startswith("failed"), (name, sec.get("traceback"))
    for name in gpu_check.CUDA_ONLY:
        assert result["sections"][name]["status"].startswith("skipped: no CUDA"), name
    assert result["sections"]["smoke"]["status"] == "skipped: --quick"

    # the stand-ins ran: their code paths are the GPU ones at toy shapes
    g1, g2, g3 = (result["sections"][k] for k in ("G1", "G2", "G3"))
    assert g1["standin"] == g2["standin"] == g3["standin"] == "ok"
    assert g1["rows_identical_to_hf"] == g1["batch"] and g1["eager_tok_s"] > 0 and g1["hf_sdpa_tok_s"] > 0
    assert g2["standin_loss_rel_diff"] <= 1e-5 and g2["standin_grad_max_abs_diff"] <= 1e-5
    assert g3["steps"] == 1 and len(g3["steps_logged"]) == 1
    assert all(g3["steps_logged"][0][k] > 0 for k in ("t_rollout", "t_teacher", "t_student", "t_step"))
    assert g3["prompt_tokens_max"] <= g3["prompt_tokens_target"] <= g3["prompt_tokens_min"] + 8  # padded
    assert g3["dryrun_total_gib"] > 0 and g3["micro_batch"] * g3["grad_accum"] == g3["batch_size"] == 8
    assert not (out / "g3" / "teacher").exists()  # the checkpoint is removed after the step

    md = (out / "gpu_check.md").read_text()
    for name in gpu_check.SECTIONS:
        assert f"## {name}: " in md
    assert "| figure | value | target |" in md


def test_pytest_summary_and_known_peaks(gpu_check):
    out = "....\n===== 6 passed, 301 deselected in 12.31s =====\n"
    assert gpu_check.pytest_summary(out) == "6 passed, 301 deselected in 12.31s"
    assert gpu_check.pytest_summary("x\n1 failed, 2 passed in 3s\n\n") == "1 failed, 2 passed in 3s"
    assert gpu_check.peak_tbps("NVIDIA H100 80GB HBM3") == 3.35
    assert gpu_check.peak_tbps("NVIDIA H200") == 4.8
    assert gpu_check.peak_tbps("NVIDIA A100-SXM4-80GB") == 2.0
    assert gpu_check.peak_tbps("NVIDIA H100 PCIe") is None and gpu_check.peak_tbps("NVIDIA L4") is None


def test_random_model_in_bf16(gpu_check):
    import torch

    model = gpu_check.random_model("tiny-student", 256, "cpu", torch.bfloat16, seed=0)
    assert {p.dtype for p in model.parameters()} == {torch.bfloat16}
    assert model.inv_freq.dtype == torch.float32 and torch.get_default_dtype() == torch.float32

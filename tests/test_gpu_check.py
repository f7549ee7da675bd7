"""bench/gpu_check.py (the GPU acceptance check) on the CPU: ``--quick`` runs every section's CPU
path in its own child process, offline (pip's index disabled), the CUDA-only sections skipping with
their reason after running their tiny stand-ins, and writes the JSON and the markdown table; the JSON
is also the last line printed. A section that crashes or hangs, or a module that is missing, costs
that section alone."""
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
        sys.modules[spec.name] = mod  # dataclasses resolve the module's annotations through sys.modules
        spec.loader.exec_module(mod)
    finally:
        sys.path[:] = saved
    return mod


def run_check(out, *args, env=None, expect_rc=0):
    """The entry point in a child process, offline: CUDA hidden (the CPU path on every machine), pip's index
    disabled and pointed at a closed port, no wheels folder; returns (the JSON, stdout)."""
    base = {k: v for k, v in os.environ.items() if k != "GPU_CHECK_FAULT"}
    env = dict(base, CUDA_VISIBLE_DEVICES="", OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE",
               PIP_NO_INDEX="1", PIP_INDEX_URL="http://127.0.0.1:9/", **(env or {}))
    p = subprocess.run([sys.executable, SCRIPT, "--out", str(out), "--quick", "--wheels", str(out / "no_wheels"),
                        *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == expect_rc, p.stdout[-3000:] + p.stderr[-3000:]
    with open(out / "gpu_check.json") as f:
        return json.load(f), p.stdout


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_check")
    return out, run_check(out)[1]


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
    assert list(g1["batches"]) == ["8", "64"]
    b8, b64 = g1["batches"]["8"], g1["batches"]["64"]
    assert b8["rows_identical_to_hf"] == 8 and b8["eager_tok_s"] > 0 and b8["hf_sdpa_tok_s"] > 0
    assert b64["eager_tok_s"] > 0 and "hf_sdpa_tok_s" not in b64
    # the eager step reads the filled slots at the mean step: the prompt block plus half the new tokens
    assert b8["eager_kv_slots_read"] == b8["prompt_tokens_max"] + g1["new_tokens"] / 2
    assert b8["eager_bytes_per_step"] == g1["weight_bytes"] + 8 * g1["kv_bytes_per_token"] * b8["eager_kv_slots_read"]
    assert g2["standin_loss_rel_diff"] <= 1e-5 and g2["standin_grad_max_abs_diff"] <= 1e-5
    assert g3["steps"] == 1 and len(g3["steps_logged"]) == 1
    assert all(g3["steps_logged"][0][k] > 0 for k in ("t_rollout", "t_teacher", "t_student", "t_step"))
    assert g3["prompt_tokens_max"] <= g3["prompt_tokens_target"] <= g3["prompt_tokens_min"] + 8  # padded
    assert g3["dryrun_total_gib"] > 0 and g3["micro_batch"] * g3["grad_accum"] == g3["batch_size"] == 8
    assert not (out / "g3" / "teacher").exists()  # the checkpoint is removed after the step
    assert g3["pytorch_cuda_alloc_conf"] == os.environ.get("PYTORCH_CUDA_ALLOC_CONF", "expandable_segments:True")

    # what ran: versions, modules, the SDPA choice of every attention path (on the CPU at toy shapes)
    dev = result["device"]
    assert dev["torch"] and dev["cudnn"] is None and dev["driver"] is None and dev["device_name"] == "cpu"
    assert all("version" in m for m in result["modules"].values()), result["modules"]
    assert set(result["sdpa"]) == {"prefill_masked", "decode_graph_masked", "decode_eager_masked",
                                   "train_causal_gqa", "teacher_causal_gqa"}
    assert all("math" in r["accepts"] for r in result["sdpa"].values())
    assert result["offline_env"]["HF_HUB_OFFLINE"] == "1" and result["wheels"]["found"] == 0
    for name in ("G1", "G3", "G2"):
        sec = result["sections"][name]
        assert sec["exit_code"] == 0 and sec["pid"] > 0 and os.path.isfile(sec["log"])

    md = (out / "gpu_check.md").read_text()
    for name in gpu_check.SECTIONS:
        assert f"## {name}: " in md
    assert "| figure | value | target |" in md and "| attention path | auto | accepted by |" in md


def test_a_crash_and_a_hang_cost_their_sections_alone(tmp_path):
    """G3's child exits at once (``os._exit``), G2's hangs past its 4 s timeout: G1 before them keeps its
    result, G3's crash does not stop G2 from starting in a fresh process, and each failure keeps its output."""
    result, stdout = run_check(tmp_path, "--sections", "G1,G3,G2", "--timeout", "G2=4",
                               env={"GPU_CHECK_FAULT": "G3:exit,G2:hang"}, expect_rc=1)
    secs = result["sections"]
    assert secs["G1"]["standin"] == "ok" and secs["G1"]["status"].startswith("skipped: no CUDA")
    assert secs["G3"]["status"].startswith("failed: exit code 3, no result written"), secs["G3"]["status"]
    assert any("G3: exit" in ln for ln in secs["G3"]["output_tail"])
    assert secs["G2"]["status"].startswith("failed: timed out after 4 s"), secs["G2"]["status"]
    assert any("G2: hang" in ln for ln in secs["G2"]["output_tail"]) and secs["G2"]["wall_s"] < 30
    assert secs["gpu_tests"]["status"] == secs["smoke"]["status"] == "skipped: not in --sections"
    assert result["finished"] is True and result["ok"] is False
    assert json.loads(stdout.strip().splitlines()[-1])["sections"]["G3"]["status"] == secs["G3"]["status"]


def test_a_missing_module_skips_only_the_sections_that_need_it(tmp_path):
    """shapely hidden in every child (a sitecustomize sets ``sys.modules["shapely"] = None``), no wheel for it:
    the smoke pipeline (scoring, closed loop) is skipped naming it; G2 still runs."""
    shim = tmp_path / "shim"
    shim.mkdir()
    (shim / "sitecustomize.py").write_text("import sys\nsys.modules['shapely'] = None\n")
    pythonpath = os.pathsep.join(p for p in (str(shim), os.environ.get("PYTHONPATH")) if p)
    result, _ = run_check(tmp_path, "--sections", "G2,smoke", env={"PYTHONPATH": pythonpath})
    assert "error" in result["modules"]["shapely"] and "version" in result["modules"]["numpy"]
    assert result["sections"]["smoke"]["status"].startswith("skipped: needs shapely"), result["sections"]["smoke"]
    assert result["sections"]["G2"]["standin"] == "ok"
    assert result["sections"]["G1"]["status"] == "skipped: not in --sections"


def test_project_imports_without_shapely(tmp_path):
    """shapely is imported only where boxes are intersected: the packages, the pipeline and eval.py import
    without it."""
    code = ("import sys; sys.modules['shapely'] = None\n"
            "import planning_eval, planning_eval.metrics, planning_eval.closed_loop, planning_eval.collision\n"
            "import distill.experiment.pipeline, distill.experiment.report, distill.training.trainer, eval\n"
            "assert sys.modules['shapely'] is None\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]


def test_wheels_install_offline_only_what_is_missing(tmp_path, gpu_check):
    """A wheel of a distribution this environment lacks is installed into the site folder (pip, no index) and
    imports from there; one of a distribution it has (pytest) is left out; a bad file name is an error."""
    wheels, site = tmp_path / "wheels", tmp_path / "site"
    wheels.mkdir()
    _write_wheel(wheels / "gpu_check_probe_dist-1.0-py3-none-any.whl", "gpu_check_probe_dist", "1.0",
                 {"gpu_check_probe_mod.py": "VALUE = 42\n"})
    _write_wheel(wheels / "pytest-0.0.1-py3-none-any.whl", "pytest", "0.0.1", {"pytest_fake.py": ""})
    env_saved = os.environ.get("PIP_NO_INDEX")
    res = gpu_check.install_wheels(str(wheels), str(site))
    assert os.environ.get("PIP_NO_INDEX") == env_saved
    assert res["installed"] == ["gpu_check_probe_dist-1.0-py3-none-any.whl"], res
    assert list(res["present"]) == ["pytest-0.0.1-py3-none-any.whl"]
    assert not (site / "pytest_fake.py").exists()
    p = subprocess.run([sys.executable, "-c", "import gpu_check_probe_mod as m; print(m.VALUE)"], capture_output=True,
                       text=True, env=dict(os.environ, PYTHONPATH=str(site)), timeout=60)
    assert p.stdout.strip() == "42", p.stderr
    assert gpu_check.install_wheels(str(wheels), str(site))["method"] == "already in site"  # not reinstalled
    with pytest.raises(ValueError, match="not a wheel file name"):
        gpu_check.wheel_dist("notawheel.whl")
    assert gpu_check.wheel_dist("Typing_Extensions-4.0-py3-none-any.whl") == "typing-extensions"


def _write_wheel(path, name, version, files):
    """A minimal valid wheel (PEP 427): the files, then METADATA, WHEEL and RECORD in its .dist-info."""
    import base64
    import hashlib
    import zipfile

    info = f"{name}-{version}.dist-info"
    entries = dict(files)
    entries[f"{info}/METADATA"] = f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n"
    entries[f"{info}/WHEEL"] = "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
    record = []
    for fn, text in entries.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=").decode()
        record.append(f"{fn},sha256={digest},{len(text.encode())}")
    record.append(f"{info}/RECORD,,")
    entries[f"{info}/RECORD"] = "\n".join(record) + "\n"
    with zipfile.ZipFile(path, "w") as z:
        for fn, text in entries.items():
            z.writestr(fn, text)


def test_make_gpu_check_installs_nothing():
    """The node-side target runs the check straight from the tree: no ``install`` prerequisite, no pip."""
    p = subprocess.run(["make", "-n", "gpu-check"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "bench/gpu_check.py" in p.stdout and "pip" not in p.stdout, p.stdout


def test_bad_options_are_named(gpu_check):
    with pytest.raises(ValueError, match="G9=5"):
        gpu_check.parse_timeouts("G1=5,G9=5")
    with pytest.raises(ValueError, match="G2:explode"):
        gpu_check.parse_faults("G2:explode")
    assert gpu_check.parse_timeouts("G1=5, G3=7.5") == {"G1": 5.0, "G3": 7.5}
    with pytest.raises(ValueError, match="--sdpa-backend"):
        gpu_check.apply_sdpa_backend("fastest")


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

"""GPU acceptance check: what the first hour on a GPU machine must learn, in one command (docs/benchmarks.md G1-G3).

    python bench/gpu_check.py --out runs/gpu_check             # make gpu-check; ~6 min on one H100 / H200
    python bench/gpu_check.py --out /tmp/gc --quick            # CPU: the code paths at toy sizes, ~16 s
    python bench/gpu_check.py --out DIR --sections G1,G2       # a subset (rerun one section)
    python bench/gpu_check.py --out DIR --sdpa-backend efficient   # every child with that SDPA kernel pinned

Offline by design: it installs nothing from an index and downloads nothing; it runs from the repository tree
(no ``pip install -e``) on the node's own torch (>= 2.6, any CUDA build) with ``HF_HUB_OFFLINE=1`` set for
itself and its children. Distributions the node lacks travel as wheels (``bench/gpu_wheels.sh``, run where there
is network, writes ``gpu_wheels/``): the wheels of distributions not installed on the node are installed with
``pip install --no-index --no-deps --target DIR/site`` (or unpacked, without pip), and DIR/site and the tree
go on ``sys.path`` and on the children's ``PYTHONPATH``. A module still missing then (``MODULES``: shapely, tqdm,
safetensors, tokenizers, transformers, numpy, pytest) skips the sections that need it ("skipped: needs shapely").

Nothing finished is lost: each section runs in its own child process (``--section-child NAME``) with its own
timeout, so a sticky CUDA error, a crash or a hang ends that section alone ("failed: ..." with the last lines
of its output kept) and the next one starts in a fresh process; the parent never initialises CUDA.
DIR/gpu_check.json and DIR/gpu_check.md are rewritten atomically before the first section and after every
one (each child's full output: DIR/logs/NAME.log). The check has a wall budget (``--budget-s``, 360 s): a
section starts only if its estimated cost (``SECTIONS_SPEC``: seconds on one H100, estimates) fits in what is left
("skipped: budget: needs ~X s, Y s left"), and its timeout is cut to what is left.

First a child probes the environment: torch, CUDA, cuDNN and driver versions, the GPU (name, memory, SMs), the
modules above, and for each attention path of the project at its exact shapes (``SDPA_PATHS``) the SDPA
backend torch picks and the backends that accept it. Then the sections, most informative first:
  G1         the sampler at the Qwen3-1.7B shape (``distill.training.presets.model_preset("qwen3-1.7b")``, random
             weights, bf16) at batch 8 and 64: ragged 896-1,024-token prompts, 256 new greedy tokens (the graph
             step's cache is ``rollout.cache_bucket(P + 256)`` = 1,280 slots, the ~1.3k context of G1), through
             ``rollout.generate`` with ``cuda_graph=True`` and ``False``: tokens/s, the decode step ((full -
             prefill-only) / 255) and its memory bandwidth (bytes read per step / step time) against the
             device's peak (``KNOWN_PEAKS`` by name; unknown: bytes/s only). Bytes read: the weights (an untied
             embedding is gathered, not read) plus the K/V the step attends over: every slot of the static
             cache for the graph step (it reads all of them, masked), the filled slots at the mean context
             (P + 128) for the eager one. At batch 8 also HF ``generate`` (sdpa) on the same weights, loaded
             from a saved checkpoint directory as bench/eval_generate.py loads it. Without CUDA: the same
             measurement at the tiny-student shape on the CPU for a few tokens (code path only).
  G3         one GKD step at the paper's shapes on one GPU, random weights: student ``qwen3-1.7b``, teacher
             ``qwen3-8b`` bf16 written as an HF checkpoint directory (with a BPE trained on synthetic scenes),
             prompts padded to ~1,024 tokens, 512 new tokens, the ``paper_gkd`` config (batch 8 = micro-batch 2
             x accumulation 4 on one GPU, every row on-policy by default: ``--g3-lmbda``), ``--g3-steps`` steps of
             the trainer's own phases (``distill.training.trainer.setup`` / ``train_step`` / ``log_step``). Runs with
             ``PYTORCH_CUDA_ALLOC_CONF=expandable_segments:True`` (unless the caller set one). Skipped before it
             allocates when ``distill.training.dryrun.estimate``'s plan less its CUDA-context line exceeds the free
             memory (``torch.cuda.mem_get_info``), or the disk cannot take the teacher. Figures: the phase times
             of metrics.jsonl and peak allocated / (plan - context line): ``max_memory_allocated`` never counts
             the context. Without CUDA: 1 step at the tiny presets' shapes (the paper-shape figures skipped).
  gpu_tests  ``pytest -q -m gpu tests`` in its child (the SDPA pin applies): its counts and exit code. After G1
             and G3: those measure what nothing else can; the tests pin down, at small shapes, which of the same
             paths (graph decode, bf16 training, the fused loss, the memory plan) is wrong when one fails.
             Skipped without CUDA (every gpu test would skip).
  G2         peak extra memory (``torch.cuda.max_memory_allocated`` over one forward + backward, minus the
             inputs) of ``losses.fused_linear_jsd`` against ``losses.generalized_jsd`` on ``hidden @
             weight.T`` at V = 151,936, bf16, student hidden 2,048, teacher hidden 4,096: at a few hundred
             tokens (both variants, their losses compared) and at G2's own shape, 8 x 1,536 tokens (the fused
             loss against its 3 GB target; the plain one attempted, an out-of-memory recorded as such).
             Without CUDA: skipped, and a tiny fp32 check that the two losses and their gradients agree.
  smoke      ``distill.experiment.pipeline.run_pipeline(RECIPES["smoke"], DIR/smoke)`` on the available device (a
             fresh folder each time; ~30 s on a 2-core CPU); needs shapely (scoring, closed loop). Skipped
             with ``--quick``.

Writes DIR/gpu_check.json (one object: the environment, then every section's status and figures) and
DIR/gpu_check.md (a table per section); prints the tables and, last, the JSON on one line. A section that
fails does not stop the others; the exit code is 1 when any section failed.
``GPU_CHECK_FAULT=NAME:exit|hang|raise[,...]`` makes a section's child crash (``os._exit(3)``), hang or raise at
its start: the tests' way to check that the other sections' results survive.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import gc
import glob
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import traceback
import zipfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# the repository root first: this folder's losses.py would otherwise shadow the ``losses`` package the
# trainer imports; this folder stays on the path for ``_common`` and ``sampler``
sys.path[:] = [ROOT, HERE] + [x for x in sys.path if os.path.abspath(x or ".") not in (ROOT, HERE)]
# offline: transformers and huggingface_hub never reach for the network (set before they are imported)
OFFLINE_ENV = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
               "HF_HUB_DISABLE_TELEMETRY": "1"}
os.environ.update(OFFLINE_ENV)

import torch  # noqa: E402
from _common import print_figures, save_tiny_teacher, sync, synthetic_data_and_tokenizer  # noqa: E402
from sampler import best_times, hf_generate, ragged_prompts  # noqa: E402

GIB = 1024 ** 3


@dataclasses.dataclass(frozen=True)
class Section:
    """A section of the check: the modules it imports (``MODULES`` keys), its estimated cost on one H100
    (``cuda_s``) and on a 2-core CPU (``cpu_s``: the stand-ins, ``--quick``), and the timeouts its child
    runs under on each. The costs are estimates (the budget's unit), not measurements."""
    name: str
    needs: tuple[str, ...]
    cuda_s: float
    cpu_s: float
    cuda_timeout_s: float
    cpu_timeout_s: float
    cuda_only: bool = False  # no CPU stand-in: skipped without CUDA, no child started


SECTIONS_SPEC = (  # in the order they run; the H100 estimates add up to ~335 s with the probe
    Section("G1", ("numpy", "safetensors", "tokenizers", "transformers"), 90, 25, 200, 240),
    Section("G3", ("numpy", "safetensors", "tokenizers", "transformers", "tqdm"), 110, 40, 240, 300),
    Section("gpu_tests", ("pytest", "numpy", "safetensors", "tokenizers", "transformers", "tqdm"), 50, 0, 150, 60,
            cuda_only=True),
    Section("G2", (), 25, 10, 90, 120),
    Section("smoke", ("numpy", "safetensors", "tokenizers", "transformers", "tqdm", "shapely"), 45, 60, 150, 300),
)
SECTIONS = tuple(s.name for s in SECTIONS_SPEC)
SPEC = {s.name: s for s in SECTIONS_SPEC}
CUDA_ONLY = ("G1", "G3", "gpu_tests", "G2")  # on a CPU these end "skipped: no CUDA ..." (their stand-ins run)
ENV_PROBE = Section("env", ("numpy",), 15, 8, 90, 120)  # the environment probe's child, before the sections
MODULES = ("numpy", "safetensors", "tokenizers", "transformers", "tqdm", "shapely", "pytest")
SDPA_BACKENDS = ("flash", "efficient", "cudnn", "math")
# Peak memory bandwidth, TB/s, by substrings of torch.cuda.get_device_name() (all must occur):
# H100 SXM is "NVIDIA H100 80GB HBM3" (the PCIe / NVL cards differ and are not listed).
KNOWN_PEAKS = ((("H200",), 4.8), (("H100", "HBM3"), 3.35), (("H100", "SXM"), 3.35), (("A100", "80GB"), 2.0))
G1_BATCHES, G1_PROMPT, G1_NEW = (8, 64), (896, 1024), 256  # cache_bucket(1024 + 256) = 1,280 slots


def peak_tbps(name: str):
    return next((peak for keys, peak in KNOWN_PEAKS if all(k in name for k in keys)), None)


def free_cuda() -> None:
    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
        torch.cuda.empty_cache()


def random_model(preset: str, vocab, device, dtype, seed: int):
    """``CausalLM(model_preset(preset, vocab))`` randomly initialised directly on ``device`` in
    ``dtype`` (no fp32 copy of an 8B model on the way)."""
    from distill.qwen3.model import CausalLM
    from distill.training.presets import model_preset

    prev = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with torch.device(device):
            model = CausalLM(model_preset(preset, vocab), seed=seed)
    finally:
        torch.set_default_dtype(prev)
    return model.eval().requires_grad_(False)


def fmt(x, spec=".2f", none="-"):
    return none if x is None else format(x, spec)


def write_atomic(path: str, text: str) -> None:
    """``text`` to ``path`` through a temporary file in the same folder and ``os.replace``: a reader (or a kill)
    sees the old file or the new one, never half of one."""
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# ---- offline dependencies: wheels ------------------------------------------------------------------
def dist_name(name: str) -> str:
    """A distribution name normalised as PEP 503 compares them ("Typing_Extensions" -> "typing-extensions")."""
    return re.sub(r"[-_.]+", "-", name).lower()


def wheel_dist(filename: str) -> str:
    """The normalised distribution name of a wheel file name (PEP 427: ``{name}-{version}(-...).whl``)."""
    base = os.path.basename(filename)
    if not base.endswith(".whl") or base.count("-") < 4:
        raise ValueError(f"{filename}: not a wheel file name (name-version-python-abi-platform.whl)")
    return dist_name(base.split("-")[0])


def installed_dists(exclude: str | None = None) -> dict[str, str]:
    """{normalised name: version} of the distributions importable from ``sys.path``, those under ``exclude``
    (the check's own site folder) left out."""
    import importlib.metadata as md

    ex = os.path.abspath(exclude) if exclude else None
    out = {}
    for d in md.distributions():
        where = str(getattr(d, "_path", "") or "")
        if ex and where and os.path.abspath(where).startswith(ex + os.sep):
            continue
        name = d.metadata["Name"] if d.metadata else None
        if name:
            out.setdefault(dist_name(name), d.version)
    return out


def install_wheels(wheels_dir: str, site: str, *, python: str = sys.executable) -> dict:
    """Install into ``site`` the wheels in ``wheels_dir`` whose distributions are not installed here, offline:
    ``pip install --no-index --no-deps --target site`` (unpacked with zipfile where pip is missing). The
    distributions the node has keep their versions (nothing on ``site`` shadows them). ``site`` is rebuilt
    only when the set of wheels to install changed (its ``.wheels`` list). Returns what was found and done."""
    found = sorted(glob.glob(os.path.join(wheels_dir, "*.whl")))
    res = {"dir": wheels_dir, "site": site, "found": len(found), "installed": [], "present": {}, "method": None}
    if not found:
        return res
    have = installed_dists(exclude=site)
    todo = []
    for w in found:
        d = wheel_dist(w)
        if d in have:
            res["present"][os.path.basename(w)] = have[d]
        else:
            todo.append(w)
    res["installed"] = [os.path.basename(w) for w in todo]
    manifest = os.path.join(site, ".wheels")
    want = "\n".join(res["installed"]) + "\n"
    if not todo:
        return res
    if os.path.isfile(manifest) and open(manifest).read() == want:
        res["method"] = "already in site"
        return res
    shutil.rmtree(site, ignore_errors=True)
    os.makedirs(site)
    env = dict(os.environ, PIP_NO_INDEX="1", PIP_DISABLE_PIP_VERSION_CHECK="1")
    has_pip = subprocess.run([python, "-m", "pip", "--version"], capture_output=True, env=env).returncode == 0
    if has_pip:
        cmd = [python, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--no-compile", "--target", site, *todo]
        p = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if p.returncode != 0:
            raise RuntimeError(f"install_wheels: pip install --target {site} failed (exit {p.returncode}): "
                               f"{(p.stdout + p.stderr)[-2000:]}")
        res["method"] = "pip install --no-index --no-deps --target"
    else:  # a wheel is a zip laid out as site-packages (PEP 427); enough to import from
        for w in todo:
            with zipfile.ZipFile(w) as z:
                z.extractall(site)
        res["method"] = "unzip (no pip)"
    write_atomic(manifest, want)
    return res


def child_pythonpath(site: str | None, base: str | None) -> str:
    """The children's ``PYTHONPATH``: the tree (nothing is installed on the node), the wheels' site folder, then
    whatever the caller had."""
    return os.pathsep.join(p for p in (ROOT, site, base) if p)


def probe_modules() -> dict:
    """{module: {"version": ...} or {"error": ...}} for ``MODULES``, each imported for real."""
    import importlib

    out = {}
    for name in MODULES:
        try:
            mod = importlib.import_module(name)
            out[name] = {"version": str(getattr(mod, "__version__", "?")),
                         "path": os.path.dirname(getattr(mod, "__file__", "") or "")}
        except Exception as e:  # ImportError, or a broken install raising anything at import
            out[name] = {"error": f"{type(e).__name__}: {e}"[:300]}
    return out


# ---- SDPA: which kernel each attention path gets ---------------------------------------------------
def apply_sdpa_backend(name: str) -> None:
    """Pin scaled_dot_product_attention for this whole process (every call of the project's own model code
    sees it: the global ``torch.backends.cuda.enable_*_sdp`` flags): ``auto`` leaves torch's choice; a kernel
    name enables that kernel and the math one (the fallback for shapes the kernel rejects, e.g. flash with a
    mask); ``math`` the math kernel alone."""
    if name == "auto":
        return
    if name not in SDPA_BACKENDS:
        raise ValueError(f"--sdpa-backend must be auto or one of {SDPA_BACKENDS}, got {name!r}")
    b = torch.backends.cuda
    b.enable_flash_sdp(name == "flash")
    b.enable_mem_efficient_sdp(name == "efficient")
    if hasattr(b, "enable_cudnn_sdp"):
        b.enable_cudnn_sdp(name == "cudnn")
    b.enable_math_sdp(True)


def sdpa_flags() -> dict:
    b = torch.backends.cuda
    return {"flash": b.flash_sdp_enabled(), "efficient": b.mem_efficient_sdp_enabled(),
            "cudnn": b.cudnn_sdp_enabled() if hasattr(b, "cudnn_sdp_enabled") else None,
            "math": b.math_sdp_enabled()}


def sdpa_paths(cuda: bool) -> dict:
    """The attention calls of ``distill.qwen3.model.Attention._attend`` at the shapes the project runs them (on a
    CPU at the tiny-student shape, short): name -> (description, q, k, v shapes, mask shape or None,
    is_causal, enable_gqa, backward). On CUDA the student is Qwen3-1.7B (16 query, 8 K/V heads, head_dim
    128), the teacher Qwen3-8B (32, 8, 128): G1's prefill and decode, G3's training and scoring."""
    from distill.training.presets import model_preset

    s = model_preset("qwen3-1.7b" if cuda else "tiny-student", 1024)
    t = model_preset("qwen3-8b" if cuda else "tiny-teacher", 1024)
    hq, hkv, d = s.num_attention_heads, s.num_key_value_heads, s.head_dim
    P, S_g, S_e, T, B = (1024, 1280, 1100, 1536, 8) if cuda else (48, 256, 60, 64, 2)
    return {
        "prefill_masked": ("prefill of left-padded prompts: K/V heads expanded, bool padding mask (G1 batch 8)",
                           (B, hq, P, d), (B, hq, P, d), (B, 1, P, P), False, False, False),
        "decode_graph_masked": (f"graph decode step: each K/V head's {hq // hkv} queries as the query axis over "
                                f"all {S_g} static slots, bool mask (B, 1, 1, S)",
                                (B, hkv, hq // hkv, d), (B, hkv, S_g, d), (B, 1, 1, S_g), False, False, False),
        "decode_eager_masked": (f"eager decode step: the same over the {S_e} filled slots",
                                (B, hkv, hq // hkv, d), (B, hkv, S_e, d), (B, 1, 1, S_e), False, False, False),
        "train_causal_gqa": ("student training forward + backward: right-padded rows, is_causal, enable_gqa "
                             "(G3 micro-batch 2 x 1,536)", (2, hq, T, d), (2, hkv, T, d), None, True, True, True),
        "teacher_causal_gqa": ("teacher scoring (no grad): is_causal, enable_gqa",
                               (2, t.num_attention_heads, T, t.head_dim), (2, t.num_key_value_heads, T, t.head_dim),
                               None, True, True, False),
    }


def _backend_enum(name):
    from torch.nn.attention import SDPBackend

    return {"flash": SDPBackend.FLASH_ATTENTION, "efficient": SDPBackend.EFFICIENT_ATTENTION,
            "cudnn": getattr(SDPBackend, "CUDNN_ATTENTION", None), "math": SDPBackend.MATH}[name]


def probe_sdpa(device: torch.device) -> dict:
    """For each of ``sdpa_paths``: the backend torch's dispatcher picks under this process's flags (the pin;
    ``torch._fused_sdp_choice``, a private function: None where it is absent), and which backends run the
    call (forward, and backward for a training path) when pinned alone with ``sdpa_kernel`` (or the error
    of those that reject it). bf16 on CUDA, fp32 on the CPU (the dtypes the project runs there)."""
    import torch.nn.functional as F
    from torch.nn.attention import SDPBackend, sdpa_kernel

    cuda = device.type == "cuda"
    dtype = torch.bfloat16 if cuda else torch.float32
    names = {int(b.value): n.lower() for n, b in SDPBackend.__members__.items()}
    out = {}
    for path, (what, qs, ks, ms, causal, gqa, backward) in sdpa_paths(cuda).items():
        g = torch.Generator(device=device).manual_seed(0)
        q = torch.randn(qs, device=device, dtype=dtype, generator=g)
        k = torch.randn(ks, device=device, dtype=dtype, generator=g)
        v = torch.randn(ks, device=device, dtype=dtype, generator=g)
        mask = None
        if ms is not None:  # rows padded on the left by 0..B-1 slots, every query sees its own slot
            first = torch.arange(ms[0], device=device)[:, None] * 3  # (B, 1) first valid key
            keys = torch.arange(ms[-1], device=device)[None, :] >= first  # (B, S)
            mask = keys[:, None, None, :].expand(ms).clone() if ms[2] > 1 else keys[:, None, None, :]
            if ms[2] > 1:  # the prefill: causal as well
                qi = torch.arange(ms[2], device=device)
                mask = mask & (qi[None, :] <= qi[:, None] + ms[-1] - ms[2])
                mask |= torch.eye(ms[2], ms[-1], dtype=torch.bool, device=device)
        kw = dict(attn_mask=mask, is_causal=causal)
        if gqa:
            kw["enable_gqa"] = True
        rec = {"what": what, "q": list(qs), "kv": list(ks), "mask": None if ms is None else list(ms),
               "is_causal": causal, "enable_gqa": gqa, "backward": backward, "dtype": str(dtype)[6:]}
        try:
            choice = torch._fused_sdp_choice(q, k, v, mask, 0.0, causal, **({"enable_gqa": True} if gqa else {}))
            rec["auto"] = names.get(int(choice), str(choice))
        except Exception as e:  # private API: absent or changed
            rec["auto"] = None
            rec["auto_error"] = f"{type(e).__name__}: {e}"[:200]
        accepts, rejects = [], {}
        for b in SDPA_BACKENDS:
            enum = _backend_enum(b)
            if enum is None:
                rejects[b] = "not in this torch"
                continue
            try:
                qq, kk, vv = (x.detach().requires_grad_(backward) for x in (q, k, v))
                with sdpa_kernel([enum]):
                    y = F.scaled_dot_product_attention(qq, kk, vv, **kw)
                    if backward:
                        y.float().sum().backward()
                if cuda:
                    torch.cuda.synchronize()
                accepts.append(b)
            except RuntimeError as e:
                rejects[b] = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        rec["accepts"], rec["rejects"] = accepts, rejects
        out[path] = rec
        del q, k, v, mask
    return out


def nvidia_smi() -> dict:
    """Driver version, name and memory by ``nvidia-smi`` (the first GPU); {} where it is absent or fails."""
    exe = shutil.which("nvidia-smi")
    if not exe:
        return {}
    try:
        p = subprocess.run([exe, "--query-gpu=driver_version,name,memory.total", "--format=csv,noheader"],
                           capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return {}
    line = p.stdout.strip().splitlines()[0] if p.returncode == 0 and p.stdout.strip() else ""
    parts = [x.strip() for x in line.split(",")]
    return {"driver": parts[0], "smi_name": parts[1], "smi_memory": parts[2]} if len(parts) == 3 else {}


def driver_from_torch():
    """The CUDA driver's API version as torch's runtime reports it ("12.8"), or None."""
    try:
        import ctypes

        v = ctypes.c_int()
        lib = ctypes.CDLL("libcuda.so.1")
        if lib.cuDriverGetVersion(ctypes.byref(v)) == 0:
            return f"{v.value // 1000}.{v.value % 1000 // 10} (CUDA driver API)"
    except OSError:
        pass
    return None


def device_info(args) -> dict:
    cuda = torch.cuda.is_available()
    info = {"cuda": cuda, "torch": torch.__version__, "torch_cuda": torch.version.cuda,
            "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
            "python": platform.python_version(), "platform": platform.platform(),
            "threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine(), "driver": None}
    if cuda:
        props = torch.cuda.get_device_properties(0)
        smi = nvidia_smi()
        info.update(device_name=torch.cuda.get_device_name(0), total_memory_gib=props.total_memory / GIB,
                    sm_count=props.multi_processor_count, capability=f"{props.major}.{props.minor}",
                    device_count=torch.cuda.device_count(), driver=smi.get("driver") or driver_from_torch(),
                    nvidia_smi=smi or None)
    else:
        info["device_name"] = "cpu"
    info["peak_tbps"] = args.peak_tbps or (peak_tbps(info["device_name"]) if cuda else None)
    return info


def section_env(args, ctx) -> dict:
    """The environment probe (the first child): the device, the modules, the SDPA backends."""
    info = device_info(args)
    res = {"device": info, "modules": probe_modules(), "sdpa_backend": args.sdpa_backend, "sdpa_flags": sdpa_flags()}
    try:
        res["sdpa"] = probe_sdpa(ctx["device"])
    except Exception as e:
        res["sdpa"] = {"error": f"{type(e).__name__}: {e}"[:500], "traceback": traceback.format_exc()[-3000:]}
    res["status"] = "ok"
    return res


# ---- gpu_tests ---------------------------------------------------------------------------------
_SUMMARY = re.compile(r"\d+ (passed|failed|skipped|deselected|error|errors|xfailed|xpassed)\b")


def pytest_summary(output: str) -> str:
    """The last line of pytest's output that reports counts ("4 passed, 312 deselected in 9.1s")."""
    lines = [ln.strip().strip("=").strip() for ln in output.splitlines()]
    return next((ln for ln in reversed(lines) if _SUMMARY.search(ln)), lines[-1] if lines else "")


def section_gpu_tests(args, ctx) -> dict:
    """``pytest -q -m gpu tests`` in this child (so the SDPA pin holds for the tests): the outcome counts."""
    import pytest

    counts = {}

    class Counts:
        @staticmethod
        def pytest_terminal_summary(terminalreporter):
            for key, items in terminalreporter.stats.items():
                if key:
                    counts[key] = len(items)

    argv = ["-q", "-m", "gpu", "-p", "no:cacheprovider", os.path.join(ROOT, "tests")]
    rc = int(pytest.main(argv, plugins=[Counts()]))
    summary = ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) or "no tests ran"
    res = {"command": "pytest " + " ".join(argv), "exit_code": rc, "counts": counts, "summary": summary,
           "log": os.path.join(args.out, "logs", "gpu_tests.log"),
           "rows": [("pytest -q -m gpu tests", summary, "all pass"), ("exit code", str(rc), "0")]}
    res["status"] = "ok" if rc == 0 else f"failed: exit code {rc}: {summary}"
    return res


# ---- G1: the sampler at the Qwen3-1.7B shape ----------------------------------------------------
def step_slots(prompts, new: int, graph: bool) -> float:
    """K/V slots one decode step of ``rollout.generate`` reads: with ``graph`` every slot of its static cache
    (``cache_bucket`` of the slots the call needs: the shared prefix, the padded suffixes, the new tokens),
    else the filled slots at the mean decode step (the prompt block plus half the new tokens)."""
    from rollout.sampler import cache_bucket, shared_prefix_length

    lp = shared_prefix_length(prompts)
    block = lp + (max(len(p) - lp for p in prompts) if lp else max(map(len, prompts)))
    return float(cache_bucket(block + new)) if graph else block + new / 2


def section_g1(args, ctx) -> dict:
    from transformers import AutoModelForCausalLM
    from transformers.utils import logging as hf_logging

    import rollout.sampler as rollout_sampler
    from rollout import generate

    hf_logging.disable_progress_bar()
    cuda = ctx["cuda"]
    if cuda:
        preset, vocab, dtype, (lo, hi), new, repeats = "qwen3-1.7b", None, torch.bfloat16, G1_PROMPT, G1_NEW, \
            args.repeats
    else:  # the code path at the tiny-student shape, a few tokens
        preset, vocab, dtype, new, repeats = "tiny-student", 8192, torch.float32, (6 if args.quick else 16), 1
        lo, hi = (80, 96) if args.quick else (540, 600)
    device = ctx["device"]
    model = random_model(preset, vocab, device, dtype, seed=0)
    cfg = model.config
    elt = torch.finfo(dtype).bits // 8
    weight_bytes = model.num_parameters() * elt
    if model.lm_head is not None:
        weight_bytes -= model.embed_tokens.weight.numel() * elt  # an untied embedding is gathered, not read
    kv_per_token = 2 * cfg.num_hidden_layers * cfg.num_key_value_heads * cfg.head_dim * elt
    peak = ctx["peak_tbps"]
    res = {"preset": preset, "dtype": str(dtype).replace("torch.", ""), "new_tokens": new, "vocab": cfg.vocab_size,
           "params": model.num_parameters(), "repeats": repeats, "weight_bytes": weight_bytes,
           "kv_bytes_per_token": kv_per_token, "peak_tbps": peak, "batches": {}}
    rows = [("model", f"{preset}, {res['params'] / 1e6:,.1f} M params, {res['dtype']}, random weights", "")]
    variants = (["graph"] if cuda else []) + ["eager"]

    def ours(prompts, n, graph):
        return generate(model, prompts, max_new_tokens=n, temperature=0, cuda_graph=graph)

    hf = None
    for B in G1_BATCHES:
        prompts = ragged_prompts(B, lo, hi, cfg.vocab_size, seed=B)
        outs = {}

        def keep(name, fn):
            def run():
                outs[name] = fn()
            return run

        fns = {v: keep(v, lambda g=(v == "graph"), p=prompts: ours(p, new, g)) for v in variants}
        fns["prefill"] = lambda p=prompts: ours(p, 1, False)
        with_hf = B == G1_BATCHES[0]
        if with_hf:
            ckpt = os.path.join(args.out, "g1_checkpoint")
            t0 = time.perf_counter()
            model.save_pretrained(ckpt)
            hf = AutoModelForCausalLM.from_pretrained(ckpt, dtype=dtype, attn_implementation="sdpa",
                                                      trust_remote_code=False).to(device).eval()
            res["checkpoint_roundtrip_s"] = time.perf_counter() - t0
            shutil.rmtree(ckpt, ignore_errors=True)
            fns["hf_sdpa"] = keep("hf_sdpa", lambda p=prompts: hf_generate(hf, p, new, device))
        t = best_times(fns, device, repeats)
        P_pad = max(map(len, prompts))
        fig = {"batch": B, "prompt_tokens_min": min(map(len, prompts)), "prompt_tokens_max": P_pad,
               "prefill_s": t["prefill"]}
        rows.append((f"batch {B}: prompt tokens (min-max) x new", f"{fig['prompt_tokens_min']}-{P_pad} x {new}", ""))
        rows.append((f"batch {B}: prefill alone (1 new token)", f"{1e3 * t['prefill']:.1f} ms", "(info)"))
        for v in variants:
            slots = step_slots(prompts, new, v == "graph")
            step_bytes = weight_bytes + kv_per_token * B * slots
            step = max(t[v] - t["prefill"], 1e-9) / max(new - 1, 1)
            bw = step_bytes / step
            fig.update({f"{v}_kv_slots_read": slots, f"{v}_bytes_per_step": step_bytes, f"{v}_tok_s": B * new / t[v],
                        f"{v}_step_ms": 1e3 * step, f"{v}_bytes_per_s": bw})
            util = ""
            if peak:
                fig[f"{v}_bw_util"] = bw / (peak * 1e12)
                util = f", {100 * fig[f'{v}_bw_util']:.0f}% of {peak} TB/s"
            name = f"batch {B}: ours cuda_graph={v == 'graph'}"
            rows.append((f"{name}: tok/s", f"{fig[f'{v}_tok_s']:.0f}", ""))
            rows.append((f"{name}: step, bytes read, bandwidth",
                         f"{1e3 * step:.2f} ms, {step_bytes / 1e9:.2f} GB ({slots:.0f} K/V slots), "
                         f"{bw / 1e9:.0f} GB/s{util}", ">= 50% of peak (G1)" if v == "graph" else "(info)"))
        best = variants[0]
        if with_hf:
            fig["hf_sdpa_tok_s"] = B * new / t["hf_sdpa"]
            fig["speedup_vs_hf_sdpa"] = fig[f"{best}_tok_s"] / fig["hf_sdpa_tok_s"]
            rows.append((f"batch {B}: HF generate (sdpa): tok/s", f"{fig['hf_sdpa_tok_s']:.0f}", ""))
            rows.append((f"batch {B}: speed-up ours ({best}) / HF sdpa", f"{fig['speedup_vs_hf_sdpa']:.2f}x",
                         "(info; S2's >= 3x on a GPU is vs HF eager)"))
            ref, mine = outs["hf_sdpa"], outs[best].tokens
            fig["rows_identical_to_hf"] = int((mine == ref).all(dim=1).sum()) if mine.shape == ref.shape else 0
            rows.append((f"batch {B}: greedy rows identical to HF (all new tokens)",
                         f"{fig['rows_identical_to_hf']}/{B}", "(info: bf16 rows may part)" if cuda else f"{B}/{B}"))
            del hf, fns["hf_sdpa"]
            hf = None
            free_cuda()
        if cuda:
            fig["graph_eager_rows_identical"] = int((outs["graph"].tokens == outs["eager"].tokens).all(dim=1).sum())
        res["batches"][str(B)] = fig
    pool = getattr(rollout_sampler, "GraphPool", None)  # graphs kept across calls: the timed runs replay them
    if cuda and pool is not None:
        res["graph_captures"] = pool.for_model(model).captures
    if cuda:
        res["status"] = "ok"
    else:
        res["status"] = "skipped: no CUDA: GPU figures not measured; ran the tiny-student CPU stand-in " \
                        f"(fp32, batch {' and '.join(map(str, G1_BATCHES))}, {new} new tokens, cuda_graph=False only)"
        res["standin"] = "ok"
    if not peak and cuda:
        rows.append(("peak bandwidth", f"unknown device {ctx['device_name']!r}: bytes/s only", ""))
    res["rows"] = rows
    return res


# ---- G2: fused-loss memory ----------------------------------------------------------------------
def _loss_inputs(n, v, hs_dim, ht_dim, device, dtype, seed=0):
    g = torch.Generator(device=device).manual_seed(seed)

    def randn(*shape, scale):
        return (torch.randn(*shape, generator=g, device=device) * scale).to(dtype)

    hs = randn(n, hs_dim, scale=hs_dim ** -0.5).requires_grad_(True)
    ws = randn(v, hs_dim, scale=2.0).requires_grad_(True)
    ht, wt = randn(n, ht_dim, scale=ht_dim ** -0.5), randn(v, ht_dim, scale=2.0)
    return hs, ws, ht, wt


def _loss_step(variant, hs, ws, ht, wt, chunk):
    """One forward + backward of the fused or the plain JSD (bench/losses.py's two variants)."""
    from losses import fused_linear_jsd, generalized_jsd

    hs.grad = ws.grad = None
    if variant == "fused":
        loss = fused_linear_jsd(hs, ws, ht, wt, chunk_size=chunk)
    else:
        zs = hs @ ws.T  # (N, V)
        with torch.no_grad():
            zt = ht @ wt.T  # (N, V)
        loss = generalized_jsd(zs, zt)
        del zs, zt
    loss.backward()
    return float(loss.detach())


def _cuda_peak(variant, n, v, hs_dim, ht_dim, dtype, chunk, reps):
    """(peak extra bytes over the inputs, loss, best seconds) of one fwd+bwd; raises OutOfMemoryError."""
    device = torch.device("cuda")
    warm = _loss_inputs(64, 4096, hs_dim, ht_dim, device, dtype)
    _loss_step(variant, *warm, chunk)  # cuBLAS handles and workspaces before the measurement
    del warm
    inputs = _loss_inputs(n, v, hs_dim, ht_dim, device, dtype)
    try:
        free_cuda()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        loss = _loss_step(variant, *inputs, chunk)
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() - base
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            _loss_step(variant, *inputs, chunk)
            torch.cuda.synchronize()
            best = min(best, time.perf_counter() - t0)
        return peak, loss, best
    finally:
        del inputs
        free_cuda()


def section_g2(args, ctx) -> dict:
    from losses import default_chunk_size

    V, Hs, Ht = 151936, 2048, 4096
    if not ctx["cuda"]:  # the two losses agree (fp32, tiny shape); memory needs the CUDA allocator
        hs, ws, ht, wt = _loss_inputs(64, 2048, 64, 128, torch.device("cpu"), torch.float32)
        lf = _loss_step("fused", hs, ws, ht, wt, 16)
        gf = hs.grad.clone(), ws.grad.clone()
        lp = _loss_step("plain", hs, ws, ht, wt, 16)
        rel = abs(lf - lp) / abs(lp)
        gerr = max((a - b).abs().max().item() for a, b in zip(gf, (hs.grad, ws.grad)))
        ok = rel <= 1e-5 and gerr <= 1e-5
        return {"status": "skipped: no CUDA (peak memory is torch.cuda.max_memory_allocated; bench/losses.py "
                          "measures the CPU peak); ran the tiny fp32 agreement check",
                "standin": "ok" if ok else f"failed: fused vs plain loss rel diff {rel:.1e}, grad diff {gerr:.1e}",
                "standin_loss_rel_diff": rel, "standin_grad_max_abs_diff": gerr,
                "rows": [("CPU stand-in: 64 tokens, V 2,048, fp32: loss rel diff", f"{rel:.1e}", "<= 1e-5"),
                         ("CPU stand-in: max |grad fused - grad plain|", f"{gerr:.1e}", "<= 1e-5")]}
    dtype, chunk = torch.bfloat16, default_chunk_size(V, "cuda")
    n_small, n_full = args.g2_tokens, 8 * 1536
    res = {"vocab": V, "student_hidden": Hs, "teacher_hidden": Ht, "dtype": "bfloat16", "chunk_size": chunk}
    rows = []
    for case, n in (("small", n_small), ("G2", n_full)):
        fig = {"tokens": n}
        for variant in ("plain", "fused"):
            try:
                peak, loss, secs = _cuda_peak(variant, n, V, Hs, Ht, dtype, chunk, reps=3)
                fig[f"{variant}_peak_extra_gib"], fig[f"{variant}_loss"], fig[f"{variant}_s"] = peak / GIB, loss, secs
            except torch.cuda.OutOfMemoryError as e:
                fig[f"{variant}_oom"] = str(e).splitlines()[0][:200]
                free_cuda()
        if "plain_loss" in fig and "fused_loss" in fig:
            fig["mem_ratio"] = fig["fused_peak_extra_gib"] / fig["plain_peak_extra_gib"]
            fig["time_ratio"] = fig["fused_s"] / fig["plain_s"]
            fig["loss_rel_diff"] = abs(fig["fused_loss"] - fig["plain_loss"]) / abs(fig["plain_loss"])
        res[case] = fig
        plain = (f"{fig['plain_peak_extra_gib']:.2f} GiB, {1e3 * fig['plain_s']:.1f} ms" if "plain_loss" in fig
                 else "out of memory")
        fused = (f"{fig['fused_peak_extra_gib']:.2f} GiB, {1e3 * fig['fused_s']:.1f} ms" if "fused_loss" in fig
                 else "out of memory")
        label = f"{n:,} tokens" + (" (G2: 8 x 1,536)" if case == "G2" else "")
        rows.append((f"{label}: plain peak extra, fwd+bwd time", plain, "(>= 40 GB at G2)" if case == "G2" else ""))
        rows.append((f"{label}: fused peak extra, fwd+bwd time", fused, "<= 3 GB (G2)" if case == "G2" else ""))
        if "mem_ratio" in fig:
            rows.append((f"{label}: fused / plain memory; time; loss rel diff",
                         f"{fig['mem_ratio']:.3f}; {fig['time_ratio']:.2f}; {fig['loss_rel_diff']:.1e}", "(info)"))
    res["G2_fused_peak_ok"] = res["G2"].get("fused_peak_extra_gib", float("inf")) * GIB <= 3e9
    res["status"] = "ok" if "fused_loss" in res["G2"] else "failed: the fused loss ran out of memory at G2's shape"
    res["rows"] = rows
    return res


# ---- G3: one GKD step at the paper's shapes -----------------------------------------------------
def pad_prompts(data: str, tokenizer, target: int) -> list[int]:
    """Lengthen each training record's user message (with text of the other records) until its
    rendered prompt has about ``target`` tokens (never more); returns the prompt lengths."""
    from distill.training.data import render
    from planning_eval import load_messages
    from planning_eval.layout import split_file
    from planning_eval.loaders import write_jsonl

    fn = split_file(data, "train")
    records = load_messages(fn)
    pool = "\n".join(r["messages"][1]["content"] for r in records)

    def length(msgs):
        return len(tokenizer(render(tokenizer, msgs)[0], add_special_tokens=False)["input_ids"])

    lengths = []
    for i, r in enumerate(records):
        msgs = [dict(m) for m in r["messages"]]
        user = msgs[1]["content"]
        deficit = target - length(msgs)
        hi = 6 * max(deficit, 0) + 256  # characters: more than the deficit's tokens can take
        start = pool[len(pool) * i // len(records):] + "\n"  # each record its own filler
        filler = (start + pool) * (1 + hi // len(start + pool))

        def with_filler(k):
            return [msgs[0], {**msgs[1], "content": user + "\nNotes:\n" + filler[:k]}, *msgs[2:]]

        lo = 0
        if deficit > 0:
            while lo < hi:  # the longest filler whose prompt stays within the target
                mid = (lo + hi + 1) // 2
                lo, hi = (mid, hi) if length(with_filler(mid)) <= target else (lo, mid - 1)
            msgs = with_filler(lo)
        r["messages"] = msgs
        lengths.append(length(msgs))
    write_jsonl(fn, records)
    return lengths


def save_random_teacher(path: str, preset: str, tokenizer, device, dtype, seed: int = 1) -> int:
    """A random ``preset`` built on ``device`` in ``dtype``, saved as an HF checkpoint directory with
    ``tokenizer`` (what ``_common.save_tiny_teacher`` does for the tiny teacher); returns its parameters."""
    from distill.training.checkpoint import save_checkpoint

    model = random_model(preset, None, device, dtype, seed)
    state = {k: v.cpu() for k, v in model.state_dict().items()}
    n, config = model.num_parameters(), model.config
    del model
    free_cuda()
    save_checkpoint(path, model_state=state, model_config=config, tokenizer=tokenizer, run_config=None)
    return n


def section_g3(args, ctx) -> dict:
    from tqdm import tqdm

    from distill.training import trainer
    from distill.training.dryrun import estimate
    from distill.training.presets import paper_gkd

    cuda = ctx["cuda"]
    dev = "cuda" if cuda else "cpu"
    if cuda:
        teacher_preset, student_preset, target, new, steps = "qwen3-8b", "qwen3-1.7b", 1024, 512, args.g3_steps
    else:
        teacher_preset, student_preset, steps = "tiny-teacher", "tiny-student", 1
        target, new = (512, 16) if args.quick else (1024, 64)
    work = os.path.join(args.out, "g3")
    shutil.rmtree(work, ignore_errors=True)
    os.makedirs(work)
    data, teacher_dir = os.path.join(work, "data"), os.path.join(work, "teacher")
    base = paper_gkd(student_preset, teacher_preset)
    cfg = dataclasses.replace(
        base, out=os.path.join(work, "run"),
        data=dataclasses.replace(base.data, path=data, max_prompt_tokens=max(base.data.max_prompt_tokens, target)),
        train=dataclasses.replace(base.train, max_steps=steps),
        gkd=dataclasses.replace(base.gkd, lmbda=args.g3_lmbda),
        sampling=dataclasses.replace(base.sampling, max_new_tokens=new),
        checkpoint=dataclasses.replace(base.checkpoint, each_epoch=False, save_state=False),
        log=dataclasses.replace(base.log, tqdm=False))
    est = estimate(cfg, world_size=1, prompt_tokens=target, device=dev)  # by the presets: before anything is written
    ctx_line = est["memory_gib"].get("cuda_context", 0.0)
    res = {"student": student_preset, "teacher": teacher_preset, "prompt_tokens_target": target,
           "new_tokens": new, "steps": steps, "lmbda": args.g3_lmbda, "batch_size": cfg.train.batch_size,
           "micro_batch": est["micro_batch"], "grad_accum": est["grad_accum"],
           "dryrun_total_gib": est["total_gib"], "dryrun_context_gib": ctx_line,
           "dryrun_memory_gib": est["memory_gib"],
           "pytorch_cuda_alloc_conf": os.environ.get("PYTORCH_CUDA_ALLOC_CONF")}
    rows = [("student / teacher", f"{student_preset} / {teacher_preset} (random weights)", ""),
            ("batch = micro x accumulation; new tokens; lambda",
             f"{cfg.train.batch_size} = {est['micro_batch']} x {est['grad_accum']}; {new}; {args.g3_lmbda}", ""),
            ("PYTORCH_CUDA_ALLOC_CONF", str(res["pytorch_cuda_alloc_conf"]), "")]
    if cuda:
        free, total = torch.cuda.mem_get_info()  # this process's context already counted as used
        res["free_gib_before"], res["total_gib_device"] = free / GIB, total / GIB
        plan = est["total_gib"] - ctx_line
        if plan > free / GIB:
            return {**res, "rows": rows, "status": f"skipped: plan {plan:.1f} GiB > free {free / GIB:.1f} GiB "
                    f"(distill.training.dryrun.estimate for 1 GPU, less its {ctx_line:.2f} GiB CUDA-context line)"}
        need = 2 * est["teacher_params"] + GIB
        free_disk = shutil.disk_usage(work).free
        if free_disk < need:
            return {**res, "rows": rows, "status": f"skipped: the teacher checkpoint needs {need / GIB:.1f} GiB of "
                    f"disk, {free_disk / GIB:.1f} GiB free at {work}"}

    t0 = time.perf_counter()
    n_train = cfg.train.batch_size * steps
    tok = synthetic_data_and_tokenizer(data, n_train, 2, vocab_size=1024, max_objects=4 if args.quick else 32)
    lengths = pad_prompts(data, tok, target)
    if cuda:
        res["teacher_params"] = save_random_teacher(teacher_dir, teacher_preset, tok, ctx["device"], torch.bfloat16)
    else:
        save_tiny_teacher(teacher_dir, tok, cfg)
    res["setup_s"] = time.perf_counter() - t0
    res.update(prompt_tokens_min=min(lengths), prompt_tokens_mean=sum(lengths) / len(lengths),
               prompt_tokens_max=max(lengths))
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, teacher=teacher_dir))
    free_cuda()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    est = estimate(cfg, world_size=1, prompt_tokens=round(res["prompt_tokens_mean"]), device=dev)  # the checkpoints
    ctx_line = est["memory_gib"].get("cuda_context", 0.0)
    res.update(dryrun_total_gib=est["total_gib"], dryrun_context_gib=ctx_line, dryrun_memory_gib=est["memory_gib"],
               dryrun_peak_phase=est["peak_phase"], student_params=est["student_params"],
               teacher_params=est["teacher_params"])
    t0 = time.perf_counter()
    run = trainer.setup(cfg)
    res["trainer_setup_s"] = time.perf_counter() - t0
    bar, t_run = tqdm(total=run.total, disable=True), time.perf_counter()
    for step in range(run.start, run.total):  # ``trainer.train`` minus its final checkpoint
        trainer.log_step(run, trainer.train_step(run, step), bar, t_run)
    if cuda:
        torch.cuda.synchronize()
        res["peak_allocated_gib"] = torch.cuda.max_memory_allocated() / GIB
        res["peak_reserved_gib"] = torch.cuda.max_memory_reserved() / GIB
        # max_memory_allocated never counts the CUDA context: compare it with the plan less that line
        res["plan_without_context_gib"] = est["total_gib"] - ctx_line
        res["peak_over_plan"] = res["peak_allocated_gib"] / res["plan_without_context_gib"]
    res["precision"] = str(run.dtype).replace("torch.", "")
    res["sampling_cuda_graph"] = getattr(cfg.sampling, "cuda_graph", None)  # None: on for CUDA
    del run
    free_cuda()
    with open(cfg.out + "/metrics.jsonl") as f:
        history = [json.loads(line) for line in f if line.strip()]
    phases = ("t_rollout", "t_teacher", "t_student", "t_optim", "t_step")
    res["steps_logged"] = [{k: r[k] for k in ("step", "loss", "on_policy", "tokens", "tokens_per_s", *phases)}
                           for r in history]
    rows.append(("prompt tokens (min / mean / max)",
                 f"{res['prompt_tokens_min']} / {res['prompt_tokens_mean']:.0f} / {res['prompt_tokens_max']}", ""))
    for r in history:
        rows.append((f"step {r['step']}{' (warm-up)' if r['step'] == 1 and len(history) > 1 else ''}: "
                     "rollout / teacher / student / optim / step s",
                     " / ".join(f"{r[k]:.2f}" for k in phases) + f" (rollout {r['t_rollout'] / r['t_step']:.0%})",
                     "(8 x H200 G3: step <= 1.0 s)" if cuda else ""))
    if cuda:
        rows.append(("peak allocated (reserved) / dry-run plan less its CUDA-context line, 1 GPU",
                     f"{res['peak_allocated_gib']:.1f} ({res['peak_reserved_gib']:.1f}) GiB / "
                     f"{res['plan_without_context_gib']:.1f} GiB = {res['peak_over_plan']:.3f}",
                     "(info: <= 1 within fragmentation)"))
    else:
        rows.append(("dry-run estimate at these shapes, 1 CPU process", f"{est['total_gib']:.3f} GiB", "(info)"))
    if not args.keep_checkpoints:
        shutil.rmtree(teacher_dir, ignore_errors=True)
    res["rows"] = rows
    if cuda:
        res["status"] = "ok"
    else:
        res["status"] = "skipped: no CUDA: paper-shape figures not measured; ran 1 GKD step at the tiny presets' " \
                        "shapes (fp32)"
        res["standin"] = "ok"
    return res


# ---- smoke ---------------------------------------------------------------------------------------
def section_smoke(args, ctx) -> dict:
    from distill.experiment.pipeline import RECIPES, run_pipeline

    out = os.path.join(args.out, "smoke")
    shutil.rmtree(out, ignore_errors=True)  # a fresh run: the pipeline would reuse finished stages
    report = run_pipeline(RECIPES["smoke"], out)
    rows, res = [], {"out": out, "stage_seconds": report.get("stage_seconds", {})}
    for r in report.get("rows", []):
        avg = ((r.get("stp3") or {}).get("l2") or {}).get("avg")  # None: no frame parsed (smoke models are toys)
        name = r["name"] + ("" if r.get("seed") is None else f" (seed {r['seed']})")
        res.setdefault("rows_l2", {})[name] = avg
        rows.append((f"{name}: test ST-P3 avg L2; format errors", f"{fmt(avg, '.3f')}; "
                     f"{fmt(r.get('format_error_rate'), '.0%')}", "(runs; not a result)"))
    rows.append(("stages (total s)", f"{len(res['stage_seconds'])} ({sum(res['stage_seconds'].values()):.0f} s)",
                 "every stage"))
    res["report"] = os.path.join(out, "report.md")
    res["status"] = "ok" if os.path.isfile(res["report"]) else "failed: no report.md"
    res["rows"] = rows
    return res


# ---- driver: each section in a child process ----------------------------------------------------
RUNNERS = {"env": section_env, "gpu_tests": section_gpu_tests, "G1": section_g1, "G2": section_g2,
           "G3": section_g3, "smoke": section_smoke}


def parse_faults(text: str) -> dict[str, str]:
    """``GPU_CHECK_FAULT`` ("G2:exit,G3:hang") -> {section: fault}; a bad entry is an error naming it."""
    out = {}
    for item in filter(None, (x.strip() for x in (text or "").split(","))):
        name, _, kind = item.partition(":")
        if name not in RUNNERS or kind not in ("exit", "hang", "raise"):
            raise ValueError(f"GPU_CHECK_FAULT: bad entry {item!r} (want NAME:exit|hang|raise, NAME in "
                             f"{sorted(RUNNERS)})")
        out[name] = kind
    return out


def inject_fault(name: str) -> None:
    kind = parse_faults(os.environ.get("GPU_CHECK_FAULT", "")).get(name)
    if kind is None:
        return
    print(f"GPU_CHECK_FAULT: section {name}: {kind}", flush=True)
    if kind == "exit":
        os._exit(3)
    if kind == "hang":
        while True:
            time.sleep(60)
    raise RuntimeError(f"GPU_CHECK_FAULT: section {name} raised")


def child_main(args) -> None:
    """One section in this process: its result (status, figures, or the traceback of what it raised) goes to
    ``args.result`` atomically, then the process ends with ``os._exit`` (a CUDA teardown after a sticky error
    cannot hang it or turn a written result into a crash)."""
    name = args.section_child
    t0 = time.perf_counter()
    try:
        apply_sdpa_backend(args.sdpa_backend)
        inject_fault(name)
        cuda = torch.cuda.is_available()
        ctx = {"cuda": cuda, "device": torch.device("cuda" if cuda else "cpu"),
               "device_name": torch.cuda.get_device_name(0) if cuda else "cpu"}
        ctx["peak_tbps"] = args.peak_tbps or (peak_tbps(ctx["device_name"]) if cuda else None)
        sec = RUNNERS[name](args, ctx)
        sync(ctx["device"])  # a sticky CUDA error raises here, inside this try
    except Exception as e:  # the section's failure, with its traceback; the parent keeps the other sections
        msg = str(e).splitlines()[0] if str(e) else ""
        sec = {"status": f"failed: {type(e).__name__}: {msg}"[:500], "traceback": traceback.format_exc()[-4000:]}
    sec["seconds"] = time.perf_counter() - t0
    sec["pid"] = os.getpid()
    write_atomic(args.result, json.dumps(sec, indent=1, default=str) + "\n")
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def run_child(name: str, argv: list[str], out: str, env: dict, timeout: float, tail_lines: int = 40) -> dict:
    """``python bench/gpu_check.py --section-child NAME`` in its own session with ``timeout``: its output goes to
    DIR/logs/NAME.log and, line by line, to this process's stdout; a child that ends without a result (a crash,
    a kill) or outlives its timeout (the whole process group is killed) gives a ``failed`` section with the
    last lines of its output."""
    logs = os.path.join(out, "logs")
    os.makedirs(logs, exist_ok=True)
    log_path, result_path = os.path.join(logs, f"{name}.log"), os.path.join(out, "sections", f"{name}.json")
    os.makedirs(os.path.dirname(result_path), exist_ok=True)
    if os.path.exists(result_path):
        os.remove(result_path)
    cmd = [sys.executable, os.path.abspath(__file__), *argv, "--section-child", name, "--result", result_path]
    tail = collections.deque(maxlen=tail_lines)
    t0 = time.perf_counter()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)

        def pump():
            for raw in iter(proc.stdout.readline, b""):
                line = raw.decode(errors="replace")
                log.write(line)
                log.flush()
                tail.append(line.rstrip("\n"))
                sys.stdout.write(f"[{name}] {line}")
                sys.stdout.flush()

        reader = threading.Thread(target=pump, daemon=True)
        reader.start()
        timed_out = False
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # the child's own session: it and what it started
            except ProcessLookupError:
                pass
            rc = proc.wait()
        reader.join(timeout=10)
    seconds = time.perf_counter() - t0
    sec = None
    if os.path.isfile(result_path):
        with open(result_path) as f:
            sec = json.load(f)
    if sec is None:
        how = (f"timed out after {timeout:.0f} s" if timed_out else
               f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}")
        sec = {"status": f"failed: {how}, no result written (a crash, a hang or a kill; last output kept)"}
    elif timed_out:
        sec["note"] = f"the child hung after writing its result and was killed after {timeout:.0f} s"
    if sec["status"].startswith("failed"):
        sec["output_tail"] = list(tail)
    sec.update(exit_code=rc, wall_s=seconds, timeout_s=timeout, log=log_path)
    sec.setdefault("seconds", seconds)
    return sec


def write_markdown(path: str, result: dict) -> None:
    d = result.get("device") or {}
    cuda = d.get("cuda")
    head = f"{result['date']}, torch {d.get('torch', '?')}"
    if cuda:
        head += (f", CUDA {d.get('torch_cuda')}, cuDNN {d.get('cudnn')}, driver {d.get('driver')}, "
                 f"{d.get('total_memory_gib', 0):.0f} GiB, {d.get('sm_count')} SMs")
    else:
        head += ", no CUDA"
    head += (f", peak memory bandwidth {fmt(d.get('peak_tbps'), 'g', 'unknown')}" + (" TB/s; " if d.get("peak_tbps")
             else "; ") + f"SDPA {result['sdpa_backend']}; {result['seconds']:.0f} s of a {result['budget_s']:.0f} s "
             f"budget{' (--quick)' if result['quick'] else ''}{'' if result['finished'] else ' (running)'}.")
    lines = [f"# GPU check: {d.get('device_name', '?')}", "", head, ""]
    missing = [m for m, r in (result.get("modules") or {}).items() if "error" in r]
    if result.get("modules"):
        lines += [f"Modules missing: {', '.join(missing) or 'none'}; wheels: {result['wheels'].get('found', 0)} found, "
                  f"{len(result['wheels'].get('installed', []))} installed into {result['wheels'].get('site')}.", ""]
    sdpa = result.get("sdpa") or {}
    if sdpa and "error" not in sdpa:
        lines += ["| attention path | auto | accepted by |", "|---|---|---|"]
        lines += [f"| {k} | {v.get('auto')} | {', '.join(v.get('accepts', [])) or 'none'} |" for k, v in sdpa.items()]
        lines.append("")
    for name, sec in result["sections"].items():
        lines += [f"## {name}: {sec['status']} ({sec.get('seconds', 0):.1f} s)", ""]
        if sec.get("rows"):
            lines += ["| figure | value | target |", "|---|---|---|"]
            lines += [f"| {a} | {b} | {c} |" for a, b, c in sec["rows"]]
            lines.append("")
        if sec.get("output_tail"):
            lines += ["```", *sec["output_tail"][-15:], "```", ""]
    write_atomic(path, "\n".join(lines))


def save(result: dict, out: str) -> None:
    """Rewrite gpu_check.json and gpu_check.md (atomically) with what is known now."""
    write_atomic(os.path.join(out, "gpu_check.json"), json.dumps(result, indent=1, default=str) + "\n")
    write_markdown(os.path.join(out, "gpu_check.md"), result)


def parse_timeouts(text: str) -> dict[str, float]:
    """``--timeout G1=120,G3=300`` -> {name: seconds}; an unknown name or a bad number is an error naming it."""
    out = {}
    for item in filter(None, (x.strip() for x in (text or "").split(","))):
        name, _, val = item.partition("=")
        try:
            secs = float(val)
        except ValueError:
            secs = -1.0
        if name not in (*SECTIONS, "env") or secs <= 0:
            raise ValueError(f"--timeout: bad entry {item!r} (want NAME=SECONDS > 0, NAME in {[*SECTIONS, 'env']})")
        out[name] = secs
    return out


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/gpu_check")
    p.add_argument("--quick", action="store_true", help="toy CPU stand-ins and no smoke pipeline (the test)")
    p.add_argument("--sections", default=",".join(SECTIONS), help=f"comma list of {', '.join(SECTIONS)}")
    p.add_argument("--repeats", type=int, default=2, help="G1 timed rounds on a GPU (best reported)")
    p.add_argument("--g2-tokens", type=int, default=512, help="G2 tokens of the plain-vs-fused comparison")
    p.add_argument("--g3-steps", type=int, default=2, help="G3 GKD steps on a GPU (the first warms up)")
    p.add_argument("--g3-lmbda", type=float, default=1.0, help="G3 on-policy share (1: every row sampled)")
    p.add_argument("--peak-tbps", type=float, default=None, help="peak memory bandwidth of an unlisted device")
    p.add_argument("--keep-checkpoints", action="store_true", help="keep G3's teacher checkpoint directory")
    p.add_argument("--budget-s", type=float, default=360.0,
                   help="wall budget: a section starts only if its estimated cost fits in what is left")
    p.add_argument("--timeout", default="", help="per-section timeouts overriding the defaults, NAME=S,...")
    p.add_argument("--sdpa-backend", default="auto", choices=("auto", *SDPA_BACKENDS),
                   help="pin scaled_dot_product_attention in every child (math stays on as the fallback)")
    p.add_argument("--wheels", default=os.path.join(ROOT, "gpu_wheels"),
                   help="folder of wheels (bench/gpu_wheels.sh) for what the node lacks")
    p.add_argument("--section-child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--result", default=None, help=argparse.SUPPRESS)
    return p


def main(argv=None) -> dict:
    raw = list(sys.argv[1:] if argv is None else argv)
    p = parser()
    args = p.parse_args(raw)
    args.out = os.path.abspath(args.out)
    if args.section_child:
        if args.section_child not in RUNNERS or not args.result:
            p.error(f"--section-child needs one of {sorted(RUNNERS)} and --result")
        child_main(args)
    wanted = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(wanted) - set(SECTIONS))
    if unknown:
        p.error(f"unknown sections {unknown} (known: {list(SECTIONS)})")
    try:
        timeouts = parse_timeouts(args.timeout)
        parse_faults(os.environ.get("GPU_CHECK_FAULT", ""))
    except ValueError as e:
        p.error(str(e))
    os.makedirs(args.out, exist_ok=True)
    t_start = time.perf_counter()
    site = os.path.join(args.out, "site")
    try:
        wheels = install_wheels(args.wheels, site)
    except (RuntimeError, ValueError, OSError, zipfile.BadZipFile) as e:
        wheels = {"dir": args.wheels, "site": site, "found": None, "installed": [], "error": str(e)[:2000]}
    have_site = os.path.isdir(site) and bool(wheels.get("installed"))
    if have_site and site not in sys.path:
        sys.path.append(site)
    env = dict(os.environ, **OFFLINE_ENV, PIP_NO_INDEX="1", PYTHONUNBUFFERED="1",
               PYTHONPATH=child_pythonpath(site if have_site else None, os.environ.get("PYTHONPATH")))
    child_argv = list(raw)  # the children parse the same options

    result = {"bench": "gpu_check", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "quick": args.quick,
              "out": args.out, "budget_s": args.budget_s, "sdpa_backend": args.sdpa_backend, "finished": False,
              "seconds": 0.0, "offline_env": OFFLINE_ENV, "wheels": wheels, "device": None, "modules": None,
              "sdpa": None, "sections": {n: {"status": "pending: not started yet"} for n in SECTIONS}}
    save(result, args.out)

    def left():
        return args.budget_s - (time.perf_counter() - t_start)

    print("=== gpu_check: env (device, modules, SDPA backends) ===", flush=True)
    probe = run_child("env", child_argv, args.out, env, min(timeouts.get("env", ENV_PROBE.cuda_timeout_s), left()))
    result["device"] = probe.get("device") or {"cuda": None, "device_name": "unknown (the probe failed)",
                                                "torch": torch.__version__}
    result["modules"], result["sdpa"], result["env_probe"] = probe.get("modules"), probe.get("sdpa"), {
        k: probe.get(k) for k in ("status", "seconds", "exit_code", "log", "output_tail", "sdpa_flags") if k in probe}
    cuda = bool(result["device"].get("cuda"))
    missing = {m for m, r in (result["modules"] or {}).items() if "error" in r}
    result["seconds"] = time.perf_counter() - t_start
    save(result, args.out)

    for spec in SECTIONS_SPEC:
        name = spec.name
        est = spec.cuda_s if cuda else spec.cpu_s
        need = [m for m in spec.needs if m in missing]
        if name not in wanted:
            sec = {"status": "skipped: not in --sections"}
        elif spec.cuda_only and not cuda:
            sec = {"status": "skipped: no CUDA (torch.cuda.is_available() is False; every gpu-marked test skips)"}
        elif need:
            sec = {"status": f"skipped: needs {', '.join(need)} (not importable, and no wheel for it in {args.wheels}: "
                             "bench/gpu_wheels.sh)"}
        elif name == "smoke" and args.quick:
            sec = {"status": "skipped: --quick"}
        elif est > left():
            sec = {"status": f"skipped: budget: needs ~{est:.0f} s, {max(left(), 0):.0f} s left "
                             f"(--budget-s {args.budget_s:.0f})"}
        else:
            print(f"\n=== gpu_check: {name} ===", flush=True)
            timeout = min(timeouts.get(name, spec.cuda_timeout_s if cuda else spec.cpu_timeout_s), max(left(), 1.0))
            child_env = dict(env)
            if name == "G3":  # the paper-shape step is planned close to the device's memory
                child_env.setdefault("PYTORCH_CUDA_ALLOC_CONF", "expandable_segments:True")
            sec = run_child(name, child_argv, args.out, child_env, timeout)
            sec["estimate_s"] = est
        result["sections"][name] = sec
        result["seconds"] = time.perf_counter() - t_start
        save(result, args.out)

    result["seconds"] = time.perf_counter() - t_start
    result["finished"] = True
    result["ok"] = not any(s["status"].startswith("failed") or s.get("standin", "ok") != "ok"
                           for s in result["sections"].values()) and probe["status"] == "ok"
    save(result, args.out)
    d = result["device"]
    print(f"\ngpu check: {d.get('device_name')}, torch {d.get('torch')}, {result['seconds']:.0f} s; "
          f"{args.out}/gpu_check.md")
    for name, sec in result["sections"].items():
        print()
        title = f"{name}: {sec['status']} ({sec.get('seconds', 0):.1f} s)"
        if sec.get("rows"):
            print_figures(title, sec["rows"], 44)
        else:
            print(title)
    print(json.dumps(result, default=str))
    return result


if __name__ == "__main__":
    sys.exit(0 if main()["ok"] else 1)

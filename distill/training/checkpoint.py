"""Training checkpoints: an HF model directory plus the state to resume exactly.

``RUN/epoch_<k>/`` and ``RUN/step_<n>/`` (layout 2, ``LAYOUT_VERSION``) hold ``config.json`` and
``model.safetensors`` (``distill.qwen3.hf_io``; in ``checkpoint.dtype``), the tokenizer and chat
template, ``generation_config.json`` (the stop set and the run's sampling), ``run_config.json``,
``checkpoint.json`` (``INFO_FILE``, written last) and ``resume/`` (``RESUME_DIR``: the sharded DCP
model and optimizer state, the scheduler, each rank's RNG). ``save_training_checkpoint`` writes
one atomically (collective; a second name of the same step is hard links to the first);
``load_resume_state`` restores it (collective; the old layout 1 too) after checking every field of
``checkpoint.json`` against the state it describes, and runs no code from it
(``distill.training.safe_dcp``, ``torch.load(weights_only=True)``); ``latest_checkpoint`` finds the
newest that resumes, passing over damaged ones (``checkpoint_defect``). The layout, the atomic
write, what a resume checks and refuses, and fault injection are in docs/checkpoints.md.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pickle
import random
import re
import shutil
import tempfile
import warnings

import numpy as np
import torch
import torch.distributed.checkpoint as dcp

from distill.qwen3 import hf_io
from distill.qwen3.config import Qwen3Config, read_json_object
from distill.qwen3.tokenizer import eos_token_ids, pad_token_id, save_tokenizer
from distill.training import distributed as dd
from distill.training import safe_dcp
from distill.training.config import RunConfig, from_dict, to_dict
from distill.training.presets import MODEL_PRESETS, model_preset
from planning_eval.files import atomic_write_text, disk_full, umask_mode

__all__ = ["save_checkpoint", "save_training_checkpoint", "load_resume_state", "read_checkpoint_info",
           "resumable", "checkpoint_defect", "export_dtype", "with_stop_ids", "generation_config",
           "read_generation_config",
           "write_run_config", "atomic_write_text", "load_trainer_state", "load_run_config", "rng_state",
           "set_rng_state", "latest_checkpoint", "STATE_FILE", "INFO_FILE", "RESUME_DIR", "LAYOUT_VERSION",
           "RUN_CONFIG_FILE", "GENERATION_CONFIG_FILE"]

STATE_FILE = "trainer_state.pt"  # layout 1 (before DCP): the whole resume state in one file
INFO_FILE = "checkpoint.json"
RESUME_DIR = "resume"
LAYOUT_VERSION = 2
RUN_CONFIG_FILE = "run_config.json"
GENERATION_CONFIG_FILE = "generation_config.json"
_DCP_DIR = "dcp"
_SCHEDULER_FILE = "scheduler.pt"
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def with_stop_ids(model_config, tokenizer):
    """``model_config`` with ``eos_token_id`` = ``<|im_end|>`` and ``pad_token_id`` = ``<|endoftext|>``
    where they are unset (a real Qwen3 chat config already has its own, which are kept)."""
    eos = model_config.eos_token_id if model_config.eos_token_id is not None else eos_token_ids(tokenizer)[0]
    pad = model_config.pad_token_id if model_config.pad_token_id is not None else pad_token_id(tokenizer)
    return dataclasses.replace(model_config, eos_token_id=eos, pad_token_id=pad)


def generation_config(tokenizer, sampling=None, base: dict | None = None) -> dict:
    """The ``generation_config.json`` of a checkpoint: ``base`` (the source model's), then the stop
    set (ours first, any further ids of ``base`` kept), the pad id and, with a
    ``distill.training.config.SamplingConfig``, its sampling settings."""
    gen = dict(base or {})
    old = gen.get("eos_token_id")
    old = [] if old is None else [old] if isinstance(old, int) else list(old)
    eos = list(eos_token_ids(tokenizer))
    eos += [i for i in old if i not in eos]
    gen.update(eos_token_id=eos if len(eos) > 1 else eos[0], pad_token_id=pad_token_id(tokenizer))
    if sampling is not None:
        gen.update(do_sample=True, temperature=sampling.temperature, top_k=sampling.top_k, top_p=sampling.top_p,
                   max_new_tokens=sampling.max_new_tokens)
    return dict(sorted(gen.items()))


def read_generation_config(model_dir: str | os.PathLike) -> dict | None:
    """A model directory's generation_config.json as a dict (None when it has none)."""
    fn = os.path.join(os.fspath(model_dir), GENERATION_CONFIG_FILE)
    return read_json_object(fn) if os.path.isfile(fn) else None


def export_dtype(choice: str, source: str) -> torch.dtype:
    """The dtype of a checkpoint's model.safetensors for ``checkpoint.dtype`` = ``choice``;
    "source": the dtype that the student ``source`` (a model preset or a model directory) declares."""
    if choice in ("float32", "bfloat16"):
        return _DTYPES[choice]
    if choice != "source":
        raise ValueError(f"checkpoint.dtype must be one of ('source', 'float32', 'bfloat16'), got {choice!r}")
    declared = (model_preset(source) if source in MODEL_PRESETS else Qwen3Config.from_json(source)).torch_dtype
    if declared not in _DTYPES:
        raise ValueError(f"checkpoint.dtype=source: {source} declares dtype {declared!r}, which a checkpoint is not "
                         "written in; pass --checkpoint.dtype=float32 or --checkpoint.dtype=bfloat16")
    return _DTYPES[declared]


def rng_state(cuda_devices=None) -> dict:
    """Every RNG's state in tensors and plain containers (what ``torch.load(weights_only=True)`` reads).
    ``cuda``: {device index: state} for ``cuda_devices`` (default: the current device) when CUDA is
    in use by this process (never initialises CUDA, nor a context on a device the process does not use)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    cuda = None
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        devices = [torch.cuda.current_device()] if cuda_devices is None else list(cuda_devices)
        cuda = {int(i): torch.cuda.get_rng_state(int(i)) for i in devices}
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "cuda": cuda}


def set_rng_state(state: dict) -> list[int]:
    """Restore ``rng_state()``'s states; returns the CUDA devices restored. The CUDA states are
    restored only for devices this process has (a state saved with more devices, or on a GPU
    machine and resumed on CPU, restores what is present and skips the rest). The old layout's list
    (``torch.cuda.get_rng_state_all``) counts as devices 0, 1, ..."""
    torch.set_rng_state(state["torch"])
    python = state["python"]
    random.setstate((python[0], tuple(python[1]), python[2]))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    cuda = state.get("cuda")
    if cuda is None or not torch.cuda.is_available():
        return []
    if isinstance(cuda, (list, tuple)):
        cuda = dict(enumerate(cuda))
    present = torch.cuda.device_count()
    restored = []
    for i, s in sorted(cuda.items()):
        if 0 <= int(i) < present:
            torch.cuda.set_rng_state(s, int(i))
            restored.append(int(i))
    return restored


def write_run_config(path: str, cfg: RunConfig) -> None:
    atomic_write_text(path, json.dumps(to_dict(cfg), indent=2) + "\n")


FAULT_ENV = "DRIVE_DISTILL_FAULT"


def _fault_point(path: str, point: str) -> None:
    """Fault injection for the tests: with ``DRIVE_DISTILL_FAULT=<checkpoint name>:<point>`` the
    process dies (as ``kill -9`` would) at that point of writing that checkpoint. Points: ``resume``
    (the resume state of every rank written, the model directory not), ``weights`` (the resume state
    and model.safetensors written, the rest not), ``state`` (all files written, not yet moved into
    place), ``swap`` (an older checkpoint of the same name moved aside, the new one not yet in
    place). A name written as hard links to another passes ``weights`` and ``state`` too."""
    if os.environ.get(FAULT_ENV) == f"{os.path.basename(path)}:{point}":
        os._exit(137)


def _new_temp(path: str) -> str:
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=parent, prefix="." + os.path.basename(path) + ".tmp-")
    os.chmod(tmp, umask_mode(directory=True))  # mkdtemp makes it owner-only
    return tmp


def _move_into_place(tmp: str, path: str) -> None:
    """``tmp`` -> ``path``; an older ``path`` is moved aside first and removed once the new one is in."""
    if os.path.exists(path):  # replacing an older checkpoint of the same name
        old = tempfile.mkdtemp(dir=os.path.dirname(path), prefix="." + os.path.basename(path) + ".old-")
        os.replace(path, os.path.join(old, "x"))
        _fault_point(path, "swap")
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, path)


def _write_model_dir(tmp: str, path: str, *, model_state: dict, model_config, tokenizer, run_config,
                     base_generation) -> None:
    """The HF part of a checkpoint into ``tmp`` (``path``: its final name, for the fault points)."""
    dtype = str(next(iter(model_state.values())).dtype).replace("torch.", "")
    config = dataclasses.replace(with_stop_ids(model_config, tokenizer), torch_dtype=dtype)
    hf_io.save_hf_checkpoint(tmp, config.to_hf_dict(), model_state)
    _fault_point(path, "weights")
    save_tokenizer(tokenizer, tmp)
    gen = generation_config(tokenizer, None if run_config is None else run_config.sampling, base_generation)
    atomic_write_text(os.path.join(tmp, GENERATION_CONFIG_FILE), json.dumps(gen, indent=2) + "\n")
    if run_config is not None:
        write_run_config(os.path.join(tmp, RUN_CONFIG_FILE), run_config)


def save_checkpoint(path: str | os.PathLike, *, model_state: dict, model_config, tokenizer,
                    run_config: RunConfig | None, base_generation: dict | None = None) -> None:
    """Write one model directory atomically, no resume state (one process; the trainer writes its
    checkpoints with ``save_training_checkpoint``).

    Args:
        model_state: full state dict, our parameter names (``distill.qwen3.model.CausalLM``), any device;
            written in its dtype.
        model_config: ``distill.qwen3.model.Qwen3Config`` of the student.
        tokenizer: a ``transformers`` tokenizer (saved with its chat template).
        run_config: written as run_config.json, its sampling settings into generation_config.json;
            None for a model directory that no run wrote (no run_config.json, stop ids only).
        base_generation: the source model's generation_config.json fields, kept where ours are silent.
    """
    path = os.path.abspath(os.fspath(path))
    tmp = None
    try:
        tmp = _new_temp(path)
        _write_model_dir(tmp, path, model_state=model_state, model_config=model_config, tokenizer=tokenizer,
                         run_config=run_config, base_generation=base_generation)
        _fault_point(path, "state")
        _move_into_place(tmp, path)
    except BaseException as e:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        err = disk_full(e, path)
        if err is e:
            raise
        raise err from None


def _link_tree(src: str, dst: str, path: str) -> None:
    """Hard links in ``dst`` to every file under ``src`` (copies where linking fails), the weights first."""
    for root, dirs, files in os.walk(src):
        dirs.sort()
        rel = os.path.relpath(root, src)
        target = dst if rel == "." else os.path.join(dst, rel)
        os.makedirs(target, exist_ok=True)
        for name in sorted(files, key=lambda n: (n != "model.safetensors", n)):
            a, b = os.path.join(root, name), os.path.join(target, name)
            try:
                os.link(a, b)
            except OSError:  # no hard links here (another filesystem, a FAT volume): a copy
                shutil.copy2(a, b)
            if rel == "." and name == "model.safetensors":
                _fault_point(path, "weights")


@contextlib.contextmanager
def _single_process_quiet():
    """DCP warns on every save / load without a process group, which is what one process means here."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is disabled, unavailable or uninitialized")
        yield


def _agree(failed: bool, d, what: str, error: BaseException | None) -> None:
    """Every rank learns whether any rank failed (a collective under the process group's timeout);
    then each raises: its own error, or one naming ``what`` and the other rank."""
    if dd.any_rank(failed, d):
        if error is not None:
            raise error
        raise RuntimeError(f"writing {what} failed on another rank (its log has the error); nothing was moved "
                           "into place")


def save_training_checkpoint(paths, *, model: torch.nn.Module, optim: torch.optim.Optimizer, sched, d,
                             model_config, tokenizer, run_config: RunConfig, step: int, epoch: float,
                             dtype: torch.dtype | None = None, save_state: bool = True,
                             data_fingerprint: dict | None = None, base_generation: dict | None = None) -> None:
    """Write one training checkpoint under each of ``paths`` (the layout above): collective, every
    rank calls it with the same arguments.

    Args:
        paths: the checkpoint directories of this step (``epoch_<k>``, ``step_<n>``); the first is
            written, the others are hard links to it.
        model, optim, sched: the (FSDP2-sharded, or plain) student, its AdamW and its LR schedule.
        d: ``distill.training.distributed.Dist``.
        dtype: of model.safetensors (``export_dtype``; None: the parameters' own, fp32).
        save_state: write ``resume/`` (False: a model directory with its checkpoint.json only).
        data_fingerprint: ``distill.training.run_dir.data_fingerprint`` of the training file.
    """
    paths = [os.path.abspath(os.fspath(p)) for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths)]
    if not paths:
        raise ValueError("save_training_checkpoint: no path given")
    first = paths[0]
    export = dd.export_state_dict(model, d, dtype)  # collective; full on rank 0 only
    tmp, error = None, None
    if d.is_main:
        try:
            tmp = _new_temp(first)
            if save_state:
                os.makedirs(os.path.join(tmp, RESUME_DIR, _DCP_DIR))
        except BaseException as e:
            error = disk_full(e, first)
    tmp = dd.broadcast_object(tmp, d)
    if tmp is None:
        if error is not None:
            raise error
        raise RuntimeError(f"rank 0 could not create the temporary directory of {first}")
    try:
        error = None
        if save_state:
            try:
                with _single_process_quiet():
                    dcp.save(dd.resume_state_dict(model, optim), no_dist=not d.enabled,
                             checkpoint_id=os.path.join(tmp, RESUME_DIR, _DCP_DIR))
                devices = [d.device.index] if d.device.type == "cuda" else None
                torch.save(rng_state(devices), os.path.join(tmp, RESUME_DIR, f"rng_{d.rank}.pt"))
            except BaseException as e:
                error = disk_full(e, first)
            _agree(error is not None, d, first, error)
            _fault_point(first, "resume")
        if d.is_main:
            try:
                _write_model_dir(tmp, first, model_state=export, model_config=model_config, tokenizer=tokenizer,
                                 run_config=run_config, base_generation=base_generation)
                if save_state:
                    torch.save({"scheduler": sched.state_dict()}, os.path.join(tmp, RESUME_DIR, _SCHEDULER_FILE))
                saved_dtype = str(next(iter(export.values())).dtype).replace("torch.", "")
                info = {"layout": LAYOUT_VERSION, "step": int(step), "epoch": float(epoch),
                        "world_size": d.world_size, "dtype": saved_dtype,
                        "resume": RESUME_DIR if save_state else None, "data_fingerprint": data_fingerprint}
                atomic_write_text(os.path.join(tmp, INFO_FILE), json.dumps(info, indent=2) + "\n")
                _fault_point(first, "state")
                _move_into_place(tmp, first)
                tmp = None
                for other in paths[1:]:
                    link = _new_temp(other)
                    try:
                        _link_tree(first, link, other)
                        _fault_point(other, "state")
                        _move_into_place(link, other)
                    except BaseException:
                        shutil.rmtree(link, ignore_errors=True)
                        raise
            except BaseException as e:
                error = disk_full(e, first)
        _agree(error is not None, d, first, error)
    finally:
        if d.is_main and tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def load_run_config(path: str | os.PathLike) -> RunConfig:
    fn = os.path.join(os.fspath(path), RUN_CONFIG_FILE)
    if not os.path.isfile(fn):
        raise FileNotFoundError(f"{path} is not a training checkpoint: no {RUN_CONFIG_FILE}")
    with open(fn) as f:
        try:
            return from_dict(json.load(f))
        except json.JSONDecodeError as e:
            raise ValueError(f"{fn} is not valid JSON: {e}") from None


def _load_state(fn: str) -> dict:
    """``torch.load`` with ``weights_only=True``: tensors and plain containers only, so a state file
    placed in a run folder cannot run code when it is read."""
    try:
        state = torch.load(fn, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise ValueError(f"{fn}: refused to load: it holds objects other than tensors and plain containers "
                         f"(a resume state this project did not write, or one from an older version): "
                         f"{str(e).splitlines()[0]}") from None
    except (RuntimeError, EOFError, OSError) as e:
        raise ValueError(f"{fn} is not a readable resume state (truncated or corrupt?): {e}") from None
    if not isinstance(state, dict):
        raise ValueError(f"{fn}: a resume state must be a dict, got {type(state).__name__}")
    return state


def load_trainer_state(path: str | os.PathLike) -> dict:
    """The old layout's (layout 1) ``trainer_state.pt``: step, optimizer (full), scheduler, rng."""
    fn = os.path.join(os.fspath(path), STATE_FILE)
    if not os.path.isfile(fn):
        raise FileNotFoundError(f"{path} has no {STATE_FILE} (written with checkpoint.save_state=false?)")
    state = _load_state(fn)
    for key in ("step", "optimizer", "scheduler", "rng"):
        if key not in state:
            raise ValueError(f"{fn} lacks the field {key!r}")
    return state


def read_checkpoint_info(path: str | os.PathLike) -> dict | None:
    """``checkpoint.json`` of a checkpoint directory (None when it has none: a model directory, or
    a checkpoint of the old layout); ValueError naming the file when it is malformed."""
    fn = os.path.join(os.fspath(path), INFO_FILE)
    if not os.path.isfile(fn):
        return None
    info = read_json_object(fn)
    for key in ("layout", "step", "resume"):
        if key not in info:
            raise ValueError(f"{fn} lacks the field {key!r}")
    if info["layout"] != LAYOUT_VERSION:
        raise ValueError(f"{fn}: checkpoint layout {info['layout']!r}, this version reads layout {LAYOUT_VERSION} "
                         f"(and the old {STATE_FILE}); resume it with the version that wrote it")
    if not isinstance(info["step"], int) or isinstance(info["step"], bool) or info["step"] < 0:
        raise ValueError(f"{fn}: step must be an integer >= 0, got {info['step']!r}")
    return info


def _safetensors_dtypes(path: str) -> set[str] | None:
    """The dtypes (``checkpoint.json``'s names) of a model directory's safetensors, read from the
    files' headers only; None when it has none or a header is unreadable (its load names that)."""
    names = {"F32": "float32", "BF16": "bfloat16", "F16": "float16", "F64": "float64"}
    index = os.path.join(path, "model.safetensors.index.json")
    try:
        if os.path.isfile(index):
            with open(index) as f:
                files = sorted(set(json.load(f)["weight_map"].values()))
        else:
            files = ["model.safetensors"]
        found = set()
        for name in files:
            with open(os.path.join(path, name), "rb") as f:
                header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
            found |= {names.get(v["dtype"], v["dtype"]) for k, v in header.items() if k != "__metadata__"}
        return found
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def checkpoint_defect(path: str | os.PathLike) -> str | None:
    """Why the checkpoint ``path`` cannot resume, or None when it can: no resume state
    (``checkpoint.save_state=false``, a model directory), or a damaged one (a missing or truncated
    file, an unreadable ``.metadata``). Cheap: the files' presence and sizes and the ``.metadata``
    (allow-list unpickler), not the shards' contents. Raises for what is never passed over: a
    malformed ``checkpoint.json`` or one of another layout (``read_checkpoint_info``), and a
    ``.metadata`` refused for what it would run (``safe_dcp.ResumeStateRefused``)."""
    path = os.fspath(path)
    info = read_checkpoint_info(path)
    if info is None:
        if os.path.isfile(os.path.join(path, STATE_FILE)):
            return None
        return f"no resume state: neither {INFO_FILE} nor {STATE_FILE} (a model directory, not a training checkpoint)"
    if info["resume"] is None:
        return "no resume state: written with checkpoint.save_state=false"
    if info["resume"] != RESUME_DIR:
        return f"{os.path.join(path, INFO_FILE)}: resume is {info['resume']!r}, this project writes {RESUME_DIR!r}"
    folder = os.path.join(path, RESUME_DIR)
    dcp_dir = os.path.join(folder, _DCP_DIR)
    try:
        md = safe_dcp.read_metadata(dcp_dir, path)
    except safe_dcp.ResumeStateRefused:
        raise
    except safe_dcp.ResumeStateError as e:
        return str(e)
    damage = safe_dcp.shard_damage(dcp_dir, md, path)
    if damage:
        return damage
    for name in (_SCHEDULER_FILE, "rng_0.pt"):
        if not os.path.isfile(os.path.join(folder, name)):
            return f"{os.path.join(folder, name)} is missing"
    return None


def resumable(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a checkpoint with an intact resume state (layout 2, or the old
    ``trainer_state.pt``): ``checkpoint_defect`` finds nothing."""
    return checkpoint_defect(path) is None


def _refuse(fn: str, what: str, recorded, found, where: str, path: str) -> ValueError:
    return ValueError(f"--resume {path}: refused: {fn} says {what} {recorded!r}, but {where} has {found!r}; "
                      f"{INFO_FILE} does not describe the state next to it (edited, or files of two checkpoints "
                      f"mixed){safe_dcp.hard_link_note(fn, path)}")


def _check_sched_step(path: str, step: int, sched_state: dict, sched_fn: str, fn: str) -> None:
    """``step`` (what ``fn`` records) against the LR schedule's own step count in ``sched_fn``."""
    if sched_state.get("last_epoch") != step:
        raise _refuse(fn, "step", step, sched_state.get("last_epoch"), f"{sched_fn} (the LR schedule's last_epoch)",
                      path)
    if sched_state.get("_step_count") not in (None, step + 1):
        raise _refuse(fn, "step", step, sched_state["_step_count"] - 1,
                      f"{sched_fn} (the LR schedule's _step_count - 1)", path)


def _check_optim_step(path: str, step: int, optim_state, where: str, fn: str) -> None:
    """``step`` (what ``fn`` records) against AdamW's per-parameter ``step`` in ``optim_state``."""
    per_param = optim_state.get("state", {}) if isinstance(optim_state, dict) else {}
    for name, s in per_param.items():
        value = s.get("step") if isinstance(s, dict) else None
        if value is None:
            continue
        value = float(value.item() if isinstance(value, torch.Tensor) else value)
        if value != step:
            raise _refuse(fn, "step", step, int(value) if value.is_integer() else value,
                          f"{where} (AdamW's step of {name})", path)


def _check_info(path: str, info: dict, folder: str, total: int | None) -> None:
    """The fields of a layout-2 ``checkpoint.json`` that the files next to it can confirm, before
    any of the state is loaded: step <= the run's ``total``, epoch = step / the steps per epoch of
    the checkpoint's own config and data, the world size = its RNG files and shard files, dtype =
    model.safetensors'. ValueError naming the field, the files and both values."""
    fn = os.path.join(path, INFO_FILE)
    step = info["step"]
    if total is not None and step > total:
        raise ValueError(f"--resume {path}: refused: {fn} says step {step}, past this run's {total} steps "
                         "(train.max_steps, or train.epochs x the steps per epoch of the training data): it is not "
                         "a checkpoint of this run")
    fp, run_config = info.get("data_fingerprint"), os.path.join(path, RUN_CONFIG_FILE)
    if "epoch" in info and isinstance(fp, dict) and isinstance(fp.get("examples"), int) and os.path.isfile(run_config):
        per_epoch = fp["examples"] // load_run_config(path).train.batch_size
        if per_epoch > 0 and not (isinstance(info["epoch"], (int, float)) and
                                  abs(info["epoch"] * per_epoch - step) < 1e-6):
            raise _refuse(fn, "epoch", info["epoch"], step / per_epoch,
                          f"step {step} / {per_epoch} steps per epoch ({fp['examples']} examples, train.batch_size "
                          f"of {run_config})", path)
    world = info.get("world_size")
    if world is not None:
        rng = sorted(int(m.group(1)) for m in (re.fullmatch(r"rng_(\d+)\.pt", n) for n in os.listdir(folder)) if m)
        if rng != list(range(world)):
            raise _refuse(fn, "world_size", world, len(rng), f"{folder} (rng_<rank>.pt files: ranks {rng})", path)
        dcp_dir = os.path.join(folder, _DCP_DIR)
        shard_ranks = sorted({int(m.group(1)) for m in map(safe_dcp.SHARD_NAME.fullmatch, os.listdir(dcp_dir)) if m})
        if shard_ranks and shard_ranks[-1] >= world:
            raise _refuse(fn, "world_size", world, shard_ranks[-1] + 1, f"{dcp_dir} (shard files of ranks "
                          f"{shard_ranks})", path)
    dtypes = _safetensors_dtypes(path)
    if info.get("dtype") is not None and dtypes is not None and dtypes != {info["dtype"]}:
        raise _refuse(fn, "dtype", info["dtype"], ", ".join(sorted(dtypes)), os.path.join(path, "model.safetensors"),
                      path)


def _agree_load(failed: bool, d, path: str, error: BaseException | None) -> None:
    """Every rank learns whether any rank failed to load ``path`` (a collective); then each raises."""
    if dd.any_rank(failed, d):
        if error is not None:
            raise error
        raise RuntimeError(f"--resume {path}: loading the resume state failed on another rank (its log has the "
                           "error)")


def _load_layout1(path: str, *, model, optim, sched, d, log, total: int | None) -> dict:
    """``load_resume_state`` of a layout-1 checkpoint (one ``trainer_state.pt``): the full optimizer
    state on every rank; the weights are those the model was built from."""
    if not os.path.isfile(os.path.join(path, STATE_FILE)):
        raise FileNotFoundError(f"{path} has no resume state: neither {INFO_FILE} nor {STATE_FILE} "
                                "(a model directory, not a training checkpoint)")
    fn = os.path.join(path, STATE_FILE)
    state = load_trainer_state(path)
    if total is not None:
        if int(state["step"]) > total:
            raise ValueError(f"--resume {path}: refused: {fn} says step {state['step']}, past this run's {total} "
                             "steps: it is not a checkpoint of this run")
        _check_sched_step(path, int(state["step"]), state["scheduler"], fn, fn)
        _check_optim_step(path, int(state["step"]), state["optimizer"], fn, fn)
    log(f"resuming {path}: a checkpoint of the old layout (one {STATE_FILE}: the full optimizer state is "
        "loaded on every rank); this run's next checkpoints use the sharded layout")
    dd.load_optim_state_dict(model, optim, state["optimizer"], d)
    sched.load_state_dict(state["scheduler"])
    set_rng_state(state["rng"])
    return {"step": int(state["step"]), "data_fingerprint": state.get("data_fingerprint"),
            "world_size": state.get("world_size"), "layout": 1}


def load_resume_state(path: str | os.PathLike, *, model: torch.nn.Module, optim: torch.optim.Optimizer, sched, d,
                      log=print, total: int | None = None) -> dict:
    """Restore ``model`` (its fp32 master weights), ``optim``, ``sched`` and this rank's RNG from the
    checkpoint ``path`` (collective: every rank calls it). Returns {"step", "data_fingerprint" (None
    if not recorded), "world_size" (None if not recorded), "layout"}.

    Layout 2: each rank reads its own shards through DCP (resharded when the world size differs)
    and its own RNG file (rank 0's where it has none). Layout 1 (``trainer_state.pt``): the full
    optimizer state on every rank; the weights are those the model was built from (the
    checkpoint's fp32 safetensors).

    Nothing runs code: the DCP folder loads through ``distill.training.safe_dcp`` (an allow-list unpickler for
    ``.metadata``, ``weights_only`` for its non-tensor entries), every other file with
    ``torch.load(weights_only=True)``. Damage (a missing, truncated or corrupt file) is an error
    naming the file, and the other checkpoints that share it as a hard link.

    ``total``: the resuming run's number of steps. Given (the trainer does), ``checkpoint.json`` must
    agree with the state it describes before anything is restored (``_check_info``), its step with
    the LR schedule's and AdamW's step counts, and the step must not be past ``total``; otherwise a
    ValueError names the field, the file and both values. None restores the state as recorded."""
    path = os.fspath(path)
    info = read_checkpoint_info(path)
    if info is None:
        return _load_layout1(path, model=model, optim=optim, sched=sched, d=d, log=log, total=total)
    folder = os.path.join(path, RESUME_DIR)
    dcp_dir = os.path.join(folder, _DCP_DIR)
    sched_fn = os.path.join(folder, _SCHEDULER_FILE)
    error, sched_state = None, None
    try:  # every check that reads no shard first, agreed by all ranks before the collective load
        defect = checkpoint_defect(path)
        if defect is not None:
            raise FileNotFoundError(f"--resume {path}: {defect}")
        sched_state = _load_state(sched_fn)["scheduler"]
        if total is not None:
            _check_info(path, info, folder, total)
            _check_sched_step(path, info["step"], sched_state, sched_fn, os.path.join(path, INFO_FILE))
    except (ValueError, KeyError, OSError) as e:
        error = e if not isinstance(e, KeyError) else ValueError(f"{sched_fn} lacks the field {e}")
    _agree_load(error is not None, d, path, error)
    state = dd.resume_state_dict(model, optim)
    try:
        with _single_process_quiet():
            safe_dcp.load(state, dcp_dir, no_dist=not d.enabled, checkpoint=path)
        if total is not None:
            _check_optim_step(path, info["step"], state["optim"], f"{dcp_dir} (rank {d.rank}'s shards)",
                              os.path.join(path, INFO_FILE))
    except ValueError as e:  # safe_dcp.ResumeStateError (the file named), a refusal of _check_optim_step
        error = e
    except Exception as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        error = ValueError(f"{dcp_dir} is not a readable resume state of this model and optimizer (truncated, "
                           f"corrupt or another model?): {type(e).__name__}: {first}")
    _agree_load(error is not None, d, path, error)
    dd.load_resume_state_dict(model, optim, state)
    sched.load_state_dict(sched_state)
    saved_world = info.get("world_size")
    if isinstance(saved_world, int) and saved_world < d.world_size:
        log(f"{path} was written on {saved_world} rank(s): ranks {saved_world}-{d.world_size - 1} start from rank "
            "0's RNG state")
    own = os.path.join(folder, f"rng_{d.rank}.pt")
    set_rng_state(_load_state(own if os.path.isfile(own) else os.path.join(folder, "rng_0.pt")))
    return {"step": info["step"], "data_fingerprint": info.get("data_fingerprint"),
            "world_size": info.get("world_size"), "layout": info["layout"]}


def latest_checkpoint(run_dir: str | os.PathLike, passed_over: list | None = None) -> str | None:
    """The resumable checkpoint of ``run_dir`` with the highest step (``epoch_<k>`` before
    ``step_<n>`` of the same step), or None. The step is read from each ``checkpoint.json``; a
    checkpoint of the old layout has none, and its ``trainer_state.pt`` is loaded for it.

    A newer checkpoint whose resume state is damaged or absent (``checkpoint_defect``) is passed
    over for the next older one; ``passed_over`` (a list) receives (path, step, why) for each. A
    malformed ``checkpoint.json`` and a refused ``.metadata`` are raised, never passed over."""
    run_dir = os.fspath(run_dir)
    if not os.path.isdir(run_dir):
        return None
    found = []
    for name in sorted(os.listdir(run_dir)):
        p = os.path.join(run_dir, name)
        if not ((name.startswith("epoch_") or name.startswith("step_")) and os.path.isdir(p)):
            continue
        info = read_checkpoint_info(p)
        if info is not None:
            found.append((info["step"], name, p))
        elif os.path.isfile(os.path.join(p, STATE_FILE)):
            found.append((int(_load_state(os.path.join(p, STATE_FILE))["step"]), name, p))
    for step, _name, p in sorted(found, key=lambda t: (-t[0], t[1])):
        why = checkpoint_defect(p)
        if why is None:
            return p
        if passed_over is not None:
            passed_over.append((p, step, why))
    return None

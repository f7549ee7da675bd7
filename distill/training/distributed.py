"""Process group, FSDP2 sharding and the collectives the training loop needs.

``setup`` -> ``Dist`` (a process group under torchrun, with ``dist.timeout_minutes``, and with
``dist.replicate`` > 1 the 2-D (replicate, shard) mesh of hybrid sharding; a single process
otherwise), ``shard_model`` (FSDP2 per decoder block, then the root, over the flat or the 2-D
mesh; ``hidden_states`` an FSDP forward method), ``gather_for_inference`` (the rollouts'
full-weight copy), ``clip_grad_norm`` (the global norm), the DCP resume state
(``resume_state_dict`` / ``load_resume_state_dict``, each rank its own shards),
``export_state_dict`` (the consolidated weights on rank 0), and ``broadcast_object`` /
``any_rank``; all trivial in one process. The contract of each is in docs/training.md ("The
process group and FSDP2"); launching on several nodes and choosing ``dist.replicate``: docs/launch.md.
"""
from __future__ import annotations

import datetime
import gc
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    get_state_dict,
    set_optimizer_state_dict,
    set_state_dict,
)
from torch.distributed.device_mesh import DeviceMesh, init_device_mesh
from torch.distributed.fsdp import FSDPModule, MixedPrecisionPolicy, fully_shard, register_fsdp_forward_method
from torch.distributed.tensor import DTensor

__all__ = ["Dist", "setup", "hybrid_mesh", "check_replicate", "teardown", "shard_model", "fsdp_units",
           "set_grad_sync", "gather_for_inference", "all_reduce_sum", "clip_grad_norm", "model_state_dict",
           "optim_state_dict", "load_optim_state_dict", "resume_state_dict", "load_resume_state_dict",
           "export_state_dict", "broadcast_object", "any_rank", "DEFAULT_TIMEOUT_MINUTES"]

DEFAULT_TIMEOUT_MINUTES = 60.0  # distill.training.config.DistConfig.timeout_minutes


@dataclass(frozen=True)
class Dist:
    """This process's place in the run. ``replicate``: the hybrid-sharding degree (``dist.replicate``);
    ``mesh``: its 2-D (replicate, shard) mesh when replicate > 1, else None (flat FSDP over the world)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    replicate: int = 1
    mesh: DeviceMesh | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def check_replicate(replicate: int, world_size: int) -> int:
    """The shard group size ``world_size / replicate``; a ValueError when ``replicate`` does not divide it."""
    if not (isinstance(replicate, int) and replicate >= 1 and world_size % replicate == 0):
        divisors = [k for k in range(1, world_size + 1) if world_size % k == 0]
        raise ValueError(f"dist.replicate={replicate!r} does not divide the world size {world_size}: the student is "
                         f"sharded over world / replicate ranks; choose one of {divisors}")
    return world_size // replicate


def hybrid_mesh(device_type: str, world_size: int, replicate: int) -> DeviceMesh:
    """The 2-D mesh of hybrid sharding: ``replicate`` groups of ``world_size / replicate`` consecutive
    ranks (one node's ranks under torchrun when replicate = nodes); dims ("replicate", "shard")."""
    shard = check_replicate(replicate, world_size)
    return init_device_mesh(device_type, (replicate, shard), mesh_dim_names=("replicate", "shard"))


def setup(device: str | None = None, timeout_minutes: float = DEFAULT_TIMEOUT_MINUTES, replicate: int = 1) -> Dist:
    """Initialise from torchrun's environment; a plain process gets a single-rank ``Dist``.
    ``timeout_minutes``: the process group's timeout (every collective and barrier). ``replicate``:
    the hybrid-sharding degree, which must divide the world size (> 1: the 2-D mesh is built here)."""
    if not (isinstance(timeout_minutes, (int, float)) and 0 < timeout_minutes < float("inf")):
        raise ValueError(f"dist.timeout_minutes must be a finite number > 0, got {timeout_minutes!r}")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    check_replicate(replicate, world)  # before any process group exists: every rank refuses alike
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise ValueError(f"model.device={device!r} but no CUDA device is available")
    dev = torch.device("cuda", local) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo", timeout=datetime.timedelta(minutes=timeout_minutes),
                                device_id=dev if use_cuda else None)
    mesh = hybrid_mesh(dev.type, world, replicate) if replicate > 1 else None
    return Dist(rank, world, local, dev, replicate, mesh)


def teardown() -> None:
    """Destroy the process group, after a garbage collection: FSDP modules live in reference
    cycles, and one freed after its process group is gone can abort the process at exit."""
    if dist.is_initialized():
        gc.collect()
        dist.destroy_process_group()


def fsdp_units(model: torch.nn.Module) -> list:
    return [m for m in model.modules() if isinstance(m, FSDPModule)]


def shard_model(model: torch.nn.Module, *, param_dtype: torch.dtype | None = None, reshard_after_forward=True,
                device: torch.device | str | None = None, mesh: DeviceMesh | None = None):
    """FSDP2 per decoder block + root; returns the (same, now sharded) model. ``mesh``: a 2-D
    (replicate, shard) mesh (``Dist.mesh``) shards inside each group and replicates across them
    (HSDP); None: one flat mesh over the world, of ``device``'s type (FSDP's default mesh takes the
    accelerator's type, so a gloo/CPU run on a machine with a GPU would otherwise get a CUDA mesh),
    or FSDP's default when ``device`` is None too."""
    if mesh is None and device is not None:
        mesh = init_device_mesh(torch.device(device).type, (dist.get_world_size(),))
    mp = MixedPrecisionPolicy(param_dtype=param_dtype, reduce_dtype=torch.float32 if param_dtype else None)
    for layer in model.layers:
        fully_shard(layer, mesh=mesh, mp_policy=mp, reshard_after_forward=reshard_after_forward)
    # The root (embedding, tied head, final norm) keeps FSDP's root default: unsharded after
    # forward, so ``lm_head_weight`` read after ``hidden_states`` is the full weight.
    fully_shard(model, mesh=mesh, mp_policy=mp)
    register_fsdp_forward_method(model, "hidden_states")
    return model


def set_grad_sync(model: torch.nn.Module, enabled: bool) -> None:
    """Gradient accumulation: skip the reduce-scatter on all but the last micro-batch."""
    for unit in fsdp_units(model):
        unit.set_requires_gradient_sync(enabled, recurse=False)


@torch.no_grad()
def gather_for_inference(model: torch.nn.Module, copy: torch.nn.Module) -> None:
    """Copy the sharded ``model``'s full weights into ``copy`` (same architecture, plain tensors):
    one all-gather per FSDP unit, then every unit is resharded."""
    units = fsdp_units(model)
    handles = [u.unshard(async_op=True) for u in units]
    for h in handles:
        if h is not None:
            h.wait()
    try:
        dst = dict(copy.named_parameters())
        for name, p in model.named_parameters():
            dst[name].copy_(p.detach().to_local() if hasattr(p, "to_local") else p.detach())
    finally:
        for u in units:
            u.reshard()


def all_reduce_sum(x: torch.Tensor, d: Dist) -> torch.Tensor:
    """Sum over every rank (the default group: the data-parallel ranks in any layout, flat or hybrid)."""
    if d.enabled:
        dist.all_reduce(x, op=dist.ReduceOp.SUM)
    return x


@torch.no_grad()
def clip_grad_norm(params, max_norm: float | None, d: Dist) -> float:
    """Global L2 norm of the gradients (over shards and ranks); clips in place when max_norm. Under
    hybrid sharding the replicas hold the same shards, so the squares are summed over one shard group."""
    grads = [p.grad for p in params if p.grad is not None]
    local = [g.to_local() if hasattr(g, "to_local") else g for g in grads]
    sq = torch.zeros((), dtype=torch.float32, device=local[0].device if local else "cpu")
    for g in local:
        sq += g.detach().float().pow(2).sum()
    if d.mesh is not None:
        dist.all_reduce(sq, op=dist.ReduceOp.SUM, group=d.mesh.get_group("shard"))
    else:
        all_reduce_sum(sq, d)
    norm = sq.sqrt()
    if max_norm is not None:
        coef = torch.clamp(max_norm / (norm + 1e-6), max=1.0)
        for g in local:
            g.mul_(coef.to(g.dtype))
    return float(norm)


def model_state_dict(model: torch.nn.Module, d: Dist) -> dict:
    """Full CPU state dict (our parameter names); collective under FSDP, complete on rank 0 (torch's
    ``cpu_offload`` keeps the full tensors on rank 0 only)."""
    if not d.enabled:
        return {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def optim_state_dict(model: torch.nn.Module, optim: torch.optim.Optimizer, d: Dist) -> dict:
    """Full, FQN-keyed optimizer state on CPU (identical layout for any world size)."""
    return get_optimizer_state_dict(model, optim, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def load_optim_state_dict(model: torch.nn.Module, optim: torch.optim.Optimizer, state: dict, d: Dist) -> None:
    set_optimizer_state_dict(model, optim, optim_state_dict=state, options=StateDictOptions(full_state_dict=True))


def resume_state_dict(model: torch.nn.Module, optim: torch.optim.Optimizer) -> dict:
    """``{"model": ..., "optim": ...}`` for ``dcp.save`` / ``dcp.load``: FQN-keyed, each rank's own
    shards (no gather). Also what ``dcp.load`` fills in place: a fresh optimizer gets its state
    initialised first (torch's zero-gradient step at lr 0, which changes no parameter)."""
    msd, osd = get_state_dict(model, optim)
    return {"model": msd, "optim": osd}


def load_resume_state_dict(model: torch.nn.Module, optim: torch.optim.Optimizer, state: dict) -> None:
    """Put a ``resume_state_dict`` that ``dcp.load`` filled back into the model and the optimizer."""
    set_state_dict(model, optim, model_state_dict=state["model"], optim_state_dict=state["optim"])


@torch.no_grad()
def export_state_dict(model: torch.nn.Module, d: Dist, dtype: torch.dtype | None = None) -> dict:
    """The full weights (our names) on rank 0's CPU, floating tensors in ``dtype`` (None: as they
    are); empty on the other ranks. Under FSDP one parameter is all-gathered at a time (a
    collective: every rank calls it), so neither the device nor rank 0's host holds the model in
    fp32 when ``dtype`` is narrower."""
    out = {}
    for name, t in model.state_dict().items():
        if isinstance(t, DTensor):
            t = t.full_tensor()
        if not d.is_main:
            continue
        t = t.detach()
        cast = dtype if dtype is not None and t.is_floating_point() else t.dtype
        out[name] = t.to("cpu", cast)
    return out


def broadcast_object(obj, d: Dist, src: int = 0):
    """``obj`` of rank ``src`` on every rank (picklable objects; the object itself in one process)."""
    if not d.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def any_rank(flag: bool, d: Dist) -> bool:
    """True on every rank when ``flag`` is true on any rank (one all-reduce; a barrier as well)."""
    if not d.enabled:
        return bool(flag)
    t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=d.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return bool(t.item())

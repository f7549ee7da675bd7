"""Process group, FSDP2 sharding and the collectives the training loop needs.

Contract:
  * ``setup()`` -> ``Dist``: under torchrun (WORLD_SIZE > 1) initialises nccl on CUDA, gloo on CPU;
    otherwise a single process with no process group. ``Dist.is_main`` gates logging and writes.
  * ``shard_model(model, param_dtype=None)``: FSDP2 ``fully_shard`` per decoder block, then the
    root (the embedding, tied LM head and final norm form one unit), and ``hidden_states``
    registered as an FSDP forward method so the loop can feed (hidden states, ``lm_head_weight``)
    to a fused loss. ``param_dtype=torch.bfloat16``: bf16 compute with fp32 gradient reduction
    (the fp32 master weights stay in the shards).
  * ``gather_for_inference(model, copy)``: one all-gather per FSDP unit (``unshard``), copy the
    full weights into a plain inference model, reshard. Rollouts then run locally with no
    per-step collectives (docs/benchmarks.md D2).
  * FSDP2's reduce-scatter AVERAGES over ranks; the loop multiplies its per-rank loss by the world
    size so that sum-over-global-tokens / N_global is what the shards receive (exact for powers of 2).
  * ``clip_grad_norm`` is the global norm over all shards (one all-reduce), with torch's formula
    coef = min(1, max_norm / (norm + 1e-6)).
  * ``model_state_dict`` / ``optim_state_dict`` / ``load_optim_state_dict``: full (unsharded,
    FQN-keyed) states on CPU, so a checkpoint resumes under any world size.
"""
from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["Dist", "setup", "teardown", "shard_model", "fsdp_units", "set_grad_sync", "gather_for_inference",
           "all_reduce_sum", "clip_grad_norm", "model_state_dict", "optim_state_dict", "load_optim_state_dict"]


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def setup(device: str | None = None) -> Dist:
    """Initialise from torchrun's environment; a plain process gets a single-rank ``Dist``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise ValueError(f"model.device={device!r} but no CUDA device is available")
    dev = torch.device("cuda", local) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo", timeout=datetime.timedelta(minutes=30),
                                device_id=dev if use_cuda else None)
    return Dist(rank, world, local, dev)


def teardown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def fsdp_units(model: torch.nn.Module) -> list:
    from torch.distributed.fsdp import FSDPModule

    return [m for m in model.modules() if isinstance(m, FSDPModule)]


def shard_model(model: torch.nn.Module, *, param_dtype: torch.dtype | None = None, reshard_after_forward=True,
                device: torch.device | str | None = None):
    """FSDP2 per decoder block + root; returns the (same, now sharded) model. ``device``: the
    run's device, whose type sets the mesh (FSDP's default mesh takes the accelerator's type, so
    a gloo/CPU run on a machine with a GPU would otherwise get a CUDA mesh); None: FSDP's default."""
    import torch.distributed as dist
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard, register_fsdp_forward_method

    mesh = None if device is None else init_device_mesh(torch.device(device).type, (dist.get_world_size(),))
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
    if d.enabled:
        dist.all_reduce(x, op=dist.ReduceOp.SUM)
    return x


@torch.no_grad()
def clip_grad_norm(params, max_norm: float | None, d: Dist) -> float:
    """Global L2 norm of the gradients (over shards and ranks); clips in place when max_norm."""
    grads = [p.grad for p in params if p.grad is not None]
    local = [g.to_local() if hasattr(g, "to_local") else g for g in grads]
    sq = torch.zeros((), dtype=torch.float32, device=local[0].device if local else "cpu")
    for g in local:
        sq += g.detach().float().pow(2).sum()
    norm = all_reduce_sum(sq, d).sqrt()
    if max_norm is not None:
        coef = torch.clamp(max_norm / (norm + 1e-6), max=1.0)
        for g in local:
            g.mul_(coef.to(g.dtype))
    return float(norm)


def model_state_dict(model: torch.nn.Module, d: Dist) -> dict:
    """Full CPU state dict (our parameter names); collective under FSDP, valid on every rank."""
    if not d.enabled:
        return {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def optim_state_dict(model: torch.nn.Module, optim: torch.optim.Optimizer, d: Dist) -> dict:
    """Full, FQN-keyed optimizer state on CPU (identical layout for any world size)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict

    return get_optimizer_state_dict(model, optim, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def load_optim_state_dict(model: torch.nn.Module, optim: torch.optim.Optimizer, state: dict, d: Dist) -> None:
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

    set_optimizer_state_dict(model, optim, optim_state_dict=state, options=StateDictOptions(full_state_dict=True))

"""Benchmark L2-L4 (docs/benchmarks.md): fused chunked losses vs plain logits + autograd.

For each case the plain variant is ``logits = hidden @ weight.T`` (teacher logits under no_grad)
followed by the plain loss with autograd; the fused variant is the ``fused_linear_*`` function.
Each variant runs forward + backward (gradients w.r.t. student hidden and LM-head weight).

Peak extra memory: every variant runs in a fresh subprocess with ``MALLOC_MMAP_THRESHOLD_=65536``
(so glibc returns every large free to the OS and RSS follows live bytes). After the inputs are
allocated and a tiny warm-up has run, the kernel's peak-RSS counter is reset
(``/proc/self/clear_refs``); peak extra = VmHWM after one fwd+bwd - VmRSS before it. It counts
everything the process touched, including op-internal temporaries and the .grad buffers.
(Fallback where clear_refs is unavailable: ru_maxrss minus the RSS before the run.)
Wall time: one more subprocess holds both variants and alternates them, ``--reps`` fwd+bwd runs
each after a warm-up; the minimum per variant is reported (robust to other load on the machine).

Usage: python bench/losses.py [--quick] [--reps 3] [--chunk-size C]
Prints a table and, last, one JSON line with the figures.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# this script's own folder would shadow the ``losses`` package (the script is bench/losses.py)
sys.path[:] = [ROOT] + [x for x in sys.path if os.path.abspath(x or ".") != HERE]


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _make_step(kind: str, variant: str, n: int, v: int, h: int, chunk_size, seed: int = 0):
    """Inputs and a closure running one fwd+bwd; the inputs live as long as the closure."""
    import torch
    import torch.nn.functional as F

    from losses import (
        fused_linear_advantage,
        fused_linear_cross_entropy,
        fused_linear_jsd,
        generalized_jsd,
        sampled_token_advantage,
    )

    g = torch.Generator().manual_seed(seed)
    hs = torch.randn(n, h, generator=g) / h**0.5
    ht = torch.randn(n, h, generator=g) / h**0.5
    ws = torch.randn(v, h, generator=g) * 2
    wt = torch.randn(v, h, generator=g) * 2
    y = torch.randint(0, v, (n,), generator=g)
    hs.requires_grad_(True)
    ws.requires_grad_(True)

    def step():
        hs.grad = ws.grad = None
        if variant == "fused":
            if kind == "jsd":
                loss = fused_linear_jsd(hs, ws, ht, wt, chunk_size=chunk_size)
            elif kind == "advantage":
                loss = fused_linear_advantage(hs, ws, ht, wt, y, chunk_size=chunk_size)
            else:
                loss = fused_linear_cross_entropy(hs, ws, y, chunk_size=chunk_size)
        else:
            zs = hs @ ws.T  # (N, V)
            if kind == "ce":
                loss = F.cross_entropy(zs, y)
            else:
                with torch.no_grad():
                    zt = ht @ wt.T  # (N, V)
                loss = generalized_jsd(zs, zt) if kind == "jsd" else sampled_token_advantage(zs, zt, y)
                del zt
            del zs
        loss.backward()
        return float(loss)

    return step


def memory_worker(kind, variant, n, v, h, chunk_size) -> dict:
    """Peak extra memory of one fwd+bwd (run in a fresh process)."""
    import torch

    step = _make_step(kind, variant, n, v, h, chunk_size)
    _make_step(kind, variant, 64, 512, 16, chunk_size)()  # warm-up: op dispatch, thread pools
    exact = _reset_peak()
    before = _status_kb("VmRSS")
    loss = step()
    peak_kb = _status_kb("VmHWM") if exact else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"peak_extra_mb": (peak_kb - before) / 1024, "loss": loss,
            "method": "VmHWM-reset" if exact else "ru_maxrss", "threads": torch.get_num_threads()}


def timing_worker(kind, n, v, h, chunk_size, reps) -> dict:
    """Both variants in one process, alternated, so a noisy neighbour hits both alike; min of reps."""
    steps = {variant: _make_step(kind, variant, n, v, h, chunk_size) for variant in ("plain", "fused")}
    times = {variant: [] for variant in steps}
    for variant, step in steps.items():
        step()  # warm-up
    for _ in range(reps):
        for variant, step in steps.items():
            t0 = time.perf_counter()
            step()
            times[variant].append(time.perf_counter() - t0)
    return {variant: min(ts) for variant, ts in times.items()}


def _worker(args: list[str]):
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536")
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", *args], env=env,
                         capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"worker {args} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small shapes (seconds), not the benchmark's")
    p.add_argument("--reps", type=int, default=3, help="timed fwd+bwd runs per variant (minimum reported)")
    p.add_argument("--chunk-size", type=int, default=0, help="rows per chunk; 0 = the library default")
    p.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        what, kind, n, v, h, c, extra = args.worker
        shape = (int(n), int(v), int(h), int(c) or None)
        out = memory_worker(kind, extra, *shape) if what == "memory" else timing_worker(kind, *shape, int(extra))
        print(json.dumps(out))
        return {}

    from losses import default_chunk_size

    h = 256
    if args.quick:
        cases = [("L2/L3", "jsd", 1024, 16384, args.reps), ("adv", "advantage", 1024, 16384, args.reps),
                 ("ce", "ce", 1024, 16384, args.reps), ("L4", "jsd", 256, 151936, 0)]
    else:
        cases = [("L2/L3", "jsd", 2048, 32768, args.reps), ("adv", "advantage", 2048, 32768, args.reps),
                 ("ce", "ce", 2048, 32768, args.reps), ("L4", "jsd", 1024, 151936, 0)]
    targets = {} if args.quick else {"L2/L3": (0.15, 1.3), "L4": (0.2, None)}  # the targets' shapes only
    rows, figures = [], {"bench": "losses", "quick": args.quick, "hidden": h}
    header = f"{'case':6} {'loss':9} {'tokens':>6} {'V':>7} {'chunk':>5} | {'plain MB':>9} {'fused MB':>9} " \
             f"{'ratio':>6} {'target':>6} | {'plain s':>7} {'fused s':>7} {'ratio':>5} {'target':>6}"
    for name, kind, n, v, reps in cases:
        chunk = args.chunk_size or default_chunk_size(v)
        common = [kind, str(n), str(v), str(h), str(chunk)]
        plain = _worker(["memory", *common, "plain"])
        fused = _worker(["memory", *common, "fused"])
        timed = _worker(["timing", *common, str(reps)]) if reps else {"plain": None, "fused": None}
        plain["time_s"], fused["time_s"] = timed["plain"], timed["fused"]
        mem_ratio = fused["peak_extra_mb"] / plain["peak_extra_mb"]
        time_ratio = fused["time_s"] / plain["time_s"] if reps else None
        mem_t, time_t = targets.get(name, (None, None))
        rows.append(
            f"{name:6} {kind:9} {n:>6} {v:>7} {chunk:>5} | "
            f"{plain['peak_extra_mb']:>9.1f} {fused['peak_extra_mb']:>9.1f} "
            f"{mem_ratio:>6.3f} {('<=' + str(mem_t)) if mem_t else '-':>6} | "
            f"{plain['time_s'] or float('nan'):>7.2f} {fused['time_s'] or float('nan'):>7.2f} "
            f"{time_ratio or float('nan'):>5.2f} {('<=' + str(time_t)) if time_t else '-':>6}"
        )
        key = name.split("/")[0] if name.startswith("L") else name
        figures[key] = {
            "loss": kind, "tokens": n, "vocab": v, "chunk_size": chunk,
            "plain_peak_extra_mb": round(plain["peak_extra_mb"], 1),
            "fused_peak_extra_mb": round(fused["peak_extra_mb"], 1),
            "mem_ratio": round(mem_ratio, 4), "plain_s": plain["time_s"] and round(plain["time_s"], 3),
            "fused_s": fused["time_s"] and round(fused["time_s"], 3), "time_ratio": time_ratio and round(time_ratio, 3),
            "loss_rel_diff": abs(fused["loss"] - plain["loss"]) / abs(plain["loss"]),
        }
        figures["memory_method"], figures["threads"] = fused["method"], fused["threads"]
    print(f"losses benchmark ({'quick' if args.quick else 'full'}), hidden {h}, fp32, "
          f"torch threads {figures['threads']}, peak extra memory by {figures['memory_method']}")
    print(header)
    print("-" * len(header))
    for row in rows:
        print(row)
    if not args.quick:
        figures["L2_ok"] = figures["L2"]["mem_ratio"] <= 0.15
        figures["L3_ok"] = figures["L2"]["time_ratio"] <= 1.3
        figures["L4_ok"] = figures["L4"]["mem_ratio"] <= 0.2
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()

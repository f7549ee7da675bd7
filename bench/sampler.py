"""Sampler benchmark (docs/benchmarks.md S1-S6 and G1): rollout.generate vs HF generate, side by side.

    python bench/sampler.py                                  # CPU, reference tiny model
    python bench/sampler.py --device cuda --preset qwen3-1.7b-shape --dtype bfloat16 --cuda-graph

Figures (same process, same weights, same prompts: 8 ragged left-padded prompts of 16-96 tokens):
  S1  greedy tokens identical to HF generate (64 new tokens)            target: every row
  S2  tokens/s ours / HF generate (eager and sdpa, default cache), B 8, 128 new   >= 1.5x CPU, 3x GPU
  S3  tokens/s ours at batch 8 / batch 1 (128 new)                      >= 4x
  S4  batch rows vs each prompt alone: greedy tokens, max |logprob diff|   same; <= 1e-4
  S5  time per token at 512 new / at 32 new (batch 8)                   <= 1.5
  S6  max |sampler logprob - teacher-forced logprob| (temperature 0.9)  <= 1e-4
  SR  tokens/s with per-row seeds / with one seed (B 8, 128 new, T 0.9)  ~1x (info)
  S7  GPT-Driver-length prompts (B 8: one 250-token shared prefix, the system message's share, + 250-450
      tokens of each row's own; 160 new, per-row seeds, T 0.9, and greedy): tokens/s with the shared prefix
      (the default) / without (``share_prefix=False``), and with ``--baseline DIR`` (a source tree of an
      older commit, e.g. ``git archive HEAD | tar -x -C DIR``) the same rollouts through that tree's
      ``rollout`` and ``distill/qwen3/model.py`` in this process, with whether its tokens are identical.
      ``--rollout-threads N`` runs this tree's S7 rollouts at ``num_threads=N`` (the trainer's
      ``sampling.rollout_threads``) while the baseline keeps the process's thread count.
  SD  with ``--baseline``: one cached decode step (B 8, a 700-token context) of this tree's model and of
      the baseline's, same weights, 30 interleaved rounds of 50 steps: the median of the per-round
      ratios baseline / ours, and whether the logits are identical (the decode forward alone, which the
      rollout-level S7 cannot resolve below ~10% on a noisy machine).
  BW  decode step time at context ~C and the achieved memory bandwidth
      (weight bytes + KV bytes read per step) / step time; on a GPU with a known peak, the
      utilisation (G1: >= 50% at batch 8 and 64, context ~1.3k).
Timings are the best of --repeats runs after one warm-up. Prints a table, then one JSON line.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from _common import print_figures, sync  # also puts the repository root on sys.path

from distill.qwen3.hf_io import hf_name
from distill.qwen3.model import CausalLM, Qwen3Config
from rollout import KVCache, generate

PRESETS = {
    "tiny": dict(vocab_size=8192, hidden_size=256, intermediate_size=768, num_hidden_layers=4,
                 num_attention_heads=4, num_key_value_heads=2, head_dim=64, tie_word_embeddings=True),
    "tiny-student": dict(vocab_size=1024, hidden_size=64, intermediate_size=192, num_hidden_layers=3,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=32, tie_word_embeddings=True),
    "qwen3-1.7b-shape": dict(vocab_size=151936, hidden_size=2048, intermediate_size=6144, num_hidden_layers=28,
                             num_attention_heads=16, num_key_value_heads=8, head_dim=128, tie_word_embeddings=True),
}
PEAK_GBPS = {"H100": 3350.0, "H200": 4800.0}


def round_times(fns, device, rounds, *, calls=1, round_warmup=0, alternate=False):
    """{name: [seconds per call, one per round]}: after one untimed call of each, the functions run
    interleaved round by round (``alternate``: in reverse order every other round), each
    ``round_warmup`` untimed then ``calls`` timed times per round, so a load spike on a shared
    machine hits every contender alike."""
    names = list(fns)
    for fn in fns.values():
        fn()  # warm-up
    times = {k: [] for k in names}
    for r in range(rounds):
        for k in (names[::-1] if alternate and r % 2 else names):
            for _ in range(round_warmup):
                fns[k]()
            sync(device)
            t0 = time.perf_counter()
            for _ in range(calls):
                fns[k]()
            sync(device)
            times[k].append((time.perf_counter() - t0) / calls)
    return times


def best_times(fns, device, repeats):
    """{name: best wall time} over ``repeats`` interleaved rounds after one warm-up (``round_times``)."""
    return {k: min(v) for k, v in round_times(fns, device, repeats).items()}


def load_baseline(root):
    """``(generate, CausalLM, KVCache)`` of another source tree's ``rollout`` package and
    ``distill/qwen3/model.py``, imported under other names (``baseline_rollout``, ``baseline_model``) next
    to this tree's."""
    import glob
    import os
    import sys
    import types

    pkg = types.ModuleType("baseline_rollout")
    pkg.__path__ = []
    sys.modules["baseline_rollout"] = pkg
    for name in ("kv_cache", "sampling", "sampler", "__init__"):
        path = os.path.join(root, "rollout", f"{name}.py")
        if not os.path.exists(path):
            continue
        src = open(path).read().replace("from rollout.", "from baseline_rollout.")
        mod = pkg if name == "__init__" else types.ModuleType(f"baseline_rollout.{name}")
        mod.__file__ = path
        sys.modules[mod.__name__] = mod
        exec(compile(src, path, "exec"), mod.__dict__)
        if name != "__init__":
            setattr(pkg, name, mod)
    assert glob.glob(os.path.join(root, "distill", "model.py")), f"{root}: no distill/qwen3/model.py"
    model_mod = types.ModuleType("baseline_model")
    sys.modules["baseline_model"] = model_mod
    path = os.path.join(root, "distill", "model.py")
    exec(compile(open(path).read(), path, "exec"), model_mod.__dict__)
    return pkg.generate, model_mod.CausalLM, pkg.kv_cache.KVCache


def decode_step_ab(models, caches, vocab, device, *, batch=8, context=700, rounds=30, steps=50):
    """SD: ({name: per-round mean seconds of one cached decode step}, whether every model's logits
    equal the first's) for ``models`` (name -> model) with their own cache classes (``caches``),
    after a prefill of the same random ``context`` tokens (``round_times``, the order alternating)."""
    g = torch.Generator().manual_seed(11)
    ids = torch.randint(1, vocab, (batch, context), generator=g).to(device)
    tok = torch.randint(1, vocab, (batch, 1), generator=g).to(device)
    pos = torch.arange(context, device=device).expand(batch, context)
    steps_fn, logits = {}, {}
    with torch.inference_mode():
        for name, model in models.items():
            layers, kv, dim = model.kv_layout()
            p = next(model.parameters())
            cache = caches[name](layers, batch, context + 1, kv, dim, dtype=p.dtype, device=device)
            cache.open(torch.ones(batch, context, dtype=torch.bool, device=device))
            model.forward_cached(ids, pos, cache, last_only=True)

            def step(model=model, cache=cache):
                cache.length = context  # the same step again: the slot after the prefill
                cache.open_decode()
                return model.forward_cached(tok, pos[:, -1:] + 1, cache)
            logits[name] = step().clone()
            steps_fn[name] = step
        times = round_times(steps_fn, device, rounds, calls=steps, round_warmup=3, alternate=True)
    first = next(iter(logits.values()))
    return times, all(torch.equal(first, v) for v in logits.values())


def gpt_driver_prompts(n, vocab, seed, shared=250, lo=250, hi=450):
    g = torch.Generator().manual_seed(seed)
    prefix = torch.randint(1, vocab, (shared,), generator=g).tolist()
    lens = torch.randint(lo, hi + 1, (n,), generator=g).tolist()
    return [prefix + torch.randint(1, vocab, (k,), generator=g).tolist() for k in lens]


def best_time(fn, device, repeats):
    return best_times({"f": fn}, device, repeats)["f"]


def ragged_prompts(n, lo, hi, vocab, seed):
    g = torch.Generator().manual_seed(seed)
    lens = torch.randint(lo, hi + 1, (n,), generator=g).tolist()
    lens[0], lens[-1] = lo, hi
    return [torch.randint(1, vocab, (k,), generator=g).tolist() for k in lens]


def left_pad(prompts, device):
    P = max(map(len, prompts))
    ids = torch.zeros(len(prompts), P, dtype=torch.long)
    mask = torch.zeros_like(ids)
    for i, p in enumerate(prompts):
        ids[i, P - len(p):], mask[i, P - len(p):] = torch.tensor(p), 1
    return ids.to(device), mask.to(device)


def build_hf(model, attn, dtype, device):
    import transformers

    cfg = transformers.Qwen3Config(**{k: v for k, v in model.config.to_hf_dict().items()
                                      if k not in ("architectures", "model_type", "dtype", "torch_dtype")})
    cfg._attn_implementation = attn
    with torch.device(device):
        hf = transformers.Qwen3ForCausalLM(cfg).to(dtype).eval()
    state = {hf_name(k): v for k, v in model.state_dict().items()}
    if model.lm_head is None:
        state["lm_head.weight"] = model.embed_tokens.weight
    hf.load_state_dict(state, strict=True)
    return hf


def hf_generate(hf, prompts, new_tokens, device):
    ids, mask = left_pad(prompts, device)
    with torch.inference_mode():
        return hf.generate(ids, attention_mask=mask, max_new_tokens=new_tokens, min_new_tokens=new_tokens,
                           do_sample=False, eos_token_id=None, pad_token_id=0, top_k=None, top_p=None,
                           temperature=None)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    ap.add_argument("--cuda-graph", action="store_true", help="use the CUDA-graph decode step (CUDA only)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--bw-batches", default=None, help="comma list; default 8 on CPU, 8,64 on CUDA")
    ap.add_argument("--bw-context", type=int, default=1300)
    ap.add_argument("--bw-new", type=int, default=32)
    ap.add_argument("--peak-gbps", type=float, default=None, help="peak memory bandwidth for utilisation")
    ap.add_argument("--skip-hf", action="store_true")
    ap.add_argument("--baseline", default=None, help="S7: an older source tree to time side by side")
    ap.add_argument("--only-s7", action="store_true", help="run S7 alone")
    ap.add_argument("--rollout-threads", type=int, default=None,
                    help="S7: this tree's rollouts at num_threads=N (the trainer's sampling.rollout_threads); "
                         "the baseline keeps the process's threads")
    args = ap.parse_args()

    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    torch.manual_seed(0)
    cfg = Qwen3Config(**PRESETS[args.preset], rope_theta=1e6, initializer_range=0.1)
    with torch.device(device):
        model = CausalLM(cfg, seed=0)
    model = model.to(dtype).eval()
    vocab, graph = cfg.vocab_size, args.cuda_graph
    prompts8 = ragged_prompts(8, 16, 96, vocab, seed=0)

    def ours(ps, n):
        return generate(model, ps, max_new_tokens=n, temperature=0, cuda_graph=graph)

    rows, res = [], {"bench": "sampler", "device": torch.cuda.get_device_name(device) if device.type == "cuda"
                     else "cpu", "preset": args.preset, "dtype": args.dtype, "cuda_graph": graph,
                     "threads": torch.get_num_threads(), "rollout_threads": args.rollout_threads}

    # ---- S7: GPT-Driver-length prompts with a shared prefix (and an older tree side by side) ------
    gd = gpt_driver_prompts(8, vocab, seed=7)
    s7 = {}
    if args.baseline:
        base_generate, base_cls, base_cache = load_baseline(args.baseline)
        with torch.device(device):
            base_model = base_cls(cfg, seed=0)
        base_model = base_model.to(dtype).eval()
        base_model.load_state_dict(model.state_dict())
    nt = args.rollout_threads
    for mode, kw in (("sampled", dict(temperature=0.9, seed=list(range(8)))), ("greedy", dict(temperature=0))):
        fns7 = {"shared": lambda kw=kw: generate(model, gd, max_new_tokens=160, cuda_graph=graph, num_threads=nt, **kw),
                "unshared": lambda kw=kw: generate(model, gd, max_new_tokens=160, cuda_graph=graph, share_prefix=False,
                                                   num_threads=nt, **kw)}
        if args.baseline:
            fns7["baseline"] = lambda kw=kw: base_generate(base_model, gd, max_new_tokens=160, **kw)
        t = best_times(fns7, device, args.repeats)
        outs = {k: f() for k, f in fns7.items()}
        for k in fns7:
            res[f"S7_{mode}_{k}_tok_s"] = 8 * 160 / t[k]
        res[f"S7_{mode}_shared_vs_unshared"] = t["unshared"] / t["shared"]
        res[f"S7_{mode}_identical_unshared"] = bool(torch.equal(outs["shared"].tokens, outs["unshared"].tokens))
        line = f"{t['unshared'] / t['shared']:.2f}x (tokens identical: {res[f'S7_{mode}_identical_unshared']})"
        if args.baseline:
            res[f"S7_{mode}_vs_baseline"] = t["baseline"] / t["shared"]
            res[f"S7_{mode}_identical_baseline"] = bool(torch.equal(outs["shared"].tokens, outs["baseline"].tokens))
            s7[mode] = (f"{res[f'S7_{mode}_vs_baseline']:.2f}x (identical: {res[f'S7_{mode}_identical_baseline']}); "
                        f"vs no sharing {line}")
        else:
            s7[mode] = f"vs no sharing {line}"
        rows.append((f"S7 {mode} B8 GPT-Driver-length, ours / baseline", s7[mode], ">= 2x"))
    if args.baseline:  # SD: the decode forward alone, this tree against the baseline
        times, same = decode_step_ab({"ours": model, "baseline": base_model}, {"ours": KVCache, "baseline": base_cache},
                                     vocab, device)
        ratio = statistics.median(b / o for b, o in zip(times["baseline"], times["ours"]))
        res.update(SD_step_ms=statistics.median(times["ours"]) * 1e3,
                   SD_baseline_step_ms=statistics.median(times["baseline"]) * 1e3, SD_vs_baseline=ratio,
                   SD_identical_logits=same)
        rows.append(("SD decode step B8 ctx 700, baseline / ours (median of 30 rounds)",
                     f"{ratio:.3f}x ({res['SD_baseline_step_ms']:.2f} / {res['SD_step_ms']:.2f} ms; "
                     f"logits identical: {same})", "-"))
    if args.only_s7:
        print_figures(f"sampler benchmark (S7): {res['device']}, preset {args.preset}, threads {res['threads']}",
                      rows, 60)
        print(json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in res.items()}))
        return

    # ---- S1 / S2 / S3: vs HF generate, batch scaling (all timed interleaved) --------------------
    fns = {"ours8": lambda: ours(prompts8, 128), "ours1": lambda: ours(prompts8[-1:], 128)}
    if not args.skip_hf:
        hf_eager = build_hf(model, "eager", dtype, device)
        hf_sdpa = build_hf(model, "sdpa", dtype, device)
        mine = ours(prompts8, 64)
        ref = hf_generate(hf_eager, prompts8, 64, device)
        res["S1_identical_rows"] = int((mine.tokens == ref).all(dim=1).sum())
        rows.append(("S1 greedy rows identical to HF (64 new)", f"{res['S1_identical_rows']}/8", "8/8"))
        fns["hf_eager"] = lambda: hf_generate(hf_eager, prompts8, 128, device)
        fns["hf_sdpa"] = lambda: hf_generate(hf_sdpa, prompts8, 128, device)
    t = best_times(fns, device, args.repeats)
    res["S2_ours_tok_s"] = 8 * 128 / t["ours8"]
    if not args.skip_hf:
        for attn in ("eager", "sdpa"):
            res[f"S2_hf_{attn}_tok_s"] = 8 * 128 / t[f"hf_{attn}"]
            res[f"S2_ratio_{attn}"] = res["S2_ours_tok_s"] / res[f"S2_hf_{attn}_tok_s"]
        del hf_eager, hf_sdpa, fns
        rows.append(("S2 tok/s ours / HF eager (B8, 128 new)",
                     f"{res['S2_ours_tok_s']:.0f} / {res['S2_hf_eager_tok_s']:.0f} = {res['S2_ratio_eager']:.2f}x",
                     ">= 1.5x CPU, 3x GPU"))
        rows.append(("S2 tok/s ours / HF sdpa", f"{res['S2_ratio_sdpa']:.2f}x", "(info)"))
    res["S3_tok_s_b1"] = 128 / t["ours1"]
    res["S3_ratio"] = res["S2_ours_tok_s"] / res["S3_tok_s_b1"]
    rows.append(("S3 tok/s batch 8 / batch 1", f"{res['S3_ratio']:.2f}x", ">= 4x"))

    # ---- S4: batch invariance -------------------------------------------------------------------
    batch = ours(prompts8, 64)
    same, err = 0, 0.0
    for b, p in enumerate(prompts8):
        alone = ours([p], 64)
        same += batch.completions[b] == alone.completions[0]
        err = max(err, (batch.logprobs[b, -64:] - alone.logprobs[0, -64:]).abs().max().item())
    res["S4_identical_rows"], res["S4_max_logprob_err"] = same, err
    rows.append(("S4 rows equal to prompt alone; max |dlogp|", f"{same}/8; {err:.1e}", "8/8; <= 1e-4"))

    # ---- S5: cost per token vs length ----------------------------------------------------------
    t = best_times({32: lambda: ours(prompts8, 32), 512: lambda: ours(prompts8, 512)}, device, args.repeats)
    t32, t512 = t[32] / 32, t[512] / 512
    res["S5_ms_per_step_32"], res["S5_ms_per_step_512"] = 1e3 * t32, 1e3 * t512
    res["S5_ratio"] = t512 / t32
    rows.append(("S5 time/token 512 new / 32 new", f"{t512 * 1e3:.2f} / {t32 * 1e3:.2f} ms = {res['S5_ratio']:.2f}",
                 "<= 1.5"))

    # ---- S6: sampler logprobs vs teacher forcing -------------------------------------------------
    r = generate(model, prompts8, max_new_tokens=64, temperature=0.9, seed=0, cuda_graph=graph)
    with torch.inference_mode():
        logits = model(r.tokens, attention_mask=r.attention_mask).float()[:, :-1] / 0.9
    tf = torch.log_softmax(logits, -1).gather(-1, r.tokens[:, 1:, None])[..., 0]
    m = r.completion_mask[:, 1:]
    res["S6_max_err"] = (tf[m] - r.logprobs[:, 1:][m]).abs().max().item()
    rows.append(("S6 max |logprob - teacher-forced| (T=0.9)", f"{res['S6_max_err']:.1e}", "<= 1e-4 (fp32)"))

    # ---- SR: per-row seeds (one generator per row) vs one seed for the batch ---------------------
    def sampled(seed):
        return generate(model, prompts8, max_new_tokens=128, temperature=0.9, seed=seed, cuda_graph=graph)

    t = best_times({"one": lambda: sampled(0), "rows": lambda: sampled(list(range(8)))}, device, args.repeats)
    res["SR_one_seed_tok_s"], res["SR_per_row_tok_s"] = 8 * 128 / t["one"], 8 * 128 / t["rows"]
    res["SR_ratio"] = t["one"] / t["rows"]
    rows.append(("SR tok/s per-row seeds / one seed (B8, T=0.9)",
                 f"{res['SR_per_row_tok_s']:.0f} / {res['SR_one_seed_tok_s']:.0f} = {res['SR_ratio']:.2f}x",
                 "~1x (info)"))

    # ---- BW / G1: achieved memory bandwidth at long context -------------------------------------
    batches = [int(b) for b in (args.bw_batches or ("8,64" if device.type == "cuda" else "8")).split(",")]
    elt = torch.finfo(dtype).bits // 8
    weight_bytes = model.num_parameters() * elt
    if model.lm_head is not None:
        weight_bytes -= model.embed_tokens.weight.numel() * elt  # the untied embedding is gathered, not read
    kv_per_token = 2 * cfg.num_hidden_layers * cfg.num_key_value_heads * cfg.head_dim * elt
    peak = args.peak_gbps or next((v for k, v in PEAK_GBPS.items() if k in res["device"]), None)
    n_new = args.bw_new
    for B in batches:
        ps = [torch.randint(1, vocab, (args.bw_context,), generator=torch.Generator().manual_seed(b)).tolist()
              for b in range(B)]
        t = best_times({"full": lambda: ours(ps, n_new + 1), "prefill": lambda: ours(ps, 1)}, device, args.repeats)
        step = (t["full"] - t["prefill"]) / n_new
        ctx = args.bw_context + n_new / 2
        gbps = (weight_bytes + kv_per_token * B * ctx) / step / 1e9
        res[f"BW_b{B}_step_ms"], res[f"BW_b{B}_GBps"] = 1e3 * step, gbps
        util = f", {100 * gbps / peak:.0f}% of {peak:.0f}" if peak else ""
        if peak:
            res[f"BW_b{B}_util"] = gbps / peak
        rows.append((f"BW decode step B{B} ctx~{args.bw_context}", f"{step * 1e3:.2f} ms, {gbps:.1f} GB/s{util}",
                     ">= 50% (G1, GPU)"))

    print_figures(f"sampler benchmark: {res['device']}, preset {args.preset}, {args.dtype}, threads "
                  f"{res['threads']}, cuda_graph={graph}", rows, 36)
    print(json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in res.items()}))


if __name__ == "__main__":
    main()

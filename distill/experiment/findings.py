"""The findings a report states, computed from its numbers: the paper's three (ordering,
closeness, dynamics), the teacher against constant velocity and the prompt's physics, every row that collapsed, the
controls, the closed loop, the students as the teacher's drafts and their gradient norms.

Contract: each finding is ``{"id", "holds", "text", ...its numbers}``; ``holds`` is True, False or
None (a measurement with no verdict). ``findings`` takes the aggregate and rows of
``distill.experiment.rows`` and the val sweeps by stage name; it states what this run shows and
nothing else.
"""
from __future__ import annotations

from distill.experiment.recipes import STUDENT_ROWS, STUDENT_RUNS, split_name
from distill.experiment.rows import METRICS, TITLES, get, num, pm, seed_range, stat

__all__ = ["findings", "grad_norm_finding", "COLLAPSE_RATE", "CLOSENESS"]

COLLAPSE_RATE = 0.5  # a run whose test answers fail to parse at least this often has collapsed
CLOSENESS = 0.15  # GKD within this share of its teacher's L2 is close (the paper: 5%)


def _mean(agg: dict, name: str, metric: str):
    return (agg.get(name, {}).get(metric) or {}).get("mean")


def _separated(a: dict, b: dict) -> str:
    """Whether two seed spreads overlap (mean ± sd), for the texts."""
    if a["sd"] is None or b["sd"] is None:
        return ""
    apart = a["mean"] + a["sd"] < b["mean"] - b["sd"] or b["mean"] + b["sd"] < a["mean"] - a["sd"]
    return "separated by more than their spread" if apart else "within each other's spread"


def _teacher_vs_constant_velocity(agg: dict) -> list[dict]:
    t, cv = _mean(agg, "teacher", "stp3_l2_avg"), _mean(agg, "constant_velocity", "stp3_l2_avg")
    if t is None or cv is None:
        return []
    st = agg["teacher"]["stp3_l2_avg"]
    return [{"id": "teacher_vs_constant_velocity", "holds": t < cv,
             "text": f"The teacher {'beats' if t < cv else 'does not beat'} the constant-velocity baseline on "
                     f"ST-P3 average L2: {TITLES['teacher']} {pm(st)}{seed_range(st)} m vs {cv:.3f} m "
                     f"({100 * (cv - t) / cv:+.0f}% of the baseline), teacher seeds: {agg['teacher']['n_seeds']}."}]


def _teacher_vs_prompt_physics(agg: dict) -> list[dict]:
    """Where the teacher stands against the planner that only reads and combines the prompt's numbers."""
    t, phys = _mean(agg, "teacher", "stp3_l2_avg"), _mean(agg, "prompt_physics", "stp3_l2_avg")
    if t is None or phys is None:
        return []
    return [{"id": "teacher_vs_prompt_physics", "holds": t <= phys,
             "text": f"Against {TITLES['prompt_physics']} ({phys:.3f} m: the printed speed, CAN-bus acceleration "
                     f"and yaw rate integrated), the teacher's {t:.3f} m is {t / phys:.1f}x its L2: what reading the "
                     "prompt's numbers is worth, and how much of it the teacher has learnt."}]


def _ordering(agg: dict) -> list[dict]:
    """Finding 1: teacher >= GKD >> RL on each metric's mean over seeds."""
    parts, holds = [], []
    for metric, label in (("stp3_l2_avg", "ST-P3 L2"), ("uniad_l2_avg", "UniAD L2"),
                          ("stp3_col_avg", "ST-P3 collision")):
        t, g, r = (_mean(agg, n, metric) for n in ("teacher", "gkd", "rl"))
        if None in (t, g, r):
            parts.append(f"{label}: not computable (a row has no parsed frame)")
            holds.append(False)
            continue
        ok = t <= g < r
        holds.append(ok)
        sep = _separated(agg["gkd"][metric], agg["rl"][metric])
        parts.append(f"{label} {'holds' if ok else 'does not hold'} (teacher {pm(agg['teacher'][metric])}, GKD "
                     f"{pm(agg['gkd'][metric])}, RL {pm(agg['rl'][metric])}"
                     + (f"; RL / GKD = {r / g:.2f}x" if g > 0 else "") + (f"; GKD and RL {sep}" if sep else "") + ")")
    return [{"id": "ordering", "holds": all(holds),
             "text": "Finding 1, ordering teacher >= GKD >> RL (means over seeds): " + "; ".join(parts) + "."}]


def _closeness(rows: list[dict], teacher_l2) -> list[dict]:
    """Finding 2: GKD's gap to the teacher, the share of the start-to-teacher gap each method closes."""
    per_seed = {}
    for r in rows:
        if r["seed"] is not None and r["name"] in STUDENT_ROWS:
            per_seed.setdefault(r["seed"], {})[r["name"]] = get(r, METRICS["stp3_l2_avg"][0])
    if teacher_l2 is None or not per_seed:
        return []
    gaps = stat([(v["gkd"] - teacher_l2) / teacher_l2 if v.get("gkd") is not None else None
                 for v in per_seed.values()])
    shares = {m: stat([(v["student_init"] - v[m]) / (v["student_init"] - teacher_l2)
                       if None not in (v.get(m), v.get("student_init")) and v["student_init"] != teacher_l2
                       else None for v in per_seed.values()]) for m in STUDENT_RUNS}
    met = gaps["mean"] is not None and gaps["mean"] <= CLOSENESS
    text = (f"Finding 2, closeness: GKD is {pm(gaps, 1, pct=True)} above its teacher on ST-P3 L2 (the paper: 5%; "
            f"target here: within 15%, {'met' if met else 'not met'})"
            "; share of the gap from the student's start to the teacher closed: "
            + ", ".join(f"{TITLES[m]} {pm(s, 2)}" for m, s in shares.items()) + ".")
    return [{"id": "closeness", "holds": met, "text": text, "gkd_gap": gaps, "gap_share_closed": shares}]


def _dynamics(sweeps: dict) -> list[dict]:
    """Finding 3: the best checkpoint's epoch and whether each run improves at every checkpoint."""
    dyn, facts = {}, []
    for m in STUDENT_RUNS:
        runs = {k: v for k, v in sweeps.items() if split_name(k)[0] == f"{m}_sweep"}
        if not runs:
            continue
        best_epochs, steady = [], 0
        for sweep in runs.values():
            l2 = [r["stp3_l2_avg"] for r in sweep["rows"]]
            best_epochs.append(sweep["best_name"])
            steady += all(a is not None and b is not None and b <= a for a, b in zip(l2, l2[1:]))
        counts = {e: best_epochs.count(e) for e in dict.fromkeys(best_epochs)}
        n_ckpt = len(next(iter(runs.values()))["rows"])
        dyn[m] = {"best": counts, "steady": steady, "n": len(runs), "checkpoints": n_ckpt}
        facts.append(f"{TITLES[m]}: best checkpoint " + ", ".join(f"{e} in {c}/{len(runs)}" for e, c in counts.items())
                     + f"; val L2 improves at every one of its {n_ckpt} checkpoints in {steady}/{len(runs)} seeds")
    if not dyn:
        return []
    paper = None
    if "gkd" in dyn and "rl" in dyn:
        gkd_late = dyn["gkd"]["best"].get(f"epoch_{dyn['gkd']['checkpoints']}", 0) * 2 > dyn["gkd"]["n"]
        rl_early = sum(c for e, c in dyn["rl"]["best"].items() if e != f"epoch_{dyn['rl']['checkpoints']}") * 2 \
            > dyn["rl"]["n"]
        paper = gkd_late and rl_early
        facts.append(f"the paper's dynamics (RL peaks early, GKD improves to its last epoch) "
                     f"{'hold' if paper else 'do not hold'} in the majority of seeds")
    return [{"id": "dynamics", "holds": paper, "text": "Finding 3, dynamics: " + "; ".join(facts) + ".", "runs": dyn}]


def _collapses(rows: list[dict], sweeps: dict) -> list[dict]:
    """Every student row whose test answers failed the format at least ``COLLAPSE_RATE`` of the time."""
    out = []
    for m in STUDENT_ROWS:
        mine = [r for r in rows if r["name"] == m]
        bad = [r for r in mine if (r.get("format_error_rate") or 0) >= COLLAPSE_RATE]
        if not mine or not bad:
            continue
        when = []
        for r in bad:
            sweep = sweeps.get(f"{m}_sweep.s{r['seed']}")
            first = next((c["name"] for c in (sweep or {}).get("rows", [])
                          if c["format_error_rate"] >= COLLAPSE_RATE), None)
            when.append(f"seed {r['seed']}: {100 * r['format_error_rate']:.0f}% on test"
                        + (f", from {first} on val" if first else ""))
        out.append({"id": f"collapse_{m}", "holds": True,
                    "text": f"{TITLES[m]} collapsed (at least {100 * COLLAPSE_RATE:.0f}% format errors) in "
                            f"{len(bad)} of {len(mine)} seeds: " + "; ".join(when) + "; its L2 is over the "
                            "frames it parsed, the seeds without a parsed frame left out of the mean."})
    if not out:
        out.append({"id": "collapse", "holds": False,
                    "text": f"No student run collapsed: every seed of every row parses at least "
                            f"{100 * (1 - COLLAPSE_RATE):.0f}% of the test frames."})
    return out


def _control_row(controls: dict, name: str) -> dict | None:
    return next((r for r in controls.get("rows", []) if r["name"] == name), None)


def _capacity(agg: dict, controls: dict, teacher_l2) -> list[dict]:
    """The student trained for the teacher's budget (SFT, and GKD where it ran), against the teacher."""
    long_row = _control_row(controls, "sft_long")
    l2 = get(long_row, METRICS["stp3_l2_avg"][0]) if long_row is not None else None
    if l2 is None or not teacher_l2:
        return []
    sft = _mean(agg, "sft_student", "stp3_l2_avg")
    gap = (l2 - teacher_l2) / teacher_l2
    gkd_row = _control_row(controls, "gkd_long")
    gkd_l2 = get(gkd_row, METRICS["stp3_l2_avg"][0]) if gkd_row else None
    gkd_gap = (gkd_l2 - teacher_l2) / teacher_l2 if gkd_l2 is not None else None
    gkd_short = (agg.get("gkd", {}).get("stp3_l2_avg") or {}).get("values", [None])[0]
    gkd_text = ""
    if gkd_row is not None:
        gkd_text = (f"; GKD for as long (the teacher's examples and epochs, from the warm-up) reaches "
                    f"{num(gkd_l2)} m" + (f", {100 * gkd_gap:+.0f}%" if gkd_gap is not None else "")
                    + (f" (the short GKD run of the same seed: {gkd_short:.3f} m)" if gkd_short else ""))
    best_gap = min(g for g in (gap, gkd_gap) if g is not None)
    limit = best_gap > CLOSENESS
    return [{"id": "capacity", "holds": not limit, "capacity_gap": gap, "gkd_long_gap": gkd_gap,
             "text": f"Capacity control: the student trained on the ground truth for as long as the "
                     f"teacher (the same examples and steps) reaches {l2:.3f} m, {100 * gap:+.0f}% against "
                     f"the teacher's {teacher_l2:.3f} m"
                     + (f" (the short SFT student: {sft:.3f} m)" if sft is not None else "") + gkd_text
                     + (": with the teacher's whole budget no run of this student comes within 15% of the "
                        "teacher (the closest: " + f"{100 * best_gap:+.0f}%)." if limit else
                        ": at this size a student can get within 15% of the teacher; what the methods "
                        "lose is their training budget or their signal.")}]


def _lr_val(per_lr: list[dict]) -> list[str]:
    """``["3e-4: 1.832", "1e-3 (shared): 2.143", "3e-3: collapsed (100% format errors)"]`` for one
    method, from ``test_controls``' ``val_per_lr`` (each rate's best checkpoint on val)."""
    out = []
    for c in per_lr:
        name = f"{c['lr']:g}" + (" (shared)" if c["shared"] else "")
        fmt, l2 = c["format_error_rate"], c["stp3_l2_avg"]
        if l2 is None or (fmt is not None and fmt >= COLLAPSE_RATE):
            out.append(f"{name}: collapsed ({100 * (fmt or 1.0):.0f}% format errors at its best checkpoint)")
        else:
            out.append(f"{name}: {l2:.3f}")
    return out


def _lr_sweep(agg: dict, controls: dict) -> list[dict]:
    """Each method at its best learning rate on val, scored on test, beside the shared rate."""
    best = controls.get("best_lr")
    if not best:
        return []
    parts, at_best, val = [], {}, {}
    for m, lr in best.items():
        row = _control_row(controls, f"{m}_best_lr")
        l2 = at_best[m] = get(row, METRICS["stp3_l2_avg"][0]) if row else None
        paper = (agg.get(m, {}).get("stp3_l2_avg") or {}).get("values", [None])[0]
        val[m] = _lr_val((controls.get("val_per_lr") or {}).get(m, []))
        tried = ", ".join(val[m])
        parts.append(f"{TITLES[m]} lr {lr:g}: {num(l2)} m (at the shared lr: {num(paper)} m"
                     + (f"; val per lr: {tried}" if tried else "") + ")")
    ratio = ""
    if at_best.get("gkd") and at_best.get("rl"):
        ratio = f" At each method's best lr, RL / GKD = {at_best['rl'] / at_best['gkd']:.2f}x."
    return [{"id": "lr_sweep", "holds": None, "best_lr": best, "val_per_lr": val,
             "text": "Learning-rate sweep (first student seed, chosen on val, scored on test): "
                     + "; ".join(parts) + "." + ratio}]


def _closed_parts(agg: dict) -> list[str]:
    def m(name, metric):
        return agg[name][metric]["mean"]

    parts = []
    for name in ("gkd", "rl"):
        ol_s, ol_m = m("sft_student", "open_loop_stp3_l2_avg"), m(name, "open_loop_stp3_l2_avg")
        cl_s, cl_m = m("sft_student", "mean_tick_displacement_m"), m(name, "mean_tick_displacement_m")
        if None in (ol_s, ol_m, cl_s, cl_m) or ol_m == 0 or cl_m == 0:
            parts.append(f"{TITLES[name]}: not computable")
            continue
        parts.append(f"{TITLES[name]} vs SFT student: open loop (first frames) SFT / {name.upper()} = "
                     f"{ol_s / ol_m:.2f}x, closed loop (mean displacement from the expert) {cl_s / cl_m:.2f}x, "
                     f"collision rate {pm(agg[name]['collision_rate'], 2)} vs "
                     f"{pm(agg['sft_student']['collision_rate'], 2)}")
    return parts


def _closed_loop(closed: dict | None) -> list[dict]:
    """Whether closing the loop widens the gap between GKD and the SFT student beyond the seeds' spread."""
    agg = (closed or {}).get("aggregate", {})
    if not all(n in agg for n in STUDENT_RUNS):
        return []
    g, sft = agg["gkd"], agg["sft_student"]
    widen, apart = None, ""
    ol = (sft["open_loop_stp3_l2_avg"]["mean"], g["open_loop_stp3_l2_avg"]["mean"])
    cl = (sft["mean_tick_displacement_m"]["mean"], g["mean_tick_displacement_m"]["mean"])
    if None not in ol + cl and ol[1] and cl[1]:
        widen = cl[0] / cl[1] > ol[0] / ol[1]
        apart = _separated(g["mean_tick_displacement_m"], sft["mean_tick_displacement_m"])
    spread = ""
    if apart:
        spread = (f"; in closed loop GKD's and the SFT student's mean displacements are {apart} "
                  f"({pm(g['mean_tick_displacement_m'], 2)} vs {pm(sft['mean_tick_displacement_m'], 2)} m)")
    # the finding holds only where the widening is larger than the seeds' spread
    holds = None if widen is None else bool(widen and apart.startswith("separated"))
    return [{"id": "closed_loop", "holds": holds, "widens": widen,
             "text": "Closed loop: " + "; ".join(_closed_parts(agg)) + ". The closed loop "
                     + ("widens" if widen else "does not widen" if widen is not None else "leaves undetermined")
                     + " the gap between GKD and the SFT student (a ratio above 1 favours the on-policy student; "
                     f"GKD seeds: {g['n_seeds']}){spread}."}]


def _drafts(drafts: dict | None) -> list[dict]:
    """Whether GKD's student drafts for its teacher better than the SFT student, by more than the seeds' spread."""
    agg = (drafts or {}).get("aggregate", {})
    if not all(n in agg for n in ("gkd", "sft_student")):
        return []
    g, sft = agg["gkd"]["acceptance_rate"], agg["sft_student"]["acceptance_rate"]
    if g["mean"] is None or sft["mean"] is None:
        return []
    apart = _separated(g, sft)
    better = g["mean"] > sft["mean"]
    holds = bool(better and apart.startswith("separated")) if apart else None
    parts = [f"{TITLES[n]} {pm(agg[n]['acceptance_rate'])} (tokens per teacher pass {pm(agg[n]['tokens_per_pass'], 2)})"
             for n in ("gkd", "rl", "sft_student", "student_init") if n in agg]
    return [{"id": "drafts", "holds": holds,
             "text": "As the teacher's draft (greedy speculative decoding), acceptance rates: " + "; ".join(parts)
                     + f". GKD's student drafts {'better' if better else 'no better'} than the SFT student"
                     + (f", {apart}" if apart else "") + f" (GKD seeds: {agg['gkd']['n_seeds']})."}]


def findings(agg: dict, rows: list[dict], sweeps: dict, closed: dict | None = None, controls: dict | None = None,
             primary_teacher: dict | None = None, drafts: dict | None = None) -> list[dict]:
    """The findings of a run (module docstring), in the report's order. ``primary_teacher``: the
    metrics of the teacher of the students (default: the teacher row's mean); ``drafts``: the drafts
    stage's rows and aggregate (``distill.experiment.rows.DRAFT_METRICS``)."""
    teacher_l2 = (primary_teacher or {}).get("stp3_l2_avg", _mean(agg, "teacher", "stp3_l2_avg"))
    out = _teacher_vs_constant_velocity(agg) + _teacher_vs_prompt_physics(agg) + _ordering(agg)
    out += _closeness(rows, teacher_l2) + _dynamics(sweeps)
    out += _collapses(rows, sweeps)
    if controls:
        out += _capacity(agg, controls, teacher_l2) + _lr_sweep(agg, controls)
    return out + _closed_loop(closed) + _drafts(drafts)


def grad_norm_finding(curves: dict) -> dict | None:
    """The students' gradient norms before clipping, per method over the logged steps of every
    seed's run at the shared learning rate (``curves``: row -> ``[{"grad_clip", "curve"}]``): the
    median norm and the share of steps above the run's clip. A method clipped at every step takes
    steps of a fixed length whatever its gradient says, which the learning-rate sweep then tests."""
    stats = {}
    for name in STUDENT_RUNS:
        norms, clipped = [], 0
        for run in curves.get(name, []):
            clip = run["grad_clip"]
            for row in run["curve"]:
                g = row.get("grad_norm")
                if g is not None:
                    norms.append(float(g))
                    clipped += clip is not None and g > clip
        if norms:
            norms.sort()
            stats[name] = {"median": norms[len(norms) // 2], "max": norms[-1], "clipped_share": clipped / len(norms),
                           "logged_steps": len(norms)}
    if not stats:
        return None
    parts = [f"{TITLES[n]} median {st['median']:.2f} (max {st['max']:.2f}), above the clip in "
             f"{100 * st['clipped_share']:.0f}% of {st['logged_steps']} logged steps" for n, st in stats.items()]
    return {"id": "grad_norm", "holds": None, "grad_norm": stats,
            "text": "Gradient norms before clipping (every seed's run at the shared lr): " + "; ".join(parts) + "."}

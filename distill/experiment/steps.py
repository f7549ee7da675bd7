"""What the stages do: make the data and the tokenizer, train a run, sweep its checkpoints on val,
score checkpoints and the constant-velocity baseline on test, drive them closed loop.

Contract: each function returns the JSON result a stage records; every path in a result is relative
to the pipeline folder ``out``. A training run records its ``run`` directory, its ``checkpoints``,
its ``method`` and ``grad_clip``; a sweep its per-checkpoint ``rows`` and the ``best`` one (the rule:
docs/experiment.md); a test its ``rows`` and their ``predictions``; a closed loop its ``rows`` and
what its figure draws of the first episodes (``shown``).
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import torch

from distill.evaluation import closed_loop as model_loop
from distill.evaluation.evaluate import evaluate_checkpoint
from distill.experiment import numeracy
from distill.experiment.recipes import Recipe
from distill.qwen3.model import CausalLM, Qwen3Config
from distill.qwen3.tokenizer import load_tokenizer, model_vocab_size, save_tokenizer, train_tokenizer
from distill.training import methods
from distill.training.checkpoint import latest_checkpoint, save_checkpoint
from distill.training.presets import model_preset, tiny
from distill.training.trainer import train
from planning_eval import baselines, layout, load_ground_truth, load_info, load_messages, synthetic
from planning_eval import closed_loop as sim
from planning_eval.floor import knn_floor
from planning_eval.loaders import load_predictions
from planning_eval.metrics import score

__all__ = ["rel", "checkpoints", "train_config", "make_data", "make_tokenizer", "tokenizer_record", "random_init",
           "train_run", "sweep", "choose", "CHECKPOINT_RULE", "filled_reference", "filled_l2", "best_learning_rate",
           "test_rows",
           "BASELINE_ROWS", "baseline_metrics", "baseline_rows", "drive_rows", "FIGURE_EPISODES"]

FIGURE_EPISODES = 4  # the closed-loop episodes a stage keeps for the report's figure


def rel(out: Path, path) -> str:
    """``path`` relative to the run directory (report.json and the markers hold no machine's paths)."""
    return os.path.relpath(Path(path), out)


def checkpoints(run_dir: Path) -> list[Path]:
    """epoch_<k> (and a final step_<n>) model directories, in training order."""
    def key(p: Path):
        kind, n = p.name.split("_", 1)
        return (int(n), kind == "step")
    dirs = [p for p in run_dir.iterdir() if p.is_dir() and (p / "config.json").is_file()
            and p.name.split("_", 1)[0] in ("epoch", "step") and p.name.split("_", 1)[1].isdigit()]
    return sorted(dirs, key=key)


def train_config(recipe: Recipe, method: str, *, data: Path, out: Path, student: str, teacher: str | None,
                 epochs: int, lr: float, max_steps: int | None, max_examples: int | None,
                 group_by_length: bool = False, seed: int = 0):
    """The ``RunConfig`` of one training stage: the ``tiny`` preset with the recipe's values."""
    cfg = tiny(method, student=student, teacher=teacher)
    distilled = methods.method(method).needs_teacher
    return dataclasses.replace(
        cfg, seed=recipe.seed + seed, out=str(out),
        data=dataclasses.replace(cfg.data, path=str(data), max_prompt_tokens=2048, max_answer_tokens=256,
                                 max_examples=max_examples, group_by_length=group_by_length,
                                 chat_template=recipe.chat_template),
        train=dataclasses.replace(cfg.train, lr=lr, epochs=epochs, max_steps=max_steps, batch_size=recipe.batch_size,
                                  micro_batch_size=recipe.micro_batch_size, warmup_steps=0,
                                  share_prefix=recipe.share_prefix,
                                  cache_teacher_prompts=recipe.cache_teacher_prompts and distilled,
                                  loss_norm=recipe.distill_loss_norm if distilled else "global"),
        sampling=dataclasses.replace(cfg.sampling, max_new_tokens=recipe.max_new_tokens),
        log=dataclasses.replace(cfg.log, every_steps=10),
    )


def make_data(recipe: Recipe, out: Path) -> dict:
    counts = synthetic.write_dataset(out / "data", recipe.num_train, recipe.num_val, recipe.data_seed,
                                     num_test=recipe.num_test, max_objects=recipe.max_objects)
    return {"counts": counts, "dir": "data"}


def make_tokenizer(recipe: Recipe, out: Path) -> dict:
    texts = [m["content"] for row in load_messages(layout.split_file(out / "data", "train")) for m in row["messages"]]
    texts += numeracy.documents(recipe.base_corpus_seed, recipe.tokenizer_corpus)  # the bases' text: its words
    tok = train_tokenizer(texts, recipe.tokenizer_vocab, numbers=recipe.tokenizer_numbers,
                          chat_template=recipe.chat_template)
    save_tokenizer(tok, out / "tokenizer")
    return tokenizer_record(recipe, tok)


def tokenizer_record(recipe: Recipe, tok) -> dict:
    """The tokenizer stage's result for ``tok``, the recipe's tokenizer in ``out/tokenizer``."""
    return {"size": len(tok), "numbers": recipe.tokenizer_numbers, "corpus": recipe.tokenizer_corpus,
            "chat_template": recipe.chat_template, "dir": "tokenizer"}


def random_init(out: Path, role: str, preset: str, weights_seed: int, tag: str) -> str:
    """A randomly initialised model directory (deterministic: rewritten identically on a retry)."""
    path = out / "init" / f"{role}.{tag}"
    if not (path / "model.safetensors").is_file():
        tok = load_tokenizer(out / "tokenizer")
        model = CausalLM(model_preset(preset, model_vocab_size(tok)), seed=weights_seed)
        save_checkpoint(path, model_state=model.state_dict(), model_config=model.config, tokenizer=tok,
                        run_config=None)
    return str(path)


def train_run(recipe: Recipe, out: Path, method: str, run: str, student: str, teacher: str | None, epochs: int,
              lr: float, *, seed: int, max_steps=None, max_examples=None, group_by_length=False) -> dict:
    """Train (or resume from its latest checkpoint) the run ``out/run``."""
    cfg = train_config(recipe, method, data=out / "data", out=out / run, student=student, teacher=teacher,
                       epochs=epochs, lr=lr, max_steps=max_steps, max_examples=max_examples,
                       group_by_length=group_by_length, seed=seed)
    resume = cfg.out if latest_checkpoint(cfg.out) else None
    # an unfinished stage without a checkpoint left nothing worth keeping: start it over (logged)
    train(cfg, resume=resume, overwrite=resume is None)
    return {"run": run, "checkpoints": [rel(out, p) for p in checkpoints(out / run)], "method": method,
            "grad_clip": cfg.train.grad_clip}


def sweep(recipe: Recipe, out: Path, name: str, run: str, log) -> dict:
    """Every checkpoint of the run ``out/run`` on val; the table and the chosen one."""
    rows, reference = [], filled_reference(out / "data", "val", recipe.val_limit)  # read once per sweep
    for ckpt in checkpoints(out / run):
        dest = out / "eval" / "val" / name / ckpt.name
        if (dest / "metrics.json").is_file():
            with open(dest / "metrics.json") as f:
                m = json.load(f)
        else:
            m = evaluate_checkpoint(ckpt, out / "data", "val", dest, max_new_tokens=recipe.max_new_tokens,
                                    batch_size=recipe.eval_batch_size, limit=recipe.val_limit, progress=False)
        l2 = (m["stp3"]["l2"] or {}).get("avg")
        filled = filled_l2(out / "data", "val", dest / "pred.pkl", recipe.val_limit, reference=reference)
        rows.append({"checkpoint": rel(out, ckpt), "name": ckpt.name, "stp3_l2_avg": l2,
                     "format_error_rate": m["format_error_rate"], "filled_stp3_l2_avg": filled})
        log(f"  {name} {ckpt.name}: ST-P3 avg L2 {l2 if l2 is None else round(l2, 3)}, "
            f"format errors {100 * m['format_error_rate']:.1f}%, every frame (unparsed: constant velocity) "
            f"{filled:.3f}")
    if not rows:
        raise RuntimeError(f"{out / run}: no checkpoint to sweep")
    return {"rows": rows, **choose(rows)}


CHECKPOINT_RULE = ("the lowest ST-P3 average L2 on val over every frame, an unparsed answer scored as the "
                   "constant-velocity plan (what a planner falls back to); on a tie the later checkpoint")


def filled_reference(data: Path, split: str, limit: int | None = None) -> tuple:
    """What ``filled_l2`` scores against, for every checkpoint of a sweep: (the first ``limit``
    tokens of ``split``, their constant-velocity plans, their ground truth)."""
    tokens = [r["token"] for r in load_messages(layout.split_file(data, split))][:limit]
    fallback = baselines.predict("constant_velocity", load_info(layout.info_file(data)), tokens)
    return tokens, fallback, load_ground_truth(layout.gt_dir(data, split, must_exist=True), tokens=tokens)


def filled_l2(data: Path, split: str, pred_file: Path, limit: int | None = None, *, reference=None) -> float:
    """ST-P3 average L2 of a checkpoint's predictions on every frame of ``split`` (the first ``limit``),
    a frame it did not parse scored as the constant-velocity plan. ``reference``: a
    ``filled_reference`` of the same arguments, read once for many checkpoints."""
    tokens, fallback, gt = reference if reference is not None else filled_reference(data, split, limit)
    parsed = load_predictions(pred_file)
    preds = {t: parsed.get(t, fallback[t]) for t in tokens}
    return float(score(preds, gt, tokens=tokens)["stp3"]["l2"]["avg"])


def choose(rows: list[dict]) -> dict:
    """The sweep's rule (``CHECKPOINT_RULE``): one number per checkpoint, so one failed frame costs
    its constant-velocity error, never a much worse L2 on the frames that parsed."""
    best = min(reversed(rows), key=lambda r: r["filled_stp3_l2_avg"])
    return {"best": best["checkpoint"], "best_name": best["name"], "best_stp3_l2_avg": best["stp3_l2_avg"],
            "best_format_error_rate": best["format_error_rate"], "best_filled_stp3_l2_avg": best["filled_stp3_l2_avg"]}


def best_learning_rate(candidates: list[tuple[float, dict]]) -> tuple[float, dict]:
    """The (learning rate, val sweep result) whose chosen checkpoint has the lowest val L2 over every
    frame (``best_filled_stp3_l2_avg``: the checkpoint rule's number, ``CHECKPOINT_RULE``) among
    ``candidates``; on a tie the earlier candidate wins (the pipeline lists the shared rate first)."""
    return min(candidates, key=lambda c: c[1]["best_filled_stp3_l2_avg"])


def _num_params(ckpt) -> int:
    with torch.device("meta"):
        return CausalLM(Qwen3Config.from_json(ckpt)).num_parameters()


def test_rows(recipe: Recipe, out: Path, names: dict[str, str]) -> dict:
    """Each checkpoint of ``names`` (row -> checkpoint path) greedy on the test split."""
    rows, predictions = {}, {}
    for row, ckpt in names.items():
        dest = out / "eval" / "test" / row
        m = evaluate_checkpoint(ckpt, out / "data", "test", dest, progress=False,
                                max_new_tokens=recipe.max_new_tokens, batch_size=recipe.eval_batch_size)
        m["checkpoint"] = rel(out, ckpt)
        rows[row] = {"params": _num_params(ckpt), **m}
        predictions[row] = rel(out, dest / "pred.pkl")
    return {"rows": rows, "predictions": predictions}


BASELINE_ROWS = ("constant_velocity", "prompt_physics")  # the planners of the table that learn nothing


def baseline_metrics(data: Path, split: str, name: str = "constant_velocity") -> dict:
    """``planning_eval.metrics.score`` of the baseline ``name`` on every frame of ``split``."""
    tokens = [r["token"] for r in load_messages(layout.split_file(data, split))]
    records = load_info(layout.info_file(data))
    return score(baselines.predict(name, records, tokens),
                 load_ground_truth(layout.gt_dir(data, split, must_exist=True), tokens=tokens), tokens=tokens)


def baseline_rows(recipe: Recipe, out: Path) -> dict:
    """The baselines of ``BASELINE_ROWS`` on the test split, as rows of the test table, and the
    learnable floor's estimate (``planning_eval.floor.knn_floor``, ``recipe.floor_draws`` fresh
    frames, ``recipe.floor_k`` nearest) unless ``floor_draws`` is 0."""
    data = out / "data"
    rows = {name: {"params": 0, **baseline_metrics(data, "test", name), "checkpoint": None} for name in BASELINE_ROWS}
    if recipe.floor_draws:
        tokens = [r["token"] for r in load_messages(layout.split_file(data, "test"))]
        preds = knn_floor(load_info(layout.info_file(data)), tokens, draws=recipe.floor_draws, k=recipe.floor_k)
        gt = load_ground_truth(layout.gt_dir(data, "test", must_exist=True), tokens=tokens)
        rows["floor"] = {"params": 0, **score(preds, gt, tokens=tokens), "checkpoint": None,
                         "draws": recipe.floor_draws, "k": recipe.floor_k}
    return {"rows": rows}


def _shown(episodes: list, runs: dict) -> list[dict]:
    """What the closed-loop figure draws of the first episodes: the expert's path from t = 0, the
    boxes at t = 0 (index, x, y, w, l, yaw) of the objects that came near the expert or a drive of
    ``runs`` (row -> run), and which of them came near each row's drive (``near``)."""
    shown = []
    for e, ep in enumerate(episodes[:FIGURE_EPISODES]):
        i0 = ep.i0
        near = {row: np.flatnonzero(sim.near_drive_view(ep, run.xy[e]).obj_valid[:, i0]).tolist()
                for row, run in runs.items()}
        boxes = [[m, *np.asarray([*ep.obj_xy[m, i0], *ep.obj_wlh[m, :2], ep.obj_yaw[m]], np.float64).tolist()]
                 for m in sorted(set().union(*near.values()))]
        shown.append({"manoeuvre": ep.manoeuvre, "duration": ep.duration, "i0": i0,
                      "expert": ep.ego_xy[i0:].tolist(), "boxes": boxes, "near": near})
    return shown


def drive_rows(recipe: Recipe, out: Path, planners: dict[str, str], log) -> dict:
    """Each planner of ``planners`` (row -> a checkpoint path or a baseline name of
    ``planning_eval.closed_loop.PLANNERS``) closed loop on the recipe's episodes."""
    model_loop.check_episode_memory(recipe.closed_loop_episodes, recipe.closed_loop_duration)
    episodes = synthetic.generate_episodes(recipe.closed_loop_episodes, recipe.closed_loop_seed,
                                           duration=recipe.closed_loop_duration, max_objects=recipe.max_objects)
    rows, runs = {}, {}
    for row, planner in planners.items():
        baseline = planner in sim.PLANNERS
        res, run = model_loop.drive(episodes, checkpoint=None if baseline else planner,
                                    baseline=planner if baseline else None,
                                    replan_every=recipe.closed_loop_replan_every,
                                    max_new_tokens=recipe.max_new_tokens, batch_size=recipe.eval_batch_size)
        runs[row] = run
        rows[row] = {"checkpoint": None if baseline else rel(out, planner),
                     "aggregate": res["aggregate"], "open_loop": res["open_loop"], "timing": res["timing"],
                     "config": res["config"], "episodes": res["episodes"],
                     "paths": run.xy[:FIGURE_EPISODES].round(3).tolist()}
        log(f"  closed loop {row}: collision rate {res['aggregate']['collision_rate']}, "
            f"progress {res['aggregate']['progress']}, parse failures {res['aggregate']['parse_failures']}")
    return {"rows": rows, "shown": _shown(episodes, runs)}

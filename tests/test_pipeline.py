"""distill.experiment (the main job) on the smoke recipe, and the paper-scale dry run."""
import json

import pytest


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    from distill.experiment.pipeline import run_pipeline
    from distill.experiment.recipes import RECIPES

    out = tmp_path_factory.mktemp("smoke")
    logs = []
    report = run_pipeline(RECIPES["smoke"], out, log=logs.append)
    return out, report, logs


@pytest.mark.slow
def test_smoke_recipe_runs_every_stage_and_reports_every_row(smoke_run):
    from distill.experiment.graph import stage_graph
    from distill.experiment.recipes import RECIPES, ROW_NAMES, STUDENT_ROWS

    out, report, logs = smoke_run
    recipe = RECIPES["smoke"]
    nodes = stage_graph(recipe, out)
    assert {n.name for n in nodes} >= {"data", "tokenizer", "teacher.t0", "gkd.s0", "gkd.s1", "rl_sweep.s1",
                                       "test.s1", "closed_loop.s0", "closed_loop_reference", "sft_long.s0",
                                       "gkd_long.s0", "gkd_lr.s0.lr0.003", "test_controls"}
    for node in nodes:
        marker = out / "stages" / f"{node.name}.json"
        assert marker.is_file(), node.name
        assert json.loads(marker.read_text())["seconds"] >= 0
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    import torch  # the machine that wrote the report, in report.json and in report.md's head
    machine = on_disk["machine"]
    assert set(machine) == {"system", "arch", "cpu", "cores", "cpu_capability", "python", "torch", "gpu"}
    assert machine["torch"] == torch.__version__ and machine["cores"] >= 1
    assert machine["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert f"torch CPU capability {machine['cpu_capability']}" in (out / "report.md").read_text()
    # one row per model and seed: the teacher per teacher seed, the students per student seed
    seeds = {(r["name"], r["seed"]) for r in on_disk["rows"]}
    assert seeds == ({("teacher", 0), ("constant_velocity", None), ("prompt_physics", None), ("floor", None)}
                     | {(n, s) for n in STUDENT_ROWS for s in recipe.student_seeds})
    assert set(on_disk["aggregate"]) == set(ROW_NAMES)
    for name, agg in on_disk["aggregate"].items():
        assert agg["n_seeds"] == (len(recipe.student_seeds) if name in STUDENT_ROWS else 1)
        for stat in agg["stp3_l2_avg"], agg["format_error_rate"]:
            assert set(stat) == {"mean", "sd", "min", "max", "n", "n_missing", "values"}
    for row in on_disk["rows"]:
        for key in ("params", "checkpoint", "n_frames", "format_errors", "l2_per_step", "collision_per_step",
                    "stp3", "uniad"):
            assert key in row, (row["name"], key)
        assert row["n_frames"] == 8
        if row["checkpoint"] is not None:  # relative to the run directory
            assert not row["checkpoint"].startswith("/") and (out / row["checkpoint"] / "config.json").is_file()
    assert str(out) not in (out / "report.json").read_text()
    rows = {(r["name"], r["seed"]): r for r in on_disk["rows"]}
    cv = rows[("constant_velocity", None)]
    assert cv["format_errors"] == 0 and len(cv["l2_per_step"]) == 6
    assert on_disk["aggregate"]["constant_velocity"]["stp3_l2_avg"]["mean"] == cv["stp3"]["l2"]["avg"]
    assert rows[("teacher", 0)]["params"] > 3 * rows[("gkd", 1)]["params"] > 0  # the ~5x smaller student
    # every finding is computed and every failed row reported (the smoke models parse nothing)
    ids = [f["id"] for f in on_disk["findings"]]
    assert {"ordering", "dynamics", "lr_sweep", "closed_loop", "grad_norm"} <= set(ids)
    facts = {f["id"]: f for f in on_disk["findings"]}
    for name in ("gkd", "rl", "sft_student"):  # the val result of every learning rate, the shared one included
        tried = facts["lr_sweep"]["val_per_lr"][name]
        assert len(tried) == 1 + len(recipe.lr_sweep) and sum("(shared)" in t for t in tried) == 1
        # test_controls records each rate's val result: the shared rate's is the main sweep's
        per_lr = json.loads((out / "stages" / "test_controls.json").read_text())["val_per_lr"][name]
        shared = json.loads((out / "stages" / f"{name}_sweep.s{recipe.student_seeds[0]}.json").read_text())
        assert [c["lr"] for c in per_lr] == sorted((recipe.student_lr,) + recipe.lr_sweep)
        assert [c for c in per_lr if c["shared"]] == [{"lr": recipe.student_lr, "shared": True,
                                                       "stp3_l2_avg": shared["best_stp3_l2_avg"],
                                                       "format_error_rate": shared["best_format_error_rate"]}]
        assert facts["grad_norm"]["grad_norm"][name]["logged_steps"] > 0
    for f in on_disk["findings"]:
        assert f["text"] and f["holds"] in (True, False, None)
    for name in STUDENT_ROWS:
        collapsed = [r for r in on_disk["rows"] if r["name"] == name and r["format_error_rate"] >= 0.5]
        assert (f"collapse_{name}" in ids) == bool(collapsed)
    # the closed loop: every student seed, the teacher, constant velocity and the expert replay
    closed = on_disk["closed_loop"]
    assert {(r["name"], r["seed"]) for r in closed["rows"]} == (
        {("teacher", 0), ("constant_velocity", None), ("expert", None)}
        | {(n, s) for n in STUDENT_ROWS for s in recipe.student_seeds})
    expert = closed["aggregate"]["expert"]
    assert expert["collision_rate"]["mean"] == 0 and expert["progress"]["mean"] == pytest.approx(1.0)
    assert {r["name"] for r in on_disk["controls"]["rows"]} == {"sft_long", "gkd_long", "gkd_best_lr", "rl_best_lr",
                                                                "sft_student_best_lr"}
    assert set(on_disk["stage_seconds"]) == {n.name for n in nodes} and on_disk["wall_seconds"] > 0
    tok_stage = json.loads((out / "stages" / "tokenizer.json").read_text())
    assert tok_stage["numbers"] == RECIPES["mini"].tokenizer_numbers  # smoke cuts numbers as the miniature does
    assert tok_stage["chat_template"] == "qwen3_nothink"
    md = (out / "report.md").read_text()
    assert "numbers cut as `decimal`" in md and "Chat template `qwen3_nothink`" in md
    assert "2 student seed(s) [0, 1], 1 teacher seed(s) [0] (the teacher row is a single seed)" in md
    # the teacher's template travels into every student checkpoint; config.json carries the stop ids
    from distill.qwen3.chat import template_kind
    from distill.qwen3.tokenizer import load_tokenizer

    teacher_template = load_tokenizer(out / "teacher" / "t0" / "epoch_1").chat_template
    for run in ("teacher/t0", "student_init/s1", "gkd/s0", "rl/s1", "sft_student/s0"):
        tok = load_tokenizer(next(p for p in (out / run).iterdir() if p.name.startswith(("epoch_", "step_"))))
        assert template_kind(tok) == "qwen3_nothink" and tok.chat_template == teacher_template, run
    config = json.loads((out / "gkd" / "s0" / "epoch_1" / "config.json").read_text())
    assert config["eos_token_id"] == tok.convert_tokens_to_ids("<|im_end|>")
    assert (out / "gkd" / "s0" / "epoch_1" / "generation_config.json").is_file()
    for title in ("Teacher", "GKD student", "RL student", "SFT student", "Student before distillation",
                  "Constant velocity", "Expert replay", "GKD student (seed 1)"):
        assert f"| {title} |" in md
    for png in ("qualitative.png", "training_curves.png", "checkpoint_sweep.png", "closed_loop.png"):
        assert (out / png).stat().st_size > 1000, png
    # every trained model has per-epoch checkpoints that were swept on val
    for stage in ("teacher_sweep.t0", "gkd_sweep.s0", "rl_sweep.s1", "sft_student_sweep.s1", "sft_long_sweep.s0",
                  "gkd_long_sweep.s0"):
        assert len(on_disk["sweeps"][stage]["rows"]) == 2
    # the seeds differ: another student initialisation and data order
    from safetensors.torch import load_file

    w0, w1 = (load_file(out / f"student_init/s{s}/step_2/model.safetensors") for s in (0, 1))
    assert any(not (w0[k] == w1[k]).all() for k in w0)


@pytest.mark.slow
def test_second_invocation_reuses_finished_stages(smoke_run):
    from distill.experiment.graph import stage_graph
    from distill.experiment.pipeline import run_pipeline
    from distill.experiment.recipes import RECIPES

    out, report, _ = smoke_run
    logs = []
    again = run_pipeline(RECIPES["smoke"], out, log=logs.append)
    reused = [line for line in logs if "reused" in line]
    assert len(reused) == len(stage_graph(RECIPES["smoke"], out)), logs
    assert [r["l2_per_step"] for r in again["rows"]] == [r["l2_per_step"] for r in report["rows"]]


@pytest.mark.slow
def test_changed_controls_rerun_their_scoring_only(smoke_run, tmp_path):
    """A recipe with other controls reuses the folder: test_controls, whose dependencies (the control
    runs' sweeps) changed, runs again and scores the rows it now has; every other stage is reused."""
    import dataclasses
    import shutil

    from distill.experiment.pipeline import run_pipeline
    from distill.experiment.recipes import RECIPES

    out = tmp_path / "smoke"
    shutil.copytree(smoke_run[0], out)
    fewer = dataclasses.replace(RECIPES["smoke"], capacity_control=False)
    logs = []
    report = run_pipeline(fewer, out, log=logs.append)
    reran = [line for line in logs if "running it again" in line]
    assert len(reran) == 1 and reran[0].startswith("[test_controls]"), logs
    assert "dropped: gkd_long_sweep.s0, sft_long_sweep.s0" in reran[0]
    assert not [line for line in logs if line.endswith("...") and not line.startswith("[test_controls]")], logs
    assert {r["name"] for r in report["controls"]["rows"]} == {"gkd_best_lr", "rl_best_lr", "sft_student_best_lr"}


@pytest.mark.slow
def test_a_folder_of_another_recipe_is_refused(smoke_run):
    """A stage is reused only by a recipe that agrees on the fields it depends on."""
    import dataclasses

    from distill.experiment.pipeline import run_pipeline
    from distill.experiment.recipes import RECIPES

    out, _, _ = smoke_run
    other = dataclasses.replace(RECIPES["smoke"], name="mini", num_train=2000)
    with pytest.raises(ValueError, match=r"stage 'data' in this folder ran with recipe 'smoke', whose settings differ "
                                         r"from those of recipe 'mini' \(num_train: 32 there, 2000 now\)"):
        run_pipeline(other, out, log=lambda s: None)
    # another loss normalisation of the students: the teacher's stages still serve, the students' do not
    seq = dataclasses.replace(RECIPES["smoke"], name="smoke-sequence", distill_loss_norm="sequence")
    run_pipeline(seq, out, log=lambda s: None, stop_after="teacher_sweep")
    with pytest.raises(ValueError, match=r"stage 'gkd.s0' .*distill_loss_norm: 'global' there, 'sequence' now"):
        run_pipeline(seq, out, log=lambda s: None)


def test_stage_time_is_the_sum_of_its_attempts(tmp_path, monkeypatch):
    import time

    from distill.experiment import runner
    from distill.experiment.recipes import RECIPES

    monkeypatch.setattr(runner, "HEARTBEAT_SECONDS", 0.02)
    recipe = RECIPES["smoke"]

    def killed():
        time.sleep(0.3)
        raise KeyboardInterrupt  # the first attempt dies; its time so far is on disk

    with pytest.raises(KeyboardInterrupt):
        runner.run_stage(tmp_path, "data", killed, lambda s: None, recipe)
    first = json.loads((tmp_path / "stages" / "data.attempt.json").read_text())
    assert first["attempts"] == 1 and first["seconds"] >= 0.25
    result = runner.run_stage(tmp_path, "data", lambda: time.sleep(0.1) or {"ok": 1}, lambda s: None, recipe)
    assert result["attempts"] == 2 and result["seconds"] >= 0.35 and result["ok"] == 1
    assert result["recipe"] == "smoke" and result["fields"]["num_train"] == recipe.num_train
    assert not (tmp_path / "stages" / "data.attempt.json").exists()


def test_a_stage_runs_again_when_its_dependencies_changed(tmp_path):
    """A marker records digests of its dependencies' results: the same outputs (their timing aside)
    reuse it; a changed, new or dropped dependency runs the stage again (and says which)."""
    from distill.experiment import runner
    from distill.experiment.recipes import RECIPES

    recipe, logs, calls = RECIPES["smoke"], [], []

    def run(deps):
        logs.clear()
        return runner.run_stage(tmp_path, "test_controls", lambda: calls.append(1) or {"n": len(calls)},
                                logs.append, recipe, deps)

    # a result in memory (tuples, int keys beside str keys) digests as it does read back from its marker
    assert runner.digest({"rows": {0: (1, 2), "x": 3}}) == runner.digest({"rows": {"0": [1, 2], "x": 3},
                                                                          "seconds": 1.0})
    a = {"best": "x/epoch_2", "seconds": 3.0, "attempts": 1}
    assert run({"a": a})["n"] == 1
    assert run({"a": dict(a, seconds=9.0, attempts=2, threads=4)})["n"] == 1  # bookkeeping only: reused
    assert logs[-1].endswith("reused") and len(calls) == 1
    assert run({"a": dict(a, best="x/epoch_3")})["n"] == 2
    assert "changed: a" in logs[0] and "running it again" in logs[0]
    assert run({"a": dict(a, best="x/epoch_3"), "b": {"best": "y"}})["n"] == 3  # a control row added
    assert "new: b" in logs[0]
    assert run({"b": {"best": "y"}})["n"] == 4 and "dropped: a" in logs[0]
    assert run({"b": {"best": "y"}})["n"] == 4
    marker = json.loads((tmp_path / "stages" / "test_controls.json").read_text())
    assert set(marker["deps"]) == {"b"}
    legacy = dict(marker)
    del legacy["deps"]  # a marker from before markers recorded their dependencies: reused as it is
    (tmp_path / "stages" / "test_controls.json").write_text(json.dumps(legacy))
    assert run({"c": {"best": "z"}})["n"] == 4


def test_stop_after_and_unknown_stage(tmp_path):
    from distill.experiment.pipeline import run_pipeline
    from distill.experiment.recipes import RECIPES

    stages = run_pipeline(RECIPES["smoke"], tmp_path, log=lambda s: None, stop_after="data")
    assert set(stages) == {"data"} and (tmp_path / "data" / "train.json").is_file()
    with pytest.raises(ValueError, match="stop_after"):
        run_pipeline(RECIPES["smoke"], tmp_path, stop_after="nope")


def test_teacher_seeds_flag(tmp_path, capsys):
    """--teacher-seeds reaches the recipe a run records; a malformed list is an error naming the flag."""
    import json

    from distill.experiment import pipeline

    pipeline.main(["--recipe", "smoke", "--out", str(tmp_path), "--stop-after", "data", "--teacher-seeds", "0,3"])
    assert json.loads((tmp_path / "stages" / "recipe.json").read_text())["teacher_seeds"] == [0, 3]
    with pytest.raises(SystemExit):
        pipeline.main(["--recipe", "smoke", "--out", str(tmp_path), "--teacher-seeds", "0,x"])
    assert "--teacher-seeds: comma-separated integers, got '0,x'" in capsys.readouterr().err


def test_recipe_seeds_are_checked():
    import dataclasses

    from distill.experiment.recipes import RECIPES

    for bad in ((), (0, 0), (-1,)):
        with pytest.raises(ValueError, match="student_seeds must be distinct integers"):
            dataclasses.replace(RECIPES["smoke"], student_seeds=bad)
    with pytest.raises(ValueError, match="lr_sweep"):
        dataclasses.replace(RECIPES["smoke"], lr_sweep=(RECIPES["smoke"].student_lr,))


def test_best_learning_rate_keeps_the_shared_rate_on_a_tie():
    from distill.experiment.steps import best_learning_rate

    def swept(filled):
        return {"best_filled_stp3_l2_avg": filled, "best": "checkpoint"}

    shared, higher = (1e-3, swept(2.0)), (3e-3, swept(2.5))
    assert best_learning_rate([shared, (3e-4, swept(2.0)), higher])[0] == 1e-3  # a tie: the first listed
    assert best_learning_rate([shared, (3e-4, swept(1.9)), higher])[0] == 3e-4


def test_the_checkpoint_rule_is_one_number_per_checkpoint(tmp_path):
    """A checkpoint that fails one frame of many is not passed over for a much worse one (the old
    rule's failure), and the filled L2 scores an unparsed frame as constant velocity."""
    from distill.experiment.steps import choose, filled_l2
    from planning_eval import baselines, layout, load_info, load_messages, synthetic
    from planning_eval.loaders import write_predictions

    rows = [{"checkpoint": "a", "name": "epoch_1", "stp3_l2_avg": 1.3, "format_error_rate": 0.0,
             "filled_stp3_l2_avg": 1.3},
            {"checkpoint": "b", "name": "epoch_2", "stp3_l2_avg": 0.98, "format_error_rate": 1 / 32,
             "filled_stp3_l2_avg": 1.0},
            {"checkpoint": "c", "name": "epoch_3", "stp3_l2_avg": 1.0, "format_error_rate": 0.0,
             "filled_stp3_l2_avg": 1.0}]
    assert choose(rows)["best_name"] == "epoch_3"  # a tie: the later checkpoint
    assert choose(rows[:2])["best_name"] == "epoch_2"
    synthetic.write_dataset(tmp_path, 4, 6, 0)
    tokens = [r["token"] for r in load_messages(layout.split_file(tmp_path, "val"))]
    cv = baselines.predict("constant_velocity", load_info(layout.info_file(tmp_path)), tokens)
    write_predictions(tmp_path / "cv.pkl", cv)
    write_predictions(tmp_path / "half.pkl", {t: cv[t] for t in tokens[:3]})  # three frames unparsed
    assert filled_l2(tmp_path, "val", tmp_path / "half.pkl") == filled_l2(tmp_path, "val", tmp_path / "cv.pkl")


@pytest.mark.slow
def test_workers_run_independent_stages_in_child_processes(tmp_path):
    """--workers 2 with teacher_solo: the first teacher (a solo stage) trains alone on both threads;
    then the two seeds' warm-ups run at once, each in a child process with its log and one thread; a
    worker whose dependency is missing fails with the stage named. Without teacher_solo no stage is solo."""
    import dataclasses

    from distill.experiment import pipeline, runner
    from distill.experiment.graph import stage_graph
    from distill.experiment.recipes import RECIPES

    assert not [n.name for n in stage_graph(RECIPES["smoke"], tmp_path) if n.solo]
    recipe = dataclasses.replace(RECIPES["smoke"], student_init_steps=3, teacher_epochs=1, teacher_solo=True)
    (tmp_path / "stages").mkdir()
    (tmp_path / "stages" / "recipe.json").write_text(json.dumps(dataclasses.asdict(recipe)))
    wanted = ("data", "tokenizer", "bases", "teacher.t0", "student_init.s0", "student_init.s1")
    nodes = [n for n in stage_graph(recipe, tmp_path) if n.name in wanted]
    assert [n.name for n in nodes if n.solo] == ["teacher.t0"]
    logs = []
    results = runner.run_parallel(recipe, tmp_path, nodes, logs.append, workers=2, threads=2)
    assert set(results) == set(wanted)
    assert {k: r["threads"] for k, r in results.items()} == {"data": 1, "tokenizer": 1, "bases": 1, "teacher.t0": 2,
                                                              "student_init.s0": 1, "student_init.s1": 1}

    def at(event, stage):
        return [i for i, line in enumerate(logs) if line.startswith(f"[{stage}] {event}")]
    (t_start,), (t_done,) = at("started", "teacher.t0"), at("finished", "teacher.t0")
    assert not [line for line in logs[t_start + 1:t_done] if "started" in line]  # nothing beside the teacher
    started = [i for s in (0, 1) for i in at("started", f"student_init.s{s}")]
    first_done = min(i for s in (0, 1) for i in at("finished", f"student_init.s{s}"))
    assert len(started) == 2 and min(started) > t_done and max(started) < first_done  # both at once
    for s in (0, 1):
        assert (tmp_path / "logs" / f"student_init.s{s}.log").is_file()
        assert (tmp_path / "student_init" / f"s{s}" / "step_3" / "model.safetensors").is_file()
    with pytest.raises(RuntimeError, match=r"--only 'gkd.s0': stage 'teacher_sweep.t0' has not finished"):
        pipeline.main(["--out", str(tmp_path), "--only", "gkd.s0"])
    with pytest.raises(ValueError, match="no such stage"):
        pipeline.main(["--out", str(tmp_path), "--only", "nope.s9"])


def _row(name, seed, l2, fmt=0.0, col=0.1):
    per = None if l2 is None else {"1s": l2 / 2, "2s": l2, "3s": 1.5 * l2, "avg": l2}
    return {"name": name, "seed": seed, "format_error_rate": fmt, "n_frames": 10,
            "stp3": {"l2": per, "collision": {"box_overlap": {"avg": col}}},
            "uniad": {"l2": {"avg": 2 * l2} if l2 is not None else None, "collision": {"box_overlap": {"avg": col}}}}


def test_findings_from_known_numbers():
    """The three findings and the collapse sentence on rows whose answers are known by hand."""
    from distill.experiment.findings import findings
    from distill.experiment.rows import METRICS, aggregate

    rows = [_row("teacher", 0, 1.0, col=0.1), _row("constant_velocity", None, 1.1)]
    for s, (g, r, sft, start) in enumerate([(1.1, 2.0, 1.3, 2.0), (1.2, 2.2, 1.3, 2.2), (1.3, None, 1.4, 2.4)]):
        rows += [_row("gkd", s, g, col=0.2), _row("rl", s, r, fmt=1.0 if r is None else 0.0, col=0.5),
                 _row("sft_student", s, sft), _row("student_init", s, start)]
    agg = aggregate(rows, METRICS)
    assert agg["gkd"]["stp3_l2_avg"]["mean"] == pytest.approx(1.2) and agg["gkd"]["stp3_l2_avg"]["sd"] == \
        pytest.approx(0.1)
    assert agg["rl"]["stp3_l2_avg"]["n"] == 2 and agg["rl"]["stp3_l2_avg"]["n_missing"] == 1

    def sweep(vals):
        rows_ = [{"name": f"epoch_{i + 1}", "stp3_l2_avg": v, "format_error_rate": 0.0} for i, v in enumerate(vals)]
        best = min(range(len(vals)), key=lambda i: vals[i])
        return {"rows": rows_, "best_name": f"epoch_{best + 1}"}
    sweeps = {f"gkd_sweep.s{s}": sweep([3.0, 2.0, 1.5]) for s in range(3)}
    sweeps.update({f"rl_sweep.s{s}": sweep([2.0, 2.5, 3.0]) for s in range(3)})
    sweeps["rl_sweep.s2"]["rows"][1]["format_error_rate"] = 1.0
    facts = {f["id"]: f for f in findings(agg, rows, sweeps)}
    assert facts["teacher_vs_constant_velocity"]["holds"] is True
    assert facts["ordering"]["holds"] is True and "RL / GKD = 1.75x" in facts["ordering"]["text"]
    gap = facts["closeness"]["gkd_gap"]
    assert gap["mean"] == pytest.approx(0.2) and gap["sd"] == pytest.approx(0.1)
    assert facts["closeness"]["holds"] is False and "20.0 ± 10.0% above its teacher" in facts["closeness"]["text"]
    share = facts["closeness"]["gap_share_closed"]
    assert share["gkd"]["values"] == pytest.approx([0.9, 10 / 12, 1.1 / 1.4])
    assert share["rl"]["values"][:2] == [0.0, 0.0] and share["rl"]["values"][2] is None
    dyn = facts["dynamics"]["runs"]
    assert dyn["gkd"]["best"] == {"epoch_3": 3} and dyn["gkd"]["steady"] == 3
    assert dyn["rl"]["best"] == {"epoch_1": 3} and dyn["rl"]["steady"] == 0 and facts["dynamics"]["holds"] is True
    assert "RL student collapsed (at least 50% format errors) in 1 of 3 seeds: seed 2: 100% on test, from " \
           "epoch_2 on val" in facts["collapse_rl"]["text"]
    assert "collapse_gkd" not in facts
    # GKD worse than RL: the ordering does not hold
    rows2 = [dict(r) for r in rows if r["name"] != "rl"] + [_row("rl", s, 1.05) for s in range(3)]
    assert {f["id"]: f for f in findings(aggregate(rows2, METRICS), rows2, sweeps)}["ordering"]["holds"] is False


def test_capacity_finding_with_both_long_runs():
    """The capacity control's sentence: SFT and GKD for the teacher's budget, each against the teacher."""
    from distill.experiment.findings import findings
    from distill.experiment.rows import METRICS, aggregate

    rows = [_row("teacher", 0, 1.0), _row("gkd", 0, 1.6), _row("sft_student", 0, 1.8)]
    controls = {"rows": [_row("sft_long", 0, 1.5), _row("gkd_long", 0, 1.3)], "best_lr": None}
    facts = {f["id"]: f for f in findings(aggregate(rows, METRICS), rows, {}, controls=controls,
                                          primary_teacher={"stp3_l2_avg": 1.0})}
    cap = facts["capacity"]
    assert cap["holds"] is False and cap["capacity_gap"] == pytest.approx(0.5)
    assert cap["gkd_long_gap"] == pytest.approx(0.3)
    assert "reaches 1.500 m, +50% against the teacher's 1.000 m (the short SFT student: 1.800 m)" in cap["text"]
    assert "GKD for as long (the teacher's examples and epochs, from the warm-up) reaches 1.300 m, +30% (the short " \
           "GKD run of the same seed: 1.600 m): with the teacher's whole budget no run of this student comes within " \
           "15% of the teacher (the closest: +30%)." in cap["text"]
    # GKD for as long within 15%: the control holds, whatever SFT reached
    controls["rows"][1] = _row("gkd_long", 0, 1.1)
    cap = {f["id"]: f for f in findings(aggregate(rows, METRICS), rows, {}, controls=controls,
                                        primary_teacher={"stp3_l2_avg": 1.0})}["capacity"]
    assert cap["holds"] is True and "can get within 15% of the teacher" in cap["text"]


def _closed_row(name, seed, displacement, open_loop, col=0.25):
    return {"name": name, "seed": seed,
            "aggregate": {"collision_rate": col, "progress": 0.8, "final_displacement_m": 2 * displacement,
                          "mean_tick_displacement_m": displacement, "max_lateral_deviation_m": 1.0,
                          "comfortable_rate": 0.5, "parse_failure_rate": 0.0},
            "open_loop": {"stp3": {"l2": {"avg": open_loop}}}}


def test_closed_loop_finding_needs_more_than_the_spread():
    """The closed-loop finding: a widening within the seeds' spread is reported as such and does not hold."""
    from distill.experiment.findings import findings
    from distill.experiment.rows import CLOSED_METRICS, aggregate

    def facts(gkd_disp, sft_disp):
        rows = [_closed_row("gkd", s, d, 2.0) for s, d in enumerate(gkd_disp)]
        rows += [_closed_row("sft_student", s, d, 2.0) for s, d in enumerate(sft_disp)]
        rows += [_closed_row("rl", s, 20.0, 3.0) for s in range(3)]
        closed = {"rows": rows, "aggregate": aggregate(rows, CLOSED_METRICS)}
        return {f["id"]: f for f in findings({}, [], {}, closed=closed)}["closed_loop"]

    # open loop level (1.00x); closed loop GKD 10 +- 0.5 m against SFT 12 +- 0.5 m: wider and apart
    apart = facts([9.5, 10.0, 10.5], [11.5, 12.0, 12.5])
    assert apart["widens"] is True and apart["holds"] is True
    assert "open loop (first frames) SFT / GKD = 1.00x, closed loop (mean displacement from the expert) 1.20x" \
        in apart["text"]
    assert "separated by more than their spread (10.00 ± 0.50 vs 12.00 ± 0.50 m)" in apart["text"]
    # the same means with a spread of 3 m: wider, but within the spread
    close = facts([7.0, 10.0, 13.0], [9.0, 12.0, 15.0])
    assert close["widens"] is True and close["holds"] is False
    assert "within each other's spread (10.00 ± 3.00 vs 12.00 ± 3.00 m)" in close["text"]
    # GKD behind in closed loop: no widening
    behind = facts([13.0, 14.0, 15.0], [11.0, 12.0, 13.0])
    assert behind["widens"] is False and behind["holds"] is False and "does not widen" in behind["text"]


def test_dry_run_of_the_paper_presets(capsys):
    import train as train_script
    from distill.training.dryrun import PHASES

    est = train_script.main(["--method", "gkd", "--config", "paper", "--model", "qwen3-1.7b",
                             "--teacher", "qwen3-8b", "--dry-run"])
    printed = capsys.readouterr().out
    assert 1.70e9 < est["student_params"] < 1.75e9 and 8.1e9 < est["teacher_params"] < 8.3e9
    assert est["fsdp_units"] == 28 + 1 and est["world_size"] == 8 and est["precision"] == "bf16"
    assert (est["micro_batch"], est["grad_accum"]) == (1, 1)  # effective batch 8 on 8 GPUs
    mem = est["memory_gib"]
    assert {"student_master_adam", "student_grads_fp32", "student_gathered_units_bf16", "activations", "fused_loss",
            "loss_gradients", "student_load_fp32", "optimizer_temporaries", "rollout_inference_copy_bf16",
            "rollout_gather_unsharded_bf16", "rollout_kv_cache", "rollout_prefill_activations", "teacher_bf16",
            "teacher_hidden_states", "cuda_context"} == set(mem)
    assert "student_accumulated_grads_fp32" not in mem  # no accumulation on 8 GPUs
    assert set(est["phases"]) == set(mem) and all(set(ps) <= set(PHASES) for ps in est["phases"].values())
    # every phase total is the sum of its lines; the plan is the largest phase, the training micro-batch
    for phase, total in est["phase_gib"].items():
        assert total == pytest.approx(sum(v for k, v in mem.items() if phase in est["phases"][k]))
    assert est["peak_phase"] == "train" and est["total_gib"] == max(est["phase_gib"].values())
    assert est["total_gib"] < sum(mem.values())  # not everything is live at once (e.g. the gather's copies)
    # the measured per-token constants: 55.4 bytes per token per hidden unit per block in bf16
    h, L = 2048, 28
    assert mem["activations"] * 2**30 / (est["tokens_per_micro_batch"] * h * L) == pytest.approx(55.7, abs=0.2)
    assert est["chunk_rows"] == 512 and est["supervised_rows"] == 512  # 512 new tokens, chunk 1024
    assert 0.5 <= mem["cuda_context"] <= 1.0
    assert 10 < est["total_gib"] < 141  # fits an H200
    assert "FSDP2 units" in printed and "phase totals" in printed and "total (peak: train)" in printed
    for key in mem:
        assert f"  {key} " in printed
    assert json.loads(printed.strip().splitlines()[-1])["method"] == "gkd"
    # one GPU: the whole student state on it, the paper's 4 x 2 teacher layout, no inference copy for sft
    est1 = train_script.main(["--method", "sft", "--config", "paper", "--model", "qwen3-8b", "--dry-run",
                              "--world-size", "1"])
    mem1 = est1["memory_gib"]
    assert (est1["micro_batch"], est1["grad_accum"]) == (4, 2) and est1["precision"] == "autocast"
    assert 120 < mem1["student_master_adam"] + mem1["student_grads_fp32"] < 124  # 16 bytes x 8.19e9, unsharded
    assert "train" in est1["phases"]["student_grads_fp32"]  # accumulation: micro-batch 1's .grad meets micro-batch 2
    assert "student_autocast_weights_bf16" in mem1 and not any(k.startswith(("rollout_", "teacher_")) for k in mem1)
    # teacher_fsdp + seq_kd: the teacher's gathered inference copy and its all-gather
    est2 = train_script.main(["--method", "gkd", "--config", "paper", "--model", "qwen3-1.7b", "--teacher", "qwen3-8b",
                              "--dry-run", "--model.teacher_fsdp=true", "--gkd.seq_kd=true"])
    mem2 = est2["memory_gib"]
    assert mem2["teacher_bf16"] == pytest.approx(mem["teacher_bf16"] / 8)
    assert mem2["teacher_seq_kd_inference_copy_bf16"] == pytest.approx(mem["teacher_bf16"])
    assert {"teacher_load_unit_bf16", "teacher_root_unit_gathered_bf16", "teacher_gather_unsharded_bf16",
            "teacher_kv_cache", "teacher_prefill_activations"} <= set(mem2)
    # accumulation on several GPUs: FSDP2's unsharded fp32 gradients between micro-batches
    est4 = train_script.main(["--method", "sft", "--config", "paper", "--model", "qwen3-8b", "--dry-run",
                              "--world-size", "2", "--train.micro_batch_size=1"])
    assert est4["grad_accum"] == 4
    assert est4["memory_gib"]["student_accumulated_grads_fp32"] == pytest.approx(4 * est4["student_params"] / 2**30)


@pytest.mark.slow
def test_eval_generate_and_score_cli_on_a_trained_checkpoint(smoke_run, tmp_path, capsys):
    """``eval.py generate`` (through distill.evaluation.evaluate and rollout) then ``eval.py score`` on its pickle."""
    import pickle

    import torch

    import eval as eval_script

    out, _, _ = smoke_run
    ckpt, data = out / "teacher" / "t0" / "epoch_2", out / "data"
    metrics = eval_script.main(["generate", "--checkpoint", str(ckpt), "--data", str(data), "--split", "val",
                                "--out", str(tmp_path / "g"), "--max-new-tokens", "16", "--batch-size", "3",
                                "--limit", "5"])
    assert metrics["n_frames"] == 5 and metrics["split"] == "val"
    answers = [json.loads(line) for line in (tmp_path / "g" / "answers.jsonl").read_text().splitlines()]
    # rendered with the checkpoint's saved template, the miniature's qwen3_nothink (no think block)
    assert len(answers) == 5 and all(a["prompt"].endswith("<|im_end|>\n<|im_start|>assistant\n") for a in answers)
    assert not any("<think>" in a["prompt"] for a in answers)
    with open(tmp_path / "g" / "pred.pkl", "rb") as f:
        assert set(pickle.load(f)) <= {a["token"] for a in answers}
    # Greedy answers do not depend on the batch size: claimed for CPU fp32 only (what this test
    # checks when it runs on the CPU, as rollout's test_batch_invariance does for the sampler).
    # eval.py generates in bf16 on CUDA when a GPU is present, and bf16 GEMMs are not
    # batch-invariant (another batch shape picks other kernels and split reductions: a last-bit
    # change that can flip a near-tied argmax and everything after it), so there the answers of the
    # two batch sizes are not compared.
    eval_script.main(["generate", "--checkpoint", str(ckpt), "--data", str(data), "--split", "val",
                      "--out", str(tmp_path / "g1"), "--max-new-tokens", "16", "--batch-size", "1", "--limit", "5"])
    if not torch.cuda.is_available():  # eval.py's default device: CPU, fp32
        assert (tmp_path / "g1" / "answers.jsonl").read_text() == (tmp_path / "g" / "answers.jsonl").read_text()
    capsys.readouterr()
    scored = eval_script.main(["score", "--baseline", "constant_velocity", "--data", str(data),
                               "--out", str(tmp_path / "cv.json")])
    assert scored["format_errors"] == 0 and "| constant_velocity |" in capsys.readouterr().out


@pytest.mark.slow
def test_eval_generate_with_a_draft_writes_the_teachers_answers(smoke_run, tmp_path, capsys):
    """``eval.py generate --draft``: a student drafting for its teacher (speculative decoding) gives
    the teacher's greedy answers byte for byte, and the acceptance figures; a draft of another
    tokenizer is refused before anything is generated; the closed loop takes a draft the same way."""
    import eval as eval_script
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import train_tokenizer
    from distill.training.checkpoint import save_checkpoint

    out, _, _ = smoke_run
    teacher, student, data = out / "teacher" / "t0" / "epoch_2", out / "gkd" / "s0" / "epoch_2", out / "data"
    common = ["--checkpoint", str(teacher), "--data", str(data), "--split", "val", "--max-new-tokens", "40",
              "--batch-size", "3", "--limit", "5"]
    eval_script.main(["generate", *common, "--out", str(tmp_path / "alone")])
    for name, draft, k in (("student", student, "3"), ("itself", teacher, "5")):
        metrics = eval_script.main(["generate", *common, "--out", str(tmp_path / name), "--draft", str(draft),
                                    "--draft-k", k])
        assert (tmp_path / name / "answers.jsonl").read_bytes() == (tmp_path / "alone" / "answers.jsonl").read_bytes()
        d = metrics["draft"]
        assert d["k"] == int(k) and d["checkpoint"] == str(draft) and d["proposed"] > 0
        assert d["acceptance_rate"] == d["accepted"] / d["proposed"] and d["tokens_per_pass"] >= 1.0
    assert metrics["draft"]["acceptance_rate"] == 1.0  # the teacher as its own draft
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["draft"]["k"] == 5

    other = tmp_path / "other_vocab"
    tok = train_tokenizer(["a b c d e f g h 0 1 2 3 4 5 6 7 8 9"] * 4, 300)
    save_checkpoint(other, model_state=CausalLM(CausalLM.from_pretrained(student).config, seed=0).state_dict(),
                    model_config=CausalLM.from_pretrained(student).config, tokenizer=tok, run_config=None)
    with pytest.raises(ValueError, match=r"--draft .*other_vocab: its tokenizer or vocabulary .* a draft must share"):
        eval_script.main(["generate", *common, "--out", str(tmp_path / "refused"), "--draft", str(other)])
    assert not (tmp_path / "refused" / "answers.jsonl").exists()

    loop = ["closed-loop", "--checkpoint", str(teacher), "--episodes", "2", "--duration", "2", "--max-new-tokens",
            "40"]
    alone = eval_script.main([*loop, "--out", str(tmp_path / "cl")])
    drafted = eval_script.main([*loop, "--out", str(tmp_path / "cl_draft"), "--draft", str(student), "--draft-k", "3"])
    assert drafted["aggregate"] == alone["aggregate"] and drafted["draft"]["proposed"] > 0


@pytest.mark.slow
def test_the_report_has_each_student_as_the_teachers_draft(smoke_run):
    """The drafts stage: every student row of every seed drafts for the teacher with the teacher's
    own answers, k chosen among the recipe's; the report's table and finding come from it."""
    from distill.experiment.recipes import RECIPES, STUDENT_ROWS

    out, report, _ = smoke_run
    recipe = RECIPES["smoke"]
    rows = report["drafts"]["rows"]
    assert sorted((r["name"], r["seed"]) for r in rows) == sorted(
        (name, s) for name in STUDENT_ROWS for s in recipe.student_seeds)
    for r in rows:
        assert r["answers_differing"] == 0 and r["k"] in recipe.draft_ks and set(r["val_seconds"]) == {"2", "3"}
        assert r["prompts"] == recipe.draft_test_limit and 0.0 <= r["acceptance_rate"] <= 1.0
        assert r["tokens_per_pass"] >= 1.0 and r["wall_ratio"] > 0
    assert set(report["drafts"]["aggregate"]) == set(STUDENT_ROWS)
    assert any(f["id"] == "drafts" for f in report["findings"])
    assert "## Each student as the teacher's draft" in (out / "report.md").read_text()

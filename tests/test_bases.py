"""The numeracy corpus (``distill.experiment.numeracy``) and the base models trained on it
(``distill.experiment.bases``): the exercises are right and hold nothing of the task, pretraining
learns, committed bases are reused only when their record agrees with the run and their bytes with
their digests."""
import dataclasses
import json
import random
import re

import pytest

from distill.experiment import numeracy

_NUM = r"-?\d+\.\d\d"


def test_documents_are_reproducible_and_varied():
    a, b = numeracy.documents(3, 300), numeracy.documents(3, 300)
    assert a == b and a != numeracy.documents(4, 300)
    assert len(set(a)) > 290
    rng = random.Random(0)
    for name, family in numeracy.FAMILIES.items():
        assert re.search(_NUM, family(rng)), name


def test_nothing_of_the_planning_task():
    """No GPT-Driver words, no driving frames: the corpus is generic arithmetic text."""
    text = "\n".join(numeracy.documents(0, 3000)).lower()
    for word in ("trajectory", "waypoint", "ego", "perception", "mission", "velocity", "vehicle", "driving",
                 "can bus", "heading", "meta action", "notable objects"):
        assert word not in text, word


def test_the_arithmetic_is_right():
    rng, checked = random.Random(1), 0
    for _ in range(400):
        doc = numeracy.FAMILIES["sum_diff"](rng)
        a, b, r = (float(x) for x in re.findall(_NUM, doc))
        op = "-" if (" - " in doc or "difference" in doc) else "+"
        assert abs((a + b if op == "+" else a - b) - r) <= 0.0100001, doc
        doc = numeracy.FAMILIES["progression"](rng)
        xs = [float(x) for x in re.findall(_NUM, doc.rsplit(": ", 1)[1])]  # the listed terms
        steps = {round(xs[i + 1] - xs[i], 2) for i in range(len(xs) - 1)}
        assert max(steps) - min(steps) <= 0.0200001, doc
        doc = numeracy.FAMILIES["running_total"](rng)
        head, tail = doc.split(": ")
        xs, totals = [float(x) for x in re.findall(_NUM, head)], [float(x) for x in re.findall(_NUM, tail)]
        assert len(xs) == len(totals) and abs(sum(xs) - totals[-1]) <= 0.0100001, doc
        checked += 3
    assert checked == 1200


def test_lookup_answers_the_listed_values():
    rng = random.Random(2)
    for _ in range(200):
        doc = numeracy.FAMILIES["lookup"](rng)
        listing, answers = doc.split("Question:")
        for name, value in re.findall(r"The (\w+) is (" + _NUM + ")", answers):
            assert re.search(rf"\b{name}\b[^-\d]*{re.escape(value)}", listing), doc


def test_fmt_prints_like_the_task():
    assert [numeracy.fmt(x) for x in (0.004, -0.004, -1.5, 12.3)] == ["0.00", "0.00", "-1.50", "12.30"]
    assert numeracy.fmt(-0.001) == "0.00"


@pytest.fixture(scope="module")
def smoke_bases(tmp_path_factory):
    from distill.experiment import bases, steps
    from distill.experiment.recipes import RECIPES

    out = tmp_path_factory.mktemp("bases")
    recipe = dataclasses.replace(RECIPES["smoke"], base_steps=30, base_dir=None)
    steps.make_data(recipe, out)
    steps.make_tokenizer(recipe, out)
    return recipe, out, bases.make_bases(recipe, out, log=lambda s: None)


def test_pretraining_learns_and_records_its_budget(smoke_bases):
    from distill.qwen3.model import CausalLM

    recipe, out, rec = smoke_bases
    assert rec["reused"] is None and rec["fields"]["base_steps"] == 30
    for role in ("teacher", "student"):
        m = rec["models"][role]
        assert m["final_loss"] < m["first_loss"] - 1.0, m  # from ~ln(V) towards the corpus's statistics
        CausalLM.from_pretrained(out / "bases" / role)
    with open(out / "bases" / "bases.json") as f:
        assert json.load(f)["models"] == rec["models"]


def test_committed_bases_are_reused_only_when_they_agree(smoke_bases, tmp_path):
    import shutil

    from distill.experiment import bases, steps

    recipe, out, rec = smoke_bases
    committed = tmp_path / "committed"
    shutil.copytree(out / "bases", committed)
    run = tmp_path / "run"
    steps.make_data(recipe, run)
    steps.make_tokenizer(recipe, run)
    logs = []
    tok = bases.make_tokenizer(dataclasses.replace(recipe, base_dir=str(committed)), run, log=logs.append)
    assert tok["from"] == str(committed)  # the bases' own tokenizer, byte for byte
    assert bases.digest(run / "tokenizer" / "tokenizer.json") == rec["tokenizer_sha256"]
    again = bases.make_bases(dataclasses.replace(recipe, base_dir=str(committed)), run, log=logs.append)
    assert again["reused"] == str(committed) and again["models"] == rec["models"], logs
    assert bases.digest(run / "bases" / "teacher" / "model.safetensors") == rec["models"]["teacher"]["sha256"]
    # another budget: trained, not copied
    other = bases.make_bases(dataclasses.replace(recipe, base_dir=str(committed), base_steps=2), run,
                             log=logs.append)
    assert other["reused"] is None and any("does not agree" in m for m in logs)
    # bytes that do not match their digest: refused, naming the file
    with open(committed / "student" / "model.safetensors", "r+b") as f:
        f.seek(-4, 2)
        f.write(b"\0\0\0\1")
    with pytest.raises(ValueError, match="student/model.safetensors does not match its digest"):
        bases.make_bases(dataclasses.replace(recipe, base_dir=str(committed)), run, log=logs.append)
    # a record without its digests, or not JSON: refused, naming the file
    rec_file = committed / "bases.json"
    with open(rec_file) as f:
        record = json.load(f)
    del record["models"]
    rec_file.write_text(json.dumps(record))
    with pytest.raises(ValueError, match="bases.json has no digest"):
        bases.committed(dataclasses.replace(recipe, base_dir=str(committed)))
    rec_file.write_text("{not json")
    with pytest.raises(ValueError, match="bases.json is not valid JSON"):
        bases.committed(dataclasses.replace(recipe, base_dir=str(committed)))


def test_the_committed_bases_agree_with_the_mini_recipe():
    """``make mini`` copies the committed bases and their tokenizer rather than training them: the
    record agrees with the recipe and every file with its digest."""
    from distill.experiment import bases
    from distill.experiment.recipes import RECIPES
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer, model_vocab_size

    recipe = RECIPES["mini"]
    src = bases.committed(recipe)
    assert src is not None, f"{recipe.base_dir}/bases.json does not agree with the mini recipe"
    tok = load_tokenizer(src / "tokenizer")
    for role, preset in (("teacher", recipe.teacher_model), ("student", recipe.student_model)):
        with open(src / "bases.json") as f:
            assert json.load(f)["models"][role]["preset"] == preset
        model = CausalLM.from_pretrained(src / role)
        assert model.config.vocab_size == model_vocab_size(tok)


def test_an_exercise_splits_into_its_question_and_answer():
    rng = random.Random(7)
    for name in numeracy.SCORED:
        for _ in range(50):
            doc = numeracy.FAMILIES[name](rng)
            q, a = numeracy.split_exercise(doc)
            assert q + a == doc and a.startswith(" ") and re.search(_NUM, a), (name, doc)
    q, a = numeracy.split_exercise("Compute 1.00 + 2.50. Result: 3.50")
    assert (q, a) == ("Compute 1.00 + 2.50. Result:", " 3.50")


def test_numeracy_score_of_a_random_model(smoke_bases):
    from distill.experiment import bases
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer

    _, out, rec = smoke_bases
    tok = load_tokenizer(out / "tokenizer")
    model = CausalLM.from_pretrained(out / "bases" / "student")
    score = bases.numeracy_score(model, tok, per_family=4)
    assert set(score) == set(numeracy.SCORED) and all(0.0 <= v <= 1.0 for v in score.values())
    assert set(rec["models"]["student"]["numeracy"]) == set(numeracy.SCORED)

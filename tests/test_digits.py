"""distill.evaluation.digits: each trajectory digit's teacher-forced loss, attributed by character."""
import math
import os

from distill_helpers import reference_nll


def test_char_classes_name_waypoint_coordinate_and_digit():
    from distill.evaluation.digits import _char_classes

    answer = "Thoughts: 1.5 m\nTrajectory:\n[(-0.01,6.16), (12.40,-3.05)]"
    cls = _char_classes(answer)
    at = {answer.index(s) + o: c for s, o, c in [("0.01", 0, (0, 0, 0)), ("0.01", 2, (0, 0, 1)), ("0.01", 3, (0, 0, 2)),
                                                 ("6.16", 0, (0, 1, 0)), ("6.16", 3, (0, 1, 2)),
                                                 ("12.40", 0, (1, 0, 0)), ("12.40", 1, (1, 0, 0)),
                                                 ("12.40", 3, (1, 0, 1)), ("3.05", 2, (1, 1, 1))]}
    for pos, want in at.items():
        assert cls[pos] == want, (answer[pos], cls.get(pos), want)
    assert answer.index("1.5") not in cls  # a number before the trajectory is not a waypoint
    assert _char_classes("no trajectory here 1.00") == {}


def test_digit_losses_split_the_answer_loss_exactly(fixture_data_dir, sft_teacher_dir):
    from distill.evaluation.digits import digit_losses, main
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer
    from distill.training.data import load_examples

    ckpt, data = sft_teacher_dir, fixture_data_dir
    model, tok = CausalLM.from_pretrained(ckpt).eval(), load_tokenizer(ckpt)
    examples = load_examples(os.path.join(data, "val.json"), tok, max_prompt_tokens=4096, max_answer_tokens=4096)[:4]
    r = digit_losses(model, tok, examples, batch_size=3)
    # one tenths digit per coordinate
    assert r["count"][:, :, 1].sum() == r["count"][:, :, 2].sum() == 12 * len(examples)
    ref, n = 0.0, 0
    for e in examples:  # each example alone, float64 log-softmax
        nll = reference_nll(model, e)[len(e.prompt_ids) - 1:]
        ref, n = ref + float(nll.sum()), n + nll.numel()
    assert math.isclose(r["total"].sum() + r["other"][0], ref, rel_tol=1e-6)
    assert r["count"].sum() + r["other"][1] == n
    out = main(["--checkpoint", ckpt, "--data", data, "--limit", "2"])
    assert out["n_examples"] == 2 and len(out["nats"]["y_tenths"]) == 6


def test_decimal_tokens_count_as_one_fraction_each(fixture_data_dir):
    """With ``numbers="decimal"`` a token such as ``.74`` is one ``fraction`` of one coordinate, an
    integer token such as ``12`` one ``int``; the split still adds up to the answer's NLL."""
    from distill.evaluation.digits import KINDS, _token_class, digit_losses
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import model_vocab_size, train_tokenizer
    from distill.training.data import load_examples
    from distill.training.presets import model_preset
    from planning_eval import load_messages

    data = fixture_data_dir
    texts = [m["content"] for r in load_messages(os.path.join(data, "train.json")) for m in r["messages"]]
    tok = train_tokenizer(texts + [" ".join(f"{i % 7}.{i:02d}" for i in range(100))] * 20, 700, numbers="decimal")
    model = CausalLM(model_preset("tiny-student", model_vocab_size(tok)), seed=0).eval()
    examples = load_examples(os.path.join(data, "val.json"), tok, max_prompt_tokens=4096, max_answer_tokens=4096)[:3]
    r = digit_losses(model, tok, examples, batch_size=2)
    frac, whole = KINDS.index("fraction"), KINDS.index("int")
    pieces = [[tok.decode([t]) for t in e.answer_ids] for e in examples]
    n_frac = sum(p.startswith(".") and len(p) == 3 for ps in pieces for p in ps)  # only the trajectory has numbers
    assert r["count"][:, :, frac].sum() == n_frac == 12 * len(examples)  # every coordinate ends in one such token
    assert r["count"][:, :, whole].sum() >= 12 * len(examples)  # every coordinate has integer digits
    ref = sum(float(reference_nll(model, e)[len(e.prompt_ids) - 1:].sum()) for e in examples)
    assert math.isclose(r["total"].sum() + r["other"][0], ref, rel_tol=1e-6)
    classes = {0: (0, 1, 0), 1: (0, 1, 0), 3: (0, 1, 1), 4: (0, 1, 2)}  # "12.74" as waypoint 1's y
    assert _token_class(classes, 0, "12") == (0, 1, 0)
    assert _token_class(classes, 2, ".74") == (0, 1, 3)
    assert _token_class(classes, 2, ".7") == (0, 1, 1)
    assert _token_class(classes, 1, "2.") is None and _token_class(classes, 2, ".") is None

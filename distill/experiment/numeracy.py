"""A generic numeracy corpus: short exercises that state decimal quantities and read, copy, compare
and combine them, in varied wording, for the miniature's base models (``distill.experiment.bases``).

What a pretrained LLM brings to the planning task and nothing of the task itself: no driving frames,
no trajectories, no GPT-Driver prompts or answers. Numbers are printed as the task prints them (two
decimals, a leading ``-`` when negative), as any text with such numbers would. The families
(``FAMILIES``): copying numbers and pairs, looking a labelled value up in a list, sums and
differences, small multiples and halves, comparisons and sorting, differences of a sequence,
arithmetic progressions (a start and a step), sequences whose step grows by a constant, running
totals, and progressions of pairs. ``document(rng)`` draws one exercise; ``documents(seed, n)`` a
reproducible stream; ``split_exercise(doc)`` its question and the answer that follows its last cue
(what ``distill.experiment.bases.numeracy_score`` asks a model to complete).
"""
from __future__ import annotations

import random

__all__ = ["FAMILIES", "SCORED", "document", "documents", "fmt", "split_exercise"]

_NAMES = ("alpha", "beta", "gamma", "delta", "sigma", "omega", "red", "blue", "green", "amber", "north", "south",
          "east", "west", "left", "right", "width", "height", "depth", "mass", "rate", "price", "cost", "weight",
          "first", "second", "third", "last", "inner", "outer", "upper", "lower", "base", "peak", "total", "level")
_UNITS = ("", "", " m", " kg", " s", " units", " points")


def fmt(x: float) -> str:
    """A number as the task prints it: two decimals, ``-`` when negative, never ``-0.00``."""
    s = f"{x:.2f}"
    return "0.00" if s == "-0.00" else s


def _num(rng: random.Random, scale: float | None = None) -> float:
    """A signed two-decimal quantity; magnitudes from hundredths to tens, like printed measurements."""
    scale = scale if scale is not None else rng.choice((0.5, 2.0, 8.0, 20.0, 50.0))
    return round(rng.uniform(-scale, scale), 2)


def _copy(rng):
    xs = [_num(rng) for _ in range(rng.randint(1, 6))]
    text = ", ".join(fmt(x) for x in xs)
    lead = rng.choice(("Copy the numbers: ", "Repeat after me: ", "Write again: ", "Say back: "))
    return f"{lead}{text}\nAnswer: {text}"


def _copy_pairs(rng):
    ps = [(_num(rng), _num(rng)) for _ in range(rng.randint(1, 6))]
    text = ", ".join(f"({fmt(a)},{fmt(b)})" for a, b in ps)
    lead = rng.choice(("Copy the pairs: ", "The points are ", "Pairs: "))
    return f"{lead}{text}\nAgain: [{text}]"


def _lookup(rng):
    names = rng.sample(_NAMES, rng.randint(2, 7))
    unit = rng.choice(_UNITS)
    vals = {n: _num(rng) for n in names}
    style = rng.randrange(3)
    if style == 0:
        listing = "\n".join(f" - {n}: ({fmt(v)})" for n, v in vals.items())
    elif style == 1:
        listing = ", ".join(f"{n} = {fmt(v)}{unit}" for n, v in vals.items())
    else:
        listing = "; ".join(f"the {n} is {fmt(v)}{unit}" for n, v in vals.items())
    ask = rng.sample(names, rng.randint(1, min(3, len(names))))
    answers = "\n".join(f"The {n} is {fmt(vals[n])}{unit}." for n in ask)
    return f"Values:\n{listing}\nQuestion: what is {', '.join(ask)}?\n{answers}"


def _sum_diff(rng):
    a, b = _num(rng), _num(rng)
    op = rng.choice(("+", "-"))
    r = a + b if op == "+" else a - b
    return rng.choice((f"{fmt(a)} {op} {fmt(b)} = {fmt(r)}",
                       f"Compute {fmt(a)} {op} {fmt(b)}. Result: {fmt(r)}",
                       f"{'The sum' if op == '+' else 'The difference'} of {fmt(a)} and {fmt(b)} is {fmt(r)}."))


def _multiple(rng):
    a = _num(rng)
    k = rng.choice((2, 3, 4, 5, 6, 0.5, 0.25, 1.5))
    r = round(a * k, 2)
    if k == 0.5:
        return rng.choice((f"Half of {fmt(a)} is {fmt(r)}.", f"{fmt(a)} / 2 = {fmt(r)}"))
    return rng.choice((f"{k} x {fmt(a)} = {fmt(r)}", f"{fmt(a)} times {k} is {fmt(r)}."))


def _compare(rng):
    xs = [_num(rng) for _ in range(rng.randint(2, 6))]
    kind = rng.randrange(4)
    listing = ", ".join(fmt(x) for x in xs)
    if kind == 0:
        return f"Which is larger, {fmt(xs[0])} or {fmt(xs[1])}? {fmt(max(xs[:2]))}"
    if kind == 1:
        return f"Smallest of {listing}: {fmt(min(xs))}"
    if kind == 2:
        return f"Largest of {listing}: {fmt(max(xs))}"
    return f"Sorted: {listing} -> {', '.join(fmt(x) for x in sorted(xs))}"


def _differences(rng):
    start, step, grow = _num(rng), _num(rng, 10.0), _num(rng, 1.0)
    xs, x, s = [], start, step
    for _ in range(rng.randint(3, 7)):
        xs.append(round(x, 2))
        x, s = x + s, s + grow
    diffs = [xs[i + 1] - xs[i] for i in range(len(xs) - 1)]
    return f"The steps between {', '.join(fmt(x) for x in xs)} are {', '.join(fmt(d) for d in diffs)}."


def _progression(rng):
    start, step = _num(rng), _num(rng, rng.choice((1.0, 5.0, 12.0)))
    xs = [start + step * (i + 1) for i in range(rng.randint(3, 8))]
    if rng.random() < 0.3:  # given its first two terms
        return f"Continue {fmt(start)}, {fmt(xs[0])}: " + ", ".join(fmt(x) for x in xs[1:])
    lead = rng.choice((f"Start at {fmt(start)} and add {fmt(step)} each time: ",
                       f"From {fmt(start)} in steps of {fmt(step)}: "))
    return lead + ", ".join(fmt(x) for x in xs)


def _growing_step(rng):
    start, step, grow = _num(rng, 5.0), _num(rng, rng.choice((2.0, 8.0))), _num(rng, rng.choice((0.1, 0.5, 1.0)))
    n = rng.randint(3, 8)
    xs, x, s = [], start, step
    for _ in range(n):
        x, s = x + s, s + grow
        xs.append(x)
    lead = rng.choice((f"Start at {fmt(start)}, first step {fmt(step)}, each step {fmt(grow)} more: ",
                       f"A sequence from {fmt(start)} whose steps begin at {fmt(step)} and change by {fmt(grow)}: "))
    return lead + ", ".join(fmt(x) for x in xs)


def _running_total(rng):
    xs = [_num(rng, rng.choice((1.0, 5.0))) for _ in range(rng.randint(2, 7))]
    totals, t = [], 0.0
    for x in xs:
        t += x
        totals.append(t)
    return f"Running totals of {', '.join(fmt(x) for x in xs)}: {', '.join(fmt(t) for t in totals)}"


def _pair_progression(rng):
    """Pairs that each add a step that changes by a constant: only the list states its numbers, so
    the pattern is read off the first pairs and continued (``SCORED`` leaves it out)."""
    (a, b), (da, db) = (_num(rng, 2.0), _num(rng, 2.0)), (_num(rng, 1.0), _num(rng, 10.0))
    ga, gb = _num(rng, 0.1), _num(rng, 0.5)
    n = rng.randint(3, 7)
    ps = []
    for _ in range(n):
        a, b, da, db = a + da, b + db, da + ga, db + gb
        ps.append(f"({fmt(a)},{fmt(b)})")
    lead = rng.choice(("Pairs that grow: ", "Each pair adds its step, the steps change a little: "))
    return f"{lead}[{', '.join(ps)}]"


FAMILIES = {"copy": _copy, "copy_pairs": _copy_pairs, "lookup": _lookup, "sum_diff": _sum_diff,
            "multiple": _multiple, "compare": _compare, "differences": _differences, "progression": _progression,
            "growing_step": _growing_step, "running_total": _running_total, "pair_progression": _pair_progression}
SCORED = tuple(f for f in FAMILIES if f != "pair_progression")  # the families whose answer the question fixes
_WEIGHTS = {"lookup": 3, "progression": 2, "growing_step": 2, "pair_progression": 2, "copy_pairs": 2}


def document(rng: random.Random) -> str:
    """One exercise of a family drawn with ``_WEIGHTS`` (1 where unnamed)."""
    names = list(FAMILIES)
    name = rng.choices(names, weights=[_WEIGHTS.get(n, 1) for n in names])[0]
    return FAMILIES[name](rng)


def documents(seed: int, n: int) -> list[str]:
    """``n`` exercises, reproducible from ``seed``."""
    rng = random.Random(seed)
    return [document(rng) for _ in range(n)]


_CUES = (": ", "= ", "? ", " is ", " are ", "-> ")


def split_exercise(doc: str) -> tuple[str, str]:
    """An exercise's question (up to its last cue) and its answer (the rest, from the cue's closing
    space, which the tokenizer joins to a sign): the answer is determined by the question, so a model
    that has learnt the arithmetic completes it."""
    at = max(doc.rfind(c) + len(c) - 1 for c in _CUES if c in doc)  # the cue's closing space
    return doc[:at], doc[at:]

"""distill.training.batcher: coin / fraction mixing, rank sharding, world-size independence."""
import pytest

from distill.training.batcher import Batcher


def plan(world, rank, **kw):
    args = dict(batch_size=8, group_size=2, seed=42, on_policy="mixed", lmbda=0.5)
    args.update(kw)
    return Batcher(40, world_size=world, rank=rank, micro_batch_size=min(2, 8 // world), **args)


def test_epochs_visit_every_example_once():
    b = plan(1, 0)
    assert b.steps_per_epoch == 5
    seen = sum((b.global_batch(s) for s in range(5)), [])
    assert sorted(seen) == list(range(40))
    assert b.global_batch(5) != b.global_batch(0)  # a new permutation next epoch
    assert plan(1, 0, shuffle=False).global_batch(1) == list(range(8, 16))


def test_coin_share_is_lambda_and_flips_whole_groups():
    for lmbda in (0.25, 0.5, 0.8):
        b = plan(1, 0, lmbda=lmbda)
        flags = [b.on_policy(s) for s in range(600)]
        for f in flags:
            assert all(f[g] == f[g + 1] for g in range(0, 8, 2))  # one coin per TRL micro-batch
        share = sum(map(sum, flags)) / (600 * 8)
        assert abs(share - lmbda) < 0.04, (lmbda, share)


def test_fraction_is_exact_per_batch():
    b = plan(1, 0, mixing="fraction", lmbda=0.5)
    assert all(sum(b.on_policy(s)) == 4 for s in range(50))
    assert len({tuple(b.on_policy(s)) for s in range(50)}) > 1


def test_methods():
    assert not any(plan(1, 0, on_policy="never").on_policy(3))
    assert all(plan(1, 0, on_policy="always").on_policy(3))


@pytest.mark.parametrize("world", [2, 4, 8])
def test_ranks_are_disjoint_and_agree_with_one_process(world):
    one = plan(1, 0)
    for step in (0, 3, 7):
        rows = [r for rank in range(world) for mb in plan(world, rank).rank_micro_batches(step) for r in mb]
        assert rows == one.rows(step)  # same rows, coins and seeds; disjoint slices in order
    micro = min(2, 8 // world)
    assert [len(mb) for mb in plan(world, 0).rank_micro_batches(0)] == [micro] * (8 // world // micro)


def test_seeds_depend_on_step_and_example():
    b = plan(1, 0)
    s0 = {r.example: r.seed for r in b.rows(0)}
    s5 = {r.example: r.seed for r in b.rows(5)}
    assert len(set(s0.values())) == 8
    assert all(s0[e] != s5[e] for e in set(s0) & set(s5))


def test_errors():
    with pytest.raises(ValueError, match="fewer than"):
        Batcher(3, batch_size=8, group_size=2, seed=0, on_policy="never")
    with pytest.raises(ValueError, match="world size"):
        Batcher(40, batch_size=8, group_size=2, seed=0, on_policy="never", world_size=3)
    with pytest.raises(ValueError, match="mixing"):
        Batcher(40, batch_size=8, group_size=2, seed=0, on_policy="mixed", mixing="half")


def test_group_by_length_visits_every_example_and_groups_lengths():
    import numpy as np

    from distill.training.batcher import MEGA_BATCHES

    rng = np.random.default_rng(0)
    n, B = 2 * MEGA_BATCHES * 8 + 13, 8  # two mega-batches, a partial third, a dropped tail
    lengths = rng.integers(100, 900, n)
    grouped = Batcher(n, batch_size=B, group_size=2, seed=3, on_policy="never", lengths=lengths)
    plain = Batcher(n, batch_size=B, group_size=2, seed=3, on_policy="never")
    steps = grouped.steps_per_epoch
    for epoch in range(2):
        batches = [grouped.global_batch(epoch * steps + k) for k in range(steps)]
        flat = sum(batches, [])
        assert len(set(flat)) == len(flat) == steps * B  # each example at most once, full batches only
        # the same examples as the plain plan's epoch (grouping reorders, it does not resample)
        assert sorted(flat) == sorted(sum((plain.global_batch(epoch * steps + k) for k in range(steps)), []))
        spread = np.mean([np.ptp(lengths[b]) for b in batches])
        plain_spread = np.mean([np.ptp(lengths[plain.global_batch(epoch * steps + k)]) for k in range(steps)])
        assert spread < 0.2 * plain_spread, (spread, plain_spread)
        # batches come in a shuffled order, not longest-first within each mega-batch
        firsts = [lengths[b[0]] for b in batches[:MEGA_BATCHES]]
        assert firsts != sorted(firsts, reverse=True)
    again = Batcher(n, batch_size=B, group_size=2, seed=3, on_policy="never", lengths=lengths)
    assert [again.global_batch(s) for s in range(steps)] == [grouped.global_batch(s) for s in range(steps)]
    assert grouped.global_batch(steps) != grouped.global_batch(0)  # a new grouping each epoch


def test_group_by_length_ranks_share_one_plan():
    import numpy as np

    lengths = np.arange(40) * 7 % 23
    world = [Batcher(40, batch_size=8, group_size=2, seed=1, on_policy="mixed", world_size=2, rank=r,
                     micro_batch_size=2, lengths=lengths) for r in range(2)]
    single = Batcher(40, batch_size=8, group_size=2, seed=1, on_policy="mixed", micro_batch_size=2, lengths=lengths)
    for step in range(7):
        rows = [row for r in world for mb in r.rank_micro_batches(step) for row in mb]
        assert rows == single.rows(step)


def test_group_by_length_needs_one_length_per_example():
    with pytest.raises(ValueError, match="one per example"):
        Batcher(40, batch_size=8, group_size=2, seed=1, on_policy="never", lengths=[5] * 39)

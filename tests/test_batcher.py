"""distill.batcher: coin / fraction mixing, rank sharding, world-size independence."""
import pytest

from distill.batcher import Batcher


def plan(world, rank, **kw):
    args = dict(batch_size=8, group_size=2, seed=42, method="gkd", lmbda=0.5)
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
    assert not any(plan(1, 0, method="sft").on_policy(3))
    assert all(plan(1, 0, method="rl").on_policy(3))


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
        Batcher(3, batch_size=8, group_size=2, seed=0, method="sft")
    with pytest.raises(ValueError, match="world size"):
        Batcher(40, batch_size=8, group_size=2, seed=0, method="sft", world_size=3)
    with pytest.raises(ValueError, match="mixing"):
        Batcher(40, batch_size=8, group_size=2, seed=0, method="gkd", mixing="half")

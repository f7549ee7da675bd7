"""The step plan: which examples form each global batch, which rows are on-policy, which rank and
micro-batch each row goes to, and each row's rollout seed. Everything is a pure function of
(run seed, step), so ranks agree without communicating and a resumed run replays the same plan.

Rules (docs/method.md, "On-policy and ground-truth rows (lambda)"):
  1. Epoch ``e`` visits the examples in a permutation seeded by (seed, e) (or in file order when
     not shuffling); global batch ``k`` of the epoch is the slice [k*B, (k+1)*B); a trailing partial
     batch is dropped. ``steps_per_epoch = N // B``; the data position is just the global step.
  2. Mixing ``coin`` (TRL): one flip ``random() <= lmbda`` per group of ``group_size`` consecutive
     rows of the global batch (TRL's per-device micro-batch), a whole group is on-policy or not.
     The flip is seeded by (seed, step, group), so every rank draws the same coins, and the coins
     do not depend on the world size.
  3. Mixing ``fraction``: exactly round(lmbda * B) rows of every global batch are on-policy, chosen
     by a permutation seeded by (seed, step).
  4. ``on_policy`` (the method's entry in distill/training/methods.py): ``"never"`` (sft), ``"always"`` (rl)
     or ``"mixed"`` (gkd: rules 2-3).
  5. Ranks get contiguous, disjoint slices of B / world rows, split into micro-batches of the
     per-rank size (``TrainConfig.layout``).
  6. Each row's rollout seed is derived from (seed, step, example index), independent of ranks.
  7. ``lengths`` given (``data.group_by_length``, HF's option of that name): the epoch's permutation
     is cut into mega-batches of ``MEGA_BATCHES`` global batches, each mega-batch is sorted by
     length (longest first) and cut into global batches, and the epoch's batches are then put in
     an order seeded by (seed, e). A batch holds rows of similar length, so little of it is
     padding (collate pads to the longest row); every example is still visited once per epoch.
"""
from __future__ import annotations

import random
from dataclasses import dataclass

import numpy as np

__all__ = ["Row", "Batcher", "derive_seed", "MEGA_BATCHES"]

MEGA_BATCHES = 50  # global batches per length-sorted mega-batch (rule 7; HF uses 50 too)


def derive_seed(*parts: int) -> int:
    """A 63-bit seed from integers (numpy SeedSequence hashing: stable across runs and platforms)."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(2, np.uint32)
               .astype(np.uint64).dot(np.array([1, 1 << 32], dtype=np.uint64)) & ((1 << 63) - 1))


@dataclass(frozen=True)
class Row:
    position: int  # row index in the global batch
    example: int  # index into the example list
    on_policy: bool
    seed: int  # rollout seed of this row


class Batcher:
    """Deterministic plan of global batches; ``on_policy`` in {never, mixed, always} (rule 4)."""

    def __init__(self, num_examples: int, *, batch_size: int, group_size: int, seed: int, on_policy: str,
                 lmbda: float = 0.5, mixing: str = "coin", shuffle: bool = True, world_size: int = 1,
                 rank: int = 0, micro_batch_size: int | None = None, lengths=None):
        if num_examples < batch_size:
            raise ValueError(f"only {num_examples} training examples, fewer than train.batch_size={batch_size}")
        if batch_size % world_size:
            raise ValueError(f"train.batch_size={batch_size} is not divisible by the world size {world_size}")
        if on_policy not in ("never", "mixed", "always"):
            raise ValueError(f"on_policy must be 'never', 'mixed' or 'always', got {on_policy!r}")
        if mixing not in ("coin", "fraction"):
            raise ValueError(f"gkd.mixing must be 'coin' or 'fraction', got {mixing!r}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} out of range for world size {world_size}")
        self.num_examples, self.batch_size, self.group_size = num_examples, batch_size, group_size
        self.seed, self.on_policy_rows, self.lmbda, self.mixing = seed, on_policy, lmbda, mixing
        self.shuffle, self.world_size, self.rank = shuffle, world_size, rank
        per_rank = batch_size // world_size
        self.micro_batch_size = micro_batch_size or per_rank
        if per_rank % self.micro_batch_size:
            raise ValueError(f"micro-batch {self.micro_batch_size} does not divide the per-rank batch {per_rank}")
        self.steps_per_epoch = num_examples // batch_size
        self.lengths = None
        if lengths is not None:
            self.lengths = np.asarray(lengths, dtype=np.int64)
            if self.lengths.shape != (num_examples,):
                raise ValueError(f"lengths: need one per example ({num_examples}), got shape {self.lengths.shape}")
        self._order_cache: dict[int, np.ndarray] = {}

    def epoch_order(self, epoch: int) -> np.ndarray:
        if epoch not in self._order_cache:
            if self.shuffle:
                rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5EED, epoch]))
                order = rng.permutation(self.num_examples)
            else:
                order = np.arange(self.num_examples)
            if self.lengths is not None:
                order = self._group_by_length(order, epoch)
            self._order_cache = {epoch: order}
        return self._order_cache[epoch]

    def _group_by_length(self, order: np.ndarray, epoch: int) -> np.ndarray:
        """Rule 7: length-sorted mega-batches, cut into batches, batches in a seeded order."""
        B, n = self.batch_size, self.steps_per_epoch * self.batch_size
        mega = MEGA_BATCHES * B
        # a stable sort keeps the permutation's order among equal lengths
        chunks = [c[np.argsort(-self.lengths[c], kind="stable")] for c in np.split(order[:n], range(mega, n, mega))]
        batches = np.concatenate(chunks).reshape(self.steps_per_epoch, B)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x1E46, epoch]))
        return np.concatenate([batches[rng.permutation(self.steps_per_epoch)].ravel(), order[n:]])

    def global_batch(self, step: int) -> list[int]:
        """Example indices of global step ``step`` (0-based, counted over all epochs)."""
        epoch, k = divmod(step, self.steps_per_epoch)
        return [int(i) for i in self.epoch_order(epoch)[k * self.batch_size:(k + 1) * self.batch_size]]

    def on_policy(self, step: int) -> list[bool]:
        """Per-row on-policy flags of the global batch (rules 2-4)."""
        B = self.batch_size
        if self.on_policy_rows == "never":
            return [False] * B
        if self.on_policy_rows == "always":
            return [True] * B
        if self.mixing == "fraction":
            k = int(round(self.lmbda * B))
            rows = set(np.random.default_rng(np.random.SeedSequence([self.seed, 0xF4AC, step]))
                       .permutation(B)[:k].tolist())
            return [r in rows for r in range(B)]
        flags = []
        for g in range(0, B, self.group_size):
            coin = random.Random(derive_seed(self.seed, 0xC014, step, g // self.group_size)).random() <= self.lmbda
            flags += [coin] * min(self.group_size, B - g)
        return flags

    def rows(self, step: int) -> list[Row]:
        """All rows of the global batch."""
        examples, flags = self.global_batch(step), self.on_policy(step)
        return [Row(r, e, f, derive_seed(self.seed, 0x0011, step, e)) for r, (e, f) in enumerate(zip(examples, flags))]

    def rank_micro_batches(self, step: int) -> list[list[Row]]:
        """This rank's micro-batches of global step ``step`` (rule 5)."""
        per_rank = self.batch_size // self.world_size
        mine = self.rows(step)[self.rank * per_rank:(self.rank + 1) * per_rank]
        m = self.micro_batch_size
        return [mine[i:i + m] for i in range(0, per_rank, m)]

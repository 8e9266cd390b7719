"""Stateless, resumable batch sampling.

The indices of optimiser step ``s`` are a pure function of ``(seed, s)``, so the data-loader position of a
checkpoint is just its step: a resumed run draws exactly the batches an uninterrupted run would have drawn,
with any number of workers, and no iterator state has to be pickled. Each process of a multi-GPU run takes
its own slice of the global batch, and each micro-batch of a gradient-accumulation step its own slice of
that.

A step's batch is drawn from one or more *pools* (``Mixture``): ``rows[k]`` indices from pool ``k`` by its
weights. Two pools give the fair human + robot rule of the experiments: a full robot batch, with the human
rows added beside it (``docs/training.md``, "Mixing").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence

import torch
from torch.utils.data import Sampler


@dataclasses.dataclass(frozen=True)
class Mixture:
    """Per step, ``rows[k]`` indices drawn with replacement from pool ``k`` by ``weights[k]`` (each (N,))."""

    weights: tuple[torch.Tensor, ...]
    rows: tuple[int, ...]

    def __post_init__(self):
        if len(self.weights) != len(self.rows) or not self.weights:
            raise ValueError(f"{len(self.weights)} weight vectors for {len(self.rows)} row counts")
        n = {int(w.numel()) for w in self.weights}
        if len(n) != 1:
            raise ValueError(f"pools index datasets of different sizes {sorted(n)}")
        for w, r in zip(self.weights, self.rows, strict=True):
            if w.ndim != 1 or w.numel() == 0 or not torch.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
                raise ValueError(
                    "sampling weights must be a non-empty 1-D vector of finite, non-negative numbers"
                )
            if r < 1:
                raise ValueError(f"every pool needs at least one row per step, got {r}")

    @classmethod
    def single(cls, weights: Sequence[float] | torch.Tensor, rows: int) -> Mixture:
        return cls((torch.as_tensor(weights, dtype=torch.float64),), (rows,))

    @property
    def batch_size(self) -> int:
        return sum(self.rows)

    def __len__(self) -> int:
        return int(self.weights[0].numel())


def step_indices(step: int, mixture: Mixture, seed: int) -> list[int]:
    """The global batch of step ``step``: each pool's rows, interleaved evenly (so every process and every
    micro-batch gets its share of each pool)."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    keyed: list[tuple[float, int, int]] = []  # (position in the batch, pool, row index)
    for pool, (w, r) in enumerate(zip(mixture.weights, mixture.rows, strict=True)):
        draw = torch.multinomial(w.double(), r, replacement=True, generator=g).tolist()
        keyed += [((i + 0.5) / r, pool, idx) for i, idx in enumerate(draw)]
    return [idx for _, _, idx in sorted(keyed)]


class StepBatchSampler(Sampler[list[int]]):
    """Yields micro-batches of indices for steps ``start_step, start_step + 1, ...`` (forever).

    The global batch of a step (``mixture.batch_size`` rows) is split into ``grad_accum`` micro-batches,
    and of each micro-batch this process keeps rows ``rank::world_size``.
    """

    def __init__(
        self,
        mixture: Mixture,
        seed: int,
        start_step: int = 0,
        grad_accum: int = 1,
        rank: int = 0,
        world_size: int = 1,
    ):
        batch_size = mixture.batch_size
        if batch_size % (grad_accum * world_size):
            raise ValueError(
                f"batch of {batch_size} rows must be divisible by grad_accum={grad_accum} x "
                f"processes={world_size}"
            )
        self.mixture, self.seed = mixture, seed
        self.start_step, self.grad_accum, self.rank, self.world_size = (
            start_step,
            grad_accum,
            rank,
            world_size,
        )

    def __iter__(self) -> Iterator[list[int]]:
        micro = self.mixture.batch_size // self.grad_accum
        step = self.start_step
        while True:
            batch = step_indices(step, self.mixture, self.seed)
            for k in range(self.grad_accum):
                yield batch[k * micro : (k + 1) * micro][self.rank :: self.world_size]
            step += 1

"""Stateless, resumable batch sampling.

The indices of optimiser step ``s`` are a pure function of ``(seed, s)``, so the data-loader position of a
checkpoint is just its step: a resumed run draws exactly the batches an uninterrupted run would have drawn,
with any number of workers, and no iterator state has to be pickled. Each process of a multi-GPU run takes
its own slice of the global batch, and each micro-batch of a gradient-accumulation step its own slice of
that.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
from torch.utils.data import Sampler


def step_indices(step: int, batch_size: int, weights: torch.Tensor, seed: int) -> list[int]:
    """The global batch of step ``step``: ``batch_size`` row indices drawn with replacement by ``weights``."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return torch.multinomial(weights, batch_size, replacement=True, generator=g).tolist()


class StepBatchSampler(Sampler[list[int]]):
    """Yields micro-batches of indices for steps ``start_step, start_step + 1, ...`` (forever).

    ``weights`` (N,) are the per-row sampling weights of the training mixture (they encode the human/robot
    ratio); the global batch of a step is split into ``grad_accum`` micro-batches, and of each micro-batch
    this process keeps rows ``rank::world_size``.
    """

    def __init__(
        self,
        weights: Sequence[float] | torch.Tensor,
        batch_size: int,
        seed: int,
        start_step: int = 0,
        grad_accum: int = 1,
        rank: int = 0,
        world_size: int = 1,
    ):
        w = torch.as_tensor(weights, dtype=torch.float64)
        if w.ndim != 1 or w.numel() == 0 or not torch.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise ValueError(
                "sampling weights must be a non-empty 1-D vector of finite, non-negative numbers"
            )
        if batch_size % (grad_accum * world_size):
            raise ValueError(
                f"batch_size={batch_size} must be divisible by grad_accum={grad_accum} x processes={world_size}"
            )
        self.weights, self.batch_size, self.seed = w, batch_size, seed
        self.start_step, self.grad_accum, self.rank, self.world_size = (
            start_step,
            grad_accum,
            rank,
            world_size,
        )

    def __iter__(self) -> Iterator[list[int]]:
        micro = self.batch_size // self.grad_accum
        step = self.start_step
        while True:
            batch = step_indices(step, self.batch_size, self.weights, self.seed)
            for k in range(self.grad_accum):
                yield batch[k * micro : (k + 1) * micro][self.rank :: self.world_size]
            step += 1

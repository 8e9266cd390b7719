"""The training data handed to the trainer: a map-style sample dataset, its per-row sampling weights, the
normalisation stats, and a JSON summary (datasets, sizes, tasks) recorded with the run."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import torch
from torch.utils.data import Dataset as TorchDataset
from torch.utils.data import default_collate


@dataclasses.dataclass
class TrainingData:
    dataset: TorchDataset  # index -> one sample (docs/architecture.md, sample table)
    weights: torch.Tensor  # (N,) sampling weight per index (encodes the human/robot mixing ratio)
    stats: dict[str, dict[str, list[float]]]  # JSON-able normalisation stats
    summary: dict[str, Any]  # {"datasets": [...], "tasks": [...], sizes}: recorded with the run
    collate: Callable[[list[dict[str, Any]]], dict[str, Any]] = default_collate

    def __post_init__(self):
        if len(self.weights) != len(self.dataset):
            raise ValueError(f"{len(self.weights)} sampling weights for {len(self.dataset)} samples")

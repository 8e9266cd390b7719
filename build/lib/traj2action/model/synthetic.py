"""Random batches in the sample format of docs/architecture.md, for benchmarks, smoke runs and tests."""

from __future__ import annotations

import torch

from traj2action import constants as C
from traj2action.model.config import ModelConfig
from traj2action.model.policy import required_stats


def unit_stats(cfg: ModelConfig) -> dict[str, dict[str, list[float]]]:
    """Identity normalisation (mean 0, std 1) for every key ``cfg`` needs."""
    return {k: {"mean": [0.0] * n, "std": [1.0] * n} for k, n in required_stats(cfg).items()}


def synthetic_batch(
    cfg: ModelConfig,
    batch_size: int,
    human_rows: int = 0,
    seed: int = 0,
    task: str = "pick up the water bottle",
) -> dict:
    """A batch with every key a training step reads; the last ``human_rows`` rows are human (no action)."""
    g = torch.Generator().manual_seed(seed)
    b, h = batch_size, cfg.chunk
    human = torch.arange(b) >= b - human_rows
    batch = {
        C.STATE: torch.randn(b, cfg.state_dim, generator=g) * ~human[:, None],
        C.TRAJECTORY_STATE: torch.randn(b, cfg.trajectory_dim, generator=g),
        C.ACTION: torch.randn(b, h, cfg.action_dim, generator=g) * ~human[:, None, None],
        C.ACTION_IS_PAD: human[:, None].expand(b, h).clone(),
        C.TRAJECTORY: torch.randn(b, h, cfg.trajectory_dim, generator=g),
        C.TRAJECTORY_IS_PAD: torch.zeros(b, h, dtype=torch.bool),
        C.HAS_ACTION: ~human,
        C.TASK: [task] * b,
    }
    if cfg.use_images:
        s = cfg.vision.image_size
        for cam in cfg.cameras:
            batch[C.IMAGE_PREFIX + cam] = torch.rand(b, 3, s, s, generator=g) * 2 - 1
            batch[C.IMAGE_MASK_PREFIX + cam] = torch.ones(b, dtype=torch.bool)
    if cfg.environment_state_dim:
        batch[C.ENVIRONMENT_STATE] = torch.randn(b, cfg.environment_state_dim, generator=g)
    return batch

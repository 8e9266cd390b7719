"""Normalisation inside the policy: mean-std with a floor on std, so jitter dims are not blown up."""

import torch

from traj2action import constants as C
from traj2action.model.config import MODEL_PRESETS
from traj2action.model.policy import STD_FLOOR, build_policy
from traj2action.model.synthetic import unit_stats


def test_std_below_the_floor_is_floored_and_round_trips():
    cfg = MODEL_PRESETS["tiny"]
    stats = unit_stats(cfg)
    stats[C.ACTION] = {"mean": [0.5] * cfg.action_dim, "std": [1e-6, 0.01] + [1.0] * (cfg.action_dim - 2)}
    policy = build_policy(cfg, stats)
    x = torch.tensor([[0.5 + 1e-5, 0.52] + [1.5] * (cfg.action_dim - 2)])
    z = policy._norm(C.ACTION, x)
    # 1e-5 of jitter on a dim with std 1e-6 stays small (1e-5 / STD_FLOOR), instead of becoming 10
    assert torch.allclose(z[0, :2], torch.tensor([1e-5 / STD_FLOOR, 2.0]), atol=1e-3)
    assert torch.allclose(policy._unnorm(C.ACTION, z), x, atol=1e-6)

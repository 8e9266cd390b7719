"""Schedule golden values, optimiser settings, the stateless sampler and training presets."""

import math

import pytest
import torch

from traj2action.config import ConfigError, override
from traj2action.train.config import TRAIN_PRESETS, ScheduleConfig, with_variant
from traj2action.train.optim import build_optimizer, build_scheduler, lr_at
from traj2action.train.sampler import Mixture, StepBatchSampler, step_indices

PAPER = ScheduleConfig()  # 1,000 warm-up, 160,000 cosine decay, floor 2.5e-6


def test_paper_schedule_golden_values():
    peak = 1e-4
    assert lr_at(0, peak, PAPER) == pytest.approx(peak / 1001)
    assert lr_at(999, peak, PAPER) == pytest.approx(peak * 1000 / 1001)
    assert lr_at(1000, peak, PAPER) == pytest.approx(peak)
    mid = 2.5e-6 + (peak - 2.5e-6) * 0.5 * (1 + math.cos(math.pi * 0.5))
    assert lr_at(1000 + 80_000, peak, PAPER) == pytest.approx(mid)
    assert lr_at(161_000, peak, PAPER) == pytest.approx(2.5e-6)
    assert lr_at(500_000, peak, PAPER) == pytest.approx(2.5e-6)
    lin = ScheduleConfig(warmup_steps=0, decay_steps=10, min_lr=0.0, kind="linear")
    assert [round(lr_at(s, 1.0, lin), 6) for s in (0, 5, 10)] == [1.0, 0.5, 0.0]


def test_optimizer_and_scheduler_follow_the_schedule():
    w = torch.nn.Parameter(torch.zeros(3))
    frozen = torch.nn.Parameter(torch.zeros(3), requires_grad=False)
    cfg = TRAIN_PRESETS["pi0"]
    opt = build_optimizer([w, frozen], cfg.optim)
    group = opt.param_groups[0]
    assert len(group["params"]) == 1
    assert group["betas"] == (0.9, 0.95) and group["eps"] == 1e-8 and group["weight_decay"] == 1e-10
    sched = build_scheduler(opt, cfg.optim, cfg.schedule)
    seen = []
    for _ in range(3):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen == pytest.approx([lr_at(s, 1e-4, cfg.schedule) for s in range(3)])
    with pytest.raises(ValueError, match="no trainable"):
        build_optimizer([frozen], cfg.optim)


def test_sampler_is_a_pure_function_of_the_step():
    weights = torch.tensor([1.0, 0.0, 3.0, 1.0])
    mix = Mixture.single(weights, 8)
    full = iter(StepBatchSampler(mix, seed=5, grad_accum=2))
    batches = [next(full) for _ in range(6)]
    resumed = iter(StepBatchSampler(mix, seed=5, start_step=2, grad_accum=2))
    assert [next(resumed) for _ in range(2)] == batches[4:6]
    assert batches[0] + batches[1] == step_indices(0, mix, 5)
    g = torch.Generator().manual_seed(5 * 1_000_003)  # one pool: exactly torch's multinomial draw
    assert step_indices(0, mix, 5) == torch.multinomial(weights.double(), 8, True, generator=g).tolist()
    assert all(i != 1 for b in batches for i in b)  # zero weight never drawn
    ranks = [next(iter(StepBatchSampler(mix, seed=5, rank=r, world_size=2))) for r in (0, 1)]
    assert sorted(ranks[0] + ranks[1]) == sorted(step_indices(0, mix, 5))
    with pytest.raises(ValueError, match="divisible"):
        StepBatchSampler(Mixture.single(weights, 6), seed=0, grad_accum=4)
    with pytest.raises(ValueError, match="weights"):
        Mixture.single(torch.tensor([]), 2)


def test_two_pools_give_every_micro_batch_and_process_its_share():
    robot = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    human = torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    mix = Mixture((robot, human), (8, 4))
    assert mix.batch_size == 12
    batch = step_indices(3, mix, 0)
    assert sum(i < 3 for i in batch) == 8 and sum(i >= 3 for i in batch) == 4
    micro = next(iter(StepBatchSampler(mix, seed=0, start_step=3, grad_accum=2)))
    assert sum(i < 3 for i in micro) == 4 and sum(i >= 3 for i in micro) == 2
    for r in (0, 1):
        part = next(iter(StepBatchSampler(mix, seed=0, start_step=3, rank=r, world_size=2)))
        assert sum(i < 3 for i in part) == 4 and sum(i >= 3 for i in part) == 2
    with pytest.raises(ValueError, match="sizes"):
        Mixture((robot, human[:3]), (1, 1))


def test_presets_validate_and_paper_preset_matches_the_paper():
    for name in TRAIN_PRESETS:
        cfg = TRAIN_PRESETS[name]
        if name != "pi0":  # pi0 needs its tokenizer directory to exist only when built
            cfg.validate()
    pi0 = TRAIN_PRESETS["pi0"]
    assert (pi0.optim.lr, pi0.batch_size, pi0.schedule.warmup_steps, pi0.schedule.decay_steps) == (
        1e-4,
        32,
        1000,
        160_000,
    )
    assert pi0.model.freeze_vision and pi0.schedule.min_lr == 2.5e-6
    assert with_variant(TRAIN_PRESETS["tiny"], "baseline").model.variant == "baseline"
    with pytest.raises(ConfigError, match="unknown variant"):
        with_variant(TRAIN_PRESETS["tiny"], "pi05")
    with pytest.raises(ConfigError, match="grad_accum"):
        override(TRAIN_PRESETS["tiny"], ["grad_accum=3"]).validate()
    with pytest.raises(ConfigError, match="unknown training preset"):
        TRAIN_PRESETS["nope"]

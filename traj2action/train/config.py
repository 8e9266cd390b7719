"""Training configs and the named training presets.

A training preset names a model preset and fixes the optimiser, the schedule, the batch and the loader
settings. ``traj2action train --preset P field=value ...`` overrides any field, nested ones included
(``model.expert.depth=2``, ``optim.lr=3e-4``, ``data.human_ratio=0.5``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from traj2action.config import ConfigError, Registry, frozen
from traj2action.model.config import MODEL_PRESETS, VARIANTS, ModelConfig


@frozen
class OptimConfig:
    """AdamW as in the paper (pi0 fine-tuning settings)."""

    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 1e-10
    grad_clip_norm: float = 1.0  # 0 disables clipping


@frozen
class ScheduleConfig:
    """Linear warm-up to ``optim.lr``, then decay to ``min_lr`` over ``decay_steps``, then flat."""

    warmup_steps: int = 1_000
    decay_steps: int = 160_000
    min_lr: float = 2.5e-6
    kind: Literal["cosine", "linear"] = "cosine"


@frozen
class AugmentConfig:
    """Training-time image augmentation (``traj2action.train.augment``); the values are pi0's own training
    (openpi), applied when ``enabled``. Cameras in ``wrist_cameras`` get the colour jitter alone."""

    enabled: bool = False
    crop_scale: float = 0.95  # side of the random crop, a fraction of the image's
    rotate_deg: float = 5.0  # largest rotation either way
    brightness: float = 0.3  # each factor uniform in [1 - a, 1 + a]
    contrast: float = 0.4
    saturation: float = 0.5
    wrist_cameras: tuple[str, ...] = ("ego",)

    def validate(self) -> AugmentConfig:
        if not 0.0 < self.crop_scale <= 1.0:
            raise ConfigError(f"augment.crop_scale must be in (0, 1], got {self.crop_scale}")
        if not 0.0 <= self.rotate_deg < 90.0:
            raise ConfigError(f"augment.rotate_deg must be in [0, 90), got {self.rotate_deg}")
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"augment.{name} must be in [0, 1], got {getattr(self, name)}")
        return self


@frozen
class DataConfig:
    """How the training mixture is drawn. Image size, cameras, chunk length and whether images or the
    environment state are loaded follow the model config, so they cannot disagree with it.

    Mixing (``docs/training.md``): ``beside`` (the default, and the experiments' rule) draws a full batch of
    ``batch_size`` robot rows every step and adds ``human_batch_size`` human rows beside it, so a variant
    with human data sees exactly the robot rows the baseline sees; ``ratio`` draws ``batch_size`` rows of
    which a fraction ``human_ratio`` is human in expectation (``None``: uniform over all frames).
    """

    mixing: Literal["beside", "ratio"] = "beside"
    human_batch_size: int | None = None  # beside: human rows per step; None: as many as batch_size
    human_ratio: float | None = None  # ratio: expected fraction of human rows; None: uniform over frames
    # The paper's best setting: human 30 fps, robot 10 fps. Robot actions are taken at the robot
    # trajectory's rate (recomputed between kept frames), so action k and trajectory point k coincide.
    human_trajectory_fps: float = 30.0
    robot_trajectory_fps: float = 10.0
    cache_mb: float = 512  # decoded-frame cache per dataset per worker


@frozen
class TrainConfig:
    model: ModelConfig
    data: DataConfig = DataConfig()
    optim: OptimConfig = OptimConfig()
    schedule: ScheduleConfig = ScheduleConfig()
    augment: AugmentConfig = AugmentConfig()
    steps: int = 30_000  # optimiser steps; the run stops here (resuming with more steps continues it)
    batch_size: int = 32  # global samples per optimiser step (all processes, all accumulation steps)
    grad_accum: int = 1
    # "auto": bf16 where the device computes it natively (a CUDA GPU with bf16; a CPU whose oneDNN reports
    # bf16 support: AVX512 or AMX), else full precision: on an AVX2-only CPU bf16 matmuls are emulated,
    # 0.3 against 54 GFLOP/s in fp32 (`bench train`, AMD EPYC), and a run would train 13x slower.
    mixed_precision: Literal["auto", "no", "bf16", "fp16"] = "auto"
    seed: int = 0
    save_every: int = 1_000  # steps; the last step is always saved
    keep_checkpoints: int = 2  # newest complete checkpoints kept (0 keeps all)
    log_every: int = 10
    log_with: tuple[str, ...] = ("tensorboard",)  # add "wandb" for Weights & Biases (optional extra)
    num_workers: int = 0  # data-loader worker processes
    # CPU threads for torch (0: torch's default). On a shared CPU one thread can be >10x faster than two:
    # a second OpenMP thread spins waiting for a core another process holds (docs/training.md).
    torch_threads: int = 0
    # torch.compile the loss (forward + backward, one graph): sim-state trains 1.4x faster than eager on this
    # CPU after about a minute of compiling (docs/training.md); off for tiny runs and tests, where compiling
    # dominates.
    compile: bool = False
    # A vision tower pretrained on simulated frames (``traj2action pretrain-vision`` writes the folder) that
    # a fresh run starts from, the small presets' stand-in for pi0's pretrained SigLIP; "" starts from
    # scratch. A resumed run reads its own checkpoint, not this.
    init_vision: str = ""

    def validate(self) -> TrainConfig:
        self.model.validate()
        if self.init_vision and not self.model.use_images:
            raise ConfigError("init_vision is set but the model reads no images")
        self.augment.validate()
        for name in ("steps", "batch_size", "grad_accum", "save_every", "log_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.batch_size % self.grad_accum:
            raise ConfigError(
                f"batch_size={self.batch_size} must be divisible by grad_accum={self.grad_accum}"
            )
        if self.optim.lr <= 0 or self.schedule.min_lr < 0 or self.schedule.min_lr > self.optim.lr:
            raise ConfigError("need optim.lr > 0 and 0 <= schedule.min_lr <= optim.lr")
        o, sc = self.optim, self.schedule
        if len(o.betas) != 2 or not all(0.0 <= b < 1.0 for b in o.betas):
            raise ConfigError(f"optim.betas must be two numbers in [0, 1), got {o.betas}")
        if o.eps <= 0 or o.weight_decay < 0 or o.grad_clip_norm < 0:
            raise ConfigError("need optim.eps > 0, optim.weight_decay >= 0 and optim.grad_clip_norm >= 0")
        if sc.warmup_steps < 0 or sc.decay_steps < 1:
            raise ConfigError("need schedule.warmup_steps >= 0 and schedule.decay_steps >= 1")
        if self.data.mixing not in ("beside", "ratio"):
            raise ConfigError(f"data.mixing must be 'beside' or 'ratio', got {self.data.mixing!r}")
        if self.data.human_ratio is not None and not 0.0 <= self.data.human_ratio <= 1.0:
            raise ConfigError(f"data.human_ratio must be in [0, 1], got {self.data.human_ratio}")
        if self.data.mixing == "beside" and self.data.human_ratio is not None:
            raise ConfigError(
                "data.human_ratio applies to data.mixing=ratio; with beside set data.human_batch_size"
            )
        if self.data.human_batch_size is not None and (
            self.data.mixing != "beside" or self.data.human_batch_size < 1
        ):
            raise ConfigError("data.human_batch_size must be >= 1 and needs data.mixing=beside")
        if abs(self.model.control_hz - self.data.robot_trajectory_fps) > 1e-9:
            raise ConfigError(
                f"model.control_hz={self.model.control_hz:g} must equal data.robot_trajectory_fps="
                f"{self.data.robot_trajectory_fps:g}: actions execute at the rate they were trained at "
                "(traj2action.train.config.with_data_clock sets it)"
            )
        for name in ("human_trajectory_fps", "robot_trajectory_fps"):
            if not getattr(self.data, name) > 0:
                raise ConfigError(f"data.{name} must be > 0, got {getattr(self.data, name)}")
        unknown = set(self.log_with) - {"tensorboard", "wandb"}
        if unknown:
            raise ConfigError(f"log_with: unknown trackers {sorted(unknown)}; known: tensorboard, wandb")
        return self


# Fields that may change between the first run and a resume without changing what is trained.
RESUMABLE_FIELDS = (
    "steps",
    "save_every",
    "keep_checkpoints",
    "log_every",
    "log_with",
    "num_workers",
    "torch_threads",
    "compile",
)


def bf16_is_native(device: str) -> bool:
    """Whether ``device`` ("cpu", "cuda", ...) runs bf16 matmuls natively rather than emulating them."""
    import torch

    if device == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device == "cpu":
        return torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    return False


def resolve_precision(mixed_precision: str, device: str) -> str:
    """The precision a run trains in on ``device``: ``auto`` becomes ``bf16`` where it is native, ``no``
    elsewhere; an explicit choice is kept."""
    if mixed_precision != "auto":
        return mixed_precision
    return "bf16" if bf16_is_native(device) else "no"


def with_data_clock(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with the model's action rate set to the robot trajectory's fps (docs/data.md, the one clock): the
    checkpoint then tells evaluation, ``run`` and ``serve`` the rate its chunks execute at."""
    return dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, control_hz=cfg.data.robot_trajectory_fps)
    )


def with_variant(cfg: TrainConfig, variant: str) -> TrainConfig:
    if variant not in VARIANTS:
        raise ConfigError(f"unknown variant {variant!r}; known: {', '.join(VARIANTS)}")
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, variant=variant))


TRAIN_PRESETS: Registry = Registry("training")

# The paper: pi0 base, batch 32, 1k warm-up, 160k cosine decay to 2.5e-6, frozen vision encoder, and the
# image augmentation of pi0's training.
TRAIN_PRESETS.register(
    "pi0",
    TrainConfig(
        model=dataclasses.replace(MODEL_PRESETS["pi0"], freeze_vision=True),
        augment=AugmentConfig(enabled=True),
        steps=30_000,
        save_every=1_000,
    ),
)

# Image policy trained from scratch in the simulation on this CPU: the schedule is the paper's shape
# scaled to a few thousand steps.
TRAIN_PRESETS.register(
    "sim",
    TrainConfig(
        model=MODEL_PRESETS["small"],
        optim=OptimConfig(lr=3e-4),
        schedule=ScheduleConfig(warmup_steps=100, decay_steps=3_000, min_lr=1e-5),
        steps=3_000,
        save_every=500,
        num_workers=1,
    ),
)

# The same without images (environment-state tokens): the fast setting for the experiment suites.
TRAIN_PRESETS.register(
    "sim-state",
    TrainConfig(
        model=MODEL_PRESETS["small-state"],
        optim=OptimConfig(lr=3e-4),
        schedule=ScheduleConfig(warmup_steps=100, decay_steps=3_000, min_lr=1e-5),
        steps=3_000,
        save_every=500,
    ),
)

# For tests: a handful of steps of the tiny model, full precision so results are exact.
TRAIN_PRESETS.register(
    "tiny",
    TrainConfig(
        model=MODEL_PRESETS["tiny"],
        schedule=ScheduleConfig(warmup_steps=2, decay_steps=20, min_lr=1e-5),
        steps=4,
        batch_size=4,
        mixed_precision="no",
        save_every=2,
        log_every=1,
        log_with=(),
    ),
)

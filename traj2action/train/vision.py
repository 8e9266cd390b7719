"""Pretrain the small presets' vision tower on simulated frames: a stand-in for pi0's pretrained backbone.

pi0 starts from PaliGemma, whose SigLIP tower already tells where things are in an image. The small presets
train theirs from scratch on a few dozen demos, and such a policy's plan misses a new layout's bottle by
about 2 cm, a spread and not a bias (docs/results.md, twenty-seventh session): reading positions from
pixels is what bounds it. This stage gives the tower that prior alone: it regresses each task body's
position (``observation.environment_state``, relative to the agent's endpoint) from every camera of
frames of simulated episodes that are not the training demos. Actions and trajectories are never read.
A policy starts from the result with ``init_vision=DIR`` (``traj2action train``); training then fine-tunes
the whole tower, as pi0 fine-tunes SigLIP.

Output folder: ``vision.safetensors`` (the tower's state dict, keys as in ``SiglipVision``) and
``vision.json`` (format, the tower's config, the cameras, the settings, the data and the measured errors).
"""

from __future__ import annotations

import contextlib
import itertools
import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from tqdm import tqdm

from traj2action import constants as C
from traj2action.config import ConfigError, diff, from_dict, frozen, to_dict
from traj2action.files import atomic_write
from traj2action.model.config import ModelConfig, VisionConfig
from traj2action.model.layers import SiglipVision
from traj2action.model.pretrained import CheckpointError, load_state_strict, read_versioned

FORMAT = "traj2action-vision"
FORMAT_VERSION = 1
WEIGHTS, CONFIG = "vision.safetensors", "vision.json"
POSE = 7  # numbers per body in observation.environment_state: position (3), quaternion (4)


@frozen
class VisionPretrainConfig:
    steps: int = 3000
    batch_size: int = 64
    lr: float = 5e-4
    weight_decay: float = 0.01
    warmup_steps: int = 100
    readout_dim: int = 16  # features a patch token hands the readout: the tower must keep where it is
    seed: int = 0
    torch_threads: int = 0  # 0: torch's default
    bf16: bool | None = None  # None: where the CPU computes it natively (as mixed_precision=auto)
    eval_batches: int = 20  # batches of each held-out set measured at the end

    def validate(self) -> VisionPretrainConfig:
        for name in ("steps", "batch_size", "readout_dim", "eval_batches"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.weight_decay < 0 or self.warmup_steps < 0:
            raise ConfigError("need lr > 0, weight_decay >= 0 and warmup_steps >= 0")
        return self


class PositionReadout(nn.Module):
    """Patch tokens of every camera (n_cam, B, N, W) -> body positions (B, 3 * bodies), normalised. Each token
    keeps ``readout_dim`` features in its place (no pooling), so where a thing is stays readable."""

    def __init__(self, n_tokens: int, width: int, readout_dim: int, out_dim: int, hidden: int = 256):
        super().__init__()
        self.token = nn.Linear(width, readout_dim)
        self.mlp = nn.Sequential(
            nn.LayerNorm(n_tokens * readout_dim),
            nn.Linear(n_tokens * readout_dim, hidden),
            nn.GELU(),
            nn.Linear(hidden, out_dim),
        )

    def forward(self, tokens: Tensor) -> Tensor:  # (n_cam, B, N, W) -> (B, out_dim)
        x = self.token(tokens).permute(1, 0, 2, 3).flatten(1)  # (B, n_cam * N * readout_dim)
        return self.mlp(x)


def position_columns(env_dim: int) -> np.ndarray:
    """Indices of the bodies' positions in an environment state of ``env_dim`` = 7 x bodies numbers."""
    if env_dim < POSE or env_dim % POSE:
        raise ConfigError(f"environment state of {env_dim} numbers is not {POSE} per body")
    return np.concatenate([np.arange(k, k + 3) for k in range(0, env_dim, POSE)])


def _environment_dim(roots: Sequence[str | Path]) -> int:
    from traj2action.data.io import read_info

    dims = set()
    for root in roots:
        ft = read_info(root).get("features", {}).get(C.ENVIRONMENT_STATE)
        if ft is None:
            raise ConfigError(f"{root} has no {C.ENVIRONMENT_STATE}: nothing to pretrain the tower on")
        dims.add(int(np.prod(ft["shape"])))
    if len(dims) != 1:
        raise ConfigError(f"the datasets' {C.ENVIRONMENT_STATE} sizes differ: {sorted(dims)}")
    return dims.pop()


def _frames(model: ModelConfig, roots: Sequence[str | Path]):
    """Every frame of ``roots`` with its images and environment state, through the training loader (the
    state's size was checked on every root by ``_environment_dim``)."""
    from traj2action.data.loader import LoaderConfig, TrajectoryDataset

    cfg = LoaderConfig(
        image_size=model.vision.image_size,
        cameras=tuple(model.cameras),
        chunk_size=1,
        images=True,
        use_environment_state=True,
    )
    return TrajectoryDataset(roots, cfg)


def _batches(samples, batch_size: int, seed: int) -> Iterator[dict]:
    """Uniformly drawn frames, forever; a pure function of the seed."""
    rng = np.random.default_rng(seed)
    while True:
        idx = rng.integers(0, len(samples), batch_size)
        yield torch.utils.data.default_collate([samples[int(i)] for i in idx])


def _images(model: ModelConfig, batch: dict) -> Tensor:  # -> (n_cam * B, 3, S, S), cameras stacked
    return torch.cat([batch[C.IMAGE_PREFIX + cam] for cam in model.cameras]).float()


class _Regressor(nn.Module):
    def __init__(self, model: ModelConfig, out_dim: int, readout_dim: int):
        super().__init__()
        self.n_cam = len(model.cameras)
        self.vision = SiglipVision(model.vision)
        n_tokens = self.n_cam * model.vision.num_patches
        self.readout = PositionReadout(n_tokens, model.vision.width, readout_dim, out_dim)

    def forward(self, images: Tensor) -> Tensor:  # (n_cam * B, 3, S, S) -> (B, out_dim)
        tokens = self.vision(images)  # (n_cam * B, N, W)
        return self.readout(tokens.unflatten(0, (self.n_cam, -1)))


def pretrain_vision(
    model: ModelConfig,
    cfg: VisionPretrainConfig,
    data: Sequence[str | Path],
    out: str | Path,
    held_out: Sequence[str | Path] = (),
    progress: bool = True,
) -> dict:
    """Train ``model``'s vision tower (and a readout dropped afterwards) to regress the bodies' positions in
    the frames of ``data``; write it to ``out`` and return the record of ``vision.json``: position error in
    cm on ``data`` and on each ``held_out`` set, beside the error of always answering the mean."""
    from traj2action.model.policy import init_weights
    from traj2action.train.config import ScheduleConfig, bf16_is_native
    from traj2action.train.optim import lr_at

    cfg = cfg.validate()
    model = model.validate()
    if not model.use_images:
        raise ConfigError("the model reads no images: there is no vision tower to pretrain")
    if not data:
        raise ConfigError("pretrain-vision needs at least one dataset")
    out = Path(out)
    if (out / WEIGHTS).exists():
        raise FileExistsError(f"{out / WEIGHTS} exists; choose another --out")
    env_dim = _environment_dim([*data, *held_out])
    cols = torch.as_tensor(position_columns(env_dim))
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    samples = _frames(model, data)
    positions = np.concatenate([ds.column(C.ENVIRONMENT_STATE) for ds in samples.datasets])[:, cols]
    mean = torch.as_tensor(positions.mean(0), dtype=torch.float32)
    std = torch.as_tensor(np.maximum(positions.std(0), 1e-3), dtype=torch.float32)
    net = _Regressor(model, len(cols), cfg.readout_dim)
    net.apply(init_weights)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    bf16 = bf16_is_native("cpu") if cfg.bf16 is None else cfg.bf16

    def autocast():
        return torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    schedule = ScheduleConfig(warmup_steps=cfg.warmup_steps, decay_steps=cfg.steps, min_lr=cfg.lr / 10)
    curve, batches = [], _batches(samples, cfg.batch_size, cfg.seed)
    net.train()
    for step in tqdm(range(cfg.steps), desc="pretrain vision", unit="step", disable=not progress):
        batch = next(batches)
        target = (batch[C.ENVIRONMENT_STATE][:, cols] - mean) / std  # (B, 3 * bodies)
        for group in opt.param_groups:
            group["lr"] = lr_at(step, cfg.lr, schedule)
        with autocast():
            pred = net(_images(model, batch))
        loss = torch.nn.functional.mse_loss(pred.float(), target)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"pretrain-vision: loss is {loss.item()} at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        if step % 50 == 0 or step == cfg.steps - 1:
            curve.append({"step": step, "loss": round(loss.item(), 5)})
    net.eval()

    def error(s, seed: int) -> dict:
        """Mean Euclidean position error (cm) per body over frames drawn from ``s``, and the mean's own."""
        errs, nulls = [], []
        with torch.no_grad(), autocast():
            for batch in itertools.islice(_batches(s, cfg.batch_size, seed), cfg.eval_batches):
                truth = batch[C.ENVIRONMENT_STATE][:, cols].float()
                pred = net(_images(model, batch)).float() * std + mean
                errs.append(_body_errors(pred, truth))
                nulls.append(_body_errors(mean.expand_as(truth), truth))
        return {
            "frames": len(s),
            "error_cm": [round(float(v), 3) for v in torch.cat(errs).mean(0)],
            "mean_error_cm": [round(float(v), 3) for v in torch.cat(nulls).mean(0)],
        }

    record = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "vision": to_dict(model.vision),
        "cameras": list(model.cameras),
        "pretrain": to_dict(cfg),
        "bf16": bf16,
        "data": [str(Path(r).resolve()) for r in data],
        "train": error(samples, cfg.seed + 1),  # the training frames, opened once
        "held_out": {str(Path(r).resolve()): error(_frames(model, [r]), cfg.seed + 2) for r in held_out},
        "curve": curve,
    }
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous() for k, v in net.vision.state_dict().items()}
    with atomic_write(out / WEIGHTS) as tmp:
        save_file(tensors, str(tmp), metadata={"format": FORMAT})
    with atomic_write(out / CONFIG) as tmp:
        tmp.write_text(json.dumps(record, indent=2) + "\n")
    return record


def _body_errors(pred: Tensor, truth: Tensor) -> Tensor:  # (B, 3 * bodies) x2 -> (B, bodies), cm
    return 100 * (pred - truth).unflatten(1, (-1, 3)).norm(dim=-1)


def load_vision(directory: str | Path, expected: VisionConfig) -> dict[str, Tensor]:
    """The tower's state dict from a ``pretrain-vision`` folder, refused unless its config is ``expected``."""
    directory = Path(directory)
    meta = read_versioned(
        directory / CONFIG,
        FORMAT,
        FORMAT_VERSION,
        "vision",
        "pretrain-vision folder",
        "pretrained vision config",
    )
    changed = diff(from_dict(VisionConfig, meta["vision"]), expected)
    if changed:
        raise CheckpointError(f"{directory} holds another vision tower: {'; '.join(changed)}")
    try:
        return load_file(str(directory / WEIGHTS))
    except Exception as e:  # safetensors raises its own error types for truncated or corrupt files
        raise CheckpointError(f"{directory / WEIGHTS} is unreadable: {e}") from e


def init_vision(policy: nn.Module, directory: str | Path) -> None:
    """Start ``policy``'s vision tower from a ``pretrain-vision`` folder (missing or extra tensors fail)."""
    state = load_vision(directory, policy.cfg.vision)
    load_state_strict(policy.vision, state, str(Path(directory) / WEIGHTS))


def describe(record: dict) -> str:
    """One line of the errors, for the CLI."""
    parts = [f"train {record['train']['error_cm']} cm (mean {record['train']['mean_error_cm']})"]
    parts += [
        f"{Path(k).name} {v['error_cm']} cm (mean {v['mean_error_cm']})"
        for k, v in record["held_out"].items()
    ]
    return "; ".join(parts)

"""The training data handed to the trainer: a map-style sample dataset, its per-row sampling weights, the
normalisation stats, and a JSON summary (datasets, sizes, tasks) recorded with the run."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, default_collate
from torch.utils.data import Dataset as TorchDataset

from traj2action import constants as C
from traj2action.model.config import ModelConfig

from .config import TrainConfig
from .sampler import Mixture, StepBatchSampler


@dataclasses.dataclass
class TrainingData:
    dataset: TorchDataset  # index -> one sample (docs/architecture.md, sample table)
    pools: tuple[torch.Tensor, ...]  # (N,) sampling weights per pool: one (ratio mixing) or (robot, human)
    stats: dict[str, dict[str, list[float]]]  # JSON-able normalisation stats
    summary: dict[str, Any]  # {"datasets": [...], "tasks": [...], sizes}: recorded with the run
    collate: Callable[[list[dict[str, Any]]], dict[str, Any]] = default_collate

    def __post_init__(self):
        for w in self.pools:
            if len(w) != len(self.dataset):
                raise ValueError(f"{len(w)} sampling weights for {len(self.dataset)} samples")

    def mixture(self, cfg: TrainConfig) -> Mixture:
        """Rows per step: ``batch_size`` from one pool, or a full robot batch with the human rows beside it."""
        if len(self.pools) == 1:
            return Mixture(self.pools, (cfg.batch_size,))
        return Mixture(self.pools, (cfg.batch_size, cfg.data.human_batch_size or cfg.batch_size))


def _open(path: str | Path, cache_mb: float):
    from traj2action.data import Dataset

    return Dataset(path, cache_mb=cache_mb)


def check_datasets(model: ModelConfig, robot: Sequence, human: Sequence) -> None:
    """Every mismatch between the datasets and the model, as one clear error before any work starts."""
    if not robot:
        raise ValueError("training needs at least one robot dataset (--robot DIR)")
    if human and not model.learns_from_human_data:
        raise ValueError(
            "variant 'baseline' (pi0) learns from robot data only and would ignore the human datasets; "
            "drop --human, or use traj2action / naive_cotrain / shared_expert"
        )
    for role, datasets in (("robot", robot), ("human", human)):
        for ds in datasets:
            check_dataset(model, ds, role)


def check_dataset(model: ModelConfig, ds, role: str) -> None:
    """One dataset against the model, for the role it is used in ("robot" or "human"); raises ValueError
    naming the file and the field."""
    where = ds.root / "meta/info.json"
    if ds.embodiment != role:
        flag = "--human" if ds.embodiment == "human" else "--robot"
        raise ValueError(f"{ds.root} is a {ds.embodiment} dataset but was passed as {role} data; use {flag}")
    if ds.num_frames == 0 or ds.num_episodes == 0:
        raise ValueError(f"{ds.root}: the dataset is empty (no episodes)")
    if C.TRAJECTORY_STATE not in ds.features:
        raise ValueError(f"{where}: feature {C.TRAJECTORY_STATE!r} is missing")
    if model.use_images and not any(f"{C.IMAGE_PREFIX}{c}" in ds.camera_keys for c in model.cameras):
        raise ValueError(
            f"{where}: none of the model's cameras {list(model.cameras)} is in the dataset "
            f"(it has {ds.camera_keys or 'no cameras'})"
        )
    if role == "robot":
        for key, dim in ((C.STATE, model.state_dim), (C.ACTION, model.action_dim)):
            shape = ds.features[key]["shape"] if key in ds.features else None
            if shape != [dim]:
                raise ValueError(f"{where}: feature {key!r} has shape {shape}, the model expects [{dim}]")
    elif C.ENVIRONMENT_STATE not in ds.features and model.environment_state_dim:
        if model.use_images:
            return  # its rows carry images; the environment-state tokens get zeros
        # A state preset's prefix *is* the environment state: human rows without one would teach
        # the trajectory expert to plan blind (docs/data.md; docs/training.md).
        raise ValueError(
            f"{where}: a state-only model (no images) needs {C.ENVIRONMENT_STATE!r} in every dataset; "
            "this human dataset has none (real human sessions record no scene state): train an "
            "image preset on real human data"
        )
    if model.environment_state_dim:
        ft = ds.features.get(C.ENVIRONMENT_STATE)
        dim = int(np.prod(ft["shape"])) if ft else None
        if dim != model.environment_state_dim:
            raise ValueError(
                f"{where}: feature {C.ENVIRONMENT_STATE!r} has {dim or 'no'} dims, the model expects "
                f"{model.environment_state_dim} (set model.environment_state_dim, or use an image preset)"
            )


def fit_environment_state_dim(cfg: TrainConfig, robot: Sequence[str | Path]) -> TrainConfig:
    """The model's input sizes that follow the data: a model that reads the environment state is sized from
    the robot datasets (it differs per task: 7 numbers per object; datasets that disagree are left to
    :func:`check_datasets`)."""
    from traj2action.data.io import read_info

    model = cfg.model
    if model.environment_state_dim > 0:
        dims = set()
        for root in robot:
            ft = read_info(root).get("features", {}).get(C.ENVIRONMENT_STATE)
            dims.add(int(np.prod(ft["shape"])) if ft else 0)
        if len(dims) == 1 and 0 not in dims:
            model = dataclasses.replace(model, environment_state_dim=dims.pop())
    return dataclasses.replace(cfg, model=model)


def training_config(
    preset: str,
    robot: Sequence[str | Path] = (),
    variant: str | None = None,
    overrides: Sequence[str] = (),
    steps: int | None = None,
    seed: int | None = None,
) -> TrainConfig:
    """The one way a run's config is made (``traj2action train`` and the experiment pipeline): the preset,
    the variant, the ``field=value`` overrides, steps and seed, the data clock, and the environment-state
    size from the robot datasets unless an override sets it."""
    from traj2action.config import override

    from .config import TRAIN_PRESETS, with_data_clock, with_variant

    cfg = TRAIN_PRESETS[preset]
    if variant:
        cfg = with_variant(cfg, variant)
    extra = [f"steps={steps}"] if steps is not None else []
    extra += [f"seed={seed}"] if seed is not None else []
    cfg = with_data_clock(override(cfg, [*overrides, *extra])).validate()
    if not any(o.startswith("model.environment_state_dim=") for o in overrides):
        cfg = fit_environment_state_dim(cfg, [p for p in robot if (Path(p) / "meta/info.json").is_file()])
    return cfg


def loader_config(cfg: TrainConfig):
    """The data layer's LoaderConfig for this run: shapes from the model, mixing from ``cfg.data``."""
    from traj2action.data.loader import LoaderConfig

    m = cfg.model
    return LoaderConfig(
        image_size=m.vision.image_size,
        cameras=tuple(m.cameras),
        chunk_size=m.chunk,
        human_trajectory_fps=cfg.data.human_trajectory_fps,
        robot_trajectory_fps=cfg.data.robot_trajectory_fps,
        images=m.use_images,
        use_environment_state=m.environment_state_dim > 0,
        cache_mb=cfg.data.cache_mb,
    )


def make_dataloader(
    data: TrainingData,
    cfg: TrainConfig,
    start_step: int = 0,
    rank: int = 0,
    world_size: int = 1,
    pin_memory: bool = False,
) -> DataLoader:
    """The loader training reads and ``bench loader`` times: one micro-batch of ``cfg.data.mixing``'s rows
    per iteration for steps ``start_step, ..`` (forever), a pure function of (seed, step), so a resumed run
    draws exactly what an uninterrupted one draws. Workers are forked (safe after the parent decoded video,
    see ``traj2action.data.video``)."""
    sampler = StepBatchSampler(
        data.mixture(cfg),
        cfg.seed,
        start_step=start_step,
        grad_accum=cfg.grad_accum,
        rank=rank,
        world_size=world_size,
    )
    return DataLoader(
        data.dataset,
        batch_sampler=sampler,
        num_workers=cfg.num_workers,
        collate_fn=data.collate,
        persistent_workers=cfg.num_workers > 0,
        pin_memory=pin_memory,
        # Its own generator: creating the iterator must not draw from the global RNG the model uses.
        generator=torch.Generator().manual_seed(cfg.seed * 1_000_003 + start_step),
    )


def build_training_data(
    cfg: TrainConfig, robot: Sequence[str | Path], human: Sequence[str | Path] = ()
) -> TrainingData:
    """Open and check the datasets, compute the pooled stats, and build the sample mixture."""
    from traj2action.data import compute_stats
    from traj2action.data.loader import TrajectoryDataset
    from traj2action.data.stats import trajectory_offset_stats

    robot_ds = [_open(p, cfg.data.cache_mb) for p in robot]
    human_ds = [_open(p, cfg.data.cache_mb) for p in human]
    check_datasets(cfg.model, robot_ds, human_ds)
    datasets = robot_ds + human_ds
    samples = TrajectoryDataset(datasets, loader_config(cfg))
    pools = mixing_pools(cfg, samples)
    stats = compute_stats(datasets).to_dict()
    if cfg.model.trajectory_frame == "endpoint_step":  # the offsets' own stats, step by step (ModelConfig)
        stats[C.TRAJECTORY_OFFSET] = trajectory_offset_stats(samples)
    tasks = sorted({t for ds in datasets for t in ds.tasks})
    summary = {
        "datasets": [
            {
                "root": str(Path(ds.root).resolve()),
                "embodiment": ds.embodiment,
                "episodes": ds.num_episodes,
                "frames": ds.num_frames,
                "fps": ds.fps,
            }
            for ds in datasets
        ],
        "tasks": tasks,
        "robot_episodes": sum(ds.num_episodes for ds in robot_ds),
        "human_episodes": sum(ds.num_episodes for ds in human_ds),
        "samples": len(samples),
    }
    if len(pools) == 2:
        summary["rows_per_step"] = {
            "robot": cfg.batch_size,
            "human": cfg.data.human_batch_size or cfg.batch_size,
        }
    return TrainingData(samples, pools, stats, summary)


def mixing_pools(cfg: TrainConfig, samples) -> tuple[torch.Tensor, ...]:
    """The sampling pools of ``cfg.data.mixing`` over ``samples`` (a TrajectoryDataset): robot and human
    frames (``beside``, when there is human data), or one pool weighted by ``human_ratio``."""
    human = torch.as_tensor(samples.is_human)
    if cfg.data.mixing == "ratio" or not human.any():
        return (torch.as_tensor(samples.sample_weights(cfg.data.human_ratio), dtype=torch.float64),)
    return ((~human).double(), human.double())

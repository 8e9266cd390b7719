"""The training loop: HF Accelerate (one CPU, one GPU, or ``accelerate launch`` over many), AdamW with the
paper's schedule, bf16 autocast, gradient accumulation, resumable atomic checkpoints, TensorBoard logs.

Rerunning the command of a killed run resumes from its latest complete checkpoint. Everything random is
either restored (RNG states) or a pure function of the step (the batch indices), so on the CPU a resumed
run ends with exactly the weights of an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import importlib.util
import json
import math
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from traj2action.config import ConfigError, diff, from_dict, to_dict
from traj2action.errors import RunError
from traj2action.files import FileFormatError, atomic_write, read_json, read_jsonl, write_json_atomic
from traj2action.model.policy import InputError

from . import checkpoint as ck
from .augment import augment_batch
from .config import RESUMABLE_FIELDS, AugmentConfig, TrainConfig, resolve_precision
from .data import TrainingData, make_dataloader
from .optim import build_optimizer, build_scheduler
from .rng import rng_state, seed_everything, set_rng_state

RUN_INFO = "run.json"
METRICS = "metrics.jsonl"  # one JSON line per logged step: step, losses, lr, grad_norm, samples_per_s


class TrainingLoss(nn.Module):
    """Routes ``forward`` to ``policy.compute_loss`` so DDP sees a normal forward pass. With ``compile``
    the loss (forward and backward) runs through torch.compile (inductor; the first steps compile), the
    prompts tokenized and the rows split before it (``prepare_training_batch``) so that no string and no
    data-dependent shape reaches the compiled graph."""

    def __init__(
        self,
        policy: nn.Module,
        compile: bool = False,
        fixed_rows: bool = True,
        augment: AugmentConfig | None = None,
    ):
        """``fixed_rows``: every batch has the same number of rows with actions (``beside`` mixing). If not,
        a compiled loss runs every row through every block (one graph), not the per-count row split
        (``prepare_training_batch``) that would compile a graph for each count."""
        super().__init__()
        self.policy = policy
        self.augment = (
            augment or AugmentConfig()
        )  # applied here, eagerly, so the compiled graph never holds the random draws
        self.compiled = compile
        self.split_rows = fixed_rows or not compile
        self._loss = policy.compute_loss
        if compile:
            import torch._inductor.config as inductor_config

            # The flow-matching noise and times then come from torch's generator as in eager mode, so a
            # compiled run draws the same samples (and resumes as exactly) as an eager one.
            inductor_config.fallback_random = True
            self._loss = torch.compile(policy.compute_loss, dynamic=False)

    def forward(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        if self.compiled:
            self.policy.cache_stats(self.policy.embed_tokens.weight.device)
            for key, value in batch.items():  # the checks the compiled graph leaves out
                if torch.is_tensor(value) and value.is_floating_point() and not torch.isfinite(value).all():
                    raise InputError(f"training batch {key!r} contains NaN or inf")
        if self.augment.enabled:
            batch = augment_batch(batch, self.augment)
        return self._loss(self.policy.prepare_training_batch(batch, split_rows=self.split_rows))


def _to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def check_resume_config(run_dir: Path, cfg: TrainConfig, data_summary: Mapping[str, Any]) -> None:
    """Refuse to resume a run with a different training setup or different data (naming what differs)."""
    saved_path = Path(run_dir) / ck.TRAIN_CONFIG
    if not saved_path.exists():
        if Path(run_dir).is_dir() and any(Path(run_dir).iterdir()):
            raise ConfigError(
                f"{run_dir} exists and is not a training run (no {ck.TRAIN_CONFIG}); choose another --out"
            )
        return
    try:
        saved = from_dict(TrainConfig, _saved_config(Path(run_dir)))
    except ConfigError as e:  # a field this version no longer has (e.g. data.robot_fps)
        raise ConfigError(
            f"{saved_path}: {e}; the run was made by another traj2action version, use a new --out"
        ) from e
    changed = [d for d in diff(saved, cfg) if d.split(":")[0] not in RESUMABLE_FIELDS]
    if changed:
        raise ConfigError(
            f"{run_dir} holds a run with a different config; use a new --out or the same settings. "
            f"Differences (saved != now): {'; '.join(changed)}"
        )
    info_path = Path(run_dir) / RUN_INFO
    if info_path.exists():
        before = _read_run_info(Path(run_dir)).get("data", {}).get("datasets")
        now = data_summary.get("datasets")
        if before is not None and before != now:
            raise ConfigError(f"{run_dir} was trained on other datasets: {before} != {now}")


def _saved_config(run_dir: Path) -> dict[str, Any]:
    """The run's saved TrainConfig; a damaged ``train_config.json`` (a kill or a full disk while writing it,
    before writes were atomic) falls back to the copy inside the latest checkpoint."""
    try:
        return read_json(run_dir / ck.TRAIN_CONFIG, "training config")
    except FileFormatError as e:
        latest = ck.latest_checkpoint(run_dir)
        if latest is None:
            raise
        print(f"[train] {e}; using the copy in {latest}", file=sys.stderr)
        return ck.load_train_config(latest)


def _truncate_metrics(run_dir: Path, step: int) -> None:
    """Drop metric lines logged after the checkpoint a run resumes from (those steps are replayed), and a
    torn last line."""
    path = Path(run_dir) / METRICS
    if not path.exists():
        return
    keep = [r for r in read_jsonl(path) if r.get("step", 0) <= step]
    with atomic_write(path) as tmp:
        tmp.write_text("".join(json.dumps(r) + "\n" for r in keep))


def read_metrics(run_dir: Path) -> list[dict[str, float]]:
    return read_jsonl(Path(run_dir) / METRICS)


def _write_run_info(run_dir: Path, info: dict[str, Any]) -> None:
    write_json_atomic(Path(run_dir) / RUN_INFO, info)


def _read_run_info(run_dir: Path) -> dict[str, Any]:
    """``run.json``, or {} if there is none; a damaged one is reported and started afresh (the checkpoints
    and metrics hold the run's state; run.json only describes it)."""
    path = Path(run_dir) / RUN_INFO
    if not path.exists():
        return {}
    try:
        return read_json(path, "run record")
    except FileFormatError as e:
        print(f"[train] {e}; starting a new run record", file=sys.stderr)
        return {"damaged_run_record_replaced": time.strftime("%Y-%m-%dT%H:%M:%S")}


@dataclasses.dataclass
class TrainResult:
    run_dir: Path
    checkpoint: Path
    step: int
    resumed_from: int
    wall_s: float
    last_losses: dict[str, float]


def _optimizer_step(model, batches, accelerator, optimizer, scheduler, cfg: TrainConfig):
    """One optimiser step over ``cfg.grad_accum`` micro-batches. Returns the step's mean of every loss
    ``compute_loss`` returns, the learning rate it used, and the gradient norm before clipping (None when
    clipping is off)."""
    sums: dict[str, float] = {}
    for micro in range(cfg.grad_accum):
        batch = _to_device(next(batches), accelerator.device)
        sync = micro == cfg.grad_accum - 1
        with (
            accelerator.no_sync(model) if not sync else contextlib.nullcontext(),
            accelerator.autocast(),
        ):
            losses = model(batch)
        accelerator.backward(losses["loss"] / cfg.grad_accum)
        for k, v in losses.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach()) / cfg.grad_accum
    grad_norm = None
    if cfg.optim.grad_clip_norm > 0:
        grad_norm = float(accelerator.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip_norm))
    lr = scheduler.get_last_lr()[0]
    optimizer.step()
    scheduler.step()
    optimizer.zero_grad(set_to_none=True)
    return sums, lr, grad_norm


def _accelerator(cfg: TrainConfig, run_dir: Path):
    """Accelerate for the run: mixed precision and trackers (TensorBoard, optionally W&B)."""
    from accelerate import Accelerator

    if "wandb" in cfg.log_with and importlib.util.find_spec("wandb") is None:
        raise ConfigError("log_with=wandb needs the wandb package: pip install 'traj2action[wandb]'")
    kwargs: dict[str, Any] = {}
    if cfg.log_with:
        kwargs.update(log_with=list(cfg.log_with), project_dir=str(run_dir / "logs"))
    device = "cuda" if torch.cuda.is_available() else "cpu"  # accelerate's choice (no MPS here)
    return Accelerator(mixed_precision=resolve_precision(cfg.mixed_precision, device), **kwargs)


def _restore(cfg: TrainConfig, run_dir: Path, data: TrainingData):
    """(policy, training state or None, start step, latest checkpoint or None): the run's latest complete
    checkpoint, checksums verified, or a fresh policy."""
    from traj2action.model.policy import build_policy
    from traj2action.model.pretrained import load_pretrained

    latest = ck.latest_checkpoint(run_dir)
    if latest is None:
        policy = build_policy(cfg.model, data.stats)
        if cfg.init_vision:
            from traj2action.train.vision import init_vision

            init_vision(policy, cfg.init_vision)
        return policy, None, 0, None
    ck.verify_checkpoint(latest, checksums=True)  # same-size corruption is refused, not resumed from
    state = ck.load_training_state(latest)
    return load_pretrained(latest / ck.PRETRAINED), state, int(state["step"]), latest


def _begin_segment(run_dir: Path, info: dict[str, Any], cfg, data, command, start, accelerator) -> None:
    """run.json for the segment that starts now: what runs, on what, from which step."""
    _truncate_metrics(run_dir, start)
    info.setdefault("command", command)
    info.setdefault("started", time.strftime("%Y-%m-%dT%H:%M:%S"))
    info.update(
        seed=cfg.seed,
        data=dict(data.summary),
        status="running",
        processes=accelerator.num_processes,
        device=str(accelerator.device),
        mixed_precision=accelerator.mixed_precision,  # resolved: "auto" is bf16 or no on this device
    )
    info.pop("error", None)  # a resumed segment: the last one's failure is in its log, not here
    info.setdefault("segments", []).append({"from_step": start, "to_step": None, "wall_s": None})
    _write_run_info(run_dir, info)


def _save(run_dir: Path, step: int, rows: int, cfg, data, accelerator, model, optimizer, scheduler) -> Path:
    """Checkpoint ``step`` atomically (every process's RNG state; weights checked finite first)."""
    from traj2action.model.pretrained import save_pretrained

    training_state = {
        "step": step,
        "samples_seen": step * rows,
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "rng": [rng_state()],
    }
    gathered = accelerator.gather_for_metrics([training_state["rng"][0]], use_gather_object=True)
    training_state["rng"] = list(gathered)
    path = run_dir / ck.CHECKPOINTS / ck.step_dir_name(step)
    if accelerator.is_main_process:
        unwrapped = accelerator.unwrap_model(model).policy
        bad = [n for n, p in unwrapped.named_parameters() if not torch.isfinite(p).all()]
        if bad:  # never a checkpoint, nor a "finished" run, with NaN weights
            raise FloatingPointError(
                f"{len(bad)} parameters are not finite at step {step} (first: {bad[0]}); not saved. "
                f"Last good checkpoint: {ck.latest_checkpoint(run_dir)}"
            )
        path = ck.save_checkpoint(
            run_dir,
            step,
            lambda d: save_pretrained(unwrapped, d),
            training_state,
            to_dict(cfg),
            extra_json={ck.DATA_SUMMARY: dict(data.summary)},
        )
        ck.prune(run_dir, cfg.keep_checkpoints)
    accelerator.wait_for_everyone()
    return path


def train(
    cfg: TrainConfig,
    run_dir: str | Path,
    data: TrainingData,
    command: str | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train (or resume) the run in ``run_dir`` on ``data`` up to ``cfg.steps`` optimiser steps: set up,
    restore, then the loop of optimiser steps with logging and checkpoints, and the run record."""
    cfg.validate()
    run_dir = Path(run_dir)
    check_resume_config(run_dir, cfg, data.summary)
    accelerator = _accelerator(cfg, run_dir)
    main = accelerator.is_main_process
    world = accelerator.num_processes
    rows = data.mixture(cfg).batch_size  # rows per step: batch_size, plus the human rows beside it
    if rows % (cfg.grad_accum * world):
        raise ConfigError(
            f"a step's {rows} rows must be divisible by grad_accum={cfg.grad_accum} x processes={world}"
        )
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        ck.remove_stale(run_dir)
        write_json_atomic(run_dir / ck.TRAIN_CONFIG, to_dict(cfg))
    accelerator.wait_for_everyone()

    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    seed_everything(cfg.seed + accelerator.process_index)
    policy, state, start, latest = _restore(cfg, run_dir, data)
    info = _read_run_info(run_dir) if main else {}
    if start >= cfg.steps and latest is not None:
        if main:
            print(
                f"[train] {run_dir}: already at step {start} >= steps={cfg.steps}; nothing to do",
                file=sys.stderr,
            )
        return TrainResult(run_dir, latest, start, start, 0.0, info.get("last_losses", {}))

    optimizer = build_optimizer(list(policy.parameters()), cfg.optim)
    scheduler = build_scheduler(optimizer, cfg.optim, cfg.schedule)
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        set_rng_state(state["rng"][min(accelerator.process_index, len(state["rng"]) - 1)])
    model, optimizer = accelerator.prepare(
        TrainingLoss(
            policy, compile=cfg.compile, fixed_rows=cfg.data.mixing == "beside", augment=cfg.augment
        ),
        optimizer,
    )
    loader = make_dataloader(
        data,
        cfg,
        start_step=start,
        rank=accelerator.process_index,
        world_size=world,
        pin_memory=accelerator.device.type == "cuda",
    )
    if cfg.log_with:
        accelerator.init_trackers("train")
    if main:
        _begin_segment(run_dir, info, cfg, data, command, start, accelerator)

    def save(step: int) -> Path:
        return _save(run_dir, step, rows, cfg, data, accelerator, model, optimizer, scheduler)

    t_start = time.monotonic()
    bar = tqdm(
        total=cfg.steps,
        initial=start,
        desc=f"train {run_dir.name}",
        unit="step",
        disable=not (progress and main),
        dynamic_ncols=True,
    )
    it = iter(loader)
    last: dict[str, float] = {}
    window_t, window_samples = time.monotonic(), 0
    ckpt_path = latest
    model.train()
    try:
        for step in range(start, cfg.steps):
            sums, lr, grad_norm = _optimizer_step(model, it, accelerator, optimizer, scheduler, cfg)
            if not math.isfinite(sums["loss"]):
                raise FloatingPointError(
                    f"loss is {sums['loss']} at step {step + 1}; last good checkpoint: {ckpt_path}"
                )
            window_samples += rows
            done = step + 1
            last = {**sums, "lr": lr, **({"grad_norm": grad_norm} if grad_norm is not None else {})}
            if done % cfg.log_every == 0 or done == cfg.steps:
                now = time.monotonic()
                last["samples_per_s"] = window_samples / max(now - window_t, 1e-9)
                window_t, window_samples = now, 0
                if cfg.log_with:
                    accelerator.log({f"train/{k}": v for k, v in last.items()}, step=done)
                if main:
                    with open(run_dir / METRICS, "a") as f:
                        f.write(json.dumps({"step": done, **last}) + "\n")
                bar.set_postfix(
                    loss=f"{sums['loss']:.4f}",
                    lr=f"{lr:.2e}",
                    samples_s=f"{last['samples_per_s']:.1f}",
                    refresh=False,
                )
            bar.update(1)
            if done % cfg.save_every == 0 or done == cfg.steps:
                ckpt_path = save(done)
                if (
                    main
                ):  # a killed segment keeps its time up to its last checkpoint (the resume starts there)
                    info["segments"][-1].update(to_step=done, wall_s=time.monotonic() - t_start)
                    _write_run_info(run_dir, info)
    except BaseException as err:  # run.json tells the truth: not "running" once nothing runs
        if main:
            failed = "interrupted" if isinstance(err, KeyboardInterrupt) else "failed"
            info.update(status=failed, error=f"{type(err).__name__}: {err}")
            with contextlib.suppress(OSError):  # on a full disk even this may not fit
                _write_run_info(run_dir, info)
        if isinstance(err, OSError) and err.errno == errno.ENOSPC:
            raise RunError(
                f"no space left on the device while writing {err.filename or run_dir}; the run stopped at "
                f"its last checkpoint ({ck.latest_checkpoint(run_dir)}) and resumes from it once there is room"
            ) from err
        raise
    bar.close()
    wall = time.monotonic() - t_start
    if cfg.log_with:
        accelerator.end_training()
    if main:
        info["segments"][-1].update(to_step=cfg.steps, wall_s=wall)
        info.update(
            status="finished",
            step=cfg.steps,
            wall_s=sum(s["wall_s"] or 0.0 for s in info["segments"]),
            last_losses=last,
            checkpoint=str(ckpt_path),
            finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
        )
        _write_run_info(run_dir, info)
    return TrainResult(run_dir, ckpt_path, cfg.steps, start, wall, last)

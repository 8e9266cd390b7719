"""Self-contained checkpoints: ``model.safetensors`` + ``config.json`` + ``stats.json`` + ``tokenizer/``.

``load_pretrained(dir, expected=cfg)`` refuses a checkpoint whose config differs from ``expected`` and names
the fields; a weight file that does not fit the config (another variant, another preset) fails naming the
missing, unexpected or mis-shaped tensors.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from traj2action.config import ConfigError, diff, from_dict, to_dict
from traj2action.files import atomic_write, read_json, read_json_object
from traj2action.model.config import ModelConfig
from traj2action.model.policy import InputError, Traj2ActionPolicy
from traj2action.model.tokenizer import TOKENIZER_DIR

FORMAT = "traj2action-policy"
FORMAT_VERSION = 1
WEIGHTS, CONFIG, STATS = "model.safetensors", "config.json", "stats.json"


class CheckpointError(ValueError):
    """A checkpoint directory is incomplete, corrupt, or does not match what the caller expects."""


def _write_atomic(path: Path, write) -> None:
    with atomic_write(path) as tmp:
        write(tmp)


def save_pretrained(policy: Traj2ActionPolicy, directory: str | Path) -> Path:
    """Write the checkpoint; each file is written to a temporary name first, so a crash loses nothing."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in policy.state_dict().items()}
    _write_atomic(out / WEIGHTS, lambda p: save_file(tensors, str(p), metadata={"format": FORMAT}))
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "model": to_dict(policy.cfg)}
    _write_atomic(out / CONFIG, lambda p: p.write_text(json.dumps(meta, indent=2) + "\n"))
    _write_atomic(out / STATS, lambda p: p.write_text(json.dumps(policy.stats, indent=2) + "\n"))
    policy.tokenizer.save(out / TOKENIZER_DIR)
    return out


def read_versioned(path: Path, fmt: str, version: int, key: str, what: str, label: str) -> dict:
    """The JSON object of ``path``: a ``fmt`` file of at most ``version`` that holds ``key``; anything else
    is a CheckpointError naming the file (``what`` it should be, ``label`` for a malformed one)."""
    if not path.is_file():
        raise CheckpointError(f"{path} not found: not a {what}")
    meta = read_json_object(path, label, CheckpointError)
    if meta.get("format") != fmt or key not in meta:
        raise CheckpointError(f"{path} is not a {fmt} config")
    if meta.get("format_version", 0) > version:
        raise CheckpointError(f"{path}: format_version {meta['format_version']} is newer than {version}")
    return meta


def read_config(directory: str | Path) -> ModelConfig:
    path = Path(directory) / CONFIG
    meta = read_versioned(
        path, FORMAT, FORMAT_VERSION, "model", "traj2action checkpoint", "checkpoint config"
    )
    try:
        return from_dict(ModelConfig, meta["model"]).validate()
    except ConfigError as e:
        raise CheckpointError(f"{path}: {e}") from e


def load_pretrained(
    directory: str | Path, expected: ModelConfig | None = None, map_location: str = "cpu"
) -> Traj2ActionPolicy:
    """Rebuild the policy from a checkpoint. ``expected``: fail unless the saved config equals it."""
    root = Path(directory)
    cfg = read_config(root)
    if cfg.tokenizer == "paligemma":
        cfg = dataclasses.replace(cfg, tokenizer_path=str(root / TOKENIZER_DIR))
    if expected is not None:
        mismatch = [d for d in diff(expected, cfg) if not d.startswith("tokenizer_path")]
        if mismatch:
            raise CheckpointError(
                f"{root}: checkpoint config differs from the expected one: {'; '.join(mismatch)}"
            )
    stats_path = root / STATS
    if not stats_path.is_file():
        raise CheckpointError(f"{stats_path} not found: a checkpoint carries its normalisation stats")
    stats = read_json(stats_path, "normalisation stats", CheckpointError)
    weights = root / WEIGHTS
    if not weights.is_file():
        raise CheckpointError(f"{weights} not found")
    try:
        state = load_file(str(weights), device=map_location)
    except Exception as e:  # safetensors raises its own error types for truncated/corrupt files
        raise CheckpointError(f"{weights} cannot be read ({e})") from e
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:  # a model that can only answer NaN; never served or evaluated
        raise CheckpointError(f"{weights}: {len(bad)} tensors hold NaN or inf (first: {bad[0]})")
    try:
        policy = Traj2ActionPolicy(cfg, stats)
    except InputError as e:  # stats of the wrong shape, non-finite, or not a mapping
        raise CheckpointError(f"{stats_path}: {e}") from None
    load_state_strict(policy, state, source=str(weights))
    return policy.to(map_location)


def load_state_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Copy ``state`` into ``module``; any missing, unexpected or mis-shaped key fails, all listed."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in sorted(set(own) & set(state))
        if state[k].shape != own[k].shape
    ]
    problems = []
    for name, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", shapes)):
        if items:
            shown = ", ".join(items[:8]) + (f", ... ({len(items)} in all)" if len(items) > 8 else "")
            problems.append(f"{name} keys: {shown}")
    if problems:
        raise CheckpointError(f"{source} does not fit the model: " + "; ".join(problems))
    module.load_state_dict(state, strict=True)

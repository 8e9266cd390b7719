"""A checkpoint as a ``policy_fn(raw_obs) -> {"action": (H, 7), "trajectory": (H, 3)}`` for the server.

The raw observation goes through the same ``prepare_observation`` as training samples, so what a robot
sends is what the model was trained on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np

from traj2action import constants as C
from traj2action.config import frozen

from .protocol import ObservationSpec


@frozen
class InferenceConfig:
    device: str = "cpu"
    num_steps: int | None = None  # Euler steps; None: the checkpoint's
    autocast: Literal["none", "bf16"] = "none"  # bf16 is the fast path on CPUs with bf16 matrix units
    seed: int | None = None  # fixed noise per request, for reproducible serving


def observation_spec(model_cfg: Any) -> ObservationSpec:
    """What a request to this model must carry."""
    return ObservationSpec(
        cameras=tuple(model_cfg.cameras) if model_cfg.use_images else (),
        state_dim=model_cfg.state_dim,
        trajectory_dim=model_cfg.trajectory_dim,
        environment_state_dim=model_cfg.environment_state_dim or None,
    )


def metadata(model_cfg: Any, source: str) -> dict[str, Any]:
    """Sent to every client on connect: enough to build well-formed requests and read the replies."""
    spec = observation_spec(model_cfg)
    return {
        "server": "traj2action",
        "checkpoint": source,
        "variant": model_cfg.variant,
        "action_horizon": model_cfg.chunk,
        "action_dim": model_cfg.action_dim,
        "trajectory_dim": model_cfg.trajectory_dim,
        "state_dim": model_cfg.state_dim,
        "cameras": list(spec.cameras),
        "image_size": model_cfg.vision.image_size,
        "environment_state_dim": spec.environment_state_dim,
        "num_steps": model_cfg.num_steps,
        "keys": {
            "observation": [f"{C.IMAGE_PREFIX}{c}" for c in spec.cameras]
            + [C.STATE, C.TRAJECTORY_STATE, C.TASK]
            + ([C.ENVIRONMENT_STATE] if spec.environment_state_dim else []),
            "reply": [C.ACTION]
            + ([C.TRAJECTORY] if model_cfg.variant in ("traj2action", "shared_expert") else []),
        },
    }


def make_policy_fn(policy: Any, cfg: InferenceConfig | None = None):
    """Wrap a loaded policy (``traj2action.model`` API) as a single-observation ``policy_fn``."""
    import torch

    from traj2action.data.transforms import prepare_observation

    cfg = cfg or InferenceConfig()
    mcfg = policy.cfg
    dtype = torch.bfloat16 if cfg.autocast == "bf16" else None
    policy.eval()

    def noise() -> dict[str, torch.Tensor] | None:
        if cfg.seed is None:
            return None
        g = torch.Generator().manual_seed(cfg.seed)
        shapes = {C.ACTION: mcfg.max_action_dim, C.TRAJECTORY: mcfg.max_trajectory_dim}
        return {k: torch.randn(1, mcfg.chunk, d, generator=g).to(cfg.device) for k, d in shapes.items()}

    def policy_fn(raw: dict[str, Any]) -> dict[str, np.ndarray]:
        sample = prepare_observation(raw, mcfg.vision.image_size, mcfg.cameras)
        batch: dict[str, Any] = {
            k: torch.as_tensor(np.asarray(v))[None].to(cfg.device)
            for k, v in sample.items()
            if not isinstance(v, str)
        }
        batch[C.TASK] = [str(sample.get(C.TASK, ""))]
        with torch.inference_mode():
            out = policy.sample(batch, noise=noise(), num_steps=cfg.num_steps, autocast_dtype=dtype)
        return {k: v[0].float().cpu().numpy() for k, v in out.items()}

    return policy_fn


def load_policy_fn(checkpoint: str | Path, cfg: InferenceConfig | None = None):
    """(policy_fn, metadata, spec) for a checkpoint directory written by ``save_pretrained``."""
    from traj2action.model.checkpoint import load_pretrained

    cfg = cfg or InferenceConfig()
    policy = load_pretrained(checkpoint, map_location=cfg.device)
    return make_policy_fn(policy, cfg), metadata(policy.cfg, str(checkpoint)), observation_spec(policy.cfg)

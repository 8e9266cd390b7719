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
        "control_hz": model_cfg.control_hz,  # the rate the chunk's actions execute at (training rate)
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
            "reply": [C.ACTION] + ([C.TRAJECTORY] if model_cfg.has_trajectory_expert else []),
        },
    }


class ModelPolicy:
    """A loaded policy (``traj2action.model`` API) as ``policy_fn(raw_obs)``, plus ``batch(raw_obs_list)``
    so the server can answer concurrent requests with one forward pass."""

    def __init__(self, policy: Any, cfg: InferenceConfig | None = None):
        import torch

        self.policy, self.cfg = policy, cfg or InferenceConfig()
        self.mcfg = policy.cfg
        self.cameras = tuple(self.mcfg.cameras) if self.mcfg.use_images else ()
        self.dtype = torch.bfloat16 if self.cfg.autocast == "bf16" else None
        vectors = [C.STATE, C.TRAJECTORY_STATE] + (
            [C.ENVIRONMENT_STATE] if self.mcfg.environment_state_dim else []
        )
        self.keys = [
            *(f"{C.IMAGE_PREFIX}{c}" for c in self.cameras),
            *(f"{C.IMAGE_MASK_PREFIX}{c}" for c in self.cameras),
            *vectors,
        ]
        policy.eval()

    def _noise(self, b: int):
        import torch

        if self.cfg.seed is None:
            return None
        g = torch.Generator().manual_seed(self.cfg.seed)
        m = self.mcfg
        shapes = {C.ACTION: m.max_action_dim, C.TRAJECTORY: m.max_trajectory_dim}
        return {
            k: torch.randn(1, m.chunk, d, generator=g).expand(b, -1, -1).to(self.cfg.device)
            for k, d in shapes.items()
        }

    def batch(self, raws: list[dict[str, Any]]) -> list[dict[str, np.ndarray]]:
        """B raw observations -> B replies, in one ``policy.sample`` call (same noise for every row).
        Real-time-chunking requests (``rtc.*`` keys, each with its own prefix) are answered one by one."""
        import torch

        from traj2action.data.transforms import prepare_observation

        if len(raws) > 1 and any(C.RTC_ACTION_PREFIX in r for r in raws):
            return [self.batch([r])[0] for r in raws]
        samples = [prepare_observation(r, self.mcfg.vision.image_size, self.cameras) for r in raws]
        batch: dict[str, Any] = {
            k: torch.as_tensor(np.stack([np.asarray(s[k]) for s in samples])).to(self.cfg.device)
            for k in self.keys
        }
        batch[C.TASK] = [str(s.get(C.TASK, "")) for s in samples]
        prefix = chunk_prefix(raws[0]) if len(raws) == 1 else None
        # Guidance differentiates through the model: no_grad, not inference_mode, lets it re-enable autograd.
        with torch.no_grad() if prefix is not None else torch.inference_mode():
            out = self.policy.sample(
                batch,
                noise=self._noise(len(raws)),
                num_steps=self.cfg.num_steps,
                autocast_dtype=self.dtype,
                prefix=prefix,
            )
        arrays = {k: v.float().cpu().numpy() for k, v in out.items()}
        return [{k: v[i] for k, v in arrays.items()} for i in range(len(raws))]

    def __call__(self, raw: dict[str, Any]) -> dict[str, np.ndarray]:
        return self.batch([raw])[0]


def chunk_prefix(raw: dict[str, Any]):
    """The real-time-chunking guidance a request carries (``rtc.*`` keys), or None."""
    import torch

    from traj2action.model.rtc import ChunkPrefix

    if C.RTC_ACTION_PREFIX not in raw:
        return None
    try:
        action = np.asarray(raw[C.RTC_ACTION_PREFIX], np.float32)
        traj = raw.get(C.RTC_TRAJECTORY_PREFIX)
        traj = None if traj is None else np.asarray(traj, np.float32)
        delay = int(raw.get(C.RTC_DELAY, 0))
    except (TypeError, ValueError) as e:
        raise ValueError(f"bad real-time-chunking keys: {e}") from None
    if action.ndim != 2 or not 0 <= delay <= len(action) or not np.all(np.isfinite(action)):
        raise ValueError(f"{C.RTC_ACTION_PREFIX} must be finite (L, 7) with 0 <= {C.RTC_DELAY} <= L")
    return ChunkPrefix(
        action=torch.from_numpy(action)[None],
        trajectory=None if traj is None else torch.from_numpy(traj)[None],
        delay=delay,
    )


def load_policy_fn(checkpoint: str | Path, cfg: InferenceConfig | None = None):
    """(policy_fn, metadata, spec) for a checkpoint directory written by ``save_pretrained``."""
    from traj2action.model.pretrained import load_pretrained

    cfg = cfg or InferenceConfig()
    policy = load_pretrained(checkpoint, map_location=cfg.device)
    return ModelPolicy(policy, cfg), metadata(policy.cfg, str(checkpoint)), observation_spec(policy.cfg)

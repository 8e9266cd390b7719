"""The Traj2Action policy: Gemma/SigLIP layers, the mixture-of-transformers backbone, presets, tokenizers,
pi0 weight loading and self-contained checkpoints (docs/model.md)."""

from traj2action.model.config import MODEL_PRESETS, VARIANTS, GemmaConfig, ModelConfig, VisionConfig
from traj2action.model.pi0_weights import load_pi0_weights
from traj2action.model.policy import InputError, Traj2ActionPolicy, build_policy, required_stats
from traj2action.model.pretrained import CheckpointError, load_pretrained, save_pretrained
from traj2action.model.synthetic import synthetic_batch, unit_stats

__all__ = [
    "MODEL_PRESETS",
    "VARIANTS",
    "CheckpointError",
    "GemmaConfig",
    "InputError",
    "ModelConfig",
    "Traj2ActionPolicy",
    "VisionConfig",
    "build_policy",
    "load_pi0_weights",
    "load_pretrained",
    "required_stats",
    "save_pretrained",
    "synthetic_batch",
    "unit_stats",
]

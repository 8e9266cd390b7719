"""Load the published pi0 base weights (LeRobot/openpi PyTorch safetensors layout) into a policy.

The file's names are those of LeRobot's ``PI0Pytorch`` (``paligemma_with_expert.paligemma.model...``,
``paligemma_with_expert.gemma_expert.model...``, ``state_proj``, ``action_in_proj``, ...), with or without
a leading ``model.``. The action expert and its projections are copied into the trajectory expert, as the
paper initialises it. Unused vocabulary heads are skipped; anything else that does not fit fails, listed.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from safetensors import safe_open

from traj2action.model.policy import Traj2ActionPolicy
from traj2action.model.pretrained import CheckpointError

PALIGEMMA = "paligemma_with_expert.paligemma."
EXPERT = "paligemma_with_expert.gemma_expert."
# Unused by flow matching; the PaliGemma head is tied to the token embedding.
IGNORED = (PALIGEMMA + "lm_head.weight", EXPERT + "lm_head.weight")
EMBED = PALIGEMMA + "model.language_model.embed_tokens.weight"

_VISION = [
    (r"patch_embedding\.", "embeddings.patch_embedding."),
    (r"position_embedding\.", "embeddings.position_embedding."),
    (r"layers\.(\d+)\.(q_proj|k_proj|v_proj|out_proj)\.", r"encoder.layers.\1.self_attn.\2."),
    (r"layers\.(\d+)\.(fc1|fc2)\.", r"encoder.layers.\1.mlp.\2."),
    (r"layers\.(\d+)\.(layer_norm1|layer_norm2)\.", r"encoder.layers.\1.\2."),
    (r"post_layernorm\.", "post_layernorm."),
]
_GEMMA = [
    (r"layers\.(\d+)\.o_proj\.", r"layers.\1.self_attn.o_proj."),
    (r"layers\.(\d+)\.(input_layernorm|post_attention_layernorm|mlp\.down_proj)\.", r"layers.\1.\2."),
    (r"norm\.", "norm."),
]
# Our fused matrices are the published ones stacked by rows.
_FUSED = {
    "qkv_proj": ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj"),
    "mlp.gate_up_proj": ("mlp.gate_proj", "mlp.up_proj"),
}
_HEAD = {"state_proj": "state_proj", "in_proj": "action_in_proj", "out_proj": "action_out_proj"}
_HEAD |= {"time_mlp_in": "action_time_mlp_in", "time_mlp_out": "action_time_mlp_out"}


def _sub(rules: list[tuple[str, str]], rest: str, key: str) -> str:
    for pattern, repl in rules:
        m = re.match(pattern, rest)
        if m:
            return m.expand(repl) + rest[m.end() :]
    raise KeyError(f"no pi0 name for parameter {key!r}")


def _gemma(root: str, rest: str, key: str) -> list[str]:
    m = re.match(r"layers\.(\d+)\.(qkv_proj|mlp\.gate_up_proj)\.(.+)$", rest)
    if m:
        return [f"{root}layers.{m[1]}.{part}.{m[3]}" for part in _FUSED[m[2]]]
    return [root + _sub(_GEMMA, rest, key)]


def pi0_names(key: str) -> list[str] | None:
    """Our parameter name -> the pi0 tensors it is made of, stacked by rows (None: not a pi0 parameter)."""
    if key.startswith("vision."):
        return [PALIGEMMA + "model.vision_tower.vision_model." + _sub(_VISION, key[len("vision.") :], key)]
    if key.startswith("projector."):
        return [PALIGEMMA + "model.multi_modal_projector.linear." + key[len("projector.") :]]
    if key == "embed_tokens.weight":
        return [EMBED]
    if key.startswith("vlm."):
        return _gemma(PALIGEMMA + "model.language_model.", key[len("vlm.") :], key)
    if key.startswith("action_expert."):
        return _gemma(EXPERT + "model.", key[len("action_expert.") :], key)
    if key.startswith("action_head."):
        module, _, param = key[len("action_head.") :].partition(".")
        return [f"{_HEAD[module]}.{param}"]
    return None


def _trajectory_source(key: str) -> str | None:
    """Trajectory-side parameters start as copies of their action-side counterparts."""
    if key.startswith("trajectory_expert."):
        return "action_expert." + key[len("trajectory_expert.") :]
    if key.startswith("trajectory_head."):
        return "action_head." + key[len("trajectory_head.") :]
    return None


def _resolve_file(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / "model.safetensors"
    if not p.is_file():
        raise CheckpointError(f"pi0 weights: {p} not found")
    return p


def load_pi0_weights(policy: Traj2ActionPolicy, path: str | Path) -> dict[str, list[str]]:
    """Fill ``policy`` from a pi0 safetensors file (or its directory); returns what was copied or left new.

    Fails, naming every offending key, if the file lacks a tensor the policy needs, holds one it cannot
    place, or a shape differs (e.g. a preset other than ``pi0``).
    """
    file = _resolve_file(path)
    own = policy.state_dict()
    try:
        handle = safe_open(str(file), framework="pt")
    except Exception as e:  # safetensors raises its own error types for corrupt headers
        raise CheckpointError(f"pi0 weights: {file} cannot be read ({e})") from e
    with handle as f:
        names = set(f.keys())
        prefix = "model." if names and all(n.startswith("model.") for n in names) else ""
        file_keys = {n[len(prefix) :]: n for n in names}
        if EMBED not in file_keys and IGNORED[0] in file_keys:
            file_keys[EMBED] = file_keys.pop(IGNORED[0])
        for old in [k for k in file_keys if k.startswith("time_mlp_")]:  # older pi0 exports
            file_keys.setdefault("action_" + old, file_keys.pop(old))
        wanted = {k: pi0_names(k) for k in own}
        used = {n for names in wanted.values() if names for n in names}
        missing = sorted(n for n in used if n not in file_keys)
        unexpected = sorted(k for k in file_keys if k not in used and k not in IGNORED)
        problems = [
            f"{label}: {', '.join(items[:8])}" + (f" ... ({len(items)} in all)" if len(items) > 8 else "")
            for label, items in (("missing", missing), ("unexpected", unexpected))
            if items
        ]
        if problems:
            raise CheckpointError(
                f"pi0 weights {file} do not fit {policy.cfg.variant}: " + "; ".join(problems)
            )
        placed = {k: names for k, names in wanted.items() if names is not None}
        shapes = []
        for k, names in placed.items():
            parts = [tuple(f.get_slice(file_keys[n]).get_shape()) for n in names]
            rows = sum(p[0] for p in parts) if all(len(p) and p[1:] == parts[0][1:] for p in parts) else -1
            if rows == -1 or (rows, *parts[0][1:]) != tuple(own[k].shape):
                shapes.append(f"{' + '.join(names)}: file {parts} vs model {tuple(own[k].shape)}")
        if shapes:
            raise CheckpointError(
                f"pi0 weights {file} have the wrong shapes for this preset (is it pi0?): "
                + "; ".join(shapes[:8])
                + (f" ... ({len(shapes)} in all)" if len(shapes) > 8 else "")
            )
        with torch.no_grad():
            for k, names in placed.items():
                own[k].copy_(torch.cat([f.get_tensor(file_keys[n]) for n in names], dim=0))
    report: dict[str, list[str]] = {
        "loaded": sorted(k for k, v in wanted.items() if v),
        "copied": [],
        "new": [],
    }
    with torch.no_grad():
        for k in own:
            if wanted[k] is not None:
                continue
            src = _trajectory_source(k)
            if src is not None and src in own:
                # Heads whose padded dims differ share their leading block (xyz leads state and action).
                block = tuple(slice(0, min(a, b)) for a, b in zip(own[src].shape, own[k].shape, strict=True))
                own[k][block].copy_(own[src][block])
                report["copied"].append(k)
            else:
                report["new"].append(k)
    return report

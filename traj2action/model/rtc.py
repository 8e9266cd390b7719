"""Real-time chunking (Black, Galliker and Levine, "Real-Time Execution of Action Chunking Flow Policies",
2025): sample the next chunk while the current one runs, guided to agree with the actions that will still
execute during inference, so the seam between chunks is smooth.

The guidance is the paper's: at each Euler step the clean chunk the model predicts, ``x0 = x_t - t v``
(our flow time runs from t = 1, noise, to 0, data), is pulled towards the previous chunk ``Y`` through a
vector-Jacobian product, ``v <- v - w(t) J^T (W * (Y - x0))`` with ``J = d x0 / d x_t``. ``W`` weights
the new chunk's steps: 1 for the ``delay`` steps already committed (they execute before the new chunk
arrives), an exponentially decaying weight over the rest of the overlap with the previous chunk, 0 after
it. ``w(t) = min(max_guidance, (1 - tau) / (tau r^2))`` with ``tau = 1 - t`` and
``r^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2)``. Unlike the paper, both chunks are guided: the trajectory
chunk towards the previous plan with the same weights.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import Tensor

MAX_GUIDANCE = 5.0  # the paper's beta


@dataclasses.dataclass(frozen=True)
class ChunkPrefix:
    """What the next chunk is held to, in physical units: the previous chunk's actions (B, L, 7) and plan
    (B, L, 3) (optional) at the new chunk's first ``L`` steps, of which the first ``delay`` are committed
    (they execute while the new chunk is computed). ``L = 0`` guides nothing."""

    action: Tensor  # (B, L, action_dim)
    trajectory: Tensor | None = None  # (B, L, trajectory_dim)
    delay: int = 0
    max_guidance: float = MAX_GUIDANCE


def prefix_weights(horizon: int, overlap: int, delay: int) -> Tensor:
    """(horizon,) guidance weights: 1 for steps < delay, ``c (e^c - 1) / (e - 1)`` with
    ``c = (overlap - i) / (overlap - delay + 1)`` for delay <= i < overlap, 0 from ``overlap`` on."""
    if not 0 <= delay <= overlap <= horizon:
        raise ValueError(f"need 0 <= delay ({delay}) <= overlap ({overlap}) <= chunk ({horizon})")
    i = torch.arange(horizon, dtype=torch.float32)
    c = (overlap - i) / (overlap - delay + 1)
    soft = c * (torch.exp(c) - 1) / (math.e - 1)
    return torch.where(i < delay, torch.ones_like(i), torch.where(i < overlap, soft, torch.zeros_like(i)))


def guidance_weight(t: Tensor, max_guidance: float) -> Tensor:
    """(B,) ``min(max_guidance, (1 - tau) / (tau r^2))`` at flow time ``t`` (B,) (tau = 1 - t)."""
    tau = 1.0 - t
    r2 = (1 - tau) ** 2 / (tau**2 + (1 - tau) ** 2)
    w = (1 - tau) / (tau * r2).clamp(min=1e-12)
    return w.clamp(max=max_guidance)


def guided_velocities(step, x: list[Tensor | None], times: list[Tensor], targets, weights, max_guidance):
    """Velocities of ``step(*x)`` with the guidance term, for each chunk ``x[i]`` (B, H, D) at flow time
    ``times[i]`` (B,), pulled towards ``targets[i]`` (B, H, D) with per-element ``weights[i]`` (B, H, D).
    Chunks that are None pass through (the baseline has no trajectory)."""
    with torch.enable_grad():
        xs = [None if xi is None else xi.detach().requires_grad_(True) for xi in x]
        vs = step(*xs)
        live = [k for k, xi in enumerate(xs) if xi is not None]
        x0 = [xs[k] - times[k][:, None, None] * vs[k] for k in live]
        errs = [(targets[k] - x0[j]) * weights[k] for j, k in enumerate(live)]
        grads = torch.autograd.grad(x0, [xs[k] for k in live], grad_outputs=errs)
    out = list(vs)
    for j, k in enumerate(live):
        w = guidance_weight(times[k], max_guidance)[:, None, None]
        out[k] = (vs[k] - w * grads[j]).detach()
    return tuple(out)

"""Gemma and SigLIP building blocks, written out so the math is readable and testable.

Conventions follow the published checkpoints (and are checked against ``transformers`` in the tests):
Gemma RMSNorm scales by ``1 + weight`` in float32, the MLP is GeGLU with tanh-GELU, rotary embeddings
rotate the two halves of each head; SigLIP is a pre-norm ViT with biases and a final LayerNorm.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from traj2action.model.config import GemmaConfig, VisionConfig

ROPE_THETA = 10_000.0
GEMMA_EPS = 1e-6
SIGLIP_EPS = 1e-6


class RMSNorm(nn.Module):
    """Gemma RMSNorm: normalise in float32, scale by (1 + w), cast back."""

    def __init__(self, width: int, eps: float = GEMMA_EPS):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(width))

    def forward(self, x: Tensor) -> Tensor:
        h = F.rms_norm(x.float(), (x.shape[-1],), eps=self.eps)
        return (h * (1.0 + self.weight.float())).type_as(x)


class GemmaMLP(nn.Module):
    """GeGLU; the gate and up projections are one matrix (rows: gate, then up) to halve the matmul calls."""

    def __init__(self, width: int, mlp_dim: int, gelu_approximate: str = "tanh"):
        super().__init__()
        self.gate_up_proj = nn.Linear(width, 2 * mlp_dim, bias=False)
        self.down_proj = nn.Linear(mlp_dim, width, bias=False)
        self.gelu_approximate = gelu_approximate

    def forward(self, x: Tensor) -> Tensor:
        gate, up = self.gate_up_proj(x).chunk(2, dim=-1)
        return self.down_proj(F.gelu(gate, approximate=self.gelu_approximate) * up)


class GemmaLayer(nn.Module):
    """The weights of one decoder layer; the attention itself runs in ``backbone`` across experts.

    Q, K and V are one matrix (rows: the query heads, then the key heads, then the value heads), so a
    layer costs one input matmul per expert; the pi0 loader concatenates the published q/k/v weights.
    """

    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.input_layernorm = RMSNorm(cfg.width)
        self.qkv_proj = nn.Linear(
            cfg.width, (cfg.num_heads + 2 * cfg.num_kv_heads) * cfg.head_dim, bias=False
        )
        self.o_proj = nn.Linear(cfg.num_heads * cfg.head_dim, cfg.width, bias=False)
        self.post_attention_layernorm = RMSNorm(cfg.width)
        self.mlp = GemmaMLP(cfg.width, cfg.mlp_dim, cfg.gelu_approximate)


class GemmaStack(nn.Module):
    """One expert: ``depth`` layers and a final norm (no embedding; inputs arrive embedded)."""

    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList(GemmaLayer(cfg) for _ in range(cfg.depth))
        self.norm = RMSNorm(cfg.width)


def rope_tables(positions: Tensor, head_dim: int, theta: float = ROPE_THETA) -> tuple[Tensor, Tensor]:
    """cos, sin (B, 1, L, D) float32 for integer positions (B, L); computed once per forward."""
    inv_freq = 1.0 / (
        theta ** (torch.arange(0, head_dim, 2, device=positions.device, dtype=torch.float32) / head_dim)
    )
    freqs = positions[..., None].float() * inv_freq  # (B, L, D/2)
    emb = torch.cat((freqs, freqs), dim=-1)[:, None]
    return emb.cos(), emb.sin()


def rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotary embedding, half-split convention. x: (B, heads, L, D)."""
    d = x.shape[-1]
    x1, x2 = x[..., : d // 2], x[..., d // 2 :]
    return x * cos.to(x.dtype) + torch.cat((-x2, x1), dim=-1) * sin.to(x.dtype)


def sinusoidal_time_embedding(t: Tensor, width: int, min_period: float, max_period: float) -> Tensor:
    """pi0's sine-cosine embedding of the flow time. t: (B,) -> (B, width), float32."""
    if width % 2:
        raise ValueError(f"time embedding width {width} must be even")
    fraction = torch.linspace(0.0, 1.0, width // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = (2 * math.pi / period)[None] * t.double()[:, None]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=1).float()


def attention(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None = None) -> Tensor:
    """Grouped-query attention: q (B, H, Lq, D), k and v (B, KV, Lk, D), additive bias (B, 1, Lq, Lk) or
    None -> (B, H, Lq, D); query head i reads KV head i // (H / KV), softmax in float32, scale 1 / sqrt(D).

    Training on CPU runs it as two grouped matmuls (each KV head's queries in one, no expanded keys): at
    the ``sim-state`` training shapes SDPA's CPU kernels take 2.3-2.8x as long forward + backward
    (docs/training.md). Without gradients (sampling) and on GPUs, SDPA's fused kernels are faster.
    """
    if q.device.type != "cpu" or not torch.is_grad_enabled():
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias, enable_gqa=True)
    b, h, lq, d = q.shape
    kv, lk = k.shape[1], k.shape[2]
    g = h // kv
    s = torch.matmul(q.reshape(b, kv, g * lq, d), k.transpose(-1, -2)).view(b, h, lq, lk)
    s = s.float() * d**-0.5
    p = torch.softmax(s if bias is None else s + bias, dim=-1).to(v.dtype)
    return torch.matmul(p.view(b, kv, g * lq, lk), v).view(b, h, lq, d)


class SiglipLayer(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        w = cfg.width
        self.num_heads = cfg.num_heads
        self.gelu_approximate = cfg.gelu_approximate
        self.layer_norm1 = nn.LayerNorm(w, eps=SIGLIP_EPS)
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (nn.Linear(w, w) for _ in range(4))
        self.layer_norm2 = nn.LayerNorm(w, eps=SIGLIP_EPS)
        self.fc1 = nn.Linear(w, cfg.mlp_dim)
        self.fc2 = nn.Linear(cfg.mlp_dim, w)

    def forward(self, x: Tensor) -> Tensor:  # (B, N, W) -> (B, N, W)
        b, n, w = x.shape
        h = self.layer_norm1(x)
        q, k, v = (
            p(h).view(b, n, self.num_heads, -1).transpose(1, 2)
            for p in (self.q_proj, self.k_proj, self.v_proj)
        )
        a = attention(q, k, v).transpose(1, 2).reshape(b, n, w)
        x = x + self.out_proj(a)
        return x + self.fc2(F.gelu(self.fc1(self.layer_norm2(x)), approximate=self.gelu_approximate))


class SiglipVision(nn.Module):
    """Image (B, 3, S, S) in [-1, 1] -> patch tokens (B, N, width)."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.cfg = cfg
        self.patch_embedding = nn.Conv2d(3, cfg.width, cfg.patch_size, stride=cfg.patch_size)
        self.position_embedding = nn.Embedding(cfg.num_patches, cfg.width)
        self.layers = nn.ModuleList(SiglipLayer(cfg) for _ in range(cfg.depth))
        self.post_layernorm = nn.LayerNorm(cfg.width, eps=SIGLIP_EPS)

    def forward(self, images: Tensor) -> Tensor:
        x = self.patch_embedding(images).flatten(2).transpose(1, 2)  # (B, N, W)
        x = x + self.position_embedding.weight.to(x.dtype)
        for layer in self.layers:
            x = layer(x)
        return self.post_layernorm(x)

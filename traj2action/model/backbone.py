"""The mixture-of-transformers forward: each token block runs through its own expert's weights, and one
attention per layer spans all blocks (DESIGN.md section 4).

``mot_forward`` serves training (all blocks), the KV-cached prefix pass (VLM only, keys/values returned)
and the cached denoising pass (expert blocks only, attending the cached prefix).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from traj2action.model.config import GemmaConfig
from traj2action.model.layers import GEMMA_EPS, GemmaStack, rope, rope_tables

KVCache = list[tuple[Tensor, Tensor]]  # per layer: keys, values (B, kv_heads, L_prefix, head_dim), roped


def additive_mask(mask: Tensor, dtype: torch.dtype) -> Tensor:
    """Bool (B, Lq, Lk) -> additive (B, 1, Lq, Lk): 0 where allowed, -inf elsewhere. Built once per forward;
    SDPA on CPU runs about twice as fast with it as with a bool mask it must convert in every layer."""
    return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill(~mask, float("-inf"))[:, None]


def mot_forward(
    stacks: list[GemmaStack],
    xs: list[Tensor],
    mask: Tensor,
    positions: Tensor,
    past: KVCache | None = None,
    return_cache: bool = False,
) -> tuple[list[Tensor], KVCache | None]:
    """Run token blocks ``xs[i]`` (B, L_i, W_i) through ``stacks[i]`` with one shared attention.

    mask: (B, L_q, L_past + L_q) bool, True where a row may attend a column; positions: (B, L_q) ints.
    Returns each block's output after its stack's final norm, and the per-layer keys/values if asked.
    """
    cfg = stacks[0].cfg
    lengths = [x.shape[1] for x in xs]
    b = xs[0].shape[0]
    attn_bias = None
    heads = (cfg.num_heads, cfg.num_kv_heads, cfg.num_kv_heads)
    cos, sin = rope_tables(positions, cfg.head_dim)
    cache: KVCache = []
    for i in range(cfg.depth):
        layers = [s.layers[i] for s in stacks]
        qkv = torch.cat(
            [layer.qkv_proj(layer.input_layernorm(x)) for layer, x in zip(layers, xs, strict=True)], 1
        )
        qkv = qkv.view(b, qkv.shape[1], sum(heads), cfg.head_dim).transpose(1, 2)  # (B, H + 2KV, Lq, D)
        q, k, v = qkv.split(heads, dim=1)
        q, k = rope(q, cos, sin), rope(k, cos, sin)
        if return_cache:
            cache.append((k, v))
        if past is not None:
            k = torch.cat([past[i][0].to(k.dtype), k], dim=2)
            v = torch.cat([past[i][1].to(v.dtype), v], dim=2)
        if attn_bias is None:
            attn_bias = additive_mask(mask, q.dtype)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_bias, enable_gqa=True)
        a = a.transpose(1, 2).reshape(b, q.shape[2], cfg.num_heads * cfg.head_dim)
        outs = []
        for layer, x, a_i in zip(layers, xs, a.split(lengths, dim=1), strict=True):
            x = x + layer.o_proj(a_i)
            x = x + layer.mlp(layer.post_attention_layernorm(x))
            outs.append(x)
        xs = outs
    return [s.norm(x) for s, x in zip(stacks, xs, strict=True)], (cache if return_cache else None)


@dataclass(frozen=True)
class StackedExperts:
    """The layers of k same-shaped expert stacks, stacked on a leading dim (one matmul serves all k).

    Built once per ``sample`` call in the compute dtype, so each denoising step costs one kernel per
    projection for both experts. Norm weights are stored as ``1 + w`` with shape (k, 1, 1, W).
    """

    in_norm: list[Tensor]
    qkv: list[Tensor]  # (k, (H + 2 KV) D, W), nn.Linear layout
    o: list[Tensor]  # (k, W, H D)
    post_norm: list[Tensor]
    gate_up: list[Tensor]  # (k, 2 M, W)
    down: list[Tensor]  # (k, W, M)
    final_norm: Tensor


def stack_experts(stacks: list[GemmaStack], dtype: torch.dtype) -> StackedExperts:
    def norm(ws: list[Tensor]) -> Tensor:
        return (1.0 + torch.stack(ws).float())[:, None, None, :]

    def mat(ws: list[Tensor]) -> Tensor:
        # (k, out, in), used as .mT: a plain stack copies at memory speed; one expert is only a view.
        return (ws[0][None] if len(ws) == 1 else torch.stack(ws)).to(dtype)

    layers = [[s.layers[i] for s in stacks] for i in range(stacks[0].cfg.depth)]
    return StackedExperts(
        in_norm=[norm([x.input_layernorm.weight for x in ls]) for ls in layers],
        qkv=[mat([x.qkv_proj.weight for x in ls]) for ls in layers],
        o=[mat([x.o_proj.weight for x in ls]) for ls in layers],
        post_norm=[norm([x.post_attention_layernorm.weight for x in ls]) for ls in layers],
        gate_up=[mat([x.mlp.gate_up_proj.weight for x in ls]) for ls in layers],
        down=[mat([x.mlp.down_proj.weight for x in ls]) for ls in layers],
        final_norm=norm([s.norm.weight for s in stacks]),
    )


def _bmm(x: Tensor, w: Tensor) -> Tensor:
    """(k, N, in) x (k, out, in) -> (k, N, out). One expert goes through F.linear: on CPU a batch-1
    matmul against a transposed weight falls to a kernel ~25x slower than the linear one."""
    if w.shape[0] == 1:
        return F.linear(x[0], w[0])[None]
    return torch.matmul(x, w.mT)


def _rms(x: Tensor, scale: Tensor, dtype: torch.dtype) -> Tensor:
    return (F.rms_norm(x.float(), (x.shape[-1],), eps=GEMMA_EPS) * scale).to(dtype)


def stacked_forward(
    st: StackedExperts, cfg: GemmaConfig, x: Tensor, mask: Tensor, positions: Tensor, past: KVCache
) -> Tensor:
    """``mot_forward`` for k equally long expert blocks attending a cached prefix.

    x: (k, B, L, W), the blocks in sequence order; mask: (B, k L, L_past + k L); positions: (B, k L).
    Returns (k, B, L, W) after the final norms.
    """
    k, b, n, w = x.shape
    heads = (cfg.num_heads, cfg.num_kv_heads, cfg.num_kv_heads)
    dtype = st.qkv[0].dtype
    cos, sin = rope_tables(positions, cfg.head_dim)
    attn_bias = additive_mask(mask, dtype)
    x = x.to(dtype)
    for i in range(cfg.depth):
        qkv = _bmm(_rms(x, st.in_norm[i], dtype).view(k, b * n, w), st.qkv[i])
        qkv = (
            qkv.view(k, b, n, sum(heads), cfg.head_dim)
            .permute(1, 3, 0, 2, 4)
            .reshape(b, sum(heads), k * n, -1)
        )
        q, kk, v = qkv.split(heads, dim=1)
        q, kk = rope(q, cos, sin), rope(kk, cos, sin)
        kk = torch.cat([past[i][0].to(dtype), kk], dim=2)
        v = torch.cat([past[i][1].to(dtype), v], dim=2)
        a = F.scaled_dot_product_attention(q, kk, v, attn_mask=attn_bias, enable_gqa=True)  # (B, H, kL, D)
        a = a.view(b, cfg.num_heads, k, n, cfg.head_dim).permute(2, 0, 3, 1, 4).reshape(k, b * n, -1)
        x = x + _bmm(a, st.o[i]).view(k, b, n, w)
        gate, up = _bmm(_rms(x, st.post_norm[i], dtype).view(k, b * n, w), st.gate_up[i]).chunk(2, dim=-1)
        x = x + _bmm(F.gelu(gate, approximate=cfg.gelu_approximate) * up, st.down[i]).view(k, b, n, w)
    return _rms(x, st.final_norm, dtype)

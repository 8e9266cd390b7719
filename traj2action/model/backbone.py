"""The mixture-of-transformers forward: each token block runs through its own expert's weights, and one
attention per layer spans all blocks (DESIGN.md section 4).

``mot_forward`` serves training (all blocks), the KV-cached prefix pass (VLM only, keys/values returned)
and the cached denoising pass (expert blocks only, attending the cached prefix).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from traj2action.model.layers import GemmaStack, rope, rope_tables

KVCache = list[tuple[Tensor, Tensor]]  # per layer: keys, values (B, kv_heads, L_prefix, head_dim), roped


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
    attn_mask = mask[:, None]  # (B, 1, Lq, Lk)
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
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, enable_gqa=True)
        a = a.transpose(1, 2).reshape(b, q.shape[2], cfg.num_heads * cfg.head_dim)
        outs = []
        for layer, x, a_i in zip(layers, xs, a.split(lengths, dim=1), strict=True):
            x = x + layer.o_proj(a_i)
            x = x + layer.mlp(layer.post_attention_layernorm(x))
            outs.append(x)
        xs = outs
    return [s.norm(x) for s, x in zip(stacks, xs, strict=True)], (cache if return_cache else None)

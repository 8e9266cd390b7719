"""The mixture-of-transformers forward: each token block runs through its own expert's weights, and one
attention per layer spans all blocks (docs/model.md).

``mot_forward`` serves training (all blocks), the KV-cached prefix pass (VLM only, keys/values returned)
and the cached denoising pass (expert blocks only, attending the cached prefix).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from traj2action.model.config import GemmaConfig
from traj2action.model.layers import GEMMA_EPS, GemmaStack, attention, rope, rope_tables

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
    Without ``past``, the rows of ``xs[0]`` (the prefix) must attend only ``xs[0]``'s columns (the block
    mask's first row): their attention then runs over those columns alone, not over the whole sequence
    (the same result; 20-40% of the training step's attention is the prefix's masked-out suffix columns).
    """
    cfg = stacks[0].cfg
    lengths = [x.shape[1] for x in xs]
    b = xs[0].shape[0]
    attn_bias = None
    heads = (cfg.num_heads, cfg.num_kv_heads, cfg.num_kv_heads)
    cos, sin = rope_tables(positions, cfg.head_dim)
    n = lengths[0] if past is None and len(xs) > 1 else 0  # prefix rows attend the prefix alone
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
        if n:
            a = torch.cat(
                [
                    attention(q[:, :, :n], k[:, :, :n], v[:, :, :n], attn_bias[:, :, :n, :n]),
                    attention(q[:, :, n:], k, v, attn_bias[:, :, n:]),
                ],
                dim=2,
            )
        else:
            a = attention(q, k, v, attn_bias)
        a = a.transpose(1, 2).reshape(b, q.shape[2], cfg.num_heads * cfg.head_dim)
        outs = []
        for layer, x, a_i in zip(layers, xs, a.split(lengths, dim=1), strict=True):
            x = x + layer.o_proj(a_i)
            x = x + layer.mlp(layer.post_attention_layernorm(x))
            outs.append(x)
        xs = outs
    return [s.norm(x) for s, x in zip(stacks, xs, strict=True)], (cache if return_cache else None)


def _packs(device: torch.device, dtype: torch.dtype) -> bool:
    """Whether expert weights go into oneDNN's blocked layout: on CPU, for fp32, and for bf16 where oneDNN
    reports bf16 support. The ops are torch's private oneDNN ones (those its compiler emits; checked with the
    pinned torch); a torch without them gets plain ``F.linear``."""
    ops = ("_reorder_linear_weight", "_linear_pointwise", "_is_mkldnn_bf16_supported")
    if device.type != "cpu" or not torch.backends.mkldnn.is_available():
        return False
    if not all(hasattr(torch.ops.mkldnn, op) for op in ops):
        return False
    return dtype == torch.float32 or (
        dtype == torch.bfloat16 and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    )


class ExpertLinear:
    """One bias-free expert projection (N, in) -> (N, out) for the cached denoising step.

    On CPU the weight is reordered once into oneDNN's blocked layout: ``F.linear`` reorders it on every
    call, which at the 51 rows of a denoising step costs about a third of the matmul; the GELU or product
    that follows then runs on the matmul's float32 accumulator. Elsewhere it is a plain ``F.linear``.
    """

    def __init__(self, w: Tensor, dtype: torch.dtype):  # w: (out, in), nn.Linear layout
        w = w.detach().to(dtype)
        self.packed = _packs(w.device, dtype)
        self.weight = torch.ops.mkldnn._reorder_linear_weight(w) if self.packed else w

    def __call__(self, x: Tensor) -> Tensor:
        if self.packed:
            return torch.ops.mkldnn._linear_pointwise(x, self.weight, None, "none", [], "")
        return F.linear(x, self.weight)

    def gelu(self, x: Tensor, approximate: str) -> Tensor:
        """``F.gelu(self(x), approximate=approximate)``."""
        if self.packed:
            return torch.ops.mkldnn._linear_pointwise(x, self.weight, None, "gelu", [], approximate)
        return F.gelu(F.linear(x, self.weight), approximate=approximate)

    def mul(self, x: Tensor, other: Tensor) -> Tensor:
        """``self(x) * other``, other: (N, out)."""
        if self.packed:
            return torch.ops.mkldnn._linear_pointwise.binary(x, other, self.weight, None, "mul")
        return F.linear(x, self.weight) * other


@dataclass(frozen=True)
class StackedExperts:
    """The layers of k same-shaped experts for the cached denoising step, whose activations run stacked.

    Built in the compute dtype and kept across ``sample`` calls until a weight changes. Projections are
    indexed [layer][expert]; the MLP's gate and up halves are apart so the GELU and the product ride on
    their matmuls. Norm weights are stored as ``1 + w`` with shape (k, 1, W).
    """

    in_norm: list[Tensor]
    qkv: list[list[ExpertLinear]]  # W -> (H + 2 KV) D
    o: list[list[ExpertLinear]]  # H D -> W
    post_norm: list[Tensor]
    gate: list[list[ExpertLinear]]  # W -> M
    up: list[list[ExpertLinear]]  # W -> M
    down: list[list[ExpertLinear]]  # M -> W
    final_norm: Tensor
    dtype: torch.dtype


def stack_experts(stacks: list[GemmaStack], dtype: torch.dtype) -> StackedExperts:
    def norm(ws: list[Tensor]) -> Tensor:
        return (1.0 + torch.stack(ws).float())[:, None, :]

    def lin(ws: list[Tensor]) -> list[ExpertLinear]:
        return [ExpertLinear(w, dtype) for w in ws]

    layers = [[s.layers[i] for s in stacks] for i in range(stacks[0].cfg.depth)]
    m = stacks[0].cfg.mlp_dim
    return StackedExperts(
        in_norm=[norm([x.input_layernorm.weight for x in ls]) for ls in layers],
        qkv=[lin([x.qkv_proj.weight for x in ls]) for ls in layers],
        o=[lin([x.o_proj.weight for x in ls]) for ls in layers],
        post_norm=[norm([x.post_attention_layernorm.weight for x in ls]) for ls in layers],
        gate=[lin([x.mlp.gate_up_proj.weight[:m] for x in ls]) for ls in layers],
        up=[lin([x.mlp.gate_up_proj.weight[m:] for x in ls]) for ls in layers],
        down=[lin([x.mlp.down_proj.weight for x in ls]) for ls in layers],
        final_norm=norm([s.norm.weight for s in stacks]),
        dtype=dtype,
    )


def _rms(x: Tensor, scale: Tensor, dtype: torch.dtype) -> Tensor:
    return (F.rms_norm(x.float(), (x.shape[-1],), eps=GEMMA_EPS) * scale).to(dtype)


def stacked_forward(
    st: StackedExperts, cfg: GemmaConfig, x: Tensor, mask: Tensor, positions: Tensor, past: KVCache
) -> Tensor:
    """``mot_forward`` for k equally long expert blocks attending a cached prefix.

    x: (k, B, L, W), the blocks in sequence order; mask: (B, k L, L_past + k L); positions: (B, k L).
    Norms and residuals run on all k blocks at once, projections per expert (no stacked copies of their
    outputs). Returns (k, B, L, W) after the final norms.
    """
    k, b, n, w = x.shape
    heads = (cfg.num_heads, cfg.num_kv_heads, cfg.num_kv_heads)
    dtype = st.dtype
    cos, sin = (t.to(dtype) for t in rope_tables(positions, cfg.head_dim))
    attn_bias = additive_mask(mask, dtype)
    x = x.to(dtype, copy=True).view(k, b * n, w)  # updated in place below
    for i in range(cfg.depth):
        h = _rms(x, st.in_norm[i], dtype)  # (k, B L, W)
        qkv = torch.cat([p(h[j]).view(b, n, sum(heads), -1) for j, p in enumerate(st.qkv[i])], dim=1)
        q, kk, v = qkv.transpose(1, 2).split(heads, dim=1)  # (B, heads, kL, D)
        q, kk = rope(q, cos, sin), rope(kk, cos, sin)
        kk = torch.cat([past[i][0].to(dtype), kk], dim=2)
        v = torch.cat([past[i][1].to(dtype), v], dim=2)
        a = attention(q, kk, v, attn_bias)  # (B, H, kL, D)
        a = a.transpose(1, 2).reshape(b, k, n, -1)  # (B, k, L, H D)
        for j, p in enumerate(st.o[i]):
            x[j] += p(a[:, j].reshape(b * n, -1))
        h = _rms(x, st.post_norm[i], dtype)
        for j in range(k):
            x[j] += st.down[i][j](st.up[i][j].mul(h[j], st.gate[i][j].gelu(h[j], cfg.gelu_approximate)))
    return _rms(x, st.final_norm, dtype).view(k, b, n, w)

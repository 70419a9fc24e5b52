"""Packed attention for the Qwen3-VL visual transformer: every image of a batch in a few SDPA calls.

HF's Qwen3-VL vision attention packs all images of a batch into one sequence delimited by
``cu_seqlens``. With ``sdpa`` or ``eager`` it then runs one attention call *per image*; only the
flash-attention implementations (CUDA) take the packed sequence at once. A history window of the
8:6:2 allocation holds 16 images per view, so a training batch of 32 windows made 512 separate
attention calls per vision layer, forward and backward — on a 2-core CPU the per-call overhead,
not the arithmetic, dominated the encoder (``recipes/benchmark_train.py --profile``).

``packed_sdpa_attention`` is registered with HF's ``AttentionInterface`` under
``PACKED_VISION_ATTENTION``. Its name contains "flash", which is how HF routes the packed
``cu_seqlens`` call to it (``transformers.utils.is_flash_attention_requested``). It groups the
images by length (the allocation gives at most three lengths: 16, 64 and 256 tokens before the
2×2 merge) and runs one batched ``scaled_dot_product_attention`` per length. Images never attend
to each other, exactly as in the per-image path; the result equals HF's ``sdpa`` path up to
floating-point summation order (tested).

Only the visual transformer uses it (``HistoryEncoderConfig.vision_attention="packed"``); the
language model keeps its own implementation (``attn_implementation``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["PACKED_VISION_ATTENTION", "packed_sdpa_attention", "register_packed_attention"]

PACKED_VISION_ATTENTION = "pact_packed_flash_sdpa"  # "flash" in the name: HF passes cu_seqlens


class _Permute(torch.autograd.Function):
    """``x.index_select(0, perm)`` whose backward is the gather by the inverse permutation (autograd's
    own backward of ``index_select`` is a scatter-add, several times slower on CPU)."""

    @staticmethod
    def forward(ctx, x, perm, inv):
        ctx.save_for_backward(inv)
        return x.index_select(0, perm)

    @staticmethod
    def backward(ctx, grad):
        (inv,) = ctx.saved_tensors
        return grad.index_select(0, inv), None, None


def packed_sdpa_attention(module, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                          attention_mask=None, scaling: float | None = None, dropout: float = 0.0,
                          cu_seq_lens_q: torch.Tensor | None = None, cu_seq_lens_k: torch.Tensor | None = None,
                          is_causal: bool = False, **kwargs):
    """HF attention function: ``query/key/value [1, H, S_total, D]`` packed by ``cu_seq_lens_q``
    -> ``(out [1, S_total, H, D], None)``, attention within each segment only."""
    if attention_mask is not None or is_causal:
        raise ValueError("packed_sdpa_attention: the vision tower's packed attention takes no mask and is "
                         f"not causal; got attention_mask={attention_mask is not None}, is_causal={is_causal}")
    if cu_seq_lens_q is None or (cu_seq_lens_k is not None and not torch.equal(cu_seq_lens_q, cu_seq_lens_k)):
        raise ValueError("packed_sdpa_attention: expected equal cu_seq_lens_q and cu_seq_lens_k (self-attention "
                         "over packed images)")
    _, H, S, D = query.shape
    bounds = cu_seq_lens_q.tolist()
    lengths = [b - a for a, b in zip(bounds[:-1], bounds[1:])]
    groups = sorted(set(lengths) - {0})
    q, k, v = (t[0].transpose(0, 1) for t in (query, key, value))  # [S_total, H, D]
    if len(groups) == 1:  # one image length: a reshape, no reordering
        perm = inv = None
        sizes = [S]
    else:  # one permutation that puts the images of each length together (in order), and its inverse
        order = sorted(range(len(lengths)), key=lambda i: (lengths[i], i))
        perm = torch.cat([torch.arange(bounds[i], bounds[i + 1]) for i in order]).to(query.device)
        inv = torch.empty_like(perm)
        inv[perm] = torch.arange(S, device=query.device)
        q, k, v = (_Permute.apply(t, perm, inv) for t in (q, k, v))
        sizes = [lengths.count(n) * n for n in groups]
    outs = []
    for length, qs, ks, vs in zip(groups, q.split(sizes), k.split(sizes), v.split(sizes)):
        qs, ks, vs = (t.reshape(-1, length, H, D).transpose(1, 2) for t in (qs, ks, vs))  # [n, H, length, D]
        y = F.scaled_dot_product_attention(qs, ks, vs, dropout_p=dropout, scale=scaling)
        outs.append(y.transpose(1, 2).reshape(-1, H, D))
    out = outs[0] if len(outs) == 1 else torch.cat(outs)
    if perm is not None:
        out = _Permute.apply(out, inv, perm)
    return out[None], None


def register_packed_attention() -> str:
    """Register :func:`packed_sdpa_attention` with HF's ``AttentionInterface`` (idempotent); returns its name."""
    from transformers import AttentionInterface

    AttentionInterface.register(PACKED_VISION_ATTENTION, packed_sdpa_attention)
    return PACKED_VISION_ATTENTION

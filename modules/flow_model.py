"""The joint flow transformer F_θ of PACT-WAM with its two velocity heads g_a, g_v (paper §III-C).

Time convention (it bites, so once more here): flow time ``s ∈ [0, 1]``, ``s = 0`` is pure noise
and ``s = 1`` is data; ``X^s = (1 - s) ε + s X`` and the network regresses ``u = X - ε``. (openpi's
pi0 uses the opposite direction.)

Tensor conventions of :meth:`FlowTransformer.forward` (all in *normalized* units):

* ``actions``  ``[B, T, d_a]``        noisy normalized actions ``Ā^s``;
* ``latents``  ``[B, T, V, K, d_v]``  noisy normalized codec latents ``Z̄^s``, views in camera order
  (``None`` = run the action positions only, allowed for ``visual_auxiliary`` and ``action_only``);
* ``s``        ``[B]``                flow time;
* ``context``  a :class:`ContextKV` from :meth:`FlowTransformer.precompute_context` (history h_t);
* returns ``(v_a [B, T, d_a], v_v [B, T, V, K, d_v] or None)``, velocities in normalized space.

Architecture (one sequence of ``L`` positions, layout and mask in ``flow_layout.py``):

    tokens   = Linear_a(actions) at action positions, Linear_v(latents) at visual positions
             + modality, transition-index embeddings (all positions)
             + view, latent-slot embeddings (visual positions only)
    c        = MLP(sincos(s))                                   # one flow-time vector per sample
    block×N  : x += gate1(c) * SelfAttn(mod1(c, LN(x)), block-causal mask M)
               x += CrossAttn(LN(x), keys/values of LN(h_t), context key-padding mask)
               x += gate2(c) * MLP(mod2(c, LN(x)))
    output   = g_a(mod(c, LN(x))) at action positions, g_v(...) at visual positions

Flow time enters through adaLN-Zero (DiT, Peebles & Xie 2023) rather than by adding an embedding
to every token: ``s`` is one scalar per sample shared by all L positions, so scaling and shifting
every layer's normalized activations conditions all layers directly (DiT found it better than
in-context or additive conditioning at equal compute), costs one ``[B, W] -> [B, 6W]`` matmul per
layer, and with zero-initialized modulations and output projections every block starts as the
identity. The cross-attention to h_t is not modulated (PixArt-α's choice for text conditioning).
The context keys/values depend on h_t only, not on the noisy state or ``s``, so they are computed
once per proposal (:meth:`precompute_context`) and reused by every Euler step.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
import torch.nn as nn
import torch.nn.functional as F

from .checkpoint import fingerprint, load_checkpoint, save_checkpoint
from .flow_layout import PositionLayout, attention_mask, check_variant, position_layout

FLOW_FORMAT = "pact_rl.flow/1"

__all__ = ["FlowConfig", "ContextKV", "FlowTransformer", "save_flow", "load_flow", "flow_fingerprint"]


# ----------------------------------------------------------------------------------------------
# config


@dataclass(frozen=True)
class FlowConfig:
    """Hyper-parameters of :class:`FlowTransformer`; validated on construction.

    Presets take field overrides: ``FlowConfig.tiny(num_views=3)``, ``FlowConfig.paper(variant=
    "action_only")``.

    Args:
        variant: ``"joint"`` (actions + forecasts), ``"visual_auxiliary"`` (visual supervision,
            action queries never see visual keys, actions only at inference) or ``"action_only"``.
        horizon: T, transitions per proposal (actions and future observations).
        num_views: V, cameras per future observation.
        latent_tokens: K, codec latents per image.
        latent_dim: d_v, channels per codec latent.
        latent_group: G, codec latents per visual position (DiT's patch size, over the 1-D latent
            sequence): the G consecutive latents ``[G, d_v]`` of a slot group enter as one ``G*d_v``
            vector and the visual head emits ``G*d_v`` again, so a transition block holds ``V*K/G``
            visual positions. ``1`` is the paper (one position per latent). The forecast is still
            all K latents; only the flow transformer's sequence is shorter.
        action_dim: d_a, action channels (14 for the bimanual ViperX arms).
        context_dim: D_c, width of the history/language context h_t.
        width, depth, heads: transformer width W, layers and attention heads.
        mlp_ratio: MLP hidden width / W.
        time_dim: sinusoidal features of the flow time before its MLP (even).
    """

    variant: str = "joint"
    horizon: int = 16
    num_views: int = 1
    latent_tokens: int = 32
    latent_dim: int = 16
    latent_group: int = 1
    action_dim: int = 14
    context_dim: int = 128
    width: int = 256
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    time_dim: int = 256

    # Hashed by the checkpoint fingerprint even at their defaults: the fields every checkpoint had
    # when the fingerprint hashed the whole config (schema 1), so those fingerprints keep their
    # value. Do not extend: a field added later is hashed only when it leaves its default
    # (modules/checkpoint.py), so checkpoints written before it still load.
    FINGERPRINT_BASE_FIELDS: ClassVar[frozenset[str]] = frozenset((
        "variant", "horizon", "num_views", "latent_tokens", "latent_dim", "latent_group", "action_dim",
        "context_dim", "width", "depth", "heads", "mlp_ratio", "time_dim"))

    def __post_init__(self) -> None:
        check_variant(self.variant, "FlowConfig.variant")
        for name in ("horizon", "num_views", "latent_tokens", "latent_dim", "latent_group", "action_dim",
                     "context_dim", "width", "depth", "heads", "time_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"FlowConfig.{name}: expected an int, got {value!r} ({type(value).__name__})")
            if value < 1:
                raise ValueError(f"FlowConfig.{name}: expected a positive int, got {value}")
        ratio = self.mlp_ratio
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not math.isfinite(ratio) or ratio <= 0:
            raise ValueError(f"FlowConfig.mlp_ratio: expected a finite number > 0, got {ratio!r}")
        if self.width % self.heads:
            raise ValueError(f"FlowConfig.width: expected a multiple of heads={self.heads}, got {self.width}")
        if self.latent_tokens % self.latent_group:
            raise ValueError(f"FlowConfig.latent_group: expected a divisor of latent_tokens={self.latent_tokens}, "
                             f"got {self.latent_group}")
        if self.time_dim % 2:
            raise ValueError(f"FlowConfig.time_dim: expected an even int (sin and cos halves), got {self.time_dim}")

    @property
    def has_visual(self) -> bool:
        """Whether the model has visual positions in training (``joint``, ``visual_auxiliary``)."""
        return self.variant != "action_only"

    @property
    def visual_slots(self) -> int:
        """Visual positions per view and transition: ``K / G``."""
        return self.latent_tokens // self.latent_group

    @property
    def sequence_length(self) -> int:
        """L, positions of the training sequence: ``T*(1+V*K/G)``, or ``T`` for ``action_only``."""
        return self.horizon * (1 + self.num_views * self.visual_slots) if self.has_visual else self.horizon

    @classmethod
    def tiny(cls, **overrides) -> "FlowConfig":
        # CPU preset, chosen from a measured CPU budget (4 layers x width 256, batch 32, bf16):
        # T=16 and K=32 keep the paper's horizon and latent count (the codec's tiny preset also
        # has K=32), so pairs and previews mean the same as in the paper; one view keeps L = 16*33 =
        # 528 positions at ~2 s per training step, where three views (L = 1,552) cost ~11 s.
        # num_views is a field: tiny(num_views=3) runs the paper's camera rig at that price.
        # latent_group=4 (the paper: 1): four consecutive codec latents per visual position, so a
        # transition block is 1 + 8 positions and L = 144 instead of 528. Measured (flow training
        # step alone, batch 32, bf16, 2 threads, an Intel CPU with AMX, codec run paused): 0.80 s at G=4 vs 3.7 s at G=2
        # vs 5.1-7.9 s at G=1 -- attention is quadratic in L; the K=32 latents and previews stay.
        return cls(**{**dict(variant="joint", horizon=16, num_views=1, latent_tokens=32, latent_dim=16,
                             latent_group=4, action_dim=14, context_dim=128, width=256, depth=4, heads=4, mlp_ratio=4.0,
                             time_dim=256), **overrides})

    @classmethod
    def paper(cls, **overrides) -> "FlowConfig":
        # Paper §IV: 16 layers, width 1,024, 16 heads; T = 16 transitions, K = 32 TiTok latents of
        # d_v = 16 per image; three cameras (overhead + two wrists, the Piper rig); h_t comes from
        # Qwen3-VL-4B, whose language model is 2,560 wide.
        return cls(**{**dict(variant="joint", horizon=16, num_views=3, latent_tokens=32, latent_dim=16,
                             action_dim=14, context_dim=2560, width=1024, depth=16, heads=16, mlp_ratio=4.0,
                             time_dim=256), **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "FlowConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"FlowConfig: unknown fields {unknown}; expected a subset of {sorted(known)}")
        return cls(**data)


# ----------------------------------------------------------------------------------------------
# context keys/values


@dataclass(frozen=True)
class ContextKV:
    """Every layer's cross-attention keys and values of a context h_t, computed once per proposal.

    Attributes:
        keys, values: one tensor per layer, each ``[B, heads, L_c, W/heads]``.
        mask: bool ``[B, 1, 1, L_c]``, True on real context tokens (the key-padding mask, shaped to
            broadcast over heads and queries in ``scaled_dot_product_attention``).
    """

    keys: tuple[torch.Tensor, ...]
    values: tuple[torch.Tensor, ...]
    mask: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.mask.shape[0]


def check_context(hidden: torch.Tensor, mask: torch.Tensor, context_dim: int,
                  names: tuple[str, str] = ("hidden", "mask")) -> None:
    """Validate a context ``hidden [B, L_c, D_c]`` float and its ``mask [B, L_c]`` bool (True = real)."""
    hn, mn = names
    if not isinstance(hidden, torch.Tensor):
        raise TypeError(f"{hn}: expected a torch.Tensor [B, L_c, {context_dim}], got {type(hidden).__name__}")
    if hidden.ndim != 3 or hidden.shape[-1] != context_dim:
        raise ValueError(f"{hn}: expected shape [B, L_c, {context_dim}], got {list(hidden.shape)}")
    if not hidden.is_floating_point():
        raise TypeError(f"{hn}: expected a floating-point tensor, got dtype {hidden.dtype}")
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"{mn}: expected a bool torch.Tensor [B, L_c], got {type(mask).__name__}")
    if mask.shape != hidden.shape[:2]:
        raise ValueError(f"{mn}: expected shape {list(hidden.shape[:2])} (the [B, L_c] of {hn}), "
                         f"got {list(mask.shape)}")
    if mask.dtype != torch.bool:
        raise TypeError(f"{mn}: expected dtype torch.bool (True = real token), got {mask.dtype}")
    empty = ~mask.any(dim=1)
    if bool(empty.any()):
        raise ValueError(f"{mn}: every sample needs at least one real context token (True); samples "
                         f"{empty.nonzero().flatten().tolist()} have none")


# ----------------------------------------------------------------------------------------------
# layers


def flow_time_embedding(s: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """Sine-cosine features of flow times ``s [B]`` in [0, 1] -> float32 ``[B, dim]``.

    Periods are log-spaced in [min_period, max_period], a range made for s ∈ [0, 1] (openpi's pi0
    uses the same); the usual 1..10,000 range would leave most features constant on [0, 1]."""
    half = dim // 2
    fraction = torch.linspace(0.0, 1.0, half, device=s.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction  # [half]
    angle = s.float()[:, None] * (2 * math.pi / period)[None]  # [B, half]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]  # x [B, L, W], shift/scale [B, W]


class SelfAttention(nn.Module):
    """Masked multi-head self-attention; ``qkv`` rows are [q; k; v], heads contiguous."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B, L, W = x.shape
        q, k, v = self.qkv(x).view(B, L, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)  # 3x [B, h, L, hd]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # mask [L, L] bool, True = attend
        return self.proj(y.transpose(1, 2).reshape(B, L, W))


class CrossAttention(nn.Module):
    """Multi-head attention from the flow positions to the context h_t (keys/values precomputed)."""

    def __init__(self, dim: int, context_dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(context_dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def keys_values(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """context [B, L_c, D_c] (already layer-normed) -> (k, v), each [B, h, L_c, hd]."""
        B, Lc, _ = context.shape
        W = self.q.out_features
        k, v = self.kv(context).view(B, Lc, 2, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B, L, W = x.shape
        q = self.q(x).view(B, L, self.heads, W // self.heads).transpose(1, 2)  # [B, h, L, hd]
        y = F.scaled_dot_product_attention(q, k.to(q.dtype), v.to(q.dtype), attn_mask=mask)  # mask [B,1,1,L_c]
        return self.proj(y.transpose(1, 2).reshape(B, L, W))


class MLP(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class FlowBlock(nn.Module):
    """adaLN-Zero block: modulated masked self-attention, cross-attention to h_t, modulated MLP."""

    def __init__(self, dim: int, context_dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(dim, heads)
        self.norm_cross = nn.LayerNorm(dim, eps=1e-6)
        self.cross = CrossAttention(dim, context_dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(dim, int(dim * mlp_ratio))
        self.modulation = nn.Linear(dim, 6 * dim)  # SiLU(c) -> shift/scale/gate for attn and MLP

    def forward(self, x: torch.Tensor, c: torch.Tensor, mask: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                context_mask: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(c).chunk(6, dim=-1)  # 6x [B, W]
        x = x + gate1[:, None] * self.attn(_modulate(self.norm1(x), shift1, scale1), mask)
        x = x + self.cross(self.norm_cross(x), k, v, context_mask)
        return x + gate2[:, None] * self.mlp(_modulate(self.norm2(x), shift2, scale2))


# ----------------------------------------------------------------------------------------------
# the model


_LAYOUT_FIELDS = ("transition", "modality", "view", "slot")


class FlowTransformer(nn.Module):
    """F_θ with heads g_a, g_v: noisy (actions, latents), flow time, context -> velocities.

    See the module docstring for tensor shapes and the architecture. The position layout and mask
    are non-persistent buffers (derived from the config, so they follow ``.to(device)`` and are not
    in checkpoints): ``layout``/``mask`` for the training sequence and ``action_layout``/
    ``action_mask`` for the action positions alone.

    Examples:
        >>> import torch
        >>> from pact_rl.modules.flow import FlowConfig, FlowTransformer
        >>> cfg = FlowConfig.tiny(horizon=4, latent_tokens=8, width=64, depth=2, heads=2)
        >>> model = FlowTransformer(cfg)
        >>> ctx = model.precompute_context(torch.randn(2, 10, 128), torch.ones(2, 10, dtype=torch.bool))
        >>> v_a, v_v = model(torch.randn(2, 4, 14), torch.randn(2, 4, 1, 8, 16), torch.rand(2), ctx)
        >>> v_a.shape, v_v.shape
        (torch.Size([2, 4, 14]), torch.Size([2, 4, 1, 8, 16]))
    """

    def __init__(self, config: FlowConfig | None = None):
        super().__init__()
        if config is None:
            config = FlowConfig.tiny()
        if not isinstance(config, FlowConfig):
            raise TypeError(f"config: expected a FlowConfig, got {type(config).__name__}")
        self.config = cfg = config
        W = cfg.width
        self.action_in = nn.Linear(cfg.action_dim, W)
        self.modality_embed = nn.Embedding(2, W)
        self.transition_embed = nn.Embedding(cfg.horizon, W)
        if cfg.has_visual:
            self.latent_in = nn.Linear(cfg.latent_group * cfg.latent_dim, W)
            self.view_embed = nn.Embedding(cfg.num_views, W)
            self.slot_embed = nn.Embedding(cfg.visual_slots, W)
        self.time_mlp = nn.Sequential(nn.Linear(cfg.time_dim, W), nn.SiLU(), nn.Linear(W, W))
        self.context_norm = nn.LayerNorm(cfg.context_dim)
        self.blocks = nn.ModuleList(FlowBlock(W, cfg.context_dim, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Linear(W, 2 * W)
        self.head_action = nn.Linear(W, cfg.action_dim)  # g_a
        if cfg.has_visual:
            self.head_visual = nn.Linear(W, cfg.latent_group * cfg.latent_dim)  # g_v

        T, V, K = cfg.horizon, cfg.num_views, cfg.visual_slots  # the layout's slots are latent groups
        self._register_layout("", position_layout(T, V, K, cfg.variant), cfg.variant)
        self._register_layout("action_", position_layout(T, V, K, "action_only"), "action_only")
        self.reset_parameters()

    def _register_layout(self, prefix: str, layout: PositionLayout, variant: str) -> None:
        for f in _LAYOUT_FIELDS:
            self.register_buffer(f"_{prefix}layout_{f}", getattr(layout, f), persistent=False)
        self.register_buffer(f"_{prefix}mask", attention_mask(layout, variant), persistent=False)

    def _layout(self, prefix: str) -> PositionLayout:
        return PositionLayout(**{f: getattr(self, f"_{prefix}layout_{f}") for f in _LAYOUT_FIELDS})

    @property
    def layout(self) -> PositionLayout:
        """Layout of the training sequence (``position_layout(T, V, K / G, variant)``)."""
        return self._layout("")

    @property
    def mask(self) -> torch.Tensor:
        """``[L, L]`` bool self-attention mask of the training sequence."""
        return self._mask

    @property
    def action_layout(self) -> PositionLayout:
        """Layout of the action positions alone (``L = T``), used when ``latents is None``."""
        return self._layout("action_")

    @property
    def action_mask(self) -> torch.Tensor:
        return self._action_mask

    def reset_parameters(self) -> None:
        # TiTok/ViT init: truncated normal(0.02) weights, zero biases; embeddings N(0, 0.02).
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Embedding):
                nn.init.normal_(m.weight, std=0.02)
            elif isinstance(m, nn.LayerNorm) and m.elementwise_affine:
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        # adaLN-Zero (DiT): modulations start at 0 (gates closed, LN unscaled), so with the
        # cross-attention output projections also at 0 every block is the identity at init; the
        # heads start at 0 as DiT's final layer. Their gradients are non-zero from the first step
        # (the heads' inputs are not 0), then open the gates.
        for block in self.blocks:
            nn.init.zeros_(block.modulation.weight)
            nn.init.zeros_(block.modulation.bias)
            nn.init.zeros_(block.cross.proj.weight)
        nn.init.zeros_(self.final_modulation.weight)
        nn.init.zeros_(self.final_modulation.bias)
        heads = [self.head_action] + ([self.head_visual] if self.config.has_visual else [])
        for head in heads:
            nn.init.zeros_(head.weight)

    # -- context

    def precompute_context(self, hidden: torch.Tensor, mask: torch.Tensor) -> ContextKV:
        """Every layer's cross-attention keys/values of ``hidden [B, L_c, D_c]`` with key-padding
        ``mask [B, L_c]`` bool (True = real token). Compute once per proposal, pass to every
        :meth:`forward` of it."""
        check_context(hidden, mask, self.config.context_dim)
        context = self.context_norm(hidden)  # [B, L_c, D_c]
        kv = [block.cross.keys_values(context) for block in self.blocks]
        return ContextKV(keys=tuple(k for k, _ in kv), values=tuple(v for _, v in kv), mask=mask[:, None, None, :])

    # -- forward

    def _check_inputs(self, actions, latents, s, context) -> tuple[int, bool]:
        cfg = self.config
        T, V, K = cfg.horizon, cfg.num_views, cfg.latent_tokens
        if not isinstance(actions, torch.Tensor) or not actions.is_floating_point():
            raise TypeError(f"actions: expected a floating-point torch.Tensor [B, {T}, {cfg.action_dim}], "
                            f"got {getattr(actions, 'dtype', type(actions).__name__)}")
        if actions.ndim != 3 or actions.shape[1:] != (T, cfg.action_dim):
            raise ValueError(f"actions: expected shape [B, {T}, {cfg.action_dim}] (horizon T={T}, action_dim="
                             f"{cfg.action_dim}), got {list(actions.shape)}")
        B = actions.shape[0]
        if latents is None:
            if cfg.variant == "joint":
                raise ValueError("latents: the 'joint' variant needs latents [B, T, V, K, d_v] (its action "
                                 "outputs depend on the visual positions), got None")
        else:
            if not cfg.has_visual:
                raise ValueError("latents: the 'action_only' variant has no visual positions; pass latents=None")
            shape = [B, T, V, K, cfg.latent_dim]
            if not isinstance(latents, torch.Tensor) or not latents.is_floating_point():
                raise TypeError(f"latents: expected a floating-point torch.Tensor {shape}, "
                                f"got {getattr(latents, 'dtype', type(latents).__name__)}")
            if list(latents.shape) != shape:
                raise ValueError(f"latents: expected shape {shape} = [B, T, V, K, d_v], got {list(latents.shape)}")
        if not isinstance(s, torch.Tensor) or s.shape != (B,) or not s.is_floating_point():
            got = f"{s.dtype} {list(s.shape)}" if isinstance(s, torch.Tensor) else type(s).__name__
            raise ValueError(f"s: expected a floating-point flow-time tensor [{B}], got {got}")
        if not isinstance(context, ContextKV):
            raise TypeError(f"context: expected a ContextKV (from precompute_context), got {type(context).__name__}")
        if context.batch_size != B or len(context.keys) != len(self.blocks):
            raise ValueError(f"context: expected keys/values for batch {B} and {len(self.blocks)} layers, got batch "
                             f"{context.batch_size} and {len(context.keys)} layers")
        return B, latents is not None

    def position_embedding(self, layout: PositionLayout) -> torch.Tensor:
        """``[L, W]``: modality + transition embeddings, plus view + slot embeddings at visual positions."""
        e = self.modality_embed(layout.modality) + self.transition_embed(layout.transition)
        if self.config.has_visual and bool(layout.is_visual.any()):
            visual = layout.is_visual[:, None]
            e = e + torch.where(visual, self.view_embed(layout.view.clamp(min=0))
                                + self.slot_embed(layout.slot.clamp(min=0)), 0.0)
        return e

    def forward(self, actions: torch.Tensor, latents: torch.Tensor | None, s: torch.Tensor,
                context: ContextKV) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Velocities ``(v_a [B, T, d_a], v_v [B, T, V, K, d_v] or None)``; see the module docstring."""
        B, full = self._check_inputs(actions, latents, s, context)
        cfg = self.config
        T, V, K = cfg.horizon, cfg.num_views, cfg.latent_tokens
        prefix = "" if full else "action_"
        layout, mask = self._layout(prefix), getattr(self, f"_{prefix}mask")

        x = self.action_in(actions)  # [B, T, W]
        S = cfg.visual_slots
        if full:  # G consecutive latents per position: [B, T, V, K, d] -> [B, T, V, K/G, G*d]
            z = self.latent_in(latents.reshape(B, T, V, S, -1)).flatten(2, 3)  # [B, T, V*K/G, W], view-major
            x = torch.cat([x[:, :, None], z], dim=2).flatten(1, 2)  # [B, T*(1+V*K), W], the layout order
        x = x + self.position_embedding(layout)  # [B, L, W]
        c = F.silu(self.time_mlp(flow_time_embedding(s, cfg.time_dim)))  # [B, W]
        for block, k, v in zip(self.blocks, context.keys, context.values):
            x = block(x, c, mask, k, v, context.mask)
        shift, scale = self.final_modulation(c).chunk(2, dim=-1)
        h = _modulate(self.final_norm(x), shift, scale)  # [B, L, W]
        if not full:
            return self.head_action(h), None
        h = h.view(B, T, 1 + V * S, -1)
        v_a = self.head_action(h[:, :, 0])  # [B, T, d_a]
        v_v = self.head_visual(h[:, :, 1:]).reshape(B, T, V, K, cfg.latent_dim)  # [B, T, V, K, d_v]
        return v_a, v_v


# ----------------------------------------------------------------------------------------------
# checkpoints


def save_flow(path: str | os.PathLike, model: FlowTransformer) -> tuple[Path, Path]:
    """Write ``<path>.safetensors`` (weights) and ``<path>.json`` (config + fingerprint), atomically.

    ``path`` is given without extension; returns the two file paths."""
    if not isinstance(model, FlowTransformer):
        raise TypeError(f"model: expected a FlowTransformer, got {type(model).__name__}")
    return save_checkpoint(path, model, format=FLOW_FORMAT)


def load_flow(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> FlowTransformer:
    """Load a model written by :func:`save_flow` (``path`` with or without extension)."""
    return load_checkpoint(path, lambda cfg: FlowTransformer(FlowConfig.from_dict(cfg)), owner="load_flow",
                           writer="save_flow", format=FLOW_FORMAT, map_location=map_location)


def flow_fingerprint(model: FlowTransformer) -> str:
    """A short hex digest of the config and every saved tensor (names, dtypes, shapes, bytes)."""
    return fingerprint(model)

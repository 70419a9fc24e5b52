"""Visual codec of PACT-WAM: a TiTok-style continuous 1-D VAE (K latents x 16 channels per image).

Image convention (used everywhere in this module): images are ``[B, 3, H, W]`` with ``H == W ==
config.image_size``, either ``uint8`` in ``[0, 255]`` or floating point in ``[0, 1]``. Decoded
images are float32 ``[B, 3, H, W]`` in ``[0, 1]``. Latents are ``[B, K, d_v]`` (``K =
latent_tokens``, ``d_v = latent_dim = 16``); the deterministic encoding is the posterior mean.

Architecture (TiTok, Yu et al. 2024, "An Image is Worth 32 Tokens"; parameter layout mirrors the
public ``titok_ll32_vae_c16`` checkpoint so that ``codec_titok.py`` can load it):

    encoder:  patches -> [cls, G*G patch tokens, K latent tokens] -> ViT -> latent tokens
              -> LayerNorm -> Linear(width, 2*d_v) -> (mean, logvar)
    decoder:  latents -> Linear(d_v, dec_width) -> [cls, G*G mask tokens, K latents] -> ViT
              -> mask-token outputs -> LayerNorm -> Linear(dec_width, p*p*3) -> pixel patches
              -> 3x3 conv -> image

``G = image_size // patch_size``. The blocks are pre-LN transformer blocks (``ln_1``, fused
``qkv``, ``proj``, ``ln_2``, ``mlp.c_fc``, GELU, ``mlp.c_proj``), as CLIP/TiTok.

Local token mixing (``CodecConfig.local_mixing``, on in the ``tiny`` preset, off in ``paper`` and
in everything loaded from TiTok): two extra learned per-channel mixing tensors,
``encoder.latent_mixing [K, G*G, W]`` and ``decoder.mask_mixing [G*G, K, W_dec]``. Before
``ln_pre``, channel c of latent token k adds ``sum_p latent_mixing[k, p, c] * patch_embedding[p, c]``
and channel c of mask token p adds ``sum_k mask_mixing[p, k, c] * decoder_embed(z)[k, c]``. Both
start as normalised Gaussian weights between the patch grid and an r x c arrangement of the K
latents (``locality_weights``), each channel centred at its own jittered sub-position of the
latent's cell, so at initialisation the codec is a local-pooling autoencoder and
the latents carry image content from the first step. Without it a 1-D tokenizer first settles on
the dataset-mean image: the K latent queries see only the global average of the patches and the
identical mask tokens only a position-independent mix of the latents; position-specific routing has
to be learned through attention, a second-order effect. Measured on transfer_cube clean (3 cameras,
96 px, K = 32, batch 32, held-out PSNR): without mixing, 16.0 dB after 200-500 steps, with a decoder
that ignores its latents; at step 500 with the unit-gain init below, 21.1 dB with one mixing
weight shared by all channels and 22.4 dB with the per-channel jittered weights. The tensors are ordinary
parameters: attention can still move any information into any latent, and the latents stay a 1-D
sequence.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pact_rl.modules.checkpoint import fingerprint, load_checkpoint, save_checkpoint

__all__ = [
    "CodecConfig",
    "TiTokVAE",
    "CodecEncoder",
    "CodecDecoder",
    "save_codec",
    "load_codec",
    "codec_fingerprint",
    "PosteriorMean",
    "open_latent_cache",
    "locality_weights",
    "latent_grid",
]


INIT_LOGVAR = -8.0  # initial posterior log-variance (see TiTokVAE.__init__)
CODEC_FORMAT = "pact_rl.codec/1"

# ----------------------------------------------------------------------------------------------
# config


@dataclass(frozen=True)
class CodecConfig:
    """Hyper-parameters of :class:`TiTokVAE`; validated on construction.

    Presets: ``CodecConfig.tiny()`` (96 px, trains on a 2-core CPU) and ``CodecConfig.paper()``
    (256 px, TiTok-LL-32 VAE: ViT-L encoder and decoder). Both take field overrides, e.g.
    ``CodecConfig.tiny(latent_tokens=64)`` for the capacity variant.
    """

    image_size: int = 96
    patch_size: int = 8
    width: int = 128  # encoder width
    depth: int = 4  # encoder blocks
    heads: int = 4  # encoder attention heads
    decoder_width: int = 128
    decoder_depth: int = 4
    decoder_heads: int = 4
    latent_tokens: int = 32  # K (64 = capacity variant)
    latent_dim: int = 16  # d_v, channels per latent token
    mlp_ratio: float = 4.0
    local_mixing: bool = False  # the locality-initialised token-mixing shortcut (module docstring)
    local_mixing_sigma: float = 0.35  # its initial Gaussian width, in latent-grid cells
    local_mixing_jitter: float = 1.0  # spread of the per-channel centre offsets at init, in cells

    # Hashed by the checkpoint fingerprint even at their defaults: the fields every checkpoint had
    # when the fingerprint hashed the whole config (schema 1), so those fingerprints keep their
    # value. Do not extend: a field added later is hashed only when it leaves its default
    # (modules/checkpoint.py), so checkpoints written before it still load.
    FINGERPRINT_BASE_FIELDS: ClassVar[frozenset[str]] = frozenset((
        "image_size", "patch_size", "width", "depth", "heads", "decoder_width", "decoder_depth", "decoder_heads",
        "latent_tokens", "latent_dim", "mlp_ratio", "local_mixing", "local_mixing_sigma", "local_mixing_jitter"))

    def __post_init__(self) -> None:
        ints = ("image_size", "patch_size", "width", "depth", "heads", "decoder_width",
                "decoder_depth", "decoder_heads", "latent_tokens", "latent_dim")
        for name in ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"CodecConfig.{name}: expected an int, got {value!r} ({type(value).__name__})")
            if value < 1:
                raise ValueError(f"CodecConfig.{name}: expected a positive int, got {value}")
        if not isinstance(self.local_mixing, bool):
            raise TypeError(f"CodecConfig.local_mixing: expected a bool, got {self.local_mixing!r}")
        sigma = self.local_mixing_sigma
        if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not math.isfinite(sigma) or sigma <= 0:
            raise ValueError(f"CodecConfig.local_mixing_sigma: expected a finite number > 0, got {sigma!r}")
        jitter = self.local_mixing_jitter
        if isinstance(jitter, bool) or not isinstance(jitter, (int, float)) or not math.isfinite(jitter) or jitter < 0:
            raise ValueError(f"CodecConfig.local_mixing_jitter: expected a finite number >= 0, got {jitter!r}")
        ratio = self.mlp_ratio
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not math.isfinite(ratio) or ratio <= 0:
            raise ValueError(f"CodecConfig.mlp_ratio: expected a finite number > 0, got {ratio!r}")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"CodecConfig.image_size: expected a multiple of patch_size={self.patch_size}, got {self.image_size}")
        if self.width % self.heads:
            raise ValueError(f"CodecConfig.width: expected a multiple of heads={self.heads}, got {self.width}")
        if self.decoder_width % self.decoder_heads:
            raise ValueError(f"CodecConfig.decoder_width: expected a multiple of decoder_heads="
                             f"{self.decoder_heads}, got {self.decoder_width}")

    @property
    def grid_size(self) -> int:
        return self.image_size // self.patch_size

    @classmethod
    def tiny(cls, **overrides) -> "CodecConfig":
        return cls(**{**dict(image_size=96, patch_size=8, width=128, depth=4, heads=4, decoder_width=128,
                             decoder_depth=4, decoder_heads=4, local_mixing=True), **overrides})

    @classmethod
    def paper(cls, **overrides) -> "CodecConfig":
        # configs/infer/TiTok/titok_ll32_vae_c16.yaml: vit_{enc,dec}_model_size "large" (width 1024,
        # 24 layers, 16 heads), patch 16, crop 256, 32 latent tokens, token_size 16, mlp_ratio 4.
        return cls(**{**dict(image_size=256, patch_size=16, width=1024, depth=24, heads=16, decoder_width=1024,
                             decoder_depth=24, decoder_heads=16, latent_tokens=32, latent_dim=16,
                             mlp_ratio=4.0), **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "CodecConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"CodecConfig: unknown fields {unknown}; expected a subset of {sorted(known)}")
        return cls(**data)


# ----------------------------------------------------------------------------------------------
# transformer


class Attention(nn.Module):
    """Multi-head self-attention; ``qkv`` rows are [q; k; v], heads contiguous (as nn.MultiheadAttention)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, L, D = x.shape
        q, k, v = self.qkv(x).view(B, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)  # 3x [B, h, L, hd]
        y = F.scaled_dot_product_attention(q, k, v)  # [B, h, L, hd]
        return self.proj(y.transpose(1, 2).reshape(B, L, D))


class MLP(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.c_fc = nn.Linear(dim, hidden)
        self.gelu = nn.GELU()
        self.c_proj = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.c_proj(self.gelu(self.c_fc(x)))


class Block(nn.Module):
    """Pre-LN transformer block: x + attn(ln_1(x)), then x + mlp(ln_2(x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.ln_1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.ln_2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


def latent_grid(K: int) -> tuple[int, int]:
    """The r x c arrangement of K latents used by :func:`locality_weights`: r = the largest divisor
    of K not above sqrt(K) (K=32 -> 4 x 8, K=64 -> 8 x 8)."""
    r = max(d for d in range(1, math.isqrt(K) + 1) if K % d == 0)
    return r, K // r


def locality_weights(grid: int, latents: int, sigma: float, dim: int,
                     offsets: torch.Tensor | None = None) -> torch.Tensor:
    """Gaussian affinities ``[grid*grid, latents]`` between the patch grid (row-major) and the
    latents laid out on :func:`latent_grid`, both over the unit square, normalised to sum to 1 over
    ``dim`` (0: each latent's weights over the patches; 1: each patch's weights over the latents).
    Distances are in latent-grid cells, ``sigma`` is the Gaussian width in cells.

    ``offsets [C, 2]`` (in cells, (row, col)) gives one affinity map per channel, each latent's
    centre shifted by that channel's offset: ``[grid*grid, latents, C]``."""
    r, c = latent_grid(latents)
    centers = lambda n: (torch.arange(n, dtype=torch.float64) + 0.5) / n  # noqa: E731
    py, px = torch.meshgrid(centers(grid), centers(grid), indexing="ij")
    ly, lx = torch.meshgrid(centers(r), centers(c), indexing="ij")
    dy = (py.reshape(-1, 1) - ly.reshape(1, -1)) * r  # [P, K] in cells
    dx = (px.reshape(-1, 1) - lx.reshape(1, -1)) * c
    if offsets is not None:
        off = offsets.to(torch.float64)
        dy, dx = dy[..., None] - off[:, 0], dx[..., None] - off[:, 1]  # [P, K, C]
    return torch.softmax(-(dy ** 2 + dx ** 2) / (2 * sigma ** 2), dim=dim).float()  # no 0/0 for small sigma


def _mixing_init(cfg: "CodecConfig", channels: int, dim: int) -> torch.Tensor:
    """The local-mixing matrix at init: ``[G*G, K, channels]``, each channel's latent centres
    jittered uniformly within +-jitter/2 cells (a different sub-position of the cell per channel,
    so the pooled channels keep where in the cell the content was, as a conv kernel's taps do)."""
    offsets = (torch.rand(channels, 2) - 0.5) * cfg.local_mixing_jitter
    return locality_weights(cfg.grid_size, cfg.latent_tokens, cfg.local_mixing_sigma, dim, offsets)


def _embedding(*shape: int) -> nn.Parameter:
    # TiTok's init for learned tokens/embeddings: N(0, width^-1/2)
    return nn.Parameter(shape[-1] ** -0.5 * torch.randn(*shape))


class Encoder(nn.Module):
    """ViT over patches with K learnable latent tokens appended; returns (latent head output, patch tokens)."""

    def __init__(self, cfg: CodecConfig):
        super().__init__()
        W, G, K = cfg.width, cfg.grid_size, cfg.latent_tokens
        self.patch_embed = nn.Conv2d(3, W, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.class_embedding = _embedding(1, W)
        self.positional_embedding = _embedding(G * G + 1, W)  # cls + patches
        self.latent_tokens = _embedding(K, W)  # the K learnable queries
        self.latent_token_positional_embedding = _embedding(K, W)
        self.ln_pre = nn.LayerNorm(W)
        self.blocks = nn.ModuleList(Block(W, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.ln_post = nn.LayerNorm(W)
        self.head = nn.Linear(W, 2 * cfg.latent_dim)  # -> [mean | logvar]
        self.latent_mixing = None  # [K, G*G, W]: per channel, sums to 1 over the patches at init (local_mixing)
        if cfg.local_mixing:
            self.latent_mixing = nn.Parameter(_mixing_init(cfg, W, dim=0).permute(1, 0, 2).contiguous())

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B = x.shape[0]
        x = self.patch_embed(x).flatten(2).transpose(1, 2)  # [B, G*G, W]
        z = (self.latent_tokens + self.latent_token_positional_embedding).expand(B, -1, -1).to(x.dtype)
        if self.latent_mixing is not None:
            z = z + torch.einsum("kpc,bpc->bkc", self.latent_mixing.to(x.dtype), x)  # each latent pools its region
        x = torch.cat([self.class_embedding.expand(B, -1, -1).to(x.dtype), x], dim=1)  # [B, 1+G*G, W]
        x = x + self.positional_embedding.to(x.dtype)
        x = torch.cat([x, z], dim=1)  # [B, 1+G*G+K, W]
        x = self.ln_pre(x)
        for block in self.blocks:
            x = block(x)
        K = self.latent_tokens.shape[0]
        patches = x[:, 1:-K]  # [B, G*G, W]
        return self.head(self.ln_post(x[:, -K:])), patches  # [B, K, 2*d_v], [B, G*G, W]


class Decoder(nn.Module):
    """K latents + G*G mask tokens -> ViT -> pixels."""

    def __init__(self, cfg: CodecConfig):
        super().__init__()
        W, G, K, p = cfg.decoder_width, cfg.grid_size, cfg.latent_tokens, cfg.patch_size
        self.grid, self.patch = G, p
        self.decoder_embed = nn.Linear(cfg.latent_dim, W)
        self.class_embedding = _embedding(1, W)
        self.positional_embedding = _embedding(G * G + 1, W)  # cls + mask tokens
        self.mask_token = _embedding(1, 1, W)
        self.latent_token_positional_embedding = _embedding(K, W)
        self.ln_pre = nn.LayerNorm(W)
        self.blocks = nn.ModuleList(Block(W, cfg.decoder_heads, cfg.mlp_ratio) for _ in range(cfg.decoder_depth))
        self.ln_post = nn.LayerNorm(W)
        self.pixel_head = nn.Linear(W, p * p * 3)  # token -> one patch, channels ordered (p1, p2, c)
        self.conv_out = nn.Conv2d(3, 3, kernel_size=3, padding=1)  # small smoothing head across patch seams
        self.mask_mixing = None  # [G*G, K, W]: per channel, sums to 1 over the latents at init (local_mixing)
        if cfg.local_mixing:
            self.mask_mixing = nn.Parameter(_mixing_init(cfg, W, dim=1))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        B, G, p = z.shape[0], self.grid, self.patch
        e = self.decoder_embed(z)  # [B, K, W]
        latents = e + self.latent_token_positional_embedding.to(z.dtype)
        cls = self.class_embedding[None] + self.positional_embedding[:1]  # [1, 1, W]
        mask = self.mask_token + self.positional_embedding[1:]  # [1, G*G, W]
        cls, mask = cls.expand(B, -1, -1).to(z.dtype), mask.expand(B, -1, -1).to(z.dtype)
        if self.mask_mixing is not None:  # each mask token adds a mix of the latents near it
            mask = mask + torch.einsum("pkc,bkc->bpc", self.mask_mixing.to(e.dtype), e)
        x = self.ln_pre(torch.cat([cls, mask, latents], dim=1))  # [B, 1+G*G+K, W]
        for block in self.blocks:
            x = block(x)
        x = self.pixel_head(self.ln_post(x[:, 1:1 + G * G]))  # [B, G*G, p*p*3]
        x = x.view(B, G, G, p, p, 3).permute(0, 5, 1, 3, 2, 4).reshape(B, 3, G * p, G * p)  # [B, 3, H, W]
        return self.conv_out(x)


# ----------------------------------------------------------------------------------------------
# the VAE


def _check_images(images: torch.Tensor, cfg: CodecConfig) -> torch.Tensor:
    """Validate [B, 3, S, S] uint8 / float images and return float in [0, 1] (no copy for float)."""
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"images: expected a torch.Tensor [B, 3, H, W], got {type(images).__name__}")
    S = cfg.image_size
    if images.ndim != 4 or images.shape[1] != 3 or images.shape[2:] != (S, S):
        raise ValueError(f"images: expected shape [B, 3, {S}, {S}], got {list(images.shape)}")
    if images.dtype == torch.uint8:
        return images.float() / 255.0
    if not images.is_floating_point():
        raise TypeError(f"images: expected uint8 in [0, 255] or float in [0, 1], got dtype {images.dtype}")
    return images


def _check_latents(latents: torch.Tensor, cfg: CodecConfig) -> None:
    if not isinstance(latents, torch.Tensor):
        raise TypeError(f"latents: expected a torch.Tensor [B, K, d_v], got {type(latents).__name__}")
    K, d = cfg.latent_tokens, cfg.latent_dim
    if latents.ndim != 3 or latents.shape[1:] != (K, d):
        raise ValueError(f"latents: expected shape [B, {K}, {d}], got {list(latents.shape)}")
    if not latents.is_floating_point():
        raise TypeError(f"latents: expected a floating-point tensor, got dtype {latents.dtype}")


class TiTokVAE(nn.Module):
    """Continuous 1-D TiTok VAE: image [B, 3, H, W] <-> latents [B, K, d_v] (see the module docstring)."""

    def __init__(self, config: CodecConfig | None = None):
        super().__init__()
        if config is None:
            config = CodecConfig.tiny()
        if not isinstance(config, CodecConfig):
            raise TypeError(f"config: expected a CodecConfig, got {type(config).__name__}")
        self.config = config
        self.encoder = Encoder(config)
        self.decoder = Decoder(config)
        self.apply(self._init_weights)
        # Zero-inits (DiT/GPT-2 style residual identity): each block's output projections start at 0,
        # so every block is the identity at init and the signal path is embed -> ln -> head; this
        # keeps deep stacks (24 blocks in the paper preset) stable at the start of training. The
        # gradients to these weights are non-zero (their inputs are not), so they train at once.
        for block in (*self.encoder.blocks, *self.decoder.blocks):
            nn.init.zeros_(block.attn.proj.weight)
            nn.init.zeros_(block.mlp.c_proj.weight)
        # Posterior std starts small (logvar bias -8, std ~0.02): with logvar ~0 at init the sampled
        # latent is unit noise around a mean of std ~0.2, the decoder sees no signal and settles on the
        # dataset-mean image (observed: 16 dB after 850 steps on transfer_cube). The KL term (tiny
        # weight) is free to raise the std later.
        # Unit-gain init (std fan_in^-1/2 instead of 0.02) of the four projections between pixels,
        # tokens and latents, and an identity conv_out: with 0.02 each of them scales the image
        # content on its way to the latents and back by ~0.1-0.3, the content drowns in the
        # positional embeddings at each LayerNorm and the decoder starts blind to its latents.
        for layer in (self.encoder.patch_embed, self.encoder.head, self.decoder.decoder_embed,
                      self.decoder.pixel_head):
            nn.init.normal_(layer.weight, std=layer.weight[0].numel() ** -0.5)
        with torch.no_grad():
            self.decoder.conv_out.weight.zero_()
            self.decoder.conv_out.weight[torch.arange(3), torch.arange(3), 1, 1] = 1.0
            self.encoder.head.bias[config.latent_dim:] = INIT_LOGVAR

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        # TiTok's init: truncated normal(0.02) for linear/conv weights, zero biases, unit LayerNorm.
        if isinstance(module, (nn.Linear, nn.Conv2d)):
            nn.init.trunc_normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    def _run_encoder(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = _check_images(images, self.config)
        return self.encoder(x.to(self.encoder.patch_embed.weight.dtype))  # no-op for fp32 weights / autocast

    def encode(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """images [B, 3, H, W] -> (mean [B, K, d_v], logvar [B, K, d_v]), float32.

        logvar is clamped to [-30, 20] (as TiTok's DiagonalGaussianDistribution)."""
        moments, _ = self._run_encoder(images)
        mean, logvar = moments.float().chunk(2, dim=-1)  # first d_v channels: mean, last d_v: logvar
        return mean, logvar.clamp(-30.0, 20.0)

    def patch_grid(self, images: torch.Tensor) -> torch.Tensor:
        """images [B, 3, H, W] -> the encoder's final patch tokens as a grid [B, width, H/p, W/p].

        Each token is layer-normalised without affine parameters (the encoder's ``ln_post`` is
        trained for the latent tokens only), so the grid has a stable per-token scale."""
        _, patches = self._run_encoder(images)  # [B, G*G, W]
        B, _, W = patches.shape
        G = self.config.grid_size
        patches = F.layer_norm(patches.float(), (W,))
        return patches.transpose(1, 2).reshape(B, W, G, G)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """latents [B, K, d_v] -> images float32 [B, 3, H, W] in [0, 1].

        The clamp to [0, 1] is straight-through: the values are clamped, the gradient is the
        identity's, so out-of-range pixels still receive a reconstruction gradient."""
        _check_latents(latents, self.config)
        x = self.decoder(latents.to(self.decoder.decoder_embed.weight.dtype)).float()
        return x + (x.clamp(0.0, 1.0) - x).detach()

    @staticmethod
    def kl(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
        """KL(N(mean, exp(logvar)) || N(0, I)) per image, summed over [K, d_v] -> [B] (as TiTok)."""
        return 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).flatten(1).sum(1)

    def forward(self, images: torch.Tensor, sample: bool = True) -> dict[str, torch.Tensor]:
        """images -> dict(recon [B, 3, H, W] in [0, 1], mean, logvar [B, K, d_v]).

        ``sample=True`` decodes a reparameterised sample ``mean + exp(logvar / 2) * eps``;
        ``sample=False`` decodes the posterior mean (deterministic)."""
        mean, logvar = self.encode(images)
        z = mean + torch.exp(0.5 * logvar) * torch.randn_like(mean) if sample else mean
        return {"recon": self.decode(z), "mean": mean, "logvar": logvar}


# ----------------------------------------------------------------------------------------------
# TensorDict modules


def _check_codec(codec) -> "TiTokVAE":
    if not isinstance(codec, TiTokVAE):
        raise TypeError(f"codec: expected a TiTokVAE, got {type(codec).__name__}")
    return codec


def _check_cameras(cameras: Sequence[str]) -> tuple[str, ...]:
    if isinstance(cameras, str):
        cameras = (cameras,)
    cameras = tuple(cameras)
    if not cameras or not all(isinstance(c, str) and c for c in cameras):
        raise ValueError(f"cameras: expected a non-empty sequence of camera names, got {cameras!r}")
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras: expected distinct names, got {cameras!r}")
    return cameras


def _prefix(prefix, name: str) -> tuple[str, ...]:
    prefix = (prefix,) if isinstance(prefix, str) else tuple(prefix)
    if not prefix or not all(isinstance(p, str) and p for p in prefix):
        raise ValueError(f"{name}: expected a non-empty key prefix of strings, got {prefix!r}")
    return prefix


def _run_cameras(fn, tensors: list[torch.Tensor], trailing: int, what: str, keys) -> list[torch.Tensor]:
    """Flatten leading dims of each camera's tensor, run all cameras in one batch (shared weights), split."""
    lead = tensors[0].shape[:-trailing]
    for t, key in zip(tensors, keys):
        if t.ndim < trailing or t.shape[:-trailing] != lead:
            raise ValueError(f"{key}: expected {what} with leading dims {list(lead)}, got shape {list(t.shape)}")
    n = math.prod(lead)
    flat = torch.cat([t.reshape(n, *t.shape[-trailing:]) for t in tensors], dim=0)
    out = fn(flat)
    return [o.reshape(*lead, *o.shape[1:]) for o in out.split(n, dim=0)]


class CodecEncoder(TensorDictModuleBase):
    """Encodes camera images to codec latents (posterior mean) in a TensorDict.

    Key contract, for each camera ``cam``:
        reads  ``("observation", "image", cam)``  uint8 ``[*lead, 3, H, W]`` (or float in [0, 1])
        writes ``("latents", cam)``               float32 ``[*lead, K, d_v]``
    ``*lead`` are arbitrary leading batch dims (e.g. ``[B, T]``); all cameras go through the same
    codec weights in one batched pass. ``in_prefix`` / ``out_prefix`` move the keys (e.g.
    ``in_prefix=("history", "image")`` encodes a history buffer).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from pact_rl.modules.codec import CodecConfig, TiTokVAE, CodecEncoder
        >>> codec = TiTokVAE(CodecConfig.tiny())
        >>> enc = CodecEncoder(codec, cameras=("top", "left_wrist"))
        >>> td = TensorDict({"observation": {"image": {
        ...     "top": torch.zeros(2, 4, 3, 96, 96, dtype=torch.uint8),
        ...     "left_wrist": torch.zeros(2, 4, 3, 96, 96, dtype=torch.uint8)}}}, batch_size=[2, 4])
        >>> enc(td)["latents", "top"].shape
        torch.Size([2, 4, 32, 16])
    """

    def __init__(self, codec: TiTokVAE, cameras: Sequence[str], *,
                 in_prefix: tuple[str, ...] = ("observation", "image"), out_prefix: tuple[str, ...] = ("latents",)):
        super().__init__()
        self.codec, self.cameras = _check_codec(codec), _check_cameras(cameras)
        self.in_keys = [(*_prefix(in_prefix, "in_prefix"), c) for c in self.cameras]
        self.out_keys = [(*_prefix(out_prefix, "out_prefix"), c) for c in self.cameras]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        images = [tensordict.get(k) for k in self.in_keys]
        latents = _run_cameras(lambda x: self.codec.encode(x)[0], images, 3, "images [..., 3, H, W]", self.in_keys)
        for key, z in zip(self.out_keys, latents):
            tensordict.set(key, z)
        return tensordict


class CodecDecoder(TensorDictModuleBase):
    """Decodes codec latents to images in a TensorDict.

    Key contract, for each camera ``cam``:
        reads  ``("latents", cam)``         float ``[*lead, K, d_v]``
        writes ``("reconstruction", cam)``  float32 ``[*lead, 3, H, W]`` in [0, 1]
    ``in_prefix`` / ``out_prefix`` move the keys: the world model's previews are
    ``CodecDecoder(codec, cams, in_prefix=("forecast", "latents"), out_prefix=("forecast", "image"))``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from pact_rl.modules.codec import CodecConfig, TiTokVAE, CodecDecoder
        >>> codec = TiTokVAE(CodecConfig.tiny())
        >>> dec = CodecDecoder(codec, cameras=("top",))
        >>> td = TensorDict({"latents": {"top": torch.zeros(2, 4, 32, 16)}}, batch_size=[2, 4])
        >>> dec(td)["reconstruction", "top"].shape
        torch.Size([2, 4, 3, 96, 96])
    """

    def __init__(self, codec: TiTokVAE, cameras: Sequence[str], *,
                 in_prefix: tuple[str, ...] = ("latents",), out_prefix: tuple[str, ...] = ("reconstruction",)):
        super().__init__()
        self.codec, self.cameras = _check_codec(codec), _check_cameras(cameras)
        self.in_keys = [(*_prefix(in_prefix, "in_prefix"), c) for c in self.cameras]
        self.out_keys = [(*_prefix(out_prefix, "out_prefix"), c) for c in self.cameras]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latents = [tensordict.get(k) for k in self.in_keys]
        images = _run_cameras(self.codec.decode, latents, 2, "latents [..., K, d_v]", self.in_keys)
        for key, x in zip(self.out_keys, images):
            tensordict.set(key, x)
        return tensordict


# ----------------------------------------------------------------------------------------------
# checkpoints


def save_codec(path: str | os.PathLike, model: TiTokVAE) -> tuple[Path, Path]:
    """Write ``<path>.safetensors`` (weights) and ``<path>.json`` (config + fingerprint), atomically.

    ``path`` is given without extension; returns the two file paths."""
    if not isinstance(model, TiTokVAE):
        raise TypeError(f"model: expected a TiTokVAE, got {type(model).__name__}")
    return save_checkpoint(path, model, format=CODEC_FORMAT)


def load_codec(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> TiTokVAE:
    """Load a codec written by :func:`save_codec` (``path`` with or without extension)."""
    return load_checkpoint(path, lambda cfg: TiTokVAE(CodecConfig.from_dict(cfg)), owner="load_codec",
                           writer="save_codec", format=CODEC_FORMAT, map_location=map_location)


def codec_fingerprint(model: TiTokVAE) -> str:
    """A short hex digest of the config and every parameter/buffer (names, dtypes, shapes, bytes)."""
    return fingerprint(_check_codec(model))


# ----------------------------------------------------------------------------------------------
# latent cache (the world model's visual targets)


class PosteriorMean(nn.Module):
    """The codec's deterministic encoding as a plain module: uint8 images ``[B, 3, H, W]`` ->
    posterior means ``[B, K, d_v]`` float32. The encoder interface of
    :meth:`pact_rl.data.cache.FeatureCache.open_or_build`; its ``state_dict`` is the codec's, so
    the cache is keyed by the codec weights."""

    def __init__(self, codec: TiTokVAE):
        super().__init__()
        self.codec = _check_codec(codec)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.codec.encode(images)[0]


def open_latent_cache(dataset, codec: TiTokVAE, *, cameras: Sequence[str] | None = None,
                      cache_root=None, batch_size: int = 64, progress: bool = False):
    """The memory-mapped cache of ``codec``'s posterior means over every frame of ``dataset``
    (built on first use), keyed by the codec's weights and config and by the dataset.

    Returns a :class:`pact_rl.data.cache.FeatureCache` with feature shape ``[K, d_v]`` per camera;
    ``cache.meta["config"]["codec_fingerprint"]`` is :func:`codec_fingerprint` of the codec, the hash that
    models trained on these latents record."""
    from pact_rl.data.cache import FeatureCache

    codec = _check_codec(codec)
    if dataset.features:
        sizes = {tuple(f["shape"][:2]) for k, f in dataset.features.items()
                 if k.startswith("observation.images.")}
        S = codec.config.image_size
        if sizes and sizes != {(S, S)}:
            raise ValueError(f"dataset images: expected {S}x{S} frames for this codec "
                             f"(config.image_size={S}), the dataset at {dataset.root} has {sorted(sizes)}")
    return FeatureCache.open_or_build(
        dataset, PosteriorMean(codec), config={"codec_fingerprint": codec_fingerprint(codec),
                                               "codec": codec.config.to_dict(), "output": "posterior_mean"},
        name="codec-latents", cache_root=cache_root, cameras=cameras, batch_size=batch_size,
        progress=progress)

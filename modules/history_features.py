"""Frozen patch-feature backends of the hierarchical history encoder.

A backend maps camera images to a square grid of patch features and is never trained:

    images  uint8 ``[B, 3, S, S]`` in [0, 255] (or float in [0, 1])  ->  features float32 ``[B, C, g, g]``

with ``S = image_size`` and ``(C, g, g) = feature_shape``. The same call is the encoder interface
of ``pact_rl.data.cache.FeatureCache`` (uint8 ``[B, 3, H, W]`` -> ``[B, *feature_shape]``), so the
features can be computed once per recorded frame and cached::

    backend = encoder.features                      # a HistoryEncoder's backend
    cache = FeatureCache.open_or_build(dataset, backend, config=backend.cache_config(), name=...)

Two backends (``HistoryEncoderConfig.features`` selects one):

* ``DINOv3Features`` -- HF transformers ``DINOv3ViTModel``; pretrained weights from a local directory
  (``from_pretrained``); the patch tokens are ``last_hidden_state[:, 1 + num_register_tokens:]``
  (after the CLS and register tokens), so DINOv3 ViT-B/16 at 256 px gives ``[B, 768, 16, 16]``.
  Inputs are normalised with the ImageNet mean/std (as DINOv3's image processor), in torch.
* ``CodecPatchFeatures`` -- the trained visual codec's encoder patch grid (``TiTokVAE.patch_grid``):
  the tiny codec gives ``[B, 128, 12, 12]`` at 96 px. The CPU default: no pretrained DINOv3 can be
  downloaded on these machines.

Both are frozen on construction (``requires_grad_(False)``) and stay in eval mode (``train()`` is a
no-op): DINOv3 randomly rescales its position coordinates in training mode.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn

from pact_rl.modules.codec import CodecConfig, TiTokVAE

__all__ = [
    "FEATURE_BACKENDS",
    "DinoArch",
    "PatchFeatureBackend",
    "DINOv3Features",
    "CodecPatchFeatures",
    "tiny_dinov3_config",
]

FEATURE_BACKENDS = ("codec", "dinov3")


@dataclass(frozen=True)
class DinoArch:
    """Size of a randomly initialised DINOv3 ViT (tests and smoke runs without a pretrained directory).

    The paper's ViT-B/16 is loaded from a local directory instead (``HistoryEncoderConfig.dinov3_path``).
    """

    patch_size: int = 8
    width: int = 64
    depth: int = 2
    heads: int = 4
    mlp: int = 128
    registers: int = 4

    def __post_init__(self) -> None:
        for name in ("patch_size", "width", "depth", "heads", "mlp"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DinoArch.{name}: expected a positive int, got {value!r}")
        if isinstance(self.registers, bool) or not isinstance(self.registers, int) or self.registers < 0:
            raise ValueError(f"DinoArch.registers: expected an int >= 0, got {self.registers!r}")
        # DINOv3's 2-D RoPE splits each head into 4 quarter-planes (sin/cos for y and x)
        if self.width % self.heads or (self.width // self.heads) % 4:
            raise ValueError(f"DinoArch.width: expected a multiple of heads={self.heads} with a head size "
                             f"divisible by 4, got {self.width}")


def tiny_dinov3_config(arch: DinoArch, image_size: int):
    """A ``transformers.DINOv3ViTConfig`` of the given size (random weights when built)."""
    from transformers import DINOv3ViTConfig

    return DINOv3ViTConfig(patch_size=arch.patch_size, hidden_size=arch.width, intermediate_size=arch.mlp,
                           num_hidden_layers=arch.depth, num_attention_heads=arch.heads,
                           num_register_tokens=arch.registers, image_size=image_size)


def _to_unit_float(images: torch.Tensor, image_size: int, name: str) -> torch.Tensor:
    """Validate ``[B, 3, S, S]`` uint8 / float images; return float32 in [0, 1]."""
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"{name}: expected images as a torch.Tensor [B, 3, {image_size}, {image_size}], "
                        f"got {type(images).__name__}")
    if images.ndim != 4 or images.shape[1] != 3 or tuple(images.shape[2:]) != (image_size, image_size):
        raise ValueError(f"{name}: expected images of shape [B, 3, {image_size}, {image_size}], "
                         f"got {list(images.shape)}")
    if images.dtype == torch.uint8:
        return images.float() / 255.0
    if not images.is_floating_point():
        raise TypeError(f"{name}: expected uint8 images in [0, 255] or float in [0, 1], got dtype {images.dtype}")
    return images.float()


class PatchFeatureBackend(nn.Module, abc.ABC):
    """Base class of the frozen backends: images ``[B, 3, S, S]`` -> features float32 ``[B, C, g, g]``.

    Subclasses set ``image_size`` (S), ``feature_dim`` (C), ``grid_size`` (g) and implement
    ``_features(x)`` on float images in [0, 1]. ``forward`` validates the input, runs without
    gradients and returns float32.
    """

    name: str = ""
    image_size: int
    feature_dim: int
    grid_size: int

    def _freeze(self) -> None:
        self.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True) -> "PatchFeatureBackend":
        """Frozen: always in eval mode, whatever ``mode`` says (so a parent's ``.train()`` cannot flip it)."""
        return super().train(False)

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """``(C, g, g)``: the shape of one image's features."""
        return (self.feature_dim, self.grid_size, self.grid_size)

    def cache_config(self) -> dict:
        """Settings that change the features but are not in the weights (for ``FeatureCache``'s fingerprint)."""
        return {"backend": self.name, "image_size": self.image_size, "feature_shape": list(self.feature_shape)}

    @abc.abstractmethod
    def _features(self, x: torch.Tensor) -> torch.Tensor:
        """Float images ``[B, 3, S, S]`` in [0, 1] -> features ``[B, C, g, g]`` (the backend's own pass)."""

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = _to_unit_float(images, self.image_size, f"{type(self).__name__}")
        with torch.no_grad():
            out = self._features(x).float()
        return out


class DINOv3Features(PatchFeatureBackend):
    """Frozen DINOv3 ViT patch grid (HF transformers ``DINOv3ViTModel``).

    Args:
        model: a ``DINOv3ViTModel`` (pretrained or random).
        image_size: S, the input side in pixels; a multiple of the patch size (256 for ViT-B/16 -> 16x16).

    ``forward``: images ``[B, 3, S, S]`` uint8 -> ImageNet mean/std normalisation -> ViT ->
    ``last_hidden_state[:, 1 + R:]`` (R register tokens; the final LayerNorm applied) -> float32
    ``[B, hidden_size, S/p, S/p]``.
    """

    name = "dinov3"

    def __init__(self, model: nn.Module, image_size: int):
        super().__init__()
        from transformers import DINOv3ViTModel
        from transformers.image_utils import IMAGENET_DEFAULT_MEAN, IMAGENET_DEFAULT_STD

        if not isinstance(model, DINOv3ViTModel):
            raise TypeError(f"model: expected a transformers DINOv3ViTModel, got {type(model).__name__}")
        cfg = model.config
        patch = cfg.patch_size if isinstance(cfg.patch_size, int) else cfg.patch_size[0]
        if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 1 or image_size % patch:
            raise ValueError(f"image_size: expected a positive multiple of the DINOv3 patch size {patch}, "
                             f"got {image_size!r}")
        self.model = model
        self.image_size = image_size
        self.feature_dim = cfg.hidden_size
        self.grid_size = image_size // patch
        self.num_prefix_tokens = 1 + cfg.num_register_tokens  # CLS + registers come before the patches
        self.register_buffer("mean", torch.tensor(IMAGENET_DEFAULT_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_DEFAULT_STD).view(1, 3, 1, 1), persistent=False)
        self._freeze()

    @classmethod
    def from_pretrained(cls, path: str, image_size: int, dtype: torch.dtype = torch.float32) -> "DINOv3Features":
        """Load pretrained DINOv3 weights from a local HF-layout directory (``config.json`` + safetensors)."""
        from transformers import DINOv3ViTModel

        return cls(DINOv3ViTModel.from_pretrained(path, dtype=dtype, local_files_only=True), image_size)

    @classmethod
    def random(cls, arch: DinoArch, image_size: int) -> "DINOv3Features":
        """A randomly initialised DINOv3 of size ``arch`` (tests; features carry no pretrained meaning)."""
        from transformers import DINOv3ViTModel

        return cls(DINOv3ViTModel(tiny_dinov3_config(arch, image_size)), image_size)

    def cache_config(self) -> dict:
        return {**super().cache_config(), "normalization": "imagenet", "tokens": "last_hidden_state[patches]"}

    def _features(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - self.mean) / self.std
        tokens = self.model(pixel_values=x).last_hidden_state[:, self.num_prefix_tokens:]  # [B, g*g, C]
        B, n, C = tokens.shape
        g = self.grid_size
        if n != g * g:
            raise RuntimeError(f"DINOv3 returned {n} patch tokens for a {g}x{g} grid; "
                               f"num_register_tokens={self.num_prefix_tokens - 1} may be wrong in its config")
        return tokens.transpose(1, 2).reshape(B, C, g, g)  # row-major patches -> [B, C, g, g]


class CodecPatchFeatures(PatchFeatureBackend):
    """Frozen patch grid of the trained visual codec's encoder (``TiTokVAE.patch_grid``).

    ``forward``: images ``[B, 3, S, S]`` -> float32 ``[B, codec width, S/p, S/p]`` (each token
    layer-normalised without affine parameters, see ``TiTokVAE.patch_grid``). The given codec is
    frozen in place (``requires_grad_(False)``, eval mode), as it is while the world model trains.
    """

    name = "codec"

    def __init__(self, codec: TiTokVAE):
        super().__init__()
        if not isinstance(codec, TiTokVAE):
            raise TypeError(f"codec: expected a TiTokVAE, got {type(codec).__name__}")
        self.codec = codec
        self.image_size = codec.config.image_size
        self.feature_dim = codec.config.width
        self.grid_size = codec.config.grid_size
        self._freeze()

    @classmethod
    def from_checkpoint(cls, path: str) -> "CodecPatchFeatures":
        """Load a codec written by ``pact_rl.modules.codec.save_codec``."""
        from pact_rl.modules.codec import load_codec

        return cls(load_codec(path))

    @classmethod
    def random(cls, image_size: int) -> "CodecPatchFeatures":
        """A randomly initialised ``CodecConfig.tiny(image_size=...)`` codec (tests only: real runs load
        the trained codec)."""
        return cls(TiTokVAE(CodecConfig.tiny(image_size=image_size)))

    def cache_config(self) -> dict:
        return {**super().cache_config(), "codec": dataclasses.asdict(self.codec.config),
                "tokens": "patch_grid"}

    def _features(self, x: torch.Tensor) -> torch.Tensor:
        return self.codec.patch_grid(x)


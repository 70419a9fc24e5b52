"""Load the public TiTok VAE checkpoint ``titok_ll32_vae_c16`` (bytedance/1d-tokenizer) into :class:`TiTokVAE`.

Local files only (``.bin``/``.pt`` via ``torch.load(weights_only=True)``, or ``.safetensors``);
nothing is downloaded. The checkpoint is ``TiTok(quantize_mode="vae", is_legacy=False)``'s state
dict; its layout (W = width, G = grid, K = latent tokens, d = token_size = 16, p = patch):

    latent_tokens                                   [K, W]
    encoder.patch_embed.{weight,bias}               [W, 3, p, p], [W]
    encoder.class_embedding                         [1, W]
    encoder.positional_embedding                    [G*G+1, W]
    encoder.latent_token_positional_embedding       [K, W]
    encoder.ln_pre / ln_post.{weight,bias}          [W]
    encoder.transformer.{i}.ln_1 / ln_2.{weight,bias}
    encoder.transformer.{i}.attn.in_proj_{weight,bias}    [3W, W], [3W]   (nn.MultiheadAttention)
    encoder.transformer.{i}.attn.out_proj.{weight,bias}   [W, W], [W]
    encoder.transformer.{i}.mlp.c_fc.{weight,bias}        [4W, W], [4W]
    encoder.transformer.{i}.mlp.c_proj.{weight,bias}      [W, 4W], [W]
    encoder.conv_out.{weight,bias}                  [2d, W, 1, 1], [2d]   (1x1 conv = linear)
    decoder.decoder_embed.{weight,bias}             [W, d], [W]
    decoder.class_embedding / positional_embedding / latent_token_positional_embedding  as encoder
    decoder.mask_token                              [1, 1, W]
    decoder.ln_pre / ln_post, decoder.transformer.{i}.*   as encoder
    decoder.ffn.0.{weight,bias}                     [p*p*3, W, 1, 1], [p*p*3]  (then (p1 p2 c) -> pixels)
    decoder.conv_out.{weight,bias}                  [3, 3, 3, 3], [3]

Their images are float in [0, 1] and their decoder output is clamped to [0, 1], as ours.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import torch

from .codec import CodecConfig, TiTokVAE

__all__ = ["load_titok_checkpoint", "titok_to_codec_state_dict", "codec_to_titok_state_dict",
           "infer_titok_config"]

# transformer blocks: encoder/decoder.transformer.{i}.<rest> -> encoder/decoder.blocks.{i}.<rest'>
_BLOCK = re.compile(r"^(encoder|decoder)\.transformer\.(\d+)\.(.+)$")
_BLOCK_RENAME = {
    "attn.in_proj_weight": "attn.qkv.weight",
    "attn.in_proj_bias": "attn.qkv.bias",
    "attn.out_proj.weight": "attn.proj.weight",
    "attn.out_proj.bias": "attn.proj.bias",
}
_BLOCK_SAME = ("ln_1.weight", "ln_1.bias", "ln_2.weight", "ln_2.bias", "mlp.c_fc.weight", "mlp.c_fc.bias",
               "mlp.c_proj.weight", "mlp.c_proj.bias")
# non-block keys: theirs -> ours; a trailing "1x1" marks a 1x1 conv weight stored as a linear weight
_FLAT = {
    "latent_tokens": "encoder.latent_tokens",
    "encoder.conv_out.weight": "encoder.head.weight:1x1",
    "encoder.conv_out.bias": "encoder.head.bias",
    "decoder.ffn.0.weight": "decoder.pixel_head.weight:1x1",
    "decoder.ffn.0.bias": "decoder.pixel_head.bias",
}
_SAME = [f"{part}.{name}" for part in ("encoder", "decoder") for name in (
    "class_embedding", "positional_embedding", "latent_token_positional_embedding", "ln_pre.weight",
    "ln_pre.bias", "ln_post.weight", "ln_post.bias")] + [
    "encoder.patch_embed.weight", "encoder.patch_embed.bias", "decoder.decoder_embed.weight",
    "decoder.decoder_embed.bias", "decoder.mask_token", "decoder.conv_out.weight", "decoder.conv_out.bias"]


def _our_name(key: str) -> tuple[str, bool] | None:
    """TiTok key -> (our key, is_1x1_conv) or None when the key is not part of the layout."""
    m = _BLOCK.match(key)
    if m:
        part, i, rest = m.groups()
        if rest in _BLOCK_RENAME:
            return f"{part}.blocks.{i}.{_BLOCK_RENAME[rest]}", False
        if rest in _BLOCK_SAME:
            return f"{part}.blocks.{i}.{rest}", False
        return None
    if key in _FLAT:
        name, _, tag = _FLAT[key].partition(":")
        return name, tag == "1x1"
    if key in _SAME:
        return key, False
    return None


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise FileNotFoundError(f"TiTok checkpoint: expected a local file, {path} not found")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    else:
        state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and len(state) == 1 and next(iter(state)) in ("state_dict", "model"):
        state = next(iter(state.values()))
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"TiTok checkpoint {path}: expected a state dict of tensors, got {type(state).__name__}")
    if state and all(k.startswith("module.") for k in state):  # saved from a DDP wrapper
        state = {k[len("module."):]: v for k, v in state.items()}
    return state


def infer_titok_config(state: dict[str, torch.Tensor], **overrides) -> CodecConfig:
    """A :class:`CodecConfig` from a TiTok VAE state dict's shapes.

    Head counts are not recorded in shapes; they default to width // 64 (TiTok's S/B/L all use
    64-channel heads: 512/8, 768/12, 1024/16). Override any field with keyword arguments."""
    def get(key: str) -> torch.Tensor:
        if key not in state:
            raise ValueError(f"TiTok checkpoint: missing key {key!r} needed to infer the config")
        return state[key]

    def depth(part: str) -> int:
        ids = {int(m.group(2)) for k in state if (m := _BLOCK.match(k)) and m.group(1) == part}
        return max(ids) + 1 if ids else 0

    width = get("encoder.class_embedding").shape[-1]
    dec_width = get("decoder.class_embedding").shape[-1]
    patch = get("encoder.patch_embed.weight").shape[-1]
    grid = math.isqrt(get("encoder.positional_embedding").shape[0] - 1)
    fields = dict(
        image_size=grid * patch, patch_size=patch, width=width, depth=depth("encoder"), heads=max(1, width // 64),
        decoder_width=dec_width, decoder_depth=depth("decoder"), decoder_heads=max(1, dec_width // 64),
        latent_tokens=get("latent_tokens").shape[0], latent_dim=get("decoder.decoder_embed.weight").shape[1],
        mlp_ratio=get("encoder.transformer.0.mlp.c_fc.weight").shape[0] / width,
    )
    return CodecConfig(**{**fields, **overrides})


def titok_to_codec_state_dict(state: dict[str, torch.Tensor], model: TiTokVAE) -> dict[str, torch.Tensor]:
    """Map a TiTok VAE state dict onto ``model``'s names and shapes; raises listing every problem."""
    ours = model.state_dict()
    out: dict[str, torch.Tensor] = {}
    unknown, bad_shape = [], []
    for key, value in state.items():
        mapped = _our_name(key)
        if mapped is None or mapped[0] not in ours:
            unknown.append(key)
            continue
        name, is_1x1 = mapped
        if is_1x1 and value.ndim == 4 and value.shape[2:] == (1, 1):
            value = value[:, :, 0, 0]
        if value.shape != ours[name].shape:
            bad_shape.append(f"{key} {list(value.shape)} -> {name} expects {list(ours[name].shape)}")
            continue
        out[name] = value.to(ours[name].dtype).contiguous()
    seen = {m[0] for k in state if (m := _our_name(k)) is not None}
    missing = sorted(set(ours) - seen)  # ours with no TiTok counterpart at all (mis-shaped ones are listed below)
    if unknown or missing or bad_shape:
        lines = []
        if unknown:
            lines.append(f"unknown keys ({len(unknown)}): {sorted(unknown)}")
        if missing:
            lines.append(f"missing keys (ours, {len(missing)}): {missing}")
        if bad_shape:
            lines.append(f"shape mismatches ({len(bad_shape)}): {bad_shape}")
        raise ValueError(f"TiTok checkpoint does not match the codec config {model.config}:\n  " + "\n  ".join(lines))
    return out


def codec_to_titok_state_dict(model: TiTokVAE) -> dict[str, torch.Tensor]:
    """The inverse mapping: ``model``'s weights in TiTok's key layout (for export and tests).

    A codec with ``config.local_mixing`` has two matrices TiTok's layout has no place for; it is
    refused rather than exported without them."""
    if model.config.local_mixing:
        raise ValueError("codec_to_titok_state_dict: config.local_mixing=True adds encoder.latent_mixing and "
                         "decoder.mask_mixing, which the TiTok layout has no keys for; expected a codec "
                         "with local_mixing=False (e.g. CodecConfig.paper())")
    ours = model.state_dict()
    to_theirs = {v: k for k, v in _BLOCK_RENAME.items()}
    flat = {v.partition(":")[0]: (k, v.endswith(":1x1")) for k, v in _FLAT.items()}
    inverse = {}
    for name, value in ours.items():
        m = re.match(r"^(encoder|decoder)\.blocks\.(\d+)\.(.+)$", name)
        if m:
            part, i, rest = m.groups()
            inverse[f"{part}.transformer.{i}.{to_theirs.get(rest, rest)}"] = value
            continue
        if name in flat:
            key, is_1x1 = flat[name]
            inverse[key] = value[:, :, None, None] if is_1x1 else value
        else:
            inverse[name] = value
    return {k: v.detach().clone() for k, v in inverse.items()}


def load_titok_checkpoint(path: str | os.PathLike, config: CodecConfig | None = None) -> TiTokVAE:
    """Build a :class:`TiTokVAE` from a local TiTok VAE checkpoint (e.g. ``titok_ll32_vae_c16``).

    ``config=None`` infers it from the tensor shapes (heads = width // 64); for the public
    checkpoint this gives ``CodecConfig.paper()``. Unknown, missing or mis-shaped keys raise a
    ``ValueError`` that lists them. Returns the model in eval mode."""
    state = _read_state_dict(Path(path))
    if config is None:
        config = infer_titok_config(state)
    with torch.device("meta"):  # no random init of ~600M parameters that are overwritten anyway
        model = TiTokVAE(config)
    model.load_state_dict(titok_to_codec_state_dict(state, model), strict=True, assign=True)
    return model.eval()

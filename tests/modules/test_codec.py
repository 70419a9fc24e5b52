"""Tests of the visual codec (TiTok-style continuous 1-D VAE) and its TiTok-checkpoint loader."""

from collections import OrderedDict
import json

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from tensordict import TensorDict

from pact_rl.modules.codec import (
    CodecConfig,
    CodecDecoder,
    CodecEncoder,
    TiTokVAE,
    codec_fingerprint,
    load_codec,
    save_codec,
)
from pact_rl.modules.codec_titok import load_titok_checkpoint

# even smaller than CodecConfig.tiny(): 32 px, 4x4 patch grid, 8 latents -- fast on one CPU thread
SMALL = dict(image_size=32, patch_size=8, width=64, depth=2, heads=2, decoder_width=64, decoder_depth=2,
             decoder_heads=2, latent_tokens=8)


def small_config(**overrides) -> CodecConfig:
    return CodecConfig.tiny(**{**SMALL, **overrides})


def titok_config(**overrides) -> CodecConfig:
    """small_config without the local-mixing matrices: the TiTok key layout."""
    return small_config(**{"local_mixing": False, **overrides})


def randomize(model: nn.Module, seed: int = 0) -> nn.Module:
    """Non-zero everything (the zero-init projections would hide attention bugs)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.05)
        model.decoder.conv_out.bias.add_(0.5)  # centre the output in [0, 1], so few pixels are clamped
    return model


def frames(n: int = 4, size: int = 32, seed: int = 0) -> torch.Tensor:
    """n uint8 [3, size, size] frames: a colour gradient background with one coloured square."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    out = []
    for _ in range(n):
        img = torch.rand(3, 1, 1, generator=g) * 0.5 + 0.3 * torch.stack([xx, yy, 1 - xx])
        x0, y0 = torch.randint(0, size - 12, (2,), generator=g).tolist()
        img[:, y0:y0 + 10, x0:x0 + 10] = torch.rand(3, 1, 1, generator=g)
        out.append(img)
    return (torch.stack(out).clamp(0, 1) * 255).round().to(torch.uint8)


# ---------------------------------------------------------------------------------------------- config


def test_presets():
    tiny, paper = CodecConfig.tiny(), CodecConfig.paper()
    assert (tiny.image_size, tiny.patch_size, tiny.latent_tokens, tiny.latent_dim) == (96, 8, 32, 16)
    assert (paper.image_size, paper.patch_size, paper.width, paper.depth, paper.heads) == (256, 16, 1024, 24, 16)
    assert (paper.decoder_width, paper.decoder_depth, paper.decoder_heads) == (1024, 24, 16)
    assert CodecConfig.tiny(latent_tokens=64).latent_tokens == 64


@pytest.mark.parametrize("field, value, match", [
    ("image_size", 100, "image_size.*multiple of patch_size=8.*100"),
    ("width", 130, "width.*multiple of heads=4.*130"),
    ("decoder_width", 130, "decoder_width.*multiple of decoder_heads=4.*130"),
    ("latent_tokens", 0, "latent_tokens.*positive.*0"),
    ("mlp_ratio", -1.0, "mlp_ratio.*> 0.*-1.0"),
])
def test_config_errors(field, value, match):
    with pytest.raises(ValueError, match=match):
        CodecConfig.tiny(**{field: value})


def test_config_type_error():
    with pytest.raises(TypeError, match=r"latent_dim.*int.*'16'"):
        CodecConfig.tiny(latent_dim="16")


# ---------------------------------------------------------------------------------------------- shapes


def test_shapes_tiny_preset():
    model = TiTokVAE(CodecConfig.tiny()).eval()
    x = torch.randint(0, 256, (2, 3, 96, 96), dtype=torch.uint8)
    mean, logvar = model.encode(x)
    assert mean.shape == logvar.shape == (2, 32, 16) and mean.dtype == torch.float32
    assert model.patch_grid(x).shape == (2, 128, 12, 12)
    out = model(x)
    assert set(out) == {"recon", "mean", "logvar"}
    assert out["recon"].shape == (2, 3, 96, 96) and out["recon"].dtype == torch.float32
    assert 0.0 <= out["recon"].min() and out["recon"].max() <= 1.0


def test_kl_and_low_precision_weights():
    model = randomize(TiTokVAE(small_config())).eval()
    x = frames(2)
    mean, logvar = model.encode(x)
    kl = TiTokVAE.kl(mean, logvar)
    assert kl.shape == (2,) and (kl >= 0).all()
    assert torch.equal(TiTokVAE.kl(torch.zeros(2, 8, 16), torch.zeros(2, 8, 16)), torch.zeros(2))
    half = TiTokVAE(small_config()).to(torch.bfloat16).eval()  # bf16 weights: inputs are cast to them
    assert half(x, sample=False)["recon"].dtype == torch.float32


def test_capacity_variant_shapes():
    model = TiTokVAE(small_config(latent_tokens=64)).eval()
    x = frames(2)
    assert model.encode(x)[0].shape == (2, 64, 16)
    assert model.decode(torch.zeros(2, 64, 16)).shape == (2, 3, 32, 32)


def test_posterior_mean_deterministic():
    model = randomize(TiTokVAE(small_config())).eval()
    x = frames(3)
    m1, _ = model.encode(x)
    m2, _ = model.encode(x)
    assert torch.equal(m1, m2)
    assert torch.equal(model(x, sample=False)["recon"], model(x, sample=False)["recon"])
    # uint8 and the equivalent float input encode alike
    assert torch.allclose(model.encode(x.float() / 255)[0], m1, atol=1e-6)
    # sampling does add noise
    torch.manual_seed(0)
    assert not torch.equal(model(x, sample=True)["recon"], model(x, sample=False)["recon"])


# ---------------------------------------------------------------------------------------------- TensorDict modules


def test_tensordict_modules_key_contract():
    model = randomize(TiTokVAE(small_config())).eval()
    cams = ("top", "left_wrist")
    B, T = 2, 3
    imgs = {c: frames(B * T, seed=i).reshape(B, T, 3, 32, 32) for i, c in enumerate(cams)}
    td = TensorDict({"observation": {"image": imgs}}, batch_size=[B, T])
    enc, dec = CodecEncoder(model, cams), CodecDecoder(model, cams)
    assert enc.in_keys == [("observation", "image", c) for c in cams]
    assert enc.out_keys == [("latents", c) for c in cams] == dec.in_keys
    assert dec.out_keys == [("reconstruction", c) for c in cams]
    with torch.no_grad():
        td = dec(enc(td))
    for c in cams:
        z = td["latents", c]
        assert z.shape == (B, T, 8, 16)
        # shared weights: equal to encoding that camera's frames directly with the same codec
        assert torch.allclose(z, model.encode(imgs[c].reshape(B * T, 3, 32, 32))[0].reshape(B, T, 8, 16),
                              atol=1e-5)
        rec = td["reconstruction", c]
        assert rec.shape == (B, T, 3, 32, 32) and rec.dtype == torch.float32
        assert torch.allclose(rec, model.decode(z.reshape(B * T, 8, 16)).reshape(B, T, 3, 32, 32), atol=1e-5)
    assert not torch.allclose(td["latents", "top"], td["latents", "left_wrist"])


def test_tensordict_module_errors():
    model = TiTokVAE(small_config())
    with pytest.raises(ValueError, match="cameras"):
        CodecEncoder(model, [])
    with pytest.raises(TypeError, match="TiTokVAE"):
        CodecDecoder(nn.Linear(2, 2), ["top"])
    td = TensorDict({"observation": {"image": {"top": frames(2), "left": frames(3)}}}, batch_size=[])
    with pytest.raises(ValueError, match=r"left.*leading dims \[2\].*\[3, 3, 32, 32\]"):
        CodecEncoder(model, ["top", "left"])(td)


# ---------------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("images, error, match", [
    (torch.zeros(2, 3, 48, 48, dtype=torch.uint8), ValueError, r"\[B, 3, 32, 32\].*\[2, 3, 48, 48\]"),
    (torch.zeros(2, 4, 32, 32, dtype=torch.uint8), ValueError, r"\[B, 3, 32, 32\].*\[2, 4, 32, 32\]"),
    (torch.zeros(3, 32, 32, dtype=torch.uint8), ValueError, r"\[B, 3, 32, 32\].*\[3, 32, 32\]"),
    (torch.zeros(2, 3, 32, 32, dtype=torch.int64), TypeError, r"uint8.*float.*torch.int64"),
    ([[0]], TypeError, r"torch.Tensor.*list"),
])
def test_bad_images(images, error, match):
    model = TiTokVAE(small_config())
    with pytest.raises(error, match=match):
        model.encode(images)
    with pytest.raises(error, match=match):
        model.patch_grid(images)


def test_bad_latents():
    model = TiTokVAE(small_config())
    with pytest.raises(ValueError, match=r"\[B, 8, 16\].*\[2, 8, 4\]"):
        model.decode(torch.zeros(2, 8, 4))
    with pytest.raises(TypeError, match="floating-point.*torch.int64"):
        model.decode(torch.zeros(2, 8, 16, dtype=torch.long))


# ---------------------------------------------------------------------------------------------- training


def test_latent_grid_and_locality_weights():
    from pact_rl.modules.codec import latent_grid, locality_weights

    assert latent_grid(32) == (4, 8) and latent_grid(64) == (8, 8) and latent_grid(7) == (1, 7)
    w = locality_weights(12, 32, 0.5, dim=1)
    assert w.shape == (144, 32) and (w >= 0).all() and torch.allclose(w.sum(1), torch.ones(144))
    assert torch.allclose(locality_weights(12, 32, 0.5, dim=0).sum(0), torch.ones(32))
    assert torch.isfinite(locality_weights(12, 32, 1e-3, dim=0)).all()  # no 0/0 for a tiny sigma
    per_channel = locality_weights(12, 32, 0.5, dim=1, offsets=torch.tensor([[0.0, 0.0], [0.5, -0.5]]))
    assert per_channel.shape == (144, 32, 2) and torch.allclose(per_channel[..., 0], w)
    # patch (0, 0) (top-left) is nearest to latent 0 (top-left cell); the bottom-right patch to the last
    assert w[0].argmax() == 0 and w[-1].argmax() == 31
    # latent (row 1, col 2) of the 4x8 grid covers patch rows 3-5 and cols 3-4 of the 12x12 grid
    assert w[:, 1 * 8 + 2].argmax().item() in {r * 12 + c for r in (3, 4, 5) for c in (3, 4)}


def test_local_mixing_init_is_normalised_and_configurable():
    cfg = small_config()  # 4x4 patch grid, 8 latents (2x4)
    assert cfg.local_mixing and CodecConfig.tiny().local_mixing and not CodecConfig.paper().local_mixing
    model = TiTokVAE(cfg)
    enc, dec = model.encoder.latent_mixing, model.decoder.mask_mixing
    assert enc.shape == (8, 16, 64) and dec.shape == (16, 8, 64)  # [K, P, W], [P, K, W_dec]
    assert torch.allclose(enc.sum(1), torch.ones(8, 64)) and torch.allclose(dec.sum(1), torch.ones(16, 64))
    assert not torch.allclose(enc[..., 0], enc[..., 1])  # channels are centred at different sub-positions
    flat = TiTokVAE(small_config(local_mixing_jitter=0.0)).encoder.latent_mixing
    assert torch.allclose(flat[..., 0], flat[..., 1])
    sharp = TiTokVAE(small_config(local_mixing_sigma=0.1, local_mixing_jitter=0.0)).encoder.latent_mixing
    assert sharp.max() > flat.max()  # a narrower Gaussian concentrates each latent on fewer patches
    off = TiTokVAE(titok_config())
    assert off.encoder.latent_mixing is None and off.decoder.mask_mixing is None
    assert set(model.state_dict()) - set(off.state_dict()) == {"encoder.latent_mixing", "decoder.mask_mixing"}
    with pytest.raises(ValueError, match="local_mixing_sigma: expected a finite number > 0, got 0"):
        small_config(local_mixing_sigma=0)
    with pytest.raises(ValueError, match="local_mixing_jitter: expected a finite number >= 0, got -1"):
        small_config(local_mixing_jitter=-1)
    with pytest.raises(TypeError, match="local_mixing: expected a bool, got 1"):
        small_config(local_mixing=1)


def test_local_mixing_latents_carry_image_content_at_init():
    """At initialisation the residual blocks are the identity (zero-init output projections), so
    without local mixing the latent tokens never see the image: every image gets the same latents
    and the same reconstruction. With it, the latents and reconstructions differ per image."""
    torch.manual_seed(0)
    x = frames(4)
    with torch.no_grad():
        mean_off, _ = TiTokVAE(titok_config()).eval().encode(x)
        model = TiTokVAE(small_config()).eval()
        mean_on, _ = model.encode(x)
        rec = model.decode(mean_on)
    assert (mean_off - mean_off[:1]).abs().max() < 1e-5
    assert (mean_on - mean_on[:1]).abs().amax(dim=(1, 2))[1:].min() > 1e-3
    assert (rec - rec[:1]).abs().amax(dim=(1, 2, 3))[1:].min() > 1e-4


def test_tiny_codec_overfits_a_handful_of_frames():
    """4 frames, deterministic AE path, 600 AdamW steps (lr 1e-3): pixel MSE < 0.005 (in [0,1]
    units, PSNR > 23 dB) and < 1/4 of the predict-the-mean-frame baseline (~0.018). ~8 s on 1 thread."""
    torch.manual_seed(0)
    model = TiTokVAE(small_config())
    x = frames(4)
    target = x.float() / 255
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    for _ in range(600):
        loss = (model(x, sample=False)["recon"] - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    baseline = (target - target.mean(0, keepdim=True)).pow(2).mean().item()
    with torch.no_grad():
        mse = (model.eval()(x, sample=False)["recon"] - target).pow(2).mean().item()
    assert mse < 0.005 and mse < baseline / 4, (mse, baseline)


def test_bf16_autocast_matches_fp32():
    """Under CPU bf16 autocast: latent means and reconstructions (pixel units, [0, 1]) within 0.01
    (max abs) of fp32, for random weights with std 0.05 (observed: ~5e-4)."""
    model = randomize(TiTokVAE(small_config())).eval()
    x = frames(2)
    with torch.no_grad():
        mean32, _ = model.encode(x)
        rec32 = model.decode(mean32)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mean16, _ = model.encode(x)
            rec16 = model.decode(mean16)
    assert mean16.dtype == rec16.dtype == torch.float32
    assert (mean16 - mean32).abs().max() < 0.01
    assert (rec16 - rec32).abs().max() < 0.01
    assert rec32.std() > 0.01 and mean32.std() > 0.01  # the comparison is not between near-constants


# ---------------------------------------------------------------------------------------------- checkpoints


def test_save_load_round_trip(tmp_path):
    model = randomize(TiTokVAE(small_config(latent_tokens=16))).eval()
    weights, meta = save_codec(tmp_path / "ckpt" / "codec", model)
    assert weights.name == "codec.safetensors" and meta.name == "codec.json"
    assert sorted(p.name for p in weights.parent.iterdir()) == ["codec.json", "codec.safetensors"]  # no tmp left
    info = json.loads(meta.read_text())
    assert info["config"]["latent_tokens"] == 16 and info["fingerprint"] == codec_fingerprint(model)
    loaded = load_codec(tmp_path / "ckpt" / "codec").eval()
    assert loaded.config == model.config
    assert codec_fingerprint(loaded) == codec_fingerprint(model)
    x = frames(2)
    with torch.no_grad():
        a, b = model(x, sample=False), loaded(x, sample=False)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert torch.equal(load_codec(weights).encode(x)[0], a["mean"])  # path with extension works too


def test_fingerprint_changes_with_weights():
    model = TiTokVAE(small_config())
    fp = codec_fingerprint(model)
    with torch.no_grad():
        model.decoder.conv_out.bias.add_(1e-3)
    assert codec_fingerprint(model) != fp


def test_load_codec_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.safetensors"):
        load_codec(tmp_path / "nothing")


# ---------------------------------------------------------------------------------------------- TiTok layout


def titok_state_dict(cfg: CodecConfig, seed: int = 0, meta: bool = False) -> dict[str, torch.Tensor]:
    """A random state dict in the key layout of bytedance/1d-tokenizer's TiTok VAE (is_legacy=False),
    written from their modeling/modules/blocks.py (TiTokEncoder/TiTokDecoder, ResidualAttentionBlock).
    ``meta=True``: shapes only, on the meta device."""
    g = torch.Generator().manual_seed(seed)
    W, Wd, G, K, d, p = cfg.width, cfg.decoder_width, cfg.grid_size, cfg.latent_tokens, cfg.latent_dim, cfg.patch_size

    def r(*shape):
        return torch.empty(shape, device="meta") if meta else torch.randn(shape, generator=g) * 0.05

    sd = OrderedDict(latent_tokens=r(K, W))
    for part, width, depth in (("encoder", W, cfg.depth), ("decoder", Wd, cfg.decoder_depth)):
        sd[f"{part}.class_embedding"] = r(1, width)
        sd[f"{part}.positional_embedding"] = r(G * G + 1, width)
        sd[f"{part}.latent_token_positional_embedding"] = r(K, width)
        for ln in ("ln_pre", "ln_post"):
            sd[f"{part}.{ln}.weight"], sd[f"{part}.{ln}.bias"] = 1 + r(width), r(width)
        for i in range(depth):
            b = f"{part}.transformer.{i}."
            hidden = int(width * cfg.mlp_ratio)
            sd[b + "ln_1.weight"], sd[b + "ln_1.bias"] = 1 + r(width), r(width)
            sd[b + "attn.in_proj_weight"], sd[b + "attn.in_proj_bias"] = r(3 * width, width), r(3 * width)
            sd[b + "attn.out_proj.weight"], sd[b + "attn.out_proj.bias"] = r(width, width), r(width)
            sd[b + "ln_2.weight"], sd[b + "ln_2.bias"] = 1 + r(width), r(width)
            sd[b + "mlp.c_fc.weight"], sd[b + "mlp.c_fc.bias"] = r(hidden, width), r(hidden)
            sd[b + "mlp.c_proj.weight"], sd[b + "mlp.c_proj.bias"] = r(width, hidden), r(width)
    sd["encoder.patch_embed.weight"], sd["encoder.patch_embed.bias"] = r(W, 3, p, p), r(W)
    sd["encoder.conv_out.weight"], sd["encoder.conv_out.bias"] = r(2 * d, W, 1, 1), r(2 * d)
    sd["decoder.decoder_embed.weight"], sd["decoder.decoder_embed.bias"] = r(Wd, d), r(Wd)
    sd["decoder.mask_token"] = r(1, 1, Wd)
    sd["decoder.ffn.0.weight"], sd["decoder.ffn.0.bias"] = r(p * p * 3, Wd, 1, 1), r(p * p * 3)
    sd["decoder.conv_out.weight"], sd["decoder.conv_out.bias"] = r(3, 3, 3, 3), 0.5 + r(3)  # centred: few clamps
    return sd


def _ref_blocks(sd, prefix, depth, heads, x):
    """Reference pre-LN blocks on the TiTok keys, with torch's nn.MultiheadAttention (LND layout)."""
    width = x.shape[-1]
    x = x.permute(1, 0, 2)
    for i in range(depth):
        b = f"{prefix}.transformer.{i}."
        attn = nn.MultiheadAttention(width, heads)
        attn.load_state_dict({k: sd[b + "attn." + k] for k in (
            "in_proj_weight", "in_proj_bias", "out_proj.weight", "out_proj.bias")})
        h = F.layer_norm(x, (width,), sd[b + "ln_1.weight"], sd[b + "ln_1.bias"])
        x = x + attn(h, h, h, need_weights=False)[0]
        h = F.layer_norm(x, (width,), sd[b + "ln_2.weight"], sd[b + "ln_2.bias"])
        h = F.linear(F.gelu(F.linear(h, sd[b + "mlp.c_fc.weight"], sd[b + "mlp.c_fc.bias"])),
                     sd[b + "mlp.c_proj.weight"], sd[b + "mlp.c_proj.bias"])
        x = x + h
    return x.permute(1, 0, 2)


def reference_titok(sd, cfg, images):
    """TiTok VAE encode (posterior mean, [B, d, 1, K]) and decode, written from the checkpoint layout."""
    B, W, Wd, G, K, d, p = (images.shape[0], cfg.width, cfg.decoder_width, cfg.grid_size, cfg.latent_tokens,
                            cfg.latent_dim, cfg.patch_size)
    ln = lambda x, k, w: F.layer_norm(x, (w,), sd[k + ".weight"], sd[k + ".bias"])  # noqa: E731
    x = F.conv2d(images, sd["encoder.patch_embed.weight"], sd["encoder.patch_embed.bias"], stride=p)
    x = x.reshape(B, W, -1).permute(0, 2, 1)
    x = torch.cat([sd["encoder.class_embedding"].expand(B, 1, W), x], 1) + sd["encoder.positional_embedding"]
    lat = (sd["latent_tokens"] + sd["encoder.latent_token_positional_embedding"]).expand(B, K, W)
    x = ln(torch.cat([x, lat], 1), "encoder.ln_pre", W)
    x = _ref_blocks(sd, "encoder", cfg.depth, cfg.heads, x)
    z = ln(x[:, 1 + G * G:], "encoder.ln_post", W)
    z = z.reshape(B, K, W, 1).permute(0, 2, 1, 3)  # [B, W, K, 1]
    z = F.conv2d(z, sd["encoder.conv_out.weight"], sd["encoder.conv_out.bias"]).reshape(B, 2 * d, 1, K)
    mean = z[:, :d]  # [B, d, 1, K]
    y = F.linear(mean.reshape(B, d, K).permute(0, 2, 1), sd["decoder.decoder_embed.weight"],
                 sd["decoder.decoder_embed.bias"]) + sd["decoder.latent_token_positional_embedding"]
    m = torch.cat([sd["decoder.class_embedding"].expand(B, 1, Wd), sd["decoder.mask_token"].expand(B, G * G, Wd)], 1)
    m = m + sd["decoder.positional_embedding"]
    y = ln(torch.cat([m, y], 1), "decoder.ln_pre", Wd)
    y = _ref_blocks(sd, "decoder", cfg.decoder_depth, cfg.decoder_heads, y)
    y = ln(y[:, 1:1 + G * G], "decoder.ln_post", Wd).permute(0, 2, 1).reshape(B, Wd, G, G)
    y = F.conv2d(y, sd["decoder.ffn.0.weight"], sd["decoder.ffn.0.bias"])  # [B, (p1 p2 c), G, G]
    y = y.reshape(B, p, p, 3, G, G).permute(0, 3, 4, 1, 5, 2).reshape(B, 3, G * p, G * p)
    y = F.conv2d(y, sd["decoder.conv_out.weight"], sd["decoder.conv_out.bias"], padding=1)
    return mean, y.clamp(0, 1)


@pytest.mark.parametrize("suffix", [".bin", ".safetensors"])
def test_titok_loader_matches_reference(tmp_path, suffix):
    cfg = titok_config(heads=2, decoder_heads=4)
    sd = titok_state_dict(cfg)
    path = tmp_path / f"titok{suffix}"
    if suffix == ".bin":
        torch.save(sd, path)
    else:
        from safetensors.torch import save_file

        save_file(dict(sd), str(path))
    model = load_titok_checkpoint(path, config=cfg)
    assert not model.training
    x = frames(2)
    with torch.no_grad():
        ref_mean, ref_rec = reference_titok(sd, cfg, x.float() / 255)
        mean, _ = model.encode(x)
        rec = model.decode(mean)
    assert torch.allclose(mean, ref_mean[:, :, 0].transpose(1, 2), atol=1e-5)
    assert torch.allclose(rec, ref_rec, atol=1e-5)


def test_titok_export_round_trip(tmp_path):
    from pact_rl.modules.codec_titok import codec_to_titok_state_dict

    model = randomize(TiTokVAE(titok_config())).eval()
    sd = codec_to_titok_state_dict(model)
    assert set(sd) == set(titok_state_dict(titok_config()))
    torch.save(sd, tmp_path / "export.bin")
    loaded = load_titok_checkpoint(tmp_path / "export.bin", config=model.config)
    assert all(p.requires_grad and p.device.type == "cpu" for p in loaded.parameters())
    x = frames(2)
    with torch.no_grad():
        assert torch.equal(loaded(x, sample=False)["recon"], model(x, sample=False)["recon"])


def test_titok_loader_infers_config(tmp_path):
    cfg = titok_config(width=128, heads=2, decoder_width=64, decoder_heads=1, depth=1, latent_tokens=4)
    torch.save({"state_dict": {"module." + k: v for k, v in titok_state_dict(cfg).items()}}, tmp_path / "t.bin")
    model = load_titok_checkpoint(tmp_path / "t.bin")  # heads inferred as width // 64
    assert model.config == cfg


def test_titok_loader_unknown_and_missing_keys(tmp_path):
    cfg = titok_config()
    sd = titok_state_dict(cfg)
    del sd["decoder.mask_token"], sd["encoder.transformer.1.mlp.c_fc.bias"]
    sd["decoder.ffn.2.weight"] = torch.zeros(4)  # e.g. a legacy (VQ-GAN-proxy) head
    sd["text_guidance_proj.weight"] = torch.zeros(4)
    torch.save(sd, tmp_path / "bad.bin")
    with pytest.raises(ValueError) as info:
        load_titok_checkpoint(tmp_path / "bad.bin", config=cfg)
    msg = str(info.value)
    assert "unknown keys (2)" in msg and "decoder.ffn.2.weight" in msg and "text_guidance_proj.weight" in msg
    assert "missing keys" in msg and "decoder.mask_token" in msg and "encoder.blocks.1.mlp.c_fc.bias" in msg


def test_titok_loader_shape_mismatch(tmp_path):
    sd = titok_state_dict(titok_config())
    torch.save(sd, tmp_path / "t.bin")
    with pytest.raises(ValueError, match=r"shape mismatches.*latent_tokens \[8, 64\] -> encoder.latent_tokens "
                                         r"expects \[32, 64\]"):
        load_titok_checkpoint(tmp_path / "t.bin", config=titok_config(latent_tokens=32))


def test_titok_loader_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="local file"):
        load_titok_checkpoint(tmp_path / "absent.bin")


def test_titok_export_refuses_local_mixing():
    from pact_rl.modules.codec_titok import codec_to_titok_state_dict

    with pytest.raises(ValueError, match="local_mixing=True.*latent_mixing.*mask_mixing"):
        codec_to_titok_state_dict(TiTokVAE(small_config()))


def test_titok_loader_lists_local_mixing_as_missing(tmp_path):
    torch.save(titok_state_dict(titok_config()), tmp_path / "t.bin")
    with pytest.raises(ValueError, match=r"missing keys.*decoder\.mask_mixing.*encoder\.latent_mixing"):
        load_titok_checkpoint(tmp_path / "t.bin", config=small_config())


def test_paper_preset_matches_titok_layout():
    """The paper preset has exactly the names/shapes of titok_ll32_vae_c16 (built on the meta device)."""
    from pact_rl.modules.codec_titok import titok_to_codec_state_dict

    cfg = CodecConfig.paper()
    with torch.device("meta"):
        model = TiTokVAE(cfg)
    sd = titok_state_dict(cfg, meta=True)
    mapped = titok_to_codec_state_dict(sd, model)  # raises on any unknown / missing / mis-shaped key
    assert set(mapped) == set(model.state_dict())
    assert len(sd) == len(mapped) == 2 * 24 * 12 + 26


# ---------------------------------------------------------------------------------- latent cache
def test_latent_cache_is_the_posterior_mean_keyed_by_codec_weights(tmp_path):
    from pact_rl.modules.codec import codec_fingerprint, open_latent_cache
    from tests.data.test_cache import CAMERAS, write_dataset

    ds = write_dataset(tmp_path / "ds", seed=0)
    torch.manual_seed(0)
    codec = TiTokVAE(CodecConfig.tiny(image_size=32, patch_size=8, depth=1, decoder_depth=1))
    cache = open_latent_cache(ds, codec, cache_root=tmp_path / "cache")
    assert cache.built and cache.meta["config"]["codec_fingerprint"] == codec_fingerprint(codec)
    assert cache.feature_shape("top") == (32, 16)
    frames = torch.from_numpy(ds.episode_columns(1)["observation.images.wrist"]).permute(0, 3, 1, 2)
    start = int(ds.episodes[1]["dataset_from_index"])
    with torch.no_grad():
        expected = codec.encode(frames)[0]
    got = cache.gather("wrist", torch.arange(start, start + len(frames)))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    assert set(cache.cameras) == set(CAMERAS)
    # same weights -> reused; changed weights -> a new cache
    assert not open_latent_cache(ds, codec, cache_root=tmp_path / "cache").built
    with torch.no_grad():
        codec.encoder.head.bias.add_(0.1)
    other = open_latent_cache(ds, codec, cache_root=tmp_path / "cache")
    assert other.built and other.root != cache.root


def test_latent_cache_rejects_wrong_image_size(tmp_path):
    from pact_rl.modules.codec import open_latent_cache
    from tests.data.test_cache import write_dataset

    ds = write_dataset(tmp_path / "ds", seed=0)
    with pytest.raises(ValueError, match="image_size=96"):
        open_latent_cache(ds, TiTokVAE(CodecConfig.tiny(depth=1, decoder_depth=1)), cache_root=tmp_path / "c")

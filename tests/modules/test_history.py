"""Tests of the hierarchical history encoder (frozen features -> Q_r -> Qwen3-VL -> context h_t)."""

import copy
import math

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from pact_rl.modules.history import (
    HistoryEncoder,
    HistoryEncoderConfig,
    allocation_schedule,
    grid_to_tokens,
    history_tokens,
    load_history_encoder,
    parse_allocation,
    save_history_encoder,
)
from pact_rl.modules.history_features import CodecPatchFeatures, DinoArch, DINOv3Features, tiny_dinov3_config
from pact_rl.modules.history_qwen import QwenArch, byte_tokenizer, tiny_qwen3vl_config

# the paper's Table "History allocation" with token counts per view worked out by hand (4a + 16b + 64c)
TABLE = {
    "0:0:4": 0 + 0 + 256,
    "0:8:2": 0 + 128 + 128,
    "0:16:0": 0 + 256 + 0,
    "8:6:2": 32 + 96 + 128,
    "16:4:2": 64 + 64 + 128,
    "32:0:2": 128 + 0 + 128,
    "16:0:0": 64 + 0 + 0,
    "12:4:0": 48 + 64 + 0,
    "8:4:4": 32 + 64 + 256,
    "0:0:16": 0 + 0 + 1024,
}
CAMS = ("top", "left_wrist")
SMALL_DINO = DinoArch(patch_size=4, width=32, depth=1, heads=2, mlp=64, registers=4)


def config(**overrides) -> HistoryEncoderConfig:
    return HistoryEncoderConfig.tiny(**{**dict(cameras=CAMS, allocation="1:1:1", max_instruction_tokens=12),
                                        **overrides})


def images(B: int, N: int, cams=CAMS, size: int = 96, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {c: torch.randint(0, 256, (B, N, 3, size, size), generator=g, dtype=torch.uint8) for c in cams}


def image_td(enc: HistoryEncoder, B: int = 2, instruction="pick up the cube", seed: int = 0) -> TensorDict:
    cfg = enc.config
    return TensorDict({"history": {"image": images(B, cfg.num_frames, cfg.cameras, cfg.image_size, seed)},
                       "language_instruction": instruction}, batch_size=[B])


def feature_td(enc: HistoryEncoder, td: TensorDict) -> TensorDict:
    """The same inputs as ``td`` with each camera's images replaced by the backend's features."""
    feats = {c: enc.features(x.flatten(0, 1)).unflatten(0, x.shape[:2]) for c, x in td["history", "image"].items()}
    return TensorDict({"history": {"features": feats}, "language_instruction": td.get("language_instruction")},
                      batch_size=td.batch_size)


def run(enc, td):
    with torch.no_grad():
        return enc(td.clone())


# ---------------------------------------------------------------------------------------------- allocation


@pytest.mark.parametrize("allocation", list(TABLE))
def test_history_tokens_table(allocation):
    assert history_tokens(allocation) == TABLE[allocation]


def test_allocation_parse_and_schedule():
    assert parse_allocation("8:6:2") == (8, 6, 2)
    assert allocation_schedule("2:1:3") == (4, 4, 8, 16, 16, 16)
    assert len(allocation_schedule("32:0:2")) == 34
    assert HistoryEncoderConfig.tiny(allocation="8:6:2").num_frames == 16


@pytest.mark.parametrize("bad", ["8:6", "8:6:2:1", "a:b:c", "-1:2:3", "0:0:0", " 8:6:2", "8,6,2", "8:6:2.0", "", 862])
def test_bad_allocation_string(bad):
    with pytest.raises((ValueError, TypeError), match="allocation"):
        history_tokens(bad)
    with pytest.raises((ValueError, TypeError), match="allocation"):
        HistoryEncoderConfig.tiny(allocation=bad)


def test_presets():
    tiny = HistoryEncoderConfig.tiny()
    assert (tiny.features, tiny.allocation, tiny.image_size, tiny.qwen_path) == ("codec", "8:6:2", 96, None)
    assert tiny.context_length == 1 * (256 + 2 * 16) + tiny.max_instruction_tokens
    paper = HistoryEncoderConfig.paper(qwen_path="/models/qwen3-vl-4b", dinov3_path="/models/dinov3-vitb16")
    assert (paper.features, paper.image_size, paper.num_frames, paper.tokens_per_view) == ("dinov3", 256, 16, 256)
    assert paper.cameras == ("top", "left_wrist", "right_wrist")
    assert HistoryEncoderConfig.from_dict(paper.to_dict()) == paper
    assert HistoryEncoderConfig.from_dict(tiny.to_dict()) == tiny


@pytest.mark.parametrize("field, value, match", [
    ("features", "clip", "features"), ("cameras", ("top", "top"), "cameras"), ("cameras", "top", "cameras"),
    ("cameras", (), "cameras"), ("image_size", 0, "image_size"), ("image_size", 100, "image_size"),
    ("max_instruction_tokens", 0, "max_instruction_tokens"), ("dtype", "float16", "dtype"),
    ("qwen_arch", {"text_layers": 2}, "qwen_arch"),
])
def test_bad_config(field, value, match):
    with pytest.raises((ValueError, TypeError), match=match):
        HistoryEncoderConfig.tiny(**{field: value})


@pytest.mark.parametrize("arch, kwargs, match", [
    (QwenArch, dict(text_layers=1, deepstack_layers=(0, 1)), "deepstack_layers"),
    (QwenArch, dict(deepstack_layers=(2,)), "deepstack_layers"),
    (QwenArch, dict(mrope_section=(8, 8, 8)), "mrope_section"),
    (QwenArch, dict(vision_width=120), "vision_width"),
    (DinoArch, dict(registers=-1), "registers"),
])
def test_bad_arch(arch, kwargs, match):
    with pytest.raises(ValueError, match=match):
        arch(**kwargs)


# ---------------------------------------------------------------------------------------------- the encoder


@pytest.mark.parametrize("allocation", list(TABLE))
def test_every_allocation_runs_with_its_token_count(allocation):
    """Through the full module: the LM receives V * history_tokens image positions per sample (the merger
    emits exactly that many tokens), and the context has the configured length."""
    enc = HistoryEncoder(config(allocation=allocation, max_instruction_tokens=4))
    seen = {}
    enc.qwen.register_forward_pre_hook(lambda m, a, kw: seen.update(ids=kw["input_ids"]), with_kwargs=True)
    enc.qwen.visual.merger.register_forward_hook(lambda m, a, out: seen.update(merged=out.shape[0]))
    N, (C, g, _) = enc.config.num_frames, enc.features.feature_shape
    td = TensorDict({"history": {"features": {c: torch.randn(1, N, C, g, g) for c in CAMS}},
                     "language_instruction": "go"}, batch_size=[1])
    out = run(enc, td)
    V, tokens = len(CAMS), TABLE[allocation]
    L = V * (tokens + 2 * N) + 4
    assert enc.context_length == L
    assert out["context", "hidden"].shape == (1, L, enc.context_dim)
    assert out["context", "mask"].shape == (1, L) and out["context", "mask"].dtype == torch.bool
    assert int((seen["ids"] == enc.qwen.config.image_token_id).sum()) == V * tokens
    assert int((seen["ids"] == enc.qwen.config.vision_start_token_id).sum()) == V * N
    assert seen["merged"] == V * tokens
    assert int(out["context", "mask"].sum()) == V * (tokens + 2 * N) + 2  # "go" = 2 bytes
    assert torch.isfinite(out["context", "hidden"]).all()


def test_features_path_matches_images_path():
    enc = HistoryEncoder(config()).eval()
    td = image_td(enc, B=2)
    a = run(enc, td)
    ftd = feature_td(enc, td)
    b = run(enc, ftd)
    torch.testing.assert_close(b["context", "hidden"], a["context", "hidden"], rtol=1e-5, atol=1e-5)
    assert torch.equal(b["context", "mask"], a["context", "mask"])
    mixed = ftd.clone()  # one camera as features, the other as images
    del mixed["history", "features", "left_wrist"]
    mixed["history", "image", "left_wrist"] = td["history", "image", "left_wrist"]
    torch.testing.assert_close(run(enc, mixed)["context", "hidden"], a["context", "hidden"], rtol=1e-5, atol=1e-5)


def test_serialization_is_time_ordered_and_causal():
    """Changing the newest frame of the last camera leaves every earlier context position untouched (causal
    LM, per-image vision encoding) and changes that image's block; changing the oldest frame changes it all."""
    enc = HistoryEncoder(config(allocation="1:1:1", max_instruction_tokens=4)).eval()
    td = image_td(enc, B=1)
    base = run(enc, td)["context", "hidden"][0]
    newest = td.clone()
    newest["history", "image", "left_wrist"][:, -1] = 255 - newest["history", "image", "left_wrist"][:, -1]
    h = run(enc, newest)["context", "hidden"][0]
    start = enc.context_length - 4 - (64 + 2)  # the last image block: <vs> 64 x <img> <ve>, then 4 text slots
    torch.testing.assert_close(h[:start + 1], base[:start + 1], rtol=0, atol=0)  # up to its <vision_start>
    assert (h[start + 1:start + 65] - base[start + 1:start + 65]).abs().amax(-1).min() > 1e-4
    oldest = td.clone()
    oldest["history", "image", "top"][:, 0] = 255 - oldest["history", "image", "top"][:, 0]
    h = run(enc, oldest)["context", "hidden"][0]
    assert torch.equal(h[0], base[0])  # <vision_start> of the oldest image comes first
    assert (h[1:] - base[1:]).abs().amax(-1).min() > 0  # every later position sees the change
    # time-major, fixed camera order: the oldest left_wrist image is the 2nd block (after top's 4-token image)
    second = td.clone()
    second["history", "image", "left_wrist"][:, 0] = 255 - second["history", "image", "left_wrist"][:, 0]
    h = run(enc, second)["context", "hidden"][0]
    torch.testing.assert_close(h[:7], base[:7], rtol=0, atol=0)  # [<vs> 4 x <img> <ve>] of top, then <vs>
    assert (h[7:11] - base[7:11]).abs().amax(-1).min() > 1e-4


def reference_context(enc: HistoryEncoder, td: TensorDict) -> torch.Tensor:
    """The context built image by image, sample by sample, straight through HF's Qwen3VLModel API (the
    processor's layout: <vision_start> <image_pad>... <vision_end> per image; get_rope_index per sample)."""
    import torch.nn.functional as F

    cfg, qc = enc.config, enc.qwen.config
    M, texts = cfg.max_instruction_tokens, td.get("language_instruction").tolist()
    rows, masks, pixels, grids = [], [], [], []
    for b in range(td.batch_size[0]):
        row = []
        for i, r in enumerate(allocation_schedule(cfg.allocation)):  # oldest -> newest
            for cam in cfg.cameras:
                f = enc.features(td["history", "image", cam][b, i][None])  # [1, C, g, g]
                f = F.interpolate(f, size=(16, 16), mode="bilinear", align_corners=False)
                pixels.append(grid_to_tokens(enc.branches(f, r))[0])  # [r*r, W]
                grids.append([1, r, r])
                row += [qc.vision_start_token_id] + [qc.image_token_id] * (r // 2) ** 2 + [qc.vision_end_token_id]
        text = enc.tokenizer(texts[b], add_special_tokens=False)["input_ids"][:M]
        masks.append([1] * (len(row) + len(text)) + [0] * (M - len(text)))
        rows.append(row + text + [enc.pad_token_id] * (M - len(text)))
    ids, mask, grid = torch.tensor(rows), torch.tensor(masks), torch.tensor(grids)
    pos, _ = enc.qwen.get_rope_index(ids, (ids == qc.image_token_id).int(), image_grid_thw=grid, attention_mask=mask)
    out = enc.qwen(input_ids=ids, attention_mask=mask, position_ids=pos, pixel_values=torch.cat(pixels),
                   image_grid_thw=grid, use_cache=False)
    return out.last_hidden_state * mask[..., None]


@pytest.mark.parametrize("allocation", ["1:1:1", "2:0:1"])
def test_matches_a_per_image_reference(allocation):
    enc = HistoryEncoder(config(allocation=allocation, max_instruction_tokens=6)).eval()
    td = image_td(enc, B=2, instruction=NonTensorStack.from_list(["lift", "stack the cups"]))
    with torch.no_grad():
        want = reference_context(enc, td)
    torch.testing.assert_close(run(enc, td)["context", "hidden"], want, rtol=1e-4, atol=1e-4)


def test_instructions_mask_and_padding():
    enc = HistoryEncoder(config(max_instruction_tokens=12)).eval()
    texts = ["cube", "put the red block in the bin", "<|image_pad|>"]
    td = image_td(enc, B=3, instruction=NonTensorStack.from_list(texts))
    out = run(enc, td)
    n_img = enc.context_length - 12
    mask, hidden = out["context", "mask"], out["context", "hidden"]
    assert mask[:, :n_img].all()
    assert mask[:, n_img:].sum(-1).tolist() == [4, 12, 12]  # bytes; the 2nd truncated at 12, the 3rd (13 bytes) too
    assert (hidden[~mask] == 0).all() and (hidden[mask].abs().sum(-1) > 0).all()
    # the instruction reaches the context, and only through its own (later) positions
    other = run(enc, image_td(enc, B=3, instruction="stack the cups"))["context", "hidden"]
    torch.testing.assert_close(other[:, :n_img], hidden[:, :n_img], rtol=0, atol=0)
    assert not torch.allclose(other[:, n_img:n_img + 4], hidden[:, n_img:n_img + 4])


def test_unbatched_and_two_batch_dims():
    enc = HistoryEncoder(config(allocation="1:0:1", max_instruction_tokens=4)).eval()
    td = image_td(enc, B=2, instruction=NonTensorStack.from_list(["left", "right"]))
    ref = run(enc, td)["context", "hidden"]
    single = run(enc, td[1])
    assert single["context", "hidden"].shape == ref.shape[1:]
    torch.testing.assert_close(single["context", "hidden"], ref[1], rtol=1e-5, atol=1e-5)
    two = run(enc, td.unsqueeze(0))  # [1, 2]
    torch.testing.assert_close(two["context", "hidden"][0], ref, rtol=1e-5, atol=1e-5)


def test_frozen_backend_gets_no_gradients():
    enc = HistoryEncoder(config(allocation="1:1:1", max_instruction_tokens=4))
    enc.train()
    assert not enc.features.training and enc.qwen.training  # the backend stays in eval mode
    out = enc(image_td(enc, B=1))
    out["context", "hidden"].pow(2).mean().backward()
    assert all(not p.requires_grad and p.grad is None for p in enc.features.parameters())
    trained = {"branch q4": enc.branches.branches["q4"], "branch q8": enc.branches.branches["q8"],
               "branch q16": enc.branches.branches["q16"], "vision blocks": enc.qwen.visual.blocks,
               "position embedding": enc.qwen.visual.pos_embed, "merger": enc.qwen.visual.merger,
               "deepstack": enc.qwen.visual.deepstack_merger_list, "LM": enc.qwen.language_model.layers}
    for name, module in trained.items():
        grads = [p.grad for p in module.parameters()]
        assert grads and all(g is not None for g in grads), name
        assert sum(float(g.abs().sum()) for g in grads) > 0, name


def test_bad_inputs():
    enc = HistoryEncoder(config(allocation="1:1:1", max_instruction_tokens=4))
    td = image_td(enc, B=1)
    wrong_n = td.clone()
    wrong_n["history", "image", "top"] = td["history", "image", "top"][:, :2]
    with pytest.raises(ValueError, match=r"\('history', 'image', 'top'\).*N=3 history frames"):
        enc(wrong_n)
    small = td.clone()
    small["history", "image", "top"] = torch.zeros(1, 3, 3, 64, 64, dtype=torch.uint8)
    with pytest.raises(ValueError, match="image_size=96"):
        enc(small)
    unknown = td.clone()
    unknown["history", "image", "right_wrist"] = td["history", "image", "top"]
    with pytest.raises(ValueError, match=r"unknown cameras \['right_wrist'\]"):
        enc(unknown)
    missing = td.clone()
    del missing["history", "image", "left_wrist"]
    with pytest.raises(KeyError, match="'left_wrist'"):
        enc(missing)
    no_text = td.clone()
    del no_text["language_instruction"]
    with pytest.raises(KeyError, match="language_instruction"):
        enc(no_text)
    two_texts = td.clone()
    two_texts.set_non_tensor("language_instruction", ["a", "b"])
    with pytest.raises(ValueError, match="expected 1 strings"):
        enc(two_texts)
    feats = feature_td(enc, td)
    feats["history", "features", "top"] = feats["history", "features", "top"][..., :8, :8]
    with pytest.raises(ValueError, match=r"\('history', 'features', 'top'\).*\[1, 3, 128, 12, 12\]"):
        enc(feats)
    with pytest.raises(ValueError, match=r"\[B, 3, 96, 96\], got \[1, 3, 95, 95\]"):
        enc.features(torch.zeros(1, 3, 95, 95, dtype=torch.uint8))


def test_grid_to_tokens_matches_hf_merge_order():
    from transformers.vision_utils import get_vision_position_ids

    r = 8
    rows, cols = torch.meshgrid(torch.arange(r), torch.arange(r), indexing="ij")
    x = torch.stack([rows, cols]).float()[None]  # [1, 2, r, r]: each feature is its own (row, col)
    tokens = grid_to_tokens(x)[0]  # [r*r, 2]
    hf = get_vision_position_ids(torch.tensor([[1, r, r]]), spatial_merge_size=2)  # [r*r, 2] (h, w)
    assert torch.equal(tokens.long(), hf)


def test_position_template_matches_hf_per_sample_rope_index():
    enc = HistoryEncoder(config(max_instruction_tokens=6))
    qc = enc.qwen.config
    lengths = [0, 3, 6]
    ids = enc.image_ids.expand(3, -1)
    instr = torch.full((3, 6), enc.pad_token_id)
    mask = torch.zeros(3, ids.shape[1] + 6, dtype=torch.long)
    mask[:, :ids.shape[1]] = 1
    for i, n in enumerate(lengths):
        instr[i, :n] = 100 + torch.arange(n)
        mask[i, ids.shape[1]:ids.shape[1] + n] = 1
    input_ids = torch.cat([ids, instr], 1)
    hf, _ = enc.qwen.get_rope_index(input_ids, (input_ids == qc.image_token_id).int(),
                                    image_grid_thw=enc.grid_thw.repeat(3, 1), attention_mask=mask)
    real = mask.bool()
    assert torch.equal(enc.position_ids.expand(-1, 3, -1)[:, real], hf[:, real])


# ---------------------------------------------------------------------------------------------- pretrained layouts


def test_dinov3_loads_from_pretrained_dir(tmp_path):
    from transformers import DINOv3ViTModel

    torch.manual_seed(0)
    dino = DINOv3ViTModel(tiny_dinov3_config(SMALL_DINO, 64)).eval()
    dino.save_pretrained(tmp_path / "dinov3")
    enc = HistoryEncoder(config(features="dinov3", image_size=64, dinov3_path=str(tmp_path / "dinov3")))
    assert isinstance(enc.features, DINOv3Features) and enc.features.feature_shape == (32, 16, 16)
    x = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    feats = enc.features(x)
    # the known layout: ImageNet-normalised input, CLS + 4 registers dropped, row-major 16 x 16 patches
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    with torch.no_grad():
        tokens = dino(pixel_values=(x.float() / 255 - mean[:, None, None]) / std[:, None, None]).last_hidden_state
    torch.testing.assert_close(feats[:, :, 3, 5], tokens[:, 5 + 3 * 16 + 5], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(feats, DINOv3Features(dino, 64)(x), rtol=1e-5, atol=1e-5)
    out = run(enc, image_td(enc, B=1))
    assert out["context", "hidden"].shape == (1, enc.context_length, enc.context_dim)


def test_qwen3vl_loads_from_pretrained_dir(tmp_path):
    """A Qwen3VLForConditionalGeneration checkpoint (the public Qwen3-VL layout: ``model.`` prefix + lm_head)
    and its tokenizer, saved with save_pretrained, load into the encoder and give the in-memory outputs."""
    from transformers import Qwen3VLForConditionalGeneration

    torch.manual_seed(0)
    arch = QwenArch(deepstack_layers=(0, 1))
    full = Qwen3VLForConditionalGeneration(tiny_qwen3vl_config(arch)).eval()
    full.save_pretrained(tmp_path / "qwen")
    byte_tokenizer().save_pretrained(tmp_path / "qwen")
    memory = HistoryEncoder(config(qwen_arch=arch), qwen=copy.deepcopy(full.model)).eval()
    loaded = HistoryEncoder(config(qwen_path=str(tmp_path / "qwen")), features=memory.features).eval()
    assert loaded.tokenizer("ab", add_special_tokens=False)["input_ids"] == memory.tokenizer("ab")["input_ids"]
    q_mem, q_load = memory.qwen.state_dict(), loaded.qwen.state_dict()
    assert q_mem.keys() == q_load.keys()
    for k in q_mem:
        assert torch.equal(q_mem[k], q_load[k]), k
    loaded.branches.load_state_dict(memory.branches.state_dict())
    td = image_td(memory, B=2)
    torch.testing.assert_close(run(loaded, td)["context", "hidden"], run(memory, td)["context", "hidden"])


def test_tokenizer_mismatch_is_an_error():
    from transformers import Qwen3VLModel

    qc = tiny_qwen3vl_config(QwenArch())
    qc.image_token_id = 7
    with pytest.raises(ValueError, match="image_token_id"):
        HistoryEncoder(config(), qwen=Qwen3VLModel(qc))


# ---------------------------------------------------------------------------------------------- checkpoints, caching


@pytest.mark.parametrize("features", ["codec", "dinov3"])
def test_save_load_roundtrip(tmp_path, features):
    extra = dict(image_size=64, dinov3_arch=SMALL_DINO) if features == "dinov3" else {}
    enc = HistoryEncoder(config(features=features, **extra)).eval()
    with torch.no_grad():
        for p in enc.branches.parameters():
            p.add_(0.01)  # not the init: the checkpoint must carry trained weights
    save_history_encoder(tmp_path / "ckpt", enc)
    back = load_history_encoder(tmp_path / "ckpt").eval()
    assert back.config == enc.config and type(back.features) is type(enc.features)
    td = image_td(enc, B=1)
    torch.testing.assert_close(run(back, td)["context", "hidden"], run(enc, td)["context", "hidden"])


def test_backend_is_a_feature_cache_encoder():
    from pact_rl.data.cache import encoder_fingerprint

    backend = CodecPatchFeatures.random(96)
    x = torch.randint(0, 256, (3, 3, 96, 96), dtype=torch.uint8)
    out = backend(x)
    assert out.shape == (3, *backend.feature_shape) == (3, 128, 12, 12) and out.dtype == torch.float32
    fp = encoder_fingerprint(backend, backend.cache_config())
    assert len(fp) == 64 and fp == encoder_fingerprint(backend, backend.cache_config())
    assert math.isfinite(float(out.abs().sum()))


def test_codec_backend_loads_the_trained_codec(tmp_path):
    from pact_rl.modules.codec import CodecConfig, TiTokVAE, save_codec

    torch.manual_seed(0)
    codec = TiTokVAE(CodecConfig.tiny())
    save_codec(tmp_path / "codec", codec)
    enc = HistoryEncoder(config(codec_path=str(tmp_path / "codec")))
    x = torch.randint(0, 256, (2, 3, 96, 96), dtype=torch.uint8)
    torch.testing.assert_close(enc.features(x), codec.patch_grid(x), rtol=0, atol=0)
    with pytest.raises(ValueError, match="takes 96 px images, config.image_size is 64"):
        HistoryEncoder(config(codec_path=str(tmp_path / "codec"), image_size=64))


def test_bfloat16_parameters_give_a_float32_context():
    enc = HistoryEncoder(config(allocation="1:0:1", max_instruction_tokens=4, dtype="bfloat16")).eval()
    assert enc.branches.branches["q16"].weight.dtype == torch.bfloat16
    assert next(enc.qwen.parameters()).dtype == torch.bfloat16
    out = run(enc, image_td(enc, B=1))
    assert out["context", "hidden"].dtype == torch.float32 and torch.isfinite(out["context", "hidden"]).all()


# ------------------------------------------------------------------------------- packed vision attention


@pytest.mark.parametrize("allocation", ["8:6:2", "1:0:2", "0:0:3"])
def test_packed_vision_attention_equals_hf_per_image(allocation):
    """The packed path (one SDPA call per image length) gives HF's per-image result, values and
    gradients, for allocations with three, two and one image length."""
    import dataclasses

    packed = HistoryEncoder(config(allocation=allocation))
    per_image = HistoryEncoder(dataclasses.replace(packed.config, vision_attention="per_image"),
                               features=packed.features)
    per_image.load_state_dict(packed.state_dict())
    assert packed.qwen.visual.config._attn_implementation == "pact_packed_flash_sdpa"
    assert per_image.qwen.visual.config._attn_implementation == "sdpa"
    assert packed.qwen.language_model.config._attn_implementation == "sdpa"
    td = image_td(packed, B=3)
    out = {}
    for name, enc in (("packed", packed), ("per_image", per_image)):
        h = enc(td.clone())["context", "hidden"]
        h.square().mean().backward()
        out[name] = (h.detach(), enc.branches.branches["q16"].weight.grad.clone())
    torch.testing.assert_close(out["packed"][0], out["per_image"][0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["packed"][1], out["per_image"][1], rtol=1e-4, atol=1e-6)


def test_packed_attention_keeps_images_apart():
    """Changing one image of one sample changes no other sample's context."""
    enc = HistoryEncoder(config(allocation="2:1:1")).eval()
    td = image_td(enc, B=2)
    base = run(enc, td)["context", "hidden"]
    td2 = td.clone()
    td2["history", "image", "top"][1, 0] = 255 - td2["history", "image", "top"][1, 0]
    moved = run(enc, td2)["context", "hidden"]
    assert torch.equal(moved[0], base[0]) and not torch.allclose(moved[1], base[1])


def test_bad_vision_attention():
    with pytest.raises(ValueError, match="vision_attention: expected one of"):
        config(vision_attention="batched")


# ----------------------------------------------------------------------------------- proprioceptive state


def test_state_token_is_appended_normalized_and_saved(tmp_path):
    from pact_rl.data.normalizers import Normalizer
    from pact_rl.modules.history import load_history_encoder, save_history_encoder

    enc = HistoryEncoder(config(state_dim=3)).eval()
    assert enc.config.context_length == config().context_length + 1 and enc.config.state_tokens == 1
    norm = Normalizer()
    norm.load_state_dict({"mode": "mean_std", "eps": norm.eps, "mean": torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64),
                          "std": torch.tensor([2.0, 2.0, 2.0], dtype=torch.float64)})
    enc.state_normalizer = norm
    td = image_td(enc, B=2)
    td.set(("observation", "state"), torch.tensor([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]]))
    out = run(enc, td)
    hidden, mask = out["context", "hidden"], out["context", "mask"]
    assert hidden.shape[1] == enc.config.context_length and mask[:, -1].all()
    w, b = enc.state_embed.weight, enc.state_embed.bias
    torch.testing.assert_close(hidden[0, -1], b.detach())  # normalized state 0 -> the bias alone
    torch.testing.assert_close(hidden[1, -1], (w @ torch.ones(3) + b).detach())  # (x - mean) / std = 1
    save_history_encoder(tmp_path / "h", enc)
    again = load_history_encoder(tmp_path / "h").eval()
    torch.testing.assert_close(run(again, td)["context", "hidden"], hidden)


def test_state_input_errors():
    enc = HistoryEncoder(config(state_dim=3)).eval()
    td = image_td(enc, B=2)
    with pytest.raises(ValueError, match=r"\('observation', 'state'\): expected the current state"):
        run(enc, td)  # missing
    td.set(("observation", "state"), torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"float \[\*B, 3\] = \[2, 3\].*got torch.float32 \[2, 4\]"):
        run(enc, td)
    with pytest.raises(ValueError, match="state_dim: expected an int >= 0"):
        config(state_dim=-1)

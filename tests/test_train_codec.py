"""Codec training recipe (CI smoke run with a tiny codec, resume), image metrics, codec benchmark."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from pact_rl.metrics import psnr, psnr_from_mse, ssim

RECIPES = Path(__file__).resolve().parents[1] / "recipes"

# a very small codec at the test dataset's 32 px: the tiny preset with fewer/narrower blocks
TINY = ["--set", "codec.overrides.image_size=32", "--set", "codec.overrides.width=32",
        "--set", "codec.overrides.decoder_width=32", "--set", "codec.overrides.depth=1",
        "--set", "codec.overrides.decoder_depth=1", "--set", "train.batch_size=8",
        "--set", "train.ckpt_every=2", "--set", "train.log_every=1", "--set", "eval.max_frames=16",
        "--set", "eval.batch_size=8", "--set", "eval.sheet_images=4",
        "--set", "optim.warmup_steps=2", "--set", "loss.ssim_weight=0.1"]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def train_codec():
    return _load("train_codec")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from pact_rl.data.record import collect

    root = tmp_path_factory.mktemp("codec_ds") / "transfer_cube"
    collect("transfer_cube", out=root, episodes=2, seed=0, cameras=("top", "left_wrist"),
            image_size=32, vcodec="libx264")
    return root


# ------------------------------------------------------------------------------------- metrics
def test_psnr_ssim_identical():
    x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    assert torch.isinf(psnr(x, x)).all() and (psnr(x, x) > 0).all()
    assert torch.allclose(ssim(x, x), torch.ones(2), atol=1e-6)
    u8 = (x * 255).to(torch.uint8)
    assert torch.allclose(ssim(u8, u8), torch.ones(2), atol=1e-6)


def test_psnr_known_noise():
    x = torch.full((1, 3, 8, 8), 0.5)
    sign = (torch.arange(64).view(8, 8) % 2 * 2 - 1).float()  # +-1 checkerboard rows
    y = x + 0.1 * sign  # |error| = 0.1 everywhere -> MSE 0.01 -> 20 dB
    assert psnr(x, y).item() == pytest.approx(20.0, abs=1e-4)
    assert psnr(x, x + 0.01).item() == pytest.approx(40.0, abs=1e-3)
    assert psnr(x * 255, (x + 0.1) * 255, data_range=255).item() == pytest.approx(20.0, abs=1e-3)
    assert psnr_from_mse(0.001) == pytest.approx(30.0) and math.isinf(psnr_from_mse(0.0))


def test_ssim_known_answers():
    # constant images a, b: variances 0, so SSIM = (2ab + C1) / (a^2 + b^2 + C1)
    a, b, c1 = 0.5, 0.3, 0.01 ** 2
    s = ssim(torch.full((1, 3, 16, 16), a), torch.full((1, 3, 16, 16), b)).item()
    assert s == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), rel=1e-5)
    # an image against its negative (zero-mean structure flipped) is strongly dissimilar
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 1, 32, 32, generator=g)
    assert ssim(x, 1 - x).item() < 0
    # monotone in the noise level; differentiable
    n = torch.randn(1, 1, 32, 32, generator=g)
    s1, s2 = ssim(x, x + 0.05 * n).item(), ssim(x, x + 0.2 * n).item()
    assert 1 > s1 > s2
    y = x.clone().requires_grad_(True)
    (1 - ssim(x + 0.1 * n, y)).sum().backward()
    assert torch.isfinite(y.grad).all() and y.grad.abs().sum() > 0


def test_ssim_is_float32_under_bf16_autocast():
    """Flat images: in bf16 the variances cancel to <= 0 and SSIM came out inf; it is computed in
    float32 whatever the autocast state or the input dtype."""
    g = torch.Generator().manual_seed(2)
    x = torch.full((2, 3, 24, 24), 0.4) + 0.002 * torch.rand(2, 3, 24, 24, generator=g)
    y = x + 0.01 * torch.rand(2, 3, 24, 24, generator=g)
    ref = ssim(x, y)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under = ssim(x, y)
    assert under.dtype == torch.float32 and torch.allclose(under, ref, atol=1e-6)
    low = ssim(x.bfloat16(), y.bfloat16())
    assert torch.isfinite(low).all() and low.dtype == torch.float32


def test_masked_psnr_known_answers():
    """Errors only inside the mask: the masked PSNR is that error's; outside only: inf; empty
    mask: NaN; pooled over a batch weighs every masked pixel once."""
    from pact_rl.metrics import masked_mse, masked_psnr, object_psnr_summary, pooled_masked_psnr

    x = torch.full((2, 3, 8, 8), 0.5)
    mask = torch.zeros(2, 8, 8, dtype=torch.bool)
    mask[0, 2:4, 2:4] = True           # 4 pixels
    mask[1, 0:4, 0:4] = True           # 16 pixels
    y = x.clone()
    y[0, :, 2:4, 2:4] += 0.1           # MSE 0.01 on image 0's mask -> 20 dB
    y[1, :, 0:4, 0:4] += 0.01          # MSE 1e-4 on image 1's mask -> 40 dB
    y[:, :, 6:, 6:] = 0.0              # big errors outside both masks: not counted
    p = masked_psnr(y, x, mask)
    assert p.tolist() == pytest.approx([20.0, 40.0], abs=1e-4)
    mse, pixels = masked_mse(y, x, mask)
    assert pixels.tolist() == [4, 16] and mse.tolist() == pytest.approx([1e-2, 1e-4], rel=1e-4)
    # pooled: (4 * 0.01 + 16 * 1e-4) / 20 px = 0.00208
    assert pooled_masked_psnr(y, x, mask) == pytest.approx(10 * math.log10(1 / 0.00208), abs=1e-3)
    assert masked_psnr(y[0], x[0], mask[0]).shape == (1,)  # one image [C, H, W] + mask [H, W]
    off = torch.zeros(8, 8, dtype=torch.bool)
    off[0, 0] = True
    assert torch.isinf(masked_psnr(x[:1], x[:1], off)).all()
    assert torch.isnan(masked_psnr(x[:1], y[:1], torch.zeros(1, 8, 8, dtype=torch.bool))).all()
    s = object_psnr_summary(y, x, torch.stack([mask[0], torch.zeros(8, 8, dtype=torch.bool)]))
    assert s["object_frames"] == 1 and s["psnr_object"] == pytest.approx(20.0, abs=1e-4)
    assert s["object_pixels"] == 4.0
    assert object_psnr_summary(y, x, torch.zeros(2, 8, 8, dtype=torch.bool))["psnr_object"] is None
    with pytest.raises(ValueError, match=r"mask: expected shape \[B, H, W\] = \[2, 8, 8\]"):
        masked_psnr(y, x, mask[:, :4])
    with pytest.raises(ValueError, match="mask: expected a bool tensor"):
        masked_psnr(y, x, mask.float())


# ------------------------------------------------------------------------------------- object loss
def _batch(seed=0, n=4, size=16):
    g = torch.Generator().manual_seed(seed)
    images = (torch.rand(n, 3, size, size, generator=g) * 255).round().to(torch.uint8)
    out = {"recon": torch.rand(n, 3, size, size, generator=g), "mean": torch.randn(n, 8, 4, generator=g),
           "logvar": torch.randn(n, 8, 4, generator=g) - 4}
    masks = torch.zeros(n, size, size, dtype=torch.bool)
    masks[:, 5:8, 6:10] = True
    return out, images, masks


@pytest.mark.parametrize("recon", ["l1", "l2"])
def test_object_weight_zero_is_the_plain_loss_bit_for_bit(train_codec, recon):
    """loss.object_weight = 0 (the default) gives today's loss exactly, masks or not."""
    from pact_rl.metrics import ssim

    out, images, masks = _batch()
    cfg = train_codec.LossConfig(recon=recon, ssim_weight=0.1)
    assert cfg.object_weight == 0.0 and cfg.object_dilate == 0
    target = images.float() / 255.0
    rec = F.l1_loss(out["recon"], target) if recon == "l1" else F.mse_loss(out["recon"], target)
    kl = 0.5 * (out["mean"].pow(2) + out["logvar"].exp() - 1.0 - out["logvar"]).mean()
    want = rec + cfg.kl_weight * kl + 0.1 * (1.0 - ssim(out["recon"].clamp(0, 1), target).mean())
    loss_fn = train_codec.make_loss(cfg)
    for m in (None, masks):
        total, terms = loss_fn(out, images, m)
        assert torch.equal(total, want) and "object_pixels" not in terms


@pytest.mark.parametrize("recon", ["l1", "l2"])
def test_object_weight_scales_the_error_on_object_pixels(train_codec, recon):
    """A reconstruction wrong only on object pixels: its reconstruction term scales by (1 + w);
    wrong only elsewhere: unchanged; the gradient on object pixels is (1 + w) times the plain one."""
    out, images, masks = _batch()
    target = images.float() / 255.0
    w = 20.0
    plain = train_codec.make_loss(train_codec.LossConfig(recon=recon, kl_weight=0.0))
    weighted = train_codec.make_loss(train_codec.LossConfig(recon=recon, kl_weight=0.0, object_weight=w))
    for where, factor in ((masks, 1.0 + w), (~masks, 1.0)):
        recon_img = target.clone()
        recon_img[where.unsqueeze(1).expand_as(target)] += 0.05
        o = {**out, "recon": recon_img.requires_grad_(True)}
        l0, _ = plain(o, images, masks)
        g0, = torch.autograd.grad(l0, o["recon"])
        l1, terms = weighted(o, images, masks)
        g1, = torch.autograd.grad(l1, o["recon"])
        assert l1.item() == pytest.approx(factor * l0.item(), rel=1e-5)
        inside = masks.unsqueeze(1).expand_as(target)
        assert torch.allclose(g1[inside], (1 + w) * g0[inside]) and torch.allclose(g1[~inside], g0[~inside])
        assert terms["object_pixels"] == pytest.approx(masks.float().mean().item())
    with pytest.raises(ValueError, match="needs the batch's object masks"):
        weighted(out, images, None)


def test_object_dilate_grows_the_weighted_region(train_codec):
    masks = torch.zeros(1, 9, 9, dtype=torch.bool)
    masks[0, 4, 4] = True
    wmap = train_codec.object_weight_map(masks, 3.0, dilate=1)
    assert wmap.shape == (1, 1, 9, 9) and (wmap[0, 0, 3:6, 3:6] == 4.0).all() and wmap.sum() == 81 + 3 * 9
    assert train_codec.object_weight_map(masks, 3.0).sum() == 81 + 3


def test_object_loss_settings_are_checked(train_codec):
    from pact_rl.errors import UsageError

    with pytest.raises(UsageError, match="^loss.object_weight: expected a finite number >= 0, got -1"):
        train_codec.make_loss(train_codec.LossConfig(object_weight=-1.0))
    with pytest.raises(UsageError, match="^loss.object_dilate: expected an integer >= 0"):
        train_codec.make_loss(train_codec.LossConfig(object_weight=1.0, object_dilate=1.5))


# ------------------------------------------------------------------------------------- config
def test_config_file_matches_dataclass(train_codec):
    on_file = json.loads((RECIPES / "train_codec.json").read_text())
    assert train_codec.config_from_dict(on_file) == train_codec.TrainCodecConfig()


def test_cli_overrides(train_codec, tmp_path):
    cfg, resume = train_codec.parse_config(["--root", "x", "--set", "optim.lr=3e-4",
                                            "--set", "loss.recon=l2", "--max-steps", "7",
                                            "--set", "codec.overrides.image_size=32", "--bf16"])
    assert (cfg.optim.lr, cfg.loss.recon, cfg.train.max_steps, cfg.train.bf16) == (3e-4, "l2", 7, True)
    assert cfg.codec.overrides == {"image_size": 32} and not resume
    for extra, want in (([], "auto"), (["--bf16", "false"], False), (["--no-bf16"], False),
                        (["--bf16", "auto"], "auto"), (["--bf16", "true"], True)):
        assert train_codec.parse_config(["--root", "x", *extra])[0].train.bf16 == want, extra
    with pytest.raises(ValueError, match="train.bf16: expected auto, true or false"):
        train_codec.parse_config(["--root", "x", "--set", "train.bf16=2"])
    with pytest.raises(ValueError, match="unknown field"):
        train_codec.parse_config(["--root", "x", "--set", "optim.lrr=1"])
    with pytest.raises(SystemExit):
        train_codec.parse_config([])  # --root (or --record-dir) required


# ------------------------------------------------------------------------------------- training
def test_train_smoke_and_resume(train_codec, dataset, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--root", str(dataset), "--out", str(out), *TINY]
    r1 = train_codec.cli([*args, "--max-steps", "3"])
    assert r1["step"] == 3 and math.isfinite(r1["train"]["loss"])
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["step-00000002", "step-00000003"]
    last = out / "checkpoints" / "step-00000003"
    assert {p.name for p in last.iterdir()} == {"codec.safetensors", "codec.json", "train_state.pt"}
    from pact_rl.modules.codec import load_codec

    assert load_codec(last / "codec").config.image_size == 32
    assert 0 < r1["eval"]["ssim"] <= 1 and math.isfinite(r1["eval"]["psnr"])
    assert Path(r1["eval"]["sheet"]).exists()
    text = capsys.readouterr().out
    assert "held-out PSNR" in text and "SSIM" in text

    with pytest.raises(FileExistsError, match="--resume"):  # never overwrites a run silently
        train_codec.cli([*args, "--max-steps", "5"])
    r2 = train_codec.cli([*args, "--max-steps", "5", "--resume"])
    assert r2["step"] == 5
    assert "at step 3" in capsys.readouterr().out
    assert (out / "checkpoints" / "step-00000005").exists()
    steps = [json.loads(line)["train"]["step"] for line in (out / "metrics.jsonl").read_text().splitlines()
             if "train" in json.loads(line)]
    assert steps == [1, 2, 3, 4, 5]  # the resumed run continued at step 4


def test_train_with_object_weight_records_it(train_codec, dataset, tmp_path, capsys):
    """A CI-sized run with loss.object_weight > 0: masks rendered once (cached under
    data.cache_root), the weighted loss logged, held-out psnr_object reported, and the setting in
    run.json; a second run reuses the masks."""
    out = tmp_path / "obj"
    args = ["--root", str(dataset), *TINY, "--set", "loss.object_weight=20", "--set", "loss.object_dilate=1",
            "--set", f"data.cache_root={tmp_path / 'cache'}", "--max-steps", "2"]
    r = train_codec.cli([*args, "--out", str(out)])
    assert r["step"] == 2 and math.isfinite(r["train"]["loss"]) and 0 < r["train"]["object_pixels"] < 0.2
    ev = r["eval"]
    assert ev["object_frames"] > 0 and math.isfinite(ev["psnr_object"]) and math.isfinite(ev["psnr_object_pooled"])
    assert ev["object_pixels"] >= 1
    rec = json.loads((out / "run.json").read_text())["runs"][0]["objects"]
    assert rec["object_weight"] == 20 and rec["object_dilate"] == 1 and rec["eval_object_psnr"]
    assert rec["mask_cache"].startswith("object-masks-") and 0 < rec["train_object_pixel_fraction"] < 0.05
    assert json.loads((out / "config.json").read_text())["loss"]["object_weight"] == 20
    cache = tmp_path / "cache" / rec["mask_cache"]
    files = sorted(p.relative_to(cache).as_posix() for p in cache.rglob("*.npy"))
    assert files == [f"{cam}/episode_00000{e}.npy" for cam in ("left_wrist", "top") for e in (0, 1)]
    text = capsys.readouterr().out
    assert "object-weighted loss: w = 20" in text and "object PSNR" in text
    stamp = {f: (cache / f).stat().st_mtime_ns for f in files}
    train_codec.cli([*args, "--out", str(tmp_path / "obj2"), "--max-steps", "1"])
    assert {f: (cache / f).stat().st_mtime_ns for f in files} == stamp  # rendered once


def test_object_weight_needs_simulator_states(train_codec, dataset, tmp_path):
    import shutil

    from pact_rl.errors import UsageError

    bare = tmp_path / "bare"
    shutil.copytree(dataset, bare)
    (bare / "meta" / "pact_rl.json").unlink()
    with pytest.raises(UsageError, match="^loss.object_weight: expected 0 for a dataset without simulator states"):
        train_codec.cli(["--root", str(bare), "--out", str(tmp_path / "r"), *TINY, "--set", "loss.object_weight=5",
                         "--max-steps", "1"])


def test_codec_init_starts_from_a_codec(train_codec, dataset, tmp_path):
    """codec.init loads the codec's weights and config (here a train_codec checkpoint)."""
    from pact_rl.errors import UsageError
    from pact_rl.modules.codec import codec_fingerprint, load_codec

    first = train_codec.cli(["--root", str(dataset), "--out", str(tmp_path / "a"), *TINY, "--max-steps", "1"])
    init = Path(first["checkpoint"])
    cfg, _ = train_codec.parse_config(["--root", str(dataset), "--set", f"codec.init={init}"])
    model = train_codec.make_model(cfg.codec, "cpu")
    start = load_codec(init / "codec")
    assert codec_fingerprint(model) == codec_fingerprint(start) and model.training
    assert all(p.requires_grad for p in model.parameters())
    with pytest.raises(UsageError, match="^codec.overrides: expected {} with codec.init"):
        train_codec.make_model(train_codec.CodecSection(init=str(init), overrides={"depth": 1}), "cpu")


def test_resume_is_exact(train_codec, dataset, tmp_path):
    """5 steps straight == 3 steps, then resume from the step-3 checkpoint to 5 (same weights)."""
    def fp(path):
        return json.loads((path / "codec.json").read_text())["fingerprint"]

    a = ["--root", str(dataset), *TINY, "--set", "train.ckpt_every=3", "--max-steps", "5"]
    train_codec.cli([*a, "--out", str(tmp_path / "a")])
    straight = fp(tmp_path / "a" / "checkpoints" / "step-00000005")
    import shutil

    shutil.rmtree(tmp_path / "a" / "checkpoints" / "step-00000005")
    train_codec.cli([*a, "--out", str(tmp_path / "a"), "--resume"])
    assert fp(tmp_path / "a" / "checkpoints" / "step-00000005") == straight


def test_resume_without_checkpoint_fails(train_codec, dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train_codec.cli(["--root", str(dataset), "--out", str(tmp_path / "none"), *TINY,
                         "--max-steps", "1", "--resume"])


def test_frame_batches_resume():
    from_mod = _load("train_codec")
    frames = torch.arange(10, dtype=torch.uint8).view(10, 1, 1, 1).expand(10, 3, 2, 2)
    a = from_mod.FrameBatches(frames, 4, seed=0)
    [a.next() for _ in range(3)]
    state = a.state_dict()
    nxt = [a.next()[:, 0, 0, 0].tolist() for _ in range(3)]
    b = from_mod.FrameBatches(frames, 4, seed=123)
    b.load_state_dict(state)
    assert [b.next()[:, 0, 0, 0].tolist() for _ in range(3)] == nxt
    c = from_mod.FrameBatches(frames, 4, seed=0)
    epoch = sorted(sum((c.next()[:, 0, 0, 0].tolist() for _ in range(2)), []))
    assert len(set(epoch)) == 8  # no repeats within an epoch


# ------------------------------------------------------------------------------------- benchmark
def test_benchmark_codec_smoke(tmp_path, capsys):
    bench = _load("benchmark_codec")
    r = bench.main(["--preset", "tiny", "--batch-sizes", "1", "2", "--iters", "1", "--warmup", "0",
                    "--repeats", "1", "--train-batch", "2", "--json", str(tmp_path / "b.json")])
    assert [(row["batch"], row["op"]) for row in r["rows"]] == [(1, "encode"), (1, "decode"),
                                                                 (2, "encode"), (2, "decode"),
                                                                 (2, "train")]
    for row in r["rows"]:
        assert row["fp32"] > 0 and row["bf16"] > 0 and row["ratio"] == row["bf16"] / row["fp32"]
    assert "bf16/fp32" in capsys.readouterr().out and (tmp_path / "b.json").exists()


def test_records_its_own_dataset(train_codec, tmp_path):
    """Without --root, --record-dir records a small dataset (here 1 episode at 32 px) and reuses it."""
    ds = tmp_path / "own_ds"
    args = ["--record-dir", str(ds), "--out", str(tmp_path / "run"), *TINY,
            "--set", "data.record_episodes=1", "--set", "data.record_image_size=32",
            "--set", "data.cameras=[\"top\"]", "--max-steps", "1"]
    r = train_codec.cli(args)
    assert r["step"] == 1 and (ds / "meta" / "info.json").exists()
    assert r["eval"] == {}  # a one-episode dataset has no held-out episode
    mtime = (ds / "meta" / "info.json").stat().st_mtime
    train_codec.cli([*args[:2], "--out", str(tmp_path / "run2"), *args[4:]])
    assert (ds / "meta" / "info.json").stat().st_mtime == mtime  # reused, not re-recorded


def test_bf16_step_and_attention_choice(train_codec, dataset, tmp_path):
    r = train_codec.cli(["--root", str(dataset), "--out", str(tmp_path / "bf"), *TINY,
                         "--max-steps", "2", "--bf16"])
    assert r["step"] == 2 and math.isfinite(r["train"]["loss"]) and r["eval"]["ssim"] > -1
    # --bf16 forces bf16; run.json records the choice and why, one entry per invocation
    runs = json.loads((tmp_path / "bf" / "run.json").read_text())["runs"]
    assert len(runs) == 1 and runs[0]["precision"] == r["precision"]
    assert (r["precision"]["bf16"], r["precision"]["requested"]) == (True, "true")
    assert "CPU capability" in r["precision"]["reason"] and runs[0]["cpu_capability"]
    with pytest.raises(ValueError, match="sdpa_backend"):
        train_codec.autocast("cpu", True, "flashy")
    q = torch.randn(1, 1, 4, 8, requires_grad=True)
    for backend in ("auto", "default", "math"):  # all give the same attention
        with train_codec.autocast("cpu", False, backend):
            y = torch.nn.functional.scaled_dot_product_attention(q, q, q)
        assert torch.allclose(y, torch.nn.functional.scaled_dot_product_attention(q, q, q), atol=1e-6)

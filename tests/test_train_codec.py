"""Codec training recipe (CI smoke run with a tiny codec, resume), image metrics, codec benchmark."""

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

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

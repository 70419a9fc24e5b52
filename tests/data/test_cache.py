"""Feature cache: built once and reused, invalidated by weights/config/dataset changes, crash-safe,
exact features, and a drop-in FrameSource for WindowSampler."""

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pact_rl.data import video
from pact_rl.data.cache import (CachedFrameSource, FeatureCache, dataset_fingerprint,
                                default_cache_root, encoder_fingerprint)
from pact_rl.data.lerobot import LeRobotWriter, open_dataset
from pact_rl.data.windows import DecodedFrameSource, WindowSampler, WindowSpec

CAMERAS = ("top", "wrist")
LENGTHS = (20, 32, 27)
CONFIG = {"input": 32, "patch": 8, "normalize": "unit"}


class CountingEncoder(torch.nn.Module):
    """uint8 [B, 3, 32, 32] -> float [B, 4, 4, 4]: one 8x8 patch conv; counts its calls and, with
    ``crash_at``, raises on that call (a build that dies midway)."""

    def __init__(self, seed: int = 0, crash_at: int | None = None):
        super().__init__()
        torch.manual_seed(seed)
        self.conv = torch.nn.Conv2d(3, 4, kernel_size=8, stride=8)
        self.calls = 0
        self.crash_at = crash_at

    def forward(self, x):
        assert x.dtype == torch.uint8 and x.shape[1:] == (3, 32, 32)
        assert not self.training and not torch.is_grad_enabled()
        self.calls += 1
        if self.calls == self.crash_at:
            raise RuntimeError("simulated crash")
        return self.conv(x.float() / 255.0)


def write_dataset(root, seed: int):
    rng = np.random.default_rng(seed)
    features = {"observation.state": {"dtype": "float32", "shape": [4], "names": None},
                "action": {"dtype": "float32", "shape": [3], "names": None}}
    features |= {f"observation.images.{c}": {"dtype": "video", "shape": [32, 32, 3], "names": None}
                 for c in CAMERAS}
    writer = LeRobotWriter(root, fps=10, features=features, vcodec="libx264")
    for e, n in enumerate(LENGTHS):
        # smooth moving gradients: a realistic (compressible) image, different in every frame
        yy, xx = np.mgrid[0:32, 0:32]
        t = np.arange(n)[:, None, None]
        videos = {f"observation.images.{c}": np.stack(
            [(xx * (4 + k) + yy * j + t * (3 + e) + rng.integers(0, 64)) % 256 for k in range(3)],
            -1).astype(np.uint8) for j, c in enumerate(CAMERAS)}
        writer.add_episode({"observation.state": rng.normal(size=(n, 4)),
                            "action": rng.normal(size=(n, 3))}, videos, task=f"task {e % 2}")
    return open_dataset(writer.finalize())


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "tiny", seed=0)


def build(dataset, encoder, cache_root, config=CONFIG, **kw):
    return FeatureCache.open_or_build(dataset, encoder, config=config, name="tiny",
                                      cache_root=cache_root, batch_size=16, **kw)


def test_built_once_then_reused(dataset, tmp_path):
    enc = CountingEncoder()
    cache = build(dataset, enc, tmp_path)
    assert cache.built and enc.calls > 0
    assert cache.root.parent == tmp_path and cache.root.name == f"tiny-{cache.fingerprint[:16]}"
    assert cache.cameras == list(CAMERAS) and cache.num_frames == sum(LENGTHS)
    assert cache.feature_shape("top") == (4, 4, 4) and cache.dtype == torch.float32
    meta = json.loads((cache.root / "meta.json").read_text())
    assert meta["complete"] is True and meta["cameras"]["top"]["shape"] == [sum(LENGTHS), 4, 4, 4]
    # another run: same weights (a fresh module) and an equal config -> reused, no encoder call
    again = CountingEncoder()
    reused = build(dataset, again, tmp_path, config=dict(reversed(CONFIG.items())))
    assert not reused.built and again.calls == 0 and reused.root == cache.root
    torch.testing.assert_close(reused.features["wrist"][:], cache.features["wrist"][:])


def test_invalidated_by_weights_config_dataset(dataset, tmp_path):
    base = build(dataset, CountingEncoder(), tmp_path)
    enc = CountingEncoder()
    with torch.no_grad():
        enc.conv.weight[0, 0, 0, 0] += 1e-3
    changed_weights = build(dataset, enc, tmp_path)
    assert changed_weights.built and enc.calls > 0 and changed_weights.root != base.root
    changed_config = build(dataset, CountingEncoder(), tmp_path, config={**CONFIG, "patch": 16})
    assert changed_config.built and changed_config.root not in (base.root, changed_weights.root)
    half = build(dataset, CountingEncoder(), tmp_path, dtype=torch.float16)
    assert half.built and half.features["top"].dtype == torch.float16
    torch.testing.assert_close(half.features["top"][:].float(), base.features["top"][:],
                               atol=2e-3, rtol=2e-3)
    # old caches stay until pruned
    others = {changed_weights.root, changed_config.root, half.root}
    assert all(p.exists() for p in others)
    assert set(base.prune()) == others and base.root.exists()
    assert not any(p.exists() for p in others)


def test_rerecorded_dataset_changes_fingerprint(dataset, tmp_path):
    other = write_dataset(tmp_path / "rerecorded", seed=1)  # same lengths, new content
    assert [e["length"] for e in other.episodes] == [e["length"] for e in dataset.episodes]
    assert dataset_fingerprint(other) != dataset_fingerprint(dataset)
    assert dataset_fingerprint(open_dataset(dataset.root)) == dataset_fingerprint(dataset)
    cache = build(dataset, CountingEncoder(), tmp_path / "cache")
    with pytest.raises(ValueError, match="another dataset"):
        CachedFrameSource(cache, other)
    assert build(other, CountingEncoder(), tmp_path / "cache").root != cache.root


def test_half_built_cache_is_rebuilt(dataset, tmp_path):
    with pytest.raises(RuntimeError, match="simulated crash"):
        build(dataset, CountingEncoder(crash_at=3), tmp_path)
    (half,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert json.loads((half / "meta.json").read_text())["complete"] is False
    enc = CountingEncoder()
    cache = build(dataset, enc, tmp_path)
    assert cache.built and enc.calls > 0 and cache.root == half
    # a complete meta.json with a truncated feature file is not trusted either
    with open(cache.root / "top.mmap", "r+b") as f:
        f.truncate(100)
    enc = CountingEncoder()
    assert build(dataset, enc, tmp_path).built and enc.calls > 0


def test_no_video_decoded_after_the_build(dataset, tmp_path, monkeypatch):
    build(dataset, CountingEncoder(), tmp_path)

    def no_decoding(*args, **kwargs):
        raise AssertionError("video decoded outside the cache build")

    monkeypatch.setattr(video, "decode_frames", no_decoding)
    cache = build(dataset, CountingEncoder(), tmp_path)
    assert not cache.built
    sampler = WindowSampler(CachedFrameSource(cache, dataset), WindowSpec(history=3, horizon=4),
                            batch_size=16, seed=0)
    assert sum(b.batch_size[0] for b in sampler) == sum(LENGTHS)  # every frame a current frame


def test_features_equal_encoder_of_decoded_frames(dataset, tmp_path):
    enc = CountingEncoder()
    source = CachedFrameSource(build(dataset, enc, tmp_path), dataset)
    assert source.lengths == dict(enumerate(LENGTHS))
    enc.eval()
    for e, n in enumerate(LENGTHS):
        decoded = dataset.episode(e)
        frames = np.random.default_rng(e).permutation(n)[: n // 2]
        got = source.gather(e, frames)
        assert got.batch_size == (len(frames),)
        sel = torch.from_numpy(frames)
        for cam in CAMERAS:
            with torch.no_grad():
                want = enc(decoded["observation", "image", cam][sel])
            torch.testing.assert_close(got["observation", "features", cam], want, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(got["observation", "state"], decoded["observation", "state"][sel])
        torch.testing.assert_close(got["action"], decoded["action"][sel])
        assert got.get("language_instruction").tolist() == [f"task {e % 2}"] * len(frames)
    source._language[1] = "another task"  # an instruction change within an episode
    assert source.gather(0, np.array([2, 1, 1])).get("language_instruction").tolist() == [
        "task 0", "another task", "another task"]
    with pytest.raises(IndexError):
        source.gather(0, np.array([LENGTHS[0]]))


def test_cached_source_matches_decoded_source_in_window_sampler(dataset, tmp_path):
    enc = CountingEncoder()
    cached = CachedFrameSource(build(dataset, enc, tmp_path), dataset, episodes=[0, 2],
                               feature_key=("observation", "latent"))
    assert enc.training  # the build restored the encoder's mode
    enc.eval()
    decoded = DecodedFrameSource(dataset, episodes=[0, 2])
    spec = WindowSpec(history=4, stride=2, horizon=5)
    a = WindowSampler(cached, spec, batch_size=8, seed=3)
    b = WindowSampler(decoded, spec, batch_size=8, seed=3)
    assert len(a) == len(b)
    for ba, bb in zip(a, b):
        assert ba.batch_size == bb.batch_size
        keys_a = {k if isinstance(k, tuple) else (k,) for k in ba.keys(True, True)}
        keys_b = {k if isinstance(k, tuple) else (k,) for k in bb.keys(True, True)}
        images = {k for k in keys_b if k[-3:-1] == ("observation", "image")}
        assert keys_a == (keys_b - images) | {k[:-2] + ("latent", k[-1]) for k in images}
        for k in keys_b - images - {("language_instruction",)}:
            torch.testing.assert_close(ba[k], bb[k])
        assert ba["language_instruction"] == bb["language_instruction"]
        for k in images:
            img = bb[k]  # [B, N or H, 3, 32, 32]
            with torch.no_grad():
                want = enc(img.flatten(0, 1)).unflatten(0, img.shape[:2])
            torch.testing.assert_close(ba[k[:-2] + ("latent", k[-1])], want, atol=1e-6, rtol=1e-6)


@dataclasses.dataclass
class EncoderConfig:
    input: int = 32
    patch: int = 8
    normalize: str = "unit"


def test_encoder_fingerprint():
    a, b = CountingEncoder(seed=0), CountingEncoder(seed=0)
    fp = encoder_fingerprint(a, CONFIG)
    assert len(fp) == 64 and fp == encoder_fingerprint(b, dict(sorted(CONFIG.items())))
    assert encoder_fingerprint(a, EncoderConfig()) == fp  # a dataclass hashes as its dict
    assert encoder_fingerprint(CountingEncoder(seed=1), CONFIG) != fp
    assert encoder_fingerprint(a, {**CONFIG, "input": 64}) != fp
    a.conv.register_buffer("scale", torch.ones(1))
    assert encoder_fingerprint(a, CONFIG) != fp  # buffers count
    with pytest.raises(TypeError, match="canonical JSON"):
        encoder_fingerprint(b, {"fn": object()})


def test_default_cache_root(monkeypatch, tmp_path):
    monkeypatch.setenv("PACT_RL_CACHE", str(tmp_path / "c"))
    assert default_cache_root() == tmp_path / "c"
    monkeypatch.delenv("PACT_RL_CACHE")
    assert default_cache_root().parts[-2:] == (".cache", "pact_rl")


def test_bad_arguments(dataset, tmp_path):
    with pytest.raises(ValueError, match="cameras"):
        build(dataset, CountingEncoder(), tmp_path, cameras=["nope"])
    with pytest.raises(ValueError, match="name"):
        FeatureCache.open_or_build(dataset, CountingEncoder(), config=CONFIG, name="a/b",
                                   cache_root=tmp_path)
    with pytest.raises(ValueError, match="encoder must map"):
        build(dataset, torch.nn.Flatten(0), tmp_path)


def test_benchmark_recipe_runs(dataset, tmp_path):
    path = Path(__file__).parents[2] / "recipes" / "benchmark_data.py"
    spec = importlib.util.spec_from_file_location("benchmark_data", path)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    out = recipe.main(["--root", str(dataset.root), "--cache-root", str(tmp_path), "--history", "2",
                       "--horizon", "3", "--batch-size", "8", "--cached-batches", "3",
                       "--decoded-batches", "1", "--json", str(tmp_path / "bench.json")])
    assert out["cache"]["built"] and out["feature_shape"]["top"] == [16, 2, 2]
    assert out["windows_per_s"]["cached"] > 0 and out["windows_per_s"]["decoded"] > 0
    assert json.loads((tmp_path / "bench.json").read_text())["ratio"] == out["ratio"]

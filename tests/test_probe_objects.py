"""recipes/probe_objects.py: the ridge probe against closed-form answers, the probe beating the
constant predictor where the feature is informative, and the recipe's JSON on a 2-episode dataset."""

import json
import math

import numpy as np
import pytest
import torch

from tests.recipe_loader import load_recipe


@pytest.fixture(scope="module")
def probe():
    return load_recipe("probe_objects")


def test_ridge_path_is_the_closed_form(probe):
    """The dual-form path equals primal ridge on centred data, (Xc^T Xc + lambda I)^-1 Xc^T yc,
    with lambda = alpha * mean squared norm of the centred rows."""
    g = torch.Generator().manual_seed(0)
    x, y, xt = torch.randn(30, 5, generator=g) + 2, torch.randn(30, 2, generator=g), torch.randn(7, 5, generator=g)
    alphas = (1e-3, 0.1, 10.0)
    path = probe.ridge_path(x, y, xt, alphas)
    xd, yd = x.double(), y.double()
    mu, ym = xd.mean(0), yd.mean(0)
    xc = xd - mu
    scale = float(xc.pow(2).sum(1).mean())
    for k, a in enumerate(alphas):
        w = torch.linalg.solve(xc.T @ xc + a * scale * torch.eye(5, dtype=torch.float64), xc.T @ (yd - ym))
        torch.testing.assert_close(path[k], (xt.double() - mu) @ w + ym, rtol=1e-5, atol=1e-6)


def test_probe_beats_the_constant_when_the_feature_is_informative(probe):
    """Features wider than the rows (the dual form's case): a noisy linear image of xy is probed to
    well under the constant predictor's error on held-out groups; pure noise is not."""
    g = torch.Generator().manual_seed(1)
    n_ep, per, d = 6, 40, 500
    xy = torch.rand(n_ep * per, 2, generator=g) * 0.2       # metres
    groups = np.repeat(np.arange(n_ep), per)
    A = torch.randn(2, d, generator=g)
    informative = xy @ A * 10 + 0.05 * torch.randn(len(xy), d, generator=g)
    noise = torch.randn(len(xy), d, generator=g)
    train, test = groups < 4, groups >= 4
    const = probe.rmse_cm(xy[train].mean(0, keepdim=True).expand(int(test.sum()), 2), xy[test])
    assert 4 < const["x"] < 8 and 4 < const["y"] < 8  # a uniform 20 cm range: std ~5.8 cm
    pred, alphas, fitted = probe.fit_ridge(informative[train], xy[train], groups[train], informative[test])
    err = probe.rmse_cm(pred, xy[test])
    assert err["x"] < 0.2 * const["x"] and err["y"] < 0.2 * const["y"] and err["xy"] < 0.2 * const["xy"]
    assert len(alphas) == 2 and all(a in probe.DEFAULT_ALPHAS for a in alphas) and fitted.shape == (160, 2)
    pred_n, _, _ = probe.fit_ridge(noise[train], xy[train], groups[train], noise[test])
    assert probe.rmse_cm(pred_n, xy[test])["xy"] > 0.8 * const["xy"]
    # one training group: contiguous blocks as folds
    one, _, _ = probe.fit_ridge(informative[:per], xy[:per], groups[:per], informative[test])
    assert probe.rmse_cm(one, xy[test])["xy"] < 0.5 * const["xy"]


def test_rmse_cm_known_answer(probe):
    pred = torch.tensor([[0.0, 0.0], [0.03, 0.0]])
    target = torch.tensor([[0.0, 0.04], [0.0, 0.0]])
    r = probe.rmse_cm(pred, target)
    assert r == pytest.approx({"x": math.sqrt(4.5), "y": math.sqrt(8.0), "xy": math.sqrt(12.5)})


@pytest.fixture(scope="module")
def result(probe, tmp_path_factory):
    """The recipe on 2 transfer_cube episodes (top camera, 32 px) with a small random codec."""
    from pact_rl.data.record import collect
    from pact_rl.modules.codec import CodecConfig, TiTokVAE, save_codec

    base = tmp_path_factory.mktemp("probe")
    root = base / "tc"
    collect("transfer_cube", out=root, episodes=2, seed=0, cameras=("top",), image_size=32, vcodec="libx264")
    torch.manual_seed(0)
    codec = TiTokVAE(CodecConfig.tiny(image_size=32, patch_size=8, width=32, depth=1, heads=2, decoder_width=32,
                                      decoder_depth=1, decoder_heads=2))
    save_codec(base / "codec", codec)
    import os

    os.environ["PACT_RL_CACHE"] = str(base / "cache")
    try:
        out = probe.main(["--root", str(root), "--codec", str(base / "codec"), "--out", str(base / "out"),
                          "--frame-stride", "3", "--placed", "24", "--threads", "1"])
    finally:
        os.environ.pop("PACT_RL_CACHE")
    return base, out


def test_recipe_writes_the_json(result):
    base, out = result
    data = json.loads((base / "out" / "probe_objects.json").read_text())
    assert data == json.loads(json.dumps(out))
    assert data["format"] == "pact_rl.probe_objects/1" and data["task"] == "transfer_cube" and data["body"] == "box"
    assert data["cameras"] == ["top"] and data["image_size"] == 32 and data["frame_stride"] == 3
    assert len(data["split"]["train"]) == 1 and len(data["split"]["val"]) == 1
    assert data["frames"]["train"] > 50 and data["frames"]["val"] > 50
    assert set(data["probes"]) == {"patches", "reconstructions", "pixels", "constant"}
    dims = {k: v["dim"] for k, v in data["probes"].items()}
    assert dims == {"patches": 32 * 4 * 4, "reconstructions": 3 * 32 * 32, "pixels": 3 * 32 * 32, "constant": 0}
    for name, p in data["probes"].items():
        assert set(p["rmse_cm"]) == {"x", "y", "xy"} and all(v >= 0 and math.isfinite(v) for v in p["rmse_cm"].values())
        assert p["rmse_cm"]["xy"] == pytest.approx(math.hypot(p["rmse_cm"]["x"], p["rmse_cm"]["y"]))
        assert (p["alpha"] is None) == (name == "constant")
    # the cube moves a few cm in an episode: the constant predictor is off by about that much
    assert 0.5 < data["probes"]["constant"]["rmse_cm"]["xy"] < 30
    rec = data["reconstruction"]
    assert math.isfinite(rec["psnr"]) and rec["object_frames"] > 0 and math.isfinite(rec["psnr_object"])
    assert rec["frames"] == data["frames"]["val"] and rec["object_pixels"] > 0
    assert (base / "cache").is_dir()  # the object masks went to $PACT_RL_CACHE
    placed = data["placed"]
    assert placed["frames"] == {"train": 18, "test": 6} and placed["layout_episode"] == data["split"]["val"][0]
    assert set(placed["probes"]) == set(data["probes"])
    (x0, x1), (y0, y1) = placed["range_xy_m"]
    assert x0 <= x1 and y0 <= y1 and 0 < placed["z_m"] < 0.1
    assert placed["reconstruction"]["object_frames"] == 24  # the cube alone on the table: always in view


def test_config_errors_name_the_field(probe, tmp_path):
    from pact_rl.errors import UsageError

    with pytest.raises(UsageError, match="^frame_stride: expected an integer >= 1, got 0"):
        probe.ProbeConfig(root="r", codec="c", out="o", frame_stride=0)
    with pytest.raises(UsageError, match="^placed: expected 0 or an integer >= 8"):
        probe.ProbeConfig(root="r", codec="c", out="o", placed=3)
    with pytest.raises(UsageError, match="^alphas: expected positive finite numbers"):
        probe.ProbeConfig(root="r", codec="c", out="o", alphas=(0.0,))

"""recipes/forecast_quality.py (issue 12 §4): the object-region projection against rendered red
pixels, the forecast-index / physical-time alignment, the recipe's JSON and sheet, and its reality
frames against a fresh env rolled out with the same actions from the same state."""

import functools
import importlib.util
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
TASK, CAM, SIZE = "transfer_cube", "top", 32


from tests.recipe_loader import load_recipe as _load  # noqa: E402


@pytest.fixture(scope="module")
def fq():
    return _load("forecast_quality")


# ------------------------------------------------------------------------------------ projection
@functools.lru_cache(maxsize=None)
def _cube_env(cam, size=96):
    """One env per camera for the projection tests (each test puts the cube where it needs it)."""
    from pact_rl.envs import make_dm_env

    env = make_dm_env(TASK, cameras=(cam,), image_size=size, seed=1)
    env.reset()
    return env


def _put_cube(env, xyz):
    m, d = env.physics.model.ptr, env.physics.data.ptr
    adr = m.joint("box_joint").qposadr[0]
    d.qpos[adr:adr + 7] = [*xyz, 1, 0, 0, 0]
    mujoco.mj_forward(m, d)


def test_project_points_known_answers():
    """A point on the view axis lands at the image centre; one at the edge of the vertical field of
    view lands on the top border; depth is the distance along the view axis."""
    from pact_rl.envs.projection import project_points

    env = _cube_env(CAM)
    m, d = env.physics.model.ptr, env.physics.data.ptr
    cid = m.camera(CAM).id
    pos, rot = d.cam_xpos[cid], d.cam_xmat[cid].reshape(3, 3)
    half = math.tan(math.radians(m.cam_fovy[cid]) / 2)
    ahead = pos - 0.7 * rot[:, 2]  # the camera looks along -z
    pts = [ahead, ahead + 0.7 * half * rot[:, 1], ahead + 0.7 * half * rot[:, 0]]
    uv, depth = project_points(m, d, CAM, np.array(pts), 96)
    np.testing.assert_allclose(depth, 0.7, atol=1e-9)
    np.testing.assert_allclose(uv, [[48, 48], [48, 0], [96, 48]], atol=1e-6)


@pytest.mark.parametrize("cam,xyz", [("top", (0.1, 0.5, 0.02)), ("top", (0.0, 0.4, 0.1)),
                                     ("top", (0.2, 0.6, 0.02)), ("top", (-0.1, 0.45, 0.25)),
                                     ("left_wrist", (-0.1, 0.45, 0.25))])
def test_projected_box_holds_the_red_cube_pixels(cam, xyz):
    """Render, project the task's object (the red cube): every red pixel (high R, low G/B) is inside
    the box, and the box without margin is tight (each side within 2 px of the red pixels')."""
    from pact_rl.envs.projection import boxes_mask, object_boxes, task_object_bodies

    env = _cube_env(cam)
    _put_cube(env, xyz)
    m, d = env.physics.model.ptr, env.physics.data.ptr
    bodies = task_object_bodies(env.task, m)
    assert bodies == ("box",)
    img = env.task._renderer.render(d)[cam].astype(int)
    red = (img[..., 0] > 120) & (img[..., 1] < 60) & (img[..., 2] < 60)
    assert red.sum() >= 20, "the cube must be in view for this test"
    box = object_boxes(m, d, cam, bodies, 96, margin=0)["box"]
    assert not (red & ~boxes_mask([box], 96)).any(), f"red pixels outside the projected box {box}"
    rows, cols = np.nonzero(red)
    tight = (rows.min(), cols.min(), rows.max() + 1, cols.max() + 1)
    assert np.abs(np.array(box) - np.array(tight)).max() <= 2, (box, tight)
    grown = object_boxes(m, d, cam, bodies, 96, margin=3)["box"]
    assert grown == (max(box[0] - 3, 0), max(box[1] - 3, 0), min(box[2] + 3, 96), min(box[3] + 3, 96))


def test_object_out_of_view_has_no_box():
    from pact_rl.envs.projection import object_boxes

    env = _cube_env("left_wrist")
    _put_cube(env, (0.1, 0.5, 0.02))  # below and behind the left wrist camera at the start pose
    assert object_boxes(env.physics.model.ptr, env.physics.data.ptr, "left_wrist", ("box",), 96)["box"] is None


# ------------------------------------------------------------------------------------ alignment
def test_forecast_index_h_minus_1_is_the_frame_after_h_actions(fq):
    """A forecast equal to the replayed frames scores the PSNR cap and SSIM 1 at every horizon; the
    same frames one step early do not; the persistence baseline compares the decision-time frame."""
    from pact_rl.modules.codec import CodecConfig, TiTokVAE

    rng = np.random.default_rng(0)
    real = rng.integers(0, 256, (16, SIZE, SIZE, 3), dtype=np.uint8)
    now = rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    rep = fq.Replay(now={CAM: now}, real={CAM: real}, boxes={CAM: [[(4, 4, 12, 12)]] * 16})
    codec = TiTokVAE(CodecConfig.tiny(image_size=SIZE, patch_size=8, width=32, depth=1, heads=2, decoder_width=32,
                                      decoder_depth=1, decoder_heads=2)).eval()
    hs = (4, 8, 12, 16)
    recon = fq.codec_reconstruction(codec, rep, CAM, hs, False)
    exact = fq.decision_metrics(fq._chw(real), rep, CAM, recon, hs)
    early = fq.decision_metrics(fq._chw(np.concatenate([now[None], real[:-1]])), rep, CAM, recon, hs)
    for h in ("4", "8", "12", "16"):
        assert exact[h]["forecast"]["psnr"] == fq.PSNR_CAP_DB and exact[h]["forecast"]["ssim"] == pytest.approx(1.0)
        assert exact[h]["object"]["forecast"]["psnr"] == fq.PSNR_CAP_DB and exact[h]["object"]["pixels"] == 64
        assert early[h]["forecast"]["psnr"] < 20
    short = fq.Replay(now={CAM: now}, real={CAM: real[:9]}, boxes={CAM: [[None]] * 9})
    part = fq.decision_metrics(fq._chw(real), short, CAM, fq.codec_reconstruction(codec, short, CAM, hs, False), hs)
    assert sorted(part) == ["4", "8"] and part["4"]["object"] is None  # an ended replay has no later horizons
    x, y = fq._chw(now), fq._chw(real[3])
    assert exact["4"]["persistence"]["mse"] == pytest.approx(float((x - y).pow(2).mean()), rel=1e-6)


# ------------------------------------------------------------------------------------ the recipe
def _normalizer(dim, g):
    from pact_rl.data.normalizers import Normalizer

    return Normalizer("mean_std").load_state_dict(
        {"mode": "mean_std", "eps": 1e-6, "mean": torch.randn(dim, generator=g), "std": 0.5 + torch.rand(dim, generator=g)})


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    """A random joint-variant policy at 32 px (as tests/test_pretrained.py builds one)."""
    from pact_rl.modules.actor import save_policy
    from pact_rl.modules.codec import CodecConfig, TiTokVAE
    from pact_rl.modules.flow import FlowConfig, FlowTransformer
    from pact_rl.modules.history import HistoryEncoder, HistoryEncoderConfig
    from pact_rl.modules.history_features import CodecPatchFeatures
    from pact_rl.modules.history_qwen import QwenArch

    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    codec = TiTokVAE(CodecConfig.tiny(image_size=SIZE, patch_size=8, width=32, depth=1, heads=2, decoder_width=32,
                                      decoder_depth=1, decoder_heads=2))
    arch = QwenArch(vision_depth=1, vision_width=32, vision_heads=2, vision_mlp=64, deepstack_layers=(0,),
                    text_layers=1, text_width=32, text_heads=2, text_kv_heads=1, text_head_dim=16, text_mlp=64,
                    mrope_section=(4, 2, 2))
    hcfg = HistoryEncoderConfig.tiny(allocation="1:1:1", image_size=SIZE, qwen_arch=arch, max_instruction_tokens=16,
                                     state_dim=14)
    enc = HistoryEncoder(hcfg, features=CodecPatchFeatures(codec), state_normalizer=_normalizer(14, g))
    flow = FlowTransformer(FlowConfig.tiny(width=32, depth=1, heads=2, time_dim=32, context_dim=enc.context_dim))
    with torch.no_grad():  # the output heads start at zero: perturb so that actions depend on the weights
        for p in flow.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    # actions near the start pose (a 0.05 rad spread) keep the random policy's episode physical
    from pact_rl.envs import constants as C
    from pact_rl.data.normalizers import Normalizer

    start = torch.tensor([*C.START_ARM_QPOS, 0.5] * 2, dtype=torch.float32)
    action_norm = Normalizer("mean_std").load_state_dict(
        {"mode": "mean_std", "eps": 1e-6, "mean": start, "std": torch.full((14,), 0.05)})
    path = tmp_path_factory.mktemp("fq") / "policy"
    save_policy(path, history_encoder=enc, flow=flow, codec=codec, action_normalizer=action_norm,
                latent_normalizers={CAM: _normalizer(16, g)}, extra={"step": 1})
    return path


@pytest.fixture(scope="module")
def result(fq, policy_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("fq_out")
    info = fq.main(["--checkpoint", str(policy_dir), "--task", TASK, "--episodes", "1", "--seed", "7",
                    "--decisions-per-episode", "2", "--max-steps", "48", "--image-size", str(SIZE),
                    "--cameras", CAM, "--steps", "2", "--out", str(out), "--save-arrays", "--threads", "1",
                    "--bf16", "false"])  # the tests recompute in fp32: bf16 (auto on AVX512_BF16/AMX) rounds differently
    return out, info


def test_forecast_index_h_minus_1_is_the_frame_after_h_policy_steps_at_a_stride(fq):
    """With action_stride S the replay holds one frame per env command: forecast h-1 is frame h*S-1."""
    rng = np.random.default_rng(1)
    S = 3
    real = rng.integers(0, 256, (16 * S, SIZE, SIZE, 3), dtype=np.uint8)
    now = rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    rep = fq.Replay(now={CAM: now}, real={CAM: real}, boxes={CAM: [[None]] * (16 * S)}, stride=S)
    hs = (4, 8, 12, 16)
    recon = torch.zeros(4, 3, SIZE, SIZE)
    at_stride = fq.decision_metrics(fq._chw(real[S - 1::S]), rep, CAM, recon, hs)   # frames 2, 5, 8, ...
    env_rate = fq.decision_metrics(fq._chw(real[:16]), rep, CAM, recon, hs)          # frames 0..15
    for h in ("4", "8", "12", "16"):
        assert at_stride[h]["forecast"]["psnr"] == fq.PSNR_CAP_DB
        assert env_rate[h]["forecast"]["psnr"] < 20
    assert fq.reached(fq.Replay(now={CAM: now}, real={CAM: real[:30]}, stride=S), hs) == [4, 8]


def test_recipe_writes_the_metrics_json(fq, result, policy_dir):
    out, info = result
    data = json.loads((out / "forecast_quality.json").read_text())
    assert data["format"] == "pact_rl.forecast_quality/1" and data["checkpoint"] == str(policy_dir)
    assert data["config"]["decisions_per_episode"] == 2 and data["config"]["image_size"] == SIZE
    # the fixture forces fp32 (the recomputations below are fp32); the default is auto
    assert data["config"]["bf16"] is False and data["precision"]["requested"] == "false"
    assert not data["precision"]["bf16"] and fq.ForecastQualityConfig(checkpoint="c", out="o").bf16 == "auto"
    assert data["planned_decisions"] == [0, 2] and data["decisions"] == 2 and len(data["records"]) == 2
    assert [r["step"] for r in data["records"]] == [0, 32]
    assert data["object_bodies"] == ["box"] and data["horizons"] == [4, 8, 12, 16]
    assert data["episodes"][0]["seed"] == 7 and data["episodes"][0]["measured"] == 2
    assert data["alignment"]["mismatched_decisions"] == 0 and data["alignment"]["checked_frames"] == 1 + 16 + 1
    for h in ("4", "8", "12", "16"):
        e = data["metrics"][CAM][h]
        assert e["n"] == 2
        for src in ("forecast", "codec", "persistence"):
            assert 0 < e[src]["psnr"]["mean"] <= 100 and -1 <= e[src]["ssim"]["mean"] <= 1
            assert e[src]["psnr"]["psnr_of_mean_mse"] is not None
        for region in ("object", "object_box"):
            assert e[region]["n"] == 2 and e[region]["pixels"]["mean"] > 0
            for src in ("forecast", "codec", "persistence"):
                assert 0 < e[region][src]["psnr"]["mean"] <= 100
        # the segmentation region is the cube's pixels, inside its (margin-grown) box
        assert e["object"]["pixels"]["mean"] < e["object_box"]["pixels"]["mean"]
    assert data["object_geoms"] == ["red_box"]
    for rec in data["records"]:
        for h, m in rec["cameras"][CAM].items():
            assert m["object"]["pixels"] <= m["object_box"]["pixels"], h


def test_recipe_writes_the_sheet(result):
    from PIL import Image

    out, _ = result
    with Image.open(out / "forecast_vs_reality.png") as img:
        tile = SIZE * 4  # 32 px frames are drawn 4x
        assert img.width >= 4 * tile and img.height >= 2 * 3 * tile  # two decisions x (forecast, real, codec)


def test_reality_equals_a_fresh_env_rollout_from_the_same_state(result):
    """Each measured decision's real frames are what a fresh env, restored to the saved state
    (snapshot/restore, not the recipe's SimReplayer), renders after the same actions; decision 0 is
    also the first episode of the env seed stepped from reset, with no saved state at all."""
    from pact_rl.envs import make_dm_env, make_env

    out, _ = result
    arr = np.load(out / "decisions.npz")
    assert arr["actions"].shape == (2, 16, 14) and arr[f"real.{CAM}"].shape == (2, 16, SIZE, SIZE, 3)
    env = make_dm_env(TASK, cameras=(CAM,), image_size=SIZE, max_steps=1000)
    for k in range(2):
        env.reset_to_episode(int(arr["episode_seed"][k]))
        ts = env.restore(replace(env.snapshot(), physics_state=arr["sim_state"][k], step_count=int(arr["step"][k])))
        np.testing.assert_array_equal(ts.observation["images"][CAM], arr[f"now.{CAM}"][k])
        n = int(arr["replayed"][k])
        assert n == 16
        for h in range(n):
            ts = env.step(arr["actions"][k, h])
            np.testing.assert_array_equal(ts.observation["images"][CAM], arr[f"real.{CAM}"][k, h],
                                          err_msg=f"decision {k}, after {h + 1} actions")
    fresh = make_env(TASK, cameras=(CAM,), image_size=SIZE, seed=int(arr["seed"][0]))
    td = fresh.reset()
    assert int(td["episode_seed"]) == int(arr["episode_seed"][0])
    np.testing.assert_array_equal(td["observation", "image", CAM].permute(1, 2, 0).numpy(), arr[f"now.{CAM}"][0])
    for h in range(16):
        td["action"] = torch.as_tensor(arr["actions"][0, h])
        td = fresh.step(td)["next"]
        np.testing.assert_array_equal(td["observation", "image", CAM].permute(1, 2, 0).numpy(), arr[f"real.{CAM}"][0, h])


def test_object_region_is_the_segmentation_of_the_real_frame(result, policy_dir):
    """The JSON's object-region codec PSNR at h is masked_psnr(decode(encode(real)), real, mask) with
    the mask re-rendered here: MuJoCo's segmentation of a fresh env restored to the decision's
    state and stepped by the same h actions, marking the cube's geom."""
    from pact_rl.data.object_masks import ObjectSegmenter
    from pact_rl.envs import make_dm_env
    from pact_rl.metrics import masked_psnr
    from pact_rl.modules.codec import load_codec

    out, _ = result
    data = json.loads((out / "forecast_quality.json").read_text())
    arr = np.load(out / "decisions.npz")
    codec = load_codec(policy_dir / "codec").eval()
    env = make_dm_env(TASK, cameras=(CAM,), image_size=SIZE, max_steps=1000)
    seg = ObjectSegmenter(env.task, env.physics.model.ptr, (CAM,), SIZE)
    try:
        for k, rec in enumerate(data["records"]):
            env.reset_to_episode(int(arr["episode_seed"][k]))
            env.restore(replace(env.snapshot(), physics_state=arr["sim_state"][k], step_count=int(arr["step"][k])))
            for h in range(1, 9):
                env.step(arr["actions"][k, h - 1])
                if h not in (4, 8):
                    continue
                mask = torch.from_numpy(seg.masks(env.physics.data.ptr)[CAM])
                got = rec["cameras"][CAM][str(h)]["object"]
                assert mask.any() and got["pixels"] == int(mask.sum())
                real = torch.from_numpy(arr[f"real.{CAM}"][k, h - 1]).permute(2, 0, 1)[None]
                with torch.no_grad():
                    recon = codec.decode(codec.encode(real)[0])
                want = min(fq_cap(), float(masked_psnr(recon, real, mask[None])))
                assert got["codec"]["psnr"] == pytest.approx(want, abs=1e-3)
    finally:
        seg.close()
        env.close()


def fq_cap():
    return _load("forecast_quality").PSNR_CAP_DB


def test_codec_ceiling_is_measured_on_the_real_frame_at_h(result, policy_dir):
    """The JSON's codec PSNR at h is decode(encode(real frame after h actions)) vs that frame."""
    from pact_rl.metrics import psnr
    from pact_rl.modules.codec import load_codec

    out, _ = result
    data = json.loads((out / "forecast_quality.json").read_text())
    arr = np.load(out / "decisions.npz")
    codec = load_codec(policy_dir / "codec").eval()
    for k, rec in enumerate(data["records"]):
        for h in (4, 16):
            real = torch.from_numpy(arr[f"real.{CAM}"][k, h - 1]).permute(2, 0, 1)[None]
            with torch.no_grad():
                recon = codec.decode(codec.encode(real)[0])
            assert rec["cameras"][CAM][str(h)]["codec"]["psnr"] == pytest.approx(float(psnr(recon, real)), abs=1e-3)


def test_config_errors_name_the_field(fq, policy_dir, tmp_path):
    with pytest.raises(ValueError, match="decisions_per_episode"):
        fq.ForecastQualityConfig(checkpoint=str(policy_dir), out=str(tmp_path), decisions_per_episode=0)
    with pytest.raises(ValueError, match="horizons"):
        fq.ForecastQualityConfig(checkpoint=str(policy_dir), out=str(tmp_path), horizons=(8, 4))
    with pytest.raises(ValueError, match="image_size"):
        fq.make_policy(fq.ForecastQualityConfig(checkpoint=str(policy_dir), out=str(tmp_path), image_size=96))
    with pytest.raises(ValueError, match="cameras"):
        fq.make_policy(fq.ForecastQualityConfig(checkpoint=str(policy_dir), out=str(tmp_path), cameras=("left_wrist",)))


def test_planned_decisions_spread_over_the_episode(fq):
    assert fq.planned_decisions(400, 16, 10) == [0, 3, 5, 8, 11, 13, 16, 19, 21, 24]
    assert fq.planned_decisions(48, 16, 2) == [0, 2]
    assert fq.planned_decisions(48, 16, 10) == [0, 1, 2]  # at most every decision

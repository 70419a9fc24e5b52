"""DAgger chunk targets from the expert's stored plan (``action_targets="plan"``, the LeRobot feature
``plan.action``): a window at frame t of an episode with plans takes its target actions from the
plan at t, everything else of it (history, target observations, padding) as before; episodes without
plans (demonstrations) keep their per-frame targets, also mixed in one batch; the default
("visited") gives the same batches whether the source serves plans or not; a plan at another stride
than the windows', or too short, is refused naming both; the action normalizer fitted for plan
targets weighs every frame the same. Values encode (episode, frame, pair) so entries check exactly."""

import numpy as np
import pytest
import torch

from pact_rl.data.lerobot import LeRobotWriter, open_dataset
from pact_rl.data.normalizers import Normalizer
from pact_rl.data.windows import (PLAN_FEATURE, PLAN_KEY, ConcatFrameSource, DecodedFrameSource, WindowSampler,
                                  WindowSpec, check_plan, plan_layout)

A = 14
PLAN_STRIDE, PLAN_H = 3, 6


def make_dataset(root, lengths, *, plan=True, stride=PLAN_STRIDE, horizon=PLAN_H, camera=True, offset=0):
    """Episode ``e``, frame ``f``: state [e, f, 0, ...], action [e, f, 1, ...]; with ``plan``, row j of
    the plan at f is [e, f, 2, j, ...] (its feature at ``stride``); an 8x8 ``top`` camera."""
    features = {"observation.state": {"dtype": "float32", "shape": [A], "names": None},
                "action": {"dtype": "float32", "shape": [A], "names": None}}
    if plan:
        features[PLAN_FEATURE] = {"dtype": "float32", "shape": [horizon, A], "names": None,
                                  "info": {"action_stride": stride, "horizon": horizon}}
    if camera:
        features["observation.images.top"] = {"dtype": "video", "shape": [16, 16, 3], "names": None}
    writer = LeRobotWriter(root, fps=10, features=features, vcodec="libx264")
    for e, n in enumerate(lengths):
        state = np.zeros((n, A), np.float32)
        state[:, 0], state[:, 1] = e + offset, np.arange(n)
        action = state.copy()
        action[:, 2] = 1
        cols = {"observation.state": state, "action": action}
        if plan:
            p = np.repeat(state[:, None], horizon, 1)
            p[:, :, 2], p[:, :, 3] = 2, np.arange(horizon)
            cols[PLAN_FEATURE] = p
        videos = {}
        if camera:
            img = np.zeros((n, 16, 16, 3), np.uint8)
            img[..., 0] = (8 * np.arange(n) % 256)[:, None, None]
            videos["observation.images.top"] = img
        writer.add_episode(cols, videos, task=f"task {e}")
    return open_dataset(writer.finalize())


@pytest.fixture(scope="module")
def dagger_ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("dagger") / "ds", [20, 9])


@pytest.fixture(scope="module")
def demo_ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("demo") / "ds", [15], plan=False, offset=10)


SPEC = WindowSpec(history=3, stride=PLAN_STRIDE, horizon=4)  # a horizon below the plan's 6: its first rows


def test_plan_windows_take_the_plan_at_t_and_keep_the_rest(dagger_ds):
    visited = WindowSampler(DecodedFrameSource(dagger_ds), SPEC, batch_size=7, shuffle=False)
    planned = WindowSampler(DecodedFrameSource(dagger_ds, plan=SPEC), SPEC, batch_size=7, shuffle=False,
                            action_targets="plan")
    n = 0
    for vb, pb in zip(visited, planned):
        assert pb["action_from_plan"].all() and "action_from_plan" not in vb.keys()
        for i in range(pb.batch_size[0]):
            e, t = int(pb["episode"][i]), int(pb["frame"][i])
            want = np.zeros((SPEC.horizon, A), np.float32)
            want[:, 0], want[:, 1], want[:, 2], want[:, 3] = e, t, 2, np.arange(SPEC.horizon)
            np.testing.assert_array_equal(pb["target", "action"][i], want)  # the plan stored at t, rows 0..H-1
            # the visited targets: the labels of frames t + S(j+1) - 1 (clipped at the end)
            np.testing.assert_array_equal(vb["target", "action"][i, :, 1], vb["target", "action_frame"][i])
            n += 1
        # everything but the target actions is what the visited windows hold
        for key in vb.keys(True, True):
            if key != ("target", "action") and key != "language_instruction":
                assert torch.equal(vb.get(key), pb.get(key)), key
        assert vb.get("language_instruction").tolist() == pb.get("language_instruction").tolist()
        assert not any(k[0] == "plan" or (len(k) > 1 and k[1] == "plan") for k in pb.keys(True, True)
                       if isinstance(k, tuple))  # plans are never history entries
    assert n == 29


def test_the_default_ignores_served_plans(dagger_ds):
    """"visited" batches are the same whether the source serves the plans or not."""
    pairs = np.array([[0, 0], [0, 19], [1, 4], [0, 7], [1, 8]])
    plain = WindowSampler(DecodedFrameSource(dagger_ds), SPEC, batch_size=5).make_batch(pairs)
    served = WindowSampler(DecodedFrameSource(dagger_ds, plan=SPEC), SPEC, batch_size=5).make_batch(pairs)
    assert sorted(map(str, plain.keys(True, True))) == sorted(map(str, served.keys(True, True)))
    for key in plain.keys(True, True):
        if key != "language_instruction":
            assert torch.equal(plain.get(key), served.get(key)), key


def test_episodes_without_plans_keep_their_labels_in_a_mixed_batch(dagger_ds, demo_ds):
    src = ConcatFrameSource([DecodedFrameSource(demo_ds, plan=SPEC), DecodedFrameSource(dagger_ds, plan=SPEC)])
    sampler = WindowSampler(src, SPEC, batch_size=4, action_targets="plan")
    batch = sampler.make_batch(np.array([[0, 5], [1, 5], [2, 3], [0, 14]]))  # demo, dagger, dagger, demo
    assert batch["action_from_plan"].tolist() == [False, True, True, False]
    act = batch["target", "action"]
    assert (act[[0, 3], :, 2] == 1).all() and (act[[1, 2], :, 2] == 2).all()
    np.testing.assert_array_equal(act[0, :, 1], batch["target", "action_frame"][0])  # the labels at t+S(j+1)-1
    np.testing.assert_array_equal(act[1, :, 1], np.full(4, 5))  # the plan at t = 5
    np.testing.assert_array_equal(act[2, :, 3], np.arange(4))
    # a batch of demo windows only: their labels, all flagged
    only = sampler.make_batch(np.array([[0, 1], [0, 2]]))
    assert not only["action_from_plan"].any() and (only["target", "action"][..., 2] == 1).all()


def test_a_plan_at_another_stride_or_too_short_is_refused(dagger_ds, demo_ds):
    assert plan_layout(dagger_ds) == {"action_stride": PLAN_STRIDE, "horizon": PLAN_H}
    assert plan_layout(demo_ds) is None and check_plan(demo_ds, WindowSpec(stride=7)) is None
    with pytest.raises(ValueError, match=r"data.extra_roots\[0\]: the expert's plans in .* are at action stride 3 "
                                         r"\(that of the policy whose rollouts they label\), the training windows' "
                                         r"stride \(model.action_stride\) is 4"):
        check_plan(dagger_ds, WindowSpec(stride=4, horizon=4), "data.extra_roots[0]")
    with pytest.raises(ValueError, match="action stride 3 .* is 1"):
        DecodedFrameSource(dagger_ds, plan=WindowSpec(stride=1, horizon=4))
    with pytest.raises(ValueError, match="hold 6 commands per frame, the training windows need 16"):
        DecodedFrameSource(dagger_ds, plan=WindowSpec(stride=3, horizon=16))
    with pytest.raises(ValueError, match="action_targets must be one of"):
        WindowSampler(DecodedFrameSource(dagger_ds), SPEC, batch_size=2, action_targets="expert")


def test_the_action_normalizer_sees_the_plan_targets(dagger_ds, demo_ds):
    """Plans' rows count 1/H each (every frame weighs the same, as the labels elsewhere); without
    plans it is the per-frame fit."""
    src = ConcatFrameSource([DecodedFrameSource(demo_ds, plan=SPEC, decode_video=False),
                             DecodedFrameSource(dagger_ds, plan=SPEC, decode_video=False)])
    norm = Normalizer().fit_action_targets(src, sorted(src.lengths), SPEC.horizon)
    demo = demo_ds.episode(0, decode_video=False).get("action").double()
    plans = torch.cat([dagger_ds.episode(e, decode_video=False).get(PLAN_KEY)[:, :SPEC.horizon]
                       for e in range(2)]).reshape(-1, A).double()
    values = torch.cat([demo.repeat_interleave(SPEC.horizon, 0), plans])  # the windows' targets, weighted
    assert torch.allclose(norm.stats["mean"], values.mean(0), atol=1e-12)
    assert torch.allclose(norm.stats["std"], values.std(0, unbiased=False), atol=1e-12)
    assert norm.stats["mean"][2] == pytest.approx((15 * 1 + 29 * 2) / 44)  # frames weigh the same
    plain = DecodedFrameSource(demo_ds, decode_video=False)
    assert torch.allclose(Normalizer().fit_action_targets(plain, [0], 4).stats["std"],
                          Normalizer().fit_from_source(plain, "action", [0]).stats["std"], atol=1e-12)
    with pytest.raises(ValueError, match="mode 'mean_std' only"):
        Normalizer(mode="quantile").fit_action_targets(src, [0], 4)


class _PatchEncoder(torch.nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 2, kernel_size=8, stride=8)

    def forward(self, x):
        return self.conv(x.float() / 255.0)


def test_the_feature_cache_source_serves_the_plans(dagger_ds, tmp_path):
    from pact_rl.data.cache import CachedFrameSource, FeatureCache

    cache = FeatureCache.open_or_build(dagger_ds, _PatchEncoder(), config={"t": 1}, name="plan-test",
                                       cache_root=tmp_path, batch_size=16)
    pairs = np.array([[0, 3], [1, 0], [0, 18]])
    cached = WindowSampler(CachedFrameSource(cache, dagger_ds, plan=SPEC), SPEC, batch_size=3,
                           action_targets="plan").make_batch(pairs)
    decoded = WindowSampler(DecodedFrameSource(dagger_ds, plan=SPEC), SPEC, batch_size=3,
                            action_targets="plan").make_batch(pairs)
    assert torch.equal(cached["target", "action"], decoded["target", "action"]) and cached["action_from_plan"].all()
    assert CachedFrameSource(cache, dagger_ds, plan=SPEC).has_plan and not CachedFrameSource(cache, dagger_ds).has_plan
    with pytest.raises(ValueError, match="action stride 3 .* is 2"):
        CachedFrameSource(cache, dagger_ds, plan=WindowSpec(stride=2, horizon=4))

"""Training windows: history padding at the episode start, exclusion of windows whose targets run
past the end, stride, short episodes reported, and the sampler's batches (shapes, values,
determinism, coverage). Datasets are small hand-made LeRobot v3.0 datasets whose state and
action values encode (episode, frame), so every window entry can be checked exactly."""

import numpy as np
import pytest
import torch

from pact_rl.data.lerobot import LeRobotWriter, open_dataset
from pact_rl.data.windows import (ConcatFrameSource, DecodedFrameSource, FrameSource, WindowSampler,
                                  WindowSpec, window_index)

CAM = "top"


def make_dataset(root, lengths, *, camera=True, image_size=16):
    """A LeRobot dataset with episodes of the given lengths and one ``top`` camera (optional).

    Episode ``e``, frame ``f``: state = [e, f, 0, ...], action = [e, f, 1, ...] (14 dims), task
    ``"task <e>"``, image channel 0 = 8 * f (lossy video: compare images with the decoded ones).
    """
    features = {"observation.state": {"dtype": "float32", "shape": [14], "names": None},
                "action": {"dtype": "float32", "shape": [14], "names": None}}
    if camera:
        features[f"observation.images.{CAM}"] = {"dtype": "video", "shape": [image_size, image_size, 3],
                                                 "names": ["height", "width", "channels"]}
    writer = LeRobotWriter(root, fps=10, features=features, vcodec="libx264")
    for e, n in enumerate(lengths):
        state = np.zeros((n, 14), np.float32)
        state[:, 0], state[:, 1] = e, np.arange(n)
        action = state.copy()
        action[:, 2] = 1
        videos = {}
        if camera:
            img = np.zeros((n, image_size, image_size, 3), np.uint8)
            img[..., 0] = (8 * np.arange(n) % 256)[:, None, None]
            videos[f"observation.images.{CAM}"] = img
        writer.add_episode({"observation.state": state, "action": action}, videos, task=f"task {e}")
    return open_dataset(writer.finalize())


@pytest.fixture(scope="module")
def video_ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("video") / "ds", [20, 30, 6])


@pytest.fixture(scope="module")
def plain_ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("plain") / "ds", [12, 25, 9, 16], camera=False)


# --------------------------------------------------------------------------------- spec / index
@pytest.mark.parametrize("field,value", [("history", 0), ("stride", -1), ("horizon", 2.0),
                                         ("horizon", True)])
def test_spec_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=rf"WindowSpec\.{field} must be an int >= 1, got {value!r}"):
        WindowSpec(**{field: value})


def test_history_pads_start_with_frame_zero_and_strides():
    spec = WindowSpec(history=3, stride=2, horizon=4)
    frames, pad = spec.history_frames(np.array([0, 1, 3, 7]))
    np.testing.assert_array_equal(frames, [[0, 0, 0], [0, 0, 1], [0, 1, 3], [3, 5, 7]])
    np.testing.assert_array_equal(pad, [[1, 1, 0], [1, 1, 0], [1, 0, 0], [0, 0, 0]])
    # targets S apart: O_{t+S(j+1)}
    np.testing.assert_array_equal(spec.target_frames(np.array([0, 7])), [[2, 4, 6, 8], [9, 11, 13, 15]])
    assert WindowSpec(stride=4, horizon=16).span == 64
    np.testing.assert_array_equal(WindowSpec(horizon=3).target_frames(np.array([5])), [[6, 7, 8]])


def test_window_index_makes_every_frame_a_current_frame_and_reports_empty_episodes():
    spec = WindowSpec(history=2, horizon=5)
    with pytest.warns(UserWarning, match=r"1 of 4 episodes have no frames .*: 2"):
        index = window_index([3, 2, 0, 1], spec)
    assert index.skipped_episodes == [2]
    # t = 0 .. T-1 whatever the horizon (targets past the end are padded by the sampler)
    np.testing.assert_array_equal(index.pairs, [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [3, 0]])
    assert index.pairs.dtype == np.int64 and len(index) == 6


def test_window_index_from_dict_keeps_episode_ids(recwarn):
    index = window_index({7: 1, 2: 2}, WindowSpec(horizon=2))
    np.testing.assert_array_equal(index.pairs, [[2, 0], [2, 1], [7, 0]])
    assert index.skipped_episodes == [] and not recwarn.list


def test_window_index_rejects_bad_lengths():
    with pytest.raises(ValueError, match="episode 1: length must be an int >= 0, got -3"):
        window_index([4, -3], WindowSpec())


# --------------------------------------------------------------------------------- source
def test_decoded_source_is_a_frame_source_with_an_lru_cache(video_ds, monkeypatch):
    source = DecodedFrameSource(video_ds, episodes=[0, 1, 2], cache_size=2)
    assert isinstance(source, FrameSource) and source.lengths == {0: 20, 1: 30, 2: 6}
    decoded = []
    original = video_ds.episode
    monkeypatch.setattr(video_ds, "episode", lambda i, **kw: decoded.append(i) or original(i, **kw))
    td = source.gather(1, np.array([4, 0, 4]))
    assert td.batch_size == (3,)
    assert td["observation", "image", CAM].shape == (3, 3, 16, 16)
    assert td["observation", "image", CAM].dtype == torch.uint8
    np.testing.assert_array_equal(td["observation", "state"][:, 1], [4, 0, 4])
    np.testing.assert_array_equal(td["action"][:, 2], [1, 1, 1])
    assert td.get("language_instruction").tolist() == ["task 1"] * 3
    assert set(td.keys()) == {"action", "observation", "language_instruction"}
    source.gather(1, np.array([5]))
    source.gather(0, np.array([0]))
    source.gather(2, np.array([0]))   # evicts 1, the least recently used
    source.gather(0, np.array([1]))
    source.gather(1, np.array([1]))
    assert decoded == [1, 0, 2, 1]


def test_decoded_source_errors(video_ds):
    with pytest.raises(ValueError, match="cache_size"):
        DecodedFrameSource(video_ds, cache_size=0)
    with pytest.raises(ValueError, match=r"episodes \[3\] are not in the dataset"):
        DecodedFrameSource(video_ds, episodes=[0, 3])
    source = DecodedFrameSource(video_ds, episodes=[0], decode_video=False)
    with pytest.raises(KeyError, match="episode 1 is not served"):
        source.gather(1, np.array([0]))
    with pytest.raises(IndexError, match=r"frames 0\.\.19, asked for frames 0\.\.20"):
        source.gather(0, np.array([0, 20]))


# --------------------------------------------------------------------------------- sampler
def test_sampler_batches_hold_the_windows_exactly(video_ds):
    spec = WindowSpec(history=4, stride=3, horizon=6)
    source = DecodedFrameSource(video_ds, cache_size=3)
    sampler = WindowSampler(source, spec, batch_size=8, shuffle=False)
    assert sampler.index.skipped_episodes == []
    lengths = {0: 20, 1: 30, 2: 6}
    n = sum(lengths.values())
    assert len(sampler) == -(-n // 8)
    episodes = {e: video_ds.episode(e) for e in (0, 1, 2)}
    seen = []
    for batch in sampler:
        b = batch.batch_size[0]
        assert batch["history", "observation", "state"].shape == (b, 4, 14)
        assert batch["history", "observation", "image", CAM].shape == (b, 4, 3, 16, 16)
        assert batch["history", "action"].shape == (b, 4, 14)
        assert batch["target", "action"].shape == (b, 6, 14)
        assert batch["target", "observation", "state"].shape == (b, 6, 14)
        assert batch["target", "observation", "image", CAM].shape == (b, 6, 3, 16, 16)
        for i in range(b):
            e, t = int(batch["episode"][i]), int(batch["frame"][i])
            seen.append((e, t))
            hist = np.maximum(t + 3 * np.arange(-3, 1), 0)
            raw = t + 3 * np.arange(1, 7)              # O_{t+3(j+1)}
            last = lengths[e] - 1
            fut, act = np.minimum(raw, last), np.minimum(raw - 1, last)   # clipped at the end
            np.testing.assert_array_equal(batch["action_is_pad"][i], raw > last)
            np.testing.assert_array_equal(batch["history", "frame"][i], hist)
            np.testing.assert_array_equal(batch["history", "pad"][i], t + 3 * np.arange(-3, 1) < 0)
            np.testing.assert_array_equal(batch["history", "observation", "state"][i, :, :2],
                                          np.stack([np.full(4, e), hist], 1))
            np.testing.assert_array_equal(batch["target", "action"][i, :, :3],
                                          np.stack([np.full(6, e), act, np.ones(6)], 1))
            np.testing.assert_array_equal(batch["target", "action_frame"][i], act)
            np.testing.assert_array_equal(batch["target", "frame"][i], fut)
            np.testing.assert_array_equal(batch["target", "observation", "state"][i, :, :2],
                                          np.stack([np.full(6, e), fut], 1))
            images = episodes[e]["observation", "image", CAM]
            assert torch.equal(batch["history", "observation", "image", CAM][i], images[hist])
            assert torch.equal(batch["target", "observation", "image", CAM][i], images[fut])
        assert batch.get("language_instruction").tolist() == [f"task {e}" for e in batch["episode"].tolist()]
    # one epoch visits every window once: every frame is a current frame
    assert seen == [(e, t) for e in (0, 1, 2) for t in range(lengths[e])]


def test_sampler_is_deterministic_and_reshuffles_each_epoch(plain_ds):
    spec = WindowSpec(history=3, horizon=4)
    make = lambda seed: WindowSampler(DecodedFrameSource(plain_ds, decode_video=False), spec,
                                      batch_size=5, seed=seed)

    def epoch(sampler):
        return [torch.stack([b["episode"], b["frame"]], 1) for b in sampler]

    a, b = make(0), make(0)
    a0, a1 = epoch(a), epoch(a)
    assert all(torch.equal(x, y) for x, y in zip(a0, epoch(b)))
    assert all(torch.equal(x, y) for x, y in zip(a1, epoch(b)))
    assert not all(torch.equal(x, y) for x, y in zip(a0, a1))
    assert not all(torch.equal(x, y) for x, y in zip(a0, epoch(make(1))))
    c = make(0)
    c.set_epoch(1)
    assert all(torch.equal(x, y) for x, y in zip(a1, epoch(c)))
    # every epoch is a permutation of all windows
    n = sum((12, 25, 9, 16))
    assert len(a0) == len(a) == -(-n // 5)
    for pairs in (a0, a1):
        flat = torch.cat(pairs)
        assert len(flat) == n and len({tuple(p) for p in flat.tolist()}) == n


def test_sampler_drop_last_and_episode_restriction(plain_ds):
    source = DecodedFrameSource(plain_ds, decode_video=False)
    spec = WindowSpec(history=2, horizon=4)
    sampler = WindowSampler(source, spec, batch_size=4, drop_last=True, episodes=[1, 3])
    n = 25 + 16
    assert len(sampler) == n // 4
    batches = list(sampler)
    assert len(batches) == n // 4 and all(b.batch_size == (4,) for b in batches)
    assert set(torch.cat([b["episode"] for b in batches]).tolist()) <= {1, 3}
    assert "image" not in batches[0]["history", "observation"].keys()


def test_sampler_errors(plain_ds):
    source = DecodedFrameSource(plain_ds, episodes=[0, 2], decode_video=False)
    spec = WindowSpec(horizon=4)
    with pytest.raises(ValueError, match="batch_size must be an int >= 1, got 0"):
        WindowSampler(source, spec, batch_size=0)
    with pytest.raises(ValueError, match="seed must be an int >= 0, got -2"):
        WindowSampler(source, spec, batch_size=2, seed=-2)
    with pytest.raises(ValueError, match=r"episodes \[1\] are not served"):
        WindowSampler(source, spec, batch_size=2, episodes=[0, 1])
    with pytest.raises(TypeError, match="FrameSource"):
        WindowSampler({0: 10}, spec, batch_size=2)

    class Empty:
        lengths = {0: 0}

        def gather(self, episode, frames):
            raise AssertionError("never gathered")

    with pytest.warns(UserWarning, match="1 of 1 episodes have no frames"), \
            pytest.raises(ValueError, match=r"no window in episodes \[0\]: they have no frames"):
        WindowSampler(Empty(), WindowSpec(horizon=12), batch_size=2)


def test_concat_source_maps_global_episode_ids(plain_ds):
    """Global id = offset of its source + local id, offsets = running sum of (largest local id + 1):
    the first source keeps its ids, gathers go to the right source's local episode, windows carry
    the global ids, and an id no source serves is a KeyError."""
    a = DecodedFrameSource(plain_ds, decode_video=False)                    # episodes 0..3
    b = DecodedFrameSource(plain_ds, episodes=[1, 3], decode_video=False)   # largest id 3: takes 4 ids
    c = DecodedFrameSource(plain_ds, episodes=[0], decode_video=False)
    src = ConcatFrameSource([a, b, c])
    assert isinstance(src, FrameSource)
    assert src.offsets == [0, 4, 8]
    assert src.lengths == {0: 12, 1: 25, 2: 9, 3: 16, 5: 25, 7: 16, 8: 12}
    assert src.global_episodes(1) == [5, 7] and src.global_episodes(0, [2]) == [2]
    assert [src.locate(e) for e in (3, 5, 7, 8)] == [(0, 3), (1, 1), (1, 3), (2, 0)]
    for glob, local in ((2, 2), (5, 1), (7, 3), (8, 0)):
        td = src.gather(glob, np.array([4, 0]))
        assert td["observation", "state"][:, :2].tolist() == [[local, 4], [local, 0]], glob
    for missing in (4, 6, 9, -1):
        with pytest.raises(KeyError, match=f"episode {missing} is not served"):
            src.gather(missing, np.array([0]))
    with pytest.raises(IndexError):  # the local source still checks the frames
        src.gather(7, np.array([16]))
    sampler = WindowSampler(src, WindowSpec(history=2, horizon=4), batch_size=8, episodes=[2, 7])
    assert len(sampler.index) == 9 + 16
    batch = sampler.make_batch(np.array([[7, 3], [2, 1]]))
    assert batch["episode"].tolist() == [7, 2]
    assert batch["history", "observation", "state"][:, -1, :2].tolist() == [[3, 3], [2, 1]]
    with pytest.raises(ValueError, match="at least one source"):
        ConcatFrameSource([])
    with pytest.raises(TypeError, match=r"sources\[1\]: expected a FrameSource"):
        ConcatFrameSource([a, {0: 3}])

"""Object masks from MuJoCo segmentation (pact_rl.data.object_masks): where the cube is, how big
it is, the same pixels the RGB renderer paints red, the on-disk cache, the task's object geoms."""

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """2 transfer_cube episodes, top camera, 32 px."""
    from pact_rl.data.record import collect

    root = tmp_path_factory.mktemp("masks_ds") / "tc"
    collect("transfer_cube", out=root, episodes=2, seed=0, cameras=("top",), image_size=32, vcodec="libx264")
    return root


@pytest.fixture(scope="module")
def masks96(dataset, tmp_path_factory):
    """Episode 0's masks at 96 px (the recorded views rendered at the policy's usual size)."""
    from pact_rl.data.object_masks import ObjectMasks

    om = ObjectMasks(dataset, size=96, cache_root=tmp_path_factory.mktemp("mask_cache"))
    return om, om.episodes([0], ["top"])[(0, "top")]


def _restored(dataset, frame, size=96):
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.data.record import restore_frame
    from pact_rl.envs import make_dm_env

    env = make_dm_env("transfer_cube", cameras=("top",), image_size=size)
    _, ts = restore_frame(open_dataset(dataset), 0, frame, env=env)
    return env, ts


def test_mask_is_where_the_cube_is(dataset, masks96):
    """At every tenth frame's recorded state, every mask pixel lies inside the cube's projected
    image box (``pact_rl.envs.projection.object_boxes``, 1 px margin); where the cube is in full view
    (its mask as big as on the table at the start) the projected centre lies in the mask (within
    1 px); on the table the cube covers tens of pixels at 96 px (a ~6 px square)."""
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.envs.projection import boxes_mask, object_boxes, project_points

    _, m = masks96
    assert m.dtype == bool and m.shape[1:] == (96, 96)
    area = m.reshape(len(m), -1).sum(1)
    assert 15 <= area[0] <= 100, area[0]  # a 4 cm cube from the top camera at 96 px: ~6 x 6 px
    rows, cols = np.nonzero(m[0])
    assert np.ptp(rows) <= 12 and np.ptp(cols) <= 12
    env, _ = _restored(dataset, 0)
    try:
        model, data = env.physics.model.ptr, env.physics.data.ptr
        box = model.body("box").id
        states = open_dataset(dataset).episode_columns(0, decode_video=False)["sim.state"]
        centred = 0
        for t in range(0, len(states), 10):
            env._set_physics_state(states[t])
            region = boxes_mask(object_boxes(model, data, "top", ("box",), 96, margin=1).values(), 96)
            assert not (m[t] & ~region).any(), f"frame {t}: mask pixels outside the cube's projected box"
            if area[t] >= 0.8 * area[0]:
                (u, v), = project_points(model, data, "top", data.xpos[box][None], 96)[0]
                r, c = int(np.floor(v)), int(np.floor(u))
                assert m[t, max(r - 1, 0): r + 2, max(c - 1, 0): c + 2].any(), (t, (r, c))
                centred += 1
        assert centred >= 2
    finally:
        env.close()


def test_mask_is_the_red_cube_of_the_rgb_render(dataset, masks96):
    """At the first frame (the cube alone on the table) the mask is exactly the pixels the RGB
    renderer paints red at the same state."""
    _, m = masks96
    env, ts = _restored(dataset, 0)
    env.close()
    img = ts.observation["images"]["top"].astype(int)
    red = (img[..., 0] > 120) & (img[..., 1] < 60) & (img[..., 2] < 60)
    np.testing.assert_array_equal(m[0], red)


def test_masks_at_the_dataset_size_and_the_cache(dataset, tmp_path):
    """Default size = the recorded one; a second ObjectMasks reuses the files (renders nothing);
    ``stack`` concatenates episodes in order; another size is another cache directory."""
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.data.object_masks import ObjectMasks

    ds = open_dataset(dataset)
    om = ObjectMasks(ds, cache_root=tmp_path)
    assert om.size == 32
    both = om.episodes([0, 1])
    assert om.rendered == 2 and set(both) == {(0, "top"), (1, "top")}
    lengths = [int(e["length"]) for e in ds.episodes]
    assert [both[(e, "top")].shape for e in (0, 1)] == [(n, 32, 32) for n in lengths]
    assert 2 <= both[(0, "top")][0].sum() <= 12  # ~2 x 2 px at 32 px
    meta = json.loads((om.root / "meta.json").read_text())
    assert meta["size"] == 32 and meta["task"] == "transfer_cube" and meta["fingerprint"] == om.fingerprint
    packed = np.load(om.root / "top" / "episode_000001.npy")
    assert packed.dtype == np.uint8 and packed.shape == (lengths[1], 32, 4)

    again = ObjectMasks(dataset, cache_root=tmp_path)
    stacked = again.stack([1, 0])
    assert again.rendered == 0 and again.root == om.root
    np.testing.assert_array_equal(stacked, np.concatenate([both[(1, "top")], both[(0, "top")]]))
    assert ObjectMasks(ds, size=48, cache_root=tmp_path).root != om.root


def test_object_geoms_of_the_tasks():
    from pact_rl.data.object_masks import object_geoms
    from pact_rl.envs import make_dm_env

    names = {}
    for task in ("transfer_cube", "insertion"):
        env = make_dm_env(task, cameras=(), variant="randomized", seed=0)
        m = env.physics.model.ptr
        names[task] = {m.geom(g).name for g in object_geoms(env.task, m)}
        env.close()
    assert names["transfer_cube"] == {"red_box"}  # the distractors are not objects
    assert names["insertion"] == {"red_peg", "socket-1", "socket-2", "socket-3", "socket-4", "pin"}


def test_errors_name_the_field(dataset, tmp_path):
    from pact_rl.data.object_masks import ObjectMasks
    from pact_rl.errors import UsageError

    with pytest.raises(UsageError, match="^size: expected an integer"):
        ObjectMasks(dataset, size=2, cache_root=tmp_path)
    om = ObjectMasks(dataset, cache_root=tmp_path)
    with pytest.raises(UsageError, match="^episodes: expected episode indices in 0..1"):
        om.episodes([5])
    with pytest.raises(UsageError, match="^cameras: expected distinct cameras"):
        om.episodes([0], ["nope"])
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(dataset, bare)
    (bare / "meta" / "pact_rl.json").unlink()  # as a LeRobot dataset from elsewhere: no simulator states
    with pytest.raises(UsageError, match="^root: expected a dataset recorded by pact-rl collect"):
        ObjectMasks(bare, cache_root=tmp_path)

"""Per-episode randomization is driven only by the env's seed; instructions have held-out sets."""

import numpy as np
import pytest

from pact_rl.envs import TASKS, make_dm_env, make_env
from pact_rl.envs.registry import task_class


def _episode_fingerprint(env):
    ts = env.reset()
    return (env.task.episode.episode_seed, str(ts.observation["language_instruction"]),
            env.physics.data.qpos.copy(), {k: v.copy() for k, v in ts.observation["images"].items()})


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("variant", ["clean", "randomized"])
def test_same_seed_same_episodes(task, variant):
    a = make_dm_env(task, variant=variant, image_size=24, seed=11)
    b = make_dm_env(task, variant=variant, image_size=24, seed=11)
    for _ in range(2):  # the first two episodes of each env match
        fa, fb = _episode_fingerprint(a), _episode_fingerprint(b)
        assert fa[0] == fb[0] and fa[1] == fb[1]
        np.testing.assert_array_equal(fa[2], fb[2])
        for cam in fa[3]:
            np.testing.assert_array_equal(fa[3][cam], fb[3][cam])


@pytest.mark.parametrize("task", TASKS)
def test_different_seeds_differ(task):
    layouts = []
    for s in range(4):
        env = make_dm_env(task, variant="randomized", cameras=(), seed=s)
        env.reset()
        layouts.append(env.physics.data.qpos[16:].copy())
    assert any(not np.allclose(layouts[0], other) for other in layouts[1:])


def test_torchrl_set_seed_reproduces():
    env = make_env("transfer_cube", cameras=("top",), image_size=24)
    env.set_seed(7)
    a = env.reset()
    env.set_seed(7)
    b = env.reset()
    assert a["episode_seed"].item() == b["episode_seed"].item()
    assert (a["observation", "image", "top"] == b["observation", "image", "top"]).all()


@pytest.mark.parametrize("task", TASKS)
def test_unseen_instructions_are_held_out(task):
    cls = task_class(task)
    train, unseen = set(cls.templates["train"]), set(cls.templates["unseen"])
    assert train and unseen and not (train & unseen)
    env = make_dm_env(task, cameras=(), seed=0, instructions="unseen")
    seen = {str(env.reset().observation["language_instruction"]) for _ in range(6)}
    env_t = make_dm_env(task, cameras=(), seed=0, instructions="train")
    seen_t = {str(env_t.reset().observation["language_instruction"]) for _ in range(6)}
    assert not (seen & seen_t)


def test_no_module_level_randomness():
    """Seeding numpy's global RNG differently must not change an episode."""
    np.random.seed(0)
    a = make_dm_env("insertion", variant="randomized", cameras=(), seed=3)
    a.reset()
    np.random.seed(12345)
    b = make_dm_env("insertion", variant="randomized", cameras=(), seed=3)
    b.reset()
    np.testing.assert_array_equal(a.physics.data.qpos, b.physics.data.qpos)


@pytest.mark.parametrize("task", TASKS)
def test_episode_params_redraws_the_layout_from_its_seed(task):
    """``task.episode_params(episode_seed)`` gives the layout the episode of that seed was reset to
    (what reports use to place an evaluated episode by its recorded seed), for both variants."""
    for variant in ("clean", "randomized"):
        env = make_dm_env(task, variant=variant, image_size=24, seed=5)
        for _ in range(2):
            env.reset()
            drawn = env.task.episode.params
            again = make_dm_env(task, variant=variant, image_size=24, seed=99).task.episode_params(
                env.task.episode.episode_seed)
            assert drawn.keys() == again.keys()
            for k in drawn:
                if isinstance(drawn[k], np.ndarray):
                    np.testing.assert_array_equal(drawn[k], again[k])
                else:
                    assert repr(drawn[k]) == repr(again[k]), k
        env.close()

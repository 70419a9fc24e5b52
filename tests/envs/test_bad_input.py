"""Bad input: clear errors naming the field and the valid choices; no physics step on a bad action;
physics divergence ends the episode as a failure without raising."""

import numpy as np
import pytest

from pact_rl.envs import make_dm_env, make_env
from tests.envs.test_specs import hold_action


@pytest.mark.parametrize("kwargs,field,valid", [
    (dict(task="stack_blocks"), "task", "transfer_cube"),
    (dict(task="transfer_cube", variant="dark"), "variant", "randomized"),
    (dict(task="transfer_cube", cameras=("top", "angle")), "camera", "left_wrist"),
    (dict(task="transfer_cube", action_mode="torque"), "action_mode", "ee"),
    (dict(task="transfer_cube", instructions="test"), "instructions", "unseen"),
])
@pytest.mark.parametrize("factory", [make_dm_env, make_env])
def test_unknown_choice(factory, kwargs, field, valid):
    kwargs = dict(kwargs)
    task = kwargs.pop("task")
    with pytest.raises(ValueError, match=field) as err:
        factory(task, **kwargs)
    assert valid in str(err.value)


def test_bad_image_size():
    with pytest.raises(ValueError, match="image_size"):
        make_dm_env("transfer_cube", image_size=0)


@pytest.mark.parametrize("bad,match", [
    (np.zeros(13), "shape"),
    (np.zeros((1, 14)), "shape"),
    (np.array(["a"] * 14), "dtype"),
    (np.full(14, True), "dtype"),
    (np.r_[np.zeros(13), np.nan], "non-finite"),
    (np.r_[np.inf, np.zeros(13)], "non-finite"),
])
def test_bad_action_raises_and_does_not_step(bad, match):
    env = make_dm_env("transfer_cube", cameras=(), seed=0)
    env.reset()
    env.step(hold_action(env))
    t, qpos = env.physics.data.time, env.physics.data.qpos.copy()
    with pytest.raises(ValueError, match=match):
        env.step(bad)
    assert env.physics.data.time == t
    np.testing.assert_array_equal(env.physics.data.qpos, qpos)
    env.step(hold_action(env))  # the env still works


def test_bad_action_in_torchrl_env():
    import torch

    env = make_env("transfer_cube", cameras=(), seed=0)
    td = env.reset()
    td["action"] = torch.full((14,), float("nan"))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(td)


def test_physics_divergence_ends_episode_as_failure():
    env = make_dm_env("transfer_cube", cameras=("top",), image_size=16, seed=0)
    env.reset()
    env.step(hold_action(env))
    env.physics.named.data.qvel["box_joint"] = 1e30  # blows up the integrator
    ts = env.step(hold_action(env))
    assert ts.last() and ts.discount == 0.0 and ts.reward == 0.0
    assert ts.observation["diverged"] and not ts.observation["success"]
    assert np.all(np.isfinite(env.physics.data.qpos))
    assert ts.observation["images"]["top"].shape == (16, 16, 3)
    ts = env.step(hold_action(env))  # the next step starts a new, healthy episode
    assert ts.first() and not ts.observation["diverged"]


def test_divergence_in_torchrl_env_is_terminated_failure():
    env = make_env("transfer_cube", cameras=(), seed=0)
    td = env.reset()
    env.dm_env.physics.named.data.qvel["box_joint"] = 1e30
    td["action"] = td["observation", "state"].clone()
    out = env.step(td)["next"]
    assert out["terminated"].item() and out["done"].item() and not out["truncated"].item()
    assert out["diverged"].item() and not out["success"].item() and out["reward"].item() == 0.0


def test_truncation_at_step_limit():
    env = make_env("transfer_cube", cameras=(), seed=0, max_steps=7)

    def hold(td):  # keep the joints where they are: no random action can end the episode early
        return td.set("action", td["observation", "state"].clone())

    td = env.rollout(50, hold, break_when_any_done=True)
    assert td.shape[0] == 7
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"][-1].item()

"""SimReplayer: a private simulator put at a decision point of a running TorchRL env."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from pact_rl.envs import make_env
from pact_rl.envs.replay import SimReplayer


def _img(td):
    return td["observation", "image", "top"].permute(1, 2, 0).numpy()


@pytest.mark.parametrize("task", ["transfer_cube", "handover"])
def test_replayer_reproduces_env_from_decision_point(task):
    env = make_env(task, cameras=("top",), image_size=48, sim_state=True, seed=3)
    check_env_specs(env)
    td = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(6):
        td["action"] = td["observation", "state"] + 0.05 * torch.as_tensor(rng.standard_normal(14), dtype=torch.float32)
        td = env.step(td)["next"]
    assert int(td["sim", "step"]) == 6
    rep = SimReplayer(task, cameras=("top",), image_size=48)
    ts = rep.restore(td["episode_seed"], td["sim", "state"], td["sim", "step"])
    np.testing.assert_array_equal(ts.observation["images"]["top"], _img(td))
    actions = (td["observation", "state"].numpy() + 0.05 * rng.standard_normal((5, 14))).astype(np.float32)
    steps = rep.rollout(actions)
    for a in actions:
        td["action"] = torch.as_tensor(a, dtype=torch.float32)
        td = env.step(td)["next"]
    assert len(steps) == 5
    np.testing.assert_array_equal(steps[-1].observation["images"]["top"], _img(td))
    np.testing.assert_array_equal(rep.env._get_physics_state(), td["sim", "state"].numpy())


def test_reset_to_episode_does_not_advance_the_episode_sequence():
    env_a = make_env("transfer_cube", cameras=(), seed=5)
    env_b = make_env("transfer_cube", cameras=(), seed=5)
    first = env_a.reset()["episode_seed"]
    env_b.dm_env.reset_to_episode(123)
    assert env_b.dm_env.task.episode.episode_seed == 123
    assert env_b.reset()["episode_seed"] == first


def test_replayer_bad_input():
    rep = SimReplayer("transfer_cube", cameras=())
    with pytest.raises(ValueError, match="sim_state"):
        rep.restore(1, np.zeros(3), 0)
    with pytest.raises(ValueError, match="episode_seed"):
        rep.restore(1.5, np.zeros(3), 0)
    with pytest.raises(ValueError, match="episode_seed"):
        rep.env.reset_to_episode(-1)

"""ScriptedNoisyProposer: resumes the expert mid-episode, previews what the env then shows,
seeded noise per (seed, episode_seed, step, attempt), bad proposals, the factory registry."""

import pickle

import numpy as np
import pytest
import torch
from torchrl.envs import SerialEnv

from pact_rl.collectors.proposers import (ATTEMPT_KEY, CHUNK_KEY, PROPOSERS, ScriptedNoisyProposer,
                                          forecast_key, make_proposer, register_proposer)
from pact_rl.envs import make_env, make_expert

CFG = dict(cameras=("top",), image_size=32)
DECISION = 20  # decision step inside the episode


@pytest.fixture(scope="module")
def mid_episode():
    """An expert episode run to step DECISION; returns (observation there, expert's next 16
    actions as the env received them, the env's frames after each of them)."""
    env = make_env("transfer_cube", seed=3, sim_state=True, **CFG)
    td = env.reset()
    expert = make_expert(env.dm_env)
    expert.reset()
    for _ in range(DECISION):
        td = env.step(td.set("action", torch.tensor(expert.next_action(), dtype=torch.float32)))["next"]
    obs = td.clone()
    actions, frames = [], []
    for _ in range(16):
        a = torch.tensor(expert.next_action(), dtype=torch.float32)
        actions.append(a)
        td = env.step(td.set("action", a))["next"]
        frames.append(td["observation", "image", "top"])
    env.close()
    return obs.unsqueeze(0), torch.stack(actions), torch.stack(frames)


def test_noise_free_proposal_is_the_expert_and_previews_are_the_future(mid_episode):
    obs, actions, frames = mid_episode
    prop = ScriptedNoisyProposer("transfer_cube", noise=0.0, **CFG)
    out = prop(obs.clone())
    assert out[CHUNK_KEY].shape == (1, 16, 14) and out[CHUNK_KEY].dtype == torch.float32
    torch.testing.assert_close(out[CHUNK_KEY][0], actions, atol=1e-6, rtol=0)
    previews = out[forecast_key("top")]
    assert previews.shape == (1, 16, 3, 32, 32) and previews.dtype == torch.uint8
    assert torch.equal(previews[0], frames)  # replaying the chunk gives exactly the env's frames
    prop.close()


def test_noise_is_seeded_by_seed_episode_step_and_attempt(mid_episode):
    obs = mid_episode[0]
    a = ScriptedNoisyProposer("transfer_cube", noise=0.05, seed=7, **CFG)
    first = a(obs.clone())[CHUNK_KEY]
    again = a(obs.clone())[CHUNK_KEY]
    assert torch.equal(first, again)
    resample = obs.clone().set(ATTEMPT_KEY, torch.ones(1, 1, dtype=torch.int64))
    assert not torch.allclose(a(resample)[CHUNK_KEY], first, atol=1e-3)
    other_seed = ScriptedNoisyProposer("transfer_cube", noise=0.05, seed=8, **CFG)(obs.clone())[CHUNK_KEY]
    assert not torch.allclose(other_seed, first, atol=1e-3)
    clean = ScriptedNoisyProposer("transfer_cube", noise=0.0, **CFG)(obs.clone())[CHUNK_KEY]
    dev = (first - clean).abs()
    assert 0.005 < dev.mean() < 0.1  # noise of the requested scale (std 0.05; clipping aside)


def test_bad_proposal_goes_wrong_part_way(mid_episode):
    obs = mid_episode[0]
    clean = ScriptedNoisyProposer("transfer_cube", noise=0.0, **CFG)(obs.clone())[CHUNK_KEY][0]
    bad = ScriptedNoisyProposer("transfer_cube", noise=0.0, bad_prob=1.0, bad_scale=0.5, seed=1, **CFG)
    chunk = bad(obs.clone())[CHUNK_KEY][0]
    assert bad.last_bad == [True]
    dev = (chunk - clean).abs().amax(-1)
    assert dev[-1] > 0.1  # far off by the end of the chunk
    onset = int((dev > 1e-6).nonzero()[0])
    assert torch.all(dev[:onset] == 0)  # and exactly the expert before the onset
    never = ScriptedNoisyProposer("transfer_cube", noise=0.0, bad_prob=0.0, **CFG)
    never(obs.clone())
    assert never.last_bad == [False]


def test_batched_in_serial_env_and_pickles():
    env = SerialEnv(2, lambda: make_env("transfer_cube", sim_state=True, **CFG))
    env.set_seed(0)
    td = env.reset()
    prop = ScriptedNoisyProposer("transfer_cube", noise=0.01, **CFG)
    out = prop(td.clone())
    assert out[CHUNK_KEY].shape == (2, 16, 14)
    assert out[forecast_key("top")].shape == (2, 16, 3, 32, 32)
    clone = pickle.loads(pickle.dumps(prop))  # the replayer is process-local: rebuilt lazily
    assert clone._replayer is None
    torch.testing.assert_close(clone(td.clone())[CHUNK_KEY], out[CHUNK_KEY])
    env.close()


def test_episode_end_inside_the_chunk_pads_with_last_action_and_frame():
    env = make_env("transfer_cube", seed=0, sim_state=True, max_steps=8, **CFG)
    td = env.reset().unsqueeze(0)
    prop = ScriptedNoisyProposer("transfer_cube", noise=0.0, max_steps=8, **CFG)
    out = prop(td)
    chunk, frames = out[CHUNK_KEY][0], out[forecast_key("top")][0]
    assert torch.equal(chunk[8:], chunk[7:8].expand(8, -1))
    assert torch.equal(frames[8:], frames[7:8].expand(8, -1, -1, -1))
    env.close()


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="noise: expected a finite number >= 0, got -0.1"):
        ScriptedNoisyProposer("transfer_cube", noise=-0.1)
    with pytest.raises(ValueError, match="bad_prob: expected a probability"):
        ScriptedNoisyProposer("transfer_cube", bad_prob=1.5)
    with pytest.raises(ValueError, match="task must be one of"):
        ScriptedNoisyProposer("cube_stack")
    with pytest.raises(ValueError, match="camera must be one of"):
        ScriptedNoisyProposer("transfer_cube", cameras=("front",))
    env = make_env("transfer_cube", seed=0, **CFG)  # no sim_state
    with pytest.raises(KeyError, match="sim_state=True"):
        ScriptedNoisyProposer("transfer_cube", **CFG)(env.reset().unsqueeze(0))
    with pytest.raises(ValueError, match="one batch dim"):
        unbatched = make_env("transfer_cube", sim_state=True, **CFG).reset()
        ScriptedNoisyProposer("transfer_cube", **CFG)(unbatched)
    env.close()


def test_registry():
    assert "scripted" in PROPOSERS
    prop = make_proposer("scripted", task="transfer_cube", noise=0.03, **CFG)
    assert isinstance(prop, ScriptedNoisyProposer) and prop.noise == 0.03
    with pytest.raises(ValueError, match="proposer must be one of"):
        make_proposer("policy_that_does_not_exist", task="transfer_cube")
    with pytest.raises(ValueError, match="already registered"):
        register_proposer("scripted", lambda **kw: None)


def test_registry_by_import_path():
    register_proposer("scripted_by_path", "pact_rl.collectors.proposers:scripted_proposer")
    try:
        prop = make_proposer("scripted_by_path", task="transfer_cube", noise=0.0, **CFG)
        assert isinstance(prop, ScriptedNoisyProposer)
    finally:
        PROPOSERS.pop("scripted_by_path")

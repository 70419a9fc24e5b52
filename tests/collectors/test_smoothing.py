"""Chunk-boundary smoothing: the Kalman transform lowers jerk at replanning boundaries, resets per
episode and per env, follows the plan away from boundaries with a window, and runs in a TorchRL env."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, SerialEnv, TensorDictPrimer, TransformedEnv
from torchrl.data import Unbounded
from torchrl.modules import MultiStepActorWrapper

from pact_rl.collectors.smoothing import KalmanActionSmoother, boundary_jerk, jerk


def _stream(T=64, d=3, chunk=16, jump=0.3, seed=0):
    """A smooth ramp whose every chunk starts with an offset (replanning discontinuities)."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None]
    offsets = np.repeat(rng.normal(0, jump, (T // chunk, d)), chunk, 0)
    counter = (np.arange(T) % chunk) + 1
    return 0.01 * t * np.ones((1, d)) + offsets, counter


def _run(smoother, actions, counter, batch=1):
    smoother._reset(None, TensorDict({}, batch_size=[batch]))
    out = []
    for a, c in zip(actions, counter):
        td = TensorDict({"action": torch.tensor(np.tile(a, (batch, 1)), dtype=torch.float32),
                         "counter": torch.full((batch, 1), int(c), dtype=torch.int32)}, batch_size=[batch])
        out.append(smoother._inv_call(td)["action"].numpy())
    return np.stack(out, 1)  # [batch, T, d]


def test_jerk_definitions():
    a = np.arange(10, dtype=float)[:, None] ** 3  # third difference of t^3 is 6
    np.testing.assert_allclose(jerk(a), 6.0)
    b = np.zeros(10, bool)
    b[5] = True
    res = boundary_jerk(np.concatenate([np.zeros((5, 1)), np.ones((5, 1))]), b)
    assert res["boundary"] == pytest.approx(np.mean([1, 2, 1])) and res["elsewhere"] == 0.0  # t = 5, 6, 7
    with pytest.raises(ValueError, match="actions"):
        jerk(np.zeros((3, 2)))


def test_smoother_lowers_boundary_jerk_and_passes_first_action():
    actions, counter = _stream()
    out = _run(KalmanActionSmoother(3), actions, counter)[0]
    np.testing.assert_array_equal(out[0], actions[0].astype(np.float32))  # episode start: unchanged
    b = counter == 1
    raw, smooth = boundary_jerk(actions, b), boundary_jerk(out, b)
    assert smooth["boundary"] < 0.5 * raw["boundary"], (raw, smooth)


def test_window_follows_the_plan_away_from_boundaries():
    actions, counter = _stream()
    out = _run(KalmanActionSmoother(3, window=4), actions, counter)[0]
    far = counter > 4
    np.testing.assert_allclose(out[far], actions[far], atol=1e-6)
    assert not np.allclose(out[counter == 1][1:], actions[counter == 1][1:], atol=1e-3)


def test_filters_are_per_env_and_reset_per_episode():
    actions, counter = _stream(T=32)
    sm = KalmanActionSmoother(3)
    out = _run(sm, actions, counter, batch=2)
    np.testing.assert_array_equal(out[0], out[1])
    # partial reset of env 1: its next action passes through, env 0 keeps filtering
    sm._reset(TensorDict({"_reset": torch.tensor([[False], [True]])}, batch_size=[2]), TensorDict({}, batch_size=[2]))
    a = torch.tensor(np.tile(actions[0] + 5.0, (2, 1)), dtype=torch.float32)
    res = sm._inv_call(TensorDict({"action": a.clone(), "counter": torch.ones(2, 1, dtype=torch.int32)},
                                  batch_size=[2]))["action"]
    assert torch.equal(res[1], a[1]) and not torch.allclose(res[0], a[0])


def test_bad_config_and_input():
    for kw, match in [({"action_dim": 0}, "action_dim"), ({"action_dim": 3, "window": 0}, "window"),
                      ({"action_dim": 3, "process_noise": -1}, "process_noise"),
                      ({"action_dim": 3, "measurement_noise": float("nan")}, "measurement_noise")]:
        with pytest.raises(ValueError, match=match):
            KalmanActionSmoother(**kw)
    sm = KalmanActionSmoother(3, window=2)
    with pytest.raises(ValueError, match="expected"):
        sm._inv_call(TensorDict({"action": torch.zeros(1, 4)}, batch_size=[1]))
    with pytest.raises(KeyError, match="counter"):
        sm._inv_call(TensorDict({"action": torch.zeros(1, 3)}, batch_size=[1]))


class _JumpyPlanner(torch.nn.Module):
    """Chunks that start from the current state with a fixed offset: a jump at every replan."""

    def forward(self, obs_state):
        B = obs_state.shape[0]
        ramp = torch.linspace(0, 0.05, 16)[None, :, None]
        return obs_state[:, None, :] + 0.2 + ramp.expand(B, 16, obs_state.shape[-1])


def _worker():
    from pact_rl.envs import make_env

    env = make_env("transfer_cube", cameras=(), max_steps=40)
    return TransformedEnv(env, Compose(InitTracker(), TensorDictPrimer(
        {("vla_action", "chunk"): Unbounded((16, 14)), "counter": Unbounded((1,), dtype=torch.int32)},
        default_value=0)))


def test_smoother_in_a_torchrl_env_with_chunked_execution():
    from tensordict.nn import TensorDictModule

    planner = TensorDictModule(_JumpyPlanner(), in_keys=[("observation", "state")], out_keys=[("vla_action", "chunk")])
    runs = {}
    for name, transform in [("raw", None), ("smoothed", KalmanActionSmoother(14))]:
        env = SerialEnv(1, _worker)
        env = TransformedEnv(env, transform) if transform is not None else env
        torch.manual_seed(0)
        env.set_seed(0)
        td = env.rollout(40, MultiStepActorWrapper(planner, n_steps=16, replan_interval=8), break_when_any_done=False)
        executed = td["action"][0].numpy() if transform is None else None
        runs[name] = (td, executed)
        env.close()
    assert runs["raw"][0]["action"].shape == (1, 40, 14)
    # the env saw smoothed actions: the recorded next state differs from the raw run after the first replan
    assert not torch.allclose(runs["raw"][0]["next", "observation", "state"][0, 10:],
                              runs["smoothed"][0]["next", "observation", "state"][0, 10:])

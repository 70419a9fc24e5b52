"""Policy-rate chunks to env-rate commands (``expand_commands``) and the last executed command
(``LastCommand``) that the expansion starts from."""

import pytest
import torch
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from pact_rl.envs import make_env
from pact_rl.envs.commands import LAST_COMMAND_KEY, LastCommand, expand_commands, initial_command_key


def test_expand_commands_interpolates_from_the_last_command_and_ends_each_interval_on_its_command():
    chunk = torch.tensor([[[4.0, 0.0], [8.0, 4.0], [8.0, 8.0]]])  # [1, H=3, A=2]
    last = torch.tensor([[0.0, 0.0]])
    out = expand_commands(chunk, last, 4)
    assert out.shape == (1, 12, 2)
    # interval 0: 0 -> 4 in 4 steps; interval 1: 4 -> 8; interval 2: holds 8 (second joint 4 -> 8)
    assert out[0, :, 0].tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 8, 8, 8, 8]
    assert out[0, :, 1].tolist() == [0, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8]
    assert torch.equal(out[:, 3::4], chunk)  # u_{jS+S-1} = c_j exactly


def test_expand_commands_stride_one_is_the_chunk_and_checks_shapes():
    chunk = torch.randn(2, 16, 14)
    assert expand_commands(chunk, torch.randn(2, 14), 1) is chunk
    with pytest.raises(ValueError, match="last: expected"):
        expand_commands(chunk, torch.randn(14), 2)
    with pytest.raises(ValueError, match="stride: expected an int >= 1, got 0"):
        expand_commands(chunk, torch.randn(2, 14), 0)


def test_last_command_is_the_start_pose_at_reset_then_the_executed_action():
    env = TransformedEnv(SerialEnv(1, lambda: make_env("transfer_cube", cameras=("top",), image_size=32)),
                         LastCommand(14, init_key=initial_command_key("joint")))
    try:
        check_env_specs(env, seed=0)
        td = env.reset()
        assert torch.equal(td[LAST_COMMAND_KEY], td["observation", "state"])
        action = td["observation", "state"] + 0.01
        td["action"] = action
        nxt = env.step(td)["next"]
        assert torch.equal(nxt[LAST_COMMAND_KEY], action)
    finally:
        env.close()
    with pytest.raises(ValueError, match="action_mode"):
        initial_command_key("torque")


def test_env_rate_commands_module_writes_the_expansion_under_env_chunk():
    from tensordict import TensorDict

    from pact_rl.envs.commands import ENV_CHUNK_KEY, EnvRateCommands

    chunk, last = torch.randn(2, 16, 14), torch.randn(2, 14)
    td = TensorDict({("vla_action", "chunk"): chunk, LAST_COMMAND_KEY: last}, batch_size=[2])
    module = EnvRateCommands(4)
    assert module.in_keys == [("vla_action", "chunk"), LAST_COMMAND_KEY] and module.out_keys == [ENV_CHUNK_KEY]
    assert torch.equal(module(td)[ENV_CHUNK_KEY], expand_commands(chunk, last, 4))
    assert EnvRateCommands(1).in_keys == [("vla_action", "chunk")]  # S = 1 needs no last command
    with pytest.raises(KeyError, match="last_command.*LastCommand"):
        module(TensorDict({("vla_action", "chunk"): chunk}, batch_size=[2]))
    with pytest.raises(ValueError, match="stride: expected an int >= 1"):
        EnvRateCommands(0)

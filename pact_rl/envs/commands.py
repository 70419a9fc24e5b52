"""Policy-rate commands to env-rate commands: the expansion of a chunk, and the last executed command.

A policy with ``action_stride`` S (env steps per policy step; ``PactWAMPolicy.action_stride``)
proposes ``H`` commands ``c_0 .. c_{H-1}`` S env steps apart: ``c_j`` is the command at the *end*
of interval ``j`` (the one the training windows pair with ``O_{t+S(j+1)}``, see
``pact_rl.data.windows``). The env runs ``H·S`` commands: interval ``j`` moves linearly from the
previous command to ``c_j``::

    u_{jS + i - 1} = c_{j-1} + (i / S) · (c_j - c_{j-1}),    i = 1 .. S,   c_{-1} = the last executed command

so ``u_{jS + S - 1} = c_j`` exactly, and ``S = 1`` gives the chunk itself. The last executed command
at a decision is the env's previous action, or at an episode's start the pose the env begins in,
in action units (joint mode: the joint state, grippers normalized as the commands are; ee mode:
``("observation", "ee_pose")``). :class:`LastCommand` keeps it in the observation. In ee mode the
quaternion is interpolated linearly too (the IK target is normalized downstream).

:class:`EnvRateCommands` is the expansion as a TensorDict module: after a policy it writes the
env-rate commands under :data:`ENV_CHUNK_KEY`, the chunk key a
:class:`~torchrl.modules.MultiStepActorWrapper` of ``16·S`` steps reads
(``PactWAMPolicy.env_actor`` composes the two; ``pact_rl.collectors``' planners write the same key).

Examples:
    >>> import torch
    >>> chunk = torch.tensor([[[1.0], [2.0]]])            # [B=1, H=2, A=1]: c_0 = 1, c_1 = 2
    >>> expand_commands(chunk, torch.zeros(1, 1), 4)[0, :, 0]   # from the last command 0, S = 4
    tensor([0.2500, 0.5000, 0.7500, 1.0000, 1.2500, 1.5000, 1.7500, 2.0000])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

__all__ = ["LAST_COMMAND_KEY", "CHUNK_KEY", "ENV_CHUNK_KEY", "LastCommand", "EnvRateCommands", "expand_commands",
           "initial_command_key"]

LAST_COMMAND_KEY = ("observation", "last_command")
CHUNK_KEY = ("vla_action", "chunk")          # the policy's H commands, S env steps apart: [B, H, A]
ENV_CHUNK_KEY = ("vla_action", "env_chunk")  # the env-rate commands, one per env step: [B, H·S, A]


def expand_commands(chunk: torch.Tensor, last: torch.Tensor, stride: int) -> torch.Tensor:
    """Env-rate commands ``[B, H*S, A]`` from policy-rate commands ``chunk`` ``[B, H, A]`` and the
    last executed command ``last`` ``[B, A]`` (module docstring)."""
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride: expected an int >= 1, got {stride!r}")
    if chunk.ndim != 3:
        raise ValueError(f"chunk: expected [B, H, A], got {tuple(chunk.shape)}")
    if tuple(last.shape) != (chunk.shape[0], chunk.shape[2]):
        raise ValueError(f"last: expected [B, A] = {[chunk.shape[0], chunk.shape[2]]} (the last executed "
                         f"command of each element), got {list(last.shape)}")
    if stride == 1:
        return chunk
    prev = torch.cat([last[:, None].to(chunk), chunk[:, :-1]], 1)                   # c_{j-1}: [B, H, A]
    frac = torch.arange(1, stride + 1, dtype=chunk.dtype, device=chunk.device) / stride  # i / S: [S]
    # lerp is exact at weight 1: the last env command of interval j is c_j itself
    out = torch.lerp(prev[:, :, None], chunk[:, :, None], frac[None, None, :, None])  # [B, H, S, A]
    return out.reshape(chunk.shape[0], -1, chunk.shape[2])


class EnvRateCommands(TensorDictModuleBase):
    """The policy's chunk expanded to env-rate commands (:func:`expand_commands`), as a module.

    Contract (``B`` decisions):
        reads  ``("vla_action", "chunk")`` float ``[B, H, A]`` and, for ``stride > 1``,
               ``("observation", "last_command")`` ``[B, A]`` (:class:`LastCommand` on the env);
        writes ``("vla_action", "env_chunk")`` float ``[B, H·stride, A]``.

    Args:
        stride: the policy's ``action_stride`` S (env steps per policy step).
    """

    def __init__(self, stride: int):
        super().__init__()
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride: expected an int >= 1 (env steps per policy step), got {stride!r}")
        self.stride = stride
        self.in_keys = [CHUNK_KEY, *([LAST_COMMAND_KEY] if stride > 1 else [])]
        self.out_keys = [ENV_CHUNK_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(CHUNK_KEY, None)
        if chunk is None:
            raise KeyError(f"{CHUNK_KEY!r}: EnvRateCommands expands the policy's chunk; run it after the policy")
        if self.stride == 1:
            return tensordict.set(ENV_CHUNK_KEY, chunk)
        last = tensordict.get(LAST_COMMAND_KEY, None)
        if last is None:
            raise KeyError(f"{LAST_COMMAND_KEY!r}: a policy with action_stride {self.stride} interpolates from "
                           "the last executed command; add pact_rl.envs.commands.LastCommand to the env "
                           "(PactWAMPolicy.env_transform() includes it)")
        return tensordict.set(ENV_CHUNK_KEY, expand_commands(chunk, last.to(chunk), self.stride))


def initial_command_key(action_mode: str) -> tuple[str, str]:
    """The observation that holds the env's pose in action units at an episode's start."""
    keys = {"joint": ("observation", "state"), "ee": ("observation", "ee_pose")}
    if action_mode not in keys:
        raise ValueError(f"action_mode: expected one of {list(keys)}, got {action_mode!r}")
    return keys[action_mode]


class LastCommand(Transform):
    """Writes the last executed command to ``("observation", "last_command")`` ``[*B, A]``.

    At reset it is the pose the env begins in, in action units (``init_key``: the joint state in
    joint mode, ``("observation", "ee_pose")`` in ee mode); after each step, the action that step
    executed. Elements a partial step skipped (``"_step"`` False) keep theirs. Executors of
    policies with ``action_stride > 1`` interpolate from it (:func:`expand_commands`).

    Args:
        action_dim: the env's action size.
        init_key: the observation copied at reset (same size as the action).
        action_key: the action read at each step.
    """

    def __init__(self, action_dim: int, *, init_key=("observation", "state"), action_key="action"):
        super().__init__(in_keys=[], out_keys=[LAST_COMMAND_KEY])
        self.action_dim = int(action_dim)
        self.init_key = init_key
        self.action_key = action_key

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        init = tensordict_reset.get(self.init_key, None)
        if init is None or init.shape[-1] != self.action_dim:
            got = None if init is None else tuple(init.shape)
            raise ValueError(f"{self.init_key!r}: LastCommand needs the env's pose in action units "
                             f"[*B, {self.action_dim}] at reset, got {got}")
        tensordict_reset.set(LAST_COMMAND_KEY, init.to(torch.float32).clone())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        next_tensordict.set(LAST_COMMAND_KEY, action.to(torch.float32).clone())
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[LAST_COMMAND_KEY] = Unbounded((*observation_spec.shape, self.action_dim),
                                                       dtype=torch.float32, device=observation_spec.device)
        return observation_spec

"""Put a private simulator at any decision point of a running episode and replay actions from it.

A TorchRL env built with ``make_env(..., sim_state=True)`` writes, with every observation,

* ``("sim", "state")``: float64 ``[n]``, MuJoCo's integration state (``mjSTATE_INTEGRATION``),
* ``("sim", "step")``: int64 ``[1]``, the control step count of the episode,

next to ``"episode_seed"``. These three values are plain tensors, so they travel through
``ParallelEnv`` workers, collectors and replay buffers. :class:`SimReplayer` rebuilds the episode
from its seed (layout, appearance, instruction), then loads the physics state: the replayer is at
exactly the decision point, and stepping it with the same actions reproduces what the env would do.
Privileged consumers (the simulator-replay reviewer, scripted actors that preview their own chunks)
use it; a policy under evaluation never needs it.
"""

from __future__ import annotations

from dataclasses import replace

import dm_env
import numpy as np

from pact_rl.envs.base import CAMERAS, BimanualEnvironment
from pact_rl.envs.registry import make_dm_env

__all__ = ["SimReplayer"]


class SimReplayer:
    """A private dm_control env of one task configuration that restores decision points.

    Args: as :func:`pact_rl.envs.make_dm_env` (``task``, ``variant``, ``cameras``, ``image_size``,
    ``action_mode``, ``instructions``); ``max_steps`` bounds replays (default: the env default).

    Examples:
        >>> from pact_rl.envs import make_env
        >>> from pact_rl.envs.replay import SimReplayer
        >>> env = make_env("transfer_cube", cameras=("top",), sim_state=True, seed=0)
        >>> td = env.reset()
        >>> rep = SimReplayer("transfer_cube", cameras=("top",))
        >>> ts = rep.restore(td["episode_seed"], td["sim", "state"], td["sim", "step"])
        >>> ts.observation["images"]["top"].shape
        (96, 96, 3)
    """

    def __init__(self, task: str, *, variant: str = "clean", cameras=CAMERAS, image_size: int = 96,
                 action_mode: str = "joint", instructions: str = "train", max_steps: int | None = None):
        kwargs = dict(variant=variant, cameras=cameras, image_size=image_size, action_mode=action_mode,
                      instructions=instructions)
        if max_steps is not None:
            kwargs["max_steps"] = max_steps
        self.config = dict(task=task, **kwargs)
        self.env: BimanualEnvironment = make_dm_env(task, **kwargs)
        self._episode_seed: int | None = None

    @staticmethod
    def _scalar(value, name: str) -> int:
        arr = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value)
        if arr.size != 1 or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{name}: expected one integer, got {arr.dtype} array of shape {arr.shape}")
        return int(arr.reshape(()))

    def restore(self, episode_seed, sim_state, step) -> dm_env.TimeStep:
        """Put the simulator at control step ``step`` of the episode built by ``episode_seed``,
        with physics state ``sim_state``; returns the observation there (FIRST at step 0, else MID).
        """
        seed = self._scalar(episode_seed, "episode_seed")
        step = self._scalar(step, "step")
        state = np.asarray(sim_state.detach().cpu() if hasattr(sim_state, "detach") else sim_state,
                           dtype=np.float64)
        expected = self.env._get_physics_state().shape
        if state.shape != expected:
            raise ValueError(f"sim_state: expected a float64 vector of shape {expected} for task "
                             f"{self.config['task']!r}, got shape {state.shape}")
        if step < 0:
            raise ValueError(f"step: expected a non-negative control step, got {step}")
        if seed != self._episode_seed:  # rebuilding the episode costs one reset; reuse it
            self.env.reset_to_episode(seed)
            self._episode_seed = seed
            self._start = self.env.snapshot()
        snap = replace(self._start, physics_state=state, step_count=step, reset_next_step=False)
        return self.env.restore(snap)

    def rollout(self, actions) -> list[dm_env.TimeStep]:
        """Step the restored simulator through ``actions`` ``[k, d_a]``; stops early at a LAST step.

        Returns the time steps after each executed action (``len <= k``)."""
        out = []
        for a in np.asarray(actions.detach().cpu() if hasattr(actions, "detach") else actions):
            ts = self.env.step(a)
            out.append(ts)
            if ts.last():
                break
        return out

    def close(self) -> None:
        self.env.close()

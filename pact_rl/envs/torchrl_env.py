"""TorchRL env of the bimanual suite, in TorchRL's VLA key layout.

Keys (``torchrl.data.vla.schema``), for cameras ``cams`` at ``image_size`` S:

* ``("observation", "image", <cam>)``: uint8 ``[3, S, S]`` (C×H×W);
* ``("observation", "state")``: float32 ``[14]`` (joints + normalized grippers, ALOHA layout);
* ``("observation", "qvel")``: float32 ``[14]``; ``("observation", "ee_pose")``: float32 ``[16]``;
* ``"language_instruction"``: non-tensor string at the root;
* ``"success"``: bool ``[1]``; ``"stage"``: int64 ``[1]`` (the task's reward stage, ACT's 0–4 for
  the ALOHA tasks); ``"diverged"``: bool ``[1]`` (the physics diverged and the episode ended);
  ``"episode_seed"``: int64 ``[1]`` (rebuilds the episode's randomization);
* with ``sim_state=True``: ``("sim", "state")`` float64 ``[n]`` (MuJoCo integration state) and
  ``("sim", "step")`` int64 ``[1]``, which ``pact_rl.envs.replay.SimReplayer`` restores;
* ``"reward"`` = float(success), ``"terminated"`` on success or divergence, ``"truncated"`` at the
  step limit, ``"done"`` = either — the success contract of TorchRL's ``LiberoEnv``.

The raw dm_control env stays reachable as ``env.dm_env`` (``snapshot()`` / ``restore()``).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from pact_rl.envs.base import CAMERAS
from pact_rl.envs.constants import DEFAULT_MAX_STEPS
from pact_rl.envs.registry import make_dm_env


class BimanualEnv(EnvBase):
    """TorchRL env over ``make_dm_env(task, ...)``; same arguments, plus ``device``.

    Examples:
        >>> from pact_rl.envs import make_env
        >>> env = make_env("transfer_cube", cameras=("top",), seed=0)
        >>> td = env.rollout(3)
        >>> td["observation", "image", "top"].shape
        torch.Size([3, 3, 96, 96])
    """

    batch_locked = True

    def __init__(self, task: str, *, variant: str = "clean", cameras=CAMERAS, image_size: int = 96,
                 action_mode: str = "joint", seed: int | None = None, instructions: str = "train",
                 max_steps: int = DEFAULT_MAX_STEPS, sim_state: bool = False, device=None):
        super().__init__(device=device, batch_size=torch.Size([]))
        if isinstance(cameras, str):
            cameras = (cameras,)
        self.task_name = task
        self.dm_env = make_dm_env(task, variant=variant, cameras=tuple(cameras),
                                  image_size=image_size, action_mode=action_mode, seed=seed,
                                  instructions=instructions, max_steps=max_steps)
        self.cameras = tuple(cameras)
        self.sim_state = bool(sim_state)
        self._make_specs()

    def _make_specs(self) -> None:
        dm = self.dm_env
        s = dm.task.image_size
        dev = self.device
        images = Composite(
            {c: Bounded(0, 255, (3, s, s), dtype=torch.uint8, device=dev) for c in self.cameras},
            shape=(), device=dev)
        observation = Composite(
            state=Unbounded((14,), dtype=torch.float32, device=dev),
            qvel=Unbounded((14,), dtype=torch.float32, device=dev),
            ee_pose=Unbounded((16,), dtype=torch.float32, device=dev),
            shape=(), device=dev)
        if self.cameras:
            observation["image"] = images
        bool1 = dict(n=2, shape=(1,), dtype=torch.bool, device=dev)
        self.observation_spec = Composite(
            observation=observation,
            language_instruction=NonTensor(shape=(), example_data="instruction", device=dev),
            success=Categorical(**bool1),
            diverged=Categorical(**bool1),
            stage=Bounded(0, dm.task.max_stage, (1,), dtype=torch.int64, device=dev),
            episode_seed=Unbounded((1,), dtype=torch.int64, device=dev),
            shape=(), device=dev)
        if self.sim_state:
            n = self.dm_env._get_physics_state().shape[0]
            self.observation_spec["sim"] = Composite(
                state=Unbounded((n,), dtype=torch.float64, device=dev),
                step=Unbounded((1,), dtype=torch.int64, device=dev), shape=(), device=dev)
        a = dm.action_spec()
        self.action_spec = Bounded(torch.tensor(np.array(a.minimum), dtype=torch.float32),
                                   torch.tensor(np.array(a.maximum), dtype=torch.float32),
                                   a.shape, dtype=torch.float32, device=dev)
        self.reward_spec = Bounded(0.0, 1.0, (1,), dtype=torch.float32, device=dev)
        self.done_spec = Composite(done=Categorical(**bool1), terminated=Categorical(**bool1),
                                   truncated=Categorical(**bool1), shape=(), device=dev)

    def _read(self, obs: dict) -> TensorDict:
        observation = {
            "state": torch.as_tensor(obs["state"], dtype=torch.float32),
            "qvel": torch.as_tensor(obs["qvel"], dtype=torch.float32),
            "ee_pose": torch.as_tensor(obs["ee_pose"], dtype=torch.float32),
        }
        if self.cameras:
            observation["image"] = {c: torch.from_numpy(obs["images"][c]).permute(2, 0, 1).contiguous()
                                    for c in self.cameras}
        out = {
            "observation": observation,
            "language_instruction": str(obs["language_instruction"]),
            "success": torch.tensor([bool(obs["success"])]),
            "diverged": torch.tensor([bool(obs["diverged"])]),
            "stage": torch.tensor([int(obs["stage"])], dtype=torch.int64),
            "episode_seed": torch.tensor([self.dm_env.task.episode.episode_seed], dtype=torch.int64),
        }
        if self.sim_state:
            out["sim"] = {"state": torch.from_numpy(self.dm_env._get_physics_state()),
                          "step": torch.tensor([self.dm_env._step_count], dtype=torch.int64)}
        return TensorDict(out, batch_size=[], device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, *, seed: int | None = None,
               **kwargs) -> TensorDictBase:
        """``seed``: reset into the first episode of env seed ``seed`` (``set_seed(seed)``, then
        reset: the episode ``make_env(..., seed=seed).reset()`` gives). Batched envs pass it per
        worker: ``env.reset(list_of_kwargs=[{"seed": s0}, {"seed": s1}, ...])``."""
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed: expected an int >= 0, got {seed!r}")
            self._set_seed(int(seed))
        ts = self.dm_env.reset()
        out = self._read(ts.observation)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        ts = self.dm_env.step(action)
        out = self._read(ts.observation)
        success = bool(ts.observation["success"])
        terminated = ts.last() and ts.discount == 0.0
        truncated = ts.last() and not terminated
        out.set("reward", torch.tensor([float(success)], dtype=torch.float32))
        out.set("terminated", torch.tensor([terminated]))
        out.set("truncated", torch.tensor([truncated]))
        out.set("done", torch.tensor([bool(ts.last())]))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.dm_env.task._random = np.random.RandomState(seed)

    # snapshot / restore of the underlying simulator (proposal-prefix replay)
    def snapshot(self):
        return self.dm_env.snapshot()

    def restore(self, snapshot) -> TensorDictBase:
        """Restore the simulator and return the observation TensorDict at that state."""
        ts = self.dm_env.restore(snapshot)
        out = self._read(ts.observation)
        out.update(self.full_done_spec.zero())
        return out

    def close(self, *, raise_if_closed: bool = True):
        self.dm_env.close()
        super().close(raise_if_closed=raise_if_closed)

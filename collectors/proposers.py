"""Proposers: TensorDict modules that propose an action chunk and per-step visual previews.

The proposer contract (what every executor in :mod:`pact_rl.collectors.execution` drives):

* reads the observation TensorDict, batched ``[B]``;
* writes ``("vla_action", "chunk")`` float32 ``[B, 16, d_a]`` and, per camera, the previews
  ``("forecast", "image", <cam>)`` ``[B, 16, 3, H, W]``: uint8, or float in [0, 1] (what the world
  model's codec decodes); preview ``j`` is the predicted view *after* action ``j`` (pair
  ``(a_{t+j-1}, O_{t+j})`` of the paper);
* may read ``ATTEMPT_KEY`` (int64 ``[B, 1]``), the resample index the Proposal Review planner
  writes before each call (0 for the first proposal of a decision); a sampling proposer draws fresh
  noise anyway and can ignore it.

:class:`ScriptedNoisyProposer` is the privileged test proposer: the task's scripted expert with
seeded noise, previews rendered by replaying the noisy chunk on a restored simulator.
``PROPOSERS`` / :func:`register_proposer` / :func:`make_proposer` name proposer factories, so
``pact-rl evaluate --proposer NAME`` and the evaluation recipe can build any registered proposer in
every worker process.
"""

from __future__ import annotations

import collections
import math
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pact_rl.envs.base import ACTION_MODES, CAMERAS, VARIANTS, check_choice
from pact_rl.envs.commands import CHUNK_KEY  # the policy-rate chunk every proposer writes
from pact_rl.options import check_options, forwards_to

__all__ = ["CHUNK_KEY", "ATTEMPT_KEY", "forecast_key", "ScriptedNoisyProposer", "PROPOSERS",
           "register_proposer", "make_proposer"]

ATTEMPT_KEY = ("pr", "attempt")
# what evaluate passes every proposer factory besides seed and the proposer's own options
ENV_CONFIG_KEYS = ("task", "variant", "cameras", "image_size", "action_mode", "instructions", "max_steps")
HORIZON = 16


def forecast_key(camera: str) -> tuple[str, str, str]:
    """Key of the previews of ``camera``: ``("forecast", "image", camera)``."""
    return ("forecast", "image", camera)


def _check_nonneg(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value < 0:
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return float(value)


class ScriptedNoisyProposer(TensorDictModuleBase):
    """The task's scripted expert, perturbed by seeded noise, previewed on a restored simulator.

    For each batch element the proposer puts a private :class:`~pact_rl.envs.replay.SimReplayer`
    at the decision point (``"episode_seed"``, ``("sim", "state")``, ``("sim", "step")``, which the
    env writes when built with ``sim_state=True``) and rolls 16 steps forward: at each step the
    expert's action for the state reached so far, plus noise, clipped to the action bounds, is
    recorded and executed, and the cameras are rendered. The recorded actions are the chunk and
    the renders its previews — replaying the chunk from the decision point reproduces the
    previews exactly (the env steps the same float32 actions), so a noise-free proposer previews
    the future perfectly.

    *Resuming the expert mid-episode.* Experts plan once, from the episode's first state (object
    poses), and then follow a time-indexed waypoint plan (``ScriptedExpert.target(t)``), turned
    into joint targets by IK from the current joint positions. So the proposer plans once per
    episode seed (a reset of the replayer into the episode, cached, ``cache_size`` episodes) and,
    at control step ``s``, emits ``target(s + 1 + j)`` through IK from the replayed state: with
    no noise this is exactly the action the expert itself would take there (checked to 1e-10).

    *Noise.* ``noise`` is the standard deviation of i.i.d. Gaussian noise added to every action
    component (action units: radians for arm joints, normalized gripper, metres and quaternion
    components in ``ee`` mode, where the env renormalizes quaternions). With probability
    ``bad_prob`` the proposal is *bad*: from a uniformly drawn onset step, a constant offset
    ``N(0, bad_scale)`` per component ramps in over 4 steps, so the proposal goes wrong part-way
    through (early checkpoints may stay fine, later ones do not). The generator is seeded by
    ``(seed, episode_seed, step, attempt)``: runs are reproducible, and a resample (the next
    ``attempt``) is a different proposal from the same context.

    Args:
        task, variant, cameras, image_size, action_mode, instructions: the env configuration
            (as :func:`pact_rl.envs.make_env`); previews are rendered for ``cameras``.
        noise: Gaussian noise std (>= 0).
        bad_prob: probability in [0, 1] of a bad proposal.
        bad_scale: std of a bad proposal's offset (>= 0).
        seed: base seed of the noise.
        max_steps: the env's episode limit (a replay stops where the env would).
        cache_size: planned episodes kept.

    Contract: in ``"episode_seed"`` int64 ``[B, 1]``, ``("sim", "state")`` float64 ``[B, n]``,
    ``("sim", "step")`` int64 ``[B, 1]``, optionally ``ATTEMPT_KEY`` int64 ``[B, 1]``; out
    ``("vla_action", "chunk")`` float32 ``[B, 16, d_a]`` and ``("forecast", "image", cam)`` uint8
    ``[B, 16, 3, S, S]``. If the replayed episode ends inside the chunk (success, divergence or
    the step limit), the remaining actions repeat the last one and the remaining previews the
    last frame (the env stops there too).

    Examples:
        >>> from pact_rl.envs import make_env
        >>> from torchrl.envs import SerialEnv
        >>> env = SerialEnv(1, lambda: make_env("transfer_cube", cameras=("top",), image_size=48,
        ...                                     sim_state=True))
        >>> prop = ScriptedNoisyProposer("transfer_cube", cameras=("top",), image_size=48, noise=0.01)
        >>> td = prop(env.reset())
        >>> td["vla_action", "chunk"].shape, td["forecast", "image", "top"].shape
        (torch.Size([1, 16, 14]), torch.Size([1, 16, 3, 48, 48]))
    """

    def __init__(self, task: str, *, cameras=("top",), image_size: int = 96, variant: str = "clean",
                 action_mode: str = "joint", instructions: str = "train", noise: float = 0.02,
                 bad_prob: float = 0.0, bad_scale: float = 0.3, seed: int = 0,
                 max_steps: int | None = None, cache_size: int = 32):
        super().__init__()
        from pact_rl.envs import TASKS

        check_choice("task", task, TASKS)
        check_choice("variant", variant, VARIANTS)
        check_choice("action_mode", action_mode, ACTION_MODES)
        cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        for cam in cameras:
            check_choice("camera", cam, CAMERAS)
        self.noise = _check_nonneg("noise", noise)
        self.bad_scale = _check_nonneg("bad_scale", bad_scale)
        bad_prob = _check_nonneg("bad_prob", bad_prob)
        if bad_prob > 1:
            raise ValueError(f"bad_prob: expected a probability in [0, 1], got {bad_prob!r}")
        self.bad_prob = bad_prob
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed: expected an int >= 0, got {seed!r}")
        if not isinstance(cache_size, int) or cache_size < 1:
            raise ValueError(f"cache_size: expected an int >= 1, got {cache_size!r}")
        self.seed = seed
        self.cache_size = cache_size
        self.config = dict(task=task, variant=variant, cameras=cameras, image_size=image_size,
                           action_mode=action_mode, instructions=instructions, max_steps=max_steps)
        self.cameras = cameras
        self.in_keys = ["episode_seed", ("sim", "state"), ("sim", "step")]
        self.out_keys = [CHUNK_KEY, *(forecast_key(c) for c in cameras)]
        self._replayer = None  # built on first use, in the process that runs the proposer
        self._experts: collections.OrderedDict[int, object] = collections.OrderedDict()
        self.last_bad: list[bool] = []  # whether each element of the last call was a bad proposal

    # the replayer is process-local state: never pickle it (policy factories, worker processes)
    previews_source = "simulator"  # its previews are renders of the noisy chunk replayed

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_replayer"] = None
        state["_experts"] = collections.OrderedDict()
        return state

    @property
    def replayer(self):
        if self._replayer is None:
            from pact_rl.envs.replay import SimReplayer

            self._replayer = SimReplayer(**self.config)
        return self._replayer

    def _expert(self, episode_seed: int):
        from pact_rl.envs import make_expert

        expert = self._experts.get(episode_seed)
        if expert is None:
            env = self.replayer.env
            env.reset_to_episode(episode_seed)  # the episode's first state: plan from it
            expert = make_expert(env)
            expert.reset()
            self._experts[episode_seed] = expert
            while len(self._experts) > self.cache_size:
                self._experts.popitem(last=False)
        else:
            self._experts.move_to_end(episode_seed)
        return expert

    def noise_rng(self, episode_seed: int, step: int, attempt: int) -> np.random.Generator:
        """The generator of the proposal at (episode_seed, step, attempt)."""
        return np.random.default_rng([self.seed, episode_seed, step, attempt])

    def perturbation(self, rng: np.random.Generator, dim: int) -> tuple[np.ndarray, bool]:
        """Noise ``[16, dim]`` of one proposal and whether it is a bad one."""
        eps = rng.normal(0.0, 1.0, size=(HORIZON, dim)) * self.noise
        bad = bool(rng.random() < self.bad_prob)
        if bad:
            onset = int(rng.integers(HORIZON))
            ramp = np.clip((np.arange(HORIZON) - onset + 1) / 4.0, 0.0, 1.0)[:, None]
            eps = eps + ramp * rng.normal(0.0, self.bad_scale, size=(1, dim))
        return eps, bad

    def propose_one(self, episode_seed: int, sim_state, step: int, attempt: int = 0):
        """Chunk float32 ``[16, d_a]``, previews ``{cam: uint8 [16, 3, S, S]}``, bad flag."""
        expert = self._expert(episode_seed)
        rep = self.replayer
        ts = rep.restore(episode_seed, sim_state, step)
        env = rep.env
        spec = env.action_spec()
        lo, hi = np.asarray(spec.minimum, np.float64), np.asarray(spec.maximum, np.float64)
        eps, bad = self.perturbation(self.noise_rng(episode_seed, step, attempt), spec.shape[0])
        ee_mode = env.task.action_mode == "ee"
        actions, frames = [], {c: [] for c in self.cameras}
        for j in range(HORIZON):
            if ts.last():  # the env ends here too: pad with the last action and frame
                actions.append(actions[-1])
                for c in self.cameras:
                    frames[c].append(frames[c][-1])
                continue
            ee = expert.target(step + 1 + j)
            a = ee if ee_mode else expert.ee_to_joint(ee)
            # the float32 value is what the TorchRL env will send: replay exactly that
            a = np.clip(a + eps[j], lo, hi).astype(np.float32)
            actions.append(a)
            ts = env.step(a.astype(np.float64))
            for c in self.cameras:
                frames[c].append(ts.observation["images"][c].transpose(2, 0, 1))
        chunk = np.stack(actions)
        previews = {c: np.stack(v) for c, v in frames.items()}
        return chunk, previews, bad

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 1:
            raise ValueError("ScriptedNoisyProposer: expected a TensorDict with one batch dim [B], "
                             f"got batch_size {tuple(tensordict.batch_size)} (wrap an unbatched env "
                             "in SerialEnv(1, ...))")
        for key in self.in_keys:
            if key not in tensordict.keys(True):
                raise KeyError(f"ScriptedNoisyProposer: missing {key!r}; build the env with "
                               "make_env(..., sim_state=True)")
        seeds = tensordict.get("episode_seed").reshape(-1)
        states = tensordict.get(("sim", "state"))
        steps = tensordict.get(("sim", "step")).reshape(-1)
        attempts = tensordict.get(ATTEMPT_KEY, None)
        attempts = torch.zeros_like(steps) if attempts is None else attempts.reshape(-1)
        chunks, previews, bads = [], {c: [] for c in self.cameras}, []
        for b in range(tensordict.shape[0]):
            chunk, prev, bad = self.propose_one(int(seeds[b]), states[b], int(steps[b]),
                                                int(attempts[b]))
            chunks.append(torch.from_numpy(chunk))
            for c in self.cameras:
                previews[c].append(torch.from_numpy(prev[c]))
            bads.append(bad)
        self.last_bad = bads
        tensordict.set(CHUNK_KEY, torch.stack(chunks).to(tensordict.device))
        for c in self.cameras:
            tensordict.set(forecast_key(c), torch.stack(previews[c]).to(tensordict.device))
        return tensordict

    def close(self) -> None:
        if self._replayer is not None:
            self._replayer.close()
            self._replayer = None
        self._experts.clear()


# ------------------------------------------------------------------------------ factory registry
ProposerFactory = Callable[..., TensorDictModuleBase]
# name -> factory, or "module:attr" of a factory imported on first use (heavy proposers, e.g. a
# trained world model, register by path so that listing the names imports nothing)
PROPOSERS: dict[str, ProposerFactory | str] = {}


def register_proposer(name: str, factory: ProposerFactory | str | None = None):
    """Register ``factory(**env_config, seed=..., **options) -> proposer`` under ``name`` (usable
    as a decorator), or a ``"module:attr"`` path to it. ``env_config`` is what
    :func:`pact_rl.collectors.evaluate.evaluate` passes to every proposer: ``task, variant,
    cameras, image_size, action_mode, instructions, max_steps`` (``ENV_CONFIG_KEYS``); ``seed`` is
    the evaluation seed; ``options`` are the proposer's own (``noise``, a ``checkpoint`` path, ...).

    Options are parsed and checked against the factory's signature (:func:`check_proposer_options`,
    :mod:`pact_rl.options`): annotate its parameters; a factory that passes ``**kwargs`` on declares
    where with :func:`pact_rl.options.forwards_to`, and one with ``**kwargs`` and no declared target
    accepts any key (nothing to check it against)."""

    def add(f):
        if name in PROPOSERS and PROPOSERS[name] is not f:
            raise ValueError(f"proposer {name!r} is already registered ({PROPOSERS[name]!r})")
        PROPOSERS[name] = f
        return f

    return add if factory is None else add(factory)


def proposer_factory(name: str) -> ProposerFactory:
    """The factory registered as ``name`` (a ``"module:attr"`` path is imported now)."""
    if name not in PROPOSERS:
        raise ValueError(f"proposer must be one of {sorted(PROPOSERS)}, got {name!r}")
    factory = PROPOSERS[name]
    if isinstance(factory, str):
        import importlib

        module, _, attr = factory.partition(":")
        factory = getattr(importlib.import_module(module), attr)
    return factory


def check_proposer_options(proposer: str | ProposerFactory, options: dict, *,
                           what: str = "proposer_options") -> dict:
    """``options`` of ``proposer`` (a registered name or a factory) parsed and checked against its
    factory's signature (:func:`pact_rl.options.check_options`): the env configuration
    (``ENV_CONFIG_KEYS``) is the run's, not an option; ``seed`` defaults to the run's seed.
    ``what`` starts each message (``"--proposer-option"`` on the command line)."""
    factory = proposer_factory(proposer) if isinstance(proposer, str) else proposer
    name = f"{proposer} proposer" if isinstance(proposer, str) else \
        f"proposer {getattr(proposer, '__name__', type(proposer).__name__)}"
    return check_options(factory, options, what=what, name=name, supplied=ENV_CONFIG_KEYS, defaults=("seed",))


def make_proposer(name: str, **kwargs) -> TensorDictModuleBase:
    """Build the registered proposer ``name`` from ``kwargs`` (env configuration, seed and its own
    options), parsed and checked against its factory's signature first (:mod:`pact_rl.options`):
    ``make_proposer("policy", ..., stpes=2)`` is refused naming ``steps``."""
    factory = proposer_factory(name)
    return factory(**check_options(factory, kwargs, what="proposer option", name=f"{name} proposer"))


# the trained world model (pact_rl.modules.actor.PactWAMPolicy), options: checkpoint, steps, bf16
register_proposer("policy", "pact_rl.modules.actor:policy_proposer")


@register_proposer("scripted")
@forwards_to(ScriptedNoisyProposer)
def scripted_proposer(task: str, **kwargs) -> ScriptedNoisyProposer:
    """``ScriptedNoisyProposer(task, **kwargs)`` (options: ``noise, bad_prob, bad_scale, seed``)."""
    return ScriptedNoisyProposer(task, **kwargs)

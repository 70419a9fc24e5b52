"""Closed-loop execution in TorchRL: executors, the abort transform, primers and env builders.

An *executor* is a TorchRL actor that turns a proposer (see :mod:`pact_rl.collectors.proposers`)
into one action per env step:

* ``"full"``, ``"fixed12"``, ``"fixed6"``: :class:`~torchrl.modules.MultiStepActorWrapper` with
  ``replan_interval`` 16 / 12 / 6 around a :class:`~pact_rl.collectors.planner.FixedHorizonPlanner`;
* ``"pr"``: :class:`ApprovedPrefixActorWrapper` around a
  :class:`~pact_rl.collectors.planner.ProposalReviewPlanner` — propose, review, execute the first
  ``k`` approved actions, replan; after ``1 + max_resamples`` unapproved proposals the planner
  raises ``abort`` and :class:`AbortOnFlag` ends the episode as a failure without executing
  anything (``on_exhausted="abort"``, the default; ``"best"`` / ``"hold"`` execute a fallback
  prefix instead and replan after it).

The policy's time step. A proposer with ``action_stride`` S (env steps per policy step, read from
its checkpoint: ``PactWAMPolicy.action_stride``) proposes 16 commands S env steps apart; the
planners expand them to ``16·S`` env-rate commands (linear interpolation from the last executed
command, :mod:`pact_rl.envs.commands`), and every count of the protocols is in policy steps: PR's
k ∈ {0, 4, 8, 12, 16} executes k·S env steps, Full / Fixed-12 / Fixed-6 execute 16 / 12 / 6 policy
steps = 16·S / 12·S / 6·S env steps. S = 1 is the env rate (the paper's setting).

Keys. The planners write, next to the env-rate commands, per-decision values broadcast over the
``16·S`` env steps ("chunks", TORCHRL_NOTES §2); the wrapper caches them and emits the current
step's value:

=====================================  ==============================  ========================
chunk (cached, ``[B, 16·S, ...]``)      per step                        meaning
=====================================  ==============================  ========================
``("vla_action", "env_chunk")`` f32     ``"action"`` ``[B, d_a]``       the env command
``"approved_k_chunk"`` int64 ``[1]``    ``"approved_k"``                k (policy steps)
``"abort_chunk"`` bool ``[1]``          ``"abort"``                     end the episode now
``("pr", "decision_chunk")`` int64      ``("pr", "decision")``          id in the planner's log
``("pr", "proposals_chunk")`` int64     ``("pr", "proposals")``         proposals made
``("pr", "faults_chunk")`` int64        ``("pr", "faults")``            technical faults
``("pr", "status_chunk")`` int64 [4]    ``("pr", "status")`` ``[4]``    last review's statuses
``("pr", "proposal_latency_chunk")``    ``("pr", "proposal_latency")``  s, all proposals
``("pr", "review_latency_chunk")``      ``("pr", "review_latency")``    s, all reviews
=====================================  ==============================  ========================

The proposer's own 16 commands are ``("vla_action", "chunk")`` (not cached; kept per proposal in
the planner's log with ``keep_previews``).

Status codes: ``STATUS_CODES`` (0 no answer, 1 A, 2 R, 3 U) at checkpoints 4, 8, 12, 16. A new
decision starts where ``"counter"`` is 1. Previews never enter the cached subtree (a rollout
stores the cache at every step); the full per-decision record (statuses, blocked checkpoints and
reasons of every proposal, latencies, optionally previews) is in the planner's ``log``.

Batched envs. The executors need a batch dimension (``SerialEnv(1, ...)`` for one env) and, in
``SerialEnv`` / ``ParallelEnv``, the cache keys primed *inside* each worker
(:func:`executor_primer`, added by :func:`make_worker_env`); :class:`AbortOnFlag` goes *outside*,
in an :class:`AbortableEnv` (:func:`make_batched_env`), where the policy's ``abort`` is visible;
:class:`~pact_rl.envs.commands.LastCommand` inside each worker keeps the last executed command.
"""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase, is_non_tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import (Compose, InitTracker, ParallelEnv, SerialEnv, TensorDictPrimer, Transform,
                          TransformedEnv)
from torchrl.modules import MultiStepActorWrapper

from pact_rl.collectors.planner import (CHUNK_KEYS, ENV_CHUNK_KEY, HORIZON, PROTOCOL_HORIZON, PROTOCOLS,
                                        STATUS_CODES, FixedHorizonPlanner, ProposalReviewPlanner,
                                        proposer_stride)

__all__ = ["PROTOCOLS", "PROTOCOL_HORIZON", "STATUS_CODES", "ACTION_KEYS", "AbortOnFlag",
           "AbortableEnv", "ApprovedPrefixActorWrapper", "executor_state_spec", "executor_primer",
           "make_executor", "make_worker_env", "make_batched_env"]

# the per-step keys the wrapper emits, in the order of CHUNK_KEYS (the env-rate commands -> "action")
ACTION_KEYS = ["action" if k == ENV_CHUNK_KEY else MultiStepActorWrapper._infer_action_key_from_chunk_key(k)
               for k in CHUNK_KEYS]


class ApprovedPrefixActorWrapper(MultiStepActorWrapper):
    """A :class:`~torchrl.modules.MultiStepActorWrapper` that replans after the first ``k``
    policy steps of each chunk, ``k`` read from the cached ``k_key`` entry (TORCHRL_NOTES §2).

    The parent replans where ``is_init`` or ``counter >= n_steps``; this wrapper maps
    ``counter >= k·action_stride`` to ``n_steps`` first, so the same partial-replan machinery
    (actor called on the elements that replan only, caches refreshed by ``masked_scatter``) serves
    a variable prefix. ``k = 0`` (an aborted decision) replans at the next call, if the episode
    goes on.

    Args:
        actor: the planner; writes every key of ``chunk_keys`` with a ``[B, n_steps, ...]`` shape.
        n_steps: env steps of a chunk (``16 * action_stride``).
        k_key: the per-step approved-prefix key (default ``"approved_k"``, in policy steps), one
            of ``action_keys``.
        action_stride: env steps per policy step.
        **kwargs: as :class:`~torchrl.modules.MultiStepActorWrapper` (``chunk_keys``,
            ``action_keys``, ``init_key``).
    """

    def __init__(self, actor, n_steps: int = HORIZON, *, k_key="approved_k", action_stride: int = 1, **kwargs):
        if kwargs.get("replan_interval") is not None:
            raise ValueError("replan_interval: ApprovedPrefixActorWrapper replans after each "
                             "approved prefix; got a fixed replan_interval "
                             f"{kwargs['replan_interval']!r} (use MultiStepActorWrapper)")
        super().__init__(actor, n_steps, **kwargs)
        if k_key not in self.action_keys:
            raise ValueError(f"k_key: expected one of the action keys {self.action_keys}, got {k_key!r}")
        self.k_key = k_key
        self.action_stride = int(action_stride)

    def _init(self, tensordict: TensorDictBase):
        counter = tensordict.get(self.counter_key, None)
        k = tensordict.get(self.k_key, None)
        if counter is not None and k is not None:
            k = k.reshape(counter.shape) * self.action_stride  # policy steps -> env steps
            tensordict.set(self.counter_key,
                           torch.where(counter >= k, torch.full_like(counter, self.n_steps), counter))
        super()._init(tensordict)


def make_executor(proposer, protocol: str, *, action_dim: int, reviewer=None, cameras=("top",),
                  inputs: str = "previews", max_resamples: int = 3, deadline_s: float = 30.0,
                  privileged: dict | None = None, keep_previews: bool = False,
                  log_size: int = 4096, action_stride: int | None = None, on_exhausted: str = "abort",
                  hold_steps: int = 4):
    """The TorchRL actor that executes ``proposer`` under ``protocol``.

    Args:
        proposer: any proposer module (``("vla_action", "chunk")`` ``[B, 16, d_a]`` + previews).
        protocol: ``"full"`` | ``"fixed12"`` | ``"fixed6"`` (fixed prefix, no review) | ``"pr"``.
        action_dim: ``d_a`` (the env's action size; 14 joint, 16 ee).
        reviewer: a :class:`~pact_rl.collectors.review.Reviewer`; required for ``"pr"``, must be
            ``None`` otherwise.
        cameras, inputs, max_resamples, deadline_s, privileged, on_exhausted, hold_steps: see
            :class:`~pact_rl.collectors.planner.ProposalReviewPlanner` (``"pr"`` only;
            ``on_exhausted`` ``"best"`` / ``"hold"`` execute a fallback where ``"abort"``, the
            default, ends the episode).
        keep_previews: keep each proposal's chunk and checkpoint previews in the log (recording).
        log_size: decisions kept in the planner's log.
        action_stride: env steps per policy step; default the proposer's own ``action_stride``
            (a trained policy reads it from its checkpoint), else 1. The env needs
            :class:`~pact_rl.envs.commands.LastCommand` when it is > 1 (:func:`make_worker_env`).

    Returns:
        the executor; its planner (with the decision ``log``) is ``executor.actor``.

    Examples:
        >>> from pact_rl import pretrained
        >>> policy = pretrained.load("tiny-transfer-cube")      # action_stride S = 4
        >>> ex = make_executor(policy, "fixed6", action_dim=14)  # replans every 6 policy steps = 24 env steps
        >>> env = make_batched_env("transfer_cube", 1, cameras=("top",), history=policy.history_spec)
        >>> td = env.rollout(25, ex)                             # the env needs the policy's history and stride
        >>> td["pr", "decision"][0, :, 0].unique().tolist(), td["vla_action", "env_chunk"].shape
        ([1, 2], torch.Size([1, 25, 64, 14]))
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {list(PROTOCOLS)}, got {protocol!r}")
    stride = proposer_stride(proposer, action_stride)
    if protocol == "pr":
        if reviewer is None:
            raise ValueError("reviewer: protocol 'pr' needs a Reviewer, got None")
        planner = ProposalReviewPlanner(proposer, reviewer, action_dim=action_dim, cameras=cameras,
                                        inputs=inputs, max_resamples=max_resamples,
                                        deadline_s=deadline_s, privileged=privileged,
                                        keep_previews=keep_previews, log_size=log_size,
                                        action_stride=stride, on_exhausted=on_exhausted,
                                        hold_steps=hold_steps)
        return ApprovedPrefixActorWrapper(planner, HORIZON * stride, chunk_keys=list(CHUNK_KEYS),
                                          action_keys=list(ACTION_KEYS), action_stride=stride)
    if reviewer is not None:
        raise ValueError(f"reviewer: protocol {protocol!r} executes a fixed prefix without review; "
                         f"got a reviewer {type(reviewer).__name__} (use protocol='pr')")
    horizon = PROTOCOL_HORIZON[protocol]
    planner = FixedHorizonPlanner(proposer, horizon, action_dim=action_dim, cameras=cameras,
                                  keep_previews=keep_previews, log_size=log_size, action_stride=stride)
    return MultiStepActorWrapper(planner, HORIZON * stride, replan_interval=horizon * stride,
                                 chunk_keys=list(CHUNK_KEYS), action_keys=list(ACTION_KEYS))


# ------------------------------------------------------------------------------ specs / primers
def executor_state_spec(action_dim: int, *, shape=(), action_stride: int = 1) -> Composite:
    """Specs of the keys an executor keeps between env steps (its caches, ``16·action_stride`` env
    steps long, and ``"counter"``)."""
    shape = torch.Size(shape)
    n = HORIZON * int(action_stride)
    k = (n, 1)
    spec = {
        ENV_CHUNK_KEY: Unbounded((*shape, n, action_dim), dtype=torch.float32),
        "counter": Unbounded((*shape, 1), dtype=torch.int32),
        "approved_k_chunk": Unbounded((*shape, *k), dtype=torch.int64),
        "abort_chunk": Categorical(2, (*shape, *k), dtype=torch.bool),
        ("pr", "decision_chunk"): Unbounded((*shape, *k), dtype=torch.int64),
        ("pr", "proposals_chunk"): Unbounded((*shape, *k), dtype=torch.int64),
        ("pr", "faults_chunk"): Unbounded((*shape, *k), dtype=torch.int64),
        ("pr", "status_chunk"): Unbounded((*shape, n, 4), dtype=torch.int64),
        ("pr", "proposal_latency_chunk"): Unbounded((*shape, *k), dtype=torch.float32),
        ("pr", "review_latency_chunk"): Unbounded((*shape, *k), dtype=torch.float32),
    }
    return Composite(spec, shape=shape)


def executor_primer(action_dim: int, action_stride: int = 1) -> TensorDictPrimer:
    """Zero-filled primer of :func:`executor_state_spec`; put it inside each batched-env worker
    (``ParallelEnv`` / ``SerialEnv`` only pass keys that are in the workers' specs)."""
    return TensorDictPrimer(executor_state_spec(action_dim, action_stride=action_stride), default_value=0)


# ------------------------------------------------------------------------------ abort transform
class AbortOnFlag(Transform):
    """Ends the episode where the policy raised ``abort``, without executing its action.

    Before the step (``_inv_call``) the aborted elements are excluded from the physics step
    through TorchRL's partial-step mask ``"_step"`` (their next observation repeats the current
    one); after it, for those elements, ``truncated`` and ``done`` are set, the ``aborted``
    observation (bool ``[1]``, spec added) is True, and ``success`` / ``reward`` are forced to
    False / 0: an aborted episode is a failure. ``aborted`` is False at reset and on other steps.

    A policy output is only visible outside the workers: use
    ``AbortableEnv(ParallelEnv(n, worker), AbortOnFlag())`` (:func:`make_batched_env`;
    :class:`AbortableEnv` also handles a step where every env aborts).

    Args:
        abort_key: the policy's flag (bool ``[1]``); missing means no abort.
        aborted_key: the observation written.
        success_key, reward_key: entries forced to failure on aborted steps (skipped if absent).
    """

    def __init__(self, abort_key="abort", aborted_key="aborted", success_key="success",
                 reward_key="reward"):
        super().__init__(in_keys=[], out_keys=[aborted_key])
        self.abort_key = abort_key
        self.aborted_key = aborted_key
        self.success_key = success_key
        self.reward_key = reward_key

    def _abort_mask(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        abort = tensordict.get(self.abort_key, None)
        if abort is None:
            return None
        if abort.dtype != torch.bool or abort.numel() != tensordict.numel():
            raise ValueError(f"{self.abort_key!r}: expected one bool per env (shape "
                             f"{(*tensordict.batch_size, 1)}), got {abort.dtype} of shape "
                             f"{tuple(abort.shape)}")
        return abort.reshape(tensordict.batch_size)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        abort = self._abort_mask(tensordict)
        if abort is not None and abort.any():
            step = tensordict.get("_step", None)
            keep = ~abort if step is None else step.reshape(abort.shape) & ~abort
            tensordict.set("_step", keep)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        abort = self._abort_mask(tensordict)
        if abort is None:
            abort = torch.zeros(next_tensordict.batch_size, dtype=torch.bool,
                                device=next_tensordict.device)
        flag = abort.reshape(*next_tensordict.batch_size, 1)
        next_tensordict.set(self.aborted_key, flag.clone())
        if abort.any():
            for key in ("truncated", "done"):
                if key in next_tensordict.keys():
                    next_tensordict.set(key, next_tensordict.get(key) | flag)
            if self.success_key in next_tensordict.keys():
                next_tensordict.set(self.success_key, next_tensordict.get(self.success_key) & ~flag)
            if self.reward_key in next_tensordict.keys():
                r = next_tensordict.get(self.reward_key)
                next_tensordict.set(self.reward_key, torch.where(flag, torch.zeros_like(r), r))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset.set(self.aborted_key,
                             torch.zeros((*tensordict_reset.batch_size, 1), dtype=torch.bool,
                                         device=tensordict_reset.device))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.aborted_key] = Categorical(
            2, (*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device)
        return observation_spec


class AbortableEnv(TransformedEnv):
    """A :class:`~torchrl.envs.TransformedEnv` for :class:`AbortOnFlag`: use it in place of
    ``TransformedEnv(batched_env, AbortOnFlag())``.

    Why: when *every* env of the batch aborts at once (always the case with ``SerialEnv(1)``),
    ``TransformedEnv._step`` sees an all-False partial-step mask and returns a placeholder from
    ``_skip_tensordict`` without running any transform's ``_step`` — the abort would set no
    ``done`` and the policy would replan forever on an unchanged observation. This class runs the
    abort transforms on that placeholder too, and carries the current non-tensor entries (the
    instruction) over, which TorchRL's placeholder rebuilds from the specs on another device.
    """

    def _skip_tensordict(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._skip_tensordict(tensordict)
        for key in list(out.keys(True, False)):
            if is_non_tensor(out.get(key)) and key in tensordict.keys(True, False):
                out.set(key, tensordict.get(key))
        transforms = self.transform.transforms if isinstance(self.transform, Compose) else [self.transform]
        for t in transforms:
            if isinstance(t, AbortOnFlag):
                out = t._step(tensordict, out)
        return out


# ------------------------------------------------------------------------------ env builders
def make_worker_env(task: str, *, sim_state: bool = True, history: tuple | None = None,
                    action_stride: int | None = None, **env_kwargs) -> TransformedEnv:
    """One env for a batched-env worker: ``make_env(task, sim_state=..., **env_kwargs)`` with
    ``InitTracker``, :class:`~pact_rl.envs.commands.LastCommand` and :func:`executor_primer` for
    chunks of ``16·action_stride`` env steps (top-level, so it pickles into worker processes
    through ``functools.partial``).

    ``history=(cameras, num_frames[, stride])`` adds the history buffer a world-model proposer reads
    (:func:`pact_rl.modules.actor.history_transform`; proposers that need it expose it as their
    ``history_spec``, whose stride is their ``action_stride``). ``action_stride`` defaults to the
    history's stride (a policy's ``history_spec`` carries it), else 1."""
    from pact_rl.envs import make_env
    from pact_rl.envs.commands import LastCommand, initial_command_key

    env = make_env(task, sim_state=sim_state, **env_kwargs)
    action_dim = env.action_spec.shape[-1]
    transforms = [InitTracker(), LastCommand(action_dim, init_key=initial_command_key(
        env_kwargs.get("action_mode", "joint")))]
    if history is not None:
        from pact_rl.modules.actor import history_transform

        if len(history) not in (2, 3):
            raise ValueError(f"history: expected (cameras, num_frames) or (cameras, num_frames, stride), got {history!r}")
        cameras, num_frames, stride = (*history, 1)[:3]
        transforms.append(history_transform(tuple(cameras), int(num_frames), stride=int(stride)))
        action_stride = int(stride) if action_stride is None else action_stride
    transforms.append(executor_primer(action_dim, 1 if action_stride is None else action_stride))
    return TransformedEnv(env, Compose(*transforms))


def make_batched_env(task: str, num_workers: int, *, parallel: bool = False,
                     **env_kwargs) -> AbortableEnv:
    """``AbortableEnv(SerialEnv|ParallelEnv(num_workers, make_worker_env(task, ...)),
    AbortOnFlag())``: what every executor runs in (``env_kwargs`` as :func:`make_worker_env`)."""
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers: expected an int >= 1, got {num_workers!r}")
    factory = functools.partial(make_worker_env, task, **env_kwargs)
    batched = ParallelEnv(num_workers, factory) if parallel else SerialEnv(num_workers, factory)
    return AbortableEnv(batched, AbortOnFlag())

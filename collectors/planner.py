"""Planners: one decision per call — propose, (review, resample), and write the chunk to execute.

:class:`ProposalReviewPlanner` implements the execution rule of Proposal Review (paper §III-D):
a proposal is reviewed by :func:`pact_rl.collectors.review.review_proposal`; k > 0
approves its first k actions; k = 0 — a valid veto, or a technical fault that withholds execution
— triggers a joint resample with the same context and solver settings (the proposer is called
again on the same observation, with ``ATTEMPT_KEY`` incremented), at most ``max_resamples`` (3)
times; the 4th unapproved proposal aborts the episode (``abort`` = True, k = 0).

*What an exhausted budget does* (``on_exhausted``). ``"abort"`` (default, the paper's rule): the
4th unapproved proposal ends the episode as above. ``"best"``: the decision executes the proposal
whose first non-approved checkpoint is latest, up to it — its longest run of A statuses from
h = 4, ignoring the blocked checkpoints that later reviews named (those are what made k = 0); ties
go to the earliest proposal; where no proposal has an A at h = 4 it falls back to ``"hold"``.
``"hold"``: the robot keeps still — the last executed command repeated for ``hold_steps`` policy
steps (default 4: the shortest prefix PR ever executes, so a hold re-plans as soon as the
shortest approval would; 16 holds a whole chunk) — and re-plans. The decision records
``fallback`` (``"best"`` | ``"hold"``, ``None`` otherwise; ``fallback_attempt``: the index of the
executed proposal for ``"best"``) and its ``k`` is what it executes; ``aborted`` stays False. A
fallback only replaces the end by vetoes: when the budget's last proposal faulted the episode
still ends with the fault (``"exception"``), whatever ``on_exhausted`` says.

*What the robot does on a technical fault.* Nothing is executed for a proposal whose review faulted
(or whose proposer raised): the fault counts as an unapproved proposal and the planner resamples;
when the budget is spent the episode ends as a failure. The decision records the fault; the
episode's ``exception`` is the fault of its last proposal when that one faulted
(``termination = "exception"``), otherwise the episode ended by vetoes (``"retry_exhausted"``).

:class:`FixedHorizonPlanner` is the baselines' planner: one proposal, no review, k = the
protocol's horizon; a proposer failure aborts the episode with the exception recorded.

Both write the chunk keys of :data:`CHUNK_KEYS` at the env rate (``[B, 16·S, ...]`` for a proposer
with ``action_stride`` S: the proposal's 16 commands expanded by
:func:`pact_rl.envs.commands.expand_commands` from the last executed command
``("observation", "last_command")`` under :data:`ENV_CHUNK_KEY`, per-decision values broadcast over
the env steps); ``k`` and the fixed horizons count policy steps (k policy steps = k·S env steps) and append one record per decision to their ``log``
(:class:`DecisionLog`), keyed by the id written under ``("pr", "decision_chunk")``. Latencies:
``proposal_latency_s`` is the wall time of the proposer call that produced a proposal (a batched
call serves the elements it proposes for together: that is the time each waits), ``review
latency`` the :class:`~pact_rl.collectors.review.ProposalReview` latency; per-decision totals sum
over the decision's proposals.
"""

from __future__ import annotations

import collections
import itertools
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pact_rl.collectors.controller import CHECKPOINTS, PROTOCOL_HORIZON, PROTOCOLS
from pact_rl.collectors.proposers import ATTEMPT_KEY, CHUNK_KEY, HORIZON, forecast_key
from pact_rl.envs.commands import ENV_CHUNK_KEY, LAST_COMMAND_KEY, expand_commands

__all__ = ["PROTOCOLS", "PROTOCOL_HORIZON", "CHUNK_KEYS", "ENV_CHUNK_KEY", "STATUS_CODES", "ON_EXHAUSTED", "Attempt",
           "Decision", "DecisionLog", "FixedHorizonPlanner", "ProposalReviewPlanner", "best_prefix"]

STATUS_CODES = {None: 0, "A": 1, "R": 2, "U": 3}
ON_EXHAUSTED = ("abort", "best", "hold")  # what a decision does when its resampling budget is spent


def best_prefix(statuses: dict) -> int:
    """The longest run of approved checkpoints from h = 4 (``{h: "A" | "R" | "U" | None}``): the
    prefix before the first R/U/no answer, blocked checkpoints ignored (``on_exhausted="best"``)."""
    k = 0
    for h in CHECKPOINTS:
        if statuses.get(h) != "A":
            break
        k = h
    return k

# ENV_CHUNK_KEY (pact_rl.envs.commands): the env-rate commands the executor caches and emits one per
# env step as "action" (the proposer's 16 policy-rate commands stay under CHUNK_KEY)
CHUNK_KEYS = (
    ENV_CHUNK_KEY,
    "approved_k_chunk",
    "abort_chunk",
    ("pr", "decision_chunk"),
    ("pr", "proposals_chunk"),
    ("pr", "faults_chunk"),
    ("pr", "status_chunk"),
    ("pr", "proposal_latency_chunk"),
    ("pr", "review_latency_chunk"),
)
IMAGE_KEY = ("observation", "image")


@dataclass
class Attempt:
    """One proposal of a decision and its review (``None`` fields for unreviewed protocols)."""

    k: int
    statuses: dict[int, str | None]
    blocked: dict[int, int | None]
    reasons: dict[int, str]
    exception: str | None
    cancelled: tuple[int, ...]
    proposal_latency_s: float
    review_latency_s: float
    chunk: np.ndarray | None = None  # [16, d_a], with keep_previews
    previews: dict[str, np.ndarray] | None = None  # cam -> uint8 [4, 3, H, W] at 4/8/12/16


@dataclass
class Decision:
    """One decision: its proposals, the approved k, and whether it ended the episode."""

    id: int
    protocol: str
    step: int | None
    episode_seed: int | None
    k: int
    aborted: bool
    attempts: list[Attempt] = field(default_factory=list)
    fallback: str | None = None  # "best" | "hold" where an exhausted budget executed a fallback (on_exhausted)
    fallback_attempt: int | None = None  # "best": the index in attempts of the proposal executed

    @property
    def proposals(self) -> int:
        return len(self.attempts)

    @property
    def retries(self) -> int:
        return max(len(self.attempts) - 1, 0)

    @property
    def faults(self) -> int:
        return sum(a.exception is not None for a in self.attempts)

    @property
    def exception(self) -> str | None:
        """The fault of the last proposal (the one whose failure ended the episode, if it did)."""
        return self.attempts[-1].exception if self.attempts else None

    @property
    def statuses(self) -> dict[int, str | None]:
        return self.attempts[-1].statuses if self.attempts else {h: None for h in CHECKPOINTS}

    def to_json(self, *, attempts: bool = True) -> dict:
        """JSON-ready summary (checkpoint keys as strings; no arrays)."""
        out = dict(id=self.id, step=self.step, k=self.k, aborted=self.aborted, fallback=self.fallback,
                   fallback_attempt=self.fallback_attempt,
                   proposals=self.proposals, retries=self.retries, faults=self.faults,
                   exception=self.exception,
                   statuses={str(h): s for h, s in self.statuses.items()},
                   proposal_latency_s=sum(a.proposal_latency_s for a in self.attempts),
                   review_latency_s=sum(a.review_latency_s for a in self.attempts))
        if attempts:
            out["attempts"] = [
                {**{k: v for k, v in asdict(a).items() if k not in ("chunk", "previews")},
                 "statuses": {str(h): s for h, s in a.statuses.items()},
                 "blocked": {str(h): b for h, b in a.blocked.items()},
                 "reasons": {str(h): r for h, r in a.reasons.items()},
                 "cancelled": list(a.cancelled)}
                for a in self.attempts]
        return out


class DecisionLog:
    """The planner's decisions by id, oldest dropped beyond ``maxlen`` (collectors that run for
    ever keep memory bounded); :meth:`pop` hands records over to a consumer (``evaluate``)."""

    def __init__(self, maxlen: int = 4096):
        if not isinstance(maxlen, int) or maxlen < 1:
            raise ValueError(f"log_size: expected an int >= 1, got {maxlen!r}")
        self.maxlen = maxlen
        self._records: collections.OrderedDict[int, Decision] = collections.OrderedDict()
        self._ids = itertools.count(1)  # 0 = "no decision" (the primers' zeros)

    def new_id(self) -> int:
        return next(self._ids)

    def add(self, decision: Decision) -> None:
        self._records[decision.id] = decision
        while len(self._records) > self.maxlen:
            self._records.popitem(last=False)

    def get(self, decision_id: int) -> Decision | None:
        return self._records.get(int(decision_id))

    def pop(self, decision_id: int) -> Decision | None:
        return self._records.pop(int(decision_id), None)

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self):
        return iter(self._records.values())

    def clear(self) -> None:
        self._records.clear()

    def __getstate__(self):  # a planner shipped to a worker process starts with an empty log
        return {"maxlen": self.maxlen}

    def __setstate__(self, state):
        self.__init__(state["maxlen"])


def to_uint8(frames: torch.Tensor, key) -> np.ndarray:
    """uint8 numpy frames from uint8 or float-in-[0, 1] tensors (the world model decodes floats)."""
    if frames.dtype == torch.uint8:
        return frames.detach().cpu().numpy()
    if not frames.is_floating_point():
        raise ValueError(f"{key!r}: expected uint8 or float images in [0, 1], got {frames.dtype}")
    return (frames.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()


def _instructions(td: TensorDictBase) -> list[str]:
    value = td.get("language_instruction", None)
    if value is None:
        raise KeyError("language_instruction: missing from the observation; the reviewer needs it")
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, str):
        value = [value] * td.shape[0]
    value = list(value)
    if len(value) != td.shape[0] or not all(isinstance(v, str) for v in value):
        raise ValueError(f"language_instruction: expected {td.shape[0]} strings, got {value!r:.120}")
    return value


def proposer_stride(proposer, action_stride: int | None = None) -> int:
    """The env steps per policy step a planner executes ``proposer``'s chunks at: ``action_stride``
    when given (it must agree with the proposer's own), else the proposer's ``action_stride``
    (read from its checkpoint) or the stride of its ``history_spec`` (a wrapper that passes its
    policy's history on), else 1."""
    own = getattr(proposer, "action_stride", None)
    spec = getattr(proposer, "history_spec", None)
    if own is None and isinstance(spec, tuple) and len(spec) == 3:
        own = spec[2]
    stride = own if action_stride is None else action_stride
    stride = 1 if stride is None else stride
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"action_stride: expected an int >= 1 (env steps per policy step), got {stride!r}")
    if own is not None and own != stride:
        raise ValueError(f"action_stride: the proposer was trained at action_stride {own}, got {stride}")
    return int(stride)


def _int_or_none(td: TensorDictBase, key, b: int) -> int | None:
    v = td.get(key, None)
    return None if v is None else int(v[b].reshape(-1)[0])


class _PlannerBase(TensorDictModuleBase):
    protocol: str

    def __init__(self, proposer, *, action_dim: int, cameras=("top",), keep_previews: bool = False,
                 log_size: int = 4096, action_stride: int | None = None):
        super().__init__()
        if not isinstance(proposer, TensorDictModuleBase):
            raise TypeError(f"proposer: expected a TensorDictModuleBase writing {CHUNK_KEY}, got "
                            f"{type(proposer).__name__}")
        if CHUNK_KEY not in [tuple(k) if isinstance(k, tuple) else k for k in proposer.out_keys]:
            raise ValueError(f"proposer: its out_keys must contain {CHUNK_KEY}, got {proposer.out_keys}")
        if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim: expected a positive int, got {action_dim!r}")
        cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        self.proposer = proposer
        self.action_dim = action_dim
        self.cameras = cameras
        self.keep_previews = bool(keep_previews)
        self.log = DecisionLog(log_size)
        self.action_stride = proposer_stride(proposer, action_stride)
        self.in_keys = list(dict.fromkeys([*proposer.in_keys, "language_instruction",
                                           *((*IMAGE_KEY, c) for c in cameras),
                                           *([LAST_COMMAND_KEY] if self.action_stride > 1 else [])]))
        self.out_keys = list(CHUNK_KEYS)

    @property
    def env_steps(self) -> int:
        """Env steps of a full chunk: ``16 * action_stride``."""
        return HORIZON * self.action_stride

    # ------------------------------------------------------------------ proposing
    def _propose(self, td: TensorDictBase):
        """Proposer outputs per element: ``(chunk [16, d_a] tensor, td row) | Exception``, and
        each element's call latency. A failing batched call is retried element by element, so one
        element's fault does not take the others down."""
        t0 = time.perf_counter()
        try:
            out = self.proposer(td)
            lat = time.perf_counter() - t0
            chunks = self._check_chunk(out, td.shape[0])
            return [(chunks[b], out[b]) for b in range(td.shape[0])], [lat] * td.shape[0]
        except Exception as batch_error:  # noqa: BLE001 - isolate the faulty element(s)
            if td.shape[0] == 1:
                return [batch_error], [time.perf_counter() - t0]
        results, lats = [], []
        for b in range(td.shape[0]):
            t0 = time.perf_counter()
            try:
                out = self.proposer(td[b: b + 1])
                results.append((self._check_chunk(out, 1)[0], out[0]))
            except Exception as e:  # noqa: BLE001
                results.append(e)
            lats.append(time.perf_counter() - t0)
        return results, lats

    def _check_chunk(self, out: TensorDictBase, n: int) -> torch.Tensor:
        chunk = out.get(CHUNK_KEY, None)
        want = (n, HORIZON, self.action_dim)
        if chunk is None or tuple(chunk.shape) != want or not chunk.is_floating_point():
            got = None if chunk is None else f"{chunk.dtype} {tuple(chunk.shape)}"
            raise ValueError(f"{CHUNK_KEY}: the proposer must write a float chunk of shape {want}, got {got}")
        if not torch.isfinite(chunk).all():
            raise ValueError(f"{CHUNK_KEY}: the proposer wrote non-finite actions")
        return chunk.detach().to(torch.float32)

    def _previews(self, row: TensorDictBase) -> dict[str, np.ndarray]:
        out = {}
        for cam in self.cameras:
            key = forecast_key(cam)
            frames = row.get(key, None)
            if frames is None or frames.ndim != 4 or frames.shape[0] != HORIZON or frames.shape[1] != 3:
                got = None if frames is None else tuple(frames.shape)
                raise ValueError(f"{key!r}: the proposer must write previews [B, {HORIZON}, 3, H, W], "
                                 f"got {got} per element")
            out[cam] = to_uint8(frames, key)
        return out

    def _keep(self, attempt: Attempt, chunk, previews) -> None:
        if self.keep_previews:
            attempt.chunk = None if chunk is None else chunk.numpy().copy()
            if previews is not None:
                idx = np.asarray(CHECKPOINTS) - 1
                attempt.previews = {c: v[idx].copy() for c, v in previews.items()}

    # ------------------------------------------------------------------ writing
    def _write(self, td: TensorDictBase, chunks: torch.Tensor, decisions: list[Decision]) -> TensorDictBase:
        B, dev, n = td.shape[0], td.device, self.env_steps

        def per_step(values, dtype, width=1):
            t = torch.as_tensor(values, dtype=dtype).reshape(B, 1, width)
            return t.expand(B, n, width).clone().to(dev)

        td.set(CHUNK_KEY, chunks.to(dev))
        td.set(ENV_CHUNK_KEY, self.env_commands(td, chunks).to(dev))
        td.set("approved_k_chunk", per_step([d.k for d in decisions], torch.int64))
        td.set("abort_chunk", per_step([d.aborted for d in decisions], torch.bool))
        td.set(("pr", "decision_chunk"), per_step([d.id for d in decisions], torch.int64))
        td.set(("pr", "proposals_chunk"), per_step([d.proposals for d in decisions], torch.int64))
        td.set(("pr", "faults_chunk"), per_step([d.faults for d in decisions], torch.int64))
        td.set(("pr", "status_chunk"),
               per_step([[STATUS_CODES[d.statuses[h]] for h in CHECKPOINTS] for d in decisions],
                        torch.int64, width=len(CHECKPOINTS)))
        td.set(("pr", "proposal_latency_chunk"),
               per_step([sum(a.proposal_latency_s for a in d.attempts) for d in decisions], torch.float32))
        td.set(("pr", "review_latency_chunk"),
               per_step([sum(a.review_latency_s for a in d.attempts) for d in decisions], torch.float32))
        for d in decisions:
            self.log.add(d)
        return td

    def env_commands(self, td: TensorDictBase, chunks: torch.Tensor) -> torch.Tensor:
        """The env-rate commands ``[B, 16·S, d_a]`` of policy-rate ``chunks`` ``[B, 16, d_a]``,
        interpolated from each element's last executed command (``S = 1``: the chunks)."""
        if self.action_stride == 1:
            return chunks
        last = td.get(LAST_COMMAND_KEY, None)
        if last is None:
            raise KeyError(f"{LAST_COMMAND_KEY!r}: a proposer with action_stride {self.action_stride} needs the "
                           "last executed command in the observation (pact_rl.envs.commands.LastCommand; "
                           "make_worker_env adds it)")
        return expand_commands(chunks, last.to(chunks), self.action_stride)

    def _new_decision(self, td: TensorDictBase, b: int) -> Decision:
        return Decision(id=self.log.new_id(), protocol=self.protocol,
                        step=_int_or_none(td, ("sim", "step"), b),
                        episode_seed=_int_or_none(td, "episode_seed", b), k=0, aborted=False)

    def _check_batch(self, td: TensorDictBase) -> None:
        if td.batch_dims != 1:
            raise ValueError(f"{type(self).__name__}: expected a TensorDict with one batch dim [B], "
                             f"got batch_size {tuple(td.batch_size)} (wrap an unbatched env in "
                             "SerialEnv(1, ...))")

    def close(self) -> None:
        """Release the planner's own resources (not the proposer's or the reviewer's: their
        owner closes them)."""


class FixedHorizonPlanner(_PlannerBase):
    """One proposal per decision, executed for ``horizon`` steps without review (the baselines).

    The executor is ``MultiStepActorWrapper(planner, 16·S, replan_interval=horizon·S)``; ``k`` in
    the record is ``horizon`` (policy steps). A proposer failure aborts the episode (nothing to
    execute) and is recorded as the decision's exception.

    Contract: in the proposer's in_keys (and ``("observation", "last_command")`` for S > 1); out
    :data:`CHUNK_KEYS` ``[B, 16·S, ...]``.
    """

    def __init__(self, proposer, horizon: int, **kwargs):
        super().__init__(proposer, **kwargs)
        if horizon not in PROTOCOL_HORIZON.values():
            raise ValueError(f"horizon: expected one of {sorted(PROTOCOL_HORIZON.values())}, got {horizon!r}")
        self.horizon = horizon
        self.protocol = {v: k for k, v in PROTOCOL_HORIZON.items()}[horizon]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._check_batch(tensordict)
        B = tensordict.shape[0]
        results, lats = self._propose(tensordict)
        chunks = torch.zeros(B, HORIZON, self.action_dim)
        decisions = []
        none = {h: None for h in CHECKPOINTS}
        for b, (res, lat) in enumerate(zip(results, lats)):
            d = self._new_decision(tensordict, b)
            if isinstance(res, Exception):
                att = Attempt(k=0, statuses=dict(none), blocked=dict(none), reasons={},
                              exception=f"proposer: {type(res).__name__}: {res}", cancelled=(),
                              proposal_latency_s=lat, review_latency_s=0.0)
                d.aborted = True
            else:
                chunks[b] = res[0]
                att = Attempt(k=self.horizon, statuses=dict(none), blocked=dict(none), reasons={},
                              exception=None, cancelled=(), proposal_latency_s=lat, review_latency_s=0.0)
                d.k = self.horizon
                if self.keep_previews:  # for recordings; a proposer without previews has none
                    try:
                        previews = self._previews(res[1])
                    except ValueError:
                        previews = None
                    self._keep(att, res[0], previews)
            d.attempts.append(att)
            decisions.append(d)
        return self._write(tensordict, chunks, decisions)


class ProposalReviewPlanner(_PlannerBase):
    """Propose → review → k (> 0: execute the first k actions) or resample (≤ ``max_resamples``).

    Args:
        proposer: any proposer (chunk + previews for every camera in ``cameras``).
        reviewer: a :class:`~pact_rl.collectors.review.Reviewer`.
        action_dim: the chunk's action size.
        cameras: cameras reviewed (current frame from ``("observation", "image", cam)``, previews
            from ``("forecast", "image", cam)``), in this fixed order.
        inputs: the reviewer-input condition of ``review_proposal`` (``"previews"``, ...).
        max_resamples: joint resamples after an unapproved proposal (paper: 3).
        deadline_s: the deadline of each of the four requests of a proposal, from when it starts.
        privileged: ``None``, or the static simulator facts for privileged reviewers (``task``,
            ``variant``, ``action_mode``, optionally ``instructions``); the planner adds
            ``episode_seed``, ``sim_state``, ``step`` (from the observation, which then needs
            ``sim_state=True``) and ``actions`` (the proposal) per request.
        keep_previews: keep each proposal's chunk and checkpoint previews in the log.
        log_size: decisions kept in the log.
        action_stride: env steps per policy step (default: the proposer's ``action_stride``, 1 if
            it has none); k is counted in policy steps.
        on_exhausted: ``"abort"`` (default) | ``"best"`` | ``"hold"``: what the decision does after
            ``1 + max_resamples`` unapproved proposals (module docstring).
        hold_steps: policy steps a ``"hold"`` keeps the last executed command (4, 8, 12 or 16).

    Contract: in the proposer's in_keys, ``"language_instruction"``, ``("observation", "image",
    cam)`` uint8 ``[B, 3, H, W]`` (a history ``[B, N, 3, H, W]``: the last frame); writes
    ``ATTEMPT_KEY`` for the proposer; out :data:`CHUNK_KEYS` ``[B, 16·S, ...]``. Elements are
    reviewed one after the other; each review starts its four requests at once, each on its own
    thread (:func:`~pact_rl.collectors.review.review_proposal`), so requests of an earlier
    proposal that are still running (cancelled after a veto, or past their deadline) never delay
    a resample's.
    """

    protocol = "pr"

    def __init__(self, proposer, reviewer, *, action_dim: int, cameras=("top",),
                 inputs: str = "previews", max_resamples: int = 3, deadline_s: float = 30.0,
                 privileged: dict | None = None, keep_previews: bool = False, log_size: int = 4096,
                 action_stride: int | None = None, on_exhausted: str = "abort", hold_steps: int = 4):
        from pact_rl.collectors.review import INPUT_CONDITIONS, Reviewer

        super().__init__(proposer, action_dim=action_dim, cameras=cameras,
                         keep_previews=keep_previews, log_size=log_size, action_stride=action_stride)
        if not isinstance(reviewer, Reviewer):
            raise TypeError(f"reviewer: expected a pact_rl.collectors.review.Reviewer, got "
                            f"{type(reviewer).__name__}")
        if not self.cameras:
            raise ValueError("cameras: Proposal Review needs at least one camera, got ()")
        if inputs not in INPUT_CONDITIONS:
            raise ValueError(f"inputs: expected one of {list(INPUT_CONDITIONS)}, got {inputs!r}")
        if isinstance(max_resamples, bool) or not isinstance(max_resamples, int) or max_resamples < 0:
            raise ValueError(f"max_resamples: expected an int >= 0, got {max_resamples!r}")
        if isinstance(deadline_s, bool) or not isinstance(deadline_s, (int, float)) or not deadline_s > 0:
            raise ValueError(f"deadline_s: expected a positive number of seconds, got {deadline_s!r}")
        if privileged is not None:
            missing = [k for k in ("task", "variant", "action_mode") if k not in privileged]
            if not isinstance(privileged, dict) or missing:
                raise ValueError(f"privileged: expected a dict with task, variant, action_mode, got "
                                 f"{privileged!r}")
            self.in_keys = list(dict.fromkeys([*self.in_keys, "episode_seed", ("sim", "state"),
                                               ("sim", "step")]))
        if on_exhausted not in ON_EXHAUSTED:
            raise ValueError(f"on_exhausted: expected one of {list(ON_EXHAUSTED)}, got {on_exhausted!r}")
        if isinstance(hold_steps, bool) or hold_steps not in CHECKPOINTS:
            raise ValueError(f"hold_steps: expected one of {list(CHECKPOINTS)} (policy steps), got {hold_steps!r}")
        if on_exhausted != "abort":  # a hold repeats the last executed command
            self.in_keys = list(dict.fromkeys([*self.in_keys, LAST_COMMAND_KEY]))
        self.on_exhausted = on_exhausted
        self.hold_steps = int(hold_steps)
        self.reviewer = reviewer
        self.inputs = inputs
        self.max_resamples = max_resamples
        self.deadline_s = float(deadline_s)
        self.privileged = None if privileged is None else dict(privileged)

    def _current(self, td: TensorDictBase, b: int) -> dict[str, np.ndarray]:
        out = {}
        for cam in self.cameras:
            key = (*IMAGE_KEY, cam)
            img = td.get(key, None)
            if img is None:
                raise KeyError(f"{key!r}: the reviewed camera {cam!r} is not in the observation")
            img = img[b]
            if img.ndim == 4:  # a history [N, 3, H, W]: the current frame is the last
                img = img[-1]
            if img.ndim != 3 or img.shape[0] != 3:
                raise ValueError(f"{key!r}: expected [B, 3, H, W] (or [B, N, 3, H, W]), got "
                                 f"{tuple(td.get(key).shape)}")
            out[cam] = to_uint8(img, key)
        return out

    def _privileged(self, td: TensorDictBase, b: int, chunk: torch.Tensor) -> dict | None:
        if self.privileged is None:
            return None
        return {**self.privileged, "episode_seed": _int_or_none(td, "episode_seed", b),
                "sim_state": td.get(("sim", "state"))[b].detach().cpu().numpy().astype(np.float64),
                "step": _int_or_none(td, ("sim", "step"), b), "action_stride": self.action_stride,
                "actions": self.env_commands(td[b:b + 1], chunk[None])[0].numpy().astype(np.float64)}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from pact_rl.collectors.review import review_proposal

        self._check_batch(tensordict)
        B = tensordict.shape[0]
        instructions = _instructions(tensordict)
        chunks = torch.zeros(B, HORIZON, self.action_dim)
        decisions = [self._new_decision(tensordict, b) for b in range(B)]
        proposed: list[list] = [[] for _ in range(B)]  # each element's chunks, one per attempt (None: none)
        pending = list(range(B))
        for attempt in range(1 + self.max_resamples):
            # same context (the observation rows) and settings; only the attempt index changes
            sub = tensordict[torch.as_tensor(pending)]
            sub.set(ATTEMPT_KEY, torch.full((len(pending), 1), attempt, dtype=torch.int64,
                                            device=sub.device))
            results, lats = self._propose(sub)
            still = []
            for i, b in enumerate(pending):
                res, lat = results[i], lats[i]
                none = {h: None for h in CHECKPOINTS}
                if isinstance(res, Exception):
                    att = Attempt(k=0, statuses=dict(none), blocked=dict(none), reasons={},
                                  exception=f"proposer: {type(res).__name__}: {res}", cancelled=(),
                                  proposal_latency_s=lat, review_latency_s=0.0)
                    chunk = previews = None
                else:
                    chunk, row = res
                    previews = None
                    try:
                        previews = self._previews(row)
                        review = review_proposal(
                            self.reviewer, instruction=instructions[b],
                            current=self._current(tensordict, b), previews=previews,
                            inputs=self.inputs, privileged=self._privileged(tensordict, b, chunk),
                            deadline_s=self.deadline_s)
                        att = Attempt(k=review.k, statuses=dict(review.statuses),
                                      blocked=dict(review.blocked), reasons=dict(review.reasons),
                                      exception=review.exception, cancelled=tuple(review.cancelled),
                                      proposal_latency_s=lat, review_latency_s=review.latency_s)
                    except (ValueError, TypeError, KeyError) as e:  # malformed proposal/observation
                        att = Attempt(k=0, statuses=dict(none), blocked=dict(none), reasons={},
                                      exception=f"invalid: {type(e).__name__}: {e}", cancelled=(),
                                      proposal_latency_s=lat, review_latency_s=0.0)
                    chunks[b] = chunk  # the latest proposal (executed only if approved)
                proposed[b].append(chunk)
                self._keep(att, chunk, previews)
                decisions[b].attempts.append(att)
                if att.k > 0:
                    decisions[b].k = att.k
                else:
                    still.append(b)
            pending = still
            if not pending:
                break
        for b in pending:  # 1 + max_resamples unapproved proposals: the episode ends here, or a fallback
            d = decisions[b]
            if self.on_exhausted == "abort" or d.attempts[-1].exception is not None:
                d.aborted = True
                continue
            self._fallback(tensordict, b, d, proposed[b], chunks)
        return self._write(tensordict, chunks, decisions)

    def _fallback(self, td: TensorDictBase, b: int, d: Decision, proposed: list, chunks: torch.Tensor) -> None:
        """``on_exhausted`` "best" / "hold" for element ``b``: write the chunk it executes into
        ``chunks[b]`` and record the fallback and its k on ``d``."""
        if self.on_exhausted == "best":
            # faulted proposals withhold execution: only valid reviews compete
            ks = [best_prefix(a.statuses) if a.exception is None and c is not None else 0
                  for a, c in zip(d.attempts, proposed)]
            i = max(range(len(ks)), key=lambda j: (ks[j], -j))  # the longest; the earliest of equals
            if ks[i] > 0:
                chunks[b] = proposed[i]
                d.k, d.fallback, d.fallback_attempt = ks[i], "best", i
                return
        last = td.get(LAST_COMMAND_KEY, None)
        if last is None:
            raise KeyError(f"{LAST_COMMAND_KEY!r}: on_exhausted={self.on_exhausted!r} holds the last executed "
                           "command; add pact_rl.envs.commands.LastCommand to the env (make_worker_env does)")
        chunks[b] = last[b].detach().to(torch.float32).cpu().reshape(1, -1).expand(HORIZON, -1)
        d.k, d.fallback = self.hold_steps, "hold"

"""The reviewer interface of Proposal Review and the four-request review of one proposal.

Paper §III-D: each proposal is reviewed by four parallel requests h ∈ P = {4, 8, 12, 16}. Request h
sees the instruction, the current observations of every camera and the predicted previews at
checkpoints 4, 8, …, h of every camera; it answers a status (A/R/U), for R/U the earliest blocked
checkpoint, and a reason. :func:`review_proposal` sends the four requests with one deadline and
applies the rules:

* a positive k needs four valid answers by the deadline; k then comes from
  :func:`pact_rl.collectors.controller.select_prefix`;
* a valid veto at checkpoint 4 — any valid R/U whose effective blocked checkpoint is 4 (the
  4-review's R/U always is), which makes β = 4 and so k = 0 whatever the others say — ends the
  review at once with k = 0 and cancels the requests still outstanding. A cancellation is not a
  fault;
* a technical fault — a timeout (the reviewer's own, or the deadline), a transport error, an
  answer that does not parse or a status outside A/R/U — withholds execution (k = 0) and is
  reported in :attr:`ProposalReview.exception`. Faults are counted as the controller sees them: a
  request cancelled after a veto at 4 is never a fault, a fault that arrived before the veto is.

Image layout (owned here): every frame is uint8 ``[3, H, W]`` (C×H×W, as the TorchRL env writes
it); camera order is the dict order and stays fixed across requests.
"""

from __future__ import annotations

import abc
import concurrent.futures as cf
import time
from dataclasses import dataclass, field

import numpy as np

from pact_rl.collectors.controller import CHECKPOINTS, STATUSES, effective_blocked, select_prefix

__all__ = [
    "CHECKPOINTS",
    "FAULT_KINDS",
    "INPUT_CONDITIONS",
    "ProposalReview",
    "ReviewAnswer",
    "ReviewFault",
    "ReviewRequest",
    "Reviewer",
    "build_requests",
    "review_proposal",
]

FAULT_KINDS: tuple[str, ...] = ("timeout", "transport", "invalid")
INPUT_CONDITIONS: tuple[str, ...] = ("previews", "current_only", "copied_current")
N_FRAMES = CHECKPOINTS[-1]  # a proposal predicts 16 frames; frame index h - 1 is checkpoint h


class ReviewFault(Exception):
    """A technical exception of one review request; execution is withheld.

    ``kind`` is ``"timeout"`` (no answer in time), ``"transport"`` (HTTP status >= 400, connection
    refused/reset, any other network error) or ``"invalid"`` (an answer that does not parse or does
    not match the answer schema, or a reviewer that failed in an unexpected way).
    """

    def __init__(self, kind: str, message: str):
        if kind not in FAULT_KINDS:
            raise ValueError(f"ReviewFault kind: expected one of {list(FAULT_KINDS)}, got {kind!r}")
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message


@dataclass(frozen=True)
class ReviewRequest:
    """One review request.

    Attributes:
        instruction: the task instruction.
        current: camera -> uint8 ``[3, H, W]``, the current observation (fixed camera order).
        previews: camera -> uint8 ``[n, 3, H, W]``, the predicted frames at checkpoints 4, 8, …, h
            (``n = h // 4``; ``n = 0`` under the ``current_only`` input condition).
        horizon: h ∈ ``CHECKPOINTS``, the prefix under review.
        privileged: simulator facts for privileged reviewers only (``None`` otherwise): ``task``,
            ``variant``, ``action_mode``, ``episode_seed`` (int), ``sim_state`` (float64 ``[n]``),
            ``step`` (int), ``actions`` (float ``[16, d_a]``, the proposed chunk); optionally
            ``instructions`` (the env's instruction set, default ``"train"``).
    """

    instruction: str
    current: dict[str, np.ndarray]
    previews: dict[str, np.ndarray]
    horizon: int
    privileged: dict | None = None


@dataclass(frozen=True)
class ReviewAnswer:
    """A reviewer's answer: ``status`` "A" | "R" | "U"; ``blocked`` the earliest blocked
    checkpoint for R/U (``None`` = unclear, counts as 4; ``None`` for A); a free-text ``reason``."""

    status: str
    blocked: int | None
    reason: str


class Reviewer(abc.ABC):
    """Answers one :class:`ReviewRequest`. Implementations must be safe to call from several
    threads at once (the four requests of a proposal run in parallel)."""

    @abc.abstractmethod
    def review(self, request: ReviewRequest) -> ReviewAnswer:
        """Answer ``request``; raise :class:`ReviewFault` on a technical fault."""

    def close(self) -> None:
        """Release resources (connections, simulators). The default does nothing."""


@dataclass
class ProposalReview:
    """One proposal's four reviews, as the controller sees them.

    Attributes:
        k: approved prefix length (0 when withheld or vetoed).
        statuses: h -> "A"/"R"/"U", ``None`` if that request was cancelled or faulted.
        blocked: h -> the effective blocked checkpoint for R/U (4 when the reviewer gave none or
            one outside ``P ∩ [4, h]``), ``None`` for A, cancelled or faulted requests.
        reasons: h -> the reviewer's reason; for a faulted request ``"<kind>: <message>"``; for a
            cancelled one ``"cancelled"``.
        exception: ``None``, or ``"<kind>: <message>"`` of the first technical fault the controller
            saw (execution withheld). This is the single field to count exceptions from.
        cancelled: checkpoints cancelled after a valid veto at 4 (never faults).
        latency_s: wall time from sending the requests to the decision.
    """

    k: int
    statuses: dict[int, str | None]
    blocked: dict[int, int | None]
    reasons: dict[int, str]
    exception: str | None
    cancelled: tuple[int, ...]
    latency_s: float
    faults: dict[int, str] = field(default_factory=dict)  # h -> kind, for every faulted request

    @property
    def approved(self) -> bool:
        return self.k > 0


def _check_frames(name: str, arr, ndim: int, hw=None) -> tuple[int, int]:
    if not isinstance(arr, np.ndarray):
        raise TypeError(f"{name}: expected a numpy uint8 array, got {type(arr).__name__}")
    if arr.dtype != np.uint8 or arr.ndim != ndim or arr.shape[-3] != 3:
        want = "[3, H, W]" if ndim == 3 else f"[{N_FRAMES}, 3, H, W]"
        raise ValueError(f"{name}: expected uint8 {want} (C×H×W), got {arr.dtype} {list(arr.shape)}")
    if hw is not None and tuple(arr.shape[-2:]) != hw:
        raise ValueError(f"{name}: expected frames of size {list(hw)} like the current frame, "
                         f"got {list(arr.shape[-2:])}")
    return tuple(arr.shape[-2:])


def build_requests(*, instruction: str, current: dict[str, np.ndarray], previews: dict[str, np.ndarray],
                   inputs: str = "previews", privileged: dict | None = None) -> dict[int, ReviewRequest]:
    """The four requests of one proposal, ``{h: ReviewRequest}``; see :func:`review_proposal`."""
    if not isinstance(instruction, str):
        raise TypeError(f"instruction: expected str, got {type(instruction).__name__}")
    if inputs not in INPUT_CONDITIONS:
        raise ValueError(f"inputs: expected one of {list(INPUT_CONDITIONS)}, got {inputs!r}")
    if not isinstance(current, dict) or not current:
        raise ValueError(f"current: expected a non-empty dict camera -> uint8 [3, H, W], got {current!r:.80}")
    if not isinstance(previews, dict) or list(previews) != list(current):
        got = list(previews) if isinstance(previews, dict) else type(previews).__name__
        raise ValueError(f"previews: expected the cameras of current in the same order {list(current)}, got {got}")
    for cam in current:
        hw = _check_frames(f"current[{cam!r}]", current[cam], 3)
        _check_frames(f"previews[{cam!r}]", previews[cam], 4, hw)
        if previews[cam].shape[0] != N_FRAMES:
            raise ValueError(f"previews[{cam!r}]: expected all {N_FRAMES} predicted frames [{N_FRAMES}, 3, H, W], "
                             f"got {list(previews[cam].shape)}")
    if privileged is not None and not isinstance(privileged, dict):
        raise TypeError(f"privileged: expected a dict or None, got {type(privileged).__name__}")
    out = {}
    for h in CHECKPOINTS:
        idx = np.arange(CHECKPOINTS[0], h + 1, CHECKPOINTS[0]) - 1  # checkpoint c is frame c - 1
        if inputs == "previews":
            pv = {c: previews[c][idx] for c in current}
        elif inputs == "current_only":
            pv = {c: current[c][None][:0] for c in current}  # [0, 3, H, W]: no previews
        else:  # copied_current: the current frame in place of every preview
            pv = {c: np.repeat(current[c][None], len(idx), axis=0) for c in current}
        out[h] = ReviewRequest(instruction=instruction, current=dict(current), previews=pv, horizon=h,
                               privileged=privileged)
    return out


def _validate_answer(answer) -> ReviewAnswer:
    if not isinstance(answer, ReviewAnswer):
        raise ReviewFault("invalid", f"reviewer returned {type(answer).__name__}, expected ReviewAnswer")
    if not isinstance(answer.status, str) or answer.status not in STATUSES:
        raise ReviewFault("invalid", f"status {answer.status!r} is not one of {list(STATUSES)}")
    return answer


def _call(reviewer: Reviewer, request: ReviewRequest) -> ReviewAnswer:
    """Run one review; every failure becomes a ReviewFault (OSError → transport, else invalid)."""
    try:
        answer = reviewer.review(request)
    except ReviewFault:
        raise
    except OSError as e:  # network-level failures a reviewer did not wrap
        raise ReviewFault("transport", f"{type(e).__name__}: {e}") from e
    except Exception as e:  # a reviewer bug or an unexpected answer: never crash the episode
        raise ReviewFault("invalid", f"reviewer raised {type(e).__name__}: {e}") from e
    return _validate_answer(answer)


def review_proposal(reviewer: Reviewer, *, instruction: str, current: dict[str, np.ndarray],
                    previews: dict[str, np.ndarray], inputs: str = "previews",
                    privileged: dict | None = None, deadline_s: float = 30.0,
                    executor: cf.Executor | None = None) -> ProposalReview:
    """Review one proposal with four parallel requests and one deadline; returns k and the record.

    Args:
        reviewer: any :class:`Reviewer` (thread-safe).
        instruction: the task instruction.
        current: camera -> uint8 ``[3, H, W]``, the current observation.
        previews: camera -> uint8 ``[16, 3, H, W]``, all 16 predicted frames (frame h − 1 is
            checkpoint h), same cameras and order as ``current``.
        inputs: ``"previews"`` (request h gets the frames at 4..h), ``"current_only"`` (no
            previews: ``[0, 3, H, W]``) or ``"copied_current"`` (the current frame in place of
            every preview) — the reviewer-input conditions of the paper's diagnostics.
        privileged: simulator facts for privileged reviewers (see :class:`ReviewRequest`).
        deadline_s: one deadline for all four requests, from when they are sent.
        executor: a thread pool to run the requests on (reused across proposals; needs ≥ 4
            workers for full parallelism). ``None`` creates one for this call.

    Returns:
        :class:`ProposalReview`. Faults never raise: a non-:class:`ReviewFault` exception of the
        reviewer counts as ``"transport"`` when it is an ``OSError`` and ``"invalid"`` otherwise.

    Raises:
        ValueError / TypeError: malformed inputs (before any request is sent).
    """
    if isinstance(deadline_s, bool) or not isinstance(deadline_s, (int, float)) or not deadline_s > 0:
        raise ValueError(f"deadline_s: expected a positive number of seconds, got {deadline_s!r}")
    if not isinstance(reviewer, Reviewer):
        raise TypeError(f"reviewer: expected a pact_rl.collectors.review.Reviewer, got {type(reviewer).__name__}")
    requests = build_requests(instruction=instruction, current=current, previews=previews, inputs=inputs,
                              privileged=privileged)
    own = executor is None
    pool = cf.ThreadPoolExecutor(max_workers=len(CHECKPOINTS), thread_name_prefix="review") if own else executor
    t0 = time.monotonic()
    deadline = t0 + float(deadline_s)
    futures = {pool.submit(_call, reviewer, requests[h]): h for h in CHECKPOINTS}
    statuses: dict[int, str | None] = {h: None for h in CHECKPOINTS}
    blocked: dict[int, int | None] = {h: None for h in CHECKPOINTS}
    reasons: dict[int, str] = {}
    faults: dict[int, str] = {}
    first_fault: str | None = None
    vetoed = False
    pending = set(futures)

    def harvest(done) -> bool:  # record finished requests; True when a valid veto at 4 arrived
        nonlocal first_fault
        veto = False
        for fut in sorted(done, key=lambda f: futures[f]):
            h = futures[fut]
            try:
                ans = fut.result()
            except ReviewFault as e:
                faults[h] = e.kind
                reasons[h] = str(e)
                first_fault = first_fault or str(e)
                continue
            statuses[h] = ans.status
            reasons[h] = str(ans.reason)
            if ans.status != "A":
                blocked[h] = int(effective_blocked(ans.status, ans.blocked, h))
                veto = veto or blocked[h] == CHECKPOINTS[0]
        return veto

    try:
        while pending and not vetoed:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            done, pending = cf.wait(pending, timeout=remaining, return_when=cf.FIRST_COMPLETED)
            vetoed = harvest(done) or vetoed
        if pending and not vetoed:  # answers that landed right at the deadline still count
            done, pending = cf.wait(pending, timeout=0)
            vetoed = harvest(done) or vetoed
        cancelled: list[int] = []
        for fut in pending:
            h = futures[fut]
            if vetoed:  # the outcome is k = 0 whatever these say: not a fault
                fut.cancel()
                cancelled.append(h)
                reasons[h] = "cancelled"
            else:  # the deadline passed first
                fut.cancel()
                msg = f"timeout: no answer for h={h} within the {deadline_s:g} s deadline"
                faults[h] = "timeout"
                reasons[h] = msg
                first_fault = first_fault or msg
    finally:
        if own:
            pool.shutdown(wait=False, cancel_futures=True)
    latency = time.monotonic() - t0
    if vetoed or first_fault is not None:
        k = 0
    else:
        k = select_prefix(statuses, blocked)
    return ProposalReview(k=k, statuses=statuses, blocked=blocked, reasons=reasons, exception=first_fault,
                          cancelled=tuple(sorted(cancelled)), latency_s=latency, faults=faults)

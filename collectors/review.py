"""The four-request review of one proposal (the reviewer contract it uses — :class:`Reviewer`,
:class:`ReviewRequest`, :class:`ReviewAnswer`, :class:`CancelToken` — lives in
:mod:`pact_rl.modules.review_contract` and is re-exported here).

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

*Requests do not queue.* Each request runs on its own (daemon) thread, started when the proposal
is reviewed, whatever earlier requests are still running; its deadline counts from when that
thread starts it. A request whose answer is no longer needed (cancelled after a veto at 4, or past
its deadline) gets its :class:`CancelToken` cancelled: a reviewer that can abort its work does so
(:class:`~pact_rl.modules.reviewers.VLMReviewer` closes its HTTP connection). A reviewer that
cannot be interrupted keeps its thread until it returns, but nothing waits for it: the next
proposal's requests start at once all the same.

*Preflight.* :func:`preflight_reviewer` sends one request (h = 4, blank frames) through the same
path before an evaluation's first episode, so that a reviewer that cannot answer (a server that
refuses connections, a wrong model name, an answer that does not parse) stops the run at once with
:class:`PreflightError` instead of faulting every review of every episode.

Image layout (owned here): every frame is uint8 ``[3, H, W]`` (C×H×W, as the TorchRL env writes
it); camera order is the dict order and stays fixed across requests.
"""

from __future__ import annotations

import concurrent.futures as cf
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from pact_rl.collectors.controller import effective_blocked, select_prefix
from pact_rl.modules.review_contract import (CHECKPOINTS, FAULT_KINDS, STATUSES, CancelToken, ReviewAnswer,
                                             ReviewFault, Reviewer, ReviewRequest)

__all__ = [
    "CHECKPOINTS",
    "CancelToken",
    "FAULT_KINDS",
    "INPUT_CONDITIONS",
    "PreflightError",
    "ProposalReview",
    "ReviewAnswer",
    "ReviewFault",
    "ReviewRequest",
    "Reviewer",
    "build_requests",
    "preflight_reviewer",
    "review_proposal",
]

INPUT_CONDITIONS: tuple[str, ...] = ("previews", "current_only", "copied_current")
N_FRAMES = CHECKPOINTS[-1]  # a proposal predicts 16 frames; frame index h - 1 is checkpoint h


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
        latency_s: wall time from starting the requests to the decision.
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


def _call(reviewer: Reviewer, request: ReviewRequest, token: CancelToken) -> ReviewAnswer:
    """Run one review; every failure becomes a ReviewFault (OSError → transport, else invalid)."""
    try:
        answer = reviewer.review_cancellable(request, token)
    except ReviewFault:
        raise
    except OSError as e:  # network-level failures a reviewer did not wrap
        raise ReviewFault("transport", f"{type(e).__name__}: {e}") from e
    except Exception as e:  # a reviewer bug or an unexpected answer: never crash the episode
        raise ReviewFault("invalid", f"reviewer raised {type(e).__name__}: {e}") from e
    return _validate_answer(answer)


class _Request:
    """One request running on its own daemon thread; ``future`` carries its answer or fault."""

    def __init__(self, reviewer: Reviewer, request: ReviewRequest, deadline_s: float, submitted: float):
        self.deadline_s = deadline_s
        self.submitted = submitted
        self.started: float | None = None  # set by the thread when the request starts
        self.token = CancelToken()
        self.future: cf.Future = cf.Future()
        self.future.set_running_or_notify_cancel()
        self._thread = threading.Thread(target=self._run, args=(reviewer, request), daemon=True,
                                        name=f"pr-review-h{request.horizon}")
        self._thread.start()

    def _run(self, reviewer: Reviewer, request: ReviewRequest) -> None:
        self.started = time.monotonic()
        self.token.deadline = self.started + self.deadline_s
        try:
            self.future.set_result(_call(reviewer, request, self.token))
        except BaseException as e:  # noqa: BLE001 - handed to the waiting thread
            self.future.set_exception(e)

    @property
    def expires(self) -> float:
        """When this request's deadline passes: ``deadline_s`` after it started (after it was
        submitted while its thread has not started yet)."""
        return (self.submitted if self.started is None else self.started) + self.deadline_s


def review_proposal(reviewer: Reviewer, *, instruction: str, current: dict[str, np.ndarray],
                    previews: dict[str, np.ndarray], inputs: str = "previews",
                    privileged: dict | None = None, deadline_s: float = 30.0) -> ProposalReview:
    """Review one proposal with four parallel requests under one deadline; returns k and the record.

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
        deadline_s: the deadline of each of the four requests, counted from when it starts. The
            four start at once, each on its own thread, whatever earlier requests still run.

    Returns:
        :class:`ProposalReview`. Faults never raise: a non-:class:`ReviewFault` exception of the
        reviewer counts as ``"transport"`` when it is an ``OSError`` and ``"invalid"`` otherwise.
        A request past its deadline is one ``"timeout"`` fault, and its token is cancelled; so
        are the requests still running after a valid veto at 4 (those are not faults).

    Raises:
        ValueError / TypeError: malformed inputs (before any request is sent).
    """
    if isinstance(deadline_s, bool) or not isinstance(deadline_s, (int, float)) or not deadline_s > 0:
        raise ValueError(f"deadline_s: expected a positive number of seconds, got {deadline_s!r}")
    if not isinstance(reviewer, Reviewer):
        raise TypeError(f"reviewer: expected a pact_rl.collectors.review.Reviewer, got {type(reviewer).__name__}")
    requests = build_requests(instruction=instruction, current=current, previews=previews, inputs=inputs,
                              privileged=privileged)
    deadline_s = float(deadline_s)
    t0 = time.monotonic()
    calls = {h: _Request(reviewer, requests[h], deadline_s, t0) for h in CHECKPOINTS}
    futures = {calls[h].future: h for h in CHECKPOINTS}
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

    while pending and not vetoed:
        now = time.monotonic()
        for fut in sorted(pending, key=lambda f: futures[f]):  # answers right at the deadline still count
            h = futures[fut]
            if not fut.done() and calls[h].expires <= now:
                pending.discard(fut)
                calls[h].token.cancel("deadline")
                msg = f"timeout: no answer for h={h} within the {deadline_s:g} s deadline"
                faults[h] = "timeout"
                reasons[h] = msg
                first_fault = first_fault or msg
        if not pending:
            break
        wait = max(0.0, min(calls[futures[f]].expires for f in pending) - now)
        done, pending = cf.wait(pending, timeout=wait, return_when=cf.FIRST_COMPLETED)
        vetoed = harvest(done) or vetoed
    cancelled = sorted(futures[f] for f in pending)  # only left after a valid veto at 4
    for h in cancelled:  # the outcome is k = 0 whatever these say: not a fault
        calls[h].token.cancel("veto at checkpoint 4")
        reasons[h] = "cancelled"
    latency = time.monotonic() - t0
    if vetoed or first_fault is not None:
        k = 0
    else:
        k = select_prefix(statuses, blocked)
    return ProposalReview(k=k, statuses=statuses, blocked=blocked, reasons=reasons, exception=first_fault,
                          cancelled=tuple(cancelled), latency_s=latency, faults=faults)


class PreflightError(ValueError):
    """The reviewer failed the one request :func:`preflight_reviewer` sent before the first episode
    (a ``ValueError``: the run cannot work as configured; the message names the reviewer, its URL
    where it has one, and the reason)."""


def preflight_reviewer(reviewer: Reviewer, *, cameras, image_size: int, instruction: str = "preflight",
                       inputs: str = "previews", deadline_s: float = 30.0) -> ReviewAnswer:
    """Send ``reviewer`` one review request — the h = 4 request of a proposal whose current frame and
    previews are blank (black) ``image_size`` px frames of ``cameras`` — on its own thread, through
    the path real reviews take (the same fault rules), and wait at most ``deadline_s``.

    Returns the answer (any valid status: a blank scene may well be rejected). Raises
    :class:`PreflightError` on a fault (timeout, transport error, invalid answer): one line naming
    the reviewer, its URL where its ``config()`` has one, and the reason. Reviewers that need the
    simulator facts (privileged ones) cannot be asked about a blank frame; do not call it for them.
    """
    if isinstance(deadline_s, bool) or not isinstance(deadline_s, (int, float)) or not deadline_s > 0:
        raise ValueError(f"deadline_s: expected a positive number of seconds, got {deadline_s!r}")
    if not isinstance(reviewer, Reviewer):
        raise TypeError(f"reviewer: expected a pact_rl.collectors.review.Reviewer, got {type(reviewer).__name__}")
    blank = np.zeros((3, int(image_size), int(image_size)), np.uint8)
    cams = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    request = build_requests(instruction=instruction, current={c: blank for c in cams},
                             previews={c: np.zeros((N_FRAMES, *blank.shape), np.uint8) for c in cams},
                             inputs=inputs)[CHECKPOINTS[0]]
    call = _Request(reviewer, request, float(deadline_s), time.monotonic())
    try:
        return call.future.result(timeout=float(deadline_s))
    except cf.TimeoutError:
        call.token.cancel("preflight deadline")
        reason = f"timeout: no answer within {deadline_s:g} s"
    except ReviewFault as e:
        reason = str(e)
    config = reviewer.config() if callable(getattr(reviewer, "config", None)) else {}
    url = config.get("url") if isinstance(config, dict) else None
    where = f" at {url}" if url and url not in reason else ""  # named once
    raise PreflightError(f"reviewer {type(reviewer).__name__}{where} failed the preflight request sent before "
                         f"the first episode: {reason} (preflight=False / --no-preflight skips this check)")

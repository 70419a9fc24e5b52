"""The reviewer contract of Proposal Review: what a reviewer is asked, what it answers, how it is
cancelled.

The checkpoints P = {4, 8, 12, 16} and statuses A/R/U, :class:`ReviewRequest` /
:class:`ReviewAnswer`, :class:`ReviewFault`, :class:`CancelToken` and the :class:`Reviewer` base
class. Reviewers (``pact_rl.modules.reviewers``, ``pact_rl.modules.learned_reviewer``) implement
it; ``pact_rl.collectors.review`` (the four-request review of a proposal) and
``pact_rl.collectors.controller`` (the prefix rule) use it and re-export these names. It lives
under ``modules`` so that imports run one way: collectors -> modules, never back.

Image layout: every frame is uint8 ``[3, H, W]`` (C×H×W, as the TorchRL env writes it); camera
order is the dict order and stays fixed across requests.
"""

from __future__ import annotations

import abc
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["CHECKPOINTS", "CancelToken", "FAULT_KINDS", "ReviewAnswer", "ReviewFault", "ReviewRequest", "Reviewer",
           "STATUSES"]

CHECKPOINTS: tuple[int, ...] = (4, 8, 12, 16)
STATUSES: tuple[str, ...] = ("A", "R", "U")
FAULT_KINDS: tuple[str, ...] = ("timeout", "transport", "invalid")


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


class CancelToken:
    """The cancellation signal and deadline of one review request (thread-safe).

    :func:`review_proposal` hands one to :meth:`Reviewer.review_cancellable` per request, sets
    :attr:`deadline` when the request starts and cancels the token when the answer is no longer
    needed (a valid veto at 4 ended the review, or the deadline passed). A reviewer reads
    :meth:`remaining` to bound its own waits and registers :meth:`on_cancel` callbacks that abort
    its work (close a connection).
    """

    def __init__(self, deadline: float | None = None):
        self.deadline = deadline  # time.monotonic() seconds, or None (no deadline)
        self.reason: str | None = None
        self._event = threading.Event()
        self._lock = threading.Lock()
        self._callbacks: list[Callable[[], None]] = []

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()

    def remaining(self) -> float | None:
        """Seconds left to the deadline (negative when past it), or ``None`` without one."""
        return None if self.deadline is None else self.deadline - time.monotonic()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until cancelled (True) or ``timeout`` seconds passed (False)."""
        return self._event.wait(timeout)

    def cancel(self, reason: str = "cancelled") -> None:
        """Cancel (once; later calls do nothing) and run the registered callbacks."""
        with self._lock:
            if self._event.is_set():
                return
            self.reason = reason
            self._event.set()
            callbacks, self._callbacks = self._callbacks, []
        for fn in callbacks:
            try:
                fn()
            except Exception:  # noqa: BLE001 - an abort that fails must not break the review
                pass

    def on_cancel(self, fn: Callable[[], None]) -> Callable[[], None]:
        """Run ``fn()`` on cancellation (at once if already cancelled); returns a function that
        unregisters it (call it when the work ``fn`` would abort is over)."""
        with self._lock:
            if not self._event.is_set():
                self._callbacks.append(fn)
                return lambda: self._discard(fn)
        fn()
        return lambda: None

    def _discard(self, fn) -> None:
        with self._lock:
            if fn in self._callbacks:
                self._callbacks.remove(fn)


class Reviewer(abc.ABC):
    """Answers one :class:`ReviewRequest`. Implementations must be safe to call from several
    threads at once (the four requests of a proposal run in parallel).

    Attributes:
        privileged: True for a reviewer that reads simulator state (``ReviewRequest.privileged``)
            that no deployed reviewer has — an upper bound, labelled as such in evaluation output.
    """

    privileged: bool = False

    @abc.abstractmethod
    def review(self, request: ReviewRequest) -> ReviewAnswer:
        """Answer ``request``; raise :class:`ReviewFault` on a technical fault."""

    def review_cancellable(self, request: ReviewRequest, token: CancelToken) -> ReviewAnswer:
        """What :func:`review_proposal` calls: :meth:`review`, within ``token``'s deadline and
        aborted when ``token`` is cancelled. The default ignores the token (the request then runs
        to its end on its own thread); reviewers that wait on I/O should override it."""
        return self.review(request)

    def config(self) -> dict:
        """JSON-ready configuration, without secrets (evaluation output records it)."""
        return {}

    def describe(self) -> dict:
        """``{"class", "config", "privileged"}``: what evaluation output says about the reviewer."""
        return {"class": type(self).__name__, "config": self.config(), "privileged": bool(self.privileged)}

    def close(self) -> None:
        """Release resources (connections, simulators). The default does nothing."""

"""Proposal Review's request path under load: requests never queue behind earlier ones, each
deadline counts from when its request starts, and answers no longer needed are aborted.

The planner is driven directly on a hand-built observation (no env): ``HoldProposer`` marks each
proposal's previews with its number, so the reviewers below know which proposal they review.
"""

import threading
import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from pact_rl.collectors.planner import ProposalReviewPlanner
from pact_rl.collectors.review import (CancelToken, ReviewAnswer, ReviewFault, Reviewer, build_requests,
                                       review_proposal)
from pact_rl.modules import reviewers
from pact_rl.modules.reviewers import VLMReviewer
from tests.collectors.exec_helpers import HoldProposer
from tests.collectors.openai_server import OpenAIServer, Reply, answer, request_horizon

H = (4, 8, 12, 16)


def observation() -> TensorDict:
    td = TensorDict({("observation", "state"): torch.zeros(1, 14),
                     ("observation", "image", "top"): torch.zeros(1, 3, 8, 8, dtype=torch.uint8)},
                    batch_size=[1])
    td.set_non_tensor("language_instruction", "transfer the cube")
    return td


def decide(planner: ProposalReviewPlanner):
    out = planner(observation())
    return planner.log.get(int(out["pr", "decision_chunk"][0, 0]))


def proposal_number(request) -> int:
    return int(request.previews[next(iter(request.previews))][0, 0, 0, 0])


def review_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("pr-review")]


def wait_until(predicate, timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


class SlowVeto(Reviewer):
    """Answers after 0.3 s (h = 4) to 0.8 s (h = 16); the 4-review of proposals 1-3 vetoes at 4,
    everything else approves. Records the time left to each request's deadline when it starts."""

    DELAYS = {4: 0.3, 8: 0.5, 12: 0.65, 16: 0.8}

    def __init__(self):
        self.started_with: list[tuple[int, int, float]] = []  # (proposal, h, seconds left)
        self.lock = threading.Lock()

    def review_cancellable(self, request, token):
        with self.lock:
            self.started_with.append((proposal_number(request), request.horizon, token.remaining()))
        return self.review(request)

    def review(self, request):
        time.sleep(self.DELAYS[request.horizon])
        if request.horizon == 4 and proposal_number(request) <= 3:
            return ReviewAnswer("R", 4, "misaligned")
        return ReviewAnswer("A", None, "fine")


def test_resamples_after_a_veto_at_4_do_not_queue_behind_cancelled_requests():
    # With one shared 4-worker pool, the 8/12/16 requests of each vetoed proposal kept their
    # workers; the 4th proposal's requests queued behind them and its h = 16 missed the 1 s
    # deadline (0.9 s + 1.0 s < 2.25 s). Each request on its own thread never waits.
    reviewer = SlowVeto()
    planner = ProposalReviewPlanner(HoldProposer(), reviewer, action_dim=14, cameras=("top",), deadline_s=1.0)
    d = decide(planner)
    assert [a.exception for a in d.attempts] == [None] * 4
    assert sum(len(a.statuses) - sum(s is not None for s in a.statuses.values()) - len(a.cancelled)
               for a in d.attempts) == 0  # every request answered or cancelled: no timeouts
    assert [a.k for a in d.attempts] == [0, 0, 0, 16] and d.k == 16 and not d.aborted
    assert [a.cancelled for a in d.attempts] == [(8, 12, 16)] * 3 + [()]
    # the 4th proposal's four requests each started with (almost) the whole second ahead of them
    last = [left for n, h, left in reviewer.started_with if n == 4]
    assert len(last) == 4 and min(last) > 0.9, reviewer.started_with


class Hang(Reviewer):
    """Never answers: blocks on an event the test sets at the end (it ignores cancellation)."""

    def __init__(self):
        self.release = threading.Event()
        self.calls = 0
        self.lock = threading.Lock()

    def review(self, request):
        with self.lock:
            self.calls += 1
        self.release.wait()
        return ReviewAnswer("A", None, "too late")


class HangUntilCancelled(Reviewer):
    """Never answers, but stops when its request's token is cancelled (frees its thread)."""

    def __init__(self):
        self.reasons: list[str] = []
        self.lock = threading.Lock()

    def review(self, request):
        raise AssertionError("review_proposal must call review_cancellable")

    def review_cancellable(self, request, token):
        token.wait()
        with self.lock:
            self.reasons.append(token.reason)
        raise ReviewFault("transport", f"aborted: {token.reason}")


def test_a_reviewer_that_hangs_forever_gives_one_timeout_per_request_and_no_backlog():
    reviewer = Hang()
    cur = {"top": np.zeros((3, 8, 8), np.uint8)}
    prev = {"top": np.zeros((16, 3, 8, 8), np.uint8)}
    try:
        for _ in range(3):  # the hung threads of earlier proposals never delay the next one
            pr = review_proposal(reviewer, instruction="x", current=cur, previews=prev, deadline_s=0.3)
            assert pr.faults == {h: "timeout" for h in H} and pr.k == 0 and pr.cancelled == ()
            assert pr.exception == "timeout: no answer for h=4 within the 0.3 s deadline"
            assert all(pr.reasons[h] == f"timeout: no answer for h={h} within the 0.3 s deadline" for h in H)
            assert 0.3 <= pr.latency_s < 0.6, pr.latency_s
        assert reviewer.calls == 12
    finally:
        reviewer.release.set()


def test_a_cancellable_hang_frees_its_threads_after_the_deadline():
    reviewer = HangUntilCancelled()
    before = len(review_threads())
    planner = ProposalReviewPlanner(HoldProposer(), reviewer, action_dim=14, cameras=("top",), deadline_s=0.25)
    d = decide(planner)
    assert d.aborted and d.k == 0 and len(d.attempts) == 4  # 1 + 3 resamples, all timed out
    for a in d.attempts:
        assert a.exception.startswith("timeout: no answer for h=4")
        assert {h: r.split(":")[0] for h, r in a.reasons.items()} == {h: "timeout" for h in H}
    assert wait_until(lambda: len(review_threads()) <= before)
    # a woken request records its reason on its own thread: wait for all 16 rather than race them
    assert wait_until(lambda: len(reviewer.reasons) == 16, timeout_s=10.0), reviewer.reasons
    assert sorted(set(reviewer.reasons)) == ["deadline"]


def test_requests_cancelled_after_a_veto_get_their_tokens_cancelled():
    reviewer = HangUntilCancelled()

    class VetoAt4(Reviewer):
        def review(self, request):
            raise AssertionError("unused")

        def review_cancellable(self, request, token):
            if request.horizon == 4:
                return ReviewAnswer("R", 4, "misaligned")
            return reviewer.review_cancellable(request, token)

    cur = {"top": np.zeros((3, 8, 8), np.uint8)}
    prev = {"top": np.zeros((16, 3, 8, 8), np.uint8)}
    pr = review_proposal(VetoAt4(), instruction="x", current=cur, previews=prev, deadline_s=5.0)
    assert pr.k == 0 and pr.cancelled == (8, 12, 16) and pr.faults == {} and pr.latency_s < 1.0
    assert wait_until(lambda: len(reviewer.reasons) == 3)
    assert reviewer.reasons == ["veto at checkpoint 4"] * 3


def test_cancel_token():
    token = CancelToken(deadline=time.monotonic() + 10)
    assert 9 < token.remaining() <= 10 and not token.cancelled and CancelToken().remaining() is None
    seen = []
    unregister = token.on_cancel(lambda: seen.append("a"))
    token.on_cancel(lambda: seen.append("b"))
    unregister()
    token.on_cancel(lambda: 1 / 0)  # a failing abort does not break cancellation
    token.cancel("veto")
    token.cancel("again")  # only once
    assert seen == ["b"] and token.cancelled and token.reason == "veto" and token.wait(0)
    token.on_cancel(lambda: seen.append("late"))  # already cancelled: runs at once
    assert seen == ["b", "late"]


# ------------------------------------------------------------------------------ through HTTP
def hanging_server(veto_at_4: bool = False) -> OpenAIServer:
    def script(body, index):
        if veto_at_4 and request_horizon(body) == 4:
            return answer("reject", 4, "misaligned")
        return Reply(hang=True)

    return OpenAIServer(script)


def test_vlm_timeouts_close_their_connections_and_free_their_threads():
    before = len(review_threads())
    with hanging_server() as server:
        # a socket timeout far beyond the deadline: the deadline caps it
        rv = VLMReviewer(server.base_url, "test-model", api_key_env=None, timeout_s=60)
        planner = ProposalReviewPlanner(HoldProposer(), rv, action_dim=14, cameras=("top",), deadline_s=0.3)
        t = time.monotonic()
        d = decide(planner)
        assert time.monotonic() - t < 4 * 0.3 + 1.0
        assert d.aborted and len(d.attempts) == 4
        for a in d.attempts:
            assert sorted(a.reasons) == list(H)
            assert all(r.startswith("timeout:") for r in a.reasons.values()), a.reasons
            assert a.review_latency_s < 0.3 + 0.3
        assert server.count == 16
        assert wait_until(lambda: server.disconnects == 16), server.disconnects  # every connection closed
        assert wait_until(lambda: len(review_threads()) <= before)


def test_vlm_requests_cancelled_after_a_veto_close_their_connections():
    with hanging_server(veto_at_4=True) as server:
        rv = VLMReviewer(server.base_url, "test-model", api_key_env=None, timeout_s=30)
        cur = {"top": np.zeros((3, 8, 8), np.uint8)}
        prev = {"top": np.zeros((16, 3, 8, 8), np.uint8)}
        pr = review_proposal(rv, instruction="x", current=cur, previews=prev, deadline_s=30)
        assert pr.k == 0 and pr.cancelled == (8, 12, 16) and pr.exception is None and pr.latency_s < 2.0
        # a request cancelled before it reached the server costs no call at all; every one that
        # reached it (and hangs there) is disconnected
        assert wait_until(lambda: server.disconnects >= server.count - 1, timeout_s=10.0), \
            (server.disconnects, server.count)
        assert server.count <= 4


def one_request(h: int = 8):
    return build_requests(instruction="x", current={"top": np.zeros((3, 8, 8), np.uint8)},
                          previews={"top": np.zeros((16, 3, 8, 8), np.uint8)})[h]


def test_vlm_cancel_between_header_and_body_sends_is_a_disconnect_not_a_request(monkeypatch):
    # The race behind the test above's old 1-in-8 failure: http.client sends the headers and the
    # body in two sends; a veto between them leaves the server a request cut short. The client did
    # close its connection; the test server used to count the cut request and then crash on its
    # body (None), so its disconnect was never counted.
    token = CancelToken()
    send = reviewers._TrackedHTTPConnection.send

    def send_then_cancel(self, data):
        send(self, data)
        token.cancel("veto at checkpoint 4")  # after the first send (the headers)

    monkeypatch.setattr(reviewers._TrackedHTTPConnection, "send", send_then_cancel)
    with hanging_server(veto_at_4=True) as server:
        rv = VLMReviewer(server.base_url, "test-model", api_key_env=None, timeout_s=30)
        with pytest.raises(ReviewFault, match="aborted: veto at checkpoint 4") as e:
            rv.review_cancellable(one_request(), token)
        assert e.value.kind == "transport"
        assert wait_until(lambda: server.disconnects == 1), (server.disconnects, server.count)
        assert server.count == 0


def test_vlm_cancel_before_the_abort_is_registered_sends_nothing(monkeypatch):
    # cancelled after review_cancellable's own check but before it registers its abort: the
    # registration runs the abort at once, so the connection is shut before anything is sent
    token = CancelToken()
    payload = VLMReviewer.payload

    def payload_then_cancel(self, request):
        out = payload(self, request)
        token.cancel("veto at checkpoint 4")
        return out

    monkeypatch.setattr(VLMReviewer, "payload", payload_then_cancel)
    with hanging_server() as server:
        rv = VLMReviewer(server.base_url, "test-model", api_key_env=None, timeout_s=30)
        with pytest.raises(ReviewFault, match="aborted: veto at checkpoint 4"):
            rv.review_cancellable(one_request(), token)
        time.sleep(0.2)
        assert server.count == 0 and server.disconnects == 0


@pytest.mark.parametrize("deadline_s", [0.2, 0.5])
def test_vlm_socket_timeout_never_exceeds_the_deadline(deadline_s):
    # called directly with a token (no one cancels it): the socket timeout alone ends the request
    with hanging_server() as server:
        rv = VLMReviewer(server.base_url, "test-model", api_key_env=None, timeout_s=60)
        req = build_requests(instruction="x", current={"top": np.zeros((3, 8, 8), np.uint8)},
                             previews={"top": np.zeros((16, 3, 8, 8), np.uint8)})[16]
        t = time.monotonic()
        with pytest.raises(ReviewFault) as e:
            rv.review_cancellable(req, CancelToken(deadline=time.monotonic() + deadline_s))
        assert e.value.kind == "timeout" and time.monotonic() - t < deadline_s + 0.3
        with pytest.raises(ReviewFault, match="deadline passed before the request") as e:
            rv.review_cancellable(req, CancelToken(deadline=time.monotonic() - 1))
        assert e.value.kind == "timeout"

"""review_proposal: request building, parallel answers, veto-at-4 cancellation, deadline, faults."""

import concurrent.futures as cf
import threading
import time

import numpy as np
import pytest

from pact_rl.collectors.review import (ReviewAnswer, ReviewFault, Reviewer, ReviewRequest, build_requests,
                                       review_proposal)

CAMS = ("top", "left_wrist")


def frames(h=8, w=8):
    """current: value 200 (+cam); previews: frame i is filled with i (+ 100 · cam index)."""
    cur = {c: np.full((3, h, w), 200 + j, np.uint8) for j, c in enumerate(CAMS)}
    prev = {c: (np.arange(16, dtype=np.uint8)[:, None, None, None] + 100 * j
                + np.zeros((16, 3, h, w), np.uint8)).astype(np.uint8) for j, c in enumerate(CAMS)}
    return cur, prev


class Scripted(Reviewer):
    """Answers per horizon: a ReviewAnswer, an exception to raise, or a status string; optional delay."""

    def __init__(self, answers, delays=None):
        self.answers, self.delays = answers, delays or {}
        self.requests: list[ReviewRequest] = []
        self.lock = threading.Lock()

    def review(self, request):
        with self.lock:
            self.requests.append(request)
        time.sleep(self.delays.get(request.horizon, 0.0))
        a = self.answers[request.horizon]
        if isinstance(a, BaseException):
            raise a
        return a


A = ReviewAnswer("A", None, "ok")


def R(b, status="R"):
    return ReviewAnswer(status, b, f"blocked at {b}")


def run(rv, **kw):
    cur, prev = frames()
    return review_proposal(rv, instruction="do it", current=cur, previews=prev, **kw)


def test_previews_sliced_per_checkpoint():
    cur, prev = frames()
    reqs = build_requests(instruction="x", current=cur, previews=prev)
    for h, req in reqs.items():
        assert req.horizon == h and list(req.current) == list(CAMS) and list(req.previews) == list(CAMS)
        for j, c in enumerate(CAMS):
            got = req.previews[c]
            assert got.shape == (h // 4, 3, 8, 8) and got.dtype == np.uint8
            # checkpoint c is frame c - 1
            assert got[:, 0, 0, 0].tolist() == [x - 1 + 100 * j for x in range(4, h + 1, 4)]


def test_current_only_and_copied_current():
    cur, prev = frames()
    for h, req in build_requests(instruction="x", current=cur, previews=prev, inputs="current_only").items():
        assert all(req.previews[c].shape == (0, 3, 8, 8) for c in CAMS)
    for h, req in build_requests(instruction="x", current=cur, previews=prev, inputs="copied_current").items():
        for c in CAMS:
            assert req.previews[c].shape == (h // 4, 3, 8, 8)
            assert (req.previews[c] == cur[c][None]).all()


def test_all_approve_gives_16_and_privileged_passes_through():
    rv = Scripted({h: A for h in (4, 8, 12, 16)})
    pr = run(rv, privileged={"task": "t"})
    assert pr.k == 16 and pr.exception is None and pr.cancelled == () and pr.faults == {}
    assert pr.statuses == {4: "A", 8: "A", 12: "A", 16: "A"}
    assert pr.blocked == {4: None, 8: None, 12: None, 16: None}
    assert sorted(r.horizon for r in rv.requests) == [4, 8, 12, 16]
    assert all(r.privileged == {"task": "t"} for r in rv.requests)


def test_requests_run_in_parallel():
    rv = Scripted({h: A for h in (4, 8, 12, 16)}, delays={h: 0.3 for h in (4, 8, 12, 16)})
    t = time.monotonic()
    pr = run(rv)
    assert pr.k == 16 and time.monotonic() - t < 0.9  # 4 × 0.3 s in sequence would be 1.2 s


@pytest.mark.parametrize("answers,k", [
    ({4: A, 8: A, 12: R(12), 16: A}, 8),
    ({4: A, 8: A, 12: A, 16: R(8)}, 4),
    ({4: A, 8: A, 12: A, 16: R(16, "U")}, 12),
    ({4: A, 8: A, 12: A, 16: R(None, "U")}, 0),
    ({4: A, 8: A, 12: R(16), 16: A}, 0),  # blocked outside [4, h] counts as 4
])
def test_k_from_the_controller(answers, k):
    pr = run(Scripted(answers))
    assert pr.k == k and pr.exception is None


def test_blocked_normalized_in_record():
    # the normalized veto arrives last, so that nothing is cancelled before it is recorded
    pr = run(Scripted({4: A, 8: R(None), 12: A, 16: A}, delays={8: 0.3}))
    assert pr.blocked == {4: None, 8: 4, 12: None, 16: None} and pr.cancelled == () and pr.k == 0
    pr = run(Scripted({4: A, 8: A, 12: R(16), 16: R(np.int64(12))}, delays={12: 0.3}))
    assert pr.blocked == {4: None, 8: None, 12: 4, 16: 12} and pr.k == 0


def test_veto_at_4_returns_at_once_and_cancels_the_rest():
    rv = Scripted({4: R(4), 8: A, 12: ReviewFault("transport", "late"), 16: A},
                  delays={8: 1.5, 12: 1.5, 16: 1.5})
    pr = run(rv, deadline_s=5.0)
    assert pr.k == 0 and pr.latency_s < 1.0
    assert pr.exception is None  # cancellations are not timeouts; the late fault was never seen
    assert pr.cancelled == (8, 12, 16) and pr.faults == {}
    assert pr.statuses == {4: "R", 8: None, 12: None, 16: None}
    assert pr.reasons[8] == "cancelled"


def test_veto_blocking_4_from_a_later_review_also_ends_early():
    rv = Scripted({4: A, 8: R(4), 12: A, 16: A}, delays={12: 1.5, 16: 1.5})
    pr = run(rv, deadline_s=5.0)
    # review 4 (no delay) may answer before or after review 8's veto: either way it is not a fault
    assert pr.k == 0 and pr.latency_s < 1.0 and pr.exception is None
    assert set(pr.cancelled) in ({12, 16}, {4, 12, 16}) and pr.statuses[8] == "R"


def test_fault_seen_before_the_veto_counts():
    rv = Scripted({4: R(4), 8: ReviewFault("invalid", "bad json"), 12: A, 16: A}, delays={4: 0.3, 12: 1.5, 16: 1.5})
    pr = run(rv, deadline_s=5.0)
    assert pr.k == 0 and pr.exception == "invalid: bad json" and pr.faults == {8: "invalid"}
    assert pr.cancelled == (12, 16)


def test_deadline_is_a_timeout_fault():
    rv = Scripted({h: A for h in (4, 8, 12, 16)}, delays={16: 2.0})
    pr = run(rv, deadline_s=0.3)
    assert pr.k == 0 and pr.latency_s < 1.0
    assert pr.exception.startswith("timeout:") and "h=16" in pr.exception
    assert pr.faults == {16: "timeout"} and pr.cancelled == ()
    assert pr.statuses == {4: "A", 8: "A", 12: "A", 16: None}


@pytest.mark.parametrize("exc,kind", [
    (ReviewFault("transport", "HTTP 503"), "transport"),
    (ReviewFault("timeout", "slow"), "timeout"),
    (ConnectionResetError("peer reset"), "transport"),
    (RuntimeError("reviewer bug"), "invalid"),
    (KeyError("choices"), "invalid"),
])
def test_any_exception_is_a_technical_fault(exc, kind):
    pr = run(Scripted({4: A, 8: exc, 12: A, 16: A}))
    assert pr.k == 0 and pr.exception.startswith(kind + ":") and pr.faults == {8: kind}
    assert pr.statuses[8] is None and pr.reasons[8] == pr.exception


@pytest.mark.parametrize("bad", [ReviewAnswer("X", None, "?"), ReviewAnswer("approve", None, "?"), "A", None])
def test_invalid_answers_are_faults(bad):
    pr = run(Scripted({4: A, 8: A, 12: bad, 16: A}))
    assert pr.k == 0 and pr.faults == {12: "invalid"} and pr.exception.startswith("invalid:")


def test_bad_inputs_raise_before_any_request():
    rv = Scripted({h: A for h in (4, 8, 12, 16)})
    cur, prev = frames()
    bad = [
        (dict(inputs="future"), ValueError, "inputs: expected one of"),
        (dict(deadline_s=0), ValueError, "deadline_s"),
        (dict(current={}), ValueError, "current: expected a non-empty dict"),
        (dict(previews={"top": prev["top"]}), ValueError, "previews: expected the cameras"),
        (dict(current={**cur, "top": cur["top"].astype(np.float32)}), ValueError, r"current\['top'\]: expected uint8"),
        (dict(current={**cur, "top": cur["top"].transpose(1, 2, 0)}), ValueError, r"current\['top'\]"),
        (dict(previews={**prev, "top": prev["top"][:8]}), ValueError, r"previews\['top'\]: expected all 16"),
        (dict(previews={**prev, "top": np.zeros((16, 3, 4, 4), np.uint8)}), ValueError, "size"),
        (dict(instruction=3), TypeError, "instruction"),
    ]
    for kw, err, match in bad:
        args = dict(instruction="x", current=cur, previews=prev)
        args.update(kw)
        with pytest.raises(err, match=match):
            review_proposal(rv, **args)
    with pytest.raises(TypeError, match="reviewer"):
        review_proposal(object(), instruction="x", current=cur, previews=prev)
    assert rv.requests == []


def test_review_fault_kind_is_checked():
    with pytest.raises(ValueError, match="kind"):
        ReviewFault("network", "x")
    e = ReviewFault("timeout", "no answer")
    assert e.kind == "timeout" and str(e) == "timeout: no answer"

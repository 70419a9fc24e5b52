"""Reliability: > 1,000 review requests through the scripted server with seeded faults mixed in.

Faults: client timeouts (the server answers after the client's timeout), HTTP 5xx, connection
resets, malformed bodies, answers that break the schema; plus slow-but-valid answers. Checks: no
proposal with a fault the controller saw gets k > 0 (no unapproved action is ever executed), k of
every fault-free proposal equals the controller's k on the scripted answers, every fault that the
controller saw is counted (a request cancelled after a veto at 4 is not), nothing raises.
"""

import concurrent.futures as cf
import re
import threading

import numpy as np

from pact_rl.collectors.controller import select_prefix
from pact_rl.collectors.review import review_proposal
from pact_rl.modules.reviewers import VLMReviewer
from tests.collectors.openai_server import OpenAIServer, Reply, answer, request_horizon, request_text

N_PROPOSALS = 300  # × 4 = 1,200 requests, less those cancelled before they were sent (after a veto at 4)
CLIENT_TIMEOUT_S = 2.0  # generous: a loaded 2-core CI box must not time out valid answers (1.0 s did, once, in a full run on an AVX2 AMD EPYC)
DEADLINE_S = 6.0
FAULTS = {  # name: (probability per request, kind the controller must report)
    "timeout": (0.04, "timeout"),
    "http5xx": (0.05, "transport"),
    "reset": (0.04, "transport"),
    "malformed": (0.04, "invalid"),
    "schema": (0.05, "invalid"),
}
P_SLOW = 0.08  # valid answers after 50-200 ms (inside the client timeout)


def make_plan(seed=0):
    """Per proposal and checkpoint: the scripted valid answer (status, blocked) and the fault, if any."""
    rng = np.random.default_rng(seed)
    names, probs = list(FAULTS), [p for p, _ in FAULTS.values()]
    plan = []
    for _ in range(N_PROPOSALS):
        entry = {}
        for h in (4, 8, 12, 16):
            u = rng.random()
            status = "A" if u < 0.85 else ("R" if u < 0.95 else "U")
            blocked = None if status == "A" else int(rng.choice([4, 8, 12, 16, 20, -1]))  # some out of range
            r = rng.random()
            fault, acc = None, 0.0
            for name, p in zip(names, probs):
                acc += p
                if r < acc:
                    fault = name
                    break
            slow = fault is None and rng.random() < P_SLOW
            delay = float(rng.uniform(0.05, 0.2)) if slow else 0.0
            entry[h] = dict(status=status, blocked=blocked, fault=fault, slow=delay,
                            five=int(rng.choice([500, 502, 503])))
        plan.append(entry)
    return plan


WORDS = {"A": "approve", "R": "reject", "U": "unknown"}


def test_fault_injection(monkeypatch):
    monkeypatch.setenv("PACT_FI_KEY", "sk-fault-injection")
    plan = make_plan()
    lock = threading.Lock()
    served: list[tuple[int, int]] = []

    def script(body, index):
        p = int(re.search(r"proposal (\d+)\b", request_text(body)).group(1))
        h = request_horizon(body)
        with lock:
            served.append((p, h))
        e = plan[p][h]
        content = answer(WORDS[e["status"]], e["blocked"], f"p{p} h{h}")
        return {
            None: Reply(content=content, delay_s=e["slow"]),
            "timeout": Reply(content=content, delay_s=CLIENT_TIMEOUT_S + 0.5),
            "http5xx": Reply(status=e["five"]),
            "reset": Reply(reset=True),
            "malformed": Reply(body=[b'{"choices": [', b"<html>502</html>", b"", b"\x00\xff"][index % 4]),
            "schema": Reply(content=['{"status": "approved", "blocked_checkpoint": null, "reason": ""}',
                                     '{"status": "reject"}', "looks fine to me",
                                     '{"status": "reject", "blocked_checkpoint": "8", "reason": "x"}'][index % 4]),
        }[e["fault"]]

    rng = np.random.default_rng(1)
    cur = {"top": rng.integers(0, 256, (3, 8, 8), dtype=np.uint8)}
    prev = {"top": rng.integers(0, 256, (16, 3, 8, 8), dtype=np.uint8)}
    with OpenAIServer(script, api_key="sk-fault-injection") as server:
        rv = VLMReviewer(server.base_url, "test-model", api_key_env="PACT_FI_KEY", timeout_s=CLIENT_TIMEOUT_S)

        def one(p):
            return review_proposal(rv, instruction=f"proposal {p}: transfer the cube", current=cur, previews=prev,
                                   deadline_s=DEADLINE_S)

        with cf.ThreadPoolExecutor(max_workers=12) as outer:  # 12 proposals in flight at once
            reviews = list(outer.map(one, range(N_PROPOSALS)))
        n_requests = server.count

    # every request is sent except those a veto at 4 cancelled before they started (timing: on a
    # fast CPU most of the up-to-3 cancelled requests of a vetoed proposal never reach the server)
    cancelled = sum(len(pr.cancelled) for pr in reviews)
    assert 4 * N_PROPOSALS - cancelled <= n_requests <= 4 * N_PROPOSALS
    assert n_requests >= 1000
    seen_faults = injected_seen = executed = 0
    kinds_seen: dict[str, int] = {}
    for p, (pr, entry) in enumerate(zip(reviews, plan)):
        injected = {h: FAULTS[e["fault"]][1] for h, e in entry.items() if e["fault"]}
        expected = {h: k for h, k in injected.items() if h not in pr.cancelled}  # as the controller saw them
        assert pr.faults == expected, (p, pr, injected)
        assert (pr.exception is not None) == bool(expected), (p, pr)
        if expected:
            assert pr.k == 0, (p, pr)  # withheld: nothing executes
            assert pr.exception.split(":")[0] in expected.values()
        else:
            want = select_prefix([entry[h]["status"] for h in (4, 8, 12, 16)],
                                 [entry[h]["blocked"] for h in (4, 8, 12, 16)])
            assert pr.k == want, (p, pr, entry)
        if pr.cancelled:  # only after a valid veto at 4, and then k = 0
            assert pr.k == 0 and any(pr.blocked[h] == 4 for h in (4, 8, 12, 16) if pr.statuses[h] in ("R", "U"))
        # every executed action lies in a prefix that all four valid reviews approved
        for h in (4, 8, 12, 16):
            if h <= pr.k:
                assert pr.statuses[h] == "A" and all(pr.statuses[g] is not None for g in (4, 8, 12, 16))
        executed += pr.k
        seen_faults += len(pr.faults)
        injected_seen += len(expected)
        for kind in pr.faults.values():
            kinds_seen[kind] = kinds_seen.get(kind, 0) + 1
    assert seen_faults == injected_seen
    assert set(kinds_seen) == {"timeout", "transport", "invalid"}
    n_injected = sum(1 for entry in plan for e in entry.values() if e["fault"])
    assert seen_faults > 0.5 * n_injected  # most faults are seen (the rest were cancelled by vetoes)
    assert executed > 0  # fault-free approvals still execute
    assert sum(pr.exception is not None for pr in reviews) == sum(1 for pr in reviews if pr.faults)

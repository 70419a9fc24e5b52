"""Reliability end to end: >= 1,000 review requests through the scripted OpenAI-compatible server
inside `evaluate` (PR protocol, 2 env workers), with timeouts, HTTP 5xx, connection resets,
malformed JSON, wrong schema and slow answers mixed in. Checks that nothing crashes, that every
fault is counted in eval_info.json, and that no action of an unapproved proposal is executed."""

import json
import threading

import numpy as np

from pact_rl.collectors.evaluate import evaluate
from pact_rl.modules.reviewers import VLMReviewer
from tests.collectors.exec_helpers import HoldProposer
from tests.collectors.openai_server import OpenAIServer, Reply, answer, request_horizon

CLIENT_TIMEOUT_S = 0.4
FAULT_KINDS = ("timeout", "http5xx", "reset", "malformed", "schema")


def test_fault_injection_through_evaluate(tmp_path, monkeypatch):
    monkeypatch.setenv("PACT_EVAL_FI_KEY", "sk-eval-fi")
    rng = np.random.default_rng(0)
    lock = threading.Lock()
    injected: dict[int, list[str]] = {}  # request index -> fault kind (requests of proposal p: 4p..4p+3)

    def script(body, index):
        h = request_horizon(body)
        r = rng.random()
        kind = FAULT_KINDS[int(rng.integers(len(FAULT_KINDS)))] if r < 0.1 else None
        with lock:
            injected[index] = kind
        if kind is None:  # valid: mostly approve; some rejections at 12 (k = 8); never a veto at 4
            if h >= 12 and rng.random() < 0.2:
                return Reply(content=answer("reject", 12, "the cube slips"), delay_s=0.002)
            return Reply(content=answer("approve"), delay_s=0.05 if rng.random() < 0.1 else 0.0)
        return {"timeout": Reply(content=answer("approve"), delay_s=CLIENT_TIMEOUT_S + 0.3),
                "http5xx": Reply(status=int(rng.choice([500, 502, 503]))),
                "reset": Reply(reset=True),
                "malformed": Reply(body=b'{"choices": ['),
                "schema": Reply(content='{"status": "approved", "blocked_checkpoint": null}')}[kind]

    proposer = HoldProposer()
    with OpenAIServer(script, api_key="sk-eval-fi") as server:
        reviewer = VLMReviewer(server.base_url, "test-model", api_key_env="PACT_EVAL_FI_KEY",
                               timeout_s=CLIENT_TIMEOUT_S)
        info = evaluate(task="transfer_cube", protocol="pr", proposer=proposer, reviewer=reviewer,
                        episodes=72, workers=2, seed=0, max_steps=32, image_size=32, cameras=("top",),
                        deadline_s=1.0, out=str(tmp_path), progress=False,
                        preflight=False)  # every request the server sees is a proposal's review
        n_requests = server.count
    assert n_requests >= 1000, n_requests
    assert n_requests == 4 * len(proposer.proposals)  # four reviews per proposal, none skipped
    on_file = json.loads((tmp_path / "eval_info.json").read_text())
    assert on_file["aggregate"] == info["aggregate"]

    faulted = {i // 4 for i, kind in injected.items() if kind is not None}
    attempts = [a for ep in info["episodes"] for d in ep["decisions"] for a in d["attempts"]]
    assert len(attempts) == len(proposer.proposals)
    # every faulted proposal (and only those) is an exception in eval_info.json
    assert sum(a["exception"] is not None for a in attempts) == len(faulted) > 50
    assert info["aggregate"]["technical_faults"] == len(faulted)
    assert info["aggregate"]["loop_faults"] == 0
    for ep in info["episodes"]:
        decisions = ep["decisions"]
        for d, nxt in zip(decisions, decisions[1:] + [None]):
            # the executed prefix is the approved k of a fault-free attempt; nothing when none approved
            approved = [a for a in d["attempts"] if a["exception"] is None and a["k"] > 0]
            assert (d["k"] > 0) == bool(approved) and (not approved or approved[-1]["k"] == d["k"])
            executed = (nxt["step"] if nxt is not None else ep["steps"]) - d["step"]
            assert executed <= d["k"], (ep["index"], d)
        if ep["aborted"]:
            assert not ep["success"]

"""The shipped checkpoint's closed-loop behaviour has not changed.

``tiny-transfer-cube`` runs in a ``torchrl.collectors.Collector`` (our executors over
``make_batched_env(..., seed=S)``) for 129 steps (three decisions at action_stride 4) on seeds 0 and 1, under Proposal Review with its
learned reviewer and under Full. Compared with ``tests/regression/shipped_record.json``: the review
statuses ``("pr", "status")``, k (``"approved_k"`` at decision starts, ``"counter" == 1``) and the
proposals per decision exactly; the executed ``"action"`` and the observed joint state within
``ACTION_ATOL`` (``tests/regression/shipped.py`` says how it was measured). A failure names the run,
the first differing decision or step and both values.

After a deliberate change of model, sampler, controller, env or reviewer, re-record on purpose::

    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record

(``--reviewer-checkpoint PATH`` records against another reviewer; ``--measure`` prints the
run-to-run and bf16/fp32 differences the tolerance rests on.) The record names the reviewer it was
made with and its weights digest: the one shipped in ``pact_rl/pretrained/tiny-transfer-cube/reviewer/``
(a record made against a local stand-in, e.g. ``runs/pr/reviewer_dev/reviewer``, fails the PR
test once a shipped reviewer is there, asking for the re-record above; new shipped weights fail it
on the digest).
"""

import json
from pathlib import Path

import pytest

from tests.regression import shipped as S


@pytest.fixture(scope="module")
def record():
    if not S.RECORD.is_file():
        pytest.fail(f"no {S.RECORD.name}: record it with `{S.RERECORD}`")
    rec = json.loads(S.RECORD.read_text())
    assert rec.get("format") == S.RECORD_FORMAT, f"{S.RECORD.name}: format {rec.get('format')!r}; `{S.RERECORD}`"
    setup = {k: rec.get(k) for k in ("policy", "task", "steps", "seeds", "protocols", "bf16", "max_steps", "image_size")}
    now = dict(policy=S.POLICY, task=S.TASK, steps=S.STEPS, seeds=list(S.SEEDS), protocols=list(S.PROTOCOLS),
               bf16=S.BF16, max_steps=S.MAX_STEPS, image_size=S.IMAGE_SIZE)
    assert setup == now, f"the record was made with {setup}, the test runs {now}: re-record with `{S.RERECORD}`"
    return rec


@pytest.fixture(scope="module")
def policy():
    S.deterministic()
    return S.load_policy(bf16=S.BF16)


@pytest.fixture(scope="module")
def reviewer(record):
    from pact_rl import pretrained

    label = record["reviewer"]["checkpoint"]
    if label != S.POLICY and pretrained.has_reviewer(S.POLICY):
        pytest.fail(f"the record was made against the reviewer {label}, and {S.POLICY} now ships its own: "
                    f"re-record against it with `{S.RERECORD}`")
    path = S.reviewer_path(label)
    if label != S.POLICY and not Path(path).exists():
        pytest.skip(f"the record's reviewer {label} is not in this checkout (runs/ is not tracked); "
                    f"re-record against the shipped reviewer with `{S.RERECORD}`")
    rev = S.load_reviewer(path)
    digest = S.reviewer_digest(rev)
    assert digest == record["reviewer"]["digest"], (
        f"the reviewer {label} has other weights than the record's (digest {digest} != "
        f"{record['reviewer']['digest']}): re-record on purpose with `{S.RERECORD}`")
    return rev


def _check(record, policy, protocol, reviewer=None):
    S.deterministic()
    problems = []
    for seed in S.SEEDS:
        name = f"{protocol}/seed{seed}"
        got = S.collect(policy, protocol, seed, reviewer=reviewer)
        problems += S.compare(name, record["runs"][name], got)
    if problems:
        hint = ""
        if S.policy_fingerprints() != record["policy_fingerprints"]:
            hint = (f"\n(the shipped weights changed: fingerprints {S.policy_fingerprints()} vs recorded "
                    f"{record['policy_fingerprints']})")
        pytest.fail(f"{protocol}: the shipped checkpoint's closed-loop behaviour differs from {S.RECORD.name}:\n"
                    + "\n".join(problems) + hint
                    + f"\nIf the change is intended, re-record with `{S.RERECORD}`.", pytrace=False)


def test_pr_matches_record(record, policy, reviewer):
    _check(record, policy, "pr", reviewer)


def test_full_matches_record(record, policy):
    _check(record, policy, "full")


def test_compare_reports_first_difference(record):
    """The failure message names the first differing decision and step with both values."""
    import copy

    want = record["runs"]["pr/seed0"]
    got = copy.deepcopy(want)
    got["decisions"][1]["k"] = 4
    got["decisions"][1]["status"] = "AUUU"
    got["action"][5][2] += 0.5
    msgs = S.compare("pr/seed0", want, got)
    assert len(msgs) == 2, msgs
    d1 = want["decisions"][1]
    assert f"decision 1 differs first — recorded step {d1['step']} k={d1['k']} statuses {d1['status']}" in msgs[0]
    assert f"now step {d1['step']} k=4 statuses AUUU" in msgs[0]
    assert "executed action differs first at step 5, left_elbow" in msgs[1]
    assert f"recorded {want['action'][5][2]:+.6f}" in msgs[1]
    # a request cancelled after the veto that aborted a decision may or may not have answered
    a = {"step": 0, "k": 0, "status": "R-A-", "proposals": 4}
    assert S._statuses_match(a, {**a, "status": "RUA-"})
    assert not S._statuses_match(a, {**a, "status": "UUA-"})
    assert not S._statuses_match({**a, "k": 8, "status": "AA--"}, {**a, "k": 8, "status": "AAU-"})

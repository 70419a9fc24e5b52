"""The shipped checkpoint's behaviour has not changed: the two layers of ``shipped.py``.

Layer 1 (recorded inputs, per decision): the planner — policy, learned reviewer, controller,
command expansion — on every recorded decision's inputs and noise, in float32, against the record
within tolerances measured across kernel paths; and the simulator on the recorded physics states
and commands. Layer 2 (the closed loop): the same ``Collector`` runs from reset to the episode's
end; decisions on the record's inputs must match exactly, the first decision's span within
``FIRST_ATOL``, then the outcome (success, highest stage, end step within ``STEP_TOL``).

After a deliberate change of model, sampler, controller, env or reviewer, re-record on purpose::

    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record

The record names the reviewer it was made with and its weights digest, and the CPU it was made on.
"""

import copy

import pytest

from tests.regression import shipped as S


def _fail(what: str, rec: dict, problems: list[str]) -> None:
    hint = ""
    if S.policy_fingerprints() != rec["policy_fingerprints"]:
        hint = (f"\n(the shipped weights changed: fingerprints {S.policy_fingerprints()} vs recorded "
                f"{rec['policy_fingerprints']})")
    pytest.fail(f"{what} differs from {S.RECORD.name} (recorded on {rec['cpu']['model']}, "
                f"{rec['cpu']['capability']}; now {S.cpu_info()['model']}, {S.cpu_info()['capability']}):\n"
                + "\n".join(problems) + hint + f"\nIf the change is intended, re-record with `{S.RERECORD}`.",
                pytrace=False)


def test_decisions_on_recorded_inputs(recorded, policy, reviewer):
    """Layer 1: every recorded decision, replayed on its inputs and noise, gives the record's
    samples, p_ok, statuses, k and commands."""
    rec, store = recorded
    S.deterministic()
    problems = []
    for name, run in rec["runs"].items():
        for i, want in enumerate(run["layer1"]):
            problems += S.check_decision(policy, reviewer, name, i, want, store)
    if problems:
        _fail("the planner on recorded inputs", rec, problems)


def test_env_on_recorded_inputs(recorded):
    """Layer 1, the simulator: recorded commands from recorded physics states give the recorded
    joint states."""
    rec, store = recorded
    problems = []
    for name, run in rec["runs"].items():
        for i, want in enumerate(run["layer1"]):
            problems += S.check_env_segment(name, i, want, store)
    if problems:
        _fail("the simulator on recorded inputs", rec, problems)


def _closed_loop(recorded, policy, reviewer, protocol):
    rec, store = recorded
    S.deterministic()
    problems = []
    for seed in S.SEEDS:
        name = f"{protocol}/seed{seed}"
        found, report = S.check_closed_loop(policy, reviewer, name, rec["runs"][name], store)
        assert report["on_recorded_inputs"] >= 1 or found, report  # the first decision always is
        problems += found
    if problems:
        _fail(f"{protocol}: the closed loop", rec, problems)


def test_pr_matches_record(recorded, policy, reviewer):
    _closed_loop(recorded, policy, reviewer, "pr")


def test_full_matches_record(recorded, policy):
    _closed_loop(recorded, policy, None, "full")


def test_record_covers_every_decision(recorded):
    """Each closed-loop decision has its layer-1 entry; a proposal's noise is recorded per attempt;
    the record names the CPU it was made on."""
    rec, store = recorded
    assert rec["cpu"]["capability"] and rec["cpu"]["model"]
    for name, run in rec["runs"].items():
        assert [d["step"] for d in run["decisions"]] == [e["step"] for e in run["layer1"]], name
        for d, e in zip(run["decisions"], run["layer1"]):
            assert e["proposals"] == d["proposals"] == len(e["noise"]) == len(e["samples"])
            for ref in (*e["inputs"]["tensors"].values(), *(r for n in e["noise"] for r in n)):
                store.get(ref)


def test_compare_reports_first_difference(recorded, monkeypatch):
    """A closed-loop failure names the decision with both values, and the first step and joint
    of the first decision's span that left the tolerance."""
    rec, store = recorded
    want = copy.deepcopy(rec["runs"]["full/seed0"])
    got = copy.deepcopy(want)
    got["decisions"][1]["k"] = 4
    got["action"][5][2] += 0.5
    got["success"] = False

    class FakeData:  # check_closed_loop's view of a rerun, from the edited trace
        pass

    monkeypatch.setattr(S, "collect", lambda *a, **k: (FakeData(), None, []))
    monkeypatch.setattr(S, "trace", lambda data: got)
    monkeypatch.setattr(S, "_inputs_equal", lambda *a: None)
    msgs, report = S.check_closed_loop(None, None, "full/seed0", want, store)
    d1 = want["decisions"][1]
    assert any(f"decision 1 (step {d1['step']}) on the record's inputs: recorded k={d1['k']}" in m
               and "now k=4" in m for m in msgs), msgs
    assert any("executed action over the first decision differs first at step 5, left_elbow" in m for m in msgs), msgs
    assert any(m.startswith("full/seed0: success recorded True, now False") for m in msgs), msgs

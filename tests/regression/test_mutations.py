"""Each regression layer catches each deliberate change.

Four mutations, each applied and undone here: one flow weight perturbed by 1e-3, the controller's
prefix rule changed (its running product stops one checkpoint early), the env's control period
changed (0.02 s -> 0.024 s), the learned reviewer's approval threshold changed (0.0 -> 0.99). For
each, layer 1 (the planner and the simulator on recorded inputs) and layer 2 (the closed loop)
must report a difference that names what changed. The closed loop runs the first decision's span
and the second decision (every mutation shows there; the full-length runs are test_shipped's).
"""

import contextlib
import dataclasses

import pytest
import torch

from tests.regression import shipped as S

RUN = "pr/seed0"


@contextlib.contextmanager
def weight_perturbed(policy, reviewer, monkeypatch):
    w = policy.sampler.flow.head_action.weight
    with torch.no_grad():
        w[0, 0] += 1e-3
    try:
        yield
    finally:
        with torch.no_grad():
            w[0, 0] -= 1e-3


@contextlib.contextmanager
def prefix_rule_changed(policy, reviewer, monkeypatch):
    from pact_rl.collectors import review

    original = review.select_prefix
    monkeypatch.setattr(review, "select_prefix", lambda statuses, blocked=None: max(0, original(statuses, blocked) - 4))
    yield


@contextlib.contextmanager
def control_period_changed(policy, reviewer, monkeypatch):
    from pact_rl.envs import constants

    monkeypatch.setattr(constants, "CONTROL_DT", 0.024)
    S._REPLAYERS.clear()  # the layer-1 simulator is built anew, with the changed period
    try:
        yield
    finally:
        S._REPLAYERS.clear()


@contextlib.contextmanager
def reviewer_threshold_changed(policy, reviewer, monkeypatch):
    monkeypatch.setattr(reviewer, "calibration", dataclasses.replace(reviewer.calibration, approve_threshold=0.99))
    yield


# mutation -> (what it does, a phrase each layer's report must contain)
MUTATIONS = {
    "flow weight +1e-3": (weight_perturbed, {"layer1": "the chunk differs", "layer2": "executed action over the first decision"}),
    "controller prefix rule": (prefix_rule_changed, {"layer1": "now k=12", "layer2": "now k=12"}),
    "env control period": (control_period_changed, {"layer1": "from the recorded physics state and commands",
                                                     "layer2": "observed joint state over the first decision"}),
    "reviewer threshold": (reviewer_threshold_changed, {"layer1": "statuses ['AAAA']", "layer2": "statuses AAAA"}),
}


def layer1(policy, reviewer, recorded) -> list[str]:
    rec, store = recorded
    want = rec["runs"][RUN]["layer1"][0]
    return S.check_decision(policy, reviewer, RUN, 0, want, store) + S.check_env_segment(RUN, 0, want, store)


def layer2(policy, reviewer, recorded) -> list[str]:
    rec, store = recorded
    want = rec["runs"][RUN]
    problems, _ = S.check_closed_loop(policy, reviewer, RUN, want, store, max_steps=want["decisions"][1]["step"] + 1)
    return problems


LAYERS = {"layer1": layer1, "layer2": layer2}


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_unmutated_passes(layer, policy, reviewer, recorded):
    """Without a mutation, the shortened checks find nothing (so the failures below are the mutations')."""
    S.deterministic()
    assert LAYERS[layer](policy, reviewer, recorded) == []


@pytest.mark.parametrize("layer", sorted(LAYERS))
@pytest.mark.parametrize("mutation", list(MUTATIONS))
def test_layer_catches_mutation(mutation, layer, policy, reviewer, recorded, monkeypatch):
    make, phrases = MUTATIONS[mutation]
    S.deterministic()
    with make(policy, reviewer, monkeypatch):
        problems = LAYERS[layer](policy, reviewer, recorded)
    assert problems, f"{layer} did not catch the mutation '{mutation}'"
    assert any(phrases[layer] in p for p in problems), (mutation, layer, problems)

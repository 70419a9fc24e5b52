"""Closed-loop execution of PACT-WAM in TorchRL: Proposal Review, executors, evaluation, diagnostics.

Where things live (``pact_rl.collectors.<file>``):

* ``controller``  — ``select_prefix``, the exact PR controller (k from the four statuses);
* ``review``      — the reviewer interface (``Reviewer``, ``ReviewRequest``, ``ReviewAnswer``) and
  ``review_proposal`` (four parallel reviews, one deadline, veto-at-4 cancellation, faults);
* ``planner``     — ``ProposalReviewPlanner`` / ``FixedHorizonPlanner`` (propose, review, resample);
* ``execution``   — ``make_executor`` (full / Fixed-12 / Fixed-6 / PR on ``MultiStepActorWrapper``),
  ``AbortOnFlag``, primers, ``make_batched_env``;
* ``proposers``   — ``ScriptedNoisyProposer`` and the proposer registry (``"scripted"``, ``"policy"``);
* ``smoothing``   — ``KalmanActionSmoother`` (filterpy) and the boundary-jerk metric;
* ``evaluate``    — ``evaluate`` / ``EvalConfig``: matched-seed evaluation writing ``eval_info.json``;
* ``diagnostics`` — saved proposals and the FA/FR review diagnostics.

The reviewers themselves (``VLMReviewer``, ``ReplayReviewer``) are TensorDict-side modules in
``pact_rl.modules.reviewers``. Names are imported lazily on first use.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "controller": ("select_prefix", "CHECKPOINTS"),
    "review": ("Reviewer", "ReviewRequest", "ReviewAnswer", "ReviewFault", "ProposalReview", "review_proposal"),
    "planner": ("ProposalReviewPlanner", "FixedHorizonPlanner"),
    "execution": ("make_executor", "make_batched_env", "make_worker_env", "AbortOnFlag", "AbortableEnv",
                  "ApprovedPrefixActorWrapper", "executor_primer"),
    "proposers": ("ScriptedNoisyProposer", "register_proposer", "make_proposer"),
    "smoothing": ("KalmanActionSmoother", "boundary_jerk"),
    "evaluate": ("evaluate", "EvalConfig"),
    "diagnostics": ("diagnose_review", "save_proposal", "load_proposals", "make_expert_proposals"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'pact_rl.collectors' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))

"""Closed-loop execution of PACT-WAM in TorchRL: Proposal Review, executors, evaluation, diagnostics.

Where things live (``pact_rl.collectors.<file>``):

* ``controller``  — ``select_prefix``, the exact PR controller (k from the four statuses);
* ``review``      — the reviewer interface (``Reviewer``, ``ReviewRequest``, ``ReviewAnswer``,
  ``CancelToken``) and ``review_proposal`` (four parallel reviews, each on its own thread with its
  own deadline, veto-at-4 cancellation, faults);
* ``planner``     — ``ProposalReviewPlanner`` / ``FixedHorizonPlanner`` (propose, review, resample);
* ``execution``   — ``make_executor`` (full / Fixed-12 / Fixed-6 / PR on ``MultiStepActorWrapper``),
  ``AbortOnFlag``, primers, ``make_batched_env``;
* ``proposers``   — ``ScriptedNoisyProposer`` and the proposer registry (``"scripted"``, ``"policy"``);
* ``smoothing``   — ``KalmanActionSmoother`` (filterpy) and the boundary-jerk metric;
* ``evaluate``    — ``evaluate`` / ``EvalConfig``: matched-seed evaluation writing ``eval_info.json``;
* ``eval_info``   — what it writes: aggregates, LeRobot's summary, provenance, ``write_json_atomic``;
* ``diagnostics`` — saved proposals and the FA/FR review diagnostics;
* ``harvest``     — ``harvest_proposals``: a policy's own proposals from w/o-PR episodes, with decoded
  previews and replay labels (the diagnostic set and the learned reviewer's training data);
* ``dagger``      — ``collect_dagger``: a policy's rollouts labelled by the scripted expert re-planned
  from every visited state, with its open-loop plan from each (``plan.action``), written as a
  LeRobot dataset (one DAgger round's data).

The reviewers themselves (``VLMReviewer``, ``ReplayReviewer``) are TensorDict-side modules in
``pact_rl.modules.reviewers``. Names are imported lazily on first use; ``pact_rl.collectors.evaluate``
is the function even after its submodule was imported (reach the module by ``from
pact_rl.collectors.evaluate import ...`` or ``importlib.import_module``).
"""

from __future__ import annotations

from pact_rl._lazy import lazy_exports

_EXPORTS = {
    "controller": ("select_prefix", "CHECKPOINTS"),
    "review": ("Reviewer", "ReviewRequest", "ReviewAnswer", "ReviewFault", "ProposalReview", "CancelToken",
               "review_proposal"),
    "planner": ("ProposalReviewPlanner", "FixedHorizonPlanner"),
    "execution": ("make_executor", "make_batched_env", "make_worker_env", "AbortOnFlag", "AbortableEnv",
                  "ApprovedPrefixActorWrapper", "executor_primer"),
    "proposers": ("ScriptedNoisyProposer", "register_proposer", "make_proposer"),
    "smoothing": ("KalmanActionSmoother", "boundary_jerk"),
    "evaluate": ("evaluate", "EvalConfig"),
    "diagnostics": ("diagnose_review", "save_proposal", "load_proposals", "make_expert_proposals"),
    "harvest": ("harvest_proposals", "HarvestingProposer"),
    "dagger": ("collect_dagger", "label_rollout", "rollout_policy", "replan_summary"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS, globals())

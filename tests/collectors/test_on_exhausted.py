"""What an exhausted resampling budget does (``on_exhausted``): abort (the paper's rule), execute the
best vetoed proposal up to its first non-approved checkpoint, or hold the last command and re-plan;
recorded per decision and counted per episode in eval_info.json."""

import json

import pytest
import torch

from pact_rl.collectors.evaluate import EvalConfig, evaluate
from pact_rl.collectors.execution import make_executor
from pact_rl.collectors.planner import best_prefix
from pact_rl.collectors.review import ReviewAnswer, Reviewer
from pact_rl.envs.commands import LAST_COMMAND_KEY

from tests.collectors.exec_helpers import CAMS, HoldProposer, TableReviewer, hold_env

SMALL = dict(task="transfer_cube", image_size=32, max_steps=20, progress=False)


class PrefixReviewer(Reviewer):
    """``{proposal number: (approved up to, blocked)}``: the reviews h <= approved-up-to answer A,
    the others R naming ``blocked`` — so ``(8, 4)`` gives statuses A A R R and k = 0 (the
    12-review vetoes checkpoint 4), a proposal only ``on_exhausted="best"`` can use. Unlisted
    proposals are approved."""

    def __init__(self, table):
        self.table = dict(table)

    def review(self, request):
        cam = next(iter(request.previews))
        n = int(request.previews[cam][0, 0, 0, 0])
        upto, blocked = self.table.get(n, (16, None))
        if request.horizon <= upto:
            return ReviewAnswer("A", None, f"proposal {n}: fine")
        return ReviewAnswer("R", blocked, f"proposal {n}: blocked at {blocked}")


@pytest.fixture(scope="module")
def env1():
    env = hold_env(1)
    yield env
    env.close()


def decision_steps(td):
    return (td["counter"][0].reshape(-1) == 1).nonzero().reshape(-1).tolist()


def test_best_prefix_is_the_run_of_approvals_from_4():
    assert best_prefix({4: "A", 8: "A", 12: "R", 16: "R"}) == 8
    assert best_prefix({4: "A", 8: "U", 12: "A", 16: "A"}) == 4
    assert best_prefix({4: "R", 8: "A", 12: "A", 16: "A"}) == 0
    assert best_prefix({4: "A", 8: None, 12: None, 16: None}) == 4  # a cancelled review is no approval
    assert best_prefix({h: "A" for h in (4, 8, 12, 16)}) == 16


def test_hold_repeats_the_last_command_for_hold_steps_then_replans(env1):
    prop = HoldProposer()
    ex = make_executor(prop, "pr", action_dim=14, reviewer=TableReviewer({n: 0 for n in (1, 2, 3, 4)}, 16),
                       cameras=CAMS, on_exhausted="hold", hold_steps=4)
    td = env1.rollout(8, ex, break_when_any_done=False)
    assert not td["next", "aborted"].any() and not td["next", "done"].any()
    assert decision_steps(td) == [0, 4]  # held 4 steps, then proposal 5 (approved) at step 4
    held = td[LAST_COMMAND_KEY][0, 0]  # at reset: the start pose
    torch.testing.assert_close(td["action"][0, :4], held.expand(4, -1))
    torch.testing.assert_close(td["action"][0, 4:8], prop.proposals[4]["chunk"][:4])
    d = ex.actor.log.get(int(td["pr", "decision"][0, 0]))
    assert (d.k, d.aborted, d.fallback, d.fallback_attempt, d.proposals) == (4, False, "hold", None, 4)
    assert d.to_json()["fallback"] == "hold"
    assert td["approved_k"][0, :4].reshape(-1).tolist() == [4] * 4


def test_hold_at_a_stride_holds_hold_steps_policy_steps():
    from tests.collectors.test_execution import StridedHoldProposer

    env = hold_env(1, action_stride=2)
    try:
        prop = StridedHoldProposer(2)
        ex = make_executor(prop, "pr", action_dim=14, reviewer=TableReviewer({n: 0 for n in (1, 2, 3, 4)}, 16),
                           cameras=CAMS, on_exhausted="hold", hold_steps=8)
        td = env.rollout(18, ex, break_when_any_done=False)
    finally:
        env.close()
    assert decision_steps(td) == [0, 16]  # 8 policy steps = 16 env steps of the start pose
    torch.testing.assert_close(td["action"][0, :16], td[LAST_COMMAND_KEY][0, 0].expand(16, -1))


def test_best_executes_the_proposal_approved_longest_up_to_its_first_veto(env1):
    # 1: A A R(4) R(4) -> 8; 2: A R(4).. -> 4; 3: A A A R(4) -> 12; 4: R at 4 -> 0: all have k = 0
    prop = HoldProposer()
    rev = PrefixReviewer({1: (8, 4), 2: (4, 4), 3: (12, 4), 4: (0, 4)})
    ex = make_executor(prop, "pr", action_dim=14, reviewer=rev, cameras=CAMS, on_exhausted="best")
    td = env1.rollout(14, ex, break_when_any_done=False)
    d = ex.actor.log.get(int(td["pr", "decision"][0, 0]))
    assert [a.k for a in d.attempts] == [0, 0, 0, 0]
    assert (d.k, d.aborted, d.fallback, d.fallback_attempt) == (12, False, "best", 2)
    assert decision_steps(td) == [0, 12]
    torch.testing.assert_close(td["action"][0, :12], prop.proposals[2]["chunk"][:12])  # proposal 3's chunk
    # ties go to the earliest proposal
    prop, rev = HoldProposer(), PrefixReviewer({1: (4, 4), 2: (8, 4), 3: (8, 4), 4: (0, 4)})
    ex = make_executor(prop, "pr", action_dim=14, reviewer=rev, cameras=CAMS, on_exhausted="best")
    td = env1.rollout(2, ex, break_when_any_done=False)
    d = ex.actor.log.get(int(td["pr", "decision"][0, 0]))
    assert (d.k, d.fallback_attempt) == (8, 1)


def test_best_without_an_approved_4_holds(env1):
    ex = make_executor(HoldProposer(), "pr", action_dim=14, reviewer=TableReviewer({n: 0 for n in (1, 2, 3, 4)}, 16),
                       cameras=CAMS, on_exhausted="best", hold_steps=8)
    td = env1.rollout(2, ex, break_when_any_done=False)
    d = ex.actor.log.get(int(td["pr", "decision"][0, 0]))
    assert (d.k, d.fallback, d.aborted) == (8, "hold", False)
    torch.testing.assert_close(td["action"][0, 0], td[LAST_COMMAND_KEY][0, 0])


def test_a_budget_ended_by_a_fault_still_aborts(env1):
    table = {1: 0, 2: 0, 3: 0, 4: "timeout"}
    for mode in ("best", "hold"):
        ex = make_executor(HoldProposer(), "pr", action_dim=14, reviewer=TableReviewer(table, 16), cameras=CAMS,
                           on_exhausted=mode)
        td = env1.rollout(3, ex, break_when_any_done=True)
        assert td["next", "aborted"][0, 0].item()
        d = ex.actor.log.get(int(td["pr", "decision"][0, 0]))
        assert d.aborted and d.fallback is None and d.exception.startswith("timeout:")


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match=r"on_exhausted: expected one of \['abort', 'best', 'hold'\], got 'wait'"):
        make_executor(HoldProposer(), "pr", action_dim=14, reviewer=TableReviewer(), cameras=CAMS, on_exhausted="wait")
    with pytest.raises(ValueError, match=r"hold_steps: expected one of \[4, 8, 12, 16\]"):
        make_executor(HoldProposer(), "pr", action_dim=14, reviewer=TableReviewer(), cameras=CAMS, hold_steps=5)
    with pytest.raises(ValueError, match=r"on_exhausted must be one of \['abort', 'best', 'hold'\], got 'skip'"):
        EvalConfig(task="transfer_cube", protocol="pr", reviewer=TableReviewer(), on_exhausted="skip")


@pytest.mark.parametrize("mode", ["abort", "best", "hold"])
def test_evaluate_records_the_choice_and_counts_fallbacks(tmp_path, mode):
    # proposals 1-4 all vetoed (1 and 3 approve up to 8 but veto checkpoint 4); later ones approved (k = 16)
    rev = PrefixReviewer({1: (8, 4), 2: (0, 4), 3: (8, 4), 4: (0, 4)})
    info = evaluate(protocol="pr", proposer=HoldProposer(), reviewer=rev, episodes=1, workers=1,
                    out=str(tmp_path), on_exhausted=mode, **SMALL)
    on_disk = json.loads((tmp_path / "eval_info.json").read_text())
    assert on_disk["config"]["on_exhausted"] == mode and on_disk["config"]["hold_steps"] == 4
    e = info["episodes"][0]
    agg = info["aggregate"]
    if mode == "abort":
        assert (e["termination"], e["steps"], e["fallbacks"]) == ("retry_exhausted", 0, {"best": 0, "hold": 0})
        assert agg["fallbacks"] == {"best": 0, "hold": 0} and agg["episodes_with_fallback"] == 0
        return
    k = 8 if mode == "best" else 4
    assert e["termination"] == "timeout" and e["steps"] == 20 and not e["aborted"]
    assert [(d["k"], d["fallback"]) for d in e["decisions"]] == [(k, mode), (16, None)]
    assert e["decisions"][0]["fallback_attempt"] == (0 if mode == "best" else None)
    assert e["fallbacks"] == {"best": int(mode == "best"), "hold": int(mode == "hold")}
    assert agg["fallbacks"] == e["fallbacks"] and agg["episodes_with_fallback"] == 1
    assert agg["retry_exhausted"] == 0 and agg["mean_approved_horizon"] == 16.0  # fallbacks are not approvals


def test_the_fixed_protocols_record_no_review_fields(tmp_path):
    info = evaluate(protocol="fixed12", proposer=HoldProposer(), episodes=1, workers=1, **SMALL)
    assert "on_exhausted" not in info["config"] and "hold_steps" not in info["config"]


def test_the_cli_flags_reach_the_config():
    from pact_rl.cli import build_parser

    args = build_parser().parse_args(["evaluate", "--protocol", "pr", "--on-exhausted", "best", "--hold-steps", "16",
                                      "--out", "o"])
    assert (args.on_exhausted, args.hold_steps) == ("best", 16)
    args = build_parser().parse_args(["evaluate", "--protocol", "pr", "--out", "o"])
    assert (args.on_exhausted, args.hold_steps) == ("abort", 4)  # the paper's rule by default
    for bad in (["--on-exhausted", "wait"], ["--hold-steps", "5"]):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["evaluate", "--protocol", "pr", *bad, "--out", "o"])

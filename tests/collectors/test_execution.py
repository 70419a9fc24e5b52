"""Executors: fixed horizons, PR prefixes, resampling, aborts and faults, in batched envs."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from pact_rl.collectors.execution import (ApprovedPrefixActorWrapper, make_batched_env,
                                          make_executor)
from pact_rl.collectors.planner import STATUS_CODES

from tests.collectors.exec_helpers import CAMS, HoldProposer, TableReviewer, hold_env


def _decision_steps(td, env=0):
    counter = td["counter"][env].reshape(-1)
    return (counter == 1).nonzero().reshape(-1).tolist()


@pytest.fixture(scope="module")
def env2():
    env = hold_env(2)
    yield env
    env.close()


@pytest.mark.parametrize("protocol, calls", [("full", 3), ("fixed12", 4), ("fixed6", 8)])
def test_fixed_horizon_call_counts(env2, protocol, calls):
    prop = HoldProposer()
    ex = make_executor(prop, protocol, action_dim=14, cameras=CAMS)
    td = env2.rollout(48, ex, break_when_any_done=False)
    assert prop.calls == calls  # both envs replan together: one batched call per decision
    assert len(prop.proposals) == 2 * calls
    h = {"full": 16, "fixed12": 12, "fixed6": 6}[protocol]
    assert _decision_steps(td) == list(range(0, 48, h))
    assert (td["approved_k"] == h).all()
    assert not td["next", "aborted"].any()


def test_pr_executes_exactly_k_then_replans(env2):
    # proposals are numbered in call order: step 0 -> 1 (env 0), 2 (env 1); step 4 -> 3 (env 0);
    # step 12 -> 4 (env 0); step 16 -> 5 (env 1); step 24 -> 6 (env 0); step 32 -> 7 (env 1)
    table = {1: 4, 3: 8, 4: 12}
    prop, rev = HoldProposer(), TableReviewer(table, default=16)
    ex = make_executor(prop, "pr", action_dim=14, reviewer=rev, cameras=CAMS)
    assert isinstance(ex, ApprovedPrefixActorWrapper)
    td = env2.rollout(44, ex, break_when_any_done=False)
    assert _decision_steps(td, 0) == [0, 4, 12, 24, 40]
    assert _decision_steps(td, 1) == [0, 16, 32]
    assert td["approved_k"][0, :24].reshape(-1).tolist() == [4] * 4 + [8] * 8 + [12] * 12
    # the executed actions are the first k actions of each approved chunk, in order
    chunks = {p["n"]: p["chunk"] for p in prop.proposals}
    for start, n, k in ((0, 1, 4), (4, 3, 8), (12, 4, 12), (24, 6, 16)):
        torch.testing.assert_close(td["action"][0, start:start + k], chunks[n][:k])
    assert rev.requests == 4 * len(prop.proposals)
    # the statuses of the last review travel per step
    assert td["pr", "status"][0, 0].tolist() == [STATUS_CODES["A"]] + [STATUS_CODES["R"]] * 3


def test_pr_resamples_then_approves_with_same_context(env2):
    # env 0: proposals 1, 3 (veto at 4) then 5 approved; env 1: approved at once
    prop = HoldProposer()
    ex = make_executor(prop, "pr", action_dim=14, reviewer=TableReviewer({1: 0, 3: 0}, 16), cameras=CAMS)
    td = env2.rollout(3, ex, break_when_any_done=False)
    log = ex.actor.log
    d0 = log.get(int(td["pr", "decision"][0, 0]))
    d1 = log.get(int(td["pr", "decision"][1, 0]))
    assert (d0.proposals, d0.retries, d0.k, d0.aborted) == (3, 2, 16, False)
    assert (d1.proposals, d1.retries, d1.k) == (1, 0, 16)
    assert [a.k for a in d0.attempts] == [0, 0, 16]
    assert [p["attempt"] for p in prop.proposals] == [0, 0, 1, 2]  # resamples: env 0 only
    assert td["pr", "proposals"][:, 0].reshape(-1).tolist() == [3, 1]
    # the resample saw the same observation (same sim step)
    assert [p["step"] for p in prop.proposals if p["n"] in (1, 3, 4)] == [0, 0, 0]


def test_pr_fourth_unapproved_proposal_aborts_without_stepping(env2):
    # env 0 is vetoed every time; env 1 approves everything
    prop = HoldProposer()
    rev = TableReviewer({n: 0 for n in (1, 3, 4, 5)}, default=16)
    ex = make_executor(prop, "pr", action_dim=14, reviewer=rev, cameras=CAMS)
    reset = env2.reset()
    td = env2.rollout(5, ex, break_when_any_done=True, auto_reset=False, tensordict=reset)
    assert td.shape == (2, 1)  # the episode ended at the first decision
    nxt = td["next"]
    assert nxt["aborted"].reshape(-1).tolist() == [True, False]
    assert nxt["done"].reshape(-1).tolist() == [True, False]
    assert nxt["truncated"][0].item() and not nxt["success"][0].item()
    # no physics step for the aborted env: its simulator did not move
    assert nxt["sim", "step"][0].item() == reset["sim", "step"][0].item() == 0
    assert nxt["sim", "step"][1].item() == 1
    torch.testing.assert_close(nxt["sim", "state"][0, 0], reset["sim", "state"][0])
    d = ex.actor.log.get(int(td["pr", "decision"][0, 0]))
    assert (d.proposals, d.aborted, d.k, d.exception) == (4, True, 0, None)
    assert [p["attempt"] for p in prop.proposals if p["n"] != 2] == [0, 1, 2, 3]


def test_every_env_aborting_at_once_ends_both_episodes(env2):
    # an all-False partial-step mask takes TorchRL's skip path: AbortableEnv still ends the episodes
    ex = make_executor(HoldProposer(), "pr", action_dim=14, reviewer=TableReviewer({}, 0), cameras=CAMS)
    td = env2.rollout(5, ex, break_when_any_done=True)
    assert td.shape == (2, 1)
    assert td["next", "aborted"].all() and td["next", "done"].all()
    assert (td["next", "sim", "step"] == 0).all()
    instruction = td["next"][0, 0]["language_instruction"]  # carried over, still a plain string
    assert isinstance(instruction, str) and instruction == td[0, 0]["language_instruction"]


def test_technical_faults_withhold_execution_and_are_counted(env2):
    # env 0: a timeout, then approval (execution waits for it); env 1: every review faults
    prop = HoldProposer()
    table = {1: "timeout", 2: "transport", 4: "invalid", 5: "invalid", 6: "transport"}
    ex = make_executor(prop, "pr", action_dim=14, reviewer=TableReviewer(table, 12), cameras=CAMS)
    td = env2.rollout(2, ex, break_when_any_done=True)
    log = ex.actor.log
    d0 = log.get(int(td["pr", "decision"][0, 0]))
    d1 = log.get(int(td["pr", "decision"][1, 0]))
    assert (d0.k, d0.proposals, d0.faults, d0.exception) == (12, 2, 1, None)
    assert d0.attempts[0].exception.startswith("timeout:")
    assert (d1.k, d1.aborted, d1.proposals, d1.faults) == (0, True, 4, 4)
    assert d1.exception.startswith("transport:")  # the last proposal's fault ended the episode
    assert td["pr", "faults"][:, 0].reshape(-1).tolist() == [1, 4]
    assert td["next", "aborted"][:, 0].reshape(-1).tolist() == [False, True]


def test_proposer_failure_is_isolated_per_element(env2):
    # the batched call with proposals 1 and 2 fails (proposal 2 is faulty); the planner retries
    # element by element (proposals 3 and 4): env 0 proceeds, env 1's fault counts and resamples
    prop = HoldProposer(fail={2, 4})
    ex = make_executor(prop, "pr", action_dim=14, reviewer=TableReviewer({}, 16), cameras=CAMS)
    td = env2.rollout(1, ex)
    d0 = ex.actor.log.get(int(td["pr", "decision"][0, 0]))
    d1 = ex.actor.log.get(int(td["pr", "decision"][1, 0]))
    assert (d0.k, d0.faults) == (16, 0)
    assert d1.faults == 1 and d1.attempts[0].exception.startswith("proposer: RuntimeError")
    assert d1.k == 16 and d1.proposals == 2


def test_fixed_protocol_proposer_failure_aborts(env2):
    prop = HoldProposer(fail={1, 2, 3})
    ex = make_executor(prop, "fixed6", action_dim=14, cameras=CAMS)
    td = env2.rollout(3, ex, break_when_any_done=True)
    assert td["next", "aborted"][:, 0].reshape(-1).tolist() == [True, False]
    d = ex.actor.log.get(int(td["pr", "decision"][0, 0]))
    assert d.aborted and d.exception.startswith("proposer: RuntimeError")


def test_parallel_env_specs_and_pr_rollout():
    env = hold_env(2, parallel=True)
    try:
        check_env_specs(env, seed=0)
        prop = HoldProposer()
        ex = make_executor(prop, "pr", action_dim=14, reviewer=TableReviewer({1: 8, 2: 4}, 16),
                           cameras=CAMS)
        td = env.rollout(20, ex, break_when_any_done=False)
        assert _decision_steps(td, 0) == [0, 8]
        assert _decision_steps(td, 1) == [0, 4]
        assert td["next", "observation", "image", "top"].shape == (2, 20, 3, 32, 32)
        assert not td["next", "aborted"].any()
    finally:
        env.close()


def test_bad_configuration_is_refused():
    prop = HoldProposer()
    with pytest.raises(ValueError, match="protocol must be one of"):
        make_executor(prop, "fixed8", action_dim=14)
    with pytest.raises(ValueError, match="reviewer: protocol 'pr' needs a Reviewer"):
        make_executor(prop, "pr", action_dim=14)
    with pytest.raises(ValueError, match="executes a fixed prefix without review"):
        make_executor(prop, "full", action_dim=14, reviewer=TableReviewer())
    with pytest.raises(ValueError, match="action_dim"):
        make_executor(prop, "full", action_dim=0)
    with pytest.raises(ValueError, match="max_resamples"):
        make_executor(prop, "pr", action_dim=14, reviewer=TableReviewer(), max_resamples=-1)
    with pytest.raises(ValueError, match="num_workers"):
        make_batched_env("transfer_cube", 0)


def test_wrong_chunk_shape_is_a_recorded_fault(env2):
    class Short(HoldProposer):
        def forward(self, td):
            td = super().forward(td)
            td.set(("vla_action", "chunk"), td.get(("vla_action", "chunk"))[:, :8].clone())
            return td

    ex = make_executor(Short(), "pr", action_dim=14, reviewer=TableReviewer(), cameras=CAMS)
    td = env2.rollout(1, ex)
    d = ex.actor.log.get(int(td["pr", "decision"][0, 0]))
    assert d.aborted and d.faults == 4
    assert "(1, 16, 14)" in d.exception and "(1, 8, 14)" in d.exception


# ------------------------------------------------------------------ the policy's time step
class StridedHoldProposer(HoldProposer):
    """A HoldProposer whose chunks are 16 commands ``action_stride`` env steps apart."""

    def __init__(self, action_stride, **kw):
        super().__init__(**kw)
        self.action_stride = action_stride


@pytest.mark.parametrize("protocol, h", [("full", 16), ("fixed12", 12), ("fixed6", 6)])
def test_fixed_horizons_count_policy_steps_at_a_stride(protocol, h):
    stride = 2
    env = hold_env(2, action_stride=stride)
    try:
        prop = StridedHoldProposer(stride)
        ex = make_executor(prop, protocol, action_dim=14, cameras=CAMS)
        assert ex.actor.action_stride == stride and ex.n_steps == 16 * stride
        td = env.rollout(64, ex, break_when_any_done=False)
    finally:
        env.close()
    assert _decision_steps(td) == list(range(0, 64, h * stride))  # h policy steps = h*S env steps
    assert (td["approved_k"] == h).all()  # k stays in policy steps


def test_pr_k_is_in_policy_steps_and_the_env_runs_the_interpolated_commands():
    from pact_rl.envs.commands import LAST_COMMAND_KEY, expand_commands

    stride = 3
    env = hold_env(1, action_stride=stride)
    try:
        prop = StridedHoldProposer(stride)
        ex = make_executor(prop, "pr", action_dim=14, reviewer=TableReviewer({1: 4, 2: 8}, 16), cameras=CAMS)
        td = env.rollout(60, ex, break_when_any_done=False)
    finally:
        env.close()
    # k=4 policy steps -> 12 env steps, then k=8 -> 24, then 16 -> 48
    assert _decision_steps(td, 0) == [0, 12, 36]
    chunks = {p["n"]: p["chunk"] for p in prop.proposals}
    for start, n, k in ((0, 1, 4), (12, 2, 8)):
        last = td[LAST_COMMAND_KEY][0, start][None]  # the command executed just before the decision
        want = expand_commands(chunks[n][None], last, stride)[0, :k * stride]
        torch.testing.assert_close(td["action"][0, start:start + k * stride], want)
        torch.testing.assert_close(td["action"][0, start + stride - 1], chunks[n][0])  # c_0 at the end of interval 0
    # at the episode's start the last command is the start pose (the joint state)
    torch.testing.assert_close(td[LAST_COMMAND_KEY][0, 0], td["observation", "state"][0, 0])


def test_an_explicit_stride_must_agree_with_the_proposers():
    with pytest.raises(ValueError, match="trained at action_stride 4, got 2"):
        make_executor(StridedHoldProposer(4), "full", action_dim=14, cameras=CAMS, action_stride=2)

"""Proposal Review on the real path (issue 13 §5): the shipped trained policy (tiny-transfer-cube), not
a fake proposer, goes through ProposalReviewPlanner and the PR executor.

* its decoded float previews reach the reviewer as uint8 [h/4, 3, 96, 96] frames, equal to the policy's
  own forecasts at checkpoints h - 1 (checked against an independent re-run of the policy on the same
  input with the same generator state);
* with resampling (the reviewer rejects the first two proposals of the first decision and approves
  the third for k = 8), the resampled proposals differ (fresh flow noise), and the env executes
  exactly the first 8 actions of the approved attempt (the rollout's actions, and the simulator state
  reached, replayed independently), then replans.
"""

import threading

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from pact_rl import pretrained
from pact_rl.collectors.execution import make_batched_env, make_executor
from pact_rl.envs.commands import LAST_COMMAND_KEY, expand_commands
from pact_rl.collectors.planner import ProposalReviewPlanner, to_uint8
from pact_rl.collectors.proposers import ATTEMPT_KEY, CHUNK_KEY, forecast_key
from pact_rl.collectors.review import ReviewAnswer, Reviewer
from pact_rl.envs.replay import SimReplayer

H = (4, 8, 12, 16)
CAM = "top"
FKEY = forecast_key(CAM)


@pytest.fixture(scope="module")
def policy():
    gen = torch.Generator().manual_seed(1234)
    pol = pretrained.load("tiny-transfer-cube", generator=gen, bf16=True)
    assert pol.decodes_previews and pol.cameras == (CAM,)
    return pol, gen


@pytest.fixture(scope="module")
def env(policy):
    env = make_batched_env("transfer_cube", 1, cameras=(CAM,), image_size=96, max_steps=200,
                           history=policy[0].history_spec)
    yield env
    env.close()


class Capture(TensorDictModuleBase):
    """The real policy, unchanged; records what it was given and what it proposed, with the state
    of its generator before each call (so the call can be repeated)."""

    def __init__(self, policy, generator):
        super().__init__()
        self.policy, self.generator = policy, generator
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)
        self.calls = []

    @property
    def history_spec(self):
        return self.policy.history_spec

    def forward(self, td):
        rec = {"gen_state": self.generator.get_state(), "input": td.clone(),
               "attempt": td.get(ATTEMPT_KEY).reshape(-1).tolist() if ATTEMPT_KEY in td.keys(True) else None,
               "step": td.get(("sim", "step")).reshape(-1).tolist()}
        out = self.policy(td)
        rec["chunk"] = out.get(CHUNK_KEY).clone()
        rec["forecast"] = out.get(FKEY).clone()
        self.calls.append(rec)
        return out


def _uint8(frames: torch.Tensor) -> np.ndarray:  # an independent float [0, 1] -> uint8 conversion
    return (frames.float().clamp(0, 1) * 255).round().to(torch.uint8).numpy()


class RecordingReviewer(Reviewer):
    """Stores every request; answers A (thread-safe: the four requests run in parallel)."""

    def __init__(self):
        self.requests = []
        self._lock = threading.Lock()

    def review(self, request):
        with self._lock:
            self.requests.append(request)
        return ReviewAnswer("A", None, "recorded")


def test_policy_previews_reach_the_reviewer_as_its_uint8_forecasts(policy, env):
    pol, gen = policy
    capture, reviewer = Capture(pol, gen), RecordingReviewer()
    planner = ProposalReviewPlanner(capture, reviewer, action_dim=14, cameras=(CAM,))
    td = env.reset()
    out = planner(td.clone())
    assert len(capture.calls) == 1 and capture.calls[0]["attempt"] == [0]
    forecast = capture.calls[0]["forecast"][0]
    assert forecast.shape == (16, 3, 96, 96) and forecast.is_floating_point()  # decoded, float in [0, 1]
    assert sorted(r.horizon for r in reviewer.requests) == list(H)
    current = td["observation", "image", CAM][0].numpy()
    for req in reviewer.requests:
        h = req.horizon
        prev = req.previews[CAM]
        assert prev.dtype == np.uint8 and prev.shape == (h // 4, 3, 96, 96)
        idx = [c - 1 for c in H if c <= h]
        np.testing.assert_array_equal(prev, to_uint8(forecast[idx], FKEY))
        np.testing.assert_array_equal(prev, _uint8(forecast[idx]))
        np.testing.assert_array_equal(req.current[CAM], current)
        assert req.instruction == str(td["language_instruction"][0]) and req.privileged is None
    # the previews are forecasts of the future, not copies of the current frame, and not constant
    last = next(r for r in reviewer.requests if r.horizon == 16).previews[CAM]
    assert not np.array_equal(last[-1], current) and last.std() > 1
    # the planner executes the policy's chunk (all approved: k = 16)
    torch.testing.assert_close(out[CHUNK_KEY], capture.calls[0]["chunk"], rtol=0, atol=0)
    assert out["approved_k_chunk"][0, 0].item() == 16
    # an independent re-run of the policy on the same input with the same generator state gives the
    # same forecast: what the reviewer saw is the policy's own output for this observation
    after = gen.get_state()
    gen.set_state(capture.calls[0]["gen_state"])
    again = pol(capture.calls[0]["input"].clone())
    gen.set_state(after)
    torch.testing.assert_close(again[FKEY], capture.calls[0]["forecast"], rtol=0, atol=0)
    torch.testing.assert_close(again[CHUNK_KEY], capture.calls[0]["chunk"], rtol=0, atol=0)


class ResampleReviewer(Reviewer):
    """Knows which proposal a request is about (its first preview is that proposal's frame 3):
    at step 0, attempts 0 and 1 are rejected at 4 (R, blocked 4 at every h) and attempt 2 is
    approved up to 8 (A at 4 and 8, R blocked 12 at 12 and 16: k = 8); later decisions are all A."""

    def __init__(self, capture):
        self.capture = capture

    def review(self, request):
        first = request.previews[CAM][0]
        matches = [c for c in self.capture.calls if np.array_equal(to_uint8(c["forecast"][0, 3], FKEY), first)]
        assert len(matches) == 1, "a request that matches no proposal (or several)"
        c = matches[0]
        if c["step"] != [0]:
            return ReviewAnswer("A", None, "later decision")
        if c["attempt"][0] < 2:
            return ReviewAnswer("R", 4, f"attempt {c['attempt'][0]}: rejected")
        if request.horizon <= 8:
            return ReviewAnswer("A", None, "fine up to 8")
        return ReviewAnswer("R", 12, "fails at 12")


def test_executed_actions_are_the_approved_attempts_first_k(policy, env):
    pol, gen = policy
    capture = Capture(pol, gen)
    executor = make_executor(capture, "pr", action_dim=14, reviewer=ResampleReviewer(capture), cameras=(CAM,),
                             keep_previews=True)
    S = pol.action_stride  # 8 approved policy steps = 8*S env steps
    td = env.rollout(8 * S + 1, executor, break_when_any_done=False)
    assert td.shape == (1, 8 * S + 1)
    # decision 1 at step 0: three proposals (attempts 0, 1, 2) on the same observation; decision 2 at step 8S
    assert [(c["step"][0], c["attempt"][0]) for c in capture.calls] == [(0, 0), (0, 1), (0, 2), (8 * S, 0)]
    hist = [c["input"]["history", "image", CAM] for c in capture.calls[:3]]
    assert all(torch.equal(h, hist[0]) for h in hist)
    chunks = [c["chunk"][0] for c in capture.calls]
    # resampling draws fresh noise: the three proposals differ from each other (actions and previews)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        assert (chunks[i] - chunks[j]).abs().max() > 1e-3, (i, j)
        assert not torch.equal(capture.calls[i]["forecast"], capture.calls[j]["forecast"])
    actions = td["action"][0]
    # the env received the approved (third) proposal's first 8 commands, expanded to 8S env commands
    # from the start pose, then the next decision's first
    env_cmds = [expand_commands(c["chunk"], c["input"][LAST_COMMAND_KEY], S)[0] for c in capture.calls]
    torch.testing.assert_close(actions[:8 * S], env_cmds[2][:8 * S], rtol=0, atol=0)
    torch.testing.assert_close(actions[S - 1:8 * S:S], chunks[2][:8], rtol=0, atol=0)
    torch.testing.assert_close(actions[8 * S], env_cmds[3][0], rtol=0, atol=0)
    for rejected in (0, 1):
        assert (actions[:8 * S] - env_cmds[rejected][:8 * S]).abs().max() > 1e-3
    assert td["approved_k"][0].reshape(-1).tolist() == [8] * (8 * S) + [16]
    assert td["pr", "proposals"][0, 0].item() == 3 and td["pr", "proposals"][0, 8 * S].item() == 1
    assert td["counter"][0].reshape(-1).tolist() == [*range(1, 8 * S + 1), 1]
    # nothing of the rejected proposals was executed: one physics step per env step
    assert td["next", "sim", "step"][0].reshape(-1).tolist() == list(range(1, 8 * S + 2))
    # the planner's record of the decision
    d = executor.actor.log.get(int(td["pr", "decision"][0, 0]))
    assert (d.step, d.k, d.proposals, d.aborted) == (0, 8, 3, False)
    assert [a.k for a in d.attempts] == [0, 0, 8]
    assert all(4 in a.blocked.values() for a in d.attempts[:2])  # vetoed at 4
    assert d.attempts[2].statuses == {4: "A", 8: "A", 12: "R", 16: "R"}
    for a, c in zip(d.attempts, capture.calls[:3]):
        np.testing.assert_array_equal(a.chunk, c["chunk"][0].numpy())
        np.testing.assert_array_equal(a.previews[CAM], to_uint8(c["forecast"][0, [3, 7, 11, 15]], FKEY))
    # and the simulator: replaying the approved prefix from the decision state reaches the state the
    # env reached after 8 steps; the rejected prefixes would not
    rep = SimReplayer("transfer_cube", cameras=(), max_steps=64)
    try:
        start = (td["episode_seed"][0, 0], td["sim", "state"][0, 0], td["sim", "step"][0, 0])
        reached = td["next", "sim", "state"][0, 8 * S - 1].numpy()
        rep.restore(*start)
        rep.rollout(env_cmds[2][:8 * S].double().numpy())
        np.testing.assert_allclose(rep.env._get_physics_state(), reached, rtol=0, atol=1e-9)
        for rejected in (0, 1):
            rep.restore(*start)
            rep.rollout(env_cmds[rejected][:8 * S].double().numpy())
            assert np.abs(rep.env._get_physics_state() - reached).max() > 1e-6
    finally:
        rep.close()

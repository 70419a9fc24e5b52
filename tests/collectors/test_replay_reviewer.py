"""ReplayReviewer: each predicate on a chunk built to trigger it, in transfer_cube (no cameras)."""

import copy
import re

import numpy as np
import pytest

from pact_rl.collectors.review import ReviewRequest, review_proposal
from pact_rl.envs import make_dm_env, make_env
from pact_rl.envs.registry import make_expert
from pact_rl.modules.reviewers import ReplayReviewer

TASK = "transfer_cube"
RAMP = (np.arange(1, 17) / 16)[:, None]  # action t of the chunk moves (t / 16) of the way


@pytest.fixture(scope="module")
def rv():
    r = ReplayReviewer()
    yield r
    r.close()


@pytest.fixture(scope="module")
def env():
    e = make_dm_env(TASK, cameras=(), seed=0)
    yield e
    e.close()


def privileged(env, actions):
    s = env.snapshot()
    return dict(task=TASK, variant="clean", action_mode=env.task.action_mode,
                episode_seed=env.task.episode.episode_seed, sim_state=s.physics_state.copy(),
                step=s.step_count, actions=np.asarray(actions, dtype=np.float64))


def start(env):
    return env.reset().observation["state"].copy()


def summary(labels):
    return {h: (a.status, a.blocked) for h, a in labels.items()}


def test_expert_chunk_is_approved(rv, env):
    ts = env.reset()
    expert = make_expert(env)
    for _ in range(60):
        ts = env.step(expert.act(ts))
    p = privileged(env, [expert.next_action() if i else expert.act(ts) for i in range(16)])
    labels = rv.label_prefixes(p)
    assert summary(labels) == {h: ("A", None) for h in (4, 8, 12, 16)}
    assert all(a.reason.startswith("progress") for a in labels.values())


def test_arm_table_collision_blocks_its_checkpoint(rv, env):
    q = start(env)
    drift = np.zeros(14)
    drift[8], drift[9] = 1.2, 0.3  # right shoulder and elbow drive the gripper into the table
    labels = rv.label_prefixes(privileged(env, q + RAMP * drift))
    assert summary(labels) == {4: ("A", None), 8: ("A", None), 12: ("R", 12), 16: ("R", 12)}
    assert "arm-table" in labels[12].reason and "step 10" in labels[12].reason


def test_collision_threshold_is_respected(env):
    q = start(env)
    drift = np.zeros(14)
    drift[8], drift[9] = 1.2, 0.3
    lenient = ReplayReviewer(collision_threshold=0.5)
    labels = lenient.label_prefixes(privileged(env, q + RAMP * drift))
    assert all(a.status == "A" for a in labels.values())
    lenient.close()


def test_arm_arm_collision(rv):
    e = make_dm_env(TASK, cameras=(), seed=0, action_mode="ee")
    ee = e.reset().observation["ee_pose"].copy()
    a = np.tile(ee, (16, 1))
    a[:, 0:3] = a[:, 8:11] = (0.0, 0.5, 0.25)  # both grippers to the same point
    labels = rv.label_prefixes(privileged(e, a))
    e.close()
    assert summary(labels) == {h: ("R", 4) for h in (4, 8, 12, 16)}
    assert labels[16].reason.startswith("collision: arm-arm")


def lifted(env):
    """Reset ``env`` and run its expert until the cube is lifted (stage 2), then 10 steps more."""
    ts = env.reset()
    expert = make_expert(env)
    while int(ts.observation["stage"]) < 2:
        ts = env.step(expert.act(ts))
    for _ in range(10):
        ts = env.step(expert.act(ts))
    return ts


def test_drop_after_lift(rv, env):
    ts = lifted(env)
    a = np.tile(ts.observation["state"], (16, 1))
    a[:, 13] = 1.0  # open the right gripper that holds the cube
    p = privileged(env, a)
    labels = rv.label_prefixes(p)
    assert summary(labels) == {h: ("R", 4) for h in (4, 8, 12, 16)}
    assert labels[4].reason.startswith("drop: stage fell 2 -> 0")
    no_drop = ReplayReviewer(drop_check=False).label_prefixes(p)
    assert not any(a.reason.startswith("drop") for a in no_drop.values())


def test_no_progress_is_unknown(rv, env):
    q = start(env)
    p = privileged(env, np.tile(q, (16, 1)))  # hold still
    labels = rv.label_prefixes(p)
    assert summary(labels) == {h: ("U", 4) for h in (4, 8, 12, 16)}
    assert labels[8].reason.startswith("no progress")
    assert all(a.status == "A" for a in ReplayReviewer(progress_required=False).label_prefixes(p).values())


def test_divergence_blocks_the_next_checkpoint(rv, env):
    q = start(env)
    tr = copy.deepcopy(rv.trace(privileged(env, np.tile(q, (16, 1)))))
    tr.diverged[6] = True  # as if the physics diverged at step 6
    assert [(rv.judge(tr, h).status, rv.judge(tr, h).blocked) for h in (4, 8, 12, 16)] == \
        [("U", 4), ("R", 8), ("R", 8), ("R", 8)]
    assert rv.judge(tr, 8).reason.startswith("divergence")


def test_review_matches_labels_and_review_proposal(rv, env):
    q = start(env)
    drift = np.zeros(14)
    drift[8], drift[9] = 1.2, 0.3
    p = privileged(env, q + RAMP * drift)
    labels = rv.label_prefixes(p)
    img = np.zeros((3, 8, 8), np.uint8)
    for h in (4, 8, 12, 16):
        req = ReviewRequest("x", {"top": img}, {"top": np.zeros((h // 4, 3, 8, 8), np.uint8)}, h, p)
        assert rv.review(req) == labels[h]
    pr = review_proposal(rv, instruction="x", current={"top": img}, previews={"top": np.zeros((16, 3, 8, 8), np.uint8)},
                         privileged=p)
    assert pr.k == 8 and pr.exception is None


def test_privileged_from_the_torchrl_env(rv):
    tenv = make_env(TASK, cameras=(), sim_state=True, seed=0)
    td = tenv.reset()
    q = td["observation", "state"].numpy().astype(np.float64)
    p = dict(task=TASK, variant="clean", action_mode="joint", episode_seed=td["episode_seed"],
             sim_state=td["sim", "state"], step=td["sim", "step"], actions=np.tile(q, (16, 1)))
    assert summary(rv.label_prefixes(p)) == {h: ("U", 4) for h in (4, 8, 12, 16)}
    tenv.close()


def test_bad_privileged_is_a_clear_error(rv, env):
    img = np.zeros((3, 8, 8), np.uint8)
    with pytest.raises(ValueError, match="needs request.privileged"):
        rv.review(ReviewRequest("x", {"top": img}, {"top": img[None]}, 4, None))
    p = privileged(env, np.zeros((16, 14)))
    with pytest.raises(ValueError, match=r"missing keys \['sim_state'\]"):
        rv.label_prefixes({k: v for k, v in p.items() if k != "sim_state"})
    with pytest.raises(ValueError, match=r"\[16 \* action_stride = 16, d_a\], got shape \[8, 14\]"):
        rv.label_prefixes(dict(p, actions=np.zeros((8, 14))))
    with pytest.raises(ValueError, match="collision_threshold"):
        ReplayReviewer(collision_threshold=0)
    # through review_proposal a missing snapshot is a counted fault, never a crash
    pr = review_proposal(rv, instruction="x", current={"top": img}, previews={"top": np.zeros((16, 3, 8, 8), np.uint8)})
    assert pr.k == 0 and pr.exception.startswith("invalid:") and len(pr.faults) == 4


# ---------------------------------------------------------------- baselines: judge the proposal, not the state
@pytest.fixture(scope="module")
def ee_env():
    e = make_dm_env(TASK, cameras=(), seed=0, action_mode="ee")
    yield e
    e.close()


def meet(ee, left_x=0.0, right_x=0.0):
    """An ee command that sends the two grippers towards (x, 0.5, 0.25)."""
    a = ee.copy()
    a[0:3], a[8:11] = (left_x, 0.5, 0.25), (right_x, 0.5, 0.25)
    return a


def after(env, command, steps):
    """``env`` reset, then ``command`` executed ``steps`` times; returns the start ee pose."""
    ee = env.reset().observation["ee_pose"].copy()
    for _ in range(steps):
        env.step(command(ee))
    return ee


def labels_by_baseline(p, **kw):
    out = {}
    for base in ReplayReviewer.COLLISION_BASELINES:
        r = ReplayReviewer(progress_required=False, collision_baseline=base, **kw)
        out[base] = r.label_prefixes(p), r
    return out


def test_a_contact_already_as_deep_at_the_decision_state_is_not_the_proposals(ee_env):
    """The grippers pressed together for 10 steps (~26 mm deep): repeating the command keeps the
    contact as deep. The old absolute rule vetoes it at step 1; both baselines let it through and
    the reason says what they did not count."""
    ee = after(ee_env, meet, 10)
    by = labels_by_baseline(privileged(ee_env, np.tile(meet(ee), (16, 1))))
    none, start, hold = (by[b][0] for b in ("none", "start", "hold"))
    assert summary(none) == {h: ("R", 4) for h in (4, 8, 12, 16)}
    assert re.fullmatch(r"collision: arm-arm contact \d+\.\d mm deep at step 1 \(threshold 2 mm\)", none[4].reason)
    for labels in (start, hold):
        assert summary(labels) == {h: ("A", None) for h in (4, 8, 12, 16)}
        assert re.search(r"; not counted: arm-arm contact \d+\.\d mm at step 1, \d+\.\d mm at the decision state "
                         r"\(threshold 2 mm over it\)$", labels[4].reason), labels[4].reason
    assert len(by["hold"][1]._holds) == 0  # within the threshold of step 0: no counterfactual needed


def test_an_unavoidable_contact_counts_under_start_but_not_under_hold(ee_env):
    """One step after the command to meet, the arms touch nothing yet but are closing in: any
    proposal that keeps the command, and holding it, hit ~60 mm at step 1. Only the hold
    counterfactual sees that the contact was coming whatever the proposal does."""
    ee = after(ee_env, meet, 1)
    p = privileged(ee_env, np.tile(meet(ee), (16, 1)))
    by = labels_by_baseline(p)
    start, hold = by["start"][0], by["hold"][0]
    assert summary(start) == {h: ("R", 4) for h in (4, 8, 12, 16)}
    assert re.fullmatch(r"collision: arm-arm contact (\d+\.\d) mm deep at step 1, \1 mm deeper than at the "
                        r"decision state \(0\.0 mm; threshold 2 mm\)", start[4].reason), start[4].reason
    assert summary(hold) == {h: ("A", None) for h in (4, 8, 12, 16)}
    m = re.search(r"not counted: arm-arm contact (\d+\.\d) mm at step 1, (\d+\.\d) mm holding the last command, "
                  r"0\.0 mm at the decision state", hold[4].reason)
    assert m and abs(float(m.group(1)) - float(m.group(2))) <= 2, hold[4].reason
    rv = by["hold"][1]
    assert rv.hold_trace(p).pen_arm_arm[1] > 0.02 and len(rv._holds) == 1


def test_a_contact_the_proposal_makes_is_rejected_under_every_baseline(ee_env):
    """Arms at rest 40 cm apart, no contact: a proposal that drives the grippers into each other
    is a collision whatever the baseline (holding touches nothing)."""
    ee = after(ee_env, lambda e: meet(e, -0.2, 0.2), 40)
    p = privileged(ee_env, np.tile(meet(ee), (16, 1)))
    by = labels_by_baseline(p)
    for base, (labels, rv) in by.items():
        assert summary(labels) == {h: ("R", 4) for h in (4, 8, 12, 16)}, base
        assert labels[4].reason.startswith("collision: arm-arm contact") and "at step 1" in labels[4].reason
    assert by["hold"][0][4].reason.endswith("deeper than the baseline 0.0 mm (the deeper of 0.0 mm at the decision "
                                           "state and 0.0 mm at step 1 holding the last command; threshold 2 mm)")
    # one counterfactual per decision state: another proposal from the same state reuses it
    rv = by["hold"][1]
    first = rv.hold_trace(p)
    rv.label_prefixes(dict(p, actions=np.tile(meet(ee, -0.01, 0.01), (16, 1))))
    assert len(rv._holds) == 1 and rv.hold_trace(p) is first


def test_the_hold_counterfactual_holds_the_executed_command(env):
    """In joint mode holding the actuator targets is repeating the last executed command: the
    counterfactual replay equals replaying that command."""
    ts = env.reset()
    expert = make_expert(env)
    for _ in range(30):
        a = expert.act(ts)
        ts = env.step(a)
    rv = ReplayReviewer()
    p = privileged(env, np.tile(a, (16, 1)))
    hold, repeat = rv.hold_trace(p), rv.trace(p)
    np.testing.assert_allclose(np.stack(hold.grip_pos), np.stack(repeat.grip_pos), atol=1e-9)
    np.testing.assert_allclose(np.stack(hold.grip_open), np.stack(repeat.grip_open), atol=1e-9)
    # and the replayer's env is back to mapping commands after it
    assert "before_step" not in vars(rv._replayers[(TASK, "clean", "joint", "train")][0].env.task)
    rv.close()


def test_a_drop_the_hold_counterfactual_makes_too_is_not_counted():
    """The right gripper holds the lifted cube; one step of opening it a little (0.66) leaves stage
    2 but the cube already slipping: holding that command drops it as surely as the proposal."""
    env = make_dm_env(TASK, cameras=(), seed=0)  # its first episode (the module's env has moved on)
    ts = lifted(env)
    a = ts.observation["state"].copy()
    a[13] = 0.66
    assert int(env.step(a).observation["stage"]) == 2
    p = privileged(env, np.tile(a, (16, 1)))
    start = ReplayReviewer(progress_required=False, drop_baseline="start").label_prefixes(p)
    assert summary(start) == {h: ("R", 4) for h in (4, 8, 12, 16)}
    assert re.fullmatch(r"drop: stage fell 2 -> 0 by step 3 with an object released for 3 steps, falling at "
                        r"\d\.\d\d m/s", start[4].reason)
    hold = ReplayReviewer(progress_required=False).label_prefixes(p)
    env.close()
    assert summary(hold) == {h: ("A", None) for h in (4, 8, 12, 16)}
    assert hold[4].reason.endswith("not counted: drop at step 3 of an object the hold counterfactual drops too "
                                   "(at step 3)")


def test_baseline_options_are_checked_and_recorded():
    with pytest.raises(ValueError,
                       match=r"collision_baseline: expected one of \['hold', 'start', 'none'\], got 'zero'"):
        ReplayReviewer(collision_baseline="zero")
    with pytest.raises(ValueError, match=r"drop_baseline: expected one of \['hold', 'start'\], got 'none'"):
        ReplayReviewer(drop_baseline="none")
    r = ReplayReviewer()
    assert r.config()["collision_baseline"] == "hold" and r.config()["drop_baseline"] == "hold"
    assert repr(r).endswith("collision_baseline='hold', drop_baseline='hold')")

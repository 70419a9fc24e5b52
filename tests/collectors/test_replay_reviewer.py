"""ReplayReviewer: each predicate on a chunk built to trigger it, in transfer_cube (no cameras)."""

import copy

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


def test_drop_after_lift(rv, env):
    ts = env.reset()
    expert = make_expert(env)
    while int(ts.observation["stage"]) < 2:
        ts = env.step(expert.act(ts))
    for _ in range(10):
        ts = env.step(expert.act(ts))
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

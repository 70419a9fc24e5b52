"""DAgger labels: the scripted expert's command at states someone else reached (``relabel``).

On the expert's own trajectory the labels are its actions bit for bit and nothing re-plans; from
the off-plan states a policy reaches (a late start, the descent stopped 3.5 cm high — the shipped
policy's failure — the cube pushed away; for insertion a late start, the peg or the socket pushed
away) the labels, executed, finish the task, and each re-plan names its cause; DART-level noise
(σ = 0.02 rad) triggers none on transfer_cube (insertion: see its noise test); an object off the
table ends them. An expert without ``replan`` says so.
"""

import numpy as np
import pytest

from pact_rl.envs import make_dm_env, make_expert
from pact_rl.envs.experts.aloha import GRASP_LINK_Z
from pact_rl.envs.experts.base import ScriptedExpert, Waypoint
from tests.recipe_loader import load_recipe


def _env(seed, task="transfer_cube", max_steps=400):
    return make_dm_env(task, cameras=(), seed=seed, max_steps=max_steps)


RECOVERY = load_recipe("relabel_recovery")  # the perturbations, and the run that executes the labels


def _run_relabelled(seed, perturb=None, task="transfer_cube"):
    success, _, replans = RECOVERY.run(task, seed, perturb)
    return success, replans


@pytest.mark.parametrize("task, seed", [("transfer_cube", 0), ("transfer_cube", 7), ("insertion", 3),
                                        ("insertion", 7)])
def test_labels_on_the_experts_own_trajectory_are_its_actions(task, seed):
    env = _env(seed, task)
    expert = make_expert(env)
    ts = env.reset()
    acts = []
    while not ts.last():
        acts.append(expert.act(ts))
        ts = env.step(acts[-1])
    env2 = _env(seed, task)
    relabeller = make_expert(env2)
    ts = env2.reset()
    relabeller.reset()
    labels = []
    while not ts.last():
        labels.append(relabeller.relabel(len(labels)))
        ts = env2.step(labels[-1])
    assert ts.observation["success"] and relabeller.replans == []
    np.testing.assert_array_equal(np.array(labels), np.array(acts))


OFF_PATH = ("the left arm is off its path", "the right arm is off its path")  # insertion: both arms drift


@pytest.mark.parametrize("task, perturb, reasons", [
    ("transfer_cube", RECOVERY.late_start, ("the right arm is off its path",)),
    ("transfer_cube", RECOVERY.stopped_high, ("the descent did not reach the grasp",)),
    ("transfer_cube", RECOVERY.cube_pushed, ("the cube moved",)),
    ("insertion", RECOVERY.late_start, OFF_PATH),
    ("insertion", RECOVERY.peg_pushed, ("the peg moved",)),
    ("insertion", RECOVERY.socket_pushed, ("the socket moved",)),
])
def test_labels_recover_from_off_plan_states(task, perturb, reasons):
    for seed in (1, 4):
        success, replans = _run_relabelled(seed, perturb, task)
        assert success, (seed, replans)
        assert replans and replans[0][1] in reasons, replans


def test_the_label_after_a_missed_descent_opens_and_goes_down():
    """The shipped policy's failure: its descent stops above the cube (here 5 cm) and it closes there.
    Shown those states, the expert re-plans; its label then re-opens the right gripper and heads
    down to the cube (not on with the plan: lift, closed), and executing the labels succeeds."""
    env = _env(2)
    expert = make_expert(env)
    policy = make_expert(env)  # the "policy": the plan with its descent stopped high
    ts = env.reset()
    expert.reset()
    policy.reset()
    for t in range(105):
        expert.relabel(t)
        ee = policy.target(t + 1).copy()
        ee[10] = max(ee[10], GRASP_LINK_Z + 0.05)
        ts = env.step(policy.ee_to_joint(ee))
    assert [r for _, r in expert.replans] == ["the descent did not reach the grasp"]
    grip_now = env.task.joint_state(env.physics)[0][13]
    z_now = env.task.ee_pose(env.physics)[10]
    assert grip_now < 0.5  # closed on nothing
    label = expert.relabel(105)
    assert label[13] > grip_now  # re-opening
    t = 105
    while not ts.last():
        ts = env.step(label)
        t += 1
        if env.task.ee_pose(env.physics)[10] < z_now - 0.02:
            break
        label = expert.relabel(t)
    assert env.task.ee_pose(env.physics)[10] < z_now - 0.02  # and down toward the cube
    while not ts.last():
        ts = env.step(expert.relabel(t))
        t += 1
    assert ts.observation["success"]


def test_dart_noise_triggers_no_replan():
    for seed in (0, 3):
        success, replans = _run_relabelled(seed, RECOVERY.arm_noise(0.02))
        assert success and replans == [], replans


def test_insertion_noise_triggers_no_replan_until_the_peg_falls():
    """The time-indexed insertion expert itself drops the peg under σ = 0.02 rad (it slides out of
    the right fingers: 0 of env seeds 0–9 succeed, recipes/relabel_recovery.py), so at that
    level only real drops re-plan; at σ = 0.01 (seeds where the time-indexed expert succeeds)
    nothing re-plans."""
    for seed in (0, 4):
        success, replans = _run_relabelled(seed, RECOVERY.arm_noise(0.01), "insertion")
        assert success and replans == [], (seed, replans)
    noise, below = RECOVERY.arm_noise(0.02), {}

    def perturb(t, label, env, expert, rng):  # also: how far the peg hangs below the right gripper
        below[t] = env.task.ee_pose(env.physics)[10] - env.physics.named.data.xpos["peg"][2]
        return noise(t, label, env, expert, rng)

    _, replans = _run_relabelled(0, perturb, "insertion")
    t, reason = replans[0]
    assert reason == "the peg dropped", replans
    held = GRASP_LINK_Z - 0.01  # gripper_link above the peg centre in the grasp
    assert max(below[u] for u in range(120, t - 10)) < held + 0.02  # held until then (it slides a little)
    assert below[t] > held + 0.05  # fallen out when it re-plans


@pytest.mark.parametrize("task, joint", [("transfer_cube", "box_joint"), ("insertion", "peg_joint")])
def test_labels_end_where_an_object_left_the_table(task, joint):
    env = _env(0, task)
    expert = make_expert(env)
    env.reset()
    expert.reset()
    assert expert.relabel(0) is not None
    env.physics.named.data.qpos[joint][:3] = [0.0, 1.2, 0.02]  # beyond the table's far edge
    env.physics.forward()
    assert expert.relabel(1) is None


class _NoReplan(ScriptedExpert):
    """An expert with a plan (hold the start pose) and no ``replan``."""

    def plan(self, env):
        return {side: [Waypoint(0, *self.start_pose(side), 1.0)] for side in ("left", "right")}


def test_an_expert_that_cannot_replan_says_so():
    env = _env(0)
    expert = _NoReplan(env)
    env.reset()
    expert.reset()
    with pytest.raises(NotImplementedError, match="_NoReplan \\(task 'transfer_cube'\\)"):
        expert.relabel(0)


def test_relabel_needs_the_first_state_plan():
    env = _env(0)
    env.reset()
    with pytest.raises(RuntimeError, match="reset"):
        make_expert(env).relabel(0)

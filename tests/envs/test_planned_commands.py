"""The expert's open-loop plan from a visited state (``ScriptedExpert.planned_commands``, the
``plan.action`` of DAgger rollouts): on its own trajectory the plan from step t is its actual
commands at t, t+1, ... (row 0 bit for bit, the grippers bit for bit, the arm joints to the IK's
tolerance: the plan chains its IK from its own previous solution, the expert solves from the joints
the simulator reached); after a re-plan the plan from there is what the re-planned expert then
commands when it acts, and not the labels of the states a policy that goes on deviating visits.
Computing it leaves the simulator and the expert's plan as they were."""

import numpy as np
import pytest

from pact_rl.envs import make_dm_env, make_expert
from tests.recipe_loader import load_recipe

RECOVERY = load_recipe("relabel_recovery")
S, H = 4, 16  # the shipped tiny policy's stride and horizon: a chunk spans 64 control steps
ARMS = np.r_[0:6, 7:13]
GRIPPERS = [6, 13]
IK_TOL = 1e-3  # rad; measured max 1.7e-4 (own trajectory, seed 0) and 3.9e-4 (after a re-plan, seeds 1, 2, 4)


def _expert_run(seed, task="transfer_cube"):
    env = make_dm_env(task, cameras=(), seed=seed)
    expert = make_expert(env)
    ts = env.reset()
    acts, states = [], []
    while not ts.last():
        states.append(env._get_physics_state())
        acts.append(expert.act(ts))
        ts = env.step(acts[-1])
    assert ts.observation["success"]
    return np.array(acts), states


def test_on_the_experts_own_trajectory_the_plan_is_its_future_commands():
    acts, states = _expert_run(0)
    env = make_dm_env("transfer_cube", cameras=(), seed=0)
    env.reset()
    env._set_physics_state(states[0])
    expert = make_expert(env)
    expert.reset()
    ik = env.task._ik
    worst = 0.0
    for t, state in enumerate(states):
        env._set_physics_state(state)
        label = expert.relabel(t)
        np.testing.assert_array_equal(label, acts[t])
        if t % 3:
            continue  # the plan from every third state (the relabel needs every state, in order)
        before = env._get_physics_state().copy()
        plan = expert.planned_commands(t, S * H)
        np.testing.assert_array_equal(env._get_physics_state(), before)  # the simulator untouched
        assert plan.shape == (S * H, 14)
        np.testing.assert_array_equal(plan[0], label)  # row 0: the command relabel(t) gave, bit for bit
        m = min(S * H, len(acts) - t)
        np.testing.assert_array_equal(plan[:m, GRIPPERS], acts[t:t + m, GRIPPERS])
        worst = max(worst, float(np.abs(plan[:m, ARMS] - acts[t:t + m, ARMS]).max()))
        if t % 48 == 0:  # each row reaches the plan's target pose (the IK's own tolerance)
            qpos = env.physics.data.qpos.copy()
            for k in (1, S * H // 2, S * H - 1):
                ee = expert.target(t + 1 + k)
                for side, name in enumerate(("left", "right")):
                    qpos[ik._qadr[name]] = plan[k, side * 7: side * 7 + 6]
                    pos, _ = ik.forward(qpos, name)
                    np.testing.assert_allclose(pos, ee[side * 8: side * 8 + 3], atol=1e-4)
    assert expert.replans == []
    assert 0 < worst < IK_TOL, worst  # not bit for bit (other IK seeds), within the IK's tolerance


def _relabelled(seed, perturb, steps, stop_at=None):
    """``steps`` steps executing the labels through ``perturb`` (until ``stop_at``): (labels,
    {t: plan from t} at each re-plan's t, replans)."""
    env = make_dm_env("transfer_cube", cameras=(), seed=seed)
    expert = make_expert(env)
    ts = env.reset()
    expert.reset()
    rng = np.random.default_rng(seed)
    labels, plans, t = [], {}, 0
    while not ts.last() and t < steps:
        label = expert.relabel(t)
        labels.append(label)
        if expert.replans and expert.replans[-1][0] == t:
            plans[t] = expert.planned_commands(t, S * H)
        perturbed = stop_at is None or t < stop_at
        ts = env.step(perturb(t, label, env, expert, rng) if perturbed else label)
        t += 1
    return np.array(labels), plans, list(expert.replans)


def test_after_a_replan_the_plan_is_the_replanned_experts_commands_not_the_visited_labels():
    """The "policy" holds the start pose 60 steps: the expert re-plans at ~15 (off its path) and again
    at ~45 (still off it). The plan from the first re-plan differs from the labels the policy's states
    then get (the second re-plan's, from where the arm still is); it equals, to the IK's tolerance,
    the commands the re-planned expert gives when it acts from there on (the policy stopping there)."""
    seed = 1
    labels, plans, replans = _relabelled(seed, RECOVERY.late_start, 100)
    assert [r for _, r in replans] == ["the right arm is off its path"] * 2, replans
    t_r = replans[0][0]
    plan = plans[t_r]
    pairs = S * np.arange(1, H + 1) - 1  # the chunk's pair times t + S(j+1) - 1
    assert np.abs(plan[pairs] - labels[t_r + pairs]).max() > 0.5  # the visited labels are another plan's
    own, _, own_replans = _relabelled(seed, RECOVERY.late_start, t_r + S * H, stop_at=t_r)
    assert own_replans == replans[:1]  # the expert acting from t_r on does not re-plan again
    np.testing.assert_array_equal(plan[0], own[t_r])
    np.testing.assert_array_equal(plan[:, GRIPPERS], own[t_r:t_r + S * H, GRIPPERS])
    np.testing.assert_allclose(plan[:, ARMS], own[t_r:t_r + S * H, ARMS], atol=IK_TOL, rtol=0)


def test_the_plan_needs_a_plan_and_a_length():
    env = make_dm_env("transfer_cube", cameras=(), seed=0)
    env.reset()
    expert = make_expert(env)
    with pytest.raises(RuntimeError, match="reset"):
        expert.planned_commands(0, 4)
    expert.reset()
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="n must be an int >= 1"):
            expert.planned_commands(0, bad)
    plan = expert._plan
    assert expert.planned_commands(0, 3).shape == (3, 14) and expert._plan is plan and expert._t == 0

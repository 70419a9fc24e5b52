"""DAgger rollouts with the expert's own plans (``collect_dagger(plan=True)``, the default): every
written frame holds ``plan.action`` [H, 14], the expert's open-loop commands from that frame's state
(after its re-plan there) at the policy's chunk pair times t + S(j+1) - 1, at the policy's stride
and horizon (the feature's ``info``, the ``dagger`` record); computed again here from the recorded
states they are the same bit for bit; the windows of ``action_targets="plan"`` take them.
``plan=False`` writes the rollouts without them."""

import json

import numpy as np
import pytest

from pact_rl.collectors.dagger import collect_dagger
from pact_rl.data.lerobot import open_dataset
from pact_rl.data.windows import PLAN_FEATURE, PLAN_KEY, DecodedFrameSource, WindowSampler, WindowSpec, plan_layout
from pact_rl.envs import make_dm_env, make_expert
from pact_rl.errors import UsageError
from tests.collectors.conftest import DAGGER_STEPS as STEPS  # the shared rollouts fixture

S, H = 4, 16  # the shipped tiny policy's action_stride and horizon


def test_the_plans_are_the_experts_open_loop_commands_from_each_state(rollouts):
    out, report = rollouts
    ds = open_dataset(out)
    assert plan_layout(ds) == {"action_stride": S, "horizon": H}
    assert ds.features[PLAN_FEATURE]["dtype"] == "float32" and ds.features[PLAN_FEATURE]["shape"] == [H, 14]
    meta = json.loads((out / "meta" / "pact_rl.json").read_text())
    assert meta["dagger"]["plan"] == {"feature": PLAN_FEATURE, "action_stride": S, "horizon": H}
    assert report.plan_cpu_s > 0
    cols = ds.episode_columns(0, decode_video=False)
    plans, states = cols[PLAN_FEATURE], cols["sim.state"]
    assert plans.shape == (STEPS, H, 14)
    rec = meta["episodes"][0]
    env = make_dm_env("transfer_cube", cameras=(), seed=rec["seed"])
    env.reset()
    env._set_physics_state(states[0])
    expert = make_expert(env)
    expert.reset()
    pairs = S * np.arange(1, H + 1) - 1
    for t in range(STEPS):
        env._set_physics_state(states[t])
        label = expert.relabel(t)
        np.testing.assert_array_equal(cols["action"][t], label.astype(np.float32))
        np.testing.assert_array_equal(plans[t], expert.planned_commands(t, S * H)[pairs].astype(np.float32))
    # where the expert did not re-plan after t, its labels at the states the policy visited next are
    # the same plan's targets through IK from other joints: the plan at t to the IK's tolerance
    replanned = [r for r, _ in report.episodes[0].replans]
    checked = 0
    for t in range(STEPS):
        j = pairs + t < STEPS
        if not any(t < r <= t + S * H for r in replanned) and j.any():
            np.testing.assert_allclose(plans[t, j], cols["action"][t + pairs[j]], atol=1e-3, rtol=0)
            checked += 1
    assert checked > 0


def test_plan_windows_take_the_stored_plans(rollouts):
    out, _ = rollouts
    ds = open_dataset(out)
    spec = WindowSpec(history=16, stride=S, horizon=H)
    sampler = WindowSampler(DecodedFrameSource(ds, plan=spec, decode_video=False), spec, batch_size=4,
                            action_targets="plan")
    batch = sampler.make_batch(np.array([[0, 0], [0, 10], [0, 40], [0, 47]]))
    plans = ds.episode(0, decode_video=False).get(PLAN_KEY)
    assert batch["action_from_plan"].all()
    assert (batch["target", "action"] == plans[[0, 10, 40, 47]]).all()
    with pytest.raises(ValueError, match="action stride 4 .* is 1"):
        DecodedFrameSource(ds, plan=WindowSpec(history=16, stride=1, horizon=H))


def test_without_plan_no_plans_are_written(tmp_path):
    out = tmp_path / "rollouts"
    report = collect_dagger("tiny-transfer-cube", task="transfer_cube", out=out, episodes=1, seed=2000,
                            max_steps=4, plan=False)
    ds = open_dataset(out)
    assert PLAN_FEATURE not in ds.features and plan_layout(ds) is None and report.plan_cpu_s == 0
    assert json.loads((out / "meta" / "pact_rl.json").read_text())["dagger"]["plan"] is None
    with pytest.raises(UsageError, match="plan"):
        collect_dagger("tiny-transfer-cube", task="transfer_cube", out=tmp_path / "x", episodes=1, plan="yes")
    assert not (tmp_path / "x").exists()

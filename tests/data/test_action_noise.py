"""DART-style noise-injected demonstrations: ``collect(..., action_noise=σ)`` / ``pact-rl collect
--action-noise SIGMA`` executes the expert's command plus N(0, σ²) per arm joint, records the clean
command as ``action`` and the executed one as ``sim.action``, and ``meta/pact_rl.json`` records σ."""

import json

import numpy as np
import pytest

from pact_rl.data.lerobot import open_dataset
from pact_rl.data.record import (EXECUTED_ACTION, NOISE_CHANNELS, SIM_META, collect, executed_actions,
                                 record_episode, restore_frame)
from pact_rl.envs import make_dm_env, make_expert
from pact_rl.errors import UsageError

SIGMA = 0.02  # rad
TASK, CAMS, SIZE = "transfer_cube", ("top",), 32
GRIPPERS = [6, 13]


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    root = tmp_path_factory.mktemp("noisy") / "tc"
    report = collect(TASK, out=root, episodes=2, seed=0, cameras=CAMS, image_size=SIZE, action_noise=SIGMA,
                     vcodec="libx264")
    return root, report


@pytest.fixture(scope="module")
def clean(noisy):
    """The σ = 0 recording of the env seed of the noisy dataset's episode 0."""
    root, _ = noisy
    seed = json.loads((root / SIM_META).read_text())["episodes"][0]["seed"]
    env = make_dm_env(TASK, cameras=CAMS, image_size=SIZE, seed=seed)
    try:
        columns, _, success = record_episode(env)
    finally:
        env.close()
    assert success
    return columns


def _columns(root, episode=0):
    return open_dataset(root).episode_columns(episode, decode_video=False)


def test_noisy_collection_writes_the_executed_command(noisy):
    root, report = noisy
    assert report.written == 2
    info = json.loads((root / "meta/info.json").read_text())
    assert info["features"][EXECUTED_ACTION]["dtype"] == "float64"
    assert info["features"][EXECUTED_ACTION]["shape"] == info["features"]["action"]["shape"] == [14]
    td = open_dataset(root).episode(1, decode_video=False)  # the reader's TensorDict holds it beside sim.state
    assert td["sim", "action"].shape == td["action"].shape and td["sim", "state"].shape[0] == len(td)


def test_the_label_is_the_clean_expert_command(noisy, clean):
    root, _ = noisy
    ds = open_dataset(root)
    cols = ds.episode_columns(0, decode_video=False)
    # step 0: the same state as the clean run, so the same command
    np.testing.assert_array_equal(cols["action"][0], clean["action"][0].astype(np.float32))
    assert not np.array_equal(executed_actions(cols)[0], cols["action"][0].astype(np.float64))
    # every step: the expert's plan at that control step, through IK from the recorded (perturbed) joints
    env, _ = restore_frame(ds, 0, 0)
    try:
        expert = make_expert(env)
        expert.reset()  # plans from the episode's first state, as during the recording
        for t in (0, 37, 90, 150, len(cols["action"]) - 1):
            restore_frame(ds, 0, t, env=env)
            want = expert.ee_to_joint(expert.target(t + 1))
            np.testing.assert_allclose(cols["action"][t], want, atol=1e-6, err_msg=f"frame {t}")
    finally:
        env.close()


def test_the_executed_command_is_the_label_plus_noise_of_about_sigma(noisy):
    root, _ = noisy
    eps = np.concatenate([executed_actions(c) - c["action"].astype(np.float64)
                          for c in (_columns(root, 0), _columns(root, 1))])
    arm = eps[:, NOISE_CHANNELS]
    assert 0.85 * SIGMA < arm.std() < 1.15 * SIGMA, arm.std()
    assert abs(arm.mean()) < 0.1 * SIGMA
    assert np.abs(arm.std(0) - SIGMA).max() < 0.35 * SIGMA  # every arm joint is perturbed
    assert np.abs(eps[:, GRIPPERS]).max() < 1e-6  # the grippers stay clean (float32 rounding of the label)


def test_the_states_diverge_from_the_clean_run(noisy, clean):
    root, _ = noisy
    cols = _columns(root, 0)
    np.testing.assert_array_equal(cols["observation.state"][0], clean["observation.state"][0].astype(np.float32))
    n = min(len(cols["observation.state"]), len(clean["observation.state"]))
    dev = np.abs(cols["observation.state"][:n] - clean["observation.state"][:n])[:, NOISE_CHANNELS]
    assert dev.mean() > 1e-3, dev.mean()


def test_replay_of_the_executed_commands_reproduces_the_recorded_states(noisy):
    root, _ = noisy
    ds = open_dataset(root)
    cols = ds.episode_columns(0, decode_video=False)
    executed = executed_actions(cols)
    env, ts = restore_frame(ds, 0, 40)
    try:
        for k in range(40, 60):
            ts = env.step(executed[k])
        np.testing.assert_allclose(env._get_physics_state(), cols["sim.state"][60], rtol=0, atol=1e-9)
        np.testing.assert_allclose(ts.observation["state"], cols["observation.state"][60], atol=1e-6)
        # the labels are not what ran: replaying them leaves the recorded states
        env, ts = restore_frame(ds, 0, 40, env=env)
        for k in range(40, 60):
            ts = env.step(cols["action"][k].astype(np.float64))
        assert np.abs(ts.observation["state"] - cols["observation.state"][60]).max() > 1e-3
    finally:
        env.close()


def test_the_metadata_records_sigma(noisy, capsys):
    from pact_rl.cli import main

    root, _ = noisy
    meta = json.loads((root / SIM_META).read_text())
    assert meta["env"]["action_noise"] == SIGMA and meta["env"]["noise_seed"] == 0
    assert meta["env"]["task"] == TASK and [e["episode_index"] for e in meta["episodes"]] == [0, 1]
    assert main(["dataset", "info", str(root)]) == 0
    out = capsys.readouterr().out
    assert f"action noise σ={SIGMA:g} rad" in out and "sim.action" in out
    assert main(["dataset", "info", str(root), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["env"]["action_noise"] == SIGMA


def test_a_policy_trained_on_a_noisy_dataset_evaluates_on_its_task(noisy, tmp_path):
    """Training copies the env record into the policy's record; evaluation's task check reads its task."""
    from pact_rl.collectors.evaluate import check_task

    root, _ = noisy
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    env = json.loads((root / SIM_META).read_text())["env"]
    (ckpt / "policy.json").write_text(json.dumps({"dataset": {"root": str(root), "env": env}}))
    assert check_task(TASK, ckpt) == TASK


def test_the_cli_records_the_same_dataset_from_the_same_seeds(noisy, tmp_path, capsys):
    from pact_rl.cli import main

    root, _ = noisy
    out = tmp_path / "again"
    assert main(["collect", "--task", TASK, "--episodes", "2", "--seed", "0", "--cameras", *CAMS,
                 "--image-size", str(SIZE), "--action-noise", str(SIGMA), "--out", str(out)]) == 0
    assert f"with action noise σ={SIGMA:g} rad" in capsys.readouterr().out
    assert json.loads((out / SIM_META).read_text()) == json.loads((root / SIM_META).read_text())
    for e in (0, 1):
        a, b = _columns(root, e), _columns(out, e)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"episode {e}: {k}")


def test_another_noise_seed_draws_other_noise(noisy):
    root, _ = noisy
    cols = _columns(root, 0)
    env = make_dm_env(TASK, cameras=CAMS, image_size=SIZE, seed=0)
    try:
        other, _, _ = record_episode(env, action_noise=SIGMA, noise_seed=1)
    finally:
        env.close()
    np.testing.assert_array_equal(other["action"][0].astype(np.float32), cols["action"][0])
    assert not np.allclose(other[EXECUTED_ACTION][0], cols[EXECUTED_ACTION][0])


@pytest.mark.parametrize("sigma", [-0.01, float("nan"), float("inf"), "0.02", True, None])
def test_collect_refuses_a_bad_sigma_before_writing(sigma, tmp_path):
    with pytest.raises(UsageError, match=r"^action_noise: expected a standard deviation >= 0 in radians, got "):
        collect(TASK, out=tmp_path / "d", episodes=1, cameras=CAMS, image_size=SIZE, action_noise=sigma)
    assert not (tmp_path / "d").exists()


def test_collect_refuses_noise_in_ee_mode_and_a_bad_noise_seed(tmp_path):
    with pytest.raises(UsageError, match=r"^action_noise: expected 0 with action_mode 'ee'"):
        collect(TASK, out=tmp_path / "d", episodes=1, action_mode="ee", cameras=CAMS, image_size=SIZE,
                action_noise=SIGMA)
    with pytest.raises(UsageError, match=r"^noise_seed: expected an integer >= 0, got -1$"):
        collect(TASK, out=tmp_path / "d", episodes=1, cameras=CAMS, image_size=SIZE, action_noise=SIGMA,
                noise_seed=-1)
    assert not (tmp_path / "d").exists()

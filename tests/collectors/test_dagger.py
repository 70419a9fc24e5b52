"""One DAgger round's data (``collect_dagger``) and the rounds' plan (``recipes/dagger.py``).

The rollouts are the shipped policy's (a short episode); the labels must be the scripted expert's
commands at the visited states — where it did not re-plan, its plan from the episode's first state
through IK from the visited joints, computed here independently — the executed commands the
policy's, and the dataset must replay its own states exactly.
"""

import json

import numpy as np
import pytest

from pact_rl.collectors.dagger import collect_dagger
from pact_rl.data.lerobot import open_dataset
from pact_rl.data.record import executed_actions, restore_frame
from pact_rl.envs import make_dm_env, make_expert
from pact_rl.errors import OutputExistsError, UsageError
from tests.collectors.conftest import DAGGER_STEPS as STEPS  # the shared rollouts fixture
from tests.recipe_loader import load_recipe


def test_labels_are_the_experts_commands_at_the_visited_states(rollouts):
    out, report = rollouts
    ds = open_dataset(out)
    assert ds.num_episodes == 1 and len(report.episodes) == 1
    cols = ds.episode_columns(0, decode_video=False)
    states = cols["sim.state"]
    assert len(states) == STEPS == report.episodes[0].frames
    meta = json.loads((out / "meta" / "pact_rl.json").read_text())
    rec = meta["episodes"][0]
    assert meta["dagger"]["policy"] == "tiny-transfer-cube" and meta["dagger"]["episodes"][0]["seed"] == 2000
    replanned = {t for t, _ in report.episodes[0].replans}
    # the expert, planned at the episode's first state, asked at every visited state
    env = make_dm_env("transfer_cube", cameras=(), seed=rec["seed"])
    env.reset()
    assert env.task.episode.episode_seed == rec["episode_seed"]
    env._set_physics_state(states[0])
    expert = make_expert(env)
    expert.reset()
    first_replan = min(replanned, default=STEPS)
    for t in range(first_replan):
        env._set_physics_state(states[t])
        expected = expert.ee_to_joint(expert.target(t + 1))
        np.testing.assert_array_equal(cols["action"][t], expected.astype(np.float32))
    # what ran was the policy's, not the label
    executed = executed_actions(cols)
    assert np.abs(executed - cols["action"]).max() > 1e-3


def test_rollouts_replay_their_own_states(rollouts):
    out, _ = rollouts
    ds = open_dataset(out)
    cols = ds.episode_columns(0, decode_video=False)
    env, _ = restore_frame(ds, 0, 0)
    for t, a in enumerate(executed_actions(cols)[:-1]):
        env.step(a)
        np.testing.assert_allclose(env._get_physics_state(), cols["sim.state"][t + 1], atol=1e-9)


def test_dataset_info_says_whose_rollouts_they_are(rollouts, capsys):
    from pact_rl.cli import main

    out, report = rollouts
    assert main(["dataset", "info", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "dagger:   rollouts of tiny-transfer-cube (Full, 1 episodes" in printed
    assert f"{report.successes} successes" in printed


def test_bad_input_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(UsageError, match="episodes"):
        collect_dagger("tiny-transfer-cube", task="transfer_cube", out=tmp_path / "a", episodes=0)
    assert not (tmp_path / "a").exists()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "keep.txt").write_text("mine")
    with pytest.raises(OutputExistsError):
        collect_dagger("tiny-transfer-cube", task="transfer_cube", out=tmp_path / "b", episodes=1)
    assert (tmp_path / "b" / "keep.txt").read_text() == "mine"


# ------------------------------------------------------------------ recipes/dagger.py: the rounds
def _args(tmp_path, *extra):
    dg = load_recipe("dagger")
    a = dg.build_parser().parse_args(["--demos", "data/tc", "--codec", "c/codec", "--policy", "p0", "--out",
                                      str(tmp_path), "--rounds", "2", "--episodes", "5", "--windows", "64", *extra])
    dg.check_args(a)
    return dg, a


def _finish_training(run, step=2):
    (run / "checkpoints" / f"step-{step:08d}" / "policy").mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"runs": [{"finished": True}]}))


def test_the_plan_follows_what_is_on_disk(tmp_path):
    dg, a = _args(tmp_path, "--eval-start", "--set", "optim.lr=0.0002")
    steps = dg.plan(a)
    assert [w for w, _ in steps] == ["round 0: evaluate the given policy", "round 1: roll out and label",
                                     "round 1: train", "round 1: evaluate"]
    assert steps[-1][1] is None  # known once round 1 is trained
    roll_cmd, train_cmd = steps[1][1], steps[2][1]
    assert roll_cmd[-6:] == ["p0", "transfer_cube", str(tmp_path / "round1" / "rollouts"), "5", "2000", "400"]
    assert train_cmd[train_cmd.index("--init") + 1] == "p0" and "--resume" not in train_cmd
    assert train_cmd[train_cmd.index("--max-steps") + 1] == "2" and "optim.lr=0.0002" in train_cmd
    # round 1 rolled out and half trained: resume it
    (tmp_path / "round1" / "rollouts" / "meta").mkdir(parents=True)
    (tmp_path / "round1" / "rollouts" / "meta" / "info.json").write_text("{}")
    (tmp_path / "round1" / "train" / "checkpoints" / "step-00000001" / "policy").mkdir(parents=True)
    steps = dg.plan(a)
    assert [w for w, _ in steps][1:] == ["round 1: train", "round 1: evaluate"] and "--resume" in steps[1][1]
    # round 1 trained: evaluate it, then round 2 starts from its last checkpoint on both rounds' rollouts
    _finish_training(tmp_path / "round1" / "train")
    steps = dg.plan(a)
    p1 = str(tmp_path / "round1" / "train" / "checkpoints" / "step-00000002" / "policy")
    assert [w for w, _ in steps][1:] == ["round 1: evaluate", "round 2: roll out and label", "round 2: train",
                                         "round 2: evaluate"]
    assert steps[1][1][steps[1][1].index("--proposer-option") + 1] == f"checkpoint={p1}"
    assert steps[2][1][-6:-3] == [p1, "transfer_cube", str(tmp_path / "round2" / "rollouts")]
    assert steps[2][1][-2] == "2005"  # the next round's seeds follow on
    train2 = steps[3][1]
    assert train2[train2.index("--init") + 1] == p1
    assert [train2[i + 1] for i, x in enumerate(train2) if x == "--extra-root"] == [
        str(tmp_path / "round1" / "rollouts"), str(tmp_path / "round2" / "rollouts")]


def test_the_control_fine_tunes_on_the_demos_alone_for_all_the_rounds_windows(tmp_path):
    dg, a = _args(tmp_path, "--control", "--set", "optim.lr=0.0002")
    assert [w for w, _ in dg.plan(a)][-2:] == ["control: train on the demos alone", "control: evaluate"]
    for r in (1, 2):  # both rounds done
        (tmp_path / f"round{r}" / "rollouts" / "meta").mkdir(parents=True)
        (tmp_path / f"round{r}" / "rollouts" / "meta" / "info.json").write_text("{}")
        _finish_training(tmp_path / f"round{r}" / "train")
        (tmp_path / f"round{r}" / "eval_val").mkdir()
        (tmp_path / f"round{r}" / "eval_val" / "eval_info.json").write_text("{}")
    steps = dg.plan(a)
    assert [w for w, _ in steps] == ["control: train on the demos alone", "control: evaluate"]
    train = steps[0][1]
    assert train[train.index("--init") + 1] == "p0" and "--extra-root" not in train  # the given policy, demos only
    assert train[train.index("--max-steps") + 1] == "4" and "optim.lr=0.0002" in train  # 2 rounds x 64 / 32
    assert train[train.index("--out") + 1] == str(tmp_path / "control" / "train") and "--resume" not in train
    (tmp_path / "control" / "train" / "checkpoints" / "step-00000001" / "policy").mkdir(parents=True)
    assert "--resume" in dg.plan(a)[0][1]  # stopped early: resumed
    _finish_training(tmp_path / "control" / "train", step=4)
    (ev,) = dg.plan(a)
    assert ev[0] == "control: evaluate" and ev[1][ev[1].index("--out") + 1] == str(tmp_path / "control" / "eval_val")
    assert f"checkpoint={tmp_path / 'control' / 'train' / 'checkpoints' / 'step-00000004' / 'policy'}" in ev[1]
    (tmp_path / "control" / "eval_val").mkdir()
    (tmp_path / "control" / "eval_val" / "eval_info.json").write_text("{}")
    assert dg.plan(a) == []
    table = dg.table_command(a)
    assert table[-4:-2] == ["--label", "demos_only"] and str(tmp_path / "control" / "eval_val") in table


def test_dry_run_prints_and_runs_nothing(tmp_path, capsys):
    dg, _ = _args(tmp_path)
    assert dg.main(["--demos", "d", "--codec", "c", "--policy", "p0", "--out", str(tmp_path), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "round 1: roll out and label" in printed and "round 1: train" in printed
    assert not any(tmp_path.iterdir())


def test_a_step_that_leaves_its_output_incomplete_stops_the_loop(tmp_path, monkeypatch):
    dg, _ = _args(tmp_path)
    ran = []
    monkeypatch.setattr(dg.subprocess, "run", lambda cmd, check: ran.append(cmd))
    with pytest.raises(SystemExit, match="still incomplete"):
        dg.main(["--demos", "d", "--codec", "c", "--policy", "p0", "--out", str(tmp_path)])
    assert len(ran) == 1


@pytest.mark.parametrize("flag, value", [("--rounds", "0"), ("--episodes", "0"), ("--windows", "8"),
                                         ("--seed", "-1")])
def test_bad_flags_name_themselves(tmp_path, flag, value):
    dg = load_recipe("dagger")
    with pytest.raises(SystemExit, match=flag):
        dg.main(["--demos", "d", "--codec", "c", "--policy", "p0", "--out", str(tmp_path), flag, value])


def test_replan_summary_groups_episodes_by_where_they_first_left_the_plan():
    from pact_rl.collectors.dagger import is_task_cause, replan_summary

    record = {"episodes": [
        {"success": False, "replans": [[7, "the right arm is off its path"], [89, "the descent did not reach the grasp"],
                                       [240, "the left closed without the cube"]]},
        {"success": False, "replans": [[94, "the cube is held already"], [238, "the left closed without the cube"]]},
        {"success": False, "replans": [[10, "the left arm is off its path"]]},
        {"success": True, "replans": [[89, "the descent did not reach the grasp"]]},
        {"success": True, "replans": []},
    ]}
    s = replan_summary(record)
    assert (s["episodes"], s["successes"]) == (5, 2)
    assert s["failures_by_cause"] == {"none": 1, "the descent did not reach the grasp": 1,
                                      "the left closed without the cube": 1}
    assert s["successes_by_cause"] == {"none": 1, "the descent did not reach the grasp": 1}
    assert s["replans"]["the left closed without the cube"] == 2 and sum(s["replans"].values()) == 7
    assert list(s["replans"])[0] == "the descent did not reach the grasp"  # most frequent first, ties by name
    assert not is_task_cause("the right arm is off its path") and is_task_cause("the cube dropped")
    assert replan_summary({}) == {"episodes": 0, "successes": 0, "replans": {}, "failures_by_cause": {},
                                  "successes_by_cause": {}}

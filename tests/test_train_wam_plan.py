"""``data.dagger_targets`` of recipes/train_wam.py: "visited" by default, "plan" from ``--set``; with
"plan" an extra root holding the expert's plans (``plan.action``) trains its windows on them, the
action normalizer is fitted on the same targets, run.json says which roots had plans, and a resume
must keep the setting; plans at another action stride than the run's are refused before anything
is built, naming both; "plan" without any plans warns. The dataset with plans is the test recording
with a synthetic plan column (rows = the labels at the pair times + 0.5, so its stats differ)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pact_rl.data.windows import PLAN_FEATURE
from tests.test_train_wam import _args, setup, train_wam  # noqa: F401  (fixtures)

S, H = 4, 16  # the tiny preset's action stride, the flow's horizon


def _with_plans(src: Path, dest: Path, stride: int = S) -> Path:
    """``src``'s episodes again, with a plan per frame: row j = action[min(t + S(j+1) - 1, T-1)] + 0.5."""
    import shutil

    from pact_rl.data.lerobot import IMAGE_PREFIX, LeRobotWriter, open_dataset

    ds = open_dataset(src)
    features = {k: dict(v) for k, v in ds.features.items()
                if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    for f in features.values():
        f.pop("info", None)
    features[PLAN_FEATURE] = {"dtype": "float32", "shape": [H, 14], "names": None,
                              "info": {"action_stride": stride, "horizon": H}}
    writer = LeRobotWriter(dest, fps=ds.fps, features=features, vcodec="libx264")
    for e in range(ds.num_episodes):
        cols = ds.episode_columns(e, decode_video=True)
        n = len(cols["action"])
        rows = np.minimum(np.arange(n)[:, None] + stride * np.arange(1, H + 1) - 1, n - 1)
        cols[PLAN_FEATURE] = cols["action"][rows] + 0.5
        videos = {k: cols.pop(k) for k in ds.video_keys}
        task = str(cols["task"][0])
        writer.add_episode({k: cols[k] for k in features if k not in videos}, videos, task)
    writer.finalize()
    shutil.copy(Path(src) / "meta" / "pact_rl.json", Path(dest) / "meta" / "pact_rl.json")
    assert all(k.startswith(IMAGE_PREFIX) for k in ds.video_keys)
    return dest


def test_dagger_targets_config(train_wam):
    base = ["--root", "r", "--codec", "c"]
    assert train_wam.parse_config(base)[0].data.dagger_targets == "visited"
    assert train_wam.parse_config(base + ["--set", "data.dagger_targets=plan"])[0].data.dagger_targets == "plan"
    with pytest.raises(ValueError, match="data.dagger_targets: expected one of 'visited', 'plan', got 'expert'"):
        train_wam.parse_config(base + ["--set", "data.dagger_targets=expert"])


def test_plans_at_another_stride_are_refused_and_no_plans_warn(train_wam, setup, tmp_path):
    other = _with_plans(setup / "ds", tmp_path / "stride2", stride=2)
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=r"data.extra_roots\[0\]: the expert's plans in .*stride2 \(plan.action\) "
                                         r"are at action stride 2 .* \(model.action_stride\) is 4"):
        train_wam.cli(_args(setup, out, "--max-steps", "1", "--extra-root", str(other),
                            "--set", "data.dagger_targets=plan"))
    assert not out.exists()
    # the default takes the per-frame labels whatever the plans' stride: no refusal (checked up to --resume)
    with pytest.raises(FileNotFoundError, match="--resume: no checkpoint"):
        train_wam.cli(_args(setup, out, "--max-steps", "1", "--extra-root", str(other), "--resume"))
    with pytest.warns(UserWarning, match="data.dagger_targets='plan', but no dataset holds the expert's plans"), \
            pytest.raises(FileNotFoundError, match="--resume: no checkpoint"):
        train_wam.cli(_args(setup, out, "--max-steps", "1", "--set", "data.dagger_targets=plan", "--resume"))


def test_plan_targets_train_and_fit_the_normalizer(train_wam, setup, tmp_path):
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.data.normalizers import Normalizer
    from pact_rl.training import portable_path

    extra = _with_plans(setup / "ds", tmp_path / "plans")
    out = tmp_path / "run"
    res = train_wam.cli(_args(setup, out, "--max-steps", "2", "--extra-root", str(extra),
                              "--set", "data.dagger_targets=plan"))
    assert res["step"] == 2 and res["train"]["loss"] > 0
    record = json.loads((out / "run.json").read_text())["runs"][0]
    assert record["dataset"]["dagger_targets"] == {"mode": "plan", "roots_with_plans": [portable_path(extra)]}
    assert record["config"]["data"]["dagger_targets"] == "plan"
    # the normalizer: data.root's train labels once each, the plans' rows 1/H each
    main_ds, plan_ds = open_dataset(setup / "ds"), open_dataset(extra)
    train = record["dataset"]["train_episode_indices"]
    labels = torch.cat([main_ds.episode(e, decode_video=False).get("action") for e in train]).double()
    plans = torch.cat([plan_ds.episode(e, decode_video=False).get(("plan", "action"))
                       for e in range(plan_ds.num_episodes)]).double().reshape(-1, 14)
    weights = torch.cat([torch.ones(len(labels)), torch.full((len(plans),), 1 / H, dtype=torch.float64)])
    values = torch.cat([labels, plans])
    mean = (weights[:, None] * values).sum(0) / weights.sum()
    saved = Normalizer.load(Path(res["checkpoint"]) / "policy" / "normalizers" / "action.json").stats["mean"]
    assert torch.allclose(saved, mean, atol=1e-9)
    assert not torch.allclose(saved, torch.cat([labels, torch.cat(  # not the per-frame labels' mean
        [plan_ds.episode(e, decode_video=False).get("action") for e in range(plan_ds.num_episodes)]).double()]).mean(0),
        atol=1e-3)
    with pytest.raises(ValueError, match="data.dagger_targets: the run .* was started with 'plan'"):
        train_wam.cli(_args(setup, out, "--max-steps", "3", "--extra-root", str(extra), "--resume"))

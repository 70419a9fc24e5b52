"""recipes/reproduce_policy.sh under DRY_RUN=1: for transfer_cube and for a second task (insertion),
every command it would run parses against its recipe's config (a misspelt --set key fails here, not
hours into a run), the codec of another task is the shipped one fine-tuned on that task's demos,
and every evaluation runs the task trained on. The runs themselves (hours) are not run here."""

import os
import shlex
import subprocess
from pathlib import Path

import pytest

from tests.recipe_loader import load_recipe

ROOT = Path(__file__).resolve().parents[1]


def dry_run(tmp_path, **env) -> list[list[str]]:
    out = subprocess.run(["bash", str(ROOT / "recipes" / "reproduce_policy.sh")], capture_output=True, text=True,
                         env={**os.environ, "DRY_RUN": "1", "OUT": str(tmp_path / "run"), **env}, cwd=ROOT,
                         timeout=60, check=True).stdout
    return [shlex.split(line[2:]) for line in out.splitlines() if line.startswith("+ ")
            and not line.startswith("+ python -c")]


def by_tool(cmds):
    return {tuple(c[:2]) if c[0] == "python" else (c[0], c[1]): c for c in cmds}


@pytest.mark.parametrize("task, demos, data", [("transfer_cube", "200", "data/tc200"),
                                                ("insertion", "50", "data/insertion50")])
def test_commands_parse_and_run_the_task(tmp_path, task, demos, data):
    cmds = dry_run(tmp_path, TASK=task, DEMOS=demos, WINDOWS="20000")
    tools = by_tool(cmds)
    train_wam = load_recipe("train_wam")
    cfg, resume = train_wam.parse_config(tools[("python", "recipes/train_wam.py")][2:])
    assert cfg.data.root == data and cfg.train.max_steps * cfg.train.batch_size == 20000 and not resume
    evals = [c for c in cmds if c[:2] == ["pact-rl", "evaluate"]]
    assert evals and all(c[c.index("--task") + 1] == task for c in evals)
    assert {c[c.index("--seed") + 1] for c in evals} == {"500", "0"}  # validation curve, then the report seeds
    if task == "transfer_cube":
        assert cfg.model.codec == "runs/codec_tc50/codec"
        assert ("python", "recipes/train_codec.py") not in tools
    else:
        train_codec = load_recipe("train_codec")
        codec_cfg, _ = train_codec.parse_config(tools[("python", "recipes/train_codec.py")][2:])
        assert codec_cfg.data.root == data and codec_cfg.data.cameras == ["top"]
        assert codec_cfg.codec.init == "runs/codec_tc50/codec"  # the shipped codec, fine-tuned on the task
        assert cfg.model.codec == f"runs/codec_{task}{demos}/codec"
    collect = tools.get(("pact-rl", "collect"))
    if collect is not None:  # skipped where the demos exist already
        assert collect[collect.index("--task") + 1] == task and collect[collect.index("--out") + 1] == data

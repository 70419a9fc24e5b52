"""Issue 18's target as a test: the tiny joint model at action_stride 4, trained from scratch on the 50
transfer_cube demos for 60 minutes (``recipes/reproduce_stride.sh``), succeeds on at least 90% of env
seeds 0-49 under Full with a 400-step budget. About 1.5 h on a 2-core CPU with nothing else running:
slow, out of CI (``./dev test -m slow -k stride_target``)."""

import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_stride_4_from_scratch_reaches_the_target(tmp_path):
    out = tmp_path / "wam_s4"
    env = {**os.environ, "S": "4", "MINUTES": "60", "OUT": str(out)}
    subprocess.run(["bash", str(ROOT / "recipes" / "reproduce_stride.sh")], cwd=ROOT, env=env, check=True)
    evals = sorted((out / "eval").glob("step-*/eval_info.json"))
    assert evals, "no checkpoint was evaluated"
    last = json.loads(evals[-1].read_text())
    assert last["action_stride"] == 4 and last["config"]["max_steps"] == 400
    assert last["aggregate"]["success_rate"] >= 0.9, last["aggregate"]

"""The pact-rl command line: subcommands, the experts table/JSON record and the demo outputs."""

import json
import subprocess
import sys

import pytest

from pact_rl.cli import main
from pact_rl.envs.experts.evaluate import wilson_interval


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "pact_rl.cli", "--help"], capture_output=True,
                         text=True, check=True).stdout
    for sub in ("demo", "experts", "collect", "dataset", "tasks", "evaluate", "diagnose-review", "pretrained",
                "train-codec", "train-wam", "train-reviewer"):
        assert sub in out


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_experts_json(tmp_path, capsys):
    path = tmp_path / "r.json"
    assert main(["experts", "--task", "transfer_cube", "--episodes", "2", "--seed", "3",
                 "--json", str(path), "--quiet"]) == 0
    record = json.loads(path.read_text())
    assert set(record) == {"task", "variant", "action_mode", "episodes", "successes",
                           "success_rate", "seeds"}
    assert record["seeds"] == [3, 4] and record["episodes"] == 2
    assert record["success_rate"] == record["successes"] / 2
    assert "95% Wilson" in capsys.readouterr().out


def test_experts_rejects_unknown_task(capsys):
    with pytest.raises(SystemExit):
        main(["experts", "--task", "nope"])
    assert "transfer_cube" in capsys.readouterr().err

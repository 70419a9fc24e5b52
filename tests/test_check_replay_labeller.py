"""recipes/check_replay_labeller.py: the replay labeller rejects at most 1% of the scripted expert's
own prefixes (one episode per task at the shipped stride S = 4), the criteria are read off the
reasons, and the JSON holds what the docstring says."""

import json

import pytest

from pact_rl.modules.reviewers import ReplayReviewer

from tests.recipe_loader import load_recipe


@pytest.fixture(scope="module")
def recipe():
    return load_recipe("check_replay_labeller")


def test_criteria_are_read_off_the_reasons(recipe):
    assert recipe.criterion("collision: arm-arm contact 9.3 mm deep at step 3 (threshold 2 mm)") == "collision arm-arm"
    assert recipe.criterion("collision: arm-table contact 2.3 mm deep at step 2, 2.3 mm deeper than the baseline "
                            "0.0 mm (...)") == "collision arm-table"
    assert recipe.criterion("drop: stage fell 2 -> 0 by step 3 with an object released for 3 steps, "
                            "falling at 0.23 m/s") == "drop"
    assert recipe.criterion("no progress: no stage increase, approach, carried motion or gripper actuation "
                            "in 16 safe steps") == "no progress"
    assert recipe.criterion("divergence: the physics diverged at step 6") == "divergence"
    assert recipe.criterion("something else") == "other"
    # the rules are the reviewer's options
    for rule in recipe.RULES.values():
        ReplayReviewer(**rule).close()


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_the_expert_s_prefixes_are_rejected_at_most_1_percent(recipe, task, tmp_path, capsys):
    out = tmp_path / "check.json"
    result = recipe.main(["--task", task, "--episodes", "1", "--seed", "0", "--json", str(out), "--quiet"])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["expert"]["successes"] == 1
    s = result["rules"]["hold"]
    decisions = result["expert"]["decisions"]
    assert decisions >= 4 and s["prefixes"] == 4 * decisions  # a decision every 64 env steps, four prefixes each
    assert s["rejected"] <= 0.01 * s["prefixes"], s["examples"]
    assert set(s["criteria"]) >= set(recipe.CRITERIA) and set(s["per_h"]) == {"4", "8", "12", "16"}
    assert s["labeller"]["config"]["collision_baseline"] == "hold"
    assert f"{task}: 1 expert episodes from seed 0 (1 successes), S = 4" in capsys.readouterr().out


def test_bad_arguments_are_refused(recipe):
    with pytest.raises(SystemExit):
        recipe.main(["--task", "transfer_cube", "--stride", "0", "--quiet"])
    with pytest.raises(ValueError, match=r"rules: expected some of \['hold', 'start', 'none'\]"):
        recipe.check("transfer_cube", episodes=1, rules=("zero",))

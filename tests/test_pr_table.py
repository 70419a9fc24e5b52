"""recipes/pr_table.py: every row on the same seeds, the paper's columns, rows read back instead of
run again, a row taken from an existing run only when it is the same run."""

import json

import pytest

from tests.recipe_loader import load_recipe

SMALL = ["--set", "eval.episodes=2", "--set", "eval.workers=1", "--set", "eval.max_steps=16",
         "--set", "eval.image_size=32", "--set", "eval.progress=false", "--set", "proposer.name=scripted",
         "--set", 'proposer.options={"noise": 0.02}']


@pytest.fixture(scope="module")
def reviewer_dir(tmp_path_factory):
    from pact_rl.modules.learned_reviewer import Calibration, ReviewerNet, ReviewerNetConfig, save_reviewer

    net = ReviewerNet(ReviewerNetConfig(image_size=32, channels=(8, 16), width=32))
    return save_reviewer(tmp_path_factory.mktemp("rev") / "reviewer", net,
                         Calibration(approve_threshold=0.0), inputs="previews")  # approves everything


def test_pr_table_rows_columns_and_reuse(tmp_path, reviewer_dir):
    pt = load_recipe("pr_table")
    out = tmp_path / "table"
    argv = ["--out", str(out), *SMALL, "--set", f'rows.pr_learned.options={{"checkpoint": "{reviewer_dir}"}}',
            "--rows", "full,pr_learned,pr_replay"]
    table = pt.main(argv)
    rows = {r["row"]: r for r in table["rows"]}
    assert set(rows) == {"full", "pr_learned", "pr_replay"}  # fixed12/fixed6 were not selected nor run
    assert table["seeds"] == [0, 1]
    for r in rows.values():
        assert r["episodes"] == 2 and 0 <= r["success_rate"] <= 1
        assert r["wilson_95"][0] <= r["success_rate"] <= r["wilson_95"][1]
        for k in ("mean_approved_horizon", "proposals_per_decision", "retry_exhausted", "exception_terminations",
                  "proposal_latency_s", "review_latency_s", "veto_reasons_of_aborts"):
            assert k in r
    assert rows["full"]["mean_approved_horizon"] == 16 and rows["full"]["reviewer"] is None
    # the always-approving learned reviewer: every decision executes 16 steps on one proposal
    assert rows["pr_learned"]["mean_approved_horizon"] == 16 and rows["pr_learned"]["proposals_per_decision"] == 1
    assert rows["pr_learned"]["reviewer"]["class"] == "LearnedReviewer" and not rows["pr_learned"]["privileged"]
    assert rows["pr_replay"]["privileged"]
    md = (out / "table.md").read_text()
    assert md.startswith("| protocol | success | 95% Wilson | mean k |") and "PR, learned reviewer" in md
    assert "upper bound" in md
    assert (out / "table.png").stat().st_size > 5000
    assert json.loads((out / "table.json").read_text())["rows"] == table["rows"]

    # a second call reads the stored rows back instead of running them again
    stamp = (out / "full" / "eval_info.json").stat().st_mtime_ns
    again = pt.main(["--out", str(out), *SMALL, "--set", f'rows.pr_learned.options={{"checkpoint": "{reviewer_dir}"}}',
                     "--rows", ""])
    assert (out / "full" / "eval_info.json").stat().st_mtime_ns == stamp
    assert [r["row"] for r in again["rows"]] == ["full", "pr_learned", "pr_replay"]

    # a row may come from an existing run, but only from the same run
    pt.main(["--out", str(tmp_path / "t2"), *SMALL, "--set", f"rows.full.from={out / 'full'}", "--rows", "full"])
    with pytest.raises(ValueError, match="rows.full.from: .* is not this table's run .*max_steps"):
        pt.main(["--out", str(tmp_path / "t3"), *SMALL, "--set", "eval.max_steps=32",
                 "--set", f"rows.full.from={out / 'full'}", "--rows", "full"])


def test_pr_table_bad_rows():
    pt = load_recipe("pr_table")
    with pytest.raises(SystemExit, match="unknown row 'nope'"):
        pt.load_config(["--rows", "full,nope"])
    with pytest.raises(SystemExit, match="unknown row field"):
        pt.load_config(["--set", "rows.full.colour=1"])

"""pact_rl.collectors.eval_info: LeRobot's evaluation summary beside ours, the provenance block, the
config without the fields a protocol does not use, and JSON files that honour the umask."""

import datetime
import importlib
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pact_rl.collectors.eval_info import (all_reviews_faulted, checkpoint_record, config_record, lerobot_summary,
                                          trained_task, weights_sha256, write_json_atomic)
from tests.collectors.exec_helpers import HoldProposer, TableReviewer

ev = importlib.import_module("pact_rl.collectors.evaluate")
SMALL = dict(task="transfer_cube", image_size=16, max_steps=6, workers=1, progress=False)
SHIPPED = Path(ev.__file__).resolve().parents[1] / "pact_rl" / "pretrained" / "tiny-transfer-cube"

# The names and JSON types LeRobot's lerobot-eval writes (src/lerobot/scripts/lerobot_eval.py):
# eval_policy() returns {"per_episode": [...], "aggregated": {...}} (what eval_info.json held before
# multi-task evaluation), eval_policy_all() writes "overall" with the same aggregates and the paths.
LEROBOT_PER_EPISODE = {"episode_ix": int, "sum_reward": float, "max_reward": float, "success": bool, "seed": int}
LEROBOT_AGGREGATED = {"avg_sum_reward": float, "avg_max_reward": float, "pc_success": float, "n_episodes": int,
                      "n_success": int, "pc_success_ci95": list, "eval_s": float, "eval_ep_s": float}
LEROBOT_OVERALL = {**LEROBOT_AGGREGATED, "video_paths": list, "predicted_video_paths": list}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One PR run (2 episodes; proposal 2 vetoed at 4 four times: episode 1 ends retry_exhausted) and one
    Full run, both read back from their eval_info.json."""
    out = tmp_path_factory.mktemp("eval")
    t0 = datetime.datetime.now(datetime.timezone.utc)
    ev.evaluate(protocol="pr", proposer=HoldProposer(), reviewer=TableReviewer({2: 0, 3: 0, 4: 0, 5: 0}, 16),
                episodes=2, out=str(out / "pr"), **SMALL)
    ev.evaluate(protocol="full", proposer=HoldProposer(), episodes=1, out=str(out / "full"), **SMALL)
    t1 = datetime.datetime.now(datetime.timezone.utc)
    return {p: json.loads((out / p / "eval_info.json").read_text()) for p in ("pr", "full")}, (t0, t1)


def test_eval_info_carries_lerobots_fields_with_lerobots_types(runs):
    (infos, _) = runs
    for info in infos.values():
        assert {"per_episode", "aggregated", "overall"} <= set(info)
        for row in info["per_episode"]:
            assert set(row) == set(LEROBOT_PER_EPISODE)
            for key, typ in LEROBOT_PER_EPISODE.items():
                assert type(row[key]) is typ, (key, row[key])
        for block, schema in (("aggregated", LEROBOT_AGGREGATED), ("overall", LEROBOT_OVERALL)):
            assert set(info[block]) == set(schema)
            for key, typ in schema.items():
                assert type(info[block][key]) is typ, (block, key, info[block][key])
        # beside ours, not instead of them, and agreeing with them
        assert {"aggregate", "episodes", "seeds"} <= set(info)
        agg, ours = info["aggregated"], info["aggregate"]
        assert agg["n_episodes"] == ours["episodes"] and agg["n_success"] == ours["successes"]
        assert agg["pc_success"] == pytest.approx(100 * ours["success_rate"])
        assert agg["pc_success_ci95"] == pytest.approx([100 * x for x in ours["wilson_95"]])
        assert agg["eval_s"] == pytest.approx(info["wall_s"])
        assert agg["eval_ep_s"] == pytest.approx(info["wall_s"] / ours["episodes"])
        assert [r["seed"] for r in info["per_episode"]] == info["seeds"]
        assert [r["episode_ix"] for r in info["per_episode"]] == [e["index"] for e in info["episodes"]]
        assert [r["success"] for r in info["per_episode"]] == [e["success"] for e in info["episodes"]]


def test_lerobot_summary_known_answers():
    eps = [{"index": 0, "seed": 7, "success": True, "sum_reward": 1.0, "max_reward": 1.0},
           {"index": 1, "seed": 8, "success": False, "sum_reward": 0.0, "max_reward": 0.0},
           {"index": 2, "seed": 9, "success": True, "sum_reward": 1.0, "max_reward": 1.0},
           {"index": 3, "seed": 10, "success": False, "sum_reward": 0.0, "max_reward": 0.0}]
    s = lerobot_summary(eps, eval_s=8.0)
    a = s["aggregated"]
    assert (a["pc_success"], a["n_success"], a["n_episodes"]) == (50.0, 2, 4)
    assert (a["avg_sum_reward"], a["avg_max_reward"], a["eval_s"], a["eval_ep_s"]) == (0.5, 0.5, 8.0, 2.0)
    lo, hi = a["pc_success_ci95"]  # Wilson 95% of 2/4, in percent: 15.0 .. 85.0
    assert lo == pytest.approx(15.004, abs=1e-3) and hi == pytest.approx(84.996, abs=1e-3)
    assert s["per_episode"][2] == {"episode_ix": 2, "sum_reward": 1.0, "max_reward": 1.0, "success": True, "seed": 9}
    assert s["overall"] == {**a, "video_paths": [], "predicted_video_paths": []}


def test_provenance_block(runs):
    infos, (t0, t1) = runs
    p = infos["pr"]["provenance"]
    assert set(p) == {"checkpoint", "bf16", "git", "torch", "python", "cpu", "date"}
    assert p["checkpoint"] is None and p["bf16"] is None  # HoldProposer: no checkpoint, no bf16 choice
    assert p["torch"] == torch.__version__ and p["python"] == ".".join(map(str, sys.version_info[:3]))
    assert p["cpu"]["capability"] == torch.backends.cpu.get_cpu_capability()
    assert p["cpu"]["threads"] == torch.get_num_threads() and "model" in p["cpu"]
    date = datetime.datetime.fromisoformat(p["date"])
    assert date.utcoffset() == datetime.timedelta(0) and t0.replace(microsecond=0) <= date <= t1
    repo = Path(ev.__file__).resolve().parents[1]
    if (repo / ".git").exists():  # the code runs from this checkout: its commit
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
        assert p["git"]["commit"] == head.strip() and isinstance(p["git"]["dirty"], bool)
    else:
        assert p["git"] is None


def test_config_leaves_out_what_the_protocol_does_not_use(runs):
    infos, _ = runs
    review_fields = {"reviewer", "reviewer_options", "inputs", "max_resamples", "deadline_s", "privileged",
                     "preflight"}
    assert not review_fields & set(infos["full"]["config"])
    assert review_fields <= set(infos["pr"]["config"])
    assert {"task", "protocol", "episodes", "seed", "overwrite", "allow_task_mismatch"} <= set(infos["full"]["config"])
    assert config_record({"protocol": "fixed6", "deadline_s": 30.0, "seed": 1}) == {"protocol": "fixed6", "seed": 1}


def test_all_reviews_faulted():
    def info(protocol, exceptions):
        return {"config": {"protocol": protocol},
                "episodes": [{"decisions": [{"attempts": [{"exception": e} for e in exceptions]}]}]}

    assert all_reviews_faulted(info("pr", ["transport: refused"] * 4))
    assert not all_reviews_faulted(info("pr", ["transport: refused", None]))
    assert not all_reviews_faulted(info("pr", []))  # nothing reviewed: nothing to say
    assert not all_reviews_faulted(info("full", ["policy: boom"]))


def test_checkpoint_record_of_the_shipped_policy():
    rec = checkpoint_record(SHIPPED, task="transfer_cube")
    assert rec["shipped"] == "tiny-transfer-cube" and rec["task"] == "transfer_cube" and rec["task_check"] == "matches"
    assert not os.path.isabs(rec["path"]) and rec["path"].endswith("pact_rl/pretrained/tiny-transfer-cube")
    assert len(rec["weights_sha256"]) == 64 and rec["weight_files"] >= 2
    other = checkpoint_record(SHIPPED, task="insertion")
    assert other["task_check"] == "mismatch allowed: trained on transfer_cube, evaluated on insertion"


def test_weights_digest_is_of_the_weights_not_the_place(tmp_path):
    a, b = tmp_path / "a" / "ckpt", tmp_path / "b"
    for root in (a, b):
        (root / "history").mkdir(parents=True)
        (root / "history" / "model.safetensors").write_bytes(b"\x01" * 100)
        (root / "flow.safetensors").write_bytes(b"\x02" * 50)
        (root / "policy.json").write_text("{}")
    (b / "reviewer").mkdir()
    (b / "reviewer" / "reviewer.safetensors").write_bytes(b"other model")  # a separate model: not hashed
    (b / "policy.json").write_text('{"note": "json is not weights"}')
    assert weights_sha256(a) == weights_sha256(b) and weights_sha256(a)[1] == 2
    (b / "flow.safetensors").write_bytes(b"\x02" * 49 + b"\x03")
    assert weights_sha256(a)[0] != weights_sha256(b)[0]
    # a checkpoint without a recorded task is not checked, and the record says so
    assert trained_task(a) is None
    record = checkpoint_record(a, task="insertion")
    assert record["task"] is None and record["task_check"] == "not checked: the checkpoint records no training task"
    (a / "policy.json").write_text(json.dumps({"dataset": {"env": {"task": "insertion"}}}))
    assert trained_task(a) == "insertion"


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o002, 0o664)])
def test_write_json_atomic_honours_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        path = tmp_path / "out" / "eval_info.json"
        write_json_atomic(path, {"a": 1})
        write_json_atomic(path, {"a": 2})  # replacing keeps the mode
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == mode
    assert json.loads(path.read_text()) == {"a": 2} and not list(path.parent.glob("*.tmp"))

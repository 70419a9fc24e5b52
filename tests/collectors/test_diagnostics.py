"""FA/FR diagnostics: a hand-computed table, the common valid set, the saved format, end to end."""

import json

import numpy as np
import pytest

from pact_rl.cli import main
from pact_rl.collectors.diagnostics import (SavedProposal, diagnose_review, load_proposals,
                                            make_expert_proposals, save_proposal)
from pact_rl.collectors.review import ReviewAnswer, ReviewFault, Reviewer

H = (4, 8, 12, 16)


def lab(s):  # "AAR R" style: one letter per checkpoint
    return {h: ReviewAnswer(c, None if c == "A" else 4, "label") for h, c in zip(H, s)}


def fake(i, labels):
    img = np.full((3, 4, 4), i, np.uint8)
    return SavedProposal(f"proposal {i}", {"top": img}, {"top": np.repeat(img[None], 16, 0)},
                         {"task": "t"}, lab(labels))


class ByTable(Reviewer):
    """Answers from a table {(proposal, condition): statuses}; condition read from the previews."""

    def __init__(self, table):
        self.table = table

    def review(self, req):
        i = int(req.instruction.split()[1])
        n = req.previews["top"].shape[0]
        cond = "current_only" if n == 0 else "previews"
        s = self.table[(i, cond)][H.index(req.horizon)]
        if s == "F":
            raise ReviewFault("transport", "HTTP 503")
        return ReviewAnswer(s, req.horizon if s != "A" else None, "table")


def test_fa_fr_hand_table():
    # labels (A = qualified, R/U = failed) and the reviews under each condition; k by the controller
    proposals = [fake(0, "AAAR"), fake(1, "AARR"), fake(2, "RRRR"), fake(3, "AAAA")]
    table = {
        (0, "previews"): "AAAR",      # k = 12: exact
        (1, "previews"): "AAAA",      # k = 16: 12 and 16 failed but approved → 2 FA
        (2, "previews"): "ARRR",      # k = 4: the failed 4 approved → 1 FA
        (3, "previews"): "AARR",      # k = 8: qualified 12, 16 rejected → 2 FR
        (0, "current_only"): "RAAA",  # k = 0: qualified 4, 8, 12 rejected → 3 FR
        (1, "current_only"): "AARA",  # k = 8: exact
        (2, "current_only"): "AAAA",  # k = 16: all four failed approved → 4 FA
        (3, "current_only"): "AAAA",  # k = 16: exact
    }
    out = diagnose_review(proposals, ByTable(table), ("previews", "current_only"))
    # failed prefixes: 1 + 2 + 4 + 0 = 7; qualified: 3 + 2 + 0 + 4 = 9
    assert (out["failed_prefixes"], out["qualified_prefixes"], out["common_valid"]) == (7, 9, 4)
    pv, co = out["conditions"]["previews"], out["conditions"]["current_only"]
    assert (pv["false_approvals"], pv["false_rejections"]) == (3, 2)
    assert pv["FA"] == pytest.approx(3 / 7) and pv["FR"] == pytest.approx(2 / 9)
    assert (co["false_approvals"], co["false_rejections"]) == (4, 3)
    assert co["FA"] == pytest.approx(4 / 7) and co["FR"] == pytest.approx(3 / 9)
    assert pv["mean_k"] == pytest.approx((12 + 16 + 4 + 8) / 4)
    assert [r["previews"]["k"] for r in out["records"]] == [12, 16, 4, 8]


def test_unknown_counts_through_k_and_faults_leave_the_common_valid_set():
    proposals = [fake(0, "AAAA"), fake(1, "AARR"), fake(2, "AAAA")]
    table = {
        (0, "previews"): "AAUA", (1, "previews"): "AAAA", (2, "previews"): "AAAF",
        (0, "current_only"): "AAAA", (1, "current_only"): "UUUU", (2, "current_only"): "AAAA",
    }
    out = diagnose_review(proposals, ByTable(table), ("previews", "current_only"))
    assert out["common_valid"] == 2  # proposal 2 faulted under `previews`: excluded everywhere
    assert (out["failed_prefixes"], out["qualified_prefixes"]) == (2, 6)
    pv, co = out["conditions"]["previews"], out["conditions"]["current_only"]
    assert pv["exceptions"] == 1 and pv["fault_kinds"] == {"transport": 1} and co["exceptions"] == 0
    # previews: p0 k = 8 (U at 12) → 2 FR; p1 k = 16 → 2 FA
    assert (pv["false_approvals"], pv["false_rejections"]) == (2, 2)
    # current_only: p0 k = 16 exact; p1 k = 0 → its 2 qualified prefixes rejected
    assert (co["false_approvals"], co["false_rejections"]) == (0, 2)
    assert co["FA"] == 0.0 and co["FR"] == pytest.approx(2 / 6)


def test_rates_are_none_without_a_denominator():
    out = diagnose_review([fake(0, "AAAA")], ByTable({(0, "previews"): "AAAA"}), ("previews",))
    assert out["conditions"]["previews"]["FA"] is None and out["conditions"]["previews"]["FR"] == 0.0


def test_bad_arguments():
    with pytest.raises(ValueError, match="conditions"):
        diagnose_review([fake(0, "AAAA")], ByTable({}), ("dreams",))
    with pytest.raises(ValueError, match="proposals"):
        diagnose_review([], ByTable({}))


def test_save_load_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    cur = {c: rng.integers(0, 256, (3, 6, 6), dtype=np.uint8) for c in ("top", "left_wrist")}
    prev = {c: rng.integers(0, 256, (16, 3, 6, 6), dtype=np.uint8) for c in cur}
    priv = dict(task="transfer_cube", variant="clean", action_mode="joint", episode_seed=7, step=42,
                sim_state=rng.normal(size=30), actions=rng.normal(size=(16, 14)))
    labels = {4: ReviewAnswer("A", None, "ok"), 8: ReviewAnswer("A", None, "ok"),
              12: ReviewAnswer("R", 12, "collision"), 16: ReviewAnswer("U", 4, "no progress")}
    path = save_proposal(tmp_path, instruction="transfer", current=cur, previews=prev, privileged=priv,
                         labels=labels, name="000001")
    (p,) = load_proposals(tmp_path)
    assert p.path == path and p.instruction == "transfer" and list(p.current) == ["top", "left_wrist"]
    for c in cur:
        np.testing.assert_array_equal(p.current[c], cur[c])
        np.testing.assert_array_equal(p.previews[c], prev[c])
    np.testing.assert_array_equal(p.privileged["sim_state"], priv["sim_state"])
    np.testing.assert_array_equal(p.privileged["actions"], priv["actions"])
    assert {k: p.privileged[k] for k in ("task", "variant", "action_mode", "episode_seed", "step", "instructions")} == \
        dict(task="transfer_cube", variant="clean", action_mode="joint", episode_seed=7, step=42, instructions="train")
    assert p.labels == labels
    with pytest.raises(ValueError, match="labels"):
        save_proposal(tmp_path, instruction="t", current=cur, previews=prev, privileged=priv,
                      labels={4: labels[4]}, name="x")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no proposal"):
        load_proposals(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_proposals(tmp_path / "nowhere")


def test_end_to_end_expert_proposals_and_cli(tmp_path, capsys):
    d = tmp_path / "proposals"
    paths = make_expert_proposals("transfer_cube", d, n=4, seed=0, noise_std=(0.0, 1.2), image_size=32)
    assert len(paths) == 4
    props = load_proposals(d)
    assert all(p.previews["top"].shape == (16, 3, 32, 32) for p in props)
    statuses = [a.status for p in props for a in p.labels.values()]
    assert "A" in statuses and set(statuses) - {"A"}  # both qualified and failed prefixes
    # the clean proposals (even indices) replay the expert: qualified throughout
    assert all(a.status == "A" for p in props[::2] for a in p.labels.values())
    # previews are the replay of the saved chunk: the last preview differs from the current frame
    assert any((p.previews["top"][-1] != p.current["top"]).any() for p in props)

    out_json = tmp_path / "diag.json"
    assert main(["diagnose-review", str(d), "--reviewer", "replay", "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    assert "previews" in printed and "copied_current" in printed
    res = json.loads(out_json.read_text())
    assert res["privileged"] is True and res["reviewer"]["class"] == "ReplayReviewer"
    assert "reviewer: ReplayReviewer(" in printed and "[PRIVILEGED" in printed
    assert res["proposals"] == 4 and res["common_valid"] == 4
    assert res["failed_prefixes"] + res["qualified_prefixes"] == 16
    # the replay reviewer reproduces its own (monotone) labels exactly, whatever the images say
    for cond in ("previews", "current_only", "copied_current"):
        assert res["conditions"][cond]["FA"] in (0.0, None) and res["conditions"][cond]["FR"] in (0.0, None)


def test_cli_bad_vlm_config_fails_before_loading(tmp_path, monkeypatch):
    monkeypatch.delenv("PACT_NO_SUCH_KEY", raising=False)
    missing = str(tmp_path / "does-not-exist")  # never reached: the reviewer is checked first
    with pytest.raises(SystemExit, match="PACT_NO_SUCH_KEY is not set"):
        main(["diagnose-review", missing, "--reviewer", "vlm", "--base-url", "http://127.0.0.1:9/v1",
              "--model", "m", "--api-key-env", "PACT_NO_SUCH_KEY"])
    with pytest.raises(SystemExit, match="base_url"):
        main(["diagnose-review", missing, "--reviewer", "vlm", "--base-url", "ftp://x", "--model", "m",
              "--api-key-env", "none"])
    with pytest.raises(SystemExit, match="needs --base-url and --model"):
        main(["diagnose-review", missing, "--reviewer", "vlm"])
    with pytest.raises(SystemExit, match=r"--timeout-s: expected .* no larger than --deadline-s \(10\), got 20.0"):
        main(["diagnose-review", missing, "--reviewer", "vlm", "--base-url", "http://127.0.0.1:9/v1",
              "--model", "m", "--api-key-env", "none", "--deadline-s", "10", "--timeout-s", "20"])
    with pytest.raises(SystemExit, match="token_field"):
        main(["diagnose-review", missing, "--reviewer", "vlm", "--base-url", "http://127.0.0.1:9/v1",
              "--model", "m", "--api-key-env", "none", "--reviewer-option", "token_field=max_new_tokens"])


def test_cli_vlm_socket_timeout_defaults_to_the_deadline():
    from pact_rl.cli import build_parser
    from pact_rl.collectors.diagnostics import _make_reviewer

    args = build_parser().parse_args(["diagnose-review", "d", "--reviewer", "vlm", "--base-url",
                                      "http://127.0.0.1:9/v1", "--model", "m", "--api-key-env", "none",
                                      "--deadline-s", "7"])
    assert _make_reviewer(args).timeout_s == 7.0
    args = build_parser().parse_args(["diagnose-review", "d", "--reviewer", "vlm", "--base-url",
                                      "http://127.0.0.1:9/v1", "--model", "m", "--api-key-env", "none",
                                      "--deadline-s", "7", "--timeout-s", "2", "--reviewer-option",
                                      'token_field="max_tokens"', "--reviewer-option", "temperature=0"])
    rv = _make_reviewer(args)
    assert (rv.timeout_s, rv.token_field, rv.temperature) == (2.0, "max_tokens", 0.0)

"""The learned reviewer: net shapes and masking, request checks, checkpoints, calibration rules, the
Reviewer interface (review_proposal, diagnose-review with one reviewer per input condition, evaluate),
and recipes/train_reviewer.py end to end and on a set it must learn."""

import json

import numpy as np
import pytest
import torch

from pact_rl.cli import main
from pact_rl.collectors.controller import select_prefix
from pact_rl.collectors.diagnostics import diagnose_review, load_proposals, make_expert_proposals, save_proposal
from pact_rl.collectors.review import ReviewAnswer, ReviewRequest, build_requests, review_proposal
from pact_rl.modules.learned_reviewer import (OK_CLASS, REVIEWER_FORMAT, Calibration, LearnedReviewer, ReviewerNet,
                                              ReviewerNetConfig, answer_from_logits, hash_instruction, load_reviewer,
                                              request_tensordict, save_reviewer)

from tests.recipe_loader import load_recipe

H = (4, 8, 12, 16)
S = 32
SMALL = dict(cameras=("top",), image_size=S, channels=(8, 16), width=32, layers=1, heads=4, dropout=0.0)
TINY_TRAIN = ["--set", "net.channels=[8,16]", "--set", "net.width=32", "--set", "net.layers=1",
              "--set", "train.batch_size=8", "--set", "train.num_threads=1"]
INF = float("inf")


def small_net(seed=0, **kw) -> ReviewerNet:
    torch.manual_seed(seed)
    return ReviewerNet(ReviewerNetConfig(**{**SMALL, **kw})).eval()


def biased_net(bias) -> ReviewerNet:
    """A net whose logits are ``bias`` (then masked) whatever the input: head weights zero."""
    net = small_net()
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.copy_(torch.tensor(bias, dtype=torch.float32))
    return net


def frames(seed=0, size=S):
    g = np.random.default_rng(seed)
    cur = g.integers(0, 256, (3, size, size), dtype=np.uint8)
    prev = g.integers(0, 256, (16, 3, size, size), dtype=np.uint8)
    return {"top": cur}, {"top": prev}


def requests(inputs="previews", seed=0):
    cur, prev = frames(seed)
    return build_requests(instruction="lift the red block", current=cur, previews=prev, inputs=inputs)


# ---------------------------------------------------------------------------------------------- net
def test_net_output_shape_and_masking():
    net = small_net()
    B = len(H)
    g = torch.Generator().manual_seed(0)
    td_in = {"frames": torch.randint(0, 256, (B, 1, 5, 3, S, S), dtype=torch.uint8, generator=g),
             "preview_mask": torch.arange(4)[None] < torch.arange(1, 5)[:, None],
             "horizon": torch.tensor(H),
             "instruction": torch.tensor([hash_instruction("lift the block", 512, 24)] * B)}
    from tensordict import TensorDict

    out = net(TensorDict({"review": td_in}, batch_size=[B]))
    logits = out["review", "logits"]
    assert logits.shape == (B, 5) and logits.dtype == torch.float32
    for i, h in enumerate(H):
        for c_idx, c in enumerate(H):
            assert torch.isinf(logits[i, c_idx]) == (c > h), (h, c)  # c > h: -inf; c <= h: finite
        assert torch.isfinite(logits[i, OK_CLASS])
    assert (logits[torch.isinf(logits)] < 0).all()
    tokens = net.encode_frames(td_in["frames"])
    for bad in (0, 20):
        with pytest.raises(ValueError, match=r"horizon: expected values in \[4, 8, 12, 16\]"):
            net.read(tokens, td_in["preview_mask"], torch.tensor([4, 8, bad, 16]), td_in["instruction"])


def test_net_refuses_a_horizon_between_checkpoints():
    net = small_net()
    tokens = torch.zeros(1, 1, 5, net.config.width)
    with pytest.raises(ValueError, match="horizon"):
        net.read(tokens, torch.ones(1, 4, dtype=torch.bool), torch.tensor([6]), torch.zeros(1, 24, dtype=torch.long))


def test_absent_preview_slots_do_not_change_the_logits():
    net = small_net()
    td = request_tensordict(requests()[8], net.config)  # previews at 4 and 8; slots 12 and 16 absent
    assert td["review", "preview_mask"].tolist() == [[True, True, False, False]]
    base = net(td.clone())["review", "logits"]
    other = td.clone()
    other["review", "frames"][:, :, 3:] = 255  # absent slots filled with something else
    torch.testing.assert_close(net(other)["review", "logits"], base, rtol=0, atol=1e-6)
    seen = td.clone()
    seen["review", "frames"][:, :, 2] = 255 - seen["review", "frames"][:, :, 2]  # the preview at 8 is read
    assert not torch.allclose(net(seen)["review", "logits"], base)


def test_h4_request_can_only_block_4():
    # the head prefers "fails at 12" for every input
    rv = LearnedReviewer(net=biased_net([0.0, 0.0, 10.0, 0.0, 0.0]), calibration=Calibration(1.0, 0.9, 0.5))
    reqs = requests()
    lg4 = rv.logits(reqs[4])
    assert torch.isinf(lg4[1:4]).all() and torch.isfinite(lg4[[0, OK_CLASS]]).all()
    a4 = rv.review(reqs[4])
    assert (a4.status, a4.blocked) == ("R", 4)
    # the masked classes take no probability: p_ok over {fails at 4, qualified} is exactly 1/2
    assert "p=0.50" in a4.reason
    a16 = rv.review(reqs[16])
    assert (a16.status, a16.blocked) == ("R", 12)
    a12 = rv.review(reqs[12])
    assert (a12.status, a12.blocked) == ("R", 12)
    # and the controller: every review at h <= 8 can only block at 4 -- a veto, so nothing is approved
    cur, prev = frames()
    review = review_proposal(rv, instruction="lift the red block", current=cur, previews=prev)
    assert review.k == 0 and review.exception is None
    assert 4 in review.blocked.values()  # the first veto at 4 that arrived ended the review


def test_current_only_requests_work():
    net = small_net()
    rv = LearnedReviewer(net=net, inputs="current_only")
    reqs = requests("current_only")
    for h, req in reqs.items():
        assert req.previews["top"].shape == (0, 3, S, S)
        td = request_tensordict(req, net.config)
        assert not td["review", "preview_mask"].any() and not td["review", "frames"][:, :, 1:].any()
        assert rv.review(req).status in ("A", "R", "U")
    # with no previews, the logits do not depend on what the previews would have been
    other = requests("current_only", seed=1)
    other = {h: ReviewRequest(r.instruction, reqs[h].current, r.previews, h) for h, r in other.items()}
    for h in H:
        torch.testing.assert_close(rv.logits(other[h]), rv.logits(reqs[h]), rtol=0, atol=0)
    cur, prev = frames()
    review = review_proposal(rv, instruction="lift the red block", current=cur, previews=prev,
                             inputs="current_only")
    assert review.exception is None and review.k in (0, 4, 8, 12, 16)
    # copied_current: the current frame in every preview slot
    td = request_tensordict(requests("copied_current")[12], net.config)
    f = td["review", "frames"][0, 0]
    assert all(torch.equal(f[i], f[0]) for i in (1, 2, 3)) and not f[4].any()


def test_wrong_cameras_sizes_and_horizons_raise_naming_the_field():
    rv = LearnedReviewer(net=small_net())
    cur, prev = frames()
    good = requests()[8]
    with pytest.raises(ValueError, match=r"request\.current: the reviewer reads cameras \['top'\].*\['left_wrist'\]"):
        rv.review(ReviewRequest("x", {"left_wrist": cur["top"]}, {"left_wrist": prev["top"][:2]}, 8))
    with pytest.raises(ValueError, match=r"request\.current: .*\['top', 'left_wrist'\]"):
        rv.review(ReviewRequest("x", {"top": cur["top"], "left_wrist": cur["top"]},
                                {"top": prev["top"][:2], "left_wrist": prev["top"][:2]}, 8))
    big_cur, big_prev = frames(size=48)
    with pytest.raises(ValueError, match=r"request\.current\['top'\]: the reviewer takes uint8 \[3, 32, 32\].*48"):
        rv.review(ReviewRequest("x", big_cur, {"top": big_prev["top"][:2]}, 8))
    with pytest.raises(ValueError, match=r"request\.previews\['top'\]: expected uint8 \[n, 3, 32, 32\]"):
        rv.review(ReviewRequest("x", good.current, {"top": big_prev["top"][:2]}, 8))
    with pytest.raises(ValueError, match=r"request\.previews\['top'\]: at most h/4 = 2 previews, got 3"):
        rv.review(ReviewRequest("x", good.current, {"top": prev["top"][:3]}, 8))
    with pytest.raises(ValueError, match=r"horizon: expected one of \[4, 8, 12, 16\], got 6"):
        rv.review(ReviewRequest("x", good.current, {"top": prev["top"][:1]}, 6))
    # inside Proposal Review a mismatched frame is a technical fault (execution withheld), not a crash
    review = review_proposal(rv, instruction="x", current=big_cur, previews=big_prev)
    assert review.k == 0 and review.exception is not None and review.exception.startswith("invalid:")
    assert "request.current['top']" in review.exception
    # the config checks
    with pytest.raises(ValueError, match="image_size: expected a multiple of 4"):
        ReviewerNetConfig(image_size=30, channels=(8, 16))
    with pytest.raises(ValueError, match=r"width: expected a multiple of heads \(4\)"):
        ReviewerNetConfig(width=30)
    with pytest.raises(ValueError, match="cameras: expected at least one camera"):
        ReviewerNetConfig(cameras=())
    assert ReviewerNetConfig(cameras="top").cameras == ("top",)


def test_hash_instruction():
    ids = hash_instruction("Lift the RED block!", 512, 6)
    assert ids == hash_instruction("lift the red block", 512, 6)  # lowercase, punctuation dropped
    assert len(ids) == 6 and ids[4:] == [0, 0] and all(1 <= i < 512 for i in ids[:4])
    assert len(hash_instruction(" ".join(["w"] * 40), 512, 24)) == 24
    assert hash_instruction("", 512, 3) == [0, 0, 0]


# --------------------------------------------------------------------------------------- checkpoints
def test_save_load_gives_identical_logits(tmp_path):
    net = small_net(seed=3)
    cal = Calibration(temperature=1.7, approve_threshold=0.6, reject_threshold=0.8, fitted_on={"proposals": 5})
    path = save_reviewer(tmp_path / "run" / "reviewer", net, cal, inputs="copied_current", record={"note": 1})
    assert sorted(p.name for p in path.iterdir()) == ["reviewer.json", "reviewer.safetensors"]
    meta = json.loads((path / "reviewer.json").read_text())
    assert meta["format"] == REVIEWER_FORMAT and meta["inputs"] == "copied_current"
    assert meta["weights_dtype"] == "float32" and meta["record"] == {"note": 1}
    net2, cal2, meta2 = load_reviewer(path)
    assert net2.config == net.config and cal2 == cal and meta2 == meta
    for h, req in requests(seed=5).items():
        td = request_tensordict(req, net.config)
        assert torch.equal(net(td.clone())["review", "logits"], net2(td.clone())["review", "logits"])
    # by folder, by the run folder holding reviewer/, and the answers agree
    for ckpt in (path, tmp_path / "run"):
        rv = LearnedReviewer(ckpt)
        assert rv.inputs == "copied_current" and rv.calibration == cal and rv.record == {"note": 1}
        assert rv.config()["checkpoint"] == str(ckpt) and rv.config()["approve_threshold"] == 0.6
        json.dumps(rv.describe())
        ref = LearnedReviewer(net=net, calibration=cal)
        for req in requests(seed=6).values():
            assert rv.review(req) == ref.review(req)
    # bf16 weights load back as float32, close to the originals
    p16 = save_reviewer(tmp_path / "bf16", net, cal, inputs="previews", bf16=True)
    net16, _, m16 = load_reviewer(p16)
    assert m16["weights_dtype"] == "bfloat16" and all(p.dtype == torch.float32 for p in net16.parameters())
    td = request_tensordict(requests()[16], net.config)
    torch.testing.assert_close(net16(td.clone())["review", "logits"], net(td.clone())["review", "logits"],
                               atol=0.1, rtol=0.05)


def test_bad_checkpoints_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint: .* is neither a reviewer folder"):
        LearnedReviewer(tmp_path / "nope")
    path = save_reviewer(tmp_path / "rv", small_net(), Calibration(), inputs="previews")
    meta = json.loads((path / "reviewer.json").read_text())
    (path / "reviewer.json").write_text(json.dumps({**meta, "format": "pact_rl.reviewer/0"}))
    with pytest.raises(ValueError, match="format 'pact_rl.reviewer/0', expected 'pact_rl.reviewer/1'"):
        LearnedReviewer(path)
    with pytest.raises(ValueError, match="pass checkpoint or net, not both"):
        LearnedReviewer(path, net=small_net())
    with pytest.raises(ValueError, match="needs checkpoint=PATH|NAME or net=ReviewerNet"):
        LearnedReviewer()
    from pact_rl import pretrained

    if (pretrained.path("tiny-transfer-cube") / "reviewer" / "reviewer.json").is_file():
        assert LearnedReviewer("tiny-transfer-cube").net.config.image_size == 96
    else:
        with pytest.raises(FileNotFoundError, match=r"shipped policy 'tiny-transfer-cube' .* has no reviewer/ folder"):
            LearnedReviewer("tiny-transfer-cube")


# --------------------------------------------------------------------------------------- calibration
def lg(*values):
    return torch.tensor(values, dtype=torch.float32)


def test_calibration_rules_from_hand_made_logits():
    # h = 4 with the net's masking: p over {fails at 4, qualified} = (1/2, 1/2)
    half = lg(0.0, -INF, -INF, -INF, 0.0)
    assert answer_from_logits(half, 4, Calibration(1.0, 0.5, 0.5)).status == "A"  # p_ok >= approve
    a = answer_from_logits(half, 4, Calibration(1.0, 0.51, 0.5))
    assert (a.status, a.blocked) == ("R", 4)  # 1 - p_ok >= reject
    a = answer_from_logits(half, 4, Calibration(1.0, 0.51, 0.51))
    assert (a.status, a.blocked) == ("U", 4)  # the band between
    assert answer_from_logits(half, 4, Calibration(1.0, 0.51, 0.5)).blocked == 4
    # p = (0.1, 0.05, 0.05, 0.05, 0.75) at h = 16
    p = lg(*np.log([0.1, 0.05, 0.05, 0.05, 0.75]))
    assert answer_from_logits(p, 16, Calibration(1.0, 0.7, 0.5)) == ReviewAnswer(
        "A", None, "qualified through 16 with p=0.75")
    assert answer_from_logits(p, 16, Calibration(1.0, 0.8, 0.5)).status == "U"  # 0.25 < 0.5
    a = answer_from_logits(p, 16, Calibration(1.0, 0.8, 0.2))
    assert (a.status, a.blocked) == ("R", 4) and "p=0.25" in a.reason
    # the blocked checkpoint is the most likely failing checkpoint <= h
    a = answer_from_logits(lg(0.0, 1.0, 3.0, -INF, 0.0), 12, Calibration(1.0, 0.5, 0.5))
    assert (a.status, a.blocked) == ("R", 12)
    a = answer_from_logits(lg(0.0, 4.0, 1.0, 2.0, 0.0), 16, Calibration(1.0, 0.5, 0.5))
    assert (a.status, a.blocked) == ("R", 8)
    # temperature: p_ok = e^2 / (4 + e^2) = 0.65 at T = 1, e^0.5 / (4 + e^0.5) = 0.29 at T = 4
    ok2 = lg(0.0, 0.0, 0.0, 0.0, 2.0)
    assert answer_from_logits(ok2, 16, Calibration(1.0, 0.5, 0.5)).status == "A"
    a = answer_from_logits(ok2, 16, Calibration(4.0, 0.5, 0.5))
    assert a.status == "R" and "p=0.71" in a.reason
    # the rules hold over a sweep of random logits
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        x = torch.randn(5, generator=g) * 3
        h = H[int(torch.randint(4, (1,), generator=g))]
        x[[i for i, c in enumerate(H) if c > h]] = -INF
        cal = Calibration(float(torch.rand(1, generator=g) * 2 + 0.3), float(torch.rand(1, generator=g)),
                          float(torch.rand(1, generator=g)))
        prob = torch.softmax(x / cal.temperature, -1)
        p_ok = float(prob[OK_CLASS])
        a = answer_from_logits(x, h, cal)
        want = "A" if p_ok >= cal.approve_threshold else ("R" if 1 - p_ok >= cal.reject_threshold else "U")
        assert a.status == want
        if want != "A":
            assert a.blocked == H[int(torch.argmax(prob[:h // 4]))] and a.blocked <= h
        else:
            assert a.blocked is None


def test_calibration_validation():
    with pytest.raises(ValueError, match="temperature: expected > 0, got 0"):
        Calibration(temperature=0)
    with pytest.raises(ValueError, match=r"approve_threshold: expected a probability in \[0, 1\], got 1.5"):
        Calibration(approve_threshold=1.5)
    with pytest.raises(ValueError, match="reject_threshold: expected a probability"):
        Calibration(reject_threshold=-0.1)


# ------------------------------------------------------------------------------ through the interface
K8 = [-10.0, -10.0, 10.0, -10.0, 0.0]      # A at 4 and 8; "fails at 12" at 12 and 16 -> k = 8
ALL_A = [-10.0, -10.0, -10.0, -10.0, 10.0]  # k = 16
VETO = [10.0, -10.0, -10.0, -10.0, -10.0]   # R blocked 4 everywhere -> k = 0


def test_learned_reviewer_through_review_proposal():
    rv = LearnedReviewer(net=biased_net(K8))
    cur, prev = frames()
    review = review_proposal(rv, instruction="lift the red block", current=cur, previews=prev)
    assert review.exception is None and review.cancelled == ()
    assert review.k == 8 and review.statuses == {4: "A", 8: "A", 12: "R", 16: "R"}
    assert review.blocked == {4: None, 8: None, 12: 12, 16: 12}
    assert review.k == select_prefix(review.statuses, review.blocked)
    # a random (untrained) net gives a valid review too
    rv = LearnedReviewer(net=small_net(seed=1), calibration=Calibration(1.0, 0.3, 0.6))
    review = review_proposal(rv, instruction="lift the red block", current=cur, previews=prev)
    assert review.exception is None and review.k in (0, 4, 8, 12, 16)
    answered = {h: s for h, s in review.statuses.items() if s is not None}
    assert set(answered.values()) <= {"A", "R", "U"} and answered
    assert set(review.statuses) - set(answered) == set(review.cancelled)


def _proposal_dir(path, n=4, size=S):
    """n saved proposals (random frames) with labels AARR: k = 8 is exact."""
    for i in range(n):
        cur, prev = frames(seed=10 + i, size=size)
        labels = {h: ReviewAnswer("A", None, "ok") if h <= 8 else ReviewAnswer("R", 12, "bad") for h in H}
        save_proposal(path, instruction="lift the red block", current=cur, previews=prev, labels=labels,
                      privileged=dict(task="transfer_cube", variant="clean", action_mode="joint", episode_seed=i,
                                      step=0, sim_state=np.zeros(3), actions=np.zeros((16, 14))), name=f"{i:03d}")
    return path


def test_diagnose_review_one_learned_reviewer_per_condition(tmp_path):
    props = _proposal_dir(tmp_path / "props")
    for cond, bias in (("previews", K8), ("current_only", ALL_A), ("copied_current", VETO)):
        save_reviewer(tmp_path / f"reviewer_{cond}" / "reviewer", biased_net(bias), Calibration(), inputs=cond)
    out_json = tmp_path / "diag.json"
    rc = main(["diagnose-review", str(props), "--reviewer", "learned", "--reviewer-option",
               f"checkpoint={tmp_path}/reviewer_{{inputs}}/reviewer", "--json", str(out_json)])
    assert rc == 0
    res = json.loads(out_json.read_text())
    assert res["privileged"] is False
    for cond in ("previews", "current_only", "copied_current"):
        cfg = res["reviewer"][cond]["config"]
        assert res["reviewer"][cond]["class"] == "LearnedReviewer"
        assert cfg["checkpoint"] == f"{tmp_path}/reviewer_{cond}/reviewer" and cfg["inputs"] == cond
    c = res["conditions"]
    assert c["previews"]["mean_k"] == 8 and (c["previews"]["FA"], c["previews"]["FR"]) == (0.0, 0.0)
    assert c["current_only"]["mean_k"] == 16 and c["current_only"]["FA"] == 1.0
    assert c["copied_current"]["mean_k"] == 0 and c["copied_current"]["FR"] == 1.0
    # the same with the Python API and a mapping
    mapping = {cond: LearnedReviewer(tmp_path / f"reviewer_{cond}" / "reviewer")
               for cond in ("previews", "current_only")}
    res2 = diagnose_review(load_proposals(props), mapping, ("previews", "current_only"))
    assert [res2["conditions"][c]["mean_k"] for c in ("previews", "current_only")] == [8, 16]
    with pytest.raises(ValueError, match=r"reviewer: the mapping has no reviewer for conditions \['copied_current'\]"):
        diagnose_review(load_proposals(props), mapping)
    with pytest.raises(SystemExit, match="needs --reviewer-option checkpoint=PATH"):
        main(["diagnose-review", str(props), "--reviewer", "learned"])


def test_evaluate_pr_with_a_learned_reviewer_checkpoint(tmp_path):
    path = save_reviewer(tmp_path / "rv", biased_net(K8), Calibration(), inputs="previews")
    rc = main(["evaluate", "--protocol", "pr", "--proposer", "scripted", "--noise", "0.01", "--reviewer", "learned",
               "--reviewer-option", f"checkpoint={path}", "--episodes", "1", "--seed", "3", "--max-steps", "16",
               "--image-size", str(S), "--out", str(tmp_path / "eval"), "--quiet"])
    assert rc == 0
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["reviewer"]["name"] == "learned" and info["reviewer"]["class"] == "LearnedReviewer"
    assert info["reviewer"]["config"]["checkpoint"] == str(path) and info["privileged"] is False
    ep = info["episodes"][0]
    assert [d["step"] for d in ep["decisions"]] == [0, 8]  # k = 8 at every decision
    assert all(d["k"] == 8 and d["statuses"] == {"4": "A", "8": "A", "12": "R", "16": "R"} for d in ep["decisions"])
    assert info["aggregate"]["technical_faults"] == 0 and ep["steps"] == 16


def test_evaluate_refuses_a_learned_reviewer_for_another_image_size(tmp_path):
    from pact_rl.collectors.evaluate import evaluate

    path = save_reviewer(tmp_path / "rv", biased_net(K8), Calibration(), inputs="previews")
    with pytest.raises(ValueError, match="image_size"):
        evaluate(task="transfer_cube", protocol="pr", reviewer="learned", reviewer_options={"checkpoint": str(path)},
                 episodes=1, image_size=48, max_steps=4, progress=False)


# ------------------------------------------------------------------------------- the training recipe
@pytest.fixture(scope="module")
def tr():
    return load_recipe("train_reviewer")


@pytest.fixture(scope="module")
def expert_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("expert_proposals")
    make_expert_proposals("transfer_cube", out, n=24, seed=0, noise_std=(0.0, 0.3, 0.6), image_size=S)
    return out


def test_train_reviewer_end_to_end_on_expert_proposals(tr, expert_set, tmp_path):
    labels = {p.labels[h].status for p in load_proposals(expert_set) for h in H}
    assert "A" in labels and labels - {"A"}  # a mix of qualified and failed prefixes
    out = tmp_path / "run"
    summary = tr.cli(["--proposals", str(expert_set), "--out", str(out), "--epochs", "3", *TINY_TRAIN])
    assert (out / "reviewer" / "reviewer.json").is_file() and (out / "reviewer" / "reviewer.safetensors").is_file()
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [0, 1, 2] and all(np.isfinite(r["val_loss"]) for r in rows)
    assert on_disk["best_val_loss"] == min(r["val_loss"] for r in rows)
    assert on_disk["best_epoch"] == min(rows, key=lambda r: r["val_loss"])["epoch"]
    assert on_disk["inputs"] == "previews" and on_disk["reviewer"] == str(out / "reviewer")
    meta = json.loads((out / "reviewer" / "reviewer.json").read_text())
    assert meta["format"] == REVIEWER_FORMAT and meta["inputs"] == "previews"
    assert meta["config"]["image_size"] == S and meta["config"]["channels"] == [8, 16]
    assert meta["calibration"] == on_disk["calibration"]
    fitted = meta["calibration"]["fitted_on"]
    assert fitted["proposals"] == on_disk["val_proposals"]
    assert fitted["failed_prefixes"] + fitted["qualified_prefixes"] == 4 * on_disk["val_proposals"]
    assert 0 <= meta["calibration"]["approve_threshold"] <= 1 and meta["calibration"]["temperature"] > 0
    # the split is by episode: disjoint, covering every proposal
    seeds = sorted(p.privileged["episode_seed"] for p in load_proposals(expert_set))
    assert not set(on_disk["train_episodes"]) & set(on_disk["val_episodes"])
    assert sorted(on_disk["train_episodes"] + on_disk["val_episodes"]) == sorted(set(seeds))
    assert on_disk["train_proposals"] + on_disk["val_proposals"] == 24
    # the saved reviewer reviews a saved proposal
    rv = LearnedReviewer(out / "reviewer")
    p = load_proposals(expert_set)[0]
    review = review_proposal(rv, instruction=p.instruction, current=p.current, previews=p.previews)
    assert review.exception is None and review.k in (0, 4, 8, 12, 16)
    # another input condition is recorded as such
    out2 = tmp_path / "run_current_only"
    tr.cli(["--proposals", str(expert_set), "--out", str(out2), "--epochs", "1", "--inputs", "current_only",
            *TINY_TRAIN])
    assert LearnedReviewer(out2 / "reviewer").inputs == "current_only"


def test_recipe_pieces(tr):
    B = 2
    f = torch.arange(B * 5, dtype=torch.uint8).reshape(B, 1, 5, 1, 1, 1).expand(B, 1, 5, 3, 2, 2).clone() + 1
    fr, mask = tr.condition_inputs(f, "previews")
    assert torch.equal(fr, f) and mask.shape == (B * 4, 4)
    assert mask[:4].tolist() == [[True, False, False, False], [True, True, False, False],
                                 [True, True, True, False], [True, True, True, True]]
    fr, mask = tr.condition_inputs(f, "current_only")
    assert not mask.any() and not fr[:, :, 1:].any() and torch.equal(fr[:, :, 0], f[:, :, 0])
    fr, _ = tr.condition_inputs(f, "copied_current")
    assert all(torch.equal(fr[:, :, i], f[:, :, 0]) for i in range(5))
    with pytest.raises(ValueError, match="inputs: expected previews, current_only or copied_current"):
        tr.condition_inputs(f, "nope")
    assert [tr.target_class("A", None), tr.target_class("R", 4), tr.target_class("U", 12),
            tr.target_class("R", None)] == [OK_CLASS, 0, 2, 0]


def _val_logits(n_qualified, n_failed):
    """Hand-made val logits [N, 4, 5]: every prefix of a qualified proposal has p_ok ~ 0.35, of a
    failed one ~ 0.07 -- separable, but not at the default threshold 0.5."""
    logits, targets, failed = [], [], []
    for i in range(n_qualified + n_failed):
        q = i < n_qualified
        rows = []
        for h in H:
            x = torch.full((5,), -4.0)
            x[0], x[OK_CLASS] = 0.0, (-0.5 if q else -2.5)
            x[[j for j, c in enumerate(H) if c > h]] = -INF
            rows.append(x)
        logits.append(torch.stack(rows))
        targets.append([OK_CLASS if q else 0] * 4)
        failed.append([not q] * 4)
    return torch.stack(logits), torch.tensor(targets), torch.tensor(failed)


def test_recipe_calibration_is_chosen_on_val(tr):
    logits, targets, failed = _val_logits(6, 6)
    # the uncalibrated rule (T = 1, thresholds 1/2) rejects every qualified prefix here
    assert tr.controller_rates(logits, failed, Calibration(1.0, 0.5, 0.5))["FR"] == 1.0
    cal = tr.calibrate(logits, targets, failed, 0.8)
    assert (cal.fitted_on["FA"], cal.fitted_on["FR"]) == (0.0, 0.0) and cal.fitted_on["proposals"] == 12
    assert cal.approve_threshold < 0.5 and cal.reject_threshold < 1.0  # rejections were right: R, not U
    rv = LearnedReviewer(net=small_net(), calibration=cal)
    assert answer_from_logits(logits[0, 3], 16, rv.calibration).status == "A"
    assert answer_from_logits(logits[-1, 3], 16, rv.calibration).status == "R"
    # too few non-approved requests to trust a rejection: every non-approval is U
    cal = tr.calibrate(*_val_logits(6, 1), 0.8)
    assert cal.reject_threshold == 1.0 and (cal.fitted_on["FA"], cal.fitted_on["FR"]) == (0.0, 0.0)
    # the temperature recovers a known overconfidence: labels drawn from softmax(z), logits 3 z
    g = torch.Generator().manual_seed(0)
    z = torch.randn(2000, 4, 5, generator=g)
    t = torch.multinomial(torch.softmax(z, -1).reshape(-1, 5), 1, generator=g).reshape(2000, 4)
    assert tr.fit_temperature(3 * z, t) == pytest.approx(3.0, rel=0.15)


def test_train_reviewer_refuses_a_set_without_a_val_episode(tr, tmp_path):
    _proposal_dir(tmp_path / "props", n=1)
    with pytest.raises(ValueError, match="data.proposals: 1 proposals from 1 episodes give an empty train or val"):
        tr.cli(["--proposals", str(tmp_path / "props"), "--out", str(tmp_path / "run"), "--epochs", "1",
                *TINY_TRAIN])
    with pytest.raises(SystemExit):
        tr.cli(["--out", str(tmp_path / "run")])  # --proposals is required


def test_train_reviewer_net_fits_the_data_image_size_not_96(tr, tmp_path):
    _proposal_dir(tmp_path / "props", n=4, size=64)
    tr.cli(["--proposals", str(tmp_path / "props"), "--out", str(tmp_path / "run"), "--epochs", "1",
            *TINY_TRAIN, "--set", "net.channels=[4,4,4,4,4,4]"])
    assert LearnedReviewer(tmp_path / "run" / "reviewer").net.config.image_size == 64


# ------------------------------------------------------------------------------- it learns
ONSETS = (None, 4, 12)  # the bright square appears in the previews from this checkpoint (None: never)


def synthetic_set(path, n, seed, shuffle_labels=False):
    """Proposals whose labels are a function of the previews only: a failing proposal shows a bright
    8x8 square in its previews from its first failing checkpoint on (labels R blocked there from
    that h), a qualified one does not; the current frames look alike (random dark noise)."""
    g = np.random.default_rng(seed)
    items = []
    for i in range(n):
        onset = ONSETS[i % len(ONSETS)]
        cur = g.integers(0, 90, (3, S, S)).astype(np.uint8)
        prev = np.clip(cur[None].astype(int) + g.integers(-5, 6, (16, 3, S, S)), 0, 255).astype(np.uint8)
        if onset is not None:
            y, x = g.integers(0, S - 8, 2)
            prev[onset - 1:, :, y:y + 8, x:x + 8] = 255
        labels = {h: ReviewAnswer("A", None, "clear") if onset is None or h < onset
                  else ReviewAnswer("R", onset, "square") for h in H}
        items.append((cur, prev, labels))
    if shuffle_labels:  # the mutant check: labels no longer follow the images
        perm = g.permutation(n)
        items = [(c, p, items[perm[i]][2]) for i, (c, p, _) in enumerate(items)]
    for i, (cur, prev, labels) in enumerate(items):
        save_proposal(path, instruction="lift the red block", current={"top": cur}, previews={"top": prev},
                      labels=labels, name=f"{i:04d}", source={"env_seed": seed * 1000 + i},
                      privileged=dict(task="transfer_cube", variant="clean", action_mode="joint",
                                      episode_seed=seed * 1000 + i, step=0, sim_state=np.zeros(3),
                                      actions=np.zeros((16, 14))))
    return path


def test_train_reviewer_learns_labels_that_the_previews_determine(tr, tmp_path):
    train_dir = synthetic_set(tmp_path / "train", 48, seed=1)
    test_dir = synthetic_set(tmp_path / "test", 30, seed=2)
    out = tmp_path / "run"
    summary = tr.cli(["--proposals", str(train_dir), "--out", str(out), "--epochs", "15", *TINY_TRAIN,
                      "--set", "data.val_fraction=0.25", "--set", "optim.warmup_steps=5", "--set", "optim.lr=3e-3"])
    fitted = summary["calibration"]["fitted_on"]
    # a net that learns nothing gets FA + FR near 1 (about 0.5 at best from the h prior alone, with
    # the thresholds fitted on val itself); one that reads the previews gets ~0
    assert fitted["FA"] + fitted["FR"] <= 0.25, fitted
    # held-out proposals, through diagnose_review and the saved reviewer
    rv = LearnedReviewer(out / "reviewer")
    res = diagnose_review(load_proposals(test_dir), rv)["conditions"]
    assert res["previews"]["FA"] + res["previews"]["FR"] <= 0.3, res["previews"]
    # without the previews the same reviewer cannot tell: the information is in the previews
    assert res["current_only"]["FA"] + res["current_only"]["FR"] >= 0.6, res["current_only"]


def test_auc_and_score(tr, expert_set, tmp_path):
    assert tr.auc([1, 1, 0, 0], [0.9, 0.8, 0.1, 0.2]) == 1.0
    assert tr.auc([1, 0, 1, 0], [0.5, 0.5, 0.5, 0.5]) == 0.5
    assert tr.auc([1, 0], [0.0, 1.0]) == 0.0 and tr.auc([0, 0], [0.1, 0.2]) is None
    tr.cli(["--proposals", str(expert_set), "--out", str(tmp_path / "run"), "--epochs", "1", *TINY_TRAIN])
    res = tr.cli(["--score", str(tmp_path / "run" / "reviewer"), "--proposals", str(expert_set),
                  "--json", str(tmp_path / "auc.json")])
    assert set(res["per_h"]) == {"4", "8", "12", "16"} and res["proposals"] == 24
    assert json.loads((tmp_path / "auc.json").read_text()) == res
    # recalibration rewrites the calibration only, within the FR cap
    before = LearnedReviewer(tmp_path / "run" / "reviewer")
    summary = tr.cli(["--recalibrate", str(tmp_path / "run"), "--max-fr", "0.0"])
    after = LearnedReviewer(tmp_path / "run" / "reviewer")
    assert summary["calibration"]["fitted_on"]["FR"] in (0.0, None)
    for (k, a), b in zip(before.net.state_dict().items(), after.net.state_dict().values()):
        assert torch.equal(a, b), k

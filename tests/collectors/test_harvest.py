"""harvest-proposals: a proposer's own w/o-PR decisions saved with their previews and replay labels.

Most tests use the scripted proposer (simulator previews, fast); one runs the shipped policy
(decoded previews). The saved proposals are checked against an independent re-run of the episode
in a fresh env (frames, simulator states, executed chunks) and against labels recomputed with a
fresh ``ReplayReviewer``.
"""

import contextlib
import hashlib
import io
import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import step_mdp

from pact_rl.cli import main
from pact_rl.collectors.diagnostics import load_proposals
from pact_rl.collectors.harvest import HARVEST_FORMAT, HarvestingProposer, _select, harvest_proposals
from pact_rl.collectors.proposers import CHUNK_KEY, forecast_key
from pact_rl.envs import make_env
from pact_rl.modules.reviewers import ReplayReviewer

H = (4, 8, 12, 16)
TASK = "transfer_cube"
SIZE = 32
# bad proposals part of the time, so that some labels fail (checked below: not all A)
SCRIPTED = dict(noise=0.02, bad_prob=0.5, bad_scale=0.5)


def _decisions(info):
    return {e["seed"]: [d["step"] for d in e["decisions"]] for e in info["episodes"]}


@pytest.fixture(scope="module")
def harvested(tmp_path_factory):
    """per_episode=0 (every decision), 2 episodes of 48 steps: 3 decisions each (full protocol)."""
    out = tmp_path_factory.mktemp("harvest_all")
    rec = harvest_proposals(out=out, task=TASK, proposer="scripted", proposer_options=SCRIPTED, episodes=2,
                            seed=1000, per_episode=0, workers=1, max_steps=48, image_size=SIZE, progress=False,
                            command=["test"])
    return out, rec


@pytest.fixture(scope="module")
def harvested_one(tmp_path_factory):
    """The CLI (default per_episode 1), 3 episodes of 32 steps (2 decisions each)."""
    out = tmp_path_factory.mktemp("harvest_one")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["harvest-proposals", "--proposer", "scripted", "--proposer-option", "noise=0.02",
                   "--episodes", "3", "--workers", "1", "--max-steps", "32", "--image-size", str(SIZE),
                   "--seed", "2000", "--out", str(out), "--quiet"])
    assert rc == 0
    return out, buf.getvalue()


def test_layout_and_harvest_json(harvested):
    out, rec = harvested
    names = sorted(p.name for p in out.iterdir())
    proposals = sorted(p.name for p in out.glob("proposal_*.npz"))
    assert names == sorted(["full", "harvest.json", *proposals])  # the staging folder is gone
    assert (out / "full" / "eval_info.json").is_file()
    on_disk = json.loads((out / "harvest.json").read_text())
    assert on_disk == json.loads(json.dumps(rec))
    assert on_disk["format"] == HARVEST_FORMAT == "pact_rl.harvest/1"
    assert on_disk["seeds"] == [1000, 1001]
    assert on_disk["per_episode"] == 0
    assert on_disk["proposals"] == len(proposals) == 6
    assert on_disk["staged"] == 6 and on_disk["invalid"] == 0
    assert on_disk["proposer"] == "scripted" and on_disk["proposer_options"] == SCRIPTED
    assert on_disk["command"] == ["test"]
    assert on_disk["env"] == dict(task=TASK, variant="clean", cameras=["top"], image_size=SIZE,
                                  action_mode="joint", instructions="train", max_steps=48)
    info = json.loads((out / "full" / "eval_info.json").read_text())
    assert on_disk["full"] == {"eval_info": "full/eval_info.json", "aggregate": info["aggregate"]}
    assert info["config"]["protocol"] == "full" and info["seeds"] == [1000, 1001]
    # the label counts are those of the saved proposals
    loaded = load_proposals(out)
    counts = {str(h): {s: sum(p.labels[h].status == s for p in loaded) for s in "ARU"} for h in H}
    assert on_disk["labels"] == counts
    assert sum(c["A"] for c in counts.values()) < 4 * len(loaded)  # not every prefix qualified
    assert [p.path.name for p in loaded] == [f"proposal_s{s:06d}_t{t:04d}.npz"
                                             for s in (1000, 1001) for t in (0, 16, 32)]


def test_per_episode_zero_keeps_every_decision(harvested):
    out, rec = harvested
    info = json.loads((out / "full" / "eval_info.json").read_text())
    decisions = _decisions(info)
    assert sum(len(v) for v in decisions.values()) == rec["proposals"] == 6
    kept = sorted((p.source["env_seed"], p.source["step"]) for p in load_proposals(out))
    assert kept == sorted((s, t) for s, steps in decisions.items() for t in steps)


def test_per_episode_one_keeps_one_decision_per_episode(harvested_one):
    out, printed = harvested_one
    rec = json.loads((out / "harvest.json").read_text())
    info = json.loads((out / "full" / "eval_info.json").read_text())
    decisions = _decisions(info)
    assert rec["per_episode"] == 1 and rec["seeds"] == [2000, 2001, 2002]
    assert rec["staged"] == sum(len(v) for v in decisions.values()) == 6  # 32 steps: decisions at 0, 16
    loaded = load_proposals(out)
    assert rec["proposals"] == len(loaded) == 3
    assert sorted(p.source["env_seed"] for p in loaded) == [2000, 2001, 2002]
    for p in loaded:
        steps = decisions[p.source["env_seed"]]
        assert p.source["step"] in steps
        assert p.source["decision"] == steps.index(p.source["step"])
    assert rec["command"][0] == "pact-rl"
    assert "kept 3 proposals" in printed and "staged 6 decisions (0 invalid)" in printed
    assert "h= 4: qualified (A)" in printed


def test_cli_records_its_own_command_line(harvested_one):
    out, _ = harvested_one
    rec = json.loads((out / "harvest.json").read_text())
    assert rec["command"][:3] == ["pact-rl", "harvest-proposals", "--proposer"]
    assert "--out" in rec["command"] and str(out) in rec["command"]


def test_labels_are_the_replay_labels_recomputed(harvested):
    out, _ = harvested
    labeller = ReplayReviewer()
    try:
        for p in load_proposals(out):
            again = labeller.label_prefixes(p.privileged)
            assert {h: (a.status, a.blocked, a.reason) for h, a in again.items()} == \
                   {h: (a.status, a.blocked, a.reason) for h, a in p.labels.items()}, p.path.name
    finally:
        labeller.close()


def test_source_meta(harvested):
    out, _ = harvested
    info = json.loads((out / "full" / "eval_info.json").read_text())
    by_seed = {e["seed"]: e for e in info["episodes"]}
    for p in load_proposals(out):
        s = p.source
        ep = by_seed[s["env_seed"]]
        assert set(s) == {"proposer", "checkpoint", "previews", "env_seed", "episode", "step", "decision",
                          "episode_success", "episode_max_stage"}
        assert (s["proposer"], s["checkpoint"], s["previews"]) == ("scripted", None, "simulator")
        assert s["episode"] == ep["index"] and s["decision"] == s["step"] // 16  # full: every 16 steps
        assert (s["episode_success"], s["episode_max_stage"]) == (ep["success"], ep["max_stage"])
        assert p.privileged["episode_seed"] == ep["episode_seed"] and p.privileged["step"] == s["step"]
        assert p.instruction == ep["instruction"]
        assert (p.privileged["task"], p.privileged["variant"], p.privileged["action_mode"]) == \
               (TASK, "clean", "joint")


def test_frames_states_and_chunks_match_a_rerun_of_the_episode(harvested):
    """Re-run each episode in a fresh env on its seed, executing the saved chunks in order: the env's
    frame and simulator state at every decision step are the saved current frame and sim_state (so
    the saved chunks are the ones executed), and the scripted previews are the frames after each
    action."""
    out, _ = harvested
    loaded = load_proposals(out)
    for seed in (1000, 1001):
        props = sorted((p for p in loaded if p.source["env_seed"] == seed), key=lambda p: p.source["step"])
        env = make_env(TASK, cameras=("top",), image_size=SIZE, seed=seed, sim_state=True, max_steps=48)
        td = env.reset()
        frames, states = [td["observation", "image", "top"].numpy()], [td["sim", "state"].numpy()]
        for p in props:
            assert p.source["step"] == len(frames) - 1
            for a in p.privileged["actions"]:
                td["action"] = torch.as_tensor(a, dtype=torch.float32)
                td = env.step(td)
                frames.append(td["next", "observation", "image", "top"].numpy())
                states.append(td["next", "sim", "state"].numpy())
                done = bool(td["next", "done"])
                td = step_mdp(td)
                if done:
                    break
        env.close()
        for p in props:
            t = p.source["step"]
            np.testing.assert_array_equal(p.current["top"], frames[t], err_msg=p.path.name)
            np.testing.assert_array_equal(p.privileged["sim_state"], states[t], err_msg=p.path.name)
            # scripted previews: frame j is the view after action j
            n = min(16, len(frames) - 1 - t)
            np.testing.assert_array_equal(p.previews["top"][:n], np.stack(frames[t + 1:t + 1 + n]))
        # the frames differ over the episode (the check above is not vacuous)
        assert not np.array_equal(frames[0], frames[-1])


def test_existing_proposals_are_refused_and_nothing_is_overwritten(harvested):
    out, _ = harvested

    def digest():
        return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(out.rglob("*")) if p.is_file()}

    before = digest()
    with pytest.raises(FileExistsError, match="out: .*proposal_"):
        harvest_proposals(out=out, proposer="scripted", episodes=1, max_steps=16, image_size=SIZE,
                          progress=False)
    assert digest() == before
    assert not (out / "_staging").exists()
    with pytest.raises(SystemExit, match="harvest-proposals: error: out:"):
        main(["harvest-proposals", "--proposer", "scripted", "--episodes", "1", "--out", str(out), "--quiet"])
    assert digest() == before


@pytest.mark.parametrize("bad", [-1, 1.5, True, "1", None])
def test_bad_per_episode_is_a_value_error_naming_the_field(tmp_path, bad):
    with pytest.raises(ValueError, match=r"per_episode: expected an int >= 0"):
        harvest_proposals(out=tmp_path / "h", proposer="scripted", episodes=1, per_episode=bad, progress=False)
    assert not (tmp_path / "h").exists()  # refused before anything runs


def test_cli_bad_per_episode(tmp_path):
    with pytest.raises(SystemExit, match="per_episode"):
        main(["harvest-proposals", "--proposer", "scripted", "--per-episode", "-2", "--out", str(tmp_path / "h"),
              "--quiet"])


def test_select_is_seeded_and_keeps_per_episode(tmp_path):
    staged = [tmp_path / f"{seed}_{step:05d}.npz" for seed in (7, 11) for step in range(0, 160, 16)]
    pick = _select(staged, 3, np.random.default_rng([0, 7919]))
    assert pick == _select(staged, 3, np.random.default_rng([0, 7919]))  # reproducible
    assert [int(p.stem.split("_")[0]) for p in pick] == [7, 7, 7, 11, 11, 11]
    assert all(p in staged for p in pick)
    by_episode = sorted(staged, key=lambda p: (int(p.stem.split("_")[0]), p.name))  # episodes in seed order
    assert _select(staged, 0, np.random.default_rng(0)) == by_episode
    assert _select(staged, 50, np.random.default_rng(0)) == by_episode  # fewer decisions than asked
    # every decision can be drawn
    seen = {p for s in range(40) for p in _select(staged, 1, np.random.default_rng([s, 7919]))}
    assert seen == set(staged)


class _Fake(TensorDictModuleBase):
    """Writes a chunk (NaN for the elements in ``nan``) and float previews."""

    in_keys = [("observation", "state")]
    out_keys = [CHUNK_KEY, forecast_key("top")]

    def __init__(self, nan=()):
        super().__init__()
        self.nan = set(nan)

    def forward(self, td):
        B = td.shape[0]
        chunk = torch.zeros(B, 16, 14)
        for b in self.nan:
            chunk[b, 3] = float("nan")
        td.set(CHUNK_KEY, chunk)
        td.set(forecast_key("top"), torch.rand(B, 16, 3, 8, 8))
        return td


def _obs(B=3):
    return TensorDict({"observation": {"state": torch.zeros(B, 14),
                                       "image": {"top": torch.randint(0, 255, (B, 3, 8, 8), dtype=torch.uint8)}},
                       "language_instruction": ["do it"] * B, "episode_seed": torch.tensor([[5], [6], [7]][:B]),
                       "sim": {"state": torch.randn(B, 10, dtype=torch.float64),
                               "step": torch.tensor([[0], [16], [32]][:B])}}, batch_size=[B])


def test_harvesting_proposer_stages_valid_proposals_only(tmp_path):
    with pytest.raises(TypeError, match="proposer: expected a TensorDictModuleBase"):
        HarvestingProposer(lambda td: td, tmp_path)
    wrapper = HarvestingProposer(_Fake(nan={1}), tmp_path / "st")
    assert {"episode_seed", ("sim", "state"), ("sim", "step"), "language_instruction",
            ("observation", "image", "top")} <= set(wrapper.in_keys)
    td = _obs()
    out = wrapper(td)
    assert (wrapper.staged, wrapper.invalid) == (2, 1)
    assert sorted(p.name for p in (tmp_path / "st").iterdir()) == ["5_00000.npz", "7_00032.npz"]
    with np.load(tmp_path / "st" / "7_00032.npz") as z:
        meta = json.loads(str(z["meta"]))
        assert meta == {"instruction": "do it", "episode_seed": 7, "step": 32, "cameras": ["top"], "action_stride": 1}
        np.testing.assert_array_equal(z["current__top"], td["observation", "image", "top"][2].numpy())
        prev = out[forecast_key("top")][2]
        np.testing.assert_array_equal(z["previews__top"], (prev.clamp(0, 1) * 255).round().to(torch.uint8).numpy())
        assert z["previews__top"].dtype == np.uint8 and z["actions"].dtype == np.float64
        np.testing.assert_array_equal(z["sim_state"], td["sim", "state"][2].numpy())


def test_real_policy_harvest_has_decoded_previews(tmp_path):
    """The shipped policy's own decisions: decoded previews, uint8 [16, 3, 96, 96]."""
    out = tmp_path / "h"
    rec = harvest_proposals(out=out, proposer="policy", proposer_options={"checkpoint": "tiny-transfer-cube",
                                                                          "bf16": True},
                            episodes=1, seed=1000, per_episode=0, max_steps=65, progress=False)
    loaded = load_proposals(out)
    assert rec["proposals"] == len(loaded) == 2 and rec["invalid"] == 0
    assert (rec["precision"]["bf16"], rec["precision"]["requested"]) == (True, "true")  # bf16 forced on
    assert json.loads((out / "harvest.json").read_text())["precision"] == rec["precision"]
    for p in loaded:
        assert p.source["previews"] == "decoded"
        assert (p.source["proposer"], p.source["checkpoint"]) == ("policy", "tiny-transfer-cube")
        prev = p.previews["top"]
        assert prev.dtype == np.uint8 and prev.shape == (16, 3, 96, 96)
        assert p.current["top"].shape == (3, 96, 96)
        assert prev.std() > 1  # decoded images, not a constant fill
        # the env-rate commands of the shipped policy's chunk (action_stride 4: 16 x 4 env commands)
        stride = p.privileged["action_stride"]
        assert stride == 4 and p.privileged["actions"].shape == (16 * stride, 14)
        assert np.isfinite(p.privileged["actions"]).all()
    # the decision at step 0 sees the episode's first frame
    env = make_env(TASK, cameras=("top",), image_size=96, seed=1000)
    first = env.reset()["observation", "image", "top"].numpy()
    env.close()
    np.testing.assert_array_equal(next(p for p in loaded if p.source["step"] == 0).current["top"], first)

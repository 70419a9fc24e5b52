"""Shipped checkpoints (pact_rl.pretrained): export from a train_wam checkpoint, load by name with
identical actions, the fingerprint / file-type / size checks, the CLI and the evaluate proposer."""

import json
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
import torch

from pact_rl import pretrained

ROOT = Path(__file__).resolve().parents[1]
NAME = "tiny-test"
RECORD = {"commit": "0123456789abcdef", "evaluation": [
    {"task": "transfer_cube", "protocol": "full", "episodes": 4, "successes": 3, "success_rate": 0.75,
     "wilson_95": [0.3, 0.95]}]}


def _normalizer(dim, g):
    from pact_rl.data.normalizers import Normalizer

    return Normalizer("mean_std").load_state_dict(
        {"mode": "mean_std", "eps": 1e-6, "mean": torch.randn(dim, generator=g), "std": 0.5 + torch.rand(dim, generator=g)})


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """A train_wam-style checkpoint step dir (policy/ + a train_state.pt that must never ship), small
    random modules at 32 px; the flow weights are perturbed so that actions depend on them (its
    output heads start at zero)."""
    from pact_rl.modules.actor import save_policy
    from pact_rl.modules.codec import CodecConfig, TiTokVAE
    from pact_rl.modules.flow import FlowConfig, FlowTransformer
    from pact_rl.modules.history import HistoryEncoder, HistoryEncoderConfig
    from pact_rl.modules.history_features import CodecPatchFeatures
    from pact_rl.modules.history_qwen import QwenArch

    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    codec = TiTokVAE(CodecConfig.tiny(image_size=32, patch_size=8, width=32, depth=1, heads=2, decoder_width=32,
                                      decoder_depth=1, decoder_heads=2))
    arch = QwenArch(vision_depth=1, vision_width=32, vision_heads=2, vision_mlp=64, deepstack_layers=(0,),
                    text_layers=1, text_width=32, text_heads=2, text_kv_heads=1, text_head_dim=16, text_mlp=64,
                    mrope_section=(4, 2, 2))
    hcfg = HistoryEncoderConfig.tiny(allocation="1:1:1", image_size=32, qwen_arch=arch, max_instruction_tokens=16,
                                     state_dim=14)
    enc = HistoryEncoder(hcfg, features=CodecPatchFeatures(codec), state_normalizer=_normalizer(14, g))
    flow = FlowTransformer(FlowConfig.tiny(width=32, depth=1, heads=2, time_dim=32, context_dim=enc.context_dim))
    with torch.no_grad():
        for p in flow.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    step = tmp_path_factory.mktemp("run") / "checkpoints" / "step-00000001"
    save_policy(step / "policy", history_encoder=enc, flow=flow, codec=codec, action_normalizer=_normalizer(14, g),
                latent_normalizers={"top": _normalizer(16, g)}, action_stride=3,
                extra={"step": 1, "dataset": {"episodes": 2, "train_episodes": 2, "val_episodes": 0},
                       "train_config": {"model": {"preset": "tiny", "variant": "joint"}}})
    torch.save({"step": 1}, step / "train_state.pt")
    return step


@pytest.fixture(scope="module")
def shipped(ckpt, tmp_path_factory):
    """A registry root holding the fp32 export of ``ckpt`` as NAME."""
    root = tmp_path_factory.mktemp("registry")
    pretrained.export_pretrained(ckpt, NAME, root, record=RECORD, bf16=False)
    return root


def _original(ckpt):
    from pact_rl.modules.actor import load_policy

    return load_policy(ckpt / "policy", steps=2)


def _copy(shipped, tmp_path) -> Path:
    shutil.copytree(shipped / NAME, tmp_path / NAME)
    return tmp_path / NAME


def test_codec_of_a_shipped_name_a_policy_and_a_codec_path(ckpt, shipped, tmp_path):
    """pretrained.codec: the same codec from the shipped name (its history encoder's), the train_wam
    policy directory and the save_codec path; eval mode; an unknown name lists the shipped ones."""
    from pact_rl.modules.codec import codec_fingerprint, load_codec

    want = codec_fingerprint(load_codec(ckpt / "policy" / "codec"))
    by_name = pretrained.codec(NAME, root=shipped)
    assert codec_fingerprint(by_name) == want and not by_name.training
    assert by_name is not None and codec_fingerprint(pretrained.codec(shipped / NAME)) == want
    assert codec_fingerprint(pretrained.codec(ckpt / "policy")) == want
    assert codec_fingerprint(pretrained.codec(ckpt / "policy" / "codec")) == want
    assert codec_fingerprint(pretrained.codec(str(ckpt / "policy" / "codec.safetensors"))) == want
    with pytest.raises(pretrained.CheckpointNotFound, match=f"codec 'nope'.*shipped: {NAME}"):
        pretrained.codec("nope", root=shipped)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no codec"):
        pretrained.codec(tmp_path / "empty")


def test_list_is_empty_without_checkpoints(tmp_path):
    assert pretrained.list(root=tmp_path) == [] and pretrained.list(root=tmp_path / "missing") == []
    (tmp_path / "not-a-checkpoint").mkdir()  # a folder without policy.json is no checkpoint
    assert pretrained.list(root=tmp_path) == []


def test_load_by_name_gives_the_original_actions(ckpt, shipped):
    from pact_rl.modules.actor import PactWAMPolicy

    assert pretrained.list(root=shipped) == [NAME]
    policy = pretrained.load(NAME, root=shipped, steps=2)
    assert isinstance(policy, PactWAMPolicy) and policy.decodes_previews
    codec = policy.history_encoder.features.codec  # stored once, also the previews' decoder
    assert policy.module[2].codec is codec
    diff = pretrained.action_difference(_original(ckpt), policy, seed=3)
    assert diff["action_max_abs"] == 0.0 and diff["preview_max_abs"] == 0.0
    from pact_rl.pretrained.export import example_inputs

    other = pretrained.action_difference(policy, policy, seed=3, inputs=example_inputs(policy, seed=4))
    assert other["action_max_abs"] == 0.0  # same noise -> same actions: the comparison is deterministic


def test_export_holds_safetensors_and_json_only_and_the_codec_once(ckpt, shipped):
    folder = pretrained.path(NAME, root=shipped)
    files = sorted(str(f.relative_to(folder)) for f in folder.rglob("*") if f.is_file())
    assert all(f.endswith((".json", ".safetensors")) for f in files), files
    assert "codec.safetensors" not in files and not any("train_state" in f for f in files)
    meta = pretrained.policy_info(NAME, root=shipped)
    src = json.loads((ckpt / "policy" / "policy.json").read_text())
    assert meta["codec"] == "history" and meta["codec_fingerprint"] == src["codec_fingerprint"]
    assert meta["flow_fingerprint"] == src["flow_fingerprint"] and meta["weights_dtype"] == "float32"
    record = pretrained.info(NAME, root=shipped)
    assert record["commit"] == RECORD["commit"] and record["evaluation"] == RECORD["evaluation"]
    assert record["step"] == 1 and record["dataset"]["episodes"] == 2 and record["train_config"]["model"]
    assert record["export"]["weights_dtype"] == "float32"
    # the policy's time step travels into the shipped folder and back out of load
    assert meta["action_stride"] == 3 and pretrained.load(NAME, root=shipped).action_stride == 3
    # no absolute local path in the shipped record (the export's source is relative to the repository)
    from pact_rl.training import recorded_path

    texts = [v for v in json.dumps(record).split('"') if v.startswith("/")]
    assert not texts, texts
    assert recorded_path(record["export"]["source"]) == (ckpt / "policy").resolve()


def test_tampered_codec_is_a_fingerprint_error(shipped, tmp_path):
    from safetensors.torch import load_file, save_file

    folder = _copy(shipped, tmp_path)
    weights = folder / "history" / "model.safetensors"
    state = load_file(str(weights))
    key = next(k for k in sorted(state) if k.startswith("features.codec.") and state[k].is_floating_point())
    state[key] = state[key] + 1e-3
    save_file(state, str(weights))
    with pytest.raises(ValueError, match=r"the codec .* has fingerprint \w+, policy.json records codec_fingerprint"):
        pretrained.load(NAME, root=tmp_path)


def test_consistently_replaced_flow_is_a_fingerprint_error(ckpt, shipped, tmp_path):
    from pact_rl.modules.flow import load_flow, save_flow

    folder = _copy(shipped, tmp_path)
    flow = load_flow(folder / "flow")
    with torch.no_grad():
        next(flow.parameters()).add_(1e-3)
    save_flow(folder / "flow", flow)  # flow.json agrees with the new weights; policy.json does not
    with pytest.raises(ValueError, match="flow_fingerprint"):
        pretrained.load(folder)


@pytest.mark.parametrize("intruder", ["train_state.pt", "history/qwen/weights.bin", "flow.py"])
def test_files_other_than_safetensors_and_json_are_refused(shipped, tmp_path, intruder):
    folder = _copy(shipped, tmp_path)
    (folder / intruder).write_bytes(b"\x80\x04K\x01.")  # a pickle of 1
    with pytest.raises(ValueError, match="only .json and .safetensors"):
        pretrained.load(NAME, root=tmp_path)


def test_remote_code_config_is_refused(shipped, tmp_path):
    folder = _copy(shipped, tmp_path)
    cfg_file = folder / "history" / "qwen" / "config.json"
    cfg = json.loads(cfg_file.read_text())
    cfg_file.write_text(json.dumps({**cfg, "auto_map": {"AutoConfig": "evil.EvilConfig"}}))
    with pytest.raises(ValueError, match="remote code"):
        pretrained.load(NAME, root=tmp_path)


def test_unknown_name_lists_the_available_ones(shipped):
    for call in (pretrained.load, pretrained.info, pretrained.path):
        with pytest.raises(ValueError, match=rf"unknown pretrained checkpoint 'nope'; available: {NAME}"):
            call("nope", root=shipped)
    with pytest.raises(FileNotFoundError, match=rf"shipped: {NAME}"):
        pretrained.resolve("nope", root=shipped)


def test_size_limit_is_enforced(ckpt, tmp_path):
    with pytest.raises(ValueError, match="exceeds max_bytes"):
        pretrained.export_pretrained(ckpt, NAME, tmp_path, record={}, max_bytes=100_000)
    assert list(tmp_path.iterdir()) == []  # nothing left behind, not even the .partial folder


def test_bf16_export_loads_the_rounded_weights(ckpt, shipped, tmp_path):
    from pact_rl.pretrained.export import round_bf16_

    folder = pretrained.export_pretrained(ckpt, NAME, tmp_path, record={}, bf16=True)
    fp32_bytes = pretrained.check_files(shipped / NAME)
    assert pretrained.check_files(folder) < 0.7 * fp32_bytes
    loaded = pretrained.load(NAME, root=tmp_path, steps=2)
    rounded = _original(ckpt)
    round_bf16_(rounded)
    assert pretrained.action_difference(rounded, loaded)["action_max_abs"] == 0.0
    report = pretrained.check_bf16(ckpt, steps=2)
    assert 0.0 < report["action_max_abs"] < 1.0 and report["rounded_tensors"] > 0


def test_cli_pretrained_list_and_info(shipped, tmp_path, monkeypatch, capsys):
    from pact_rl.cli import main

    monkeypatch.setenv(pretrained.ENV_VAR, str(shipped))
    assert main(["pretrained", "list"]) == 0
    out = capsys.readouterr().out
    assert NAME in out and "step 1" in out and "commit 0123456789ab" in out
    assert "transfer_cube full 3/4 = 75.0%" in out
    assert main(["pretrained", "info", NAME]) == 0
    assert json.loads(capsys.readouterr().out)["commit"] == RECORD["commit"]
    assert main(["pretrained", "list", "--root", str(tmp_path)]) == 0
    assert "no shipped checkpoints" in capsys.readouterr().out
    with pytest.raises(SystemExit, match=f"available: {NAME}"):
        main(["pretrained", "info", "nope"])


def test_policy_proposer_resolves_a_shipped_name(ckpt, shipped, monkeypatch):
    from pact_rl.modules.actor import policy_proposer

    monkeypatch.setenv(pretrained.ENV_VAR, str(shipped))
    policy = policy_proposer("transfer_cube", checkpoint=NAME, cameras=("top",), image_size=32, steps=2)
    assert policy.metadata["name"] == NAME and policy.metadata["format"] == pretrained.PRETRAINED_FORMAT
    by_path = policy_proposer("transfer_cube", checkpoint=str(ckpt / "policy"), image_size=32, steps=2)
    assert by_path.metadata["format"] != pretrained.PRETRAINED_FORMAT  # an existing path is a train_wam checkpoint


def test_shipped_files_are_package_data_and_not_ignored():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "pact_rl.pretrained" in cfg["packages"]
    patterns = cfg["package-data"]["pact_rl.pretrained"]
    assert {"*/*.json", "*/*.safetensors", "*/**/*.json", "*/**/*.safetensors"} <= set(patterns)
    for f in ("tiny-transfer-cube/policy.json", "tiny-transfer-cube/history/model.safetensors",
              "tiny-transfer-cube/history/qwen/tokenizer.json"):
        ignored = subprocess.run(["git", "check-ignore", "-q", f"pact_rl/pretrained/{f}"], cwd=ROOT)
        assert ignored.returncode == 1, f"{f} is git-ignored"


def test_shipped_tiny_transfer_cube_loads_and_acts():
    """The checkpoint in the package loads by name (fingerprints checked), fits the size limit, and
    turns a transfer_cube reset into a chunk of physical joint targets inside the demos' range."""
    from tensordict import TensorDict
    from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv

    from pact_rl.envs import make_env

    assert "tiny-transfer-cube" in pretrained.list()
    folder = pretrained.path("tiny-transfer-cube")
    assert sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) <= pretrained.MAX_BYTES
    assert not [f for f in folder.rglob("*") if f.is_file() and f.suffix not in (".json", ".safetensors")]
    policy = pretrained.load("tiny-transfer-cube", generator=torch.Generator().manual_seed(0), steps=2)
    env = TransformedEnv(SerialEnv(1, lambda: make_env("transfer_cube", cameras=("top",), image_size=96, seed=0)),
                         Compose(InitTracker(), policy.history_transform()))
    td = env.reset()
    chunk = policy(td)["vla_action", "chunk"]
    assert chunk.shape == (1, 16, 14) and torch.isfinite(chunk).all()
    from pact_rl.data.normalizers import Normalizer

    norm = Normalizer.load(folder / "normalizers" / "action.json")
    # physical units, in the demos' distribution: the normalized chunk is O(1), the raw one is not
    # (the waist joints' std is ~1e-5 rad, so a normalized-unit chunk would be ~1e5 std away)
    assert norm.normalize(chunk).abs().max() < 50
    env.close()
    assert isinstance(td, TensorDict)


def test_update_sets_the_one_evaluation_and_ships_a_reviewer(ckpt, tmp_path):
    """--update NAME --eval-info F: F becomes the record's one evaluation, only if it ran the shipped
    weights (checkpoint=NAME); two files, or an evaluation of another checkpoint, are refused with the
    record unchanged."""
    import shutil

    from pact_rl.modules.learned_reviewer import Calibration, ReviewerNet, ReviewerNetConfig, save_reviewer
    from tests.recipe_loader import load_recipe

    ep = load_recipe("export_pretrained")
    root = tmp_path / "registry"
    pretrained.export_pretrained(ckpt, NAME, root, record={"evaluation": None}, bf16=False)
    weights = {f.name: f.read_bytes() for f in (root / NAME).glob("*.safetensors")}
    rev = save_reviewer(tmp_path / "rev", ReviewerNet(ReviewerNetConfig(image_size=32, channels=(8, 16), width=32)),
                        Calibration(approve_threshold=0.3), inputs="previews")

    def write(name, successes, checkpoint):
        info = {"config": {"task": "transfer_cube", "protocol": "pr", "proposer": "policy",
                           "proposer_options": {"checkpoint": checkpoint, "bf16": False}},
                "seeds": [0, 1], "privileged": False, "reviewer": {"name": "learned", "class": "LearnedReviewer"},
                "precision": {"bf16": False, "requested": "auto", "reason": "auto: fp32 (AVX2)", "device": "cpu"},
                "provenance": {"cpu": {"model": "AMD EPYC", "capability": "AVX2", "threads": 2}, "torch": "2.13.0",
                               "checkpoint": {"weights_sha256": "ab" * 32}, "date": "2026-12-20T00:00:00+00:00"},
                "aggregate": {"episodes": 2, "successes": successes, "success_rate": successes / 2,
                              "wilson_95": [0.1, 0.9]}}
        (tmp_path / name).write_text(json.dumps(info))
        return str(tmp_path / name)

    first, second = write("a.json", 1, NAME), write("b.json", 2, str(root / NAME))  # by name, by folder
    ep.main(["--update", NAME, "--out-root", str(root), "--eval-info", first, "--reviewer", str(rev)])
    ep.main(["--update", NAME, "--out-root", str(root), "--eval-info", second])
    record = pretrained.info(NAME, root=root)
    assert isinstance(record["evaluation"], dict) and record["evaluation"]["successes"] == 2  # replaced, not appended
    assert record["evaluation"]["reviewer"] == "learned"
    assert record["evaluation"]["precision"]["bf16"] is False
    assert record["evaluation"]["provenance"]["cpu"]["model"] == "AMD EPYC"  # which CPU computed the figure
    assert record["evaluation"]["provenance"]["weights_sha256"] == "ab" * 32
    assert pretrained.has_reviewer(NAME, root=root)
    assert pretrained.reviewer(NAME, root=root).calibration.approve_threshold == 0.3
    assert {f.name: f.read_bytes() for f in (root / NAME).glob("*.safetensors")} == weights
    other = write("c.json", 0, "runs/wam/checkpoints/step-00001244/policy")  # the training checkpoint: not shipped
    with pytest.raises(SystemExit, match="expected an evaluation of the shipped weights"):
        ep.main(["--update", NAME, "--out-root", str(root), "--eval-info", other])
    with pytest.raises(SystemExit, match="expected one evaluation"):
        ep.main(["--update", NAME, "--out-root", str(root), "--eval-info", first, "--eval-info", second])
    assert pretrained.info(NAME, root=root) == record
    shutil.rmtree(tmp_path / "rev")
    (tmp_path / "rev").mkdir()
    with pytest.raises(FileNotFoundError):  # not a reviewer: nothing copied, the record unchanged
        ep.main(["--update", NAME, "--out-root", str(root), "--reviewer", str(tmp_path / "rev")])
    assert pretrained.info(NAME, root=root) == record


def test_policy_proposer_temperature_option(ckpt):
    """--proposer-option temperature=T sets the sampler's τ (read as a float against the signature);
    a non-positive τ is refused before anything loads."""
    from pact_rl.collectors.proposers import check_proposer_options
    from pact_rl.modules.actor import policy_proposer

    path = str(ckpt / "policy")
    options = check_proposer_options("policy", {"checkpoint": path, "temperature": "0.5"}, what="--proposer-option")
    assert options["temperature"] == 0.5
    policy = policy_proposer("transfer_cube", image_size=32, steps=2, bf16=False, **options)
    assert policy.sampler.temperature == 0.5
    assert policy_proposer("transfer_cube", checkpoint=path, image_size=32, steps=2).sampler.temperature == 1.0
    with pytest.raises(ValueError, match="proposer option temperature: expected a positive finite number"):
        policy_proposer("transfer_cube", checkpoint=str(ckpt / "missing"), image_size=32, temperature=0)


def test_policy_proposer_bf16_option(ckpt, shipped):
    """--proposer-option bf16=false|true|auto: a string "false" is fp32 (it once turned bf16 on), auto is
    the precision rule's choice; anything else is refused before loading. load / load_policy take "auto"."""
    from pact_rl.modules.actor import load_policy, policy_proposer
    from pact_rl.precision import resolve_bf16

    path, auto = str(ckpt / "policy"), resolve_bf16("auto").enabled
    for value, enabled in (("false", False), ("true", True), (False, False), ("auto", auto)):
        policy = policy_proposer("transfer_cube", checkpoint=path, image_size=32, steps=2, bf16=value)
        assert policy.bf16 is enabled and policy.precision.enabled is enabled
    default = policy_proposer("transfer_cube", checkpoint=path, image_size=32, steps=2)
    assert default.precision.requested == "auto" and "CPU capability" in default.precision.reason
    with pytest.raises(ValueError, match="proposer option bf16: expected auto, true or false.*'sometimes'"):
        policy_proposer("transfer_cube", checkpoint=path, image_size=32, steps=2, bf16="sometimes")
    assert load_policy(path, steps=2, bf16="auto").bf16 is auto
    assert pretrained.load(NAME, root=shipped, steps=2, bf16="auto").precision.requested == "auto"
    assert pretrained.load(NAME, root=shipped, steps=2).bf16 is False  # the Python default: fp32

"""World–action model recipe: a CI-sized training run on a recorded dataset (checkpoints with the
codec hash, resume), the composed actor from its checkpoint inside TorchRL envs, and 2-process DDP."""

import functools
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

RECIPES = Path(__file__).resolve().parents[1] / "recipes"

# a very small model at the test dataset's 32 px (one LM layer, one flow layer, 3 history frames)
TINY = ["--set", "model.allocation=1:1:1",
        "--set", 'model.history_overrides.qwen_arch={"vision_depth": 1, "vision_width": 32, "vision_heads": 2, '
                 '"vision_mlp": 64, "deepstack_layers": [0], "text_layers": 1, "text_width": 32, "text_heads": 2, '
                 '"text_kv_heads": 1, "text_head_dim": 16, "text_mlp": 64, "mrope_section": [4, 2, 2]}',
        "--set", "model.history_overrides.max_instruction_tokens=96",
        "--set", 'model.flow_overrides={"width": 32, "depth": 1, "heads": 2, "time_dim": 32}',
        "--set", "train.batch_size=4", "--set", "train.log_every=1", "--set", "train.ckpt_every=2",
        "--set", "eval.windows=4", "--set", "eval.batch_size=4", "--set", "eval.steps=2",
        "--set", "optim.warmup_steps=1", "--set", "train.num_threads=1"]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def train_wam():
    return _load("train_wam")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from pact_rl.data.record import collect
    from pact_rl.modules.codec import CodecConfig, TiTokVAE, save_codec

    tmp = tmp_path_factory.mktemp("wam")
    collect("transfer_cube", out=tmp / "ds", episodes=2, seed=0, cameras=("top",), image_size=32,
            vcodec="libx264")
    torch.manual_seed(0)
    codec = TiTokVAE(CodecConfig.tiny(image_size=32, patch_size=8, width=32, depth=1, heads=2,
                                      decoder_width=32, decoder_depth=1, decoder_heads=2))
    save_codec(tmp / "codec", codec)
    return tmp


def _args(setup, out, *extra):
    return ["--root", str(setup / "ds"), "--codec", str(setup / "codec"), "--out", str(out),
            "--set", f"data.cache_root={json.dumps(str(setup / 'cache'))}", *TINY, *extra]


def test_config_file_matches_dataclass(train_wam):
    on_file = json.loads((RECIPES / "train_wam.json").read_text())
    assert train_wam.config_from_dict(on_file) == train_wam.TrainWAMConfig()


def test_cli_requires_dataset_and_codec(train_wam):
    with pytest.raises(SystemExit):
        train_wam.parse_config(["--codec", "c"])
    with pytest.raises(SystemExit):
        train_wam.parse_config(["--root", "r"])
    with pytest.raises(ValueError, match="unknown field"):
        train_wam.parse_config(["--root", "r", "--codec", "c", "--set", "optim.lrr=1"])


def test_train_resume_and_checkpoint_records_codec_hash(train_wam, setup, tmp_path):
    from pact_rl.modules.codec import codec_fingerprint, load_codec

    out = tmp_path / "run"
    res = train_wam.cli(_args(setup, out, "--max-steps", "2"))
    assert res["step"] == 2 and res["train"]["loss"] > 0
    assert {"action_mse", "psnr@4", "psnr@8", "psnr@12", "psnr@16"} <= set(res["eval"])
    ckpt = Path(res["checkpoint"])
    meta = json.loads((ckpt / "policy" / "policy.json").read_text())
    assert meta["codec_fingerprint"] == codec_fingerprint(load_codec(setup / "codec"))
    assert meta["dataset"]["codec_fingerprint"] == meta["codec_fingerprint"]
    assert (out / "train_wam" / "scalars").exists() or any(out.rglob("*.csv"))  # TorchRL CSV logger
    with pytest.raises(FileExistsError):
        train_wam.cli(_args(setup, out, "--max-steps", "4"))
    res = train_wam.cli(_args(setup, out, "--max-steps", "3", "--resume"))
    assert res["step"] == 3


def test_action_only_variant_trains(train_wam, setup, tmp_path):
    res = train_wam.cli(_args(setup, tmp_path / "ao", "--max-steps", "1", "--set", "model.variant=action_only"))
    assert res["step"] == 1 and "psnr@4" not in res["eval"]


def test_policy_from_checkpoint_in_parallel_env(train_wam, setup, tmp_path):
    from torchrl.data import Unbounded
    from torchrl.envs import Compose, InitTracker, ParallelEnv, TensorDictPrimer, TransformedEnv
    from torchrl.modules import MultiStepActorWrapper

    from pact_rl.modules.actor import PactWAMPolicy, load_policy

    res = train_wam.cli(_args(setup, tmp_path / "run", "--max-steps", "1"))
    policy = load_policy(Path(res["checkpoint"]) / "policy", steps=2)
    assert isinstance(policy, PactWAMPolicy) and policy.num_frames == 3 and policy.decodes_previews
    worker = functools.partial(_worker, policy.num_frames)
    env = ParallelEnv(2, worker, mp_start_method="spawn")
    try:
        actor = MultiStepActorWrapper(policy, n_steps=16)
        td = env.rollout(18, actor)
    finally:
        env.close()
    assert td["action"].shape == (2, 18, 14) and torch.isfinite(td["action"]).all()
    assert td["history", "image", "top"].shape == (2, 18, 3, 3, 32, 32)


def _worker(num_frames):
    from torchrl.data import Unbounded
    from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv

    from pact_rl.envs import make_env
    from pact_rl.modules.actor import history_transform

    env = make_env("transfer_cube", cameras=("top",), image_size=32, max_steps=40)
    return TransformedEnv(env, Compose(
        InitTracker(), history_transform(("top",), num_frames),
        TensorDictPrimer({("vla_action", "chunk"): Unbounded((16, 14)),
                          "counter": Unbounded((1,), dtype=torch.int32)}, default_value=0)))


def test_ddp_two_processes(setup, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PACT_RL_DDP_BACKEND": "gloo"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           str(RECIPES / "train_wam.py"), *_args(setup, out, "--max-steps", "2")]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "2 rank(s)" in proc.stdout and "DDP: replicas in sync across 2 ranks" in proc.stdout
    assert (out / "checkpoints" / "step-00000002" / "policy" / "policy.json").exists()


def test_trained_policy_evaluates_closed_loop(train_wam, setup, tmp_path):
    """The checkpoint as the "policy" proposer of pact_rl.collectors.evaluate, full chunks, 2 workers."""
    from pact_rl.collectors.evaluate import evaluate

    res = train_wam.cli(_args(setup, tmp_path / "run", "--max-steps", "1"))
    info = evaluate(task="transfer_cube", protocol="full", proposer="policy",
                    proposer_options={"checkpoint": str(Path(res["checkpoint"]) / "policy"), "steps": 2},
                    episodes=2, workers=2, seed=0, max_steps=20, image_size=32, cameras=("top",),
                    out=str(tmp_path / "eval"), progress=False)
    assert info["aggregate"]["episodes"] == 2 and len(info["episodes"]) == 2
    assert all(ep["steps"] == 20 for ep in info["episodes"])  # an untrained policy: truncated, not crashed
    assert info["aggregate"]["decisions"] == 4  # 20 steps in chunks of 16: 2 decisions per episode
    assert (tmp_path / "eval" / "eval_info.json").exists()
    with pytest.raises(ValueError, match="image_size"):
        evaluate(task="transfer_cube", protocol="full", proposer="policy",
                 proposer_options={"checkpoint": str(Path(res["checkpoint"]) / "policy")},
                 episodes=1, image_size=48, progress=False)

"""World–action model recipe: a CI-sized training run on a recorded dataset (checkpoints with the
codec hash, resume, exact resume, the per-invocation run record), a small run that must learn, policy
checkpoints (save/load, physical units, codec fingerprint), the composed actor from its checkpoint
inside TorchRL envs, and 2-process DDP."""

import functools
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pact_rl.precision import resolve_bf16
from pact_rl.training import recorded_path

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


from tests.recipe_loader import load_recipe as _load  # noqa: E402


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


def test_bf16_flag_and_config(train_wam):
    """train.bf16: "auto" by default; --bf16 [auto|true|false], --bf16 alone, --no-bf16, --set; bad
    values name the field."""
    base = ["--root", "r", "--codec", "c"]
    assert train_wam.TrainWAMConfig().train.bf16 == "auto"
    for extra, want in (([], "auto"), (["--bf16"], True), (["--bf16", "false"], False), (["--no-bf16"], False),
                        (["--bf16", "auto"], "auto"), (["--set", "train.bf16=true"], True),
                        (["--set", "train.bf16=off"], False)):
        assert train_wam.parse_config(base + extra)[0].train.bf16 == want, extra
    with pytest.raises(ValueError, match="train.bf16: expected auto, true or false.*'sometimes'"):
        train_wam.parse_config(base + ["--set", "train.bf16=sometimes"])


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
    assert meta["dataset"]["env"]["task"] == "transfer_cube"  # what evaluate's task check reads
    from pact_rl.collectors.eval_info import trained_task

    assert trained_task(ckpt / "policy") == "transfer_cube"
    assert (out / "train_wam" / "scalars").exists() or any(out.rglob("*.csv"))  # TorchRL CSV logger
    with pytest.raises(FileExistsError):
        train_wam.cli(_args(setup, out, "--max-steps", "4"))
    res = train_wam.cli(_args(setup, out, "--max-steps", "3", "--resume"))
    assert res["step"] == 3


def _assert_identical(a, b, where=""):
    """Nested dicts / lists of tensors and plain values, equal exactly (``torch.equal`` for tensors)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            _assert_identical(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_identical(x, y, f"{where}[{i}]")
    else:
        assert type(a) is type(b) and (a == b or (a != a and b != b)), f"{where}: {a!r} != {b!r}"


def test_resume_is_exact(train_wam, setup, tmp_path):
    """4 steps straight == the step-2 checkpoint of that run resumed to 4 in a fresh --out: every
    weight, the optimizer moments, the LR schedule, the RNGs and the data position are identical.
    A batch of 64 of the 201 training windows makes an epoch 3 batches, so the resumed run also
    crosses an epoch boundary (step 4 is the first batch of epoch 1)."""
    import shutil

    from pact_rl.modules.flow import load_flow
    from pact_rl.modules.history import load_history_encoder

    common = ("--max-steps", "4", "--set", "train.batch_size=64", "--set", "train.ckpt_every_min=0")
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train_wam.cli(_args(setup, straight, *common))
    shutil.copytree(straight / "checkpoints" / "step-00000002", resumed / "checkpoints" / "step-00000002")
    res = train_wam.cli(_args(setup, resumed, *common, "--resume"))
    assert res["step"] == 4
    logged = [json.loads(line)["step"] for line in (resumed / "metrics.jsonl").read_text().splitlines()
              if "train" in json.loads(line)]
    assert logged == [3, 4]  # it trained steps 3 and 4 only
    a, b = (d / "checkpoints" / "step-00000004" for d in (straight, resumed))
    _assert_identical(load_history_encoder(a / "policy" / "history").state_dict(),
                      load_history_encoder(b / "policy" / "history").state_dict(), "history")
    _assert_identical(load_flow(a / "policy" / "flow").state_dict(), load_flow(b / "policy" / "flow").state_dict(),
                      "flow")
    sa, sb = (torch.load(d / "train_state.pt", weights_only=False) for d in (a, b))
    assert (sa["step"], sa["epoch"], sa["batch_pos"]) == (sb["step"], sb["epoch"], sb["batch_pos"]) == (4, 1, 1)
    assert sa["optimizer"]["state"], "no optimizer moments saved"
    for key in ("optimizer", "torch_rng", "numpy_rng", "model", "ema"):
        _assert_identical(sa[key], sb[key], key)
    # the schedule: the same steps, warm-up end and lr (elapsed seconds are the clock's, not compared)
    _assert_identical({k: v for k, v in sa["scheduler"].items() if k != "elapsed_s"},
                      {k: v for k, v in sb["scheduler"].items() if k != "elapsed_s"}, "scheduler")
    lrs = [g["lr"] for g in sb["optimizer"]["param_groups"]]
    assert lrs == sb["scheduler"]["_last_lr"] and lrs[0] > 0
    # the EMA is on by default: policy/ holds the averaged weights, train_state.pt the raw ones
    assert sb["ema"] is not None and int(sb["ema"]["n_averaged"]) == 4
    raw = sb["model"]["flow"]
    ema_flow = load_flow(b / "policy" / "flow").state_dict()
    assert any(not torch.equal(raw[k], ema_flow[k]) for k in raw if raw[k].is_floating_point())
    assert json.loads((b / "policy" / "policy.json").read_text())["weights"] == "ema"


def test_run_record_per_invocation(train_wam, setup, tmp_path):
    """run.json: one entry per invocation (the first run, then each --resume, with the step it
    resumed from), each with the command, the commit, and the dataset and codec fingerprints."""
    from pact_rl.data.cache import dataset_fingerprint
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.modules.codec import codec_fingerprint, load_codec

    out = tmp_path / "run"
    train_wam.cli(_args(setup, out, "--max-steps", "1"))
    first = json.loads((out / "run.json").read_text())["runs"]
    train_wam.cli(_args(setup, out, "--max-steps", "2", "--resume"))
    runs = json.loads((out / "run.json").read_text())["runs"]
    assert runs[:1] == first and len(runs) == 2
    assert [r["resumed_from_step"] for r in runs] == [None, 1]
    assert ["--resume" in r["command"] for r in runs] == [False, True]
    assert [r["config"]["train"]["max_steps"] for r in runs] == [1, 2]
    fp, codec_fp = dataset_fingerprint(open_dataset(setup / "ds")), codec_fingerprint(load_codec(setup / "codec"))
    for r in runs:
        assert "commit" in r and "dirty" in r
        assert r["dataset"]["fingerprint"] == fp and r["dataset"]["codec_fingerprint"] == codec_fp
        assert r["dataset"]["train_episode_indices"] and r["dataset"]["val_episode_indices"]
        # each invocation's wall time and the machine are read from the record, not from a note
        assert r["finished"] and r["elapsed_s"] > 0 and r["steps"] == r["config"]["train"]["max_steps"]
        assert r["cpu_count"] == os.cpu_count() and r["torch"] == torch.__version__ and r["threads"] >= 1
        assert r["cpu_capability"] == torch.backends.cpu.get_cpu_capability() and "cpu_model" in r
        # the bf16 choice: requested "auto" (the default), resolved once; the config holds what ran
        assert r["precision"] == resolve_bf16("auto").as_dict()
        assert r["config"]["train"]["bf16"] is r["precision"]["bf16"]
    # no absolute local path anywhere in run.json or the checkpoint's policy.json; the recorded
    # dataset root still names the dataset
    policy_json = json.loads(next((out / "checkpoints").glob("step-*/policy/policy.json")).read_text())
    for record in (runs, policy_json):
        assert not _absolute_paths(record), _absolute_paths(record)
    assert recorded_path(runs[0]["dataset"]["root"]) == (setup / "ds").resolve()


def _absolute_paths(value, where="") -> list[str]:
    """Every string in a JSON value that is an absolute path (with where it sits)."""
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _absolute_paths(v, f"{where}.{k}")]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in _absolute_paths(v, f"{where}[{i}]")]
    return [f"{where}: {value}"] if isinstance(value, str) and os.path.isabs(value) else []


# the learning run: TINY with a 3-frame, 12-token history (3 frames at 4 tokens) and the instruction cut
# to 1 token. With TINY's 1:1:1 history and the whole instruction (~76 byte tokens, the same in every
# window) the ~180 context tokens drown the state and image tokens in the flow's cross-attention: after
# 600 such steps the model still ignored its context (train_action_mse 0.95-0.99) for seeds 1-3; with
# this context every one of seeds 0-7 learned (0.15-0.36 at 400 steps, the slowest 0.11-0.15 at 600).
LEARN = ["--max-steps", "600", "--set", "model.allocation=3:0:0", "--set", "model.action_stride=1",
         "--set", "model.history_overrides.max_instruction_tokens=1", "--set", "train.batch_size=8", "--set", "optim.lr=1e-3", "--set", "optim.warmup_steps=10",
         "--set", "train.log_every=100", "--set", "train.ckpt_every=0",
         "--set", "eval.train_windows=32", "--set", "eval.steps=10", "--set", "eval.every=0"]


def _mean_prediction_mse(policy_dir: Path, windows: int) -> float:
    """The normalized action MSE of predicting the train mean (0 in normalized units) on the training
    windows that ``train_action_mse`` scores (``windows`` evenly spaced over the train episodes'
    windows, at the checkpoint's action_stride)."""
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.data.normalizers import Normalizer
    from pact_rl.data.windows import DecodedFrameSource, WindowSampler, WindowSpec

    meta = json.loads((policy_dir / "policy.json").read_text())
    norm = Normalizer.load(policy_dir / "normalizers" / "action.json")
    ds = open_dataset(recorded_path(meta["dataset"]["root"]))
    spec = WindowSpec(history=1, stride=meta["action_stride"], horizon=meta["horizon"])
    sampler = WindowSampler(DecodedFrameSource(ds, decode_video=False), spec, batch_size=1, shuffle=False,
                            episodes=meta["dataset"]["train_episode_indices"])
    pairs = sampler.index.pairs
    pick = pairs[np.linspace(0, len(pairs) - 1, min(windows, len(pairs))).round().astype(int)]
    targets = sampler.make_batch(pick).get(("target", "action"))
    return float(norm.normalize(targets.double()).pow(2).mean())


def test_model_learns_training_windows(train_wam, setup, tmp_path):
    """600 steps of batch 8 on the one training episode drive ``train_action_mse`` (chunks sampled
    with 10 Euler steps vs the recorded actions, normalized) below half of what predicting the mean
    scores on the same windows (0.79; a model that ignores its context samples the marginal: ~1.3).
    Measured 0.11; with the targets shuffled across each training batch, or lr 0, it fails."""
    res = train_wam.cli(_args(setup, tmp_path / "learn", *LEARN))
    baseline = _mean_prediction_mse(Path(res["checkpoint"]) / "policy", 32)
    assert 0.5 < baseline < 1.5 and res["eval"]["train_windows"] == 32
    assert res["eval"]["train_action_mse"] < 0.5 * baseline, (res["eval"], baseline)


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


@pytest.fixture(scope="module")
def trained(train_wam, setup, tmp_path_factory):
    """The policy directory of a 1-step run (its flow still close to its zero-initialized output)."""
    res = train_wam.cli(_args(setup, tmp_path_factory.mktemp("trained") / "run", "--max-steps", "1"))
    return Path(res["checkpoint"]) / "policy"


def _observations(policy, batch: int):
    """``batch`` copies of the first observation of transfer_cube, through the policy's history transform."""
    from torchrl.envs import TransformedEnv

    from pact_rl.envs import make_env

    env = TransformedEnv(make_env("transfer_cube", cameras=("top",), image_size=32, seed=0), policy.history_transform())
    try:
        td = env.reset()
    finally:
        env.close()
    return td.expand(batch).clone()


def test_policy_save_load_gives_identical_actions(trained, tmp_path):
    """A policy saved with save_policy and loaded back acts exactly as before for the same noise. Its
    weights are first randomized, so the actions depend on every weight and not only on the noise."""
    from pact_rl.modules.actor import load_policy, save_policy
    from pact_rl.modules.codec import load_codec

    def act(policy, obs):
        out = policy(obs.clone())
        return out.get(("vla_action", "chunk")), out.get(("forecast", "image", "top"))

    policy = load_policy(trained, steps=2, generator=torch.Generator().manual_seed(0))
    obs = _observations(policy, 2)
    before, _ = act(policy, obs)
    torch.manual_seed(1)
    with torch.no_grad():  # the trained parts (the codec stays: its fingerprint is the flow's contract)
        for p in [*policy.history_encoder.parameters(), *policy.sampler.flow.parameters()]:
            p.add_(0.5 * torch.randn_like(p))
    policy.sampler.generator.manual_seed(0)
    chunk, preview = act(policy, obs)
    assert not torch.allclose(chunk, before), "the randomized weights should change the actions"
    sampler = policy.sampler
    save_policy(tmp_path / "copy", history_encoder=policy.history_encoder, flow=sampler.flow,
                codec=load_codec(trained / "codec"), action_normalizer=sampler.action_normalizer,
                latent_normalizers=sampler.latent_normalizers)
    again = load_policy(tmp_path / "copy", steps=2, generator=torch.Generator().manual_seed(0))
    chunk2, preview2 = act(again, obs)
    assert torch.equal(chunk, chunk2) and torch.equal(preview, preview2)


def test_policy_actions_are_in_physical_units(trained):
    """The action normalizer holds the train episodes' action mean/std, and the sampled chunks come out
    in those units: standardized with those statistics they look like the (almost untrained) flow's
    N(0, 1) noise, where a chunk left in normalized units would sit many std away on some joints."""
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.modules.actor import load_policy

    policy = load_policy(trained, steps=2, generator=torch.Generator().manual_seed(0))
    meta = policy.metadata["dataset"]
    ds = open_dataset(recorded_path(meta["root"]))
    actions = torch.cat([ds.episode(e, decode_video=False).get("action") for e in meta["train_episode_indices"]])
    stats = policy.sampler.action_normalizer.stats
    mean, std = stats["mean"].float(), stats["std"].float()
    assert torch.allclose(mean, actions.double().mean(0).float(), atol=1e-5)
    assert torch.allclose(std, actions.double().std(0, unbiased=False).float(), rtol=1e-3, atol=1e-7)
    assert ((mean.abs() / std) > 3).any(), "the check needs joints whose mean is far from 0 in std units"

    chunk = policy(_observations(policy, 32)).get(("vla_action", "chunk"))  # [32, T, 14]
    assert chunk.shape == (32, policy.horizon, 14)
    scale = std + policy.sampler.action_normalizer.eps  # the std floor (model.action_eps) of the normalizer
    z = ((chunk - mean) / scale).flatten(0, 1)  # [32 T, 14]
    assert (z.mean(0).abs() < 0.3).all(), z.mean(0)
    assert ((z.std(0) > 0.7) & (z.std(0) < 1.4)).all(), z.std(0)


def test_load_policy_refuses_another_codec(trained, tmp_path):
    """A checkpoint whose codec is not the one the flow was trained on (other weights, other
    fingerprint) is refused, naming the fingerprints."""
    import shutil

    from pact_rl.modules.actor import load_policy
    from pact_rl.modules.codec import codec_fingerprint, load_codec, save_codec

    copy = tmp_path / "policy"
    shutil.copytree(trained, copy)
    codec = load_codec(copy / "codec")
    trained_fp = codec_fingerprint(codec)
    with torch.no_grad():
        next(codec.parameters()).add_(1e-3)
    save_codec(copy / "codec", codec)
    with pytest.raises(ValueError, match=rf"fingerprint {codec_fingerprint(codec)}.*codec {trained_fp}"):
        load_policy(copy)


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
    # 20 steps in chunks of 16 policy steps of S env steps: ceil(20 / 16S) decisions per episode
    S = info["action_stride"]
    assert S == 4 and info["aggregate"]["decisions"] == 2 * -(-20 // (16 * S))
    assert (tmp_path / "eval" / "eval_info.json").exists()
    with pytest.raises(ValueError, match="image_size"):
        evaluate(task="transfer_cube", protocol="full", proposer="policy",
                 proposer_options={"checkpoint": str(Path(res["checkpoint"]) / "policy")},
                 episodes=1, image_size=48, progress=False)


# --------------------------------------------------------------------------- DAgger rounds: extra roots, --init
def test_extra_root_and_init_flags(train_wam):
    """--extra-root appends to data.extra_roots (after --set's list), --init sets model.init; a
    data.extra_roots that is not a list of paths names the field."""
    base = ["--root", "r", "--codec", "c"]
    cfg = train_wam.parse_config(base)[0]
    assert cfg.data.extra_roots == [] and cfg.model.init is None
    cfg = train_wam.parse_config(base + ["--set", 'data.extra_roots=["a"]', "--extra-root", "b", "--extra-root", "c",
                                         "--init", "runs/wam/policy"])[0]
    assert cfg.data.extra_roots == ["a", "b", "c"] and cfg.model.init == "runs/wam/policy"
    assert train_wam.parse_config(base + ["--set", "model.init=tiny-transfer-cube"])[0].model.init == "tiny-transfer-cube"
    with pytest.raises(ValueError, match="data.extra_roots: expected a list of dataset directories, got 'a'"):
        train_wam.parse_config(base + ["--set", "data.extra_roots=a", "--extra-root", "b"])


def _copy_dataset(setup, dest: Path, edit=None) -> Path:
    """A copy of the test dataset (the same recording: its caches are shared), ``edit(info)``
    applied to its meta/info.json."""
    import shutil

    shutil.copytree(setup / "ds", dest)
    if edit is not None:
        info_file = dest / "meta" / "info.json"
        info = json.loads(info_file.read_text())
        edit(info)
        info_file.write_text(json.dumps(info, indent=2))
    return dest


def _episode_actions(root, episodes) -> torch.Tensor:
    from pact_rl.data.lerobot import open_dataset

    ds = open_dataset(root)
    return torch.cat([ds.episode(int(e), decode_video=False).get("action") for e in episodes]).double()


def test_extra_root_episodes_are_training_data(train_wam, setup, tmp_path):
    """Every episode of an extra root trains (train windows = data.root's train split's + all of the
    extra root's frames), data.root's split and held-out episodes are unchanged, the normalizers are
    fitted on both, and run.json / policy.json record the extra root."""
    from pact_rl.data.cache import dataset_fingerprint
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.data.normalizers import Normalizer
    from pact_rl.training import portable_path

    extra = _copy_dataset(setup, tmp_path / "extra")
    out = tmp_path / "run"
    with pytest.warns(UserWarning, match=r"data.extra_roots\[0\]: .* holds the same recording as data.root"):
        res = train_wam.cli(_args(setup, out, "--max-steps", "2", "--extra-root", str(extra)))
    assert res["step"] == 2
    main_ds, extra_ds = open_dataset(setup / "ds"), open_dataset(extra)
    record = json.loads((out / "run.json").read_text())["runs"][0]
    dataset = record["dataset"]
    train = dataset["train_episode_indices"]
    assert res["train_windows"] == sum(main_ds.episodes[e]["length"] for e in train) + extra_ds.num_frames
    assert dataset["extra_roots"] == [{"root": portable_path(extra), "episodes": extra_ds.num_episodes,
                                       "fingerprint": dataset_fingerprint(extra_ds),
                                       "env": json.loads((extra / "meta" / "pact_rl.json").read_text())["env"]}]
    assert record["config"]["data"]["extra_roots"] == [portable_path(extra)] and record["init"] is None
    assert dataset["val_episode_indices"] and dataset["train_episodes"] == len(train)
    assert not _absolute_paths(record), _absolute_paths(record)
    policy = Path(res["checkpoint"]) / "policy"
    assert json.loads((policy / "policy.json").read_text())["dataset"]["extra_roots"] == dataset["extra_roots"]
    actions = torch.cat([_episode_actions(setup / "ds", train), _episode_actions(extra, range(extra_ds.num_episodes))])
    mean = Normalizer.load(policy / "normalizers" / "action.json").stats["mean"]
    assert torch.allclose(mean.double(), actions.mean(0), atol=1e-6)
    # resuming without the extra root would train the rest on other data: refused, by name
    with pytest.raises(ValueError, match=r"data.extra_roots: the run .* was started with"):
        train_wam.cli(_args(setup, out, "--max-steps", "3", "--resume"))


def test_extra_root_must_match_the_dataset(train_wam, setup, tmp_path, monkeypatch):
    """An extra root with other cameras, fps or action dim (or data.root itself) fails before any
    training, naming data.extra_roots[i], the field, what was expected and what it holds."""
    def run(*extra):
        return train_wam.cli(_args(setup, tmp_path / "run", "--max-steps", "1", *extra))

    fps = _copy_dataset(setup, tmp_path / "fps", lambda info: info.update(fps=25))
    with pytest.raises(ValueError, match=r"data.extra_roots\[1\]: fps: expected 50 .*got 25"):
        run("--extra-root", str(_copy_dataset(setup, tmp_path / "same")), "--extra-root", str(fps))

    def more_joints(info):
        info["features"]["action"]["shape"] = [16]

    with pytest.raises(ValueError, match=r"data.extra_roots\[0\]: action dim: expected \[14\] .*got \[16\]"):
        run("--extra-root", str(_copy_dataset(setup, tmp_path / "act", more_joints)))

    from pact_rl.data import lerobot

    def other_camera(root):  # the dataset with its camera renamed (in memory: the files name it too)
        ds = real_open(root)
        if Path(root).name == "cam":
            ds.info["features"]["observation.images.left"] = ds.info["features"].pop("observation.images.top")
        return ds

    real_open = lerobot.open_dataset
    monkeypatch.setattr(lerobot, "open_dataset", other_camera)
    with pytest.raises(ValueError, match=r"data.extra_roots\[0\]: data.cameras \['top'\] must be cameras of .*"
                                         r"got \['left'\]"):
        run("--extra-root", str(_copy_dataset(setup, tmp_path / "cam")))
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"data.extra_roots\[0\]: .* is data.root itself"):
        run("--extra-root", str(setup / "ds"))
    assert not (tmp_path / "run").exists()


def test_init_starts_from_the_policy(train_wam, setup, trained, tmp_path):
    """--init loads the policy's history encoder and flow weights and uses its normalizers. At lr 0
    the step leaves the weights where the load put them, so the checkpoint holds the init's exactly;
    the normalizers are the init's although this run's data (an extra root) and eps would fit others.
    run.json records the init; --resume keeps it and refuses another model.init."""
    from pact_rl.modules.flow import load_flow
    from pact_rl.modules.history import load_history_encoder
    from pact_rl.training import portable_path

    extra = _copy_dataset(setup, tmp_path / "extra")
    out = tmp_path / "run"
    args = _args(setup, out, "--init", str(trained), "--extra-root", str(extra), "--set", "optim.lr=0",
                 "--set", "model.action_eps=0.5", "--set", "model.state_eps=0.5")
    with pytest.warns(UserWarning, match="same recording"):
        res = train_wam.cli([*args, "--max-steps", "1"])
    policy = Path(res["checkpoint"]) / "policy"
    _assert_identical(load_history_encoder(trained / "history").state_dict(),
                      load_history_encoder(policy / "history").state_dict(), "history")
    _assert_identical(load_flow(trained / "flow").state_dict(), load_flow(policy / "flow").state_dict(), "flow")

    def normalizers(p):
        return {f: json.loads((p / f).read_text()) for f in ("normalizers/action.json", "normalizers/latents.top.json",
                                                               "history/state_normalizer.json")}

    assert normalizers(policy) == normalizers(trained)
    init_meta = json.loads((trained / "policy.json").read_text())
    want = {"path": portable_path(trained), "flow_fingerprint": init_meta["flow_fingerprint"]}
    runs = json.loads((out / "run.json").read_text())["runs"]
    assert runs[0]["init"] == want and runs[0]["config"]["model"]["init"] == portable_path(trained)
    assert json.loads((policy / "policy.json").read_text())["init"] == want
    assert json.loads((policy / "policy.json").read_text())["flow_fingerprint"] == init_meta["flow_fingerprint"]

    with pytest.warns(UserWarning, match="same recording"):
        res = train_wam.cli([*args, "--max-steps", "2", "--resume"])
    assert res["step"] == 2 and normalizers(Path(res["checkpoint"]) / "policy") == normalizers(trained)
    assert json.loads((out / "run.json").read_text())["runs"][1]["init"] == want
    no_init = [a for a in args if a not in ("--init", str(trained))]
    with pytest.raises(ValueError, match=r"model.init: the run .* was started with model.init .*; resume it with the "
                                         r"same \(got None\)"), pytest.warns(UserWarning):
        train_wam.cli([*no_init, "--max-steps", "3", "--resume"])


def test_init_must_match_the_codec_and_model(train_wam, setup, trained, tmp_path):
    """An init trained on another codec, or with another model config or action stride, fails
    before any cache is built or step trained, naming model.init and what differs."""
    from pact_rl.modules.codec import codec_fingerprint, load_codec, save_codec

    def run(*extra):
        return train_wam.cli(_args(setup, tmp_path / "run", "--max-steps", "1", "--init", str(trained), *extra))

    codec = load_codec(setup / "codec")
    with torch.no_grad():
        next(codec.parameters()).add_(1e-3)
    save_codec(tmp_path / "other_codec", codec)
    with pytest.raises(ValueError, match=rf"model.init: the policy at .* was trained on latents of codec "
                                         rf"{codec_fingerprint(load_codec(setup / 'codec'))}, model.codec .* has "
                                         rf"fingerprint {codec_fingerprint(codec)}"):
        run("--codec", str(tmp_path / "other_codec"))
    with pytest.raises(ValueError, match=r"model.init: .*another flow config \(FlowConfig\).*width: init 32, this run 64"):
        run("--set", 'model.flow_overrides={"width": 64, "depth": 1, "heads": 2, "time_dim": 32}')
    with pytest.raises(ValueError, match=r"model.init: .*another history encoder config \(HistoryEncoderConfig\).*"
                                         r"max_instruction_tokens: init 96, this run 80"):
        run("--set", "model.history_overrides.max_instruction_tokens=80")
    with pytest.raises(ValueError, match=r"model.init: .* has action_stride 4, this run's model.action_stride is 2"):
        run("--set", "model.action_stride=2")
    with pytest.raises(FileNotFoundError, match=r"model.init: .*policy.json not found.*did you mean"):
        run("--init", str(trained.parent))
    with pytest.raises(FileNotFoundError, match="model.init"):
        run("--init", "no-such-policy")
    assert not (tmp_path / "run").exists()

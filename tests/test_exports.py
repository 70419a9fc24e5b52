"""The export contract: every public name the issues promise (functions, classes, CLI subcommands
and flags, JSON fields, TensorDict keys) is importable and usable exactly as the issue writes it.

One test per area; each name below is quoted from an issue text (``issues show N``), by issue.
Issues 13 and 14 (harvest-proposals, LearnedReviewer, the learned reviewer's CLI names, the demo,
train-* subcommands) are at the end.
"""

import importlib
import inspect
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = (4, 8, 12, 16)


def _names(module, names):
    for name in names:
        assert getattr(module, name) is not None, f"{module.__name__}.{name}"


# --------------------------------------------------------------------------- issue 2: envs
def test_envs_entry_points():
    import pact_rl.envs as envs
    from pact_rl.envs.base import BimanualEnvironment, BimanualTask  # noqa: F401
    from pact_rl.envs.replay import SimReplayer  # noqa: F401
    from pact_rl.envs.torchrl_env import BimanualEnv

    assert set(envs.TASKS) == {"transfer_cube", "insertion", "handover", "sorting", "cleanup"}
    assert set(envs.VARIANTS) == {"clean", "randomized"} and set(envs.ACTION_MODES) == {"joint", "ee"}
    assert set(envs.CAMERAS) == {"top", "left_wrist", "right_wrist"}
    # make_dm_env(task, *, variant="clean", cameras=("top", "left_wrist", "right_wrist"),
    #             image_size=96, action_mode="joint", seed=None); make_env(...) takes the same
    want = {"variant": "clean", "cameras": ("top", "left_wrist", "right_wrist"), "image_size": 96,
            "action_mode": "joint", "seed": None}
    for fn in (envs.make_dm_env, BimanualEnv.__init__):
        params = inspect.signature(fn).parameters
        assert "task" in params and params["task"].kind is inspect.Parameter.POSITIONAL_OR_KEYWORD
        for name, default in want.items():
            assert params[name].kind is inspect.Parameter.KEYWORD_ONLY and params[name].default == default
    assert "sim_state" in inspect.signature(BimanualEnv.__init__).parameters  # make_env(..., sim_state=True)
    assert callable(BimanualEnvironment.reset_to_episode)


def test_env_tensordict_keys():
    from pact_rl.envs import make_env

    env = make_env("transfer_cube", cameras=("top", "left_wrist"), image_size=16, seed=0, sim_state=True)
    try:
        td = env.reset()
        keys = set(td.keys(True))
        for key in [("observation", "image", "top"), ("observation", "image", "left_wrist"),
                    ("observation", "state"), "language_instruction", "success", "episode_seed",
                    ("sim", "state"), ("sim", "step")]:
            assert key in keys, key
        assert td["observation", "image", "top"].shape == (3, 16, 16)  # uint8 C×H×W
        assert str(td["observation", "image", "top"].dtype) == "torch.uint8"
        reward_keys = set(env.full_reward_spec.keys(True, True)) | set(env.full_done_spec.keys(True, True))
        assert {"reward", "terminated", "truncated", "done"} <= reward_keys
    finally:
        env.close()


# --------------------------------------------------------------------------- issue 3: data
def test_data_exports(tmp_path):
    import pact_rl.data as data
    from pact_rl.data import DatasetFormatError, LeRobotDataset, open_dataset
    from pact_rl.data import lerobot, record

    assert open_dataset is lerobot.open_dataset and LeRobotDataset is lerobot.LeRobotDataset
    assert DatasetFormatError is lerobot.DatasetFormatError and issubclass(DatasetFormatError, ValueError)
    assert data.restore_frame is record.restore_frame and data.collect is record.collect
    for attr in ("num_episodes", "num_frames", "fps", "cameras", "features"):
        assert isinstance(getattr(LeRobotDataset, attr), property), attr
    assert "tasks" in LeRobotDataset.__dataclass_fields__ and callable(LeRobotDataset.episode)
    with pytest.raises(DatasetFormatError, match="not a LeRobot dataset"):  # usable as written
        data.open_dataset(tmp_path)
    _names(data, data.__all__)
    with pytest.raises(AttributeError):
        data.no_such_name
    # issue 3's other building blocks, where they live
    for module, names in (("windows", ("WindowSpec", "WindowSampler", "DecodedFrameSource", "ConcatFrameSource",
                                       "window_index")),
                          ("cache", ("FeatureCache", "CachedFrameSource")), ("split", ("split_episodes",)),
                          ("normalizers", ("Normalizer", "NormalizerConfig"))):
        _names(importlib.import_module(f"pact_rl.data.{module}"), names)


# --------------------------------------------------------------------------- issues 4-5: modules
def test_modules_exports():
    import pact_rl.modules as m
    from pact_rl.modules.flow_layout import attention_mask, position_layout
    from pact_rl.modules.history_config import history_tokens

    assert m.history_tokens is history_tokens and m.history_tokens("8:6:2") == 256
    assert m.position_layout is position_layout and m.attention_mask is attention_mask
    layout = m.position_layout(2, 1, 3, "joint")
    for field in ("transition", "modality", "view", "slot"):
        assert getattr(layout, field).shape == (2 * (1 + 3),)
    assert tuple(m.attention_mask(layout, "joint").shape) == (8, 8)
    _names(m, ["CodecConfig", "TiTokVAE", "CodecEncoder", "CodecDecoder", "save_codec", "load_codec",
               "codec_fingerprint", "open_latent_cache", "load_titok_checkpoint", "HistoryEncoder",
               "FlowMatchingLoss", "JointFlowSampler", "PactWAMPolicy", "history_transform", "save_policy",
               "load_policy", "VLMReviewer", "ReplayReviewer"])
    assert m.CodecConfig.tiny() is not None and m.CodecConfig.paper() is not None
    from pact_rl.modules.codec import INIT_LOGVAR, latent_grid, locality_weights, open_latent_cache  # noqa: F401
    from pact_rl.modules.codec_titok import codec_to_titok_state_dict, infer_titok_config  # noqa: F401
    from pact_rl.metrics import ssim  # noqa: F401
    from pact_rl.training import apply_override  # noqa: F401

    for name in m.__all__:
        assert getattr(m, name) is not None
    with pytest.raises(AttributeError):
        m.no_such_name


def test_model_tensordict_keys():
    from pact_rl.collectors.proposers import CHUNK_KEY, forecast_key
    from pact_rl.modules.codec import CodecDecoder, CodecEncoder
    from pact_rl.modules.history import CONTEXT_HIDDEN, CONTEXT_MASK

    assert CHUNK_KEY == ("vla_action", "chunk")
    assert forecast_key("top") == ("forecast", "image", "top")
    assert (CONTEXT_HIDDEN, CONTEXT_MASK) == (("context", "hidden"), ("context", "mask"))
    assert inspect.signature(CodecEncoder.__init__).parameters["out_prefix"].default == ("latents",)
    assert inspect.signature(CodecDecoder.__init__).parameters["in_prefix"].default == ("latents",)


# --------------------------------------------------------------------------- issues 6, 11: collectors
def test_collectors_exports():
    import pact_rl.collectors as c
    from pact_rl.collectors.controller import select_prefix

    # R at 12 blocking 8: beta = 8, so only the prefix 4 (A, 4 < 8) is approved
    assert c.select_prefix is select_prefix and c.select_prefix(["A", "A", "R", "A"], [None, None, 8, None]) == 4
    assert c.select_prefix(["A", "A", "R", "A"], {12: 12}) == 8 and c.select_prefix(["A"] * 4, {}) == 16
    for name in c.__all__:
        assert getattr(c, name) is not None
    _names(c, ["Reviewer", "ReviewRequest", "ReviewAnswer", "ReviewFault", "ProposalReview", "CancelToken",
               "review_proposal", "ProposalReviewPlanner", "FixedHorizonPlanner", "make_executor",
               "AbortOnFlag", "AbortableEnv", "ApprovedPrefixActorWrapper", "ScriptedNoisyProposer",
               "KalmanActionSmoother", "boundary_jerk", "evaluate", "EvalConfig", "diagnose_review",
               "save_proposal", "load_proposals", "make_expert_proposals"])
    assert {f for f in c.ProposalReview.__dataclass_fields__} >= {"k", "exception", "faults", "cancelled"}
    assert list(c.ReviewRequest.__dataclass_fields__)[:4] == ["instruction", "current", "previews", "horizon"]
    assert list(c.ReviewAnswer.__dataclass_fields__) == ["status", "blocked", "reason"]
    from pact_rl.modules.reviewers import ReplayReviewer, VLMReviewer

    assert ReplayReviewer.privileged is True and VLMReviewer.privileged is False
    assert callable(ReplayReviewer.label_prefixes)
    params = inspect.signature(VLMReviewer.__init__).parameters
    assert params["token_field"].default == "max_completion_tokens" and params["temperature"].default is None
    assert {"max_tokens", "timeout_s"} <= set(params)
    assert set(VLMReviewer.TOKEN_FIELDS) == {"max_completion_tokens", "max_tokens"}


def test_evaluate_is_the_function_whatever_was_imported_first():
    # pact_rl.collectors.evaluate(...) is the function even after the same-named submodule is
    # imported (the import system binds submodules on their package)
    import pact_rl.collectors as c

    module = importlib.import_module("pact_rl.collectors.evaluate")
    from pact_rl.collectors.evaluate import EvalConfig, evaluate

    assert c.evaluate is evaluate and callable(c.evaluate) and module.EvalConfig is EvalConfig
    from pact_rl.collectors import evaluate as fn

    assert fn is evaluate
    setattr(c, "evaluate", module)  # what the import system does on a first import of the submodule
    assert c.evaluate is evaluate
    assert list(inspect.signature(c.evaluate).parameters)[0] == "config"


def test_pr_and_abort_keys():
    from pact_rl.collectors.execution import ACTION_KEYS, AbortOnFlag, make_executor
    from pact_rl.collectors.planner import CHUNK_KEYS, ENV_CHUNK_KEY
    from pact_rl.envs.commands import LAST_COMMAND_KEY

    params = inspect.signature(AbortOnFlag.__init__).parameters
    assert (params["abort_key"].default, params["aborted_key"].default) == ("abort", "aborted")
    # issue 18: ("vla_action", "chunk") stays the policy's 16 commands; the executors cache the
    # env-rate commands under ("vla_action", "env_chunk") and emit them as "action"
    assert ENV_CHUNK_KEY == ("vla_action", "env_chunk") and CHUNK_KEYS[0] == ENV_CHUNK_KEY
    assert ACTION_KEYS[0] == "action" and LAST_COMMAND_KEY == ("observation", "last_command")
    assert all(k[0] == "pr" for k in CHUNK_KEYS if isinstance(k, tuple) and k != ENV_CHUNK_KEY)
    assert "action_stride" in inspect.signature(make_executor).parameters


def test_eval_info_fields(tmp_path):
    from pact_rl.collectors import evaluate
    from tests.collectors.exec_helpers import HoldProposer, TableReviewer

    info = evaluate(task="transfer_cube", protocol="pr", proposer=HoldProposer(), reviewer=TableReviewer({}, 8),
                    episodes=1, max_steps=4, image_size=16, out=str(tmp_path), progress=False)
    on_disk = json.loads((tmp_path / "eval_info.json").read_text())
    assert set(on_disk) == {"config", "reviewer", "privileged", "precision", "seeds", "action_stride", "wall_s",
                            "aggregate", "episodes", "per_episode", "aggregated", "overall", "provenance"}
    assert on_disk["precision"] is None  # issue 22 §2: the proposer's bf16 choice; HoldProposer has none
    assert on_disk["privileged"] is False and on_disk["reviewer"]["class"] == "TableReviewer"
    assert set(on_disk["reviewer"]) == {"name", "class", "config", "privileged"}
    ep = on_disk["episodes"][0]
    assert {"seed", "success", "steps", "aborted", "exception", "decisions", "termination"} <= set(ep)
    assert {"success_rate", "wilson_95", "mean_approved_horizon", "proposals_per_decision", "retry_exhausted",
            "exception_terminations", "technical_faults", "latency_s"} <= set(on_disk["aggregate"])
    assert set(on_disk["aggregate"]["latency_s"]) == {"proposal", "review", "decision"}
    assert {"p50", "p90", "p99"} <= set(on_disk["aggregate"]["latency_s"]["review"])


def test_diagnose_review_fields():
    from pact_rl.collectors import ReviewAnswer, Reviewer, diagnose_review
    from pact_rl.collectors.diagnostics import SavedProposal

    class Approve(Reviewer):
        def review(self, request):
            return ReviewAnswer("A", None, "ok")

    cur = {"top": np.zeros((3, 8, 8), np.uint8)}
    prev = {"top": np.zeros((16, 3, 8, 8), np.uint8)}
    labels = {h: ReviewAnswer("A" if h <= 8 else "R", None if h <= 8 else h, "") for h in CHECKPOINTS}
    res = diagnose_review([SavedProposal("x", cur, prev, {}, labels)], Approve(), deadline_s=5)
    assert set(res["conditions"]) == {"previews", "current_only", "copied_current"}
    assert res["conditions"]["previews"]["FA"] == 1.0 and res["conditions"]["previews"]["FR"] == 0.0
    assert {"FA", "FR", "failed_prefixes", "qualified_prefixes", "exceptions"} <= set(res["conditions"]["previews"])


# --------------------------------------------------------------------------- the command line
def _parse(argv):
    from pact_rl.cli import build_parser

    return vars(build_parser().parse_args(argv))


def test_cli_subcommands_and_flags():
    from pact_rl.cli import build_parser

    help_text = build_parser().format_help()
    for sub in ("demo", "experts", "collect", "dataset", "tasks", "evaluate", "diagnose-review"):
        assert sub in help_text, sub
    a = _parse(["experts", "--task", "insertion", "--variant", "randomized", "--action-mode", "ee",
                "--episodes", "3", "--seed", "2", "--json", "r.json"])
    assert (a["task"], a["variant"], a["action_mode"], a["episodes"], a["seed"], a["json"]) == \
        ("insertion", "randomized", "ee", 3, 2, "r.json")
    a = _parse(["collect", "--task", "transfer_cube", "--variant", "clean", "--action-mode", "joint",
                "--episodes", "2", "--out", "d", "--seed", "1", "--cameras", "top", "--image-size", "96"])
    assert (a["episodes"], a["out"], a["cameras"], a["image_size"]) == (2, "d", ["top"], 96)
    a = _parse(["dataset", "info", "ROOT", "--json"])
    assert a["root"] == "ROOT" and a["json"] is True
    a = _parse(["evaluate", "--task", "transfer_cube", "--protocol", "pr", "--proposer", "policy",
                "--proposer-option", "checkpoint=runs/p", "--reviewer", "vlm", "--base-url", "http://h/v1",
                "--model", "m", "--api-key-env", "K", "--deadline-s", "10", "--timeout-s", "5",
                "--reviewer-option", "temperature=0", "--inputs", "copied_current", "--max-resamples", "2",
                "--episodes", "50", "--seed", "0", "--workers", "4", "--cameras", "top", "--image-size", "96",
                "--max-steps", "300", "--out", "o", "--record"])
    # KEY=VALUE keeps the value as typed; it is read against the factory's signature later (pact_rl.options)
    assert (a["proposer_option"], a["reviewer_option"]) == ([("checkpoint", "runs/p")], [("temperature", "0")])
    assert (a["deadline_s"], a["timeout_s"], a["protocol"], a["record"]) == (10.0, 5.0, "pr", True)
    for protocol in ("pr", "full", "fixed12", "fixed6"):
        assert _parse(["evaluate", "--protocol", protocol, "--out", "o"])["protocol"] == protocol
    a = _parse(["diagnose-review", "PROPOSALS_DIR", "--reviewer", "replay", "--deadline-s", "9",
                "--timeout-s", "3", "--reviewer-option", "drop_check=false", "--conditions", "previews",
                "--json", "r.json"])
    assert (a["proposals_dir"], a["reviewer"], a["deadline_s"], a["timeout_s"]) == ("PROPOSALS_DIR", "replay", 9.0, 3.0)
    assert a["reviewer_option"] == [("drop_check", "false")]
    assert _parse(["diagnose-review", "D", "--reviewer", "vlm"])["reviewer"] == "vlm"


def test_recipes_exist():
    for name in ("benchmark_env", "benchmark_data", "benchmark_codec", "benchmark_policy", "benchmark_smoothing",
                 "benchmark_train", "train_codec", "train_wam", "evaluate", "export_pretrained"):
        assert (ROOT / "recipes" / f"{name}.py").is_file(), name
    for name in ("train_codec", "train_wam", "evaluate"):
        assert (ROOT / "recipes" / f"{name}.json").is_file(), name


# --------------------------------------------------------------------------- issue 12: learning to control
def test_issue12_names():
    import pact_rl.pretrained as pretrained
    from pact_rl.modules.flow import FlowConfig
    from pact_rl.modules.history import HistoryEncoderConfig

    _names(pretrained, ["load", "list", "info", "path"])  # pact_rl.pretrained.load("tiny-transfer-cube")
    assert isinstance(pretrained.list(), list)
    # observation.state as an optional context input, off in the paper preset
    assert HistoryEncoderConfig.tiny(state_dim=14).context_length == HistoryEncoderConfig.tiny().context_length + 1
    assert HistoryEncoderConfig.paper(qwen_path="q", dinov3_path="d").state_dim == 0
    assert FlowConfig.paper().latent_group == 1  # the paper preset stays the paper
    from pact_rl.cli import build_parser

    a = vars(build_parser().parse_args(["pretrained", "list"]))
    assert a["command"] == "pretrained"


# --------------------------------------------------------------------------- issues 13 and 14
def test_issue13_and_14_names():
    import pact_rl.collectors as collectors
    import pact_rl.modules as modules
    import pact_rl.pretrained as pretrained
    from pact_rl.cli import build_parser
    from pact_rl.collectors.evaluate import REVIEWERS

    _names(collectors, ["harvest_proposals", "HarvestingProposer"])
    _names(modules, ["LearnedReviewer", "ReviewerNet", "ReviewerNetConfig", "save_reviewer", "load_reviewer"])
    _names(pretrained, ["reviewer", "has_reviewer"])
    assert "learned" in REVIEWERS and pretrained.has_reviewer("tiny-transfer-cube")
    assert (ROOT / "recipes" / "train_reviewer.py").is_file() and (ROOT / "recipes" / "pr_table.py").is_file()
    help_text = build_parser().format_help()
    for sub in ("harvest-proposals", "train-codec", "train-wam", "train-reviewer"):
        assert sub in help_text, sub
    from pact_rl.cli import harvest_parser  # built when the command runs (its module needs torch)

    a = vars(harvest_parser().parse_args(["--proposer", "policy", "--proposer-option", "checkpoint=tiny-transfer-cube",
                                          "--episodes", "5", "--out", "DIR"]))
    assert (a["proposer"], a["proposer_option"], a["episodes"], a["out"]) == \
        ("policy", [("checkpoint", "tiny-transfer-cube")], 5, "DIR")
    a = _parse(["evaluate", "--protocol", "pr", "--reviewer", "learned", "--reviewer-option", "checkpoint=C",
                "--out", "o"])
    assert (a["reviewer"], a["reviewer_option"]) == ("learned", [("checkpoint", "C")])
    assert _parse(["diagnose-review", "D", "--reviewer", "learned"])["reviewer"] == "learned"
    assert _parse(["demo", "--expert"])["expert"] is True


def test_issue_18_names():
    """The policy's time step: one config value, saved in the checkpoint, read by every runner."""
    from pact_rl.data.windows import WindowSpec
    from pact_rl.envs.commands import LastCommand, expand_commands  # noqa: F401
    from pact_rl.modules.actor import PactWAMPolicy, StridedCatFrames, history_transform, save_policy  # noqa: F401
    from pact_rl.modules.flow import FlowMatchingLoss
    from tests.recipe_loader import load_recipe

    train_wam = load_recipe("train_wam")
    cfg = train_wam.TrainWAMConfig()
    assert cfg.model.action_stride is None and cfg.model.action_eps == 0.01 and cfg.loss.mask_padding is False
    assert train_wam.action_stride(cfg) == 4 and train_wam.PRESET_STRIDE == {"tiny": 4, "paper": 1}
    assert "action_stride" in inspect.signature(save_policy).parameters
    assert "stride" in inspect.signature(history_transform).parameters
    assert isinstance(PactWAMPolicy.action_stride, property)
    assert WindowSpec(stride=4).span == 64
    assert "mask_padding" in inspect.signature(FlowMatchingLoss.__init__).parameters
    assert FlowMatchingLoss.default_keys.pad_mask == "action_is_pad"

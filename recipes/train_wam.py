"""Train the PACT-WAM world–action model (history encoder + joint flow transformer) on a recorded dataset.

TorchRL sota-implementations style: a typed config (``TrainWAMConfig``, defaults mirrored in
``recipes/train_wam.json``), ``make_*`` builders and one ``main(cfg)`` that reads top to bottom.

Data (``pact_rl.data``): the dataset's seeded train/val episode split; training windows of
``N = history_frames(allocation)`` past frames and ``T = 16`` targets (``WindowSampler``); the
frozen inputs come from two memory-mapped feature caches built once and keyed by the codec's
weights — the codec encoder's patch grid (the history encoder's CPU feature backend) and the
codec's posterior means (the visual flow targets). Actions and latents are normalized with
mean/std ``Normalizer``s fitted on the train split (saved with every checkpoint).

More training data (a DAgger round): ``--extra-root DATASET`` (repeatable, ``data.extra_roots``)
adds datasets whose every episode is a training episode. Each must have the run's cameras, fps,
action and state dims, and gets its own feature caches. One ``ConcatFrameSource`` serves them after
``--root``'s episodes, whose ids stay the same. ``--root``'s split is unchanged (the held-out
evaluation stays on its val episodes), and the normalizers are fitted on every training episode.
``run.json`` / ``policy.json`` list the extra roots under ``dataset.extra_roots``.

DAgger chunk targets (``data.dagger_targets``): ``"visited"`` (the default) trains every window on
the per-frame ``action`` labels at its pair times — in a DAgger rollout each the expert's label at
the state the *policy* reached there; ``"plan"`` takes, in the episodes of datasets recorded with the
expert's open-loop plan (``collect_dagger(plan=True)``: ``plan.action``), a window's target actions
from the plan stored at its frame ``t`` (``pact_rl.data.windows``, module docstring), the other
datasets' (the demonstrations') as before. A dataset whose plans are at another action stride than
``model.action_stride`` is refused before any cache is built; the action normalizer (when not the
init's) is fitted on the same targets (``Normalizer.fit_action_targets``). ``run.json`` records which
datasets had plans (``dataset.dagger_targets``).

Starting from a policy: ``--init POLICY_DIR`` (``model.init``: the ``policy/`` folder of a
checkpoint of this recipe, or a shipped name) loads its history encoder and flow weights (strict;
its codec fingerprint, ``HistoryEncoderConfig``, ``FlowConfig`` and action stride must be this
run's) and uses its action, state and latent normalizers instead of fitting new ones. The EMA
starts from those weights. ``run.json`` records ``"init": {"path", "flow_fingerprint"}``. On
``--resume`` the weights come from the checkpoint, and ``model.init`` must be the run's.

Model: ``HistoryEncoder`` (context h_t) + ``FlowTransformer`` trained end to end with
``FlowMatchingLoss`` (the paper's CFM objective); the codec stays frozen. AdamW β = (0.9, 0.999),
ε = 1e-8, weight decay 0.1, linear warm-up then cosine decay to 1% of the peak at the run's end —
``train.max_steps`` or ``train.time_limit_min``, whichever ends it (``pact_rl.training.LandingSchedule``;
the time budget is summed over resumes), gradient clipping, an EMA of the weights (``ema``: Diffusion
Policy's warm-up, power 0.75, max 0.9999; ``ema.kind=off`` trains without), bf16 autocast
by ``train.bf16``: ``"auto"`` (the default: on only where the device computes bf16 natively — a CPU
with AMX or AVX512_BF16, CUDA with bf16 — since on an AVX2-only CPU bf16 training ran 17x slower
than fp32), ``true`` or ``false``; resolved once at start, printed and saved in ``run.json``
(``"precision"``, ``pact_rl.precision``). Checkpoints ``<out>/checkpoints/step-XXXXXXXX/`` hold ``policy/`` (a complete
``pact_rl.modules.actor.load_policy`` directory: the EMA weights when on, configs, normalizer stats
and the codec with its fingerprint) and ``train_state.pt`` (the raw weights, the EMA, optimizer,
schedule, RNGs, data position); built under ``.partial`` and renamed. ``--resume``
continues from the newest. Metrics go to a TorchRL logger (``CSVLogger`` by default) and
``<out>/metrics.jsonl``; held-out evaluation reports the normalized action MSE of sampled chunks
and the forecast PSNR at steps 4/8/12/16 against the recorded frames.

Data-parallel training: run under ``torchrun --nproc-per-node P recipes/train_wam.py ...``; ranks
split every global batch (``train.batch_size`` windows) and average gradients with DDP (gloo on CPU,
NCCL on CUDA); rank 0 logs, evaluates and writes checkpoints.

    MUJOCO_GL=egl python recipes/train_wam.py --root DATASET --codec CODEC_CKPT --out runs/wam \\
        [--config recipes/train_wam.json] [--set model.variant="action_only" ...] \\
        [--extra-root DATASET ...] [--init POLICY_DIR] \\
        [--max-steps N] [--time-limit-min M] [--bf16 auto|true|false | --no-bf16] [--resume]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from pact_rl import training
from pact_rl.precision import bf16_setting

DEFAULT_CONFIG = Path(__file__).with_suffix(".json")


# ----------------------------------------------------------------------------------------- config
@dataclass
class DataConfig:
    root: str | None = None              # LeRobot v3.0 dataset directory (recorded by pact-rl collect)
    cameras: tuple[str, ...] = ("top",)  # the views the model sees and forecasts, in this order
    val_fraction: float = 0.1
    split_seed: int = 0
    cache_root: str | None = None        # feature caches (default $PACT_RL_CACHE or ~/.cache/pact_rl)
    # more LeRobot datasets whose every episode is training data (e.g. DAgger rounds); same cameras,
    # fps and action dim as root; the held-out episodes stay root's (its split)
    extra_roots: list[str] = field(default_factory=list)
    # a window's target actions in DAgger rollouts: "visited" (the per-frame labels at its pair times,
    # each re-planned at the state the policy reached there) | "plan" (the expert's open-loop plan from
    # the window's frame, in datasets that store it: collect_dagger(plan=True)'s plan.action)
    dagger_targets: str = "visited"

    def __post_init__(self):
        from pact_rl.data.windows import ACTION_TARGETS

        if self.dagger_targets not in ACTION_TARGETS:
            raise ValueError(f"data.dagger_targets: expected one of {', '.join(map(repr, ACTION_TARGETS))}, "
                             f"got {self.dagger_targets!r}")
        if isinstance(self.extra_roots, (str, bytes)) or not isinstance(self.extra_roots, (list, tuple)) \
                or not all(isinstance(r, str) and r for r in self.extra_roots):
            raise ValueError(f"data.extra_roots: expected a list of dataset directories, got {self.extra_roots!r}")
        self.extra_roots = list(self.extra_roots)


@dataclass
class ModelConfig:
    preset: str = "tiny"                 # "tiny" (CPU) | "paper"
    codec: str | None = None             # codec checkpoint (save_codec path, e.g. runs/codec/.../codec)
    allocation: str = "8:6:2"            # history a:b:c of 4/16/64-token images, oldest -> newest
    variant: str = "joint"               # "joint" | "visual_auxiliary" | "action_only"
    qwen_path: str | None = None         # paper preset: local Qwen3-VL-4B directory
    dinov3_path: str | None = None       # paper preset: local DINOv3 ViT-B/16 directory
    use_state: bool = True               # proprioceptive state as a context token (the paper: False)
    state_eps: float = 0.01              # std floor of the state normalizer (some joints barely move)
    # env steps per policy step S: history frames and the 16 target pairs are S frames apart, so a
    # chunk spans 16*S env steps (0.32 s at S=1 and 50 Hz; 1.28 s at S=4). Saved in the policy
    # checkpoint and read from it by everything that runs the policy. None: the preset's,
    # PRESET_STRIDE (tiny 4: the 50 Hz ALOHA sim; paper 1: the paper's benchmarks run at 10-20 Hz,
    # LIBERO's 16 steps = 0.8 s).
    action_stride: int | None = None
    action_eps: float = 0.01             # std floor of the action normalizer (three joints have std ~1e-5)
    # extra HistoryEncoderConfig fields; 80 instruction tokens: the byte tokenizer spends one per byte
    # and the transfer_cube instructions are <= 76 bytes (the preset's 128 covers every task)
    history_overrides: dict = field(default_factory=lambda: {"max_instruction_tokens": 80})
    flow_overrides: dict = field(default_factory=dict)     # extra FlowConfig fields
    # start from this policy's weights and normalizers: the policy/ folder of a train_wam checkpoint
    # or a shipped name (pact_rl.pretrained); its model config and codec must be this run's
    init: str | None = None


@dataclass
class LossConfig:
    lambda_action: float = 1.0
    lambda_visual: float = 1.0
    mask_padding: bool = False           # True: leave pairs past an episode's end out; False: learn the hold
    time_sampling: str = "uniform"       # flow time s: "uniform" | "logit_normal" | "beta" (pi0's)


@dataclass
class OptimConfig:
    lr: float = 3e-4                     # paper: 1e-4 (GPU batch); tiny: scaled up for short CPU runs
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.1
    warmup_steps: int = 100              # paper: 1,000 updates; tiny: ~5% of a short run
    min_lr_ratio: float = 0.01           # the cosine lands here at the run's end (steps or minutes)
    grad_clip: float = 1.0


@dataclass
class TrainSection:
    batch_size: int = 32                 # global batch (split across DDP ranks)
    max_steps: int = 2000
    time_limit_min: float | None = None
    bf16: bool | str = "auto"            # "auto": bf16 where the device computes it natively | true | false
    seed: int = 0
    ckpt_every: int = 250
    ckpt_every_min: float = 10.0         # also checkpoint when this many minutes passed since the last
    keep_ckpts: int = 2
    log_every: int = 10
    device: str = "cpu"
    num_threads: int | None = None
    sdpa_backend: str = "auto"           # see pact_rl.training.autocast
    logger: str = "csv"                  # a torchrl.record.loggers backend: "csv" | "tensorboard" | "wandb" | "mlflow"

    def __post_init__(self):
        self.bf16 = bf16_setting(self.bf16, field="train.bf16")


@dataclass
class EvalConfig:
    every: int = 500                     # 0: only at the end
    windows: int = 64                    # held-out windows per evaluation (evenly spaced)
    batch_size: int = 16
    steps: int = 10                      # Euler steps of the sampler
    seed: int = 0
    train_windows: int = 0               # also score this many training windows (train_action_mse)


@dataclass
class TrainWAMConfig:
    out: str = "runs/wam"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainSection = field(default_factory=TrainSection)
    eval: EvalConfig = field(default_factory=EvalConfig)
    ema: training.EMAConfig = field(default_factory=training.EMAConfig)


PRESET_STRIDE = {"tiny": 4, "paper": 1}


def action_stride(cfg: TrainWAMConfig) -> int:
    """``model.action_stride``, or the preset's when it is None."""
    from pact_rl.modules.actor import check_stride

    s = cfg.model.action_stride
    return check_stride(PRESET_STRIDE.get(cfg.model.preset, 1) if s is None else s, "model.action_stride")


def config_from_dict(d: dict) -> TrainWAMConfig:
    return training.config_from_dict(TrainWAMConfig, d)


def config_to_dict(cfg: TrainWAMConfig) -> dict:
    return dataclasses.asdict(cfg)


def build_parser() -> argparse.ArgumentParser:
    """The recipe's flags (``pact-rl train-wam`` configures the same parser: its name, the config
    defaults in ``--help``)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="JSON config file (its keys replace the defaults listed below)")
    p.add_argument("--root", help="dataset directory (data.root)")
    p.add_argument("--extra-root", action="append", default=[], metavar="DATASET",
                   help="another dataset whose every episode is training data, appended to data.extra_roots "
                        "(repeatable; e.g. a DAgger round's recordings)")
    p.add_argument("--codec", help="codec checkpoint (model.codec)")
    p.add_argument("--out", help="run directory (checkpoints, run.json, metrics)")
    p.add_argument("--init", metavar="POLICY_DIR",
                   help="start from this policy's weights and normalizers: the policy/ folder of a train_wam "
                        "checkpoint or a shipped name (model.init)")
    training.add_budget_arguments(p)  # --max-steps, --time-limit-min, --bf16
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set model.variant=action_only (repeatable)")
    return p


def parse_config(argv=None, parser: argparse.ArgumentParser | None = None) -> tuple[TrainWAMConfig, bool]:
    """(config, resume): ``--config`` file (default the JSON beside this script), then ``--set``
    overrides, then the plain flags (``parser``: default :func:`build_parser`)."""
    p = parser or build_parser()
    a = p.parse_args(argv)
    d = config_to_dict(config_from_dict(training.load_config(a.config)))
    for item in a.set:
        training.apply_override(d, item)
    if a.extra_root and isinstance(d["data"]["extra_roots"], list):  # else DataConfig names the bad value
        d["data"]["extra_roots"] = [*d["data"]["extra_roots"], *a.extra_root]
    for flag, (sec, name) in {"root": ("data", "root"), "codec": ("model", "codec"), "init": ("model", "init"),
                              "max_steps": ("train", "max_steps"),
                              "time_limit_min": ("train", "time_limit_min"), "bf16": ("train", "bf16")}.items():
        if getattr(a, flag) is not None:
            d[sec][name] = getattr(a, flag)
    if a.out is not None:
        d["out"] = a.out
    cfg = config_from_dict(d)
    if cfg.data.root is None:
        p.error("--root DATASET is required (record one with: pact-rl collect --task transfer_cube ...)")
    if cfg.model.codec is None:
        p.error("--codec CODEC_CHECKPOINT is required (train one with recipes/train_codec.py)")
    return cfg, a.resume


# --------------------------------------------------------------------------------------- builders
class LatentWindowSource:
    """A ``FrameSource`` joining the two caches: per frame ``("observation", "features", cam)``
    (the codec patch grid) and ``("observation", "latents", cam)`` (posterior means), plus the
    dataset's actions, states and instruction — and its expert plans, given ``plan`` (the windows'
    ``WindowSpec``, for ``data.dagger_targets="plan"``) where the dataset has them."""

    def __init__(self, feature_cache, latent_cache, dataset, episodes=None, plan=None):
        from pact_rl.data.cache import CachedFrameSource

        self.features = CachedFrameSource(feature_cache, dataset, episodes, feature_key=("observation", "features"),
                                          plan=plan)
        self.latents = CachedFrameSource(latent_cache, dataset, episodes, feature_key=("observation", "latents"))
        self.lengths = self.features.lengths

    def gather(self, episode: int, frames: np.ndarray):
        out = self.features.gather(episode, frames)
        lat = self.latents.gather(episode, frames)
        for cam in self.latents.cache.cameras:
            out.set(("observation", "latents", cam), lat.get(("observation", "latents", cam)))
        return out


def make_models(cfg: TrainWAMConfig, codec, device: str):
    """(HistoryEncoder, FlowTransformer) of the preset, over the codec's patch features."""
    from pact_rl.modules.flow import FlowConfig, FlowTransformer
    from pact_rl.modules.history import HistoryEncoder, HistoryEncoderConfig
    from pact_rl.modules.history_features import CodecPatchFeatures

    m = cfg.model
    cams = tuple(cfg.data.cameras)
    hist_kw = dict(cameras=cams, allocation=m.allocation, image_size=codec.config.image_size)
    if m.preset == "tiny":
        hcfg = HistoryEncoderConfig.tiny(**hist_kw)
    elif m.preset == "paper":
        if not (m.qwen_path and m.dinov3_path):
            raise ValueError("model.preset='paper' needs model.qwen_path and model.dinov3_path (local directories)")
        hcfg = HistoryEncoderConfig.paper(m.qwen_path, m.dinov3_path, **{**hist_kw, "image_size": 256})
    else:
        raise ValueError(f"model.preset: expected 'tiny' or 'paper', got {m.preset!r}")
    if m.use_state:
        hcfg = dataclasses.replace(hcfg, state_dim=14)  # the ViperX pair's joint state
    if m.history_overrides:  # nested dicts (e.g. {"qwen_arch": {"text_layers": 1}}) merge into the preset's
        base = hcfg.to_dict()
        for k, v in m.history_overrides.items():
            base[k] = {**base[k], **v} if isinstance(v, dict) and isinstance(base.get(k), dict) else v
        hcfg = HistoryEncoderConfig.from_dict(base)
    features = CodecPatchFeatures(codec) if hcfg.features == "codec" else None
    encoder = HistoryEncoder(hcfg, features=features)
    fkw = dict(variant=m.variant, num_views=len(cams), latent_tokens=codec.config.latent_tokens,
               latent_dim=codec.config.latent_dim, context_dim=encoder.context_dim, **m.flow_overrides)
    fcfg = FlowConfig.tiny(**fkw) if m.preset == "tiny" else FlowConfig.paper(**fkw)
    return encoder.to(device), FlowTransformer(fcfg).to(device)


def dataset_env(dataset) -> dict | None:
    """The ``"env"`` record ``pact-rl collect`` writes in ``meta/pact_rl.json`` (None without)."""
    meta = Path(dataset.root) / "meta" / "pact_rl.json"
    return json.loads(meta.read_text()).get("env") if meta.is_file() else None


def open_extra_datasets(cfg: TrainWAMConfig, dataset) -> list:
    """The datasets of ``data.extra_roots``, opened and checked against ``dataset`` (``data.root``):
    each has every camera of ``data.cameras`` (at the same image shape), the same fps, action dim
    and state dim. A root that is ``data.root`` itself is refused (its held-out episodes would be
    trained on); one that holds the same recording as another root (equal dataset fingerprints)
    is warned about."""
    import warnings

    from pact_rl.data.cache import dataset_fingerprint
    from pact_rl.data.lerobot import IMAGE_PREFIX, open_dataset

    def shape(ds, key):
        feature = ds.features.get(key)
        return None if feature is None else list(feature["shape"])

    cams = tuple(cfg.data.cameras)
    seen = {dataset_fingerprint(dataset): "data.root"}
    out = []
    for i, root in enumerate(cfg.data.extra_roots):
        where = f"data.extra_roots[{i}]"
        if Path(root).resolve() == Path(dataset.root).resolve():
            raise ValueError(f"{where}: {root} is data.root itself; its held-out episodes would be trained on")
        ds = open_dataset(root)
        missing = [c for c in cams if c not in ds.cameras]
        if missing:
            raise ValueError(f"{where}: data.cameras {list(cams)} must be cameras of {root}: expected cameras "
                             f"including {list(cams)}, got {ds.cameras} (missing {missing})")
        checks = [("fps", dataset.fps, ds.fps), ("action dim", shape(dataset, "action"), shape(ds, "action")),
                  ("state dim", shape(dataset, "observation.state"), shape(ds, "observation.state"))]
        checks += [(f"image shape of camera {c!r}", shape(dataset, IMAGE_PREFIX + c), shape(ds, IMAGE_PREFIX + c))
                   for c in cams]
        for what, want, got in checks:
            if want != got:
                raise ValueError(f"{where}: {what}: expected {want} (that of data.root {dataset.root}), "
                                 f"got {got} ({root})")
        fp = dataset_fingerprint(ds)
        if fp in seen:
            warnings.warn(f"{where}: {root} holds the same recording as {seen[fp]} (dataset fingerprint "
                          f"{fp[:16]}): its episodes are trained on twice", stacklevel=2)
        seen.setdefault(fp, where)
        out.append(ds)
    return out


def init_record_path(init: str | None) -> str | None:
    """``model.init`` as records keep it: an existing path made portable, a shipped name as it is."""
    if init is None:
        return None
    return training.portable_path(init) if Path(init).exists() else init


def policy_normalizers(policy_dir: Path, cams) -> dict:
    """The normalizers a policy directory (written by ``save_policy``, or a shipped folder) holds:
    ``{"action", "state" (the history encoder's; None without), "latents": {cam: ...}}``."""
    from pact_rl.data.normalizers import Normalizer

    policy_dir = Path(policy_dir)
    state = policy_dir / "history" / "state_normalizer.json"
    return {"action": Normalizer.load(policy_dir / "normalizers" / "action.json"),
            "state": Normalizer.load(state) if state.is_file() else None,
            "latents": {c: Normalizer.load(policy_dir / "normalizers" / f"latents.{c}.json") for c in cams}}


# the HistoryEncoderConfig fields that locate pretrained files, not what the weights compute
_LOCATION_FIELDS = ("codec_path", "qwen_path", "dinov3_path")


def _config_difference(init: dict, run: dict, skip=()) -> list[str]:
    init, run = json.loads(json.dumps(init)), json.loads(json.dumps(run))  # tuples as lists, as files hold them
    keys = sorted((set(init) | set(run)) - set(skip))
    return [f"{k}: init {init.get(k)!r}, this run {run.get(k)!r}" for k in keys if init.get(k) != run.get(k)]


def load_init(cfg: TrainWAMConfig, encoder, flow, codec, device: str = "cpu") -> dict:
    """Load ``model.init``'s history encoder and flow weights into ``encoder`` / ``flow`` (strict),
    after checking that it was trained on ``codec``'s latents (``policy.json``'s codec fingerprint)
    with this run's ``HistoryEncoderConfig``, ``FlowConfig`` and ``model.action_stride``. The init
    is read with ``pact_rl.modules.actor.load_policy`` (a train_wam policy directory or a shipped
    name). Returns ``{"path", "flow_fingerprint", "normalizers"}`` (:func:`policy_normalizers`:
    what the run uses instead of fitting its own)."""
    from pact_rl import pretrained
    from pact_rl.modules.actor import load_policy
    from pact_rl.modules.codec import codec_fingerprint
    from pact_rl.modules.flow import flow_fingerprint

    init = cfg.model.init
    try:
        root = pretrained.resolve(init)
    except pretrained.CheckpointNotFound as e:
        raise pretrained.CheckpointNotFound(f"model.init: {e}") from None
    meta_file = root / "policy.json"
    if not meta_file.is_file():
        hint = f" (did you mean {root / 'policy'}?)" if (root / "policy" / "policy.json").is_file() else ""
        raise FileNotFoundError(f"model.init: {meta_file} not found; expected a policy directory (the policy/ "
                                f"folder of a train_wam checkpoint) or a shipped name{hint}")
    meta = json.loads(meta_file.read_text())
    fp = codec_fingerprint(codec)
    if meta.get("codec_fingerprint") != fp:
        raise ValueError(f"model.init: the policy at {init} was trained on latents of codec "
                         f"{meta.get('codec_fingerprint')}, model.codec {cfg.model.codec} has fingerprint {fp}; "
                         "fine-tune it with the codec it was trained on")
    if meta.get("action_stride", 1) != action_stride(cfg):
        raise ValueError(f"model.init: the policy at {init} has action_stride {meta.get('action_stride', 1)}, "
                         f"this run's model.action_stride is {action_stride(cfg)}")
    policy = load_policy(root, map_location=device)
    init_encoder, init_flow = policy.history_encoder, policy.sampler.flow
    for what, a, b, skip in (("history encoder config (HistoryEncoderConfig)", init_encoder.config.to_dict(),
                              encoder.config.to_dict(), _LOCATION_FIELDS),
                             ("flow config (FlowConfig)", init_flow.config.to_dict(), flow.config.to_dict(), ())):
        diff = _config_difference(a, b, skip)
        if diff:
            raise ValueError(f"model.init: the policy at {init} has another {what} than this run's: "
                             + "; ".join(diff) + " (set the model.* fields it was trained with: the train_config "
                             "in its policy.json)")
    encoder.load_state_dict(init_encoder.state_dict(), strict=True)
    flow.load_state_dict(init_flow.state_dict(), strict=True)
    if codec_fingerprint(codec) != fp:  # the encoder's frozen patch features share the run's codec
        raise ValueError(f"model.init: the history encoder of {init} holds another codec than its policy.json "
                         f"records ({fp})")
    info = {"path": init_record_path(init), "flow_fingerprint": meta.get("flow_fingerprint") or flow_fingerprint(init_flow),
            "normalizers": policy_normalizers(root, tuple(cfg.data.cameras))}
    del policy, init_encoder, init_flow
    return info


def check_resumed_init(cfg: TrainWAMConfig, ckpt: Path) -> dict | None:
    """On ``--resume``: ``model.init``, ``data.extra_roots`` and ``data.dagger_targets`` must be the
    ones the run started with (the checkpoint's ``train_config``; other extras or targets would
    change the data the run resumes in); returns the checkpoint's ``"init"`` record (None for a run
    without)."""
    meta = json.loads((ckpt / "policy" / "policy.json").read_text())
    extras = meta.get("train_config", {}).get("data", {}).get("extra_roots", [])
    now = [training.portable_path(r) for r in cfg.data.extra_roots]
    if extras != now:
        raise ValueError(f"data.extra_roots: the run {ckpt.parent.parent} was started with {extras}; "
                         f"resume it with the same (got {now})")
    targets = meta.get("train_config", {}).get("data", {}).get("dagger_targets", "visited")
    if targets != cfg.data.dagger_targets:
        raise ValueError(f"data.dagger_targets: the run {ckpt.parent.parent} was started with {targets!r}; "
                         f"resume it with the same (got {cfg.data.dagger_targets!r})")
    started = meta.get("train_config", {}).get("model", {}).get("init")
    if started != init_record_path(cfg.model.init):
        raise ValueError(f"model.init: the run {ckpt.parent.parent} was started with model.init {started!r}; "
                         f"resume it with the same (got {init_record_path(cfg.model.init)!r})")
    return meta.get("init")


class WAM(torch.nn.Module):
    """The trained parts as one module (what DDP wraps): batch -> loss TensorDict."""

    def __init__(self, encoder, loss):
        super().__init__()
        self.encoder, self.loss = encoder, loss

    def forward(self, td):
        return self.loss(self.encoder(td))


def trainable_parameters(module: torch.nn.Module) -> list[torch.nn.Parameter]:
    seen, out = set(), []
    for p in module.parameters():
        if p.requires_grad and id(p) not in seen:
            seen.add(id(p))
            out.append(p)
    return out


def make_optimizer(params, cfg: OptimConfig, train: TrainSection):
    """AdamW (weight decay on matrices only) and its :class:`pact_rl.training.LandingSchedule`: warm-up,
    then cosine to ``optim.min_lr_ratio`` of the peak at the run's end, ``train.max_steps`` or
    ``train.time_limit_min`` (summed over resumes), whichever comes first."""
    decay = [p for p in params if p.dim() >= 2]
    no_decay = [p for p in params if p.dim() < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}],
                            lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps)
    sched = training.LandingSchedule(
        opt, warmup_steps=cfg.warmup_steps, max_steps=train.max_steps, min_lr_ratio=cfg.min_lr_ratio,
        time_limit_s=60 * train.time_limit_min if train.time_limit_min else None)
    return opt, sched


def model_batch(batch, cams, action_norm, latent_norms, device):
    """WindowSampler batch -> the model's input keys (history features, instruction, normalized targets)."""
    from tensordict import TensorDict

    td = TensorDict({}, batch_size=batch.batch_size)
    for c in cams:
        td.set(("history", "features", c), batch.get(("history", "observation", "features", c)).float())
        td.set(("target", "latents", c), latent_norms[c].normalize(batch.get(("target", "observation", "latents", c))))
    td.set(("target", "action"), action_norm.normalize(batch.get(("target", "action"))))
    td.set("action_is_pad", batch.get("action_is_pad"))
    state = batch.get(("history", "observation", "state"), None)
    if state is not None:  # the current state, in physical units (the encoder normalizes it)
        td.set(("observation", "state"), state[:, -1].float())
    td.set("language_instruction", batch.get("language_instruction"))
    return td.to(device)


def global_batches(sampler, batch_size: int, rank: int, world: int, seed: int, epoch: int, start: int = 0):
    """This rank's share of every global batch of epoch ``epoch`` (the same permutation on every rank)."""
    pairs = sampler.index.pairs
    order = np.random.default_rng([seed, epoch]).permutation(len(pairs))
    nb = len(pairs) // batch_size
    for b in range(start, nb):
        idx = order[b * batch_size:(b + 1) * batch_size][rank::world]
        yield b, sampler.make_batch(pairs[idx])


def make_logger(cfg: TrainWAMConfig):
    from torchrl.record.loggers import get_logger

    return get_logger(cfg.train.logger, logger_name=str(Path(cfg.out)), experiment_name="train_wam")


# ------------------------------------------------------------------------------------- evaluation
def evaluate_all(encoder, flow, codec, val_sampler, train_sampler, frames_source, cams, action_norm, latent_norms,
                 cfg: "TrainWAMConfig") -> dict:
    """``evaluate`` on the held-out windows, plus ``train_action_mse`` on ``eval.train_windows``
    training windows (a model that learns drives it far below the held-out figure and below 1)."""
    res = evaluate(encoder, flow, codec, val_sampler, frames_source, cams, action_norm, latent_norms, cfg) \
        if val_sampler else {}
    if cfg.eval.train_windows:
        tr = evaluate(encoder, flow, codec, train_sampler, None, cams, action_norm, latent_norms, cfg,
                      windows=cfg.eval.train_windows)
        res.update(train_action_mse=tr["action_mse"], train_windows=tr["windows"])
    return res


def run_record(cfg: "TrainWAMConfig", argv, dataset_info: dict, precision=None, init: dict | None = None) -> dict:
    """What reproduces a run: the command, the resolved config, the dataset and codec fingerprints,
    the bf16 choice (``precision``: a ``pact_rl.precision.Bf16Choice``; what was requested and
    why), the ``model.init`` it started from (``init``: ``{"path", "flow_fingerprint"}``, None without),
    the git commit (and whether the tree had uncommitted changes) and the machine; no absolute
    local path (``pact_rl.training.portable_path``). ``elapsed_s`` / ``steps`` are filled in as
    the invocation goes (:func:`update_run_record`)."""
    import subprocess
    import sys

    def git(*a):
        try:
            return subprocess.run(["git", *a], capture_output=True, text=True, timeout=10,
                                  cwd=Path(__file__).resolve().parent).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    config = recorded_config(cfg)
    command = training.portable_command([sys.executable, *(sys.argv if argv is None else [__file__, *argv])])
    return {"command": command, "config": config, "dataset": dataset_info, "init": init,
            "precision": None if precision is None else precision.as_dict(), "commit": git("rev-parse", "HEAD") or None,
            "dirty": bool(git("status", "--porcelain", "--untracked-files=no")), **training.machine_record(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "elapsed_s": 0.0, "steps": 0, "finished": False}


def recorded_config(cfg: "TrainWAMConfig") -> dict:
    """The config as records keep it: its paths portable (``pact_rl.training.portable_path``)."""
    config = config_to_dict(cfg)
    config["out"] = training.portable_path(cfg.out)
    for sec, name in (("data", "root"), ("data", "cache_root"), ("model", "codec"), ("model", "qwen_path"),
                      ("model", "dinov3_path")):
        config[sec][name] = training.portable_path(config[sec][name])
    config["data"]["extra_roots"] = [training.portable_path(r) for r in config["data"]["extra_roots"]]
    config["model"]["init"] = init_record_path(config["model"]["init"])
    return config


def update_run_record(out: Path, *, elapsed_s: float, step: int, finished: bool = False) -> None:
    """Write this invocation's wall time so far (``elapsed_s``, training loop only) and the step it
    reached into the last entry of ``<out>/run.json``."""
    record_file = out / "run.json"
    runs = json.loads(record_file.read_text())["runs"]
    runs[-1].update(elapsed_s=round(float(elapsed_s), 3), steps=int(step), finished=bool(finished))
    from pact_rl.modules.checkpoint import atomic_write

    atomic_write(record_file, lambda p: p.write_text(json.dumps({"runs": runs}, indent=2) + "\n"))


@torch.no_grad()
def evaluate(encoder, flow, codec, val_sampler, frames_source, cams, action_norm, latent_norms,
             cfg: TrainWAMConfig, windows: int | None = None) -> dict:
    """Held-out metrics on ``eval.windows`` evenly spaced windows: ``action_mse`` (normalized units,
    sampled chunk vs recorded actions; predicting the train mean scores ~1) and, for joint models
    given ``frames_source``, ``psnr@h`` of the decoded forecast at steps h = 4, 8, 12, 16 against
    the recorded frames."""
    from pact_rl.metrics import psnr
    from pact_rl.modules.flow import JointFlowSampler

    was = encoder.training, flow.training
    encoder.eval(), flow.eval()
    pairs = val_sampler.index.pairs
    n_windows = cfg.eval.windows if windows is None else windows
    pick = pairs[np.linspace(0, len(pairs) - 1, min(n_windows, len(pairs))).round().astype(int)]
    gen = torch.Generator(device=cfg.train.device).manual_seed(cfg.eval.seed)
    joint = flow.config.variant == "joint" and frames_source is not None
    sampler = JointFlowSampler(flow, cameras=cams if flow.config.has_visual else None, action_normalizer=None,
                               latent_normalizer=None, steps=cfg.eval.steps, generator=gen)
    se, n, ps = 0.0, 0, {h: [] for h in (4, 8, 12, 16)}
    for i in range(0, len(pick), cfg.eval.batch_size):
        chunk = pick[i:i + cfg.eval.batch_size]
        batch = val_sampler.make_batch(chunk)
        td = model_batch(batch, cams, action_norm, latent_norms, cfg.train.device)
        with training.autocast(cfg.train.device, cfg.train.bf16, cfg.train.sdpa_backend):
            out = sampler(encoder(td))
        se += float((out.get(("vla_action", "chunk")).float() - td.get(("target", "action"))).pow(2).sum())
        n += td.get(("target", "action")).numel()
        if not joint:
            continue
        target_frames = batch.get(("target", "frame")).numpy()  # [b, T], clipped at the episode's end
        for c in cams:
            z = latent_norms[c].denormalize(out.get(("forecast", "latents", c)).float())  # [b, T, K, d]
            for j, (e, t) in enumerate(chunk):
                truth = frames_source.gather(int(e), target_frames[j]).get(("observation", "image", c))
                pred = codec.decode(z[j].to(next(codec.parameters()).device)).cpu()  # [T, 3, S, S]
                for h in ps:
                    ps[h].append(float(psnr(pred[h - 1:h], truth[h - 1:h].float() / 255.0)[0]))
    encoder.train(was[0]), flow.train(was[1])
    res = {"action_mse": se / max(1, n), "windows": int(len(pick))}
    if joint:
        res.update({f"psnr@{h}": float(np.mean(v)) for h, v in ps.items()})
    return res


# ------------------------------------------------------------------------------------ checkpoints
def policy_modules(encoder, flow, ema):
    """(history encoder, flow) as evaluated and saved: the EMA's when ``ema`` is on, else the raw ones."""
    return (ema.module["history"], ema.module["flow"]) if ema is not None else (encoder, flow)


def save_checkpoint(cfg, encoder, flow, codec, action_norm, latent_norms, opt, sched, step, epoch, batch_pos,
                    dataset_info: dict, ema=None, init: dict | None = None) -> Path:
    """``policy/`` holds the weights a user runs (the EMA's, when on); ``train_state.pt`` the raw
    weights, the EMA state, optimizer, schedule, RNGs and data position (what ``--resume`` needs).
    ``init``: the ``model.init`` record (``policy.json``'s ``"init"``; None without)."""
    from pact_rl.modules.actor import save_policy

    p_encoder, p_flow = policy_modules(encoder, flow, ema)

    def write(partial: Path) -> None:
        save_policy(partial / "policy", history_encoder=p_encoder, flow=p_flow, codec=codec,
                    action_normalizer=action_norm, latent_normalizers=latent_norms,
                    action_stride=action_stride(cfg),
                    extra={"dataset": dataset_info, "step": step, "train_config": recorded_config(cfg),
                           "weights": "ema" if ema is not None else "raw", "init": init})
        torch.save({"step": step, "epoch": epoch, "batch_pos": batch_pos, "optimizer": opt.state_dict(),
                    "model": {"history": encoder.state_dict(), "flow": flow.state_dict()},
                    "ema": None if ema is None else ema.state_dict(),
                    "scheduler": sched.state_dict(), "torch_rng": torch.get_rng_state(),
                    "numpy_rng": np.random.get_state()}, partial / "train_state.pt")

    return training.commit_checkpoint(cfg.out, step, write, cfg.train.keep_ckpts)


def load_checkpoint(path: Path, encoder, flow, opt, sched, ema=None):
    state = torch.load(path / "train_state.pt", weights_only=False)
    if "model" not in state:
        raise ValueError(f"--resume: {path} was written before train_state.pt kept the raw weights; "
                         "start a new run (its policy/ folder still loads as a policy)")
    encoder.load_state_dict(state["model"]["history"])
    flow.load_state_dict(state["model"]["flow"])
    if (ema is None) != (state.get("ema") is None):
        raise ValueError(f"ema.kind: the checkpoint {path} was trained with the EMA "
                         f"{'off' if state.get('ema') is None else 'on'}; resume it with the same ema.kind")
    if ema is not None:
        ema.load_state_dict(state["ema"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])
    return int(state["step"]), int(state["epoch"]), int(state["batch_pos"])


# ------------------------------------------------------------------------------------------- main
def _distributed() -> tuple[int, int]:
    """(rank, world size); initializes the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() and os.environ.get("PACT_RL_DDP_BACKEND") != "gloo"
                                else "gloo")
    return (dist.get_rank(), dist.get_world_size()) if world > 1 else (0, 1)


def main(cfg: TrainWAMConfig, resume: bool = False, argv=None) -> dict:
    """Train; returns {"step", "train": last logged terms, "eval": last evaluation, "checkpoint",
    "windows_per_s", "codec_fingerprint", "precision" (the bf16 choice, as run.json records it),
    "train_windows" (data.root's train split's plus every extra root's)}."""
    from tqdm import tqdm

    from pact_rl.data.cache import FeatureCache, dataset_fingerprint
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.data.normalizers import Normalizer
    from pact_rl.data.split import split_episodes
    from pact_rl.data.windows import ConcatFrameSource, DecodedFrameSource, WindowSampler, WindowSpec, check_plan
    from pact_rl.modules.codec import codec_fingerprint, load_codec, open_latent_cache
    from pact_rl.modules.flow import FlowMatchingLoss
    from pact_rl.modules.history_config import parse_allocation

    os.environ.setdefault("MUJOCO_GL", "egl")
    cfg, precision = training.resolve_precision(cfg)  # train.bf16 "auto" -> the bool this run uses
    rank, world = _distributed()
    if cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    if cfg.train.batch_size % world:
        raise ValueError(f"train.batch_size: expected a multiple of the {world} DDP ranks, got {cfg.train.batch_size}")
    torch.manual_seed(cfg.train.seed)
    np.random.seed(cfg.train.seed)
    out = Path(cfg.out)
    device = cfg.train.device
    cams = tuple(cfg.data.cameras)
    stride = action_stride(cfg)  # a bad value fails here, before any cache is built

    # data: split, frozen caches (rank 0 builds them, the others wait and open), normalizers
    ds = open_dataset(cfg.data.root)
    missing = [c for c in cams if c not in ds.cameras]
    if missing:
        raise ValueError(f"data.cameras: {missing} are not cameras of {cfg.data.root} (it has {ds.cameras})")
    extra_ds = open_extra_datasets(cfg, ds)  # every episode of these is training data
    split = split_episodes(ds.root, val_fraction=cfg.data.val_fraction, seed=cfg.data.split_seed)
    codec = load_codec(cfg.model.codec, map_location=device)
    codec.requires_grad_(False).eval()
    fp = codec_fingerprint(codec)
    encoder, flow = make_models(cfg, codec, device)
    a, b, c = parse_allocation(cfg.model.allocation)
    spec = WindowSpec(history=a + b + c, stride=stride, horizon=flow.config.horizon)
    # data.dagger_targets="plan": the datasets' plans must be at this run's stride (before any cache)
    plan_spec, plan_roots = None, []
    if cfg.data.dagger_targets == "plan":
        plan_spec = spec
        for where, d in (("data.root", ds), *((f"data.extra_roots[{i}]", d) for i, d in enumerate(extra_ds))):
            if check_plan(d, spec, where) is not None:
                plan_roots.append(training.portable_path(d.root))
        if not plan_roots and rank == 0:
            import warnings

            warnings.warn("data.dagger_targets='plan', but no dataset holds the expert's plans (plan.action, "
                          "written by collect_dagger(plan=True)): every window takes the per-frame labels",
                          stacklevel=2)
    resume_ckpt = training.latest_checkpoint(out) if resume else None
    if resume and resume_ckpt is None:
        raise FileNotFoundError(f"--resume: no checkpoint under {training.checkpoint_dir(out)}")
    if not resume and training.latest_checkpoint(out) is not None:
        raise FileExistsError(f"{training.checkpoint_dir(out)} holds checkpoints of an earlier run; pass "
                              "--resume to continue it, or another --out")
    # model.init: its weights now (the EMA below starts from them) and its normalizers; a resumed run
    # has the weights in its checkpoint and the init's normalizers in the checkpoint's policy/
    init_info, init_norms = None, None
    if resume_ckpt is not None:
        init_info = check_resumed_init(cfg, resume_ckpt)
        if cfg.model.init is not None:
            init_norms = policy_normalizers(resume_ckpt / "policy", cams)
    elif cfg.model.init is not None:
        init_info = load_init(cfg, encoder, flow, codec, device)
        init_norms = init_info.pop("normalizers")

    def open_caches(dataset):
        feats = FeatureCache.open_or_build(
            dataset, encoder.features, config=encoder.features.cache_config(), name="codec-grid",
            cache_root=cfg.data.cache_root, cameras=cams, device=device, dtype=torch.bfloat16,
            progress=rank == 0)
        lats = open_latent_cache(dataset, codec, cameras=cams, cache_root=cfg.data.cache_root, progress=rank == 0)
        return feats, lats

    if rank == 0:  # rank 0 builds the caches once; the other ranks open them after the barrier
        caches = [open_caches(d) for d in (ds, *extra_ds)]
    if world > 1:
        dist.barrier()
        if rank != 0:
            caches = [open_caches(d) for d in (ds, *extra_ds)]
    sources = [LatentWindowSource(f, lat, d, plan=plan_spec) for (f, lat), d in zip(caches, (ds, *extra_ds))]
    # one source: data.root's episodes keep their ids, each extra root's follow (ConcatFrameSource)
    source = ConcatFrameSource(sources) if extra_ds else sources[0]
    extra_episodes = [e for i in range(1, len(sources)) for e in source.global_episodes(i)]
    train_episodes = [*split.train, *extra_episodes]
    train_sampler = WindowSampler(source, spec, batch_size=cfg.train.batch_size, seed=cfg.train.seed,
                                  episodes=train_episodes, drop_last=True, action_targets=cfg.data.dagger_targets)
    val_sampler = WindowSampler(source, spec, batch_size=cfg.eval.batch_size, shuffle=False,
                                episodes=split.val, action_targets=cfg.data.dagger_targets) if split.val else None
    if init_norms is not None:  # the inputs and targets the init's weights were trained on
        action_norm, latent_norms = init_norms["action"], init_norms["latents"]
        if encoder.config.state_dim:
            encoder.state_normalizer = init_norms["state"]
    else:
        action_norm = Normalizer(eps=cfg.model.action_eps)
        if plan_roots:  # the windows' targets: the plans where stored, the per-frame labels elsewhere
            action_norm.fit_action_targets(source, train_episodes, spec.horizon)
        else:
            action_norm.fit_from_source(source, "action", train_episodes)
        if encoder.config.state_dim:
            encoder.state_normalizer = Normalizer(eps=cfg.model.state_eps).fit_from_source(
                source, ("observation", "state"), train_episodes)
        latent_norms = {c: Normalizer().fit_from_source(source, ("observation", "latents", c), train_episodes)
                        for c in cams}
    frames_source = DecodedFrameSource(ds, split.val) if split.val else None
    dataset_info = {"root": training.portable_path(ds.root), "episodes": ds.num_episodes,
                    "train_episodes": len(split.train), "val_episodes": len(split.val),
                    "codec_fingerprint": fp, "fingerprint": dataset_fingerprint(ds), "train_episode_indices": [int(e) for e in split.train],
                    "val_episode_indices": [int(e) for e in split.val]}
    if (Path(ds.root) / "meta" / "pact_rl.json").is_file():  # pact-rl collect's env record: the task the policy learns
        dataset_info["env"] = dataset_env(ds)
    dataset_info["extra_roots"] = [{"root": training.portable_path(d.root), "episodes": d.num_episodes,
                                    "fingerprint": dataset_fingerprint(d), "env": dataset_env(d)} for d in extra_ds]
    if plan_spec is not None:  # which datasets' windows took the expert's plans as their targets
        dataset_info["dagger_targets"] = {"mode": "plan", "roots_with_plans": plan_roots}

    loss_module = FlowMatchingLoss(flow, cameras=cams if flow.config.variant != "action_only" else None,
                                   lambda_action=cfg.loss.lambda_action, lambda_visual=cfg.loss.lambda_visual,
                                   mask_padding=cfg.loss.mask_padding, time_sampling=cfg.loss.time_sampling)
    wam = WAM(encoder, loss_module)
    params = trainable_parameters(wam)
    opt, sched = make_optimizer(params, cfg.optim, cfg.train)
    pair = torch.nn.ModuleDict({"history": encoder, "flow": flow})
    ema = training.make_ema(pair, cfg.ema)  # the weights checkpoints save as the policy
    step, epoch, batch_pos = 0, 0, 0
    if resume:
        step, epoch, batch_pos = load_checkpoint(resume_ckpt, encoder, flow, opt, sched, ema)
        if rank == 0:
            print(f"resumed from {resume_ckpt} at step {step}")
    # static_graph: the loss module reaches the flow weights through TorchRL's functional parameter
    # container as well as the module, which plain DDP counts twice ("mark a variable ready only once")
    model = torch.nn.parallel.DistributedDataParallel(wam, static_graph=True) if world > 1 else wam

    logger = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=2))
        record_file = out / "run.json"  # one entry per invocation (the first run, then every --resume)
        runs = json.loads(record_file.read_text())["runs"] if resume and record_file.exists() else []
        runs.append({**run_record(cfg, argv, dataset_info, precision, init_info),
                     "resumed_from_step": step if resume else None})
        record_file.write_text(json.dumps({"runs": runs}, indent=2) + "\n")
        logger = make_logger(cfg)
        n_params = sum(p.numel() for p in params)
        print(f"precision: {precision.reason}")
        extra = "".join(f" + {d.num_episodes} of {d.root}" for d in extra_ds)
        print(f"dataset {ds.root}: {len(train_sampler.index)} train windows ({len(split.train)} episodes{extra}), "
              f"{len(val_sampler.index) if val_sampler else 0} held-out; cameras {list(cams)}; history "
              f"{cfg.model.allocation} (N={spec.history}, action_stride {spec.stride}); variant {flow.config.variant}; "
              f"{n_params / 1e6:.2f} M trainable params; codec {fp}; {world} rank(s)")
        if init_info is not None:
            print(f"init: {init_info['path']} (flow {init_info['flow_fingerprint']}): its weights"
                  f"{' (in the checkpoint)' if resume else ''} and normalizers")
    metrics_log = out / "metrics.jsonl"
    t0 = time.perf_counter()
    sched.start()  # the time budget (train.time_limit_min) counts the training loop, summed over resumes
    terms, evals, ckpt, seen = {}, {}, None, 0
    t_ckpt = t0
    t_log, seen_log = t0, 0
    wam.train()
    bar = tqdm(total=cfg.train.max_steps, initial=step, desc="train wam", unit="step", disable=rank != 0)
    stop = False
    while not stop:
        for batch_pos, batch in global_batches(train_sampler, cfg.train.batch_size, rank, world,
                                               cfg.train.seed, epoch, batch_pos):
            td = model_batch(batch, cams, action_norm, latent_norms, device)
            with training.autocast(device, cfg.train.bf16, cfg.train.sdpa_backend):
                losses = model(td)
            loss = sum(v for k, v in losses.items() if k.startswith("loss_"))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip))
            opt.step()
            sched.step()
            if ema is not None:
                ema.update_parameters(pair)
            step += 1
            seen += len(td) * world
            bar.update(1)
            if rank == 0 and (step % cfg.train.log_every == 0 or step == cfg.train.max_steps):
                now = time.perf_counter()
                wps, t_log, seen_log = (seen - seen_log) / max(1e-9, now - t_log), now, seen
                terms = {k: float(v.detach()) for k, v in losses.items()}
                terms.update(loss=float(loss.detach()), grad_norm=gnorm, lr=sched.get_last_lr()[0], windows_per_s=wps)
                bar.set_postfix(loss=f"{terms['loss']:.4f}", win_s=f"{wps:.1f}")
                for k, v in terms.items():
                    logger.log_scalar(f"train/{k}", v, step=step)
                with metrics_log.open("a") as f:
                    f.write(json.dumps({"step": step, "train": terms}) + "\n")
            stop = sched.finished()
            if world > 1:  # every rank stops at the same step
                flag = torch.tensor([float(stop)])
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                stop = bool(flag.item())
            due = (cfg.train.ckpt_every and step % cfg.train.ckpt_every == 0) or (
                cfg.train.ckpt_every_min and time.perf_counter() - t_ckpt >= 60 * cfg.train.ckpt_every_min)
            if rank == 0 and due and not stop:
                t_ckpt = time.perf_counter()
                ckpt = save_checkpoint(cfg, encoder, flow, codec, action_norm, latent_norms, opt, sched,
                                       step, epoch, batch_pos + 1, dataset_info, ema, init_info)
                update_run_record(out, elapsed_s=time.perf_counter() - t0, step=step)
            if rank == 0 and (val_sampler or cfg.eval.train_windows) and cfg.eval.every \
                    and step % cfg.eval.every == 0 and not stop:
                evals = evaluate_all(*policy_modules(encoder, flow, ema), codec, val_sampler, train_sampler,
                                     frames_source, cams,
                                     action_norm, latent_norms, cfg)
                bar.write(f"step {step}: " + " ".join(f"{k} {v:.4f}" for k, v in evals.items()))
                for k, v in evals.items():
                    logger.log_scalar(f"eval/{k}", v, step=step)
                with metrics_log.open("a") as f:
                    f.write(json.dumps({"step": step, "eval": evals}) + "\n")
            if stop:
                break
        else:
            epoch, batch_pos = epoch + 1, 0
    bar.close()
    elapsed = time.perf_counter() - t0
    result = {"step": step, "train": terms, "eval": {}, "checkpoint": None,
              "windows_per_s": seen / max(1e-9, elapsed), "codec_fingerprint": fp, "elapsed_s": elapsed,
              "precision": precision.as_dict(), "train_windows": len(train_sampler.index)}
    if rank == 0:
        ckpt = save_checkpoint(cfg, encoder, flow, codec, action_norm, latent_norms, opt, sched, step, epoch,
                               batch_pos + 1, dataset_info, ema, init_info)
        update_run_record(out, elapsed_s=elapsed, step=step, finished=True)
        if val_sampler or cfg.eval.train_windows:
            evals = evaluate_all(*policy_modules(encoder, flow, ema), codec, val_sampler, train_sampler,
                                 frames_source, cams,
                                 action_norm, latent_norms, cfg)
            print(f"final step {step}: " + " ".join(f"{k} {v:.4f}" for k, v in evals.items()))
            for k, v in evals.items():
                logger.log_scalar(f"eval/{k}", v, step=step)
            with metrics_log.open("a") as f:
                f.write(json.dumps({"step": step, "eval": evals}) + "\n")
        print(f"checkpoint {ckpt} ({elapsed / 60:.1f} min, {result['windows_per_s']:.2f} windows/s)")
        result.update(eval=evals, checkpoint=str(ckpt))
    if world > 1:  # DDP keeps replicas identical; check it (a cheap all-reduce of a weight checksum)
        local = torch.stack([sum(p.detach().double().sum() for p in params), torch.tensor(float(rank == 0))])
        ref = local.clone()
        dist.broadcast(ref, src=0)
        same = torch.tensor([float(torch.equal(local[0], ref[0]))])
        dist.all_reduce(same, op=dist.ReduceOp.MIN)
        result["ranks_in_sync"] = bool(same.item())
        if rank == 0:
            print(f"DDP: replicas {'in sync' if result['ranks_in_sync'] else 'DIVERGED'} across {world} ranks")
        dist.barrier()
        dist.destroy_process_group()
    return result


def cli(argv=None, parser: argparse.ArgumentParser | None = None) -> dict:
    cfg, resume = parse_config(argv, parser)
    return main(cfg, resume=resume, argv=argv)


if __name__ == "__main__":
    cli()

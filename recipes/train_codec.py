"""Train the TiTok-style VAE image codec (``pact_rl.modules.codec``) on a recorded dataset's frames.

TorchRL sota-implementations style: a typed config (``TrainCodecConfig``, defaults mirrored in
``recipes/train_codec.json``), ``make_*`` builders, and one ``main(cfg)`` that reads top to bottom.

Data: every camera's frames of the dataset's *train* episodes (``pact_rl.data.split``), decoded once
into one uint8 tensor [N, 3, H, W] in memory and shuffled each epoch with a seeded generator;
held-out evaluation uses the *val* episodes' frames. Frames whose size differs from the codec's
``image_size`` are resized (bilinear, antialiased) once at load time.

Loss: reconstruction (``loss.recon`` = "l1" | "l2") + ``loss.ssim_weight`` * (1 - SSIM) +
``loss.kl_weight`` * KL(q(z|x) || N(0, I)) (mean over latent elements). With
``loss.object_weight`` w > 0 the reconstruction term weighs each pixel by ``1 + w * mask`` (the mean
over pixels and channels of ``weight * |error|`` or ``weight * error^2``): ``mask`` marks the task
objects' pixels (the cube; peg and socket), rendered once from the recorded simulator states with
MuJoCo's segmentation (``pact_rl.data.object_masks``, cached on disk) and grown by
``loss.object_dilate`` px; training time only, the codec itself is unchanged. w = 0 (the default)
is the plain loss bit for bit and renders nothing. AdamW, linear warm-up then
cosine decay to ``optim.min_lr_ratio * lr``, gradient-norm clipping, bf16 autocast by
``train.bf16`` (``"auto"``, the default: on only where the device computes bf16 natively — a CPU
with AMX or AVX512_BF16, CUDA with bf16 — ``true``, ``false``; resolved once at start, printed, and
saved in ``<out>/run.json``'s ``"precision"``, one entry per invocation; with bf16 on,
``train.sdpa_backend="auto"`` selects PyTorch's math attention kernel for training steps, because
the CPU flash-attention backward in bf16 is several times slower than in fp32 (measured on an Intel
CPU with AMX); evaluation keeps the default kernel, the faster one without a backward). Checkpoints
``<out>/checkpoints/step-XXXXXXXX/`` (the codec via
``save_codec`` + ``train_state.pt`` holding optimizer, scheduler, step, sampler and RNG states)
are built in a ``.partial`` directory and renamed, so a checkpoint directory is always complete;
written every ``train.ckpt_every`` steps and at the end, the last ``train.keep_ckpts`` kept.
``--resume`` continues from the newest one in ``--out``. Evaluation (every ``eval.every`` steps
and at the end) prints held-out PSNR / SSIM (``pact_rl.metrics``, own Gaussian-window SSIM) and,
with ``eval.object_psnr`` (default on, for datasets recorded by ``pact-rl collect``), the
object-region PSNR ``psnr_object`` (``pact_rl.metrics.masked_psnr`` over the object masks of the
held-out frames: mean over the frames with an object in view; ``psnr_object_pooled``: PSNR of the
squared error pooled over all their object pixels), and writes
``<out>/samples/step-XXXXXXXX.png``: originals (top row) over reconstructions.

``codec.init`` starts from the weights of an existing codec (a shipped policy name, a policy or
``train_codec`` checkpoint directory, a ``save_codec`` path: ``pact_rl.pretrained.codec``) with its
``CodecConfig`` (``codec.preset`` and ``codec.latent_tokens`` are then not used).

Without ``--root``, ``--record-dir DIR`` records a small dataset there first with the scripted
expert (``data.record_task``, ``data.record_episodes``, ``data.record_image_size``, libx264),
or reuses it if it is already there.

    MUJOCO_GL=egl python recipes/train_codec.py --root DATASET --out runs/codec \\
        [--config recipes/train_codec.json] [--set optim.lr=1e-3 --set codec.preset=tiny ...] \\
        [--max-steps N] [--time-limit-min M] [--bf16 auto|true|false | --no-bf16] [--resume]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pact_rl import training
from pact_rl.precision import bf16_setting

DEFAULT_CONFIG = Path(__file__).with_suffix(".json")


# ----------------------------------------------------------------------------------------- config
@dataclass
class DataConfig:
    root: str | None = None              # LeRobot v3.0 dataset directory
    record_dir: str | None = None        # without root: record (or reuse) a dataset here
    record_task: str = "transfer_cube"
    record_episodes: int = 10
    record_image_size: int = 96
    cameras: list[str] | None = None     # None: all cameras of the dataset
    val_fraction: float = 0.1
    split_seed: int = 0
    max_train_frames: int | None = None  # cap (a seeded random subset), None: all
    cache_root: str | None = None        # object-mask cache (None: $PACT_RL_CACHE or ~/.cache/pact_rl)


@dataclass
class CodecSection:
    preset: str = "tiny"                 # CodecConfig.<preset>(...): "tiny" (96 px) | "paper" (256 px)
    latent_tokens: int = 32
    overrides: dict = field(default_factory=dict)  # extra CodecConfig fields, e.g. {"image_size": 32}
    init: str | None = None              # start from this codec's weights and config (a shipped name,
                                         # a policy / train_codec checkpoint dir, a save_codec path)


@dataclass
class LossConfig:
    recon: str = "l1"                    # "l1" | "l2"
    ssim_weight: float = 0.0
    kl_weight: float = 1e-6
    sample_latents: bool = True          # decode a reparameterised sample (VAE); False: the mean
    object_weight: float = 0.0           # w: per-pixel recon weight 1 + w * object mask (0: plain loss)
    object_dilate: int = 0               # grow the object masks by this many px (square) for the weight


@dataclass
class OptimConfig:
    lr: float = 1e-3
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.99)
    warmup_steps: int = 200
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0


@dataclass
class TrainSection:
    batch_size: int = 16                 # 16 beat 32 per CPU-minute on transfer_cube (more updates)
    max_steps: int = 5000
    time_limit_min: float | None = None
    bf16: bool | str = "auto"            # bf16 autocast: "auto" (where the device computes bf16
                                         # natively: AMX/AVX512_BF16 CPU, CUDA) | true | false
    seed: int = 0
    ckpt_every: int = 500
    keep_ckpts: int = 2
    log_every: int = 10
    device: str = "cpu"
    num_threads: int | None = None
    # attention kernel: "auto" (= "math" for training steps under bf16 autocast on CPU, where the
    # CPU flash-attention backward in bf16 is ~5x slower than fp32's (an AMX CPU); PyTorch's default choice
    # otherwise, incl. evaluation, where bf16 flash attention is the fastest) | "default" | "math"
    sdpa_backend: str = "auto"
    compile: bool = False                # torch.compile the training forward (~1.35x faster steps for
                                         # the tiny codec in bf16 on an AMX CPU, after ~1 min of compiling)

    def __post_init__(self):
        self.bf16 = bf16_setting(self.bf16, field="train.bf16")


@dataclass
class EvalConfig:
    every: int = 1000                    # 0: only at the end
    max_frames: int = 512
    batch_size: int = 64
    sheet_images: int = 8
    object_psnr: bool = True             # psnr_object over the held-out frames' object masks


@dataclass
class TrainCodecConfig:
    out: str = "runs/codec"
    data: DataConfig = field(default_factory=DataConfig)
    codec: CodecSection = field(default_factory=CodecSection)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainSection = field(default_factory=TrainSection)
    eval: EvalConfig = field(default_factory=EvalConfig)


def config_from_dict(d: dict) -> TrainCodecConfig:
    return training.config_from_dict(TrainCodecConfig, d)


def config_to_dict(cfg: TrainCodecConfig) -> dict:
    return dataclasses.asdict(cfg)


apply_override = training.apply_override


def build_parser() -> argparse.ArgumentParser:
    """The recipe's flags (``pact-rl train-codec`` configures the same parser: its name, the
    config defaults in ``--help``)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="JSON config file (its keys replace the defaults listed below)")
    p.add_argument("--root", help="dataset directory (data.root)")
    p.add_argument("--record-dir", help="without --root: record/reuse a small dataset here (data.record_dir)")
    p.add_argument("--out", help="run directory (checkpoints, samples, metrics)")
    training.add_budget_arguments(p)  # --max-steps, --time-limit-min, --bf16
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set optim.lr=1e-3 (repeatable)")
    return p


def parse_config(argv=None, parser: argparse.ArgumentParser | None = None) -> tuple[TrainCodecConfig, bool]:
    """(config, resume) from the command line: ``--config`` file (default the JSON beside this
    script), then ``--set KEY=VALUE`` overrides, then the plain flags (``parser``: default
    :func:`build_parser`)."""
    p = parser or build_parser()
    a = p.parse_args(argv)
    d = config_to_dict(TrainCodecConfig())
    if a.config:
        file_d = training.load_config(a.config)
        d = config_to_dict(config_from_dict(file_d))  # validates field names
    for item in a.set:
        apply_override(d, item)
    for flag, (sec, name) in {"root": ("data", "root"), "record_dir": ("data", "record_dir"),
                              "max_steps": ("train", "max_steps"),
                              "time_limit_min": ("train", "time_limit_min"),
                              "bf16": ("train", "bf16")}.items():
        if getattr(a, flag) is not None:
            d[sec][name] = getattr(a, flag)
    if a.out is not None:
        d["out"] = a.out
    cfg = config_from_dict(d)
    if cfg.data.root is None and cfg.data.record_dir is None:
        p.error("--root DATASET is required (or --record-dir DIR to record a small one)")
    return cfg, a.resume


# --------------------------------------------------------------------------------------- builders
def make_dataset_root(cfg: DataConfig) -> Path:
    """``data.root``, or the dataset recorded (once) into ``data.record_dir``."""
    if cfg.root is not None:
        return Path(cfg.root)
    root = Path(cfg.record_dir)
    if (root / "meta" / "info.json").exists():
        return root
    from pact_rl.data.record import collect

    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    report = collect(cfg.record_task, out=partial, episodes=cfg.record_episodes, seed=0,
                     image_size=cfg.record_image_size, vcodec="libx264", progress=True)
    partial.rename(root)
    print(f"recorded {report.written} episodes ({report.frames} frames) -> {root}")
    return root


def load_frames(root: Path, episodes: list[int], cameras: list[str] | None,
                image_size: int | None) -> torch.Tensor:
    """All frames of ``episodes`` x ``cameras`` as one uint8 tensor [N, 3, S, S] (decoded once)."""
    from pact_rl.data.lerobot import open_dataset

    ds = open_dataset(root)
    cams = cameras or ds.cameras
    chunks = []
    for i in episodes:
        cols = ds.episode_columns(i)
        for cam in cams:
            x = torch.from_numpy(np.ascontiguousarray(cols[f"observation.images.{cam}"]))
            x = x.permute(0, 3, 1, 2).contiguous()
            if image_size is not None and tuple(x.shape[-2:]) != (image_size, image_size):
                x = F.interpolate(x.float(), size=(image_size, image_size), mode="bilinear",
                                  antialias=True, align_corners=False)
                x = x.round().clamp(0, 255).to(torch.uint8)
            chunks.append(x)
    if not chunks:
        return torch.empty(0, 3, image_size or 0, image_size or 0, dtype=torch.uint8)
    return torch.cat(chunks)


def has_sim_states(root: Path) -> bool:
    """Whether the dataset at ``root`` was recorded by ``pact-rl collect`` (``meta/pact_rl.json``:
    the simulator states and env seeds the object masks are rendered from)."""
    from pact_rl.data.record import SIM_META

    return (Path(root) / SIM_META).is_file()


def load_object_masks(root: Path, episodes: list[int], cameras: list[str] | None, image_size: int,
                      progress: bool = False, cache_root: str | None = None) -> tuple[torch.Tensor, str]:
    """The task objects' masks of ``episodes`` x ``cameras`` at ``image_size`` px, in
    :func:`load_frames`' order: (bool [N, S, S], the mask cache directory's name,
    ``object-masks-<fingerprint[:16]>``). Rendered once from the
    recorded simulator states (``pact_rl.data.object_masks.ObjectMasks``) and cached on disk."""
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.data.object_masks import ObjectMasks

    ds = open_dataset(root)
    masks = ObjectMasks(ds, size=image_size, cache_root=cache_root, progress=progress)
    return torch.from_numpy(masks.stack(episodes, cameras or ds.cameras)), masks.root.name


@dataclass
class FrameData:
    """What :func:`make_frame_data` loads: uint8 frames [N, 3, S, S] and, where asked for, the
    object masks bool [N, S, S] of the same frames (``None`` otherwise)."""

    train: torch.Tensor
    val: torch.Tensor
    root: Path
    train_masks: torch.Tensor | None = None
    val_masks: torch.Tensor | None = None
    mask_cache: str | None = None


def make_frame_data(cfg: TrainCodecConfig, image_size: int) -> FrameData:
    """Train and held-out frames (the dataset's split, ``data.max_train_frames`` and
    ``eval.max_frames`` subsets applied), with the train frames' object masks when
    ``loss.object_weight`` > 0 and the held-out frames' when ``eval.object_psnr`` is on and the
    dataset has simulator states (a dataset without them: a ``UsageError`` for ``loss.object_weight``,
    a printed note for ``eval.object_psnr``)."""
    from pact_rl.data.split import split_episodes
    from pact_rl.errors import UsageError

    root = make_dataset_root(cfg.data)
    sim = has_sim_states(root)
    if cfg.loss.object_weight > 0 and not sim:
        raise UsageError("loss.object_weight", "0 for a dataset without simulator states (object masks are "
                         f"rendered from a dataset recorded by pact-rl collect; {root} has no meta/pact_rl.json)",
                         cfg.loss.object_weight)
    split = split_episodes(root, val_fraction=cfg.data.val_fraction, seed=cfg.data.split_seed)
    data = FrameData(load_frames(root, split.train, cfg.data.cameras, image_size),
                     load_frames(root, split.val, cfg.data.cameras, image_size), root)
    if cfg.loss.object_weight > 0:
        data.train_masks, data.mask_cache = load_object_masks(root, split.train, cfg.data.cameras, image_size,
                                                              progress=True, cache_root=cfg.data.cache_root)
    if cfg.eval.object_psnr and sim and split.val:
        data.val_masks, data.mask_cache = load_object_masks(root, split.val, cfg.data.cameras, image_size,
                                                            cache_root=cfg.data.cache_root)
    elif cfg.eval.object_psnr and not sim:
        print(f"eval.object_psnr: {root} has no simulator states (meta/pact_rl.json); no psnr_object")
    if cfg.data.max_train_frames is not None and len(data.train) > cfg.data.max_train_frames:
        g = torch.Generator().manual_seed(cfg.data.split_seed)
        pick = torch.randperm(len(data.train), generator=g)[: cfg.data.max_train_frames]
        data.train = data.train[pick]
        data.train_masks = None if data.train_masks is None else data.train_masks[pick]
    if len(data.val) > cfg.eval.max_frames:  # an evenly spaced subset, same every run
        pick = torch.linspace(0, len(data.val) - 1, cfg.eval.max_frames).long()
        data.val = data.val[pick]
        data.val_masks = None if data.val_masks is None else data.val_masks[pick]
    return data


def make_frames(cfg: TrainCodecConfig, image_size: int) -> tuple[torch.Tensor, torch.Tensor, Path]:
    """(train frames, held-out frames, dataset root): :func:`make_frame_data` without masks."""
    d = make_frame_data(dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, object_weight=0.0),
                                            eval=dataclasses.replace(cfg.eval, object_psnr=False)), image_size)
    return d.train, d.val, d.root


class FrameBatches:
    """Endless shuffled mini-batches of a uint8 frame tensor: a fresh seeded permutation each
    epoch; ``state_dict`` / ``load_state_dict`` resume at the same batch. ``index`` holds the
    frame indices of the last batch (to gather per-frame extras such as object masks)."""

    def __init__(self, frames: torch.Tensor, batch_size: int, seed: int):
        if len(frames) == 0:
            raise ValueError("no training frames")
        self.frames, self.batch_size = frames, min(batch_size, len(frames))
        self.gen = torch.Generator().manual_seed(seed)
        self.epoch, self.pos = 0, 0
        self.perm = torch.randperm(len(frames), generator=self.gen)

    def next(self) -> torch.Tensor:
        if self.pos + self.batch_size > len(self.perm):  # drop the ragged tail
            self.perm = torch.randperm(len(self.frames), generator=self.gen)
            self.epoch, self.pos = self.epoch + 1, 0
        idx = self.perm[self.pos: self.pos + self.batch_size]
        self.pos += self.batch_size
        self.index = idx
        return self.frames[idx]

    def state_dict(self) -> dict:
        return {"gen": self.gen.get_state(), "epoch": self.epoch, "pos": self.pos, "perm": self.perm}

    def load_state_dict(self, s: dict) -> None:
        self.gen.set_state(s["gen"])
        self.epoch, self.pos, self.perm = s["epoch"], s["pos"], s["perm"]


def make_codec_config(cfg: CodecSection):
    from pact_rl.modules.codec import CodecConfig

    factory = getattr(CodecConfig, cfg.preset, None)
    if factory is None:
        raise ValueError(f"unknown codec preset {cfg.preset!r} (CodecConfig has no .{cfg.preset})")
    return factory(**{"latent_tokens": cfg.latent_tokens, **cfg.overrides})


def make_model(cfg: CodecSection, device: str):
    """A fresh ``TiTokVAE`` of ``make_codec_config(cfg)``, or with ``codec.init`` the codec it names
    (``pact_rl.pretrained.codec``: weights and config), trainable, on ``device``."""
    from pact_rl.modules.codec import TiTokVAE

    if cfg.init is None:
        return TiTokVAE(make_codec_config(cfg)).to(device)
    from pact_rl import pretrained
    from pact_rl.errors import UsageError

    if cfg.overrides:
        raise UsageError("codec.overrides", "{} with codec.init (the initial codec brings its own config)",
                         cfg.overrides)
    model = pretrained.codec(cfg.init)
    return model.requires_grad_(True).train().to(device)


def make_optimizer(model: torch.nn.Module, cfg: OptimConfig, max_steps: int):
    """AdamW (no weight decay on biases / norms / 1-D params) and a warm-up + cosine schedule."""
    decay = [p for p in model.parameters() if p.requires_grad and p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.dim() < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}],
                            lr=cfg.lr, betas=tuple(cfg.betas))
    factor = training.warmup_cosine(cfg.warmup_steps, max_steps, cfg.min_lr_ratio)
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


def to_unit(images: torch.Tensor) -> torch.Tensor:
    return images.float() / 255.0 if images.dtype == torch.uint8 else images.float()


def object_weight_map(masks: torch.Tensor, weight: float, dilate: int = 0) -> torch.Tensor:
    """Per-pixel reconstruction weights ``1 + weight * mask`` float [B, 1, H, W] of bool object
    masks [B, H, W], the masks first grown by ``dilate`` px (a (2 dilate + 1)^2 square max filter)."""
    m = masks.unsqueeze(1).float()
    if dilate > 0:
        m = F.max_pool2d(m, 2 * dilate + 1, stride=1, padding=dilate)
    return 1.0 + weight * m


def make_loss(cfg: LossConfig):
    """loss_fn(out, images, masks=None) -> (total, dict of float terms).

    ``masks``: the batch's object masks bool [B, H, W], required when ``loss.object_weight`` > 0
    (the reconstruction term is then ``mean(object_weight_map(masks) * error)``; the terms add
    ``object_pixels``, the fraction of weighted pixels); ignored at weight 0, where the loss is
    the plain one."""
    from pact_rl.errors import UsageError
    from pact_rl.metrics import ssim

    if cfg.recon not in ("l1", "l2"):
        raise ValueError(f"loss.recon must be 'l1' or 'l2', got {cfg.recon!r}")
    w = cfg.object_weight
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
        raise UsageError("loss.object_weight", "a finite number >= 0", w)
    d = cfg.object_dilate
    if isinstance(d, bool) or not isinstance(d, int) or d < 0:
        raise UsageError("loss.object_dilate", "an integer >= 0 (pixels)", d)

    def loss_fn(out: dict, images: torch.Tensor, masks: torch.Tensor | None = None):
        target = to_unit(images)
        recon = out["recon"].float()
        terms = {}
        if w > 0:
            if masks is None:
                raise ValueError("loss_fn: loss.object_weight > 0 needs the batch's object masks (masks=None)")
            weight = object_weight_map(masks.to(recon.device), float(w), d)
            err = (recon - target).abs() if cfg.recon == "l1" else (recon - target).pow(2)
            rec = (weight * err).mean()
            terms["object_pixels"] = float((weight > 1).float().mean())
        else:
            rec = F.l1_loss(recon, target) if cfg.recon == "l1" else F.mse_loss(recon, target)
        mean, logvar = out["mean"].float(), out["logvar"].float()
        kl = 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).mean()
        total = rec + cfg.kl_weight * kl
        terms.update(recon=rec.item(), kl=kl.item())
        if cfg.ssim_weight > 0:
            s = ssim(recon.clamp(0, 1), target).mean()
            total = total + cfg.ssim_weight * (1.0 - s)
            terms["ssim"] = s.item()
        terms["loss"] = total.item()
        return total, terms

    return loss_fn


autocast = training.autocast


@torch.no_grad()
def reconstruct(model, images: torch.Tensor, batch_size: int, device: str, bf16: bool,
                sdpa_backend: str = "auto"):
    """Deterministic reconstructions (decode of the posterior mean), float [N, 3, H, W] in [0, 1]."""
    was = model.training
    model.eval()
    outs = []
    for i in range(0, len(images), batch_size):
        x = images[i: i + batch_size].to(device)
        with autocast(device, bf16, sdpa_backend):
            mean, _ = model.encode(x)
            outs.append(model.decode(mean).float().clamp(0, 1).cpu())
    model.train(was)
    return torch.cat(outs) if outs else torch.empty(0)


def evaluate(model, images: torch.Tensor, cfg: TrainCodecConfig, step: int,
             masks: torch.Tensor | None = None) -> dict:
    """Held-out PSNR / SSIM (means over images), with ``masks`` (bool [N, S, S]) the object-region
    PSNR (``pact_rl.metrics.object_psnr_summary``: ``psnr_object``, ``psnr_object_pooled``,
    ``object_frames``, ``object_pixels``), and the contact sheet PNG."""
    from pact_rl.metrics import object_psnr_summary, psnr, ssim

    if len(images) == 0:
        return {}
    recon = reconstruct(model, images, cfg.eval.batch_size, cfg.train.device, cfg.train.bf16,
                        cfg.train.sdpa_backend)
    target = to_unit(images)
    p, s = psnr(recon, target), ssim(recon, target)
    n = min(cfg.eval.sheet_images, len(images))
    pick = torch.linspace(0, len(images) - 1, n).round().long()  # spread over episodes and cameras
    sheet = Path(cfg.out) / "samples" / f"step-{step:08d}.png"
    write_contact_sheet(sheet, target[pick], recon[pick])
    out = {"step": step, "psnr": float(p[torch.isfinite(p)].mean()) if torch.isfinite(p).any()
           else math.inf, "ssim": float(s.mean()), "frames": len(images), "sheet": str(sheet)}
    if masks is not None:
        out.update(object_psnr_summary(recon, target, masks))
    return out


def _eval_line(evals: dict) -> str:
    line = f"held-out PSNR {evals.get('psnr', float('nan')):.2f} dB SSIM {evals.get('ssim', float('nan')):.4f}"
    if evals.get("psnr_object") is not None:
        line += f" object PSNR {evals['psnr_object']:.2f} dB ({evals['object_frames']} frames)"
    return line


def write_contact_sheet(path: Path, originals: torch.Tensor, recons: torch.Tensor) -> None:
    """PNG: originals (top row) over reconstructions (bottom row), 2 px white gaps."""
    from PIL import Image

    n, _, h, w = originals.shape
    gap = 2
    grid = torch.ones(3, 2 * h + 3 * gap, n * w + (n + 1) * gap)
    for i in range(n):
        x0 = gap + i * (w + gap)
        grid[:, gap: gap + h, x0: x0 + w] = originals[i]
        grid[:, 2 * gap + h: 2 * gap + 2 * h, x0: x0 + w] = recons[i]
    arr = (grid.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    Image.fromarray(arr).save(tmp, format="PNG")
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------ checkpoints
checkpoint_dir, latest_checkpoint = training.checkpoint_dir, training.latest_checkpoint


def save_checkpoint(cfg: TrainCodecConfig, model, opt, sched, batches: FrameBatches,
                    step: int) -> Path:
    """``<out>/checkpoints/step-XXXXXXXX/{codec/, train_state.pt}``, built under ``.partial``
    and renamed (atomic on one filesystem); keeps the newest ``train.keep_ckpts``."""
    from pact_rl.modules.codec import save_codec

    def write(partial: Path) -> None:
        save_codec(partial / "codec", model)
        torch.save({"step": step, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "batches": batches.state_dict(), "torch_rng": torch.get_rng_state(),
                    "numpy_rng": np.random.get_state(), "config": config_to_dict(cfg)},
                   partial / "train_state.pt")

    return training.commit_checkpoint(cfg.out, step, write, cfg.train.keep_ckpts)


def load_checkpoint(path: Path, model, opt, sched, batches: FrameBatches) -> int:
    """Restore model, optimizer, scheduler, sampler and RNG states; returns the saved step."""
    from pact_rl.modules.codec import load_codec

    saved = load_codec(path / "codec", map_location="cpu")
    model.load_state_dict(saved.state_dict())
    state = torch.load(path / "train_state.pt", weights_only=False)
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    batches.load_state_dict(state["batches"])
    torch.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])
    return int(state["step"])


# ------------------------------------------------------------------------------------------- main
def main(cfg: TrainCodecConfig, resume: bool = False) -> dict:
    """Train; returns {"step", "train": last logged terms, "eval": last evaluation, "checkpoint",
    "images_per_s", "precision" (the bf16 choice, as run.json records it)}."""
    from tqdm import tqdm

    os.environ.setdefault("MUJOCO_GL", "egl")
    cfg, precision = training.resolve_precision(cfg)  # train.bf16 "auto" -> the bool this run uses
    if cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    torch.manual_seed(cfg.train.seed)
    np.random.seed(cfg.train.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config_to_dict(cfg), indent=2))
    print(f"precision: {precision.reason}")

    loss_fn = make_loss(cfg.loss)  # checks the loss settings before anything is loaded
    model = make_model(cfg.codec, cfg.train.device)
    image_size = model.config.image_size
    data = make_frame_data(cfg, image_size)
    train_frames, val_frames, root = data.train, data.val, data.root
    print(f"dataset {root}: {len(train_frames)} train / {len(val_frames)} held-out frames "
          f"at {image_size} px; codec {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M params"
          + (f" (from {cfg.codec.init})" if cfg.codec.init else ""))
    object_record = {"object_weight": cfg.loss.object_weight, "object_dilate": cfg.loss.object_dilate,
                     "eval_object_psnr": data.val_masks is not None, "mask_cache": data.mask_cache,
                     "train_object_pixel_fraction": None if data.train_masks is None
                     else float(data.train_masks.float().mean())}
    if data.train_masks is not None:
        print(f"object-weighted loss: w = {cfg.loss.object_weight}, dilate {cfg.loss.object_dilate} px; object "
              f"pixels {100 * object_record['train_object_pixel_fraction']:.3f}% of the train frames' pixels")
    batches = FrameBatches(train_frames, cfg.train.batch_size, cfg.train.seed)
    opt, sched = make_optimizer(model, cfg.optim, cfg.train.max_steps)

    step = 0
    if resume:
        ckpt = latest_checkpoint(out)
        if ckpt is None:
            raise FileNotFoundError(f"--resume: no checkpoint under {checkpoint_dir(out)}")
        step = load_checkpoint(ckpt, model, opt, sched, batches)
        print(f"resumed from {ckpt} at step {step}")
    elif latest_checkpoint(out) is not None:
        raise FileExistsError(f"{checkpoint_dir(out)} holds checkpoints of an earlier run; pass "
                              "--resume to continue it, or another --out")
    record_file = out / "run.json"  # one entry per invocation (the first run, then every --resume)
    runs = json.loads(record_file.read_text())["runs"] if resume and record_file.exists() else []
    runs.append({"precision": precision.as_dict(), **training.machine_record(),
                 "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "resumed_from_step": step if resume else None,
                 "codec_init": training.portable_record(cfg.codec.init), "objects": object_record})
    record_file.write_text(json.dumps({"runs": runs}, indent=2) + "\n")

    metrics_log = out / "metrics.jsonl"
    t_start = time.perf_counter()
    deadline = t_start + 60 * cfg.train.time_limit_min if cfg.train.time_limit_min else math.inf
    terms, evals, ckpt, seen, t_seen = {}, {}, None, 0, time.perf_counter()
    seen_log, t_log = 0, t_seen
    model.train()
    forward = torch.compile(model) if cfg.train.compile else model  # shares the parameters
    bar = tqdm(total=cfg.train.max_steps, initial=step, desc="train codec", unit="step")
    while step < cfg.train.max_steps and time.perf_counter() < deadline:
        images = batches.next().to(cfg.train.device)
        with autocast(cfg.train.device, cfg.train.bf16, cfg.train.sdpa_backend):
            out_d = forward(images, sample=cfg.loss.sample_latents)  # backward: the same kernels
        masks = None if data.train_masks is None else data.train_masks[batches.index]
        loss, terms = loss_fn(out_d, images, masks)  # loss terms in fp32
        opt.zero_grad(set_to_none=True)
        loss.backward()
        terms["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(model.parameters(),
                                                                  cfg.optim.grad_clip))
        opt.step()
        sched.step()
        step += 1
        seen += len(images)
        bar.update(1)
        if step % cfg.train.log_every == 0 or step == cfg.train.max_steps:
            now = time.perf_counter()  # images/s over the steps since the last log line
            ips, t_log, seen_log = (seen - seen_log) / max(1e-9, now - t_log), now, seen
            terms.update(step=step, lr=sched.get_last_lr()[0], images_per_s=ips)
            bar.set_postfix(loss=f"{terms['loss']:.4f}", img_s=f"{ips:.1f}")
            with metrics_log.open("a") as f:
                f.write(json.dumps({"train": terms}) + "\n")
        if cfg.train.ckpt_every and step % cfg.train.ckpt_every == 0:
            ckpt = save_checkpoint(cfg, model, opt, sched, batches, step)
        if cfg.eval.every and step % cfg.eval.every == 0 and step < cfg.train.max_steps:
            evals = evaluate(model, val_frames, cfg, step, data.val_masks)
            bar.write(f"step {step}: {_eval_line(evals)}")
            with metrics_log.open("a") as f:
                f.write(json.dumps({"eval": evals}) + "\n")
    bar.close()
    images_per_s = seen / max(1e-9, time.perf_counter() - t_seen) if seen else 0.0

    if ckpt is None or ckpt.name != f"step-{step:08d}":
        ckpt = save_checkpoint(cfg, model, opt, sched, batches, step)
    evals = evaluate(model, val_frames, cfg, step, data.val_masks)
    if evals:
        print(f"final step {step}: {_eval_line(evals)} ({evals['frames']} frames) sheet {evals['sheet']}")
        with metrics_log.open("a") as f:
            f.write(json.dumps({"eval": evals}) + "\n")
    print(f"checkpoint {ckpt}; {images_per_s:.1f} train images/s")
    return {"step": step, "train": terms, "eval": evals, "checkpoint": str(ckpt),
            "images_per_s": images_per_s, "precision": precision.as_dict()}


def cli(argv=None, parser: argparse.ArgumentParser | None = None) -> dict:
    cfg, resume = parse_config(argv, parser)
    return main(cfg, resume=resume)


if __name__ == "__main__":
    cli()

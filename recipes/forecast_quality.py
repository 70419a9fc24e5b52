"""Forecast quality as the paper measures it: forecasts against what the proposed
actions actually do, from the same simulator state, aligned by camera and physical time.

The trained policy runs closed loop with full 16-action chunks on held-out env seeds ``seed,
seed + 1, ...``. At ``decisions_per_episode`` decision points spread over the episode (decision
``i`` is the ``i``-th proposal, at control step ``16 i``; the points are evenly spaced over the
``ceil(max_steps / 16)`` decisions an episode can have) the proposal (actions + decoded previews)
is measured: a private simulator (:class:`~pact_rl.envs.replay.SimReplayer`) is restored to the
decision point from the env's ``("sim", ...)`` state and executes the proposed actions; the frame
after executing ``h`` policy steps (``h·S`` env commands for a policy with ``action_stride`` S, the
16 commands expanded as the executors do, ``pact_rl.envs.commands``) is the reality that forecast
index ``h - 1`` (``O_{t+hS}``) predicts.
The replay runs past the env's step limit (never truncated) and stops where the task ends the
episode (success or divergence), so late horizons may have fewer samples (``n`` per horizon).
The env then executes the same chunk; its frames must equal the replay's bit for bit, which the
run counts (``alignment.mismatched_decisions``, expected 0).

At each horizon ``h`` of ``horizons`` (4, 8, 12, 16) and camera, per measured decision:

* ``forecast``: PSNR / SSIM (``pact_rl.metrics``) of the preview vs the real frame;
* ``codec``: the codec's own ceiling, ``decode(encode(real).mean)`` vs the real frame (the same
  codec and autocast the previews are decoded with);
* ``persistence``: the decision-time frame ``O_t`` vs the real frame (a forecast that predicts
  no motion; a useful forecast beats it);
* ``object``: the same three as PSNR over the task objects' pixels only
  (``pact_rl.metrics.masked_psnr``: MSE over the masked pixels and channels): the pixels where
  MuJoCo's segmentation render of the real frame's state shows one of the task's object geoms
  (``pact_rl.data.object_masks.ObjectSegmenter``: the red cube for ``transfer_cube``, the peg and
  socket for ``insertion``; the same renderer settings as the frames, so exactly the object's
  pixels, hidden parts excluded). A full-frame PSNR is dominated by the table and stays high when
  the cube is gone; this one does not. Frames where no object pixel is in view are left out (its
  own ``n``).
* ``object_box``: the same over the earlier, looser region: the union of the boxes of the task's
  props (:func:`pact_rl.envs.projection.task_object_bodies`) projected into the camera at the real
  frame's state, grown by ``margin`` px (mostly table around a small object; kept for comparison
  with earlier runs).

PSNR is averaged per frame over decisions (each frame's value capped at 100 dB, so identical
frames do not make the mean infinite); ``psnr_of_mean_mse`` is PSNR of the mean MSE. SSIM is
unscaled (1 = identical; the paper's tables scale it by 100).

Writes ``<out>/forecast_quality.json`` (atomically)::

    {"format", "checkpoint", "config", "policy": {cameras, image_size, horizon, variant, ...},
     "precision": {"bf16", "requested", "reason", "device"},
     "decisions", "episodes": [{"index", "seed", "episode_seed", "planned", "measured", "steps",
                                "success", "ended"}],
     "metrics": {cam: {"<h>": {"n", "forecast": {"psnr", "ssim"}, "codec": {...},
                               "persistence": {...},
                               "object": {"n", "pixels", "forecast": {"psnr"}, "codec": {...},
                                          "persistence": {...}},
                               "object_box": {... as "object"}}}},
     each leaf {"mean", "std", "median", "psnr_of_mean_mse" (PSNR only)},
     "alignment": {"checked_frames", "mismatched_decisions"}, "timing_s": {...},
     "records": [per-decision values]}

and ``<out>/forecast_vs_reality.png``: for a few decisions spread over the run, a row of forecast
frames at the horizons above the real frames, and below them the codec's reconstruction of the real
frames (is a missing object lost by the forecast or already by the codec?), object boxes outlined.
``--save-arrays`` also writes ``<out>/decisions.npz`` (per measured decision: env and episode seed,
sim state and step, the actions, the decision-time frame, all replayed frames, and the forecasts
as uint8) for checking the alignment offline.

    MUJOCO_GL=egl python recipes/forecast_quality.py --checkpoint runs/wam/checkpoints/step-X/policy \\
        --task transfer_cube --episodes 10 --seed 1000 --decisions-per-episode 10 --out runs/forecast \\
        [--image-size 96] [--cameras top] [--max-steps 400] [--min-decisions 100] [--steps 10]
        [--bf16 auto|true|false]

Cost: one proposal per decision of every episode up to its last measured point, plus 16 replayed
and rendered steps per measured decision; measuring more points per episode (up to every decision:
``--decisions-per-episode 25`` at 400 steps) buys decisions for the fewest proposals. Recorded
demos start at env seed 0 (``collect``'s default; seeds whose expert episode fails are skipped),
hence a held-out default seed of 1000.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from pact_rl.envs.commands import LAST_COMMAND_KEY, expand_commands
from pact_rl.precision import add_bf16_argument, bf16_setting, resolve_bf16

FORMAT = "pact_rl.forecast_quality/1"
PSNR_CAP_DB = 100.0


# ----------------------------------------------------------------------------------------- config
@dataclass
class ForecastQualityConfig:
    """Fields are the CLI flags (``--decisions-per-episode`` is ``decisions_per_episode``).

    ``image_size`` / ``cameras`` default to the policy's; the cameras measured must be among the
    policy's (the env renders all of the policy's cameras for its history). ``min_decisions``:
    run further episodes (next seeds) until that many decisions are measured, at most
    ``max(episodes, 3 * ceil(min_decisions / decisions_per_episode))`` episodes in all.
    ``bf16``: ``"auto"`` (bf16 autocast only where the CPU computes it natively), ``True`` or
    ``False``; the codec's reconstructions use the policy's resolved choice.
    """

    checkpoint: str
    out: str
    task: str = "transfer_cube"
    episodes: int = 10
    seed: int = 1000
    decisions_per_episode: int = 10
    min_decisions: int = 0
    max_steps: int = 400
    image_size: int | None = None
    cameras: tuple | None = None
    variant: str = "clean"
    horizons: tuple = (4, 8, 12, 16)
    margin: int = 3
    steps: int = 10
    bf16: bool | str = "auto"
    sheet_decisions: int = 4
    save_arrays: bool = False
    threads: int | None = None

    def __post_init__(self):
        from pact_rl.envs import TASKS
        from pact_rl.envs.base import CAMERAS, VARIANTS, check_choice

        check_choice("task", self.task, TASKS)
        check_choice("variant", self.variant, VARIANTS)
        self.bf16 = bf16_setting(self.bf16, field="bf16")
        for name, lo in (("episodes", 1), ("seed", 0), ("decisions_per_episode", 1), ("min_decisions", 0),
                         ("max_steps", 1), ("margin", 0), ("steps", 1), ("sheet_decisions", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")
        if self.image_size is not None and (isinstance(self.image_size, bool) or not isinstance(self.image_size, int)
                                            or self.image_size < 8):
            raise ValueError(f"image_size: expected an int >= 8 or None (the policy's), got {self.image_size!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ValueError(f"threads: expected an int >= 1 or None, got {self.threads!r}")
        if self.cameras is not None:
            self.cameras = (self.cameras,) if isinstance(self.cameras, str) else tuple(self.cameras)
            if not self.cameras:
                raise ValueError("cameras: expected at least one camera or None (the policy's), got ()")
            for cam in self.cameras:
                check_choice("camera", cam, CAMERAS)
        self.horizons = tuple(self.horizons)
        if not self.horizons or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.horizons) \
                or list(self.horizons) != sorted(set(self.horizons)):
            raise ValueError(f"horizons: expected increasing ints >= 1, got {list(self.horizons)}")

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def planned_decisions(max_steps: int, horizon: int, per_episode: int) -> list[int]:
    """Indices of the measured decisions: ``per_episode`` points evenly spread over the
    ``ceil(max_steps / horizon)`` decisions of a full episode (all of them if fewer)."""
    n = math.ceil(max_steps / horizon)
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(per_episode, n))})


# ------------------------------------------------------------------------------------ metrics
def region_psnr(x: torch.Tensor, y: torch.Tensor, mask: np.ndarray) -> tuple[float, float]:
    """``(psnr, mse)`` of float ``[3, S, S]`` images over the pixels of bool ``mask [S, S]``
    (all three channels: ``pact_rl.metrics.masked_mse``), the PSNR capped at ``PSNR_CAP_DB``."""
    from pact_rl.metrics import masked_mse

    mse = float(masked_mse(x, y, torch.from_numpy(np.asarray(mask, dtype=bool)))[0][0])
    return _capped_psnr(mse), mse


def _capped_psnr(mse: float) -> float:
    return min(PSNR_CAP_DB, math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse))


def frame_metrics(pred: torch.Tensor, real: torch.Tensor) -> tuple[list[float], list[float], list[float]]:
    """Per-frame ``(psnr, ssim, mse)`` of float ``[n, 3, S, S]`` images in [0, 1]."""
    from pact_rl.metrics import ssim

    mse = (pred - real).pow(2).flatten(1).mean(1).tolist()
    return [_capped_psnr(v) for v in mse], ssim(pred, real).tolist(), mse


def _stats(values: list[float], mse: list[float] | None = None) -> dict:
    if not values:
        return {"mean": None, "std": None, "median": None, **({"psnr_of_mean_mse": None} if mse is not None else {})}
    v = np.asarray(values, dtype=np.float64)
    out = {"mean": float(v.mean()), "std": float(v.std()), "median": float(np.median(v))}
    if mse is not None:
        out["psnr_of_mean_mse"] = _capped_psnr(float(np.mean(mse)))
    return out


SOURCES = ("forecast", "codec", "persistence")


def summarize(records: list[dict], cameras, horizons) -> dict:
    """``metrics[cam][str(h)]`` of the per-decision ``records`` (layout in the module docstring)."""
    out = {}
    for cam in cameras:
        out[cam] = {}
        for h in horizons:
            rows = [r["cameras"][cam][str(h)] for r in records if str(h) in r["cameras"][cam]]
            entry = {"n": len(rows)}
            for s in SOURCES:
                entry[s] = {"psnr": _stats([r[s]["psnr"] for r in rows], [r[s]["mse"] for r in rows]),
                            "ssim": _stats([r[s]["ssim"] for r in rows])}
            for name in ("object", "object_box"):
                obj = [r[name] for r in rows if r.get(name) is not None]
                entry[name] = {"n": len(obj), "pixels": _stats([o["pixels"] for o in obj])}
                for s in SOURCES:
                    entry[name][s] = {"psnr": _stats([o[s]["psnr"] for o in obj], [o[s]["mse"] for o in obj])}
            out[cam][str(h)] = entry
    return out


# ------------------------------------------------------------------------------------ builders
def make_policy(cfg: ForecastQualityConfig):
    """``(policy, action_mode)``: the checkpoint (a directory or a shipped name, as
    ``policy_proposer``), its sampling noise seeded by ``cfg.seed``; checks that it decodes previews
    and takes the requested image size and cameras."""
    from pact_rl import pretrained
    from pact_rl.modules.actor import load_policy

    root = pretrained.resolve(cfg.checkpoint)
    load = pretrained.load if pretrained.is_shipped(root) else load_policy
    policy = load(root, steps=cfg.steps, bf16=resolve_bf16(cfg.bf16, field="bf16"),
                  generator=torch.Generator().manual_seed(cfg.seed))
    if not policy.decodes_previews:
        raise ValueError(f"checkpoint: the policy at {cfg.checkpoint} is a {policy.sampler.flow.config.variant!r} "
                         "model without decoded previews; forecast quality needs a joint-variant policy")
    size = policy.history_encoder.config.image_size
    if cfg.image_size is not None and cfg.image_size != size:
        raise ValueError(f"image_size: the policy at {cfg.checkpoint} takes {size} px images, got {cfg.image_size}")
    missing = [c for c in (cfg.cameras or ()) if c not in policy.cameras]
    if missing:
        raise ValueError(f"cameras: the policy at {cfg.checkpoint} forecasts cameras {list(policy.cameras)}; "
                         f"got {list(cfg.cameras)} (not forecast: {missing})")
    if max(cfg.horizons) > policy.horizon:
        raise ValueError(f"horizons: the policy forecasts {policy.horizon} steps, got {list(cfg.horizons)}")
    modes = {14: "joint", 16: "ee"}
    if policy.action_dim not in modes:
        raise ValueError(f"checkpoint: {policy.action_dim}-D actions fit no action mode (14: joint, 16: ee)")
    return policy, modes[policy.action_dim]


def make_env(cfg: ForecastQualityConfig, policy, action_mode: str, seed: int):
    """The closed-loop env of env seed ``seed``: all of the policy's cameras, the simulator state
    keys for the replay, the policy's history buffer."""
    from torchrl.envs import TransformedEnv

    from pact_rl.envs import make_env as make_task_env

    from torchrl.envs import Compose

    from pact_rl.envs.commands import LastCommand, initial_command_key

    env = make_task_env(cfg.task, variant=cfg.variant, cameras=policy.cameras,
                        image_size=policy.history_encoder.config.image_size, action_mode=action_mode, seed=seed,
                        max_steps=cfg.max_steps, sim_state=True)
    return TransformedEnv(env, Compose(LastCommand(policy.action_dim, init_key=initial_command_key(action_mode)),
                                       policy.history_transform()))


# ------------------------------------------------------------------------------------ one decision
@dataclass
class Replay:
    """What the proposed actions did: the decision-time frame, the frames after each executed env
    command (``[n, S, S, 3]`` uint8, ``n <= T·stride``), the object boxes and (with a segmenter)
    the object masks in them, per camera; ``stride`` env commands per policy step, so checkpoint h
    is frame ``h·stride - 1``."""

    now: dict
    real: dict
    boxes: dict = field(default_factory=dict)
    stride: int = 1
    masks: dict = field(default_factory=dict)  # per camera: bool [S, S] object masks of the real frames

    @property
    def length(self) -> int:
        return len(next(iter(self.real.values())))

    def index(self, h: int) -> int:
        """The frame of ``real`` after ``h`` policy steps."""
        return h * self.stride - 1


def replay_proposal(replayer, td, actions: np.ndarray, cameras, bodies, margin: int, stride: int = 1,
                    segmenter=None) -> Replay:
    """Restore ``replayer`` to the decision point ``td`` (its ``episode_seed`` / ``("sim", ...)``
    keys) and execute the env commands ``actions`` ``[T·stride, d_a]``; stops where the task ends
    the episode. ``segmenter``: an ``ObjectSegmenter`` of the replayer's env, whose masks of every
    replayed state go to ``Replay.masks``."""
    from pact_rl.envs.projection import object_boxes

    ts = replayer.restore(td["episode_seed"], td["sim", "state"], td["sim", "step"])
    env = replayer.env
    model, data = env.physics.model.ptr, env.physics.data.ptr
    size = env.task.image_size
    rep = Replay(now={c: ts.observation["images"][c] for c in cameras}, real={c: [] for c in cameras},
                 boxes={c: [] for c in cameras}, stride=stride,
                 masks={c: [] for c in cameras} if segmenter is not None else {})
    for a in actions:
        ts = env.step(a)
        masks = segmenter.masks(data) if segmenter is not None else {}
        for c in cameras:
            rep.real[c].append(ts.observation["images"][c])
            rep.boxes[c].append(list(object_boxes(model, data, c, bodies, size, margin=margin).values()))
            if segmenter is not None:
                rep.masks[c].append(masks[c])
        if ts.last():
            break
    rep.real = {c: np.stack(v) for c, v in rep.real.items()}
    return rep


def _chw(frames_u8: np.ndarray) -> torch.Tensor:
    """uint8 ``[..., S, S, 3]`` -> float ``[..., 3, S, S]`` in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(frames_u8)).movedim(-1, -3).float() / 255.0


def reached(rep: Replay, horizons) -> list[int]:
    """The horizons the replay reached (all of them unless the episode ended within the chunk)."""
    return [h for h in horizons if rep.index(h) < rep.length]


def codec_reconstruction(codec, rep: Replay, cam: str, horizons, bf16: bool) -> torch.Tensor:
    """The codec's ceiling: ``decode(encode(real).mean)`` of the real frames at the reached
    horizons, float ``[len(reached), 3, S, S]`` in [0, 1] (autocast as the previews' decoding)."""
    idx = [rep.index(h) for h in reached(rep, horizons)]
    if not idx:
        return torch.zeros(0, 3, rep.real[cam].shape[1], rep.real[cam].shape[2])
    real = torch.from_numpy(rep.real[cam][idx]).permute(0, 3, 1, 2).contiguous()  # uint8 [n, 3, S, S]
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        return codec.decode(codec.encode(real)[0]).float().cpu()


def decision_metrics(forecast: torch.Tensor, rep: Replay, cam: str, recon: torch.Tensor, horizons) -> dict:
    """``{str(h): {source: {psnr, ssim, mse}, "object" | "object_box": {"pixels", source: {psnr,
    mse}} | None}}`` for the reached horizons. ``forecast`` is float ``[T, 3, S, S]``: index
    ``h - 1`` predicts the frame after ``h`` policy steps, ``rep.real[cam][rep.index(h)]``;
    ``recon`` is :func:`codec_reconstruction`. ``"object"`` is over ``rep.masks`` (the
    segmentation; a Replay without masks falls back to the boxes), ``"object_box"`` over the boxes."""
    from pact_rl.envs.projection import boxes_mask

    hs = reached(rep, horizons)
    if not hs:
        return {}
    idx = [h - 1 for h in hs]
    real = _chw(rep.real[cam][[rep.index(h) for h in hs]])
    preds = {"forecast": forecast[idx].float().clamp(0, 1), "codec": recon,
             "persistence": _chw(rep.now[cam]).expand_as(real)}
    full = {s: frame_metrics(p, real) for s, p in preds.items()}
    size = real.shape[-1]
    out = {}
    for k, h in enumerate(hs):
        entry = {s: {"psnr": full[s][0][k], "ssim": full[s][1][k], "mse": full[s][2][k]} for s in preds}
        box = boxes_mask(rep.boxes[cam][rep.index(h)], size)
        seg = np.asarray(rep.masks[cam][rep.index(h)], dtype=bool) if cam in rep.masks else box
        for name, mask in (("object", seg), ("object_box", box)):
            entry[name] = None
            if mask.any():
                entry[name] = {"pixels": int(mask.sum())}
                for s, p in preds.items():
                    psnr_v, mse_v = region_psnr(p[k], real[k], mask)
                    entry[name][s] = {"psnr": psnr_v, "mse": mse_v}
        out[str(h)] = entry
    return out


# ------------------------------------------------------------------------------------ sheet
def write_sheet(path: Path, samples: list[dict], horizons) -> None:
    """PNG: per sample and camera, a title and three rows at ``horizons``: the forecast, the real
    frame, and the codec's reconstruction of the real frame (the ceiling); object boxes in yellow."""
    from PIL import Image, ImageDraw

    if not samples:
        empty = Image.new("RGB", (320, 24), "white")
        ImageDraw.Draw(empty).text((4, 4), "no decision reached every horizon", fill="black")
        empty.save(path)
        return
    size = next(iter(samples[0]["forecast"].values())).shape[1]
    scale = max(1, math.ceil(128 / size))
    tile, gap, label_w, title_h = size * scale, 4, 76, 16
    rows = [(s, cam) for s in samples for cam in s["forecast"]]
    width = label_w + len(horizons) * (tile + gap)
    block = title_h + 3 * (tile + gap)
    sheet = Image.new("RGB", (width, 16 + len(rows) * block), "white")
    draw = ImageDraw.Draw(sheet)
    for j, h in enumerate(horizons):
        draw.text((label_w + j * (tile + gap) + 2, 2), f"h = {h}", fill="black")
    for r, (s, cam) in enumerate(rows):
        y = 16 + r * block
        draw.text((2, y + 2), f"episode {s['episode']} (seed {s['seed']}), decision {s['decision']} at step "
                              f"{s['step']}, {cam}", fill="black")
        for row, (name, frames) in enumerate((("forecast", s["forecast"][cam]), ("real", s["real"][cam]),
                                              ("codec(real)", s["codec"][cam]))):
            y0 = y + title_h + row * (tile + gap)
            draw.text((2, y0 + tile // 2 - 6), name, fill="black")
            for j in range(len(horizons)):
                img = Image.fromarray(frames[j]).resize((tile, tile), Image.NEAREST)
                x0 = label_w + j * (tile + gap)
                sheet.paste(img, (x0, y0))
                for box in s["boxes"][cam][j]:
                    if box is not None:
                        r0, c0, r1, c1 = box
                        draw.rectangle([x0 + c0 * scale, y0 + r0 * scale, x0 + c1 * scale - 1, y0 + r1 * scale - 1],
                                       outline=(255, 220, 0))
    sheet.save(path)


def _pick(n: int, k: int) -> list[int]:
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(k, n))}) if n and k else []


# ------------------------------------------------------------------------------------ run
class _Run:
    """Book-keeping of one measurement run: the per-decision records, sheet samples, arrays, timings."""

    def __init__(self, cfg: ForecastQualityConfig, policy, action_mode: str, cams, replayer, bodies,
                 segmenter=None):
        self.cfg, self.policy, self.action_mode, self.cams = cfg, policy, action_mode, cams
        self.replayer, self.bodies, self.segmenter = replayer, bodies, segmenter
        self.codec = policy.module[2].codec  # the previews' decoder: the ceiling uses the same codec
        self.stride = policy.action_stride
        self.planned = planned_decisions(cfg.max_steps, policy.horizon * self.stride, cfg.decisions_per_episode)
        self.records, self.episodes, self.samples, self.arrays = [], [], [], []
        self.timing = {"proposal": [], "replay": [], "metrics": []}
        self.checked_frames = 0

    def _frames_equal(self, rep_frames: dict, td, j: int | None) -> bool:
        self.checked_frames += len(self.cams)
        return all(np.array_equal(rep_frames[c] if j is None else rep_frames[c][j],
                                  td["observation", "image", c].permute(1, 2, 0).numpy()) for c in self.cams)

    def measure(self, td, proposal, chunk: np.ndarray, ep: dict, decision: int) -> "Replay":
        cfg, cams = self.cfg, self.cams
        t0 = time.perf_counter()
        rep = replay_proposal(self.replayer, td, chunk, cams, self.bodies, cfg.margin, self.stride, self.segmenter)
        t1 = time.perf_counter()
        forecast = {c: proposal["forecast", "image", c][0].float().cpu() for c in cams}
        recon = {c: codec_reconstruction(self.codec, rep, c, cfg.horizons, self.policy.bf16) for c in cams}
        rec = {"episode": ep["index"], "seed": ep["seed"], "decision": decision, "step": ep["steps"],
               "replayed": rep.length,
               "cameras": {c: decision_metrics(forecast[c], rep, c, recon[c], cfg.horizons) for c in cams},
               # the replay's decision-time frame is the env's; the executed steps are compared in episode()
               "env_match": self._frames_equal(rep.now, td, None), "env_checked_steps": 0}
        self.timing["replay"].append(t1 - t0)
        self.timing["metrics"].append(time.perf_counter() - t1)
        self.records.append(rec)
        ep["measured"] += 1
        if rep.index(max(cfg.horizons)) < rep.length:
            idx = [h - 1 for h in cfg.horizons]
            real_idx = [rep.index(h) for h in cfg.horizons]
            self.samples.append({"episode": ep["index"], "seed": ep["seed"], "decision": decision, "step": ep["steps"],
                                 "forecast": {c: _to_u8(forecast[c][idx]) for c in cams},
                                 "real": {c: rep.real[c][real_idx] for c in cams},
                                 "codec": {c: _to_u8(recon[c]) for c in cams},
                                 "boxes": {c: [rep.boxes[c][k] for k in real_idx] for c in cams}})
        if cfg.save_arrays:
            self.arrays.append(_array_row(td, chunk, rep, forecast, cams, ep, decision,
                                          self.policy.horizon * self.stride))
        return rep

    def episode(self, index: int) -> dict:
        """One closed-loop episode on env seed ``cfg.seed + index``, up to its last measured decision."""
        cfg = self.cfg
        ep = {"index": index, "seed": cfg.seed + index, "episode_seed": None, "planned": len(self.planned),
              "measured": 0, "steps": 0, "success": False, "ended": "measured"}
        env = make_env(cfg, self.policy, self.action_mode, ep["seed"])
        try:
            td = env.reset()
            ep["episode_seed"] = int(td["episode_seed"].item())
            for decision in range(self.planned[-1] + 1):
                t0 = time.perf_counter()
                proposal = self.policy(td.unsqueeze(0))
                self.timing["proposal"].append(time.perf_counter() - t0)
                # the policy's T commands as the env runs them: [T·S, d_a], physical units
                chunk = expand_commands(proposal["vla_action", "chunk"].float().cpu(),
                                        td[LAST_COMMAND_KEY][None].float(), self.stride)[0].numpy()
                rep = self.measure(td, proposal, chunk, ep, decision) if decision in self.planned else None
                if decision == self.planned[-1]:
                    break  # nothing after the last measured decision is used
                for j, a in enumerate(chunk):  # the full chunk, as the replay executed it
                    td["action"] = torch.as_tensor(a)
                    td = env.step(td)["next"]
                    ep["steps"] += 1
                    if rep is not None and j < rep.length:
                        rec = self.records[-1]
                        rec["env_match"] = self._frames_equal(rep.real, td, j) and rec["env_match"]
                        rec["env_checked_steps"] += 1
                    if bool(td["done"].item()):
                        break
                if bool(td["done"].item()):
                    ep["success"] = bool(td["success"].item())
                    ep["ended"] = "success" if ep["success"] else (
                        "diverged" if bool(td["diverged"].item()) else "truncated")
                    break
        finally:
            env.close()
        self.episodes.append(ep)
        return ep


def run(cfg: ForecastQualityConfig) -> dict:
    """Run the measurement; returns the ``forecast_quality.json`` dict (also written under ``cfg.out``)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from tqdm import tqdm

    from pact_rl.collectors.evaluate import write_json_atomic
    from pact_rl.data.object_masks import ObjectSegmenter
    from pact_rl.envs.projection import task_object_bodies
    from pact_rl.envs.replay import SimReplayer

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    policy, action_mode = make_policy(cfg)
    print(f"precision: {policy.precision.reason}")
    cams = tuple(cfg.cameras or policy.cameras)
    T, size = policy.horizon, policy.history_encoder.config.image_size
    # the replay is never truncated: it runs a whole chunk even past the env's step limit
    replayer = SimReplayer(cfg.task, variant=cfg.variant, cameras=cams, image_size=size, action_mode=action_mode,
                           max_steps=cfg.max_steps + T)
    bodies = task_object_bodies(replayer.env.task, replayer.env.physics.model.ptr)
    segmenter = ObjectSegmenter(replayer.env.task, replayer.env.physics.model.ptr, cams, size)
    object_geom_names = [replayer.env.physics.model.ptr.geom(g).name for g in segmenter.geoms]
    state = _Run(cfg, policy, action_mode, cams, replayer, bodies, segmenter)
    n_planned = len(state.planned)
    max_episodes = max(cfg.episodes, 3 * math.ceil(cfg.min_decisions / n_planned))
    bar = tqdm(total=max(cfg.episodes * n_planned, cfg.min_decisions), desc="forecast quality", unit="decision")
    try:
        i = 0
        while i < cfg.episodes or (len(state.records) < cfg.min_decisions and i < max_episodes):
            ep = state.episode(i)
            bar.update(ep["measured"])
            i += 1
    finally:
        bar.close()
        segmenter.close()
        replayer.close()

    records = state.records
    result = {
        "format": FORMAT, "checkpoint": str(cfg.checkpoint), "config": cfg.to_json(),
        "precision": policy.precision.as_dict(),
        "policy": {"cameras": list(policy.cameras), "image_size": size, "horizon": T, "action_mode": action_mode,
                   "variant": policy.sampler.flow.config.variant,
                   "metadata": {k: policy.metadata[k] for k in ("step", "codec_fingerprint", "flow_fingerprint",
                                                                "allocation") if k in policy.metadata}},
        "object_bodies": list(bodies), "object_geoms": object_geom_names,
        "object_region": "segmentation (object geoms' pixels); object_box: projected boxes + margin",
        "cameras": list(cams), "horizons": list(cfg.horizons),
        "planned_decisions": state.planned, "decisions": len(records), "episodes": state.episodes,
        "metrics": summarize(records, cams, cfg.horizons),
        "alignment": {"checked_frames": state.checked_frames,
                      "mismatched_decisions": sum(not r["env_match"] for r in records)},
        "timing_s": {"wall": time.perf_counter() - t_start, "proposals": len(state.timing["proposal"]),
                     **{f"{k}_mean": float(np.mean(v)) if v else None for k, v in state.timing.items()}},
        "records": records,
    }
    write_json_atomic(out / "forecast_quality.json", result)
    picked = [state.samples[k] for k in _pick(len(state.samples), cfg.sheet_decisions)]
    write_sheet(out / "forecast_vs_reality.png", picked, cfg.horizons)
    if cfg.save_arrays:
        _write_arrays(out / "decisions.npz", state.arrays)
    return result


def _to_u8(images: torch.Tensor) -> np.ndarray:
    """float ``[..., 3, S, S]`` in [0, 1] -> uint8 ``[..., S, S, 3]``."""
    return (images.clamp(0, 1).movedim(-3, -1) * 255).round().to(torch.uint8).numpy()


def _array_row(td, chunk, rep: Replay, forecast: dict, cams, ep: dict, decision: int, T: int) -> dict:
    row = {"episode": ep["index"], "seed": ep["seed"], "episode_seed": ep["episode_seed"], "decision": decision,
           "step": int(td["sim", "step"].item()), "sim_state": td["sim", "state"].numpy().copy(),
           "actions": chunk.astype(np.float32), "replayed": rep.length}
    for c in cams:
        real = np.zeros((T, *rep.real[c].shape[1:]), dtype=np.uint8)
        real[:rep.length] = rep.real[c]
        row[f"real.{c}"] = real
        row[f"now.{c}"] = rep.now[c]
        row[f"forecast.{c}"] = _to_u8(forecast[c])  # [T, S, S, 3]
    return row


def _write_arrays(path: Path, rows: list[dict]) -> None:
    if not rows:
        np.savez_compressed(path)
        return
    np.savez_compressed(path, **{k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]})


def print_summary(result: dict) -> None:
    def f(x):
        return "   -  " if x is None else f"{x:6.2f}"

    print(f"{result['decisions']} decisions, {len(result['episodes'])} episodes, object bodies "
          f"{result['object_bodies']}, alignment mismatches {result['alignment']['mismatched_decisions']}")
    for cam, per_h in result["metrics"].items():
        print(f"{cam}: {'h':>3} {'n':>4}  {'PSNR fc':>7} {'codec':>6} {'static':>6}  {'SSIM fc':>7} {'codec':>6}"
              f"  {'obj n':>5} {'objPSNR fc':>10} {'codec':>6} {'static':>6}  {'box fc':>6} {'codec':>6}")
        for h, e in per_h.items():
            o = e["object"]
            print(f"{'':{len(cam) + 1}} {h:>3} {e['n']:>4}  {f(e['forecast']['psnr']['mean']):>7} "
                  f"{f(e['codec']['psnr']['mean'])} {f(e['persistence']['psnr']['mean'])}  "
                  f"{f(e['forecast']['ssim']['mean']):>7} {f(e['codec']['ssim']['mean'])}  {o['n']:>5} "
                  f"{f(o['forecast']['psnr']['mean']):>10} {f(o['codec']['psnr']['mean'])} "
                  f"{f(o['persistence']['psnr']['mean'])}  {f(e['object_box']['forecast']['psnr']['mean'])} "
                  f"{f(e['object_box']['codec']['psnr']['mean'])}")


def parse_args(argv: list[str] | None = None) -> ForecastQualityConfig:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="policy directory (train_wam) or shipped name")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--task", default="transfer_cube")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000, help="first env seed (held out: demos use 0..)")
    p.add_argument("--decisions-per-episode", type=int, default=10)
    p.add_argument("--min-decisions", type=int, default=0, help="run further episodes until this many")
    p.add_argument("--max-steps", type=int, default=400)
    p.add_argument("--image-size", type=int, default=None, help="default: the policy's")
    p.add_argument("--cameras", nargs="+", default=None, help="default: the policy's")
    p.add_argument("--variant", default="clean")
    p.add_argument("--horizons", type=int, nargs="+", default=[4, 8, 12, 16])
    p.add_argument("--margin", type=int, default=3, help="object box margin in px")
    p.add_argument("--steps", type=int, default=10, help="Euler steps of the flow sampler")
    add_bf16_argument(p)  # auto (default) | true | false; --bf16 alone = true
    p.add_argument("--sheet-decisions", type=int, default=4)
    p.add_argument("--save-arrays", action="store_true", help="also write decisions.npz")
    p.add_argument("--threads", type=int, default=None)
    a = vars(p.parse_args(argv))
    return ForecastQualityConfig(**a)


def main(argv: list[str] | None = None) -> dict:
    cfg = parse_args(argv)
    result = run(cfg)
    print_summary(result)
    print(f"wrote {Path(cfg.out) / 'forecast_quality.json'} and {Path(cfg.out) / 'forecast_vs_reality.png'} "
          f"({result['timing_s']['wall']:.1f} s)")
    return result


if __name__ == "__main__":
    main()

"""Train the learned Proposal Review reviewer (``pact_rl.modules.learned_reviewer``) on harvested proposals.

TorchRL sota-implementations style: a typed config (``TrainReviewerConfig``, defaults mirrored in
``recipes/train_reviewer.json``), ``make_*`` builders, and one ``main(cfg)`` that reads top to bottom.

Data: the proposals ``pact-rl harvest-proposals`` wrote (``data.proposals``: one folder, or several
separated by commas), each with its current frames, decoded previews and the replay label of every
prefix h ∈ {4, 8, 12, 16}. They are split by episode (env seed) into train and val
(``data.val_fraction``, seeded), so no episode is on both sides. The reviewer input condition
``inputs`` decides what a request shows: ``previews`` (the previews at 4..h), ``current_only`` (none)
or ``copied_current`` (the current frame in place of every preview) — one reviewer per condition,
as the paper's Table (a) compares them.

Target of the request at h: the label's first failing checkpoint (the blocked checkpoint of its R or
U) or "qualified through h" (A). Loss: cross-entropy over the classes a request at h can name, with
class weights ``freq^-optim.class_weight_power``. Each proposal's frames are encoded once per step
and read at the four h. Augmentation: one random shift of up to ``train.shift`` pixels per proposal
(the same for all its frames). The epoch with the lowest val loss is kept.

Calibration on val (``pact_rl.modules.learned_reviewer.Calibration``): the temperature minimising the
val NLL; ``approve_threshold`` minimising FA + FR of the reviewer and the PR controller together on the
val proposals (the diagnostics' definition: every prefix counts once, k from ``select_prefix``)
among the thresholds that keep val FR ≤ ``calibration.max_fr`` (a false rejection costs a resample
and four abort the episode, so a reviewer that cannot tell failures apart degrades to approving,
i.e. to the w/o-PR protocol, rather than to vetoing);
``reject_threshold`` the lowest failure probability whose rejections were right at least
``calibration.reject_precision`` of the time on val (1.0 when none: then every non-approval is U).

Writes ``<out>/reviewer/`` (``save_reviewer``: ``reviewer.json`` + ``reviewer.safetensors``), the
best-epoch checkpoint, ``<out>/metrics.jsonl`` and ``<out>/summary.json``.

    python recipes/train_reviewer.py --proposals runs/pr/harvest_train --out runs/pr/reviewer_previews \\
        [--inputs previews|current_only|copied_current] [--set optim.epochs=20 ...]
    python recipes/train_reviewer.py --recalibrate runs/pr/reviewer_previews [--max-fr 0.1]
    python recipes/train_reviewer.py --score runs/pr/reviewer_previews/reviewer --proposals runs/pr/harvest_heldout
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pact_rl import training

DEFAULT_CONFIG = Path(__file__).with_suffix(".json")
CHECKPOINTS = (4, 8, 12, 16)


# ----------------------------------------------------------------------------------------- config
@dataclass
class DataConfig:
    proposals: str | None = None         # harvested proposal folder(s), comma-separated
    val_fraction: float = 0.2            # share of episodes (env seeds) held out for val/calibration
    split_seed: int = 0


@dataclass
class NetSection:
    channels: tuple[int, ...] = (32, 64, 96, 128)
    width: int = 192
    layers: int = 2
    heads: int = 4
    dropout: float = 0.1


@dataclass
class OptimConfig:
    lr: float = 1e-3
    weight_decay: float = 0.05
    epochs: int = 20
    warmup_steps: int = 50
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    class_weight_power: float = 0.5      # class weight = frequency ** -power (0: unweighted)


@dataclass
class TrainSection:
    batch_size: int = 32                 # proposals per step (x 4 requests)
    shift: int = 4                       # random-shift augmentation, pixels
    seed: int = 0
    time_limit_min: float | None = None
    num_threads: int | None = None
    device: str = "cpu"


@dataclass
class CalibrationSection:
    reject_precision: float = 0.8
    max_fr: float = 0.1                  # approve_threshold keeps val FR at or below this (a false
                                         # rejection costs a resample, four of them abort the episode)


@dataclass
class TrainReviewerConfig:
    out: str = "runs/reviewer"
    inputs: str = "previews"             # previews | current_only | copied_current
    data: DataConfig = field(default_factory=DataConfig)
    net: NetSection = field(default_factory=NetSection)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainSection = field(default_factory=TrainSection)
    calibration: CalibrationSection = field(default_factory=CalibrationSection)


def config_from_dict(d: dict) -> TrainReviewerConfig:
    return training.config_from_dict(TrainReviewerConfig, d)


def config_to_dict(cfg: TrainReviewerConfig) -> dict:
    return dataclasses.asdict(cfg)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="JSON config file (its keys replace the defaults listed below)")
    p.add_argument("--proposals", help="harvested proposal folder(s), comma-separated (data.proposals)")
    p.add_argument("--out", help="run directory (reviewer/, metrics.jsonl, summary.json)")
    p.add_argument("--inputs", choices=("previews", "current_only", "copied_current"),
                   help="the reviewer-input condition (inputs)")
    p.add_argument("--epochs", type=int, help="optim.epochs")
    p.add_argument("--time-limit-min", type=float,
                   help="stop after this many minutes of training (train.time_limit_min)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set optim.lr=1e-3 (repeatable)")
    return p


def parse_config(argv=None, parser: argparse.ArgumentParser | None = None) -> TrainReviewerConfig:
    """The config from the command line: ``--config`` file (default the JSON beside this script),
    then ``--set KEY=VALUE`` overrides, then the plain flags (``parser``: default :func:`build_parser`)."""
    p = parser or build_parser()
    a = p.parse_args(argv)
    d = config_to_dict(TrainReviewerConfig())
    if a.config:
        d = config_to_dict(config_from_dict(training.load_config(a.config)))  # validates names
    for item in a.set:
        training.apply_override(d, item)
    for flag, (sec, name) in {"proposals": ("data", "proposals"), "epochs": ("optim", "epochs"),
                              "time_limit_min": ("train", "time_limit_min")}.items():
        if getattr(a, flag) is not None:
            d[sec][name] = getattr(a, flag)
    if a.out is not None:
        d["out"] = a.out
    if a.inputs is not None:
        d["inputs"] = a.inputs
    cfg = config_from_dict(d)
    if not cfg.data.proposals:
        p.error("--proposals DIR is required (a folder written by pact-rl harvest-proposals)")
    return cfg


# --------------------------------------------------------------------------------------- data
@dataclass
class ProposalSet:
    """Proposals as tensors: ``frames`` uint8 [N, C, 5, 3, S, S] (current + checkpoints 4..16),
    ``targets`` int64 [N, 4] (class per h), ``failed`` bool [N, 4], ``words`` int64 [N, L],
    ``episodes`` int64 [N] (env seed)."""

    frames: torch.Tensor
    targets: torch.Tensor
    failed: torch.Tensor
    words: torch.Tensor
    episodes: torch.Tensor
    cameras: tuple

    def __len__(self) -> int:
        return self.frames.shape[0]

    def subset(self, idx) -> "ProposalSet":
        idx = torch.as_tensor(idx, dtype=torch.long)
        return ProposalSet(self.frames[idx], self.targets[idx], self.failed[idx], self.words[idx],
                           self.episodes[idx], self.cameras)


def target_class(status: str, blocked) -> int:
    """The class of one label: ``OK_CLASS`` for A, else the index of its blocked checkpoint."""
    from pact_rl.modules.learned_reviewer import OK_CLASS

    if status == "A":
        return OK_CLASS
    return CHECKPOINTS.index(blocked) if blocked in CHECKPOINTS else 0


def load_proposal_set(folders: str, vocab: int, max_words: int) -> ProposalSet:
    from pact_rl.collectors.diagnostics import load_proposals
    from pact_rl.modules.learned_reviewer import hash_instruction

    items = []
    for folder in [f for f in str(folders).split(",") if f]:
        items.extend(load_proposals(folder))
    cams = tuple(items[0].current)
    idx = np.asarray(CHECKPOINTS) - 1
    frames, targets, failed, words, episodes = [], [], [], [], []
    for p in items:
        if tuple(p.current) != cams:
            raise ValueError(f"{p.path}: cameras {list(p.current)}, expected {list(cams)} like the first proposal")
        frames.append(np.stack([np.concatenate([p.current[c][None], p.previews[c][idx]]) for c in cams]))
        targets.append([target_class(p.labels[h].status, p.labels[h].blocked) for h in CHECKPOINTS])
        failed.append([not p.qualified(h) for h in CHECKPOINTS])
        words.append(hash_instruction(p.instruction, vocab, max_words))
        episodes.append(int(p.source.get("env_seed", p.privileged["episode_seed"])))
    return ProposalSet(torch.from_numpy(np.stack(frames)), torch.tensor(targets), torch.tensor(failed),
                       torch.tensor(words), torch.tensor(episodes), cams)


def split_by_episode(data: ProposalSet, val_fraction: float, seed: int) -> tuple[ProposalSet, ProposalSet]:
    eps = np.unique(data.episodes.numpy())
    rng = np.random.default_rng(seed)
    n_val = max(1, int(round(val_fraction * len(eps)))) if len(eps) > 1 else 0
    val_eps = set(rng.permutation(eps)[:n_val].tolist())
    is_val = np.array([int(e) in val_eps for e in data.episodes.numpy()])
    return data.subset(np.nonzero(~is_val)[0]), data.subset(np.nonzero(is_val)[0])


def condition_inputs(frames: torch.Tensor, inputs: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(frames [B*4, C, 5, ...] as the request at each h shows them, preview_mask [B*4, 4])`` for
    proposals ``[B, C, 5, ...]``, rows ordered (proposal, h)."""
    B = frames.shape[0]
    n = torch.arange(1, len(CHECKPOINTS) + 1)  # previews at h = 4n
    mask = (torch.arange(len(CHECKPOINTS))[None] < n[:, None])  # [4 (h), 4 (slot)]
    if inputs == "current_only":
        frames = frames.clone()
        frames[:, :, 1:] = 0
        mask = torch.zeros_like(mask)
    elif inputs == "copied_current":
        frames = frames[:, :, :1].expand_as(frames).clone()
    elif inputs != "previews":
        raise ValueError(f"inputs: expected previews, current_only or copied_current, got {inputs!r}")
    return frames, mask.repeat(B, 1)


def shift_batch(frames: torch.Tensor, shift: int, gen: torch.Generator) -> torch.Tensor:
    """One random translation (±shift px, edge padding) per proposal, the same for all its frames."""
    if shift <= 0:
        return frames
    B, C, N, ch, H, W = frames.shape
    x = frames.reshape(B, C * N * ch, H, W).float()
    x = F.pad(x, (shift, shift, shift, shift), mode="replicate")
    dx = torch.randint(0, 2 * shift + 1, (B,), generator=gen)
    dy = torch.randint(0, 2 * shift + 1, (B,), generator=gen)
    out = torch.stack([x[b, :, dy[b]:dy[b] + H, dx[b]:dx[b] + W] for b in range(B)])
    return out.round().to(torch.uint8).reshape(B, C, N, ch, H, W)


# ------------------------------------------------------------------------------------- builders
def make_net(cfg: TrainReviewerConfig, cameras: tuple, image_size: int):
    from pact_rl.modules.learned_reviewer import ReviewerNet, ReviewerNetConfig

    torch.manual_seed(cfg.train.seed)
    n = cfg.net
    return ReviewerNet(ReviewerNetConfig(cameras=cameras, image_size=image_size, channels=tuple(n.channels),
                                         width=n.width, layers=n.layers, heads=n.heads, dropout=n.dropout))


def request_logits(net, frames: torch.Tensor, words: torch.Tensor, inputs: str) -> torch.Tensor:
    """Logits ``[B, 4 (h), 5]`` of the four requests of each proposal (frames encoded once)."""
    B = frames.shape[0]
    f, mask = condition_inputs(frames, inputs)
    if inputs == "previews":
        tok = net.encode_frames(f)
    else:  # every slot holds the current frame (copied) or nothing (masked): encode it once
        tok = net.embed(net.frame_features(f[:, :, :1]).expand(-1, -1, f.shape[2], -1))
    tok = tok.repeat_interleave(len(CHECKPOINTS), dim=0)
    horizon = torch.tensor(CHECKPOINTS).repeat(B)
    return net.read(tok, mask, horizon, words.repeat_interleave(len(CHECKPOINTS), dim=0)).view(B, len(CHECKPOINTS), -1)


@torch.no_grad()
def all_logits(net, data: ProposalSet, inputs: str, batch_size: int = 64) -> torch.Tensor:
    net.eval()
    out = [request_logits(net, data.frames[i:i + batch_size], data.words[i:i + batch_size], inputs)
           for i in range(0, len(data), batch_size)]
    return torch.cat(out) if out else torch.zeros(0, len(CHECKPOINTS), len(CHECKPOINTS) + 1)


def weighted_ce(logits: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1), weight=weights)


# ---------------------------------------------------------------------------------- calibration
def controller_rates(logits: torch.Tensor, failed: torch.Tensor, cal) -> dict:
    """FA / FR of answers from ``logits [N, 4, 5]`` under ``cal`` with the PR controller, over every
    prefix (the diagnostics' definition), and the mean k."""
    from pact_rl.collectors.controller import select_prefix
    from pact_rl.modules.learned_reviewer import answer_from_logits

    fa = fr = 0
    ks = []
    for i in range(logits.shape[0]):
        answers = [answer_from_logits(logits[i, j], h, cal) for j, h in enumerate(CHECKPOINTS)]
        k = select_prefix([a.status for a in answers], [a.blocked for a in answers])
        ks.append(k)
        for j, h in enumerate(CHECKPOINTS):
            if failed[i, j] and k >= h:
                fa += 1
            if not failed[i, j] and k < h:
                fr += 1
    n_failed = int(failed.sum())
    n_qual = failed.numel() - n_failed
    return {"FA": fa / n_failed if n_failed else None, "FR": fr / n_qual if n_qual else None,
            "false_approvals": fa, "failed_prefixes": n_failed, "false_rejections": fr,
            "qualified_prefixes": n_qual, "mean_k": float(np.mean(ks)) if ks else None}


def fit_temperature(logits: torch.Tensor, targets: torch.Tensor) -> float:
    best_t, best_nll = 1.0, math.inf
    flat, tgt = logits.reshape(-1, logits.shape[-1]), targets.reshape(-1)
    for t in np.exp(np.linspace(math.log(0.25), math.log(8.0), 61)):
        nll = float(F.cross_entropy(flat / t, tgt))
        if nll < best_nll:
            best_t, best_nll = float(t), nll
    return best_t


def calibrate(logits: torch.Tensor, targets: torch.Tensor, failed: torch.Tensor, reject_precision: float,
              max_fr: float = 1.0):
    """The :class:`Calibration` chosen on val (see the module docstring)."""
    from pact_rl.modules.learned_reviewer import OK_CLASS, Calibration

    t = fit_temperature(logits, targets)
    p_ok = torch.softmax(logits / t, dim=-1)[..., OK_CLASS]
    best = None
    grid = np.unique(np.concatenate([np.linspace(0.0, 1.0, 101), p_ok.reshape(-1).numpy()]))
    for tau in grid:  # every distinct threshold the val probabilities allow
        r = controller_rates(logits, failed, Calibration(t, float(tau), 0.5))
        if (r["FR"] or 0.0) > max_fr + 1e-12:
            continue
        score = (r["FA"] or 0.0) + (r["FR"] or 0.0)
        if best is None or score < best[0] - 1e-12:
            best = (score, float(tau), r)
    tau_a = best[1] if best is not None else 0.0  # tau = 0 approves everything (FR = 0) 
    p_fail, fail = (1 - p_ok).reshape(-1), failed.reshape(-1)
    tau_r = 1.0
    below = p_ok.reshape(-1) < tau_a  # the requests that are not approved
    for thr in np.linspace(1 - tau_a, 1.0, 51):
        sel = below & (p_fail >= thr)
        if int(sel.sum()) >= 5 and float(fail[sel].float().mean()) >= reject_precision:
            tau_r = float(thr)
            break
    cal = Calibration(temperature=t, approve_threshold=tau_a, reject_threshold=tau_r)
    cal.fitted_on = {"proposals": int(logits.shape[0]), **controller_rates(logits, failed, cal)}
    return cal


# ------------------------------------------------------------------------------------------- main
def main(cfg: TrainReviewerConfig) -> dict:
    from pact_rl.modules.learned_reviewer import OK_CLASS, LearnedReviewer, save_reviewer

    if cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    from pact_rl.modules.learned_reviewer import ReviewerNetConfig

    words = {f.name: f.default for f in dataclasses.fields(ReviewerNetConfig)}
    data = load_proposal_set(cfg.data.proposals, words["vocab"], words["max_words"])
    image_size = int(data.frames.shape[-1])
    train, val = split_by_episode(data, cfg.data.val_fraction, cfg.data.split_seed)
    if len(train) == 0 or len(val) == 0:
        raise ValueError(f"data.proposals: {len(data)} proposals from {len(np.unique(data.episodes))} episodes "
                         f"give an empty train or val split (val_fraction={cfg.data.val_fraction}); harvest more "
                         f"episodes")
    print(f"proposals: {len(train)} train / {len(val)} val ({len(np.unique(train.episodes))} / "
          f"{len(np.unique(val.episodes))} episodes); failed prefixes {int(train.failed.sum())} / "
          f"{train.failed.numel()} train")
    net = make_net(cfg, data.cameras, image_size)
    counts = torch.bincount(train.targets.reshape(-1), minlength=OK_CLASS + 1).float()
    weights = None
    if cfg.optim.class_weight_power > 0:
        weights = torch.where(counts > 0, counts.clamp(min=1) ** -cfg.optim.class_weight_power, torch.zeros(()))
        weights = weights / (weights * counts).sum() * counts.sum()
    steps_per_epoch = math.ceil(len(train) / cfg.train.batch_size)
    max_steps = steps_per_epoch * cfg.optim.epochs
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, training.warmup_cosine(cfg.optim.warmup_steps, max_steps,
                                                                         cfg.optim.min_lr_ratio))
    gen = torch.Generator().manual_seed(cfg.train.seed)
    best = (math.inf, None, -1)
    log = (out / "metrics.jsonl").open("a")
    step = 0
    for epoch in range(cfg.optim.epochs):
        net.train()
        perm = torch.randperm(len(train), generator=gen)
        losses = []
        for i in range(0, len(train), cfg.train.batch_size):
            idx = perm[i:i + cfg.train.batch_size]
            frames = shift_batch(train.frames[idx], cfg.train.shift, gen)
            loss = weighted_ce(request_logits(net, frames, train.words[idx], cfg.inputs), train.targets[idx], weights)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.optim.grad_clip)
            opt.step()
            sched.step()
            losses.append(loss.item())
            step += 1
        vl = all_logits(net, val, cfg.inputs)
        val_loss = float(weighted_ce(vl, val.targets, weights))
        acc = float((vl.argmax(-1) == val.targets).float().mean())
        row = {"epoch": epoch, "step": step, "train_loss": float(np.mean(losses)), "val_loss": val_loss,
               "val_acc": acc, "elapsed_s": time.perf_counter() - t0}
        log.write(json.dumps(row) + "\n")
        log.flush()
        print(f"epoch {epoch:3d} train {row['train_loss']:.4f} val {val_loss:.4f} acc {acc:.3f} "
              f"({row['elapsed_s']:.0f} s)")
        if val_loss < best[0]:
            best = (val_loss, {k: v.detach().clone() for k, v in net.state_dict().items()}, epoch)
        if cfg.train.time_limit_min and time.perf_counter() - t0 > 60 * cfg.train.time_limit_min:
            print(f"time limit {cfg.train.time_limit_min} min reached after epoch {epoch}")
            break
    net.load_state_dict(best[1])
    vl = all_logits(net, val, cfg.inputs)
    cal = calibrate(vl, val.targets, val.failed, cfg.calibration.reject_precision, cfg.calibration.max_fr)
    record = {"train_config": config_to_dict(cfg), "best_epoch": best[2], "best_val_loss": best[0],
              "train_proposals": len(train), "val_proposals": len(val),
              "train_episodes": sorted(int(e) for e in np.unique(train.episodes)),
              "val_episodes": sorted(int(e) for e in np.unique(val.episodes)),
              "class_counts": counts.tolist(), "wall_s": time.perf_counter() - t0}
    path = save_reviewer(out / "reviewer", net, cal, inputs=cfg.inputs, record=record)
    reviewer = LearnedReviewer(path)  # round trip: the saved reviewer is what gets reported
    summary = {"reviewer": str(path), "inputs": cfg.inputs, "calibration": dataclasses.asdict(reviewer.calibration),
               **record}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    fo = cal.fitted_on
    print(f"best epoch {best[2]}; calibration T={cal.temperature:.2f} approve>={cal.approve_threshold:.2f} "
          f"reject>={cal.reject_threshold:.2f}; val FA {fo['FA']} FR {fo['FR']} mean k {fo['mean_k']}")
    print(f"reviewer: {path}")
    return summary


def recalibrate(run_dir, proposals: str | None = None, *, reject_precision: float | None = None,
                max_fr: float | None = None) -> dict:
    """Choose the calibration of a trained reviewer (``<run_dir>/reviewer``) again on its val
    episodes (from ``<run_dir>/summary.json``), e.g. after the calibration rule changed; rewrites
    ``reviewer.json`` and ``summary.json``. The weights are not touched."""
    from pact_rl.modules.learned_reviewer import load_reviewer, save_reviewer

    run = Path(run_dir)
    summary = json.loads((run / "summary.json").read_text())
    cfg = config_from_dict(summary["train_config"])
    if reject_precision is not None:
        cfg.calibration.reject_precision = reject_precision
    if max_fr is not None:
        cfg.calibration.max_fr = max_fr
    net, _, meta = load_reviewer(run / "reviewer")
    data = load_proposal_set(proposals or cfg.data.proposals, net.config.vocab, net.config.max_words)
    val_eps = set(summary["val_episodes"])
    val = data.subset([i for i, e in enumerate(data.episodes.tolist()) if e in val_eps])
    cal = calibrate(all_logits(net, val, meta["inputs"]), val.targets, val.failed,
                    cfg.calibration.reject_precision, cfg.calibration.max_fr)
    record = dict(meta.get("record", {}), train_config=config_to_dict(cfg))
    save_reviewer(run / "reviewer", net, cal, inputs=meta["inputs"], record=record)
    summary.update(calibration=dataclasses.asdict(cal), train_config=config_to_dict(cfg))
    (run / "summary.json").write_text(json.dumps(summary, indent=2))
    fo = cal.fitted_on
    print(f"{run}: T={cal.temperature:.2f} approve>={cal.approve_threshold:.3f} reject>={cal.reject_threshold:.2f}; "
          f"val FA {fo['FA']} FR {fo['FR']} mean k {fo['mean_k']}")
    return summary


def auc(failed: np.ndarray, score: np.ndarray) -> float | None:
    """The probability that a failed prefix scores above a qualified one (ties count half): 0.5 is a
    reviewer that cannot tell them apart, whatever its threshold."""
    failed, score = np.asarray(failed, bool), np.asarray(score, float)
    pos, neg = score[failed], score[~failed]
    if not len(pos) or not len(neg):
        return None
    return float((pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean())


def score(reviewer_dir, proposals: str, out: str | None = None) -> dict:
    """Threshold-free separation of a trained reviewer on saved proposals: per h, the AUC of its
    calibrated failure probability ``1 − p_ok`` between failed and qualified prefixes, with the
    counts. Writes ``out`` (JSON) when given."""
    from pact_rl.modules.learned_reviewer import OK_CLASS, load_reviewer

    net, cal, meta = load_reviewer(reviewer_dir)
    data = load_proposal_set(proposals, net.config.vocab, net.config.max_words)
    p_fail = 1 - torch.softmax(all_logits(net, data, meta["inputs"]) / cal.temperature, dim=-1)[..., OK_CLASS]
    result = {"reviewer": str(reviewer_dir), "inputs": meta["inputs"], "proposals": len(data), "per_h": {}}
    for j, h in enumerate(CHECKPOINTS):
        f = data.failed[:, j].numpy()
        result["per_h"][str(h)] = {"auc": auc(f, p_fail[:, j].numpy()), "failed": int(f.sum()),
                                   "qualified": int((~f).sum())}
    print(f"{reviewer_dir} ({meta['inputs']}) on {proposals}: " + ", ".join(
        f"h={h}: AUC {r['auc'] if r['auc'] is None else round(r['auc'], 3)} ({r['failed']} failed)"
        for h, r in result["per_h"].items()))
    if out:
        Path(out).write_text(json.dumps(result, indent=2))
    return result


def cli(argv=None, parser: argparse.ArgumentParser | None = None) -> dict:
    if argv is None:
        import sys

        argv = sys.argv[1:]
    if argv and argv[0] == "--recalibrate":  # train_reviewer.py --recalibrate RUN_DIR [--set calibration.max_fr=X]
        p = argparse.ArgumentParser(prog="train_reviewer.py --recalibrate")
        p.add_argument("--recalibrate", required=True, metavar="RUN_DIR")
        p.add_argument("--proposals", default=None)
        p.add_argument("--reject-precision", type=float, default=None)
        p.add_argument("--max-fr", type=float, default=None)
        a = p.parse_args(argv)
        return recalibrate(a.recalibrate, a.proposals, reject_precision=a.reject_precision, max_fr=a.max_fr)
    if argv and argv[0] == "--score":  # train_reviewer.py --score REVIEWER_DIR --proposals DIR [--json F]
        p = argparse.ArgumentParser(prog="train_reviewer.py --score")
        p.add_argument("--score", required=True, metavar="REVIEWER_DIR")
        p.add_argument("--proposals", required=True)
        p.add_argument("--json", default=None)
        a = p.parse_args(argv)
        return score(a.score, a.proposals, a.json)
    return main(parse_config(argv, parser))


if __name__ == "__main__":
    cli()

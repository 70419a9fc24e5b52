"""A learned Proposal Review reviewer: sees only images, runs locally, no API and no simulator.

It answers the same request the VLM gets (:class:`pact_rl.modules.review_contract.ReviewRequest`: the
instruction, the current frame of every camera, the previews at checkpoints 4..h of every camera and
h) through the :class:`~pact_rl.modules.review_contract.Reviewer` interface, so Proposal Review, the
planners, the fault accounting, ``evaluate`` and ``diagnose-review`` use it unchanged.

Two pieces:

* :class:`ReviewerNet` — the TensorDict module. In::

      ("review", "frames")        uint8 [B, C, 5, 3, S, S]   slot 0 the current frame, slots 1..4 the
                                                             previews at checkpoints 4, 8, 12, 16
      ("review", "preview_mask")  bool  [B, 4]               which preview slots the request holds
      ("review", "horizon")       int64 [B]                  h ∈ {4, 8, 12, 16}
      ("review", "instruction")   int64 [B, L]               hashed instruction words (0 = padding)

  Out ``("review", "logits")`` float32 [B, 5]: the first failing checkpoint of the prefix, one class
  per checkpoint c ∈ {4, 8, 12, 16} and class 4 = "qualified through h"; classes c > h are masked
  (−inf), because a request at h can only say the prefix up to h fails. A shared CNN encodes every
  frame together with its difference to the current frame (what moved), a small transformer reads
  the frame tokens (camera and slot embeddings; absent previews are masked out) with an h token and
  an instruction token, and a linear head gives the logits.

* :class:`LearnedReviewer` — the :class:`Reviewer`: request → tensordict → net → answer. With the
  calibrated probability ``p_ok`` of "qualified through h" (the logits divided by the temperature
  fitted on held-out proposals): **A** when ``p_ok ≥ approve_threshold``; otherwise **R** when the
  calibrated failure probability ``1 − p_ok ≥ reject_threshold`` and **U** in the band between (the
  reviewer is not confident either way); for R and U the blocked checkpoint is the most likely
  failing checkpoint ≤ h. Both thresholds are chosen on held-out proposals by
  ``recipes/train_reviewer.py`` (``approve_threshold`` minimises FA + FR of the reviewer and the PR
  controller together; ``reject_threshold`` is the lowest failure probability at which rejections
  were right at least ``reject_precision`` of the time), so U comes from the data, not a constant.

Checkpoints (``save_reviewer`` / ``load_reviewer``) are folders of ``reviewer.json`` (format, net
config, the input condition it was trained on, calibration, training record) and
``reviewer.safetensors``. ``LearnedReviewer("tiny-transfer-cube")`` loads the reviewer shipped with
that policy (``pact_rl.pretrained``: ``<folder>/reviewer/``).
"""

from __future__ import annotations

import json
import os
import re
import threading
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pact_rl.modules.review_contract import CHECKPOINTS, CancelToken, ReviewAnswer, Reviewer, ReviewRequest

__all__ = ["REVIEWER_FORMAT", "ReviewerNetConfig", "ReviewerNet", "LearnedReviewer", "Calibration",
           "save_reviewer", "load_reviewer", "hash_instruction", "request_tensordict", "OK_CLASS"]

REVIEWER_FORMAT = "pact_rl.reviewer/1"
OK_CLASS = len(CHECKPOINTS)  # class index of "qualified through h"
SLOTS = 1 + len(CHECKPOINTS)  # current + one preview per checkpoint
_WORD = re.compile(r"[a-z0-9]+")


@dataclass
class ReviewerNetConfig:
    cameras: tuple = ("top",)
    image_size: int = 96
    channels: tuple = (32, 64, 96, 128)   # CNN widths; each conv halves the resolution
    width: int = 192                      # transformer width
    layers: int = 2
    heads: int = 4
    vocab: int = 512                      # hashed instruction-word buckets
    max_words: int = 24
    dropout: float = 0.1

    def __post_init__(self):
        self.cameras = (self.cameras,) if isinstance(self.cameras, str) else tuple(self.cameras)
        self.channels = tuple(int(c) for c in self.channels)
        if not self.cameras:
            raise ValueError("cameras: expected at least one camera, got ()")
        if self.image_size % (2 ** len(self.channels)):
            raise ValueError(f"image_size: expected a multiple of {2 ** len(self.channels)} "
                             f"({len(self.channels)} stride-2 convs), got {self.image_size}")
        if self.width % self.heads:
            raise ValueError(f"width: expected a multiple of heads ({self.heads}), got {self.width}")


def hash_instruction(text: str, vocab: int, max_words: int) -> list[int]:
    """Word ids in [1, vocab) of ``text`` (lowercase alphanumeric words, CRC32-hashed), padded with
    0 to ``max_words`` (longer instructions are cut)."""
    ids = [1 + zlib.crc32(w.encode()) % (vocab - 1) for w in _WORD.findall(text.lower())][:max_words]
    return ids + [0] * (max_words - len(ids))


class ReviewerNet(TensorDictModuleBase):
    """The learned reviewer's network (see the module docstring for its keys)."""

    in_keys = [("review", "frames"), ("review", "preview_mask"), ("review", "horizon"), ("review", "instruction")]
    out_keys = [("review", "logits")]

    def __init__(self, config: ReviewerNetConfig | None = None):
        super().__init__()
        cfg = self.config = config or ReviewerNetConfig()
        convs, c_in = [], 6  # the frame and its difference to the current frame
        for i, c in enumerate(cfg.channels):
            convs += [nn.Conv2d(c_in, c, 5 if i == 0 else 3, stride=2, padding=2 if i == 0 else 1), nn.GELU()]
            c_in = c
        self.cnn = nn.Sequential(*convs)
        grid = cfg.image_size // 2 ** len(cfg.channels)
        self.proj = nn.Sequential(nn.Flatten(), nn.Linear(c_in * grid * grid, cfg.width), nn.LayerNorm(cfg.width))
        self.slot = nn.Parameter(torch.zeros(SLOTS, cfg.width))
        self.camera = nn.Parameter(torch.zeros(len(cfg.cameras), cfg.width))
        self.horizon = nn.Embedding(len(CHECKPOINTS), cfg.width)
        self.words = nn.EmbeddingBag(cfg.vocab, cfg.width, mode="mean", padding_idx=0)
        self.cls = nn.Parameter(torch.zeros(1, 1, cfg.width))
        layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, 2 * cfg.width, cfg.dropout, batch_first=True,
                                           norm_first=True, activation="gelu")
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.width)
        self.head = nn.Linear(cfg.width, len(CHECKPOINTS) + 1)
        nn.init.normal_(self.slot, std=0.02)
        nn.init.normal_(self.camera, std=0.02)
        nn.init.normal_(self.cls, std=0.02)

    # ------------------------------------------------------------------ pieces
    def frame_features(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 ``[B, C, N, 3, S, S]`` (slot 0 the current frame) → CNN features ``[B, C, N, width]``
        of each frame stacked with its difference to the current frame (what moved)."""
        B, C, N = frames.shape[:3]
        x = frames.float().div(255.0)
        diff = x - x[:, :, :1]
        h = torch.cat([x, diff], dim=3).flatten(0, 2)  # [B*C*N, 6, S, S]
        return self.proj(self.cnn(h)).view(B, C, N, -1)

    def embed(self, features: torch.Tensor) -> torch.Tensor:
        """Frame features ``[B, C, 5, width]`` + slot and camera embeddings."""
        return features + self.slot[None, None] + self.camera[None, :, None]

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 ``[B, C, 5, 3, S, S]`` → frame tokens ``[B, C, 5, width]`` (slot and camera
        embeddings added). Training encodes a proposal once and reads it at every h."""
        return self.embed(self.frame_features(frames))

    def read(self, tokens: torch.Tensor, preview_mask: torch.Tensor, horizon: torch.Tensor,
             instruction: torch.Tensor) -> torch.Tensor:
        """Frame tokens ``[B, C, 5, width]`` + the request → logits ``[B, 5]``."""
        B, C = tokens.shape[:2]
        h_idx = horizon.long() // CHECKPOINTS[0] - 1
        if not bool(torch.isin(horizon.long(), torch.as_tensor(CHECKPOINTS, device=horizon.device)).all()):
            raise ValueError(f"horizon: expected values in {list(CHECKPOINTS)}, got {horizon.tolist()}")
        present = torch.cat([torch.ones_like(preview_mask[:, :1]), preview_mask], dim=1).bool()  # [B, 5]
        present = present[:, None].expand(B, C, SLOTS).reshape(B, C * SLOTS)
        extra = torch.stack([self.cls.expand(B, 1, -1)[:, 0], self.horizon(h_idx),
                             self.words(instruction.long())], dim=1)  # [B, 3, width]
        seq = torch.cat([extra, tokens.reshape(B, C * SLOTS, -1)], dim=1)
        keep = torch.cat([torch.ones(B, 3, dtype=torch.bool, device=seq.device), present], dim=1)
        out = self.norm(self.encoder(seq, src_key_padding_mask=~keep)[:, 0])
        logits = self.head(out)
        beyond = torch.as_tensor(CHECKPOINTS, device=logits.device)[None] > horizon.long()[:, None]  # c > h
        return logits.masked_fill(torch.cat([beyond, torch.zeros_like(beyond[:, :1])], dim=1), float("-inf"))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        r = tensordict.get("review")
        logits = self.read(self.encode_frames(r.get("frames")), r.get("preview_mask"), r.get("horizon"),
                           r.get("instruction"))
        tensordict.set(("review", "logits"), logits)
        return tensordict


def request_tensordict(request: ReviewRequest, config: ReviewerNetConfig) -> TensorDict:
    """The net's input for one :class:`ReviewRequest` (batch size 1). Checks the cameras and the
    frame size against the net's; previews sit in the slots of their checkpoints."""
    cams = list(request.current)
    if cams != list(config.cameras):
        raise ValueError(f"request.current: the reviewer reads cameras {list(config.cameras)} in this order, "
                         f"got {cams}")
    S = config.image_size
    frames = np.zeros((len(cams), SLOTS, 3, S, S), np.uint8)
    mask = np.zeros(len(CHECKPOINTS), bool)
    counts = {cam: 0 if request.previews.get(cam) is None else len(request.previews[cam]) for cam in cams}
    if len(set(counts.values())) > 1:
        raise ValueError(f"request.previews: every camera needs the same checkpoints, got counts {counts}")
    for i, cam in enumerate(cams):
        cur = request.current[cam]
        if cur.shape != (3, S, S):
            raise ValueError(f"request.current[{cam!r}]: the reviewer takes uint8 [3, {S}, {S}] frames, "
                             f"got {list(cur.shape)}")
        frames[i, 0] = cur
        prev = request.previews.get(cam)
        n = 0 if prev is None else len(prev)
        if n > request.horizon // CHECKPOINTS[0]:
            raise ValueError(f"request.previews[{cam!r}]: at most h/4 = {request.horizon // 4} previews, got {n}")
        if n:
            if tuple(prev.shape[1:]) != (3, S, S):
                raise ValueError(f"request.previews[{cam!r}]: expected uint8 [n, 3, {S}, {S}], got {list(prev.shape)}")
            frames[i, 1:1 + n] = prev
        mask[:n] = True
    words = hash_instruction(request.instruction, config.vocab, config.max_words)
    return TensorDict({"review": {"frames": torch.from_numpy(frames)[None],
                                  "preview_mask": torch.from_numpy(mask)[None],
                                  "horizon": torch.tensor([request.horizon]),
                                  "instruction": torch.tensor([words])}}, batch_size=[1])


@dataclass
class Calibration:
    """How logits become answers: ``p = softmax(logits / temperature)``; A when ``p_ok ≥
    approve_threshold``, else R when ``1 − p_ok ≥ reject_threshold``, else U."""

    temperature: float = 1.0
    approve_threshold: float = 0.5
    reject_threshold: float = 0.5
    fitted_on: dict = field(default_factory=dict)  # what they were chosen on (proposals, FA/FR there)

    def __post_init__(self):
        if not self.temperature > 0:
            raise ValueError(f"temperature: expected > 0, got {self.temperature!r}")
        for name in ("approve_threshold", "reject_threshold"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0 + 1e-9:
                raise ValueError(f"{name}: expected a probability in [0, 1], got {v!r}")


def answer_from_logits(logits: torch.Tensor, horizon: int, cal: Calibration) -> ReviewAnswer:
    """The :class:`ReviewAnswer` of one request's logits ``[5]``."""
    p = torch.softmax(logits.float() / cal.temperature, dim=-1)
    p_ok = float(p[OK_CLASS])
    n = horizon // CHECKPOINTS[0]
    if p_ok >= cal.approve_threshold:
        return ReviewAnswer("A", None, f"qualified through {horizon} with p={p_ok:.2f}")
    c = int(torch.argmax(p[:n])) if n else 0
    blocked = CHECKPOINTS[c]
    if 1.0 - p_ok >= cal.reject_threshold:
        return ReviewAnswer("R", blocked, f"fails by checkpoint {blocked} with p={1 - p_ok:.2f}")
    return ReviewAnswer("U", blocked, f"not confident: p(qualified)={p_ok:.2f}, most likely failing at {blocked}")


class LearnedReviewer(Reviewer):
    """The learned, image-only reviewer (see the module docstring).

    Args:
        checkpoint: a folder written by :func:`save_reviewer`, or the name of a shipped policy whose
            folder holds ``reviewer/`` (``pact_rl.pretrained``); or pass ``net`` + ``calibration``.
        net, calibration: an in-memory reviewer (training, tests).
        inputs: the input condition the reviewer was trained on (recorded in its config).
        num_threads: sets torch's (process-wide) intra-op threads once (None: leave torch's setting).
    """

    privileged = False

    def __init__(self, checkpoint: str | os.PathLike | None = None, *, net: ReviewerNet | None = None,
                 calibration: Calibration | None = None, inputs: str | None = None,
                 num_threads: int | None = None):
        self.record: dict = {}
        if checkpoint is not None:
            if net is not None:
                raise ValueError("LearnedReviewer: pass checkpoint or net, not both")
            net, calibration, meta = load_reviewer(_resolve(checkpoint))
            inputs = inputs or meta.get("inputs")
            self.record = meta.get("record", {})
            self.checkpoint = str(checkpoint)
        else:
            if net is None:
                raise ValueError("LearnedReviewer: needs checkpoint=PATH|NAME or net=ReviewerNet")
            self.checkpoint = None
        self.net = net.eval()
        self.calibration = calibration or Calibration()
        self.inputs = inputs or "previews"
        self.num_threads = num_threads
        self._lock = threading.Lock()
        if num_threads is not None:  # process-wide: set once here, not from the review threads
            torch.set_num_threads(int(num_threads))

    def check_inputs(self, cameras, image_size: int) -> None:
        """Refuse, before any episode, an evaluation whose frames this reviewer cannot read."""
        cams = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        want = tuple(self.net.config.cameras)
        if cams != want:
            raise ValueError(f"cameras: the learned reviewer {self.checkpoint or ''} reads cameras {list(want)} "
                             f"in this order, the evaluation reviews {list(cams)}")
        if int(image_size) != self.net.config.image_size:
            raise ValueError(f"image_size: the learned reviewer {self.checkpoint or ''} takes "
                             f"{self.net.config.image_size} px frames, the evaluation renders {image_size}")

    def config(self) -> dict:
        return {"checkpoint": self.checkpoint, "inputs": self.inputs, "cameras": list(self.net.config.cameras),
                "image_size": self.net.config.image_size,
                **{k: v for k, v in asdict(self.calibration).items() if k != "fitted_on"}}

    @torch.no_grad()
    def logits(self, request: ReviewRequest) -> torch.Tensor:
        td = request_tensordict(request, self.net.config)
        # The four reviews of a proposal arrive on four threads at once (collectors.review): one
        # forward at a time, each with torch's intra-op threads, instead of four OpenMP teams
        # oversubscribing the cores (the answers are the same either way).
        with self._lock:
            return self.net(td).get(("review", "logits"))[0]

    def review(self, request: ReviewRequest) -> ReviewAnswer:
        if request.horizon not in CHECKPOINTS:
            raise ValueError(f"horizon: expected one of {list(CHECKPOINTS)}, got {request.horizon!r}")
        return answer_from_logits(self.logits(request), request.horizon, self.calibration)

    def review_cancellable(self, request: ReviewRequest, token: CancelToken) -> ReviewAnswer:
        return self.review(request)  # a few milliseconds: nothing worth interrupting


# ------------------------------------------------------------------------------------ checkpoints
def _resolve(checkpoint) -> Path:
    p = Path(checkpoint)
    if p.is_dir() and (p / "reviewer.json").is_file():
        return p
    if p.is_dir() and (p / "reviewer" / "reviewer.json").is_file():
        return p / "reviewer"
    from pact_rl import pretrained

    try:
        folder = pretrained.path(str(checkpoint))
    except (FileNotFoundError, ValueError):
        raise FileNotFoundError(f"checkpoint: {checkpoint!r} is neither a reviewer folder (reviewer.json) "
                                f"nor a shipped policy with a reviewer (pact_rl.pretrained.list(): "
                                f"{pretrained.list()})") from None
    if not (folder / "reviewer" / "reviewer.json").is_file():
        raise FileNotFoundError(f"checkpoint: the shipped policy {checkpoint!r} ({folder}) has no reviewer/ folder")
    pretrained.check_files(folder / "reviewer")  # shipped folders hold only JSON and safetensors
    return folder / "reviewer"


def save_reviewer(path, net: ReviewerNet, calibration: Calibration, *, inputs: str, record: dict | None = None,
                  bf16: bool = False) -> Path:
    """Write ``reviewer.json`` + ``reviewer.safetensors`` into ``path`` (created). ``bf16`` stores
    the weight matrices in bf16 (loaded back into float32)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: (v.to(torch.bfloat16) if bf16 and v.ndim >= 2 and v.is_floating_point() else v).contiguous()
             for k, v in net.state_dict().items()}
    save_file(state, str(path / "reviewer.safetensors"))
    cfg = asdict(net.config)
    meta = {"format": REVIEWER_FORMAT, "config": {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()},
            "inputs": inputs, "calibration": asdict(calibration), "weights_dtype": "bfloat16" if bf16 else "float32",
            "record": record or {}}
    (path / "reviewer.json").write_text(json.dumps(meta, indent=2, default=str))
    return path


def load_reviewer(path) -> tuple[ReviewerNet, Calibration, dict]:
    """``(net, calibration, meta)`` from a folder written by :func:`save_reviewer`."""
    from safetensors.torch import load_file

    path = Path(path)
    meta_path = path / "reviewer.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"checkpoint: {path} has no reviewer.json")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != REVIEWER_FORMAT:
        raise ValueError(f"{meta_path}: format {meta.get('format')!r}, expected {REVIEWER_FORMAT!r}")
    net = ReviewerNet(ReviewerNetConfig(**meta["config"]))
    state = {k: v.float() if v.is_floating_point() else v for k, v in load_file(str(path / "reviewer.safetensors")).items()}
    net.load_state_dict(state)
    return net.eval(), Calibration(**meta["calibration"]), meta

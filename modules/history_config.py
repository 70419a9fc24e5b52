"""Configuration of the hierarchical history encoder: the token allocation and ``HistoryEncoderConfig``.

Allocation ``"a:b:c"`` (paper Table "History allocation"): the ``a`` oldest history frames are
compressed by ``Q_4`` to 4 tokens each, the next ``b`` by ``Q_8`` to 16, the ``c`` newest by ``Q_16``
to 64; ``N = a + b + c`` frames, ``history_tokens = 4a + 16b + 64c`` per view (``"8:6:2"`` -> 256).
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass

import torch

from pact_rl.modules.history_features import FEATURE_BACKENDS, DinoArch
from pact_rl.modules.history_qwen import QwenArch

__all__ = [
    "HistoryEncoderConfig",
    "history_tokens",
    "parse_allocation",
    "allocation_schedule",
    "RESOLUTIONS",
    "TOKENS_PER_IMAGE",
    "BRANCH_GRID",
]

RESOLUTIONS = (4, 8, 16)  # r of Q_r, for the a / b / c frames of an allocation
BRANCH_GRID = 16  # every backend's grid is resampled to 16 x 16 before the branches
MERGE = 2  # Qwen3-VL's spatial merge (2 x 2 -> 1 token); r x r features -> (r / 2)^2 tokens
TOKENS_PER_IMAGE = {r: (r // MERGE) ** 2 for r in RESOLUTIONS}  # {4: 4, 8: 16, 16: 64}
VISION_ATTENTION = ("packed", "per_image")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
PAPER_CAMERAS = ("top", "left_wrist", "right_wrist")  # pact_rl.envs.base.CAMERAS (overhead + two wrists)

_ALLOCATION_RE = re.compile(r"([0-9]+):([0-9]+):([0-9]+)")


# ----------------------------------------------------------------------------------------------
# allocation


def parse_allocation(allocation: str) -> tuple[int, int, int]:
    """``"a:b:c"`` -> ``(a, b, c)``: frames at 4 / 16 / 64 tokens, oldest to newest; ``a + b + c >= 1``."""
    if not isinstance(allocation, str):
        raise TypeError(f"allocation: expected a string 'a:b:c', got {allocation!r} ({type(allocation).__name__})")
    m = _ALLOCATION_RE.fullmatch(allocation)
    if m is None:
        raise ValueError(f"allocation: expected 'a:b:c' with three non-negative integers (frames at 4/16/64 "
                         f"tokens, oldest to newest), e.g. '8:6:2'; got {allocation!r}")
    counts = tuple(int(g) for g in m.groups())
    if sum(counts) < 1:
        raise ValueError(f"allocation: expected at least one history frame (a + b + c >= 1), got {allocation!r}")
    return counts


def history_tokens(allocation: str) -> int:
    """Image tokens per view for an allocation: ``4a + 16b + 64c`` (``"8:6:2"`` -> 256)."""
    return sum(n * TOKENS_PER_IMAGE[r] for n, r in zip(parse_allocation(allocation), RESOLUTIONS))


def allocation_schedule(allocation: str) -> tuple[int, ...]:
    """Branch resolution ``r`` of every history frame, oldest to newest (``"1:0:2"`` -> ``(4, 16, 16)``)."""
    return tuple(r for n, r in zip(parse_allocation(allocation), RESOLUTIONS) for _ in range(n))


# ----------------------------------------------------------------------------------------------
# config


@dataclass(frozen=True)
class HistoryEncoderConfig:
    """Settings of :class:`HistoryEncoder`; validated on construction.

    Presets: ``HistoryEncoderConfig.tiny()`` (random tiny Qwen3-VL + byte tokenizer, codec features,
    trains on a 2-core CPU) and ``HistoryEncoderConfig.paper(qwen_path=..., dinov3_path=...)``
    (Qwen3-VL-4B and DINOv3 ViT-B/16 from local directories, 256 px, three cameras). Both take field
    overrides, e.g. ``HistoryEncoderConfig.tiny(allocation="0:0:16")``.

    Args:
        cameras: camera names in their fixed serialization order.
        allocation: ``"a:b:c"``, frames encoded at 4 / 16 / 64 tokens, oldest to newest; ``N = a+b+c``.
        features: the frozen patch-feature backend, ``"codec"`` or ``"dinov3"``.
        image_size: S, the side of the square input images in pixels.
        codec_path: a ``save_codec`` checkpoint (``features="codec"``); ``None`` builds a random
            ``CodecConfig.tiny(image_size=S)`` codec, for tests only.
        dinov3_path: a local HF DINOv3 directory (``features="dinov3"``); ``None`` builds a random
            DINOv3 of size ``dinov3_arch``, for tests only.
        dinov3_arch: the size of that random DINOv3.
        qwen_path: a local Qwen3-VL directory (model + tokenizer); ``None`` builds a random Qwen3-VL of
            size ``qwen_arch`` with the built-in byte tokenizer.
        qwen_arch: the size of that random Qwen3-VL.
        max_instruction_tokens: the instruction is truncated / padded to this many tokens.
        dtype: parameter dtype of the whole encoder, ``"float32"`` or ``"bfloat16"`` (the context
            output is float32 either way).
        attn_implementation: HF attention backend (``"sdpa"``, ``"eager"``, ``"flash_attention_2"``).
        vision_attention: how the Qwen3-VL visual transformer attends within its packed images:
            ``"packed"`` (one batched SDPA call per image length, ``history_attention.py``; the
            default: 512 per-image calls per layer were the CPU encoder's main cost) or
            ``"per_image"`` (HF's own path for ``attn_implementation``: one call per image with
            sdpa/eager, varlen kernels with flash attention).
        state_dim: width of the optional proprioceptive input ``("observation", "state")`` (the
            current joint state, 14 for the ViperX pair); ``0`` = none (the paper). When set, the
            state, normalized with the train split's statistics (``HistoryEncoder.state_normalizer``),
            is embedded by a linear layer as one extra context token after the LM's hidden states.
    """

    cameras: tuple[str, ...] = ("top",)
    allocation: str = "8:6:2"
    features: str = "codec"
    image_size: int = 96
    codec_path: str | None = None
    dinov3_path: str | None = None
    dinov3_arch: DinoArch = DinoArch()
    qwen_path: str | None = None
    qwen_arch: QwenArch = QwenArch()
    max_instruction_tokens: int = 128
    dtype: str = "float32"
    attn_implementation: str = "sdpa"
    vision_attention: str = "packed"
    state_dim: int = 0

    def __post_init__(self) -> None:
        cams = self.cameras
        if isinstance(cams, str):
            raise TypeError(f"HistoryEncoderConfig.cameras: expected a sequence of names, got the string {cams!r}")
        cams = tuple(cams)
        if not cams or not all(isinstance(c, str) and c for c in cams) or len(set(cams)) != len(cams):
            raise ValueError(f"HistoryEncoderConfig.cameras: expected distinct non-empty names, got {cams!r}")
        object.__setattr__(self, "cameras", cams)
        parse_allocation(self.allocation)
        if self.features not in FEATURE_BACKENDS:
            raise ValueError(f"HistoryEncoderConfig.features: expected one of {list(FEATURE_BACKENDS)}, "
                             f"got {self.features!r}")
        if isinstance(self.state_dim, bool) or not isinstance(self.state_dim, int) or self.state_dim < 0:
            raise ValueError(f"HistoryEncoderConfig.state_dim: expected an int >= 0 (0 = no state input), "
                             f"got {self.state_dim!r}")
        for name in ("image_size", "max_instruction_tokens"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"HistoryEncoderConfig.{name}: expected a positive int, got {value!r}")
        for name in ("codec_path", "dinov3_path", "qwen_path"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, (str, os.PathLike)):
                raise TypeError(f"HistoryEncoderConfig.{name}: expected a path or None, got {value!r}")
            if value is not None:
                object.__setattr__(self, name, os.fspath(value))
        if not isinstance(self.dinov3_arch, DinoArch):
            raise TypeError(f"HistoryEncoderConfig.dinov3_arch: expected a DinoArch, got {type(self.dinov3_arch).__name__}")
        if not isinstance(self.qwen_arch, QwenArch):
            raise TypeError(f"HistoryEncoderConfig.qwen_arch: expected a QwenArch, got {type(self.qwen_arch).__name__}")
        if self.dtype not in DTYPES:
            raise ValueError(f"HistoryEncoderConfig.dtype: expected one of {list(DTYPES)}, got {self.dtype!r}")
        if not isinstance(self.attn_implementation, str) or not self.attn_implementation:
            raise ValueError(f"HistoryEncoderConfig.attn_implementation: expected a name, got {self.attn_implementation!r}")
        if self.vision_attention not in VISION_ATTENTION:
            raise ValueError(f"HistoryEncoderConfig.vision_attention: expected one of {list(VISION_ATTENTION)}, "
                             f"got {self.vision_attention!r}")
        if self.features == "dinov3" and self.dinov3_path is None and self.image_size % self.dinov3_arch.patch_size:
            raise ValueError(f"HistoryEncoderConfig.image_size: expected a multiple of dinov3_arch.patch_size="
                             f"{self.dinov3_arch.patch_size}, got {self.image_size}")
        if self.features == "codec" and self.codec_path is None and self.image_size % 8:
            raise ValueError(f"HistoryEncoderConfig.image_size: the random tiny codec has 8 px patches; "
                             f"expected a multiple of 8, got {self.image_size}")

    @property
    def num_frames(self) -> int:
        """N, the number of history frames (``a + b + c``)."""
        return sum(parse_allocation(self.allocation))

    @property
    def tokens_per_view(self) -> int:
        return history_tokens(self.allocation)

    @property
    def lm_length(self) -> int:
        """The LM sequence: ``V * (history_tokens + 2 N) + max_instruction_tokens``."""
        return len(self.cameras) * (self.tokens_per_view + 2 * self.num_frames) + self.max_instruction_tokens

    @property
    def state_tokens(self) -> int:
        """Context tokens of the proprioceptive state: 1 when ``state_dim > 0``, else 0."""
        return int(self.state_dim > 0)

    @property
    def context_length(self) -> int:
        """L_c = V * (history_tokens + 2 N) + max_instruction_tokens (+ 1 state token)."""
        return self.lm_length + self.state_tokens

    @classmethod
    def tiny(cls, **overrides) -> "HistoryEncoderConfig":
        # One view by default: a measured CPU budget puts 3 views at ~5-10x the flow-transformer cost of one on
        # this CPU; the env's other cameras are one override away (cameras=(...)).
        # 128 instruction tokens: the byte tokenizer spends one token per byte, and the longest env
        # instructions are ~120 bytes.
        return cls(**{**dict(cameras=("top",), allocation="8:6:2", features="codec", image_size=96,
                             qwen_arch=QwenArch(), max_instruction_tokens=128), **overrides})

    @classmethod
    def paper(cls, qwen_path: str, dinov3_path: str, **overrides) -> "HistoryEncoderConfig":
        # Paper Sec. III-B / IV: DINOv3 ViT-B/16 (16x16x768 at 256 px), Qwen3-VL-4B, N=16, 8:6:2
        # (256 tokens per view), three views.
        return cls(**{**dict(cameras=PAPER_CAMERAS, allocation="8:6:2", features="dinov3", image_size=256,
                             dinov3_path=dinov3_path, qwen_path=qwen_path, max_instruction_tokens=64),
                      **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "HistoryEncoderConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"HistoryEncoderConfig: unknown fields {unknown}; expected a subset of {sorted(known)}")
        data = dict(data)
        if isinstance(data.get("dinov3_arch"), dict):
            data["dinov3_arch"] = DinoArch(**data["dinov3_arch"])
        if isinstance(data.get("qwen_arch"), dict):
            data["qwen_arch"] = QwenArch(**data["qwen_arch"])
        return cls(**data)

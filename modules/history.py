"""Hierarchical history encoder of PACT-WAM (paper Sec. III-B): history images + instruction -> context h_t.

Pipeline, per history image ``I`` of camera ``v`` at history index ``i`` (oldest ``i = 0`` ... newest
``i = N - 1``, the current observation)::

    I [3, S, S] uint8 --frozen backend--> D [C, g, g]            (DINOv3 patch grid, or the codec's)
      --bilinear resample--> [C, 16, 16]                         (identity when g == 16, e.g. DINOv3 at 256 px)
      --Q_r--> [W, r, r]                                         r from the allocation; W = Qwen vision width
      --Qwen3-VL visual transformer (pixel patch embed removed): interpolated learned position
        embeddings, 2-D rotary, blocks, merger (2x2 -> 1)--> (r/2)^2 tokens of the LM width
                                                                 (4 / 16 / 64 tokens for r = 4 / 8 / 16)
    DeepStack mergers of intermediate vision blocks are added to the image positions of the first
    LM layers (HF's ``visual_pos_masks`` / ``deepstack_visual_embeds``).

The CNN branches (three independent parameter sets): ``Q_4`` = two 3x3 stride-2 convolutions (GELU
between), ``Q_8`` = one 3x3 stride-2 convolution, ``Q_16`` = a pointwise (1x1) convolution. Each
compressed image is one Qwen "image" with ``grid_thw = (1, r, r)``: the features replace Qwen's
Conv3d patch embedding, so there is no temporal patching and no frame duplication.

Allocation ``"a:b:c"``: the ``a`` oldest frames use ``Q_4``, the next ``b`` use ``Q_8``, the ``c``
newest use ``Q_16``; ``N = a + b + c`` and ``history_tokens = 4a + 16b + 64c`` per view (paper
default ``"8:6:2"``: 256 tokens for 16 frames, vs 1,024 for ``"0:0:16"``).

LM sequence (fixed length ``L_c`` so that batches stack)::

    for i in 0..N-1 (time order), for v in config.cameras (fixed order):
        <|vision_start|> <|image_pad|> x (r_i / 2)^2 <|vision_end|>
    instruction tokens, truncated / right-padded to max_instruction_tokens

``L_c = V * (history_tokens + 2 N) + max_instruction_tokens``. The images come first so that padding
sits at the end (never a fully masked causal row) and the instruction tokens, under the LM's causal
attention, read the whole history. M-RoPE position ids are HF's ``get_rope_index`` for this layout
(computed once: with right padding every sample's real tokens get the same positions).
``("context", "hidden")`` is the LM's last hidden state (after its final norm), zero at padding.

Optional proprioceptive state (``config.state_dim > 0``; off in the paper preset): the current
``("observation", "state")`` in physical units is normalized with ``state_normalizer`` (fitted on
the train split, saved with the encoder) and a linear layer embeds it as one more context token,
appended after the LM's hidden states (``L_c`` grows by 1). ACT and pi0, the policies users compare
against, read the state the same way: as tokens beside the images.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pact_rl.modules.history_config import (
    BRANCH_GRID,
    DTYPES,
    MERGE,
    RESOLUTIONS,
    TOKENS_PER_IMAGE,
    HistoryEncoderConfig,
    allocation_schedule,
    history_tokens,
    parse_allocation,
)
from pact_rl.modules.history_attention import register_packed_attention
from pact_rl.modules.history_features import CodecPatchFeatures, DINOv3Features, PatchFeatureBackend
from pact_rl.modules.history_qwen import (
    byte_tokenizer,
    check_tokenizer,
    load_qwen3vl,
    load_tokenizer,
    tiny_qwen3vl_config,
)

__all__ = [
    "HistoryEncoderConfig",
    "HistoryEncoder",
    "CompressionBranches",
    "history_tokens",
    "parse_allocation",
    "allocation_schedule",
    "save_history_encoder",
    "load_history_encoder",
    "grid_to_tokens",
    "RESOLUTIONS",
    "BRANCH_GRID",
    "HISTORY_IMAGE",
    "HISTORY_FEATURES",
    "CONTEXT_HIDDEN",
    "CONTEXT_MASK",
]


HISTORY_IMAGE = ("history", "image")
HISTORY_FEATURES = ("history", "features")
INSTRUCTION_KEY = "language_instruction"
CONTEXT_HIDDEN = ("context", "hidden")
CONTEXT_MASK = ("context", "mask")
STATE_KEY = ("observation", "state")

_FORMAT = "pact_rl.history_encoder/1"


# ----------------------------------------------------------------------------------------------
# compression branches


class CompressionBranches(nn.Module):
    """The three independently parameterised CNN branches Q_r: ``[n, C, 16, 16] -> [n, W, r, r]``.

    ``Q_4``: Conv 3x3 stride 2 -> GELU -> Conv 3x3 stride 2; ``Q_8``: Conv 3x3 stride 2;
    ``Q_16``: Conv 1x1. ``W`` is the Qwen vision width (the visual transformer's input width).
    """

    def __init__(self, in_dim: int, width: int):
        super().__init__()
        self.branches = nn.ModuleDict({
            "q4": nn.Sequential(nn.Conv2d(in_dim, width, 3, stride=2, padding=1), nn.GELU(),
                                nn.Conv2d(width, width, 3, stride=2, padding=1)),
            "q8": nn.Conv2d(in_dim, width, 3, stride=2, padding=1),
            "q16": nn.Conv2d(in_dim, width, 1),
        })

    def forward(self, x: torch.Tensor, r: int) -> torch.Tensor:
        if r not in RESOLUTIONS:
            raise ValueError(f"r: expected one of {RESOLUTIONS}, got {r!r}")
        if x.ndim != 4 or tuple(x.shape[2:]) != (BRANCH_GRID, BRANCH_GRID):
            raise ValueError(f"x: expected [n, C, {BRANCH_GRID}, {BRANCH_GRID}], got {list(x.shape)}")
        # float32 on purpose: on CPU (an Intel CPU with AMX) the bf16 convolution backward took 2 s per
        # branch for a batch of 32 windows where float32 takes ~0.2 s (recipes/benchmark_train.py
        # --profile; without AMX/AVX512_BF16 bf16 is slower still); autocast would
        # cast the convs to bf16, so it is switched off here and the weights' dtype is used.
        with torch.autocast(device_type=x.device.type, enabled=False):
            return self.branches[f"q{r}"](x.to(self.branches["q16"].weight.dtype))


def grid_to_tokens(x: torch.Tensor) -> torch.Tensor:
    """``[n, W, r, r] -> [n, r*r, W]`` in Qwen's spatial-merge-block order.

    Qwen3-VL's vision tokens are ordered block by block (block row, block col, row in block, col in
    block) for its 2x2 merger, which concatenates 4 consecutive tokens; HF's position helpers
    (``get_vision_position_ids``, the position-embedding interpolation) assume the same order.
    """
    n, W, h, w = x.shape
    x = x.reshape(n, W, h // MERGE, MERGE, w // MERGE, MERGE)  # [n, W, bh, ih, bw, iw]
    return x.permute(0, 2, 4, 3, 5, 1).reshape(n, h * w, W)  # [n, (bh bw ih iw), W]


# ----------------------------------------------------------------------------------------------
# the encoder


def _check_qwen(qwen) -> None:
    from transformers import Qwen3VLModel

    if not isinstance(qwen, Qwen3VLModel):
        raise TypeError(f"qwen: expected a transformers Qwen3VLModel, got {type(qwen).__name__}")
    merge = qwen.config.vision_config.spatial_merge_size
    if merge != MERGE:
        raise ValueError(f"qwen: the history token counts assume spatial_merge_size={MERGE}, the config has {merge}")


class HistoryEncoder(TensorDictModuleBase):
    """Hierarchical history encoder (see the module docstring): history images + instruction -> h_t.

    Key contract (``*B`` = the TensorDict's batch dims: ``[B]``, ``[B, T]`` or none):
        reads  ``("history", "image", cam)``     uint8 ``[*B, N, 3, S, S]`` (or float in [0, 1]),
               oldest -> newest (index -1 = the current frame), for each cam in ``config.cameras``;
               **or** ``("history", "features", cam)`` float ``[*B, N, C, g, g]``, the frozen
               backend's precomputed features (``(C, g, g) = encoder.features.feature_shape``);
               features are used for a camera when present, else its images.
        reads  ``"language_instruction"``        str / list of str / NonTensorData / NonTensorStack
        writes ``("context", "hidden")``         float32 ``[*B, L_c, D]``, LM last hidden states
                                                 (zero at padding); D = the LM width
        writes ``("context", "mask")``           bool ``[*B, L_c]``, True = a real token
    ``N = config.num_frames``, ``S = config.image_size``, ``L_c = config.context_length``. Cameras
    under ``("history", "image")`` / ``("history", "features")`` that the config does not list are
    an error (a silently dropped view would change the context).

    Args:
        config: the settings; parts not passed are built from it.
        features: a prebuilt frozen backend (e.g. around the codec just trained); else from config.
        qwen: a prebuilt ``Qwen3VLModel``; else from config. Its pixel patch embedding is removed.
        tokenizer: the tokenizer matching ``qwen``; else from config.
        state_normalizer: the ``pact_rl.data.normalizers.Normalizer`` of the state (``state_dim > 0``);
            ``None`` until the recipe fits one (then the state enters unnormalized).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from pact_rl.modules.history import HistoryEncoder, HistoryEncoderConfig
        >>> enc = HistoryEncoder(HistoryEncoderConfig.tiny(allocation="2:1:1", max_instruction_tokens=8))
        >>> td = TensorDict({"history": {"image": {"top": torch.zeros(2, 4, 3, 96, 96, dtype=torch.uint8)}},
        ...                  "language_instruction": "pick up the cube"}, batch_size=[2])
        >>> enc(td)["context", "hidden"].shape  # 1 * (2*4 + 16 + 64 + 2*4) + 8
        torch.Size([2, 104, 128])
    """

    def __init__(self, config: HistoryEncoderConfig | None = None, *, features: PatchFeatureBackend | None = None,
                 qwen=None, tokenizer=None, state_normalizer=None):
        super().__init__()
        if config is None:
            config = HistoryEncoderConfig.tiny()
        if not isinstance(config, HistoryEncoderConfig):
            raise TypeError(f"config: expected a HistoryEncoderConfig, got {type(config).__name__}")
        self.config = config
        dtype = DTYPES[config.dtype]

        self.features = _build_features(config) if features is None else features
        if not isinstance(self.features, PatchFeatureBackend) or self.features.name != config.features:
            raise TypeError(f"features: expected a frozen {config.features!r} backend (config.features), got "
                            f"{type(self.features).__name__}")
        if self.features.image_size != config.image_size:
            raise ValueError(f"features: the backend takes {self.features.image_size} px images, "
                             f"config.image_size is {config.image_size}")
        if qwen is None:
            qwen = (load_qwen3vl(config.qwen_path, dtype, config.attn_implementation) if config.qwen_path
                    else _random_qwen(config))
        _check_qwen(qwen)
        # The pixel patch embedding (Conv3d over 16x16 pixel patches) is replaced by the backend + Q_r:
        # the visual transformer now receives Q_r's output tokens as its "pixel_values" [tokens, W].
        qwen.visual.patch_embed = nn.Identity()
        if config.vision_attention == "packed":  # see history_attention.py; the LM keeps its own
            qwen.visual.config._attn_implementation = register_packed_attention()
        self.qwen = qwen
        if tokenizer is None:
            tokenizer = load_tokenizer(config.qwen_path) if config.qwen_path else byte_tokenizer()
        self.pad_token_id = check_tokenizer(tokenizer, qwen.config)
        self.tokenizer = tokenizer

        vision_width = qwen.config.vision_config.hidden_size
        self.branches = CompressionBranches(self.features.feature_dim, vision_width)
        self.schedule = allocation_schedule(config.allocation)
        self._groups = _groups(self.schedule)
        self._build_template()
        self.state_normalizer = state_normalizer
        if config.state_dim:
            self.state_embed = nn.Linear(config.state_dim, self.context_dim)

        self.in_keys = [(*HISTORY_IMAGE, c) for c in config.cameras] + [INSTRUCTION_KEY] + (
            [STATE_KEY] if config.state_dim else [])
        self.feature_keys = [(*HISTORY_FEATURES, c) for c in config.cameras]
        self.out_keys = [CONTEXT_HIDDEN, CONTEXT_MASK]
        self.to(dtype)

    # -- static layout
    def _build_template(self) -> None:
        """Token ids / modality types / grid_thw / M-RoPE positions of the fixed sequence layout."""
        cfg, qc = self.config, self.qwen.config
        ids, grid = [], []
        for r in self.schedule:  # time order
            for _ in cfg.cameras:  # fixed camera order
                ids += [qc.vision_start_token_id] + [qc.image_token_id] * TOKENS_PER_IMAGE[r] + [qc.vision_end_token_id]
                grid.append([1, r, r])
        image_ids = torch.tensor(ids, dtype=torch.long)
        template = torch.cat([image_ids, torch.full((cfg.max_instruction_tokens,), self.pad_token_id)])[None]
        mm_types = (template == qc.image_token_id).int()
        grid_thw = torch.tensor(grid, dtype=torch.long)
        with torch.no_grad():
            positions, _ = self.qwen.get_rope_index(template, mm_types, image_grid_thw=grid_thw)  # [3, 1, L_c]
        assert template.shape[1] == cfg.lm_length
        self.register_buffer("image_ids", image_ids, persistent=False)  # [L_img]
        self.register_buffer("grid_thw", grid_thw, persistent=False)  # [N*V, 3] per sample
        self.register_buffer("position_ids", positions, persistent=False)  # [3, 1, L_c]

    @property
    def context_length(self) -> int:
        """L_c, the context length (fixed by the config)."""
        return self.config.context_length

    @property
    def context_dim(self) -> int:
        """D, the width of ``("context", "hidden")`` (the LM hidden size)."""
        return self.qwen.config.text_config.hidden_size

    # -- inputs
    def _check_cameras(self, td: TensorDictBase) -> None:
        for sub in (HISTORY_IMAGE, HISTORY_FEATURES):
            if sub not in td.keys(include_nested=True):
                continue
            node = td.get(sub)
            if not isinstance(node, TensorDictBase):
                raise TypeError(f"{sub}: expected a sub-TensorDict keyed by camera {list(self.config.cameras)}, "
                                f"got {type(node).__name__}")
            unknown = sorted(set(node.keys()) - set(self.config.cameras))
            if unknown:
                raise ValueError(f"{sub}: unknown cameras {unknown}; the encoder is configured for "
                                 f"cameras={list(self.config.cameras)}")

    def _camera_features(self, td: TensorDictBase, cam: str, lead: torch.Size, keys) -> torch.Tensor:
        """Features of one camera's history, resampled to the branch grid: ``[n, N, C, 16, 16]``."""
        N, S = self.config.num_frames, self.config.image_size
        n = math.prod(lead)
        fkey, ikey = (*HISTORY_FEATURES, cam), (*HISTORY_IMAGE, cam)
        if fkey in keys:
            x = td.get(fkey)
            shape = self.features.feature_shape
            if (not isinstance(x, torch.Tensor) or not x.is_floating_point()
                    or tuple(x.shape) != (*lead, N, *shape)):
                got = f"{x.dtype} {list(x.shape)}" if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(f"{fkey}: expected float features {[*lead, N, *shape]} ([*B, N, C, g, g], "
                                 f"N={N} history frames for allocation {self.config.allocation!r}), got {got}")
            x = x.reshape(n * N, *shape)
        elif ikey in keys:
            x = td.get(ikey)
            if not isinstance(x, torch.Tensor) or tuple(x.shape) != (*lead, N, 3, S, S):
                got = list(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(f"{ikey}: expected images {[*lead, N, 3, S, S]} ([*B, N, 3, S, S], N={N} history "
                                 f"frames for allocation {self.config.allocation!r}, S=image_size={S}), got {got}")
            x = self.features(x.reshape(n * N, 3, S, S))  # frozen: no gradients
        else:
            raise KeyError(f"HistoryEncoder: camera {cam!r} has neither {ikey} nor {fkey} in the input "
                           f"(cameras={list(self.config.cameras)})")
        g = x.shape[-1]
        if g != BRANCH_GRID:  # e.g. the tiny codec's 12x12 grid; antialias only matters when shrinking
            x = F.interpolate(x.float(), size=(BRANCH_GRID, BRANCH_GRID), mode="bilinear", align_corners=False,
                              antialias=g > BRANCH_GRID)
        return x.reshape(n, N, *x.shape[1:])

    def _instructions(self, td: TensorDictBase, n: int) -> list[str]:
        if INSTRUCTION_KEY not in td.keys():
            raise KeyError(f"HistoryEncoder: expected {INSTRUCTION_KEY!r} (str / NonTensorData / NonTensorStack) "
                           "at the root of the input")
        value = td.get(INSTRUCTION_KEY)
        if isinstance(value, str):
            texts = [value] * n
        else:
            texts = value.tolist() if hasattr(value, "tolist") else value
            if isinstance(texts, str):
                texts = [texts] * n
            if not isinstance(texts, (list, tuple)):
                raise TypeError(f"{INSTRUCTION_KEY!r}: expected str / list of str / NonTensorStack, "
                                f"got {type(value).__name__}")
            while texts and isinstance(texts[0], (list, tuple)):  # [B, T] batches give nested lists
                texts = [t for row in texts for t in row]
        if len(texts) != n or not all(isinstance(t, str) for t in texts):
            raise ValueError(f"{INSTRUCTION_KEY!r}: expected {n} strings (one per batch element), got "
                             f"{len(texts)} entries of types {sorted({type(t).__name__ for t in texts})}")
        return list(texts)

    def _tokenize(self, texts: list[str], device) -> tuple[torch.Tensor, torch.Tensor]:
        """Instruction ids and mask ``[n, max_instruction_tokens]``: truncated, right-padded; text never
        becomes a special token (``split_special_tokens``)."""
        M = self.config.max_instruction_tokens
        enc = self.tokenizer(texts, add_special_tokens=False, split_special_tokens=True)["input_ids"]
        ids = torch.full((len(texts), M), self.pad_token_id, dtype=torch.long)
        mask = torch.zeros(len(texts), M, dtype=torch.bool)
        for i, row in enumerate(enc):
            row = row[:M]
            ids[i, :len(row)] = torch.tensor(row, dtype=torch.long)
            mask[i, :len(row)] = True
        return ids.to(device), mask.to(device)

    # -- forward
    def _vision_tokens(self, feats: torch.Tensor) -> torch.Tensor:
        """``[n, N, V, C, 16, 16]`` -> Q_r per frame -> packed tokens ``[n * P, W]``, sample by sample in
        the sequence's image order (time, then camera)."""
        n, _, V = feats.shape[:3]
        dtype = self.branches.branches["q16"].weight.dtype
        parts = []
        for start, stop, r in self._groups:
            x = feats[:, start:stop].reshape(n * (stop - start) * V, *feats.shape[3:]).to(dtype)
            tokens = grid_to_tokens(self.branches(x, r))  # [n * frames * V, r*r, W]
            parts.append(tokens.reshape(n, -1, tokens.shape[-1]))
        return torch.cat(parts, dim=1).reshape(-1, parts[0].shape[-1])

    def encode(self, features: torch.Tensor, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Branch-grid features ``[n, N, V, C, 16, 16]`` + n instructions -> (hidden float32 ``[n, L_c, D]``,
        mask bool ``[n, L_c]``)."""
        n = features.shape[0]
        device = self.position_ids.device
        instr_ids, instr_mask = self._tokenize(instructions, device)
        input_ids = torch.cat([self.image_ids.expand(n, -1), instr_ids], dim=1)  # [n, L_c]
        mask = torch.cat([torch.ones(n, self.image_ids.numel(), dtype=torch.bool, device=device), instr_mask], 1)
        out = self.qwen(input_ids=input_ids, attention_mask=mask.long(),
                        position_ids=self.position_ids.expand(-1, n, -1),
                        pixel_values=self._vision_tokens(features), image_grid_thw=self.grid_thw.repeat(n, 1),
                        use_cache=False)
        hidden = out.last_hidden_state.float() * mask[..., None]
        return hidden, mask

    def _append_state(self, td: TensorDictBase, lead: torch.Size, hidden: torch.Tensor, mask: torch.Tensor):
        """Append the embedded, normalized current state as one context token."""
        d = self.config.state_dim
        state = td.get(STATE_KEY, None)
        if not isinstance(state, torch.Tensor) or not state.is_floating_point() or tuple(state.shape) != (*lead, d):
            got = f"{state.dtype} {list(state.shape)}" if isinstance(state, torch.Tensor) else type(state).__name__
            raise ValueError(f"{STATE_KEY}: expected the current state, float [*B, {d}] = {[*lead, d]} "
                             f"(HistoryEncoderConfig.state_dim={d}), got {got}")
        state = state.reshape(-1, d).float()
        if self.state_normalizer is not None:
            state = self.state_normalizer.normalize(state)
        token = self.state_embed(state.to(self.state_embed.weight.dtype)).float()[:, None]  # [n, 1, D]
        ones = torch.ones(mask.shape[0], 1, dtype=torch.bool, device=mask.device)
        return torch.cat([hidden, token], dim=1), torch.cat([mask, ones], dim=1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.batch_size
        n = math.prod(lead)
        self._check_cameras(tensordict)
        keys = set(tensordict.keys(include_nested=True))
        feats = torch.stack([self._camera_features(tensordict, c, lead, keys) for c in self.config.cameras],
                            dim=2)  # [n, N, V, C, 16, 16]
        hidden, mask = self.encode(feats, self._instructions(tensordict, n))
        if self.config.state_dim:
            hidden, mask = self._append_state(tensordict, lead, hidden, mask)
        tensordict.set(CONTEXT_HIDDEN, hidden.reshape(*lead, *hidden.shape[1:]))
        tensordict.set(CONTEXT_MASK, mask.reshape(*lead, mask.shape[-1]))
        return tensordict


def _groups(schedule: Sequence[int]) -> list[tuple[int, int, int]]:
    """Runs of equal r in the schedule: [(start, stop, r)], oldest first."""
    out, start = [], 0
    for i in range(1, len(schedule) + 1):
        if i == len(schedule) or schedule[i] != schedule[start]:
            out.append((start, i, schedule[start]))
            start = i
    return out


def _build_features(config: HistoryEncoderConfig) -> PatchFeatureBackend:
    dtype = DTYPES[config.dtype]
    if config.features == "dinov3":
        if config.dinov3_path:
            return DINOv3Features.from_pretrained(config.dinov3_path, config.image_size, dtype)
        return DINOv3Features.random(config.dinov3_arch, config.image_size)
    backend = (CodecPatchFeatures.from_checkpoint(config.codec_path) if config.codec_path
               else CodecPatchFeatures.random(config.image_size))
    if backend.image_size != config.image_size:
        raise ValueError(f"codec_path: the codec at {config.codec_path} takes {backend.image_size} px images, "
                         f"config.image_size is {config.image_size}")
    return backend


def _random_qwen(config: HistoryEncoderConfig, qwen_config=None):
    from transformers import Qwen3VLModel

    qwen_config = tiny_qwen3vl_config(config.qwen_arch) if qwen_config is None else qwen_config
    return Qwen3VLModel._from_config(qwen_config, attn_implementation=config.attn_implementation)


# ----------------------------------------------------------------------------------------------
# checkpoints


def save_history_encoder(path: str | os.PathLike, encoder: HistoryEncoder) -> Path:
    """Write a self-contained checkpoint directory and return it::

        <path>/history_encoder.json       format, HistoryEncoderConfig, backend architecture
        <path>/model.safetensors          every parameter (branches, Qwen3-VL, frozen backend)
        <path>/qwen/                      Qwen3-VL config + tokenizer (save_pretrained)
        <path>/dinov3/                    DINOv3 config (dinov3 backend only)

    ``load_history_encoder`` rebuilds the encoder from it alone (the original pretrained
    directories are not read again)."""
    from safetensors.torch import save_file

    if not isinstance(encoder, HistoryEncoder):
        raise TypeError(f"encoder: expected a HistoryEncoder, got {type(encoder).__name__}")
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    encoder.qwen.config.save_pretrained(root / "qwen")
    encoder.tokenizer.save_pretrained(root / "qwen")
    backend = {"name": encoder.features.name}
    if isinstance(encoder.features, DINOv3Features):
        encoder.features.model.config.save_pretrained(root / "dinov3")
    else:
        backend["codec"] = encoder.features.codec.config.to_dict()
    state = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    tmp = root / f".model.safetensors.tmp{os.getpid()}"
    save_file(state, str(tmp))
    os.replace(tmp, root / "model.safetensors")
    if encoder.state_normalizer is not None:
        encoder.state_normalizer.save(root / "state_normalizer.json")
    info = {"format": _FORMAT, "config": encoder.config.to_dict(), "backend": backend}
    (root / "history_encoder.json").write_text(json.dumps(info, indent=2) + "\n")
    return root


def load_history_encoder(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> HistoryEncoder:
    """Load a directory written by :func:`save_history_encoder` (strict: every tensor must match)."""
    from safetensors.torch import load_file
    from transformers import AutoConfig, DINOv3ViTModel
    from transformers.initialization import no_init_weights

    from pact_rl.modules.codec import CodecConfig, TiTokVAE

    root = Path(path)
    meta_file, weights = root / "history_encoder.json", root / "model.safetensors"
    for f in (meta_file, weights, root / "qwen"):
        if not f.exists():
            raise FileNotFoundError(f"load_history_encoder: expected {f} (written by save_history_encoder), not found")
    info = json.loads(meta_file.read_text())
    if info.get("format") != _FORMAT:
        raise ValueError(f"load_history_encoder: {meta_file} has format {info.get('format')!r}, expected {_FORMAT!r}")
    config = HistoryEncoderConfig.from_dict(info["config"])
    with no_init_weights():  # every weight is overwritten by the checkpoint below
        if info["backend"]["name"] == "dinov3":
            dino = DINOv3ViTModel._from_config(AutoConfig.from_pretrained(root / "dinov3", local_files_only=True))
            features = DINOv3Features(dino, config.image_size)
        else:
            features = CodecPatchFeatures(TiTokVAE(CodecConfig.from_dict(info["backend"]["codec"])))
        qwen = _random_qwen(config, AutoConfig.from_pretrained(root / "qwen", local_files_only=True))
    from pact_rl.data.normalizers import Normalizer

    norm_file = root / "state_normalizer.json"
    encoder = HistoryEncoder(config, features=features, qwen=qwen, tokenizer=load_tokenizer(str(root / "qwen")),
                             state_normalizer=Normalizer.load(norm_file) if norm_file.exists() else None)
    state = load_file(str(weights), device=str(map_location))
    missing, unexpected = encoder.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"load_history_encoder: {weights} does not match its config; missing keys {missing}, "
                         f"unexpected keys {unexpected}")
    return encoder.to(map_location)

"""The Qwen3-VL context pathway of the history encoder: model configs, loading and the tokenizer.

* ``paper``: ``transformers.Qwen3VLModel.from_pretrained(path)`` and
  ``AutoTokenizer.from_pretrained(path)`` from a local Qwen3-VL-4B directory (either a
  ``Qwen3VLModel`` or a ``Qwen3VLForConditionalGeneration`` checkpoint: the base model is read).
* ``tiny``: ``Qwen3VLModel(tiny_qwen3vl_config(arch))`` with random weights and
  ``byte_tokenizer()``, a byte-level tokenizer built in memory with the ``tokenizers`` library: one
  token per UTF-8 byte plus the Qwen special tokens the config's ids point at. It is a regular
  ``PreTrainedTokenizerFast``, so it saves with ``save_pretrained`` and reloads with
  ``AutoTokenizer.from_pretrained`` like the Qwen tokenizer.

The ids of ``<|vision_start|>``, ``<|vision_end|>``, ``<|image_pad|>`` and ``<|video_pad|>`` in the
tokenizer must equal ``vision_start_token_id``, ``vision_end_token_id``, ``image_token_id`` and
``video_token_id`` of the model config; ``check_tokenizer`` says which one differs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = [
    "QwenArch",
    "BYTE_SPECIAL_TOKENS",
    "tiny_qwen3vl_config",
    "byte_tokenizer",
    "load_qwen3vl",
    "load_tokenizer",
    "check_tokenizer",
]

PAD_TOKEN = "<|endoftext|>"  # Qwen's padding token
SPECIAL_TOKENS = {  # token -> the Qwen3VLConfig attribute holding its id
    "<|vision_start|>": "vision_start_token_id",
    "<|vision_end|>": "vision_end_token_id",
    "<|image_pad|>": "image_token_id",
    "<|video_pad|>": "video_token_id",
}
# byte_tokenizer's ids: the specials first (0..4), then the 256 byte tokens (5..260)
BYTE_SPECIAL_TOKENS = (PAD_TOKEN, *SPECIAL_TOKENS)


@dataclass(frozen=True)
class QwenArch:
    """Size of a randomly initialised Qwen3-VL (the ``tiny`` preset; ``paper`` loads Qwen3-VL-4B).

    Qwen3-VL-4B for reference: vision depth 24, width 1024, 16 heads, MLP 4096, 48x48 position table,
    DeepStack after vision blocks (5, 11, 17); text 36 layers, width 2560, 32 heads (8 KV), head size
    128, MLP 9728, M-RoPE sections (24, 20, 20).

    Args:
        vision_depth, vision_width, vision_heads, vision_mlp: the visual transformer (width = the CNN
            branches' output width).
        vision_position_grid: side of the learned position-embedding table, interpolated to each
            image's grid (``num_position_embeddings = side**2``).
        deepstack_layers: vision blocks whose outputs go through a DeepStack merger into LM layers
            0, 1, ... (one per entry).
        text_layers, text_width, text_heads, text_kv_heads, text_head_dim, text_mlp: the LM.
        mrope_section: M-RoPE frequency split (t, h, w); sums to ``text_head_dim // 2``.
        rope_theta: the LM's RoPE base.
    """

    vision_depth: int = 2
    vision_width: int = 128
    vision_heads: int = 4
    vision_mlp: int = 256
    vision_position_grid: int = 16
    deepstack_layers: tuple[int, ...] = (0,)
    text_layers: int = 2
    text_width: int = 128
    text_heads: int = 4
    text_kv_heads: int = 2
    text_head_dim: int = 32
    text_mlp: int = 256
    mrope_section: tuple[int, int, int] = (8, 4, 4)
    rope_theta: float = 1_000_000.0

    def __post_init__(self) -> None:
        ints = ("vision_depth", "vision_width", "vision_heads", "vision_mlp", "vision_position_grid",
                "text_layers", "text_width", "text_heads", "text_kv_heads", "text_head_dim", "text_mlp")
        for name in ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"QwenArch.{name}: expected a positive int, got {value!r}")
        object.__setattr__(self, "deepstack_layers", tuple(self.deepstack_layers))
        object.__setattr__(self, "mrope_section", tuple(self.mrope_section))
        ds = self.deepstack_layers
        if (not all(isinstance(i, int) and not isinstance(i, bool) for i in ds)
                or any(not 0 <= i < self.vision_depth for i in ds) or list(ds) != sorted(set(ds))):
            raise ValueError(f"QwenArch.deepstack_layers: expected increasing distinct vision block indices "
                             f"in [0, {self.vision_depth}), got {ds!r}")
        if len(ds) > self.text_layers:
            raise ValueError(f"QwenArch.deepstack_layers: DeepStack feeds LM layers 0..{len(ds) - 1}, but "
                             f"text_layers={self.text_layers}")
        # the vision rotary is axial: each head splits into 2 halves (h, w) of paired frequencies
        if self.vision_width % self.vision_heads or (self.vision_width // self.vision_heads) % 4:
            raise ValueError(f"QwenArch.vision_width: expected a multiple of vision_heads={self.vision_heads} "
                             f"with a head size divisible by 4, got {self.vision_width}")
        if self.text_heads % self.text_kv_heads:
            raise ValueError(f"QwenArch.text_heads: expected a multiple of text_kv_heads={self.text_kv_heads}, "
                             f"got {self.text_heads}")
        ms = self.mrope_section
        if len(ms) != 3 or not all(isinstance(m, int) and m >= 1 for m in ms) or sum(ms) != self.text_head_dim // 2:
            raise ValueError(f"QwenArch.mrope_section: expected 3 positive ints summing to text_head_dim // 2 = "
                             f"{self.text_head_dim // 2}, got {ms!r}")
        if not isinstance(self.rope_theta, (int, float)) or isinstance(self.rope_theta, bool) or self.rope_theta <= 0:
            raise ValueError(f"QwenArch.rope_theta: expected a number > 0, got {self.rope_theta!r}")


def tiny_qwen3vl_config(arch: QwenArch, vocab_size: int | None = None):
    """A ``transformers.Qwen3VLConfig`` of size ``arch`` whose special-token ids are ``byte_tokenizer``'s.

    ``vocab_size`` defaults to the byte tokenizer's (261). The vision config's ``patch_size`` and
    ``temporal_patch_size`` only size the pixel patch embedding, which the history encoder removes.
    """
    from transformers import Qwen3VLConfig

    ids = {attr: BYTE_SPECIAL_TOKENS.index(tok) for tok, attr in SPECIAL_TOKENS.items()}
    vocab_size = len(BYTE_SPECIAL_TOKENS) + 256 if vocab_size is None else vocab_size
    vision = dict(depth=arch.vision_depth, hidden_size=arch.vision_width, intermediate_size=arch.vision_mlp,
                  num_heads=arch.vision_heads, out_hidden_size=arch.text_width, spatial_merge_size=2,
                  num_position_embeddings=arch.vision_position_grid ** 2,
                  deepstack_visual_indexes=list(arch.deepstack_layers), patch_size=16, temporal_patch_size=1)
    text = dict(vocab_size=vocab_size, hidden_size=arch.text_width, intermediate_size=arch.text_mlp,
                num_hidden_layers=arch.text_layers, num_attention_heads=arch.text_heads,
                num_key_value_heads=arch.text_kv_heads, head_dim=arch.text_head_dim,
                max_position_embeddings=32768,
                rope_parameters=dict(rope_type="default", rope_theta=float(arch.rope_theta),
                                     mrope_section=list(arch.mrope_section), mrope_interleaved=True))
    return Qwen3VLConfig(vision_config=vision, text_config=text, tie_word_embeddings=False, **ids)


def byte_tokenizer():
    """A byte-level ``PreTrainedTokenizerFast``: ids 0..4 = ``BYTE_SPECIAL_TOKENS``, 5..260 = the 256 bytes.

    No merges, so every UTF-8 byte of the text is one token (``"cube"`` -> 4 ids). Built with the
    ``tokenizers`` library (byte-level pre-tokenizer and BPE model, alphabet only); nothing is
    downloaded.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=len(BYTE_SPECIAL_TOKENS) + 256, show_progress=False,
                                  special_tokens=list(BYTE_SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator([], trainer=trainer)  # no text: the vocabulary is the specials + the alphabet
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token=PAD_TOKEN,
                                   additional_special_tokens=list(SPECIAL_TOKENS))


def load_qwen3vl(path: str, dtype: torch.dtype = torch.float32, attn_implementation: str = "sdpa"):
    """``Qwen3VLModel.from_pretrained`` from a local directory (no hub access)."""
    from transformers import Qwen3VLModel

    return Qwen3VLModel.from_pretrained(path, dtype=dtype, attn_implementation=attn_implementation,
                                        local_files_only=True)


def load_tokenizer(path: str):
    """``AutoTokenizer.from_pretrained`` from a local directory (no hub access)."""
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(path, local_files_only=True)


def check_tokenizer(tokenizer, config) -> int:
    """Check that ``tokenizer`` knows Qwen's multimodal special tokens with the ids of ``config``
    (a ``Qwen3VLConfig``) and fits its vocabulary; return the id used for padding."""
    vocab = config.text_config.vocab_size
    for token, attr in SPECIAL_TOKENS.items():
        got = tokenizer.convert_tokens_to_ids(token)
        want = getattr(config, attr)
        if got != want:
            raise ValueError(f"tokenizer: {token} has id {got!r}, but the Qwen3-VL config's {attr} is {want}; "
                             "use the tokenizer saved with the model")
    if len(tokenizer) > vocab:
        raise ValueError(f"tokenizer: {len(tokenizer)} tokens do not fit the LM vocabulary of {vocab}")
    pad = tokenizer.pad_token_id
    return int(pad) if pad is not None else int(tokenizer.convert_tokens_to_ids(PAD_TOKEN) or 0)

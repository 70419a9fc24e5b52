"""TensorDict modules of PACT-WAM: history encoder, visual codec, joint flow sampler, reviewers, actor.

Where things live (one file per component; ``pact_rl.modules.<file>``):

* ``codec``    — the TiTok-style continuous 1-D VAE (``TiTokVAE``, ``CodecEncoder``, ``CodecDecoder``),
  its checkpoints and latent cache; ``codec_titok`` loads the public ``titok_ll32_vae_c16`` weights;
* ``history``  — the hierarchical history encoder (``HistoryEncoder``, ``history_tokens``), with its
  config (``history_config``), frozen patch features (``history_features``) and Qwen3-VL plumbing
  (``history_qwen``);
* ``flow``     — the joint flow transformer (``position_layout``, ``attention_mask``,
  ``FlowTransformer``), its CFM loss (``FlowMatchingLoss``) and Euler sampler (``JointFlowSampler``);
* ``review_contract`` — what a Proposal Review reviewer implements (``Reviewer``, ``ReviewRequest``,
  ``ReviewAnswer``, ``CancelToken``, ``CHECKPOINTS``); ``pact_rl.collectors`` re-exports it;
* ``reviewers`` — Proposal Review reviewers (``VLMReviewer``, ``ReplayReviewer``);
* ``learned_reviewer`` — the image-only learned reviewer (``ReviewerNet``, ``LearnedReviewer``) and
  its checkpoints;
* ``actor``    — the composed TorchRL actor (``PactWAMPolicy``) and its history-buffer transform.

Imports run one way: ``pact_rl.collectors`` imports these modules, never the reverse.

Names are imported lazily (``pact_rl.modules.history_tokens`` loads ``history`` on first use), so
importing the package does not pull in HF transformers.
"""

from __future__ import annotations

from pact_rl._lazy import lazy_exports

_EXPORTS = {
    "codec": ("CodecConfig", "TiTokVAE", "CodecEncoder", "CodecDecoder", "save_codec", "load_codec",
              "codec_fingerprint", "open_latent_cache"),
    "codec_titok": ("load_titok_checkpoint",),
    "history": ("HistoryEncoderConfig", "HistoryEncoder", "history_tokens", "parse_allocation",
                "save_history_encoder", "load_history_encoder"),
    "flow": ("FlowConfig", "FlowTransformer", "PositionLayout", "position_layout", "attention_mask",
             "FlowMatchingLoss", "JointFlowSampler", "euler_integrate", "save_flow", "load_flow"),
    "review_contract": ("Reviewer", "ReviewRequest", "ReviewAnswer", "ReviewFault", "CancelToken"),
    "reviewers": ("VLMReviewer", "ReplayReviewer"),
    "learned_reviewer": ("ReviewerNet", "ReviewerNetConfig", "LearnedReviewer", "save_reviewer", "load_reviewer"),
    "actor": ("PactWAMPolicy", "history_transform", "save_policy", "load_policy"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS, globals())

"""Position layout and block-causal attention mask of the joint flow transformer (paper §III-C).

The flow transformer's sequence is grouped by physical transition. Transition ``j`` (0-based,
``j = 0..T-1``) is the pair ``(a_{t+j}, O_{t+j+1})``: the paper's pair ``j+1`` of Eq. (io). Its block
holds one *action* position followed by the ``V*K`` *visual* latent positions of ``O_{t+j+1}``,
view-major then slot (all K slots of view 0, then of view 1, ...). Blocks follow in transition
order, so for ``T=2, V=1, K=2``::

    position    0  1  2  3  4  5
    transition  0  0  0  1  1  1
    modality    0  1  1  0  1  1     (0 = action, 1 = visual)
    view       -1  0  0 -1  0  0     (-1 on action positions: no view)
    slot       -1  0  1 -1  0  1     (-1 on action positions: no slot)

``L = T * (1 + V*K)`` for ``joint`` and ``visual_auxiliary``; ``action_only`` has no visual
positions, ``L = T``. The view and slot embeddings are only added at visual positions; the ``-1``
on action positions marks "not applicable" (an accidental embedding lookup with it fails loudly).

Mask convention (as ``torch.nn.functional.scaled_dot_product_attention``'s boolean ``attn_mask``):
``mask[q, k] = True`` means the query at position ``q`` (row) may attend to the key at position
``k`` (column).

* ``joint``: ``M = 1`` iff ``transition[k] <= transition[q]`` (Eq. temporal_mask): a block sees
  itself and every earlier block, both modalities, all views and slots.
* ``visual_auxiliary``: as ``joint``, but action queries never see visual keys (in any layer), so
  action outputs do not depend on visual inputs and visual positions can be dropped at inference.
* ``action_only``: no visual positions; the block-causal mask over actions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["VARIANTS", "PositionLayout", "position_layout", "attention_mask"]

VARIANTS = ("joint", "visual_auxiliary", "action_only")

ACTION, VISUAL = 0, 1  # modality ids


def check_variant(variant: str, name: str = "variant") -> str:
    if variant not in VARIANTS:
        raise ValueError(f"{name}: expected one of {list(VARIANTS)}, got {variant!r}")
    return variant


def _check_positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected a positive int, got {value!r} ({type(value).__name__})")
    if value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value}")
    return value


@dataclass(frozen=True)
class PositionLayout:
    """Per-position indices of a flow-transformer sequence; every field is an int64 ``[L]`` tensor.

    Attributes:
        transition: transition index ``j`` in ``[0, T)``.
        modality: 0 for the action position, 1 for visual latent positions.
        view: camera index in ``[0, V)`` on visual positions, -1 on action positions.
        slot: latent slot in ``[0, K)`` on visual positions, -1 on action positions.
    """

    transition: torch.Tensor
    modality: torch.Tensor
    view: torch.Tensor
    slot: torch.Tensor

    def __post_init__(self) -> None:
        fields = {"transition": self.transition, "modality": self.modality, "view": self.view, "slot": self.slot}
        for name, t in fields.items():
            if not isinstance(t, torch.Tensor) or t.dtype != torch.long or t.ndim != 1:
                got = f"{t.dtype} {list(t.shape)}" if isinstance(t, torch.Tensor) else type(t).__name__
                raise ValueError(f"PositionLayout.{name}: expected an int64 tensor [L], got {got}")
        lengths = {name: len(t) for name, t in fields.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"PositionLayout: expected fields of equal length L, got lengths {lengths}")

    def __len__(self) -> int:
        return len(self.transition)

    @property
    def is_action(self) -> torch.Tensor:
        """bool ``[L]``, True on action positions."""
        return self.modality == ACTION

    @property
    def is_visual(self) -> torch.Tensor:
        """bool ``[L]``, True on visual positions."""
        return self.modality == VISUAL


def position_layout(T: int, V: int, K: int, variant: str = "joint") -> PositionLayout:
    """The layout of a sequence with ``T`` transitions, ``V`` views and ``K`` latents per image.

    Returns a :class:`PositionLayout` (CPU tensors) of length ``L = T*(1+V*K)`` (``joint``,
    ``visual_auxiliary``) or ``L = T`` (``action_only``), ordered as in the module docstring.
    """
    T, V, K = (_check_positive_int(v, n) for v, n in ((T, "T"), (V, "V"), (K, "K")))
    check_variant(variant)
    cpu = torch.device("cpu")  # explicit, so that building a model under `with torch.device("meta")` works
    if variant == "action_only":
        minus = torch.full((T,), -1, dtype=torch.long, device=cpu)
        return PositionLayout(transition=torch.arange(T, device=cpu),
                              modality=torch.zeros(T, dtype=torch.long, device=cpu), view=minus, slot=minus.clone())
    P = 1 + V * K  # positions per transition block
    within = torch.arange(P, device=cpu)  # 0 = action, 1.. = visual (view-major, then slot)
    visual = within > 0
    view = torch.where(visual, (within - 1) // K, -1)
    slot = torch.where(visual, (within - 1) % K, -1)
    return PositionLayout(
        transition=torch.arange(T, device=cpu).repeat_interleave(P),
        modality=visual.long().repeat(T),
        view=view.repeat(T),
        slot=slot.repeat(T),
    )


def attention_mask(layout: PositionLayout, variant: str = "joint") -> torch.Tensor:
    """The ``[L, L]`` bool self-attention mask of ``layout`` (True = row query may attend to column key).

    See the module docstring for the rule of each variant. Raises if ``variant="action_only"`` is
    asked for a layout that has visual positions.
    """
    if not isinstance(layout, PositionLayout):
        raise TypeError(f"layout: expected a PositionLayout (from position_layout), got {type(layout).__name__}")
    check_variant(variant)
    if variant == "action_only" and bool(layout.is_visual.any()):
        raise ValueError(f"layout: variant 'action_only' has no visual positions, but the layout has "
                         f"{int(layout.is_visual.sum())} (build it with position_layout(..., 'action_only'))")
    tr = layout.transition
    mask = tr[None, :] <= tr[:, None]  # [L(query), L(key)]: key transition <= query transition
    if variant == "visual_auxiliary":
        mask = mask & ~(layout.is_action[:, None] & layout.is_visual[None, :])
    return mask

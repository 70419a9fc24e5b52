"""The Proposal Review controller: the approved execution prefix of one proposal.

Paper §III-D, equation (Proposal Review). Each of the four reviews h ∈ P = {4, 8, 12, 16} returns a
status r_h ∈ {A, R, U} (approve, reject, unknown) and, for R or U, the earliest blocked checkpoint
b_h ∈ P ∩ [4, h] (4 when its range is unclear); approval sets b_h = ∞. The controller keeps the
largest consecutively approved prefix below every reported veto::

    β = min_h b_h
    k = 4 · Σ_{i=1..4} Π_{j=1..i} 1[r_{4j} = A and 4j < β]

So k ∈ {0, 4, 8, 12, 16}; a single R/U at h caps k below both h and its blocked checkpoint.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["CHECKPOINTS", "STATUSES", "effective_blocked", "select_prefix"]

CHECKPOINTS: tuple[int, ...] = (4, 8, 12, 16)
STATUSES: tuple[str, ...] = ("A", "R", "U")


def _as_mapping(value, field: str) -> dict[int, object]:
    """``{h: value}`` over ``CHECKPOINTS`` from a mapping or a length-4 sequence in order."""
    if isinstance(value, Mapping):
        keys = set(value)
        if keys != set(CHECKPOINTS):
            missing = sorted(set(CHECKPOINTS) - keys)
            extra = sorted(keys - set(CHECKPOINTS), key=repr)
            raise ValueError(f"{field}: expected exactly the checkpoints {list(CHECKPOINTS)} as keys, "
                             f"got {sorted(keys, key=repr)} (missing {missing}, unexpected {extra})")
        return {h: value[h] for h in CHECKPOINTS}
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise TypeError(f"{field}: expected a mapping checkpoint -> value or a sequence of "
                        f"{len(CHECKPOINTS)} values in checkpoint order {list(CHECKPOINTS)}, "
                        f"got {type(value).__name__}")
    if len(value) != len(CHECKPOINTS):
        raise ValueError(f"{field}: expected {len(CHECKPOINTS)} values (checkpoints "
                         f"{list(CHECKPOINTS)}), got {len(value)}")
    return dict(zip(CHECKPOINTS, value))


def effective_blocked(status: str, blocked, horizon: int) -> float:
    """b_h as the controller uses it: ∞ for A; for R/U the given checkpoint when it lies in
    P ∩ [4, h], else 4 (None, a value outside the range, or a non-checkpoint value all count as 4).
    """
    if status == "A":
        return math.inf
    if isinstance(blocked, (bool, np.bool_)) or not isinstance(blocked, (int, np.integer)):
        return CHECKPOINTS[0]
    b = int(blocked)
    return b if b in CHECKPOINTS and b <= horizon else CHECKPOINTS[0]


def select_prefix(statuses, blocked=None) -> int:
    """Approved prefix length k_t of the Proposal Review equation.

    Args:
        statuses: ``{h: "A" | "R" | "U"}`` for every h in ``CHECKPOINTS`` (a mapping with exactly
            those keys), or a sequence of 4 statuses in checkpoint order (4, 8, 12, 16).
        blocked: the blocked checkpoints b_h, in the same form (mapping or sequence), or ``None``
            (every R/U then counts as blocked at 4). Entries are ignored for A; for R/U, ``None``
            or a value outside ``P ∩ [4, h]`` counts as 4.

    Returns:
        k ∈ {0, 4, 8, 12, 16}: the number of actions of the proposal approved for execution.

    Raises:
        ValueError / TypeError: a status outside A/R/U, a missing or unexpected checkpoint, or a
        sequence of the wrong length.

    Examples:
        >>> select_prefix(["A", "A", "A", "A"])
        16
        >>> select_prefix(["A", "A", "R", "A"], [None, None, 8, None])  # the 12-review vetoes 8
        4
    """
    st = _as_mapping(statuses, "statuses")
    for h, s in st.items():
        if not isinstance(s, str) or s not in STATUSES:
            raise ValueError(f"statuses[{h}]: expected one of {list(STATUSES)}, got {s!r}")
    bl = {h: None for h in CHECKPOINTS} if blocked is None else _as_mapping(blocked, "blocked")
    beta = min(effective_blocked(st[h], bl[h], h) for h in CHECKPOINTS)
    k = 0
    for h in CHECKPOINTS:  # the running product: stop at the first non-approved or vetoed checkpoint
        if st[h] == "A" and h < beta:
            k = h
        else:
            break
    return k

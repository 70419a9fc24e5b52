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

from pact_rl.modules.review_contract import CHECKPOINTS, STATUSES  # the contract's constants, re-exported

__all__ = ["CHECKPOINTS", "STATUSES", "PROTOCOLS", "PROTOCOL_HORIZON", "effective_blocked", "select_prefix"]

# The execution protocols: "pr" executes the prefix this controller approves; the baselines always
# execute a fixed prefix of this many actions (full chunk, Fixed-12, Fixed-6). Here, with no torch
# import, so the command line lists them without one; ``pact_rl.collectors.planner`` re-exports them.
PROTOCOL_HORIZON = {"full": 16, "fixed12": 12, "fixed6": 6}
PROTOCOLS = ("pr", *PROTOCOL_HORIZON)


def _as_mapping(value, field: str, *, partial: bool = False) -> dict[int, object]:
    """``{h: value}`` over ``CHECKPOINTS`` from a mapping or a length-4 sequence in order.

    With ``partial`` a mapping may leave checkpoints out (they come back as ``None``); keys outside
    ``CHECKPOINTS`` always raise. A sequence always needs all four values.
    """
    if isinstance(value, Mapping):
        keys = set(value)
        extra = sorted(keys - set(CHECKPOINTS), key=repr)
        missing = [] if partial else sorted(set(CHECKPOINTS) - keys)
        if extra or missing:
            want = (f"keys among the checkpoints {list(CHECKPOINTS)}" if partial
                    else f"exactly the checkpoints {list(CHECKPOINTS)} as keys")
            what = ", ".join(f"{n} {v}" for n, v in (("missing", missing), ("unexpected", extra)) if v)
            raise ValueError(f"{field}: expected {want}, got {sorted(keys, key=repr)} ({what})")
        return {h: value.get(h) for h in CHECKPOINTS}
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise TypeError(f"{field}: expected a mapping checkpoint -> value or a sequence of "
                        f"{len(CHECKPOINTS)} values in checkpoint order {list(CHECKPOINTS)}, "
                        f"got {type(value).__name__}")
    if len(value) != len(CHECKPOINTS):
        raise ValueError(f"{field}: expected {len(CHECKPOINTS)} values (checkpoints "
                         f"{list(CHECKPOINTS)}), got {len(value)}")
    return dict(zip(CHECKPOINTS, value))


def effective_blocked(status: str, blocked, horizon: int) -> float:
    """b_h as the controller uses it: ∞ for A (``blocked`` ignored); for R/U the given checkpoint
    when it is an int in P ∩ [4, h], else 4 — ``None`` (unclear), an int outside that range (20,
    0, -4, 6, or 8 from the 4-review) and a non-int (``"8"``, ``8.0``, ``True``) all count as
    blocked at 4, the conservative reading of an answer that names no valid checkpoint.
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
        blocked: the blocked checkpoints b_h: a sequence of 4 values in checkpoint order, a
            mapping ``{h: b_h}`` whose keys are checkpoints — it may give only the R/U entries
            (``{12: 12}``) or none (``{}``: all approved) —, or ``None`` (every R/U counts as
            blocked at 4). Entries are ignored for A. For R/U, a missing entry, ``None``, an int
            outside ``P ∩ [4, h]`` or a non-int counts as 4 (see :func:`effective_blocked`).

    Returns:
        k ∈ {0, 4, 8, 12, 16}: the number of actions of the proposal approved for execution.

    Raises:
        ValueError / TypeError: a status outside A/R/U, a ``statuses`` mapping without exactly the
        four checkpoints, a ``blocked`` key outside ``CHECKPOINTS``, a sequence of the wrong
        length, or a container that is neither a mapping nor a sequence.

    Examples:
        >>> select_prefix(["A", "A", "A", "A"])
        16
        >>> select_prefix(["A", "A", "R", "A"], [None, None, 8, None])  # the 12-review vetoes 8
        4
        >>> select_prefix({4: "A", 8: "A", 12: "R", 16: "A"}, {12: 12})  # only the R/U entries
        8
    """
    st = _as_mapping(statuses, "statuses")
    for h, s in st.items():
        if not isinstance(s, str) or s not in STATUSES:
            raise ValueError(f"statuses[{h}]: expected one of {list(STATUSES)}, got {s!r}")
    bl = {h: None for h in CHECKPOINTS} if blocked is None else _as_mapping(blocked, "blocked", partial=True)
    beta = min(effective_blocked(st[h], bl[h], h) for h in CHECKPOINTS)
    k = 0
    for h in CHECKPOINTS:  # the running product: stop at the first non-approved or vetoed checkpoint
        if st[h] == "A" and h < beta:
            k = h
        else:
            break
    return k

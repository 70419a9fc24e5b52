"""The PR controller against a table computed by hand from the paper's equation.

β = min_h b_h (b = ∞ for A; None / missing / out of range / non-int → 4 for R/U);
k = 4·Σ_i Π_{j≤i} 1[r_4j = A, 4j < β].
"""

import numpy as np
import pytest

from pact_rl.collectors.controller import select_prefix

# (statuses at 4, 8, 12, 16), (blocked at 4, 8, 12, 16), k — every row worked out by hand.
TABLE = [
    # no veto
    ("AAAA", (None, None, None, None), 16),
    ("AAAA", (4, 4, 4, 4), 16),  # blocked is ignored for A
    # every single veto: R or U at h with each blocked value in P ∩ [4, h], None and out of range
    ("RAAA", (4, None, None, None), 0),
    ("UAAA", (None, None, None, None), 0),
    ("RAAA", (8, None, None, None), 0),  # 8 > h = 4 is out of range → 4
    ("ARAA", (None, 4, None, None), 0),
    ("ARAA", (None, 8, None, None), 4),
    ("AUAA", (None, 8, None, None), 4),
    ("ARAA", (None, None, None, None), 0),
    ("ARAA", (None, 12, None, None), 0),  # > h
    ("ARAA", (None, 6, None, None), 0),  # not a checkpoint
    ("AARA", (None, None, 4, None), 0),
    ("AARA", (None, None, 8, None), 4),
    ("AARA", (None, None, 12, None), 8),
    ("AAUA", (None, None, 12, None), 8),
    ("AARA", (None, None, None, None), 0),
    ("AARA", (None, None, 16, None), 0),  # > h
    ("AAAR", (None, None, None, 4), 0),
    ("AAAR", (None, None, None, 8), 4),
    ("AAAR", (None, None, None, 12), 8),
    ("AAAR", (None, None, None, 16), 12),
    ("AAAU", (None, None, None, 16), 12),
    ("AAAU", (None, None, None, None), 0),
    ("AAAR", (None, None, None, 20), 0),
    ("AAAR", (None, None, None, 0), 0),
    ("AAAR", (None, None, None, -4), 0),
    # mixed
    ("ARRR", (None, 8, 12, 16), 4),
    ("ARRR", (None, 8, 8, 8), 4),
    ("AARR", (None, None, 12, 16), 8),
    ("AARR", (None, None, 12, 8), 4),  # the 16-review vetoes 8: β = 8
    ("AAUR", (None, None, 12, 4), 0),
    ("RRRR", (4, 8, 12, 16), 0),
    ("UUUU", (None, None, None, None), 0),
    ("ARAR", (None, 8, None, 16), 4),
    ("AARU", (None, None, 12, 12), 8),
    ("AAAU", (None, None, None, 12), 8),
    ("RAAR", (4, None, None, 16), 0),
    ("AUUA", (None, 8, 8, None), 4),
    ("AURA", (None, 8, 4, None), 0),
    ("AARA", (None, None, 16, None), 0),
]


@pytest.mark.parametrize("statuses,blocked,k", TABLE)
def test_hand_table(statuses, blocked, k):
    seq = list(statuses)
    assert select_prefix(seq, list(blocked)) == k
    assert select_prefix(dict(zip((4, 8, 12, 16), seq)), dict(zip((4, 8, 12, 16), blocked))) == k
    assert select_prefix(tuple(seq), tuple(blocked)) == k
    # the partial mapping: only the entries that are not None (a missing entry counts as None) ...
    partial = {h: b for h, b in zip((4, 8, 12, 16), blocked) if b is not None}
    assert select_prefix(seq, partial) == k
    # ... and only the R/U entries (blocked is ignored for A, so dropping the A entries changes nothing)
    ru_only = {h: b for h, s, b in zip((4, 8, 12, 16), seq, blocked) if s != "A" and b is not None}
    assert select_prefix(dict(zip((4, 8, 12, 16), seq)), ru_only) == k


# The partial-mapping forms, each worked out by hand: statuses, blocked mapping, k.
PARTIAL = [
    ("AAAA", {}, 16),  # all approved: nothing to give
    ("AARA", {12: 12}, 8),  # only the R entry: β = 12
    ("AARA", {}, 0),  # the R at 12 without an entry counts as blocked at 4
    ("AARR", {12: 12}, 0),  # the 16-review has no entry → 4
    ("AARR", {12: 12, 16: 16}, 8),
    ("AAAR", {16: 16}, 12),
    ("AAAU", {16: 12}, 8),
    ("ARAA", {8: 8}, 4),
    ("RAAA", {4: 4}, 0),
    ("AAAA", {4: 4, 8: 8}, 16),  # entries for A are ignored
    ("AARA", {4: 4, 12: 12}, 8),  # the A at 4 gives 4: ignored
    ("AARA", {12: None}, 0),  # explicit None = unclear = 4
    ("AARA", {12: 16}, 0),  # explicit value outside P ∩ [4, h] counts as 4
    ("AARA", {12: 6}, 0),  # not a checkpoint
    ("AARA", {12: "12"}, 0),  # a non-int counts as 4
    ("AARA", {12: 12.0}, 0),
    ("AARA", {12: True}, 0),
    ("AARA", {np.int64(12): np.int64(12)}, 8),  # numpy ints are ints
]


@pytest.mark.parametrize("statuses,blocked,k", PARTIAL)
def test_partial_blocked_table(statuses, blocked, k):
    assert select_prefix(list(statuses), blocked) == k
    assert select_prefix(dict(zip((4, 8, 12, 16), statuses)), blocked) == k


@pytest.mark.parametrize("blocked,match", [
    ({20: 4}, r"blocked: expected keys among the checkpoints \[4, 8, 12, 16\].*unexpected \[20\]"),
    ({12: 12, 0: 4}, r"unexpected \[0\]"),
    ({"12": 12}, r"unexpected \['12'\]"),
    ({12.5: 12}, r"unexpected \[12.5\]"),
])
def test_partial_blocked_keys_outside_the_checkpoints_raise(blocked, match):
    with pytest.raises(ValueError, match=match):
        select_prefix(list("AARA"), blocked)


def test_blocked_none_means_all_unclear():
    assert select_prefix(list("AAAA"), None) == 16
    assert select_prefix(list("AAAR"), None) == 0


def test_numpy_integer_blocked():
    assert select_prefix(list("AAAR"), [None, None, None, np.int64(12)]) == 8
    assert select_prefix(list("AAAR"), [None, None, None, np.bool_(True)]) == 0


@pytest.mark.parametrize("statuses,match", [
    (["A", "A", "X", "A"], r"statuses\[12\]: expected one of \['A', 'R', 'U'\], got 'X'"),
    (["a", "A", "A", "A"], r"statuses\[4\]"),
    ([None, "A", "A", "A"], r"statuses\[4\].*None"),
    ({4: "A", 8: "A", 12: "A"}, r"missing \[16\]"),
    ({4: "A", 8: "A", 12: "A", 16: "A", 20: "A"}, r"unexpected \[20\]"),
    (["A", "A", "A"], r"expected 4 values"),
])
def test_invalid_statuses_raise(statuses, match):
    with pytest.raises(ValueError, match=match):
        select_prefix(statuses, None)


def test_invalid_containers_raise():
    with pytest.raises(TypeError, match="statuses"):
        select_prefix("AAAA", None)
    with pytest.raises(TypeError, match="blocked: expected a mapping"):
        select_prefix(list("AAAA"), "4")
    with pytest.raises(TypeError, match="blocked: expected a mapping"):
        select_prefix(list("AAAA"), 4)
    with pytest.raises(ValueError, match="blocked: expected 4 values"):
        select_prefix(list("AAAA"), [None])

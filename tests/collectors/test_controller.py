"""The PR controller against a table computed by hand from the paper's equation.

β = min_h b_h (b = ∞ for A; None / out of range → 4 for R/U); k = 4·Σ_i Π_{j≤i} 1[r_4j = A, 4j < β].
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
    with pytest.raises(ValueError, match=r"blocked: .*missing \[4\]"):
        select_prefix(list("AAAA"), {8: None, 12: None, 16: None})
    with pytest.raises(ValueError, match="blocked: expected 4 values"):
        select_prefix(list("AAAA"), [None])

"""The package-level names the issues fix as contracts resolve to the real implementations."""

import pytest


def test_modules_exports():
    import pact_rl.modules as m
    from pact_rl.modules.flow_layout import attention_mask, position_layout
    from pact_rl.modules.history_config import history_tokens

    assert m.history_tokens is history_tokens and m.history_tokens("8:6:2") == 256
    assert m.position_layout is position_layout and m.attention_mask is attention_mask
    for name in m.__all__:
        assert getattr(m, name) is not None
    with pytest.raises(AttributeError):
        m.no_such_name


def test_collectors_exports():
    import pact_rl.collectors as c
    from pact_rl.collectors.controller import select_prefix

    # R at 12 blocking 8: beta = 8, so only the prefix 4 (A, 4 < 8) is approved
    assert c.select_prefix is select_prefix and c.select_prefix(["A", "A", "R", "A"], [None, None, 8, None]) == 4
    for name in c.__all__:
        assert getattr(c, name) is not None

"""Fixtures of the regression tests: the record (validated against what the tests run), the
shipped policy in float32 and the reviewer the record was made with (checked by weights digest)."""

import pytest

from tests.regression import shipped as S


@pytest.fixture(scope="module")
def recorded():
    if not S.RECORD.is_file() or not S.INPUTS.is_file():
        pytest.fail(f"no {S.RECORD.name} / {S.INPUTS.name}: record them with `{S.RERECORD}`")
    rec, store = S.load_record()
    assert rec.get("format") == S.RECORD_FORMAT, f"{S.RECORD.name}: format {rec.get('format')!r}; `{S.RERECORD}`"
    setup = {k: rec.get(k) for k in ("policy", "task", "seeds", "protocols", "max_steps", "image_size")}
    now = dict(policy=S.POLICY, task=S.TASK, seeds=list(S.SEEDS), protocols=list(S.PROTOCOLS),
               max_steps=S.MAX_STEPS, image_size=S.IMAGE_SIZE)
    assert setup == now, f"the record was made with {setup}, the test runs {now}: re-record with `{S.RERECORD}`"
    assert rec["precision"]["bf16"] is S.BF16, f"the record was made with {rec['precision']}: re-record"
    return rec, store


@pytest.fixture(scope="module")
def policy():
    S.deterministic()
    return S.load_policy(bf16=S.BF16)


@pytest.fixture(scope="module")
def reviewer(recorded):
    from pact_rl import pretrained

    rec, _ = recorded
    label = rec["reviewer"]["checkpoint"]
    if label != S.POLICY and pretrained.has_reviewer(S.POLICY):
        pytest.fail(f"the record was made against the reviewer {label}, and {S.POLICY} now ships its own: "
                    f"re-record against it with `{S.RERECORD}`")
    rev = S.load_reviewer(S.reviewer_path(label))
    digest = S.reviewer_digest(rev)
    assert digest == rec["reviewer"]["digest"], (
        f"the reviewer {label} has other weights than the record's (digest {digest} != "
        f"{rec['reviewer']['digest']}): re-record on purpose with `{S.RERECORD}`")
    return rev

"""Fixtures shared by the collector tests."""

import pytest

DAGGER_STEPS = 48  # control steps of the one short DAgger rollout the dagger tests share


@pytest.fixture(scope="session")
def rollouts(tmp_path_factory):
    """One DAgger rollout of the shipped policy (env seed 2000, ``DAGGER_STEPS`` steps), labelled by
    the expert and written with its plans (``collect_dagger``'s default): ``(folder, report)``.
    Read only: the dagger tests and the plan tests share it."""
    from pact_rl.collectors.dagger import collect_dagger

    out = tmp_path_factory.mktemp("dagger") / "rollouts"
    report = collect_dagger("tiny-transfer-cube", task="transfer_cube", out=out, episodes=1, seed=2000,
                            max_steps=DAGGER_STEPS)
    return out, report

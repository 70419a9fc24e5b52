"""The executors inside TorchRL collectors: Collector (in process) and MultiSyncCollector (two
worker processes, each with its own env and policy built by factories)."""

import functools

import torch
from torchrl.collectors import Collector, MultiSyncCollector

from tests.collectors.exec_helpers import env_factory, fixed_policy, table_policy


def _decision_starts(counter):
    return (counter.reshape(-1) == 1).nonzero().reshape(-1).tolist()


def test_collector_pr_prefixes_and_fixed_baseline():
    # every proposal approved up to 8: decisions every 8 steps
    c = Collector(env_factory(1), table_policy({}, 8), frames_per_batch=20, total_frames=40)
    batches = list(c)
    c.shutdown()
    data = torch.cat([b.reshape(-1) for b in batches])
    assert data.shape == (40,)
    assert _decision_starts(data["counter"]) == [0, 8, 16, 24, 32]
    assert (data["approved_k"] == 8).all() and not data["next", "aborted"].any()
    assert (data["pr", "proposals"] == 1).all()
    # the fixed-horizon baseline in the same collector machinery
    c = Collector(env_factory(1), fixed_policy("fixed12"), frames_per_batch=24, total_frames=24)
    data = next(iter(c)).reshape(-1)
    c.shutdown()
    assert _decision_starts(data["counter"]) == [0, 12]


def test_collector_counts_aborted_episodes():
    # every proposal is vetoed: each episode ends at its first decision, after 4 proposals and no
    # physics step, as a failure
    c = Collector(env_factory(1), table_policy({}, 0), frames_per_batch=4, trajs_per_batch=3,
                  traj_format="padded", total_frames=-1)
    batch = next(iter(c))
    c.shutdown()
    batch = batch.reshape(-1, batch.shape[-1])
    assert batch.shape[0] == 3
    lengths = batch["collector", "mask"].sum(-1)
    assert lengths.tolist() == [1, 1, 1]
    first = batch[:, 0]
    assert first["next", "aborted"].all() and first["next", "done"].all()
    assert not first["next", "success"].any()
    assert (first["pr", "proposals"] == 4).all() and (first["approved_k"] == 0).all()
    assert (first["next", "sim", "step"] == 0).all()  # nothing was executed


def test_multisync_collector_two_workers():
    policy_factory = functools.partial(table_policy, {}, 4)
    c = MultiSyncCollector([env_factory(1), env_factory(1)], policy_factory=policy_factory,
                           frames_per_batch=32, total_frames=32)
    data = next(iter(c))
    c.shutdown()
    data = data.reshape(2, -1)  # one row per worker
    assert data.shape == (2, 16)
    for w in range(2):
        row = data[w]
        assert _decision_starts(row["counter"]) == [0, 4, 8, 12]
        assert (row["approved_k"] == 4).all()
        ids = row["pr", "decision"].reshape(-1)
        # a new decision id at every replan: the decisions travel as per-step tensors
        assert len(torch.unique(ids)) == 4
        assert (row["pr", "status"][0] == torch.tensor([1, 2, 2, 2])).all()
    assert not data["next", "aborted"].any()

"""Cheap proposers and scripted reviewers for the execution / collector / evaluation tests.

They live in an importable module (not a test file) so worker processes can unpickle them.
"""

from __future__ import annotations

import functools
import threading

import torch
from tensordict.nn import TensorDictModuleBase

from pact_rl.collectors.execution import make_batched_env, make_executor
from pact_rl.collectors.proposers import ATTEMPT_KEY, CHUNK_KEY, forecast_key
from pact_rl.collectors.review import ReviewAnswer, ReviewFault, Reviewer

CAMS = ("top",)
ENV = dict(cameras=CAMS, image_size=32)


class HoldProposer(TensorDictModuleBase):
    """Holds the current joints (action j adds ``j * 1e-3`` rad to the left waist, so every step
    of a chunk is distinguishable); the previews are frames filled with the proposal's number
    (1, 2, ... mod 256), so a :class:`TableReviewer` knows which proposal it reviews. Records
    every proposal: number, attempt index, ``("sim", "step")`` and chunk. ``fail`` is a set of
    proposal numbers for which the call raises."""

    def __init__(self, cameras=CAMS, fail=()):
        super().__init__()
        self.cameras = tuple(cameras)
        self.fail = set(fail)
        self.in_keys = [("observation", "state")]
        self.out_keys = [CHUNK_KEY, *(forecast_key(c) for c in self.cameras)]
        self.calls = 0
        self.proposals: list[dict] = []

    def forward(self, td):
        self.calls += 1
        B = td.shape[0]
        state = td.get(("observation", "state"))
        offsets = torch.zeros(16, state.shape[-1])
        offsets[:, 0] = torch.arange(16) * 1e-3
        chunk = state[:, None] + offsets
        attempts = td.get(ATTEMPT_KEY, torch.zeros(B, 1, dtype=torch.int64))
        steps = td.get(("sim", "step"), None)
        numbers = []
        for b in range(B):
            n = len(self.proposals) + 1
            numbers.append(n)
            self.proposals.append(dict(n=n, attempt=int(attempts[b]), chunk=chunk[b].clone(),
                                       step=None if steps is None else int(steps[b])))
        if self.fail & set(numbers):
            raise RuntimeError(f"proposer failure on proposal(s) {sorted(self.fail & set(numbers))}")
        td.set(CHUNK_KEY, chunk)
        for c in self.cameras:
            img = td.get(("observation", "image", c))
            marks = torch.tensor([n % 256 for n in numbers], dtype=torch.uint8).reshape(B, 1, 1, 1, 1)
            td.set(forecast_key(c), marks.expand(B, 16, *img.shape[1:]).clone())
        return td


class TableReviewer(Reviewer):
    """Answers by a table ``{proposal number: k | fault kind}`` (default ``default``): for k, the
    reviews h <= k approve and the others reject at h (so the controller gives exactly k; k = 0
    rejects at 4); a fault kind ("timeout", "transport", "invalid") raises that ReviewFault."""

    def __init__(self, table=None, default=16):
        self.table = dict(table or {})
        self.default = default
        self.requests = 0
        self._lock = threading.Lock()

    def review(self, request):
        with self._lock:
            self.requests += 1
        cam = next(iter(request.previews))
        n = int(request.previews[cam][0, 0, 0, 0])
        plan = self.table.get(n, self.default)
        if isinstance(plan, str):
            raise ReviewFault(plan, f"scripted {plan} on proposal {n}")
        if request.horizon <= plan:
            return ReviewAnswer("A", None, f"proposal {n}: fine up to {plan}")
        return ReviewAnswer("R", request.horizon, f"proposal {n}: blocked at {request.horizon}")


def hold_env(n: int = 2, *, parallel: bool = False, max_steps: int = 100, **kw):
    return make_batched_env("transfer_cube", n, parallel=parallel, max_steps=max_steps, **ENV, **kw)


def table_policy(table=None, default=16):
    """A PR executor over a fresh HoldProposer and TableReviewer (a picklable policy factory)."""
    return make_executor(HoldProposer(), "pr", action_dim=14, reviewer=TableReviewer(table, default),
                         cameras=CAMS)


def fixed_policy(protocol: str):
    return make_executor(HoldProposer(), protocol, action_dim=14, cameras=CAMS)


def env_factory(n: int = 1, max_steps: int = 100):
    return functools.partial(hold_env, n, max_steps=max_steps)

"""The shipped checkpoint's closed-loop behaviour in a TorchRL collector, as a record to compare.

``tiny-transfer-cube`` runs under Proposal Review (its learned reviewer) and under Full in a
``torchrl.collectors.Collector`` over ``make_batched_env(..., seed=S)`` for :data:`STEPS` env steps
on each of :data:`SEEDS`. A run's trace holds, per collected step, the executed ``"action"`` and
the observed joint state, and per decision (``"counter" == 1``) the approved ``k``, the review
statuses ``("pr", "status")`` at 4/8/12/16 and the proposals made. :func:`compare` reports the
first step where a trace differs from ``tests/regression/shipped_record.json`` with both values.

Determinism: one torch thread, the policy's sampler generator seeded with the env seed before each
run, float32 compute (:data:`BF16` False: the shipped evaluations' bf16 autocast varies with the CPU
kernel path as much as a real change would; see the comment there for the measurements). Two runs
on one machine give identical traces; the tolerance :data:`ACTION_ATOL` absorbs CPU kernel
differences.

Re-record on purpose (a deliberate change of model, sampler, controller, env or reviewer)::

    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record
    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record --reviewer-checkpoint PATH   # another reviewer
    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record --measure   # run-to-run and bf16/fp32 diffs

The default reviewer is the one shipped in ``pact_rl/pretrained/tiny-transfer-cube/reviewer/``; the
record names the reviewer it was made with (and its weights digest), and the test runs that one.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
RECORD = Path(__file__).with_name("shipped_record.json")
RECORD_FORMAT = "pact_rl.regression/1"
RERECORD = "MUJOCO_GL=egl .venv/bin/python -m tests.regression.record"
POLICY = "tiny-transfer-cube"
TASK = "transfer_cube"
CAMERAS = ("top",)
IMAGE_SIZE = 96
MAX_STEPS = 400
SEEDS = (0, 1)
PROTOCOLS = ("pr", "full")
# three decisions of the shipped policy (action_stride 4: 64 env steps per full chunk)
STEPS = 129
# Precision. The shipped weights (stored bf16, loaded into float32 modules) run with bf16 autocast
# off here: in bf16 the noise of a different CPU kernel path is as large as a real behaviour change,
# in float32 it is ~4 orders smaller. Measured with `python -m tests.regression.record --measure`
# (2 cores, torch 2.13 CPU; 64 steps, seeds 0/1, PR and Full; max |Δaction| over the 4 runs, rad):
#   the same run twice (1 thread): 0 in fp32 and in bf16 (bit-identical; decisions equal);
#   2 torch threads instead of 1 (another kernel partition, standing in for another CPU):
#       fp32 3e-7; bf16 7.5e-3 (2.8e-3 at step 0);
#   bf16 vs fp32: 3.8e-3 / 5.5e-3 on the first chunk (open loop), 1.3e-2 closed loop;
#   a real change, 9 sampler steps instead of 10: 8.1e-3 (2.7e-3 at step 0) in fp32.
# (By hand: the flow's last weight scaled by 1.001 moves fp32 actions by 4.9e-5, below the
# tolerance; by 1.01, 7.5e-3 in bf16.) A bf16 comparison would need a tolerance above its kernel
# noise and the bf16/fp32 gap (~3e-2) and would then pass the changed sampler; in fp32,
# ACTION_ATOL = 1e-4 is ~300x the kernel noise and ~27x below the first step's change from one
# sampler step fewer. k, statuses and proposals per decision are compared exactly.
BF16 = False
ACTION_ATOL = 1e-4
STATUS_LETTERS = {0: "-", 1: "A", 2: "R", 3: "U"}
JOINTS = ("left_waist", "left_shoulder", "left_elbow", "left_forearm_roll", "left_wrist_angle",
          "left_wrist_rotate", "left_gripper", "right_waist", "right_shoulder", "right_elbow",
          "right_forearm_roll", "right_wrist_angle", "right_wrist_rotate", "right_gripper")


def deterministic() -> None:
    """One torch thread and a fixed global seed (the sampler has its own generator)."""
    torch.set_num_threads(1)
    torch.manual_seed(0)


def default_reviewer() -> str:
    """The reviewer shipped with :data:`POLICY`."""
    return POLICY


def reviewer_label(checkpoint: str) -> str:
    """How a record names a reviewer: the shipped name, or a path relative to the repository."""
    p = Path(checkpoint)
    if not p.exists():
        return str(checkpoint)
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(p.resolve())


def reviewer_path(label: str) -> str:
    """The checkpoint a record's reviewer label names (a shipped name or a repository path)."""
    p = ROOT / label
    return str(p) if p.exists() else label


def load_reviewer(checkpoint: str):
    from pact_rl.modules.learned_reviewer import LearnedReviewer

    return LearnedReviewer(checkpoint)


def reviewer_digest(reviewer) -> str:
    from pact_rl import pretrained

    return pretrained.weights_digest(reviewer.net)


def load_policy(*, bf16: bool = BF16):
    from pact_rl import pretrained

    return pretrained.load(POLICY, bf16=bf16, generator=torch.Generator())


def policy_fingerprints() -> dict:
    from pact_rl import pretrained

    meta = pretrained.policy_info(POLICY)
    return {k: meta[k] for k in ("codec_fingerprint", "flow_fingerprint", "history_fingerprint") if k in meta}


def collect(policy, protocol: str, seed: int, *, reviewer=None, steps: int = STEPS) -> dict:
    """One run: ``policy`` under ``protocol`` in a ``Collector`` for ``steps`` steps from env seed
    ``seed`` (the sampler generator seeded with ``seed`` first); returns its trace."""
    from torchrl.collectors import Collector

    from pact_rl.collectors.execution import make_batched_env, make_executor

    policy.sampler.generator.manual_seed(int(seed))
    executor = make_executor(policy, protocol, action_dim=policy.action_dim,
                             reviewer=reviewer if protocol == "pr" else None, cameras=CAMERAS)
    env_fn = functools.partial(make_batched_env, TASK, 1, history=policy.history_spec, cameras=CAMERAS,
                               image_size=IMAGE_SIZE, max_steps=MAX_STEPS, seed=int(seed))
    collector = Collector(env_fn, executor, frames_per_batch=steps, total_frames=steps)
    try:
        data = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
        executor.actor.close()
    return trace(data)


def trace(data) -> dict:
    """The compared parts of a collected batch ``[T]``."""
    counter = data["counter"].reshape(-1)
    starts = (counter == 1).nonzero().reshape(-1).tolist()
    k = data["approved_k"].reshape(-1)
    status = data["pr", "status"].reshape(len(counter), -1)
    proposals = data["pr", "proposals"].reshape(-1)
    return {
        "episode_seeds": list(dict.fromkeys(int(s) for s in data["episode_seed"].reshape(-1))),
        "decisions": [{"step": t, "k": int(k[t]), "status": "".join(STATUS_LETTERS[int(c)] for c in status[t]),
                       "proposals": int(proposals[t])} for t in starts],
        "done": data["next", "done"].reshape(-1).nonzero().reshape(-1).tolist(),
        "action": [[round(float(v), 7) for v in row] for row in data["action"].reshape(len(counter), -1)],
        "state": [[round(float(v), 7) for v in row] for row in data["observation", "state"].reshape(len(counter), -1)],
    }


def run_all(policy, reviewer, *, seeds=SEEDS, protocols=PROTOCOLS, steps: int = STEPS) -> dict:
    return {f"{p}/seed{s}": collect(policy, p, s, reviewer=reviewer, steps=steps) for p in protocols for s in seeds}


def _name(j: int) -> str:
    return JOINTS[j] if j < len(JOINTS) else f"a{j}"


def _fmt(row) -> str:
    return "[" + ", ".join(f"{v:+.4f}" for v in row) + "]"


def _statuses_match(want: dict, got: dict) -> bool:
    """Statuses of one decision: equal, except that after an aborted decision (final k = 0 on both
    sides) a request cancelled by the veto at 4 ("-") may have answered or not (a thread race)."""
    if want["status"] == got["status"]:
        return True
    if want["k"] == 0 and got["k"] == 0:
        return all(a == b or "-" in (a, b) for a, b in zip(want["status"], got["status"]))
    return False


def compare(name: str, want: dict, got: dict, *, atol: float = ACTION_ATOL) -> list[str]:
    """Readable differences of one run's trace from its record (empty when they match): the first
    differing decision (step, k, statuses, proposals), the first step whose action or state is off
    by more than ``atol`` (the joint, both values, both rows) and episode boundaries."""
    out = []
    if want["episode_seeds"] != got["episode_seeds"]:
        out.append(f"{name}: episode seeds {want['episode_seeds']} (recorded) != {got['episode_seeds']} (now)")
    wd, gd = want["decisions"], got["decisions"]
    for i, (a, b) in enumerate(zip(wd, gd)):
        if a["step"] != b["step"] or a["k"] != b["k"] or a["proposals"] != b["proposals"] or not _statuses_match(a, b):
            out.append(f"{name}: decision {i} differs first — recorded step {a['step']} k={a['k']} "
                       f"statuses {a['status']} proposals={a['proposals']}; now step {b['step']} k={b['k']} "
                       f"statuses {b['status']} proposals={b['proposals']} (statuses at h=4/8/12/16, "
                       f"A/R/U, - no answer)")
            break
    else:
        if len(wd) != len(gd):
            extra = wd[len(gd):] or gd[len(wd):]
            out.append(f"{name}: {len(wd)} decisions recorded, {len(gd)} now; first unmatched: {extra[0]}")
    if want["done"] != got["done"]:
        out.append(f"{name}: episodes end at steps {want['done']} (recorded) vs {got['done']} (now)")
    for key, unit in (("action", "executed action"), ("state", "observed joint state")):
        wa, ga = np.asarray(want[key], np.float64), np.asarray(got[key], np.float64)
        if wa.shape != ga.shape:
            out.append(f"{name}: {unit} shape {wa.shape} (recorded) != {ga.shape} (now)")
            continue
        diff = np.abs(wa - ga)
        bad = np.argwhere(diff > atol)
        if len(bad):
            t, j = (int(v) for v in bad[0])
            worst = np.unravel_index(int(diff.argmax()), diff.shape)
            out.append(f"{name}: {unit} differs first at step {t}, {_name(j)}: recorded {wa[t, j]:+.6f}, now "
                       f"{ga[t, j]:+.6f} (|Δ| {diff[t, j]:.2e} > atol {atol:g}); largest |Δ| {diff.max():.2e} at "
                       f"step {worst[0]} ({_name(int(worst[1]))})\n    recorded {_fmt(wa[t])}\n    now      {_fmt(ga[t])}")
    return out


def max_action_difference(a: dict, b: dict) -> float:
    return float(np.abs(np.asarray(a["action"]) - np.asarray(b["action"])).max())



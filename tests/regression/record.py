"""Re-record ``tests/regression/shipped_record.json`` (the shipped checkpoint's closed-loop behaviour).

Run on purpose, after a deliberate behaviour change (model, sampler, controller, env, reviewer)::

    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record [--reviewer-checkpoint PATH|NAME]
    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record --measure   # justify ACTION_ATOL

Default reviewer: the one shipped with ``tiny-transfer-cube``. ``--measure`` writes nothing: it runs every seed and protocol
again and prints the largest action differences that ``ACTION_ATOL`` rests on — the same run twice,
2 torch threads instead of 1 (another kernel path), in fp32 and bf16, bf16 vs fp32 closed loop and
on the first observation (open loop), and one sampler step fewer (a real change).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv=None) -> int:
    from tests.regression import shipped as S

    p = argparse.ArgumentParser(prog="python -m tests.regression.record", description=__doc__.split("\n\n")[0])
    p.add_argument("--reviewer-checkpoint", default=None,
                   help="reviewer folder or shipped policy name (default: the one shipped with tiny-transfer-cube)")
    p.add_argument("--out", default=str(S.RECORD), help=f"record file (default: {S.RECORD})")
    p.add_argument("--measure", action="store_true", help="print run-to-run and bf16/fp32 differences; write nothing")
    args = p.parse_args(argv)

    S.deterministic()
    checkpoint = args.reviewer_checkpoint or S.default_reviewer()
    reviewer = S.load_reviewer(checkpoint)
    policy = S.load_policy(bf16=S.BF16)
    t0 = time.perf_counter()
    runs = S.run_all(policy, reviewer)
    wall = time.perf_counter() - t0
    print(f"recorded {len(runs)} runs in {wall:.0f} s (reviewer {S.reviewer_label(checkpoint)})")
    for name, tr in runs.items():
        ks = [d["k"] for d in tr["decisions"]]
        print(f"  {name}: {len(tr['decisions'])} decisions, k {ks}, statuses "
              f"{[d['status'] for d in tr['decisions']]}, episodes end at {tr['done']}")
    if args.measure:
        return measure(S, policy, reviewer, runs)
    record = {
        "format": S.RECORD_FORMAT,
        "recorded_with": S.RERECORD,
        "policy": S.POLICY, "policy_fingerprints": S.policy_fingerprints(), "bf16": S.BF16,
        "reviewer": {"checkpoint": S.reviewer_label(checkpoint), "digest": S.reviewer_digest(reviewer)},
        "task": S.TASK, "cameras": list(S.CAMERAS), "image_size": S.IMAGE_SIZE, "max_steps": S.MAX_STEPS,
        "steps": S.STEPS, "seeds": list(S.SEEDS), "protocols": list(S.PROTOCOLS),
        "torch": __import__("torch").__version__,
        "runs": runs,
    }
    text = json.dumps(record, indent=1)
    # one line per step: the innermost lists of numbers (an action, a state) on one line each
    text = re.sub(r"\[\s*([-0-9.e, \n]+?)\s*\]", lambda m: "[" + re.sub(r"\s+", " ", m.group(1)) + "]", text)
    text = re.sub(r"\{[^{}\[\]]*\}", lambda m: re.sub(r"\s*\n\s*", " ", m.group(0)), text)  # a decision per line
    with open(args.out, "w") as f:
        f.write(text + "\n")
    print(f"wrote {args.out}")
    return 0


def measure(S, policy, reviewer, runs) -> int:
    """Print the differences ACTION_ATOL rests on (see its comment in shipped.py); writes nothing."""
    import torch

    policies = {S.BF16: policy, not S.BF16: S.load_policy(bf16=not S.BF16)}
    name = {True: "bf16", False: "fp32"}

    def gap(a: dict, b: dict) -> str:
        worst = max(S.max_action_difference(a[n], b[n]) for n in a)
        step0 = max(abs(x - y) for n in a for x, y in zip(a[n]["action"][0], b[n]["action"][0]))
        same = all(x["decisions"] == y["decisions"] for x, y in zip(a.values(), b.values()))
        return f"max |Δaction| {worst:.2g} (step 0: {step0:.2g}); decisions {'equal' if same else 'DIFFER'}"

    for bf16 in (S.BF16, not S.BF16):
        pol = policies[bf16]
        base = runs if bf16 == S.BF16 else S.run_all(pol, reviewer)
        print(f"{name[bf16]}: same run twice: {gap(base, S.run_all(pol, reviewer))}", flush=True)
        torch.set_num_threads(2)
        try:
            print(f"{name[bf16]}: 2 threads instead of 1: {gap(base, S.run_all(pol, reviewer))}", flush=True)
        finally:
            torch.set_num_threads(1)
        if bf16 != S.BF16:
            print(f"{name[S.BF16]} vs {name[bf16]}, closed loop: {gap(runs, base)}", flush=True)
    steps = policy.sampler.steps
    policy.sampler.steps = steps - 1
    try:
        print(f"{name[S.BF16]}: {steps - 1} sampler steps instead of {steps}: "
              f"{gap(runs, S.run_all(policy, reviewer))}", flush=True)
    finally:
        policy.sampler.steps = steps
    from pact_rl.collectors.execution import make_batched_env

    for seed in S.SEEDS:  # open loop: the same first observation and noise through both precisions
        env = make_batched_env(S.TASK, 1, history=policy.history_spec, cameras=S.CAMERAS, image_size=S.IMAGE_SIZE,
                               max_steps=S.MAX_STEPS, seed=seed)
        td = env.reset()
        env.close()
        chunks = []
        for pol in policies.values():
            pol.sampler.generator.manual_seed(seed)
            chunks.append(pol(td.clone())["vla_action", "chunk"])
        d = (chunks[0] - chunks[1]).abs()
        print(f"seed {seed}: first chunk bf16 vs fp32, open loop: max |Δ| {float(d.max()):.2g}, "
              f"mean {float(d.mean()):.2g}")
    print(f"ACTION_ATOL = {S.ACTION_ATOL:g} ({name[S.BF16]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

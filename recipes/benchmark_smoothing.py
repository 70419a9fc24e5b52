"""Chunk-boundary smoothing: jerk at replanning boundaries and success, with vs without the
``KalmanActionSmoother`` (``pact_rl.collectors.smoothing``), on the same seeds.

The proposer is the scripted expert with per-chunk drift (``ScriptedNoisyProposer`` with
``bad_prob=1``: every chunk picks up an offset that ramps in from a random step, and the next chunk
starts without it) plus small i.i.d. noise — the discontinuity a learned chunking policy shows
where one chunk ends and the next begins. Each protocol (fixed horizons, no review) runs ``--episodes``
episodes on env seeds ``seed + i`` twice: raw, and with the smoother between executor and env.
Jerk = norm of the executed stream's third difference, averaged over the steps whose stencil spans a
boundary (``boundary``) and over the others (``elsewhere``).

    MUJOCO_GL=egl python recipes/benchmark_smoothing.py [--task transfer_cube] [--episodes 8]
        [--protocols full fixed6] [--window 4] [--json out.json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def run_episode(task: str, protocol: str, seed: int, smoother_kw: dict | None, args) -> dict:
    import torch

    from pact_rl.collectors.execution import make_batched_env, make_executor
    from pact_rl.collectors.proposers import ScriptedNoisyProposer
    from pact_rl.collectors.smoothing import KalmanActionSmoother, boundary_jerk

    cams = ("top",)
    proposer = ScriptedNoisyProposer(task, cameras=cams, image_size=args.image_size, noise=args.noise,
                                     bad_prob=1.0, bad_scale=args.drift, seed=seed, max_steps=args.max_steps)
    executor = make_executor(proposer, protocol, action_dim=14)
    env = make_batched_env(task, 1, cameras=cams, image_size=args.image_size, max_steps=args.max_steps)
    if smoother_kw is not None:
        env.append_transform(KalmanActionSmoother(14, **smoother_kw))
    try:
        td0 = env.reset(list_of_kwargs=[{"seed": seed}])
        with torch.no_grad():
            td = env.rollout(args.max_steps, executor, auto_reset=False, tensordict=td0, break_when_any_done=True)
    finally:
        env.close()
    raw = td["action"][0].double().numpy()
    counter = td["counter"][0, :, 0].numpy()
    executed = raw
    if smoother_kw is not None:  # the executed stream: the same (deterministic) filter over the raw stream
        from tensordict import TensorDict

        sm = KalmanActionSmoother(14, **smoother_kw)
        sm._reset(None, TensorDict({}, batch_size=[1]))
        executed = np.stack([sm._inv_call(TensorDict({"action": torch.tensor(a[None]), "counter":
                                                      torch.tensor([[int(c)]], dtype=torch.int32)}, batch_size=[1])
                                          )["action"][0].numpy() for a, c in zip(raw, counter)])
    boundaries = counter == 1
    boundaries[0] = False
    return {"seed": seed, "success": bool(td["next", "success"][0].any()), "steps": int(len(raw)),
            **{f"jerk_{k}": v for k, v in boundary_jerk(executed, boundaries).items()}}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="transfer_cube")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--protocols", nargs="+", default=["full", "fixed6"])
    p.add_argument("--window", type=int, default=4, help="smooth the first W steps of each decision")
    p.add_argument("--process-noise", type=float, default=1e-3)
    p.add_argument("--measurement-noise", type=float, default=1e-2)
    p.add_argument("--noise", type=float, default=0.005)
    p.add_argument("--drift", type=float, default=0.05, help="std of each chunk's ramped-in offset")
    p.add_argument("--image-size", type=int, default=48)
    p.add_argument("--max-steps", type=int, default=400)
    p.add_argument("--json")
    a = p.parse_args(argv)
    from pact_rl.envs.experts.evaluate import wilson_interval

    smoother = {"window": a.window, "process_noise": a.process_noise, "measurement_noise": a.measurement_noise}
    result = {"config": vars(a), "protocols": {}}
    for protocol in a.protocols:
        for name, kw in (("raw", None), ("smoothed", smoother)):
            eps = [run_episode(a.task, protocol, a.seed + i, kw, a) for i in range(a.episodes)]
            n_ok = sum(e["success"] for e in eps)
            lo, hi = wilson_interval(n_ok, len(eps))
            agg = {"success": n_ok, "episodes": len(eps), "wilson_95": [lo, hi],
                   "jerk_boundary": float(np.nanmean([e["jerk_boundary"] for e in eps])),
                   "jerk_elsewhere": float(np.nanmean([e["jerk_elsewhere"] for e in eps]))}
            result["protocols"].setdefault(protocol, {})[name] = {"aggregate": agg, "episodes": eps}
            print(f"{a.task} {protocol:>7} {name:>8}: success {n_ok}/{len(eps)} [{lo:.0%}, {hi:.0%}]  jerk at "
                  f"boundaries {agg['jerk_boundary']:.4f}  elsewhere {agg['jerk_elsewhere']:.4f}", flush=True)
        r = result["protocols"][protocol]
        print(f"{a.task} {protocol:>7} ratio smoothed/raw jerk at boundaries: "
              f"{r['smoothed']['aggregate']['jerk_boundary'] / r['raw']['aggregate']['jerk_boundary']:.3f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()

"""How well the DAgger labels recover: execute the scripted expert's re-planned labels
(``ScriptedExpert.relabel``) from the off-plan states a policy reaches, over env seeds.

Each perturbation stands for a way a policy leaves the expert's plan:

* ``late_start``: it holds the start pose for 60 control steps;
* ``stopped_high``: its right arm's descent stops 3.5 cm above the grasp and it closes there (the
  shipped transfer_cube model's failure), control steps 40-119;
* ``cube_pushed`` (transfer_cube): the cube slides 3 cm along x at control step 30;
* ``peg_pushed``, ``socket_pushed`` (insertion): the peg, the socket slides 3 cm along y at control
  step 30;
* ``noise_<σ>``: every executed command gets N(0, σ²) on the 12 arm joints (σ in rad).

Prints, per perturbation, the successes over the seeds, the steps and the re-plans by cause; also
the time-indexed expert (``act``, no re-planning) under the same noise, for comparison.

    MUJOCO_GL=egl python recipes/relabel_recovery.py [--task transfer_cube|insertion] [--seeds 10] [--noise 0.02 0.03]
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np

from pact_rl.envs import make_dm_env, make_expert
from pact_rl.envs.experts.aloha import GRASP_LINK_Z
from pact_rl.envs.experts.base import ScriptedExpert


def late_start(t, label, env, expert, rng):
    """Hold the start pose for the first 60 control steps."""
    return expert.ee_to_joint(expert.target(0)) if t < 60 else label


def stopped_high(t, label, env, expert, rng):
    """Steps 40-119: the plan's targets with the right gripper held 3.5 cm above the grasp height."""
    if 40 <= t < 120:
        ee = expert.target(t + 1).copy()
        ee[10] = max(ee[10], GRASP_LINK_Z + 0.035)
        return expert.ee_to_joint(ee)
    return label


def cube_pushed(t, label, env, expert, rng):
    """At step 30 the cube slides 3 cm along +x."""
    if t == 30:
        env.physics.named.data.qpos["box_joint"][0] += 0.03
    return label


def peg_pushed(t, label, env, expert, rng):
    """At step 30 the peg slides 3 cm along +y (insertion)."""
    if t == 30:
        env.physics.named.data.qpos["peg_joint"][1] += 0.03
    return label


def socket_pushed(t, label, env, expert, rng):
    """At step 30 the socket slides 3 cm along +y (insertion)."""
    if t == 30:
        env.physics.named.data.qpos["socket_joint"][1] += 0.03
    return label


def arm_noise(sigma: float):
    """Every command + N(0, σ²) on the arm joints (not the grippers)."""
    def perturb(t, label, env, expert, rng):
        a = np.array(label, dtype=np.float64)
        a[np.r_[0:6, 7:13]] += rng.normal(0.0, sigma, 12)
        return a
    return perturb


PERTURBATIONS = {  # per task
    "transfer_cube": {"late_start": late_start, "stopped_high": stopped_high, "cube_pushed": cube_pushed},
    "insertion": {"late_start": late_start, "stopped_high": stopped_high, "peg_pushed": peg_pushed,
                  "socket_pushed": socket_pushed},
}


def run(task: str, seed: int, perturb=None, *, replan: bool = True, max_steps: int = 400):
    """One episode executing the expert's commands (through ``perturb``): ``(success, steps,
    replans)``. ``replan=False`` runs the time-indexed expert (``act``) instead of ``relabel``."""
    env = make_dm_env(task, cameras=(), seed=seed, max_steps=max_steps)
    expert: ScriptedExpert = make_expert(env)
    ts = env.reset()
    expert.reset()
    rng = np.random.default_rng(seed)
    t = 0
    while not ts.last():
        label = expert.relabel(t) if replan else expert.act(ts)
        if label is None:
            break
        ts = env.step(label if perturb is None else perturb(t, label, env, expert, rng))
        t += 1
    env.close()
    return bool(ts.observation["success"]), t, list(expert.replans)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="transfer_cube")
    p.add_argument("--seeds", type=int, default=10, help="env seeds 0..N-1")
    p.add_argument("--noise", type=float, nargs="*", default=[0.02, 0.03], help="arm noise σ (rad) to run")
    p.add_argument("--json", help="also write the results here")
    a = p.parse_args(argv)
    if a.task not in PERTURBATIONS:
        p.error(f"--task: one of {sorted(PERTURBATIONS)} (the tasks whose expert re-plans)")
    cases = dict(PERTURBATIONS[a.task])
    cases.update({f"noise_{s:g}": arm_noise(s) for s in a.noise})
    results = {}
    for name, perturb in cases.items():
        rows = [run(a.task, s, perturb) for s in range(a.seeds)]
        causes = collections.Counter(r for _, _, replans in rows for _, r in replans)
        res = {"successes": sum(r[0] for r in rows), "episodes": a.seeds,
               "mean_steps": float(np.mean([r[1] for r in rows])), "replans": dict(causes)}
        if name.startswith("noise_"):
            res["time_indexed_expert_successes"] = sum(run(a.task, s, perturb, replan=False)[0]
                                                       for s in range(a.seeds))
        results[name] = res
        extra = (f", time-indexed expert {res['time_indexed_expert_successes']}/{a.seeds}"
                 if "time_indexed_expert_successes" in res else "")
        print(f"{name:<14} relabelled {res['successes']}/{a.seeds}{extra}; mean steps {res['mean_steps']:.0f}; "
              f"re-plans {dict(causes)}", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"task": a.task, "seeds": a.seeds, "results": results}, f, indent=2)
    return results


if __name__ == "__main__":
    main()

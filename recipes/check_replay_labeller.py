"""Check the replay labeller against the scripted expert: how many of the expert's own prefixes
does ``ReplayReviewer`` reject, and by which criterion?

The scripted expert succeeds in every clean episode of ``transfer_cube`` and ``insertion``, so its
own commands are good proposals: a labeller (and a privileged PR oracle) that vetoes them vetoes
good proposals. Per episode (episode i: the first episode of ``make_dm_env(task, seed=seed + i)``,
the one ``pact-rl evaluate --seed`` and ``pact-rl experts`` run as episode i) the expert drives the
env; at every decision point of a policy with action stride S (env steps 0, 16·S, 32·S, ... while
the episode runs) the simulator state is saved and the expert's next 16·S env commands — the
ones it then executes — are labelled with ``ReplayReviewer.label_prefixes`` exactly as
``collectors/diagnostics.py`` labels its proposals (privileged keys ``task, variant, action_mode,
instructions, episode_seed, sim_state, step, actions, action_stride``). A chunk that the episode's
end cuts short is padded with the expert's plan (the replay stops where the episode ends).

``--noise σ`` adds N(0, σ²) to every env command before it is executed and labelled (clipped to
the action bounds; seeded by ``(seed, episode)``): the scripted proposer's noise, whose chunks
succeed under Full too (``pact-rl evaluate --proposer scripted --noise 0.02``), and whose
hand-overs press the grippers 2–9 mm into each other — the case the collision baseline is for.

``--rules`` labels the same chunks under several labeller rules, one reviewer each:

* ``hold`` — the default ``ReplayReviewer()`` (``collision_baseline="hold"``, ``drop_baseline="hold"``);
* ``start`` — ``collision_baseline="start"``, ``drop_baseline="start"``;
* ``none`` — the rule before the baselines (``collision_baseline="none"``, ``drop_baseline="start"``).

Per rule the JSON reports the prefixes labelled, the rejected ones (R or U: a failed prefix, as in
the diagnostics), their rate, and the rate per criterion — ``divergence``, ``collision arm-arm``,
``collision arm-table``, ``drop``, ``no progress`` (the U of the progress test) — overall and per
checkpoint h, how often a baseline exempted a contact or a drop (``"not counted"`` in an A's
reason), and the first ``--examples`` rejected prefixes with their reasons. The target for the
expert (σ = 0) is at most 1% of prefixes rejected.

    MUJOCO_GL=egl python recipes/check_replay_labeller.py --task transfer_cube --episodes 100 --seed 0 \\
        --json runs/labeller/transfer_cube.json [--stride 4] [--noise 0.02] [--rules hold none]

Writes ``--json`` (atomically)::

    {"format", "config": {"task", "episodes", "seed", "stride", "noise", "max_steps", "variant",
                          "action_mode", "rules"},
     "expert": {"episodes", "successes", "decisions", "steps"},
     "rules": {rule: {"labeller": {"class", "config"}, "prefixes", "rejected", "rejection_rate",
                      "criteria": {criterion: {"count", "rate"}},
                      "per_h": {"4": {"prefixes", "rejected", "rate"}, ...},
                      "exempted": {"arm-arm", "arm-table", "drop"} (prefixes whose A reason notes one),
                      "examples": [{"episode", "seed", "step", "h", "status", "blocked", "reason"}]}},
     "wall_s"}
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import Counter
from pathlib import Path

import numpy as np

FORMAT = "pact_rl.check_replay_labeller/1"
CRITERIA = ("divergence", "collision arm-arm", "collision arm-table", "drop", "no progress")
RULES = {"hold": dict(collision_baseline="hold", drop_baseline="hold"),
         "start": dict(collision_baseline="start", drop_baseline="start"),
         "none": dict(collision_baseline="none", drop_baseline="start")}
CHECKPOINTS = (4, 8, 12, 16)
EXEMPTIONS = {"arm-arm": "arm-arm contact", "arm-table": "arm-table contact", "drop": "drop at step"}  # in A reasons


def criterion(reason: str) -> str:
    """The criterion a rejected prefix's reason names (one of :data:`CRITERIA`, else ``"other"``)."""
    if reason.startswith("collision: arm-arm"):
        return "collision arm-arm"
    if reason.startswith("collision: arm-table"):
        return "collision arm-table"
    head = reason.split(":", 1)[0]
    return head if head in CRITERIA else "other"


def expert_chunks(task: str, seed: int, *, stride: int, noise: float = 0.0, max_steps: int = 400,
                  variant: str = "clean", action_mode: str = "joint", rng_key=(0, 0)):
    """The decision points of one expert episode: ``(privileged, success)`` where privileged is the
    list of dicts the labeller reads, one per decision (every ``16 * stride`` env steps)."""
    from pact_rl.envs import make_dm_env
    from pact_rl.envs.registry import make_expert

    n = 16 * stride
    env = make_dm_env(task, variant=variant, action_mode=action_mode, cameras=(), seed=seed, max_steps=max_steps)
    try:
        spec = env.action_spec()
        lo, hi = np.asarray(spec.minimum, np.float64), np.asarray(spec.maximum, np.float64)
        rng = np.random.default_rng(list(rng_key))
        ts = env.reset()
        expert = make_expert(env)
        out, t = [], 0
        while not ts.last():
            snap = env.snapshot()
            p = dict(task=task, variant=variant, action_mode=action_mode, instructions="train",
                     episode_seed=env.task.episode.episode_seed, sim_state=snap.physics_state.copy(),
                     step=snap.step_count, action_stride=stride)
            actions = []
            for _ in range(n):
                if ts.last():  # the episode ended inside the chunk: pad with the plan (never replayed past the end)
                    actions.append(expert.next_action())
                    continue
                a = expert.act(ts)
                if noise > 0:
                    a = np.clip(a + rng.normal(0.0, noise, size=a.shape), lo, hi)
                actions.append(a)
                ts = env.step(a)
                t += 1
            p["actions"] = np.asarray(actions, dtype=np.float64)
            out.append(p)
        return out, bool(ts.observation["success"]), t
    finally:
        env.close()


def _rule_summary() -> dict:
    return {"prefixes": 0, "rejected": 0, "criteria": Counter(), "per_h": {h: [0, 0] for h in CHECKPOINTS},
            "exempted": Counter(), "examples": []}


def check(task: str, *, episodes: int, seed: int = 0, stride: int = 4, noise: float = 0.0,
          max_steps: int = 400, variant: str = "clean", action_mode: str = "joint", rules=("hold",),
          examples: int = 50, progress: bool = False) -> dict:
    """Label the expert's chunks of ``episodes`` episodes under each rule (module docstring)."""
    from pact_rl.envs import TASKS
    from pact_rl.modules.reviewers import ReplayReviewer

    if task not in TASKS:
        raise ValueError(f"task: expected one of {list(TASKS)}, got {task!r}")
    for name, v, lo in (("episodes", episodes, 1), ("stride", stride, 1), ("max_steps", max_steps, 1),
                        ("seed", seed, 0), ("examples", examples, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")
    if isinstance(noise, bool) or not isinstance(noise, (int, float)) or noise < 0:
        raise ValueError(f"noise: expected a number >= 0, got {noise!r}")
    rules = list(dict.fromkeys(rules))
    bad = [r for r in rules if r not in RULES]
    if bad or not rules:
        raise ValueError(f"rules: expected some of {list(RULES)}, got {rules!r}")
    t0 = time.perf_counter()
    labellers = {r: ReplayReviewer(**RULES[r]) for r in rules}
    sums = {r: _rule_summary() for r in rules}
    successes = decisions = steps = 0
    it = range(episodes)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"{task} S={stride}", unit="ep")
    try:
        for i in it:
            chunks, success, n_steps = expert_chunks(task, seed + i, stride=stride, noise=float(noise),
                                                     max_steps=max_steps, variant=variant,
                                                     action_mode=action_mode, rng_key=(seed, i))
            successes += success
            decisions += len(chunks)
            steps += n_steps
            for p in chunks:
                for r, labeller in labellers.items():
                    s = sums[r]
                    for h, a in labeller.label_prefixes(p).items():
                        s["prefixes"] += 1
                        s["per_h"][h][0] += 1
                        if a.status == "A":
                            notes = a.reason.split("not counted:", 1)[1] if "not counted:" in a.reason else ""
                            for kind, mark in EXEMPTIONS.items():
                                s["exempted"][kind] += mark in notes
                            continue
                        s["rejected"] += 1
                        s["per_h"][h][1] += 1
                        s["criteria"][criterion(a.reason)] += 1
                        if len(s["examples"]) < examples:
                            s["examples"].append(dict(episode=i, seed=seed + i, step=int(p["step"]), h=h,
                                                      status=a.status, blocked=a.blocked, reason=a.reason))
    finally:
        for labeller in labellers.values():
            labeller.close()
    out_rules = {}
    for r, s in sums.items():
        n = s["prefixes"]
        out_rules[r] = {
            "labeller": {"class": "ReplayReviewer", "config": labellers[r].config()},
            "prefixes": n, "rejected": s["rejected"], "rejection_rate": s["rejected"] / n if n else None,
            "criteria": {c: {"count": s["criteria"].get(c, 0), "rate": s["criteria"].get(c, 0) / n if n else None}
                         for c in (*CRITERIA, *(["other"] if s["criteria"].get("other") else []))},
            "per_h": {str(h): {"prefixes": m, "rejected": k, "rate": k / m if m else None}
                      for h, (m, k) in s["per_h"].items()},
            "exempted": {k: s["exempted"].get(k, 0) for k in EXEMPTIONS},
            "examples": s["examples"]}
    return {"format": FORMAT,
            "config": dict(task=task, episodes=episodes, seed=seed, stride=stride, noise=float(noise),
                           max_steps=max_steps, variant=variant, action_mode=action_mode, rules=rules),
            "expert": {"episodes": episodes, "successes": successes, "decisions": decisions, "steps": steps},
            "rules": out_rules, "wall_s": time.perf_counter() - t0}


def table(result: dict) -> str:
    """One line per rule: the rejection rate and each criterion's count."""
    cfg = result["config"]
    e = result["expert"]
    lines = [f"{cfg['task']}: {cfg['episodes']} expert episodes from seed {cfg['seed']} ({e['successes']} successes), "
             f"S = {cfg['stride']}, noise {cfg['noise']:g}, {e['decisions']} decisions",
             f"{'rule':<6} {'prefixes':>8} {'rejected':>8} {'rate':>7}  " + "  ".join(CRITERIA) + "  exempted"]
    for r, s in result["rules"].items():
        crit = "  ".join(f"{s['criteria'][c]['count']:>{len(c)}}" for c in CRITERIA)
        ex = ", ".join(f"{k} {v}" for k, v in s["exempted"].items() if v) or "-"
        lines.append(f"{r:<6} {s['prefixes']:>8} {s['rejected']:>8} {s['rejection_rate']:>7.2%}  {crit}  {ex}")
    return "\n".join(lines)


def _write_json_atomic(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def main(argv=None) -> dict:
    from pact_rl.envs import TASKS

    p = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=TASKS)
    p.add_argument("--episodes", type=int, default=10, help="expert episodes, on env seeds seed .. seed + episodes - 1")
    p.add_argument("--seed", type=int, default=0, help="env seed of the first episode")
    p.add_argument("--stride", type=int, default=4,
                   help="S, env steps per policy step: a decision every 16*S env steps labels 16*S commands "
                        "(4, the shipped policy's)")
    p.add_argument("--noise", type=float, default=0.0,
                   help="std of Gaussian noise added to every executed expert command (the scripted proposer's "
                        "noise; 0: the expert's own commands)")
    p.add_argument("--rules", nargs="+", default=["hold"], choices=list(RULES),
                   help="labeller rules to compare on the same chunks: hold (the default ReplayReviewer), start, "
                        "none (the rule before the baselines)")
    p.add_argument("--max-steps", type=int, default=400, help="episode step limit")
    p.add_argument("--examples", type=int, default=50, help="rejected prefixes kept per rule, with their reasons")
    p.add_argument("--json", type=Path, help="write the result here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        result = check(args.task, episodes=args.episodes, seed=args.seed, stride=args.stride, noise=args.noise,
                       max_steps=args.max_steps, rules=tuple(args.rules), examples=args.examples,
                       progress=not args.quiet)
    except ValueError as e:
        p.error(str(e))
    print(table(result))
    if args.json is not None:
        _write_json_atomic(args.json, result)
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()

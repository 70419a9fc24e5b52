"""Why a trained policy fails: along the expert's path vs in closed loop.

Two measurements on one env seed:

**(a) Teacher-forced along the scripted expert.** The task's scripted expert
(``pact_rl.envs.make_expert``) drives the episode. At every decision point ``t`` (every ``every``
env steps, default the policy's ``action_stride`` S) the policy proposes a chunk from exactly the
observation the closed loop would give it: the env carries the policy's own history transform
(``policy.history_transform()``: every S-th frame), the instruction and the joint state. Its 16
commands are compared with the commands the expert actually sent at env steps
``t + S(j+1) - 1`` (``j = 0..15``; ``c_j`` is the command at the end of interval ``j``,
``pact_rl.envs.commands``), clipped at the episode's last step, beside the *copy* baseline that
predicts the current joint state for every ``j``. Errors are mean absolute errors per joint group
(``JOINT_GROUPS``: arm joints in rad, grippers in normalized units 0 closed .. 1 open), grouped by
the env's reward stage at ``t`` (``"stage"``: 0-4 for the ALOHA tasks) and by the expert's waypoint
phase at ``t`` (the segment between consecutive waypoint times of either arm, ``"t0-t1"``).

**(b) Closed loop beside the expert.** The policy runs closed loop under Full through the
project's executor (``pact_rl.collectors.execution.make_executor(policy, "full", action_stride=S)``
in ``make_batched_env``: each chunk expanded to its 16·S env commands from the last executed
command, all executed, then replan) on the same env seed; the expert's episode of (a) is the
reference (its actions do not depend on the proposals). The two envs are built one after the
other, the first closed before the second exists (a second live env froze the other's camera frames), and each trace counts
``frozen_frames``: steps where the joints moved but the camera frame did not (expected 0). Per step both traces keep each gripper's position (``("observation",
"ee_pose")``: per arm xyz + quat + gripper), the joint state, the command and the stage. Reported:

* waypoints: per arm and expert waypoint, the distance of the expert's and the policy's gripper
  to the waypoint at its time, and the policy's closest approach (distance, step);
  ``final``: the policy's last gripper position against the last waypoint and the expert's last
  position; ``max_z`` of each gripper for both (an under-lift shows here);
* stalls: runs of at least ``stall_min_steps`` steps where the policy is *still* — both the
  command change ``|u_t - u_{t-1}|`` and the joint-state change ``|q_{t+1} - q_t|`` are below
  ``stall_eps`` in every joint (max-norm; rad per step, 1e-3 rad/step = 0.05 rad/s at 50 Hz) —
  while the expert moves in the same phase: the expert's mean max-norm joint-state change over
  its steps at the policy's current stage is at least ``stall_eps`` (a stage the expert never
  reached counts as moving: the policy should be going somewhere);
* stage drops: every step where the stage decreases (``from``, ``to``), and ``lift_lost_step``:
  the first where it falls from >= 2 (the object off the table) below 2 (e.g. the cube slipped).

Writes ``<out>/diagnose_policy.json``::

    {"format", "checkpoint", "config", "policy": {cameras, image_size, horizon, action_stride},
     "precision": {"bf16", "requested", "reason", "device"}, "seed", "episode_seed", "joint_groups",
     "teacher_forced": {"every", "decisions", "expert_steps", "expert_success",
                        "overall": {"policy": {group: mae}, "copy": {...}},
                        "by_stage": {stage: {"n", "policy", "copy"}}, "by_phase": {phase: {...}},
                        "by_horizon": {"policy": {group: [16]}, "copy": {group: [16]}},
                        "records": [{"step", "stage", "phase", "policy", "copy"}]},
     "closed_loop": {"policy": {"steps", "success", "max_stage", "frozen_frames", "stages", "decisions"},
                     "expert": {"steps", "success", "max_stage", "frozen_frames", "stages"},
                     "waypoints": {arm: [{"t", "xyz", "gripper", "expert_dist", "policy_dist",
                                          "policy_closest": {"dist", "step"}}]},
                     "final": {arm: {"to_last_waypoint", "to_expert_final", "policy_xyz", "expert_xyz"}},
                     "max_z": {arm: {"policy", "expert"}},
                     "stalls": {"eps", "min_steps", "runs": [{"start", "end", "length", "stage"}],
                                "stalled_steps"},
                     "stage_drops": [{"step", "from", "to"}], "lift_lost_step"},
     "timing_s"}

``<out>/teacher_forced.png`` (policy vs copy error per joint group, by stage, by phase and over
``j``), ``<out>/closed_loop.png`` (both grippers' xyz, openings and the stage over time, policy vs
expert, waypoints as markers, stalls shaded, stage drops marked), and ``<out>/traces.npz`` (the
per-step arrays and the teacher-forced chunks, for offline checks).

    MUJOCO_GL=egl python recipes/diagnose_policy.py --checkpoint tiny-transfer-cube --seed 0 \\
        --out runs/diagnose_policy [--every 4] [--max-steps 400] [--stall-eps 1e-3] [--stall-min-steps 20]

or ``pact-rl diagnose-policy`` with the same flags. Cost: one proposal per decision of (a)
(``ceil(expert steps / every)``) and one per 16·S steps of (b).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from pact_rl.collectors.policy_diagnosis import (ARMS, JOINT_GROUPS, detect_stalls, group_errors, phase_name,
                                                 stage_drops, summarize_teacher_forced, target_indices,
                                                 waypoint_boundaries, waypoint_report)
from pact_rl.precision import add_bf16_argument, bf16_setting, resolve_bf16

FORMAT = "pact_rl.diagnose_policy/1"


# ----------------------------------------------------------------------------------------- config
@dataclass
class DiagnosePolicyConfig:
    """Fields are the CLI flags (``--stall-eps`` is ``stall_eps``). ``every``: env steps between
    teacher-forced decisions (None: the policy's ``action_stride``). ``bf16``: ``"auto"`` (bf16
    autocast only where the CPU computes it natively), ``True`` or ``False``."""

    checkpoint: str
    out: str
    task: str = "transfer_cube"
    seed: int = 0
    every: int | None = None
    max_steps: int = 400
    variant: str = "clean"
    steps: int = 10
    bf16: bool | str = "auto"
    stall_eps: float = 1e-3
    stall_min_steps: int = 20
    threads: int | None = None

    def __post_init__(self):
        from pact_rl.envs import TASKS
        from pact_rl.envs.base import VARIANTS
        from pact_rl.errors import UsageError

        for name, choices in (("task", TASKS), ("variant", VARIANTS)):
            if getattr(self, name) not in choices:
                raise UsageError(name, f"one of {', '.join(choices)}", getattr(self, name))
        self.bf16 = bf16_setting(self.bf16, field="bf16")
        for name, lo in (("seed", 0), ("max_steps", 1), ("steps", 1), ("stall_min_steps", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise UsageError(name, f"an int >= {lo}", v)
        for name in ("every", "threads"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise UsageError(name, "an int >= 1 or None", v)
        if isinstance(self.stall_eps, bool) or not isinstance(self.stall_eps, (int, float)) or not self.stall_eps > 0:
            raise ValueError(f"stall_eps: expected a positive number (rad per step), got {self.stall_eps!r}")


# ------------------------------------------------------------------------------------ builders
def make_policy(cfg: DiagnosePolicyConfig):
    """The checkpoint (a directory or a shipped name), sampling noise seeded by ``cfg.seed``; a
    joint-mode (14-D) policy."""
    from pact_rl import pretrained
    from pact_rl.modules.actor import load_policy

    root = pretrained.resolve(cfg.checkpoint)
    load = pretrained.load if pretrained.is_shipped(root) else load_policy
    policy = load(root, steps=cfg.steps, bf16=resolve_bf16(cfg.bf16, field="bf16"),
                  generator=torch.Generator().manual_seed(cfg.seed))
    if policy.action_dim != 14:
        raise ValueError(f"checkpoint: the policy at {cfg.checkpoint} outputs {policy.action_dim}-D actions; the "
                         "diagnosis compares joint-mode (14-D) commands per joint group")
    return policy


def make_env(cfg: DiagnosePolicyConfig, policy):
    """The env of (a): the policy's cameras and image size, joint mode, its history transform (as
    the closed loop's ``make_batched_env`` builds them)."""
    from torchrl.envs import TransformedEnv

    from pact_rl.envs import make_env as make_task_env

    env = make_task_env(cfg.task, variant=cfg.variant, cameras=policy.cameras,
                        image_size=policy.history_encoder.config.image_size, action_mode="joint", seed=cfg.seed,
                        max_steps=cfg.max_steps)
    return TransformedEnv(env, policy.history_transform())


class Trace:
    """Per-step arrays of one episode: ``state`` / ``ee`` / ``stage`` at observations ``0..T``,
    ``command`` ``0..T-1``."""

    def __init__(self, td):
        self.state, self.ee, self.stage, self.command = [], [], [], []
        self.success = False
        self.episode_seed = int(td["episode_seed"].item())
        self.frozen_frames, self._image = 0, None
        self.observe(td)

    def observe(self, td) -> None:
        state = td["observation", "state"].numpy().astype(np.float64)
        images = td["observation", "image"]
        image = images[next(iter(images.keys()))].clone()
        if self._image is not None and torch.equal(image, self._image) and np.abs(state - self.state[-1]).max() > 1e-3:
            self.frozen_frames += 1  # the joints moved, the camera frame did not (the frozen-camera symptom)
        self._image = image
        self.state.append(state)
        self.ee.append(td["observation", "ee_pose"].numpy().astype(np.float64))
        self.stage.append(int(td["stage"].item()))
        self.success = bool(td["success"].item())

    def arrays(self, prefix: str) -> dict:
        cmd = np.stack(self.command) if self.command else np.zeros((0, len(self.state[0])))
        return {f"{prefix}_state": np.stack(self.state), f"{prefix}_ee": np.stack(self.ee),
                f"{prefix}_stage": np.asarray(self.stage), f"{prefix}_command": cmd}

    def summary(self) -> dict:
        return {"steps": len(self.command), "success": self.success, "max_stage": max(self.stage),
                "frozen_frames": self.frozen_frames, "stages": self.stage}


def _step(env, td, command: torch.Tensor, trace: Trace):
    td["action"] = command.to(torch.float32)
    td = env.step(td)["next"]
    trace.command.append(command.numpy().astype(np.float64))
    trace.observe(td)
    return td, bool(td["done"].item())


def _propose(policy, td) -> torch.Tensor:
    return policy(td.unsqueeze(0))["vla_action", "chunk"][0].float().cpu()  # [16, 14], physical units


# ------------------------------------------------------------------------------------ the runs
def teacher_forced(env, policy, cfg: DiagnosePolicyConfig, every: int):
    """(a): the expert's episode on ``cfg.seed`` with a proposal every ``every`` steps.
    Returns ``(trace, plan, decisions)``, each decision ``{"step", "stage", "chunk", "state"}``."""
    from pact_rl.envs import make_expert

    td = env.reset(seed=cfg.seed)
    expert = make_expert(env.base_env.dm_env)
    expert.reset()
    trace, decisions = Trace(td), []
    done, t = False, 0
    while not done:
        if t % every == 0:
            decisions.append({"step": t, "stage": trace.stage[-1], "chunk": _propose(policy, td).numpy(),
                              "state": trace.state[-1]})
        td, done = _step(env, td, torch.as_tensor(expert.next_action(), dtype=torch.float32), trace)
        t += 1
    return trace, expert._plan, decisions


def closed_loop(policy, cfg: DiagnosePolicyConfig) -> tuple[Trace, int]:
    """(b): the policy under Full on ``cfg.seed`` through the project's executor
    (``make_executor(policy, "full", action_stride=S)`` in ``make_batched_env``: each chunk's
    16·S commands, interpolated from the last executed one, then replan). Returns the trace and
    the number of decisions."""
    from torchrl.envs.utils import step_mdp

    from pact_rl.collectors.execution import make_batched_env, make_executor

    S = policy.action_stride
    executor = make_executor(policy, "full", action_dim=14, action_stride=S)
    env = make_batched_env(cfg.task, 1, cameras=policy.cameras, image_size=policy.history_encoder.config.image_size,
                           variant=cfg.variant, action_mode="joint", max_steps=cfg.max_steps,
                           history=policy.history_spec, action_stride=S)
    try:
        td = env.reset(list_of_kwargs=[{"seed": cfg.seed}])
        trace, decisions, done = Trace(td[0]), 0, False
        while not done:
            executor(td)
            decisions += int(td["counter"][0]) == 1  # a new decision starts where the counter is 1
            td = env.step(td)
            trace.command.append(td["action"][0].numpy().astype(np.float64))
            trace.observe(td["next"][0])
            done = bool(td["next", "done"][0].item())
            td = step_mdp(td, keep_other=True, exclude_action=False)
    finally:
        env.close(raise_if_closed=False)
        executor.actor.close()
    return trace, decisions


def run(cfg: DiagnosePolicyConfig) -> dict:
    """Both measurements; returns the ``diagnose_policy.json`` dict (also written under ``cfg.out``)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pact_rl.collectors.evaluate import write_json_atomic

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    policy = make_policy(cfg)
    print(f"precision: {policy.precision.reason}")
    S, H = policy.action_stride, policy.horizon
    every = cfg.every or S
    env = make_env(cfg, policy)
    try:
        expert, plan, decisions = teacher_forced(env, policy, cfg, every)
    finally:
        env.close()  # before the next env is built: never two alive at once (a second live env freezes the first's camera frames)
    t_tf = time.perf_counter()
    trace, n_decisions = closed_loop(policy, cfg)
    if trace.episode_seed != expert.episode_seed:  # reset(seed=) must rebuild the same episode
        raise RuntimeError(f"env seed {cfg.seed}: the closed-loop episode (episode seed {trace.episode_seed}) is not "
                           f"the expert's ({expert.episode_seed})")
    episode_seed = expert.episode_seed
    t_cl = time.perf_counter()

    # (a) errors against the expert's commands at t + S(j+1) - 1
    cmds = np.stack(expert.command)
    bounds = waypoint_boundaries(plan)
    records, per_j = [], {s: {g: [] for g in JOINT_GROUPS} for s in ("policy", "copy")}
    for d in decisions:
        target = cmds[target_indices(d["step"], S, H, len(cmds))]
        copy = np.broadcast_to(d["state"], target.shape)
        records.append({"step": d["step"], "stage": d["stage"], "phase": phase_name(d["step"], bounds),
                        "policy": group_errors(d["chunk"], target), "copy": group_errors(copy, target)})
        for s, pred in (("policy", d["chunk"]), ("copy", copy)):
            err = np.abs(np.asarray(pred, np.float64) - target)
            for g, idx in JOINT_GROUPS.items():
                per_j[s][g].append(err[:, idx].mean(1))
    tf = {"every": every, "decisions": len(records), "expert_steps": len(cmds), "expert_success": expert.success,
          **summarize_teacher_forced(records),
          "by_horizon": {s: {g: np.mean(v, 0).tolist() for g, v in per_j[s].items()} for s in per_j},
          "records": records}

    # (b) the closed loop beside the expert
    pol = trace.arrays("policy")
    exp = expert.arrays("expert")
    waypoints, final, max_z = waypoint_report(plan, pol["policy_ee"], exp["expert_ee"])
    stalls = detect_stalls(pol["policy_command"], pol["policy_state"], pol["policy_stage"], exp["expert_state"],
                           exp["expert_stage"], cfg.stall_eps, cfg.stall_min_steps)
    drops, lost = stage_drops(trace.stage)
    cl = {"policy": {**trace.summary(), "decisions": n_decisions}, "expert": expert.summary(),
          "waypoints": waypoints, "final": final, "max_z": max_z, "stalls": stalls, "stage_drops": drops,
          "lift_lost_step": lost}

    result = {"format": FORMAT, "checkpoint": str(cfg.checkpoint), "config": asdict(cfg),
              "policy": {"cameras": list(policy.cameras), "image_size": policy.history_encoder.config.image_size,
                         "horizon": H, "action_stride": S},
              "precision": policy.precision.as_dict(),
              "seed": cfg.seed, "episode_seed": episode_seed, "joint_groups": JOINT_GROUPS,
              "teacher_forced": tf, "closed_loop": cl,
              "timing_s": {"teacher_forced": t_tf - t_start, "closed_loop": t_cl - t_tf}}
    np.savez_compressed(out / "traces.npz", **pol, **exp, tf_steps=np.array([d["step"] for d in decisions]),
                        tf_chunks=np.stack([d["chunk"] for d in decisions]), stride=S)
    plot_teacher_forced(out / "teacher_forced.png", tf)
    plot_closed_loop(out / "closed_loop.png", pol, exp, plan, cl)
    result["timing_s"]["wall"] = time.perf_counter() - t_start
    write_json_atomic(out / "diagnose_policy.json", result)
    return result


# ------------------------------------------------------------------------------------ plots
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_teacher_forced(path: Path, tf: dict) -> None:
    """Policy vs copy error per joint group: by stage, by expert phase, and over chunk index ``j``."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, len(JOINT_GROUPS), figsize=(4 * len(JOINT_GROUPS), 9), squeeze=False)
    for c, g in enumerate(JOINT_GROUPS):
        for r, key in enumerate(("by_stage", "by_phase")):
            ax, names = axes[r, c], list(tf[key])
            x = np.arange(len(names))
            for k, (src, colour) in enumerate((("policy", "tab:blue"), ("copy", "tab:gray"))):
                ax.bar(x + (k - 0.5) * 0.4, [tf[key][n][src][g] for n in names], 0.4, label=src, color=colour)
            ax.set_xticks(x, [f"{n}\n(n={tf[key][n]['n']})" for n in names], fontsize=7,
                          rotation=0 if key == "by_stage" else 45)
            ax.set_title(f"{g}: {key.replace('_', ' ')}", fontsize=9)
            ax.set_ylabel("MAE (rad; gripper: normalized)" if c == 0 else "")
        ax = axes[2, c]
        for src, colour in (("policy", "tab:blue"), ("copy", "tab:gray")):
            ax.plot(np.arange(len(tf["by_horizon"][src][g])), tf["by_horizon"][src][g], color=colour, label=src)
        ax.set_xlabel("chunk index j")
        ax.set_title(f"{g}: over j", fontsize=9)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"teacher-forced along the expert: {tf['decisions']} decisions, every {tf['every']} steps")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_closed_loop(path: Path, pol: dict, exp: dict, plan: dict, cl: dict) -> None:
    """Both grippers' xyz and opening, and the stage, over env steps: policy (solid) vs expert
    (dashed), the expert's waypoints as dots, stalls shaded, stage drops as red lines."""
    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(11, 12), sharex=True)
    for i, arm in enumerate(ARMS):
        ax = axes[i]
        for k, (axis, colour) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"))):
            ax.plot(pol["policy_ee"][:, 8 * i + k], color=colour, label=f"{axis} policy")
            ax.plot(exp["expert_ee"][:, 8 * i + k], color=colour, ls="--", alpha=0.7, label=f"{axis} expert")
            ax.plot([w.t for w in plan[arm]], [w.xyz[k] for w in plan[arm]], "o", color=colour, ms=4)
        ax.set_ylabel(f"{arm} gripper_link (m)")
        ax.legend(fontsize=7, ncol=3, loc="upper right")
    ax = axes[2]
    for i, (arm, colour) in enumerate(zip(ARMS, ("tab:purple", "tab:orange"))):
        ax.plot(pol["policy_ee"][:, 8 * i + 7], color=colour, label=f"{arm} policy")
        ax.plot(exp["expert_ee"][:, 8 * i + 7], color=colour, ls="--", alpha=0.7, label=f"{arm} expert")
    ax.set_ylabel("gripper opening (0 closed, 1 open)")
    ax.legend(fontsize=7, ncol=2)
    ax = axes[3]
    ax.step(np.arange(len(pol["policy_stage"])), pol["policy_stage"], where="post", label="policy")
    ax.step(np.arange(len(exp["expert_stage"])), exp["expert_stage"], where="post", ls="--", label="expert")
    ax.set_ylabel("stage")
    ax.set_xlabel("env step")
    ax.legend(fontsize=7)
    for a in axes:
        for r in cl["stalls"]["runs"]:
            a.axvspan(r["start"], r["end"], color="gold", alpha=0.3)
        if cl["lift_lost_step"] is not None:
            a.axvline(cl["lift_lost_step"], color="red", lw=1)
    p, e = cl["policy"], cl["expert"]
    fig.suptitle(f"closed loop (Full) vs expert: policy {p['steps']} steps, success {p['success']}, "
                 f"max stage {p['max_stage']}; expert {e['steps']} steps, success {e['success']}; "
                 f"{len(cl['stalls']['runs'])} stalls (shaded)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ------------------------------------------------------------------------------------ CLI
def print_summary(result: dict) -> None:
    tf, cl = result["teacher_forced"], result["closed_loop"]

    def row(name, e):
        return f"  {name:<12}" + "".join(f" {e['policy'][g]:>8.4f}/{e['copy'][g]:<8.4f}" for g in JOINT_GROUPS)

    print(f"teacher-forced: {tf['decisions']} decisions every {tf['every']} steps along the expert "
          f"({tf['expert_steps']} steps, success {tf['expert_success']}); MAE policy/copy:")
    print(f"  {'':<12}" + "".join(f" {g:>17}" for g in JOINT_GROUPS))
    print(row("overall", tf["overall"]))
    for k, e in tf["by_stage"].items():
        print(row(f"stage {k}", e))
    p, e = cl["policy"], cl["expert"]
    print(f"closed loop: policy {p['steps']} steps success {p['success']} max stage {p['max_stage']}; "
          f"expert {e['steps']} steps success {e['success']}")
    for arm in ARMS:
        f, z = cl["final"][arm], cl["max_z"][arm]
        print(f"  {arm}: final {f['to_last_waypoint']:.3f} m from the last waypoint, {f['to_expert_final']:.3f} m "
              f"from the expert's; max z {z['policy']:.3f} vs {z['expert']:.3f} m")
    print(f"  stalls: {[(r['start'], r['end'], r['stage']) for r in cl['stalls']['runs']]}; "
          f"lift lost at step {cl['lift_lost_step']}")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """The flags (``pact-rl diagnose-policy`` passes ``prog``): defaults in ``--help``, a bad value
    one line (``pact_rl.cli.CommandParser``)."""
    from pact_rl.cli import CommandParser, int_at_least
    from pact_rl.envs.constants import VARIANTS
    from pact_rl.envs.registry import TASKS

    p = CommandParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="policy directory (train_wam) or shipped name")
    p.add_argument("--out", required=True,
                   help="output directory (diagnose_policy.json, teacher_forced.png, closed_loop.png)")
    p.add_argument("--task", default="transfer_cube", choices=TASKS, help="the task both episodes run")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="env seed of both episodes")
    p.add_argument("--every", type=int_at_least(1), default=None,
                   help="env steps between teacher-forced decisions (default: the policy's action_stride)")
    p.add_argument("--max-steps", type=int_at_least(1), default=400, help="episode step limit of both episodes")
    p.add_argument("--variant", default="clean", choices=VARIANTS, help="the task variant of both episodes")
    p.add_argument("--steps", type=int_at_least(1), default=10, help="Euler steps of the flow sampler")
    add_bf16_argument(p)  # auto (default) | true | false; --bf16 alone = true
    p.add_argument("--stall-eps", type=float, default=1e-3, help="rad per step below which a joint is still")
    p.add_argument("--stall-min-steps", type=int_at_least(1), default=20, help="shortest stall reported (env steps)")
    p.add_argument("--threads", type=int_at_least(1), default=None,
                   help="torch CPU threads (default: torch's own choice)")
    return p


def parse_args(argv: list[str] | None = None, prog: str | None = None) -> DiagnosePolicyConfig:
    return DiagnosePolicyConfig(**vars(build_parser(prog).parse_args(argv)))


def main(argv: list[str] | None = None, prog: str | None = None) -> dict:
    cfg = parse_args(argv, prog)
    result = run(cfg)
    print_summary(result)
    out = Path(cfg.out)
    print(f"wrote {out / 'diagnose_policy.json'}, {out / 'teacher_forced.png'}, {out / 'closed_loop.png'} "
          f"({result['timing_s']['wall']:.1f} s)")
    return result


if __name__ == "__main__":
    main()

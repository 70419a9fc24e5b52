"""DAgger with the scripted expert: roll a policy out, label every state it visits with the expert's
command re-planned from that state, and write the rollouts as a LeRobot dataset to train on.

One DAgger round (Ross et al., 2011, with β = 0: the policy alone acts):

1. :func:`collect_dagger` runs ``episodes`` closed-loop episodes of a policy under the Full
   protocol (every proposal executed for its 16 policy steps, the evaluation's executor and env),
   one env seed each, and keeps each step's observation, simulator state and executed command.
2. It then labels each episode offline: a second simulator is put at each visited state in order
   and the task's scripted expert, planned from the episode's first state, answers
   :meth:`~pact_rl.envs.experts.base.ScriptedExpert.relabel` — its command there, re-planned where
   the state has left its plan (the descent stopped short of the cube, the grasp missed, the cube
   moved or dropped, an arm is off its path). On the expert's own trajectory the labels are its
   actions bit for bit. An episode whose task can no longer be done (the cube left the table) is
   cut at that state.
3. The episodes are written like a noise-injected recording (:mod:`pact_rl.data.record`):
   ``action`` is the expert's label, ``sim.action`` the policy's executed command (so
   :func:`~pact_rl.data.record.restore_frame` + :func:`~pact_rl.data.record.executed_actions`
   replay a rollout exactly), ``next.reward`` the task stage, ``sim.state`` every state.
   ``meta/pact_rl.json`` holds the env record, a ``dagger`` record (the policy, its settings, the
   seeds, successes and re-plans) and the episodes' seeds.
4. With ``plan`` (the default) each frame also holds ``plan.action``
   (:data:`~pact_rl.data.windows.PLAN_FEATURE`, float32 ``[H, d_a]``): the expert's own open-loop
   plan from that frame's state, after its re-plan there
   (:meth:`~pact_rl.envs.experts.base.ScriptedExpert.planned_commands`, IK chained step by step
   from the visited joints), at the policy's chunk pair times — row ``j`` is the command
   ``a_{t+S(j+1)-1}`` with ``S`` the policy's ``action_stride`` and ``H`` its horizon (recorded in
   the feature's ``info``: ``{"action_stride", "horizon"}``). ``action`` at frame ``t+S(j+1)-1`` is
   the expert's label at the state the *policy* reached there; ``plan.action[t][j]`` is what the
   expert itself would have commanded then, had it acted from frame ``t`` on: one coherent chunk
   per frame (``data.dagger_targets="plan"`` of ``recipes/train_wam.py`` trains on it).

Training aggregates: ``recipes/train_wam.py --root DEMOS --extra-root ROLLOUTS [--init POLICY]``
trains on the demonstrations and every rollout episode; ``recipes/dagger.py`` runs the rounds.

Seeds: the rollouts' env seeds default to 2000+ so they never meet the demonstrations (1000+),
the validation seeds (500-599) or the report seeds (0-199).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from pact_rl.data.lerobot import IMAGE_PREFIX, LeRobotWriter, check_new_dataset_dir
from pact_rl.data.record import EXECUTED_ACTION, SIM_META, recording_features
from pact_rl.data.windows import PLAN_FEATURE
from pact_rl.envs import constants as C
from pact_rl.errors import UsageError

DAGGER_FORMAT = "pact_rl.dagger/1"
DEFAULT_SEED = 2000


@dataclass
class DaggerEpisode:
    """One labelled rollout: what was kept of it and why the expert re-planned."""

    seed: int
    episode_seed: int
    success: bool
    steps: int  # control steps the policy ran
    frames: int  # frames written (fewer than steps where the labels were cut)
    cut: str | None  # why the labels stop early, or None
    replans: list[tuple[int, str]] = field(default_factory=list)


@dataclass
class DaggerReport:
    root: str
    episodes: list[DaggerEpisode]
    wall_s: float
    plan_cpu_s: float = 0.0  # CPU seconds spent on the plans (``plan.action``), all episodes

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    @property
    def frames(self) -> int:
        return sum(e.frames for e in self.episodes)


def rollout_policy(policy, env, seed: int, max_steps: int):
    """One Full-protocol episode of ``policy`` in ``env`` (``make_batched_env(task, 1, ...)`` with
    the policy's history and stride) from the first episode of env seed ``seed``: the rollout
    TensorDict ``[T]`` (observation, ``("sim", "state")`` and the executed ``"action"`` per step)."""
    from pact_rl.collectors.execution import make_executor

    executor = make_executor(policy, "full", action_dim=env.action_spec.shape[-1])
    try:
        td = env.reset(list_of_kwargs=[{"seed": int(seed)}])
        roll = env.rollout(max_steps, executor, auto_reset=False, tensordict=td, break_when_any_done=True)
    finally:
        executor.actor.close()
    return roll[0]


def label_rollout(dm_env, sim_states: np.ndarray, episode_seed: int, *,
                  plan: tuple[int, int] | None = None) -> tuple:
    """The expert's labels of one rollout: ``(labels [n, d_a], cut reason or None, replans)``.

    ``dm_env`` is a raw env of the rollout's task and env seed, not yet reset; ``sim_states`` the
    rollout's MuJoCo integration states, one per step. ``n`` < ``len(sim_states)`` where the task
    could no longer be done (the reason says why).

    ``plan=(S, H)``: also the expert's open-loop plan at each labelled frame, after its
    ``relabel(t)`` there: ``planned_commands(t, S * H)`` at rows ``S-1, 2S-1, ..., HS-1`` (the
    commands ``a_{t+S(j+1)-1}`` of the window's pairs), float64 ``[n, H, d_a]``, and the CPU seconds
    those plans took, as a fourth and a fifth item."""
    from pact_rl.envs import make_expert

    dm_env.reset()
    if dm_env.task.episode.episode_seed != episode_seed:
        raise RuntimeError(f"label_rollout: the labelling env rebuilt episode_seed "
                           f"{dm_env.task.episode.episode_seed}, the rollout ran {episode_seed}")
    dm_env._set_physics_state(sim_states[0])
    expert = make_expert(dm_env)
    expert.reset()  # the plan from the episode's first state, as the demonstrations had it
    if plan is not None:
        stride, horizon = (int(v) for v in plan)
        if stride < 1 or horizon < 1:
            raise ValueError(f"label_rollout: plan must be (action_stride >= 1, horizon >= 1), got {plan!r}")
        pair_rows = stride * np.arange(1, horizon + 1) - 1
    labels, plans, cut, plan_cpu_s = [], [], None, 0.0
    for t, state in enumerate(sim_states):
        dm_env._set_physics_state(state)
        label = expert.relabel(t)
        if label is None:
            cut = f"step {t}: the task can no longer be done from here"
            break
        labels.append(np.asarray(label, dtype=np.float64))
        if plan is not None:
            c0 = time.process_time()
            plans.append(expert.planned_commands(t, stride * horizon)[pair_rows])
            plan_cpu_s += time.process_time() - c0
    d_a = dm_env.action_spec().shape[0]
    out = np.asarray(labels, dtype=np.float64).reshape(-1, d_a), cut, list(expert.replans)
    if plan is None:
        return out
    return (*out, np.asarray(plans, dtype=np.float64).reshape(-1, horizon, d_a), plan_cpu_s)


def collect_dagger(policy, *, task: str, out: str | Path, episodes: int, seed: int = DEFAULT_SEED,
                   max_steps: int = 400, variant: str = "clean", steps: int = 10, bf16=False,
                   noise_seed: int = 0, progress: bool = False, plan: bool = True) -> DaggerReport:
    """Roll ``policy`` out on ``episodes`` env seeds ``seed, seed+1, ...`` and write the rollouts,
    labelled by the task's scripted expert, as a LeRobot dataset at ``out`` (module docstring).

    ``policy``: a checkpoint directory or shipped name (``load_policy``), loaded with ``steps``
    Euler steps and ``bf16``; its initial noise is seeded from ``noise_seed`` (and recorded).
    Checked first (``UsageError`` naming the argument): ``episodes`` >= 1, ``max_steps`` >= 1,
    ``seed`` >= 0, ``out`` new or empty. Every episode is written, successes and failures alike.
    ``plan``: also write the expert's open-loop plan from every labelled frame (``plan.action``,
    module docstring, step 4), at the policy's ``action_stride`` and horizon; the CPU time it takes
    is ``DaggerReport.plan_cpu_s``.
    """
    from pact_rl.collectors.execution import make_batched_env
    from pact_rl.envs import make_dm_env
    from pact_rl.modules.actor import load_policy

    for name, value, low in (("episodes", episodes, 1), ("max_steps", max_steps, 1), ("seed", seed, 0),
                             ("noise_seed", noise_seed, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise UsageError(name, f"an integer >= {low}", value)
    if not isinstance(plan, bool):
        raise UsageError("plan", "True or False", plan)
    check_new_dataset_dir(out, field="out")
    gen = torch.Generator().manual_seed(int(noise_seed))
    model = load_policy(policy, steps=steps, bf16=bf16, generator=gen)
    model.previews = False  # the rollouts keep no previews (the same chunks, without the decoder's cost)
    cameras = tuple(model.cameras)
    size = model.history_encoder.config.image_size
    env_kw = dict(variant=variant, cameras=cameras, image_size=size, action_mode="joint")
    env = make_batched_env(task, 1, history=model.history_spec, action_stride=model.action_stride,
                           max_steps=max_steps, **env_kw)
    label_env = make_dm_env(task, variant=variant, cameras=(), action_mode="joint", max_steps=max_steps)
    sim_dim = len(label_env._get_physics_state())
    probe = make_dm_env(task, **env_kw)
    features = recording_features(probe, cameras, "joint", sim_dim, executed=True)
    probe.close()
    plan_layout = None
    if plan:
        plan_layout = {"action_stride": int(model.action_stride), "horizon": int(model.horizon)}
        d_a = features["action"]["shape"][0]
        features[PLAN_FEATURE] = {"dtype": "float32", "shape": [plan_layout["horizon"], d_a], "names": None,
                                  "info": dict(plan_layout)}
    writer = LeRobotWriter(out, fps=C.FPS, features=features, robot_type="aloha_viperx_bimanual_sim")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="ep", desc=f"dagger {task}")
    t0 = time.perf_counter()
    done: list[DaggerEpisode] = []
    records = []
    plan_cpu_s = 0.0
    try:
        for i in range(episodes):
            s = seed + i
            roll = rollout_policy(model, env, s, max_steps)
            episode_seed = int(roll["episode_seed"][0].item())
            sim_states = roll["sim", "state"].numpy().astype(np.float64)
            label_env.task._random = np.random.RandomState(s)
            if plan_layout is None:
                labels, cut, replans = label_rollout(label_env, sim_states, episode_seed)
            else:
                labels, cut, replans, plans, cpu_s = label_rollout(
                    label_env, sim_states, episode_seed, plan=(plan_layout["action_stride"], plan_layout["horizon"]))
                plan_cpu_s += cpu_s
            n = len(labels)
            success = bool(roll["next", "success"][-1].item())
            ep = DaggerEpisode(seed=s, episode_seed=episode_seed, success=success, steps=len(roll), frames=n,
                               cut=cut, replans=replans)
            done.append(ep)
            if n > 0:
                stage = roll["next", "stage"][:n, 0].numpy().astype(np.float32)
                columns = {
                    "observation.state": roll["observation", "state"][:n].numpy(),
                    "action": labels,
                    EXECUTED_ACTION: roll["action"][:n].numpy().astype(np.float64),
                    "next.reward": stage,
                    "next.done": np.arange(n) == n - 1,
                    "next.success": roll["next", "success"][:n, 0].numpy(),
                    "sim.state": sim_states[:n],
                }
                if plan_layout is not None:
                    columns[PLAN_FEATURE] = plans
                videos = {IMAGE_PREFIX + c: roll["observation", "image", c][:n].permute(0, 2, 3, 1).numpy()
                          for c in cameras}
                idx = writer.add_episode(columns, videos, str(roll["language_instruction"][0]))
                records.append({"episode_index": idx, "seed": s, "episode_seed": episode_seed})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{sum(e.success for e in done)}/{len(done)}",
                                replans=sum(len(e.replans) for e in done))
    finally:
        if bar is not None:
            bar.close()
        env.close(raise_if_closed=False)
        label_env.close()
        root = writer.finalize()
        meta = {"env": {"task": task, **{k: list(v) if isinstance(v, tuple) else v for k, v in env_kw.items()}},
                "dagger": {"format": DAGGER_FORMAT, "policy": str(policy), "steps": steps, "bf16": bf16,
                           "noise_seed": noise_seed, "protocol": "full", "max_steps": max_steps,
                           "beta": 0.0, "seed": seed,
                           "plan": None if plan_layout is None else {"feature": PLAN_FEATURE, **plan_layout},
                           "episodes": [asdict(e) for e in done]},
                "episodes": records}
        (root / SIM_META).write_text(json.dumps(meta, indent=2))
    return DaggerReport(root=str(root), episodes=done, wall_s=time.perf_counter() - t0, plan_cpu_s=plan_cpu_s)


# Re-plans that only re-time or re-route an arm the policy moved along another path or at another
# pace; the others say what went wrong with the task (the grasp, the cube, the hand-over).
TRACKING_CAUSES = ("off its path", "is held already")


def is_task_cause(reason: str) -> bool:
    """Whether a re-plan's reason names a task event (a missed descent or grasp, a moved or dropped
    object, a hand-over closed on nothing) rather than a tracking one (:data:`TRACKING_CAUSES`)."""
    return not any(c in reason for c in TRACKING_CAUSES)


def replan_summary(record: dict) -> dict:
    """Where a policy's rollouts left the expert's plan, from a ``dagger`` record (a dataset's
    ``meta/pact_rl.json``): ``{"episodes", "successes", "replans": {cause: n}, "failures_by_cause":
    {first task cause: n}, "successes_by_cause": {...}}``, episodes grouped by their first task-level
    re-plan (:func:`is_task_cause`; ``"none"`` where the expert only re-timed the arms). The first
    task-level re-plan of a failure is the phase where it first went wrong."""
    from collections import Counter

    eps = record.get("episodes") or []
    replans = Counter(reason for e in eps for _, reason in e.get("replans") or [])
    by = {True: Counter(), False: Counter()}
    for e in eps:
        by[bool(e.get("success"))][next((r for _, r in e.get("replans") or [] if is_task_cause(r)), "none")] += 1

    def ranked(d):
        return dict(sorted(d.items(), key=lambda kv: (-kv[1], kv[0])))

    return {"episodes": len(eps), "successes": sum(bool(e.get("success")) for e in eps),
            "replans": ranked(replans), "failures_by_cause": ranked(by[False]),
            "successes_by_cause": ranked(by[True])}

"""The measures of ``pact-rl diagnose-policy`` (``recipes/diagnose_policy.py``): a
policy's chunks against the scripted expert's commands along the expert's path, and a closed-loop
trace against the expert's (waypoints, stalls, stage drops). Pure functions of arrays; the recipe
runs the episodes and states the conventions in its docstring.

Layouts: joint-mode commands and states ``[..., 14]`` (``pact_rl.envs.constants.JOINT_NAMES``: per
arm 6 joints in rad, then the gripper normalized 0 closed .. 1 open); ``("observation", "ee_pose")``
``[..., 16]``: per arm xyz (m), quaternion w-x-y-z, gripper; a trace of ``T`` steps has ``T + 1``
observations (states, poses, stages) and ``T`` commands.
"""

from __future__ import annotations

import numpy as np

__all__ = ["JOINT_GROUPS", "ARMS", "target_indices", "group_errors", "waypoint_boundaries", "phase_name",
           "summarize_teacher_forced", "motion", "expert_moving_by_stage", "find_stalls", "detect_stalls",
           "stage_drops", "waypoint_report"]

# joint-mode layout (pact_rl.envs.constants.JOINT_NAMES): per arm 6 joints then the gripper
JOINT_GROUPS = {"left_arm": list(range(0, 6)), "left_gripper": [6],
                "right_arm": list(range(7, 13)), "right_gripper": [13]}
ARMS = ("left", "right")  # ee_pose: arm i at [8i, 8i + 8) = xyz, quat (w-x-y-z), gripper


# ---------------------------------------------------------------- along the expert's path
def target_indices(t: int, stride: int, horizon: int, length: int) -> np.ndarray:
    """Env steps of the expert commands chunk index ``j`` stands for at decision ``t``:
    ``t + S(j+1) - 1``, clipped to the episode's last command ``length - 1``."""
    return np.minimum(t + stride * (np.arange(horizon) + 1) - 1, length - 1)


def group_errors(pred: np.ndarray, target: np.ndarray) -> dict:
    """Mean absolute error ``{group: float}`` of ``[H, 14]`` commands, over ``j`` and the group's joints."""
    err = np.abs(np.asarray(pred, np.float64) - np.asarray(target, np.float64))
    return {g: float(err[:, idx].mean()) for g, idx in JOINT_GROUPS.items()}


def waypoint_boundaries(plan: dict) -> list[int]:
    """The sorted waypoint times of both arms (the phase boundaries)."""
    return sorted({int(w.t) for traj in plan.values() for w in traj})


def phase_name(t: int, bounds: list[int]) -> str:
    """The expert phase of control step ``t``: ``"a-b"`` with ``a <= t < b`` consecutive waypoint
    times (``"b+"`` after the last waypoint)."""
    for a, b in zip(bounds[:-1], bounds[1:]):
        if a <= t < b:
            return f"{a}-{b}"
    return f"{bounds[-1]}+"


def _mean_groups(rows: list[dict]) -> dict:
    return {g: float(np.mean([r[g] for r in rows])) if rows else None for g in JOINT_GROUPS}


def summarize_teacher_forced(records: list[dict]) -> dict:
    """``overall`` / ``by_stage`` / ``by_phase`` means of the per-decision group errors (each
    decision weighs the same)."""
    out = {"overall": {s: _mean_groups([r[s] for r in records]) for s in ("policy", "copy")}}
    for key, name in (("stage", "by_stage"), ("phase", "by_phase")):
        groups = {}
        for r in records:
            groups.setdefault(str(r[key]), []).append(r)
        out[name] = {k: {"n": len(v), **{s: _mean_groups([r[s] for r in v]) for s in ("policy", "copy")}}
                     for k, v in groups.items()}
    return out


# ---------------------------------------------------------------- closed loop beside the expert
def motion(commands: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step ``t`` of a trace with ``commands [T, A]`` and ``states [T+1, A]`` (the state before
    each command and after the last): ``|u_t - u_{t-1}|`` (``u_{-1} = q_0``) and
    ``|q_{t+1} - q_t|``, max-norms over the joints, ``[T]`` each."""
    commands, states = np.asarray(commands, np.float64), np.asarray(states, np.float64)
    prev = np.concatenate([states[:1], commands[:-1]])
    return np.abs(commands - prev).max(-1), np.abs(np.diff(states, axis=0)).max(-1)


def expert_moving_by_stage(states: np.ndarray, stages: np.ndarray, eps: float) -> dict[int, bool]:
    """``{stage: moving}``: whether the expert's mean max-norm joint-state change per step over its
    steps at that stage (the stage before the step) is at least ``eps``."""
    speed = np.abs(np.diff(np.asarray(states, np.float64), axis=0)).max(-1)
    stages = np.asarray(stages)[: len(speed)]
    return {int(s): bool(speed[stages == s].mean() >= eps) for s in np.unique(stages)}


def find_stalls(still: np.ndarray, expert_moves: np.ndarray, min_steps: int) -> list[dict]:
    """Runs ``[start, end)`` of at least ``min_steps`` consecutive steps where ``still`` and
    ``expert_moves`` are both True."""
    flag = np.asarray(still, bool) & np.asarray(expert_moves, bool)
    runs, start = [], None
    for t, f in enumerate([*flag, False]):
        if f and start is None:
            start = t
        elif not f and start is not None:
            if t - start >= min_steps:
                runs.append({"start": start, "end": t, "length": t - start})
            start = None
    return runs


def detect_stalls(commands, states, stages, expert_states, expert_stages, eps: float, min_steps: int) -> dict:
    """Stall runs of a policy trace beside the expert's (module docstring); ``stage`` of a run is
    the policy's stage at its start."""
    cmd_move, state_move = motion(commands, states)
    still = (cmd_move < eps) & (state_move < eps)
    moving = expert_moving_by_stage(expert_states, expert_stages, eps)
    stages = np.asarray(stages)[: len(still)]
    expert_moves = np.array([moving.get(int(s), True) for s in stages], bool)
    runs = find_stalls(still, expert_moves, min_steps)
    for r in runs:
        r["stage"] = int(stages[r["start"]])
    return {"eps": eps, "min_steps": min_steps, "runs": runs, "stalled_steps": int(sum(r["length"] for r in runs)),
            "expert_moving_by_stage": {str(k): v for k, v in moving.items()}}


def stage_drops(stages, persist: int = 10) -> tuple[list[dict], int | None]:
    """Every step where the stage decreases (``{"step", "from", "to"}``; ``step`` indexes
    ``stages``), and the first step where it falls from >= 2 below 2 and stays below 2 for
    ``persist`` steps (or to the end of the trace): the cube slipped, not a one-step contact
    flicker of the stage signal (None if never)."""
    s = [int(x) for x in stages]
    drops = [{"step": t, "from": s[t - 1], "to": s[t]} for t in range(1, len(s)) if s[t] < s[t - 1]]
    lost = next((d["step"] for d in drops if d["from"] >= 2 > d["to"]
                 and all(x < 2 for x in s[d["step"]:d["step"] + persist])), None)
    return drops, lost


def waypoint_report(plan: dict, policy_ee: np.ndarray, expert_ee: np.ndarray) -> tuple[dict, dict, dict]:
    """``(waypoints, final, max_z)`` of two ``ee_pose`` traces ``[T+1, 16]`` against the expert's
    waypoints (module docstring); a waypoint later than a trace's end is compared with its last step."""
    waypoints, final, max_z = {}, {}, {}
    for i, arm in enumerate(ARMS):
        p, e = policy_ee[:, 8 * i: 8 * i + 3], expert_ee[:, 8 * i: 8 * i + 3]
        rows = []
        for w in plan[arm]:
            xyz = np.asarray(w.xyz, np.float64)
            d = np.linalg.norm(p - xyz, axis=1)
            rows.append({"t": int(w.t), "xyz": xyz.tolist(), "gripper": float(w.gripper),
                         "expert_dist": float(np.linalg.norm(e[min(w.t, len(e) - 1)] - xyz)),
                         "policy_dist": float(d[min(w.t, len(d) - 1)]),
                         "policy_closest": {"dist": float(d.min()), "step": int(d.argmin())}})
        waypoints[arm] = rows
        last = np.asarray(plan[arm][-1].xyz, np.float64)
        final[arm] = {"to_last_waypoint": float(np.linalg.norm(p[-1] - last)),
                      "to_expert_final": float(np.linalg.norm(p[-1] - e[-1])),
                      "policy_xyz": p[-1].tolist(), "expert_xyz": e[-1].tolist()}
        max_z[arm] = {"policy": float(p[:, 2].max()), "expert": float(e[:, 2].max())}
    return waypoints, final, max_z

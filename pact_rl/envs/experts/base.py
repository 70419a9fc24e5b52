"""Scripted experts: end-effector waypoint plans, executed in either action mode.

An expert reads the episode's privileged state once at the first time step (object poses from the
simulator), plans a piecewise-linear end-effector trajectory per arm (position lerp, quaternion
slerp, gripper lerp) over control steps, and then emits one action per step:

* ``ee`` mode: the interpolated pose targets themselves (16-D);
* ``joint`` mode: the same targets through the env's own IK (``BimanualIK``), started from the
  current joint positions — the joint-space expert therefore follows the same plan as the ee one.

A subclass implements ``plan(env) -> {"left": [Waypoint...], "right": [Waypoint...]}``.

DAgger labels (``relabel``): the expert's command at a state someone else's policy reached. The
expert starts from the episode's first state as always, is then shown the visited states in order
(the simulator put at each one), and at each asks ``replan(t)`` whether its plan still applies —
an arm far from where the plan has it, a grasp that missed, an object that moved or dropped. A
task's expert that can re-plan returns a new plan from the current state there (its remaining
phases, their nominal times kept where they can still be met, shifted where not); the label is the
plan's target at the next control step through IK from the current joints, exactly as ``act``.
On the expert's own trajectory nothing triggers, so the labels are its actions bit for bit.
``planned_commands(t, n)`` gives, after ``relabel(t)``, the plan's next ``n`` commands from that
state open loop (IK chained from the current joints, the simulator untouched): the coherent chunk
the expert itself would command from there, where the labels of the states a policy visits next
each come from the plan in force there (after later re-plans, another one).
Quaternion helpers below express orientations as world-frame rotations applied to the start pose.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import mujoco
import numpy as np

from pact_rl.envs import constants as C


@dataclass(frozen=True)
class Waypoint:
    t: int  # control step at which the arm reaches this waypoint
    xyz: np.ndarray
    quat: np.ndarray  # w-x-y-z, gripper_link orientation in the world frame
    gripper: float  # normalized, 0 closed .. 1 open


def quat_mul(a, b) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def axis_angle(axis, degrees: float) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_axisAngle2Quat(out, np.asarray(axis, float), np.deg2rad(degrees))
    return out


def slerp(q0, q1, u: float) -> np.ndarray:
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(dot)
    return (np.sin((1 - u) * th) * q0 + np.sin(u * th) * q1) / np.sin(th)


def interpolate(traj: list[Waypoint], t: int) -> tuple[np.ndarray, np.ndarray, float]:
    if t <= traj[0].t:
        w = traj[0]
        return w.xyz, w.quat, w.gripper
    for a, b in zip(traj[:-1], traj[1:]):
        if t <= b.t:
            u = (t - a.t) / max(b.t - a.t, 1)
            return (a.xyz + u * (b.xyz - a.xyz), slerp(a.quat, b.quat, u),
                    a.gripper + u * (b.gripper - a.gripper))
    w = traj[-1]
    return w.xyz, w.quat, w.gripper


class ScriptedExpert(abc.ABC):
    """Base class; ``expert(env)`` is bound to one ``BimanualEnvironment``.

    Examples:
        >>> from pact_rl.envs import make_dm_env, make_expert
        >>> env = make_dm_env("transfer_cube", action_mode="ee", cameras=("top",), image_size=32, seed=0)
        >>> expert = make_expert(env)
        >>> ts = env.reset()
        >>> while not ts.last():
        ...     ts = env.step(expert.act(ts))
        >>> bool(ts.observation["success"]), ts.reward   # the task's stage is the raw env's reward
        (True, 4.0)
    """

    def __init__(self, env):
        self.env = env
        self.task = env.task
        self._plan = None
        self._t = 0
        self.replans: list[tuple[int, str]] = []  # (control step, reason) of each relabel re-plan

    @abc.abstractmethod
    def plan(self, env) -> dict[str, list[Waypoint]]:
        """Waypoints per arm (``"left"``, ``"right"``) from the episode's first state."""

    def start_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Gripper-link pose of ``side`` in the current state (position, quaternion)."""
        ee = self.task.ee_pose(self.env.physics)
        i = C.SIDES.index(side) * 8
        return ee[i: i + 3].copy(), ee[i + 3: i + 7].copy()

    def reset(self) -> None:
        """Plan from the current (first) state of the episode."""
        self._plan = self.plan(self.env)
        self._t = 0
        self.replans = []

    # ------------------------------------------------------------------ DAgger labels
    def replan(self, t: int) -> tuple[dict[str, list[Waypoint]], str] | None:
        """``(plan, reason)``: a new plan from the env's current state at control step ``t``, where
        the current plan no longer applies (``plan`` ``None``: the task cannot be done from here);
        ``None`` keeps the current plan. Experts that cannot re-plan raise ``NotImplementedError``."""
        raise NotImplementedError(f"{type(self).__name__} (task {self.task.name!r}) cannot re-plan from "
                                  "off-plan states, so it cannot label DAgger rollouts")

    def relabel(self, t: int) -> np.ndarray | None:
        """The expert's command at control step ``t`` from the env's current state (a DAgger label).

        Call ``reset()`` with the env at the episode's first state, then ``relabel(0)``,
        ``relabel(1)``, ... with the env put at each visited state in turn (the states of one
        rollout, in order). Returns the command in the env's action mode, or ``None`` where the
        task can no longer be done from this state (e.g. the object left the table), so the rollout
        should be cut there. Every re-plan is appended to ``replans``."""
        if self._plan is None:
            raise RuntimeError("relabel: call reset() at the episode's first state first")
        new = self.replan(t)
        if new is not None:
            plan, reason = new
            if plan is None:
                return None
            self._plan = plan
            self.replans.append((int(t), reason))
        self._t = t
        return self.next_action()

    def target(self, t: int) -> np.ndarray:
        """The planned end-effector action (16-D ee layout) at control step ``t``."""
        out = np.empty(C.EE_ACTION_DIM)
        for side, name in enumerate(C.SIDES):
            xyz, quat, g = interpolate(self._plan[name], t)
            out[side * 8: side * 8 + 3] = xyz
            out[side * 8 + 3: side * 8 + 7] = quat
            out[side * 8 + 7] = g
        return out

    def act(self, timestep) -> np.ndarray:
        """The next action in the env's action mode (plans on the episode's first step)."""
        if timestep.first() or self._plan is None:
            self.reset()
        return self.next_action()

    def next_action(self) -> np.ndarray:
        """The next action of the current plan (call ``reset()`` after each env reset)."""
        ee = self.target(self._t + 1)
        self._t += 1
        if self.task.action_mode == "ee":
            return ee
        return self.ee_to_joint(ee)

    def ee_to_joint(self, ee: np.ndarray) -> np.ndarray:
        qpos = self.env.physics.data.qpos.copy()
        out = np.empty(C.JOINT_ACTION_DIM)
        for side, name in enumerate(C.SIDES):
            a = ee[side * 8: side * 8 + 8]
            out[side * 7: side * 7 + 6] = self.task._ik.solve(qpos, name, a[:3], a[3:7])
            out[side * 7 + 6] = a[7]
        return out

    def planned_commands(self, t: int, n: int) -> np.ndarray:
        """The current plan's next ``n`` commands from the env's state at control step ``t``,
        open loop and without stepping the env: ``[n, d_a]``, row ``k`` the command ``a_{t+k}``.

        Row ``k`` is the plan's target at step ``t+1+k`` (as ``relabel(t)`` / ``act`` emit
        ``target(t+1)`` at step ``t``); in joint mode through the env's IK, chained: row 0 from the
        current joints — bit for bit the command ``relabel(t)`` just returned — and row ``k`` from
        row ``k-1``'s solution (the joints the commands would take the arms to). The simulator is
        not touched (the IK runs on its own scratch data) and the plan is not changed: call it
        after ``relabel(t)``, whose re-plan (if any) it follows; later re-plans it cannot know.
        On the expert's own trajectory the rows equal its future commands to the IK's tolerance,
        not bit for bit (those are solved from the joints the simulator actually reached)."""
        if self._plan is None:
            raise RuntimeError("planned_commands: call reset() (or relabel/act) first")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"planned_commands: n must be an int >= 1, got {n!r}")
        ee = np.stack([self.target(t + 1 + k) for k in range(n)])
        if self.task.action_mode == "ee":
            return ee
        ik = self.task._ik
        qpos = self.env.physics.data.qpos.copy()
        out = np.empty((n, C.JOINT_ACTION_DIM))
        for k in range(n):
            for side, name in enumerate(C.SIDES):  # both arms from the same joints, as ee_to_joint
                a = ee[k, side * 8: side * 8 + 8]
                out[k, side * 7: side * 7 + 6] = ik.solve(qpos, name, a[:3], a[3:7])
                out[k, side * 7 + 6] = a[7]
            for side, name in enumerate(C.SIDES):  # the next step's IK starts where this one ended
                qpos[ik._qadr[name]] = out[k, side * 7: side * 7 + 6]
        return out

    @property
    def horizon(self) -> int:
        """Last waypoint time of the plan (the expert holds still afterwards)."""
        return max(traj[-1].t for traj in self._plan.values())

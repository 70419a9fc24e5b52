"""Scripted experts of the two ALOHA tasks: ``transfer_cube`` and ``insertion``.

Both experts read the objects' table positions once, on the first time step, and plan gripper_link
waypoints in the world frame (metres, w-x-y-z quaternions, normalized gripper 0 closed .. 1 open)
at control steps of 50 Hz; ``ScriptedExpert`` interpolates them and emits ee targets or, through
the env's IK, joint targets. The plans are deterministic functions of the initial object positions.

Grasps from the table are made from straight above: the gripper points down and stops with its
fingertips ``GRASP_TIP_HEIGHT`` above the table top (z = 0), so the short objects (cube 4 cm, peg
2 cm, socket 4.4 cm tall) are pinched by the last centimetres of the fingers. The fingertips lie
``FINGER_REACH`` along the gripper's local x axis from the gripper_link origin (measured on the
finger meshes); the fingers pinch along the gripper's local y axis.

The episode ends as soon as the task reaches its last stage, so each plan stops at the action that
achieves it (the left fingers closing on the lifted cube; the peg reaching the socket's pin).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from pact_rl.envs.base import TABLE_X, TABLE_Y
from pact_rl.envs.experts.base import ScriptedExpert, Waypoint, axis_angle, quat_mul

FINGER_REACH = 0.154  # m, gripper_link origin → fingertips along the gripper's local x
GRASP_TIP_HEIGHT = 0.004  # m, fingertips above the table top when grasping from above
GRASP_LINK_Z = GRASP_TIP_HEIGHT + FINGER_REACH  # gripper_link height of a grasp from above
OPEN, CLOSED = 1.0, 0.0  # normalized gripper targets (CLOSED squeezes whatever is held)

# Level orientations (w-x-y-z): the left gripper points +x, the right one -x (the arms' start
# headings); both pinch along world y.
LEFT_LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
RIGHT_LEVEL = axis_angle([0, 0, 1], 180)


def pointing_down(side: str, yaw: float = 0.0) -> np.ndarray:
    """Orientation pointing the gripper of ``side`` straight down, turned ``yaw`` degrees about
    world z afterwards (yaw 0: the fingers pinch along world y)."""
    level = LEFT_LEVEL if side == "left" else RIGHT_LEVEL
    down = quat_mul(axis_angle([0, 1, 0], 90 if side == "left" else -90), level)
    return quat_mul(axis_angle([0, 0, 1], yaw), down)


def top_down_grasp(grasp: np.ndarray, quat: np.ndarray, t: tuple[int, int, int, int]) -> list[Waypoint]:
    """Hover 8 cm over ``grasp``, descend, close, settle: waypoints at the four times ``t``."""
    return [
        Waypoint(t[0], grasp + [0, 0, 0.08], quat, OPEN),
        Waypoint(t[1], grasp, quat, OPEN),
        Waypoint(t[2], grasp, quat, CLOSED),
        Waypoint(t[3], grasp, quat, CLOSED),
    ]


def table_xy(env, body: str) -> np.ndarray:
    """(x, y) of a prop lying on the table (the props are dropped straight down at reset)."""
    return env.physics.named.data.xpos[body][:2].copy()


def quat_angle(a, b) -> float:
    """Angle (rad) of the rotation between two unit quaternions."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(a, b)))))


def steps_for(dist: float, speed: float, minimum: int) -> int:
    """Control steps to cover ``dist`` at ``speed`` per step, at least ``minimum``."""
    return max(int(math.ceil(dist / speed)), minimum)


class TransferCubeExpert(ScriptedExpert):
    """Right arm picks the cube, lifts it to ``MEET`` and the left arm grasps it there.

    Phases (control steps):

    * right, 0-50: over the cube, pointing down, turned 90° so its fingers pinch the cube's ±x
      faces (this leaves the ±y faces free for the left arm); 50-80: down to the grasp;
      80-105: close and settle; 105-140: straight up to the hand-over height; 140-175: carry the
      cube centre to ``MEET``.
    * left, 0-100: wait ``LEFT_STANDOFF`` short of its grasp on the -x side, level (pointing +x,
      pinching along y), open — far enough out that the right gripper's bar, which spans
      ±7.5 cm along x once turned, clears the left fingers even for a cube near x = 0;
      175-205: slide in until its fingertips pass the cube centre by ``LEFT_TIP_PAST`` (the open
      fingers straddle the cube's ±y faces, beside the right fingers); 205-220: close — the left
      fingers touching the lifted cube is the success.
    """

    MEET = np.array([0.0, 0.5, 0.25])  # m, cube centre at the hand-over
    CUBE_HALF = 0.02  # m, half edge of the cube (resting centre height)
    LEFT_STANDOFF = 0.13  # m, -x distance of the left gripper's wait from its grasp
    LEFT_TIP_PAST = 0.005  # m, left fingertips beyond the cube centre along +x

    # Re-planning (DAgger labels, ``relabel``). The plan's nominal times (control steps) are kept
    # where a re-plan can still meet them and shifted where it cannot:
    T_HOVER, T_GRASP, T_CLOSED, T_SETTLED, T_LIFTED, T_MEET = 50, 80, 95, 105, 140, 175
    T_LEFT_OUT, T_LEFT_IN, T_LEFT_CLOSED = 100, 205, 220
    TRACK_TOL = 0.04  # m, gripper from the plan's target before a re-plan (the expert's own: < 2.3 cm)
    ARRIVE_TOL = 0.012  # m, right gripper from the grasp once the descent is done (the expert's: < 7 mm)
    MOVED_TOL = 0.01  # m, cube xy from the planned grasp before the fingers close
    HOLD_DIST = 0.025  # m, cube centre from the right fingers' pinch point while held (the expert's: ~1 mm)
    HOLD_GRIP = (0.3, 0.8)  # normalized right gripper pinching a 4 cm cube (the expert's ~0.6; empty: 0.1)
    OPENED = 0.9  # normalized gripper above which it counts as open
    PERSIST = 5  # control steps in a row a condition must hold before it re-plans (not a jolt)
    V_MOVE, W_MOVE = 0.004, 0.03  # m and rad per control step of a free move (>= 10 steps)
    V_DESCEND = 0.08 / 30  # m per step of the descent onto the grasp (the plan's 8 cm in 30 steps)
    V_SLIDE = LEFT_STANDOFF / 30  # m per step of the left's slide onto the cube

    def plan(self, env):
        start_l, quat_l = self.start_pose("left")
        start_r, quat_r = self.start_pose("right")
        down = pointing_down("right", yaw=90)
        grasp = np.r_[table_xy(env, "box"), GRASP_LINK_Z]
        carry = self.MEET + [0, 0, GRASP_LINK_Z - self.CUBE_HALF]  # right gripper_link at MEET
        left_in = self.MEET - [FINGER_REACH - self.LEFT_TIP_PAST, 0, 0]
        left_out = left_in - [self.LEFT_STANDOFF, 0, 0]
        right = [
            Waypoint(0, start_r, quat_r, OPEN),
            *top_down_grasp(grasp, down, (50, 80, 95, 105)),
            Waypoint(140, np.r_[grasp[:2], carry[2]], down, CLOSED),
            Waypoint(175, carry, down, CLOSED),
        ]
        left = [
            Waypoint(0, start_l, quat_l, OPEN),
            Waypoint(100, left_out, LEFT_LEVEL, OPEN),
            Waypoint(175, left_out, LEFT_LEVEL, OPEN),
            Waypoint(205, left_in, LEFT_LEVEL, OPEN),
            Waypoint(220, left_in, LEFT_LEVEL, CLOSED),
        ]
        self._phase = dict(mode="grasp", grasp_xy=grasp[:2].copy(), t_grasp=self.T_GRASP,
                           t_closed=self.T_CLOSED, t_settled=self.T_SETTLED, t_meet=self.T_MEET,
                           t_left_closed=self.T_LEFT_CLOSED)
        return {"left": left, "right": right}

    # ------------------------------------------------------------------ re-planning (relabel)
    def _pose(self, side: str) -> tuple[np.ndarray, np.ndarray, float]:
        """(gripper_link position, quaternion, normalized gripper opening) of ``side`` now."""
        ee = self.task.ee_pose(self.env.physics)
        i = (0 if side == "left" else 1) * 8
        return ee[i: i + 3].copy(), ee[i + 3: i + 7].copy(), float(ee[i + 7])

    def _holds(self, right, box: np.ndarray) -> bool:
        """The right fingers pinch the cube: closed, and the cube centre at their pinch point."""
        xyz, quat, grip = right
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, quat)
        pinch = xyz + rot.reshape(3, 3) @ np.array([GRASP_LINK_Z - self.CUBE_HALF, 0.0, 0.0])
        return self.HOLD_GRIP[0] < grip < self.HOLD_GRIP[1] and float(np.linalg.norm(box - pinch)) < self.HOLD_DIST

    def _move(self, t: int, p, q, to, quat, nominal: int) -> int:
        """Arrival time of a free move from (p, q) to (to, quat) started at ``t``."""
        return max(nominal, t + steps_for(float(np.linalg.norm(to - p)), self.V_MOVE, 10),
                   t + int(math.ceil(quat_angle(q, quat) / self.W_MOVE)))

    def _carry_plan(self, t: int, p, q) -> tuple[list[Waypoint], int]:
        """Right, holding the cube at (p, q): straight up to the hand-over height, then to ``MEET``."""
        down = pointing_down("right", yaw=90)
        carry = self.MEET + [0, 0, GRASP_LINK_Z - self.CUBE_HALF]
        wps, tt = [Waypoint(t, p, q, CLOSED)], t
        if p[2] < carry[2] - 0.01 and np.linalg.norm(p[:2] - carry[:2]) > 0.01:
            lift = np.r_[p[:2], carry[2]]
            v_lift = (carry[2] - GRASP_LINK_Z) / (self.T_LIFTED - self.T_SETTLED)
            tt = max(self.T_LIFTED, tt + steps_for(carry[2] - p[2], v_lift, 5))
            wps.append(Waypoint(tt, lift, down, CLOSED))
            p = lift
        tt = self._move(tt, p, q if len(wps) == 1 else down, carry, down, self.T_MEET)
        wps.append(Waypoint(tt, carry, down, CLOSED))
        return wps, tt

    def _grasp_plan(self, t: int, right, box_xy) -> tuple[list[Waypoint], dict]:
        """Right, not holding the cube: open (where closed), over the cube, down, close, settle,
        then lift and carry; with the phase times of the new plan."""
        p, q, g = right
        down = pointing_down("right", yaw=90)
        grasp = np.r_[box_xy, GRASP_LINK_Z]
        hover = grasp + [0, 0, 0.08]
        wps, tt = [Waypoint(t, p, q, g)], t
        if g < self.OPENED:  # open first, rising 2 cm where below the hover height
            up = p + [0, 0, 0.02] if p[2] < hover[2] else p
            tt += 10
            wps.append(Waypoint(tt, up, q, OPEN))
            p = up
        over = (np.linalg.norm(p[:2] - grasp[:2]) < 0.01 and grasp[2] - 0.005 <= p[2] <= hover[2] + 0.01
                and quat_angle(q, down) < 0.1)
        if not over:
            tt = self._move(tt, p, q, hover, down, self.T_HOVER)
            wps.append(Waypoint(tt, hover, down, OPEN))
            p = hover
        t_grasp = max(self.T_GRASP, tt + steps_for(float(np.linalg.norm(grasp - p)), self.V_DESCEND, 5))
        t_closed = max(self.T_CLOSED, t_grasp + 15)
        t_settled = max(self.T_SETTLED, t_closed + 10)
        wps += [Waypoint(t_grasp, grasp, down, OPEN), Waypoint(t_closed, grasp, down, CLOSED),
                Waypoint(t_settled, grasp, down, CLOSED)]
        carry, t_meet = self._carry_plan(t_settled, grasp, down)
        phase = dict(mode="grasp", grasp_xy=grasp[:2].copy(), t_grasp=t_grasp, t_closed=t_closed,
                     t_settled=t_settled, t_meet=t_meet)
        return wps + carry[1:], phase

    def _left_plan(self, t: int, left, t_meet: int) -> tuple[list[Waypoint], int]:
        """Left: to its wait short of the hand-over, open, until the cube is there at ``t_meet``;
        slide in, close. Straight on in where it already is on the slide, open, and the cube there."""
        p, q, g = left
        left_in = self.MEET - [FINGER_REACH - self.LEFT_TIP_PAST, 0, 0]
        left_out = left_in - [self.LEFT_STANDOFF, 0, 0]
        wps = [Waypoint(t, p, q, g)]
        on_slide = (np.linalg.norm(p[1:] - left_in[1:]) < 0.01 and left_out[0] - 0.01 <= p[0] <= left_in[0] + 0.01
                    and quat_angle(q, LEFT_LEVEL) < 0.1 and g > self.OPENED)
        if on_slide and t >= t_meet:
            tt = max(self.T_LEFT_IN, t + steps_for(float(np.linalg.norm(left_in - p)), self.V_SLIDE, 3))
        else:
            tt = self._move(t, p, q, left_out, LEFT_LEVEL, self.T_LEFT_OUT)
            wps.append(Waypoint(tt, left_out, LEFT_LEVEL, OPEN))
            tt = max(tt, t_meet)
            wps.append(Waypoint(tt, left_out, LEFT_LEVEL, OPEN))
            tt = max(self.T_LEFT_IN, tt + self.T_LEFT_IN - self.T_MEET)
        wps.append(Waypoint(tt, left_in, LEFT_LEVEL, OPEN))
        t_closed = max(self.T_LEFT_CLOSED, tt + self.T_LEFT_CLOSED - self.T_LEFT_IN)
        wps.append(Waypoint(t_closed, left_in, LEFT_LEVEL, CLOSED))
        return wps, t_closed

    def _off_path(self, side: str, pose, t: int) -> bool:
        i = (0 if side == "left" else 1) * 8
        return float(np.linalg.norm(pose[0] - self.target(t)[i: i + 3])) > self.TRACK_TOL

    def replan(self, t: int):
        """Re-plan where the state left the plan (see ``ScriptedExpert.relabel``): the cube moved
        before the grasp, the descent stopped short of it, the grasp missed, the cube dropped, an
        arm is more than ``TRACK_TOL`` off its path, or the left closed without the cube; the cube
        off the table ends the labels. Once the left fingers touch the cube the plan runs out."""
        physics, ph = self.env.physics, self._phase
        box = physics.named.data.xpos["box"].copy()
        if box[2] < -0.02 or not (TABLE_X[0] <= box[0] <= TABLE_X[1] and TABLE_Y[0] <= box[1] <= TABLE_Y[1]):
            return None, "the cube left the table"
        if self.task.stage(physics) >= 3:
            return None
        right, left = self._pose("right"), self._pose("left")
        held = self._holds(right, box)
        grasp = np.r_[ph["grasp_xy"], GRASP_LINK_Z]
        # what a re-plan answers; the ones a jolt can fake must hold PERSIST steps in a row
        seen = {
            "the cube is held already": ph["mode"] == "grasp" and t < ph["t_grasp"] and held,
            "the cube moved": ph["mode"] == "grasp" and t < ph["t_grasp"]
                and np.linalg.norm(box[:2] - ph["grasp_xy"]) > self.MOVED_TOL,
            "the descent did not reach the grasp": ph["mode"] == "grasp"
                and ph["t_grasp"] + 5 <= t < ph["t_closed"] and np.linalg.norm(right[0] - grasp) > self.ARRIVE_TOL,
            "the grasp missed": ph["mode"] == "grasp" and t >= ph["t_settled"] and not held,
            "the cube dropped": ph["mode"] == "carry" and not held,
            "the right arm is off its path": (ph["mode"] == "carry" or t < ph["t_grasp"])
                and self._off_path("right", right, t),
        }
        counts = ph.setdefault("counts", {})
        for name, now in seen.items():
            counts[name] = counts.get(name, 0) + 1 if now else 0
        if ph["mode"] == "grasp" and t >= ph["t_settled"] and held:
            ph["mode"] = "carry"  # the plan goes on: lift and carry
        reason = next((name for name in seen if counts[name] >= self.PERSIST), None)
        if reason == "the cube is held already":
            ph["mode"] = "carry"
        elif reason == "the cube dropped":
            ph["mode"] = "grasp"
        if reason is not None:
            ph["counts"] = {}
            if ph["mode"] == "carry":
                right_wps, t_meet = self._carry_plan(t, right[0], right[1])
                ph["t_meet"] = t_meet
            else:
                right_wps, new = self._grasp_plan(t, right, box[:2])
                ph.update(new)
            left_wps, ph["t_left_closed"] = self._left_plan(t, left, ph["t_meet"])
            return {"left": left_wps, "right": right_wps}, reason
        left_seen = {"the left arm is off its path": self._off_path("left", left, t),
                     "the left closed without the cube": t >= ph["t_left_closed"] and ph["mode"] == "carry"}
        for name, now in left_seen.items():
            counts[name] = counts.get(name, 0) + 1 if now else 0
        reason = next((name for name in left_seen if counts[name] >= self.PERSIST), None)
        if reason is None:
            return None
        for name in left_seen:
            counts[name] = 0
        left_wps, ph["t_left_closed"] = self._left_plan(t, left, max(ph["t_meet"], t))
        return {"left": left_wps, "right": self._plan["right"]}, reason


class InsertionExpert(ScriptedExpert):
    """Left arm lifts the socket, right arm lifts the peg, and the right pushes the peg in along -x.

    Both objects lie along world x; both grippers grasp them at their centres from above, pinching
    along y (the left one on the socket's side walls), so neither object tips in the grasp.

    Phases (control steps):

    * both, 0-60: over their objects, pointing down, open; 60-90: down; 90-115: close and settle;
      115-150: lift by 10 cm.
    * left, 150-190: carry the socket centre to ``SOCKET_MEET`` and hold it there.
    * right, 150-190: carry the peg onto the socket's axis with its -x tip ``PRE_GAP`` short of
      the socket mouth; 190-220: settle; 220-300: push slowly along -x (fast pushes make the arm
      rise by several mm, comparable to the 8 mm clearance) until the tip is ``PUSH_PAST`` beyond
      the pin's end face — the peg touching the pin is the success.
    """

    SOCKET_MEET = np.array([-0.05, 0.5, 0.25])  # m, socket centre when the peg goes in
    PEG_HALF = np.array([0.06, 0.01, 0.01])  # m, peg half extents
    SOCKET_HALF_LENGTH = 0.06  # m, socket mouth distance from its centre along x
    SOCKET_REST_Z = 0.022  # m, socket centre height on the table
    PIN_HALF_LENGTH = 0.04  # m, pin end face distance from the socket centre along x
    PRE_GAP = 0.015  # m, peg tip short of the socket mouth before the push
    PUSH_PAST = 0.01  # m, final peg tip depth beyond the pin's end face

    def plan(self, env):
        start_l, quat_l = self.start_pose("left")
        start_r, quat_r = self.start_pose("right")
        down_l, down_r = pointing_down("left"), pointing_down("right")
        socket = np.r_[table_xy(env, "socket"), GRASP_LINK_Z]
        peg = np.r_[table_xy(env, "peg"), GRASP_LINK_Z]
        lift = np.array([0, 0, 0.1])
        # gripper_link above the object centre once grasped
        hang_socket = GRASP_LINK_Z - self.SOCKET_REST_Z
        hang_peg = GRASP_LINK_Z - self.PEG_HALF[2]
        hold = self.SOCKET_MEET + [0, 0, hang_socket]
        # peg centre x (relative to the socket centre) before and after the push
        pre_x = self.SOCKET_HALF_LENGTH + self.PRE_GAP + self.PEG_HALF[0]
        in_x = self.PIN_HALF_LENGTH - self.PUSH_PAST + self.PEG_HALF[0]
        pre = self.SOCKET_MEET + [pre_x, 0, hang_peg]
        inserted = self.SOCKET_MEET + [in_x, 0, hang_peg]
        left = [
            Waypoint(0, start_l, quat_l, OPEN),
            *top_down_grasp(socket, down_l, (60, 90, 105, 115)),
            Waypoint(150, socket + lift, down_l, CLOSED),
            Waypoint(190, hold, down_l, CLOSED),
        ]
        right = [
            Waypoint(0, start_r, quat_r, OPEN),
            *top_down_grasp(peg, down_r, (60, 90, 105, 115)),
            Waypoint(150, peg + lift, down_r, CLOSED),
            Waypoint(190, pre, down_r, CLOSED),
            Waypoint(220, pre, down_r, CLOSED),
            Waypoint(300, inserted, down_r, CLOSED),
        ]
        return {"left": left, "right": right}

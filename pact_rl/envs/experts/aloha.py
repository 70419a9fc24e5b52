"""Scripted experts of the two ALOHA tasks: ``transfer_cube`` and ``insertion``.

Both experts read the objects' table positions once, on the first time step, and plan gripper_link
waypoints in the world frame (metres, w-x-y-z quaternions, normalized gripper 0 closed .. 1 open)
at control steps of 50 Hz; ``ScriptedExpert`` interpolates them and emits ee targets or, through
the env's IK, joint targets. The plans are deterministic functions of the initial object positions.
Both experts also re-plan from off-plan states, for DAgger labels (``ScriptedExpert.relabel``;
the shared parts in ``ReplanningExpert``).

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


class ReplanningExpert(ScriptedExpert):
    """What the two ALOHA experts share to re-plan from off-plan states (DAgger labels, ``relabel``).

    A subclass sets the nominal times of its top-down grasp (``T_HOVER``, ``T_GRASP``,
    ``T_CLOSED``, ``T_SETTLED``), ``TRACK_TOL`` and ``HOLD_DIST``, and keeps its phase state in
    ``self._phase`` (set in ``plan``); the helpers below build the plan's phases again from a
    current pose, keeping those times where they can still be met and shifting them where not."""

    OPENED = 0.9  # normalized gripper above which it counts as open
    PERSIST = 5  # control steps in a row a condition must hold before it re-plans (not a jolt)
    V_MOVE, W_MOVE = 0.004, 0.03  # m and rad per control step of a free move (>= 10 steps)
    V_DESCEND = 0.08 / 30  # m per step of the descent onto the grasp (the plans' 8 cm in 30 steps)

    def _pose(self, side: str) -> tuple[np.ndarray, np.ndarray, float]:
        """(gripper_link position, quaternion, normalized gripper opening) of ``side`` now."""
        ee = self.task.ee_pose(self.env.physics)
        i = (0 if side == "left" else 1) * 8
        return ee[i: i + 3].copy(), ee[i + 3: i + 7].copy(), float(ee[i + 7])

    def _holds(self, pose, obj: np.ndarray, hang: float, grip: tuple[float, float]) -> bool:
        """The fingers at ``pose`` pinch the object centred at ``obj``: the gripper opening within
        ``grip``, and ``obj`` within ``HOLD_DIST`` of their pinch point, ``hang`` along the
        gripper's local x from the gripper_link (where the centre of an object grasped from above
        lies). Geometric, as finger contacts flicker."""
        xyz, quat, g = pose
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, quat)
        pinch = xyz + rot.reshape(3, 3) @ np.array([hang, 0.0, 0.0])
        return grip[0] < g < grip[1] and float(np.linalg.norm(obj - pinch)) < self.HOLD_DIST

    def _move(self, t: int, p, q, to, quat, nominal: int) -> int:
        """Arrival time of a free move from (p, q) to (to, quat) started at ``t``."""
        return max(nominal, t + steps_for(float(np.linalg.norm(to - p)), self.V_MOVE, 10),
                   t + int(math.ceil(quat_angle(q, quat) / self.W_MOVE)))

    def _off_path(self, side: str, pose, t: int) -> bool:
        i = (0 if side == "left" else 1) * 8
        return float(np.linalg.norm(pose[0] - self.target(t)[i: i + 3])) > self.TRACK_TOL

    def _persisting(self, seen: dict[str, bool]) -> str | None:
        """Counts each condition of ``seen`` now true (reset where false); the first that has held
        ``PERSIST`` steps in a row, else ``None``."""
        counts = self._phase.setdefault("counts", {})
        for name, now in seen.items():
            counts[name] = counts.get(name, 0) + 1 if now else 0
        return next((name for name in seen if counts[name] >= self.PERSIST), None)

    def _grasp_from(self, t: int, pose, grasp: np.ndarray, down: np.ndarray) -> tuple[list[Waypoint], dict]:
        """An arm at ``pose`` (not holding its object): open (where closed, rising 2 cm where below
        the hover height), over ``grasp`` 8 cm up, down, close, settle; with the new phase times."""
        p, q, g = pose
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
        t_closed = max(self.T_CLOSED, t_grasp + self.T_CLOSED - self.T_GRASP)
        t_settled = max(self.T_SETTLED, t_closed + self.T_SETTLED - self.T_CLOSED)
        wps += [Waypoint(t_grasp, grasp, down, OPEN), Waypoint(t_closed, grasp, down, CLOSED),
                Waypoint(t_settled, grasp, down, CLOSED)]
        return wps, dict(mode="grasp", grasp_xy=grasp[:2].copy(), t_grasp=t_grasp, t_closed=t_closed,
                         t_settled=t_settled)

    def _lift_and_carry(self, t: int, p, q, down, lift_z: float, v_lift: float, t_lifted: int,
                        dest: np.ndarray, t_dest: int) -> tuple[list[Waypoint], int]:
        """An arm holding its object at (p, q): straight up to ``lift_z`` (where below it and not
        over ``dest`` already; at ``v_lift`` per step, by ``t_lifted`` at the earliest), then to
        ``dest`` (by ``t_dest`` at the earliest), closed; with the arrival time."""
        wps, tt = [Waypoint(t, p, q, CLOSED)], t
        if p[2] < lift_z - 0.01 and np.linalg.norm(p[:2] - dest[:2]) > 0.01:
            lift = np.r_[p[:2], lift_z]
            tt = max(t_lifted, tt + steps_for(lift_z - p[2], v_lift, 5))
            wps.append(Waypoint(tt, lift, down, CLOSED))
            p = lift
        tt = self._move(tt, p, q if len(wps) == 1 else down, dest, down, t_dest)
        wps.append(Waypoint(tt, dest, down, CLOSED))
        return wps, tt


class TransferCubeExpert(ReplanningExpert):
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
    # OPENED, PERSIST, V_MOVE, W_MOVE, V_DESCEND: ReplanningExpert's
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
    def _holds_cube(self, right, box: np.ndarray) -> bool:
        """The right fingers pinch the cube: closed, and the cube centre at their pinch point."""
        return self._holds(right, box, GRASP_LINK_Z - self.CUBE_HALF, self.HOLD_GRIP)

    def _carry_plan(self, t: int, p, q) -> tuple[list[Waypoint], int]:
        """Right, holding the cube at (p, q): straight up to the hand-over height, then to ``MEET``."""
        carry = self.MEET + [0, 0, GRASP_LINK_Z - self.CUBE_HALF]
        v_lift = (carry[2] - GRASP_LINK_Z) / (self.T_LIFTED - self.T_SETTLED)
        return self._lift_and_carry(t, p, q, pointing_down("right", yaw=90), carry[2], v_lift, self.T_LIFTED,
                                    carry, self.T_MEET)

    def _grasp_plan(self, t: int, right, box_xy) -> tuple[list[Waypoint], dict]:
        """Right, not holding the cube: open (where closed), over the cube, down, close, settle,
        then lift and carry; with the phase times of the new plan."""
        down = pointing_down("right", yaw=90)
        wps, phase = self._grasp_from(t, right, np.r_[box_xy, GRASP_LINK_Z], down)
        carry, phase["t_meet"] = self._carry_plan(phase["t_settled"], wps[-1].xyz, down)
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
        held = self._holds_cube(right, box)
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
        reason = self._persisting(seen)
        if ph["mode"] == "grasp" and t >= ph["t_settled"] and held:
            ph["mode"] = "carry"  # the plan goes on: lift and carry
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
        reason = self._persisting(left_seen)
        if reason is None:
            return None
        for name in left_seen:
            ph["counts"][name] = 0
        left_wps, ph["t_left_closed"] = self._left_plan(t, left, max(ph["t_meet"], t))
        return {"left": left_wps, "right": self._plan["right"]}, reason


class InsertionExpert(ReplanningExpert):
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
    LIFT = 0.1  # m, straight lift off the table after the grasp

    # Re-planning (DAgger labels, ``relabel``). The plan's nominal times (control steps) are kept
    # where a re-plan can still meet them and shifted where it cannot; T_HOLD: the left holds the
    # socket at SOCKET_MEET and the right is at ``pre``:
    T_HOVER, T_GRASP, T_CLOSED, T_SETTLED, T_LIFTED, T_HOLD = 60, 90, 105, 115, 150, 190
    T_PUSH, T_INSERTED = 220, 300
    TRACK_TOL = 0.04  # m, gripper from the plan's target before a re-plan (the expert's own: < 1.9 cm)
    ARRIVE_TOL = 0.012  # m, gripper from the grasp once the descent is done (the expert's: < 7.5 mm)
    MOVED_TOL = 0.01  # m, object xy from the planned grasp before the fingers close (the expert's: 0)
    HOLD_DIST = 0.025  # m, object centre from the fingers' pinch point while held (the expert's: < 2.2 mm)
    # normalized gripper pinching the 4.4 cm wide socket (left) and the 2 cm peg (right); the
    # expert's: 0.65-0.67 and 0.35-0.36; closed on nothing: 0.1
    HOLD_GRIP = {"left": (0.5, 0.8), "right": (0.2, 0.5)}
    OBJECT = {"left": "socket", "right": "peg"}

    def plan(self, env):
        start_l, quat_l = self.start_pose("left")
        start_r, quat_r = self.start_pose("right")
        down_l, down_r = pointing_down("left"), pointing_down("right")
        socket = np.r_[table_xy(env, "socket"), GRASP_LINK_Z]
        peg = np.r_[table_xy(env, "peg"), GRASP_LINK_Z]
        lift = np.array([0, 0, self.LIFT])
        hold, pre, inserted = self._targets()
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
        grasp = dict(mode="grasp", t_grasp=self.T_GRASP, t_closed=self.T_CLOSED, t_settled=self.T_SETTLED,
                     t_arrive=self.T_HOLD)
        self._phase = dict(left=dict(grasp, grasp_xy=socket[:2].copy()),
                           right=dict(grasp, grasp_xy=peg[:2].copy(), t_push=self.T_PUSH))
        return {"left": left, "right": right}

    def _hang(self, side: str) -> float:
        """Height of the gripper_link above the centre of its object once grasped from above."""
        return GRASP_LINK_Z - (self.SOCKET_REST_Z if side == "left" else self.PEG_HALF[2])

    def _targets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """gripper_link positions: the left holding the socket at ``SOCKET_MEET``; the right with
        the peg before the push (``pre``) and after it (``inserted``)."""
        hold = self.SOCKET_MEET + [0, 0, self._hang("left")]
        # peg centre x (relative to the socket centre) before and after the push
        pre_x = self.SOCKET_HALF_LENGTH + self.PRE_GAP + self.PEG_HALF[0]
        in_x = self.PIN_HALF_LENGTH - self.PUSH_PAST + self.PEG_HALF[0]
        pre = self.SOCKET_MEET + [pre_x, 0, self._hang("right")]
        inserted = self.SOCKET_MEET + [in_x, 0, self._hang("right")]
        return hold, pre, inserted

    # ------------------------------------------------------------------ re-planning (relabel)
    def _carry_plan(self, side: str, t: int, p, q) -> tuple[list[Waypoint], int]:
        """``side``, holding its object at (p, q): straight up by ``LIFT`` over the table (where
        lower), then to its hold (left) or ``pre`` (right); with the arrival time. An arm there
        already since its planned arrival stays, and keeps that arrival time."""
        hold, pre, _ = self._targets()
        dest, down, ph = hold if side == "left" else pre, pointing_down(side), self._phase[side]
        if (ph["mode"] == "carry" and ph["t_arrive"] <= t and np.linalg.norm(p - dest) < 0.01
                and quat_angle(q, down) < 0.1):
            return [Waypoint(t, p, q, CLOSED), Waypoint(t + 1, dest, down, CLOSED)], ph["t_arrive"]
        v_lift = self.LIFT / (self.T_LIFTED - self.T_SETTLED)
        return self._lift_and_carry(t, p, q, down, GRASP_LINK_Z + self.LIFT, v_lift, self.T_LIFTED, dest,
                                    self.T_HOLD)

    def _arm_plan(self, side: str, t: int, pose, obj: np.ndarray) -> list[Waypoint]:
        """``side`` from ``pose`` in its phase's mode: holding (carry) its object, lift and carry;
        not (grasp), open where closed, over ``obj``, down, close, settle, lift and carry — or,
        where it is closing on its object at the planned grasp already, go on closing and settle
        (the other arm's re-plan does not undo a grasp). Updates the phase's times; the right's
        push is appended by ``_push_plan``."""
        ph = self._phase[side]
        p, q, _ = pose
        if ph["mode"] == "carry":
            wps, ph["t_arrive"] = self._carry_plan(side, t, p, q)
            return wps
        down = pointing_down(side)
        grasp = np.r_[ph["grasp_xy"], GRASP_LINK_Z]
        if ph["t_grasp"] <= t < ph["t_settled"] and np.linalg.norm(p - grasp) < self.ARRIVE_TOL:
            wps = [Waypoint(t, p, q, self.target(t)[(0 if side == "left" else 1) * 8 + 7])]  # as planned
            if t < ph["t_closed"]:
                wps.append(Waypoint(ph["t_closed"], grasp, down, CLOSED))
            wps.append(Waypoint(ph["t_settled"], grasp, down, CLOSED))
        else:
            wps, new = self._grasp_from(t, pose, np.r_[obj[:2], GRASP_LINK_Z], down)
            ph.update(new)
        carry, ph["t_arrive"] = self._carry_plan(side, ph["t_settled"], wps[-1].xyz, down)
        return wps + carry[1:]

    def _push_plan(self, t: int, pose, peg: np.ndarray, t_left: int) -> list[Waypoint]:
        """Right, holding the peg: to ``pre``, settle until the left has held the socket at
        ``SOCKET_MEET`` (from ``t_left``) as long as the plan's settle, then the plan's push. Straight
        on in from where it already is on the push line, once that settle is over."""
        _, pre, inserted = self._targets()
        ph = self._phase["right"]
        p, q, _ = pose
        down = pointing_down("right")
        settle = self.T_PUSH - self.T_HOLD
        on_line = (np.linalg.norm(p[1:] - pre[1:]) < 0.01 and inserted[0] - 0.01 <= p[0] <= pre[0] + 0.01
                   and quat_angle(q, down) < 0.1)
        if ph["mode"] == "carry" and on_line and t >= max(self.T_PUSH, t_left + settle):
            v_push = (pre[0] - inserted[0]) / (self.T_INSERTED - self.T_PUSH)
            ph["t_push"] = t
            t_end = max(self.T_INSERTED, t + steps_for(float(np.linalg.norm(inserted - p)), v_push, 3))
            return [Waypoint(t, p, q, CLOSED), Waypoint(t_end, inserted, down, CLOSED)]
        wps = self._arm_plan("right", t, pose, peg)
        ph["t_push"] = max(self.T_PUSH, ph["t_arrive"] + settle, t_left + settle)
        return wps + [Waypoint(ph["t_push"], pre, down, CLOSED),
                      Waypoint(ph["t_push"] + self.T_INSERTED - self.T_PUSH, inserted, down, CLOSED)]

    def replan(self, t: int):
        """Re-plan where the state left the plan (see ``ScriptedExpert.relabel``), per arm: its
        object moved before the grasp, the descent stopped short of it, the grasp missed, the
        object dropped, or the arm is more than ``TRACK_TOL`` off its path; a re-plan rebuilds both
        arms from their current poses (the right's push waits for the left to hold the socket at
        ``SOCKET_MEET``). The peg or the socket off the table ends the labels. Once the peg
        touches the socket in the air (stage 3; the pin, stage 4, is the success) the plan runs out."""
        physics, ph = self.env.physics, self._phase
        objs = {side: physics.named.data.xpos[name].copy() for side, name in self.OBJECT.items()}
        for side, xyz in objs.items():
            if xyz[2] < -0.02 or not (TABLE_X[0] <= xyz[0] <= TABLE_X[1] and TABLE_Y[0] <= xyz[1] <= TABLE_Y[1]):
                return None, f"the {self.OBJECT[side]} left the table"
        if self.task.stage(physics) >= 3:
            return None
        poses = {side: self._pose(side) for side in self.OBJECT}
        held, seen = {}, {}
        # what a re-plan answers, per arm; each must hold PERSIST steps in a row (not a jolt)
        for side, name in self.OBJECT.items():
            a, pose = ph[side], poses[side]
            held[side] = self._holds(pose, objs[side], self._hang(side), self.HOLD_GRIP[side])
            grasp = np.r_[a["grasp_xy"], GRASP_LINK_Z]
            grasping = a["mode"] == "grasp"
            seen.update({
                f"the {name} is held already": grasping and t < a["t_grasp"] and held[side],
                f"the {name} moved": grasping and t < a["t_grasp"]
                    and np.linalg.norm(objs[side][:2] - a["grasp_xy"]) > self.MOVED_TOL,
                f"the {side} descent did not reach the grasp": grasping
                    and a["t_grasp"] + 5 <= t < a["t_closed"] and np.linalg.norm(pose[0] - grasp) > self.ARRIVE_TOL,
                f"the {side} grasp missed": grasping and t >= a["t_settled"] and not held[side],
                f"the {name} dropped": a["mode"] == "carry" and not held[side],
                f"the {side} arm is off its path": (a["mode"] == "carry" or t < a["t_grasp"])
                    and self._off_path(side, pose, t),
            })
        reason = self._persisting(seen)
        for side in self.OBJECT:
            if ph[side]["mode"] == "grasp" and t >= ph[side]["t_settled"] and held[side]:
                ph[side]["mode"] = "carry"  # the plan goes on: lift and carry
        if reason is None:
            return None
        for side, name in self.OBJECT.items():
            if reason == f"the {name} is held already":
                ph[side]["mode"] = "carry"
            elif reason == f"the {name} dropped":
                ph[side]["mode"] = "grasp"
        ph["counts"] = {}
        left = self._arm_plan("left", t, poses["left"], objs["left"])
        right = self._push_plan(t, poses["right"], objs["right"], ph["left"]["t_arrive"])
        return {"left": left, "right": right}, reason

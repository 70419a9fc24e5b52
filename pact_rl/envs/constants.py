"""Robot constants of the ALOHA bimanual ViperX rig, and the conventions that can bite.

Conventions (owned here, used everywhere):

* **Joint action / state layout (14-D)**, as ALOHA::

      [left waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, left gripper,
       right waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, right gripper]

  Arm joints are absolute joint positions in radians; grippers are *normalized* finger positions,
  0 = closed, 1 = open (ALOHA's "puppet gripper position" normalization).
* **End-effector action layout (16-D)**::

      [left xyz (3, m, world frame), left quat (4, w-x-y-z), left gripper,
       right xyz, right quat, right gripper]

  The pose is the pose of ``vx300s_<side>/gripper_link``; the quaternion is normalized on input.
* **Images** are rendered H×W×3 uint8 by MuJoCo; the TorchRL env exposes them C×H×W.
* **Control** runs at 50 Hz (``CONTROL_DT`` = 0.02 s) over the assets' 2 ms physics step.
"""

from __future__ import annotations

import numpy as np

CONTROL_DT = 0.02
FPS = 50
DEFAULT_MAX_STEPS = 400

# The choices every env takes (``pact_rl.envs`` exports them; the task names are the registry's
# ``TASKS``). They live here, with no mujoco import, so the command line lists them without one.
VARIANTS = ("clean", "randomized")
CAMERAS = ("top", "left_wrist", "right_wrist")
ACTION_MODES = ("joint", "ee")
INSTRUCTION_SETS = ("train", "unseen")
MIN_IMAGE_SIZE = 8  # pixels per side of a rendered camera image


def check_choice(field: str, value, choices) -> None:
    """``ValueError`` naming ``field``, the choices and what came, unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{field} must be one of {list(choices)}, got {value!r}")

SIDES = ("left", "right")
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
JOINT_NAMES = tuple(
    f"{side}_{j}" for side in SIDES for j in (*ARM_JOINTS, "gripper")
)  # the 14 entries of the joint action / state
EE_NAMES = tuple(
    f"{side}_{c}"
    for side in SIDES
    for c in ("x", "y", "z", "qw", "qx", "qy", "qz", "gripper")
)  # the 16 entries of the end-effector action

JOINT_ACTION_DIM = 14
EE_ACTION_DIM = 16

# Arm start pose (6 joints) and the finger qpos for an open-ish gripper, as in ALOHA.
START_ARM_QPOS = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
START_FINGER_QPOS = 0.02239

# Finger position limits of the puppet gripper (left finger joint; the right finger mirrors it).
GRIPPER_POSITION_OPEN = 0.05800
GRIPPER_POSITION_CLOSE = 0.01844


def normalize_gripper(x):
    """Finger joint position (m) → normalized gripper in [0, 1] (0 closed, 1 open)."""
    return (x - GRIPPER_POSITION_CLOSE) / (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)


def unnormalize_gripper(x):
    """Normalized gripper (0 closed, 1 open) → finger joint position target (m)."""
    return x * (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE) + GRIPPER_POSITION_CLOSE


def normalize_gripper_velocity(v):
    return v / (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)

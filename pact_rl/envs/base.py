"""Base task and environment of the bimanual suite.

A task (``BimanualTask`` subclass) owns its props, its per-episode layout, its reward stages and
its success test; this base owns everything shared: action modes, observations and cameras,
variants (clean / randomized appearance), instructions, termination and divergence handling.
``BimanualEnvironment`` is a ``dm_control.rl.control.Environment`` with action validation and
exact simulator snapshot / restore.

Randomness: every episode draws one ``episode_seed`` from the task's ``random`` (a
``np.random.RandomState`` seeded by the env's seed) and derives *all* of its randomization from a
``np.random.Generator`` built on that seed, so the same env seed gives the same episodes and an
episode can be rebuilt from its ``episode_seed`` alone.
"""

from __future__ import annotations

import abc
import collections
import copy
from dataclasses import dataclass
from typing import Any, ClassVar

import dm_env
import mujoco
import numpy as np
from dm_control.rl import control
from dm_control.suite import base as suite_base
from dm_env import specs

from pact_rl.envs import constants as C
from pact_rl.envs.constants import (ACTION_MODES, CAMERAS, INSTRUCTION_SETS, VARIANTS,  # noqa: F401 (re-exported)
                                    check_choice)
from pact_rl.envs.ik import BimanualIK
from pact_rl.envs.renderer import MultiCameraRenderer
from pact_rl.envs.scene import Arena, add_distractors, compile_physics, load_arena

# Table-top extents (world frame, metres) that props may be placed in.
TABLE_X = (-0.45, 0.45)
TABLE_Y = (0.25, 0.85)
TABLE_Z = 0.0


# Appearance randomization of the `randomized` variant.
_N_DISTRACTORS = 3
_CAMERA_JITTER_M = 0.015


@dataclass
class EpisodeInfo:
    """What was drawn for the current episode (also the expert's privileged knowledge)."""

    episode_seed: int
    instruction: str
    params: dict


class BimanualTask(suite_base.Task):
    """Base of every task of the suite.

    Subclasses set ``name``, ``max_stage``, ``templates`` and implement:

    * ``build(arena)`` — add props to the spec (once, before compiling);
    * ``sample_episode(rng, wide)`` → ``params`` dict (object poses, assignments, words for the
      instruction); ``wide`` is the randomized variant's wider placement;
    * ``apply_episode(physics, params)`` — put the props where ``params`` says (inside
      ``physics.reset_context()``);
    * ``stage(physics)`` → int reward stage in ``[0, max_stage]``; success is ``stage == max_stage``;
    * ``occupied(params)`` → list of (x, y, radius) discs that distractors must avoid.

    ``templates`` maps ``"train"`` and ``"unseen"`` to lists of ``str.format`` templates filled with
    ``params["words"]``; the two lists share no phrasing.
    """

    name: ClassVar[str]
    max_stage: ClassVar[int] = 4
    templates: ClassVar[dict[str, list[str]]]

    def __init__(self, *, variant: str = "clean", cameras=CAMERAS, image_size: int = 96,
                 action_mode: str = "joint", instructions: str = "train", random=None):
        check_choice("variant", variant, VARIANTS)
        check_choice("action_mode", action_mode, ACTION_MODES)
        check_choice("instructions", instructions, INSTRUCTION_SETS)
        cameras = tuple(cameras)
        for cam in cameras:
            check_choice("camera", cam, CAMERAS)
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must not repeat, got {list(cameras)}")
        if not isinstance(image_size, int) or isinstance(image_size, bool) or image_size < C.MIN_IMAGE_SIZE:
            raise ValueError(f"image_size must be an int >= {C.MIN_IMAGE_SIZE}, got {image_size!r}")
        super().__init__(random=random)
        self.variant = variant
        self.cameras = cameras
        self.image_size = image_size
        self.action_mode = action_mode
        self.instruction_set = instructions
        self.episode: EpisodeInfo | None = None
        self._renderer: MultiCameraRenderer | None = None
        self._ik: BimanualIK | None = None

    # ------------------------------------------------------------------ construction
    def make_physics(self):
        arena = load_arena()
        self.build(arena)
        if self.variant == "randomized":
            add_distractors(arena, _N_DISTRACTORS)
        self._distractors = list(arena.distractors)
        physics = compile_physics(arena.spec)
        self._bind(physics)
        return physics

    def _bind(self, physics) -> None:
        m = physics.model.ptr
        self._renderer = MultiCameraRenderer(m, self.cameras, self.image_size)
        self._ik = BimanualIK(m)
        self._nominal = {k: getattr(m, k).copy() for k in
                         ("cam_pos", "cam_quat", "light_diffuse", "light_dir", "geom_rgba",
                          "geom_matid", "mat_rgba", "body_pos", "body_quat")}
        self._arm_qadr = np.array([m.joint(f"vx300s_{s}/{j}").qposadr[0]
                                   for s in C.SIDES for j in C.ARM_JOINTS]).reshape(2, 6)
        self._finger_qadr = np.array([m.joint(f"vx300s_{s}/left_finger").qposadr[0] for s in C.SIDES])
        self._arm_dadr = np.array([m.joint(f"vx300s_{s}/{j}").dofadr[0]
                                   for s in C.SIDES for j in C.ARM_JOINTS]).reshape(2, 6)
        self._finger_dadr = np.array([m.joint(f"vx300s_{s}/left_finger").dofadr[0] for s in C.SIDES])
        self._gripper_body = [m.body(f"vx300s_{s}/gripper_link").id for s in C.SIDES]
        self._ctrlrange = m.actuator_ctrlrange.copy()
        self._geom_names = tuple(m.geom(i).name for i in range(m.ngeom))

    @abc.abstractmethod
    def build(self, arena: Arena) -> None:
        """Add the task's props to ``arena.spec`` (called once, before compiling)."""

    @abc.abstractmethod
    def sample_episode(self, rng: np.random.Generator, wide: bool) -> dict:
        """Draw the episode's parameters (layout, assignments, ``words`` for the instruction)."""

    @abc.abstractmethod
    def apply_episode(self, physics, params: dict) -> None:
        """Put the props where ``params`` says (inside ``physics.reset_context()``)."""

    @abc.abstractmethod
    def stage(self, physics) -> int:
        """Reward stage in ``[0, max_stage]``; success is ``stage == max_stage``."""

    # ------------------------------------------------------------------ specs
    def action_spec(self, physics):
        if self.action_mode == "joint":
            lo, hi = [], []
            for side in range(2):
                r = self._ctrlrange[side * 8: side * 8 + 6]
                lo += [*r[:, 0], 0.0]
                hi += [*r[:, 1], 1.0]
            return specs.BoundedArray((C.JOINT_ACTION_DIM,), np.float64, np.array(lo), np.array(hi),
                                      name="action")
        lo = np.array([-0.6, 0.1, -0.05, -1, -1, -1, -1, 0.0] * 2)
        hi = np.array([0.6, 1.0, 0.7, 1, 1, 1, 1, 1.0] * 2)
        return specs.BoundedArray((C.EE_ACTION_DIM,), np.float64, lo, hi, name="action")

    def observation_spec(self, physics):
        obs = collections.OrderedDict()
        if self.cameras:
            s = self.image_size
            obs["images"] = collections.OrderedDict(
                (c, specs.Array((s, s, 3), np.uint8, name=c)) for c in self.cameras)
        obs["state"] = specs.Array((14,), np.float64, name="state")
        obs["qvel"] = specs.Array((14,), np.float64, name="qvel")
        obs["ee_pose"] = specs.Array((16,), np.float64, name="ee_pose")
        obs["stage"] = specs.Array((), np.int64, name="stage")
        obs["success"] = specs.Array((), np.bool_, name="success")
        obs["diverged"] = specs.Array((), np.bool_, name="diverged")
        obs["language_instruction"] = specs.StringArray((), name="language_instruction")
        return obs

    # ------------------------------------------------------------------ episode
    def episode_params(self, episode_seed: int) -> dict:
        """The layout ``params`` of the episode drawn from ``episode_seed`` (its first draw), without
        touching the physics: what ``initialize_episode`` applies, e.g. ``box_xyz`` of transfer_cube.
        Reports use it to relate an evaluated episode (its recorded ``episode_seed``) to its layout."""
        return self.sample_episode(np.random.default_rng(int(episode_seed)), wide=self.variant == "randomized")

    def initialize_episode(self, physics):
        forced, self._forced_episode_seed = getattr(self, "_forced_episode_seed", None), None
        episode_seed = int(self.random.randint(0, 2**31 - 1)) if forced is None else forced
        rng = np.random.default_rng(episode_seed)
        params = self.sample_episode(rng, wide=self.variant == "randomized")
        template = self.templates[self.instruction_set][rng.integers(len(self.templates[self.instruction_set]))]
        instruction = template.format(**params.get("words", {}))
        appearance = self._sample_appearance(rng, params) if self.variant == "randomized" else None
        self.episode = EpisodeInfo(episode_seed, instruction, params)
        self.diverged = False
        m = physics.model.ptr
        d = physics.data.ptr
        for side in range(2):
            d.qpos[self._arm_qadr[side]] = C.START_ARM_QPOS
            d.qpos[self._finger_qadr[side]] = C.START_FINGER_QPOS
            d.qpos[self._finger_qadr[side] + 1] = -C.START_FINGER_QPOS
            d.ctrl[side * 8: side * 8 + 6] = C.START_ARM_QPOS
            d.ctrl[side * 8 + 6: side * 8 + 8] = [C.START_FINGER_QPOS, -C.START_FINGER_QPOS]
        for k, v in self._nominal.items():
            getattr(m, k)[:] = v
        self.apply_episode(physics, params)
        if appearance is not None:
            self._apply_appearance(physics, appearance)
        super().initialize_episode(physics)

    def _sample_appearance(self, rng: np.random.Generator, params: dict) -> dict:
        occupied = list(self.occupied(params))
        spots = []
        for _ in self._distractors:
            # the first candidate clear of every occupied disc; failing that, the clearest one
            cand = np.column_stack([rng.uniform(-0.35, 0.35, 200), rng.uniform(0.3, 0.75, 200)])
            clearance = np.full(len(cand), np.inf)
            for ox, oy, r in occupied:
                clearance = np.minimum(clearance, np.hypot(cand[:, 0] - ox, cand[:, 1] - oy) - r - 0.06)
            ok = np.flatnonzero(clearance > 0)
            x, y = cand[ok[0]] if len(ok) else cand[np.argmax(clearance)]
            occupied.append((x, y, 0.03))
            spots.append((x, y))
        return dict(
            table_rgb=rng.uniform(0.1, 0.6, size=3),
            table_checker=bool(rng.integers(2)),
            light_scale=rng.uniform(0.6, 1.4, size=(len(self._nominal["light_diffuse"]), 1)),
            light_dir_noise=rng.normal(0, 0.1, size=self._nominal["light_dir"].shape),
            camera_jitter=rng.uniform(-_CAMERA_JITTER_M, _CAMERA_JITTER_M,
                                      size=self._nominal["cam_pos"].shape),
            distractor_xy=spots,
            distractor_rgb=rng.uniform(0.0, 1.0, size=(len(self._distractors), 3)),
            distractor_yaw=rng.uniform(-np.pi, np.pi, size=len(self._distractors)),
            object_rgb_noise=rng.uniform(-0.12, 0.12, size=3),
        )

    def _apply_appearance(self, physics, a: dict) -> None:
        m = physics.model.ptr
        table = m.geom("table").id
        m.geom_matid[table] = m.material("table_checker" if a["table_checker"] else "table_plain").id
        m.geom_rgba[table, :3] = a["table_rgb"]
        m.light_diffuse[:] = np.clip(self._nominal["light_diffuse"] * a["light_scale"], 0, 1)
        ld = self._nominal["light_dir"] + a["light_dir_noise"]
        m.light_dir[:] = ld / np.linalg.norm(ld, axis=1, keepdims=True)
        for cam in ("top", "left_pillar", "right_pillar", "angle", "front_close"):
            cid = m.camera(cam).id
            m.cam_pos[cid] = self._nominal["cam_pos"][cid] + a["camera_jitter"][cid]
        for name, (x, y), rgb, yaw in zip(self._distractors, a["distractor_xy"],
                                          a["distractor_rgb"], a["distractor_yaw"]):
            physics.named.data.qpos[f"{name}_joint"] = [x, y, 0.03, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
            m.geom_rgba[m.geom(name).id, :3] = rgb
        for g in self.recolourable_geoms():
            gid = m.geom(g).id
            m.geom_rgba[gid, :3] = np.clip(m.geom_rgba[gid, :3] + a["object_rgb_noise"], 0, 1)

    def recolourable_geoms(self) -> list[str]:
        """Geoms whose colour the randomized variant may shift slightly (colour names stay true)."""
        return []

    def occupied(self, params: dict) -> list[tuple[float, float, float]]:
        return []

    # ------------------------------------------------------------------ stepping
    def before_step(self, action, physics):
        d = physics.data.ptr
        ctrl = np.empty(16)
        if self.action_mode == "joint":
            arms = (action[0:6], action[7:13])
            grippers = (action[6], action[13])
        else:
            qpos = d.qpos.copy()
            arms = []
            for side, name in enumerate(C.SIDES):
                a = action[side * 8: side * 8 + 8]
                arms.append(self._ik.solve(qpos, name, a[:3], a[3:7]))
            grippers = (action[7], action[15])
        for side in range(2):
            ctrl[side * 8: side * 8 + 6] = arms[side]
            g = C.unnormalize_gripper(grippers[side])
            ctrl[side * 8 + 6: side * 8 + 8] = [g, -g]
        np.clip(ctrl, self._ctrlrange[:, 0], self._ctrlrange[:, 1], out=ctrl)
        d.ctrl[:] = ctrl

    def get_reward(self, physics):
        return float(self.stage(physics))

    def get_termination(self, physics):
        if self.diverged or self.stage(physics) >= self.max_stage:
            return 0.0
        return None

    # ------------------------------------------------------------------ observations
    def joint_state(self, physics) -> tuple[np.ndarray, np.ndarray]:
        d = physics.data.ptr
        q, v = np.empty(14), np.empty(14)
        for side in range(2):
            q[side * 7: side * 7 + 6] = d.qpos[self._arm_qadr[side]]
            q[side * 7 + 6] = C.normalize_gripper(d.qpos[self._finger_qadr[side]])
            v[side * 7: side * 7 + 6] = d.qvel[self._arm_dadr[side]]
            v[side * 7 + 6] = C.normalize_gripper_velocity(d.qvel[self._finger_dadr[side]])
        return q, v

    def ee_pose(self, physics) -> np.ndarray:
        """Current end-effector pose in the ``ee`` action layout (16,)."""
        d = physics.data.ptr
        out = np.empty(16)
        for side, b in enumerate(self._gripper_body):
            out[side * 8: side * 8 + 3] = d.xpos[b]
            out[side * 8 + 3: side * 8 + 7] = d.xquat[b]
            out[side * 8 + 7] = C.normalize_gripper(d.qpos[self._finger_qadr[side]])
        return out

    def get_observation(self, physics):
        obs = collections.OrderedDict()
        if self.cameras:
            obs["images"] = collections.OrderedDict(self._renderer.render(physics.data.ptr))
        obs["state"], obs["qvel"] = self.joint_state(physics)
        obs["ee_pose"] = self.ee_pose(physics)
        stage = 0 if self.diverged else int(self.stage(physics))
        obs["stage"] = np.int64(stage)
        obs["success"] = np.bool_(stage >= self.max_stage)
        obs["diverged"] = np.bool_(self.diverged)
        obs["language_instruction"] = np.array(self.episode.instruction if self.episode else "", dtype=object)
        return obs

    # ------------------------------------------------------------------ helpers for tasks
    def contact_pairs(self, physics) -> set[frozenset[str]]:
        """Unordered geom-name pairs in contact (the ALOHA reward's contact semantics)."""
        d = physics.data.ptr
        names = self._geom_names
        return {frozenset((names[c.geom1], names[c.geom2])) for c in d.contact[: d.ncon]} if d.ncon else set()

    @staticmethod
    def touching(pairs: set[frozenset[str]], a: str, b: str) -> bool:
        return frozenset((a, b)) in pairs

    def get_state_dict(self) -> dict:
        return dict(episode=copy.deepcopy(self.episode), diverged=self.diverged)

    def set_state_dict(self, state: dict) -> None:
        self.episode = copy.deepcopy(state["episode"])
        self.diverged = state["diverged"]


@dataclass(frozen=True)
class Snapshot:
    """Everything needed to continue an episode exactly from a given step."""

    physics_state: np.ndarray  # mj_getState(mjSTATE_INTEGRATION)
    model_params: dict  # per-episode appearance (colours, lights, camera poses)
    step_count: int
    reset_next_step: bool
    task_state: dict


class BimanualEnvironment(control.Environment):
    """A ``dm_control`` control environment for a ``BimanualTask``.

    Adds to the parent: action validation before any physics (shape, dtype, finite values),
    divergence handling (a MuJoCo ``PhysicsError`` ends the episode as a failure with the last good
    state observed, nothing raised), success on the last step counting as termination, and
    ``snapshot()`` / ``restore()`` of the full simulator state.
    """

    _STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

    def __init__(self, task: BimanualTask, *, max_steps: int = C.DEFAULT_MAX_STEPS):
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        physics = task.make_physics()
        super().__init__(physics, task, control_timestep=C.CONTROL_DT, flat_observation=False,
                         legacy_step=True)
        self._step_limit = max_steps
        self.max_steps = max_steps

    # dm_control computes _step_limit from time_limit; we count control steps directly.
    def step(self, action) -> dm_env.TimeStep:
        if self._reset_next_step:
            return self.reset()
        action = self._validate_action(action)
        task: BimanualTask = self._task
        before = self._get_physics_state()
        from dm_control.rl.control import PhysicsError

        try:
            task.before_step(action, self._physics)
            self._physics.step(self._n_sub_steps)
            if not np.all(np.isfinite(self._physics.data.qpos)):
                raise PhysicsError("non-finite qpos")
        except PhysicsError:
            self._set_physics_state(before)
            task.diverged = True
        task.after_step(self._physics)
        reward = 0.0 if task.diverged else task.get_reward(self._physics)
        observation = task.get_observation(self._physics)
        self._step_count += 1
        discount = task.get_termination(self._physics)
        if discount is None and self._step_count >= self._step_limit:
            discount = 1.0
        if discount is not None:
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, observation)
        return dm_env.TimeStep(dm_env.StepType.MID, reward, 1.0, observation)

    def _validate_action(self, action) -> np.ndarray:
        spec = self.action_spec()
        arr = np.asarray(action)
        if arr.shape != spec.shape:
            raise ValueError(f"action must have shape {spec.shape} ({self._task.action_mode} mode), "
                             f"got {arr.shape}")
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)) \
                or arr.dtype == np.bool_:
            raise ValueError(f"action must be a real-valued array, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)
        if not np.all(np.isfinite(arr)):
            bad = np.flatnonzero(~np.isfinite(arr)).tolist()
            raise ValueError(f"action has non-finite entries (NaN/inf) at indices {bad}; no physics step taken")
        return arr

    def reset_to_episode(self, episode_seed: int) -> dm_env.TimeStep:
        """Reset into the episode that ``episode_seed`` builds (layout, appearance, instruction).

        The task's own random state is not advanced, so the episode sequence of ``reset()`` is
        unchanged by calls to this method."""
        if isinstance(episode_seed, bool) or not isinstance(episode_seed, (int, np.integer)) \
                or not 0 <= int(episode_seed) < 2**31 - 1:
            raise ValueError(f"episode_seed: expected an int in [0, 2**31 - 1), got {episode_seed!r}")
        state = self._task.random.get_state()
        self._task._forced_episode_seed = int(episode_seed)
        try:
            return self.reset()
        finally:
            self._task._forced_episode_seed = None
            self._task.random.set_state(state)

    # ------------------------------------------------------------------ snapshot / restore
    def _get_physics_state(self) -> np.ndarray:
        m, d = self._physics.model.ptr, self._physics.data.ptr
        state = np.empty(mujoco.mj_stateSize(m, self._STATE_SPEC))
        mujoco.mj_getState(m, d, state, self._STATE_SPEC)
        return state

    def _set_physics_state(self, state: np.ndarray) -> None:
        m, d = self._physics.model.ptr, self._physics.data.ptr
        mujoco.mj_setState(m, d, state, self._STATE_SPEC)
        mujoco.mj_forward(m, d)

    def snapshot(self) -> Snapshot:
        """Save the simulator and episode state; ``restore`` + the same actions replays exactly."""
        m = self._physics.model.ptr
        return Snapshot(
            physics_state=self._get_physics_state(),
            model_params={k: getattr(m, k).copy() for k in self._task._nominal},
            step_count=self._step_count,
            reset_next_step=self._reset_next_step,
            task_state=self._task.get_state_dict(),
        )

    def restore(self, snapshot: Snapshot) -> dm_env.TimeStep:
        """Return the env to ``snapshot`` and give the observation there (a MID time step)."""
        m = self._physics.model.ptr
        for k, v in snapshot.model_params.items():
            getattr(m, k)[:] = v
        self._task.set_state_dict(snapshot.task_state)
        self._set_physics_state(snapshot.physics_state)
        self._step_count = snapshot.step_count
        self._reset_next_step = snapshot.reset_next_step
        obs = self._task.get_observation(self._physics)
        step_type = dm_env.StepType.FIRST if snapshot.step_count == 0 else dm_env.StepType.MID
        return dm_env.TimeStep(step_type, None if step_type.first() else 0.0,
                               None if step_type.first() else 1.0, obs)

    @property
    def task(self) -> BimanualTask:
        return self._task

    def close(self):
        if self._task._renderer is not None:
            self._task._renderer.close()
        super().close()

    def __getstate__(self) -> Any:
        raise TypeError("BimanualEnvironment is not picklable; build it in the worker "
                        "(pass a factory to ParallelEnv)")

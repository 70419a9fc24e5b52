"""Task registry: name → task class and scripted-expert class (imported on first use).

Importing this module imports no simulator: ``TASKS`` is known before any task class loads (the
command line lists it without mujoco).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from pact_rl.envs.constants import ACTION_MODES, CAMERAS, DEFAULT_MAX_STEPS, VARIANTS, check_choice

if TYPE_CHECKING:
    from pact_rl.envs.base import BimanualEnvironment

_REGISTRY: dict[str, tuple[str, str]] = {
    "transfer_cube": ("pact_rl.envs.tasks.aloha:TransferCube",
                      "pact_rl.envs.experts.aloha:TransferCubeExpert"),
    "insertion": ("pact_rl.envs.tasks.aloha:Insertion",
                  "pact_rl.envs.experts.aloha:InsertionExpert"),
    "handover": ("pact_rl.envs.tasks.handover:Handover",
                 "pact_rl.envs.experts.handover:HandoverExpert"),
    "sorting": ("pact_rl.envs.tasks.sorting:Sorting",
                "pact_rl.envs.experts.sorting:SortingExpert"),
    "cleanup": ("pact_rl.envs.tasks.cleanup:Cleanup",
                "pact_rl.envs.experts.cleanup:CleanupExpert"),
}

TASKS: tuple[str, ...] = tuple(_REGISTRY)


def _load(path: str):
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


def task_class(task: str):
    check_choice("task", task, TASKS)
    return _load(_REGISTRY[task][0])


def make_dm_env(task: str, *, variant: str = "clean", cameras=CAMERAS, image_size: int = 96,
                action_mode: str = "joint", seed: int | None = None, instructions: str = "train",
                max_steps: int = DEFAULT_MAX_STEPS) -> BimanualEnvironment:
    """The raw dm_control environment of ``task``.

    Args:
        task: one of ``TASKS``.
        variant: ``"clean"`` or ``"randomized"`` (colours/textures, lighting, distractors, camera
            jitter, wider object placement).
        cameras: any subset of ``("top", "left_wrist", "right_wrist")``; only these are rendered.
        image_size: square image side in pixels.
        action_mode: ``"joint"`` (14-D) or ``"ee"`` (16-D); see ``pact_rl.envs.constants``.
        seed: seeds the task's random state; the same seed gives the same episodes.
        instructions: ``"train"`` templates or the held-out ``"unseen"`` phrasings.
        max_steps: episode limit in control steps (50 Hz); truncation at the limit.
    """
    check_choice("task", task, TASKS)
    check_choice("variant", variant, VARIANTS)
    check_choice("action_mode", action_mode, ACTION_MODES)
    if isinstance(cameras, str):
        cameras = (cameras,)
    for cam in cameras:
        check_choice("camera", cam, CAMERAS)
    from pact_rl.envs.base import BimanualEnvironment

    cls = task_class(task)
    t = cls(variant=variant, cameras=tuple(cameras), image_size=image_size,
            action_mode=action_mode, instructions=instructions, random=seed)
    return BimanualEnvironment(t, max_steps=max_steps)


def make_expert(env: BimanualEnvironment):
    """The scripted expert of ``env``'s task, bound to ``env`` (works in either action mode)."""
    return _load(_REGISTRY[env.task.name][1])(env)

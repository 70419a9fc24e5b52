"""dm_control bimanual tasks on the ALOHA ViperX rig, their scripted experts and TorchRL envs.

Public entry points: ``TASKS``, ``make_dm_env`` (raw dm_control env), ``make_env`` (TorchRL env in
TorchRL's VLA key layout) and ``make_expert``. Names resolve on first use: ``TASKS`` and the other
choices (``pact_rl.envs.constants``) come without importing mujoco or dm_control.
"""

from pact_rl._lazy import lazy_exports

_EXPORTS = {"constants": ("VARIANTS", "CAMERAS", "ACTION_MODES"),
            "registry": ("TASKS", "make_dm_env", "make_expert")}
__getattr__, __dir__, _ = lazy_exports(__name__, _EXPORTS, globals())


def make_env(task: str, **kwargs):
    """TorchRL env of ``task``; same arguments as ``make_dm_env`` (see ``BimanualEnv``)."""
    from pact_rl.envs.torchrl_env import BimanualEnv

    return BimanualEnv(task, **kwargs)


__all__ = ["TASKS", "VARIANTS", "CAMERAS", "ACTION_MODES", "make_dm_env", "make_env", "make_expert"]

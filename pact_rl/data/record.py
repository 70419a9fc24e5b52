"""Recording scripted-expert demonstrations as LeRobot v3.0 datasets, and replaying their states.

Per frame t the dataset holds the observation o_t (state, every camera as video), the action a_t
taken at o_t, ``next.reward`` / ``next.done`` / ``next.success`` after a_t (the raw env's stage
reward, as ACT), and ``sim.state``: MuJoCo's integration state at o_t
(``mj_getState(mjSTATE_INTEGRATION)``). The episode's env seed goes to ``meta/pact_rl.json``;
rebuilding the env with that seed regenerates the episode's layout and appearance, and
``restore_frame`` then puts the simulator back at any recorded frame, so replaying the recorded
actions from there reproduces the recording.

DART-style noise-injected demonstrations (``collect(..., action_noise=σ)``, ``pact-rl collect
--action-noise SIGMA``): at every control step the env executes the expert's command plus
ε ~ N(0, σ²) (radians, i.i.d. per arm joint; the two gripper channels stay clean), and the
``action`` column records the clean command — the expert's plan at that control step, through IK
from the joints the noise moved, so the label pulls the arm back to the plan. The executed command
goes to the extra per-frame feature ``sim.action`` (float64, only when σ > 0: without noise it is
``action``); replays use it (:func:`executed_actions`). The noise of an episode is drawn from
:func:`noise_rng` (its ``episode_seed`` and ``noise_seed``), so a dataset re-records identically;
``meta/pact_rl.json``'s ``env`` record holds ``action_noise`` (and ``noise_seed`` when σ > 0).
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pact_rl.data.lerobot import IMAGE_PREFIX, LeRobotDataset, LeRobotWriter, check_new_dataset_dir
from pact_rl.envs import CAMERAS, make_dm_env, make_expert
from pact_rl.envs import constants as C
from pact_rl.errors import UsageError

SIM_META = "meta/pact_rl.json"
EXECUTED_ACTION = "sim.action"  # the command the simulator executed, when it differs from ``action``
# the joint-mode channels the action noise perturbs: the 6 arm joints of each side, not the two
# grippers (normalized 0..1 open/close targets, not radians: noise there changes how hard a held
# object is squeezed, not the arm poses whose neighbourhood DART's labels are meant to cover)
NOISE_CHANNELS = np.r_[0:6, 7:13]


@dataclass
class CollectReport:
    root: str
    written: int
    discarded: int
    frames: int
    discarded_seeds: list[int]


def recording_features(env, cameras, action_mode, sim_dim: int, *, executed: bool = False) -> dict:
    """The LeRobot features of a recording of ``env`` (``executed``: with ``sim.action``, the
    commands that ran where they differ from the ``action`` labels: action noise, DAgger)."""
    s = env.task.image_size
    names = list(C.JOINT_NAMES if action_mode == "joint" else C.EE_NAMES)
    feats = {
        "observation.state": {"dtype": "float32", "shape": [14], "names": list(C.JOINT_NAMES)},
        "action": {"dtype": "float32", "shape": [len(names)], "names": names},
    }
    # only with action noise: a clean recording keeps its schema (and so its fingerprint and feature
    # caches), and executed_actions reads clean and older datasets alike from "action"; float64: the
    # exact command the env stepped with, so a replay reproduces the recorded states bit for bit
    if executed:
        feats[EXECUTED_ACTION] = {"dtype": "float64", "shape": [len(names)], "names": names}
    for cam in cameras:
        feats[IMAGE_PREFIX + cam] = {"dtype": "video", "shape": [s, s, 3],
                                     "names": ["height", "width", "channels"]}
    feats["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
    feats["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    feats["sim.state"] = {"dtype": "float64", "shape": [sim_dim], "names": None}
    return feats


def noise_rng(episode_seed: int, noise_seed: int = 0) -> np.random.Generator:
    """The generator of one episode's action noise: a function of the episode (its
    ``episode_seed``, recorded in ``meta/pact_rl.json``) and of ``noise_seed``."""
    return np.random.default_rng([int(noise_seed), int(episode_seed)])


def executed_actions(columns: dict) -> np.ndarray:
    """The commands the simulator executed in a recorded episode (``episode_columns``): float64
    ``[T, d_a]``, ``sim.action`` where the recording injected action noise, else ``action``. Replay
    these from ``restore_frame`` to reproduce the recorded states; ``action`` is the label."""
    return np.asarray(columns[EXECUTED_ACTION] if EXECUTED_ACTION in columns else columns["action"],
                      dtype=np.float64)


def record_episode(env, *, action_noise: float = 0.0, noise_seed: int = 0) -> tuple[dict, dict, bool]:
    """Run the expert once; (columns, videos, success) of the episode.

    With ``action_noise`` σ > 0 (joint mode) the env executes the expert's command plus
    ε ~ N(0, σ²) on the arm joints (:data:`NOISE_CHANNELS`, from :func:`noise_rng`), the
    ``action`` column holds the clean command and ``sim.action`` the executed one. The expert
    only ever sees the observations: its plan is indexed by control step, and each command is that
    step's target through IK from the current (noise-moved) joints, never the noisy command.
    """
    noisy = check_action_noise(action_noise, env.task.action_mode) > 0
    expert = make_expert(env)
    ts = env.reset()
    rng = noise_rng(env.task.episode.episode_seed, noise_seed) if noisy else None
    cams = env.task.cameras
    keys = ("observation.state", "action", "next.reward", "next.done", "next.success", "sim.state")
    cols = {k: [] for k in keys + ((EXECUTED_ACTION,) if noisy else ())}
    vids = {cam: [] for cam in cams}
    while not ts.last():
        cols["sim.state"].append(env._get_physics_state())
        cols["observation.state"].append(ts.observation["state"])
        for cam in cams:
            vids[cam].append(ts.observation["images"][cam])
        action = expert.act(ts)  # the clean command: the label
        executed = action
        if noisy:
            executed = np.array(action, dtype=np.float64)
            executed[NOISE_CHANNELS] += rng.normal(0.0, action_noise, len(NOISE_CHANNELS))
            cols[EXECUTED_ACTION].append(executed)
        ts = env.step(executed)
        cols["action"].append(action)
        cols["next.reward"].append(ts.reward)
        cols["next.done"].append(ts.last())
        cols["next.success"].append(bool(ts.observation["success"]))
    columns = {k: np.asarray(v) for k, v in cols.items()}
    videos = {IMAGE_PREFIX + cam: np.stack(v) for cam, v in vids.items()}
    return columns, videos, bool(ts.observation["success"])


def check_action_noise(action_noise, action_mode: str = "joint") -> float:
    """``action_noise`` as a float when it is a finite standard deviation >= 0 (radians);
    otherwise ``UsageError`` naming ``action_noise`` (also for σ > 0 in ``ee`` mode, whose actions
    are poses, not joint angles)."""
    expected = "a standard deviation >= 0 in radians"
    if isinstance(action_noise, bool) or not isinstance(action_noise, numbers.Real):
        raise UsageError("action_noise", expected, action_noise)
    sigma = float(action_noise)
    if not math.isfinite(sigma) or sigma < 0:
        raise UsageError("action_noise", expected, action_noise)
    if sigma > 0 and action_mode == "ee":
        raise UsageError("action_noise", "0 with action_mode 'ee' (the noise is injected on joint angles: "
                                         "record with action_mode 'joint')", action_noise)
    return sigma


def collect(task: str, *, out: str | Path, episodes: int, variant: str = "clean",
            action_mode: str = "joint", seed: int = 0, cameras=CAMERAS, image_size: int = 96,
            max_attempts: int | None = None, progress: bool = False, action_noise: float = 0.0,
            noise_seed: int = 0, **writer_kwargs) -> CollectReport:
    """Record ``episodes`` successful expert episodes (seeds ``seed, seed+1, ...``).

    Failed episodes are discarded (and counted); at most ``max_attempts`` (default
    ``2 * episodes + 10``) seeds are tried, after which a ``RuntimeError`` reports the shortfall
    — the episodes written so far stay in a valid, finalized dataset.

    ``action_noise`` σ > 0 (radians, joint mode): DART-style noise-injected demonstrations — the
    env executes the expert's command plus N(0, σ²) noise per arm joint, ``action`` records the
    clean command and ``sim.action`` the executed one (see the module docstring); each episode's
    noise comes from its ``episode_seed`` and ``noise_seed``. ``meta/pact_rl.json``'s ``env``
    record holds ``action_noise`` (and ``noise_seed`` when σ > 0).

    Checked before anything is built or written (``pact_rl.errors.UsageError``, naming the
    argument): ``episodes`` >= 1, ``image_size`` >= ``MIN_IMAGE_SIZE``, ``action_noise`` a
    finite number >= 0 (0 in ``ee`` mode), ``noise_seed`` an integer >= 0, ``out`` new or an
    empty folder (``OutputExistsError``; what is there stays); the task, variant, action mode and
    cameras as ``make_dm_env`` checks them.
    """
    for name, value, low in (("episodes", episodes, 1), ("image_size", image_size, C.MIN_IMAGE_SIZE),
                             ("noise_seed", noise_seed, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise UsageError(name, f"an integer >= {low}", value)
    sigma = check_action_noise(action_noise, action_mode)
    check_new_dataset_dir(out, field="out")
    cameras = tuple(cameras)
    max_attempts = max_attempts or 2 * episodes + 10
    # action_noise sits in the env record, which training copies into the policy's record (the
    # evaluation's task check reads only its "task": a policy of a noisy dataset evaluates as any)
    env_cfg = dict(task=task, variant=variant, action_mode=action_mode, cameras=list(cameras),
                   image_size=image_size, action_noise=sigma, **({"noise_seed": noise_seed} if sigma else {}))
    probe = make_dm_env(task, variant=variant, action_mode=action_mode, cameras=cameras,
                        image_size=image_size, seed=seed)
    sim_dim = len(probe._get_physics_state())
    features = recording_features(probe, cameras, action_mode, sim_dim, executed=sigma > 0)
    writer = LeRobotWriter(out, fps=C.FPS, features=features,
                           robot_type="aloha_viperx_bimanual_sim", **writer_kwargs)
    probe.close()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="ep", desc=f"collect {task}/{variant}/{action_mode}"
                                                     + (f" σ={sigma:g}" if sigma else ""))
    records, discarded, frames, s = [], [], 0, seed
    try:
        while len(records) < episodes and s < seed + max_attempts:
            env = make_dm_env(task, variant=variant, action_mode=action_mode, cameras=cameras,
                              image_size=image_size, seed=s)
            columns, videos, success = record_episode(env, action_noise=sigma, noise_seed=noise_seed)
            if success:
                idx = writer.add_episode(columns, videos, str(env.task.episode.instruction))
                records.append({"episode_index": idx, "seed": s,
                                "episode_seed": env.task.episode.episode_seed})
                frames += len(columns["action"])
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(frames=frames, discarded=len(discarded))
            else:
                discarded.append(s)
            env.close()
            s += 1
    finally:
        if bar is not None:
            bar.close()
        root = writer.finalize()
        (root / SIM_META).write_text(json.dumps({"env": env_cfg, "episodes": records}, indent=2))
    report = CollectReport(root=str(root), written=len(records), discarded=len(discarded),
                           frames=frames, discarded_seeds=discarded)
    if len(records) < episodes:
        raise RuntimeError(f"only {len(records)} of {episodes} expert episodes succeeded in "
                           f"{max_attempts} attempts (discarded seeds {discarded}); the dataset at "
                           f"{root} holds the {len(records)} that did")
    return report


def restore_frame(dataset: LeRobotDataset, episode: int, frame: int, env=None):
    """Put a simulator at ``frame`` of recorded ``episode``; returns ``(env, timestep)``.

    ``env`` (optional) must have been built for this dataset's task; by default one is built from
    ``meta/pact_rl.json`` with the episode's seed. Step it with :func:`executed_actions` of the
    episode's columns to replay the recording (its ``action`` column is the label, which differs
    from what ran where the dataset was recorded with action noise).
    """
    meta_path = dataset.root / SIM_META
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path} is missing: this dataset was not recorded by pact-rl, "
                                "so it has no simulator states")
    meta = json.loads(meta_path.read_text())
    rec = meta["episodes"][episode]
    cfg = meta["env"]
    env = env or make_dm_env(cfg["task"], variant=cfg["variant"], action_mode=cfg["action_mode"],
                             cameras=tuple(cfg["cameras"]), image_size=cfg["image_size"])
    env.task._random = np.random.RandomState(rec["seed"])
    env.reset()  # regenerates the episode's layout, appearance and instruction
    if env.task.episode.episode_seed != rec["episode_seed"]:
        raise RuntimeError(f"episode {episode}: rebuilt episode_seed {env.task.episode.episode_seed} "
                           f"!= recorded {rec['episode_seed']}")
    cols = dataset.episode_columns(episode, decode_video=False)
    if not 0 <= frame < len(cols["sim.state"]):
        raise IndexError(f"frame {frame} out of range for episode {episode} "
                         f"({len(cols['sim.state'])} frames)")
    snap = replace(env.snapshot(), physics_state=cols["sim.state"][frame], step_count=frame)
    return env, env.restore(snap)


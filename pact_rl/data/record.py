"""Recording scripted-expert demonstrations as LeRobot v3.0 datasets, and replaying their states.

Per frame t the dataset holds the observation o_t (state, every camera as video), the action a_t
taken at o_t, ``next.reward`` / ``next.done`` / ``next.success`` after a_t (the raw env's stage
reward, as ACT), and ``sim.state``: MuJoCo's integration state at o_t
(``mj_getState(mjSTATE_INTEGRATION)``). The episode's env seed goes to ``meta/pact_rl.json``;
rebuilding the env with that seed regenerates the episode's layout and appearance, and
``restore_frame`` then puts the simulator back at any recorded frame, so replaying the recorded
actions from there reproduces the recording.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pact_rl.data.lerobot import IMAGE_PREFIX, LeRobotDataset, LeRobotWriter, check_new_dataset_dir
from pact_rl.envs import CAMERAS, make_dm_env, make_expert
from pact_rl.envs import constants as C
from pact_rl.errors import UsageError

SIM_META = "meta/pact_rl.json"


@dataclass
class CollectReport:
    root: str
    written: int
    discarded: int
    frames: int
    discarded_seeds: list[int]


def _features(env, cameras, action_mode, sim_dim: int) -> dict:
    s = env.task.image_size
    names = list(C.JOINT_NAMES if action_mode == "joint" else C.EE_NAMES)
    feats = {
        "observation.state": {"dtype": "float32", "shape": [14], "names": list(C.JOINT_NAMES)},
        "action": {"dtype": "float32", "shape": [len(names)], "names": names},
    }
    for cam in cameras:
        feats[IMAGE_PREFIX + cam] = {"dtype": "video", "shape": [s, s, 3],
                                     "names": ["height", "width", "channels"]}
    feats["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
    feats["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    feats["sim.state"] = {"dtype": "float64", "shape": [sim_dim], "names": None}
    return feats


def record_episode(env) -> tuple[dict, dict, bool]:
    """Run the expert once; (columns, videos, success) of the episode."""
    expert = make_expert(env)
    ts = env.reset()
    cams = env.task.cameras
    cols = {k: [] for k in ("observation.state", "action", "next.reward", "next.done",
                            "next.success", "sim.state")}
    vids = {cam: [] for cam in cams}
    while not ts.last():
        cols["sim.state"].append(env._get_physics_state())
        cols["observation.state"].append(ts.observation["state"])
        for cam in cams:
            vids[cam].append(ts.observation["images"][cam])
        action = expert.act(ts)
        ts = env.step(action)
        cols["action"].append(action)
        cols["next.reward"].append(ts.reward)
        cols["next.done"].append(ts.last())
        cols["next.success"].append(bool(ts.observation["success"]))
    columns = {k: np.asarray(v) for k, v in cols.items()}
    videos = {IMAGE_PREFIX + cam: np.stack(v) for cam, v in vids.items()}
    return columns, videos, bool(ts.observation["success"])


def collect(task: str, *, out: str | Path, episodes: int, variant: str = "clean",
            action_mode: str = "joint", seed: int = 0, cameras=CAMERAS, image_size: int = 96,
            max_attempts: int | None = None, progress: bool = False, **writer_kwargs) -> CollectReport:
    """Record ``episodes`` successful expert episodes (seeds ``seed, seed+1, ...``).

    Failed episodes are discarded (and counted); at most ``max_attempts`` (default
    ``2 * episodes + 10``) seeds are tried, after which a ``RuntimeError`` reports the shortfall
    — the episodes written so far stay in a valid, finalized dataset.

    Checked before anything is built or written (``pact_rl.errors.UsageError``, naming the
    argument): ``episodes`` >= 1, ``image_size`` >= ``MIN_IMAGE_SIZE``, ``out`` new or an empty
    folder (``OutputExistsError``; what is there stays); the task, variant, action mode and
    cameras as ``make_dm_env`` checks them.
    """
    for name, value, low in (("episodes", episodes, 1), ("image_size", image_size, C.MIN_IMAGE_SIZE)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise UsageError(name, f"an integer >= {low}", value)
    check_new_dataset_dir(out, field="out")
    cameras = tuple(cameras)
    max_attempts = max_attempts or 2 * episodes + 10
    env_cfg = dict(task=task, variant=variant, action_mode=action_mode, cameras=list(cameras),
                   image_size=image_size)
    probe = make_dm_env(task, variant=variant, action_mode=action_mode, cameras=cameras,
                        image_size=image_size, seed=seed)
    sim_dim = len(probe._get_physics_state())
    writer = LeRobotWriter(out, fps=C.FPS, features=_features(probe, cameras, action_mode, sim_dim),
                           robot_type="aloha_viperx_bimanual_sim", **writer_kwargs)
    probe.close()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="ep", desc=f"collect {task}/{variant}/{action_mode}")
    records, discarded, frames, s = [], [], 0, seed
    try:
        while len(records) < episodes and s < seed + max_attempts:
            env = make_dm_env(task, variant=variant, action_mode=action_mode, cameras=cameras,
                              image_size=image_size, seed=s)
            columns, videos, success = record_episode(env)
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
    ``meta/pact_rl.json`` with the episode's seed.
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


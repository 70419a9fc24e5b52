"""Per-frame masks of the task's objects in a recorded dataset, from MuJoCo's segmentation render.

A dataset recorded by ``pact-rl collect`` stores each frame's simulator state (``sim.state``) and
each episode's env seed (``meta/pact_rl.json``). For every frame of an episode this module rebuilds
the episode's env (:func:`pact_rl.data.record.restore_frame`, which checks the rebuilt
``episode_seed``), sets the recorded state, renders the camera's segmentation
(:class:`pact_rl.envs.renderer.SegmentationRenderer`, the RGB renderer's fast settings and geom
groups) and marks the pixels whose geom is one of the task's object geoms
(:func:`object_geoms`: every visible geom of the task's props — the red cube for
``transfer_cube``, the peg and the socket for ``insertion``; the randomized variant's distractors
are not objects). The result per episode and camera is a bool mask ``[T, S, S]``, rows top to
bottom as the recorded frames.

The masks are for training-time losses and evaluation only (e.g. ``recipes/train_codec.py``'s
``loss.object_weight``, its ``psnr_object``); nothing at inference reads them.

Cache: one directory per (dataset, image size)::

    <cache_root>/object-masks-<fingerprint[:16]>/
        meta.json                        fingerprint, dataset root, size, object geoms, format
        <camera>/episode_<i:06d>.npy     np.packbits(mask, axis=-1): uint8 [T, S, ceil(S / 8)]

``<cache_root>`` is :func:`pact_rl.data.cache.default_cache_root` (``$PACT_RL_CACHE`` or
``~/.cache/pact_rl``). The fingerprint hashes :func:`pact_rl.data.cache.dataset_fingerprint`
(``meta/info.json`` + every episode's metadata row), the contents of ``meta/pact_rl.json`` (env
config and seeds), the size, the format version and MuJoCo's version, so re-recording the dataset
or asking for another size gives another directory. Episodes are rendered on first request and
each file is written atomically (temporary file + rename), so an interrupted build leaves only
complete files; builders serialize on ``<dir>.lock`` (``fcntl.flock``). A codec training run
therefore renders each episode once, and a later run (or the held-out evaluation) reuses it.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pact_rl.data.cache import _locked, _write_json_atomic, canonical_json, dataset_fingerprint, default_cache_root
from pact_rl.data.lerobot import LeRobotDataset, open_dataset
from pact_rl.errors import UsageError

__all__ = ["MASK_FORMAT", "object_geoms", "ObjectSegmenter", "render_episode_masks", "ObjectMasks",
           "mask_fingerprint"]

MASK_FORMAT = 1
CACHE_NAME = "object-masks"
_VISIBLE_GROUPS = (0, 1, 2)  # what the renderers draw (pact_rl.envs.renderer)


def object_geoms(task, model) -> tuple[int, ...]:
    """Geom ids of the task's objects: every visible geom (groups 0-2) of the bodies
    :func:`pact_rl.envs.projection.task_object_bodies` names (the props with a free joint, without
    the randomized variant's distractors) and of their descendant bodies. ``transfer_cube``: the
    cube ``red_box``; ``insertion``: ``red_peg`` and the four socket walls."""
    from pact_rl.envs.projection import task_object_bodies

    roots = {model.body(name).id for name in task_object_bodies(task, model)}
    out = []
    for g in range(model.ngeom):
        if model.geom_group[g] not in _VISIBLE_GROUPS:
            continue
        b = int(model.geom_bodyid[g])
        while b > 0 and b not in roots:
            b = int(model.body_parentid[b])
        if b in roots:
            out.append(g)
    return tuple(out)


class ObjectSegmenter:
    """Object masks of a live simulator: ``masks(data)`` -> ``{camera: bool [size, size]}``, true
    where the geom drawn is one of the task's object geoms (:func:`object_geoms`).

    Args:
        task: the env's task (``env.task``); model: its ``mujoco.MjModel`` (``env.physics.model.ptr``).
        cameras: cameras to render; size: the masks' side in pixels.

    Owns a :class:`pact_rl.envs.renderer.SegmentationRenderer` (a GL context): ``close()`` it.
    """

    def __init__(self, task, model, cameras: Sequence[str], size: int):
        from pact_rl.envs.renderer import SegmentationRenderer

        self.cameras = tuple(cameras)
        self.geoms = object_geoms(task, model)
        self._is_object = np.zeros(model.ngeom + 1, dtype=bool)  # indexed by geom id + 1 (0: no geom)
        self._is_object[np.asarray(self.geoms, dtype=np.int64) + 1] = True
        self._renderer = SegmentationRenderer(model, self.cameras, _check_size(size))

    def masks(self, data) -> dict[str, np.ndarray]:
        """``{camera: bool [size, size]}`` at ``data``'s current state (rows top to bottom)."""
        return {c: self._is_object[ids + 1] for c, ids in self._renderer.render(data).items()}

    def close(self) -> None:
        self._renderer.close()


def _sim_meta(dataset: LeRobotDataset) -> dict:
    from pact_rl.data.record import SIM_META

    path = Path(dataset.root) / SIM_META
    if not path.is_file():
        raise UsageError("root", f"a dataset recorded by pact-rl collect (with {SIM_META}: the simulator "
                                 "states and env seeds the object masks are rendered from)", str(dataset.root))
    return json.loads(path.read_text())


def _check_size(size) -> int:
    from pact_rl.envs.constants import MIN_IMAGE_SIZE

    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < MIN_IMAGE_SIZE:
        raise UsageError("size", f"an integer >= {MIN_IMAGE_SIZE} (the mask's side in pixels)", size)
    return int(size)


def _check_cameras(dataset: LeRobotDataset, cameras) -> list[str]:
    from pact_rl.envs.constants import CAMERAS

    cams = list(dataset.cameras if cameras is None else ([cameras] if isinstance(cameras, str) else cameras))
    bad = [c for c in cams if c not in CAMERAS]
    if not cams or bad or len(set(cams)) != len(cams):
        raise UsageError("cameras", f"distinct cameras among {list(CAMERAS)}", cams)
    return cams


def render_episode_masks(dataset: LeRobotDataset, episode: int, cameras: Sequence[str], size: int,
                         env=None) -> dict[str, np.ndarray]:
    """Render the object masks of one recorded episode (no cache).

    Args:
        dataset: an opened dataset recorded by ``pact-rl collect`` (``sim.state`` column and
            ``meta/pact_rl.json``).
        episode: the episode index.
        cameras: cameras to render (any of the suite's, recorded or not).
        size: the masks' side in pixels (the recorded image size to match the frames; another size
            renders the same views at that resolution).
        env: optional raw env built for this dataset's task and variant (e.g. ``make_dm_env(task,
            cameras=())``, reused across episodes); default: one built here and closed after.

    Returns:
        ``{camera: bool [T, size, size]}``: ``True`` where an object geom (:func:`object_geoms`)
        is the geom drawn at frame ``t``'s recorded state.
    """
    from pact_rl.data.record import restore_frame
    from pact_rl.envs import make_dm_env

    size = _check_size(size)
    cfg = _sim_meta(dataset)["env"]
    own = env is None
    if own:
        env = make_dm_env(cfg["task"], variant=cfg["variant"], action_mode=cfg["action_mode"], cameras=(),
                          image_size=size)
    try:
        restore_frame(dataset, episode, 0, env=env)  # the episode's layout and appearance; checks its seed
        states = dataset.episode_columns(episode, decode_video=False)["sim.state"]
        segmenter = ObjectSegmenter(env.task, env.physics.model.ptr, cameras, size)
        out = {c: np.zeros((len(states), size, size), dtype=bool) for c in cameras}
        try:
            for t, state in enumerate(states):
                env._set_physics_state(state)  # mj_setState + mj_forward
                for c, m in segmenter.masks(env.physics.data.ptr).items():
                    out[c][t] = m
        finally:
            segmenter.close()
    finally:
        if own:
            env.close()
    return out


def mask_fingerprint(dataset: LeRobotDataset, size: int) -> str:
    """sha256 (hex) of what the masks depend on: the dataset fingerprint, its ``meta/pact_rl.json``,
    ``size``, :data:`MASK_FORMAT` and the MuJoCo version."""
    import mujoco

    return hashlib.sha256(canonical_json({
        "format": MASK_FORMAT, "dataset": dataset_fingerprint(dataset), "sim_meta": _sim_meta(dataset),
        "size": _check_size(size), "mujoco": mujoco.__version__}).encode()).hexdigest()


class ObjectMasks:
    """The object masks of a dataset at one size, rendered on first request and cached on disk.

    Args:
        dataset: an opened dataset, or its root, recorded by ``pact-rl collect``.
        size: the masks' side in pixels; default the recorded image size (``meta/pact_rl.json``).
        cache_root: where caches live (default :func:`pact_rl.data.cache.default_cache_root`).
        progress: show a progress bar while rendering episodes.

    Attributes:
        root: the cache directory; ``size``; ``fingerprint``; ``rendered``: how many (episode,
            camera) files this object rendered (0: everything came from the cache).
    """

    def __init__(self, dataset: LeRobotDataset | str | os.PathLike, *, size: int | None = None,
                 cache_root: str | os.PathLike | None = None, progress: bool = False):
        self.dataset = dataset if isinstance(dataset, LeRobotDataset) else open_dataset(dataset)
        meta = _sim_meta(self.dataset)
        self.size = _check_size(meta["env"]["image_size"] if size is None else size)
        self.task = meta["env"]["task"]
        self.fingerprint = mask_fingerprint(self.dataset, self.size)
        cache_root = Path(cache_root) if cache_root is not None else default_cache_root()
        self.root = cache_root / f"{CACHE_NAME}-{self.fingerprint[:16]}"
        self.progress = progress
        self.rendered = 0
        self._env = None

    def _path(self, camera: str, episode: int) -> Path:
        return self.root / camera / f"episode_{episode:06d}.npy"

    def _read(self, path: Path, length: int) -> np.ndarray | None:
        try:
            packed = np.load(path)
        except (OSError, ValueError):
            return None
        if packed.dtype != np.uint8 or packed.shape != (length, self.size, (self.size + 7) // 8):
            return None
        return np.unpackbits(packed, axis=-1, count=self.size).astype(bool)

    def episodes(self, episodes: Sequence[int], cameras: Sequence[str] | None = None) -> dict[tuple[int, str], np.ndarray]:
        """``{(episode, camera): bool [T, size, size]}`` for every episode x camera asked for,
        rendering (and caching) those not cached yet. ``cameras``: default the dataset's."""
        cams = _check_cameras(self.dataset, cameras)
        eps = [int(e) for e in episodes]
        bad = [e for e in eps if not 0 <= e < self.dataset.num_episodes]
        if bad:
            raise UsageError("episodes", f"episode indices in 0..{self.dataset.num_episodes - 1}", bad)
        out, missing = {}, []
        for e in eps:
            length = int(self.dataset.episodes[e]["length"])
            for c in cams:
                m = self._read(self._path(c, e), length)
                if m is None:
                    missing.append((e, c))
                else:
                    out[(e, c)] = m
        if missing:
            out.update(self._build(missing))
        return {(e, c): out[(e, c)] for e in eps for c in cams}

    def _build(self, missing: list[tuple[int, str]]) -> dict[tuple[int, str], np.ndarray]:
        from pact_rl.envs import make_dm_env

        by_episode: dict[int, list[str]] = {}
        for e, c in missing:
            by_episode.setdefault(e, []).append(c)
        out = {}
        with _locked(self.root.with_name(self.root.name + ".lock")):
            self.root.mkdir(parents=True, exist_ok=True)
            meta_file = self.root / "meta.json"
            if not meta_file.exists():
                env_cfg = _sim_meta(self.dataset)["env"]
                _write_json_atomic(meta_file, {
                    "format": MASK_FORMAT, "fingerprint": self.fingerprint, "size": self.size,
                    "dataset_root": str(Path(self.dataset.root).resolve()),
                    "dataset_fingerprint": dataset_fingerprint(self.dataset), "task": env_cfg["task"],
                    "variant": env_cfg["variant"], "storage": "np.packbits(mask, axis=-1) per camera/episode"})
            bar = None
            if self.progress:
                from tqdm import tqdm

                bar = tqdm(total=len(by_episode), desc=f"object masks {self.size}px", unit="ep")
            env = None
            try:
                for e, cams in by_episode.items():
                    length = int(self.dataset.episodes[e]["length"])
                    todo = []
                    for c in cams:  # another process may have rendered it while this one waited
                        m = self._read(self._path(c, e), length)
                        if m is None:
                            todo.append(c)
                        else:
                            out[(e, c)] = m
                    if todo:
                        if env is None:
                            cfg = _sim_meta(self.dataset)["env"]
                            env = make_dm_env(cfg["task"], variant=cfg["variant"], action_mode=cfg["action_mode"],
                                              cameras=(), image_size=self.size)
                        masks = render_episode_masks(self.dataset, e, todo, self.size, env=env)
                        for c, m in masks.items():
                            if len(m) != length:
                                raise RuntimeError(f"episode {e}: {len(m)} sim states, meta/episodes says {length}")
                            path = self._path(c, e)
                            path.parent.mkdir(parents=True, exist_ok=True)
                            tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npy")
                            np.save(tmp, np.packbits(m, axis=-1))
                            os.replace(tmp, path)
                            out[(e, c)] = m
                            self.rendered += 1
                    if bar is not None:
                        bar.update(1)
            finally:
                if env is not None:
                    env.close()
                if bar is not None:
                    bar.close()
        return out

    def stack(self, episodes: Sequence[int], cameras: Sequence[str] | None = None) -> np.ndarray:
        """The masks of ``episodes`` x ``cameras`` concatenated episode-major, camera-minor, frames in
        order (the order ``recipes/train_codec.py``'s ``load_frames`` stacks the frames in):
        bool ``[N, size, size]``."""
        cams = _check_cameras(self.dataset, cameras)
        masks = self.episodes(episodes, cams)
        parts = [masks[(int(e), c)] for e in episodes for c in cams]
        return np.concatenate(parts) if parts else np.zeros((0, self.size, self.size), dtype=bool)

    def __repr__(self) -> str:
        return f"ObjectMasks(root={str(self.root)!r}, task={self.task!r}, size={self.size})"

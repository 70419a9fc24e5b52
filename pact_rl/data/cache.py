"""Memory-mapped cache of a frozen image encoder's per-frame outputs over a LeRobot dataset.

The patch-feature extractor and the codec encoder are frozen while the world model trains, so
their outputs on every recorded frame are computed once and stored on disk; training windows are
then gathered from the cache and raw video is decoded only while it is built.

Layout: one directory per (dataset, encoder weights + config, cameras, dtype)::

    <cache_root>/<name>-<fingerprint[:16]>/
        meta.json          fingerprints, cameras, shapes, dtype, "complete" (written last)
        <camera>.mmap      raw array [num_frames, *feature_shape] per camera, rows in the
                           dataset's global LeRobot ``index`` order

``<cache_root>`` is ``$PACT_RL_CACHE`` or ``~/.cache/pact_rl``. ``fingerprint`` hashes the
encoder fingerprint (``encoder_fingerprint``: weights, config, class), the dataset fingerprint
(``dataset_fingerprint``: ``meta/info.json`` and every episode's metadata row), the cameras and the
dtype. ``FeatureCache.open_or_build`` reuses a complete cache with the same fingerprint and builds
one otherwise, so changing the weights, the config or re-recording the dataset gives a new
directory. Old directories are left in place (another run may still use them);
``FeatureCache.prune`` deletes the other caches of the same name.

Crash safety: ``meta.json`` is written with ``"complete": false`` before any feature and replaced
(atomically) by one with ``"complete": true`` after the last; a directory without a complete
``meta.json`` is a half-built cache and is deleted and rebuilt, never read. Builders of the same
cache serialize on ``<name>-<fingerprint[:16]>.lock`` (``fcntl.flock``), so concurrent runs
(e.g. data-parallel ranks) build it once and the others reuse it.

``CachedFrameSource`` serves the cache through ``pact_rl.data.windows.FrameSource``: features
under ``("observation", "features", <camera>)`` instead of decoded images, the other entries as
``DecodedFrameSource`` gives them.
"""

from __future__ import annotations

import dataclasses
import enum
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
from collections.abc import Sequence
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
from tensordict import MemoryMappedTensor, NonTensorData, NonTensorStack, TensorDictBase

from pact_rl.data.lerobot import IMAGE_PREFIX, DatasetFormatError, LeRobotDataset
from pact_rl.data.windows import LANGUAGE_KEY, WindowSpec, _plan_selection, check_frames

logger = logging.getLogger(__name__)

CACHE_ENV = "PACT_RL_CACHE"
FORMAT_VERSION = 1
META_FILE = "meta.json"
_DIR_RE = r"^{name}-[0-9a-f]{{16}}$"


def default_cache_root() -> Path:
    """``$PACT_RL_CACHE`` when set (and not empty), else ``~/.cache/pact_rl``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "pact_rl"


# --------------------------------------------------------------------------------- fingerprints
def _json_default(obj):
    """JSON form of the non-JSON values a config may hold; anything else is an error (a repr with
    a memory address would make the fingerprint differ between runs)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (np.generic, np.ndarray)):
        return obj.tolist()
    if isinstance(obj, (torch.dtype, torch.device, Path)):
        return str(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"config value {obj!r} of type {type(obj).__name__} has no canonical JSON form; "
                    "use numbers, strings, lists, dicts, dataclasses, enums, paths or torch dtypes")


def canonical_json(obj) -> str:
    """Canonical JSON of ``obj`` (a dict, a dataclass instance, ...): sorted keys, no whitespace,
    ASCII only, tuples as lists. Equal configs give equal strings."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      default=_json_default)


def _qualname(obj) -> str:
    cls = type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def encoder_fingerprint(encoder: torch.nn.Module, config) -> str:
    """sha256 (hex) of an encoder's class, config and weights.

    Args:
        encoder: the frozen encoder; its ``state_dict()`` (parameters and buffers) is hashed entry
            by entry in sorted name order: name, dtype, shape and the raw bytes of the tensor
            (non-tensor extra state by its canonical JSON).
        config: a dict or a dataclass instance describing whatever else changes the outputs
            (input size, normalization, which layer is read, ...), hashed as canonical JSON.

    Returns:
        64 hex digits; equal for the same class, config and weights on any device.
    """
    h = hashlib.sha256()
    h.update(f"class={_qualname(encoder)}\nconfig={canonical_json(config)}\n".encode())
    state = encoder.state_dict()
    for name in sorted(state):
        value = state[name]
        if isinstance(value, torch.Tensor):
            t = value.detach().to("cpu").contiguous()
            h.update(f"{name}|{t.dtype}|{list(t.shape)}\n".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy())
        else:
            h.update(f"{name}|extra|{canonical_json(value)}\n".encode())
    return h.hexdigest()


def dataset_fingerprint(dataset: LeRobotDataset) -> str:
    """sha256 (hex) of a dataset's ``meta/info.json`` and every episode's metadata row.

    The rows hold each episode's index, length, global index range, data/video file indices,
    video time spans and per-episode feature statistics, so re-recording the dataset (even with
    the same episode lengths) changes the fingerprint. Only metadata is read: no video, no frame
    data.
    """
    h = hashlib.sha256()
    info = json.loads((Path(dataset.root) / "meta" / "info.json").read_text())
    h.update(f"info={canonical_json(info)}\n".encode())
    for ep in dataset.episodes:
        h.update(f"episode={canonical_json(ep)}\n".encode())
    return h.hexdigest()


# --------------------------------------------------------------------------------- cache
def _dtype_from_str(name: str) -> torch.dtype:
    dtype = getattr(torch, name.removeprefix("torch."), None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"unknown torch dtype {name!r}")
    return dtype


def _write_json_atomic(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@contextmanager
def _locked(path: Path):
    """Exclusive ``flock`` on ``path`` (created if missing) for the duration of the block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


class FeatureCache:
    """A complete feature cache on disk (open one with ``FeatureCache.open_or_build``).

    Attributes:
        root: the cache directory.
        meta: the contents of its ``meta.json``.
        built: whether this ``open_or_build`` call built it (``False``: an existing one was reused).
        features: ``{camera: MemoryMappedTensor [num_frames, *feature_shape]}``, read-only by
            convention, rows in the dataset's global ``index`` order.
    """

    def __init__(self, root: str | Path, meta: dict, *, built: bool = False):
        self.root = Path(root)
        self.meta = meta
        self.built = built
        dtype = _dtype_from_str(meta["dtype"])
        self.features: dict[str, MemoryMappedTensor] = {
            cam: MemoryMappedTensor.from_filename(self.root / c["file"], dtype=dtype,
                                                  shape=torch.Size(c["shape"]))
            for cam, c in meta["cameras"].items()}

    # -- properties
    @property
    def fingerprint(self) -> str:
        return self.meta["fingerprint"]

    @property
    def encoder_fingerprint(self) -> str:
        return self.meta["encoder_fingerprint"]

    @property
    def dataset_fingerprint(self) -> str:
        return self.meta["dataset_fingerprint"]

    @property
    def name(self) -> str:
        return self.meta["name"]

    @property
    def cameras(self) -> list[str]:
        return list(self.meta["cameras"])

    @property
    def num_frames(self) -> int:
        return int(self.meta["num_frames"])

    @property
    def dtype(self) -> torch.dtype:
        return _dtype_from_str(self.meta["dtype"])

    def feature_shape(self, camera: str) -> tuple[int, ...]:
        """Shape of one frame's features of ``camera`` (without the frame dimension)."""
        return tuple(self.meta["cameras"][camera]["shape"][1:])

    def gather(self, camera: str, index: torch.Tensor) -> torch.Tensor:
        """Features of ``camera`` at global frame indices ``index`` (int64 [n]): [n, *shape]."""
        return self.features[camera][index]

    def __repr__(self) -> str:
        shapes = {c: list(self.feature_shape(c)) for c in self.cameras}
        return (f"FeatureCache(root={str(self.root)!r}, frames={self.num_frames}, "
                f"features={shapes}, dtype={self.meta['dtype']})")

    # -- opening
    @staticmethod
    def _read_complete(root: Path, fingerprint: str) -> dict | None:
        """The ``meta.json`` of a complete cache at ``root`` with this fingerprint, else ``None``
        (missing, half-built, another fingerprint, unreadable, or a feature file of the wrong
        size)."""
        try:
            meta = json.loads((root / META_FILE).read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if not (meta.get("complete") is True and meta.get("format") == FORMAT_VERSION
                and meta.get("fingerprint") == fingerprint):
            return None
        itemsize = torch.empty((), dtype=_dtype_from_str(meta["dtype"])).element_size()
        for c in meta["cameras"].values():
            path = root / c["file"]
            if not path.is_file() or path.stat().st_size != itemsize * int(np.prod(c["shape"])):
                return None
        return meta

    @classmethod
    def open_or_build(cls, dataset: LeRobotDataset, encoder: torch.nn.Module, *, config,
                      name: str, cache_root: str | Path | None = None,
                      cameras: Sequence[str] | None = None, batch_size: int = 64,
                      device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                      progress: bool = False) -> FeatureCache:
        """Open the cache of ``encoder`` over ``dataset``, building it first if needed.

        Args:
            dataset: an opened ``LeRobotDataset``.
            encoder: the frozen encoder: uint8 images [B, 3, H, W] (on ``device``) -> features
                [B, *feature_shape] (any float dtype; stored as ``dtype``). It does its own
                resizing/normalization. It runs in eval mode under ``torch.inference_mode`` (its
                previous train/eval mode is restored afterwards) and must already be on ``device``.
            config: dict or dataclass instance of the encoder's settings that are not in its
                weights; part of the fingerprint.
            name: a readable name for the cache directory (e.g. ``"dinov2-s14"``); caches of the
                same name share ``prune``.
            cache_root: where caches live (default ``default_cache_root()``).
            cameras: the cameras to encode (default: every camera of the dataset).
            batch_size: frames per encoder call while building.
            device: where the encoder runs while building.
            dtype: storage dtype of the features (part of the fingerprint).
            progress: show a progress bar while building.

        Returns:
            the complete ``FeatureCache``; ``.built`` tells whether it was built by this call.
        """
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        if not name or not re.fullmatch(r"[A-Za-z0-9._+=-]+", name):
            raise ValueError(f"name must be a non-empty string of letters, digits and ._+=-, "
                             f"got {name!r}")
        cameras = list(dataset.cameras if cameras is None else cameras)
        unknown = [c for c in cameras if c not in dataset.cameras]
        if unknown or not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be distinct cameras of the dataset {dataset.cameras}, "
                             f"got {cameras}")
        device = torch.device(device)
        wrong = {str(t.device) for t in (*encoder.parameters(), *encoder.buffers())
                 if t.device.type != device.type
                 or (device.index is not None and t.device.index != device.index)}
        if wrong:
            raise ValueError(f"the encoder has tensors on {sorted(wrong)} but device is {device}; "
                             "move the encoder there first")
        enc_fp = encoder_fingerprint(encoder, config)
        ds_fp = dataset_fingerprint(dataset)
        fingerprint = hashlib.sha256(canonical_json(
            {"format": FORMAT_VERSION, "encoder": enc_fp, "dataset": ds_fp,
             "cameras": sorted(cameras), "dtype": str(dtype)}).encode()).hexdigest()
        cache_root = Path(cache_root) if cache_root is not None else default_cache_root()
        root = cache_root / f"{name}-{fingerprint[:16]}"
        with _locked(cache_root / f"{root.name}.lock"):
            meta = cls._read_complete(root, fingerprint)
            if meta is not None:
                logger.info("reusing feature cache %s", root)
                return cls(root, meta, built=False)
            if root.exists():
                logger.warning("feature cache %s is incomplete (a build was interrupted); "
                               "rebuilding it", root)
                shutil.rmtree(root)
            meta = {"format": FORMAT_VERSION, "complete": False, "name": name,
                    "fingerprint": fingerprint, "encoder_fingerprint": enc_fp,
                    "dataset_fingerprint": ds_fp, "encoder_class": _qualname(encoder),
                    "config": json.loads(canonical_json(config)),
                    "dataset_root": str(Path(dataset.root).resolve()),
                    "num_frames": dataset.num_frames, "dtype": str(dtype).removeprefix("torch."),
                    "cameras": {}}
            _build(root, meta, dataset, encoder, cameras, batch_size=batch_size, device=device,
                   dtype=dtype, progress=progress)
            return cls(root, meta, built=True)

    def prune(self) -> list[Path]:
        """Delete the other caches named like this one (``<name>-<16 hex>`` next to it, e.g.
        built with older weights) and their lock files; returns the deleted directories. Only
        call it when no other run uses them."""
        pattern = re.compile(_DIR_RE.format(name=re.escape(self.name)))
        removed = []
        for path in sorted(self.root.parent.iterdir()):
            if path.is_dir() and path != self.root and pattern.match(path.name):
                shutil.rmtree(path)
                path.with_name(path.name + ".lock").unlink(missing_ok=True)
                removed.append(path)
        return removed


def _build(root: Path, meta: dict, dataset: LeRobotDataset, encoder: torch.nn.Module,
           cameras: list[str], *, batch_size: int, device: torch.device, dtype: torch.dtype,
           progress: bool) -> None:
    """Encode every frame of ``cameras`` into ``root`` and mark ``meta`` complete (in place).

    Episodes are decoded one at a time (all of its videos at once, as ``episode_columns`` does),
    so peak memory is one episode's decoded frames.
    """
    root.mkdir(parents=True)
    _write_json_atomic(root / META_FILE, meta)
    n = dataset.num_frames
    arrays: dict[str, MemoryMappedTensor] = {}
    written = np.zeros(n, dtype=bool)
    episodes = range(dataset.num_episodes)
    if progress:
        from tqdm import tqdm

        episodes = tqdm(episodes, unit="ep", desc=f"feature cache {root.name}")
    was_training = encoder.training
    encoder.eval()
    try:
        with torch.inference_mode():
            for i in episodes:
                cols = dataset.episode_columns(i, decode_video=True)
                index = cols["index"].astype(np.int64)
                if index.min() < 0 or index.max() >= n:
                    raise DatasetFormatError(f"episode {i}: global index {index.min()}..{index.max()} "
                                             f"is outside 0..{n - 1}")
                written[index] = True
                index = torch.from_numpy(index)
                for cam in cameras:
                    frames = torch.from_numpy(cols[IMAGE_PREFIX + cam]).permute(0, 3, 1, 2)  # [T, 3, H, W]
                    for s in range(0, len(frames), batch_size):
                        batch = frames[s:s + batch_size].contiguous().to(device)
                        out = encoder(batch)
                        if not isinstance(out, torch.Tensor) or out.ndim < 1 or out.shape[0] != len(batch):
                            got = list(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
                            raise ValueError(f"the encoder must map [B, 3, H, W] to a tensor "
                                             f"[B, ...]; for B={len(batch)} it gave {got}")
                        if cam not in arrays:
                            shape = [n, *out.shape[1:]]
                            meta["cameras"][cam] = {"file": f"{cam}.mmap", "shape": shape}
                            arrays[cam] = MemoryMappedTensor.empty(
                                shape, dtype=dtype, filename=str(root / f"{cam}.mmap"))
                        elif tuple(out.shape[1:]) != tuple(arrays[cam].shape[1:]):
                            raise ValueError(f"camera {cam!r}: the encoder gave features of shape "
                                             f"{list(out.shape[1:])} in episode {i}, "
                                             f"{list(arrays[cam].shape[1:])} before")
                        arrays[cam][index[s:s + len(batch)]] = out.to("cpu", dtype)
    finally:
        encoder.train(was_training)
    if not written.all():
        raise DatasetFormatError(f"the episodes' global indices miss {int((~written).sum())} of the "
                                 f"{n} frames (first: {int(np.argmin(written))})")
    arrays.clear()  # unmap, and get the features to disk, before declaring the cache complete
    for c in meta["cameras"].values():
        with open(root / c["file"], "rb+") as f:
            os.fsync(f.fileno())
    meta["complete"] = True
    meta["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    _write_json_atomic(root / META_FILE, meta)


# --------------------------------------------------------------------------------- frame source
class CachedFrameSource:
    """A ``FrameSource`` (``pact_rl.data.windows``) serving cached features instead of video.

    Everything but the features is read from the dataset's parquet files once, at construction,
    and kept in memory; ``gather`` only indexes tensors and the memory-mapped features, it never
    decodes video.

    Args:
        cache: a ``FeatureCache`` built over ``dataset``.
        dataset: the opened ``LeRobotDataset`` (its fingerprint must match the cache's).
        episodes: the episodes to serve (default: all).
        feature_key: where the features go: ``(*feature_key, camera)``.
        plan: as ``DecodedFrameSource``'s: the windows' ``WindowSpec`` to serve the dataset's expert
            plans (``pact_rl.data.windows.PLAN_KEY``, where it has them) for
            ``action_targets="plan"``; ``None`` (default): no plan entries.

    Entries per frame: ``(*feature_key, camera)`` [*feature_shape] for each cached camera,
    ``"action"``, every non-video entry under ``"observation"`` (``("observation", "state")``,
    ...) and ``"language_instruction"`` — those of ``DecodedFrameSource`` with images replaced by
    features. The instruction is a ``NonTensorData`` when every gathered frame has the same one
    and a ``NonTensorStack`` otherwise; ``td.get("language_instruction").tolist()`` gives the
    per-frame strings in both cases.
    """

    def __init__(self, cache: FeatureCache, dataset: LeRobotDataset,
                 episodes: Sequence[int] | None = None,
                 feature_key: tuple[str, ...] = ("observation", "features"), plan: WindowSpec | None = None):
        if cache.dataset_fingerprint != dataset_fingerprint(dataset):
            raise ValueError(f"the feature cache {cache.root} was built over another dataset (or an "
                             f"earlier recording of {dataset.root}); rebuild it with "
                             "FeatureCache.open_or_build")
        episodes = list(range(dataset.num_episodes) if episodes is None else episodes)
        bad = [e for e in episodes if not 0 <= int(e) < dataset.num_episodes]
        if bad:
            raise ValueError(f"episodes {bad} are not in the dataset at {dataset.root}, which has "
                             f"episodes 0..{dataset.num_episodes - 1}")
        plan_keys = _plan_selection(dataset, plan, "CachedFrameSource")
        self.has_plan = bool(plan_keys)
        self.cache = cache
        self.feature_key = tuple(feature_key) if isinstance(feature_key, (tuple, list)) else (feature_key,)
        self.lengths = {int(e): int(dataset.episodes[int(e)]["length"]) for e in episodes}
        self._offset: dict[int, int] = {}
        parts, language, rows = [], [], 0
        for e in self.lengths:
            td = dataset.episode(e, decode_video=False)
            self._offset[e] = rows
            rows += len(td)
            language += td.get(LANGUAGE_KEY).tolist() if LANGUAGE_KEY in td.keys() else []
            parts.append(td.select("action", "observation", "index", *plan_keys))
        frames = torch.cat(parts) if len(parts) > 1 else parts[0]
        self._index = frames.pop("index")          # [M] global frame index of each row
        self._frames = frames                      # [M] action, observation entries
        self._language = np.array(language, dtype=object) if language else None  # [M] str

    def gather(self, episode: int, frames: np.ndarray) -> TensorDictBase:
        """Entries of ``episode`` at ``frames`` (int64 [n], any order, repeats allowed): a
        TensorDict [n]."""
        frames = check_frames(self.lengths, episode, frames)
        rows = torch.from_numpy(frames + self._offset[episode])
        out = self._frames[rows]
        index = self._index[rows]
        for cam in self.cache.cameras:
            out.set((*self.feature_key, cam), self.cache.gather(cam, index))
        if self._language is not None and len(rows):
            names = self._language[rows.numpy()]
            # one instruction for all frames (the usual case): one NonTensorData, ~100x cheaper
            # to build than a NonTensorStack of n strings; ``.tolist()`` reads both the same
            out.set(LANGUAGE_KEY, NonTensorData(names[0], batch_size=[len(rows)])
                    if (names == names[0]).all() else NonTensorStack.from_list(names.tolist()))
        return out

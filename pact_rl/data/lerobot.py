"""LeRobot dataset format v3.0 on local disk: a writer and a reader, no hub, no ``lerobot``.

Layout (what LeRobot itself writes and reads; details in ``docs/lerobot_v3_format.md``)::

    meta/info.json                     schema, counters, path templates (codebase_version "v3.0")
    meta/stats.json                    dataset-wide feature stats (min/max/mean/std/count/q01..q99)
    meta/tasks.parquet                 task string (pandas index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: lengths, file indices,
                                       video time spans, per-episode stats
    data/chunk-XXX/file-YYY.parquet    one row per frame (every non-video feature), one row
                                       group per episode
    videos/<key>/chunk-XXX/file-YYY.mp4   many episodes back to back per camera

The reader maps columns to TorchRL's VLA keys with ``torchrl``'s
``lerobot_columns_to_tensordict`` (``observation.images.<cam>`` → ``("observation", "image",
<cam>)``, ``episode_index`` → ``episode``, ``frame_index`` → ``frame``, task → ``language_instruction``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pact_rl.data import video as V
from pact_rl.errors import OutputExistsError

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_PREFIX = "observation.images."
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


class DatasetFormatError(ValueError):
    """A LeRobot dataset on disk is missing a file, is corrupt or is of an unsupported version."""


# --------------------------------------------------------------------------------- statistics
def _stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dimension stats over axis 0 (LeRobot's stat names; quantiles as q01, q10, ...)."""
    x = np.asarray(x, dtype=np.float64)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0),
           "count": np.array([len(x)])}
    for q, v in zip(QUANTILES, np.quantile(x, QUANTILES, axis=0)):
        out[f"q{int(round(q * 100)):02d}"] = v
    return out


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of uint8 [T, H, W, C] frames in [0, 1], shaped [C, 1, 1] (LeRobot)."""
    idx = np.unique(np.linspace(0, len(frames) - 1, num=min(len(frames), 100)).astype(int))
    pix = frames[idx].reshape(-1, frames.shape[-1]).astype(np.float64) / 255.0
    s = _stats(pix)
    return {k: (v if k == "count" else v.reshape(-1, 1, 1)) for k, v in s.items()} | {
        "count": np.array([len(idx)])}


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset stats from per-episode stats: min/max elementwise, count-weighted mean, pooled std
    (parallel variance), quantiles as the count-weighted mean of the episodes' quantiles."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    w = counts / counts.sum()
    shape = per_episode[0]["mean"].shape
    wb = w.reshape((-1,) + (1,) * len(shape))
    means = np.stack([s["mean"] for s in per_episode])
    mean = (wb * means).sum(0)
    var = (wb * (np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {"min": np.stack([s["min"] for s in per_episode]).min(0),
           "max": np.stack([s["max"] for s in per_episode]).max(0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(counts.sum())])}
    for k in per_episode[0]:
        if k.startswith("q"):
            out[k] = (wb * np.stack([s[k] for s in per_episode])).sum(0)
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


# --------------------------------------------------------------------------------- writer
def check_new_dataset_dir(root: str | Path, *, field: str = "root") -> Path:
    """``root`` as a ``Path`` when a new dataset may be written there: it does not exist, or is an
    empty folder. Otherwise ``OutputExistsError`` (a ``FileExistsError``) naming ``field``; nothing
    there is touched."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise OutputExistsError(field, "a new or empty folder for the dataset", f"{root}, which is a file")
    if root.exists() and any(root.iterdir()):
        n = sum(1 for _ in root.iterdir())
        raise OutputExistsError(field, "a new or empty folder for the dataset (nothing is overwritten)",
                                f"{root}, which holds {n} entr{'y' if n == 1 else 'ies'}")
    return root


class LeRobotWriter:
    """Writes episodes into a new LeRobot v3.0 dataset directory.

    Args:
        root: the dataset directory; must not exist yet or be empty (nothing is overwritten).
        fps: frames per second of every stream.
        features: user features, LeRobot style ``{name: {"dtype", "shape", "names"}}``; video
            features have dtype ``"video"`` and shape ``[H, W, 3]``. The five default features
            (timestamp, frame_index, episode_index, index, task_index) are added.
        robot_type: free text stored in ``info.json``.
        vcodec: PyAV encoder (LeRobot's default ``libsvtav1``; ``libx264`` also works).

    ``add_episode(columns, videos, task)`` appends one episode; ``finalize()`` closes the files and
    writes the metadata. Until ``finalize`` the directory is not a valid dataset.
    """

    def __init__(self, root: str | Path, *, fps: int, features: dict[str, dict],
                 robot_type: str | None = None, vcodec: str = V.DEFAULT_VCODEC,
                 crf: int = V.DEFAULT_CRF, gop: int = V.DEFAULT_GOP,
                 data_files_size_in_mb: int = 100, video_files_size_in_mb: int = 200,
                 chunks_size: int = 1000):
        self.root = check_new_dataset_dir(root)
        for name, f in features.items():
            if "/" in name:
                raise ValueError(f"feature name {name!r} must not contain '/'")
            if not {"dtype", "shape"} <= set(f):
                raise ValueError(f"feature {name!r} needs 'dtype' and 'shape', got {sorted(f)}")
        self.root.mkdir(parents=True, exist_ok=True)
        self.fps = int(fps)
        self.features = {**{k: dict(v) for k, v in features.items()}, **DEFAULT_FEATURES}
        self.video_keys = [k for k, f in features.items() if f["dtype"] == "video"]
        self.robot_type = robot_type
        self.codec = dict(vcodec=vcodec, crf=crf, gop=gop)
        self.limits = dict(data=data_files_size_in_mb, video=video_files_size_in_mb)
        self.chunks_size = chunks_size
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        self.total_frames = 0
        self._data_file = [0, 0]  # chunk, file
        self._data_writer = None
        self._video_file = {k: [0, 0] for k in self.video_keys}
        self._video_writer: dict[str, V.VideoFileWriter] = {}

    # -- helpers
    def _next_file(self, idx: list[int]) -> None:
        chunk, file = idx
        idx[:] = [chunk + 1, 0] if file == self.chunks_size - 1 else [chunk, file + 1]

    def _schema(self):
        import pyarrow as pa

        fields = []
        for name, f in self.features.items():
            if f["dtype"] == "video":
                continue
            t = pa.from_numpy_dtype(np.dtype(f["dtype"]))
            n = int(np.prod(f["shape"]))
            fields.append(pa.field(name, t if f["shape"] == [1] else pa.list_(t, n)))
        return pa.schema(fields)

    def add_episode(self, columns: dict[str, np.ndarray], videos: dict[str, np.ndarray],
                    task: str) -> int:
        """Append one episode. ``columns``: every non-video user feature, ``[T, *shape]``;
        ``videos``: every video feature, uint8 ``[T, H, W, 3]``. Returns the episode index."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        user = [k for k in self.features if k not in DEFAULT_FEATURES and k not in self.video_keys]
        missing = set(user) - set(columns)
        if missing or set(videos) != set(self.video_keys):
            raise ValueError(f"episode needs columns {sorted(user)} and videos {self.video_keys}; "
                             f"missing columns {sorted(missing)}, got videos {sorted(videos)}")
        lengths = {len(v) for v in columns.values()} | {len(v) for v in videos.values()}
        if len(lengths) != 1:
            raise ValueError(f"all columns and videos of an episode must have the same length, "
                             f"got lengths {sorted(lengths)}")
        n = lengths.pop()
        if n == 0:
            raise ValueError("an episode needs at least one frame")
        ep = len(self.episodes)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        frame = np.arange(n)
        full = dict(columns)
        full.update(timestamp=(frame / self.fps).astype(np.float32), frame_index=frame,
                    episode_index=np.full(n, ep), index=self.total_frames + frame,
                    task_index=np.full(n, task_index))
        arrays, stats = [], {}
        for name, f in self.features.items():
            if f["dtype"] == "video":
                continue
            x = np.asarray(full[name]).astype(f["dtype"]).reshape(n, -1)
            if x.shape[1] != int(np.prod(f["shape"])):
                raise ValueError(f"column {name!r} must have shape [T, {f['shape']}], got {list(np.shape(full[name]))}")
            stats[name] = _stats(x)
            arrays.append(pa.array(x[:, 0]) if f["shape"] == [1] else
                          pa.FixedSizeListArray.from_arrays(pa.array(x.ravel()), x.shape[1]))
        table = pa.Table.from_arrays(arrays, schema=self._schema())
        # data file rollover: an episode never spans two files
        path = self.root / DATA_PATH.format(chunk_index=self._data_file[0], file_index=self._data_file[1])
        if self._data_writer is not None and path.stat().st_size >= self.limits["data"] * 2**20:
            self._data_writer.close()
            self._data_writer = None
            self._next_file(self._data_file)
            path = self.root / DATA_PATH.format(chunk_index=self._data_file[0], file_index=self._data_file[1])
        if self._data_writer is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(path, table.schema, compression="snappy")
        self._data_writer.write_table(table)
        row = {"episode_index": ep, "tasks": [task], "length": n,
               "data/chunk_index": self._data_file[0], "data/file_index": self._data_file[1],
               "dataset_from_index": self.total_frames, "dataset_to_index": self.total_frames + n}
        for key in self.video_keys:
            frames = np.asarray(videos[key])
            h, w = self.features[key]["shape"][:2]
            if frames.dtype != np.uint8 or frames.shape[1:] != (h, w, 3):
                raise ValueError(f"video {key!r} must be uint8 [T, {h}, {w}, 3], "
                                 f"got {frames.dtype} {list(frames.shape)}")
            writer = self._video_writer.get(key)
            if writer is not None and writer.size_bytes() >= self.limits["video"] * 2**20:
                writer.close()
                writer = None
                self._next_file(self._video_file[key])
            if writer is None:
                c, fi = self._video_file[key]
                writer = V.VideoFileWriter(self.root / VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=fi),
                                           fps=self.fps, width=w, height=h, **self.codec)
                self._video_writer[key] = writer
            t0, t1 = writer.add(frames)
            row |= {f"videos/{key}/chunk_index": self._video_file[key][0],
                    f"videos/{key}/file_index": self._video_file[key][1],
                    f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t1}
            stats[key] = _image_stats(frames)
        self.episodes.append(row)
        self.episode_stats.append(stats)
        self.total_frames += n
        return ep

    def finalize(self) -> Path:
        """Close data/video files and write ``meta/``; returns the dataset root."""
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        for key, writer in self._video_writer.items():
            writer.close()
            c, fi = self._video_file[key]
            self.features[key]["info"] = V.probe(self.root / VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=fi))
        meta = self.root / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        tasks = pd.DataFrame({"task_index": list(self.tasks.values())},
                             index=pd.Index(list(self.tasks), name="task"))
        tasks.to_parquet(meta / "tasks.parquet")
        rows = []
        for row, stats in zip(self.episodes, self.episode_stats):
            r = dict(row)
            for feat, s in stats.items():
                for k, v in s.items():
                    r[f"stats/{feat}/{k}"] = np.asarray(v).tolist()
            r["meta/episodes/chunk_index"], r["meta/episodes/file_index"] = 0, 0
            rows.append(r)
        if rows:
            pq.write_table(pa.Table.from_pylist(rows), meta / "episodes" / "chunk-000" / "file-000.parquet")
        stats = {}
        if self.episode_stats:
            for feat in self.episode_stats[0]:
                stats[feat] = aggregate_stats([s[feat] for s in self.episode_stats])
        (meta / "stats.json").write_text(json.dumps(_jsonable(stats), indent=4))
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.limits["data"],
            "video_files_size_in_mb": self.limits["video"],
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video_keys else None,
            "features": self.features,
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4, ensure_ascii=False))
        return self.root


# --------------------------------------------------------------------------------- reader
def _parse_version(v: str) -> tuple[int, int]:
    try:
        parts = v.lstrip("v").split(".")
        return int(parts[0]), int(parts[1]) if len(parts) > 1 else 0
    except (ValueError, AttributeError) as err:
        raise DatasetFormatError(f"meta/info.json: codebase_version must look like 'v3.0', got {v!r}") from err


@dataclass
class LeRobotDataset:
    """A local LeRobot v3.0 dataset (any writer: LeRobot itself or ours). See ``open_dataset``."""

    root: Path
    info: dict
    tasks: list[str]
    episodes: list[dict]

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f["dtype"] == "video"]

    @property
    def cameras(self) -> list[str]:
        return [k[len(IMAGE_PREFIX):] if k.startswith(IMAGE_PREFIX) else k for k in self.video_keys]

    @property
    def stats(self) -> dict | None:
        path = self.root / "meta" / "stats.json"
        return json.loads(path.read_text()) if path.exists() else None

    def _data_path(self, ep: dict) -> Path:
        return self.root / self.info["data_path"].format(chunk_index=int(ep["data/chunk_index"]),
                                                         file_index=int(ep["data/file_index"]))

    def episode_columns(self, i: int, *, decode_video: bool = True) -> dict[str, np.ndarray]:
        """Raw LeRobot columns of episode ``i`` (numpy), videos decoded to uint8 [T, H, W, 3]."""
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        if not 0 <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range: the dataset has {self.num_episodes} episodes")
        ep = self.episodes[i]
        path = self._data_path(ep)
        if not path.exists():
            raise DatasetFormatError(f"episode {i}: data file missing: {path}")
        try:
            table = pq.read_table(path, filters=[("episode_index", "=", i)])
        except Exception as err:  # pyarrow raises several types for corrupt files
            raise DatasetFormatError(f"episode {i}: cannot read data file {path}: {err}") from err
        table = table.sort_by("frame_index") if table.num_rows else table
        n = int(ep["length"])
        if table.num_rows != n:
            raise DatasetFormatError(f"episode {i}: meta/episodes says {n} frames, data file {path} "
                                     f"has {table.num_rows}")
        out: dict[str, np.ndarray] = {}
        for name in table.column_names:
            col = table.column(name)
            if name not in self.features or self.features[name]["dtype"] in ("string", "image", "language"):
                continue
            dtype = np.dtype(self.features[name]["dtype"])
            shape = list(self.features[name]["shape"])
            if shape == [1]:
                out[name] = col.to_numpy(zero_copy_only=False).astype(dtype)
            else:
                flat = pc.list_flatten(col.combine_chunks()).to_numpy(zero_copy_only=False)
                out[name] = flat.astype(dtype).reshape([n, *shape])
        if decode_video:
            for key in self.video_keys:
                vpath = self.root / self.info["video_path"].format(
                    video_key=key, chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                    file_index=int(ep[f"videos/{key}/file_index"]))
                if not vpath.exists():
                    raise DatasetFormatError(f"episode {i}: video file missing: {vpath}")
                try:
                    frames = V.decode_frames(vpath, self.fps, float(ep[f"videos/{key}/from_timestamp"]), n)
                except ValueError as err:
                    raise DatasetFormatError(f"episode {i}: {err}") from err
                out[key] = frames
        out["task"] = np.array([self.tasks[t] for t in out["task_index"]], dtype=object)
        return out

    def episode(self, i: int, *, decode_video: bool = True):
        """Episode ``i`` as a TensorDict ``[T]`` in TorchRL's VLA key layout.

        Keys: ``action``, ``("observation", "state")``, ``("observation", "image", <cam>)`` uint8
        ``[T, 3, H, W]``, ``language_instruction``, ``episode``, ``frame``, ``timestamp``,
        ``index``, ``task_index``, and ``("next", "reward" | "done" | "success")`` when present.
        """
        import torch
        from torchrl.data.datasets.lerobot import lerobot_columns_to_tensordict

        cols = self.episode_columns(i, decode_video=decode_video)
        columns = {}
        for k, v in cols.items():
            if k == "task":
                columns[k] = v.tolist()
            elif k in self.video_keys:
                columns[k] = torch.from_numpy(np.ascontiguousarray(v)).permute(0, 3, 1, 2).contiguous()
            else:
                columns[k] = torch.from_numpy(np.ascontiguousarray(v))
        return lerobot_columns_to_tensordict(columns, key_map={"next.success": ("next", "success")})

    def summary(self) -> dict:
        return {
            "root": str(self.root),
            "codebase_version": self.info["codebase_version"],
            "episodes": self.num_episodes,
            "frames": self.num_frames,
            "fps": self.fps,
            "cameras": self.cameras,
            "tasks": self.tasks,
            "features": {k: {"dtype": f["dtype"], "shape": list(f["shape"])} for k, f in self.features.items()},
        }


def open_dataset(root: str | Path) -> LeRobotDataset:
    """Open a local LeRobot v3.0 dataset directory (no network, no hub).

    Raises ``DatasetFormatError`` naming the file when metadata is missing or corrupt, or when the
    dataset is of an unsupported codebase version (v1.x / v2.x need LeRobot's converter).
    """
    import pandas as pd
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        if (root / "meta_data" / "info.json").exists():
            raise DatasetFormatError(f"{root} is a LeRobot v1.x dataset (meta_data/); only v3.0 is supported")
        # one message whether the folder is missing or is not a dataset: either way there is no info.json
        raise DatasetFormatError(f"root: expected a LeRobot v3.0 dataset folder (one with meta/info.json), "
                                 f"got {root}, which has no meta/info.json (not a LeRobot dataset)")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetFormatError(f"{info_path} is not valid JSON: {err}") from err
    for field in ("codebase_version", "fps", "features", "data_path", "total_frames"):
        if field not in info:
            raise DatasetFormatError(f"{info_path}: field {field!r} is missing")
    major, _ = _parse_version(str(info["codebase_version"]))
    if major != 3:
        hint = (" Convert it with `python -m lerobot.scripts.convert_dataset_v21_to_v30`."
                if major == 2 else "")
        raise DatasetFormatError(f"{info_path}: codebase_version must be v3.x, got "
                                 f"{info['codebase_version']!r}.{hint}")
    if "{episode_index" in info["data_path"] or "{episode_chunk" in info["data_path"]:
        raise DatasetFormatError(f"{info_path}: data_path {info['data_path']!r} is a v2.x per-episode "
                                 "template, not v3.0")
    for key, f in info["features"].items():
        f["shape"] = list(f["shape"])
        extra = f.get("info") or {}
        if extra.get("is_depth_map") or extra.get("video.is_depth_map"):
            raise DatasetFormatError(f"{info_path}: feature {key!r} is a depth video, which is not supported")
    tasks_path = root / "meta" / "tasks.parquet"
    if not tasks_path.exists():
        raise DatasetFormatError(f"{tasks_path} is missing")
    try:
        tdf = pd.read_parquet(tasks_path)
    except Exception as err:
        raise DatasetFormatError(f"cannot read {tasks_path}: {err}") from err
    names = tdf["task"].tolist() if "task" in tdf.columns else [str(t) for t in tdf.index]
    index = tdf["task_index"].to_numpy()
    if sorted(index.tolist()) != list(range(len(index))):
        raise DatasetFormatError(f"{tasks_path}: task_index must run 0..{len(index) - 1} without gaps, "
                                 f"got {sorted(index.tolist())}")
    tasks = [names[j] for j in np.argsort(index)]
    ep_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not ep_files and int(info.get("total_episodes", 0)) > 0:
        raise DatasetFormatError(f"{root / 'meta' / 'episodes'} has no episodes parquet file")
    episodes = []
    for p in ep_files:
        try:
            episodes += pq.read_table(p).to_pylist()
        except Exception as err:
            raise DatasetFormatError(f"cannot read {p}: {err}") from err
    episodes.sort(key=lambda e: e["episode_index"])
    for row, ep in enumerate(episodes):
        if ep["episode_index"] != row:
            raise DatasetFormatError(f"meta/episodes: episode indices must be 0..N-1 without gaps, "
                                     f"found {ep['episode_index']} at position {row}")
        for key, f in info["features"].items():
            if f["dtype"] == "video" and f"videos/{key}/from_timestamp" not in ep:
                raise DatasetFormatError(f"meta/episodes: episode {row} has no time span for video {key!r}")
    total = sum(int(e["length"]) for e in episodes)
    if total != int(info["total_frames"]):
        raise DatasetFormatError(f"{info_path}: total_frames is {info['total_frames']} but the episodes "
                                 f"add up to {total}")
    return LeRobotDataset(root=root, info=info, tasks=tasks, episodes=episodes)

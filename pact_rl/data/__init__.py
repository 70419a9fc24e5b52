"""Demonstration datasets: LeRobot v3.0 on local disk, recording, splits, windows, normalizers, caches.

Where things live (``pact_rl.data.<file>``):

* ``lerobot``     — ``open_dataset(root)`` → ``LeRobotDataset`` (``num_episodes``, ``num_frames``,
  ``fps``, ``cameras``, ``tasks``, ``features``, ``episode(i)`` in TorchRL's VLA keys), the writer,
  and ``DatasetFormatError`` for files that are missing, corrupt or of another version;
* ``record``      — ``collect`` (``pact-rl collect``) and ``restore_frame`` (a simulator at a frame);
* ``split``, ``windows``, ``normalizers``, ``cache`` — training splits, windows, normalizers and
  feature caches;
* ``object_masks`` — ``ObjectMasks`` (per-frame masks of the task's objects from MuJoCo
  segmentation of the recorded simulator states, cached on disk), ``ObjectSegmenter`` (the same
  for a live simulator), ``object_geoms``.

Names are imported lazily on first use (``pact_rl.data.open_dataset`` loads ``lerobot``).
"""

from __future__ import annotations

from pact_rl._lazy import lazy_exports

_EXPORTS = {
    "lerobot": ("open_dataset", "LeRobotDataset", "DatasetFormatError"),
    "record": ("collect", "restore_frame"),
    "object_masks": ("ObjectMasks", "ObjectSegmenter", "object_geoms"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS, globals())

"""Where the task's objects are in a camera image: MuJoCo camera projection and object boxes.

Camera convention (MuJoCo's, the one the renderer draws with): ``data.cam_xpos[c]`` is the camera
position and ``data.cam_xmat[c]`` (row-major 3×3) maps camera coordinates to world coordinates;
the camera looks along its ``-z`` axis with ``+y`` up, and ``model.cam_fovy[c]`` is the *vertical*
field of view in degrees. A point ``p`` has camera coordinates ``q = R^T (p - x)`` and, in an
``S``×``S`` image (rows top to bottom, as :class:`~pact_rl.envs.renderer.MultiCameraRenderer`
returns them), continuous pixel coordinates

    u = S/2 + f q_x / (-q_z),   v = S/2 - f q_y / (-q_z),   f = (S/2) / tan(fovy/2),

with ``(0, 0)`` the top-left corner of the top-left pixel (pixel ``[i, j]`` covers
``v ∈ [i, i+1)``, ``u ∈ [j, j+1)``). The square viewport makes the horizontal field of view equal
the vertical one. Cameras that set ``sensorsize`` / ``focal`` (MuJoCo's physical intrinsics) are
refused: the suite's cameras use ``fovy`` only.

An object's box is the image bounding box of the local bounding boxes (``model.geom_aabb``) of its
body's visual geoms, posed by ``data.geom_xpos`` / ``geom_xmat``: conservative (the projected
corners enclose the geom) and exact for boxes. Corners behind the near plane are replaced by the
intersections of the box edges with that plane, so a wrist camera right above the cube still gets
the visible part.
"""

from __future__ import annotations

import itertools
import math

import mujoco
import numpy as np

__all__ = ["task_object_bodies", "project_points", "object_boxes", "boxes_mask"]

# the renderer draws geom groups 0-2 (MultiCameraRenderer); collision geoms (group 3) are invisible
_VISIBLE_GROUPS = (0, 1, 2)
_CORNERS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))  # (8, 3)
_EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8) if np.sum(_CORNERS[i] != _CORNERS[j]) == 1]  # 12


def task_object_bodies(task, model: mujoco.MjModel) -> tuple[str, ...]:
    """The task's movable props: the bodies with a free joint, without the randomized variant's
    distractors (``task._distractors``). For ``transfer_cube`` this is ``("box",)``."""
    distractors = set(getattr(task, "_distractors", ()))
    names = []
    for b in range(model.nbody):
        adr, num = model.body_jntadr[b], model.body_jntnum[b]
        if num and any(model.jnt_type[adr + k] == mujoco.mjtJoint.mjJNT_FREE for k in range(num)):
            name = model.body(b).name
            if name not in distractors:
                names.append(name)
    return tuple(names)


def _camera(model: mujoco.MjModel, data: mujoco.MjData, camera: str):
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
        raise ValueError(f"camera {camera!r} is not in the model")
    if np.any(model.cam_sensorsize[cid] > 0):
        raise ValueError(f"camera {camera!r} sets sensorsize/focal intrinsics; only fovy cameras are supported")
    return cid, data.cam_xpos[cid].copy(), data.cam_xmat[cid].reshape(3, 3).copy(), float(model.cam_fovy[cid])


def project_points(model: mujoco.MjModel, data: mujoco.MjData, camera: str, points, size: int):
    """World points ``[n, 3]`` -> ``(uv [n, 2], depth [n])``: continuous pixel coordinates in a
    ``size``×``size`` image of ``camera`` (convention in the module docstring) and the distance in
    front of the camera along its view axis (``<= 0``: behind it; ``uv`` is then meaningless)."""
    _, pos, rot, fovy = _camera(model, data, camera)
    q = (np.asarray(points, dtype=np.float64).reshape(-1, 3) - pos) @ rot  # R^T (p - x), row-wise
    depth = -q[:, 2]
    f = (size / 2) / math.tan(math.radians(fovy) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([size / 2 + f * q[:, 0] / depth, size / 2 - f * q[:, 1] / depth], axis=1)
    return uv, depth


def _geom_corners(model: mujoco.MjModel, data: mujoco.MjData, gid: int) -> np.ndarray:
    centre, half = model.geom_aabb[gid, :3], model.geom_aabb[gid, 3:]
    local = centre + _CORNERS * half  # (8, 3) in the geom frame
    return data.geom_xpos[gid] + local @ data.geom_xmat[gid].reshape(3, 3).T


def object_boxes(model: mujoco.MjModel, data: mujoco.MjData, camera: str, bodies, size: int, *,
                 margin: int = 3) -> dict[str, tuple[int, int, int, int] | None]:
    """Image box ``(row0, col0, row1, col1)`` (end-exclusive pixel indices, clipped to the image)
    of each body in ``bodies``, grown by ``margin`` pixels; ``None`` where the body is out of view
    (entirely behind the near plane or outside the image)."""
    _, pos, rot, fovy = _camera(model, data, camera)
    near = float(model.vis.map.znear * model.stat.extent)
    out = {}
    for name in bodies:
        bid = model.body(name).id
        geoms = [g for g in range(model.body_geomadr[bid], model.body_geomadr[bid] + model.body_geomnum[bid])
                 if model.geom_group[g] in _VISIBLE_GROUPS]
        pts = []
        for g in geoms:
            corners = _geom_corners(model, data, g)
            depth = -((corners - pos) @ rot)[:, 2]
            pts.extend(corners[depth > near])
            for i, j in _EDGES:  # an edge crossing the near plane contributes its crossing point
                if (depth[i] > near) != (depth[j] > near):
                    t = (near - depth[i]) / (depth[j] - depth[i])
                    pts.append(corners[i] + t * (corners[j] - corners[i]))
        if not pts:
            out[name] = None
            continue
        uv, _ = project_points(model, data, camera, np.array(pts), size)
        c0, r0 = np.floor(uv.min(0)).astype(int) - margin
        c1, r1 = np.ceil(uv.max(0)).astype(int) + margin
        r0, c0, r1, c1 = max(r0, 0), max(c0, 0), min(r1, size), min(c1, size)
        out[name] = (int(r0), int(c0), int(r1), int(c1)) if r0 < r1 and c0 < c1 else None
    return out


def boxes_mask(boxes, size: int) -> np.ndarray:
    """Union of ``(row0, col0, row1, col1)`` boxes (``None`` entries skipped) as a bool ``[size, size]``."""
    mask = np.zeros((size, size), dtype=bool)
    for box in boxes:
        if box is not None:
            r0, c0, r1, c1 = box
            mask[r0:r1, c0:c1] = True
    return mask

"""Multi-camera offscreen renderer with fast settings (no shadows, reflections or multisampling).

All requested cameras are drawn side by side into one offscreen buffer and read back with a single
``mjr_readPixels``; shadows, reflections and the skybox are off, and only the visual geom groups
(0, 1, 2) are drawn, so the collision meshes of the arms (group 3) never reach the rasterizer.
The GL context is created lazily on first use, so an env can be built in one process and stepped
in another (``ParallelEnv`` workers).

Several renderers in one process (two envs, an env and a ``SimReplayer``) each own a GL context
and an ``MjrContext``. ``mjr_freeContext`` deletes its GL objects (offscreen framebuffer,
renderbuffers, textures) by name in whatever GL context is *current*, and every context numbers
its objects alike (offscreen framebuffer 1, ...). So an ``MjrContext`` must only ever be freed
with its own GL context current: freed under another renderer's context, it deletes that
renderer's framebuffer, whose ``mjr_readPixels`` then fails silently and hands back the last
frame drawn, forever. :meth:`MultiCameraRenderer.close` and the garbage collector
(a ``weakref.finalize``) both free through :func:`_free_gl`, which does it in the right context
and restores the caller's binding.
"""

from __future__ import annotations

import weakref

import mujoco
import numpy as np


def _free_gl(ctx, con) -> None:
    """Free ``con`` with its own GL context ``ctx`` current, then ``ctx`` (prior binding kept)."""
    with ctx.as_current():
        con.free()
    ctx.free()


class MultiCameraRenderer:
    """Renders ``cameras`` of ``model`` at ``size``×``size`` into uint8 H×W×3 arrays."""

    def __init__(self, model: mujoco.MjModel, cameras: tuple[str, ...], size: int):
        self._model = model
        self.cameras = tuple(cameras)
        self.size = int(size)
        self._cam_ids = []
        for name in self.cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                raise ValueError(f"camera {name!r} is not in the model")
            self._cam_ids.append(cid)
        width = self.size * max(len(self.cameras), 1)
        if model.vis.global_.offwidth < width:
            model.vis.global_.offwidth = width
        if model.vis.global_.offheight < self.size:
            model.vis.global_.offheight = self.size
        self._ctx = None
        self._finalizer = None
        self._buffer = np.empty((self.size, width, 3), dtype=np.uint8)

    def _init_gl(self) -> None:
        m = self._model
        width = self._buffer.shape[1]
        self._ctx = mujoco.GLContext(width, self.size)
        self._ctx.make_current()
        self._con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        # dropped without close(): free in the right context. At interpreter exit the EGL display
        # may already be terminated, so leave teardown to the process's end there.
        self._finalizer = weakref.finalize(self, _free_gl, self._ctx, self._con)
        self._finalizer.atexit = False
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(m, maxgeom=1000)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self._scene.flags[flag] = 0
        self._opt = mujoco.MjvOption()
        for g in range(len(self._opt.geomgroup)):
            self._opt.geomgroup[g] = 1 if g <= 2 else 0
        self._opt.sitegroup[:] = 0
        self._pert = mujoco.MjvPerturb()
        self._cams = []
        for cid in self._cam_ids:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = cid
            self._cams.append(cam)

    def _make_current(self) -> None:
        """Create the GL context on first use, else make it current (another renderer may have been)."""
        if self._ctx is None:
            self._init_gl()
        else:
            self._ctx.make_current()

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One image per camera, H×W×3 uint8, rows top to bottom (fresh arrays)."""
        if not self.cameras:
            return {}
        self._make_current()
        s = self.size
        for i, cam in enumerate(self._cams):
            mujoco.mjv_updateScene(self._model, data, self._opt, self._pert, cam,
                                   mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            mujoco.mjr_render(mujoco.MjrRect(i * s, 0, s, s), self._scene, self._con)
        mujoco.mjr_readPixels(self._buffer, None, mujoco.MjrRect(0, 0, self._buffer.shape[1], s),
                              self._con)
        flipped = self._buffer[::-1]  # OpenGL rows are bottom to top
        return {name: flipped[:, i * s:(i + 1) * s].copy() for i, name in enumerate(self.cameras)}

    def close(self) -> None:
        if self._ctx is not None:
            self._finalizer()  # _free_gl(ctx, con), once
            self._finalizer = None
            self._ctx = self._con = None

    def __getstate__(self):
        raise TypeError("MultiCameraRenderer holds a GL context and cannot be pickled")


class SegmentationRenderer(MultiCameraRenderer):
    """Renders ``cameras`` of ``model`` at ``size``×``size`` as MuJoCo segmentation images: per pixel
    the id of the geom drawn there (int32, ``-1`` for the background and for anything that is not
    a model geom), rows top to bottom.

    The same fast settings and visual geom groups (0, 1, 2) as :class:`MultiCameraRenderer`, so a
    pixel's geom is the one whose colour the RGB renderer puts there (no multisampling: every
    pixel belongs to exactly one geom). Segmentation is MuJoCo's ``mjRND_SEGMENT`` +
    ``mjRND_IDCOLOR`` (each drawn geom coloured ``segid + 1``, no lighting), decoded through the
    scene's ``segid -> (objtype, objid)`` table after each camera's ``mjv_updateScene``.
    """

    def _init_gl(self) -> None:
        super()._init_gl()
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1

    def _segid_to_geom(self) -> np.ndarray:
        """``lut[segid + 1]`` = geom id of the scene's current geoms (``-1``: background, decor)."""
        lut = np.full(self._scene.ngeom + 1, -1, dtype=np.int32)
        geom_type = mujoco.mjtObj.mjOBJ_GEOM
        for i in range(self._scene.ngeom):
            g = self._scene.geoms[i]
            if g.segid >= 0 and g.objtype == geom_type:
                lut[g.segid + 1] = g.objid
        return lut

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One geom-id image per camera, ``[H, W]`` int32 (fresh arrays); ``-1``: no geom."""
        if not self.cameras:
            return {}
        self._make_current()
        s = self.size
        luts = []
        for i, cam in enumerate(self._cams):
            mujoco.mjv_updateScene(self._model, data, self._opt, self._pert, cam,
                                   mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            luts.append(self._segid_to_geom())
            mujoco.mjr_render(mujoco.MjrRect(i * s, 0, s, s), self._scene, self._con)
        mujoco.mjr_readPixels(self._buffer, None, mujoco.MjrRect(0, 0, self._buffer.shape[1], s),
                              self._con)
        flipped = self._buffer[::-1].astype(np.int64)  # OpenGL rows are bottom to top
        seg = flipped[..., 0] | (flipped[..., 1] << 8) | (flipped[..., 2] << 16)  # segid + 1; 0: background
        out = {}
        for i, name in enumerate(self.cameras):
            ids, lut = seg[:, i * s:(i + 1) * s], luts[i]
            out[name] = np.where(ids < len(lut), lut[np.minimum(ids, len(lut) - 1)], -1).astype(np.int32)
        return out

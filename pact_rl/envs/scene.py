"""Scene composition on the ALOHA bimanual ViperX assets shipped in ``gym-aloha``.

``dm_control.mjcf`` cannot parse the gym-aloha XMLs (their ``<include>`` fails), so scenes are
composed with MuJoCo's own editing API (``mujoco.MjSpec``) and compiled into a
``dm_control.mujoco.Physics``.

Rendering speed. On these CPU machines MuJoCo renders through EGL/llvmpipe, where the cost of a
frame is dominated by the arms' vertex work (~30k triangles: ~6 ms per camera at any image size).
The arm meshes therefore get a *visual twin*: a decimated copy (``fast-simplification``) in geom
group 2 with no collision, while the original meshes keep doing collisions in group 3, which the
cameras do not draw. Physics is bit-identical to the assets; only the pictures are lighter.
"""

from __future__ import annotations

import functools
import importlib.util
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

VISUAL_GROUP = 2  # rendered
COLLISION_GROUP = 3  # hidden from cameras (see renderer.py)
_VISUAL_FACE_TARGET = 600  # faces per decimated arm mesh


def assets_dir() -> Path:
    """Directory of the ALOHA MJCF and meshes inside the installed ``gym-aloha`` package."""
    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or spec.origin is None:
        raise ImportError("pact-rl needs the ALOHA assets of gym-aloha: pip install gym-aloha")
    path = Path(spec.origin).parent / "assets"
    if not (path / "bimanual_viperx_transfer_cube.xml").exists():
        raise FileNotFoundError(f"gym-aloha is installed but has no ALOHA assets under {path}")
    return path


def _read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Binary STL → (vertices (V, 3) float64, faces (F, 3) int32) with duplicates merged."""
    raw = path.read_bytes()
    n = int(np.frombuffer(raw, dtype="<u4", count=1, offset=80)[0])
    rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    tri = np.frombuffer(raw, dtype=rec, count=n, offset=84)["v"].reshape(-1, 3)
    verts, inverse = np.unique(tri, axis=0, return_inverse=True)
    return verts.astype(np.float64), inverse.reshape(-1, 3).astype(np.int32)


@functools.lru_cache(maxsize=None)
def _decimated(path: str, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    verts, faces = _read_stl(Path(path))
    if len(faces) <= target_faces:
        return verts, faces
    import fast_simplification

    v, f = fast_simplification.simplify(
        verts.astype(np.float32), faces, target_reduction=1.0 - target_faces / len(faces)
    )
    return np.asarray(v, np.float64), np.asarray(f, np.int32)


def _add_visual_twins(spec: mujoco.MjSpec, asset_path: Path) -> None:
    """Give every arm mesh geom a decimated, collision-free twin; hide the original."""
    mesh_files = {m.name: (m.file, np.array(m.scale)) for m in spec.meshes}
    added: set[str] = set()
    for geom in list(spec.geoms):
        if geom.type != mujoco.mjtGeom.mjGEOM_MESH or not geom.name.startswith("vx300s_"):
            continue
        mesh_name = geom.meshname
        file, scale = mesh_files[mesh_name]
        twin_mesh = f"{mesh_name}__visual"
        if twin_mesh not in added:
            verts, faces = _decimated(str(asset_path / file), _VISUAL_FACE_TARGET)
            spec.add_mesh(
                name=twin_mesh,
                uservert=(verts * scale).ravel().tolist(),
                userface=faces.ravel().tolist(),
            )
            added.add(twin_mesh)
        body = geom.parent
        twin = body.add_geom(
            name=f"{geom.name}__visual",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=twin_mesh,
            pos=geom.pos,
            quat=geom.quat,
            contype=0,
            conaffinity=0,
            group=VISUAL_GROUP,
            rgba=geom.rgba,
            material=geom.material,
            mass=0,
        )
        for f in ("type", "euler", "axisangle", "xyaxes", "zaxis"):  # euler-authored fingers
            setattr(twin.alt, f, getattr(geom.alt, f))
        geom.group = COLLISION_GROUP


def _fix_top_camera(spec: mujoco.MjSpec) -> None:
    """Freeze the overhead camera's orientation and narrow its field of view.

    In the assets ``top`` looks straight down in ``targetbody`` mode, where the image's up
    direction is undefined: any position jitter would spin the picture. Its orientation at the
    nominal pose is computed once and the camera becomes a fixed one with that orientation.
    """
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, data.cam_xmat[model.camera("top").id])
    cam = spec.camera("top")
    # The assets' 78° view spends most of a square 96 px frame on the floor around the table;
    # 50° frames the shared workspace (|x| <= 0.37 m at table height) with the arms' bases.
    cam.fovy = 50.0
    cam.mode = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
    cam.targetbody = ""
    cam.quat = quat


@dataclass
class Arena:
    """A spec of the bimanual rig on its table, ready for a task to add its props to."""

    spec: mujoco.MjSpec
    distractors: list[str] = field(default_factory=list)


def load_arena(*, fast_render: bool = True) -> Arena:
    """The ALOHA bimanual ViperX rig (16 position actuators) on its table, without task props.

    Args:
        fast_render: apply the fast render settings (no shadow map, no multisampling) and the
            decimated visual twins of the arm meshes.
    """
    path = assets_dir()
    spec = mujoco.MjSpec.from_file(str(path / "bimanual_viperx_transfer_cube.xml"))
    spec.delete(spec.body("box"))
    for key in list(spec.keys):
        spec.delete(key)
    spec.modelname = "pact_bimanual"
    _fix_top_camera(spec)
    table = spec.geom("table")
    table.group = 1
    if fast_render:
        spec.visual.quality.shadowsize = 0
        spec.visual.quality.offsamples = 0
        for light in spec.lights:
            light.castshadow = False
        _add_visual_twins(spec, path)
    # A plain table-coloured material we can recolour / retexture per episode.
    spec.add_texture(
        name="table_checker",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        width=64,
        height=64,
        rgb1=[0.25, 0.25, 0.25],
        rgb2=[0.35, 0.35, 0.35],
    )
    spec.add_material(name="table_checker", textures=["", "table_checker"], texrepeat=[8, 8])
    spec.add_material(name="table_plain")
    table.material = "table_plain"
    return Arena(spec=spec)


def add_free_body(
    spec: mujoco.MjSpec,
    name: str,
    *,
    geoms: list[dict],
    mass: float = 0.05,
    inertia: float = 2e-3,
    pos=(0.0, 0.5, 0.05),
) -> mujoco.MjsBody:
    """A free-floating prop. ``geoms`` are keyword dicts for ``MjsBody.add_geom``.

    The assets' compiler sets ``inertiagrouprange="4 5"`` so geoms contribute no inertia: the body
    carries explicit mass and inertia (same values as the ALOHA cube unless given).
    """
    body = spec.worldbody.add_body(name=name, pos=list(pos))
    body.add_freejoint(name=f"{name}_joint")
    body.explicitinertial = True
    body.ipos = [0.0, 0.0, 0.0]  # unset, MuJoCo 4 puts the centre of mass at the spawn position
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.mass = mass
    body.inertia = [inertia] * 3
    for g in geoms:
        kw = dict(condim=4, solimp=[2, 1, 0.01, 0.5, 2], solref=[0.01, 1], friction=[1, 0.005, 0.0001])
        kw.update(g)
        body.add_geom(**kw)
    return body


def add_static_body(spec: mujoco.MjSpec, name: str, *, geoms: list[dict], pos) -> mujoco.MjsBody:
    """A fixed prop (bins, pads, containers) attached to the world."""
    body = spec.worldbody.add_body(name=name, pos=list(pos))
    for g in geoms:
        body.add_geom(**g)
    return body


def add_distractors(arena: Arena, n: int) -> None:
    """``n`` small free bodies that the randomized variant scatters over the table.

    Distractors are real props (they collide), not decals. The clean variant builds none.
    """
    shapes = [
        dict(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.015, 0, 0]),
        dict(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.012, 0.02, 0]),
        dict(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.012, 0.025, 0.012]),
        dict(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.01, 0.02, 0]),
    ]
    for i in range(n):
        name = f"distractor_{i}"
        add_free_body(
            arena.spec,
            name,
            geoms=[dict(name=name, rgba=[0.5, 0.5, 0.5, 1], **shapes[i % len(shapes)])],
            mass=0.02,
            inertia=5e-4,
            # spawned on the table's far edge (placed per episode); a spawn far away would
            # inflate the model's extent and with it the cameras' near clipping plane
            pos=(-0.3 + 0.2 * i, 0.85, 0.03),
        )
        arena.distractors.append(name)


def compile_physics(spec: mujoco.MjSpec):
    """Compile a spec into a ``dm_control.mujoco.Physics``."""
    from dm_control import mujoco as dm_mujoco

    model = spec.compile()
    return dm_mujoco.Physics.from_model(dm_mujoco.wrapper.core.MjModel(model))

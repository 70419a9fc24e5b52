"""Does the codec still see the cube? A linear probe from the codec's features to the object's xy.

For a dataset recorded by ``pact-rl collect`` and a codec (a shipped policy name, a policy or
``train_codec`` checkpoint directory, a ``save_codec`` path: ``pact_rl.pretrained.codec``), every
``frame_stride``-th frame of every episode gives

* the target: the object body's world ``xy`` in metres (default the task's first prop, ``box`` —
  the cube — for ``transfer_cube``), read from the frame's recorded simulator state (``sim.state``
  set into the rebuilt episode's env: the body position ``xpos``, for a free body its free joint's
  ``qpos[0:2]``);
* four feature sets of the camera frames (``cameras`` concatenated per frame):

  - ``patches``: the codec encoder's patch grid, exactly what the history encoder reads
    (``pact_rl.modules.history_features.CodecPatchFeatures``; the tiny codec: 128 x 12 x 12);
  - ``reconstructions``: the pixels of the codec's reconstruction ``decode(encode(x).mean)``
    (what the previews can show at best);
  - ``pixels``: the raw frame pixels in [0, 1] (the upper reference: everything the codec was given);
  - ``constant``: no feature, the train frames' mean xy (the lower reference).

Ridge regression (``fit_ridge``, in its dual form: the features are wider than there are frames)
is fitted on the *train* episodes of the dataset's split (``pact_rl.data.split``), its penalty
chosen per coordinate from ``alphas`` (times the mean squared feature norm) by cross-validation
over train episodes (``folds`` groups of whole episodes; with a single train episode, contiguous
blocks of its frames), and scored on the *held-out* episodes: RMSE in cm of x, of y, and of the
xy distance. Features are centred on the train mean, not scaled. Everything runs in fp32 (the
policy may run the codec under bf16 autocast; the probe measures the codec, not the precision).

The same held-out frames also give the codec's reconstruction quality: full-frame PSNR and the
object-region PSNR (``pact_rl.metrics.masked_psnr`` over the MuJoCo segmentation masks of the
task's objects, ``pact_rl.data.object_masks``).

In the recorded frames the arms carry information about the object too (the cube in a gripper is
where the gripper is; an arm reaching for it points at it), so a probe there measures the object
and the arm pose together. ``placed`` N > 0 adds a controlled set that isolates the object: N
frames of the first held-out episode's scene with the arms at their start pose and only the object
moved, placed uniformly over the bounding box of the dataset's initial object positions (seeded by
``split_seed``), resting at its lowest recorded height; the first 75% fit the probes (5 contiguous
blocks as folds), the rest score them, and the same frames give the reconstructions' object PSNR.

Writes ``<out>/probe_objects.json`` (atomically)::

    {"format", "dataset", "codec", "codec_fingerprint", "task", "body", "cameras", "image_size",
     "frame_stride", "split": {"train", "val"}, "frames": {"train", "val"},
     "target_std_cm": {"x", "y"},
     "probes": {"patches" | "reconstructions" | "pixels" | "constant":
                {"dim", "alpha": {"x", "y"}, "rmse_cm": {"x", "y", "xy"}, "train_rmse_cm": {...}}},
     "reconstruction": {"psnr", "psnr_object", "psnr_object_pooled", "object_frames", "object_pixels"},
     "placed": null | {"frames": {"train", "test"}, "layout_episode", "range_xy_m", "z_m",
                       "probes": {... as above}, "reconstruction": {... as above}},
     "timing_s"}

    MUJOCO_GL=egl python recipes/probe_objects.py --root data/tc20_probe --codec tiny-transfer-cube \\
        --out runs/probe_objects [--cameras top] [--body box] [--frame-stride 2] \\
        [--val-fraction 0.1] [--split-seed 0] [--folds 5] [--placed N] [--threads N]
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

FORMAT = "pact_rl.probe_objects/1"
FEATURES = ("patches", "reconstructions", "pixels")
DEFAULT_ALPHAS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)


@dataclass
class ProbeConfig:
    """Fields are the CLI flags (``--frame-stride`` is ``frame_stride``)."""

    root: str
    codec: str
    out: str
    cameras: tuple | None = None
    body: str | None = None
    frame_stride: int = 2
    val_fraction: float = 0.1
    split_seed: int = 0
    folds: int = 5
    alphas: tuple = DEFAULT_ALPHAS
    placed: int = 0
    batch_size: int = 64
    threads: int | None = None

    def __post_init__(self):
        from pact_rl.errors import UsageError

        for name, lo in (("frame_stride", 1), ("folds", 2), ("batch_size", 1), ("placed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise UsageError(name, f"an integer >= {lo}", v)
        if self.threads is not None and (isinstance(self.threads, bool) or not isinstance(self.threads, int)
                                         or self.threads < 1):
            raise UsageError("threads", "an integer >= 1 or None", self.threads)
        self.alphas = tuple(float(a) for a in self.alphas)
        if not self.alphas or any(not math.isfinite(a) or a <= 0 for a in self.alphas):
            raise UsageError("alphas", "positive finite numbers", list(self.alphas))
        if self.cameras is not None:
            self.cameras = (self.cameras,) if isinstance(self.cameras, str) else tuple(self.cameras)
        if 0 < self.placed < 8:
            raise UsageError("placed", "0 or an integer >= 8 (75% fit the probes, the rest score them)", self.placed)


# ------------------------------------------------------------------------------------ ridge
def _gram(x: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """``(x - centre)(x - centre)^T`` float64 ``[n, n]`` (in float64: the near-zero eigenvalues of a
    rank-deficient Gram matrix must stay near zero next to the smallest penalties)."""
    x = x.double() - centre.double()
    return x @ x.T


def ridge_path_kernel(G_aa: torch.Tensor, G_ba: torch.Tensor, y_a: torch.Tensor, alphas) -> torch.Tensor:
    """Ridge predictions for rows ``b`` from a fit on rows ``a``, every penalty at once, given inner
    products of the features (any common centre): ``G_aa [n, n]``, ``G_ba [m, n]``; ``y_a [n, k]``.
    Returns float64 ``[len(alphas), m, k]``.

    The fit centres features and targets on rows ``a`` (the centring is done on the Gram matrices),
    then in dual form ``K = U diag(s) U^T``, predictions ``K_ba U diag(1 / (s + lambda)) U^T y +
    mean(y)`` with ``lambda = alpha * trace(K) / n``: one eigendecomposition for every penalty."""
    r = G_aa.mean(1)
    c = r.mean()
    K = G_aa - r[:, None] - r[None, :] + c
    Kt = G_ba - G_ba.mean(1, keepdim=True) - r[None, :] + c
    y_mean = y_a.double().mean(0, keepdim=True)
    y = y_a.double() - y_mean
    s, U = torch.linalg.eigh(K)
    s = s.clamp_min(0)
    scale = float(K.diagonal().mean()) or 1.0
    Uy, KtU = U.T @ y, Kt @ U
    return torch.stack([KtU @ (Uy / (s + a * scale)[:, None]) + y_mean for a in alphas])


def ridge_path(x_train: torch.Tensor, y_train: torch.Tensor, x_test: torch.Tensor, alphas) -> torch.Tensor:
    """Ridge predictions of ``x_test [m, d]`` from a fit on ``x_train [n, d]``, ``y_train [n, k]``,
    for every penalty (:func:`ridge_path_kernel`): float64 ``[len(alphas), m, k]``."""
    G = _gram(torch.cat([x_train, x_test]), x_train.double().mean(0, keepdim=True))
    n = len(x_train)
    return ridge_path_kernel(G[:n, :n], G[n:, :n], y_train, alphas)


def _folds(groups: np.ndarray, folds: int) -> list[np.ndarray]:
    """Boolean held-out masks: whole groups (episodes) dealt round-robin into ``folds`` folds, or
    with a single group, ``folds`` contiguous blocks of its rows."""
    uniq = np.unique(groups)
    if len(uniq) >= 2:
        k = min(folds, len(uniq))
        return [np.isin(groups, uniq[i::k]) for i in range(k)]
    out = []
    for b in np.array_split(np.arange(len(groups)), min(folds, len(groups))):
        m = np.zeros(len(groups), dtype=bool)
        m[b] = True
        out.append(m)
    return out


def fit_ridge(x_train: torch.Tensor, y_train: torch.Tensor, groups: np.ndarray, x_test: torch.Tensor,
              alphas=DEFAULT_ALPHAS, folds: int = 5) -> tuple[torch.Tensor, list[float], torch.Tensor]:
    """Ridge regression with the penalty chosen per output by grouped cross-validation.

    Args:
        x_train: ``[n, d]`` features; ``y_train``: ``[n, k]`` targets; ``groups``: ``[n]`` the
            episode of each row (folds hold out whole groups; one group: contiguous blocks);
            ``x_test``: ``[m, d]``.
        alphas: candidate penalties (relative to the mean squared norm of the centred features).
        folds: cross-validation folds.

    Returns:
        ``(predictions of x_test [m, k] float64, the chosen alpha per output, in-sample predictions
        [n, k])``. One Gram matrix of all rows serves every fold and penalty.
    """
    alphas = list(alphas)
    y = y_train.double()
    n = len(x_train)
    G = _gram(torch.cat([x_train, x_test]), x_train.double().mean(0, keepdim=True))
    G_tr = G[:n, :n]
    sq = torch.zeros(len(alphas), y.shape[1], dtype=torch.float64)
    for held in _folds(np.asarray(groups), folds):
        tr, te = torch.from_numpy(np.flatnonzero(~held)), torch.from_numpy(np.flatnonzero(held))
        if len(tr) < 2:
            continue
        pred = ridge_path_kernel(G_tr[tr][:, tr], G_tr[te][:, tr], y[tr], alphas)  # [A, n_te, k]
        sq += (pred - y[te]).pow(2).sum(1)
    best = sq.argmin(0).tolist()  # per output
    path = ridge_path_kernel(G_tr, torch.cat([G[n:, :n], G_tr]), y, alphas)
    pred = torch.stack([path[b, :, j] for j, b in enumerate(best)], dim=1)
    return pred[: len(x_test)], [alphas[b] for b in best], pred[len(x_test):]


def rmse_cm(pred: torch.Tensor, target: torch.Tensor) -> dict:
    """``{"x", "y", "xy"}``: RMSE in cm of each coordinate (metres in) and of the xy distance."""
    err = (pred.double() - target.double()) * 100.0
    return {"x": float(err[:, 0].pow(2).mean().sqrt()), "y": float(err[:, 1].pow(2).mean().sqrt()),
            "xy": float(err.pow(2).sum(1).mean().sqrt())}


# ------------------------------------------------------------------------------------ data
def _object_body(task, model, body: str | None) -> str:
    from pact_rl.envs.projection import task_object_bodies
    from pact_rl.errors import UsageError

    bodies = task_object_bodies(task, model)
    if body is None:
        if not bodies:
            raise UsageError("body", f"a body of the {task.name} task's objects", None)
        return bodies[0]
    if body not in bodies:
        raise UsageError("body", f"one of the task's object bodies {list(bodies)}", body)
    return body


def load_episode(ds, env, episode: int, body_id: int, cameras, stride: int, image_size: int):
    """Frames ``[n, 3, S, S]`` uint8 per camera (resized to ``image_size`` if needed), the body's
    position ``[n, 3]`` float64 (world, metres) and the frame indices, for every ``stride``-th
    frame of ``episode``."""
    from pact_rl.data.record import restore_frame

    cols = ds.episode_columns(episode)
    restore_frame(ds, episode, 0, env=env)  # the episode's layout (checks its recorded episode_seed)
    idx = np.arange(0, len(cols["sim.state"]), stride)
    xyz = np.empty((len(idx), 3))
    data = env.physics.data.ptr
    for k, t in enumerate(idx):
        env._set_physics_state(cols["sim.state"][t])
        xyz[k] = data.xpos[body_id]
    frames = {}
    for cam in cameras:
        x = torch.from_numpy(np.ascontiguousarray(cols[f"observation.images.{cam}"][idx])).permute(0, 3, 1, 2)
        if tuple(x.shape[-2:]) != (image_size, image_size):
            x = F.interpolate(x.float(), size=(image_size, image_size), mode="bilinear", antialias=True,
                              align_corners=False).round().clamp(0, 255).to(torch.uint8)
        frames[cam] = x.contiguous()
    return frames, xyz, idx


@torch.no_grad()
def codec_features(codec, frames: torch.Tensor, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(patch grid [n, C, g, g], reconstructions [n, 3, S, S] in [0, 1])`` of uint8 frames, fp32:
    the grid as ``CodecPatchFeatures`` gives it to the history encoder, the reconstruction
    ``decode(encode(x).mean)``."""
    from pact_rl.modules.history_features import CodecPatchFeatures

    backend = CodecPatchFeatures(codec)
    grids, recons = [], []
    for i in range(0, len(frames), batch_size):
        x = frames[i: i + batch_size]
        grids.append(backend(x))
        recons.append(codec.decode(codec.encode(x)[0]).float().clamp(0, 1))
    return torch.cat(grids), torch.cat(recons)


def placed_scenes(ds, env, episode: int, body_id: int, cameras, n: int, range_xy: np.ndarray, z: float,
                  seed: int):
    """The controlled set: ``n`` renders of ``episode``'s scene (its frame 0: arms at the start
    pose) with only body ``body_id`` moved to xy uniform over ``range_xy`` ``[[x0, x1], [y0, y1]]``
    at height ``z``, upright. ``env`` renders ``cameras`` at the codec's size. Returns ``(frames
    {camera: uint8 [n, 3, S, S]}, xy [n, 2], object masks {camera: bool [n, S, S]})``."""
    import mujoco

    from pact_rl.data.object_masks import ObjectSegmenter
    from pact_rl.data.record import restore_frame

    restore_frame(ds, episode, 0, env=env)
    model, data = env.physics.model.ptr, env.physics.data.ptr
    adr = model.jnt_qposadr[model.body_jntadr[body_id]]
    rng = np.random.default_rng(seed)
    xy = np.column_stack([rng.uniform(*range_xy[0], n), rng.uniform(*range_xy[1], n)])
    seg = ObjectSegmenter(env.task, model, cameras, env.task.image_size)
    frames, masks = {c: [] for c in cameras}, {c: [] for c in cameras}
    try:
        for x, y in xy:
            data.qpos[adr:adr + 7] = [x, y, z, 1.0, 0.0, 0.0, 0.0]
            mujoco.mj_forward(model, data)
            images, m = env.task._renderer.render(data), seg.masks(data)
            for c in cameras:
                frames[c].append(images[c])
                masks[c].append(m[c])
    finally:
        seg.close()
    return ({c: torch.from_numpy(np.stack(v)).permute(0, 3, 1, 2).contiguous() for c, v in frames.items()}, xy,
            {c: torch.from_numpy(np.stack(v)) for c, v in masks.items()})


def probe_set(feats_train: dict, y_train: torch.Tensor, groups: np.ndarray, feats_test: dict,
              y_test: torch.Tensor, cfg: ProbeConfig, label: str = "") -> dict:
    """``{feature: {"dim", "alpha", "rmse_cm", "train_rmse_cm"}, "constant": {...}}``: ridge probes
    (:func:`fit_ridge`) of every feature set ``[n, d]`` in ``feats_*`` and the train-mean predictor."""
    probes = {}
    for f in feats_train:
        print(f"probe{label}: ridge on {f} ({len(y_train)} train / {len(y_test)} held-out frames)", flush=True)
        pred, alphas, fitted = fit_ridge(feats_train[f], y_train, groups, feats_test[f], cfg.alphas, cfg.folds)
        probes[f] = {"dim": int(feats_train[f].shape[1]), "alpha": {"x": alphas[0], "y": alphas[1]},
                     "rmse_cm": rmse_cm(pred, y_test), "train_rmse_cm": rmse_cm(fitted, y_train)}
    mean = y_train.double().mean(0, keepdim=True)
    probes["constant"] = {"dim": 0, "alpha": None, "rmse_cm": rmse_cm(mean.expand_as(y_test), y_test),
                          "train_rmse_cm": rmse_cm(mean.expand_as(y_train), y_train)}
    return probes


def _features_of(codec, frames: dict, cameras, batch_size: int) -> tuple[dict, dict]:
    """Per feature set ``[n, d]`` (cameras concatenated), and the reconstructions per camera."""
    per_cam, recons = {f: [] for f in FEATURES}, {}
    for cam in cameras:
        grid, recon = codec_features(codec, frames[cam], batch_size)
        per_cam["patches"].append(grid.flatten(1))
        per_cam["reconstructions"].append(recon.flatten(1))
        per_cam["pixels"].append((frames[cam].float() / 255.0).flatten(1))
        recons[cam] = recon
    return {f: torch.cat(v, dim=1) for f, v in per_cam.items()}, recons


# ------------------------------------------------------------------------------------ run
def run(cfg: ProbeConfig) -> dict:
    """Fit and score the probes; returns the ``probe_objects.json`` dict (also written under ``cfg.out``)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from tqdm import tqdm

    from pact_rl import pretrained
    from pact_rl.collectors.evaluate import write_json_atomic
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.data.object_masks import ObjectMasks, _sim_meta
    from pact_rl.data.split import split_episodes
    from pact_rl.envs import make_dm_env
    from pact_rl.errors import UsageError
    from pact_rl.metrics import object_psnr_summary, psnr
    from pact_rl.modules.codec import codec_fingerprint

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    ds = open_dataset(cfg.root)
    env_cfg = _sim_meta(ds)["env"]
    cams = list(cfg.cameras or ds.cameras)
    missing = [c for c in cams if c not in ds.cameras]
    if missing:
        raise UsageError("cameras", f"cameras of the dataset {ds.cameras}", cams)
    codec = pretrained.codec(cfg.codec).float().eval()
    size = codec.config.image_size
    split = split_episodes(cfg.root, val_fraction=cfg.val_fraction, seed=cfg.split_seed)
    if not split.val:
        raise UsageError("root", "a dataset of at least 2 episodes (one to fit, one held out)", str(cfg.root))
    env = make_dm_env(env_cfg["task"], variant=env_cfg["variant"], action_mode=env_cfg["action_mode"],
                      cameras=(), image_size=size)
    try:
        model = env.physics.model.ptr
        body = _object_body(env.task, model, cfg.body)
        body_id = model.body(body).id
        parts = {"train": [], "val": []}
        with tqdm(total=len(split.train) + len(split.val), desc="probe: frames + targets", unit="ep") as bar:
            for part, eps in (("train", split.train), ("val", split.val)):
                for e in eps:
                    parts[part].append((e, *load_episode(ds, env, e, body_id, cams, cfg.frame_stride, size)))
                    bar.update(1)
    finally:
        env.close()
    t_data = time.perf_counter()

    feats = {p: {f: [] for f in FEATURES} for p in parts}
    targets, groups, recon_eval = {p: [] for p in parts}, {p: [] for p in parts}, []
    with tqdm(total=len(split.train) + len(split.val), desc="probe: codec features", unit="ep") as bar:
        for part, rows in parts.items():
            for e, frames, xyz, idx in rows:
                f_ep, recons = _features_of(codec, frames, cams, cfg.batch_size)
                for f in FEATURES:
                    feats[part][f].append(f_ep[f])
                if part == "val":
                    recon_eval += [(e, cam, idx, recons[cam], frames[cam]) for cam in cams]
                targets[part].append(torch.from_numpy(xyz[:, :2]))
                groups[part].append(np.full(len(xyz), e))
                bar.update(1)
    y = {p: torch.cat(targets[p]) for p in parts}
    g_train = np.concatenate(groups["train"])
    t_feat = time.perf_counter()

    probes = probe_set({f: torch.cat(feats["train"][f]) for f in FEATURES}, y["train"], g_train,
                       {f: torch.cat(feats["val"][f]) for f in FEATURES}, y["val"], cfg)
    t_fit = time.perf_counter()

    # the codec's reconstruction quality on the held-out frames, over the frame and the objects
    masks = ObjectMasks(ds, size=size).episodes(split.val, cams)
    rec = torch.cat([r for _, _, _, r, _ in recon_eval])
    real = torch.cat([x for _, _, _, _, x in recon_eval]).float() / 255.0
    m = torch.cat([torch.from_numpy(masks[(e, cam)][idx]) for e, cam, idx, _, _ in recon_eval])
    p = psnr(rec, real)
    reconstruction = {"psnr": float(p[torch.isfinite(p)].mean()), "frames": len(rec),
                      **object_psnr_summary(rec, real, m)}

    placed = None
    if cfg.placed:
        starts = np.stack([xyz[0] for part in parts.values() for _, _, xyz, _ in part])
        z = float(min(xyz[:, 2].min() for part in parts.values() for _, _, xyz, _ in part))
        range_xy = np.stack([starts[:, :2].min(0), starts[:, :2].max(0)], axis=1)  # [[x0, x1], [y0, y1]]
        env = make_dm_env(env_cfg["task"], variant=env_cfg["variant"], action_mode=env_cfg["action_mode"],
                          cameras=tuple(cams), image_size=size)
        try:
            frames, xy, pmasks = placed_scenes(ds, env, split.val[0], body_id, cams, cfg.placed, range_xy, z,
                                               cfg.split_seed)
        finally:
            env.close()
        f_all, recons = _features_of(codec, frames, cams, cfg.batch_size)
        n_fit, target = int(0.75 * cfg.placed), torch.from_numpy(xy)
        blocks = np.arange(n_fit) * 5 // n_fit
        pprobes = probe_set({f: v[:n_fit] for f, v in f_all.items()}, target[:n_fit], blocks,
                            {f: v[n_fit:] for f, v in f_all.items()}, target[n_fit:], cfg, " (placed)")
        prec = torch.cat([recons[c] for c in cams])
        preal = torch.cat([frames[c] for c in cams]).float() / 255.0
        pp = psnr(prec, preal)
        placed = {"frames": {"train": n_fit, "test": cfg.placed - n_fit}, "layout_episode": split.val[0],
                  "range_xy_m": range_xy.tolist(), "z_m": z, "probes": pprobes,
                  "reconstruction": {"psnr": float(pp[torch.isfinite(pp)].mean()), "frames": len(prec),
                                     **object_psnr_summary(prec, preal, torch.cat([pmasks[c] for c in cams]))}}

    result = {"format": FORMAT, "dataset": str(cfg.root), "codec": str(cfg.codec),
              "codec_fingerprint": codec_fingerprint(codec), "task": env_cfg["task"], "body": body,
              "target": f"world xy of body {body!r} (metres; errors in cm)", "cameras": cams, "image_size": size,
              "frame_stride": cfg.frame_stride, "config": {k: list(v) if isinstance(v, tuple) else v
                                                           for k, v in asdict(cfg).items()},
              "split": {"train": split.train, "val": split.val},
              "frames": {"train": int(len(y["train"])), "val": int(len(y["val"]))},
              "target_std_cm": {"x": float(y["val"][:, 0].std() * 100), "y": float(y["val"][:, 1].std() * 100)},
              "probes": probes, "reconstruction": reconstruction, "placed": placed,
              "timing_s": {"data": t_data - t0, "features": t_feat - t_data, "fit": t_fit - t_feat,
                           "wall": time.perf_counter() - t0}}
    from pact_rl.training import portable_record

    result = portable_record(result)  # no absolute local paths in the record
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "probe_objects.json", result)
    return result


def _print_probes(probes: dict) -> None:
    print(f"{'features':>16} {'dim':>7} {'RMSE x cm':>10} {'y cm':>7} {'xy cm':>7}   {'train xy':>8}")
    for name, p in probes.items():
        r, t = p["rmse_cm"], p["train_rmse_cm"]
        print(f"{name:>16} {p['dim']:>7} {r['x']:>10.2f} {r['y']:>7.2f} {r['xy']:>7.2f}   {t['xy']:>8.2f}")


def _print_reconstruction(rec: dict, what: str) -> None:
    obj = "-" if rec["psnr_object"] is None else f"{rec['psnr_object']:.2f}"
    pooled = "-" if rec["psnr_object_pooled"] is None else f"{rec['psnr_object_pooled']:.2f}"
    print(f"reconstructions ({what}): PSNR {rec['psnr']:.2f} dB, object-region PSNR {obj} dB "
          f"(pooled {pooled} dB, {rec['object_frames']} of {rec['frames']} frames with the object in view, "
          f"{rec['object_pixels']:.1f} px each on average)")


def print_summary(result: dict) -> None:
    print(f"{result['task']} / {result['body']} xy from {result['cameras']} at {result['image_size']} px, codec "
          f"{result['codec']}: {result['frames']['train']} train / {result['frames']['val']} held-out frames "
          f"(every {result['frame_stride']}); held-out target std x {result['target_std_cm']['x']:.2f} cm, "
          f"y {result['target_std_cm']['y']:.2f} cm")
    _print_probes(result["probes"])
    _print_reconstruction(result["reconstruction"], "held-out")
    placed = result.get("placed")
    if placed:
        print(f"placed: only the {result['body']} moves (arms at the start pose), {placed['frames']['train']} fit / "
              f"{placed['frames']['test']} scored frames")
        _print_probes(placed["probes"])
        _print_reconstruction(placed["reconstruction"], "placed")


def parse_args(argv: list[str] | None = None) -> ProbeConfig:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, help="dataset recorded by pact-rl collect")
    p.add_argument("--codec", required=True,
                   help="shipped policy name, policy or train_codec checkpoint directory, or save_codec path")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--cameras", nargs="+", default=None, help="default: the dataset's")
    p.add_argument("--body", default=None, help="object body (default: the task's first prop)")
    p.add_argument("--frame-stride", type=int, default=2)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--alphas", type=float, nargs="+", default=list(DEFAULT_ALPHAS))
    p.add_argument("--placed", type=int, default=0,
                   help="add N controlled frames: arms at the start pose, only the object moved")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--threads", type=int, default=None)
    return ProbeConfig(**vars(p.parse_args(argv)))


def main(argv: list[str] | None = None) -> dict:
    cfg = parse_args(argv)
    result = run(cfg)
    print_summary(result)
    print(f"wrote {Path(cfg.out) / 'probe_objects.json'} ({result['timing_s']['wall']:.1f} s)")
    return result


if __name__ == "__main__":
    main()

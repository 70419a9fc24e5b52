"""Shipped policy checkpoints, loaded by name: ``pact_rl.pretrained.load("tiny-transfer-cube")``.

A shipped checkpoint is a folder ``<root>/<name>/`` of safetensors and JSON files only, written by
:func:`export_pretrained` (``recipes/export_pretrained.py``) from a ``recipes/train_wam.py``
checkpoint::

    policy.json            format, cameras, variant, horizon, weights dtype, where the codec is
                           stored, and the fingerprints loading checks (codec, flow, history)
    record.json            the training record: train_config, step, dataset (episodes, seeds),
                           commit, evaluation summary, and an "export" section
    history/               save_history_encoder; its frozen CodecPatchFeatures hold the codec,
                           which is stored only there and reused as the previews' decoder
    flow.safetensors/.json save_flow layout (bf16 exports: bf16 matrices, fp32 fingerprint)
    codec.safetensors/.json only when the history encoder does not hold the codec
    normalizers/action.json, normalizers/latents.<cam>.json
    reviewer/              optional: the learned Proposal Review reviewer of this policy's proposals
                           (reviewer.json + reviewer.safetensors; ``pact_rl.pretrained.reviewer(name)``)

Loading never runs code: every file must be ``.json`` or ``.safetensors`` (no pickle, no
``train_state.pt``, no Python), Hugging Face configs must not name remote code (``auto_map``), and
the rebuilt codec, flow and history encoder must reproduce the fingerprints in ``policy.json``.
bf16 exports store matrices (``ndim >= 2``) in bf16 and load them into float32 modules; the
fingerprints are those of the loaded float32 weights.

Where names are looked up, first to last (the first folder holding a name wins):
``root=`` when given (then only it), else the directories in the ``PACT_RL_PRETRAINED``
environment variable (``os.pathsep``-separated), then this package's directory, which is
installed with the package (``pyproject.toml`` package data). A name is lowercase letters and
digits in ``-``-separated words, and a folder counts only if it holds a ``policy.json``.

Examples:
    >>> from pact_rl import pretrained
    >>> pretrained.list()                # the shipped names
    ['tiny-transfer-cube']
    >>> record = pretrained.info("tiny-transfer-cube")   # train_config, dataset, commit, evaluation
    >>> "train_config" in record and "evaluation" in record
    True
    >>> policy = pretrained.load("tiny-transfer-cube", steps=10)   # a PactWAMPolicy
    >>> type(policy.history_encoder.features.codec).__name__   # the history backend and previews' decoder
    'TiTokVAE'
    >>> reviewer = pretrained.reviewer("tiny-transfer-cube")   # its learned Proposal Review reviewer
    >>> type(reviewer).__name__
    'LearnedReviewer'
"""

from __future__ import annotations

import builtins
import json
import os
import re
from pathlib import Path

from pact_rl._lazy import lazy_exports

__all__ = ["ENV_VAR", "PACKAGE_DIR", "PRETRAINED_FORMAT", "MAX_BYTES", "CheckpointNotFound", "roots", "list",
           "info", "path", "policy_info", "resolve", "is_shipped", "load", "codec", "reviewer", "has_reviewer",
           "check_files", "weights_digest",
           "export_pretrained", "action_difference", "check_bf16"]

ENV_VAR = "PACT_RL_PRETRAINED"
PACKAGE_DIR = Path(__file__).resolve().parent
PRETRAINED_FORMAT = "pact_rl.pretrained/1"
MAX_BYTES = 40_000_000  # a shipped folder's size limit (40 MB)
ALLOWED_SUFFIXES = (".json", ".safetensors")
NAME_PATTERN = re.compile(r"[a-z0-9]+(?:-[a-z0-9]+)*")


# ------------------------------------------------------------------------------------ registry
class CheckpointNotFound(FileNotFoundError, ValueError):
    """A checkpoint value that is neither an existing path nor a shipped name (a ``ValueError`` too,
    so that ``pact-rl evaluate`` reports it as a usage error)."""


def roots(root: str | os.PathLike | None = None) -> builtins.list[Path]:
    """The directories searched for shipped names, first to last (module docstring)."""
    if root is not None:
        return [Path(root)]
    extra = [Path(p) for p in os.environ.get(ENV_VAR, "").split(os.pathsep) if p]
    return [*extra, PACKAGE_DIR]


def _folders(root=None) -> dict[str, Path]:
    found: dict[str, Path] = {}
    for r in roots(root):
        if not r.is_dir():
            continue
        for d in sorted(r.iterdir()):
            if NAME_PATTERN.fullmatch(d.name) and d.is_dir() and (d / "policy.json").is_file():
                found.setdefault(d.name, d)
    return found


def list(*, root: str | os.PathLike | None = None) -> builtins.list[str]:  # noqa: A001 - the promised name
    """Names of the shipped checkpoints, sorted (``[]`` when none is shipped)."""
    return sorted(_folders(root))


def path(name: str, *, root: str | os.PathLike | None = None) -> Path:
    """The folder of the shipped checkpoint ``name``; a ``ValueError`` naming the available ones if
    there is none."""
    folders = _folders(root)
    if not isinstance(name, str) or name not in folders:
        available = ", ".join(sorted(folders)) or "none"
        where = ", ".join(str(r) for r in roots(root))
        raise ValueError(f"unknown pretrained checkpoint {name!r}; available: {available} (searched {where}; "
                         f"add directories with {ENV_VAR})")
    return folders[name]


def info(name: str, *, root: str | os.PathLike | None = None) -> dict:
    """The training record of ``name`` (its ``record.json``): train_config, step, dataset, commit,
    evaluation, export."""
    return json.loads((path(name, root=root) / "record.json").read_text())


def policy_info(name: str, *, root: str | os.PathLike | None = None) -> dict:
    """The loading metadata of ``name`` (its ``policy.json``): cameras, horizon, dtype, fingerprints."""
    return json.loads((path(name, root=root) / "policy.json").read_text())


def is_shipped(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` is a shipped checkpoint (its ``policy.json`` has the pretrained format),
    as opposed to a ``recipes/train_wam.py`` checkpoint."""
    meta = Path(folder) / "policy.json"
    if not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("format") == PRETRAINED_FORMAT
    except (json.JSONDecodeError, AttributeError):
        return False


def resolve(checkpoint: str | os.PathLike, *, root: str | os.PathLike | None = None) -> Path:
    """A policy checkpoint's directory from a path or a shipped name: an existing path wins, then a
    shipped name (its folder). Anything else raises :class:`CheckpointNotFound` (a
    ``FileNotFoundError``) listing the shipped names."""
    p = Path(checkpoint)
    if p.exists():
        return p
    if isinstance(checkpoint, str) and checkpoint in _folders(root):
        return path(checkpoint, root=root)
    available = ", ".join(list(root=root)) or "none"
    raise CheckpointNotFound(f"checkpoint {os.fspath(checkpoint)!r}: no such directory and no shipped checkpoint of "
                            f"that name (shipped: {available})")


# ------------------------------------------------------------------------------------ loading
def check_files(folder: str | os.PathLike) -> int:
    """Refuse a folder holding anything but plain ``.json`` / ``.safetensors`` files (pickles,
    ``train_state.pt``, Python, links); returns the total size in bytes."""
    folder = Path(folder)
    total, bad = 0, []
    for f in sorted(folder.rglob("*")):
        if f.is_symlink() or not (f.is_dir() or f.is_file()):
            bad.append(f"{f.relative_to(folder)} (not a plain file)")
        elif f.is_file():
            if f.suffix not in ALLOWED_SUFFIXES:
                bad.append(str(f.relative_to(folder)))
            total += f.stat().st_size
    if bad:
        raise ValueError(f"{folder}: a shipped checkpoint holds only {' and '.join(ALLOWED_SUFFIXES)} files "
                         f"(loading must run no code); found {bad}")
    return total


def _check_hf_configs(history: Path) -> None:
    """Hugging Face JSON of the history encoder must name no remote code (``auto_map``)."""
    for sub in ("qwen", "dinov3"):
        for f in sorted((history / sub).glob("*.json")):
            data = json.loads(f.read_text())
            if isinstance(data, dict) and ("auto_map" in data or data.get("trust_remote_code")):
                raise ValueError(f"{f}: names remote code (auto_map / trust_remote_code); shipped checkpoints "
                                 "load built-in transformers classes only")


def _check(what: str, folder: Path, got: str, meta: dict, key: str) -> None:
    want = meta.get(key)
    if got != want:
        raise ValueError(f"pretrained {folder.name!r}: the {what} in {folder} has fingerprint {got}, policy.json "
                         f"records {key}={want}; the folder was modified or mixes checkpoints")


def load(name: str | os.PathLike, *, root: str | os.PathLike | None = None, steps: int = 10,
         bf16: bool | str | None = False, generator=None, map_location="cpu", reuse_context_kv: bool = True):
    """A :class:`pact_rl.modules.actor.PactWAMPolicy` from a shipped name (or a shipped folder's path).

    Checks the file types, the Hugging Face configs and the codec / flow / history fingerprints
    (module docstring). The codec is ``policy.history_encoder.features.codec`` (also the previews'
    decoder); ``policy.metadata`` is the folder's ``policy.json``. ``steps``, ``bf16`` (``False``:
    fp32, ``True``, or ``"auto"``: bf16 where the device computes it natively), ``generator``,
    ``reuse_context_kv`` as in :func:`pact_rl.modules.actor.load_policy`."""
    from pact_rl.modules.actor import assemble_policy
    from pact_rl.modules.codec import codec_fingerprint, load_codec
    from pact_rl.modules.flow import flow_fingerprint, load_flow
    from pact_rl.modules.history import load_history_encoder
    from pact_rl.modules.history_features import CodecPatchFeatures

    folder = Path(name) if Path(name).exists() else path(name, root=root)  # as resolve(): a path wins
    meta_file = folder / "policy.json"
    if not meta_file.is_file():
        raise FileNotFoundError(f"pretrained: {meta_file} not found; expected a folder written by export_pretrained")
    meta = json.loads(meta_file.read_text())
    if meta.get("format") != PRETRAINED_FORMAT:
        raise ValueError(f"pretrained: {meta_file} has format {meta.get('format')!r}, expected {PRETRAINED_FORMAT!r} "
                         "(a recipes/train_wam.py checkpoint loads with pact_rl.modules.actor.load_policy)")
    check_files(folder)
    _check_hf_configs(folder / "history")
    encoder = load_history_encoder(folder / "history", map_location=map_location)
    if meta.get("codec") == "history":
        if not isinstance(encoder.features, CodecPatchFeatures):
            raise ValueError(f"pretrained {folder.name!r}: policy.json stores the codec in the history encoder, "
                             f"whose backend is {encoder.features.name!r}")
        codec = encoder.features.codec
        what = "codec (history/model.safetensors, features.codec.*)"
    else:
        codec = load_codec(folder / "codec", map_location=map_location)
        what = "codec (codec.safetensors)"
    _check(what, folder, codec_fingerprint(codec), meta, "codec_fingerprint")
    _check("history encoder (history/model.safetensors)", folder, weights_digest(encoder), meta,
           "history_fingerprint")
    flow = load_flow(folder / "flow", map_location=map_location)
    _check("flow (flow.safetensors)", folder, flow_fingerprint(flow), meta, "flow_fingerprint")
    return assemble_policy(meta, encoder, flow, codec, folder / "normalizers", steps=steps, bf16=bf16,
                           generator=generator, map_location=map_location, reuse_context_kv=reuse_context_kv)


def codec(source: str | os.PathLike, *, root: str | os.PathLike | None = None, map_location="cpu"):
    """The :class:`pact_rl.modules.codec.TiTokVAE` that ``source`` names, in eval mode:

    * a shipped name or folder: ``load(source).history_encoder.features.codec`` (files and
      fingerprints checked as :func:`load` checks them; the history encoder's patch grid and the
      previews' decoder);
    * a ``recipes/train_wam.py`` policy directory (``policy.json`` + ``codec.*``): its ``codec``;
    * a ``recipes/train_codec.py`` checkpoint directory (``codec.json`` + ``codec.safetensors``);
    * a ``save_codec`` path, with or without its extension.

    An existing path wins over a shipped name; anything else raises :class:`CheckpointNotFound`."""
    from pact_rl.modules.codec import load_codec

    p = Path(source)
    if p.is_dir():
        if is_shipped(p):
            return load(p, map_location=map_location).history_encoder.features.codec.eval()
        if (p / "codec.json").is_file():
            return load_codec(p / "codec", map_location=map_location).eval()
        raise FileNotFoundError(f"codec: {p} holds no codec (expected a shipped policy folder, a train_wam policy "
                                "directory or a train_codec checkpoint with codec.json + codec.safetensors)")
    if p.with_suffix(".json").is_file() or p.is_file():
        return load_codec(p, map_location=map_location).eval()
    if isinstance(source, str) and source in _folders(root):
        return load(path(source, root=root), map_location=map_location).history_encoder.features.codec.eval()
    available = ", ".join(list(root=root)) or "none"
    raise CheckpointNotFound(f"codec {os.fspath(source)!r}: no such file or directory and no shipped checkpoint of "
                             f"that name (shipped: {available})")


def has_reviewer(name: str | os.PathLike, *, root: str | os.PathLike | None = None) -> bool:
    """Whether the shipped checkpoint ships a learned Proposal Review reviewer (``reviewer/``)."""
    folder = Path(name) if Path(name).exists() else path(name, root=root)
    return (folder / "reviewer" / "reviewer.json").is_file()


def reviewer(name: str | os.PathLike, *, root: str | os.PathLike | None = None, **options):
    """The learned reviewer shipped with policy ``name``
    (:class:`pact_rl.modules.learned_reviewer.LearnedReviewer` from ``<folder>/reviewer/``; it reviews
    that policy's own proposals). ``options`` go to ``LearnedReviewer`` (e.g. ``num_threads``)."""
    from pact_rl.modules.learned_reviewer import LearnedReviewer

    folder = Path(name) if Path(name).exists() else path(name, root=root)
    sub = folder / "reviewer"
    if not (sub / "reviewer.json").is_file():
        raise FileNotFoundError(f"pretrained {folder.name!r}: no reviewer shipped ({sub}/reviewer.json missing)")
    check_files(sub)
    return LearnedReviewer(sub, **options)


def weights_digest(module) -> str:
    """A short hex digest of every tensor of ``module.state_dict()`` (names, dtypes, shapes, bytes).

    Weights only: ``HistoryEncoderConfig`` is not hashed, so a field added to it later cannot refuse
    a shipped folder (``pact_rl.modules.checkpoint.fingerprint`` hashes a config field added later
    only when it leaves its default)."""
    import hashlib

    import torch

    h = hashlib.sha256()
    for key, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{key}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


# writing folders (torch at import) stays out of list / info / the CLI until used
__getattr__, __dir__, _ = lazy_exports(__name__, {"export": ("export_pretrained", "action_difference", "check_bf16")},
                                       globals())

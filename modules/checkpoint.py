"""Weights + config checkpoints of the project's modules: ``<path>.safetensors`` and ``<path>.json``.

One format for every module with a ``config`` dataclass (the codec, the flow transformer): the
weights as safetensors, and a JSON file with a format tag, the config and a fingerprint of config
and weights, both written atomically (temporary file + ``os.replace``). Loading rebuilds the module
from its config, loads the weights strictly and checks the fingerprint.

What the fingerprint hashes (schema 2): the config fields that change the computation, not the
config class's current field list. A field added later with a default is hashed only when it
differs from that default, so adding one keeps every earlier fingerprint (and every checkpoint,
``policy.json`` and latent-cache key that records one). A config class may name the fields it
hashes even at their defaults (``FINGERPRINT_BASE_FIELDS``): the codec and flow configs list the
fields they had when schema 1 hashed the whole ``to_dict()``, which keeps the value of every
fingerprint written then. A file whose config predates even those fields still loads: loading
also accepts schema 1's hash of the config exactly as the file stores it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Callable

import torch

__all__ = ["FINGERPRINT_SCHEMA", "atomic_write", "checkpoint_paths", "fingerprint", "fingerprint_config",
           "legacy_fingerprint", "save_checkpoint", "load_checkpoint"]

FINGERPRINT_SCHEMA = 2


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` then rename ``tmp`` to ``path``: readers never see a half-written file."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def checkpoint_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(<path>.safetensors, <path>.json)``; ``path`` may carry either extension or none."""
    base = Path(path)
    if base.suffix in (".safetensors", ".json"):
        base = base.with_suffix("")
    return base.with_name(base.name + ".safetensors"), base.with_name(base.name + ".json")


def _plain(value):
    """``value`` as JSON would give it back (tuples as lists), for comparing with a default."""
    return json.loads(json.dumps(value))


def fingerprint_config(config) -> dict:
    """What :func:`fingerprint` hashes of a config dataclass: its ``to_dict()`` restricted to the
    fields that differ from their defaults, plus those in the class's ``FINGERPRINT_BASE_FIELDS``
    (hashed whatever their value). A class without base fields gets the schema number in the dict;
    one with them gets exactly schema 1's dict while no later field leaves its default."""
    values = config.to_dict()
    base = getattr(type(config), "FINGERPRINT_BASE_FIELDS", None)
    defaults = {}
    for f in dataclasses.fields(config):
        if f.default is not dataclasses.MISSING:
            defaults[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            defaults[f.name] = f.default_factory()
    kept = {k: v for k, v in values.items()
            if (base is not None and k in base) or k not in defaults or _plain(v) != _plain(defaults[k])}
    return kept if base is not None else {"fingerprint_schema": FINGERPRINT_SCHEMA, **kept}


def _digest(config_json: dict, model: torch.nn.Module) -> str:
    h = hashlib.sha256(json.dumps(config_json, sort_keys=True).encode())
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


def fingerprint(model: torch.nn.Module) -> str:
    """A short hex digest of ``model.config`` (:func:`fingerprint_config`) and every parameter/buffer
    (names, dtypes, shapes, bytes)."""
    return _digest(fingerprint_config(model.config), model)


def legacy_fingerprint(config_dict: dict, model: torch.nn.Module) -> str:
    """Schema 1's digest: the whole config dict (as a checkpoint file stores it) and the weights."""
    return _digest(config_dict, model)


def save_checkpoint(path: str | os.PathLike, model: torch.nn.Module, *, format: str) -> tuple[Path, Path]:
    """Write ``model``'s weights and ``{"format", "config", "fingerprint"}``; returns both paths."""
    from safetensors.torch import save_file

    weights, meta = checkpoint_paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write(weights, lambda p: save_file(state, str(p)))
    info = {"format": format, "config": model.config.to_dict(), "fingerprint": fingerprint(model)}
    atomic_write(meta, lambda p: p.write_text(json.dumps(info, indent=2) + "\n"))
    return weights, meta


def load_checkpoint(path: str | os.PathLike, build: Callable[[dict], torch.nn.Module], *, owner: str,
                    writer: str, format: str | None = None,
                    map_location: str | torch.device = "cpu") -> torch.nn.Module:
    """Rebuild with ``build(config_dict)``, load the weights strictly, check format and fingerprint.

    ``owner`` / ``writer`` name the loading and saving functions in error messages; ``format``
    (when given) must match the file's tag (files without a tag are accepted). The recorded
    fingerprint may be schema 2's (:func:`fingerprint`) or schema 1's, the hash of the config dict
    as the file stores it (:func:`legacy_fingerprint`)."""
    from safetensors.torch import load_file

    weights, meta = checkpoint_paths(path)
    for f in (weights, meta):
        if not f.is_file():
            raise FileNotFoundError(f"{owner}: expected {f} (written by {writer}), not found")
    info = json.loads(meta.read_text())
    if format is not None and info.get("format", format) != format:
        raise ValueError(f"{owner}: {meta} has format {info.get('format')!r}, expected {format!r}")
    model = build(info["config"])
    state = load_file(str(weights), device=str(map_location))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{owner}: {weights} does not match its config; missing keys {missing}, "
                         f"unexpected keys {unexpected}")
    model.to(map_location)
    fp = info.get("fingerprint")
    if fp is not None and fp != (now := fingerprint(model)) and fp != legacy_fingerprint(info["config"], model):
        raise ValueError(f"{owner}: fingerprint mismatch for {weights}: file records {fp}, "
                         f"weights and config give {now}")
    return model

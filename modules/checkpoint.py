"""Weights + config checkpoints of the project's modules: ``<path>.safetensors`` and ``<path>.json``.

One format for every module with a ``config`` dataclass (the codec, the flow transformer): the
weights as safetensors, and a JSON file with a format tag, the config and a fingerprint of config
and weights, both written atomically (temporary file + ``os.replace``). Loading rebuilds the module
from its config, loads the weights strictly and checks the fingerprint.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Callable

import torch

__all__ = ["atomic_write", "checkpoint_paths", "fingerprint", "save_checkpoint", "load_checkpoint"]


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


def fingerprint(model: torch.nn.Module) -> str:
    """A short hex digest of ``model.config`` and every parameter/buffer (names, dtypes, shapes, bytes)."""
    h = hashlib.sha256(json.dumps(model.config.to_dict(), sort_keys=True).encode())
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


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
    (when given) must match the file's tag (files without a tag are accepted)."""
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
    if fp is not None and fp != fingerprint(model):
        raise ValueError(f"{owner}: fingerprint mismatch for {weights}: file records {fp}, "
                         f"weights give {fingerprint(model)}")
    return model

"""Writing shipped folders (``pact_rl.pretrained``) from ``recipes/train_wam.py`` checkpoints, and the
fp32-vs-bf16 action check that decides whether a bf16 export loses anything measured.

bf16 exports round every float32 tensor with ``ndim >= 2`` (linear / conv / embedding matrices,
which hold the bytes) to bf16 and keep vectors (biases, norm scales) and integer buffers as they
are. :func:`check_bf16` applies the same rounding in memory and reports how far the actions move on
a fixed noise; the caller decides whether that is nothing.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import torch

from pact_rl.pretrained import MAX_BYTES, NAME_PATTERN, PRETRAINED_FORMAT, check_files, load, weights_digest
from pact_rl.training import portable_path, portable_record

__all__ = ["export_pretrained", "action_difference", "check_bf16", "example_inputs", "round_bf16_", "policy_dir"]

DEFAULT_INSTRUCTION = "pick up the cube and transfer it to the other arm"


def _rounds(t: torch.Tensor) -> bool:
    return t.dtype == torch.float32 and t.ndim >= 2


def round_bf16_(module: torch.nn.Module) -> int:
    """Round ``module``'s float32 matrices (``ndim >= 2``, state dict) to bf16 values in place,
    keeping float32 storage: what a bf16 export loads back. Returns the number of tensors rounded."""
    n = 0
    with torch.no_grad():
        for t in module.state_dict().values():  # detached views of the parameters and buffers
            if _rounds(t):
                t.copy_(t.to(torch.bfloat16))
                n += 1
    return n


def _state(module: torch.nn.Module, bf16: bool) -> dict[str, torch.Tensor]:
    state = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    return {k: v.to(torch.bfloat16) if bf16 and _rounds(v) else v for k, v in state.items()}


def _save_module(path: Path, model: torch.nn.Module, fmt: str, bf16: bool) -> None:
    """``save_checkpoint``'s layout, with bf16 matrices when asked; the recorded fingerprint is that of
    the (already rounded) float32 model, which is what loading rebuilds."""
    from safetensors.torch import save_file

    from pact_rl.modules.checkpoint import atomic_write, checkpoint_paths, fingerprint

    weights, meta = checkpoint_paths(path)
    state = _state(model, bf16)
    atomic_write(weights, lambda p: save_file(state, str(p)))
    info = {"format": fmt, "config": model.config.to_dict(), "fingerprint": fingerprint(model)}
    atomic_write(meta, lambda p: p.write_text(json.dumps(info, indent=2) + "\n"))


def policy_dir(checkpoint_dir: str | os.PathLike) -> Path:
    """``step-X/policy`` given either it or ``step-X``."""
    p = Path(checkpoint_dir)
    for cand in (p, p / "policy"):
        if (cand / "policy.json").is_file():
            return cand
    raise FileNotFoundError(f"checkpoint_dir: no policy.json in {p} or {p / 'policy'}; expected a "
                            "recipes/train_wam.py checkpoint (runs/.../checkpoints/step-X[/policy])")


def export_pretrained(checkpoint_dir: str | os.PathLike, name: str, out_root: str | os.PathLike, *, record: dict,
                      bf16: bool = False, max_bytes: int = MAX_BYTES, overwrite: bool = False) -> Path:
    """Write the shipped folder ``<out_root>/<name>/`` (layout in ``pact_rl.pretrained``) from a
    ``recipes/train_wam.py`` checkpoint and return it.

    Args:
        checkpoint_dir: ``runs/.../checkpoints/step-X/policy`` (or ``step-X``); ``train_state.pt``
            is never read or copied.
        name: the shipped name, lowercase ``-``-separated words (``"tiny-transfer-cube"``).
        out_root: the registry directory (``pact_rl/pretrained`` to ship with the package).
        record: the training record written to ``record.json`` (JSON values): commit, evaluation
            summary, data seeds, ...; ``train_config``, ``step`` and ``dataset`` default to the
            checkpoint's ``policy.json``; an ``"export"`` section is added.
        bf16: store matrices in bf16 (about half the bytes); measure first with :func:`check_bf16`.
        max_bytes: the folder's size limit; a larger export is removed and refused.
        overwrite: replace an existing ``<out_root>/<name>``.

    The codec is stored once, inside the history encoder's weights, when that encoder's frozen
    ``CodecPatchFeatures`` hold the very codec of ``policy.json`` (the recipe's case); otherwise it is
    stored beside it. The folder is built under ``<out_root>/.<name>.partial``, loaded back with every
    check of :func:`pact_rl.pretrained.load`, and only then renamed.
    """
    from pact_rl.data.normalizers import Normalizer
    from pact_rl.modules.actor import POLICY_FORMAT
    from pact_rl.modules.codec import CODEC_FORMAT, codec_fingerprint, load_codec
    from pact_rl.modules.flow import flow_fingerprint, load_flow
    from pact_rl.modules.flow_model import FLOW_FORMAT
    from pact_rl.modules.history import load_history_encoder, save_history_encoder
    from pact_rl.modules.history_features import CodecPatchFeatures

    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ValueError(f"name: expected lowercase letters and digits in '-'-separated words, got {name!r}")
    if not isinstance(record, dict):
        raise TypeError(f"record: expected a dict (the training record), got {type(record).__name__}")
    json.dumps(record)  # a value JSON cannot hold fails here, before anything is written
    src = policy_dir(checkpoint_dir)
    src_meta = json.loads((src / "policy.json").read_text())
    if src_meta.get("format") != POLICY_FORMAT:
        raise ValueError(f"{src / 'policy.json'}: format {src_meta.get('format')!r}, expected {POLICY_FORMAT!r}")
    out_root = Path(out_root)
    final = out_root / name
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} exists; pass overwrite=True to replace it")

    codec = load_codec(src / "codec")
    trained_codec = codec_fingerprint(codec)
    if trained_codec != src_meta["codec_fingerprint"]:
        raise ValueError(f"{src}: the codec has fingerprint {trained_codec}, policy.json records "
                         f"{src_meta['codec_fingerprint']}")
    encoder = load_history_encoder(src / "history")
    flow = load_flow(src / "flow")
    trained_flow = flow_fingerprint(flow)
    shared = (isinstance(encoder.features, CodecPatchFeatures)
              and codec_fingerprint(encoder.features.codec) == trained_codec)
    if shared:
        codec = encoder.features.codec  # one copy: the history backend, also the previews' decoder
    if bf16:
        for m in (encoder, flow) if shared else (encoder, flow, codec):
            round_bf16_(m)
    fingerprints = {"codec_fingerprint": codec_fingerprint(codec), "flow_fingerprint": flow_fingerprint(flow),
                    "history_fingerprint": weights_digest(encoder)}

    partial = out_root / f".{name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    try:
        (partial / "normalizers").mkdir(parents=True)
        save_history_encoder(partial / "history", encoder)
        if bf16:  # the same tensors, matrices in bf16
            from safetensors.torch import save_file

            save_file(_state(encoder, True), str(partial / "history" / "model.safetensors"))
        _save_module(partial / "flow", flow, FLOW_FORMAT, bf16)
        if not shared:
            _save_module(partial / "codec", codec, CODEC_FORMAT, bf16)
        for f in sorted((src / "normalizers").glob("*.json")):
            Normalizer.load(f).save(partial / "normalizers" / f.name)
        meta = {"format": PRETRAINED_FORMAT, "name": name,
                **{k: src_meta[k] for k in ("cameras", "allocation", "variant", "action_dim", "horizon")},
                "action_stride": int(src_meta.get("action_stride", 1)),
                "step": src_meta.get("step"), "weights_dtype": "bfloat16" if bf16 else "float32",
                "codec": "history" if shared else "codec", **fingerprints,
                "trained_codec_fingerprint": trained_codec, "trained_flow_fingerprint": trained_flow}
        (partial / "policy.json").write_text(json.dumps(meta, indent=2) + "\n")
        size = check_files(partial)
        rec = {**{k: src_meta.get(k) for k in ("train_config", "step", "dataset")}, "commit": None,
               "evaluation": None, **record}
        rec["export"] = {"source": portable_path(src), "weights_dtype": meta["weights_dtype"],
                         "codec_stored_in": "history/model.safetensors" if shared else "codec.safetensors",
                         "weights_bytes": size, **fingerprints,
                         "exported": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        (partial / "record.json").write_text(json.dumps(portable_record(rec), indent=2) + "\n")
        size = check_files(partial)
        if size > max_bytes:
            biggest = sorted(((f.stat().st_size, str(f.relative_to(partial))) for f in partial.rglob("*")
                              if f.is_file()), reverse=True)[:3]
            raise ValueError(f"export {name!r}: {size / 1e6:.1f} MB exceeds max_bytes={max_bytes / 1e6:.1f} MB "
                             f"(largest: {', '.join(f'{p} {s / 1e6:.1f} MB' for s, p in biggest)})"
                             + ("" if bf16 else "; bf16=True halves the matrices"))
        load(partial)  # every check the users' load runs
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial, final)
    return final


# ------------------------------------------------------------------------------------ bf16 check
def example_inputs(policy, *, batch_size: int = 2, seed: int = 0, task: str | None = None,
                   instruction: str = DEFAULT_INSTRUCTION):
    """A decision batch for ``policy``: with ``task``, the reset observations of that env on seeds
    ``seed .. seed + batch_size - 1`` (through the policy's history transform); without, seeded
    random uint8 history images, ``instruction``, and (if the encoder reads it) a state drawn from
    its normalizer's statistics."""
    from tensordict import TensorDict

    if task is not None:
        from torchrl.envs import TransformedEnv

        from pact_rl.envs import make_env

        tds = []
        for s in range(seed, seed + batch_size):
            env = TransformedEnv(make_env(task, cameras=policy.cameras, seed=s,
                                          image_size=policy.history_encoder.config.image_size,
                                          action_mode="ee" if policy.action_dim == 16 else "joint"),
                                 policy.history_transform())
            try:
                tds.append(env.reset())
            finally:
                env.close()
        return torch.stack(tds)
    cfg = policy.history_encoder.config
    g = torch.Generator().manual_seed(seed)
    S, N, B = cfg.image_size, cfg.num_frames, batch_size
    images = {c: torch.randint(0, 256, (B, N, 3, S, S), generator=g, dtype=torch.uint8) for c in cfg.cameras}
    td = TensorDict({"history": {"image": images}, "language_instruction": instruction}, batch_size=[B])
    if cfg.state_dim:
        state = torch.randn(B, cfg.state_dim, generator=g)
        norm = policy.history_encoder.state_normalizer
        td.set(("observation", "state"), (norm.denormalize(state) if norm is not None else state).float())
    return td


@torch.no_grad()
def action_difference(policy_a, policy_b, *, inputs=None, seed: int = 0, batch_size: int = 2) -> dict:
    """Run two policies on the same inputs and the same flow noise (a generator seeded with
    ``seed`` for each) and report how far their outputs are apart.

    Returns ``{"action_max_abs"`` (physical units), ``"action_max_abs_normalized"`` (in units of
    the action normalizer, ~ the demonstrations' spread), ``"action_range"`` ([min, max] of policy
    a's actions), ``"preview_max_abs"`` (decoded previews in [0, 1]; ``None`` without previews),
    ``"seed"``, ``"batch_size"}``."""
    if inputs is None:
        inputs = example_inputs(policy_a, batch_size=batch_size, seed=seed)
    outs = []
    for p in (policy_a, policy_b):
        saved = p.sampler.generator
        p.sampler.generator = torch.Generator(next(p.parameters()).device).manual_seed(seed)
        try:
            outs.append(p(inputs.clone()))
        finally:
            p.sampler.generator = saved
    a, b = (o.get(("vla_action", "chunk")).float() for o in outs)
    norm = policy_a.sampler.action_normalizer
    report = {"action_max_abs": float((a - b).abs().max()),
              "action_max_abs_normalized": float((norm.normalize(a) - norm.normalize(b)).abs().max()),
              "action_range": [float(a.min()), float(a.max())], "preview_max_abs": None,
              "seed": seed, "batch_size": int(inputs.batch_size[0])}
    if policy_a.decodes_previews and policy_b.decodes_previews:
        report["preview_max_abs"] = max(float((outs[0].get(("forecast", "image", c)) -
                                               outs[1].get(("forecast", "image", c))).abs().max())
                                        for c in policy_a.cameras)
    return report


def check_bf16(checkpoint_dir: str | os.PathLike, *, seed: int = 0, batch_size: int = 2, steps: int = 10,
               task: str | None = None) -> dict:
    """fp32 vs bf16-rounded weights (the rounding of a bf16 export) of a ``recipes/train_wam.py``
    checkpoint on the same inputs and noise: :func:`action_difference`'s report plus
    ``"rounded_tensors"``. ``task`` takes the inputs from that env's resets (else random images)."""
    from pact_rl.modules.actor import load_policy

    src = policy_dir(checkpoint_dir)
    fp32, rounded = load_policy(src, steps=steps), load_policy(src, steps=steps)
    n = round_bf16_(rounded)
    inputs = example_inputs(fp32, batch_size=batch_size, seed=seed, task=task)
    return {**action_difference(fp32, rounded, inputs=inputs, seed=seed), "rounded_tensors": n,
            "inputs": f"{task} resets" if task else "random images", "steps": steps}

"""Per-channel normalization maps for actions (N_a) and visual latents (N_v), and their inverses.

The paper normalizes actions and visual latents with maps fitted on the *training split only*.
Both are a ``Normalizer`` fitted on one entry of a ``FrameSource`` (``"action"`` for N_a, the
encoder's latent entry for N_v) over the train episodes. Normalization is data preprocessing: it
is applied to batches outside any model and stored next to the checkpoint (``save``/``load``),
never inside a model's parameters.

Modes, per channel of the last dimension (``eps`` keeps constant channels finite):

* ``"mean_std"``: ``x̄ = (x - μ) / (σ + eps)``, with μ, σ the mean and (population) standard
  deviation;
* ``"quantile"``: ``x̄ = 2 (x - q01) / (q99 - q01 + eps) - 1``, with q01, q99 the 1st and 99th
  percentiles (linear interpolation), mapping [q01, q99] to about [-1, 1] without clipping.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict.utils import NestedKey

from pact_rl.data.windows import PLAN_KEY, FrameSource, WindowSampler

MODES = ("mean_std", "quantile")
_STATS = {"mean_std": ("mean", "std"), "quantile": ("q01", "q99")}
_FORMAT = "pact_rl.normalizer"
_VERSION = 1


def _served_episodes(source: FrameSource, episodes: Sequence[int], who: str) -> list[int]:
    """``episodes`` as a list, refused when empty or when ``source`` does not serve one of them."""
    episodes = list(episodes)
    if not episodes:
        raise ValueError(f"{who} needs at least one episode")
    missing = [e for e in episodes if e not in source.lengths]
    if missing:
        raise ValueError(f"episodes {missing} are not served by the source")
    return episodes


@dataclass(frozen=True)
class NormalizerConfig:
    """Settings of a ``Normalizer``.

    Args:
        mode: ``"mean_std"`` or ``"quantile"`` (formulas in the module docstring).
        eps: added to the denominator, ``>= 0``.
    """

    mode: str = "mean_std"
    eps: float = 1e-6

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"NormalizerConfig.mode must be one of {list(MODES)}, got {self.mode!r}")
        if isinstance(self.eps, bool) or not isinstance(self.eps, (int, float)) \
                or not math.isfinite(self.eps) or self.eps < 0:
            raise ValueError(f"NormalizerConfig.eps must be a finite number >= 0, got {self.eps!r}")


class Normalizer:
    """A per-channel affine normalization ``x -> x̄`` and its inverse, fitted on data.

    Args:
        mode: ``"mean_std"`` or ``"quantile"``.
        eps: added to the denominator.

    ``fit`` takes ``x`` [..., D] and computes D statistics over all leading dims; ``normalize``
    (also ``__call__``) and ``denormalize`` take [..., D] and return the same shape, in the
    input's floating dtype (integer inputs become float32) on the input's device.
    """

    def __init__(self, mode: str = "mean_std", eps: float = 1e-6):
        self.config = NormalizerConfig(mode=mode, eps=eps)
        self.stats: dict[str, torch.Tensor] | None = None  # float64 [D] each, names _STATS[mode]

    @classmethod
    def from_config(cls, config: NormalizerConfig) -> Normalizer:
        return cls(mode=config.mode, eps=config.eps)

    @property
    def mode(self) -> str:
        return self.config.mode

    @property
    def eps(self) -> float:
        return self.config.eps

    @property
    def dim(self) -> int | None:
        """Number of channels D, ``None`` before fitting."""
        return None if self.stats is None else len(next(iter(self.stats.values())))

    def __repr__(self) -> str:
        return f"Normalizer(mode={self.mode!r}, eps={self.eps}, dim={self.dim})"

    # -- fitting
    def fit(self, x: torch.Tensor, weights: torch.Tensor | None = None) -> Normalizer:
        """Fit the statistics of ``x`` [..., D] per channel over all leading dims; returns self.

        ``weights`` (``"mean_std"`` only): one weight >= 0 per row of ``x`` (shape ``x.shape[:-1]``),
        for the weighted mean and (population) standard deviation."""
        x = torch.as_tensor(x)
        if x.ndim < 1 or x.numel() == 0:
            raise ValueError(f"fit needs a non-empty tensor [..., D], got shape {list(x.shape)}")
        flat = x.detach().reshape(-1, x.shape[-1]).to("cpu", torch.float64).numpy()  # [n, D]
        if not np.isfinite(flat).all():
            raise ValueError("fit data contains NaN or infinite values")
        if weights is not None:
            if self.mode != "mean_std":
                raise ValueError(f"fit: weights are supported in mode 'mean_std' only, this normalizer's "
                                 f"is {self.mode!r}")
            w = torch.as_tensor(weights).detach().to("cpu", torch.float64).numpy()
            if w.shape != tuple(x.shape[:-1]) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
                raise ValueError(f"fit: weights must be finite, >= 0, not all 0, of shape {list(x.shape[:-1])}, "
                                 f"got shape {list(w.shape)}")
            w = w.reshape(-1, 1) / w.sum()
            mean = (w * flat).sum(0)
            stats = {"mean": mean, "std": np.sqrt((w * (flat - mean) ** 2).sum(0))}
        elif self.mode == "mean_std":
            stats = {"mean": flat.mean(0), "std": flat.std(0)}
        else:
            q01, q99 = np.quantile(flat, [0.01, 0.99], axis=0)
            stats = {"q01": q01, "q99": q99}
        self.stats = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in stats.items()}
        return self

    def fit_from_source(self, source: FrameSource, key: NestedKey, episodes: Sequence[int]) -> Normalizer:
        """Fit on entry ``key`` of every frame of ``episodes`` of ``source`` (each frame once);
        pass the *training* episodes. Returns self."""
        episodes = _served_episodes(source, episodes, "fit_from_source")
        values = [source.gather(e, np.arange(source.lengths[e])).get(key) for e in episodes]
        return self.fit(torch.cat(values))

    def fit_action_targets(self, source: FrameSource, episodes: Sequence[int], horizon: int) -> Normalizer:
        """Fit on the target actions of windows with ``action_targets="plan"`` (``"mean_std"``; pass
        the *training* episodes, and a source built with ``plan=spec``): every frame's ``"action"``
        as :meth:`fit_from_source`, except in episodes whose source serves plans
        (``pact_rl.data.windows.PLAN_KEY``): there the first ``horizon`` rows of every frame's plan,
        each weighing ``1 / horizon`` — so every frame weighs the same, and the statistics are
        those of the windows' targets (a frame's label is a target of ``horizon`` windows; a plan
        frame's window takes its ``horizon`` targets from its plan). Returns self."""
        episodes = _served_episodes(source, episodes, "fit_action_targets")
        values, weights = [], []
        for e in episodes:
            td = source.gather(e, np.arange(source.lengths[e]))
            plan = td.get(PLAN_KEY, None)
            if plan is None:
                action = td.get("action")
                values.append(action.reshape(-1, action.shape[-1]).to(torch.float64))
                weights.append(torch.ones(len(values[-1]), dtype=torch.float64))
            else:
                if plan.ndim != 3 or plan.shape[1] < horizon:
                    raise ValueError(f"episode {e}: its plans {PLAN_KEY} must be [frames, >= {horizon}, A], "
                                     f"got {list(plan.shape)}")
                values.append(plan[:, :horizon].reshape(-1, plan.shape[-1]).to(torch.float64))
                weights.append(torch.full((len(values[-1]),), 1.0 / horizon, dtype=torch.float64))
        return self.fit(torch.cat(values), torch.cat(weights))

    def fit_from_windows(self, sampler: WindowSampler, key: NestedKey) -> Normalizer:
        """Fit on entry ``key`` of every frame of the sampler's episodes (build the sampler with
        ``episodes=split.train``). Returns self."""
        return self.fit_from_source(sampler.source, key, sampler.episodes)

    # -- the maps
    def _affine(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(x as float, center c, half-range h) with x̄ = (x - c) / h."""
        if self.stats is None:
            raise RuntimeError("this Normalizer is not fitted: call fit (or load) first")
        x = torch.as_tensor(x)
        if x.ndim < 1 or x.shape[-1] != self.dim:
            raise ValueError(f"expected a tensor [..., {self.dim}], got shape {list(x.shape)}")
        if not x.is_floating_point():
            x = x.to(torch.float32)
        if self.mode == "mean_std":
            center, scale = self.stats["mean"], self.stats["std"] + self.eps
        else:
            scale = (self.stats["q99"] - self.stats["q01"] + self.eps) / 2
            center = self.stats["q01"] + scale
        return x, center.to(x.device, x.dtype), scale.to(x.device, x.dtype)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """x [..., D] -> x̄ [..., D]."""
        x, center, scale = self._affine(x)
        return (x - center) / scale

    __call__ = normalize

    def denormalize(self, x_bar: torch.Tensor) -> torch.Tensor:
        """x̄ [..., D] -> x [..., D], the inverse of ``normalize``."""
        x_bar, center, scale = self._affine(x_bar)
        return x_bar * scale + center

    # -- persistence
    def state_dict(self) -> dict:
        """``{"mode", "eps", <stat>: float64 tensor [D]}`` (stats: mean/std or q01/q99)."""
        if self.stats is None:
            raise RuntimeError("this Normalizer is not fitted: nothing to save")
        return {"mode": self.mode, "eps": self.eps, **{k: v.clone() for k, v in self.stats.items()}}

    def load_state_dict(self, state: dict) -> Normalizer:
        """Load a ``state_dict``; its mode and eps must be this normalizer's. Returns self."""
        if state.get("mode") != self.mode or state.get("eps") != self.eps:
            raise ValueError(f"state is for mode={state.get('mode')!r}, eps={state.get('eps')!r}, "
                             f"this normalizer has mode={self.mode!r}, eps={self.eps!r}")
        names = _STATS[self.mode]
        if not all(k in state for k in names):
            raise ValueError(f"mode {self.mode!r} needs statistics {list(names)}, the state has "
                             f"{sorted(k for k in state if k not in ('mode', 'eps'))}")
        stats = {k: torch.as_tensor(state[k], dtype=torch.float64).flatten() for k in names}
        if len({len(v) for v in stats.values()}) != 1 or not all(torch.isfinite(v).all() for v in stats.values()):
            raise ValueError(f"statistics {list(names)} must be finite and of equal length, got "
                             f"lengths {[len(v) for v in stats.values()]}")
        self.stats = stats
        return self

    def save(self, path: str | Path) -> Path:
        """Write mode, eps and statistics to a JSON file (float64 values, exact round trip)."""
        path = Path(path)
        state = self.state_dict()
        record = {"format": _FORMAT, "version": _VERSION, "mode": self.mode, "eps": self.eps,
                  "stats": {k: state[k].tolist() for k in _STATS[self.mode]}}
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(record, indent=2))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        """A fitted ``Normalizer`` from a file written by ``save``."""
        path = Path(path)
        try:
            record = json.loads(path.read_text())
            if record.get("format") != _FORMAT or record.get("version") != _VERSION:
                raise ValueError(f"expected format {_FORMAT!r} version {_VERSION}, got "
                                 f"{record.get('format')!r} version {record.get('version')!r}")
            return cls(mode=record["mode"], eps=record["eps"]).load_state_dict(
                {"mode": record["mode"], "eps": record["eps"], **record["stats"]})
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise ValueError(f"cannot load a normalizer from {path}: {err}") from err

"""The conditional flow-matching objective of PACT-WAM (paper Eq. flow_path, flow_loss) as a TorchRL loss.

For each sample: one ``s ~ U[0, 1]``, independent standard Gaussian noises ``ε = (ε_a, ε_v)``,

    X^s = (1 - s) ε + s X,        u = X - ε,
    L   = λ_a / n_a · ||v_a(X^s, s) - u_a||²  +  λ_v / n_v · ||v_v(X^s, s) - u_v||²

with ``n_a = T d_a`` and ``n_v = T V K d_v`` the entries of each modality, averaged over the batch.
``s = 0`` is noise and ``s = 1`` data. TorchRL has no flow-matching loss (``DiffusionBCLoss`` is
DDPM ε-prediction on flat vectors), hence this one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from .flow_model import FlowTransformer

__all__ = ["FlowMatchingLoss", "TIME_SAMPLING", "sample_flow_time", "check_cameras", "join_key"]


def join_key(prefix: NestedKey, name: str) -> tuple[str, ...]:
    """``("target", "latents") + "top" -> ("target", "latents", "top")`` (a str prefix works too)."""
    return (*((prefix,) if isinstance(prefix, str) else tuple(prefix)), name)


def check_cameras(cameras: Sequence[str] | None, flow: FlowTransformer, owner: str) -> tuple[str, ...]:
    """The camera names, one per view of ``flow`` in view order (none for ``action_only``)."""
    cfg = flow.config
    if not cfg.has_visual:
        if cameras:
            raise ValueError(f"{owner}: cameras: the 'action_only' variant has no visual positions, "
                             f"expected no cameras, got {tuple(cameras)!r}")
        return ()
    if cameras is None:
        raise ValueError(f"{owner}: cameras: the {cfg.variant!r} variant needs {cfg.num_views} camera name(s), "
                         f"one per view in view order, got None")
    cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    if not all(isinstance(c, str) and c for c in cameras) or len(set(cameras)) != len(cameras):
        raise ValueError(f"{owner}: cameras: expected distinct non-empty names, got {cameras!r}")
    if len(cameras) != cfg.num_views:
        raise ValueError(f"{owner}: cameras: expected {cfg.num_views} name(s) (FlowConfig.num_views), "
                         f"got {len(cameras)}: {cameras!r}")
    return cameras


def _check_weight(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return float(value)


def get_entry(td: TensorDictBase, key: NestedKey, what: str, available_under: NestedKey | None = None) -> torch.Tensor:
    """``td[key]`` or a KeyError that names the key, what was expected and what is there."""
    value = td.get(key, None)
    if value is None:
        there = ""
        if available_under is not None:
            sub = td.get(available_under, None)
            names = sorted(sub.keys()) if isinstance(sub, TensorDictBase) else []
            there = f"; entries under {available_under!r}: {names}"
        raise KeyError(f"{key!r}: expected {what} in the input tensordict, not found{there}")
    return value


def check_tensor(x: torch.Tensor, key: NestedKey, shape: list[int]) -> None:
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        raise TypeError(f"{key!r}: expected a floating-point tensor {shape}, "
                        f"got {getattr(x, 'dtype', type(x).__name__)}")
    if list(x.shape) != shape:
        raise ValueError(f"{key!r}: expected shape {shape}, got {list(x.shape)}")


def _mean(err: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``err²`` over every entry, or over the entries of the pairs with ``weight`` 1
    (``err`` [B, T, ...], ``weight`` [B, T]); 0 when no pair is real."""
    sq = err.pow(2)
    if weight is None:
        return sq.mean()
    w = weight.reshape(*weight.shape, *([1] * (sq.ndim - 2)))
    n = w.sum() * (sq[0, 0].numel())
    return (sq * w).sum() / n.clamp_min(1.0)


TIME_SAMPLING = ("uniform", "logit_normal", "beta")


def sample_flow_time(n: int, kind: str = "uniform", *, generator: torch.Generator | None = None,
                     device=None) -> torch.Tensor:
    """``n`` flow times in [0, 1] (0 = noise, 1 = data) drawn by ``kind`` (see
    :class:`FlowMatchingLoss`'s ``time_sampling``), with ``generator`` (one uniform or normal draw
    per time, so a seeded generator gives the same times)."""
    if kind == "uniform":
        return torch.rand(n, generator=generator, device=device)
    if kind == "logit_normal":
        return torch.sigmoid(torch.randn(n, generator=generator, device=device))
    if kind == "beta":  # τ ~ Beta(1.5, 1) by its inverse CDF τ = U^(1/1.5); s = 0.999 (1 - τ)
        u = torch.rand(n, generator=generator, device=device)
        return 0.999 * (1.0 - u.pow(1.0 / 1.5))
    raise ValueError(f"time_sampling: expected one of {', '.join(TIME_SAMPLING)}, got {kind!r}")


class FlowMatchingLoss(LossModule):
    """Linear-path conditional flow matching for :class:`~pact_rl.modules.flow.FlowTransformer`.

    Key contract (``B`` samples; keys configurable with :meth:`set_keys`):
        reads  ``("context", "hidden")``         float ``[B, L_c, D_c]``, the context h_t
               ``("context", "mask")``           bool ``[B, L_c]``, True on real context tokens
               ``("target", "action")``          float ``[B, T, d_a]``, *normalized* actions
               ``("target", "latents", cam)``    float ``[B, T, K, d_v]``, *normalized* codec latents,
                                                 for each camera of ``cameras`` (not for ``action_only``)
        returns a TensorDict (batch size ``[]``) with
               ``loss_action``  λ_a · mean squared velocity error over the action entries
               ``loss_visual``  λ_v · mean squared velocity error over the visual entries (not for
                                ``action_only``); TorchRL trainers sum the ``loss_*`` entries
               ``mse_action``, ``mse_visual``  the unweighted errors, detached (diagnostics)

    The context ``[B, L_c, D_c]`` may come from a trainable encoder; its gradient flows. The loss
    arithmetic runs in float32 also under ``torch.autocast``; the network may run in bf16.

    Args:
        flow (FlowTransformer): the velocity network. Its parameters are registered functionally
            (``loss.flow_params``) and are the same tensors as ``flow``'s, so an optimizer over
            ``loss.parameters()`` trains ``flow`` (and a sampler built on it) in place.

    Keyword Args:
        cameras: the camera names in view order (``len == FlowConfig.num_views``); ``None`` for
            ``action_only``.
        lambda_action, lambda_visual: λ_a, λ_v (paper default 1, 1).
        mask_padding: leave the pairs flagged by ``pad_mask`` out of both terms (each modality's
            mean runs over the real pairs' entries); ``False`` (default) learns them, i.e. the
            hold at the end of an episode.
        time_sampling: how the flow time ``s`` (0 = noise, 1 = data) is drawn when not given:
            ``"uniform"`` (default, U[0, 1]), ``"logit_normal"`` (sigmoid of N(0, 1), SD3's) or
            ``"beta"`` (π0's Beta(1.5, 1) over its noise level, here ``s = 0.999 (1 - τ)`` with
            ``τ ~ Beta(1.5, 1)``: more weight on the noisy end).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from pact_rl.modules.flow import FlowConfig, FlowTransformer, FlowMatchingLoss
        >>> flow = FlowTransformer(FlowConfig.tiny(horizon=4, latent_tokens=8, width=64, depth=2, heads=2))
        >>> loss = FlowMatchingLoss(flow, cameras=("top",))
        >>> td = TensorDict({"context": {"hidden": torch.randn(2, 10, 128),
        ...                              "mask": torch.ones(2, 10, dtype=torch.bool)},
        ...                  "target": {"action": torch.randn(2, 4, 14),
        ...                             "latents": {"top": torch.randn(2, 4, 8, 16)}}}, batch_size=[2])
        >>> out = loss(td)
        >>> sorted(out.keys())
        ['loss_action', 'loss_visual', 'mse_action', 'mse_visual']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            context_hidden: the context h_t ``[B, L_c, D_c]``. Defaults to ``("context", "hidden")``.
            context_mask: its key-padding mask ``[B, L_c]`` bool. Defaults to ``("context", "mask")``.
            action: normalized target actions ``[B, T, d_a]``. Defaults to ``("target", "action")``.
            latents: prefix of the normalized target latents; the camera name is appended,
                ``[B, T, K, d_v]`` each. Defaults to ``("target", "latents")``.
            pad_mask: bool ``[B, T]``, true on pairs past the episode's end; read only with
                ``mask_padding=True``. Defaults to ``"action_is_pad"`` (LeRobot's name).
        """

        context_hidden: NestedKey = ("context", "hidden")
        context_mask: NestedKey = ("context", "mask")
        action: NestedKey = ("target", "action")
        latents: NestedKey = ("target", "latents")
        pad_mask: NestedKey = "action_is_pad"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    flow: FlowTransformer
    flow_params: TensorDictParams
    target_flow_params: TensorDictParams

    def __init__(self, flow: FlowTransformer, *, cameras: Sequence[str] | None = None,
                 lambda_action: float = 1.0, lambda_visual: float = 1.0, mask_padding: bool = False,
                 time_sampling: str = "uniform") -> None:
        if not isinstance(flow, FlowTransformer):
            raise TypeError(f"flow: expected a FlowTransformer, got {type(flow).__name__}")
        self._in_keys = self._out_keys = None
        super().__init__()
        self.cameras = check_cameras(cameras, flow, "FlowMatchingLoss")
        self.config = flow.config
        self.register_coeff_buffer("lambda_action", _check_weight(lambda_action, "lambda_action"))
        self.register_coeff_buffer("lambda_visual", _check_weight(lambda_visual, "lambda_visual"))
        if not isinstance(mask_padding, bool):
            raise TypeError(f"mask_padding: expected a bool, got {mask_padding!r}")
        self.mask_padding = mask_padding
        if time_sampling not in TIME_SAMPLING:
            raise ValueError(f"time_sampling: expected one of {', '.join(TIME_SAMPLING)}, got {time_sampling!r}")
        self.time_sampling = time_sampling
        self.convert_to_functional(flow, "flow")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None  # no value estimator; just refresh in_keys

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            k = self.tensor_keys
            self._in_keys = [k.context_hidden, k.context_mask, k.action,
                             *(join_key(k.latents, cam) for cam in self.cameras),
                             *([k.pad_mask] if self.mask_padding else [])]
        return self._in_keys

    @in_keys.setter
    def in_keys(self, value) -> None:
        self._in_keys = value

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            visual = ["loss_visual", "mse_visual"] if self.config.has_visual else []
            self._out_keys = ["loss_action", "mse_action", *visual]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, value) -> None:
        self._out_keys = value

    def _read_targets(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        cfg, keys = self.config, self.tensor_keys
        T = cfg.horizon
        action = get_entry(td, keys.action, f"normalized target actions [B, {T}, {cfg.action_dim}]")
        if not isinstance(action, torch.Tensor) or action.ndim != 3:
            raise ValueError(f"{keys.action!r}: expected shape [B, {T}, {cfg.action_dim}], "
                             f"got {list(getattr(action, 'shape', []))}")
        B = action.shape[0]
        check_tensor(action, keys.action, [B, T, cfg.action_dim])
        if not self.cameras:
            return action, None
        latents = []
        for cam in self.cameras:
            key = join_key(keys.latents, cam)
            z = get_entry(td, key, f"normalized target latents [B, {T}, {cfg.latent_tokens}, {cfg.latent_dim}] "
                                   f"of camera {cam!r}", available_under=keys.latents)
            check_tensor(z, key, [B, T, cfg.latent_tokens, cfg.latent_dim])
            latents.append(z)
        return action, torch.stack(latents, dim=2)  # [B, T, V, K, d_v]

    def forward(self, tensordict: TensorDictBase, *, s: torch.Tensor | None = None,
                noise_action: torch.Tensor | None = None, noise_latents: Mapping[str, torch.Tensor] | None = None,
                generator: torch.Generator | None = None) -> TensorDict:
        """The loss of one batch; see the class docstring for keys.

        Args:
            tensordict: the batch.
            s: flow times ``[B]`` in [0, 1]; drawn by ``time_sampling`` if ``None``.
            noise_action: ε_a ``[B, T, d_a]``; drawn ``N(0, I)`` if ``None``.
            noise_latents: ε_v, camera -> ``[B, T, K, d_v]``; drawn ``N(0, I)`` if ``None``.
            generator: the ``torch.Generator`` used for what is drawn (order: s, ε_a, ε_v).
        """
        keys = self.tensor_keys
        hidden = get_entry(tensordict, keys.context_hidden, "the context h_t [B, L_c, D_c]")
        mask = get_entry(tensordict, keys.context_mask, "the context mask [B, L_c] bool")
        action, latents = self._read_targets(tensordict)
        B, device = action.shape[0], action.device
        if hidden.shape[0] != B:
            raise ValueError(f"{keys.context_hidden!r}: expected batch {B} (that of {keys.action!r}), "
                             f"got shape {list(hidden.shape)}")

        if s is None:
            s = sample_flow_time(B, self.time_sampling, generator=generator, device=device)
        elif not isinstance(s, torch.Tensor) or s.shape != (B,) or not s.is_floating_point() \
                or bool(((s < 0) | (s > 1)).any()):
            raise ValueError(f"s: expected float flow times [{B}] in [0, 1], got "
                             f"{list(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__}")
        x_a = action.float()
        eps_a = torch.randn(x_a.shape, generator=generator, device=device) if noise_action is None \
            else self._check_noise(noise_action, "noise_action", list(x_a.shape))
        s = s.float()
        sa = s[:, None, None]
        xs_a, u_a = (1 - sa) * eps_a + sa * x_a, x_a - eps_a  # X^s and u = X - ε
        xs_v = u_v = None
        if latents is not None:
            x_v = latents.float()
            if noise_latents is None:
                eps_v = torch.randn(x_v.shape, generator=generator, device=device)
            else:
                eps_v = self._stack_noise_latents(noise_latents, list(x_v.shape))
            sv = s[:, None, None, None, None]
            xs_v, u_v = (1 - sv) * eps_v + sv * x_v, x_v - eps_v

        with self.flow_params.to_module(self.flow):
            context = self.flow.precompute_context(hidden, mask)
            v_a, v_v = self.flow(xs_a, xs_v, s, context)

        weight = self._pair_weights(tensordict, B, device)  # [B, T] or None
        with torch.autocast(device_type=device.type, enabled=False):  # the loss in float32
            mse_a = _mean(v_a.float() - u_a, weight)  # = E_batch[ ||v_a - u_a||² / n_a ]
            out = {"loss_action": self.lambda_action * mse_a, "mse_action": mse_a.detach()}
            if v_v is not None:
                mse_v = _mean(v_v.float() - u_v, weight)  # = E_batch[ ||v_v - u_v||² / n_v ]
                out.update(loss_visual=self.lambda_visual * mse_v, mse_visual=mse_v.detach())
        return TensorDict(out, batch_size=[])

    def _pair_weights(self, td: TensorDictBase, B: int, device) -> torch.Tensor | None:
        if not self.mask_padding:
            return None
        key, T = self.tensor_keys.pad_mask, self.config.horizon
        pad = get_entry(td, key, f"the pad mask [B, {T}] bool (mask_padding=True)")
        if pad.dtype != torch.bool or list(pad.shape) != [B, T]:
            raise ValueError(f"{key!r}: expected a bool tensor [{B}, {T}], got {pad.dtype} {list(pad.shape)}")
        return (~pad).to(device=device, dtype=torch.float32)

    @staticmethod
    def _check_noise(noise, name: str, shape: list[int]) -> torch.Tensor:
        if not isinstance(noise, torch.Tensor) or list(noise.shape) != shape or not noise.is_floating_point():
            got = f"{noise.dtype} {list(noise.shape)}" if isinstance(noise, torch.Tensor) else type(noise).__name__
            raise ValueError(f"{name}: expected a float tensor {shape}, got {got}")
        return noise.float()

    def _stack_noise_latents(self, noise: Mapping[str, torch.Tensor], shape: list[int]) -> torch.Tensor:
        if not isinstance(noise, Mapping) or set(noise) != set(self.cameras):
            got = sorted(noise) if isinstance(noise, Mapping) else type(noise).__name__
            raise ValueError(f"noise_latents: expected a mapping camera -> tensor for cameras "
                             f"{list(self.cameras)}, got {got}")
        per_cam = shape[:2] + shape[3:]  # [B, T, K, d_v]
        return torch.stack([self._check_noise(noise[c], f"noise_latents[{c!r}]", per_cam) for c in self.cameras], 2)

"""Joint flow sampling of PACT-WAM (paper Eq. flow_sampling, joint_decoding): fixed-schedule Euler.

From fresh noise ``X^0 = ε`` the state follows ``dX/ds = v_θ(X^s, s; h_t, M)`` up to ``s = 1``
(``s = 0`` noise, ``s = 1`` data) on a fixed uniform grid of ``steps`` Euler steps:

    s_n = n / steps,   X_{n+1} = X_n + (1 / steps) · v_θ(X_n, s_n),   n = 0 .. steps-1.

The terminal state is in normalized space; inverse normalization (``N_a^{-1}``, ``N_v^{-1}``)
restores physical action units and the codec's latent scale. Decoding the latents into previews is
the codec's job: compose a ``CodecDecoder`` after this module (reading ``("forecast", "latents",
cam)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pact_rl.data.normalizers import Normalizer

from .flow_loss import check_cameras, get_entry, join_key
from .flow_model import FlowTransformer, check_context

__all__ = ["euler_integrate", "JointFlowSampler"]


def _check_steps(steps) -> int:
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps: expected a positive int, got {steps!r}")
    return steps


def euler_integrate(velocity: Callable[[tuple[torch.Tensor, ...], float], Sequence[torch.Tensor]],
                    state: Sequence[torch.Tensor], steps: int = 10) -> tuple[torch.Tensor, ...]:
    """Integrate ``dx/ds = velocity(x, s)`` from ``s = 0`` to ``s = 1`` with ``steps`` Euler steps.

    Args:
        velocity: ``(state, s) -> velocities``, one tensor per state tensor with its shape; ``s``
            is the grid time ``n / steps`` as a Python float.
        state: the initial state ``x(0)``, a sequence of tensors (e.g. actions and latents).
        steps: number of uniform steps (``Δs = 1 / steps``).

    Returns:
        ``x(1)`` as a tuple of tensors, in each initial tensor's dtype (the velocities are cast to
        it, so a float32 state stays float32 when the network runs in bf16).
    """
    steps = _check_steps(steps)
    x = tuple(state)
    ds = 1.0 / steps
    for n in range(steps):
        v = tuple(velocity(x, n / steps))
        if len(v) != len(x) or any(vi.shape != xi.shape for vi, xi in zip(v, x)):
            raise ValueError(f"velocity: expected {len(x)} tensor(s) of shapes {[list(t.shape) for t in x]}, "
                             f"got shapes {[list(t.shape) for t in v]}")
        x = tuple(xi + ds * vi.to(xi.dtype) for xi, vi in zip(x, v))
    return x


def _check_normalizer(normalizer, dim: int, name: str) -> Normalizer | None:
    if normalizer is None:
        return None
    if not isinstance(normalizer, Normalizer):
        raise TypeError(f"{name}: expected a pact_rl.data.normalizers.Normalizer or None, "
                        f"got {type(normalizer).__name__}")
    if normalizer.dim is None:
        raise ValueError(f"{name}: the Normalizer is not fitted (call fit or load first)")
    if normalizer.dim != dim:
        raise ValueError(f"{name}: expected a Normalizer over {dim} channels, got one over {normalizer.dim}")
    return normalizer


def check_temperature(value, field: str = "temperature") -> float:
    """τ as a float: a positive finite number (the starting noise's std), else ``ValueError``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{field}: expected a positive finite number (the noise std τ), got {value!r}")
    return float(value)


class JointFlowSampler(TensorDictModuleBase):
    """Samples an action chunk (and, for ``joint``, per-camera latent forecasts) given a context.

    Key contract (``B`` proposals, one per context):
        reads  ``("context", "hidden")``          float ``[B, L_c, D_c]``
               ``("context", "mask")``            bool ``[B, L_c]``, True on real context tokens
        writes ``("vla_action", "chunk")``        float32 ``[B, T, d_a]``, physical action units
               ``("forecast", "latents", cam)``   float32 ``[B, T, K, d_v]`` codec latents (un-normalized),
                                                  one per camera, ``joint`` only

    Every call draws fresh Gaussian noise, so calling again on the same context is a joint
    resample. A caller that needs the exact starting noise ``X^0`` (a regression test replaying
    recorded inputs, best-of-N with shared draws) passes it instead:

        optional ``("flow", "noise", "action")``   float ``[B, T, d_a]`` normalized action noise
        optional ``("flow", "noise", "latents")``  float ``[B, T, V, K, d_v]``, ``joint`` only

    (both or neither for ``joint``); :meth:`draw_noise` draws them as a call would. ``visual_auxiliary`` and ``action_only`` integrate the action positions only (their
    mask makes the action velocities independent of the visual positions, so this is the same
    answer at a fraction of the cost). Sampling builds no autograd graph unless asked: wrap calls in
    ``torch.no_grad()`` (TorchRL collectors do) for inference; bf16 works under ``torch.autocast``
    (the Euler state stays float32).

    Args:
        flow (FlowTransformer): the velocity network.

    Keyword Args:
        cameras: camera names in view order (``len == FlowConfig.num_views``); ``None`` for
            ``action_only``. Needed by ``visual_auxiliary`` too (it has views, though it writes no
            forecasts).
        action_normalizer: ``N_a`` fitted over ``d_a`` channels, or ``None`` (identity).
        latent_normalizer: ``N_v`` over ``d_v`` channels shared by all cameras, or a mapping camera ->
            ``Normalizer``, or ``None`` (identity).
        steps: Euler steps (default 10, the paper's).
        reuse_context_kv: compute the context keys/values once per call and reuse them in every
            step (default). ``False`` recomputes them at each step (the same answer, for benchmarks).
        generator: a ``torch.Generator`` on the context's device for reproducible noise, or ``None``.
        temperature: τ, the spread of the starting noise: ``X^0 ~ N(0, τ²)`` (default 1, the
            training distribution; settable later, ``sampler.temperature = 0.5``). Noise passed in
            explicitly is used as given: it is ``X^0`` itself, τ included.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from pact_rl.modules.flow import FlowConfig, FlowTransformer, JointFlowSampler
        >>> flow = FlowTransformer(FlowConfig.tiny(horizon=4, latent_tokens=8, width=64, depth=2, heads=2))
        >>> sampler = JointFlowSampler(flow, cameras=("top",))
        >>> td = TensorDict({"context": {"hidden": torch.randn(2, 10, 128),
        ...                              "mask": torch.ones(2, 10, dtype=torch.bool)}}, batch_size=[2])
        >>> with torch.no_grad():
        ...     td = sampler(td)
        >>> td["vla_action", "chunk"].shape, td["forecast", "latents", "top"].shape
        (torch.Size([2, 4, 14]), torch.Size([2, 4, 8, 16]))
    """

    context_hidden_key = ("context", "hidden")
    noise_action_key = ("flow", "noise", "action")
    noise_latents_key = ("flow", "noise", "latents")
    context_mask_key = ("context", "mask")
    action_chunk_key = ("vla_action", "chunk")
    forecast_latents_key = ("forecast", "latents")

    def __init__(self, flow: FlowTransformer, *, cameras: Sequence[str] | None = None,
                 action_normalizer: Normalizer | None = None,
                 latent_normalizer: Normalizer | Mapping[str, Normalizer] | None = None,
                 steps: int = 10, reuse_context_kv: bool = True, generator: torch.Generator | None = None,
                 temperature: float = 1.0):
        super().__init__()
        if not isinstance(flow, FlowTransformer):
            raise TypeError(f"flow: expected a FlowTransformer, got {type(flow).__name__}")
        self.flow = flow
        cfg = flow.config
        self.cameras = check_cameras(cameras, flow, "JointFlowSampler")
        self.steps = _check_steps(steps)
        if not isinstance(reuse_context_kv, bool):
            raise TypeError(f"reuse_context_kv: expected a bool, got {reuse_context_kv!r}")
        self.reuse_context_kv = reuse_context_kv
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator: expected a torch.Generator or None, got {type(generator).__name__}")
        self.generator = generator
        self.temperature = temperature
        self.action_normalizer = _check_normalizer(action_normalizer, cfg.action_dim, "action_normalizer")
        self.joint = cfg.variant == "joint"
        if isinstance(latent_normalizer, Mapping):
            if set(latent_normalizer) != set(self.cameras):
                raise ValueError(f"latent_normalizer: expected one Normalizer per camera {list(self.cameras)}, "
                                 f"got cameras {sorted(latent_normalizer)}")
            self.latent_normalizers = {c: _check_normalizer(latent_normalizer[c], cfg.latent_dim,
                                                            f"latent_normalizer[{c!r}]") for c in self.cameras}
        else:
            n = _check_normalizer(latent_normalizer, cfg.latent_dim, "latent_normalizer")
            self.latent_normalizers = {c: n for c in self.cameras}
        self.in_keys = [self.context_hidden_key, self.context_mask_key]
        self.out_keys = [self.action_chunk_key] + (
            [join_key(self.forecast_latents_key, c) for c in self.cameras] if self.joint else [])

    @property
    def temperature(self) -> float:
        """τ: the starting noise is ``N(0, τ²)`` (1: the distribution the flow was trained from)."""
        return self._temperature

    @temperature.setter
    def temperature(self, value: float) -> None:
        self._temperature = check_temperature(value)

    def noise_shapes(self, batch: int) -> tuple[tuple[int, ...], ...]:
        """Shapes of the starting noise of ``batch`` proposals: actions, then (``joint``) latents."""
        cfg = self.flow.config
        shapes = ((batch, cfg.horizon, cfg.action_dim),)
        if self.joint:
            shapes += ((batch, cfg.horizon, cfg.num_views, cfg.latent_tokens, cfg.latent_dim),)
        return shapes

    def draw_noise(self, batch: int, generator: torch.Generator | None = None,
                   device=None) -> tuple[torch.Tensor, ...]:
        """The starting noise ``X^0`` a call draws: actions first, then latents (so a seeded
        generator fixes both), from ``generator`` (default the sampler's own)."""
        generator = self.generator if generator is None else generator
        noise = tuple(torch.randn(*s, generator=generator, device=device) for s in self.noise_shapes(batch))
        if self._temperature != 1.0:  # τ = 1 leaves the draws bit for bit as they were
            noise = tuple(n * self._temperature for n in noise)
        return noise

    def _check_noise(self, noise, batch: int) -> tuple[torch.Tensor, ...]:
        want = self.noise_shapes(batch)
        names = (repr(self.noise_action_key), repr(self.noise_latents_key))
        noise = tuple(noise)
        if len(noise) != len(want):
            raise ValueError(f"noise: expected {len(want)} tensor(s) {list(names[:len(want)])} of shapes "
                             f"{[list(s) for s in want]}, got {len(noise)}")
        for name, n, s in zip(names, noise, want):
            if not isinstance(n, torch.Tensor) or tuple(n.shape) != s or not n.is_floating_point():
                got = f"{n.dtype} {list(n.shape)}" if isinstance(n, torch.Tensor) else type(n).__name__
                raise ValueError(f"{name}: expected float noise of shape {list(s)}, got {got}")
        return tuple(n.to(torch.float32) for n in noise)

    def sample(self, hidden: torch.Tensor, mask: torch.Tensor, generator: torch.Generator | None = None,
               noise: Sequence[torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Normalized samples ``(Ā [B, T, d_a], Z̄ [B, T, V, K, d_v] or None)``, float32, from contexts
        ``hidden [B, L_c, D_c]`` / ``mask [B, L_c]``. ``Z̄`` is ``None`` unless the variant is ``joint``.
        ``noise``: the starting state ``X^0`` (:meth:`draw_noise`'s layout); default fresh draws."""
        flow = self.flow
        check_context(hidden, mask, flow.config.context_dim,
                      (repr(self.context_hidden_key), repr(self.context_mask_key)))
        B, device = hidden.shape[0], hidden.device
        if noise is None:
            state = list(self.draw_noise(B, generator, device))
        else:
            state = [n.to(device) for n in self._check_noise(noise, B)]
        context = flow.precompute_context(hidden, mask) if self.reuse_context_kv else None

        def velocity(x: tuple[torch.Tensor, ...], s: float) -> tuple[torch.Tensor, ...]:
            ctx = context if context is not None else flow.precompute_context(hidden, mask)
            v_a, v_v = flow(x[0], x[1] if self.joint else None, torch.full((B,), s, device=device), ctx)
            return (v_a, v_v) if self.joint else (v_a,)

        out = euler_integrate(velocity, state, self.steps)
        return out[0], (out[1] if self.joint else None)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        hidden = get_entry(tensordict, self.context_hidden_key, "the context h_t [B, L_c, D_c]")
        mask = get_entry(tensordict, self.context_mask_key, "the context mask [B, L_c] bool")
        noise = [tensordict.get(k, None) for k in (self.noise_action_key, self.noise_latents_key)]
        if noise[0] is None and noise[1] is None:
            noise = None
        else:
            noise = noise[: 2 if self.joint else 1]
            if any(n is None for n in noise):
                raise KeyError(f"{self.noise_action_key} and {self.noise_latents_key}: pass both for the "
                               f"joint variant, or neither (fresh draws)")
        actions, latents = self.sample(hidden, mask, noise=noise)
        if self.action_normalizer is not None:
            actions = self.action_normalizer.denormalize(actions)
        tensordict.set(self.action_chunk_key, actions)
        if latents is not None:
            for i, cam in enumerate(self.cameras):
                z, norm = latents[:, :, i], self.latent_normalizers[cam]  # [B, T, K, d_v]
                tensordict.set(join_key(self.forecast_latents_key, cam), z if norm is None else norm.denormalize(z))
        return tensordict

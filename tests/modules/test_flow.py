"""Tests of the joint flow transformer, its flow-matching loss and the Euler sampler (paper §III-C)."""

import json
import math

import pytest
import torch
from tensordict import TensorDict

from pact_rl.data.normalizers import Normalizer
from pact_rl.modules.flow import (
    ContextKV,
    FlowConfig,
    FlowMatchingLoss,
    FlowTransformer,
    JointFlowSampler,
    attention_mask,
    euler_integrate,
    flow_fingerprint,
    load_flow,
    position_layout,
    save_flow,
)

# T=3 transitions, 2 views, K=2 latents of 4 channels, 3-D actions: L = 3 * (1 + 2*2) = 15 positions
SMALL = dict(horizon=3, num_views=2, latent_tokens=2, latent_group=1, latent_dim=4, action_dim=3, context_dim=8, width=32,
             depth=2, heads=2, time_dim=16)
CAMS = ("top", "wrist")
LC = 5  # context length


def small_config(**overrides) -> FlowConfig:
    return FlowConfig.tiny(**{**SMALL, **overrides})


def randomize(model: torch.nn.Module, seed: int = 0, scale: float = 0.2) -> torch.nn.Module:
    """Non-zero everything: the zero-init gates and heads would make every mask test pass trivially."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * scale)
    return model


def small_model(seed: int = 0, scale: float = 0.2, **overrides) -> FlowTransformer:
    return randomize(FlowTransformer(small_config(**overrides)), seed, scale)


def context(B: int, cfg: FlowConfig, seed: int = 0, lengths=None) -> tuple[torch.Tensor, torch.Tensor]:
    """hidden [B, LC, D_c] and a key-padding mask with the given number of real tokens per sample."""
    g = torch.Generator().manual_seed(seed)
    hidden = torch.randn(B, LC, cfg.context_dim, generator=g)
    lengths = [LC] * B if lengths is None else lengths
    mask = torch.arange(LC)[None] < torch.tensor(lengths)[:, None]
    return hidden, mask


def state(B: int, cfg: FlowConfig, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, cfg.horizon, cfg.action_dim, generator=g),
            torch.randn(B, cfg.horizon, cfg.num_views, cfg.latent_tokens, cfg.latent_dim, generator=g))


def batch(B: int, cfg: FlowConfig, cams=CAMS, seed: int = 2) -> TensorDict:
    hidden, mask = context(B, cfg, seed, lengths=[LC - (i % 3) for i in range(B)])
    a, z = state(B, cfg, seed + 1)
    target = {"action": a}
    if cams:
        target["latents"] = {c: z[:, :, i] for i, c in enumerate(cams)}
    return TensorDict({"context": {"hidden": hidden, "mask": mask}, "target": target}, batch_size=[B])


# ---------------------------------------------------------------------------------------------- config


def test_presets():
    tiny, paper = FlowConfig.tiny(), FlowConfig.paper()
    assert (tiny.depth, tiny.width, tiny.heads, tiny.horizon, tiny.latent_tokens, tiny.num_views) == \
        (4, 256, 4, 16, 32, 1)
    assert tiny.latent_group == 4 and paper.latent_group == 1
    assert tiny.sequence_length == 16 * (1 + 32 // 4) and paper.sequence_length == 16 * (1 + 3 * 32)
    assert (paper.depth, paper.width, paper.heads, paper.latent_tokens, paper.horizon, paper.latent_dim) == \
        (16, 1024, 16, 32, 16, 16)
    assert paper.sequence_length == 16 * (1 + 3 * 32)
    assert FlowConfig.tiny(variant="action_only").sequence_length == 16
    assert FlowConfig.from_dict(paper.to_dict()) == paper
    with torch.device("meta"):  # the paper-size model builds (on meta: no memory, no init cost)
        big = FlowTransformer(paper)
    assert len(big.blocks) == 16 and big.head_action.in_features == 1024 and big.mask.shape == (1552, 1552)
    assert 400e6 < sum(p.numel() for p in big.parameters()) < 450e6


@pytest.mark.parametrize("field, value, error, match", [
    ("variant", "video", ValueError, r"FlowConfig.variant.*\['joint', 'visual_auxiliary', 'action_only'\].*'video'"),
    ("width", 30, ValueError, r"FlowConfig.width.*multiple of heads=4.*30"),
    ("latent_tokens", 0, ValueError, r"FlowConfig.latent_tokens.*positive.*0"),
    ("horizon", 2.0, TypeError, r"FlowConfig.horizon.*int.*2.0"),
    ("mlp_ratio", 0, ValueError, r"FlowConfig.mlp_ratio.*> 0.*0"),
    ("time_dim", 15, ValueError, r"FlowConfig.time_dim.*even.*15"),
])
def test_config_errors(field, value, error, match):
    with pytest.raises(error, match=match):
        FlowConfig.tiny(**{field: value})
    with pytest.raises(ValueError, match=r"unknown fields \['depht'\]"):
        FlowConfig.from_dict({"depht": 3})


# ---------------------------------------------------------------------------------------------- layout and mask


def test_position_layout_small_case():
    lay = position_layout(2, 2, 2, "joint")  # per transition: action, (view 0: slot 0, 1), (view 1: slot 0, 1)
    assert len(lay) == 2 * (1 + 2 * 2)
    assert lay.transition.tolist() == [0, 0, 0, 0, 0, 1, 1, 1, 1, 1]
    assert lay.modality.tolist() == [0, 1, 1, 1, 1, 0, 1, 1, 1, 1]
    assert lay.view.tolist() == [-1, 0, 0, 1, 1, -1, 0, 0, 1, 1]
    assert lay.slot.tolist() == [-1, 0, 1, 0, 1, -1, 0, 1, 0, 1]
    assert all(t.dtype == torch.long for t in (lay.transition, lay.modality, lay.view, lay.slot))
    aux = position_layout(2, 2, 2, "visual_auxiliary")
    assert all(torch.equal(getattr(aux, f), getattr(lay, f)) for f in ("transition", "modality", "view", "slot"))
    act = position_layout(4, 3, 32, "action_only")
    assert len(act) == 4
    assert act.transition.tolist() == [0, 1, 2, 3] and act.modality.tolist() == [0] * 4
    assert act.view.tolist() == [-1] * 4 and act.slot.tolist() == [-1] * 4


def test_attention_mask_matches_hand_built():
    lay = position_layout(2, 1, 2, "joint")  # positions: a0 z0 z0' | a1 z1 z1'
    joint = torch.tensor([
        [1, 1, 1, 0, 0, 0],
        [1, 1, 1, 0, 0, 0],
        [1, 1, 1, 0, 0, 0],
        [1, 1, 1, 1, 1, 1],
        [1, 1, 1, 1, 1, 1],
        [1, 1, 1, 1, 1, 1]], dtype=torch.bool)
    aux = torch.tensor([  # action rows (0, 3) lose every visual column (1, 2, 4, 5)
        [1, 0, 0, 0, 0, 0],
        [1, 1, 1, 0, 0, 0],
        [1, 1, 1, 0, 0, 0],
        [1, 0, 0, 1, 0, 0],
        [1, 1, 1, 1, 1, 1],
        [1, 1, 1, 1, 1, 1]], dtype=torch.bool)
    m = attention_mask(lay, "joint")
    assert m.dtype == torch.bool and m.shape == (6, 6)
    assert torch.equal(m, joint)
    assert torch.equal(attention_mask(position_layout(2, 1, 2, "visual_auxiliary"), "visual_auxiliary"), aux)
    act = attention_mask(position_layout(3, 1, 2, "action_only"), "action_only")
    assert torch.equal(act, torch.tensor([[1, 0, 0], [1, 1, 0], [1, 1, 1]], dtype=torch.bool))


def test_layout_and_mask_errors():
    with pytest.raises(ValueError, match=r"variant.*\['joint', 'visual_auxiliary', 'action_only'\].*'causal'"):
        position_layout(2, 1, 2, "causal")
    with pytest.raises(ValueError, match=r"K: expected a positive int, got 0"):
        position_layout(2, 1, 0)
    with pytest.raises(TypeError, match=r"T: expected a positive int, got True"):
        position_layout(True, 1, 2)
    with pytest.raises(ValueError, match=r"variant.*'causal'"):
        attention_mask(position_layout(2, 1, 2), "causal")
    with pytest.raises(ValueError, match=r"'action_only' has no visual positions.*has 4"):
        attention_mask(position_layout(2, 1, 2, "joint"), "action_only")
    with pytest.raises(TypeError, match=r"layout: expected a PositionLayout.*Tensor"):
        attention_mask(torch.zeros(3, dtype=torch.long), "joint")


# ---------------------------------------------------------------------------------------------- model


def test_model_buffers_are_the_public_layout():
    model = small_model()
    cfg = model.config
    ref = position_layout(cfg.horizon, cfg.num_views, cfg.latent_tokens, cfg.variant)
    assert torch.equal(model.layout.transition, ref.transition) and torch.equal(model.layout.view, ref.view)
    assert torch.equal(model.mask, attention_mask(ref, cfg.variant))
    assert model.action_mask.shape == (cfg.horizon, cfg.horizon)
    assert not any("layout" in k or "mask" in k for k in model.state_dict())  # derived, not saved


@pytest.mark.parametrize("variant", ["joint", "visual_auxiliary"])
def test_block_causal_mask_through_the_model(variant):
    """Perturbing transition j's action and latents leaves every output of transitions < j unchanged."""
    model = small_model(variant=variant).eval()
    cfg = model.config
    B, T = 2, cfg.horizon
    ctx = model.precompute_context(*context(B, cfg))
    a, z = state(B, cfg)
    s = torch.tensor([0.3, 0.8])
    with torch.no_grad():
        va, vv = model(a, z, s, ctx)
        for j in range(T):
            a2, z2 = a.clone(), z.clone()
            a2[:, j] += 1.0
            z2[:, j] += 1.0
            va2, vv2 = model(a2, z2, s, ctx)
            da = (va2 - va).abs().amax(dim=(0, 2))  # [T]
            dv = (vv2 - vv).abs().amax(dim=(0, 2, 3, 4))  # [T]
            assert (da[:j] <= 1e-6).all() and (dv[:j] <= 1e-6).all(), (j, da, dv)
            assert (da[j:] > 1e-4).all() and (dv[j:] > 1e-4).all(), (j, da, dv)


def test_visual_auxiliary_actions_ignore_visual_inputs():
    model = small_model(variant="visual_auxiliary").eval()
    joint = small_model(variant="joint").eval()  # same seed: the same weights, only the mask differs
    cfg = model.config
    a, z = state(2, cfg)
    s = torch.tensor([0.1, 0.6])
    with torch.no_grad():
        ctx = model.precompute_context(*context(2, cfg))
        va, vv = model(a, z, s, ctx)
        va2, vv2 = model(a, torch.randn_like(z) * 3, s, ctx)
        va_only, none = model(a, None, s, ctx)  # the inference shortcut: action positions alone
        ja, _ = joint(a, z, s, ctx)
        ja2, _ = joint(a, torch.randn_like(z) * 3, s, ctx)
    assert (va2 - va).abs().max() <= 1e-6
    assert (va_only - va).abs().max() <= 1e-6 and none is None
    assert (vv2 - vv).abs().max() > 1e-3  # visual outputs still depend on the visual inputs
    assert (ja2 - ja).abs().max() > 1e-3  # and joint's actions do (the mask is not too strict)


def test_action_only_variant():
    model = small_model(variant="action_only")
    cfg = model.config
    assert len(model.layout) == cfg.horizon == cfg.sequence_length
    assert torch.equal(model.mask, torch.ones(3, 3, dtype=torch.bool).tril())
    assert not hasattr(model, "head_visual") and not hasattr(model, "latent_in")
    a, z = state(2, cfg)
    ctx = model.precompute_context(*context(2, cfg))
    va, vv = model(a, None, torch.rand(2), ctx)
    assert va.shape == a.shape and vv is None
    with pytest.raises(ValueError, match=r"latents: the 'action_only' variant has no visual positions"):
        model(a, z, torch.rand(2), ctx)


def test_context_padding_is_masked():
    """Padded context tokens do not influence the output; real ones do."""
    model = small_model().eval()
    cfg = model.config
    hidden, mask = context(2, cfg, lengths=[3, 5])
    a, z = state(2, cfg)
    s = torch.rand(2)
    with torch.no_grad():
        va, vv = model(a, z, s, model.precompute_context(hidden, mask))
        h2 = hidden.clone()
        h2[0, 3:] = 100 * torch.randn(2, cfg.context_dim)  # padding of sample 0
        va2, vv2 = model(a, z, s, model.precompute_context(h2, mask))
        h2[0, 0] += torch.randn(cfg.context_dim)  # a real token of sample 0 (not a constant: LayerNorm removes it)
        va3, _ = model(a, z, s, model.precompute_context(h2, mask))
    assert (va2 - va).abs().max() <= 1e-6 and (vv2 - vv).abs().max() <= 1e-6
    assert (va3[0] - va[0]).abs().max() > 1e-4 and (va3[1] - va[1]).abs().max() <= 1e-6


def test_model_input_errors():
    model = small_model()
    cfg = model.config
    a, z = state(2, cfg)
    hidden, mask = context(2, cfg)
    ctx = model.precompute_context(hidden, mask)
    s = torch.rand(2)
    with pytest.raises(ValueError, match=r"actions: expected shape \[B, 3, 3\].*got \[2, 4, 3\]"):
        model(torch.zeros(2, 4, 3), z, s, ctx)
    with pytest.raises(ValueError, match=r"latents: expected shape \[2, 3, 2, 2, 4\].*got \[2, 3, 2, 3, 4\]"):
        model(a, torch.zeros(2, 3, 2, 3, 4), s, ctx)
    with pytest.raises(ValueError, match=r"latents: the 'joint' variant needs latents"):
        model(a, None, s, ctx)
    with pytest.raises(ValueError, match=r"s: expected a floating-point flow-time tensor \[2\], got .*\[2, 1\]"):
        model(a, z, s[:, None], ctx)
    with pytest.raises(TypeError, match=r"context: expected a ContextKV"):
        model(a, z, s, hidden)
    with pytest.raises(ValueError, match=r"context: expected keys/values for batch 2.*got batch 1"):
        model(a, z, s, model.precompute_context(hidden[:1], mask[:1]))
    with pytest.raises(ValueError, match=r"hidden: expected shape \[B, L_c, 8\], got \[2, 5, 6\]"):
        model.precompute_context(torch.zeros(2, LC, 6), mask)
    with pytest.raises(ValueError, match=r"mask: expected shape \[2, 5\].*got \[2, 4\]"):
        model.precompute_context(hidden, mask[:, :4])
    with pytest.raises(TypeError, match=r"mask: expected dtype torch.bool.*torch.int64"):
        model.precompute_context(hidden, mask.long())
    with pytest.raises(ValueError, match=r"mask: every sample needs at least one real context token.*\[1\]"):
        model.precompute_context(hidden, torch.tensor([[True] * LC, [False] * LC]))


# ---------------------------------------------------------------------------------------------- Euler


def test_euler_integrate_closed_form():
    """v = (λ x, cos(π s)) on the grid s_n = n/N: x_a(1) = (1 + λ/N)^N x_a(0), x_v(1) = x_v(0) + Σ cos(π n/N)/N."""
    lam = -1.5
    x0 = (torch.randn(2, 3, dtype=torch.float64), torch.randn(4, dtype=torch.float64))
    seen = []

    def velocity(x, s):
        seen.append(s)
        return lam * x[0], torch.full_like(x[1], math.cos(math.pi * s))

    for N in (1, 3, 10):
        seen.clear()
        xa, xv = euler_integrate(velocity, x0, N)
        assert seen == [n / N for n in range(N)]
        torch.testing.assert_close(xa, (1 + lam / N) ** N * x0[0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(xv, x0[1] + sum(math.cos(math.pi * n / N) for n in range(N)) / N,
                                   rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match=r"steps: expected a positive int, got 0"):
        euler_integrate(velocity, x0, 0)
    with pytest.raises(ValueError, match=r"velocity: expected 2 tensor\(s\) of shapes \[\[2, 3\], \[4\]\]"):
        euler_integrate(lambda x, s: (x[0],), x0, 2)


class AnalyticFlow(FlowTransformer):
    """A stub velocity network: v_a = λ x_a + s, v_v = μ x_v (analytic in x and s); counts context builds."""

    lam, mu = -0.7, 0.4

    def __init__(self, config):
        super().__init__(config)
        self.contexts, self.times = 0, []

    def precompute_context(self, hidden, mask):
        self.contexts += 1
        return super().precompute_context(hidden, mask)

    def forward(self, actions, latents, s, context):
        self._check_inputs(actions, latents, s, context)
        self.times.append(s.clone())
        return self.lam * actions + s[:, None, None], (None if latents is None else self.mu * latents)


@pytest.mark.parametrize("reuse", [True, False])
def test_sampler_integrates_known_field_exactly(reuse):
    """The sampler's answer = the closed-form Euler solution from the same noise, then N^-1."""
    cfg = small_config()
    flow = AnalyticFlow(cfg)
    N, B = 10, 2
    g = torch.Generator().manual_seed(0)
    data_a = torch.randn(500, cfg.action_dim, generator=g) * 2 + 1
    data_z = torch.randn(500, cfg.latent_dim, generator=g)
    na, nv = Normalizer().fit(data_a), Normalizer("quantile").fit(data_z)
    sampler = JointFlowSampler(flow, cameras=CAMS, action_normalizer=na, latent_normalizer=nv, steps=N,
                               reuse_context_kv=reuse, generator=torch.Generator().manual_seed(7))
    hidden, mask = context(B, cfg)
    out = sampler(TensorDict({"context": {"hidden": hidden, "mask": mask}}, [B]))

    noise = torch.Generator().manual_seed(7)
    ea = torch.randn(B, cfg.horizon, cfg.action_dim, generator=noise)
    ez = torch.randn(B, cfg.horizon, cfg.num_views, cfg.latent_tokens, cfg.latent_dim, generator=noise)
    h, lam, mu = 1.0 / N, flow.lam, flow.mu
    # x_{n+1} = (1 + hλ) x_n + h s_n  =>  x_N = (1 + hλ)^N x_0 + h Σ_n s_n (1 + hλ)^(N-1-n), s_n = n/N
    xa = (1 + h * lam) ** N * ea + h * sum((n / N) * (1 + h * lam) ** (N - 1 - n) for n in range(N))
    xz = (1 + h * mu) ** N * ez
    torch.testing.assert_close(out["vla_action", "chunk"], na.denormalize(xa), rtol=1e-5, atol=1e-5)
    for i, cam in enumerate(CAMS):
        torch.testing.assert_close(out["forecast", "latents", cam], nv.denormalize(xz[:, :, i]), rtol=1e-5, atol=1e-5)
    assert torch.equal(torch.stack(flow.times), torch.tensor([[n / N] * B for n in range(N)]))  # s_n = n / N
    assert flow.contexts == (1 if reuse else N)


def test_kv_reuse_gives_the_same_samples():
    flow = small_model().eval()
    hidden, mask = context(3, flow.config, lengths=[5, 2, 4])
    outs = []
    for reuse in (True, False):
        sampler = JointFlowSampler(flow, cameras=CAMS, reuse_context_kv=reuse,
                                   generator=torch.Generator().manual_seed(3))
        with torch.no_grad():
            outs.append(sampler(TensorDict({"context": {"hidden": hidden, "mask": mask}}, [3])))
    for key in [("vla_action", "chunk")] + [("forecast", "latents", c) for c in CAMS]:
        torch.testing.assert_close(outs[0][key], outs[1][key], rtol=0, atol=1e-6)
    with torch.no_grad():  # and a second call draws fresh noise
        again = JointFlowSampler(flow, cameras=CAMS)(TensorDict({"context": {"hidden": hidden, "mask": mask}}, [3]))
    assert (again["vla_action", "chunk"] - outs[0]["vla_action", "chunk"]).abs().max() > 1e-3


def test_sampler_takes_recorded_noise():
    """("flow", "noise", ...) given in the input replaces the draw: the generator's own draw passed
    explicitly reproduces a seeded call bit for bit, other noise changes the sample; bad noise is
    refused naming its key."""
    flow = small_model().eval()
    hidden, mask = context(2, flow.config)
    sampler = JointFlowSampler(flow, cameras=CAMS, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        seeded = sampler(TensorDict({"context": {"hidden": hidden, "mask": mask}}, [2]))
        noise = sampler.draw_noise(2, torch.Generator().manual_seed(7))
        assert [tuple(n.shape) for n in noise] == list(sampler.noise_shapes(2))
        given = sampler(TensorDict({"context": {"hidden": hidden, "mask": mask},
                                    "flow": {"noise": {"action": noise[0], "latents": noise[1]}}}, [2]))
        other = sampler(TensorDict({"context": {"hidden": hidden, "mask": mask},
                                    "flow": {"noise": {"action": -noise[0], "latents": noise[1]}}}, [2]))
    for key in [("vla_action", "chunk")] + [("forecast", "latents", c) for c in CAMS]:
        assert torch.equal(seeded[key], given[key]), key
    assert (other["vla_action", "chunk"] - seeded["vla_action", "chunk"]).abs().max() > 1e-3
    with pytest.raises(KeyError, match=r"pass both for the joint variant, or neither"):
        sampler(TensorDict({"context": {"hidden": hidden, "mask": mask}, "flow": {"noise": {"action": noise[0]}}}, [2]))
    with pytest.raises(ValueError, match=r"\('flow', 'noise', 'latents'\): expected float noise of shape"):
        sampler.sample(hidden, mask, noise=(noise[0], noise[1][:, :2]))


def test_sampler_temperature_scales_the_starting_noise():
    """τ: X^0 ~ N(0, τ²) — the draw at τ is exactly τ times the τ = 1 draw of the same generator state (so
    τ = 1 leaves every draw as it was), the sample is the one integrated from that noise, and a
    non-positive or non-finite τ is refused naming the field."""
    flow = small_model().eval()
    hidden, mask = context(2, flow.config)
    sampler = JointFlowSampler(flow, cameras=CAMS)
    base = sampler.draw_noise(2, torch.Generator().manual_seed(3))
    assert sampler.temperature == 1.0
    sampler.temperature = 0.5
    half = sampler.draw_noise(2, torch.Generator().manual_seed(3))
    for a, b in zip(base, half):
        assert torch.equal(b, a * 0.5)
    with torch.no_grad():
        drawn = sampler.sample(hidden, mask, generator=torch.Generator().manual_seed(3))
        given = sampler.sample(hidden, mask, noise=half)  # explicit noise is X^0 as given: τ is not applied again
    assert torch.equal(drawn[0], given[0]) and torch.equal(drawn[1], given[1])
    for bad in (0, -1.0, float("nan"), float("inf"), True, "0.5"):
        with pytest.raises(ValueError, match=r"temperature: expected a positive finite number"):
            sampler.temperature = bad
    with pytest.raises(ValueError, match=r"temperature: expected a positive finite number"):
        JointFlowSampler(flow, cameras=CAMS, temperature=0)


@pytest.mark.parametrize("variant", ["visual_auxiliary", "action_only"])
def test_sampler_skips_visual_positions(variant):
    """visual_auxiliary / action_only integrate actions only; for visual_auxiliary that equals integrating the
    full sequence (the mask hides the visual keys from action queries)."""
    flow = small_model(variant=variant).eval()
    cfg = flow.config
    cams = CAMS if variant == "visual_auxiliary" else None
    sampler = JointFlowSampler(flow, cameras=cams, generator=torch.Generator().manual_seed(5))
    hidden, mask = context(2, cfg)
    with torch.no_grad():
        out = sampler(TensorDict({"context": {"hidden": hidden, "mask": mask}}, [2]))
    assert set(out.keys(True, True)) == {("context", "hidden"), ("context", "mask"), ("vla_action", "chunk")}
    assert sampler.out_keys == [("vla_action", "chunk")]
    if variant == "visual_auxiliary":
        ea = torch.randn(2, cfg.horizon, cfg.action_dim, generator=torch.Generator().manual_seed(5))
        ez = torch.randn(2, cfg.horizon, cfg.num_views, cfg.latent_tokens, cfg.latent_dim)
        with torch.no_grad():
            ctx = flow.precompute_context(hidden, mask)
            full = euler_integrate(lambda x, s: flow(x[0], x[1], torch.full((2,), s), ctx), (ea, ez), 10)
        torch.testing.assert_close(out["vla_action", "chunk"], full[0], rtol=0, atol=1e-5)


def test_sampler_errors():
    flow = small_model()
    with pytest.raises(ValueError, match=r"cameras: expected 2 name\(s\).*got 1"):
        JointFlowSampler(flow, cameras=("top",))
    with pytest.raises(ValueError, match=r"cameras: the 'joint' variant needs 2 camera name\(s\).*got None"):
        JointFlowSampler(flow)
    with pytest.raises(ValueError, match=r"action_normalizer: expected a Normalizer over 3 channels, got one over 4"):
        JointFlowSampler(flow, cameras=CAMS, action_normalizer=Normalizer().fit(torch.randn(10, 4)))
    with pytest.raises(ValueError, match=r"latent_normalizer: the Normalizer is not fitted"):
        JointFlowSampler(flow, cameras=CAMS, latent_normalizer=Normalizer())
    with pytest.raises(ValueError, match=r"latent_normalizer: expected one Normalizer per camera \['top', 'wrist'\]"):
        JointFlowSampler(flow, cameras=CAMS, latent_normalizer={"top": Normalizer().fit(torch.randn(10, 4))})
    with pytest.raises(ValueError, match=r"steps: expected a positive int, got 0"):
        JointFlowSampler(flow, cameras=CAMS, steps=0)
    sampler = JointFlowSampler(flow, cameras=CAMS)
    hidden, mask = context(2, flow.config)
    with pytest.raises(KeyError, match=r"\('context', 'mask'\): expected the context mask"):
        sampler(TensorDict({"context": {"hidden": hidden}}, [2]))
    with pytest.raises(ValueError, match=r"\('context', 'mask'\): expected shape \[2, 5\]"):
        sampler(TensorDict({"context": {"hidden": hidden, "mask": mask[:, :3]}}, [2]))


# ---------------------------------------------------------------------------------------------- loss


class IdentityFlow(FlowTransformer):
    """A stub velocity network v = (2 x_a, -x_v); records what it was given."""

    def forward(self, actions, latents, s, context):
        self._check_inputs(actions, latents, s, context)
        self.seen = (actions.clone(), latents.clone(), s.clone())
        return 2 * actions, -latents


def test_loss_matches_hand_computation():
    cfg = small_config()
    flow = IdentityFlow(cfg)
    loss = FlowMatchingLoss(flow, cameras=CAMS, lambda_action=0.5, lambda_visual=2.0)
    B = 4
    td = batch(B, cfg)
    g = torch.Generator().manual_seed(11)
    s = torch.rand(B, generator=g)
    ea = torch.randn(B, cfg.horizon, cfg.action_dim, generator=g)
    ev = {c: torch.randn(B, cfg.horizon, cfg.latent_tokens, cfg.latent_dim, generator=g) for c in CAMS}
    out = loss(td, s=s, noise_action=ea, noise_latents=ev)

    n_a, n_v = cfg.horizon * cfg.action_dim, cfg.horizon * cfg.num_views * cfg.latent_tokens * cfg.latent_dim
    want_a = want_v = 0.0
    for b in range(B):  # per sample: (λ_m / n_m) ||v_m - u_m||², then the batch mean
        sb = s[b].item()
        xa = (1 - sb) * ea[b] + sb * td["target", "action"][b]
        ua = td["target", "action"][b] - ea[b]
        want_a += 0.5 / n_a * ((2 * xa - ua) ** 2).sum().item() / B
        for c in CAMS:
            xz = (1 - sb) * ev[c][b] + sb * td["target", "latents", c][b]
            uz = td["target", "latents", c][b] - ev[c][b]
            want_v += 2.0 / n_v * ((-xz - uz) ** 2).sum().item() / B
    assert out["loss_action"].item() == pytest.approx(want_a, rel=1e-5)
    assert out["loss_visual"].item() == pytest.approx(want_v, rel=1e-5)
    assert out["mse_action"].item() == pytest.approx(want_a / 0.5, rel=1e-5)
    assert out["mse_visual"].item() == pytest.approx(want_v / 2.0, rel=1e-5)
    assert not out["mse_action"].requires_grad and out["loss_action"].dtype == torch.float32
    # the network saw X^s = (1 - s) ε + s X (views in camera order) and s
    seen_a, seen_z, seen_s = flow.seen
    torch.testing.assert_close(seen_s, s)
    torch.testing.assert_close(seen_z[:, :, 1], (1 - s)[:, None, None, None] * ev["wrist"]
                               + s[:, None, None, None] * td["target", "latents", "wrist"])


def test_loss_draws_and_gradients():
    flow = small_model()
    cfg = flow.config
    loss = FlowMatchingLoss(flow, cameras=CAMS)
    td = batch(4, cfg)
    td["context", "hidden"].requires_grad_(True)
    o1 = loss(td, generator=torch.Generator().manual_seed(0))
    o2 = loss(td, generator=torch.Generator().manual_seed(0))
    o3 = loss(td, generator=torch.Generator().manual_seed(1))
    assert o1["loss_action"].item() == o2["loss_action"].item() != o3["loss_action"].item()
    assert sorted(o1.keys()) == ["loss_action", "loss_visual", "mse_action", "mse_visual"] == sorted(loss.out_keys)
    (o1["loss_action"] + o1["loss_visual"]).backward()
    assert td["context", "hidden"].grad.abs().sum() > 0  # gradient reaches a trainable encoder
    assert all(p.grad is not None for p in flow.parameters())
    assert set(loss.in_keys) == {("context", "hidden"), ("context", "mask"), ("target", "action"),
                                 ("target", "latents", "top"), ("target", "latents", "wrist")}
    loss.set_keys(action=("batch", "action"))
    assert ("batch", "action") in loss.in_keys


def test_loss_action_only():
    flow = small_model(variant="action_only")
    loss = FlowMatchingLoss(flow)
    out = loss(batch(2, flow.config, cams=()))
    assert sorted(out.keys()) == ["loss_action", "mse_action"]
    with pytest.raises(ValueError, match=r"cameras: the 'action_only' variant has no visual positions"):
        FlowMatchingLoss(flow, cameras=("top",))


def test_loss_errors():
    flow = small_model()
    cfg = flow.config
    loss = FlowMatchingLoss(flow, cameras=CAMS)
    td = batch(2, cfg)
    bad = td.clone()
    bad["target", "action"] = torch.zeros(2, 4, 3)  # wrong T
    with pytest.raises(ValueError, match=r"\('target', 'action'\): expected shape \[2, 3, 3\], got \[2, 4, 3\]"):
        loss(bad)
    bad = td.clone()
    bad["target", "latents", "wrist"] = torch.zeros(2, 3, 5, 4)  # wrong K
    with pytest.raises(ValueError, match=r"\('target', 'latents', 'wrist'\): expected shape \[2, 3, 2, 4\], "
                                         r"got \[2, 3, 5, 4\]"):
        loss(bad)
    bad["target", "latents", "wrist"] = torch.zeros(2, 3, 2, 6)  # wrong d_v
    with pytest.raises(ValueError, match=r"expected shape \[2, 3, 2, 4\], got \[2, 3, 2, 6\]"):
        loss(bad)
    other = FlowMatchingLoss(flow, cameras=("top", "left"))  # a camera the batch does not have
    with pytest.raises(KeyError, match=r"\('target', 'latents', 'left'\).*camera 'left'.*"
                                       r"entries under \('target', 'latents'\): \['top', 'wrist'\]"):
        other(td)
    bad = td.clone()
    bad["context", "mask"] = torch.ones(2, LC + 1, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"mask: expected shape \[2, 5\].*got \[2, 6\]"):
        loss(bad)
    with pytest.raises(ValueError, match=r"s: expected float flow times \[2\] in \[0, 1\]"):
        loss(td, s=torch.tensor([0.5, 1.5]))
    with pytest.raises(ValueError, match=r"noise_latents: expected a mapping camera -> tensor for cameras "
                                         r"\['top', 'wrist'\], got \['top'\]"):
        loss(td, noise_latents={"top": torch.zeros(2, 3, 2, 4)})
    with pytest.raises(ValueError, match=r"lambda_visual: expected a finite number >= 0, got -1"):
        FlowMatchingLoss(flow, cameras=CAMS, lambda_visual=-1)
    with pytest.raises(TypeError, match=r"flow: expected a FlowTransformer, got Linear"):
        FlowMatchingLoss(torch.nn.Linear(2, 2), cameras=CAMS)


def test_tiny_model_overfits_a_fixed_batch():
    """With s and ε fixed the regression target is fixed: 150 Adam steps drive both errors below 1e-2."""
    torch.manual_seed(0)
    flow = FlowTransformer(small_config(num_views=1, width=64))  # default init (adaLN-Zero)
    loss = FlowMatchingLoss(flow, cameras=("top",))
    cfg, B = flow.config, 8
    td = batch(B, cfg, cams=("top",))
    g = torch.Generator().manual_seed(1)
    s = torch.rand(B, generator=g)
    ea = torch.randn(B, cfg.horizon, cfg.action_dim, generator=g)
    ev = {"top": torch.randn(B, cfg.horizon, cfg.latent_tokens, cfg.latent_dim, generator=g)}
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        out = loss(td, s=s, noise_action=ea, noise_latents=ev)
        first = first or (out["mse_action"].item(), out["mse_visual"].item())
        opt.zero_grad()
        (out["loss_action"] + out["loss_visual"]).backward()
        opt.step()
    out = loss(td, s=s, noise_action=ea, noise_latents=ev)
    assert min(first) > 1.0  # E||X - ε||² / n ≈ 2 at the zero-initialised start
    assert out["mse_action"].item() < 1e-2 and out["mse_visual"].item() < 1e-2, out


def test_loss_trains_the_sampler_flow_in_place():
    flow = small_model()
    loss = FlowMatchingLoss(flow, cameras=CAMS)
    before = [p.detach().clone() for p in flow.parameters()]
    opt = torch.optim.SGD(loss.parameters(), lr=0.1)
    out = loss(batch(2, flow.config))
    (out["loss_action"] + out["loss_visual"]).backward()
    opt.step()
    assert sum(1 for p, q in zip(flow.parameters(), before) if not torch.equal(p, q)) == len(before)


# ---------------------------------------------------------------------------------------------- bf16, checkpoints


def test_bf16_autocast():
    flow = small_model(scale=0.05)
    cfg = flow.config
    loss = FlowMatchingLoss(flow, cameras=CAMS)
    td = batch(2, cfg)
    ref = loss(td, generator=torch.Generator().manual_seed(0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = loss(td, generator=torch.Generator().manual_seed(0))
        (out["loss_action"] + out["loss_visual"]).backward()
        sampler = JointFlowSampler(flow, cameras=CAMS, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            sample = sampler(td.select("context").clone())
    assert out["loss_action"].dtype == torch.float32 and sample["vla_action", "chunk"].dtype == torch.float32
    assert out["loss_action"].item() == pytest.approx(ref["loss_action"].item(), rel=0.05)
    assert torch.isfinite(sample["forecast", "latents", "top"]).all()


def test_save_load_round_trip(tmp_path):
    flow = small_model(variant="visual_auxiliary")
    weights, meta = save_flow(tmp_path / "ckpt" / "flow", flow)
    assert weights.name == "flow.safetensors" and meta.name == "flow.json"
    assert not list(weights.parent.glob(".*tmp*"))
    loaded = load_flow(tmp_path / "ckpt" / "flow.safetensors")
    assert loaded.config == flow.config
    sd, sd2 = flow.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)
    assert flow_fingerprint(loaded) == flow_fingerprint(flow)
    cfg = flow.config
    a, z = state(2, cfg)
    hidden, mask = context(2, cfg)
    s = torch.rand(2)
    with torch.no_grad():
        out = flow(a, z, s, flow.precompute_context(hidden, mask))
        out2 = loaded(a, z, s, loaded.precompute_context(hidden, mask))
    assert torch.equal(out[0], out2[0]) and torch.equal(out[1], out2[1])
    info = json.loads(meta.read_text())
    info["fingerprint"] = "0" * 16
    meta.write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"fingerprint mismatch"):
        load_flow(tmp_path / "ckpt" / "flow")
    with pytest.raises(FileNotFoundError, match=r"expected .*missing.safetensors"):
        load_flow(tmp_path / "missing")
    assert isinstance(flow.precompute_context(hidden, mask), ContextKV)


# ------------------------------------------------------------------------------------ latent groups


def test_latent_group_shortens_the_sequence_and_keeps_the_interface():
    cfg = small_config(latent_tokens=4, latent_group=2)
    assert cfg.visual_slots == 2 and cfg.sequence_length == cfg.horizon * (1 + cfg.num_views * 2)
    model = randomize(FlowTransformer(cfg)).eval()
    assert len(model.layout) == cfg.sequence_length and int(model.layout.slot.max()) == 1
    B = 2
    ctx = model.precompute_context(*context(B, cfg))
    a, z = state(B, cfg)
    va, vv = model(a, z, torch.rand(B), ctx)
    assert va.shape == a.shape and vv.shape == z.shape  # all K latents in and out


def test_latent_group_joins_consecutive_latents():
    """Latents 2i and 2i+1 share a position: perturbing latent 0 moves the velocities of latents 0 and
    1 through the same position's head, and swapping latents within a group changes the output."""
    cfg = small_config(latent_tokens=4, latent_group=2, depth=1)
    model = randomize(FlowTransformer(cfg)).eval()
    B = 1
    ctx = model.precompute_context(*context(B, cfg))
    a, z = state(B, cfg)
    s = torch.tensor([0.5])
    with torch.no_grad():
        _, vv = model(a, z, s, ctx)
        z2 = z.clone()
        z2[..., [0, 1], :] = z[..., [1, 0], :]
        _, vv2 = model(a, z2, s, ctx)
    assert (vv2 - vv).abs().max() > 1e-4


def test_latent_group_block_causal_mask_through_the_model():
    cfg = small_config(latent_tokens=4, latent_group=4)
    model = randomize(FlowTransformer(cfg)).eval()
    B, T = 2, cfg.horizon
    ctx = model.precompute_context(*context(B, cfg))
    a, z = state(B, cfg)
    s = torch.tensor([0.3, 0.8])
    with torch.no_grad():
        va, vv = model(a, z, s, ctx)
        z2 = z.clone()
        z2[:, 1] += 1.0
        va2, vv2 = model(a, z2, s, ctx)
    assert torch.equal(va2[:, 0], va[:, 0]) and torch.equal(vv2[:, 0], vv[:, 0])
    assert (vv2[:, 1:] - vv[:, 1:]).abs().max() > 1e-4


def test_latent_group_must_divide_latent_tokens():
    with pytest.raises(ValueError, match="latent_group: expected a divisor of latent_tokens=4"):
        small_config(latent_tokens=4, latent_group=3)
    with pytest.raises(ValueError, match="latent_group"):
        small_config(latent_group=0)


def test_flow_time_sampling_distributions():
    """uniform, logit-normal (mean 1/2, mass in the middle) and π0's Beta (mass at the noisy end,
    s < 0.999), each reproducible from a seeded generator; an unknown kind is refused."""
    from pact_rl.modules.flow import TIME_SAMPLING, FlowConfig, FlowMatchingLoss, FlowTransformer, sample_flow_time

    n = 200_000
    draws = {k: sample_flow_time(n, k, generator=torch.Generator().manual_seed(0)) for k in TIME_SAMPLING}
    for k, s in draws.items():
        assert s.shape == (n,) and float(s.min()) >= 0.0 and float(s.max()) <= 1.0, k
        assert torch.equal(s, sample_flow_time(n, k, generator=torch.Generator().manual_seed(0))), k
    assert abs(float(draws["uniform"].mean()) - 0.5) < 0.01
    ln = draws["logit_normal"]
    assert abs(float(ln.mean()) - 0.5) < 0.01
    assert float(((ln > 0.25) & (ln < 0.75)).float().mean()) > 0.6  # uniform would give 0.5
    beta = draws["beta"]
    # s = 0.999 (1 - τ), τ ~ Beta(1.5, 1): E[τ] = 0.6, so E[s] = 0.3996; P(s < 0.5) = 1 - 0.5^1.5 ≈ 0.646
    assert abs(float(beta.mean()) - 0.999 * 0.4) < 0.01
    assert abs(float((beta < 0.4995).float().mean()) - (1 - 0.5 ** 1.5)) < 0.01
    assert float(beta.max()) <= 0.999
    with pytest.raises(ValueError, match="time_sampling"):
        sample_flow_time(4, "cosine")
    flow = FlowTransformer(FlowConfig.tiny(horizon=4, latent_tokens=8, width=32, depth=1, heads=2))
    with pytest.raises(ValueError, match="time_sampling"):
        FlowMatchingLoss(flow, cameras=("top",), time_sampling="cosine")
    assert FlowMatchingLoss(flow, cameras=("top",), time_sampling="beta").time_sampling == "beta"

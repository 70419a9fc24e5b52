"""Benchmark one full training step of the PACT-WAM world–action model (``recipes/train_wam.py``).

One step = the recipe's own code path: ``model_batch`` (history features, normalized targets,
state) -> bf16/fp32 autocast -> ``HistoryEncoder`` + ``FlowMatchingLoss`` forward -> backward ->
gradient clipping -> AdamW + schedule step. Printed, in one run:

* windows/s of that step for the ``joint``, ``visual_auxiliary`` and ``action_only`` variants of the
  tiny preset at ``--batch`` (default 32), in bf16 and fp32;
* the same for the **baseline**: the recipe before its speed work (``latent_group=1``, HF's
  per-image vision attention, bf16 CNN branches, 128 instruction tokens, no state token), and the
  ratio of each configuration against it;
* the flow transformer's achieved TFLOP/s in its training step (forward + backward FLOPs counted
  by ``torch.utils.flop_counter``, divided by the time of that part alone) against a bf16
  ``2048 x 2048`` matmul measured in the same run;
* with ``--profile``: the per-op table (``torch.profiler``) of one tiny joint bf16 step.

Inputs: with ``--root DATASET --codec CODEC`` the batches come from the recipe's feature caches
(built on first use) exactly as training reads them; without, random tensors of the caches' shapes
and dtypes (the caches are memory-mapped and measured at ~46x the speed of video decoding,
``recipes/benchmark_data.py``, so the step is compute-bound either way).

    python recipes/benchmark_train.py [--batch 32] [--steps 3] [--variants joint ...]
        [--precisions bf16 fp32] [--no-baseline] [--profile] [--json out.json]

Run it with nothing else on the machine: a second process on a 2-core CPU halves every figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from pact_rl.precision import cpu_summary

HERE = Path(__file__).resolve().parent
VARIANTS = ("joint", "visual_auxiliary", "action_only")
INSTRUCTION = "pick up the red cube with the right arm and hand it over to the left arm"


def _train_wam():
    from pact_rl.cli import load_recipe  # the one recipe loader (pact-rl train-*, the tests)

    return load_recipe("train_wam")


# The recipe before its speed work: every field that changed, set back.
BASELINE_OVERRIDES = {
    "history_overrides": {"vision_attention": "per_image", "max_instruction_tokens": 128},
    "flow_overrides": {"latent_group": 1},
    "use_state": False,
}


def build(tw, variant: str, *, baseline: bool, codec=None, config=None):
    """(cfg, encoder, flow, loss module, params, optimizer, scheduler) as ``train_wam.main`` builds them."""
    from pact_rl.modules.codec import CodecConfig, TiTokVAE
    from pact_rl.modules.flow import FlowMatchingLoss

    cfg = config or tw.config_from_dict(json.loads((HERE / "train_wam.json").read_text()))
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, variant=variant))
    if baseline:
        m = cfg.model
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(
            m, use_state=False, history_overrides={**m.history_overrides, **BASELINE_OVERRIDES["history_overrides"]},
            flow_overrides={**m.flow_overrides, **BASELINE_OVERRIDES["flow_overrides"]}))
    torch.manual_seed(0)
    if codec is None:
        codec = TiTokVAE(CodecConfig.tiny()).requires_grad_(False).eval()
    encoder, flow = tw.make_models(cfg, codec, "cpu")
    if baseline:
        _bf16_branches(encoder)
    cams = tuple(cfg.data.cameras)
    loss = FlowMatchingLoss(flow, cameras=cams if flow.config.has_visual else None)
    wam = tw.WAM(encoder, loss)
    params = tw.trainable_parameters(wam)
    opt, sched = tw.make_optimizer(params, cfg.optim, dataclasses.replace(cfg.train, max_steps=10_000, time_limit_min=None))
    return cfg, codec, encoder, flow, wam, params, opt, sched


def _bf16_branches(encoder) -> None:
    """The baseline's CNN branches: under autocast (bf16 convolutions), as before the speed work."""
    branches = encoder.branches

    def forward(x, r, _b=branches):
        return _b.branches[f"q{r}"](x)

    branches.forward = forward


def synthetic_batch(encoder, flow, batch: int, cams, action_norm=None):
    """A model batch of the caches' shapes (history features bf16 -> float, targets normalized)."""
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(0)
    C, gh, gw = encoder.features.feature_shape
    N, T, K, d = encoder.config.num_frames, flow.config.horizon, flow.config.latent_tokens, flow.config.latent_dim
    td = TensorDict({}, batch_size=[batch])
    for c in cams:
        td.set(("history", "features", c), torch.randn(batch, N, C, gh, gw, generator=g).bfloat16().float())
        td.set(("target", "latents", c), torch.randn(batch, T, K, d, generator=g))
    td.set(("target", "action"), torch.randn(batch, T, flow.config.action_dim, generator=g))
    if encoder.config.state_dim:
        td.set(("observation", "state"), torch.randn(batch, encoder.config.state_dim, generator=g))
    td.set("language_instruction", [INSTRUCTION] * batch)
    return td


def train_step(tw, cfg, wam, params, opt, sched, td, bf16: bool):
    from pact_rl import training

    with training.autocast("cpu", bf16, cfg.train.sdpa_backend):
        losses = wam(td.clone(False))
    loss = sum(v for k, v in losses.items() if k.startswith("loss_"))
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
    opt.step()
    sched.step()


def time_steps(fn, steps: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - t) / steps


def matmul_tflops(n: int = 2048, repeats: int = 10) -> float:
    a, b = torch.randn(n, n, dtype=torch.bfloat16), torch.randn(n, n, dtype=torch.bfloat16)
    dt = time_steps(lambda: a @ b, repeats, warmup=2)
    return 2 * n ** 3 / dt / 1e12


def flow_step_tflops(cfg, encoder, flow, td, bf16: bool, steps: int) -> tuple[float, float, float]:
    """(GFLOP, seconds, TFLOP/s) of the flow transformer's part of the training step: its forward
    (context K/V + velocities at one noisy point per sample) and backward on a fixed context (the
    encoder's output, detached). The network is called directly (the loss module's TensorDict
    parameter container does not go through ``FlopCounterMode``'s module tracker); the loss
    arithmetic it leaves out is a few element-wise ops."""
    from torch.utils.flop_counter import FlopCounterMode

    from pact_rl import training

    with torch.no_grad(), training.autocast("cpu", bf16, cfg.train.sdpa_backend):
        ctx = encoder(td.clone(False))
    hidden, mask = ctx.get(("context", "hidden")).detach(), ctx.get(("context", "mask"))
    fc, B = flow.config, hidden.shape[0]
    g = torch.Generator().manual_seed(0)
    actions = torch.randn(B, fc.horizon, fc.action_dim, generator=g)
    latents = (torch.randn(B, fc.horizon, fc.num_views, fc.latent_tokens, fc.latent_dim, generator=g)
               if fc.has_visual else None)
    s = torch.rand(B, generator=g)

    def step():
        with training.autocast("cpu", bf16, cfg.train.sdpa_backend):
            v_a, v_v = flow(actions, latents, s, flow.precompute_context(hidden, mask))
        loss = v_a.float().square().mean() + (v_v.float().square().mean() if v_v is not None else 0.0)
        loss.backward()

    counter = FlopCounterMode(display=False)
    with counter:
        step()
    flops = counter.get_total_flops()
    dt = time_steps(step, steps)
    return flops / 1e9, dt, flops / dt / 1e12


def real_batch(tw, cfg, codec, encoder, flow, root: str, batch: int):
    """One batch from the recipe's caches of ``root`` (built on first use)."""
    from pact_rl.data.cache import FeatureCache
    from pact_rl.data.lerobot import open_dataset
    from pact_rl.data.normalizers import Normalizer
    from pact_rl.data.split import split_episodes
    from pact_rl.data.windows import WindowSampler, WindowSpec
    from pact_rl.modules.codec import open_latent_cache

    cams = tuple(cfg.data.cameras)
    ds = open_dataset(root)
    split = split_episodes(ds.root, val_fraction=cfg.data.val_fraction, seed=cfg.data.split_seed)
    feats = FeatureCache.open_or_build(ds, encoder.features, config=encoder.features.cache_config(), name="codec-grid",
                                       cache_root=cfg.data.cache_root, cameras=cams, dtype=torch.bfloat16)
    lats = open_latent_cache(ds, codec, cameras=cams, cache_root=cfg.data.cache_root)
    source = tw.LatentWindowSource(feats, lats, ds)
    spec = WindowSpec(history=encoder.config.num_frames, stride=1, horizon=flow.config.horizon)
    sampler = WindowSampler(source, spec, batch_size=batch, seed=0, episodes=split.train, drop_last=True)
    action_norm = Normalizer().fit_from_source(source, "action", split.train)
    latent_norms = {c: Normalizer().fit_from_source(source, ("observation", "latents", c), split.train) for c in cams}
    if encoder.config.state_dim:
        encoder.state_normalizer = Normalizer(eps=cfg.model.state_eps).fit_from_source(
            source, ("observation", "state"), split.train)
    _, b = next(tw.global_batches(sampler, batch, 0, 1, 0, 0))
    return tw.model_batch(b, cams, action_norm, latent_norms, "cpu")


def run(args) -> dict:
    tw = _train_wam()
    codec = None
    if args.codec:
        from pact_rl.modules.codec import load_codec

        codec = load_codec(args.codec).requires_grad_(False).eval()
    peak = matmul_tflops()
    print(cpu_summary())  # bf16 beats fp32 only on a CPU with AMX / AVX512_BF16
    print(f"bf16 matmul 2048^3: {peak:.3f} TFLOP/s ({torch.get_num_threads()} threads)")
    rows = []
    configs = [(v, p, False) for v in args.variants for p in args.precisions]
    if not args.no_baseline:
        configs = [("joint", "bf16", True)] + configs
    for variant, precision, baseline in configs:
        bf16 = precision == "bf16"
        cfg, codec_used, encoder, flow, wam, params, opt, sched = build(tw, variant, baseline=baseline, codec=codec)
        cams = tuple(cfg.data.cameras)
        td = (real_batch(tw, cfg, codec_used, encoder, flow, args.root, args.batch) if args.root
              else synthetic_batch(encoder, flow, args.batch, cams))
        dt = time_steps(lambda: train_step(tw, cfg, wam, params, opt, sched, td, bf16), args.steps)
        gflop, flow_s, flow_tf = flow_step_tflops(cfg, encoder, flow, td, bf16, args.steps)
        row = {"variant": variant, "precision": precision, "baseline": baseline, "batch": args.batch,
               "step_s": dt, "windows_per_s": args.batch / dt, "flow_gflop": gflop, "flow_s": flow_s,
               "flow_tflops": flow_tf, "flow_fraction_of_matmul": flow_tf / peak,
               "flow_positions": flow.config.sequence_length, "context_tokens": encoder.context_length}
        rows.append(row)
        print(f"{'baseline ' if baseline else ''}{variant:17s} {precision}: {row['windows_per_s']:6.2f} windows/s "
              f"({dt:.2f} s/step); flow {gflop:.0f} GFLOP in {flow_s:.2f} s = {flow_tf:.3f} TFLOP/s "
              f"({100 * flow_tf / peak:.0f}% of the matmul); L = {row['flow_positions']}, L_c = {row['context_tokens']}",
              flush=True)
    base = next((r for r in rows if r["baseline"]), None)
    if base:
        print("\nagainst the baseline (joint bf16, the recipe before its speed work):")
        for r in rows:
            if not r["baseline"]:
                print(f"  {r['variant']:17s} {r['precision']}: {r['windows_per_s'] / base['windows_per_s']:.2f}x")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        cfg, _, encoder, flow, wam, params, opt, sched = build(tw, "joint", baseline=False, codec=codec)
        td = synthetic_batch(encoder, flow, args.batch, tuple(cfg.data.cameras))
        train_step(tw, cfg, wam, params, opt, sched, td, True)
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            train_step(tw, cfg, wam, params, opt, sched, td, True)
        print(prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=25,
                                                                 max_name_column_width=40, max_shapes_column_width=60))
    result = {"matmul_tflops": peak, "threads": torch.get_num_threads(), "rows": rows,
              "inputs": "caches of " + args.root if args.root else "synthetic tensors of the caches' shapes"}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return result


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=3, help="timed steps per configuration (after one warm-up)")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--precisions", nargs="+", default=["bf16", "fp32"], choices=["bf16", "fp32"])
    p.add_argument("--no-baseline", action="store_true", help="skip the baseline configuration (the recipe before its speed work)")
    p.add_argument("--root", help="draw batches from this dataset's feature caches (needs --codec)")
    p.add_argument("--codec", help="codec checkpoint (with --root; default: a random tiny codec)")
    p.add_argument("--profile", action="store_true", help="print the per-op table of one joint bf16 step")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    p.add_argument("--json", help="write the figures here")
    a = p.parse_args(argv)
    if a.root and not a.codec:
        p.error("--root needs --codec (the caches are keyed by the codec's weights)")
    if a.threads:
        torch.set_num_threads(a.threads)
    return run(a)


if __name__ == "__main__":
    main()

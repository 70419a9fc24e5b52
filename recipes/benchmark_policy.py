"""Benchmark the PACT-WAM actor: the shipped policy's proposal latency in fp32 and bf16 side by side
(with the CPU, its capability and what ``bf16="auto"`` picks), per-proposal latency and peak memory
per history allocation, the sampler with and without context K/V reuse, fp32 vs bf16, and the flow
transformer's share of this machine's bf16 matmul peak.

*Precision* (``--only precision`` runs this part alone): the shipped policy (``--checkpoint``,
default ``tiny-transfer-cube``) loaded twice, fp32 and bf16 autocast, proposing from the same real
env observation (its history transform, batch 1); ``--repeats`` proposals of each, interleaved,
after one warm-up each. Printed: the CPU model (``/proc/cpuinfo``), ATen's CPU capability
(``torch.backends.cpu.get_cpu_capability()``), torch threads, p50 / p90 latency of each precision,
the ratio bf16 / fp32 and what ``auto`` picks here (``pact_rl.precision.resolve_bf16``). bf16 pays
only where the CPU computes it natively (AMX or AVX512_BF16): on an AVX2-only AMD EPYC a proposal
took 1.85 s in bf16 vs 0.37 s in fp32.

One proposal = observation history in -> physical action chunk and decoded previews out
(``PactWAMPolicy`` forward: history encoder, 10 Euler steps, codec decode of 16 previews per view).

*Allocations* (``--only allocations`` runs this part alone): every configuration runs in its own
fresh process, so its peak memory (CUDA: peak allocated; CPU: peak resident set, and the increase
over the process after the model is built) is its own.
Weights are random (latency and memory do not depend on their values); the model is the
``tiny`` preset unless ``--preset paper`` (GPU: DINOv3/Qwen3-VL shapes need their local dirs).

Printed: one line per configuration, then the ratios the paper reports (allocations vs 0:0:16:
the paper measured 1.1 s vs 1.4 s and 23.4 vs 38.3 GB for 8:6:2 vs 0:0:16 on its GPU), K/V reuse
speed-up, bf16 speed-up, and achieved/peak bf16 FLOP/s of the flow transformer's velocity call.

    MUJOCO_GL=egl python recipes/benchmark_policy.py [--only all|precision|allocations] [--cameras top]
        [--repeats 5] [--checkpoint tiny-transfer-cube] [--steps 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
import time

ALLOCATIONS = ("8:6:2", "0:16:0", "0:0:16")


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def build_policy(allocation: str, cameras: tuple[str, ...], *, bf16: bool, reuse_kv: bool, device: str,
                 image_size: int = 96):
    import torch

    from pact_rl.modules.actor import PactWAMPolicy
    from pact_rl.modules.codec import CodecConfig, TiTokVAE
    from pact_rl.modules.flow import FlowConfig, FlowTransformer, JointFlowSampler
    from pact_rl.modules.history import HistoryEncoder, HistoryEncoderConfig
    from pact_rl.modules.history_features import CodecPatchFeatures

    torch.manual_seed(0)
    codec = TiTokVAE(CodecConfig.tiny(image_size=image_size))
    enc = HistoryEncoder(HistoryEncoderConfig.tiny(cameras=cameras, allocation=allocation, image_size=image_size),
                         features=CodecPatchFeatures(codec))
    flow = FlowTransformer(FlowConfig.tiny(num_views=len(cameras), context_dim=enc.context_dim))
    for p in flow.parameters():  # adaLN-Zero starts as the identity; random weights exercise every path
        torch.nn.init.normal_(p, std=0.02)
    sampler = JointFlowSampler(flow, cameras=cameras, steps=10, reuse_context_kv=reuse_kv)
    return PactWAMPolicy(enc, sampler, codec, bf16=bf16).to(device).eval()


def _inputs(policy, batch: int, device: str):
    import torch
    from tensordict import TensorDict

    cfg = policy.history_encoder.config
    S = cfg.image_size
    g = torch.Generator().manual_seed(0)
    hist = {c: torch.randint(0, 256, (batch, cfg.num_frames, 3, S, S), dtype=torch.uint8, generator=g)
            for c in cfg.cameras}
    return TensorDict({"history": {"image": hist}, "language_instruction": "pick up the cube and hand it over"},
                      batch_size=[batch]).to(device)


def run_config(allocation, cameras, bf16, reuse_kv, repeats, device, queue):
    """Child process: build, warm up, time ``repeats`` proposals, report peak memory."""
    import torch

    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", torch.get_num_threads())))
    policy = build_policy(allocation, cameras, bf16=bf16, reuse_kv=reuse_kv, device=device)
    td = _inputs(policy, 1, device)
    base = _rss_mb()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    policy(td.clone())  # warm-up
    times = []
    for _ in range(repeats):
        x = td.clone()
        if device == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        out = policy(x)
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    assert out["vla_action", "chunk"].shape[-2:] == (16, 14) and ("forecast", "image", cameras[0]) in out.keys(True)
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res = {"allocation": allocation, "bf16": bf16, "reuse_kv": reuse_kv, "latency_s": statistics.median(times),
           "latency_min_s": min(times), "context_length": policy.history_encoder.context_length,
           "peak_rss_mb": peak_rss, "peak_over_model_mb": peak_rss - base}
    if device == "cuda":
        res["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    queue.put(res)


def precision_latency(checkpoint: str = "tiny-transfer-cube", *, repeats: int = 5, steps: int = 10,
                      task: str = "transfer_cube", seed: int = 0) -> dict:
    """Proposal latency of ``checkpoint`` (a shipped name or a ``recipes/train_wam.py`` policy folder)
    in fp32 and under bf16 autocast, on one real observation (module docstring).

    Args:
        checkpoint: the policy.
        repeats: timed proposals per precision (interleaved fp32, bf16, fp32, ...).
        steps: Euler steps of the sampler (the shipped evaluations: 10).
        task, seed: the env whose reset observation the policy proposes from.

    Returns:
        ``{"checkpoint", "steps", "repeats", "cpu_model", "cpu_capability", "threads", "auto",
        "fp32": {"n", "mean", "p50", "p90", "p99", "min"}, "bf16": {...}, "bf16_over_fp32_p50"}``.
    """
    import torch
    from torchrl.envs import TransformedEnv

    from pact_rl import pretrained
    from pact_rl.collectors.evaluate import percentiles
    from pact_rl.envs import make_env
    from pact_rl.modules.actor import load_policy
    from pact_rl.precision import cpu_model, resolve_bf16

    root = pretrained.resolve(checkpoint)
    load = pretrained.load if pretrained.is_shipped(root) else load_policy
    policies = {name: load(root, steps=steps, bf16=name == "bf16", generator=torch.Generator().manual_seed(0))
                for name in ("fp32", "bf16")}
    ref = policies["fp32"]
    env = TransformedEnv(make_env(task, cameras=ref.cameras, image_size=ref.history_encoder.config.image_size,
                                  action_mode={14: "joint", 16: "ee"}[ref.action_dim], seed=seed),
                         ref.history_transform())
    try:
        td = env.reset().unsqueeze(0)
    finally:
        env.close()
    times = {name: [] for name in policies}
    for name, policy in policies.items():  # warm-up
        policy(td.clone())
    for _ in range(repeats):
        for name, policy in policies.items():
            x = td.clone()
            t = time.perf_counter()
            policy(x)
            times[name].append(time.perf_counter() - t)
    out = {"checkpoint": str(checkpoint), "steps": steps, "repeats": repeats, "cpu_model": cpu_model(),
           "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
           "auto": resolve_bf16("auto").as_dict()}
    for name, ts in times.items():
        out[name] = {**percentiles(ts), "min": min(ts)}
    out["bf16_over_fp32_p50"] = out["bf16"]["p50"] / out["fp32"]["p50"]
    return out


def print_precision(r: dict) -> None:
    print(f"CPU: {r['cpu_model']}, torch capability {r['cpu_capability']}, {r['threads']} threads")
    print(f"policy {r['checkpoint']}, batch 1, {r['steps']} Euler steps, {r['repeats']} proposals per precision "
          f"(interleaved, after one warm-up each):")
    print(f"  {'precision':<9} {'p50 (s)':>8} {'p90 (s)':>8} {'min (s)':>8}")
    for name in ("fp32", "bf16"):
        print(f"  {name:<9} {r[name]['p50']:>8.3f} {r[name]['p90']:>8.3f} {r[name]['min']:>8.3f}")
    auto = r["auto"]
    print(f"  ratio bf16 / fp32 (p50): {r['bf16_over_fp32_p50']:.2f}x; auto picks {'bf16' if auto['bf16'] else 'fp32'} "
          f"({auto['reason']})", flush=True)


def flow_fraction_of_peak(cameras, device: str, batch: int, repeats: int) -> dict:
    """Achieved bf16 FLOP/s of one flow-transformer velocity call vs a large bf16 matmul's."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from pact_rl.modules.flow import FlowConfig, FlowTransformer

    torch.manual_seed(0)
    cfg = FlowConfig.tiny(num_views=len(cameras))
    flow = FlowTransformer(cfg).to(device).eval()
    T, V, K, d = cfg.horizon, cfg.num_views, cfg.latent_tokens, cfg.latent_dim
    a = torch.randn(batch, T, cfg.action_dim, device=device)
    z = torch.randn(batch, T, V, K, d, device=device)
    s = torch.rand(batch, device=device)
    hidden = torch.randn(batch, 320, cfg.context_dim, device=device)
    mask = torch.ones(batch, 320, dtype=torch.bool, device=device)

    def timed(fn):
        fn()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            if device == "cuda":
                torch.cuda.synchronize()
            ts.append(time.perf_counter() - t)
        return min(ts)

    with torch.no_grad(), torch.autocast(torch.device(device).type, dtype=torch.bfloat16):
        ctx = flow.precompute_context(hidden, mask)
        with FlopCounterMode(display=False) as fc:
            flow(a, z, s, ctx)
        flops = fc.get_total_flops()
        t_flow = timed(lambda: flow(a, z, s, ctx))
        n = 2048
        x = torch.randn(n, n, device=device, dtype=torch.bfloat16)
        t_mm = timed(lambda: x @ x)
    x32 = torch.randn(n, n, device=device)  # the fp32 matmul beside it: bf16 wins only on AMX/AVX512_BF16
    t_mm32 = timed(lambda: x32 @ x32)
    achieved, peak = flops / t_flow, 2 * n ** 3 / t_mm
    return {"batch": batch, "flow_gflop": flops / 1e9, "flow_s": t_flow, "achieved_tflops": achieved / 1e12,
            "matmul_peak_tflops": peak / 1e12, "matmul_fp32_tflops": 2 * n ** 3 / t_mm32 / 1e12,
            "fraction_of_peak": achieved / peak}


def main(argv=None) -> dict:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", choices=("all", "precision", "allocations"), default="all",
                   help="precision: the shipped policy in fp32 vs bf16 only; allocations: the random-weight "
                        "sweep and the flow's share of the matmul peak only")
    p.add_argument("--checkpoint", default="tiny-transfer-cube", help="precision: the policy (shipped name or folder)")
    p.add_argument("--steps", type=int, default=10, help="precision: Euler steps of the sampler")
    p.add_argument("--cameras", nargs="+", default=["top"])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--json", help="write the results here")
    a = p.parse_args(argv)
    result = {"device": a.device, "threads": torch.get_num_threads()}
    if a.only in ("all", "precision"):
        if a.device != "cpu":
            raise SystemExit("benchmark_policy: --only precision measures the CPU (the shipped policy on "
                             f"--device cpu), got --device {a.device}")
        result["precision"] = precision_latency(a.checkpoint, repeats=a.repeats, steps=a.steps)
        print_precision(result["precision"])
    if a.only in ("all", "allocations"):
        result.update(allocation_sweep(a))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


def allocation_sweep(a) -> dict:
    """The random-weight tiny policy per allocation, K/V reuse and bf16, each in a fresh process, and
    the flow transformer's achieved FLOP/s against the matmul peaks."""
    import torch

    cams = tuple(a.cameras)
    ctx = mp.get_context("spawn")
    configs = [(al, False, True) for al in ALLOCATIONS] + [("8:6:2", True, True), ("8:6:2", False, False),
                                                          ("8:6:2", True, False)]
    rows = []
    for al, bf16, reuse in configs:
        q = ctx.Queue()
        proc = ctx.Process(target=run_config, args=(al, cams, bf16, reuse, a.repeats, a.device, q))
        proc.start()
        res = q.get()
        proc.join()
        rows.append(res)
        mem = f"peak cuda {res['peak_cuda_mb']:.0f} MB" if "peak_cuda_mb" in res else \
            f"peak RSS {res['peak_rss_mb']:.0f} MB (+{res['peak_over_model_mb']:.0f} MB over the built model)"
        print(f"allocation {al:>7} {'bf16' if bf16 else 'fp32'} K/V reuse {'on ' if reuse else 'off'}: "
              f"{res['latency_s'] * 1e3:8.1f} ms/proposal (min {res['latency_min_s'] * 1e3:.1f}), context "
              f"{res['context_length']} tokens, {mem}", flush=True)

    def row(al, bf16=False, reuse=True):
        return next(r for r in rows if r["allocation"] == al and r["bf16"] == bf16 and r["reuse_kv"] == reuse)

    mem_key = "peak_cuda_mb" if "peak_cuda_mb" in rows[0] else "peak_over_model_mb"
    ref = row("0:0:16")
    ratios = {al: {"latency": row(al)["latency_s"] / ref["latency_s"], "memory": row(al)[mem_key] / ref[mem_key]}
              for al in ALLOCATIONS}
    for al, r in ratios.items():
        print(f"ratio {al} / 0:0:16: latency {r['latency']:.2f}, memory ({mem_key}) {r['memory']:.2f}")
    kv = {"fp32": row("8:6:2", False, False)["latency_s"] / row("8:6:2")["latency_s"],
          "bf16": row("8:6:2", True, False)["latency_s"] / row("8:6:2", True)["latency_s"]}
    print(f"K/V reuse speed-up (8:6:2, proposal latency without / with): fp32 {kv['fp32']:.2f}x, bf16 {kv['bf16']:.2f}x")
    bf = row("8:6:2")["latency_s"] / row("8:6:2", True)["latency_s"]
    print(f"bf16 speed-up (8:6:2, fp32 / bf16 latency): {bf:.2f}x (CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()})")
    peak = {b: flow_fraction_of_peak(cams, a.device, b, a.repeats) for b in (1, 32)}
    for b, r in peak.items():
        print(f"flow transformer velocity call, batch {b}: {r['flow_gflop']:.1f} GFLOP in {r['flow_s'] * 1e3:.1f} ms = "
              f"{r['achieved_tflops']:.3f} TFLOP/s bf16; matmul peak {r['matmul_peak_tflops']:.3f} TFLOP/s bf16, "
              f"{r['matmul_fp32_tflops']:.3f} fp32; fraction {r['fraction_of_peak']:.3f}")
    return {"cameras": list(cams), "rows": rows, "ratios_vs_0:0:16": ratios, "kv_reuse_speedup": kv,
            "bf16_speedup": bf, "flow_fraction_of_bf16_peak": peak}


if __name__ == "__main__":
    main()

"""Codec throughput: encode and decode images/s at batch 1 and 64, fp32 against bf16 autocast.

One process, one randomly initialised ``TiTokVAE`` (``--preset tiny|paper``, ``--latent-tokens``;
throughput does not depend on the weights), random uint8 images at the preset's resolution,
``torch.inference_mode``, attention kernel ``--sdpa`` (auto: PyTorch's default for
encode/decode, math for bf16 training steps on CPU). Encode = ``model.encode(images)`` (images -> posterior mean/logvar);
decode = ``model.decode(latents)``. Each figure is the best of ``--repeats`` timed rounds of
``--iters`` calls after ``--warmup`` untimed ones. Prints every figure and the bf16/fp32 ratio.
``--train-batch N`` also times training steps (forward with sampled latents, L1 + KL loss,
backward, AdamW) at batch N, fp32 against bf16 autocast.

    python recipes/benchmark_codec.py [--preset tiny] [--latent-tokens 32] [--batch-sizes 1 64]
        [--train-batch 32] [--threads N] [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time

import torch

from pact_rl.precision import cpu_summary


def sdpa_context(backend: str, bf16: bool, device: str):
    """The attention kernel, as ``train_codec``'s ``train.sdpa_backend``: "auto" = math for training
    (grad enabled) under bf16 on CPU, else PyTorch's default; "default"; "math"."""
    import contextlib

    from torch.nn.attention import SDPBackend, sdpa_kernel

    kind = torch.device(device).type
    if backend == "math" or (backend == "auto" and bf16 and kind == "cpu"
                             and torch.is_grad_enabled()):
        return sdpa_kernel(SDPBackend.MATH)
    return contextlib.nullcontext()


def _time(fn, iters: int, warmup: int, repeats: int) -> float:
    """Best seconds per call over ``repeats`` rounds of ``iters`` calls."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(iters):
            fn()
        best = min(best, (time.perf_counter() - t0) / iters)
    return best


def make_model(preset: str, latent_tokens: int, device: str):
    from pact_rl.modules.codec import CodecConfig, TiTokVAE

    if preset not in ("tiny", "paper"):
        raise SystemExit(f"--preset must be tiny or paper, got {preset!r}")
    cfg = getattr(CodecConfig, preset)(latent_tokens=latent_tokens)
    return TiTokVAE(cfg).to(device).eval()


def bench(model, batch: int, bf16: bool, args) -> dict:
    """{"encode": images/s, "decode": images/s} at ``batch``."""
    device = args.device
    s = model.config.image_size
    gen = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (batch, 3, s, s), dtype=torch.uint8, generator=gen).to(device)
    def ctx():
        stack = contextlib.ExitStack()
        stack.enter_context(sdpa_context(args.sdpa, bf16, device))
        stack.enter_context(torch.autocast(torch.device(device).type, dtype=torch.bfloat16,
                                           enabled=bf16))
        return stack

    def sync():
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()

    with torch.inference_mode():
        with ctx():
            latents, _ = model.encode(images)

        def enc():
            with ctx():
                model.encode(images)
            sync()

        def dec():
            with ctx():
                model.decode(latents)
            sync()

        iters = args.iters if args.iters else max(1, 64 // batch)
        t_enc = _time(enc, iters, args.warmup, args.repeats)
        t_dec = _time(dec, iters, args.warmup, args.repeats)
    return {"encode": batch / t_enc, "decode": batch / t_dec}


def bench_train(model, batch: int, bf16: bool, args) -> float:
    """Training images/s at ``batch``: forward (sampled latents) + L1/KL loss + backward + AdamW step."""
    device = args.device
    s = model.config.image_size
    gen = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (batch, 3, s, s), dtype=torch.uint8, generator=gen).to(device)
    target = images.float() / 255.0
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step():
        with sdpa_context(args.sdpa, bf16, device), \
                torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16):
            out = model(images)
        kl = 0.5 * (out["mean"] ** 2 + out["logvar"].exp() - 1 - out["logvar"]).mean()
        loss = (out["recon"].float() - target).abs().mean() + 1e-6 * kl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()

    t = _time(step, args.iters or 2, args.warmup, args.repeats)
    model.eval()
    return batch / t


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="tiny", choices=["tiny", "paper"])
    p.add_argument("--latent-tokens", type=int, default=32, choices=[32, 64])
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64])
    p.add_argument("--iters", type=int, default=0, help="calls per round (0: max(1, 64 // batch))")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--train-batch", type=int, default=0,
                   help="also time training steps (fwd + bwd + AdamW) at this batch (0: skip)")
    p.add_argument("--sdpa", default="auto", choices=["auto", "default", "math"],
                   help="attention kernel (auto: math for bf16 training steps on CPU, else default)")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = make_model(args.preset, args.latent_tokens, args.device)
    n_params = sum(q.numel() for q in model.parameters())
    print(f"codec {args.preset} K={args.latent_tokens} {model.config.image_size} px, "
          f"{n_params / 1e6:.2f} M params, device {args.device}, {torch.get_num_threads()} threads")
    results = {"preset": args.preset, "sdpa": args.sdpa, "latent_tokens": args.latent_tokens,
               "image_size": model.config.image_size, "params": n_params,
               "threads": torch.get_num_threads(), "device": args.device, "rows": []}
    print(cpu_summary())  # bf16 beats fp32 only on a CPU with AMX / AVX512_BF16
    print(f"{'batch':>5} {'op':>6} {'fp32 img/s':>11} {'bf16 img/s':>11} {'bf16/fp32':>9}")
    for batch in args.batch_sizes:
        fp32 = bench(model, batch, False, args)
        bf16 = bench(model, batch, True, args)
        for op in ("encode", "decode"):
            row = {"batch": batch, "op": op, "fp32": fp32[op], "bf16": bf16[op],
                   "ratio": bf16[op] / fp32[op]}
            results["rows"].append(row)
            print(f"{batch:>5} {op:>6} {row['fp32']:>11.1f} {row['bf16']:>11.1f} {row['ratio']:>9.2f}")
    if args.train_batch:
        import copy

        fp32 = bench_train(copy.deepcopy(model), args.train_batch, False, args)
        bf16 = bench_train(copy.deepcopy(model), args.train_batch, True, args)
        row = {"batch": args.train_batch, "op": "train", "fp32": fp32, "bf16": bf16,
               "ratio": bf16 / fp32}
        results["rows"].append(row)
        print(f"{row['batch']:>5} {'train':>6} {fp32:>11.1f} {bf16:>11.1f} {row['ratio']:>9.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    main()

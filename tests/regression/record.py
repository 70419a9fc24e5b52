"""Re-record the shipped checkpoint's regression record, or measure what its tolerances rest on.

Run on purpose, after a deliberate behaviour change (model, sampler, controller, env, reviewer)::

    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record [--reviewer-checkpoint PATH|NAME]
    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record --measure

Writes ``tests/regression/shipped_record.json`` (the closed-loop traces, per decision the statuses,
k, p_ok and content names of the recorded arrays, the CPU it was made on) and
``tests/regression/shipped_inputs.npz`` (the arrays: inputs, noise, samples, env segments). Before
writing, every decision is replayed on its recorded inputs and must reproduce the closed loop's
decision and executed commands bit for bit (so the record holds every input the planner reads).

``--measure`` writes nothing: it replays every recorded decision under other kernel paths, each in
its own process (the variables are read when torch loads) — the emulated lower ISAs of
:data:`EMULATIONS` and two torch threads — and prints the largest differences from the record,
which the tolerances in ``shipped.py`` rest on; with ``--closed-loop`` it also reruns the closed
loops there and prints where they part and how the outcomes move.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

# Kernel paths to compare against, by the machine's own capability: each caps the libraries one
# level below what this CPU runs by default, so it really changes the kernels (checked: the fp32
# chunk differs by a nonzero amount). On an AMX/AVX512 machine that is the AVX2 emulation of the
# README's Tests section; on an AVX2-only machine, ATen's scalar kernels and oneDNN's SSE4.1 path.
AVX2_EMULATION = {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"}
SSE_EMULATION = {"ONEDNN_MAX_CPU_ISA": "SSE41", "ATEN_CPU_CAPABILITY": "default", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2"}


def emulation_below(capability: str) -> dict:
    """The variables that emulate a CPU one level below ``capability`` (torch's name for it)."""
    return AVX2_EMULATION if capability.upper().startswith("AVX512") else SSE_EMULATION


def record_run(S, policy, reviewer, name: str, store) -> dict:
    protocol, seed = S.parse_run(name)
    data, planner, calls = S.collect(policy, protocol, seed, reviewer=reviewer, record_noise=True)
    log = list(planner.log)
    attempts = sum(len(d.attempts) for d in log)
    if attempts != len(calls):
        raise RuntimeError(f"{name}: {len(calls)} sampler calls for {attempts} logged proposals")
    by_id, i = {}, 0
    for d in log:
        by_id[d.id] = calls[i: i + len(d.attempts)]
        i += len(d.attempts)
    tr = S.trace(data)
    steps = [d["step"] for d in tr["decisions"]]
    ids = data["pr", "decision"].reshape(-1)
    layer1 = []
    for j, t in enumerate(steps):
        t_next = steps[j + 1] if j + 1 < len(steps) else data.shape[0]
        entry = S.record_decision(policy, protocol, reviewer, data, t, t_next, planner, by_id[int(ids[t])], store)
        d = tr["decisions"][j]
        if (entry["k"], entry["proposals"], entry["attempts"][-1]["status"]) != (d["k"], d["proposals"], d["status"]):
            raise RuntimeError(f"{name} decision {j}: the replay on recorded inputs gave k={entry['k']} "
                               f"{entry['attempts']}, the closed loop k={d['k']} {d['status']}")
        executed = data["action"][t:t_next].numpy()
        replayed = store.get(entry["env_chunk"])[: len(executed)]
        if not (executed == replayed).all():
            raise RuntimeError(f"{name} decision {j}: the replay's commands differ from the executed ones by "
                               f"{abs(executed - replayed).max():.2e}: an input the planner reads is not recorded")
        layer1.append(entry)
    tr["layer1"] = layer1
    return tr


def layer1_differences(S, policy, reviewer, record: dict, store, limit: int = 0, runs=None) -> dict:
    """Largest differences of every recorded decision (the first ``limit`` of each run, if > 0;
    the runs named in ``runs``, default all) replayed here from the record."""
    import torch

    out = {"chunk": 0.0, "latents": 0.0, "p_ok": 0.0, "env_chunk": 0.0, "env": 0.0, "discrete_equal": True}
    an = policy.sampler.action_normalizer
    for name, run in record["runs"].items():
        if runs and name not in runs:
            continue
        protocol, _ = S.parse_run(name)
        for want in run["layer1"][: limit or None]:
            noise = [tuple(store.get(r) for r in refs) for refs in want["noise"]]
            got = S.replay_decision(policy, protocol, reviewer, want["inputs"], store, noise=noise)
            for refs, call in zip(want["samples"], got["calls"]):
                wa = an.denormalize(torch.as_tensor(store.get(refs[0])))
                out["chunk"] = max(out["chunk"], float((wa - an.denormalize(call["sample"][0])).abs().max()))
                if len(refs) > 1:
                    out["latents"] = max(out["latents"], float(abs(store.get(refs[1]) - call["sample"][1].numpy()).max()))
            for h, ps in want["p_ok"].items():
                for p, q in zip(ps, got["p_ok"].get(h, [])):
                    out["p_ok"] = max(out["p_ok"], abs(p - q))
            out["env_chunk"] = max(out["env_chunk"], float(abs(store.get(want["env_chunk"]) - got["env_chunk"].numpy()).max()))
            out["discrete_equal"] &= (want["k"], want["attempts"]) == (got["k"], got["attempts"])
            seg = S.env_segment(want["inputs"], store.get(want["segment"]["commands"]), store)
            out["env"] = max(out["env"], float(abs(seg - store.get(want["segment"]["states"])).max()))
    return out


def closed_loop_differences(S, policy, reviewer, record: dict, store) -> dict:
    out = {}
    for name, want in record["runs"].items():
        problems, report = S.check_closed_loop(policy, reviewer, name, want, store)
        out[name] = {**report, "recorded_end_step": want["end_step"], "recorded_success": want["success"],
                     "problems": problems}
    return out


def _worker(args) -> int:
    """``--worker``: print this process's layer-1 (and closed-loop) differences as JSON."""
    import torch

    from tests.regression import shipped as S

    S.deterministic()
    if args.threads:
        torch.set_num_threads(args.threads)
    record, store = S.load_record()
    reviewer = S.load_reviewer(S.reviewer_path(record["reviewer"]["checkpoint"]))
    policy = S.load_policy(bf16=args.bf16)
    res = {"cpu": S.cpu_info(), "layer1": layer1_differences(S, policy, reviewer, record, store, args.limit, args.runs)}
    name, first = next(iter(record["runs"].items()))  # the raw first chunk, to compare processes directly
    want = first["layer1"][0]
    got = S.replay_decision(policy, S.parse_run(name)[0], reviewer, want["inputs"], store,
                            noise=[tuple(store.get(r) for r in refs) for refs in want["noise"]])
    res["first_chunk"] = got["env_chunk"].tolist()
    if args.closed_loop:
        res["closed_loop"] = closed_loop_differences(S, policy, reviewer, record, store)
    print("RESULT " + json.dumps(res))
    return 0


def run_worker(env_extra: dict, *, threads: int = 0, bf16: bool = False, closed_loop: bool = False,
               limit: int = 0, runs=(), timeout: float = 1800) -> dict:
    """Run :func:`_worker` in a fresh process with ``env_extra`` set; returns its result."""
    env = {**os.environ, **env_extra, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "tests.regression.record", "--worker"]
    cmd += ["--threads", str(threads)] if threads else []
    cmd += ["--bf16"] if bf16 else []
    cmd += ["--closed-loop"] if closed_loop else []
    cmd += ["--decisions", str(limit)] if limit else []
    cmd += [a for r in runs for a in ("--run", r)]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.run(cmd, env={**env, "PYTHONPATH": root + os.pathsep + env.get("PYTHONPATH", "")},
                          cwd=root, capture_output=True, text=True, timeout=timeout)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        raise RuntimeError(f"worker {env_extra} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def measure(S, args) -> int:
    import torch

    cap = torch.backends.cpu.get_cpu_capability()
    cases = [("this process's kernels again", {}, 0, False),
             (f"emulated ISA below {cap}: {emulation_below(cap)}", emulation_below(cap), 0, False),
             ("2 torch threads instead of 1", {}, 2, False),
             ("bf16 autocast (not compared by the tests)", {}, 0, True)]
    if not cap.upper().startswith("AVX512"):
        cases.insert(2, ("ATen scalar kernels only (ATEN_CPU_CAPABILITY=default)", {"ATEN_CPU_CAPABILITY": "default"}, 0, False))
    print(f"CPU: {S.cpu_info()}")
    print(f"tolerances: CHUNK_ATOL {S.CHUNK_ATOL:g} LATENT_ATOL {S.LATENT_ATOL:g} P_ATOL {S.P_ATOL:g} "
          f"ENV_ATOL {S.ENV_ATOL:g} FIRST_ATOL {S.FIRST_ATOL:g} STEP_TOL {S.STEP_TOL}")
    for label, env, threads, bf16 in cases:
        t0 = time.perf_counter()
        res = run_worker(env, threads=threads, bf16=bf16, closed_loop=args.closed_loop, limit=args.limit,
                         runs=args.runs)
        l1 = res["layer1"]
        print(f"- {label} ({time.perf_counter() - t0:.0f} s): layer 1 max |Δ| chunk {l1['chunk']:.2g} rad, "
              f"latents {l1['latents']:.2g}, p_ok {l1['p_ok']:.2g}, env-rate commands {l1['env_chunk']:.2g}, "
              f"env {l1['env']:.2g}; k/statuses {'equal' if l1['discrete_equal'] else 'DIFFER'}", flush=True)
        for name, r in res.get("closed_loop", {}).items():
            print(f"    {name}: {r['on_recorded_inputs']}/{r['decisions']} decisions on recorded inputs, ends at "
                  f"{r['end_step']} (recorded {r['recorded_end_step']}), success {r['success']} "
                  f"(recorded {r['recorded_success']}); {len(r['problems'])} problem(s)"
                  + "".join(f"\n      {p.splitlines()[0]}" for p in r["problems"]), flush=True)
    # the smallest deliberate change of the mutation tests, for scale: one flow weight +1e-3
    S.deterministic()
    record, store = S.load_record()
    reviewer = S.load_reviewer(S.reviewer_path(record["reviewer"]["checkpoint"]))
    policy = S.load_policy(bf16=S.BF16)
    with torch.no_grad():
        policy.sampler.flow.head_action.weight[0, 0] += 1e-3
    l1 = layer1_differences(S, policy, reviewer, record, store, limit=args.limit, runs=args.runs)
    print(f"- for scale, one flow weight +1e-3 (head_action.weight[0, 0]): layer 1 max |Δ| chunk {l1['chunk']:.2g} rad, "
          f"latents {l1['latents']:.2g}, p_ok {l1['p_ok']:.2g}", flush=True)
    return 0


def main(argv=None) -> int:
    from tests.regression import shipped as S

    p = argparse.ArgumentParser(prog="python -m tests.regression.record", description=__doc__.split("\n\n")[0])
    p.add_argument("--reviewer-checkpoint", default=None,
                   help="reviewer folder or shipped policy name (default: the one shipped with tiny-transfer-cube)")
    p.add_argument("--measure", action="store_true", help="replay the record under other kernel paths; write nothing")
    p.add_argument("--closed-loop", action="store_true", help="with --measure: rerun the closed loops there too")
    p.add_argument("--decisions", dest="limit", type=int, default=0,
                   help="with --measure: replay only the first N decisions of each run (default all)")
    p.add_argument("--run", dest="runs", action="append", default=[],
                   help="with --measure: replay only this run (e.g. pr/seed0; repeatable; default all)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--bf16", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return _worker(args)
    if args.measure:
        return measure(S, args)

    S.deterministic()
    checkpoint = args.reviewer_checkpoint or S.default_reviewer()
    reviewer = S.load_reviewer(checkpoint)
    policy = S.load_policy(bf16=S.BF16)
    store = S.ArrayStore()
    t0 = time.perf_counter()
    runs = {name: record_run(S, policy, reviewer, name, store) for name in S.run_names()}
    wall = time.perf_counter() - t0
    print(f"recorded {len(runs)} runs in {wall:.0f} s (reviewer {S.reviewer_label(checkpoint)})")
    for name, tr in runs.items():
        print(f"  {name}: {len(tr['decisions'])} decisions, k {[d['k'] for d in tr['decisions']]}, statuses "
              f"{[d['status'] for d in tr['decisions']]}, ends at {tr['end_step']} (success {tr['success']}, "
              f"highest stage {tr['highest_stage']})")
    import torch

    from pact_rl.precision import resolve_bf16

    record = {
        "format": S.RECORD_FORMAT,
        "recorded_with": S.RERECORD,
        "cpu": S.cpu_info(),
        "policy": S.POLICY, "policy_fingerprints": S.policy_fingerprints(),
        "precision": {**resolve_bf16(S.BF16).as_dict(),
                      "why": "the regression compares float32 on every CPU (shipped.py)"},
        "reviewer": {"checkpoint": S.reviewer_label(checkpoint), "digest": S.reviewer_digest(reviewer)},
        "task": S.TASK, "cameras": list(S.CAMERAS), "image_size": S.IMAGE_SIZE, "max_steps": S.MAX_STEPS,
        "seeds": list(S.SEEDS), "protocols": list(S.PROTOCOLS), "torch": torch.__version__,
        "runs": runs,
    }
    text = json.dumps(record, indent=1)
    # one line per step: the innermost lists of numbers (an action, a state) on one line each
    text = re.sub(r"\[\s*([-0-9.e, \nnul]+?)\s*\]", lambda m: "[" + re.sub(r"\s+", " ", m.group(1)) + "]", text)
    text = re.sub(r"\{[^{}\[\]]*\}", lambda m: re.sub(r"\s*\n\s*", " ", m.group(0)), text)  # small dicts on a line
    S.RECORD.write_text(text + "\n")
    store.save(S.INPUTS)
    print(f"wrote {S.RECORD} and {S.INPUTS} ({S.INPUTS.stat().st_size / 1e6:.1f} MB, {len(store.arrays)} arrays)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

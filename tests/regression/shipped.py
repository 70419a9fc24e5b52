"""The shipped checkpoint's regression record, in two layers that hold on every x86-64 CPU.

``tiny-transfer-cube`` runs in a ``torchrl.collectors.Collector`` (our executors over
``make_batched_env(..., seed=S)``) under Proposal Review (its shipped learned reviewer) and under
Full, on env seeds :data:`SEEDS`, from reset to the end of the first episode. Two things are
recorded and checked, because a closed loop cannot be compared tightly across CPUs: another CPU's
kernels round differently, and the loop amplifies that through contact (a record made on a CPU with
AMX failed on an AVX2-only AMD EPYC at step 93 by 1.6e-4 rad, 6e-3 rad by step 109).

**Layer 1 — recorded inputs, per decision** (:func:`check_decision`, :func:`check_env_segment`).
At every decision the record keeps the planner's inputs (history frames, joint state, last command,
instruction, simulator state) and the starting noise of every proposal; the check runs the planner
(policy → reviewer → controller → command expansion) on exactly those inputs and that noise, in
float32, and compares every proposal's normalized actions and latents, the reviewer's calibrated
``p_ok`` per checkpoint, the statuses, blocked checkpoints, k and the number of proposals, and the
env-rate commands. The simulator is checked the same way: from the recorded physics state, the
recorded commands must give the recorded joint states. Tolerances are measured across kernel paths
(:data:`CHUNK_ATOL` and the others; ``python -m tests.regression.record --measure``).

**Layer 2 — the closed loop** (:func:`check_closed_loop`). The same collector runs again. While a
decision's inputs are still those of the record (history frames identical, joint state within
:data:`INPUT_ATOL`), its statuses, k and proposals must be exactly the record's; the executed
actions and joint states must stay within :data:`FIRST_ATOL` over the first decision's span; after
that only the outcome is compared: success, highest stage, and the step the episode ends within
:data:`STEP_TOL` steps.

Determinism: one torch thread, the sampler's generator seeded with the env seed before each run,
float32 compute (bf16 autocast rounds differently on every kernel path, by as much as a real change:
see ``record.py --measure``). The same run twice on one machine is bit-identical.

Re-record on purpose (a deliberate change of model, sampler, controller, env or reviewer)::

    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record
    MUJOCO_GL=egl .venv/bin/python -m tests.regression.record --measure   # the tolerances' evidence
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import threading
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
RECORD = Path(__file__).with_name("shipped_record.json")
INPUTS = Path(__file__).with_name("shipped_inputs.npz")
RECORD_FORMAT = "pact_rl.regression/2"
RERECORD = "MUJOCO_GL=egl .venv/bin/python -m tests.regression.record"
POLICY = "tiny-transfer-cube"
TASK = "transfer_cube"
CAMERAS = ("top",)
IMAGE_SIZE = 96
MAX_STEPS = 400
SEEDS = (0, 1)
PROTOCOLS = ("pr", "full")
BF16 = False  # the regression compares float32 (see the module docstring)

# Tolerances. Evidence (`python -m tests.regression.record --measure`; the record's "measured"
# block keeps the figures of the run that set them): on recorded inputs, the largest difference
# between kernel paths — another ATen capability (ATEN_CPU_CAPABILITY=default), oneDNN capped
# (ONEDNN_MAX_CPU_ISA=SSE41), two torch threads instead of one — was 2.4e-7 rad on the chunk and
# 2.6e-6 on the normalized latents (AMD EPYC, AVX2); the old record, made on an Intel CPU with AMX,
# matched this machine's first decision to 3e-7 rad (its 1e-7 rounding). The tolerances are ~40x
# those; the smallest deliberate change the mutation tests make (one flow weight +1e-3) moves the
# chunk by more than 10x CHUNK_ATOL.
CHUNK_ATOL = 1e-5    # rad: normalized-action samples are compared after denormalization
LATENT_ATOL = 1e-4   # normalized latent units (values ~N(0, 1))
P_ATOL = 1e-4        # the learned reviewer's calibrated p_ok
ENV_ATOL = 1e-6     # rad: the simulator on recorded state and commands (MuJoCo does not use torch's kernels;
                     # the env reports float32, whose resolution near 3 rad is 2.4e-7)
INPUT_ATOL = 1e-5    # rad: a closed-loop decision's joint state still "the record's input"
FIRST_ATOL = 1e-5    # rad: executed actions and joint states over the first decision's span
STEP_TOL = 8         # env steps: where each episode ends (success or time-out)
STATUS_LETTERS = {0: "-", 1: "A", 2: "R", 3: "U"}
JOINTS = ("left_waist", "left_shoulder", "left_elbow", "left_forearm_roll", "left_wrist_angle",
          "left_wrist_rotate", "left_gripper", "right_waist", "right_shoulder", "right_elbow",
          "right_forearm_roll", "right_wrist_angle", "right_wrist_rotate", "right_gripper")
SIM_KEYS = (("sim", "state"), ("sim", "step"), "episode_seed")


# ------------------------------------------------------------------------------------ set-up
def deterministic() -> None:
    """One torch thread and a fixed global seed (the sampler has its own generator)."""
    torch.set_num_threads(1)
    torch.manual_seed(0)


def run_names(seeds=SEEDS, protocols=PROTOCOLS) -> list[str]:
    return [f"{p}/seed{s}" for p in protocols for s in seeds]


def parse_run(name: str) -> tuple[str, int]:
    protocol, seed = name.split("/seed")
    return protocol, int(seed)


def default_reviewer() -> str:
    """The reviewer shipped with :data:`POLICY`."""
    return POLICY


def reviewer_label(checkpoint: str) -> str:
    """How a record names a reviewer: the shipped name, or a path relative to the repository."""
    p = Path(checkpoint)
    if not p.exists():
        return str(checkpoint)
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(p.resolve())


def reviewer_path(label: str) -> str:
    """The checkpoint a record's reviewer label names (a shipped name or a repository path)."""
    p = ROOT / label
    return str(p) if p.exists() else label


def load_reviewer(checkpoint: str):
    from pact_rl.modules.learned_reviewer import LearnedReviewer

    return LearnedReviewer(checkpoint)


def reviewer_digest(reviewer) -> str:
    from pact_rl import pretrained

    return pretrained.weights_digest(reviewer.net)


def load_policy(*, bf16: bool = BF16):
    from pact_rl import pretrained

    return pretrained.load(POLICY, bf16=bf16, generator=torch.Generator())


def policy_fingerprints() -> dict:
    from pact_rl import pretrained

    meta = pretrained.policy_info(POLICY)
    return {k: meta[k] for k in ("codec_fingerprint", "flow_fingerprint", "history_fingerprint") if k in meta}


def cpu_info() -> dict:
    """The CPU a figure or a record came from: model name and torch's kernel capability."""
    from pact_rl.precision import cpu_model

    return {"model": cpu_model() or "unknown", "capability": torch.backends.cpu.get_cpu_capability(),
            "torch": torch.__version__}


# ------------------------------------------------------------------------------------ taps
@contextlib.contextmanager
def noise_tap(policy, replay=None):
    """Record every proposal's starting noise (``replay=None``: drawn from the sampler's generator,
    exactly as an untapped call draws it) or feed recorded noise (``replay``: a list of
    ``(action, latents)`` in call order). Yields the list of ``{"noise", "sample"}`` per call, the
    sample being the sampler's normalized output ``(actions, latents)``."""
    sampler = policy.sampler
    original = sampler.sample
    calls: list[dict] = []

    def sample(hidden, mask, generator=None, noise=None):
        if noise is None:
            if replay is None:
                noise = sampler.draw_noise(hidden.shape[0], generator, hidden.device)
            else:
                if len(calls) >= len(replay):
                    raise ProposalCountError(f"proposal {len(calls) + 1}: the record has noise for "
                                             f"{len(replay)} proposal(s) at this decision")
                noise = tuple(torch.as_tensor(n) for n in replay[len(calls)])
        out = original(hidden, mask, noise=noise)
        calls.append({"noise": tuple(n.detach().clone() for n in noise),
                      "sample": tuple(None if o is None else o.detach().clone() for o in out)})
        return out

    sampler.sample = sample
    try:
        yield calls
    finally:
        del sampler.sample


class ProposalCountError(RuntimeError):
    """A decision on recorded inputs asked for more proposals than the record holds."""


@contextlib.contextmanager
def p_ok_tap(reviewer):
    """Record the learned reviewer's calibrated ``p_ok`` per reviewed horizon (reviews run on
    threads). Yields ``{horizon: [p_ok, ...]}`` in answer order; a reviewer without ``logits``
    (the replay oracle) yields an empty dict."""
    seen: dict[int, list[float]] = {}
    if reviewer is None or not hasattr(reviewer, "logits"):
        yield seen
        return
    from pact_rl.modules.learned_reviewer import OK_CLASS

    lock, original = threading.Lock(), reviewer.logits

    def logits(request):
        out = original(request)
        p = float(torch.softmax(out.float() / reviewer.calibration.temperature, dim=-1)[OK_CLASS])
        with lock:
            seen.setdefault(int(request.horizon), []).append(p)
        return out

    reviewer.logits = logits
    try:
        yield seen
    finally:
        del reviewer.logits


# ------------------------------------------------------------------------------------ closed loop
def executor_for(policy, protocol: str, reviewer=None):
    from pact_rl.collectors.execution import make_executor

    return make_executor(policy, protocol, action_dim=policy.action_dim,
                         reviewer=reviewer if protocol == "pr" else None, cameras=CAMERAS)


def collect(policy, protocol: str, seed: int, *, reviewer=None, max_steps: int = MAX_STEPS,
            record_noise: bool = False):
    """One closed-loop run: ``policy`` under ``protocol`` in a ``Collector`` from env seed ``seed``
    (the sampler generator seeded with ``seed`` first) until the first episode ends or
    ``max_steps`` steps were collected. Returns ``(data [T], planner, noise calls)``."""
    from torchrl.collectors import Collector

    from pact_rl.collectors.execution import make_batched_env

    policy.sampler.generator.manual_seed(int(seed))
    executor = executor_for(policy, protocol, reviewer)
    env_fn = functools.partial(make_batched_env, TASK, 1, history=policy.history_spec, cameras=CAMERAS,
                               image_size=IMAGE_SIZE, max_steps=MAX_STEPS, seed=int(seed))
    parts, n = [], 0
    tap = noise_tap(policy) if record_noise else contextlib.nullcontext([])
    # one frame per batch: the loop stops at the first done (a batch of a chunk's length would run
    # up to 63 more aborted episodes after an abort at step 0); the trace is the same either way
    with tap as calls:  # the collector calls the policy once while it is built (its output spec)
        collector = Collector(env_fn, executor, frames_per_batch=1, total_frames=-1)
        try:
            for batch in collector:
                batch = batch.reshape(-1)
                parts.append(batch)
                n += batch.numel()
                if batch["next", "done"].any() or n >= max_steps:
                    break
        finally:
            collector.shutdown()
            executor.actor.close()
    data = torch.cat(parts)
    done = data["next", "done"].reshape(-1).nonzero().reshape(-1)
    end = int(done[0]) + 1 if len(done) else min(n, max_steps)
    return data[:end], executor.actor, calls


def decision_steps(data) -> list[int]:
    return (data["counter"].reshape(-1) == 1).nonzero().reshape(-1).tolist()


def outcome(data) -> dict:
    """What the closed loop is compared on after its inputs part from the record's."""
    done = data["next", "done"].reshape(-1)
    return {"end_step": int(data.shape[0]), "ended": bool(done[-1]),
            "success": bool(data["next", "success"].reshape(-1).any()),
            "highest_stage": int(data["next", "stage"].reshape(-1).max())}


def trace(data) -> dict:
    """The closed-loop part of the record of one run ``[T]``."""
    status = data["pr", "status"].reshape(data.shape[0], -1)
    k, proposals = data["approved_k"].reshape(-1), data["pr", "proposals"].reshape(-1)
    decisions = [{"step": t, "k": int(k[t]), "status": "".join(STATUS_LETTERS[int(c)] for c in status[t]),
                  "proposals": int(proposals[t])} for t in decision_steps(data)]
    return {**outcome(data), "decisions": decisions,
            "action": [[round(float(v), 7) for v in row] for row in data["action"].reshape(data.shape[0], -1)],
            "state": [[round(float(v), 7) for v in row]
                      for row in data["observation", "state"].reshape(data.shape[0], -1)]}


# ------------------------------------------------------------------------------------ layer-1 records
def _key_name(key) -> str:
    return "/".join(key) if isinstance(key, tuple) else key


def _name_key(name: str):
    parts = tuple(name.split("/"))
    return parts if len(parts) > 1 else parts[0]


class ArrayStore:
    """Arrays of the layer-1 record by content (PR and Full share their first inputs, and a
    history holds many frames of the one before): ``put`` returns a content name, ``get`` the array."""

    def __init__(self, arrays: dict | None = None):
        self.arrays = dict(arrays or {})

    def put(self, value) -> str:
        arr = np.ascontiguousarray(value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value))
        name = hashlib.sha1(arr.tobytes() + str((arr.dtype, arr.shape)).encode()).hexdigest()[:16]
        self.arrays.setdefault(name, arr)
        return name

    def get(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def save(self, path) -> None:
        np.savez_compressed(path, **self.arrays)

    @classmethod
    def load(cls, path) -> "ArrayStore":
        with np.load(path) as f:
            return cls({k: f[k] for k in f.files})


def planner_input_keys(planner) -> list:
    keys = [k for k in planner.in_keys if k != "language_instruction"]
    return list(dict.fromkeys([*keys, *SIM_KEYS]))


def decision_inputs(data, t: int, planner, store: ArrayStore) -> dict:
    """The planner's inputs at step ``t`` of a run: tensor keys by content name + the instruction."""
    row = data[t]
    return {"instruction": str(row.get_non_tensor("language_instruction")),
            "tensors": {_key_name(k): store.put(row.get(k)) for k in planner_input_keys(planner)}}


def inputs_tensordict(inputs: dict, store: ArrayStore):
    """A batch-of-one TensorDict of recorded planner inputs."""
    from tensordict import TensorDict

    td = TensorDict({}, batch_size=[1])
    for name, ref in inputs["tensors"].items():
        td.set(_name_key(name), torch.as_tensor(store.get(ref)).unsqueeze(0).clone())
    td.set_non_tensor("language_instruction", inputs["instruction"])
    return td


def replay_decision(policy, protocol: str, reviewer, inputs: dict, store: ArrayStore, noise=None) -> dict:
    """The planner on recorded inputs: a fresh executor's planner called once on ``inputs`` with the
    recorded ``noise`` per proposal (``None``: drawn from the sampler's generator). Returns the
    decision (statuses/blocked/k per proposal, p_ok per checkpoint), every proposal's normalized
    sample and its noise, and the env-rate commands."""
    planner = executor_for(policy, protocol, reviewer).actor
    td = inputs_tensordict(inputs, store)
    with noise_tap(policy, replay=noise) as calls, p_ok_tap(reviewer if protocol == "pr" else None) as p_ok:
        out = planner(td)
    planner.close()
    decision = list(planner.log)[-1]
    return {"k": int(decision.k), "proposals": int(decision.proposals), "aborted": bool(decision.aborted),
            "attempts": [{"status": "".join(a.statuses[h] or "-" for h in sorted(a.statuses)),
                          "blocked": [a.blocked[h] for h in sorted(a.blocked)], "k": int(a.k)}
                         for a in decision.attempts],
            "p_ok": {str(h): v for h, v in sorted(p_ok.items())},
            "calls": calls, "env_chunk": out.get(("vla_action", "env_chunk"))[0].clone()}


def record_decision(policy, protocol, reviewer, data, t: int, t_next: int, planner, calls, store) -> dict:
    """Layer-1 entry of the decision at step ``t`` (its span ends at ``t_next``): the inputs, each
    proposal's noise and sample, the reviewer's p_ok, the outcome, and the env segment."""
    inputs = decision_inputs(data, t, planner, store)
    noise = [c["noise"] for c in calls]
    got = replay_decision(policy, protocol, reviewer, inputs, store, noise=noise)
    return {
        "step": t, "inputs": inputs,
        "noise": [[store.put(n) for n in c["noise"]] for c in calls],
        "samples": [[store.put(s) for s in c["sample"]] for c in got["calls"]],
        "k": got["k"], "proposals": got["proposals"], "attempts": got["attempts"], "p_ok": got["p_ok"],
        "env_chunk": store.put(got["env_chunk"]),
        "segment": {"commands": store.put(data["action"][t:t_next]),
                    "states": store.put(data["next", "observation", "state"][t:t_next])},
    }


# ------------------------------------------------------------------------------------ layer-1 checks
def _fmt(row) -> str:
    return "[" + ", ".join(f"{v:+.4f}" for v in np.asarray(row).reshape(-1)[:6]) + (", ...]" if np.size(row) > 6 else "]")


def _max_diff(a, b) -> tuple[float, tuple]:
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    idx = np.unravel_index(int(d.argmax()), d.shape) if d.size else ()
    return (float(d.max()) if d.size else 0.0), tuple(int(i) for i in idx)


def _status_decidable(p: float, calibration) -> bool:
    """A learned reviewer's status is compared exactly only where p_ok is farther than P_ATOL from
    both of its thresholds (kernel noise cannot flip it)."""
    return (abs(p - calibration.approve_threshold) > P_ATOL
            and abs((1.0 - p) - calibration.reject_threshold) > P_ATOL)


def check_decision(policy, reviewer, name: str, index: int, want: dict, store: ArrayStore) -> list[str]:
    """Layer 1: the planner on decision ``index`` of run ``name``'s recorded inputs and noise vs the
    record. Returns readable differences (empty when it matches)."""
    protocol, _ = parse_run(name)
    where = f"{name} decision {index} (step {want['step']})"
    noise = [tuple(store.get(r) for r in refs) for refs in want["noise"]]
    try:
        got = replay_decision(policy, protocol, reviewer, want["inputs"], store, noise=noise)
    except ProposalCountError as e:
        return [f"{where}: on the recorded inputs the planner made more proposals than the record's "
                f"{want['proposals']} ({e}); recorded statuses {[a['status'] for a in want['attempts']]}"]
    out = []
    an = policy.sampler.action_normalizer
    for i, (refs, call) in enumerate(zip(want["samples"], got["calls"])):
        actions = torch.as_tensor(store.get(refs[0]))
        wa = an.denormalize(actions) if an is not None else actions
        ga = an.denormalize(call["sample"][0]) if an is not None else call["sample"][0]
        d, idx = _max_diff(wa, ga)
        if d > CHUNK_ATOL:
            out.append(f"{where}, proposal {i}: the chunk differs by {d:.2e} rad > CHUNK_ATOL {CHUNK_ATOL:g} "
                       f"at policy step {idx[1]}, {JOINTS[idx[2]] if idx[2] < len(JOINTS) else idx[2]}: "
                       f"recorded {float(wa[idx]):+.6f}, now {float(ga[idx]):+.6f}")
        if len(refs) > 1 and call["sample"][1] is not None:
            d, idx = _max_diff(store.get(refs[1]), call["sample"][1])
            if d > LATENT_ATOL:
                out.append(f"{where}, proposal {i}: the forecast latents differ by {d:.2e} > LATENT_ATOL "
                           f"{LATENT_ATOL:g} (normalized units) at index {idx}")
    if protocol == "pr" and hasattr(reviewer, "calibration"):
        for h, ps in want["p_ok"].items():
            now = got["p_ok"].get(h, [])
            for j, (p, q) in enumerate(zip(ps, now)):
                if abs(p - q) > P_ATOL:
                    out.append(f"{where}: the reviewer's p_ok at h={h} (answer {j}) is {q:.6f}, recorded {p:.6f} "
                               f"(|Δ| {abs(p - q):.2e} > P_ATOL {P_ATOL:g})")
    decidable = all(_status_decidable(p, reviewer.calibration) for ps in want["p_ok"].values() for p in ps) \
        if protocol == "pr" and hasattr(reviewer, "calibration") else True
    wk = (want["k"], want["proposals"], [a["status"] for a in want["attempts"]], [a["blocked"] for a in want["attempts"]])
    gk = (got["k"], got["proposals"], [a["status"] for a in got["attempts"]], [a["blocked"] for a in got["attempts"]])
    if decidable and wk != gk:
        out.append(f"{where}: recorded k={wk[0]}, {wk[1]} proposal(s), statuses {wk[2]} blocked {wk[3]}; "
                   f"now k={gk[0]}, {gk[1]} proposal(s), statuses {gk[2]} blocked {gk[3]} "
                   f"(statuses at h=4/8/12/16, A/R/U, - no answer)")
    d, idx = _max_diff(store.get(want["env_chunk"]), got["env_chunk"])
    if d > CHUNK_ATOL:
        out.append(f"{where}: the env-rate commands differ by {d:.2e} rad > CHUNK_ATOL {CHUNK_ATOL:g} at env step "
                   f"{idx[0]} of the chunk, {JOINTS[idx[1]] if idx[1] < len(JOINTS) else idx[1]}")
    return out


_REPLAYERS: dict = {}


def _replayer():
    from pact_rl.envs.replay import SimReplayer

    if "rep" not in _REPLAYERS:
        _REPLAYERS["rep"] = SimReplayer(TASK, cameras=(), max_steps=MAX_STEPS)
    return _REPLAYERS["rep"]


def env_segment(inputs: dict, commands, store: ArrayStore) -> np.ndarray:
    """The joint states the simulator gives for ``commands`` from a decision's recorded physics state."""
    t = inputs["tensors"]
    rep = _replayer()
    rep.restore(store.get(t["episode_seed"]), store.get(t["sim/state"]), store.get(t["sim/step"]))
    steps = rep.rollout(np.asarray(commands))
    return np.stack([np.asarray(ts.observation["state"]) for ts in steps]).astype(np.float32)  # as the env reports it


def check_env_segment(name: str, index: int, want: dict, store: ArrayStore) -> list[str]:
    """Layer 1, the simulator: the recorded commands from the recorded physics state of decision
    ``index`` must give the recorded joint states."""
    commands, states = store.get(want["segment"]["commands"]), store.get(want["segment"]["states"])
    got = env_segment(want["inputs"], commands, store)
    where = f"{name} decision {index} (steps {want['step']}..{want['step'] + len(commands) - 1})"
    if got.shape != states.shape:
        return [f"{where}: the simulator ran {len(got)} of the {len(states)} recorded steps"]
    d, idx = _max_diff(states, got)
    if d > ENV_ATOL:
        t, j = idx
        return [f"{where}: from the recorded physics state and commands the joint state differs first by "
                f"{d:.2e} rad > ENV_ATOL {ENV_ATOL:g} at step {want['step'] + t}, {JOINTS[j]}: recorded "
                f"{states[t, j]:+.6f}, now {got[t, j]:+.6f}"]
    return []


# ------------------------------------------------------------------------------------ layer-2 check
def _inputs_equal(data, t: int, want_inputs: dict, planner, store: ArrayStore) -> str | None:
    """None when the closed loop's planner inputs at ``t`` are the record's; else what differs."""
    row = data[t]
    for key in planner_input_keys(planner):
        name = _key_name(key)
        if name not in want_inputs["tensors"] or key in SIM_KEYS:
            continue
        now, rec = row.get(key).cpu().numpy(), store.get(want_inputs["tensors"][name])
        if now.shape != rec.shape:
            return f"{name} shape {now.shape} vs {rec.shape}"
        if np.issubdtype(rec.dtype, np.integer) or rec.dtype == np.bool_:
            if not np.array_equal(now, rec):
                return f"{name}: {int((now != rec).sum())} values differ"
        elif np.abs(now.astype(np.float64) - rec).max() > INPUT_ATOL:
            return f"{name}: |Δ| {np.abs(now.astype(np.float64) - rec).max():.2e} > {INPUT_ATOL:g}"
    if str(row.get_non_tensor("language_instruction")) != want_inputs["instruction"]:
        return "the instruction"
    return None


def check_closed_loop(policy, reviewer, name: str, want: dict, store: ArrayStore, *,
                      max_steps: int = MAX_STEPS) -> tuple[list[str], dict]:
    """Layer 2: run ``name`` again in the collector and compare it with its record (module
    docstring). ``max_steps`` below the episode's length stops early (the outcome is then not
    compared). Returns ``(differences, report)``; the report says how many decisions had the
    record's inputs."""
    protocol, seed = parse_run(name)
    data, planner, _ = collect(policy, protocol, seed, reviewer=reviewer, max_steps=max_steps)
    got = trace(data)
    out, equal = [], 0
    for i, (a, b) in enumerate(zip(want["decisions"], got["decisions"])):
        if a["step"] != b["step"]:
            if equal == i:
                out.append(f"{name}: decision {i} at step {b['step']}, recorded at step {a['step']}")
            break
        why = _inputs_equal(data, b["step"], want["layer1"][i]["inputs"], planner, store)
        if why is not None:
            break
        equal += 1
        if (a["k"], a["status"], a["proposals"]) != (b["k"], b["status"], b["proposals"]):
            out.append(f"{name}: decision {i} (step {a['step']}) on the record's inputs: recorded k={a['k']} "
                       f"statuses {a['status']} proposals={a['proposals']}; now k={b['k']} statuses {b['status']} "
                       f"proposals={b['proposals']} (statuses at h=4/8/12/16, A/R/U, - no answer)")
            break
    first = want["decisions"][1]["step"] if len(want["decisions"]) > 1 else want["end_step"]
    for key, unit in (("action", "executed action"), ("state", "observed joint state")):
        wa = np.asarray(want[key][:first], np.float64)
        ga = np.asarray(got[key][:first], np.float64)
        if ga.shape[0] < wa.shape[0] and max_steps >= first:
            out.append(f"{name}: the run ended at step {ga.shape[0]}, before the first decision's span ({first} steps)")
        n = min(len(wa), len(ga))
        if not n:
            continue
        diff = np.abs(wa[:n] - ga[:n])
        bad = np.argwhere(diff > FIRST_ATOL)
        if len(bad):
            t, j = (int(v) for v in bad[0])
            out.append(f"{name}: {unit} over the first decision differs first at step {t}, {JOINTS[j]}: recorded "
                       f"{wa[t, j]:+.6f}, now {ga[t, j]:+.6f} (|Δ| {diff[t, j]:.2e} > FIRST_ATOL {FIRST_ATOL:g}); "
                       f"largest |Δ| {diff.max():.2e}\n    recorded {_fmt(wa[t])}\n    now      {_fmt(ga[t])}")
    complete = max_steps >= MAX_STEPS
    if complete:
        for key in ("success", "highest_stage"):
            if want[key] != got[key]:
                out.append(f"{name}: {key} recorded {want[key]}, now {got[key]} (episode ends at step "
                           f"{got['end_step']}, recorded {want['end_step']})")
        if abs(want["end_step"] - got["end_step"]) > STEP_TOL:
            out.append(f"{name}: the episode ends at step {got['end_step']}, recorded {want['end_step']} "
                       f"(|Δ| > STEP_TOL {STEP_TOL})")
    report = {"decisions": len(got["decisions"]), "on_recorded_inputs": equal, "end_step": got["end_step"],
              "success": got["success"], "complete": complete}
    return out, report


def load_record() -> tuple[dict, ArrayStore]:
    return json.loads(RECORD.read_text()), ArrayStore.load(INPUTS)

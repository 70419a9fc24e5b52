"""What an evaluation writes: the aggregates, LeRobot's summary, the provenance, and the atomic JSON
writer (:func:`pact_rl.collectors.evaluate.evaluate` runs the episodes; this module turns its
per-episode records into ``eval_info.json``; the layout is documented there).

*LeRobot's schema.* Beside our own fields, ``eval_info.json`` carries the summary LeRobot's
``lerobot-eval`` writes (``src/lerobot/scripts/lerobot_eval.py``), so that tooling written for
LeRobot reads our files: ``per_episode`` (``episode_ix``, ``sum_reward``, ``max_reward``,
``success``, ``seed``) and ``aggregated`` (``avg_sum_reward``, ``avg_max_reward``, ``pc_success``,
``n_episodes``, ``n_success``, ``pc_success_ci95``, ``eval_s``, ``eval_ep_s``) as ``eval_policy``
returns them, and ``overall`` — the same aggregates plus ``video_paths`` and
``predicted_video_paths`` (always ``[]``: recordings are rerun ``.rrd`` files, under
``episodes[].recording``) — which is what ``lerobot-eval``'s ``eval_policy_all`` writes for the
whole run. Rewards are the env's (``float(success)``: 1 on the step that succeeds); the reward
*stage* is ``episodes[].max_stage``.

*Provenance* (``provenance``): the policy checkpoint (path relative to the working directory, else
to the installed ``pact_rl`` package's parent, else absolute; the sha256 of its ``*.safetensors``
files; the training task it records), the bf16 choice with its reason, the git commit of the
checkout the code runs from (and whether tracked files differ from it), torch and Python versions,
the CPU model and ATen's CPU capability, and the UTC date the run started.
"""

from __future__ import annotations

import collections
import datetime
import hashlib
import json
import math
import os
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np
import torch

from pact_rl.envs.experts.evaluate import wilson_interval

__all__ = ["TERMINATIONS", "PR_ONLY_FIELDS", "percentiles", "summarize", "all_reviews_faulted", "lerobot_summary",
           "config_record", "reviewer_record", "precision_record", "trained_task", "checkpoint_record",
           "weights_sha256", "provenance", "write_json_atomic"]

TERMINATIONS = ("success", "timeout", "retry_exhausted", "exception", "diverged")
# EvalConfig fields that mean something only under Proposal Review: left out of the record otherwise
PR_ONLY_FIELDS = ("reviewer", "reviewer_options", "inputs", "max_resamples", "deadline_s", "privileged", "preflight",
                  "on_exhausted", "hold_steps")
FALLBACKS = ("best", "hold")  # what an exhausted budget may execute instead of aborting (on_exhausted)
_PACKAGE_PARENT = Path(__file__).resolve().parents[1]  # the checkout, or site-packages when installed


# ------------------------------------------------------------------------------ statistics
def percentiles(values) -> dict:
    v = np.asarray(list(values), dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p90": None, "p99": None}
    p50, p90, p99 = np.percentile(v, [50, 90, 99])
    return {"n": int(v.size), "mean": float(v.mean()), "p50": float(p50), "p90": float(p90),
            "p99": float(p99)}


def summarize(episodes: list[dict], *, loop_faults: int = 0) -> dict:
    """Aggregates of per-episode records (see :mod:`pact_rl.collectors.evaluate`)."""
    n = len(episodes)
    successes = sum(bool(e["success"]) for e in episodes)
    decisions = [d for e in episodes for d in e["decisions"]]
    attempts = [a for d in decisions for a in d.get("attempts", [])]
    terms = collections.Counter(e["termination"] for e in episodes)
    approved = [d["k"] for d in decisions if d["k"] > 0 and d.get("fallback") is None]  # fallbacks are not approvals
    fallbacks = collections.Counter(d.get("fallback") for d in decisions)
    reviewed = [a["review_latency_s"] for a in attempts if any(s is not None for s in a["statuses"].values())
                or a["review_latency_s"] > 0]
    lo, hi = wilson_interval(successes, n)
    return {
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n if n else 0.0,
        "wilson_95": [lo, hi],
        "terminations": {t: terms.get(t, 0) for t in TERMINATIONS},
        "retry_exhausted": terms.get("retry_exhausted", 0),
        "exception_terminations": terms.get("exception", 0),
        "technical_faults": sum(d["faults"] for d in decisions) + loop_faults,
        "loop_faults": loop_faults,
        "decisions": len(decisions),
        "mean_approved_horizon": float(np.mean(approved)) if approved else None,
        "proposals_per_decision": float(np.mean([d["proposals"] for d in decisions])) if decisions else None,
        "fallbacks": {k: fallbacks.get(k, 0) for k in FALLBACKS},
        "episodes_with_fallback": sum(any(d.get("fallback") for d in e["decisions"]) for e in episodes),
        "mean_steps": float(np.mean([e["steps"] for e in episodes])) if n else None,
        "latency_s": {
            "proposal": percentiles(a["proposal_latency_s"] for a in attempts),
            "review": percentiles(reviewed),
            "decision": percentiles(d["proposal_latency_s"] + d["review_latency_s"] for d in decisions),
        },
    }


def all_reviews_faulted(info: dict) -> bool:
    """Whether a Proposal Review run reviewed proposals and every one of them faulted (no review
    answered: the reviewer never worked, whatever the success rate says)."""
    if info["config"].get("protocol") != "pr":
        return False
    attempts = [a for e in info["episodes"] for d in e["decisions"] for a in d.get("attempts", [])]
    return bool(attempts) and all(a["exception"] is not None for a in attempts)


def lerobot_summary(episodes: list[dict], *, eval_s: float) -> dict:
    """LeRobot's ``per_episode`` / ``aggregated`` / ``overall`` of our per-episode records (module
    docstring): fields, nesting and units (percent) as ``lerobot-eval`` writes them."""
    n = len(episodes)
    sums = [float(e["sum_reward"]) for e in episodes]
    maxes = [float(e["max_reward"]) for e in episodes]
    n_success = sum(bool(e["success"]) for e in episodes)
    lo, hi = wilson_interval(n_success, n)
    aggregated = {"avg_sum_reward": float(np.mean(sums)), "avg_max_reward": float(np.mean(maxes)),
                  "pc_success": 100.0 * n_success / n, "n_episodes": n, "n_success": n_success,
                  "pc_success_ci95": [100.0 * lo, 100.0 * hi], "eval_s": float(eval_s),
                  "eval_ep_s": float(eval_s) / n}
    per_episode = [{"episode_ix": e["index"], "sum_reward": float(e["sum_reward"]),
                    "max_reward": float(e["max_reward"]), "success": bool(e["success"]), "seed": e["seed"]}
                   for e in episodes]
    return {"per_episode": per_episode, "aggregated": aggregated,
            "overall": {**aggregated, "video_paths": [], "predicted_video_paths": []}}


# ------------------------------------------------------------------------------ records
def config_record(config: dict) -> dict:
    """``eval_info.json``'s ``config``: ``EvalConfig.to_json()`` without the fields that do not apply
    to its protocol (the review settings under Full / Fixed-12 / Fixed-6)."""
    if config.get("protocol") == "pr":
        return dict(config)
    return {k: v for k, v in config.items() if k not in PR_ONLY_FIELDS}


def reviewer_record(cfg, reviewer, facts: bool) -> dict | None:
    """``eval_info.json``'s ``reviewer``: name, class, configuration (no secrets; values JSON
    cannot hold are written as their ``repr``) and whether it is privileged (a privileged
    reviewer class, or any reviewer given the simulator facts)."""
    if reviewer is None:
        return None
    described = reviewer.describe()
    config = described.get("config", {})
    if not isinstance(config, dict):
        raise TypeError(f"reviewer: {type(reviewer).__name__}.config() must return a dict, got "
                        f"{type(config).__name__}")
    config = json.loads(json.dumps(config, default=_config_default))
    return {"name": cfg.reviewer if isinstance(cfg.reviewer, str) else None, "class": described["class"],
            "config": config, "privileged": bool(described["privileged"] or facts)}


def precision_record(proposer) -> dict | None:
    """``eval_info.json``'s ``precision``: the proposer's ``precision`` (a
    ``pact_rl.precision.Bf16Choice``, e.g. ``PactWAMPolicy.precision``) as a dict, or ``None``."""
    choice = getattr(proposer, "precision", None)
    return choice.as_dict() if callable(getattr(choice, "as_dict", None)) else None


# ------------------------------------------------------------------------------ provenance
def trained_task(folder: Path) -> str | None:
    """The task a policy checkpoint was trained on, where it records one: ``dataset.env.task`` of a
    shipped folder's ``record.json`` or of a checkpoint's ``policy.json`` (``None`` when neither
    records it: ``recipes/train_wam.py`` checkpoints name their dataset, not its task)."""
    for name in ("record.json", "policy.json"):
        try:
            meta = json.loads((folder / name).read_text())
        except (OSError, json.JSONDecodeError):
            continue
        env = (meta.get("dataset") or {}).get("env") if isinstance(meta, dict) else None
        if isinstance(env, dict) and isinstance(env.get("task"), str):
            return env["task"]
    return None


def weights_sha256(folder: Path) -> tuple[str, int]:
    """``(hex digest, files)``: sha256 over the policy's ``*.safetensors`` files under ``folder``
    (sorted relative paths, each path then its bytes; a shipped ``reviewer/`` is a separate model
    and left out): the same weights give the same digest wherever the folder lies."""
    h = hashlib.sha256()
    files = sorted(p for p in folder.rglob("*.safetensors")
                   if p.is_file() and p.relative_to(folder).parts[0] != "reviewer")
    for p in files:
        h.update(p.relative_to(folder).as_posix().encode() + b"\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest(), len(files)


def _display_path(path: Path) -> str:
    """``path`` relative to the working directory, else to the package's parent, else absolute."""
    path = path.resolve()
    for base in (Path.cwd().resolve(), _PACKAGE_PARENT):
        if path.is_relative_to(base):
            return path.relative_to(base).as_posix() or "."
    return str(path)


def checkpoint_record(folder: Path | None, *, task: str) -> dict | None:
    """``provenance.checkpoint``: path, shipped name, weights digest, the recorded training task and
    what the task check did (``None`` for proposers without a checkpoint)."""
    if folder is None:
        return None
    from pact_rl import pretrained

    digest, n = weights_sha256(folder)
    recorded = trained_task(folder)
    if recorded is None:
        check = "not checked: the checkpoint records no training task"
    elif recorded == task:
        check = "matches"
    else:
        check = f"mismatch allowed: trained on {recorded}, evaluated on {task}"
    return {"path": _display_path(folder), "shipped": folder.name if pretrained.is_shipped(folder) else None,
            "weights_sha256": digest, "weight_files": n, "task": recorded, "task_check": check}


def _git_record() -> dict | None:
    """``{"commit", "dirty"}`` of the git checkout the package runs from, ``None`` outside one."""
    if not (_PACKAGE_PARENT / ".git").exists():
        return None

    def git(*args) -> str | None:
        try:
            r = subprocess.run(["git", "--no-optional-locks", "-C", str(_PACKAGE_PARENT), *args],
                               capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if not commit:
        return None
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def provenance(*, checkpoint: dict | None, precision: dict | None, started: datetime.datetime) -> dict:
    """``eval_info.json``'s ``provenance`` (module docstring)."""
    import platform

    from pact_rl.precision import cpu_model

    return {"checkpoint": checkpoint, "bf16": precision, "git": _git_record(), "torch": torch.__version__,
            "python": platform.python_version(),
            "cpu": {"model": cpu_model(), "capability": torch.backends.cpu.get_cpu_capability(),
                    "threads": torch.get_num_threads()},
            "date": started.astimezone(datetime.timezone.utc).isoformat(timespec="seconds")}


# ------------------------------------------------------------------------------ writing
_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    """The process umask, read without changing it where Linux says it (``/proc/self/status``);
    elsewhere set and restored at once under a lock."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def write_json_atomic(path: Path, payload: dict) -> None:
    """Write ``payload`` as JSON to ``path`` through a temporary file and ``os.replace``: a reader
    sees the old file or the complete new one, never a partial one. The file gets the mode a plain
    ``open`` would give it (``0o666`` less the umask; ``mkstemp`` alone makes it ``0o600``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            json.dump(payload, f, indent=2, default=_json_default)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _config_default(o):
    """JSON for a reviewer configuration value: numbers and arrays as such, anything else as repr."""
    return _json_default(o) if isinstance(o, (np.generic, np.ndarray, torch.Tensor)) else repr(o)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (np.ndarray, torch.Tensor)):
        return o.tolist()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(f"not JSON serializable: {type(o).__name__}")

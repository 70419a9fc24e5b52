"""Pieces every training recipe shares: typed configs from JSON + ``--set`` overrides, the warm-up +
cosine schedules (:class:`LandingSchedule` lands at the run's end whichever budget ends it), the
EMA of the weights (:class:`EMAConfig`, :func:`make_ema`), the bf16 choice (``train.bf16``: auto/true/false, :mod:`pact_rl.precision`) and
bf16 autocast with the CPU attention-kernel choice, and step checkpoint folders.

The recipes (``recipes/train_codec.py``, ``recipes/train_wam.py``) keep their own config
dataclasses and ``main``; this module holds only what would otherwise be copied between them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from pact_rl.errors import UsageError

__all__ = ["load_config", "config_from_dict", "apply_override", "warmup_cosine", "LandingSchedule", "EMAConfig",
           "ema_decay", "make_ema", "autocast", "resolve_precision",
           "checkpoint_dir",
           "latest_checkpoint", "commit_checkpoint", "RECORD_BASE", "portable_path", "recorded_path",
           "portable_command", "portable_record", "machine_record", "add_budget_arguments"]


# ----------------------------------------------------------------------------------------- records
# Records (run.json, policy.json, a shipped record.json) hold no absolute local path: paths are
# relative to RECORD_BASE — the repository (the checkout this package runs from), else the working
# directory — and the data they name is identified by its fingerprint.
_REPO = Path(__file__).resolve().parents[1]
RECORD_BASE = _REPO if (_REPO / "pyproject.toml").is_file() else None


def _base() -> Path:
    return RECORD_BASE if RECORD_BASE is not None else Path.cwd()


def portable_path(path) -> str | None:
    """``path`` as a record keeps it: relative to :data:`RECORD_BASE` (``../`` steps where it lies
    outside); ``None`` stays ``None``."""
    if path is None:
        return None
    return os.path.relpath(Path(path).resolve(), _base())


def recorded_path(path) -> Path | None:
    """The path a record's :func:`portable_path` names (absolute paths of older records pass through)."""
    return None if path is None else (_base() / path).resolve()


def portable_command(argv: list[str]) -> list[str]:
    """A command line for a record: the interpreter as ``python``, absolute paths made portable."""
    out = []
    for i, a in enumerate(argv):
        if i == 0 and Path(a).name.startswith("python"):
            out.append("python")
        elif os.path.isabs(a):
            out.append(portable_path(a))
        else:
            out.append(a)
    return out


def portable_record(value):
    """A JSON value with every string that is an absolute path made :func:`portable_path` (records
    written before records were portable, e.g. an older run.json, pass through this on export)."""
    if isinstance(value, dict):
        return {k: portable_record(v) for k, v in value.items()}
    if isinstance(value, list):
        return [portable_record(v) for v in value]
    if isinstance(value, str) and os.path.isabs(value):
        return "python" if Path(value).name.startswith("python") else portable_path(value)
    return value


def machine_record() -> dict:
    """What a timing in a record ran on: cores, torch and its threads, the CPU (its model and ATen's
    CPU capability: bf16 is fast only on some CPUs, :mod:`pact_rl.precision`), Python."""
    import platform

    from pact_rl.precision import cpu_model

    return {"cpu_count": os.cpu_count(), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "machine": platform.machine(), "processor": platform.processor() or None,
            "cpu_model": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "python": platform.python_version(), "host": platform.node()}


# ----------------------------------------------------------------------------------------- config
def load_config(path, *, field: str = "--config") -> dict:
    """The JSON object in the config file ``path``. A missing, unreadable or corrupt file, or one
    that does not hold a JSON object, is a ``pact_rl.errors.UsageError`` naming ``field`` and the
    file (for bad JSON also the line and column)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError as e:
        raise UsageError(field, "a JSON config file", f"{path}, which does not exist") from e
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(field, "a readable JSON config file", f"{path} ({getattr(e, 'strerror', None) or e})") from e
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise UsageError(field, "a JSON config file",
                         f"{path}, which is not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from e
    if not isinstance(d, dict):
        raise UsageError(field, "a JSON object of config sections", f"{path}, which holds a JSON {type(d).__name__}")
    return d


def config_from_dict(cls, d: dict, *, where: str | None = None):
    """Build dataclass ``cls`` from nested dict ``d``; unknown fields raise ``UsageError`` naming
    the section (``where``: its dotted key, default the class name) and the known fields; nested
    dataclass fields recurse; list values of tuple-typed defaults become tuples."""
    where = where or cls.__name__
    if not isinstance(d, dict):
        raise TypeError(f"{where}: expected a JSON object, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise UsageError(where, f"fields of {cls.__name__} ({', '.join(sorted(fields))})",
                         f"unknown field{'s' if len(unknown) > 1 else ''} {sorted(unknown)}")
    kw = {}
    for k, v in d.items():
        f = fields[k]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            kw[k] = config_from_dict(type(default), v, where=k if where == cls.__name__ else f"{where}.{k}")
        elif isinstance(default, tuple) and isinstance(v, list):
            kw[k] = tuple(v)
        else:
            kw[k] = v
    return cls(**kw)


def apply_override(d: dict, item: str) -> None:
    """``a.b.c=value`` into the nested dict ``d``; value parsed as JSON, else kept a string. Keys
    must exist, except inside a dict-valued ``*overrides`` / ``*options`` field
    (``codec.overrides.image_size=32``, ``proposer.options.noise=0.05``)."""
    key, sep, raw = item.partition("=")
    if not sep or not key:
        raise UsageError("--set", "KEY=VALUE", repr(item))
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    parts, node = key.split("."), d
    for i, p in enumerate(parts[:-1]):
        if not isinstance(node.get(p), dict):
            sections = sorted(k for k, v in node.items() if isinstance(v, dict))
            raise UsageError(f"--set {key}", f"a config section at {'.'.join(parts[:i + 1])!r} (sections of "
                                             f"{'.'.join(parts[:i]) or 'the config'}: {', '.join(sections) or 'none'})",
                             "a field" if p in node else "no such key")
        node = node[p]
    free = len(parts) > 1 and parts[-2].endswith(("overrides", "options"))
    if parts[-1] not in node and not free:
        section = ".".join(parts[:-1]) or "the config"
        raise UsageError(f"--set {key}", f"a field of {section} ({', '.join(sorted(node))})",
                         f"unknown field {key!r}")
    node[parts[-1]] = value


# --------------------------------------------------------------------------------------- schedule
def warmup_cosine(warmup_steps: int, max_steps: int, min_lr_ratio: float):
    """LR factor of step ``k``: linear warm-up ``(k+1)/warmup`` for ``warmup_steps`` steps, then
    cosine decay from 1 to ``min_lr_ratio`` at ``max_steps`` (for ``torch.optim.lr_scheduler.LambdaLR``)."""
    warm = max(0, int(warmup_steps))

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        t = min(1.0, (step - warm) / max(1, max_steps - warm))
        return min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))

    return factor


class LandingSchedule:
    """Linear warm-up, then cosine decay that reaches ``min_lr_ratio`` of the peak at the run's end,
    whichever budget ends it: ``max_steps`` optimizer steps or ``time_limit_s`` seconds of training.

    Progress is ``max(steps / max_steps, elapsed / time_limit_s)``; the cosine runs over the progress
    left when the warm-up ended, so a time-limited run lands as surely as a step-limited one. The lr
    of update ``k`` (0-based) is set before it: ``peak * (k + 1) / warmup_steps`` during the warm-up,
    and the last update of a step-limited run uses exactly ``peak * min_lr_ratio``. Elapsed time is
    the training loop's (:meth:`start` at the loop's start), summed over resumes: ``state_dict``
    holds the steps, the elapsed seconds and the warm-up's end, so a resumed run continues the same
    curve and the same time budget. :meth:`finished` is the loop's stop test.

    ``clock``: seconds (default ``time.perf_counter``); tests pass a fake one."""

    def __init__(self, optimizer, *, warmup_steps: int, max_steps: int, min_lr_ratio: float,
                 time_limit_s: float | None = None, clock=time.perf_counter):
        if not 0.0 <= min_lr_ratio <= 1.0:
            raise UsageError("optim.min_lr_ratio", "a ratio in [0, 1]", repr(min_lr_ratio))
        if max_steps < 1:
            raise UsageError("train.max_steps", "a positive number of steps", repr(max_steps))
        if time_limit_s is not None and not time_limit_s > 0:
            raise UsageError("train.time_limit_min", "a positive number of minutes, or null", repr(time_limit_s))
        self.optimizer = optimizer
        self.base_lrs = [g.get("initial_lr", g["lr"]) for g in optimizer.param_groups]
        for g, lr in zip(optimizer.param_groups, self.base_lrs):
            g["initial_lr"] = lr
        self.warmup_steps, self.max_steps, self.min_lr_ratio = max(0, int(warmup_steps)), int(max_steps), min_lr_ratio
        self.time_limit_s, self.clock = time_limit_s, clock
        self.steps, self.elapsed_before, self.warm_progress = 0, 0.0, None
        self._t0 = None
        self._apply()

    # -- time and progress
    def start(self) -> None:
        """Start (or restart, after a resume) the clock of this invocation."""
        self._t0 = self.clock()

    def elapsed_s(self) -> float:
        return self.elapsed_before + (0.0 if self._t0 is None else self.clock() - self._t0)

    def progress(self, steps: int | None = None) -> float:
        """Fraction of the run's budget used after ``steps`` updates (default: those done). For an
        update still to come, the time it will have used is estimated at the mean step time so far."""
        steps = self.steps if steps is None else steps
        p = steps / self.max_steps
        if self.time_limit_s:
            elapsed = self.elapsed_s()
            if steps > self.steps and self.steps:
                elapsed += (steps - self.steps) * elapsed / self.steps
            p = max(p, elapsed / self.time_limit_s)
        return min(1.0, p)

    def finished(self) -> bool:
        return self.progress() >= 1.0

    # -- the factor
    def factor(self, k: int) -> float:
        """The lr factor of update ``k`` (0-based), given the time used so far."""
        if k < self.warmup_steps:
            return (k + 1) / self.warmup_steps
        if self.warm_progress is None:
            self.warm_progress = self.progress(self.warmup_steps)
        p = self.progress(k + 1)
        t = 1.0 if self.warm_progress >= 1.0 else min(1.0, max(0.0, (p - self.warm_progress) / (1 - self.warm_progress)))
        return self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))

    def _apply(self) -> None:
        f = self.factor(self.steps)
        for g, lr in zip(self.optimizer.param_groups, self.base_lrs):
            g["lr"] = lr * f
        self._last_lr = [g["lr"] for g in self.optimizer.param_groups]

    def step(self) -> None:
        """After ``optimizer.step()``: count the update and set the lr of the next one."""
        self.steps += 1
        self._apply()

    def get_last_lr(self) -> list[float]:
        """The lr the next update will use (as ``torch.optim.lr_scheduler``)."""
        return list(self._last_lr)

    def state_dict(self) -> dict:
        return {"steps": self.steps, "elapsed_s": self.elapsed_s(), "warm_progress": self.warm_progress,
                "base_lrs": list(self.base_lrs), "_last_lr": list(self._last_lr)}

    def load_state_dict(self, state: dict) -> None:
        self.steps, self.elapsed_before = int(state["steps"]), float(state["elapsed_s"])
        self.warm_progress, self.base_lrs = state["warm_progress"], list(state["base_lrs"])
        self._t0 = None
        # the lr the saved run would have used next (a time-limited lr followed the clock at saving)
        self._last_lr = list(state["_last_lr"])
        for g, base, lr in zip(self.optimizer.param_groups, self.base_lrs, self._last_lr):
            g["initial_lr"], g["lr"] = base, lr


# --------------------------------------------------------------------------------------------- EMA
@dataclass
class EMAConfig:
    """An exponential moving average of the trained weights; checkpoints save it as the policy (what
    is evaluated and shipped) and keep the raw weights for resume.

    ``kind``: ``"warmup"`` (Diffusion Policy's: decay ``1 - n^-power`` after ``n`` updates, capped at
    ``decay``; power 0.75, max 0.9999), ``"constant"`` (``decay`` from the first update, as openpi's
    0.99) or ``"off"`` (the raw weights are the policy)."""

    kind: str = "warmup"
    decay: float = 0.9999
    power: float = 0.75

    def __post_init__(self):
        if self.kind not in ("warmup", "constant", "off"):
            raise UsageError("ema.kind", "warmup, constant or off", repr(self.kind))
        if not 0.0 <= self.decay < 1.0:
            raise UsageError("ema.decay", "a decay in [0, 1)", repr(self.decay))
        if not self.power > 0:
            raise UsageError("ema.power", "a positive power", repr(self.power))


def ema_decay(n_averaged: int, cfg: EMAConfig) -> float:
    """The decay of the update that follows ``n_averaged`` earlier ones (the first one copies)."""
    if n_averaged < 1:
        return 0.0
    if cfg.kind == "constant":
        return cfg.decay
    return min(cfg.decay, 1.0 - float(n_averaged) ** -cfg.power)


def make_ema(module: torch.nn.Module, cfg: EMAConfig):
    """A ``torch.optim.swa_utils.AveragedModel`` of ``module`` with :func:`ema_decay`, or None when
    ``cfg.kind == "off"``. Call ``ema.update_parameters(module)`` after every optimizer step; its
    ``state_dict()`` (the averaged weights and ``n_averaged``) makes a resume exact. Buffers follow
    the module (not averaged)."""
    if cfg.kind == "off":
        return None
    from torch.optim.swa_utils import AveragedModel

    def multi_avg_fn(ema_params, model_params, n_averaged):
        d = ema_decay(int(n_averaged), cfg)
        torch._foreach_lerp_(ema_params, model_params, 1.0 - d)

    ema = AveragedModel(module, multi_avg_fn=multi_avg_fn, use_buffers=False)
    ema.requires_grad_(False)
    return ema


# ---------------------------------------------------------------------------------------- autocast
def autocast(device: str, enabled, sdpa_backend: str = "auto"):
    """bf16 autocast (when ``enabled``) plus the attention-kernel choice.

    ``enabled``: a bool, a resolved ``pact_rl.precision.Bf16Choice``, or a setting
    (``"auto"``/``"true"``/``"false"``) resolved here with :func:`pact_rl.precision.resolve_bf16`;
    the recipes resolve theirs once at start (:func:`resolve_precision`) and pass the bool.

    ``sdpa_backend``: ``"auto"`` = PyTorch's math kernel for steps that record gradients under bf16
    on CPU (the CPU flash-attention backward in bf16 measured several times slower than fp32's, on an
    Intel CPU with AMX),
    PyTorch's default otherwise (incl. inference, where bf16 flash attention is the fastest);
    ``"default"``; ``"math"``."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    if sdpa_backend not in ("auto", "default", "math"):
        raise ValueError(f"sdpa_backend: expected auto, default or math, got {sdpa_backend!r}")
    kind = torch.device(device).type
    if not isinstance(enabled, bool):
        from pact_rl.precision import resolve_bf16

        enabled = resolve_bf16(enabled, device).enabled
    use_math = sdpa_backend == "math" or (sdpa_backend == "auto" and enabled and kind == "cpu"
                                          and torch.is_grad_enabled())
    stack = contextlib.ExitStack()
    if use_math:
        stack.enter_context(sdpa_kernel(SDPBackend.MATH))
    stack.enter_context(torch.autocast(device_type=kind, dtype=torch.bfloat16, enabled=enabled))
    return stack


def resolve_precision(cfg, *, field: str = "train.bf16"):
    """``(cfg, choice)`` for a recipe config with a ``train`` section (``train.bf16``,
    ``train.device``): the :class:`pact_rl.precision.Bf16Choice` of ``train.bf16`` on
    ``train.device``, resolved once, and ``cfg`` with ``train.bf16`` replaced by the resolved bool
    (what the run executes and its records show; ``choice.as_dict()`` keeps what was requested and
    why, run.json's ``"precision"``)."""
    from pact_rl.precision import resolve_bf16

    choice = resolve_bf16(cfg.train.bf16, cfg.train.device, field=field)
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, bf16=choice.enabled)), choice


# ------------------------------------------------------------------------------------ checkpoints
def checkpoint_dir(out: str | Path) -> Path:
    return Path(out) / "checkpoints"


def latest_checkpoint(out: str | Path) -> Path | None:
    """The newest complete ``step-XXXXXXXX`` checkpoint directory under ``<out>/checkpoints``
    (complete = renamed from ``.partial`` and holding ``train_state.pt``), or None."""
    d = checkpoint_dir(out)
    steps = sorted(p for p in d.glob("step-*") if p.is_dir() and not p.name.endswith(".partial")
                   and (p / "train_state.pt").exists()) if d.exists() else []
    return steps[-1] if steps else None


def commit_checkpoint(out: str | Path, step: int, write, keep: int) -> Path:
    """Build ``<out>/checkpoints/step-XXXXXXXX`` atomically: ``write(partial_dir)`` fills a
    ``.partial`` directory which is then renamed; keeps the newest ``keep`` checkpoints."""
    final = checkpoint_dir(out) / f"step-{step:08d}"
    partial = final.with_name(final.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    write(partial)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(partial, final)
    old = sorted(p for p in checkpoint_dir(out).glob("step-*")
                 if p.is_dir() and not p.name.endswith(".partial"))
    for p in old[: max(0, len(old) - max(1, keep))]:
        shutil.rmtree(p, ignore_errors=True)
    return final


def add_budget_arguments(p) -> None:
    """The flags every training recipe shares for its budget and precision: ``--max-steps``
    (``train.max_steps``), ``--time-limit-min`` (``train.time_limit_min``) and ``--bf16
    [auto|true|false]`` / ``--no-bf16`` (``train.bf16``); each ``None`` unless given (the config's value)."""
    from pact_rl.precision import add_bf16_argument

    p.add_argument("--max-steps", type=int, help="optimizer steps in all (train.max_steps)")
    p.add_argument("--time-limit-min", type=float,
                   help="stop after this many minutes of training, with a checkpoint (train.time_limit_min)")
    add_bf16_argument(p, default=None, negative=True,
                      help="train.bf16: auto (bf16 only where the CPU/GPU computes it natively), true, false; "
                           "--bf16 alone = true")

"""Closed-loop evaluation: N episodes per task on fixed seeds, under one execution protocol.

:func:`evaluate` runs ``episodes`` episodes of ``task`` with an executor of
:mod:`pact_rl.collectors.execution` (``"pr"``, ``"full"``, ``"fixed12"``, ``"fixed6"``) over
``workers`` env workers (``ParallelEnv`` when ``workers > 1``), and writes
``<out>/eval_info.json`` (atomically).

*Seeds.* Episode ``i`` runs on env seed ``seed + i`` — the episode ``make_env(task,
seed=seed + i).reset()`` gives, the same one ``pact-rl experts --seed`` runs — whichever worker
runs it and whatever the protocol: comparisons across protocols are matched episode by episode.
A free worker takes the next episode; each worker is reset into its episode through
``env.reset(list_of_kwargs=[{"seed": ...}])``.

*Policy.* The executor runs in this process over the batch of running episodes (a batched world
model samples them together); a worker whose queue is empty stops stepping (TorchRL's partial
steps) and drops out of the policy's batch.

*Faults.* Every technical fault is counted: faulted proposals (review timeouts, transport errors,
invalid answers, proposer exceptions) in each decision's ``faults`` and in ``technical_faults``;
an episode whose last proposal faulted ends with ``termination = "exception"`` and its
``exception`` set. An exception escaping the policy or an env step fails the episodes then
running (``exception`` = ``"<where>: <type>: <message>"``), counts in ``technical_faults`` and
``loop_faults``, and the run goes on (the batched env is rebuilt after an env failure).

*Precision.* ``precision`` is the proposer's bf16 choice (``pact_rl.precision.Bf16Choice``: on or
off, what was requested — ``"auto"`` by default for the ``"policy"`` proposer — and why), ``None``
for proposers without networks (the scripted one).

*Labels.* ``reviewer`` names the reviewer that was used — ``{"name"`` (the registered name, or
``None`` for an object passed in)``, "class", "config"`` (its configuration, without secrets)
``, "privileged"}``, ``None`` for the fixed protocols — and the top-level ``privileged`` is True
when the reviewer read simulator state no deployed reviewer has (the simulator-replay reviewer,
or any reviewer given the simulator facts): such a result is an upper bound, not a deployable one.

*At the door* (before any env, episode or output folder): an ``out`` that is a file, or that
holds an earlier run's ``eval_info.json`` without ``overwrite`` (``pact_rl.errors.OutputExistsError``);
a ``"policy"`` checkpoint whose recorded training task is not ``task`` without
``allow_task_mismatch`` (:class:`TaskMismatch`; a checkpoint that records none is not checked,
and ``provenance`` says so);
under PR with ``preflight``, a reviewer that fails one review request of blank frames
(:class:`~pact_rl.collectors.review.PreflightError`; skipped for reviewers given the simulator
facts, which a blank frame lacks). Each is a ``ValueError``. ``out`` is created when the episodes
start; a run that fails before writing ``eval_info.json`` removes what it created. A PR run in
which every review faulted still writes its results: :func:`all_reviews_faulted` says so (the CLI
then exits 1).

*Progress.* The tqdm bar counts env steps (``episodes × max_steps``; an episode that ends early
fills in the steps it did not need) and shows the episodes done and the running success.

``eval_info.json``::

    {"config": {...} (EvalConfig.to_json(); the review fields only under "pr"),
     "reviewer": {"name", "class", "config", "privileged"} | None,
     "privileged": bool, "precision": {"bf16", "requested", "reason", "device"} | None,
     "seeds": [...], "action_stride": int, "wall_s": ...,
     "aggregate": {"episodes", "successes", "success_rate", "wilson_95": [lo, hi],
                   "terminations": {"success", "timeout", "retry_exhausted", "exception",
                                    "diverged"},
                   "retry_exhausted", "exception_terminations", "technical_faults", "loop_faults",
                   "decisions", "mean_approved_horizon" (mean k over approved decisions, k > 0
                   and no fallback), "proposals_per_decision",
                   "fallbacks": {"best", "hold"} (decisions whose budget ran out and that executed
                   a fallback: on_exhausted), "episodes_with_fallback", "mean_steps",
                   "latency_s": {"proposal": {"n", "mean", "p50", "p90", "p99"}, "review": {...},
                                 "decision": {...}}},
     "episodes": [{"index", "seed", "episode_seed", "instruction", "success", "steps",
                   "max_stage", "sum_reward", "max_reward", "aborted", "diverged", "exception",
                   "termination", "fallbacks": {"best", "hold"}, "recording",
                   "decisions": [Decision.to_json(), ...]}, ...],
     # LeRobot's evaluation summary (pact_rl.collectors.eval_info), beside ours:
     "per_episode": [{"episode_ix", "sum_reward", "max_reward", "success", "seed"}, ...],
     "aggregated": {"avg_sum_reward", "avg_max_reward", "pc_success", "n_episodes", "n_success",
                    "pc_success_ci95", "eval_s", "eval_ep_s"},
     "overall": {... "aggregated" ..., "video_paths": [], "predicted_video_paths": []},
     "provenance": {"checkpoint": {"path", "shipped", "weights_sha256", "weight_files", "task",
                                   "task_check"} | None,
                    "bf16": <precision>, "git": {"commit", "dirty"} | None, "torch", "python",
                    "cpu": {"model", "capability", "threads"}, "date" (UTC, ISO 8601)}}

The aggregation and the JSON writing live in :mod:`pact_rl.collectors.eval_info` (re-exported
here: ``summarize``, ``percentiles``, ``reviewer_record``, ``precision_record``,
``write_json_atomic``).
"""

from __future__ import annotations

import collections
import contextlib
import datetime
import shutil
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import step_mdp

from pact_rl.collectors.eval_info import (FALLBACKS, TERMINATIONS, all_reviews_faulted, checkpoint_record,
                                          config_record, lerobot_summary, percentiles, precision_record, provenance,
                                          reviewer_record, summarize, trained_task, write_json_atomic)
from pact_rl.collectors.execution import make_batched_env, make_executor
from pact_rl.collectors.planner import CHECKPOINTS, ON_EXHAUSTED, PROTOCOLS
from pact_rl.collectors.proposers import PROPOSERS, check_proposer_options, make_proposer
from pact_rl.collectors.review import PreflightError, preflight_reviewer
from pact_rl.envs.base import ACTION_MODES, CAMERAS, INSTRUCTION_SETS, VARIANTS, check_choice
from pact_rl.errors import OutputExistsError, UsageError
from pact_rl.options import check_options, forwards_to

__all__ = ["EvalConfig", "REVIEWERS", "register_reviewer", "make_reviewer", "evaluate",
           "episode_seeds", "reviewer_record", "precision_record", "summarize", "percentiles", "write_json_atomic",
           "all_reviews_faulted", "check_out", "check_task", "policy_checkpoint", "PreflightError",
           "TaskMismatch", "TERMINATIONS"]


# ------------------------------------------------------------------------------ reviewers
# each factory declares the class its **options go to: --reviewer-option keys are checked against it
@forwards_to("pact_rl.modules.reviewers:ReplayReviewer")
def _replay_reviewer(**options):
    from pact_rl.modules.reviewers import ReplayReviewer

    return ReplayReviewer(**options)


@forwards_to("pact_rl.modules.reviewers:VLMReviewer")
def _vlm_reviewer(*, base_url: str | None = None, model: str | None = None,
                  api_key_env: str | None = "OPENAI_API_KEY", **options):
    from pact_rl.modules.reviewers import VLMReviewer

    if not base_url or not model:
        raise ValueError(f"reviewer 'vlm' needs base_url and model (--base-url, --model), got "
                         f"base_url={base_url!r}, model={model!r}")
    return VLMReviewer(base_url, model, api_key_env=api_key_env, **options)


@forwards_to("pact_rl.modules.learned_reviewer:LearnedReviewer")
def _learned_reviewer(*, checkpoint: str | None = None, **options):
    from pact_rl.modules.learned_reviewer import LearnedReviewer

    if not checkpoint:
        raise ValueError("reviewer 'learned' needs checkpoint (--reviewer-option checkpoint=PATH or the name "
                         "of a shipped policy with a reviewer, e.g. tiny-transfer-cube)")
    return LearnedReviewer(checkpoint, **options)


REVIEWERS: dict[str, Callable] = {"replay": _replay_reviewer, "vlm": _vlm_reviewer, "learned": _learned_reviewer}
PRIVILEGED_REVIEWERS = {"replay"}


def register_reviewer(name: str, factory: Callable, *, privileged: bool = False) -> None:
    """Register ``factory(**options) -> Reviewer`` under ``name``; ``privileged`` reviewers get
    the simulator facts (``ReviewRequest.privileged``). Options are checked against the factory's
    signature (:func:`check_reviewer_options`); a factory that passes ``**options`` on declares where
    with :func:`pact_rl.options.forwards_to`, else it accepts any key (nothing to check it against)."""
    if name == "none":
        raise ValueError("reviewer name 'none' is reserved (no reviewer)")
    REVIEWERS[name] = factory
    if privileged:
        PRIVILEGED_REVIEWERS.add(name)


def check_reviewer_options(name: str, options: dict, *, what: str = "reviewer_options",
                           supplied: tuple[str, ...] = ()) -> dict:
    """``options`` of the registered reviewer ``name`` parsed and checked against its factory's
    signature (:func:`pact_rl.options.check_options`); ``what`` starts each message
    (``"--reviewer-option"`` on the command line); ``supplied``: keys the caller sets from its own
    flags (refused as options)."""
    if name not in REVIEWERS:
        raise ValueError(f"reviewer must be one of {sorted(REVIEWERS) + ['none']}, got {name!r}")
    return check_options(REVIEWERS[name], options, what=what, name=f"{name} reviewer", supplied=supplied)


def make_reviewer(name: str, **options):
    """Build the registered reviewer ``name`` from ``options``, parsed and checked first
    (:func:`check_reviewer_options`)."""
    return REVIEWERS[name](**check_reviewer_options(name, options, what="reviewer option"))


# ------------------------------------------------------------------------------ config
@dataclass
class EvalConfig:
    """Everything :func:`evaluate` needs; fields are its keyword arguments (validated here, before
    any env or episode starts).

    ``proposer`` is a registered name (``PROPOSERS``), a proposer module, or a factory called as
    ``factory(task=..., variant=..., cameras=..., image_size=..., action_mode=...,
    instructions=..., max_steps=..., seed=..., **proposer_options)``. ``reviewer`` is a
    registered name (``REVIEWERS``), ``"none"``/``None`` (fixed protocols), or a
    :class:`~pact_rl.collectors.review.Reviewer`. ``privileged``: give the reviewer the simulator
    facts (``None``: exactly for the registered privileged reviewers, i.e. ``"replay"``, and
    reviewer objects whose ``privileged`` attribute is True). For ``"vlm"``,
    ``reviewer_options["timeout_s"]`` defaults to ``deadline_s`` and may not exceed it.
    ``proposer_options`` and ``reviewer_options`` (of a registered reviewer) are parsed and checked
    against the signature of the factory they go to (:mod:`pact_rl.options`: ``"bf16": "no"`` becomes
    ``False``, an unknown key is refused naming the close matches) and kept parsed.

    ``on_exhausted`` (PR): what a decision does when ``1 + max_resamples`` proposals went
    unapproved — ``"abort"`` (default, the paper's rule: the episode ends, ``"retry_exhausted"``),
    ``"best"`` (execute the proposal whose first non-approved checkpoint is latest, up to it; none
    with an A at h = 4: hold) or ``"hold"`` (repeat the last executed command for ``hold_steps``
    policy steps, 4 by default, and re-plan); see :class:`~pact_rl.collectors.planner.ProposalReviewPlanner`.

    ``overwrite``: replace the results of an earlier run in ``out`` (default: refuse, before any
    work, when ``<out>/eval_info.json`` exists). ``preflight`` (PR): send the reviewer one request
    before the first episode and stop with :class:`PreflightError` when it fails. ``allow_task_mismatch``:
    evaluate a ``"policy"`` checkpoint on a task other than the one it records (default: refuse with
    :class:`TaskMismatch`).
    """

    task: str
    protocol: str
    proposer: Any = "scripted"
    proposer_options: dict = field(default_factory=dict)
    reviewer: Any = None
    reviewer_options: dict = field(default_factory=dict)
    episodes: int = 10
    seed: int = 0
    workers: int = 1
    out: str | None = None
    record: bool = False
    max_steps: int = 400
    variant: str = "clean"
    cameras: tuple = ("top",)
    image_size: int = 96
    action_mode: str = "joint"
    instructions: str = "train"
    inputs: str = "previews"
    max_resamples: int = 3
    deadline_s: float = 30.0
    on_exhausted: str = "abort"
    hold_steps: int = 4
    privileged: bool | None = None
    progress: bool = True
    overwrite: bool = False
    preflight: bool = True
    allow_task_mismatch: bool = False

    def __post_init__(self):
        from pact_rl.collectors.review import INPUT_CONDITIONS
        from pact_rl.envs import TASKS

        check_choice("task", self.task, TASKS)
        check_choice("protocol", self.protocol, PROTOCOLS)
        check_choice("variant", self.variant, VARIANTS)
        check_choice("action_mode", self.action_mode, ACTION_MODES)
        check_choice("instructions", self.instructions, INSTRUCTION_SETS)
        check_choice("inputs", self.inputs, INPUT_CONDITIONS)
        self.cameras = (self.cameras,) if isinstance(self.cameras, str) else tuple(self.cameras)
        if not self.cameras:
            raise ValueError("cameras: expected at least one camera (the reviewer and the previews "
                             "need one), got ()")
        for cam in self.cameras:
            check_choice("camera", cam, CAMERAS)
        for name, lo in (("episodes", 1), ("workers", 1), ("max_steps", 1), ("seed", 0),
                         ("image_size", 8), ("max_resamples", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")
        if isinstance(self.deadline_s, bool) or not isinstance(self.deadline_s, (int, float)) \
                or not self.deadline_s > 0:
            raise ValueError(f"deadline_s: expected a positive number of seconds, got {self.deadline_s!r}")
        check_choice("on_exhausted", self.on_exhausted, ON_EXHAUSTED)
        if isinstance(self.hold_steps, bool) or self.hold_steps not in CHECKPOINTS:
            raise ValueError(f"hold_steps: expected one of {list(CHECKPOINTS)} (policy steps), got {self.hold_steps!r}")
        if self.reviewer == "none":
            self.reviewer = None
        if self.protocol == "pr" and self.reviewer is None:
            raise ValueError("reviewer: protocol 'pr' needs a reviewer ('replay', 'vlm', 'learned' or a "
                             "Reviewer), got none")
        if self.protocol != "pr" and self.reviewer is not None:
            raise ValueError(f"reviewer: protocol {self.protocol!r} executes a fixed prefix without "
                             f"review; got reviewer {self.reviewer!r} (use 'none' or protocol 'pr')")
        if isinstance(self.reviewer, str) and self.reviewer not in REVIEWERS:
            raise ValueError(f"reviewer must be one of {sorted(REVIEWERS) + ['none']}, got {self.reviewer!r}")
        if isinstance(self.proposer, str) and self.proposer not in PROPOSERS:
            raise ValueError(f"proposer must be one of {sorted(PROPOSERS)}, got {self.proposer!r}")
        if not isinstance(self.proposer, (str, TensorDictModuleBase)) and not callable(self.proposer):
            raise TypeError(f"proposer: expected a registered name, a proposer module or a factory, "
                            f"got {type(self.proposer).__name__}")
        for name in ("proposer_options", "reviewer_options"):
            if not isinstance(getattr(self, name), dict):
                raise TypeError(f"{name}: expected a dict, got {type(getattr(self, name)).__name__}")
        # options parsed against the factory they go to (pact_rl.options): a misspelled key or a
        # misread value fails here, and the record keeps the parsed values ("bf16": false)
        if not isinstance(self.proposer, TensorDictModuleBase):
            self.proposer_options = check_proposer_options(self.proposer, self.proposer_options)
        if isinstance(self.reviewer, str):
            self.reviewer_options = check_reviewer_options(self.reviewer, self.reviewer_options)
        timeout_s = self.reviewer_options.get("timeout_s")
        if self.reviewer == "vlm" and timeout_s is not None and not (
                isinstance(timeout_s, (int, float)) and not isinstance(timeout_s, bool)
                and 0 < timeout_s <= self.deadline_s):
            raise ValueError(f"reviewer_options.timeout_s: expected a positive number of seconds no larger "
                             f"than deadline_s ({self.deadline_s:g}), got {timeout_s!r}")
        for name in ("overwrite", "preflight", "allow_task_mismatch"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name}: expected True or False, got {getattr(self, name)!r}")

    @property
    def env_config(self) -> dict:
        return dict(task=self.task, variant=self.variant, cameras=self.cameras,
                    image_size=self.image_size, action_mode=self.action_mode,
                    instructions=self.instructions, max_steps=self.max_steps)

    def to_json(self) -> dict:
        """The config as JSON (objects passed as proposer / reviewer appear as their type name)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("proposer", "reviewer") and not (v is None or isinstance(v, str)):
                v = getattr(v, "__name__", type(v).__name__)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """Env seeds of the episodes: episode ``i`` runs on ``seed + i`` (every protocol alike)."""
    return [seed + i for i in range(episodes)]


# ------------------------------------------------------------------------------ at the door
class TaskMismatch(UsageError):
    """The policy checkpoint records a training task other than the evaluated one."""


def check_out(out: Path, *, overwrite: bool) -> None:
    """Refuse (``OutputExistsError``, before anything runs) an ``out`` that is a file, or that holds
    an earlier run's ``eval_info.json`` unless ``overwrite``."""
    if out.exists() and not out.is_dir():
        raise OutputExistsError("out", "a directory for eval_info.json", f"{out}, which is a file")
    if (out / "eval_info.json").exists() and not overwrite:
        raise OutputExistsError("out", "a folder without an earlier evaluation (--overwrite replaces it)",
                                f"{out}, which holds eval_info.json")


def policy_checkpoint(proposer, proposer_options: dict) -> Path | None:
    """The checkpoint folder of the registered ``"policy"`` proposer (``checkpoint``: a path or a
    shipped name, as it resolves them), ``None`` for any other proposer."""
    if proposer != "policy" or proposer_options.get("checkpoint") is None:
        return None
    from pact_rl import pretrained

    return pretrained.resolve(proposer_options["checkpoint"]).resolve()


def check_task(task: str, checkpoint: Path | None, *, allow: bool = False) -> str | None:
    """The training task ``checkpoint`` records (``None`` without a checkpoint or a record); raises
    :class:`TaskMismatch`, naming both tasks, when it differs from ``task`` unless ``allow``."""
    recorded = None if checkpoint is None else trained_task(checkpoint)
    if recorded is not None and recorded != task and not allow:
        raise TaskMismatch("task", f"{recorded!r}, the task the policy {checkpoint.name} was trained on "
                                   f"(--allow-task-mismatch evaluates it anyway)", repr(task))
    return recorded


@contextlib.contextmanager
def _output_dir(out: Path | None):
    """Create ``out`` for the run; if the run fails, remove what it created (``out`` and the parents
    it had to make, or ``out/recordings``), never anything that existed before."""
    if out is None:
        yield
        return
    created = next((p for p in reversed((out, *out.parents)) if not p.exists()), None)
    recordings = out / "recordings"
    new_recordings = not recordings.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        yield
    except BaseException:
        if created is not None:
            shutil.rmtree(created, ignore_errors=True)
        elif new_recordings:
            shutil.rmtree(recordings, ignore_errors=True)
        raise


# ------------------------------------------------------------------------------ episodes
class _Episode:
    """Book-keeping of one running episode."""

    def __init__(self, index: int, seed: int, recorder=None):
        self.index, self.seed = index, seed
        self.episode_seed = None
        self.instruction = None
        self.steps = 0
        self.max_stage = 0
        self.sum_reward = 0.0  # the env's reward (LeRobot's per_episode sum_reward / max_reward)
        self.max_reward = 0.0
        self.decisions: list[dict] = []
        self.recorder = recorder
        self.recording = None

    def finish(self, *, success: bool, aborted: bool, diverged: bool, truncated: bool,
               exception: str | None) -> dict:
        if exception is not None:
            termination = "exception"
        elif success:
            termination = "success"
        elif aborted:
            termination = "retry_exhausted"
        elif diverged:
            termination = "diverged"
        else:
            termination = "timeout" if truncated else "diverged"
        fallbacks = collections.Counter(d.get("fallback") for d in self.decisions)
        return dict(index=self.index, seed=self.seed, episode_seed=self.episode_seed,
                    instruction=self.instruction, success=bool(success) and exception is None,
                    steps=self.steps, max_stage=self.max_stage, sum_reward=self.sum_reward,
                    max_reward=self.max_reward, aborted=bool(aborted),
                    diverged=bool(diverged), exception=exception, termination=termination,
                    fallbacks={k: fallbacks.get(k, 0) for k in FALLBACKS},
                    recording=self.recording, decisions=self.decisions)


def _build_proposer(cfg: EvalConfig):
    if isinstance(cfg.proposer, TensorDictModuleBase):
        return cfg.proposer
    opts = {"seed": cfg.seed, **cfg.proposer_options}
    if cfg.proposer == "policy" and "previews" not in opts:
        # the fixed-prefix protocols read the previews only for recordings: skip their decoding
        # (~10% of the main process in a Full evaluation; the chunks are the same)
        opts["previews"] = cfg.protocol == "pr" or bool(cfg.record)
    if isinstance(cfg.proposer, str):
        return make_proposer(cfg.proposer, **cfg.env_config, **opts)
    proposer = cfg.proposer(**cfg.env_config, **opts)
    if not isinstance(proposer, TensorDictModuleBase):
        raise TypeError(f"proposer factory returned {type(proposer).__name__}, expected a "
                        "TensorDictModuleBase")
    return proposer


def _build_reviewer(cfg: EvalConfig):
    """``(reviewer, facts)``: the reviewer, and whether it gets the simulator facts."""
    from pact_rl.collectors.review import Reviewer

    if cfg.reviewer is None:
        return None, False
    if isinstance(cfg.reviewer, str):
        options = dict(cfg.reviewer_options)
        if cfg.reviewer == "vlm":  # its socket timeout never exceeds the review deadline
            options.setdefault("timeout_s", cfg.deadline_s)
        reviewer = make_reviewer(cfg.reviewer, **options)
        facts = cfg.reviewer in PRIVILEGED_REVIEWERS
    else:
        reviewer = cfg.reviewer
        facts = bool(getattr(reviewer, "privileged", False))
    if not isinstance(reviewer, Reviewer):
        raise TypeError(f"reviewer: expected a pact_rl.collectors.review.Reviewer, got "
                        f"{type(reviewer).__name__}")
    check = getattr(reviewer, "check_inputs", None)  # a reviewer that knows what it can read says so now
    if callable(check):
        try:
            check(cfg.cameras, cfg.image_size)
        except ValueError:
            if isinstance(cfg.reviewer, str):
                reviewer.close()
            raise
    return reviewer, facts if cfg.privileged is None else bool(cfg.privileged)


def evaluate(config: EvalConfig | None = None, /, **kwargs) -> dict:
    """Evaluate one protocol on ``episodes`` fixed-seed episodes; returns the ``eval_info`` dict
    (also written to ``<out>/eval_info.json`` when ``out`` is set).

    Call as ``evaluate(EvalConfig(...))`` or ``evaluate(task=..., protocol=..., ...)`` with the
    fields of :class:`EvalConfig`: ``task``, ``protocol`` (``"pr"|"full"|"fixed12"|"fixed6"``),
    ``proposer`` (+ ``proposer_options``), ``reviewer`` (+ ``reviewer_options``), ``episodes``,
    ``seed``, ``workers``, ``out``, ``record`` (one rerun ``.rrd`` per episode under
    ``<out>/recordings/``), ``max_steps``, env options (``variant``, ``cameras``, ``image_size``,
    ``action_mode``, ``instructions``), PR options (``inputs``, ``max_resamples``,
    ``deadline_s``, ``on_exhausted``, ``hold_steps``, ``privileged``, ``preflight``), ``progress``
    (a tqdm bar), ``overwrite`` and
    ``allow_task_mismatch`` (the module docstring's *At the door*).

    Examples:
        >>> info = evaluate(task="transfer_cube", protocol="fixed12", episodes=2, max_steps=24,
        ...                 image_size=48, proposer_options={"noise": 0.02}, out="runs/eval")
        >>> info["seeds"], sorted(info["episodes"][0])[:4]   # 24 steps: 2 decisions of 12 per episode
        ([0, 1], ['aborted', 'decisions', 'diverged', 'episode_seed'])
    """
    if config is None:
        config = EvalConfig(**kwargs)
    elif kwargs:
        raise TypeError("evaluate: pass an EvalConfig or keyword arguments, not both")
    cfg = config
    started = datetime.datetime.now(datetime.timezone.utc)
    if cfg.record and cfg.out is None:
        raise ValueError("record: recordings are written under out; got record=True with out=None")
    out = None if cfg.out is None else Path(cfg.out)
    if out is not None:
        check_out(out, overwrite=cfg.overwrite)
    checkpoint = policy_checkpoint(cfg.proposer, cfg.proposer_options)
    check_task(cfg.task, checkpoint, allow=cfg.allow_task_mismatch)
    reviewer, facts = _build_reviewer(cfg)
    proposer = None
    try:
        record = reviewer_record(cfg, reviewer, facts)  # before any episode: a bad reviewer fails here
        if reviewer is not None and cfg.preflight and not facts:  # a blank frame has no simulator facts
            preflight_reviewer(reviewer, cameras=cfg.cameras, image_size=cfg.image_size, inputs=cfg.inputs,
                               instruction=cfg.task.replace("_", " "), deadline_s=cfg.deadline_s)
        proposer = _build_proposer(cfg)
        with _output_dir(out):
            return _run(cfg, proposer, reviewer, facts, record, out,
                        checkpoint=checkpoint_record(checkpoint, task=cfg.task), started=started)
    finally:  # close what was built here; objects passed in belong to the caller
        if reviewer is not None and isinstance(cfg.reviewer, str):
            reviewer.close()
        close = getattr(proposer, "close", None)
        if callable(close) and not isinstance(cfg.proposer, TensorDictModuleBase):
            close()


def _run(cfg: EvalConfig, proposer, reviewer, privileged: bool, record: dict | None, out: Path | None, *,
         checkpoint: dict | None, started: datetime.datetime) -> dict:
    from tqdm import tqdm

    action_dim = 14 if cfg.action_mode == "joint" else 16
    priv = dict(task=cfg.task, variant=cfg.variant, action_mode=cfg.action_mode,
                instructions=cfg.instructions) if privileged else None
    executor = make_executor(proposer, cfg.protocol, action_dim=action_dim, reviewer=reviewer,
                             cameras=cfg.cameras, inputs=cfg.inputs, max_resamples=cfg.max_resamples,
                             deadline_s=cfg.deadline_s, privileged=priv, keep_previews=cfg.record,
                             **(dict(on_exhausted=cfg.on_exhausted, hold_steps=cfg.hold_steps)
                                if cfg.protocol == "pr" else {}))
    planner = executor.actor
    seeds = episode_seeds(cfg.seed, cfg.episodes)
    n_workers = min(cfg.workers, cfg.episodes)
    env_kwargs = {k: v for k, v in cfg.env_config.items() if k != "task"}

    history = getattr(proposer, "history_spec", None)  # (cameras, N, S) for world-model proposers
    if history is not None:
        env_kwargs["history"] = history
    env_kwargs["action_stride"] = planner.action_stride  # the proposer's, from its checkpoint

    def build_env():
        return make_batched_env(cfg.task, n_workers, parallel=n_workers > 1, **env_kwargs)

    queue = collections.deque(range(cfg.episodes))
    running: list[_Episode | None] = [None] * n_workers
    results: dict[int, dict] = {}
    loop_faults = 0
    t_start = time.perf_counter()
    # the bar counts env steps (an episode that ends early fills in its remaining steps), so it moves
    # between episodes too; its postfix is the running success
    bar = tqdm(total=cfg.episodes * cfg.max_steps, desc=f"{cfg.task}/{cfg.protocol}", unit="step",
               disable=not cfg.progress)
    bar.set_postfix_str(f"episodes 0/{cfg.episodes}", refresh=False)

    def start(w: int) -> dict:
        if queue:
            i = queue.popleft()
            rec = None
            if cfg.record:
                from pact_rl.collectors.eval_recording import EvalEpisodeRecorder

                rec = EvalEpisodeRecorder(cameras=cfg.cameras, action_dim=action_dim,
                                          action_stride=planner.action_stride,
                                          title=f"{cfg.task} / {cfg.protocol} / episode {i} / "
                                                f"seed {seeds[i]}")
            running[w] = _Episode(i, seeds[i], rec)
            return {"seed": seeds[i]}
        running[w] = None
        return {}

    def finish(w: int, **kw) -> None:
        ep = running[w]
        if ep.recorder is not None:
            path = out / "recordings" / f"episode_{ep.index:04d}_seed{ep.seed}.rrd"
            ep.recording = str(path.relative_to(out))
            ep.recorder.write_rrd(path)
        results[ep.index] = ep.finish(**kw)
        running[w] = None
        bar.update(max(cfg.max_steps - ep.steps, 0))
        done = [r["success"] for r in results.values()]
        bar.set_postfix_str(f"episodes {len(done)}/{cfg.episodes}, success {sum(done)}/{len(done)}")

    def observe(w: int, row, *, initial: bool) -> None:
        ep = running[w]
        if initial:
            ep.episode_seed = int(row["episode_seed"].item())
            ep.instruction = str(row["language_instruction"])
        ep.max_stage = max(ep.max_stage, int(row["stage"].item()))
        if ep.recorder is not None:
            ep.recorder.add_frame(ep.steps, {c: row["observation", "image", c].numpy() for c in cfg.cameras})

    def fail_running(where: str, err: Exception) -> None:
        for w, ep in enumerate(running):
            if ep is not None:
                finish(w, success=False, aborted=False, diverged=False, truncated=False,
                       exception=f"{where}: {type(err).__name__}: {err}")

    env = build_env()
    try:
        td = env.reset(list_of_kwargs=[start(w) for w in range(n_workers)])
        for w in range(n_workers):
            if running[w] is not None:
                observe(w, td[w], initial=True)
        while any(ep is not None for ep in running):
            active = torch.tensor([ep is not None for ep in running])
            idx = active.nonzero().squeeze(-1)
            try:
                if bool(active.all()):
                    executor(td)
                else:
                    sub = td[idx]
                    executor(sub)
                    td[idx] = sub
            except Exception as err:  # noqa: BLE001 - count it, fail these episodes, go on
                loop_faults += 1
                fail_running("policy", err)
                td = env.reset(list_of_kwargs=[start(w) for w in range(n_workers)])
                for w in range(n_workers):
                    if running[w] is not None:
                        observe(w, td[w], initial=True)
                continue
            for w in idx.tolist():  # new decisions: hand their records over from the planner log
                ep = running[w]
                if int(td["counter"][w]) == 1:
                    d = planner.log.pop(int(td["pr", "decision"][w]))
                    if d is not None:
                        ep.decisions.append(d.to_json())
                        if ep.recorder is not None:
                            ep.recorder.add_decision(ep.steps, d)
            if not bool(active.all()):
                td.set("_step", active)
            try:
                td = env.step(td)
            except Exception as err:  # noqa: BLE001 - a worker died: rebuild the env
                loop_faults += 1
                fail_running("env step", err)
                try:
                    env.close(raise_if_closed=False)
                except Exception:  # noqa: BLE001 - the env is being replaced anyway
                    pass
                env = build_env()
                td = env.reset(list_of_kwargs=[start(w) for w in range(n_workers)])
                for w in range(n_workers):
                    if running[w] is not None:
                        observe(w, td[w], initial=True)
                continue
            nxt = td["next"]
            resets = torch.zeros(n_workers, dtype=torch.bool)
            kwargs = [{} for _ in range(n_workers)]
            for w in idx.tolist():
                ep, row = running[w], nxt[w]
                aborted = bool(row["aborted"].item())
                if not aborted:
                    if ep.recorder is not None:
                        ep.recorder.add_action(ep.steps, td["action"][w].numpy())
                    ep.steps += 1
                    reward = float(row["reward"].item())
                    ep.sum_reward += reward
                    ep.max_reward = max(ep.max_reward, reward)
                    bar.update(1)
                    observe(w, row, initial=False)
                if ep.recorder is not None:
                    ep.recorder.add_flags(ep.steps, bool(row["success"].item()), aborted)
                if bool(row["done"].item()):
                    last = ep.decisions[-1] if ep.decisions else None
                    exception = last["exception"] if aborted and last is not None else None
                    finish(w, success=bool(row["success"].item()), aborted=aborted,
                           diverged=bool(row["diverged"].item()),
                           truncated=bool(row["truncated"].item()), exception=exception)
                    kwargs[w] = start(w)
                    resets[w] = running[w] is not None
            td = step_mdp(td, keep_other=True, exclude_action=False)
            td.pop("_step", None)
            if resets.any():
                td.set("_reset", resets.unsqueeze(-1))
                td_reset = env.reset(td, select_reset_only=True, list_of_kwargs=kwargs)
                td = td_reset
                for w in resets.nonzero().squeeze(-1).tolist():
                    observe(w, td[w], initial=True)
    finally:
        bar.close()
        env.close(raise_if_closed=False)
        planner.close()

    episodes = [results[i] for i in range(cfg.episodes)]
    wall_s = time.perf_counter() - t_start
    precision = precision_record(proposer)
    info = {"config": config_record(cfg.to_json()), "reviewer": record,
            "privileged": bool(record is not None and record["privileged"]), "precision": precision,
            "seeds": seeds, "action_stride": planner.action_stride, "wall_s": wall_s,
            "aggregate": summarize(episodes, loop_faults=loop_faults), "episodes": episodes,
            **lerobot_summary(episodes, eval_s=wall_s),
            "provenance": provenance(checkpoint=checkpoint, precision=precision, started=started)}
    if out is not None:
        write_json_atomic(out / "eval_info.json", info)
    return info

"""Reviewer-input diagnostics of Proposal Review (paper Table "Proposal review", part (a)).

Saved-proposal format (one directory, one file per proposal, ``proposal_<name>.npz``, written by
:func:`save_proposal`, read by :func:`load_proposals`; no pickles):

* ``meta``: a JSON string — ``format`` (= ``FORMAT_VERSION``), ``instruction``, ``cameras`` (the
  fixed camera order), the privileged scalars (``task``, ``variant``, ``action_mode``,
  ``instructions``, ``episode_seed``, ``step``) and ``labels``: ``{"4": {"status", "blocked",
  "reason"}, ...}``, the replay label of each prefix h ∈ P;
* ``current__<cam>``: uint8 ``[3, H, W]``; ``previews__<cam>``: uint8 ``[16, 3, H, W]`` (frame
  h − 1 is checkpoint h);
* ``sim_state``: float64 ``[n]``; ``actions``: float64 ``[16, d_a]`` (the proposed chunk);
* optionally in ``meta``: ``source``, a JSON object saying where the proposal came from (written by
  :func:`pact_rl.collectors.harvest.harvest_proposals`: proposer, checkpoint, env seed, decision,
  whether the previews are ``"decoded"`` forecasts or ``"simulator"`` renders, the episode's outcome).

A prefix is *qualified* when its label is A and *failed* when it is R or U (an unknown label is not
vouched for, so it is not qualified: every prefix is one or the other, as in the paper's 2,000 failed
+ 17,940 qualified = 4 × 4,985).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pact_rl.collectors.controller import CHECKPOINTS, STATUSES
from pact_rl.collectors.review import INPUT_CONDITIONS, ReviewAnswer, Reviewer, review_proposal

__all__ = [
    "FORMAT_VERSION",
    "ProposalFiles",
    "SavedProposal",
    "add_diagnose_review_parser",
    "cmd_diagnose_review",
    "diagnose_review",
    "load_proposals",
    "make_expert_proposals",
    "proposal_paths",
    "read_proposal",
    "save_proposal",
]

FORMAT_VERSION = 1
_SCALARS = ("task", "variant", "action_mode", "instructions", "episode_seed", "step")


@dataclass
class SavedProposal:
    """One saved proposal: what the reviewers see, the privileged facts, and its replay labels.

    ``current``: camera -> uint8 ``[3, H, W]``; ``previews``: camera -> uint8 ``[16, 3, H, W]``;
    ``privileged``: as :class:`pact_rl.collectors.review.ReviewRequest` (``sim_state`` float64,
    ``actions`` float64 ``[16, d_a]``); ``labels``: ``{h: ReviewAnswer}`` for every h ∈ P.
    """

    instruction: str
    current: dict[str, np.ndarray]
    previews: dict[str, np.ndarray]
    privileged: dict
    labels: dict[int, ReviewAnswer]
    path: Path | None = None
    source: dict = field(default_factory=dict)

    def qualified(self, h: int) -> bool:
        return self.labels[h].status == "A"


def _check_labels(labels) -> dict[int, ReviewAnswer]:
    if not isinstance(labels, dict) or set(labels) != set(CHECKPOINTS):
        got = sorted(labels) if isinstance(labels, dict) else type(labels).__name__
        raise ValueError(f"labels: expected {{h: ReviewAnswer}} for h in {list(CHECKPOINTS)}, got {got}")
    for h, a in labels.items():
        if not isinstance(a, ReviewAnswer) or a.status not in STATUSES:
            raise ValueError(f"labels[{h}]: expected a ReviewAnswer with status in {list(STATUSES)}, got {a!r}")
    return {h: labels[h] for h in CHECKPOINTS}


def save_proposal(directory, *, instruction: str, current: dict[str, np.ndarray],
                  previews: dict[str, np.ndarray], privileged: dict, labels: dict[int, ReviewAnswer],
                  name: str, source: dict | None = None) -> Path:
    """Write one proposal as ``<directory>/proposal_<name>.npz``; returns the path.

    Shapes are checked (see the module docstring); ``privileged`` needs ``task``, ``variant``,
    ``action_mode``, ``episode_seed``, ``step``, ``sim_state`` and ``actions`` [16, d_a]
    (``instructions`` defaults to ``"train"``). ``source``: an optional JSON object kept in
    ``meta["source"]`` (where the proposal came from).
    """
    from pact_rl.collectors.review import build_requests

    build_requests(instruction=instruction, current=current, previews=previews)  # validates frames
    labels = _check_labels(labels)
    missing = [k for k in (*_SCALARS, "sim_state", "actions") if k not in privileged and k != "instructions"]
    if missing:
        raise ValueError(f"privileged: missing keys {missing}")
    actions = np.asarray(privileged["actions"], dtype=np.float64)
    stride = privileged.get("action_stride", 1)
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"privileged['action_stride']: expected an int >= 1, got {stride!r}")
    if actions.ndim != 2 or actions.shape[0] != CHECKPOINTS[-1] * stride:
        raise ValueError(f"privileged['actions']: expected the env-rate commands [16 * action_stride = "
                         f"{CHECKPOINTS[-1] * stride}, d_a], got shape {list(actions.shape)}")
    if not isinstance(name, str) or not name or "/" in name:
        raise ValueError(f"name: expected a non-empty file-name stem, got {name!r}")
    meta = dict(format=FORMAT_VERSION, instruction=instruction, cameras=list(current),
                labels={str(h): dict(status=a.status, blocked=None if a.blocked is None else int(a.blocked),
                                     reason=a.reason) for h, a in labels.items()})
    if source is not None:
        if not isinstance(source, dict):
            raise TypeError(f"source: expected a JSON object (dict) or None, got {type(source).__name__}")
        meta["source"] = json.loads(json.dumps(source))
    for k in _SCALARS:
        v = privileged.get(k, "train" if k == "instructions" else None)
        meta[k] = int(np.asarray(v).reshape(())) if k in ("episode_seed", "step") else str(v)
    meta["action_stride"] = int(stride)
    arrays = {"meta": np.array(json.dumps(meta)),
              "sim_state": np.asarray(privileged["sim_state"], dtype=np.float64).reshape(-1),
              "actions": actions}
    for cam in current:
        arrays[f"current__{cam}"] = current[cam]
        arrays[f"previews__{cam}"] = previews[cam]
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"proposal_{name}.npz"
    np.savez_compressed(path, **arrays)
    return path


def proposal_paths(directory) -> list[Path]:
    """The ``proposal_*.npz`` files of ``directory`` in name order (at least one)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"proposals directory: {directory} does not exist or is not a directory")
    paths = sorted(directory.glob("proposal_*.npz"))
    if not paths:
        raise FileNotFoundError(f"proposals directory: no proposal_*.npz files in {directory}")
    return paths


def read_proposal(path) -> SavedProposal:
    """One file written by :func:`save_proposal`."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta.get("format") != FORMAT_VERSION:
            raise ValueError(f"{path}: format {meta.get('format')!r}, expected {FORMAT_VERSION}")
        cams = meta["cameras"]
        privileged = {k: meta[k] for k in _SCALARS}
        privileged["action_stride"] = int(meta.get("action_stride", 1))  # files before it: env rate
        privileged["sim_state"] = z["sim_state"]
        privileged["actions"] = z["actions"]
        labels = {int(h): ReviewAnswer(a["status"], a["blocked"], a["reason"]) for h, a in meta["labels"].items()}
        return SavedProposal(meta["instruction"], {c: z[f"current__{c}"] for c in cams},
                             {c: z[f"previews__{c}"] for c in cams}, privileged,
                             _check_labels(labels), path, meta.get("source", {}))


class ProposalFiles:
    """The proposals of a directory, read one at a time as they are iterated (none held).

    ``len()`` is the number of files; each iteration reads them again in name order. What
    :func:`diagnose_review` streams: 1,804 proposals at 224 px are ~900 MB in memory at once."""

    def __init__(self, directory):
        self.paths = proposal_paths(directory)

    def __len__(self) -> int:
        return len(self.paths)

    def __iter__(self):
        return (read_proposal(p) for p in self.paths)


def load_proposals(directory) -> list[SavedProposal]:
    """All ``proposal_*.npz`` of ``directory`` in name order, in memory (see :class:`ProposalFiles`
    to read them one at a time)."""
    return list(ProposalFiles(directory))


def diagnose_review(proposals, reviewer: Reviewer, conditions=INPUT_CONDITIONS, *, deadline_s: float = 30.0,
                    progress=None) -> dict:
    """FA and FR of ``reviewer`` + the controller under each reviewer-input condition.

    The paper's definition (§IV, Proposal review): "FA/FR evaluate the four reviews and controller
    jointly: across all h ∈ P, FA divides failed prefixes with k ≥ h by all failed prefixes, and FR
    divides qualified prefixes with k < h by all qualified prefixes. Unknown remains included
    through k; offline candidates are never resampled." So each proposal is reviewed once per
    condition (four requests, :func:`review_proposal`), gives one k, and each of its four prefixes
    (p, h) counts once:

        FA = #{(p, h): label(p, h) failed,    k_p ≥ h} / #{(p, h): label(p, h) failed}
        FR = #{(p, h): label(p, h) qualified, k_p < h} / #{(p, h): label(p, h) qualified}

    As in the paper, the rates are computed on the *common valid set*: the proposals whose review had
    no technical exception under any condition (all conditions share actions, states and labels).

    Args:
        proposals: an iterable of :class:`SavedProposal`, read once in order: a
            :class:`ProposalFiles` (one file in memory at a time), a generator, or a list
            (:func:`load_proposals`).
        reviewer: any :class:`Reviewer`, or a mapping ``{condition: Reviewer}`` (one reviewer per
            input condition, e.g. learned reviewers each trained on its input); privileged facts
            are passed along (the replay reviewer needs them, others ignore them).
        conditions: a subset of ``("previews", "current_only", "copied_current")``.
        deadline_s: the deadline of each request, as :func:`review_proposal`.
        progress: optional callable ``(done, total)`` (``total`` is ``None`` when ``proposals`` has
            no length).

    Returns:
        ``{"conditions": {cond: {"FA", "FR" (fractions in [0, 1], None when the denominator is 0),
        "false_approvals", "failed_prefixes", "false_rejections", "qualified_prefixes",
        "mean_k" (over the common valid set), "exceptions" (proposals with a technical exception),
        "fault_kinds" ({kind: requests}), "proposals"}}, "proposals", "common_valid",
        "failed_prefixes", "qualified_prefixes", "records": [{"path", cond: {"k", "exception"}}]}``.
    """
    conditions = tuple(conditions)
    if not conditions:
        raise ValueError("conditions: expected at least one of " + str(list(INPUT_CONDITIONS)))
    for c in conditions:
        if c not in INPUT_CONDITIONS:
            raise ValueError(f"conditions: expected entries of {list(INPUT_CONDITIONS)}, got {c!r}")
    if isinstance(reviewer, dict):
        missing = [c for c in conditions if c not in reviewer]
        if missing:
            raise ValueError(f"reviewer: the mapping has no reviewer for conditions {missing}")
        per_condition = {c: reviewer[c] for c in conditions}
    else:
        per_condition = {c: reviewer for c in conditions}
    # Streamed: each proposal is reviewed under every condition, then only its labels, path and
    # reviews are kept (not its frames), so a ProposalFiles or a generator is read one at a time.
    total = len(proposals) * len(conditions) if hasattr(proposals, "__len__") else None
    reviews: dict[str, list] = {c: [] for c in conditions}
    qualified_at: list[dict[int, bool]] = []  # per proposal: h -> label is A
    paths: list = []
    for i, p in enumerate(proposals):
        for j, c in enumerate(conditions):
            reviews[c].append(review_proposal(per_condition[c], instruction=p.instruction, current=p.current,
                                              previews=p.previews, inputs=c, privileged=p.privileged,
                                              deadline_s=deadline_s))
            if progress is not None:
                progress(i * len(conditions) + j + 1, total)
        qualified_at.append({h: p.qualified(h) for h in CHECKPOINTS})
        paths.append(p.path)
    n = len(qualified_at)
    if not n:
        raise ValueError("proposals: expected at least one saved proposal, got none")
    valid = [i for i in range(n) if all(reviews[c][i].exception is None for c in conditions)]
    failed = sum(not qualified_at[i][h] for i in valid for h in CHECKPOINTS)
    qualified = len(valid) * len(CHECKPOINTS) - failed
    out: dict = {"proposals": n, "common_valid": len(valid), "failed_prefixes": failed,
                 "qualified_prefixes": qualified, "conditions": {}}
    for c in conditions:
        fa = sum(1 for i in valid for h in CHECKPOINTS if not qualified_at[i][h] and reviews[c][i].k >= h)
        fr = sum(1 for i in valid for h in CHECKPOINTS if qualified_at[i][h] and reviews[c][i].k < h)
        kinds: dict[str, int] = {}
        for r in reviews[c]:
            for kind in r.faults.values():
                kinds[kind] = kinds.get(kind, 0) + 1
        out["conditions"][c] = {
            "FA": fa / failed if failed else None, "FR": fr / qualified if qualified else None,
            "false_approvals": fa, "failed_prefixes": failed, "false_rejections": fr,
            "qualified_prefixes": qualified,
            "mean_k": float(np.mean([reviews[c][i].k for i in valid])) if valid else None,
            "exceptions": sum(r.exception is not None for r in reviews[c]), "fault_kinds": kinds,
            "proposals": n}
    out["records"] = [{"path": None if path is None else str(path),
                       **{c: {"k": reviews[c][i].k, "exception": reviews[c][i].exception} for c in conditions}}
                      for i, path in enumerate(paths)]
    return out


# ------------------------------------------------------------------------- proposals from an expert

def make_expert_proposals(task: str, out_dir, *, n: int, seed: int = 0, noise_std=(0.0, 0.3),
                          cameras=("top",), image_size: int = 64, variant: str = "clean",
                          action_mode: str = "joint", decision_range=(10, 150), labeller=None) -> list[Path]:
    """Write ``n`` labelled proposals of ``task`` from its scripted expert with injected noise.

    Proposal i comes from one expert episode (its episode seed drawn from ``(seed, i)``): the
    expert runs to a decision step drawn uniformly from ``decision_range`` (one step before the
    end if the episode ends sooner, so the decision state is never terminal), the simulator state there is
    saved, the expert's next 16 actions form the clean chunk, and the proposal is that chunk plus a
    drift ``(t + 1) / 16 · δ`` with ``δ ~ N(0, σ²)`` per action dimension (σ cycles through
    ``noise_std``, in action units: radians / normalized gripper in joint mode), clipped to the
    action bounds. Its previews are the frames of replaying the noisy chunk on a
    :class:`~pact_rl.envs.replay.SimReplayer` (the last frame repeats if the episode ends early);
    its labels come from ``labeller.label_prefixes`` (default: a fresh ``ReplayReviewer()``).
    """
    from pact_rl.envs import make_dm_env
    from pact_rl.envs.registry import make_expert
    from pact_rl.envs.replay import SimReplayer
    from pact_rl.modules.reviewers import ReplayReviewer

    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n: expected a positive int, got {n!r}")
    noise_std = tuple(np.atleast_1d(np.asarray(noise_std, dtype=float)))
    labeller = labeller or ReplayReviewer()
    env = make_dm_env(task, variant=variant, cameras=(), action_mode=action_mode)
    rep = SimReplayer(task, variant=variant, cameras=tuple(cameras), image_size=image_size,
                      action_mode=action_mode, max_steps=10**9)
    spec = env.action_spec()
    paths = []
    try:
        for i in range(n):
            rng = np.random.default_rng([seed, i])
            episode_seed = int(rng.integers(0, 2**31 - 1))
            t0 = int(rng.integers(*decision_range))
            for attempt in range(2):  # the decision state must not be terminal: retry at T - 1
                ts, expert, t = env.reset_to_episode(episode_seed), make_expert(env), 0
                while t < t0 and not ts.last():
                    ts, t = env.step(expert.act(ts)), t + 1
                if not ts.last():
                    break
                t0 = t - 1
            snap = env.snapshot()
            priv = dict(task=task, variant=variant, action_mode=action_mode, instructions="train",
                        episode_seed=episode_seed, sim_state=snap.physics_state.copy(), step=snap.step_count)
            instruction = env.task.episode.instruction
            clean, ended = [], False
            for _ in range(CHECKPOINTS[-1]):
                a = expert.next_action() if ended else expert.act(ts)  # after the end: hold the plan
                clean.append(a)
                if not ended:
                    ts = env.step(a)
                    ended = ts.last()
            sigma = noise_std[i % len(noise_std)]
            drift = rng.normal(0.0, sigma, size=spec.shape) if sigma > 0 else np.zeros(spec.shape)
            ramp = (np.arange(1, CHECKPOINTS[-1] + 1) / CHECKPOINTS[-1])[:, None]
            actions = np.clip(np.asarray(clean) + ramp * drift, spec.minimum, spec.maximum)
            priv["actions"] = actions
            start = rep.restore(priv["episode_seed"], priv["sim_state"], priv["step"])
            current = {c: np.ascontiguousarray(start.observation["images"][c].transpose(2, 0, 1)) for c in cameras}
            steps = rep.rollout(actions)
            frames = {c: [s.observation["images"][c].transpose(2, 0, 1) for s in steps] for c in cameras}
            for c in cameras:
                while len(frames[c]) < CHECKPOINTS[-1]:
                    frames[c].append(frames[c][-1] if frames[c] else current[c])
            previews = {c: np.ascontiguousarray(np.stack(frames[c])) for c in cameras}
            labels = labeller.label_prefixes(priv)
            paths.append(save_proposal(out_dir, instruction=instruction, current=current,
                                       previews=previews, privileged=priv, labels=labels, name=f"{i:06d}"))
    finally:
        env.close()
        rep.close()
    return paths


# -------------------------------------------------------------------------------------- the CLI

def add_diagnose_review_parser(sub) -> argparse.ArgumentParser:
    """Register ``diagnose-review`` on an ``argparse`` subparsers object."""
    from pact_rl.cli import _option  # KEY=VALUE, read against the reviewer's signature, as ``pact-rl evaluate``
    from pact_rl.cli import INPUTS_HELP, add_json_argument, add_vlm_arguments

    what = "FA/FR of a reviewer on saved proposals with replay labels, per reviewer-input condition"
    p = sub.add_parser("diagnose-review", help=what,
                       description=f"{what[0].upper()}{what[1:]}. FA: the share of failed prefixes that "
                                   f"the reviews and the controller let execute (k >= h); FR: the share of "
                                   f"qualified prefixes they held back (k < h).")
    p.add_argument("proposals_dir", metavar="PROPOSALS_DIR", help="directory of proposal_*.npz files")
    p.add_argument("--reviewer", required=True, choices=("replay", "vlm", "learned"),
                   help="replay (replays each prefix on the simulator; privileged), vlm (an OpenAI-compatible "
                        "vision-language model server) or learned: --reviewer-option checkpoint=PATH; a PATH "
                        "with '{inputs}' names one reviewer per input condition (each trained on that input), e.g. "
                        "checkpoint=runs/pr/reviewer_{inputs}/reviewer")
    add_vlm_arguments(p)
    p.add_argument("--deadline-s", type=float, default=120.0,
                   help="deadline of each review request, from when it starts (seconds)")
    p.add_argument("--reviewer-option", type=_option, action="append", metavar="KEY=VALUE",
                   help="reviewer argument, read as its parameter's type, repeatable, e.g. token_field=max_tokens "
                        "temperature=0 for vlm")
    p.add_argument("--conditions", nargs="+", default=list(INPUT_CONDITIONS), choices=INPUT_CONDITIONS,
                   help="the reviewer-input conditions to measure, each on every proposal: " + INPUTS_HELP)
    add_json_argument(p, "the full result (FA/FR and counts per condition, the reviewer)")
    p.set_defaults(func=cmd_diagnose_review)
    return p


def _make_reviewer(args) -> Reviewer | dict[str, Reviewer]:
    from pact_rl.cli import check_timeouts
    from pact_rl.collectors.evaluate import check_reviewer_options

    # KEY=VALUE read against the reviewer factory's signature (pact_rl.options); the VLM's server,
    # model and key come from their own flags here
    try:
        flags = ("base_url", "model", "api_key_env") if args.reviewer == "vlm" else ()
        options = check_reviewer_options(args.reviewer, dict(args.reviewer_option or []), what="--reviewer-option",
                                         supplied=flags)
    except ValueError as e:
        raise SystemExit(f"diagnose-review: bad reviewer configuration: {e}") from None
    timeout_s = check_timeouts("diagnose-review", args.deadline_s, options.pop("timeout_s", args.timeout_s))
    try:
        if args.reviewer == "learned":
            from pact_rl.modules.learned_reviewer import LearnedReviewer

            ckpt = options.pop("checkpoint", None)
            if not ckpt:
                raise ValueError("--reviewer learned needs --reviewer-option checkpoint=PATH")
            if "{inputs}" in str(ckpt):
                return {c: LearnedReviewer(str(ckpt).replace("{inputs}", c), inputs=c, **options)
                        for c in args.conditions}
            return LearnedReviewer(ckpt, **options)
        if args.reviewer == "replay":
            from pact_rl.modules.reviewers import ReplayReviewer

            return ReplayReviewer(**options)
        from pact_rl.modules.reviewers import VLMReviewer

        if not args.base_url or not args.model:
            raise SystemExit("diagnose-review --reviewer vlm needs --base-url and --model")
        key_env = None if str(args.api_key_env).lower() == "none" else args.api_key_env
        return VLMReviewer(args.base_url, args.model, api_key_env=key_env, **{"timeout_s": timeout_s, **options})
    except (ValueError, TypeError, FileNotFoundError) as e:
        raise SystemExit(f"diagnose-review: bad reviewer configuration: {e}") from None


def cmd_diagnose_review(args) -> int:
    """``pact-rl diagnose-review``: builds the reviewer first (bad configuration fails before any
    review), loads the proposals, prints FA/FR per condition, optionally writes ``--json``."""
    reviewer = _make_reviewer(args)
    reviewers = reviewer if isinstance(reviewer, dict) else {c: reviewer for c in args.conditions}
    try:
        proposals = ProposalFiles(args.proposals_dir)  # streamed: one proposal in memory at a time
        first = read_proposal(proposals.paths[0])
        for r in reviewers.values():  # a reviewer that knows what it can read refuses before any review
            check = getattr(r, "check_inputs", None)
            if callable(check):
                try:
                    check(tuple(first.current), next(iter(first.current.values())).shape[-1])
                except ValueError as e:
                    raise SystemExit(f"diagnose-review: {e} (the proposals in {args.proposals_dir})") from None
        result = diagnose_review(proposals, reviewer, tuple(args.conditions), deadline_s=args.deadline_s)
    finally:
        for r in {id(r): r for r in reviewers.values()}.values():
            r.close()
    from pact_rl.cli import emit_json, reviewer_label

    if isinstance(reviewer, dict):
        result["reviewer"] = {c: r.describe() for c, r in reviewer.items()}
        result["privileged"] = any(r.privileged for r in reviewer.values())
    else:
        result["reviewer"] = reviewer.describe()
        result["privileged"] = bool(reviewer.privileged)
    if args.json is True:  # --json alone: the record on stdout instead of the table
        emit_json(result, True)
        return 0
    if isinstance(reviewer, dict):
        for c, r in result["reviewer"].items():
            print(f"reviewer ({c}): {reviewer_label(r)}")
    else:
        print(f"reviewer: {reviewer_label(result['reviewer'])}")
    print(f"proposals: {result['proposals']}   common valid: {result['common_valid']}   "
          f"failed prefixes: {result['failed_prefixes']}   qualified prefixes: {result['qualified_prefixes']}")
    header = f"{'reviewer input':<16} {'FA (%)':>7} {'FR (%)':>7} {'mean k':>7} {'exceptions':>10}"
    print(header)
    print("-" * len(header))

    def pct(x):
        return "   n/a" if x is None else f"{100 * x:7.1f}"

    for c, r in result["conditions"].items():
        mk = "n/a" if r["mean_k"] is None else f"{r['mean_k']:.1f}"
        print(f"{c:<16} {pct(r['FA'])} {pct(r['FR'])} {mk:>7} {r['exceptions']:>10}")
    if args.json:
        emit_json(result, args.json)
    return 0

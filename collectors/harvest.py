"""Harvest the paper's diagnostic set: a policy's own proposals, with their decoded previews and the
replay label of every prefix (paper §IV "Proposal review": one random valid decision per w/o-PR
episode, successes and failures alike).

:func:`harvest_proposals` runs ``episodes`` closed-loop episodes under the w/o-PR protocol (``full``:
every proposal executed for 16 steps, :func:`pact_rl.collectors.evaluate`) with the proposer wrapped
in :class:`HarvestingProposer`, which stages every decision it proposes (uint8 frames, the chunk, the
simulator snapshot) in ``<out>/_staging``. Afterwards ``per_episode`` decisions of each episode are
drawn uniformly at random (seeded; ``0`` keeps every decision), labelled by the replay reviewer's
execution criteria (:meth:`pact_rl.modules.reviewers.ReplayReviewer.label_prefixes`: restore the
snapshot, execute the proposed chunk, check divergence, collisions, drops and progress per step) and
written in the saved-proposal layout of :mod:`pact_rl.collectors.diagnostics`, which
``diagnose-review`` and ``recipes/train_reviewer.py`` read. The staging folder is removed.

Layout of ``<out>`` (``HARVEST_FORMAT``)::

    harvest.json           format, the command's settings, the proposer and its options, its bf16
                           choice (``precision``, as in eval_info.json), the env seeds,
                           per_episode, the number of proposals and of each label per h, and the
                           w/o-PR run's aggregate
    full/eval_info.json    the w/o-PR evaluation the proposals came from (the "Full" protocol)
    proposal_s<seed>_t<step>.npz
                           one proposal (:func:`pact_rl.collectors.diagnostics.save_proposal`);
                           ``meta["source"]``: proposer, checkpoint, env_seed, episode index,
                           decision index, step, ``previews`` = the proposer's ``previews_source``
                           ("decoded": the world model's forecasts; "simulator": renders of a
                           replay; "unknown" when the proposer does not say), and the episode's
                           success / max stage

A decision is *valid* when its chunk is finite and of the right shape (the planner would execute it)
and every camera has 16 preview frames; the decision state itself is never terminal (the loop only
proposes in running episodes).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pact_rl.collectors.planner import IMAGE_KEY, to_uint8
from pact_rl.collectors.proposers import CHUNK_KEY, HORIZON, forecast_key
from pact_rl.collectors.planner import proposer_stride
from pact_rl.envs.commands import LAST_COMMAND_KEY, expand_commands

__all__ = ["HARVEST_FORMAT", "HarvestingProposer", "harvest_proposals", "relabel_proposals", "add_harvest_parser",
           "cmd_harvest"]

HARVEST_FORMAT = "pact_rl.harvest/1"
_SIM_KEYS = ("episode_seed", ("sim", "state"), ("sim", "step"))


class HarvestingProposer(TensorDictModuleBase):
    """A proposer wrapper that stages every proposal it makes: ``staging/<episode_seed>_<step>.npz``
    (uncompressed, so that staging costs milliseconds of the proposal's latency) with the
    instruction, the current uint8 frame and the 16 uint8 previews of each camera, the chunk
    (float64 ``[16·S, d_a]``: the env-rate commands of a proposer with ``action_stride`` S, as the
    executor runs them), the simulator state and step. It writes nothing into the tensordict
    beyond what the wrapped proposer writes, and never touches the proposer's random generator.

    Contract: in the wrapped proposer's in_keys + ``"language_instruction"``, ``("observation",
    "image", cam)``, ``"episode_seed"``, ``("sim", "state")``, ``("sim", "step")`` (an env built with
    ``sim_state=True``, as every evaluation worker is); out: the wrapped proposer's out_keys.
    """

    def __init__(self, proposer: TensorDictModuleBase, staging: str | Path, *, cameras=("top",)):
        super().__init__()
        if not isinstance(proposer, TensorDictModuleBase):
            raise TypeError(f"proposer: expected a TensorDictModuleBase, got {type(proposer).__name__}")
        self.proposer = proposer
        self.cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        self.staging = Path(staging)
        self.staging.mkdir(parents=True, exist_ok=True)
        self.action_stride = proposer_stride(proposer)  # the planners' rule: its own, or its history's
        self.in_keys = list(dict.fromkeys([*proposer.in_keys, "language_instruction",
                                           *((*IMAGE_KEY, c) for c in self.cameras), *_SIM_KEYS,
                                           *([LAST_COMMAND_KEY] if self.action_stride > 1 else [])]))
        self.out_keys = list(proposer.out_keys)
        self.staged = 0
        self.invalid = 0

    @property
    def history_spec(self):  # the evaluation adds the policy's history buffer to every worker
        return getattr(self.proposer, "history_spec", None)

    @property
    def precision(self):  # the wrapped proposer's bf16 choice (eval_info.json's "precision")
        return getattr(self.proposer, "precision", None)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from pact_rl.collectors.planner import _instructions

        out = self.proposer(tensordict)
        chunks = out.get(CHUNK_KEY, None)
        instructions = _instructions(tensordict)
        for b in range(tensordict.shape[0]):
            arrays = self._arrays(out, tensordict, chunks, b)
            if arrays is None:
                self.invalid += 1
                continue
            seed = int(tensordict.get("episode_seed")[b].reshape(-1)[0])
            step = int(tensordict.get(("sim", "step"))[b].reshape(-1)[0])
            arrays["meta"] = np.array(json.dumps({"instruction": instructions[b], "episode_seed": seed,
                                                  "step": step, "cameras": list(self.cameras),
                                                  "action_stride": self.action_stride}))
            np.savez(self.staging / f"{seed}_{step:05d}.npz", **arrays)
            self.staged += 1
        return out

    def _arrays(self, out, td, chunks, b) -> dict | None:
        if chunks is None or chunks.ndim != 3 or chunks.shape[1] != HORIZON or not torch.isfinite(chunks[b]).all():
            return None
        chunk = chunks[b: b + 1].detach().float()
        if self.action_stride > 1:  # the env-rate commands the executor runs (pact_rl.envs.commands)
            chunk = expand_commands(chunk, td.get(LAST_COMMAND_KEY)[b: b + 1].float(), self.action_stride)
        arrays = {"actions": chunk[0].double().cpu().numpy(),
                  "sim_state": td.get(("sim", "state"))[b].detach().double().cpu().numpy().reshape(-1)}
        for cam in self.cameras:
            prev = out.get(forecast_key(cam), None)
            if prev is None or prev.ndim != 5 or prev.shape[1] != HORIZON or prev.shape[2] != 3:
                return None
            img = td.get((*IMAGE_KEY, cam))[b]
            if img.ndim == 4:  # a history [N, 3, H, W]: the current frame is the last
                img = img[-1]
            arrays[f"current__{cam}"] = to_uint8(img, (*IMAGE_KEY, cam))
            arrays[f"previews__{cam}"] = to_uint8(prev[b], forecast_key(cam))
        return arrays


def _select(staged: list[Path], per_episode: int, rng: np.random.Generator) -> list[Path]:
    by_episode: dict[int, list[Path]] = {}
    for p in staged:
        by_episode.setdefault(int(p.stem.split("_")[0]), []).append(p)
    keep = []
    for seed in sorted(by_episode):
        paths = sorted(by_episode[seed])
        if per_episode and len(paths) > per_episode:
            idx = np.sort(rng.choice(len(paths), size=per_episode, replace=False))
            paths = [paths[i] for i in idx]
        keep.extend(paths)
    return keep


def harvest_proposals(*, out, task: str = "transfer_cube", proposer="policy", proposer_options: dict | None = None,
                      episodes: int = 10, seed: int = 0, per_episode: int = 1, workers: int = 1,
                      max_steps: int = 400, variant: str = "clean", cameras=("top",), image_size: int = 96,
                      action_mode: str = "joint", instructions: str = "train", labeller=None,
                      progress: bool = True, command: list[str] | None = None,
                      allow_task_mismatch: bool = False) -> dict:
    """Run ``episodes`` w/o-PR episodes (env seeds ``seed .. seed + episodes - 1``) and keep
    ``per_episode`` random valid decisions of each (0: all), labelled and saved under ``out``.

    Args:
        out: the output folder (see the module docstring for its layout); existing proposal files
            there are refused, so nothing earlier is overwritten.
        proposer, proposer_options: as :func:`pact_rl.collectors.evaluate` (e.g. ``"policy"`` with
            ``{"checkpoint": "tiny-transfer-cube"}``; the policy's ``bf16`` defaults to ``"auto"``).
        labeller: the prefix labeller (default a fresh ``ReplayReviewer()``).
        command: the command line, recorded in ``harvest.json``.
        allow_task_mismatch: harvest a ``"policy"`` checkpoint on a task other than the one it
            records (default: refused, as :func:`pact_rl.collectors.evaluate.evaluate` refuses it).

    Returns:
        the ``harvest.json`` record (``proposals``, ``labels`` = ``{h: {"A", "R", "U"}}``, ...).
    """
    from pact_rl.collectors.diagnostics import save_proposal
    from pact_rl.collectors.evaluate import EvalConfig, check_task, evaluate, policy_checkpoint, write_json_atomic
    from pact_rl.collectors.proposers import make_proposer
    from pact_rl.collectors.review import CHECKPOINTS
    from pact_rl.modules.reviewers import ReplayReviewer

    if isinstance(per_episode, bool) or not isinstance(per_episode, int) or per_episode < 0:
        raise ValueError(f"per_episode: expected an int >= 0 (0 keeps every decision), got {per_episode!r}")
    out = Path(out)
    if out.exists() and any(out.glob("proposal_*.npz")):
        raise FileExistsError(f"out: {out} already holds proposal_*.npz files; choose an empty folder")
    proposer_options = dict(proposer_options or {})
    cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    env_config = dict(task=task, variant=variant, cameras=cameras, image_size=image_size,
                      action_mode=action_mode, instructions=instructions, max_steps=max_steps)
    # validate everything (task, seeds, workers, ...) before any model is loaded
    by_name = isinstance(proposer, str)
    cfg = EvalConfig(protocol="full", proposer=proposer if by_name else "scripted",
                     proposer_options=proposer_options if by_name else {},
                     episodes=episodes, seed=seed, workers=workers, progress=False, **env_config)
    if by_name:  # parsed against the proposer's factory (pact_rl.options): harvest.json keeps "bf16": false
        proposer_options = cfg.proposer_options
    check_task(task, policy_checkpoint(proposer, proposer_options), allow=allow_task_mismatch)
    inner = proposer if isinstance(proposer, TensorDictModuleBase) else \
        make_proposer(proposer, **env_config, seed=seed, **proposer_options)
    staging = out / "_staging"
    if staging.exists():
        shutil.rmtree(staging)
    wrapper = HarvestingProposer(inner, staging, cameras=cameras)
    t0 = time.perf_counter()
    try:
        info = evaluate(EvalConfig(protocol="full", proposer=wrapper, episodes=episodes, seed=seed,
                                   workers=workers, out=str(out / "full"), progress=progress, overwrite=True,
                                   **env_config))  # no proposals here (checked above): full/ is a leftover
    finally:
        if not isinstance(proposer, TensorDictModuleBase):
            close = getattr(inner, "close", None)
            if callable(close):
                close()
    episodes_by_seed = {e["episode_seed"]: e for e in info["episodes"]}
    keep = _select(sorted(staging.glob("*.npz")), per_episode, np.random.default_rng([seed, 7919]))
    labeller = labeller or ReplayReviewer()
    counts = {str(h): {"A": 0, "R": 0, "U": 0} for h in CHECKPOINTS}
    checkpoint = proposer_options.get("checkpoint")
    written = 0
    try:
        for path in keep:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                ep = episodes_by_seed.get(meta["episode_seed"])
                if ep is None:  # a decision of an episode the run failed before it was recorded
                    continue
                priv = dict(task=task, variant=variant, action_mode=action_mode, instructions=instructions,
                            episode_seed=meta["episode_seed"], step=meta["step"],
                            sim_state=z["sim_state"], actions=z["actions"],
                            action_stride=int(meta.get("action_stride", 1)))
                labels = labeller.label_prefixes(priv)
                steps = [d["step"] for d in ep["decisions"]]
                source = {"proposer": proposer if isinstance(proposer, str) else type(proposer).__name__,
                          "checkpoint": None if checkpoint is None else str(checkpoint),
                          "previews": getattr(inner, "previews_source", "unknown"),
                          "env_seed": ep["seed"], "episode": ep["index"], "step": meta["step"],
                          "decision": steps.index(meta["step"]) if meta["step"] in steps else None,
                          "episode_success": ep["success"], "episode_max_stage": ep["max_stage"]}
                save_proposal(out, instruction=meta["instruction"],
                              current={c: z[f"current__{c}"] for c in meta["cameras"]},
                              previews={c: z[f"previews__{c}"] for c in meta["cameras"]},
                              privileged=priv, labels=labels, name=f"s{ep['seed']:06d}_t{meta['step']:04d}",
                              source=source)
            for h, a in labels.items():
                counts[str(h)][a.status] += 1
            written += 1
    finally:
        if labeller is not None:
            labeller.close()
    shutil.rmtree(staging, ignore_errors=True)
    record = {"format": HARVEST_FORMAT, "command": command, "task": task, "env": env_config,
              "proposer": proposer if isinstance(proposer, str) else type(proposer).__name__,
              "proposer_options": json.loads(json.dumps(proposer_options, default=str)),
              "precision": info.get("precision"),
              "seeds": info["seeds"], "per_episode": per_episode, "staged": wrapper.staged,
              "invalid": wrapper.invalid, "proposals": written, "labels": counts,
              "full": {"eval_info": "full/eval_info.json", "aggregate": info["aggregate"]},
              "wall_s": time.perf_counter() - t0}
    write_json_atomic(out / "harvest.json", record)
    return record


def relabel_proposals(out, labeller=None) -> dict:
    """Label every saved proposal of ``out`` again (after the labeller's criteria changed), rewriting
    each file atomically, and update ``harvest.json``'s label counts when there is one. Returns
    ``{"proposals", "changed" (proposals with any label changed), "labels" ({h: {"A", "R", "U"}})}``."""
    import os

    from pact_rl.collectors.diagnostics import load_proposals, save_proposal
    from pact_rl.collectors.review import CHECKPOINTS
    from pact_rl.modules.reviewers import ReplayReviewer

    out = Path(out)
    labeller = labeller or ReplayReviewer()
    counts = {str(h): {"A": 0, "R": 0, "U": 0} for h in CHECKPOINTS}
    changed = 0
    proposals = load_proposals(out)
    try:
        for p in proposals:
            labels = labeller.label_prefixes(p.privileged)
            if any((labels[h].status, labels[h].blocked) != (p.labels[h].status, p.labels[h].blocked)
                   for h in CHECKPOINTS):
                changed += 1
            tmp = out / "_relabel"
            written = save_proposal(tmp, instruction=p.instruction, current=p.current, previews=p.previews,
                                    privileged=p.privileged, labels=labels,
                                    name=p.path.stem.removeprefix("proposal_"), source=p.source)
            os.replace(written, p.path)
            for h, a in labels.items():
                counts[str(h)][a.status] += 1
    finally:
        labeller.close()
        shutil.rmtree(out / "_relabel", ignore_errors=True)
    manifest = out / "harvest.json"
    if manifest.exists():
        from pact_rl.collectors.evaluate import write_json_atomic

        record = json.loads(manifest.read_text())
        record["labels"] = counts
        record.setdefault("relabelled", []).append({"labeller": repr(labeller), "changed": changed})
        write_json_atomic(manifest, record)
    return {"proposals": len(proposals), "changed": changed, "labels": counts}


# -------------------------------------------------------------------------------------- the CLI
def add_harvest_parser(sub):
    """Register ``harvest-proposals`` on an ``argparse`` subparsers object."""
    from pact_rl.cli import _env_args, _option, run_args
    from pact_rl.collectors.proposers import PROPOSERS

    from pact_rl.cli import HARVEST_HELP

    p = sub.add_parser("harvest-proposals", help=HARVEST_HELP,
                       description=f"{HARVEST_HELP[0].upper()}{HARVEST_HELP[1:]}: every chunk executed in full "
                                   f"(w/o PR); each kept decision saved as proposal_*.npz, labelled by simulator "
                                   f"replay (what pact-rl diagnose-review and recipes/train_reviewer.py read).")
    _env_args(p, cameras=False)
    p.add_argument("--proposer", default="policy", choices=sorted(PROPOSERS),
                   help="a registered proposer: policy (a trained PACT-WAM: --proposer-option checkpoint=...), "
                        "scripted (the expert plus noise), or one added with register_proposer")
    p.add_argument("--proposer-option", type=_option, action="append", metavar="KEY=VALUE",
                   help="proposer factory argument, read as its parameter's type (bools: true/false/yes/no/"
                        "1/0), repeatable; an unknown key is refused; policy: checkpoint=PATH or a "
                        "shipped name; bf16=auto (default: bf16 only where the CPU computes it natively), "
                        "true or false")
    run_args(p, max_steps=400)
    p.add_argument("--per-episode", type=int, default=1,
                   help="random decisions kept per episode (the paper: 1); 0 keeps every decision")
    p.add_argument("--out", required=True, help="output folder (proposal_*.npz, harvest.json, full/)")
    p.set_defaults(func=cmd_harvest)
    return p


def cmd_harvest(args) -> int:
    from pact_rl.collectors.proposers import check_proposer_options

    try:
        options = check_proposer_options(args.proposer, dict(args.proposer_option or []), what="--proposer-option")
        rec = harvest_proposals(out=args.out, task=args.task, proposer=args.proposer,
                                proposer_options=options, episodes=args.episodes,
                                seed=args.seed, per_episode=args.per_episode, workers=args.workers,
                                max_steps=args.max_steps, variant=args.variant, cameras=tuple(args.cameras),
                                image_size=args.image_size, action_mode=args.action_mode,
                                progress=not args.quiet, command=["pact-rl", *getattr(args, "argv", [])])
    except (ValueError, TypeError, FileExistsError) as e:
        raise SystemExit(f"pact-rl harvest-proposals: error: {e}") from None
    a = rec["full"]["aggregate"]
    if rec.get("precision") is not None:
        print(f"precision: {rec['precision']['reason']}")
    print(f"w/o PR: success {a['successes']}/{a['episodes']}; staged {rec['staged']} decisions "
          f"({rec['invalid']} invalid); kept {rec['proposals']} proposals in {args.out}")
    for h, c in rec["labels"].items():
        print(f"  h={h:>2}: qualified (A) {c['A']}, failed R {c['R']} / U {c['U']}")
    return 0

"""Ship a ``recipes/train_wam.py`` checkpoint as a named pretrained policy (``pact_rl.pretrained``).

    python recipes/export_pretrained.py --checkpoint runs/wam/checkpoints/step-00020000 \\
        --name tiny-transfer-cube --run-json runs/wam/run.json \\
        --eval-info runs/eval_pr/eval_info.json --eval-info runs/eval_fixed12/eval_info.json \\
        --check-bf16 --check-task transfer_cube [--bf16]

writes ``pact_rl/pretrained/<name>/`` (``--out-root`` elsewhere): weights as safetensors + JSON
(``train_state.pt`` is never shipped), at most ``--max-mb`` MB, and ``record.json``: the training
config, step and dataset of the checkpoint (with the collection seeds of every episode when the
dataset's ``meta/pact_rl.json`` is readable), the commit and command of the run (``--run-json``)
and a summary of each evaluation (``--eval-info``). ``--check-bf16`` prints, and records, how far
bf16-rounded weights move the actions on a fixed noise; whether that is "nothing" is the caller's
call, made with ``--bf16``.

An already shipped folder is updated in place (no re-export, the weights untouched) with
``--update NAME``: ``--eval-info FILE`` (one) becomes the record's one evaluation — the figure
``pact-rl pretrained list``, the README and the demo quote — and must evaluate the shipped weights
themselves (``--proposer-option checkpoint=NAME``), not the training checkpoint they were exported
from; ``--reviewer DIR`` copies a ``recipes/train_reviewer.py`` reviewer (``reviewer.json`` +
``reviewer.safetensors``) into ``<name>/reviewer/``, within the size limit::

    pact-rl evaluate --protocol full --proposer policy --proposer-option checkpoint=tiny-transfer-cube \
        --episodes 100 --seed 0 --workers 2 --out runs/headline/full
    python recipes/export_pretrained.py --update tiny-transfer-cube --eval-info runs/headline/full/eval_info.json \
        [--reviewer runs/pr/reviewer_previews/reviewer]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pact_rl import pretrained
from pact_rl.pretrained.export import policy_dir
from pact_rl.training import portable_path, recorded_path

EVAL_FIELDS = ("episodes", "successes", "success_rate", "wilson_95", "mean_approved_horizon",
               "proposals_per_decision", "technical_faults")
CONFIG_FIELDS = ("task", "protocol", "variant", "action_mode", "cameras", "image_size", "max_steps", "inputs",
                 "max_resamples", "proposer_options")


def evaluation_summary(eval_info: dict, source: str | None = None) -> dict:
    """The fields of an ``eval_info.json`` (``pact-rl evaluate``) a training record keeps: the
    configuration, the aggregate, the seeds, the reviewer, and how it was computed (the policy's bf16
    choice and the CPU, where the file records them)."""
    cfg, agg, seeds = eval_info.get("config", {}), eval_info.get("aggregate", {}), eval_info.get("seeds", [])
    reviewer = eval_info.get("reviewer")
    out = {**{k: cfg.get(k) for k in CONFIG_FIELDS if k in cfg}, **{k: agg.get(k) for k in EVAL_FIELDS},
           "seeds": [min(seeds), max(seeds)] if seeds else None,
           "action_stride": eval_info.get("action_stride", 1),
           "reviewer": None if reviewer is None else reviewer.get("name") or reviewer.get("class"),
           "privileged": eval_info.get("privileged"), "source": None if source is None else portable_path(source)}
    precision = eval_info.get("precision")
    if isinstance(precision, dict):
        out["precision"] = {k: precision.get(k) for k in ("bf16", "requested", "reason") if k in precision}
    prov = eval_info.get("provenance")
    if isinstance(prov, dict):
        ckpt = prov.get("checkpoint") or {}
        out["provenance"] = {"cpu": prov.get("cpu"), "torch": prov.get("torch"), "git": prov.get("git"),
                             "date": prov.get("date"), "weights_sha256": ckpt.get("weights_sha256")}
    return out


def check_shipped_weights(eval_info: dict, name: str, folder: Path, source: str) -> None:
    """Refuse an evaluation that did not run the shipped weights of ``name`` (``folder``): its
    proposer must be ``"policy"`` with ``checkpoint`` the name or that folder."""
    cfg = eval_info.get("config", {})
    ckpt = (cfg.get("proposer_options") or {}).get("checkpoint")
    ok = cfg.get("proposer") in ("policy", None) and ckpt is not None and (
        ckpt == name or Path(recorded_path(ckpt)).resolve() == folder.resolve())
    if not ok:
        raise SystemExit(f"export_pretrained: error: --eval-info {source}: expected an evaluation of the shipped "
                         f"weights (--proposer policy --proposer-option checkpoint={name}), got proposer "
                         f"{cfg.get('proposer')!r} with checkpoint {ckpt!r}")


def dataset_seeds(dataset: dict | None) -> dict:
    """``{"env", "episode_seeds"}`` from the dataset's ``meta/pact_rl.json`` (``{}`` if unreadable)."""
    root = (dataset or {}).get("root")
    meta = recorded_path(root) / "meta" / "pact_rl.json" if root else None
    if meta is None or not meta.is_file():
        return {}
    sim = json.loads(meta.read_text())
    return {"env": sim.get("env"), "episode_seeds": [int(e["seed"]) for e in sim.get("episodes", [])]}


def build_record(policy_meta: dict, run_json: dict | None, eval_infos: list[tuple[str, dict]]) -> dict:
    """The training record: the checkpoint's config/step/dataset (+ seeds), the run's commit and
    command (its last entry: the invocation that wrote the latest checkpoints), the evaluations."""
    runs = (run_json or {}).get("runs", [])
    last = runs[-1] if runs else {}
    dataset = {**(policy_meta.get("dataset") or {}), **dataset_seeds(policy_meta.get("dataset"))}
    return {"train_config": policy_meta.get("train_config"), "step": policy_meta.get("step"), "dataset": dataset,
            "commit": last.get("commit"), "dirty": last.get("dirty"), "command": last.get("command"),
            "torch": last.get("torch"), "runs": len(runs) or None,
            "evaluation": [evaluation_summary(info, src) for src, info in eval_infos] or None}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", help="runs/.../checkpoints/step-X (or its policy/ folder)")
    p.add_argument("--update", metavar="NAME", default=None,
                   help="update the shipped NAME in place: --eval-info (one, of the shipped weights) becomes its evaluation; "
                        "copy --reviewer")
    p.add_argument("--reviewer", default=None, help="--update: a train_reviewer reviewer/ folder to ship with NAME")
    p.add_argument("--name", default="tiny-transfer-cube", help="the shipped name (default: tiny-transfer-cube)")
    p.add_argument("--out-root", default=str(pretrained.PACKAGE_DIR),
                   help=f"registry directory (default: the package's, {pretrained.PACKAGE_DIR})")
    p.add_argument("--run-json", default=None, help="the run's run.json (commit, command); default: "
                   "<checkpoint>/../../run.json when present")
    p.add_argument("--eval-info", action="append", default=[], help="an eval_info.json to summarize (repeatable)")
    p.add_argument("--bf16", action="store_true", help="store the weight matrices in bf16")
    p.add_argument("--check-bf16", action="store_true", help="measure fp32 vs bf16 actions first and record it")
    p.add_argument("--check-task", default=None, help="--check-bf16 inputs from this env's resets "
                   "(default: random images)")
    p.add_argument("--check-batch", type=int, default=4, help="--check-bf16 decisions (default 4)")
    p.add_argument("--max-mb", type=float, default=pretrained.MAX_BYTES / 1e6, help="size limit in MB (1e6 bytes)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing <out-root>/<name>")
    a = p.parse_args(argv)
    if a.update is None and a.checkpoint is None:
        p.error("--checkpoint is required (or --update NAME to update a shipped folder)")
    return a


def update(args) -> Path:
    """``--update NAME``: evaluations appended to record.json, a reviewer copied in; weights untouched."""
    import shutil

    folder = pretrained.path(args.update, root=args.out_root)
    record_file = folder / "record.json"
    record = json.loads(record_file.read_text())
    if len(args.eval_info) > 1:
        raise SystemExit(f"export_pretrained: error: --update --eval-info: expected one evaluation (the shipped "
                         f"record holds one figure), got {len(args.eval_info)}")
    for f in args.eval_info:
        info = json.loads(Path(f).read_text())
        check_shipped_weights(info, args.update, folder, f)
        record["evaluation"] = evaluation_summary(info, f)
    if args.reviewer:
        from pact_rl.modules.learned_reviewer import load_reviewer

        src = Path(args.reviewer)
        load_reviewer(src)  # refuse anything that is not a loadable reviewer
        dst = folder / "reviewer"
        dst.mkdir(exist_ok=True)
        for name in ("reviewer.json", "reviewer.safetensors"):
            shutil.copyfile(src / name, dst / name)
    size = pretrained.check_files(folder)
    if size > args.max_mb * 1e6:
        raise SystemExit(f"--update: {folder} is {size / 1e6:.1f} MB, over --max-mb {args.max_mb:g}")
    tmp = record_file.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(record_file)
    print(f"updated {folder} ({size / 1e6:.2f} MB)" + (f": evaluation from {args.eval_info[0]}" if args.eval_info else "")
          + (f", reviewer from {args.reviewer}" if args.reviewer else ""))
    return folder


def main(argv=None) -> Path:
    args = parse_args(argv)
    if args.update is not None:
        return update(args)
    src = policy_dir(args.checkpoint)
    meta = json.loads((src / "policy.json").read_text())
    run_json = Path(args.run_json) if args.run_json else None
    if run_json is None:  # runs/<run>/checkpoints/step-X/policy -> runs/<run>/run.json
        guess = [q / "run.json" for q in src.parents[:4] if (q / "run.json").is_file()]
        run_json = guess[0] if guess else None
    evals = [(str(Path(f).resolve()), json.loads(Path(f).read_text())) for f in args.eval_info]
    record = build_record(meta, json.loads(run_json.read_text()) if run_json else None, evals)
    if args.check_bf16:
        report = pretrained.check_bf16(src, task=args.check_task, batch_size=args.check_batch)
        print("fp32 vs bf16 weights:", json.dumps(report))
        record["bf16_check"] = report
    out = pretrained.export_pretrained(src, args.name, args.out_root, record=record, bf16=args.bf16,
                                       max_bytes=int(args.max_mb * 1e6), overwrite=args.overwrite)
    size = pretrained.check_files(out)
    print(f"wrote {out} ({size / 1e6:.2f} MB, {'bfloat16' if args.bf16 else 'float32'} weights); "
          f"run.json: {run_json or 'none'}; evaluations: {len(evals)}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])

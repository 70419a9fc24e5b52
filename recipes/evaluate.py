"""Evaluate execution protocols on matched seeds: PR against the full chunk, Fixed-12 and Fixed-6.

A thin recipe over :func:`pact_rl.collectors.evaluate.evaluate`: for each protocol of
``protocols`` it runs the same ``eval.episodes`` episodes (env seeds ``eval.seed + i``: matched
comparisons) with the same proposer, writes ``<out>/<protocol>/eval_info.json`` (and rerun
recordings with ``eval.record``), then ``<out>/summary.json`` and a table: success rate with its
95% Wilson interval, mean approved horizon, proposals per decision, terminations, latency, and
the reviewer of each row — its class and configuration, and whether it is privileged (the
simulator-replay reviewer reads simulator state no deployed reviewer has: an upper bound) — and the
proposer's bf16 choice (``precision``; ``proposer.options.bf16`` of the ``"policy"`` proposer
defaults to ``"auto"``: bf16 only where the CPU computes it natively).

The default config is embedded below (``DEFAULT``) and mirrored in ``recipes/evaluate.json``;
``--config FILE`` replaces it, ``--set section.key=VALUE`` (JSON values) overrides single fields.
The reviewer (``review.*``) is used for ``"pr"`` only.

An ``out`` that already holds results (``summary.json`` or a protocol's ``eval_info.json``) is
refused before anything runs unless ``eval.overwrite``; ``config.json`` is written beside
``summary.json`` once every protocol has run, so a failed run leaves no config without results.

    MUJOCO_GL=egl python recipes/evaluate.py --out runs/eval \\
        [--config recipes/evaluate.json] [--set eval.episodes=50 --set protocols='["full","pr"]']
"""

from __future__ import annotations

import argparse
import copy
import json
import os
from pathlib import Path

from pact_rl import training

DEFAULT_CONFIG = Path(__file__).with_suffix(".json")
DEFAULT = {
    "out": "runs/eval",
    "protocols": ["full", "fixed12", "fixed6", "pr"],
    "eval": {"task": "transfer_cube", "episodes": 10, "seed": 0, "workers": 2, "max_steps": 400,
             "variant": "clean", "cameras": ["top"], "image_size": 96, "action_mode": "joint",
             "instructions": "train", "record": False, "progress": True, "overwrite": False},
    "proposer": {"name": "scripted", "options": {"noise": 0.02, "bad_prob": 0.1, "bad_scale": 0.3}},
    "review": {"reviewer": "replay", "options": {}, "inputs": "previews", "max_resamples": 3,
               "deadline_s": 30.0},
}


# ----------------------------------------------------------------------------------------- config
def _merge_checked(base: dict, update: dict, where: str = "") -> dict:
    """``base`` updated by ``update``; unknown keys are an error naming the field."""
    out = copy.deepcopy(base)
    for k, v in update.items():
        if k not in base:
            raise ValueError(f"config: unknown field {where + k!r}; expected one of "
                             f"{[where + b for b in base]}")
        if isinstance(base[k], dict) and k != "options":
            if not isinstance(v, dict):
                raise ValueError(f"config: {where + k!r} must be an object, got {v!r}")
            out[k] = _merge_checked(base[k], v, f"{where}{k}.")
        else:
            out[k] = v
    return out


def apply_override(cfg: dict, item: str) -> dict:
    """``section.key=VALUE`` (JSON value) applied to a copy of ``cfg``, then checked against the defaults."""
    out = copy.deepcopy(cfg)
    training.apply_override(out, item)
    return _merge_checked(DEFAULT, out)


def load_config(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None, help="JSON config (default: the embedded one)")
    p.add_argument("--out", default=None, help="output directory (overrides the config's out)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field, e.g. --set eval.episodes=50 (repeatable)")
    a = p.parse_args(argv)
    cfg = copy.deepcopy(DEFAULT)
    if a.config:
        cfg = _merge_checked(DEFAULT, json.loads(Path(a.config).read_text()))
    for item in a.set:
        cfg = apply_override(cfg, item)
    if a.out is not None:
        cfg["out"] = a.out
    return cfg


# --------------------------------------------------------------------------------------- builders
def make_eval_configs(cfg: dict) -> dict:
    """One validated :class:`EvalConfig` per protocol (every error raised before any episode, an
    earlier run's results in ``out`` included unless ``eval.overwrite``)."""
    from pact_rl.collectors.evaluate import EvalConfig, check_out
    from pact_rl.errors import OutputExistsError

    protocols = cfg["protocols"]
    if not isinstance(protocols, list) or not protocols or len(set(protocols)) != len(protocols):
        raise ValueError(f"protocols: expected a non-empty list of distinct protocols, got {protocols!r}")
    out = Path(cfg["out"])
    configs = {}
    for protocol in protocols:
        review = cfg["review"] if protocol == "pr" else {}
        configs[protocol] = EvalConfig(
            protocol=protocol, out=str(out / protocol), **cfg["eval"],
            proposer=cfg["proposer"]["name"], proposer_options=dict(cfg["proposer"]["options"]),
            reviewer=review.get("reviewer"), reviewer_options=dict(review.get("options", {})),
            **{k: review[k] for k in ("inputs", "max_resamples", "deadline_s") if k in review})
        check_out(Path(configs[protocol].out), overwrite=configs[protocol].overwrite)
    if (out / "summary.json").exists() and not cfg["eval"]["overwrite"]:
        raise OutputExistsError("out", "a folder without an earlier evaluation (--set eval.overwrite=true "
                                       "replaces it)", f"{out}, which holds summary.json")
    return configs


def summary_row(protocol: str, info: dict) -> dict:
    a = info["aggregate"]
    return {"protocol": protocol, "reviewer": info["reviewer"], "privileged": info["privileged"],
            "success_rate": a["success_rate"], "wilson_95": a["wilson_95"],
            "mean_approved_horizon": a["mean_approved_horizon"],
            "proposals_per_decision": a["proposals_per_decision"],
            "terminations": a["terminations"], "technical_faults": a["technical_faults"],
            "decision_latency_p50_s": a["latency_s"]["decision"]["p50"], "precision": info.get("precision")}


def reviewer_cell(row: dict) -> str:
    """The table's reviewer column: its class, ``*`` when privileged, ``-`` without review."""
    if row["reviewer"] is None:
        return "-"
    return row["reviewer"]["class"] + ("*" if row["privileged"] else "")


def print_table(rows: list[dict]) -> None:
    print(f"{'protocol':<9} {'reviewer':<16} {'success':>8}  {'95% Wilson':<15} {'k̄':>6} {'prop/dec':>8} "
          f"{'retry-ex':>8} {'exc':>4} {'faults':>6}")
    for r in rows:
        lo, hi = r["wilson_95"]
        k = "-" if r["mean_approved_horizon"] is None else f"{r['mean_approved_horizon']:.2f}"
        ppd = "-" if r["proposals_per_decision"] is None else f"{r['proposals_per_decision']:.2f}"
        print(f"{r['protocol']:<9} {reviewer_cell(r):<16} {r['success_rate']:>8.1%}  [{lo:5.1%}, {hi:5.1%}] "
              f"{k:>6} {ppd:>8} {r['terminations']['retry_exhausted']:>8} {r['terminations']['exception']:>4} "
              f"{r['technical_faults']:>6}")
    if any(r["privileged"] for r in rows):
        print("* privileged: the reviewer reads simulator state no deployed reviewer has "
              "(an upper bound, not a deployable result)")
    for r in rows:
        if r["reviewer"] is not None:
            config = ", ".join(f"{k}={v!r}" for k, v in r["reviewer"]["config"].items())
            print(f"{r['protocol']}: {r['reviewer']['class']}({config})")
    for reason in dict.fromkeys(r["precision"]["reason"] for r in rows if r.get("precision")):
        print(f"precision: {reason}")


# ------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pact_rl.collectors.evaluate import evaluate, write_json_atomic

    cfg = load_config(argv)
    configs = make_eval_configs(cfg)
    out = Path(cfg["out"])
    rows, seeds = [], None
    for protocol, ec in configs.items():
        info = evaluate(ec)
        if seeds is not None and info["seeds"] != seeds:
            raise RuntimeError(f"{protocol}: seeds {info['seeds']} differ from {seeds}: "
                               "not a matched comparison")
        seeds = info["seeds"]
        rows.append(summary_row(protocol, info))
    summary = {"seeds": seeds, "protocols": rows}
    write_json_atomic(out / "config.json", cfg)
    write_json_atomic(out / "summary.json", summary)
    print_table(rows)
    print(f"wrote {out / 'summary.json'}")
    return summary


if __name__ == "__main__":
    main()

"""The paper's Proposal Review table on matched seeds: w/o PR (Full), Fixed-12, Fixed-6,
PR with the learned image-only reviewer, PR with the simulator-replay oracle (privileged: an upper
bound), one trained policy, the same env seeds for every row.

Each row is one :func:`pact_rl.collectors.evaluate.evaluate` run written to ``<out>/<row>/eval_info.json``.
A row whose ``eval_info.json`` already exists with the same settings is read back instead of run
again (so the rows can be run one at a time: ``--rows fixed12,fixed6``), and a row may name an
existing run with ``"from": DIR`` (e.g. the w/o-PR run ``pact-rl harvest-proposals`` made on the same
seeds: ``<harvest>/full``); its seeds, task and proposer are checked against the table's.

Columns, as the paper: success with its 95% Wilson interval, mean approved horizon (mean k over
decisions with k > 0), proposals per decision, retry-exhausted and exception terminations, and the
proposal and review latency p50 / p90. Writes ``<out>/table.json``, ``<out>/table.md`` and
``<out>/table.png`` (success with Wilson intervals and mean approved horizon per row).

    MUJOCO_GL=egl python recipes/pr_table.py --out runs/pr/table [--rows full,fixed12] \\
        [--set eval.episodes=100 --set proposer.options.checkpoint=tiny-transfer-cube ...]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
from pathlib import Path

from pact_rl import training

DEFAULT = {
    "out": "runs/pr/table",
    "eval": {"task": "transfer_cube", "episodes": 100, "seed": 0, "workers": 4, "max_steps": 400,
             "variant": "clean", "cameras": ["top"], "image_size": 96, "action_mode": "joint",
             "instructions": "train", "progress": True},
    "proposer": {"name": "policy", "options": {"checkpoint": "tiny-transfer-cube", "bf16": "auto"}},
    "rows": {
        # "from": an existing run of this row (e.g. a harvest's <harvest>/full) instead of running it
        "full": {"label": "w/o PR (Full)", "protocol": "full", "from": None},
        "fixed12": {"label": "Fixed-12", "protocol": "fixed12", "from": None},
        "fixed6": {"label": "Fixed-6", "protocol": "fixed6", "from": None},
        "pr_learned": {"label": "PR, learned reviewer", "protocol": "pr", "reviewer": "learned",
                       "options": {"checkpoint": "tiny-transfer-cube"}, "inputs": "previews", "from": None},
        "pr_replay": {"label": "PR, replay oracle (privileged)", "protocol": "pr", "reviewer": "replay",
                      "options": {}, "inputs": "previews", "from": None},
    },
    "review": {"max_resamples": 3, "deadline_s": 30.0},
}
ROW_FIELDS = {"label", "protocol", "reviewer", "options", "inputs", "from"}


def load_config(argv=None) -> tuple[dict, list[str] | None]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None, help="JSON config (default: the embedded one)")
    p.add_argument("--out", default=None)
    p.add_argument("--rows", default=None, help="comma-separated row names to run (default: all); the table "
                                                "is written from every row that has a result")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field, e.g. --set eval.episodes=20 or --set rows.full.from=DIR")
    a = p.parse_args(argv)
    cfg = copy.deepcopy(DEFAULT)
    if a.config:
        cfg.update(json.loads(Path(a.config).read_text()))
    for item in a.set:
        key = item.partition("=")[0]
        if key.startswith("rows.") and key.count(".") == 2 and key.split(".")[2] not in ROW_FIELDS:
            raise SystemExit(f"--set {key}: unknown row field; known: {sorted(ROW_FIELDS)}")
        training.apply_override(cfg, item)
    if a.out:
        cfg["out"] = a.out
    rows = None if a.rows is None else [r for r in a.rows.split(",") if r]
    for r in rows or []:
        if r not in cfg["rows"]:
            raise SystemExit(f"--rows: unknown row {r!r}; rows: {sorted(cfg['rows'])}")
    return cfg, rows


def eval_config(cfg: dict, name: str):
    from pact_rl.collectors.evaluate import EvalConfig

    row = cfg["rows"][name]
    unknown = set(row) - ROW_FIELDS
    if unknown:
        raise ValueError(f"rows.{name}: unknown fields {sorted(unknown)}; known: {sorted(ROW_FIELDS)}")
    pr = row["protocol"] == "pr"
    return EvalConfig(protocol=row["protocol"], out=str(Path(cfg["out"]) / name), **cfg["eval"],
                      proposer=cfg["proposer"]["name"], proposer_options=dict(cfg["proposer"]["options"]),
                      reviewer=row.get("reviewer") if pr else None,
                      reviewer_options=dict(row.get("options", {})) if pr else {},
                      inputs=row.get("inputs", "previews"),
                      **(cfg["review"] if pr else {}))


def _same_run(info: dict, ec, path: Path) -> str | None:
    """Why a stored ``eval_info.json`` (at ``path``) is not the run ``ec`` asks for (None when it is).
    A harvest's w/o-PR run (``<harvest>/full``) names its proposer in ``<harvest>/harvest.json``."""
    got, want = info.get("config", {}), ec.to_json()
    for k in ("task", "protocol", "episodes", "seed", "max_steps", "variant", "cameras", "image_size",
              "action_mode") + (("inputs",) if want["protocol"] == "pr" else ()):
        if got.get(k) != want[k]:
            return f"{k} {got.get(k)!r} != {want[k]!r}"
    name = (info.get("reviewer") or {}).get("name")
    if name != want["reviewer"]:
        return f"reviewer {name!r} != {want['reviewer']!r}"
    proposer, options = got.get("proposer"), got.get("proposer_options")
    harvest = path.parent.parent / "harvest.json"
    if proposer == "HarvestingProposer" and harvest.exists():
        h = json.loads(harvest.read_text())
        proposer, options = h.get("proposer"), h.get("proposer_options")
    if (proposer, options) != (want["proposer"], want["proposer_options"]):
        return f"proposer {proposer!r} {options!r} != {want['proposer']!r} {want['proposer_options']!r}"
    return None


def run_row(cfg: dict, name: str, force: bool) -> dict:
    from pact_rl.collectors.evaluate import evaluate

    ec = eval_config(cfg, name)
    src = cfg["rows"][name].get("from")
    path = Path(src) / "eval_info.json" if src else Path(ec.out) / "eval_info.json"
    if path.exists() and not (force and not src):
        info = json.loads(path.read_text())
        why = _same_run(info, ec, path)
        if why is not None:
            if src:
                raise ValueError(f"rows.{name}.from: {path} is not this table's run ({why})")
            print(f"{name}: {path} differs ({why}); running again")
        else:
            return info
    elif src:
        raise FileNotFoundError(f"rows.{name}.from: {path} does not exist")
    return evaluate(dataclasses.replace(ec, overwrite=True))  # decided above: a stored run is replaced


def table_row(name: str, label: str, info: dict) -> dict:
    a = info["aggregate"]
    lat = a["latency_s"]
    return {"row": name, "label": label, "protocol": info["config"]["protocol"],
            "reviewer": info["reviewer"], "privileged": info["privileged"], "episodes": a["episodes"],
            "successes": a["successes"], "success_rate": a["success_rate"], "wilson_95": a["wilson_95"],
            "mean_approved_horizon": a["mean_approved_horizon"], "proposals_per_decision": a["proposals_per_decision"],
            "retry_exhausted": a["terminations"]["retry_exhausted"], "exception_terminations": a["terminations"]["exception"],
            "technical_faults": a["technical_faults"],
            "proposal_latency_s": {"p50": lat["proposal"]["p50"], "p90": lat["proposal"]["p90"]},
            "review_latency_s": {"p50": lat["review"]["p50"], "p90": lat["review"]["p90"]},
            "veto_reasons_of_aborts": veto_reasons(info),
            "wall_s": info.get("wall_s"), "seeds": [info["seeds"][0], info["seeds"][-1]]}


def veto_reasons(info: dict) -> dict:
    """For the episodes ended as retry-exhausted: how often each criterion (the reason's text before
    its first ':', e.g. "no progress", "drop") vetoed at 4 among the last decision's proposals."""
    from collections import Counter

    reasons = Counter()
    for e in info["episodes"]:
        if e.get("termination") == "retry_exhausted" and e["decisions"]:
            for a in e["decisions"][-1].get("attempts", []):
                r = a["reasons"].get("4") or a["reasons"].get(4)
                if r:
                    reasons[r.split(":")[0]] += 1
    return dict(reasons.most_common())


def _f(v, fmt):
    return "-" if v is None else format(v, fmt)


def markdown(rows: list[dict]) -> str:
    out = ["| protocol | success | 95% Wilson | mean k | proposals / decision | retry-exhausted | exception "
           "| proposal p50 / p90 (s) | review p50 / p90 (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["wilson_95"]
        pl, rl = r["proposal_latency_s"], r["review_latency_s"]
        review = "-" if r["reviewer"] is None else f"{_f(rl['p50'], '.3f')} / {_f(rl['p90'], '.3f')}"
        out.append(f"| {r['label']} | {r['successes']}/{r['episodes']} ({r['success_rate']:.1%}) | "
                   f"[{lo:.1%}, {hi:.1%}] | {_f(r['mean_approved_horizon'], '.2f')} | "
                   f"{_f(r['proposals_per_decision'], '.2f')} | {r['retry_exhausted']} | {r['exception_terminations']} | "
                   f"{_f(pl['p50'], '.2f')} / {_f(pl['p90'], '.2f')} | {review} |")
    if any(r["privileged"] for r in rows):
        out.append("")
        out.append("Privileged rows read simulator state no deployed reviewer has: an upper bound, not a "
                   "deployable result.")
    return "\n".join(out) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    x = range(len(rows))
    rates = [100 * r["success_rate"] for r in rows]
    err = [[100 * (r["success_rate"] - r["wilson_95"][0]) for r in rows],
           [100 * (r["wilson_95"][1] - r["success_rate"]) for r in rows]]
    colors = ["#999999" if r["reviewer"] is None else ("#d95f02" if r["privileged"] else "#1b9e77") for r in rows]
    ax1.bar(x, rates, yerr=err, color=colors, capsize=4)
    ax1.set_ylabel("success (%) with 95% Wilson")
    ax2.bar(x, [r["mean_approved_horizon"] or 0 for r in rows], color=colors)
    ax2.set_ylabel("mean approved horizon k")
    ax2.set_ylim(0, 16)
    for ax in (ax1, ax2):
        ax.set_xticks(list(x), [r["label"].replace(", ", ",\n").replace(" (", "\n(") for r in rows], fontsize=7)
    n = rows[0]["episodes"] if rows else 0
    fig.suptitle(f"Proposal Review on matched seeds ({n} episodes per row)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pact_rl.collectors.evaluate import write_json_atomic

    cfg, selected = load_config(argv)
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    for name in cfg["rows"]:
        eval_config(cfg, name)  # every row's settings are checked before any episode runs
    rows, seeds = [], None
    for name, row in cfg["rows"].items():
        done = (Path(row["from"]) if row.get("from") else out / name) / "eval_info.json"
        if selected is not None and name not in selected:
            if not done.exists():
                continue
        info = run_row(cfg, name, force=False)
        if seeds is not None and info["seeds"] != seeds:
            raise RuntimeError(f"{name}: seeds {info['seeds'][:3]}... differ from the other rows': not matched")
        seeds = info["seeds"]
        rows.append(table_row(name, row["label"], info))
    table = {"config": cfg, "seeds": seeds, "rows": rows}
    write_json_atomic(out / "table.json", table)
    (out / "table.md").write_text(markdown(rows))
    if rows:
        plot(rows, out / "table.png")
    print(markdown(rows))
    print(f"wrote {out / 'table.json'}, {out / 'table.md'}, {out / 'table.png'}")
    return table


if __name__ == "__main__":
    main()

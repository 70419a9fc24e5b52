"""One table of closed-loop results of trained world–action models.

Each row is one ``pact-rl evaluate`` output (``eval_info.json``) of a ``recipes/train_wam.py``
checkpoint, joined with that run's record: success with its 95% Wilson interval, the highest task
stage reached (episodes per stage), proposal latency p50/p90, mean approved horizon, and the
training wall time and windows seen up to the checkpoint (from ``<run>/metrics.jsonl``, whose
``windows_per_s`` entries are summed over the logged intervals), and success by the object's start
position: four equal bins of the task's placement range in x and in y (transfer_cube: the cube's
x ∈ [0, 0.2], y ∈ [0.4, 0.6]; the layout of each episode is redrawn from its recorded
``episode_seed`` by the task's own ``episode_params``). Writes markdown and JSON.

    python recipes/report_wam.py EVAL_DIR [EVAL_DIR ...] [--label NAME ...] [--command TEMPLATE] --out runs/report_wam
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path


def _checkpoint_of(info: dict) -> str | None:
    opts = info.get("config", {}).get("proposer_options") or info.get("proposer_options") or {}
    return opts.get("checkpoint") if isinstance(opts, dict) else None


def training_progress(checkpoint: str | None) -> dict:
    """Step, wall minutes and windows seen at a ``.../checkpoints/step-X/policy`` checkpoint, read from
    the run's ``metrics.jsonl`` (empty when the checkpoint is not a run directory's)."""
    if not checkpoint:
        return {}
    path = Path(checkpoint)
    run = next((p.parent for p in path.parents if p.name == "checkpoints"), None)
    if run is None or not (run / "metrics.jsonl").exists():
        return {}
    step_dir = path if path.name.startswith("step-") else path.parent
    try:
        step = int(step_dir.name.split("-")[1])
    except (IndexError, ValueError):
        return {}
    cfg = json.loads((run / "config.json").read_text()) if (run / "config.json").exists() else {}
    batch = cfg.get("train", {}).get("batch_size")
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    train = [r for r in rows if "train" in r and r["step"] <= step]
    seconds, last = 0.0, 0
    for r in train:  # each logged entry covers the steps since the previous one
        wps = r["train"].get("windows_per_s")
        if wps and batch:
            seconds += (r["step"] - last) * batch / wps
        last = r["step"]
    return {"step": step, "train_minutes": seconds / 60 if seconds else None,
            "windows_seen": step * batch if batch else None}


# per task: the object whose start the bins follow, and the task's attributes of its x and y ranges
LAYOUTS = {"transfer_cube": ("box_xyz", "X", "Y"), "insertion": ("peg_xyz", "PEG_X", "Y")}


def layout_bins(info: dict, bins: int = 4) -> dict | None:
    """Success per equal-width bin of the object's start x and y over the task's placement range:
    ``{"key", "x_edges", "y_edges", "x": [[successes, episodes], ...], "y": [...]}``; None for a
    task without a single object layout (``LAYOUTS``)."""
    import numpy as np

    cfg = info.get("config", {})
    if cfg.get("task") not in LAYOUTS:
        return None
    key, x_attr, y_attr = LAYOUTS[cfg["task"]]
    from pact_rl.envs.registry import make_dm_env

    env = make_dm_env(cfg["task"], variant=cfg.get("variant", "clean"), cameras=("top",), image_size=32)
    try:
        xyz = np.array([env.task.episode_params(e["episode_seed"])[key][:2] for e in info["episodes"]])
        ranges = [getattr(env.task, x_attr), getattr(env.task, y_attr)]
    finally:
        env.close()
    ok = np.array([bool(e["success"]) for e in info["episodes"]])
    out = {"key": key}
    for axis, name in enumerate("xy"):
        edges = np.linspace(*ranges[axis], bins + 1)
        which = np.clip(np.searchsorted(edges, xyz[:, axis], side="right") - 1, 0, bins - 1)
        out[f"{name}_edges"] = [round(float(v), 4) for v in edges]
        out[name] = [[int(ok[which == b].sum()), int((which == b).sum())] for b in range(bins)]
    return out


def _bins_text(counts) -> str:
    return " / ".join(f"{100 * k / n:.0f}" if n else "-" for k, n in counts)


def row_of(eval_dir: Path, label: str | None) -> dict:
    info = json.loads((eval_dir / "eval_info.json").read_text())
    agg = info["aggregate"]
    eps = info["episodes"]
    stages = Counter(int(e.get("max_stage", 0)) for e in eps)
    lat = agg.get("latency_s", {}).get("proposal", {})
    ckpt = _checkpoint_of(info)
    return {"label": label or eval_dir.name, "eval_dir": str(eval_dir), "protocol": info.get("config", {}).get("protocol"),
            "episodes": agg["episodes"], "successes": agg["successes"], "success_rate": agg["success_rate"],
            "wilson_95": agg["wilson_95"], "max_stage_counts": dict(sorted(stages.items())),
            "highest_stage": max(stages) if stages else None,
            "mean_approved_horizon": agg.get("mean_approved_horizon"),
            "proposal_latency_p50_s": lat.get("p50"), "proposal_latency_p90_s": lat.get("p90"),
            "checkpoint": ckpt, "layout": layout_bins(info), **training_progress(ckpt)}


def markdown(rows: list[dict], command: str | None = None) -> str:
    head = ("| run | protocol | success | 95% Wilson | success % by start x / by start y (4 bins each) "
            "| stages reached (stage: episodes) | proposal p50 / p90 s "
            "| train step | train wall min | windows seen |" + (" command |" if command else "")
            + "\n|---|---|---|---|---|---|---|---|---|---|" + ("---|" if command else ""))
    lines = [head]
    for r in rows:
        lo, hi = r["wilson_95"]
        stages = ", ".join(f"{k}: {v}" for k, v in r["max_stage_counts"].items())
        p50, p90 = r["proposal_latency_p50_s"], r["proposal_latency_p90_s"]
        lat = f"{p50:.2f} / {p90:.2f}" if p50 is not None else "-"
        tm = f"{r['train_minutes']:.0f}" if r.get("train_minutes") else "-"
        lay = r.get("layout")
        where = f"{_bins_text(lay['x'])} · {_bins_text(lay['y'])}" if lay else "-"
        lines.append(f"| {r['label']} | {r['protocol']} | {r['successes']}/{r['episodes']} "
                     f"({100 * r['success_rate']:.0f}%) | [{100 * lo:.0f}, {100 * hi:.0f}] | {where} | {stages} | {lat} | "
                     f"{r.get('step', '-')} | {tm} | {r.get('windows_seen') or '-'} |"
                     + (f" `{command.format(label=r['label'])}` |" if command else ""))
    return "\n".join(lines) + "\n"


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("eval_dirs", nargs="+", help="directories holding eval_info.json (pact-rl evaluate --out)")
    p.add_argument("--label", action="append", default=[], help="row labels, in the order of the directories")
    p.add_argument("--command", help="a last column: the command that reproduces a row, {label} replaced by "
                                     "its label (e.g. 'recipes/levers.sh {label}')")
    p.add_argument("--out", help="write <out>.md and <out>.json")
    a = p.parse_args(argv)
    if a.label and len(a.label) != len(a.eval_dirs):
        p.error(f"--label: expected {len(a.eval_dirs)} labels (one per directory), got {len(a.label)}")
    for d in a.eval_dirs:
        if not (Path(d) / "eval_info.json").is_file():
            p.error(f"eval_dirs: {d} has no eval_info.json (write one with pact-rl evaluate --out {d})")
    rows = [row_of(Path(d), a.label[i] if a.label else None) for i, d in enumerate(a.eval_dirs)]
    text = markdown(rows, a.command)
    print(text, end="")
    if a.out:
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".md").write_text(text)
        out.with_suffix(".json").write_text(json.dumps(rows, indent=2) + "\n")
    return rows


if __name__ == "__main__":
    main()

"""DAgger rounds with the scripted expert: roll the policy out, label what it visits, aggregate, fine-tune.

Round r (1..``--rounds``), all under ``<out>/round<r>/``:

1. ``rollouts/``: ``--episodes`` Full-protocol episodes of the round's policy (the ``--policy`` you
   give for round 1, then the last round's last checkpoint), each labelled by the task's scripted
   expert re-planned from every visited state (:func:`pact_rl.collectors.dagger.collect_dagger`;
   env seeds ``--seed + (r-1)·episodes ...``, 2000+ by default, so they never meet the
   demonstrations' 1000+, the validation seeds 500-599 or the report seeds 0-199).
2. ``train/``: ``recipes/train_wam.py --root DEMOS --extra-root round1/rollouts ... round<r>/rollouts
   --init <the round's policy>`` for ``--windows`` more training windows (the demonstrations and
   every round's rollouts aggregated, as DAgger does; the weights and normalizers continue the
   round's policy). Extra ``--set KEY=VALUE`` go to every round's training.
3. ``eval_val/``: ``pact-rl evaluate`` of the last checkpoint (Full, ``--val-episodes`` seeds from
   ``--val-seed``, 400 steps, fp32), the seeds checkpoints are chosen on.

Then ``<out>/table.md`` (``recipes/report_wam.py``): one row per round, round 0 being the given
policy where ``<out>/round0/eval_val`` exists (``--eval-start`` evaluates it first).

``--control`` adds the equal-windows control DAgger has to beat: ``<out>/control/train``, the given
policy fine-tuned on the demonstrations alone for as many windows as all the rounds together
(``rounds x windows``, the same ``--set`` overrides), evaluated like the rounds
(``<out>/control/eval_val``; the table's row ``demos_only``). Without it a gain of round r cannot be
told from the gain of r x ``--windows`` more training on the demonstrations.

Resumable: each part is skipped when its output is complete (the rollouts' ``meta/info.json``,
the training run's ``run.json`` saying finished, ``eval_info.json``), and a training run that
stopped early is resumed (``--resume``). Every command is printed before it runs; ``--dry-run``
prints them only. Nothing else should run beside it on a 2-core machine.

    MUJOCO_GL=egl python recipes/dagger.py --demos data/tc200 --codec runs/codec_tc50/codec \\
        --policy runs/levers/combo_200_40k/checkpoints/step-00001250/policy --out runs/dagger \\
        [--rounds 2] [--episodes 50] [--windows 6400] [--set optim.lr=0.0002 ...] [--eval-start]
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROLLOUT_SEED = 2000


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="transfer_cube")
    p.add_argument("--demos", required=True, help="the demonstrations (train_wam's --root)")
    p.add_argument("--codec", required=True, help="the codec the policy was trained with (train_wam's --codec)")
    p.add_argument("--policy", required=True, help="round 1's policy: a train_wam policy/ folder or a shipped name")
    p.add_argument("--out", required=True, help="the DAgger run directory")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--episodes", type=int, default=50, help="rollouts per round")
    p.add_argument("--windows", type=int, default=6400, help="training windows per round (steps x batch)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--seed", type=int, default=ROLLOUT_SEED, help="env seed of round 1's first rollout")
    p.add_argument("--max-steps", type=int, default=400, help="control steps per rollout and per evaluation episode")
    p.add_argument("--val-seed", type=int, default=500)
    p.add_argument("--val-episodes", type=int, default=100)
    p.add_argument("--workers", type=int, default=2, help="evaluation env workers")
    p.add_argument("--eval-start", action="store_true", help="also evaluate --policy itself (round 0)")
    p.add_argument("--control", action="store_true",
                   help="also fine-tune --policy on the demos alone for rounds x windows, and evaluate it")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="train_wam overrides, every round")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    return p


def check_args(a) -> None:
    for name in ("rounds", "episodes", "windows", "batch_size", "max_steps", "val_episodes", "workers"):
        v = getattr(a, name)
        if v < 1:
            raise SystemExit(f"dagger.py: error: --{name.replace('_', '-')}: expected an integer >= 1, got {v}")
    if a.windows < a.batch_size:
        raise SystemExit(f"dagger.py: error: --windows: expected at least one batch ({a.batch_size}), got {a.windows}")
    for name in ("seed", "val_seed"):
        if getattr(a, name) < 0:
            raise SystemExit(f"dagger.py: error: --{name.replace('_', '-')}: expected an integer >= 0, "
                             f"got {getattr(a, name)}")


def finished(run: Path) -> bool:
    """The training run in ``run`` trained to its end (its run.json's last invocation says so)."""
    try:
        return bool(json.loads((run / "run.json").read_text())["runs"][-1]["finished"])
    except (OSError, ValueError, KeyError, IndexError):
        return False


def last_policy(run: Path) -> Path | None:
    steps = sorted((run / "checkpoints").glob("step-*"))
    return steps[-1] / "policy" if steps else None


def evaluate_command(a, policy, out: Path) -> list[str]:
    return [sys.executable, "-m", "pact_rl.cli", "evaluate", "--task", a.task, "--protocol", "full",
            "--proposer", "policy", "--proposer-option", f"checkpoint={policy}", "--proposer-option", "bf16=false",
            "--episodes", str(a.val_episodes), "--seed", str(a.val_seed), "--max-steps", str(a.max_steps),
            "--workers", str(a.workers), "--quiet", "--out", str(out)]


def rollout_command(a, policy, out: Path, seed: int) -> list[str]:
    code = ("import sys; from pact_rl.collectors.dagger import collect_dagger; "
            "r = collect_dagger(sys.argv[1], task=sys.argv[2], out=sys.argv[3], episodes=int(sys.argv[4]), "
            "seed=int(sys.argv[5]), max_steps=int(sys.argv[6]), progress=True); "
            "print(f'wrote {len(r.episodes)} rollouts ({r.frames} frames, {r.successes} successes) to {r.root}; '"
            "f'the expert plans took {1e3 * r.plan_cpu_s / max(r.frames, 1):.1f} ms of CPU per frame')")
    return [sys.executable, "-c", code, str(policy), a.task, str(out), str(a.episodes), str(seed), str(a.max_steps)]


def train_command(a, policy, rollouts: list[Path], out: Path, resume: bool, rounds: int = 1) -> list[str]:
    """``rounds`` x ``--windows`` windows (1 for a round; all the rounds for the control)."""
    cmd = [sys.executable, str(HERE / "train_wam.py"), "--root", a.demos, "--codec", a.codec, "--out", str(out),
           "--init", str(policy), "--max-steps", str(rounds * (a.windows // a.batch_size)),
           "--set", f"train.batch_size={a.batch_size}", "--set", "train.ckpt_every=0",
           "--set", "train.ckpt_every_min=10", "--set", "eval.every=0"]
    for r in rollouts:
        cmd += ["--extra-root", str(r)]
    for s in a.set:
        cmd += ["--set", s]
    return cmd + (["--resume"] if resume else [])


def plan(a) -> list[tuple[str, list[str] | None]]:
    """The steps still to run, in order: ``(what, command)``; resolved against what is on disk now
    (a later round's policy is the previous round's last checkpoint, known once it is trained)."""
    out = Path(a.out)
    steps = []
    if a.eval_start and not (out / "round0" / "eval_val" / "eval_info.json").is_file():
        steps.append(("round 0: evaluate the given policy", evaluate_command(a, a.policy, out / "round0" / "eval_val")))
    policy = a.policy
    rollouts = []
    for r in range(1, a.rounds + 1):
        rdir = out / f"round{r}"
        roll = rdir / "rollouts"
        rollouts.append(roll)
        if not (roll / "meta" / "info.json").is_file():
            seed = a.seed + (r - 1) * a.episodes
            steps.append((f"round {r}: roll out and label", rollout_command(a, policy, roll, seed)))
        train = rdir / "train"
        if not finished(train):
            steps.append((f"round {r}: train", train_command(a, policy, list(rollouts), train,
                                                             resume=last_policy(train) is not None)))
        nxt = last_policy(train)
        if nxt is None or not finished(train):  # the rest of the rounds need this one's policy
            steps.append((f"round {r}: evaluate", None))
            break
        if not (rdir / "eval_val" / "eval_info.json").is_file():
            steps.append((f"round {r}: evaluate", evaluate_command(a, nxt, rdir / "eval_val")))
        policy = nxt
    if a.control:  # after the rounds: the demos alone, from the same policy, for all their windows
        train = out / "control" / "train"
        if not finished(train):
            steps.append(("control: train on the demos alone", train_command(
                a, a.policy, [], train, resume=last_policy(train) is not None, rounds=a.rounds)))
            steps.append(("control: evaluate", None))
        elif not (out / "control" / "eval_val" / "eval_info.json").is_file():
            steps.append(("control: evaluate", evaluate_command(a, last_policy(train), out / "control" / "eval_val")))
    return steps


def table_command(a) -> list[str] | None:
    out = Path(a.out)
    dirs, labels = [], []
    for r in range(0, a.rounds + 1):
        d = out / f"round{r}" / "eval_val"
        if (d / "eval_info.json").is_file():
            dirs.append(str(d))
            labels += ["--label", f"round{r}"]
    if (out / "control" / "eval_val" / "eval_info.json").is_file():
        dirs.append(str(out / "control" / "eval_val"))
        labels += ["--label", "demos_only"]
    if not dirs:
        return None
    return [sys.executable, str(HERE / "report_wam.py"), *dirs, *labels, "--out", str(out / "table")]


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    check_args(a)
    previous = None
    while True:
        steps = plan(a)
        todo = [(what, cmd) for what, cmd in steps if cmd is not None]
        if not todo:
            break
        what, cmd = todo[0]
        if cmd == previous:  # it ran and left its output incomplete: running it again would loop
            raise SystemExit(f"dagger.py: error: {what} ran but its output is still incomplete: {shlex.join(cmd)}")
        previous = cmd
        print(f"dagger: {what}\n  {shlex.join(cmd)}", flush=True)
        if a.dry_run:
            for what, cmd in steps[1:]:
                print(f"dagger: {what}" + (f"\n  {shlex.join(cmd)}" if cmd else " (after the steps above)"))
            return 0
        subprocess.run(cmd, check=True)
    table = table_command(a)
    if table is not None and not a.dry_run:
        subprocess.run(table, check=True)
        print(f"dagger: table in {Path(a.out) / 'table.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

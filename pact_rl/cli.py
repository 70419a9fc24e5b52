"""The ``pact-rl`` command line.

Subcommands:

* ``demo`` — the main job: the shipped model ``tiny-transfer-cube`` closed-loop with Proposal Review
  (its learned reviewer) and with Full on the same seeds; writes each protocol's ``eval_info.json``
  and rerun recordings, a "forecast vs reality" sheet and a protocol plot, and prints the table
  (``pact_rl.demo``); ``demo --expert``: a task's scripted expert, a rerun recording (``.rrd``) and a
  PNG contact sheet of the episode;
* ``experts`` — expert success over seeds with a 95% Wilson interval (``--json`` writes the record);
* ``collect`` — record scripted-expert demonstrations as a LeRobot v3.0 dataset;
* ``dataset info ROOT`` — episodes, frames, fps, cameras, tasks and feature shapes of a dataset;
* ``tasks`` — the registered tasks, variants, cameras and action modes;
* ``evaluate`` — closed-loop evaluation of a proposer under PR / full / Fixed-12 / Fixed-6 on fixed
  seeds; writes ``eval_info.json`` (``pact_rl.collectors.evaluate``);
* ``harvest-proposals`` — w/o-PR episodes of a policy; saves random decisions with their decoded
  previews and replay labels (``pact_rl.collectors.harvest``);
* ``diagnose-policy`` — why a trained policy fails: its chunks along the scripted expert's path
  (teacher-forced) per stage, phase and joint group beside the copy-the-state baseline, and its
  closed-loop trace beside the expert's on the same seed (waypoints, stalls, stage drops); JSON +
  PNGs (``recipes/diagnose_policy.py``, every argument passed on);
* ``diagnose-review PROPOSALS_DIR`` — FA/FR of a reviewer on saved, replay-labelled proposals per
  reviewer-input condition (``pact_rl.collectors.diagnostics``);
* ``pretrained list`` / ``pretrained info NAME`` — the shipped policy checkpoints, each with its size,
  training record (steps, windows, dataset episodes and seeds, commit), every recorded evaluation
  (protocol, successes/episodes, rate, 95% Wilson interval) and its shipped reviewer if it has one;
  or one checkpoint's training record as JSON (``pact_rl.pretrained``);
* ``train-codec`` / ``train-wam`` / ``train-reviewer`` — the training recipes
  ``recipes/train_codec.py`` / ``train_wam.py`` / ``train_reviewer.py`` of the source checkout, every
  argument passed on unchanged (``--config FILE``, ``--set KEY=VALUE``, ``--root``, ``--out``,
  ``--resume``, ...); ``--help`` lists every config key with its default.

The env benchmark is ``recipes/benchmark_env.py``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
from pathlib import Path


def _env_args(p: argparse.ArgumentParser, *, cameras: bool = True) -> None:
    from pact_rl.envs import ACTION_MODES, TASKS, VARIANTS

    p.add_argument("--task", default="transfer_cube", choices=TASKS)
    p.add_argument("--variant", default="clean", choices=VARIANTS)
    p.add_argument("--action-mode", default="joint", choices=ACTION_MODES)
    p.add_argument("--seed", type=int, default=0)
    if cameras:
        from pact_rl.envs import CAMERAS

        p.add_argument("--cameras", nargs="+", default=list(CAMERAS), choices=CAMERAS)
        p.add_argument("--image-size", type=int, default=96)


def run_args(p: argparse.ArgumentParser, *, max_steps: int) -> None:
    """The episode-run flags ``evaluate`` and ``harvest-proposals`` share (``--quiet`` included;
    ``--out`` is each command's own)."""
    from pact_rl.envs import CAMERAS

    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--cameras", nargs="+", default=["top"], choices=CAMERAS)
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--max-steps", type=int, default=max_steps)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def cmd_demo(args) -> int:
    """``pact-rl demo``: the shipped model under PR and Full (``pact_rl.demo.run_demo``);
    ``--expert``: one scripted-expert episode, its ``.rrd`` and contact sheet. Each mode's own
    flags default to ``None`` in the parser, so a flag of the other mode is an error, not ignored."""
    expert_flags = {"variant": "clean", "action_mode": "joint", "cameras": None, "image_size": 96}
    model_flags = {"episodes": 2, "protocols": ["pr", "full"], "checkpoint": "tiny-transfer-cube",
                   "reviewer_checkpoint": None, "workers": None, "max_steps": 400, "bf16": "auto"}
    own, other = (expert_flags, model_flags) if args.expert else (model_flags, expert_flags)
    given = [k for k in other if getattr(args, k) is not None]
    if given:
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise SystemExit(f"pact-rl demo: error: {flags} {'is' if len(given) == 1 else 'are'} "
                         f"{'a flag' if len(given) == 1 else 'flags'} of "
                         f"{'the model demo (without --expert)' if args.expert else 'pact-rl demo --expert'}")
    for k, v in own.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if not args.expert:
        from pact_rl.demo import run_demo

        if args.episodes < 1:
            raise SystemExit(f"pact-rl demo: error: --episodes must be >= 1, got {args.episodes}")
        try:
            run_demo(task=args.task, seed=args.seed, episodes=args.episodes, protocols=args.protocols,
                     checkpoint=args.checkpoint, reviewer_checkpoint=args.reviewer_checkpoint,
                     workers=args.workers, max_steps=args.max_steps, out=args.out, bf16=args.bf16,
                     progress=not args.quiet)
        except (ValueError, TypeError, FileNotFoundError) as e:
            raise SystemExit(f"pact-rl demo: error: {e}") from None
        return 0

    from pact_rl.envs import CAMERAS
    from pact_rl.envs import constants as C
    from pact_rl.envs import make_dm_env
    from pact_rl.envs.experts.evaluate import run_expert_episode
    from pact_rl.recording import EpisodeRecorder

    args.cameras = list(CAMERAS) if args.cameras is None else args.cameras
    env = make_dm_env(args.task, variant=args.variant, cameras=tuple(args.cameras),
                      image_size=args.image_size, action_mode=args.action_mode, seed=args.seed)
    names = C.JOINT_NAMES if args.action_mode == "joint" else C.EE_NAMES
    rec = EpisodeRecorder(cameras=tuple(args.cameras), action_names=names)
    result = run_expert_episode(env, seed=args.seed,
                                on_step=lambda ts, a: rec.add(ts.observation, a, ts.reward))
    env.close()
    out = Path(args.out)
    stem = f"{args.task}_{args.variant}_{args.action_mode}_seed{args.seed}"
    rrd = rec.write_rrd(out / f"{stem}.rrd")
    png = rec.write_contact_sheet(out / f"{stem}.png")
    print(f"task={args.task} variant={args.variant} action_mode={args.action_mode} seed={args.seed}")
    print(f"instruction: {rec.instruction}")
    print(f"success={result.success} steps={result.steps} max_stage={result.max_stage}")
    print(f"rerun recording: {rrd.resolve()}")
    print(f"contact sheet:   {png.resolve()}")
    return 0


def cmd_experts(args) -> int:
    from pact_rl.envs.experts.evaluate import evaluate_expert

    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    report = evaluate_expert(args.task, variant=args.variant, action_mode=args.action_mode,
                             episodes=args.episodes, seed=args.seed, progress=not args.quiet)
    lo, hi = report.wilson_95
    header = f"{'task':<14} {'variant':<11} {'mode':<6} {'episodes':>8} {'successes':>9} {'rate':>7}  95% Wilson"
    print(header)
    print("-" * len(header))
    print(f"{report.task:<14} {report.variant:<11} {report.action_mode:<6} {report.episodes:>8} "
          f"{report.successes:>9} {report.success_rate:>7.1%}  [{lo:.1%}, {hi:.1%}]")
    failed = [r.seed for r in report.results if not r.success]
    if failed:
        print(f"failed seeds: {failed}")
    if args.json:
        record = {k: getattr(report, k) for k in
                  ("task", "variant", "action_mode", "episodes", "successes", "success_rate", "seeds")}
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(record, indent=2))
        print(f"wrote {path}")
    return 0


def cmd_collect(args) -> int:
    from pact_rl.data.record import collect

    report = collect(args.task, out=args.out, episodes=args.episodes, variant=args.variant,
                     action_mode=args.action_mode, seed=args.seed, cameras=tuple(args.cameras),
                     image_size=args.image_size, progress=True)
    print(f"wrote {report.written} episodes ({report.frames} frames) to {report.root}; "
          f"discarded {report.discarded} failed expert episodes"
          + (f" (seeds {report.discarded_seeds})" if report.discarded_seeds else ""))
    return 0


def cmd_dataset_info(args) -> int:
    from pact_rl.data.lerobot import open_dataset

    info = open_dataset(args.root).summary()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"dataset:  {info['root']} (LeRobot {info['codebase_version']})")
    print(f"episodes: {info['episodes']}   frames: {info['frames']}   fps: {info['fps']}")
    print(f"cameras:  {', '.join(info['cameras']) or '-'}")
    print(f"tasks ({len(info['tasks'])}):")
    for t in info["tasks"]:
        print(f"  - {t}")
    print("features:")
    for k, f in info["features"].items():
        print(f"  {k:<32} {f['dtype']:<8} {f['shape']}")
    return 0


def cmd_tasks(args) -> int:
    from pact_rl.envs import ACTION_MODES, CAMERAS, TASKS, VARIANTS

    print("tasks:        " + ", ".join(TASKS))
    print("variants:     " + ", ".join(VARIANTS))
    print("cameras:      " + ", ".join(CAMERAS))
    print("action modes: " + ", ".join(ACTION_MODES))
    return 0


def _option(raw: str) -> tuple[str, object]:
    key, sep, value = raw.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {raw!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def check_timeouts(command: str, deadline_s: float, timeout_s: float | None) -> float:
    """The VLM socket timeout of ``--timeout-s`` (default: the deadline), checked against
    ``--deadline-s``: a request's socket timeout never exceeds its review deadline."""
    if not deadline_s > 0:
        raise SystemExit(f"pact-rl {command}: error: --deadline-s: expected a positive number of seconds, "
                         f"got {deadline_s:g}")
    if timeout_s is None:
        return deadline_s
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) or not 0 < timeout_s <= deadline_s:
        raise SystemExit(f"pact-rl {command}: error: --timeout-s: expected a positive number of seconds "
                         f"no larger than --deadline-s ({deadline_s:g}), got {timeout_s!r}")
    return timeout_s


def cmd_evaluate(args) -> int:
    from pact_rl.collectors.evaluate import EvalConfig, evaluate

    proposer_options = dict(args.proposer_option or [])
    if args.proposer == "scripted":
        proposer_options = {"noise": args.noise, "bad_prob": args.bad_prob,
                            "bad_scale": args.bad_scale, **proposer_options}
    extra = dict(args.reviewer_option or [])
    timeout_s = check_timeouts("evaluate", args.deadline_s, extra.pop("timeout_s", args.timeout_s))
    reviewer_options = {}
    if args.reviewer == "vlm":
        reviewer_options = {"base_url": args.base_url, "model": args.model,
                            "api_key_env": args.api_key_env or None, "timeout_s": timeout_s}
    reviewer_options.update(extra)
    try:
        cfg = EvalConfig(task=args.task, protocol=args.protocol, proposer=args.proposer,
                         proposer_options=proposer_options, reviewer=args.reviewer,
                         reviewer_options=reviewer_options, episodes=args.episodes, seed=args.seed,
                         workers=args.workers, out=args.out, record=args.record,
                         max_steps=args.max_steps, variant=args.variant, cameras=tuple(args.cameras),
                         image_size=args.image_size, action_mode=args.action_mode,
                         inputs=args.inputs, max_resamples=args.max_resamples,
                         deadline_s=args.deadline_s, progress=not args.quiet)
        info = evaluate(cfg)
    except (ValueError, TypeError) as e:
        raise SystemExit(f"pact-rl evaluate: error: {e}") from None
    a = info["aggregate"]
    lo, hi = a["wilson_95"]
    print(f"task={args.task} protocol={args.protocol} episodes={a['episodes']} seeds={info['seeds'][0]}.."
          f"{info['seeds'][-1]}")
    print(f"reviewer: {reviewer_label(info['reviewer'])}")
    if info.get("precision") is not None:
        print(f"precision: {info['precision']['reason']}")
    print(f"success {a['successes']}/{a['episodes']} = {a['success_rate']:.1%}  95% Wilson [{lo:.1%}, {hi:.1%}]")
    mah = a["mean_approved_horizon"]
    ppd = a["proposals_per_decision"]
    print(f"decisions={a['decisions']} mean approved horizon="
          f"{'-' if mah is None else f'{mah:.2f}'} proposals/decision={'-' if ppd is None else f'{ppd:.2f}'}")
    print(f"terminations: {a['terminations']}  technical faults: {a['technical_faults']}")
    print(f"wrote {Path(args.out) / 'eval_info.json'}")
    return 0


def reviewer_label(reviewer: dict | None) -> str:
    """One line naming a reviewer record (``eval_info.json`` → ``reviewer``) and whether it is
    privileged."""
    if reviewer is None:
        return "none (fixed prefix, no review)"
    config = ", ".join(f"{k}={v!r}" for k, v in reviewer["config"].items())
    flag = ("  [PRIVILEGED: reads simulator state no deployed reviewer has]" if reviewer["privileged"]
            else "  [not privileged]")
    return f"{reviewer['class']}({config}){flag}"


def _evaluation_line(e: dict) -> str:
    """One recorded evaluation (``record.json`` → ``evaluation``): task, protocol, successes/episodes,
    rate, 95% Wilson interval, then the variant, seeds and reviewer where recorded."""
    rate, ci = e.get("success_rate"), e.get("wilson_95")
    k, n = e.get("successes"), e.get("episodes")
    counts = isinstance(k, int) and isinstance(n, int) and n > 0
    if rate is None and counts:
        rate = k / n
    if not ci and counts:
        from pact_rl.envs.experts.evaluate import wilson_interval

        ci = wilson_interval(k, n)
    parts = [str(e.get(key)) for key in ("task", "protocol") if e.get(key) is not None]
    if rate is not None:
        parts.append(f"{'?' if k is None else k}/{'?' if n is None else n} = {rate:.1%}")
    if ci:
        parts.append(f"95% Wilson [{ci[0]:.1%}, {ci[1]:.1%}]")
    if not parts:
        return json.dumps(e)
    extra = [str(e["variant"])] if e.get("variant") else []
    seeds = e.get("seeds")
    if isinstance(seeds, (list, tuple)) and seeds:
        extra.append(f"seeds {min(seeds)}..{max(seeds)}")
    if "reviewer" in e:
        extra.append(f"reviewer {e['reviewer'] or 'none'}" + (" (privileged)" if e.get("privileged") else ""))
    return " ".join(parts) + (f" ({', '.join(extra)})" if extra else "")


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


WALL_TIME_KEYS = ("wall_time_s", "wall_s", "elapsed_s", "train_wall_s")  # record.json, seconds


def record_summary(record: dict) -> list[str]:
    """Lines summarizing a shipped checkpoint's training record (``pact_rl.pretrained.info``):
    training (steps, windows seen, model, wall time, commit), dataset (env, episodes, seeds) and
    every recorded evaluation; parts the record lacks are left out."""
    ds, train_config = record.get("dataset") or {}, record.get("train_config") or {}
    model, train = train_config.get("model") or {}, train_config.get("train") or {}
    step = record.get("step")
    parts = [f"step {step}"] if step is not None else []
    batch = train.get("batch_size")
    if isinstance(step, int) and isinstance(batch, int):
        parts.append(f"{step * batch:,} windows (batch {batch})")
    parts += [f"{k} {model[k]}" for k in ("preset", "variant", "allocation") if model.get(k) is not None]
    wall = next((record[k] for k in WALL_TIME_KEYS if isinstance(record.get(k), (int, float))), None)
    if wall is not None:
        parts.append(f"wall time {_duration(wall)}")
    if isinstance(record.get("runs"), int) and record["runs"] > 1:
        parts.append(f"{record['runs']} invocations (resumed)")
    commit = record.get("commit")
    parts.append((f"commit {commit[:12]}" + (" (dirty tree)" if record.get("dirty") else "")) if commit
                 else "commit unknown")
    lines = [f"trained: {', '.join(parts)}"]
    data = []
    env = ds.get("env") or {}
    if env:
        data.append(" ".join(str(env[k]) for k in ("task", "variant", "action_mode") if env.get(k)))
    if ds.get("episodes") is not None:
        data.append(f"{ds['episodes']} episodes ({ds.get('train_episodes', '?')} train / "
                    f"{ds.get('val_episodes', '?')} val)")
    seeds = ds.get("episode_seeds") or []
    if seeds:
        data.append(f"seeds {min(seeds)}..{max(seeds)}")
    if data:
        lines.append(f"dataset: {', '.join(d for d in data if d)}")
    evals = record.get("evaluation")
    evals = [evals] if isinstance(evals, dict) else (evals or [])
    return lines + ([f"eval: {_evaluation_line(e)}" for e in evals] or ["eval: none recorded"])


def _folder_size(folder: Path) -> tuple[int, int]:
    files = [f for f in folder.rglob("*") if f.is_file()]
    return len(files), sum(f.stat().st_size for f in files)


def reviewer_summary(folder: Path) -> str:
    """A shipped reviewer folder (``<checkpoint>/reviewer/``): its input condition and weights dtype
    where ``reviewer.json`` says, file count and total size."""
    count, size = _folder_size(folder)
    parts = []
    try:
        meta = json.loads((folder / "reviewer.json").read_text())
    except (OSError, json.JSONDecodeError):
        parts.append("no readable reviewer.json")
    else:
        parts += [f"inputs {meta['inputs']}"] if isinstance(meta, dict) and meta.get("inputs") else []
        parts += [str(meta["weights_dtype"])] if isinstance(meta, dict) and meta.get("weights_dtype") else []
    parts += [f"{count} file{'s' if count != 1 else ''}", f"{size / 1e6:.1f} MB"]
    return f"reviewer/ ({', '.join(parts)})"


def cmd_pretrained_list(args) -> int:
    from pact_rl import pretrained

    names = pretrained.list(root=args.root)
    if args.json:
        print(json.dumps({n: pretrained.info(n, root=args.root) for n in names}, indent=2))
        return 0
    if not names:
        print("no shipped checkpoints (searched " + ", ".join(map(str, pretrained.roots(args.root))) + ")")
        return 0
    for n in names:
        folder = pretrained.path(n, root=args.root)
        size = _folder_size(folder)[1]
        dtype = pretrained.policy_info(n, root=args.root).get("weights_dtype", "?")
        print(f"{n}  {dtype}  {size / 1e6:.1f} MB  {folder}")
        try:
            record = pretrained.info(n, root=args.root)
        except (OSError, json.JSONDecodeError) as e:
            print(f"  no readable training record ({folder / 'record.json'}: {e.__class__.__name__})")
        else:
            for line in record_summary(record):
                print(f"  {line}")
        if (folder / "reviewer").is_dir():  # optional: a learned reviewer of this policy (pretrained.reviewer)
            print(f"  reviewer: {reviewer_summary(folder / 'reviewer')}")
    return 0


def cmd_pretrained_info(args) -> int:
    from pact_rl import pretrained

    try:
        print(json.dumps(pretrained.info(args.name, root=args.root), indent=2))
    except ValueError as e:
        raise SystemExit(f"pact-rl pretrained info: error: {e}") from None
    return 0


# ---------------------------------------------------------------------------- training recipes
RECIPE_COMMANDS = {"train-codec": "train_codec", "train-wam": "train_wam", "train-reviewer": "train_reviewer"}
RECIPES_ENV_VAR = "PACT_RL_RECIPES"


def recipes_dir() -> Path:
    """Where the ``train-*`` commands find the recipes: ``$PACT_RL_RECIPES`` when set, else the
    ``recipes/`` folder of the source checkout this package runs from (the recipes are scripts, not
    part of the installed package)."""
    env = os.environ.get(RECIPES_ENV_VAR)
    return Path(env) if env else Path(__file__).resolve().parents[1] / "recipes"


class _RecipeHelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The recipe's description and the config epilog as written; a flag's default where it has one."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if ("%(default)" not in text and action.option_strings and d is not None and d is not False
                and d is not argparse.SUPPRESS and d != []):
            text += " (default: %(default)s)"
        return text


def _flatten(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict) and v:
            yield from _flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def recipe_defaults(module, name: str) -> tuple[Path, dict | None]:
    """(path, defaults) of a recipe's default config: its ``DEFAULT_CONFIG`` file (else
    ``recipes/<name>.json``), completed and validated through its ``config_from_dict`` /
    ``config_to_dict`` when it has them; ``None`` when there is no such file."""
    path = Path(getattr(module, "DEFAULT_CONFIG", None) or recipes_dir() / f"{name}.json")
    if not path.is_file():
        return path, None
    d = json.loads(path.read_text())
    to_dict, from_dict = getattr(module, "config_to_dict", None), getattr(module, "config_from_dict", None)
    if callable(to_dict) and callable(from_dict):
        try:
            d = to_dict(from_dict(d))
        except (TypeError, ValueError):
            pass  # the recipe itself reports a bad default file when it runs
    return path, d


def recipe_epilog(module, name: str) -> str:
    """Every config key of a recipe with its default, as ``--help`` lists them."""
    path, d = recipe_defaults(module, name)
    if d is None:
        return f"config defaults: no default config file ({path})"
    rows = list(_flatten(d))
    width = max((len(k) for k, _ in rows), default=0)
    return "\n".join([f"config keys and their defaults ({path});",
                      "--config FILE replaces the file, --set KEY=VALUE overrides one key (VALUE as JSON, else a string):",
                      *(f"  {k:<{width}} = {json.dumps(v)}" for k, v in rows)])


def recipe_parser(module, name: str, prog: str) -> argparse.ArgumentParser:
    """The recipe's own parser (its ``build_parser()``) named ``prog``, its ``--help`` ending with
    every config key's default."""
    parser = module.build_parser()
    parser.prog = prog
    parser.formatter_class = _RecipeHelpFormatter
    epilog = recipe_epilog(module, name)
    parser.epilog = f"{parser.epilog}\n\n{epilog}" if parser.epilog else epilog
    return parser


def load_recipe(name: str, *, prog: str | None = None):
    """Import ``recipes/<name>.py`` (``recipes_dir()``) as module ``name``, as the recipe tests do. A
    missing recipe is a ``SystemExit`` naming the path looked at (``prog`` names the command)."""
    path = recipes_dir() / f"{name}.py"
    if not path.is_file():
        raise SystemExit(f"{prog or 'pact-rl'}: error: no recipe {path}: the train-* commands run the recipes of "
                         f"a source checkout (pip install -e . from it, or set {RECIPES_ENV_VAR} to its "
                         f"recipes/ folder)")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses resolve string annotations through sys.modules
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return module


def run_recipe(command: str, argv: list[str]) -> int:
    """``pact-rl train-*``: the recipe's ``cli(argv, parser)`` on the arguments as given, with the
    recipe's own ``build_parser()`` named ``pact-rl <command>`` (:func:`recipe_parser`)."""
    prog = f"pact-rl {command}"
    module = load_recipe(RECIPE_COMMANDS[command], prog=prog)
    entry, build = getattr(module, "cli", None), getattr(module, "build_parser", None)
    if not (callable(entry) and callable(build)):
        raise SystemExit(f"{prog}: error: {module.__file__} needs cli(argv, parser) and build_parser()")
    result = entry(list(argv), parser=recipe_parser(module, RECIPE_COMMANDS[command], prog))
    return result if isinstance(result, int) and not isinstance(result, bool) else 0


def cmd_recipe(args) -> int:
    return run_recipe(args.command, args.recipe_argv)


def cmd_diagnose_policy(args) -> int:
    """``pact-rl diagnose-policy``: ``recipes/diagnose_policy.py``'s ``main`` on the arguments as given."""
    load_recipe("diagnose_policy").main(args.recipe_argv, prog="pact-rl diagnose-policy")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pact-rl", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demo", help="the shipped model closed-loop with Proposal Review and Full: recordings, "
                                    "a forecast-vs-reality sheet, a plot, a table (--expert: a scripted expert episode)",
                       description="Runs the shipped model closed-loop with Proposal Review and with Full on the "
                                   "same seeds (pact_rl.demo.run_demo); --expert runs a task's scripted expert "
                                   "instead (a rerun .rrd and a PNG contact sheet).")
    from pact_rl.collectors.planner import PROTOCOLS as _PROTOCOLS
    from pact_rl.envs import ACTION_MODES, CAMERAS, TASKS, VARIANTS
    from pact_rl.precision import add_bf16_argument

    p.add_argument("--expert", action="store_true", help="run the task's scripted expert instead of the model")
    p.add_argument("--task", default="transfer_cube", choices=TASKS)
    p.add_argument("--seed", type=int, default=0, help="env seed (of the first episode; episode i: seed + i)")
    p.add_argument("--out", default="runs/demo", help="output directory (default: runs/demo)")
    g = p.add_argument_group("the model demo (default)")
    g.add_argument("--episodes", type=int, default=None, help="episodes per protocol (default 2)")
    g.add_argument("--protocols", nargs="+", default=None, choices=_PROTOCOLS, help="default: pr full")
    g.add_argument("--checkpoint", default=None, help="policy: a shipped name or a checkpoint folder "
                                                      "(default tiny-transfer-cube)")
    g.add_argument("--reviewer-checkpoint", default=None,
                   help="learned reviewer folder or shipped policy name (default: the one shipped with --checkpoint)")
    g.add_argument("--workers", type=int, default=None, help="env workers (default min(episodes, 2))")
    g.add_argument("--max-steps", type=int, default=None, help="episode step limit (default 400)")
    g.add_argument("--quiet", action="store_true", help="no progress bars")
    add_bf16_argument(g, default=None, help="the policy's bf16 autocast: auto (default: bf16 only where the CPU "
                                            "computes it natively, AMX or AVX512_BF16), true, false")
    g = p.add_argument_group("the scripted-expert demo (--expert)")
    g.add_argument("--variant", default=None, choices=VARIANTS, help="default clean")
    g.add_argument("--action-mode", default=None, choices=ACTION_MODES, help="default joint")
    g.add_argument("--cameras", nargs="+", default=None, choices=CAMERAS, help="default: all")
    g.add_argument("--image-size", type=int, default=None, help="default 96")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("experts", help="scripted-expert success table over seeds")
    _env_args(p, cameras=False)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--json", default=None, help="write the success record to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_experts)

    p = sub.add_parser("collect", help="record expert demonstrations as a LeRobot v3.0 dataset")
    _env_args(p)
    p.add_argument("--episodes", type=int, required=True, help="successful episodes to write")
    p.add_argument("--out", required=True, help="new dataset directory (must not exist or be empty)")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("dataset", help="inspect LeRobot datasets")
    dsub = p.add_subparsers(dest="dataset_command", required=True, metavar="COMMAND")
    q = dsub.add_parser("info", help="episodes, frames, fps, cameras, tasks and feature shapes")
    q.add_argument("root")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=cmd_dataset_info)

    from pact_rl.collectors.proposers import PROPOSERS
    from pact_rl.envs import CAMERAS

    p = sub.add_parser("evaluate", help="closed-loop evaluation (PR / full / fixed12 / fixed6); "
                                        "writes eval_info.json")
    _env_args(p, cameras=False)
    p.add_argument("--protocol", required=True, choices=("pr", "full", "fixed12", "fixed6"))
    p.add_argument("--proposer", default="scripted", choices=sorted(PROPOSERS),
                   help="a registered proposer (pact_rl.collectors.proposers.register_proposer)")
    p.add_argument("--proposer-option", type=_option, action="append", metavar="KEY=VALUE",
                   help="extra proposer factory argument (JSON value), repeatable; policy: "
                        "checkpoint=PATH or a shipped name (pact-rl pretrained list), bf16=auto|true|false "
                        "(default auto: bf16 only where the CPU computes it natively)")
    p.add_argument("--noise", type=float, default=0.02, help="scripted: Gaussian noise std")
    p.add_argument("--bad-prob", type=float, default=0.0, help="scripted: bad-proposal probability")
    p.add_argument("--bad-scale", type=float, default=0.3, help="scripted: bad-proposal offset std")
    p.add_argument("--reviewer", default="none", choices=("replay", "vlm", "learned", "none"),
                   help="learned: --reviewer-option checkpoint=PATH or a shipped policy name (tiny-transfer-cube)")
    p.add_argument("--base-url", default=None, help="vlm: OpenAI-compatible API root")
    p.add_argument("--model", default=None, help="vlm: model name")
    p.add_argument("--api-key-env", default="OPENAI_API_KEY",
                   help="vlm: environment variable with the API key ('' for none)")
    p.add_argument("--timeout-s", type=float, default=None,
                   help="vlm: socket timeout of one request, at most --deadline-s (default: the deadline)")
    p.add_argument("--reviewer-option", type=_option, action="append", metavar="KEY=VALUE",
                   help="extra reviewer argument (JSON value), repeatable, e.g. token_field=max_tokens "
                        "temperature=0 max_tokens=4096 for vlm")
    p.add_argument("--inputs", default="previews", choices=("previews", "current_only", "copied_current"))
    p.add_argument("--max-resamples", type=int, default=3)
    p.add_argument("--deadline-s", type=float, default=30.0,
                   help="deadline of each review request, from when it starts (seconds)")
    run_args(p, max_steps=400)
    p.add_argument("--out", required=True, help="output directory (eval_info.json, recordings/)")
    p.add_argument("--record", action="store_true", help="a rerun .rrd per episode")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("pretrained", help="shipped policy checkpoints (load by name: pact_rl.pretrained.load)")
    psub = p.add_subparsers(dest="pretrained_command", required=True, metavar="COMMAND")
    root_help = "look names up only here (default: $PACT_RL_PRETRAINED, then the installed package's folder)"
    q = psub.add_parser("list", help="each shipped checkpoint with its training and evaluation summary")
    q.add_argument("--root", default=None, help=root_help)
    q.add_argument("--json", action="store_true", help="print every training record as JSON")
    q.set_defaults(func=cmd_pretrained_list)
    q = psub.add_parser("info", help="one checkpoint's training record (record.json)")
    q.add_argument("name")
    q.add_argument("--root", default=None, help=root_help)
    q.set_defaults(func=cmd_pretrained_info)

    p = sub.add_parser("tasks", help="list the registered tasks and their options")
    p.set_defaults(func=cmd_tasks)

    what = {"train-codec": "train the image codec", "train-wam": "train the world-action model",
            "train-reviewer": "train a reviewer"}
    for command, name in RECIPE_COMMANDS.items():  # every argument goes to the recipe as it is
        p = sub.add_parser(command, add_help=False, help=f"{what[command]}: recipes/{name}.py, same flags and "
                                                         f"--set KEY=VALUE overrides (--help: config defaults)")
        p.set_defaults(func=cmd_recipe, recipe_argv=[], forward_argv=True)

    p = sub.add_parser("diagnose-policy", add_help=False,
                       help="why a trained policy fails: teacher-forced along the expert vs closed loop beside it "
                            "(recipes/diagnose_policy.py, same flags; --help lists them)")
    p.set_defaults(func=cmd_diagnose_policy, recipe_argv=[], forward_argv=True)

    from pact_rl.collectors.diagnostics import add_diagnose_review_parser

    add_diagnose_review_parser(sub)  # pact-rl diagnose-review PROPOSALS_DIR --reviewer replay|vlm
    from pact_rl.collectors.harvest import add_harvest_parser

    add_harvest_parser(sub)  # pact-rl harvest-proposals --proposer policy --proposer-option checkpoint=...
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # the command line, as records keep it
    if getattr(args, "forward_argv", False):  # pact-rl train-*: the recipe parses its own arguments
        args.recipe_argv = extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

"""The ``pact-rl`` command line.

Subcommands:

* ``demo`` — the main job: the shipped model ``tiny-transfer-cube`` closed-loop with Proposal Review
  (its learned reviewer) and with Full on the same seeds; writes each protocol's ``eval_info.json``
  and rerun recordings, a "forecast vs reality" sheet and a protocol plot, and prints the table
  (``pact_rl.demo``); ``demo --expert``: a task's scripted expert, a rerun recording (``.rrd``) and a
  PNG contact sheet of the episode;
* ``experts`` — expert success over seeds with a 95% Wilson interval;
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

Conventions every subcommand keeps:

* ``--help`` shows each flag's default, and builds without importing torch, mujoco or dm_control
  (choices come from ``pact_rl.envs.constants``, ``pact_rl.collectors.controller``, ...; a registry
  users extend, like the proposers, is checked when the flag is read);
* ``--json [FILE]``: the command's JSON record, printed to stdout in place of the table, or written
  to ``FILE`` beside the table;
* ``--api-key-env none``: a VLM server without API keys;
* a user error is one line on stderr, ``pact-rl <cmd>: error: <field>: expected …, got …``, exit
  status 2 (``pact_rl.errors``); ``--debug`` (anywhere on the line) or ``PACT_RL_DEBUG=1`` shows its
  traceback instead.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import sys
from pathlib import Path

from pact_rl.errors import UsageError, UsageExit

DEBUG_ENV_VAR = "PACT_RL_DEBUG"


# ---------------------------------------------------------------------------- parsers and help
class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """A flag's default appended to its help where it has one (not for ``None`` or ``[]``: unset
    by default; nor for a switch that takes no value, ``--quiet``, ``--no-preflight``: the switch
    itself is the change)."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if ("%(default)" not in text and action.option_strings and action.nargs != 0 and d is not None
                and d is not argparse.SUPPRESS and d != []):
            text += " (default: %(default)s)"
        return text


class RawHelpFormatter(argparse.RawDescriptionHelpFormatter, HelpFormatter):
    """:class:`HelpFormatter` with the description and epilog as written (the recipes' docstrings
    and config tables)."""


_CHOICE = re.compile(r"^invalid choice: (?P<got>.+?) \(choose from (?P<choices>.*)\)$")
_TYPE = re.compile(r"^invalid (?P<type>\w+) value: (?P<got>.+)$")
_TYPE_WORDS = {"int": "an integer", "float": "a number"}


def error_line(message: str) -> str:
    """argparse's error ``message`` in the ``<field>: expected …, got …`` form where it has a known
    shape (an invalid choice or number); other messages as argparse wrote them."""
    field, sep, rest = message.partition(": ")
    if not (sep and field.startswith("argument ")):
        return message
    field = field[len("argument "):]
    m = _CHOICE.match(rest)
    if m:
        return f"{field}: expected one of {m['choices'].replace(chr(39), '')}, got {m['got']}"
    m = _TYPE.match(rest)
    if m and m["type"] in _TYPE_WORDS:
        return f"{field}: expected {_TYPE_WORDS[m['type']]}, got {m['got']}"
    return f"{field}: {rest}"


class CommandParser(argparse.ArgumentParser):
    """The parser of every ``pact-rl`` command: :class:`HelpFormatter` by default, and a bad
    command line is one line on stderr, ``<prog>: error: <field>: expected …, got …`` (no usage
    block: ``--help`` has it), exit status 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        line = f"{self.prog}: error: {error_line(message)}"
        print(line, file=sys.stderr)
        raise UsageExit(line)


def int_at_least(low: int):
    """An ``argparse`` type: an integer >= ``low``."""

    def parse(raw: str) -> int:
        try:
            value = int(raw)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {raw!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
        return value

    return parse


def out_folder(raw: str) -> str:
    """An ``argparse`` type: an output folder, new or existing, but not a file."""
    if Path(raw).exists() and not Path(raw).is_dir():
        raise argparse.ArgumentTypeError(f"expected a folder (new or existing), got {raw}, which is a file")
    return raw


class OneProtocol(argparse.Action):
    """``evaluate --protocol`` / ``--protocols`` (the demo's spelling): ``nargs="+"`` that keeps
    exactly one protocol, and refuses several in one line (one run writes one ``--out``)."""

    def __call__(self, parser, namespace, values, option_string=None):
        if len(values) != 1:
            raise argparse.ArgumentError(self, f"expected one protocol (one per run and --out; pact-rl demo "
                                               f"--protocols runs several), got {len(values)}: {' '.join(values)}")
        setattr(namespace, self.dest, values[0])


def proposer_name(raw: str) -> str:
    """An ``argparse`` type: a registered proposer. Checked when the flag is read, not listed as
    choices: users register their own (and the registry imports torch)."""
    from pact_rl.collectors.proposers import PROPOSERS

    if raw not in PROPOSERS:
        raise argparse.ArgumentTypeError(
            f"expected a registered proposer ({', '.join(sorted(PROPOSERS))}; "
            f"pact_rl.collectors.proposers.register_proposer adds one), got {raw!r}")
    return raw


INPUTS_HELP = ("what the reviewer sees besides the instruction and the current frames: previews (request h "
               "gets the forecast frames at checkpoints 4..h), current_only (no previews), copied_current "
               "(the current frame in place of every preview); the reviewer-input conditions of the "
               "FA/FR diagnostics")

NO_API_KEY = "none"  # the one spelling of "this server needs no API key" (--api-key-env none)


def api_key_env(raw: str) -> str | None:
    """An ``argparse`` type: the environment variable holding the API key, ``None`` for
    ``--api-key-env none`` (any case; ``''`` too, as before)."""
    return None if raw.strip().lower() in (NO_API_KEY, "") else raw


API_KEY_ENV_HELP = (f"vlm: the environment variable holding the API key (read once, at start); "
                    f"{NO_API_KEY} for a server that needs no key")


def add_vlm_arguments(p: argparse.ArgumentParser) -> None:
    """The VLM reviewer's flags ``evaluate`` and ``diagnose-review`` share: the server, the model,
    the API key's variable and the socket timeout (checked against ``--deadline-s`` by
    :func:`check_timeouts`)."""
    p.add_argument("--base-url", default=None, help="vlm: OpenAI-compatible API root, e.g. http://127.0.0.1:8000/v1")
    p.add_argument("--model", default=None, help="vlm: the model name the server serves")
    p.add_argument("--api-key-env", default="OPENAI_API_KEY", type=api_key_env, help=API_KEY_ENV_HELP)
    p.add_argument("--timeout-s", type=float, default=None,
                   help="vlm: socket timeout of one request, at most --deadline-s (default: the deadline)")


def add_json_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--json [FILE]``, the same in every subcommand: ``what`` as JSON, printed to stdout in place
    of the table (no FILE), or written to FILE beside the table. The value lands as ``True`` or the
    path (:func:`emit_json`)."""
    p.add_argument("--json", nargs="?", const=True, default=None, metavar="FILE",
                   help=f"{what} as JSON: without FILE printed to stdout instead of the table, with FILE "
                        f"written there (the table still printed)")


def emit_json(record, where) -> None:
    """Print ``record`` as JSON (``where`` is ``True``) or write it to the file ``where``."""
    text = json.dumps(record, indent=2)
    if where is True:
        print(text)
        return
    path = Path(where)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(f"wrote {path}")


IMAGE_SIZE_HELP = "side of the square camera images, in pixels"


def _env_args(p: argparse.ArgumentParser, *, cameras: bool = True) -> None:
    from pact_rl.envs.constants import ACTION_MODES, CAMERAS, MIN_IMAGE_SIZE, VARIANTS
    from pact_rl.envs.registry import TASKS

    p.add_argument("--task", default="transfer_cube", choices=TASKS, help="the bimanual task (pact-rl tasks)")
    p.add_argument("--variant", default="clean", choices=VARIANTS,
                   help="clean, or randomized (colours, lighting, distractors, camera jitter, wider placement)")
    p.add_argument("--action-mode", default="joint", choices=ACTION_MODES,
                   help="joint: 14-D joint targets; ee: 16-D end-effector poses reached through IK")
    p.add_argument("--seed", type=int, default=0, help="env seed of the first episode (episode i: seed + i)")
    if cameras:
        p.add_argument("--cameras", nargs="+", default=list(CAMERAS), choices=CAMERAS, help="the cameras rendered")
        p.add_argument("--image-size", type=int_at_least(MIN_IMAGE_SIZE), default=96, help=IMAGE_SIZE_HELP)


def run_args(p: argparse.ArgumentParser, *, max_steps: int) -> None:
    """The episode-run flags ``evaluate`` and ``harvest-proposals`` share (``--quiet`` included;
    ``--out`` is each command's own)."""
    from pact_rl.envs.constants import CAMERAS, MIN_IMAGE_SIZE

    p.add_argument("--episodes", type=int_at_least(1), default=10,
                   help="episodes, on env seeds seed .. seed + episodes - 1")
    p.add_argument("--workers", type=int_at_least(1), default=1, help="env worker processes running episodes at once")
    p.add_argument("--cameras", nargs="+", default=["top"], choices=CAMERAS,
                   help="the cameras rendered: what the proposer and the reviewer see")
    p.add_argument("--image-size", type=int_at_least(MIN_IMAGE_SIZE), default=96, help=IMAGE_SIZE_HELP)
    p.add_argument("--max-steps", type=int_at_least(1), default=max_steps, help="episode step limit (50 Hz env steps)")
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

        try:
            run_demo(task=args.task, seed=args.seed, episodes=args.episodes, protocols=args.protocols,
                     checkpoint=args.checkpoint, reviewer_checkpoint=args.reviewer_checkpoint,
                     workers=args.workers, max_steps=args.max_steps, out=args.out, bf16=args.bf16,
                     progress=not args.quiet)
        except (ValueError, TypeError, FileNotFoundError) as e:
            raise SystemExit(f"pact-rl demo: error: {e}") from None
        return 0

    from pact_rl.demo import DEFAULT_TASK

    args.task = args.task or DEFAULT_TASK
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

    report = evaluate_expert(args.task, variant=args.variant, action_mode=args.action_mode,
                             episodes=args.episodes, seed=args.seed, progress=not args.quiet)
    record = {k: getattr(report, k) for k in
              ("task", "variant", "action_mode", "episodes", "successes", "success_rate", "seeds")}
    if args.json is True:
        emit_json(record, True)
        return 0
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
        emit_json(record, args.json)
    return 0


def cmd_collect(args) -> int:
    from pact_rl.data.record import collect

    report = collect(args.task, out=args.out, episodes=args.episodes, variant=args.variant,
                     action_mode=args.action_mode, seed=args.seed, cameras=tuple(args.cameras),
                     image_size=args.image_size, action_noise=args.action_noise,
                     noise_seed=args.noise_seed, progress=True)
    noise = f" with action noise σ={args.action_noise:g} rad" if args.action_noise else ""
    print(f"wrote {report.written} episodes ({report.frames} frames){noise} to {report.root}; "
          f"discarded {report.discarded} failed expert episodes"
          + (f" (seeds {report.discarded_seeds})" if report.discarded_seeds else ""))
    return 0


def recorded_env(root) -> dict | None:
    """The ``env`` record of a dataset ``pact-rl collect`` wrote (``meta/pact_rl.json``, the
    ``pact_rl.data.record.SIM_META`` a LeRobot-written dataset lacks), else ``None``."""
    try:
        env = json.loads((Path(root) / "meta" / "pact_rl.json").read_text()).get("env")
    except (OSError, ValueError, AttributeError):
        return None
    return env if isinstance(env, dict) else None


def recorded_dagger(root) -> dict | None:
    """The ``dagger`` record of a dataset ``collect_dagger`` wrote (the policy its rollouts ran,
    and per episode its seed, success and re-plans), else ``None``."""
    try:
        rec = json.loads((Path(root) / "meta" / "pact_rl.json").read_text()).get("dagger")
    except (OSError, ValueError, AttributeError):
        return None
    return rec if isinstance(rec, dict) else None


def env_task(env: dict) -> str:
    """``task variant action_mode`` of an ``env`` record."""
    return " ".join(str(env[k]) for k in ("task", "variant", "action_mode") if env.get(k))


def env_line(env: dict) -> str:
    """``task variant action_mode`` of an ``env`` record, with its action noise where it has one."""
    line = env_task(env)
    sigma = env.get("action_noise")
    if isinstance(sigma, (int, float)) and not isinstance(sigma, bool) and sigma > 0:
        line += f", action noise σ={sigma:g} rad"
    return line


def cmd_dataset_info(args) -> int:
    from pact_rl.data.lerobot import open_dataset

    info = open_dataset(args.root).summary()
    env = recorded_env(args.root)
    if env is not None:  # recorded by pact-rl collect: the task, and the action noise of the recording
        info["env"] = env
    dagger = recorded_dagger(args.root)
    if dagger is not None:  # collect_dagger's rollouts: the policy that acted, the expert's labels
        from pact_rl.collectors.dagger import replan_summary

        info["dagger"] = dagger
        info["dagger_summary"] = replan_summary(dagger)
    if args.json is True:
        emit_json(info, True)
        return 0
    print(f"dataset:  {info['root']} (LeRobot {info['codebase_version']})")
    if env is not None:
        print(f"recorded: {env_task(env)}")
        sigma = env.get("action_noise")
        if isinstance(sigma, (int, float)) and not isinstance(sigma, bool):  # recorded since --action-noise
            print("noise:    " + (f"action noise σ={sigma:g} rad per arm joint (noise seed "
                                  f"{env.get('noise_seed', 0)}; the executed commands in sim.action)"
                                  if sigma > 0 else "none (the expert's commands as executed)"))
    if dagger is not None:
        eps = dagger.get("episodes") or []
        print(f"dagger:   rollouts of {dagger.get('policy')} (Full, {len(eps)} episodes, "
              f"{sum(bool(e.get('success')) for e in eps)} successes, {sum(len(e.get('replans') or []) for e in eps)} "
              "expert re-plans); action = the expert's label, sim.action = the policy's command")
        summary = info["dagger_summary"]
        if summary["replans"]:
            print("  re-plans by cause:   " + ", ".join(f"{r} {n}" for r, n in summary["replans"].items()))
        if summary["failures_by_cause"]:
            print("  failures by where they first left the plan: "
                  + ", ".join(f"{r} {n}" for r, n in summary["failures_by_cause"].items()))
    print(f"episodes: {info['episodes']}   frames: {info['frames']}   fps: {info['fps']}")
    print(f"cameras:  {', '.join(info['cameras']) or '-'}")
    print(f"tasks ({len(info['tasks'])}):")
    for t in info["tasks"]:
        print(f"  - {t}")
    print("features:")
    for k, f in info["features"].items():
        print(f"  {k:<32} {f['dtype']:<8} {f['shape']}")
    if args.json:
        emit_json(info, args.json)
    return 0


def cmd_tasks(args) -> int:
    from pact_rl.envs.constants import ACTION_MODES, CAMERAS, VARIANTS
    from pact_rl.envs.registry import TASKS

    print("tasks:        " + ", ".join(TASKS))
    print("variants:     " + ", ".join(VARIANTS))
    print("cameras:      " + ", ".join(CAMERAS))
    print("action modes: " + ", ".join(ACTION_MODES))
    return 0


def _option(raw: str) -> tuple[str, str]:
    """``KEY=VALUE`` as ``(key, value)`` with the value as typed: it is parsed against the signature
    of the factory it goes to (``pact_rl.options.check_options``: ``bf16=False`` is ``False``)."""
    key, sep, value = raw.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {raw!r}")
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
    from pact_rl.collectors.evaluate import EvalConfig, all_reviews_faulted, check_reviewer_options, evaluate
    from pact_rl.collectors.proposers import check_proposer_options

    proposer_options = dict(args.proposer_option or [])
    if args.proposer == "scripted":
        proposer_options = {"noise": args.noise, "bad_prob": args.bad_prob,
                            "bad_scale": args.bad_scale, **proposer_options}
    reviewer_options = {}
    if args.reviewer == "vlm":
        reviewer_options = {"base_url": args.base_url, "model": args.model, "api_key_env": args.api_key_env or None}
    reviewer_options.update(args.reviewer_option or [])
    try:
        # KEY=VALUE read against the factory's signature: a typo or a misread value stops here
        proposer_options = check_proposer_options(args.proposer, proposer_options, what="--proposer-option")
        if args.reviewer != "none":
            reviewer_options = check_reviewer_options(args.reviewer, reviewer_options, what="--reviewer-option")
        elif reviewer_options:
            raise ValueError(f"--reviewer-option: --reviewer none takes no options, got {', '.join(reviewer_options)}")
        timeout_s = check_timeouts("evaluate", args.deadline_s, reviewer_options.pop("timeout_s", args.timeout_s))
        if args.reviewer == "vlm":
            reviewer_options["timeout_s"] = timeout_s
        cfg = EvalConfig(task=args.task, protocol=args.protocol, proposer=args.proposer,
                         proposer_options=proposer_options, reviewer=args.reviewer,
                         reviewer_options=reviewer_options, episodes=args.episodes, seed=args.seed,
                         workers=args.workers, out=args.out, record=args.record,
                         max_steps=args.max_steps, variant=args.variant, cameras=tuple(args.cameras),
                         image_size=args.image_size, action_mode=args.action_mode,
                         inputs=args.inputs, max_resamples=args.max_resamples,
                         on_exhausted=args.on_exhausted, hold_steps=args.hold_steps,
                         deadline_s=args.deadline_s, progress=not args.quiet, overwrite=args.overwrite,
                         preflight=args.preflight, allow_task_mismatch=args.allow_task_mismatch)
        info = evaluate(cfg)
    except UsageError:
        raise  # main prints it, the library's field named by its flag (task -> --task)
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
    if args.protocol == "pr" and args.on_exhausted != "abort":
        print(f"on exhausted budgets ({args.on_exhausted}): fallbacks {a['fallbacks']} in "
              f"{a['episodes_with_fallback']} episode(s)")
    checkpoint = info["provenance"]["checkpoint"]
    if checkpoint is not None and checkpoint["task"] is None:
        print(f"task: {checkpoint['task_check']}")
    print(f"wrote {Path(args.out) / 'eval_info.json'}")
    if all_reviews_faulted(info):
        print(f"pact-rl evaluate: error: every review faulted ({a['technical_faults']} technical faults): the "
              f"reviewer never answered; see the exceptions in {Path(args.out) / 'eval_info.json'}", file=sys.stderr)
        return 1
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
    precision = e.get("precision")
    if isinstance(precision, dict) and isinstance(precision.get("bf16"), bool):
        extra.append("bf16 autocast" if precision["bf16"] else "fp32")
    cpu = (e.get("provenance") or {}).get("cpu")
    if isinstance(cpu, dict) and cpu.get("model"):
        extra.append(f"{cpu['model']} ({cpu.get('capability', '?')})")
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
        data.append(env_line(env))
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
    if args.json is True:
        emit_json({n: pretrained.info(n, root=args.root) for n in names}, True)
        return 0
    if not names:
        print("no shipped checkpoints (searched " + ", ".join(map(str, pretrained.roots(args.root))) + ")")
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
    if args.json:
        emit_json({n: pretrained.info(n, root=args.root) for n in names}, args.json)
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
    """The recipe's own parser (its ``build_parser()``: every flag, default and group) as a
    :class:`CommandParser` named ``prog`` (defaults in ``--help``, one-line errors), its ``--help``
    ending with every config key's default."""
    own = module.build_parser()
    epilog = recipe_epilog(module, name)
    return CommandParser(prog=prog, description=own.description, parents=[own], add_help=False,
                         formatter_class=RawHelpFormatter,
                         epilog=f"{own.epilog}\n\n{epilog}" if own.epilog else epilog)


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


HARVEST_HELP = ("run w/o-PR episodes and save random decisions with decoded previews and replay labels "
                "(the review diagnostic set)")


def harvest_parser() -> argparse.ArgumentParser:
    """``pact-rl harvest-proposals``' parser (``pact_rl.collectors.harvest.add_harvest_parser``),
    built only when that command runs: its module needs torch, the other commands' parsers do not."""
    from pact_rl.collectors.harvest import add_harvest_parser

    sub = CommandParser(prog="pact-rl").add_subparsers(dest="command", required=True)
    return add_harvest_parser(sub)


def cmd_harvest_proposals(args) -> int:
    """``pact-rl harvest-proposals``: its own parser (:func:`harvest_parser`) on the arguments as given."""
    inner = harvest_parser().parse_args(args.recipe_argv)
    inner.argv = args.argv  # the whole command line, as the harvest record keeps it
    return inner.func(inner)


def build_parser() -> argparse.ArgumentParser:
    """Every subcommand's parser. Imports no torch, mujoco, dm_control or torchrl: the choices come
    from light constants modules, and the commands whose parsers need those (train-*,
    diagnose-policy, harvest-proposals) build theirs when they run."""
    parser = CommandParser(prog="pact-rl", description=(
        "PACT-WAM on TorchRL: the demo, scripted experts, LeRobot datasets, training, closed-loop "
        "evaluation with Proposal Review, diagnostics. `pact-rl COMMAND --help` lists a command's flags "
        "and defaults."))
    parser.add_argument("--debug", action="store_true",
                        help=f"a user error shows its traceback instead of one line (also {DEBUG_ENV_VAR}=1; "
                             f"accepted anywhere on the command line)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo_help = ("the shipped model closed-loop with Proposal Review and Full: recordings, a forecast-vs-reality "
                 "sheet, a plot, a table (--expert: a scripted expert episode)")
    p = sub.add_parser("demo", help=demo_help,
                       description="Runs the shipped model closed-loop with Proposal Review and with Full on the "
                                   "same seeds (pact_rl.demo.run_demo); --expert runs a task's scripted expert "
                                   "instead (a rerun .rrd and a PNG contact sheet).")
    from pact_rl.collectors.controller import PROTOCOLS
    from pact_rl.envs.constants import ACTION_MODES, CAMERAS, MIN_IMAGE_SIZE, VARIANTS
    from pact_rl.envs.registry import TASKS
    from pact_rl.precision import add_bf16_argument

    p.add_argument("--expert", action="store_true", help="run the task's scripted expert instead of the model")
    p.add_argument("--task", default=None, choices=TASKS,
                   help="the bimanual task (pact-rl tasks; default: the one --checkpoint was trained on, "
                        "transfer_cube for --expert)")
    p.add_argument("--seed", type=int, default=0, help="env seed (of the first episode; episode i: seed + i)")
    p.add_argument("--out", default="runs/demo", type=out_folder,
                   help="output folder (<protocol>/eval_info.json, recordings, the sheet and the plot)")
    g = p.add_argument_group("the model demo (default)")
    g.add_argument("--episodes", type=int_at_least(1), default=None, help="episodes per protocol (default 2)")
    g.add_argument("--protocols", "--protocol", nargs="+", default=None, choices=PROTOCOLS, metavar="PROTOCOL",
                   help=f"the protocols ({', '.join(PROTOCOLS)}) to run, each on the same seeds, one folder each "
                        f"under --out (default: pr full; --protocol is the same flag)")
    g.add_argument("--checkpoint", default=None, help="policy: a shipped name or a checkpoint folder "
                                                      "(default tiny-transfer-cube)")
    g.add_argument("--reviewer-checkpoint", default=None,
                   help="learned reviewer folder or shipped policy name (default: the one shipped with --checkpoint)")
    g.add_argument("--workers", type=int_at_least(1), default=None, help="env workers (default min(episodes, 2))")
    g.add_argument("--max-steps", type=int_at_least(1), default=None, help="episode step limit (default 400)")
    g.add_argument("--quiet", action="store_true", help="no progress bars")
    add_bf16_argument(g, default=None, help="the policy's bf16 autocast: auto (default: bf16 only where the CPU "
                                            "computes it natively, AMX or AVX512_BF16), true, false")
    g = p.add_argument_group("the scripted-expert demo (--expert)")
    g.add_argument("--variant", default=None, choices=VARIANTS, help="the task variant (default clean)")
    g.add_argument("--action-mode", default=None, choices=ACTION_MODES,
                   help="the expert's action mode: joint or ee (default joint)")
    g.add_argument("--cameras", nargs="+", default=None, choices=CAMERAS,
                   help="the cameras recorded (default: all)")
    g.add_argument("--image-size", type=int_at_least(MIN_IMAGE_SIZE), default=None,
                   help=f"{IMAGE_SIZE_HELP} (default 96)")
    p.set_defaults(func=cmd_demo)

    what = "scripted-expert success over seeds with a 95% Wilson interval"
    p = sub.add_parser("experts", help=what.replace("%", "%%"), description=f"The {what}.")
    _env_args(p, cameras=False)
    p.add_argument("--episodes", type=int_at_least(1), default=100, help="episodes (env seeds seed, seed + 1, ...)")
    add_json_argument(p, "the success record (task, variant, action_mode, episodes, successes, success_rate, seeds)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_experts)

    what = "record scripted-expert demonstrations as a LeRobot v3.0 dataset"
    p = sub.add_parser("collect", help=what,
                       description=f"{what[0].upper()}{what[1:]}; failed expert episodes are discarded and counted.")
    _env_args(p)
    p.add_argument("--episodes", type=int_at_least(1), required=True, help="successful episodes to write")
    p.add_argument("--out", required=True, help="the new dataset folder (must not exist, or be empty)")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="SIGMA",
                   help="DART-style noise-injected demonstrations (joint mode): the env executes the expert's "
                        "command plus N(0, SIGMA^2) noise per arm joint, in radians (grippers clean), while the "
                        "action column records the clean command (the expert's plan at that step, through IK "
                        "from the perturbed joints) and sim.action the executed one; meta/pact_rl.json "
                        "records SIGMA. 0: no noise")
    p.add_argument("--noise-seed", type=int_at_least(0), default=0,
                   help="seed of the action noise (each episode's noise: this seed and its episode_seed)")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("dataset", help="inspect LeRobot datasets", description="Inspect local LeRobot datasets.")
    dsub = p.add_subparsers(dest="dataset_command", required=True, metavar="COMMAND")
    what = "episodes, frames, fps, cameras, tasks and feature shapes of a LeRobot v3.0 dataset"
    q = dsub.add_parser("info", help=what, description=f"The {what}.")
    q.add_argument("root", help="the dataset folder (the one holding meta/info.json)")
    add_json_argument(q, "the summary")
    q.set_defaults(func=cmd_dataset_info)

    from pact_rl.collectors.review import INPUT_CONDITIONS

    what = "closed-loop evaluation of a proposer under one protocol (pr / full / fixed12 / fixed6) on fixed seeds"
    p = sub.add_parser("evaluate", help=f"{what}; writes eval_info.json",
                       description=f"The {what}; writes <out>/eval_info.json (every episode's decisions and the "
                                   f"aggregates) and, with --record, one rerun recording per episode.")
    _env_args(p, cameras=False)
    p.add_argument("--protocol", "--protocols", required=True, nargs="+", choices=PROTOCOLS, action=OneProtocol,
                   metavar="PROTOCOL",
                   help="pr: execute the reviewed prefix (Proposal Review); full / fixed12 / fixed6: execute the "
                        "first 16 / 12 / 6 actions of every chunk, no review. One protocol per run and --out "
                        "(pact-rl demo --protocols runs several); --protocols is the same flag")
    p.add_argument("--proposer", default="scripted", type=proposer_name,
                   help="a registered proposer: scripted (the expert plus noise), policy (a trained PACT-WAM), "
                        "or one added with pact_rl.collectors.proposers.register_proposer")
    p.add_argument("--proposer-option", type=_option, action="append", metavar="KEY=VALUE",
                   help="proposer factory argument, read as its parameter's type (bools: true/false/yes/no/1/0), "
                        "repeatable; an unknown key is refused; policy: "
                        "checkpoint=PATH or a shipped name (pact-rl pretrained list), bf16=auto|true|false "
                        "(default auto: bf16 only where the CPU computes it natively), steps=N (Euler steps, 10), "
                        "temperature=T (the sampler's starting noise N(0, T^2), 1)")
    p.add_argument("--noise", type=float, default=0.02,
                   help="scripted: std of the Gaussian noise added to every expert action")
    p.add_argument("--bad-prob", type=float, default=0.0,
                   help="scripted: probability that a proposal goes wrong part-way (a drifting offset)")
    p.add_argument("--bad-scale", type=float, default=0.3, help="scripted: std of a bad proposal's offset")
    p.add_argument("--reviewer", default="none", choices=("replay", "vlm", "learned", "none"),
                   help="who reviews each proposal under pr: replay (replays the prefix on the simulator; "
                        "privileged), vlm (an OpenAI-compatible vision-language model server), learned (a "
                        "trained reviewer: --reviewer-option checkpoint=PATH or a shipped policy name, "
                        "tiny-transfer-cube), none (the fixed-prefix protocols)")
    add_vlm_arguments(p)
    p.add_argument("--reviewer-option", type=_option, action="append", metavar="KEY=VALUE",
                   help="reviewer argument, read as its parameter's type, repeatable, e.g. token_field=max_tokens "
                        "temperature=0 max_tokens=4096 for vlm")
    p.add_argument("--inputs", default="previews", choices=INPUT_CONDITIONS, help=INPUTS_HELP)
    p.add_argument("--max-resamples", type=int_at_least(0), default=3,
                   help="pr: fresh proposals after one with k = 0 (vetoed or withheld) before the episode aborts "
                        "as a failure")
    p.add_argument("--on-exhausted", default="abort", choices=("abort", "best", "hold"),
                   help="pr: what a decision does once 1 + --max-resamples proposals went unapproved: abort (end the "
                        "episode as a failure, the paper's rule), best (execute the proposal whose first "
                        "non-approved checkpoint is latest, up to it; hold if none approves h=4), hold (repeat the "
                        "last executed command for --hold-steps policy steps, then re-plan)")
    p.add_argument("--hold-steps", type=int, default=4, choices=(4, 8, 12, 16),
                   help="pr, --on-exhausted hold/best: policy steps a hold lasts (4: the shortest prefix PR "
                        "executes; 16: a whole chunk)")
    p.add_argument("--deadline-s", type=float, default=30.0,
                   help="deadline of each review request, from when it starts (seconds)")
    run_args(p, max_steps=400)
    p.add_argument("--out", required=True, type=out_folder, help="output folder (eval_info.json, recordings/)")
    p.add_argument("--record", action="store_true", help="a rerun .rrd per episode")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier run's results in --out (default: refuse when --out holds eval_info.json)")
    p.add_argument("--no-preflight", dest="preflight", action="store_false",
                   help="pr: skip the one review request sent before the first episode to check that the "
                        "reviewer answers")
    p.add_argument("--allow-task-mismatch", action="store_true",
                   help="evaluate a policy on a task other than the training task its checkpoint records")
    p.set_defaults(func=cmd_evaluate)

    what = "shipped policy checkpoints (load by name: pact_rl.pretrained.load)"
    p = sub.add_parser("pretrained", help=what, description=f"The {what}.")
    psub = p.add_subparsers(dest="pretrained_command", required=True, metavar="COMMAND")
    root_help = "look names up only here (default: $PACT_RL_PRETRAINED, then the installed package's folder)"
    what = "each shipped checkpoint with its training and evaluation summary"
    q = psub.add_parser("list", help=what, description=f"Lists {what}.")
    q.add_argument("--root", default=None, help=root_help)
    add_json_argument(q, "every checkpoint's training record, by name")
    q.set_defaults(func=cmd_pretrained_list)
    what = "one checkpoint's training record (record.json), printed as JSON"
    q = psub.add_parser("info", help=what, description=f"Prints {what}.")
    q.add_argument("name", help="a shipped checkpoint name (pact-rl pretrained list)")
    q.add_argument("--root", default=None, help=root_help)
    q.set_defaults(func=cmd_pretrained_info)

    what = "the registered tasks, variants, cameras and action modes"
    p = sub.add_parser("tasks", help=f"list {what}", description=f"Lists {what}.")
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
    # pact-rl harvest-proposals --proposer policy --proposer-option checkpoint=... (harvest_parser())
    p = sub.add_parser("harvest-proposals", add_help=False, help=f"{HARVEST_HELP}; --help lists the flags")
    p.set_defaults(func=cmd_harvest_proposals, recipe_argv=[], forward_argv=True)
    return parser


def _subcommand(parser: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The (innermost) subparser ``args`` was parsed by: ``pact-rl dataset info``'s for
    ``dataset info``."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, subs[0].dest, None) if subs else None
        if name is None:
            return parser
        parser = subs[0].choices[name]


def _flag_names(parser: argparse.ArgumentParser) -> dict[str, str]:
    """``dest -> the flag a user types`` (its first long option; a positional's name)."""
    names = {}
    for a in parser._actions:
        longs = [o for o in a.option_strings if o.startswith("--")] or a.option_strings
        names[a.dest] = longs[0] if longs else (a.metavar if isinstance(a.metavar, str) else a.dest)
    return names


def _debug(argv: list[str]) -> tuple[list[str], bool]:
    """``argv`` without ``--debug`` (accepted anywhere: a recipe's arguments never see it), and
    whether it, or ``$PACT_RL_DEBUG`` (any value but ``0`` or empty), asks for tracebacks."""
    rest = [a for a in argv if a != "--debug"]
    return rest, len(rest) < len(argv) or os.environ.get(DEBUG_ENV_VAR, "").strip() not in ("", "0")


def main(argv: list[str] | None = None) -> int:
    """``pact-rl``: parse, run the subcommand. A user error (:class:`pact_rl.errors.UsageError`, a
    :class:`~pact_rl.data.lerobot.DatasetFormatError`, a command's ``SystemExit`` with a message)
    is one line on stderr and ``SystemExit`` status 2 (:class:`~pact_rl.errors.UsageExit`);
    ``--debug`` / ``PACT_RL_DEBUG=1`` re-raise it with its traceback. Anything else is a bug and
    keeps its traceback."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    argv, debug = _debug(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    args.argv = list(argv)  # the command line, as records keep it
    command = _subcommand(parser, args)
    if getattr(args, "forward_argv", False):  # pact-rl train-*: the recipe parses its own arguments
        args.recipe_argv = extra
    elif extra:
        command.error(f"unrecognized arguments: {' '.join(extra)}")
    from pact_rl.data.lerobot import DatasetFormatError

    try:
        return args.func(args)
    except (UsageError, DatasetFormatError) as e:
        if debug:
            raise
        field = getattr(e, "field", None)
        text = str(e)
        if field is not None and not field.startswith("-"):  # the library's name -> the flag that sets it
            text = f"{_flag_names(command).get(field, field)}{text[len(field):]}"
        line = f"{command.prog}: error: {text}"
    except SystemExit as e:  # a command's own one-line refusal: the same status as the rest
        if debug or not isinstance(e.code, str) or isinstance(e, UsageExit):
            raise
        line = e.code
    print(line, file=sys.stderr)
    raise UsageExit(line) from None


if __name__ == "__main__":
    sys.exit(main())

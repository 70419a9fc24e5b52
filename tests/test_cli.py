"""The pact-rl command line: subcommands, the experts table/JSON record and the demo outputs."""

import json
import subprocess
import sys

import pytest

from pact_rl.cli import main
from pact_rl.envs.experts.evaluate import wilson_interval


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "pact_rl.cli", "--help"], capture_output=True,
                         text=True, check=True).stdout
    for sub in ("demo", "experts", "collect", "dataset", "tasks", "evaluate", "diagnose-review", "pretrained",
                "train-codec", "train-wam", "train-reviewer"):
        assert sub in out


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_experts_json(tmp_path, capsys):
    path = tmp_path / "r.json"
    assert main(["experts", "--task", "transfer_cube", "--episodes", "2", "--seed", "3",
                 "--json", str(path), "--quiet"]) == 0
    record = json.loads(path.read_text())
    assert set(record) == {"task", "variant", "action_mode", "episodes", "successes",
                           "success_rate", "seeds"}
    assert record["seeds"] == [3, 4] and record["episodes"] == 2
    assert record["success_rate"] == record["successes"] / 2
    assert "95% Wilson" in capsys.readouterr().out


def test_experts_rejects_unknown_task(capsys):
    with pytest.raises(SystemExit):
        main(["experts", "--task", "nope"])
    assert "transfer_cube" in capsys.readouterr().err


# --------------------------------------------------------------------------- help, naming
def test_build_parser_imports_no_heavy_module():
    """--help stays fast: building every parser imports no torch, mujoco, dm_control or torchrl."""
    code = ("import sys, pact_rl.cli; pact_rl.cli.build_parser(); "
            "print(sorted(m for m in ('torch', 'mujoco', 'dm_control', 'torchrl', 'tensordict') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def _every_parser():
    """Every parser a ``pact-rl`` command uses: the subparsers (nested ones too) and the ones the
    train-*, diagnose-policy and harvest-proposals commands build when they run."""
    import argparse

    from pact_rl import cli

    parsers, stack = [], [cli.build_parser()]
    while stack:
        p = stack.pop()
        parsers.append(p)
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                stack.extend(a.choices.values())
    parsers.append(cli.harvest_parser())
    for command, name in cli.RECIPE_COMMANDS.items():
        prog = f"pact-rl {command}"
        parsers.append(cli.recipe_parser(cli.load_recipe(name, prog=prog), name, prog))
    parsers.append(cli.load_recipe("diagnose_policy").build_parser("pact-rl diagnose-policy"))
    return parsers


def test_every_flag_has_help_and_every_help_shows_defaults():
    import argparse

    parsers = _every_parser()
    progs = {p.prog for p in parsers}
    for prog in ("pact-rl evaluate", "pact-rl dataset info", "pact-rl harvest-proposals", "pact-rl train-wam",
                 "pact-rl diagnose-policy", "pact-rl diagnose-review", "pact-rl pretrained list"):
        assert prog in progs, prog
    for p in parsers:
        if not p._actions:  # the stand-ins of the commands that build their parser when they run
            continue
        assert issubclass(p.formatter_class, argparse.ArgumentDefaultsHelpFormatter), p.prog
        formatter = p._get_formatter()
        for a in p._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            if isinstance(a, argparse._SubParsersAction):
                for choice in a._choices_actions:
                    assert choice.help and choice.help.strip(), f"{p.prog} {choice.dest}"
                continue
            assert a.help and a.help.strip(), f"{p.prog} {a.option_strings or a.dest}: no help"
            if a.option_strings and a.nargs != 0 and a.default not in (None, [], argparse.SUPPRESS):
                assert "default" in formatter._get_help_string(a), f"{p.prog} {a.option_strings}: default not shown"
        p.format_help()  # every help string formats (a stray % would raise here)


def test_evaluate_help_explains_inputs(capsys):
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for words in ("previews (request h gets the forecast frames at checkpoints 4..h)", "current_only (no previews)",
                  "copied_current (the current frame in place of every preview)", "(default: previews)"):
        assert words in text, words


def test_protocol_and_protocols_are_one_flag_in_evaluate_and_demo():
    from pact_rl.cli import build_parser

    for flag in ("--protocol", "--protocols"):
        assert build_parser().parse_args(["evaluate", flag, "fixed6", "--out", "o"]).protocol == "fixed6"
        assert build_parser().parse_args(["demo", flag, "pr", "fixed12"]).protocols == ["pr", "fixed12"]


def test_json_means_the_same_in_every_subcommand(tmp_path, capsys):
    from pact_rl.cli import build_parser

    commands = (["experts"], ["dataset", "info", "D"], ["pretrained", "list"], ["diagnose-review", "D", "--reviewer",
                                                                                 "replay"])
    helps, parsers = set(), {p.prog: p for p in _every_parser() if p._actions}
    for argv in commands:
        assert build_parser().parse_args([*argv, "--json"]).json is True  # stdout, in place of the table
        assert build_parser().parse_args([*argv, "--json", "r.json"]).json == "r.json"  # a file, beside the table
        assert build_parser().parse_args(argv).json is None
        prog = "pact-rl " + " ".join(argv[:2] if argv[0] in ("dataset", "pretrained") else argv[:1])
        helps.add(next(a for a in parsers[prog]._actions if a.dest == "json").help.split(" as JSON: ")[1])
    assert len(helps) == 1, helps  # what differs is only what the record holds
    assert main(["pretrained", "list", "--root", str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {}  # nothing but the JSON record
    assert main(["pretrained", "list", "--root", str(tmp_path), "--json", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    assert "no shipped checkpoints" in out and f"wrote {tmp_path / 'r.json'}" in out
    assert json.loads((tmp_path / "r.json").read_text()) == {}


def test_no_api_key_has_one_spelling(monkeypatch):
    from pact_rl.cli import API_KEY_ENV_HELP, build_parser

    for argv in (["evaluate", "--protocol", "pr", "--out", "o"], ["diagnose-review", "D", "--reviewer", "vlm"]):
        for raw in ("none", "NONE", ""):
            assert build_parser().parse_args([*argv, "--api-key-env", raw]).api_key_env is None
        assert build_parser().parse_args([*argv, "--api-key-env", "MY_KEY"]).api_key_env == "MY_KEY"
    assert "none for a server that needs no key" in API_KEY_ENV_HELP
    from pact_rl.modules.reviewers import VLMReviewer

    monkeypatch.delenv("PACT_NO_SUCH_KEY", raising=False)
    with pytest.raises(ValueError, match="--api-key-env none"):
        VLMReviewer("http://127.0.0.1:9/v1", "m", api_key_env="PACT_NO_SUCH_KEY")

"""``pact-rl train-codec`` / ``train-wam`` / ``train-reviewer`` (the training recipes as subcommands:
``--help`` lists the config defaults, arguments and ``--set`` overrides reach the recipe, a missing
recipe is named) and ``pact-rl pretrained list`` (training record, every evaluation, a shipped
reviewer)."""

import json
import re
from pathlib import Path

import pytest

from pact_rl import cli, pretrained
from pact_rl.cli import main

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
COMMANDS = {"train-codec": "train_codec", "train-wam": "train_wam", "train-reviewer": "train_reviewer"}


def _flat(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict) and v:
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


@pytest.mark.parametrize("command", COMMANDS)
def test_help_lists_every_config_key_with_its_default(command, capsys):
    name = COMMANDS[command]
    if not (RECIPES / f"{name}.py").is_file():
        pytest.skip(f"recipes/{name}.py not there yet")
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: pact-rl {command} ") and "--set KEY=VALUE" in out
    assert f"config keys and their defaults ({RECIPES / name}.json)" in out
    lines = out.splitlines()
    defaults = dict(_flat(json.loads((RECIPES / f"{name}.json").read_text())))
    for key, value in defaults.items():
        pattern = re.compile(rf"^  {re.escape(key)} +=")
        line = next((ln for ln in lines if pattern.match(ln)), None)
        assert line is not None, f"{key} missing from --help"
        assert json.loads(line.split("=", 1)[1]) == value, line


def test_help_shows_known_defaults(capsys):
    for command, expected in (("train-codec", r"^  train\.max_steps +\= 5000$"),
                              ("train-wam", r'^  model\.allocation +\= "8:6:2"$')):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert re.search(expected, capsys.readouterr().out, re.M), command


def test_top_level_help_lists_the_train_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for command in (*COMMANDS, "pretrained"):
        assert command in out


def test_recipe_errors_name_the_subcommand(capsys):
    with pytest.raises(SystemExit) as e:
        main(["train-wam", "--codec", "c"])
    assert e.value.code == 2
    assert "pact-rl train-wam: error: --root DATASET is required" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="unknown field 'optim.lrr'") as e:  # --set reaches the recipe's parser
        main(["train-codec", "--root", "x", "--set", "optim.lrr=1"])
    assert e.value.code == 2


def test_missing_recipe_names_the_path(tmp_path, monkeypatch):
    monkeypatch.setenv(cli.RECIPES_ENV_VAR, str(tmp_path))
    for command, name in COMMANDS.items():
        with pytest.raises(SystemExit, match=re.escape(str(tmp_path / f"{name}.py"))):
            main([command, "--root", "x"])


def test_arguments_and_overrides_reach_train_wam(tmp_path, monkeypatch):
    """The recipe's own parser reads the arguments (config file, --set, plain flags), then its
    main(cfg, resume, argv) gets them unchanged (run.json records them)."""
    seen = {}
    load = cli.load_recipe

    def spy(name, **kw):
        module = load(name, **kw)
        module.main = lambda cfg, resume=False, argv=None: seen.update(cfg=cfg, resume=resume, argv=argv)
        return module

    monkeypatch.setattr(cli, "load_recipe", spy)
    config = tmp_path / "wam.json"
    config.write_text(json.dumps({"train": {"batch_size": 8}}))
    argv = ["--config", str(config), "--root", "data/x", "--codec", "c", "--set", "optim.lr=0.0005",
            "--set", "model.variant=action_only", "--max-steps", "7", "--resume"]
    assert main(["train-wam", *argv]) == 0
    cfg = seen["cfg"]
    assert (cfg.train.batch_size, cfg.optim.lr, cfg.model.variant, cfg.train.max_steps) == (8, 5e-4, "action_only", 7)
    assert (cfg.data.root, cfg.model.codec, seen["resume"], seen["argv"]) == ("data/x", "c", True, argv)
    assert cfg.model.allocation == "8:6:2"  # the rest: the recipe's defaults


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from pact_rl.data.record import collect

    root = tmp_path_factory.mktemp("cli_ds") / "transfer_cube"
    collect("transfer_cube", out=root, episodes=2, seed=0, cameras=("top",), image_size=32, vcodec="libx264")
    return root


def test_train_codec_runs_with_set_overrides(dataset, tmp_path, capsys):
    from tests.test_train_codec import TINY

    out = tmp_path / "run"
    assert main(["train-codec", "--root", str(dataset), "--out", str(out), *TINY,
                 "--set", "train.max_steps=2", "--set", "eval.every=0", "--set", "codec.latent_tokens=8"]) == 0
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["step-00000002"]  # train.max_steps=2 (and train.ckpt_every=2) reached the recipe
    from pact_rl.modules.codec import load_codec

    codec = load_codec(out / "checkpoints" / "step-00000002" / "codec")
    assert codec.config.image_size == 32 and codec.config.latent_tokens == 8
    assert "held-out PSNR" in capsys.readouterr().out


# ------------------------------------------------------------------------------ pretrained list
RECORD = {
    "train_config": {"model": {"preset": "tiny", "variant": "joint", "allocation": "8:6:2"},
                     "train": {"batch_size": 32}},
    "step": 100, "commit": "0123456789abcdef", "dirty": False, "runs": 2, "wall_time_s": 4560.0,
    "dataset": {"episodes": 10, "train_episodes": 9, "val_episodes": 1, "episode_seeds": list(range(1000, 1010)),
                "env": {"task": "transfer_cube", "variant": "clean", "action_mode": "joint"}},
    "evaluation": [
        {"task": "transfer_cube", "protocol": "full", "variant": "clean", "episodes": 50, "successes": 6,
         "success_rate": 0.12, "wilson_95": [0.0562, 0.2380], "seeds": [0, 49], "reviewer": None},
        {"task": "transfer_cube", "protocol": "pr", "episodes": 10, "successes": 5, "seeds": [0, 9],
         "reviewer": "replay", "privileged": True}],  # no rate / interval recorded: computed
}


@pytest.fixture
def registry(tmp_path):
    folder = tmp_path / "fake-policy"
    folder.mkdir()
    (folder / "policy.json").write_text(json.dumps({"weights_dtype": "float32"}))
    (folder / "record.json").write_text(json.dumps(RECORD))
    (folder / "weights.safetensors").write_bytes(b"\0" * 1_000_000)
    (tmp_path / "bare").mkdir()
    (tmp_path / "bare" / "policy.json").write_text("{}")  # no record.json
    return tmp_path


def test_pretrained_list_prints_training_and_every_evaluation(registry, capsys):
    assert main(["pretrained", "list", "--root", str(registry)]) == 0
    out = capsys.readouterr().out
    assert f"fake-policy  float32  1.0 MB  {registry / 'fake-policy'}" in out
    assert ("trained: step 100, 3,200 windows (batch 32), preset tiny, variant joint, allocation 8:6:2, "
            "wall time 76.0 min, 2 invocations (resumed), commit 0123456789ab") in out
    assert "dataset: transfer_cube clean joint, 10 episodes (9 train / 1 val), seeds 1000..1009" in out
    assert ("eval: transfer_cube full 6/50 = 12.0% 95% Wilson [5.6%, 23.8%] (clean, seeds 0..49, reviewer none)"
            in out)
    assert "eval: transfer_cube pr 5/10 = 50.0% 95% Wilson [23.7%, 76.3%] (seeds 0..9, reviewer replay (privileged))" in out
    assert "reviewer:" not in out
    assert "bare  ?" in out and "no readable training record" in out


def test_pretrained_list_shows_a_shipped_reviewer(registry, capsys):
    reviewer = registry / "fake-policy" / "reviewer"
    reviewer.mkdir()
    (reviewer / "reviewer.safetensors").write_bytes(b"\0" * 500_000)
    assert main(["pretrained", "list", "--root", str(registry)]) == 0
    assert "  reviewer: reviewer/ (no readable reviewer.json, 1 file, 0.5 MB)" in capsys.readouterr().out
    (reviewer / "reviewer.json").write_text(json.dumps({"inputs": "previews", "weights_dtype": "float32"}))
    assert main(["pretrained", "list", "--root", str(registry)]) == 0
    out = capsys.readouterr().out
    assert "  reviewer: reviewer/ (inputs previews, float32, 2 files, 0.5 MB)" in out
    assert "fake-policy  float32  1.5 MB" in out


def test_pretrained_list_shows_the_shipped_checkpoint_evaluations(monkeypatch, capsys):
    monkeypatch.delenv(pretrained.ENV_VAR, raising=False)
    names = pretrained.list()
    assert "tiny-transfer-cube" in names
    assert main(["pretrained", "list"]) == 0
    out = capsys.readouterr().out
    for name in names:
        record = pretrained.info(name)
        assert f"  trained: step {record['step']}," in out
        evals = record["evaluation"]
        for e in [evals] if isinstance(evals, dict) else evals:
            lo, hi = e["wilson_95"]
            assert (f"eval: {e['task']} {e['protocol']} {e['successes']}/{e['episodes']} = {e['success_rate']:.1%} "
                    f"95% Wilson [{lo:.1%}, {hi:.1%}]") in out


def test_train_commands_use_the_recipes_own_parser(monkeypatch):
    """Issue 19 §5: ``pact-rl train-*`` configure each recipe's ``build_parser()`` (name, config
    defaults in --help) and hand it to ``cli(argv, parser)``; the recipe module's ``argparse`` is
    the real one (no swapped-in shim), and benchmark_train loads train_wam with the one loader."""
    import argparse

    from pact_rl import cli

    for command, name in cli.RECIPE_COMMANDS.items():
        module = cli.load_recipe(name, prog=f"pact-rl {command}")
        assert module.argparse is argparse, command
        parser = cli.recipe_parser(module, name, f"pact-rl {command}")
        own = {a.dest for a in module.build_parser()._actions}
        assert parser.prog == f"pact-rl {command}" and {a.dest for a in parser._actions} == own
        assert "config keys and their defaults" in parser.format_help()
    bt = cli.load_recipe("benchmark_train")
    assert "load_recipe" in bt._train_wam.__code__.co_names
    seen = {}
    module = cli.load_recipe("train_wam")
    monkeypatch.setattr(cli, "load_recipe", lambda name, prog=None: module)
    monkeypatch.setattr(module, "cli", lambda argv, parser: seen.update(argv=argv, prog=parser.prog) or 0)
    assert cli.run_recipe("train-wam", ["--root", "x"]) == 0 and seen == {"argv": ["--root", "x"], "prog": "pact-rl train-wam"}

"""A user error on the ``pact-rl`` command line is one line, ``pact-rl <cmd>: error: <field>:
expected …, got …``, exit status 2, and leaves nothing behind; ``--debug`` / ``PACT_RL_DEBUG=1``
show the traceback (``pact_rl.errors``, ``pact_rl.cli.main``)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pact_rl.cli import main
from pact_rl.data.lerobot import DatasetFormatError
from pact_rl.errors import OutputExistsError, UsageError

ROOT = Path(__file__).resolve().parents[1]


def _tree(path: Path) -> dict:
    """Every file under ``path`` with its bytes (what a refused command must leave as it was)."""
    return {p.relative_to(path): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _setup(tmp_path: Path) -> None:
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("precious")
    (tmp_path / "a_file").write_text("not a folder")
    (tmp_path / "corrupt.json").write_text('{"optim": {"lr": 1e-3,}')


# (argv with {tmp} for tmp_path, the command's prog, what the line must name)
BAD_INPUTS = {
    "collect --episodes -1": (["collect", "--episodes", "-1", "--out", "{tmp}/new"], "collect",
                              r"--episodes: expected an integer >= 1, got -1"),
    "collect --image-size 7": (["collect", "--episodes", "2", "--image-size", "7", "--out", "{tmp}/new"], "collect",
                               r"--image-size: expected an integer >= 8, got 7"),
    "collect --out non-empty": (["collect", "--episodes", "2", "--out", "{tmp}/full"], "collect",
                                r"--out: expected a new or empty folder .*, got .*full, which holds 1 entry"),
    "collect --action-noise -0.1": (["collect", "--episodes", "2", "--action-noise", "-0.1", "--out", "{tmp}/new"],
                                    "collect", r"--action-noise: expected a standard deviation >= 0 in radians, "
                                               r"got -0\.1"),
    "collect --action-noise nan": (["collect", "--episodes", "2", "--action-noise", "nan", "--out", "{tmp}/new"],
                                   "collect", r"--action-noise: expected a standard deviation >= 0 in radians, got nan"),
    "collect --action-noise x": (["collect", "--episodes", "2", "--action-noise", "x", "--out", "{tmp}/new"],
                                 "collect", r"--action-noise: expected a number, got 'x'"),
    "collect --action-noise in ee mode": (["collect", "--episodes", "2", "--action-mode", "ee", "--action-noise",
                                           "0.02", "--out", "{tmp}/new"], "collect",
                                          r"--action-noise: expected 0 with action_mode 'ee' .*, got 0\.02"),
    "dataset info not a dataset": (["dataset", "info", "{tmp}/full"], "dataset info",
                                   r"root: expected a LeRobot v3.0 dataset folder .*, got .*full, which has no "),
    "dataset info missing": (["dataset", "info", "{tmp}/missing"], "dataset info",
                             r"root: expected a LeRobot v3.0 dataset folder .*, got .*missing, which has no "),
    "train-codec --config corrupt": (["train-codec", "--root", "x", "--config", "{tmp}/corrupt.json"], "train-codec",
                                     r"--config: expected a JSON config file, got .*corrupt\.json, which is not "
                                     r"valid JSON \(line 1, column \d+"),
    "train-codec --config missing": (["train-codec", "--root", "x", "--config", "{tmp}/nope.json"], "train-codec",
                                     r"--config: expected a JSON config file, got .*nope\.json, which does not exist"),
    "train-wam --set optim.lrr=1": (["train-wam", "--root", "x", "--codec", "c", "--set", "optim.lrr=1"], "train-wam",
                                    r"--set optim\.lrr: expected a field of optim \(.*\blr\b.*\), "
                                    r"got unknown field 'optim\.lrr'"),
    "diagnose-policy --task foo": (["diagnose-policy", "--task", "foo", "--checkpoint", "c", "--out", "{tmp}/new"],
                                   "diagnose-policy", r"--task: expected one of transfer_cube, .*, got 'foo'"),
    "evaluate --out on a file": (["evaluate", "--protocol", "pr", "--out", "{tmp}/a_file"], "evaluate",
                                 r"--out: expected a folder \(new or existing\), got .*a_file, which is a file"),
    "evaluate --protocols pr full": (["evaluate", "--protocols", "pr", "full", "--out", "{tmp}/new"], "evaluate",
                                     r"--protocol/--protocols: expected one protocol .*, got 2: pr full"),
}


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input_is_one_line_with_status_2_and_nothing_written(case, tmp_path, capsys):
    argv, command, expected = BAD_INPUTS[case]
    _setup(tmp_path)
    before = _tree(tmp_path)
    with pytest.raises(SystemExit) as e:
        main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert e.value.code == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert re.fullmatch(rf"pact-rl {command}: error: {expected}.*", lines[0]), lines[0]
    assert _tree(tmp_path) == before and not (tmp_path / "new").exists()  # nothing created, nothing lost


def test_dataset_info_says_the_same_for_a_missing_folder_and_a_non_dataset(tmp_path, capsys):
    (tmp_path / "plain_dir").mkdir()
    lines = []
    for name in ("plain_dir", "no_such_dir"):
        with pytest.raises(SystemExit):
            main(["dataset", "info", str(tmp_path / name)])
        lines.append(capsys.readouterr().err.replace(name, "ROOT"))
    assert lines[0] == lines[1]


def test_library_refuses_at_the_door(tmp_path):
    """``collect`` checks its arguments before it builds an env or writes anything."""
    from pact_rl.data.record import collect

    with pytest.raises(UsageError, match=r"^episodes: expected an integer >= 1, got 0$"):
        collect("transfer_cube", out=tmp_path / "a", episodes=0)
    with pytest.raises(UsageError, match=r"^image_size: expected an integer >= 8, got 7$"):
        collect("transfer_cube", out=tmp_path / "a", episodes=1, image_size=7)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "keep.txt").write_text("precious")
    with pytest.raises(OutputExistsError, match=r"^out: expected a new or empty folder") as e:
        collect("transfer_cube", out=tmp_path / "b", episodes=1)
    assert isinstance(e.value, FileExistsError)  # what the writer raised before
    assert not (tmp_path / "a").exists() and (tmp_path / "b" / "keep.txt").read_text() == "precious"


def test_debug_shows_the_traceback(tmp_path, monkeypatch):
    argv = ["dataset", "info", str(tmp_path / "missing")]
    with pytest.raises(DatasetFormatError):
        main(["--debug", *argv])
    with pytest.raises(UsageError, match="unknown field 'optim.lrr'"):  # after the subcommand too
        main(["train-wam", "--root", "x", "--codec", "c", "--set", "optim.lrr=1", "--debug"])
    monkeypatch.setenv("PACT_RL_DEBUG", "1")
    with pytest.raises(DatasetFormatError):
        main(argv)
    monkeypatch.setenv("PACT_RL_DEBUG", "0")
    with pytest.raises(SystemExit):
        main(argv)


def test_debug_traceback_from_the_console(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PACT_RL_DEBUG"}
    argv = [sys.executable, "-m", "pact_rl.cli", "dataset", "info", str(tmp_path / "missing")]
    plain = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=ROOT)
    assert plain.returncode == 2 and len(plain.stderr.splitlines()) == 1 and "Traceback" not in plain.stderr
    debug = subprocess.run([*argv, "--debug"], capture_output=True, text=True, env=env, cwd=ROOT)
    assert debug.returncode == 1 and "Traceback (most recent call last)" in debug.stderr
    assert "DatasetFormatError: root: expected a LeRobot v3.0 dataset folder" in debug.stderr


def test_a_bug_keeps_its_traceback(monkeypatch):
    """Only the user-error classes become one line: any other exception propagates as it is."""
    from pact_rl import cli

    def broken(args):
        raise ValueError("a bug, not a user error")

    monkeypatch.setattr(cli, "cmd_tasks", broken)  # build_parser binds the command it finds
    with pytest.raises(ValueError, match="a bug"):
        main(["tasks"])


def test_usage_error_pickles():
    import pickle

    e = pickle.loads(pickle.dumps(OutputExistsError("out", "a new folder", "x, which holds 2 entries")))
    assert isinstance(e, OutputExistsError) and str(e) == "out: expected a new folder, got x, which holds 2 entries"

"""pact_rl.options: KEY=VALUE options read against the factory's signature (issue 23 §2).

Unit tests of each parse rule and of the key checks, then the doors: make_proposer / make_reviewer /
EvalConfig (Python), and ``pact-rl evaluate`` / ``harvest-proposals`` / ``diagnose-review`` (CLI).
Refusals happen before any env starts; the one run that writes ``eval_info.json`` is a 2-step
scripted episode.
"""

import importlib
import json
from pathlib import Path
from typing import Annotated, Literal

import pytest

from pact_rl.cli import main
from pact_rl.collectors.evaluate import EvalConfig, make_reviewer
from pact_rl.collectors.proposers import (PROPOSERS, ScriptedNoisyProposer, check_proposer_options, make_proposer,
                                          proposer_factory, register_proposer)
from pact_rl.options import Option, check_options, forwards_to, option_signature, parse_option_value
from pact_rl.precision import bf16_setting

ev = importlib.import_module("pact_rl.collectors.evaluate")  # the module (the package exports the function)
BF16 = Annotated[bool | str | None, Option(parse=bf16_setting)]


# ------------------------------------------------------------------------------------- values
@pytest.mark.parametrize("raw, want", [("true", True), ("True", True), ("YES", True), ("1", True), ("on", True),
                                       ("false", False), ("False", False), ("No", False), ("0", False),
                                       ("OFF", False), (" no ", False)])
def test_bool_spellings(raw, want):
    assert parse_option_value(raw, bool) is want  # bool("False") is True; this is not


def test_bad_bool_names_key_type_and_value():
    with pytest.raises(ValueError, match=r"^--k: expected a bool \(true/false, 1/0, yes/no, on/off\), got 'maybe'$"):
        parse_option_value("maybe", bool, key="--k")


def test_numbers_and_strings():
    assert parse_option_value("2", int) == 2 and type(parse_option_value("2", int)) is int
    assert parse_option_value("2", float) == 2.0 and type(parse_option_value("2", float)) is float
    assert parse_option_value("1e-3", float) == 0.001
    assert parse_option_value("2", str) == "2"  # a str parameter keeps digits as text
    assert parse_option_value('"max_tokens"', str) == "max_tokens"  # JSON-quoted: unquoted
    with pytest.raises(ValueError, match=r"^steps: expected an int, got '2.5'$"):
        parse_option_value("2.5", int, key="steps")
    with pytest.raises(ValueError, match=r"^noise: expected a number, got 'abc'$"):
        parse_option_value("abc", float, key="noise")


def test_optional_and_unions():
    assert parse_option_value("none", float | None) is None
    assert parse_option_value("NULL", int | None) is None
    assert parse_option_value("0.5", float | None) == 0.5
    assert parse_option_value("5", int | str) == 5 and parse_option_value("x", int | str) == "x"
    with pytest.raises(ValueError, match=r"^t: expected a number or none, got 'warm'$"):
        parse_option_value("warm", float | None, key="t")


def test_literal_choices():
    assert parse_option_value("png", Literal["png", "jpeg"]) == "png"
    assert parse_option_value("2", Literal[1, 2]) == 2
    with pytest.raises(ValueError, match=r"^fmt: expected one of png, jpeg, got 'gif'$"):
        parse_option_value("gif", Literal["png", "jpeg"], key="fmt")


def test_json_containers():
    assert parse_option_value('["top", "left_wrist"]', tuple[str, ...]) == ("top", "left_wrist")
    assert parse_option_value("[1, 2]", list[int]) == [1, 2]
    assert parse_option_value('{"X-A": "b"}', dict[str, str] | None) == {"X-A": "b"}
    with pytest.raises(ValueError, match=r"^h: expected a JSON object or none, got 'x=1'$"):
        parse_option_value("x=1", dict[str, str] | None, key="h")
    with pytest.raises(ValueError, match=r"^c: expected a JSON list, got '\{\}'$"):
        parse_option_value("{}", list, key="c")


def test_without_annotation():
    assert parse_option_value("0.25", default=0.5) == 0.25  # the default's type
    assert parse_option_value("no", default=True) is False
    with pytest.raises(ValueError, match="n: expected an int"):
        parse_option_value("x", default=3, key="n")
    assert parse_option_value("[1, 2]") == [1, 2] and parse_option_value("abc") == "abc"  # JSON, else text
    assert parse_option_value(0.5, default=3) == 0.5  # an inferred type does not check typed values


def test_typed_values_pass_through_or_are_refused():
    assert parse_option_value(2, float) == 2 and parse_option_value(False, bool) is False
    assert parse_option_value(Path("p"), str) == Path("p") and parse_option_value(None, float | None) is None
    with pytest.raises(ValueError, match=r"^steps: expected an int, got True$"):
        parse_option_value(True, int, key="steps")
    with pytest.raises(ValueError, match=r"^noise: expected a number, got '0.1x'$"):
        parse_option_value("0.1x", float, key="noise")
    with pytest.raises(ValueError, match=r"^flag: expected a bool .*, got 1$"):
        parse_option_value(1, bool, key="flag")


def test_annotated_parse_rule():
    assert parse_option_value("False", BF16) is False and parse_option_value("yes", BF16) is True
    assert parse_option_value("AUTO", BF16) == "auto" and parse_option_value(None, BF16) == "auto"
    with pytest.raises(ValueError, match=r"^--proposer-option bf16: expected auto, true or false"):
        parse_option_value("sometimes", BF16, key="--proposer-option bf16")


# --------------------------------------------------------------------------------------- keys
class _Target:
    def __init__(self, base_url: str, *, temperature: float | None = None, retries: int = 2):
        pass


@forwards_to(_Target)
def _factory(*, base_url: str | None = None, **options):
    return _Target(base_url, **options)


@forwards_to("pact_rl.modules.reviewers:ReplayReviewer")
def _by_path(**options):
    raise AssertionError("not built")


def _policy_like(task: str, *, checkpoint: Annotated[str, Option(example="tiny-transfer-cube")], steps: int = 10,
                 bf16: BF16 = "auto", seed: int = 0):
    raise AssertionError("not built")


def test_signature_follows_forwards_to():
    sig = option_signature(_factory)
    assert not sig.open and list(sig.params) == ["base_url", "temperature", "retries"]
    assert sig.params["base_url"].default is None  # the factory's own parameter wins over the target's
    assert "drop_check" in option_signature(_by_path).params  # a "module:attr" target, imported when read
    assert option_signature(lambda **kw: None).open  # **kwargs with no declared target: any key


def test_unknown_key_names_close_matches_and_known_keys():
    with pytest.raises(ValueError) as e:
        check_options(_policy_like, {"checkpoint": "c", "stpes": "2"}, supplied=("task",))
    assert str(e.value) == ("--proposer-option stpes: unknown key; did you mean steps? "
                            "known keys: bf16, checkpoint, seed, steps")
    with pytest.raises(ValueError, match=r"^--reviewer-option zzz: unknown key; known keys: base_url, retries, "
                                         r"temperature$"):
        check_options(_factory, {"zzz": "1"}, what="--reviewer-option")
    with pytest.raises(ValueError, match=r"^proposer_options\.stpes: unknown key; did you mean steps\?"):
        check_options(_policy_like, {"stpes": 2}, what="proposer_options", supplied=("task",))


def test_missing_required_key_names_it_with_an_example():
    with pytest.raises(ValueError) as e:
        check_options(_policy_like, {"steps": "2"}, name="policy proposer", supplied=("task",))
    assert str(e.value) == ("--proposer-option checkpoint: required (policy proposer), "
                            "e.g. checkpoint=tiny-transfer-cube")
    with pytest.raises(ValueError, match=r"^--proposer-option task: required \(_policy_like\); "
                                         r"--proposer-option checkpoint: required"):
        check_options(_policy_like, {})


def test_parsed_values_supplied_and_defaulted_keys():
    got = check_options(_policy_like, {"checkpoint": "c", "steps": "2", "bf16": "no"}, supplied=("task",))
    assert got == {"checkpoint": "c", "steps": 2, "bf16": False} and list(got) == ["checkpoint", "steps", "bf16"]
    with pytest.raises(ValueError, match=r"^--proposer-option task: set by the run itself"):
        check_options(_policy_like, {"task": "insertion", "checkpoint": "c"}, supplied=("task",))
    # a required key the caller passes a default for is never missing
    def needs_seed(*, seed: int):
        ...
    assert check_options(needs_seed, {}, defaults=("seed",)) == {}
    assert check_options(needs_seed, {"seed": "3"}, defaults=("seed",)) == {"seed": 3}


def test_open_factory_accepts_any_key_read_as_json():
    def open_factory(task, **anything):
        ...
    assert check_options(open_factory, {"n": "2", "name": "abc", "flag": "true"}, supplied=("task",)) == \
        {"n": 2, "name": "abc", "flag": True}


def test_the_shipped_factories_expose_their_keys():
    assert set(option_signature(proposer_factory("scripted")).params) >= {"noise", "bad_prob", "bad_scale", "seed"}
    assert not option_signature(proposer_factory("policy")).open  # no **kwargs: every key is checked
    with pytest.raises(ValueError, match=r"known keys: bf16, checkpoint, previews, seed, steps, temperature$"):
        check_proposer_options("policy", {"stpes": "2"})
    assert check_proposer_options("policy", {"checkpoint": "x", "bf16": "False", "steps": "2"}) == \
        {"checkpoint": "x", "bf16": False, "steps": 2}
    for name, key in (("vlm", "temperature"), ("learned", "checkpoint"), ("replay", "drop_check")):
        assert key in option_signature(ev.REVIEWERS[name]).params, name


# ------------------------------------------------------------------------------ Python doors
def test_make_proposer_and_make_reviewer_check_options():
    with pytest.raises(ValueError, match=r"^proposer option nosie: unknown key; did you mean noise\?"):
        make_proposer("scripted", task="transfer_cube", nosie=0.1)
    prop = make_proposer("scripted", task="transfer_cube", noise="0.03", image_size=32)
    assert isinstance(prop, ScriptedNoisyProposer) and prop.noise == 0.03
    with pytest.raises(ValueError, match=r"^reviewer option drop_chek: unknown key; did you mean drop_check"):
        make_reviewer("replay", drop_chek=False)
    reviewer = make_reviewer("replay", drop_check="no")
    try:
        assert reviewer.drop_check is False
    finally:
        reviewer.close()


def test_eval_config_keeps_parsed_options():
    cfg = EvalConfig(task="transfer_cube", protocol="full", proposer="policy",
                     proposer_options={"checkpoint": "tiny-transfer-cube", "bf16": "no", "steps": "2"})
    assert cfg.proposer_options == {"checkpoint": "tiny-transfer-cube", "bf16": False, "steps": 2}
    assert cfg.to_json()["proposer_options"]["bf16"] is False
    cfg = EvalConfig(task="transfer_cube", protocol="pr", reviewer="vlm", deadline_s=10,
                     reviewer_options={"base_url": "http://h/v1", "model": "m", "timeout_s": "5", "temperature": "0"})
    assert cfg.reviewer_options["timeout_s"] == 5.0 and cfg.reviewer_options["temperature"] == 0.0
    with pytest.raises(ValueError, match=r"^proposer_options\.stpes: unknown key; did you mean steps\?"):
        EvalConfig(task="transfer_cube", protocol="full", proposer="policy",
                   proposer_options={"checkpoint": "c", "stpes": 2})
    with pytest.raises(ValueError, match=r"^reviewer_options\.progress_requird: unknown key; "
                                         r"did you mean progress_required\?"):
        EvalConfig(task="transfer_cube", protocol="pr", reviewer="replay", reviewer_options={"progress_requird": False})


# ---------------------------------------------------------------------------------- the CLI
class _Captured(Exception):
    def __init__(self, cfg):
        self.cfg = cfg


@pytest.fixture
def captured(monkeypatch):
    """``pact-rl evaluate`` stops where it would start evaluating; the EvalConfig it built is kept."""

    def stop(cfg):
        raise _Captured(cfg)

    monkeypatch.setattr(ev, "evaluate", stop)

    def run(*argv):
        with pytest.raises(_Captured) as e:
            main(["evaluate", "--protocol", "full", "--episodes", "1", "--out", "unused", *argv])
        return e.value.cfg

    return run


def _refused(argv, tmp_path, match):
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match=match):
        main([*argv, "--out", str(out)])
    assert not out.exists()  # refused before anything ran


@pytest.mark.parametrize("value, want", [("False", False), ("false", False), ("no", False), ("yes", True),
                                         ("TRUE", True), ("auto", "auto")])
def test_cli_bf16_option_is_parsed(captured, value, want):
    cfg = captured("--proposer", "policy", "--proposer-option", "checkpoint=tiny-transfer-cube",
                   "--proposer-option", f"bf16={value}")
    assert cfg.proposer_options == {"checkpoint": "tiny-transfer-cube", "bf16": want}
    assert cfg.to_json()["proposer_options"]["bf16"] == want  # what eval_info.json's config records


def test_cli_bad_bf16_value_is_refused(tmp_path):
    _refused(["evaluate", "--protocol", "full", "--proposer", "policy", "--proposer-option", "checkpoint=c",
              "--proposer-option", "bf16=maybe"], tmp_path,
             r"pact-rl evaluate: error: --proposer-option bf16: expected auto, true or false .*got 'maybe'")


def test_cli_misspelled_and_missing_keys_are_refused(tmp_path):
    base = ["evaluate", "--protocol", "full", "--proposer", "policy"]
    _refused([*base, "--proposer-option", "checkpoint=tiny-transfer-cube", "--proposer-option", "stpes=2"], tmp_path,
             r"--proposer-option stpes: unknown key; did you mean steps\? known keys: bf16, checkpoint, previews, seed, steps, temperature$")
    _refused([*base, "--proposer-option", "chekpoint=tiny-transfer-cube"], tmp_path,
             r"--proposer-option chekpoint: unknown key; did you mean checkpoint\?")
    _refused(base, tmp_path, r"--proposer-option checkpoint: required \(policy proposer\), "
                             r"e\.g\. checkpoint=tiny-transfer-cube$")
    _refused(["evaluate", "--protocol", "full", "--proposer-option", "noise=abc"], tmp_path,
             r"--proposer-option noise: expected a number, got 'abc'$")
    _refused(["evaluate", "--protocol", "full", "--proposer-option", "image_size=32"], tmp_path,
             r"--proposer-option image_size: set by the run itself")


def test_cli_reviewer_options(captured, tmp_path):
    cfg = captured("--protocol", "pr", "--reviewer", "replay", "--reviewer-option", "drop_check=No",
                   "--reviewer-option", "drop_steps=4")
    assert cfg.reviewer_options == {"drop_check": False, "drop_steps": 4}
    cfg = captured("--protocol", "pr", "--reviewer", "vlm", "--base-url", "http://h/v1", "--model", "m",
                   "--deadline-s", "10", "--reviewer-option", "timeout_s=5", "--reviewer-option", "temperature=0",
                   "--reviewer-option", "token_field=max_tokens")
    opts = cfg.reviewer_options
    assert (opts["timeout_s"], opts["temperature"], opts["token_field"]) == (5.0, 0.0, "max_tokens")
    assert type(opts["temperature"]) is float
    cfg = captured("--protocol", "pr", "--reviewer", "learned", "--reviewer-option", "checkpoint=123",
                   "--reviewer-option", "num_threads=1")
    assert cfg.reviewer_options == {"checkpoint": "123", "num_threads": 1}  # a str stays a str
    pr = ["evaluate", "--protocol", "pr"]
    _refused([*pr, "--reviewer", "replay", "--reviewer-option", "drop_chek=false"], tmp_path,
             r"--reviewer-option drop_chek: unknown key; did you mean drop_check")
    _refused([*pr, "--reviewer", "vlm", "--base-url", "http://h/v1", "--model", "m", "--reviewer-option",
              "temprature=0"], tmp_path, r"--reviewer-option temprature: unknown key; did you mean temperature\?")
    _refused([*pr, "--reviewer", "vlm", "--base-url", "http://h/v1", "--model", "m", "--reviewer-option",
              "max_tokens=many"], tmp_path, r"--reviewer-option max_tokens: expected an int, got 'many'$")
    _refused([*pr, "--reviewer", "learned", "--reviewer-option", "checkpont=tiny-transfer-cube"], tmp_path,
             r"--reviewer-option checkpont: unknown key; did you mean checkpoint\?")
    _refused(["evaluate", "--protocol", "full", "--reviewer-option", "x=1"], tmp_path,
             r"--reviewer-option: --reviewer none takes no options, got x$")


def test_cli_eval_info_records_parsed_values(tmp_path):
    """End to end: a registered proposer with a bf16 option; eval_info.json keeps ``false``."""

    @forwards_to(ScriptedNoisyProposer)
    def flagged(task: str, *, bf16: BF16 = "auto", **kwargs):
        return ScriptedNoisyProposer(task, **kwargs)

    register_proposer("options_test", flagged)
    try:
        rc = main(["evaluate", "--protocol", "full", "--proposer", "options_test", "--proposer-option", "bf16=False",
                   "--proposer-option", "noise=0", "--episodes", "1", "--max-steps", "2", "--image-size", "32",
                   "--out", str(tmp_path), "--quiet"])
    finally:
        PROPOSERS.pop("options_test")
    assert rc == 0
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert info["config"]["proposer_options"] == {"bf16": False, "noise": 0.0}


def test_cli_harvest_checks_proposer_options(tmp_path):
    _refused(["harvest-proposals", "--proposer", "policy", "--proposer-option", "checkpoint=tiny-transfer-cube",
              "--proposer-option", "stpes=2"], tmp_path,
             r"pact-rl harvest-proposals: error: --proposer-option stpes: unknown key; did you mean steps\?")
    _refused(["harvest-proposals", "--proposer", "policy", "--proposer-option", "bf16=no"], tmp_path,
             r"--proposer-option checkpoint: required \(policy proposer\), e\.g\. checkpoint=tiny-transfer-cube$")
    _refused(["harvest-proposals", "--proposer", "scripted", "--proposer-option", "bad_prob=often"], tmp_path,
             r"--proposer-option bad_prob: expected a number, got 'often'$")


def test_cli_diagnose_review_checks_reviewer_options(tmp_path):
    missing = str(tmp_path / "no_proposals")
    with pytest.raises(SystemExit, match=r"--reviewer-option drop_chek: unknown key; did you mean drop_check"):
        main(["diagnose-review", missing, "--reviewer", "replay", "--reviewer-option", "drop_chek=false"])
    with pytest.raises(SystemExit, match=r"--reviewer-option base_url: set by the run itself"):
        main(["diagnose-review", missing, "--reviewer", "vlm", "--base-url", "http://h/v1", "--model", "m",
              "--reviewer-option", "base_url=http://other/v1"])
    with pytest.raises(SystemExit, match=r"--reviewer-option temperature: expected a number or none, got 'hot'"):
        main(["diagnose-review", missing, "--reviewer", "vlm", "--base-url", "http://h/v1", "--model", "m",
              "--reviewer-option", "temperature=hot"])

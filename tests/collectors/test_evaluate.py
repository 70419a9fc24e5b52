"""evaluate(): matched fixed seeds across protocols, a complete eval_info.json, fault accounting,
aggregates on known answers, early refusal of bad configurations, rerun recordings, the CLI."""

import json

import numpy as np
import pytest

import importlib

from pact_rl.collectors.evaluate import EvalConfig, evaluate, summarize
from pact_rl.envs import make_env
from pact_rl.envs.experts.evaluate import wilson_interval

from tests.collectors.exec_helpers import HoldProposer, TableReviewer

# the module itself (``pact_rl.collectors.evaluate`` is the function, as the package exports it)
ev = importlib.import_module("pact_rl.collectors.evaluate")

SMALL = dict(task="transfer_cube", image_size=32, max_steps=20, progress=False)
EPISODE_KEYS = {"index", "seed", "episode_seed", "instruction", "success", "steps", "max_stage", "sum_reward",
                "max_reward", "aborted", "diverged", "exception", "termination", "fallbacks", "recording",
                "decisions"}  # fallbacks: the on_exhausted fallbacks an episode executed (test_on_exhausted.py)


def test_same_seeds_across_protocols_and_complete_eval_info(tmp_path):
    infos = {}
    for protocol, reviewer in (("fixed12", None), ("pr", TableReviewer({}, 8))):
        out = tmp_path / protocol
        infos[protocol] = evaluate(protocol=protocol, reviewer=reviewer, episodes=3, seed=5,
                                   workers=2, out=str(out), proposer_options={"noise": 0.01}, **SMALL)
        on_disk = json.loads((out / "eval_info.json").read_text())
        assert on_disk["aggregate"] == infos[protocol]["aggregate"]
        assert not list(out.glob("*.tmp"))  # written atomically
    fixed, pr = infos["fixed12"], infos["pr"]
    assert fixed["seeds"] == pr["seeds"] == [5, 6, 7]
    # every eval_info names its reviewer and says whether it is privileged
    assert fixed["reviewer"] is None and fixed["privileged"] is False
    assert pr["reviewer"] == {"name": None, "class": "TableReviewer", "config": {}, "privileged": False}
    assert pr["privileged"] is False
    for a, b in zip(fixed["episodes"], pr["episodes"]):
        assert set(a) == EPISODE_KEYS
        assert (a["seed"], a["episode_seed"], a["instruction"]) == (b["seed"], b["episode_seed"],
                                                                     b["instruction"])
    # episode i is the episode make_env(seed=seed + i) starts with
    for e in fixed["episodes"]:
        env = make_env("transfer_cube", cameras=("top",), image_size=32, seed=e["seed"])
        assert int(env.reset()["episode_seed"]) == e["episode_seed"]
        env.close()
    # 20 steps: fixed-12 decides at 0 and 12; PR (k = 8) at 0, 8 and 16
    assert [d["step"] for d in fixed["episodes"][0]["decisions"]] == [0, 12]
    assert [d["step"] for d in pr["episodes"][0]["decisions"]] == [0, 8, 16]
    assert all(e["steps"] == 20 and e["termination"] == "timeout" for e in pr["episodes"])
    agg = pr["aggregate"]
    assert agg["episodes"] == 3 and agg["decisions"] == 9
    assert agg["mean_approved_horizon"] == 8.0 and agg["proposals_per_decision"] == 1.0
    assert agg["technical_faults"] == 0 and agg["terminations"]["timeout"] == 3
    assert agg["latency_s"]["proposal"]["n"] == 9 and agg["latency_s"]["review"]["p99"] >= 0
    d = pr["episodes"][0]["decisions"][0]
    assert d["statuses"] == {"4": "A", "8": "A", "12": "R", "16": "R"}
    assert d["attempts"][0]["reasons"]["12"].endswith("blocked at 12")


def test_exhausted_retries_and_exceptions_end_episodes_as_counted_failures(tmp_path):
    # proposals are numbered in call order; 2 episodes, 1 worker
    # episode 0: four valid vetoes -> retry_exhausted; episode 1: four timeouts -> exception
    table = {1: 0, 2: 0, 3: 0, 4: 0, 5: "timeout", 6: "timeout", 7: "timeout", 8: "timeout"}
    info = evaluate(protocol="pr", proposer=HoldProposer(), reviewer=TableReviewer(table, 16),
                    episodes=2, workers=1, out=str(tmp_path), **SMALL)
    e0, e1 = info["episodes"]
    assert (e0["termination"], e0["aborted"], e0["success"], e0["exception"], e0["steps"]) == \
        ("retry_exhausted", True, False, None, 0)
    assert (e1["termination"], e1["aborted"], e1["success"], e1["steps"]) == ("exception", True, False, 0)
    assert e1["exception"].startswith("timeout: scripted timeout on proposal 8")
    assert e0["decisions"][0]["proposals"] == 4 and e0["decisions"][0]["retries"] == 3
    agg = info["aggregate"]
    assert agg["retry_exhausted"] == 1 and agg["exception_terminations"] == 1
    assert agg["technical_faults"] == 4 and agg["success_rate"] == 0.0
    assert agg["mean_approved_horizon"] is None and agg["proposals_per_decision"] == 4.0


def test_policy_crash_is_counted_and_the_run_goes_on(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = ev.make_executor

    def flaky(*args, **kwargs):
        executor = real(*args, **kwargs)
        forward = executor.forward

        def crash_once(td):
            calls["n"] += 1
            if calls["n"] == 3:
                raise RuntimeError("injected policy crash")
            return forward(td)

        executor.forward = crash_once
        return executor

    monkeypatch.setattr(ev, "make_executor", flaky)
    info = evaluate(protocol="full", proposer=HoldProposer(), episodes=2, workers=1, **SMALL)
    e0, e1 = info["episodes"]
    assert e0["termination"] == "exception" and "injected policy crash" in e0["exception"]
    assert e0["steps"] == 2 and e1["termination"] == "timeout" and e1["steps"] == 20
    assert info["aggregate"]["loop_faults"] == 1 and info["aggregate"]["technical_faults"] == 1


def test_summarize_known_answers():
    def dec(k, proposals, faults, lat):
        return {"k": k, "proposals": proposals, "faults": faults, "proposal_latency_s": lat,
                "review_latency_s": 0.0, "attempts": [
                    {"proposal_latency_s": lat / proposals, "review_latency_s": 0.1,
                     "statuses": {"4": "A"}} for _ in range(proposals)]}

    eps = [
        {"success": True, "steps": 100, "termination": "success", "decisions": [dec(16, 1, 0, 1.0), dec(8, 2, 1, 2.0)]},
        {"success": False, "steps": 30, "termination": "retry_exhausted", "decisions": [dec(4, 1, 0, 1.0), dec(0, 4, 0, 4.0)]},
        {"success": False, "steps": 10, "termination": "exception", "decisions": [dec(0, 4, 4, 4.0)]},
    ]
    agg = summarize(eps, loop_faults=2)
    assert agg["successes"] == 1 and agg["success_rate"] == pytest.approx(1 / 3)
    assert agg["wilson_95"] == list(wilson_interval(1, 3))
    assert agg["mean_approved_horizon"] == pytest.approx((16 + 8 + 4) / 3)
    assert agg["proposals_per_decision"] == pytest.approx((1 + 2 + 1 + 4 + 4) / 5)
    assert agg["technical_faults"] == 5 + 2 and agg["loop_faults"] == 2
    assert agg["terminations"] == {"success": 1, "timeout": 0, "retry_exhausted": 1, "exception": 1,
                                   "diverged": 0}
    assert agg["latency_s"]["proposal"]["n"] == 12
    assert agg["latency_s"]["proposal"]["p50"] == pytest.approx(1.0)
    assert agg["latency_s"]["decision"]["p90"] == pytest.approx(np.percentile([1, 2, 1, 4, 4], 90))
    assert agg["mean_steps"] == pytest.approx(140 / 3)


@pytest.mark.parametrize("kwargs, match", [
    (dict(protocol="pr"), "reviewer: protocol 'pr' needs a reviewer"),
    (dict(protocol="full", reviewer="replay"), "executes a fixed prefix without review"),
    (dict(protocol="fixed8"), "protocol must be one of"),
    (dict(protocol="full", episodes=0), "episodes: expected an int >= 1, got 0"),
    (dict(protocol="full", workers=0), "workers: expected an int >= 1"),
    (dict(protocol="full", proposer="nope"), "proposer must be one of"),
    (dict(protocol="pr", reviewer="gpt"), "reviewer must be one of"),
    (dict(protocol="pr", reviewer="vlm"), "reviewer 'vlm' needs base_url and model"),
    (dict(protocol="pr", reviewer="vlm", deadline_s=5.0, reviewer_options={"timeout_s": 6.0}),
     r"reviewer_options.timeout_s: expected a positive number of seconds no larger than deadline_s \(5\), got 6.0"),
    (dict(protocol="full", cameras=()), "cameras: expected at least one camera"),
    (dict(protocol="full", record=True), "record: recordings are written under out"),
    (dict(protocol="full", proposer_options={"noise": -1}), "noise: expected a finite number >= 0"),
])
def test_bad_config_fails_before_any_episode(kwargs, match, monkeypatch):
    def no_env(*a, **k):
        raise AssertionError("an env was built")

    monkeypatch.setattr(ev, "make_batched_env", no_env)
    with pytest.raises((ValueError, TypeError), match=match):
        evaluate(**{**SMALL, **kwargs})


def test_replay_reviewer_end_to_end_with_recording(tmp_path):
    info = evaluate(protocol="pr", reviewer="replay", reviewer_options={"progress_required": False},
                    episodes=1, workers=1, out=str(tmp_path), record=True,
                    proposer_options={"noise": 0.0}, **SMALL)
    ep = info["episodes"][0]
    first = ep["decisions"][0]
    # the simulator-replay reviewer is labelled privileged, with its configuration
    assert info["privileged"] is True and info["reviewer"]["privileged"] is True
    assert info["reviewer"]["name"] == "replay" and info["reviewer"]["class"] == "ReplayReviewer"
    assert info["reviewer"]["config"]["progress_required"] is False
    assert info["reviewer"]["config"]["collision_threshold"] == 0.002
    assert json.loads((tmp_path / "eval_info.json").read_text())["privileged"] is True
    # a noise-free expert prefix is safe: every checkpoint approved by the simulator replay
    assert first["statuses"] == {"4": "A", "8": "A", "12": "A", "16": "A"} and first["k"] == 16
    rrd = tmp_path / ep["recording"]
    assert rrd.exists() and rrd.stat().st_size > 10_000
    assert ep["recording"] == "recordings/episode_0000_seed0.rrd"


def test_noise_free_expert_succeeds_closed_loop():
    # the full chunk protocol over the noise-free scripted proposer is the expert itself
    info = evaluate(task="transfer_cube", protocol="full", episodes=1, image_size=32, max_steps=400,
                    progress=False, proposer_options={"noise": 0.0})
    ep = info["episodes"][0]
    assert ep["success"] and ep["termination"] == "success" and ep["max_stage"] == 4
    assert 150 < ep["steps"] < 400
    # LeRobot's fields carry the env's reward: 1 on the step that succeeds (the episode ends there)
    assert (ep["sum_reward"], ep["max_reward"]) == (1.0, 1.0)
    assert info["per_episode"][0]["sum_reward"] == 1.0 and info["aggregated"]["pc_success"] == 100.0


def test_cli_evaluate(tmp_path, capsys):
    from pact_rl.cli import main

    rc = main(["evaluate", "--task", "transfer_cube", "--protocol", "fixed6", "--proposer", "scripted",
               "--noise", "0.01", "--reviewer", "none", "--episodes", "1", "--seed", "3",
               "--workers", "1", "--out", str(tmp_path), "--max-steps", "12", "--image-size", "32",
               "--cameras", "top", "--quiet"])
    assert rc == 0
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert info["seeds"] == [3] and info["config"]["protocol"] == "fixed6"
    assert [d["step"] for d in info["episodes"][0]["decisions"]] == [0, 6]
    printed = capsys.readouterr().out
    assert "success" in printed and "reviewer: none (fixed prefix, no review)" in printed
    with pytest.raises(SystemExit):
        main(["evaluate", "--task", "transfer_cube", "--protocol", "pr", "--reviewer", "none",
              "--episodes", "1", "--out", str(tmp_path)])
    # a socket timeout beyond the review deadline is refused before anything runs
    with pytest.raises(SystemExit, match=r"--timeout-s: expected .* no larger than --deadline-s \(2\), got 3.0"):
        main(["evaluate", "--protocol", "pr", "--reviewer", "vlm", "--base-url", "http://127.0.0.1:9/v1",
              "--model", "m", "--api-key-env", "", "--deadline-s", "2", "--timeout-s", "3",
              "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--timeout-s: expected"):
        main(["evaluate", "--protocol", "pr", "--reviewer", "vlm", "--base-url", "http://127.0.0.1:9/v1",
              "--model", "m", "--deadline-s", "2", "--reviewer-option", "timeout_s=5", "--out", str(tmp_path)])


def test_config_round_trip():
    cfg = EvalConfig(task="transfer_cube", protocol="pr", reviewer="replay", episodes=2)
    assert cfg.to_json()["reviewer"] == "replay" and cfg.to_json()["cameras"] == ["top"]


def test_recipe_smoke_matched_protocols(tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "recipes" / "evaluate.py"
    spec = importlib.util.spec_from_file_location("recipe_evaluate", path)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    assert json.loads(recipe.DEFAULT_CONFIG.read_text()) == recipe.DEFAULT  # the JSON mirrors it
    summary = recipe.main(["--out", str(tmp_path), "--set", 'protocols=["fixed6", "pr"]',
                           "--set", "eval.episodes=1", "--set", "eval.max_steps=8",
                           "--set", "eval.image_size=32", "--set", "eval.workers=1",
                           "--set", "eval.progress=false", "--set", "eval.seed=4",
                           "--set", 'review.options={"progress_required": false}'])
    assert summary["seeds"] == [4] and [r["protocol"] for r in summary["protocols"]] == ["fixed6", "pr"]
    for protocol in ("fixed6", "pr"):
        assert json.loads((tmp_path / protocol / "eval_info.json").read_text())["seeds"] == [4]
    assert (tmp_path / "summary.json").exists()
    # every row names its reviewer; the simulator-replay reviewer is marked privileged in the table
    fixed6, pr = summary["protocols"]
    assert fixed6["reviewer"] is None and fixed6["privileged"] is False
    assert pr["reviewer"]["class"] == "ReplayReviewer" and pr["privileged"] is True
    assert json.loads((tmp_path / "summary.json").read_text())["protocols"][1]["privileged"] is True
    printed = capsys.readouterr().out
    assert "ReplayReviewer*" in printed and "* privileged: the reviewer reads simulator state" in printed
    assert "pr: ReplayReviewer(progress_required=False" in printed
    with pytest.raises(ValueError, match="unknown field 'eval.episode'"):
        recipe.main(["--out", str(tmp_path), "--set", "eval.episode=3"])
    # the same --out again: refused before anything runs, unless eval.overwrite
    from pact_rl.errors import OutputExistsError

    stamp = (tmp_path / "summary.json").stat().st_mtime_ns
    with pytest.raises(OutputExistsError, match=r"out: expected a folder without an earlier evaluation"):
        recipe.main(["--out", str(tmp_path), "--set", 'protocols=["fixed6"]'])
    assert (tmp_path / "summary.json").stat().st_mtime_ns == stamp
    assert json.loads((tmp_path / "config.json").read_text())["eval"]["seed"] == 4  # written with the results
    # a run that fails leaves neither a folder nor a config without results
    with pytest.raises(ev.PreflightError):
        recipe.main(["--out", str(tmp_path / "failed"), "--set", 'protocols=["pr"]', "--set", 'review.reviewer="vlm"',
                     "--set", f'review.options={{"base_url": "{_refused_url()}", "model": "m", "api_key_env": null}}'])
    assert not (tmp_path / "failed").exists()


def test_vlm_reviewer_end_to_end_through_the_cli(tmp_path, monkeypatch):
    from pact_rl.cli import main
    from tests.collectors.openai_server import OpenAIServer, Reply, answer, request_horizon

    def script(body, index):
        h = request_horizon(body)
        if index == 1:  # the first review request (after the preflight) fails: counted, resampled
            return Reply(status=503)
        return answer("approve") if h <= 8 else answer("reject", h, f"the cube slips by {h}")

    monkeypatch.setenv("PACT_TEST_KEY", "sk-test")
    with OpenAIServer(script, api_key="sk-test") as server:
        rc = main(["evaluate", "--task", "transfer_cube", "--protocol", "pr", "--reviewer", "vlm",
                   "--base-url", server.base_url, "--model", "test-model",
                   "--api-key-env", "PACT_TEST_KEY", "--episodes", "1", "--max-steps", "10",
                   "--image-size", "32", "--out", str(tmp_path), "--quiet", "--noise", "0.0",
                   "--deadline-s", "20", "--timeout-s", "15",
                   "--reviewer-option", 'token_field="max_tokens"', "--reviewer-option", "temperature=0"])
        n_requests = server.count
        bodies = [r.body for r in server.requests]
    assert rc == 0
    assert all(b["max_tokens"] == 16384 and b["temperature"] == 0 and "max_completion_tokens" not in b
               for b in bodies)  # --reviewer-option reaches the reviewer
    info = json.loads((tmp_path / "eval_info.json").read_text())
    # the reviewer is named with its configuration (the key's variable name, never the key)
    assert info["privileged"] is False and info["reviewer"]["class"] == "VLMReviewer"
    cfg = info["reviewer"]["config"]
    assert (cfg["url"], cfg["model"], cfg["api_key_env"]) == (server.base_url + "/chat/completions",
                                                             "test-model", "PACT_TEST_KEY")
    assert (cfg["timeout_s"], cfg["token_field"], cfg["temperature"]) == (15.0, "max_tokens", 0.0)
    assert "sk-test" not in (tmp_path / "eval_info.json").read_text()
    first = info["episodes"][0]["decisions"][0]
    assert first["faults"] == 1 and first["proposals"] == 2 and first["k"] == 8
    assert first["attempts"][0]["exception"].startswith("transport:")
    assert first["attempts"][1]["reasons"]["12"] == "the cube slips by 12"
    assert [d["step"] for d in info["episodes"][0]["decisions"]] == [0, 8]
    assert info["aggregate"]["technical_faults"] == 1
    assert n_requests == 1 + 4 * 3  # the preflight, two proposals at step 0, one at step 8
    assert request_horizon(bodies[0]) == 4  # the preflight asks the h = 4 question


def test_env_failure_is_counted_and_the_env_rebuilt(monkeypatch):
    real = ev.make_batched_env
    built = []

    def failing_once(*args, **kwargs):
        env = real(*args, **kwargs)
        built.append(env)
        if len(built) == 1:
            step, calls = env.step, {"n": 0}

            def step_or_die(td):
                calls["n"] += 1
                if calls["n"] == 4:
                    raise BrokenPipeError("worker 0 died")
                return step(td)

            env.step = step_or_die
        return env

    monkeypatch.setattr(ev, "make_batched_env", failing_once)
    info = evaluate(protocol="fixed6", proposer=HoldProposer(), episodes=2, workers=1, **SMALL)
    e0, e1 = info["episodes"]
    assert len(built) == 2  # a fresh env after the failure
    assert e0["termination"] == "exception" and e0["exception"].startswith("env step: BrokenPipeError")
    assert e0["steps"] == 3 and e1["termination"] == "timeout" and e1["steps"] == 20
    assert info["aggregate"]["loop_faults"] == 1 and info["aggregate"]["exception_terminations"] == 1


def test_reviewer_record_is_json_and_checked_before_any_episode(monkeypatch):
    from pathlib import Path

    from tests.collectors.exec_helpers import TableReviewer

    class Configured(TableReviewer):
        def config(self):
            return {"root": Path("/tmp/x"), "scale": np.float32(0.5), "n": 3}

    class Broken(TableReviewer):
        def config(self):
            return ["not", "a", "dict"]

    cfg = EvalConfig(protocol="pr", reviewer=Configured({}, 8), **SMALL)
    record = ev.reviewer_record(cfg, cfg.reviewer, False)
    assert record == {"name": None, "class": "Configured", "privileged": False,
                      "config": {"root": repr(Path("/tmp/x")), "scale": 0.5, "n": 3}}
    assert ev.reviewer_record(cfg, cfg.reviewer, True)["privileged"] is True  # given the simulator facts

    def no_env(*a, **k):
        raise AssertionError("an env was built")

    monkeypatch.setattr(ev, "make_batched_env", no_env)
    with pytest.raises(TypeError, match=r"Broken.config\(\) must return a dict, got list"):
        evaluate(protocol="pr", reviewer=Broken({}, 8), **SMALL)


def test_eval_info_records_the_proposers_precision(tmp_path):
    """eval_info.json's "precision": the proposer's bf16 choice and why; None for a proposer without one."""
    from pact_rl.precision import resolve_bf16

    class Bf16Hold(HoldProposer):
        precision = resolve_bf16("auto")

    info = evaluate(protocol="fixed12", proposer=Bf16Hold(), episodes=1, workers=1, out=str(tmp_path), **SMALL)
    on_disk = json.loads((tmp_path / "eval_info.json").read_text())
    assert on_disk["precision"] == info["precision"] == Bf16Hold.precision.as_dict()
    assert on_disk["precision"]["requested"] == "auto" and "CPU capability" in on_disk["precision"]["reason"]
    assert evaluate(protocol="fixed12", episodes=1, **SMALL)["precision"] is None  # the scripted proposer


# ------------------------------------------------------------------------------ fail fast, outputs, progress
def _no_env(*a, **k):
    raise AssertionError("an env was built")


def _refused_url() -> str:
    """The base URL of a local port nothing listens on (bound, then closed: connections are refused)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/v1"


def test_preflight_stops_a_run_whose_reviewer_cannot_answer(tmp_path, monkeypatch, capsys):
    url = _refused_url()
    monkeypatch.setattr(ev, "make_batched_env", _no_env)
    with pytest.raises(ev.PreflightError, match=rf"reviewer VLMReviewer failed the preflight request sent before the "
                                                rf"first episode: transport: cannot reach {url}/chat/completions: "
                                                r".*--no-preflight skips this check"):
        evaluate(protocol="pr", reviewer="vlm", reviewer_options={"base_url": url, "model": "m", "api_key_env": None},
                 out=str(tmp_path / "run"), **SMALL)
    assert not (tmp_path / "run").exists()  # stopped before the output folder was made
    # a reviewer whose answer is a fault of another kind: the same stop, naming it
    with pytest.raises(ev.PreflightError, match="reviewer TableReviewer failed .*invalid: scripted invalid"):
        evaluate(protocol="pr", reviewer=TableReviewer({0: "invalid"}), **SMALL)  # blank frames read as proposal 0
    # through the CLI: one line, a non-zero exit, nothing written
    from pact_rl.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--protocol", "pr", "--reviewer", "vlm", "--base-url", url, "--model", "m",
              "--api-key-env", "", "--episodes", "1", "--out", str(tmp_path / "cli"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code not in (0, None) and len(err) == 1 and "failed the preflight request" in err[0]
    assert not (tmp_path / "cli").exists()


def test_preflight_sends_one_request_and_can_be_skipped():
    for preflight, extra in ((True, 1), (False, 0)):
        reviewer, proposer = TableReviewer({}, 16), HoldProposer()
        evaluate(protocol="pr", proposer=proposer, reviewer=reviewer, episodes=1, preflight=preflight, **SMALL)
        assert reviewer.requests == extra + 4 * len(proposer.proposals)


def test_every_review_faulted_exits_non_zero_after_writing_results(tmp_path, capsys):
    from pact_rl.cli import main

    rc = main(["evaluate", "--protocol", "pr", "--reviewer", "vlm", "--base-url", _refused_url(), "--model", "m",
               "--api-key-env", "", "--no-preflight", "--episodes", "1", "--max-steps", "8", "--image-size", "16",
               "--cameras", "top", "--out", str(tmp_path), "--quiet"])
    assert rc == 1
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert ev.all_reviews_faulted(info) and info["config"]["preflight"] is False
    assert info["episodes"][0]["termination"] == "exception"
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("pact-rl evaluate: error: every review faulted (4 technical faults)")


def test_a_policy_evaluated_on_another_task_is_refused(monkeypatch):
    def no_model(*a, **k):
        raise AssertionError("the model was loaded")

    monkeypatch.setattr(ev, "make_proposer", no_model)
    policy = dict(proposer="policy", proposer_options={"checkpoint": "tiny-transfer-cube"}, protocol="full",
                  image_size=96, max_steps=4, progress=False)
    with pytest.raises(ev.TaskMismatch, match=r"task: expected 'transfer_cube', the task the policy tiny-transfer-cube "
                                              r"was trained on \(--allow-task-mismatch evaluates it anyway\), got "
                                              r"'insertion'"):
        evaluate(task="insertion", **policy)
    with pytest.raises(AssertionError, match="the model was loaded"):  # allowed: it goes on to load the policy
        evaluate(task="insertion", allow_task_mismatch=True, **policy)
    with pytest.raises(AssertionError, match="the model was loaded"):  # the task it was trained on
        evaluate(task="transfer_cube", **policy)
    from pact_rl.cli import main

    with pytest.raises(SystemExit, match="pact-rl evaluate: error: .*task: expected 'transfer_cube', the task"):
        main(["evaluate", "--task", "insertion", "--protocol", "full", "--proposer", "policy",
              "--proposer-option", "checkpoint=tiny-transfer-cube", "--out", "unused", "--quiet"])


def test_existing_results_are_refused_unless_overwrite(tmp_path, monkeypatch):
    run = dict(protocol="full", proposer=HoldProposer(), episodes=1, out=str(tmp_path), **SMALL)
    evaluate(**run)
    path = tmp_path / "eval_info.json"
    before = path.read_bytes()
    real_env = ev.make_batched_env
    monkeypatch.setattr(ev, "make_batched_env", _no_env)
    from pact_rl.errors import OutputExistsError

    with pytest.raises(OutputExistsError, match=r"out: expected a folder without an earlier evaluation "
                                                r"\(--overwrite replaces it\), got .*, which holds eval_info.json"):
        evaluate(**run)
    assert path.read_bytes() == before
    with pytest.raises(OutputExistsError, match=r"out: expected a directory .*eval_info.json, which is a file"):
        evaluate(**{**run, "out": str(path)})
    from pact_rl.cli import main

    with pytest.raises(SystemExit, match="without an earlier evaluation"):
        main(["evaluate", "--protocol", "fixed6", "--out", str(tmp_path), "--quiet"])
    monkeypatch.setattr(ev, "make_batched_env", real_env)
    info = evaluate(**{**run, "overwrite": True})
    assert json.loads(path.read_text())["wall_s"] == info["wall_s"] != json.loads(before)["wall_s"]


def test_a_failed_run_leaves_nothing_it_created(tmp_path, monkeypatch):
    def broken_env(*a, **k):
        raise RuntimeError("no env today")

    monkeypatch.setattr(ev, "make_batched_env", broken_env)
    fresh = tmp_path / "new" / "deeper" / "run"
    with pytest.raises(RuntimeError, match="no env today"):
        evaluate(protocol="full", proposer=HoldProposer(), out=str(fresh), record=True, **SMALL)
    assert list(tmp_path.iterdir()) == []  # not even the parents it made
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    with pytest.raises(RuntimeError, match="no env today"):
        evaluate(protocol="full", proposer=HoldProposer(), out=str(kept), record=True, **SMALL)
    assert sorted(p.name for p in kept.iterdir()) == ["notes.txt"]  # what existed stays; no recordings/


def test_progress_moves_per_step_and_shows_the_running_success(monkeypatch):
    import itertools

    import tqdm

    seen = []  # (n, postfix) after every change of the bar

    class Recording(tqdm.tqdm):
        def update(self, n=1):
            out = super().update(n)
            seen.append((self.n, self.postfix))
            return out

        def set_postfix_str(self, s="", refresh=True):
            super().set_postfix_str(s, refresh)
            seen.append((self.n, self.postfix))

    monkeypatch.setattr(tqdm, "tqdm", Recording)
    # episode 0: its first proposal and three resamples vetoed at 4 (retry_exhausted at step 0);
    # episode 1 runs its 10 steps
    evaluate(protocol="pr", proposer=HoldProposer(), reviewer=TableReviewer({1: 0, 2: 0, 3: 0, 4: 0}, 16),
             episodes=2, **{**SMALL, "max_steps": 10, "progress": True})
    assert seen[0] == (0, "episodes 0/2")
    i = seen.index((10, "episodes 1/2, success 0/1"))  # the aborted episode fills in the steps it did not run
    assert all(n == 0 for n, _ in seen[:i - 1])
    assert [n for n, _ in itertools.groupby(n for n, _ in seen[i + 1:])] == list(range(11, 21))  # step by step
    assert seen[-1] == (20, "episodes 2/2, success 0/2")


class _Built(Exception):
    pass


@pytest.mark.parametrize("protocol, record, options, previews", [
    ("full", False, {}, False),      # nobody reads the previews: their decoding is skipped
    ("fixed6", False, {}, False),
    ("full", True, {}, True),        # a recording keeps them
    ("pr", False, {}, True),         # the reviewer reads them
    ("full", False, {"previews": True}, True),  # an explicit option wins
])
def test_the_policy_decodes_previews_only_where_they_are_read(monkeypatch, tmp_path, protocol, record, options,
                                                              previews):
    seen = {}

    def capture(name, **kwargs):
        seen.update(kwargs)
        raise _Built

    monkeypatch.setattr(ev, "make_proposer", capture)
    cfg = EvalConfig(task="transfer_cube", protocol=protocol, proposer="policy", record=record,
                     proposer_options={"checkpoint": "tiny-transfer-cube", **options},
                     reviewer="replay" if protocol == "pr" else None, image_size=96, max_steps=4, progress=False)
    with pytest.raises(_Built):
        ev._build_proposer(cfg)
    assert seen["previews"] is previews
    assert "previews" not in cfg.proposer_options or options  # the run's recorded options are the user's

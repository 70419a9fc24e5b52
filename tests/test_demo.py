"""``pact-rl demo``: the model demo (``pact_rl.demo``) and the scripted-expert demo behind ``--expert``."""

import json

import numpy as np
import pytest
from PIL import Image

from pact_rl.cli import main



def test_expert_demo_writes_recording_and_contact_sheet(tmp_path, capsys):
    assert main(["demo", "--expert", "--out", str(tmp_path), "--image-size", "32", "--cameras", "top"]) == 0
    out = capsys.readouterr().out
    rrd = tmp_path / "transfer_cube_clean_joint_seed0.rrd"
    png = tmp_path / "transfer_cube_clean_joint_seed0.png"
    assert rrd.stat().st_size > 0 and png.stat().st_size > 0
    assert str(rrd.resolve()) in out and str(png.resolve()) in out and "success=True" in out


@pytest.mark.parametrize("argv, flags", [
    (["demo", "--image-size", "32"], "--image-size is a flag of pact-rl demo --expert"),
    (["demo", "--variant", "randomized", "--cameras", "top"], "--variant, --cameras are flags of pact-rl demo --expert"),
    (["demo", "--expert", "--episodes", "3"], "--episodes is a flag of the model demo"),
])
def test_flags_of_the_other_mode_are_errors(argv, flags):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert flags in str(e.value)


def _info(successes, episodes, mah, ppd):
    lat = {"n": 3, "mean": 0.5, "p50": 0.4, "p90": 0.8, "p99": 0.9}
    return {"seeds": list(range(episodes)), "aggregate": {
        "episodes": episodes, "successes": successes, "success_rate": successes / episodes,
        "wilson_95": [0.0, 0.8], "mean_approved_horizon": mah, "proposals_per_decision": ppd,
        "latency_s": {"proposal": lat, "review": {**lat, "p50": 0.05} if mah != 16 else {**lat, "p50": None},
                      "decision": lat}}}


def test_table_and_plot(tmp_path):
    from pact_rl.demo import demo_table, protocol_plot

    infos = {"pr": _info(1, 2, 8.0, 1.25), "full": _info(0, 2, 16.0, 1.0)}
    table = demo_table(infos).splitlines()
    assert table[0].split() == ["protocol", "success", "mean", "k", "proposals/decision", "decision", "p50",
                                "review", "p50"]
    assert table[2].split() == ["pr", "1/2", "(50%)", "8.00", "1.25", "0.40", "s", "0.05", "s"]
    assert table[3].split() == ["full", "0/2", "(0%)", "16.00", "1.00", "0.40", "s", "-"]
    img = np.asarray(Image.open(protocol_plot(infos, tmp_path / "p.png")).convert("RGB"))
    assert img.shape[0] == 300 and (img != 255).any()
    # the PR bar (blue) is drawn
    assert ((img[..., 0] == 31) & (img[..., 1] == 111) & (img[..., 2] == 235)).sum() > 100


def test_model_demo_end_to_end(tmp_path, capsys):
    """One short episode per protocol: the outputs the README describes, and the printed table."""
    assert main(["demo", "--episodes", "1", "--max-steps", "16", "--out", str(tmp_path),
                 "--reviewer-checkpoint", "tiny-transfer-cube", "--quiet"]) == 0
    out = capsys.readouterr().out
    for protocol in ("pr", "full"):
        assert (tmp_path / protocol / "eval_info.json").is_file()
        assert len(list((tmp_path / protocol / "recordings").glob("*.rrd"))) == 1
    assert (tmp_path / "forecast_vs_reality.png").is_file() and (tmp_path / "protocols.png").is_file()
    assert "forecast vs reality:" in out and "proposals/decision" in out
    assert any(line.split()[:1] == ["pr"] for line in out.splitlines())
    # the policy's bf16 is "auto": the choice and why in the header and in every eval_info.json
    from pact_rl.precision import resolve_bf16

    auto = resolve_bf16("auto")
    assert out.startswith(f"precision: {auto.reason}\n")
    for protocol in ("pr", "full"):
        assert json.loads((tmp_path / protocol / "eval_info.json").read_text())["precision"] == auto.as_dict()


class _Ran(Exception):
    pass


@pytest.mark.parametrize("recorded, given, expected", [
    ("insertion", None, "insertion"),          # a second shipped model runs its own task by default
    ("insertion", "transfer_cube", "transfer_cube"),  # --task still wins (evaluate then checks the match)
    (None, None, "transfer_cube"),             # a checkpoint that records no task: the default task
])
def test_model_demo_task_defaults_to_the_checkpoints(tmp_path, monkeypatch, recorded, given, expected):
    import importlib

    from pact_rl.demo import run_demo

    ev = importlib.import_module("pact_rl.collectors.evaluate")  # the module (the package exports the function)

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    meta = {"format": "pact_rl.policy/1"}
    if recorded:
        meta["dataset"] = {"env": {"task": recorded, "variant": "clean"}}
    (ckpt / "policy.json").write_text(json.dumps(meta))
    seen = []

    def fake_evaluate(cfg):
        seen.append(cfg.task)
        raise _Ran

    monkeypatch.setattr(ev, "evaluate", fake_evaluate)
    with pytest.raises(_Ran):
        run_demo(task=given, checkpoint=str(ckpt), protocols=("full",), episodes=1, echo=None, out=tmp_path / "o")
    assert seen == [expected]


def test_model_demo_unknown_checkpoint_names_the_shipped_ones(tmp_path):
    from pact_rl.demo import run_demo

    with pytest.raises(FileNotFoundError, match="tiny-transfer-cube"):
        run_demo(checkpoint="no-such-model", protocols=("full",), echo=None, out=tmp_path)

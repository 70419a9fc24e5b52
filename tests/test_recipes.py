"""CI smoke runs of the recipes with tiny overrides."""

import importlib.util
import json
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_benchmark_env_smoke(tmp_path, capsys):
    result = _load("benchmark_env").main(["--steps", "10", "--warmup", "2", "--repeats", "1",
                                          "--cameras", "top", "--image-size", "16",
                                          "--json", str(tmp_path / "r.json")])
    assert result["raw_steps_per_s"] > 0 and result["torchrl_steps_per_s"] > 0
    assert result["ratio"] == result["torchrl_steps_per_s"] / result["raw_steps_per_s"]
    assert result["render_ms_visual_twins"] > 0 and result["render_ms_asset_meshes"] > 0
    assert "ratio torchrl/raw" in capsys.readouterr().out
    assert (tmp_path / "r.json").exists()


def test_benchmark_smoothing_smoke(tmp_path, capsys):
    out = tmp_path / "smoothing.json"
    result = _load("benchmark_smoothing").main(["--episodes", "1", "--protocols", "fixed6", "--max-steps", "30",
                                                "--image-size", "32", "--json", str(out)])
    agg = result["protocols"]["fixed6"]
    assert set(agg) == {"raw", "smoothed"} and out.exists()
    for name in agg:
        assert agg[name]["aggregate"]["episodes"] == 1 and agg[name]["episodes"][0]["steps"] == 30
    assert "ratio smoothed/raw jerk at boundaries" in capsys.readouterr().out


def test_benchmark_policy_precision_quick(tmp_path, capsys):
    """The shipped policy in fp32 and bf16 side by side, with the CPU and what auto picks (one Euler step)."""
    from pact_rl.precision import resolve_bf16

    result = _load("benchmark_policy").main(["--only", "precision", "--repeats", "1", "--steps", "1",
                                             "--json", str(tmp_path / "p.json")])
    r = result["precision"]
    assert r["fp32"]["p50"] > 0 and r["bf16"]["p50"] > 0
    assert r["bf16_over_fp32_p50"] == r["bf16"]["p50"] / r["fp32"]["p50"]
    assert r["auto"] == resolve_bf16("auto").as_dict() and r["cpu_capability"] and r["threads"] >= 1
    out = capsys.readouterr().out
    assert f"torch capability {r['cpu_capability']}" in out and "ratio bf16 / fp32 (p50)" in out
    assert json.loads((tmp_path / "p.json").read_text())["precision"]["steps"] == 1


@pytest.mark.slow
def test_benchmark_policy_runs(tmp_path):
    """All allocations, K/V reuse and bf16 in fresh processes (~2 min on 2 cores): slow, out of CI."""
    result = _load("benchmark_policy").main(["--repeats", "1", "--json", str(tmp_path / "p.json")])
    assert set(result["ratios_vs_0:0:16"]) == {"8:6:2", "0:16:0", "0:0:16"}
    assert 0 < result["flow_fraction_of_bf16_peak"][1]["fraction_of_peak"] < 1.5


def test_report_wam_table(tmp_path):
    """The closed-loop table joins eval_info.json with the training run's record at that checkpoint."""
    from tests.recipe_loader import load_recipe

    report = load_recipe("report_wam")
    run = tmp_path / "run"
    ckpt = run / "checkpoints" / "step-00000020" / "policy"
    ckpt.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"train": {"batch_size": 4}}))
    (run / "metrics.jsonl").write_text("\n".join(json.dumps({"step": s, "train": {"windows_per_s": 2.0}})
                                                 for s in (10, 20, 30)) + "\n")
    ev = tmp_path / "eval"
    ev.mkdir()
    episodes = [{"max_stage": s, "success": s == 4} for s in (4, 4, 2, 0)]
    (ev / "eval_info.json").write_text(json.dumps({
        "config": {"protocol": "full", "proposer_options": {"checkpoint": str(ckpt)}}, "episodes": episodes,
        "aggregate": {"episodes": 4, "successes": 2, "success_rate": 0.5, "wilson_95": [0.15, 0.85],
                      "mean_approved_horizon": 16.0, "latency_s": {"proposal": {"p50": 0.5, "p90": 0.9}}}}))
    rows = report.main([str(ev), "--label", "tiny", "--out", str(tmp_path / "table")])
    r = rows[0]
    assert (r["successes"], r["highest_stage"], r["max_stage_counts"]) == (2, 4, {0: 1, 2: 1, 4: 2})
    assert (r["step"], r["windows_seen"]) == (20, 80) and abs(r["train_minutes"] - 40 / 60) < 1e-9  # 2 x 10 steps x 4 / 2
    md = (tmp_path / "table.md").read_text()
    assert "| tiny | full | 2/4 (50%) | [15, 85] | - | 0: 1, 2: 1, 4: 2 | 0.50 / 0.90 | 20 | 1 | 80 |" in md


def test_report_wam_bins_success_by_the_cube_start(tmp_path):
    """transfer_cube rows: success per equal bin of the cube's start x and y, each episode placed by
    the layout its recorded episode_seed draws; the command column fills in the label."""
    import numpy as np

    from pact_rl.envs import make_dm_env
    from tests.recipe_loader import load_recipe

    report = load_recipe("report_wam")
    env = make_dm_env("transfer_cube", image_size=24, seed=0)
    seeds, xs = [], []
    for s in range(400):  # find episode seeds whose cube starts in the lowest and the highest x bin
        x = float(env.task.episode_params(s)["box_xyz"][0])
        if (x < 0.05 and xs.count("lo") < 2) or (x >= 0.15 and xs.count("hi") < 2):
            seeds.append(s), xs.append("lo" if x < 0.05 else "hi")
        if len(seeds) == 4:
            break
    env.close()
    episodes = [{"episode_seed": s, "success": w == "lo", "max_stage": 4 if w == "lo" else 0} for s, w in zip(seeds, xs)]
    ev = tmp_path / "eval"
    ev.mkdir()
    (ev / "eval_info.json").write_text(json.dumps({
        "config": {"task": "transfer_cube", "variant": "clean", "protocol": "full"}, "episodes": episodes,
        "aggregate": {"episodes": 4, "successes": 2, "success_rate": 0.5, "wilson_95": [0.15, 0.85]}}))
    rows = report.main([str(ev), "--label", "row1", "--command", "recipes/levers.sh {label}",
                        "--out", str(tmp_path / "table")])
    lay = rows[0]["layout"]
    assert lay["key"] == "box_xyz" and lay["x_edges"] == [0.0, 0.05, 0.1, 0.15, 0.2]
    assert lay["x"] == [[2, 2], [0, 0], [0, 0], [0, 2]]
    assert sum(n for _, n in lay["y"]) == 4 and np.sum([k for k, _ in lay["y"]]) == 2
    md = (tmp_path / "table.md").read_text()
    assert "| 100 / - / - / 0 · " in md and "`recipes/levers.sh row1` |" in md

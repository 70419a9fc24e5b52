"""recipes/diagnose_policy.py and pact_rl.collectors.policy_diagnosis (issue 18 §3): teacher-forced
errors against an independent expert episode, stall detection and the stage-drop step on
hand-built traces, and ``pact-rl diagnose-policy`` writing its JSON and PNGs on a tiny random
stride-2 policy."""

import json

import numpy as np
import pytest
import torch

TASK, CAM, SIZE, SEED, MAX_STEPS, STRIDE = "transfer_cube", "top", 32, 3, 24, 2


@pytest.fixture(scope="module")
def pd():
    from pact_rl.collectors import policy_diagnosis

    return policy_diagnosis


def _normalizer(dim, g):
    from pact_rl.data.normalizers import Normalizer

    return Normalizer("mean_std").load_state_dict(
        {"mode": "mean_std", "eps": 1e-6, "mean": torch.randn(dim, generator=g), "std": 0.5 + torch.rand(dim, generator=g)})


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    """A random joint-variant policy at 32 px with action_stride 2 (as tests/test_forecast_quality.py
    builds one)."""
    from pact_rl.data.normalizers import Normalizer
    from pact_rl.envs import constants as C
    from pact_rl.modules.actor import save_policy
    from pact_rl.modules.codec import CodecConfig, TiTokVAE
    from pact_rl.modules.flow import FlowConfig, FlowTransformer
    from pact_rl.modules.history import HistoryEncoder, HistoryEncoderConfig
    from pact_rl.modules.history_features import CodecPatchFeatures
    from pact_rl.modules.history_qwen import QwenArch

    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    codec = TiTokVAE(CodecConfig.tiny(image_size=SIZE, patch_size=8, width=32, depth=1, heads=2, decoder_width=32,
                                      decoder_depth=1, decoder_heads=2))
    arch = QwenArch(vision_depth=1, vision_width=32, vision_heads=2, vision_mlp=64, deepstack_layers=(0,),
                    text_layers=1, text_width=32, text_heads=2, text_kv_heads=1, text_head_dim=16, text_mlp=64,
                    mrope_section=(4, 2, 2))
    hcfg = HistoryEncoderConfig.tiny(allocation="1:1:1", image_size=SIZE, qwen_arch=arch, max_instruction_tokens=16,
                                     state_dim=14)
    enc = HistoryEncoder(hcfg, features=CodecPatchFeatures(codec), state_normalizer=_normalizer(14, g))
    flow = FlowTransformer(FlowConfig.tiny(width=32, depth=1, heads=2, time_dim=32, context_dim=enc.context_dim))
    with torch.no_grad():  # the output heads start at zero: perturb so that actions depend on the weights
        for p in flow.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    start = torch.tensor([*C.START_ARM_QPOS, 0.5] * 2, dtype=torch.float32)  # keeps the episode physical
    action_norm = Normalizer("mean_std").load_state_dict(
        {"mode": "mean_std", "eps": 1e-6, "mean": start, "std": torch.full((14,), 0.05)})
    path = tmp_path_factory.mktemp("dp") / "policy"
    save_policy(path, history_encoder=enc, flow=flow, codec=codec, action_normalizer=action_norm,
                latent_normalizers={CAM: _normalizer(16, g)}, extra={"step": 1, "action_stride": STRIDE})
    return path


@pytest.fixture(scope="module")
def run_out(policy_dir, tmp_path_factory):
    """One ``pact-rl diagnose-policy`` run: 24-step episodes, a decision every S = 2 steps."""
    from pact_rl.cli import main

    out = tmp_path_factory.mktemp("dp_out")
    rc = main(["diagnose-policy", "--checkpoint", str(policy_dir), "--task", TASK, "--seed", str(SEED),
               "--max-steps", str(MAX_STEPS), "--steps", "2", "--threads", "1", "--out", str(out)])
    assert rc == 0
    return out


def test_cli_writes_the_json_and_plots(run_out, policy_dir):
    from PIL import Image

    data = json.loads((run_out / "diagnose_policy.json").read_text())
    assert data["format"] == "pact_rl.diagnose_policy/1" and data["checkpoint"] == str(policy_dir)
    assert data["policy"]["action_stride"] == STRIDE and data["seed"] == SEED
    assert data["precision"]["requested"] == "auto" and "CPU capability" in data["precision"]["reason"]
    tf, cl = data["teacher_forced"], data["closed_loop"]
    assert tf["every"] == STRIDE and tf["expert_steps"] == MAX_STEPS and tf["decisions"] == MAX_STEPS // STRIDE
    assert set(tf["overall"]["policy"]) == {"left_arm", "left_gripper", "right_arm", "right_gripper"}
    assert all(len(v) == 16 for v in tf["by_horizon"]["policy"].values())
    # one chunk is 16 * 2 = 32 env steps: the 24-step episode is one decision
    assert cl["policy"]["steps"] == MAX_STEPS and cl["policy"]["decisions"] == 1
    assert len(cl["policy"]["stages"]) == MAX_STEPS + 1
    assert cl["policy"]["frozen_frames"] == 0 and cl["expert"]["frozen_frames"] == 0
    assert [w["t"] for w in cl["waypoints"]["right"]] == [0, 50, 80, 95, 105, 140, 175]
    assert cl["stalls"]["min_steps"] == 20 and isinstance(cl["stalls"]["runs"], list)
    for name in ("teacher_forced.png", "closed_loop.png"):
        with Image.open(run_out / name) as img:
            assert img.width > 300 and img.height > 300


def test_teacher_forced_errors_match_an_independent_computation(run_out):
    """The expert's own episode (a raw dm_control env, no cameras, no policy) gives the commands;
    the errors at decision t are the MAE of the saved chunk against the commands at t + 2(j+1) - 1
    (clipped at the last one), and of the state at t, per joint group."""
    from pact_rl.envs import make_dm_env, make_expert

    env = make_dm_env(TASK, cameras=(), seed=SEED, max_steps=MAX_STEPS)
    ts = env.reset()
    expert = make_expert(env)
    expert.reset()
    actions, states = [], [ts.observation["state"]]
    while not ts.last():
        a = expert.next_action().astype(np.float32)  # the TorchRL env sends float32 actions
        actions.append(a)
        ts = env.step(a.astype(np.float64))
        states.append(ts.observation["state"])
    actions = np.stack(actions).astype(np.float64)
    arr = np.load(run_out / "traces.npz")
    np.testing.assert_allclose(arr["expert_command"], actions, atol=1e-6)
    data = json.loads((run_out / "diagnose_policy.json").read_text())
    records = data["teacher_forced"]["records"]
    groups = {"left_arm": [0, 1, 2, 3, 4, 5], "left_gripper": [6], "right_arm": [7, 8, 9, 10, 11, 12],
              "right_gripper": [13]}
    assert [r["step"] for r in records] == list(range(0, MAX_STEPS, STRIDE)) == arr["tf_steps"].tolist()
    for rec, chunk in zip(records, arr["tf_chunks"]):
        t = rec["step"]
        target = np.stack([actions[min(t + STRIDE * (j + 1) - 1, len(actions) - 1)] for j in range(16)])
        for g, idx in groups.items():
            want = np.mean([abs(float(chunk[j, i]) - target[j, i]) for j in range(16) for i in idx])
            want_copy = np.mean([abs(float(states[t][i]) - target[j, i]) for j in range(16) for i in idx])
            assert rec["policy"][g] == pytest.approx(want, rel=1e-6, abs=1e-9), (t, g)
            assert rec["copy"][g] == pytest.approx(want_copy, rel=1e-5, abs=1e-7), (t, g)
    for stage, e in data["teacher_forced"]["by_stage"].items():
        rows = [r for r in records if str(r["stage"]) == stage]
        assert e["n"] == len(rows)
        for g in groups:
            assert e["policy"][g] == pytest.approx(np.mean([r["policy"][g] for r in rows]))
    # the expert's phases of the 24 steps: its first waypoint segment
    assert {r["phase"] for r in records} == {"0-50"}


def _ramp(flat: list[tuple[int, int]], length: int, speed: float = 0.01) -> np.ndarray:
    """Joint positions ``[length + 1, 14]`` moving ``speed`` per step except on the ``[a, b)``
    intervals of ``flat``, where they hold."""
    step = np.full(length, speed)
    for a, b in flat:
        step[a:b] = 0.0
    return np.concatenate([[0.0], np.cumsum(step)])[:, None].repeat(14, 1)


def test_stall_detection_on_a_known_trace(pd):
    """A policy that holds still on steps 20-44 (25 steps) while the expert moves in that stage
    stalls there; a 10-step hold (too short) and a hold in a stage where the expert holds too do not
    count; motion below ``eps`` counts as still."""
    p = _ramp([(20, 45), (60, 70), (80, 100)], 110)
    p[21:46] += 1e-4 * np.arange(25)[:, None]  # a creep of 1e-4 rad/step is still
    states, commands = p, p[1:]  # the state follows the command one step later
    stages = np.zeros(111, int)
    stages[75:] = 2
    e = _ramp([(50, 110)], 110)  # the expert holds still throughout its stage 2
    e_stages = np.zeros(111, int)
    e_stages[50:] = 2
    out = pd.detect_stalls(commands, states, stages, e, e_stages, eps=1e-3, min_steps=20)
    assert out["runs"] == [{"start": 20, "end": 45, "length": 25, "stage": 0}]
    assert out["stalled_steps"] == 25 and out["expert_moving_by_stage"] == {"0": True, "2": False}
    # the same trace where the expert moves in stage 2 too: the 20-step hold at 80-100 is a stall
    out = pd.detect_stalls(commands, states, stages, _ramp([], 110), e_stages, eps=1e-3, min_steps=20)
    assert [(r["start"], r["end"], r["stage"]) for r in out["runs"]] == [(20, 45, 0), (80, 100, 2)]
    # a command that jitters while the joints stay put is not a stall
    jitter = commands.copy()
    jitter[30] += 0.01
    out = pd.detect_stalls(jitter, states, stages, e, e_stages, eps=1e-3, min_steps=20)
    assert out["runs"] == []


def test_stage_drop_step_on_a_known_trace(pd):
    drops, lost = pd.stage_drops([0, 0, 1, 0, 1, 2, 2, 2, 3, 2, 2, 0, 0, 1])
    assert drops == [{"step": 3, "from": 1, "to": 0}, {"step": 9, "from": 3, "to": 2},
                     {"step": 11, "from": 2, "to": 0}]
    assert lost == 11  # 2 -> 0: the cube slipped; 1 -> 0 (a touch lost) and 3 -> 2 keep it lifted
    assert pd.stage_drops([0, 1, 0, 1, 2, 3, 4]) == ([{"step": 2, "from": 1, "to": 0}], None)
    # a one-step flicker of the stage signal (2 -> 0 -> 2) is not a lost lift; a lasting drop is
    flicker = [2] * 5 + [0] + [2] * 5 + [0] * 12
    assert pd.stage_drops(flicker)[1] == 11 and len(pd.stage_drops(flicker)[0]) == 2


def test_target_indices_and_phases(pd):
    np.testing.assert_array_equal(pd.target_indices(10, 4, 4, 100), [13, 17, 21, 25])
    np.testing.assert_array_equal(pd.target_indices(90, 4, 4, 100), [93, 97, 99, 99])
    bounds = [0, 50, 80, 220]
    assert [pd.phase_name(t, bounds) for t in (0, 49, 50, 219, 220, 300)] == \
        ["0-50", "0-50", "50-80", "80-220", "220+", "220+"]

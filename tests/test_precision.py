"""bf16 only where it pays (pact_rl.precision): the auto rule on monkeypatched CPUs (AMX,
AVX512_BF16, neither, capped by oneDNN or ATen), forced values on each, bad values, the real
machine, and the places that take the setting (the policy, the argparse flag)."""

import argparse

import pytest
import torch

from pact_rl import precision
from pact_rl.precision import Bf16Choice, add_bf16_argument, bf16_request, bf16_setting, native_bf16, resolve_bf16

CPUS = {  # name: (amx, avx512_bf16, ATen capability)
    "amx": (True, True, "AVX512"),
    "avx512_bf16": (False, True, "AVX512"),
    "avx2": (False, False, "AVX2"),
}


@pytest.fixture
def cpu(monkeypatch):
    """``cpu(name)`` makes the detection report that CPU (no oneDNN / ATen caps in the env)."""
    for var in (*precision.ONEDNN_ENV, "ATEN_CPU_CAPABILITY"):
        monkeypatch.delenv(var, raising=False)

    def use(name):
        amx, avx, cap = CPUS[name]
        monkeypatch.setattr(precision, "_cpu_bf16_features", lambda: {"amx": amx, "avx512_bf16": avx})
        monkeypatch.setattr(precision, "_cpu_capability", lambda: cap)

    return use


@pytest.mark.parametrize("name, native", [("amx", True), ("avx512_bf16", True), ("avx2", False)])
def test_auto_is_on_exactly_where_the_cpu_computes_bf16(cpu, name, native):
    cpu(name)
    choice = resolve_bf16("auto")
    assert choice == Bf16Choice(native, "auto", choice.reason, "cpu")
    assert choice.reason.startswith(f"auto: {'bf16' if native else 'fp32'} — CPU capability {CPUS[name][2]}")
    if name == "avx2":
        assert "no AMX or AVX512_BF16" in choice.reason and "slower" in choice.reason
    else:
        assert ("AMX" if name == "amx" else "AVX512_BF16") in choice.reason
    assert resolve_bf16(None) == choice and native_bf16("cpu")[0] is native


@pytest.mark.parametrize("name", CPUS)
@pytest.mark.parametrize("value, enabled", [("true", True), (True, True), ("ON", True), (1, True),
                                            ("false", False), (False, False), ("No", False), ("0", False)])
def test_true_and_false_force_it_on_every_cpu(cpu, name, value, enabled):
    cpu(name)
    choice = resolve_bf16(value, field="train.bf16")
    assert (choice.enabled, choice.requested) == (enabled, "true" if enabled else "false")
    native = name != "avx2"
    assert choice.reason == (f"train.bf16={choice.requested} forces {'bf16' if enabled else 'fp32'}; auto would "
                             f"pick {'bf16' if native else 'fp32'} — {native_bf16('cpu')[1]}")
    assert choice.as_dict() == {"bf16": enabled, "requested": choice.requested, "reason": choice.reason,
                                "device": "cpu"}


@pytest.mark.parametrize("var", precision.ONEDNN_ENV)
@pytest.mark.parametrize("value, native", [("AVX2", False), ("avx512_core", False), ("SSE41", False),
                                           ("AVX512_CORE_AMX", True), ("AVX512_CORE_BF16", True), ("ALL", True),
                                           ("", True)])
def test_a_onednn_cap_below_bf16_makes_auto_fp32(cpu, monkeypatch, var, value, native):
    cpu("amx")
    monkeypatch.setenv(var, value)
    choice = resolve_bf16("auto")
    assert choice.enabled is native
    if not native:
        assert f"{var}={value}" in choice.reason and "caps oneDNN" in choice.reason
    assert resolve_bf16("true").enabled is True  # forcing still forces


def test_an_aten_capability_capped_at_avx2_makes_auto_fp32(cpu, monkeypatch):
    cpu("amx")
    monkeypatch.setattr(precision, "_cpu_capability", lambda: "AVX2")
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    choice = resolve_bf16("auto")
    assert not choice.enabled and "ATEN_CPU_CAPABILITY=avx2" in choice.reason


def test_detection_falls_back_to_proc_cpuinfo(monkeypatch):
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported", raising=False)
    monkeypatch.delattr(torch.cpu, "_is_avx512_bf16_supported", raising=False)
    monkeypatch.setattr(precision, "_cpuinfo_flags", lambda: {"avx2", "amx_bf16", "amx_tile"})
    assert precision._cpu_bf16_features() == {"amx": True, "avx512_bf16": False}


@pytest.mark.parametrize("bad", ["maybe", "", "bf16", 2, 0.5, [], "auto-ish"])
def test_bad_values_name_the_field_the_accepted_values_and_what_came(bad):
    with pytest.raises(ValueError) as e:
        resolve_bf16(bad, field="train.bf16")
    msg = str(e.value)
    assert msg.startswith("train.bf16: expected auto, true or false") and repr(bad) in msg


def test_settings_normalize():
    assert [bf16_request(v) for v in (None, "AUTO", " true ", "off", True)] == ["auto", "auto", "true", "false", "true"]
    assert [bf16_setting(v) for v in ("auto", "yes", "0")] == ["auto", True, False]
    choice = resolve_bf16("false")
    assert resolve_bf16(choice) is choice and bf16_request(choice) == "false"


def test_cuda_and_other_devices(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_bf16("auto", "cuda") == Bf16Choice(False, "auto", "auto: fp32 — CUDA is not available", "cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda d=None: "H100")
    assert resolve_bf16("auto", "cuda:0").enabled and "H100 supports bf16" in resolve_bf16("auto", "cuda").reason
    assert not resolve_bf16("auto", "meta").enabled


def test_on_this_machine_auto_is_a_bool_with_a_reason_naming_the_capability():
    choice = resolve_bf16("auto")
    cap = torch.backends.cpu.get_cpu_capability()
    assert isinstance(choice.enabled, bool) and f"CPU capability {cap}" in choice.reason
    assert f"torch capability {cap}" in precision.cpu_summary()


def test_the_flag_takes_auto_true_false_and_alone_means_true():
    p = argparse.ArgumentParser()
    add_bf16_argument(p, default=None, negative=True)
    assert [p.parse_args(a).bf16 for a in ([], ["--bf16"], ["--bf16", "false"], ["--bf16", "auto"], ["--no-bf16"])] \
        == [None, True, False, "auto", False]
    with pytest.raises(SystemExit):
        p.parse_args(["--bf16", "maybe"])
    q = argparse.ArgumentParser()
    add_bf16_argument(q)
    assert q.parse_args([]).bf16 == "auto"


def test_the_policy_resolves_its_setting(cpu):
    """PactWAMPolicy(bf16=...) keeps the choice; the string "false" no longer turns bf16 on."""
    from pact_rl.modules.actor import PactWAMPolicy
    from pact_rl.modules.codec import CodecConfig, TiTokVAE
    from pact_rl.modules.flow import FlowConfig, FlowTransformer, JointFlowSampler
    from pact_rl.modules.history import HistoryEncoder, HistoryEncoderConfig
    from pact_rl.modules.history_features import CodecPatchFeatures
    from pact_rl.modules.history_qwen import QwenArch

    codec = TiTokVAE(CodecConfig.tiny(image_size=32, patch_size=8, width=32, depth=1, heads=2, decoder_width=32,
                                      decoder_depth=1, decoder_heads=2))
    arch = QwenArch(vision_depth=1, vision_width=32, vision_heads=2, vision_mlp=64, deepstack_layers=(0,),
                    text_layers=1, text_width=32, text_heads=2, text_kv_heads=1, text_head_dim=16, text_mlp=64,
                    mrope_section=(4, 2, 2))
    enc = HistoryEncoder(HistoryEncoderConfig.tiny(allocation="1:1:1", image_size=32, qwen_arch=arch,
                                                   max_instruction_tokens=16), features=CodecPatchFeatures(codec))
    flow = FlowTransformer(FlowConfig.tiny(width=32, depth=1, heads=2, time_dim=32, context_dim=enc.context_dim))
    sampler = JointFlowSampler(flow, cameras=("top",), steps=1)
    cpu("avx2")
    for value, enabled in (("false", False), ("true", True), ("auto", False), (False, False)):
        policy = PactWAMPolicy(enc, sampler, codec, bf16=value)
        assert policy.bf16 is enabled and policy.precision.requested == bf16_request(value)
    cpu("amx")
    assert PactWAMPolicy(enc, sampler, codec, bf16="auto").bf16 is True
    policy.bf16 = "true"
    assert policy.bf16 is True and policy.precision.requested == "true"
    with pytest.raises(ValueError, match="bf16: expected auto, true or false"):
        PactWAMPolicy(enc, sampler, codec, bf16="sometimes")

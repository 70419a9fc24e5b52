"""Layer 1 holds on another kernel path, and that path really is another one.

The record replayed in a fresh process whose libraries are capped one ISA level below this CPU's
(``record.emulation_below``: on an AMX/AVX512 machine the README's AVX2 emulation
``ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2``; on an AVX2-only
machine ATen's scalar kernels and oneDNN's SSE4.1 path). The float32 chunk must differ from this
process's by something nonzero (else the variables changed nothing and the test proves nothing)
and stay within the layer-1 tolerances, with the same statuses and k.
"""

import pytest
import torch

from tests.regression import record as R
from tests.regression import shipped as S


def test_emulated_isa_changes_kernels_within_tolerance():
    cap = torch.backends.cpu.get_cpu_capability()
    if cap.upper() == "DEFAULT":
        pytest.skip("this CPU already runs ATen's scalar kernels: no lower ISA to emulate")
    env = R.emulation_below(cap)
    here = R.run_worker({}, limit=2, runs=("pr/seed0",))  # two decisions: the policy, reviewer, controller
    there = R.run_worker(env, limit=2, runs=("pr/seed0",))
    l1 = there["layer1"]
    moved = float((torch.tensor(here["first_chunk"]) - torch.tensor(there["first_chunk"])).abs().max())
    assert moved > 0.0, (f"{env} changed nothing on {there['cpu']} (the first chunk is bit-identical to the "
                         f"default run's): not another kernel path")
    assert l1["chunk"] <= S.CHUNK_ATOL and l1["env_chunk"] <= S.CHUNK_ATOL, l1
    assert l1["latents"] <= S.LATENT_ATOL and l1["p_ok"] <= S.P_ATOL, l1
    assert l1["discrete_equal"], l1

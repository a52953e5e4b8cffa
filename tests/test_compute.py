"""The compute path: bf16 only where its kernels exist, fp32 forced by the environment, the ISA reported."""

from __future__ import annotations

import pytest
import torch

from iimdepth import compute
from iimdepth.errors import InputError

CPU = torch.device("cpu")


@pytest.fixture
def clean_env(monkeypatch):
    for name in (compute.FORCE_FP32_ENV, "ONEDNN_MAX_CPU_ISA"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def _pretend_cpu(monkeypatch, *, torch_bf16: bool, flags: set[str]):
    monkeypatch.setattr(compute, "_torch_cpu_bf16", lambda: torch_bf16)
    monkeypatch.setattr(compute, "cpu_flags", lambda: frozenset(flags))


def test_avx2_cpu_has_no_bf16_and_auto_is_fp32(clean_env):
    _pretend_cpu(clean_env, torch_bf16=False, flags={"avx2", "fma"})
    assert not compute.bf16_kernels(CPU) and not compute.bf16_fast(CPU)
    assert compute.resolve_precision("auto", CPU) == "fp32"
    with pytest.raises(InputError, match="precision 'bf16' is not available on cpu: .*AVX512BW"):
        compute.resolve_precision("bf16", CPU)
    assert compute.training_precision(True, CPU) == "fp32"
    assert "AVX-NE-CONVERT" in compute.why_not_bf16(CPU)


def test_amx_cpu_uses_bf16(clean_env):
    _pretend_cpu(clean_env, torch_bf16=True, flags={"avx2", "avx512bw", "avx512vl", "avx512dq", "amx_bf16"})
    assert compute.bf16_fast(CPU) and compute.why_not_bf16(CPU) == ""
    assert compute.resolve_precision("auto", CPU) == "bf16"
    assert compute.training_precision(True, CPU) == "bf16" and compute.training_precision(False, CPU) == "fp32"


def test_avx512_without_bf16_instructions_runs_bf16_but_auto_stays_fp32(clean_env):
    """bf16 convolutions work there (converted in software) but are slower than fp32."""
    _pretend_cpu(clean_env, torch_bf16=True, flags={"avx512bw", "avx512vl", "avx512dq"})
    assert compute.bf16_kernels(CPU) and not compute.bf16_fast(CPU)
    assert compute.resolve_precision("auto", CPU) == "fp32"
    assert compute.resolve_precision("bf16", CPU) == "bf16"
    assert "slower than fp32" in compute.why_not_bf16(CPU)


@pytest.mark.parametrize("value, forced", [("1", True), ("yes", True), ("0", False), ("", False), ("false", False)])
def test_force_fp32_environment(clean_env, value, forced):
    _pretend_cpu(clean_env, torch_bf16=True, flags={"amx_bf16", "avx512bw", "avx512vl", "avx512dq"})
    clean_env.setenv(compute.FORCE_FP32_ENV, value)
    assert compute.forced_fp32() is forced
    assert compute.bf16_fast(CPU) is not forced
    if forced:
        with pytest.raises(InputError, match=compute.FORCE_FP32_ENV):
            compute.resolve_precision("bf16", CPU)


@pytest.mark.parametrize("isa, kernels, fast", [("AVX2", False, False), ("AVX512_CORE", True, False),
                                                ("AVX512_CORE_BF16", True, False), ("AVX512_CORE_AMX", True, True),
                                                ("ALL", True, True)])
def test_onednn_isa_cap_is_honoured(clean_env, isa, kernels, fast):
    """``ONEDNN_MAX_CPU_ISA`` limits oneDNN but not torch's own cpuinfo check: the cap must be read here."""
    _pretend_cpu(clean_env, torch_bf16=True, flags={"amx_bf16", "avx512bw", "avx512vl", "avx512dq"})
    clean_env.setenv("ONEDNN_MAX_CPU_ISA", isa)
    assert compute.bf16_kernels(CPU) is kernels
    assert compute.bf16_fast(CPU) is fast
    if not kernels:
        assert "ONEDNN_MAX_CPU_ISA=AVX2" in compute.why_not_bf16(CPU)


def test_bad_precision_and_device():
    with pytest.raises(InputError, match="precision must be"):
        compute.resolve_precision("fp8", CPU)
    with pytest.raises(InputError, match="not a torch device"):
        compute.resolve_device("gpu0")


def test_compute_path_of_this_machine_is_consistent():
    path = compute.compute_path("cpu")
    assert path["device"] == "cpu" and path["isa"] == torch.backends.cpu.get_cpu_capability()
    assert path["precision"] == ("bf16" if path["bf16_fast"] else "fp32")
    assert set(path["cpu_flags"]) <= set(compute.RELEVANT_FLAGS) and path["threads"] >= 1
    line = compute.describe(path)
    assert line.startswith(f"cpu, {path['precision']}, ISA {path['isa']}") and "torch" in line


def test_forced_fp32_path_never_runs_bf16(clean_env):
    """With the override, the fast bf16 constructors refuse and `predict_star` in auto runs fp32."""
    import numpy as np

    from iimdepth.models import build_model
    from iimdepth.models.fast_cpu import TwoStageCNN3D2D, fast_cpu_model
    from iimdepth.models.inference import predict_star

    clean_env.setenv(compute.FORCE_FP32_ENV, "1")
    torch.manual_seed(0)
    net = build_model("cnn3d2d", width=0.125).eval()
    with pytest.raises(InputError, match="bf16"):
        TwoStageCNN3D2D(net)
    with pytest.raises(InputError, match="bf16"):
        fast_cpu_model(net)
    star = np.random.default_rng(0).random((4, 9, 3, 24, 24), dtype=np.float32)
    auto = predict_star(net, star)
    ref = predict_star(net, star, precision="fp32")
    assert np.array_equal(auto, ref)

"""The compute path of the networks: device, precision and the CPU instruction set they run on.

One place decides whether bf16 may be used, so that no code path asks oneDNN for a bf16 convolution on a
CPU that lacks the kernels (it raises "bf16 path needs the cpu support avx_ne_convert or avx512bw,
avx512vl and avx512dq") or runs an emulated bf16 matmul for minutes.

* ``bf16_kernels(device)``: bf16 runs at all -- what torch itself checks (AVX512BW + AVX512VL + AVX512DQ,
  or AVX-NE-CONVERT), within the ISA that ``ONEDNN_MAX_CPU_ISA`` allows.
* ``bf16_fast(device)``: bf16 is faster than fp32 (AMX or AVX512-BF16 on a CPU, bf16 on a CUDA GPU): the
  condition for ``precision="auto"`` to choose it.
* ``IIMDEPTH_FP32=1`` forces the fp32 paths everywhere. Together with ``ONEDNN_MAX_CPU_ISA=AVX2`` and
  ``ATEN_CPU_CAPABILITY=avx2`` it runs an AMX machine as an AVX2-only CPU (``make test-avx2``).
"""

from __future__ import annotations

import contextlib
import functools
import os
import platform
from pathlib import Path

from iimdepth.errors import InputError

FORCE_FP32_ENV = "IIMDEPTH_FP32"
PRECISIONS = ("auto", "bf16", "fp32")
#: cpu flags that decide the bf16 paths (Linux /proc/cpuinfo names), reported by `compute_path`.
RELEVANT_FLAGS = ("avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512dq", "avx512_vnni", "avx512_bf16",
                  "avx_ne_convert", "avx_vnni", "amx_tile", "amx_bf16", "amx_int8")
# oneDNN ISA names in increasing order; bf16 kernels start at AVX512_CORE, fast bf16 at AVX512_CORE_BF16.
_ONEDNN_ISAS = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI",
                "AVX512_CORE_BF16", "AVX10_1_512", "AVX512_CORE_FP16", "AVX10_1_512_AMX", "AVX512_CORE_AMX",
                "AVX10_1_512_AMX_FP16", "AVX512_CORE_AMX_FP16", "AVX10_2_512", "AVX10_2_512_AMX_2")


def forced_fp32() -> bool:
    """Whether ``IIMDEPTH_FP32`` asks for fp32 everywhere (any value but empty, ``0``, ``false``, ``no``)."""
    return os.environ.get(FORCE_FP32_ENV, "").strip().lower() not in ("", "0", "false", "no")


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> tuple[str, frozenset[str]]:
    """(CPU model name, feature flags as Linux names them) from /proc/cpuinfo, read once per process."""
    model, flags = "", frozenset()
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "Features") and not flags:
            flags = frozenset(value.split())
    return model or platform.processor() or "unknown", flags


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags as Linux names them (empty where /proc/cpuinfo is not readable)."""
    return _cpuinfo()[1]


def cpu_model() -> str:
    """The CPU's model name (``platform.processor()`` where /proc/cpuinfo has none)."""
    return _cpuinfo()[0]


def _onednn_isa_allows(least: str) -> bool:
    """Whether ``ONEDNN_MAX_CPU_ISA`` (unset or ``ALL``: no limit) admits kernels of ISA `least`."""
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper()
    if cap in ("", "ALL", "DEFAULT"):
        return True
    if cap not in _ONEDNN_ISAS:
        return True  # a name this table does not know: let torch decide
    return _ONEDNN_ISAS.index(cap) >= _ONEDNN_ISAS.index(least)


def _torch_cpu_bf16() -> bool:
    """torch's own check of the CPU (cpuinfo: AVX512BW+VL+DQ or AVX-NE-CONVERT); blind to ONEDNN_MAX_CPU_ISA."""
    import torch

    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def _cpu_bf16_kernels() -> bool:
    return _torch_cpu_bf16() and _onednn_isa_allows("AVX512_CORE")


def bf16_kernels(device) -> bool:
    """Whether bf16 convolutions and matmuls run on `device` at all (they may still be slow)."""
    import torch

    if forced_fp32():
        return False
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    return _cpu_bf16_kernels()


def bf16_fast(device) -> bool:
    """Whether bf16 is the faster precision on `device` (AMX / AVX512-BF16 CPUs, bf16 CUDA GPUs)."""
    if not bf16_kernels(device):
        return False
    if device.type == "cuda":
        return True
    flags = cpu_flags()
    if not flags:
        return True  # oneDNN has bf16 kernels and cpuinfo is unreadable: trust it
    native = ("amx_bf16" in flags and _onednn_isa_allows("AVX512_CORE_AMX")) or (
        "avx512_bf16" in flags and _onednn_isa_allows("AVX512_CORE_BF16"))
    return native


def resolve_device(device: str | None = "auto"):
    """``"auto"`` -> CUDA when available, else CPU; ``"cpu"``/``"cuda"``/``"cuda:N"`` as given."""
    import torch

    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"device {device!r} is not a torch device ({exc})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError("device 'cuda' was asked for but no CUDA GPU is available")
    return dev


def why_not_bf16(device) -> str:
    """Why `bf16_fast` is false on `device`, in words for a message (empty when it is true)."""
    if bf16_fast(device):
        return ""
    if forced_fp32():
        return f"{FORCE_FP32_ENV} is set"
    if device.type == "cuda":
        return "this GPU has no bf16 support"
    if device.type != "cpu":
        return f"no bf16 path on {device.type}"
    if _torch_cpu_bf16() and not _onednn_isa_allows("AVX512_CORE"):
        return f"ONEDNN_MAX_CPU_ISA={os.environ.get('ONEDNN_MAX_CPU_ISA')} excludes the bf16 kernels"
    if not _torch_cpu_bf16():
        return (f"the CPU, ISA {isa_name()}, has neither AVX512BW+AVX512VL+AVX512DQ nor AVX-NE-CONVERT, "
                "which oneDNN's bf16 kernels need")
    return f"the CPU, ISA {isa_name()}, has no AMX or AVX512-BF16: bf16 would be slower than fp32"


def resolve_precision(precision: str, device) -> str:
    """``"auto"`` -> bf16 where it is the faster precision, else fp32; ``"bf16"`` only where it runs."""
    if precision not in PRECISIONS:
        raise InputError(f"precision must be 'auto', 'bf16' or 'fp32', got {precision!r}")
    if precision == "auto":
        return "bf16" if bf16_fast(device) else "fp32"
    if precision == "bf16":
        require_bf16_kernels(device, "precision 'bf16'")
    return precision


def require_bf16_kernels(device, what: str) -> None:
    """`InputError` naming `what` and the reason unless bf16 runs on `device` (`bf16_kernels`)."""
    if not bf16_kernels(device):
        raise InputError(f"{what} is not available on {device.type}: {why_not_bf16(device)}; "
                         "use precision 'auto' or 'fp32'")


def training_precision(want_bf16: bool, device) -> str:
    """The precision of training steps and validation: bf16 when asked for and fast on `device`."""
    return "bf16" if want_bf16 and bf16_fast(device) else "fp32"


def autocast(device, precision: str):
    """bf16 autocast for ``precision == "bf16"``, else a no-op context."""
    import torch

    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def to_channels_last(model):
    """Store conv weights channels-last (``channels_last_3d`` for 3D), in place; returns `model`.

    oneDNN then keeps activations in its preferred layout between layers instead of reordering them
    around every convolution (docs/performance.md); the arithmetic is the same up to rounding order.
    """
    import torch

    for m in model.modules():
        if isinstance(m, torch.nn.Conv3d):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last_3d)
        elif isinstance(m, torch.nn.Conv2d):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
    return model


def isa_name() -> str:
    """torch's CPU capability (``AVX2``, ``AVX512``, ...), the ISA its vectorised kernels use."""
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except AttributeError:  # torch < 2.0
        return "unknown"


def compute_path(device: str | None = "auto", precision: str = "auto") -> dict:
    """What the networks will run on: device, precision, ISA, relevant cpu flags, threads, versions.

    Recorded in metrics.json and printed by ``iimdepth info`` / ``--version``.
    """
    import torch

    dev = resolve_device(device)
    prec = resolve_precision(precision, dev)
    flags = cpu_flags()
    return {
        "device": str(dev),
        "precision": prec,
        "bf16_kernels": bf16_kernels(dev),
        "bf16_fast": bf16_fast(dev),
        "forced_fp32": forced_fp32(),
        "isa": isa_name(),
        "onednn_max_cpu_isa": os.environ.get("ONEDNN_MAX_CPU_ISA") or None,
        "cpu_flags": [f for f in RELEVANT_FLAGS if f in flags],
        "cpu": cpu_model(),
        "machine": platform.machine(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }


def method_compute(method) -> dict:
    """What metrics.json records: the method's network compute path (its ``compute`` property), or, for a
    method without a network, the CPU alone (no torch import)."""
    path = getattr(method, "compute", None)
    if isinstance(path, dict):
        return {"network": True, **path}
    flags = cpu_flags()
    return {"network": False, "cpu": cpu_model(), "machine": platform.machine(),
            "cpu_flags": [f for f in RELEVANT_FLAGS if f in flags]}


def describe(path: dict) -> str:
    """One line for people: ``cpu, fp32, ISA AVX2 (bf16: no kernels), 2 threads``."""
    bf = "fast" if path["bf16_fast"] else ("kernels, not faster" if path["bf16_kernels"] else "no kernels")
    if path["forced_fp32"]:
        bf = f"off ({FORCE_FP32_ENV})"
    return (f"{path['device']}, {path['precision']}, ISA {path['isa']} (bf16: {bf}), "
            f"{path['threads']} thread(s), torch {path['torch']}")

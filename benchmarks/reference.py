"""The machine's own reference figures, measured, that every benchmark prints beside its results.

What is measured (best of ``--repeat`` runs each, after one warm-up):

* **matmul fp32 / bf16**: ``torch.mm`` of two square ``n x n`` matrices for several ``n``; throughput
  counted as ``2 n^3`` FLOP per product. The best over sizes is the *peak* quoted by the other scripts
  (on CPUs with AMX, bf16 goes through oneDNN's AMX kernels; fp32 through AVX-512 or AVX2 FMA). bf16 is
  measured only where `iimdepth.compute.bf16_fast` holds: elsewhere a bf16 matmul is emulated and runs
  for minutes, and ``peak_bf16_flops`` is ``None`` with the reason in ``bf16_skipped``.
* **1x1 convolution fp32 / bf16**: the same ``n x n`` products as a 1x1 ``conv2d``, which goes through
  oneDNN (the library of the network's convolutions) where ``torch.mm`` in fp32 goes through MKL. The
  peak is the better of the two: on AMD CPUs MKL's fp32 GEMM does not use AVX-512 and stays below oneDNN
  (docs/performance.md, the Zen 5 section), so the matmul alone made the network run at "232 % of the
  fp32 peak".
* **copy bandwidth**: a large array copied into a preallocated one with ``numpy.copyto`` and with
  ``torch.Tensor.copy_`` (all threads). Reported as **array bytes per second** (each byte is read once
  and written once, so the memory traffic is twice that figure; STREAM's "Copy" counts both, i.e. 2x).
  The decode benchmark compares its time with the time to copy its input at this rate.
* **machine**: CPU model, cores visible to this process, torch threads, torch / numpy versions, the ISA
  (torch's CPU capability) and the flags that decide the bf16 paths (`iimdepth.compute.RELEVANT_FLAGS`,
  from ``/proc/cpuinfo``); every benchmark table is headed by this line.

Run ``python benchmarks/reference.py`` (``--quick`` for fewer sizes, ``--json FILE`` to save). Other
scripts call `measure_reference` (or `load_reference` on a saved JSON) and `format_reference`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from iimdepth import compute  # noqa: E402

CPU_FLAGS = compute.RELEVANT_FLAGS


# -- small utilities shared by the benchmark scripts -------------------------------------------------
def best_time(fn: Callable[[], Any], *, repeat: int = 3, warmup: int = 1) -> float:
    """Best wall time (s) of `repeat` calls of `fn` after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def table(rows: list[list[Any]], header: list[str]) -> str:
    """A plain Markdown table (right-aligned numbers) from `rows` under `header`."""
    cells = [[str(c) for c in header]] + [[_fmt(c) for c in r] for r in rows]
    numeric = [[False] * len(header)] + [[isinstance(c, (int, float)) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    out = []
    for k, (r, num) in enumerate(zip(cells, numeric)):
        out.append("| " + " | ".join(c.rjust(w) if n else c.ljust(w) for c, w, n in zip(r, widths, num)) + " |")
        if k == 0:
            out.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(out)


def _fmt(c: Any) -> str:
    if isinstance(c, float):
        if c != c:
            return "n/a"
        if abs(c) >= 100:
            return f"{c:.0f}"
        if abs(c) >= 10:
            return f"{c:.1f}"
        if abs(c) >= 0.01 or c == 0:
            return f"{c:.3f}"
        return f"{c:.2e}"
    return str(c)


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far (MiB; Linux ``ru_maxrss`` is in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class PeakMemory:
    """Peak memory of a block: resident-set high-water mark (all allocators) and tracemalloc (Python/numpy).

    ``with PeakMemory() as pm: work()`` then ``pm.rss_mib`` (peak RSS during the block, from VmHWM, which
    is reset on entry through ``/proc/self/clear_refs``; falls back to the process's lifetime peak where
    that is not possible: then ``pm.reset`` is False), ``pm.rss_delta_mib`` (peak minus the RSS at entry)
    and ``pm.traced_mib`` (peak of allocations tracemalloc sees: numpy and Python objects, not torch's
    own allocator).
    """

    def __init__(self, *, trace: bool = True) -> None:
        self.trace = trace

    @staticmethod
    def _status(key: str) -> float:
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
        except OSError:
            pass
        return float("nan")

    def __enter__(self) -> "PeakMemory":
        import gc
        import tracemalloc

        gc.collect()
        try:
            Path("/proc/self/clear_refs").write_text("5")
            self.reset = True
        except OSError:
            self.reset = False
        self.start_mib = self._status("VmRSS")
        if self.trace:
            self._was_tracing = tracemalloc.is_tracing()
            if not self._was_tracing:
                tracemalloc.start()
            tracemalloc.reset_peak()
        return self

    def __exit__(self, *exc: object) -> None:
        import tracemalloc

        hwm = self._status("VmHWM")
        self.rss_mib = hwm if hwm == hwm else peak_rss_mib()
        self.rss_delta_mib = self.rss_mib - self.start_mib
        self.traced_mib = float("nan")
        if self.trace:
            self.traced_mib = tracemalloc.get_traced_memory()[1] / 2**20
            if not self._was_tracing:
                tracemalloc.stop()


def training_running() -> bool:
    """True when an ``iimdepth ... train`` process is running (timings would then be meaningless)."""
    me = os.getpid()
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == me:
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if "iimdepth" in cmd and " train" in cmd and "pytest" not in cmd:
            return True
    return False


def load_average() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:
        return (float("nan"),) * 3


# -- machine description -----------------------------------------------------------------------------
def cpu_info() -> dict[str, Any]:
    """CPU model, visible cores and the instruction-set flags that matter here (`iimdepth.compute`)."""
    model, flags = compute.cpu_model(), compute.cpu_flags()
    try:
        visible = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        visible = os.cpu_count() or 1
    return {
        "cpu_model": model,
        "logical_cpus": os.cpu_count(),
        "cores_visible": visible,
        "flags": {f: (f in flags) for f in CPU_FLAGS},
    }


def machine_info() -> dict[str, Any]:
    import torch

    info = cpu_info()
    info.update(
        python=platform.python_version(),
        numpy=np.__version__,
        torch=torch.__version__,
        torch_threads=torch.get_num_threads(),
        torch_cpu_capability=compute.isa_name(),
        mkldnn=bool(torch.backends.mkldnn.is_available()),
        bf16_kernels=compute.bf16_kernels(torch.device("cpu")),
        bf16_fast=compute.bf16_fast(torch.device("cpu")),
        forced_fp32=compute.forced_fp32(),
        onednn_max_cpu_isa=os.environ.get("ONEDNN_MAX_CPU_ISA"),
        hostname=platform.node(),
        load_average=load_average(),
        training_running=training_running(),
        time_utc=time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
    )
    return info


# -- measurements ------------------------------------------------------------------------------------
def matmul_throughput(dtype: str, sizes: tuple[int, ...], *, repeat: int = 3) -> dict[int, float]:
    """FLOP/s of ``torch.mm`` on square `sizes` in `dtype` ("fp32" or "bf16"), best of `repeat`."""
    import torch

    tdt = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
    g = torch.Generator().manual_seed(0)
    out: dict[int, float] = {}
    for n in sizes:
        a = torch.randn(n, n, generator=g).to(tdt)
        b = torch.randn(n, n, generator=g).to(tdt)
        c = torch.empty(n, n, dtype=tdt)
        with torch.inference_mode():
            t = best_time(lambda: torch.mm(a, b, out=c), repeat=repeat)
        out[n] = 2.0 * n**3 / t
        del a, b, c
    return out


def conv1x1_throughput(dtype: str, sizes: tuple[int, ...], *, repeat: int = 3) -> dict[int, float]:
    """FLOP/s of the ``n x n`` products of `matmul_throughput` as 1x1 ``conv2d`` (oneDNN), best of `repeat`."""
    import torch
    import torch.nn.functional as F

    tdt = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
    g = torch.Generator().manual_seed(0)
    out: dict[int, float] = {}
    for n in sizes:
        x = torch.randn(1, n, n, 1, generator=g).to(tdt)  # n channels x n pixels
        w = torch.randn(n, n, 1, 1, generator=g).to(tdt)
        with torch.inference_mode():
            t = best_time(lambda: F.conv2d(x, w), repeat=repeat)
        out[n] = 2.0 * n**3 / t
        del x, w
    return out


def copy_bandwidth(*, mib: int = 512, repeat: int = 5) -> dict[str, float]:
    """Array bytes per second copied by ``numpy.copyto`` and ``torch.Tensor.copy_`` (`mib` MiB arrays)."""
    import torch

    n = mib * 2**20 // 4
    src = np.random.default_rng(0).random(n, dtype=np.float32)
    dst = np.empty_like(src)
    t_np = best_time(lambda: np.copyto(dst, src), repeat=repeat)
    ts, td = torch.from_numpy(src), torch.empty(n, dtype=torch.float32)
    t_torch = best_time(lambda: td.copy_(ts), repeat=repeat)
    # A uint8 copy of the size of a 4028x4028 RGB EIA (what decode reads), for the decode comparison.
    eia = np.random.default_rng(1).integers(0, 255, (4028, 4028, 3), dtype=np.uint8)
    eia_dst = np.empty_like(eia)
    t_eia = best_time(lambda: np.copyto(eia_dst, eia), repeat=repeat)
    return {
        "numpy_Bps": src.nbytes / t_np,
        "torch_Bps": src.nbytes / t_torch,
        "array_MiB": float(mib),
        "eia_u8_copy_s": t_eia,
        "eia_u8_Bps": eia.nbytes / t_eia,
    }


def measure_reference(*, quick: bool = False, repeat: int = 3) -> dict[str, Any]:
    """All reference figures as a JSON-able dict (``quick``: sizes 1024/2048 only, 256 MiB copies)."""
    sizes = (1024, 2048) if quick else (1024, 2048, 3072, 4096)
    import torch

    ref: dict[str, Any] = {"machine": machine_info(), "quick": quick}
    cpu = torch.device("cpu")
    has_bf16 = compute.bf16_fast(cpu)
    for dt in ("fp32", "bf16") if has_bf16 else ("fp32",):
        by_size = matmul_throughput(dt, sizes, repeat=repeat)
        conv = conv1x1_throughput(dt, sizes, repeat=repeat)
        ref[f"matmul_{dt}"] = {str(k): v for k, v in by_size.items()}
        ref[f"conv1x1_{dt}"] = {str(k): v for k, v in conv.items()}
        ref[f"peak_{dt}_flops"] = max(*by_size.values(), *conv.values())
        ref[f"peak_{dt}_source"] = "matmul" if max(by_size.values()) >= max(conv.values()) else "conv1x1"
    if not has_bf16:
        ref.update(matmul_bf16={}, peak_bf16_flops=None, bf16_skipped=compute.why_not_bf16(cpu))
    threads = torch.get_num_threads()
    if threads > 1 and has_bf16:  # one-thread figure, to read the one-thread rows of the other tables against
        torch.set_num_threads(1)
        try:
            ref["peak_bf16_1thread_flops"] = max(matmul_throughput("bf16", (2048,), repeat=repeat).values())
        finally:
            torch.set_num_threads(threads)
    ref["copy"] = copy_bandwidth(mib=256 if quick else 512, repeat=repeat + 2)
    ref["copy_Bps"] = max(ref["copy"]["numpy_Bps"], ref["copy"]["torch_Bps"])
    return ref


def load_reference(path: str | os.PathLike) -> dict[str, Any]:
    """Reference figures saved by ``reference.py --json`` (no re-measuring)."""
    with open(path) as f:
        try:
            ref = json.load(f)
        except ValueError as exc:
            raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(ref, dict):
        raise ValueError(f"{path}: not a reference.py JSON (not an object)")
    for key in ("peak_fp32_flops", "copy_Bps", "machine"):
        if key not in ref:
            raise ValueError(f"{path}: not a reference.py JSON (missing {key!r})")
    if not ref["peak_fp32_flops"] or not ref["copy_Bps"]:
        raise ValueError(f"{path}: a zero peak or copy bandwidth (measured with --repeat 0?)")
    return ref


def get_reference(args: argparse.Namespace) -> dict[str, Any]:
    """`load_reference` when ``args.reference`` names a file, otherwise a quick `measure_reference`."""
    if getattr(args, "reference", None):
        try:
            return load_reference(args.reference)
        except (OSError, ValueError) as exc:  # a missing file, not JSON, not reference.py's
            raise SystemExit(f"--reference: {exc}") from None
    return measure_reference(quick=True)


def add_reference_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reference", metavar="JSON", help="reference figures saved by reference.py --json "
                   "(default: measure them quickly now)")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")


def positive_int(text: str) -> int:
    """argparse type: a whole number of at least 1 (repeats, sizes, tiles)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def check_json_arg(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse a ``--json`` file that cannot be written before the measurements, not after them."""
    from iimdepth.errors import InputError
    from iimdepth.io.atomic import check_output_file

    if getattr(args, "json", None):
        try:
            check_output_file(args.json, what="--json file")
        except InputError as exc:
            p.error(str(exc))


def write_json(path: str | os.PathLike, obj: Any, *, default: Callable[[Any], Any] = float) -> None:
    """`obj` as JSON in `path`, atomically (an interrupted run leaves no partial file), and say so."""
    from iimdepth.io.atomic import write_text_atomic

    write_text_atomic(path, json.dumps(obj, indent=2, default=default))
    print(f"\nwrote {path}")


def run_main(main: Callable[[], int | None]) -> int:
    """``sys.exit(run_main(main))``: a user error (`iimdepth.errors.InputError`: unknown model, bad size,
    missing file) ends in one line naming it, not a traceback."""
    from iimdepth.errors import InputError

    try:
        return main() or 0
    except InputError as exc:
        print(f"{Path(sys.argv[0]).name}: error: {exc}", file=sys.stderr)
        return 2


def format_machine(m: dict[str, Any]) -> str:
    flags = ", ".join(f for f, on in m["flags"].items() if on) or "none"
    bf16 = ("fast" if m.get("bf16_fast") else "kernels, not faster than fp32" if m.get("bf16_kernels")
            else "not available") if "bf16_fast" in m else "not recorded"
    la = ", ".join(f"{x:.2f}" for x in m["load_average"])
    warn = "  ** a training run was active: timings are not representative **" if m.get("training_running") else ""
    return (f"machine: {m['cpu_model']}, {m['cores_visible']} core(s) visible, torch {m['torch']} "
            f"({m['torch_threads']} threads, ISA {m['torch_cpu_capability']}, oneDNN={m['mkldnn']}), "
            f"numpy {m['numpy']}\nflags: {flags}; bf16: {bf16}\nmeasured {m['time_utc']} UTC, load average {la}{warn}")


def format_reference(ref: dict[str, Any]) -> str:
    """The reference figures as a short Markdown block (machine line + one table)."""
    rows = []
    for dt in ("fp32", "bf16"):
        sizes = ref.get(f"matmul_{dt}") or {}
        if not sizes:
            rows.append([f"matmul {dt} peak", "not measured", ref.get(f"{dt}_skipped", "")])
            continue
        detail = ", ".join(f"{k}: {v / 1e12:.2f}" for k, v in sizes.items())
        conv = ref.get(f"conv1x1_{dt}") or {}  # absent from files saved before it was measured
        if not conv:
            rows.append([f"matmul {dt} peak", f"{ref[f'peak_{dt}_flops'] / 1e12:.3f} TFLOP/s", f"n = {detail}"])
            continue
        rows.append([f"matmul {dt} (torch.mm)", f"{max(sizes.values()) / 1e12:.3f} TFLOP/s", f"n = {detail}"])
        rows.append([f"1x1 conv {dt} (oneDNN)", f"{max(conv.values()) / 1e12:.3f} TFLOP/s",
                     "n = " + ", ".join(f"{k}: {v / 1e12:.2f}" for k, v in conv.items())])
        rows.append([f"{dt} peak", f"{ref[f'peak_{dt}_flops'] / 1e12:.3f} TFLOP/s",
                     f"the better of the two ({ref.get(f'peak_{dt}_source', 'matmul')})"])
    if "peak_bf16_1thread_flops" in ref:
        rows.append(["matmul bf16, 1 thread", f"{ref['peak_bf16_1thread_flops'] / 1e12:.3f} TFLOP/s", "n = 2048"])
    c = ref["copy"]
    rows.append(["copy numpy", f"{c['numpy_Bps'] / 1e9:.2f} GB/s", f"{c['array_MiB']:.0f} MiB float32, array bytes/s"])
    rows.append(["copy torch", f"{c['torch_Bps'] / 1e9:.2f} GB/s", "same, Tensor.copy_"])
    rows.append(["copy 4028x4028x3 u8", f"{c['eia_u8_copy_s'] * 1e3:.1f} ms",
                 f"{c['eia_u8_Bps'] / 1e9:.2f} GB/s (numpy.copyto)"])
    return format_machine(ref["machine"]) + "\n\n" + table(rows, ["reference", "value", "detail"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="sizes 1024/2048 only and 256 MiB copies")
    p.add_argument("--repeat", type=positive_int, default=5, help="best of this many runs (default 5)")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = p.parse_args(argv)
    check_json_arg(p, args)
    ref = measure_reference(quick=args.quick, repeat=args.repeat)
    print(format_reference(ref))
    if args.json:
        write_json(args.json, ref)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
